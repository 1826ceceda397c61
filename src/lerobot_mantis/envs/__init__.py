"""LeRobot env plugins of lerobot_mantis: importing this registers `--env.type=fetch`."""

from lerobot_mantis.envs.fetch import (
    STATE_DIMS,
    SUPPORTED_TASKS,
    FetchEnv,
    FetchPixelObservation,
    check_task,
    make_fetch_env,
)
from lerobot_mantis.envs.instructions import INSTRUCTION_SETS, INSTRUCTIONS, instruction_for

__all__ = [
    "INSTRUCTIONS",
    "INSTRUCTION_SETS",
    "STATE_DIMS",
    "SUPPORTED_TASKS",
    "FetchEnv",
    "FetchPixelObservation",
    "check_task",
    "instruction_for",
    "make_fetch_env",
]
