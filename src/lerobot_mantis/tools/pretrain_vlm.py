"""mantis-pretrain-vlm: pretrain the tiny Qwen2.5-VL on grounded questions about the Fetch scenes, offline.

    mantis-pretrain-vlm --data data/grounding --output src/lerobot_mantis/pretrained/fetch-qwen2_5_vl-tiny

Mantis fine-tunes a *pretrained* VLM; the tiny preset cannot download one, so this builds it: the tiny preset's
``Qwen2_5_VLForConditionalGeneration`` (ViT + merger + LLM, the architecture of ``--preset``'s ``vlm_config``) and
its offline processor, trained with the next-token loss on the answers (`ConversationModel.loss`, the same loss
and packing as Mantis's language supervision) of the set `mantis-grounding-qa` writes (generated into ``--data``
first when that folder does not exist), plus ``--localisation-weight`` × a direct localisation loss on the visual
tokens (`LocalisationReadout`, dropped after pretraining). The frames are resized exactly as the policy resizes its cameras
(`resize_center_crop` to ``primary_image_size`` / ``wrist_image_size``), so the backbone sees the same pixels in
pretraining and in policy training.

Seeded and resumable: ``<output>/resume.pt`` holds the model, optimizer, schedule, data generator and losses every
``--save-every`` steps, and a rerun with the same arguments continues from it (the same result bit for bit at the
same thread count). Written to ``--output``: the ``save_pretrained`` folders of the model and the processor (config,
safetensors, tokenizer and processor files, what ``--policy.vlm_name=<output> --policy.processor_name=<output>``
loads, the same ``from_pretrained`` call as for Qwen/Qwen2.5-VL-3B-Instruct), ``pretraining.json`` (arguments,
timings, held-out grounding accuracy, metric errors and linear-probe errors, and with ``--curve-every`` the
held-out learning curve), ``loss_curve.png`` and ``heldout_curve.png``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from diffusers.optimization import get_cosine_schedule_with_warmup
from torch import Tensor, nn
from tqdm import tqdm
from transformers import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration

from lerobot_mantis.configuration_mantis import MantisConfig
from lerobot_mantis.datagen.grounding_qa import generate_grounding_qa, grounding_corpus
from lerobot_mantis.language.conversation_model import ConversationModel
from lerobot_mantis.language.conversations import Conversation, ConversationDataset
from lerobot_mantis.model.image_prep import resize_center_crop
from lerobot_mantis.model.offline_processor import build_offline_processor
from lerobot_mantis.tools.grounding_eval import grounding_report, localisation_report

DEFAULT_PRESET = Path("configs/policy/mantis_tiny.json")
PROBE_POSES = {"train": 1500, "heldout": 400}  # poses with a block, for the localisation probes
# The learning curve's lighter evaluation: items per question kind, and probe poses.
CURVE_ITEMS_PER_KIND, CURVE_POSES = 60, {"train": 600, "heldout": 200}


def at_camera_sizes(conversation: Conversation, primary_size: int, wrist_size: int) -> Conversation:
    """`conversation` with its front (first) and wrist (second) frames resized as the policy resizes its cameras."""
    sizes = (primary_size, wrist_size)
    images = [
        resize_center_crop(image, size) for image, size in zip(conversation.images, sizes, strict=False)
    ]
    return Conversation(conversation.messages, images, conversation.meta)


class PretrainingData:
    """The training and held-out conversations of one or more grounding sets, with frames at the policy's camera
    sizes; a training conversation keeps `turns` of its questions, drawn at random each time it is drawn."""

    def __init__(self, roots: list[Path], primary_size: int, wrist_size: int, turns: int):
        self.train = ConversationDataset(*(root / "train" for root in roots))
        self.heldout = ConversationDataset(*(root / "heldout" for root in roots))
        self.sizes = (primary_size, wrist_size)
        self.turns = turns

    def some_turns(self, conversation: Conversation, generator: torch.Generator) -> Conversation:
        """`conversation` cut to `turns` random question-answer pairs; the images stay at the start."""
        messages = conversation.messages
        pairs = len(messages) // 2
        if pairs <= self.turns:
            return conversation
        # The first question's content is the images (with the newlines between them) and then its text.
        image_prefix = messages[0]["content"][:-1]
        chosen = sorted(torch.randperm(pairs, generator=generator)[: self.turns].tolist())
        kept = []
        for index in chosen:
            question, answer = messages[2 * index], messages[2 * index + 1]
            text = question["content"][-1]["text"].lstrip("\n")
            kept += [{"role": "user", "content": [{"type": "text", "text": text}]}, answer]
        kept[0] = {
            "role": "user",
            "content": [*image_prefix, {"type": "text", "text": "\n" + kept[0]["content"][0]["text"]}],
        }
        return Conversation(kept, conversation.images, conversation.meta)

    def resized(self, conversation: Conversation) -> Conversation:
        """`conversation` with its front (first) and wrist (second) frames at the policy's camera sizes."""
        images = [
            resize_center_crop(image, size)
            for image, size in zip(conversation.images, self.sizes, strict=False)
        ]
        return Conversation(conversation.messages, images, conversation.meta)

    def batch(self, size: int, generator: torch.Generator) -> list[Conversation]:
        drawn = self.train.sample(size, generator=generator)
        return [self.resized(self.some_turns(c, generator)) for c in drawn]

    def heldout_items(self) -> list[Conversation]:
        return [self.resized(self.heldout[i]) for i in range(len(self.heldout))]

    def probe_poses(self, counts: dict[str, int] = PROBE_POSES) -> dict[str, list[Conversation]]:
        """Distinct poses showing a single block: the first `counts[split]` of the training and held-out sets."""
        poses = {}
        for split, dataset in (("train", self.train), ("heldout", self.heldout)):
            seen, chosen = set(), []
            for index in range(len(dataset)):
                messages, images, meta = dataset.items[index]
                if images[0] in seen or "block" not in meta.get("positions", {}):
                    continue
                seen.add(images[0])
                chosen.append(self.resized(dataset[index]))
                if len(chosen) == counts[split]:
                    break
            poses[split] = chosen
        return poses


class LocalisationReadout(nn.Module):
    """A linear read-out from the primary image's visual tokens (ViT + merger output, flattened) to the gripper's
    xyz and, where the pose shows one, the single block's xy, in decimetres; used only during pretraining.

    The next-token loss reaches the ViT through the random LLM, which at first averages the prompt: the ViT then
    learns where things are slowly. This direct loss makes the visual tokens localise from the first steps, as a
    detection head does in VLM pretraining; it is dropped afterwards and the saved model is a plain Qwen2.5-VL.
    """

    def __init__(self, vlm: Qwen2_5_VLForConditionalGeneration, primary_tokens: int):
        super().__init__()
        self.primary_tokens = primary_tokens
        self.linear = nn.Linear(primary_tokens * vlm.config.text_config.hidden_size, 5)
        self.tokens: Tensor | None = None
        # The merger's output is every image's visual tokens, in prompt order: keep it from the loss's own forward.
        vlm.model.visual.merger.register_forward_hook(
            lambda module, args, output: setattr(self, "tokens", output)
        )

    def loss(self, conversations: list[Conversation]) -> Tensor:
        """MSE of the read-out on the conversations of the forward that just ran (each: primary image first)."""
        per_sample = self.tokens.view(len(conversations), -1, self.tokens.shape[-1])
        primary = per_sample[:, : self.primary_tokens].flatten(1)
        positions = [c.meta["positions"] for c in conversations]
        truth = torch.tensor([p.get("block", [0.0, 0.0])[:2] + p["gripper"] for p in positions]) / 10
        seen = torch.tensor([[float("block" in p)] * 2 + [1.0] * 3 for p in positions])
        return ((self.linear(primary) - truth) ** 2 * seen).sum() / seen.sum()


def build_tiny_vlm(preset: Path, seed: int, vocab_size: int):
    """The preset's random-init Qwen2.5-VL with a `vocab_size` vocabulary, its offline processor (BPE merges learnt
    on the grounding questions too), and the preset's camera sizes."""
    if not preset.is_file():
        raise FileNotFoundError(
            f"--preset {preset} not found: run from the repository root or pass --preset <path to mantis_tiny.json>."
        )
    config = MantisConfig.from_preset(preset)
    if config.vlm_config is None:
        raise ValueError(
            f"--preset {preset} has no vlm_config: pass the from-scratch tiny preset, mantis_tiny.json."
        )
    processor = build_offline_processor(
        vocab_size=vocab_size,
        min_pixels=config.min_pixels,
        max_pixels=config.max_pixels,
        image_token_id=config.vlm_config["image_token_id"],
        extra_corpus=grounding_corpus(),
    )
    if len(processor.tokenizer) > vocab_size:
        raise ValueError(
            f"--vocab-size {vocab_size} is below the tokenizer's {len(processor.tokenizer)} entries."
        )
    vlm_config = Qwen2_5_VLConfig.from_dict(config.vlm_config)
    vlm_config.text_config.vocab_size = vocab_size
    torch.manual_seed(seed)
    vlm = Qwen2_5_VLForConditionalGeneration._from_config(vlm_config, attn_implementation="sdpa")
    return vlm, processor, (config.primary_image_size, config.wrist_image_size)


def plot_losses(path: Path, losses: list[float], localisation_losses: list[float]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    steps = np.arange(1, len(losses) + 1)
    ax.plot(steps, losses, alpha=0.3, label="per step")
    window = min(50, len(losses))
    smooth = np.convolve(losses, np.ones(window) / window, mode="valid")
    ax.plot(steps[window - 1 :], smooth, label=f"mean of {window}")
    ax.set(
        xlabel="step", ylabel="answer-token cross-entropy", yscale="log", title="Tiny Qwen2.5-VL pretraining"
    )
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def curve_point(chat: ConversationModel, heldout: list[Conversation], poses: dict, step: int) -> dict:
    """One point of the held-out learning curve: multiple-choice accuracy, metric answer errors and xy probes."""
    report = grounding_report(chat, heldout, per_kind=CURVE_ITEMS_PER_KIND)
    errors = {kind: value["mean_error_cm"] for kind, value in report["metric"].items()}
    point = {"step": step, "choice_accuracy": report["choice_accuracy"]["overall"], "metric_error_cm": errors}
    return point | localisation_report(chat, poses)


def plot_curve(path: Path, curve: list[dict]) -> None:
    """The held-out learning curve: question accuracy, and the cm errors of answers and probes, against steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [point["step"] for point in curve]
    fig, (accuracy, errors) = plt.subplots(1, 2, figsize=(10, 3.8))
    accuracy.plot(steps, [100 * point["choice_accuracy"] for point in curve], marker="o")
    accuracy.set(xlabel="step", ylabel="%", title="held-out multiple-choice questions")
    for name in ("block", "gripper"):
        for source in ("visual_tokens", "answer_state"):
            key = f"{name}_xy_from_{source}_cm"
            errors.plot(
                steps, [point[key] for point in curve], marker="o", label=f"{name} xy probe, {source}"
            )
        answers = [point["metric_error_cm"].get(f"{name}_position") for point in curve]
        errors.plot(steps, answers, marker="s", linestyle="--", label=f"{name} position answered")
    errors.set(xlabel="step", ylabel="cm", yscale="log", title="held-out localisation error")
    for axis in (errors.yaxis.set_major_formatter, errors.yaxis.set_minor_formatter):
        axis(matplotlib.ticker.FormatStrFormatter("%g"))
    errors.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def pretrain_vlm(
    data: list[Path],
    output: Path,
    steps: int = 2000,
    batch_size: int = 16,
    lr: float = 1e-3,
    warmup_steps: int = 100,
    turns: int = 4,
    vocab_size: int = 768,
    localisation_weight: float = 1.0,
    seed: int = 0,
    preset: Path = DEFAULT_PRESET,
    save_every: int = 250,
    curve_every: int = 0,
    evaluate: bool = True,
    progress: bool = True,
) -> dict:
    """Train (or resume), save the model and processor to `output`, evaluate on the held-out set; return the report.
    With `curve_every`, a lighter held-out evaluation every that many steps gives the learning curve (it draws no
    random numbers, so the weights are the same as without it)."""
    data, output = [Path(root) for root in data], Path(output)
    if (output / "model.safetensors").exists():
        raise FileExistsError(f"{output} already holds a model: pass a new --output or delete it first.")
    started = time.monotonic()
    if not data[0].exists() and len(data) == 1:
        generate_grounding_qa(data[0], progress=progress)
    generated = time.monotonic()
    vlm, processor, sizes = build_tiny_vlm(Path(preset), seed, vocab_size)
    chat = ConversationModel(vlm, processor, max_tokens=2048)
    dataset = PretrainingData(data, *sizes, turns)
    factor = processor.image_processor.patch_size * processor.image_processor.merge_size
    readout = LocalisationReadout(vlm, (sizes[0] // factor) ** 2)
    parameters = [*vlm.parameters(), *readout.parameters()]
    optimizer = torch.optim.AdamW(parameters, lr=lr, weight_decay=0.01)
    schedule = get_cosine_schedule_with_warmup(optimizer, warmup_steps, steps)
    generator = torch.Generator().manual_seed(seed)
    arguments = {
        "data": [str(root) for root in data],
        "steps": steps,
        "batch_size": batch_size,
        "lr": lr,
        "seed": seed,
    }
    arguments |= {
        "warmup_steps": warmup_steps,
        "turns": turns,
        "vocab_size": vocab_size,
        "preset": str(preset),
    }
    losses: list[float] = []
    localisation_losses: list[float] = []
    curve: list[dict] = []
    curve_items = None  # the held-out items and probe poses of the curve, resized once
    resume = output / "resume.pt"
    if resume.exists():
        state = torch.load(resume, weights_only=False)
        if state["arguments"] != arguments:
            raise ValueError(
                f"{resume} was written with {state['arguments']}, not {arguments}: rerun with those arguments "
                "to resume, or delete it to start over."
            )
        vlm.load_state_dict(state["model"])
        readout.load_state_dict(state["readout"])
        optimizer.load_state_dict(state["optimizer"])
        schedule.load_state_dict(state["schedule"])
        generator.set_state(state["generator"])
        losses, localisation_losses = state["losses"], state["localisation_losses"]
        curve = state.get("curve", [])
    output.mkdir(parents=True, exist_ok=True)
    vlm.train()
    bar = tqdm(
        range(len(losses), steps), desc="pretrain VLM", disable=not progress, initial=len(losses), total=steps
    )
    for step in bar:
        batch = dataset.batch(batch_size, generator)
        loss = chat.loss(batch)
        localisation = readout.loss(batch)
        optimizer.zero_grad()
        (loss + localisation_weight * localisation).backward()
        torch.nn.utils.clip_grad_norm_(parameters, 1.0)
        optimizer.step()
        schedule.step()
        losses.append(loss.item())
        localisation_losses.append(localisation.item())
        bar.set_postfix(
            loss=f"{np.mean(losses[-20:]):.3f}", localisation=f"{np.mean(localisation_losses[-20:]):.3f}"
        )
        if curve_every and (step + 1) % curve_every == 0:
            if curve_items is None:
                curve_items = (dataset.heldout_items(), dataset.probe_poses(CURVE_POSES))
            vlm.eval()
            curve.append(curve_point(chat, *curve_items, step + 1))
            vlm.train()
        if (step + 1) % save_every == 0 and step + 1 < steps:
            state = {"arguments": arguments, "model": vlm.state_dict(), "readout": readout.state_dict()}
            state |= {"optimizer": optimizer.state_dict(), "schedule": schedule.state_dict()}
            state |= {
                "generator": generator.get_state(),
                "losses": losses,
                "localisation_losses": localisation_losses,
                "curve": curve,
            }
            torch.save(state, resume)
    trained = time.monotonic()
    vlm.eval()
    vlm.save_pretrained(output)
    processor.save_pretrained(output)
    plot_losses(output / "loss_curve.png", losses, localisation_losses)
    if curve:
        plot_curve(output / "heldout_curve.png", curve)
    report = {
        **arguments,
        "threads": torch.get_num_threads(),
        "parameters": sum(p.numel() for p in vlm.parameters()),
        "train_conversations": len(dataset.train),
        "final_loss_mean_last_100": round(float(np.mean(losses[-100:])), 4),
        "losses": [round(value, 4) for value in losses],
        "localisation_losses": [round(value, 4) for value in localisation_losses],
        "curve": curve,
        "data_seconds": round(generated - started, 1),
        "train_seconds": round(trained - generated, 1),
    }
    if evaluate:
        report["heldout"] = grounding_report(chat, dataset.heldout_items())
        report["localisation"] = localisation_report(chat, dataset.probe_poses())
        report["evaluation_seconds"] = round(time.monotonic() - trained, 1)
    (output / "pretraining.json").write_text(json.dumps(report, indent=1) + "\n")
    resume.unlink(missing_ok=True)
    return report


def main(argv: list[str] | None = None) -> int:
    """Console entry point of `mantis-pretrain-vlm`."""
    parser = argparse.ArgumentParser(prog="mantis-pretrain-vlm", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--data",
        type=Path,
        nargs="+",
        required=True,
        help="mantis-grounding-qa sets (a single one is generated with the defaults if missing)",
    )
    parser.add_argument("--output", type=Path, required=True, help="folder for the pretrained model")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--warmup-steps", type=int, default=100)
    parser.add_argument("--turns", type=int, default=4, help="questions kept per training conversation")
    parser.add_argument("--vocab-size", type=int, default=768, help="LLM vocabulary (the tokenizer must fit)")
    parser.add_argument(
        "--localisation-weight",
        type=float,
        default=1.0,
        help="weight of the visual tokens' localisation loss",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--preset", type=Path, default=DEFAULT_PRESET, help="tiny preset whose vlm_config to train"
    )
    parser.add_argument("--save-every", type=int, default=250, help="steps between resume points")
    parser.add_argument(
        "--curve-every",
        type=int,
        default=0,
        help="steps between held-out evaluations of the learning curve (0: off)",
    )
    parser.add_argument(
        "--no-eval", dest="evaluate", action="store_false", help="skip the held-out evaluation"
    )
    args = parser.parse_args(argv)
    try:
        report = pretrain_vlm(**vars(args))
    except (ValueError, FileExistsError, FileNotFoundError) as error:
        print(f"mantis-pretrain-vlm: error: {error}", file=sys.stderr)
        return 2
    summary = {k: v for k, v in report.items() if k != "losses"}
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
