"""Result files are written whole or not at all (fewhug.atomic)."""

import json

import pytest

from fewhug import atomic


def test_a_failed_write_leaves_the_old_file_whole_and_no_debris(tmp_path):
    path = tmp_path / "summary.json"
    atomic.write_json(path, {"env_steps": 1})

    def torn(tmp):
        tmp.write_text('{"env_steps": 2, "lab')  # half written, then the disk is full
        raise OSError(28, "No space left on device")

    with pytest.raises(OSError):
        atomic.replace_whole(path, torn)
    assert json.loads(path.read_text()) == {"env_steps": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]


def test_a_private_file_is_never_readable_by_others(tmp_path):
    path = tmp_path / "credentials.json"
    atomic.write_json(path, {"actor": "x"}, mode=0o600)
    assert path.stat().st_mode & 0o777 == 0o600 and json.loads(path.read_text()) == {"actor": "x"}


def test_no_result_file_is_written_in_place():
    """Every whole-file write of a result in the package goes through fewhug.atomic (logs and the
    append-only metrics.jsonl aside)."""
    import re
    from pathlib import Path

    root = Path(atomic.__file__).resolve().parent.parent
    offenders = []
    for folder in ("fewhug", "actors", "learner", "selector", "labeller_gateway", "envs"):
        for path in (root / folder).rglob("*.py"):
            for i, line in enumerate(path.read_text().splitlines(), 1):
                in_place = re.search(r"(?<!atomic)\.write_text\(|\.savefig\(|torch\.save\(", line)
                if in_place and not re.search(r"\btmp\b|\bbuf\b|probe", line):
                    offenders.append(f"{path.relative_to(root)}:{i}: {line.strip()}")
    assert offenders == []
