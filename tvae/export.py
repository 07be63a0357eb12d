"""`tvae-export`: the TVAE's sampling path as an ONNX model, and its loader for ONNX Runtime.

    tvae-export ckpt=outputs/train/<run>/checkpoints/best.ckpt out=tvae.onnx
    p = tvae.load_predictor("tvae.onnx")      # same predict() contract, run by ONNX Runtime

The graph maps values (B, T, D) float32 metres (zero where unobserved), mask (B, T) float32
0/1 and eps (S, B, Z) standard-normal draws to samples (S, B, T, D) metres: encoder, latents
z = μ + σ·eps, decoder and de-standardisation. Drawing eps, putting observations on the grid
and taking moments is the caller's part; everything needed for it is in the model's metadata
(`METADATA_KEYS`), so C++ code on a robot needs only the .onnx file. A physics-anchored TVAE
(`tvae.anchor`) keeps its anchor in the metadata's config (`anchor_*`): the graph is the TVAE
alone, and the loader below applies the anchor in Python as the torch predictor does; other
callers blend the means themselves.
"""

from __future__ import annotations

import hashlib
import json
import sys
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from tvae.anchor import PhysicsAnchor
from tvae.cli import clean_errors, int_arg, parse_args
from tvae.extras import optional_module
from tvae.nets.tvae import TrajectoryVAE, TVAEConfig

FORMAT = {"name": "tvae-onnx", "version": 1}
METADATA_KEYS = ("tvae_format", "config", "n_steps", "dim", "dt", "latent_dim", "loc", "scale",
                 "noise_var", "signature")
SIGNATURE = ("values (B, T, D) float32 metres, zero where unobserved; mask (B, T) float32 1 = "
             "observed; eps (S, B, Z) float32 ~ N(0, 1) -> samples (S, B, T, D) float32 metres "
             "at times t_start + dt * (0 .. T-1); several observations on one step are averaged; "
             "with anchor_given in config (a physics-anchored TVAE) the graph is the TVAE alone: "
             "blend its sample mean with the ball model's forecast as tvae.anchor describes")


MIN_OPSET = 13
# metadata entry holding the SHA-256 (hex, a JSON string like every entry) of the file as
# written with _UNSIGNED in its place
CHECKSUM_KEY = "sha256"
_UNSIGNED = "unsigned-" + "." * 55  # as long as a hex SHA-256: 64 characters


def _highest_opset() -> int:
    """The highest opset of this torch's TorchScript exporter (20 in torch 2.13)."""
    from torch.onnx import _constants

    return int(getattr(_constants, "ONNX_TORCHSCRIPT_EXPORTER_MAX_OPSET", 20))


class _SamplingPath(nn.Module):
    """What is exported: the TVAE's sampling path for given draws, on the whole grid."""

    def __init__(self, net: TrajectoryVAE) -> None:
        super().__init__()
        self.net = net

    def forward(self, values: torch.Tensor, mask: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
        return self.net.decode_draws(values, mask, eps)


def export_onnx(ckpt: str | Path, out: str | Path, opset: int = 17) -> Path:
    """Write the checkpoint's TVAE as ONNX with its grid, scaling and noise as metadata."""
    import onnx

    from tvae.predictor import load_predictor

    if Path(ckpt).suffix.lower() == ".onnx":
        raise ValueError(f"ckpt={ckpt} is already an ONNX export: tvae-export takes the "
                         f"checkpoint (.ckpt) to export")
    predictor = load_predictor(ckpt)
    if predictor.kind != "tvae":
        raise ValueError(f"{ckpt}: only tvae models export to ONNX, this is a {predictor.kind}")
    net: TrajectoryVAE = predictor.forecaster
    cfg = net.config
    example = (torch.zeros(1, cfg.n_steps, cfg.dim), torch.ones(1, cfg.n_steps),
               torch.zeros(2, 1, cfg.latent_dim))
    out = Path(out)
    if out.suffix.lower() != ".onnx":  # what `load_predictor` tells an export by
        raise ValueError(f"out must name a *.onnx file, got {str(out)!r}")
    highest = _highest_opset()
    if not MIN_OPSET <= opset <= highest:  # checked here: torch's error prints the graph
        raise ValueError(f"opset must be in [{MIN_OPSET}, {highest}] (the graph needs "
                         f"Unflatten, from opset 13; torch {torch.__version__}'s exporter "
                         f"goes to {highest}), got {opset}")
    out.parent.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():  # the TorchScript exporter is chosen on purpose: it
        warnings.filterwarnings("ignore", "You are using the legacy TorchScript")  # needs no
        try:  # onnxscript and exports this plain feed-forward graph exactly
            torch.onnx.export(
                _SamplingPath(net).eval(), example, str(out), dynamo=False,
                opset_version=opset, input_names=["values", "mask", "eps"],
                output_names=["samples"],
                dynamic_axes={"values": {0: "B"}, "mask": {0: "B"}, "eps": {0: "S", 1: "B"},
                              "samples": {0: "S", 1: "B"}},
            )
        except OSError:
            raise
        except Exception as exc:  # the exporter's own types, e.g. for an opset it lacks
            raise ValueError(f"the ONNX export with opset {opset} failed: "
                             f"{str(exc).strip().splitlines()[0]}") from None
    model = onnx.load(str(out))
    meta = {"tvae_format": FORMAT, "config": cfg.to_dict(), "n_steps": cfg.n_steps,
            "dim": cfg.dim, "dt": cfg.dt, "latent_dim": cfg.latent_dim, "loc": list(cfg.loc),
            "scale": list(cfg.scale), "noise_var": net.noise_var.detach().tolist(),
            "signature": SIGNATURE}
    for key in (*METADATA_KEYS, CHECKSUM_KEY):
        entry = model.metadata_props.add()
        entry.key, entry.value = key, json.dumps(meta.get(key, _UNSIGNED))
    data = model.SerializeToString()
    if data.count(_UNSIGNED.encode()) != 1:  # (a weight would have to spell it out)
        raise ValueError("the export's checksum cannot be placed: export again")
    digest = hashlib.sha256(data).hexdigest()
    tmp = out.with_name(out.name + ".part")  # a crash mid-write leaves no half model
    tmp.write_bytes(data.replace(_UNSIGNED.encode(), digest.encode()))
    tmp.replace(out)
    return out


def _check_digest(path: Path, data: bytes, digest: Any) -> None:
    """The SHA-256 that `export_onnx` put in the metadata must be the file's (taken with the
    digest's place blank): ONNX Runtime loads a model whose weights were damaged in a copy
    without a word, and predicts with the wrong weights."""
    if not isinstance(digest, str):
        raise ValueError(f"{path} carries no checksum (metadata {CHECKSUM_KEY!r}): it was not "
                         f"written by this tvae-export; export the checkpoint again")
    if len(digest) != len(_UNSIGNED) or data.count(digest.encode()) != 1 or \
            hashlib.sha256(data.replace(digest.encode(), _UNSIGNED.encode())).hexdigest() \
            != digest:
        raise ValueError(f"{path} is damaged: its bytes do not match the checksum written "
                         f"with it (a corrupted copy or an interrupted transfer); copy or "
                         f"export it again")


class OnnxForecaster:
    """An exported TVAE run by ONNX Runtime, with the forecaster attributes `Predictor` uses."""

    min_observations = 0

    def __init__(self, path: str | Path, threads: int = 1) -> None:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no ONNX model at {path}")
        self._load(path, path.read_bytes(), threads)

    def __getstate__(self) -> dict[str, Any]:
        """Copies and pickles carry the model's bytes (a session cannot be pickled) and
        start their own session from them."""
        return {"path": self.path, "model": self._model, "threads": self.threads}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self._load(state["path"], state["model"], state["threads"])

    def _load(self, path: Path, model: bytes, threads: int) -> None:
        ort = optional_module("onnxruntime", "onnx")
        self.path, self._model, self.threads = path, model, threads
        options = ort.SessionOptions()
        options.intra_op_num_threads, options.inter_op_num_threads = threads, 1
        try:
            self.session = ort.InferenceSession(model, options,
                                                providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types
            raise ValueError(f"{path} is not an ONNX model ({exc})") from None
        meta = self.session.get_modelmeta().custom_metadata_map
        if _json(meta.get("tvae_format")) != FORMAT:
            raise ValueError(f"{path} is not a tvae ONNX export (metadata 'tvae_format' is "
                             f"{meta.get('tvae_format')!r}, expected {FORMAT})")
        try:
            self.config = TVAEConfig.from_dict(_metadata(meta, "config", dict))
            self.noise_var = np.array(_metadata(meta, "noise_var", list), dtype=np.float64)
            if self.noise_var.shape != (self.config.dim,):
                raise ValueError(f"'noise_var' has shape {self.noise_var.shape}, not "
                                 f"({self.config.dim},)")
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{path}: its tvae metadata is damaged ({exc}); export the "
                             f"checkpoint again with tvae-export") from None
        _check_digest(path, model, _json(meta.get(CHECKSUM_KEY)))
        self.latent_dim = self.config.latent_dim
        self.anchor = PhysicsAnchor.of(self.config)  # applied by the predictor, in Python

    def sampler(self, dtype: torch.dtype = torch.float32) -> OnnxForecaster:
        """The sampling path (the graph itself; it runs in float32)."""
        return self

    def sample_steps(self, values: torch.Tensor, mask: torch.Tensor, eps: torch.Tensor,
                     steps: np.ndarray | None = None,
                     span: tuple[int, int] | None = None) -> torch.Tensor:
        """As `TVAESampler.sample_steps` (the graph decodes every step; span is unused)."""
        feeds = {"values": np.ascontiguousarray(values.numpy(), dtype=np.float32),
                 "mask": mask.numpy().astype(np.float32),
                 "eps": np.ascontiguousarray(eps.numpy(), dtype=np.float32)}
        out = torch.from_numpy(self.session.run(["samples"], feeds)[0])  # (S, B, T, D)
        return out if steps is None else out[:, :, torch.from_numpy(steps)]


def _json(text: str | None) -> Any:
    """A metadata entry's JSON value; None where it is missing or not JSON."""
    try:
        return None if text is None else json.loads(text)
    except json.JSONDecodeError:
        return None


def _metadata(meta: dict[str, str], key: str, kind: type) -> Any:
    """The JSON value of metadata entry `key`, which must be a `kind`; else a ValueError
    naming the entry."""
    value = _json(meta.get(key))
    if not isinstance(value, kind):
        raise ValueError(f"metadata entry {key!r} is missing or not a JSON {kind.__name__}: "
                         f"{meta.get(key)!r:.80}")
    return value


def main(argv: list[str] | None = None) -> None:
    args = parse_args(sys.argv[1:] if argv is None else argv, ("ckpt", "out"), {"opset": "17"},
                      __doc__.split("\n\n")[0] + "\n\n    tvae-export ckpt=<checkpoint> "
                      "out=<file>.onnx [opset=17]")
    with clean_errors("tvae-export"):
        out = export_onnx(args["ckpt"], args["out"], int_arg(args, "opset", 1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
