"""A Qwen2.5-VL and its processor as a chat model over `Conversation`s: the language loss Mantis trains with, the
answer scoring and decoding its evaluations use, and the states a linear probe reads.

`MantisBackbone` (language supervision) and `mantis-pretrain-vlm` (pretraining the tiny backbone) share it, so the
pretrained backbone is trained on exactly the loss, packing and truncation the policy later applies.
"""

import torch
from torch import Tensor
from transformers import BatchFeature, Qwen2_5_VLForConditionalGeneration, Qwen2_5_VLProcessor

from lerobot_mantis.language.conversations import IGNORE_INDEX, Conversation, assistant_labels


class ConversationModel:
    """Packs conversations for `vlm` with `processor` and runs the causal-LM passes on them."""

    def __init__(
        self, vlm: Qwen2_5_VLForConditionalGeneration, processor: Qwen2_5_VLProcessor, max_tokens: int
    ):
        self.vlm, self.processor, self.max_tokens = vlm, processor, max_tokens

    def pack(self, conversations: list[Conversation], add_generation_prompt: bool = False) -> BatchFeature:
        """Tokenize conversations with `labels` on the assistant answers only.

        Each conversation goes through the chat template and the processor alone, is cut after `max_tokens` tokens
        (never inside an image), and the batch is then left-padded.
        """
        tokenizer = self.processor.tokenizer
        header = tokenizer("<|im_start|>assistant\n", add_special_tokens=False).input_ids
        end_id = tokenizer.convert_tokens_to_ids("<|im_end|>")
        newline = tokenizer("\n", add_special_tokens=False).input_ids
        newline_id = newline[0] if len(newline) == 1 else None
        rows, pixel_values, grids = [], [], []
        for conversation in conversations:
            text = self.processor.apply_chat_template(
                conversation.messages, tokenize=False, add_generation_prompt=add_generation_prompt
            )
            out = self.processor(
                text=[text],
                images=conversation.images or None,
                return_tensors="pt",
                do_rescale=False,
                return_mm_token_type_ids=True,
            )
            ids, types = out["input_ids"][0], out["mm_token_type_ids"][0]
            # The last image token is followed by <|vision_end|>: keep both.
            last_image = int(types.nonzero().max()) + 2 if types.any() else 0
            keep = max(self.max_tokens, last_image)
            ids, types = ids[:keep], types[:keep]
            rows.append((ids, types, assistant_labels(ids, header, end_id, newline_id)))
            if conversation.images:
                pixel_values.append(out["pixel_values"])
                grids.append(out["image_grid_thw"])
        length = max(len(ids) for ids, _, _ in rows)

        def left_pad(values: Tensor, fill: int) -> Tensor:
            return torch.cat([values.new_full((length - len(values),), fill), values])

        batch = {
            "input_ids": torch.stack([left_pad(ids, tokenizer.pad_token_id) for ids, _, _ in rows]),
            "attention_mask": torch.stack([left_pad(torch.ones_like(ids), 0) for ids, _, _ in rows]),
            "mm_token_type_ids": torch.stack([left_pad(types, 0) for _, types, _ in rows]),
            "labels": torch.stack([left_pad(labels, IGNORE_INDEX) for _, _, labels in rows]),
        }
        if pixel_values:
            batch["pixel_values"] = torch.cat(pixel_values)
            batch["image_grid_thw"] = torch.cat(grids)
        return BatchFeature(batch).to(self.vlm.device)

    def loss(self, conversations: list[Conversation]) -> Tensor:
        """The causal-LM cross-entropy averaged over the answer tokens of `conversations` (Mantis's L_lang)."""
        inputs = self.pack(conversations)
        if not (inputs["labels"] != IGNORE_INDEX).any():
            # Every answer was cut off by max_tokens: nothing to supervise (HF's mean would be NaN).
            return torch.zeros((), device=self.vlm.device)
        return self.vlm(**inputs, use_cache=False).loss

    @torch.no_grad()
    def answer_log_likelihood(self, conversations: list[Conversation]) -> Tensor:
        """(B,) summed log-probability of each conversation's answer tokens, to score candidate answers."""
        inputs = self.pack(conversations)
        labels = inputs.pop("labels")[:, 1:]
        logits = self.vlm(**inputs, use_cache=False).logits[:, :-1].float()
        supervised = labels != IGNORE_INDEX
        log_probs = logits.log_softmax(-1).gather(-1, labels.clamp(min=0).unsqueeze(-1)).squeeze(-1)
        return (log_probs * supervised).sum(1)

    @staticmethod
    def _questions(conversations: list[Conversation]) -> list[Conversation]:
        """The conversations without their last (assistant) turn."""
        return [Conversation(c.messages[:-1], c.images, c.meta) for c in conversations]

    @torch.no_grad()
    def generate(self, conversations: list[Conversation], max_new_tokens: int = 16) -> list[str]:
        """Greedy answers to the last question of each conversation (its last assistant turn is left out)."""
        inputs = self.pack(self._questions(conversations), add_generation_prompt=True)
        inputs.pop("labels")
        tokens = self.vlm.generate(**inputs, max_new_tokens=max_new_tokens, do_sample=False)
        answers = tokens[:, inputs["input_ids"].shape[1] :]
        return [text.strip() for text in self.processor.batch_decode(answers, skip_special_tokens=True)]

    @torch.no_grad()
    def answer_states(self, conversations: list[Conversation]) -> Tensor:
        """(B, D) last-layer LLM state at the position that predicts the first answer token of the last question."""
        inputs = self.pack(self._questions(conversations), add_generation_prompt=True)
        inputs.pop("labels")
        out = self.vlm.model(**inputs, use_cache=False)
        return out.last_hidden_state[:, -1].float()
