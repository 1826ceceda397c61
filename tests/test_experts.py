"""Scripted Fetch experts: success rates and action contract."""

import numpy as np
import pytest

from lerobot_mantis.envs import SUPPORTED_TASKS, make_fetch_env
from lerobot_mantis.envs.experts import expert_success_rate, make_expert

# Evaluation-range seeds (lerobot-eval starts at 1000), disjoint from the recording seeds 0, 1, ...
SEEDS = range(1000, 1025)


@pytest.mark.slow
@pytest.mark.parametrize("task", SUPPORTED_TASKS)
def test_expert_success_rate(task):
    assert expert_success_rate(task, SEEDS) >= 0.9


@pytest.mark.slow
def test_expert_drives_the_pixel_env_from_its_raw_observation():
    task = "FetchPickAndPlace-v4"
    env = make_fetch_env(task, front_size=64, wrist_size=32)
    expert = make_expert(task)
    try:
        env.reset(seed=11)
        truncated = False
        while not truncated:
            action = expert(env.last_raw_observation)
            assert action.shape == (4,) and action.dtype == np.float32
            assert np.all(np.abs(action) <= 1.0)
            _, _, _, truncated, info = env.step(action)
        assert info["is_success"]
    finally:
        env.close()


def test_unknown_task_has_no_expert():
    with pytest.raises(ValueError, match="experts exist for"):
        make_expert("FetchSlide-v4")
