"""mantis-pretrain-vae: pretrain the tiny preset's DC-AE on rendered Fetch frames, so DVF latents mean something.

    mantis-pretrain-vae --output src/lerobot_mantis/pretrained/fetch-dcae-f8c32

The paper's DVF head predicts latents of Sana's pretrained DC-AE (f32c32). The tiny preset cannot download it, so
this trains diffusers' ``AutoencoderDC`` (the tiny preset's ``vae_config``) on front-camera frames of the five
Fetch tasks it shipped with (`DCAE_TASKS`; `lerobot_mantis.datagen.scene_frames`: reset seeds ``0..scenes-1``
for training and the ``heldout_scenes`` seeds just below 1000 for the held-out report), resized to
``dvf_image_size`` exactly as the DVF head resizes its targets.

Loss: L1 + MSE on pixels in [-1, 1]. DC-AE's own recipe adds LPIPS and a GAN loss, which need pretrained VGG
weights and far more compute than 2 CPU cores have; the pixel losses give the PSNR the acceptance asks for.
After training, ``scaling_factor`` is set to 1 / std of the training latents (as Sana's 0.41407 is), so the DVF
head's flow matching sees unit-variance latents.

Written to ``--output``: ``vae/`` (``save_pretrained``: the diffusers layout that ``--policy.vae_name=<output>``
loads, the same call as for Sana's DC-AE), ``pretraining.json`` (arguments, seeds, held-out PSNR/SSIM, timings),
``loss_curve.png`` and ``reconstructions.png`` (held-out frames next to their reconstructions).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from diffusers import AutoencoderDC
from diffusers.optimization import get_cosine_schedule_with_warmup
from torch import Tensor
from tqdm import tqdm

from lerobot_mantis.datagen.scene_frames import ALL_TASKS, EVALUATION_SEED_START, scene_frames
from lerobot_mantis.model.image_prep import resize_center_crop
from lerobot_mantis.tools.foresight_eval import psnr, ssim, write_grid

# The tiny preset's DC-AE (the shipped one's config.json records it too) and its `dvf_image_size`.
TINY_VAE_CONFIG: dict = {
    "in_channels": 3,
    "latent_channels": 32,
    "encoder_block_types": "ResBlock",
    "decoder_block_types": "ResBlock",
    "encoder_block_out_channels": [16, 16, 32, 64],
    "decoder_block_out_channels": [16, 16, 32, 64],
    "encoder_layers_per_block": [0, 1, 1, 1],
    "decoder_layers_per_block": [0, 1, 1, 1],
    "encoder_qkv_multiscales": [[], [], [], []],
    "decoder_qkv_multiscales": [[], [], [], []],
    "scaling_factor": 1.0,
}
TINY_IMAGE_SIZE = 64
HELDOUT_FRAMES_PER_SCENE = 4
# The tasks the shipped DC-AE was pretrained on, pinned so that a task added to the envs later leaves its rebuild
# the same.
DCAE_TASKS = (
    "FetchReach-v4",
    "FetchPush-v4",
    "FetchPickAndPlace-v4",
    "FetchPushMulti-v0",
    "FetchPickPlaceZones-v0",
)


def render_frames(
    tasks: list[str], seeds: range, frames_per_scene: int, image_size: int, seed: int, progress: bool = True
) -> Tensor:
    """(N, 3, image_size, image_size) uint8 front frames of every task's scenes on `seeds`, resized as the DVF
    head resizes its targets."""
    rng = np.random.default_rng(seed)
    chunks = []
    for task in tasks:
        for frames in scene_frames(task, seeds, frames_per_scene, rng, progress=progress):
            x = torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255.0
            chunks.append((resize_center_crop(x, image_size) * 255.0).round().to(torch.uint8))
    return torch.cat(chunks)


def _to_model(frames: Tensor) -> Tensor:
    return frames.float() / 127.5 - 1.0


@torch.no_grad()
def reconstruct(vae: AutoencoderDC, frames: Tensor, batch_size: int = 256) -> Tensor:
    """Reconstructions in [0, 1] of uint8 frames (N, 3, S, S)."""
    out = [vae.decode(vae.encode(_to_model(chunk)).latent).sample for chunk in frames.split(batch_size)]
    return ((torch.cat(out) + 1.0) / 2.0).clamp(0.0, 1.0)


@torch.no_grad()
def latent_std(vae: AutoencoderDC, frames: Tensor, batch_size: int = 256) -> float:
    """Standard deviation of the unscaled latents of `frames` (all channels and positions together)."""
    return torch.cat([vae.encode(_to_model(chunk)).latent for chunk in frames.split(batch_size)]).std().item()


def reconstruction_metrics(vae: AutoencoderDC, frames: Tensor) -> dict[str, float]:
    """Mean PSNR (dB) and SSIM of `vae`'s reconstructions of uint8 frames."""
    real = frames.float() / 255.0
    recon = reconstruct(vae, frames)
    return {"psnr": psnr(recon, real).mean().item(), "ssim": ssim(recon, real).mean().item()}


def train_dcae(
    vae: AutoencoderDC,
    frames: Tensor,
    steps: int,
    batch_size: int,
    lr: float,
    seed: int,
    progress: bool = True,
) -> list[float]:
    """Train `vae` on uint8 frames with L1 + MSE; return the loss of every step."""
    generator = torch.Generator().manual_seed(seed)
    optimizer = torch.optim.AdamW(vae.parameters(), lr=lr, weight_decay=0.0)
    scheduler = get_cosine_schedule_with_warmup(optimizer, min(200, steps // 10), steps)
    vae.train()
    losses = []
    for _ in tqdm(range(steps), desc="DC-AE pretraining", disable=not progress):
        x = _to_model(frames[torch.randint(len(frames), (batch_size,), generator=generator)])
        recon = vae(x).sample
        loss = F.l1_loss(recon, x) + F.mse_loss(recon, x)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        scheduler.step()
        losses.append(loss.item())
    vae.eval()
    return losses


def plot_losses(path: Path, losses: list[float]) -> None:
    """Loss curve PNG (raw and a 50-step moving average, log scale)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    window = min(50, len(losses))
    smooth = np.convolve(losses, np.ones(window) / window, mode="valid")
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(losses, alpha=0.3, label="per step")
    ax.plot(np.arange(window - 1, len(losses)), smooth, label=f"{window}-step mean")
    ax.set(xlabel="step", ylabel="L1 + MSE", yscale="log", title="DC-AE pretraining on Fetch frames")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def pretrain_dcae(
    output: Path,
    scenes: int = 400,
    heldout_scenes: int = 40,
    frames_per_scene: int = 8,
    steps: int = 3000,
    batch_size: int = 16,
    lr: float = 2e-3,
    seed: int = 0,
    tasks: list[str] | None = None,
    frames_cache: Path | None = None,
    progress: bool = True,
) -> dict:
    """Render the frames, train the DC-AE, set its scaling factor, save it to `output/vae`; return the report."""
    tasks = list(tasks or DCAE_TASKS)
    if scenes <= 0 or heldout_scenes <= 0 or scenes + heldout_scenes > EVALUATION_SEED_START:
        raise ValueError(
            f"scenes ({scenes}) and heldout_scenes ({heldout_scenes}) must be positive and add up to at most "
            f"{EVALUATION_SEED_START}: both draw reset seeds below the evaluation seeds."
        )
    output = Path(output)
    if (output / "vae").exists():
        raise FileExistsError(f"{output / 'vae'} already exists: pass a new --output or delete it first.")
    torch.manual_seed(seed)
    started = time.monotonic()
    train_seeds = range(scenes)
    heldout_seeds = range(EVALUATION_SEED_START - heldout_scenes, EVALUATION_SEED_START)
    frames_key = {
        "tasks": tasks,
        "scenes": scenes,
        "heldout_scenes": heldout_scenes,
        "frames_per_scene": frames_per_scene,
        "image_size": TINY_IMAGE_SIZE,
        "seed": seed,
    }
    if frames_cache is not None and Path(frames_cache).exists():
        cached = torch.load(frames_cache)
        if cached["key"] != frames_key:
            raise ValueError(
                f"--frames-cache {frames_cache} holds frames rendered with {cached['key']}, not {frames_key}: "
                "pass the same arguments, another cache path, or delete the file."
            )
        train, heldout = cached["train"], cached["heldout"]
    else:
        train = render_frames(tasks, train_seeds, frames_per_scene, TINY_IMAGE_SIZE, seed, progress)
        heldout = render_frames(
            tasks, heldout_seeds, HELDOUT_FRAMES_PER_SCENE, TINY_IMAGE_SIZE, seed + 1, progress
        )
        if frames_cache is not None:
            Path(frames_cache).parent.mkdir(parents=True, exist_ok=True)
            torch.save({"key": frames_key, "train": train, "heldout": heldout}, frames_cache)
    rendered = time.monotonic()

    vae = AutoencoderDC.from_config(TINY_VAE_CONFIG)
    losses = train_dcae(vae, train, steps, batch_size, lr, seed, progress)
    trained = time.monotonic()
    std = latent_std(vae, train[:: max(1, len(train) // 2048)])
    vae.register_to_config(scaling_factor=round(1.0 / std, 5))
    metrics = reconstruction_metrics(vae, heldout)

    output.mkdir(parents=True, exist_ok=True)
    vae.save_pretrained(output / "vae")
    plot_losses(output / "loss_curve.png", losses)
    shown = heldout[:: max(1, len(heldout) // 8)][:8]
    write_grid(
        output / "reconstructions.png",
        {"held-out frame": shown.float() / 255.0, "DC-AE reconstruction": reconstruct(vae, shown)},
        scale=3,
    )
    report = {
        "tasks": tasks,
        "image_size": TINY_IMAGE_SIZE,
        "train_seeds": [train_seeds.start, train_seeds.stop - 1],
        "heldout_seeds": [heldout_seeds.start, heldout_seeds.stop - 1],
        "train_frames": len(train),
        "heldout_frames": len(heldout),
        "steps": steps,
        "batch_size": batch_size,
        "lr": lr,
        "seed": seed,
        "threads": torch.get_num_threads(),
        "parameters": sum(p.numel() for p in vae.parameters()),
        "final_loss_mean_last_100": float(np.mean(losses[-100:])),
        "losses": [round(loss, 5) for loss in losses],
        "latent_std": std,
        "scaling_factor": vae.config.scaling_factor,
        "heldout_psnr_db": round(metrics["psnr"], 3),
        "heldout_ssim": round(metrics["ssim"], 4),
        "render_seconds": round(rendered - started, 1),
        "train_seconds": round(trained - rendered, 1),
    }
    (output / "pretraining.json").write_text(json.dumps(report, indent=2) + "\n")
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="mantis-pretrain-vae", description=__doc__.split("\n\n")[0])
    parser.add_argument("--output", type=Path, required=True, help="new folder (its vae/ must not exist)")
    parser.add_argument("--scenes", type=int, default=400, help="training scenes per task (seeds 0..N-1)")
    parser.add_argument("--heldout-scenes", type=int, default=40, help="held-out scenes per task, below 1000")
    parser.add_argument("--frames-per-scene", type=int, default=8)
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--lr", type=float, default=2e-3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tasks", nargs="+", choices=ALL_TASKS, default=list(DCAE_TASKS))
    parser.add_argument(
        "--frames-cache",
        type=Path,
        help="reuse the frames rendered into this file (rendered and saved if missing)",
    )
    args = parser.parse_args(argv)
    try:
        report = pretrain_dcae(**vars(args))
    except (ValueError, FileExistsError) as error:
        print(f"mantis-pretrain-vae: error: {error}", file=sys.stderr)
        return 2
    print(
        f"DC-AE ({report['parameters'] / 1e6:.2f} M parameters) on {report['train_frames']} frames: held-out "
        f"PSNR {report['heldout_psnr_db']:.2f} dB, SSIM {report['heldout_ssim']:.4f} over "
        f"{report['heldout_frames']} frames; scaling_factor {report['scaling_factor']}; "
        f"{report['render_seconds']:.0f} s rendering, {report['train_seconds']:.0f} s training. "
        f"Saved to {Path(args.output) / 'vae'}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
