"""`summary.json`: every measured cell of an output folder in one flat, machine-readable list, one entry per
evaluated checkpoint, next to the do-nothing floor of the same scenes, and the verdict on every target. This is what `--publish` commits to the
repository (with the plots); the result tables of README.md and docs/benchmarks.md are rendered from it."""

import json
from pathlib import Path

from .plan import Run
from .results import action_error_rows
from .store import action_error_path, read_json
from .targets import judge_targets

SUMMARY_POLICIES = {
    "mantis": "mantis_tiny",
    "mantis_state": "mantis_tiny",
    "act": "act",
    "diffusion": "diffusion",
}


def reads_state(policy: str) -> bool:
    """Whether a harness policy reads the robot state: ACT and DP always do, Mantis-tiny with +state."""
    return policy != "mantis"


def summary_variant(cell: dict) -> str:
    """The schema's variant of a cell: what Mantis sees in the main suite, the DVF variant in the ablation, the
    inference mode, or the language supervision."""
    if cell["suite"] == "main":
        return "pixels" if cell["policy"] == "mantis" else "state"
    if cell["suite"] == "inference":
        return cell["inference_mode"]
    if cell["suite"] in ("instructions", "language") and cell["policy"] == "mantis":
        return "language_supervised" if cell["variant"] == "language" else "lu"
    if cell["suite"] == "language":
        return "state"
    return cell["variant"]


def _fraction(percent: float | None) -> float | None:
    return None if percent is None else percent / 100


def cell_entries(cell: dict, budget: dict, floor: float | None, select_action_ms: float | None) -> list[dict]:
    """One summary entry per evaluated checkpoint of a cell JSON (success as a fraction); the final checkpoint's
    `select_action` latency where the held-out pass timed it."""
    base = {
        "suite": cell["suite"],
        "task": cell["task"],
        "policy": SUMMARY_POLICIES[cell["policy"]],
        "variant": summary_variant(cell),
        "use_state": reads_state(cell["policy"]),
        "instruction_set": cell["instruction_set"],
        "seed": cell["seed"],
        "batch_size": budget["batch_size"],
        "n_episodes": cell["n_episodes"],
        "floor": floor,
        "train_s_per_step": cell["train"].get("step_s"),
    }
    final_step = cell["convergence"][-1]["step"] if cell["convergence"] else budget["steps"]
    return [
        base
        | {
            "steps": point["step"],
            "success": point["success"] / 100,
            "success_last_step": _fraction(point.get("success_last_step")),  # None where it was not measured
            "queries_per_episode": cell["inferences_per_episode"] if point["step"] == final_step else None,
            "wrong_object": _fraction(cell.get("wrong_object")) if point["step"] == final_step else None,
            "select_action_ms": select_action_ms if point["step"] == final_step else None,
        }
        for point in cell["convergence"]
    ]


def machine_line(info: dict) -> str:
    """A cell's `machine_info` in one line."""
    return f"{info['cpu']}, {info['cores']} cores, {info['memory_gb']} GB, torch {info['torch']}"


def build_summary(output: Path) -> dict:
    """The summary of every cell JSON under `output/cells` (the speed probe aside), with the budget they ran at."""
    budget = read_json(output / "budget.json")["budget"]
    entries, machines = [], []
    for path in sorted(p for p in (output / "cells").glob("*/*.json") if p.parent.name != "speed"):
        cell = json.loads(path.read_text())
        floor = read_json(output / "baselines" / f"do_nothing-{cell['task']}.json")
        run = Run(cell["policy"], cell["task"], cell["seed"], cell["variant"])
        held_out = read_json(action_error_path(output, run)) or {}
        entries += cell_entries(
            cell, budget, floor["success"] / 100 if floor else None, held_out.get("select_action_ms")
        )
        machines.append(machine_line(cell["machine"]))
    action_errors = [
        row | {"policy": SUMMARY_POLICIES[row["policy"]], "use_state": reads_state(row["policy"])}
        for row in action_error_rows(output)
    ]
    summary = {
        "budget": budget,
        "machine": "; ".join(dict.fromkeys(machines)),
        "cells": entries,
        "action_error": action_errors,
    }
    return summary | {"targets": judge_targets(summary)}
