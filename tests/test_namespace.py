"""FewHug installs one top-level package, ``fewhug``: other projects named ``envs``, ``actors``,
``learner``, ``selector`` or ``bench`` (all exist on the package index) can sit beside it."""

import subprocess
import sys
from pathlib import Path


def test_fewhug_works_beside_packages_named_like_its_folders(tmp_path):
    # what `pip install envs actors learner selector bench` leaves: those names importable first
    shadow = tmp_path / "site"
    for name in ("envs", "actors", "learner", "selector", "labeller_gateway", "bench"):
        (shadow / name).mkdir(parents=True)
        (shadow / name / "__init__.py").write_text(f"raise ImportError('this is the other {name} project')\n")
    run_dir = tmp_path / "elsewhere"  # not the repository: its folders are not on sys.path
    run_dir.mkdir()
    env = {"PYTHONPATH": str(shadow), "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}
    fewhug = [sys.executable, "-m", "fewhug.cli"]
    listed = subprocess.run([*fewhug, "envs"], cwd=run_dir, env=env, capture_output=True, text=True, timeout=120)
    assert listed.returncode == 0 and "four_rooms" in listed.stdout, listed.stderr[-2000:]
    trained = subprocess.run([*fewhug, "train", "--budget-steps", "300", "--eval-every-steps", "300",
                              "--eval-episodes", "1", "--no-progress", "--out", str(tmp_path / "run"),
                              "--policy.net.hidden-sizes", "16", "--selector.net.hidden-sizes", "16"],
                             cwd=run_dir, env=env, capture_output=True, text=True, timeout=300)
    assert trained.returncode == 0, trained.stderr[-3000:]
    assert (tmp_path / "run" / "summary.json").exists()


def test_the_wheel_ships_fewhug_alone():
    """setuptools' own view of what a wheel holds (pyproject.toml), without building one."""
    import tomllib

    cfg = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert all(p == "fewhug" or p.startswith("fewhug.") for p in cfg["packages"])
    assert "bench" not in " ".join(cfg["packages"])
