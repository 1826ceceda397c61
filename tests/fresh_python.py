"""Run a snippet in a fresh interpreter without MUJOCO_GL, to see what importing the plugin does to a process."""

import os
import subprocess
import sys


def run_without_mujoco_gl(code: str) -> list[str]:
    """The whitespace-split stdout of `python -c code` in a fresh interpreter whose environment lacks MUJOCO_GL."""
    env = {key: value for key, value in os.environ.items() if key != "MUJOCO_GL"}
    result = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, result.stderr[-3000:]
    return result.stdout.split()
