"""Config errors that reach the screen when draccus builds the config (lerobot-train / lerobot-eval flags, a preset).

draccus turns a ValueError raised in a config's ``__post_init__`` into "Couldn't instantiate class MantisConfig
using the given arguments", and LeRobot prints only that line (lerobot-train) or a traceback ending in it
(lerobot-eval). A draccus `DecodingError` instead passes through with its message, which LeRobot prints as
``error: <message>``. So a Mantis config check raises its ValueError as a `ConfigValueError` while draccus is the
caller, and as the plain ValueError everywhere else (Python code, tests).
"""

import sys

from draccus.utils import DecodingError

PACKAGE = "lerobot_mantis"


class ConfigValueError(DecodingError):
    """An invalid config value, raised as draccus's own decoding error so that its message is what the user sees."""

    def __init__(self, message: str):
        super().__init__((), message)


def _in_package(frame) -> bool:
    name = frame.f_globals.get("__name__", "")
    return name == PACKAGE or name.startswith(f"{PACKAGE}.")


def raise_for_draccus(error: ValueError) -> None:
    """Raise `error` as a `ConfigValueError` when the config being checked is built by draccus (the first caller
    outside this package, past the config's own ``__post_init__`` and generated ``__init__``); return otherwise."""
    frame = sys._getframe(1)
    while frame is not None and _in_package(frame):
        frame = frame.f_back
    if frame is not None and frame.f_globals.get("__name__", "").startswith("draccus."):
        raise ConfigValueError(str(error)) from error
