"""Pretrained parts that ship inside the package (trained here on the simulator's own frames, no download).

A `*_name` field of the config (``vlm_name``, ``processor_name``, ``vae_name``) is a local folder, a hub id, or the
name of a folder under ``lerobot_mantis/pretrained/``: ``vae_name=fetch-dcae-f8c32`` loads the shipped DC-AE and
``vlm_name=processor_name=fetch-qwen2_5_vl-tiny`` the shipped tiny backbone from any working directory.
"""

from pathlib import Path

from diffusers import AutoencoderDC

SHIPPED_DIR = Path(__file__).resolve().parents[1] / "pretrained"


def resolve_pretrained(name: str) -> str:
    """`name` itself when it is an existing folder or not a shipped name, else the shipped folder's path."""
    if Path(name).exists():
        return name
    shipped = SHIPPED_DIR / name
    return str(shipped) if shipped.is_dir() else name


def local_vae_config(vae_name: str | None) -> dict | None:
    """The DC-AE config a local or shipped `vae_name` folder holds (its ``vae/config.json``); None for a hub id, so
    that config-only builds (the official converter) use the same DC-AE a training run would load."""
    if vae_name is None:
        return None
    folder = Path(resolve_pretrained(vae_name))
    if not (folder / "vae" / "config.json").is_file():
        return None
    return dict(AutoencoderDC.load_config(folder, subfolder="vae"))
