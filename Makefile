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

# Builds the tiny backbone from its seeds: the two grounding sets (reset seeds 0-949) and the pretraining, on two
# threads (float sums depend on the thread count, so a rebuild is bit-identical at the same count; about 40 min of
# scenes on one core, then 76 min of training and 6 min of held-out evaluation on two).
SHIPPED_VLM := src/lerobot_mantis/pretrained/fetch-qwen2_5_vl-tiny
pretrained-vlm: $(STAMP)
	rm -rf data/grounding data/grounding_multi $(SHIPPED_VLM)
	$(PY) -m lerobot_mantis.datagen.grounding_qa --root data/grounding
	$(PY) -m lerobot_mantis.datagen.grounding_qa --root data/grounding_multi --train-seeds 450 \
	  --tasks FetchReachMulti-v0 FetchPickPlaceZones-v0 FetchPushMulti-v0
	OMP_NUM_THREADS=2 MKL_NUM_THREADS=2 $(PY) -m lerobot_mantis.tools.pretrain_vlm \
	  --data data/grounding data/grounding_multi --output $(SHIPPED_VLM) --steps 6000 --curve-every 1000

clean-outputs:
	rm -rf outputs
