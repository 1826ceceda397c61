"""Foresight quality of the DVF head: predicted vs real future frames against "nothing moves", as numbers and a grid.

    mantis-foresight --policy-path outputs/train/.../checkpoints/last/pretrained_model \\
        --dataset-root <held-out episodes> [--samples 256] [--steps 30] [--output outputs/foresight]

For each sampled dataset frame o_t (spread over the episodes) the DVF head is sampled (30 DPM-Solver steps) and
its predicted o_{t+gap}, decoded by the DC-AE's own decoder (the paper's path), is compared with the recorded one.
Next to it, at the DVF resolution: the persistence baseline (o_t itself as the prediction: "nothing moves") and the
DC-AE's ceiling (its reconstruction of the real future frame). Every figure is given over all frames and over the
frames where the scene moves (`MOVING_PIXEL_FRACTION` of the pixels change by more than `MOVING_PIXEL_CHANGE`),
where persistence is wrong. The batch goes through the checkpoint's own preprocessor, so policies that read the
robot state work too. Written: ``foresight_grid.png`` (moving frames first) and ``metrics.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
import torch.nn.functional as F
from lerobot.configs.policies import PreTrainedConfig
from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.policies.factory import make_pre_post_processors
from lerobot.utils.constants import OBS_STATE
from PIL import Image, ImageDraw
from torch import Tensor

from lerobot_mantis.model.image_prep import resize_center_crop
from lerobot_mantis.modeling_mantis import MantisPolicy

# Any id works for a complete local dataset folder: nothing is fetched.
LOCAL_REPO_ID = "local/foresight"
MOVING_PIXEL_CHANGE = 0.1  # in [0, 1], any channel
MOVING_PIXEL_FRACTION = 0.005
EVAL_BATCH = 32


def psnr(pred: Tensor, target: Tensor, data_range: float = 1.0) -> Tensor:
    """Peak signal-to-noise ratio in dB per image of (B, C, H, W) batches."""
    mse = (pred.float() - target.float()).pow(2).flatten(1).mean(1)
    return 10 * torch.log10(data_range**2 / mse)


def ssim(
    pred: Tensor, target: Tensor, data_range: float = 1.0, window: int = 11, sigma: float = 1.5
) -> Tensor:
    """Structural similarity (Wang et al. 2004: 11x11 Gaussian window, sigma 1.5, K1 0.01, K2 0.03) per image,
    averaged over channels and the valid window positions."""
    channels = pred.shape[1]
    coords = torch.arange(window, dtype=torch.float64) - (window - 1) / 2
    gauss = torch.exp(-(coords**2) / (2 * sigma**2))
    gauss = gauss / gauss.sum()
    kernel = (gauss[:, None] * gauss[None, :]).expand(channels, 1, window, window).to(pred.device)

    def blur(x: Tensor) -> Tensor:
        return F.conv2d(x, kernel, groups=channels)

    x, y = pred.double(), target.double()  # float64: E[x²] - E[x]² cancels badly in float32
    c1, c2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
    mu_x, mu_y = blur(x), blur(y)
    var_x = blur(x * x) - mu_x**2
    var_y = blur(y * y) - mu_y**2
    cov = blur(x * y) - mu_x * mu_y
    index = ((2 * mu_x * mu_y + c1) * (2 * cov + c2)) / ((mu_x**2 + mu_y**2 + c1) * (var_x + var_y + c2))
    return index.flatten(1).mean(1)


def load_policy(policy_path: str | Path) -> tuple[MantisPolicy, object]:
    """A checkpoint's policy (eval mode) and its saved preprocessor."""
    config = PreTrainedConfig.from_pretrained(policy_path)
    policy = MantisPolicy.from_pretrained(policy_path, config=config).eval()
    preprocessor, _ = make_pre_post_processors(config, pretrained_path=str(policy_path))
    return policy, preprocessor


def open_dataset(dataset_root: str | Path, policy: MantisPolicy) -> LeRobotDataset:
    """A LeRobotDataset whose camera frames come as (2, C, H, W): the observation and the frame `gap` steps later."""
    config = policy.config
    fps = LeRobotDatasetMetadata(LOCAL_REPO_ID, root=dataset_root).fps
    delta = {key: [0.0, config.gap / fps] for key in config.camera_keys if key}
    return LeRobotDataset(LOCAL_REPO_ID, root=dataset_root, delta_timestamps=delta)


def spread_indices(
    dataset: LeRobotDataset, gap: int, samples: int, seed: int = 0
) -> tuple[list[int], list[int]]:
    """`samples` frame indices spread evenly over the episodes (a random step each, at least `gap` before the
    episode's end), and the episode of each."""
    generator = torch.Generator().manual_seed(seed)
    episodes = [i * dataset.num_episodes // samples for i in range(samples)]
    indices = []
    for episode in episodes:
        row = dataset.meta.episodes[episode]
        start, stop = row["dataset_from_index"], row["dataset_to_index"] - gap
        if stop <= start:
            raise ValueError(f"Episode {episode} is shorter than the foresight gap ({gap} frames).")
        indices.append(int(torch.randint(start, stop, (1,), generator=generator)))
    return indices, episodes


def foresight_batch(dataset: LeRobotDataset, indices: list[int], policy: MantisPolicy, preprocessor) -> dict:
    """The observations at `indices` of an `open_dataset` (camera tensors (B, 2, C, H, W): current, future, as in
    training; the state when the policy reads it), through the checkpoint's `preprocessor`."""
    items = [dataset[i] for i in indices]
    config = policy.config
    keys = [key for key in config.camera_keys if key] + ([OBS_STATE] if config.use_state else [])
    batch = {key: torch.stack([item[key] for item in items]) for key in keys}
    batch["task"] = [item["task"] for item in items]
    return preprocessor(batch)


def moving(current: Tensor, future: Tensor) -> Tensor:
    """(B,) bool: frames where the scene moves between `current` and `future` ((B, 3, S, S) in [0, 1])."""
    changed = (future - current).abs().amax(dim=1) > MOVING_PIXEL_CHANGE
    return changed.float().flatten(1).mean(1) >= MOVING_PIXEL_FRACTION


@torch.no_grad()
def evaluate_foresight(policy: MantisPolicy, batch: dict, steps: int, seed: int = 0) -> dict:
    """Frames and per-sample metrics of `policy`'s DVF predictions on a `foresight_batch`, in chunks."""
    dvf = policy.dvf_head
    device = dvf.vae.device
    generator = torch.Generator().manual_seed(seed)
    size = len(batch["task"])
    frames: dict[str, list[Tensor]] = {"current": [], "future": [], "reconstructed": [], "predicted": []}
    latent_mse = []
    for start in range(0, size, EVAL_BATCH):
        part = {
            key: value[start : start + EVAL_BATCH].to(device) if isinstance(value, Tensor) else value
            for key, value in batch.items()
        }
        part["task"] = batch["task"][start : start + EVAL_BATCH]
        primary = part[policy.config.camera_keys[0]]
        target = dvf.encode_target(primary[:, 1])
        latents = policy.predict_future_latents(part, steps, generator)
        frames["current"].append(resize_center_crop(primary[:, 0], dvf.image_size))
        frames["future"].append(resize_center_crop(primary[:, 1], dvf.image_size))
        frames["reconstructed"].append(dvf.decode(target))
        frames["predicted"].append(dvf.decode(latents))
        latent_mse.append((latents - target).pow(2).flatten(1).mean(1))
    frames = {name: torch.cat(parts) for name, parts in frames.items()}
    current, future = frames["current"], frames["future"]
    metrics = {
        "psnr": psnr(frames["predicted"], future),
        "ssim": ssim(frames["predicted"], future),
        "persistence_psnr": psnr(current, future),
        "persistence_ssim": ssim(current, future),
        "ceiling_psnr": psnr(frames["reconstructed"], future),
        "ceiling_ssim": ssim(frames["reconstructed"], future),
        "latent_mse": torch.cat(latent_mse),
    }
    return {"frames": frames, "metrics": metrics, "moving": moving(current, future)}


def write_grid(path: str | Path, columns: dict[str, Tensor], scale: int = 2) -> Path:
    """A PNG with one column per entry of `columns` ((B, 3, S, S) in [0, 1]) and one row per sample."""
    tiles = [torch.cat(list(images.float().clamp(0, 1).cpu()), dim=1) for images in columns.values()]
    grid = torch.cat(tiles, dim=2)  # (3, B*S, K*S)
    grid = F.interpolate(grid[None], scale_factor=scale, mode="nearest")[0]
    body = Image.fromarray((grid.permute(1, 2, 0) * 255).round().byte().numpy())
    header = 14
    image = Image.new("RGB", (body.width, body.height + header), "white")
    image.paste(body, (0, header))
    draw = ImageDraw.Draw(image)
    width = body.width // len(columns)
    for i, label in enumerate(columns):
        draw.text((i * width + 2, 1), label, fill="black")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    image.save(path)
    return path


def summarize(metrics: dict[str, Tensor], keep: Tensor) -> dict[str, float]:
    """Means of the per-sample metrics over the samples in `keep`, the count, and the PSNR/SSIM gains over
    persistence (NaN when `keep` selects none)."""
    summary = {name: round(values[keep].mean().item(), 4) for name, values in metrics.items()}
    summary["frames"] = int(keep.sum())
    summary["psnr_gain_over_persistence_db"] = round(summary["psnr"] - summary["persistence_psnr"], 4)
    summary["ssim_gain_over_persistence"] = round(summary["ssim"] - summary["persistence_ssim"], 4)
    return summary


def run_foresight(
    policy_path: str | Path,
    dataset_root: str | Path,
    output: str | Path,
    samples: int = 256,
    steps: int = 30,
    seed: int = 0,
    grid_rows: int = 8,
) -> dict:
    """Evaluate the policy at `policy_path` on `dataset_root`; write the grid and metrics.json; return the report."""
    output = Path(output)
    policy, preprocessor = load_policy(policy_path)
    dataset = open_dataset(dataset_root, policy)
    indices, episodes = spread_indices(dataset, policy.config.gap, samples, seed)
    batch = foresight_batch(dataset, indices, policy, preprocessor)
    result = evaluate_foresight(policy, batch, steps, seed)
    frames, metrics, is_moving = result["frames"], result["metrics"], result["moving"]
    shown = torch.cat([torch.nonzero(is_moving)[:, 0], torch.nonzero(~is_moving)[:, 0]])[:grid_rows]
    gap = policy.config.gap
    grid = write_grid(
        output / "foresight_grid.png",
        {
            "o_t = persistence": frames["current"][shown],
            f"real o_t+{gap}": frames["future"][shown],
            "DC-AE(real)": frames["reconstructed"][shown],
            "predicted": frames["predicted"][shown],
        },
    )
    report = {
        "policy_path": str(policy_path),
        "dataset_root": str(dataset_root),
        "gap": gap,
        "sampling_steps": steps,
        "episodes": sorted(set(episodes)),
        "all": summarize(metrics, torch.ones_like(is_moving)),
        "moving": summarize(metrics, is_moving),
        "grid": str(grid),
    }
    output.mkdir(parents=True, exist_ok=True)
    (output / "metrics.json").write_text(json.dumps(report, indent=2))
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="mantis-foresight", description=__doc__.split("\n\n")[0])
    parser.add_argument("--policy-path", type=Path, required=True, help="a trained pretrained_model folder")
    parser.add_argument(
        "--dataset-root",
        type=Path,
        required=True,
        help="LeRobotDataset folder to sample from (held-out episodes)",
    )
    parser.add_argument("--output", type=Path, default=Path("outputs/foresight"))
    parser.add_argument("--samples", type=int, default=256, help="observations (spread over the episodes)")
    parser.add_argument("--steps", type=int, default=30, help="DVF sampling steps (the paper: 30)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    report = run_foresight(
        args.policy_path, args.dataset_root, args.output, args.samples, args.steps, args.seed
    )
    print(
        f"{'frames':8s} {'n':>4s} {'predicted':>17s} {'persistence':>17s} {'DC-AE ceiling':>17s} {'gain':>9s}"
    )
    for name in ("all", "moving"):
        m = report[name]
        print(
            f"{name:8s} {m['frames']:4d} {m['psnr']:6.2f} dB {m['ssim']:.3f}  {m['persistence_psnr']:6.2f} dB "
            f"{m['persistence_ssim']:.3f}  {m['ceiling_psnr']:6.2f} dB {m['ceiling_ssim']:.3f}  "
            f"{m['psnr_gain_over_persistence_db']:+6.2f} dB"
        )
    print(f"Grid: {report['grid']}  metrics: {Path(args.output) / 'metrics.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
