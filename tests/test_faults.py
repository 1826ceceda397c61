"""Faults a user meets after the first round of bad input (issue 31): a diverged training, a NaN action, exports that
would damage or mix checkpoints, config errors that draccus used to hide, zero sizes, two recorders on one root, a
frame-rate mismatch at evaluation, an architecture field overridden at evaluation, and one-line errors that name
their file."""

import json
import math
import re
import shutil
import subprocess
import sys
from pathlib import Path

import draccus
import gymnasium as gym
import numpy as np
import pytest
import torch
from draccus.utils import DecodingError
from gymnasium.utils.env_checker import check_env
from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.train import TrainPipelineConfig
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
from lerobot.policies.factory import make_policy
from lerobot.utils.constants import ACTION, OBS_STATE
from policy_fixtures import STATE_DIM, tiny_config, train_batch
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from train_runs import BIN, tiny_dataset, train_args

from lerobot_mantis.configuration_mantis import MantisConfig
from lerobot_mantis.datagen.record import RecordingError, dataset_features, record_dataset, staged_dataset
from lerobot_mantis.datagen.record import main as record_main
from lerobot_mantis.envs import FetchEnv
from lerobot_mantis.language.conversations import ConversationDataset
from lerobot_mantis.modeling_mantis import MantisPolicy
from lerobot_mantis.processor_mantis import make_mantis_pre_post_processors
from lerobot_mantis.tools.convert_official import load_official_state_dict
from lerobot_mantis.tools.push import main as push_main
from lerobot_mantis.tools.push import publish

STATS = {
    OBS_STATE: {"mean": torch.zeros(STATE_DIM), "std": torch.ones(STATE_DIM)},
    ACTION: {"min": -torch.ones(4), "max": torch.ones(4)},
}
NAN_TENSOR = "action_head.pos_embed"
PIXEL_TASKS = [
    "FetchReach-v4",
    *(
        pytest.param(task, marks=pytest.mark.slow)
        for task in ("FetchPush-v4", "FetchPickAndPlace-v4", "FetchPushMulti-v0", "FetchPickPlaceZones-v0")
    ),
]


@pytest.fixture(scope="module")
def policy() -> MantisPolicy:
    torch.manual_seed(0)
    return MantisPolicy(tiny_config())


@pytest.fixture(scope="module")
def checkpoint(policy, tmp_path_factory) -> Path:
    """A pretrained_model folder as lerobot-train writes it: weights, config, both processors, train config."""
    folder = tmp_path_factory.mktemp("ckpt") / "pretrained_model"
    policy.save_pretrained(folder)
    for processor in make_mantis_pre_post_processors(policy.config, STATS):
        processor.save_pretrained(folder)
    (folder / "train_config.json").write_text(json.dumps({"dataset": {"repo_id": "local/reach"}, "steps": 2}))
    return folder


@pytest.fixture
def ckpt(checkpoint, tmp_path) -> Path:
    """A copy of the checkpoint to damage or export."""
    return Path(shutil.copytree(checkpoint, tmp_path / "run" / "pretrained_model"))


def plant_nan(folder: Path, key: str = NAN_TENSOR) -> None:
    """Write a NaN into one tensor of the folder's model.safetensors, as a diverged training leaves it."""
    path = folder / "model.safetensors"
    with safe_open(path, framework="pt") as weights:
        metadata = weights.metadata()
    tensors = load_file(path)
    tensors[key] = tensors[key].clone()
    tensors[key].view(-1)[0] = math.nan
    save_file(tensors, path, metadata)


def blank_frame(features: dict) -> dict:
    """An all-zero frame of a recording with `features`."""
    frame = {
        key: np.zeros(spec["shape"], dtype=np.uint8 if spec["dtype"] == "image" else np.float32)
        for key, spec in features.items()
    }
    return {**frame, "task": "reach"}


def files(folder: Path) -> dict[str, bytes]:
    return {path.name: path.read_bytes() for path in folder.iterdir()}


# ------------------------------------------------------------------------------------- 1: a diverged training


def test_a_non_finite_loss_stops_the_step_naming_the_fix(policy):
    weight = policy.action_head.pos_embed
    saved = weight.detach().clone()
    with torch.no_grad():
        weight.view(-1)[0] = math.nan
    try:
        with pytest.raises(FloatingPointError, match=r"loss is not finite \(loss_action=nan.*optimizer_lr"):
            policy.train().forward(train_batch(policy.config))
    finally:
        with torch.no_grad():
            weight.copy_(saved)


def test_a_non_finite_gradient_stops_the_optimizer_before_it_changes_a_weight(policy):
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    loss, _ = policy.train().forward(train_batch(policy.config))
    loss.backward()
    policy.action_head.pos_embed.grad.view(-1)[0] = math.inf
    before = [p.detach().clone() for p in policy.parameters()]
    with pytest.raises(FloatingPointError, match="A gradient has NaN or inf values"):
        optimizer.step()
    optimizer.zero_grad()
    assert all(torch.equal(p, b) for p, b in zip(policy.parameters(), before, strict=True))


def test_non_finite_weights_are_neither_saved_nor_loaded(policy, ckpt, tmp_path):
    weight = policy.action_head.pos_embed
    saved = weight.detach().clone()
    with torch.no_grad():
        weight.view(-1)[:3] = math.nan
    try:
        with pytest.raises(ValueError, match=f"'{NAN_TENSOR}' has 3 non-finite values"):
            policy.save_pretrained(tmp_path / "diverged")
    finally:
        with torch.no_grad():
            weight.copy_(saved)
    assert not (tmp_path / "diverged" / "model.safetensors").exists()
    plant_nan(ckpt)
    with pytest.raises(ValueError, match=f"model.safetensors holds NaN or inf weights: '{NAN_TENSOR}' has 1"):
        MantisPolicy.from_pretrained(ckpt)


def test_push_refuses_non_finite_weights_naming_the_tensor(ckpt, tmp_path):
    plant_nan(ckpt)
    with pytest.raises(ValueError, match=f"holds NaN or inf weights: '{NAN_TENSOR}'"):
        publish(ckpt, local_dir=tmp_path / "exported")
    assert not (tmp_path / "exported").exists()


@pytest.mark.slow
def test_a_diverging_lerobot_train_stops_keeps_its_finite_checkpoint_and_a_nan_one_is_refused(tmp_path):
    dataset = tiny_dataset(tmp_path / "reach")
    output = tmp_path / "train"
    args = [a for a in train_args(dataset, output, steps=4) if not a.startswith("--save_freq")]
    result = subprocess.run(
        [str(BIN / "lerobot-train"), *args, "--save_freq=1", "--policy.optimizer_lr=1e4"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode != 0
    assert "FloatingPointError: The training loss is not finite" in result.stderr
    # The loss is NaN from step 2 (the issue's run): training stops there, and step 1's checkpoint is the last.
    checkpoints = sorted(p.name for p in (output / "checkpoints").iterdir())
    assert checkpoints == ["000001", "last"]
    last = output / "checkpoints" / "last" / "pretrained_model"
    assert all(t.isfinite().all() for t in load_file(last / "model.safetensors").values())
    plant_nan(last)
    push = subprocess.run(
        [str(BIN / "mantis-push"), str(last), "--local-dir", str(tmp_path / "exported")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert push.returncode == 2 and f"'{NAN_TENSOR}'" in push.stderr.splitlines()[-1]
    evaluation = subprocess.run(
        [
            str(BIN / "lerobot-eval"),
            f"--policy.path={last}",
            "--env.type=fetch",
            "--env.task=FetchReach-v4",
            "--eval.n_episodes=1",
            "--eval.batch_size=1",
            "--eval.use_async_envs=false",
            f"--output_dir={tmp_path / 'eval'}",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert evaluation.returncode != 0
    assert f"holds NaN or inf weights: '{NAN_TENSOR}'" in evaluation.stderr.splitlines()[-1]


# ------------------------------------------------------------------------------------- 2: a NaN action


@pytest.mark.parametrize("env_id", ["lerobot_mantis/FetchPickAndPlace-v4", "FetchPushMulti-v0"])
def test_fetch_envs_refuse_a_nan_action_instead_of_resetting_mid_episode(env_id):
    env = gym.make(env_id, disable_env_checker=True)
    try:
        env.reset(seed=0)
        grip = env.unwrapped.data.site("robot0:grip").xpos.copy()
        with pytest.raises(ValueError, match=r"The action \[nan, 0.0, 0.0, 0.0\] has NaN or inf values"):
            env.step(np.array([math.nan, 0.0, 0.0, 0.0], dtype=np.float32))
        np.testing.assert_array_equal(env.unwrapped.data.site("robot0:grip").xpos, grip)
    finally:
        env.close()


# ------------------------------------------------------------------------------------- 3-5: exports


def test_push_refuses_a_folder_without_its_processor_files(ckpt, tmp_path):
    for name in ("policy_preprocessor.json", "policy_postprocessor.json"):
        (ckpt / name).unlink()
    with pytest.raises(
        ValueError, match="lacks policy_preprocessor.json, policy_postprocessor.json, without which"
    ):
        publish(ckpt, local_dir=tmp_path / "exported")
    assert not (tmp_path / "exported").exists()


def test_push_refuses_a_folder_that_lost_a_processor_state_file(ckpt, tmp_path):
    state = next(ckpt.glob("policy_preprocessor_step_*_normalizer_processor.safetensors"))
    state.unlink()
    with pytest.raises(ValueError, match=f"lacks {state.name}"):
        publish(ckpt, local_dir=tmp_path / "exported")


@pytest.mark.parametrize("target", [".", "..", "exported"], ids=["itself", "its-parent", "inside"])
def test_an_export_onto_or_around_its_source_is_refused_and_changes_nothing(ckpt, target):
    before = files(ckpt)
    with pytest.raises(ValueError, match="overlaps the checkpoint"):
        publish(ckpt, local_dir=ckpt / target)
    assert files(ckpt) == before


def test_a_second_export_into_one_folder_needs_overwrite_and_then_replaces_it_whole(ckpt, tmp_path):
    first = Path(shutil.copytree(ckpt, tmp_path / "first" / "pretrained_model"))
    stale = "policy_preprocessor_step_4_normalizer_processor.safetensors"  # only the first checkpoint has it
    shutil.copy(next(first.glob("policy_preprocessor_step_3_*")), first / stale)
    target = tmp_path / "exported"
    publish(first, local_dir=target)
    assert (target / stale).exists()
    with pytest.raises(ValueError, match=r"already holds README.md, .*pass --overwrite"):
        publish(ckpt, local_dir=target)
    assert (target / stale).exists()
    publish(ckpt, local_dir=target, overwrite=True)
    assert stale not in files(target)
    assert {n: b for n, b in files(target).items() if n != "README.md"} == files(ckpt)
    (target / "notes").mkdir()
    with pytest.raises(ValueError, match="also holds notes"):
        publish(ckpt, local_dir=target, overwrite=True)


# ------------------------------------------------------------------------------------- 6-7: config errors


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--policy.inference_mode=foo"], r"--policy.inference_mode must be one of .*got 'foo'"),
        (["--policy.training_stage=stage9"], r"training_stage must be one of .*got 'stage9'"),
        (["--policy.n_action_steps=8"], r"--policy.n_action_steps must lie in 1..chunk_size \(4\), got 8"),
        (["--policy.chunk_size=0"], r"--policy.chunk_size must be an integer >= 1, got 0"),
        (["--env.type=fetch", "--env.task=FetchSlide-v4"], r"Unsupported Fetch task 'FetchSlide-v4'"),
    ],
)
def test_lerobot_train_config_errors_end_with_the_plugins_message(args, message):
    """lerobot-train prints `error: <the DecodingError>`; its last line used to be "Couldn't instantiate class"."""
    with pytest.raises(DecodingError) as error:
        draccus.parse(TrainPipelineConfig, args=["--policy.type=mantis", "--dataset.repo_id=local/x", *args])
    last_line = str(error.value).splitlines()[-1]
    assert re.search(message, last_line), last_line


def test_lerobot_eval_config_errors_are_the_plugins_message(checkpoint):
    """lerobot-eval loads --policy.path with its --policy.* overrides through draccus, as here."""
    with pytest.raises(DecodingError, match=r"^--policy.inference_mode must be one of .*got 'foo'\.$"):
        PreTrainedConfig.from_pretrained(checkpoint, cli_overrides=["--inference_mode=foo"])


@pytest.mark.slow
def test_the_plugins_message_is_the_last_line_lerobot_train_and_lerobot_eval_print(checkpoint, tmp_path):
    commands = {
        "--policy.chunk_size must be an integer >= 1, got 0.": [
            str(BIN / "lerobot-train"),
            *train_args(tmp_path / "no_dataset_needed", tmp_path / "train"),
            "--policy.chunk_size=0",
        ],
        "--policy.inference_mode must be one of ('chunk', 'temporal_ensemble', 'adaptive'), got 'foo'.": [
            str(BIN / "lerobot-eval"),
            f"--policy.path={checkpoint}",
            "--policy.inference_mode=foo",
            "--env.type=fetch",
            f"--output_dir={tmp_path / 'eval'}",
        ],
    }
    for message, command in commands.items():
        result = subprocess.run(command, capture_output=True, text=True, timeout=300)
        assert result.returncode == 1
        assert result.stderr.strip().splitlines()[-1].strip().endswith(message), result.stderr[-2000:]


def test_config_errors_stay_value_errors_in_python():
    with pytest.raises(ValueError, match="--policy.inference_mode must be one of"):
        MantisConfig(inference_mode="foo")
    with pytest.raises(ValueError, match="Unsupported Fetch task"):
        FetchEnv(task="FetchSlide-v4")


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("n_action_steps", 0, r"--policy.n_action_steps must be an integer >= 1, got 0"),
        ("chunk_size", 0, r"--policy.chunk_size must be an integer >= 1, got 0"),
        ("action_num_inference_steps", 0, r"--policy.action_num_inference_steps must be an integer >= 1"),
        ("action_num_inference_steps", 101, r"must lie in 1..action_num_train_timesteps \(100\), got 101"),
        ("num_action_queries", -1, r"--policy.num_action_queries must be an integer >= 1, got -1"),
        ("camera_dropout", 1.5, r"--policy.camera_dropout is a probability in \[0, 1\], got 1.5"),
    ],
)
def test_zero_and_negative_sizes_are_refused_with_the_valid_range(field, value, message):
    overrides = {field: value, "n_action_steps": 0} if field == "chunk_size" else {field: value}
    with pytest.raises(ValueError, match=message):
        MantisConfig(**overrides)


# ------------------------------------------------------------------------------------- 8: two recorders


def test_a_second_recorder_on_one_root_is_refused_at_start_and_the_first_keeps_its_work(tmp_path):
    root = tmp_path / "reach"
    env_cfg = FetchEnv(task="FetchReach-v4")
    features = dataset_features(env_cfg)
    with staged_dataset(root, "local/reach", env_cfg.fps, features) as dataset:
        with pytest.raises(RecordingError, match=f"Another recorder is writing {root}"):
            record_dataset("FetchReach-v4", episodes=1, root=root, progress=False)
        dataset.add_frame(blank_frame(features))
        dataset.save_episode()
    assert (root / "meta" / "info.json").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["reach"]  # no lock or staging folder left


def test_finished_episodes_are_kept_when_the_root_appears_during_a_recording(tmp_path):
    root = tmp_path / "reach"
    env_cfg = FetchEnv(task="FetchReach-v4")
    features = dataset_features(env_cfg)
    with pytest.raises(RecordingError, match=r"its 1 episodes are kept in (\S+): move that folder") as error:
        with staged_dataset(root, "local/reach", env_cfg.fps, features) as dataset:
            dataset.add_frame(blank_frame(features))
            dataset.save_episode()
            (root / "other").mkdir(parents=True)  # what an unlocked writer did
    kept = Path(str(error.value).split(" are kept in ")[1].split(": move")[0])
    assert (kept / "meta" / "info.json").is_file()


# ------------------------------------------------------------------------------------- 9: frame rate


def test_training_records_the_dataset_fps_and_eval_refuses_another_rate(tmp_path, monkeypatch):
    features = dataset_features(FetchEnv(task="FetchReach-v4"))
    meta = LeRobotDatasetMetadata.create("local/slow", fps=10, features=features, root=tmp_path / "slow")
    config = tiny_config()
    config.input_features = {}
    config.output_features = {}
    trained = make_policy(config, ds_meta=meta)
    assert trained.config.dataset_fps == 10
    folder = tmp_path / "slow_policy"
    trained.save_pretrained(folder)
    assert json.loads((folder / "config.json").read_text())["dataset_fps"] == 10
    env = FetchEnv(task="FetchReach-v4")
    monkeypatch.setattr(sys, "argv", ["lerobot-eval", f"--policy.path={folder}", "--env.type=fetch"])
    with pytest.raises(
        ValueError,
        match=r"trained on 10 fps data but this Fetch env runs at 25 fps.*"
        r"--policy.dataset_fps=25 to evaluate it anyway",
    ):
        env.create_envs(1)
    monkeypatch.setattr(sys, "argv", [*sys.argv, "--policy.dataset_fps=25"])
    for vector_envs in env.create_envs(1).values():
        for vector_env in vector_envs.values():
            vector_env.close()


# ------------------------------------------------------------------------------------- 10: architecture override


def test_an_architecture_override_at_eval_names_the_field_and_both_values(checkpoint):
    config = PreTrainedConfig.from_pretrained(
        checkpoint, cli_overrides=["--chunk_size=2", "--n_action_steps=2"]
    )
    with pytest.raises(
        ValueError, match=r"'action_head.pos_embed' is .*chunk_size=2 \(checkpoint: 4\).*drop the override"
    ):
        MantisPolicy.from_pretrained(checkpoint, config=config)


# ------------------------------------------------------------------------------------- 11: smaller ones


def test_truncated_language_json_names_the_file(tmp_path):
    path = tmp_path / "qa.json"
    path.write_text('[{"messages": [{"role": "user", "content": "wh')
    with pytest.raises(ValueError, match=f"{path} is not valid JSON"):
        ConversationDataset(path)


def test_a_garbage_safetensors_for_the_converter_names_the_file(tmp_path):
    path = tmp_path / "model.safetensors"
    path.write_bytes(b"\xff" * 64)
    with pytest.raises(ValueError, match=f"{path} cannot be read as safetensors"):
        load_official_state_dict(path)


def test_a_negative_record_seed_is_a_one_line_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        record_main(
            ["--task", "FetchReach-v4", "--episodes", "1", "--root", str(tmp_path / "r"), "--seed", "-5"]
        )
    assert exit_info.value.code == 2
    assert "argument --seed: must be an integer >= 0" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_push_with_an_eval_info_without_overall_is_a_one_line_error(checkpoint, tmp_path, capsys):
    eval_info = tmp_path / "eval_info.json"
    eval_info.write_text(json.dumps({"per_task": []}))
    with pytest.raises(SystemExit) as exit_info:
        push_main([str(checkpoint), "--local-dir", str(tmp_path / "out"), "--eval-info", str(eval_info)])
    assert exit_info.value.code == 2
    assert (
        capsys.readouterr().err == f"mantis-push: error: {eval_info} has no 'overall' section: pass the "
        "eval_info.json that lerobot-eval writes into its --output_dir.\n"
    )


@pytest.mark.parametrize("task", PIXEL_TASKS)
def test_every_pixel_fetch_env_passes_check_env_and_remakes_from_its_spec(task):
    env = gym.make(f"lerobot_mantis/{task}")
    try:
        with pytest.warns(UserWarning):  # gymnasium's notes on the wrapper and the unbounded state box
            check_env(env)
        again = gym.make(env.spec)
        observation, _ = again.reset(seed=0)
        assert again.observation_space.contains(observation)
        again.close()
    finally:
        env.close()
