"""The DC-AE pretrained on Fetch frames: the frame generator, mantis-pretrain-vae, and the shipped DC-AE."""

import pytest
import torch
from diffusers import AutoencoderDC
from policy_fixtures import PRESETS, tiny_config

from lerobot_mantis.configuration_mantis import MantisConfig
from lerobot_mantis.datagen.scene_frames import EVALUATION_SEED_START, scene_frames
from lerobot_mantis.model.shipped import SHIPPED_DIR, resolve_pretrained
from lerobot_mantis.modeling_mantis import MantisPolicy
from lerobot_mantis.tools.foresight_eval import psnr
from lerobot_mantis.tools.pretrain_dcae import (
    TINY_IMAGE_SIZE,
    latent_std,
    pretrain_dcae,
    reconstruct,
    render_frames,
)


def test_pretraining_scenes_never_use_evaluation_seeds():
    frames = scene_frames("FetchReach-v4", [EVALUATION_SEED_START - 1, EVALUATION_SEED_START], 2, None)
    with pytest.raises(ValueError, match=r"seeds in \[0, 1000\)"):
        next(frames)


def test_frames_show_distinct_scenes_at_the_dvf_size():
    frames = render_frames(["FetchPickAndPlace-v4"], range(2), 3, TINY_IMAGE_SIZE, seed=0, progress=False)
    assert frames.shape == (6, 3, TINY_IMAGE_SIZE, TINY_IMAGE_SIZE) and frames.dtype == torch.uint8
    first, second = frames[:3].float(), frames[3:].float()
    assert (first.mean(0) - second.mean(0)).abs().max() > 50  # the block and target moved between layouts


def test_resolve_pretrained_finds_shipped_parts_and_leaves_other_names(tmp_path):
    assert resolve_pretrained(str(tmp_path)) == str(tmp_path)
    assert resolve_pretrained("fetch-dcae-f8c32") == str(SHIPPED_DIR / "fetch-dcae-f8c32")
    assert resolve_pretrained("Efficient-Large-Model/Sana_600M_512px_diffusers") == (
        "Efficient-Large-Model/Sana_600M_512px_diffusers"
    )


def test_pretraining_lowers_the_loss_and_the_policy_loads_the_result(tmp_path):
    report = pretrain_dcae(
        tmp_path,
        scenes=3,
        heldout_scenes=1,
        frames_per_scene=4,
        steps=40,
        tasks=["FetchPush-v4"],
        progress=False,
    )
    losses = report["losses"]
    assert sum(losses[-5:]) < 0.7 * sum(losses[:5])
    assert (tmp_path / "loss_curve.png").exists() and (tmp_path / "reconstructions.png").exists()
    saved = AutoencoderDC.from_pretrained(tmp_path, subfolder="vae")
    assert saved.config.scaling_factor == pytest.approx(1 / report["latent_std"], rel=1e-3)

    # --policy.vae_name=<dir> loads it as it would load Sana's DC-AE, and the checkpoint records its config.
    policy = MantisPolicy(tiny_config(vae_name=str(tmp_path), vae_config=None))
    vae = policy.dvf_head.vae
    assert all(torch.equal(a, b) for a, b in zip(vae.parameters(), saved.parameters(), strict=True))
    assert policy.config.vae_config["scaling_factor"] == saved.config.scaling_factor
    with pytest.raises(FileExistsError, match="already exists"):
        pretrain_dcae(tmp_path, scenes=1, heldout_scenes=1, steps=1, tasks=["FetchPush-v4"], progress=False)


def test_the_shipped_dcae_reconstructs_held_out_scenes():
    preset = MantisConfig.from_preset(PRESETS / "mantis_tiny.json")
    assert preset.vae_config is None and resolve_pretrained(preset.vae_name).startswith(str(SHIPPED_DIR))
    vae = AutoencoderDC.from_pretrained(resolve_pretrained(preset.vae_name), subfolder="vae").eval()
    heldout = range(EVALUATION_SEED_START - 2, EVALUATION_SEED_START)
    frames = render_frames(
        ["FetchPickAndPlace-v4", "FetchPickPlaceZones-v0"],
        heldout,
        2,
        preset.dvf_image_size,
        5,
        progress=False,
    )
    assert psnr(reconstruct(vae, frames), frames.float() / 255).mean() > 28.0
    scaled_std = latent_std(vae, frames) * vae.config.scaling_factor
    assert 0.7 < scaled_std < 1.4
