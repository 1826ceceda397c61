"""The report's figures as PNGs: one function per figure."""

from pathlib import Path

from .plan import ABLATIONS, INFERENCE_MODES, LANGUAGE_MODELS, MULTI_OBJECT_SETS, POLICIES, POLICY_LABELS
from .results import by_task_and_policy


def plot_report(report: dict, plots_dir: Path) -> list[Path]:
    """Success per task, convergence (success vs training step), loss curves, the ablation and inference bars and
    the language sets, as PNGs under `plots_dir`."""
    import matplotlib

    matplotlib.use("Agg")

    plots_dir.mkdir(parents=True, exist_ok=True)
    written = []
    if report["main"]:
        written.append(_success_per_task(report, plots_dir / "success_per_task.png"))
        written.append(
            _convergence(report["main"], report.get("do_nothing", {}), plots_dir / "convergence.png")
        )
        written.append(_loss_curves(report["main"], plots_dir / "loss_curves.png"))
    for suite, key, order in (
        ("ablation", "variant", ABLATIONS),
        ("inference", "inference_mode", INFERENCE_MODES),
    ):
        rows = sorted(report[suite], key=lambda r: order.index(r[key]))
        if rows:
            written.append(_suite_bars(suite, key, rows, plots_dir / f"{suite}.png"))
    if report.get("language"):
        written.append(_language_sets(report["language"], plots_dir / "language.png"))
    return written


def _success_per_task(report: dict, path: Path) -> Path:
    """Bars of success per task and policy (std over seeds as error bars), the do-nothing floor dashed."""
    import matplotlib.pyplot as plt

    tasks, policies, cell = by_task_and_policy(report["main"])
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
            color=_colour(policy),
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
    return _save(fig, path)


def _convergence(main: list[dict], floor: dict[str, float], path: Path) -> Path:
    """Success vs training step, one panel per task, one line per policy (mean over seeds), the do-nothing floor
    dashed."""

    def draw(ax, row: dict, policy: str) -> None:
        points = [(p["step"], p["success"]) for p in row["convergence"]]
        ax.plot(*zip(*points, strict=True), marker="o", label=POLICY_LABELS[policy], color=_colour(policy))

    settings = {"ylabel": "success (%)", "ylim": (-5, 105)}
    return _per_task_panels(main, "Success vs training step", draw, settings, path, floor)


def _loss_curves(main: list[dict], path: Path) -> Path:
    """Training loss vs step (each policy's own objective, log scale), one panel per task, one line per seed."""

    def draw(ax, row: dict, policy: str) -> None:
        for seed, curve in zip(row["seeds"], row["loss_curves"], strict=True):
            if curve:
                points = [(p["step"], p["loss"]) for p in curve]
                label = POLICY_LABELS[policy] + (f" s{seed}" if len(row["seeds"]) > 1 else "")
                ax.plot(*zip(*points, strict=True), label=label, color=_colour(policy))

    return _per_task_panels(
        main, "Training loss", draw, {"ylabel": "loss (own objective)", "yscale": "log"}, path
    )


def _per_task_panels(
    main: list[dict], title: str, draw, axes_settings: dict, path: Path, floor: dict[str, float] | None = None
) -> Path:
    """A figure of one panel per task in which `draw(ax, row, policy)` plots each policy's row (and the task's
    do-nothing `floor` dashed, when given)."""
    import matplotlib.pyplot as plt

    tasks, policies, cell = by_task_and_policy(main)
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.2 * len(tasks), 3.3), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=True):
        for policy in policies:
            if (row := cell.get((task, policy))) is not None:
                draw(ax, row, policy)
        if floor and task in floor:
            ax.axhline(floor[task], color="k", linestyle="--", linewidth=1, label="do nothing")
        ax.set(title=task, xlabel="training step")
        ax.set(**axes_settings)
        ax.legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def _suite_bars(suite: str, key: str, rows: list[dict], path: Path) -> Path:
    """Bars of Mantis's success per variant (ablation) or inference mode (with model queries per episode)."""
    import matplotlib.pyplot as plt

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
    checkpoints = " / ".join(dict.fromkeys(POLICY_LABELS[r.get("policy", "mantis")] for r in rows))
    top = 115 if suite == "inference" else 105  # room for the query counts above full bars
    ax.set(ylabel="success (%)", ylim=(0, top), title=f"{checkpoints}: {suite}")
    fig.tight_layout()
    return _save(fig, path)


def _language_sets(rows: list[dict], path: Path) -> Path:
    """Success per instruction set and model on each multi-object task, the wrong-object rate marked on each bar."""
    import matplotlib.pyplot as plt

    tasks = list(dict.fromkeys(r["task"] for r in rows))
    cell = {(r["task"], r["policy"], r["variant"], r["instruction_set"]): r for r in rows}
    models = [m for m in LANGUAGE_MODELS if any((r["policy"], r["variant"]) == m for r in rows)]
    width = 0.8 / len(models)
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.6 * len(tasks), 3.4), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=True):
        for i, model in enumerate(models):
            xs = [s + (i - (len(models) - 1) / 2) * width for s in range(len(MULTI_OBJECT_SETS))]
            found = [cell.get((task, *model, s)) for s in MULTI_OBJECT_SETS]
            bars = ax.bar(xs, [r["success"] if r else 0 for r in found], width, label=LANGUAGE_MODELS[model])
            # Values on the bars, so that a 0 % bar reads as measured, not as missing.
            ax.bar_label(bars, [f"{r['success']:.0f}" if r else "" for r in found], fontsize=7)
            marks = [
                (x, r["wrong_object"])
                for x, r in zip(xs, found, strict=True)
                if r and r["wrong_object"] is not None
            ]
            if marks:
                ax.plot(*zip(*marks, strict=True), "kx", markersize=5)
        ax.plot([], [], "kx", label="wrong object (%)")
        ax.set_xticks(range(len(MULTI_OBJECT_SETS)), MULTI_OBJECT_SETS)
        ax.set(title=task, ylabel="success (%)", ylim=(0, 105))
        ax.legend(fontsize=7)
    fig.suptitle("Recorded (id) vs unseen instructions")
    fig.tight_layout()
    return _save(fig, path)


def _colour(policy: str) -> str:
    """The same colour for a policy in every figure."""
    return f"C{POLICIES.index(policy)}"


def _save(fig, path: Path) -> Path:
    """Write the figure to `path` and free it."""
    import matplotlib.pyplot as plt

    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
