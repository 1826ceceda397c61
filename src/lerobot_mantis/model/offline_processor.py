"""A Qwen2.5-VL processor built entirely in code, for the tiny preset and the offline tests.

The real preset loads Qwen's own tokenizer and image processor from the hub. Offline, a byte-level BPE tokenizer is
trained on a fixed in-code corpus (so the same ids come out on every machine), wrapped with Qwen's special tokens
and a chat template that renders conversations exactly as Qwen2.5-VL's template does for text and image content.
The special tokens sit at ids 0-6 (the tiny preset's VLM config), or, for a VLM config with Qwen2.5-VL's own ids
(the base preset built from configs, `paper_parts`), at those ids after unused filler entries, as in Qwen's tokenizer.
"""

import json
from functools import cache

from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
from transformers import (
    PreTrainedTokenizerFast,
    Qwen2_5_VLProcessor,
    Qwen2VLImageProcessor,
    Qwen2VLVideoProcessor,
)

SPECIAL_TOKENS = (
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|image_pad|>",
    "<|video_pad|>",
)
# Qwen2.5-VL's special tokens in the order of their ids, from QWEN_FIRST_SPECIAL_ID on.
QWEN_SPECIAL_TOKENS = (
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|object_ref_start|>",
    "<|object_ref_end|>",
    "<|box_start|>",
    "<|box_end|>",
    "<|quad_start|>",
    "<|quad_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|vision_pad|>",
    "<|image_pad|>",
    "<|video_pad|>",
    "<tool_call>",
    "</tool_call>",
    "<|fim_prefix|>",
    "<|fim_middle|>",
    "<|fim_suffix|>",
    "<|fim_pad|>",
    "<|repo_name|>",
    "<|file_sep|>",
)
QWEN_FIRST_SPECIAL_ID = 151643

# Qwen2.5-VL's template restricted to what Mantis sends: string or [{"type": "image"|"text"}] contents.
CHAT_TEMPLATE = (
    "{% for message in messages %}"
    "<|im_start|>{{ message['role'] }}\n"
    "{% if message['content'] is string %}{{ message['content'] }}"
    "{% else %}{% for item in message['content'] %}"
    "{% if item['type'] == 'image' %}<|vision_start|><|image_pad|><|vision_end|>"
    "{% elif item['type'] == 'text' %}{{ item['text'] }}{% endif %}"
    "{% endfor %}{% endif %}<|im_end|>\n"
    "{% endfor %}"
    "{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)

_CORPUS = (
    "You will be provided with an image observation and a corresponding instruction.",
    "system user assistant",
    "pick up the block and place it at the red target",
    "push the block to the red target; slide the cube onto the marker; move the gripper to the goal",
    "reach the red dot with the gripper; put the object on the target; lift the cube",
    "What colour is the block? Which side is the target on? Is the gripper open? How many objects are there?",
    "red green blue yellow black white left right front back top bottom near far open closed yes no one two three",
    "the a an of to in on at with and or is are it this that what which where how many",
    "Generate the updated image observation after timesteps.",
)


@cache
def _tokenizer_json(vocab_size: int, extra_corpus: tuple[str, ...] = ()) -> str:
    tokenizer = Tokenizer(models.BPE())
    tokenizer.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tokenizer.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=list(SPECIAL_TOKENS),
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tokenizer.train_from_iterator((_CORPUS + extra_corpus) * 8, trainer=trainer)
    return tokenizer.to_str()


@cache
def _qwen_layout_tokenizer_json(vocab_size: int) -> str:
    """The offline tokenizer with Qwen2.5-VL's special-token ids: the trained entries, unused fillers up to
    QWEN_FIRST_SPECIAL_ID (no merge produces them) and Qwen's special tokens after them."""
    data = json.loads(_tokenizer_json(vocab_size))
    entries = sorted(data["model"]["vocab"], key=data["model"]["vocab"].get)
    entries = [entry for entry in entries if entry not in SPECIAL_TOKENS]
    entries += [f"<|unused_{i}|>" for i in range(QWEN_FIRST_SPECIAL_ID - len(entries))]
    data["model"]["vocab"] = {entry: i for i, entry in enumerate(entries)}
    data["added_tokens"] = []
    tokenizer = Tokenizer.from_str(json.dumps(data))
    tokenizer.add_special_tokens(list(QWEN_SPECIAL_TOKENS))
    return tokenizer.to_str()


def build_offline_processor(
    vocab_size: int,
    min_pixels: int,
    max_pixels: int,
    image_token_id: int | None = None,
    extra_corpus: tuple[str, ...] = (),
) -> Qwen2_5_VLProcessor:
    """Build a Qwen2.5-VL processor without any download; its tokenizer has at most `vocab_size` entries, its BPE
    merges learnt from the in-code corpus plus `extra_corpus` (the tiny layout only). The special tokens take the
    ids of the tiny layout, or Qwen's when `image_token_id` (the VLM config's) is Qwen's."""
    tiny_id = SPECIAL_TOKENS.index("<|image_pad|>")
    qwen_id = QWEN_FIRST_SPECIAL_ID + QWEN_SPECIAL_TOKENS.index("<|image_pad|>")
    if image_token_id not in (None, tiny_id, qwen_id):
        raise ValueError(
            f"The VLM config puts <|image_pad|> at id {image_token_id}, but the offline processor has it at "
            f"{tiny_id} (tiny layout) or {qwen_id} (Qwen2.5-VL's): set --policy.processor_name to the processor "
            "that VLM was trained with."
        )
    if image_token_id == qwen_id:
        if extra_corpus:
            raise ValueError("extra_corpus is only supported in the tiny special-token layout.")
        layout = _qwen_layout_tokenizer_json(vocab_size)
    else:
        layout = _tokenizer_json(vocab_size, tuple(extra_corpus))
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=Tokenizer.from_str(layout),
        eos_token="<|im_end|>",
        pad_token="<|endoftext|>",
        padding_side="left",
    )
    tokenizer.add_special_tokens({"additional_special_tokens": list(SPECIAL_TOKENS[1:])})
    image_processor = Qwen2VLImageProcessor(
        min_pixels=min_pixels, max_pixels=max_pixels, patch_size=14, merge_size=2, temporal_patch_size=2
    )
    return Qwen2_5_VLProcessor(
        image_processor=image_processor,
        tokenizer=tokenizer,
        video_processor=Qwen2VLVideoProcessor(),
        chat_template=CHAT_TEMPLATE,
    )
