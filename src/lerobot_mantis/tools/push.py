"""`mantis-push`: publish a trained ``pretrained_model/`` folder, with a fresh model card, to the hub or a local folder.

``lerobot-train --policy.push_to_hub=true --policy.repo_id=...`` pushes at the end of training through LeRobot
(weights, config, train config, both processors) and writes the card from ``MantisPolicy.generate_model_card``.
``mantis-push`` publishes an existing checkpoint, with evaluation results on the card:

    mantis-push outputs/train/.../checkpoints/last/pretrained_model --repo-id user/mantis-fetch \\
        [--eval-info outputs/eval/.../eval_info.json] [--foresight-metrics outputs/foresight/metrics.json]
    mantis-push .../pretrained_model --local-dir exported/mantis-fetch

Both publish ``train_config.json`` with every absolute local path in it (dataset root, output folder, checkpoint to
fine-tune from, ...) replaced by ``<local>/<its last component>`` (`redact_local_paths`), and the card says so.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from fnmatch import fnmatch
from pathlib import Path

from huggingface_hub import HfApi
from huggingface_hub.constants import SAFETENSORS_SINGLE_FILE
from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.train import TRAIN_CONFIG_NAME

from lerobot_mantis.checkpoint.files import check_checkpoint
from lerobot_mantis.checkpoint.model_card import mantis_model_card, redact_local_paths
from lerobot_mantis.tools.meta_policy import meta_policy

# What a LeRobot policy push uploads (PreTrainedPolicy.push_model_to_hub and the processors' push_to_hub).
PUBLISHED_PATTERNS = ("*.safetensors", "*.json", "*.yaml", "*.md")


def eval_metrics(eval_info: str | Path) -> dict:
    """The overall success rate and reward of a lerobot-eval ``eval_info.json``."""
    overall = json.loads(Path(eval_info).read_text())["overall"]
    names = {"pc_success": "success rate (%)", "avg_sum_reward": "average return", "n_episodes": "episodes"}
    return {label: overall[key] for key, label in names.items() if key in overall}


def copy_published_files(folder: str | Path, target: str | Path) -> Path:
    """Copy the files a hub push would upload from ``folder`` into the local folder ``target``."""
    folder, target = Path(folder), Path(target)
    target.mkdir(parents=True, exist_ok=True)
    for path in folder.iterdir():
        if path.is_file() and any(fnmatch(path.name, pattern) for pattern in PUBLISHED_PATTERNS):
            shutil.copy2(path, target / path.name)
    return target


def push_folder(folder: str | Path, repo_id: str, private: bool | None = None) -> str:
    """Upload ``folder`` to the hub model repo ``repo_id`` (created if needed) in one commit; the commit URL."""
    api = HfApi()
    repo_id = api.create_repo(repo_id=repo_id, private=private, exist_ok=True).repo_id
    commit = api.upload_folder(
        repo_id=repo_id,
        repo_type="model",
        folder_path=folder,
        commit_message="Upload Mantis policy",
        allow_patterns=list(PUBLISHED_PATTERNS),
    )
    return commit.commit_url


def publish(
    pretrained: str | Path,
    repo_id: str | None = None,
    local_dir: str | Path | None = None,
    metrics: dict | None = None,
    private: bool | None = None,
) -> str:
    """Publish a ``pretrained_model/`` folder with a fresh Mantis card, to ``repo_id`` or to ``local_dir``.

    The card's parameter counts come from the policy built on the meta device, so no weights are read. A folder
    that `MantisPolicy` would refuse to load (see checkpoint/files.py) is refused here too.
    """
    if (repo_id is None) == (local_dir is None):
        raise ValueError("Give exactly one of repo_id (hub) or local_dir (a local folder).")
    pretrained = Path(pretrained)
    config = PreTrainedConfig.from_pretrained(pretrained)
    check_checkpoint(pretrained / SAFETENSORS_SINGLE_FILE, config)
    if repo_id is not None:
        config.repo_id = repo_id
    train_path = pretrained / TRAIN_CONFIG_NAME
    saved_train = json.loads(train_path.read_text()) if train_path.exists() else None
    train = redact_local_paths(saved_train)
    dataset_repo_id = ((train or {}).get("dataset") or {}).get("repo_id")
    card = mantis_model_card(
        meta_policy(config), dataset_repo_id, config.license, config.tags, train, None, metrics
    )
    with tempfile.TemporaryDirectory() as tmp:
        staged = copy_published_files(pretrained, Path(tmp) / "staged")
        if train != saved_train:  # rewritten only where a path was redacted
            (staged / TRAIN_CONFIG_NAME).write_text(json.dumps(train, indent=4))
        card.save(staged / "README.md")
        if local_dir is not None:
            return str(copy_published_files(staged, local_dir))
        return push_folder(staged, repo_id, private=private)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="mantis-push", description=__doc__.split("\n\n")[0])
    parser.add_argument("pretrained", type=Path, help="a pretrained_model folder (checkpoint or converted)")
    target = parser.add_mutually_exclusive_group(required=True)
    target.add_argument("--repo-id", help="hub model repo to push to (HF_ENDPOINT/HF_TOKEN apply)")
    target.add_argument("--local-dir", type=Path, help="local folder to write instead of pushing")
    parser.add_argument("--eval-info", type=Path, help="lerobot-eval eval_info.json for the metrics table")
    parser.add_argument("--foresight-metrics", type=Path, help="mantis-foresight metrics.json for the table")
    parser.add_argument("--private", action="store_true", help="create the hub repo as private")
    args = parser.parse_args(argv)

    metrics = eval_metrics(args.eval_info) if args.eval_info else {}
    if args.foresight_metrics:
        metrics.update(json.loads(args.foresight_metrics.read_text())["summary"])
    where = publish(args.pretrained, args.repo_id, args.local_dir, metrics or None, args.private or None)
    print(f"Published {args.pretrained} to {where}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
