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
