"""`mantis-eval`: the per-episode outcomes it adds to lerobot-eval's (last-step success, the multi-object flags)."""

import numpy as np
import pytest
import torch
from lerobot_eval_rollout import ExpertOnGroundTruth

from lerobot_mantis.envs import FetchEnv
from lerobot_mantis.tools.mantis_eval import _summary, episode_outcomes, recording, step_flags


def test_step_flags_take_the_final_info_of_the_envs_that_just_ended():
    info = {
        "wrong_object": np.array(
            [False, False, True]
        ),  # env 0 and 1 were reset: these are their new episodes'
        "final_info": {"wrong_object": np.array([True, False, False])},
        "_final_info": np.array([True, True, False]),
    }
    flags = step_flags(info, 3)
    assert flags["wrong_object"].tolist() == [True, False, True]
    assert "wrong_destination" not in flags
    assert step_flags({"is_success": np.zeros(2, bool)}, 2) == {}  # single-object envs have no flags


def test_outcomes_are_read_at_each_envs_last_step():
    done = torch.tensor([[0, 1, 1], [0, 0, 1]], dtype=torch.bool)
    success = torch.tensor([[1, 0, 0], [0, 1, 1]], dtype=torch.bool)  # env 0 succeeded, then lost it
    flags = [{"wrong_object": np.array([False, False])}, {"wrong_object": np.array([True, False])}]
    flags.append({"wrong_object": np.array([True, True])})
    outcomes = episode_outcomes(success, done, flags)
    assert outcomes == [
        {"success_last_step": False, "wrong_object": True},
        {"success_last_step": True, "wrong_object": True},
    ]
    summary = _summary([o | {"steps": 3} for o in outcomes])
    assert summary["success_last_step"] == 0.5 and summary["wrong_object"] == 1.0
    assert summary["mean_inferences_per_episode"] is None  # no query log: not a Mantis policy


@pytest.mark.slow
def test_recorded_rollout_of_the_zone_expert_ends_successful_with_no_wrong_block():
    from lerobot.processor import PolicyProcessorPipeline
    from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
    from lerobot.scripts.lerobot_eval import rollout

    cfg = FetchEnv(task="FetchPickPlaceZones-v0")
    vec_env = cfg.create_envs(2)["fetch"][0]
    env_preprocessor, env_postprocessor = cfg.get_env_processors()
    per_env = {}
    try:
        data = recording(rollout, per_env)(
            env=vec_env,
            policy=ExpertOnGroundTruth(vec_env, cfg.task),
            env_preprocessor=env_preprocessor,
            env_postprocessor=env_postprocessor,
            preprocessor=PolicyProcessorPipeline(steps=[]),
            postprocessor=PolicyProcessorPipeline(
                steps=[], to_transition=policy_action_to_transition, to_output=transition_to_policy_action
            ),
            seeds=[1000, 1001],
        )
    finally:
        vec_env.close()
    (episodes,) = per_env.values()
    assert data["success"].any(dim=1).all()
    assert (
        episodes
        == [{"success_last_step": True, "wrong_object": False, "wrong_destination": False, "steps": 50}] * 2
    )
