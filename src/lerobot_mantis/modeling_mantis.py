"""The Mantis policy: Qwen2.5-VL backbone + DVF head (training only) + DiT action head.

Training: one backbone pass per sample gives the [GAP]/[LAT] states (→ DVF head, flow matching on the future
frame's DC-AE latent) and the [ACT] states (→ DiT action head, ε-prediction on the action chunk).
Inference: only the backbone and the action head run; the DVF head, connector and VAE do no work.
"""

from collections import deque

import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor
from torchvision.transforms.v2 import functional as TF  # noqa: N812

from .action_head import DiTActionHead
from .backbone import BackboneOutput, MantisBackbone
from .configuration_mantis import MantisConfig
from .dvf_head import DVFHead

ACTION_IS_PAD = f"{ACTION}_is_pad"


class MantisPolicy(PreTrainedPolicy):
    """Mantis VLA (CVPR 2026, "Disentangled Visual Foresight") as a LeRobot policy."""

    config_class = MantisConfig
    name = "mantis"

    def __init__(self, config: MantisConfig, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.backbone = MantisBackbone(config)
        width = self.backbone.hidden_size
        self.dvf_head = (
            DVFHead(
                condition_dim=width,
                connector_layers=config.connector_num_layers,
                connector_heads=config.connector_num_heads,
                connector_intermediate=config.connector_intermediate_size,
                sana_config=config.sana_config,
                sana_pretrained=None if config.sana_config else config.sana_name,
                vae_config=config.vae_config,
                vae_pretrained=None if config.vae_config else config.vae_name,
                image_size=config.dvf_image_size,
                use_current_frame=config.dvf_residual,
                gradient_checkpointing=config.gradient_checkpointing,
            )
            if config.use_dvf
            else None
        )
        if self.dvf_head is not None:
            # Reloads build from the recorded configs and read the weights from the checkpoint: no download.
            config.sana_config = dict(self.dvf_head.transformer.config)
            config.vae_config = dict(self.dvf_head.vae.config)
        self.action_head = DiTActionHead(
            condition_dim=width,
            action_dim=config.action_dim,
            chunk_size=config.chunk_size,
            num_condition_tokens=config.num_action_queries,
            hidden_size=config.action_head_hidden_size,
            num_layers=config.action_head_num_layers,
            num_heads=config.action_head_num_heads,
            mlp_ratio=config.action_head_mlp_ratio,
            num_train_timesteps=config.action_num_train_timesteps,
            num_inference_steps=config.action_num_inference_steps,
            repeated_diffusion_steps=config.repeated_diffusion_steps,
            condition_dropout=config.condition_dropout,
            state_dim=config.state_dim,
        )
        self.reset()

    def get_optim_params(self) -> list[torch.nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]

    def reset(self) -> None:
        """Clear the action queue; called by lerobot-eval at the start of every batched rollout."""
        self._action_queue: deque[Tensor] = deque(maxlen=self.config.n_action_steps)

    # ----------------------------------------------------------------------------------------------- inputs

    def _validate_batch(self, batch: dict, training: bool) -> None:
        """Fail early, naming the key and the fix, on inputs the model cannot use."""
        primary, wrist = self.config.camera_keys
        for key in filter(None, (primary, wrist)):
            if key not in batch:
                raise KeyError(
                    f"Camera '{key}' is missing from the batch (got {sorted(k for k in batch if 'image' in k)}). "
                    "Record/evaluate with the same cameras the policy was trained on, or map them with "
                    "--rename_map / --policy.primary_camera / --policy.wrist_camera."
                )
            expected = tuple(self.config.input_features[key].shape[-2:])
            got = tuple(batch[key].shape[-2:])
            if got != expected:
                raise ValueError(
                    f"Camera '{key}' has size {got[0]}x{got[1]} but the policy expects {expected[0]}x{expected[1]} "
                    "(its input feature). Render/record at that size (e.g. --env.front_size/--env.wrist_size) "
                    "or train a policy on this resolution."
                )
        tasks = batch.get("task")
        if (
            tasks is None
            or (isinstance(tasks, str) and not tasks.strip())
            or (not isinstance(tasks, str) and not all(isinstance(t, str) and t.strip() for t in tasks))
        ):
            raise ValueError(
                "Mantis is language-conditioned but batch['task'] is missing or empty. Datasets need a task string "
                "per frame; envs must expose a non-empty `task_description`."
            )
        for key, value in batch.items():
            if isinstance(value, Tensor) and value.is_floating_point() and torch.isnan(value).any():
                raise ValueError(f"batch['{key}'] contains NaN; check the dataset/env output and its stats.")
        if training:
            if ACTION not in batch or batch[ACTION] is None:
                raise KeyError(f"Training needs batch['{ACTION}'].")
            if batch[ACTION].shape[-1] != self.config.action_dim:
                raise ValueError(
                    f"batch['{ACTION}'] has dimension {batch[ACTION].shape[-1]} but the policy was built for "
                    f"{self.config.action_dim} (its '{ACTION}' output feature). Use a dataset with the same action "
                    "space or start a new policy on this one."
                )

    def _resize(self, images: Tensor, size: int) -> Tensor:
        """Resize the short side to `size` and center-crop a square, as the official pipeline does."""
        images = TF.resize(images, [size], antialias=True)
        return TF.center_crop(images, [size, size])

    def _camera_inputs(self, batch: dict) -> tuple[Tensor, Tensor | None]:
        """Current-frame primary and wrist images at the backbone's input resolutions."""
        primary_key, wrist_key = self.config.camera_keys
        primary = batch[primary_key]
        wrist = batch[wrist_key] if wrist_key is not None else None
        if primary.ndim == 5:  # (B, T, C, H, W) in training: frame 0 is the current one
            primary = primary[:, 0]
            wrist = wrist[:, 0] if wrist is not None else None
        primary = self._resize(primary, self.config.primary_image_size)
        wrist = self._resize(wrist, self.config.wrist_image_size) if wrist is not None else None
        if self.training and self.config.camera_dropout > 0:
            primary = self._blank(primary)
            wrist = self._blank(wrist) if wrist is not None else None
        return primary, wrist

    def _blank(self, images: Tensor) -> Tensor:
        keep = torch.rand(images.shape[0], 1, 1, 1, device=images.device) >= self.config.camera_dropout
        return images * keep

    def _encode(self, batch: dict) -> BackboneOutput:
        primary, wrist = self._camera_inputs(batch)
        tasks = batch["task"]
        tasks = [tasks] * primary.shape[0] if isinstance(tasks, str) else list(tasks)
        inputs = self.backbone.pack(primary, wrist, tasks, gap=self.config.gap)
        return self.backbone(inputs)

    def _state(self, batch: dict) -> Tensor | None:
        if not self.config.use_state:
            return None
        state = batch[OBS_STATE]
        return state[:, 0] if state.ndim == 3 else state

    # ----------------------------------------------------------------------------------------------- training

    def forward(self, batch: dict) -> tuple[Tensor, dict]:
        """Training loss: α·L_DVF + L_action, and its parts as floats for logging."""
        self._validate_batch(batch, training=True)
        encoded = self._encode(batch)
        action_loss = self.action_head.loss(
            encoded.action_states.float(), batch[ACTION], batch.get(ACTION_IS_PAD), state=self._state(batch)
        )
        loss = self.config.action_loss_weight * action_loss
        parts = {"loss_action": action_loss.item()}
        if self.dvf_head is not None and self.config.dvf_loss_weight > 0:
            dvf_loss = self._dvf_loss(batch, encoded)
            loss = loss + self.config.dvf_loss_weight * dvf_loss
            parts["loss_dvf"] = dvf_loss.item()
        return loss, parts

    def _dvf_loss(self, batch: dict, encoded: BackboneOutput) -> Tensor:
        primary_key = self.config.camera_keys[0]
        frames = batch[primary_key]
        if frames.ndim != 5 or frames.shape[1] < 2:
            raise ValueError(
                f"The DVF loss needs the future frame: batch['{primary_key}'] must be (B, T>=2, C, H, W) as "
                "produced by the dataset with the policy's observation_delta_indices."
            )
        pad = batch.get(f"{primary_key}_is_pad")
        target_latents = self.dvf_head.encode_target(frames[:, 1])
        return self.dvf_head.loss(
            encoded.visual_tokens.float(),
            encoded.foresight_states.float(),
            target_latents,
            target_is_pad=pad[:, 1] if pad is not None else None,
        )

    # ----------------------------------------------------------------------------------------------- inference

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict, generator: torch.Generator | None = None) -> Tensor:
        """(B, chunk_size, action_dim) normalised actions; runs only the backbone and the action head."""
        self.eval()
        self._validate_batch(batch, training=False)
        encoded = self._encode(batch)
        return self.action_head.sample(
            encoded.action_states.float(), state=self._state(batch), generator=generator
        )

    @torch.no_grad()
    def select_action(self, batch: dict, generator: torch.Generator | None = None) -> Tensor:
        """Next (B, action_dim) action, querying the model every `n_action_steps` steps."""
        if not self._action_queue:
            chunk = self.predict_action_chunk(batch, generator=generator)[:, : self.config.n_action_steps]
            self._action_queue.extend(chunk.transpose(0, 1))
        return self._action_queue.popleft().float()
