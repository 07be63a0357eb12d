"""The physics anchor (tvae.anchor): the blend moves each trajectory's mean and nothing else,
its weights follow the knots, every prediction path applies it alike (module, predictor,
streaming session, ONNX), the fit prefers the exact ball model on simulated flights, and
training writes it into the best checkpoint before calibrating."""

from pathlib import Path

import numpy as np
import pytest
import torch

import tvae
from tests.conftest import TINY
from tvae.anchor import AnchorError, PhysicsAnchor, anchor_checkpoint, fit_anchor
from tvae.calibration import tvae_parts
from tvae.checkpoint import read_checkpoint
from tvae.forecaster import build_forecaster, flight_arrays
from tvae.physics.forecaster import PhysicsConfig, PhysicsForecaster
from tvae.train import run_training

KNOTS = {"anchor_given": [10, 50], "anchor_weight": [0.2, 0.6], "anchor_drag": 0.15,
         "anchor_bounce": [0.9, 0.9, 0.9], "anchor_table_z": 0.0}  # the paper's simulation


def _anchored(tiny_run, tmp_path: Path, **fields) -> Path:
    """The tiny run's checkpoint with an anchor written into its config."""
    ckpt = torch.load(tiny_run["ckpt"], weights_only=True)
    ckpt["hyper_parameters"]["config"].update(KNOTS, **fields)
    out = tmp_path / "anchored.ckpt"
    torch.save(ckpt, out)
    return out


@pytest.fixture(scope="module")
def flight():
    from datamodules.simulator import BallSimulator

    f = BallSimulator().simulate(1, seed=5)[0]
    return f.times, f.positions


def _on_grid(net, flight, n: int):
    times, pos = flight
    values = torch.zeros(1, net.n_steps, 3)
    mask = torch.zeros(1, net.n_steps, dtype=torch.bool)
    values[0, :n] = torch.from_numpy(pos[:n]).float()
    mask[0, :n] = True
    return values, mask


def test_the_blend_moves_the_mean_and_keeps_the_spread(tiny_run, tmp_path, flight):
    config = read_checkpoint(tiny_run["ckpt"])["hyper_parameters"]["config"]
    state = tvae_parts(read_checkpoint(tiny_run["ckpt"]), "tiny")[1]
    plain = build_forecaster("tvae", config)
    anchored = build_forecaster("tvae", {**config, **KNOTS})
    for net in (plain, anchored):
        net.load_state_dict(state)
    values, mask = _on_grid(plain, flight, 30)
    a = plain.sample(values, mask, 20, torch.Generator().manual_seed(1))[:, 0].double()
    b = anchored.sample(values, mask, 20, torch.Generator().manual_seed(1))[:, 0].double()
    ball = PhysicsForecaster(PhysicsConfig(**{k: config[k] for k in (
        "n_steps", "dim", "dt", "loc", "scale")}, fit_parameters=False))
    path = torch.from_numpy(ball.mean_path(values, mask)[0])
    w = 0.4  # 30 observations: halfway between the knots 10 (0.2) and 50 (0.6)
    torch.testing.assert_close(b.mean(0), w * a.mean(0) + (1 - w) * path, atol=2e-5, rtol=0)
    torch.testing.assert_close(b - b.mean(0), a - a.mean(0), atol=2e-5, rtol=0)
    assert (b.mean(0) - a.mean(0)).abs().max() > 0.01  # the tiny TVAE is far from the ball


def test_weights_follow_the_knots_and_skip_too_short_pasts(tiny_run):
    config = read_checkpoint(tiny_run["ckpt"])["hyper_parameters"]["config"]
    anchor = PhysicsAnchor.of(build_forecaster("tvae", {**config, **KNOTS}).config)
    n = np.array([0, 2, 3, 10, 30, 50, 200])
    np.testing.assert_allclose(anchor.weights(n), [1, 1, 0.2, 0.2, 0.4, 0.6, 0.6])
    assert PhysicsAnchor.of(build_forecaster("tvae", config).config) is None


@pytest.mark.parametrize("fields, message", [
    ({"anchor_weight": [0.2]}, "anchor_given must be increasing"),  # one weight, two knots
    ({"anchor_weight": [0.2, 1.5]}, "anchor_given must be increasing"),  # outside [0, 1]
    ({"anchor_given": [50, 10]}, "anchor_given must be increasing"),  # not increasing
    ({"anchor_given": [0, 10]}, "anchor_given must be increasing"),  # not positive
    ({"anchor_drag": -1.0}, "drag must be a finite number"),
    ({"anchor_bounce": [0.9, 0.9]}, "bounce must be three factors"),
    ({"dim": 2, "loc": [0.0, 0.0], "scale": [1.0, 1.0]}, "anchor .* needs 3-D positions"),
])
def test_bad_anchor_fields_are_named(tiny_run, fields, message):
    config = read_checkpoint(tiny_run["ckpt"])["hyper_parameters"]["config"]
    with pytest.raises(ValueError, match=message):
        build_forecaster("tvae", {**config, **KNOTS, **fields})


def test_predictor_session_and_onnx_apply_the_same_anchor(tiny_run, tmp_path, flight):
    ckpt = _anchored(tiny_run, tmp_path)
    p, plain = tvae.load_predictor(ckpt), tvae.load_predictor(tiny_run["ckpt"])
    times, pos = flight
    pred = times[30:200:7]
    got = p.predict(times[:30], pos[:30], pred, n_samples=16, seed=2)
    base = plain.predict(times[:30], pos[:30], pred, n_samples=16, seed=2)
    # in a batch, beside trajectories with other numbers of observations: the same bits
    batch = p.predict_batch([times[:2], times[:30], times[:80]], [pos[:2], pos[:30], pos[:80]],
                            [pred, pred, times[80:200:7]], n_samples=16, seed=2)
    np.testing.assert_array_equal(batch[1].samples, got.samples)
    np.testing.assert_allclose(got.samples - got.mean, base.samples - base.mean, atol=2e-5)
    assert np.abs(got.mean - base.mean).max() > 0.01
    s = p.session(t_start=times[0])
    for t, y in zip(times[:30], pos[:30], strict=True):
        s.observe(t, y)
    np.testing.assert_allclose(s.predict(pred, n_samples=16, seed=2).samples, got.samples,
                               rtol=1e-5, atol=1e-5)
    # whole grid through the module equals the predictor at grid times
    net = p.forecaster
    values, mask = _on_grid(net, flight, 30)
    grid = net.sample(values, mask, 16, torch.Generator().manual_seed(2))[:, 0]
    on_grid = p.predict(times[:30], pos[:30], times[30:60], n_samples=16, seed=2)
    np.testing.assert_allclose(on_grid.samples, grid[:, 30:60].numpy(), rtol=1e-5, atol=1e-5)
    pytest.importorskip("onnxruntime")
    from tvae.export import export_onnx

    onnx = tvae.load_predictor(export_onnx(ckpt, tmp_path / "anchored.onnx"))
    np.testing.assert_allclose(onnx.predict(times[:30], pos[:30], pred, n_samples=16,
                                            seed=2).samples, got.samples, rtol=1e-5, atol=1e-5)


def _flights(cfg, split: str):
    import hydra

    dm = hydra.utils.instantiate(cfg.data)
    dm.setup("fit")
    return flight_arrays(dm, split)


def test_the_fit_prefers_the_exact_ball_model_on_simulated_flights(tiny_run, tmp_path):
    """Simulated flights follow the ball model exactly, and a 2-epoch TVAE is poor: the fit
    finds the simulation's physics, weights near 0, and a blend far better than the TVAE."""
    cfg = tiny_run["cfg"]
    train, val = _flights(cfg, "train"), _flights(cfg, "val")
    out = tmp_path / "fit.ckpt"
    result = anchor_checkpoint(tiny_run["ckpt"], out, train, val, given=(2, 10, 30, 300))
    fields = result.fields
    assert fields["anchor_given"] == [10, 30]  # 2: below the fit's 3; 300: past the flights
    assert abs(fields["anchor_drag"] - 0.15) < 0.03 and abs(fields["anchor_table_z"]) < 0.02
    assert all(0 <= w < 0.3 for w in fields["anchor_weight"])
    errors = result.errors
    for i in range(2):
        assert errors["anchored"][i] < 0.5 * errors["tvae"][i]
        assert errors["physics"][i] < errors["tvae"][i]
    written = read_checkpoint(out)["hyper_parameters"]["config"]
    assert {k: written[k] for k in fields} == fields
    assert result.metrics()["anchor/weight_given10"] == fields["anchor_weight"][0]
    # refitting an anchored checkpoint starts from the TVAE alone: the same weights
    again = anchor_checkpoint(out, None, train, val, given=(2, 10, 30, 300))
    np.testing.assert_allclose(again.fields["anchor_weight"], fields["anchor_weight"])


def test_fit_errors_say_what_is_missing(tiny_run, tmp_path):
    cfg = tiny_run["cfg"]
    ckpt = read_checkpoint(tiny_run["ckpt"])
    config, state = tvae_parts(ckpt, "tiny")
    train, val = _flights(cfg, "train"), _flights(cfg, "val")
    with pytest.raises(AnchorError, match="no validation flights|there are none"):
        fit_anchor(config, state, train, [])
    with pytest.raises(AnchorError, match="no ball model to anchor to"):
        fit_anchor(config, state, [(t[:20], p[:20]) for t, p in train], val)
    with pytest.raises(AnchorError, match="give smaller anchor.given"):
        fit_anchor(config, state, train, val, given=(1000,))
    with pytest.raises(AnchorError, match="at least 3 .*got \\[1, 2\\]"):
        fit_anchor(config, state, train, val, given=(1, 2))
    with pytest.raises(AnchorError, match="n_samples must be at least 2"):
        fit_anchor(config, state, train, val, n_samples=1)
    physics = torch.load(tiny_run["ckpt"], weights_only=True)
    physics["tvae_format"]["kind"] = "lstm"
    torch.save(physics, tmp_path / "lstm.ckpt")
    with pytest.raises(AnchorError, match="lstm model has no physics anchor"):
        anchor_checkpoint(tmp_path / "lstm.ckpt", None, train, val)


def test_training_anchors_the_best_checkpoint_then_calibrates(make_cfg, monkeypatch):
    """anchor.enabled: the anchor goes into best.ckpt (not last.ckpt) and MLflow, before the
    calibration, which fits the temperature of the anchored model; the test runs it too."""
    import mlflow

    import tvae.calibration as cal

    seen, on_grid = {}, []
    apply = PhysicsAnchor.apply

    def spy(self, samples, values, mask, steps=None):
        if steps is None:  # the module's own sample(): the test's, not a predictor's
            on_grid.append(len(values))
        return apply(self, samples, values, mask, steps)

    monkeypatch.setattr(PhysicsAnchor, "apply", spy)

    def fake_fit(config, state, flights, given, n_samples, seed, repeats):
        seen["anchor_given"] = list(config["anchor_given"])
        return cal.Calibration(0.5, 1.0, 0.8, 0.68, tuple(given), 4, 900)

    monkeypatch.setattr(cal, "fit_temperature", fake_fit)
    cfg = make_cfg(*TINY, "anchor.enabled=true", "calibration.enabled=true",
                   "anchor.given=[10,30]")
    result = run_training(cfg)
    best = read_checkpoint(result.best_checkpoint)["hyper_parameters"]["config"]
    assert best["anchor_given"] == [10, 30] == seen["anchor_given"]
    assert best["latent_temperature"] == 0.5
    last = Path(result.best_checkpoint).with_name("last.ckpt")
    assert read_checkpoint(last)["hyper_parameters"]["config"]["anchor_given"] == []
    weight = result.metrics["anchor/weight_given10"]
    assert weight == best["anchor_weight"][0]
    assert "test/err_given30" in result.metrics
    assert on_grid  # the in-memory model the test ran was the anchored one
    run = mlflow.MlflowClient(cfg.paths.mlflow_uri).get_run(result.run_id)
    assert run.data.metrics["anchor/weight_given10"] == weight
    assert "anchor/val_err_anchored_given30" in run.data.metrics


def test_tvae_calibrate_anchors_first_when_asked(tiny_run, make_cfg, tmp_path, capsys):
    from tvae.calibration import calibrate

    out = tmp_path / "post_hoc.ckpt"
    cfg = make_cfg(f"ckpt={tiny_run['ckpt']}", f"out={out}", "anchor.enabled=true",
                   "anchor.given=[10,30]", "temperature=0.7", "data.n_train=40", "data.n_test=8",
                   "calibration.repeats=1", config_name="calibrate")
    calibrate(cfg)
    assert "physics anchor" in capsys.readouterr().out
    config = read_checkpoint(out)["hyper_parameters"]["config"]
    assert config["anchor_given"] == [10, 30] and config["latent_temperature"] == 0.7
    assert tvae.load_predictor(out).forecaster.anchor is not None


def test_tvae_calibrate_writes_nothing_when_the_fit_of_tau_fails(tiny_run, make_cfg, tmp_path,
                                                                monkeypatch):
    """The anchored checkpoint had been written to `out` before τ was fitted: a failed fit
    left a *.calibrated.ckpt that held no calibration, and said nothing of it."""
    import tvae.calibration as calibration

    def no_tau(*args, **kwargs):
        raise calibration.CalibrationError("no latent temperature reaches the nominal coverage")

    monkeypatch.setattr(calibration, "fit_temperature", no_tau)
    out = tmp_path / "post_hoc.ckpt"
    cfg = make_cfg(f"ckpt={tiny_run['ckpt']}", f"out={out}", "anchor.enabled=true",
                   "anchor.given=[10,30]", "data.n_train=40", "data.n_test=8",
                   config_name="calibrate")
    with pytest.raises(calibration.CalibrationError, match="no latent temperature"):
        calibration.calibrate(cfg)
    assert list(tmp_path.iterdir()) == []


def test_the_fits_draw_their_own_streams_not_the_evaluations(tiny_run, monkeypatch):
    """The anchor's blend and the calibration, fitted on validation flight i, had used the
    very latent draws that tvae-eval (same seed) scores test flight i with."""
    from tvae import metrics
    from tvae.calibration import set_temperature

    asked: list[str] = []
    real = metrics.trajectory_seeds
    monkeypatch.setattr(metrics, "trajectory_seeds",
                        lambda seed, indices, stream: asked.append(stream) or
                        real(seed, indices, stream))
    cfg = tiny_run["cfg"]
    config, state = tvae_parts(read_checkpoint(tiny_run["ckpt"]), "tiny")
    train, val = _flights(cfg, "train"), _flights(cfg, "val")
    fit_anchor(config, state, train, val, given=(10,), n_samples=4)
    assert asked and set(asked) == {"anchor"}
    asked.clear()
    set_temperature(config, state, val, 1.0, given=(10,), n_samples=4, repeats=1)
    assert asked and set(asked) == {"calibration"}
