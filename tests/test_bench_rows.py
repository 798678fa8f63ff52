"""The benchmark suites' rows: which runs ``python -m bench.run`` launches."""

import pytest

from bench.run import METHODS, suite_rows


def test_main_suite_defaults_to_every_method():
    assert [r.name for r in suite_rows("main", ["maze"], None)] == list(METHODS)
    assert [(r.env, r.method) for r in suite_rows("main", ["maze"], ["oracle"])] == [("maze", "oracle")]


def test_demos_suite_is_bc_alone_then_bc_plus_each_method():
    rows = suite_rows("demos", ["kitchen", "pusher_walls"], ["fewhug", "oracle"])
    assert [(r.env, r.name, r.method) for r in rows] == [
        ("kitchen", "bc", "gcsl"), ("kitchen", "bc+fewhug", "fewhug"), ("kitchen", "bc+oracle", "oracle"),
        ("pusher_walls", "bc", "gcsl"), ("pusher_walls", "bc+fewhug", "fewhug"),
        ("pusher_walls", "bc+oracle", "oracle")]
    assert rows[0].budget == 0 and rows[1].budget is None          # BC alone is evaluated at 0 env steps
    assert rows[0].flags == ["--demos.num-demos", "50"]           # the kitchen needs more demos
    assert rows[3].flags == ["--demos.num-demos", "20"]
    assert [r.name for r in suite_rows("demos", ["maze"], None)] == ["bc", "bc+fewhug"]


def test_unknown_suite_is_an_error():
    with pytest.raises(SystemExit, match="unknown suite"):
        suite_rows("nope", ["maze"], None)


def test_table_counts_seeds_that_fell_below_the_target_apart(tmp_path):
    """A seed that touched 0.9 and ended at 0.6 is "at target" but not "at target at the end"."""
    import json

    from bench.run import Row, aggregate, main

    def run(seed, hit, final):
        return {"seed": seed, "env_steps_to_target": hit, "labels_to_target": None, "wall_s_to_target": None,
                "final_success_rate": final, "final_distance": 0.1, "wall_s": 10.0}

    row = Row(env="kitchen", name="bc+oracle", method="oracle")
    agg = aggregate(row, [run(0, 0, 0.6), run(1, 0, 1.0), run(2, None, 0.0)], 30000)
    path = tmp_path / "x.json"
    path.write_text(json.dumps({"suite": "demos", "machine": {"cpu": "cpu", "cores": 2}, "target_success": 0.9,
                                "rows": [agg]}))
    assert main(["--render", str(path)]) == 0
    line = next(x for x in path.with_suffix(".md").read_text().splitlines() if x.startswith("| kitchen"))
    assert line.startswith("| kitchen | bc+oracle | 2/3 | 1/3 | ")


def test_budget_is_the_rows_then_the_flags_then_the_env_presets():
    from bench.run import Row, run_budget
    from fewhug.config import ENV_PRESETS

    assert run_budget(Row("kitchen", "gcsl", name="bc", budget=0), 5000) == 0  # BC alone: no env steps
    assert run_budget(Row("maze", "fewhug"), 700_000) == 700_000
    assert run_budget(Row("maze", "fewhug"), None) == ENV_PRESETS["maze"]["budget_steps"] == 3_000_000
    assert run_budget(Row("four_rooms", "fewhug"), None) == 100_000  # no preset value: the dataclass default
