"""The conditioning measures: the relative spread behind the collapse watch, and the per-path roll probes."""

import pytest
import torch
from lerobot.utils.constants import ACTION, OBS_STATE
from policy_fixtures import FRONT, WRIST, tiny_config, train_batch

from lerobot_mantis.inference.conditioning import PROBES, conditioning_report, relative_spread
from lerobot_mantis.modeling_mantis import MantisPolicy


def probe_batch(config, batch_size: int = 4) -> dict:
    """A normalised batch as the probes take it: current frame and state, action chunk, 3 distinct instructions."""
    batch = train_batch(config, batch_size=batch_size)
    current = (FRONT, WRIST, OBS_STATE)
    return {k: v[:, 0] if k in current else v for k, v in batch.items() if not k.endswith("_is_pad")}


def probed_policy(**overrides) -> MantisPolicy:
    torch.manual_seed(0)
    policy = MantisPolicy(tiny_config(**overrides))
    # The zero-initialised output layer would predict 0 whatever the input; small enough not to clip the chunk.
    with torch.no_grad():
        policy.action_head.final_proj.weight.normal_(std=0.05)
    return policy


def test_relative_spread_is_zero_for_a_constant_batch_and_scale_free():
    row = torch.randn(1, 6, 5)
    assert relative_spread(row.repeat(4, 1, 1)) == 0.0
    assert relative_spread(row) == 0.0  # a batch of one has no spread
    varied = row + 0.1 * torch.randn(4, 6, 5)
    assert relative_spread(varied) > 0.0
    assert abs(relative_spread(10 * varied) - relative_spread(varied)) < 1e-5


def test_report_measures_what_the_chunk_depends_on():
    policy = probed_policy()
    batch = probe_batch(policy.config)
    report = conditioning_report(policy, batch)
    assert report["batch_size"] == 4 and report["distinct_instructions"] == 3
    assert report["noise_seed_change"] > 0
    for name in ("act_states", "visual_skip", "instruction_skip", "images", "primary_image", "instruction"):
        probe = report["probes"][name]
        assert probe["change"] > 0 and probe["mse_to_truth"] > 0, (name, probe)
        assert probe["change_vs_noise"] == pytest.approx(probe["change"] / report["noise_seed_change"])
    assert report["spread_visual"] > 0 and report["spread_act"] > 0

    same_images = {
        **batch,
        FRONT: batch[FRONT][:1].repeat(4, 1, 1, 1),
        WRIST: batch[WRIST][:1].repeat(4, 1, 1, 1),
    }
    report = conditioning_report(policy, same_images)
    for name in ("visual_skip", "images", "primary_image", "wrist_image"):
        probe = report["probes"][name]
        assert probe["change"] == 0.0 and probe["mse_to_truth"] == report["mse_to_truth"], (name, probe)
    # The instruction still differs, so the [ACT] and instruction states do: rolling them alone moves the chunk.
    assert report["probes"]["act_states"]["change"] > 0 and report["probes"]["instruction_skip"]["change"] > 0
    assert report["spread_visual"] == 0.0


def test_without_skip_paths_only_the_act_states_condition_the_head_and_the_skip_probes_are_absent():
    policy = probed_policy(action_visual_skip=False, action_instruction_tokens=0)
    report = conditioning_report(policy, probe_batch(policy.config))
    assert set(report["probes"]) == {"act_states", "images", "primary_image", "wrist_image", "instruction"}
    assert set(report["absent"]) == {"visual_skip", "wrist_skip", "instruction_skip", "state"}
    assert "action_visual_skip" in report["absent"]["visual_skip"]
    assert report["probes"]["act_states"]["change"] > 0


def test_every_skip_path_and_the_state_are_probed_on_their_own_when_the_head_reads_them():
    policy = probed_policy(action_wrist_skip=True, use_state=True)
    batch = probe_batch(policy.config)
    report = conditioning_report(policy, batch)
    assert set(report["probes"]) == set(PROBES) and report["absent"] == {}
    for name in ("visual_skip", "wrist_skip", "instruction_skip", "state", "wrist_image"):
        assert report["probes"][name]["change"] > 0, name

    only = conditioning_report(policy, batch, probes=("act_states", "state"))
    assert set(only["probes"]) == {"act_states", "state"}
    assert only["probes"]["act_states"] == report["probes"]["act_states"]  # same noise seed, same figures
    with pytest.raises(ValueError, match=r"Unknown conditioning probes \['act'\]"):
        conditioning_report(policy, batch, probes=("act",))


def test_rolling_a_batch_of_identical_samples_changes_nothing():
    policy = probed_policy(action_wrist_skip=True, use_state=True)
    batch = probe_batch(policy.config)
    identical = {
        **{k: v[:1].repeat(4, *[1] * (v.ndim - 1)) for k, v in batch.items() if k not in ("task", ACTION)},
        "task": [batch["task"][0]] * 4,
        ACTION: batch[ACTION],
    }
    report = conditioning_report(policy, identical)
    assert report["noise_seed_change"] > 0
    assert {name: probe["change"] for name, probe in report["probes"].items()} == dict.fromkeys(PROBES, 0.0)


def test_training_logs_the_spreads_of_features_without_camera_dropout():
    # Every camera blanked: the step's visual tokens are all alike, but the logged spread is that of the images.
    policy = MantisPolicy(tiny_config(camera_dropout=1.0))
    batch = train_batch(policy.config, batch_size=3)
    _, parts = policy.forward(batch)
    with torch.no_grad():
        seen = policy.encode(batch)
    assert parts["spread_visual"] == pytest.approx(relative_spread(seen.visual_tokens), rel=1e-4)
    assert parts["spread_act"] == pytest.approx(relative_spread(seen.action_states), rel=1e-4)
    assert parts["spread_visual"] > 0.05
