"""``fewhug replay FILE...``: retrain from a recording, offline.

Reads MCAP files written by ``fewhug record`` and rebuilds what the run learned
from: the selector from the recorded label answers (first answer per question,
as the selector service uses them) and/or the policy from the recorded
trajectories (GCSL at the configured replay ratio), then evaluates the policy.
"""

from __future__ import annotations

import collections
import dataclasses
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fewhug import atomic
from fewhug.bus.codec import (
    CodecError,
    LabelAnswer,
    LearnerStatus,
    PolicyWeights,
    TrajectoryMsg,
    decode,
)
from fewhug.config import TrainConfig
from fewhug.evaluation import evaluate
from fewhug.types import Comparison

STATUS_MARGIN_NS = 10**9
"""A trajectory the learner had taken in when it sent a status is recorded before that status, give or take the
order two subscriptions' callbacks ran in (milliseconds): it is looked for up to a second after the status."""


@dataclass
class RecordingDamage:
    """What a recording could not give back (``read_recording``), counted where it can be known, never guessed:
    each count is a floor, and ``missing_trajectories`` the highest of the three ways of knowing."""

    cut_short: list[str] = field(default_factory=list)
    """Files that could not be read to their end (``FileDamage.cut_short``): what they held after is unknown."""
    damaged_chunks: int = 0
    """Chunks skipped (checksum or decompression failed); the rest of their files was read."""
    unread_trajectories: int = 0
    """Trajectories in damaged chunks, exactly: a finished file's statistics count its messages per channel."""
    unread_messages: int = 0
    """Other messages (answers, statuses, weights, ...) the same statistics count and no readable chunk held."""
    sequence_gaps: int = 0
    """Sequence numbers missing between one sender's first (0) and last recorded trajectory: each one a
    trajectory it sent that the recording lacks (or holds in a form this run refuses: ``skipped``)."""
    trajectories: int = 0
    """Distinct trajectories read, and their env steps."""
    env_steps: int = 0
    behind_trajectories: int = 0
    """The most trajectories (and env steps) a learner said it had taken in beyond what the recording holds of
    that time (``compare``: its last status in the recording, a resume's checkpoint and metrics row)."""
    behind_env_steps: int = 0

    def compare(self, reported_trajectories: int, reported_env_steps: int, held_trajectories: int,
                held_env_steps: int) -> None:
        """A learner said it had taken in ``reported_*`` when the recording held ``held_*``: it lacks the rest."""
        self.behind_trajectories = max(self.behind_trajectories, reported_trajectories - held_trajectories)
        self.behind_env_steps = max(self.behind_env_steps, reported_env_steps - held_env_steps)

    @property
    def missing_trajectories(self) -> int:
        return max(self.unread_trajectories, self.sequence_gaps, self.behind_trajectories, 0)

    @property
    def missing_env_steps(self) -> int:
        """0 when unknown: only what a learner reported counts env steps the recording does not hold."""
        return max(self.behind_env_steps, 0)

    def __bool__(self) -> bool:
        return bool(self.cut_short or self.damaged_chunks or self.missing_trajectories or self.missing_env_steps)

    def line(self) -> str:
        """The one line a resume and ``fewhug replay`` say (empty when nothing is wrong)."""
        if not self:
            return ""
        known = [how for how, n in (("the files' own statistics", self.unread_trajectories),
                                    ("the senders' sequence numbers", self.sequence_gaps),
                                    ("the learner's own counts", self.behind_trajectories))
                 if n > 0 and n == self.missing_trajectories]
        return unread_line(self.missing_trajectories, self.missing_env_steps, len(self.cut_short),
                           self.damaged_chunks) + (f"; known from {known[0]}" if known else "") + \
            (f"; cut short: {', '.join(self.cut_short)}" if self.cut_short else "")

    def as_dict(self) -> dict:
        return {"unread_trajectories": self.missing_trajectories, "unread_env_steps": self.missing_env_steps,
                "files_cut_short": self.cut_short, "damaged_chunks": self.damaged_chunks}


def unread_line(trajectories: int, env_steps: int, files_cut_short: int, damaged_chunks: int) -> str:
    """What a recording could not give back, in words (also the launcher's line, from the learner's metrics)."""
    where = ", ".join(x for x in (f"{_plural(files_cut_short, 'file')} cut short" if files_cut_short else "",
                                  f"{_plural(damaged_chunks, 'damaged chunk')} skipped" if damaged_chunks else "")
                      if x)
    if not trajectories:
        return f"the recording has {where}; no trajectory is known to be missing (what a cut file held is unknown)"
    steps = f"{env_steps} env steps" if env_steps else "their env steps unknown"
    return f"could not read at least {_plural(trajectories, 'trajectory', 'trajectories')} ({steps}) of the " \
           f"recording ({where or 'the recording lacks them'})"


def _plural(n: int, one: str, many: str | None = None) -> str:
    return f"{n} {one if n == 1 else many or one + 's'}"


def read_recording(paths: list[Path], spec=None, stats: dict | None = None
                   ) -> tuple[list[TrajectoryMsg], list[LabelAnswer], int]:
    """Trajectories and answers in the order recorded, deduplicated; also how many records failed to decode
    or (with ``spec``, the run's ``RunSpec``) do not fit the run: those are skipped, as the bus drops them.
    ``stats``, if given, gets ``max_policy_version``: the highest policy version recorded in weights or in the
    learner's statuses (-1 if none); and ``damage``: what could not be read (``RecordingDamage``)."""
    from fewhug.recorder import FileDamage

    trajs, answers, bad = {}, {}, 0
    logged: list[tuple[int, int]] = []  # (log time, env steps) of each distinct trajectory
    last_status: tuple[int, LearnerStatus] | None = None  # the learner's latest report, and when it was recorded
    max_policy_version = -1
    damage = RecordingDamage()
    seqs: dict[str, set[int]] = {}  # by sender (a seq the spec refuses is no number to trust)
    for path in paths:
        file_damage, trajectory_channels = FileDamage(), set()
        try:
            for channel, log_time, data in _messages(Path(path), file_damage):
                try:
                    msg = decode(data)
                except CodecError:
                    bad += 1
                    continue
                if isinstance(msg, TrajectoryMsg):
                    trajectory_channels.add(channel)
                if spec is not None and spec.check(msg) is not None:
                    bad += 1
                    continue
                if isinstance(msg, TrajectoryMsg) and (msg.actor_id, msg.seq) not in trajs:
                    trajs[(msg.actor_id, msg.seq)] = msg
                    seqs.setdefault(msg.actor_id, set()).add(msg.seq)
                    logged.append((log_time, msg.env_steps))
                elif isinstance(msg, LabelAnswer):
                    answers.setdefault(msg.question_id, msg)
                elif isinstance(msg, PolicyWeights):  # weights are decimated: statuses carry every version
                    max_policy_version = max(max_policy_version, msg.version)
                elif isinstance(msg, LearnerStatus):
                    max_policy_version = max(max_policy_version, msg.policy_version)
                    if last_status is None or msg.episodes >= last_status[1].episodes:
                        last_status = (log_time, msg)
        except FileNotFoundError:  # recovered meanwhile (fewhug.recorder.recover): read under its new name
            continue
        if file_damage.cut_short:
            damage.cut_short.append(Path(path).name)
        damage.damaged_chunks += file_damage.damaged_chunks
        for channel, n in file_damage.unread.items():
            if channel in trajectory_channels:
                damage.unread_trajectories += n
            else:
                damage.unread_messages += n
    damage.sequence_gaps = sum(max(s) + 1 - len(s) for s in seqs.values())
    damage.trajectories, damage.env_steps = len(logged), sum(steps for _, steps in logged)
    if last_status is not None:
        until = last_status[0] + STATUS_MARGIN_NS
        held = [steps for t, steps in logged if t <= until]
        damage.compare(last_status[1].episodes, last_status[1].env_steps, len(held), sum(held))
    if stats is not None:
        stats["max_policy_version"] = max_policy_version
        stats["damage"] = damage
    return list(trajs.values()), list(answers.values()), bad


def _messages(path: Path, damage):
    """(channel id, log time, payload) of every readable msgpack message of a recording file (not the JSON
    views, ``fewhug.views``), finished, still being written or left by a crash; ``damage``: a ``FileDamage``,
    told what could not be read (``fewhug.recorder.read_mcap``)."""
    from mcap.records import Channel, Message

    from fewhug.recorder import read_mcap

    msgpack_channels = set()
    with open(path, "rb") as f:
        for record in read_mcap(f, damage):
            if isinstance(record, Channel) and record.message_encoding == "msgpack":
                msgpack_channels.add(record.id)
            elif isinstance(record, Message) and record.channel_id in msgpack_channels:
                yield record.channel_id, record.log_time, record.data
    damage.unread = {channel: n for channel, n in damage.unread.items() if channel in msgpack_channels}


def _payloads(path: Path):
    """The msgpack payloads of a recording file (``_messages``), whatever it could not read."""
    from fewhug.recorder import FileDamage

    for _channel, _log_time, data in _messages(Path(path), FileDamage()):
        yield data


def replay(cfg: TrainConfig, paths: list[Path], what: str = "both") -> dict:
    import torch  # here, not at the top: the launcher uses unread_line and imports no torch

    from fewhug.builder import env_info, make_env
    from fewhug.bus.spec import run_spec
    from fewhug.selector.model import GoalSelector

    torch.set_num_threads(1)
    torch.manual_seed(cfg.seed)
    env = make_env(cfg)
    info = env_info(env, cfg.seed)
    read: dict = {}
    trajs, answers, bad = read_recording(paths, run_spec(cfg, info), read)
    if read["damage"]:
        print(f"fewhug replay: {read['damage'].line()}", file=sys.stderr, flush=True)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    result: dict = {"trajectories": len(trajs), "answers": len(answers), "skipped_records": bad,
                    **read["damage"].as_dict()}
    if what in ("selector", "both") and answers:
        selector = GoalSelector(info.net_goal, cfg.selector, torch.device("cpu"), seed=cfg.seed)
        for m in answers:
            left, right = (m.state_a, m.state_b) if m.left_is_a else (m.state_b, m.state_a)
            selector.labels.add(Comparison(left, right, m.goal, m.answer, m.labeller_id))
        selector.train_round(steps=cfg.selector.steps_per_round * max(1, len(answers) // 4))
        trainable = selector.labels.trainable()
        agree = [(selector.distance(np.stack([c.state_left]), c.goal)[0] < selector.distance(
            np.stack([c.state_right]), c.goal)[0]) == (c.answer == "left") for c in trainable]
        result["selector_label_agreement"] = float(np.mean(agree)) if agree else None
        state = {"selector": selector.state_dict()}
        atomic.replace_whole(out / "replayed_selector.pt", lambda tmp: torch.save(state, tmp))
    if what in ("policy", "both") and trajs:
        learner = _retrain_policy(cfg, env, info, trajs)
        ev = evaluate(learner.policy, [make_env(cfg) for _ in range(cfg.eval_episodes)],
                      seed=1_000_000 + cfg.seed * 1000)
        result.update(policy_gradient_steps=learner.version, success_rate=ev.success_rate,
                      mean_final_distance=ev.mean_final_distance)
        policy = {"learner": learner.state_dict()}
        atomic.replace_whole(out / "replayed_policy.pt", lambda tmp: torch.save(policy, tmp))
    atomic.write_json(out / "replay_summary.json", result)
    return result


def _retrain_policy(cfg: TrainConfig, env, info, trajectories: list[TrajectoryMsg]):
    """GCSL on the recorded trajectories: one step of the learner's schedule (``LearnerLoop.step``) with the
    whole recording incoming, offline: nothing is evaluated on the way and there is no budget but what was
    recorded, so every trajectory is taken in, and all the credit they earn is trained on at once. Returns the
    learner (``GCSLLearner``)."""
    import torch

    from fewhug.learner.loop import LearnerLoop, NoSelector

    offline = dataclasses.replace(cfg, budget_steps=sys.maxsize)
    learning = LearnerLoop(offline, info, env.unwrapped, None, torch.device("cpu"), np.random.default_rng(cfg.seed))
    learning.step(collections.deque(trajectories), NoSelector())
    return learning.learner
