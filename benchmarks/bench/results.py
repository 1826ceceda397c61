"""The report's data: every result JSON under the output folder aggregated over seeds (means and stds)."""

import json
import statistics
from pathlib import Path

from .plan import POLICIES
from .store import read_json


def mean_std(values: list[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (0 for a single value)."""
    return statistics.mean(values), statistics.stdev(values) if len(values) > 1 else 0.0


def mean_or_none(values: list[float | None]) -> float | None:
    """The mean of the values that are there, or None when none is."""
    present = [v for v in values if v is not None]
    return statistics.mean(present) if present else None


def by_task_and_policy(rows: list[dict]) -> tuple[list[str], list[str], dict[tuple[str, str], dict]]:
    """The tasks (first seen first) and policies (POLICIES' order) of `rows`, and each row by (task, policy)."""
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    policies = [p for p in POLICIES if any(r["policy"] == p for r in rows)]
    return tasks, policies, {(r["task"], r["policy"]): r for r in rows}


def _read_all(paths) -> list[dict]:
    """The JSONs at `paths`, in order."""
    return [json.loads(p.read_text()) for p in paths]


def build_report(output: Path) -> dict:
    """Aggregate every cell JSON under `output/cells` into the tables (means and stds over seeds)."""
    paths = sorted(p for p in (output / "cells").glob("*/*.json") if p.parent.name != "speed")
    cells = _read_all(paths)
    by_suite: dict[str, list[dict]] = {}
    for cell in cells:
        by_suite.setdefault(cell["suite"], []).append(cell)
    speed = _read_all(sorted((output / "cells" / "speed").glob("*.json")))
    baselines = _read_all(sorted((output / "baselines").glob("do_nothing-*.json")))
    constants = _read_all(sorted((output / "baselines").glob("constant_actions-*.json")))
    return {
        "budget": read_json(output / "budget.json"),
        "do_nothing": {b["task"]: b["success"] for b in baselines},
        "action_error": action_error_rows(output),
        "final": _final_rows(output),
        "constant_action_error": {c["task"]: c for c in constants},
        "main": _suite_rows(by_suite.get("main", []), ("task", "policy")),
        "ablation": _suite_rows(by_suite.get("ablation", []), ("task", "variant")),
        "inference": _suite_rows(by_suite.get("inference", []), ("task", "policy", "inference_mode")),
        "instructions": _suite_rows(by_suite.get("instructions", []), ("task", "variant", "instruction_set")),
        "language": _suite_rows(
            by_suite.get("language", []), ("task", "policy", "variant", "instruction_set")
        ),
        "speed": speed[-1] if speed else None,
        "cells": [
            {
                "id": c["id"],
                "suite": c["suite"],
                "success": c["success"],
                **c["wall_s"],
                "cpu": sum(c.get("cpu_s", {}).values()),
            }
            for c in cells
        ],
    }


def _suite_rows(cells: list[dict], keys: tuple[str, ...]) -> list[dict]:
    """One row per value of `keys` among a suite's cells: success mean and std over seeds, times, counts, curves."""
    groups: dict[tuple, list[dict]] = {}
    for cell in cells:
        groups.setdefault(tuple(cell[k] for k in keys), []).append(cell)
    rows = []
    for key, members in groups.items():
        success, success_std = mean_std([c["success"] for c in members])
        row = dict(zip(keys, key, strict=True))
        row |= {
            "success": success,
            "success_std": success_std,
            "seeds": sorted(c["seed"] for c in members),
            "n_episodes": sum(c["n_episodes"] for c in members),
            "train_step_s": mean_or_none([c["train"]["step_s"] for c in members]),
            "params_m": mean_or_none([c["train"].get("params_m") for c in members]),
            "inferences_per_episode": mean_or_none([c["inferences_per_episode"] for c in members]),
            "inferences_per_step": mean_or_none([c["inferences_per_step"] for c in members]),
            "wrong_object": mean_or_none([c.get("wrong_object") for c in members]),
            "wrong_destination": mean_or_none([c.get("wrong_destination") for c in members]),
            "convergence": _mean_curve([c["convergence"] for c in members]),
            "loss_curves": [c["train"]["loss_curve"] for c in members],
        }
        rows.append(row)
    return rows


def action_error_rows(output: Path) -> list[dict]:
    """Held-out action error per (task, policy, variant): mean and std over the seeds that have one."""
    groups: dict[tuple, list[float]] = {}
    for path in sorted((output / "action_error").glob("*.json")):
        result = json.loads(path.read_text())
        key = (result["task"], result["policy"], result["variant"])
        groups.setdefault(key, []).append(result["action_mse"])
    rows = []
    for (task, policy, variant), values in groups.items():
        mean, std = mean_std(values)
        rows.append(
            {
                "task": task,
                "policy": policy,
                "variant": variant,
                "action_mse": mean,
                "std": std,
                "seeds": len(values),
            }
        )
    return rows


def _final_rows(output: Path) -> list[dict]:
    """Final-checkpoint success per (task, policy) on the final evaluation's scenes: mean and std over seeds, with
    the do-nothing floor of those scenes."""
    groups: dict[tuple, list[dict]] = {}
    for path in sorted((output / "final" / "cells").glob("*.json")):
        result = json.loads(path.read_text())
        groups.setdefault((result["task"], result["policy"]), []).append(result)
    rows = []
    for (task, policy), members in groups.items():
        success, success_std = mean_std([m["success"] for m in members])
        rows.append(
            {
                "task": task,
                "policy": policy,
                "success": success,
                "success_std": success_std,
                "seeds": sorted(m["seed"] for m in members),
                "n_episodes": members[0]["n_episodes"],
                "step": members[0]["step"],
                "do_nothing": members[0]["do_nothing"],
            }
        )
    return rows


def _mean_curve(curves: list[list[dict]]) -> list[dict]:
    """Mean success per checkpoint step over the seeds that evaluated that step."""
    by_step: dict[int, list[float]] = {}
    for curve in curves:
        for point in curve:
            by_step.setdefault(point["step"], []).append(point["success"])
    return [{"step": step, "success": statistics.mean(v)} for step, v in sorted(by_step.items())]
