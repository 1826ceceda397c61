"""Front-camera frames of many distinct Fetch scenes, for pretraining the tiny DC-AE without downloads.

Each scene is one reset of a Fetch task on its own seed (a distinct layout of blocks, targets and zones), followed
by an episode that mixes the task's scripted expert with random moves, so that the frames show what the DVF head
has to predict (the gripper over, on or carrying a block, pushed blocks, an open or closed gripper) and more. A
few frames are kept per scene, at random steps. Only the front camera is rendered, and only on kept steps.

Seeds: the layouts are drawn on reset seeds below ``EVALUATION_SEED_START`` (the benchmarks evaluate on 1000 and
up), so no evaluation scene is ever seen in pretraining.
"""

from collections.abc import Iterator, Sequence

import numpy as np
from tqdm import tqdm

from lerobot_mantis.envs.experts import make_expert
from lerobot_mantis.envs.fetch import MULTI_OBJECT_TASKS, SUPPORTED_TASKS, make_fetch_env

ALL_TASKS = SUPPORTED_TASKS + MULTI_OBJECT_TASKS
EVALUATION_SEED_START = 1000
EPISODE_STEPS = 50
EXPERT_PROBABILITY = 0.7  # per step: the expert's action (with noise), otherwise a random move
ACTION_NOISE = 0.2


def check_seeds(seeds: Sequence[int]) -> None:
    """Refuse reset seeds that the benchmarks evaluate on."""
    bad = [seed for seed in seeds if not 0 <= seed < EVALUATION_SEED_START]
    if bad:
        raise ValueError(
            f"Pretraining scenes must use reset seeds in [0, {EVALUATION_SEED_START}) so that no evaluation "
            f"scene is seen; got {bad[:5]}{' ...' if len(bad) > 5 else ''}."
        )


def scene_frames(
    task: str,
    seeds: Sequence[int],
    frames_per_scene: int,
    rng: np.random.Generator,
    front_size: int = 128,
    progress: bool = True,
) -> Iterator[np.ndarray]:
    """Yield, per seed, the (frames_per_scene, front_size, front_size, 3) uint8 front frames of one scene."""
    check_seeds(seeds)
    if not 0 < frames_per_scene <= EPISODE_STEPS:
        raise ValueError(f"frames_per_scene must be in [1, {EPISODE_STEPS}], got {frames_per_scene}.")
    env = make_fetch_env(task, front_size=front_size, episode_length=EPISODE_STEPS)
    expert = make_expert(task)
    try:
        for seed in tqdm(seeds, desc=f"frames {task}", disable=not progress):
            # The wrapped env renders both cameras at every reset and step; the inner env only simulates.
            raw, _ = env.env.reset(seed=int(seed))
            expert.reset()
            keep = set(rng.choice(EPISODE_STEPS, size=frames_per_scene, replace=False).tolist())
            frames = []
            for step in range(EPISODE_STEPS):
                if step in keep:
                    frames.append(env.render())
                if len(frames) == frames_per_scene:
                    break
                if rng.random() < EXPERT_PROBABILITY:
                    action = expert(raw) + rng.normal(0.0, ACTION_NOISE, size=4)
                else:
                    action = rng.uniform(-1.0, 1.0, size=4)
                raw, *_ = env.env.step(np.clip(action, -1.0, 1.0).astype(np.float32))
            yield np.stack(frames)
    finally:
        env.close()
