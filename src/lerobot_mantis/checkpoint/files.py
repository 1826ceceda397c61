"""Checks of a saved policy folder before its weights are loaded: errors that name the file and the fix, instead of
a safetensors, JSON or `load_state_dict` traceback, or an evaluation that silently runs on un-normalised inputs."""

import json
from pathlib import Path

from huggingface_hub.constants import CONFIG_NAME
from lerobot.configs.policies import PreTrainedConfig
from lerobot.utils.constants import (
    ACTION,
    POLICY_POSTPROCESSOR_DEFAULT_NAME,
    POLICY_PREPROCESSOR_DEFAULT_NAME,
)
from safetensors import SafetensorError, safe_open

# The saved processors next to the weights and the step each must hold for the policy to see what it was trained on.
NORMALIZING_STEPS = {
    f"{POLICY_PREPROCESSOR_DEFAULT_NAME}.json": "normalizer_processor",
    f"{POLICY_POSTPROCESSOR_DEFAULT_NAME}.json": "unnormalizer_processor",
}


def read_json(path: Path) -> dict:
    """The JSON object in `path`, or a ValueError naming the file."""
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(
            f"{path} is not valid JSON ({error}): restore it from the training run's checkpoint folder."
        ) from error


def check_weights_file(model_file: Path) -> None:
    """Refuse a `model.safetensors` whose header cannot be read (a truncated or foreign file)."""
    try:
        with safe_open(model_file, framework="pt") as weights:
            weights.keys()
    except (SafetensorError, OSError) as error:
        raise ValueError(
            f"{model_file} cannot be read ({error}): it is truncated or not a safetensors file; copy or download "
            "the checkpoint again."
        ) from error


def check_action_size(folder: Path, config: PreTrainedConfig) -> None:
    """Refuse weights trained for another action size than the dataset/env's, which LeRobot puts in `config`."""
    if not (folder / CONFIG_NAME).is_file():
        return
    saved = read_json(folder / CONFIG_NAME).get("output_features", {}).get(ACTION)
    size = config.output_features[ACTION].shape[0]
    if saved is not None and saved["shape"][0] != size:
        raise ValueError(
            f"The checkpoint {folder} was trained for {saved['shape'][0]}-d actions but the dataset/env's "
            f"'{ACTION}' has {size}: fine-tune on a dataset with the same action space, or train a new policy "
            "(--policy.type=mantis) on this one."
        )


def check_saved_processors(folder: Path) -> None:
    """Refuse saved processors that cannot be parsed or have lost their (un)normalizer step: without it, the policy
    would run on raw inputs or emit normalised actions and simply fail its episodes."""
    for name, step in NORMALIZING_STEPS.items():
        path = folder / name
        if not path.is_file():
            continue  # a policy saved without processors: LeRobot names a missing file itself
        steps = [entry.get("registry_name") for entry in read_json(path).get("steps", [])]
        if step not in steps:
            raise ValueError(
                f"{path} has no '{step}' step (its steps: {steps}), so the policy would not see the normalised "
                "data it was trained on: restore the file from the training run's checkpoint folder."
            )


def check_checkpoint(model_file: Path, config: PreTrainedConfig) -> None:
    """All checks of the folder holding `model_file`, as `MantisPolicy` loads it."""
    check_weights_file(model_file)
    check_action_size(model_file.parent, config)
    check_saved_processors(model_file.parent)
