"""Checks of a saved policy folder before its weights are loaded: errors that name the file and the fix, instead of
a safetensors, JSON or `load_state_dict` traceback, or an evaluation that silently runs on un-normalised inputs."""

import json
from collections.abc import Iterable
from pathlib import Path

import draccus
import torch
from huggingface_hub.constants import CONFIG_NAME
from lerobot.configs.policies import PreTrainedConfig
from lerobot.utils.constants import (
    ACTION,
    POLICY_POSTPROCESSOR_DEFAULT_NAME,
    POLICY_PREPROCESSOR_DEFAULT_NAME,
)
from safetensors import SafetensorError, safe_open

# Config fields that say where and how a policy runs, not what it is: they may differ from the checkpoint's.
RUNTIME_FIELDS = {
    "device",
    "pretrained_path",
    "use_amp",
    "push_to_hub",
    "repo_id",
    "private",
    "tags",
    "license",
}
# The saved processors next to the weights and the step each must hold for the policy to see what it was trained on.
NORMALIZING_STEPS = {
    f"{POLICY_PREPROCESSOR_DEFAULT_NAME}.json": "normalizer_processor",
    f"{POLICY_POSTPROCESSOR_DEFAULT_NAME}.json": "unnormalizer_processor",
}


def read_json(path: Path, fix: str = "restore it from the training run's checkpoint folder") -> dict:
    """The JSON object in `path`, or a ValueError naming the file and `fix`."""
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(f"{path} is not valid JSON ({error}): {fix}.") from error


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


def refuse_non_finite(tensors: Iterable[tuple[str, torch.Tensor]], where: str) -> None:
    """Refuse weights with NaN or inf values (a diverged training), naming the first such tensor; `where` says
    whose weights they are. `tensors` (on one device) is consumed one at a time, with one device sync at the end."""
    names, counts = [], []
    for name, tensor in tensors:
        if tensor.is_floating_point() and tensor.numel():
            names.append(name)
            counts.append((~tensor.isfinite()).sum())
    if not names:
        return
    bad = [(name, count) for name, count in zip(names, torch.stack(counts).tolist(), strict=True) if count]
    if bad:
        name, count = bad[0]
        raise ValueError(
            f"{where} holds NaN or inf weights: '{name}' has {count} non-finite values, and {len(bad)} of "
            f"{len(names)} tensors have some. The training diverged before they were saved: use an earlier "
            "checkpoint, or train again with a lower --policy.optimizer_lr."
        )


def check_finite_weights(model_file: Path) -> None:
    """Refuse a `model.safetensors` holding NaN or inf weights; reads one tensor at a time."""
    with safe_open(model_file, framework="pt") as weights:
        refuse_non_finite(((key, weights.get_tensor(key)) for key in weights.keys()), str(model_file))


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


def _comparable(value):
    """`value` without the private keys that diffusers adds to its configs (``_use_default_values`` is a set)."""
    if isinstance(value, dict):
        return {key: _comparable(item) for key, item in value.items() if not key.startswith("_")}
    return value


def config_changes(folder: Path, config: PreTrainedConfig) -> dict[str, tuple]:
    """{field: (value in `config`, value in the folder's config.json)} for the fields that differ, besides the
    ones that say where and how the policy runs (`RUNTIME_FIELDS`)."""
    if not (folder / CONFIG_NAME).is_file():
        return {}
    saved = read_json(folder / CONFIG_NAME)
    current = json.loads(json.dumps(draccus.encode(config)))
    return {
        key: (current[key], saved[key])
        for key in (saved.keys() & current.keys()) - RUNTIME_FIELDS
        if _comparable(current[key]) != _comparable(saved[key])
    }


def check_weight_shapes(model_file: Path, shapes: dict[str, torch.Size], config: PreTrainedConfig) -> None:
    """Refuse weights of other shapes than the policy `config` builds (`shapes`, its state dict's), naming the
    config fields that differ from the checkpoint's: an architecture field overridden at evaluation or fine-tune."""
    with safe_open(model_file, framework="pt") as weights:
        saved = {key: tuple(weights.get_slice(key).get_shape()) for key in weights.keys()}
    wrong = [key for key in saved if key in shapes and tuple(shapes[key]) != saved[key]]
    if not wrong:
        return
    key = wrong[0]
    changes = config_changes(model_file.parent, config)
    changed = ", ".join(
        f"{name}={value!r} (checkpoint: {was!r})" for name, (value, was) in sorted(changes.items())
    )
    explanation = (
        f"This config differs from the checkpoint's {CONFIG_NAME} in {changed}. A trained checkpoint keeps its "
        "architecture (sizes, layer and token counts, chunk_size): drop the override of such a field, or train a "
        "new policy with it."
        if changes
        else f"Its {CONFIG_NAME} does not describe these weights: restore it from the training run."
    )
    raise ValueError(
        f"The checkpoint {model_file.parent} does not fit the policy this config builds: '{key}' is {saved[key]} "
        f"in {model_file.name} but {tuple(shapes[key])} here ({len(wrong)} of {len(saved)} tensors differ). "
        + explanation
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
