"""`mantis-eval`: `lerobot-eval` that also writes, per episode, what lerobot-eval does not report
(`inference_counts.json`): how many model queries it made (Mantis), whether it was successful at its last step
(lerobot-eval counts success at any step), and for the multi-object envs whether it moved a wrong block or put the
named one at a wrong destination (`info["wrong_object"]`, `info["wrong_destination"]`). Any policy runs through it.

Same arguments as `lerobot-eval`. lerobot-eval calls `policy.reset()` only at the start of each batched rollout and
keeps stepping an env after its episode ended, so the policy cannot tell which of its queries belong to the
episode. This runs LeRobot's `eval_main` with its `rollout` wrapped: after every rollout it reads the policy's
per-step query log (`MantisPolicy.query_log`) and the env's per-step flags against the rollout's `done` flags and
keeps each env's episode up to and including its last step. The file lands next to `eval_info.json`; tasks are listed
in the order they ran, which is the order of `eval_info.json`'s `per_task` (with the default
`--env.max_parallel_tasks=1`).
"""

import json
import logging
from pathlib import Path

import numpy as np
from lerobot.configs import parser
from lerobot.configs.eval import EvalPipelineConfig
from lerobot.scripts import lerobot_eval
from lerobot.utils.import_utils import register_third_party_plugins
from lerobot.utils.utils import init_logging
from torch import Tensor

COUNTS_FILE = "inference_counts.json"
OUTCOME_FLAGS = ("wrong_object", "wrong_destination")  # set by the multi-object envs, absent elsewhere


def episode_counts(query_log: Tensor, done: Tensor) -> list[dict]:
    """Queries and steps of each env's episode: `query_log` (T, B) bool from the policy, `done` (B, T) cumulative
    done flags from `rollout` (an episode's last step is its first done step)."""
    steps = done.int().argmax(dim=1) + 1
    return [
        {"inferences": int(query_log[:n, env].sum()), "steps": int(n)} for env, n in enumerate(steps.tolist())
    ]


def step_flags(info: dict, num_envs: int) -> dict[str, np.ndarray]:
    """This step's (B,) outcome flags of a vector env's `info`, from `final_info` for the envs that just ended."""
    final = info.get("final_info") if isinstance(info.get("final_info"), dict) else {}
    ended = np.asarray(info.get("_final_info", np.ones(num_envs, bool)), bool)
    flags = {}
    for key in (k for k in OUTCOME_FLAGS if k in info or k in final):
        value = np.asarray(info.get(key, np.zeros(num_envs, bool)), bool)
        flags[key] = np.where(ended, np.asarray(final[key], bool), value) if key in final else value
    return flags


def episode_outcomes(success: Tensor, done: Tensor, flags: list[dict[str, np.ndarray]]) -> list[dict]:
    """Each env's success and outcome flags at its episode's last step: `success` and `done` (B, T) from
    `rollout`, `flags` one `step_flags` per step."""
    last = done.int().argmax(dim=1)
    outcomes = []
    for env, t in enumerate(last.tolist()):
        outcome = {"success_last_step": bool(success[env, t])}
        outcome |= {key: bool(value[env]) for key, value in flags[t].items()} if t < len(flags) else {}
        outcomes.append(outcome)
    return outcomes


def _summary(episodes: list[dict]) -> dict:
    n = max(len(episodes), 1)
    steps = sum(e["steps"] for e in episodes)
    counted = any("inferences" in e for e in episodes)  # only a policy that logs its queries (Mantis)
    inferences = sum(e.get("inferences", 0) for e in episodes)
    summary = {
        "n_episodes": len(episodes),
        "mean_inferences_per_episode": inferences / n if counted else None,
        "mean_steps_per_episode": steps / n,
        "inferences_per_step": inferences / max(steps, 1) if counted else None,
        "success_last_step": sum(e["success_last_step"] for e in episodes) / n,
    }
    for key in OUTCOME_FLAGS:
        if any(key in e for e in episodes):
            summary[key] = sum(e.get(key, False) for e in episodes) / n
    return summary


def recording(rollout, per_env: dict[int, list[dict]]):
    """`rollout` (lerobot-eval's, called with keywords) that also appends each env's episode outcomes, with its
    query count for a policy that logs its queries, to `per_env[id(env)]`."""

    def recorded_rollout(*args, **kwargs) -> dict:
        env, flags = kwargs["env"], []
        step = env.step

        def flagged_step(action):
            result = step(action)
            flags.append(step_flags(result[4], env.num_envs))
            return result

        env.step = flagged_step
        try:
            data = rollout(*args, **kwargs)
        finally:
            del env.step  # the class's own step again
        episodes = episode_outcomes(data["success"], data["done"], flags)
        query_log = getattr(kwargs["policy"], "query_log", None)
        counts = episode_counts(query_log, data["done"]) if query_log is not None else None
        steps = (data["done"].int().argmax(dim=1) + 1).tolist()
        for i, episode in enumerate(episodes):
            episode |= counts[i] if counts else {"steps": steps[i]}
        per_env.setdefault(id(env), []).extend(episodes)
        return data

    return recorded_rollout


@parser.wrap()
def eval_with_counts(cfg: EvalPipelineConfig) -> None:
    """Run `lerobot-eval`'s pipeline on `cfg` and write the per-episode outcomes into its output_dir."""
    per_env: dict[int, list[dict]] = {}  # one VectorEnv per task, in the order the tasks ran
    rollout = lerobot_eval.rollout
    lerobot_eval.rollout = recording(rollout, per_env)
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
        "Per-episode outcomes over %d episodes written to %s: %s", overall["n_episodes"], path, overall
    )


def main() -> None:
    """Console entry point (`mantis-eval`)."""
    init_logging()
    register_third_party_plugins()
    eval_with_counts()


if __name__ == "__main__":
    main()
