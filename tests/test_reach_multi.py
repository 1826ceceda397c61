"""FetchReachMulti-v0: three coloured targets, the instruction names one; success, wrong target, expert, CLIs."""

import json

import draccus
import gymnasium as gym
import numpy as np
import pytest
from lerobot.configs.eval import EvalPipelineConfig
from lerobot.datasets import LeRobotDataset
from lerobot_eval_rollout import ExpertOnGroundTruth, eval_rollout
from PIL import Image
from rendered_colours import colour_columns

from lerobot_mantis.datagen.multi_object_qa import BLOCK_NOUNS, RANK_WORDS
from lerobot_mantis.datagen.record import record_dataset
from lerobot_mantis.datagen.scene_frames import ALL_TASKS
from lerobot_mantis.datagen.scene_qa import generate_scene_qa
from lerobot_mantis.envs import (
    MULTI_OBJECT_TASKS,
    STATE_DIMS,
    FetchEnv,
    FetchPixelObservation,
    make_fetch_env,
)
from lerobot_mantis.envs.experts import expert_success_rate, make_expert
from lerobot_mantis.envs.instructions import (
    MULTI_OBJECT_INSTRUCTION_SETS,
    MULTI_OBJECT_INSTRUCTIONS,
    OBJECT_COLOURS,
)
from lerobot_mantis.model.shipped import SHIPPED_DIR
from lerobot_mantis.tools.mantis_eval import step_flags
from lerobot_mantis.tools.pretrain_dcae import DCAE_TASKS

TASK = "FetchReachMulti-v0"
SEEDS = range(1000, 1020)


# Pixel masks of the target colours in the rendered front view (the robot's blue is much greener than the targets').
@pytest.fixture(scope="module")
def state_env():
    """The state-only (unrendered) env, as gym.make gives it."""
    env = gym.make(TASK, disable_env_checker=True)
    yield env
    env.close()


def _texts(instruction_set: str) -> set[str]:
    return {text for text, _, _ in MULTI_OBJECT_INSTRUCTIONS[TASK][instruction_set].texts()}


def _target(env: gym.Env, name: str) -> np.ndarray:
    return env.unwrapped.data.site(name).xpos.copy()


def _grip(env: gym.Env) -> np.ndarray:
    return env.unwrapped.data.site("robot0:grip").xpos.copy()


def test_registered_with_its_state_and_instruction_sets():
    assert TASK in MULTI_OBJECT_TASKS and STATE_DIMS[TASK] == 10 + 3 * 3
    cfg = draccus.parse(
        EvalPipelineConfig, args=["--env.type=fetch", f"--env.task={TASK}", "--env.instruction_set=reasoning"]
    )
    assert cfg.env.gym_id == f"lerobot_mantis/{TASK}" and cfg.env.features["agent_pos"].shape == (19,)
    with pytest.raises(ValueError, match="use one of \\('id', 'paraphrase', 'reasoning'\\)"):
        FetchEnv(task=TASK, instruction_set="heldout")
    texts = {name: _texts(name) for name in MULTI_OBJECT_INSTRUCTION_SETS}
    assert texts["id"] >= {"move the gripper to the red target", "reach for the blue dot"}
    assert "touch the target the colour of a lemon with the gripper" in texts["reasoning"]


def test_reset_lays_out_three_separated_targets_and_names_one(state_env):
    env = state_env.unwrapped
    layouts, named = set(), set()
    for seed in SEEDS:
        raw, _ = state_env.reset(seed=seed)
        targets = np.array([_target(state_env, name) for name in env.object_names])
        assert raw["observation"].shape == (19,)
        np.testing.assert_allclose(raw["observation"][10:].reshape(3, 3), targets)
        np.testing.assert_allclose(raw["achieved_goal"], _grip(state_env))
        # The expert's goal is the named target; the state lists every target, so it does not tell which.
        np.testing.assert_allclose(raw["desired_goal"], _target(state_env, env.instruction.object))
        assert env.instruction.destination is None
        gaps = np.linalg.norm(targets[:, None] - targets[None], axis=-1)[np.triu_indices(3, k=1)]
        assert gaps.min() >= 0.1
        assert np.linalg.norm(targets - env.initial_gripper_xpos, axis=1).min() >= 0.1
        assert (
            np.abs(targets - env.initial_gripper_xpos) <= env.target_range
        ).all()  # FetchReach's goal range
        assert targets[:, 2].min() > 0.4 + env.target_radius  # above the table top
        layouts.add(tuple(targets.ravel().round(3)))
        named.add(env.instruction.object)
    assert len(layouts) == len(SEEDS) and named == set(env.object_names)
    state_env.reset(seed=SEEDS[0])
    first = env.instruction
    state_env.reset(seed=SEEDS[0])
    assert env.instruction == first


@pytest.mark.parametrize("instruction_set", MULTI_OBJECT_INSTRUCTION_SETS)
def test_every_instruction_resolves_to_its_named_target(instruction_set):
    env = gym.make(TASK, instruction_set=instruction_set, disable_env_checker=True)
    unwrapped = env.unwrapped
    covered = set()
    try:
        for seed in range(5):
            raw, _ = env.reset(seed=seed)
            assert unwrapped.instruction.text in _texts(instruction_set)
            instructions = unwrapped.instructions(instruction_set)
            assert {i.object for i in instructions} == set(unwrapped.object_names)  # any target can be named
            for instruction in instructions:
                assert unwrapped.resolve(instruction.text) == (instruction.object, None), instruction
            target, _ = unwrapped.resolve(unwrapped.instruction.text)
            np.testing.assert_allclose(raw["desired_goal"], _target(env, target))
            covered |= {i.text for i in instructions}
        assert covered == _texts(instruction_set)
        with pytest.raises(ValueError, match="is not an instruction"):
            unwrapped.resolve("reach for the green target")
    finally:
        env.close()


def test_success_only_at_the_named_target_and_a_wrong_target_is_caught(state_env):
    env = state_env.unwrapped
    expert = make_expert(TASK)
    for seed in range(3):
        raw, _ = state_env.reset(seed=seed)
        expert.reset()
        for _ in range(15):
            raw, _, _, _, info = state_env.step(expert(raw))
        assert np.linalg.norm(_grip(state_env) - _target(state_env, env.instruction.object)) < 0.05
        assert info["is_success"] == 1.0 and not info["wrong_object"] and "wrong_destination" not in info

        # The expert sent to another target: wrong, and reaching the named one afterwards does not undo it.
        raw, _ = state_env.reset(seed=seed)
        wrong = next(name for name in env.object_names if name != env.instruction.object)
        flags = []
        for goal in (wrong, env.instruction.object):
            for _ in range(15):
                raw, _, _, _, info = state_env.step(expert({**raw, "desired_goal": _target(state_env, goal)}))
                flags.append((info["is_success"], info["wrong_object"]))
            assert np.linalg.norm(_grip(state_env) - _target(state_env, goal)) < 0.05
        assert flags[14] == (0.0, True) and flags[-1] == (0.0, True)
        assert not any(success for success, _ in flags)


def test_expert_reaches_the_named_target():
    assert expert_success_rate(TASK, SEEDS) >= 0.95


def test_colours_and_left_to_right_order_match_the_rendered_front_view():
    env = make_fetch_env(TASK)
    unwrapped = env.env.unwrapped

    def named(phrase: str) -> str:
        return unwrapped.resolve(f"reach for {phrase}")[0]

    try:
        for seed in range(4):
            observation, _ = env.reset(seed=seed)
            columns = colour_columns(observation["pixels"]["front"], "target", seed)
            left_to_right = [named(f"the {colour} target") for colour in sorted(columns, key=columns.get)]
            assert [
                named("the leftmost target"),
                named("the second target from the left"),
                named("the rightmost target"),
            ] == left_to_right
            assert named("the target the colour of the sky") == named("the blue target")
            assert named("the target that is neither red nor blue") == named("the yellow target")
    finally:
        env.close()


def test_pixel_env_gives_front_and_wrist_frames_and_the_instruction():
    env = gym.make(f"lerobot_mantis/{TASK}", instruction_set="paraphrase", disable_env_checker=True)
    try:
        assert isinstance(env, FetchPixelObservation)
        observation, _ = env.reset(seed=3)
        assert env.observation_space.contains(observation)
        assert observation["pixels"]["front"].shape == (128, 128, 3)
        assert observation["pixels"]["wrist"].shape == (64, 64, 3)
        assert observation["agent_pos"].shape == (STATE_DIMS[TASK],)
        np.testing.assert_allclose(
            observation["agent_pos"], env.last_raw_observation["observation"], rtol=1e-6
        )
        assert env.task_description == env.unwrapped.instruction.text
        assert env.task_description in _texts("paraphrase")
        _, _, _, _, info = env.step(np.zeros(4, dtype=np.float32))
        assert (
            info["is_success"] == 0.0 and not info["wrong_object"]
        )  # the targets start away from the gripper
    finally:
        env.close()


@pytest.mark.slow
def test_record_keeps_id_instructions_and_the_target_state(tmp_path):
    summary = record_dataset(TASK, episodes=2, root=tmp_path / "reach", seed=0, progress=False)
    dataset = LeRobotDataset(summary["repo_id"], root=tmp_path / "reach")
    assert summary["episodes_kept"] == dataset.num_episodes == 2
    assert tuple(dataset.meta.features["observation.state"]["shape"]) == (STATE_DIMS[TASK],)
    assert {dataset[0]["task"], dataset[dataset.num_frames - 1]["task"]} <= _texts("id")
    with pytest.raises(ValueError, match="records its 'id' instructions only"):
        record_dataset(TASK, episodes=1, root=tmp_path / "ood", instruction_set="reasoning")


def test_scene_qa_asks_about_the_targets(tmp_path):
    root = tmp_path / "qa"
    generate_scene_qa(root, scenes=3, seed=1, task=TASK, progress=False)
    items = json.loads((root / "json_files" / "scene_qa.json").read_text())
    assert {item["kind"] for item in items} == {"rank", "pair_side", "exclusion", "knowledge"}
    unseen = [text for name in ("paraphrase", "reasoning") for text in _texts(name)]
    unseen += [text for text, _ in MULTI_OBJECT_INSTRUCTIONS[TASK]["reasoning"].objects]
    for item in items:
        question = item["messages"][0]["content"]
        assert not any(noun in question.split() for noun in BLOCK_NOUNS), question  # there are no blocks
        assert not any(text in question for text in unseen)
    for scene in range(3):
        columns = colour_columns(
            Image.open(root / "images" / "scene_qa" / f"{scene:06d}_front.png"), "target", scene
        )
        ranks = [item for item in items if item["scene"] == scene and item["kind"] == "rank"]
        assert [item["messages"][-1]["content"] for item in ranks] == sorted(OBJECT_COLOURS, key=columns.get)
        assert all(w in i["messages"][0]["content"] for i, w in zip(ranks, RANK_WORDS.values(), strict=True))


def test_the_shipped_dcae_task_list_stays_pinned():
    shipped = json.loads((SHIPPED_DIR / "fetch-dcae-f8c32" / "pretraining.json").read_text())["tasks"]
    assert list(DCAE_TASKS) == shipped and TASK in ALL_TASKS and TASK not in DCAE_TASKS


@pytest.mark.slow
def test_lerobot_eval_rollout_reads_instruction_success_and_the_wrong_object_flag():
    cfg = FetchEnv(task=TASK, instruction_set="reasoning")
    vec_env = cfg.create_envs(2)["fetch"][0]
    vec_env.reset(seed=[1000, 1001])
    _, _, _, _, info = vec_env.step(np.zeros((2, 4), dtype=np.float32))
    flags = step_flags(info, vec_env.num_envs)  # what mantis-eval records per episode
    assert set(flags) == {"wrong_object"} and flags["wrong_object"].tolist() == [False, False]
    policy = ExpertOnGroundTruth(vec_env, cfg.task)
    data = eval_rollout(cfg, vec_env, policy, seeds=[1000, 1001])
    assert data["success"].any(dim=1).all()
    assert set(policy.tasks_seen[0]) <= _texts("reasoning")
