"""DVF head and connector: shapes, freezing, flawed-DVF, padding mask, flow-matching maths, overfitting."""

import json
import math
from pathlib import Path

import pytest
import torch

from lerobot_mantis.configuration_mantis import PAPER_SANA
from lerobot_mantis.model.connector import Connector
from lerobot_mantis.model.dvf_head import (
    SANA_600M_512PX_CONFIG,
    DVFHead,
)
from lerobot_mantis.tools.pretrain_dcae import TINY_VAE_CONFIG

COND_DIM, CAPTION, IMAGE = 64, 128, 64
B, NV, NQ = 3, 10, 6
TINY_PRESET = json.loads((Path(__file__).parents[1] / "configs" / "policy" / "mantis_tiny.json").read_text())


def tiny_sana_config(caption_channels: int) -> dict:
    """The tiny preset's random-init Sana (4 layers, width 256) for another caption width."""
    return {**TINY_PRESET["sana_config"], "caption_channels": caption_channels}


def tiny_vae_config() -> dict:
    """The tiny preset's DC-AE architecture (f8, 32 latent channels), random-init."""
    return TINY_VAE_CONFIG


def make_head(seed: int = 0, **kwargs) -> DVFHead:
    torch.manual_seed(seed)
    return DVFHead(
        COND_DIM,
        connector_layers=2,
        connector_heads=4,
        connector_intermediate=128,
        sana_config=tiny_sana_config(CAPTION),
        vae_config=tiny_vae_config(),
        image_size=IMAGE,
        **kwargs,
    )


def make_batch(seed: int = 1, b: int = B):
    g = torch.Generator().manual_seed(seed)
    visual = torch.randn(b, NV, COND_DIM, generator=g)
    queries = torch.randn(b, NQ, COND_DIM, generator=g)
    images = torch.rand(b, 3, IMAGE, IMAGE, generator=g)
    return visual, queries, images


def gen(seed: int = 7) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def trainable(dvf: DVFHead):
    return [p for p in dvf.parameters() if p.requires_grad]


def test_shapes_of_encode_condition_loss_sample_decode():
    dvf = make_head()
    visual, queries, _ = make_batch()
    latents = dvf.encode_target(torch.rand(B, 3, 80, 96))  # resize + center crop to 64x64
    assert latents.shape == (B, 32, 8, 8) and latents.dtype == torch.float32
    assert (dvf.latent_channels, dvf.latent_size) == (32, 8)

    cond = dvf.condition(visual, queries)
    assert cond.shape == (B, NV + NQ, CAPTION)

    loss = dvf.loss(visual, queries, latents, generator=gen())
    assert loss.ndim == 0 and torch.isfinite(loss)

    sampled = dvf.sample(visual, queries, num_inference_steps=2, generator=gen())
    assert sampled.shape == latents.shape and torch.isfinite(sampled).all()
    images = dvf.decode(sampled)
    assert images.shape == (B, 3, IMAGE, IMAGE)
    assert images.min() >= 0.0 and images.max() <= 1.0


def test_vae_is_frozen_and_encode_runs_without_grad():
    dvf = make_head().train()
    visual, queries, images = make_batch()
    assert not dvf.vae.training
    assert not any(p.requires_grad for p in dvf.vae.parameters())
    assert trainable(dvf) and all(
        not name.startswith("vae.") for name, p in dvf.named_parameters() if p.requires_grad
    )

    grad_modes = []
    hook = dvf.vae.encoder.register_forward_hook(lambda *_: grad_modes.append(torch.is_grad_enabled()))
    latents = dvf.encode_target(images.requires_grad_())
    hook.remove()
    assert grad_modes == [False] and not latents.requires_grad

    vae_before = {k: v.clone() for k, v in dvf.vae.state_dict().items()}
    sana_before = dvf.transformer.proj_out.weight.detach().clone()
    opt = torch.optim.AdamW(trainable(dvf), lr=1e-2, weight_decay=0.1)
    dvf.loss(visual, queries, latents, generator=gen()).backward()
    assert all(p.grad is None for p in dvf.vae.parameters())
    opt.step()
    for key, value in dvf.vae.state_dict().items():
        assert torch.equal(value, vae_before[key]), key
    assert not torch.equal(dvf.transformer.proj_out.weight, sana_before)  # the step did update the head


def test_flawed_dvf_drops_visual_tokens_from_the_connector_input():
    visual, queries, images = make_batch()
    other_visual = torch.randn_like(visual)

    full = make_head(residual=True)
    latents = full.encode_target(images)
    sequence = full.connector_input(visual, queries)
    assert sequence.shape[1] == NV + NQ
    assert torch.equal(sequence[:, :NV], visual) and torch.equal(sequence[:, NV:], queries)
    assert full.loss(visual, queries, latents, generator=gen()) != full.loss(
        other_visual, queries, latents, generator=gen()
    )

    flawed = make_head(residual=False)
    assert flawed.connector_input(visual, queries).shape[1] == NQ
    assert flawed.condition(visual, queries).shape == (B, NQ, CAPTION)
    reference = flawed.loss(visual, queries, latents, generator=gen())
    assert torch.equal(reference, flawed.loss(other_visual, queries, latents, generator=gen()))
    assert torch.equal(reference, flawed.loss(None, queries, latents, generator=gen()))


def test_padded_targets_do_not_change_the_loss():
    dvf = make_head()
    visual, queries, images = make_batch()
    latents = dvf.encode_target(images)
    is_pad = torch.tensor([False, True, False])

    garbage = latents.clone()
    garbage[1] = float("nan")
    other = latents.clone()
    other[1] = 1e3 * torch.randn_like(other[1])
    masked = dvf.loss(visual, queries, latents, target_is_pad=is_pad, generator=gen())
    assert torch.isfinite(masked)
    assert torch.equal(masked, dvf.loss(visual, queries, garbage, target_is_pad=is_pad, generator=gen()))
    assert torch.equal(masked, dvf.loss(visual, queries, other, target_is_pad=is_pad, generator=gen()))
    assert masked != dvf.loss(visual, queries, latents, generator=gen())  # the mask does something

    none_valid = dvf.loss(
        visual, queries, garbage, target_is_pad=torch.ones(B, dtype=torch.bool), generator=gen()
    )
    assert none_valid.item() == 0.0 and none_valid.grad_fn is not None
    none_valid.backward()


def test_loss_is_rectified_flow_over_1000_uniform_sigmas():
    b = 8
    dvf = make_head()
    visual, queries, images = make_batch(b=b)
    latents = dvf.encode_target(images)
    loss = dvf.loss(visual, queries, latents, generator=gen(3))

    g = gen(3)  # same draw order as the head: u for the sigma index, then the noise
    u = torch.rand(b, generator=g)
    noise = torch.randn(latents.shape, generator=g)
    index = torch.floor(1000 * u)
    sigma = (1000 - index) / 1000  # sigmas 1.0, 0.999, ..., 0.001 (shift 1); timestep 1000 sigma
    s = sigma.view(b, 1, 1, 1)
    pred = dvf.transformer(
        hidden_states=(1 - s) * latents + s * noise,
        timestep=1000 * sigma,
        encoder_hidden_states=dvf.condition(visual, queries),
    ).sample
    expected = torch.mean((pred - (noise - latents)) ** 2)
    torch.testing.assert_close(loss, expected, rtol=1e-6, atol=1e-7)


def test_connector_is_bidirectional_with_per_head_qk_norm_after_rope():
    torch.manual_seed(0)
    connector = Connector(COND_DIM, CAPTION, num_layers=2, num_heads=4, num_kv_heads=2, intermediate_size=128)
    x = torch.randn(2, 9, COND_DIM)
    changed = x.clone()
    changed[:, -1] += 1.0
    assert not torch.allclose(connector(x)[:, 0], connector(changed)[:, 0])

    attn = connector.encoder.layers[0].self_attn
    head_dim = COND_DIM // 4
    assert attn.q_norm.gamma.shape == (4, 1, head_dim) and attn.k_norm.gamma.shape == (2, 1, head_dim)
    assert attn.q_proj.bias is not None and attn.k_proj.bias is not None and attn.v_proj.bias is not None

    # Hand-written reference with random gammas: the norm after RoPE differs from the norm before it.
    with torch.no_grad():
        attn.q_norm.gamma.uniform_(0.5, 1.5)
        attn.k_norm.gamma.uniform_(0.5, 1.5)
        cos, sin = connector.encoder.rotary_emb(x, torch.arange(9)[None])

        def heads(proj, n):
            return proj(x).view(2, 9, n, head_dim).transpose(1, 2)

        def rope(t):
            half = t.shape[-1] // 2
            rotated = torch.cat([-t[..., half:], t[..., :half]], dim=-1)
            return t * cos[:, None] + rotated * sin[:, None]

        def qk_norm(t, gamma):
            return t / t.norm(dim=-1, keepdim=True) * gamma * math.sqrt(head_dim)

        q = qk_norm(rope(heads(attn.q_proj, 4)), attn.q_norm.gamma)
        k = qk_norm(rope(heads(attn.k_proj, 2)), attn.k_norm.gamma).repeat_interleave(2, dim=1)
        v = heads(attn.v_proj, 2).repeat_interleave(2, dim=1)
        weights = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(head_dim), dim=-1)  # no mask
        expected = attn.o_proj((weights @ v).transpose(1, 2).reshape(2, 9, COND_DIM))
        actual, _ = attn(x, position_embeddings=(cos, sin))
    torch.testing.assert_close(actual, expected, rtol=1e-4, atol=1e-5)


def test_connector_init_and_official_key_layout():
    torch.manual_seed(0)
    connector = Connector(256, 256, num_layers=1, num_heads=4, intermediate_size=512)
    assert torch.equal(connector.final_norm.weight, torch.full((256,), math.sqrt(5.5)))
    for module in connector.modules():
        if isinstance(module, torch.nn.Linear):
            assert abs(module.weight.std().item() - 0.014) < 0.0015
            assert module.bias is None or not module.bias.any()
    keys = set(connector.state_dict())
    assert {
        "0.layers.0.self_attn.q_norm.gamma",
        "0.layers.0.mlp.gate_proj.weight",
        "1.weight",
        "1.bias",
    } <= keys
    assert {"3.weight", "3.bias", "4.weight"} <= keys and not any(
        k.startswith(("2.", "0.norm")) for k in keys
    )


def test_paper_scale_sizes_on_meta_device():
    from diffusers import SanaTransformer2DModel

    with torch.device("meta"):
        connector = Connector(2048, 2304)  # paper defaults: 12 layers, 32/32 heads, intermediate 8192
        sana = SanaTransformer2DModel(**SANA_600M_512PX_CONFIG)
    assert 0.80e9 < sum(p.numel() for p in connector.parameters()) < 0.83e9
    assert 0.58e9 < sum(p.numel() for p in sana.parameters()) < 0.60e9


def test_gradient_reaches_query_states_and_visual_tokens():
    dvf = make_head()
    visual, queries, images = make_batch()
    visual.requires_grad_()
    queries.requires_grad_()
    dvf.loss(visual, queries, dvf.encode_target(images), generator=gen()).backward()
    assert queries.grad is not None and queries.grad.abs().sum() > 0
    assert visual.grad is not None and visual.grad.abs().sum() > 0


def test_bf16_backbone_states_under_autocast():
    dvf = make_head()
    visual, queries, images = make_batch()
    queries = queries.bfloat16().requires_grad_()
    latents = dvf.encode_target(images)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss = dvf.loss(visual.bfloat16(), queries, latents, generator=gen())
        sampled = dvf.sample(visual.bfloat16(), queries, 2, generator=gen())
    loss.backward()
    assert loss.dtype == torch.float32 and torch.isfinite(loss)
    assert queries.grad is not None and sampled.dtype == torch.float32 and torch.isfinite(sampled).all()


def counted(forward, calls: list):
    def wrapper(*args, **kwargs):
        calls.append(forward)
        return forward(*args, **kwargs)

    return wrapper


def test_gradient_checkpointing_gives_the_same_loss_and_gradients():
    visual, queries, images = make_batch()
    grads = []
    for flag in (False, True):
        dvf = make_head(gradient_checkpointing=flag).train()
        calls = []
        for block in (dvf.connector.encoder.layers[0], dvf.transformer.transformer_blocks[0]):
            block.forward = counted(block.forward, calls)
        loss = dvf.loss(visual, queries, dvf.encode_target(images), generator=gen())
        loss.backward()
        assert len(calls) == (4 if flag else 2)  # checkpointed blocks run again in backward
        grads.append((loss.detach(), [p.grad.clone() for p in trainable(dvf)]))
    torch.testing.assert_close(grads[0][0], grads[1][0])
    for a, b in zip(grads[0][1], grads[1][1], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)


def test_pretrained_source_fails_clearly_offline():
    with pytest.raises(OSError, match="tiny preset"):
        DVFHead(COND_DIM, sana_pretrained=PAPER_SANA, vae_config=tiny_vae_config())
    with pytest.raises(ValueError, match="exactly one"):
        DVFHead(COND_DIM, vae_config=tiny_vae_config())


def test_tiny_head_overfits_one_fixed_batch():
    dvf = make_head().train()
    visual, queries, images = make_batch()
    latents = dvf.encode_target(images)
    opt = torch.optim.AdamW(trainable(dvf), lr=1e-3)
    losses = []
    for _ in range(80):
        # Fixed batch and fixed (sigma, noise) draw, so the objective is deterministic and can be memorised.
        loss = dvf.loss(visual, queries, latents, generator=gen(11))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
        if losses[-1] < losses[0] / 5:
            break
    assert losses[-1] < losses[0] / 5, losses
