"""Foresight quality of the DVF head: predicted vs real future frames, as a PNG grid and PSNR/SSIM numbers.

    mantis-foresight --policy-path outputs/train/.../checkpoints/last/pretrained_model \\
        --dataset-root outputs/demo/FetchReach-v4/dataset [--samples 8] [--steps 30] [--output outputs/foresight]

For each sampled dataset frame o_t the DVF head is sampled (30 DPM-Solver steps) and its predicted o_{t+gap} is
compared with the recorded one, for the trained policy and for an untrained one of the same architecture (fresh
trainable weights, the same frozen DC-AE). Written: ``foresight_grid.png`` and ``metrics.json``.

Predicted latents are turned into frames two ways. The DC-AE's own decoder is the paper's; with a random-init
DC-AE (the tiny preset) it decodes noise, so a *probe decoder* is also fitted: a linear map from each latent cell's
3x3 neighbourhood to its pixel patch, by ridge regression on DC-AE latents of real frames from the episodes not
evaluated. Metrics, all at the DVF resolution: PSNR/SSIM of the predicted vs the real frame through either
decoder, each decoder's ceiling (its decoding of the real frame's own latent), the latent MSE, and the
no-motion baseline (o_t as the prediction).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
import torch.nn.functional as F
from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata
from PIL import Image, ImageDraw
from torch import Tensor

from lerobot_mantis.model.image_prep import resize_center_crop
from lerobot_mantis.modeling_mantis import MantisPolicy

# Any id works for a complete local dataset folder: nothing is fetched.
LOCAL_REPO_ID = "local/foresight"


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


def foresight_batch(
    dataset_root: str | Path, policy: MantisPolicy, samples: int, seed: int = 0
) -> tuple[dict, list[int]]:
    """`samples` observations, one per episode spread over a LeRobotDataset, with the primary frame `gap` steps
    later (camera tensors (B, 2, C, H, W): current, future, as in training); and those episodes."""
    config = policy.config
    fps = LeRobotDatasetMetadata(LOCAL_REPO_ID, root=dataset_root).fps
    delta = {key: [0.0, config.gap / fps] for key in filter(None, config.camera_keys)}
    dataset = LeRobotDataset(LOCAL_REPO_ID, root=dataset_root, delta_timestamps=delta)
    generator = torch.Generator().manual_seed(seed)
    episodes = torch.linspace(0, dataset.num_episodes - 1, samples).round().long().tolist()
    items = []
    for episode in episodes:
        row = dataset.meta.episodes[episode]
        start, stop = row["dataset_from_index"], row["dataset_to_index"] - config.gap
        if stop <= start:
            raise ValueError(f"Episode {episode} is shorter than the foresight gap ({config.gap} frames).")
        items.append(dataset[int(torch.randint(start, stop, (1,), generator=generator))])
    batch = {key: torch.stack([item[key] for item in items]) for key in delta}
    batch["task"] = [item["task"] for item in items]
    return batch, episodes


class ProbeDecoder:
    """Linear decoder from DC-AE latents to frames: each latent cell's 3x3 neighbourhood (plus a bias) maps to its
    f x f RGB patch (f = the DC-AE's downsampling), fitted in closed form by ridge regression."""

    def __init__(self, weight: Tensor, factor: int):
        self.weight = weight  # (C * 9 + 1, 3 * f * f)
        self.factor = factor

    @staticmethod
    def _features(latents: Tensor) -> Tensor:
        cells = F.unfold(latents.float(), 3, padding=1).transpose(1, 2)  # (B, h*w, C*9)
        return torch.cat([cells, torch.ones_like(cells[..., :1])], dim=-1).flatten(0, 1)

    @classmethod
    def fit_latents(cls, latents: Tensor, images: Tensor, ridge: float = 1e-3) -> ProbeDecoder:
        """Fit on latents (N, C, h, w) and their frames (N, 3, h*f, w*f)."""
        factor = images.shape[-1] // latents.shape[-1]
        x = cls._features(latents)
        y = F.unfold(images.float(), factor, stride=factor).transpose(1, 2).flatten(0, 1)
        gram = x.T @ x
        gram += ridge * gram.diagonal().mean() * torch.eye(gram.shape[0], device=gram.device)
        return cls(torch.linalg.solve(gram, x.T @ y), factor)

    @classmethod
    @torch.no_grad()
    def fit(cls, dvf, frames: Tensor, ridge: float = 1e-3) -> ProbeDecoder:
        """Fit on real frames (N, 3, H, W) in [0, 1], encoded by `dvf`'s DC-AE."""
        latents = torch.cat([dvf.encode_target(chunk) for chunk in frames.split(64)])
        return cls.fit_latents(latents, resize_center_crop(frames.to(latents.device), dvf.image_size), ridge)

    def __call__(self, latents: Tensor) -> Tensor:
        b, _, h, w = latents.shape
        patches = (self._features(latents) @ self.weight).view(b, h * w, -1).transpose(1, 2)
        size = (h * self.factor, w * self.factor)
        return F.fold(patches, size, self.factor, stride=self.factor).clamp(0.0, 1.0)


def probe_frames(
    dataset_root: str | Path, policy: MantisPolicy, exclude: set[int], count: int = 512
) -> Tensor:
    """Up to `count` primary frames, evenly spaced over the episodes not in `exclude` (all if none are left)."""
    dataset = LeRobotDataset(LOCAL_REPO_ID, root=dataset_root)
    episodes = [e for e in range(dataset.num_episodes) if e not in exclude] or list(
        range(dataset.num_episodes)
    )
    indices = [
        i
        for e in episodes
        for i in range(
            dataset.meta.episodes[e]["dataset_from_index"], dataset.meta.episodes[e]["dataset_to_index"]
        )
    ]
    step = max(1, len(indices) // count)
    key = policy.config.camera_keys[0]
    return torch.stack([dataset[i][key] for i in indices[::step][:count]])


@torch.no_grad()
def evaluate_foresight(
    policy: MantisPolicy, batch: dict, probe: ProbeDecoder, steps: int, seed: int = 0
) -> dict:
    """Frames and per-sample metrics of `policy`'s DVF predictions on a `foresight_batch`."""
    dvf = policy.dvf_head
    device = dvf.vae.device
    batch = {key: value.to(device) if isinstance(value, Tensor) else value for key, value in batch.items()}
    primary = batch[policy.config.camera_keys[0]]
    current, future = (resize_center_crop(primary[:, i], dvf.image_size) for i in (0, 1))
    target = dvf.encode_target(primary[:, 1])
    latents = policy.predict_future_latents(batch, steps, torch.Generator().manual_seed(seed))
    frames = {
        "current": current,
        "future": future,
        "dcae_target": dvf.decode(target),
        "dcae_predicted": dvf.decode(latents),
        "probe_target": probe(target),
        "probe_predicted": probe(latents),
    }
    metrics = {
        "psnr": psnr(frames["dcae_predicted"], future),
        "ssim": ssim(frames["dcae_predicted"], future),
        "probe_psnr": psnr(frames["probe_predicted"], future),
        "probe_ssim": ssim(frames["probe_predicted"], future),
        "latent_mse": (latents - target).pow(2).flatten(1).mean(1),
        "dcae_ceiling_psnr": psnr(frames["dcae_target"], future),
        "dcae_ceiling_ssim": ssim(frames["dcae_target"], future),
        "probe_ceiling_psnr": psnr(frames["probe_target"], future),
        "probe_ceiling_ssim": ssim(frames["probe_target"], future),
        "persistence_psnr": psnr(current, future),
        "persistence_ssim": ssim(current, future),
    }
    return {"frames": frames, "metrics": metrics}


def untrained_like(policy: MantisPolicy, seed: int = 0) -> MantisPolicy:
    """A fresh policy of the same config whose frozen DC-AE is `policy`'s, so decoded frames are comparable."""
    torch.manual_seed(seed)
    fresh = MantisPolicy(policy.config)
    fresh.dvf_head.vae.load_state_dict(policy.dvf_head.vae.state_dict())
    return fresh.to(policy.config.device).eval()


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


def _summary(metrics: dict[str, Tensor]) -> dict[str, float]:
    return {name: round(values.mean().item(), 4) for name, values in metrics.items()}


def run_foresight(
    policy_path: str | Path,
    dataset_root: str | Path,
    output: str | Path,
    samples: int = 8,
    steps: int = 30,
    seed: int = 0,
) -> dict:
    """Evaluate the trained policy at `policy_path` and an untrained twin; write the grid and metrics.json."""
    output = Path(output)
    trained = MantisPolicy.from_pretrained(policy_path)
    untrained = untrained_like(trained, seed)
    batch, episodes = foresight_batch(dataset_root, trained, samples, seed)
    probe = ProbeDecoder.fit(
        trained.dvf_head, probe_frames(dataset_root, trained, set(episodes)).to(trained.dvf_head.vae.device)
    )
    results = {
        name: evaluate_foresight(policy, batch, probe, steps, seed)
        for name, policy in (("trained", trained), ("untrained", untrained))
    }
    frames, gap = results["trained"]["frames"], trained.config.gap
    grid = write_grid(
        output / "foresight_grid.png",
        {
            "o_t": frames["current"],
            f"real o_t+{gap}": frames["future"],
            "probe(real)": frames["probe_target"],
            "trained": frames["probe_predicted"],
            "untrained": results["untrained"]["frames"]["probe_predicted"],
            "DC-AE(real)": frames["dcae_target"],
            "trained DC-AE": frames["dcae_predicted"],
        },
    )
    report = {
        "policy_path": str(policy_path),
        "dataset_root": str(dataset_root),
        "gap": gap,
        "episodes": episodes,
        "sampling_steps": steps,
        "tasks": batch["task"],
        "trained": _summary(results["trained"]["metrics"]),
        "untrained": _summary(results["untrained"]["metrics"]),
        "grid": str(grid),
    }
    t, u = report["trained"], report["untrained"]
    report["summary"] = {
        "foresight PSNR dB (DC-AE decode, trained / untrained)": f"{t['psnr']} / {u['psnr']}",
        "foresight SSIM (DC-AE decode, trained / untrained)": f"{t['ssim']} / {u['ssim']}",
        "foresight PSNR dB (probe decode, trained / untrained)": f"{t['probe_psnr']} / {u['probe_psnr']}",
        "foresight SSIM (probe decode, trained / untrained)": f"{t['probe_ssim']} / {u['probe_ssim']}",
    }
    (output / "metrics.json").write_text(json.dumps(report, indent=2))
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="mantis-foresight", description=__doc__.split("\n\n")[0])
    parser.add_argument("--policy-path", type=Path, required=True, help="a trained pretrained_model folder")
    parser.add_argument(
        "--dataset-root", type=Path, required=True, help="LeRobotDataset folder to sample from"
    )
    parser.add_argument("--output", type=Path, default=Path("outputs/foresight"))
    parser.add_argument("--samples", type=int, default=8, help="observations (spread over the episodes)")
    parser.add_argument("--steps", type=int, default=30, help="DVF sampling steps (the paper: 30)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    report = run_foresight(
        args.policy_path, args.dataset_root, args.output, args.samples, args.steps, args.seed
    )
    print(f"{'':10s} {'DC-AE decode':>20s} {'probe decode':>20s} {'latent MSE':>11s}")
    for name in ("trained", "untrained"):
        m = report[name]
        print(
            f"{name:10s} {m['psnr']:7.2f} dB {m['ssim']:.4f}    {m['probe_psnr']:7.2f} dB {m['probe_ssim']:.4f}"
            f"    {m['latent_mse']:.4f}"
        )
    m = report["trained"]
    print(
        f"{'ceiling':10s} {m['dcae_ceiling_psnr']:7.2f} dB {m['dcae_ceiling_ssim']:.4f}    "
        f"{m['probe_ceiling_psnr']:7.2f} dB {m['probe_ceiling_ssim']:.4f}   (decoding the real frame's latent)"
    )
    print(
        f"no-motion baseline (o_t as prediction): {m['persistence_psnr']:.2f} dB, SSIM {m['persistence_ssim']:.4f}"
    )
    print(f"Grid: {report['grid']}  metrics: {Path(args.output) / 'metrics.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
