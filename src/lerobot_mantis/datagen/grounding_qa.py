"""Grounded scene questions for pretraining the tiny Qwen2.5-VL on the simulator's own scenes, without downloads.

``mantis-grounding-qa --root data/grounding`` lays out thousands of distinct Fetch scenes (one reset per seed, then
the scripted expert mixed with random moves, `lerobot_mantis.datagen.scene_frames.scene_states`), keeps a few
gripper poses per layout, renders the front and wrist cameras there, and asks what the simulator knows exactly:

* metric questions, answered in table centimetres (``x`` away from the robot, ``y`` to the robot's left, ``z`` above
  the table top, origin at the centre of the block and target range): where the block, the gripper and the target
  are, and where one is relative to another (``"x +7 y -3 z -8"``);
* multiple-choice questions: the block's colour, whether the gripper is open, whether it holds the block, which
  side of the block the target is on in the picture, whether the gripper is nearer the block or the target; on the
  multi-object tasks, where each coloured block is and which one is closest to the gripper.

A block or target is only asked about when it covers at least `MIN_VISIBLE_PIXELS` pixels of the front frame
(segmentation render). The layout is the one `mantis-scene-qa` writes (`ConversationDataset` reads it):
``<root>/train`` holds one multi-turn conversation per pose (every question of the pose, shuffled), and
``<root>/heldout`` one question per item, on layouts of other seeds, with ``"kind"``, ``"choices"`` (for
multiple-choice) and ``"truth"`` (the metric answer's numbers) for scoring.

Seeds: training layouts come from reset seeds ``0 .. train_seeds-1`` per task (each seed gives `layouts_per_seed`
layouts, `scene_states`), held-out layouts from ``HELDOUT_SEED_START`` upward; both stay below 1000, where the
benchmarks' evaluation scenes start.
"""

import argparse
import json
import shutil
import sys
import tempfile
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
from PIL import Image

from lerobot_mantis.datagen.scene_frames import EVALUATION_SEED_START, scene_states
from lerobot_mantis.datagen.scene_qa import (
    CLOSED_BELOW,
    COLOURS,
    MIN_VISIBLE_PIXELS,
    OPEN_ABOVE,
    SIDE_MARGIN,
    SceneCamera,
)
from lerobot_mantis.envs.fetch import MULTI_OBJECT_TASKS

GROUNDING_TASKS = ("FetchReach-v4", "FetchPush-v4", "FetchPickAndPlace-v4", *MULTI_OBJECT_TASKS)
HELDOUT_SEED_START = 900
# Centre of Fetch's block and target range (the gripper's start above the table), and the table top's height.
TABLE_ORIGIN = np.array([1.3419, 0.7491, 0.4])
HELD_LIFT, HELD_DISTANCE = 0.01, 0.04  # m: a block lifted this much, this close to the grip point, is held
BLOCK_RECOLOUR_PROBABILITY = 0.5  # otherwise the task's own block, as the robot datasets show it
TASK_BLOCK_COLOUR = "grey"  # Fetch's own block material
BLOCK_COLOURS = (TASK_BLOCK_COLOUR, *COLOURS)
METRIC = None  # the "choices" of a question answered by numbers
COORDINATE_RANGE = 70  # cm: every coordinate and offset of the Fetch scenes lies within it
POSITION_QUESTIONS = {
    "block": ("Where is the block?", "What are the block's table coordinates?", "Where is the cube?"),
    "gripper": ("Where is the gripper?", "What are the gripper's table coordinates?", "Where is the hand?"),
    "target": (
        "Where is the target?",
        "What are the target's table coordinates?",
        "Where is the goal marker?",
    ),
}
OFFSET_QUESTIONS = {
    ("block", "gripper"): (
        "Where is the block relative to the gripper?",
        "How far is the block from the gripper?",
    ),
    ("target", "block"): (
        "Where is the target relative to the block?",
        "How far is the target from the block?",
    ),
    ("target", "gripper"): ("Where is the target relative to the gripper?",),
}


def grounding_corpus() -> tuple[str, ...]:
    """Text of every question and answer form, for the BPE merges of a tokenizer trained for this set: each
    question one or a few tokens per word, each coordinate one token."""
    questions = [
        text for texts in (*POSITION_QUESTIONS.values(), *OFFSET_QUESTIONS.values()) for text in texts
    ]
    questions += [
        "Is the gripper open? Is the gripper holding the block? Which block is closest to the gripper?",
        "Is the target to the left or to the right of the block in the picture?",
        "Is the gripper nearer to the block or to the target?",
        " ".join(
            f"Where is the {colour} block relative to the gripper?" for colour in (*BLOCK_COLOURS, "blue")
        ),
        " ".join((*BLOCK_COLOURS, "yes", "no", "left", "right", "block", "target")),
    ]
    numbers = [
        " ".join(f"{axis} {value:+d}" for axis in "xyz")
        for value in range(-COORDINATE_RANGE, COORDINATE_RANGE + 1)
    ]
    return tuple(questions + numbers)


@dataclass(frozen=True)
class Thing:
    """One object of a scene as the questions see it: what it is, its colour, centre (world m) and visibility."""

    name: str  # "block", "target" or "gripper"
    colour: str | None
    position: np.ndarray
    pixels: int  # front-frame pixels showing it


def table_cm(offset: np.ndarray) -> np.ndarray:
    """World offsets in metres as whole table centimetres."""
    return np.rint(np.asarray(offset) * 100).astype(int)


def coordinates_text(values: np.ndarray) -> str:
    """The metric answer: ``"x +12 y -3"`` (or with ``z``) from whole centimetres. Every number carries its sign:
    the byte-level tokenizer splits a minus off its digits, and with the sign of positive numbers left implicit a
    greedy answer would start almost every coordinate with the one likely token ``"-"``."""
    return " ".join(f"{axis} {int(v):+d}" for axis, v in zip("xyz", values, strict=False))


def parse_coordinates(text: str) -> np.ndarray | None:
    """The numbers of a metric answer ``"x +12 y -3"`` (None when it is not one)."""
    words = text.split()
    if not words or len(words) % 2 or any(axis not in ("x", "y", "z") for axis in words[::2]):
        return None
    try:
        return np.array([int(value) for value in words[1::2]])
    except ValueError:
        return None


def _scene_things(env, camera: SceneCamera, task: str, block_colour: str) -> tuple[list[Thing], Thing, float]:
    """The blocks and targets of the scene, the gripper, and the fingers' opening (m)."""
    model, data = env.unwrapped.model, env.unwrapped.data
    grip = data.site("robot0:grip").xpos.copy()
    gripper = Thing("gripper", None, grip, MIN_VISIBLE_PIXELS)
    opening = float(
        data.joint("robot0:l_gripper_finger_joint").qpos[0]
        + data.joint("robot0:r_gripper_finger_joint").qpos[0]
    )
    if task in MULTI_OBJECT_TASKS:
        objects, _ = env.unwrapped.scene_facts()
        things = []
        for name, facts in zip(env.unwrapped.object_names, objects, strict=True):
            # Blocks are boxes (geoms); FetchReachMulti-v0's targets are visual-only spheres (sites).
            geom = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
            block_pixels, target_pixels = camera.pixels(data, geom, -1 if geom >= 0 else model.site(name).id)
            kind, pixels = ("block", block_pixels) if geom >= 0 else ("target", target_pixels)
            things.append(Thing(kind, facts["colour"], data.site(name).xpos.copy(), pixels))
        return things, gripper, opening
    things = []
    target_id = model.site("target0").id
    if task == "FetchReach-v4":
        _, target_pixels = camera.pixels(data, -1, target_id)
    else:
        block_id = model.geom("object0").id
        block_pixels, target_pixels = camera.pixels(data, block_id, target_id)
        things.append(Thing("block", block_colour, data.body("object0").xpos.copy(), block_pixels))
    things.append(Thing("target", None, data.site("target0").xpos.copy(), target_pixels))
    return things, gripper, opening


def positions_cm(things: list[Thing], gripper: Thing) -> dict[str, list[float]]:
    """Every object's centre in table cm (to 0.1 mm), by name (and colour on the multi-object tasks), for probes."""
    named = {(f"{t.colour}_{t.name}" if t.colour and len(things) > 2 else t.name): t for t in things}
    named["gripper"] = gripper
    return {name: np.round((t.position - TABLE_ORIGIN) * 100, 2).tolist() for name, t in named.items()}


def _table_position(thing: Thing, with_height: bool) -> np.ndarray:
    """`thing`'s centre in whole table cm: xyz, or xy for a block on the table."""
    values = table_cm(thing.position - TABLE_ORIGIN)
    return values if with_height else values[:2]


def _metric_question(kind: str, text: str, values: np.ndarray) -> tuple:
    """(kind, question, answer, choices, truth) of a question answered by the coordinates `values`."""
    return (kind, text, coordinates_text(values), METRIC, values.tolist())


def single_block_questions(
    things: list[Thing], gripper: Thing, opening: float, camera: SceneCamera, rng: np.random.Generator
) -> list[tuple]:
    """(kind, question, answer, choices, truth) of one single-block (or Reach) pose; truth holds a metric answer's
    numbers."""
    seen = {t.name: t for t in things if t.pixels >= MIN_VISIBLE_PIXELS}
    seen["gripper"] = gripper
    questions = []
    for name, thing in seen.items():
        text = str(rng.choice(POSITION_QUESTIONS[name]))
        questions.append(_metric_question(f"{name}_position", text, _table_position(thing, name != "block")))
    for (name, origin), texts in OFFSET_QUESTIONS.items():
        if name in seen and origin in seen:
            values = table_cm(seen[name].position - seen[origin].position)
            questions.append(_metric_question(f"{name}_from_{origin}", str(rng.choice(texts)), values))
    if opening > OPEN_ABOVE:
        questions.append(("gripper_open", "Is the gripper open?", "yes", ("yes", "no"), None))
    elif opening < CLOSED_BELOW:
        questions.append(("gripper_open", "Is the gripper open?", "no", ("yes", "no"), None))
    block = seen.get("block")
    if block is not None:
        questions.append(("colour", "What colour is the block?", block.colour, BLOCK_COLOURS, None))
        lifted = block.position[2] - TABLE_ORIGIN[2] - 0.025 > HELD_LIFT
        held = lifted and np.linalg.norm(block.position - gripper.position) < HELD_DISTANCE
        questions.append(
            ("held", "Is the gripper holding the block?", "yes" if held else "no", ("yes", "no"), None)
        )
        target = seen.get("target")
        if target is not None:
            offset = camera.u(target.position) - camera.u(block.position)
            if abs(offset) >= SIDE_MARGIN * camera.size:
                side = "left" if offset < 0 else "right"
                text = "Is the target to the left or to the right of the block in the picture?"
                questions.append(("side", text, side, ("left", "right"), None))
            to_block = np.linalg.norm(gripper.position - block.position)
            to_target = np.linalg.norm(gripper.position - target.position)
            if abs(to_block - to_target) > 0.03:
                nearer = "block" if to_block < to_target else "target"
                text = "Is the gripper nearer to the block or to the target?"
                questions.append(("nearer", text, nearer, ("block", "target"), None))
    return questions


def multi_object_grounding(things: list[Thing], gripper: Thing, rng: np.random.Generator) -> list[tuple]:
    """(kind, question, answer, choices, truth) of one multi-object pose: each visible block's (or target's)
    position and offset from the gripper by colour, and which one is closest to the gripper. Targets float, so
    their positions have a height."""
    text = str(rng.choice(POSITION_QUESTIONS["gripper"]))
    questions = [_metric_question("gripper_position", text, _table_position(gripper, True))]
    colours = tuple(t.colour for t in things)
    noun = things[0].name
    for thing in things:
        if thing.pixels < MIN_VISIBLE_PIXELS:
            continue
        text = f"Where is the {thing.colour} {noun}?"
        questions.append(_metric_question(f"{noun}_position", text, _table_position(thing, noun == "target")))
        text = f"Where is the {thing.colour} {noun} relative to the gripper?"
        offset = table_cm(thing.position - gripper.position)
        questions.append(_metric_question(f"{noun}_from_gripper", text, offset))
    distances = [np.linalg.norm(t.position - gripper.position) for t in things]
    order = np.argsort(distances)
    if distances[order[1]] - distances[order[0]] > 0.03:
        text = f"Which {noun} is closest to the gripper?"
        questions.append(("closest", text, things[order[0]].colour, colours, None))
    return questions


def _paint_block(env, rng: np.random.Generator, task_rgba: np.ndarray) -> str:
    """Paint the single block a random colour of `COLOURS`, or leave the task's own, and return its name."""
    model = env.unwrapped.model
    material = model.geom_matid[model.geom("object0").id]
    if rng.random() < BLOCK_RECOLOUR_PROBABILITY:
        colour = str(rng.choice(list(COLOURS)))
        model.mat_rgba[material] = COLOURS[colour]
        return colour
    model.mat_rgba[material] = task_rgba
    return TASK_BLOCK_COLOUR


def _item(turns: list[tuple], images: list[str], scene: dict) -> dict:
    """A conversation of `turns` about one pose; the first user turn carries both images."""
    messages = []
    for i, (_, question, answer, _, _) in enumerate(turns):
        prefix = "<image>\n" * len(images) if i == 0 else ""
        messages += [{"role": "user", "content": prefix + question}, {"role": "assistant", "content": answer}]
    item = {"messages": messages, "images": images, **scene}
    if len(turns) == 1:
        kind, _, _, choices, truth = turns[0]
        item["kind"] = kind
        if choices is not None:
            item["choices"] = list(choices)
        if truth is not None:
            item["truth"] = truth
    else:
        item["kinds"] = [turn[0] for turn in turns]
    return item


def write_grounding_set(
    root: Path,
    tasks: tuple[str, ...],
    seeds: range,
    layouts_per_seed: int,
    poses_per_layout: int,
    single_turn: bool,
    seed: int,
    progress: bool = True,
) -> Counter:
    """Write one grounding set (multi-turn or single-question items) to the new folder `root`; count its kinds."""
    if root.exists():
        raise FileExistsError(f"{root} already exists: pass a new --root or delete the old set first.")
    root.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{root.name}.", suffix=".partial", dir=root.parent))
    rng = np.random.default_rng(seed)
    items, kinds = [], Counter()
    try:
        image_dir = staging / "images" / "grounding"
        image_dir.mkdir(parents=True)
        for task in tasks:
            camera, single_block = None, task not in MULTI_OBJECT_TASKS and task != "FetchReach-v4"
            last_layout, block_colour = None, None
            states = scene_states(
                task, seeds, poses_per_layout, rng, progress=progress, layouts_per_seed=layouts_per_seed
            )
            for layout, env in states:
                if camera is None:
                    camera = SceneCamera(env.unwrapped.model, env.unwrapped.width)
                    model = env.unwrapped.model
                    task_rgba = (
                        model.mat_rgba[model.geom_matid[model.geom("object0").id]].copy()
                        if single_block
                        else None
                    )
                if single_block and layout != last_layout:
                    block_colour = _paint_block(env, rng, task_rgba)
                last_layout = layout
                # Rendering first: the front view's render callback moves the target site to the goal.
                pixels = env.observation(env.last_raw_observation)["pixels"]
                things, gripper, opening = _scene_things(env, camera, task, block_colour)
                if task in MULTI_OBJECT_TASKS:
                    questions = multi_object_grounding(things, gripper, rng)
                else:
                    questions = single_block_questions(things, gripper, opening, camera, rng)
                stem = f"{task}_{layout[0]:03d}_{layout[1]}_{len(items):06d}"
                names = [f"{stem}_front.png", f"{stem}_wrist.png"]
                for name, view in zip(names, ("front", "wrist"), strict=True):
                    Image.fromarray(pixels[view]).save(image_dir / name)
                scene = {
                    "task": task,
                    "seed": layout[0],
                    "layout": layout[1],
                    "positions": positions_cm(things, gripper),
                }
                questions = [questions[i] for i in rng.permutation(len(questions))]
                kinds.update(q[0] for q in questions)
                groups = [[q] for q in questions] if single_turn else [questions]
                items += [_item(group, names, scene) for group in groups]
            if camera is not None:
                camera.close()
        (staging / "json_files").mkdir()
        (staging / "json_files" / "grounding.json").write_text(json.dumps(items, indent=1))
        staging.rename(root)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return kinds


def generate_grounding_qa(
    root: str | Path,
    train_seeds: int = 900,
    heldout_seeds: int = 50,
    layouts_per_seed: int = 2,
    poses_per_layout: int = 3,
    tasks: tuple[str, ...] = ("FetchPickAndPlace-v4", "FetchPush-v4"),
    seed: int = 0,
    progress: bool = True,
) -> dict:
    """Write ``<root>/train`` (reset seeds ``0 .. train_seeds-1``) and ``<root>/heldout`` (``HELDOUT_SEED_START``
    on); return what they hold."""
    root = Path(root)
    unknown = [t for t in tasks if t not in GROUNDING_TASKS]
    if unknown:
        raise ValueError(f"Grounding questions need Fetch tasks of {GROUNDING_TASKS}, got {unknown}.")
    if not 0 < train_seeds <= HELDOUT_SEED_START:
        raise ValueError(
            f"--train-seeds must be in [1, {HELDOUT_SEED_START}] (seeds 0..train_seeds-1 stay below the held-out "
            f"seeds); ask for more --layouts-per-seed instead. Got {train_seeds}."
        )
    if not 0 < heldout_seeds <= EVALUATION_SEED_START - HELDOUT_SEED_START:
        raise ValueError(
            f"--heldout-seeds must be in [1, {EVALUATION_SEED_START - HELDOUT_SEED_START}] (seeds "
            f"{HELDOUT_SEED_START} up to the evaluation seeds at {EVALUATION_SEED_START}), got {heldout_seeds}."
        )
    if root.exists():
        raise FileExistsError(f"{root} already exists: pass a new --root or delete the old set first.")
    heldout_range = range(HELDOUT_SEED_START, HELDOUT_SEED_START + heldout_seeds)
    shape = (layouts_per_seed, poses_per_layout)
    train = write_grounding_set(root / "train", tasks, range(train_seeds), *shape, False, seed, progress)
    heldout = write_grounding_set(root / "heldout", tasks, heldout_range, *shape, True, seed + 1, progress)
    summary = {
        "root": str(root),
        "tasks": list(tasks),
        "train_seeds": [0, train_seeds - 1],
        "heldout_seeds": [heldout_range.start, heldout_range.stop - 1],
        "layouts_per_seed": layouts_per_seed,
        "poses_per_layout": poses_per_layout,
        "train_questions": dict(sorted(train.items())),
        "heldout_questions": dict(sorted(heldout.items())),
    }
    (root / "grounding.json").write_text(json.dumps(summary, indent=1))
    return summary


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="mantis-grounding-qa", description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, required=True, help="new folder for the set")
    parser.add_argument("--train-seeds", type=int, default=900, help="training reset seeds per task (from 0)")
    parser.add_argument(
        "--heldout-seeds", type=int, default=50, help=f"held-out seeds (from {HELDOUT_SEED_START})"
    )
    parser.add_argument("--layouts-per-seed", type=int, default=2, help="layouts drawn from each seed")
    parser.add_argument("--poses-per-layout", type=int, default=3, help="gripper poses kept per layout")
    parser.add_argument(
        "--tasks", nargs="+", choices=GROUNDING_TASKS, default=["FetchPickAndPlace-v4", "FetchPush-v4"]
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the moves and question draws")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Console entry point of `mantis-grounding-qa`."""
    args = _parse_args(argv)
    try:
        summary = generate_grounding_qa(**vars(args))
    except (ValueError, FileExistsError) as error:
        print(f"mantis-grounding-qa: error: {error}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
