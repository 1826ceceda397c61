"""Scene questions about the multi-object Fetch tasks (three coloured blocks and a push target or two zones, or
three coloured targets to reach).

They teach, from the simulator's ground truth, the concepts that the tasks' unseen instruction sets lean on
(`lerobot_mantis.envs.instructions`), worded differently from every instruction:

* ``rank`` - "Which colour is the box furthest to the left in the picture?" (the blocks' order in the front image;
  nouns block / cube / box, the paraphrase set's "box" among them);
* ``pair_side`` - "Is the red cube to the left or to the right of the blue cube in the picture?";
* ``exclusion`` - "Apart from the red and the blue block, which colour of block is on the table?";
* ``knowledge`` - "What colour is a lemon?" (the colour facts behind "the block the colour of a lemon", which a
  from-scratch backbone cannot know otherwise; a pretrained VLM brings them);
* ``zone_side`` (zones only) - "Which square is on the robot's left hand side: the one on the left or the one on
  the right of the picture?" (the front camera faces the robot, so its left is the picture's right).

On FetchReachMulti-v0 the same questions ask about the targets (nouns target / dot / sphere).
No instruction sentence of any set appears in a question.
"""

import numpy as np

from lerobot_mantis.envs.instructions import OBJECT_COLOURS

BLOCK_NOUNS = ("block", "cube", "box")
# What a task's coloured items are called and where they are, for the tasks whose items are not blocks on the table.
ITEM_WORDS = {"FetchReachMulti-v0": (("target", "dot", "sphere"), "in the picture")}
ZONE_NOUNS = ("zone", "square", "pad")
SIDES = ("left", "right")
RANK_WORDS = {1: "furthest to the left", 2: "in the middle", 3: "furthest to the right"}
COLOUR_KNOWLEDGE = {
    "red": ("a ripe tomato", "a fire engine", "a strawberry", "a cherry", "blood"),
    "blue": ("the sky", "the sea", "a blueberry", "a sapphire", "a clear lake"),
    "yellow": ("a banana", "a lemon", "a sunflower", "an egg yolk", "a canary"),
}


def multi_object_questions(
    objects: list[dict], destinations: list[dict], rng: np.random.Generator, task: str | None = None
) -> list[tuple[str, str, str, tuple[str, ...]]]:
    """(kind, question, answer, choices) of one scene of `task`, from its item and destination facts
    (`scene_facts`)."""
    nouns, place = ITEM_WORDS.get(task, (BLOCK_NOUNS, "on the table"))

    def noun() -> str:
        return str(rng.choice(nouns))

    colour_at_rank = {item["image_rank"]: item["colour"] for item in objects}
    questions = [
        (
            "rank",
            f"Which colour is the {noun()} {words} in the picture?",
            colour_at_rank[rank],
            OBJECT_COLOURS,
        )
        for rank, words in RANK_WORDS.items()
    ]
    first, second = rng.choice(len(objects), size=2, replace=False)
    a, b = objects[first], objects[second]
    block = noun()
    questions.append(
        (
            "pair_side",
            f"Is the {a['colour']} {block} to the left or to the right of the {b['colour']} {block} in the picture?",
            "left" if a["image_rank"] < b["image_rank"] else "right",
            SIDES,
        )
    )
    named = sorted(rng.choice(len(OBJECT_COLOURS), size=2, replace=False))
    left_out = next(c for i, c in enumerate(OBJECT_COLOURS) if i not in named)
    block = noun()
    questions.append(
        (
            "exclusion",
            f"Apart from the {OBJECT_COLOURS[named[0]]} and the {OBJECT_COLOURS[named[1]]} {block}, which colour "
            f"of {block} is {place}?",
            left_out,
            OBJECT_COLOURS,
        )
    )
    colour = str(rng.choice(OBJECT_COLOURS))
    thing = str(rng.choice(COLOUR_KNOWLEDGE[colour]))
    questions.append(("knowledge", f"What colour is {thing}?", colour, OBJECT_COLOURS))
    if len(destinations) == 2:
        side = str(rng.choice(SIDES))
        zone = next(item for item in destinations if item["robot_side"] == side)
        questions.append(
            (
                "zone_side",
                f"Which {rng.choice(ZONE_NOUNS)} is on the robot's {side} hand side: the one on the left or the "
                "one on the right of the picture?",
                "left" if zone["image_rank"] == 1 else "right",
                SIDES,
            )
        )
    return questions
