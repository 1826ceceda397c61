"""Pre/post-processing pipelines of the Mantis policy.

The standard LeRobot steps, in the standard order and with their registry names, so `lerobot-eval` and
`lerobot-train --policy.path` can pass their overrides: rename → batch → device → normalize, and
unnormalize → cpu. Images stay identity-normalised in [0, 1] (the Qwen processor runs with rescaling off inside the
model); actions are min-max scaled to [-1, 1] as in the official code. Prompt packing happens inside the model, so no
tokenizer step (and no tokenizer download) is part of the saved pipeline.
"""

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from .configuration_mantis import MantisConfig


def make_mantis_pre_post_processors(
    config: MantisConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Build the (preprocessor, postprocessor) pair for a Mantis policy."""
    return make_default_pre_post_processors(config, dataset_stats, normalizer_device=config.device)
