"""The checkpoint format every tvae model writes and `load_predictor` reads.

A checkpoint is a `torch.save`d dict (a Lightning checkpoint for trained models) holding
`hyper_parameters` (primitives only), `state_dict`, and `FORMAT_KEY` = {version, kind}. It loads
with `torch.load(weights_only=True)`: no pickle of arbitrary objects, no Hydra, no Lightning.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

FORMAT_KEY = "tvae_format"
FORMAT_VERSION = 1
_PRIMITIVES = (bool, int, float, str, type(None))


def check_primitive(value: Any, where: str) -> None:
    """TypeError unless `value` is built from primitives, lists, tuples and str-keyed dicts."""
    if isinstance(value, _PRIMITIVES):
        return
    if isinstance(value, list | tuple):
        for i, v in enumerate(value):
            check_primitive(v, f"{where}[{i}]")
        return
    if isinstance(value, dict):
        for k, v in value.items():
            if not isinstance(k, str):
                raise TypeError(f"{where} has a non-string key {k!r}")
            check_primitive(v, f"{where}.{k}")
        return
    raise TypeError(f"{where} is a {type(value).__name__}; checkpoints keep primitives only")


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load and check a tvae checkpoint; ValueError if the file is not one."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint file at {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for foreign files
        raise ValueError(f"{path} is not a tvae checkpoint (torch.load failed: {exc})") from None
    if not isinstance(ckpt, dict) or FORMAT_KEY not in ckpt:
        raise ValueError(f"{path} is not a tvae checkpoint (no '{FORMAT_KEY}' entry)")
    fmt = ckpt[FORMAT_KEY]
    if not isinstance(fmt, dict) or fmt.get("version") != FORMAT_VERSION:
        raise ValueError(f"{path}: unsupported tvae checkpoint format {fmt!r}")
    for key in ("hyper_parameters", "state_dict"):
        if not isinstance(ckpt.get(key), dict):
            raise ValueError(f"{path}: tvae checkpoint without '{key}'")
    return ckpt
