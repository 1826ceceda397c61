"""Discovery shim: LeRobot imports `lerobot_policy_*` distributions by name; the code lives in `lerobot_mantis`."""

import lerobot_mantis  # noqa: F401
