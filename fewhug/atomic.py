"""Files written whole or not at all: a reader (or a crash, or a full disk) never sees half of one.

Each is written to a temporary file beside it, flushed to the disk, then renamed over the old one
(``os.replace`` is atomic on one file system). Every result file FewHug writes goes through here.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path


def replace_whole(path: Path, write: Callable[[Path], None], mode: int | None = None) -> None:
    """``write(tmp)`` writes the content to ``tmp``; it then replaces ``path`` at once (``mode``: its
    permission bits, set before any content is written)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        if mode is not None:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode))
        write(tmp)
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)  # a failed write leaves the old file, and no debris
        raise


def write_text(path: Path, text: str, mode: int | None = None) -> None:
    replace_whole(path, lambda tmp: tmp.write_text(text), mode)


def write_json(path: Path, data, mode: int | None = None) -> None:
    write_text(path, json.dumps(data, indent=2), mode)
