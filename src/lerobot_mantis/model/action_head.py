"""Mantis DiT action head: an ε-prediction diffusion transformer over an action chunk.

The head is conditioned in context: the [ACT] hidden states of the backbone become prefix tokens (each
carrying the diffusion-timestep embedding) in front of the noisy action tokens, and plain pre-LN transformer
blocks (no adaLN) mix them by self-attention. Training is ε-MSE on a DDPM cosine schedule with 100 steps;
inference is 10-step DDIM with η = 0. Beyond the official head (all off by default): the prefix can also hold the
robot state (one token, or one per group of its dims), the current frame's visual tokens and the instruction tokens'
states (skip paths), the mean instruction state can modulate every block (adaLN shift / scale / gate), the head can
regress the clean chunk instead of ε (`prediction_type="sample"`), and DDIM can clip each step's clean-chunk estimate
to [-1, 1]. The layout follows the official Mantis/CogACT DiT one-to-one, so a checkpoint converter only renames keys:

    x_embedder.linear        -> action_embedder
    t_embedder.mlp.0 / .2    -> timestep_embedder.linear_1 / .linear_2
    z_embedder.linear        -> condition_embedder
    z_embedder.uncondition   -> null_condition
    positional_embedding     -> pos_embed
    blocks.i.attn.qkv        -> blocks.i.self_attn.in_proj_weight / in_proj_bias
    blocks.i.attn.proj       -> blocks.i.self_attn.out_proj
    blocks.i.mlp.fc1 / .fc2  -> blocks.i.linear1 / .linear2
    final_layer.linear       -> final_proj
"""

from functools import partial

import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler
from diffusers.models.embeddings import TimestepEmbedding, Timesteps
from torch import Tensor, nn

_BETA_SCHEDULE = "squaredcos_cap_v2"
_TIMESTEP_FREQ_DIM = 256
_LN_EPS = 1e-6
PREDICTION_TYPES = ("epsilon", "sample")


def _dit_block(hidden_size: int, num_heads: int, mlp_ratio: float) -> nn.TransformerEncoderLayer:
    """Pre-LN self-attention + tanh-GELU MLP block with affine-free LayerNorms (the official DiTBlock)."""
    block = nn.TransformerEncoderLayer(
        hidden_size,
        num_heads,
        dim_feedforward=int(hidden_size * mlp_ratio),
        dropout=0.0,
        # A partial (not nn.GELU) keeps torch off the fused inference fast path, which only knows exact GELU.
        activation=partial(F.gelu, approximate="tanh"),
        layer_norm_eps=_LN_EPS,
        batch_first=True,
        norm_first=True,
    )
    # The official blocks' LayerNorms have no weight or bias.
    block.norm1 = nn.LayerNorm(hidden_size, eps=_LN_EPS, elementwise_affine=False)
    block.norm2 = nn.LayerNorm(hidden_size, eps=_LN_EPS, elementwise_affine=False)
    return block


def _modulated_block(
    block: nn.TransformerEncoderLayer, x: Tensor, key_padding_mask: Tensor | None, modulation: Tensor
) -> Tensor:
    """One DiT block with adaLN modulation: (B, 6·H) shift, scale and gate of the attention and MLP branches,
    zero meaning the plain block."""
    shift1, scale1, gate1, shift2, scale2, gate2 = modulation[:, None].chunk(6, dim=-1)
    h = block.norm1(x) * (1 + scale1) + shift1
    x = x + (1 + gate1) * block.self_attn(h, h, h, key_padding_mask=key_padding_mask, need_weights=False)[0]
    h = block.norm2(x) * (1 + scale2) + shift2
    return x + (1 + gate2) * block.linear2(block.activation(block.linear1(h)))


def _masked_mean(states: Tensor, valid: Tensor) -> Tensor:
    """(B, N, D) states averaged over their (B, N) valid positions; zeros where none is valid."""
    weights = valid.to(states.dtype)[..., None]
    return (states * weights).sum(1) / weights.sum(1).clamp_min(1.0)


def _repeat(instruction: tuple[Tensor, Tensor] | None, times: int) -> tuple[Tensor, Tensor] | None:
    """The instruction states and validity tiled `times` along the batch."""
    if instruction is None:
        return None
    states, valid = instruction
    return states.repeat(times, 1, 1), valid.repeat(times, 1)


def _check_options(
    condition_dropout: float,
    prediction_type: str,
    instruction_modulation: bool,
    num_instruction_tokens: int,
    state_dim: int | None,
    state_token_sizes: tuple[int, ...] | None,
    repeated_diffusion_steps: int,
) -> None:
    """Reject head options that contradict each other or lie out of range."""
    if not 0.0 <= condition_dropout <= 1.0:
        raise ValueError(f"condition_dropout must be in [0, 1], got {condition_dropout}")
    if prediction_type not in PREDICTION_TYPES:
        raise ValueError(f"prediction_type must be one of {PREDICTION_TYPES}, got {prediction_type!r}")
    if instruction_modulation and not num_instruction_tokens:
        raise ValueError("instruction_modulation needs num_instruction_tokens > 0")
    if state_token_sizes is not None and (state_dim is None or sum(state_token_sizes) != state_dim):
        raise ValueError(
            f"state_token_sizes {tuple(state_token_sizes)} must add up to the state's size {state_dim}"
        )
    if repeated_diffusion_steps < 1:
        raise ValueError(f"repeated_diffusion_steps must be >= 1, got {repeated_diffusion_steps}")


def _schedulers(
    num_train_timesteps: int, prediction_type: str, clip_sample: bool
) -> tuple[DDPMScheduler, DDIMScheduler]:
    """The DDPM cosine schedule that noises training chunks and the DDIM sampler that denoises them."""
    noise_scheduler = DDPMScheduler(
        num_train_timesteps=num_train_timesteps,
        beta_schedule=_BETA_SCHEDULE,
        prediction_type=prediction_type,
        clip_sample=clip_sample,
    )
    sample_scheduler = DDIMScheduler(
        num_train_timesteps=num_train_timesteps,
        beta_schedule=_BETA_SCHEDULE,
        prediction_type=prediction_type,
        # Normalised actions lie in [-1, 1]: clipping the x0 estimate of every step keeps an undertrained
        # head's samples in range (unclipped, they can run off; the official sampler does not clip).
        clip_sample=clip_sample,
        # IDDPM's respaced DDIM uses alpha_bar_prev = 1 after t = 0, so the last step returns the x0 estimate.
        set_alpha_to_one=True,
        timestep_spacing="leading",
        steps_offset=0,
    )
    return noise_scheduler, sample_scheduler


class DiTActionHead(nn.Module):
    """Diffusion-transformer action head mapping condition tokens (B, N, Dc) to an action chunk (B, H, A).

    `loss` is the training objective (L_action), `sample` the DDIM sampler. The network runs in the dtype of
    its weights (float32 by default) even under an outer autocast.
    """

    def __init__(
        self,
        condition_dim: int,
        action_dim: int,
        chunk_size: int,
        num_condition_tokens: int = 6,
        hidden_size: int = 1024,
        num_layers: int = 24,
        num_heads: int = 16,
        mlp_ratio: float = 4.0,
        num_train_timesteps: int = 100,
        num_inference_steps: int = 10,
        repeated_diffusion_steps: int = 8,
        condition_dropout: float = 0.1,
        state_dim: int | None = None,
        state_token_sizes: tuple[int, ...] | None = None,
        num_visual_tokens: int = 0,
        num_instruction_tokens: int = 0,
        instruction_modulation: bool = False,
        prediction_type: str = "epsilon",
        clip_sample: bool = False,
    ):
        super().__init__()
        _check_options(
            condition_dropout,
            prediction_type,
            instruction_modulation,
            num_instruction_tokens,
            state_dim,
            state_token_sizes,
            repeated_diffusion_steps,
        )
        self.condition_dim = condition_dim
        self.action_dim = action_dim
        self.chunk_size = chunk_size
        self.num_condition_tokens = num_condition_tokens
        self.state_dim = state_dim
        self.num_visual_tokens = num_visual_tokens
        self.num_instruction_tokens = num_instruction_tokens
        self.num_inference_steps = num_inference_steps
        self.repeated_diffusion_steps = repeated_diffusion_steps
        self.condition_dropout = condition_dropout
        self.prediction_type = prediction_type

        self.action_embedder = nn.Linear(action_dim, hidden_size)
        # Official DiT embedding: cos first, frequencies exp(-ln(1e4)·i/128) over the raw integer step.
        self.timestep_proj = Timesteps(_TIMESTEP_FREQ_DIM, flip_sin_to_cos=True, downscale_freq_shift=0)
        self.timestep_embedder = TimestepEmbedding(_TIMESTEP_FREQ_DIM, hidden_size, act_fn="silu")
        self.condition_embedder = nn.Linear(condition_dim, hidden_size)
        self._add_optional_paths(
            condition_dim,
            hidden_size,
            num_layers,
            state_dim,
            state_token_sizes,
            num_visual_tokens,
            instruction_modulation,
            num_instruction_tokens,
        )
        self.null_condition = nn.Parameter(torch.empty(1, condition_dim))
        self.num_prefix_tokens = (
            num_condition_tokens + len(self.state_token_sizes) + num_visual_tokens + num_instruction_tokens
        )
        self.pos_embed = nn.Parameter(
            torch.randn(self.num_prefix_tokens + chunk_size, hidden_size) * hidden_size**-0.5
        )
        self.blocks = nn.ModuleList(_dit_block(hidden_size, num_heads, mlp_ratio) for _ in range(num_layers))
        self.final_norm = nn.LayerNorm(hidden_size, eps=_LN_EPS, elementwise_affine=False)
        self.final_proj = nn.Linear(hidden_size, action_dim)
        self._init_weights()

        # Parameter-free helpers, kept out of state_dict.
        self.noise_scheduler, self.sample_scheduler = _schedulers(
            num_train_timesteps, prediction_type, clip_sample
        )

    def _add_optional_paths(
        self,
        condition_dim: int,
        hidden_size: int,
        num_layers: int,
        state_dim: int | None,
        state_token_sizes: tuple[int, ...] | None,
        num_visual_tokens: int,
        instruction_modulation: bool,
        num_instruction_tokens: int,
    ) -> None:
        """The embedders of the opt-in prefix paths (state, visual and instruction skips, instruction modulation);
        None where a path is off."""
        # The state as one token, or split into consecutive groups (e.g. gripper, one group per object), each its
        # own token: then the instruction can select an object's group by attention instead of a product of features.
        self.state_token_sizes = tuple(state_token_sizes or ((state_dim,) if state_dim is not None else ()))
        self.state_embedder = (
            nn.Linear(state_dim, hidden_size) if state_dim is not None and not state_token_sizes else None
        )
        self.state_group_embedders = (
            nn.ModuleList(nn.Linear(size, hidden_size) for size in state_token_sizes)
            if state_token_sizes
            else None
        )
        # The visual skip path: the current frame's visual tokens (the backbone's input, of the LLM's width) as
        # extra prefix tokens, each with its own position embedding, so the head can read where things are.
        self.visual_embedder = nn.Linear(condition_dim, hidden_size) if num_visual_tokens else None
        # The instruction skip path: the backbone's last-layer states of the instruction tokens (padded ones masked).
        self.instruction_embedder = nn.Linear(condition_dim, hidden_size) if num_instruction_tokens else None
        # Instruction modulation: the mean instruction state plus the timestep embedding give every block a shift,
        # scale and gate (adaLN); zero-initialised, so training starts from the plain in-context head.
        self.modulation_embedder = nn.Linear(condition_dim, hidden_size) if instruction_modulation else None
        self.block_modulations = (
            nn.ModuleList(nn.Linear(hidden_size, 6 * hidden_size) for _ in range(num_layers))
            if instruction_modulation
            else None
        )

    def _init_weights(self) -> None:
        """CogACT/DiT initialisation: xavier linears, N(0, 0.02) embedders, zero output layer."""
        for module in self.modules():
            if isinstance(module, nn.Linear):
                nn.init.xavier_uniform_(module.weight)
                nn.init.zeros_(module.bias)
        # MultiheadAttention already gives in_proj_weight xavier_uniform and in_proj_bias zeros.
        embedders = [
            self.action_embedder,
            self.condition_embedder,
            self.timestep_embedder.linear_1,
            self.timestep_embedder.linear_2,
        ]
        optional = (
            self.state_embedder,
            *(self.state_group_embedders or ()),
            self.visual_embedder,
            self.instruction_embedder,
            self.modulation_embedder,
        )
        embedders += [e for e in optional if e is not None]
        for linear in embedders:
            nn.init.normal_(linear.weight, std=0.02)
        for linear in self.block_modulations or ():
            nn.init.zeros_(linear.weight)
            nn.init.zeros_(linear.bias)
        nn.init.normal_(self.null_condition, std=0.02)
        nn.init.zeros_(self.final_proj.weight)
        nn.init.zeros_(self.final_proj.bias)

    def _no_autocast(self) -> torch.autocast:
        return torch.autocast(device_type=self.pos_embed.device.type, enabled=False)

    def forward(
        self,
        noisy_actions: Tensor,
        timesteps: Tensor,
        condition: Tensor,
        state: Tensor | None = None,
        drop_condition: Tensor | None = None,
        action_is_pad: Tensor | None = None,
        visual: Tensor | None = None,
        instruction: tuple[Tensor, Tensor] | None = None,
    ) -> Tensor:
        """Predict the noise ε (or, with prediction_type "sample", the clean chunk) (B, H, A) in `noisy_actions` at
        integer diffusion `timesteps` (B,).

        `visual` (B, num_visual_tokens, Dc) and `instruction` ((B, num_instruction_tokens, Dc) states, (B, N) bool
        validity) are the skip paths' tokens, each given exactly when the head has that path.
        `drop_condition` (B,) bool replaces a sample's condition tokens by `null_condition` (and zeroes its skip
        tokens);
        `action_is_pad` (B, H) bool hides padded action tokens from attention.
        """
        self._check_inputs(noisy_actions, condition, state, visual, instruction)
        with self._no_autocast():
            x, key_padding_mask, modulation = self._embed_tokens(
                noisy_actions, timesteps, condition, state, drop_condition, action_is_pad, visual, instruction
            )
            for i, block in enumerate(self.blocks):
                if modulation is None:
                    x = block(x, src_key_padding_mask=key_padding_mask)
                else:
                    x = _modulated_block(block, x, key_padding_mask, self.block_modulations[i](modulation))
            return self.final_proj(self.final_norm(x[:, -self.chunk_size :]))

    def _check_inputs(
        self,
        noisy_actions: Tensor,
        condition: Tensor,
        state: Tensor | None,
        visual: Tensor | None,
        instruction: tuple[Tensor, Tensor] | None,
    ) -> None:
        """Reject inputs whose shapes, or whose presence, do not match the paths the head was built with."""
        if condition.shape[1:] != (self.num_condition_tokens, self.condition_dim):
            raise ValueError(
                f"condition must be (B, {self.num_condition_tokens}, {self.condition_dim}), "
                f"got {tuple(condition.shape)}"
            )
        if noisy_actions.shape[1:] != (self.chunk_size, self.action_dim):
            raise ValueError(
                f"actions must be (B, {self.chunk_size}, {self.action_dim}), got {tuple(noisy_actions.shape)}"
            )
        if (state is None) != (self.state_dim is None):
            raise ValueError("state must be given exactly when the head was built with state_dim")
        if (visual is None) != (self.visual_embedder is None) or (
            visual is not None and visual.shape[1:] != (self.num_visual_tokens, self.condition_dim)
        ):
            raise ValueError(
                f"visual must be (B, {self.num_visual_tokens}, {self.condition_dim}) exactly when the head was built "
                f"with num_visual_tokens > 0, got {None if visual is None else tuple(visual.shape)}"
            )
        if (instruction is None) != (self.instruction_embedder is None) or (
            instruction is not None
            and instruction[0].shape[1:] != (self.num_instruction_tokens, self.condition_dim)
        ):
            raise ValueError(
                f"instruction states must be (B, {self.num_instruction_tokens}, {self.condition_dim}) exactly when "
                "the head was built with num_instruction_tokens > 0"
            )

    def _embed_tokens(
        self,
        noisy_actions: Tensor,
        timesteps: Tensor,
        condition: Tensor,
        state: Tensor | None,
        drop_condition: Tensor | None,
        action_is_pad: Tensor | None,
        visual: Tensor | None,
        instruction: tuple[Tensor, Tensor] | None,
    ) -> tuple[Tensor, Tensor | None, Tensor | None]:
        """The prefix and action tokens with positions (B, P + H, hidden), the attention's key padding mask (None
        when nothing is hidden) and the blocks' modulation input (None without instruction modulation)."""
        dtype = self.pos_embed.dtype
        condition = condition.to(dtype)
        if drop_condition is not None:
            null = self.null_condition.expand_as(condition)
            condition = torch.where(drop_condition[:, None, None], null, condition)
        t_emb = self.timestep_embedder(self.timestep_proj(timesteps).to(dtype))[:, None]
        prefix = [self.condition_embedder(condition) + t_emb]
        if self.state_embedder is not None:
            prefix.append(self.state_embedder(state.to(dtype))[:, None] + t_emb)
        elif self.state_group_embedders is not None:
            groups = state.to(dtype).split(self.state_token_sizes, dim=-1)
            tokens = [embed(group) for embed, group in zip(self.state_group_embedders, groups, strict=True)]
            prefix.append(torch.stack(tokens, 1) + t_emb)
        if self.visual_embedder is not None:
            visual = visual.to(dtype)
            if drop_condition is not None:
                visual = visual.masked_fill(drop_condition[:, None, None], 0.0)
            prefix.append(self.visual_embedder(visual) + t_emb)
        modulation = None
        hidden = torch.zeros(
            noisy_actions.shape[0],
            self.num_prefix_tokens + self.chunk_size,
            dtype=torch.bool,
            device=noisy_actions.device,
        )
        if self.instruction_embedder is not None:
            states, valid = instruction[0].to(dtype), instruction[1].bool()
            if drop_condition is not None:
                states = states.masked_fill(drop_condition[:, None, None], 0.0)
            prefix.append(self.instruction_embedder(states) + t_emb)
            hidden[:, self.num_prefix_tokens - self.num_instruction_tokens : self.num_prefix_tokens] = ~valid
            if self.modulation_embedder is not None:
                modulation = F.silu(self.modulation_embedder(_masked_mean(states, valid)) + t_emb[:, 0])
        x = torch.cat([*prefix, self.action_embedder(noisy_actions.to(dtype))], dim=1) + self.pos_embed
        if action_is_pad is not None:
            hidden[:, self.num_prefix_tokens :] = action_is_pad.bool()
        return x, (hidden if hidden.any() else None), modulation

    def loss(
        self,
        condition: Tensor,
        actions: Tensor,
        action_is_pad: Tensor | None = None,
        state: Tensor | None = None,
        generator: torch.Generator | None = None,
        visual: Tensor | None = None,
        instruction: tuple[Tensor, Tensor] | None = None,
    ) -> Tensor:
        """MSE of the predicted noise (or clean chunk) over the valid steps of `repeated_diffusion_steps` noise
        draws per sample.

        Padded steps (`action_is_pad`, (B, H) bool) neither enter the loss nor are attended to, so their
        content has no effect. Condition dropout (to `null_condition`) applies in train mode only.
        `generator` must live on `actions.device`.
        """
        r = self.repeated_diffusion_steps
        device = actions.device
        with self._no_autocast():
            actions = actions.float().repeat(r, 1, 1)
            condition = condition.repeat(r, 1, 1)
            state = state.repeat(r, 1) if state is not None else None
            visual = visual.repeat(r, 1, 1) if visual is not None else None
            instruction = _repeat(instruction, r)
            pad = action_is_pad.bool().repeat(r, 1) if action_is_pad is not None else None
            n = actions.shape[0]

            noise = torch.randn(actions.shape, generator=generator, device=device)
            timesteps = torch.randint(
                0, self.noise_scheduler.config.num_train_timesteps, (n,), generator=generator, device=device
            )
            drop = None
            if self.training and self.condition_dropout > 0:
                drop = torch.rand(n, generator=generator, device=device) < self.condition_dropout
            noisy = self.noise_scheduler.add_noise(actions, noise, timesteps)
            pred = self(
                noisy,
                timesteps,
                condition,
                state,
                drop_condition=drop,
                action_is_pad=pad,
                visual=visual,
                instruction=instruction,
            )

            target = noise if self.prediction_type == "epsilon" else actions
            err = (pred.float() - target) ** 2
            if pad is None:
                return err.mean()
            valid = (~pad).unsqueeze(-1).to(err.dtype)
            # clamp: an all-padded batch gives 0 (with a grad_fn) instead of 0/0.
            return (err * valid).sum() / (valid.sum() * self.action_dim).clamp_min(1.0)

    @torch.no_grad()
    def sample(
        self,
        condition: Tensor,
        state: Tensor | None = None,
        generator: torch.Generator | None = None,
        num_inference_steps: int | None = None,
        guidance_scale: float = 0.0,
        visual: Tensor | None = None,
        instruction: tuple[Tensor, Tensor] | None = None,
    ) -> Tensor:
        """Denoise Gaussian noise into a float32 action chunk (B, H, A) with η = 0 DDIM.

        `guidance_scale` 0 samples conditionally (the official setting); > 0 applies classifier-free
        guidance ε_null + s·(ε_cond − ε_null) with the learned null condition (s = 1 equals no guidance).
        `generator` must live on `condition.device`.
        """
        if guidance_scale < 0:
            raise ValueError(f"guidance_scale must be >= 0, got {guidance_scale}")
        b, device = condition.shape[0], condition.device
        scheduler = self.sample_scheduler
        scheduler.set_timesteps(num_inference_steps or self.num_inference_steps)
        use_cfg = guidance_scale > 0
        drop = None
        with self._no_autocast():
            x = torch.randn(
                (b, self.chunk_size, self.action_dim), generator=generator, device=device, dtype=torch.float32
            )
            if use_cfg:
                condition = condition.repeat(2, 1, 1)
                state = state.repeat(2, 1) if state is not None else None
                visual = visual.repeat(2, 1, 1) if visual is not None else None
                instruction = _repeat(instruction, 2)
                drop = torch.arange(2 * b, device=device) >= b
            for t in scheduler.timesteps:
                model_in = x.repeat(2, 1, 1) if use_cfg else x
                timesteps = t.to(device).expand(model_in.shape[0])
                prediction = self(
                    model_in,
                    timesteps,
                    condition,
                    state,
                    drop_condition=drop,
                    visual=visual,
                    instruction=instruction,
                )
                prediction = prediction.float()
                if use_cfg:
                    conditional, null = prediction.chunk(2)
                    prediction = null + guidance_scale * (conditional - null)
                x = scheduler.step(prediction, t, x, eta=0.0).prev_sample
        return x
