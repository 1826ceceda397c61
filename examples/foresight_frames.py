"""Predicted vs real future frames along one episode, with the Python API.

    python examples/foresight_frames.py [--policy-path DIR] [--dataset-root DIR] [--episode 0] [--steps 30]

Every `gap` steps of the episode, the DVF head predicts o_{t+gap} from o_t; the strip shows o_t, the real
o_{t+gap}, its DC-AE reconstruction and the prediction, with PSNR per row for the prediction and for persistence
(o_t as the prediction). `mantis-foresight` measures the same over many episodes. Defaults are the outputs of
`examples/demo.py` on FetchReach-v4.
"""

import argparse
from pathlib import Path

from lerobot_mantis.tools.foresight_eval import (
    evaluate_foresight,
    foresight_batch,
    load_policy,
    open_dataset,
    write_grid,
)

DEMO = Path(__file__).resolve().parents[1] / "outputs" / "demo" / "FetchReach-v4"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--policy-path", type=Path, default=DEMO / "train/checkpoints/last/pretrained_model")
    parser.add_argument("--dataset-root", type=Path, default=DEMO / "dataset")
    parser.add_argument("--episode", type=int, default=0)
    parser.add_argument("--steps", type=int, default=30, help="DVF sampling steps")
    parser.add_argument("--output", type=Path, default=Path("outputs/foresight/episode_strip.png"))
    args = parser.parse_args()

    policy, preprocessor = load_policy(args.policy_path)
    gap = policy.config.gap
    dataset = open_dataset(args.dataset_root, policy)
    row = dataset.meta.episodes[args.episode]
    indices = list(range(row["dataset_from_index"], row["dataset_to_index"] - gap, gap))
    batch = foresight_batch(dataset, indices, policy, preprocessor)
    print(f'Episode {args.episode}: "{batch["task"][0]}", {len(indices)} predictions {gap} steps ahead')

    result = evaluate_foresight(policy, batch, args.steps)
    frames, metrics = result["frames"], result["metrics"]
    for name in ("psnr", "persistence_psnr"):
        print(f"{name:17s} per step (dB): {[round(v, 1) for v in metrics[name].tolist()]}")
    columns = {
        "o_t": frames["current"],
        f"real o_t+{gap}": frames["future"],
        "DC-AE(real)": frames["reconstructed"],
        "predicted": frames["predicted"],
    }
    print(f"Wrote {write_grid(args.output, columns)}")


if __name__ == "__main__":
    main()
