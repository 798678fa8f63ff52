"""What a run reports, shared by ``fewhug train`` and the distributed learner.

Evaluation rows to ``metrics.jsonl``, checkpoints (atomic, with a digest), ``summary.json`` and the
plots (learning curve; for 2-D envs the selector and oracle heatmaps).
"""

from __future__ import annotations

import json
import os
import platform
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from fewhug import atomic, checkpoint
from fewhug.config import TrainConfig, to_dict
from fewhug.evaluation import evaluate

if TYPE_CHECKING:  # the launcher's progress line is from here; it imports no torch
    import torch


def machine(device: torch.device) -> str:
    import torch

    return f"{platform.node()} {platform.machine()} {torch.get_num_threads()} torch thread(s), device {device}"


def load_1m() -> float:
    """The machine's 1-minute load average now: what the wall clock of a run was measured beside."""
    return round(os.getloadavg()[0], 2)


#: ``fewhug run``'s progress line: env steps taken in, rate, then ``progress_text`` (80 columns)
RUN_BAR_FORMAT = "{desc} {n_fmt}/{total_fmt} {rate_fmt}{postfix}"


def progress_text(success: float, labels: int, policy_version: int, selector_version: int) -> str:
    """The short status both runners' progress lines end with (fits 80 columns with the counts)."""
    policy = f"{policy_version // 1000}k" if policy_version >= 10_000 else str(policy_version)
    return f"succ {success:.2f} labels {labels} pol v{policy} sel v{selector_version}"


class RunReport:
    def __init__(self, cfg: TrainConfig, eval_envs: list, device: torch.device, resume: bool = False):
        """``resume``: keep the rows already in OUT/metrics.jsonl and append; wall clock continues."""
        self.cfg = cfg
        self.out = Path(cfg.out)
        (self.out / "plots").mkdir(parents=True, exist_ok=True)
        atomic.write_json(self.out / "config.json", to_dict(cfg))
        self.eval_envs = eval_envs
        self.device = device
        metrics_path = self.out / "metrics.jsonl"
        self.rows: list[dict] = []
        if resume and metrics_path.exists():
            lines = metrics_path.read_text().splitlines()
            for i, line in enumerate(lines):
                try:
                    self.rows.append(json.loads(line))
                except ValueError:  # a line torn by a kill mid-write: dropped, and the file rewritten whole
                    if line.strip():
                        print(f"[report] dropped a torn line {i + 1} of {metrics_path}", flush=True)
            atomic.write_text(metrics_path, "".join(json.dumps(r) + "\n" for r in self.rows))
        self.eval_env_steps = self.rows[-1]["eval_env_steps"] if self.rows else 0
        self.at_target_streak = 0
        self.t0 = time.perf_counter() - (self.rows[-1]["wall_s"] if self.rows else 0.0)
        self._metrics = metrics_path.open("a" if resume else "w")

    def wall(self) -> float:
        return time.perf_counter() - self.t0

    def evaluate(self, policy, counters: dict) -> bool:
        """Evaluate greedily on the true goal, write a row; True once it is time to stop.

        ``counters``: env_steps, episodes, labels_used, frontier_distance, policy_version,
        selector_version, grad_samples (plus anything extra, written as is).
        """
        result = evaluate(policy, self.eval_envs, seed=1_000_000 + self.cfg.seed * 1000)
        self.eval_env_steps += result.env_steps
        wall = self.wall()
        frontier = counters.get("frontier_distance", float("inf"))
        row = {"env_steps": counters["env_steps"], "episodes": counters["episodes"],
               "labels_used": counters["labels_used"], "success_rate": result.success_rate,
               "eval_env_steps": self.eval_env_steps, "mean_final_distance": round(result.mean_final_distance, 4),
               "frontier_distance": round(frontier, 4) if frontier < float("inf") else None,
               "policy_version": counters["policy_version"], "selector_version": counters["selector_version"],
               "grad_samples": counters["grad_samples"], "wall_s": round(wall, 2),
               "steps_per_s": round(counters["env_steps"] / wall, 1),
               "grad_samples_per_s": round(counters["grad_samples"] / wall, 1), "load_1m": load_1m()}
        if result.mean_subtask_fraction is not None:
            row["subtask_fraction"] = round(result.mean_subtask_fraction, 4)
        row.update({k: v for k, v in counters.items() if k not in row and k != "frontier_distance"})
        self.rows.append(row)
        self._metrics.write(json.dumps(row) + "\n")
        self._metrics.flush()
        self.at_target_streak = self.at_target_streak + 1 if result.success_rate >= self.cfg.target_success else 0
        return self.at_target_streak >= 2 and not self.cfg.full_budget

    def progress_text(self) -> str:
        r = self.rows[-1] if self.rows else None
        if r is None:
            return ""
        return progress_text(r["success_rate"], r["labels_used"], r["policy_version"], r["selector_version"])

    def checkpoint(self, state: dict) -> None:
        """OUT/checkpoint.pt, with its digest; the previous good one kept (``fewhug.checkpoint``)."""
        checkpoint.save(self.out / "checkpoint.pt",
                        {"config": to_dict(self.cfg), "progress": self.rows[-1] if self.rows else None, **state})

    def ending(self, env_steps: int) -> dict:
        """``status`` completed with the ``reason`` (its target or its budget), or stopped before either (a
        signal, an operator, a launcher that went away)."""
        cfg = self.cfg
        if self.at_target_streak >= 2 and not cfg.full_budget:
            return {"status": "completed", "reason": f"reached the target success {cfg.target_success:g} in two "
                                                     "evaluations in a row"}
        if env_steps >= cfg.budget_steps:
            return {"status": "completed", "reason": f"reached its budget of {cfg.budget_steps} env steps"}
        return {"status": "stopped", "reason": f"stopped at {env_steps} of {cfg.budget_steps} env steps, before "
                                               "its target or budget"}

    def finish(self, counters: dict, task, goal: np.ndarray, visited: np.ndarray | None,
               selector_distance: Callable | None = None, selector_version: int = 0, extra: dict | None = None) -> dict:
        """Write summary.json and the plots; returns the summary."""
        self._metrics.close()
        cfg, rows, wall = self.cfg, self.rows, self.wall()
        hit = next((r for r in rows if r["success_rate"] >= cfg.target_success), None)
        loads = [r["load_1m"] for r in rows if "load_1m" in r]  # rows of a run resumed from before may lack it
        summary = {
            "env": cfg.env, "method": cfg.method, "seed": cfg.seed, "labeller": cfg.labeller,
            "env_steps": counters["env_steps"], "episodes": counters["episodes"],
            "labels_used": counters["labels_used"],
            "final_success_rate": rows[-1]["success_rate"] if rows else 0.0,
            "best_success_rate": max((r["success_rate"] for r in rows), default=0.0),
            "final_distance": rows[-1]["mean_final_distance"] if rows else None,
            "final_subtask_fraction": rows[-1].get("subtask_fraction") if rows else None,
            "frontier_distance": rows[-1]["frontier_distance"] if rows else None,
            "env_steps_to_target": hit["env_steps"] if hit else None,
            "labels_to_target": hit["labels_used"] if hit else None,
            "wall_s_to_target": hit["wall_s"] if hit else None,
            "eval_env_steps": self.eval_env_steps,
            "wall_s": round(wall, 2),
            "steps_per_s": round(counters["env_steps"] / max(wall, 1e-9), 1),
            "machine": machine(self.device),
            "load_1m_mean": round(sum(loads) / len(loads), 2) if loads else None,
            "load_1m_max": max(loads) if loads else None,
            "load_1m_at_end": load_1m(),
            **(extra or {}),
            **self.ending(counters["env_steps"]),  # whatever the caller believed: what the counts say
        }
        atomic.write_json(self.out / "summary.json", summary)
        self._plots(task, goal, visited, selector_distance, selector_version)
        return summary

    def _plots(self, task, goal, visited, selector_distance, selector_version) -> None:
        from fewhug import plots  # matplotlib, only where plots are drawn (not in the launcher)

        cfg, out = self.cfg, self.out / "plots"
        if self.rows:
            plots.learning_curve(self.rows, out / "learning_curve.png", f"{cfg.env} / {cfg.method} / seed {cfg.seed}",
                                 cfg.target_success)
        try:
            task.heatmap_grid(2)
        except (NotImplementedError, AttributeError):
            return  # not a 2-D env
        if selector_distance is not None:
            if cfg.method == "ddl":  # its learned distance is to the pick, in steps
                title = f"dynamical distance to the pick, round {selector_version}"
                units = "learned env steps to the pick"
            else:
                title = f"learned selector v{selector_version}"
                units = "learned f(s, g): unitless, only its order matters"
            plots.distance_heatmap(task, selector_distance, goal, out / "selector_heatmap.png",
                                   f"{title} ({cfg.env})", visited, units=units)
        plots.distance_heatmap(task, task.oracle_distance, goal, out / "oracle_heatmap.png",
                               f"oracle distance ({cfg.env})", visited, units="oracle distance to the goal")
