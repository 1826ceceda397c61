"""Benchmark harness: Mantis-tiny against LeRobot's ACT and Diffusion Policy on Fetch and Meta-World.

    python benchmarks/harness.py --help     # the suites, the budgets and every option

The parts live in benchmarks/bench/ (the command line: bench/cli.py).
"""

import sys

from bench.cli import main

if __name__ == "__main__":
    sys.exit(main())
