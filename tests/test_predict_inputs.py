"""Predictions under bad or unusual input: nothing non-finite, nothing silent (issue 10, 12–17)."""

import copy

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import tvae
from tvae.forecaster import build_forecaster
from tvae.predictor import MAX_DRAWS, MAX_POSITIONS, Predictor
from tvae.query import MAX_SIGMAS


@pytest.fixture(scope="module")
def flight():
    from datamodules.simulator import BallSimulator

    f = BallSimulator().simulate(1, seed=21)[0]
    return f.times, f.positions


def test_absurd_observation_is_rejected_naming_it_and_the_bound(predictor, flight):
    times, obs = flight
    bad = obs[:20].copy()
    bad[13] = [3e4, 0.0, 0.0]
    with pytest.raises(ValueError, match=rf"obs\[13\] = \[30000.0, 0.0, 0.0\] is absurd.*"
                                         rf"{MAX_SIGMAS:g} training standard deviations"):
        predictor.predict(times[:20], bad, times[20:30])
    edge = obs[:20].copy()  # just inside the bound is a valid (if odd) query
    edge[13] = np.asarray(predictor.config.loc) + 0.99 * MAX_SIGMAS * np.asarray(
        predictor.config.scale)
    assert np.isfinite(predictor.predict(times[:20], edge, times[20:30]).cov).all()


def test_non_finite_model_output_is_an_error_not_an_answer(predictor, flight):
    broken = copy.deepcopy(predictor.forecaster)
    with torch.no_grad():
        broken.head[1][-1].bias[5] = float("nan")
    times, obs = flight
    with pytest.raises(ValueError, match="prediction is not finite"):
        Predictor(broken, "tvae").predict(times[:20], obs[:20], times[:30])


@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_finite_input_within_the_bound_gives_finite_output(predictor, data):
    T, dt = predictor.n_steps, predictor.dt
    steps = np.sort(data.draw(st.lists(st.integers(0, T - 1), max_size=40)))
    reach = 0.999 * MAX_SIGMAS * np.asarray(predictor.config.scale)
    loc = np.asarray(predictor.config.loc)
    obs = np.array([[data.draw(st.floats(-1.0, 1.0)) for _ in range(3)] for _ in steps])
    obs = loc + obs.reshape(-1, 3) * reach
    if len(obs):
        obs[data.draw(st.lists(st.integers(0, len(obs) - 1), max_size=3))] = np.nan
    pred = np.sort(np.array(data.draw(st.lists(st.floats(0.0, (T - 1) * dt), min_size=1,
                                               max_size=20))))
    f = predictor.predict(steps * dt, obs, pred, n_samples=4, t_start=0.0,
                          seed=data.draw(st.integers(0, 2**31)))
    for arr in (f.samples, f.mean, f.cov, f.std, f.measurement_cov):
        assert np.isfinite(arr).all()


def test_too_many_samples_is_a_clear_error(predictor, flight):
    times, obs = flight
    with pytest.raises(ValueError, match=rf"1000000 draws, over the limit of {MAX_DRAWS}"):
        predictor.predict(times[:10], obs[:10], times[10:20], n_samples=10**6)
    with pytest.raises(ValueError, match="split the batch"):
        predictor.predict_batch([times[:10]] * 64, [obs[:10]] * 64, [times[10:20]] * 64,
                                n_samples=MAX_DRAWS // 32)


def test_too_many_sampled_positions_is_a_clear_error(predictor, flight):
    """Prediction times may repeat, so the grid does not bound the answer's size: samples ×
    times does."""
    times, obs = flight
    many = np.repeat(times[20:30], 2**11)  # 20480 times
    with pytest.raises(ValueError, match=rf"over the limit of {MAX_POSITIONS} per call"):
        predictor.predict(times[:10], obs[:10], many, n_samples=1024)
    assert predictor.predict(times[:10], obs[:10], many[:64], n_samples=4).samples.shape == \
        (4, 64, 3)


def test_bad_seeds_starts_and_batch_arguments_are_named(predictor, flight):
    times, obs = flight
    args = (times[:10], obs[:10], times[10:12])
    with pytest.raises(ValueError, match=r"seed must be in \[0, 18446744073709551615\]"):
        predictor.predict(*args, seed=2**64)
    predictor.predict(*args, seed=2**64 - 1)
    with pytest.raises(TypeError, match="t_start must be numbers, got booleans"):
        predictor.predict(*args, t_start=True)
    with pytest.raises(TypeError, match="times must be numbers, got booleans"):
        predictor.predict([True, True], obs[:2], times[10:12])
    for bad in ({"t_start": 0.5}, {"times": times[0]}, {"obs": "abc"}):
        kw = {"times": [args[0]], "obs": [args[1]], "pred_times": [args[2]], **bad}
        with pytest.raises(TypeError, match=f"predict_batch takes {next(iter(bad))} as one "
                                            f"entry per trajectory"):
            predictor.predict_batch(**kw)


def test_float32_epoch_seconds_say_why_they_fail(predictor, flight):
    times, obs = flight
    epoch = (1.7e9 + times[:20]).astype(np.float32)
    with pytest.raises(ValueError, match="times are float32, which cannot resolve them"):
        predictor.predict(epoch, obs[:20], epoch[-1:].astype(np.float64))
    small = times[:20].astype(np.float32)  # float32 is fine where it resolves the grid
    predictor.predict(small, obs[:20], times[20:25])


def test_times_too_large_for_float64_to_resolve_the_grid_say_so(predictor, flight):
    """Past ~1e13 s float64 is coarser than a tenth of a step (5.6e-4 s): the observations
    would land on wrong steps (the mean moved by 8 cm at 1e13 s, then the sampler failed)."""
    times, obs = flight
    predictor.predict(1e12 + times[:20], obs[:20], 1e12 + times[20:25])  # 1.2e-4 s: fine
    for offset in (1e13, 1e16):
        with pytest.raises(ValueError, match="too large for float64 to resolve the grid"):
            predictor.predict(offset + times[:20], obs[:20], offset + times[20:25])
    with pytest.raises(ValueError, match="too large for float64"):
        predictor.session(t_start=1e14)


def test_epoch_second_queries_are_checked_to_the_grid_not_to_a_second(predictor, flight):
    """float64 epoch seconds (~1.7e9 s) resolve ~0.2 µs: the window check must stay that
    tight (a tolerance relative to t0 would let a time 1.7 s past the horizon through)."""
    times, obs = flight
    t = 1.7e9 + times[:20]
    end = t[0] + predictor.horizon
    f = predictor.predict(t, obs[:20], [end - predictor.dt, end], seed=0)
    assert f.mean.shape == (2, 3)
    on_grid = t[0] + np.arange(20, predictor.n_steps) * predictor.dt  # rounded at 1.7e9 s
    q = predictor.checker.query(t, obs[:20], on_grid)
    np.testing.assert_array_equal(q.step, np.arange(20, predictor.n_steps))
    assert not q.frac.any()  # each time is its grid step, not a 1e-4 blend with the next
    with pytest.raises(ValueError, match="past the horizon"):
        predictor.predict(t, obs[:20], [end + 0.1 * predictor.dt])


@pytest.mark.parametrize("kind", ["tvae", "lstm", "physics"])
def test_a_trajectorys_samples_depend_on_the_seed_and_itself_only(predictor, flight, kind):
    p = predictor if kind == "tvae" else Predictor(
        build_forecaster(kind, predictor.config.data_spec().as_dict()), kind)
    times, obs = flight
    queries = [(times[:20], obs[:20], times[20:40]), (times[:35] + 4.0, obs[:35], times[60:70]
                                                      + 4.0), (times[:8], obs[:8], times[8:9])]
    batch = p.predict_batch(*zip(*queries, strict=True), n_samples=6, seed=5)
    for f, q in zip(batch, queries, strict=True):
        alone = p.predict(*q, n_samples=6, seed=5)
        np.testing.assert_allclose(f.samples, alone.samples, rtol=1e-5, atol=1e-5)
    unseeded = p.predict(*queries[0], n_samples=6)
    assert not np.allclose(unseeded.samples, batch[0].samples)
    # one seed per trajectory: each its own draws, those of predicting it alone with its seed
    own = p.predict_batch(*zip(*queries, strict=True), n_samples=6, seed=[5, 6, 7])
    for f, q, s in zip(own, queries, [5, 6, 7], strict=True):
        alone = p.predict(*q, n_samples=6, seed=s)
        np.testing.assert_allclose(f.samples, alone.samples, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(own[0].samples, batch[0].samples)  # seed 5 both times
    assert not np.allclose(own[1].samples, batch[1].samples)


@pytest.mark.parametrize("seed, error, match", [
    ([1, 2], ValueError, r"seed has 2 entries for 3 trajectories"),
    ([1, -2, 3], ValueError, r"seed\[1\] must be in \[0, 18446744073709551615\], got -2"),
    ([1, 2.5, 3], TypeError, r"seed\[1\] must be an integer, got float"),
    (2.5, TypeError, r"seed must be an integer, got float"),
])
def test_bad_batch_seeds_are_named(predictor, flight, seed, error, match):
    times, obs = flight
    with pytest.raises(error, match=match):
        predictor.predict_batch([times[:10]] * 3, [obs[:10]] * 3, [times[10:12]] * 3, seed=seed)


def test_forecast_times_are_a_copy(predictor, flight):
    times, obs = flight
    pred = times[20:30].copy()
    f = predictor.predict(times[:20], obs[:20], pred)
    pred[:] = 0.0
    np.testing.assert_array_equal(f.times, times[20:30])


def test_repeated_time_stamps_are_averaged_as_the_grid_does(predictor, flight):
    times, obs = flight
    t = np.insert(times[:20], 10, times[10])
    y = np.insert(obs[:20], 10, obs[10] + [0.02, -0.02, 0.04], axis=0)
    averaged = obs[:20].copy()
    averaged[10] += [0.01, -0.01, 0.02]
    a = predictor.predict(t, y, times[20:40], seed=1)
    b = predictor.predict(times[:20], averaged, times[20:40], seed=1)
    np.testing.assert_allclose(a.samples, b.samples, rtol=1e-5, atol=1e-6)


def test_hand_edited_checkpoint_names_the_bad_key(tiny_run, tmp_path):
    ckpt = torch.load(tiny_run["ckpt"], map_location="cpu", weights_only=True)
    ckpt["hyper_parameters"]["config"]["n_steps"] = str(ckpt["hyper_parameters"]["config"]
                                                        ["n_steps"])
    torch.save(ckpt, tmp_path / "edited.ckpt")
    with pytest.raises(ValueError, match="n_steps must be int, got str"):
        tvae.load_predictor(tmp_path / "edited.ckpt")


def test_tensors_and_masked_arrays_are_read_as_their_data(predictor, flight):
    """A tensor that requires grad is read detached (not torch's numpy() error), a bfloat16
    one as float32, and a masked array's masked entries are missing observations (NaN), not
    the values under the mask; a session takes torch scalars for its times."""
    times, obs = flight
    t, y, q = times[:30], obs[:30], times[30:40]
    want = predictor.predict(t, y, q, seed=1).samples
    got = predictor.predict(torch.tensor(t, requires_grad=True),
                            torch.tensor(y, requires_grad=True), torch.tensor(q), seed=1,
                            t_start=torch.tensor(t[0], requires_grad=True)).samples
    np.testing.assert_array_equal(got, want)
    rounded = torch.tensor(y).to(torch.bfloat16)
    np.testing.assert_array_equal(
        predictor.predict(t, rounded, q, seed=1).samples,
        predictor.predict(t, rounded.float().numpy(), q, seed=1).samples)
    hidden = np.ma.masked_array(y.copy(), mask=np.zeros_like(y, dtype=bool))
    hidden.data[10:20], hidden.mask[10:20] = 5.0, True
    missing = y.copy()
    missing[10:20] = np.nan
    np.testing.assert_array_equal(predictor.predict(t, hidden, q, seed=1).samples,
                                  predictor.predict(t, missing, q, seed=1).samples)
    with pytest.raises(ValueError, match="times must be finite"):
        predictor.predict(np.ma.masked_array(t, mask=t > t[20]), y, q)
    s = predictor.session(torch.tensor(t[0]))
    for ti, yi in zip(t, y, strict=True):
        s.observe(torch.tensor(ti), torch.tensor(yi, requires_grad=True))
    # (its pre-activations are summed step by step: equal to float32 rounding)
    np.testing.assert_allclose(s.predict(q, seed=1).samples, want, rtol=1e-5, atol=1e-5)
