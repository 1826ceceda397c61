"""The two task families, Fetch (the plugin's env) and Meta-World (LeRobot's): env arguments and recordings."""

from pathlib import Path

from lerobot_mantis.datagen.record import record_dataset
from lerobot_mantis.datagen.scene_qa import generate_scene_qa

FETCH_CAMERA_SIZE = 128  # front and wrist alike: Diffusion Policy needs every camera at the same shape
# Expert episodes for the held-out action error: seeds disjoint from the recordings (0..) and the evaluations (1000..).
HELD_OUT_SEED = 5000
HELD_OUT_EPISODES = 5
SCENE_QA_SCENES = 200  # mantis-scene-qa's default

# The benchmark's 5-task subset, one or two per LeRobot difficulty group (lerobot/envs/metaworld_config.json). Each
# goal is a visible object (drawer, button, hole, peg, shelf), not an invisible goal site, so the image and the
# instruction determine the task.
BENCHMARK_TASKS = {
    "drawer-open-v3": "easy",
    "button-press-v3": "easy",
    "sweep-into-v3": "medium",
    "assembly-v3": "hard",
    "shelf-place-v3": "very_hard",
}

__all__ = [
    "BENCHMARK_TASKS",
    "FETCH_CAMERA_SIZE",
    "HELD_OUT_EPISODES",
    "HELD_OUT_SEED",
    "env_args",
    "is_metaworld",
    "record_demonstrations",
    "record_held_out",
]


def is_metaworld(task: str) -> bool:
    """Whether `task` is a Meta-World task (every Fetch task's name starts with "Fetch")."""
    return not task.startswith("Fetch")


def env_args(task: str, instruction_set: str = "id") -> list[str]:
    """lerobot-eval's --env.* arguments for `task`: the plugin's Fetch env or LeRobot's own Meta-World env."""
    if is_metaworld(task):
        return ["--env.type=metaworld", f"--env.task={task}"]
    return [
        "--env.type=fetch",
        f"--env.task={task}",
        f"--env.front_size={FETCH_CAMERA_SIZE}",
        f"--env.wrist_size={FETCH_CAMERA_SIZE}",
        f"--env.instruction_set={instruction_set}",
    ]


def record_demonstrations(task: str, episodes: int, root: Path) -> dict:
    """Record `episodes` scripted demonstrations of `task` as a LeRobot dataset at `root`; return the summary."""
    if is_metaworld(task):
        from lerobot_mantis.datagen.metaworld_record import record_metaworld_dataset

        return record_metaworld_dataset(task, episodes, root)
    return record_dataset(task, episodes, root, front_size=FETCH_CAMERA_SIZE, wrist_size=FETCH_CAMERA_SIZE)


def record_held_out(task: str, root: Path) -> None:
    """Record the held-out expert episodes of a Fetch task (HELD_OUT_SEED onwards) at `root`."""
    record_dataset(
        task,
        HELD_OUT_EPISODES,
        root,
        seed=HELD_OUT_SEED,
        front_size=FETCH_CAMERA_SIZE,
        wrist_size=FETCH_CAMERA_SIZE,
        progress=False,
    )


def generate_task_scene_qa(task: str, root: Path) -> dict:
    """Write the scene-QA conversations of a Fetch task (SCENE_QA_SCENES scenes, seed 0) at `root`; return the
    summary."""
    return generate_scene_qa(
        root, SCENE_QA_SCENES, seed=0, task=task, front_size=FETCH_CAMERA_SIZE, wrist_size=FETCH_CAMERA_SIZE
    )
