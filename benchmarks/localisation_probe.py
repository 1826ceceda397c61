"""Where does a checkpoint know the block and the gripper are? Ridge probes on thousands of distinct layouts.

    .venv/bin/python benchmarks/localisation_probe.py --policy-path <ckpt>/pretrained_model \\
        --grounding-root data/grounding [--task FetchPickAndPlace-v4]

The poses come from a `mantis-grounding-qa` set (``train``: reset seeds 0-899, two layouts each; ``heldout``: seeds
900-949), whose items record every object's position in table cm. Each pose's front and wrist frames and the task's
instruction go through the checkpoint's own preprocessor and backbone, and a ridge regression reads the block's and
the gripper's xy from the primary image's visual tokens and from the [ACT] states (the action head's input). The
ridge strength is chosen on the last fifth of the training poses, the error (mean Euclidean, cm) is reported on the
held-out layouts, next to predicting the mean position. `--compare-init` adds the same probes on the checkpoint's
architecture freshly initialised, which tells what training (or pretraining) put there.
"""

import argparse
import dataclasses
import json
from pathlib import Path

import torch
from conditioning import load_policy
from tqdm import tqdm

from lerobot_mantis.envs.instructions import instruction_for
from lerobot_mantis.language.conversations import ConversationDataset, load_image
from lerobot_mantis.modeling_mantis import MantisPolicy
from lerobot_mantis.tools.grounding_eval import probe_error, xy_error

TARGETS = ("block", "gripper")


def grounding_poses(root: Path, task: str, limit: int) -> list[tuple[list[Path], dict]]:
    """(front and wrist image paths, positions) of up to `limit` distinct poses of `task` in a grounding set."""
    poses, seen = [], set()
    for _, images, meta in ConversationDataset(root).items:
        if meta["task"] != task or images[0] in seen or "block" not in meta["positions"]:
            continue
        seen.add(images[0])
        poses.append((images, meta["positions"]))
        if len(poses) == limit:
            break
    return poses


@torch.no_grad()
def features(policy, preprocessor, poses: list, task: str) -> dict[str, torch.Tensor]:
    """Flattened visual tokens and [ACT] states of every pose, as the checkpoint computes them at inference."""
    front_key, wrist_key = policy.config.camera_keys
    instruction = instruction_for(task, 0, "id")
    visual, act = [], []
    for start in tqdm(range(0, len(poses), 32), desc="encoding", leave=False):
        chunk = poses[start : start + 32]
        batch = {
            front_key: torch.stack([load_image(images[0]) for images, _ in chunk]),
            "task": [instruction] * len(chunk),
        }
        if wrist_key is not None:
            batch[wrist_key] = torch.stack([load_image(images[1]) for images, _ in chunk])
        encoded = policy.encode(preprocessor(batch))
        visual.append(encoded.visual_tokens.flatten(1).float())
        act.append(encoded.action_states.flatten(1).float())
    return {"visual_tokens": torch.cat(visual), "act_states": torch.cat(act)}


def localisation(policy, preprocessor, splits: dict[str, list], task: str) -> dict:
    """Held-out xy error (cm) of each target from each feature, and of the mean position."""
    encoded = {split: features(policy, preprocessor, poses, task) for split, poses in splits.items()}
    report = {}
    for target in TARGETS:
        truth = {split: torch.tensor([p[target][:2] for _, p in poses]) for split, poses in splits.items()}
        mean = truth["train"].mean(0, keepdim=True).expand_as(truth["heldout"])
        report[f"{target}_xy_mean_guess_cm"] = round(float(xy_error(mean, truth["heldout"])), 3)
        for name in ("visual_tokens", "act_states"):
            report[f"{target}_xy_from_{name}_cm"] = probe_error({s: encoded[s][name] for s in splits}, truth)
    return report


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--policy-path", type=Path, required=True, help="a pretrained_model folder")
    parser.add_argument("--grounding-root", type=Path, required=True, help="a mantis-grounding-qa set")
    parser.add_argument("--task", default="FetchPickAndPlace-v4", help="whose poses and instruction to use")
    parser.add_argument("--train-poses", type=int, default=3000)
    parser.add_argument("--heldout-poses", type=int, default=600)
    parser.add_argument("--compare-init", action="store_true", help="also probe a freshly initialised policy")
    args = parser.parse_args(argv)

    policy, preprocessor, _ = load_policy(args.policy_path)
    if policy.config.use_state:
        raise SystemExit("This probe feeds frames only: pass a checkpoint trained without the robot state.")
    splits = {
        "train": grounding_poses(args.grounding_root / "train", args.task, args.train_poses),
        "heldout": grounding_poses(args.grounding_root / "heldout", args.task, args.heldout_poses),
    }
    result = {"task": args.task, "poses": {s: len(p) for s, p in splits.items()}}
    result["trained"] = localisation(policy, preprocessor, splits, args.task)
    if args.compare_init:
        torch.manual_seed(0)
        fresh = MantisPolicy(dataclasses.replace(policy.config)).eval()
        result["initialised"] = localisation(fresh, preprocessor, splits, args.task)
    print(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()
