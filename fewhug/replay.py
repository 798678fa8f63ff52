"""``fewhug replay FILE...``: retrain from a recording, offline.

Reads MCAP files written by ``fewhug record`` and rebuilds what the run learned
from: the selector from the recorded label answers (first answer per question,
as the selector service uses them) and/or the policy from the recorded
trajectories (GCSL at the configured replay ratio), then evaluates the policy.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader

from fewhug import atomic
from fewhug.bus.codec import (
    CodecError,
    LabelAnswer,
    LearnerStatus,
    PolicyWeights,
    TrajectoryMsg,
    decode,
    trajectory_from_msg,
)
from fewhug.config import TrainConfig
from fewhug.evaluation import evaluate
from fewhug.types import Comparison


def read_recording(paths: list[Path], spec=None, stats: dict | None = None
                   ) -> tuple[list[TrajectoryMsg], list[LabelAnswer], int]:
    """Trajectories and answers in log-time order, deduplicated; also how many records failed to decode
    or (with ``spec``, the run's ``RunSpec``) do not fit the run: those are skipped, as the bus drops them.
    ``stats``, if given, gets ``max_policy_version``: the highest policy version recorded in weights or in the
    learner's statuses (-1 if none)."""
    trajs, answers, bad = {}, {}, 0
    max_policy_version = -1
    for path in paths:
        for data in _payloads(Path(path)):
            try:
                msg = decode(data)
            except CodecError:
                bad += 1
                continue
            if spec is not None and spec.check(msg) is not None:
                bad += 1
                continue
            if isinstance(msg, TrajectoryMsg):
                trajs.setdefault((msg.actor_id, msg.seq), msg)
            elif isinstance(msg, LabelAnswer):
                answers.setdefault(msg.question_id, msg)
            elif isinstance(msg, (PolicyWeights, LearnerStatus)):  # statuses: every version, weights decimated
                max_policy_version = max(max_policy_version, msg.policy_version if isinstance(msg, LearnerStatus)
                                         else msg.version)
    if stats is not None:
        stats["max_policy_version"] = max_policy_version
    return list(trajs.values()), list(answers.values()), bad


def _payloads(path: Path):
    """Message payloads of a finished file, or every complete record of one still being
    written or left by a crash (no footer yet)."""
    from fewhug.recorder import is_complete

    with open(path, "rb") as f:
        if is_complete(path):
            for _schema, channel, record in make_reader(f).iter_messages(log_time_order=True):
                if channel.message_encoding == "msgpack":  # not the JSON views (fewhug.views)
                    yield record.data
            return
        msgpack_channels = set()
        try:
            for record in StreamReader(f, skip_magic=False).records:
                if isinstance(record, Channel) and record.message_encoding == "msgpack":
                    msgpack_channels.add(record.id)
                elif isinstance(record, Message) and record.channel_id in msgpack_channels:
                    yield record.data
        except Exception:  # the torn or still-growing tail
            return


def replay(cfg: TrainConfig, paths: list[Path], what: str = "both") -> dict:
    from fewhug.builder import env_info, make_env, make_policy, run_spec
    from fewhug.learner.gcsl import GCSLLearner
    from fewhug.learner.replay import TrajectoryBuffer
    from fewhug.selector.model import GoalSelector

    torch.set_num_threads(1)
    torch.manual_seed(cfg.seed)
    env = make_env(cfg)
    info = env_info(env, cfg.seed)
    trajs, answers, bad = read_recording(paths, run_spec(cfg, info))
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    result: dict = {"trajectories": len(trajs), "answers": len(answers), "skipped_records": bad}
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
        policy = make_policy(cfg, info)
        learner = GCSLLearner(policy, cfg.policy, seed=cfg.seed)
        buffer = TrajectoryBuffer(cfg.policy.buffer_trajectories)
        for m in trajs:
            t = trajectory_from_msg(m)
            buffer.add(t)
            learner.earn(t.env_steps)
        learner.train(buffer)
        ev = evaluate(policy, [make_env(cfg) for _ in range(cfg.eval_episodes)], seed=1_000_000 + cfg.seed * 1000)
        result.update(policy_gradient_steps=learner.version, success_rate=ev.success_rate,
                      mean_final_distance=ev.mean_final_distance)
        policy = {"learner": learner.state_dict()}
        atomic.replace_whole(out / "replayed_policy.pt", lambda tmp: torch.save(policy, tmp))
    atomic.write_json(out / "replay_summary.json", result)
    return result
