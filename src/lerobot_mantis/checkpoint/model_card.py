"""The Mantis model card: what a pushed checkpoint's README says (parts and their sizes, training stage, how to run
it), and `redact_local_paths`, which keeps a published train config free of the trainer's local folders.

``MantisPolicy.generate_model_card`` writes it when ``lerobot-train --policy.push_to_hub=true`` pushes; ``mantis-push``
(lerobot_mantis.tools.push) writes it for an existing checkpoint.
"""

from __future__ import annotations

import copy
import dataclasses
from pathlib import PurePath, PurePosixPath, PureWindowsPath

from huggingface_hub import ModelCard, ModelCardData
from lerobot.__version__ import __version__ as lerobot_version
from torch import nn

from lerobot_mantis.training.stages import get_stage

PAPER_URL = "https://github.com/SJTU-DENG-Lab/Mantis"
LOCAL_PATH = "<local>"  # what an absolute local path's folders become in a published train config

CARD_TEMPLATE = """---
{{ card_data }}
---

# Mantis{% if repo_id %} — {{ repo_id }}{% endif %}

A [Mantis]({{ paper_url }}) policy (*Mantis: A Versatile Vision-Language-Action Model with Disentangled Visual
Foresight*, CVPR 2026) trained with [LeRobot](https://github.com/huggingface/lerobot) {{ lerobot_version }} through
the `lerobot_policy_mantis` plugin. A Qwen2.5-VL backbone reads the camera images and the instruction and appends
learnable meta queries: the [ACT] states condition a DiT action head; the [GAP] + [LAT] states, with the current
frame's visual tokens, condition the Disentangled Visual Foresight (DVF) head, which predicts the frame
{{ gap }} steps ahead during training. Actions never run the DVF head.

## Architecture

| component | parameters | configuration |
| --- | --- | --- |
{% for row in components %}| {{ row.name }} | {{ row.params }} | {{ row.detail }} |
{% endfor %}
Meta queries: {{ config.num_latent_queries }} [LAT], {{ config.num_action_queries }} [ACT],
{{ config.num_gap_queries }} [GAP] per gap value (gaps 1..{{ config.max_gap }}). Inputs: primary camera
`{{ cameras[0] }}` at {{ config.primary_image_size }} px{% if cameras[1] %}, wrist camera `{{ cameras[1] }}` at
{{ config.wrist_image_size }} px{% endif %}{% if config.use_state %}, robot state{% endif %}. Output: chunks of
{{ config.chunk_size }} actions of dimension {{ action_dim }}, {{ config.n_action_steps }} executed per query
(`inference_mode={{ config.inference_mode }}`).

## Training stage

`{{ stage.name }}`: trains {{ stage_trains }}; token-embedding rows that train: {{ stage_rows }}; loss
{{ loss }}. The ViT and the DC-AE are frozen.

{% if dataset %}## Dataset

- Repository: `{{ dataset.repo_id }}`
{% if dataset.episodes is not none %}- Episodes: {{ dataset.episodes }}, frames: {{ dataset.frames }}, {{ dataset.fps }} FPS
{% endif %}{% if dataset.tasks %}- Tasks: {% for task in dataset.tasks %}"{{ task }}"{% if not loop.last %}, {% endif %}{% endfor %}
{% endif %}
{% endif %}{% if training %}## Training configuration

| setting | value |
| --- | --- |
{% for key, value in training.items() %}| {{ key }} | {{ value }} |
{% endfor %}
`train_config.json` holds the whole training configuration; its absolute local paths (dataset root, output folder,
...) are published as `<local>/<last folder name>`.

{% endif %}## Metrics

{% if metrics %}| metric | value |
| --- | --- |
{% for key, value in metrics.items() %}| {{ key }} | {{ value }} |
{% endfor %}{% else %}No evaluation results were recorded when this card was written (see *How to evaluate*).
{% endif %}
## How to evaluate

```bash
pip install -e .   # in a checkout of the lerobot_policy_mantis plugin: registers --policy.type=mantis
lerobot-eval --policy.path={{ policy_path }} --env.type={{ env_type }} \\
    --eval.n_episodes=50 --eval.batch_size=10 --policy.device=cuda
```

Add `--policy.save_predicted_video=true` to also write each episode's predicted future frames
(`pred_episode_<n>.mp4` next to the rollout videos), and run `mantis-foresight` for the PSNR/SSIM of the predicted
frames against the real ones on a dataset. In Python: `import lerobot_mantis` then
`MantisPolicy.from_pretrained("{{ policy_path }}")` (`lerobot_mantis.modeling_mantis`); the backbone, DVF head
and VAE are rebuilt from the configs in `config.json`, so no base weights are downloaded.

## Citation

```bibtex
@inproceedings{yang2026mantis,
  title     = {Mantis: A Versatile Vision-Language-Action Model with Disentangled Visual Foresight},
  author    = {Yang, Yi and Li, Xueqi and Chen, Yiyang and Song, Jin and Wang, Yihan and Xiao, Zipeng and Su, Jiadi
               and Qiaoben, You and Liu, Pengfei and Deng, Zhijie},
  booktitle = {CVPR},
  year      = {2026}
}
```
"""


def _count(module: nn.Module | None) -> int:
    return 0 if module is None else sum(p.numel() for p in module.parameters())


def component_parameters(policy) -> dict[str, int]:
    """Parameters per component as the paper counts them: the DVF head is the connector plus Sana, and the VAE
    is separate; shared tensors (Qwen's tied lm_head) count once."""
    vlm, dvf = policy.backbone.vlm, policy.dvf_head
    connector, sana, vae = (
        (dvf.connector, dvf.transformer, dvf.vae) if dvf is not None else (None, None, None)
    )
    return {
        "ViT + merger": _count(vlm.model.visual),
        "LLM": _count(vlm.model.language_model),
        "backbone": _count(vlm),
        "connector": _count(connector),
        "Sana": _count(sana),
        "DVF head": _count(connector) + _count(sana),
        "action head": _count(policy.action_head),
        "VAE": _count(vae),
        "total": _count(policy),
    }


def _human(n: int) -> str:
    return f"{n / 1e9:.2f} B" if n >= 1e9 else f"{n / 1e6:.1f} M"


def _component_rows(policy) -> list[dict]:
    config, counts = policy.config, component_parameters(policy)
    text = policy.backbone.vlm.config.text_config
    rows = [
        {
            "name": "backbone (Qwen2.5-VL)",
            "params": _human(counts["backbone"]),
            "detail": f"{config.vlm_name or 'random init'}; LLM {text.num_hidden_layers} x {text.hidden_size}, "
            f"ViT {_human(counts['ViT + merger'])}",
        }
    ]
    if policy.dvf_head is not None:
        sana = policy.dvf_head.transformer.config
        rows += [
            {
                "name": "DVF head (connector + Sana)",
                "params": _human(counts["DVF head"]),
                "detail": f"connector {config.connector_num_layers} x {text.hidden_size} "
                f"({_human(counts['connector'])}); Sana {sana.num_layers} x "
                f"{sana.num_attention_heads * sana.attention_head_dim} ({_human(counts['Sana'])}), "
                f"{config.dvf_num_inference_steps} sampling steps",
            },
            {
                "name": "VAE (DC-AE, frozen)",
                "params": _human(counts["VAE"]),
                "detail": f"f{policy.dvf_head.vae.spatial_compression_ratio}c{policy.dvf_head.latent_channels}, "
                f"{config.dvf_image_size} px target",
            },
        ]
    rows.append(
        {
            "name": "action head (DiT)",
            "params": _human(counts["action head"]),
            "detail": f"{config.action_head_num_layers} x {config.action_head_hidden_size}, "
            f"{config.action_num_inference_steps}-step DDIM",
        }
    )
    rows.append({"name": "total", "params": _human(counts["total"]), "detail": ""})
    return rows


def _stage_context(config) -> dict:
    stage = get_stage(config.training_stage)
    parts = ["DVF head"] if config.use_dvf else []
    parts += ["action head"] if stage.train_action_head else []
    parts += ["LLM"] if stage.train_llm else []
    terms = []
    if config.use_dvf and config.dvf_loss_weight > 0:
        terms.append(f"{config.dvf_loss_weight}·L_DVF")
    if stage.action_loss:
        terms.append(f"{config.action_loss_weight}·L_action")
    if config.language_loss_weight_in_effect > 0:
        terms.append(f"{config.language_loss_weight_in_effect}·L_lang")
    return {
        "stage": stage,
        "stage_trains": ", ".join(parts),
        "stage_rows": ", ".join(sorted(stage.embedding_rows)),
        "loss": " + ".join(terms) or "none",
    }


def _is_local_path(text: str) -> bool:
    return text.startswith("~") or PurePosixPath(text).is_absolute() or PureWindowsPath(text).is_absolute()


def redact_local_paths(value):
    """`value` (a train config, as JSON data or as the config dataclasses) with every absolute local path replaced by
    `<local>/<its last component>`: what may be published of a machine's folders. Dataclasses are copied, not
    rebuilt, so no `__post_init__` runs again."""
    if isinstance(value, str | PurePath):
        if _is_local_path(str(value)):
            return type(value)(f"{LOCAL_PATH}/{PureWindowsPath(value).name}")
        return value
    if isinstance(value, dict):
        return {key: redact_local_paths(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return type(value)(redact_local_paths(item) for item in value)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        redacted = copy.copy(value)
        for field in dataclasses.fields(value):
            object.__setattr__(redacted, field.name, redact_local_paths(getattr(value, field.name)))
        return redacted
    return value


def training_summary(train: dict) -> dict:
    """The card's training table from a train config (``draccus.encode(TrainPipelineConfig)`` or the
    checkpoint's train_config.json)."""
    optimizer = train.get("optimizer") or {}
    summary = {
        "steps": train.get("steps"),
        "batch size (per process)": train.get("batch_size"),
        "optimizer": optimizer.get("type"),
        "learning rate": optimizer.get("lr"),
        "seed": train.get("seed"),
    }
    return {key: value for key, value in summary.items() if value is not None}


def mantis_model_card(
    policy,
    dataset_repo_id: str | None,
    license: str | None = None,
    tags: list[str] | None = None,
    train: dict | None = None,
    dataset_meta=None,
    metrics: dict | None = None,
) -> ModelCard:
    """The Mantis model card: architecture with parameter counts, training stage, dataset, training
    configuration, metrics and how to evaluate."""
    config = policy.config
    card_data = ModelCardData(
        license=license or "apache-2.0",
        library_name="lerobot",
        pipeline_tag="robotics",
        tags=sorted(set(tags or []) | {"robotics", "lerobot", "mantis", "vision-language-action"}),
        model_name="mantis",
        datasets=[dataset_repo_id] if dataset_repo_id else None,
        base_model=config.vlm_name,
    )
    dataset = {"repo_id": dataset_repo_id, "episodes": None} if dataset_repo_id else None
    if dataset_meta is not None:
        dataset = {
            "repo_id": dataset_meta.repo_id,
            "episodes": dataset_meta.total_episodes,
            "frames": dataset_meta.total_frames,
            "fps": dataset_meta.fps,
            "tasks": [str(task) for task in dataset_meta.tasks.index],
        }
    env = (train or {}).get("env") or {}
    repo_id = getattr(config, "repo_id", None)
    return ModelCard.from_template(
        card_data,
        template_str=CARD_TEMPLATE,
        repo_id=repo_id,
        paper_url=PAPER_URL,
        lerobot_version=lerobot_version,
        config=config,
        gap=config.gap,
        cameras=config.camera_keys,
        action_dim=config.action_dim,
        components=_component_rows(policy),
        dataset=dataset,
        training=training_summary(train) if train else None,
        metrics=metrics,
        policy_path=repo_id or "<repo_id or pretrained_model folder>",
        env_type=env.get("type") or "<env>",
        **_stage_context(config),
    )
