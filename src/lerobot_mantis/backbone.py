"""Mantis's backbone: Qwen2.5-VL with learnable meta-query tokens and the official prompt packing.

Sequence per sample (as the official code packs it):
    system sentence | user: <primary image> <wrist image> instruction | assistant header |
    "\\n" [GAP]×3 of the gap | "\\n" [LAT]×9 | [ACT]×6 | <|im_end|>
The backbone is causal, so [LAT] sees the gap, images and text but never [ACT]. The 39 new tokens are appended after
the original embedding rows in the official order (LAT block, GAP block, ACT block), so released checkpoints map 1:1.
"""

import json
import os
from dataclasses import dataclass

import torch
from torch import Tensor, nn
from transformers import (
    AutoProcessor,
    BatchFeature,
    Qwen2_5_VLConfig,
    Qwen2_5_VLForConditionalGeneration,
    Qwen2_5_VLProcessor,
)

from .configuration_mantis import MantisConfig
from .offline_processor import build_offline_processor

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


def _offline_error(what: str, name: str, err: Exception) -> OSError:
    offline = os.environ.get("HF_HUB_OFFLINE", "0") not in ("0", "", "false")
    reason = "HF_HUB_OFFLINE is set" if offline else "it could not be downloaded"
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
        self._add_meta_query_tokens(config)
        if config.gradient_checkpointing:
            self.vlm.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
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
                config.vlm_name, dtype=dtype, attn_implementation="sdpa"
            )
        except OSError as err:
            raise _offline_error("backbone", config.vlm_name, err) from err

    @staticmethod
    def _build_processor(config: MantisConfig) -> Qwen2_5_VLProcessor:
        if config.processor_name is None:
            vocab = (config.vlm_config or {}).get("text_config", {}).get("vocab_size")
            return build_offline_processor(
                vocab_size=config.base_vocab_size or vocab,
                min_pixels=config.min_pixels,
                max_pixels=config.max_pixels,
            )
        try:
            processor = AutoProcessor.from_pretrained(
                config.processor_name, min_pixels=config.min_pixels, max_pixels=config.max_pixels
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
        missing = [t for t in self.tokens.all_tokens if t not in tokenizer.get_vocab()]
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
            self.vlm.resize_token_embeddings(total, mean_resizing=True)
        config.vlm_config = json.loads(self.vlm.config.to_json_string(use_diff=False))

    @property
    def hidden_size(self) -> int:
        return self.vlm.config.text_config.hidden_size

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

    def pack(self, primary: Tensor, wrist: Tensor | None, instructions: list[str], gap: int) -> BatchFeature:
        """Tokenize a batch: images are float CHW in [0, 1] (the processor's rescaling is off)."""
        texts = [self.prompt(text, gap, wrist is not None) for text in instructions]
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

    def forward(self, inputs: BatchFeature, **kwargs) -> BackboneOutput:
        """Run the VLM once; return the primary visual tokens and the meta-query states."""
        model = self.vlm.model
        input_ids = inputs["input_ids"]
        grid = inputs["image_grid_thw"]
        embeds = model.get_input_embeddings()(input_ids)
        image_embeds = model.get_image_features(inputs["pixel_values"], grid).pooler_output
        flat = torch.cat(image_embeds).to(embeds.dtype)
        embeds = embeds.masked_scatter(
            (input_ids == self.image_token_id).unsqueeze(-1).expand_as(embeds), flat
        )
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
        return BackboneOutput(
            visual_tokens=torch.stack(image_embeds[::images_per_sample]),
            foresight_states=hidden[foresight_mask].view(batch, -1, width),
            action_states=hidden[action_mask].view(batch, -1, width),
            primary_grid=(rows, cols),
        )
