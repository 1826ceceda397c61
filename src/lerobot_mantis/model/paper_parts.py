"""Public configs of the paper's pretrained parts, so the base preset can be built without any download.

A checkpoint of the base preset records these configs (``vlm_config``, ``sana_config``, ``vae_config``); with them
the policy is built from configs alone, on any device including ``meta``, and only the checkpoint's weights are read.
Sana's transformer config is ``dvf_head.SANA_600M_512PX_CONFIG``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from lerobot_mantis.model.backbone import MetaQueryTokens
from lerobot_mantis.model.dvf_head import SANA_600M_512PX_CONFIG

if TYPE_CHECKING:
    from lerobot_mantis.configuration_mantis import MantisConfig

# Rows of Qwen2.5-VL-3B's embedding matrix before the Mantis tokens are appended.
QWEN2_5_VL_BASE_VOCAB_SIZE = 151936

# config.json of Qwen/Qwen2.5-VL-3B-Instruct (the flat layout the hub stores; transformers nests it on load).
QWEN2_5_VL_3B_INSTRUCT_CONFIG: dict = {
    "architectures": ["Qwen2_5_VLForConditionalGeneration"],
    "model_type": "qwen2_5_vl",
    "attention_dropout": 0.0,
    "bos_token_id": 151643,
    "eos_token_id": 151645,
    "vision_start_token_id": 151652,
    "vision_end_token_id": 151653,
    "vision_token_id": 151654,
    "image_token_id": 151655,
    "video_token_id": 151656,
    "hidden_act": "silu",
    "hidden_size": 2048,
    "initializer_range": 0.02,
    "intermediate_size": 11008,
    "max_position_embeddings": 128000,
    "max_window_layers": 70,
    "num_attention_heads": 16,
    "num_hidden_layers": 36,
    "num_key_value_heads": 2,
    "rms_norm_eps": 1e-06,
    "rope_theta": 1000000.0,
    "rope_scaling": {"type": "mrope", "mrope_section": [16, 24, 24]},
    "sliding_window": 32768,
    "use_sliding_window": False,
    "tie_word_embeddings": True,
    "torch_dtype": "bfloat16",
    "use_cache": True,
    "vocab_size": QWEN2_5_VL_BASE_VOCAB_SIZE,
    "vision_config": {
        "depth": 32,
        "hidden_act": "silu",
        "hidden_size": 1280,
        "intermediate_size": 3420,
        "num_heads": 16,
        "in_chans": 3,
        "out_hidden_size": 2048,
        "patch_size": 14,
        "spatial_merge_size": 2,
        "spatial_patch_size": 14,
        "window_size": 112,
        "fullatt_block_indexes": [7, 15, 23, 31],
        "tokens_per_second": 2,
        "temporal_patch_size": 2,
    },
}

# vae/config.json of Efficient-Large-Model/Sana_600M_512px_diffusers, i.e. mit-han-lab/dc-ae-f32c32-sana-1.0-diffusers,
# with the argument names of diffusers' AutoencoderDC.
DC_AE_F32C32_SANA_CONFIG: dict = {
    "in_channels": 3,
    "latent_channels": 32,
    "attention_head_dim": 32,
    "encoder_block_types": [
        "ResBlock",
        "ResBlock",
        "ResBlock",
        "EfficientViTBlock",
        "EfficientViTBlock",
        "EfficientViTBlock",
    ],
    "decoder_block_types": [
        "ResBlock",
        "ResBlock",
        "ResBlock",
        "EfficientViTBlock",
        "EfficientViTBlock",
        "EfficientViTBlock",
    ],
    "encoder_block_out_channels": [128, 256, 512, 512, 1024, 1024],
    "decoder_block_out_channels": [128, 256, 512, 512, 1024, 1024],
    "encoder_layers_per_block": [2, 2, 2, 3, 3, 3],
    "decoder_layers_per_block": [3, 3, 3, 3, 3, 3],
    "encoder_qkv_multiscales": [[], [], [], [5], [5], [5]],
    "decoder_qkv_multiscales": [[], [], [], [5], [5], [5]],
    "downsample_block_type": "conv",
    "upsample_block_type": "interpolate",
    "decoder_norm_types": "rms_norm",
    "decoder_act_fns": "silu",
    "scaling_factor": 0.41407,
}


def paper_part_configs(config: MantisConfig) -> dict:
    """Config overrides that build the paper's Qwen2.5-VL-3B, Sana 600M and DC-AE from configs, as a saved
    checkpoint does: the embedding already holds the Mantis rows, so nothing is resized or downloaded."""
    tokens = MetaQueryTokens(
        config.num_latent_queries, config.num_gap_queries, config.max_gap, config.num_action_queries
    )
    return {
        "vlm_config": {
            **QWEN2_5_VL_3B_INSTRUCT_CONFIG,
            "vocab_size": QWEN2_5_VL_BASE_VOCAB_SIZE + len(tokens.all_tokens),
        },
        "base_vocab_size": QWEN2_5_VL_BASE_VOCAB_SIZE,
        "sana_config": dict(SANA_600M_512PX_CONFIG),
        "vae_config": dict(DC_AE_F32C32_SANA_CONFIG),
    }
