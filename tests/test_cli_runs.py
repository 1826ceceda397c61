"""run_logged: the environment a CLI runs in, its log, and a failing exit."""

import sys

import pytest

from lerobot_mantis.tools.training_runs import EVALUATION_ENV, run_logged

PRINT_ENV = "import os; print(os.environ['HF_HUB_OFFLINE'], os.environ['MALLOC_MMAP_THRESHOLD_'])"


def test_the_cli_sees_the_offline_hub_and_the_extra_environment(tmp_path):
    log = tmp_path / "run.log"
    cpu_s = run_logged([sys.executable, "-c", PRINT_ENV], log, echo=False, env=EVALUATION_ENV)
    assert log.read_text().splitlines()[-1] == f"1 {EVALUATION_ENV['MALLOC_MMAP_THRESHOLD_']}"
    assert cpu_s > 0


def test_a_failing_cli_raises_and_names_its_log(tmp_path):
    log = tmp_path / "run.log"
    with pytest.raises(RuntimeError, match="exit code 3; see .*run.log"):
        run_logged([sys.executable, "-c", "print('partial output'); raise SystemExit(3)"], log, echo=False)
    assert "partial output" in log.read_text()
