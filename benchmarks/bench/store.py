"""Where the results live under the output folder, and how they are written: atomic JSON, shared locks."""

import contextlib
import json
import os
import platform
import shutil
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


# What the repository keeps of an output folder (`--publish DIR` writes DIR/record, `--resume-from DIR` reads it):
# the result JSONs the report is built from. Checkpoints and datasets are too big to keep, so a fresh machine
# trains again only the cells that had not finished.
RECORD_PATTERNS = (
    "budget.json",
    "cells/*/*.json",
    "baselines/*.json",
    "action_error/*.json",
    "final/*.json",
    "final/cells/*.json",
)
BUDGET_LISTS = (
    "seeds",
    "ablation_seeds",
    "ablation_variants",
    "fetch_tasks",
    "metaworld_tasks",
    "language_tasks",
)


def record_paths(root: Path) -> list[Path]:
    """The result JSONs under `root` that a record keeps, relative to `root`."""
    return sorted({p.relative_to(root) for pattern in RECORD_PATTERNS for p in root.glob(pattern)})


def merge_budget(stored: dict, budget: dict) -> dict:
    """`budget` with the tasks and seeds of `stored` kept in front: a run over fewer of them keeps the others'."""
    return budget | {key: list(dict.fromkeys([*stored.get(key, []), *budget[key]])) for key in BUDGET_LISTS}


def _copy(relative_paths: list[Path], source: Path, target: Path) -> list[Path]:
    """Copy each of `relative_paths` from `source` to the same place under `target`; return them."""
    for relative in relative_paths:
        (target / relative).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(source / relative, target / relative)
    return relative_paths


def save_record(output: Path, record: Path) -> list[Path]:
    """Copy the output folder's result JSONs into `record` under the same relative paths; return those paths.

    Refuses when `record` holds results the output folder lacks, since the summary published next to it would
    silently drop them."""
    missing = sorted(set(record_paths(record)) - set(record_paths(output))) if record.exists() else []
    if missing:
        raise SystemExit(
            f"{record} holds {len(missing)} results that {output} lacks (e.g. {missing[0]}): run the harness with "
            f"--resume-from {record.parent} to merge them in, or delete them from {record} to drop them."
        )
    return _copy(record_paths(output), output, record)


def restore_record(record: Path, output: Path) -> list[Path]:
    """Copy into `output` every result of `record` it lacks (its own are newer) and merge the two budgets' task
    and seed lists; return the relative paths copied. Refuses a record of another budget."""
    if not (record / "budget.json").exists():
        raise SystemExit(f"{record} holds no budget.json: it is not a harness record (see --publish).")
    kept, own = read_json(record / "budget.json"), read_json(output / "budget.json")
    if own is not None and own["fingerprint"] != kept["fingerprint"]:
        raise SystemExit(
            f"{record} holds results of another budget ({kept['fingerprint']}) than {output} "
            f"({own['fingerprint']}): pass another --output."
        )
    copied = _copy([r for r in record_paths(record) if not (output / r).exists()], record, output)
    if own is not None:
        write_json(output / "budget.json", own | {"budget": merge_budget(kept["budget"], own["budget"])})
    return copied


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
