"""Language data sets for the tests: a hand-written one in the official layout and a small generated scene-QA set."""

import copy
import json

import numpy as np
import pytest
from PIL import Image

CONVERSATIONS = [
    {
        "messages": [
            {"role": "user", "content": "<image>\n<image>\nWhat colour is the block?"},
            {"role": "assistant", "content": "green"},
            {"role": "user", "content": "Is the gripper open?"},
            {"role": "assistant", "content": "yes"},
        ],
        "images": ["front.png", "wrist.png"],
        "choices": ["yes", "no"],
    },
    {
        "messages": [
            {"role": "system", "content": "Answer in one word."},
            {"role": "user", "content": "Which side is the target on? <image>"},
            {"role": "assistant", "content": "left"},
        ],
        "images": ["front.png"],
    },
    {
        "messages": [
            {"role": "user", "content": "How many objects are there?"},
            {"role": "assistant", "content": "one"},
        ]
    },
]


def write_images(folder, names_and_sizes):
    """Random RGB PNGs of the given names and square sizes in `folder`."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for name, size in names_and_sizes:
        Image.fromarray(rng.integers(0, 256, (size, size, 3), dtype=np.uint8)).save(folder / name)


@pytest.fixture
def raw_conversations() -> list[dict]:
    """A fresh copy of CONVERSATIONS, to edit."""
    return copy.deepcopy(CONVERSATIONS)


@pytest.fixture
def image_writer():
    return write_images


@pytest.fixture(scope="session")
def conversation_data(tmp_path_factory):
    """Three conversations (two-image multi-turn, one-image with a system turn, text only), official layout."""
    root = tmp_path_factory.mktemp("conversations")
    (root / "json_files").mkdir()
    (root / "json_files" / "chat.json").write_text(json.dumps(CONVERSATIONS))
    write_images(root / "images" / "chat", [("front.png", 48), ("wrist.png", 32)])
    return root


@pytest.fixture(scope="session")
def scene_qa_data(tmp_path_factory):
    """A scene-QA set of 16 random FetchPickAndPlace scenes."""
    from lerobot_mantis.datagen.scene_qa import generate_scene_qa

    root = tmp_path_factory.mktemp("scene_qa") / "set"
    generate_scene_qa(root, scenes=16, seed=0, progress=False)
    return root
