"""Foresight: DVF sampling of future frames, lerobot-eval's predicted-video hook, PSNR/SSIM and mantis-foresight."""

import json

import pytest
import torch
import torch.nn.functional as F
from PIL import Image
from policy_fixtures import inference_batch, tiny_config, train_batch

from lerobot_mantis.datagen.record import record_dataset
from lerobot_mantis.modeling_mantis import MantisPolicy
from lerobot_mantis.tools.foresight_eval import ProbeDecoder, psnr, run_foresight, ssim, untrained_like


@pytest.fixture(scope="module")
def policy() -> MantisPolicy:
    torch.manual_seed(0)
    return MantisPolicy(tiny_config(save_predicted_video=True, dvf_num_inference_steps=3))


def test_psnr_of_a_known_error():
    target = torch.rand(2, 3, 16, 16) * 0.8
    assert torch.allclose(psnr(target + 0.1, target), torch.full((2,), 20.0))
    assert torch.allclose(psnr(target + 0.01, target), torch.full((2,), 40.0))


def test_ssim_matches_the_closed_form_and_orders_degradations():
    # Two flat images: variances and covariance vanish, so SSIM is the luminance term alone.
    x, y = torch.full((1, 3, 16, 16), 0.3), torch.full((1, 3, 16, 16), 0.5)
    c1 = 0.01**2
    expected = (2 * 0.3 * 0.5 + c1) / (0.3**2 + 0.5**2 + c1)
    assert ssim(x, y).item() == pytest.approx(expected, rel=1e-5)
    image = F.interpolate(torch.rand(1, 3, 8, 8), size=32, mode="bilinear")
    assert ssim(image, image).item() == pytest.approx(1.0, abs=1e-5)
    g = torch.Generator().manual_seed(0)
    noisy = [(image + s * torch.randn(image.shape, generator=g)).clamp(0, 1) for s in (0.02, 0.1, 0.3)]
    scores = [ssim(n, image).item() for n in noisy]
    assert scores[0] > scores[1] > scores[2]
    assert ssim(noisy[1], image).item() == pytest.approx(ssim(image, noisy[1]).item(), abs=1e-6)


def test_probe_decoder_recovers_a_linear_decoder():
    g = torch.Generator().manual_seed(0)
    truth = ProbeDecoder(torch.randn(4 * 9 + 1, 3 * 4 * 4, generator=g) * 0.02, factor=4)
    truth.weight[-1] = 0.5  # bias: keeps the frames inside [0, 1], where the decoder is linear
    latents = torch.randn(64, 4, 4, 4, generator=g)
    frames = truth(latents)
    fitted = ProbeDecoder.fit_latents(latents, frames, ridge=1e-8)
    test = torch.randn(4, 4, 4, 4, generator=g)
    assert torch.allclose(fitted(test), truth(test), atol=1e-4)


def test_future_frames_are_sampled_deterministically(policy):
    batch = train_batch(policy.config)  # (B, T, ...) images: frame 0 is the observation
    frames = policy.predict_future_frames(
        batch, num_inference_steps=3, generator=torch.Generator().manual_seed(1)
    )
    size = policy.config.dvf_image_size
    assert frames.shape == (2, 3, size, size) and frames.min() >= 0 and frames.max() <= 1
    again = policy.predict_future_frames(
        batch, num_inference_steps=3, generator=torch.Generator().manual_seed(1)
    )
    other = policy.predict_future_frames(
        batch, num_inference_steps=3, generator=torch.Generator().manual_seed(2)
    )
    assert torch.equal(frames, again) and not torch.equal(frames, other)
    latents = policy.predict_future_latents(inference_batch())  # dvf_num_inference_steps
    assert latents.shape == (
        2,
        policy.dvf_head.latent_channels,
        policy.dvf_head.latent_size,
        policy.dvf_head.latent_size,
    )


def test_policy_without_dvf_head_says_so():
    policy = MantisPolicy(tiny_config(use_dvf=False))
    with pytest.raises(ValueError, match="use_dvf=false"):
        policy.predict_future_latents(inference_batch())


def subset(batch: dict, envs: torch.Tensor) -> dict:
    """The observations of the envs that query at this step, as the adaptive query path passes them."""
    keep = envs.tolist()
    return {
        key: value[envs]
        if isinstance(value, torch.Tensor)
        else [v for v, k in zip(value, keep, strict=True) if k]
        for key, value in batch.items()
        if value is not None
    }


def test_predicted_video_hook_as_lerobot_eval_collects_it(policy):
    """lerobot-eval reads `last_predicted_latents` after each select_action, clears it, concatenates on dim 2 and
    decodes once per rollout with `decode_predicted_latents`."""
    obs = inference_batch(batch_size=3)
    collected = []
    for envs in (None, torch.tensor([False, True, False]), None):
        queried = obs if envs is None else subset(obs, envs)
        before = policy.last_predicted_latents
        policy.record_predicted_latents(policy.encode(queried), envs)
        latents = policy.last_predicted_latents
        assert latents.shape[:3] == (3, policy.dvf_head.latent_channels, 1)
        if envs is not None:
            assert before is None  # the collector cleared it
            assert torch.equal(latents[~envs], collected[-1][~envs])
            assert not torch.equal(latents[envs], collected[-1][envs])
        collected.append(latents)
        policy.last_predicted_latents = None
    video = policy.decode_predicted_latents(torch.cat(collected, dim=2))
    size = policy.config.dvf_image_size
    assert video.shape == (3, size, size, 3) and video.dtype == torch.uint8
    first_env = policy.dvf_head.decode(torch.cat([c[0] for c in collected], dim=1).transpose(0, 1))
    assert torch.equal(video, (first_env * 255).round().to(torch.uint8).permute(0, 2, 3, 1))


def test_no_latents_without_save_predicted_video():
    torch.manual_seed(0)
    policy = MantisPolicy(tiny_config())
    policy.record_predicted_latents(policy.encode(inference_batch()))
    assert policy.last_predicted_latents is None


def test_untrained_twin_shares_only_the_frozen_vae(policy):
    twin = untrained_like(policy, seed=1)
    assert all(
        torch.equal(a, b)
        for a, b in zip(twin.dvf_head.vae.parameters(), policy.dvf_head.vae.parameters(), strict=True)
    )
    assert not torch.equal(twin.dvf_head.connector[1].weight, policy.dvf_head.connector[1].weight)


def test_mantis_foresight_writes_grid_and_metrics(policy, tmp_path):
    root = tmp_path / "reach"
    record_dataset(
        "FetchReach-v4", episodes=3, root=root, episode_length=12, keep_failures=True, progress=False
    )
    policy.save_pretrained(tmp_path / "policy")
    report = run_foresight(tmp_path / "policy", root, tmp_path / "out", samples=2, steps=2)
    grid = Image.open(report["grid"])
    size = policy.config.dvf_image_size * 2
    assert grid.size == (7 * size, 2 * size + 14)
    saved = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert saved["episodes"] == [0, 2]
    for name in ("trained", "untrained"):
        assert set(saved[name]) >= {
            "psnr",
            "ssim",
            "probe_psnr",
            "probe_ssim",
            "latent_mse",
            "persistence_psnr",
        }
    # Same DC-AE and probe: the decoders' ceilings do not depend on the policy.
    assert saved["trained"]["dcae_ceiling_psnr"] == saved["untrained"]["dcae_ceiling_psnr"]
    assert saved["trained"]["probe_ceiling_psnr"] == saved["untrained"]["probe_ceiling_psnr"]
