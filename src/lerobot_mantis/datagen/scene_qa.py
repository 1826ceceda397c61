"""Offline scene-QA set from the MuJoCo Fetch envs, for language supervision without downloads.

``mantis-scene-qa --root data/scene_qa --scenes 200`` resets ``FetchPickAndPlace-v4`` on random seeds, recolours
the block (and hides it in some scenes), moves the arm at random with the gripper held open or closed, and asks
questions about the resulting front + wrist frames. Every answer comes from the simulator, not from the image:

* "What colour is the block?" - the colour the block's material was set to (red, green, blue, yellow);
* "Is the target to the left or to the right of the block?" - the target's and block's centres projected into
  the front camera; asked only when they are at least `SIDE_MARGIN` of the image width apart;
* "Is the gripper open?" - the finger joints' opening; asked only when clearly open or clearly closed;
* "How many blocks are on the table?" - "zero" when the block is hidden, "one" otherwise.

Colour, side and count questions are only asked when the block (and for "side" the target) covers at least
`MIN_VISIBLE_PIXELS` pixels of the front frame, from a segmentation render, so the arm never hides the answer.

The set is written in the official layout that `ConversationDataset` reads: ``<root>/json_files/scene_qa.json``
and ``<root>/images/scene_qa/<scene>_{front,wrist}.png``. Each item has both frames (``<image>\\n<image>\\n`` then
the question), one assistant answer, and ``"choices"`` (the candidate answers) and ``"kind"`` for scoring.

``--task FetchPickPlaceZones-v0`` / ``FetchPushMulti-v0`` asks about the multi-object scenes instead, as they are at
reset (every block and marker in view): the blocks' order in the image, which colour is where, knowledge of
colours and which zone is on the robot's side (`lerobot_mantis.datagen.multi_object_qa`); ``FetchReachMulti-v0``
the same about its three targets.
"""

import argparse
import json
import shutil
import sys
import tempfile
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm import tqdm

from lerobot_mantis.datagen.multi_object_qa import multi_object_questions
from lerobot_mantis.envs.fetch import (
    FRONT_CAMERA_CONFIG,
    HIDDEN_GEOM_GROUP,
    MULTI_OBJECT_TASKS,
    image_x,
    make_fetch_env,
)

NAME = "scene_qa"
SINGLE_BLOCK_TASKS = ("FetchPickAndPlace-v4", "FetchPush-v4")  # Push keeps its gripper closed
TASKS = SINGLE_BLOCK_TASKS + MULTI_OBJECT_TASKS
COLOURS = {
    "red": (0.85, 0.1, 0.1, 1.0),
    "green": (0.1, 0.7, 0.15, 1.0),
    "blue": (0.1, 0.25, 0.9, 1.0),
    "yellow": (0.95, 0.85, 0.1, 1.0),
}
QUESTIONS = {
    "colour": ("What colour is the block?", tuple(COLOURS)),
    "side": ("Is the target to the left or to the right of the block?", ("left", "right")),
    "gripper": ("Is the gripper open?", ("yes", "no")),
    "count": ("How many blocks are on the table?", ("zero", "one")),
}
HIDE_PROBABILITY = 0.3
MIN_VISIBLE_PIXELS = 6
SIDE_MARGIN = 0.06  # of the image width
OPEN_ABOVE, CLOSED_BELOW = 0.08, 0.02  # finger opening in metres (fully open is 0.1)
RANDOM_STEPS = (2, 12)  # random arm steps per scene, at least one so the frames show the scene's changes


@dataclass(frozen=True)
class SceneFacts:
    """Simulator ground truth of one scene, seen from the front camera."""

    colour: str
    block_hidden: bool
    block_pixels: int  # front-frame pixels showing the block
    target_pixels: int  # front-frame pixels showing the target
    block_u: float  # horizontal image coordinate (px) of the block's centre
    target_u: float
    width: int  # of the front frame
    finger_opening: float  # metres between the fingers


def scene_questions(facts: SceneFacts) -> list[tuple[str, str]]:
    """(kind, answer) of every question the scene answers unambiguously."""
    questions = []
    block_seen = facts.block_pixels >= MIN_VISIBLE_PIXELS
    if facts.block_hidden:
        questions.append(("count", "zero"))
    elif block_seen:
        questions += [("colour", facts.colour), ("count", "one")]
        offset = facts.target_u - facts.block_u
        if facts.target_pixels >= MIN_VISIBLE_PIXELS and abs(offset) >= SIDE_MARGIN * facts.width:
            questions.append(("side", "left" if offset < 0 else "right"))
    if facts.finger_opening > OPEN_ABOVE:
        questions.append(("gripper", "yes"))
    elif facts.finger_opening < CLOSED_BELOW:
        questions.append(("gripper", "no"))
    return questions


class SceneCamera:
    """The front camera's projection and segmentation, matching what the env renders."""

    def __init__(self, model, size: int):
        import mujoco

        self.size = size
        self.renderer = mujoco.Renderer(model, size, size)
        self.renderer.enable_segmentation_rendering()
        self.camera = mujoco.MjvCamera()
        for name, value in FRONT_CAMERA_CONFIG.items():
            setattr(self.camera, name, value)
        self.focal = size / 2 / np.tan(np.deg2rad(model.vis.global_.fovy) / 2)
        self.geom_type, self.site_type = int(mujoco.mjtObj.mjOBJ_GEOM), int(mujoco.mjtObj.mjOBJ_SITE)

    def u(self, point: np.ndarray) -> float:
        """Horizontal pixel coordinate of a world point (pinhole model of MuJoCo's free camera)."""
        return self.size / 2 + self.focal * float(image_x(point[None], FRONT_CAMERA_CONFIG)[0])

    def pixels(self, data, geom_id: int, site_id: int) -> tuple[int, int]:
        """Front-frame pixels showing the geom and the site."""
        self.renderer.update_scene(data, camera=self.camera)
        segmentation = self.renderer.render()
        ids, types = segmentation[..., 0], segmentation[..., 1]
        geom = int(((ids == geom_id) & (types == self.geom_type)).sum())
        site = int(((ids == site_id) & (types == self.site_type)).sum())
        return geom, site

    def close(self) -> None:
        self.renderer.close()


def _make_scene(env, camera: SceneCamera, rng: np.random.Generator) -> tuple[dict, SceneFacts]:
    """Reset to a random scene, randomise it, and return its last observation and ground truth."""
    model, data = env.unwrapped.model, env.unwrapped.data
    block, target = model.geom("object0").id, model.site("target0").id
    env.reset(seed=int(rng.integers(2**31)))
    colour = str(rng.choice(list(COLOURS)))
    model.mat_rgba[model.geom_matid[block]] = COLOURS[colour]
    hidden = bool(rng.random() < HIDE_PROBABILITY)
    model.geom_group[block] = HIDDEN_GEOM_GROUP if hidden else 0
    # The block's marker site sits inside the box and would show once the box is hidden.
    model.site_group[model.site("object0").id] = HIDDEN_GEOM_GROUP
    grip = float(rng.choice([-1.0, 1.0]))
    for _ in range(int(rng.integers(*RANDOM_STEPS))):
        action = np.append(rng.uniform(-0.6, 0.6, size=3), grip).astype(np.float32)
        observation, *_ = env.step(action)
    block_pixels, target_pixels = camera.pixels(data, block, target)
    facts = SceneFacts(
        colour=colour,
        block_hidden=hidden,
        block_pixels=block_pixels,
        target_pixels=target_pixels,
        block_u=camera.u(data.body("object0").xpos),
        target_u=camera.u(data.site("target0").xpos),
        width=camera.size,
        finger_opening=float(
            data.joint("robot0:l_gripper_finger_joint").qpos[0]
            + data.joint("robot0:r_gripper_finger_joint").qpos[0]
        ),
    )
    return observation, facts


def _single_block_scene(env, camera: SceneCamera, rng: np.random.Generator) -> tuple[dict, list[tuple]]:
    """One randomised single-block scene: its observation and (kind, question, answer, choices) items."""
    observation, facts = _make_scene(env, camera, rng)
    return observation, [
        (kind, QUESTIONS[kind][0], answer, QUESTIONS[kind][1]) for kind, answer in scene_questions(facts)
    ]


def _multi_object_scene(env, rng: np.random.Generator) -> tuple[dict, list[tuple]]:
    """One multi-object scene as reset draws it: its observation and (kind, question, answer, choices) items."""
    observation, _ = env.reset(seed=int(rng.integers(2**31)))
    return observation, multi_object_questions(*env.unwrapped.scene_facts(), rng, env.task)


def _item(kind: str, question: str, answer: str, choices, images: list[str], scene: int) -> dict:
    prompt = "<image>\n" * len(images) + question
    return {
        "messages": [{"role": "user", "content": prompt}, {"role": "assistant", "content": answer}],
        "images": images,
        "choices": list(choices),
        "kind": kind,
        "scene": scene,
    }


def generate_scene_qa(
    root: str | Path,
    scenes: int,
    seed: int = 0,
    task: str = "FetchPickAndPlace-v4",
    front_size: int = 128,
    wrist_size: int = 64,
    progress: bool = True,
) -> dict:
    """Write a scene-QA set of `scenes` random scenes to the new folder `root`; return a summary of its answers
    (how many of each ``kind=answer``)."""
    root = Path(root)
    if task not in TASKS:
        raise ValueError(f"Scene QA needs a Fetch task with blocks or targets: one of {TASKS}, got {task!r}.")
    if scenes <= 0:
        raise ValueError(f"scenes must be a positive number, got {scenes}.")
    if root.exists():
        raise FileExistsError(f"{root} already exists: pass a new --root or delete the old set first.")
    root.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{root.name}.", suffix=".partial", dir=root.parent))
    rng = np.random.default_rng(seed)
    env = make_fetch_env(task, front_size=front_size, wrist_size=wrist_size)
    camera = None if task in MULTI_OBJECT_TASKS else SceneCamera(env.unwrapped.model, front_size)
    items = []
    try:
        image_dir = staging / "images" / NAME
        image_dir.mkdir(parents=True)
        for scene in tqdm(range(scenes), desc="scene QA", disable=not progress):
            observation, questions = (
                _multi_object_scene(env, rng) if camera is None else _single_block_scene(env, camera, rng)
            )
            names = [f"{scene:06d}_front.png", f"{scene:06d}_wrist.png"]
            for name, camera_name in zip(names, ("front", "wrist"), strict=True):
                Image.fromarray(observation["pixels"][camera_name]).save(image_dir / name)
            items += [_item(*question, names, scene) for question in questions]
        (staging / "json_files").mkdir()
        (staging / "json_files" / f"{NAME}.json").write_text(json.dumps(items, indent=1))
        staging.rename(root)
    finally:
        if camera is not None:
            camera.close()
        env.close()
        shutil.rmtree(staging, ignore_errors=True)
    answers = Counter(f"{item['kind']}={item['messages'][-1]['content']}" for item in items)
    return {
        "root": str(root),
        "scenes": scenes,
        "items": len(items),
        "answers": dict(sorted(answers.items())),
    }


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="mantis-scene-qa", description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, required=True, help="new folder for the set")
    parser.add_argument("--scenes", type=int, default=200, help="random scenes (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the scene draws (default: %(default)s)")
    parser.add_argument(
        "--task", default="FetchPickAndPlace-v4", choices=TASKS, help="Fetch task (default: %(default)s)"
    )
    parser.add_argument("--front-size", type=int, default=128, help="front camera side in px")
    parser.add_argument("--wrist-size", type=int, default=64, help="wrist camera side in px")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Console entry point of `mantis-scene-qa`."""
    args = _parse_args(argv)
    try:
        summary = generate_scene_qa(**vars(args))
    except (ValueError, FileExistsError) as error:
        print(f"mantis-scene-qa: error: {error}", file=sys.stderr)
        return 2
    answers = ", ".join(f"{answer}: {n}" for answer, n in summary["answers"].items())
    print(
        f"Wrote {summary['items']} questions about {summary['scenes']} scenes to {summary['root']} ({answers})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
