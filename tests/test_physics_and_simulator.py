"""Ball physics and the simulator: known trajectories, bounces, determinism."""

import numpy as np
import pytest

from datamodules.simulator import BallSimulator
from tvae.physics import BallPhysics


def test_drag_free_flight_is_a_parabola():
    phys = BallPhysics(drag=0.0, max_bounces=0)
    pos0, vel0 = np.array([0.1, -0.2, 0.3]), np.array([1.0, 4.0, 2.5])
    dt, n = 1 / 180, 200
    traj = phys.integrate(pos0, vel0, n, dt)
    t = np.arange(n)[:, None] * dt
    expected = pos0 + vel0 * t + 0.5 * np.array([0, 0, -9.8]) * t**2
    np.testing.assert_allclose(traj, expected, atol=1e-9)


def test_bounce_reverses_vz_and_scales_by_the_bounce_factors():
    factors = (0.8, 0.7, 0.6)
    phys = BallPhysics(drag=0.0, bounce=factors, table_z=0.5, max_bounces=1)
    dt = 1e-3
    # starts 1 mm above the table, falling at 2 m/s: bounces within the first step
    traj = phys.integrate(np.array([0.0, 0.0, 0.501]), np.array([1.0, 2.0, -2.0]), 400, dt)
    vel = np.diff(traj, axis=0) / dt
    after = vel[5]  # well after the bounce: gravity only changes vz
    np.testing.assert_allclose(after[:2], [0.8 * 1.0, 0.7 * 2.0], rtol=1e-9)
    vz_expected = 0.6 * (2.0 + 9.8 * 0.0005) - 9.8 * (5.5 * dt - 0.0005)
    assert after[2] == pytest.approx(vz_expected, abs=0.02)
    assert traj[:200, 2].min() >= 0.5 - 1e-6  # above the table until it comes down again


def test_max_bounces_lets_the_ball_through_afterwards():
    phys = BallPhysics(drag=0.0, table_z=0.0, max_bounces=1)
    traj = phys.integrate(np.array([0.0, 0.0, 0.05]), np.zeros(3), 600, 1e-3)
    z = traj[:, 2]
    assert (np.diff(np.sign(np.diff(z))) != 0).sum() >= 1  # it bounced once (turned upwards)
    assert z[-1] < 0  # and fell through the plane on the second contact


def test_quadratic_drag_matches_the_analytic_solution():
    # without gravity, 1-D motion under -k|v|v has y(t) = ln(1 + k v0 t) / k
    phys = BallPhysics(drag=0.15, max_bounces=0, gravity=0.0)
    traj = phys.integrate(np.zeros(3), [0, 6.0, 0], 100, 0.01)
    t = np.arange(100) * 0.01
    np.testing.assert_allclose(traj[:, 1], np.log(1 + 0.15 * 6.0 * t) / 0.15, rtol=1e-4)
    free = BallPhysics(drag=0.0, max_bounces=0).integrate(np.zeros(3), [0, 6.0, 0], 100, 0.01)
    assert traj[-1, 1] < free[-1, 1]


def test_integrate_batches_over_leading_axes():
    phys = BallPhysics()
    pos = np.zeros((4, 5, 3))
    vel = np.broadcast_to([1.0, 2.0, 3.0], (4, 5, 3))
    out = phys.integrate(pos, vel, 7, 0.01)
    assert out.shape == (4, 5, 7, 3)
    np.testing.assert_allclose(out[0, 0], out[3, 4])


@pytest.mark.parametrize(
    "kwargs", [{"drag": -1}, {"bounce": (1, 1)}, {"max_bounces": -1}, {"table_z": float("nan")}]
)
def test_physics_rejects_bad_parameters(kwargs):
    with pytest.raises(ValueError):
        BallPhysics(**kwargs)


def test_simulator_is_seeded_and_matches_the_paper_setup():
    sim = BallSimulator()
    a, b = sim.simulate(20, seed=3), sim.simulate(20, seed=3)
    c = sim.simulate(20, seed=4)
    assert len(a) == 20 and a[0].positions.shape == (216, 3)
    np.testing.assert_array_equal(a[5].positions, b[5].positions)
    assert not np.allclose(a[5].positions, c[5].positions)
    np.testing.assert_allclose(np.diff(a[0].times), 1 / 180)
    starts = np.array([f.positions[0] for f in sim.simulate(2000, seed=0)])
    np.testing.assert_allclose(starts.mean(0), [0, 0, 0.3], atol=0.05)
    np.testing.assert_allclose(starts.std(0), np.hypot([0.5, 1.0, 0.01], 0.01), rtol=0.1)


def test_simulated_noise_has_the_configured_scale():
    noisy = BallSimulator(noise_std=0.02).simulate(50, seed=1)
    clean = BallSimulator(noise_std=0.0).simulate(50, seed=1)
    # same seed draws the same initial states first, so the difference is the noise
    diff = np.concatenate([n.positions - c.positions for n, c in zip(noisy, clean, strict=True)])
    assert diff.std() == pytest.approx(0.02, rel=0.05)


def test_simulator_rejects_bad_settings():
    with pytest.raises(ValueError, match="pos_std"):
        BallSimulator(pos_std=(1.0, 1.0))
    with pytest.raises(ValueError, match="noise_std"):
        BallSimulator(noise_std=-0.1)


def test_strided_integration_matches_step_by_step():
    phys = BallPhysics(drag=0.15, bounce=(0.85, 0.9, 0.8))
    rng = np.random.default_rng(0)
    pos = rng.normal([0, 0, 0.3], [0.5, 1, 0.01], (20, 3))
    vel = rng.normal([-1.4, 4.5, 2.3], 1.0, (20, 3))
    ref = phys.integrate(pos, vel, 216, 1 / 180)
    assert (ref[:, :, 2].min(1) < 0.01).all()  # every flight reached the table
    for stride, tol in ((4, 1e-5), (8, 1e-4)):
        np.testing.assert_allclose(phys.integrate(pos, vel, 216, 1 / 180, stride), ref, atol=tol)
    with pytest.raises(ValueError, match="stride"):
        phys.integrate(pos, vel, 10, 0.01, stride=0)
