"""Publishing: the Mantis model card, `mantis-push` to a hub stand-in and to a local folder, and lerobot-train's
end-of-training push (weights, config, both processors and the card) checked on the stand-in's side."""

import json
import shutil
import sys
from pathlib import PureWindowsPath

import pytest
import torch
from hub_standin import TOKEN, HubStandIn
from lerobot.configs.default import DatasetConfig
from lerobot.configs.train import TrainPipelineConfig
from lerobot.policies.factory import make_pre_post_processors
from lerobot.utils.constants import ACTION
from policy_fixtures import tiny_config
from train_runs import BIN, DATASET_REPO_ID, run, tiny_dataset, train_args

from lerobot_mantis.modeling_mantis import MantisPolicy
from lerobot_mantis.tools.push import publish

PUBLISHED = {
    "README.md",
    "config.json",
    "model.safetensors",
    "policy_preprocessor.json",
    "policy_preprocessor_step_3_normalizer_processor.safetensors",
    "policy_postprocessor.json",
    "policy_postprocessor_step_0_unnormalizer_processor.safetensors",
}


@pytest.fixture(scope="module")
def policy() -> MantisPolicy:
    torch.manual_seed(0)
    return MantisPolicy(tiny_config(repo_id="standin-user/mantis-tiny"))


@pytest.fixture(scope="module")
def pretrained(policy, tmp_path_factory):
    """A pretrained_model folder as lerobot-train writes it (weights, config, processors, train config)."""
    folder = tmp_path_factory.mktemp("ckpt") / "pretrained_model"
    policy.save_pretrained(folder)
    stats = {ACTION: {"min": -torch.ones(4), "max": torch.ones(4)}}
    for processor in make_pre_post_processors(policy.config, dataset_stats=stats):
        processor.save_pretrained(folder)
    train = {"dataset": {"repo_id": "local/reach"}, "env": {"type": "fetch"}, "steps": 800, "batch_size": 8}
    (folder / "train_config.json").write_text(json.dumps(train))
    return folder


def absolute_paths(value) -> list[str]:
    """The strings in JSON data that are absolute local paths."""
    if isinstance(value, dict):
        return [path for item in value.values() for path in absolute_paths(item)]
    if isinstance(value, list):
        return [path for item in value for path in absolute_paths(item)]
    if isinstance(value, str) and (value.startswith(("/", "~")) or PureWindowsPath(value).is_absolute()):
        return [value]
    return []


def hub_client_env(hub: HubStandIn, tmp_path) -> dict:
    """Environment variables that point a huggingface_hub client at the stand-in, online, with a fresh cache."""
    return {
        "HF_ENDPOINT": hub.endpoint,
        "HF_TOKEN": TOKEN,
        "HF_HUB_OFFLINE": "0",
        "HF_HOME": str(tmp_path / "hf_home"),
        "HF_HUB_DISABLE_TELEMETRY": "1",
    }


def _million(module) -> str:
    return f"{sum(p.numel() for p in module.parameters()) / 1e6:.1f} M"


def test_model_card_has_architecture_stage_dataset_metrics_and_evaluation(policy):
    cfg = TrainPipelineConfig(dataset=DatasetConfig(repo_id="local/reach"), policy=policy.config, steps=123)
    card = policy.generate_model_card(
        "local/reach", "mantis", None, ["fetch"], cfg=cfg, metrics={"success rate (%)": 40.0}
    )
    text = str(card)
    assert card.data.library_name == "lerobot" and card.data.datasets == ["local/reach"]
    assert {"mantis", "lerobot", "robotics", "fetch"} <= set(card.data.tags)
    dvf = policy.dvf_head
    dvf_params = sum(p.numel() for m in (dvf.connector, dvf.transformer) for p in m.parameters())
    assert f"| backbone (Qwen2.5-VL) | {_million(policy.backbone.vlm)} |" in text
    assert f"| DVF head (connector + Sana) | {dvf_params / 1e6:.1f} M |" in text
    assert f"| action head (DiT) | {_million(policy.action_head)} |" in text
    assert f"| VAE (DC-AE, frozen) | {_million(dvf.vae)} |" in text
    assert "`finetune`: trains DVF head, action head, LLM" in text and "0.1·L_DVF + 1.0·L_action" in text
    assert "Repository: `local/reach`" in text and "| steps | 123 |" in text
    assert "| success rate (%) | 40.0 |" in text
    assert "lerobot-eval --policy.path=standin-user/mantis-tiny" in text


def test_card_without_metrics_says_so(policy):
    text = str(policy.generate_model_card("local/reach", "mantis", None, None))
    assert "No evaluation results were recorded" in text and "## Training configuration" not in text


def test_mantis_push_uploads_the_folder_and_card_to_a_hub(pretrained, tmp_path):
    eval_info = tmp_path / "eval_info.json"
    eval_info.write_text(
        json.dumps({"overall": {"pc_success": 40.0, "avg_sum_reward": -3.5, "n_episodes": 10}})
    )
    with HubStandIn(tmp_path / "hub", lifetime=300) as hub:
        command = [
            sys.executable,
            "-m",
            "lerobot_mantis.tools.push",
            str(pretrained),
            "--repo-id",
            "standin-user/mantis-tiny",
        ]
        run(
            command + ["--eval-info", str(eval_info)],
            timeout=240,
            **hub_client_env(hub, tmp_path),
        )
        files = hub.files("standin-user/mantis-tiny")
    assert hub.unexpected == []
    assert set(files) == PUBLISHED | {"train_config.json"}
    for name in files.keys() - {"README.md"}:
        assert files[name] == (pretrained / name).read_bytes(), name
    readme = files["README.md"].decode()
    assert hub.validated_readmes == [readme]
    assert "| success rate (%) | 40.0 |" in readme and "| episodes | 10 |" in readme
    assert "Repository: `local/reach`" in readme and "--env.type=fetch" in readme


def test_publish_to_a_local_folder_gives_a_loadable_policy(policy, pretrained, tmp_path):
    target = tmp_path / "exported"
    publish(pretrained, local_dir=target)
    assert {p.name for p in target.iterdir()} == PUBLISHED | {"train_config.json"}
    assert "# Mantis" in (target / "README.md").read_text()
    loaded = MantisPolicy.from_pretrained(target)
    expected = policy.state_dict()
    assert all(torch.equal(value, loaded.state_dict()[key]) for key, value in expected.items())
    with pytest.raises(ValueError, match="exactly one"):
        publish(pretrained, repo_id="a/b", local_dir=target)


def test_published_train_config_holds_no_absolute_local_path(pretrained, tmp_path):
    folder = shutil.copytree(pretrained, tmp_path / "pretrained_model")
    train = json.loads((folder / "train_config.json").read_text())
    train["dataset"]["root"] = "/home/alice/data/fetch_push"
    train["output_dir"] = str(tmp_path / "outputs" / "train" / "mantis_push")
    train["policy"] = {
        "pretrained_path": "C:\\Users\\alice\\ckpt\\pretrained_model",
        "language_data_path": "data/qa",
    }
    (folder / "train_config.json").write_text(json.dumps(train))
    target = tmp_path / "exported"
    publish(folder, local_dir=target)
    published = json.loads((target / "train_config.json").read_text())
    assert absolute_paths(published) == []
    assert published["dataset"] == {"repo_id": "local/reach", "root": "<local>/fetch_push"}
    assert published["output_dir"] == "<local>/mantis_push"
    assert published["policy"] == {
        "pretrained_path": "<local>/pretrained_model",
        "language_data_path": "data/qa",
    }
    assert published["steps"] == 800
    assert "are published as `<local>/<last folder name>`" in (target / "README.md").read_text()


def test_a_folder_whose_preprocessor_lost_its_normalizer_is_not_published(pretrained, tmp_path):
    folder = shutil.copytree(pretrained, tmp_path / "pretrained_model")
    processor = folder / "policy_preprocessor.json"
    saved = json.loads(processor.read_text())
    saved["steps"] = [step for step in saved["steps"] if step["registry_name"] != "normalizer_processor"]
    processor.write_text(json.dumps(saved))
    with pytest.raises(ValueError, match=f"{processor} has no 'normalizer_processor' step"):
        publish(folder, local_dir=tmp_path / "exported")
    assert not (tmp_path / "exported").exists()


@pytest.mark.slow
def test_lerobot_train_pushes_weights_config_processors_and_card(tmp_path):
    dataset = tiny_dataset(tmp_path / "reach")
    output = tmp_path / "train"
    repo_id = "standin-user/mantis-tiny-reach"
    with HubStandIn(tmp_path / "hub", lifetime=600) as hub:
        run(
            [
                str(BIN / "lerobot-train"),
                *train_args(dataset, output),
                "--policy.push_to_hub=true",
                f"--policy.repo_id={repo_id}",
            ],
            timeout=600,
            **hub_client_env(hub, tmp_path),
            MUJOCO_GL="egl",
        )
        files = hub.files(repo_id)
    assert hub.unexpected == []
    assert set(files) == PUBLISHED | {"train_config.json"}
    checkpoint = output / "checkpoints" / "last" / "pretrained_model"
    # The pushed weights and processors are the final checkpoint's, byte for byte.
    for name in PUBLISHED - {"README.md", "config.json"}:
        assert files[name] == (checkpoint / name).read_bytes(), name
    assert json.loads(files["config.json"]) == json.loads((checkpoint / "config.json").read_text())
    readme = files["README.md"].decode()
    assert readme.startswith("---\n") and "# Mantis — standin-user/mantis-tiny-reach" in readme
    assert f"Repository: `{DATASET_REPO_ID}`" in readme and "Episodes: 2, frames: 24" in readme
    assert "| steps | 2 |" in readme and "| optimizer | mantis_adamw |" in readme
    train = json.loads(files["train_config.json"])
    assert absolute_paths(train) == [] and train["dataset"]["root"] == "<local>/reach"
    assert "are published as `<local>/<last folder name>`" in readme
    # Three commits: the policy (weights, config, train config, card) and each processor.
    assert [sorted(c["files"]) for c in hub.commits][0] == [
        "README.md",
        "config.json",
        "model.safetensors",
        "train_config.json",
    ]
