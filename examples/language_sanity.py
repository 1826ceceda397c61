"""Language sanity check of Mantis's backbone: ask it about a Fetch scene, train on scene QA, ask again.

    python examples/language_sanity.py [--steps 300] [--policy-path <ckpt>/pretrained_model] [--after-path <ckpt>]

Builds the tiny preset (random init) or loads `--policy-path`, and reports on a held-out scene-QA set:
* its greedy answer to a few questions about held-out frames;
* the exact-match accuracy per question kind, where the model's answer is the candidate (the item's "choices") with
  the highest log-likelihood, next to the majority-answer baseline;
* the language loss (the VLM's causal-LM cross-entropy on the answers).
Then it either trains `--steps` language-only stage-3 steps (LeRobot's AdamW preset over `get_optim_params`) or,
with `--after-path`, loads a trained checkpoint (e.g. a lerobot-train stage-3 run), and reports again. The scene-QA
sets are generated with `mantis-scene-qa` under `--output` unless `--train-qa` / `--eval-qa` are given. A JSON
summary lands in `<output>/summary.json`.
"""

import argparse
import json
import os
import time
from collections import Counter
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402
from lerobot.configs.types import FeatureType, PolicyFeature  # noqa: E402
from lerobot.utils.constants import ACTION, OBS_STATE  # noqa: E402

from lerobot_mantis.configuration_mantis import MantisConfig  # noqa: E402
from lerobot_mantis.datagen.scene_qa import generate_scene_qa  # noqa: E402
from lerobot_mantis.language.conversations import (  # noqa: E402
    ConversationDataset,
    choice_accuracy,  # noqa: E402
    without_answer,
)
from lerobot_mantis.modeling_mantis import MantisPolicy  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
TINY_PRESET = REPO / "configs" / "policy" / "mantis_tiny.json"


def load_policy(path: Path | None, train_qa: Path) -> MantisPolicy:
    """A checkpoint, or the tiny preset with Fetch's features (front 128², wrist 64², 4-D action), in stage 3."""
    stage = {"training_stage": "stage3", "language_data_path": str(train_qa)}
    if path is not None:
        overrides = [f"--{key}={value}" for key, value in stage.items()]
        return MantisPolicy.from_pretrained(
            path, config=MantisConfig.from_pretrained(path, cli_overrides=overrides)
        )
    config = MantisConfig.from_preset(TINY_PRESET, **stage)
    config.input_features = {
        "observation.images.front": PolicyFeature(FeatureType.VISUAL, (3, 128, 128)),
        "observation.images.wrist": PolicyFeature(FeatureType.VISUAL, (3, 64, 64)),
        OBS_STATE: PolicyFeature(FeatureType.STATE, (28,)),
    }
    config.output_features = {ACTION: PolicyFeature(FeatureType.ACTION, (4,))}
    return MantisPolicy(config)


@torch.no_grad()
def ask(policy: MantisPolicy, dataset: ConversationDataset, index: int, max_new_tokens: int = 6) -> str:
    """The backbone's greedy answer to item `index` (its question and images, without the answer)."""
    backbone = policy.backbone
    inputs = backbone.pack_conversations([without_answer(dataset[index])], add_generation_prompt=True)
    inputs.pop("labels")
    output = backbone.vlm.generate(**inputs, max_new_tokens=max_new_tokens, do_sample=False)
    return backbone.processor.tokenizer.decode(
        output[0, inputs["input_ids"].shape[1] :], skip_special_tokens=True
    )


@torch.no_grad()
def mean_language_loss(policy: MantisPolicy, dataset: ConversationDataset, batch_size: int = 16) -> float:
    """Language loss over the whole set, batch by batch."""
    losses = [
        policy.backbone.language_loss(
            [dataset[i] for i in range(start, min(start + batch_size, len(dataset)))]
        )
        for start in range(0, len(dataset), batch_size)
    ]
    return float(torch.stack(losses).mean())


def majority_baseline(dataset: ConversationDataset) -> dict[str, float]:
    """Accuracy of always answering each kind's most frequent answer."""
    answers: dict[str, Counter] = {}
    for messages, _, extra in dataset.items:
        answers.setdefault(extra["kind"], Counter())[messages[-1]["content"]] += 1
    baseline = {kind: max(c.values()) / sum(c.values()) for kind, c in sorted(answers.items())}
    baseline["overall"] = sum(max(c.values()) for c in answers.values()) / len(dataset)
    return baseline


def report(policy: MantisPolicy, dataset: ConversationDataset, probes: list[int], label: str) -> dict:
    """Print and return the greedy answers to the `probes` items, the choice accuracy and the language loss."""
    policy.eval()
    answers = {}
    for i in probes:
        messages = dataset.items[i][0]
        question = f"{messages[0]['content'].splitlines()[-1]} (truth: {messages[-1]['content']})"
        answers[question] = ask(policy, dataset, i)
    result = {
        "answers": answers,
        "accuracy": choice_accuracy(policy.backbone, dataset),
        "language_loss": mean_language_loss(policy, dataset),
    }
    print(f"--- {label}")
    for question, answer in result["answers"].items():
        print(f"  Q: {question}  A: {answer!r}")
    print("  accuracy: " + ", ".join(f"{k} {v:.0%}" for k, v in result["accuracy"].items()))
    print(f"  language loss: {result['language_loss']:.3f}")
    return result


def train_language(policy: MantisPolicy, steps: int, batch_size: int) -> list[float]:
    """`steps` optimizer steps on the language loss alone, with the stage's freezing and LeRobot's AdamW preset."""
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    dataset = ConversationDataset(policy.config.language_data_path)
    losses = []
    policy.train()
    for step in range(steps):
        loss = policy.backbone.language_loss(dataset.sample(batch_size))
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), policy.config.optimizer_grad_clip_norm)
        optimizer.step()
        losses.append(loss.item())
        if (step + 1) % 50 == 0:
            print(f"  step {step + 1}: language loss {sum(losses[-50:]) / 50:.3f}", flush=True)
    return losses


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--output", type=Path, default=REPO / "outputs" / "language_sanity")
    parser.add_argument("--train-qa", type=Path, help="scene-QA set to train on (default: generated)")
    parser.add_argument("--eval-qa", type=Path, help="held-out scene-QA set (default: generated)")
    parser.add_argument("--policy-path", type=Path, help="checkpoint to start from (default: tiny preset)")
    parser.add_argument(
        "--after-path", type=Path, help="trained checkpoint to compare with (instead of --steps)"
    )
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    args.output.mkdir(parents=True, exist_ok=True)
    train_qa = args.train_qa or args.output / "scene_qa_train"
    eval_qa = args.eval_qa or args.output / "scene_qa_eval"
    for root, scenes, seed in ((train_qa, 300, 0), (eval_qa, 60, 1_000_000)):
        if not root.exists():
            print(generate_scene_qa(root, scenes, seed=seed, progress=False))
    torch.manual_seed(args.seed)
    policy = load_policy(args.policy_path, train_qa)
    dataset = ConversationDataset(eval_qa)
    probes = [
        next(i for i, item in enumerate(dataset.items) if item[2]["kind"] == k) for k in ("colour", "gripper")
    ]
    summary = {
        "majority_baseline": majority_baseline(dataset),
        "before": report(policy, dataset, probes, "before"),
    }
    print(
        "  majority baseline: " + ", ".join(f"{k} {v:.0%}" for k, v in summary["majority_baseline"].items())
    )
    start = time.perf_counter()
    if args.after_path:
        policy = load_policy(args.after_path, train_qa)
        label = f"after ({args.after_path})"
    else:
        summary["train_losses"] = train_language(policy, args.steps, args.batch_size)
        label = f"after {args.steps} language steps ({time.perf_counter() - start:.0f} s)"
    summary["after"] = report(policy, dataset, probes, label)
    (args.output / "summary.json").write_text(json.dumps(summary, indent=1))
    print(f"Summary: {args.output / 'summary.json'}")


if __name__ == "__main__":
    main()
