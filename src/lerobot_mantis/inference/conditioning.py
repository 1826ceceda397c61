"""How much the policy's actions depend on what it is shown: the measures that tell a collapsed backbone apart.

`relative_spread` is logged by every training step (`spread_act`, `spread_visual` in lerobot-train's log line);
`conditioning_report` is what `benchmarks/conditioning.py` prints for a checkpoint and a dataset.
"""

import torch
from lerobot.utils.constants import ACTION
from torch import Tensor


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


@torch.no_grad()
def conditioning_report(policy, batch: dict, image_keys: list[str], seed: int = 0) -> dict:
    """Sensitivity of the predicted action chunk to each input, on one normalised batch with ground-truth actions.

    For each probe the chunk is re-predicted with the same noise seed after rolling one input by one sample across
    the batch (every image, or the instruction), and once with only the noise seed changed. Reports the mean squared
    change of the chunk per probe, its ratio to the noise-seed change, the MSE to the ground-truth chunk for the
    true and for each shuffled input, and the relative spread of the visual tokens and [ACT] states.
    """

    def predict(inputs: dict, noise_seed: int) -> Tensor:
        generator = torch.Generator(device=policy.config.device).manual_seed(noise_seed)
        return policy.predict_action_chunk(inputs, generator=generator)

    truth = batch[ACTION]
    inputs = {k: v for k, v in batch.items() if not k.startswith(ACTION)}
    reference = predict(inputs, seed)
    probes = {
        "noise_seed": predict(inputs, seed + 1),
        "image": predict({**inputs, **{k: _roll(inputs[k]) for k in image_keys}}, seed),
        "instruction": predict({**inputs, "task": _roll(inputs["task"])}, seed),
    }
    noise_change = (probes["noise_seed"] - reference).pow(2).mean().item()
    encoded = policy.encode(inputs)
    report = {
        "batch_size": truth.shape[0],
        "mse_to_truth": (reference - truth).pow(2).mean().item(),
        "spread_visual": relative_spread(encoded.visual_tokens),
        "spread_act": relative_spread(encoded.action_states),
        "distinct_instructions": len(set(inputs["task"])),
    }
    for name, chunk in probes.items():
        change = (chunk - reference).pow(2).mean().item()
        report[f"{name}_change"] = change
        if name != "noise_seed":
            report[f"{name}_change_vs_noise"] = change / max(noise_change, 1e-12)
            report[f"mse_to_truth_{name}_shuffled"] = (chunk - truth).pow(2).mean().item()
    return report
