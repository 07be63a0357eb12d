"""The checkpoint format every tvae model writes and `load_predictor` reads.

A checkpoint is a `torch.save`d Lightning checkpoint holding `hyper_parameters` = {kind,
config (the forecaster's config dataclass as a plain dict), val_given}, `state_dict` (the
forecaster's weights under "forecaster."), and `FORMAT_KEY` = {version, kind}. It loads
with `torch.load(weights_only=True)`: no pickle of arbitrary objects, no Hydra, no Lightning.
"""

from __future__ import annotations

import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from tvae.forecaster import KINDS, forecaster_class

FORMAT_KEY = "tvae_format"
FORMAT_VERSION = 2  # 2: hyper_parameters = {kind, config, val_given}
DERIVED = "tvae_derived"  # set where a file was changed after its run: {by, from}


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load and check a tvae checkpoint; ValueError if the file is not one."""
    if not isinstance(path, str | Path):
        raise TypeError(f"a checkpoint is named by a path (str or Path), got "
                        f"{type(path).__name__}")
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint file at {path}")
    if path.suffix.lower() == ".onnx":
        raise ValueError(f"{path} is an ONNX export, not a tvae checkpoint: this needs the "
                         f"checkpoint (.ckpt) it was exported from (load_predictor runs "
                         f"exports)")
    _check_archive(path)
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for foreign files
        message = str(exc).split("\n")[0]  # not torch's advice to unpickle it unchecked
        raise ValueError(f"{path} is not a tvae checkpoint (torch.load failed: "
                         f"{message})") from None
    if not isinstance(ckpt, dict) or FORMAT_KEY not in ckpt:
        raise ValueError(f"{path} is not a tvae checkpoint (no '{FORMAT_KEY}' entry)")
    fmt = ckpt[FORMAT_KEY]
    if not isinstance(fmt, dict) or fmt.get("version") != FORMAT_VERSION:
        raise ValueError(f"{path}: unsupported tvae checkpoint format {fmt!r} (this tvae reads "
                         f"version {FORMAT_VERSION}; retrain the model with it)")
    for key in ("hyper_parameters", "state_dict"):
        if not isinstance(ckpt.get(key), dict):
            raise ValueError(f"{path}: tvae checkpoint without '{key}'")
    hp = ckpt["hyper_parameters"]
    if not isinstance(hp.get("config"), dict) or fmt.get("kind") not in KINDS:
        raise ValueError(f"{path}: tvae checkpoint without a model config, or of unknown "
                         f"model kind {fmt.get('kind')!r} (known: {', '.join(KINDS)})")
    return ckpt


def _check_archive(path: Path) -> None:
    """A checkpoint is torch's zip archive, whose entries carry CRC-32 checksums that
    torch.load does not verify: a damaged copy (bit flips, a truncated transfer) would load
    as wrong weights. Checked here in one pass over the file (~30 ms for the default TVAE)."""
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
    except (zipfile.BadZipFile, OSError, EOFError) as exc:
        raise ValueError(f"{path} is not a tvae checkpoint: not a whole torch archive ({exc}); "
                         f"an ONNX export loads from a file named *.onnx") from None
    if bad is not None:
        raise ValueError(f"{path} is damaged: its entry {bad!r} does not match the checksum "
                         f"stored with it (a corrupted copy or an interrupted transfer); copy "
                         f"the checkpoint again")


def check_resumable(path: str | Path, ckpt: Mapping[str, Any],
                    hparams: Mapping[str, Any]) -> None:
    """Resuming continues the checkpoint's training, so the configured model must be the one it
    holds (same kind, config and validation setting). Checked before anything is loaded or
    logged: a mismatch is this ValueError naming each differing key, old → new, instead of a
    state-dict error deep inside Lightning after the checkpoint's MLflow run was touched."""
    diffs = _differences(_current_form(ckpt), hparams)
    if diffs:
        raise ValueError(f"ckpt_path={path} holds another model than the one configured, so "
                         f"training cannot resume from it (checkpoint → configured): "
                         f"{'; '.join(diffs)}. Resume with the checkpoint's settings, or train "
                         "anew without ckpt_path (a best.ckpt also holds the temperature and "
                         "physics anchor fitted after training: resume from last.ckpt).")


def _current_form(ckpt: Mapping[str, Any]) -> dict[str, Any]:
    """The checkpoint's hyperparameters with its model config read by today's config class,
    so that fields added since it was written compare as their defaults (a TVAE from before
    `latent_temperature` resumes as τ = 1); a config today's code cannot read stays as it is."""
    stored = dict(ckpt["hyper_parameters"])
    try:
        cls = forecaster_class(ckpt[FORMAT_KEY]["kind"]).Config
        stored["config"] = cls.from_dict(stored["config"]).to_dict()
    except (TypeError, ValueError):
        pass
    return stored


class _Absent:
    """Stands for a key that one of the compared dicts lacks."""

    def __repr__(self) -> str:
        return "<absent>"


_ABSENT = _Absent()


def _differences(old: Mapping[str, Any], new: Mapping[str, Any], prefix: str = "") -> list[str]:
    """'key: old → new' for every leaf that differs between two nested dicts."""
    out = []
    for key in sorted(old.keys() | new.keys()):
        a, b = old.get(key, _ABSENT), new.get(key, _ABSENT)
        if isinstance(a, Mapping) and isinstance(b, Mapping):
            out += _differences(a, b, f"{prefix}{key}.")
        elif a != b:
            out.append(f"{prefix}{key}: {a!r} → {b!r}")
    return out
