"""Run lerobot-eval's own `rollout` on a Fetch vector env with a plain-tensor policy and no policy processors."""

import numpy as np
import torch
from lerobot.processor import PolicyProcessorPipeline
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
from lerobot.scripts.lerobot_eval import rollout

from lerobot_mantis.envs.experts import make_expert


class ScriptedExperts(torch.nn.Module):
    """Test-only policy: one scripted expert per env; a subclass says where each expert's raw observation comes from."""

    def __init__(self, task: str, n_envs: int):
        super().__init__()
        self.experts = [make_expert(task) for _ in range(n_envs)]
        self.tasks_seen: list[list[str]] = []

    def reset(self):
        for expert in self.experts:
            expert.reset()

    def raw_observations(self, batch: dict) -> list[dict]:
        raise NotImplementedError

    def select_action(self, batch: dict) -> torch.Tensor:
        self.tasks_seen.append(list(batch["task"]))
        raws = self.raw_observations(batch)
        return torch.from_numpy(
            np.stack([expert(raw) for expert, raw in zip(self.experts, raws, strict=True)])
        )


class ExpertOnGroundTruth(ScriptedExperts):
    """Each sub-env's expert fed from that env's raw ground-truth observation."""

    def __init__(self, vec_env, task: str):
        super().__init__(task, len(vec_env.envs))
        self.vec_env = vec_env

    def raw_observations(self, batch: dict) -> list[dict]:
        return [env.last_raw_observation for env in self.vec_env.envs]


def eval_rollout(env_cfg, vec_env, policy, seeds: list[int]) -> dict:
    """lerobot-eval's rollout of `policy` on `vec_env` (closed afterwards) with `env_cfg`'s env processors."""
    env_preprocessor, env_postprocessor = env_cfg.get_env_processors()
    postprocessor = PolicyProcessorPipeline(
        steps=[], to_transition=policy_action_to_transition, to_output=transition_to_policy_action
    )
    try:
        return rollout(
            vec_env,
            policy,
            env_preprocessor,
            env_postprocessor,
            PolicyProcessorPipeline(steps=[]),
            postprocessor,
            seeds=seeds,
        )
    finally:
        vec_env.close()
