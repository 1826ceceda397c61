"""Foresight: DVF sampling of future frames, lerobot-eval's predicted-video hook, PSNR/SSIM and mantis-foresight."""

import json

import pytest
import torch
import torch.nn.functional as F
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.datasets import LeRobotDatasetMetadata
from lerobot.policies.factory import make_pre_post_processors
from lerobot.utils.constants import OBS_STATE
from PIL import Image
from policy_fixtures import FRONT, WRIST, inference_batch, tiny_config, train_batch

from lerobot_mantis.datagen.record import record_dataset
from lerobot_mantis.modeling_mantis import MantisPolicy
from lerobot_mantis.tools.foresight_eval import moving, psnr, run_foresight, ssim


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


def test_moving_frames_are_those_where_enough_pixels_change():
    current = torch.full((3, 3, 64, 64), 0.5)
    future = current.clone()
    future[1, 0, :4, :6] += 0.2  # 24 of 4096 pixels change clearly: moving
    future[2] += 0.05  # every pixel changes a little: lighting noise, not motion
    assert moving(current, future).tolist() == [False, True, False]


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


def test_mantis_foresight_on_a_state_reading_checkpoint(tmp_path):
    """The tool runs the checkpoint's own preprocessor, so a policy that reads the state works; its figures are
    the predicted, persistence and DC-AE-ceiling PSNRs of the sampled frames."""
    root = tmp_path / "reach"
    record_dataset(
        "FetchReach-v4", episodes=3, root=root, episode_length=12, keep_failures=True, progress=False
    )
    meta = LeRobotDatasetMetadata("local/reach", root=root)
    torch.manual_seed(0)
    config = tiny_config(use_state=True, dvf_num_inference_steps=2)
    config.input_features = {key: config.input_features[key] for key in (FRONT, WRIST, OBS_STATE)}
    config.input_features[OBS_STATE] = PolicyFeature(FeatureType.STATE, meta.features[OBS_STATE]["shape"])
    policy = MantisPolicy(config)
    preprocessor, postprocessor = make_pre_post_processors(config, dataset_stats=meta.stats)
    for part in (policy, preprocessor, postprocessor):
        part.save_pretrained(tmp_path / "policy")

    report = run_foresight(tmp_path / "policy", root, tmp_path / "out", samples=4, steps=2, grid_rows=3)
    size = policy.config.dvf_image_size * 2
    assert Image.open(report["grid"]).size == (4 * size, 3 * size + 14)
    saved = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert saved["episodes"] == [0, 1, 2]
    assert saved["all"]["frames"] == 4 and 0 <= saved["moving"]["frames"] <= 4
    everything = saved["all"]
    assert everything["psnr_gain_over_persistence_db"] == pytest.approx(
        everything["psnr"] - everything["persistence_psnr"], abs=1e-3
    )
    # The shipped DC-AE reconstructs the real future frame far better than an untrained DVF head predicts it.
    assert everything["ceiling_psnr"] > everything["psnr"] + 5
