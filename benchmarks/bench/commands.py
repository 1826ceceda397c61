"""The CLIs the harness runs (`lerobot-train`, `lerobot-eval`, the speed probe): running them, logged, from the
repository root, and reading what they write."""

import json
import re
import statistics
import time
from pathlib import Path

from lerobot_mantis.tools.training_runs import EVALUATION_ENV, parse_train_log, plot_losses, run_logged

from .plan import REPO
from .store import read_json


def timed_run(
    command: list[str], log_path: Path, echo: bool, evaluation: bool = False
) -> tuple[float, float]:
    """Run one CLI from the repository root, its output in `log_path` (and on the console with `echo`), with
    EVALUATION_ENV for an `evaluation`; return its wall and CPU seconds. Fails loudly on a non-zero exit."""
    start = time.perf_counter()
    cpu = run_logged(command, log_path, cwd=REPO, echo=echo, env=EVALUATION_ENV if evaluation else None)
    return time.perf_counter() - start, cpu


def eval_command(bin_dir: Path) -> list[str]:
    """`mantis-eval` for every policy: lerobot-eval plus each episode's last-step success and multi-object flags
    (and, for Mantis, its model queries). `bin_dir` holds the environment's console scripts."""
    return [str(bin_dir / "mantis-eval")]


def read_eval(eval_dir: Path) -> dict:
    """Success and episode count from lerobot-eval's eval_info.json, plus the inference counts if they exist."""
    overall = json.loads((eval_dir / "eval_info.json").read_text())["overall"]
    summary = {
        "success": overall["pc_success"],
        "n_episodes": overall["n_episodes"],
        "avg_sum_reward": overall["avg_sum_reward"],
        "eval_s": overall["eval_s"],
    }
    counts = read_json(eval_dir / "inference_counts.json")
    if counts is not None:
        overall = counts["overall"]
        summary["inferences_per_episode"] = overall["mean_inferences_per_episode"]
        summary["inferences_per_step"] = overall["inferences_per_step"]
        for key in ("success_last_step", "wrong_object", "wrong_destination"):
            if overall.get(key) is not None:
                summary[key] = 100.0 * overall[key]
    return summary


def summarize_train_log(log_paths: list[Path]) -> dict:
    """Mean seconds per step (update + data loading), final loss and loss curve from a lerobot-train log and its
    resumed segments, in order."""
    rows = parse_train_log(log_paths)
    timed = rows[1:] or rows  # the first logged window includes the warm-up
    params = dict(re.findall(r"num_(learnable|total)_params=(\d+)", log_paths[0].read_text()))
    return {
        "params_m": int(params["total"]) / 1e6 if "total" in params else None,
        "trainable_params_m": int(params["learnable"]) / 1e6 if "learnable" in params else None,
        "step_s": statistics.mean(r["updt_s"] + r["data_s"] for r in timed) if timed else None,
        "final_loss": rows[-1]["loss"] if rows else None,
        "loss_curve": [{"step": r["step"], "loss": r["loss"]} for r in rows],
    }


def loss_plot(log_paths: list[Path], out_path: Path, title: str, policy_config: Path) -> str | None:
    """Plot the losses of a lerobot-train run's logs to `out_path`, the action loss named after the trained
    policy's `action_prediction_type` (read from its `policy_config` json; only Mantis logs `loss_action`); its
    path, or None when they have no loss line."""
    prediction_type = json.loads(policy_config.read_text()).get("action_prediction_type", "epsilon")
    return str(plot) if (plot := plot_losses(log_paths, out_path, prediction_type, title)) else None
