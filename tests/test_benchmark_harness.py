"""benchmarks/harness.py: resumable cells, the tables built from the cell JSONs, and the CLI runs it plans."""

import dataclasses
import json
import sys
import threading
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from bench import cli, commands, measures, plan, publish, results, store, tasks  # noqa: E402
from bench.plan import BUDGETS, Cell, Run  # noqa: E402
from bench.runner import Harness  # noqa: E402

SMOKE = BUDGETS["smoke"]
TRAIN_LOG = """\
INFO 2026-12-12 13:02:50 ot_train.py:447 num_learnable_params=9435300 (9M)
INFO 2026-12-12 13:02:50 ot_train.py:448 num_total_params=10972120 (11M)
Training:  10%|#         | 1/10 [00:01<00:09]INFO 2026-12-12 13:02:53 ot_train.py:641 step:2 smpl:8 ep:0 epch:0.06 \
loss:1.500 grdn:1.874 lr:2.5e-04 updt_s:0.900 data_s:0.100 smp/s:18 loss_action:0.952
INFO 2026-12-12 13:02:54 ot_train.py:641 step:1K smpl:8K ep:3 epch:0.12 loss:0.500 grdn:1.1 lr:3.0e-04 \
updt_s:0.300 data_s:0.100 smp/s:20 loss_action:0.400
"""


def no_bin_harness(tmp_path: Path, budget=SMOKE) -> Harness:
    """A harness whose lerobot-train / mantis-eval do not exist: any attempt to compute fails loudly."""
    return Harness(tmp_path / "out", budget, bin_dir=tmp_path / "no-bin")


def write_eval_info(eval_dir: Path, pc_success: float, n_episodes: int, counts: dict | None = None) -> Path:
    """An evaluation folder in lerobot-eval's layout (eval_info.json), with the ATE counts file if given."""
    eval_dir.mkdir(parents=True)
    overall = {
        "avg_sum_reward": -10.0,
        "avg_max_reward": 0.0,
        "pc_success": pc_success,
        "eval_s": 3.0,
        "eval_ep_s": 1.5,
        "n_episodes": n_episodes,
        "video_paths": [],
    }
    (eval_dir / "eval_info.json").write_text(
        json.dumps({"per_task": [], "per_group": {}, "overall": overall})
    )
    if counts is not None:
        (eval_dir / "inference_counts.json").write_text(json.dumps({"overall": counts}))
    return eval_dir


def store_cell(tmp_path: Path, out: Harness, cell: Cell, successes: list[float], counts: dict | None = None):
    """Write the cell's result JSON as run_cell does, from lerobot-style eval outputs (one per checkpoint)."""
    log = tmp_path / f"{cell.id}.log"
    log.write_text(TRAIN_LOG)
    train = {"wall_s": 12.0, "steps": SMOKE.steps, **commands.summarize_train_log([log])}
    steps = [SMOKE.steps * (i + 1) // len(successes) for i in range(len(successes))]
    evaluations = [
        {
            "step": step,
            "wall_s": 2.0,
            **commands.read_eval(write_eval_info(tmp_path / cell.suite / f"{cell.id}-{step}", s, 10, counts)),
        }
        for step, s in zip(steps, successes, strict=True)
    ]
    record = {"expert_success_rate": 1.0, "seconds": 4.0}
    result = measures.cell_result(cell, SMOKE, record, train, evaluations, cell_s=30.0)
    store.write_json(out.cell_path(cell), result)
    return json.loads(out.cell_path(cell).read_text())


def add_recording(out: Harness, task: str) -> None:
    """A finished recording of `task` as the harness leaves it: the dataset folder and its summary, written last."""
    (out.dataset_root(task) / "meta").mkdir(parents=True)
    store.write_json(out.dataset_root(task).with_name(f"{task}.record.json"), {"task": task, "seconds": 4.0})


def add_checkpoint(out: Harness, run: Run, step: int) -> None:
    """An (empty) checkpoint folder in lerobot-train's layout, enough for the harness to plan its evaluation."""
    (out.run_dir(run) / "train" / "checkpoints" / f"{step:06d}" / "pretrained_model").mkdir(parents=True)


def test_finished_cell_is_not_recomputed(tmp_path):
    out = no_bin_harness(tmp_path)
    cell = Cell("main", Run("act", "FetchPush-v4", 0), convergence=True)
    stored = store_cell(tmp_path, out, cell, [20.0, 40.0])
    mtime = out.cell_path(cell).stat().st_mtime_ns
    assert out.run_cell(cell) == stored
    assert out.cell_path(cell).stat().st_mtime_ns == mtime
    assert not (out.output / "datasets").exists() and not (out.output / "runs").exists()


def test_unfinished_cell_is_computed(tmp_path):
    out = no_bin_harness(tmp_path)
    cell = Cell("main", Run("act", "FetchPush-v4", 0), convergence=True)
    add_recording(out, "FetchPush-v4")  # so it goes on to train
    with pytest.raises(FileNotFoundError, match="lerobot-train"):
        out.run_cell(cell)
    assert (out.run_dir(cell.run) / "train.log").exists()
    assert not out.cell_path(cell).exists()


def test_finished_training_and_evaluation_are_reused(tmp_path):
    out = no_bin_harness(tmp_path)
    run = Run("mantis", "FetchPush-v4", 0)
    cell = Cell("ablation", run)
    store.write_json(out.run_dir(run) / "train.json", {"wall_s": 5.0, "step_s": 0.5, "loss_curve": []})
    eval_dir = out.run_dir(run) / "eval" / cell.eval_name / f"step{SMOKE.steps:06d}"
    summary = {"step": SMOKE.steps, "wall_s": 1.0, **commands.read_eval(write_eval_info(eval_dir, 50.0, 2))}
    store.write_json(eval_dir.with_suffix(".json"), summary)
    add_recording(out, "FetchPush-v4")
    result = out.run_cell(cell)
    assert result["success"] == 50.0 and result["n_episodes"] == 2
    assert result["train"]["step_s"] == 0.5 and result["train"]["reused"]
    # The cell did neither itself, so its own time excludes them (they count in the cell that ran them).
    assert result["wall_s"] == {"record": 0.0, "train": 0.0, "eval": 0.0, "cell": result["wall_s"]["cell"]}


def test_a_pruned_checkpoint_keeps_its_evaluation_in_the_convergence(tmp_path):
    out = no_bin_harness(tmp_path)
    run = Run("act", "FetchPush-v4", 0)
    cell = Cell("main", run, convergence=True)
    store.write_json(out.run_dir(run) / "train.json", {"wall_s": 5.0, "step_s": 0.5, "loss_curve": []})
    add_recording(out, "FetchPush-v4")
    first, last = SMOKE.checkpoint_steps
    add_checkpoint(out, run, last)  # the intermediate one was pruned after its evaluation
    for step, success in ((first, 20.0), (last, 40.0)):
        eval_dir = out.run_dir(run) / "eval" / cell.eval_name / f"step{step:06d}"
        summary = {"step": step, "wall_s": 1.0, **commands.read_eval(write_eval_info(eval_dir, success, 2))}
        store.write_json(eval_dir.with_suffix(".json"), summary)
    result = out.run_cell(cell)
    assert [(p["step"], p["success"]) for p in result["convergence"]] == [(first, 20.0), (last, 40.0)]


def test_an_evaluation_without_its_checkpoint_names_the_run_to_delete(tmp_path):
    out = no_bin_harness(tmp_path)
    run = Run("act", "FetchPush-v4", 0)
    add_checkpoint(out, run, SMOKE.steps)
    with pytest.raises(FileNotFoundError, match=f"no checkpoint at step 5 .* delete {out.run_dir(run)}"):
        out.evaluate(Cell("main", run, convergence=True), 5)


def test_a_metaworld_evaluation_waits_for_the_one_in_progress(tmp_path, capsys):
    out = dataclasses.replace(no_bin_harness(tmp_path), metaworld_eval_lock=tmp_path / "eval.lock")
    cell = Cell("main", Run("act", "button-press-v3", 0))
    add_checkpoint(out, cell.run, SMOKE.steps)
    eval_log = out.run_dir(cell.run) / "eval" / cell.eval_name / f"step{SMOKE.steps:06d}.log"
    raised = []

    def evaluate():
        try:
            out.evaluate(cell, SMOKE.steps)
        except FileNotFoundError as error:  # the mantis-eval of no_bin_harness does not exist
            raised.append(error)

    with store.exclusive(out.metaworld_eval_lock, "held by another evaluation"):
        waiter = threading.Thread(target=evaluate)
        waiter.start()
        waiter.join(timeout=1.0)
        assert waiter.is_alive() and not eval_log.exists()
    waiter.join(timeout=10.0)
    assert not waiter.is_alive() and eval_log.exists() and raised
    assert "waiting for another Meta-World evaluation" in capsys.readouterr().out


def test_fetch_evaluations_do_not_wait_for_metaworld_ones(tmp_path):
    out = dataclasses.replace(no_bin_harness(tmp_path), metaworld_eval_lock=tmp_path / "eval.lock")
    cell = Cell("main", Run("act", "FetchPush-v4", 0))
    add_checkpoint(out, cell.run, SMOKE.steps)
    with store.exclusive(out.metaworld_eval_lock, "held by a Meta-World evaluation"):
        with pytest.raises(FileNotFoundError, match="mantis-eval"):
            out.evaluate(cell, SMOKE.steps)


def test_an_evaluation_on_its_own_lock_file_does_not_wait(tmp_path):
    own_lock = cli.parse_args(["--metaworld-eval-lock", str(tmp_path / "own.lock")]).metaworld_eval_lock
    out = dataclasses.replace(no_bin_harness(tmp_path), metaworld_eval_lock=own_lock)
    cell = Cell("main", Run("act", "button-press-v3", 0))
    add_checkpoint(out, cell.run, SMOKE.steps)
    ran_while_held = []

    def evaluate():
        with pytest.raises(FileNotFoundError, match="mantis-eval"):  # no_bin_harness has no mantis-eval
            out.evaluate(cell, SMOKE.steps)
        ran_while_held.append(True)

    with store.exclusive(tmp_path / "shared.lock", "held by an evaluation on the shared lock"):
        evaluation = threading.Thread(target=evaluate)
        evaluation.start()
        evaluation.join(timeout=10.0)
        assert ran_while_held == [True]
    evaluation.join()


MAIN_KEYS = [("mantis_tiny", "pixels"), ("mantis_tiny", "state"), ("act", "state")]


def test_summary_lists_every_evaluated_checkpoint_in_its_schema(tmp_path):
    out = no_bin_harness(tmp_path)
    out.check_budget()
    for policy, successes in (
        ("mantis", [10.0, 40.0]),
        ("mantis_state", [30.0, 90.0]),
        ("act", [20.0, 60.0]),
    ):
        store_cell(tmp_path, out, Cell("main", Run(policy, "FetchPush-v4", 0), convergence=True), successes)
    counts = {"mean_inferences_per_episode": 12.5, "inferences_per_step": 0.25}
    store_cell(
        tmp_path, out, Cell("inference", Run("mantis_state", "FetchPush-v4", 0), "adaptive"), [70.0], counts
    )
    floor = {
        "task": "FetchPush-v4",
        "seeds": list(range(1000, 1010)),
        "solved": [True] + [False] * 9,
        "success": 10.0,
    }
    store.write_json(out.output / "baselines" / "do_nothing-FetchPush-v4.json", floor)
    held_out = {"task": "FetchPush-v4", "policy": "act", "variant": "vanilla", "seed": 0, "action_mse": 0.01}
    store.write_json(
        store.action_error_path(out.output, Run("act", "FetchPush-v4", 0)),
        held_out | {"select_action_ms": 42.0},
    )

    cli.write_report(out.output)
    summary = json.loads((out.output / "summary.json").read_text())
    assert summary["action_error"] == [
        {
            "task": "FetchPush-v4",
            "policy": "act",
            "variant": "vanilla",
            "action_mse": 0.01,
            "std": 0.0,
            "seeds": 1,
            "use_state": True,
        }
    ]
    assert summary["budget"]["steps"] == SMOKE.steps and "cores" in summary["machine"]
    rows = {(c["policy"], c["variant"], c["steps"]): c for c in summary["cells"]}
    assert len(summary["cells"]) == 7  # three main cells at two checkpoints, one inference cell
    assert rows[("mantis_tiny", "pixels", 10)]["success"] == 0.4
    assert rows[("mantis_tiny", "state", 5)]["success"] == 0.3
    assert rows[("act", "state", 10)]["floor"] == 0.1
    assert rows[("mantis_tiny", "adaptive", 10)]["queries_per_episode"] == 12.5
    assert rows[("mantis_tiny", "pixels", 5)]["queries_per_episode"] is None
    assert [rows[(p, v, 10)]["use_state"] for p, v in MAIN_KEYS + [("mantis_tiny", "adaptive")]] == [
        False,
        True,
        True,
        True,
    ]
    assert rows[("act", "state", 10)]["train_s_per_step"] == pytest.approx(0.4)
    assert rows[("act", "state", 10)]["select_action_ms"] == 42.0  # the final checkpoint's held-out pass
    assert rows[("act", "state", 5)]["select_action_ms"] is None
    assert rows[("mantis_tiny", "pixels", 10)]["select_action_ms"] is None  # no held-out pass for it
    readme, page = tmp_path / "README.md", tmp_path / "benchmarks.md"
    readme.write_text(
        "intro\n<!-- results:smoke-final:start -->\nold\n<!-- results:smoke-final:end -->\nrest\n"
    )
    page.write_text("intro\n<!-- results:smoke:start -->\nold\n<!-- results:smoke:end -->\nrest\n")
    published = publish.publish_report(out.output, tmp_path / "published", readme, page)
    assert {"summary.json", "results.md", "success_per_task.png"} <= {p.name for p in published}
    header = "| task | step | Mantis-tiny (pixels) | Mantis-tiny + state | ACT | do nothing |"
    final_row = "| FetchPush-v4 | 10 | 40.0 | 90.0 | 60.0 | 10.0 |"
    for written in (readme, page):
        text = written.read_text()
        assert "old" not in text and text.startswith("intro\n") and text.endswith("rest\n")
        assert header in text and final_row in text
    short = readme.read_text()
    assert "| FetchPush-v4 | 5 |" not in short and "Targets" not in short  # the final checkpoints only
    text = page.read_text()
    assert "| FetchPush-v4 | 5 |" in text and "Targets (met" in text
    act_cost = next(line for line in text.splitlines() if line.startswith("| FetchPush-v4 | ACT |"))
    assert act_cost.startswith("| FetchPush-v4 | ACT | 60.0 |") and act_cost.endswith("| 0.40 | 42 |")
    with pytest.raises(ValueError, match="results:smoke:start"):
        publish.replace_block(tmp_path / "published" / "results.md", "smoke", "x")


def test_a_published_record_resumes_on_a_fresh_machine(tmp_path):
    first = no_bin_harness(tmp_path)
    first.check_budget()
    cell = Cell("main", Run("act", "FetchPush-v4", 0), convergence=True)
    stored = store_cell(tmp_path, first, cell, [20.0, 40.0])
    floor = {"task": "FetchPush-v4", "seeds": [1000], "solved": [False], "success": 0.0}
    store.write_json(first.output / "baselines" / "do_nothing-FetchPush-v4.json", floor)
    cli.write_report(first.output)
    published = tmp_path / "published"
    publish.publish_report(first.output, published)
    assert {str(p) for p in store.record_paths(published / "record")} == {
        "budget.json",
        f"cells/main/{cell.id}.json",
        "baselines/do_nothing-FetchPush-v4.json",
    }

    # Another machine: an output folder of its own, a run over another task, nothing to train with.
    fresh = Harness(
        tmp_path / "fresh", dataclasses.replace(SMOKE, fetch_tasks=("FetchReach-v4",)), bin_dir=tmp_path
    )
    fresh.check_budget()
    restored = store.restore_record(published / "record", fresh.output)
    assert f"cells/main/{cell.id}.json" in {str(p) for p in restored} and Path("budget.json") not in restored
    assert fresh.run_cell(cell) == stored  # read back, not recomputed
    with pytest.raises(FileNotFoundError, match="restored from a record"):  # its checkpoint stayed behind
        fresh.action_error(cell.run)
    assert not (fresh.output / "datasets").exists()  # refused before recording anything
    budget = json.loads((fresh.output / "budget.json").read_text())["budget"]
    assert budget["fetch_tasks"] == list(dict.fromkeys([*SMOKE.fetch_tasks, "FetchReach-v4"]))
    assert store.restore_record(published / "record", fresh.output) == []  # what it has stays its own

    # Publishing from a folder that lacks the record's results would drop them from the summary.
    lacking = no_bin_harness(tmp_path / "lacking")
    lacking.check_budget()
    cli.write_report(lacking.output)
    with pytest.raises(SystemExit, match="--resume-from"):
        publish.publish_report(lacking.output, published)
    other = Harness(tmp_path / "other", dataclasses.replace(SMOKE, steps=20), bin_dir=tmp_path)
    other.check_budget()
    with pytest.raises(SystemExit, match="another budget"):
        store.restore_record(published / "record", other.output)


def test_language_suite_covers_the_multi_object_tasks_and_reports_wrong_objects(tmp_path):
    budget = BUDGETS["standard"]
    cells, skipped = plan.plan_cells(budget, ("language",), plan.POLICIES, language_data=None)
    assert {c.run.task for c in cells} == {
        "FetchPickPlaceZones-v0",
        "FetchPushMulti-v0",
        "FetchReachMulti-v0",
    }
    assert {c.instruction_set for c in cells} == {"id", "paraphrase", "reasoning"}
    assert {(c.run.policy, c.run.variant) for c in cells} == {
        ("mantis", "language"),  # learns from the harness's scene QA of the task: needs no --language-data
        ("mantis", "vanilla"),
        ("act", "vanilla"),
        ("diffusion", "vanilla"),
    }
    assert not skipped and len(cells) == 3 * 4 * 3

    out = no_bin_harness(tmp_path)
    out.check_budget()
    cell = Cell("language", Run("act", "FetchPickPlaceZones-v0", 0), instruction_set="paraphrase")
    outcomes = {"mean_inferences_per_episode": None, "inferences_per_step": None, "wrong_object": 0.25}
    stored = store_cell(tmp_path, out, cell, [20.0], outcomes | {"success_last_step": 0.1})
    assert stored["wrong_object"] == 25.0 and stored["convergence"][-1]["success_last_step"] == 10.0
    markdown, _ = cli.write_report(out.output)
    assert "| FetchPickPlaceZones-v0 | ACT | – | 20.0 (25.0) | – |" in markdown
    assert (out.output / "plots" / "language.png").stat().st_size > 0
    (entry,) = json.loads((out.output / "summary.json").read_text())["cells"]
    assert entry["variant"] == "state" and entry["wrong_object"] == 0.25 and entry["success_last_step"] == 0.1


def test_tables_are_built_from_the_cell_jsons(tmp_path):
    out = no_bin_harness(tmp_path)
    for seed, successes in ((0, [0.0, 40.0]), (1, [20.0, 60.0])):
        store_cell(
            tmp_path, out, Cell("main", Run("mantis", "FetchPush-v4", seed), convergence=True), successes
        )
    store_cell(tmp_path, out, Cell("main", Run("act", "FetchPush-v4", 0), convergence=True), [10.0, 30.0])
    for variant, success in (("vanilla", 50.0), ("no_dvf", 20.0)):
        store_cell(tmp_path, out, Cell("ablation", Run("mantis", "FetchPush-v4", 0, variant)), [success])
    counts = {"mean_inferences_per_episode": 12.5, "inferences_per_step": 0.25}
    store_cell(
        tmp_path, out, Cell("inference", Run("mantis_state", "FetchPush-v4", 0), "adaptive"), [70.0], counts
    )
    store_cell(tmp_path, out, Cell("inference", Run("mantis_state", "FetchPush-v4", 0), "chunk"), [60.0])

    report = results.build_report(out.output)
    mantis = next(r for r in report["main"] if r["policy"] == "mantis")
    assert mantis["success"] == 50.0 and mantis["success_std"] == pytest.approx(14.142, abs=1e-3)
    assert mantis["seeds"] == [0, 1] and mantis["n_episodes"] == 20
    assert mantis["convergence"] == [{"step": 5, "success": 10.0}, {"step": 10, "success": 50.0}]
    assert mantis["train_step_s"] == pytest.approx(0.4)  # the second log window; the first is warm-up
    adaptive = next(r for r in report["inference"] if r["inference_mode"] == "adaptive")
    assert adaptive["inferences_per_episode"] == 12.5
    assert (
        next(r for r in report["inference"] if r["inference_mode"] == "chunk")["inferences_per_episode"]
        is None
    )

    markdown, plots = cli.write_report(out.output)
    assert "| FetchPush-v4 | 50.0 ± 14.1 | 30.0 |" in markdown
    assert "| FetchPush-v4 | 0.400 (11.0 M) | 0.400 (11.0 M) |" in markdown
    assert "| FetchPush-v4 | no_dvf | 20.0 | 1 |" in markdown
    assert "| FetchPush-v4 | Mantis-tiny + state | adaptive | 70.0 | 12.5 | 0.250 |" in markdown
    assert "| FetchPush-v4 | Mantis-tiny + state | chunk | 60.0 | – | – |" in markdown
    assert {p.name for p in plots} == {
        "success_per_task.png",
        "convergence.png",
        "loss_curves.png",
        "ablation.png",
        "inference.png",
    }
    assert all(p.read_bytes().startswith(b"\x89PNG") for p in plots)
    assert json.loads((out.output / "results.json").read_text())["main"][0]["task"] == "FetchPush-v4"


def test_do_nothing_floor_counts_the_scenes_that_start_solved():
    # Evaluation scene 1009 of FetchPush-v4 starts with the puck already on its goal; 1008 does not.
    floor = measures.do_nothing_success("FetchPush-v4", range(1008, 1010))
    assert floor["solved"] == [False, True] and floor["success"] == 50.0


def test_do_nothing_floor_is_stored_once_and_shown_next_to_the_policies(tmp_path):
    out = no_bin_harness(tmp_path)
    store_cell(tmp_path, out, Cell("main", Run("mantis", "FetchPush-v4", 0), convergence=True), [10.0])
    stored = {"task": "FetchPush-v4", "seeds": [1000, 1001], "solved": [False, True], "success": 50.0}
    store.write_json(out.output / "baselines" / "do_nothing-FetchPush-v4.json", stored)
    assert out.do_nothing("FetchPush-v4") == stored  # read back, not recomputed
    markdown, plots = cli.write_report(out.output)
    assert "| task | Mantis-tiny | do nothing (zero actions) |" in markdown
    assert "| FetchPush-v4 | 10.0 | 50.0 |" in markdown
    assert "success_per_task.png" in {p.name for p in plots}


def test_final_evaluation_reuses_its_own_episodes_and_is_shown_with_its_floor(tmp_path):
    budget = dataclasses.replace(SMOKE, final_eval_episodes=30)
    out = no_bin_harness(tmp_path, budget)
    cell = Cell("main", Run("act", "FetchPush-v4", 0), convergence=True)
    store_cell(tmp_path, out, cell, [10.0])
    # The wider evaluation has its own folder, so the checkpoint's budget-sized evaluation is not taken for it.
    eval_dir = out.run_dir(cell.run) / "eval" / cell.eval_name / f"step{SMOKE.steps:06d}-30episodes"
    summary = {"step": SMOKE.steps, "wall_s": 1.0, **commands.read_eval(write_eval_info(eval_dir, 40.0, 30))}
    store.write_json(eval_dir.with_suffix(".json"), summary)
    floor = {"task": "FetchPush-v4", "seeds": list(range(1000, 1030)), "solved": [True] + [False] * 29}
    store.write_json(out.output / "final" / "do_nothing-FetchPush-v4.json", floor | {"success": 100 / 30})
    result = out.final_evaluation(cell)  # no lerobot-eval here: both are read back
    assert result["success"] == 40.0 and result["n_episodes"] == 30 and result["do_nothing"] == 100 / 30
    assert out.final_path(cell).exists()
    markdown, _ = cli.write_report(out.output)
    assert "### Final checkpoints (step 10) on 30 evaluation scenes (seeds 1000-1029)" in markdown
    assert "| FetchPush-v4 | 40.0 (12/30) | 3.3 (1/30) |" in markdown
    assert "| FetchPush-v4 | 10.0 |" in markdown  # the per-checkpoint table keeps the budget's episodes


def test_every_policy_trains_on_the_same_data_steps_and_seed(tmp_path):
    budget = BUDGETS["quick"]
    root = tmp_path / "datasets" / "FetchPush-v4"
    shared = {
        f"--dataset.root={root}",
        f"--steps={budget.steps}",
        f"--batch_size={budget.batch_size}",
        "--seed=2",
    }
    for policy in plan.POLICIES:
        args = plan.train_args(policy, "benchmark", "vanilla", root, tmp_path / policy, budget, seed=2)
        assert shared <= set(args)
        if not policy.startswith("mantis"):
            assert "--policy.pretrained_backbone_weights=null" in args  # offline: no ImageNet download
    state = plan.train_args("mantis_state", "benchmark", "vanilla", root, tmp_path / "s", budget, seed=2)
    assert "--policy.use_state=true" in state
    flawed = plan.train_args("mantis", "benchmark", "flawed_dvf", root, tmp_path / "f", budget, seed=2)
    assert "--policy.dvf_residual=false" in flawed
    language = plan.train_args(
        "mantis", "benchmark", "language", root, tmp_path / "l", budget, 2, tmp_path / "qa.json"
    )
    assert f"--policy.language_data_path={tmp_path / 'qa.json'}" in language


def test_plan_covers_the_suites(tmp_path):
    budget = BUDGETS["quick"]
    cells, skipped = plan.plan_cells(budget, plan.SUITES, plan.POLICIES, language_data=None)
    by_suite = {suite: [c for c in cells if c.suite == suite] for suite in plan.SUITES}
    assert len(by_suite["main"]) == len(budget.tasks) * 4 * len(budget.seeds)  # Mantis with and without state
    assert {c.run.variant for c in by_suite["ablation"]} == set(plan.ABLATIONS)
    assert len(by_suite["ablation"]) == 3 * len(budget.ablation_seeds) >= 9
    assert not by_suite["instructions"] and any("--language-data" in note for note in skipped)
    assert len({c.id for c in cells if c.suite == "main"}) == len(by_suite["main"])

    full, _ = plan.plan_cells(BUDGETS["full"], ("main",), plan.POLICIES, language_data=None)
    assert {c.run.task for c in full} == set(BUDGETS["full"].fetch_tasks) | set(tasks.BENCHMARK_TASKS)
    # Meta-World's 500-step failed episodes are too slow on a CPU to evaluate every checkpoint.
    assert {c.convergence for c in full if tasks.is_metaworld(c.run.task)} == {False}
    assert {c.convergence for c in full if not tasks.is_metaworld(c.run.task)} == {True}

    with_language, _ = plan.plan_cells(budget, ("instructions",), plan.POLICIES, tmp_path / "qa")
    assert {(c.run.variant, c.instruction_set) for c in with_language} == {
        (v, s) for v in ("language", "vanilla") for s in plan.INSTRUCTION_SETS
    }


def test_a_suite_can_be_split_by_ablation_variant_and_language_task(tmp_path):
    args = cli.parse_args(
        ["--budget", "standard", "--ablation-variants", "flawed_dvf", "--language-tasks", "FetchPushMulti-v0"]
    )
    budget = cli.resolve_budget(args)
    cells, _ = plan.plan_cells(budget, ("ablation", "language"), plan.POLICIES, language_data=None)
    assert {c.run.variant for c in cells if c.suite == "ablation"} == {"flawed_dvf"}
    assert {c.run.task for c in cells if c.suite == "language"} == {"FetchPushMulti-v0"}
    # The budget recorded by a split run keeps the variants and tasks of the runs before it.
    merged = store.merge_budget(dataclasses.asdict(BUDGETS["standard"]), dataclasses.asdict(budget))
    assert merged["ablation_variants"] == list(plan.ABLATIONS)
    assert merged["language_tasks"] == ["FetchPickPlaceZones-v0", "FetchPushMulti-v0", "FetchReachMulti-v0"]
    for wrong in (["--ablation-variants", "no_skip"], ["--language-tasks", "FetchPush-v4"]):
        with pytest.raises(SystemExit):
            cli.parse_args(wrong)


def test_output_folder_refuses_another_budget(tmp_path):
    no_bin_harness(tmp_path).check_budget()
    no_bin_harness(tmp_path).check_budget()  # the same budget again is fine
    with pytest.raises(SystemExit, match="another budget"):
        no_bin_harness(tmp_path, dataclasses.replace(SMOKE, steps=20)).check_budget()
    # A run over one task of the same budget keeps the record of the others.
    no_bin_harness(tmp_path, dataclasses.replace(SMOKE, fetch_tasks=("FetchReach-v4",))).check_budget()
    stored = json.loads((tmp_path / "out" / "budget.json").read_text())["budget"]
    assert stored["fetch_tasks"] == list(dict.fromkeys([*SMOKE.fetch_tasks, "FetchReach-v4"]))


def test_eval_summary_tolerates_missing_inference_counts(tmp_path):
    plain = commands.read_eval(write_eval_info(tmp_path / "a", 40.0, 5))
    assert plain["success"] == 40.0 and "inferences_per_episode" not in plain
    counts = {"mean_inferences_per_episode": 7.0, "inferences_per_step": 0.14}
    counted = commands.read_eval(write_eval_info(tmp_path / "b", 40.0, 5, counts))
    assert counted["inferences_per_episode"] == 7.0 and counted["inferences_per_step"] == 0.14


@pytest.mark.slow
def test_harness_end_to_end_on_a_micro_budget(tmp_path):
    """Record, train (lerobot-train), evaluate two checkpoints (lerobot-eval), and report: Mantis on FetchReach."""
    output = tmp_path / "bench"
    argv = [
        "--budget=smoke",
        "--suites=main",
        "--policies=mantis",
        "--fetch-tasks=FetchReach-v4",
        "--episodes=1",
        "--steps=2",
        "--batch-size=2",
        "--eval-episodes=1",
        "--final-eval-episodes=2",
        f"--output={output}",
    ]
    assert cli.main(argv) == 0
    (result_path,) = (output / "cells" / "main").glob("*.json")
    result = json.loads(result_path.read_text())
    assert [p["step"] for p in result["convergence"]] == [1, 2] and result["n_episodes"] == 1
    markdown = (output / "results.md").read_text()
    assert "| FetchReach-v4 |" in markdown and "do nothing (zero actions)" in markdown
    assert (output / "plots" / "convergence.png").exists()
    # The final checkpoint's action error on held-out expert episodes: every frame of the 5 episodes (50 steps each).
    (error_path,) = (output / "action_error").glob("*.json")
    error = json.loads(error_path.read_text())
    assert error["policy"] == "mantis" and error["frames"] == tasks.HELD_OUT_EPISODES * 50
    assert 0.0 < error["action_mse"] < 4.0  # actions live in [-1, 1]
    assert error["select_action_ms"] > 0.0 and error["torch_threads"] >= 1
    harness = Harness(output, dataclasses.replace(SMOKE, steps=2))
    checkpoint = harness.checkpoint(Run("mantis", "FetchReach-v4", 0), 2)
    again = measures.held_out_action_error(checkpoint, output / "datasets" / "FetchReach-v4-heldout")
    assert again["action_mse"] == error["action_mse"]  # a fixed noise seed: the diffusion head repeats itself
    assert f"| FetchReach-v4 | Mantis-tiny | vanilla | {error['action_mse']:.4f} | 1 |" in markdown
    constant = json.loads((output / "baselines" / "constant_actions-FetchReach-v4.json").read_text())
    assert 0.0 < constant["training_mean_action_mse"] and 0.0 < constant["zero_action_mse"] <= 1.0
    assert (
        f"| FetchReach-v4 | *always zero* | reference | {constant['zero_action_mse']:.4f} | – |" in markdown
    )
    (final_path,) = (output / "final" / "cells").glob("*.json")
    final = json.loads(final_path.read_text())
    assert final["n_episodes"] == 2 and final["step"] == 2
    assert "on 2 evaluation scenes (seeds 1000-1001)" in markdown
    assert cli.main(argv) == 0  # resumed: the finished cell is read back, not recomputed
    assert json.loads(result_path.read_text()) == result


def test_language_supervised_runs_learn_from_the_tasks_own_scene_qa(tmp_path, monkeypatch):
    monkeypatch.setattr(tasks, "SCENE_QA_SCENES", 2)
    out = no_bin_harness(tmp_path)
    out.language_data = tmp_path / "given"
    zones = Run("mantis", "FetchPickPlaceZones-v0", 0, "language")
    root = out.language_data_for(zones)
    assert root == out.dataset_root(zones.task).with_name("FetchPickPlaceZones-v0-scene_qa")
    items = json.loads((root / "json_files" / "scene_qa.json").read_text())
    assert {item["scene"] for item in items} == {0, 1} and "zone_side" in {item["kind"] for item in items}
    assert out.language_data_for(zones) == root  # generated once
    # Single-object tasks (the instructions suite) read --language-data; unsupervised runs read nothing new.
    assert out.language_data_for(Run("mantis", "FetchPush-v4", 0, "language")) == tmp_path / "given"
    args = plan.train_args("mantis", "benchmark", "language", tmp_path, tmp_path / "t", SMOKE, 0, root)
    assert f"--policy.language_data_path={root}" in args


@pytest.mark.slow
def test_an_interrupted_recording_is_recorded_again(tmp_path):
    out = Harness(tmp_path / "bench", dataclasses.replace(SMOKE, episodes=1))
    partial = out.dataset_root("FetchReach-v4")
    partial.mkdir(parents=True)  # what a recording cut off before its summary leaves behind
    (partial / "stale").write_text("")
    assert "reused" not in out.ensure_dataset("FetchReach-v4")
    assert not (partial / "stale").exists() and (partial / "meta" / "info.json").exists()
    assert out.ensure_dataset("FetchReach-v4")["reused"]


@pytest.mark.slow
def test_an_interrupted_training_resumes_from_its_last_checkpoint(tmp_path):
    """lerobot-train killed after its first checkpoint: the harness resumes it (sample-exact) instead of starting
    over, and its summary says from which step."""
    import subprocess
    import time

    budget = dataclasses.replace(SMOKE, steps=12, batch_size=2, episodes=1, convergence_points=6)
    out = Harness(tmp_path / "bench", budget)
    run = Run("act", "FetchReach-v4", 0)
    out.ensure_dataset(run.task)
    train_dir = out.run_dir(run) / "train"
    args = plan.train_args("act", "benchmark", "vanilla", out.dataset_root(run.task), train_dir, budget, 0)
    last = out.checkpoints_dir(run) / "last"
    out.run_dir(run).mkdir(parents=True)
    log = (out.run_dir(run) / "train.log").open("w")  # where the harness's own first segment logs
    process = subprocess.Popen(
        [str(out.bin_dir / "lerobot-train"), *args], stdout=log, stderr=subprocess.STDOUT
    )
    try:
        while not last.exists() and process.poll() is None:
            time.sleep(0.2)
    finally:
        process.kill()
        process.wait()
        log.close()
    first = int(last.resolve().name)
    assert first < budget.steps, "the training ended before it could be interrupted"
    summary = out.train(run)
    assert summary["resumed_from_step"] == first
    assert out.checkpoint_steps(run)[-1] == budget.steps
    assert (out.run_dir(run) / f"train-resumed{first:06d}.log").exists()
    assert not list(out.checkpoints_dir(run).glob("*/training_state"))
    assert summary["loss_curve"][-1]["step"] == budget.steps


def _entry(suite, policy, variant, success, steps=2000, seed=0, instruction_set="id", **extra):
    """One summary.json cell entry."""
    return {
        "suite": suite,
        "task": extra.pop("task", "FetchPickAndPlace-v4"),
        "policy": policy,
        "variant": variant,
        "instruction_set": instruction_set,
        "seed": seed,
        "steps": steps,
        "success": success,
        "queries_per_episode": extra.pop("queries", None),
        "wrong_object": extra.pop("wrong_object", None),
    }


def test_targets_are_judged_from_the_summary():
    from bench.targets import judge_targets

    zones, push_multi = "FetchPickPlaceZones-v0", "FetchPushMulti-v0"
    cells = [
        _entry("main", "act", "state", 0.5, steps=1000),
        _entry("main", "act", "state", 0.8),
        _entry("main", "mantis_tiny", "state", 0.9),
        _entry("main", "mantis_tiny", "pixels", 0.1),
        *[_entry("ablation", "mantis_tiny", "vanilla", s, seed=i) for i, s in enumerate((0.3, 0.2, 0.25))],
        *[_entry("ablation", "mantis_tiny", "flawed_dvf", s, seed=i) for i, s in enumerate((0.1, 0.2, 0.15))],
        *[_entry("ablation", "mantis_tiny", "no_dvf", s, seed=i) for i in range(2) for s in (0.1,)],
        _entry("inference", "mantis_tiny", "temporal_ensemble", 0.9, queries=50.0),
        _entry("inference", "mantis_tiny", "adaptive", 0.85, queries=20.0),
        _entry("language", "mantis_tiny", "language_supervised", 0.8, task=zones),
        _entry(
            "language", "mantis_tiny", "language_supervised", 0.3, task=zones, instruction_set="paraphrase"
        ),
        _entry("language", "act", "state", 0.2, task=zones, wrong_object=0.4),
        _entry("language", "diffusion", "state", 0.0, task=zones, wrong_object=0.0),
        _entry("language", "act", "state", 0.0, task=push_multi, wrong_object=0.2),
        _entry("language", "act", "state", 0.3, task="FetchReachMulti-v0", wrong_object=0.6),
    ]
    budget = {
        "fetch_tasks": ["FetchPickAndPlace-v4"],
        "focus_task": "FetchPickAndPlace-v4",
        "ablation_seeds": [0, 1, 2],
        "language_tasks": [zones, push_multi, "FetchReachMulti-v0"],
    }
    verdicts = {v["target"]: v for v in judge_targets({"budget": budget, "cells": cells})}
    state = verdicts["FetchPickAndPlace-v4: Mantis-tiny (state) ≥ ACT + 5"]
    assert (state["status"], state["gap"]) == (
        "met",
        "+5.0 points",
    )  # 90 vs 80 at the final step, not 50 at 1000
    pixels = verdicts["FetchPickAndPlace-v4: Mantis-tiny (pixels) ≥ ACT"]
    assert (pixels["status"], pixels["gap"]) == ("not met", "-70.0 points")
    ablation = next(v for t, v in verdicts.items() if "ablation" in t)
    assert ablation["status"] == "not measured" and "no_dvf has 2 of 3 seeds" in ablation["measured"]
    ate = next(v for t, v in verdicts.items() if "ATE" in t)
    assert ate["status"] == "met" and "(40.0 %)" in ate["measured"]
    assert verdicts[f"{zones}: Mantis ≥ 80 % on `id`"]["status"] == "met"
    paraphrase = verdicts[f"{zones}: Mantis ≥ 70 % on `paraphrase`"]
    assert (paraphrase["status"], paraphrase["gap"]) == ("not met", "-40.0 points")
    assert verdicts[f"{zones}: Mantis ≥ 50 % on `reasoning`"]["status"] == "not measured"
    act = verdicts[f"{zones}: act moves the wrong block at chance (66.7 % of its attempts)"]
    assert act["status"] == "met" and "66.7 % wrong" in act["measured"]  # 40 wrong of 60 attempts
    diffusion = verdicts[f"{zones}: diffusion moves the wrong block at chance (66.7 % of its attempts)"]
    assert diffusion["status"] == "not met" and diffusion["measured"] == "no block moved in any episode"
    knocks = verdicts[f"{push_multi}: act moves the wrong block at chance (66.7 % of its attempts)"]
    # 100 % wrong of 20: with no placement the share says nothing about a choice among blocks.
    assert knocks["status"] == "not met" and knocks["gap"].startswith("it placed no block")
    reach = verdicts["FetchReachMulti-v0: act reaches the wrong target at chance (66.7 % of its attempts)"]
    assert reach["status"] == "met" and "66.7 % wrong" in reach["measured"]  # 60 wrong of 90 attempts


def test_the_ablation_verdict_carries_the_variants_held_out_action_error():
    from bench.targets import ablation_target

    cells = [
        _entry("ablation", "mantis_tiny", variant, success, seed=seed)
        for variant, success in (("vanilla", 0.3), ("flawed_dvf", 0.2), ("no_dvf", 0.2))
        for seed in range(3)
    ]

    def error_row(variant, mse, seeds=3, use_state=False):
        return {
            "task": "FetchPickAndPlace-v4",
            "policy": "mantis_tiny",
            "variant": variant,
            "use_state": use_state,
            "action_mse": mse,
            "std": 0.001,
            "seeds": seeds,
        }

    errors = [error_row("vanilla", 0.05), error_row("flawed_dvf", 0.09), error_row("no_dvf", 0.07)]
    errors.append(
        error_row("vanilla", 0.001, seeds=1, use_state=True)
    )  # the +state main run: not an ablation row
    verdict = ablation_target(cells, "FetchPickAndPlace-v4", [0, 1, 2], errors)
    assert verdict["status"] == "met"  # the order holds on success ...
    assert "vanilla 0.0500 ± 0.0010, flawed_dvf 0.0900 ± 0.0010, no_dvf 0.0700" in verdict["measured"]
    assert "(does not keep the order)" in verdict["measured"]  # ... the finer signal says flawed < none
    errors[2] = error_row("no_dvf", 0.07, seeds=2)
    assert "action MSE" not in ablation_target(cells, "FetchPickAndPlace-v4", [0, 1, 2], errors)["measured"]
    at_floor = [c | {"success": 0.067, "floor": 0.067} for c in cells]
    tie = ablation_target(at_floor, "FetchPickAndPlace-v4", [0, 1, 2], errors)
    assert (tie["status"], tie["gap"]) == ("not met", "every variant at the do-nothing floor (6.7 %)")
    # One seed one scene (of 30) above the floor: the means keep the order, but nothing was learned.
    one_scene = [c | {"n_episodes": 30} for c in at_floor]
    one_scene[0]["success"] = 0.1
    lead = ablation_target(one_scene, "FetchPickAndPlace-v4", [0, 1, 2], errors)
    assert (lead["status"], lead["gap"]) == (
        "not met",
        "every variant within one scene of the do-nothing floor (6.7 %)",
    )
    clear = [c | {"success": 0.2} if c["variant"] == "vanilla" else c for c in one_scene]
    assert ablation_target(clear, "FetchPickAndPlace-v4", [0, 1, 2], errors)["status"] == "met"
