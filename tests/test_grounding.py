"""The grounding set generated from the simulator and the tiny backbone's pretraining on it."""

import json

import numpy as np
import pytest
import torch
from policy_fixtures import tiny_config
from safetensors.torch import load_file

from lerobot_mantis.datagen.grounding_qa import (
    HELDOUT_SEED_START,
    TABLE_ORIGIN,
    coordinates_text,
    generate_grounding_qa,
    parse_coordinates,
)
from lerobot_mantis.language.conversations import ConversationDataset
from lerobot_mantis.modeling_mantis import MantisPolicy
from lerobot_mantis.tools.pretrain_vlm import pretrain_vlm


@pytest.fixture(scope="module")
def grounding_set(tmp_path_factory):
    root = tmp_path_factory.mktemp("grounding") / "set"
    generate_grounding_qa(root, 2, 1, 1, 2, ("FetchPickAndPlace-v4",), progress=False)
    return root


def test_metric_answers_are_the_simulator_positions(grounding_set):
    summary = json.loads((grounding_set / "grounding.json").read_text())
    assert summary["train_seeds"] == [0, 1] and summary["heldout_seeds"] == [HELDOUT_SEED_START] * 2
    train = ConversationDataset(grounding_set / "train")
    assert len(train) == 4  # one multi-turn conversation per pose
    for messages, _, meta in train.items:
        answers = dict(zip(meta["kinds"], (m["content"] for m in messages[1::2]), strict=True))
        positions = meta["positions"]
        assert answers["gripper_position"] == coordinates_text(np.rint(positions["gripper"]))
        if "block_position" in answers:
            assert answers["block_position"] == coordinates_text(np.rint(positions["block"][:2]))
            offset = np.array(positions["block"]) - np.array(positions["gripper"])
            assert np.abs(parse_coordinates(answers["block_from_gripper"]) - offset).max() <= 1.0
    heldout = ConversationDataset(grounding_set / "heldout")
    for messages, _, meta in heldout.items:
        assert len(messages) == 2 and ("choices" in meta) != ("truth" in meta)
        if "choices" in meta:
            assert messages[1]["content"] in meta["choices"]
        else:
            assert parse_coordinates(messages[1]["content"]).tolist() == meta["truth"]
    assert np.allclose(TABLE_ORIGIN[:2], [1.3419, 0.7491])  # the centre of Fetch's block range


def test_coordinates_round_trip_and_bad_answers_are_rejected():
    assert parse_coordinates(coordinates_text(np.array([12, -3, 0]))).tolist() == [12, -3, 0]
    for text in ("", "x", "x 12 y", "left", "x twelve y 3", "a 1 b 2"):
        assert parse_coordinates(text) is None


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        ({"train_seeds": HELDOUT_SEED_START + 1}, "below the held-out seeds"),
        ({"heldout_seeds": 101}, "evaluation"),
    ],
)
def test_grounding_layouts_never_come_from_the_evaluation_seeds(tmp_path, arguments, message):
    with pytest.raises(ValueError, match=message):
        generate_grounding_qa(tmp_path / "set", **arguments, progress=False)
    assert not (tmp_path / "set").exists()


def test_pretraining_loss_falls_and_the_result_loads_through_from_pretrained(grounding_set, tmp_path):
    report = pretrain_vlm(
        [grounding_set],
        tmp_path / "vlm",
        steps=20,
        batch_size=4,
        lr=3e-3,
        warmup_steps=2,
        evaluate=False,
        progress=False,
    )
    losses = report["losses"]
    assert np.mean(losses[-5:]) < 0.7 * np.mean(losses[:5]), losses
    for name in (
        "config.json",
        "model.safetensors",
        "tokenizer.json",
        "processor_config.json",
        "loss_curve.png",
    ):
        assert (tmp_path / "vlm" / name).is_file(), name
    assert not (tmp_path / "vlm" / "resume.pt").exists()
    config = tiny_config(
        vlm_name=str(tmp_path / "vlm"), processor_name=str(tmp_path / "vlm"), vlm_config=None
    )
    policy = MantisPolicy(config)
    saved = load_file(tmp_path / "vlm" / "model.safetensors")
    embedding = policy.backbone.vlm.get_input_embeddings().weight
    assert config.base_vocab_size == report["vocab_size"] < embedding.shape[0]  # Mantis tokens appended after
    assert torch.equal(embedding[: report["vocab_size"]], saved["model.embed_tokens.weight"])


def test_pretraining_is_reproducible_from_its_seed_with_or_without_its_learning_curve(
    grounding_set, tmp_path
):
    weights, reports = [], []
    for run, curve_every in (("a", 0), ("b", 2)):
        report = pretrain_vlm(
            [grounding_set],
            tmp_path / run,
            steps=4,
            batch_size=2,
            curve_every=curve_every,
            evaluate=False,
            progress=False,
        )
        weights.append(load_file(tmp_path / run / "model.safetensors"))
        reports.append(report)
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])
    assert reports[0]["curve"] == [] and [point["step"] for point in reports[1]["curve"]] == [2, 4]
    assert 0 <= reports[1]["curve"][-1]["choice_accuracy"] <= 1
    assert (tmp_path / "b" / "heldout_curve.png").is_file() and not (
        tmp_path / "a" / "heldout_curve.png"
    ).exists()
