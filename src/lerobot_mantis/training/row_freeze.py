"""Row-level freezing of the token embedding, which stays one full-vocabulary matrix (tied to ``lm_head`` in
Qwen2.5-VL, so checkpoints keep the official layout) while its rows freeze per training stage.

A gradient hook zeroes the gradient of the frozen rows, and the matrix sits in its own AdamW param group with
``weight_decay=0``, so frozen rows are bit-identical after any number of steps (the official code masks only the
gradient, and AdamW's decoupled decay still shrinks them). The trainable rows of that group get exactly AdamW's
decoupled decay from the optimizer that `MantisAdamWConfig` builds (`training/optimizer.py`). This relies on
`get_optim_params` and the preset optimizer, i.e. lerobot-train's policy presets (the default); with
`--use_policy_training_preset=false` LeRobot optimises `policy.parameters()` in one group and its weight decay
reaches the frozen rows again.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from lerobot_mantis.training.optimizer import DECAYED_ROWS_KEY, ROW_WEIGHT_DECAY_KEY
from lerobot_mantis.training.stages import ACTION_ROWS, GAP, LATENT, TEXT, Stage, trains_text_rows

if TYPE_CHECKING:
    from lerobot_mantis.model.backbone import MantisBackbone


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


def freeze_embedding_rows(backbone: MantisBackbone, stage: Stage, language: bool) -> EmbeddingRowFreeze:
    """Install the row freezing of `stage` on the token embedding (and on an untied lm_head the stage trains)."""
    vlm = backbone.vlm
    embedding = vlm.get_input_embeddings().weight
    blocks = embedding_row_blocks(backbone)
    names = set(stage.embedding_rows) | ({TEXT} if trains_text_rows(stage, language) else set())
    trainable = torch.stack([blocks[name] for name in names]).any(dim=0)
    weights = [embedding]
    if stage.train_llm and vlm.lm_head.weight is not embedding:
        weights.append(vlm.lm_head.weight)
    return EmbeddingRowFreeze(weights, trainable)
