"""Benchmark harness: Mantis-tiny against LeRobot's ACT and Diffusion Policy on Fetch and Meta-World.

    python benchmarks/harness.py --budget quick                   # every suite at the quick budget
    python benchmarks/harness.py --budget full                    # the reported budget
    python benchmarks/harness.py --budget smoke                   # minutes: proves the pipeline end to end
    python benchmarks/harness.py --budget quick --list            # the cells, and which are done
    python benchmarks/harness.py --budget quick --report-only     # tables and plots from the cell JSONs only
    python benchmarks/harness.py --budget standard --suites ablation --ablation-variants flawed_dvf  # part of a suite

Suites; a cell is (policy, task, seed, variant), the variant being a training ablation, an inference mode or an
instruction set:
* main: Mantis-tiny, ACT and Diffusion Policy on every Fetch and Meta-World task of the budget and every seed; on
  Fetch the intermediate checkpoints are evaluated too (success vs training step, the paper's Fig. 6);
* ablation: Mantis vanilla DVF / flawed-DVF (no current-frame skip path) / no DVF on the focus task (Table 2);
* inference: Mantis-tiny + state chunk / temporal_ensemble / adaptive on the focus task: success and model queries
  per episode;
* instructions: Mantis (language-supervised) vs Mantis-LU (not) on the Fetch env's in-distribution vs held-out
  paraphrases (needs --language-data; skipped without it);
* language: Mantis (supervised by the harness's scene QA of the task), Mantis-LU, ACT and DP on the multi-object
  tasks, recorded with the `id` instructions, evaluated on `id` / `paraphrase` / `reasoning`, with wrong-object rates;
* speed: train step time, select_action latency and peak memory of every policy at the benchmark's sizes and at
  LeRobot's default sizes, measured back to back in one run, as ratios to Mantis-tiny.

Every policy trains with `lerobot-train` on the same recorded dataset with the same steps, batch size and seed, and
is evaluated with `lerobot-eval` (Mantis: `mantis-eval`, lerobot-eval plus inference counts) on the
same episode seeds (EVAL_SEED onwards; the recordings use seeds 0..). A cell whose result JSON exists is not
recomputed, a finished training or evaluation is reused by every cell that needs it, and a training interrupted
after a checkpoint resumes from it, so an interrupted run continues where it stopped. Outputs under --output (default
outputs/benchmarks/<budget>): results.md, results.json, plots/*.png, cells/<suite>/*.json (one per cell),
datasets/, runs/<task>/<policy>-<variant>/seed<k>/ (train log, loss curve, checkpoints, evaluations).

    python benchmarks/harness.py --budget standard --resume-from benchmarks/results --publish benchmarks/results

continues the committed results on any machine: --publish keeps the result JSONs in benchmarks/results/record/
(not the checkpoints or datasets), --resume-from copies them back, so only the unfinished cells are computed.
"""

import argparse
import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

from tqdm import tqdm

from lerobot_mantis.envs import MULTI_OBJECT_TASKS

from .measures import speed_probe
from .plan import ABLATIONS, BUDGETS, POLICIES, REPO, SUITES, Budget, Cell, plan_cells
from .plots import plot_report
from .publish import publish_report
from .results import build_report
from .runner import METAWORLD_EVAL_LOCK, Harness
from .store import restore_record, write_json
from .summary import build_summary
from .tables import render_markdown
from .tasks import BENCHMARK_TASKS, is_metaworld

FAILURES = (RuntimeError, subprocess.SubprocessError)  # what a failed CLI raises: the next cell still runs


def main(argv: list[str] | None = None) -> int:
    """Run the harness's command line; 1 when a cell (or measure) failed, else 0."""
    args = parse_args(argv)
    if args.threads:  # inherited by every lerobot-train / lerobot-eval run
        os.environ["OMP_NUM_THREADS"] = str(args.threads)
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
        run_speed_probe(harness, args.speed_probe)
        return 0
    if args.resume_from:
        restored = restore_record(args.resume_from / "record", output)
        print(f"restored {len(restored)} results from {args.resume_from / 'record'} into {output}")
    cells, skipped = plan_cells(budget, args.suites, args.policies, args.language_data)
    for note in skipped:
        print(f"skipped suite {note}")
    if args.list:
        list_cells(harness, cells, "speed" in args.suites)
        return 0
    failures = [] if args.report_only else run_suites(harness, cells, args.suites, args.policies)
    markdown, plots = write_report(output)
    print(markdown)
    print("plots:\n" + "\n".join(f"  {p}" for p in plots))
    print(f"results: {output / 'results.md'} and {output / 'results.json'}")
    if args.publish:
        published = publish_report(output, args.publish, REPO / "README.md", REPO / "docs" / "benchmarks.md")
        print("published:\n" + "\n".join(f"  {p}" for p in published))
    for failure in failures:
        print(f"FAILED {failure}", file=sys.stderr)
    return 1 if failures else 0


def run_speed_probe(harness: Harness, spec_json: str) -> None:
    """--speed-probe: one speed measurement in this process, as `Harness.probe_command` asked for it."""
    spec = json.loads(spec_json)
    probe_budget = Budget(**{k: tuple(v) if isinstance(v, list) else v for k, v in spec["budget"].items()})
    speed_probe(
        dataclasses.replace(harness, budget=probe_budget), spec["policy"], spec["size"], Path(spec["out"])
    )


def list_cells(harness: Harness, cells: list[Cell], speed: bool) -> None:
    """--list: print every cell (and the speed suite's) with whether it is done."""
    for cell in cells:
        print(f"{'done' if harness.cell_path(cell).exists() else 'todo'}  {cell.suite}/{cell.id}")
    if speed:
        print(f"{'done' if harness.speed_path().exists() else 'todo'}  speed/{harness.budget.focus_task}")


def run_suites(
    harness: Harness, cells: list[Cell], suites: tuple[str, ...], policies: tuple[str, ...]
) -> list[str]:
    """Compute every cell, then the do-nothing floors, final evaluations, held-out action errors and the speed
    suite; return what failed (a failure does not stop the others)."""
    harness.check_budget()
    failures = _attempt(harness.run_cell, tqdm(cells, desc=f"{harness.budget.name} cells"), "{suite}/{id}")
    fetch_main = [c for c in cells if c.suite == "main" and not is_metaworld(c.run.task)]
    floored = [c.run.task for c in cells if c.suite in ("main", "language") and not is_metaworld(c.run.task)]
    for task in dict.fromkeys(floored):
        harness.do_nothing(task)
    if harness.budget.final_eval_episodes > harness.budget.eval_episodes:
        finished = [c for c in fetch_main if harness.cell_path(c).exists()]
        failures += _attempt(harness.final_evaluation, tqdm(finished, desc="final evaluations"), "final/{id}")
    trained = [c.run for c in cells if c.suite in ("main", "ablation") and not is_metaworld(c.run.task)]
    for run in dict.fromkeys(trained):
        if harness.cell_path(next(c for c in cells if c.run == run)).exists():
            try:
                harness.action_error(run)
            # A cell restored from a record has no checkpoint on this machine.
            except FileNotFoundError as error:
                failures.append(f"held-out action error of {run.task} {run.name} seed {run.seed}: {error}")
                tqdm.write(f"FAILED {failures[-1]}")
    if "speed" in suites:
        try:
            harness.run_speed(policies)
        except RuntimeError as error:
            failures.append(f"speed: {error}")
    return failures


def _attempt(compute, cells, name: str) -> list[str]:
    """`compute(cell)` for each cell, reporting and collecting the failures (named by `name`) instead of stopping."""
    failures = []
    for cell in cells:
        try:
            compute(cell)
        except FAILURES as error:
            failures.append(f"{name.format(suite=cell.suite, id=cell.id)}: {error}")
            tqdm.write(f"FAILED {failures[-1]}")
    return failures


def write_report(output: Path) -> tuple[str, list[Path]]:
    """Rebuild results.json, summary.json, results.md and the plots from the cell JSONs; return the markdown and
    plot paths."""
    report = build_report(output)
    markdown = render_markdown(report)
    plots = plot_report(report, output / "plots")
    write_json(output / "results.json", report | {"plots": [str(p) for p in plots]})
    if (output / "budget.json").exists():
        write_json(output / "summary.json", build_summary(output))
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
        "ablation_variants": args.ablation_variants,
        "language_tasks": args.language_tasks,
        "fetch_tasks": args.fetch_tasks,
        "metaworld_tasks": args.metaworld_tasks,
        "focus_task": args.focus_task,
        "convergence_points": args.convergence_points,
        "final_eval_episodes": args.final_eval_episodes,
    }
    return dataclasses.replace(BUDGETS[args.budget], **{k: v for k, v in overrides.items() if v is not None})


def _tuple(kind):
    """An argparse type: comma-separated values of `kind` as a tuple (empty items dropped)."""
    return lambda text: tuple(kind(x) for x in text.split(",") if x)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """The command line (see the module docstring); refuses unknown suites and policies."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--budget", choices=BUDGETS, default="quick")
    parser.add_argument("--suites", type=_tuple(str), default=SUITES, help="comma-separated (default: all)")
    parser.add_argument(
        "--policies", type=_tuple(str), default=POLICIES, help="comma-separated (default: all)"
    )
    parser.add_argument("--output", type=Path, default=None, help="default: outputs/benchmarks/<budget>")
    _add_budget_overrides(parser)
    parser.add_argument(
        "--language-data", type=Path, help="conversations for language supervision (instructions suite)"
    )
    _add_run_options(parser)
    parser.add_argument(
        "--list", action="store_true", help="list the cells and whether each is done, then exit"
    )
    parser.add_argument("--report-only", action="store_true", help="only rebuild the tables and plots")
    parser.add_argument(
        "--publish",
        type=Path,
        help="after the report, copy summary.json, results.md, the plots and the result JSONs (record/) here (e.g. "
        "benchmarks/results) and render the budget's tables in README.md and docs/benchmarks.md from summary.json",
    )
    parser.add_argument(
        "--resume-from",
        type=Path,
        help="first copy into the output folder the results published in this folder's record/ that it lacks "
        "(e.g. benchmarks/results): on a fresh machine only the unfinished cells are computed",
    )
    parser.add_argument("--speed-probe", help=argparse.SUPPRESS)  # internal: one speed measurement, JSON spec
    args = parser.parse_args(argv)
    choices = {
        "suites": (args.suites, SUITES),
        "policies": (args.policies, POLICIES),
        "ablation variants": (args.ablation_variants or (), ABLATIONS),
        "language tasks": (args.language_tasks or (), MULTI_OBJECT_TASKS),
    }
    for kind, (given, known) in choices.items():
        if unknown := sorted(set(given) - set(known)):
            parser.error(f"unknown {kind}: {', '.join(unknown)} (choose from {', '.join(known)})")
    return args


def _add_budget_overrides(parser: argparse.ArgumentParser) -> None:
    """The options that override fields of the --budget preset (see resolve_budget)."""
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
    parser.add_argument(
        "--ablation-variants", type=_tuple(str), help=f"comma-separated from {','.join(ABLATIONS)}"
    )
    parser.add_argument(
        "--language-tasks", type=_tuple(str), help=f"comma-separated from {','.join(MULTI_OBJECT_TASKS)}"
    )
    parser.add_argument("--fetch-tasks", type=_tuple(str), help="comma-separated; '' for none")
    parser.add_argument(
        "--metaworld-tasks", type=_tuple(str), help=f"comma-separated from {','.join(BENCHMARK_TASKS)}"
    )
    parser.add_argument("--focus-task", help="Fetch task of the ablation/inference/instructions/speed suites")


def _add_run_options(parser: argparse.ArgumentParser) -> None:
    """The options of how the CLIs run: the Meta-World lock, checkpoints kept, console output, threads."""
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
