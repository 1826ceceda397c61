"""Connector between the VLM and the DVF head (Mantis "C").

A bidirectional Qwen2-style transformer encoder followed by an MLP projector into Sana's caption space:

    Connector = Sequential(
        0: ConnectorEncoder  (N pre-norm Qwen2 layers, no mask, 1-D RoPE over 0..L-1, QK-norm after RoPE,
                              no final norm)
        1: Linear(hidden -> out)
        2: GELU(tanh)
        3: Linear(out -> out)
        4: Qwen2RMSNorm(out, eps 1e-5), weight initialised to sqrt(5.5)
    )

Key layout and converter mapping. The module indices and names are the official ones, so the official state
dict (``model.connector.*``) loads after replacing only the prefix:

    official                                           this module (e.g. under ``dvf.connector.``)
    connector.0.layers.N.self_attn.{q,k,v}_proj.*      0.layers.N.self_attn.{q,k,v}_proj.*   (with bias)
    connector.0.layers.N.self_attn.o_proj.weight       0.layers.N.self_attn.o_proj.weight
    connector.0.layers.N.self_attn.{q,k}_norm.gamma    0.layers.N.self_attn.{q,k}_norm.gamma  (heads, 1, head_dim)
    connector.0.layers.N.mlp.{gate,up,down}_proj.weight 0.layers.N.mlp.{gate,up,down}_proj.weight
    connector.0.layers.N.{input,post_attention}_layernorm.weight  (same)
    connector.1.{weight,bias}, connector.3.{weight,bias}, connector.4.weight   1.*, 3.*, 4.weight

The RoPE tables are non-persistent buffers, so they are in neither state dict.
``Connector.encoder`` and ``Connector.final_norm`` name the parts for readers.
"""

from __future__ import annotations

import math
from functools import partial

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint
from transformers.models.qwen2.modeling_qwen2 import (
    ALL_ATTENTION_FUNCTIONS,
    Qwen2Attention,
    Qwen2Config,
    Qwen2DecoderLayer,
    Qwen2RMSNorm,
    Qwen2RotaryEmbedding,
    apply_rotary_pos_emb,
    eager_attention_forward,
)

FINAL_NORM_INIT = math.sqrt(5.5)


class MultiHeadRMSNorm(nn.Module):
    """Per-head QK-norm: L2-normalise each head vector, scale by a learnable per-head gamma and sqrt(head_dim)."""

    def __init__(self, head_dim: int, num_heads: int):
        super().__init__()
        self.scale = head_dim**0.5
        self.gamma = nn.Parameter(torch.ones(num_heads, 1, head_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # x: (B, heads, L, head_dim); the normalisation runs in float32 for bf16 stability.
        return (F.normalize(x.float(), dim=-1) * self.gamma.float() * self.scale).to(x.dtype)


class BidirectionalQwen2Attention(Qwen2Attention):
    """Qwen2 attention without any mask (is_causal False), with QK-norm applied after RoPE."""

    def __init__(self, config: Qwen2Config, layer_idx: int):
        super().__init__(config, layer_idx)
        self.is_causal = False
        self.q_norm = MultiHeadRMSNorm(self.head_dim, config.num_attention_heads)
        self.k_norm = MultiHeadRMSNorm(self.head_dim, config.num_key_value_heads)

    def forward(
        self,
        hidden_states: torch.Tensor,
        position_embeddings: tuple[torch.Tensor, torch.Tensor],
        **kwargs,
    ) -> tuple[torch.Tensor, None]:
        input_shape = hidden_states.shape[:-1]
        hidden_shape = (*input_shape, -1, self.head_dim)
        query = self.q_proj(hidden_states).view(hidden_shape).transpose(1, 2)
        key = self.k_proj(hidden_states).view(hidden_shape).transpose(1, 2)
        value = self.v_proj(hidden_states).view(hidden_shape).transpose(1, 2)

        cos, sin = position_embeddings
        query, key = apply_rotary_pos_emb(query, key, cos, sin)
        query, key = self.q_norm(query), self.k_norm(key)

        attention = ALL_ATTENTION_FUNCTIONS.get_interface(
            self.config._attn_implementation, eager_attention_forward
        )
        out, _ = attention(
            self,
            query,
            key,
            value,
            None,
            dropout=self.attention_dropout if self.training else 0.0,
            scaling=self.scaling,
            is_causal=False,
        )
        return self.o_proj(out.reshape(*input_shape, -1).contiguous()), None


class ConnectorLayer(Qwen2DecoderLayer):
    """Pre-norm Qwen2 layer (RMSNorm -> attention -> residual, RMSNorm -> SwiGLU -> residual), bidirectional."""

    def __init__(self, config: Qwen2Config, layer_idx: int):
        super().__init__(config, layer_idx)
        self.self_attn = BidirectionalQwen2Attention(config, layer_idx)


class ConnectorEncoder(nn.Module):
    """Stack of bidirectional layers sharing one 1-D RoPE table over positions 0..L-1; no final norm."""

    def __init__(self, config: Qwen2Config):
        super().__init__()
        self.config = config
        self.layers = nn.ModuleList(ConnectorLayer(config, i) for i in range(config.num_hidden_layers))
        self.rotary_emb = Qwen2RotaryEmbedding(config)

    def forward(self, hidden_states: torch.Tensor) -> torch.Tensor:
        position_ids = torch.arange(hidden_states.shape[1], device=hidden_states.device)[None]
        position_embeddings = self.rotary_emb(hidden_states, position_ids)
        for layer in self.layers:
            # hidden_states must be positional for the checkpointing wrapper of GradientCheckpointingLayer.
            hidden_states = layer(hidden_states, position_embeddings=position_embeddings)
        return hidden_states


class Connector(nn.Sequential):
    """Bidirectional Qwen2 encoder + MLP projector: (B, L, hidden) -> (B, L, out_dim)."""

    def __init__(
        self,
        hidden_size: int,
        out_dim: int,
        num_layers: int = 12,
        num_heads: int = 32,
        num_kv_heads: int | None = None,
        intermediate_size: int = 8192,
        initializer_range: float = 0.014,
        rope_theta: float = 10000.0,
        gradient_checkpointing: bool = False,
    ):
        config = Qwen2Config(
            hidden_size=hidden_size,
            intermediate_size=intermediate_size,
            num_hidden_layers=num_layers,
            num_attention_heads=num_heads,
            num_key_value_heads=num_kv_heads or num_heads,
            rms_norm_eps=1e-6,
            rope_parameters={"rope_type": "default", "rope_theta": rope_theta},
            initializer_range=initializer_range,
            use_sliding_window=False,
            attn_implementation="sdpa",
        )
        super().__init__(
            ConnectorEncoder(config),
            nn.Linear(hidden_size, out_dim),
            nn.GELU(approximate="tanh"),
            nn.Linear(out_dim, out_dim),
            Qwen2RMSNorm(out_dim, eps=1e-5),
        )
        self.config = config
        self.reset_parameters()
        self.set_gradient_checkpointing(gradient_checkpointing)

    @property
    def encoder(self) -> ConnectorEncoder:
        return self[0]

    @property
    def final_norm(self) -> Qwen2RMSNorm:
        return self[4]

    def reset_parameters(self) -> None:
        """Official init: Linear weights N(0, initializer_range), biases 0; norms 1; final norm sqrt(5.5)."""
        for module in self.modules():
            if isinstance(module, nn.Linear):
                nn.init.normal_(module.weight, std=self.config.initializer_range)
                if module.bias is not None:
                    nn.init.zeros_(module.bias)
            elif isinstance(module, Qwen2RMSNorm):
                nn.init.ones_(module.weight)
            elif isinstance(module, MultiHeadRMSNorm):
                nn.init.ones_(module.gamma)
        nn.init.constant_(self.final_norm.weight, FINAL_NORM_INIT)

    def set_gradient_checkpointing(self, enabled: bool) -> None:
        """Recompute each encoder layer in backward (active only in training mode)."""
        for layer in self.encoder.layers:
            layer.gradient_checkpointing = enabled
            layer._gradient_checkpointing_func = partial(checkpoint, use_reentrant=False)
