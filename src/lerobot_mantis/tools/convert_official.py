"""Convert an official Mantis checkpoint (SJTU-DENG-Lab/Mantis, e.g. Mantis-Base or a LIBERO model) into this
plugin's ``pretrained_model/`` folder, ready for ``lerobot-eval --policy.path=...``.

    mantis-convert-official CHECKPOINT --output OUT/pretrained_model --norm-stats norm_stats.json \\
        --unnorm-key libero_spatial [--camera observation.images.image=512 --camera observation.images.image2=512]

Key layout of the official model (``Mantis`` wraps ``self.model = MLLMInContext`` and ``self.vae``):

    official                                   this plugin
    model.mllm_backbone.visual.*               backbone.vlm.model.visual.*          (transformers 4.49 names;
    model.mllm_backbone.model.*                backbone.vlm.model.language_model.*   the >= 4.52 names
    model.mllm_backbone.lm_head.weight         dropped: tied to embed_tokens          model.visual.* and
                                                                                       model.language_model.* too)
    model.connector.*                          dvf_head.connector.*   (same nn.Sequential indices 0/1/3/4)
    model.transformer.*                        dvf_head.transformer.* (Sana, diffusers names)
    vae.*                                      dvf_head.vae.*         (DC-AE, diffusers names)
    model.policy_head.net.*                    action_head.*          (renamed, see ``_DIT_RENAMES``)

The official code appends its 39 tokens after row 151936 in the order LAT, GAP, ACT, and so does the plugin, so
the embedding matrix copies as is; its row count gives ``max_gap``. Checkpoints whose DVF modules were removed
(as the official LIBERO wrapper does at load time) convert to ``use_dvf=false``. Action min/max come from an
OpenVLA-style ``norm_stats.json`` entry, as in the official training and evaluation. For ``libero_*`` entries the
converted policy binarises the gripper as the official LIBERO wrapper does (``--no-binarize-gripper`` keeps it
continuous, as the ALOHA wrapper does).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import re
import sys
from pathlib import Path

import draccus
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.utils.constants import ACTION
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import Tensor

from lerobot_mantis.configuration_mantis import MantisConfig
from lerobot_mantis.model.backbone import MetaQueryTokens
from lerobot_mantis.model.paper_parts import paper_part_configs
from lerobot_mantis.model.shipped import local_vae_config
from lerobot_mantis.processor_mantis import make_mantis_pre_post_processors
from lerobot_mantis.tools.meta_policy import meta_policy

BACKBONE = "model.mllm_backbone."
DIT = "model.policy_head.net."
EMBEDDING = "backbone.vlm.model.language_model.embed_tokens.weight"
LM_HEAD = "backbone.vlm.lm_head.weight"

# First matching prefix wins, so the more specific backbone prefixes come first.
_PREFIXES = (
    (BACKBONE + "visual.", "backbone.vlm.model.visual."),
    (BACKBONE + "model.visual.", "backbone.vlm.model.visual."),
    (BACKBONE + "model.language_model.", "backbone.vlm.model.language_model."),
    (BACKBONE + "model.", "backbone.vlm.model.language_model."),
    (BACKBONE + "lm_head.", "backbone.vlm.lm_head."),
    ("model.connector.", "dvf_head.connector."),
    ("model.transformer.", "dvf_head.transformer."),
    ("vae.", "dvf_head.vae."),
)

# The CogACT/Mantis DiT (models/action_model/models.py) -> DiTActionHead. timm's fused qkv projection stacks
# q, k, v along the output dim exactly like nn.MultiheadAttention's in_proj.
_DIT_RENAMES = (
    (r"x_embedder\.linear\.(weight|bias)", r"action_embedder.\1"),
    (r"t_embedder\.mlp\.0\.(weight|bias)", r"timestep_embedder.linear_1.\1"),
    (r"t_embedder\.mlp\.2\.(weight|bias)", r"timestep_embedder.linear_2.\1"),
    (r"z_embedder\.linear\.(weight|bias)", r"condition_embedder.\1"),
    (r"z_embedder\.uncondition", "null_condition"),
    (r"positional_embedding", "pos_embed"),
    (r"blocks\.(\d+)\.attn\.qkv\.(weight|bias)", r"blocks.\1.self_attn.in_proj_\2"),
    (r"blocks\.(\d+)\.attn\.proj\.(weight|bias)", r"blocks.\1.self_attn.out_proj.\2"),
    (r"blocks\.(\d+)\.mlp\.fc1\.(weight|bias)", r"blocks.\1.linear1.\2"),
    (r"blocks\.(\d+)\.mlp\.fc2\.(weight|bias)", r"blocks.\1.linear2.\2"),
    (r"final_layer\.linear\.(weight|bias)", r"final_proj.\1"),
)
# Defined but never called by the official DiT ("Action history is not used now").
_DIT_UNUSED = re.compile(r"history_embedder\..*")


def load_official_state_dict(path: str | Path) -> dict[str, Tensor]:
    """Tensors of an official checkpoint: a ``.safetensors``/``.pt``/``.bin`` file, or a folder holding
    ``model.safetensors``, a sharded ``model.safetensors.index.json``, ``pytorch_model.bin`` or ``model.pt``."""
    path = Path(path)
    if path.is_dir():
        index = path / "model.safetensors.index.json"
        if index.exists():
            shards = sorted(set(json.loads(index.read_text())["weight_map"].values()))
            return {k: v for shard in shards for k, v in _load_safetensors(path / shard).items()}
        for name in ("model.safetensors", "pytorch_model.bin", "model.pt"):
            if (path / name).exists():
                return load_official_state_dict(path / name)
        raise FileNotFoundError(
            f"No checkpoint in {path}: expected model.safetensors(.index.json), pytorch_model.bin or model.pt."
        )
    if path.suffix == ".safetensors":
        return _load_safetensors(path)
    return torch.load(path, map_location="cpu", weights_only=True, mmap=True)


def _load_safetensors(path: Path) -> dict[str, Tensor]:
    """The tensors of a safetensors file, or a ValueError naming the file when it cannot be read."""
    try:
        return load_file(path)
    except (SafetensorError, OSError) as error:
        raise ValueError(
            f"{path} cannot be read as safetensors ({error}): it is truncated or another format; download it again."
        ) from error


def _rename(key: str) -> str | None:
    """The plugin's name for an official key, None for a key that is deliberately dropped."""
    if key.startswith(DIT):
        name = key[len(DIT) :]
        if _DIT_UNUSED.fullmatch(name):
            return None
        for pattern, replacement in _DIT_RENAMES:
            if re.fullmatch(pattern, name):
                return "action_head." + re.sub(pattern, replacement, name)
        raise KeyError(f"Unknown key of the official action head: {key!r}")
    for prefix, target in _PREFIXES:
        if key.startswith(prefix):
            return target + key[len(prefix) :]
    raise KeyError(
        f"Unknown official key {key!r}: expected it under model.mllm_backbone / model.connector / "
        "model.transformer / model.policy_head.net / vae."
    )


def convert_state_dict(official: dict[str, Tensor]) -> dict[str, Tensor]:
    """Rename an official state dict to the plugin's keys; the tied lm_head is dropped (it is embed_tokens)."""
    converted = {}
    for key, tensor in official.items():
        name = _rename(key)
        if name is not None:
            converted[name] = tensor
    lm_head = converted.pop(LM_HEAD, None)
    if lm_head is not None and not torch.equal(lm_head, converted[EMBEDDING]):
        raise ValueError(
            "The official lm_head differs from embed_tokens; Qwen2.5-VL-3B ties them and so does this plugin."
        )
    return converted


def _count_indexed(state: dict[str, Tensor], pattern: str) -> int:
    indices = {int(m.group(1)) for key in state if (m := re.fullmatch(pattern, key))}
    return max(indices) + 1 if indices else 0


def infer_architecture(state: dict[str, Tensor], config: MantisConfig, base_vocab_size: int) -> dict:
    """Config values that the converted tensors' shapes fix: action head size and chunk, connector depth,
    max_gap (from the embedding rows), and whether the DVF head is there at all; and the official action head's
    recipe (no skip paths, ε-prediction, no clipping)."""
    hidden = state["action_head.action_embedder.weight"].shape[0]
    chunk = state["action_head.pos_embed"].shape[0] - config.num_action_queries
    values = {
        "action_head_hidden_size": hidden,
        "action_head_num_layers": _count_indexed(state, r"action_head\.blocks\.(\d+)\.linear1\.weight"),
        "chunk_size": chunk,
        "n_action_steps": min(config.n_action_steps, chunk),
        "use_dvf": any(key.startswith("dvf_head.transformer.") for key in state),
        # The official head: [ACT] states only, ε-prediction, unclipped DDIM, whatever the template says.
        "action_visual_skip": False,
        "action_wrist_skip": False,
        "action_instruction_tokens": 0,
        "action_instruction_source": "last_layer",
        "action_instruction_modulation": False,
        "action_prediction_type": "epsilon",
        "action_clip_sample": False,
    }
    if values["use_dvf"]:
        values["connector_num_layers"] = _count_indexed(
            state, r"dvf_head\.connector\.0\.layers\.(\d+)\.mlp\.gate_proj\.weight"
        )
        values["connector_intermediate_size"] = state[
            "dvf_head.connector.0.layers.0.mlp.gate_proj.weight"
        ].shape[0]
    # With max_gap 0 the token list holds everything but the <gapN> tokens, so the rest of the rows are [GAP].
    fixed = MetaQueryTokens(config.num_latent_queries, config.num_gap_queries, 0, config.num_action_queries)
    rows = state[EMBEDDING].shape[0]
    gap_rows = rows - base_vocab_size - len(fixed.all_tokens)
    if gap_rows <= 0 or gap_rows % config.num_gap_queries:
        raise ValueError(
            f"The embedding has {rows} rows; with {base_vocab_size} base rows, {config.num_latent_queries} [LAT] "
            f"and {config.num_action_queries} [ACT] queries that leaves {gap_rows} rows, not a whole number of "
            f"{config.num_gap_queries}-token [GAP] groups."
        )
    values["max_gap"] = gap_rows // config.num_gap_queries
    return values


def load_action_stats(norm_stats: str | Path, unnorm_key: str) -> dict[str, Tensor]:
    """Action min/max of one entry of an OpenVLA-style norm_stats.json (the official normalisation)."""
    stats = json.loads(Path(norm_stats).read_text())
    if unnorm_key not in stats:
        raise KeyError(f"{unnorm_key!r} is not in {norm_stats}; available: {sorted(stats)}.")
    action = stats[unnorm_key]["action"]
    return {key: torch.tensor(action[key], dtype=torch.float32) for key in ("min", "max")}


def _check_against_model(state: dict[str, Tensor], config: MantisConfig) -> None:
    """Build the policy on the meta device and require exactly its keys and shapes (the tied lm_head aside)."""
    expected = {k: v.shape for k, v in meta_policy(config).state_dict().items() if k != LM_HEAD}
    missing = sorted(expected.keys() - state.keys())
    unexpected = sorted(state.keys() - expected.keys())
    wrong = sorted(k for k in expected.keys() & state.keys() if state[k].shape != expected[k])
    if missing or unexpected or wrong:
        details = [
            f"{len(missing)} missing (e.g. {missing[:5]})" if missing else "",
            f"{len(unexpected)} unexpected (e.g. {unexpected[:5]})" if unexpected else "",
            "shape mismatches: "
            + ", ".join(f"{k}: {tuple(state[k].shape)} vs {tuple(expected[k])}" for k in wrong[:5])
            if wrong
            else "",
        ]
        raise ValueError(
            "The converted checkpoint does not match the configured architecture: "
            + "; ".join(d for d in details if d)
        )


def plugin_checkpoint(
    official: dict[str, Tensor],
    config: MantisConfig,
    action_stats: dict[str, Tensor],
    cameras: dict[str, tuple[int, int, int]],
) -> tuple[dict[str, Tensor], MantisConfig]:
    """The plugin's tensors for an official state dict and the config that fits them, checked key by key and
    shape by shape against the policy built on the meta device.

    ``config`` needs ``vlm_config``/``sana_config``/``vae_config`` (e.g. from ``paper_part_configs``) so the policy
    builds without downloads; the shape-determined values are taken from the checkpoint. ``cameras`` maps each
    input camera key (primary first) to its (C, H, W) shape.
    """
    if config.vlm_config is None:
        raise ValueError("config needs vlm_config (and sana_config/vae_config): see paper_part_configs.")
    state = convert_state_dict(official)
    vlm_config = copy.deepcopy(config.vlm_config)
    text_config = vlm_config.get("text_config", vlm_config)
    base_vocab_size = config.base_vocab_size or text_config["vocab_size"]
    text_config["vocab_size"] = state[EMBEDDING].shape[0]  # the Mantis rows are already in the checkpoint
    action_dim = state["action_head.action_embedder.weight"].shape[1]
    if action_stats["min"].shape != (action_dim,) or action_stats["max"].shape != (action_dim,):
        raise ValueError(
            f"The action head predicts {action_dim}-D actions but the norm stats are "
            f"{tuple(action_stats['min'].shape)}-D."
        )
    keys = list(cameras)
    config = dataclasses.replace(  # re-runs the config's validation on the inferred values
        copy.deepcopy(config),
        **infer_architecture(state, config, base_vocab_size),
        vlm_config=vlm_config,
        base_vocab_size=base_vocab_size,
        primary_camera=keys[0],
        wrist_camera=keys[1] if len(keys) > 1 else None,
        input_features={key: PolicyFeature(FeatureType.VISUAL, shape) for key, shape in cameras.items()},
        output_features={ACTION: PolicyFeature(FeatureType.ACTION, (action_dim,))},
    )
    if config.use_dvf and config.vae_config is None:
        config.vae_config = local_vae_config(config.vae_name)
    if config.use_dvf and (config.sana_config is None or config.vae_config is None):
        raise ValueError(
            "The checkpoint has a DVF head: config needs sana_config and vae_config (or a local vae_name)."
        )
    _check_against_model(state, config)
    return state, config


def convert_official(
    checkpoint: str | Path,
    output_dir: str | Path,
    config: MantisConfig,
    action_stats: dict[str, Tensor],
    cameras: dict[str, tuple[int, int, int]],
) -> MantisConfig:
    """Write ``output_dir`` (config.json, model.safetensors and both processors) from an official checkpoint
    (see ``plugin_checkpoint`` for the arguments); returns the written config."""
    state, config = plugin_checkpoint(load_official_state_dict(checkpoint), config, action_stats, cameras)
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    config.save_pretrained(output_dir)
    save_file(
        {k: v.contiguous() for k, v in state.items()}, output_dir / "model.safetensors", {"format": "pt"}
    )
    preprocessor, postprocessor = make_mantis_pre_post_processors(
        config, dataset_stats={ACTION: action_stats}
    )
    preprocessor.save_pretrained(output_dir)
    postprocessor.save_pretrained(output_dir)
    return config


def template_config(values: dict) -> MantisConfig:
    """Paper defaults overridden by a preset's ``values``, with the paper's part configs where the preset has none."""
    values = {key: value for key, value in values.items() if key != "type"}
    config = draccus.decode(MantisConfig, values)
    parts = paper_part_configs(config)
    if config.vlm_config is not None:  # the preset brings its own backbone and vocabulary
        del parts["vlm_config"], parts["base_vocab_size"]
    if (vae_config := local_vae_config(config.vae_name)) is not None:  # e.g. the tiny preset's shipped DC-AE
        parts["vae_config"] = vae_config
    parts = {key: value for key, value in parts.items() if getattr(config, key) is None}
    return draccus.decode(MantisConfig, {**values, **parts})


def _camera(value: str) -> tuple[str, tuple[int, int, int]]:
    key, _, size = value.partition("=")
    if not size:
        raise argparse.ArgumentTypeError(f"expected KEY=SIZE (square RGB camera), got {value!r}")
    return key, (3, int(size), int(size))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="mantis-convert-official", description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", type=Path, help="official checkpoint file or folder")
    parser.add_argument("--output", type=Path, required=True, help="pretrained_model folder to write")
    parser.add_argument("--norm-stats", type=Path, required=True, help="OpenVLA-style norm_stats.json")
    parser.add_argument("--unnorm-key", required=True, help="its dataset entry, e.g. libero_spatial")
    parser.add_argument(
        "--camera",
        type=_camera,
        action="append",
        help="KEY=SIZE of an input camera, primary first (default: lerobot's LIBERO keys at 512 px, "
        "the official render size; evaluate with --env.observation_height/width=512)",
    )
    parser.add_argument(
        "--preset",
        type=Path,
        help="policy preset JSON applied over the paper defaults (e.g. configs/policy/mantis_base.json)",
    )
    parser.add_argument(
        "--binarize-gripper",
        action=argparse.BooleanOptionalAction,
        help="map the gripper dim to LIBERO's -1 (open) / +1 (close) after un-normalising "
        "(default: on for libero_* unnorm keys, off otherwise)",
    )
    args = parser.parse_args(argv)

    config = template_config(json.loads(args.preset.read_text()) if args.preset else {"dtype": "bfloat16"})
    binarize = (
        args.binarize_gripper if args.binarize_gripper is not None else args.unnorm_key.startswith("libero")
    )
    config = dataclasses.replace(config, binarize_gripper=binarize)
    cameras = dict(
        args.camera or [_camera("observation.images.image=512"), _camera("observation.images.image2=512")]
    )
    try:
        converted = convert_official(
            args.checkpoint, args.output, config, load_action_stats(args.norm_stats, args.unnorm_key), cameras
        )
    except (ValueError, KeyError, FileNotFoundError) as error:
        message = (
            error.args[0] if isinstance(error, KeyError) and error.args else error
        )  # str() would quote it
        parser.exit(2, f"mantis-convert-official: error: {message}\n")
    print(
        f"Wrote {args.output} (chunk {converted.chunk_size}, max_gap {converted.max_gap}, "
        f"DVF head {'kept' if converted.use_dvf else 'absent'}, gripper "
        f"{'binarised' if converted.binarize_gripper else 'continuous'}). Evaluate with: "
        f"lerobot-eval --policy.path={args.output} ..."
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
