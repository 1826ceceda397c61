"""The Mantis optimizer preset: AdamW that decays only the trainable rows of row-masked param groups and refuses
to step on a non-finite gradient.

A row-masked group (`training/row_freeze.py`) has ``weight_decay=0`` and names its trainable row ranges; a step
pre-hook gives those rows AdamW's decoupled decay ``p *= 1 - lr·wd`` before the Adam update, as AdamW does it. No
other optimizer gets the hook.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from lerobot.optim.optimizers import AdamWConfig, OptimizerConfig, OptimizerParams

# Param-group keys read by the step pre-hook: the [start, stop) row ranges to decay and their weight decay.
DECAYED_ROWS_KEY = "mantis_decayed_rows"
ROW_WEIGHT_DECAY_KEY = "mantis_row_weight_decay"


def _decay_trainable_rows(optimizer: torch.optim.Optimizer, args, kwargs) -> None:
    """Step pre-hook: AdamW's decoupled weight decay, restricted to the trainable rows of marked groups."""
    for group in optimizer.param_groups:
        ranges = group.get(DECAYED_ROWS_KEY)
        if not ranges or not group[ROW_WEIGHT_DECAY_KEY]:
            continue
        factor = 1.0 - group["lr"] * group[ROW_WEIGHT_DECAY_KEY]
        with torch.no_grad():
            for param in group["params"]:
                if param.grad is None:  # AdamW skips (and does not decay) parameters without a gradient
                    continue
                for start, stop in ranges:
                    param[start:stop].mul_(factor)


def _refuse_non_finite_gradients(optimizer: torch.optim.Optimizer, args, kwargs) -> None:
    """Step pre-hook: stop a diverged training before a NaN/inf gradient reaches the weights. The total 2-norm is
    non-finite when any gradient value is (or when it overflows float32, at a norm beyond 1e19); it is one fused
    pass over the gradients and one device sync, 6x cheaper on a CPU than the max-abs norm."""
    grads = [p.grad for group in optimizer.param_groups for p in group["params"] if p.grad is not None]
    if grads and not torch.isfinite(torch.nn.utils.get_total_norm(grads)):
        raise FloatingPointError(
            "A gradient has NaN or inf values although the loss was finite: the training diverged. Stopped before "
            "the optimizer step, so the weights and the checkpoints saved so far are intact; train again with a "
            "lower --policy.optimizer_lr or --policy.optimizer_grad_clip_norm."
        )


@OptimizerConfig.register_subclass("mantis_adamw")
@dataclass
class MantisAdamWConfig(AdamWConfig):
    """AdamW whose row-masked param groups get their decoupled decay on the trainable rows only (the Mantis preset),
    and which refuses to step on a non-finite gradient."""

    def build(self, params: OptimizerParams) -> torch.optim.Optimizer:
        optimizer = super().build(params)
        optimizer.register_step_pre_hook(_refuse_non_finite_gradients)
        optimizer.register_step_pre_hook(_decay_trainable_rows)
        return optimizer
