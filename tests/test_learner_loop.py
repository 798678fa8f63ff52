"""The learner's schedule (``LearnerLoop.step``), the one ``fewhug train``, ``fewhug replay`` and the learner node
all drive: what a step takes in, how much it trains, when it evaluates."""

import collections
import json

import numpy as np
import torch

from fewhug.builder import env_info, make_env
from fewhug.cli import parse_train_args
from fewhug.demos import demo_trajectories
from fewhug.learner.loop import SLICE_STEPS, LearnerLoop, NoSelector, StepHooks
from fewhug.reporting import RunReport
from fewhug.types import Trajectory

SMALL = ["--method", "gcsl", "--policy.net.hidden-sizes", "32", "32", "--eval-episodes", "1",
         "--policy.batch-size", "16"]


def _setup(tmp_path, *flags):
    cfg = parse_train_args(["--out", str(tmp_path), *SMALL, *flags])
    env = make_env(cfg)
    return cfg, env, env_info(env, cfg.seed)


def _loop(cfg, env, info, report=None, **kwargs) -> LearnerLoop:
    torch.manual_seed(0)  # the same initial policy in every loop a test compares
    return LearnerLoop(cfg, info, env.unwrapped, report, "cpu", np.random.default_rng(0), **kwargs)


def _trajectories(info, n: int) -> list[Trajectory]:
    """``n`` four-rooms trajectories of 5-11 steps."""
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        steps = 5 + i % 7
        xs = rng.uniform(-0.5, 0.5, (steps + 1, 2)).astype(np.float32)
        out.append(Trajectory(xs, xs.copy(), rng.integers(0, 9, steps), info.goal, env_steps=steps))
    return out


def _rows(out) -> list[dict]:
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def test_slices_train_what_one_call_on_all_the_credit_trains(tmp_path):
    """The node trains in slices of 25 steps (it serves the bus between them), fewhug train and fewhug replay
    all the credit at once: the same steps on the same batches, so the same weights."""
    cfg, env, info = _setup(tmp_path, "--policy.replay-ratio", "100")
    whole, sliced = _loop(cfg, env, info), _loop(cfg, env, info, slice_steps=SLICE_STEPS)
    trajs = _trajectories(info, 12)
    first = whole.step(collections.deque(trajs), NoSelector())
    assert first.trained > 3 * SLICE_STEPS and not first.evaluated and not first.done
    incoming = collections.deque(trajs)
    slices = [sliced.step(incoming, NoSelector()).trained]
    while slices[-1]:
        slices.append(sliced.step(incoming, NoSelector()).trained)
    assert max(slices) == SLICE_STEPS and sum(slices) == first.trained
    assert whole.learner.version == sliced.learner.version
    for name, weight in whole.policy.state_dict().items():
        assert torch.equal(weight, sliced.policy.state_dict()[name]), name


def test_held_collection_takes_in_nothing_past_a_due_evaluation_and_evaluates_what_it_trained(tmp_path):
    cfg, env, info = _setup(tmp_path, "--eval-every-steps", "50", "--policy.replay-ratio", "100")
    loop = _loop(cfg, env, info, RunReport(cfg, [make_env(cfg)], "cpu"), slice_steps=SLICE_STEPS)
    incoming = collections.deque(_trajectories(info, 20))
    taken: list[int] = []  # the env steps taken in when each trajectory was
    hooks = StepHooks(taken_in=lambda traj: taken.append(loop.env_steps))
    result = loop.step(incoming, NoSelector(), hooks=hooks)
    assert taken[-1] >= 50 and taken[-2] < 50 and len(incoming) == 20 - len(taken)  # up to the evaluation due
    assert result.trained == SLICE_STEPS and not result.evaluated
    while not result.evaluated:  # the evaluation waits until what was taken in is trained on
        assert len(incoming) == 20 - len(taken)
        result = loop.step(incoming, NoSelector(), hooks=hooks)
    row = _rows(tmp_path)[-1]
    assert row["env_steps"] == taken[-1] and row["grad_samples"] == loop.learner.samples_trained
    assert loop.learner.sample_credit < cfg.policy.batch_size
    waiting = len(incoming)
    loop.step(incoming, NoSelector(), hooks=hooks)
    assert len(incoming) < waiting  # evaluated: the next step takes in again
    stopped = loop.step(incoming, NoSelector(), stop=True)
    assert stopped.done and stopped.trained == 0


def test_decoupled_collection_takes_in_everything_and_evaluates_on_schedule(tmp_path):
    """However far training is behind: the credit beyond bus.max_backlog_steps is skipped and counted."""
    cfg, env, info = _setup(tmp_path, "--eval-every-steps", "50", "--policy.replay-ratio", "100",
                            "--bus.max-backlog-steps", "40")
    loop = _loop(cfg, env, info, RunReport(cfg, [make_env(cfg)], "cpu"), ratio_floor=0.0, slice_steps=SLICE_STEPS)
    trajs = _trajectories(info, 20)
    incoming = collections.deque(trajs)
    result = loop.step(incoming, NoSelector())
    assert not incoming and loop.env_steps == sum(t.env_steps for t in trajs)
    assert result.evaluated and result.trained == SLICE_STEPS and _rows(tmp_path)[-1]["grad_samples"] == 25 * 16
    assert loop.backlog_steps > 0 and loop.samples_skipped == (loop.env_steps - 40) * 100


def test_what_behaviour_cloning_alone_achieves_is_evaluated_before_anything_is_taken_in(tmp_path):
    cfg, env, info = _setup(tmp_path, "--demos.num-demos", "2", "--demos.pretrain-steps", "5")
    loop = _loop(cfg, env, info, RunReport(cfg, [make_env(cfg)], "cpu"), slice_steps=SLICE_STEPS)
    loop.pretrain(demo_trajectories(cfg, np.random.default_rng(0)))
    incoming = collections.deque(_trajectories(info, 3))
    result = loop.step(incoming, NoSelector())
    assert result.evaluated and len(incoming) == 3 and loop.env_steps == 0
    assert [r["env_steps"] for r in _rows(tmp_path)] == [0] and _rows(tmp_path)[0]["policy_version"] == 5
    assert not loop.step(incoming, NoSelector()).evaluated and not incoming  # then on, every eval_every_steps


def test_a_driver_hears_each_trajectory_before_the_training_and_evaluation_it_is_part_of(tmp_path):
    """fewhug train's selector takes its turn as each trajectory is taken in, so the row counts its labels;
    the node publishes after training, before the (long) evaluation."""
    cfg, env, info = _setup(tmp_path, "--eval-every-steps", "20", "--policy.replay-ratio", "100")
    loop = _loop(cfg, env, info, RunReport(cfg, [make_env(cfg)], "cpu"))
    said: list[tuple] = []  # (what was heard, the policy version then)

    class Labels:  # what fewhug train's SelectorLoop is to the learner: a version and the labels used
        version, labels_used = 0, 0

    selector = Labels()

    def taken_in(traj):
        said.append(("taken_in", loop.learner.version))
        selector.labels_used += 2

    hooks = StepHooks(taken_in=taken_in, trained=lambda: said.append(("trained", loop.learner.version)),
                      row=lambda: {"extra_column": 7}, checkpoint=lambda: said.append(("checkpoint",)) or {})
    incoming = collections.deque(_trajectories(info, 4))
    while not loop.step(incoming, selector, hooks=hooks).evaluated:
        pass
    heard = [s[0] for s in said]
    # each step: the trajectories taken in, on the policy before the step's training; then trained; the last
    # step's evaluation after all of that (its checkpoint)
    assert heard[-2:] == ["trained", "checkpoint"] and heard[0] == "taken_in"
    assert all(said[i][1] == said[i - 1][1] for i in range(1, len(said)) if heard[i] == "taken_in" == heard[i - 1])
    assert heard.count("taken_in") == loop.episodes and heard.count("trained") >= 1
    row = _rows(tmp_path)[-1]
    assert row["labels_used"] == 2 * loop.episodes and row["extra_column"] == 7  # the labels of this step too
