"""The progressive training recipe of Mantis as data: what each stage trains and which losses it uses.

| stage    | trains                                              | embedding rows that move | losses                    |
|----------|-----------------------------------------------------|--------------------------|---------------------------|
| stage1   | DVF head (connector + Sana)                         | LAT, GAP                 | α·L_DVF, gaps 1..max_gap  |
| stage2   | DVF head, action head                               | LAT, ACT                 | α·L_DVF + L_action        |
| stage3   | DVF head, action head, LLM (+ tied lm_head)         | text, LAT, ACT           | + β·L_lang (β = 0.005)    |
| finetune | DVF head, action head, LLM (+ tied lm_head)         | LAT, ACT (+ text with β) | α·L_DVF + L_action (+ β)  |

The DC-AE is frozen in every stage, and so is the ViT (with its merger) unless ``train_vision_tower`` is set (a
random-init backbone, where a frozen ViT is a fixed random projection). Frozen modules are left out of the optimizer.
Biases and norm gains get no weight decay. `MantisPolicy.apply_stage` carries a stage out on the modules; the row
freezing of the token embedding is `training/row_freeze.py`, its weight decay `training/optimizer.py`.
"""

from __future__ import annotations

from dataclasses import dataclass

TEXT, LATENT, GAP, ACTION_ROWS = "text", "latent", "gap", "action"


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


def trains_text_rows(stage: Stage, language: bool) -> bool:
    """Whether the text vocabulary rows train: in stage 3, and in a fine-tune with language supervision."""
    return TEXT in stage.embedding_rows or (language and stage.train_llm)
