"""The main job on the embedded default: record Fetch demos, train tiny Mantis with lerobot-train, evaluate it.

    python examples/demo.py [--task FetchReach-v4] [--episodes 50] [--steps 800] [--eval-episodes 10] [--no-state]

Everything runs offline on a CPU. Re-running reuses the recorded dataset and a finished training run, so the
command is idempotent; pass --fresh to start over. Outputs land under --output (default outputs/demo/<task>):
the dataset, the lerobot-train run (checkpoints, train.log, loss_curve.png) and the lerobot-eval run (eval_info.json,
videos).
"""

import argparse
import json
import shutil
import sys
from pathlib import Path

from lerobot_mantis.tools.training_runs import plot_losses, run_logged

REPO = Path(__file__).resolve().parents[1]
TINY_PRESET = REPO / "configs" / "policy" / "mantis_tiny.json"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--task", default="FetchReach-v4")
    parser.add_argument("--episodes", type=int, default=50, help="expert episodes to record")
    parser.add_argument("--steps", type=int, default=800, help="training steps")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument(
        "--state",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="condition the action head on the robot state too (--policy.use_state); --no-state trains from "
        "the cameras and the instruction alone, which needs far more than the demo's steps",
    )
    parser.add_argument(
        "--output",
        type=Path,
        default=None,
        help="default: outputs/demo/<task>, or <task>-pixels with --no-state",
    )
    parser.add_argument(
        "--fresh", action="store_true", help="delete earlier demo outputs for this task first"
    )
    args = parser.parse_args(argv)

    run_name = args.task if args.state else f"{args.task}-pixels"
    output = (args.output or REPO / "outputs" / "demo" / run_name).resolve()
    if args.fresh:
        shutil.rmtree(output, ignore_errors=True)
    output.mkdir(parents=True, exist_ok=True)
    dataset_root, train_dir, eval_dir = output / "dataset", output / "train", output / "eval"
    bin_dir = Path(sys.executable).parent

    if dataset_root.exists():
        print(f"[1/3] Reusing the recorded dataset at {dataset_root}")
    else:
        from lerobot_mantis.datagen.record import record_dataset

        print(f"[1/3] Recording {args.episodes} scripted {args.task} episodes")
        summary = record_dataset(args.task, args.episodes, dataset_root)
        print(json.dumps(summary, indent=2))

    checkpoint = train_dir / "checkpoints" / "last" / "pretrained_model"
    if checkpoint.exists():
        print(f"[2/3] Reusing the trained checkpoint at {checkpoint}")
    else:
        shutil.rmtree(train_dir, ignore_errors=True)
        print(f"[2/3] Training tiny Mantis for {args.steps} steps with lerobot-train")
        train_log = output / "train.log"
        run_logged(
            [
                str(bin_dir / "lerobot-train"),
                f"--policy=include {TINY_PRESET}",
                f"--policy.use_state={str(args.state).lower()}",
                f"--dataset.repo_id=local/{args.task}",
                f"--dataset.root={dataset_root}",
                f"--output_dir={train_dir}",
                f"--steps={args.steps}",
                f"--batch_size={args.batch_size}",
                f"--save_freq={args.steps}",
                f"--log_freq={max(1, args.steps // 40)}",
                "--num_workers=0",
                "--wandb.enable=false",
            ],
            train_log,
            cwd=REPO,
        )
        prediction_type = json.loads(TINY_PRESET.read_text())["action_prediction_type"]
        plot = plot_losses(train_log, output / "loss_curve.png", prediction_type)
        if plot:
            print(f"Loss curves: {plot}")

    print(f"[3/3] Evaluating on {args.eval_episodes} {args.task} episodes with lerobot-eval")
    shutil.rmtree(eval_dir, ignore_errors=True)
    run_logged(
        [
            str(bin_dir / "lerobot-eval"),
            f"--policy.path={checkpoint}",
            "--env.type=fetch",
            f"--env.task={args.task}",
            f"--eval.n_episodes={args.eval_episodes}",
            f"--eval.batch_size={min(5, args.eval_episodes)}",
            "--eval.use_async_envs=false",
            f"--output_dir={eval_dir}",
        ],
        output / "eval.log",
        cwd=REPO,
    )
    info = json.loads((eval_dir / "eval_info.json").read_text())
    overall = info["overall"]
    videos = sorted(str(p) for p in (eval_dir / "videos").rglob("*.mp4"))
    print("\n=== Mantis demo summary ===")
    print(f"task:          {args.task}")
    print(f"success rate:  {overall['pc_success']:.1f}% over {overall['n_episodes']} episodes")
    print(f"checkpoint:    {checkpoint}")
    print(f"eval results:  {eval_dir / 'eval_info.json'}")
    print(f"videos:        {len(videos)} in {eval_dir / 'videos'}")
    if (output / "loss_curve.png").exists():
        print(f"loss curves:   {output / 'loss_curve.png'}")


if __name__ == "__main__":
    main()
