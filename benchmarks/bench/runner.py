"""The Harness: runs cells (record, `lerobot-train`, `lerobot-eval`, measures), reusing whatever is complete."""

import contextlib
import dataclasses
import json
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from lerobot_mantis.envs import MULTI_OBJECT_TASKS

from .commands import eval_command, loss_plot, read_eval, summarize_train_log, timed_run
from .measures import cell_result, constant_action_errors, do_nothing_success, held_out_action_error
from .plan import EVAL_SEED, POLICY_ARGS, Cell, Run, eval_args, train_args
from .store import Layout, action_error_path, exclusive, machine_info, merge_budget, read_json, write_json
from .tasks import generate_task_scene_qa, is_metaworld, record_demonstrations, record_held_out

# One lerobot-eval on Meta-World (5 envs × 500 steps of 480² frames) peaks at ≈ 6 GB of RSS for each of the
# three policies with EVALUATION_ENV (10-14 GB for ACT / DP without it), so by default harness processes on
# one machine take turns through this lock.
METAWORLD_EVAL_LOCK = Path(tempfile.gettempdir()) / "lerobot_mantis-metaworld-eval.lock"
ENTRY_POINT = Path(__file__).resolve().parents[1] / "harness.py"  # what the speed probes run


@dataclass
class Harness(Layout):
    """Runs cells under `output`, reusing every dataset, training and evaluation that is already complete."""

    bin_dir: Path = field(default_factory=lambda: Path(sys.executable).parent)
    language_data: Path | None = None
    keep_checkpoints: bool = False
    echo: bool = False
    metaworld_eval_lock: Path = METAWORLD_EVAL_LOCK

    def check_budget(self) -> None:
        """Refuse to mix budgets in one output folder, since finished cells would be reused across them."""
        path = self.output / "budget.json"
        stored = read_json(path)
        if stored is not None and stored["fingerprint"] != self.budget.fingerprint():
            raise SystemExit(
                f"{self.output} holds results of another budget ({stored['fingerprint']}); pass another --output."
            )
        budget = dataclasses.asdict(self.budget)
        if stored is not None:  # a run over fewer tasks or seeds (--fetch-tasks ...) keeps the others' record
            budget = merge_budget(stored["budget"], budget)
        write_json(path, {"budget": budget, "fingerprint": self.budget.fingerprint()})

    def ensure_dataset(self, task: str) -> dict:
        """Record the task's scripted demonstrations once; return the recording summary."""
        root = self.dataset_root(task)
        summary_path = root.with_name(f"{task}.record.json")
        if (summary := read_json(summary_path)) is not None:
            return summary | {"reused": True}
        if root.exists():  # a recording cut off before its summary (written last): it starts again
            shutil.rmtree(root)
        tqdm.write(f"recording {task}")
        episodes = self.budget.metaworld_episodes if is_metaworld(task) else self.budget.episodes
        summary = record_demonstrations(task, episodes, root)
        write_json(summary_path, summary)
        return summary

    def train(self, run: Run) -> dict:
        """Train `run` with lerobot-train unless it finished before; return its summary (wall time, step time...).

        A run interrupted after a checkpoint resumes from it (lerobot-train --resume, sample-exact); its wall and
        CPU time are then those of the last segment (`resumed_from_step`), the step time is over every segment."""
        run_dir = self.run_dir(run)
        summary_path = run_dir / "train.json"
        if (summary := read_json(summary_path)) is not None:
            return summary | {"reused": True}
        train_dir, last = run_dir / "train", self.checkpoints_dir(run) / "last"
        resumed_from = int(last.resolve().name) if (last / "training_state").is_dir() else None
        if resumed_from is None:
            # Nothing to resume: lerobot-train needs a new folder, and no earlier segment's log belongs to this run.
            shutil.rmtree(train_dir, ignore_errors=True)
            for stale in run_dir.glob("train-resumed*.log"):
                stale.unlink()
            run_dir.mkdir(parents=True, exist_ok=True)
            args = train_args(
                run.policy,
                "benchmark",
                run.variant,
                self.dataset_root(run.task),
                train_dir,
                self.budget,
                run.seed,
                self.language_data_for(run),
            )
            tqdm.write(f"training {run.task} {run.name} seed {run.seed}")
        else:
            args = [f"--config_path={last / 'pretrained_model' / 'train_config.json'}", "--resume=true"]
            tqdm.write(f"resuming {run.task} {run.name} seed {run.seed} from step {resumed_from}")
        log_path = run_dir / ("train.log" if resumed_from is None else f"train-resumed{resumed_from:06d}.log")
        wall, cpu = timed_run([str(self.bin_dir / "lerobot-train"), *args], log_path, self.echo)
        for state in self.checkpoints_dir(run).glob("*/training_state"):
            shutil.rmtree(state)  # optimizer state (ACT: ~400 MB per checkpoint), needed no more
        logs = [run_dir / "train.log", *sorted(run_dir.glob("train-resumed*.log"))]  # in step order
        summary = {
            "wall_s": wall,
            "cpu_s": cpu,
            "steps": self.budget.steps,
            "resumed_from_step": resumed_from,
            **summarize_train_log(logs),
            "loss_plot": loss_plot(
                logs, run_dir / "loss_curve.png", run.name, last / "pretrained_model" / "config.json"
            ),
        }
        write_json(summary_path, summary)
        return summary

    def language_data_for(self, run: Run) -> Path | None:
        """The conversations a language-supervised run learns from: for a multi-object task the harness's own scene
        QA of it (generated once), else --language-data."""
        if run.variant != "language" or run.task not in MULTI_OBJECT_TASKS:
            return self.language_data
        root = self.dataset_root(run.task).with_name(f"{run.task}-scene_qa")
        if not root.exists():
            tqdm.write(f"generating the scene QA of {run.task}")
            write_json(root.with_name(f"{root.name}.json"), generate_task_scene_qa(run.task, root))
        return root

    def checkpoint_steps(self, run: Run) -> list[int]:
        """The steps of the run's checkpoints still on disk, in order."""
        return sorted(int(p.name) for p in self.checkpoints_dir(run).iterdir() if p.name.isdigit())

    def checkpoint(self, run: Run, step: int) -> Path:
        """The pretrained_model folder of the run's checkpoint at `step`."""
        checkpoints = self.checkpoints_dir(run)
        folders = checkpoints.iterdir() if checkpoints.is_dir() else ()
        found = next((p for p in folders if p.name.isdigit() and int(p.name) == step), None)
        if found is None:
            raise FileNotFoundError(
                f"{run.task} {run.name} seed {run.seed} has no checkpoint at step {step} in {checkpoints} (pruned "
                f"after its evaluation, or its cells restored from a record of another machine): to train and "
                f"evaluate the run again, delete {self.run_dir(run)} and the run's cell JSONs under {self.output}/cells."
            )
        return found / "pretrained_model"

    def evaluate(self, cell: Cell, step: int, episodes: int | None = None) -> dict:
        """Evaluate the run's checkpoint at `step` with lerobot-eval on `episodes` (default: the budget's) unless
        done before; return its summary."""
        default = self.budget.task_eval_episodes(cell.run.task)
        n = default if episodes is None else episodes
        name = f"step{step:06d}" if n == default else f"step{step:06d}-{n}episodes"
        eval_dir = self.run_dir(cell.run) / "eval" / cell.eval_name / name
        if (summary := read_json(eval_dir.with_suffix(".json"))) is not None:
            return summary | {"reused": True}
        shutil.rmtree(eval_dir, ignore_errors=True)
        eval_dir.parent.mkdir(parents=True, exist_ok=True)
        args = eval_args(self.checkpoint(cell.run, step), cell, n, eval_dir)
        command = [*eval_command(self.bin_dir), *args]
        with self.eval_turn(cell):
            tqdm.write(f"evaluating {cell.id} at step {step}")
            wall, cpu = timed_run(command, eval_dir.with_suffix(".log"), self.echo, evaluation=True)
        summary = {"step": step, "wall_s": wall, "cpu_s": cpu, **read_eval(eval_dir)}
        write_json(eval_dir.with_suffix(".json"), summary)
        return summary

    def eval_turn(self, cell: Cell) -> contextlib.AbstractContextManager:
        """What an evaluation of `cell` holds while it runs: Meta-World's shared lock (METAWORLD_EVAL_LOCK), or
        nothing for Fetch."""
        if is_metaworld(cell.run.task):
            return exclusive(
                self.metaworld_eval_lock, f"{cell.id}: waiting for another Meta-World evaluation to end"
            )
        return contextlib.nullcontext()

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
            tqdm.write(f"recording held-out {task} episodes")
            record_held_out(task, root)
        reference = self.output / "baselines" / f"constant_actions-{task}.json"
        if not reference.exists():
            self.ensure_dataset(task)  # the training-mean reference reads the training recording
            write_json(reference, {"task": task} | constant_action_errors(root, self.dataset_root(task)))
        return root

    def action_error(self, run: Run) -> dict:
        """Held-out action error of the run's final checkpoint on a Fetch task, computed once."""
        path = action_error_path(self.output, run)
        if (result := read_json(path)) is not None:
            return result
        # Before recording anything: a cell restored from a record may have no checkpoint here.
        checkpoint = self.checkpoint(run, self.budget.steps)
        root = self.held_out_dataset(run.task)
        tqdm.write(f"held-out action error of {run.task} {run.name} seed {run.seed}")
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
        # The budget's steps, not the checkpoints on disk: pruned ones keep their evaluations.
        steps = self.budget.checkpoint_steps if cell.convergence else [self.budget.steps]
        evaluations = [self.evaluate(cell, step) for step in steps]
        if cell.convergence and not self.keep_checkpoints:
            self.prune_checkpoints(cell.run)
        result = cell_result(cell, self.budget, record, train, evaluations, time.perf_counter() - start)
        write_json(path, result)
        return result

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
            timed_run(self.probe_command(policy, size, out), out.with_suffix(".log"), self.echo)
            probes.append(json.loads(out.read_text()))
        result = {"task": self.budget.focus_task, "probes": probes, "machine": machine_info()}
        write_json(path, result)
        return result

    def probe_command(self, policy: str, size: str, out: Path) -> list[str]:
        """The command of one speed probe: the harness's entry point again, in a process of its own (--speed-probe)."""
        spec = {"policy": policy, "size": size, "out": str(out), "budget": dataclasses.asdict(self.budget)}
        return [
            sys.executable,
            str(ENTRY_POINT),
            "--speed-probe",
            json.dumps(spec),
            "--output",
            str(self.output),
        ]
