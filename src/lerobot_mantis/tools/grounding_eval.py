"""How well a backbone sees the Fetch scenes: held-out grounding questions and fixed linear probes.

* multiple-choice questions are scored as `choice_accuracy` scores them (the candidate with the highest answer
  log-likelihood); metric questions are answered by greedy decoding and compared in centimetres;
* a ridge probe reads the block's and the gripper's table xy from frozen features (the primary image's visual
  tokens, or the LLM's last-layer state where it answers "Where is the block?"); its strength is chosen on a
  validation split of the training layouts, and it is scored on held-out layouts.
"""

from collections import defaultdict
from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor

from lerobot_mantis.datagen.grounding_qa import parse_coordinates
from lerobot_mantis.language.conversation_model import ConversationModel
from lerobot_mantis.language.conversations import Conversation, choice_accuracy

RIDGE_STRENGTHS = tuple(10.0**k for k in range(-3, 5))
PROBE_QUESTIONS = {"block": "Where is the block?", "gripper": "Where is the gripper?"}


def metric_errors(chat: ConversationModel, items: list[Conversation], batch_size: int = 32) -> dict:
    """Per kind: mean error (cm, Euclidean over the answer's coordinates), share within 2 cm, share parsed."""
    errors: dict[str, list[float]] = defaultdict(list)
    for start in range(0, len(items), batch_size):
        batch = items[start : start + batch_size]
        for item, answer in zip(batch, chat.generate(batch), strict=True):
            truth = np.array(item.meta["truth"], dtype=float)
            numbers = parse_coordinates(answer)
            if numbers is None or len(numbers) != len(truth):
                errors[item.meta["kind"]].append(float("inf"))
            else:
                errors[item.meta["kind"]].append(float(np.linalg.norm(np.array(numbers) - truth)))
    report = {}
    for kind, values in sorted(errors.items()):
        values = np.array(values)
        finite = values[np.isfinite(values)]
        report[kind] = {
            "items": len(values),
            "mean_error_cm": round(float(finite.mean()), 2) if len(finite) else None,
            "within_2cm": round(float((values <= 2.0).mean()), 4),
            "parsed": round(float(np.isfinite(values).mean()), 4),
        }
    return report


def grounding_report(chat: ConversationModel, items: list[Conversation], per_kind: int = 200) -> dict:
    """Held-out accuracy of the multiple-choice questions and errors of the metric ones, at most `per_kind` items
    of each kind (the first ones, so the same items every time)."""
    by_kind: dict[str, list[Conversation]] = defaultdict(list)
    for item in items:
        if len(by_kind[item.meta["kind"]]) < per_kind:
            by_kind[item.meta["kind"]].append(item)
    choice = [item for group in by_kind.values() for item in group if "choices" in item.meta]
    metric = [item for group in by_kind.values() for item in group if "truth" in item.meta]
    return {"choice_accuracy": choice_accuracy(chat, choice), "metric": metric_errors(chat, metric)}


def fit_ridge(train_x: Tensor, train_y: Tensor, val_x: Tensor, val_y: Tensor) -> Callable[[Tensor], Tensor]:
    """A ridge read-out fitted on standardised training features, its strength the one with the lowest validation
    error."""
    mean, std = train_x.mean(0), train_x.std(0) + 1e-6
    target_mean = train_y.mean(0)

    def solve(strength: float) -> Tensor:
        x = (train_x - mean) / std
        gram = x.T @ x + strength * torch.eye(x.shape[1], dtype=x.dtype)
        return torch.linalg.solve(gram, x.T @ (train_y - target_mean))

    def predictor(weights: Tensor) -> Callable[[Tensor], Tensor]:
        return lambda features: ((features.double() - mean) / std) @ weights + target_mean

    scored = []
    for strength in RIDGE_STRENGTHS:
        weights = solve(strength)
        scored.append((float(xy_error(predictor(weights)(val_x), val_y)), strength, weights))
    _, strength, weights = min(scored, key=lambda entry: entry[0])
    return predictor(weights)


def xy_error(predicted: Tensor, truth: Tensor) -> Tensor:
    """Mean Euclidean error of predicted xy (cm)."""
    return (predicted[:, :2] - truth[:, :2]).norm(dim=1).mean()


def probe_error(features: dict[str, Tensor], targets: dict[str, Tensor]) -> float:
    """Held-out xy error (cm) of a ridge probe fitted on `features["train"]` (its last fifth validates the
    strength) and scored on `features["heldout"]`."""
    train_x, train_y = features["train"].double(), targets["train"].double()
    split = int(len(train_x) * 0.8)
    probe = fit_ridge(train_x[:split], train_y[:split], train_x[split:], train_y[split:])
    return round(float(xy_error(probe(features["heldout"]), targets["heldout"].double())), 3)


@torch.no_grad()
def visual_token_features(chat: ConversationModel, poses: list[Conversation], batch_size: int = 64) -> Tensor:
    """(N, tokens * D) the primary image's visual tokens (ViT + merger) of each pose, flattened."""
    model, processor = chat.vlm.model, chat.processor
    features = []
    for start in range(0, len(poses), batch_size):
        frames = [pose.images[0] for pose in poses[start : start + batch_size]]
        inputs = processor.image_processor(images=frames, return_tensors="pt", do_rescale=False)
        tokens = model.get_image_features(inputs["pixel_values"], inputs["image_grid_thw"]).pooler_output
        features.append(torch.stack([t.flatten() for t in tokens]).float())
    return torch.cat(features)


@torch.no_grad()
def answer_state_features(
    chat: ConversationModel, poses: list[Conversation], question: str, batch_size: int = 64
) -> Tensor:
    """(N, D) the LLM's last-layer state where it starts answering `question` about each pose (both images)."""
    asked = [
        Conversation(
            [
                {
                    "role": "user",
                    "content": [{"type": "image"}] * len(p.images) + [{"type": "text", "text": question}],
                },
                {"role": "assistant", "content": ""},
            ],
            p.images,
        )
        for p in poses
    ]
    return torch.cat(
        [chat.answer_states(asked[s : s + batch_size]) for s in range(0, len(asked), batch_size)]
    )


def localisation_report(chat: ConversationModel, poses: dict[str, list[Conversation]]) -> dict:
    """Held-out xy error (cm) of the block and the gripper from the visual tokens and from the LLM's answer state;
    `poses` maps "train"/"heldout" to conversations whose meta holds "positions" (table cm)."""
    report = {}
    visual = {split: visual_token_features(chat, items) for split, items in poses.items()}
    for name, question in PROBE_QUESTIONS.items():
        targets = {
            split: torch.tensor([item.meta["positions"][name][:2] for item in items])
            for split, items in poses.items()
        }
        states = {split: answer_state_features(chat, items, question) for split, items in poses.items()}
        report[f"{name}_xy_from_visual_tokens_cm"] = probe_error(visual, targets)
        report[f"{name}_xy_from_answer_state_cm"] = probe_error(states, targets)
    return report
