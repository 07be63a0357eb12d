"""The downstream contract: load_predictor(path).predict(times, obs, pred_times, n_samples)."""

import re
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch

import tvae


@pytest.fixture(scope="module")
def flight(tiny_run):
    from datamodules.simulator import BallSimulator

    f = BallSimulator().simulate(1, seed=123)[0]
    return 10.0 + f.times, f.positions  # any clock


def test_forecast_shapes_and_moments(predictor, flight):
    times, obs = flight
    pred_times = times[30:200:10]
    f = predictor.predict(times[:30], obs[:30], pred_times, n_samples=25, seed=0)
    assert isinstance(f, tvae.Forecast)
    assert f.mean.shape == (17, 3) and f.cov.shape == (17, 3, 3) and f.samples.shape == (25, 17, 3)
    assert f.samples.dtype == np.float32  # moments in float32: compared at its rounding
    np.testing.assert_allclose(f.mean, f.samples.mean(0, dtype=np.float64), rtol=1e-5)
    for k in (0, 4, 16):
        np.testing.assert_allclose(f.cov[k], np.cov(f.samples[:, k].T.astype(np.float64)),
                                   rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(f.cov, np.swapaxes(f.cov, 1, 2))
    assert (np.linalg.eigvalsh(f.cov) > -1e-6).all()
    assert f.noise_var.shape == (3,) and (f.noise_var > 0).all()
    np.testing.assert_array_equal(f.times, pred_times)


def _reference_samples(net, times, obs, pred_times, n_samples, seed):
    """The full-grid path from the training functions: encode, decode every step, then
    interpolate in float64 (what predict() computed before it decoded only what is asked)."""
    from tvae.grid import to_grid

    values, mask = to_grid(times, obs, times[0], net.config.dt, net.n_steps)
    values = torch.from_numpy(values).float()[None]
    mask = torch.from_numpy(mask)[None]
    eps = torch.randn((n_samples, 1, net.latent_dim),
                      generator=torch.Generator().manual_seed(seed))
    with torch.no_grad():
        mu, logvar = net.encode(values, mask)
        z = mu + torch.exp(0.5 * logvar) * eps
        grid = net.scaler.inverse(net.decode(z, net.past_features(values, mask)))[:, 0]
    grid = grid.double().numpy()  # (S, T, D)
    pos = (pred_times - times[0]) / net.config.dt
    i0 = np.minimum(np.floor(pos).astype(int), net.n_steps - 2)
    w = (pos - i0)[None, :, None]
    return (1 - w) * grid[:, i0] + w * grid[:, i0 + 1]


@pytest.mark.parametrize("which", ["rest_of_horizon", "five_scattered", "between_steps",
                                   "unsorted_repeated"])
def test_decoding_only_the_asked_steps_equals_the_full_grid_path(predictor, flight, which):
    times, obs = flight
    t0, dt = times[0], predictor.dt
    pred_times = {
        "rest_of_horizon": t0 + np.arange(30, predictor.n_steps) * dt,
        "five_scattered": t0 + np.array([31, 47, 90, 150, predictor.n_steps - 1]) * dt,
        "between_steps": t0 + np.array([30.5, 31.25, 99.9, predictor.n_steps - 1.5]) * dt,
        "unsorted_repeated": t0 + np.array([100.0, 40.0, 70.5, 40.0, 0.0]) * dt,
    }[which]
    f = predictor.predict(times[:30], obs[:30], pred_times, n_samples=16, seed=4)
    ref = _reference_samples(predictor.forecaster, times[:30], obs[:30], pred_times, 16, 4)
    np.testing.assert_allclose(f.samples, ref, rtol=1e-5, atol=1e-5)


def test_same_seed_same_forecast_and_clock_shift_invariance(predictor, flight):
    times, obs = flight
    a = predictor.predict(times[:20], obs[:20], times[40:60], seed=3)
    b = predictor.predict(times[:20] - 10.0, obs[:20], times[40:60] - 10.0, seed=3)
    np.testing.assert_allclose(a.samples, b.samples, atol=1e-6)


def test_prediction_between_grid_steps_is_interpolated(predictor, flight):
    times, obs = flight
    dt = predictor.dt
    t0 = times[0]
    grid = predictor.predict(times[:20], obs[:20], t0 + np.array([50, 51]) * dt, seed=1)
    mid = predictor.predict(times[:20], obs[:20], t0 + np.array([50.25]) * dt, seed=1)
    expected = 0.75 * grid.samples[:, 0] + 0.25 * grid.samples[:, 1]
    np.testing.assert_allclose(mid.samples[:, 0], expected, atol=1e-6)


def test_missing_rows_and_zero_observations(predictor, flight):
    times, obs = flight
    holes = obs[:30].copy()
    holes[[3, 7, 8]] = np.nan
    f = predictor.predict(times[:30], holes, times[30:40])
    assert np.isfinite(f.mean).all()
    prior = predictor.predict(np.empty(0), np.empty((0, 3)), times[:50], t_start=times[0])
    assert prior.mean.shape == (50, 3) and np.isfinite(prior.cov).all()
    with pytest.raises(ValueError, match="t_start"):
        predictor.predict(np.empty(0), np.empty((0, 3)), times[:5])


def test_batched_prediction_matches_shapes(predictor, flight):
    times, obs = flight
    out = predictor.predict_batch([times[:10], times[:40] + 3.0], [obs[:10], obs[:40]],
                                  [times[10:20], times[40:45] + 3.0], n_samples=8)
    assert [f.mean.shape for f in out] == [(10, 3), (5, 3)]
    assert [f.samples.shape[0] for f in out] == [8, 8]


@pytest.mark.parametrize(
    "change, error, match",
    [
        (dict(obs=lambda o: o[:, :2]), ValueError, r"obs must have shape"),
        (dict(obs=lambda o: o[:-1]), ValueError, r"obs must have shape"),
        (dict(times=lambda t: t[::-1]), ValueError, r"times must be increasing"),
        (dict(times=lambda t: np.r_[t[:-1], np.nan]), ValueError, r"times must be finite"),
        (dict(times=lambda t: t[:, None]), ValueError, r"times must be 1-D"),
        (dict(obs=lambda o: np.where(o > 1e9, 0, np.inf)), ValueError, r"inf"),
        (dict(obs=lambda o: o.astype(str)), TypeError, r"obs must be numeric"),
        (dict(times=lambda t: [str(x) for x in t]), TypeError, r"times must be numeric"),
        (dict(times=lambda t: (t * 1e9).astype("timedelta64[ns]")), TypeError,
         r"times must be numbers \(seconds\), got dtype timedelta64"),
        (dict(pred=lambda q, t: q - 5.0), ValueError, r"before the trajectory start"),
        (dict(pred=lambda q, t: t[0] + np.array([2.0])), ValueError, r"past the horizon"),
        (dict(pred=lambda q, t: np.array([])), ValueError, r"pred_times must be a non-empty"),
        (dict(pred=lambda q, t: q * np.nan), ValueError, r"pred_times must be finite"),
        (dict(times=lambda t: t + np.r_[np.zeros(19), 5.0]), ValueError, r"outside the model's"),
    ],
)
def test_bad_input_raises_a_clear_error(predictor, flight, change, error, match):
    times, obs = flight
    t, o, q = times[:20], obs[:20], times[20:30]
    t = change.get("times", lambda x: x)(t)
    o = change.get("obs", lambda x: x)(o)
    q = change.get("pred", lambda x, _: x)(q, times)
    with pytest.raises(error, match=match):
        predictor.predict(t, o, q)


@pytest.mark.parametrize("n, error", [(1, ValueError), (2.5, TypeError), (True, TypeError)])
def test_bad_sample_counts(predictor, flight, n, error):
    times, obs = flight
    with pytest.raises(error, match="n_samples"):
        predictor.predict(times[:5], obs[:5], times[5:6], n_samples=n)


@pytest.mark.parametrize("seed, error", [(-1, ValueError), (2.5, TypeError), ("5", TypeError)])
def test_bad_seeds(predictor, flight, seed, error):
    times, obs = flight
    with pytest.raises(error, match="seed"):
        predictor.predict(times[:5], obs[:5], times[5:6], seed=seed)
    with pytest.raises(error, match="seed"):
        predictor.session(times[0]).predict(times[5:6], seed=seed)


def test_files_that_are_not_our_checkpoints(tmp_path):
    with pytest.raises(FileNotFoundError):
        tvae.load_predictor(tmp_path / "missing.ckpt")
    junk = tmp_path / "junk.ckpt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a tvae checkpoint"):
        tvae.load_predictor(junk)
    other = tmp_path / "other.ckpt"
    torch.save({"state_dict": {}}, other)
    with pytest.raises(ValueError, match="not a tvae checkpoint"):
        tvae.load_predictor(other)
    weird = tmp_path / "weird.ckpt"
    torch.save({"tvae_format": {"version": 2, "kind": "alien"},
                "hyper_parameters": {"config": {}}, "state_dict": {}}, weird)
    with pytest.raises(ValueError, match="unknown model kind"):
        tvae.load_predictor(weird)


@pytest.mark.parametrize("device, match", [
    ("garbage", "device must be a torch device"), ("meta", "holds no data"),
    ("cuda:7", "device 'cuda:7' is not available to this torch"),
])
def test_bad_devices_are_named_not_blamed_on_the_file(tiny_run, device, match):
    with pytest.raises(ValueError, match=match) as err:
        tvae.load_predictor(tiny_run["ckpt"], device=device)
    assert "checkpoint" not in str(err.value)


def test_a_damaged_or_truncated_checkpoint_is_an_error_not_wrong_weights(tiny_run, tmp_path):
    """torch.load does not verify the archive's checksums: flipped bytes inside a weight
    tensor would load as other weights and predict nonsense."""
    raw = bytearray(tiny_run["ckpt"].read_bytes())
    name = b"data/0"  # the first tensor's entry: its bytes follow the local header
    start = raw.index(name) + len(name) + 64
    raw[start:start + 16] = bytes(b ^ 0xFF for b in raw[start:start + 16])
    damaged = tmp_path / "damaged.ckpt"
    damaged.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match=r"damaged\.ckpt is damaged: its entry .* does not "
                                         r"match the checksum"):
        tvae.load_predictor(damaged)
    truncated = tmp_path / "truncated.ckpt"
    truncated.write_bytes(tiny_run["ckpt"].read_bytes()[:5000])
    with pytest.raises(ValueError, match="not a whole torch archive"):
        tvae.load_predictor(truncated)
    pickled = tmp_path / "module.ckpt"  # a whole pickled object, refused by weights_only
    torch.save(torch.nn.Linear(2, 2), pickled)
    with pytest.raises(ValueError, match="not a tvae checkpoint") as err:
        tvae.load_predictor(pickled)
    assert "weights_only=False" not in str(err.value)  # not the advice to unpickle it anyway


@pytest.mark.parametrize("weight", ["forecaster.log_noise", "forecaster.z_in.weight"])
def test_a_checkpoint_with_non_finite_weights_is_refused_by_name(tiny_run, tmp_path, weight):
    """A NaN noise had loaded and answered with a NaN measurement covariance; NaN weights
    would make every forecast non-finite."""
    ckpt = torch.load(tiny_run["ckpt"], weights_only=True)
    ckpt["state_dict"][weight] = ckpt["state_dict"][weight].clone()
    ckpt["state_dict"][weight].view(-1)[0] = float("nan")
    bad = tmp_path / "diverged.ckpt"
    torch.save(ckpt, bad)
    with pytest.raises(ValueError, match=rf"diverged\.ckpt: checkpoint holds non-finite "
                                         rf"\(NaN/inf\) weights in {re.escape(weight)}: "):
        tvae.load_predictor(bad)


def test_bfloat16_rounds_the_decoder_but_stays_the_same_model(tiny_run, predictor, flight):
    """bfloat16 keeps 8 significant bits (relative rounding 2^-9 = 0.2 % per value); through
    the decoder's per-sample layers the outputs move by well under 1 % of the data's spread
    per axis (`scale`), while a dtype that was ignored would change nothing."""
    fast = tvae.load_predictor(tiny_run["ckpt"], dtype="bfloat16")
    assert fast.sampler().w_out.dtype == torch.bfloat16
    times, obs = flight
    a = predictor.predict(times[:30], obs[:30], times[30:200], seed=1)
    b = fast.predict(times[:30], obs[:30], times[30:200], seed=1)
    rel = np.abs(a.samples - b.samples) / np.asarray(predictor.config.scale)
    assert rel.max() > 1e-4  # it really rounds
    assert rel.max() < 0.01 and rel.mean() < 0.002
    with pytest.raises(ValueError, match="dtype must be one of"):
        tvae.load_predictor(tiny_run["ckpt"], dtype="float16")


def test_checkpoint_round_trip_in_a_fresh_process(tiny_run, predictor, flight):
    """Plain downstream code: no Hydra, no Lightning, weights_only loading."""
    times, obs = flight
    np.save(tiny_run["root"] / "q.npy", np.stack([times[:30], *obs[:30].T]))
    code = textwrap.dedent(f"""
        import sys, numpy as np, tvae
        q = np.load({str(tiny_run['root'] / 'q.npy')!r})
        p = tvae.load_predictor({str(tiny_run['ckpt'])!r})
        f = p.predict(q[0], q[1:].T, q[0][10:30], n_samples=12, seed=7)
        np.save({str(tiny_run['root'] / 'mean.npy')!r}, f.mean)
        print(sorted(m for m in sys.modules if m.split('.')[0] in ('lightning', 'hydra')))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"  # neither Lightning nor Hydra was imported
    here = predictor.predict(times[:30], obs[:30], times[10:30], n_samples=12, seed=7)
    np.testing.assert_allclose(np.load(tiny_run["root"] / "mean.npy"), here.mean, rtol=1e-6)
