"""Streaming sessions: one observation at a time gives the same forecast as predict()."""

import numpy as np
import pytest
import torch

from tvae.forecaster import build_forecaster
from tvae.predictor import Predictor


@pytest.fixture(scope="module")
def stream():
    """An irregular stream: dropped frames, a missed (NaN) frame, a repeated time stamp."""
    from datamodules.simulator import BallSimulator

    f = BallSimulator().simulate(1, seed=11)[0]
    keep = np.r_[0:10, 12:30, 31:45]
    times, obs = 100.0 + f.times[keep], f.positions[keep].copy()
    obs[7] = np.nan
    times = np.insert(times, 15, times[15])
    obs = np.insert(obs, 15, obs[15] + 0.01, axis=0)
    return times, obs


def test_session_equals_predict_on_the_same_observations(predictor, stream):
    times, obs = stream
    s = predictor.session(t_start=times[0])
    pred = times[0] + np.linspace(0.3, predictor.horizon, 40)
    net = predictor.forecaster
    for n, (t, y) in enumerate(zip(times, obs, strict=True), start=1):
        s.observe(t, y)
        if n in (1, 8, 16, len(times)):
            a = s.predict(pred, n_samples=12, seed=n)
            b = predictor.predict(times[:n], obs[:n], pred, n_samples=12, seed=n)
            np.testing.assert_allclose(a.samples, b.samples, rtol=1e-5, atol=1e-5)
            q = predictor.checker.query(times[:n], obs[:n], pred)
            dense = net.sampler().preactivations(torch.from_numpy(q.values).float()[None],
                                                 torch.from_numpy(q.mask)[None])
            torch.testing.assert_close(s._pre, dense, rtol=1e-5, atol=1e-5)  # step by step


def test_session_prior_and_bad_observations(predictor, stream):
    times, obs = stream
    s = predictor.session(t_start=times[0])
    prior = s.predict(times[:5] + 0.5, seed=0)
    np.testing.assert_allclose(
        prior.samples, predictor.predict(np.empty(0), np.empty((0, 3)), times[:5] + 0.5,
                                         t_start=times[0], seed=0).samples, rtol=1e-5, atol=1e-5)
    s.observe(times[3], obs[3])
    with pytest.raises(ValueError, match="before the previous one"):
        s.observe(times[2], obs[2])
    with pytest.raises(ValueError, match="obs must have shape"):
        s.observe(times[4], obs[4, :2])
    with pytest.raises(ValueError, match="outside the model's window"):
        s.observe(times[0] + 5.0, obs[4])
    with pytest.raises(ValueError, match=r"obs\[0\] = .* is absurd"):
        s.observe(times[4], [1e6, 0.0, 0.0])
    with pytest.raises(ValueError, match="t_start must be one finite number"):
        predictor.session(t_start=np.nan)
    assert len(s.times) == 1  # rejected observations were not kept


def _edge_start(dt: float, offset: float, step: int) -> float:
    """A start time t0 for which t0 + offset·dt lands, in floats, on grid step `step` (just
    outside the grid) although it is within half a step of it."""
    from tvae.grid import grid_index

    for t0 in np.arange(0.0001, 1.0, 0.0001):
        if grid_index(np.array([t0 + offset * dt]), t0, dt)[0] == step:
            return float(t0)
    raise AssertionError("no such start found")


def test_a_rejected_observation_leaves_the_session_as_it_was(predictor, stream):
    """Several observations at once, or a time that rounds to a step outside the grid (at
    the window's edges, within half a step), are errors, and the session is unchanged."""
    times, obs = stream
    dt, n = predictor.dt, predictor.n_steps
    s = predictor.session(t_start=times[0])
    s.observe(times[0], obs[0])
    pre = s._pre.clone()
    with pytest.raises(ValueError, match="observe takes one observation"):
        s.observe(times[1:3], obs[1:3])
    with pytest.raises(ValueError, match="observe takes one observation"):
        s.observe(times[1], obs[1:3])
    for offset, step in ((-0.5, -1), (n - 0.5, n)):
        t0 = _edge_start(dt, offset, step)
        edge = predictor.session(t_start=t0)
        with pytest.raises(ValueError, match="outside the model's window"):
            edge.observe(t0 + offset * dt, obs[0])
        assert edge.times == [] and not edge._counts.any()
        with pytest.raises(ValueError, match="outside the model's window"):  # not dropped
            predictor.predict(sorted([t0 + offset * dt, t0 + 0.1]), obs[:2], [t0 + 0.5],
                              t_start=t0)
    assert len(s.times) == 1 and s._counts.sum() == 1
    torch.testing.assert_close(s._pre, pre, rtol=0, atol=0)


def test_session_of_a_model_without_incremental_layers(predictor, stream):
    """The physics baseline has no first layer to update: the session keeps the observations."""
    physics = Predictor(build_forecaster("physics", predictor.config.data_spec().as_dict()),
                        "physics")
    times, obs = stream
    s = physics.session(t_start=times[0])
    for t, y in zip(times[:30], obs[:30], strict=True):
        s.observe(t, y)
    pred = times[30:40]
    np.testing.assert_allclose(s.predict(pred, seed=1).samples,
                               physics.predict(times[:30], obs[:30], pred, seed=1).samples)


def test_a_session_of_a_live_predictor_keeps_the_weights_it_started_with(predictor, stream):
    """A predictor of a module in training re-reads its weights at each prediction; a session
    sums first-layer terms of the weights it started with, so it predicts with those throughout
    (never a mix of old sums and new layers)."""
    import copy

    times, obs = stream
    net = copy.deepcopy(predictor.forecaster)
    frozen = Predictor(copy.deepcopy(net), "tvae")
    live = Predictor(net, "tvae", live=True)
    s = live.session(t_start=times[0])
    for t, y in zip(times[:20], obs[:20], strict=True):
        s.observe(t, y)
    with torch.no_grad():
        net.z_in.bias.add_(1.0)  # a training step, in place
    pred = times[0] + np.linspace(0.3, predictor.horizon, 10)
    a = s.predict(pred, n_samples=8, seed=1)
    b = frozen.predict(times[:20], obs[:20], pred, n_samples=8, seed=1)
    np.testing.assert_allclose(a.samples, b.samples, rtol=1e-5, atol=1e-5)
    moved = live.predict(times[:20], obs[:20], pred, n_samples=8, seed=1)
    assert np.abs(moved.samples - b.samples).max() > 1e-3  # the live predictor saw the step
