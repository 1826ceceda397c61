"""Configuration of the Mantis policy (Disentangled Visual Foresight VLA).

Defaults are the paper's architecture: Qwen2.5-VL-3B-Instruct backbone, 9 [LAT] / 6 [ACT] / 3 [GAP]-per-gap meta
queries, a 12-layer connector feeding Sana 600M 512px over DC-AE f32c32 latents (the DVF head), and a DiT-L action
head over 4-step chunks. `configs/policy/mantis_tiny.json` swaps every pretrained part for a small random-init
config that trains on a CPU and needs no download.
"""

import json
from dataclasses import dataclass, field
from pathlib import Path

import draccus
from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import NormalizationMode
from lerobot.optim.schedulers import CosineDecayWithWarmupSchedulerConfig
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

from lerobot_mantis.config_errors import raise_for_draccus
from lerobot_mantis.training.optimizer import MantisAdamWConfig
from lerobot_mantis.training.stages import get_stage

PAPER_VLM = "Qwen/Qwen2.5-VL-3B-Instruct"
PAPER_SANA = "Efficient-Large-Model/Sana_600M_512px_diffusers"
INFERENCE_MODES = ("chunk", "temporal_ensemble", "adaptive")
DTYPES = ("float32", "bfloat16")
INSTRUCTION_SOURCES = ("last_layer", "embedding")
# Counts and sizes that must be >= 1: with 0 the policy builds, then fails deep inside a step (an empty action
# queue, an empty dataset index, a division by zero in the sampler).
POSITIVE_FIELDS = (
    "chunk_size",
    "n_action_steps",
    "primary_image_size",
    "wrist_image_size",
    "min_pixels",
    "max_pixels",
    "max_instruction_tokens",
    "num_latent_queries",
    "num_action_queries",
    "num_gap_queries",
    "max_gap",
    "dvf_image_size",
    "connector_num_layers",
    "connector_num_heads",
    "connector_intermediate_size",
    "dvf_num_inference_steps",
    "action_head_hidden_size",
    "action_head_num_layers",
    "action_head_num_heads",
    "action_num_train_timesteps",
    "action_num_inference_steps",
    "repeated_diffusion_steps",
    "language_max_tokens",
)
PROBABILITY_FIELDS = ("camera_dropout", "condition_dropout")


@PreTrainedConfig.register_subclass("mantis")
@dataclass
class MantisConfig(PreTrainedConfig):
    # Inputs / outputs.
    chunk_size: int = 4
    n_action_steps: int = 4
    primary_camera: str | None = None  # default: the first image feature
    wrist_camera: str | None = None  # default: the second image feature, if any
    primary_image_size: int = 512
    wrist_image_size: int = 256
    camera_dropout: float = 0.1  # each input camera is blanked with this probability in training
    use_state: bool = False  # the paper uses no robot state
    # With use_state: split the state vector into consecutive groups of these sizes, one action-head token each
    # (e.g. 10,15,15,15,6 for FetchPickPlaceZones-v0: gripper, one group per block, the zones); null = one token.
    # An instruction that names one object of several then selects that object's token by attention, where a single
    # state token makes "which block" a product of instruction and state features that the head learns slowly.
    state_token_sizes: list[int] | None = None
    # Execution of the predicted chunks (see inference/): "chunk" queries every n_action_steps and runs the
    # chunk open loop; "temporal_ensemble" queries every step and averages all predictions of a step with ACT's
    # weights exp(-temporal_ensemble_coeff * i), i = 0 the oldest; "adaptive" is Mantis-ATE: it ensembles like
    # "temporal_ensemble" but queries every step only while the moving patches overlap the instruction's target
    # patches, and every n_action_steps otherwise.
    inference_mode: str = "chunk"
    temporal_ensemble_coeff: float = 0.01
    ate_target_fraction: float = 0.01  # top fraction of primary patches by instruction->image attention
    ate_dynamic_fraction: float = 0.12  # fraction of primary patches least similar to the previous frame
    ate_attention_layers: list[int] | None = None  # backbone decoder layers to average; None = all
    # LIBERO-style gripper command (the official LIBERO wrapper): after un-normalisation the last action dim becomes
    # gripper_value_at_or_above where it is >= gripper_threshold, else gripper_value_below. The official data has the
    # gripper in [0, 1] with 1 = open, LIBERO/robosuite takes -1 = open. mantis-convert-official sets it for libero_*.
    binarize_gripper: bool = False
    gripper_threshold: float = 0.5
    gripper_value_at_or_above: float = -1.0
    gripper_value_below: float = 1.0

    # Frame rate of the training data, recorded by lerobot-train. lerobot-eval on a Fetch env of another rate is
    # refused (the chunks would play too fast or too slow); --policy.dataset_fps=<env fps> evaluates anyway.
    dataset_fps: int | None = None

    # Added to the state's std when normalising (LeRobot's normalizer eps, 1e-8 by default): a dimension that hardly
    # moves in the data (std ~1e-4) would turn any deviation at evaluation into a huge input.
    state_normalization_eps: float = 1e-2

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.MEAN_STD,
            "ACTION": NormalizationMode.MIN_MAX,
        }
    )

    # Backbone: pretrained weights from `vlm_name` unless `vlm_config` (a Qwen2_5_VLConfig dict) is given.
    vlm_name: str | None = PAPER_VLM
    vlm_config: dict | None = None
    # Tokenizer + image processor from `processor_name`; None builds the offline tiny processor in code.
    processor_name: str | None = PAPER_VLM
    base_vocab_size: int | None = None  # rows of the embedding before the Mantis tokens were appended
    min_pixels: int = 224 * 224
    max_pixels: int = 960 * 24 * 24
    max_instruction_tokens: int = 256
    num_latent_queries: int = 9
    num_action_queries: int = 6
    num_gap_queries: int = 3
    max_gap: int = 6
    foresight_gap: int | None = None  # frames between o_t and the DVF target; None = chunk_size
    gradient_checkpointing: bool = False
    # New [LAT]/[GAP]/[ACT] rows start at the mean of the pretrained rows plus their covariance's noise (transformers'
    # mean_resizing, the official code). On a random-init backbone that covariance is tiny and all rows come out
    # alike (pairwise distance ~1e-5); False draws them like any other row (N(0, initializer_range)).
    mean_resizing: bool = True
    # Train the ViT and its merger too. The paper freezes its pretrained ViT; a random-init one frozen is a fixed
    # random projection of the pixels.
    train_vision_tower: bool = False

    # DVF head.
    use_dvf: bool = True
    dvf_residual: bool = (
        True  # feed the current frame's visual tokens to the connector (False = "flawed-DVF")
    )
    dvf_image_size: int = 512
    connector_num_layers: int = 12
    connector_num_heads: int = 32
    connector_intermediate_size: int = 8192
    # Sana / DC-AE: `from_pretrained(<name>, subfolder="transformer" / "vae")` unless the `*_config` dict is given.
    # A name may be a folder shipped in lerobot_mantis/pretrained/ (e.g. the tiny preset's DC-AE, pretrained on
    # Fetch frames by `mantis-pretrain-vae`).
    sana_name: str | None = PAPER_SANA
    sana_config: dict | None = None
    vae_name: str | None = PAPER_SANA
    vae_config: dict | None = None
    dvf_num_inference_steps: int = 30
    # lerobot-eval: also sample the DVF head at every query and write each episode's predicted future frames
    # (pred_episode_<n>.mp4, one frame per query, `gap` steps ahead). Costs one DVF sampling per query.
    save_predicted_video: bool = False

    # Action head (DiT-L).
    action_head_hidden_size: int = 1024
    action_head_num_layers: int = 24
    action_head_num_heads: int = 16
    action_head_mlp_ratio: float = 4.0
    action_num_train_timesteps: int = 100
    action_num_inference_steps: int = 10
    repeated_diffusion_steps: int = 8
    condition_dropout: float = 0.1
    # Classifier-free guidance of the sampled chunk with the null condition that condition_dropout trains:
    # ε_null + s·(ε_cond − ε_null). 0 samples conditionally (the official setting); s = 1 equals that too.
    action_guidance_scale: float = 0.0
    # The action head also attends to the current primary frame's visual tokens (a skip path, as the DVF head has).
    # A random-init backbone's [ACT] states carry no "where": at init its attention is near uniform, so they pool
    # the image tokens like a bag, and Qwen2.5-VL has no absolute position embedding to break the tie. A
    # pretrained backbone has learned to localise, so the paper reads [ACT] alone.
    action_visual_skip: bool = False
    # The visual skip path also carries the wrist image's tokens (needs action_visual_skip and a wrist camera). The
    # wrist view shows the block between the fingers, which is what a grasp from pixels has to get right. Opt-in:
    # no measured gain yet (pixels-only FetchPickAndPlace-v4 stayed at the floor at 1000 steps).
    action_wrist_skip: bool = False
    # The action head also attends to the LLM's last-layer states of the first N instruction tokens (0 = off, the
    # paper). The [ACT] queries of a random-init backbone average the whole prompt, in which the words that tell
    # one target from another ("red", "left") weigh little next to the image tokens; the instruction tokens' own
    # states still carry them.
    action_instruction_tokens: int = 0
    # Which states of the instruction tokens that path reads: "last_layer" (the LLM's output) or "embedding" (the
    # tokens' input embeddings, RMS-normalised). In a random-init LLM the text tokens attend to image tokens of 20x
    # their embeddings' norm, and within 500 training steps the last-layer states of "red" and "blue" differ by
    # 0.5 %: the words are lost before the head could learn to use them. Their embeddings stay distinct. A
    # pretrained LLM's last layer carries the meaning in context. Opt-in, like modulation below.
    action_instruction_source: str = "last_layer"
    # The instruction also scales and shifts every DiT block (adaLN modulation from the mean of those instruction
    # states; needs action_instruction_tokens > 0). "Which block" is a product of instruction and state, and the
    # in-context head learns it slowly: on a head-only task naming one of 3 blocks in the state, 38 % after 1000
    # steps against 82 % with modulation. Opt-in: it has not yet raised FetchPickPlaceZones-v0 success
    # (docs/tiny-presets.md).
    action_instruction_modulation: bool = False
    # What the DiT predicts: "epsilon" (the paper) or "sample" (the clean chunk). ε-MSE weights each noise level's
    # chunk error by its SNR, so the high-noise levels, where only the condition tells the chunk, barely count;
    # a head trained from scratch then learns to ignore its condition. "sample" weights them all alike.
    action_prediction_type: str = "epsilon"
    # Clip every DDIM step's clean-chunk estimate to the normalised action range [-1, 1] (the paper does not).
    action_clip_sample: bool = False

    # Loss weights: loss = dvf_loss_weight * L_DVF + action_loss_weight * L_action (+ language_loss_weight * L_lang).
    dvf_loss_weight: float = 0.1
    action_loss_weight: float = 1.0
    # β; None = the stage's default (0.005 in stage3, 0 otherwise). Stays None in config.json, so a checkpoint
    # continued in another stage gets that stage's default.
    language_loss_weight: float | None = None

    # Progressive training recipe (see training/stages.py): "stage1" (DVF only, multi-gap, backbone and action head
    # frozen), "stage2" (+ action, backbone frozen), "stage3" (+ language, LLM trains), "finetune" (LLM trains).
    training_stage: str = "finetune"
    stage1_gaps: list[int] | None = None  # gaps drawn per sample in stage1; None = 1..max_gap
    # Language supervision: conversations (LLaVA layout, see language/conversations.py) mixed into every training step.
    language_data_path: str | None = None
    language_batch_size: int | None = None  # conversations per step; None = one per robot sample (the paper)
    language_max_tokens: int = 2048  # longer conversations are cut after this many tokens (images stay whole)

    # Precision of the backbone and heads' weights ("float32" or "bfloat16"); also drives Accelerate in training.
    dtype: str = "float32"

    # Optimizer / scheduler presets (the paper's LIBERO fine-tune recipe).
    optimizer_lr: float = 1e-4
    optimizer_betas: tuple[float, float] = (0.9, 0.95)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 0.1
    optimizer_grad_clip_norm: float = 0.5
    scheduler_warmup_steps: int = 500
    scheduler_decay_steps: int = 30_000
    scheduler_decay_lr: float = 1e-5

    push_to_hub: bool = False

    def __post_init__(self):
        super().__post_init__()
        try:
            self._validate()
        except ValueError as error:
            raise_for_draccus(error)
            raise

    def _validate(self) -> None:
        """Every field in range and consistent with the others (a ValueError naming the field and the fix)."""
        self._validate_sizes()
        self._validate_inference()
        self._validate_action_paths()
        if self.dtype not in DTYPES:
            raise ValueError(f"--policy.dtype must be one of {DTYPES}, got {self.dtype!r}.")
        if not 1 <= self.gap <= self.max_gap:
            raise ValueError(
                f"The foresight gap ({self.gap}) must lie in 1..max_gap ({self.max_gap}): "
                "set --policy.foresight_gap or --policy.max_gap."
            )
        if self.vlm_name is None and self.vlm_config is None:
            raise ValueError("Set either --policy.vlm_name (pretrained backbone) or --policy.vlm_config.")
        self._validate_stage()

    def _validate_sizes(self) -> None:
        """Counts and sizes positive, the executed steps within the chunk, the sampler's steps within its schedule,
        probabilities in [0, 1]."""
        for name in POSITIVE_FIELDS:
            value = getattr(self, name)
            if value < 1:
                raise ValueError(f"--policy.{name} must be an integer >= 1, got {value}.")
        bounded = {
            "n_action_steps": ("chunk_size", self.chunk_size),
            "action_num_inference_steps": ("action_num_train_timesteps", self.action_num_train_timesteps),
            "min_pixels": ("max_pixels", self.max_pixels),
        }
        for name, (bound, limit) in bounded.items():
            if getattr(self, name) > limit:
                raise ValueError(
                    f"--policy.{name} must lie in 1..{bound} ({limit}), got {getattr(self, name)}: lower "
                    f"--policy.{name} or raise --policy.{bound}."
                )
        if self.dataset_fps is not None and self.dataset_fps < 1:
            raise ValueError(f"--policy.dataset_fps must be an integer >= 1 or null, got {self.dataset_fps}.")
        for name in PROBABILITY_FIELDS:
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"--policy.{name} is a probability in [0, 1], got {getattr(self, name)}.")

    def _validate_inference(self) -> None:
        """Chunk execution, ATE and guidance options in range."""
        if self.inference_mode not in INFERENCE_MODES:
            raise ValueError(
                f"--policy.inference_mode must be one of {INFERENCE_MODES}, got {self.inference_mode!r}."
            )
        if not 0 < self.ate_target_fraction <= 1:
            raise ValueError(
                f"--policy.ate_target_fraction must lie in (0, 1], got {self.ate_target_fraction} "
                "(the paper uses 0.01; at least one target patch is always kept)."
            )
        if not 0 <= self.ate_dynamic_fraction <= 1:
            raise ValueError(
                f"--policy.ate_dynamic_fraction must lie in [0, 1], got {self.ate_dynamic_fraction} (the paper uses 0.12)."
            )
        if self.action_guidance_scale < 0:
            raise ValueError(
                f"--policy.action_guidance_scale must be >= 0 (0 turns guidance off), got {self.action_guidance_scale}."
            )
        if self.ate_attention_layers is not None and (
            not self.ate_attention_layers
            or any(not isinstance(i, int) or i < 0 for i in self.ate_attention_layers)
            or len(set(self.ate_attention_layers)) != len(self.ate_attention_layers)
        ):
            raise ValueError(
                "--policy.ate_attention_layers must be a non-empty list of distinct backbone layer indices >= 0, "
                f"or null for all layers; got {self.ate_attention_layers}."
            )

    def _validate_action_paths(self) -> None:
        """The action head's opt-in paths (instruction, state tokens, wrist skip) consistent with each other."""
        if self.action_instruction_tokens < 0:
            raise ValueError(
                f"--policy.action_instruction_tokens must be >= 0 (0 turns it off), got {self.action_instruction_tokens}."
            )
        if self.action_instruction_source not in INSTRUCTION_SOURCES:
            raise ValueError(
                f"--policy.action_instruction_source must be one of {INSTRUCTION_SOURCES}, "
                f"got {self.action_instruction_source!r}."
            )
        if self.action_instruction_modulation and self.action_instruction_tokens == 0:
            raise ValueError(
                "--policy.action_instruction_modulation needs the instruction states: set "
                "--policy.action_instruction_tokens > 0 (or turn modulation off)."
            )
        if self.state_token_sizes is not None and (
            not self.use_state or not self.state_token_sizes or min(self.state_token_sizes) < 1
        ):
            raise ValueError(
                "--policy.state_token_sizes splits the robot state into tokens: it needs --policy.use_state=true "
                f"and positive group sizes, got {self.state_token_sizes} (use_state={self.use_state})."
            )
        if self.action_wrist_skip and not self.action_visual_skip:
            raise ValueError(
                "--policy.action_wrist_skip extends the visual skip path: set --policy.action_visual_skip=true "
                "(or turn action_wrist_skip off)."
            )

    def _validate_stage(self) -> None:
        stage = get_stage(self.training_stage)
        if not stage.action_loss and not (self.use_dvf and self.dvf_loss_weight > 0):
            raise ValueError(
                f"--policy.training_stage={stage.name} trains only the DVF head: it needs --policy.use_dvf=true and "
                f"--policy.dvf_loss_weight > 0 (got use_dvf={self.use_dvf}, dvf_loss_weight={self.dvf_loss_weight})."
            )
        if self.stage1_gaps is not None and (
            not self.stage1_gaps
            or len(set(self.stage1_gaps)) != len(self.stage1_gaps)
            or not all(1 <= g <= self.max_gap for g in self.stage1_gaps)
        ):
            raise ValueError(
                f"--policy.stage1_gaps must be distinct gaps in 1..max_gap ({self.max_gap}), got {self.stage1_gaps}."
            )
        if self.language_loss_weight is not None and self.language_loss_weight < 0:
            raise ValueError(f"--policy.language_loss_weight must be >= 0, got {self.language_loss_weight}.")
        if self.language_batch_size is not None and self.language_batch_size < 1:
            raise ValueError(f"--policy.language_batch_size must be >= 1, got {self.language_batch_size}.")
        if self.language_loss_weight_in_effect > 0:
            if not stage.train_llm:
                raise ValueError(
                    f"{stage.name} keeps the backbone frozen, so a language loss would train nothing: set "
                    "--policy.language_loss_weight=0, or use it in stage3/finetune."
                )
            if self.language_data_path is None:
                raise ValueError(
                    f"{stage.name} uses the language loss (β={self.language_loss_weight_in_effect}) and needs "
                    "conversations: set --policy.language_data_path (e.g. a scene-QA set from `mantis-scene-qa`), "
                    "or turn it off with --policy.language_loss_weight=0."
                )

    @property
    def language_loss_weight_in_effect(self) -> float:
        """β in effect: `language_loss_weight`, or the training stage's default when that is None."""
        if self.language_loss_weight is not None:
            return self.language_loss_weight
        return get_stage(self.training_stage).language_loss_weight

    @property
    def stage1_gap_values(self) -> list[int]:
        """The gaps stage 1 draws from, ascending."""
        return sorted(self.stage1_gaps) if self.stage1_gaps is not None else list(range(1, self.max_gap + 1))

    @property
    def gap(self) -> int:
        """Frames between the current observation and the DVF target (the paper: the chunk length)."""
        return self.chunk_size if self.foresight_gap is None else self.foresight_gap

    @property
    def observation_delta_indices(self) -> list[int] | None:
        # The current frame plus the future frame(s) the DVF head predicts; only while training it.
        if not self.use_dvf:
            return None
        if get_stage(self.training_stage).multi_gap:
            return [0, *self.stage1_gap_values]
        return [0, self.gap]

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.chunk_size))

    @property
    def reward_delta_indices(self) -> None:
        return None

    @property
    def camera_keys(self) -> tuple[str, str | None]:
        """The (primary, wrist) camera feature keys, resolved against the input features."""
        images = list(self.image_features)
        primary = self.primary_camera or (images[0] if images else f"{OBS_IMAGES}.front")
        wrist = self.wrist_camera or next((k for k in images if k != primary), None)
        return primary, wrist

    def validate_features(self) -> None:
        images = self.image_features
        if not images:
            raise ValueError(
                f"Mantis needs at least one camera among the input features (keys starting with '{OBS_IMAGES}.'); "
                f"got {sorted(self.input_features)}."
            )
        primary, wrist = self.camera_keys
        for role, key in (("primary_camera", primary), ("wrist_camera", wrist)):
            if key is not None and key not in images:
                raise ValueError(
                    f"--policy.{role}={key!r} is not an image feature of this dataset/env; "
                    f"available cameras: {sorted(images)}."
                )
        if self.use_state and self.robot_state_feature is None:
            raise ValueError(
                f"--policy.use_state=true needs a '{OBS_STATE}' input feature but the dataset/env has none (its "
                f"features: {sorted(self.input_features)}): use one that records the state, or set "
                "--policy.use_state=false."
            )
        if self.state_token_sizes is not None and sum(self.state_token_sizes) != self.state_dim:
            raise ValueError(
                f"--policy.state_token_sizes={self.state_token_sizes} adds up to {sum(self.state_token_sizes)}, but "
                f"'{OBS_STATE}' has {self.state_dim} dims: give group sizes that add up to {self.state_dim}."
            )
        if self.action_feature is None:
            raise ValueError(f"Mantis needs an '{ACTION}' output feature.")

    @classmethod
    def from_preset(cls, preset: str | Path, **overrides) -> "MantisConfig":
        """The config a preset file (`configs/policy/*.json`, as `--policy=include` reads it) describes, with
        `overrides` on top; input and output features stay empty until a dataset or env sets them."""
        values = json.loads(Path(preset).read_text())
        values.pop("type", None)
        return draccus.decode(cls, {**values, **overrides})

    @property
    def action_dim(self) -> int:
        return self.output_features[ACTION].shape[0]

    @property
    def state_dim(self) -> int | None:
        state = self.robot_state_feature
        return state.shape[0] if (self.use_state and state is not None) else None

    def get_optimizer_preset(self) -> MantisAdamWConfig:
        return MantisAdamWConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> CosineDecayWithWarmupSchedulerConfig:
        return CosineDecayWithWarmupSchedulerConfig(
            peak_lr=self.optimizer_lr,
            decay_lr=self.scheduler_decay_lr,
            num_warmup_steps=self.scheduler_warmup_steps,
            num_decay_steps=self.scheduler_decay_steps,
        )
