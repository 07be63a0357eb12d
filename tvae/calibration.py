"""Post-hoc calibration of a TVAE on validation flights: one latent temperature τ.

Predictions draw z = μ + τ·σ·ε (`TVAEConfig.latent_temperature`). τ is fitted so that the
per-axis ±1σ coverage of the *measurement* predictive distribution — future observations inside
mean ± the square root of the diagonal of `measurement_cov` (sample covariance + learned sensor
noise), exactly what `tvae.metrics.coverage` and `tvae-eval` report — is nominal (68.27 %) on
the validation flights, pooled over several numbers of given observations. The samples use
fixed seeds (common random numbers), so coverage is a step function of τ, increasing over the
useful range (not always far outside it: a very wide latent spread can decode to trajectories
whose sample mean moves away); a bracket around nominal is found by doubling or halving τ, then
bisected in log τ. Every flight gets its own draws (`tvae.streams.trajectory_seeds`), and the
coverage is pooled over `repeats` seeds, aiming at its expectation over draws (with one
seed's draws for every flight, they had shifted the coverage of all flights together, by ~2
points on the MPI flights). A calibrated checkpoint is
the same checkpoint with that one number of its config changed.

    tvae-calibrate ckpt=outputs/train/<run>/checkpoints/best.ckpt [out=<path>] [data=real ...]
    tvae-calibrate ckpt=... data=real anchor.enabled=true   # the physics anchor first, then τ
    tvae-train ... calibration.enabled=true      # fit τ after training, before the test
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import hydra
import numpy as np
from omegaconf import DictConfig

from tvae import metrics
from tvae.anchor import AnchorError
from tvae.checkpoint import DERIVED, FORMAT_KEY, read_checkpoint
from tvae.checkpointing import save_atomically
from tvae.config import CONFIG_DIR, input_errors, instantiate, silence_benign_warnings
from tvae.forecaster import flight_arrays
from tvae.heldout import SeenFlightsError, check_unseen, run_split
from tvae.nets.tvae import TVAEConfig
from tvae.predictor import Predictor, build_predictor
from tvae.query import check_counts

log = logging.getLogger(__name__)

NOMINAL = metrics.NOMINAL["axis_1sigma"]
KEY = "latent_temperature"
# the search stays inside [TAU_MIN, TAU_MAX] and stops when the bracket is this narrow
TAU_MIN, TAU_MAX, TAU_RATIO = 1e-2, 1e2, 1.002
Flights = Sequence[tuple[np.ndarray, np.ndarray]]


class CalibrationError(ValueError):
    """τ cannot be fitted: wrong model kind, no validation flights, nominal not reachable."""


@dataclass(frozen=True)
class Calibration:
    """A fitted temperature and the validation coverage (per-axis ±1σ, pooled over `given`)
    with the checkpoint's temperature (`before`) and with the fitted one (`after`)."""

    temperature: float
    initial_temperature: float
    before: float
    after: float
    given: tuple[int, ...]
    n_flights: int
    n_points: int  # scored future observations (each counted once per axis in coverage)
    nominal: float = NOMINAL

    def metrics(self, prefix: str = "calibration/") -> dict[str, float]:
        return {f"{prefix}temperature": self.temperature,
                f"{prefix}initial_temperature": self.initial_temperature,
                f"{prefix}val_coverage_axis_1sigma_before": self.before,
                f"{prefix}val_coverage_axis_1sigma_after": self.after}

    def describe(self) -> str:
        return (f"latent temperature {self.initial_temperature:.4g} → {self.temperature:.4g}: "
                f"per-axis ±1σ coverage on {self.n_flights} validation flights "
                f"({self.n_points} future points, given {list(self.given)}) "
                f"{self.before:.1%} → {self.after:.1%} (nominal {self.nominal:.1%})")


def tvae_parts(ckpt: dict[str, Any], source: str, what: str = "latent temperature to calibrate"
               ) -> tuple[dict[str, Any], dict[str, Any]]:
    """(config, forecaster state dict) of a TVAE checkpoint; CalibrationError for other kinds
    (they have no `what`)."""
    kind = ckpt[FORMAT_KEY]["kind"]
    if kind != "tvae":
        raise CalibrationError(f"{source}: a {kind} model has no {what}; only TVAE checkpoints "
                               "(model=tvae or tvae_ci) have one")
    # through the config class: a checkpoint from before the temperature existed gets τ = 1
    config = TVAEConfig.from_dict(ckpt["hyper_parameters"]["config"]).to_dict()
    state = {k.removeprefix("forecaster."): v for k, v in ckpt["state_dict"].items()
             if k.startswith("forecaster.")}
    return dict(config), state


class _Coverage:
    """Validation coverage as a function of τ, with the same draws for every τ."""

    def __init__(self, config: dict[str, Any], state: dict[str, Any], flights: Flights,
                 given: Sequence[int], n_samples: int, seed: int, repeats: int) -> None:
        if not flights:
            raise CalibrationError("calibration needs validation flights, and there are none")
        self.config, self.state = config, state
        self.n_samples, self.repeats = int(n_samples), int(repeats)
        if self.repeats < 1:
            raise CalibrationError(f"calibration.repeats must be at least 1, got {repeats}")
        self.seeds = [int(seed) + r for r in range(self.repeats)]  # (each flight its own draws)
        probe = self.predictor(float(config[KEY]))
        usable = metrics.usable_lengths(flights, probe.horizon)
        longest = max(usable, default=0)
        given = _counts("calibration.given", given)
        self.given = tuple(n for n in given if n < min(longest, probe.n_steps))
        if not self.given:
            raise CalibrationError(
                f"no validation flight has more than min(given) = {min(given)} observations "
                f"inside the horizon (longest: {longest}): give smaller calibration.given")
        skipped = sorted(set(int(n) for n in given) - set(self.given))
        if skipped:
            log.warning("calibration: given %s skipped (validation flights too short)", skipped)
        self.flights = list(flights)
        self.n_flights = sum(1 for n in usable if n > min(self.given))
        self.n_points = 0
        self.seen: dict[float, float] = {}

    def predictor(self, tau: float) -> Predictor:
        return build_predictor("tvae", {**self.config, KEY: float(tau)}, self.state)

    def __call__(self, tau: float) -> float:
        if tau not in self.seen:
            p = self.predictor(tau)
            scores = metrics.concat([
                metrics.forecast_flights(p, self.flights, n, self.n_samples, s,
                                         stream="calibration")
                for n in self.given for s in self.seeds])
            self.n_points = len(scores.error) // self.repeats
            self.seen[tau] = metrics.coverage(scores)["axis_1sigma"]
        return self.seen[tau]


def fit_temperature(config: dict[str, Any], state: dict[str, Any], flights: Flights,
                    given: Sequence[int] = (10, 30, 50), n_samples: int = 30,
                    seed: int = 0, repeats: int = 8) -> Calibration:
    """The τ whose per-axis ±1σ validation coverage is closest to nominal (CalibrationError if
    no τ in [TAU_MIN, TAU_MAX] reaches it: the message gives the range reached)."""
    cover = _Coverage(config, state, flights, given, n_samples, seed, repeats)
    tau0 = float(config[KEY])
    before = cover(tau0)
    # bracket nominal between lo (under) and hi (at or over), doubling / halving from tau0
    lo, hi = (tau0, None) if before < NOMINAL else (None, tau0)
    while hi is None:
        nxt = min(2 * lo, TAU_MAX)
        if cover(nxt) >= NOMINAL:
            hi = nxt
        elif nxt >= TAU_MAX:
            raise _unreachable(cover, "under")
        else:
            lo = nxt
    while lo is None:
        nxt = max(hi / 2, TAU_MIN)
        if cover(nxt) < NOMINAL:
            lo = nxt
        elif nxt <= TAU_MIN:
            raise _unreachable(cover, "over")
        else:
            hi = nxt
    while hi / lo > TAU_RATIO:
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if cover(mid) < NOMINAL else (lo, mid)
    tau = min((lo, hi), key=lambda t: abs(cover(t) - NOMINAL))
    return Calibration(tau, tau0, before, cover(tau), cover.given, cover.n_flights,
                       cover.n_points)


def _unreachable(cover: _Coverage, side: str) -> CalibrationError:
    """Nominal is not reached: the message gives the τ tried and the coverage range seen."""
    taus, seen = min(cover.seen), cover.seen.values()
    why = ("the learned sensor noise alone covers more than nominal (the noise model is too "
           "wide for these flights)" if side == "over" else
           "even a wide latent spread does not cover the validation flights (the mean or the "
           "noise model is off)")
    return CalibrationError(
        f"no latent temperature reaches the nominal per-axis ±1σ coverage of {NOMINAL:.1%} on "
        f"the validation flights: τ from {taus:.3g} to {max(cover.seen):.3g} gives "
        f"{min(seen):.1%} to {max(seen):.1%} (given {list(cover.given)}); {why}")


def check_temperature(temperature: Any) -> float:
    """A τ given by hand: a number in the fit's range [TAU_MIN, TAU_MAX] (beyond it the
    forecasts are degenerate or spread over kilometres), else a CalibrationError."""
    if isinstance(temperature, bool) or not isinstance(temperature, int | float) or \
            not TAU_MIN <= temperature <= TAU_MAX:
        raise CalibrationError(f"temperature must be a number in [{TAU_MIN:g}, {TAU_MAX:g}] "
                               f"(the range the fit searches), got {temperature!r}")
    return float(temperature)


def set_temperature(config: dict[str, Any], state: dict[str, Any], flights: Flights,
                    temperature: float, given: Sequence[int] = (10, 30, 50),
                    n_samples: int = 30, seed: int = 0, repeats: int = 8) -> Calibration:
    """No fit: τ set by hand, with the validation coverage before and after, measured as
    `fit_temperature` does."""
    temperature = check_temperature(temperature)
    cover = _Coverage(config, state, flights, given, n_samples, seed, repeats)
    tau0 = float(config[KEY])
    return Calibration(temperature, tau0, cover(tau0), cover(temperature),
                       cover.given, cover.n_flights, cover.n_points)


def calibrate_checkpoint(ckpt_path: str | Path, out: str | Path | None, flights: Flights,
                         given: Sequence[int] = (10, 30, 50), n_samples: int = 30,
                         seed: int = 0, repeats: int = 8,
                         temperature: float | None = None,
                         fields: dict[str, Any] | None = None,
                         derived: bool = False) -> Calibration:
    """Fit τ on `flights` for the TVAE checkpoint at `ckpt_path` with its config `fields`
    replaced (a fitted anchor's) (or take `temperature` as it is) and write the checkpoint
    with both to `out` (atomically; None: write nothing), `derived`: marked as no longer its
    training run's own (DERIVED: tvae-eval scores it in a run of its own)."""
    ckpt = read_checkpoint(ckpt_path)
    config, state = tvae_parts(ckpt, str(ckpt_path))
    config.update(fields or {})
    if temperature is None:
        result = fit_temperature(config, state, flights, given, n_samples, seed, repeats)
    else:
        result = set_temperature(config, state, flights, temperature, given, n_samples, seed,
                                 repeats)
    if out is not None:
        ckpt["hyper_parameters"]["config"] = {**config, KEY: result.temperature}
        if derived:
            ckpt[DERIVED] = {"by": "tvae-calibrate", "from": str(Path(ckpt_path).resolve())}
        save_atomically(ckpt, out)
    return result


def _flights(cfg: DictConfig, config: dict[str, Any], ckpt: Path, run_id: str | None
             ) -> dict[str, list[tuple[np.ndarray, np.ndarray]]]:
    """cfg.data's training and validation flights, on the checkpoint's grid (else a
    ValueError), checked against the model's split: τ and the anchor's blend are fitted on
    validation flights that are neither its training nor its test flights, the anchor's ball
    model on flights that are not its test flights (the split.json beside the checkpoint, else
    in its run folder, else MLflow run `run_id`'s: `tvae.heldout.run_split`)."""
    silence_benign_warnings()
    dm = instantiate(cfg, "data")
    dm.setup("fit")
    dm.spec.check_model_grid(config["n_steps"], config["dt"], config["dim"])
    split = dm.split()
    if split is not None:
        model_split = run_split(ckpt, run_id, cfg.paths.mlflow_uri)
        fits = [what for what, fitted in (("the calibration", cfg.get("temperature") is None),
                                          ("the anchor's blend", cfg.anchor.enabled)) if fitted]
        if fits:  # (a τ given by hand fits nothing)
            check_unseen(model_split, split, split["val"], ("train", "test"),
                         f"to fit {' and '.join(fits)} on")
        if cfg.anchor.enabled:
            check_unseen(model_split, split, split["train"], ("test",), "to fit the anchor on")
    return {name: flight_arrays(dm, name) for name in ("train", "val")}


def _counts(name: str, value: Any) -> list[int]:
    try:
        return check_counts(name, value)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(str(exc)) from None


def _inputs(cfg: DictConfig) -> tuple[Path, Path, list[int], list[int], dict[str, Flights]]:
    """`tvae-calibrate`'s checkpoint, output path, numbers of given observations (τ's, the
    anchor's) and flights, each checked before anything is fitted."""
    if not cfg.get("ckpt"):
        raise ValueError("give the checkpoint to calibrate: ckpt=<checkpoint path>")
    ckpt = Path(cfg.ckpt)
    out = Path(cfg.out) if cfg.get("out") else ckpt.with_name(f"{ckpt.stem}.calibrated.ckpt")
    if out.suffix.lower() == ".onnx":
        raise CalibrationError(f"out={out} names an ONNX file, but a calibrated model is a "
                               f"checkpoint: write a .ckpt, then export it with tvae-export")
    if cfg.get("temperature") is not None:  # checked before the data is read
        check_temperature(cfg.temperature)
    given = _counts("calibration.given", cfg.calibration.given)
    knots = _counts("anchor.given", cfg.anchor.given) if cfg.anchor.enabled else []
    saved = read_checkpoint(ckpt)
    config, _ = tvae_parts(saved, str(ckpt))  # before any data is read
    return ckpt, out, given, knots, _flights(cfg, config, ckpt, saved.get("mlflow_run_id"))


def calibrate(cfg: DictConfig) -> Calibration:
    """`tvae-calibrate`: fit τ for cfg.ckpt on cfg.data's validation flights (or take
    cfg.temperature) and write the checkpoint with it to cfg.out (default: <ckpt
    stem>.calibrated.ckpt beside it); with anchor.enabled, fit the physics anchor first
    (`tvae.anchor`: the ball model on the training flights), as training does."""
    with input_errors():  # (a bad setting, checkpoint or data file: its message)
        ckpt, out, given, knots, flights = _inputs(cfg)
    anchor: dict[str, Any] = {}
    if cfg.anchor.enabled:  # (written with τ at the end: a failed fit of τ writes nothing)
        from tvae.anchor import anchor_checkpoint

        anchored = anchor_checkpoint(ckpt, None, flights["train"], flights["val"],
                                     knots, int(cfg.anchor.n_samples),
                                     int(cfg.anchor.seed))
        print(anchored.describe())
        anchor = anchored.fields
    settings = cfg.calibration
    result = calibrate_checkpoint(ckpt, out, flights["val"], given,
                                  int(settings.n_samples), int(settings.seed),
                                  int(settings.repeats), cfg.get("temperature"), anchor,
                                  derived=True)
    print(result.describe())
    print(f"written: {out}")
    return result


@hydra.main(version_base="1.3", config_path=CONFIG_DIR, config_name="calibrate")
def main(cfg: DictConfig) -> float:
    try:
        return calibrate(cfg).temperature
    except (CalibrationError, AnchorError, SeenFlightsError) as exc:
        raise SystemExit(f"tvae-calibrate: {exc}") from None


if __name__ == "__main__":
    main()
