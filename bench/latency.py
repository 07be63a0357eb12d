"""Prediction latency of tvae predictors, side by side with the alternatives (prints, asserts
nothing; run it on a quiet machine).

    python bench/latency.py                       # default-size models, random weights
    python bench/latency.py --ckpt best.ckpt      # a trained TVAE checkpoint instead
    python bench/latency.py --calls 20            # a smoke run
    python bench/latency.py --dtypes float32      # no bfloat16 rows (slow where emulated)

Use a trained checkpoint (`make train`'s; `make bench` passes the newest) for the TVAE figures:
a trained decoder leaves most output-layer inputs dead in every sample of a trajectory, and the
predictor skips them (`tvae.nets.tvae_sampler._addmm_live`); random weights leave most live.

The query: one simulated flight, --given (30) observations, the rest of the horizon asked for
at every grid step (186 steps by default), --samples (30) samples, one CPU thread, --calls
calls per row, the rows of one model timed in turn (blocks of 50 consecutive calls of each,
see `time_interleaved`) so that load changes on the machine hit them alike.
Rows per TVAE variant and dtype:
  predict           `Predictor.predict` (checks, gridding, decoding the asked steps)
  predict+moments   the same, then reading `mean` and `cov` (lazy on the Forecast)
  predict, 5 times  five prediction times spread over the rest of the horizon
  sample() alone    the network's full-grid `sample` (no checks, no moments)
  ort               the exported model run by ONNX Runtime, 1 thread, full grid (float32)
  ort+numpy         ONNX Runtime + numpy mean/covariance at the asked steps (what a user
                    exporting by hand would write)
  session observe / session predict   a streaming session's cost per observation / forecast
The ratio columns divide each row's median by predict+moments' (>1: slower than ours).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from models import (  # noqa: E402
    VARIANTS,
    data_spec,
    flight,
    flights,
    time_calls,
    time_interleaved,
    write_checkpoint,
)

from tvae.predictor import Predictor, load_predictor  # noqa: E402


def _onnx_rows(ckpt: Path, times, obs, pred_times, n_samples: int) -> dict:
    """ONNX Runtime alone, and with numpy moments, on the same query and model."""
    from tvae.export import OnnxForecaster, export_onnx

    onnx_path = export_onnx(ckpt, ckpt.with_suffix(".onnx"))
    p = load_predictor(onnx_path)
    session = p.forecaster.session if isinstance(p.forecaster, OnnxForecaster) else None
    q = p.checker.query(times, obs, pred_times)
    feeds = {"values": q.values[None].astype(np.float32),
             "mask": q.mask[None].astype(np.float32)}
    steps = q.step  # grid-aligned query: no interpolation needed
    rng = np.random.default_rng(0)
    z = p.forecaster.latent_dim

    def run():
        feeds["eps"] = rng.standard_normal((n_samples, 1, z), dtype=np.float32)
        return session.run(["samples"], feeds)[0]

    def run_and_moments():
        x = run()[:, 0, steps]  # (S, K, D)
        mean = x.mean(0)
        centred = x - mean
        return mean, np.einsum("skd,ske->kde", centred, centred) / (n_samples - 1)

    return {"ort": run, "ort+numpy": run_and_moments}


def _session_rows(p: Predictor, times, obs, pred_times, n_samples: int) -> dict:
    """Cost of one observation (a fresh session every trajectory-length) and of a forecast."""
    state = {"s": p.session(times[0]), "i": 0}
    n = len(times)

    def observe():
        if state["i"] == n:
            state["s"], state["i"] = p.session(times[0]), 0
        state["s"].observe(times[state["i"]], obs[state["i"]])
        state["i"] += 1

    s = p.session(times[0])
    for t, y in zip(times, obs, strict=True):
        s.observe(t, y)
    return {"session observe": observe,
            "session predict": lambda: s.predict(pred_times, n_samples)}


def tvae_rows(p: Predictor, ckpt: Path | None, args, times, obs) -> dict[str, np.ndarray]:
    """Every path on the same query, timed in turn (see `time_interleaved`)."""
    g = args.given
    pred = times[0] + np.arange(g, p.n_steps) * p.dt
    five = pred[np.linspace(0, len(pred) - 1, 5).astype(int)]
    t, y, s = times[:g], obs[:g], args.samples
    q = p.checker.query(t, y, pred)
    values, mask = torch.from_numpy(q.values).float()[None], torch.from_numpy(q.mask)[None]
    fns = {
        "predict": lambda: p.predict(t, y, pred, n_samples=s),
        "predict+moments": lambda: _moments(p.predict(t, y, pred, n_samples=s)),
        "predict, 5 times": lambda: p.predict(t, y, five, n_samples=s),
        "sample() alone": lambda: p.forecaster.sample(values, mask, s),
    }
    if ckpt is not None:
        fns.update(_onnx_rows(ckpt, t, y, pred, s))
    fns.update(_session_rows(p, t, y, pred, s))
    return time_interleaved(fns, args.calls)


def _moments(f) -> None:
    return f.mean, f.cov


def _print(name: str, rows: dict[str, np.ndarray], ours: str = "predict+moments") -> None:
    ref = np.median(rows[ours]) if ours in rows else np.nan
    for row, ms in rows.items():
        med = np.median(ms)
        print(f"{name:16s} {row:18s} median {med:7.3f} ms  p99 {np.percentile(ms, 99):7.3f} ms"
              f"  ratio to {ours}: {med / ref:5.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--ckpt", help="a trained TVAE checkpoint (default: random weights)")
    parser.add_argument("--calls", type=int, default=2000)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--given", type=int, default=30)
    parser.add_argument("--samples", type=int, default=30)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--models", nargs="*", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--dtypes", nargs="*", default=["float32", "bfloat16"],
                        choices=["float32", "bfloat16"], help="the TVAE's decoder dtypes")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    times, obs = flight()
    print(f"torch {torch.__version__}, {args.threads} thread(s), {args.samples} samples, "
          f"{args.given} given observations, {args.calls} calls per row")
    measured: dict[str, dict[str, np.ndarray]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        spec = data_spec()
        for name in args.models:
            ckpt = Path(args.ckpt) if args.ckpt and name == "tvae" else \
                write_checkpoint(name, Path(tmp) / f"{name}.ckpt", spec)
            tvae = VARIANTS[name][0] == "tvae"
            for dtype in args.dtypes if tvae else ["float32"]:
                p = load_predictor(ckpt, dtype=dtype)
                label = f"{name}/{dtype}" if tvae else name
                if p.kind == "tvae":
                    rows = tvae_rows(p, ckpt if dtype == "float32" else None, args, times, obs)
                    _print(label, rows)
                    if "ort+numpy" in rows:
                        print(f"{label:16s} ==> ONNX Runtime + numpy moments / our predict"
                              f"+moments = {_ort_ratio(rows):.2f} (> 1: ours is faster)")
                else:
                    pred = times[0] + np.arange(args.given, p.n_steps) * p.dt
                    rows = {"predict": time_calls(lambda p=p, pred=pred: p.predict(
                        times[:args.given], obs[:args.given], pred, args.samples), args.calls)}
                    _print(label, rows, ours="predict")
                measured[label] = rows
                _batch(label, p, args)
    _targets(measured, trained=bool(args.ckpt))


# issue 12's targets: (model/dtype, row, statistic, bound in ms); absolute times are for the
# project's 2-core Xeon (AVX-512, AMX), one thread, the default TVAE trained by `make train`
TARGETS = [("tvae/float32", "predict", "median", 0.6), ("tvae/float32", "predict", "p99", 1.0),
           ("tvae/bfloat16", "predict", "median", 0.3), ("physics", "predict", "median", 1.0)]


def _targets(measured: dict[str, dict[str, np.ndarray]], trained: bool) -> None:
    """Each target of issue 12 whose rows were measured, with its value and met / missed."""
    stat = {"median": np.median, "p99": lambda ms: np.percentile(ms, 99)}
    values = [(f"{label} {row} {name}", stat[name](measured[label][row]), bound)
              for label, row, name, bound in TARGETS if label in measured]
    lines = [(what, value, f"<= {bound} ms", value <= bound) for what, value, bound in values]
    rows = measured.get("tvae/float32", {})
    if "ort+numpy" in rows:
        ratio = _ort_ratio(rows)
        lines.append(("ORT + numpy / our predict+moments", ratio, "> 1", ratio > 1))
    if "predict, 5 times" in rows:
        ratio = np.median(rows["predict, 5 times"]) / np.median(rows["predict"])
        lines.append(("5 times / whole horizon", ratio, "< 1", ratio < 1))
    if not lines:
        return
    print("targets (issue 12; absolute times for the project's Xeon, one thread, the trained "
          "default TVAE" + ("" if trained else ": these TVAE rows had random weights") + ")")
    for what, value, bound, met in lines:
        print(f"  {what:40s} {value:7.3f}  {bound:10s} {'met' if met else 'missed'}")


def _ort_ratio(rows: dict[str, np.ndarray]) -> float:
    """ONNX Runtime + numpy moments' median over our predict + moments' (> 1: ours faster)."""
    return float(np.median(rows["ort+numpy"]) / np.median(rows["predict+moments"]))


def _batch(label: str, p: Predictor, args) -> None:
    """A batch of different flights (the same flight repeated would flatter the live-unit
    product, `tvae.nets.tvae_sampler._addmm_live`: its samples share their live units)."""
    g, b = args.given, args.batch
    batch = flights(b, seed=11)
    times, obs = [t[:g] for t, _ in batch], [y[:g] for _, y in batch]
    pred = [t[0] + np.arange(g, p.n_steps) * p.dt for t, _ in batch]
    many = time_calls(lambda: p.predict_batch(times, obs, pred, n_samples=args.samples),
                      max(args.calls // 20, 5), warmup=3)
    print(f"{label:16s} batch of {b}: median {np.median(many):7.2f} ms = "
          f"{b / np.median(many) * 1e3:7.0f} predictions/s")


if __name__ == "__main__":
    main()
