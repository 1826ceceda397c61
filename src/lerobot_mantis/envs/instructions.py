"""Natural-language instructions for the Fetch tasks, with a fixed in-distribution / held-out split.

Each task has a table of paraphrases. The ``id`` set is used to record training data and for standard
evaluation; the ``heldout`` set contains paraphrases never seen in training, for language-generalization
evaluation. The split is fixed here (not sampled) so that every dataset and every evaluation agrees on it.
An episode's instruction is picked deterministically from its reset seed.

The multi-object tasks (bottom of the file) instead word their instruction from the scene: see
`MULTI_OBJECT_INSTRUCTIONS`.
"""

from dataclasses import dataclass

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


def check_instruction_set(instruction_set: str, task: str | None = None) -> None:
    """Raise a ValueError naming the valid sets if `instruction_set` is not one of `task`'s (of any task if None)."""
    valid = instruction_sets_for(task) if task else ALL_INSTRUCTION_SETS
    if instruction_set not in valid:
        for_task = f" for {task}" if task else ""
        raise ValueError(f"Unknown instruction_set {instruction_set!r}{for_task}; use one of {valid}.")


def instruction_for(task: str, seed: int, instruction_set: str = "id") -> str:
    """Return the instruction of the episode reset with `seed` (the same seed always gives the same text)."""
    if task not in INSTRUCTIONS:
        raise ValueError(
            f"No seed-picked instructions for task {task!r}; known tasks: {sorted(INSTRUCTIONS)} "
            "(multi-object tasks word their instruction from the scene, see MULTI_OBJECT_INSTRUCTIONS)."
        )
    check_instruction_set(instruction_set, task)
    paraphrases = INSTRUCTIONS[task][instruction_set]
    return paraphrases[seed % len(paraphrases)]


# --- Multi-object tasks -------------------------------------------------------------------------------------------
# The instruction there decides which object goes where (in FetchReachMulti-v0: which target to reach; its templates
# have no {destination}). An instruction is a sentence template whose {object} and {destination} slots are filled
# with referring expressions; each expression carries its meaning (a `Referent`), which the env tests against the
# facts of its scene (`lerobot_mantis.envs.fetch_multi`). The ``id`` set is the only one recorded; ``paraphrase`` (unseen wordings, same simple references) and ``reasoning`` (ID sentences with
# references that need world knowledge, spatial inference from the front camera or exclusion) are evaluation-only.

MULTI_OBJECT_INSTRUCTION_SETS = ("id", "paraphrase", "reasoning")
ALL_INSTRUCTION_SETS = tuple(dict.fromkeys(INSTRUCTION_SETS + MULTI_OBJECT_INSTRUCTION_SETS))
OBJECT_COLOURS = ("red", "blue", "yellow")  # the blocks' colours (object0, object1, object2), or the targets'


@dataclass(frozen=True)
class Referent:
    """What a referring expression means: a test of one scene item's facts.

    ``kind`` is one of ``colour`` (value: a colour name), ``not_colours`` (value: the colours it is not),
    ``image_rank`` (value: 1-based position from the left of the front camera image, negative from the right),
    ``robot_side`` (value: "left" or "right" of the robot itself, i.e. its own left hand) or ``only`` (the single
    item of its kind in the scene).
    """

    kind: str
    value: str | int | tuple[str, ...] | None = None

    def holds(self, facts: dict, count: int) -> bool:
        """Whether an item with `facts` (keys ``colour``, ``image_rank``, ``robot_side``), one of `count`, fits."""
        if self.kind == "colour":
            return facts["colour"] == self.value
        if self.kind == "not_colours":
            return facts["colour"] not in self.value
        if self.kind == "image_rank":
            return facts["image_rank"] == (self.value if self.value > 0 else count + 1 + self.value)
        if self.kind == "robot_side":
            return facts["robot_side"] == self.value
        if self.kind == "only":
            return count == 1
        raise ValueError(f"Unknown referent kind {self.kind!r}.")


Phrase = tuple[str, Referent]


@dataclass(frozen=True)
class MultiObjectInstructions:
    """One instruction set of a multi-object task: every template with every object and destination phrase."""

    templates: tuple[str, ...]
    objects: tuple[Phrase, ...]
    destinations: tuple[Phrase, ...] = ()  # none: the templates name an object only (FetchReachMulti-v0)

    def texts(self) -> list[tuple[str, Referent, Referent | None]]:
        """Every instruction of the set as (text, object referent, destination referent or None)."""
        return [
            (template.format(object=object_text, destination=destination_text), object_ref, destination_ref)
            for template in self.templates
            for object_text, object_ref in self.objects
            for destination_text, destination_ref in self.destinations or ((None, None),)
        ]


def _colour_phrases(*nouns: str) -> tuple[Phrase, ...]:
    """ "the <colour> <noun>" for every block colour and noun."""
    return tuple(
        (f"the {colour} {noun}", Referent("colour", colour)) for noun in nouns for colour in OBJECT_COLOURS
    )


def _reasoning_phrases(noun: str) -> tuple[Phrase, ...]:
    """References to one of three coloured `noun`s by knowledge (what colour things are), spatial inference in the
    front image, and exclusion."""
    return (
        (f"the {noun} the colour of the sky", Referent("colour", "blue")),
        (f"the {noun} the colour of the sea", Referent("colour", "blue")),
        (f"the {noun} the colour of a ripe tomato", Referent("colour", "red")),
        (f"the {noun} the colour of a fire engine", Referent("colour", "red")),
        (f"the {noun} the colour of a banana", Referent("colour", "yellow")),
        (f"the {noun} the colour of a lemon", Referent("colour", "yellow")),
        (f"the leftmost {noun}", Referent("image_rank", 1)),
        (f"the second {noun} from the left", Referent("image_rank", 2)),
        (f"the rightmost {noun}", Referent("image_rank", -1)),
        (f"the {noun} that is neither red nor blue", Referent("not_colours", ("red", "blue"))),
        (f"the {noun} that is neither red nor yellow", Referent("not_colours", ("red", "yellow"))),
        (f"the {noun} that is neither blue nor yellow", Referent("not_colours", ("blue", "yellow"))),
    )


REASONING_OBJECTS = _reasoning_phrases("block")
PUSH_TEMPLATES_ID = (
    "push {object} to {destination}",
    "slide {object} onto {destination}",
    "move {object} onto {destination}",
    "push {object} onto {destination}",
)
ZONE_TEMPLATES_ID = (
    "put {object} in {destination}",
    "place {object} in {destination}",
    "pick up {object} and put it in {destination}",
    "move {object} into {destination}",
)
PUSH_TARGET_ID: tuple[Phrase, ...] = (
    ("the target", Referent("only")),
    ("the black target", Referent("only")),
)
# FetchReach-v4's ID sentences, naming one of three coloured targets (the instruction has no destination).
REACH_TEMPLATES_ID = (
    "move the gripper to {object}",
    "reach for {object}",
    "bring the end effector to {object}",
    "touch {object} with the gripper",
)
# "left" and "right" in ID and paraphrase instructions are as seen in the front camera image (the viewer's side).
ZONES_ID: tuple[Phrase, ...] = (
    ("the left zone", Referent("image_rank", 1)),
    ("the right zone", Referent("image_rank", -1)),
)

MULTI_OBJECT_INSTRUCTIONS: dict[str, dict[str, MultiObjectInstructions]] = {
    "FetchPushMulti-v0": {
        "id": MultiObjectInstructions(PUSH_TEMPLATES_ID, _colour_phrases("block", "cube"), PUSH_TARGET_ID),
        "paraphrase": MultiObjectInstructions(
            (
                "shove {object} over to {destination}",
                "nudge {object} until it sits on {destination}",
                "could you get {object} onto {destination}?",
            ),
            _colour_phrases("box", "one"),
            (("the marker", Referent("only")), ("the dark circle", Referent("only"))),
        ),
        "reasoning": MultiObjectInstructions(PUSH_TEMPLATES_ID, REASONING_OBJECTS, PUSH_TARGET_ID[:1]),
    },
    "FetchPickPlaceZones-v0": {
        "id": MultiObjectInstructions(ZONE_TEMPLATES_ID, _colour_phrases("block", "cube"), ZONES_ID),
        "paraphrase": MultiObjectInstructions(
            (
                "grab {object} and drop it in {destination}",
                "carry {object} over to {destination}",
                "could you set {object} down in {destination}?",
            ),
            _colour_phrases("box", "one"),
            (
                ("the square on the left", Referent("image_rank", 1)),
                ("the square on the right", Referent("image_rank", -1)),
                ("the pad on the left", Referent("image_rank", 1)),
                ("the pad on the right", Referent("image_rank", -1)),
            ),
        ),
        "reasoning": MultiObjectInstructions(
            ZONE_TEMPLATES_ID,
            REASONING_OBJECTS,
            (
                ("the zone on the side of the robot's left hand", Referent("robot_side", "left")),
                ("the zone on the side of the robot's right hand", Referent("robot_side", "right")),
                ("the zone to the robot's left", Referent("robot_side", "left")),
                ("the zone to the robot's right", Referent("robot_side", "right")),
            ),
        ),
    },
    "FetchReachMulti-v0": {
        "id": MultiObjectInstructions(REACH_TEMPLATES_ID, _colour_phrases("target", "dot")),
        "paraphrase": MultiObjectInstructions(
            (
                "place the gripper tip on {object}",
                "go to where {object} is",
                "could you put the fingers on {object}?",
                "steer the hand over to {object}",
            ),
            _colour_phrases("sphere", "ball"),
        ),
        "reasoning": MultiObjectInstructions(REACH_TEMPLATES_ID, _reasoning_phrases("target")),
    },
}


def instruction_sets_for(task: str) -> tuple[str, ...]:
    """The instruction sets `task` has: ``id``/``heldout`` for single-object tasks, ID and two OOD sets else."""
    return MULTI_OBJECT_INSTRUCTION_SETS if task in MULTI_OBJECT_INSTRUCTIONS else INSTRUCTION_SETS


def multi_object_instruction_table() -> str:
    """The markdown table of every multi-object instruction set (embedded in docs/environments.md)."""
    lines = [
        "| Task | Set | Sentence templates | Object phrases | Destination phrases |",
        "|---|---|---|---|---|",
    ]
    for task, sets in MULTI_OBJECT_INSTRUCTIONS.items():
        for name, instructions in sets.items():
            cells = [
                "<br>".join(f"`{template}`" for template in instructions.templates),
                "<br>".join(f"{text} ({_describe(ref)})" for text, ref in instructions.objects),
                "<br>".join(f"{text} ({_describe(ref)})" for text, ref in instructions.destinations) or "–",
            ]
            lines.append(f"| `{task}` | {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _describe(referent: Referent) -> str:
    """Short meaning of a referent for the table."""
    if referent.kind == "image_rank":
        position = {1: "1st", 2: "2nd", 3: "3rd"}[abs(referent.value)]
        return f"{position} from the {'left' if referent.value > 0 else 'right'} in the image"
    if referent.kind == "not_colours":
        return "not " + "/".join(referent.value)
    if referent.kind == "only":
        return "the only one"
    return f"{referent.kind.replace('_', ' ')} = {referent.value}"
