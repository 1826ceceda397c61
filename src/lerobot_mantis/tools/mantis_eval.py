"""`mantis-eval`: `lerobot-eval` that also writes how many model queries each episode made (`inference_counts.json`).

Same arguments as `lerobot-eval`. lerobot-eval calls `policy.reset()` only at the start of each batched rollout and
keeps stepping an env after its episode ended, so the policy cannot tell which of its queries belong to the
episode. This runs LeRobot's `eval_main` with its `rollout` wrapped: after every rollout it reads the policy's
per-step query log (`MantisPolicy.query_log`) against the rollout's `done` flags and keeps the queries up to and
including each env's last step. The file lands next to `eval_info.json`; tasks are listed in the order they ran,
which is the order of `eval_info.json`'s `per_task` (with the default `--env.max_parallel_tasks=1`).
"""

import json
import logging
from pathlib import Path

from lerobot.configs import parser
from lerobot.configs.eval import EvalPipelineConfig
from lerobot.scripts import lerobot_eval
from lerobot.utils.import_utils import register_third_party_plugins
from lerobot.utils.utils import init_logging
from torch import Tensor

COUNTS_FILE = "inference_counts.json"


def episode_counts(query_log: Tensor, done: Tensor) -> list[dict]:
    """Queries and steps of each env's episode: `query_log` (T, B) bool from the policy, `done` (B, T) cumulative
    done flags from `rollout` (an episode's last step is its first done step)."""
    steps = done.int().argmax(dim=1) + 1
    return [
        {"inferences": int(query_log[:n, env].sum()), "steps": int(n)} for env, n in enumerate(steps.tolist())
    ]


def _summary(episodes: list[dict]) -> dict:
    inferences = sum(e["inferences"] for e in episodes)
    steps = sum(e["steps"] for e in episodes)
    return {
        "n_episodes": len(episodes),
        "mean_inferences_per_episode": inferences / max(len(episodes), 1),
        "mean_steps_per_episode": steps / max(len(episodes), 1),
        "inferences_per_step": inferences / max(steps, 1),
    }


@parser.wrap()
def eval_with_counts(cfg: EvalPipelineConfig) -> None:
    """Run `lerobot-eval`'s pipeline on `cfg` and write the per-episode inference counts into its output_dir."""
    per_env: dict[int, list[dict]] = {}  # one VectorEnv per task, in the order the tasks ran
    rollout = lerobot_eval.rollout

    def counted_rollout(*args, **kwargs) -> dict:
        data = rollout(*args, **kwargs)
        query_log = getattr(kwargs["policy"], "query_log", None)
        if query_log is not None:
            per_env.setdefault(id(kwargs["env"]), []).extend(episode_counts(query_log, data["done"]))
        return data

    lerobot_eval.rollout = counted_rollout
    try:
        lerobot_eval.eval_main(cfg)
    finally:
        lerobot_eval.rollout = rollout
    # eval_policy runs whole batches and drops the episodes past n_episodes.
    tasks = [episodes[: cfg.eval.n_episodes] for episodes in per_env.values()]
    report = {
        "inference_mode": getattr(cfg.policy, "inference_mode", None),
        "per_task": [{**_summary(episodes), "episodes": episodes} for episodes in tasks],
        "overall": _summary([e for episodes in tasks for e in episodes]),
    }
    path = Path(cfg.output_dir) / COUNTS_FILE
    path.write_text(json.dumps(report, indent=2))
    overall = report["overall"]
    logging.info(
        "Model queries per episode: %.2f (%.3f per step) over %d episodes; written to %s",
        overall["mean_inferences_per_episode"],
        overall["inferences_per_step"],
        overall["n_episodes"],
        path,
    )


def main() -> None:
    """Console entry point (`mantis-eval`)."""
    init_logging()
    register_third_party_plugins()
    eval_with_counts()


if __name__ == "__main__":
    main()
