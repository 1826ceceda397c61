"""Multi-object Fetch tasks: instructed ground truth, instruction sets, success / wrong-object, experts, CLIs."""

from pathlib import Path

import draccus
import gymnasium as gym
import mujoco
import numpy as np
import pytest
from lerobot.configs.eval import EvalPipelineConfig
from lerobot.datasets import LeRobotDataset
from lerobot_eval_rollout import ExpertOnGroundTruth, eval_rollout
from rendered_colours import colour_columns

from lerobot_mantis.datagen.record import main as record_main
from lerobot_mantis.datagen.record import record_dataset
from lerobot_mantis.envs import STATE_DIMS, FetchEnv, make_fetch_env
from lerobot_mantis.envs.experts import expert_success_rate, make_expert
from lerobot_mantis.envs.fetch_multi import block_positions, destination_positions
from lerobot_mantis.envs.instructions import (
    MULTI_OBJECT_INSTRUCTION_SETS,
    MULTI_OBJECT_INSTRUCTIONS,
    multi_object_instruction_table,
)

# The block tasks; FetchReachMulti-v0 has its own tests (test_reach_multi.py).
BLOCK_TASKS = PUSH, ZONES = "FetchPushMulti-v0", "FetchPickPlaceZones-v0"
ENVIRONMENTS_DOC = Path(__file__).parents[1] / "docs" / "environments.md"
SEEDS = range(1000, 1020)


# Pixel masks of the block colours in the rendered front view (the robot's blue is much greener than the block's).
@pytest.fixture(scope="module", params=BLOCK_TASKS)
def state_env(request):
    """A state-only (unrendered) multi-object env, as gym.make gives it."""
    env = gym.make(request.param, disable_env_checker=True)
    yield env
    env.close()


def _set_block(env: gym.Env, name: str, xy: np.ndarray) -> None:
    """Teleport block `name` to `xy` on the table (test set-up through MuJoCo itself)."""
    model, data = env.unwrapped.model, env.unwrapped.data
    data.joint(f"{name}:joint").qpos[:2] = xy
    data.joint(f"{name}:joint").qvel[:] = 0.0
    mujoco.mj_forward(model, data)


def _destination_xy(env: gym.Env, name: str) -> np.ndarray:
    return env.unwrapped.data.site(name).xpos[:2].copy()


def test_instruction_sets_are_disjoint_and_documented():
    for task, sets in MULTI_OBJECT_INSTRUCTIONS.items():
        assert tuple(sets) == MULTI_OBJECT_INSTRUCTION_SETS
        texts = {name: {text for text, _, _ in instructions.texts()} for name, instructions in sets.items()}
        assert all(len(found) >= 20 for found in texts.values()), task
        assert not texts["id"] & texts["paraphrase"] and not texts["id"] & texts["reasoning"]
        assert not texts["paraphrase"] & texts["reasoning"]
    assert multi_object_instruction_table() in ENVIRONMENTS_DOC.read_text()


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"task": PUSH, "instruction_set": "heldout"}, "use one of \\('id', 'paraphrase', 'reasoning'\\)"),
        ({"task": "FetchPush-v4", "instruction_set": "reasoning"}, "use one of \\('id', 'heldout'\\)"),
    ],
)
def test_instruction_sets_are_per_task(kwargs, message):
    with pytest.raises(ValueError, match=message):
        FetchEnv(**kwargs)


def test_eval_config_parses_a_multi_object_task():
    cfg = draccus.parse(
        EvalPipelineConfig,
        args=["--env.type=fetch", f"--env.task={ZONES}", "--env.instruction_set=reasoning"],
    )
    assert cfg.env.task == ZONES and cfg.env.instruction_set == "reasoning"
    assert cfg.env.features["agent_pos"].shape == (STATE_DIMS[ZONES],)


def test_a_reset_with_rare_valid_layouts_still_finds_one():
    # This seed's first valid FetchPushMulti-v0 layout is draw 11 582; the harness's scene QA met it at scene 11.
    env = gym.make("FetchPushMulti-v0", disable_env_checker=True)
    raw, _ = env.reset(seed=1095352899)
    assert env.unwrapped._in_front_view()
    assert block_positions(raw["observation"]).shape == (3, 3)
    env.close()


@pytest.mark.slow
def test_instructed_pair_and_layout_change_across_seeds(state_env):
    env = state_env.unwrapped
    pairs, texts, layouts = set(), set(), set()
    for seed in SEEDS:
        raw, _ = state_env.reset(seed=seed)
        pairs.add((env.instruction.object, env.instruction.destination))
        texts.add(env.instruction.text)
        layouts.add(tuple(raw["observation"][10:13].round(3)))
        # The goals the expert and the success test use are the instructed block and destination.
        np.testing.assert_allclose(raw["achieved_goal"], env.data.site(env.instruction.object).xpos)
        np.testing.assert_allclose(
            raw["desired_goal"][:2], _destination_xy(state_env, env.instruction.destination)
        )
    assert {obj for obj, _ in pairs} == set(env.object_names)
    assert {destination for _, destination in pairs} == set(env.destination_names)
    assert len(texts) > 10 and len(layouts) == len(SEEDS)
    # Same seed, same episode.
    state_env.reset(seed=SEEDS[0])
    first = env.instruction
    state_env.reset(seed=SEEDS[0])
    assert env.instruction == first


@pytest.mark.slow
@pytest.mark.parametrize("instruction_set", MULTI_OBJECT_INSTRUCTION_SETS)
def test_every_instruction_resolves_to_its_ground_truth_in_the_simulated_scene(state_env, instruction_set):
    env = state_env.unwrapped
    task_texts = {text for text, _, _ in MULTI_OBJECT_INSTRUCTIONS[env.spec.id][instruction_set].texts()}
    covered = set()
    for seed in range(5):
        state_env.reset(seed=seed)
        instructions = env.instructions(instruction_set)
        # Every pair can be instructed in every scene.
        assert {(i.object, i.destination) for i in instructions} == {
            (obj, destination) for obj in env.object_names for destination in env.destination_names
        }
        for instruction in instructions:
            assert env.resolve(instruction.text) == (instruction.object, instruction.destination), instruction
        covered |= {i.text for i in instructions}
    assert covered == task_texts
    with pytest.raises(ValueError, match="is not an instruction"):
        env.resolve("push the green block to the target")


@pytest.mark.slow
def test_episode_instruction_comes_from_the_configured_set():
    env = gym.make(ZONES, instruction_set="reasoning", disable_env_checker=True)
    reasoning = {text for text, _, _ in MULTI_OBJECT_INSTRUCTIONS[ZONES]["reasoning"].texts()}
    try:
        for seed in range(10):
            env.reset(seed=seed)
            instruction = env.unwrapped.instruction
            assert instruction.text in reasoning
            assert env.unwrapped.resolve(instruction.text) == (instruction.object, instruction.destination)
    finally:
        env.close()


@pytest.mark.slow
def test_robot_left_is_the_image_right_zone():
    env = gym.make(ZONES, disable_env_checker=True)
    try:
        for seed in range(10):
            env.reset(seed=seed)
            _, robot_left = env.unwrapped.resolve(
                "put the block the colour of a ripe tomato in the zone on the side of the robot's left hand"
            )
            _, image_right = env.unwrapped.resolve("put the red block in the right zone")
            assert robot_left == image_right
            # The Fetch robot faces +x, so its left hand is on the +y side of the table.
            zone_y = {name: _destination_xy(env, name)[1] for name in env.unwrapped.destination_names}
            assert robot_left == max(zone_y, key=zone_y.get)
    finally:
        env.close()


@pytest.mark.slow
@pytest.mark.parametrize("task", BLOCK_TASKS)
def test_colours_and_left_to_right_order_match_the_rendered_front_view(task):
    env = make_fetch_env(task)
    unwrapped = env.env.unwrapped

    def block_named(phrase: str, instruction_set: str = "reasoning") -> str:
        """The block named by an instruction of `instruction_set` with this object phrase."""
        instructions = MULTI_OBJECT_INSTRUCTIONS[task][instruction_set]
        text = instructions.templates[0].format(object=phrase, destination=instructions.destinations[0][0])
        return unwrapped.resolve(text)[0]

    try:
        for seed in range(6):
            observation, _ = env.reset(seed=seed)
            columns = colour_columns(observation["pixels"]["front"], "block", seed)
            left_to_right = [
                block_named(f"the {colour} block", "id") for colour in sorted(columns, key=columns.get)
            ]
            assert [
                block_named("the leftmost block"),
                block_named("the second block from the left"),
                block_named("the rightmost block"),
            ] == left_to_right
            assert block_named("the block the colour of the sky") == block_named("the blue block", "id")
            assert block_named("the block that is neither red nor blue") == block_named(
                "the yellow block", "id"
            )
    finally:
        env.close()


@pytest.mark.slow
def test_success_only_for_the_instructed_block_at_the_instructed_destination(state_env):
    env = state_env.unwrapped
    zero = np.zeros(4, dtype=np.float32)
    for seed in range(3):
        state_env.reset(seed=seed)
        instructed, destination = env.instruction.object, env.instruction.destination
        other = next(name for name in env.object_names if name != instructed)
        _set_block(state_env, instructed, _destination_xy(state_env, destination))
        _, _, _, _, info = state_env.step(zero)
        assert info["is_success"] == 1.0 and not info["wrong_object"] and not info["wrong_destination"]

        state_env.reset(seed=seed)
        start = {name: env.data.site(name).xpos[:2].copy() for name in env.object_names}
        _set_block(state_env, other, _destination_xy(state_env, destination))
        _, _, _, _, info = state_env.step(zero)
        assert info["is_success"] == 0.0 and info["wrong_object"]
        # Putting the wrong block back and the right one in place afterwards does not undo the mistake.
        _set_block(state_env, other, start[other])
        _set_block(state_env, instructed, _destination_xy(state_env, destination))
        _, _, _, _, info = state_env.step(zero)
        assert info["is_success"] == 0.0 and info["wrong_object"]

        if len(env.destination_names) > 1:
            state_env.reset(seed=seed)
            elsewhere = next(name for name in env.destination_names if name != destination)
            _set_block(state_env, instructed, _destination_xy(state_env, elsewhere))
            _, _, _, _, info = state_env.step(zero)
            assert info["is_success"] == 0.0 and info["wrong_destination"] and not info["wrong_object"]


@pytest.mark.slow
def test_expert_sent_to_the_wrong_block_is_caught(state_env):
    env = state_env.unwrapped
    expert = make_expert(env.spec.id)
    raw, _ = state_env.reset(seed=SEEDS[0])
    expert.reset()
    wrong = next(name for name in env.object_names if name != env.instruction.object)
    start = env.data.site(wrong).xpos.copy()
    successes, truncated = [], False
    while not truncated:
        misled = {**raw, "achieved_goal": env.data.site(wrong).xpos.copy()}
        raw, _, _, truncated, info = state_env.step(expert(misled))
        successes.append(info["is_success"])
    assert np.linalg.norm(env.data.site(wrong).xpos - start) > 0.05  # the expert did move the wrong block
    assert info["wrong_object"] and not any(successes)


@pytest.mark.slow
@pytest.mark.parametrize("task", BLOCK_TASKS)
def test_expert_success_rate(task):
    assert expert_success_rate(task, SEEDS) >= 0.9


@pytest.mark.slow
def test_block_and_destination_positions_are_read_from_the_state(state_env):
    observation, _ = state_env.reset(seed=5)
    sim = state_env.unwrapped
    state = observation["observation"]
    np.testing.assert_allclose(block_positions(state), sim._object_positions(), atol=1e-6)
    destinations = np.array([sim.data.site(name).xpos for name in sim.destination_names])
    np.testing.assert_allclose(destination_positions(state), destinations, atol=1e-6)
    assert block_positions(np.stack([state, state])).shape == (2, 3, 3)


def test_pixel_env_keeps_the_observation_contract_without_the_goal_in_the_state():
    env = make_fetch_env(PUSH, front_size=96, wrist_size=48, instruction_set="paraphrase")
    try:
        assert env.task_description == ""  # worded at reset, from the scene
        observation, _ = env.reset(seed=3)
        assert env.observation_space.contains(observation)
        assert observation["pixels"]["front"].shape == (96, 96, 3)
        assert observation["pixels"]["wrist"].shape == (48, 48, 3)
        np.testing.assert_array_equal(env.render(), observation["pixels"]["front"])
        assert observation["agent_pos"].shape == (STATE_DIMS[PUSH],)
        np.testing.assert_allclose(
            observation["agent_pos"], env.last_raw_observation["observation"], rtol=1e-6
        )
        assert env.task_description == env.env.unwrapped.instruction.text
        paraphrases = {text for text, _, _ in MULTI_OBJECT_INSTRUCTIONS[PUSH]["paraphrase"].texts()}
        assert env.task_description in paraphrases
        env.reset()  # unseeded resets draw new scenes too
        assert env.task_description in paraphrases
    finally:
        env.close()


@pytest.mark.slow
def test_lerobot_eval_rollout_reads_instruction_and_success():
    cfg = FetchEnv(task=ZONES, instruction_set="reasoning")
    vec_env = cfg.create_envs(2)["fetch"][0]
    policy = ExpertOnGroundTruth(vec_env, cfg.task)
    data = eval_rollout(cfg, vec_env, policy, seeds=[1000, 1001])
    first_tasks = policy.tasks_seen[0]
    assert data["success"].any(dim=1).all()
    reasoning = {text for text, _, _ in MULTI_OBJECT_INSTRUCTIONS[ZONES]["reasoning"].texts()}
    assert set(first_tasks) <= reasoning


@pytest.mark.slow
def test_record_uses_id_instructions_and_refuses_ood_sets(tmp_path, capsys):
    for instruction_set in ("paraphrase", "reasoning"):
        with pytest.raises(ValueError, match="records its 'id' instructions only"):
            record_dataset(PUSH, episodes=1, root=tmp_path / "ood", instruction_set=instruction_set)
        arguments = ["--task", PUSH, "--episodes", "1", "--root", str(tmp_path / "ood")]
        assert record_main([*arguments, "--instruction-set", instruction_set]) == 2
    assert "out-of-distribution" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())

    summary = record_dataset(ZONES, episodes=2, root=tmp_path / "zones", seed=0, progress=False)
    dataset = LeRobotDataset(summary["repo_id"], root=tmp_path / "zones")
    assert summary["episodes_kept"] == dataset.num_episodes == 2
    assert tuple(dataset.meta.features["observation.state"]["shape"]) == (STATE_DIMS[ZONES],)
    id_texts = {text for text, _, _ in MULTI_OBJECT_INSTRUCTIONS[ZONES]["id"].texts()}
    assert {dataset[0]["task"], dataset[dataset.num_frames - 1]["task"]} <= id_texts
