# Two entry points: `make demo` (record → train → evaluate on the embedded default) and `make test`.
# Both create .venv with a Python 3.12 interpreter when missing and install the project in editable mode.
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl
export HF_HUB_OFFLINE ?= 1

.PHONY: demo test test-fast lint clean-outputs pretrained-vlm

$(STAMP): pyproject.toml
	@test -x $(PY) || "$$(scripts/find_python312.sh)" -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[dev]"
	@touch $@

demo: $(STAMP)
	$(PY) examples/demo.py

test: $(STAMP)
	$(PY) -m pytest -q

test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow"

lint: $(STAMP)
	$(VENV)/bin/ruff check src tests benchmarks examples

# Rebuilds the shipped tiny backbone from its seeds: the grounding set (seeds 0-949) and the pretraining, on one
# thread so that the result is the same bit for bit (about 25 min of scenes and 50 min of training on one core).
SHIPPED_VLM := src/lerobot_mantis/pretrained/fetch-qwen2_5_vl-tiny
pretrained-vlm: $(STAMP)
	rm -rf data/grounding $(SHIPPED_VLM)
	OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 $(PY) -m lerobot_mantis.tools.pretrain_vlm --data data/grounding --output $(SHIPPED_VLM)

clean-outputs:
	rm -rf outputs
