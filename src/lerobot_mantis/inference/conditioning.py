"""How much the policy's actions depend on what it is shown: the measures that tell a collapsed backbone apart.

`relative_spread` is logged by every training step (`spread_act`, `spread_visual` in lerobot-train's log line);
`conditioning_report` is what `benchmarks/conditioning.py` prints for a checkpoint and a dataset.
"""

from dataclasses import replace

import torch
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor

# The probes that roll one field (or field pair) of the backbone's output before the action head, the rest kept.
HEAD_INPUT_PROBES = {
    "act_states": ("action_states",),
    "visual_skip": ("visual_tokens",),
    "wrist_skip": ("wrist_tokens",),
    "instruction_skip": ("instruction_states", "instruction_valid"),
}
# The probes that roll one input of the policy (the backbone runs again on it).
INPUT_PROBES = ("images", "primary_image", "wrist_image", "instruction", "state")
PROBES = (*HEAD_INPUT_PROBES, *INPUT_PROBES)


def relative_spread(x: Tensor) -> float:
    """Across-batch relative std of a (B, ...) representation: ‖std over the batch‖ / ‖batch mean‖. It falls
    towards 0 when the representation stops depending on the sample (a collapse); 0 for a batch of one."""
    if x.shape[0] < 2:
        return 0.0
    x = x.detach().float().flatten(1)
    return float(x.std(0).norm() / x.mean(0).norm().clamp_min(1e-12))


def _roll(values, shift: int = 1):
    """The batch rotated by `shift` samples (a tensor along dim 0, or a list)."""
    if isinstance(values, Tensor):
        return values.roll(shift, 0)
    return list(values[-shift:]) + list(values[:-shift])


def _absent_probes(policy) -> dict[str, str]:
    """The probes of paths or inputs this policy does not have, with the reason."""
    config = policy.config
    primary, wrist = config.camera_keys
    absent = {}
    if not config.action_visual_skip:
        absent["visual_skip"] = "action_visual_skip is off"
    if not (config.action_visual_skip and config.action_wrist_skip and wrist is not None):
        absent["wrist_skip"] = (
            "the head reads no wrist tokens (action_visual_skip, action_wrist_skip, wrist camera)"
        )
    if config.action_instruction_tokens == 0:
        absent["instruction_skip"] = "action_instruction_tokens is 0"
    if wrist is None:
        absent["wrist_image"] = "the policy reads no wrist camera"
    if not config.use_state:
        absent["state"] = "use_state is off"
    return absent


def _rolled_inputs(policy, inputs: dict, probe: str) -> dict:
    """The batch with the input of `probe` (one of INPUT_PROBES) rolled across the batch."""
    primary, wrist = policy.config.camera_keys
    keys = {
        "images": [key for key in (primary, wrist) if key is not None],
        "primary_image": [primary],
        "wrist_image": [wrist],
        "instruction": ["task"],
        "state": [OBS_STATE],
    }[probe]
    return {**inputs, **{key: _roll(inputs[key]) for key in keys}}


@torch.no_grad()
def conditioning_report(policy, batch: dict, seed: int = 0, probes: tuple[str, ...] = PROBES) -> dict:
    """Sensitivity of the predicted action chunk to each of its inputs, on one normalised batch with ground-truth
    action chunks (`batch[ACTION]`).

    Each probe rolls ONE input by one sample across the batch, everything else fixed, and re-predicts the chunk
    with the same noise seed. The head-input probes run the backbone once and roll one field of its output before
    the action head: the [ACT] states (`act_states`), the visual skip path's primary-image tokens
    (`visual_skip`), its wrist-image tokens (`wrist_skip`) and the instruction path's states (`instruction_skip`).
    The input probes roll one input of the policy and run the backbone again: all cameras (`images`), one camera
    (`primary_image`, `wrist_image`), the instruction, the robot state. For each probe in `probes`: the mean
    squared change of the chunk, its ratio to the change a new noise seed alone makes (`change_vs_noise`: a path
    the actions follow is >> 1, a dead one ~0) and the MSE of the rolled prediction to the ground truth (against
    the top-level `mse_to_truth`). Probes of paths or inputs the policy does not have are listed in `absent`
    with the reason, not measured. Also: the relative spread of the visual tokens and [ACT] states.
    """
    unknown = sorted(set(probes) - set(PROBES))
    if unknown:
        raise ValueError(f"Unknown conditioning probes {unknown}; use some of {list(PROBES)}.")
    policy.eval()

    def generator(noise_seed: int) -> torch.Generator:
        return torch.Generator(device=policy.config.device).manual_seed(noise_seed)

    truth = batch[ACTION]
    inputs = {k: v for k, v in batch.items() if not k.startswith(ACTION)}
    noise_chunk = policy.predict_action_chunk(
        inputs, generator=generator(seed + 1)
    )  # also validates the batch
    encoded = policy.encode(inputs)
    reference = policy.sample_chunk(inputs, encoded, generator(seed))
    noise_change = (noise_chunk - reference).pow(2).mean().item()
    absent = _absent_probes(policy)
    measured = {}
    for name in (p for p in PROBES if p in probes and p not in absent):
        if name in HEAD_INPUT_PROBES:
            rolled = replace(encoded, **{f: _roll(getattr(encoded, f)) for f in HEAD_INPUT_PROBES[name]})
            chunk = policy.sample_chunk(inputs, rolled, generator(seed))
        else:
            rolled = _rolled_inputs(policy, inputs, name)
            chunk = policy.sample_chunk(rolled, policy.encode(rolled), generator(seed))
        change = (chunk - reference).pow(2).mean().item()
        measured[name] = {
            "change": change,
            "change_vs_noise": change / max(noise_change, 1e-12),
            "mse_to_truth": (chunk - truth).pow(2).mean().item(),
        }
    return {
        "batch_size": truth.shape[0],
        "distinct_instructions": len(set(inputs["task"])),
        "mse_to_truth": (reference - truth).pow(2).mean().item(),
        "noise_seed_change": noise_change,
        "spread_visual": relative_spread(encoded.visual_tokens),
        "spread_act": relative_spread(encoded.action_states),
        "probes": measured,
        "absent": {name: why for name, why in absent.items() if name in probes},
    }
