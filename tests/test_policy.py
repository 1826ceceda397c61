"""MantisPolicy on the tiny preset: losses, padding, save/load, inference paths and input validation."""

import copy
import dataclasses
import json
import subprocess
import sys

import pytest
import torch
from lerobot.policies.factory import get_policy_class, make_pre_post_processors
from lerobot.utils.constants import ACTION, OBS_STATE
from policy_fixtures import FRONT, SPREADS, WRIST, inference_batch, tiny_config, train_batch

from lerobot_mantis.configuration_mantis import MantisConfig
from lerobot_mantis.modeling_mantis import MantisPolicy
from lerobot_mantis.processor_mantis import make_mantis_pre_post_processors


@pytest.fixture(scope="module")
def policy() -> MantisPolicy:
    torch.manual_seed(0)
    return MantisPolicy(tiny_config())


def seeded_loss(policy: MantisPolicy, batch: dict, seed: int = 0) -> tuple[torch.Tensor, dict]:
    torch.manual_seed(seed)
    policy.train()
    return policy.forward(batch)


def test_factory_resolves_plugin_classes():
    assert get_policy_class("mantis") is MantisPolicy
    assert MantisPolicy.name == "mantis" and MantisPolicy.config_class is MantisConfig


def test_forward_returns_both_loss_parts_and_keeps_batch(policy):
    batch = train_batch(policy.config)
    before = copy.deepcopy(batch)
    loss, parts = seeded_loss(policy, batch)
    assert loss.ndim == 0 and torch.isfinite(loss) and loss.requires_grad
    assert set(parts) == {"loss_action", "loss_dvf", *SPREADS}
    assert all(isinstance(v, float) for v in parts.values())
    expected = (
        policy.config.action_loss_weight * parts["loss_action"]
        + policy.config.dvf_loss_weight * parts["loss_dvf"]
    )
    assert loss.item() == pytest.approx(expected, rel=1e-5)
    for key, value in before.items():
        if isinstance(value, torch.Tensor):
            assert torch.equal(batch[key], value), key
        else:
            assert batch[key] == value, key


def test_padded_actions_and_frames_do_not_change_the_loss(policy):
    batch = train_batch(policy.config)
    batch[f"{ACTION}_is_pad"][0, 2:] = True
    batch[f"{FRONT}_is_pad"][1, 1] = True
    reference, _ = seeded_loss(policy, batch)
    garbage = copy.deepcopy(batch)
    garbage[ACTION][0, 2:] = 50.0
    garbage[FRONT][1, 1] = torch.rand_like(garbage[FRONT][1, 1])
    changed, _ = seeded_loss(policy, garbage)
    assert torch.equal(reference, changed)
    unmasked = copy.deepcopy(garbage)
    unmasked[f"{ACTION}_is_pad"][:] = False
    unmasked[f"{FRONT}_is_pad"][:] = False
    assert not torch.equal(reference, seeded_loss(policy, unmasked)[0])


def test_save_load_roundtrip_is_bit_identical(policy, tmp_path):
    policy.save_pretrained(tmp_path)
    loaded = MantisPolicy.from_pretrained(tmp_path)
    original = policy.state_dict()
    reloaded = loaded.state_dict()
    assert original.keys() == reloaded.keys()
    for key, value in original.items():
        assert torch.equal(value, reloaded[key]), key
    obs = inference_batch()
    policy.eval()
    first = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(3))
    second = loaded.predict_action_chunk(obs, generator=torch.Generator().manual_seed(3))
    assert torch.equal(first, second)


def test_select_action_queues_a_chunk_and_reset_clears_it(policy):
    policy.reset()
    obs = inference_batch(batch_size=3)
    queries = []
    handle = policy.backbone.register_forward_pre_hook(lambda *_: queries.append(1))
    try:
        actions = [policy.select_action(obs) for _ in range(policy.config.n_action_steps + 1)]
    finally:
        handle.remove()
    assert all(a.shape == (3, 4) and a.dtype == torch.float32 for a in actions)
    assert len(queries) == 2  # one backbone query per n_action_steps executed actions
    policy.reset()
    assert len(policy._action_queue) == 0


def test_action_inference_runs_neither_dvf_head_nor_vae(policy):
    called = []
    handles = [
        m.register_forward_pre_hook(lambda mod, _: called.append(type(mod).__name__))
        for m in policy.dvf_head.modules()
    ]
    try:
        policy.reset()
        policy.select_action(inference_batch())
    finally:
        for h in handles:
            h.remove()
    assert called == []


def test_flawed_dvf_drops_current_frame_tokens_from_connector():
    torch.manual_seed(0)
    lengths = {}
    for residual in (True, False):
        policy = MantisPolicy(tiny_config(dvf_residual=residual))
        seen = []
        policy.dvf_head.connector.register_forward_pre_hook(
            lambda _, args, seen=seen: seen.append(args[0].shape[1])
        )
        seeded_loss(policy, train_batch(policy.config))
        lengths[residual] = seen[0]
    queries = policy.config.num_gap_queries + policy.config.num_latent_queries
    visual_tokens = (policy.config.primary_image_size // 28) ** 2
    assert lengths[False] == queries
    assert lengths[True] == queries + visual_tokens


def test_no_dvf_builds_no_dvf_modules_and_loads_no_future_frames():
    policy = MantisPolicy(tiny_config(use_dvf=False))
    assert policy.dvf_head is None
    assert not any(k.startswith("dvf_head") for k in policy.state_dict())
    assert policy.config.observation_delta_indices is None
    loss, parts = seeded_loss(policy, train_batch(policy.config))
    assert set(parts) == {"loss_action", *SPREADS} and torch.isfinite(loss)


def test_tiny_batch_overfits():
    torch.manual_seed(0)
    policy = MantisPolicy(tiny_config(camera_dropout=0.0, condition_dropout=0.0))
    batch = train_batch(policy.config, batch_size=2)
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=1e-3)

    def mean_loss(seeds=range(4)) -> float:
        with torch.no_grad():
            return sum(seeded_loss(policy, batch, seed)[0].item() for seed in seeds) / len(seeds)

    start = mean_loss()
    for step in range(150):
        loss, _ = seeded_loss(policy, batch, seed=100 + step)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert mean_loss() < start / 5


def test_processors_roundtrip_with_eval_overrides(policy, tmp_path):
    stats = {ACTION: {"min": torch.full((4,), -2.0), "max": torch.full((4,), 2.0)}}
    pre, post = make_pre_post_processors(policy.config, dataset_stats=stats)
    names = [step.__class__.__name__ for step in pre.steps]
    assert names[0] == "RenameObservationsProcessorStep" and "NormalizerProcessorStep" in names
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    pre2, post2 = make_pre_post_processors(
        policy.config,
        pretrained_path=str(tmp_path),
        preprocessor_overrides={
            "device_processor": {"device": "cpu"},
            "rename_observations_processor": {"rename_map": {}},
        },
    )
    action = torch.tensor([[1.0, -1.0, 0.0, 0.5]])
    assert torch.allclose(post2(action), torch.tensor([[2.0, -2.0, 0.0, 1.0]]))
    out = pre2(
        {FRONT: torch.rand(3, 128, 128), WRIST: torch.rand(3, 64, 64), "task": "push", ACTION: torch.ones(4)}
    )
    assert out[FRONT].shape == (1, 3, 128, 128) and torch.allclose(out[ACTION], torch.full((1, 4), 0.5))


def test_gripper_binarizer_runs_after_unnormalising_and_survives_a_reload(policy, tmp_path):
    config = dataclasses.replace(policy.config, binarize_gripper=True, gripper_threshold=0.25)
    stats = {ACTION: {"min": torch.zeros(4), "max": torch.ones(4)}}
    pre, post = make_pre_post_processors(config, dataset_stats=stats)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    saved = json.loads((tmp_path / "policy_postprocessor.json").read_text())
    assert [step["registry_name"] for step in saved["steps"]] == [
        "unnormalizer_processor",
        "mantis_gripper_binarizer",
        "device_processor",
    ]
    _, reloaded = make_pre_post_processors(config, pretrained_path=str(tmp_path))
    # Un-normalised grippers 0.3 and 0.2 fall either side of the 0.25 threshold; the arm dims pass through.
    actions = reloaded(torch.tensor([[1.0, -1.0, 0.0, -0.4], [0.0, 0.0, 0.0, -0.6]]))
    assert torch.allclose(actions, torch.tensor([[1.0, 0.0, 0.5, -1.0], [0.5, 0.5, 0.5, 1.0]]))
    # A fresh process that imports only the plugin package (as lerobot-eval does) loads the saved pipeline.
    load = (
        "import sys, torch, lerobot_mantis; from lerobot.processor import PolicyProcessorPipeline; "
        "from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action; "
        "post = PolicyProcessorPipeline.from_pretrained(sys.argv[1], config_filename='policy_postprocessor.json', "
        "to_transition=policy_action_to_transition, to_output=transition_to_policy_action); "
        "print(post(torch.tensor([[0.0, 0.0, 0.0, -0.6]]))[0, -1].item())"
    )
    result = subprocess.run([sys.executable, "-c", load, str(tmp_path)], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip().splitlines()[-1] == "1.0"
    _, continuous = make_pre_post_processors(policy.config, dataset_stats=stats)
    assert "GripperBinarizerStep" not in [step.__class__.__name__ for step in continuous.steps]


# ------------------------------------------------------------------------------------------------- bad input


def test_missing_camera_is_named(policy):
    batch = train_batch(policy.config)
    del batch[WRIST]
    with pytest.raises(KeyError, match="observation.images.wrist"):
        policy.forward(batch)


def test_wrong_image_size_is_named(policy):
    batch = inference_batch()
    batch[FRONT] = torch.rand(2, 3, 96, 96)
    policy.reset()
    with pytest.raises(ValueError, match=r"observation.images.front.*96x96.*128x128"):
        policy.select_action(batch)


@pytest.mark.parametrize("task", [None, ["", "push"]])
def test_missing_task_string(policy, task):
    batch = inference_batch()
    batch["task"] = task
    with pytest.raises(ValueError, match="task"):
        policy.predict_action_chunk(batch)


def test_nan_is_named(policy):
    batch = train_batch(policy.config)
    batch[ACTION][0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match=r"batch\['action'\] contains NaN"):
        policy.forward(batch)


def test_action_dim_mismatch(policy):
    batch = train_batch(policy.config)
    batch[ACTION] = torch.zeros(2, policy.config.chunk_size, 7)
    with pytest.raises(ValueError, match="dimension 7.*built for 4"):
        policy.forward(batch)


def test_pretrained_backbone_offline_points_to_the_tiny_preset(monkeypatch, tmp_path):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    config = tiny_config(vlm_config=None, vlm_name="Qwen/Qwen2.5-VL-3B-Instruct", base_vocab_size=None)
    with pytest.raises(OSError, match="mantis_tiny.json"):
        MantisPolicy(config)


def test_new_meta_query_rows_are_distinct_without_mean_resizing():
    def largest_distance(mean_resizing: bool) -> float:
        torch.manual_seed(0)
        policy = MantisPolicy(tiny_config(mean_resizing=mean_resizing))
        rows = policy.backbone.vlm.get_input_embeddings().weight[policy.config.base_vocab_size :].detach()
        return torch.cdist(rows, rows).max().item()

    assert (
        largest_distance(mean_resizing=True) < 1e-3
    )  # transformers' mean resizing on a random-init backbone
    assert largest_distance(mean_resizing=False) > 0.1


def test_state_normalization_eps_bounds_a_state_dimension_that_never_moved_in_the_data():
    config = tiny_config(use_state=True)
    state_dim = config.robot_state_feature.shape[0]
    stats = {
        OBS_STATE: {
            "mean": torch.zeros(state_dim),
            "std": torch.cat([torch.ones(state_dim - 1), torch.zeros(1)]),
        },
        ACTION: {"min": -torch.ones(4), "max": torch.ones(4)},
    }
    observation = inference_batch()
    observation[OBS_STATE] = torch.zeros(2, state_dim)
    observation[OBS_STATE][:, -1] = 0.01  # 1 cm where the data never moved
    preprocessor, _ = make_mantis_pre_post_processors(config, stats)
    assert preprocessor(observation)[OBS_STATE][:, -1].abs().max() <= 1.0
    preprocessor, _ = make_mantis_pre_post_processors(
        dataclasses.replace(config, state_normalization_eps=1e-8), stats
    )
    assert preprocessor(observation)[OBS_STATE][:, -1].abs().max() > 1e5  # LeRobot's default eps


def test_state_token_sizes_split_the_state_and_must_add_up_to_it():
    torch.manual_seed(0)
    policy = MantisPolicy(tiny_config(use_state=True, state_token_sizes=[10, 18]))
    assert [e.in_features for e in policy.action_head.state_group_embedders] == [10, 18]
    loss, _ = policy.forward(train_batch(policy.config))
    assert torch.isfinite(loss)
    with pytest.raises(ValueError, match="adds up to 27.*add up to 28"):
        tiny_config(use_state=True, state_token_sizes=[10, 17]).validate_features()
    with pytest.raises(ValueError, match="needs --policy.use_state=true"):
        MantisConfig(state_token_sizes=[28])


def test_instruction_path_reads_the_instruction_tokens_states():
    torch.manual_seed(0)
    policy = MantisPolicy(tiny_config(action_instruction_tokens=4))
    batch = inference_batch(2)
    batch["task"] = ["push the block to the red target", "push"]
    encoded = policy.encode(batch)
    tokenizer = policy.backbone.processor.tokenizer
    lengths = [len(tokenizer(t, add_special_tokens=False).input_ids) for t in batch["task"]]
    assert encoded.instruction_valid.sum(1).tolist() == [min(4, n) for n in lengths]
    assert encoded.instruction_states.shape == (2, 4, policy.backbone.hidden_size)
    assert not encoded.instruction_states[~encoded.instruction_valid].any()  # padding is zeros


def test_wrist_skip_appends_the_wrist_images_tokens_to_the_visual_skip_path():
    torch.manual_seed(0)
    policy = MantisPolicy(tiny_config(action_visual_skip=True, action_wrist_skip=True)).eval()
    primary, wrist = policy.backbone.num_primary_tokens, policy.backbone.num_wrist_tokens
    assert policy.action_head.num_visual_tokens == primary + wrist
    batch = inference_batch(2)
    visual = policy.action_head_inputs(batch, policy.encode(batch))["visual"]
    moved = {**batch, WRIST: batch[WRIST].roll(1, 0)}
    moved_visual = policy.action_head_inputs(moved, policy.encode(moved))["visual"]
    assert visual.shape == (2, primary + wrist, policy.backbone.hidden_size)
    assert torch.allclose(visual[:, :primary], moved_visual[:, :primary])
    assert torch.allclose(visual[:, primary:].roll(1, 0), moved_visual[:, primary:])
    without = MantisPolicy(tiny_config(action_visual_skip=True, action_wrist_skip=False))
    assert without.action_head.num_visual_tokens == primary


def test_action_guidance_scale_reaches_the_sampled_chunk():
    torch.manual_seed(0)
    policy = MantisPolicy(tiny_config())
    with torch.no_grad():  # the head's zero-initialised output layers would predict 0 whatever the guidance
        for parameter in policy.action_head.parameters():
            if not parameter.any():
                parameter.normal_(0, 0.05, generator=torch.Generator().manual_seed(0))
    batch = inference_batch()
    chunks = {}
    for scale in (0.0, 1.0, 3.0):
        policy.config.action_guidance_scale = scale
        chunks[scale] = policy.predict_action_chunk(batch, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(chunks[1.0], chunks[0.0], atol=1e-4, rtol=1e-4)  # s = 1 is no guidance
    assert (chunks[3.0] - chunks[0.0]).abs().max() > 1e-3
    with pytest.raises(ValueError, match="action_guidance_scale must be >= 0"):
        MantisConfig(action_guidance_scale=-1.0)


def test_skip_and_modulation_fields_that_need_another_field_say_which():
    for overrides, needed in (
        (
            dict(action_instruction_modulation=True, action_instruction_tokens=0),
            "action_instruction_tokens > 0",
        ),
        (dict(action_wrist_skip=True, action_visual_skip=False), "action_visual_skip=true"),
    ):
        try:
            MantisConfig(**overrides)
        except ValueError as err:
            assert needed in str(err)
        else:
            raise AssertionError(f"{overrides} was accepted")


def test_embedding_instruction_source_reads_the_instruction_tokens_own_embeddings():
    torch.manual_seed(0)
    policy = MantisPolicy(
        tiny_config(action_instruction_source="embedding", action_instruction_tokens=8)
    ).eval()
    batch = inference_batch(2)
    batch["task"] = ["put the red block in the left zone", "put the blue block"]
    encoded = policy.encode(batch)
    tokenizer = policy.backbone.processor.tokenizer
    rows = policy.backbone.vlm.model.get_input_embeddings().weight
    for i, task in enumerate(batch["task"]):
        ids = tokenizer(task, add_special_tokens=False).input_ids[:8]
        expected = torch.nn.functional.rms_norm(rows[ids], (rows.shape[1],))
        assert torch.allclose(encoded.instruction_states[i, : len(ids)], expected, atol=1e-5)
        assert encoded.instruction_valid[i].sum() == len(ids)
    try:
        MantisConfig(action_instruction_source="first_layer")
    except ValueError as err:
        assert "action_instruction_source must be one of ('last_layer', 'embedding')" in str(err)
    else:
        raise AssertionError("an unknown instruction source was accepted")
