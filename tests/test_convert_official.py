"""mantis-convert-official on a synthetic checkpoint with the official key layout and tiny sizes.

The synthetic checkpoint is written the way the official code stores it: the backbone as transformers saves a
Qwen2.5-VL (with the 4.49 `visual.*` prefix), the connector/Sana/DC-AE under their official prefixes, and the
action head as a CogACT DiT (re-implemented below from the official module structure) whose forward is checked
against the plugin's head before it is exported. Converted weights must then reproduce the source policy exactly.
"""

import dataclasses
import json
import math

import pytest
import torch
import torch.nn.functional as F
from diffusers import ModelMixin
from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.factory import make_pre_post_processors
from lerobot.utils.constants import ACTION
from policy_fixtures import (
    FRONT,
    FRONT_SIZE,
    PRESETS,
    WRIST,
    WRIST_SIZE,
    inference_batch,
    tiny_config,
    train_batch,
)
from safetensors.torch import load_file, save_file
from torch import nn
from transformers import AutoProcessor, PreTrainedModel, Qwen2_5_VLForConditionalGeneration

from lerobot_mantis.model.shipped import local_vae_config
from lerobot_mantis.modeling_mantis import MantisPolicy
from lerobot_mantis.tools.convert_official import (
    convert_official,
    infer_architecture,
    load_action_stats,
    main,
    plugin_checkpoint,
    template_config,
)
from lerobot_mantis.tools.meta_policy import meta_policy

CAMERAS = {FRONT: (3, FRONT_SIZE, FRONT_SIZE), WRIST: (3, WRIST_SIZE, WRIST_SIZE)}
ACTION_MIN = torch.tensor([-1.0, -2.0, -0.5, 0.0])
ACTION_MAX = torch.tensor([1.0, 2.0, 1.5, 1.0])


class OfficialAttention(nn.Module):
    """timm's Attention(qkv_bias=True) as the official DiTBlock uses it."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x):
        b, n, d = x.shape
        q, k, v = self.qkv(x).reshape(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4).unbind(0)
        return self.proj(F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, n, d))


class OfficialBlock(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.attn = OfficialAttention(dim, heads)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.mlp = nn.Module()
        self.mlp.fc1, self.mlp.fc2 = nn.Linear(dim, 4 * dim), nn.Linear(4 * dim, dim)

    def forward(self, x):
        x = x + self.attn(self.norm1(x))
        return x + self.mlp.fc2(F.gelu(self.mlp.fc1(self.norm2(x)), approximate="tanh"))


class OfficialDiT(nn.Module):
    """The Mantis/CogACT DiT (models/action_model/models.py): [t + z tokens ; x tokens] + positions -> blocks."""

    def __init__(
        self, token_size: int, hidden: int, depth: int, heads: int, action_dim: int, chunk: int, queries: int
    ):
        super().__init__()
        self.chunk = chunk
        for name, in_features in (
            ("x_embedder", action_dim),
            ("history_embedder", action_dim),
            ("z_embedder", token_size),
        ):
            setattr(self, name, nn.Module())
            getattr(self, name).linear = nn.Linear(in_features, hidden)
        self.z_embedder.uncondition = nn.Parameter(torch.randn(1, token_size))
        self.t_embedder = nn.Module()
        self.t_embedder.mlp = nn.Sequential(nn.Linear(256, hidden), nn.SiLU(), nn.Linear(hidden, hidden))
        self.positional_embedding = nn.Parameter(torch.randn(chunk + queries, hidden) * hidden**-0.5)
        self.blocks = nn.ModuleList(OfficialBlock(hidden, heads) for _ in range(depth))
        self.final_layer = nn.Module()
        self.final_layer.norm_final = nn.LayerNorm(hidden, elementwise_affine=False, eps=1e-6)
        self.final_layer.linear = nn.Linear(hidden, action_dim)

    def forward(self, x, t, z):
        freqs = torch.exp(-math.log(10000) * torch.arange(128, dtype=torch.float32) / 128)
        args = t[:, None].float() * freqs[None]
        t_emb = self.t_embedder.mlp(torch.cat([torch.cos(args), torch.sin(args)], dim=-1))
        c = t_emb[:, None] + self.z_embedder.linear(z)
        x = torch.cat([c, self.x_embedder.linear(x)], dim=1) + self.positional_embedding
        for block in self.blocks:
            x = block(x)
        return self.final_layer.linear(self.final_layer.norm_final(x))[:, -self.chunk :]


def official_dit_from(head) -> OfficialDiT:
    """The official DiT holding `head`'s weights (its history_embedder keeps random, unused weights)."""
    blocks = head.blocks
    dit = OfficialDiT(
        head.condition_dim,
        head.pos_embed.shape[1],
        len(blocks),
        blocks[0].self_attn.num_heads,
        head.action_dim,
        head.chunk_size,
        head.num_condition_tokens,
    )
    with torch.no_grad():
        pairs = [
            (dit.x_embedder.linear, head.action_embedder),
            (dit.z_embedder.linear, head.condition_embedder),
            (dit.t_embedder.mlp[0], head.timestep_embedder.linear_1),
            (dit.t_embedder.mlp[2], head.timestep_embedder.linear_2),
            (dit.final_layer.linear, head.final_proj),
        ]
        for official, block in zip(dit.blocks, blocks, strict=True):
            pairs += [(official.attn.proj, block.self_attn.out_proj), (official.mlp.fc1, block.linear1)]
            pairs += [(official.mlp.fc2, block.linear2)]
            official.attn.qkv.weight.copy_(block.self_attn.in_proj_weight)
            official.attn.qkv.bias.copy_(block.self_attn.in_proj_bias)
        for official, ours in pairs:
            official.weight.copy_(ours.weight)
            official.bias.copy_(ours.bias)
        dit.z_embedder.uncondition.copy_(head.null_condition)
        dit.positional_embedding.copy_(head.pos_embed)
    return dit


def legacy_backbone_state(vlm, tmp_path) -> dict[str, torch.Tensor]:
    """The backbone as transformers 4.49 stored it: saved by transformers, the vision tower at `visual.*`."""
    folder = tmp_path / "qwen"
    vlm.save_pretrained(folder)
    state = load_file(folder / "model.safetensors")
    state = {k.replace("model.visual.", "visual.", 1): v for k, v in state.items()}
    state["lm_head.weight"] = state["model.embed_tokens.weight"].clone()
    return state


# The official action head (what an official checkpoint holds): the tiny preset's from-scratch fields turned off.
OFFICIAL_HEAD = dict(
    action_visual_skip=False,
    action_wrist_skip=False,
    action_instruction_tokens=0,
    action_instruction_source="last_layer",
    action_instruction_modulation=False,
    action_prediction_type="epsilon",
    action_clip_sample=False,
)


@pytest.fixture(scope="module")
def source():
    """The tiny policy whose weights go into the official layout; every action-head weight is made non-trivial."""
    torch.manual_seed(0)
    policy = MantisPolicy(tiny_config(**OFFICIAL_HEAD))
    with torch.no_grad():
        for param in policy.action_head.parameters():
            param.normal_(0.0, 0.2)
    return policy


@pytest.fixture(scope="module")
def official(source, tmp_path_factory):
    """(folder with the official model.safetensors, the state dict in it)."""
    tmp = tmp_path_factory.mktemp("official")
    head = source.action_head.eval()
    dit = official_dit_from(head)
    x = torch.randn(3, head.chunk_size, head.action_dim)
    t = torch.tensor([0, 42, 99])
    z = torch.randn(3, head.num_condition_tokens, head.condition_dim)
    with torch.no_grad():
        assert torch.allclose(dit(x, t, z), head(x, t, z), atol=1e-5)

    state = {
        f"model.mllm_backbone.{k}": v for k, v in legacy_backbone_state(source.backbone.vlm, tmp).items()
    }
    for prefix, module in (
        ("model.connector.", source.dvf_head.connector),
        ("model.transformer.", source.dvf_head.transformer),
        ("vae.", source.dvf_head.vae),
        ("model.policy_head.net.", dit),
    ):
        state.update({prefix + k: v.detach().clone().contiguous() for k, v in module.state_dict().items()})
    folder = tmp / "mantis"
    folder.mkdir()
    save_file(state, folder / "model.safetensors")
    return folder, state


@pytest.fixture(scope="module")
def converted(official, tmp_path_factory):
    out = tmp_path_factory.mktemp("converted") / "pretrained_model"
    stats = {"min": ACTION_MIN, "max": ACTION_MAX}
    convert_official(official[0], out, tiny_config(), stats, CAMERAS)
    return out


def test_synthetic_checkpoint_uses_the_official_names(official):
    keys = official[1].keys()
    for key in (
        "model.mllm_backbone.visual.patch_embed.proj.weight",
        "model.mllm_backbone.model.layers.0.self_attn.q_proj.weight",
        "model.mllm_backbone.model.embed_tokens.weight",
        "model.mllm_backbone.lm_head.weight",
        "model.connector.0.layers.0.self_attn.q_norm.gamma",
        "model.connector.1.weight",
        "model.connector.3.bias",
        "model.connector.4.weight",
        "model.transformer.caption_projection.linear_1.weight",
        "vae.encoder.conv_in.conv.weight",
        "model.policy_head.net.blocks.0.attn.qkv.weight",
        "model.policy_head.net.z_embedder.uncondition",
        "model.policy_head.net.t_embedder.mlp.2.weight",
        "model.policy_head.net.history_embedder.linear.weight",
    ):
        assert key in keys, key


def test_converted_policy_reproduces_the_source_exactly(source, converted):
    loaded = MantisPolicy.from_pretrained(converted)
    expected, got = source.state_dict(), loaded.state_dict()
    assert expected.keys() == got.keys()
    assert all(torch.equal(expected[k], got[k]) for k in expected)

    batch = train_batch(source.config)
    losses = []
    for policy in (source, loaded):
        policy.train()
        torch.manual_seed(7)
        loss, parts = policy.forward(batch)
        losses.append((loss, parts))
    assert torch.equal(losses[0][0], losses[1][0]) and losses[0][1] == losses[1][1]

    obs = inference_batch()
    actions = [
        p.predict_action_chunk(obs, generator=torch.Generator().manual_seed(3)) for p in (source, loaded)
    ]
    assert torch.equal(actions[0], actions[1])


def test_backbone_matches_transformers_own_loading_of_the_legacy_layout(
    source, official, converted, tmp_path
):
    folder = tmp_path / "qwen_legacy"
    folder.mkdir()
    prefix = "model.mllm_backbone."
    save_file(
        {k[len(prefix) :]: v for k, v in official[1].items() if k.startswith(prefix)},
        folder / "model.safetensors",
    )
    (folder / "config.json").write_text(source.backbone.vlm.config.to_json_string())
    reference = Qwen2_5_VLForConditionalGeneration.from_pretrained(folder).state_dict()
    got = MantisPolicy.from_pretrained(converted).backbone.vlm.state_dict()
    assert reference.keys() == got.keys()
    assert all(torch.equal(reference[k], got[k]) for k in reference)


def test_processors_carry_the_norm_stats_min_max(converted):
    pre, post = make_pre_post_processors(
        PreTrainedConfig.from_pretrained(converted), pretrained_path=str(converted)
    )
    assert torch.allclose(post(-torch.ones(1, 4)), ACTION_MIN[None])
    assert torch.allclose(post(torch.ones(1, 4)), ACTION_MAX[None])
    out = pre({FRONT: torch.rand(3, FRONT_SIZE, FRONT_SIZE), "task": "push", ACTION: ACTION_MAX.clone()})
    assert torch.allclose(out[ACTION], torch.ones(1, 4))
    config = json.loads((converted / "config.json").read_text())
    assert config["primary_camera"] == FRONT and config["wrist_camera"] == WRIST
    assert config["chunk_size"] == 4 and config["max_gap"] == 6 and config["use_dvf"] is True


def test_checkpoint_without_dvf_modules_converts_to_an_action_only_policy(source, official, tmp_path):
    folder = tmp_path / "trimmed"
    folder.mkdir()
    dropped = ("model.connector.", "model.transformer.", "vae.")
    save_file(
        {k: v for k, v in official[1].items() if not k.startswith(dropped)}, folder / "model.safetensors"
    )
    config = convert_official(
        folder, tmp_path / "out", tiny_config(), {"min": ACTION_MIN, "max": ACTION_MAX}, CAMERAS
    )
    assert config.use_dvf is False
    loaded = MantisPolicy.from_pretrained(tmp_path / "out")
    assert loaded.dvf_head is None
    obs = inference_batch()
    actions = [
        p.predict_action_chunk(obs, generator=torch.Generator().manual_seed(5)) for p in (source, loaded)
    ]
    assert torch.equal(actions[0], actions[1])


@pytest.mark.parametrize(
    ("edit", "error", "match"),
    [
        (
            lambda s: s.update({"model.policy_head.net.blocks.0.attn.extra": torch.zeros(1)}),
            KeyError,
            "attn.extra",
        ),
        (lambda s: s.update({"model.unknown.weight": torch.zeros(1)}), KeyError, "model.unknown.weight"),
        (lambda s: s.pop("model.transformer.proj_out.weight"), ValueError, "missing.*proj_out"),
        (
            lambda s: s.update({"model.connector.1.weight": torch.zeros(3, 3)}),
            ValueError,
            r"dvf_head.connector.1.weight: \(3, 3\)",
        ),
    ],
)
def test_checkpoints_that_do_not_fit_are_rejected_with_the_key(official, tmp_path, edit, error, match):
    state = dict(official[1])
    edit(state)
    save_file(state, tmp_path / "model.safetensors")
    with pytest.raises(error, match=match):
        convert_official(
            tmp_path, tmp_path / "out", tiny_config(), {"min": ACTION_MIN, "max": ACTION_MAX}, CAMERAS
        )


def test_architecture_is_read_from_the_shapes():
    """An ALOHA-style checkpoint: max_gap 25 (152032 rows), chunk 25, DiT-L, 7-D actions."""
    meta = {"device": "meta"}
    state = {
        "backbone.vlm.model.language_model.embed_tokens.weight": torch.empty(151936 + 11 + 8 + 77, 8, **meta),
        "action_head.action_embedder.weight": torch.empty(1024, 7, **meta),
        "action_head.pos_embed": torch.empty(6 + 25, 1024, **meta),
        **{f"action_head.blocks.{i}.linear1.weight": torch.empty(1, **meta) for i in range(24)},
    }
    values = infer_architecture(state, tiny_config(), base_vocab_size=151936)
    assert values == {
        "action_head_hidden_size": 1024,
        "action_head_num_layers": 24,
        "chunk_size": 25,
        "n_action_steps": 4,
        "use_dvf": False,
        "max_gap": 25,
        **OFFICIAL_HEAD,  # whatever the template (here the tiny preset) says
    }


def test_norm_stats_entry_is_required(tmp_path):
    path = tmp_path / "norm_stats.json"
    path.write_text(json.dumps({"libero_spatial": {"action": {"min": [0.0] * 7, "max": [1.0] * 7}}}))
    assert load_action_stats(path, "libero_spatial")["max"].shape == (7,)
    with pytest.raises(KeyError, match=r"'aloha' is not in .*libero_spatial"):
        load_action_stats(path, "aloha")


@pytest.mark.parametrize(
    ("unnorm_key", "flags", "binarised"),
    [
        ("fetch", [], False),
        ("libero_goal", [], True),  # the official LIBERO wrapper's post-processing
        ("libero_goal", ["--no-binarize-gripper"], False),
        ("fetch", ["--binarize-gripper"], True),
    ],
)
def test_cli_writes_the_folder_and_chooses_the_gripper_command(
    official, tmp_path, unnorm_key, flags, binarised
):
    stats = tmp_path / "norm_stats.json"
    stats.write_text(
        json.dumps({unnorm_key: {"action": {"min": ACTION_MIN.tolist(), "max": ACTION_MAX.tolist()}}})
    )
    out = tmp_path / "pretrained_model"
    argv = [str(official[0]), "--output", str(out), "--norm-stats", str(stats), "--unnorm-key", unnorm_key]
    argv += [
        "--preset",
        str(PRESETS / "mantis_tiny.json"),
        "--camera",
        f"{FRONT}={FRONT_SIZE}",
        "--camera",
        f"{WRIST}={WRIST_SIZE}",
        *flags,
    ]
    assert main(argv) == 0
    assert {p.name for p in out.iterdir()} >= {
        "config.json",
        "model.safetensors",
        "policy_preprocessor.json",
        "policy_postprocessor.json",
    }
    _, post = make_pre_post_processors(PreTrainedConfig.from_pretrained(out), pretrained_path=str(out))
    # The gripper's range is [0, 1]: normalised +0.2 / -0.2 un-normalise to 0.6 / 0.4, either side of 0.5.
    actions = post(torch.tensor([[0.0, 0.0, 0.0, 0.2], [0.0, 0.0, 0.0, -0.2]]))
    expected_gripper = torch.tensor([-1.0, 1.0]) if binarised else torch.tensor([0.6, 0.4])
    assert torch.allclose(actions[:, -1], expected_gripper)
    assert torch.allclose(actions[:, :-1], ((ACTION_MIN + ACTION_MAX) / 2)[:-1].expand(2, -1))


def test_reload_needs_no_base_weights(converted, monkeypatch):
    """With vlm/sana/vae configs recorded, no from_pretrained of a base model runs (and the hub is offline)."""

    def refuse(*args, **kwargs):
        raise AssertionError(f"from_pretrained called with {args[:1]}")

    for cls in (PreTrainedModel, ModelMixin, AutoProcessor):
        monkeypatch.setattr(cls, "from_pretrained", classmethod(refuse))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    assert MantisPolicy.from_pretrained(converted).dvf_head is not None
    # Names of pretrained parts next to their configs: the configs win.
    config = tiny_config(sana_name="Efficient-Large-Model/Sana_600M_512px_diffusers")
    config.vae_config = local_vae_config(
        config.vae_name
    )  # the shipped DC-AE's config, as a checkpoint records it
    config.vae_name = config.sana_name
    config.vlm_name = "Qwen/Qwen2.5-VL-3B-Instruct"
    MantisPolicy(config)


@pytest.mark.slow
def test_paper_scale_official_layout_converts_on_the_meta_device():
    """Mantis-Base's layout at full size, as meta tensors: Qwen2.5-VL-3B under the transformers 4.49 names, the
    12-layer connector, Sana 600M, DC-AE f32c32 and a CogACT DiT-L; 151975 embedding rows (151936 + 39)."""
    config = template_config(json.loads((PRESETS / "mantis_base.json").read_text()))
    cameras = {"observation.images.image": (3, 512, 512), "observation.images.image2": (3, 256, 256)}
    source = meta_policy(
        dataclasses.replace(
            config,
            input_features={key: PolicyFeature(FeatureType.VISUAL, shape) for key, shape in cameras.items()},
            output_features={ACTION: PolicyFeature(FeatureType.ACTION, (7,))},
        )
    )
    official = {}
    for key, tensor in source.backbone.vlm.state_dict().items():
        if key != "lm_head.weight":  # tied: save_pretrained stores the embedding only
            legacy = key.replace("model.visual.", "visual.", 1).replace("model.language_model.", "model.", 1)
            official[f"model.mllm_backbone.{legacy}"] = tensor
    dvf = source.dvf_head
    for prefix, module in (
        ("model.connector.", dvf.connector),
        ("model.transformer.", dvf.transformer),
        ("vae.", dvf.vae),
    ):
        official.update({prefix + k: v for k, v in module.state_dict().items()})
    with torch.device("meta"):
        dit = OfficialDiT(token_size=2048, hidden=1024, depth=24, heads=16, action_dim=7, chunk=4, queries=6)
    official.update({f"model.policy_head.net.{k}": v for k, v in dit.state_dict().items()})
    assert official["model.mllm_backbone.model.embed_tokens.weight"].shape == (151975, 2048)

    stats = {"min": torch.zeros(7), "max": torch.ones(7)}
    state, converted = plugin_checkpoint(official, config, stats, cameras)
    assert (converted.max_gap, converted.chunk_size, converted.action_head_num_layers) == (6, 4, 24)
    assert (converted.connector_num_layers, converted.base_vocab_size, converted.dtype) == (
        12,
        151936,
        "bfloat16",
    )
    assert converted.vlm_config["vocab_size"] == 151975 and converted.use_dvf
    assert (
        sum(t.numel() for t in state.values()) == sum(t.numel() for t in official.values()) - 1024 * 7 - 1024
    )
