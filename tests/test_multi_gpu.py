"""Multi-process training: the declared FSDP wrap units, and a 2-process `accelerate launch` of lerobot-train on
CPU (gloo), the same launch path as the multi-GPU command in the README."""

import socket

import pytest
import torch
from policy_fixtures import tiny_config
from train_runs import BIN, run, tiny_dataset, train_args

from lerobot_mantis.modeling_mantis import MantisPolicy


def test_fsdp_wrap_units_are_the_repeated_blocks_of_every_component():
    torch.manual_seed(0)
    policy = MantisPolicy(tiny_config())
    names = set(MantisPolicy._fsdp_wrap_modules)
    units = {name: module for name, module in policy.named_modules() if type(module).__name__ in names}
    assert {type(m).__name__ for m in units.values()} == names  # every declared class exists in the model
    stacks = {
        "backbone decoder": policy.backbone.vlm.model.language_model.layers,
        "ViT": policy.backbone.vlm.model.visual.blocks,
        "connector": policy.dvf_head.connector.encoder.layers,
        "Sana": policy.dvf_head.transformer.transformer_blocks,
        "DiT action head": policy.action_head.blocks,
    }
    for stack, layers in stacks.items():
        assert all(type(layer).__name__ in names for layer in layers), stack
    # Units are disjoint (none inside another), and together they hold most of the parameters.
    for name in units:
        assert not any(name != other and name.startswith(other + ".") for other in units), name
    wrapped = sum(p.numel() for m in units.values() for p in m.parameters())
    assert wrapped / sum(p.numel() for p in policy.parameters()) > 0.6
    assert {"select_action", "predict_action_chunk"} <= set(MantisPolicy._fsdp_forward_methods)


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.mark.slow
def test_two_process_gloo_run_of_lerobot_train(tmp_path):
    dataset = tiny_dataset(tmp_path / "reach")
    output = tmp_path / "train"
    launch = [str(BIN / "accelerate"), "launch", "--multi_gpu", "--num_processes=2", "--num_machines=1"]
    launch += ["--mixed_precision=no", "--dynamo_backend=no", f"--main_process_port={_free_port()}"]
    log = run(
        [*launch, str(BIN / "lerobot-train"), *train_args(dataset, output, steps=3), "--policy.device=cpu"],
        timeout=600,
        OMP_NUM_THREADS="1",
        MUJOCO_GL="egl",
    )
    assert "Effective batch size: 2 x 2 = 4" in log  # two processes, each with its own batch of 2
    assert all(f"step:{step} " in log for step in (1, 2, 3))
    checkpoint = output / "checkpoints" / "last" / "pretrained_model"
    policy = MantisPolicy.from_pretrained(checkpoint)
    assert all(torch.isfinite(p).all() for p in policy.parameters())
