"""The base preset (configs/policy/mantis_base.json) at its real widths and image sizes on CPU: a lerobot-train step,
select_action in every inference mode, and the FSDP wrap classes docs/training.md names.

Every part has its real width: Qwen2.5-VL-3B's 1280-wide ViT and 2048-wide LLM with the 151 936-row vocabulary plus
the Mantis rows (the offline tokenizer at Qwen's ids), the 2048 x 8192 connector, Sana 600M's 1152-wide blocks, the
1024-wide DiT and DC-AE f32c32's channels and 32x compression, on 512 / 256 px cameras and the 512 px DVF target.
Depth is reduced: two ViT blocks (one windowed, one full attention), one block of every other stack, and one DC-AE
block per stage from the second on (the real DC-AE takes 31 s per 512 px frame on this CPU). It runs in float32:
without AVX512-BF16 a CPU emulates bfloat16 (matmuls 7x, convolutions 100-600x slower here), so the preset's bf16
runs on a GPU, in `scripts/gpu_check.sh` (`benchmarks/base_preset_real_width.py --dtype bfloat16 --device cuda`).
"""

import re
import sys
from pathlib import Path

import pytest
import torch
from policy_fixtures import tiny_config

from lerobot_mantis.model.offline_processor import build_offline_processor
from lerobot_mantis.model.paper_parts import QWEN2_5_VL_3B_INSTRUCT_CONFIG, QWEN2_5_VL_BASE_VOCAB_SIZE
from lerobot_mantis.modeling_mantis import MantisPolicy

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from base_preset_real_width import (  # noqa: E402
    ACTION_DIM,
    FINETUNE_PREFIXES,
    base_config,
    observation,
    select_actions,
    train_batch,
    train_steps,
)

TRAINING_DOC = Path(__file__).resolve().parents[1] / "docs" / "training.md"
VAE_BLOCKS = [0, 1, 1, 1, 1, 1]


@pytest.fixture(scope="module")
def policy() -> MantisPolicy:
    torch.manual_seed(0)
    return MantisPolicy(base_config("float32", "reduced", VAE_BLOCKS))


def widths(policy: MantisPolicy) -> dict:
    """The widths and sizes the real parts have, read off the built modules."""
    vlm = policy.backbone.vlm.model
    sana = policy.dvf_head.transformer
    return {
        "embedding": tuple(vlm.language_model.embed_tokens.weight.shape),
        "LLM MLP": vlm.language_model.layers[0].mlp.gate_proj.weight.shape[0],
        "ViT": vlm.visual.blocks[0].mlp.gate_proj.weight.shape[::-1],
        "primary tokens": policy.backbone.num_primary_tokens,
        "connector MLP": policy.dvf_head.connector.encoder.layers[0].mlp.gate_proj.weight.shape[0],
        "Sana": sana.transformer_blocks[0].attn1.to_q.weight.shape[0],
        "latent": (policy.dvf_head.latent_channels, policy.dvf_head.latent_size),
        "DC-AE channels": tuple(policy.dvf_head.vae.config.encoder_block_out_channels),
        "action head": policy.action_head.pos_embed.shape[1],
    }


def test_a_lerobot_train_step_at_real_widths_gives_finite_losses_and_trains_exactly_the_finetune_parameters(
    policy,
):
    assert widths(policy) == {
        "embedding": (QWEN2_5_VL_BASE_VOCAB_SIZE + 39, 2048),
        "LLM MLP": 11008,
        "ViT": (1280, 3420),
        "primary tokens": 18 * 18,  # 512 px resized to 504 px: 36 x 36 patches of 14 px, merged 2 x 2
        "connector MLP": 8192,
        "Sana": 1152,
        "latent": (32, 16),
        "DC-AE channels": (128, 256, 512, 512, 1024, 1024),
        "action head": 1024,
    }
    assert policy.config.gradient_checkpointing and policy.backbone.vlm.is_gradient_checkpointing
    frozen_vit_in_graph = []
    hook = policy.backbone.vlm.model.visual.register_forward_hook(
        lambda module, args, out: frozen_vit_in_graph.append(out.pooler_output.requires_grad)
    )
    # AdamW's two float32 states of these 0.5 B parameters would take the test past 11 GB: the gradients are read
    # as AdamW gets them and then released (the update itself is the same code at any width, see
    # test_training_stages.py); the benchmark runs the whole step.
    result = train_steps(policy, train_batch(policy.config, batch_size=1), update=False)
    hook.remove()

    assert torch.isfinite(
        torch.tensor([result.loss, result.outputs["loss_action"], result.outputs["loss_dvf"]])
    ).all()
    trained = {name for name, _ in policy.named_parameters() if name.startswith(FINETUNE_PREFIXES)}
    assert result.with_grad == trained
    assert any(name.startswith("backbone.vlm.model.visual.") for name, _ in policy.named_parameters())
    assert result.finite_grads
    # The [LAT] rows moved (through the DVF loss); the 151 936 text rows and [GAP] rows are frozen in finetune.
    assert result.moved_rows > 0 and result.frozen_rows_zero
    assert frozen_vit_in_graph == [False]  # the frozen ViT is outside backward


def test_select_action_at_real_widths_in_every_inference_mode(policy):
    obs = observation(train_batch(policy.config, batch_size=1, seed=1))
    actions = select_actions(policy, obs)
    assert list(actions) == ["chunk", "temporal_ensemble", "adaptive"]
    for mode, (action, _) in actions.items():
        assert action.shape == (1, ACTION_DIM) and action.dtype == torch.float32, mode
        assert torch.isfinite(action).all(), mode


def readme_fsdp_classes(text: str) -> list[str]:
    """The layer classes the FSDP recipe of docs/training.md passes to --fsdp_transformer_layer_cls_to_wrap."""
    found = re.findall(r"--fsdp_transformer_layer_cls_to_wrap=([\w,]+)", text)
    assert len(found) == 1, "docs/training.md should name the FSDP wrap classes once"
    return found[0].split(",")


def test_the_readme_fsdp_wrap_classes_are_module_classes_of_the_base_policy(policy):
    names = readme_fsdp_classes(TRAINING_DOC.read_text())
    classes = {type(module).__name__ for module in policy.modules()}
    assert not set(names) - classes, f"not module classes of the base policy: {sorted(set(names) - classes)}"
    assert sorted(names) == sorted(MantisPolicy._fsdp_wrap_modules)


def test_the_offline_tokenizer_takes_the_special_token_ids_of_qwen2_5_vl():
    config = QWEN2_5_VL_3B_INSTRUCT_CONFIG
    tokenizer = build_offline_processor(
        QWEN2_5_VL_BASE_VOCAB_SIZE, 3136, 12544, config["image_token_id"]
    ).tokenizer
    ids = tokenizer.convert_tokens_to_ids(
        ["<|vision_start|>", "<|vision_end|>", "<|image_pad|>", "<|video_pad|>"]
    )
    assert ids == [
        config[key]
        for key in ("vision_start_token_id", "vision_end_token_id", "image_token_id", "video_token_id")
    ]
    assert (tokenizer.eos_token_id, len(tokenizer)) == (config["eos_token_id"], 151665)  # as Qwen's tokenizer


def test_a_processor_whose_image_token_differs_from_the_backbone_is_refused(tmp_path):
    # Its image features would replace no prompt token: the LLM would silently never see the images.
    build_offline_processor(QWEN2_5_VL_BASE_VOCAB_SIZE, 3136, 12544, image_token_id=151655).save_pretrained(
        tmp_path
    )
    with pytest.raises(ValueError, match=r"<\|image_pad\|> at id 151655 but the backbone's config expects 5"):
        MantisPolicy(tiny_config(processor_name=str(tmp_path)))
