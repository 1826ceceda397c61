"""Scripted-expert success rate per Fetch task, and how fast `mantis-record` writes a dataset.

    .venv/bin/python benchmarks/expert_success.py [--seeds 100] [--first-seed 0] [--record-episodes 20]

Success is measured on state-only envs (no rendering; the physics is the same), recording with both cameras.
"""

import argparse
import tempfile
from pathlib import Path

from lerobot_mantis.datagen.record import record_dataset
from lerobot_mantis.envs import MULTI_OBJECT_TASKS, SUPPORTED_TASKS
from lerobot_mantis.envs.experts import expert_success_rate


def main() -> None:
    """Print the success rate of each task's expert, then the recording speed of one task."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=100, help="episodes per task")
    parser.add_argument("--first-seed", type=int, default=0, help="seed of the first episode")
    parser.add_argument("--record-task", default="FetchPickAndPlace-v4")
    parser.add_argument("--record-episodes", type=int, default=20)
    args = parser.parse_args()

    seeds = range(args.first_seed, args.first_seed + args.seeds)
    rates = {
        task: expert_success_rate(task, seeds, progress=True) for task in SUPPORTED_TASKS + MULTI_OBJECT_TASKS
    }
    for task, rate in rates.items():
        print(f"{task:24s} expert success {rate:6.1%} over seeds {seeds.start}-{seeds.stop - 1}")

    with tempfile.TemporaryDirectory() as scratch:
        root = Path(scratch) / "benchmark"
        # Keep failures too, so that every simulated frame is written and counted.
        summary = record_dataset(
            args.record_task, args.record_episodes, root, seed=args.first_seed, keep_failures=True
        )
        megabytes = sum(path.stat().st_size for path in root.rglob("*") if path.is_file()) / 1e6
    seconds = summary["seconds"]
    print(
        f"record {args.record_task}: {summary['episodes_run']} episodes, {summary['frames']} frames in "
        f"{seconds:.1f} s ({seconds / summary['episodes_run']:.2f} s/episode, {summary['frames'] / seconds:.0f} "
        f"frames/s, 128 px front + 64 px wrist), {megabytes:.1f} MB on disk"
    )


if __name__ == "__main__":
    main()
