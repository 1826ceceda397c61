"""Does a Mantis checkpoint look at its inputs, and through which path? Prints, for one input of the action head
at a time rolled across a batch, how much the predicted action chunks change and how far they then are from the
dataset's chunks, and the collapse figures (relative across-batch spread of visual tokens and [ACT] states).

    .venv/bin/python benchmarks/conditioning.py --policy-path <ckpt>/pretrained_model --dataset-root <dataset>

Frames are drawn at random from the dataset (default 64, seed 0) and normalised by the checkpoint's own
preprocessor. Each probe rolls ONE input by one sample across the batch, the rest and the diffusion noise seed
fixed (see `lerobot_mantis.inference.conditioning.conditioning_report`):
- on the backbone's output, before the action head: `act_states` (the [ACT] states, the paper's only condition),
  `visual_skip` (the primary image's tokens of `action_visual_skip`), `wrist_skip` (the wrist image's, with
  `action_wrist_skip`), `instruction_skip` (the states of `action_instruction_tokens`);
- on the policy's inputs: `images` (every camera), `primary_image`, `wrist_image`, `instruction`, `state`.
A path the actions follow changes the chunk far more than a new noise seed does (`change_vs_noise` >> 1) and
predicts worse rolled (its `mse_to_truth` > the unrolled `mse_to_truth`); a dead one is ~0 and unchanged. Probes
of paths the checkpoint does not have are listed under `absent`. The instruction probes only mean something on a
dataset with several instructions (`distinct_instructions`).
"""

import argparse
import json
from pathlib import Path

import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.policies.factory import get_policy_class, make_pre_post_processors
from lerobot.utils.constants import ACTION

from lerobot_mantis.inference.conditioning import PROBES, conditioning_report


def checkpoint_arguments(description: str) -> argparse.ArgumentParser:
    """The command line every checkpoint diagnostic starts from: `--policy-path` and `--dataset-root`."""
    parser = argparse.ArgumentParser(
        description=description, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--policy-path", type=Path, required=True, help="a pretrained_model folder")
    parser.add_argument("--dataset-root", type=Path, required=True, help="a LeRobotDataset folder")
    return parser


def stack_frames(samples: list[dict], extra_keys: tuple[str, ...] = ()) -> dict:
    """Dataset items stacked into one batch: the observation keys (no pads), `extra_keys` and the task strings."""
    keys = [k for k in samples[0] if k.startswith("observation.") and not k.endswith("_is_pad")]
    batch = {k: torch.stack([s[k] for s in samples]) for k in [*keys, *extra_keys]}
    batch["task"] = [s["task"] for s in samples]
    return batch


def load_batch(dataset_root: Path, frames: int, seed: int, preprocessor, config) -> dict:
    """`frames` random dataset frames with their action chunks, stacked and normalised like a training batch."""
    repo_id = f"local/{dataset_root.name}"
    fps = LeRobotDatasetMetadata(repo_id, root=dataset_root).fps
    delta_timestamps = {ACTION: [i / fps for i in config.action_delta_indices]}
    dataset = LeRobotDataset(repo_id, root=dataset_root, delta_timestamps=delta_timestamps)
    indices = torch.randperm(len(dataset), generator=torch.Generator().manual_seed(seed))[:frames].tolist()
    return preprocessor(stack_frames([dataset[i] for i in indices], (ACTION,)))


def load_policy(policy_path: Path) -> tuple:
    """A checkpoint's policy (eval mode, on the CPU) and its saved pre- and postprocessor."""
    config = PreTrainedConfig.from_pretrained(policy_path)
    config.device = "cpu"
    policy = get_policy_class(config.type).from_pretrained(policy_path, config=config).eval()
    preprocessor, postprocessor = make_pre_post_processors(config, pretrained_path=str(policy_path))
    return policy, preprocessor, postprocessor


def main(argv: list[str] | None = None) -> dict:
    parser = checkpoint_arguments(__doc__)
    parser.add_argument("--frames", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--probes", nargs="+", choices=PROBES, default=list(PROBES), help="the probes to run (default: all)"
    )
    args = parser.parse_args(argv)

    policy, preprocessor, _ = load_policy(args.policy_path)
    config = policy.config
    batch = load_batch(args.dataset_root, args.frames, args.seed, preprocessor, config)
    report = conditioning_report(policy, batch, seed=args.seed, probes=tuple(args.probes))
    report = {"policy_path": str(args.policy_path), "dataset_root": str(args.dataset_root), **report}
    print(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
