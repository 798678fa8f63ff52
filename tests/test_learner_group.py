"""Data-parallel GCSL (learner/group.py): two gloo members step as one learner on both batches; the group
in `fewhug run --bus.learners 2`, a member killed."""

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import torch
from helpers import free_endpoint, free_port, stop_process, wait_until

from fewhug.builder import env_info, make_env, make_policy
from fewhug.config import TrainConfig
from fewhug.learner.gcsl import GCSLLearner

MEMBER = textwrap.dedent('''
    import sys
    import numpy as np, torch
    torch.set_num_threads(1)
    from fewhug.learner.gcsl import GCSLLearner
    from fewhug.learner.group import LearnerGroup
    from fewhug.builder import env_info, make_env, make_policy
    from fewhug.config import TrainConfig
    out = sys.argv[1]
    cfg = TrainConfig(env="four_rooms")
    torch.manual_seed(int(__import__("os").environ["RANK"]))  # different inits: DDP must make them one
    group = LearnerGroup.join(torch.device("cpu"))
    policy = make_policy(cfg, env_info(make_env(cfg), 0))
    learner = GCSLLearner(policy, cfg.policy, group=group)
    batches = np.load(out + "/batches.npz")
    r = group.rank
    steps, stop = group.agree(3 + 2 * r, r == 1)  # the fewest steps, and any member's stop
    assert (steps, stop) == (3, True), (steps, stop)
    state = group.share_state({"from": "rank0"} if group.leads else None)
    assert state == {"from": "rank0"}
    for k in range(3):
        learner.step(batches[f"obs{r}_{k}"], batches[f"goal{r}_{k}"], batches[f"act{r}_{k}"])
    torch.save({"policy": policy.state_dict(), "samples": learner.samples_trained, "version": learner.version},
               f"{out}/member{r}.pt")
    group.close()
''')


def test_two_members_step_like_one_learner_on_both_batches(tmp_path):
    cfg = TrainConfig(env="four_rooms")
    rng = np.random.default_rng(0)
    info = env_info(make_env(cfg), 0)
    bs = cfg.policy.batch_size
    batches = {}
    for r in range(2):
        for k in range(3):
            batches[f"obs{r}_{k}"] = rng.uniform(-1, 1, (bs, info.obs_dim)).astype(np.float32)
            batches[f"goal{r}_{k}"] = rng.uniform(-1, 1, (bs, info.goal_dim)).astype(np.float32)
            batches[f"act{r}_{k}"] = rng.integers(0, info.action_space.n, bs)
    np.savez(tmp_path / "batches.npz", **batches)
    port = free_port()
    procs = [subprocess.Popen([sys.executable, "-c", MEMBER, str(tmp_path)], env=dict(
        os.environ, RANK=str(r), LOCAL_RANK=str(r), WORLD_SIZE="2", MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port),
        OMP_NUM_THREADS="1"), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for r in range(2)]
    try:
        for p in procs:
            out, _ = p.communicate(timeout=300)
            assert p.returncode == 0, out
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    members = [torch.load(tmp_path / f"member{r}.pt") for r in range(2)]
    # one policy: every weight the same in both members, and as many samples as both batches
    for k, v in members[0]["policy"].items():
        assert torch.equal(v, members[1]["policy"][k]), k
    assert members[0]["samples"] == 2 * 3 * bs and members[0]["version"] == 3
    # the same as one learner from rank 0's init stepping on each pair of batches joined (mean of the means)
    torch.manual_seed(0)
    policy = make_policy(cfg, info)
    single = GCSLLearner(policy, cfg.policy)
    for k in range(3):
        single.step(*(np.concatenate([batches[f"{x}0_{k}"], batches[f"{x}1_{k}"]]) for x in ("obs", "goal", "act")))
    for k, v in policy.state_dict().items():
        torch.testing.assert_close(members[0]["policy"][k], v, rtol=1e-4, atol=1e-5, msg=k)


def _members(out: Path) -> dict[int, int]:
    """rank -> pid of the learner members of the run in ``out`` (torchrun's workers)."""
    found = {}
    for proc in Path("/proc").iterdir():
        try:
            cmd = (proc / "cmdline").read_bytes().split(b"\0")
            env = dict(x.split(b"=", 1) for x in (proc / "environ").read_bytes().split(b"\0") if b"=" in x)
        except (OSError, ValueError):
            continue
        ours = b"learner" in cmd and str(out).encode() in b" ".join(cmd)
        if ours and b"RANK" in env and b"TORCHELASTIC_RUN_ID" in env:
            found[int(env[b"RANK"])] = int(proc.name)
    return found


def test_fewhug_run_with_two_learners_trains_at_the_ratio_and_survives_a_member_killed(tmp_path):
    """Held collection with a group of 2: both members train, the replay ratio met counts both members'
    batches; one member killed -9 ends the group, the supervisor restarts it whole, the run completes."""
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "fewhug.cli", "run", "--env", "four_rooms", "--actors", "1", "--seed", "0",
           "--budget-steps", "4000", "--full-budget", "--eval-every-steps", "1000", "--out", str(out),
           "--bus.connect", free_endpoint(), "--no-progress", "--bus.learners", "2",
           "--policy.net.hidden-sizes", "64", "64", "--selector.net.hidden-sizes", "64", "64",
           "--policy.replay-ratio", "20"]
    run = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        metrics = out / "metrics.jsonl"
        assert wait_until(lambda: metrics.exists() and metrics.read_text().strip(), 240), "no evaluation"
        members = _members(out)
        assert sorted(members) == [0, 1], members
        os.kill(members[1], signal.SIGKILL)
        output, _ = run.communicate(timeout=400)
    finally:
        stop_process(run)  # (a launcher stops its children, the learner group with them)
    assert run.returncode == 0, output[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["env_steps"] >= 4000
    assert summary["restarts"].get("learner", 0) >= 1, summary["restarts"]
    rows = [json.loads(line) for line in metrics.read_text().splitlines()]
    assert [r["env_steps"] for r in rows] == sorted(r["env_steps"] for r in rows)
    assert rows[-1]["replay_ratio"] >= 19.9 and rows[-1]["samples_skipped"] == 0
    log = (out / "logs" / "learner.log").read_text()
    assert log.count("rank 1 of 2 data-parallel learners") >= 2  # both lives of the group
    assert "rebuilt from the recording" in log
    assert wait_until(lambda: not _members(out), 30), _members(out)  # no member outlives the run
