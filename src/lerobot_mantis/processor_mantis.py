"""Pre/post-processing pipelines of the Mantis policy.

The standard LeRobot steps, in the standard order and with their registry names, so `lerobot-eval` and
`lerobot-train --policy.path` can pass their overrides: rename → batch → device → normalize, and
unnormalize → cpu. Images stay identity-normalised in [0, 1] (the Qwen processor runs with rescaling off inside the
model); actions are min-max scaled to [-1, 1] as in the official code. Prompt packing happens inside the model, so no
tokenizer step (and no tokenizer download) is part of the saved pipeline. With ``binarize_gripper`` the
postprocessor maps the gripper dimension to two commands after un-normalising, as the official LIBERO wrapper does;
it runs after temporal ensembling, so the executed gripper command is always one of the two.
"""

from dataclasses import dataclass
from typing import Any

import torch
from lerobot.processor import (
    PolicyAction,
    PolicyActionProcessorStep,
    PolicyProcessorPipeline,
    ProcessorStepRegistry,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)

from .configuration_mantis import MantisConfig


def make_mantis_pre_post_processors(
    config: MantisConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Build the (preprocessor, postprocessor) pair for a Mantis policy."""
    steps = make_default_policy_processor_steps(config, dataset_stats, normalizer_device=config.device)
    # Only the state is MEAN_STD-normalised (images are identity, actions min-max, where eps only replaces a zero
    # range), so the normalizer's eps acts as a floor on the state's std.
    steps.normalize.eps = config.state_normalization_eps
    gripper = (
        [
            GripperBinarizerStep(
                threshold=config.gripper_threshold,
                value_at_or_above=config.gripper_value_at_or_above,
                value_below=config.gripper_value_below,
            )
        ]
        if config.binarize_gripper
        else []
    )
    return make_policy_processor_pipelines(
        input_steps=[steps.rename_observations, steps.add_batch_dim, steps.to_device, steps.normalize],
        output_steps=[steps.unnormalize, *gripper, steps.to_cpu],
    )


@ProcessorStepRegistry.register(name="mantis_gripper_binarizer")
@dataclass
class GripperBinarizerStep(PolicyActionProcessorStep):
    """Replace the last action dimension (the gripper) by one of two commands, split at a threshold."""

    threshold: float = 0.5
    value_at_or_above: float = -1.0
    value_below: float = 1.0

    def action(self, action: PolicyAction) -> PolicyAction:
        gripper = action[..., -1:]
        binary = torch.where(
            gripper >= self.threshold,
            torch.full_like(gripper, self.value_at_or_above),
            torch.full_like(gripper, self.value_below),
        )
        return torch.cat([action[..., :-1], binary], dim=-1)

    def get_config(self) -> dict[str, Any]:
        return {
            "threshold": self.threshold,
            "value_at_or_above": self.value_at_or_above,
            "value_below": self.value_below,
        }

    def transform_features(self, features):
        return features
