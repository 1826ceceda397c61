"""Mantis (Disentangled Visual Foresight VLA) for LeRobot, with MuJoCo Fetch envs.

Importing the package registers the `mantis` policy type and the `fetch` env type; the model code is imported lazily
by LeRobot's factory (`modeling_mantis`, `processor_mantis`).
"""

from . import envs  # noqa: F401  (registers --env.type=fetch)
from .configuration_mantis import MantisConfig

__all__ = ["MantisConfig"]
