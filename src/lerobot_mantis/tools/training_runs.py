"""Drive `lerobot-train` / `lerobot-eval` as subprocesses and read their logs (shared by examples/ and benchmarks/)."""

import os
import re
import resource
import subprocess
import sys
from pathlib import Path

# lerobot-train's MetricsTracker line: "step:20 smpl:160 ep:3 epch:0.06 loss:1.140 grdn:1.874 ... loss_dvf:1.878".
METRIC = re.compile(r"(\w[\w/]*):(\S+)")
LOSS_LABELS = {"loss": "total", "loss_dvf": "DVF (flow matching)"}
# The action loss is an MSE on what the DiT predicts (`action_prediction_type`).
ACTION_LOSS_LABELS = {"epsilon": "action (ε-MSE)", "sample": "action (clean-chunk MSE)"}


def lerobot_env() -> dict[str, str]:
    """The environment the CLIs run in: offline hub, headless MuJoCo, unbuffered output."""
    return {
        **os.environ,
        "HF_HUB_OFFLINE": "1",
        "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
        "PYTHONUNBUFFERED": "1",
    }


# glibc raises its mmap threshold after each large free, so the frame-sized buffers lerobot-eval allocates every step
# end up carved from the heap, which fragments: a Meta-World ACT evaluation grew by ≈ 0.3 GB a minute (5.9 GB after
# 9 CPU-min). Fixed 1 MB thresholds hand such buffers back to the OS (2.9 GB after the same 9 CPU-min).
EVALUATION_ENV = {"MALLOC_MMAP_THRESHOLD_": "1048576", "MALLOC_TRIM_THRESHOLD_": "1048576"}


def run_logged(
    command: list[str],
    log_path: Path,
    cwd: Path | None = None,
    echo: bool = True,
    env: dict[str, str] | None = None,
) -> float:
    """Run a CLI (in `lerobot_env()` plus `env`), writing its output to `log_path` (and the console when `echo`);
    fail loudly on a non-zero exit.

    Returns the CPU seconds (user + system) the command used."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    if echo:
        print("$ " + " ".join(command), flush=True)
    with (
        open(log_path, "w") as log,
        subprocess.Popen(
            command,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=lerobot_env() | (env or {}),
            cwd=cwd,
        ) as process,
    ):
        log.write("$ " + " ".join(command) + "\n")
        for line in process.stdout:
            if echo:
                sys.stdout.write(line)
            log.write(line)
    if process.returncode:
        raise RuntimeError(f"{command[0]} failed with exit code {process.returncode}; see {log_path}")
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime


def parse_steps(value: str) -> int:
    """lerobot logs big step numbers as e.g. '1K'."""
    scale = {"K": 1_000, "M": 1_000_000, "B": 1_000_000_000}.get(value[-1], 1)
    return int(float(value.rstrip("KMB")) * scale)


def parse_train_log(log_path: Path | list[Path]) -> list[dict[str, float]]:
    """One dict per logged training step: `step` plus every numeric metric of the line (loss*, updt_s, data_s...).

    Several logs (a run and its resumed segments, in order) read as one."""
    text = "\n".join(p.read_text() for p in ([log_path] if isinstance(log_path, Path) else log_path))
    rows = []
    for line in text.splitlines():
        start = line.find(" step:")
        if start < 0:
            continue
        metrics = dict(METRIC.findall(line[start:]))
        row = {"step": parse_steps(metrics.pop("step"))}
        for key, value in metrics.items():
            try:
                row[key] = float(value)
            except ValueError:
                continue  # e.g. 'smpl:1K'
        rows.append(row)
    return rows


def plot_losses(
    log_path: Path | list[Path],
    out_path: Path,
    action_prediction_type: str,
    title: str = "Mantis-tiny training losses",
) -> Path | None:
    """Loss curves (every `loss*` metric) from lerobot-train's log lines (see `parse_train_log`), the action loss
    named after what the DiT predicts; None when the log has none."""
    rows = parse_train_log(log_path)
    keys = sorted(
        {key for row in rows for key in row if key.startswith("loss")}, key=lambda k: (k != "loss", k)
    )
    if not keys:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    for key in keys:
        points = [(row["step"], row[key]) for row in rows if key in row]
        labels = LOSS_LABELS | {"loss_action": ACTION_LOSS_LABELS[action_prediction_type]}
        ax.plot(*zip(*points, strict=True), label=labels.get(key, key))
    ax.set(xlabel="training step", ylabel="loss", yscale="log", title=title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out_path, dpi=120)
    plt.close(fig)
    return out_path
