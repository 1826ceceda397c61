"""Parameters per component of the paper-scale Mantis, built on the `meta` device (no weights, no download).

    .venv/bin/python benchmarks/param_count.py [--preset configs/policy/mantis_base.json] [--tolerance 0.05]

The base preset is built with the public configs of Qwen2.5-VL-3B-Instruct, Sana 600M 512px and DC-AE f32c32
(`lerobot_mantis.model.paper_parts`), a 12 x 2048 connector and a DiT-L action head, and compared with the paper's
"3.7B in the backbone, 1.4B in the DVF head, 0.3B in the action head, and 0.3B in the VAE" (5.8B in total).
Exits with status 1 if a component is off by more than the tolerance.
"""

import argparse
import sys
from pathlib import Path

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.utils.constants import ACTION

from lerobot_mantis.checkpoint.model_card import component_parameters
from lerobot_mantis.configuration_mantis import MantisConfig
from lerobot_mantis.model.paper_parts import paper_part_configs
from lerobot_mantis.modeling_mantis import MantisPolicy
from lerobot_mantis.tools.meta_policy import meta_policy

REPO = Path(__file__).resolve().parents[1]
PAPER_BILLIONS = {"backbone": 3.7, "DVF head": 1.4, "action head": 0.3, "VAE": 0.3, "total": 5.8}


def build_on_meta(preset: Path) -> MantisPolicy:
    """The preset with the paper's part configs and LIBERO-shaped features (two cameras, 7-D action)."""
    config = MantisConfig.from_preset(preset, device="cpu")
    config = MantisConfig.from_preset(preset, **paper_part_configs(config), device="cpu")
    config.input_features = {
        "observation.images.image": PolicyFeature(FeatureType.VISUAL, (3, 512, 512)),
        "observation.images.image2": PolicyFeature(FeatureType.VISUAL, (3, 256, 256)),
    }
    config.output_features = {ACTION: PolicyFeature(FeatureType.ACTION, (7,))}
    return meta_policy(config)


ROWS = {
    "  ViT + merger": "ViT + merger",
    "  LLM (embedding incl. 39 Mantis rows, tied lm_head)": "LLM",
    "backbone": "backbone",
    "  connector (12 x 2048 encoder + MLP projector)": "connector",
    "  Sana 600M 512px transformer": "Sana",
    "DVF head": "DVF head",
    "action head": "action head",
    "VAE": "VAE",
    "total": "total",
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", type=Path, default=REPO / "configs" / "policy" / "mantis_base.json")
    parser.add_argument("--tolerance", type=float, default=0.05, help="allowed relative difference")
    args = parser.parse_args(argv)

    parameters = component_parameters(build_on_meta(args.preset))
    counts = {label: parameters[key] for label, key in ROWS.items()}
    print(f"{'component':56s} {'params':>9s} {'paper':>6s} {'diff':>7s}")
    failed = []
    for name, value in counts.items():
        paper = PAPER_BILLIONS.get(name)
        line = f"{name:56s} {value / 1e9:8.3f}B"
        if paper is not None:
            diff = value / 1e9 / paper - 1
            line += f" {paper:5.1f}B {diff:+7.1%}"
            if abs(diff) > args.tolerance:
                failed.append(name)
        print(line)
    sana_only = counts["  Sana 600M 512px transformer"] / 1e9 / PAPER_BILLIONS["DVF head"] - 1
    print(
        f"\nThe paper's 1.4B DVF head is the connector plus Sana: Sana alone would be {sana_only:+.0%} off. "
        "The VAE is counted apart from the DVF head, as in the paper."
    )
    if failed:
        print(f"Outside ±{args.tolerance:.0%}: {', '.join(failed)}")
        return 1
    print(f"All components within ±{args.tolerance:.0%} of the paper.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
