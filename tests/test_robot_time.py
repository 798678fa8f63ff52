"""Robot-time operation: any env made to behave like hardware (RobotTime, 50 ms per step) keeps its
control rate under an actor; operators pause, resume, stop at once (latched) and confirm manual resets;
an episode cut by an operator is kept, not lost."""

import json
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from helpers import free_endpoint, stop_process, wait_until

from fewhug.actors.robot import RobotClock, RobotControls, make_actor_env
from fewhug.actors.rollout import EpisodeInterrupted, ExplorationActor
from fewhug.cli import parse_train_args
from fewhug.envs.robot_time import RobotTime

STEP_S = 0.05


def robot(controls: RobotControls, *flags: str) -> ExplorationActor:
    cfg = parse_train_args(["--robot.simulate-step-s", str(STEP_S), *flags])
    return ExplorationActor(make_actor_env(cfg, controls), cfg.exploration, np.random.default_rng(0), seed=0)


def test_the_declared_control_rate_is_kept_and_reported():
    """Steps never come sooner than one period apart (the env's driver need not pace itself), and what is
    reported is what happened. (Whether the rate holds within 5 % on a busy machine is measured by
    bench.robot_time, not asserted here.)"""
    from fewhug import envs

    plain = envs.make("four_rooms")
    plain.unwrapped.control_hz = 1 / STEP_S  # declared by the env; this driver returns at once
    clock = RobotClock(plain, RobotControls())
    actor = ExplorationActor(clock, parse_train_args([]).exploration, np.random.default_rng(0), seed=0)
    assert clock.target_hz == pytest.approx(1 / STEP_S)
    t0 = time.monotonic()
    trajectory = actor.run_episode(None, None, 30)
    steps = trajectory.env_steps
    assert time.monotonic() - t0 >= (steps - 1) * STEP_S * 0.99  # paced, not as fast as it can
    intervals = list(clock._intervals)
    assert len(intervals) == steps - 1 and min(intervals) >= STEP_S * 0.99
    assert clock.control_hz == pytest.approx(len(intervals) / sum(intervals)) and clock.control_hz <= 1.01 / STEP_S
    assert clock.late_steps == sum(i > 1.05 * STEP_S for i in intervals)
    # on simulated hardware (RobotTime returns at its clock's next tick) the actor adds no wait of its own
    hardware = robot(RobotControls())
    hardware.run_episode(None, None, 20)
    assert hardware.env.control_hz <= 1.01 / STEP_S and hardware.env.target_hz == pytest.approx(1 / STEP_S)


def test_a_pause_ends_the_episode_at_once_keeps_it_and_holds_the_next_reset():
    controls = RobotControls()
    actor = robot(controls)
    hardware = actor.env.env
    at_pause = []
    # the count read after the pause: a timer thread descheduled in between cannot widen the gap
    threading.Timer(0.5, lambda: (controls.apply("pause"), at_pause.append(hardware.steps))).start()
    cut = actor.run_episode(None, None, 200)
    assert hardware.steps - at_pause[0] <= 1  # halted within the step in progress
    assert cut.env_steps == hardware.steps and len(cut.actions) <= cut.env_steps < 200  # what it did is kept
    threading.Timer(1.0, controls.apply, ["resume"]).start()
    t0 = time.monotonic()
    actor.run_episode(None, None, 2)
    assert time.monotonic() - t0 >= 0.9  # the next episode waited for the resume


def test_an_emergency_stop_is_latched_until_cleared_and_sends_the_safe_action_once():
    controls = RobotControls()
    actor = robot(controls)
    hardware = actor.env.env
    assert isinstance(hardware, RobotTime)
    actor.env.safe_action = 0  # (four rooms has no 'stay' action; here action 0 plays the robot's brake)
    actor.env.reset(seed=0)
    controls.apply("estop")
    with pytest.raises(EpisodeInterrupted):
        actor.env.step(1)
    controls.apply("resume")  # not enough: only clear lifts an emergency stop
    assert controls.halted and controls.state == "estopped"
    done = threading.Event()
    threading.Thread(target=lambda: (actor.run_episode(None, None, 2), done.set()), daemon=True).start()
    assert not done.wait(1.0)
    controls.apply("clear")
    assert done.wait(10.0)
    assert actor.env.safe_actions_sent == 1


def test_a_reset_that_needs_a_person_waits_for_reset_done():
    controls = RobotControls()
    actor = robot(controls, "--robot.simulate-manual-reset")
    done = threading.Event()
    threading.Thread(target=lambda: (actor.run_episode(None, None, 2), done.set()), daemon=True).start()
    assert wait_until(lambda: controls.state == "waiting_for_reset", 10)
    assert not done.wait(0.5)
    controls.apply("reset_done")
    assert done.wait(10.0) and controls.state == "running"
    controls.apply("reset_done")  # a confirmation nobody waits for is not kept for later
    assert not controls._reset_done


def test_an_episode_longer_than_its_time_limit_is_truncated():
    actor = robot(RobotControls(), "--robot.simulate-max-episode-s", "0.5")
    trajectory = actor.run_episode(None, None, 1000)
    # a 20 Hz clock takes at most 11 steps in 0.5 s, and the step that passes the limit ends the episode
    assert trajectory.env_steps <= 0.5 / STEP_S + 2


def _actor_cmd(out, *args):
    proc = subprocess.run([sys.executable, "-m", "fewhug.cli", "actor", *args, "--config",
                           str(out / "run_config.json")], capture_output=True, text=True, timeout=60)
    return proc.returncode, proc.stdout, proc.stderr


def test_operators_pause_stop_and_reset_robot_time_actors_of_a_live_run_and_nothing_is_lost(tmp_path):
    """fewhug run, 2 actors on simulated hardware (50 ms per step) whose resets need a person. The test is
    the operator: `fewhug actor reset-done`, `pause`, `resume`, `estop`, `clear`, `status`."""
    from fewhug.bus.access import read_credentials
    from fewhug.bus.codec import ActorControl, TrajectoryMsg
    from fewhug.bus.keys import KeySpace
    from fewhug.bus.session import Bus, zenoh_config

    out, endpoint = tmp_path / "run", free_endpoint()
    launcher = subprocess.Popen(
        [sys.executable, "-m", "fewhug.cli", "run", "--env", "four_rooms", "--actors", "2", "--budget-steps", "100000",
         "--eval-every-steps", "50000", "--out", str(out), "--bus.connect", endpoint, "--bus.run-id", "robot",
         "--no-progress", "--robot.simulate-step-s", str(STEP_S), "--robot.simulate-manual-reset",
         "--policy.net.hidden-sizes", "64", "64", "--selector.net.hidden-sizes", "64", "64"],
        stdout=subprocess.DEVNULL, stderr=open(tmp_path / "run.log", "w"))
    bus = None
    person_done = threading.Event()
    try:
        assert wait_until(lambda: (out / "credentials.json").exists() and (out / "run_config.json").exists(), 60)
        creds, keys = read_credentials(out / "credentials.json"), KeySpace("robot")
        bus = Bus(keys, zenoh_config("client", connect=endpoint, connect_timeout_s=30,
                                     user=creds.login("operator")))  # the person is one
        seen: list = []
        controls: list = []
        bus.subscribe(keys.all_trajectories, lambda k, m: seen.append(m), reliable=True)
        bus.subscribe(keys.actor_control, lambda k, m: controls.append(m))

        def states() -> dict:
            return {s.actor_id: s for s in bus.query_all(keys.all_actor_states, timeout=1.0)}

        def from_actor(name: str) -> list:
            return [m for m in seen if m.actor_id.startswith(name + "@")]

        # both robots wait for a person at their first reset; only the one confirmed goes on
        assert wait_until(lambda: {a: s.state for a, s in states().items()} ==
                          {"actor-0": "waiting_for_reset", "actor-1": "waiting_for_reset"}, 240), \
            (tmp_path / "run.log").read_text()[-3000:]
        code, said, err = _actor_cmd(out, "reset-done", "actor-0")
        assert code == 0 and "actor-0: " in said, err
        assert wait_until(lambda: from_actor("actor-0"), 120)
        assert not from_actor("actor-1") and states()["actor-1"].state == "waiting_for_reset"

        # from here a "person" confirms every reset at once, and the robots collect

        def person() -> None:
            while not person_done.is_set():
                for a, s in states().items():
                    if s.state == "waiting_for_reset":
                        bus.publish(keys.actor_control, ActorControl("reset_done", a, "test-person"), block=True)
                time.sleep(0.1)

        threading.Thread(target=person, daemon=True).start()
        assert wait_until(lambda: len(from_actor("actor-1")) >= 2 and len(from_actor("actor-0")) >= 3, 240)
        rates = {a: s.control_hz for a, s in states().items()}
        assert all(0 < r <= 1.01 / STEP_S for r in rates.values()), rates  # (how close: bench.robot_time)

        # pause every actor: they halt within a step, their cut episodes are published, then nothing more
        def quiet(for_s: float) -> int:
            """Wait until no trajectory arrived for ``for_s`` (the cut episodes in flight have landed)."""
            last, since = len(seen), time.monotonic()
            while time.monotonic() - since < for_s:
                time.sleep(0.1)
                if len(seen) != last:
                    last, since = len(seen), time.monotonic()
            return last

        code, said, err = _actor_cmd(out, "pause")
        assert code == 0 and said.count(": paused") == 2, (said, err)
        count = quiet(5.0)
        time.sleep(3.0)  # absence within a bound: 60 robot steps' time
        assert len(seen) == count
        assert _actor_cmd(out, "resume")[0] == 0
        assert wait_until(lambda: len(seen) > count, 60)

        # the emergency stop: every actor at once, latched (resume does not lift it), until cleared
        code, said, err = _actor_cmd(out, "estop")
        assert code == 0 and said.count(": estopped") == 2, (said, err)
        assert _actor_cmd(out, "resume")[0] == 0 and {s.state for s in states().values()} == {"estopped"}
        count = quiet(5.0)
        time.sleep(3.0)
        assert len(seen) == count
        code, said, _ = _actor_cmd(out, "clear")
        assert code == 0 and ": estopped" not in said
        assert wait_until(lambda: len(seen) > count, 60)
        person_done.set()

        # nothing lost: each actor's trajectories are numbered without a gap; every control was recorded
        for name in ("actor-0", "actor-1"):
            seqs = sorted(m.seq for m in from_actor(name))
            assert seqs == list(range(len(seqs))), (name, seqs)
        assert {c.action for c in controls} >= {"reset_done", "pause", "resume", "estop", "clear"}
        assert all(isinstance(m, TrajectoryMsg) for m in seen)
    finally:
        person_done.set()
        time.sleep(0.3)  # (the person's last query ends before its session closes)
        if bus is not None:
            bus.close()
        stop_process(launcher)
    # the controls are in the recording, with the operator who sent them
    from mcap.reader import make_reader

    recorded = []
    for path in (out / "mcap").glob("*.mcap"):
        with open(path, "rb") as f:
            recorded += [json.loads(m.data) for _, ch, m in make_reader(f).iter_messages()
                         if ch.topic == "fewhug/robot/control/actor/view"]
    assert {r["action"] for r in recorded} >= {"pause", "estop", "clear"}
    assert all(r["operator"] for r in recorded)
