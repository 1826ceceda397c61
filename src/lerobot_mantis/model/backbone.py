"""Mantis's backbone: Qwen2.5-VL with learnable meta-query tokens and the official prompt packing.

Sequence per sample (as the official code packs it):
    system sentence | user: <primary image> <wrist image> instruction | assistant header |
    "\\n" [GAP]×3 of the gap | "\\n" [LAT]×9 | [ACT]×6 | <|im_end|>
The backbone is causal, so [LAT] sees the gap, images and text but never [ACT]. The 39 new tokens are appended after
the original embedding rows in the official order (LAT block, GAP block, ACT block), so released checkpoints map 1:1.
"""

from __future__ import annotations

import json
from contextlib import nullcontext
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from huggingface_hub import constants
from torch import Tensor, nn
from transformers import (
    AutoProcessor,
    BatchFeature,
    Qwen2_5_VLConfig,
    Qwen2_5_VLForConditionalGeneration,
    Qwen2_5_VLProcessor,
)
from transformers.models.qwen2_5_vl.modeling_qwen2_5_vl import rotate_half
from transformers.models.qwen2_vl.image_processing_qwen2_vl import smart_resize

from lerobot_mantis.language.conversation_model import ConversationModel
from lerobot_mantis.language.conversations import Conversation
from lerobot_mantis.model.offline_processor import build_offline_processor
from lerobot_mantis.model.shipped import resolve_pretrained

if TYPE_CHECKING:
    from lerobot_mantis.configuration_mantis import MantisConfig

SYSTEM_PROMPT = "You will be provided with an image observation and a corresponding instruction."
OFFLINE_HINT = (
    "The tiny preset runs fully offline: --policy.type=mantis "
    "--policy='include configs/policy/mantis_tiny.json' (see README)."
)


@dataclass(frozen=True)
class MetaQueryTokens:
    """Names of the Mantis tokens, in the order they are appended to the vocabulary."""

    num_latent: int
    num_gap_per_value: int
    max_gap: int
    num_action: int

    @property
    def latent(self) -> list[str]:
        return [f"<img{i}>" for i in range(self.num_latent)]

    def gap(self, value: int) -> list[str]:
        first = self.num_gap_per_value * (value - 1)
        return [f"<gap{i}>" for i in range(first, first + self.num_gap_per_value)]

    @property
    def action(self) -> list[str]:
        return [f"<act{i}>" for i in range(self.num_action)]

    @property
    def all_tokens(self) -> list[str]:
        gaps = [f"<gap{i}>" for i in range(self.num_gap_per_value * self.max_gap)]
        return [
            "<begin_of_img>",
            "<end_of_img>",
            *self.latent,
            "<begin_of_gap>",
            "<end_of_gap>",
            *gaps,
            "<begin_of_act>",
            "<end_of_act>",
            *self.action,
        ]

    def suffix(self, gap: int) -> str:
        """Text appended after the assistant header: GAP, then LAT, then ACT."""
        return (
            "\n<begin_of_gap>" + "".join(self.gap(gap)) + "<end_of_gap>"
            "\n<begin_of_img>" + "".join(self.latent) + "<end_of_img>"
            "<begin_of_act>" + "".join(self.action) + "<end_of_act><|im_end|>"
        )


@dataclass
class BackboneOutput:
    visual_tokens: Tensor  # (B, Np, D) primary-image tokens as they enter the LLM (ViT + merger outputs)
    foresight_states: Tensor  # (B, G + L, D) last-layer states of the [GAP] and [LAT] tokens
    action_states: Tensor  # (B, A, D) last-layer states of the [ACT] tokens
    primary_grid: tuple[int, int]  # (rows, cols) of the primary image's LLM token grid
    # (B, Np) instruction-text -> primary-image attention, averaged over the chosen layers, heads and text tokens
    # (row-major over primary_grid); only computed when asked for (ATE).
    text_to_image_attention: Tensor | None = None
    # (B, N, D) states of the first N instruction tokens (last layer or input embeddings, per
    # action_instruction_source) and their (B, N) validity, N = action_instruction_tokens (only when that is > 0).
    instruction_states: Tensor | None = None
    instruction_valid: Tensor | None = None
    # (B, Nw, D) wrist-image tokens as they enter the LLM, when the prompt holds a wrist image.
    wrist_tokens: Tensor | None = None


def _positions(mask: Tensor) -> tuple[Tensor, Tensor]:
    """(B, S) bool mask -> (B, K) ascending positions of its True entries, right-padded, and their validity."""
    length = mask.shape[1]
    positions = torch.arange(length, device=mask.device).expand_as(mask)
    count = int(mask.sum(1).max())
    index = torch.where(mask, positions, length).sort(dim=1).values[:, :count]
    valid = index < length
    return index.clamp(max=length - 1), valid


class _TextToImageAttention:
    """The instruction-text -> primary-image attention of chosen decoder layers, from their q/k projections.

    The backbone runs SDPA, which returns no weights (transformers 5 only warns on `output_attentions=True`), and
    eager attention would build every layer's (S, S) map on every query. Instead forward hooks keep the chosen
    layers' key projections and the query projections of the instruction rows, plus the rotary tables; after the
    forward, `result` applies the rotary embedding and the causal/padding mask and takes the post-softmax weights
    of those rows, for all chosen layers at once, in fp32: O(layers x text x S), no projection recomputed.
    """

    def __init__(
        self,
        modules: list[nn.Module],
        rotary: nn.Module,
        text: Tensor,
        primary: Tensor,
        attention_mask: Tensor,
    ):
        self.modules, self.rotary = modules, rotary
        self.rows, self.row_valid = _positions(text)
        self.columns, _ = _positions(primary)
        positions = torch.arange(text.shape[1], device=text.device)
        self.visible = (positions <= self.rows[..., None]) & attention_mask.bool()[:, None, :]  # (B, T, S)
        self.queries: list[Tensor] = []  # per layer (B, T, heads * head_dim)
        self.keys: list[Tensor] = []  # per layer (B, S, kv_heads * head_dim)
        self.tables: tuple[Tensor, Tensor] | None = None
        self.handles = []

    def __enter__(self) -> _TextToImageAttention:
        self.handles = [self.rotary.register_forward_hook(self._keep_tables)]
        for module in self.modules:
            self.handles += [
                module.q_proj.register_forward_hook(self._keep_query),
                module.k_proj.register_forward_hook(self._keep_key),
            ]
        return self

    def __exit__(self, *exc) -> None:
        for handle in self.handles:
            handle.remove()

    def _keep_query(self, module: nn.Module, args: tuple, output: Tensor) -> None:
        self.queries.append(output.gather(1, self.rows[..., None].expand(-1, -1, output.shape[-1])))

    def _keep_key(self, module: nn.Module, args: tuple, output: Tensor) -> None:
        self.keys.append(output)

    def _keep_tables(self, module: nn.Module, args: tuple, output: tuple[Tensor, Tensor]) -> None:
        self.tables = output  # (cos, sin), each (3, B, S, head_dim): temporal / height / width sections

    @property
    def result(self) -> Tensor:
        """(B, Np) attention averaged over the chosen layers, their heads and the instruction tokens."""
        module = self.modules[0]
        head_dim, groups, layers = module.head_dim, module.num_key_value_groups, len(self.keys)
        batch, texts = self.rows.shape
        # The instruction rows see no key after the last of them (causal), so later keys are left out.
        length = int(self.rows.max()) + 1
        # Merge the multimodal sections as apply_multimodal_rotary_pos_emb does, once for every layer.
        sections = module.config.rope_parameters["mrope_section"] * 2
        cos, sin = (
            torch.cat([part[i % 3] for i, part in enumerate(table.split(sections, dim=-1))], dim=-1)[:, None]
            for table in self.tables
        )
        at_rows = self.rows[:, None, :, None].expand(-1, -1, -1, head_dim)
        query = torch.stack(self.queries).float().view(layers, batch, texts, -1, head_dim).transpose(2, 3)
        key = torch.stack(self.keys)[:, :, :length].float().view(layers, batch, length, -1, head_dim)
        key = key.transpose(2, 3)
        query = query * cos.gather(2, at_rows) + rotate_half(query) * sin.gather(2, at_rows)
        key = key * cos[..., :length, :] + rotate_half(key) * sin[..., :length, :]
        # Query head h reads key head h // groups (as repeat_kv lays them out): group the query heads per key head.
        query = query.reshape(layers, batch, key.shape[2], groups * texts, head_dim)
        logits = (query @ key.transpose(-1, -2) * module.scaling).view(
            layers, batch, -1, groups, texts, length
        )
        hidden = ~self.visible[:, None, None, :, :length]
        weights = logits.masked_fill(hidden, float("-inf")).softmax(-1).mean((0, 2, 3))  # (B, T, S')
        image = weights.gather(-1, self.columns[:, None, :].expand(-1, texts, -1))  # (B, T, Np)
        valid = self.row_valid[..., None]
        return (image * valid).sum(1) / valid.sum(1)


def _offline_error(what: str, name: str, err: Exception) -> OSError:
    reason = "HF_HUB_OFFLINE is set" if constants.is_offline_mode() else "it could not be downloaded"
    return OSError(
        f"Could not load the {what} '{name}': {reason} and it is not in the local cache ({err}). "
        f"{OFFLINE_HINT}"
    )


def _torch_dtype(name: str) -> torch.dtype:
    return {"float32": torch.float32, "bfloat16": torch.bfloat16}[name]


class MantisBackbone(nn.Module):
    """Qwen2.5-VL plus the Mantis meta-query tokens; turns (images, instruction, gap) into query states."""

    def __init__(self, config: MantisConfig):
        super().__init__()
        self.config = config
        self.tokens = MetaQueryTokens(
            config.num_latent_queries, config.num_gap_queries, config.max_gap, config.num_action_queries
        )
        self.vlm = self._build_vlm(config)
        self.processor = self._build_processor(config)
        if self.processor.image_token_id != self.vlm.config.image_token_id:
            # The image features would replace no token of the prompt, and the LLM would never see them.
            raise ValueError(
                f"The processor puts <|image_pad|> at id {self.processor.image_token_id} but the backbone's config "
                f"expects {self.vlm.config.image_token_id}: use the processor of the same model "
                "(--policy.processor_name)."
            )
        self._add_meta_query_tokens(config)
        self.chat = ConversationModel(self.vlm, self.processor, config.language_max_tokens)
        if config.gradient_checkpointing:
            self.vlm.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
            # transformers also makes every input embedding's output require grad (for adapters and reentrant
            # checkpoints), the ViT's patch embedding too: a frozen ViT was then backpropagated through, recomputed
            # and its block inputs kept. The non-reentrant checkpoint needs no such input; the token embedding trains.
            self.vlm.disable_input_require_grads()
        tokenizer = self.processor.tokenizer
        self.image_token_id = self.vlm.config.image_token_id
        self.latent_ids = tokenizer.convert_tokens_to_ids(self.tokens.latent)
        self.gap_ids = tokenizer.convert_tokens_to_ids(
            [f"<gap{i}>" for i in range(config.num_gap_queries * config.max_gap)]
        )
        self.action_ids = tokenizer.convert_tokens_to_ids(self.tokens.action)

    @staticmethod
    def _build_vlm(config: MantisConfig) -> Qwen2_5_VLForConditionalGeneration:
        dtype = _torch_dtype(config.dtype)
        if config.vlm_config is not None:
            return Qwen2_5_VLForConditionalGeneration._from_config(
                Qwen2_5_VLConfig.from_dict(config.vlm_config), dtype=dtype, attn_implementation="sdpa"
            )
        try:
            return Qwen2_5_VLForConditionalGeneration.from_pretrained(
                resolve_pretrained(config.vlm_name), dtype=dtype, attn_implementation="sdpa"
            )
        except OSError as err:
            raise _offline_error("backbone", config.vlm_name, err) from err

    @staticmethod
    def _build_processor(config: MantisConfig) -> Qwen2_5_VLProcessor:
        if config.processor_name is None:
            vlm_config = config.vlm_config or {}
            return build_offline_processor(
                vocab_size=config.base_vocab_size or vlm_config.get("text_config", {}).get("vocab_size"),
                min_pixels=config.min_pixels,
                max_pixels=config.max_pixels,
                image_token_id=vlm_config.get("image_token_id"),
            )
        try:
            processor = AutoProcessor.from_pretrained(
                resolve_pretrained(config.processor_name),
                min_pixels=config.min_pixels,
                max_pixels=config.max_pixels,
            )
        except OSError as err:
            raise _offline_error("processor", config.processor_name, err) from err
        processor.tokenizer.padding_side = "left"
        return processor

    def _add_meta_query_tokens(self, config: MantisConfig) -> None:
        """Append the Mantis tokens after the original embedding rows and record the VLM config for reloading."""
        tokenizer = self.processor.tokenizer
        embeddings = self.vlm.get_input_embeddings()
        if config.base_vocab_size is None:
            config.base_vocab_size = embeddings.num_embeddings
        base = config.base_vocab_size
        vocab = tokenizer.get_vocab()  # built once: 0.2 s per call at Qwen's 151k entries
        missing = [t for t in self.tokens.all_tokens if t not in vocab]
        if missing:
            # Fill the gap between the tokenizer and the embedding matrix so the new ids start at `base`.
            fillers = [f"<pad_token_{i}>" for i in range(len(tokenizer), base)]
            tokenizer.add_tokens(fillers + missing, special_tokens=True)
        first_id = tokenizer.convert_tokens_to_ids(self.tokens.all_tokens[0])
        if first_id != base:
            raise ValueError(
                f"Mantis tokens start at id {first_id}, expected {base}: the tokenizer does not match "
                "the backbone's vocabulary (check --policy.processor_name / base_vocab_size)."
            )
        total = base + len(self.tokens.all_tokens)
        if embeddings.num_embeddings != total:
            self.vlm.resize_token_embeddings(total, mean_resizing=config.mean_resizing)
        config.vlm_config = json.loads(self.vlm.config.to_json_string(use_diff=False))

    @property
    def hidden_size(self) -> int:
        return self.vlm.config.text_config.hidden_size

    def image_layout(self, height: int, width: int) -> tuple[tuple[int, int], tuple[int, int]]:
        """The (height, width) the image processor resizes a height x width image to, and its LLM token grid."""
        processor = self.processor.image_processor
        factor = processor.patch_size * processor.merge_size
        size = smart_resize(
            height,
            width,
            factor=factor,
            min_pixels=processor.size["shortest_edge"],
            max_pixels=processor.size["longest_edge"],
        )
        return size, (size[0] // factor, size[1] // factor)

    @property
    def num_primary_tokens(self) -> int:
        """LLM tokens of one primary image at `primary_image_size`."""
        rows, cols = self.image_layout(self.config.primary_image_size, self.config.primary_image_size)[1]
        return rows * cols

    @property
    def num_wrist_tokens(self) -> int:
        """LLM tokens of one wrist image at `wrist_image_size`."""
        rows, cols = self.image_layout(self.config.wrist_image_size, self.config.wrist_image_size)[1]
        return rows * cols

    def prompt(self, instruction: str, gap: int, with_wrist: bool) -> str:
        """The full text of one sample: chat template with the image placeholders, then the meta queries."""
        ids = self.processor.tokenizer(instruction, add_special_tokens=False).input_ids
        instruction = self.processor.tokenizer.decode(ids[: self.config.max_instruction_tokens])
        images = [{"type": "image"}] * (2 if with_wrist else 1)
        messages = [
            {"role": "system", "content": SYSTEM_PROMPT},
            {"role": "user", "content": [*images, {"type": "text", "text": instruction}]},
        ]
        header = self.processor.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
        return header + self.tokens.suffix(gap)

    def instruction_lengths(self, instructions: list[str]) -> list[int]:
        """How many tokens each instruction takes in its prompt, counted as the instruction path counts them (it
        keeps the first `action_instruction_tokens`)."""
        texts = [self.prompt(text, self.config.gap, with_wrist=True) for text in instructions]
        input_ids = self.processor.tokenizer(texts, padding=True, return_tensors="pt").input_ids
        return self._text_and_primary(input_ids)[0].sum(1).tolist()

    def pack(
        self, primary: Tensor, wrist: Tensor | None, instructions: list[str], gap: int | list[int]
    ) -> BatchFeature:
        """Tokenize a batch: images are float CHW in [0, 1] (the processor's rescaling is off). `gap` is one gap
        for the whole batch or one per sample (stage 1's multi-gap training)."""
        gaps = [gap] * len(instructions) if isinstance(gap, int) else list(gap)
        if len(gaps) != len(instructions):
            raise ValueError(f"Got {len(gaps)} gaps for {len(instructions)} samples.")
        texts = [self.prompt(text, g, wrist is not None) for text, g in zip(instructions, gaps, strict=True)]
        primary, wrist = primary.float().cpu(), None if wrist is None else wrist.float().cpu()
        frames = zip(primary, wrist, strict=True) if wrist is not None else ((p,) for p in primary)
        images = [list(f) for f in frames]
        inputs = self.processor(
            text=texts,
            images=images,
            padding=True,
            return_tensors="pt",
            do_rescale=False,
            return_mm_token_type_ids=True,
        )
        return inputs.to(self.vlm.device)

    def pack_conversations(
        self, conversations: list[Conversation], add_generation_prompt: bool = False
    ) -> BatchFeature:
        """Tokenize conversations for the VLM's own causal-LM forward (`ConversationModel.pack`)."""
        return self.chat.pack(conversations, add_generation_prompt)

    def language_loss(self, conversations: list[Conversation]) -> Tensor:
        """L_lang: the VLM's own causal-LM cross-entropy, averaged over the answer tokens of `conversations`."""
        return self.chat.loss(conversations)

    def answer_log_likelihood(self, conversations: list[Conversation]) -> Tensor:
        """(B,) summed log-probability of each conversation's answer tokens, to score candidate answers."""
        return self.chat.answer_log_likelihood(conversations)

    def attention_modules(self) -> list[nn.Module]:
        """The decoder layers' attention modules that ATE averages (`ate_attention_layers`, None = all)."""
        layers = self.vlm.model.language_model.layers
        chosen = self.config.ate_attention_layers
        if chosen is None:
            return [layer.self_attn for layer in layers]
        wrong = [i for i in chosen if i >= len(layers)]
        if wrong:
            raise ValueError(
                f"--policy.ate_attention_layers {wrong} out of range: the backbone has {len(layers)} decoder "
                f"layers (0..{len(layers) - 1})."
            )
        return [layers[i].self_attn for i in chosen]

    def _text_and_primary(self, input_ids: Tensor) -> tuple[Tensor, Tensor]:
        """(B, S) masks of the instruction tokens (after the last image, before the user turn's <|im_end|>) and
        of the first (primary) image's tokens."""
        length = input_ids.shape[1]
        positions = torch.arange(length, device=input_ids.device)
        image_ends = input_ids == self.vlm.config.vision_end_token_id
        last_image_end = torch.where(image_ends, positions, -1).amax(1, keepdim=True)
        first_image_end = torch.where(image_ends, positions, length).amin(1, keepdim=True)
        after_images = positions > last_image_end
        im_end = self.processor.tokenizer.convert_tokens_to_ids("<|im_end|>")
        turn_end = torch.where(after_images & (input_ids == im_end), positions, length).amin(1, keepdim=True)
        text = after_images & (positions < turn_end)
        primary = (input_ids == self.image_token_id) & (positions < first_image_end)
        return text, primary

    def forward(
        self, inputs: BatchFeature, text_to_image_attention: bool = False, **kwargs
    ) -> BackboneOutput:
        """Run the VLM once; return the primary visual tokens and the meta-query states, and with
        `text_to_image_attention` the instruction -> primary-image attention map (for ATE)."""
        model = self.vlm.model
        input_ids = inputs["input_ids"]
        grid = inputs["image_grid_thw"]
        embeds, image_embeds = self._input_embeddings(inputs)
        # Instruction and primary-image masks: only ATE's attention probe and the instruction path read them.
        needs_text = text_to_image_attention or self.config.action_instruction_tokens > 0
        text, primary = self._text_and_primary(input_ids) if needs_text else (None, None)
        probe = (
            _TextToImageAttention(
                self.attention_modules(),
                model.language_model.rotary_emb,
                text,
                primary,
                inputs["attention_mask"],
            )
            if text_to_image_attention
            else nullcontext()
        )
        with probe:
            out = model(
                input_ids=input_ids,
                inputs_embeds=embeds,
                attention_mask=inputs["attention_mask"],
                image_grid_thw=grid,
                mm_token_type_ids=inputs["mm_token_type_ids"],
                **kwargs,
            )
        hidden = out.last_hidden_state
        batch, width = hidden.shape[0], hidden.shape[-1]
        images_per_sample = len(image_embeds) // batch
        merge = model.visual.spatial_merge_size
        rows, cols = (int(grid[0, 1]) // merge, int(grid[0, 2]) // merge)
        foresight_mask = torch.isin(
            input_ids, torch.tensor(self.gap_ids + self.latent_ids, device=input_ids.device)
        )
        action_mask = torch.isin(input_ids, torch.tensor(self.action_ids, device=input_ids.device))
        instruction_states, instruction_valid = self._instruction_states(embeds, hidden, text)
        return BackboneOutput(
            visual_tokens=torch.stack(image_embeds[::images_per_sample]),
            foresight_states=hidden[foresight_mask].view(batch, -1, width),
            action_states=hidden[action_mask].view(batch, -1, width),
            primary_grid=(rows, cols),
            text_to_image_attention=probe.result if text_to_image_attention else None,
            instruction_states=instruction_states,
            instruction_valid=instruction_valid,
            wrist_tokens=torch.stack(image_embeds[1::2]) if images_per_sample == 2 else None,
        )

    def _input_embeddings(self, inputs: BatchFeature) -> tuple[Tensor, tuple[Tensor, ...]]:
        """The LLM's input embeddings (B, S, D) with the ViT's merged patch tokens in the image positions, and those
        tokens per image."""
        model = self.vlm.model
        input_ids = inputs["input_ids"]
        embeds = model.get_input_embeddings()(input_ids)
        image_embeds = model.get_image_features(
            inputs["pixel_values"], inputs["image_grid_thw"]
        ).pooler_output
        flat = torch.cat(image_embeds).to(embeds.dtype)
        embeds = embeds.masked_scatter(
            (input_ids == self.image_token_id).unsqueeze(-1).expand_as(embeds), flat
        )
        return embeds, image_embeds

    def _instruction_states(
        self, embeds: Tensor, hidden: Tensor, text: Tensor | None
    ) -> tuple[Tensor | None, Tensor | None]:
        """The instruction path's states at the first `action_instruction_tokens` instruction positions of `text`
        (B, S), right-padded with zeros, and their validity; (None, None) when that count is 0. They are the last
        layer's `hidden` (B, S, D), or with `action_instruction_source="embedding"` the input `embeds`,
        RMS-normalised to the scale of the last layer's (padding stays 0)."""
        count = self.config.action_instruction_tokens
        if text is None or count == 0:
            return None, None
        from_embeddings = self.config.action_instruction_source == "embedding"
        source = embeds if from_embeddings else hidden
        index, valid = _positions(text)
        index, valid = index[:, :count], valid[:, :count]
        states = source.gather(1, index[..., None].expand(-1, -1, source.shape[-1])) * valid[..., None]
        missing = count - index.shape[1]
        if missing > 0:
            states = F.pad(states, (0, 0, 0, missing))
            valid = F.pad(valid, (0, missing))
        if from_embeddings:
            states = F.rms_norm(states, (states.shape[-1],))
        return states, valid
