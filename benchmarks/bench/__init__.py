"""The benchmark harness's parts; `benchmarks/harness.py` is its command line (see `bench.cli`).

tasks (Fetch / Meta-World) <- plan (budgets, cells, CLI arguments) <- store (output folder, JSON, locks)
<- commands (the CLIs) and measures <- runner (Harness); results <- tables, plots; cli uses them all.
"""
