"""The two baselines: recursive LSTM and physics, behind the same predictor contract."""

import copy
import math
import subprocess
import sys
import textwrap

import hydra
import numpy as np
import pytest
import torch

import tvae
from datamodules.simulator import BallSimulator
from tests.conftest import TINY
from tests.helpers import future_errors, only_run
from tvae.forecaster import build_forecaster
from tvae.nets.lstm import LSTMConfig, RecurrentForecaster
from tvae.physics import BallPhysics
from tvae.physics.fit import draw_coefficients, fit_ball_physics, polynomial_posterior
from tvae.physics.forecaster import PhysicsConfig, PhysicsForecaster
from tvae.predictor import Predictor, load_predictor, predictor_from_module
from tvae.train import train

PHYSICS = BallPhysics(drag=0.12, bounce=(0.85, 0.9, 0.8), table_z=0.3)


def _physics_predictor(**kw):
    hp = {"n_steps": 216, "dim": 3, "dt": 1 / 180, "loc": [0, 0, 0], "scale": [1, 1, 1],
          "fit_parameters": False, "drag": PHYSICS.drag,
          "bounce": list(PHYSICS.bounce), "table_z": PHYSICS.table_z, "max_bounces": 1,
          "n_fit": 30, "degree": 2, "prior_var": 100.0, "noise_std": 0.01,
          "integration_stride": 8}
    return Predictor(build_forecaster("physics", {**hp, **kw}), "physics")


def test_parameter_fit_recovers_the_simulator():
    flights = BallSimulator(physics=PHYSICS).simulate(300, seed=0)  # 1 cm noise
    fitted = fit_ball_physics([(f.times, f.positions) for f in flights])
    assert fitted.drag == pytest.approx(PHYSICS.drag, rel=0.05)
    np.testing.assert_allclose(fitted.bounce, PHYSICS.bounce, atol=0.025)
    assert fitted.table_z == pytest.approx(PHYSICS.table_z, abs=0.005)


def test_parameter_fit_needs_bounces():
    flat = [(np.arange(5) * 0.01, np.zeros((5, 3)))]
    with pytest.raises(ValueError, match="cannot fit the ball model"):
        fit_ball_physics(flat)


def _posterior_draws(t, y, t_eval, noise_std, n_samples, rng):
    """Samples (S, 3, D) of the degree-2 posterior (prior variance 100)."""
    return draw_coefficients(*polynomial_posterior(t, y, t_eval, 2, 100.0, noise_std),
                             n_samples, rng)


def test_polynomial_posterior_recovers_a_known_state():
    t = np.arange(30) / 180
    pos0, vel0, acc = np.array([0.1, 0.2, 0.3]), np.array([1.0, -2.0, 3.0]), np.array([0, 0, -9.8])
    y = pos0 + vel0 * t[:, None] + 0.5 * acc * t[:, None] ** 2
    c = _posterior_draws(t, y, 0.0, 1e-4, 500, np.random.default_rng(0))
    np.testing.assert_allclose(c[:, 0].mean(0), pos0, atol=1e-4)
    np.testing.assert_allclose(c[:, 1].mean(0), vel0, atol=3e-3)
    np.testing.assert_allclose(c[:, 2].mean(0), acc / 2, atol=0.1)
    # with realistic noise the posterior is wider but centred; tightest in the window's middle
    end = _posterior_draws(t, y, 0.0, 0.01, 4000, np.random.default_rng(1))
    assert 0.002 < end[:, 0].std(0).mean() < 0.02 and 0.05 < end[:, 1].std(0).mean() < 0.5
    mid = _posterior_draws(t, y, t[15], 0.01, 4000, np.random.default_rng(1))
    assert mid[:, 1].std(0).mean() < 0.5 * end[:, 1].std(0).mean()


def test_physics_predictor_matches_noise_free_flights():
    flights = BallSimulator(physics=PHYSICS, noise_std=0.0).simulate(10, seed=2)
    p = _physics_predictor(degree=3, noise_std=1e-4)
    for f in flights:
        fc = p.predict(f.times[:30], f.positions[:30], f.times[30:], n_samples=8, seed=0)
        err = np.linalg.norm(fc.mean - f.positions[30:], axis=1)
        assert err.max() < 0.01, err.max()  # a bounce and ~1 s of flight later


@pytest.mark.parametrize("gate, most", [(None, 0.02), (math.inf, None)])  # default, no gate
def test_gross_outliers_are_left_out_of_the_physics_fit(monkeypatch, gate, most):
    """Two observations a metre off (one of them the last given) move the forecast by under
    2 cm; without the gate they move it by decimetres."""
    import tvae.physics.forecaster as phys

    if gate is not None:
        monkeypatch.setattr(phys, "OUTLIER_GATE", gate)
    f = BallSimulator().simulate(1, seed=4)[0]
    p = _physics_predictor()
    clean = p.predict(f.times[:30], f.positions[:30], f.times[30:], seed=0).mean
    bad = f.positions[:30].copy()
    bad[12] += [0.8, -1.0, 0.4]
    bad[29] += [0.0, 0.5, -0.7]
    moved = np.abs(p.predict(f.times[:30], bad, f.times[30:], seed=0).mean - clean).max()
    assert moved < most if most is not None else moved > 0.1


@pytest.mark.parametrize("n_given", [78, 80, 90])
def test_a_bounce_is_seen_while_the_ball_is_still_near_the_table(n_given):
    """Flight 0 of this noise-free simulation bounces at grid step 76. Given 78 or 80 steps the
    ball has risen less than the 5 cm band: the fit must stop before the contact (with the
    kink inside, it predicted a second bounce: 9 cm off); given 90 it fits after it."""
    flight = BallSimulator(noise_std=0.0).simulate(20, seed=3)[0]
    values = torch.tensor(flight.positions[:216])[None]
    mask = torch.zeros(1, 216, dtype=torch.bool)
    mask[0, :n_given] = True
    f = PhysicsForecaster(PhysicsConfig(n_steps=216, dim=3, dt=1 / 180, loc=(0, 0, 0),
                                        scale=(1, 1, 1), fit_parameters=False))
    path = f.mean_path(values, mask)[0]
    assert np.linalg.norm(path[n_given:] - flight.positions[n_given:216], axis=1).max() < 0.01
    assert f._posteriors(values, mask).bounced[0] == (n_given >= 90)


def test_a_noisy_height_above_the_table_band_while_falling_is_no_bounce():
    """One height reading above the band just before the contact (1 cm noise does that) must
    not end the ball's stay near the table: the contact is its lowest point after it."""
    f = PhysicsForecaster(PhysicsConfig(n_steps=216, dim=3, dt=1 / 180, loc=(0, 0, 0),
                                        scale=(1, 1, 1), fit_parameters=False))
    t = np.arange(40) / 180
    z = np.abs(1.5 * (t - t[20]))  # down to the table at index 20 and up again, 0.8 cm a step
    z[17] = 0.053  # above the band while still falling (really 2.5 cm)
    assert f._contact(z) == (20, True)
    assert f._contact(z[:22]) == (20, False)  # risen 0.8 cm: may be a bounce, not seen one
    assert f._contact(0.5 + z) is None  # never near the table
    spike = 0.5 + z
    spike[10] = 0.0  # one outlier on the table is no bounce
    assert f._contact(spike) is None


def test_physics_predictor_needs_enough_observations():
    f = BallSimulator().simulate(1, seed=0)[0]
    p = _physics_predictor()
    with pytest.raises(ValueError, match="at least 3 observations"):
        p.predict(f.times[:2], f.positions[:2], f.times[10:20])
    with pytest.raises(ValueError, match="at least 3 observations"):
        p.predict(np.empty(0), np.empty((0, 3)), f.times[10:20], t_start=0.0)
    fc = p.predict(f.times[:3], f.positions[:3], f.times[10:20])
    assert fc.mean.shape == (10, 3)


def test_the_physics_model_takes_low_precision_inputs_and_keeps_a_float32_noise():
    # bf16-true training hands it bfloat16 windows; its numpy fit reads them as float64
    f = PhysicsForecaster(PhysicsConfig(n_steps=60, dim=3, dt=0.01, loc=(0, 0, 0),
                                        scale=(1, 1, 1)))
    t = torch.arange(60) * 0.01
    values = torch.stack([t, 2 * t, 0.3 + 2 * t - 4.9 * t * t], -1)[None]
    mask = torch.zeros(1, 60, dtype=torch.bool)
    mask[:, :40] = True
    gen = torch.Generator().manual_seed(0)
    low = f.sample(values.bfloat16(), mask, 4, gen)
    full = f.sample(values.bfloat16().float(), mask, 4, gen.manual_seed(0))
    assert low.shape == (4, 1, 60, 3)
    torch.testing.assert_close(low, full, rtol=0, atol=0)  # the same float64 fit
    for cast in (torch.float64, torch.bfloat16):  # it computes in numpy: its noise stays
        moved = copy.deepcopy(f).to(cast)
        assert moved.noise_var.dtype == torch.float32 and moved.noise_var.device.type == "cpu"


PAPER_VARIANT = {"window": "first", "state_at": "start"}


def test_physics_paper_composes_as_the_papers_baseline(make_cfg):
    spec = {"n_steps": 216, "dim": 3, "dt": 1 / 180, "loc": [0, 0, 0.3], "scale": [1, 1, 1]}
    paper = hydra.utils.instantiate(make_cfg("model=physics_paper").model, data=spec)
    ours = hydra.utils.instantiate(make_cfg("model=physics").model, data=spec)
    assert paper.kind == "physics"
    assert (paper.forecaster.config.window, paper.forecaster.config.state_at) == ("first", "start")
    assert (ours.forecaster.config.window, ours.forecaster.config.state_at) == ("recent", "middle")
    same = {k: v for k, v in paper.forecaster.config.to_dict().items()
            if k not in PAPER_VARIANT}
    assert same == {k: v for k, v in ours.forecaster.config.to_dict().items()
                    if k not in PAPER_VARIANT}
    with pytest.raises(ValueError, match="window must be"):
        _physics_predictor(window="last")


def test_the_paper_variant_uses_only_the_first_30_and_is_the_weaker_baseline():
    flights = BallSimulator().simulate(40, seed=3)  # the paper's simulation
    truth = {"drag": 0.15, "bounce": [0.9, 0.9, 0.9], "table_z": 0.0}
    paper, ours = _physics_predictor(**truth, **PAPER_VARIANT), _physics_predictor(**truth)
    f = flights[0]
    for p, same in ((paper, True), (ours, False)):
        given30 = p.predict(f.times[:30], f.positions[:30], f.times[80:], seed=1).mean
        given80 = p.predict(f.times[:80], f.positions[:80], f.times[80:], seed=1).mean
        assert np.array_equal(given30, given80) == same
    # the state at the window's start carries a larger velocity error forward: the paper's
    # ~0.08-0.1 m given 30 (its figure: 0.082) against a few cm
    err_paper = future_errors(paper, flights).mean()
    err_ours = future_errors(ours, flights).mean()
    assert 0.06 < err_paper < 0.14 and err_ours < 0.5 * err_paper, (err_paper, err_ours)


def _lstm_batch(values, cut):
    mask = torch.ones(values.shape[:2], dtype=torch.bool)
    return values, mask & (torch.arange(values.shape[1]) < cut)


def test_lstm_rollout_shapes_feeds_the_past_and_is_seeded():
    torch.manual_seed(0)
    net = RecurrentForecaster(LSTMConfig(n_steps=20, dim=3, dt=0.01, loc=(0, 0, 0),
                                         scale=(1, 1, 1), hidden_size=8)).eval()
    values, given = _lstm_batch(torch.randn(2, 20, 3), 5)
    a = net.sample(values, given, 4, torch.Generator().manual_seed(1))
    b = net.sample(values, given, 4, torch.Generator().manual_seed(1))
    assert a.shape == (4, 2, 20, 3)
    torch.testing.assert_close(a, b)
    # the future depends on the given past, not on the hidden future values
    changed = values.clone()
    changed[:, 10:] += 100.0
    c = net.sample(changed, given, 4, torch.Generator().manual_seed(1))
    torch.testing.assert_close(a, c)


def test_lstm_scores_only_steps_that_follow_an_observation_and_needs_one():
    """A window's first observation has no past: it is not scored (nor, so, is a window
    with one observation), and the roll-out refuses a trajectory with none."""
    torch.manual_seed(0)
    net = RecurrentForecaster(LSTMConfig(n_steps=12, dim=3, dt=0.01, loc=(0, 0, 0),
                                         scale=(1, 1, 1), hidden_size=8))
    values = torch.randn(2, 12, 3)
    mask = torch.zeros(2, 12, dtype=torch.bool)
    mask[:, 3] = True  # one observation each
    batch = {"values": values, "mask": mask, "cut": torch.tensor([12, 12])}
    assert net.loss_terms(batch)["loss"].item() == 0.0
    mask[0, 7] = True  # a second one: its step is scored, from the first as its past
    loss = net.loss_terms(batch)["loss"]
    inputs = net._shifted_inputs(values, mask)
    y_hat = net._predict(inputs, net.lstm(inputs)[0])[0, 7]
    var = torch.exp(net.log_noise)
    expected = 0.5 * ((values[0, 7] - y_hat) ** 2 / var + net.log_noise + math.log(2 * math.pi))
    torch.testing.assert_close(loss, expected.sum() / 2)
    mask[1] = False
    with pytest.raises(ValueError, match="at least 1 observation"):
        net.sample(values, mask, 4)


@pytest.mark.parametrize("layers, cell_rows, differences",
                         [(1, 512, False), (2, 512, False), (2, 0, False), (1, 512, True),
                          (2, 0, True)])
def test_lstm_rollout_steps_equal_the_lstm_run_one_step_at_a_time(layers, cell_rows,
                                                                  differences, monkeypatch):
    """Up to CELL_ROWS rows the recursion runs the LSTM's layers as cells sharing its
    weights, beyond it nn.LSTM: either way each step equals nn.LSTM on a length-1 sequence,
    fed (with difference inputs) the difference of its input from the previous one."""
    import tvae.nets.lstm

    monkeypatch.setattr(tvae.nets.lstm, "CELL_ROWS", cell_rows)
    torch.manual_seed(0)
    net = RecurrentForecaster(LSTMConfig(n_steps=20, dim=3, dt=0.01, loc=(0, 0, 0),
                                         scale=(1, 1, 1), hidden_size=8, num_layers=layers,
                                         difference_input=differences)).eval()
    values, given = _lstm_batch(torch.randn(2, 20, 3), 5)
    given[0, 2] = False  # a missing given step: no difference across it
    got = net.sample(values, given, 4, torch.Generator().manual_seed(1))
    # by hand with nn.LSTM itself: the given steps in one call, then one step at a time
    with torch.no_grad():
        m = given.float()[..., None]
        fed = torch.cat([torch.zeros(2, 1, 4), torch.cat([values * m, m], -1)[:, :-1]], 1)
        fed = fed.repeat(4, 1, 1)  # (S·B, T, D+1): observation t-1 and its flag
        gen = torch.Generator().manual_seed(1)
        eps = torch.randn((4, 1, 20, 3), generator=gen).expand(-1, 2, -1, -1).flatten(0, 1)
        noise = torch.exp(0.5 * net.log_noise) * eps
        out = torch.empty(8, 20, 3)

        def features(t):  # step t's input from the fed positions
            if not differences:
                return fed[:, t]
            prev = fed[:, t - 1] if t > 0 else torch.zeros(8, 4)
            both = fed[:, t, 3:] * prev[:, 3:]
            return torch.cat([fed[:, t], (fed[:, t, :3] - prev[:, :3]) * both * 10.0, both], -1)

        x = torch.stack([features(t) for t in range(6)], 1)
        h, state = net.lstm(x)
        out[:, :6] = x[..., :3] + net.out(h) + noise[:, :6]
        for t in range(6, 20):
            fed[:, t] = torch.cat([out[:, t - 1], torch.ones(8, 1)], dim=-1)
            inp = features(t)
            h, state = net.lstm(inp[:, None], state)
            out[:, t] = inp[:, :3] + net.out(h[:, 0]) + noise[:, t]
    torch.testing.assert_close(got, net.scaler.inverse(out).unflatten(0, (4, 2)),
                               rtol=1e-5, atol=1e-6)
    assert not any(p.is_meta for p in net.parameters())  # the cells borrowed, not replaced


@pytest.fixture(scope="module")
def lstm_run(tmp_path_factory):
    from tests.conftest import compose_config

    root = tmp_path_factory.mktemp("lstm")
    cfg = compose_config(root, [
        "model=lstm", "debug=tiny", "logger=none", "test=false", "data.n_train=300",
        "data.n_test=30", "data.horizon=0.5", "data.simulator.duration=0.5",
        "data.windows_per_epoch=2048", "data.batch_size=64", "model.config.hidden_size=64",
        "model.optimizer.lr=3e-3", "trainer.max_epochs=12"])
    import hydra

    dm = hydra.utils.instantiate(cfg.data)
    dm.setup()
    untrained = hydra.utils.instantiate(cfg.model, data=dm.spec.as_dict())
    train(cfg)
    return {"dm": dm, "untrained": predictor_from_module(untrained),
            "trained": tvae.load_predictor(root / "run/checkpoints/best.ckpt"), "root": root}


def test_a_short_query_rolls_out_and_flies_only_as_far_as_asked(lstm_run, monkeypatch):
    flight = lstm_run["dm"].test_flights[0]
    t, y = flight.times, flight.positions
    calls = {"lstm steps": 0, "flown steps": []}
    rollout, fly = RecurrentForecaster._predict, BallPhysics.integrate

    def counted_rollout(self, *args):
        calls["lstm steps"] += 1
        return rollout(self, *args)

    def counted_fly(self, pos, vel, n_steps, *args):
        calls["flown steps"].append(n_steps)
        return fly(self, pos, vel, n_steps, *args)

    monkeypatch.setattr(RecurrentForecaster, "_predict", counted_rollout)
    monkeypatch.setattr(BallPhysics, "integrate", counted_fly)
    for p in (lstm_run["trained"], _physics_predictor()):
        whole = p.predict(t[:30], y[:30], t[30:], n_samples=6, seed=2).samples
        before = dict(calls, **{"flown steps": list(calls["flown steps"])})
        short = p.predict(t[:30], y[:30], t[30:36], n_samples=6, seed=2).samples
        np.testing.assert_array_equal(short, whole[:, :6])  # the same steps, bit for bit
        if p.kind == "lstm":  # one call for the given past, then one per step up to the last
            assert calls["lstm steps"] - before["lstm steps"] <= 1 + 6
        else:  # from the fitted state (within the given 30) to the last step asked for
            assert calls["flown steps"][-1] <= 36 < len(t) - 30 <= before["flown steps"][-1]
        between = [t[30], 0.5 * (t[35] + t[36])]  # the last needs steps 35 and 36
        half = p.predict(t[:30], y[:30], between, n_samples=6, seed=2).samples
        whole_between = p.predict(t[:30], y[:30], [*between, t[-1]], n_samples=6, seed=2)
        np.testing.assert_array_equal(half, whole_between.samples[:, :2])
        # times within the given past, even before the physics fit's state (its polynomial)
        past = p.predict(t[:30], y[:30], t[2:8], n_samples=6, seed=2).samples
        whole = p.predict(t[:30], y[:30], t[2:], n_samples=6, seed=2).samples
        np.testing.assert_array_equal(past, whole[:, :6])


def test_sampling_a_bad_number_of_steps_says_so(lstm_run, predictor):
    flight = lstm_run["dm"].test_flights[0]
    for p in (lstm_run["trained"], _physics_predictor(), predictor):  # LSTM, physics, TVAE
        q = p.checker.query(flight.times[:30], flight.positions[:30], flight.times[30:31])
        values, mask = torch.from_numpy(q.values[None]).float(), torch.from_numpy(q.mask[None])
        assert p.forecaster.sample(values, mask, 2, n_steps=3).shape == (2, 1, 3, 3)
        for bad in (0, -1, p.n_steps + 1, 2.5, True):
            with pytest.raises(ValueError, match=r"n_steps must be an integer in 1\.\."):
                p.forecaster.sample(values, mask, 2, n_steps=bad)


def test_lstm_learns_and_its_recursive_error_grows_with_the_horizon(lstm_run):
    flights = lstm_run["dm"].test_flights
    before = future_errors(lstm_run["untrained"], flights).mean()
    err = future_errors(lstm_run["trained"], flights)
    assert err.mean() < 0.3 * before, (before, err.mean())
    per_step = err.mean(0)
    assert per_step[-10:].mean() > 2 * per_step[:5].mean()  # cumulative error
    assert np.corrcoef(np.arange(len(per_step)), per_step)[0, 1] > 0.8


def test_physics_trains_through_the_same_path(make_cfg, tmp_path):
    cfg = make_cfg("model=physics", *TINY, "data.n_train=60")
    metrics = train(cfg)
    assert metrics["test/err_given30"] < 0.3
    p = tvae.load_predictor(tmp_path / "run/checkpoints/best.ckpt")
    assert p.kind == "physics"
    # the fitted parameters (not the config's) are in the checkpoint
    ckpt = torch.load(tmp_path / "run/checkpoints/best.ckpt", weights_only=True)
    hp = ckpt["hyper_parameters"]["config"]
    assert hp["fit_parameters"] is False and 0.08 < hp["drag"] < 0.25
    assert abs(hp["table_z"]) < 0.02
    # fitted directly: no optimiser state, no training epochs
    assert not ckpt.get("optimizer_states") and ckpt["global_step"] == 0
    # and recorded like a trained model: the best checkpoint's tag and artifacts
    client, run = only_run(tmp_path)
    assert run.data.tags["best_checkpoint"] == str(tmp_path / "run/checkpoints/best.ckpt")
    artifacts = {a.path for a in client.list_artifacts(run.info.run_id, "checkpoints")}
    assert artifacts == {"checkpoints/best.ckpt", "checkpoints/last.ckpt"}


def test_all_three_models_load_in_a_fresh_process(tiny_run, lstm_run, make_cfg, tmp_path):
    train(make_cfg("model=physics", *TINY, "logger=none", "test=false"))
    ckpts = [tiny_run["ckpt"], lstm_run["root"] / "run/checkpoints/best.ckpt",
             tmp_path / "run/checkpoints/best.ckpt"]
    code = textwrap.dedent(f"""
        import numpy as np, tvae
        from tvae.physics import BallPhysics
        times = np.arange(90) / 180
        pos = BallPhysics().integrate(np.array([0, 0, 0.3]), np.array([-1.4, 4.5, 2.3]), 90,
                                      1 / 180)
        for path in {[str(c) for c in ckpts]!r}:
            p = tvae.load_predictor(path)
            out = p.predict(times[:30], pos[:30], times[30:40], n_samples=5)
            assert out.mean.shape == (10, 3) and np.isfinite(out.cov).all()
            print(p.kind)
        import sys
        assert not [m for m in sys.modules if m.split(".")[0] in ("lightning", "hydra")]
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["tvae", "lstm", "physics"]


def test_bfloat16_is_refused_for_the_baselines(lstm_run):
    with pytest.raises(ValueError, match="only available for tvae models, not lstm"):
        load_predictor(lstm_run["root"] / "run/checkpoints/best.ckpt", dtype="bfloat16")


def test_physics_loss_is_the_gaussian_nll_of_the_future_under_its_samples(monkeypatch):
    """Fixed samples in, the hand-computed NLL of the observed future after each cut out;
    windows given fewer observations than the fit needs are left out."""
    forecaster = _physics_predictor().forecaster
    rng = np.random.default_rng(0)
    B, T = 3, 216
    values = torch.from_numpy(rng.normal(size=(B, T, 3))).float()
    mask = torch.ones(B, T, dtype=torch.bool)
    mask[1, 100:] = False
    cut = torch.tensor([40, 60, 1])  # the last window is given too little: clamped to 3 obs
    samples = torch.from_numpy(rng.normal(size=(16, B, T, 3))).float()
    monkeypatch.setattr(forecaster, "sample", lambda v, m, n, g=None: samples[:, : len(v)])
    batch = {"values": values, "mask": mask, "cut": cut}
    mask[2, :3] = False  # window 2 has no observation before its (clamped) cut: unusable
    got = forecaster.loss_terms(batch)["loss"]
    mean, var = samples.mean(0).double(), samples.var(0).double() + 0.01**2
    expected = []
    for b, c in ((0, 40), (1, 60)):
        future = slice(c, 100 if b == 1 else T)
        r2 = (values[b, future].double() - mean[b, future]) ** 2 / var[b, future]
        expected.append(0.5 * (r2 + torch.log(var[b, future]) + np.log(2 * np.pi)).sum())
    assert float(got) == pytest.approx(float(torch.stack(expected).mean()), rel=1e-5)


def test_the_physics_loss_repeats():
    """Its samples came from the OS-seeded stream: two identical physics runs scored (and
    checkpointed) different val/loss values."""
    forecaster = _physics_predictor().forecaster
    t = torch.arange(216) / 180.0
    flight = torch.stack([-1.4 * t, 4.5 * t, 0.3 + 2.3 * t - 4.9 * t**2], -1)
    batch = {"values": flight.expand(4, -1, -1) + 0.01 * torch.randn(4, 216, 3),
             "mask": torch.ones(4, 216, dtype=torch.bool), "cut": torch.tensor([10, 20, 30, 40])}
    first, second = (forecaster.loss_terms(batch)["loss"].item() for _ in range(2))
    assert first == second and np.isfinite(first)


@pytest.mark.parametrize("dt, stride", [(1 / 180, 14), (1 / 100, 8), (1 / 30, 2), (0.5, 1)])
def test_the_default_integration_step_is_the_nearest_0_08_s(dt, stride):
    f = _physics_predictor(integration_stride=0, dt=dt).forecaster
    assert f.stride == stride
    with pytest.raises(ValueError, match="integration_stride must be >= 1, or 0"):
        _physics_predictor(integration_stride=-1)
