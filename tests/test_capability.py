"""The regression test for the collapse: a short CPU training of the tiny preset must make the actions follow the
image. In each scene a block of random colour, size and height sits on the left or on the right half of the front
image, and the correct action moves +x on one side, -x on the other; the instruction and the wrist image are the
same everywhere, so the front image is the only thing that tells the two apart.
"""

import torch
from lerobot.utils.constants import ACTION
from policy_fixtures import FRONT, FRONT_SIZE, WRIST, WRIST_SIZE, tiny_config

from lerobot_mantis.inference.conditioning import conditioning_report
from lerobot_mantis.modeling_mantis import MantisPolicy

STEPS, BATCH, SPEED = 250, 8, 0.8


def scenes(count: int, generator: torch.Generator, chunk_size: int) -> tuple[dict, torch.Tensor]:
    """A training-shaped batch (current + future frame) of `count` scenes and their side (0 left, 1 right)."""
    side = torch.randint(0, 2, (count,), generator=generator)
    images = 0.3 + 0.2 * torch.rand(count, 3, FRONT_SIZE, FRONT_SIZE, generator=generator)
    for i in range(count):
        size = int(torch.randint(28, 44, (1,), generator=generator))
        top = int(torch.randint(0, FRONT_SIZE - size, (1,), generator=generator))
        margin = int(torch.randint(4, 20, (1,), generator=generator))
        left = margin if side[i] == 0 else FRONT_SIZE - margin - size
        images[i, :, top : top + size, left : left + size] = torch.rand(3, 1, 1, generator=generator)
    actions = torch.zeros(count, chunk_size, 4)
    actions[..., 0] = torch.where(side == 1, SPEED, -SPEED)[:, None]
    batch = {
        FRONT: images[:, None].repeat(1, 2, 1, 1, 1),
        WRIST: torch.zeros(count, 2, 3, WRIST_SIZE, WRIST_SIZE),
        ACTION: actions,
        "task": ["pick up the block"] * count,
    }
    return batch, side


def predicted_side(policy: MantisPolicy, batch: dict) -> torch.Tensor:
    """1 where the predicted chunk moves +x on average, else 0 (one fixed noise seed)."""
    observation = {FRONT: batch[FRONT][:, 0], WRIST: batch[WRIST][:, 0], "task": batch["task"]}
    chunk = policy.predict_action_chunk(observation, generator=torch.Generator().manual_seed(0))
    return (chunk[..., 0].mean(1) > 0).long()


def train(policy: MantisPolicy, draw_batch) -> dict:
    """`STEPS` steps of the preset's optimizer on batches from `draw_batch(generator)`; the last step's parts."""
    preset = policy.config.get_optimizer_preset()
    optimizer = preset.build(policy.get_optim_params())
    generator = torch.Generator().manual_seed(1)
    for _ in range(STEPS):
        policy.train()
        loss, parts = policy.forward(draw_batch(generator))
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), preset.grad_clip_norm)
        optimizer.step()
    return parts


def test_actions_follow_the_image_after_a_short_training():
    torch.manual_seed(0)
    policy = MantisPolicy(tiny_config())
    parts = train(policy, lambda generator: scenes(BATCH, generator, policy.config.chunk_size)[0])

    held_out, side = scenes(64, torch.Generator().manual_seed(2), policy.config.chunk_size)
    # Which path carries the decision: the chunk change from rolling only the [ACT] states (or only the visual skip
    # tokens) across the held-out scenes, in noise-seed changes. Reported, not asserted, until the tiny preset
    # starts from a pretrained backbone (issue 30).
    observation = {FRONT: held_out[FRONT][:, 0], WRIST: held_out[WRIST][:, 0], "task": held_out["task"]}
    paths = conditioning_report(
        policy, {**observation, ACTION: held_out[ACTION]}, probes=("act_states", "visual_skip")
    )
    rolled = ", ".join(f"{name} {probe['change_vs_noise']:.3g}" for name, probe in paths["probes"].items())
    print(f"chunk change from rolling one head input alone, x a noise-seed change: {rolled}")
    accuracy = (predicted_side(policy, held_out) == side).float().mean().item()
    assert accuracy >= 0.9, f"the actions follow the image in only {accuracy:.0%} of unseen scenes ({rolled})"

    # Swapping the images across the batch must swap the actions with them.
    swapped = {**held_out, FRONT: held_out[FRONT].roll(1, 0)}
    follows_swap = (predicted_side(policy, swapped) == side.roll(1, 0)).float().mean().item()
    assert follows_swap >= 0.9, (
        f"after swapping the images, {follows_swap:.0%} of the actions follow them ({rolled})"
    )
    assert parts["spread_visual"] > 0.05, parts  # and the visual tokens did not collapse in training
