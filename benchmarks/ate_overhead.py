"""Overhead of ATE's patch selection relative to one model query, on the tiny preset (CPU).

ATE adds two costs to a step: the instruction -> primary-image attention probe inside each query (target patches)
and, at every step, fitting the primary frame to the token grid, the dynamic patches against the previous frame,
the overlap test and the top-k targets (`AdaptiveSchedule.due` + `record`). The frame comes already resized to the
backbone's input size, as `select_action` resizes it once for both the backbone and the motion test. The probe is
measured as the paired difference between backbone passes with and without it. For reference it also times the
official route: eager attention in every layer with `output_attentions=True`.

The variants run interleaved and are timed in process CPU time, so load from other processes on a shared machine
skews them alike; medians over the repetitions.

    python benchmarks/ate_overhead.py [--batch-size 1] [--reps 50] [--threads 1]
"""

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

from lerobot_mantis.model.image_prep import resize_center_crop

sys.path.insert(0, str(Path(__file__).parent))
from train_step_time import FRONT, WRIST, build_policy  # noqa: E402

TINY_PRESET = Path(__file__).resolve().parents[1] / "configs" / "policy" / "mantis_tiny.json"


def cpu_ms(fn) -> float:
    start = time.process_time()
    fn()
    return 1e3 * (time.process_time() - start)


def observation(batch_size: int) -> dict:
    """An observation as lerobot-eval hands it to select_action."""
    generator = torch.Generator().manual_seed(1)
    return {
        FRONT: torch.rand(batch_size, 3, 128, 128, generator=generator),
        WRIST: torch.rand(batch_size, 3, 64, 64, generator=generator),
        "task": ["push the block to the red target"] * batch_size,
    }


def timed_variants(policy, batch: dict, reps: int) -> dict[str, list[float]]:
    """CPU ms of every variant per repetition, interleaved: a query, a backbone pass without and with the attention
    probe, the eager-attention route, and ATE's patch selection of a step."""
    backbone, schedule = policy.backbone, policy.ate_schedule
    primary_key = policy.config.camera_keys[0]
    moved = {
        **batch,
        primary_key: resize_center_crop(batch[primary_key].flip(-1), policy.config.primary_image_size),
    }
    inputs = backbone.pack(*policy.camera_inputs(batch), batch["task"], gap=policy.config.gap)
    everyone = torch.ones(len(batch["task"]), dtype=torch.bool)
    attention = policy.query(batch, attention=True)[1]

    def patch_selection():
        schedule.due(*policy.token_frames(moved))
        schedule.record(everyone, attention)

    def eager_backbone():
        backbone.vlm.set_attn_implementation("eager")
        try:
            backbone(inputs, output_attentions=True)
        finally:
            backbone.vlm.set_attn_implementation("sdpa")

    fns = {
        "query": lambda: policy.query(batch),
        "backbone": lambda: backbone(inputs),
        "probed": lambda: backbone(inputs, text_to_image_attention=True),
        "eager": eager_backbone,
        "select": patch_selection,
    }
    schedule.due(*policy.token_frames(batch))
    schedule.record(everyone, attention)
    for fn in fns.values():  # warm-up
        fn()
    timings = {name: [] for name in fns}
    for _ in range(reps):
        for name, fn in fns.items():
            timings[name].append(cpu_ms(fn))
    return timings


def print_overhead(timings: dict[str, list[float]], layers: int, header: str) -> None:
    """Medians of the variants, and the probe and eager route as paired differences to the plain backbone."""
    ms = {name: statistics.median(values) for name, values in timings.items()}
    probe = statistics.median(p - b for p, b in zip(timings["probed"], timings["backbone"], strict=True))
    eager = statistics.median(e - b for e, b in zip(timings["eager"], timings["backbone"], strict=True))

    def share(value: float) -> str:
        return f"{value:7.2f} ms = {100 * value / ms['query']:5.1f}% of a query"

    print(header)
    print(f"  one query (backbone {ms['backbone']:.1f} ms + DiT sampling)   {ms['query']:7.2f} ms")
    print(f"  attention probe, {layers} layers (per query)          {share(probe)}")
    print(f"  patch selection (per step)                        {share(ms['select'])}")
    print(f"  ATE overhead of a querying step                   {share(probe + ms['select'])}")
    print(f"  official route, eager attention + weights (extra) {share(eager)}")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--batch-size", type=int, default=1)
    parser.add_argument("--reps", type=int, default=50)
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    policy = build_policy(TINY_PRESET, 128, 64, action_dim=4, inference_mode="adaptive").eval()
    with torch.no_grad():
        timings = timed_variants(policy, observation(args.batch_size), args.reps)
    header = f"tiny preset, batch {args.batch_size}, {torch.get_num_threads()} torch thread(s), {args.reps} reps, CPU time"
    print_overhead(timings, len(policy.backbone.attention_modules()), header)


if __name__ == "__main__":
    main()
