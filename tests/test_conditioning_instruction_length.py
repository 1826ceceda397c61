"""The tiny preset's instruction path sees every instruction of every task whole (`action_instruction_tokens`)."""

from policy_fixtures import tiny_config

from lerobot_mantis.envs.instructions import INSTRUCTIONS, MULTI_OBJECT_INSTRUCTIONS, instruction_sets_for
from lerobot_mantis.model.backbone import MantisBackbone


def every_instruction() -> list[tuple[str, str, str]]:
    """(task, set, text) of every instruction of every set of every task."""
    rows = []
    for task in {**INSTRUCTIONS, **MULTI_OBJECT_INSTRUCTIONS}:
        for name in instruction_sets_for(task):
            if task in INSTRUCTIONS:
                texts = INSTRUCTIONS[task][name]
            else:
                texts = [text for text, _, _ in MULTI_OBJECT_INSTRUCTIONS[task][name].texts()]
            rows += [(task, name, text) for text in texts]
    return rows


def test_the_tiny_presets_instruction_path_covers_the_longest_instruction():
    config = tiny_config()
    backbone = MantisBackbone(config)
    rows = every_instruction()
    lengths = backbone.instruction_lengths([text for _, _, text in rows])
    cut = [(n, *row) for n, row in zip(lengths, rows, strict=True) if n > config.action_instruction_tokens]
    assert not cut, (
        f"{len(cut)} instructions are longer than the tiny preset's action_instruction_tokens "
        f"({config.action_instruction_tokens}), so the instruction path would not see their end; the longest "
        f"({max(cut)[0]} tokens): {max(cut)[1:]}. Raise action_instruction_tokens in configs/policy/mantis_tiny.json."
    )
    # The count is the prompt's: what the instruction path reads.
    tokenizer = backbone.processor.tokenizer
    assert lengths[0] == len(tokenizer(rows[0][2], add_special_tokens=False).input_ids) > 0
