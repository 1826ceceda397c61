"""Benchmark harness: Mantis-tiny against LeRobot's ACT and Diffusion Policy on Fetch and Meta-World.

    python benchmarks/harness.py --budget quick                   # every suite at the quick budget
    python benchmarks/harness.py --budget full                    # the reported budget
    python benchmarks/harness.py --budget smoke                   # minutes: proves the pipeline end to end
    python benchmarks/harness.py --budget quick --list            # the cells, and which are done
    python benchmarks/harness.py --budget quick --report-only     # tables and plots from the cell JSONs only

Suites; a cell is (policy, task, seed, variant), the variant being a training ablation, an inference mode or an
instruction set:
* main: Mantis-tiny, ACT and Diffusion Policy on every Fetch and Meta-World task of the budget and every seed; on
  Fetch the intermediate checkpoints are evaluated too (success vs training step, the paper's Fig. 6);
* ablation: Mantis vanilla DVF / flawed-DVF (no current-frame skip path) / no DVF on the focus task (Table 2);
* inference: Mantis chunk / temporal_ensemble / adaptive on the focus task: success and model queries per episode;
* instructions: Mantis (language-supervised) vs Mantis-LU (not) on the Fetch env's in-distribution vs held-out
  paraphrases (needs --language-data and the Mantis language-supervision fields; skipped otherwise);
* speed: train step time, select_action latency and peak memory of every policy at the benchmark's sizes and at
  LeRobot's default sizes, measured back to back in one run, as ratios to Mantis-tiny.

Every policy trains with `lerobot-train` on the same recorded dataset with the same steps, batch size and seed, and
is evaluated with `lerobot-eval` (Mantis: `lerobot_mantis.evaluate`, lerobot-eval plus inference counts) on the
same episode seeds (EVAL_SEED onwards; the recordings use seeds 0..). A cell whose result JSON exists is not
recomputed, and a finished training or evaluation is reused by every cell that needs it, so an interrupted run
continues where it stopped. Outputs under --output (default
outputs/benchmarks/<budget>): results.md, results.json, plots/*.png, cells/<suite>/*.json (one per cell),
datasets/, runs/<task>/<policy>-<variant>/seed<k>/ (train log, loss curve, checkpoints, evaluations).
"""

import argparse
import contextlib
import dataclasses
import json
import os
import platform
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from filelock import FileLock, Timeout
from tqdm import tqdm

from lerobot_mantis.cli_runs import EVALUATION_ENV, parse_train_log, plot_losses, run_logged
from lerobot_mantis.metaworld_record import BENCHMARK_TASKS

REPO = Path(__file__).resolve().parents[1]
TINY_PRESET = REPO / "configs" / "policy" / "mantis_tiny.json"
EVAL_SEED = 1000  # lerobot-eval's default start seed, the same for every cell
# Expert episodes for the held-out action error: seeds disjoint from the recordings (0..) and the evaluations (1000..).
HELD_OUT_SEED = 5000
HELD_OUT_EPISODES = 5
# One lerobot-eval on Meta-World (5 envs × 500 steps of 480² frames) peaks at ≈ 6 GB of RSS for each of the
# three policies with EVALUATION_ENV (10-14 GB for ACT / DP without it), so by default harness processes on
# one machine take turns through this lock.
METAWORLD_EVAL_LOCK = Path(tempfile.gettempdir()) / "lerobot_mantis-metaworld-eval.lock"
FETCH_CAMERA_SIZE = 128  # front and wrist alike: Diffusion Policy needs every camera at the same shape
POLICIES = ("mantis", "act", "diffusion")
POLICY_LABELS = {"mantis": "Mantis-tiny", "act": "ACT", "diffusion": "Diffusion Policy"}
SUITES = ("main", "ablation", "inference", "instructions", "speed")
ABLATIONS = ("vanilla", "flawed_dvf", "no_dvf")
INFERENCE_MODES = ("chunk", "temporal_ensemble", "adaptive")
INSTRUCTION_SETS = ("id", "heldout")
COMMON_POLICY_ARGS = ["--policy.device=cpu", "--policy.push_to_hub=false"]
# What the suites train ("benchmark": CPU-sized) and LeRobot's own sizes ("default", speed suite only; Mantis-tiny has
# one size, the paper-sized model does not fit this machine). ACT and DP would fetch ImageNet resnet18 weights from
# the hub, so their backbones start from scratch like Mantis-tiny's.
POLICY_ARGS = {
    ("mantis", "benchmark"): [f"--policy=include {TINY_PRESET}"],
    ("act", "benchmark"): [
        "--policy.type=act",
        "--policy.pretrained_backbone_weights=null",
        "--policy.chunk_size=10",
        "--policy.n_action_steps=10",
    ],
    ("diffusion", "benchmark"): [
        "--policy.type=diffusion",
        "--policy.pretrained_backbone_weights=null",
        # 128² Fetch and 480² Meta-World frames alike go to 128² and a random 115² crop (centre crop at eval).
        "--policy.resize_shape=[128,128]",
        "--policy.crop_ratio=0.9",
        "--policy.horizon=16",
        "--policy.n_action_steps=8",
        "--policy.down_dims=[128,256,512]",
        "--policy.noise_scheduler_type=DDIM",
        "--policy.num_inference_steps=10",
    ],
    ("act", "default"): ["--policy.type=act", "--policy.pretrained_backbone_weights=null"],
    ("diffusion", "default"): ["--policy.type=diffusion", "--policy.pretrained_backbone_weights=null"],
}
TRAIN_VARIANT_ARGS = {
    "vanilla": [],
    "flawed_dvf": ["--policy.dvf_residual=false"],
    "no_dvf": ["--policy.use_dvf=false"],
    # Language supervision: β = 0.1 on the conversations of --language-data (path appended by the harness), as in the
    # paper's real-robot fine-tune. Without it ("vanilla") the model is the paper's language-unsupervised Mantis-LU.
    "language": ["--policy.language_loss_weight=0.1"],
}


@dataclass(frozen=True)
class Budget:
    """How much data, training and evaluation every cell gets."""

    name: str
    steps: int
    batch_size: int
    episodes: int  # scripted Fetch episodes recorded per task (failures dropped)
    metaworld_episodes: int
    eval_episodes: int
    # A failed Meta-World episode runs 500 steps at ≈0.6 s each on a CPU (two 480² software renders per step), so
    # Meta-World cells evaluate their final checkpoint only, on this many episodes (LeRobot's protocol: 10 per task).
    metaworld_eval_episodes: int
    seeds: tuple[int, ...]
    ablation_seeds: tuple[int, ...]
    convergence_points: int  # checkpoints evaluated per main cell, evenly spaced, the last one included
    fetch_tasks: tuple[str, ...]
    metaworld_tasks: tuple[str, ...]
    focus_task: str  # the Fetch task of the ablation, inference, instructions and speed suites
    speed_steps: int
    speed_repeats: int
    speed_sizes: tuple[str, ...] = ("benchmark", "default")  # keys of POLICY_ARGS
    # The final checkpoint of every Fetch main cell again on this many scenes from EVAL_SEED (with the do-nothing
    # floor on the same scenes), when more than eval_episodes: a tighter success estimate than the checkpoints'.
    final_eval_episodes: int = 0

    @property
    def tasks(self) -> tuple[str, ...]:
        return self.fetch_tasks + self.metaworld_tasks

    def fingerprint(self) -> dict:
        """The fields that change what a cell computes: an output folder holds results of one fingerprint only."""
        keys = (
            "steps",
            "batch_size",
            "episodes",
            "metaworld_episodes",
            "eval_episodes",
            "metaworld_eval_episodes",
            "convergence_points",
        )
        return {key: getattr(self, key) for key in keys}


BUDGETS = {
    "smoke": Budget(
        "smoke",
        steps=10,
        batch_size=4,
        episodes=2,
        metaworld_episodes=1,
        eval_episodes=2,
        metaworld_eval_episodes=1,
        seeds=(0,),
        ablation_seeds=(0,),
        convergence_points=2,
        fetch_tasks=("FetchPush-v4",),
        metaworld_tasks=(),
        focus_task="FetchPush-v4",
        speed_steps=2,
        speed_repeats=2,
        speed_sizes=("benchmark",),  # DP's default 100 DDPM steps per query take minutes here
    ),
    "quick": Budget(
        "quick",
        steps=300,
        batch_size=8,
        episodes=30,
        metaworld_episodes=10,
        eval_episodes=10,
        metaworld_eval_episodes=10,
        seeds=(0,),
        ablation_seeds=(0, 1, 2),
        convergence_points=3,
        fetch_tasks=("FetchPush-v4", "FetchPickAndPlace-v4"),
        metaworld_tasks=(),
        focus_task="FetchPickAndPlace-v4",
        speed_steps=5,
        speed_repeats=5,
        final_eval_episodes=30,
    ),
    "full": Budget(
        "full",
        steps=5000,
        batch_size=8,
        episodes=100,
        metaworld_episodes=50,
        eval_episodes=50,
        metaworld_eval_episodes=10,
        seeds=(0, 1, 2),
        ablation_seeds=(0, 1, 2),
        convergence_points=5,
        fetch_tasks=("FetchPush-v4", "FetchPickAndPlace-v4"),
        metaworld_tasks=tuple(BENCHMARK_TASKS),
        focus_task="FetchPickAndPlace-v4",
        speed_steps=10,
        speed_repeats=10,
    ),
}


@dataclass(frozen=True)
class Run:
    """One `lerobot-train` run: a policy, its training variant, a task and a seed."""

    policy: str
    task: str
    seed: int
    variant: str = "vanilla"

    @property
    def name(self) -> str:
        return f"{self.policy}-{self.variant}"


@dataclass(frozen=True)
class Cell:
    """One table entry: a training run evaluated with one inference mode and instruction set."""

    suite: str
    run: Run
    inference_mode: str | None = None  # None: the checkpoint's own mode
    instruction_set: str = "id"
    convergence: bool = False  # also evaluate the intermediate checkpoints

    @property
    def eval_name(self) -> str:
        return f"{self.inference_mode or 'default'}-{self.instruction_set}"

    @property
    def id(self) -> str:
        return f"{self.run.task}__{self.run.name}__seed{self.run.seed}__{self.eval_name}"

    def describe(self) -> dict:
        return {
            "suite": self.suite,
            "policy": self.run.policy,
            "task": self.run.task,
            "seed": self.run.seed,
            "variant": self.run.variant,
            "inference_mode": self.inference_mode,
            "instruction_set": self.instruction_set,
        }


def mantis_config_fields() -> set[str]:
    """The fields of the installed MantisConfig: the inference and language suites need fields still landing."""
    from lerobot_mantis.configuration_mantis import MantisConfig

    return {f.name for f in dataclasses.fields(MantisConfig)}


def plan_cells(
    budget: Budget, suites: tuple[str, ...], policies: tuple[str, ...], language_data: Path | None
) -> tuple[list[Cell], list[str]]:
    """The cells of `suites` at `budget`, and a note for each suite skipped because what it needs is missing."""
    cells, skipped = [], []
    mantis_fields = mantis_config_fields()
    if "main" in suites:
        cells += [
            Cell("main", Run(policy, task, seed), convergence=not is_metaworld(task))
            for task in budget.tasks
            for policy in policies
            for seed in budget.seeds
        ]
    if "ablation" in suites:
        cells += [
            Cell("ablation", Run("mantis", budget.focus_task, seed, variant))
            for variant in ABLATIONS
            for seed in budget.ablation_seeds
        ]
    if "inference" in suites:
        if "inference_mode" in mantis_fields:
            cells += [
                Cell("inference", Run("mantis", budget.focus_task, seed), inference_mode=mode)
                for mode in INFERENCE_MODES
                for seed in budget.seeds
            ]
        else:
            skipped.append("inference: MantisConfig has no inference_mode field yet")
    if "instructions" in suites:
        cells_or_note = instruction_cells(budget, mantis_fields, language_data)
        if isinstance(cells_or_note, str):
            skipped.append(f"instructions: {cells_or_note}")
        else:
            cells += cells_or_note
    return cells, skipped


def instruction_cells(
    budget: Budget, mantis_fields: set[str], language_data: Path | None
) -> list[Cell] | str:
    """Hook of the instruction-generalisation table: Mantis ("language") vs Mantis-LU ("vanilla") on the focus task,
    each evaluated on the env's in-distribution and held-out paraphrases; a note saying why when it cannot run."""
    if not {"language_data_path", "language_loss_weight"} <= mantis_fields:
        return "MantisConfig has no language-supervision fields yet"
    if language_data is None:
        return "pass --language-data (a conversation set, e.g. from mantis-scene-qa)"
    return [
        Cell("instructions", Run("mantis", budget.focus_task, seed, variant), instruction_set=instruction_set)
        for variant in ("language", "vanilla")
        for instruction_set in INSTRUCTION_SETS
        for seed in budget.seeds
    ]


def is_metaworld(task: str) -> bool:
    return not task.startswith("Fetch")


def env_args(task: str, instruction_set: str = "id") -> list[str]:
    """lerobot-eval's --env.* arguments for `task`: the plugin's Fetch env or LeRobot's own Meta-World env."""
    if is_metaworld(task):
        return ["--env.type=metaworld", f"--env.task={task}"]
    return [
        "--env.type=fetch",
        f"--env.task={task}",
        f"--env.front_size={FETCH_CAMERA_SIZE}",
        f"--env.wrist_size={FETCH_CAMERA_SIZE}",
        f"--env.instruction_set={instruction_set}",
    ]


def train_args(
    policy: str,
    size: str,
    variant: str,
    dataset_root: Path,
    output_dir: Path,
    budget: Budget,
    seed: int,
    language_data: Path | None = None,
) -> list[str]:
    """lerobot-train's arguments (after the program name) for one run."""
    variant_args = list(TRAIN_VARIANT_ARGS[variant])
    if variant == "language":
        variant_args.append(f"--policy.language_data_path={language_data}")
    save_freq = max(1, budget.steps // budget.convergence_points)
    return [
        *POLICY_ARGS[(policy, size)],
        *COMMON_POLICY_ARGS,
        *variant_args,
        f"--dataset.repo_id=local/{dataset_root.name}",
        f"--dataset.root={dataset_root}",
        f"--output_dir={output_dir}",
        f"--steps={budget.steps}",
        f"--batch_size={budget.batch_size}",
        f"--save_freq={save_freq}",
        f"--log_freq={max(1, budget.steps // 50)}",
        f"--seed={seed}",
        "--num_workers=0",
        "--wandb.enable=false",
    ]


@contextlib.contextmanager
def exclusive(lock_path: Path, waiting_message: str):
    """Run the block while holding an exclusive lock on `lock_path`, shared by every process that names that file."""
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    lock = FileLock(lock_path, preserve_lock_file=True)
    try:
        lock.acquire(blocking=False)
    except Timeout:
        tqdm.write(waiting_message)
        lock.acquire()
    try:
        yield
    finally:
        lock.release()


def read_json(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.exists() else None


def write_json(path: Path, data: dict) -> None:
    """Write atomically, so an interrupt never leaves a truncated result that would count as finished."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=2))
    tmp.replace(path)


def machine_info() -> dict:
    """What the numbers were measured on; the load average matters on a shared machine."""
    import torch

    cpu = next(
        (
            line.split(":", 1)[1].strip()
            for line in Path("/proc/cpuinfo").read_text().splitlines()
            if "model name" in line
        ),
        platform.processor(),
    )
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "memory_gb": round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "load_average": os.getloadavg(),
    }


def read_eval(eval_dir: Path) -> dict:
    """Success and episode count from lerobot-eval's eval_info.json, plus the inference counts if they exist."""
    overall = json.loads((eval_dir / "eval_info.json").read_text())["overall"]
    summary = {
        "success": overall["pc_success"],
        "n_episodes": overall["n_episodes"],
        "avg_sum_reward": overall["avg_sum_reward"],
        "eval_s": overall["eval_s"],
    }
    counts = read_json(eval_dir / "inference_counts.json")
    if counts is not None:
        summary["inferences_per_episode"] = counts["overall"]["mean_inferences_per_episode"]
        summary["inferences_per_step"] = counts["overall"]["inferences_per_step"]
    return summary


def summarize_train_log(log_path: Path) -> dict:
    """Mean seconds per step (update + data loading), final loss and loss curve from a lerobot-train log."""
    rows = parse_train_log(log_path)
    timed = rows[1:] or rows  # the first logged window includes the warm-up
    params = dict(re.findall(r"num_(learnable|total)_params=(\d+)", log_path.read_text()))
    return {
        "params_m": int(params["total"]) / 1e6 if "total" in params else None,
        "trainable_params_m": int(params["learnable"]) / 1e6 if "learnable" in params else None,
        "step_s": statistics.mean(r["updt_s"] + r["data_s"] for r in timed) if timed else None,
        "final_loss": rows[-1]["loss"] if rows else None,
        "loss_curve": [{"step": r["step"], "loss": r["loss"]} for r in rows],
    }


def cell_result(
    cell: Cell, budget: Budget, record: dict, train: dict, evaluations: list[dict], cell_s: float
) -> dict:
    """A cell's result JSON from its recording, training and evaluation summaries (the last evaluation is final)."""
    final = evaluations[-1]
    return {
        **cell.describe(),
        "id": cell.id,
        "budget": budget.name,
        "success": final["success"],
        "n_episodes": final["n_episodes"],
        "inferences_per_episode": final.get("inferences_per_episode"),
        "inferences_per_step": final.get("inferences_per_step"),
        "convergence": [{"step": e["step"], "success": e["success"]} for e in evaluations],
        "train": train,
        "expert_success_rate": record.get("expert_success_rate"),
        # The work this cell did itself: a training or evaluation shared with an earlier cell counts there.
        "wall_s": {
            "record": 0.0 if record.get("reused") else record["seconds"],
            "train": 0.0 if train.get("reused") else train["wall_s"],
            "eval": sum(e["wall_s"] for e in evaluations if not e.get("reused")),
            "cell": cell_s,
        },
        "cpu_s": {
            "train": 0.0 if train.get("reused") else train.get("cpu_s", 0.0),
            "eval": sum(e.get("cpu_s", 0.0) for e in evaluations if not e.get("reused")),
        },
        "machine": machine_info(),
    }


def do_nothing_success(task: str, seeds: range) -> dict:
    """Success of a policy that never moves (zero actions) on the Fetch scenes of `seeds`: the floor every learner
    gets for free, since some scenes start with the object already at its goal."""
    import numpy as np

    from lerobot_mantis.envs import FetchEnv, make_fetch_env

    env_cfg = FetchEnv(task=task, front_size=FETCH_CAMERA_SIZE, wrist_size=FETCH_CAMERA_SIZE)
    env = make_fetch_env(task, **env_cfg.gym_kwargs)
    solved = []
    try:
        for seed in seeds:
            env.reset(seed=seed)
            success = terminated = truncated = False
            while not (terminated or truncated):
                _, _, terminated, truncated, info = env.step(np.zeros(env.action_space.shape, np.float32))
                success |= bool(info["is_success"])  # lerobot-eval's criterion: success at any step
            solved.append(success)
    finally:
        env.close()
    return {"task": task, "seeds": list(seeds), "solved": solved, "success": 100.0 * statistics.mean(solved)}


def held_out_action_error(checkpoint: Path, dataset_root: Path) -> dict:
    """Mean squared error between a checkpoint's first predicted action, clipped to Fetch's action space [-1, 1] as
    the env executes it, and the expert's, over every frame of the held-out expert episodes at `dataset_root`: a
    learning signal comparable across policies (each un-normalises its own way) that still moves while success sits
    at the do-nothing floor."""
    import torch
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets import LeRobotDataset
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors
    from lerobot.utils.constants import ACTION

    config = PreTrainedConfig.from_pretrained(checkpoint)
    config.device = "cpu"
    policy = get_policy_class(config.type).from_pretrained(checkpoint, config=config).eval()
    preprocessor, postprocessor = make_pre_post_processors(config, pretrained_path=str(checkpoint))
    dataset = LeRobotDataset(f"local/{dataset_root.name}", root=dataset_root)
    keys = [k for k in dataset.features if k.startswith("observation.")]
    errors = []
    with torch.no_grad():
        for index in range(len(dataset)):
            frame = dataset[index]
            policy.reset()  # a fresh query: the first action of a new chunk
            batch = preprocessor({k: frame[k] for k in keys} | {"task": frame["task"]})
            action = postprocessor(policy.select_action(batch)).clamp(-1.0, 1.0)
            errors.append(torch.mean((action[0] - frame[ACTION]) ** 2).item())
    return {"action_mse": statistics.mean(errors), "frames": len(errors), "episodes": dataset.num_episodes}


def constant_action_errors(dataset_root: Path, train_root: Path) -> dict:
    """The held-out action error of two constant predictors, the scale that makes a policy's error readable:
    always the zero action, and always the mean action of the training recording."""
    import torch
    from lerobot.datasets import LeRobotDataset
    from lerobot.utils.constants import ACTION

    def actions(root: Path) -> torch.Tensor:
        return torch.stack(
            list(LeRobotDataset(f"local/{root.name}", root=root).hf_dataset.with_format("torch")[ACTION])
        )

    held_out, train_mean = actions(dataset_root), actions(train_root).mean(dim=0)
    return {
        "zero_action_mse": torch.mean(held_out**2).item(),
        "training_mean_action_mse": torch.mean((held_out - train_mean) ** 2).item(),
    }


@dataclass
class Harness:
    """Runs cells under `output`, reusing every dataset, training and evaluation that is already complete."""

    output: Path
    budget: Budget
    bin_dir: Path = field(default_factory=lambda: Path(sys.executable).parent)
    language_data: Path | None = None
    keep_checkpoints: bool = False
    echo: bool = False
    metaworld_eval_lock: Path = METAWORLD_EVAL_LOCK

    def cell_path(self, cell: Cell) -> Path:
        return self.output / "cells" / cell.suite / f"{cell.id}.json"

    def run_dir(self, run: Run) -> Path:
        return self.output / "runs" / run.task / run.name / f"seed{run.seed}"

    def dataset_root(self, task: str) -> Path:
        return self.output / "datasets" / task

    def check_budget(self) -> None:
        """Refuse to mix budgets in one output folder, since finished cells would be reused across them."""
        path = self.output / "budget.json"
        stored = read_json(path)
        if stored is not None and stored["fingerprint"] != self.budget.fingerprint():
            raise SystemExit(
                f"{self.output} holds results of another budget ({stored['fingerprint']}); pass another --output."
            )
        write_json(
            path, {"budget": dataclasses.asdict(self.budget), "fingerprint": self.budget.fingerprint()}
        )

    def ensure_dataset(self, task: str) -> dict:
        """Record the task's scripted demonstrations once; return the recording summary."""
        root = self.dataset_root(task)
        summary_path = root.with_name(f"{task}.record.json")
        if root.exists():
            return (read_json(summary_path) or {"root": str(root), "task": task}) | {"reused": True}
        tqdm.write(f"recording {task}")
        if is_metaworld(task):
            from lerobot_mantis.metaworld_record import record_metaworld_dataset

            summary = record_metaworld_dataset(task, self.budget.metaworld_episodes, root)
        else:
            from lerobot_mantis.record import record_dataset

            summary = record_dataset(
                task, self.budget.episodes, root, front_size=FETCH_CAMERA_SIZE, wrist_size=FETCH_CAMERA_SIZE
            )
        write_json(summary_path, summary)
        return summary

    def train(self, run: Run) -> dict:
        """Train `run` with lerobot-train unless it finished before; return its summary (wall time, step time...)."""
        run_dir = self.run_dir(run)
        summary_path = run_dir / "train.json"
        if (summary := read_json(summary_path)) is not None:
            return summary | {"reused": True}
        dataset_root = self.dataset_root(run.task)
        train_dir, log_path = run_dir / "train", run_dir / "train.log"
        shutil.rmtree(train_dir, ignore_errors=True)  # an unfinished run: lerobot-train needs a new folder
        run_dir.mkdir(parents=True, exist_ok=True)
        args = train_args(
            run.policy,
            "benchmark",
            run.variant,
            dataset_root,
            train_dir,
            self.budget,
            run.seed,
            self.language_data,
        )
        tqdm.write(f"training {run.task} {run.name} seed {run.seed}")
        start = time.perf_counter()
        cpu = run_logged([str(self.bin_dir / "lerobot-train"), *args], log_path, cwd=REPO, echo=self.echo)
        wall = time.perf_counter() - start
        for state in (train_dir / "checkpoints").glob("*/training_state"):
            shutil.rmtree(state)  # optimizer state (ACT: ~400 MB per checkpoint); runs are never resumed
        summary = {
            "wall_s": wall,
            "cpu_s": cpu,
            "steps": self.budget.steps,
            **summarize_train_log(log_path),
            "loss_plot": str(plot)
            if (plot := plot_losses(log_path, run_dir / "loss_curve.png", run.name))
            else None,
        }
        write_json(summary_path, summary)
        return summary

    def checkpoint_steps(self, run: Run) -> list[int]:
        return sorted(
            int(p.name) for p in (self.run_dir(run) / "train" / "checkpoints").iterdir() if p.name.isdigit()
        )

    def checkpoint(self, run: Run, step: int) -> Path:
        checkpoints = self.run_dir(run) / "train" / "checkpoints"
        return (
            next(p for p in checkpoints.iterdir() if p.name.isdigit() and int(p.name) == step)
            / "pretrained_model"
        )

    def evaluate(self, cell: Cell, step: int, episodes: int | None = None) -> dict:
        """Evaluate the run's checkpoint at `step` with lerobot-eval on `episodes` (default: the budget's) unless
        done before; return its summary."""
        default = (
            self.budget.metaworld_eval_episodes if is_metaworld(cell.run.task) else self.budget.eval_episodes
        )
        n = default if episodes is None else episodes
        name = f"step{step:06d}" if n == default else f"step{step:06d}-{n}episodes"
        eval_dir = self.run_dir(cell.run) / "eval" / cell.eval_name / name
        if (summary := read_json(eval_dir.with_suffix(".json"))) is not None:
            return summary | {"reused": True}
        shutil.rmtree(eval_dir, ignore_errors=True)
        eval_dir.parent.mkdir(parents=True, exist_ok=True)
        mode_args = [f"--policy.inference_mode={cell.inference_mode}"] if cell.inference_mode else []
        args = [
            f"--policy.path={self.checkpoint(cell.run, step)}",
            *mode_args,
            *env_args(cell.run.task, cell.instruction_set),
            f"--eval.n_episodes={n}",
            f"--eval.batch_size={min(n, 10)}",
            "--eval.use_async_envs=false",
            f"--seed={EVAL_SEED}",
            f"--output_dir={eval_dir}",
        ]
        command = [*self.eval_command(cell.run.policy), *args]
        turn = (
            exclusive(
                self.metaworld_eval_lock, f"{cell.id}: waiting for another Meta-World evaluation to end"
            )
            if is_metaworld(cell.run.task)
            else contextlib.nullcontext()
        )
        with turn:
            tqdm.write(f"evaluating {cell.id} at step {step}")
            start = time.perf_counter()
            cpu = run_logged(
                command, eval_dir.with_suffix(".log"), cwd=REPO, echo=self.echo, env=EVALUATION_ENV
            )
            wall = time.perf_counter() - start
        summary = {"step": step, "wall_s": wall, "cpu_s": cpu, **read_eval(eval_dir)}
        write_json(eval_dir.with_suffix(".json"), summary)
        return summary

    def eval_command(self, policy: str) -> list[str]:
        """lerobot-eval, or for Mantis `lerobot_mantis.evaluate` (lerobot-eval plus inference counts) if installed."""
        import importlib.util

        if policy == "mantis" and importlib.util.find_spec("lerobot_mantis.evaluate") is not None:
            return [sys.executable, "-m", "lerobot_mantis.evaluate"]
        return [str(self.bin_dir / "lerobot-eval")]

    def prune_checkpoints(self, run: Run) -> None:
        """Delete the intermediate checkpoints once evaluated (their results are kept); `last` stays."""
        steps = self.checkpoint_steps(run)
        for step in steps[:-1]:
            shutil.rmtree(self.checkpoint(run, step).parent)

    def do_nothing(self, task: str, final: bool = False) -> dict:
        """The do-nothing floor of a Fetch task on the evaluation seeds (`final`: those of the final evaluation),
        computed once (see do_nothing_success)."""
        folder, episodes = (
            (self.output / "final", self.budget.final_eval_episodes)
            if final
            else (self.output / "baselines", self.budget.eval_episodes)
        )
        path = folder / f"do_nothing-{task}.json"
        if (result := read_json(path)) is not None:
            return result
        result = do_nothing_success(task, range(EVAL_SEED, EVAL_SEED + episodes))
        write_json(path, result)
        return result

    def final_path(self, cell: Cell) -> Path:
        return self.output / "final" / "cells" / f"{cell.id}.json"

    def final_evaluation(self, cell: Cell) -> dict:
        """A finished Fetch main cell's final checkpoint on `final_eval_episodes` scenes, next to the do-nothing
        floor of the same scenes; computed once."""
        path = self.final_path(cell)
        if (result := read_json(path)) is not None:
            return result
        summary = self.evaluate(cell, self.budget.steps, episodes=self.budget.final_eval_episodes)
        result = cell.describe() | {
            "id": cell.id,
            "step": self.budget.steps,
            "success": summary["success"],
            "n_episodes": summary["n_episodes"],
            "do_nothing": self.do_nothing(cell.run.task, final=True)["success"],
        }
        write_json(path, result)
        return result

    def held_out_dataset(self, task: str) -> Path:
        """Record the held-out expert episodes of a Fetch task once, with the constant-predictor references."""
        root = self.dataset_root(task).with_name(f"{task}-heldout")
        if not root.exists():
            from lerobot_mantis.record import record_dataset

            tqdm.write(f"recording held-out {task} episodes")
            record_dataset(
                task,
                HELD_OUT_EPISODES,
                root,
                seed=HELD_OUT_SEED,
                front_size=FETCH_CAMERA_SIZE,
                wrist_size=FETCH_CAMERA_SIZE,
                progress=False,
            )
        reference = self.output / "baselines" / f"constant_actions-{task}.json"
        if not reference.exists():
            write_json(reference, {"task": task} | constant_action_errors(root, self.dataset_root(task)))
        return root

    def action_error(self, run: Run) -> dict:
        """Held-out action error of the run's final checkpoint on a Fetch task, computed once."""
        root = self.held_out_dataset(run.task)
        path = self.output / "action_error" / f"{run.task}__{run.name}__seed{run.seed}.json"
        if (result := read_json(path)) is not None:
            return result
        tqdm.write(f"held-out action error of {run.task} {run.name} seed {run.seed}")
        checkpoint = self.checkpoint(run, self.budget.steps)
        result = dataclasses.asdict(run) | held_out_action_error(checkpoint, root)
        write_json(path, result)
        return result

    def run_cell(self, cell: Cell) -> dict:
        """The cell's result: read from its JSON if it exists, else computed (recording, training, evaluation)."""
        path = self.cell_path(cell)
        if (result := read_json(path)) is not None:
            return result
        start = time.perf_counter()
        record = self.ensure_dataset(cell.run.task)
        train = self.train(cell.run)
        steps = self.checkpoint_steps(cell.run) if cell.convergence else [self.budget.steps]
        evaluations = [self.evaluate(cell, step) for step in steps]
        if cell.convergence and not self.keep_checkpoints:
            self.prune_checkpoints(cell.run)
        result = cell_result(cell, self.budget, record, train, evaluations, time.perf_counter() - start)
        write_json(path, result)
        return result

    def speed_path(self) -> Path:
        return self.output / "cells" / "speed" / f"{self.budget.focus_task}.json"

    def run_speed(self, policies: tuple[str, ...]) -> dict:
        """The speed suite: one probe process per (policy, size), back to back, on the focus task's dataset."""
        path = self.speed_path()
        if (result := read_json(path)) is not None:
            return result
        self.ensure_dataset(self.budget.focus_task)
        probe_dir = path.parent / "probes"
        probe_dir.mkdir(parents=True, exist_ok=True)
        probes = []
        pairs = [(p, s) for s in self.budget.speed_sizes for p in policies if (p, s) in POLICY_ARGS]
        for policy, size in tqdm(pairs, desc="speed"):
            out = probe_dir / f"{policy}-{size}.json"
            command = [
                sys.executable,
                __file__,
                "--speed-probe",
                json.dumps(
                    {
                        "policy": policy,
                        "size": size,
                        "out": str(out),
                        "budget": dataclasses.asdict(self.budget),
                    }
                ),
                "--output",
                str(self.output),
            ]
            run_logged(command, out.with_suffix(".log"), cwd=REPO, echo=self.echo)
            probes.append(json.loads(out.read_text()))
        result = {"task": self.budget.focus_task, "probes": probes, "machine": machine_info()}
        write_json(path, result)
        return result


def speed_probe(harness: Harness, policy: str, size: str, out: Path) -> None:
    """Time lerobot-train's step and one `select_action` query of one policy in this process; write `out`."""
    import resource
    import tempfile

    import draccus
    import torch
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.datasets import LeRobotDataset
    from lerobot.datasets.factory import make_dataset
    from lerobot.optim.factory import make_optimizer_and_scheduler
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()
    budget = harness.budget
    dataset_root = harness.dataset_root(budget.focus_task)
    with tempfile.TemporaryDirectory() as tmp:
        args = train_args(policy, size, "vanilla", dataset_root, Path(tmp) / "train", budget, seed=0)
        cfg = draccus.parse(TrainPipelineConfig, args=args)
    cfg.validate()
    torch.manual_seed(0)
    dataset = make_dataset(cfg)
    policy_model = make_policy(cfg.policy, ds_meta=dataset.meta)
    preprocessor, _ = make_pre_post_processors(cfg.policy, dataset_stats=dataset.meta.stats)
    optimizer, _ = make_optimizer_and_scheduler(cfg, policy_model)
    loader = iter(
        torch.utils.data.DataLoader(dataset, batch_size=cfg.batch_size, shuffle=True, drop_last=True)
    )

    def train_step() -> float:
        batch = next(loader)
        start = time.perf_counter()
        for key in dataset.meta.camera_keys:
            batch[key] = batch[key].float() / 255.0
        loss, _ = policy_model.forward(preprocessor(batch))
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy_model.parameters(), cfg.optimizer.grad_clip_norm)
        optimizer.step()
        optimizer.zero_grad()
        return time.perf_counter() - start

    policy_model.train()
    train_step()  # warm-up
    step_times = [train_step() for _ in tqdm(range(budget.speed_steps), desc=f"{policy} train steps")]

    frame = LeRobotDataset(dataset.meta.repo_id, root=dataset_root)[0]
    observation = {
        key: value.unsqueeze(0) for key, value in frame.items() if key.startswith("observation.")
    } | {"task": [frame["task"]]}
    policy_model.eval()

    def query() -> float:
        policy_model.reset()  # empty the action queue, so that select_action runs the model
        batch = preprocessor(dict(observation))
        start = time.perf_counter()
        with torch.no_grad():
            policy_model.select_action(batch)
        return time.perf_counter() - start

    query()
    latencies = [query() for _ in tqdm(range(budget.speed_repeats), desc=f"{policy} select_action")]
    params = sum(p.numel() for p in policy_model.parameters())
    trainable = sum(p.numel() for p in policy_model.parameters() if p.requires_grad)
    write_json(
        out,
        {
            "policy": policy,
            "size": size,
            "params_m": params / 1e6,
            "trainable_params_m": trainable / 1e6,
            "batch_size": cfg.batch_size,
            "train_step_s": statistics.median(step_times),
            "select_action_ms": 1e3 * statistics.median(latencies),
            "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,  # Linux: KiB
            "torch_threads": torch.get_num_threads(),
            "load_average_after": os.getloadavg(),  # other work on the machine inflates every time above
        },
    )


def mean_std(values: list[float]) -> tuple[float, float]:
    return statistics.mean(values), statistics.stdev(values) if len(values) > 1 else 0.0


def build_report(output: Path) -> dict:
    """Aggregate every cell JSON under `output/cells` into the tables (means and stds over seeds)."""
    paths = sorted(p for p in (output / "cells").glob("*/*.json") if p.parent.name != "speed")
    cells = [json.loads(p.read_text()) for p in paths]
    by_suite: dict[str, list[dict]] = {}
    for cell in cells:
        by_suite.setdefault(cell["suite"], []).append(cell)

    def group(suite: str, keys: tuple[str, ...]) -> list[dict]:
        groups: dict[tuple, list[dict]] = {}
        for cell in by_suite.get(suite, []):
            groups.setdefault(tuple(cell[k] for k in keys), []).append(cell)
        rows = []
        for key, members in groups.items():
            success, success_std = mean_std([c["success"] for c in members])
            row = dict(zip(keys, key, strict=True))
            row |= {
                "success": success,
                "success_std": success_std,
                "seeds": sorted(c["seed"] for c in members),
                "n_episodes": sum(c["n_episodes"] for c in members),
                "train_step_s": _mean_or_none([c["train"]["step_s"] for c in members]),
                "params_m": _mean_or_none([c["train"].get("params_m") for c in members]),
                "inferences_per_episode": _mean_or_none([c["inferences_per_episode"] for c in members]),
                "inferences_per_step": _mean_or_none([c["inferences_per_step"] for c in members]),
                "convergence": _mean_curve([c["convergence"] for c in members]),
                "loss_curves": [c["train"]["loss_curve"] for c in members],
            }
            rows.append(row)
        return rows

    speed = [json.loads(p.read_text()) for p in sorted((output / "cells" / "speed").glob("*.json"))]
    baselines = [json.loads(p.read_text()) for p in sorted((output / "baselines").glob("do_nothing-*.json"))]
    constants = [
        json.loads(p.read_text()) for p in sorted((output / "baselines").glob("constant_actions-*.json"))
    ]
    return {
        "budget": read_json(output / "budget.json"),
        "do_nothing": {b["task"]: b["success"] for b in baselines},
        "action_error": _action_error_rows(output),
        "final": _final_rows(output),
        "constant_action_error": {c["task"]: c for c in constants},
        "main": group("main", ("task", "policy")),
        "ablation": group("ablation", ("task", "variant")),
        "inference": group("inference", ("task", "inference_mode")),
        "instructions": group("instructions", ("task", "variant", "instruction_set")),
        "speed": speed[-1] if speed else None,
        "cells": [
            {
                "id": c["id"],
                "suite": c["suite"],
                "success": c["success"],
                **c["wall_s"],
                "cpu": sum(c.get("cpu_s", {}).values()),
            }
            for c in cells
        ],
    }


def _action_error_rows(output: Path) -> list[dict]:
    """Held-out action error per (task, policy, variant): mean and std over the seeds that have one."""
    groups: dict[tuple, list[float]] = {}
    for path in sorted((output / "action_error").glob("*.json")):
        result = json.loads(path.read_text())
        key = (result["task"], result["policy"], result["variant"])
        groups.setdefault(key, []).append(result["action_mse"])
    rows = []
    for (task, policy, variant), values in groups.items():
        mean, std = mean_std(values)
        rows.append(
            {
                "task": task,
                "policy": policy,
                "variant": variant,
                "action_mse": mean,
                "std": std,
                "seeds": len(values),
            }
        )
    return rows


def _final_rows(output: Path) -> list[dict]:
    """Final-checkpoint success per (task, policy) on the final evaluation's scenes: mean and std over seeds, with
    the do-nothing floor of those scenes."""
    groups: dict[tuple, list[dict]] = {}
    for path in sorted((output / "final" / "cells").glob("*.json")):
        result = json.loads(path.read_text())
        groups.setdefault((result["task"], result["policy"]), []).append(result)
    rows = []
    for (task, policy), members in groups.items():
        success, success_std = mean_std([m["success"] for m in members])
        rows.append(
            {
                "task": task,
                "policy": policy,
                "success": success,
                "success_std": success_std,
                "seeds": sorted(m["seed"] for m in members),
                "n_episodes": members[0]["n_episodes"],
                "step": members[0]["step"],
                "do_nothing": members[0]["do_nothing"],
            }
        )
    return rows


def _mean_or_none(values: list[float | None]) -> float | None:
    present = [v for v in values if v is not None]
    return statistics.mean(present) if present else None


def _mean_curve(curves: list[list[dict]]) -> list[dict]:
    """Mean success per checkpoint step over the seeds that evaluated that step."""
    by_step: dict[int, list[float]] = {}
    for curve in curves:
        for point in curve:
            by_step.setdefault(point["step"], []).append(point["success"])
    return [{"step": step, "success": statistics.mean(v)} for step, v in sorted(by_step.items())]


def _pct(row: dict) -> str:
    spread = f" ± {row['success_std']:.1f}" if len(row["seeds"]) > 1 else ""
    return f"{row['success']:.1f}{spread}"


def _num(value: float | None, fmt: str) -> str:
    return "–" if value is None else format(value, fmt)


def _step_time(row: dict) -> str:
    params = f" ({row['params_m']:.1f} M)" if row["params_m"] is not None else ""
    return _num(row["train_step_s"], ".3f") + params


def _final_table(rows: list[dict]) -> list[str]:
    """The final evaluation's markdown lines: success % (scenes solved) per task and policy, and the floor."""
    if not rows:
        return []
    n = rows[0]["n_episodes"]
    policies = [p for p in POLICIES if any(r["policy"] == p for r in rows)]
    cell = {(r["task"], r["policy"]): r for r in rows}

    def entry(row: dict) -> str:
        solved = f" ({round(row['success'] * n / 100)}/{n})" if len(row["seeds"]) == 1 else ""
        return _pct(row) + solved

    lines = [
        "",
        f"### Final checkpoints (step {rows[0]['step']}) on {n} evaluation scenes (seeds {EVAL_SEED}-{EVAL_SEED + n - 1})",
        "",
        "| task | " + " | ".join(POLICY_LABELS[p] for p in policies) + " | do nothing (zero actions) |",
        "|---|" + "---|" * (len(policies) + 1),
    ]
    for task in dict.fromkeys(r["task"] for r in rows):
        entries = [entry(cell[(task, p)]) if (task, p) in cell else "–" for p in policies]
        floor = next(r["do_nothing"] for r in rows if r["task"] == task)
        lines.append(
            f"| {task} | " + " | ".join(entries) + f" | {floor:.1f} ({round(floor * n / 100)}/{n}) |"
        )
    return lines


def render_markdown(report: dict) -> str:
    """The results tables as markdown: success % (mean ± std over seeds), step times, counts, speed ratios."""
    lines = []
    budget = (report["budget"] or {}).get("budget", {})
    if budget:
        lines += [
            f"Budget `{budget['name']}`: {budget['steps']} steps at batch {budget['batch_size']}, "
            f"{budget['episodes']} Fetch / {budget['metaworld_episodes']} Meta-World episodes recorded per task, "
            f"{budget['eval_episodes']} Fetch / {budget['metaworld_eval_episodes']} Meta-World eval episodes per cell "
            f"from seed {EVAL_SEED}.",
            "",
        ]
    policies = [p for p in POLICIES if any(r["policy"] == p for r in report["main"])]
    if report["main"]:
        tasks = list(dict.fromkeys(r["task"] for r in report["main"]))
        cell = {(r["task"], r["policy"]): r for r in report["main"]}
        floor = report.get("do_nothing", {})
        floor_header = " do nothing (zero actions) |" if floor else ""
        lines += ["### Success rate (%) per task", ""]
        lines += ["| task | " + " | ".join(POLICY_LABELS[p] for p in policies) + " |" + floor_header]
        lines += ["|---|" + "---|" * (len(policies) + bool(floor))]
        for task in tasks:
            entries = [_pct(cell[(task, p)]) if (task, p) in cell else "–" for p in policies]
            if floor:
                entries.append(_num(floor.get(task), ".1f"))
            lines.append(f"| {task} | " + " | ".join(entries) + " |")
        if len(tasks) > 1:
            means = [
                _num(_mean_or_none([cell[(t, p)]["success"] for t in tasks if (t, p) in cell]), ".1f")
                for p in policies
            ]
            lines.append("| **mean** | " + " | ".join(means) + " |" + (" |" if floor else ""))
        if floor:
            lines += [
                "",
                "*do nothing*: a policy that never moves, on the same evaluation scenes; a success rate at this "
                "floor means the policy solved only scenes that start solved.",
            ]
        lines += _final_table(report.get("final", []))
        lines += ["", "### Train step time in s (total parameters), from the lerobot-train logs", ""]
        lines += ["| task | " + " | ".join(POLICY_LABELS[p] for p in policies) + " |"]
        lines += ["|---|" + "---|" * len(policies)]
        for task in tasks:
            entries = [_step_time(cell[(task, p)]) if (task, p) in cell else "–" for p in policies]
            lines.append(f"| {task} | " + " | ".join(entries) + " |")
        lines.append("")
    if report.get("action_error"):
        lines += [
            "### Held-out action error (MSE of the first predicted action, clipped to [-1, 1], vs the expert's; lower is better)",
            "",
            f"Every frame of {HELD_OUT_EPISODES} expert episodes from seeds {HELD_OUT_SEED}.., unseen in training "
            "and evaluation; final checkpoints; mean ± std over seeds.",
            "",
            "| task | policy | variant | action MSE | seeds |",
            "|---|---|---|---|---|",
        ]
        for row in sorted(
            report["action_error"],
            key=lambda r: (r["task"], POLICIES.index(r["policy"]), ABLATIONS.index(r["variant"])),
        ):
            spread = f" ± {row['std']:.4f}" if row["seeds"] > 1 else ""
            lines.append(
                f"| {row['task']} | {POLICY_LABELS[row['policy']]} | {row['variant']} | "
                f"{row['action_mse']:.4f}{spread} | {row['seeds']} |"
            )
        for task, constant in sorted(report.get("constant_action_error", {}).items()):
            lines.append(f"| {task} | *always zero* | reference | {constant['zero_action_mse']:.4f} | – |")
            lines.append(
                f"| {task} | *always the training-mean action* | reference | "
                f"{constant['training_mean_action_mse']:.4f} | – |"
            )
        lines.append("")
    if report["ablation"]:
        lines += [
            "### DVF ablation (Mantis-tiny)",
            "",
            "| task | variant | success % | seeds |",
            "|---|---|---|---|",
        ]
        for row in sorted(report["ablation"], key=lambda r: ABLATIONS.index(r["variant"])):
            lines.append(f"| {row['task']} | {row['variant']} | {_pct(row)} | {len(row['seeds'])} |")
        lines.append("")
    if report["inference"]:
        lines += [
            "### Inference modes (Mantis-tiny)",
            "",
            "| task | mode | success % | model queries / episode | queries / step |",
            "|---|---|---|---|---|",
        ]
        for row in sorted(report["inference"], key=lambda r: INFERENCE_MODES.index(r["inference_mode"])):
            lines.append(
                f"| {row['task']} | {row['inference_mode']} | {_pct(row)} | "
                f"{_num(row['inferences_per_episode'], '.1f')} | {_num(row['inferences_per_step'], '.3f')} |"
            )
        lines.append("")
    if report["instructions"]:
        lines += ["### Instructions: in-distribution vs held-out paraphrases", ""]
        lines += ["| task | model | id % | heldout % |", "|---|---|---|---|"]
        cell = {(r["task"], r["variant"], r["instruction_set"]): r for r in report["instructions"]}
        for task, variant in dict.fromkeys((r["task"], r["variant"]) for r in report["instructions"]):
            model = "Mantis" if variant == "language" else "Mantis-LU (no language supervision)"
            entries = [
                _pct(cell[(task, variant, s)]) if (task, variant, s) in cell else "–"
                for s in INSTRUCTION_SETS
            ]
            lines.append(f"| {task} | {model} | " + " | ".join(entries) + " |")
        lines.append("")
    if report["speed"]:
        probes = report["speed"]["probes"]
        base = next((p for p in probes if p["policy"] == "mantis"), None)
        lines += [
            f"### Speed (measured back to back on {report['speed']['task']}, batch {probes[0]['batch_size']})",
            "",
            "| policy | size | params (M) | train step (s) | × Mantis | select_action (ms) | × Mantis | peak RSS (GB) |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for p in probes:
            step_ratio = p["train_step_s"] / base["train_step_s"] if base else None
            latency_ratio = p["select_action_ms"] / base["select_action_ms"] if base else None
            lines.append(
                f"| {POLICY_LABELS[p['policy']]} | {p['size']} | {p['params_m']:.1f} | {p['train_step_s']:.3f} | "
                f"{_num(step_ratio, '.2f')} | {p['select_action_ms']:.0f} | {_num(latency_ratio, '.2f')} | "
                f"{p['peak_rss_gb']:.2f} |"
            )
        lines.append("")
    if report["cells"]:
        lines += [
            "### Time per cell (s)",
            "",
            "The work each cell did itself: a training or evaluation shared with an earlier cell counts there.",
            "",
            "| cell | record wall | train wall | eval wall | cell wall | CPU of the CLIs (train + eval) |",
            "|---|---|---|---|---|---|",
        ]
        for c in report["cells"]:
            lines.append(
                f"| {c['suite']}/{c['id']} | {c.get('record', 0):.0f} | {c['train']:.0f} | {c['eval']:.0f} | "
                f"{c['cell']:.0f} | {c['cpu']:.0f} |"
            )
        total_wall, total_cpu = (
            sum(c["cell"] for c in report["cells"]),
            sum(c["cpu"] for c in report["cells"]),
        )
        lines += [f"| **total** | | | | {total_wall:.0f} | {total_cpu:.0f} |", ""]
    return "\n".join(lines)


def plot_report(report: dict, plots_dir: Path) -> list[Path]:
    """Success per task, convergence (success vs training step) and loss curves, as PNGs under `plots_dir`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plots_dir.mkdir(parents=True, exist_ok=True)
    written = []
    main = report["main"]
    if main:
        tasks = list(dict.fromkeys(r["task"] for r in main))
        policies = [p for p in POLICIES if any(r["policy"] == p for r in main)]
        cell = {(r["task"], r["policy"]): r for r in main}
        width = 0.8 / len(policies)
        fig, ax = plt.subplots(figsize=(max(5, 1.6 * len(tasks) + 2), 3.5))
        for i, policy in enumerate(policies):
            xs = [t + (i - (len(policies) - 1) / 2) * width for t in range(len(tasks))]
            rows = [cell.get((task, policy)) for task in tasks]
            ax.bar(
                xs,
                [r["success"] if r else 0 for r in rows],
                width,
                yerr=[r["success_std"] if r else 0 for r in rows],
                label=POLICY_LABELS[policy],
                capsize=3,
            )
        floor = report.get("do_nothing", {})
        for t, task in enumerate(tasks):
            if task in floor:
                ax.hlines(floor[task], t - 0.45, t + 0.45, colors="k", linestyles="--", linewidth=1)
        if floor:
            ax.plot([], [], "k--", linewidth=1, label="do nothing")
        ax.set_xticks(range(len(tasks)), tasks, rotation=15)
        ax.set(ylabel="success (%)", ylim=(0, 105), title="Success per task")
        ax.legend()
        fig.tight_layout()
        written.append(_save(fig, plots_dir / "success_per_task.png"))

        for name, title, series in (
            ("convergence", "Success vs training step", "convergence"),
            ("loss_curves", "Training loss", "loss_curves"),
        ):
            fig, axes = plt.subplots(1, len(tasks), figsize=(4.2 * len(tasks), 3.3), squeeze=False)
            for ax, task in zip(axes[0], tasks, strict=True):
                for policy in policies:
                    if (row := cell.get((task, policy))) is None:
                        continue
                    if series == "convergence":
                        points = [(p["step"], p["success"]) for p in row["convergence"]]
                        ax.plot(*zip(*points, strict=True), marker="o", label=POLICY_LABELS[policy])
                    else:
                        for seed, curve in zip(row["seeds"], row["loss_curves"], strict=True):
                            if curve:
                                points = [(p["step"], p["loss"]) for p in curve]
                                label = POLICY_LABELS[policy] + (f" s{seed}" if len(row["seeds"]) > 1 else "")
                                ax.plot(*zip(*points, strict=True), label=label)
                ax.set(title=task, xlabel="training step")
                if series == "convergence":
                    ax.set(ylabel="success (%)", ylim=(-5, 105))
                else:
                    ax.set(ylabel="loss (own objective)", yscale="log")
                ax.legend(fontsize=7)
            fig.suptitle(title)
            fig.tight_layout()
            written.append(_save(fig, plots_dir / f"{name}.png"))

    for suite, key, order in (
        ("ablation", "variant", ABLATIONS),
        ("inference", "inference_mode", INFERENCE_MODES),
    ):
        rows = sorted(report[suite], key=lambda r: order.index(r[key]))
        if not rows:
            continue
        fig, ax = plt.subplots(figsize=(4.5, 3.3))
        labels = [f"{r[key]}\n{r['task']}" if len({x["task"] for x in rows}) > 1 else r[key] for r in rows]
        ax.bar(labels, [r["success"] for r in rows], yerr=[r["success_std"] for r in rows], capsize=3)
        if suite == "inference":
            for x, row in enumerate(rows):
                if row["inferences_per_episode"] is not None:
                    ax.annotate(
                        f"{row['inferences_per_episode']:.0f} q/ep",
                        (x, row["success"]),
                        ha="center",
                        va="bottom",
                    )
        ax.set(ylabel="success (%)", ylim=(0, 105), title=f"Mantis-tiny: {suite}")
        fig.tight_layout()
        written.append(_save(fig, plots_dir / f"{suite}.png"))
    return written


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_report(output: Path) -> tuple[str, list[Path]]:
    """Rebuild results.json, results.md and the plots from the cell JSONs; return the markdown and plot paths."""
    report = build_report(output)
    markdown = render_markdown(report)
    plots = plot_report(report, output / "plots")
    write_json(output / "results.json", report | {"plots": [str(p) for p in plots]})
    (output / "results.md").write_text(markdown)
    return markdown, plots


def resolve_budget(args: argparse.Namespace) -> Budget:
    """The preset named by --budget with the command line's overrides applied."""
    overrides = {
        "steps": args.steps,
        "batch_size": args.batch_size,
        "episodes": args.episodes,
        "metaworld_episodes": args.metaworld_episodes,
        "eval_episodes": args.eval_episodes,
        "metaworld_eval_episodes": args.metaworld_eval_episodes,
        "seeds": args.seeds,
        "ablation_seeds": args.ablation_seeds,
        "fetch_tasks": args.fetch_tasks,
        "metaworld_tasks": args.metaworld_tasks,
        "focus_task": args.focus_task,
        "convergence_points": args.convergence_points,
        "final_eval_episodes": args.final_eval_episodes,
    }
    return dataclasses.replace(BUDGETS[args.budget], **{k: v for k, v in overrides.items() if v is not None})


def _tuple(kind):
    return lambda text: tuple(kind(x) for x in text.split(",") if x)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--budget", choices=BUDGETS, default="quick")
    parser.add_argument("--suites", type=_tuple(str), default=SUITES, help="comma-separated (default: all)")
    parser.add_argument(
        "--policies", type=_tuple(str), default=POLICIES, help="comma-separated (default: all)"
    )
    parser.add_argument("--output", type=Path, default=None, help="default: outputs/benchmarks/<budget>")
    parser.add_argument("--steps", type=int)
    parser.add_argument("--batch-size", type=int)
    parser.add_argument("--episodes", type=int, help="Fetch episodes recorded per task")
    parser.add_argument("--metaworld-episodes", type=int)
    parser.add_argument("--eval-episodes", type=int, help="per Fetch cell")
    parser.add_argument("--metaworld-eval-episodes", type=int, help="per Meta-World cell")
    parser.add_argument("--seeds", type=_tuple(int), help="e.g. 0,1,2")
    parser.add_argument("--convergence-points", type=int, help="checkpoints evaluated per main cell")
    parser.add_argument(
        "--final-eval-episodes",
        type=int,
        help="Fetch main cells: the final checkpoint again on this many scenes (0: none)",
    )
    parser.add_argument("--ablation-seeds", type=_tuple(int))
    parser.add_argument("--fetch-tasks", type=_tuple(str), help="comma-separated; '' for none")
    parser.add_argument(
        "--metaworld-tasks", type=_tuple(str), help=f"comma-separated from {','.join(BENCHMARK_TASKS)}"
    )
    parser.add_argument("--focus-task", help="Fetch task of the ablation/inference/instructions/speed suites")
    parser.add_argument(
        "--language-data", type=Path, help="conversations for language supervision (instructions suite)"
    )
    parser.add_argument(
        "--metaworld-eval-lock",
        type=Path,
        default=METAWORLD_EVAL_LOCK,
        help="processes naming the same lock file run their Meta-World evaluations one at a time (default: "
        "%(default)s); one evaluation peaks at ≈ 6 GB for each of the three policies",
    )
    parser.add_argument("--keep-checkpoints", action="store_true", help="keep the intermediate checkpoints")
    parser.add_argument("--echo", action="store_true", help="stream the CLIs' output to the console")
    parser.add_argument(
        "--threads",
        type=int,
        help="torch threads per CLI run (OMP_NUM_THREADS); 1 steadies timings on a shared box",
    )
    parser.add_argument(
        "--list", action="store_true", help="list the cells and whether each is done, then exit"
    )
    parser.add_argument("--report-only", action="store_true", help="only rebuild the tables and plots")
    parser.add_argument("--speed-probe", help=argparse.SUPPRESS)  # internal: one speed measurement, JSON spec
    args = parser.parse_args(argv)
    unknown = set(args.suites) - set(SUITES) | set(args.policies) - set(POLICIES)
    if unknown:
        parser.error(f"unknown suites or policies: {', '.join(sorted(unknown))}")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.threads:
        os.environ["OMP_NUM_THREADS"] = str(
            args.threads
        )  # inherited by every lerobot-train / lerobot-eval run
    budget = resolve_budget(args)
    output = (args.output or REPO / "outputs" / "benchmarks" / budget.name).resolve()
    harness = Harness(
        output,
        budget,
        language_data=args.language_data,
        keep_checkpoints=args.keep_checkpoints,
        echo=args.echo,
        metaworld_eval_lock=args.metaworld_eval_lock,
    )
    if args.speed_probe:
        spec = json.loads(args.speed_probe)
        probe_budget = Budget(
            **{k: tuple(v) if isinstance(v, list) else v for k, v in spec["budget"].items()}
        )
        speed_probe(
            dataclasses.replace(harness, budget=probe_budget), spec["policy"], spec["size"], Path(spec["out"])
        )
        return 0
    cells, skipped = plan_cells(budget, args.suites, args.policies, args.language_data)
    for note in skipped:
        print(f"skipped suite {note}")
    if args.list:
        for cell in cells:
            print(f"{'done' if harness.cell_path(cell).exists() else 'todo'}  {cell.suite}/{cell.id}")
        if "speed" in args.suites:
            print(f"{'done' if harness.speed_path().exists() else 'todo'}  speed/{budget.focus_task}")
        return 0
    failures = []
    if not args.report_only:
        harness.check_budget()
        for cell in tqdm(cells, desc=f"{budget.name} cells"):
            try:
                harness.run_cell(cell)
            except (RuntimeError, subprocess.SubprocessError) as error:
                failures.append(f"{cell.suite}/{cell.id}: {error}")
                tqdm.write(f"FAILED {failures[-1]}")
        fetch_main = [c for c in cells if c.suite == "main" and not is_metaworld(c.run.task)]
        for task in dict.fromkeys(c.run.task for c in fetch_main):
            harness.do_nothing(task)
        if budget.final_eval_episodes > budget.eval_episodes:
            for cell in tqdm(
                [c for c in fetch_main if harness.cell_path(c).exists()], desc="final evaluations"
            ):
                try:
                    harness.final_evaluation(cell)
                except (RuntimeError, subprocess.SubprocessError) as error:
                    failures.append(f"final/{cell.id}: {error}")
                    tqdm.write(f"FAILED {failures[-1]}")
        trained = [c.run for c in cells if c.suite in ("main", "ablation") and not is_metaworld(c.run.task)]
        for run in dict.fromkeys(trained):
            if harness.cell_path(next(c for c in cells if c.run == run)).exists():
                harness.action_error(run)
        if "speed" in args.suites:
            try:
                harness.run_speed(args.policies)
            except RuntimeError as error:
                failures.append(f"speed: {error}")
    markdown, plots = write_report(output)
    print(markdown)
    print("plots:\n" + "\n".join(f"  {p}" for p in plots))
    print(f"results: {output / 'results.md'} and {output / 'results.json'}")
    for failure in failures:
        print(f"FAILED {failure}", file=sys.stderr)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
