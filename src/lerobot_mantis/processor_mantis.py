"""Pre/post-processing pipelines of the Mantis policy.

The standard LeRobot steps, in the standard order and with their registry names, so `lerobot-eval` and
`lerobot-train --policy.path` can pass their overrides: rename → batch → device → normalize, and
unnormalize → cpu. Images stay identity-normalised in [0, 1] (the Qwen processor runs with rescaling off inside the
model); actions are min-max scaled to [-1, 1] as in the official code. Prompt packing happens inside the model, so no
tokenizer step (and no tokenizer download) is part of the saved pipeline. A policy that reads the state
(``use_state``) gets a ``mantis_state_check`` step before the normalizer, which names a missing or wrongly sized
state instead of a broadcasting error in the normalizer. With ``binarize_gripper`` the postprocessor maps the gripper
dimension to two commands after un-normalising, as the official LIBERO wrapper does; it runs after temporal
ensembling, so the executed gripper command is always one of the two.
"""

from dataclasses import dataclass
from typing import Any

import torch
from lerobot.processor import (
    ObservationProcessorStep,
    PolicyAction,
    PolicyActionProcessorStep,
    PolicyProcessorPipeline,
    ProcessorStepRegistry,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)
from lerobot.utils.constants import OBS_STATE

from lerobot_mantis.configuration_mantis import MantisConfig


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
    state_check = [StateCheckStep(state_dim=config.state_dim)] if config.state_dim is not None else []
    return make_policy_processor_pipelines(
        input_steps=[
            steps.rename_observations,
            steps.add_batch_dim,
            steps.to_device,
            *state_check,
            steps.normalize,
        ],
        output_steps=[steps.unnormalize, *gripper, steps.to_cpu],
    )


def check_state_size(size: int | None, expected: int, source: str) -> None:
    """Refuse a state that `source` (the batch, the observation, a dataset) lacks or has with another size than the
    `expected` one the policy reads."""
    if size is None:
        raise ValueError(
            f"The policy reads a {expected}-d '{OBS_STATE}' (--policy.use_state=true) but the {source} has none: "
            "use a dataset/env that provides it, or train a policy with --policy.use_state=false."
        )
    if size != expected:
        raise ValueError(
            f"The {source} has a {size}-d '{OBS_STATE}' but the policy reads {expected} values (the state of the "
            "data it was trained on): use a dataset/env with the same state (same robot and task), or train a new "
            "policy (--policy.type=mantis) on this one."
        )


@ProcessorStepRegistry.register(name="mantis_state_check")
@dataclass
class StateCheckStep(ObservationProcessorStep):
    """Check the observation's state against the size the policy reads, before the normalizer broadcasts it."""

    state_dim: int

    def observation(self, observation: dict) -> dict:
        state = observation.get(OBS_STATE)
        check_state_size(None if state is None else state.shape[-1], self.state_dim, "observation")
        return observation

    def get_config(self) -> dict[str, Any]:
        return {"state_dim": self.state_dim}

    def transform_features(self, features):
        return features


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
