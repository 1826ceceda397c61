"""Predicted vs real future frames along one episode, with the Python API.

    python examples/foresight_frames.py [--policy-path DIR] [--dataset-root DIR] [--episode 0] [--steps 30]

Every `gap` steps of the episode, the DVF head predicts o_{t+gap} from o_t; the strip shows o_t, the real
o_{t+gap} and the prediction decoded by the DC-AE and by a probe decoder fitted on the other episodes (see
`lerobot_mantis.tools.foresight_eval`), with PSNR/SSIM per row. `mantis-foresight` compares a trained and an untrained
policy over many episodes. Defaults are the outputs of `examples/demo.py` on FetchReach-v4.
"""

import argparse
from pathlib import Path

import torch
from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata

from lerobot_mantis.model.image_prep import resize_center_crop
from lerobot_mantis.modeling_mantis import MantisPolicy
from lerobot_mantis.tools.foresight_eval import (
    LOCAL_REPO_ID,
    ProbeDecoder,
    probe_frames,
    psnr,
    ssim,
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

    policy = MantisPolicy.from_pretrained(args.policy_path)
    gap, dvf = policy.config.gap, policy.dvf_head
    primary = policy.config.camera_keys[0]
    fps = LeRobotDatasetMetadata(LOCAL_REPO_ID, root=args.dataset_root).fps
    cameras = [key for key in policy.config.camera_keys if key]
    dataset = LeRobotDataset(
        LOCAL_REPO_ID, root=args.dataset_root, delta_timestamps={key: [0.0, gap / fps] for key in cameras}
    )
    row = dataset.meta.episodes[args.episode]
    items = [dataset[i] for i in range(row["dataset_from_index"], row["dataset_to_index"] - gap, gap)]
    batch = {key: torch.stack([item[key] for item in items]) for key in cameras}
    batch["task"] = [item["task"] for item in items]
    print(f'Episode {args.episode}: "{batch["task"][0]}", {len(items)} predictions {gap} steps ahead')

    latents = policy.predict_future_latents(batch, args.steps, torch.Generator().manual_seed(0))
    probe = ProbeDecoder.fit(dvf, probe_frames(args.dataset_root, policy, {args.episode}))
    current, real = (resize_center_crop(batch[primary][:, i], dvf.image_size) for i in (0, 1))
    columns = {"o_t": current, f"real o_t+{gap}": real, "probe": probe(latents), "DC-AE": dvf.decode(latents)}
    for name in ("probe", "DC-AE"):
        print(f"{name:6s} PSNR per step (dB): {[round(v, 1) for v in psnr(columns[name], real).tolist()]}")
        print(f"{name:6s} SSIM per step:      {[round(v, 3) for v in ssim(columns[name], real).tolist()]}")
    print(f"Wrote {write_grid(args.output, columns)}")


if __name__ == "__main__":
    main()
