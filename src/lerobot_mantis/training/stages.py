"""The progressive training recipe of Mantis: what each stage trains, which losses it uses, and row-level freezing.

| stage    | trains                                              | embedding rows that move | losses                    |
|----------|-----------------------------------------------------|--------------------------|---------------------------|
| stage1   | DVF head (connector + Sana)                         | LAT, GAP                 | α·L_DVF, gaps 1..max_gap  |
| stage2   | DVF head, action head                               | LAT, ACT                 | α·L_DVF + L_action        |
| stage3   | DVF head, action head, LLM (+ tied lm_head)         | text, LAT, ACT           | + β·L_lang (β = 0.005)    |
| finetune | DVF head, action head, LLM (+ tied lm_head)         | LAT, ACT (+ text with β) | α·L_DVF + L_action (+ β)  |

The DC-AE is frozen in every stage, and so is the ViT (with its merger) unless ``train_vision_tower`` is set (a
random-init backbone, where a frozen ViT is a fixed random projection). Frozen modules are left out of the optimizer.
Biases and norm gains get no weight decay.

Row-level freezing: the token embedding (tied to ``lm_head`` in Qwen2.5-VL) is one matrix whose rows freeze per
stage. A gradient hook zeroes the gradient of the frozen rows, and the matrix sits in its own AdamW param group
with ``weight_decay=0``, so frozen rows are bit-identical after any number of steps (the official code masks only
the gradient, and AdamW's decoupled decay still shrinks them). The trainable rows of that group get exactly AdamW's
decoupled decay ``p *= 1 - lr·wd`` from a step pre-hook of the optimizer that `MantisAdamWConfig` builds (the policy
preset), before the Adam update as AdamW does it; no other optimizer gets the hook. The matrix stays one
full-vocabulary parameter (tied to ``lm_head``), so checkpoints keep the official layout. This relies on
`get_optim_params` and the preset optimizer, i.e. lerobot-train's policy presets (the default); with
`--use_policy_training_preset=false` LeRobot optimises `policy.parameters()` in one group and its weight decay
reaches the frozen rows again.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from lerobot.optim.optimizers import AdamWConfig, OptimizerConfig, OptimizerParams
from torch import Tensor, nn

if TYPE_CHECKING:
    from lerobot_mantis.model.backbone import MantisBackbone
    from lerobot_mantis.modeling_mantis import MantisPolicy

TEXT, LATENT, GAP, ACTION_ROWS = "text", "latent", "gap", "action"
# Param-group keys read by the step pre-hook: the [start, stop) row ranges to decay and their weight decay.
DECAYED_ROWS_KEY = "mantis_decayed_rows"
ROW_WEIGHT_DECAY_KEY = "mantis_row_weight_decay"


@dataclass(frozen=True)
class Stage:
    """What one training stage trains and which losses it computes."""

    name: str
    train_llm: bool  # the language model's layers and norms (and an untied lm_head)
    train_action_head: bool
    action_loss: bool
    multi_gap: bool  # a random gap per sample (stage 1) instead of the fixed foresight gap
    embedding_rows: frozenset[str]  # row blocks of the token embedding that train
    language_loss_weight: float  # the default β


STAGES: dict[str, Stage] = {
    stage.name: stage
    for stage in (
        Stage("stage1", False, False, False, True, frozenset({LATENT, GAP}), 0.0),
        Stage("stage2", False, True, True, False, frozenset({LATENT, ACTION_ROWS}), 0.0),
        Stage("stage3", True, True, True, False, frozenset({TEXT, LATENT, ACTION_ROWS}), 0.005),
        Stage("finetune", True, True, True, False, frozenset({LATENT, ACTION_ROWS}), 0.0),
    )
}


def get_stage(name: str) -> Stage:
    """The stage called `name`, or a ValueError listing the valid ones."""
    if name not in STAGES:
        raise ValueError(f"training_stage must be one of {tuple(STAGES)}, got {name!r}.")
    return STAGES[name]


def embedding_row_blocks(backbone: MantisBackbone) -> dict[str, Tensor]:
    """Boolean masks over the embedding rows: the text vocabulary and the LAT, GAP and ACT token blocks."""
    ids = backbone.processor.tokenizer.convert_tokens_to_ids
    rows = backbone.vlm.get_input_embeddings().num_embeddings
    blocks = {
        LATENT: ids(["<begin_of_img>", "<end_of_img>"]) + backbone.latent_ids,
        GAP: ids(["<begin_of_gap>", "<end_of_gap>"]) + backbone.gap_ids,
        ACTION_ROWS: ids(["<begin_of_act>", "<end_of_act>"]) + backbone.action_ids,
    }
    masks = {}
    for name, block in blocks.items():
        masks[name] = torch.zeros(rows, dtype=torch.bool)
        masks[name][block] = True
    masks[TEXT] = torch.arange(rows) < backbone.config.base_vocab_size
    return masks


def _row_ranges(mask: Tensor) -> list[list[int]]:
    """[start, stop) runs of True in a 1-D mask, as plain ints (param groups are saved as JSON)."""
    edges = torch.diff(
        mask.int(), prepend=torch.zeros(1, dtype=torch.int), append=torch.zeros(1, dtype=torch.int)
    )
    starts = torch.nonzero(edges == 1).flatten().tolist()
    stops = torch.nonzero(edges == -1).flatten().tolist()
    return [[start, stop] for start, stop in zip(starts, stops, strict=True)]


class EmbeddingRowFreeze:
    """Keeps the frozen rows of the token embedding (and of an untied lm_head) exactly where they are."""

    def __init__(self, weights: list[nn.Parameter], trainable_rows: Tensor):
        self.weights = weights
        self.trainable_rows = trainable_rows
        self._frozen = {}
        for weight in weights:
            weight.register_hook(self._zero_frozen_rows)

    def _zero_frozen_rows(self, grad: Tensor) -> Tensor:
        if grad.device not in self._frozen:
            self._frozen[grad.device] = ~self.trainable_rows.to(grad.device).unsqueeze(-1)
        # masked_fill rather than a product, so that a non-finite gradient cannot leak into frozen rows.
        return grad.masked_fill(self._frozen[grad.device], 0.0)

    def param_group(self, weight_decay: float) -> dict:
        """The AdamW param group of the masked weights: no decay there, decoupled decay of trainable rows only."""
        return {
            "params": self.weights,
            "weight_decay": 0.0,
            DECAYED_ROWS_KEY: _row_ranges(self.trainable_rows),
            ROW_WEIGHT_DECAY_KEY: weight_decay,
        }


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


def trains_text_rows(stage: Stage, language: bool) -> bool:
    """Whether the text vocabulary rows train: in stage 3, and in a fine-tune with language supervision."""
    return TEXT in stage.embedding_rows or (language and stage.train_llm)


def apply_stage(policy: MantisPolicy, stage: Stage, language: bool) -> EmbeddingRowFreeze:
    """Set `requires_grad` on every module for `stage` and install the row freezing of the token embedding."""
    vlm = policy.backbone.vlm
    vlm.requires_grad_(False)
    vlm.model.visual.requires_grad_(policy.config.train_vision_tower)
    if stage.train_llm:
        vlm.model.language_model.requires_grad_(True)
        vlm.lm_head.requires_grad_(True)
    embedding = vlm.get_input_embeddings().weight
    embedding.requires_grad_(True)
    if policy.dvf_head is not None:
        policy.dvf_head.requires_grad_(True)
        policy.dvf_head.vae.requires_grad_(False)
    policy.action_head.requires_grad_(stage.train_action_head)

    blocks = embedding_row_blocks(policy.backbone)
    names = set(stage.embedding_rows) | ({TEXT} if trains_text_rows(stage, language) else set())
    trainable = torch.stack([blocks[name] for name in names]).any(dim=0)
    weights = [embedding]
    if stage.train_llm and vlm.lm_head.weight is not embedding:
        weights.append(vlm.lm_head.weight)
    return EmbeddingRowFreeze(weights, trainable)


def optimizer_param_groups(policy: MantisPolicy, rows: EmbeddingRowFreeze, weight_decay: float) -> list[dict]:
    """Param groups for `get_optim_params`: matrices with the preset's weight decay, biases and norm gains without
    (as the official HF Trainer does), and the row-masked weights in their own group."""
    masked = {id(weight) for weight in rows.weights}
    others = [p for p in policy.parameters() if p.requires_grad and id(p) not in masked]
    return [
        {"params": [p for p in others if p.ndim >= 2]},
        {"params": [p for p in others if p.ndim < 2], "weight_decay": 0.0},
        rows.param_group(weight_decay),
    ]
