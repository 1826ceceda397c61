"""Natural-language instructions for the Fetch tasks, with a fixed in-distribution / held-out split.

Each task has a table of paraphrases. The ``id`` set is used to record training data and for standard
evaluation; the ``heldout`` set contains paraphrases never seen in training, for language-generalization
evaluation. The split is fixed here (not sampled) so that every dataset and every evaluation agrees on it.
An episode's instruction is picked deterministically from its reset seed.
"""

INSTRUCTION_SETS = ("id", "heldout")

INSTRUCTIONS: dict[str, dict[str, tuple[str, ...]]] = {
    "FetchReach-v4": {
        "id": (
            "move the gripper to the red target",
            "reach for the red dot",
            "bring the end effector to the red marker",
            "touch the red target with the gripper",
        ),
        "heldout": (
            "place the gripper tip on the red point",
            "go to where the red sphere is",
        ),
    },
    "FetchPush-v4": {
        "id": (
            "push the block to the red target",
            "slide the cube onto the red marker",
            "push the black cube to the red dot",
            "move the block across the table to the red target",
        ),
        "heldout": (
            "shove the box until it reaches the red point",
            "nudge the cube over to the red spot",
        ),
    },
    "FetchPickAndPlace-v4": {
        "id": (
            "pick up the block and place it at the red target",
            "grasp the cube and bring it to the red marker",
            "lift the black block and move it to the red dot",
            "put the cube on the red target",
        ),
        "heldout": (
            "grab the box and carry it to the red point",
            "take the cube and drop it off at the red spot",
        ),
    },
}


def check_instruction_set(instruction_set: str) -> None:
    """Raise a ValueError naming the valid sets if `instruction_set` is not one of them."""
    if instruction_set not in INSTRUCTION_SETS:
        raise ValueError(f"Unknown instruction_set {instruction_set!r}; use one of {INSTRUCTION_SETS}.")


def instruction_for(task: str, seed: int, instruction_set: str = "id") -> str:
    """Return the instruction of the episode reset with `seed` (the same seed always gives the same text)."""
    if task not in INSTRUCTIONS:
        raise ValueError(f"No instructions for task {task!r}; known tasks: {sorted(INSTRUCTIONS)}.")
    check_instruction_set(instruction_set)
    paraphrases = INSTRUCTIONS[task][instruction_set]
    return paraphrases[seed % len(paraphrases)]
