"""`mantis-push`: publish a trained ``pretrained_model/`` folder, with a fresh model card, to the hub or a local folder.

``lerobot-train --policy.push_to_hub=true --policy.repo_id=...`` pushes at the end of training through LeRobot
(weights, config, train config, both processors) and writes the card from ``MantisPolicy.generate_model_card``.
``mantis-push`` publishes an existing checkpoint, with evaluation results on the card:

    mantis-push outputs/train/.../checkpoints/last/pretrained_model --repo-id user/mantis-fetch \\
        [--eval-info outputs/eval/.../eval_info.json] [--foresight-metrics outputs/foresight/metrics.json]
    mantis-push .../pretrained_model --local-dir exported/mantis-fetch [--overwrite]

A folder that would not load is refused (missing weights, config or processor files, NaN/inf weights), and so is a
``--local-dir`` that overlaps the checkpoint or already holds files (``--overwrite`` replaces an earlier export
whole).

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
from huggingface_hub.constants import CONFIG_NAME, SAFETENSORS_SINGLE_FILE
from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.train import TRAIN_CONFIG_NAME

from lerobot_mantis.checkpoint.files import (
    NORMALIZING_STEPS,
    check_checkpoint,
    check_finite_weights,
    read_json,
)
from lerobot_mantis.checkpoint.model_card import mantis_model_card, redact_local_paths
from lerobot_mantis.tools.meta_policy import meta_policy

# What a LeRobot policy push uploads (PreTrainedPolicy.push_model_to_hub and the processors' push_to_hub).
PUBLISHED_PATTERNS = ("*.safetensors", "*.json", "*.yaml", "*.md")


def eval_metrics(eval_info: str | Path) -> dict:
    """The overall success rate and reward of a lerobot-eval ``eval_info.json``."""
    eval_info = Path(eval_info)
    fix = "pass the eval_info.json that lerobot-eval writes into its --output_dir"
    overall = read_json(eval_info, fix).get("overall")
    if not isinstance(overall, dict):
        raise ValueError(f"{eval_info} has no 'overall' section: {fix}.")
    names = {"pc_success": "success rate (%)", "avg_sum_reward": "average return", "n_episodes": "episodes"}
    return {label: overall[key] for key, label in names.items() if key in overall}


def foresight_summary(metrics: Path) -> dict:
    """The summary of a mantis-foresight ``metrics.json``."""
    fix = "pass the metrics.json that mantis-foresight writes"
    summary = read_json(metrics, fix).get("summary")
    if not isinstance(summary, dict):
        raise ValueError(f"{metrics} has no 'summary' section: {fix}.")
    return summary


def is_published(path: Path) -> bool:
    """Whether a hub push uploads the file `path`."""
    return path.is_file() and any(fnmatch(path.name, pattern) for pattern in PUBLISHED_PATTERNS)


def copy_published_files(folder: str | Path, target: str | Path) -> Path:
    """Copy the files a hub push would upload from ``folder`` into the local folder ``target``."""
    folder, target = Path(folder), Path(target)
    target.mkdir(parents=True, exist_ok=True)
    for path in folder.iterdir():
        if is_published(path):
            shutil.copy2(path, target / path.name)
    return target


def check_loadable_files(folder: Path) -> None:
    """Refuse a folder that lerobot-eval could not load: without its weights, config or processors (and the state
    files the processors name), or with NaN/inf weights."""
    required = [CONFIG_NAME, SAFETENSORS_SINGLE_FILE, *NORMALIZING_STEPS]
    for name in NORMALIZING_STEPS:
        if (folder / name).is_file():
            steps = read_json(folder / name).get("steps", [])
            required += [step["state_file"] for step in steps if step.get("state_file")]
    missing = [name for name in required if not (folder / name).is_file()]
    if missing:
        raise ValueError(
            f"{folder} lacks {', '.join(missing)}, without which lerobot-eval cannot load it: publish the "
            "pretrained_model/ folder of a lerobot-train checkpoint (or of mantis-convert-official), which holds "
            "the weights, config.json and both processors."
        )
    check_finite_weights(folder / SAFETENSORS_SINGLE_FILE)


def check_local_target(source: Path, target: Path, overwrite: bool) -> None:
    """Refuse a local export that would damage the checkpoint or mix two models: a target that is, contains or
    lies inside the source, or (without `overwrite`) one that holds files already. `overwrite` replaces only what
    an export writes: a target holding other files or folders is refused."""
    source, resolved = source.resolve(), target.resolve()
    if resolved == source or resolved in source.parents or source in resolved.parents:
        raise ValueError(
            f"--local-dir {target} is or overlaps the checkpoint {source}: an export there would rewrite the "
            "checkpoint's own files (train_config.json, README.md) and break --resume. Choose a folder outside it."
        )
    if not target.exists():
        return
    if not target.is_dir():
        raise ValueError(f"--local-dir {target} is a file: choose a folder.")
    present = sorted(path.name for path in target.iterdir())
    if present and not overwrite:
        raise ValueError(
            f"--local-dir {target} already holds {', '.join(present)}: an export into it would mix the two "
            "models' files. Choose an empty folder, or pass --overwrite to replace its export with this one."
        )
    foreign = sorted(path.name for path in target.iterdir() if not is_published(path))
    if foreign:
        raise ValueError(
            f"--overwrite replaces a folder that an export wrote, but {target} also holds {', '.join(foreign)}: "
            "choose another --local-dir."
        )


def replace_folder(staged: Path, target: Path) -> Path:
    """Put the files of `staged` in the folder `target`, replacing whatever export `target` held, whole: the new
    files are copied next to it first, so an error leaves the old export in place."""
    target.parent.mkdir(parents=True, exist_ok=True)
    fresh = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".new", dir=target.parent))
    copy_published_files(staged, fresh)
    if target.exists():
        old = fresh.with_suffix(".old")
        target.rename(old)
        fresh.rename(target)
        shutil.rmtree(old)
    else:
        fresh.rename(target)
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
    overwrite: bool = False,
) -> str:
    """Publish a ``pretrained_model/`` folder with a fresh Mantis card, to ``repo_id`` or to ``local_dir``.

    The card's parameter counts come from the policy built on the meta device. A folder that `MantisPolicy` or
    lerobot-eval would refuse to load (see checkpoint/files.py, `check_loadable_files`) is refused here too, and so
    is a `local_dir` that overlaps it or (unless `overwrite`, which replaces it whole) already holds files.
    """
    if (repo_id is None) == (local_dir is None):
        raise ValueError("Give exactly one of repo_id (hub) or local_dir (a local folder).")
    pretrained = Path(pretrained)
    if local_dir is not None:
        check_local_target(pretrained, Path(local_dir), overwrite)
    check_loadable_files(pretrained)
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
            return str(replace_folder(staged, Path(local_dir)))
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
    parser.add_argument(
        "--overwrite", action="store_true", help="replace the export that --local-dir holds, whole"
    )
    args = parser.parse_args(argv)

    try:
        metrics = eval_metrics(args.eval_info) if args.eval_info else {}
        if args.foresight_metrics:
            metrics.update(foresight_summary(args.foresight_metrics))
        where = publish(
            args.pretrained,
            args.repo_id,
            args.local_dir,
            metrics or None,
            args.private or None,
            args.overwrite,
        )
    except (ValueError, FileNotFoundError) as error:
        parser.exit(2, f"mantis-push: error: {error}\n")
    print(f"Published {args.pretrained} to {where}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
