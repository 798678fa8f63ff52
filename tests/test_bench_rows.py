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
    from fewhug.envs import preset

    assert run_budget(Row("kitchen", "gcsl", name="bc", budget=0), 5000) == 0  # BC alone: no env steps
    assert run_budget(Row("maze", "fewhug"), 700_000) == 700_000
    assert run_budget(Row("maze", "fewhug"), None) == preset("maze")["budget_steps"] == 3_000_000
    assert run_budget(Row("four_rooms", "fewhug"), None) == 100_000  # no preset value: the dataclass default


def test_query_period_suite_rows_and_only_finished_tables_without_starting_runs(tmp_path):
    """The Fig. 3.6 suite: fewhug, closest_pick (the same method, the pick as breadcrumb) and ddl per period;
    --only-finished tables what finished in the runs folder and starts nothing."""
    import json

    from bench.run import QUERY_PERIODS, main

    rows = suite_rows("query_period", ["four_rooms"], None)
    assert [r.name for r in rows[:3]] == ["fewhug-every15", "closest_pick-every15", "ddl-every15"]
    assert len(rows) == 3 * len(QUERY_PERIODS) and rows[1].method == "fewhug"
    assert rows[1].flags[-2:] == ["--selector.goal-choice", "closest_pick"]
    assert [r.name for r in suite_rows("query_period", ["four_rooms"], ["ddl"])] == [
        f"ddl-every{p}" for p in QUERY_PERIODS]
    assert [r.name for r in suite_rows("query_period", ["four_rooms"], ["fewhug"], (100, 500))] == [
        "fewhug-every100", "fewhug-every500"]  # --query-periods: a subset, in the order given
    summary = {"seed": 1, "env_steps_to_target": 20000, "labels_to_target": 90, "wall_s_to_target": 50.0,
               "final_success_rate": 1.0, "final_distance": 0.02, "wall_s": 60.0, "labels_used": 95,
               "load_1m_mean": 2.5, "load_1m_max": 3.1, "load_1m_at_end": 97.0}
    done = tmp_path / "runs" / "four_rooms" / "closest_pick-every100" / "seed1"
    done.mkdir(parents=True)
    (done / "summary.json").write_text(json.dumps(summary))
    (done / "metrics.jsonl").write_text(json.dumps({"env_steps": 20000, "success_rate": 1.0, "labels_used": 90}))
    (tmp_path / "runs" / "four_rooms" / "fewhug-every15" / "seed0").mkdir(parents=True)  # started, unfinished
    assert main(["--suite", "query_period", "--seeds", "0", "1", "--runs-dir", str(tmp_path / "runs"),
                 "--out", str(tmp_path / "out"), "--name", "qp", "--only-finished"]) == 0
    table = json.loads((tmp_path / "out" / "qp.json").read_text())
    assert [(r["name"], r["seeds"], r["median_labels_to_target"]) for r in table["rows"]] == [
        ("closest_pick-every100", [1], 90)]
    assert table["rows"][0]["runs"][0]["curve"] == [[20000, 1.0, 90]]  # the run's evaluations, in the JSON
    # the load the run ended beside (its summary's), not the load as it was tabled
    assert table["load_average_at_run_ends"] == [97.0]
    assert "the 1-minute load average at each evaluation, averaged per run): 2.5-2.5 over 1 of 1 runs" in (
        tmp_path / "out" / "qp.md").read_text()
    assert (tmp_path / "out" / "qp_four_rooms_labels.png").stat().st_size > 0
    assert not (tmp_path / "runs" / "four_rooms" / "fewhug-every15" / "seed0" / "log.txt").exists()


def test_merge_pools_the_seeds_of_two_results_files_and_refuses_a_seed_twice(tmp_path):
    """A fourth seed run later: --merge tables every seed together, medians recomputed over all of them."""
    import json

    from bench.run import Row, aggregate, main

    def run(seed, labels):
        return {"seed": seed, "env_steps_to_target": None if labels is None else 1000 * labels,
                "labels_to_target": labels, "wall_s_to_target": None, "final_success_rate": 1.0,
                "final_distance": 0.1, "wall_s": 10.0, "labels_used": 40}

    row = Row(env="four_rooms", name="fewhug-every15", method="fewhug", flags=["--queries.every-episodes", "15"])
    paths = []
    late = {**run(3, 20), "curve": [[0, 0.0, 0], [20000, 1.0, 20]]}  # written since runs keep their curves
    for name, runs in (("a", [run(0, 10), run(1, 30), run(2, None)]), ("b", [late])):
        paths.append(tmp_path / f"{name}.json")
        paths[-1].write_text(json.dumps({"suite": "query_period", "machine": {"cpu": "cpu", "cores": 2},
                                         "target_success": 0.9, "rows": [aggregate(row, runs, 100000)]}))
    assert main(["--merge", *map(str, paths), "--out", str(tmp_path), "--name", "both"]) == 0
    (merged,) = json.loads((tmp_path / "both.json").read_text())["rows"]
    assert merged["seeds"] == [0, 1, 2, 3] and merged["reached"] == 3
    assert merged["median_labels_to_target"] == 25  # of 10, 20, 30, never
    assert merged["flags"] == row.flags and (tmp_path / "both_four_rooms_labels.png").stat().st_size > 0
    assert merged["runs"][3]["curve"] == late["curve"]  # kept, and plotted without the runs folder
    assert (tmp_path / "both_four_rooms.png").stat().st_size > 0
    assert main(["--merge", str(paths[0]), "--out", str(tmp_path), "--name", "old"]) == 0
    assert not (tmp_path / "old_four_rooms.png").exists()  # no run keeps a curve: no empty plot
    with pytest.raises(SystemExit, match="a seed twice"):
        main(["--merge", str(paths[0]), str(paths[0]), "--out", str(tmp_path), "--name", "twice"])
    variant = json.loads(paths[1].read_text())
    variant["command"] = "python -m bench.run --seeds 3 --extra --queries.stop-at-goal"
    paths[1].write_text(json.dumps(variant))
    with pytest.raises(SystemExit, match="different --extra flags"):  # seeds of one configuration only
        main(["--merge", *map(str, paths), "--out", str(tmp_path), "--name", "mixed"])


def test_bus_benchmark_rates_are_between_the_first_and_last_evaluation(tmp_path):
    """bench.bus's env steps/s and gradient samples/s come from one read of the run's metrics rows: the rate
    between the first and the last row (startup left out), and the last value."""
    import json

    from bench.bus import rates_from_metrics

    path = tmp_path / "metrics.jsonl"
    assert rates_from_metrics(path, "env_steps") == {"env_steps": (None, 0)}  # no run yet
    rows = [{"env_steps": 1000, "grad_samples": 5000, "wall_s": 10.0},
            {"env_steps": 3000, "grad_samples": 25000, "wall_s": 20.0},
            {"env_steps": 5000, "grad_samples": 45000, "wall_s": 30.0}]
    path.write_text(json.dumps(rows[0]) + "\n")
    assert rates_from_metrics(path, "env_steps") == {"env_steps": (None, 1000)}  # one row: no rate
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert rates_from_metrics(path, "env_steps", "grad_samples") == {"env_steps": (200.0, 5000),
                                                                     "grad_samples": (2000.0, 45000)}
