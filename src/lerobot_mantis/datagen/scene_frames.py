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


def scene_states(
    task: str,
    seeds: Sequence[int],
    states_per_scene: int,
    rng: np.random.Generator,
    front_size: int = 128,
    wrist_size: int = 64,
    progress: bool = True,
    layouts_per_seed: int = 1,
) -> Iterator[tuple[tuple[int, int], object]]:
    """Yield ((seed, layout), env) at `states_per_scene` random steps of each layout's episode; the caller renders
    the env (`env.render()`, `env.observation(env.last_raw_observation)`) or reads its simulator state there.

    Layout 0 of a seed is the env's reset on that seed, layout j the j-th reset after it (the seed's own random
    stream continued), so a seed gives `layouts_per_seed` distinct layouts without touching other seeds."""
    check_seeds(seeds)
    if not 0 < states_per_scene <= EPISODE_STEPS:
        raise ValueError(f"states_per_scene must be in [1, {EPISODE_STEPS}], got {states_per_scene}.")
    env = make_fetch_env(task, front_size=front_size, wrist_size=wrist_size, episode_length=EPISODE_STEPS)
    expert = make_expert(task)
    try:
        layouts = [(int(seed), j) for seed in seeds for j in range(layouts_per_seed)]
        for seed, layout in tqdm(layouts, desc=f"scenes {task}", disable=not progress):
            # The wrapped env renders both cameras at every reset and step; the inner env only simulates.
            raw, _ = env.env.reset(seed=seed if layout == 0 else None)
            expert.reset()
            keep = set(rng.choice(EPISODE_STEPS, size=states_per_scene, replace=False).tolist())
            kept = 0
            for step in range(EPISODE_STEPS):
                if step in keep:
                    env.last_raw_observation = raw
                    yield (seed, layout), env
                    kept += 1
                if kept == states_per_scene:
                    break
                if rng.random() < EXPERT_PROBABILITY:
                    action = expert(raw) + rng.normal(0.0, ACTION_NOISE, size=4)
                else:
                    action = rng.uniform(-1.0, 1.0, size=4)
                raw, *_ = env.env.step(np.clip(action, -1.0, 1.0).astype(np.float32))
    finally:
        env.close()


def scene_frames(
    task: str,
    seeds: Sequence[int],
    frames_per_scene: int,
    rng: np.random.Generator,
    front_size: int = 128,
    progress: bool = True,
) -> Iterator[np.ndarray]:
    """Yield, per seed, the (frames_per_scene, front_size, front_size, 3) uint8 front frames of one scene."""
    frames: list[np.ndarray] = []
    for _, env in scene_states(task, seeds, frames_per_scene, rng, front_size, progress=progress):
        frames.append(env.render())
        if len(frames) == frames_per_scene:
            yield np.stack(frames)
            frames = []
