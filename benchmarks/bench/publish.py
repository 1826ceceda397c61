"""What the repository keeps of a report: `summary.json`, `results.md`, the plots and the result JSONs copied into a
folder, and the result tables rendered from `summary.json` between `<!-- results:<name>:start/end -->` markers (the
README's final-checkpoint table, the results page's full block), so that no number in them is typed by hand."""

import json
import shutil
import statistics
from pathlib import Path

from .store import save_record
from .targets import targets_table

MAIN_COLUMNS = (("mantis_tiny", "pixels"), ("mantis_tiny", "state"), ("act", "state"), ("diffusion", "state"))
COLUMN_LABELS = {
    ("mantis_tiny", "pixels"): "Mantis-tiny (pixels)",
    ("mantis_tiny", "state"): "Mantis-tiny + state",
    ("act", "state"): "ACT",
    ("diffusion", "state"): "Diffusion Policy",
}


def _percent(values: list[float]) -> str:
    """Mean success in % over seeds, with the std when there are several."""
    mean = 100 * statistics.mean(values)
    return f"{mean:.1f} ± {100 * statistics.stdev(values):.1f}" if len(values) > 1 else f"{mean:.1f}"


def _successes(cells: list[dict], **where) -> list[float]:
    return [c["success"] for c in cells if all(c[k] == v for k, v in where.items())]


def main_table(cells: list[dict], final_only: bool = False) -> list[str]:
    """Success % per Fetch task and policy at every evaluated checkpoint (or only the last), next to the do-nothing
    floor."""
    main = [c for c in cells if c["suite"] == "main"]
    columns = [col for col in MAIN_COLUMNS if any((c["policy"], c["variant"]) == col for c in main)]
    if not columns:
        return []
    lines = [
        "| task | step | " + " | ".join(COLUMN_LABELS[col] for col in columns) + " | do nothing |",
        "|---|---|" + "---|" * (len(columns) + 1),
    ]
    for task in dict.fromkeys(c["task"] for c in main):
        floor = next(c["floor"] for c in main if c["task"] == task)
        steps = sorted({c["steps"] for c in main if c["task"] == task})
        for step in steps[-1:] if final_only else steps:
            values = [
                _successes(main, task=task, steps=step, policy=policy, variant=variant)
                for policy, variant in columns
            ]
            row = [_percent(v) if v else "–" for v in values]
            lines.append(
                f"| {task} | {step} | "
                + " | ".join(row)
                + f" | {_percent([floor]) if floor is not None else '–'} |"
            )
    return lines


def cost_table(cells: list[dict]) -> list[str]:
    """Per Fetch task and main-suite policy at the final checkpoint: success next to what it cost, the train step
    time from the run's log and one `select_action` model query from the held-out pass."""
    main = [c for c in cells if c["suite"] == "main"]
    if not main:
        return []
    lines = [
        "",
        "Cost of the final checkpoints (train step from the lerobot-train log; one `select_action` model query, "
        "median over the held-out expert frames, at the CLIs' torch threads, `--threads`):",
        "",
        "| task | policy | success % | last-step success % | train s/step | select_action ms |",
        "|---|---|---|---|---|---|",
    ]
    for task in dict.fromkeys(c["task"] for c in main):
        final = max(c["steps"] for c in main if c["task"] == task)
        for column in MAIN_COLUMNS:
            key = (task, final, *column)
            cell = next((c for c in main if (c["task"], c["steps"], c["policy"], c["variant"]) == key), None)
            if cell is None:
                continue
            lines.append(
                f"| {task} | {COLUMN_LABELS[column]} | {_percent([cell['success']])} | "
                f"{_number(cell['success_last_step'], 100, '.1f')} | {_number(cell['train_s_per_step'], 1, '.2f')} | "
                f"{_number(cell.get('select_action_ms'), 1, '.0f')} |"
            )
    return lines


def _number(value: float | None, scale: float, spec: str) -> str:
    return "–" if value is None else format(scale * value, spec)


def _head(summary: dict) -> str:
    budget = summary["budget"]
    return (
        f"`{budget['name']}` budget: {budget['episodes']} expert demos per task, {budget['steps']} steps at batch "
        f"{budget['batch_size']}, {budget['eval_episodes']} scenes from seed 1000 per checkpoint (success at any "
        f"step, %); {summary['machine']}. Generated from `benchmarks/results/summary.json` by "
        "`benchmarks/harness.py --publish`."
    )


def final_markdown(summary: dict) -> str:
    """The README block of one budget: where it was measured and the success of every final checkpoint."""
    return "\n".join([_head(summary), "", *main_table(summary["cells"], final_only=True)]) + "\n"


def summary_markdown(summary: dict) -> str:
    """The results page's block of one budget: where it was measured, the main table, the cost of the final
    checkpoints, then the verdict on every target."""
    targets = [
        "",
        "Targets (met, not met with the measured gap, or not measured yet):",
        "",
        *targets_table(summary["targets"]),
    ]
    cells = summary["cells"]
    return "\n".join([_head(summary), "", *main_table(cells), *cost_table(cells), *targets]) + "\n"


def replace_block(path: Path, name: str, text: str) -> None:
    """Replace what stands between `<!-- results:<name>:start -->` and `<!-- results:<name>:end -->` in `path`."""
    start, end = f"<!-- results:{name}:start -->", f"<!-- results:{name}:end -->"
    content = path.read_text()
    if start not in content or end not in content:
        raise ValueError(f"{path} has no {start} ... {end} block: add both markers where the table belongs.")
    before, rest = content.split(start, 1)
    path.write_text(before + start + "\n" + text + end + rest.split(end, 1)[1])


def publish_report(
    output: Path, target: Path, readme: Path | None = None, results_page: Path | None = None
) -> list[Path]:
    """Copy summary.json, results.md, the plots and the result JSONs (`target/record`, see save_record) into
    `target`; render the budget's final-checkpoint table in `readme` (block `<budget>-final`) and its full block in
    `results_page` (block `<budget>`)."""
    record = save_record(output, target / "record")
    target.mkdir(parents=True, exist_ok=True)
    sources = [output / "summary.json", output / "results.md", *sorted((output / "plots").glob("*.png"))]
    copied = []
    for source in filter(Path.exists, sources):
        shutil.copy2(source, target / source.name)
        copied.append(target / source.name)
    summary = json.loads((output / "summary.json").read_text())
    name = summary["budget"]["name"]
    if results_page is not None:
        replace_block(results_page, name, summary_markdown(summary))
    if readme is not None:
        replace_block(readme, f"{name}-final", final_markdown(summary))
    return copied + [target / "record" / r for r in record]
