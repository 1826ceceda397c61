"""Disentangled Visual Foresight (DVF) head: connector + Sana DiT + frozen DC-AE.

The head predicts the DC-AE latent of the future primary frame o_{t+n}, conditioned through Sana's
cross-attention on ``connector([o_t visual tokens ; GAP ; LAT query states])``. The "residual connection" of the
paper is that sequence concatenation: the current frame's pre-LLM visual tokens bypass the LLM and enter the
connector next to the query states. ``residual=False`` drops them (the paper's "flawed-DVF" ablation).

Training is rectified flow as in the official code: sigma uniform over the 1000 discrete sigmas of a
``FlowMatchEulerDiscreteScheduler(shift=1)``, x_sigma = (1 - sigma) z + sigma eps, velocity target eps - z, MSE,
timestep 1000 sigma. Sampling (visualisation only; action inference never runs this head) uses Sana's
DPM-Solver++ flow scheduler with flow_shift 3.

The DC-AE is the paper's pretrained f32c32 or, in the tiny preset, the small one shipped with the package
(pretrained on rendered Fetch frames by ``mantis-pretrain-vae``), so that predicted latents decode to pictures.
What is frozen: only the DC-AE (``vae``): ``requires_grad_(False)``, always in eval mode (``train()`` keeps it
there), used under ``torch.no_grad()`` and kept in the dtype it was loaded in. The connector and the Sana
transformer are trainable and run in their parameter dtype (float32 as built); mixed precision, if wanted, comes
from an outer autocast of the caller. The loss itself is reduced in float32.
"""

from __future__ import annotations

import torch
from diffusers import (
    AutoencoderDC,
    DPMSolverMultistepScheduler,
    FlowMatchEulerDiscreteScheduler,
    SanaTransformer2DModel,
)
from diffusers.utils.torch_utils import randn_tensor
from huggingface_hub import constants
from torch import nn

from lerobot_mantis.model.connector import Connector
from lerobot_mantis.model.image_prep import resize_center_crop
from lerobot_mantis.model.shipped import resolve_pretrained

# Public config of Sana_600M_512px_diffusers/transformer (591.7 M parameters).
SANA_600M_512PX_CONFIG: dict = {
    "in_channels": 32,
    "out_channels": 32,
    "num_attention_heads": 36,
    "attention_head_dim": 32,
    "num_layers": 28,
    "num_cross_attention_heads": 16,
    "cross_attention_head_dim": 72,
    "cross_attention_dim": 1152,
    "caption_channels": 2304,
    "mlp_ratio": 2.5,
    "dropout": 0.0,
    "attention_bias": False,
    "sample_size": 16,
    "patch_size": 1,
    "norm_elementwise_affine": False,
    "norm_eps": 1e-6,
}

# Sana's scheduler/scheduler_config.json, restricted to the keys that matter for flow sampling.
SANA_SAMPLE_SCHEDULER_CONFIG: dict = {
    "num_train_timesteps": 1000,
    "algorithm_type": "dpmsolver++",
    "solver_order": 2,
    "solver_type": "midpoint",
    "prediction_type": "flow_prediction",
    "use_flow_sigmas": True,
    "flow_shift": 3.0,
    "final_sigmas_type": "zero",
    "lower_order_final": True,
}


def _build(model_cls, config: dict | None, pretrained: str | None, subfolder: str):
    """Random init from ``config`` or ``from_pretrained(pretrained, subfolder=...)``, with an offline-aware error."""
    if (config is None) == (pretrained is None):
        raise ValueError(
            f"{model_cls.__name__}: give exactly one of a config dict or a pretrained path/hub id"
        )
    if config is not None:
        return model_cls.from_config(config)
    try:
        return model_cls.from_pretrained(resolve_pretrained(pretrained), subfolder=subfolder)
    except OSError as err:  # also the hub's LocalEntryNotFoundError, an OSError subclass
        offline = constants.is_offline_mode()
        raise OSError(
            f"Could not load {model_cls.__name__} from {pretrained!r} (subfolder {subfolder!r})"
            f"{' with HF_HUB_OFFLINE set' if offline else ''}: {err}\n"
            "Only the tiny preset (Sana built from sana_config, the DC-AE shipped in lerobot_mantis/pretrained/, "
            "configs/policy/mantis_tiny.json) runs offline. "
            f"For the paper preset, download the weights first (e.g. `hf download {pretrained}`) "
            "or pass a local folder with the diffusers layout."
        ) from err


class DVFHead(nn.Module):
    """Mantis DVF head. Attributes: ``connector`` (trainable), ``transformer`` (Sana, trainable), ``vae`` (frozen)."""

    def __init__(
        self,
        condition_dim: int,
        *,
        connector_layers: int = 12,
        connector_heads: int = 32,
        connector_kv_heads: int | None = None,
        connector_intermediate: int = 8192,
        sana_config: dict | None = None,
        sana_pretrained: str | None = None,
        vae_config: dict | None = None,
        vae_pretrained: str | None = None,
        image_size: int = 512,
        residual: bool = True,
        gradient_checkpointing: bool = False,
    ):
        super().__init__()
        self.image_size = image_size
        self.residual = residual

        self.transformer: SanaTransformer2DModel = _build(
            SanaTransformer2DModel, sana_config, sana_pretrained, "transformer"
        )
        self.vae: AutoencoderDC = _build(AutoencoderDC, vae_config, vae_pretrained, "vae")
        self.vae.eval().requires_grad_(False)

        sana, vae = self.transformer.config, self.vae.config
        if (
            sana.in_channels != vae.latent_channels
            or (sana.out_channels or sana.in_channels) != sana.in_channels
        ):
            raise ValueError(
                f"Sana in/out channels ({sana.in_channels}/{sana.out_channels}) must equal the DC-AE latent "
                f"channels ({vae.latent_channels})"
            )
        if image_size % self.vae.spatial_compression_ratio:
            raise ValueError(
                f"image_size {image_size} is not a multiple of {self.vae.spatial_compression_ratio}"
            )
        self.latent_channels = vae.latent_channels
        self.latent_size = image_size // self.vae.spatial_compression_ratio

        self.connector = Connector(
            condition_dim,
            sana.caption_channels,
            num_layers=connector_layers,
            num_heads=connector_heads,
            num_kv_heads=connector_kv_heads,
            intermediate_size=connector_intermediate,
            gradient_checkpointing=gradient_checkpointing,
        )
        if gradient_checkpointing:
            self.transformer.enable_gradient_checkpointing()

        # Sana's scheduler folder has no `shift`, so the official training scheduler keeps shift 1.
        self.noise_scheduler = FlowMatchEulerDiscreteScheduler(num_train_timesteps=1000, shift=1.0)

    def train(self, mode: bool = True) -> DVFHead:
        super().train(mode)
        self.vae.eval()
        return self

    @torch.no_grad()
    def encode_target(self, images: torch.Tensor) -> torch.Tensor:
        """Frozen DC-AE latents (B, C, h, w), float32, of target frames (B, 3, H, W) in [0, 1]."""
        x = resize_center_crop(images.float(), self.image_size) * 2.0 - 1.0
        latents = self.vae.encode(x.to(self.vae.dtype)).latent.float()
        shift = getattr(self.vae.config, "shift_factor", None) or 0.0
        return (latents - shift) * self.vae.config.scaling_factor

    @torch.no_grad()
    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        """Images (B, 3, image_size, image_size) in [0, 1] from scaled latents."""
        shift = getattr(self.vae.config, "shift_factor", None) or 0.0
        z = latents.float() / self.vae.config.scaling_factor + shift
        images = self.vae.decode(z.to(self.vae.dtype)).sample.float()
        return ((images + 1.0) / 2.0).clamp(0.0, 1.0)

    def connector_input(self, visual_tokens: torch.Tensor | None, query_states: torch.Tensor) -> torch.Tensor:
        """The connector's input sequence: [visual tokens ; query states], or only the query states (flawed-DVF)."""
        if not self.residual:
            return query_states
        if visual_tokens is None:
            raise ValueError("residual=True needs the current frame's visual tokens")
        return torch.cat([visual_tokens.to(query_states.dtype), query_states], dim=1)

    def condition(self, visual_tokens: torch.Tensor | None, query_states: torch.Tensor) -> torch.Tensor:
        """Sana cross-attention context (B, N, caption_channels) from (B, Nv, Dc) and (B, Nq, Dc)."""
        x = self.connector_input(visual_tokens, query_states)
        return self.connector(x.to(self.connector[1].weight.dtype))

    def _velocity(self, latents: torch.Tensor, timestep: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        # The condition has no padding (fixed token counts), so the cross-attention mask would be all ones.
        dtype = self.transformer.dtype
        return self.transformer(
            hidden_states=latents.to(dtype), timestep=timestep, encoder_hidden_states=cond.to(dtype)
        ).sample

    def loss(
        self,
        visual_tokens: torch.Tensor | None,
        query_states: torch.Tensor,
        target_latents: torch.Tensor,
        target_is_pad: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """L_DVF: rectified-flow velocity MSE, averaged over the samples whose target frame is not padding."""
        cond = self.condition(visual_tokens, query_states)
        z = target_latents.float()
        b, device = z.shape[0], z.device
        if target_is_pad is not None:
            valid = ~target_is_pad.to(device=device, dtype=torch.bool)
            # Padded targets may hold anything (even NaN): zero them so they cannot reach the graph.
            z = torch.where(valid[:, None, None, None], z, torch.zeros_like(z))

        n = self.noise_scheduler.config.num_train_timesteps
        source = generator.device if generator is not None else device  # a CPU generator also drives GPU runs
        u = torch.rand((b,), generator=generator, device=source).to(device)
        noise = randn_tensor(z.shape, generator=generator, device=device)
        index = (u * n).long().clamp_(max=n - 1)
        timestep = self.noise_scheduler.timesteps.to(device)[index]
        sigma = self.noise_scheduler.sigmas.to(device)[index].view(b, 1, 1, 1)

        noisy = (1.0 - sigma) * z + sigma * noise
        pred = self._velocity(noisy, timestep, cond).float()
        per_sample = (pred - (noise - z)).pow(2).flatten(1).mean(dim=1)
        if target_is_pad is None:
            return per_sample.mean()
        weight = valid.float()
        return (per_sample * weight).sum() / weight.sum().clamp(min=1.0)

    @torch.no_grad()
    def sample(
        self,
        visual_tokens: torch.Tensor | None,
        query_states: torch.Tensor,
        num_inference_steps: int = 30,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Sample future-frame latents (B, C, latent_size, latent_size) with Sana's DPM-Solver++ (flow, shift 3).

        No classifier-free guidance: the official unconditional branch re-runs the backbone with an empty caption,
        but captions are never dropped in training, so that branch is out of distribution.
        """
        cond = self.condition(visual_tokens, query_states)
        scheduler = DPMSolverMultistepScheduler.from_config(SANA_SAMPLE_SCHEDULER_CONFIG)
        scheduler.set_timesteps(num_inference_steps, device=cond.device)
        shape = (query_states.shape[0], self.latent_channels, self.latent_size, self.latent_size)
        latents = randn_tensor(shape, generator=generator, device=cond.device) * scheduler.init_noise_sigma
        for t in scheduler.timesteps:
            velocity = self._velocity(latents, t.expand(latents.shape[0]), cond).float()
            latents = scheduler.step(velocity, t, latents).prev_sample
        return latents
