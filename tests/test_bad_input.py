"""Bad input and faulty checkpoints are refused with a sentence naming the key or file and the fix: non-finite and
out-of-range observations, a missing or wrongly sized state (at build, fine-tune, in the preprocessor and at every
select_action), another action size at fine-tune, truncated weights, broken processor files."""

import json
import shutil

import pytest
import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
from lerobot.policies.factory import make_policy, make_pre_post_processors
from lerobot.utils.constants import ACTION, OBS_STATE
from policy_fixtures import FRONT, STATE_DIM, inference_batch, tiny_config, train_batch

from lerobot_mantis.datagen.record import dataset_features
from lerobot_mantis.envs import FetchEnv
from lerobot_mantis.modeling_mantis import MantisPolicy
from lerobot_mantis.processor_mantis import make_mantis_pre_post_processors

STATS = {
    OBS_STATE: {"mean": torch.zeros(STATE_DIM), "std": torch.ones(STATE_DIM)},
    ACTION: {"min": -torch.ones(4), "max": torch.ones(4)},
}
# What lerobot-eval passes when it loads a checkpoint's preprocessor.
EVAL_OVERRIDES = {"device_processor": {"device": "cpu"}, "rename_observations_processor": {"rename_map": {}}}


@pytest.fixture(scope="module")
def policy() -> MantisPolicy:
    torch.manual_seed(0)
    return MantisPolicy(tiny_config(use_state=True)).eval()


@pytest.fixture(scope="module")
def checkpoint(policy, tmp_path_factory):
    """A pretrained_model folder as lerobot-train writes it: weights, config and both processors."""
    folder = tmp_path_factory.mktemp("ckpt") / "pretrained_model"
    policy.save_pretrained(folder)
    for processor in make_mantis_pre_post_processors(policy.config, STATS):
        processor.save_pretrained(folder)
    return folder


@pytest.fixture
def broken(checkpoint, tmp_path):
    """A copy of the checkpoint to damage."""
    return shutil.copytree(checkpoint, tmp_path / "pretrained_model")


def fine_tune(checkpoint, tmp_path, **changes) -> MantisPolicy:
    """What lerobot-train --policy.path=<checkpoint> builds on a FetchReach-shaped dataset with `changes` to its
    features (None drops one)."""
    features = dataset_features(FetchEnv(task="FetchReach-v4"))
    for key, shape in changes.items():
        if shape is None:
            del features[key]
        else:
            features[key] = {**features[key], "shape": shape}
    meta = LeRobotDatasetMetadata.create("local/other", fps=25, features=features, root=tmp_path / "other")
    config = PreTrainedConfig.from_pretrained(checkpoint)
    config.pretrained_path = checkpoint
    return make_policy(config, ds_meta=meta)


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        (
            OBS_STATE,
            float("inf"),
            r"batch\['observation.state'\] contains NaN or inf.*finite, normalised values",
        ),
        (OBS_STATE, 1e30, r"batch\['observation.state'\] reaches 1e\+30.*mean/std-normalised state"),
        (FRONT, float("inf"), r"batch\['observation.images.front'\] contains NaN or inf.*values in \[0, 1\]"),
        (FRONT, float("nan"), r"batch\['observation.images.front'\] contains NaN or inf.*values in \[0, 1\]"),
    ],
)
def test_non_finite_and_huge_inputs_are_refused(policy, key, value, message):
    batch = inference_batch()
    batch[key][0].view(-1)[0] = value
    policy.reset()
    with pytest.raises(ValueError, match=message):
        policy.select_action(batch)


def test_images_in_0_255_are_refused(policy):
    batch = inference_batch()
    batch[FRONT] = batch[FRONT] * 255
    policy.reset()
    with pytest.raises(
        ValueError, match=r"'observation.images.front' has values in \[.*\] .*images in \[0, 1\]"
    ):
        policy.select_action(batch)
    batch[FRONT] = batch[FRONT].to(torch.uint8)
    with pytest.raises(
        ValueError, match=r"'observation.images.front' is torch.uint8 .*float images in \[0, 1\]"
    ):
        policy.select_action(batch)


@pytest.mark.parametrize(
    ("state", "message"),
    [
        (None, r"reads a 28-d 'observation.state' \(--policy.use_state=true\) but the batch has none"),
        (torch.zeros(2, 13), r"The batch has a 13-d 'observation.state' but the policy reads 28 values"),
    ],
)
def test_state_presence_and_size_are_checked_at_every_select_action_and_forward(policy, state, message):
    batch, training = inference_batch(), train_batch(policy.config)
    for sample in (batch, training):
        del sample[OBS_STATE]
        if state is not None:
            sample[OBS_STATE] = state if sample is batch else state[:, None].expand(-1, 2, -1)
    for queued in (False, True):
        policy.reset()
        if queued:  # the next step pops a queued action without a model query
            policy.select_action(inference_batch())
        with pytest.raises(ValueError, match=message):
            policy.select_action(batch)
    with pytest.raises(ValueError, match=message):
        policy.forward(training)


def test_the_preprocessor_names_another_state_size_before_normalising(checkpoint):
    """lerobot-eval of a 28-d-state policy on FetchReach-v4 (13-d): the normalizer used to fail to broadcast."""
    preprocessor, _ = make_pre_post_processors(
        PreTrainedConfig.from_pretrained(checkpoint),
        pretrained_path=str(checkpoint),
        preprocessor_overrides=EVAL_OVERRIDES,
    )
    observation = {key: value[0] for key, value in inference_batch(1).items() if value is not None}
    assert preprocessor({**observation, "task": "reach"})[OBS_STATE].shape == (1, STATE_DIM)
    observation[OBS_STATE] = torch.zeros(13)
    with pytest.raises(
        ValueError, match=r"The observation has a 13-d 'observation.state' but the policy reads 28"
    ):
        preprocessor({**observation, "task": "reach"})


def test_build_without_a_state_names_the_feature_and_the_fix():
    config = tiny_config(use_state=True)
    del config.input_features[OBS_STATE]
    with pytest.raises(
        ValueError, match=r"needs a 'observation.state' input feature but the dataset/env has none"
    ):
        MantisPolicy(config)


def test_fine_tune_on_another_state_size_is_refused_at_build(checkpoint, tmp_path):
    with pytest.raises(
        ValueError, match=r"The dataset local/other has a 13-d 'observation.state' but the policy reads 28"
    ):
        fine_tune(checkpoint, tmp_path)


def test_fine_tune_on_another_action_size_is_refused_before_the_weights_load(checkpoint, tmp_path):
    with pytest.raises(ValueError, match=r"trained for 4-d actions but the dataset/env's 'action' has 7"):
        fine_tune(checkpoint, tmp_path, **{OBS_STATE: (STATE_DIM,), ACTION: (7,)})


def test_fine_tune_on_a_dataset_without_state_names_it_at_the_first_batch(checkpoint, tmp_path):
    policy = fine_tune(checkpoint, tmp_path, **{OBS_STATE: None})
    batch = train_batch(policy.config)
    del batch[OBS_STATE]
    with pytest.raises(ValueError, match=r"but the batch has none: use a dataset/env that provides it"):
        policy.forward(batch)


def test_truncated_weights_name_the_file(broken):
    weights = broken / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    with pytest.raises(ValueError, match=f"{weights} cannot be read .*truncated"):
        MantisPolicy.from_pretrained(broken)


def test_garbage_processor_json_names_the_file(broken):
    processor = broken / "policy_preprocessor.json"
    processor.write_text('{"name": "policy_preprocessor", steps: [}')
    with pytest.raises(ValueError, match=f"{processor} is not valid JSON"):
        # What lerobot-eval and lerobot-train --policy.path load, in this order.
        MantisPolicy.from_pretrained(broken)
        make_pre_post_processors(PreTrainedConfig.from_pretrained(broken), pretrained_path=str(broken))


@pytest.mark.parametrize(
    ("name", "step"),
    [
        ("policy_preprocessor.json", "normalizer_processor"),
        ("policy_postprocessor.json", "unnormalizer_processor"),
    ],
)
def test_processors_that_lost_their_normalizer_are_refused(broken, name, step):
    path = broken / name
    saved = json.loads(path.read_text())
    saved["steps"] = [entry for entry in saved["steps"] if entry["registry_name"] != step]
    path.write_text(json.dumps(saved))
    with pytest.raises(ValueError, match=f"{path} has no '{step}' step"):
        MantisPolicy.from_pretrained(broken)
