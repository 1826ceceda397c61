"""Image-text conversations for Mantis's language supervision (β·L_lang), in the LLaVA-style layout of the official code.

A data set is either a folder in the official layout::

    <root>/json_files/<name>.json          # a JSON list of items (or <name>.jsonl, one item per line)
    <root>/images/<name>/<image file>      # the images its items name

or a single ``.json``/``.jsonl`` file whose image names are relative to the file's own folder. An item is::

    {"messages": [{"role": "user", "content": "<image>\\nWhat colour is the block?"},
                  {"role": "assistant", "content": "green"}],
     "images": ["000012_front.png"]}

Each ``<image>`` in a user turn marks where the next image of ``images`` goes. Roles are ``system``, ``user`` and
``assistant``; LLaVA's own ``{"conversations": [{"from": "human"|"gpt"|"system", "value"}], "image": ...}`` is
read too. Items may carry extra keys (the scene-QA set adds ``"choices"``); they are kept in `Conversation.meta`.

Only the assistant answers are supervised (`assistant_labels`). `ConversationDataset.sample` draws the language
batch of one training step: uniformly at random with replacement, as the official code pairs one random
conversation with every robot sample.
"""

import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from torch import Tensor

IMAGE_PLACEHOLDER = "<image>"
IGNORE_INDEX = -100
ROLES = ("system", "user", "assistant")
LLAVA_ROLES = {"human": "user", "gpt": "assistant", "system": "system"}


@dataclass
class Conversation:
    """One conversation ready for the chat template: `messages` in Qwen's format and its images, CHW in [0, 1]."""

    messages: list[dict]
    images: list[Tensor]
    meta: dict = field(default_factory=dict)


def _chat_content(text: str) -> list[dict]:
    """A user turn's text with `<image>` placeholders as Qwen chat content: image and text parts in order."""
    content = []
    for i, part in enumerate(text.split(IMAGE_PLACEHOLDER)):
        if i > 0:
            content.append({"type": "image"})
        if part:
            content.append({"type": "text", "text": part})
    return content


def _normalise_item(item: dict, where: str) -> tuple[list[dict], list[str], dict]:
    """(messages with role/content, image names, extra keys) of a raw item in either layout; raises on bad items."""
    if "messages" in item:
        messages, images = item["messages"], item.get("images", [])
        extra = {k: v for k, v in item.items() if k not in ("messages", "images")}
    elif "conversations" in item:
        messages = [
            {"role": LLAVA_ROLES.get(turn.get("from"), turn.get("from")), "content": turn.get("value")}
            for turn in item["conversations"]
        ]
        images = item.get("images", item.get("image", []))
        images = [images] if isinstance(images, str) else images
        extra = {k: v for k, v in item.items() if k not in ("conversations", "image", "images")}
    else:
        raise ValueError(f"{where}: an item needs a 'messages' (or LLaVA 'conversations') list.")
    for turn in messages:
        if turn.get("role") not in ROLES or not isinstance(turn.get("content"), str):
            raise ValueError(f"{where}: every turn needs a role in {ROLES} and a string content, got {turn}.")
        if turn["role"] != "user" and IMAGE_PLACEHOLDER in turn["content"]:
            raise ValueError(f"{where}: '{IMAGE_PLACEHOLDER}' may only appear in user turns.")
    if not any(t["role"] == "assistant" and t["content"].strip() for t in messages):
        raise ValueError(f"{where}: no non-empty assistant answer to supervise.")
    placeholders = sum(t["content"].count(IMAGE_PLACEHOLDER) for t in messages)
    if placeholders != len(images):
        raise ValueError(
            f"{where}: {placeholders} '{IMAGE_PLACEHOLDER}' placeholders but {len(images)} images listed."
        )
    return messages, images, extra


def _read_items(path: Path) -> list[dict]:
    """The raw items of a .json (a list) or .jsonl (one per line) file; a ValueError naming the file if it does
    not parse."""
    try:
        if path.suffix == ".jsonl":
            return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        items = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(
            f"{path} is not valid JSON ({error}): it may be truncated; write it again (e.g. with mantis-scene-qa)."
        ) from error
    if not isinstance(items, list):
        raise ValueError(f"{path}: expected a JSON list of conversations.")
    return items


def _json_sources(path: Path) -> list[tuple[Path, Path]]:
    """(JSON file, folder its images are relative to) of a data set folder or of a single .json/.jsonl file."""
    if path.is_dir():
        files = sorted(f for f in (path / "json_files").glob("*.json*") if f.suffix in (".json", ".jsonl"))
        return [(f, path / "images" / f.stem) for f in files]
    if path.suffix in (".json", ".jsonl"):
        return [(path, path.parent)]
    raise FileNotFoundError(
        f"Language data {path} is neither a folder with json_files/ nor a .json/.jsonl file "
        "(generate one with `mantis-scene-qa --root <folder>`)."
    )


class ConversationDataset:
    """Conversations read from one or more data sets in the layout above, in order; images are decoded when an
    item is drawn."""

    def __init__(self, *paths: str | Path):
        sources = [source for path in paths for source in _json_sources(Path(path))]
        self.items: list[tuple[list[dict], list[Path], dict]] = []
        for file, image_dir in sources:
            for index, item in enumerate(_read_items(file)):
                where = f"{file} item {index}"
                messages, names, extra = _normalise_item(item, where)
                images = [image_dir / name for name in names]
                missing = [str(p) for p in images if not p.is_file()]
                if missing:
                    raise FileNotFoundError(f"{where}: missing image files {missing}.")
                self.items.append((messages, images, extra))
        if not self.items:
            raise ValueError(f"No conversations found in {', '.join(map(str, paths))}.")

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> Conversation:
        messages, images, extra = self.items[index]
        chat = [
            {
                "role": t["role"],
                "content": _chat_content(t["content"]) if t["role"] == "user" else t["content"],
            }
            for t in messages
        ]
        return Conversation(chat, [load_image(p) for p in images], dict(extra))

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> list[Conversation]:
        """The language batch of one training step: `batch_size` conversations drawn uniformly with replacement."""
        indices = torch.randint(len(self), (batch_size,), generator=generator)
        return [self[i] for i in indices.tolist()]


def load_image(path: Path) -> Tensor:
    """An image file as a float RGB tensor (3, H, W) in [0, 1] (the backbone's processor does not rescale)."""
    with Image.open(path) as image:
        array = np.asarray(image.convert("RGB"), dtype=np.float32) / 255.0
    return torch.from_numpy(array).permute(2, 0, 1).contiguous()


def without_answer(conversation: Conversation) -> Conversation:
    """The conversation up to (not including) its last assistant turn: the prompt to answer or score."""
    last = max(i for i, t in enumerate(conversation.messages) if t["role"] == "assistant")
    return Conversation(conversation.messages[:last], conversation.images, conversation.meta)


def with_answer(conversation: Conversation, answer: str) -> Conversation:
    """The prompt of `conversation` (see `without_answer`) followed by `answer` as the assistant's turn."""
    prompt = without_answer(conversation)
    messages = [*prompt.messages, {"role": "assistant", "content": answer}]
    return Conversation(messages, prompt.images, prompt.meta)


def _find(sequence: list[int], pattern: list[int], start: int) -> int:
    """Index of the first occurrence of `pattern` in `sequence` at or after `start`, or -1."""
    for i in range(start, len(sequence) - len(pattern) + 1):
        if sequence[i : i + len(pattern)] == pattern:
            return i
    return -1


def assistant_labels(input_ids: Tensor, header: list[int], end_id: int, newline_id: int | None) -> Tensor:
    """Causal-LM labels that supervise only the assistant answers; -100 everywhere else.

    The official rule: after each assistant header (`<|im_start|>assistant\\n`), the answer tokens through the
    next `<|im_end|>`, plus the newline the chat template puts after it. A truncated answer is labelled up to the
    end of the sequence.
    """
    ids = input_ids.tolist()
    labels = torch.full_like(input_ids, IGNORE_INDEX)
    position = _find(ids, header, 0)
    while position >= 0:
        start = position + len(header)
        end = ids.index(end_id, start) if end_id in ids[start:] else len(ids) - 1
        if end + 1 < len(ids) and ids[end + 1] == newline_id:
            end += 1
        labels[start : end + 1] = input_ids[start : end + 1]
        position = _find(ids, header, end + 1)
    return labels


@torch.no_grad()
def choice_accuracy(backbone, dataset: ConversationDataset) -> dict[str, float]:
    """Exact-match accuracy of a `MantisBackbone` per question kind and overall; the model's answer is the candidate in the item's
    "choices" to which it gives the highest log-likelihood (summed over the answer's tokens)."""
    correct, total = Counter(), Counter()
    for index in range(len(dataset)):
        conversation = dataset[index]
        choices = conversation.meta["choices"]
        scores = backbone.answer_log_likelihood([with_answer(conversation, c) for c in choices])
        truth = conversation.messages[-1]["content"]
        kind = conversation.meta.get("kind", "all")
        hit = choices[int(scores.argmax())] == truth
        correct[kind] += hit
        total[kind] += 1
    accuracy = {kind: correct[kind] / total[kind] for kind in sorted(total)}
    accuracy["overall"] = sum(correct.values()) / sum(total.values())
    return accuracy
