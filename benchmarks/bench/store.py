"""Where the results live under the output folder, and how they are written: atomic JSON, shared locks."""

import contextlib
import json
import os
import platform
from dataclasses import dataclass
from pathlib import Path

from filelock import FileLock, Timeout
from tqdm import tqdm

from .plan import Budget, Cell, Run


@contextlib.contextmanager
def exclusive(lock_path: Path, waiting_message: str):
    """Run the block while holding an exclusive lock on `lock_path`, shared by every process that names that file."""
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    lock = FileLock(lock_path, preserve_lock_file=True)
    try:
        lock.acquire(blocking=False)
    except Timeout:
        tqdm.write(waiting_message)
        lock.acquire()
    try:
        yield
    finally:
        lock.release()


def read_json(path: Path) -> dict | None:
    """The JSON at `path`, or None when it is not there (not computed yet)."""
    return json.loads(path.read_text()) if path.exists() else None


def write_json(path: Path, data: dict) -> None:
    """Write atomically, so an interrupt never leaves a truncated result that would count as finished."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=2))
    tmp.replace(path)


def action_error_path(output: Path, run: Run) -> Path:
    """The held-out action error (and select_action latency) of a run's final checkpoint."""
    return output / "action_error" / f"{run.task}__{run.name}__seed{run.seed}.json"


def machine_info() -> dict:
    """What the numbers were measured on; the load average matters on a shared machine."""
    import torch

    cpu = next(
        (
            line.split(":", 1)[1].strip()
            for line in Path("/proc/cpuinfo").read_text().splitlines()
            if "model name" in line
        ),
        platform.processor(),
    )
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "memory_gb": round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "load_average": os.getloadavg(),
    }


@dataclass
class Layout:
    """The files of one output folder holding the results of one budget."""

    output: Path
    budget: Budget

    def cell_path(self, cell: Cell) -> Path:
        """The cell's result JSON: its existence means the cell is done."""
        return self.output / "cells" / cell.suite / f"{cell.id}.json"

    def run_dir(self, run: Run) -> Path:
        """The training run's folder: train log, loss curve, checkpoints, evaluations."""
        return self.output / "runs" / run.task / run.name / f"seed{run.seed}"

    def checkpoints_dir(self, run: Run) -> Path:
        """lerobot-train's checkpoints of the run, one folder per step."""
        return self.run_dir(run) / "train" / "checkpoints"

    def dataset_root(self, task: str) -> Path:
        """The recorded demonstrations of `task`, shared by every run on it."""
        return self.output / "datasets" / task

    def final_path(self, cell: Cell) -> Path:
        """The result of a Fetch main cell's final evaluation on `final_eval_episodes` scenes."""
        return self.output / "final" / "cells" / f"{cell.id}.json"

    def speed_path(self) -> Path:
        """The speed suite's result."""
        return self.output / "cells" / "speed" / f"{self.budget.focus_task}.json"
