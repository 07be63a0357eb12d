"""Post-hoc calibration (tvae.calibration): the fitted latent temperature makes the validation
coverage nominal from either side, the written checkpoint loads, errors say what is wrong, and
training with calibration.enabled stores it in the best checkpoint before the test."""

from pathlib import Path

import hydra
import numpy as np
import pytest
import torch

from tests.conftest import TINY
from tvae import load_predictor, metrics
from tvae.calibration import (
    NOMINAL,
    Calibration,
    CalibrationError,
    calibrate,
    calibrate_checkpoint,
)
from tvae.checkpoint import read_checkpoint
from tvae.forecaster import flight_arrays
from tvae.train import run_training

GIVEN = (10, 30, 50)
TOLERANCE = 0.01  # |validation coverage - nominal| after calibration (~6000 z-scores)
# the tiny model's learned noise covers more than nominal by itself after 2 epochs; with a small
# sensor noise (log-variance, standardised units) the latent spread decides the coverage. Its
# latent barely moves the 2-epoch decoder, so nominal needs τ ≈ 10: τ = 30 starts over-dispersed
# (~75 %), τ = 3 under-dispersed (~40 %)
SHARP_LOG_NOISE = -8.0
OVER, UNDER = 30.0, 3.0


def _variant(src: Path, dst: Path, tau: float | None = None, log_noise: float | None = None,
             kind: str | None = None) -> Path:
    ckpt = torch.load(src, weights_only=True)
    if tau is not None:
        ckpt["hyper_parameters"]["config"]["latent_temperature"] = tau
    if log_noise is not None:
        ckpt["state_dict"]["forecaster.log_noise"].fill_(log_noise)
    if kind is not None:
        ckpt["tvae_format"]["kind"] = kind
    torch.save(ckpt, dst)
    return dst


def _val_flights(cfg):
    dm = hydra.utils.instantiate(cfg.data)
    dm.setup("fit")
    return flight_arrays(dm, "val")


@pytest.fixture(scope="module")
def val_flights(tiny_run):
    return _val_flights(tiny_run["cfg"])


def _coverage(ckpt: Path, flights, seed: int = 0, stream: str = "calibration") -> float:
    """Per-axis ±1σ coverage as tvae-eval computes it, pooled over GIVEN, from the draws of
    `stream` (the calibration's own, unless tvae-eval's: "evaluation")."""
    p = load_predictor(ckpt)
    scores = metrics.concat([metrics.forecast_flights(p, flights, n, 30, seed, stream=stream)
                             for n in GIVEN])
    return metrics.coverage(scores)["axis_1sigma"]


@pytest.mark.parametrize("start", [OVER, UNDER])
def test_fitted_temperature_makes_validation_coverage_nominal(tiny_run, val_flights, tmp_path,
                                                              start):
    ckpt = _variant(tiny_run["ckpt"], tmp_path / "in.ckpt", tau=start, log_noise=SHARP_LOG_NOISE)
    original = ckpt.read_bytes()
    out = tmp_path / "out.ckpt"
    result = calibrate_checkpoint(ckpt, out, val_flights, GIVEN, n_samples=30, seed=0,
                                  repeats=1)
    # over- or under-dispersed at the start: both moved to nominal
    assert (result.before > NOMINAL + 0.03) if start == OVER else (result.before < NOMINAL - 0.2)
    assert abs(result.after - NOMINAL) < TOLERANCE
    assert result.initial_temperature == start and result.given == GIVEN
    assert UNDER < result.temperature < OVER
    # the input is untouched; the output is the same model with only τ changed, and scoring
    # it through load_predictor, as tvae-eval does, gives the reported coverage
    assert ckpt.read_bytes() == original
    src, new = read_checkpoint(ckpt), read_checkpoint(out)
    assert new["hyper_parameters"]["config"] == {**src["hyper_parameters"]["config"],
                                                 "latent_temperature": result.temperature}
    for k, v in src["state_dict"].items():
        torch.testing.assert_close(new["state_dict"][k], v, rtol=0, atol=0)
    assert load_predictor(out).config.latent_temperature == result.temperature
    assert _coverage(out, val_flights) == pytest.approx(result.after)
    assert _coverage(ckpt, val_flights) == pytest.approx(result.before)
    # tvae-eval's draws are not the fit's (each stream its own): nominal with those too
    assert abs(_coverage(out, val_flights, stream="evaluation") - NOMINAL) < 2 * TOLERANCE


def test_both_starts_find_the_same_temperature(tiny_run, val_flights, tmp_path):
    results = [calibrate_checkpoint(_variant(tiny_run["ckpt"], tmp_path / f"{t}.ckpt", tau=t,
                                             log_noise=SHARP_LOG_NOISE), tmp_path / f"{t}.out",
                                    val_flights, GIVEN, repeats=2) for t in (OVER, UNDER)]
    assert results[0].temperature == pytest.approx(results[1].temperature, rel=0.01)
    # repeats=2 pools two seeds' draws (as many points each): the mean of their coverages
    out = tmp_path / f"{OVER}.out"
    pooled = (_coverage(out, val_flights, 0) + _coverage(out, val_flights, 1)) / 2
    assert results[0].after == pytest.approx(pooled)
    assert abs(results[0].after - NOMINAL) < TOLERANCE


def test_cli_writes_beside_the_input_and_prints_before_after(tiny_run, make_cfg, tmp_path,
                                                             capsys):
    ckpt = _variant(tiny_run["ckpt"], tmp_path / "best.ckpt", tau=OVER,
                    log_noise=SHARP_LOG_NOISE)
    cfg = make_cfg(f"ckpt={ckpt}", "data.n_train=40", "data.n_test=8", config_name="calibrate")
    result = calibrate(cfg)
    printed = capsys.readouterr().out
    assert "→" in printed and f"{result.after:.1%}" in printed
    written = tmp_path / "best.calibrated.ckpt"
    assert load_predictor(written).config.latent_temperature == result.temperature
    assert read_checkpoint(ckpt)["hyper_parameters"]["config"]["latent_temperature"] == OVER


def test_cli_sets_a_temperature_by_hand(tiny_run, make_cfg, tmp_path):
    ckpt = _variant(tiny_run["ckpt"], tmp_path / "best.ckpt", tau=OVER,
                    log_noise=SHARP_LOG_NOISE)
    out = tmp_path / "t1.ckpt"
    cfg = make_cfg(f"ckpt={ckpt}", f"out={out}", "temperature=1.0", "data.n_train=40",
                   "data.n_test=8", "calibration.repeats=1", config_name="calibrate")
    result = calibrate(cfg)
    assert (result.initial_temperature, result.temperature) == (OVER, 1.0)
    assert load_predictor(out).config.latent_temperature == 1.0
    assert result.before > result.after == pytest.approx(_coverage(out, _val_flights(cfg)))


@pytest.mark.parametrize("arguments, message", [
    ([], "give the checkpoint to calibrate: ckpt=<checkpoint path>"),
    (["ckpt=/no/such.ckpt"], "/no/such.ckpt"),
    (["ckpt={ckpt}", "data.rate_hz=100"], "is not the model's"),
])
def test_cli_input_errors_are_their_message_not_a_traceback(tiny_run, tmp_path, arguments,
                                                            message):
    """tvae-calibrate had printed up to 7 frames of traceback for them (tvae-eval one line)."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "tvae.calibration", f"paths.root_dir={tmp_path}",
                          *(a.format(ckpt=tiny_run["ckpt"]) for a in arguments)],
                         capture_output=True, text=True, cwd=tmp_path)
    assert out.returncode == 1
    assert message in out.stderr, out.stderr[-3000:]
    assert "Traceback" not in out.stderr and 'File "' not in out.stderr
    assert not list(tmp_path.rglob("*.ckpt"))


def test_cli_refuses_data_on_another_grid(tiny_run, make_cfg, tmp_path):
    cfg = make_cfg(f"ckpt={tiny_run['ckpt']}", f"out={tmp_path / 'x.ckpt'}", "data=real",
                   config_name="calibrate")
    with pytest.raises(ValueError, match="is not the model's"):
        calibrate(cfg)
    assert not (tmp_path / "x.ckpt").exists()


@pytest.mark.parametrize("override, match", [
    ("temperature=1e9", r"temperature must be a number in \[0.01, 100\].*got 1000000000.0"),
    ("temperature=abc", r"temperature must be a number .*got 'abc'"),
    ("temperature=0", "temperature must be a number in"),
    ("out={tmp}/cal.onnx", "names an ONNX file, but a calibrated model is a checkpoint"),
    # (these had failed as min() of an empty list, int not iterable, and "more than 0")
    ("calibration.given=[]", r"calibration.given must be a non-empty list of integers >= 1"),
    ("calibration.given=10", r"calibration.given must be a non-empty list .* got 10"),
    ("calibration.given=[0]", r"every entry of calibration.given must be >= 1, got 0"),
    ("anchor.enabled=true anchor.given=5", r"anchor.given must be a non-empty list"),
])
def test_bad_cli_settings_are_refused_before_the_data_is_read(tiny_run, make_cfg, tmp_path,
                                                               override, match):
    cfg = make_cfg("ckpt=/no/such/best.ckpt", *override.format(tmp=tmp_path).split(),
                   config_name="calibrate")
    with pytest.raises(CalibrationError, match=match):
        calibrate(cfg)  # (before the checkpoint is looked for)


def test_errors_name_the_problem(tiny_run, val_flights, tmp_path):
    other = _variant(tiny_run["ckpt"], tmp_path / "lstm.ckpt", kind="lstm")
    with pytest.raises(CalibrationError, match="lstm model has no latent temperature"):
        calibrate_checkpoint(other, None, val_flights)
    with pytest.raises(CalibrationError, match="needs validation flights"):
        calibrate_checkpoint(tiny_run["ckpt"], None, [])
    with pytest.raises(CalibrationError, match="repeats must be at least 1"):
        calibrate_checkpoint(tiny_run["ckpt"], None, val_flights, repeats=0)
    with pytest.raises(CalibrationError, match="no validation flight has more than"):
        calibrate_checkpoint(tiny_run["ckpt"], None, val_flights, given=(500,))
    # a huge sensor noise covers everything whatever the latent spread
    wide = _variant(tiny_run["ckpt"], tmp_path / "wide.ckpt", log_noise=6.0)
    with pytest.raises(CalibrationError, match=r"τ from 0.01 to 1 gives 100.0% to 100.0%.*"
                                               "noise model is too wide"):
        calibrate_checkpoint(wide, tmp_path / "never.ckpt", val_flights)
    assert not (tmp_path / "never.ckpt").exists()


def test_training_stores_the_temperature_in_the_best_checkpoint(make_cfg, tmp_path,
                                                                monkeypatch):
    """The wiring of calibration.enabled (the fit itself is tested above; the 2-epoch model's
    noise is too wide to reach nominal): the fitted τ goes into best.ckpt, not last.ckpt, into
    MLflow, and the in-memory model the test runs."""
    import mlflow

    import tvae.calibration as cal

    def fake_fit(config, state, flights, given, n_samples, seed, repeats):
        assert len(flights) == 4 and list(given) == list(GIVEN) and n_samples == 30
        assert (seed, repeats) == (0, 8)
        return Calibration(0.5, config["latent_temperature"], 0.8, 0.68, tuple(given), 4, 900)

    monkeypatch.setattr(cal, "fit_temperature", fake_fit)
    cfg = make_cfg(*TINY, "calibration.enabled=true")
    result = run_training(cfg)
    best = Path(result.best_checkpoint)
    assert read_checkpoint(best)["hyper_parameters"]["config"]["latent_temperature"] == 0.5
    last = best.with_name("last.ckpt")
    assert read_checkpoint(last)["hyper_parameters"]["config"]["latent_temperature"] == 1.0
    assert result.metrics["calibration/temperature"] == 0.5
    assert "test/err_given30" in result.metrics
    run = mlflow.MlflowClient(cfg.paths.mlflow_uri).get_run(result.run_id)
    assert run.data.metrics["calibration/temperature"] == 0.5
    assert run.data.metrics["calibration/val_coverage_axis_1sigma_before"] == 0.8
    assert run.data.metrics["calibration/val_coverage_axis_1sigma_after"] == 0.68


def test_physics_training_is_left_uncalibrated(make_cfg):
    cfg = make_cfg(*TINY, "model=physics", "calibration.enabled=true", "logger=none",
                   "test=false")
    result = run_training(cfg)
    assert not any(k.startswith("calibration/") for k in result.metrics)
    assert np.isfinite(result.metrics["val/err_mean"])


def test_a_checkpoint_from_before_the_temperature_resumes_and_calibrates(tiny_run, val_flights,
                                                                         tmp_path):
    """Checkpoints written before latent_temperature existed lack the key: they load, resume
    and calibrate as τ = 1."""
    from tvae.checkpoint import check_resumable

    ckpt = torch.load(tiny_run["ckpt"], weights_only=True)
    configured = ckpt["hyper_parameters"]  # today's config: τ = 1
    del ckpt["hyper_parameters"]["config"]["latent_temperature"]
    old = tmp_path / "old.ckpt"
    torch.save(ckpt, old)
    check_resumable(old, read_checkpoint(old), {**configured, "config": {
        **configured["config"], "latent_temperature": 1.0}})
    with pytest.raises(ValueError, match=r"latent_temperature: 1.0 → 2.0"):
        check_resumable(old, read_checkpoint(old), {**configured, "config": {
            **configured["config"], "latent_temperature": 2.0}})
    sharp = _variant(old, tmp_path / "sharp.ckpt", log_noise=SHARP_LOG_NOISE)
    result = calibrate_checkpoint(sharp, tmp_path / "cal.ckpt", val_flights, repeats=1)
    assert result.initial_temperature == 1.0 and result.temperature > 1.0


@pytest.mark.parametrize("step, fit, key, unchanged", [
    ("calibration", "tvae.calibration.fit_temperature", "latent_temperature", 1.0),
    ("anchor", "tvae.anchor.fit_anchor", "anchor_given", []),
])
def test_a_failed_post_hoc_step_leaves_the_trained_run_whole(make_cfg, monkeypatch, step, fit,
                                                              key, unchanged):
    """A post-hoc step that cannot be fitted (here made to fail): training still tests, keeps
    the configured value in best.ckpt and records why in the run, instead of ending in an
    error."""
    import mlflow

    from tvae.anchor import AnchorError

    error = {"calibration": CalibrationError, "anchor": AnchorError}[step]

    def failing_fit(*args, **kwargs):
        raise error("no fit (made up for the test)")

    monkeypatch.setattr(fit, failing_fit)
    cfg = make_cfg(*TINY, f"{step}.enabled=true")
    result = run_training(cfg)
    assert "test/err_given30" in result.metrics
    assert not any(k.startswith(f"{step}/") for k in result.metrics)
    best = read_checkpoint(result.best_checkpoint)
    assert best["hyper_parameters"]["config"][key] == unchanged
    run = mlflow.MlflowClient(cfg.paths.mlflow_uri).get_run(result.run_id)
    assert "made up for the test" in run.data.tags[f"{step}_error"]
    assert run.info.status == "FINISHED"
