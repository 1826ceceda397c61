"""The conditioning measures: the relative spread behind the collapse watch, and the shuffle probes."""

import torch
from policy_fixtures import FRONT, WRIST, tiny_config, train_batch

from lerobot_mantis.inference.conditioning import conditioning_report, relative_spread
from lerobot_mantis.modeling_mantis import MantisPolicy


def test_relative_spread_is_zero_for_a_constant_batch_and_scale_free():
    row = torch.randn(1, 6, 5)
    assert relative_spread(row.repeat(4, 1, 1)) == 0.0
    assert relative_spread(row) == 0.0  # a batch of one has no spread
    varied = row + 0.1 * torch.randn(4, 6, 5)
    assert relative_spread(varied) > 0.0
    assert abs(relative_spread(10 * varied) - relative_spread(varied)) < 1e-5


def test_report_measures_what_the_chunk_depends_on():
    torch.manual_seed(0)
    batch = train_batch(tiny_config(), batch_size=4)
    batch = {k: v[:, 0] if k in (FRONT, WRIST) else v for k, v in batch.items() if not k.endswith("_is_pad")}
    policy = MantisPolicy(tiny_config())
    with torch.no_grad():  # the zero-initialised output layer would predict 0 whatever the input
        policy.action_head.final_proj.weight.normal_(std=0.5)
    report = conditioning_report(policy, batch, [FRONT, WRIST])
    assert report["batch_size"] == 4 and report["distinct_instructions"] == 3
    assert report["noise_seed_change"] > 0 and report["image_change"] > 0 and report["instruction_change"] > 0
    assert report["spread_visual"] > 0 and report["spread_act"] > 0

    same_images = {
        **batch,
        FRONT: batch[FRONT][:1].repeat(4, 1, 1, 1),
        WRIST: batch[WRIST][:1].repeat(4, 1, 1, 1),
    }
    report = conditioning_report(policy, same_images, [FRONT, WRIST])
    assert report["image_change"] == 0.0 and report["mse_to_truth_image_shuffled"] == report["mse_to_truth"]
    assert report["spread_visual"] == 0.0
