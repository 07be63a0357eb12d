"""What an evaluation writes: results.json, the curves as CSV, the figures, and the markdown
tables (one row per model, headline numbers with their bootstrap intervals; paired error
ratios to a reference model)."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from tvae import scoring

END_STEPS = 10  # "end of the horizon": the last 10 grid steps of the model's window


def json_safe(value: Any) -> Any:
    """`value` with every non-finite float as None: strict JSON (NaN is no JSON; readers other
    than Python's refuse it). `json_numbers` reads it back."""
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def json_numbers(value: Any) -> Any:
    """A results.json as read: every null a NaN (results hold numbers, lists and strings)."""
    if isinstance(value, dict):
        return {k: json_numbers(v) for k, v in value.items()}
    if isinstance(value, list):
        return [json_numbers(v) for v in value]
    return math.nan if value is None else value


def write_outputs(results: dict[str, dict], out_dir: Path) -> list[Path]:
    """results.json, the curves as CSV, the figures and a markdown table."""
    import matplotlib.pyplot as plt

    from tvae.plots import plot_calibration, plot_error_vs_given, plot_error_vs_horizon

    out_dir.mkdir(parents=True, exist_ok=True)
    files = [out_dir / "results.json"]
    files[0].write_text(json.dumps(json_safe(results), indent=1, allow_nan=False))
    for name, r in results.items():
        h = r["horizon"]
        rows = ["step,seconds_ahead,error_mean,error_std,count"] + [
            f"{s},{s * r['dt']:.5f},{m},{d},{c}"
            for s, m, d, c in zip(h["step"], h["mean"], h["std"], h["count"], strict=True)]
        files.append(out_dir / f"{name}_error_vs_horizon.csv")
        files[-1].write_text("\n".join(rows) + "\n")
        v = r["vs_given"]
        rows = ["n_given,error_mean,ci_low,ci_high"] + [
            f"{n},{e},{lo},{hi}" for n, e, (lo, hi) in zip(v["n"], v["error"], v["ci"],
                                                           strict=True)]
        files.append(out_dir / f"{name}_error_vs_given.csv")
        files[-1].write_text("\n".join(rows) + "\n")
    for name, fig in (("error_vs_horizon.png", plot_error_vs_horizon(results)),
                      ("error_vs_given.png", plot_error_vs_given(results)),
                      ("calibration.png", plot_calibration(results))):
        fig.savefig(out_dir / name, dpi=120)
        plt.close(fig)
        files.append(out_dir / name)
    files.append(out_dir / "table.md")
    files[-1].write_text(markdown_table(results))
    return files


def markdown_table(results: dict[str, dict], given: tuple[int, ...] = (10, 30, 50, 100)) -> str:
    """One row per model: mean future error given n observations, end-of-horizon error,
    log-likelihood, energy score, per-axis 1σ/2σ coverage (each with its interval) and
    latency."""
    head = (["model", "flights"] + [f"err given {n} (m)" for n in given]
            + ["err at horizon end (m)", "loglik", "energy score (m)", "cover ±1σ (axis)",
               "cover ±2σ (axis)", "latency median (ms)"])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, r in results.items():
        v = r["vs_given"]
        errs = {n: (e, c) for n, e, c in zip(v["n"], v["error"], v["ci"], strict=True)}
        ci = r["ci"]
        cells = [name, str(r["n_flights"])] + [
            _with_ci(*errs[n]) if n in errs else "–" for n in given] + [
            _with_ci(r["error_end"], ci["error_end"]), _with_ci(r["loglik_mean"], ci["loglik"], 2),
            _with_ci(r["energy_mean"], ci["energy"]),
            _with_ci(r["coverage"]["axis_1sigma"], ci["axis_1sigma"], pct=True),
            _with_ci(r["coverage"]["axis_2sigma"], ci["axis_2sigma"], pct=True),
            f"{r['latency_ms']['median']:.2f}"]
        lines.append("| " + " | ".join(cells) + " |")
    first = next(iter(results.values()))
    return "\n".join(lines) + (
        f"\n\n[low, high]: {first['ci']['level']:.0%} bootstrap interval over flights (BCa). err "
        f"at horizon end: mean error in the last {END_STEPS} grid steps of the window, given "
        f"{first['n_given']} observations; energy score: multivariate CRPS of a future "
        "measurement (samples + sensor noise), lower is better; nominal coverage 68.3 % / "
        "95.4 % (per-axis intervals of the predicted covariance + sensor noise).\n")


def _with_ci(value: float, interval: list[float], digits: int = 3, pct: bool = False) -> str:
    if pct:
        return f"{value:.1%} [{interval[0]:.1%}, {interval[1]:.1%}]"
    return f"{value:.{digits}f} [{interval[0]:.{digits}f}, {interval[1]:.{digits}f}]"


def ratio_table(results: dict[str, dict], reference: str, level: float, resamples: int,
                seed: int, given: tuple[int, ...] = (10, 30, 50, 100)) -> str:
    """Each model's mean future error as a multiple of the reference model's, given n
    observations, with paired bootstrap intervals (the same resampled flights for both)."""
    if reference not in results:
        raise ValueError(f"reference={reference!r} is not among the compared models "
                         f"{sorted(results)}")
    ref = results[reference]
    names = [n for n in results if n != reference]
    lines = [f"| error / {reference}'s | " + " | ".join(f"given {n}" for n in given) + " |",
             "|---|" + "---|" * len(given)]
    for name in names:
        cells = []
        for n in given:
            key = f"error_given{n}"
            pair = [_totals_by_id(r, key, ref["flights"]["ids"]) for r in (results[name], ref)]
            if None in pair:
                cells.append("–")
                continue
            (sa, ca), (sb, cb) = pair
            low, high = scoring.paired_ratio_ci((sa, ca), (sb, cb), level, resamples, seed)
            cells.append(f"{(sa.sum() / ca.sum()) / (sb.sum() / cb.sum()):.2f} "
                         f"[{low:.2f}, {high:.2f}]")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + (f"\n\n[low, high]: {level:.0%} paired bootstrap interval over "
                               "flights; below 1: better than the reference.\n")


def check_same_flights(ids: Sequence[str], reference_ids: Sequence[str], what: str = "") -> None:
    """A paired comparison's two results must be on the same test flights (`what`: whose)."""
    if sorted(ids) == sorted(reference_ids):
        return
    by_index = [all(str(i).isdigit() for i in x) for x in (ids, reference_ids)]
    hint = (" (one of them names its simulated flights by index only, as results written "
            "before commit 06360c4 did: evaluate it again)") if by_index[0] != by_index[1] else ""
    raise ValueError(f"a paired comparison needs results on the same test flights; "
                     f"{what or 'these'} differ in {len(set(ids) ^ set(reference_ids))} flight "
                     f"ids{hint}")


def _totals_by_id(result: dict, key: str, ids: list[str]) -> scoring.Totals | None:
    """A result's per-flight totals of `key` in the order of `ids` (None if it lacks them);
    an error if the two results were not scored on the same flights."""
    own = result["flights"]
    if key not in own["totals"]:
        return None
    check_same_flights(own["ids"], ids)
    where = {i: k for k, i in enumerate(own["ids"])}
    order = [where[i] for i in ids]
    t = own["totals"][key]
    return np.asarray(t["sum"])[order], np.asarray(t["count"])[order]
