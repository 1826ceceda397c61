"""Temporal ensembling and ATE: the ensembler, patch selection, per-env schedules, the policy's inference modes."""

import math

import pytest
import torch
from lerobot.policies.act.modeling_act import ACTTemporalEnsembler
from policy_fixtures import FRONT, inference_batch, tiny_config

from lerobot_mantis.configuration_mantis import MantisConfig
from lerobot_mantis.inference.ate import AdaptiveSchedule, dynamic_patches, target_patches
from lerobot_mantis.inference.temporal_ensemble import TemporalEnsembler
from lerobot_mantis.modeling_mantis import MantisPolicy
from lerobot_mantis.tools.mantis_eval import episode_counts

CHUNK, ACTION_DIM = 4, 3

# ------------------------------------------------------------------------------------------------- ensembler


def offline_ensemble(chunks: dict[int, torch.Tensor], step: int, coeff: float) -> torch.Tensor:
    """Weighted mean over every chunk covering `step`, oldest first, with weights exp(-coeff * i)."""
    covering = [chunk[step - t] for t, chunk in sorted(chunks.items()) if t <= step < t + len(chunk)]
    weights = [math.exp(-coeff * i) for i in range(len(covering))]
    return sum(w * a for w, a in zip(weights, covering, strict=True)) / sum(weights)


@pytest.mark.parametrize("coeff", [0.01, 0.5, -0.5])
def test_ensembler_equals_offline_weighted_average_with_per_env_queries(coeff):
    g = torch.Generator().manual_seed(0)
    envs, steps = 3, 24
    # Env 0 queries every step, env 1 every 4 steps, env 2 on the grid plus at random steps.
    plan = torch.zeros(steps, envs, dtype=torch.bool)
    plan[:, 0] = True
    plan[::4, 1:] = True
    plan[:, 2] |= torch.rand(steps, generator=g) < 0.5
    ensembler = TemporalEnsembler(coeff, CHUNK)
    queried: list[dict[int, torch.Tensor]] = [{} for _ in range(envs)]
    for t in range(steps):
        chunks = torch.randn(envs, CHUNK, ACTION_DIM, generator=g, dtype=torch.float64)
        ensembler.add(chunks[plan[t]], plan[t])
        for env in plan[t].nonzero().flatten().tolist():
            queried[env][t] = chunks[env]
        action = ensembler.pop()
        for env in range(envs):
            torch.testing.assert_close(action[env], offline_ensemble(queried[env], t, coeff))


def test_ensembler_matches_lerobot_act_when_every_env_queries_every_step():
    g = torch.Generator().manual_seed(1)
    ours, act = TemporalEnsembler(0.01, CHUNK), ACTTemporalEnsembler(0.01, CHUNK)
    everyone = torch.ones(2, dtype=torch.bool)
    for _ in range(10):
        chunks = torch.randn(2, CHUNK, ACTION_DIM, generator=g)
        ours.add(chunks, everyone)
        torch.testing.assert_close(ours.pop(), act.update(chunks))


def test_ensembler_refuses_a_step_without_prediction():
    ensembler = TemporalEnsembler(0.01, CHUNK)
    with pytest.raises(RuntimeError, match="No prediction"):
        ensembler.pop()
    ensembler.add(torch.zeros(1, CHUNK, ACTION_DIM), torch.tensor([False, True]))
    with pytest.raises(RuntimeError, match=r"envs \[0\]"):
        ensembler.pop()


# ------------------------------------------------------------------------------------------------- patches

GRID, PATCH = (4, 4), 8  # a 4x4 token grid of 8x8-pixel patches


def frame_with_square(background: torch.Tensor, patch: int) -> torch.Tensor:
    """(3, 32, 32) background with a white square filling patch `patch` (row-major)."""
    frame = background.clone()
    row, col = divmod(patch, GRID[1])
    frame[:, row * PATCH : (row + 1) * PATCH, col * PATCH : (col + 1) * PATCH] = 1.0
    return frame


@pytest.fixture
def background() -> torch.Tensor:
    return torch.rand(3, GRID[0] * PATCH, GRID[1] * PATCH, generator=torch.Generator().manual_seed(2)) * 0.5


def test_dynamic_patches_are_the_changed_patches_and_none_in_a_static_scene(background):
    before, after = frame_with_square(background, 5)[None], frame_with_square(background, 6)[None]
    dynamic = dynamic_patches(before, after, GRID, fraction=2 / 16)
    assert dynamic.shape == (1, 16) and dynamic[0].nonzero().flatten().tolist() == [5, 6]
    # A larger fraction still keeps only patches that changed; a black patch that stays black is not dynamic.
    black = background.clone()
    black[:, :PATCH, :PATCH] = 0
    assert dynamic_patches(black[None], black[None], GRID, fraction=0.5).sum() == 0
    dynamic = dynamic_patches(before, after, GRID, fraction=0.5)
    assert dynamic[0].nonzero().flatten().tolist() == [5, 6]


def test_target_patches_are_the_top_fraction_and_at_least_one():
    attention = torch.tensor([[0.1, 0.5, 0.2, 0.9] + [0.0] * 12])
    assert target_patches(attention, 0.01)[0].nonzero().flatten().tolist() == [3]
    assert target_patches(attention, 2 / 16)[0].nonzero().flatten().tolist() == [1, 3]


def test_schedule_queries_every_step_only_while_motion_overlaps_the_target(background):
    """Env 0's square moves between patches 5 and 6 (target 6); env 1's between patches 0 and 1."""
    schedule = AdaptiveSchedule(n_action_steps=4, target_fraction=0.01, dynamic_fraction=2 / 16)
    attention = torch.zeros(2, 16)
    attention[:, 6] = 1.0
    plan = []
    for t in range(10):
        frames = torch.stack([frame_with_square(background, 5 + t % 2), frame_with_square(background, t % 2)])
        due = schedule.due(frames, GRID)
        if due.any():
            schedule.record(due, attention[due])
        plan.append(due.tolist())
    assert [env0 for env0, _ in plan] == [True] * 10
    assert [env1 for _, env1 in plan] == [t % 4 == 0 for t in range(10)]
    assert schedule.targets[:, 6].all() and schedule.targets.sum() == 2


# ------------------------------------------------------------------------------------------------- policy


@pytest.fixture(scope="module")
def policy() -> MantisPolicy:
    torch.manual_seed(0)
    return MantisPolicy(tiny_config())


INFERENCE_DEFAULTS = {
    "temporal_ensemble_coeff": 0.01,
    "ate_target_fraction": 0.01,
    "ate_dynamic_fraction": 0.12,
    "ate_attention_layers": None,
}


def use_mode(policy: MantisPolicy, mode: str, **fields) -> MantisPolicy:
    """Switch the shared policy's inference fields (defaults unless given) and reset it."""
    for name, value in {**INFERENCE_DEFAULTS, "inference_mode": mode, **fields}.items():
        setattr(policy.config, name, value)
    policy.reset()
    return policy


def test_text_to_image_attention_equals_eager_attention_on_the_tiny_backbone(policy):
    batch = inference_batch(batch_size=2)
    batch["task"] = ["push the block to the red target", "lift"]
    backbone = policy.backbone
    primary, wrist = policy.camera_inputs(batch)
    inputs = backbone.pack(primary, wrist, batch["task"], gap=policy.config.gap)
    frames, grid = policy.token_frames(batch)
    layers = [1, 3]
    try:
        with torch.no_grad():
            plain = backbone(inputs)
            all_layers = backbone(inputs, text_to_image_attention=True).text_to_image_attention
            use_mode(policy, "adaptive", ate_attention_layers=layers)
            probed = backbone(inputs, text_to_image_attention=True)
            backbone.vlm.set_attn_implementation("eager")
            eager = backbone.vlm.model(**inputs, output_attentions=True).attentions
    finally:
        backbone.vlm.set_attn_implementation("sdpa")
    attention = probed.text_to_image_attention
    assert plain.text_to_image_attention is None
    assert torch.equal(plain.action_states, probed.action_states)
    assert probed.primary_grid == grid and attention.shape == (2, grid[0] * grid[1])
    assert frames.shape[-2:] == (grid[0] * 28, grid[1] * 28)
    assert (attention > 0).all() and (attention.sum(1) < 1).all()
    text, primary_tokens = backbone._text_and_primary(inputs["input_ids"])
    assert text.sum(1).tolist() == [len(backbone.processor.tokenizer(t).input_ids) for t in batch["task"]]
    maps = torch.stack([eager[i] for i in layers]).mean((0, 2))  # (B, S, S) over the chosen layers and heads
    reference = torch.stack([maps[b][text[b]][:, primary_tokens[b]].mean(0) for b in range(2)])
    torch.testing.assert_close(attention, reference)
    assert not torch.allclose(all_layers, attention)


def test_attention_layers_out_of_range_are_named(policy):
    use_mode(policy, "adaptive", ate_attention_layers=[7])
    with pytest.raises(ValueError, match=r"ate_attention_layers \[7\].*4 decoder layers"):
        policy.select_action(inference_batch())


def test_temporal_ensemble_executes_the_weighted_average_of_all_queries(policy):
    use_mode(policy, "temporal_ensemble", temporal_ensemble_coeff=0.5)
    observations = [inference_batch(batch_size=2, seed=s) for s in range(5)]
    actions = [
        policy.select_action(obs, generator=torch.Generator().manual_seed(t))
        for t, obs in enumerate(observations)
    ]
    assert policy.inference_counts.tolist() == [5, 5]
    chunks = [
        policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(t))
        for t, obs in enumerate(observations)
    ]
    for t, action in enumerate(actions):
        for env in range(2):
            expected = offline_ensemble({q: chunks[q][env] for q in range(t + 1)}, t, 0.5)
            torch.testing.assert_close(action[env], expected)


def moving_batches(steps: int) -> list[dict]:
    """Env 0 sees a new random frame every step, env 1 always the same frame."""
    base = inference_batch(batch_size=2)
    batches = []
    for t in range(steps):
        batch = dict(base)
        batch[FRONT] = base[FRONT].clone()
        batch[FRONT][0] = torch.rand(base[FRONT].shape[1:], generator=torch.Generator().manual_seed(t))
        batches.append(batch)
    return batches


def test_adaptive_gives_each_env_its_own_schedule_queries_and_counts(policy):
    # Every changed patch is dynamic, so the moving env always overlaps its target patches.
    use_mode(policy, "adaptive", ate_dynamic_fraction=1.0)
    sizes = []
    hook = policy.backbone.register_forward_pre_hook(
        lambda _, args: sizes.append(args[0]["input_ids"].shape[0])
    )
    try:
        actions = [policy.select_action(b) for b in moving_batches(6)]
    finally:
        hook.remove()
    assert all(a.shape == (2, 4) and a.dtype == torch.float32 and torch.isfinite(a).all() for a in actions)
    assert policy.inference_counts.tolist() == [6, 2]  # the static env queries only at steps 0 and 4
    assert sizes == [2, 1, 1, 1, 2, 1]  # off the grid only the moving env runs through the model
    log = policy.query_log
    assert log.shape == (6, 2) and log[:, 1].tolist() == [t % 4 == 0 for t in range(6)]


def test_adaptive_that_queries_every_step_executes_the_temporal_ensemble_actions(policy):
    # Both envs see a new frame every step and every changed patch is dynamic, so ATE queries at every step: its
    # actions must then be exactly temporal ensembling's on the same frames, whatever resizing it does on the way.
    batches = [inference_batch(batch_size=2, seed=10 + t) for t in range(5)]

    def run(mode: str, **fields) -> list[torch.Tensor]:
        use_mode(policy, mode, **fields)
        return [
            policy.select_action(b, generator=torch.Generator().manual_seed(t)) for t, b in enumerate(batches)
        ]

    ensembled = run("temporal_ensemble")
    adaptive = run("adaptive", ate_dynamic_fraction=1.0)
    assert policy.inference_counts.tolist() == [5, 5]
    for a, b in zip(adaptive, ensembled, strict=True):
        assert torch.equal(a, b)


def test_reset_restores_a_fresh_state(policy):
    use_mode(policy, "adaptive", ate_dynamic_fraction=1.0)
    batches = moving_batches(3)

    def run() -> list[torch.Tensor]:
        return [
            policy.select_action(b, generator=torch.Generator().manual_seed(t)) for t, b in enumerate(batches)
        ]

    first = run()
    total = policy.total_inference_count
    policy.reset()
    assert policy.inference_counts.numel() == 0 and policy.ate_schedule.step == 0
    assert policy.ate_schedule.previous is None and policy.ate_schedule.targets is None
    second = run()
    for a, b in zip(first, second, strict=True):
        assert torch.equal(a, b)
    assert policy.inference_counts.tolist() == [3, 1] and policy.total_inference_count == total + 4


def test_chunk_mode_counts_one_query_per_chunk(policy):
    use_mode(policy, "chunk")
    for _ in range(policy.config.n_action_steps + 1):
        policy.select_action(inference_batch(batch_size=3))
    assert policy.inference_counts.tolist() == [2, 2, 2]


def test_episode_counts_stop_at_each_envs_last_step():
    log = torch.tensor([[1, 1], [0, 1], [1, 1], [0, 1], [1, 1]], dtype=torch.bool)
    done = torch.tensor([[0, 0, 1, 1, 1], [0, 0, 0, 0, 1]], dtype=torch.bool)
    assert episode_counts(log, done) == [{"inferences": 2, "steps": 3}, {"inferences": 5, "steps": 5}]


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"inference_mode": "ate"}, "inference_mode must be one of"),
        ({"ate_target_fraction": 0.0}, "ate_target_fraction"),
        ({"ate_dynamic_fraction": 1.5}, "ate_dynamic_fraction"),
        ({"ate_attention_layers": []}, "ate_attention_layers"),
        ({"ate_attention_layers": [1, 1]}, "ate_attention_layers"),
    ],
)
def test_config_rejects_bad_inference_fields(fields, message):
    with pytest.raises(ValueError, match=message):
        MantisConfig(**fields)
