"""``RobotTime``: any env made to behave like hardware, to test and measure robot-time operation.

A real robot's driver is a fixed-rate controller: a command sent between ticks takes effect at the
next tick, and ``step`` returns then. ``RobotTime`` does the same on wall clock (``step_s`` per tick),
may require a person to reset it (``reset_needs_person``), and declares what an actor reads off any
env, real or simulated (all optional; look them up with ``env.get_wrapper_attr``):

- ``control_hz``: the rate the robot expects commands at;
- ``reset_needs_person``: ``reset()`` only after an operator says the robot is back in place;
- ``safe_action``: the action that holds the robot still, sent when its actor is paused or stopped;
- ``max_episode_s``: an episode's wall-clock limit (its step limit is Gymnasium's ``max_episode_steps``).

``fewhug run --robot.simulate-step-s 0.05`` wraps every actor's env in it (the learner evaluates in
plain simulation).
"""

from __future__ import annotations

import time

import gymnasium as gym
import numpy as np


class RobotTime(gym.Wrapper):
    def __init__(self, env: gym.Env, step_s: float = 0.05, reset_needs_person: bool = False,
                 max_episode_s: float | None = None):
        super().__init__(env)
        if step_s <= 0:
            raise ValueError(f"step_s must be > 0, got {step_s}")
        self.step_s = step_s
        self.control_hz = 1.0 / step_s
        self.reset_needs_person = reset_needs_person
        self.max_episode_s = max_episode_s
        self.safe_action = _hold_still(env.action_space)
        self._t0 = time.monotonic()
        self.steps = 0
        self.safe_actions = 0
        """How many times the safe action was sent (a paused or stopped actor sends it once)."""

    def step(self, action):
        if self.safe_action is not None and np.array_equal(np.asarray(action), np.asarray(self.safe_action)):
            self.safe_actions += 1
        now = time.monotonic()
        ticks = np.floor((now - self._t0) / self.step_s) + 1  # the next tick of the robot's clock
        time.sleep(max(self._t0 + ticks * self.step_s - now, 0.0))
        self.steps += 1
        return self.env.step(action)


def _hold_still(space: gym.Space):
    """What holds a simulated robot in place: a zero box action; for discrete actions, none (the
    four-rooms agent has no 'stay' action, so a stopped actor just stops sending)."""
    if isinstance(space, gym.spaces.Box):
        return np.zeros(space.shape, space.dtype)
    return None
