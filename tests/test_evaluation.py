"""Greedy evaluation reports the fraction of sub-tasks done on staged envs, and nothing on others."""

import numpy as np

import fewhug.envs.registry as registry
from fewhug.evaluation import evaluate


class FixedPolicy:
    def __init__(self, action):
        self.action = np.asarray(action)

    def act(self, obs, goal, greedy=False):
        return np.stack([self.action] * len(obs))


def test_flat_task_reports_no_subtask_fraction():
    result = evaluate(FixedPolicy(4), [registry.make("four_rooms") for _ in range(2)], seed=0)
    assert result.mean_subtask_fraction is None


def test_staged_task_reports_the_placed_fraction():
    env = registry.make("block_stacking")
    task = env.unwrapped
    # the fraction is blocks placed in order / 3: 0 at the start, 1 at the goal, in thirds between
    obs, _ = env.reset(seed=0)
    goal = obs["desired_goal"]
    assert task.subtask_fraction(obs["achieved_goal"], goal) == 0.0
    assert task.subtask_fraction(goal, goal) == 1.0
    # a policy that keeps picking and placing at the table centre places nothing in order
    result = evaluate(FixedPolicy(np.zeros(2, np.float32)), [env], seed=0)
    assert result.mean_subtask_fraction is not None and 0.0 <= result.mean_subtask_fraction < 1.0
    assert result.mean_subtask_fraction * 3 == round(result.mean_subtask_fraction * 3)
