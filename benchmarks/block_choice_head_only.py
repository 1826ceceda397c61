"""How fast can the DiT action head learn "go to the block the instruction names"? A head-only synthetic task.

    .venv/bin/python benchmarks/block_choice_head_only.py [--steps 1000] [--batch-size 8]

Each sample puts a gripper and three blocks at random positions in the state (the tiny preset's 61-d layout of the
zone task, padded with noise) and an instruction of 12 random filler tokens, one of which names a block. The target
chunk is the unit step from the gripper towards the named block. The head of the tiny preset's size is trained with
the state as one token or as one token per object (`state_token_sizes`), each with and without
`instruction_modulation`, and every 250 steps it prints how often the sampled chunk heads for the named block on 256
fresh samples (chance 1/3). This isolates the instruction x state product that FetchPickPlaceZones-v0 needs from
everything else the policy learns.
"""

import argparse

import torch
import torch.nn.functional as F
from tqdm import tqdm

from lerobot_mantis.model.action_head import DiTActionHead

WIDTH, TOKENS, CHUNK, STATE_DIM, BLOCKS, VOCAB = 256, 12, 4, 61, 3, 20


def make_batch(
    vocabulary: torch.Tensor,
    size: int,
    generator: torch.Generator,
    informative: float = 1.0,
    flag_moving: bool = False,
) -> dict:
    """States, instruction token states, the named block and the target chunk of `size` samples. Only the
    `informative` fraction of them moves towards the named block; the others hold still, as most recorded frames do."""
    blocks = torch.rand(size, BLOCKS, 3, generator=generator) * 2 - 1
    gripper = torch.rand(size, 3, generator=generator) * 2 - 1
    padding = torch.randn(size, STATE_DIM - 3 - 3 * BLOCKS, generator=generator) * 0.1
    named = torch.randint(0, BLOCKS, (size,), generator=generator)
    words = torch.randint(BLOCKS, VOCAB, (size, TOKENS), generator=generator)
    words[:, 3] = named  # the colour word's slot in "put the <colour> block ..."
    step = F.normalize(blocks[torch.arange(size), named] - gripper, dim=1)
    if informative < 1.0:
        moves = torch.rand(size, 1, generator=generator) < informative
        step = step * moves
        padding[:, :1] = moves  # the state tells a moving frame from a still one, as the gripper state does
    elif flag_moving:
        padding[:, :1] = 1.0  # held-out samples all move, and say so like the training samples do
    return {
        "state": torch.cat([gripper, blocks.flatten(1), padding], 1),
        "instruction": (vocabulary[words], torch.ones(size, TOKENS, dtype=torch.bool)),
        "named": named,
        "directions": blocks - gripper[:, None],
        "actions": torch.cat([step[:, None].expand(size, CHUNK, 3), torch.zeros(size, CHUNK, 1)], 2),
    }


def follow_rate(head: DiTActionHead, condition: torch.Tensor, batch: dict) -> float:
    """Fraction of samples whose sampled chunk's summed motion points most towards the named block."""
    head.eval()
    motion = head.sample(
        condition.expand(len(batch["named"]), -1, -1),
        state=batch["state"],
        instruction=batch["instruction"],
        generator=torch.Generator().manual_seed(0),
    )[:, :, :3].sum(1)
    head.train()
    chosen = F.cosine_similarity(motion[:, None], batch["directions"], dim=2).argmax(1)
    return float((chosen == batch["named"]).float().mean())


def train(
    modulation: bool, object_tokens: bool, steps: int, batch_size: int, informative: float, lr: float
) -> list[tuple[int, float]]:
    """Train one head from the same seed; (step, follow rate) every 250 steps. `object_tokens` gives the gripper,
    every block and the padding a state token each."""
    torch.manual_seed(0)
    vocabulary = F.rms_norm(torch.randn(VOCAB, WIDTH), (WIDTH,))
    head = DiTActionHead(
        condition_dim=WIDTH,
        action_dim=4,
        chunk_size=CHUNK,
        hidden_size=128,
        num_layers=3,
        num_heads=4,
        state_dim=STATE_DIM,
        state_token_sizes=(3, *[3] * BLOCKS, STATE_DIM - 3 - 3 * BLOCKS) if object_tokens else None,
        num_instruction_tokens=TOKENS,
        instruction_modulation=modulation,
        prediction_type="sample",
        clip_sample=True,
    )
    optimizer = torch.optim.AdamW(head.parameters(), lr=lr, weight_decay=0.1)
    condition = torch.randn(1, head.num_condition_tokens, WIDTH) * 0.1  # [ACT] states that carry nothing
    generator = torch.Generator().manual_seed(1)
    held_out = make_batch(vocabulary, 256, torch.Generator().manual_seed(99), flag_moving=informative < 1)
    rates = []
    for step in tqdm(range(1, steps + 1), desc=f"modulation={modulation} object_tokens={object_tokens}"):
        batch = make_batch(vocabulary, batch_size, generator, informative)
        loss = head.loss(
            condition.expand(batch_size, -1, -1),
            batch["actions"],
            state=batch["state"],
            instruction=batch["instruction"],
        )
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step % 250 == 0:
            with torch.no_grad():
                rates.append((step, follow_rate(head, condition, held_out)))
    return rates


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument(
        "--informative",
        type=float,
        default=1.0,
        help="fraction of training samples that move towards the named block (FetchPickPlaceZones-v0: ~0.15)",
    )
    parser.add_argument(
        "--lr", type=float, default=3e-4, help="AdamW learning rate (the tiny preset's: 3e-4)"
    )
    parser.add_argument("--variant", choices=("all", "object-tokens+modulation"), default="all")
    args = parser.parse_args()
    variants = (
        [(o, m) for o in (False, True) for m in (False, True)] if args.variant == "all" else [(True, True)]
    )
    for object_tokens, modulation in variants:
        for step, rate in train(
            modulation, object_tokens, args.steps, args.batch_size, args.informative, args.lr
        ):
            print(
                f"object tokens={object_tokens!s:5}  instruction_modulation={modulation!s:5}  step {step:5d}  "
                f"heads for the named block: {rate:.0%}"
            )


if __name__ == "__main__":
    main()
