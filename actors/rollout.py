"""Rollout with exploration (paper Algorithm 2), as a plain class with no bus code.

One episode: command the breadcrumb with the stochastic policy until it is
reached (the env's own success test, or within ``reach_epsilon``), the state is
stuck (unchanged for ``stuck_steps`` steps: truly blocked, not merely slow), or the
go-phase cap runs out; then take ``explore_steps`` sticky random actions. Steps
that changed nothing (bumping a wall, no-op) are cut from the stored trajectory (the paper's
"redundant steps"), and so are detours that came back to a state already visited
(``exploration.cut_loops``, on by default; see ``cut_loops`` for why).

With image observations (``four_rooms_image``) the breadcrumb is a visited image and "reached"
is tested in image space, never through the true state: the mean absolute pixel difference
between the current image and the breadcrumb image (``image_distance``, on a 0-1 scale) is
below ``exploration.reach_pixel_threshold``. It is exactly 0 for the same state; on four rooms
0.003 corresponds to a displacement of about 0.04 (one move of 0.05 gives >= 0.0034; states
further apart than the agent's disc give 0.005-0.01), so it plays the role of the 0.05 success
radius. Block stacking's synthetic views (``block_stacking_image``) use 4e-4: one cube moved 1 cm
gives >= 6.1e-4. (The paper trains a contrastive classifier for this; for rendered states the
pixel difference suffices.)
"""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym
import numpy as np

from fewhug.config import ConfigError, ExplorationConfig
from fewhug.envs.base import GoalEnv
from fewhug.types import Trajectory

PolicyFn = Callable[[np.ndarray, np.ndarray], np.ndarray]  # (obs[None], goal[None]) -> action[None]


class EpisodeInterrupted(Exception):
    """Raised by an env's step when its operator halted it (pause, emergency stop): the episode ends
    before that action, with what it collected so far (``fewhug.actors.robot``)."""


class RandomActions:
    """Sticky random actions: repeat the previous one with probability ``sticky_prob``; otherwise a
    uniform draw from ``space``, or ``draw(rng)`` when given (an env's ``explore_action``)."""

    def __init__(self, space: gym.Space, sticky_prob: float, rng: np.random.Generator,
                 draw: Callable[[np.random.Generator], np.ndarray] | None = None):
        self.space, self.sticky_prob, self.rng, self.draw = space, sticky_prob, rng, draw
        self.last = None

    def reset(self) -> None:
        self.last = None

    def __call__(self):
        if self.last is None or self.rng.random() >= self.sticky_prob:
            if self.draw is not None:
                self.last = self.draw(self.rng)
            elif isinstance(self.space, gym.spaces.Discrete):
                self.last = int(self.rng.integers(self.space.n))
            else:
                self.last = self.rng.uniform(self.space.low, self.space.high).astype(self.space.dtype)
        return self.last


def image_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Mean absolute pixel difference of uint8 images (..., H, W, C) on a 0-1 scale: 0 when equal."""
    diff = np.abs(np.asarray(a, dtype=np.int16) - np.asarray(b, dtype=np.int16))
    return diff.mean(axis=(-3, -2, -1)) / 255.0


def is_image(x: np.ndarray) -> bool:
    """Whether a state/goal is an image (H, W, C) rather than a vector."""
    return np.ndim(x) == 3


def cut_unchanged(observations: np.ndarray, achieved: np.ndarray, actions: np.ndarray):
    """Drop transitions whose next observation equals the current one (paper D.5, 'redundant steps')."""
    moved = np.any(observations[1:] != observations[:-1], axis=tuple(range(1, observations.ndim)))
    keep_states = np.concatenate([[True], moved])
    return observations[keep_states], achieved[keep_states], actions[moved]


def _state_key(observation: np.ndarray) -> bytes:
    # vectors are compared at 1e-5 so that x + 0.5 - 0.5 (float round-off) counts as a return
    if np.issubdtype(observation.dtype, np.floating):
        observation = np.round(observation.astype(np.float64), 5) + 0.0  # + 0.0: -0.0 -> 0.0
    return observation.tobytes()


def cut_loops(observations: np.ndarray, achieved: np.ndarray, actions: np.ndarray, tolerance: float = 0.0):
    """Loop erasure: when the trajectory comes back to a state it visited, drop the detour.

    What is left is a real path (every kept action was taken from that very state and led to the
    next kept state), usually much shorter than the wandering one, so hindsight relabelling pairs
    a state with the action that actually made progress towards a later state instead of a coin
    flip of back-and-forth moves. A step that changed nothing is a loop of length one, so this
    also does what ``cut_unchanged`` does. States repeat exactly on lattice-like envs (the point
    envs); elsewhere it rarely fires unless ``tolerance`` > 0: then a state within ``tolerance``
    (largest absolute difference over the observation's entries) of a kept one counts as a return,
    and the path goes on from the later state. The pusher needs that: its position-controlled
    finger lands a little off each commanded cell, so a random walk of 150 steps repeats almost no
    state exactly (141-151 of 151 kept, 8 walks) while it visits only 54-91 distinct states on a 2 cm
    lattice (5 walks).
    """
    if tolerance > 0:
        return _cut_near_loops(observations, achieved, actions, tolerance)
    keys = [_state_key(o) for o in observations]
    kept: list[int] = [0]                        # time index of each kept state
    where = {keys[0]: 0}                         # state key -> position in ``kept``
    for t in range(1, len(observations)):
        p = where.get(keys[t])
        if p is None:
            where[keys[t]] = len(kept)
            kept.append(t)
            continue
        for i in kept[p + 1:]:
            del where[keys[i]]
        del kept[p + 1:]
        kept[p] = t                              # same state, later: its next action is the one taken
    idx = np.asarray(kept)
    return observations[idx], achieved[idx], actions[idx[:-1]]


def _cut_near_loops(observations: np.ndarray, achieved: np.ndarray, actions: np.ndarray, tolerance: float):
    """``cut_loops`` where "the same state" means within ``tolerance`` (max-abs) of a kept one."""
    flat = np.asarray(observations, dtype=np.float64).reshape(len(observations), -1)
    kept: list[int] = [0]
    for t in range(1, len(flat)):
        near = np.flatnonzero(np.abs(flat[kept] - flat[t]).max(axis=1) <= tolerance)
        if len(near) == 0:
            kept.append(t)
            continue
        p = int(near[0])                         # the earliest: the longest detour goes
        del kept[p + 1:]
        kept[p] = t
    idx = np.asarray(kept)
    return observations[idx], achieved[idx], actions[idx[:-1]]


def blocked_steps(observations: np.ndarray, actions: np.ndarray):
    """The distinct (state, action) pairs whose action left the state exactly as it was (a finger
    pushing into a wall): ``(observations, actions)``, or ``(None, None)`` when there are none.

    Cutting these steps keeps them out of hindsight relabelling, but then nothing tells the policy
    that the action goes nowhere, and a greedy policy whose likeliest action is blocked repeats it to
    the end of the episode (the pusher, session 8). ``policy.blocked_weight`` trains on them.
    """
    keys = [_state_key(o) for o in observations]
    seen: dict[tuple[bytes, bytes], int] = {}
    for t in range(len(actions)):
        if keys[t + 1] == keys[t]:
            seen.setdefault((keys[t], np.asarray(actions[t]).tobytes()), t)
    if not seen:
        return None, None
    idx = np.asarray(sorted(seen.values()))
    return np.asarray(observations)[idx], np.asarray(actions)[idx]


def cut_redundant(observations: np.ndarray, achieved: np.ndarray, actions: np.ndarray, loops: bool,
                  tolerance: float = 0.0):
    """What every stored trajectory (rollouts and demos) goes through: ``cut_loops`` or ``cut_unchanged``."""
    if loops:
        return cut_loops(observations, achieved, actions, tolerance)
    return cut_unchanged(observations, achieved, actions)


class ExplorationActor:
    """Steps one env: go to a breadcrumb, then explore; returns the stored Trajectory."""

    def __init__(self, env: gym.Env, cfg: ExplorationConfig, rng: np.random.Generator, seed: int = 0):
        self.env = env
        self.task = env.unwrapped
        self.cfg = cfg
        self.rng = rng
        draw = None
        if cfg.random_actions == "env":
            if type(self.task).explore_action is GoalEnv.explore_action:
                raise ConfigError(f"exploration.random_actions: env {type(self.task).__name__} has no explore_action; "
                                  "use uniform")
            draw = self.task.explore_action
        self.random_actions = RandomActions(env.action_space, cfg.sticky_prob, rng, draw)
        self._next_seed: int | None = seed  # seed only the first reset; later resets continue the stream

    def reached(self, achieved: np.ndarray, target: np.ndarray) -> bool:
        if is_image(achieved):
            return bool(image_distance(achieved, target) < self.cfg.reach_pixel_threshold)
        if self.cfg.reach_epsilon is not None:
            return float(np.linalg.norm(achieved - target)) < self.cfg.reach_epsilon
        return bool(self.task.is_success(achieved, target))

    def episode(self, breadcrumb: np.ndarray | None, go_steps: int, use_policy: bool = True):
        """One episode as a generator: yields (observation, commanded target) whenever it needs a
        policy action and receives the action via ``send``; returns the stored Trajectory.

        Written this way so one driver can step many envs in lockstep with one batched
        policy forward (``run_lockstep``), and one env alone (``run_episode``).
        """
        obs, _ = self.env.reset(seed=self._next_seed)
        self._next_seed = None
        goal = obs["desired_goal"].copy()
        target = goal if breadcrumb is None else np.asarray(breadcrumb, dtype=obs["achieved_goal"].dtype)
        observations, achieved, actions = [obs["observation"]], [obs["achieved_goal"]], []
        self.random_actions.reset()
        done = reached = False
        unchanged = 0

        def step(action) -> bool:
            nonlocal obs, unchanged
            prev = obs["observation"]
            try:
                obs, _, terminated, truncated, _ = self.env.step(action)
            except EpisodeInterrupted:
                return True  # halted by an operator: the action was not taken, the episode ends here
            observations.append(obs["observation"])
            achieved.append(obs["achieved_goal"])
            actions.append(action)
            unchanged = unchanged + 1 if np.array_equal(obs["observation"], prev) else 0
            return terminated or truncated

        if use_policy:
            for _ in range(go_steps):
                done = step((yield obs["observation"], target))
                reached = self.reached(obs["achieved_goal"], target)
                if done or reached or unchanged >= self.cfg.stuck_steps:
                    break
        explore = self.cfg.explore_steps if use_policy else go_steps + self.cfg.explore_steps
        for _ in range(explore):
            if done:
                break
            done = step(self.random_actions())

        env_steps = len(actions)
        observations, achieved, actions = np.asarray(observations), np.asarray(achieved), np.asarray(actions)
        o, ag, a = cut_redundant(observations, achieved, actions, self.cfg.cut_loops, self.cfg.loop_tolerance)
        # vector states only: an image pair would cost ~12 KB in every message and in the replay buffer
        blocked_obs, blocked_act = (None, None) if is_image(observations[0]) else blocked_steps(observations, actions)
        return Trajectory(observations=o, achieved_goals=ag, actions=a, commanded_goal=goal,
                          breadcrumb=None if breadcrumb is None else target.copy(),
                          env_steps=env_steps, reached_breadcrumb=reached,
                          blocked_observations=blocked_obs, blocked_actions=blocked_act)

    def run_episode(self, policy: PolicyFn | None, breadcrumb: np.ndarray | None, go_steps: int) -> Trajectory:
        """One episode in this env. ``policy=None`` means random actions throughout (warm-up)."""
        return run_lockstep([self], policy, [breadcrumb], go_steps, use_policy=policy is not None)[0]


def run_lockstep(actors: list[ExplorationActor], policy: PolicyFn | None, breadcrumbs: list,
                 go_steps: int, use_policy: bool = True) -> list[Trajectory]:
    """One episode in each actor's env, stepped together: one batched policy call per tick."""
    gens = [a.episode(b, go_steps, use_policy) for a, b in zip(actors, breadcrumbs)]
    results: list[Trajectory | None] = [None] * len(gens)
    pending: dict[int, tuple] = {}
    for i, g in enumerate(gens):
        try:
            pending[i] = next(g)
        except StopIteration as stop:
            results[i] = stop.value
    while pending:
        idx = list(pending)
        acts = policy(np.stack([pending[i][0] for i in idx]), np.stack([pending[i][1] for i in idx]))
        for i, a in zip(idx, acts):
            try:
                pending[i] = gens[i].send(a)
            except StopIteration as stop:
                results[i] = stop.value
                del pending[i]
    return results
