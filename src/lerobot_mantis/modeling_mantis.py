"""The Mantis policy: Qwen2.5-VL backbone + DVF head (training only) + DiT action head.

Training: one backbone pass per sample gives the [GAP]/[LAT] states (→ DVF head, flow matching on the future
frame's DC-AE latent) and the [ACT] states (→ DiT action head, ε-prediction on the action chunk).
Inference: only the backbone and the action head run; the DVF head, connector and VAE do no work.
"""

import logging
import math
from collections import deque
from pathlib import Path

import draccus
import torch
from huggingface_hub import ModelCard
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor

from lerobot_mantis.checkpoint.files import check_checkpoint, check_weight_shapes, refuse_non_finite
from lerobot_mantis.checkpoint.model_card import mantis_model_card, redact_local_paths
from lerobot_mantis.configuration_mantis import MantisConfig
from lerobot_mantis.inference.ate import AdaptiveSchedule
from lerobot_mantis.inference.conditioning import relative_spread
from lerobot_mantis.inference.temporal_ensemble import TemporalEnsembler
from lerobot_mantis.language.conversations import ConversationDataset
from lerobot_mantis.model.action_head import DiTActionHead
from lerobot_mantis.model.backbone import BackboneOutput, MantisBackbone
from lerobot_mantis.model.dvf_head import DVFHead
from lerobot_mantis.model.image_prep import processor_frames, resize_center_crop
from lerobot_mantis.processor_mantis import check_state_size
from lerobot_mantis.training.row_freeze import EmbeddingRowFreeze, freeze_embedding_rows
from lerobot_mantis.training.stages import get_stage

ACTION_IS_PAD = f"{ACTION}_is_pad"
# Float rounding in image augmentations may step just outside [0, 1]; 0-255 frames are far outside.
IMAGE_RANGE_SLACK = 1e-3
# No mean/std-normalised observation gets near this; a raw value like 1e30 overflows the action head into NaN.
MAX_NORMALIZED_STATE = 1e6
logger = logging.getLogger(__name__)


def _select_envs(batch: dict, envs: Tensor) -> dict:
    """The observations of the envs where `envs` (B,) is True: per-env tensors and lists are indexed."""
    if bool(envs.all()):
        return batch
    size, index = envs.shape[0], envs.nonzero().flatten().tolist()
    selected = {}
    for key, value in batch.items():
        if isinstance(value, Tensor) and value.ndim > 0 and value.shape[0] == size:
            selected[key] = value[envs.to(value.device)]
        elif isinstance(value, list | tuple) and len(value) == size:
            selected[key] = [value[i] for i in index]
        else:
            selected[key] = value
    return selected


def _check_task(batch: dict) -> None:
    """The batch carries a non-empty instruction per sample."""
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


class MantisPolicy(PreTrainedPolicy):
    """Mantis VLA (CVPR 2026, "Disentangled Visual Foresight") as a LeRobot policy."""

    config_class = MantisConfig
    name = "mantis"
    # FSDP wrap units (read by LeRobot > 0.6.1; for 0.6.1 + accelerate pass them as
    # --fsdp_transformer_layer_cls_to_wrap): backbone decoder and ViT blocks, connector layers, Sana blocks and
    # the DiT action head's blocks.
    _fsdp_wrap_modules = [
        "Qwen2_5_VLDecoderLayer",
        "Qwen2_5_VLVisionBlock",
        "ConnectorLayer",
        "SanaTransformerBlock",
        "TransformerEncoderLayer",
    ]
    # Entry points other than forward that run sharded modules.
    _fsdp_forward_methods = ("select_action", "predict_action_chunk", "predict_future_latents")
    # Read (and cleared) by lerobot-eval after every select_action when config.save_predicted_video is set.
    last_predicted_latents: Tensor | None = None
    # Model queries over all rollouts, counted per env: one batched query of n envs counts n.
    total_inference_count: int = 0

    def __init__(self, config: MantisConfig, **kwargs):
        super().__init__(config)
        config.validate_features()
        dataset_meta = kwargs.get("dataset_meta")
        if dataset_meta is not None:  # training: the checkpoint records the rate its chunks are meant for
            config.dataset_fps = dataset_meta.fps
        # Fine-tuning keeps the checkpoint's input features, so the dataset's state may differ from them.
        if config.use_state and dataset_meta is not None and OBS_STATE in dataset_meta.features:
            size = dataset_meta.features[OBS_STATE]["shape"][0]
            check_state_size(size, config.state_dim, f"dataset {dataset_meta.repo_id}")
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
                residual=config.dvf_residual,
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
            state_token_sizes=config.state_token_sizes,
            num_visual_tokens=self._num_skip_visual_tokens(),
            num_instruction_tokens=config.action_instruction_tokens,
            instruction_modulation=config.action_instruction_modulation,
            prediction_type=config.action_prediction_type,
            clip_sample=config.action_clip_sample,
        )
        self.stage = get_stage(config.training_stage)
        self._row_freeze = self.apply_stage()
        self._language_data: ConversationDataset | None = None  # opened by the first step that needs it
        self.reset()

    def _uses_wrist_skip(self) -> bool:
        return self.config.action_wrist_skip and self.config.camera_keys[1] is not None

    def _num_skip_visual_tokens(self) -> int:
        """Prefix tokens of the action head's visual skip path: the primary image's, plus the wrist image's
        (`action_wrist_skip`, when there is a wrist camera)."""
        if not self.config.action_visual_skip:
            return 0
        wrist = self.backbone.num_wrist_tokens if self._uses_wrist_skip() else 0
        return self.backbone.num_primary_tokens + wrist

    def apply_stage(self) -> EmbeddingRowFreeze:
        """Set `requires_grad` on every module for the training stage and freeze the stage's embedding rows."""
        vlm = self.backbone.vlm
        vlm.requires_grad_(False)
        vlm.model.visual.requires_grad_(self.config.train_vision_tower)
        if self.stage.train_llm:
            vlm.model.language_model.requires_grad_(True)
            vlm.lm_head.requires_grad_(True)
        vlm.get_input_embeddings().weight.requires_grad_(True)
        if self.dvf_head is not None:
            self.dvf_head.requires_grad_(True)
            self.dvf_head.vae.requires_grad_(False)
        self.action_head.requires_grad_(self.stage.train_action_head)
        return freeze_embedding_rows(
            self.backbone, self.stage, language=self.config.language_loss_weight_in_effect > 0
        )

    def get_optim_params(self) -> list[dict]:
        """The stage's trainable parameters as AdamW param groups: matrices with the preset's weight decay, biases
        and norm gains without (as the official HF Trainer does), and the token embedding in its own group, in
        which frozen rows get neither gradient nor weight decay (see training/row_freeze.py)."""
        masked = {id(weight) for weight in self._row_freeze.weights}
        others = [p for p in self.parameters() if p.requires_grad and id(p) not in masked]
        return [
            {"params": [p for p in others if p.ndim >= 2]},
            {"params": [p for p in others if p.ndim < 2], "weight_decay": 0.0},
            self._row_freeze.param_group(self.config.optimizer_weight_decay),
        ]

    def reset(self) -> None:
        """Clear every env's queued and ensembled actions, ATE state and inference counts; called by lerobot-eval at
        the start of every batched rollout, so it also logs the finished rollout's counts."""
        finished = getattr(self, "_query_log", [])
        if finished:
            logger.info(
                "Mantis %s: model queries per env in the last rollout (%d steps, envs keep stepping after their "
                "episode ends): %s",
                self.config.inference_mode,
                len(finished),
                self.inference_counts.tolist(),
            )
        self._query_log: list[Tensor] = []
        self._action_queue: deque[Tensor] = deque(maxlen=self.config.n_action_steps)
        self._ensembler = TemporalEnsembler(self.config.temporal_ensemble_coeff, self.config.chunk_size)
        self.ate_schedule = AdaptiveSchedule(
            self.config.n_action_steps, self.config.ate_target_fraction, self.config.ate_dynamic_fraction
        )

    @property
    def query_log(self) -> Tensor:
        """(steps, B) bool: which envs queried the model at each step since the last reset."""
        if not self._query_log:
            return torch.zeros((0, 0), dtype=torch.bool)
        return torch.stack(self._query_log)

    @property
    def inference_counts(self) -> Tensor:
        """(B,) model queries of each env since the last reset (the current rollout)."""
        return self.query_log.sum(0)

    # ----------------------------------------------------------------------------------------------- inputs

    def _validate_batch(self, batch: dict, training: bool) -> None:
        """Fail early, naming the key and the fix, on inputs the model cannot use."""
        self._check_cameras(batch)
        _check_task(batch)
        self._check_values(batch)
        if self.config.use_state:
            state = batch.get(OBS_STATE)
            check_state_size(None if state is None else state.shape[-1], self.config.state_dim, "batch")
        if training:
            if ACTION not in batch or batch[ACTION] is None:
                raise KeyError(f"Training needs batch['{ACTION}'].")
            if batch[ACTION].shape[-1] != self.config.action_dim:
                raise ValueError(
                    f"batch['{ACTION}'] has dimension {batch[ACTION].shape[-1]} but the policy was built for "
                    f"{self.config.action_dim} (its '{ACTION}' output feature). Use a dataset with the same action "
                    "space or start a new policy on this one."
                )

    def _check_cameras(self, batch: dict) -> None:
        """Every camera the policy reads is in the batch at its input feature's size."""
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

    def _check_values(self, batch: dict) -> None:
        """Float images in [0, 1], finite tensors, and a state that went through the normalizer."""
        cameras = set(self.config.camera_keys)
        for key in cameras & batch.keys():
            if isinstance(batch[key], Tensor) and not batch[key].is_floating_point():
                raise ValueError(
                    f"Camera '{key}' is {batch[key].dtype} but the policy expects float images in [0, 1]: convert "
                    "frames with x / 255, as LeRobot's dataset and env preprocessing do."
                )
        floats = {
            key: value
            for key, value in batch.items()
            if isinstance(value, Tensor) and value.numel() and value.is_floating_point()
        }
        # One device sync for all tensors; NaN propagates into the min and max.
        device = next(iter(floats.values())).device if floats else None
        ranges = (
            torch.stack(
                [torch.stack(torch.aminmax(v.detach())).float().to(device) for v in floats.values()]
            ).tolist()
            if floats
            else []
        )
        for key, (low, high) in zip(floats, ranges, strict=True):
            if not (math.isfinite(low) and math.isfinite(high)):
                expected = "values in [0, 1]" if key in cameras else "finite, normalised values"
                raise ValueError(
                    f"batch['{key}'] contains NaN or inf values but the policy expects {expected}: check the "
                    "dataset/env output and its stats."
                )
            if key in cameras and (low < -IMAGE_RANGE_SLACK or high > 1 + IMAGE_RANGE_SLACK):
                raise ValueError(
                    f"Camera '{key}' has values in [{low:.4g}, {high:.4g}] but the policy expects images in [0, 1]: "
                    "convert 0-255 frames with x / 255, as LeRobot's dataset and env preprocessing do."
                )
            if key == OBS_STATE and self.config.use_state and max(-low, high) > MAX_NORMALIZED_STATE:
                raise ValueError(
                    f"batch['{OBS_STATE}'] reaches {max(-low, high):.3g} but the policy expects a mean/std-normalised "
                    f"state (|value| <= {MAX_NORMALIZED_STATE:g}): check the dataset/env state, and feed it through "
                    "the policy's preprocessor (its normalizer step)."
                )

    def camera_inputs(self, batch: dict, kept: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
        """Current-frame primary and wrist images at the backbone's input resolutions. `kept` (B, 2) bool blanks
        the primary / wrist images it marks False (camera dropout); None keeps them all."""
        primary_key, wrist_key = self.config.camera_keys
        primary = batch[primary_key]
        wrist = batch[wrist_key] if wrist_key is not None else None
        if primary.ndim == 5:  # (B, T, C, H, W) in training: frame 0 is the current one
            primary = primary[:, 0]
            wrist = wrist[:, 0] if wrist is not None else None
        primary = resize_center_crop(primary, self.config.primary_image_size)
        wrist = resize_center_crop(wrist, self.config.wrist_image_size) if wrist is not None else None
        if kept is not None:
            kept = kept.to(primary.device)[..., None, None, None]
            primary = primary * kept[:, 0]
            wrist = wrist * kept[:, 1] if wrist is not None else None
        return primary, wrist

    def _camera_dropout(self, batch: dict) -> Tensor | None:
        """(B, 2) bool: which samples keep their primary / wrist image in this training step (each camera the
        policy reads is blanked with probability `camera_dropout`); None (all kept) outside training or without
        camera dropout."""
        if not self.training or self.config.camera_dropout == 0:
            return None
        primary_key, wrist_key = self.config.camera_keys
        size, device = batch[primary_key].shape[0], batch[primary_key].device
        kept = [
            torch.rand(size, device=device) >= self.config.camera_dropout
            for _ in filter(None, (primary_key, wrist_key))
        ]
        if wrist_key is None:
            kept.append(torch.ones(size, dtype=torch.bool, device=device))
        return torch.stack(kept, 1)

    def encode(
        self,
        batch: dict,
        gap: int | list[int] | None = None,
        cameras_kept: Tensor | None = None,
        **backbone_kwargs,
    ) -> BackboneOutput:
        """Run the backbone on a normalised batch's current frame and instruction: visual tokens, [GAP]/[LAT]/[ACT]
        states and, when configured, the instruction states (what the conditioning benchmarks inspect).
        `cameras_kept` is the training step's camera dropout (see `camera_inputs`)."""
        primary, wrist = self.camera_inputs(batch, cameras_kept)
        tasks = batch["task"]
        tasks = [tasks] * primary.shape[0] if isinstance(tasks, str) else list(tasks)
        inputs = self.backbone.pack(primary, wrist, tasks, gap=self.config.gap if gap is None else gap)
        return self.backbone(inputs, **backbone_kwargs)

    def action_head_inputs(self, batch: dict, encoded: BackboneOutput) -> dict:
        """What the action head reads besides the [ACT] states: the state token (`use_state`) and the skip paths'
        visual tokens (`action_visual_skip`) and instruction states (`action_instruction_tokens`), None where off."""
        instruction = None
        if encoded.instruction_states is not None:
            instruction = (encoded.instruction_states.float(), encoded.instruction_valid)
        state = batch[OBS_STATE] if self.config.use_state else None
        visual = None
        if self.config.action_visual_skip:
            visual = encoded.visual_tokens
            if self._uses_wrist_skip():
                visual = torch.cat([visual, encoded.wrist_tokens], dim=1)
        return {
            "state": state[:, 0] if state is not None and state.ndim == 3 else state,
            "visual": visual.float() if visual is not None else None,
            "instruction": instruction,
        }

    # ----------------------------------------------------------------------------------------------- training

    def forward(self, batch: dict) -> tuple[Tensor, dict]:
        """Training loss of the stage, α·L_DVF + L_action + β·L_lang (the terms it uses), and its parts as floats.

        Stage 1 ignores the dataset's actions and predicts the frame of a gap drawn per sample. The language batch
        is drawn here from `language_data_path`, since lerobot-train only iterates the robot dataset.
        """
        if self.stage.action_loss:
            self._validate_batch(batch, training=True)
        else:
            self._validate_batch({k: v for k, v in batch.items() if not k.startswith(ACTION)}, training=False)
        gaps, target_index = self._sample_gaps(batch) if self.stage.multi_gap else (None, None)
        cameras_kept = self._camera_dropout(batch)
        encoded = self.encode(batch, gap=gaps, cameras_kept=cameras_kept)
        terms = []
        parts = self._collapse_watch(batch, encoded, gaps, cameras_kept)
        if self.stage.action_loss:
            action_loss = self.action_head.loss(
                encoded.action_states.float(),
                batch[ACTION],
                batch.get(ACTION_IS_PAD),
                **self.action_head_inputs(batch, encoded),
            )
            terms.append(self.config.action_loss_weight * action_loss)
            parts["loss_action"] = action_loss.item()
        if self.dvf_head is not None and self.config.dvf_loss_weight > 0:
            dvf_loss = self._dvf_loss(batch, encoded, target_index)
            terms.append(self.config.dvf_loss_weight * dvf_loss)
            parts["loss_dvf"] = dvf_loss.item()
        if self.config.language_loss_weight_in_effect > 0:
            size = self.config.language_batch_size or encoded.action_states.shape[0]
            language_loss = self.backbone.language_loss(self._language_dataset().sample(size))
            terms.append(self.config.language_loss_weight_in_effect * language_loss)
            parts["loss_lang"] = language_loss.item()
        losses = {key: value for key, value in parts.items() if key.startswith("loss_")}
        if not all(map(math.isfinite, losses.values())):
            raise FloatingPointError(
                f"The training loss is not finite ({', '.join(f'{k}={v:.4g}' for k, v in losses.items())}): the "
                "training diverged. Stopped before this step changes the weights, so the checkpoints saved so far "
                f"are intact; train again with a lower --policy.optimizer_lr (now {self.config.optimizer_lr:g}) or "
                f"--policy.optimizer_grad_clip_norm (now {self.config.optimizer_grad_clip_norm:g})."
            )
        return sum(terms), parts

    def _collapse_watch(
        self, batch: dict, encoded: BackboneOutput, gaps: list[int] | None, cameras_kept: Tensor | None
    ) -> dict[str, float]:
        """`spread_act` and `spread_visual`: the relative spread across the batch of the [ACT] states and visual
        tokens as inference sees them, i.e. of the samples whose cameras the step's camera dropout left intact
        (a blanked image makes its sample an outlier and inflates the spread). With fewer than two intact samples
        in a batch of several they come from a no-grad pass of the backbone without camera dropout; a batch of one
        has no spread (0)."""
        intact = None if cameras_kept is None else cameras_kept.all(1).to(encoded.action_states.device)
        if intact is not None and int(intact.sum()) < 2 <= len(intact):
            with torch.no_grad():
                encoded, intact = self.encode(batch, gap=gaps), None
        act, visual = encoded.action_states, encoded.visual_tokens
        if intact is not None:
            act, visual = act[intact], visual[intact.to(visual.device)]
        return {"spread_act": relative_spread(act), "spread_visual": relative_spread(visual)}

    def _language_dataset(self) -> ConversationDataset:
        """The conversations of `language_data_path`, read once on first use."""
        if self._language_data is None:
            self._language_data = ConversationDataset(self.config.language_data_path)
        return self._language_data

    def _sample_gaps(self, batch: dict) -> tuple[list[int], Tensor]:
        """Stage 1: a gap per sample, uniform over the gaps whose future frame is not episode padding, and the
        index of that frame on the batch's time axis."""
        gaps = self.config.stage1_gap_values
        key = self.config.camera_keys[0]
        frames = batch[key]
        if frames.ndim != 5 or frames.shape[1] != len(gaps) + 1:
            raise ValueError(
                f"Stage 1 needs batch['{key}'] as (B, {len(gaps) + 1}, C, H, W), the current frame and one per gap "
                f"{gaps}, as the dataset loads them with the policy's observation_delta_indices; got "
                f"{tuple(frames.shape)}."
            )
        pad = batch.get(f"{key}_is_pad")
        valid = (
            ~pad[:, 1:].bool()
            if pad is not None
            else torch.ones(frames.shape[0], len(gaps), dtype=torch.bool, device=frames.device)
        )
        # At an episode's last frame every future frame is padding: any gap, and the DVF loss masks it.
        weights = torch.where(valid.any(1, keepdim=True), valid, True).float()
        choice = torch.multinomial(weights, 1).squeeze(1)
        return [gaps[i] for i in choice.tolist()], choice + 1

    def _dvf_loss(self, batch: dict, encoded: BackboneOutput, target_index: Tensor | None = None) -> Tensor:
        """L_DVF on the future frame at `target_index` (B,) of the time axis; index 1 when None."""
        primary_key = self.config.camera_keys[0]
        frames = batch[primary_key]
        if frames.ndim != 5 or frames.shape[1] < 2:
            raise ValueError(
                f"The DVF loss needs the future frame: batch['{primary_key}'] must be (B, T>=2, C, H, W) as "
                "produced by the dataset with the policy's observation_delta_indices."
            )
        rows = torch.arange(frames.shape[0], device=frames.device)
        index = torch.ones_like(rows) if target_index is None else target_index.to(frames.device)
        pad = batch.get(f"{primary_key}_is_pad")
        target_latents = self.dvf_head.encode_target(frames[rows, index])
        return self.dvf_head.loss(
            encoded.visual_tokens.float(),
            encoded.foresight_states.float(),
            target_latents,
            target_is_pad=pad[rows, index.to(pad.device)] if pad is not None else None,
        )

    # ----------------------------------------------------------------------------------------------- inference

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict, generator: torch.Generator | None = None) -> Tensor:
        """(B, chunk_size, action_dim) normalised actions; runs only the backbone and the action head."""
        self._validate_batch(batch, training=False)
        return self.query(batch, generator)[0]

    def query(
        self,
        batch: dict,
        generator: torch.Generator | None = None,
        attention: bool = False,
        envs: Tensor | None = None,
    ) -> tuple[Tensor, Tensor | None]:
        """One model query: the action chunk and, with `attention`, the (B, Np) instruction -> primary-image
        attention that ATE's target patches come from. `envs` (B,) bool says which envs `batch` holds (None = all),
        for the predicted-video latents. `batch` is validated by the caller."""
        self.eval()
        encoded = self.encode(batch, text_to_image_attention=attention)
        self.record_predicted_latents(encoded, envs)
        return self.sample_chunk(batch, encoded, generator), encoded.text_to_image_attention

    @torch.no_grad()
    def sample_chunk(
        self, batch: dict, encoded: BackboneOutput, generator: torch.Generator | None = None
    ) -> Tensor:
        """The action head's (B, chunk_size, action_dim) chunk sampled from the backbone output `encoded` of `batch`
        (which gives the state): the seam where the conditioning probes swap one field of `encoded`."""
        return self.action_head.sample(
            encoded.action_states.float(),
            generator=generator,
            guidance_scale=self.config.action_guidance_scale,
            **self.action_head_inputs(batch, encoded),
        )

    def token_frames(self, batch: dict) -> tuple[Tensor, tuple[int, int]]:
        """The (inference) primary images resized exactly as the backbone's image processor does, and their token
        grid."""
        primary = resize_center_crop(batch[self.config.camera_keys[0]], self.config.primary_image_size)
        (height, width), grid = self.backbone.image_layout(*primary.shape[-2:])
        return processor_frames(primary, height, width), grid

    @torch.no_grad()
    def select_action(self, batch: dict, generator: torch.Generator | None = None) -> Tensor:
        """Next (B, action_dim) action, querying the model as `inference_mode` says (see inference/).

        In "temporal_ensemble" every env queries every step. In "adaptive" each env follows its own schedule and
        only the envs that are due are run through the model (a sub-batch), so each env's count is its own.
        """
        self.eval()
        # Every step, also one that only pops a queued action, refuses an observation the model could not use.
        self._validate_batch(batch, training=False)
        mode = self.config.inference_mode
        if mode == "chunk":
            queried = not self._action_queue
            if queried:
                chunk = self.query(batch, generator)[0][:, : self.config.n_action_steps]
                self._action_queue.extend(chunk.transpose(0, 1))
            action = self._action_queue.popleft().float()
            self._count_queries(torch.full((action.shape[0],), queried))
            return action
        if mode == "adaptive":
            # Resized once here: the motion test and the backbone both take it (`resize_center_crop` of a resized
            # frame is a no-op).
            primary_key = self.config.camera_keys[0]
            batch = {
                **batch,
                primary_key: resize_center_crop(batch[primary_key], self.config.primary_image_size),
            }
            frames, grid = self.token_frames(batch)
            due = self.ate_schedule.due(frames, grid)
        else:
            primary = batch[self.config.camera_keys[0]]
            due = torch.ones(primary.shape[0], dtype=torch.bool, device=primary.device)
        if due.any():
            chunk, attention = self.query(
                _select_envs(batch, due), generator, attention=mode == "adaptive", envs=due
            )
            self._ensembler.add(chunk, due)
            if attention is not None:
                self.ate_schedule.record(due, attention)
        self._count_queries(due)
        return self._ensembler.pop().float()

    def _count_queries(self, envs: Tensor) -> None:
        envs = envs.cpu()
        self._query_log.append(envs)
        self.total_inference_count += int(envs.sum())

    # ----------------------------------------------------------------------------------------------- foresight

    def _sample_future_latents(
        self, encoded: BackboneOutput, num_inference_steps: int | None, generator: torch.Generator | None
    ) -> Tensor:
        if self.dvf_head is None:
            raise ValueError("This policy has no DVF head (--policy.use_dvf=false): it predicts no frames.")
        return self.dvf_head.sample(
            encoded.visual_tokens.float(),
            encoded.foresight_states.float(),
            num_inference_steps=num_inference_steps or self.config.dvf_num_inference_steps,
            generator=generator,
        )

    @torch.no_grad()
    def predict_future_latents(
        self, batch: dict, num_inference_steps: int | None = None, generator: torch.Generator | None = None
    ) -> Tensor:
        """(B, C, h, w) DC-AE latents of the primary frame `gap` steps after each observation, sampled from the DVF
        head (`dvf_num_inference_steps` DPM-Solver steps by default). Training-style (B, T, ...) images use frame 0."""
        self.eval()
        self._validate_batch(batch, training=False)
        return self._sample_future_latents(self.encode(batch), num_inference_steps, generator)

    @torch.no_grad()
    def predict_future_frames(
        self, batch: dict, num_inference_steps: int | None = None, generator: torch.Generator | None = None
    ) -> Tensor:
        """(B, 3, dvf_image_size, dvf_image_size) predicted future primary frames in [0, 1]."""
        return self.dvf_head.decode(self.predict_future_latents(batch, num_inference_steps, generator))

    @torch.no_grad()
    def record_predicted_latents(self, encoded: BackboneOutput, envs: Tensor | None = None) -> None:
        """At a model query, sample the future-frame latents for lerobot-eval's predicted-video hook (only with
        `save_predicted_video`). `encoded` covers the queried envs, `envs` is their (B,) bool mask (None = all);
        the other envs keep their last prediction, so `last_predicted_latents` is always (B, C, 1, h, w)."""
        if not self.config.save_predicted_video:
            return
        latents = self._sample_future_latents(encoded, None, None).cpu()
        if envs is None:
            self._foresight_latents = latents
        else:
            envs = envs.cpu()
            previous = getattr(self, "_foresight_latents", None)
            if previous is None or previous.shape[0] != envs.shape[0]:
                previous = latents.new_zeros((envs.shape[0], *latents.shape[1:]))
            previous[envs] = latents
            self._foresight_latents = previous
        self.last_predicted_latents = self._foresight_latents[:, :, None].clone()

    @torch.no_grad()
    def decode_predicted_latents(self, latents: Tensor) -> Tensor:
        """lerobot-eval's decoder: (B, C, T, h, w) latents collected over a rollout -> (T, H, W, 3) uint8 frames of
        the first env."""
        frames = self.dvf_head.decode(latents[0].transpose(0, 1).to(self.dvf_head.vae.device))
        return (frames * 255).round().to(torch.uint8).permute(0, 2, 3, 1).cpu()

    # ----------------------------------------------------------------------------------------------- hub

    @classmethod
    def _load_as_safetensor(cls, model, model_file: str, map_location: str, strict: bool):
        """LeRobot's weight loading, between checks of the checkpoint folder and of the loaded weights (see
        checkpoint/files.py)."""
        check_checkpoint(Path(model_file), model.config)
        shapes = {key: value.shape for key, value in model.state_dict().items()}
        check_weight_shapes(Path(model_file), shapes, model.config)
        model = super()._load_as_safetensor(model, model_file, map_location, strict)
        refuse_non_finite(model.state_dict().items(), model_file)
        return model

    def _save_pretrained(self, save_directory: Path, state_dict: dict[str, Tensor] | None = None) -> None:
        """LeRobot's save, refusing NaN/inf weights (a diverged training) before anything is written."""
        refuse_non_finite((state_dict or self.state_dict()).items(), f"The policy saved to {save_directory}")
        super()._save_pretrained(save_directory, state_dict=state_dict)

    def push_model_to_hub(self, cfg, *args, **kwargs):
        """LeRobot's end-of-training push, with the train config's absolute local paths redacted."""
        return super().push_model_to_hub(redact_local_paths(cfg), *args, **kwargs)

    def generate_model_card(
        self,
        dataset_repo_id: str,
        model_type: str,
        license: str | None,
        tags: list[str] | None,
        cfg=None,
        dataset_meta=None,
        metrics: dict | None = None,
    ) -> ModelCard:
        """The Mantis model card (architecture, training stage, dataset, metrics, how to evaluate) that
        push_model_to_hub writes as README.md, instead of LeRobot's generic one.

        It is not sent to `ModelCard.validate()`, which posts to huggingface.co whatever HF_ENDPOINT says; the
        upload validates the README's metadata against the configured endpoint anyway."""
        train = draccus.encode(cfg) if cfg is not None else None
        return mantis_model_card(self, dataset_repo_id, license, tags, train, dataset_meta, metrics)
