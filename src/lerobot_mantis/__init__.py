"""Mantis (Disentangled Visual Foresight VLA) for LeRobot, with MuJoCo Fetch envs.

Importing the package registers the `mantis` policy type, the `fetch` env type and Mantis's processor step (saved
pipelines name it, so it must be registered before one is loaded); the model code is imported lazily by LeRobot's
factory (`modeling_mantis`).
"""

from lerobot_mantis.configuration_mantis import MantisConfig
from lerobot_mantis.processor_mantis import GripperBinarizerStep  # noqa: F401  (registers mantis_gripper_binarizer)

from . import envs  # noqa: F401  (registers --env.type=fetch)

__all__ = ["MantisConfig"]
