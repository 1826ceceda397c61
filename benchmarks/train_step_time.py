"""Time one Mantis training step split into backbone / VAE / DVF / action head / backward, and select_action latency.

    python benchmarks/train_step_time.py [--preset configs/policy/mantis_tiny.json ...] [--batch-size 8] [--steps 10]

Each component is timed on its own call (forward only), then a whole `forward` + backward + AdamW step is timed,
so the split shows where a step goes; the frozen VAE encode is reported separately because the DVF target is the
single largest fixed cost on CPU. Several presets are timed one after the other in the same process, and each train
step is also given as a multiple of the first preset's.
"""

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.utils.constants import ACTION

from lerobot_mantis.checkpoint.model_card import component_parameters
from lerobot_mantis.configuration_mantis import MantisConfig
from lerobot_mantis.modeling_mantis import MantisPolicy

FRONT, WRIST = "observation.images.front", "observation.images.wrist"


def build_policy(preset: Path, front: int, wrist: int, action_dim: int, **overrides) -> MantisPolicy:
    """The preset on the CPU with a front and a wrist camera of these sizes and an `action_dim` action."""
    config = MantisConfig.from_preset(preset, device="cpu", **overrides)
    config.input_features = {
        FRONT: PolicyFeature(FeatureType.VISUAL, (3, front, front)),
        WRIST: PolicyFeature(FeatureType.VISUAL, (3, wrist, wrist)),
    }
    config.output_features = {ACTION: PolicyFeature(FeatureType.ACTION, (action_dim,))}
    return MantisPolicy(config)


def make_batch(config: MantisConfig, batch_size: int, front: int, wrist: int, action_dim: int) -> dict:
    return {
        FRONT: torch.rand(batch_size, 2, 3, front, front),
        WRIST: torch.rand(batch_size, 2, 3, wrist, wrist),
        f"{FRONT}_is_pad": torch.zeros(batch_size, 2, dtype=torch.bool),
        ACTION: torch.rand(batch_size, config.chunk_size, action_dim) * 2 - 1,
        f"{ACTION}_is_pad": torch.zeros(batch_size, config.chunk_size, dtype=torch.bool),
        "task": ["push the block to the red target"] * batch_size,
    }


def timed(fn, repeats: int) -> float:
    """Median wall time of `fn` in milliseconds over `repeats` calls, after one warm-up call."""
    fn()
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - start) * 1000)
    return statistics.median(samples)


def forward_parts(policy: MantisPolicy, batch: dict, steps: int) -> dict[str, float]:
    """Median ms of each component's forward on its own (no grad)."""
    with torch.no_grad():
        encoded = policy.encode(batch)
        future = batch[FRONT][:, 1]
        latents = policy.dvf_head.encode_target(future)
        return {
            "backbone forward": timed(lambda: policy.encode(batch), steps),
            "VAE encode (frozen, no_grad)": timed(lambda: policy.dvf_head.encode_target(future), steps),
            "DVF head loss (connector + Sana)": timed(
                lambda: policy.dvf_head.loss(encoded.visual_tokens, encoded.foresight_states, latents), steps
            ),
            "action head loss (DiT)": timed(
                lambda: policy.action_head.loss(
                    encoded.action_states, batch[ACTION], **policy.action_head_inputs(batch, encoded)
                ),
                steps,
            ),
        }


def train_step_ms(policy: MantisPolicy, batch: dict, steps: int) -> float:
    """Median ms of a whole training step: forward, backward and AdamW."""
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=1e-4)

    def train_step():
        loss, _ = policy.forward(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    return timed(train_step, steps)


def select_action_ms(policy: MantisPolicy, batch: dict, steps: int) -> tuple[float, float]:
    """Median ms of a querying select_action (batch 1), and the mean per step over a whole chunk."""
    observation = {
        k: v[:1, 0] if k in (FRONT, WRIST) else v[:1] for k, v in batch.items() if k in (FRONT, WRIST, "task")
    }
    horizon = policy.config.n_action_steps

    def query():
        policy.reset()
        policy.select_action(observation)

    def one_chunk():
        policy.reset()
        for _ in range(horizon):
            policy.select_action(observation)

    return timed(query, steps), timed(one_chunk, steps) / horizon


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--preset",
        type=Path,
        nargs="+",
        default=[Path(__file__).parents[1] / "configs/policy/mantis_tiny.json"],
    )
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--front-size", type=int, default=128)
    parser.add_argument("--wrist-size", type=int, default=64)
    args = parser.parse_args(argv)
    first_step_ms = None
    for preset in args.preset:
        step_ms = report_preset(preset, args)
        first_step_ms = first_step_ms or step_ms
        print(f"train step vs {args.preset[0].name}: {step_ms / first_step_ms:.2f}x")
        sys.stdout.flush()


def report_preset(preset: Path, args: argparse.Namespace) -> float:
    """Print the figures of one preset; return its train step in ms."""
    torch.manual_seed(0)
    policy = build_policy(preset, args.front_size, args.wrist_size, action_dim=4)
    batch = make_batch(policy.config, args.batch_size, args.front_size, args.wrist_size, 4)
    policy.train()
    parts = forward_parts(policy, batch, args.steps)
    step_ms = train_step_ms(policy, batch, args.steps)
    forward_ms = sum(parts.values())
    policy.eval()
    query_ms, per_step_ms = select_action_ms(policy, batch, args.steps)
    params = {name: count / 1e6 for name, count in component_parameters(policy).items()}
    print(f"preset {preset.name}, batch {args.batch_size}, torch threads {torch.get_num_threads()}")
    print("parameters (M): " + ", ".join(f"{k} {v:.2f}" for k, v in params.items()))
    for name, ms in parts.items():
        print(f"  {name:<36} {ms:8.1f} ms  ({100 * ms / forward_ms:4.1f}% of forward)")
    print(f"  {'backward + AdamW (rest of the step)':<36} {step_ms - forward_ms:8.1f} ms")
    print(f"train step (forward + backward + AdamW)  {step_ms:8.1f} ms")
    print(f"select_action latency, query step (batch 1)  {query_ms:8.1f} ms")
    print(f"select_action mean over a {policy.config.n_action_steps}-step chunk     {per_step_ms:8.1f} ms")
    return step_ms


if __name__ == "__main__":
    main()
