"""Language supervision: the conversation loader, answer-only labels and loss, the stage-3 mix, scene QA."""

import json

import numpy as np
import pytest
import torch
from PIL import Image
from policy_fixtures import SPREADS, tiny_config, train_batch

from lerobot_mantis.datagen.scene_qa import (
    MIN_VISIBLE_PIXELS,
    QUESTIONS,
    SceneFacts,
    generate_scene_qa,
    scene_questions,
)
from lerobot_mantis.language.conversations import IGNORE_INDEX, ConversationDataset, assistant_labels
from lerobot_mantis.model.backbone import MantisBackbone
from lerobot_mantis.modeling_mantis import MantisPolicy

pytest_plugins = ("language_fixtures",)  # conversation_data, scene_qa_data


@pytest.fixture(scope="module")
def backbone() -> MantisBackbone:
    torch.manual_seed(0)
    return MantisBackbone(tiny_config())


# ------------------------------------------------------------------------------------------------- loader


def test_loader_reads_the_official_layout(conversation_data):
    dataset = ConversationDataset(conversation_data)
    assert len(dataset) == 3
    first = dataset[0]
    assert first.messages[0] == {
        "role": "user",
        "content": [{"type": "image"}, {"type": "text", "text": "\n"}, {"type": "image"}]
        + [{"type": "text", "text": "\nWhat colour is the block?"}],
    }
    assert [m["content"] for m in first.messages[1:]] == [
        "green",
        [{"type": "text", "text": "Is the gripper open?"}],
        "yes",
    ]
    assert [tuple(image.shape) for image in first.images] == [(3, 48, 48), (3, 32, 32)]
    assert all(
        image.dtype == torch.float32 and 0 <= image.min() <= image.max() <= 1 for image in first.images
    )
    assert first.meta == {"choices": ["yes", "no"]}
    second = dataset[1]
    assert second.messages[1]["content"][-1] == {"type": "image"}  # placeholder at the end of the text
    assert second.messages[0] == {"role": "system", "content": "Answer in one word."}
    assert dataset[2].images == []


def test_loader_reads_a_single_jsonl_file_and_llava_turns(tmp_path, raw_conversations, image_writer):
    image_writer(tmp_path / "pictures", [("a.png", 16)])
    item = {
        "conversations": [
            {"from": "human", "value": "<image>\nWhat is this?"},
            {"from": "gpt", "value": "a block"},
        ],
        "image": "pictures/a.png",
    }
    (tmp_path / "data.jsonl").write_text(json.dumps(item) + "\n" + json.dumps(raw_conversations[2]) + "\n")
    dataset = ConversationDataset(tmp_path / "data.jsonl")
    assert len(dataset) == 2
    assert [m["role"] for m in dataset[0].messages] == ["user", "assistant"]
    assert len(dataset[0].images) == 1 and dataset[0].messages[1]["content"] == "a block"


@pytest.mark.parametrize(
    ("change", "error", "message"),
    [
        (lambda item: item["images"].pop(), ValueError, "2 '<image>' placeholders but 1 images"),
        (lambda item: item["images"].__setitem__(0, "nope.png"), FileNotFoundError, "missing image files"),
        (lambda item: item["messages"][1].update(content=" "), None, None),  # one non-empty answer is enough
        (
            lambda item: [m.update(content="") for m in item["messages"][1::2]],
            ValueError,
            "no non-empty assistant",
        ),
        (lambda item: item["messages"][1].update(content="<image>"), ValueError, "only appear in user turns"),
        (lambda item: item["messages"][0].update(role="human"), ValueError, "role in"),
    ],
)
def test_loader_rejects_bad_items(tmp_path, raw_conversations, image_writer, change, error, message):
    item = raw_conversations[0]
    change(item)
    (tmp_path / "json_files").mkdir()
    (tmp_path / "json_files" / "chat.json").write_text(json.dumps([item]))
    image_writer(tmp_path / "images" / "chat", [("front.png", 16), ("wrist.png", 16)])
    if error is None:
        assert len(ConversationDataset(tmp_path)) == 1
    else:
        with pytest.raises(error, match=message):
            ConversationDataset(tmp_path)


def test_sample_draws_uniformly_with_replacement(conversation_data):
    dataset = ConversationDataset(conversation_data)
    batch = dataset.sample(300, generator=torch.Generator().manual_seed(0))
    counts = np.bincount([len(c.images) for c in batch], minlength=3)  # 2, 1 and 0 images identify the items
    assert len(batch) == 300 and all(70 <= n <= 130 for n in counts)
    again = dataset.sample(300, generator=torch.Generator().manual_seed(0))
    assert [len(c.images) for c in again] == [len(c.images) for c in batch]


# ------------------------------------------------------------------------------------------------- labels and loss


def test_assistant_labels_cover_each_answer_its_end_and_newline():
    header, end, newline = [7, 8], 9, 10
    ids = torch.tensor([1, 7, 8, 3, 4, 9, 10, 2, 5, 9, 10, 7, 8, 6, 9, 10, 7, 8, 11])
    expected = (
        [-100] * 3 + [3, 4, 9, 10] + [-100] * 6 + [6, 9, 10] + [-100, -100, 11]
    )  # the last one is cut off
    assert assistant_labels(ids, header, end, newline).tolist() == expected


def test_packed_labels_are_exactly_the_answers(backbone, conversation_data):
    dataset = ConversationDataset(conversation_data)
    inputs = backbone.pack_conversations([dataset[i] for i in range(3)])
    tokenizer = backbone.processor.tokenizer
    decoded = [
        tokenizer.decode(ids[labels != IGNORE_INDEX])
        for ids, labels in zip(inputs["input_ids"], inputs["labels"], strict=True)
    ]
    assert decoded == ["green<|im_end|>\nyes<|im_end|>\n", "left<|im_end|>\n", "one<|im_end|>\n"]
    supervised = inputs["labels"] != IGNORE_INDEX
    assert torch.equal(inputs["labels"][supervised], inputs["input_ids"][supervised])
    assert not (supervised & (inputs["attention_mask"] == 0)).any()
    assert (inputs["attention_mask"][:, -1] == 1).all()  # left padding
    assert inputs["image_grid_thw"].shape[0] == 3  # 2 + 1 images, the text-only one adds none


def test_language_loss_ignores_every_non_answer_token(backbone, conversation_data):
    dataset = ConversationDataset(conversation_data)
    conversations = [dataset[i] for i in range(3)]
    captured = {}

    def keep_logits(module, args, output):
        output.retain_grad()
        captured["logits"] = output

    handle = backbone.vlm.lm_head.register_forward_hook(keep_logits)
    try:
        loss = backbone.language_loss(conversations)
        loss.backward()
    finally:
        handle.remove()
        backbone.zero_grad()
    labels = backbone.pack_conversations(conversations)["labels"]
    predicts_answer = torch.zeros_like(labels, dtype=torch.bool)
    predicts_answer[:, :-1] = labels[:, 1:] != IGNORE_INDEX  # the logits at t predict token t + 1
    logits = captured["logits"]
    assert torch.equal(logits.grad.abs().sum(-1) > 0, predicts_answer)
    expected = torch.nn.functional.cross_entropy(
        logits[:, :-1][predicts_answer[:, :-1]], labels[:, 1:][predicts_answer[:, :-1]]
    )
    assert loss.item() == pytest.approx(expected.item(), rel=1e-5)


def test_truncation_keeps_images_whole(backbone, conversation_data):
    conversation = ConversationDataset(conversation_data)[0]
    backbone.chat.max_tokens = 5
    try:
        inputs = backbone.pack_conversations([conversation])
    finally:
        backbone.chat.max_tokens = backbone.config.language_max_tokens
    ids = inputs["input_ids"][0]
    vision_end = backbone.vlm.config.vision_end_token_id
    assert ids[-1] == vision_end and (ids == vision_end).sum() == 2  # cut right after the second image
    assert (inputs["labels"] == IGNORE_INDEX).all()
    assert backbone.language_loss([conversation]).item() > 0


# ------------------------------------------------------------------------------------------------- stage 3 mix


def test_stage3_loss_mixes_all_three_parts_with_one_conversation_per_robot_sample(conversation_data):
    torch.manual_seed(0)
    policy = MantisPolicy(tiny_config(training_stage="stage3", language_data_path=str(conversation_data)))
    language_batches = []
    # The robot pass runs vlm.model directly; only the language pass goes through the causal-LM head's forward.
    policy.backbone.vlm.register_forward_pre_hook(
        lambda _, args, kwargs: language_batches.append(kwargs["input_ids"].shape[0]), with_kwargs=True
    )
    loss, parts = policy.forward(train_batch(policy.config, batch_size=3))
    assert set(parts) == {"loss_action", "loss_dvf", "loss_lang", *SPREADS}
    assert all(isinstance(v, float) for v in parts.values())
    expected = parts["loss_action"] + 0.1 * parts["loss_dvf"] + 0.005 * parts["loss_lang"]
    assert loss.item() == pytest.approx(expected, rel=1e-5)
    policy.config.language_batch_size = 5
    policy.forward(train_batch(policy.config, batch_size=3))
    assert language_batches == [3, 5]


def test_language_loss_on_scene_qa_drops_during_stage3_training(scene_qa_data):
    torch.manual_seed(0)
    policy = MantisPolicy(tiny_config(training_stage="stage3", language_data_path=str(scene_qa_data)))
    dataset = ConversationDataset(scene_qa_data)
    held = [dataset[i] for i in range(0, len(dataset), max(1, len(dataset) // 16))]

    def held_loss() -> float:
        with torch.no_grad():
            return policy.backbone.language_loss(held).item()

    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    start = held_loss()
    for step in range(25):
        loss = policy.backbone.language_loss(dataset.sample(8, generator=torch.Generator().manual_seed(step)))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert held_loss() < 0.6 * start


# ------------------------------------------------------------------------------------------------- scene QA


def facts(**overrides) -> SceneFacts:
    values = dict(
        colour="green",
        block_hidden=False,
        block_pixels=40,
        target_pixels=30,
        block_u=60.0,
        target_u=90.0,
        width=128,
        finger_opening=0.1,
    )
    return SceneFacts(**{**values, **overrides})


@pytest.mark.parametrize(
    ("overrides", "expected"),
    [
        ({}, {("colour", "green"), ("count", "one"), ("side", "right"), ("gripper", "yes")}),
        (
            {"target_u": 30.0, "finger_opening": 0.0},
            {("colour", "green"), ("count", "one"), ("side", "left"), ("gripper", "no")},
        ),
        (
            {"target_u": 64.0},
            {("colour", "green"), ("count", "one"), ("gripper", "yes")},
        ),  # too close to tell
        (
            {"target_pixels": 2},
            {("colour", "green"), ("count", "one"), ("gripper", "yes")},
        ),  # target hidden by the arm
        (
            {"block_pixels": MIN_VISIBLE_PIXELS - 1, "finger_opening": 0.05},
            set(),
        ),  # block occluded, gripper half open
        ({"block_hidden": True, "block_pixels": 0}, {("count", "zero"), ("gripper", "yes")}),
    ],
)
def test_scene_questions_are_asked_only_when_unambiguous(overrides, expected):
    assert set(scene_questions(facts(**overrides))) == expected


def test_scene_qa_set_is_readable_and_answers_match_the_frames(scene_qa_data):
    items = json.loads((scene_qa_data / "json_files" / "scene_qa.json").read_text())
    dataset = ConversationDataset(scene_qa_data)
    assert len(dataset) == len(items) > 16
    assert {item["kind"] for item in items} == set(QUESTIONS)
    for item in items:
        assert item["messages"][-1]["content"] in item["choices"] == list(QUESTIONS[item["kind"]][1])
        assert len(item["images"]) == 2
    # Independent check on the pixels for yellow blocks (no other yellow in the scene): the block is visible, and
    # the side answer agrees with the red target's and the yellow block's centroids.
    colours = {item["scene"]: item["messages"][-1]["content"] for item in items if item["kind"] == "colour"}
    checked = 0
    for item in items:
        if colours.get(item["scene"]) != "yellow":
            continue
        front = np.asarray(Image.open(scene_qa_data / "images" / "scene_qa" / item["images"][0])).astype(int)
        r, g, b = front[..., 0], front[..., 1], front[..., 2]
        yellow = np.argwhere((r > 120) & (g > 100) & (b < 60) & (abs(r - g) < 60))
        assert len(yellow) > 0
        if item["kind"] == "side":
            red = np.argwhere((r > 120) & (g < 50) & (b < 50))
            side = "left" if red[:, 1].mean() < yellow[:, 1].mean() else "right"
            assert side == item["messages"][-1]["content"]
            checked += 1
    assert checked > 0


def test_scene_qa_generation_is_deterministic_and_refuses_existing_roots(tmp_path):
    first = generate_scene_qa(tmp_path / "a", scenes=3, seed=5, progress=False)
    second = generate_scene_qa(tmp_path / "b", scenes=3, seed=5, progress=False)
    assert first["answers"] == second["answers"]
    for sub in (
        "json_files/scene_qa.json",
        "images/scene_qa/000002_front.png",
        "images/scene_qa/000002_wrist.png",
    ):
        assert (tmp_path / "a" / sub).read_bytes() == (tmp_path / "b" / sub).read_bytes()
    with pytest.raises(FileExistsError):
        generate_scene_qa(tmp_path / "a", scenes=1)


@pytest.mark.parametrize("task", ["FetchPickPlaceZones-v0", "FetchPushMulti-v0"])
def test_multi_object_scene_qa_answers_match_the_frames(tmp_path, task):
    from lerobot_mantis.datagen.multi_object_qa import RANK_WORDS
    from lerobot_mantis.envs.instructions import MULTI_OBJECT_INSTRUCTIONS, OBJECT_COLOURS

    root = tmp_path / "set"
    generate_scene_qa(root, scenes=4, seed=1, task=task, progress=False)
    items = json.loads((root / "json_files" / "scene_qa.json").read_text())
    assert len(ConversationDataset(root)) == len(items)
    expected_kinds = {"rank", "pair_side", "exclusion", "knowledge"} | (
        {"zone_side"} if "Zones" in task else set()
    )
    assert {item["kind"] for item in items} == expected_kinds
    # The blocks' order along the image from their pixels (rows below the arm's blue shoulder), independently of the
    # simulator facts the answers come from.
    masks = {
        "red": lambda r, g, b: (r > 120) & (g < 60) & (b < 60),
        "blue": lambda r, g, b: (b > 120) & (r < 60) & (g < 110),
        "yellow": lambda r, g, b: (r > 120) & (g > 100) & (b < 60),
    }
    for scene in range(4):
        scene_items = [item for item in items if item["scene"] == scene]
        front = np.asarray(Image.open(root / "images" / "scene_qa" / f"{scene:06d}_front.png")).astype(int)
        lower = front[int(0.45 * front.shape[0]) :]
        centres = {c: np.argwhere(masks[c](*np.moveaxis(lower, -1, 0)))[:, 1].mean() for c in OBJECT_COLOURS}
        in_image_order = sorted(OBJECT_COLOURS, key=centres.get)
        ranks = [item for item in scene_items if item["kind"] == "rank"]
        assert [item["messages"][-1]["content"] for item in ranks] == in_image_order
        assert [
            words in item["messages"][0]["content"]
            for item, words in zip(ranks, RANK_WORDS.values(), strict=True)
        ] == [True] * 3
        for item in scene_items:
            question, answer = item["messages"][0]["content"], item["messages"][-1]["content"]
            assert answer in item["choices"]
            if item["kind"] == "pair_side":
                first, second = sorted((c for c in OBJECT_COLOURS if c in question), key=question.index)
                assert answer == ("left" if centres[first] < centres[second] else "right")
            if (
                item["kind"] == "zone_side"
            ):  # the front camera faces the robot: its left is the picture's right
                assert answer == ("right" if "robot's left" in question else "left")
    # No sentence or reference of the unseen sets is asked about: only the concepts they lean on.
    unseen = MULTI_OBJECT_INSTRUCTIONS[task]["reasoning"]
    references = [text for text, _ in unseen.objects + unseen.destinations]
    sentences = [
        text
        for name in ("paraphrase", "reasoning")
        for text, *_ in MULTI_OBJECT_INSTRUCTIONS[task][name].texts()
    ]
    for item in items:
        question = item["messages"][0]["content"]
        assert not any(text in question for text in references + sentences)
