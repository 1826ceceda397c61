"""Run lerobot-eval's own `rollout` on a Fetch vector env with a plain-tensor policy and no policy processors."""

from lerobot.processor import PolicyProcessorPipeline
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
from lerobot.scripts.lerobot_eval import rollout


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
