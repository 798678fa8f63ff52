"""The type-check configuration in pyproject.toml ([tool.mypy]) is clean: the bus, the service base
and the role loops (the message classes are dataclasses to type checkers: typing.dataclass_transform)."""

import subprocess
import sys
from pathlib import Path


def test_mypy_is_clean_on_the_configured_files():
    root = Path(__file__).parents[1]
    proc = subprocess.run([sys.executable, "-m", "mypy", "--no-incremental"], cwd=root, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    assert "Success" in proc.stdout
