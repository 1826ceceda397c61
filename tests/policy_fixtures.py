"""Shared builders for policy tests: the tiny preset with Fetch-shaped features and synthetic batches."""

from pathlib import Path

import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.utils.constants import ACTION, OBS_STATE

from lerobot_mantis.configuration_mantis import MantisConfig

PRESETS = Path(__file__).resolve().parents[1] / "configs" / "policy"
FRONT, WRIST = "observation.images.front", "observation.images.wrist"
FRONT_SIZE, WRIST_SIZE, STATE_DIM, ACTION_DIM = 128, 64, 28, 4


def tiny_config(preset: str = "mantis_tiny.json", **overrides) -> MantisConfig:
    """A tiny preset from configs/policy/ (default: from scratch), with Fetch features and CPU device."""
    config = MantisConfig.from_preset(PRESETS / preset, **{"device": "cpu", **overrides})
    config.input_features = {
        FRONT: PolicyFeature(FeatureType.VISUAL, (3, FRONT_SIZE, FRONT_SIZE)),
        WRIST: PolicyFeature(FeatureType.VISUAL, (3, WRIST_SIZE, WRIST_SIZE)),
        OBS_STATE: PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
    }
    config.output_features = {ACTION: PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))}
    return config


def train_batch(config: MantisConfig, batch_size: int = 2, seed: int = 0) -> dict:
    """A normalised training batch shaped like LeRobot's (current + future frame, action chunk)."""
    g = torch.Generator().manual_seed(seed)
    frames = len(config.observation_delta_indices or [0])
    return {
        FRONT: torch.rand(batch_size, frames, 3, FRONT_SIZE, FRONT_SIZE, generator=g),
        WRIST: torch.rand(batch_size, frames, 3, WRIST_SIZE, WRIST_SIZE, generator=g),
        OBS_STATE: torch.randn(batch_size, frames, STATE_DIM, generator=g),
        f"{FRONT}_is_pad": torch.zeros(batch_size, frames, dtype=torch.bool),
        f"{WRIST}_is_pad": torch.zeros(batch_size, frames, dtype=torch.bool),
        ACTION: torch.rand(batch_size, config.chunk_size, ACTION_DIM, generator=g) * 2 - 1,
        f"{ACTION}_is_pad": torch.zeros(batch_size, config.chunk_size, dtype=torch.bool),
        "task": ["push the block to the red target", "move the gripper to the goal"][:batch_size]
        + ["push the block"] * max(0, batch_size - 2),
    }


def inference_batch(batch_size: int = 2, seed: int = 1) -> dict:
    """An observation as lerobot-eval hands it to select_action (4-D images, no pads, action None)."""
    g = torch.Generator().manual_seed(seed)
    return {
        FRONT: torch.rand(batch_size, 3, FRONT_SIZE, FRONT_SIZE, generator=g),
        WRIST: torch.rand(batch_size, 3, WRIST_SIZE, WRIST_SIZE, generator=g),
        OBS_STATE: torch.randn(batch_size, STATE_DIM, generator=g),
        "task": ["push the block to the red target"] * batch_size,
        ACTION: None,
    }


# The collapse watch every training step logs next to its losses.
SPREADS = ("spread_act", "spread_visual")
