#!/usr/bin/env bash
# GPU check of the paper-scale path: the base preset (configs/policy/mantis_base.json) at full depth, i.e.
# Qwen2.5-VL-3B + Sana 600M + DC-AE f32c32 + DiT-L, on random weights with the offline tokenizer (no download), in
# bfloat16 on one CUDA GPU. It runs three lerobot-train steps at batch 8 through lerobot's own update_policy (the
# first one warms up), then select_action in each inference mode on one observation, and prints the step times,
# lerobot-train's peak GPU memory figure, each part's forward time and memory, the select_action latencies, and the
# full-depth memory estimate of docs/training.md next to the measured peak.
#
# NOT RUN ON A GPU YET: it has only run at reduced depth on a CPU (tests/test_base_preset_real_width.py and
# benchmarks/base_preset_real_width.py); no GPU was available when it was written. docs/training.md estimates this run at
# about 59 GB, so an 80 GB GPU should hold it; the estimate's formula is printed next to the measured peak. It builds
# the 5.8 B parameters on the CPU first, as lerobot-train does (about 16 GB of host memory). Arguments are passed on to
# benchmarks/base_preset_real_width.py, e.g. --batch-size 4.
#
#   scripts/gpu_check.sh [--batch-size 8] [--steps 3] [--rounds 5]
set -euo pipefail
cd "$(dirname "$0")/.."
export HF_HUB_OFFLINE=1
exec "${PYTHON:-.venv/bin/python}" benchmarks/base_preset_real_width.py --device cuda --depth full \
  --dtype bfloat16 --batch-size 8 --steps 3 --rounds 5 "$@"
