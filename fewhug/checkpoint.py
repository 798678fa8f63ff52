"""``OUT/checkpoint.pt``: written with a digest of its content, the previous good one kept, refused when bad.

The file is one line, ``FEWHUG-CHECKPOINT sha256 <hex digest>``, then the ``torch.save`` bytes the digest is
of. The digest is inside the file rather than beside it so that one atomic rename (``fewhug.atomic``) puts
content and digest in place together: there is never a checkpoint whose digest belongs to another one. It is
checked before anything is unpickled, so random bytes or a cut never reach ``torch.load``.

Before a new checkpoint is written, the current one (if its digest holds) is renamed to
``checkpoint.prev.pt``: a crash between the two steps leaves the previous one, never none. ``load`` refuses a
checkpoint whose digest fails, that is cut short or that holds a tensor that is not finite (a policy, Adam's
moments, a selector): ``Refused`` says why.
"""

from __future__ import annotations

import hashlib
import io
import os
from pathlib import Path

import numpy as np

from fewhug import atomic

# torch is imported where a checkpoint is written or read: the launcher uses refusal_line and imports no torch

MAGIC = b"FEWHUG-CHECKPOINT sha256 "
PREVIOUS = "checkpoint.prev.pt"
REASONS = {
    "format": "not a FewHug checkpoint with a digest (cut short before its first line, or overwritten)",
    "digest": "its content does not match its digest (damaged or cut short)",
    "unreadable": "torch could not read its content",
    "not_finite": "it holds tensors that are not finite",
    "does_not_fit": "it does not fit this run's policy",
}
"""Why a checkpoint is refused: the ``reason`` label of ``fewhug_learner_checkpoints_refused_total``."""


class Refused(ValueError):
    """A checkpoint that must not be loaded; ``reason`` is a key of ``REASONS``."""

    def __init__(self, path: Path, reason: str, detail: str = ""):
        self.path, self.reason = Path(path), reason
        super().__init__(f"{self.path.name}: {REASONS[reason]}{f' ({detail})' if detail else ''}")


def save(path: Path, state: dict) -> None:
    """Write ``state`` to ``path`` with its digest, keeping the current one (if good) as ``checkpoint.prev.pt``."""
    path = Path(path)
    import torch

    buf = io.BytesIO()  # in memory first: the digest is of these bytes, written whole below
    torch.save(state, buf)
    content = buf.getvalue()
    header = MAGIC + hashlib.sha256(content).hexdigest().encode() + b"\n"
    if path.exists() and _digest_holds(path):  # a damaged current one is replaced, never kept as the previous
        os.replace(path, path.with_name(PREVIOUS))

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            f.write(header)
            f.write(content)

    atomic.replace_whole(path, write)


def load(path: Path) -> dict:
    """The state in ``path``; raises ``Refused`` unless its digest holds and every tensor in it is finite."""
    import torch

    content = _content(path)
    try:
        # our own file (its digest held); on the CPU, so a GPU run's checkpoint loads anywhere (load_state_dict
        # moves each tensor to its parameter's device)
        state = torch.load(io.BytesIO(content), map_location="cpu", weights_only=False)
    except Exception as e:  # written by a FewHug whose classes this one no longer has
        raise Refused(path, "unreadable", f"{type(e).__name__}: {e}") from e
    bad = not_finite(state)
    if bad:
        raise Refused(path, "not_finite", ", ".join(bad[:3]) + (f" and {len(bad) - 3} more" if len(bad) > 3 else ""))
    return state


def not_finite(state, name: str = "") -> list[str]:
    """The dotted names of the floating-point tensors and arrays in ``state`` (nested dicts and lists) holding a
    NaN or an infinity. Plain numbers are not looked at (a frontier distance may rightly be infinite)."""
    import torch

    if isinstance(state, dict):
        return [bad for key, value in state.items() for bad in not_finite(value, f"{name}.{key}" if name else str(key))]
    if isinstance(state, (list, tuple)):
        return [bad for i, value in enumerate(state) for bad in not_finite(value, f"{name}.{i}" if name else str(i))]
    if torch.is_tensor(state) and state.is_floating_point() and not bool(torch.isfinite(state).all()):
        return [name]
    if isinstance(state, np.ndarray) and state.dtype.kind == "f" and not np.isfinite(state).all():
        return [name]
    return []


def refusal_line(refused: list[tuple[str, str]], source: str, details: list[str] | None = None) -> str:
    """One line: the checkpoints refused (file name, reason) and what the policy came from instead (``source``,
    as ``fewhug_learner_resumed_from`` names it). ``details``: the refusals in their own words, when known."""
    said = details or [f"{name}: {REASONS.get(reason, reason)}" for name, reason in refused]
    then = {"checkpoint": "resumed from checkpoint.pt", "previous": f"resumed from {PREVIOUS}",
            "recording": "no good checkpoint is left: the policy starts afresh and trains on the recording"}
    return "refused " + "; refused ".join(said) + f"; {then.get(source, source)}"


def _content(path: Path) -> bytes:
    data = Path(path).read_bytes()
    first, newline, content = data.partition(b"\n")
    if not newline or not first.startswith(MAGIC):
        raise Refused(path, "format")
    if hashlib.sha256(content).hexdigest().encode() != first[len(MAGIC):]:
        raise Refused(path, "digest", f"{len(data)} bytes")
    return content


def _digest_holds(path: Path) -> bool:
    try:
        _content(path)
        return True
    except (Refused, OSError):
        return False
