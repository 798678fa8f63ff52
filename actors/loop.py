"""An actor's schedule, as a plain class with no bus code: ``fewhug train`` and the actor node drive it.

``ActorLoop`` says, before each episode, whether it is one of the random-action warm-up's, how far the
policy may go towards its breadcrumb (the go-phase cap grows with the episodes, the episode frontier),
and, for an actor of ``fewhug run``, why it must wait before collecting (``wait_reason``). A wait is a
state the actor reports (``fewhug.bus.codec.ACTOR_STATES``: the ``fewhug_actor_state`` metric, ``fewhug
actor status``, the admin page), so an operator sees an actor held by its learner, not one that hangs.
"""

from __future__ import annotations

import math

from fewhug.bus.codec import LearnerStatus
from fewhug.config import TrainConfig

WAITING_FOR_LEARNER = "waiting_for_learner"
"""No learner status for ``bus.learner_timeout_s``: the learner is away (dead, hung, restarting)."""
WAITING_FOR_BACKLOG = "waiting_for_learner_backlog"
"""The learner's backlog is over ``bus.max_backlog_steps``: it trains before the actor collects more."""
WAITING_FOR_WEIGHTS = "waiting_for_weights"
"""The warm-up is over and no policy weights came yet: the actor never acts with its own random init."""
WAITING_FOR_SELECTOR = "waiting_for_selector"
"""The selector stopped answering breadcrumb requests while the actor waited for one: each episode waits for
its requests to time out (``bus.breadcrumb_timeout_s``) and falls back (last good breadcrumb, else the true
goal), until the selector answers again. An actor whose episodes outlast the requests never waits for them:
its fallbacks are only counted (``fewhug_breadcrumb_fallbacks_total``)."""

RECHECK_S = {WAITING_FOR_LEARNER: 0.05, WAITING_FOR_BACKLOG: 0.002, WAITING_FOR_WEIGHTS: 0.05}
"""How long a wait lasts before the rules are checked again (a backlog drains within one training slice)."""


def go_steps(cfg: TrainConfig, episodes: int, horizon: int) -> int:
    """The growing go-phase cap after ``episodes`` episodes (the episode frontier)."""
    e = cfg.exploration
    return min(horizon, e.horizon_start + e.horizon_growth * (episodes // e.horizon_every))


def random_episodes(cfg: TrainConfig) -> int:
    """Random-action episodes of the whole run before the policy acts; none with demos (the policy
    starts cloned from them)."""
    return 0 if cfg.demos.num_demos else cfg.exploration.random_episodes


def learner_backlog(status: LearnerStatus | None, sent_since: int) -> int:
    """The learner's backlog as an actor estimates it: the last reported one plus what was sent since (counted
    for every actor). Decoupled collection: the learner counts as backlog only what is below its replay-ratio
    floor, and what was sent since its status eats its headroom above that floor first."""
    if status is None:
        return sent_since
    return status.backlog_steps + max(sent_since - status.headroom_steps, 0)


class ActorLoop:
    """The warm-up share, the go-phase cap and the pause rules of one actor of ``actors``."""

    def __init__(self, cfg: TrainConfig, horizon: int, actors: int = 1):
        self.cfg, self.horizon = cfg, horizon
        self.random_share = math.ceil(random_episodes(cfg) / max(actors, 1))
        """This actor's share of the run's random warm-up episodes (all of them in ``fewhug train``)."""

    def warming_up(self, episodes: int) -> bool:
        """Whether the next episode, after ``episodes`` of this actor's, takes random actions throughout."""
        return episodes < self.random_share

    def go_steps(self, episodes: int) -> int:
        """The go-phase cap after ``episodes`` episodes of the run."""
        return go_steps(self.cfg, episodes, self.horizon)

    def wait_reason(self, learner_silent_s: float | None, backlog: int, has_weights: bool,
                    warming_up: bool) -> str | None:
        """Why the actor must wait before its next episode (a state of ``ACTOR_STATES``), or None: go.

        ``learner_silent_s``: seconds since the learner's last status (None: none came yet, so it is not
        away); ``backlog``: the learner's backlog as estimated by ``learner_backlog``. A learner away comes
        first: what was sent and not yet taken is held in the publisher's cache and replayed to it, and
        collecting more it may never take in would be wasted. Then the backlog: outrunning the learner would
        silently lower its replay ratio. Then the weights: after the warm-up only the learner's policy acts."""
        bus = self.cfg.bus
        if learner_silent_s is not None and learner_silent_s > bus.learner_timeout_s:
            return WAITING_FOR_LEARNER
        if backlog > bus.max_backlog_steps:
            return WAITING_FOR_BACKLOG
        if not warming_up and not has_weights:
            return WAITING_FOR_WEIGHTS
        return None
