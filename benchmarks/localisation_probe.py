"""Do a checkpoint's visual tokens say where the block and the gripper are? A ridge probe on held-out episodes.

    .venv/bin/python benchmarks/localisation_probe.py --policy-path <ckpt>/pretrained_model --dataset-root <pick>

Encodes frames of a single-block Fetch recording (FetchPickAndPlace-v4 / FetchPush-v4: the state starts with the
gripper's and the block's positions) with the checkpoint's backbone, fits a ridge regression from the primary image's
visual tokens to the gripper's and the block's xy on the first 80 % of the episodes and reports, on frames of the
other episodes, R² and the mean error in cm (best of five ridge strengths). The same is printed for a freshly
initialised policy of the same config (optionally changed by `--init-overrides`, e.g. a larger primary image), which
tells whether training sharpened the features.
"""

import dataclasses
import json

import numpy as np
import torch
from conditioning import checkpoint_arguments, load_policy, stack_frames
from lerobot.datasets import LeRobotDataset
from lerobot.utils.constants import OBS_STATE
from tqdm import tqdm

from lerobot_mantis.modeling_mantis import MantisPolicy

TARGETS = {"gripper_xy": [0, 1], "block_xy": [3, 4]}
RIDGE_STRENGTHS = (1.0, 10.0, 100.0, 1000.0, 10000.0)


def encode(
    policy, preprocessor, dataset: LeRobotDataset, indices: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Flattened primary-image visual tokens (N, Np·D) and the raw states (N, S) of the given dataset frames."""
    features, states = [], []
    for start in tqdm(range(0, len(indices), 32), desc="encoding", leave=False):
        batch = stack_frames([dataset[int(i)] for i in indices[start : start + 32]])
        states.append(batch[OBS_STATE].numpy())
        batch = preprocessor(batch)
        with torch.no_grad():
            features.append(policy.encode(batch).visual_tokens.flatten(1).numpy())
    return np.concatenate(features), np.concatenate(states)


def probe(train: tuple[np.ndarray, np.ndarray], test: tuple[np.ndarray, np.ndarray]) -> dict:
    """Held-out R² and mean error (cm) of a kernel-form ridge fit per target."""
    (x, s), (x_test, s_test) = train, test
    mean, std = x.mean(0), x.std(0) + 1e-6
    x, x_test = (x - mean) / std, (x_test - mean) / std
    gram, cross = x @ x.T, x_test @ x.T
    report = {}
    for name, dims in TARGETS.items():
        y, y_test = s[:, dims], s_test[:, dims]
        fits = []
        for strength in RIDGE_STRENGTHS:
            predicted = cross @ np.linalg.solve(gram + strength * np.eye(len(x)), y - y.mean(0)) + y.mean(0)
            r2 = 1 - ((predicted - y_test) ** 2).sum() / ((y_test - y_test.mean(0)) ** 2).sum()
            error_cm = 100 * np.linalg.norm(predicted - y_test, axis=1).mean()
            fits.append((float(r2), float(error_cm)))
        r2, error_cm = max(fits)
        report[name] = {"r2": round(r2, 3), "mean_error_cm": round(error_cm, 2)}
    return report


def main() -> None:
    parser = checkpoint_arguments(__doc__)
    parser.add_argument("--train-frames", type=int, default=640)
    parser.add_argument("--test-frames", type=int, default=320)
    parser.add_argument(
        "--init-overrides", type=json.loads, default={}, help="e.g. '{\"primary_image_size\": 224}'"
    )
    args = parser.parse_args()

    policy, preprocessor, _ = load_policy(args.policy_path)
    dataset = LeRobotDataset(f"local/{args.dataset_root.name}", root=args.dataset_root)
    episodes = np.asarray(dataset.hf_dataset["episode_index"])
    held_out = episodes >= np.quantile(np.unique(episodes), 0.8)
    rng = np.random.default_rng(0)
    train = rng.choice(np.flatnonzero(~held_out), args.train_frames, replace=False)
    test = rng.choice(np.flatnonzero(held_out), args.test_frames, replace=False)

    torch.manual_seed(0)
    fresh = MantisPolicy(dataclasses.replace(policy.config, **args.init_overrides)).eval()
    for label, model in (("trained", policy), ("initialised", fresh)):
        report = probe(
            encode(model, preprocessor, dataset, train), encode(model, preprocessor, dataset, test)
        )
        overrides = f" {args.init_overrides}" if label == "initialised" and args.init_overrides else ""
        print(f"{label}{overrides}: {json.dumps(report)}")


if __name__ == "__main__":
    main()
