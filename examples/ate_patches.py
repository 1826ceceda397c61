"""Visualise ATE on a Fetch rollout, like the paper's Fig. 5: target patches and dynamic patches on the primary frame.

    python examples/ate_patches.py --policy-path outputs/demo/FetchReach-v4/train/checkpoints/last/pretrained_model \\
        [--task FetchReach-v4] [--seed 0] [--steps 12] [--panels 4] [--out outputs/ate_patches.png]

The scripted expert drives the arm (so the motion does not depend on how well the policy is trained), while the
policy runs in `adaptive` mode on every observation, exactly as in `lerobot-eval`. Top row: the instruction ->
image attention on the frame, with the target patches the step's decision used (red, from the latest earlier query).
Bottom row: 1 - cosine similarity to the previous frame, with the dynamic patches (cyan); patches that are both are
drawn magenta, and the panel title says whether the env queried the model at that step.
"""

import argparse
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from lerobot.configs.policies import PreTrainedConfig  # noqa: E402
from lerobot.envs.utils import preprocess_observation  # noqa: E402
from lerobot.policies.factory import make_pre_post_processors  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402

from lerobot_mantis.envs.experts import make_expert  # noqa: E402
from lerobot_mantis.envs.fetch import make_fetch_env  # noqa: E402
from lerobot_mantis.inference.ate import patch_similarity  # noqa: E402
from lerobot_mantis.modeling_mantis import MantisPolicy  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DEMO_CHECKPOINT = REPO / "outputs/demo/FetchReach-v4/train/checkpoints/last/pretrained_model"


def load_policy(path: Path) -> tuple[MantisPolicy, object]:
    """The checkpoint in adaptive mode on the CPU, and its preprocessor."""
    config = PreTrainedConfig.from_pretrained(path)
    config.inference_mode, config.device = "adaptive", "cpu"
    policy = MantisPolicy.from_pretrained(path, config=config).eval()
    preprocessor, _ = make_pre_post_processors(
        config, pretrained_path=str(path), preprocessor_overrides={"device_processor": {"device": "cpu"}}
    )
    return policy, preprocessor


def to_batch(observation: dict, task: str, preprocessor) -> dict:
    """One env observation as lerobot-eval hands it to the policy."""
    batched = {
        "pixels": {camera: image[None] for camera, image in observation["pixels"].items()},
        "agent_pos": observation["agent_pos"][None],
    }
    return preprocessor({**preprocess_observation(batched), "task": [task]})


def draw_patches(
    ax, mask: np.ndarray, overlap: np.ndarray, grid: tuple[int, int], size: int, color: str
) -> None:
    """Outline the patches of `mask` (N,) on a (size x size) image in `color`, those also in `overlap` magenta."""
    rows, cols = grid
    height, width = size / rows, size / cols
    for patch in np.flatnonzero(mask):
        row, col = divmod(int(patch), cols)
        edge = "magenta" if overlap[patch] else color
        ax.add_patch(Rectangle((col * width, row * height), width, height, fill=False, lw=2, edgecolor=edge))


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--policy-path", type=Path, default=DEMO_CHECKPOINT)
    parser.add_argument("--task", default="FetchReach-v4")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=12, help="expert steps to run before the panels end")
    parser.add_argument("--panels", type=int, default=4, help="consecutive steps shown (the last ones)")
    parser.add_argument("--out", type=Path, default=REPO / "outputs/ate_patches.png")
    args = parser.parse_args()

    policy, preprocessor = load_policy(args.policy_path)
    env = make_fetch_env(args.task)
    expert = make_expert(args.task)
    observation, _ = env.reset(seed=args.seed)
    schedule = policy.ate_schedule
    shown = []
    with torch.inference_mode():
        for step in range(args.steps):
            batch = to_batch(observation, env.task_description, preprocessor)
            previous = schedule.previous
            targets_before = schedule.targets
            policy.select_action(batch)
            if step >= args.steps - args.panels:
                frames, grid = policy.token_frames(batch)
                attention = policy.query(batch, attention=True)[1][0]
                similarity = patch_similarity(previous, frames, grid)[0][0] if previous is not None else None
                shown.append(
                    {
                        "step": step,
                        "frame": frames[0].permute(1, 2, 0).clamp(0, 1).numpy(),
                        "grid": grid,
                        "attention": attention.numpy(),
                        "targets": (targets_before if targets_before is not None else schedule.targets)[
                            0
                        ].numpy(),
                        "dynamic": schedule.dynamic[0].numpy() if schedule.dynamic is not None else None,
                        "similarity": None if similarity is None else similarity.numpy(),
                        "queried": bool(policy.query_log[-1, 0]),
                    }
                )
            observation, _, terminated, truncated, _ = env.step(expert(env.last_raw_observation))
            if terminated or truncated:
                break
    env.close()

    fig, axes = plt.subplots(2, len(shown), figsize=(3.2 * len(shown), 6.6), squeeze=False)
    for col, item in enumerate(shown):
        rows, cols = item["grid"]
        size = item["frame"].shape[0]
        extent = (0, size, size, 0)
        dynamic = item["dynamic"] if item["dynamic"] is not None else np.zeros_like(item["targets"])
        overlap = dynamic & item["targets"]
        top, bottom = axes[0, col], axes[1, col]
        top.imshow(item["frame"], extent=extent)
        top.imshow(item["attention"].reshape(rows, cols), cmap="Reds", alpha=0.45, extent=extent)
        draw_patches(top, item["targets"], overlap, item["grid"], size, "red")
        top.set_title(f"step {item['step']}: {'query' if item['queried'] else 'no query'}")
        bottom.imshow(item["frame"], extent=extent)
        if item["similarity"] is not None:
            bottom.imshow(1 - item["similarity"].reshape(rows, cols), cmap="Blues", alpha=0.45, extent=extent)
            draw_patches(bottom, dynamic, overlap, item["grid"], size, "cyan")
        for ax in (top, bottom):
            ax.set_xticks([])
            ax.set_yticks([])
    axes[0, 0].set_ylabel("attention, target patches")
    axes[1, 0].set_ylabel("1 - cosine, dynamic patches")
    fig.suptitle(f"{args.task}, seed {args.seed}: {env.task_description!r}")
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=120)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
