"""The Meta-World recorder writes what LeRobot's built-in `--env.type=metaworld` feeds a policy."""

import sys
from pathlib import Path

import numpy as np
import pytest
from lerobot.datasets import LeRobotDataset
from lerobot.envs.configs import MetaworldEnv
from lerobot.envs.utils import env_to_policy_features
from lerobot.utils.feature_utils import dataset_to_policy_features

from lerobot_mantis.datagen.metaworld_record import metaworld_env_config, record_metaworld_dataset
from lerobot_mantis.datagen.record import dataset_features

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
TASK = "drawer-open-v3"


def test_dataset_features_are_the_builtin_env_policy_features():
    # As lerobot-train reads them from the dataset vs as lerobot-eval builds them from `--env.type=metaworld`.
    recorded = dataset_to_policy_features(dataset_features(metaworld_env_config(TASK)))
    assert recorded == env_to_policy_features(MetaworldEnv(task=TASK))


def test_benchmark_subset_spans_the_difficulty_groups():
    from bench.tasks import BENCHMARK_TASKS

    assert len(BENCHMARK_TASKS) == 5
    assert set(BENCHMARK_TASKS.values()) == {"easy", "medium", "hard", "very_hard"}


def test_unknown_task_and_existing_root_are_refused(tmp_path):
    pytest.importorskip("metaworld")
    with pytest.raises(ValueError, match="Unknown Meta-World task"):
        record_metaworld_dataset("no-such-task-v3", 1, tmp_path / "new")
    with pytest.raises(FileExistsError):
        record_metaworld_dataset(TASK, 1, tmp_path)


@pytest.mark.slow
def test_recorded_dataset_matches_the_builtin_env(tmp_path):
    pytest.importorskip("metaworld")
    from lerobot.envs.metaworld import TASK_DESCRIPTIONS
    from lerobot.envs.metaworld import MetaworldEnv as MetaworldGymEnv

    root = tmp_path / "mw"
    summary = record_metaworld_dataset(TASK, 1, root, max_steps=3, keep_failures=True, progress=False)
    assert summary["frames"] == 3
    dataset = LeRobotDataset("local/mw", root=root)
    env_cfg = MetaworldEnv(task=TASK)
    assert dataset_to_policy_features(dataset.meta.features) == env_to_policy_features(env_cfg)
    assert dataset.fps == env_cfg.fps

    # The first frame is exactly what the built-in env shows for the same seed: same camera, flip and state.
    env = MetaworldGymEnv(task=TASK, **env_cfg.gym_kwargs)
    observation, _ = env.reset(seed=0)
    env.close()
    frame = dataset[0]
    image = (frame["observation.image"].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    np.testing.assert_array_equal(image, observation["pixels"])
    np.testing.assert_allclose(frame["observation.state"].numpy(), observation["agent_pos"], rtol=1e-6)
    assert frame["task"] == TASK_DESCRIPTIONS[TASK]
    assert np.abs(frame["action"].numpy()).max() <= 1.0
