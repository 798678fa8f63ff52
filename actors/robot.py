"""Robot-time operation of an actor's env: control rate, operator controls, manual resets, limits.

No bus code here: ``RobotControls`` holds what operators asked (pause, resume, a latched emergency
stop, "reset done") and ``RobotClock`` wraps one env (``make_actor_env``: the configured env, so wrapped, as
``fewhug train`` and the actor node step it). The actor node feeds the controls from
the bus (``fewhug actor pause|resume|estop|clear|reset-done``, the gateway's admin page).

What ``RobotClock`` does with what the env declares (``fewhug.envs.robot_time`` lists it):

- it keeps the declared ``control_hz``: a step is sent one period after the previous one (an env
  whose driver already blocks until its tick is not delayed further), and the achieved rate and the
  late steps (more than 5 % after their tick) are reported;
- a pause or an emergency stop halts stepping before the next step: the safe action is sent once,
  the episode ends there (``EpisodeInterrupted``: the trajectory so far is kept and published), and
  the next reset waits until the actor is resumed or the stop is cleared;
- a reset of an env that declares ``reset_needs_person`` waits for an operator's "reset done";
- an episode longer than the declared ``max_episode_s`` is truncated.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable

import gymnasium as gym

from fewhug.actors.rollout import EpisodeInterrupted
from fewhug.builder import make_env
from fewhug.config import ConfigError, TrainConfig
from fewhug.envs.robot_time import RobotTime

LATE = 1.05
"""A step is late when it comes more than 5 % of a period after its tick."""


class RobotControls:
    """What the operators asked of one actor, thread-safe (set from bus callbacks, read by the env loop)."""

    def __init__(self, should_stop: Callable[[], bool] = lambda: False, on_wait: Callable[[], None] = lambda: None):
        """``should_stop``: the process is stopping (a wait ends); ``on_wait``: called while waiting (a heartbeat)."""
        self._cond = threading.Condition()
        self.paused = self.estopped = self.waiting_for_reset = False
        self._reset_done = False
        self.should_stop, self.on_wait = should_stop, on_wait

    def apply(self, action: str) -> None:
        with self._cond:
            if action == "pause":
                self.paused = True
            elif action == "resume":
                self.paused = False
            elif action == "estop":
                self.estopped = True  # latched: only "clear" lifts it
            elif action == "clear":
                self.estopped = False
            elif action == "reset_done":
                self._reset_done = self.waiting_for_reset  # only a reset that is being waited for
            else:
                raise ValueError(f"unknown actor control {action!r}")
            self._cond.notify_all()

    @property
    def halted(self) -> bool:
        return self.paused or self.estopped

    @property
    def state(self) -> str:
        if self.estopped:
            return "estopped"
        if self.paused:
            return "paused"
        return "waiting_for_reset" if self.waiting_for_reset else "running"

    def _wait(self, done: Callable[[], bool]) -> None:
        with self._cond:
            while not done():
                if self.should_stop():
                    raise EpisodeInterrupted("the actor is stopping")
                self.on_wait()
                self._cond.wait(0.2)

    def wait_until_running(self) -> None:
        self._wait(lambda: not self.halted)

    def wait_for_reset(self) -> None:
        """Block until an operator says the robot was reset (and it is not halted)."""
        with self._cond:
            self.waiting_for_reset, self._reset_done = True, False
        try:
            self._wait(lambda: self._reset_done and not self.halted)
        finally:
            with self._cond:
                self.waiting_for_reset = False


def declared(env: gym.Env, name: str, default=None):
    """What an env (or one of its wrappers) declares, if it does."""
    try:
        return env.get_wrapper_attr(name)
    except AttributeError:
        return default


class RobotClock(gym.Wrapper):
    """One env stepped in robot time under ``controls`` (see the module docstring)."""

    def __init__(self, env: gym.Env, controls: RobotControls, window: int = 50):
        super().__init__(env)
        self.controls = controls
        hz = declared(env, "control_hz")
        self.target_hz = float(hz) if hz else 0.0
        self.period = 1.0 / self.target_hz if self.target_hz else 0.0
        self.reset_needs_person = bool(declared(env, "reset_needs_person", False))
        self.safe_action = declared(env, "safe_action")
        self.max_episode_s = declared(env, "max_episode_s")
        self.late_steps = 0
        self.safe_actions_sent = 0
        self._intervals: collections.deque = collections.deque(maxlen=window)
        self._last_call: float | None = None
        self._episode_t0 = time.monotonic()

    @property
    def control_hz(self) -> float:
        """Steps per second over the last ``window`` steps within episodes."""
        return len(self._intervals) / sum(self._intervals) if self._intervals and sum(self._intervals) > 0 else 0.0

    def reset(self, **kwargs):
        self.controls.wait_until_running()
        if self.reset_needs_person:
            self.controls.wait_for_reset()
        self._last_call = None  # an episode boundary is no late step
        self._episode_t0 = time.monotonic()
        return self.env.reset(**kwargs)

    def step(self, action):
        if self.controls.halted:
            if self.safe_action is not None:
                self.env.step(self.safe_action)  # hold the robot still; not part of the trajectory
                self.safe_actions_sent += 1
            raise EpisodeInterrupted(self.controls.state)
        now = time.monotonic()
        if self._last_call is not None:
            if self.period and now - self._last_call < self.period:
                time.sleep(self._last_call + self.period - now)  # the next tick, not sooner
                now = time.monotonic()
            interval = now - self._last_call
            self._intervals.append(interval)
            if self.period and interval > LATE * self.period:
                self.late_steps += 1
        self._last_call = now
        obs, reward, terminated, truncated, info = self.env.step(action)
        if self.max_episode_s is not None and time.monotonic() - self._episode_t0 > self.max_episode_s:
            truncated = True
        return obs, reward, terminated, truncated, info


def make_actor_env(cfg: TrainConfig, controls: RobotControls | None = None) -> gym.Env:
    """An env an actor steps: the configured env, in robot time (``RobotClock``: the env's declared control
    rate, operator controls, manual resets, time limit), simulated hardware first when
    ``robot.simulate_step_s`` is set. ``controls``: the actor's ``RobotControls`` (none: never halted)."""
    env = make_env(cfg)
    step_s, manual_reset, limit_s = cfg.robot.simulate_step_s, cfg.robot.simulate_manual_reset, \
        cfg.robot.simulate_max_episode_s
    if step_s > 0:
        env = RobotTime(env, step_s, reset_needs_person=manual_reset, max_episode_s=limit_s)
    elif manual_reset or limit_s is not None:
        raise ConfigError("robot.simulate_manual_reset and robot.simulate_max_episode_s simulate hardware: "
                          "set robot.simulate_step_s too")
    return RobotClock(env, controls or RobotControls())
