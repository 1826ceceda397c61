"""LeRobot env plugins of lerobot_mantis: importing this registers `--env.type=fetch` and the multi-object ids."""

from lerobot_mantis.envs.fetch import (
    MULTI_OBJECT_TASKS,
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
    "MULTI_OBJECT_TASKS",
    "STATE_DIMS",
    "SUPPORTED_TASKS",
    "FetchEnv",
    "FetchPixelObservation",
    "check_task",
    "instruction_for",
    "make_fetch_env",
]
