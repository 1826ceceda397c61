"""What the fault checks cost on the normal path, A/B interleaved in one process (tiny preset, batch 8, CPU):

    python benchmarks/fault_check_overhead.py [--rounds 20]

- training step (forward + backward + LeRobot's gradient clipping + the preset MantisAdamW step), alternating a step
  without and a step with the optimizer's non-finite-gradient check; the non-finite-loss check in `forward` runs in
  both (it reads the loss floats `forward` already logs) and is timed on its own;
- `select_action` (a model query, and the mean over a chunk): no fault check runs in it, timed for reference;
- one step of the pixel Fetch env, with and without its non-finite-action check;
- the NaN/inf weight check that saving and loading run, on the whole state dict.

Each pair alternates which side goes first, so a shared machine's load falls on both alike; medians are printed.
"""

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from train_step_time import build_policy, make_batch, select_action_ms, timed  # noqa: E402

from lerobot_mantis.checkpoint.files import refuse_non_finite  # noqa: E402
from lerobot_mantis.envs import FetchPixelObservation  # noqa: E402
from lerobot_mantis.training import optimizer as mantis_optimizer  # noqa: E402

PRESET = Path(__file__).resolve().parents[1] / "configs/policy/mantis_tiny.json"


def ms(fn) -> float:
    start = time.perf_counter()
    fn()
    return (time.perf_counter() - start) * 1000


def interleaved(without, with_check, rounds: int) -> tuple[float, float]:
    """Median ms of `without` and `with_check`, called alternately (order flipped every round) after a warm-up."""
    without()
    with_check()
    times = {without: [], with_check: []}
    for index in range(rounds):
        for fn in (without, with_check) if index % 2 == 0 else (with_check, without):
            times[fn].append(ms(fn))
    return statistics.median(times[without]), statistics.median(times[with_check])


def train_steps(policy, batch, rounds: int) -> tuple[float, float, float]:
    """(step without, step with the gradient check, the gradient check alone) in ms."""
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    hooks = optimizer._optimizer_step_pre_hooks
    check_id = next(i for i, hook in hooks.items() if hook is mantis_optimizer._refuse_non_finite_gradients)
    check = hooks.pop(check_id)

    def step():
        loss, _ = policy.forward(batch)
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), policy.config.optimizer_grad_clip_norm)
        optimizer.step()

    def step_with_check():
        hooks[check_id] = check
        try:
            step()
        finally:
            hooks.pop(check_id)

    policy.train()
    without, with_check = interleaved(step, step_with_check, rounds)
    alone = timed(lambda: check(optimizer, (), {}), rounds)
    return without, with_check, alone


def env_steps(rounds: int) -> tuple[float, float]:
    """One pixel FetchReach step through the wrapper's checked `step`, and past the check."""
    env = gym.make("lerobot_mantis/FetchReach-v4", disable_env_checker=True)
    while not isinstance(env, FetchPixelObservation):
        env = env.env
    env.reset(seed=0)
    action = np.zeros(4, dtype=np.float32)
    result = interleaved(lambda: gym.ObservationWrapper.step(env, action), lambda: env.step(action), rounds)
    env.close()
    return result


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--rounds", type=int, default=20, help="pairs of timed calls per measure")
    args = parser.parse_args(argv)

    torch.manual_seed(0)
    policy = build_policy(PRESET, 128, 64, action_dim=4)
    batch = make_batch(policy.config, 8, 128, 64, 4)
    step, step_checked, gradient_check = train_steps(policy, batch, args.rounds)
    losses = {"loss_action": 0.5, "loss_dvf": 3.0}
    loss_check = timed(lambda: all(map(math.isfinite, losses.values())), args.rounds)
    policy.eval()
    query, per_step = select_action_ms(policy, batch, args.rounds)
    env_step, env_step_checked = env_steps(args.rounds)
    state = policy.state_dict()
    weight_check = timed(lambda: refuse_non_finite(state.items(), "the policy"), args.rounds)

    print(
        f"tiny preset, batch 8, {torch.get_num_threads()} torch thread(s), medians of {args.rounds} A/B pairs"
    )
    print(f"  train step   without gradient check {step:8.1f} ms   with {step_checked:8.1f} ms")
    print(f"    gradient check alone {gradient_check:.2f} ms, loss check alone {loss_check * 1000:.1f} us")
    print(f"  select_action (no check inside): query {query:.1f} ms, mean over a chunk {per_step:.1f} ms")
    print(f"  Fetch env step without action check {env_step:8.2f} ms   with {env_step_checked:8.2f} ms")
    print(f"  NaN/inf weight check at save/load: {weight_check:.1f} ms for {len(state)} tensors")


if __name__ == "__main__":
    main()
