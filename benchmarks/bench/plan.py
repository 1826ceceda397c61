"""What the benchmark runs: the budgets, the cells of every suite and the lerobot-train / lerobot-eval arguments."""

from dataclasses import dataclass
from pathlib import Path

from .tasks import BENCHMARK_TASKS, env_args, is_metaworld

REPO = Path(__file__).resolve().parents[2]
TINY_PRESET = REPO / "configs" / "policy" / "mantis_tiny.json"
EVAL_SEED = 1000  # lerobot-eval's default start seed, the same for every cell
# "mantis" is the tiny preset as shipped (pixels + instruction); "mantis_state" adds the robot state, as ACT and DP
# always read it.
POLICIES = ("mantis", "mantis_state", "act", "diffusion")
POLICY_LABELS = {
    "mantis": "Mantis-tiny",
    "mantis_state": "Mantis-tiny + state",
    "act": "ACT",
    "diffusion": "Diffusion Policy",
}
SUITES = ("main", "ablation", "inference", "instructions", "language", "speed")
ABLATIONS = ("vanilla", "flawed_dvf", "no_dvf")
INFERENCE_MODES = ("chunk", "temporal_ensemble", "adaptive")
INSTRUCTION_SETS = ("id", "heldout")
MULTI_OBJECT_SETS = ("id", "paraphrase", "reasoning")  # recorded with "id"; the others are unseen wordings
# The language suite's models and their labels: Mantis with and without language supervision, and the two that
# cannot read the instruction (the reference for what reading it adds).
LANGUAGE_MODELS = {
    ("mantis", "language"): "Mantis",
    ("mantis", "vanilla"): "Mantis-LU",
    ("act", "vanilla"): "ACT",
    ("diffusion", "vanilla"): "Diffusion Policy",
}
COMMON_POLICY_ARGS = ["--policy.device=cpu", "--policy.push_to_hub=false"]
# What the suites train ("benchmark": CPU-sized) and LeRobot's own sizes ("default", speed suite only; Mantis-tiny has
# one size, the paper-sized model does not fit this machine). ACT and DP would fetch ImageNet resnet18 weights from
# the hub, so their backbones start from scratch like Mantis-tiny's.
POLICY_ARGS = {
    ("mantis", "benchmark"): [f"--policy=include {TINY_PRESET}"],
    ("mantis_state", "benchmark"): [f"--policy=include {TINY_PRESET}", "--policy.use_state=true"],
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
    language_tasks: tuple[str, ...] = ()  # the multi-object tasks of the language suite
    # The ablation suite's variants; a subset runs part of the suite (--ablation-variants).
    ablation_variants: tuple[str, ...] = ABLATIONS

    @property
    def tasks(self) -> tuple[str, ...]:
        """Every task of the budget, Fetch first."""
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

    @property
    def save_freq(self) -> int:
        """lerobot-train's --save_freq: convergence_points evenly spaced checkpoints."""
        return max(1, self.steps // self.convergence_points)

    @property
    def checkpoint_steps(self) -> list[int]:
        """The steps lerobot-train saves a checkpoint at: every save_freq steps, and the last step."""
        return sorted({*range(self.save_freq, self.steps + 1, self.save_freq), self.steps})

    def task_eval_episodes(self, task: str) -> int:
        """The episodes of one evaluation of a checkpoint on `task`."""
        return self.metaworld_eval_episodes if is_metaworld(task) else self.eval_episodes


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
    # Where policies part ways on Fetch (ACT: 40 % on FetchPickAndPlace-v4 at 1000 steps, 86.7 % at 2000).
    "standard": Budget(
        "standard",
        steps=2000,
        batch_size=8,
        episodes=100,
        metaworld_episodes=0,
        eval_episodes=30,
        metaworld_eval_episodes=10,
        seeds=(0,),
        ablation_seeds=(0, 1, 2),
        convergence_points=4,
        fetch_tasks=("FetchPush-v4", "FetchPickAndPlace-v4"),
        metaworld_tasks=(),
        focus_task="FetchPickAndPlace-v4",
        speed_steps=10,
        speed_repeats=10,
        # FetchReachMulti-v0 asks for the named target only (no manipulation): a blind policy reaches one of three.
        language_tasks=("FetchPickPlaceZones-v0", "FetchPushMulti-v0", "FetchReachMulti-v0"),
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
        """The run's folder name: policy and training variant."""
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
        """The folder of the run's evaluations in this cell's inference mode and instruction set."""
        return f"{self.inference_mode or 'default'}-{self.instruction_set}"

    @property
    def id(self) -> str:
        """The cell's name, unique within its suite."""
        return f"{self.run.task}__{self.run.name}__seed{self.run.seed}__{self.eval_name}"

    def describe(self) -> dict:
        """The cell's coordinates, as its result JSON starts."""
        return {
            "suite": self.suite,
            "policy": self.run.policy,
            "task": self.run.task,
            "seed": self.run.seed,
            "variant": self.run.variant,
            "inference_mode": self.inference_mode,
            "instruction_set": self.instruction_set,
        }


def plan_cells(
    budget: Budget, suites: tuple[str, ...], policies: tuple[str, ...], language_data: Path | None
) -> tuple[list[Cell], list[str]]:
    """The cells of `suites` at `budget`, and a note for each suite skipped because what it needs is missing."""
    cells, skipped = [], []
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
            for variant in budget.ablation_variants
            for seed in budget.ablation_seeds
        ]
    if "inference" in suites:
        # On Mantis-tiny + state: from scratch, pixels-only Mantis stays at the do-nothing floor at these budgets,
        # where every inference mode ties; the inference modes are compared on the Mantis checkpoint that succeeds.
        cells += [
            Cell("inference", Run("mantis_state", budget.focus_task, seed), inference_mode=mode)
            for mode in INFERENCE_MODES
            for seed in budget.seeds
        ]
    if "instructions" in suites:
        if language_data is None:
            skipped.append(
                "instructions: pass --language-data (a conversation set, e.g. from mantis-scene-qa)"
            )
        else:
            cells += instruction_cells(budget)
    if "language" in suites:
        cells += language_cells(budget, policies)
    return cells, skipped


def instruction_cells(budget: Budget) -> list[Cell]:
    """The instruction-generalisation table: Mantis ("language") vs Mantis-LU ("vanilla") on the focus task, each
    evaluated on the env's in-distribution and held-out paraphrases."""
    return [
        Cell("instructions", Run("mantis", budget.focus_task, seed, variant), instruction_set=instruction_set)
        for variant in ("language", "vanilla")
        for instruction_set in INSTRUCTION_SETS
        for seed in budget.seeds
    ]


def language_cells(budget: Budget, policies: tuple[str, ...]) -> list[Cell]:
    """The language table: every model of LANGUAGE_MODELS on each multi-object task, evaluated on the recorded
    wordings and on the two unseen sets (the language-supervised Mantis learns from the harness's scene QA of the
    task)."""
    models = [(p, v) for p, v in LANGUAGE_MODELS if p in policies]
    return [
        Cell("language", Run(policy, task, seed, variant), instruction_set=instruction_set)
        for task in budget.language_tasks
        for policy, variant in models
        for instruction_set in MULTI_OBJECT_SETS
        for seed in budget.seeds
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
    return [
        *POLICY_ARGS[(policy, size)],
        *COMMON_POLICY_ARGS,
        *variant_args,
        f"--dataset.repo_id=local/{dataset_root.name}",
        f"--dataset.root={dataset_root}",
        f"--output_dir={output_dir}",
        f"--steps={budget.steps}",
        f"--batch_size={budget.batch_size}",
        f"--save_freq={budget.save_freq}",
        f"--log_freq={max(1, budget.steps // 50)}",
        f"--seed={seed}",
        "--num_workers=0",
        "--wandb.enable=false",
    ]


def eval_args(checkpoint: Path, cell: Cell, episodes: int, output_dir: Path) -> list[str]:
    """lerobot-eval's arguments (after the program name) for one evaluation of `checkpoint` in `cell`."""
    mode_args = [f"--policy.inference_mode={cell.inference_mode}"] if cell.inference_mode else []
    return [
        f"--policy.path={checkpoint}",
        *mode_args,
        *env_args(cell.run.task, cell.instruction_set),
        f"--eval.n_episodes={episodes}",
        f"--eval.batch_size={min(episodes, 10)}",
        "--eval.use_async_envs=false",
        f"--seed={EVAL_SEED}",
        f"--output_dir={output_dir}",
    ]
