"""Training stages: what trains in each stage, row-level embedding freezing under AdamW, stage 1, chaining."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from lerobot.utils.constants import ACTION
from policy_fixtures import FRONT, PRESETS, SPREADS, tiny_config, train_batch

from lerobot_mantis.configuration_mantis import MantisConfig
from lerobot_mantis.model.backbone import MetaQueryTokens
from lerobot_mantis.modeling_mantis import MantisPolicy
from lerobot_mantis.training.optimizer import DECAYED_ROWS_KEY

pytest_plugins = ("language_fixtures",)  # conversation_data, scene_qa_data
LEROBOT_TRAIN = str(Path(sys.executable).parent / "lerobot-train")
EMBEDDING = "backbone.vlm.model.language_model.embed_tokens.weight"
DVF = ("dvf_head.connector.", "dvf_head.transformer.")
# The recipe (paper §3.3 and the official configs): module prefixes that train, and embedding row blocks that move.
TRAINS = {
    "stage1": DVF,
    "stage2": (*DVF, "action_head."),
    "stage3": (*DVF, "action_head.", "backbone.vlm.model.language_model."),
    "finetune": (*DVF, "action_head.", "backbone.vlm.model.language_model."),
}
ROWS = {
    "stage1": {"latent", "gap"},
    "stage2": {"latent", "action"},
    "stage3": {"text", "latent", "action"},
    "finetune": {"latent", "action"},
}


def stage_policy(stage: str, language_data=None, **overrides) -> MantisPolicy:
    """The tiny preset in `stage`, with the paper's frozen ViT unless `overrides` say otherwise."""
    torch.manual_seed(0)
    language = {"language_data_path": str(language_data)} if stage == "stage3" else {}
    overrides = {"train_vision_tower": False, **overrides}
    return MantisPolicy(tiny_config(training_stage=stage, **language, **overrides))


def row_blocks(policy: MantisPolicy) -> dict[str, torch.Tensor]:
    """Masks of the embedding rows of each block, from the tokenizer's ids of the Mantis token names."""
    config = policy.config
    tokens = MetaQueryTokens(
        config.num_latent_queries, config.num_gap_queries, config.max_gap, config.num_action_queries
    )
    ids = policy.backbone.processor.tokenizer.convert_tokens_to_ids
    gaps = [t for g in range(1, config.max_gap + 1) for t in tokens.gap(g)]
    names = {
        "latent": ["<begin_of_img>", "<end_of_img>", *tokens.latent],
        "gap": ["<begin_of_gap>", "<end_of_gap>", *gaps],
        "action": ["<begin_of_act>", "<end_of_act>", *tokens.action],
    }
    rows = config.base_vocab_size + len(tokens.all_tokens)
    blocks = {"text": torch.arange(rows) < config.base_vocab_size}
    for name, block in names.items():
        blocks[name] = torch.zeros(rows, dtype=torch.bool)
        blocks[name][ids(block)] = True
    return blocks


@pytest.mark.parametrize("stage", list(TRAINS))
def test_stage_trains_exactly_its_parameters_and_rows(stage, conversation_data):
    policy = stage_policy(stage, conversation_data)
    parameters = dict(policy.named_parameters())
    intended = {n for n in parameters if n == EMBEDDING or n.startswith(TRAINS[stage])}
    assert {n for n, p in parameters.items() if p.requires_grad} == intended

    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    assert optimizer.defaults["weight_decay"] == 0.1
    in_optimizer = [id(p) for group in optimizer.param_groups for p in group["params"]]
    assert sorted(in_optimizer) == sorted(id(parameters[n]) for n in intended)  # frozen ones stay out

    blocks = row_blocks(policy)
    trainable_rows = torch.stack([blocks[b] for b in ROWS[stage]]).any(0)
    before = {n: p.detach().clone() for n, p in parameters.items()}
    got_gradient, rows_with_gradient = set(), torch.zeros_like(trainable_rows)
    for step in range(3):
        loss, _ = policy.forward(train_batch(policy.config, seed=step))
        optimizer.zero_grad()
        loss.backward()
        got_gradient |= {n for n, p in parameters.items() if p.grad is not None}
        rows_with_gradient |= parameters[EMBEDDING].grad.abs().sum(1) > 0
        optimizer.step()

    assert got_gradient == intended
    assert not rows_with_gradient[~trainable_rows].any()
    for block in ROWS[stage]:
        assert rows_with_gradient[blocks[block]].any(), block
    for name, value in before.items():
        if name not in intended:
            assert torch.equal(parameters[name], value), name
    embedding = parameters[EMBEDDING].detach()
    assert torch.equal(embedding[~trainable_rows], before[EMBEDDING][~trainable_rows])
    assert not torch.equal(embedding[trainable_rows], before[EMBEDDING][trainable_rows])


@pytest.mark.parametrize("stage", list(TRAINS))
def test_train_vision_tower_adds_the_vit_and_merger_to_every_stage(stage, conversation_data):
    policy = stage_policy(stage, conversation_data, train_vision_tower=True)
    trainable = {n for n, p in policy.named_parameters() if p.requires_grad}
    vision = {n for n, _ in policy.named_parameters() if n.startswith("backbone.vlm.model.visual.")}
    assert vision and vision <= trainable
    frozen_default = stage_policy(stage, conversation_data)
    assert trainable - vision == {n for n, p in frozen_default.named_parameters() if p.requires_grad}


def test_biases_and_norm_gains_get_no_weight_decay():
    policy = stage_policy("finetune")
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    vectors = matrices = 0
    for group in optimizer.param_groups:
        if DECAYED_ROWS_KEY in group:  # the row-masked embedding decays its own way (next test)
            continue
        for param in group["params"]:
            assert (group["weight_decay"] == 0.0) == (param.ndim < 2), param.shape
            vectors, matrices = vectors + (param.ndim < 2), matrices + (param.ndim >= 2)
    assert vectors and matrices


def test_trainable_rows_decay_like_adamw_and_frozen_rows_do_not():
    policy = stage_policy("stage2")
    embedding = policy.backbone.vlm.get_input_embeddings().weight
    preset = policy.config.get_optimizer_preset()
    optimizer = preset.build(policy.get_optim_params())
    initial = embedding.detach().clone()
    # The official recipe: the whole matrix decays in AdamW, only its gradient is masked.
    naive = initial.clone().requires_grad_(True)
    naive_optimizer = torch.optim.AdamW(
        [naive], lr=preset.lr, betas=preset.betas, eps=preset.eps, weight_decay=preset.weight_decay
    )
    frozen = ~torch.stack([row_blocks(policy)[b] for b in ROWS["stage2"]]).any(0)
    for step in range(2):
        loss, _ = policy.forward(train_batch(policy.config, seed=step))
        optimizer.zero_grad()
        loss.backward()
        naive.grad = embedding.grad.clone()
        optimizer.step()
        naive_optimizer.step()
    assert torch.equal(embedding[~frozen], naive[~frozen])  # trainable rows: exactly AdamW with weight decay
    assert torch.equal(embedding[frozen], initial[frozen])
    assert not torch.equal(naive[frozen], initial[frozen])  # what the official code does to frozen rows


def test_stage1_ignores_actions_and_predicts_the_frame_of_each_samples_gap():
    policy = stage_policy("stage1", camera_dropout=0.0)
    config = policy.config
    assert config.observation_delta_indices == [0, 1, 2, 3, 4, 5, 6]
    batch = train_batch(config, batch_size=4)
    _, frames, channels, height, width = batch[FRONT].shape
    # Frame t is a constant image of value t / 10, so the DVF target tells which frame was used.
    values = torch.arange(frames, dtype=torch.float32) / 10
    batch[FRONT] = values.view(1, frames, 1, 1, 1).expand(4, frames, channels, height, width).clone()
    batch[f"{FRONT}_is_pad"][0, 3:] = True  # sample 0: only gaps 1 and 2 have a real future frame

    tokens = MetaQueryTokens(
        config.num_latent_queries, config.num_gap_queries, config.max_gap, config.num_action_queries
    )
    ids = policy.backbone.processor.tokenizer.convert_tokens_to_ids
    gap_of_token = {ids(t): g for g in range(1, config.max_gap + 1) for t in tokens.gap(g)}
    seen = {}
    policy.backbone.register_forward_pre_hook(lambda _, args: seen.update(ids=args[0]["input_ids"]))
    policy.dvf_head.vae.encoder.register_forward_pre_hook(lambda _, args: seen.update(target=args[0]))

    gaps_drawn = set()
    for seed in range(3):
        torch.manual_seed(seed)
        loss, parts = policy.forward(batch)
        assert set(parts) == {"loss_dvf", *SPREADS} and torch.isfinite(loss)
        prompt_gaps = [{gap_of_token[i] for i in row.tolist() if i in gap_of_token} for row in seen["ids"]]
        assert all(len(g) == 1 for g in prompt_gaps)
        prompt_gaps = [g.pop() for g in prompt_gaps]
        target_frames = ((seen["target"].mean((1, 2, 3)) + 1) / 2 * 10).round().long().tolist()
        assert target_frames == prompt_gaps  # delta indices [0, 1..6]: frame index == gap
        assert prompt_gaps[0] in (1, 2)
        gaps_drawn |= set(prompt_gaps)

        garbage = {k: v for k, v in batch.items() if not k.startswith(ACTION)}
        torch.manual_seed(seed)
        assert torch.equal(policy.forward(garbage)[0], loss)  # no actions at all
        garbage[ACTION] = torch.full_like(batch[ACTION], float("nan"))
        torch.manual_seed(seed)
        assert torch.equal(policy.forward(garbage)[0], loss)
    assert len(gaps_drawn) > 2


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"training_stage": "stage4"}, "training_stage must be one of"),
        ({"training_stage": "stage1", "use_dvf": False}, "needs --policy.use_dvf=true"),
        ({"stage1_gaps": [0, 2]}, "stage1_gaps must be distinct gaps in 1..max_gap"),
        ({"training_stage": "stage3"}, "needs conversations: set --policy.language_data_path"),
        ({"training_stage": "stage2", "language_loss_weight": 0.1}, "keeps the backbone frozen"),
        ({"language_loss_weight": -1.0}, "language_loss_weight must be >= 0"),
        ({"language_batch_size": 0}, "language_batch_size must be >= 1"),
    ],
)
def test_bad_stage_settings_are_named(overrides, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        MantisConfig(**overrides)


def test_beta_defaults_per_stage_and_can_be_set():
    assert (
        MantisConfig(training_stage="stage3", language_data_path="x").language_loss_weight_in_effect == 0.005
    )
    assert MantisConfig().language_loss_weight_in_effect == 0.0
    assert (
        MantisConfig(language_loss_weight=0.1, language_data_path="x").language_loss_weight_in_effect == 0.1
    )


def test_stages_chain_through_checkpoints(tmp_path, conversation_data):
    stage1 = stage_policy("stage1")
    stage1.save_pretrained(tmp_path)
    saved = json.loads((tmp_path / "config.json").read_text())
    assert saved["training_stage"] == "stage1" and saved["language_loss_weight"] is None

    # What lerobot-train does with --policy.path=<ckpt> --policy.training_stage=stage3 ...
    config = MantisConfig.from_pretrained(
        tmp_path, cli_overrides=["--training_stage=stage3", f"--language_data_path={conversation_data}"]
    )
    assert config.language_loss_weight_in_effect == 0.005 and config.observation_delta_indices == [
        0,
        config.gap,
    ]
    stage3 = MantisPolicy.from_pretrained(tmp_path, config=config)
    rows = config.base_vocab_size + 39
    assert stage3.backbone.vlm.get_input_embeddings().weight.shape[0] == rows
    for (name, old), new in zip(stage1.state_dict().items(), stage3.state_dict().values(), strict=True):
        assert torch.equal(old, new), name
    assert all(p.requires_grad for p in stage3.backbone.vlm.model.language_model.parameters())


@pytest.mark.slow
def test_lerobot_train_runs_the_three_stages_in_a_chain(tmp_path, scene_qa_data):
    """Stage 1 -> 2 -> 3 with real lerobot-train on recorded Fetch data, each from the previous checkpoint."""
    from lerobot_mantis.datagen.record import record_dataset

    dataset = tmp_path / "fetch"
    record_dataset("FetchPush-v4", episodes=2, root=dataset, progress=False)
    common = [
        f"--dataset.repo_id=local/{dataset.name}",
        f"--dataset.root={dataset}",
        "--batch_size=2",
        "--num_workers=0",
        "--log_freq=1",
        "--wandb.enable=false",
    ]
    stages = {
        "stage1": [f"--policy=include {PRESETS / 'mantis_tiny.json'}", "--policy.training_stage=stage1"],
        "stage2": ["--policy.training_stage=stage2"],
        "stage3": ["--policy.training_stage=stage3", f"--policy.language_data_path={scene_qa_data}"],
    }
    expected = {"stage1": {"loss_dvf"}, "stage2": {"loss_dvf", "loss_action"}}
    expected["stage3"] = expected["stage2"] | {"loss_lang"}
    previous = None
    for stage, arguments in stages.items():
        output = tmp_path / stage
        if previous is not None:
            arguments = [f"--policy.path={previous}/checkpoints/last/pretrained_model", *arguments]
        steps = 3 if stage == "stage3" else 2
        command = [
            LEROBOT_TRAIN,
            *arguments,
            *common,
            f"--steps={steps}",
            f"--save_freq={steps}",
            f"--output_dir={output}",
        ]
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        run = subprocess.run(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        assert run.returncode == 0, run.stdout[-3000:]
        logged = [
            set(re.findall(r"(loss_\w+):", line)) for line in run.stdout.splitlines() if " step:" in line
        ]
        assert len(logged) == steps and all(parts == expected[stage] for parts in logged), logged
        previous = output
