"""Does a checkpoint still load to the same policy after a code change? Fingerprint it before, compare after.

    .venv/bin/python benchmarks/checkpoint_fingerprint.py --policy-path <ckpt>/pretrained_model \
        --dataset-root <dataset> --save before.pt          # on the old code
    .venv/bin/python benchmarks/checkpoint_fingerprint.py --policy-path <ckpt>/pretrained_model \
        --dataset-root <dataset> --compare before.pt       # on the new code

The fingerprint is every loaded weight (by name) and the action chunks predicted for 16 dataset frames with a fixed
noise seed. LeRobot loads checkpoints with `strict=False`, so a renamed module would load silently with random
weights: the comparison names every missing, extra or changed weight and the largest action difference.
"""

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from conditioning import checkpoint_arguments, load_batch, load_policy  # noqa: E402


@torch.no_grad()
def fingerprint(policy_path: Path, dataset_root: Path, frames: int = 16) -> dict:
    """The policy's weights and its predicted chunks for `frames` dataset frames (noise seed 0)."""
    policy, preprocessor, _ = load_policy(policy_path)
    batch = load_batch(dataset_root, frames, 0, preprocessor, policy.config)
    inputs = {k: v for k, v in batch.items() if not k.startswith("action")}
    chunk = policy.predict_action_chunk(inputs, generator=torch.Generator().manual_seed(0))
    return {"weights": {k: v.clone() for k, v in policy.state_dict().items()}, "actions": chunk}


def differences(before: dict, after: dict) -> list[str]:
    """What differs between two fingerprints, one line each; empty when they are identical."""
    lines = [f"missing after: {k}" for k in before["weights"].keys() - after["weights"].keys()]
    lines += [f"new after: {k}" for k in after["weights"].keys() - before["weights"].keys()]
    lines += [
        f"changed: {k}"
        for k in before["weights"].keys() & after["weights"].keys()
        if not torch.equal(before["weights"][k], after["weights"][k])
    ]
    action_gap = (before["actions"] - after["actions"]).abs().max().item()
    if action_gap > 0:
        lines.append(f"actions differ by up to {action_gap:.3g}")
    return lines


def main() -> int:
    parser = checkpoint_arguments(__doc__)
    action = parser.add_mutually_exclusive_group(required=True)
    action.add_argument("--save", type=Path, help="write the fingerprint here")
    action.add_argument("--compare", type=Path, help="compare with a fingerprint written by --save")
    args = parser.parse_args()
    current = fingerprint(args.policy_path, args.dataset_root)
    print(f"{len(current['weights'])} weights, actions {tuple(current['actions'].shape)}")
    if args.save:
        torch.save(current, args.save)
        print(f"saved -> {args.save}")
        return 0
    lines = differences(torch.load(args.compare), current)
    print("\n".join(lines) if lines else "identical weights and actions")
    return 1 if lines else 0


if __name__ == "__main__":
    sys.exit(main())
