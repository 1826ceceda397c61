"""The standard budget's targets, each judged from `summary.json`: met, not met (with the measured gap) or not
measured yet (with what is missing). Every verdict compares cells of the same budget, task and scenes."""

from .plan import ABLATIONS
from .results import mean_std

MAIN_MARGIN = {"pixels": 0.0, "state": 0.05}  # Mantis-tiny ≥ ACT (pixels) and ≥ ACT + 5 points (with state)
ATE_QUERY_SHARE = 0.55  # adaptive's model queries at most this share of temporal_ensemble's ...
ATE_SUCCESS_TOLERANCE = 0.10  # ... with success within one scene in ten of it
LANGUAGE_FLOORS = {"id": 0.8, "paraphrase": 0.7, "reasoning": 0.5}
UNSEEN_SETS = ("paraphrase", "reasoning")
# A policy that cannot read the instruction moves the wrong one of three blocks two times in three.
WRONG_OBJECT_CHANCE, WRONG_OBJECT_TOLERANCE = 2 / 3, 0.15


def _pct(value: float) -> str:
    return f"{100 * value:.1f} %"


def _final(cells: list[dict], **where) -> list[dict]:
    """The cells matching `where` at their last evaluated step."""
    matching = [c for c in cells if all(c.get(k) == v for k, v in where.items())]
    last = max((c["steps"] for c in matching), default=None)
    return [c for c in matching if c["steps"] == last]


def _verdict(target: str, measured: str, met: bool | None, gap: str = "") -> dict:
    status = "not measured" if met is None else ("met" if met else "not met")
    return {"target": target, "measured": measured, "status": status, "gap": gap}


def _missing(target: str, what: str) -> dict:
    return _verdict(target, f"missing: {what}", None)


def main_targets(cells: list[dict], tasks: list[str]) -> list[dict]:
    """Mantis-tiny pixels-only ≥ ACT and Mantis-tiny + state ≥ ACT + 5, per Fetch task at the final step."""
    verdicts = []
    for task in tasks:
        act = _final(cells, suite="main", task=task, policy="act")
        for variant, margin in MAIN_MARGIN.items():
            target = f"{task}: Mantis-tiny ({variant}) ≥ ACT" + (f" + {100 * margin:.0f}" if margin else "")
            mantis = _final(cells, suite="main", task=task, policy="mantis_tiny", variant=variant)
            if not act or not mantis or act[0]["steps"] != mantis[0]["steps"]:
                verdicts.append(_missing(target, "both cells at the same final step"))
                continue
            gap = mantis[0]["success"] - act[0]["success"] - margin
            measured = (
                f"{_pct(mantis[0]['success'])} vs ACT {_pct(act[0]['success'])} at {act[0]['steps']} steps"
            )
            verdicts.append(_verdict(target, measured, gap >= 0, f"{100 * gap:+.1f} points"))
    return verdicts


def ablation_target(cells: list[dict], task: str, seeds: list[int], action_errors: list[dict]) -> dict:
    """The paper's Table 2 order, vanilla ≥ flawed-DVF ≥ no-DVF, on the means over the ablation seeds; the
    held-out action error of the variants goes next to it, the finer signal where success sits at the floor."""
    target = f"{task}: ablation order vanilla ≥ flawed-DVF ≥ no-DVF ({len(seeds)} seeds)"
    means, floors, episodes = {}, [], []
    for variant in ABLATIONS:
        found = _final(cells, suite="ablation", task=task, variant=variant)
        if sorted(c["seed"] for c in found) != sorted(seeds):
            return _missing(target, f"{variant} has {len(found)} of {len(seeds)} seeds")
        means[variant] = mean_std([c["success"] for c in found])
        floors += [c["floor"] for c in found if c.get("floor") is not None]
        episodes += [c["n_episodes"] for c in found if c.get("n_episodes")]
    measured = ", ".join(f"{v} {_pct(m)} ± {100 * s:.1f}" for v, (m, s) in means.items())
    measured += _ablation_action_errors(action_errors, task, len(seeds))
    order = [m for m, _ in means.values()]
    floor = max(floors, default=None)
    if floor is not None:
        # No variant learned the task when the best one is not a whole scene clear of the do-nothing floor: its
        # lead is then a single episode on a single seed, and the order among the variants says nothing.
        lead = max(order) - floor
        scene = 1 / min(episodes) if episodes else 0.0
        if lead <= 1e-9 or lead < scene - 1e-9:
            within = "at" if lead <= 1e-9 else "within one scene of"
            return _verdict(
                target, measured, False, f"every variant {within} the do-nothing floor ({_pct(floor)})"
            )
    met = order[0] >= order[1] >= order[2]
    gap = f"vanilla − flawed {100 * (order[0] - order[1]):+.1f}, flawed − none {100 * (order[1] - order[2]):+.1f}"
    return _verdict(target, measured, met, gap)


def _ablation_action_errors(action_errors: list[dict], task: str, n_seeds: int) -> str:
    """'; held-out action MSE ...' for the ablation variants with every seed measured, and whether it keeps the
    paper's order (lower error first), or '' where a variant lacks seeds."""
    rows = {
        r["variant"]: r
        for r in action_errors
        if r["task"] == task and r["policy"] == "mantis_tiny" and not r["use_state"]
    }
    if any(v not in rows or rows[v]["seeds"] != n_seeds for v in ABLATIONS):
        return ""
    errors = [rows[v]["action_mse"] for v in ABLATIONS]
    kept = "keeps" if errors[0] <= errors[1] <= errors[2] else "does not keep"
    listed = ", ".join(f"{v} {rows[v]['action_mse']:.4f} ± {rows[v]['std']:.4f}" for v in ABLATIONS)
    return f"; held-out action MSE {listed} ({kept} the order)"


def ate_target(cells: list[dict], task: str) -> dict:
    """Adaptive temporal ensembling: ≤ 55 % of temporal_ensemble's queries, success within one scene in ten."""
    target = (
        f"{task}: ATE ≤ {100 * ATE_QUERY_SHARE:.0f} % of temporal_ensemble's queries, success within 10 points"
        " (Mantis-tiny + state)"
    )
    adaptive = _final(cells, suite="inference", task=task, variant="adaptive")
    ensemble = _final(cells, suite="inference", task=task, variant="temporal_ensemble")
    if not adaptive or not ensemble:
        return _missing(target, "the adaptive and temporal_ensemble cells")
    a, t = adaptive[0], ensemble[0]
    share = a["queries_per_episode"] / t["queries_per_episode"]
    difference = a["success"] - t["success"]
    measured = (
        f"{a['queries_per_episode']:.1f} vs {t['queries_per_episode']:.1f} queries/episode ({_pct(share)}); "
        f"success {_pct(a['success'])} vs {_pct(t['success'])}"
    )
    met = share <= ATE_QUERY_SHARE and abs(difference) <= ATE_SUCCESS_TOLERANCE
    return _verdict(
        target,
        measured,
        met,
        f"share {100 * (share - ATE_QUERY_SHARE):+.1f}, success {100 * difference:+.1f}",
    )


def _language_cell(
    cells: list[dict], task: str, policy: str, variant: str, instruction_set: str
) -> dict | None:
    """The final-checkpoint entry of one language cell, or None where it is not measured."""
    found = _final(
        cells, suite="language", task=task, policy=policy, variant=variant, instruction_set=instruction_set
    )
    return found[0] if found else None


def language_targets(cells: list[dict], tasks: list[str]) -> list[dict]:
    """Per multi-object task: the language-supervised Mantis's floors per instruction set, its lift over Mantis-LU
    on the unseen sets, and ACT / DP at the wrong-object chance level."""
    verdicts = []
    for task in tasks:
        for instruction_set, floor in LANGUAGE_FLOORS.items():
            target = f"{task}: Mantis ≥ {100 * floor:.0f} % on `{instruction_set}`"
            cell = _language_cell(cells, task, "mantis_tiny", "language_supervised", instruction_set)
            if cell is None:
                verdicts.append(_missing(target, "the language-supervised cell"))
                continue
            gap = cell["success"] - floor
            verdicts.append(_verdict(target, _pct(cell["success"]), gap >= 0, f"{100 * gap:+.1f} points"))
        target = f"{task}: language supervision lifts `paraphrase` and `reasoning` over Mantis-LU"
        pairs = [
            (
                _language_cell(cells, task, "mantis_tiny", "language_supervised", s),
                _language_cell(cells, task, "mantis_tiny", "lu", s),
            )
            for s in UNSEEN_SETS
        ]
        if any(a is None or b is None for a, b in pairs):
            verdicts.append(_missing(target, "Mantis and Mantis-LU on both unseen sets"))
        else:
            lifts = [a["success"] - b["success"] for a, b in pairs]
            measured = "; ".join(
                f"{s}: {_pct(a['success'])} vs LU {_pct(b['success'])}"
                for s, (a, b) in zip(UNSEEN_SETS, pairs, strict=True)
            )
            gap = ", ".join(f"{100 * lift:+.1f}" for lift in lifts)
            verdicts.append(_verdict(target, measured, all(lift > 0 for lift in lifts), gap))
        for policy in ("act", "diffusion"):
            verdicts.append(
                _wrong_object_target(task, policy, _language_cell(cells, task, policy, "state", "id"))
            )
    return verdicts


def _wrong_object_target(task: str, policy: str, cell: dict | None) -> dict:
    """An instruction-blind policy's share of wrong objects among the episodes that ended at an object."""
    # A reach task's objects are targets the gripper goes to; the other language tasks move blocks.
    noun, verb, moved, done = (
        ("target", "reaches", "reached", "reached")
        if "Reach" in task
        else ("block", "moves", "moved", "placed")
    )
    target = (
        f"{task}: {policy} {verb} the wrong {noun} at chance ({_pct(WRONG_OBJECT_CHANCE)} of its attempts)"
    )
    if cell is None or cell["wrong_object"] is None:
        return _missing(target, "its `id` cell with wrong-object flags")
    attempts = cell["wrong_object"] + cell["success"]
    if attempts == 0:
        return _verdict(target, f"no {noun} {moved} in any episode", False, "no attempt to judge")
    share = cell["wrong_object"] / attempts
    measured = f"wrong {_pct(cell['wrong_object'])}, success {_pct(cell['success'])}: {_pct(share)} wrong"
    if cell["success"] == 0:
        # Without one success, every flag is an object touched while failing: no choice among them to judge.
        return _verdict(
            target, measured, False, f"it {done} no {noun}, so its flags show no choice among {noun}s"
        )
    met = abs(share - WRONG_OBJECT_CHANCE) <= WRONG_OBJECT_TOLERANCE
    return _verdict(target, measured, met, f"{100 * (share - WRONG_OBJECT_CHANCE):+.1f} points from chance")


def judge_targets(summary: dict) -> list[dict]:
    """Every target of the budget in `summary` (its cells and budget), in the issue's order."""
    budget, cells = summary["budget"], summary["cells"]
    return [
        *main_targets(cells, list(budget["fetch_tasks"])),
        ablation_target(
            cells, budget["focus_task"], list(budget["ablation_seeds"]), summary.get("action_error", [])
        ),
        ate_target(cells, budget["focus_task"]),
        *language_targets(cells, list(budget.get("language_tasks") or [])),
    ]


def targets_table(verdicts: list[dict]) -> list[str]:
    """The verdicts as a markdown table."""
    lines = ["| target | measured | verdict | gap |", "|---|---|---|---|"]
    return lines + [
        f"| {v['target']} | {v['measured']} | {v['status']} | {v['gap'] or '–'} |" for v in verdicts
    ]
