"""Per-annotator quality from stored answers: gold accuracy, oracle agreement, speed, left bias."""

from __future__ import annotations

from collections import defaultdict
from typing import Callable

import numpy as np


def closer_state(answer: str, left_is_a: bool) -> str | None:
    """'a' or 'b' (the state the annotator picked as closer), 'dont_know', or None for a timeout."""
    if answer == "left":
        return "a" if left_is_a else "b"
    if answer == "right":
        return "b" if left_is_a else "a"
    return "dont_know" if answer == "dont_know" else None


def annotator_stats(rows: list[dict], oracle: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None
                    ) -> list[dict]:
    """One summary per annotator over the answer rows of ``LabelStore.rows()``.

    ``gold_accuracy``: correct picks on gold questions (don't-know excluded); ``oracle_agreement``:
    picks that match the env's true distance (when the env has one); ``left_rate``: share of
    "left" among left/right answers (0.5 = no position bias).
    """
    by_annotator: dict[str, list[dict]] = defaultdict(list)
    for r in rows:
        by_annotator[r["annotator_id"]].append(r)
    out = []
    for annotator, items in sorted(by_annotator.items()):
        picks = [(r, closer_state(r["answer"], r["left_is_a"])) for r in items]
        decided = [(r, p) for r, p in picks if p in ("a", "b")]
        gold = [(r, p) for r, p in decided if r["gold"] in ("a", "b")]
        latencies = [r["client_latency_ms"] for r in items if r["client_latency_ms"] is not None
                     and r["answer"] != "timeout"]
        lefts = sum(r["answer"] == "left" for r, _ in decided)
        agreement = None
        if oracle is not None and decided:
            a = np.array([r["state_a"] for r, _ in decided], dtype=np.float32)
            b = np.array([r["state_b"] for r, _ in decided], dtype=np.float32)
            g = np.array([r["goal"] for r, _ in decided], dtype=np.float32)
            truth = np.where(oracle(a, g) <= oracle(b, g), "a", "b")
            agreement = float(np.mean(truth == np.array([p for _, p in decided])))
        out.append({
            "annotator_id": annotator,
            "answers": sum(p is not None for _, p in picks),
            "dont_know": sum(p == "dont_know" for _, p in picks),
            "timeouts": sum(p is None for _, p in picks),
            "late": sum(r["late"] for r in items),
            "median_latency_ms": float(np.median(latencies)) if latencies else None,
            "left_rate": lefts / len(decided) if decided else None,
            "gold_answered": len(gold),
            "gold_accuracy": (sum(r["gold"] == p for r, p in gold) / len(gold)) if gold else None,
            "oracle_agreement": agreement,
            "weight": items[0]["weight"],
        })
    return out
