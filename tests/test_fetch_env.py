"""The `fetch` LeRobot env: observations, instructions, vector envs and CLI registration."""

import subprocess
import sys
from pathlib import Path

import draccus
import gymnasium as gym
import numpy as np
import pytest
import torch
from fresh_python import run_without_mujoco_gl
from lerobot.configs.eval import EvalPipelineConfig
from lerobot.envs.utils import env_to_policy_features, preprocess_observation
from lerobot_eval_rollout import ScriptedExperts, eval_rollout

from lerobot_mantis.envs import (
    INSTRUCTION_SETS,
    INSTRUCTIONS,
    STATE_DIMS,
    SUPPORTED_TASKS,
    FetchEnv,
    instruction_for,
    make_fetch_env,
)


def _red_target_pixels(image: np.ndarray) -> int:
    """Number of saturated-red pixels (the goal marker is the only red thing in the scene)."""
    red, green, blue = (image[..., channel].astype(int) for channel in range(3))
    return int(np.sum((red > 150) & (green < 60) & (blue < 60)))


@pytest.mark.parametrize("task", SUPPORTED_TASKS)
def test_instructions_vary_with_seed_and_split_is_disjoint(task):
    by_set = {name: {instruction_for(task, seed, name) for seed in range(50)} for name in INSTRUCTION_SETS}
    assert by_set["id"] == set(INSTRUCTIONS[task]["id"])
    assert by_set["heldout"] == set(INSTRUCTIONS[task]["heldout"])
    assert len(by_set["id"]) > 1 and len(by_set["heldout"]) > 1
    assert not by_set["id"] & by_set["heldout"]
    assert instruction_for(task, 7, "id") == instruction_for(task, 7, "id")


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"task": "FetchSlide-v4"}, "Valid tasks: FetchReach-v4"),
        ({"task": "FetchPush-v1"}, "Unsupported Fetch task"),
        ({"instruction_set": "train"}, "use one of"),
        ({"front_size": 0}, "front_size must be a positive integer"),
    ],
)
def test_bad_config_is_rejected_with_a_clear_message(kwargs, message):
    with pytest.raises(ValueError, match=message):
        FetchEnv(**kwargs)


def test_features_map_to_lerobot_keys():
    cfg = FetchEnv(task="FetchReach-v4", front_size=96, wrist_size=48)
    policy_features = env_to_policy_features(cfg)
    assert {key: tuple(ft.shape) for key, ft in policy_features.items()} == {
        "action": (4,),
        "observation.state": (13,),
        "observation.images.front": (3, 96, 96),
        "observation.images.wrist": (3, 48, 48),
    }


@pytest.mark.slow
@pytest.mark.parametrize("task", SUPPORTED_TASKS)
def test_observation_layout_instruction_and_cameras(task):
    env = make_fetch_env(task, front_size=128, wrist_size=64)
    try:
        visible_targets = 0
        for seed in range(5):
            observation, _ = env.reset(seed=seed)
            assert env.observation_space.contains(observation)
            front, wrist = observation["pixels"]["front"], observation["pixels"]["wrist"]
            assert front.shape == (128, 128, 3) and front.dtype == np.uint8
            assert wrist.shape == (64, 64, 3) and wrist.dtype == np.uint8
            assert front.std() > 10 and wrist.std() > 1  # real renders, not blank frames
            np.testing.assert_array_equal(env.render(), front)
            visible_targets += _red_target_pixels(front) > 0

            state = observation["agent_pos"]
            raw = env.last_raw_observation
            assert state.dtype == np.float32 and state.shape == (STATE_DIMS[task],)
            np.testing.assert_allclose(state[-3:], raw["desired_goal"], rtol=1e-6)
            np.testing.assert_allclose(state[:-3], raw["observation"], rtol=1e-6)
            assert env.task_description == instruction_for(task, seed, "id")

        # The front camera frames the goal range: the red target shows up (bar the odd occlusion by the arm).
        assert visible_targets >= 4
        observation, _, terminated, truncated, info = env.step(np.zeros(4, dtype=np.float32))
        assert "is_success" in info and not terminated and not truncated
    finally:
        env.close()


@pytest.mark.slow
def test_heldout_instructions_and_unseeded_reset():
    env = make_fetch_env("FetchPush-v4", instruction_set="heldout")
    try:
        env.reset(seed=3)
        assert env.task_description == instruction_for("FetchPush-v4", 3, "heldout")
        descriptions = set()
        for _ in range(8):
            env.reset()
            descriptions.add(env.task_description)
        assert descriptions <= set(INSTRUCTIONS["FetchPush-v4"]["heldout"])
        assert len(descriptions) > 1
    finally:
        env.close()


@pytest.mark.slow
@pytest.mark.parametrize("use_async_envs", [False, True], ids=["sync", "async"])
def test_vector_env_works_the_way_lerobot_eval_uses_it(use_async_envs):
    cfg = FetchEnv(task="FetchPickAndPlace-v4", episode_length=4)
    envs = cfg.create_envs(2, use_async_envs=use_async_envs)
    assert list(envs) == ["fetch"] and list(envs["fetch"]) == [0]
    vec_env = envs["fetch"][0]
    expected_type = gym.vector.AsyncVectorEnv if use_async_envs else gym.vector.SyncVectorEnv
    assert isinstance(vec_env, expected_type)
    try:
        observation, _ = vec_env.reset(seed=[3, 4])
        assert list(vec_env.call("task_description")) == [
            instruction_for(cfg.task, 3, "id"),
            instruction_for(cfg.task, 4, "id"),
        ]
        assert vec_env.call("_max_episode_steps")[0] == 4
        assert vec_env.unwrapped.metadata["render_fps"] == cfg.fps
        frames = vec_env.call("render")
        assert len(frames) == 2 and all(f.shape == (128, 128, 3) and f.dtype == np.uint8 for f in frames)

        batch = preprocess_observation(observation)
        policy_features = env_to_policy_features(cfg)
        assert set(batch) == set(policy_features) - {"action"}
        for key, tensor in batch.items():
            assert tuple(tensor.shape) == (2, *policy_features[key].shape)
            assert tensor.dtype == torch.float32
        assert (
            0.0 <= batch["observation.images.front"].min() and batch["observation.images.front"].max() <= 1.0
        )

        for _ in range(4):
            observation, _, terminated, truncated, info = vec_env.step(np.zeros((2, 4), dtype=np.float32))
        assert truncated.all() and not terminated.any()
        assert info["final_info"]["is_success"].shape == (2,)
    finally:
        vec_env.close()


class ExpertFromState(ScriptedExperts):
    """Each env's expert fed from `observation.state` (Fetch observation + goal)."""

    def raw_observations(self, batch: dict) -> list[dict]:
        states = batch["observation.state"].numpy()
        return [{"observation": state[:-3], "desired_goal": state[-3:]} for state in states]


@pytest.mark.slow
def test_lerobot_eval_rollout_reads_instruction_and_success():
    cfg = FetchEnv(task="FetchPickAndPlace-v4")
    vec_env = cfg.create_envs(2)["fetch"][0]
    policy = ExpertFromState(cfg.task, n_envs=2)
    data = eval_rollout(cfg, vec_env, policy, seeds=[1000, 1001])
    assert data["action"].shape == (2, cfg.episode_length, 4)
    assert data["success"].any(dim=1).all()  # lerobot-eval's pc_success criterion
    expected = [instruction_for(cfg.task, seed, "id") for seed in (1000, 1001)]
    assert policy.tasks_seen[0] == expected


def test_eval_config_parses_env_type_fetch():
    cfg = draccus.parse(
        EvalPipelineConfig,
        args=["--env.type=fetch", "--env.task=FetchReach-v4", "--env.instruction_set=heldout"],
    )
    assert isinstance(cfg.env, FetchEnv)
    assert cfg.env.instruction_set == "heldout"
    assert cfg.env.features["agent_pos"].shape == (STATE_DIMS["FetchReach-v4"],)


@pytest.mark.slow
@pytest.mark.parametrize("script", ["lerobot-eval", "lerobot-train"])
def test_lerobot_cli_discovers_the_fetch_env(script):
    # Through LeRobot's own plugin discovery (the `lerobot_policy_mantis` distribution), not an import here.
    executable = Path(sys.executable).parent / script
    result = subprocess.run(
        [str(executable), "--env.type=fetch", "--env.task=FetchPickAndPlace-v4", "--help"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert "FetchEnv ['env']" in result.stdout
    assert "--env.instruction_set" in result.stdout


@pytest.mark.slow
def test_env_factory_defaults_to_headless_rendering_when_mujoco_gl_is_unset():
    """Importing the plugin leaves MUJOCO_GL alone; building a Fetch env sets the headless default before mujoco loads."""
    code = (
        "import os; from lerobot_mantis.envs import make_fetch_env; assert 'MUJOCO_GL' not in os.environ; "
        "env = make_fetch_env('FetchReach-v4'); observation, _ = env.reset(seed=0); env.close(); "
        "print(os.environ['MUJOCO_GL'], observation['pixels']['front'].max() > 0)"
    )
    assert run_without_mujoco_gl(code)[-2:] == ["egl", "True"]
