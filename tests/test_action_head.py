"""Tests for the DiT action head: shapes, determinism, masking, dropout, schedules, fp32, learning."""

import pytest
import torch
import torch.nn.functional as F

from lerobot_mantis.model.action_head import DiTActionHead

COND_DIM, ACTION_DIM, CHUNK, N_COND, HIDDEN, HEADS = 16, 3, 4, 2, 64, 4


def tiny_head(**overrides) -> DiTActionHead:
    torch.manual_seed(0)
    kwargs = dict(
        condition_dim=COND_DIM,
        action_dim=ACTION_DIM,
        chunk_size=CHUNK,
        num_condition_tokens=N_COND,
        hidden_size=HIDDEN,
        num_layers=2,
        num_heads=HEADS,
        repeated_diffusion_steps=2,
    )
    kwargs.update(overrides)
    return DiTActionHead(**kwargs)


def randomize_output_layer(head: DiTActionHead) -> DiTActionHead:
    """The zero-initialised output makes every prediction 0; give it weights so inputs matter."""
    with torch.no_grad():
        head.final_proj.weight.normal_(std=0.5)
        head.final_proj.bias.normal_(std=0.1)
    return head


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def batch(b: int = 2, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = gen(seed + 100)
    condition = torch.randn(b, N_COND, COND_DIM, generator=g)
    actions = torch.rand(b, CHUNK, ACTION_DIM, generator=g) * 2 - 1
    return condition, actions


def test_shapes_and_state_token():
    head = randomize_output_layer(tiny_head(state_dim=5))
    condition, actions = batch(3)
    state = torch.randn(3, 5)
    loss = head.loss(condition, actions, state=state, generator=gen())
    assert loss.shape == () and loss.dtype == torch.float32 and torch.isfinite(loss)
    sampled = head.sample(condition, state=state, generator=gen())
    assert sampled.shape == (3, CHUNK, ACTION_DIM) and sampled.dtype == torch.float32
    assert head.pos_embed.shape == (N_COND + 1 + CHUNK, HIDDEN)
    other_state = head.sample(condition, state=torch.randn(3, 5), generator=gen())
    assert not torch.allclose(sampled, other_state)


def test_state_token_groups_are_one_token_each_built_from_their_own_dims():
    head = randomize_output_layer(tiny_head(state_dim=7, state_token_sizes=(2, 3, 2)))
    assert head.pos_embed.shape == (N_COND + 3 + CHUNK, HIDDEN)
    assert head.state_embedder is None and [e.in_features for e in head.state_group_embedders] == [2, 3, 2]
    condition, _ = batch(2)
    state = torch.randn(2, 7, generator=gen(5))
    prefix = []
    head.blocks[0].register_forward_pre_hook(
        lambda _, args: prefix.append(args[0][:, N_COND : N_COND + 3].clone())
    )
    sampled = head.sample(condition, state=state, generator=gen(), num_inference_steps=1)
    moved = state.clone()
    moved[:, 2:5] += 1.0  # only the second group
    assert not torch.allclose(
        sampled, head.sample(condition, state=moved, generator=gen(), num_inference_steps=1)
    )
    unchanged, changed = prefix[0], prefix[1]
    assert torch.equal(unchanged[:, [0, 2]], changed[:, [0, 2]])
    assert not torch.allclose(unchanged[:, 1], changed[:, 1])
    for sizes, state_dim in (((2, 3), 7), ((7,), None)):
        with pytest.raises(ValueError, match="state_token_sizes"):
            tiny_head(state_dim=state_dim, state_token_sizes=sizes)


def test_state_dict_holds_only_the_network():
    head = tiny_head()
    assert list(head.buffers()) == []
    assert not any("scheduler" in key for key in head.state_dict())
    assert head.null_condition.shape == (1, COND_DIM)


def test_sample_is_deterministic_per_generator():
    head = randomize_output_layer(tiny_head())
    condition, _ = batch()
    first = head.sample(condition, generator=gen(0))
    assert torch.equal(first, head.sample(condition, generator=gen(0)))
    assert not torch.allclose(first, head.sample(condition, generator=gen(1)))


def test_padded_steps_do_not_change_the_loss():
    head = randomize_output_layer(tiny_head())
    condition, actions = batch()
    action_is_pad = torch.tensor([[False, False, True, True], [False, False, False, True]])
    garbage = actions.clone()
    garbage[action_is_pad] = 1e3 * torch.randn(int(action_is_pad.sum()), ACTION_DIM)

    masked = head.loss(condition, actions, action_is_pad, generator=gen())
    assert torch.equal(masked, head.loss(condition, garbage, action_is_pad, generator=gen()))
    # The mask must matter, and valid steps must still count.
    assert not torch.allclose(masked, head.loss(condition, actions, generator=gen()))
    changed_valid = actions.clone()
    changed_valid[0, 0] += 1.0
    assert not torch.allclose(masked, head.loss(condition, changed_valid, action_is_pad, generator=gen()))


def test_all_padded_gives_zero_loss_with_grad():
    head = randomize_output_layer(tiny_head())
    condition, actions = batch()
    loss = head.loss(condition, actions, torch.ones(2, CHUNK, dtype=torch.bool), generator=gen())
    assert loss.item() == 0.0 and loss.grad_fn is not None
    loss.backward()


def test_output_layer_is_zero_initialised():
    head = tiny_head()
    assert torch.count_nonzero(head.final_proj.weight) == 0 and torch.count_nonzero(head.final_proj.bias) == 0
    condition, actions = batch()
    eps = head(actions, torch.tensor([5, 70]), condition)
    assert torch.equal(eps, torch.zeros_like(eps))


def test_condition_dropout_uses_null_condition_only_in_train_mode():
    head = randomize_output_layer(tiny_head(condition_dropout=1.0))
    condition, actions = batch()
    other_condition = torch.randn_like(condition)

    head.train()
    dropped = head.loss(condition, actions, generator=gen())
    assert torch.equal(dropped, head.loss(other_condition, actions, generator=gen()))
    head.eval()
    kept = head.loss(condition, actions, generator=gen())
    assert not torch.allclose(kept, head.loss(other_condition, actions, generator=gen()))
    # Sampling never drops the condition, whatever the mode.
    head.train()
    assert not torch.allclose(
        head.sample(condition, generator=gen()), head.sample(other_condition, generator=gen())
    )


def test_ddim_runs_the_official_timesteps_and_ends_on_the_x0_estimate():
    head = randomize_output_layer(tiny_head())
    seen = []
    head.register_forward_pre_hook(lambda _, args: seen.append(args[1][0].item()))
    head.sample(batch()[0], generator=gen())
    assert seen == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]

    scheduler = head.sample_scheduler
    x, eps = torch.randn(1, CHUNK, ACTION_DIM), torch.randn(1, CHUNK, ACTION_DIM)
    alpha_bar = scheduler.alphas_cumprod[0]
    x0 = (x - (1 - alpha_bar).sqrt() * eps) / alpha_bar.sqrt()
    torch.testing.assert_close(scheduler.step(eps, 0, x, eta=0.0).prev_sample, x0)


def test_classifier_free_guidance():
    head = randomize_output_layer(tiny_head())
    with torch.no_grad():
        head.null_condition.normal_()
    condition, _ = batch()
    plain = head.sample(condition, generator=gen())
    # s = 1 is the conditional sample up to rounding: null + (cond - null) runs the batch of 2·B through the blocks,
    # whose matmuls round differently per CPU (1e-5 seen over 10 DDIM steps).
    torch.testing.assert_close(
        head.sample(condition, generator=gen(), guidance_scale=1.0), plain, atol=1e-4, rtol=1e-4
    )
    guided = head.sample(condition, generator=gen(), guidance_scale=3.0)
    assert guided.shape == plain.shape and torch.isfinite(guided).all()
    assert not torch.allclose(guided, plain)


def test_runs_in_float32_under_bf16_autocast():
    head = randomize_output_layer(tiny_head())
    condition, actions = batch()
    condition = condition.bfloat16()
    reference = head.sample(condition.float(), generator=gen())
    linear_dtypes = set()
    head.blocks[0].linear1.register_forward_hook(lambda _module, _args, out: linear_dtypes.add(out.dtype))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        sampled = head.sample(condition, generator=gen())
        loss = head.loss(condition, actions.bfloat16(), generator=gen())
    assert linear_dtypes == {torch.float32}
    assert sampled.dtype == torch.float32 and loss.dtype == torch.float32
    torch.testing.assert_close(sampled, reference)


def test_blocks_match_the_timm_dit_block():
    """Pre-LN, affine-free LayerNorm, tanh-GELU: the layout a converter maps qkv/proj/fc1/fc2 onto."""
    block = tiny_head().blocks[0].eval()
    x = torch.randn(2, 5, HIDDEN)
    with torch.no_grad():  # the configuration in which torch would take its fused fast path
        out = block(x)
        b, n, d = x.shape
        qkv = F.linear(
            F.layer_norm(x, (d,), eps=1e-6), block.self_attn.in_proj_weight, block.self_attn.in_proj_bias
        )
        q, k, v = qkv.reshape(b, n, 3, HEADS, d // HEADS).permute(2, 0, 3, 1, 4)
        attn = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, n, d)
        h = x + F.linear(attn, block.self_attn.out_proj.weight, block.self_attn.out_proj.bias)
        mlp = F.gelu(
            F.linear(F.layer_norm(h, (d,), eps=1e-6), block.linear1.weight, block.linear1.bias),
            approximate="tanh",
        )
        expected = h + F.linear(mlp, block.linear2.weight, block.linear2.bias)
    torch.testing.assert_close(out, expected)


def test_gradient_reaches_the_condition():
    head = randomize_output_layer(tiny_head())
    condition, actions = batch()
    condition.requires_grad_(True)
    head.loss(condition, actions, generator=gen()).backward()
    assert condition.grad is not None and condition.grad.abs().sum() > 0


def test_overfits_a_fixed_batch():
    head = tiny_head(condition_dropout=0.0, repeated_diffusion_steps=8)
    g = gen(0)
    condition = torch.randn(4, N_COND, COND_DIM, generator=g)
    actions = torch.rand(4, CHUNK, ACTION_DIM, generator=g) * 2 - 1
    optimizer = torch.optim.AdamW(head.parameters(), lr=2e-3)
    losses = []
    for _ in range(300):
        loss = head.loss(condition, actions, generator=g)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert sum(losses[-20:]) / 20 < losses[0] / 5

    head.eval()
    error = F.mse_loss(head.sample(condition, generator=gen(1)), actions)
    assert error < 0.1 * actions.var()


def test_visual_skip_tokens_are_prefix_tokens_that_change_the_chunk():
    head = randomize_output_layer(tiny_head(num_visual_tokens=3))
    condition, actions = batch(2)
    visual = torch.randn(2, 3, COND_DIM, generator=gen(7))
    assert head.pos_embed.shape == (N_COND + 3 + CHUNK, HIDDEN)
    sampled = head.sample(condition, visual=visual, generator=gen())
    moved = head.sample(condition, visual=visual.roll(1, 0), generator=gen())
    assert not torch.allclose(sampled, moved)
    assert torch.isfinite(head.loss(condition, actions, visual=visual, generator=gen()))
    for wrong in (None, visual[:, :2]):
        try:
            head.sample(condition, visual=wrong, generator=gen())
        except ValueError as err:
            assert "visual must be (B, 3, 16)" in str(err)
        else:
            raise AssertionError(f"visual of shape {None if wrong is None else wrong.shape} was accepted")


def test_sample_prediction_regresses_the_clean_chunk():
    # At initialisation the zero output layer predicts 0 everywhere, so the loss is the mean square of the target:
    # the clean actions for "sample", the drawn noise (mean square ≈ 1) for "epsilon".
    condition, actions = batch(4)
    sample_loss = tiny_head(prediction_type="sample").loss(condition, actions, generator=gen())
    assert torch.allclose(sample_loss, actions.pow(2).mean())
    epsilon_loss = tiny_head().loss(condition, actions, generator=gen())
    assert not torch.allclose(epsilon_loss, actions.pow(2).mean())
    try:
        tiny_head(prediction_type="v_prediction")
    except ValueError as err:
        assert "prediction_type must be one of ('epsilon', 'sample')" in str(err)
    else:
        raise AssertionError("an unknown prediction_type was accepted")


def test_clip_sample_keeps_every_sampled_action_in_the_normalised_range():
    condition, _ = batch(8)
    for prediction_type in ("epsilon", "sample"):
        kwargs = dict(prediction_type=prediction_type)
        with torch.no_grad():
            free = randomize_output_layer(tiny_head(**kwargs))
            free.final_proj.weight.mul_(8)
            clipped = randomize_output_layer(tiny_head(clip_sample=True, **kwargs))
            clipped.final_proj.weight.mul_(8)
        assert free.sample(condition, generator=gen()).abs().max() > 1.0, prediction_type
        assert clipped.sample(condition, generator=gen()).abs().max() <= 1.0, prediction_type


def test_instruction_tokens_condition_the_chunk_and_padded_ones_are_ignored():
    head = randomize_output_layer(tiny_head(num_instruction_tokens=4))
    condition, _ = batch(2)
    states = torch.randn(2, 4, COND_DIM, generator=gen(3))
    valid = torch.tensor([[True, True, False, False], [True, True, True, False]])
    sampled = head.sample(condition, instruction=(states, valid), generator=gen())
    other_words = states.clone()
    other_words[:, 0] += 1.0
    assert not torch.allclose(
        sampled, head.sample(condition, instruction=(other_words, valid), generator=gen())
    )
    padding_changed = states.clone()
    padding_changed[~valid] = 100.0
    same = head.sample(condition, instruction=(padding_changed, valid), generator=gen())
    assert torch.allclose(sampled, same, atol=1e-5)


def test_instruction_modulation_starts_as_the_plain_head_and_conditions_every_block():
    plain = randomize_output_layer(tiny_head(num_instruction_tokens=4))
    modulated = tiny_head(num_instruction_tokens=4, instruction_modulation=True)
    missing = modulated.load_state_dict(plain.state_dict(), strict=False).missing_keys
    assert missing and all(k.startswith(("modulation_embedder.", "block_modulations.")) for k in missing)
    condition, actions = batch(2)
    states = torch.randn(2, 4, COND_DIM, generator=gen(3))
    valid = torch.tensor([[True, True, False, False], [True, True, True, False]])
    sampled = plain.sample(condition, instruction=(states, valid), generator=gen())
    assert torch.allclose(sampled, modulated.sample(condition, instruction=(states, valid), generator=gen()))

    # With the instruction prefix tokens silenced, only the modulation can carry the instruction.
    with torch.no_grad():
        for head in (plain, modulated):
            head.instruction_embedder.weight.zero_()
        for linear in modulated.block_modulations:
            linear.weight.normal_(std=0.1)
    other_words = states.clone()
    other_words[:, 0] += 1.0
    for head, reads_instruction in ((plain, False), (modulated, True)):
        first = head.sample(condition, instruction=(states, valid), generator=gen())
        second = head.sample(condition, instruction=(other_words, valid), generator=gen())
        assert torch.allclose(first, second, atol=1e-6) != reads_instruction
    padding_changed = states.clone()
    padding_changed[~valid] = 100.0
    assert torch.allclose(
        modulated.sample(condition, instruction=(states, valid), generator=gen()),
        modulated.sample(condition, instruction=(padding_changed, valid), generator=gen()),
        atol=1e-5,
    )
    assert torch.isfinite(modulated.loss(condition, actions, instruction=(states, valid), generator=gen()))
    try:
        tiny_head(instruction_modulation=True)
    except ValueError as err:
        assert "instruction_modulation needs num_instruction_tokens > 0" in str(err)
    else:
        raise AssertionError("modulation without instruction tokens was accepted")
