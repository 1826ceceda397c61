"""The report as markdown: one function per section of results.md."""

from .plan import (
    ABLATIONS,
    EVAL_SEED,
    INFERENCE_MODES,
    INSTRUCTION_SETS,
    LANGUAGE_MODELS,
    MULTI_OBJECT_SETS,
    POLICIES,
    POLICY_LABELS,
)
from .results import by_task_and_policy, mean_or_none
from .tasks import HELD_OUT_EPISODES, HELD_OUT_SEED


def render_markdown(report: dict) -> str:
    """The results tables as markdown: success % (mean ± std over seeds), step times, counts, speed ratios."""
    sections = (
        _budget_section,
        _main_section,
        _action_error_section,
        _ablation_section,
        _inference_section,
        _instructions_section,
        _language_section,
        _speed_section,
        _cell_times_section,
    )
    return "\n".join(line for section in sections for line in section(report))


def _pct(row: dict) -> str:
    """Success %, with its std over seeds when there are several."""
    spread = f" ± {row['success_std']:.1f}" if len(row["seeds"]) > 1 else ""
    return f"{row['success']:.1f}{spread}"


def _num(value: float | None, fmt: str) -> str:
    """`value` formatted, or a dash when there is none."""
    return "–" if value is None else format(value, fmt)


def _step_time(row: dict) -> str:
    """Train step time in s, with the total parameters when known."""
    params = f" ({row['params_m']:.1f} M)" if row["params_m"] is not None else ""
    return _num(row["train_step_s"], ".3f") + params


def _policy_header(policies: list[str]) -> str:
    """The first cells of a table with one column per policy."""
    return "| task | " + " | ".join(POLICY_LABELS[p] for p in policies) + " |"


def _budget_section(report: dict) -> list[str]:
    """What every cell got: steps, batch, recorded and evaluated episodes."""
    budget = (report["budget"] or {}).get("budget", {})
    if not budget:
        return []
    return [
        f"Budget `{budget['name']}`: {budget['steps']} steps at batch {budget['batch_size']}, "
        f"{budget['episodes']} Fetch / {budget['metaworld_episodes']} Meta-World episodes recorded per task, "
        f"{budget['eval_episodes']} Fetch / {budget['metaworld_eval_episodes']} Meta-World eval episodes per cell "
        f"from seed {EVAL_SEED}.",
        "",
    ]


def _main_section(report: dict) -> list[str]:
    """The main suite: success per task and policy, the final evaluation, then the train step times."""
    if not report["main"]:
        return []
    tasks, policies, cell = by_task_and_policy(report["main"])
    return [
        *_success_table(tasks, policies, cell, report.get("do_nothing", {})),
        *_final_table(report.get("final", [])),
        *_step_time_table(tasks, policies, cell),
    ]


def _success_table(tasks: list[str], policies: list[str], cell: dict, floor: dict) -> list[str]:
    """Success % per task and policy (mean over tasks too), next to the do-nothing floor when measured."""
    lines = ["### Success rate (%) per task", ""]
    lines += [_policy_header(policies) + (" do nothing (zero actions) |" if floor else "")]
    lines += ["|---|" + "---|" * (len(policies) + bool(floor))]
    for task in tasks:
        entries = [_pct(cell[(task, p)]) if (task, p) in cell else "–" for p in policies]
        if floor:
            entries.append(_num(floor.get(task), ".1f"))
        lines.append(f"| {task} | " + " | ".join(entries) + " |")
    if len(tasks) > 1:
        means = [
            _num(mean_or_none([cell[(t, p)]["success"] for t in tasks if (t, p) in cell]), ".1f")
            for p in policies
        ]
        lines.append("| **mean** | " + " | ".join(means) + " |" + (" |" if floor else ""))
    if floor:
        lines += [
            "",
            "*do nothing*: a policy that never moves, on the same evaluation scenes; a success rate at this "
            "floor means the policy solved only scenes that start solved.",
        ]
    return lines


def _final_table(rows: list[dict]) -> list[str]:
    """The final evaluation's markdown lines: success % (scenes solved) per task and policy, and the floor."""
    if not rows:
        return []
    n = rows[0]["n_episodes"]
    tasks, policies, cell = by_task_and_policy(rows)

    def entry(row: dict) -> str:
        solved = f" ({round(row['success'] * n / 100)}/{n})" if len(row["seeds"]) == 1 else ""
        return _pct(row) + solved

    lines = [
        "",
        f"### Final checkpoints (step {rows[0]['step']}) on {n} evaluation scenes (seeds {EVAL_SEED}-{EVAL_SEED + n - 1})",
        "",
        _policy_header(policies) + " do nothing (zero actions) |",
        "|---|" + "---|" * (len(policies) + 1),
    ]
    for task in tasks:
        entries = [entry(cell[(task, p)]) if (task, p) in cell else "–" for p in policies]
        floor = next(r["do_nothing"] for r in rows if r["task"] == task)
        lines.append(
            f"| {task} | " + " | ".join(entries) + f" | {floor:.1f} ({round(floor * n / 100)}/{n}) |"
        )
    return lines


def _step_time_table(tasks: list[str], policies: list[str], cell: dict) -> list[str]:
    """Train step time (and parameters) per task and policy, from the lerobot-train logs."""
    lines = ["", "### Train step time in s (total parameters), from the lerobot-train logs", ""]
    lines += [_policy_header(policies)]
    lines += ["|---|" + "---|" * len(policies)]
    for task in tasks:
        entries = [_step_time(cell[(task, p)]) if (task, p) in cell else "–" for p in policies]
        lines.append(f"| {task} | " + " | ".join(entries) + " |")
    lines.append("")
    return lines


def _action_error_section(report: dict) -> list[str]:
    """Held-out action error per task, policy and variant, with the constant predictors as references."""
    if not report.get("action_error"):
        return []
    lines = [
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
    return lines


def _ablation_section(report: dict) -> list[str]:
    """Success per DVF variant of Mantis-tiny."""
    if not report["ablation"]:
        return []
    lines = [
        "### DVF ablation (Mantis-tiny)",
        "",
        "| task | variant | success % | seeds |",
        "|---|---|---|---|",
    ]
    for row in sorted(report["ablation"], key=lambda r: ABLATIONS.index(r["variant"])):
        lines.append(f"| {row['task']} | {row['variant']} | {_pct(row)} | {len(row['seeds'])} |")
    lines.append("")
    return lines


def _inference_section(report: dict) -> list[str]:
    """Success and model queries per inference mode of the Mantis checkpoint the suite evaluates."""
    if not report["inference"]:
        return []
    lines = [
        "### Inference modes",
        "",
        "| task | checkpoint | mode | success % | model queries / episode | queries / step |",
        "|---|---|---|---|---|---|",
    ]
    for row in sorted(report["inference"], key=lambda r: INFERENCE_MODES.index(r["inference_mode"])):
        lines.append(
            f"| {row['task']} | {POLICY_LABELS[row['policy']]} | {row['inference_mode']} | {_pct(row)} | "
            f"{_num(row['inferences_per_episode'], '.1f')} | {_num(row['inferences_per_step'], '.3f')} |"
        )
    lines.append("")
    return lines


def _instructions_section(report: dict) -> list[str]:
    """Success of Mantis and Mantis-LU on in-distribution vs held-out paraphrases."""
    if not report["instructions"]:
        return []
    lines = ["### Instructions: in-distribution vs held-out paraphrases", ""]
    lines += ["| task | model | id % | heldout % |", "|---|---|---|---|"]
    cell = {(r["task"], r["variant"], r["instruction_set"]): r for r in report["instructions"]}
    for task, variant in dict.fromkeys((r["task"], r["variant"]) for r in report["instructions"]):
        model = "Mantis" if variant == "language" else "Mantis-LU (no language supervision)"
        entries = [
            _pct(cell[(task, variant, s)]) if (task, variant, s) in cell else "–" for s in INSTRUCTION_SETS
        ]
        lines.append(f"| {task} | {model} | " + " | ".join(entries) + " |")
    lines.append("")
    return lines


def _language_section(report: dict) -> list[str]:
    """Success and wrong-object rate per multi-object task, model and instruction set."""
    if not report.get("language"):
        return []
    lines = ["### Language: recorded vs unseen wordings on the multi-object tasks", ""]
    lines += ["| task | model | " + " | ".join(f"{s} % (wrong object %)" for s in MULTI_OBJECT_SETS) + " |"]
    lines += ["|---|---|" + "---|" * len(MULTI_OBJECT_SETS)]
    cell = {(r["task"], r["policy"], r["variant"], r["instruction_set"]): r for r in report["language"]}
    for task, policy, variant in dict.fromkeys(
        (r["task"], r["policy"], r["variant"]) for r in report["language"]
    ):
        model = LANGUAGE_MODELS[(policy, variant)]
        entries = []
        for instruction_set in MULTI_OBJECT_SETS:
            row = cell.get((task, policy, variant, instruction_set))
            entries.append(f"{_pct(row)} ({_num(row['wrong_object'], '.1f')})" if row else "–")
        lines.append(f"| {task} | {model} | " + " | ".join(entries) + " |")
    lines.append("")
    return lines


def _speed_section(report: dict) -> list[str]:
    """The speed probes: step time, latency and memory per policy and size, as ratios to Mantis-tiny too."""
    if not report["speed"]:
        return []
    probes = report["speed"]["probes"]
    base = next((p for p in probes if p["policy"] == "mantis"), None)
    lines = [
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
    return lines


def _cell_times_section(report: dict) -> list[str]:
    """Wall and CPU seconds each cell spent itself, and their totals."""
    if not report["cells"]:
        return []
    lines = [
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
    total_wall, total_cpu = sum(c["cell"] for c in report["cells"]), sum(c["cpu"] for c in report["cells"])
    lines += [f"| **total** | | | | {total_wall:.0f} | {total_cpu:.0f} |", ""]
    return lines
