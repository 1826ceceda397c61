"""Write an example front-camera frame of each multi-object Fetch task, with one instruction per set for its scene.

    python examples/multi_object_frames.py [--seed 0] [--size 128] [--output outputs/multi_object]

For each task it saves ``<task>.png`` (the 128 px front view a policy sees) and ``<task>_x4.png`` (the same
frame enlarged for viewing), and prints the ID, paraphrase and reasoning instruction of the same ground truth.
"""

import argparse
from pathlib import Path

import numpy as np
from PIL import Image

from lerobot_mantis.envs import MULTI_OBJECT_TASKS, make_fetch_env
from lerobot_mantis.envs.instructions import MULTI_OBJECT_INSTRUCTION_SETS

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    """Render the first frame of each task at `--seed` and print its instructions set by set."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--size", type=int, default=128, help="front camera side in px")
    parser.add_argument("--output", type=Path, default=REPO / "outputs" / "multi_object")
    args = parser.parse_args()
    args.output.mkdir(parents=True, exist_ok=True)

    for task in MULTI_OBJECT_TASKS:
        env = make_fetch_env(task, front_size=args.size)
        try:
            observation, _ = env.reset(seed=args.seed)
            scene = env.env.unwrapped
            frame = Image.fromarray(observation["pixels"]["front"])
            path = args.output / f"{task}.png"
            frame.save(path)
            frame.resize((4 * args.size, 4 * args.size), Image.NEAREST).save(args.output / f"{task}_x4.png")
            truth = (scene.instruction.object, scene.instruction.destination)
            print(f"{task} (seed {args.seed}): {path}")
            # A reach has no destination.
            print(f"  ground truth: {' -> '.join(name for name in truth if name)}")
            rng = np.random.default_rng(args.seed)
            for name in MULTI_OBJECT_INSTRUCTION_SETS:
                options = [i.text for i in scene.instructions(name) if (i.object, i.destination) == truth]
                print(f"  {name:10s} {options[rng.integers(len(options))]!r}")
        finally:
            env.close()


if __name__ == "__main__":
    main()
