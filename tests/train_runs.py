"""Helpers for tests that run the LeRobot CLIs in a subprocess: a tiny recorded dataset and lerobot-train args."""

import os
import subprocess
import sys
from pathlib import Path

from policy_fixtures import PRESETS

from lerobot_mantis.datagen.record import record_dataset

BIN = Path(sys.executable).parent
DATASET_REPO_ID = "local/reach-tiny"


def tiny_dataset(root: Path) -> Path:
    """Two short FetchReach episodes (12 frames each, both cameras) recorded by the scripted expert."""
    record_dataset(
        "FetchReach-v4", episodes=2, root=root, episode_length=12, keep_failures=True, progress=False
    )
    return root


def train_args(dataset_root: Path, output_dir: Path, steps: int = 2, batch_size: int = 2) -> list[str]:
    """lerobot-train arguments for the tiny preset on `dataset_root`, saving once at the end."""
    return [
        f"--policy=include {PRESETS / 'mantis_tiny.json'}",
        f"--dataset.repo_id={DATASET_REPO_ID}",
        f"--dataset.root={dataset_root}",
        f"--output_dir={output_dir}",
        f"--steps={steps}",
        f"--batch_size={batch_size}",
        f"--save_freq={steps}",
        "--log_freq=1",
        "--num_workers=0",
        "--wandb.enable=false",
    ]


def run(command: list[str], timeout: float, **env: str) -> str:
    """Run `command` with extra environment variables; return its output, failing the test with it on error."""
    result = subprocess.run(
        command,
        env={**os.environ, "TOKENIZERS_PARALLELISM": "false", **env},
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    output = result.stdout + result.stderr
    assert result.returncode == 0, f"{command[0]} exited with {result.returncode}:\n{output[-6000:]}"
    return output
