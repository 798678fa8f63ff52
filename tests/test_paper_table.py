"""bench.paper_table: which committed result stands for each (env, method)."""

import json

from bench.paper_table import collect, table


def result(path, command, rows):
    path.write_text(json.dumps({"suite": "main", "command": command, "rows": rows}))


def row(env, name, seeds, mean):
    return {"env": env, "name": name, "seeds": seeds, "final_distance_mean": mean, "final_distance_std": 0.1}


def test_most_seeds_wins_variants_and_other_benchmarks_are_skipped(tmp_path):
    result(tmp_path / "a.json", "python -m bench.run", [row("maze", "fewhug", [0, 1, 2], 1.0),
                                                        row("maze", "fewhug-noisy", [0, 1, 2], 9.0)])
    result(tmp_path / "b.json", "python -m bench.run --seeds 0 1 2 3 4", [row("maze", "fewhug", [0, 1, 2, 3, 4], 2.0)])
    result(tmp_path / "c.json", "python -m bench.run --extra --selector.temperature 0.3",
           [row("maze", "fewhug", list(range(9)), 3.0)])
    (tmp_path / "gateway_load.json").write_text(json.dumps({"acked": 10}))
    cells = collect(tmp_path)
    assert set(cells) == {("maze", "fewhug")}
    assert cells[("maze", "fewhug")]["final_distance_mean"] == 2.0 and cells[("maze", "fewhug")]["source"] == "b.json"
    assert "| maze | 2.000 ± 0.100 | 5 | b.json |" in table(cells)


def test_superseded_results_are_skipped(tmp_path):
    result(tmp_path / "a.json", "python -m bench.run", [row("block_stacking", "oracle", [0, 1, 2], 0.1)])
    old = {"suite": "main", "command": "python -m bench.run", "superseded_by": "a.json (the preset changed)",
           "rows": [row("block_stacking", "oracle", [0, 1, 2, 3], 2.0), row("block_stacking", "fewhug", [0], 3.0)]}
    (tmp_path / "a_old.json").write_text(json.dumps(old))
    cells = collect(tmp_path)
    assert set(cells) == {("block_stacking", "oracle")} and cells[("block_stacking", "oracle")]["source"] == "a.json"


def test_a_superseded_row_is_skipped_and_the_rest_of_its_file_kept(tmp_path):
    """One method of a file rerun since (human_preferences, normalised): the new file's row even though it
    sorts after the old one, and the old file's other rows stay."""
    old = {"suite": "main", "command": "python -m bench.run",
           "superseded_rows": {"human_preferences": "z_new.json (its reward is normalised since)"},
           "rows": [row("pusher_walls", "human_preferences", [0, 1, 2, 3], 0.9),
                    row("pusher_walls", "ppo_dense", [0, 1, 2, 3], 0.3)]}
    (tmp_path / "a_ppo.json").write_text(json.dumps(old))
    new = [row("pusher_walls", "human_preferences", [0, 1, 2, 3], 0.4)]
    result(tmp_path / "z_new.json", "python -m bench.run", new)
    cells = collect(tmp_path)
    assert cells[("pusher_walls", "human_preferences")]["source"] == "z_new.json"
    assert cells[("pusher_walls", "human_preferences")]["final_distance_mean"] == 0.4
    assert cells[("pusher_walls", "ppo_dense")]["source"] == "a_ppo.json"


def test_seeds_of_variants_merged_into_one_file_are_skipped_too(tmp_path):
    """A merge's own command has no --extra; the commands of the files it merged do."""
    result(tmp_path / "a.json", "python -m bench.run", [row("four_rooms", "fewhug", [0, 1, 2], 0.1)])
    merged = {"suite": "main", "command": "python -m bench.run --merge x.json y.json --name both",
              "merged_commands": ["python -m bench.run --seeds 0 --extra --queries.stop-at-goal"] * 2,
              "rows": [row("four_rooms", "fewhug", list(range(20)), 5.0)]}
    (tmp_path / "both.json").write_text(json.dumps(merged))
    assert collect(tmp_path)[("four_rooms", "fewhug")]["source"] == "a.json"
