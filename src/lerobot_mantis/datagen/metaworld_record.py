"""Record Meta-World v3 demonstrations of metaworld's scripted policies, exactly as `--env.type=metaworld` sees them.

    python -m lerobot_mantis.datagen.metaworld_record --task drawer-open-v3 --episodes 50 --root data/mw_drawer_open

Frames come from LeRobot's own `lerobot.envs.metaworld.MetaworldEnv` (``obs_type=pixels_agent_pos``, what the
``metaworld`` EnvConfig builds), so camera, image and state are the ones ``lerobot-eval --env.type=metaworld``
feeds a policy: the repositioned ``corner2`` camera, its 480x480 image flipped on both axes as
``observation.image``, the hand position and gripper opening (first 4 raw dims) as ``observation.state``, the 4-D
action, ``TASK_DESCRIPTIONS[task]`` as every frame's ``task``, at the EnvConfig's fps. The scripted policy
(``metaworld.policies``, LeRobot's ``TASK_POLICY_MAPPING``) reads the raw 39-D observation, which the env keeps
for it; its action is stored clipped to the action space, which is what the simulator executes. An episode ends
as under lerobot-eval: at success (the env terminates) or after `max_steps` (the env's 500). Episode seeds
start at `seed` (0), away from lerobot-eval's default start seed of 1000.

The dataset is written to a hidden staging folder next to ``root`` and renamed to ``root`` once finalized, so an
error, Ctrl-C or SIGTERM leaves no half-written dataset behind.
"""

import sys
import time
import warnings
from pathlib import Path

from lerobot.datasets import LeRobotDataset
from lerobot.envs.configs import MetaworldEnv as MetaworldEnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGE, OBS_STATE
from tqdm import tqdm

from lerobot_mantis.datagen.record import (
    RecordingError,
    add_frame,
    dataset_features,
    recording_parser,
    report_recording,
    staged_dataset,
)
from lerobot_mantis.envs.fetch import use_headless_gl

MAX_EPISODE_STEPS = (
    500  # lerobot.envs.metaworld.MetaworldEnv._max_episode_steps, the step limit of lerobot-eval
)


def metaworld_env_config(task: str) -> MetaworldEnvConfig:
    """LeRobot's `metaworld` EnvConfig for one task, as `--env.type=metaworld --env.task=<task>` builds it."""
    return MetaworldEnvConfig(task=task)


def _expert_env(task: str):
    """LeRobot's Meta-World gym env, also keeping each raw 39-D observation for the scripted policy."""
    use_headless_gl()
    from lerobot.envs.metaworld import TASK_DESCRIPTIONS, MetaworldEnv  # needs the `metaworld` extra

    if task not in TASK_DESCRIPTIONS:
        raise ValueError(f"Unknown Meta-World task {task!r}. Valid tasks: {', '.join(TASK_DESCRIPTIONS)}.")

    class ExpertVisibleMetaworldEnv(MetaworldEnv):
        def _format_raw_obs(self, raw_obs):
            self.last_raw_observation = raw_obs
            return super()._format_raw_obs(raw_obs)

    env_cfg = metaworld_env_config(task)
    return ExpertVisibleMetaworldEnv(task=task, **env_cfg.gym_kwargs)


def _record_episode(env, dataset: LeRobotDataset, seed: int, max_steps: int) -> bool:
    """Run the scripted policy for one episode, adding every (observation, action) frame; return its success."""
    observation, _ = env.reset(seed=seed)
    low, high = env.action_space.low, env.action_space.high
    for _ in range(max_steps):
        action = env.expert_policy.get_action(env.last_raw_observation).clip(low, high).astype("float32")
        add_frame(
            dataset,
            {
                OBS_IMAGE: observation["pixels"],
                OBS_STATE: observation["agent_pos"].astype("float32"),
                ACTION: action,
                "task": env.task_description,
            },
        )
        observation, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    return bool(info["is_success"])


def record_metaworld_dataset(
    task: str,
    episodes: int,
    root: str | Path,
    seed: int = 0,
    max_steps: int = MAX_EPISODE_STEPS,
    keep_failures: bool = False,
    repo_id: str | None = None,
    progress: bool = True,
) -> dict:
    """Record `episodes` scripted episodes of Meta-World `task` into a new LeRobotDataset at `root`; return a summary.

    The summary holds `root`, `repo_id`, `task`, `episodes_run`, `episodes_kept`, `frames`,
    `expert_success_rate` and `seconds`.
    """
    root = Path(root)
    env_cfg = metaworld_env_config(task)
    if episodes <= 0:
        raise ValueError(f"episodes must be a positive number of episodes to run, got {episodes}.")
    if not 0 < max_steps <= MAX_EPISODE_STEPS:
        raise ValueError(f"max_steps must be in 1..{MAX_EPISODE_STEPS}, got {max_steps}.")
    repo_id = repo_id or f"local/{root.name}"
    start = time.perf_counter()
    env = _expert_env(task)
    successes = 0
    try:
        with (
            staged_dataset(root, repo_id, env_cfg.fps, dataset_features(env_cfg)) as dataset,
            warnings.catch_warnings(),
        ):
            # Every scripted policy warns that its gains exceed the [-1, 1] action range; the env clips.
            warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")
            for episode_seed in tqdm(
                range(seed, seed + episodes), desc=f"recording {task}", disable=not progress
            ):
                success = _record_episode(env, dataset, episode_seed, max_steps)
                successes += success
                if success or keep_failures:
                    dataset.save_episode()
                else:
                    dataset.clear_episode_buffer()
    finally:
        env.close()
    if dataset.num_episodes == 0:
        raise RecordingError(
            f"The {task} scripted policy solved none of the {episodes} episodes, so nothing was written. "
            "Pass keep_failures to record them anyway."
        )
    return {
        "root": str(root),
        "repo_id": repo_id,
        "task": task,
        "episodes_run": episodes,
        "episodes_kept": dataset.num_episodes,
        "frames": dataset.num_frames,
        "expert_success_rate": successes / episodes,
        "seconds": time.perf_counter() - start,
    }


def main(argv: list[str] | None = None) -> int:
    """Console entry point (`python -m lerobot_mantis.datagen.metaworld_record`)."""
    parser = recording_parser(
        "mantis-record-metaworld", __doc__.split("\n\n")[0], "drawer-open-v3", "Meta-World v3 task"
    )
    parser.add_argument("--max-steps", type=int, default=MAX_EPISODE_STEPS, help="step limit per episode")
    args = parser.parse_args(argv)
    return report_recording(
        "mantis-record-metaworld",
        lambda: record_metaworld_dataset(
            args.task,
            args.episodes,
            args.root,
            seed=args.seed,
            max_steps=args.max_steps,
            keep_failures=args.keep_failures,
            repo_id=args.repo_id,
        ),
    )


if __name__ == "__main__":
    sys.exit(main())
