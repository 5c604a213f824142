"""Checkpoints: resumable training state, and the slim inference checkpoint that ships in the package.

A checkpoint always carries the :class:`~gegs.config.ModelConfig` the weights were trained with, so
loading one never depends on the defaults of the code that loads it. Files are written to a temporary
name and renamed, so a crash mid-write never leaves a torn checkpoint behind.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import torch

from gegs.config import ModelConfig, _from_dict
from gegs.errors import InputError
from gegs.files import atomic_write

SHIPPED = Path(__file__).resolve().parent.parent / "weights" / "gegs_lite.pt"


def save(path: str | Path, payload: dict[str, Any]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write(path, lambda f: torch.save(payload, f))


# What a checkpoint written before a ModelConfig field existed was trained with: a field missing from
# its stored config takes this value, not today's default (issue #20 changed the defaults).
LEGACY = {"hue_encoding": "scalar", "point_geometry": "radial", "point_inputs": "fpfh", "patch_attention": 0,
          "descriptor_prior": False, "embedding_table": 0}


def model_config_from(d: dict) -> ModelConfig:
    known = {f.name for f in dataclasses.fields(ModelConfig)}
    stored = {**{k: v for k, v in LEGACY.items() if k not in d}, **{k: v for k, v in d.items() if k in known}}
    return _from_dict(ModelConfig, stored, ".model")


def load(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such checkpoint", expected="a .pt file written by gegs train", got="missing")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unreadable file is the same user-facing problem
        raise InputError(path, "not a GeGS checkpoint", expected="a .pt file written by gegs train",
                         got=f"{type(e).__name__}") from None
    if not isinstance(ck, dict) or "model" not in ck or "model_config" not in ck:
        raise InputError(path, "not a GeGS checkpoint", expected="keys 'model' and 'model_config'",
                         got=f"{sorted(ck) if isinstance(ck, dict) else type(ck).__name__}")
    return ck


def load_model(path: str | Path | None = None, device: str = "cpu"):
    """The network of a checkpoint (default: the shipped one), in eval mode, and its ModelConfig."""
    from gegs.model.gegs_pcr import build_model

    ck = load(path or SHIPPED)
    mcfg = model_config_from(ck["model_config"])
    net = build_model(mcfg)
    missing, unexpected = net.load_state_dict(ck["model"], strict=False)
    if missing or unexpected:
        raise InputError(path or SHIPPED, "checkpoint does not fit its model config",
                         expected="matching parameter names", got=f"missing {missing[:3]}, unexpected {unexpected[:3]}")
    return net.to(device).eval(), mcfg, ck.get("meta", {})


def export(src: str | Path, dst: str | Path = SHIPPED, extra_meta: dict | None = None) -> Path:
    """Write the slim inference checkpoint of ``src`` (a ``best.pt``) to ``dst``: LoRA adapters folded
    into their base weights (``lora_rank`` 0), no optimizer state. The shipped file is made this way."""
    from gegs.model.gegs_pcr import build_model
    from gegs.model.lora import merge_lora

    ck = load(src)
    mcfg = model_config_from(ck["model_config"])
    net = build_model(mcfg)
    net.load_state_dict(ck["model"])
    merge_lora(net)
    mcfg = dataclasses.replace(mcfg, lora_rank=0, weights="")
    meta = {**ck.get("meta", {}), **(extra_meta or {}), "exported_from": str(src)}
    return save(dst, {"model": net.state_dict(), "model_config": dataclasses.asdict(mcfg), "meta": meta})
