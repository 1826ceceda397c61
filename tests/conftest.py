"""Test-wide environment: offline hub, headless MuJoCo, one torch thread."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ["HF_HUB_OFFLINE"] = "1"
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

import torch  # noqa: E402

# The test models are tiny: on 2 cores that other processes may share, OpenMP's 2-thread barriers cost far more
# than they save (10-50x slower steps under load), while one thread stays steady.
torch.set_num_threads(1)
