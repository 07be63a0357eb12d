"""Ball physics and the simulator: known trajectories, bounces, spin, domain randomisation,
determinism."""

import hashlib

import hydra
import numpy as np
import pytest

from datamodules.simulator import BallSimulator, Uniform
from tvae.physics import BallPhysics
from tvae.physics.ball import integrate_flights
from tvae.physics.bounce import rebound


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


def test_a_drag_free_bounce_is_exact_in_strided_steps():
    # without drag a flight is a parabola on each side of its bounce, which RK4 steps and the
    # quintic Hermite interpolant reproduce exactly: so must the strided contact and the grid
    # points around it (four secant steps had left up to 3.5e-4 m at stride 14; step by step
    # the simulator keeps its two secant steps, ~6e-8 m here)
    g, factors, table = 9.8, np.array([0.8, 0.7, 0.6]), 0.1
    phys = BallPhysics(drag=0.0, bounce=tuple(factors), table_z=table, max_bounces=1)
    rng = np.random.default_rng(0)
    pos = np.column_stack([np.zeros((40, 2)), rng.uniform(0.2, 0.6, 40)])
    vel = rng.uniform([-1, 2, -1], [1, 5, 3], (40, 3))
    t = (np.arange(216) / 180)[None, :, None]  # (1, T, 1)
    acc = np.array([0.0, 0.0, -g])
    t_c = ((vel[:, 2] + np.sqrt(vel[:, 2] ** 2 + 2 * g * (pos[:, 2] - table))) / g)[:, None, None]
    pos_c = pos[:, None] + vel[:, None] * t_c + 0.5 * acc * t_c**2
    vel_out = (vel[:, None] + acc * t_c) * np.array([1, 1, -1]) * factors
    exact = np.where(t < t_c, pos[:, None] + vel[:, None] * t + 0.5 * acc * t**2,
                     pos_c + vel_out * (t - t_c) + 0.5 * acc * (t - t_c) ** 2)
    for stride in (3, 5, 8, 14):
        np.testing.assert_allclose(phys.integrate(pos, vel, 216, 1 / 180, stride), exact,
                                   rtol=0, atol=1e-9)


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
    "kwargs", [{"drag": -1}, {"bounce": (1, 1)}, {"max_bounces": -1}, {"table_z": float("nan")},
               {"gravity": -9.8}, {"gravity": float("inf")}]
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
    for stride, tol in ((4, 1e-6), (8, 1e-5), (14, 5e-5)):  # 14: the default 0.08 s at 180 Hz
        np.testing.assert_allclose(phys.integrate(pos, vel, 216, 1 / 180, stride), ref, atol=tol)
    ref_100 = phys.integrate(pos, vel, 120, 1 / 100)  # 100 Hz: the default stride is 8
    np.testing.assert_allclose(phys.integrate(pos, vel, 120, 1 / 100, 8), ref_100, atol=5e-5)
    with pytest.raises(ValueError, match="stride"):
        phys.integrate(pos, vel, 10, 0.01, stride=0)
    for steps in (-1, 2.5):
        with pytest.raises(ValueError, match="n_steps must be an integer >= 0"):
            phys.integrate(pos, vel, steps, 0.01)


def test_a_strided_step_rising_at_its_start_bounces_where_the_ball_comes_down():
    # a low hop (after a bounce, max_bounces >= 2) or a ball starting low climbs, turns and
    # comes down to the table inside one 0.08 s step: the chord's root lies on the climb, so
    # the contact is searched from the step's end (it had been placed on the climb, 0.3 m off)
    phys = BallPhysics(drag=0.15)
    pos, vel = np.array([[0, 0, 0.001], [0.2, 0, 0.01]]), np.array([[1.0, 0, 0.3], [0, 2, 0.2]])
    ref = phys.integrate(pos, vel, 60, 1 / 180)
    np.testing.assert_allclose(phys.integrate(pos, vel, 60, 1 / 180, 14), ref, atol=5e-5)
    rng = np.random.default_rng(0)  # flights of three bounces, some hops of a step or less
    pos = np.column_stack([rng.normal(0, 0.3, (200, 2)), rng.uniform(0.05, 0.4, 200)])
    vel = rng.normal([0, 3, -1], [1, 1, 1.5], (200, 3))
    phys = BallPhysics(drag=0.15, bounce=(0.85, 0.9, 0.6), max_bounces=3)
    ref = phys.integrate(pos, vel, 216, 1 / 180)
    err = np.abs(phys.integrate(pos, vel, 216, 1 / 180, 14) - ref).max(axis=(1, 2))
    assert np.median(err) < 5e-5 and err.max() < 1e-3  # 3e-4 and 0.54 m before


def test_bounces_before_the_start_count_against_max_bounces():
    phys = BallPhysics(max_bounces=1)
    pos, vel = np.array([[0.0, 0.0, 0.3]] * 2), np.array([[0.0, 2.0, 0.0]] * 2)
    for stride in (1, 8):
        flights = phys.integrate(pos, vel, 40, 0.01, stride, bounced=np.array([0, 1]))
        assert flights[0, :, 2].min() > -0.01  # bounced on the table
        assert flights[1, -1, 2] < -0.3  # its one bounce was used: it falls through
        alone = phys.integrate(pos[:1], vel[:1], 40, 0.01, stride)[0]
        np.testing.assert_allclose(flights[0], alone, rtol=0, atol=1e-12)  # BLAS bits (stride)
    np.testing.assert_array_equal(phys.integrate(pos, vel, 40, 0.01, bounced=[False, True]),
                                  phys.integrate(pos, vel, 40, 0.01, bounced=[0, 1]))
    wrapped = np.array([2**63, 0], dtype=np.uint64)  # negative as int64
    for bad in (np.array([0.5, 1.0]), np.array([0, 1, 1]), np.array([-1, 0]), [[0, 1]] * 2,
                [[0, 1]], wrapped):
        with pytest.raises(ValueError, match="bounced must be counts >= 0"):
            phys.integrate(pos, vel, 10, 0.01, bounced=bad)


def test_parameters_given_as_numpy_scalars_are_plain_numbers():
    phys = BallPhysics(drag=np.array(0.12), table_z=np.float32(0.5), max_bounces=2.0)
    assert (type(phys.drag), type(phys.table_z), type(phys.max_bounces)) == (float, float, int)
    pos, vel = np.array([[0.0, 0.0, 0.8]]), np.array([[0.0, 2.0, 0.0]])
    np.testing.assert_array_equal(
        phys.integrate(pos, vel, 50, 0.01),
        BallPhysics(drag=0.12, table_z=0.5, max_bounces=2).integrate(pos, vel, 50, 0.01))


# Computed with the spin-free code before spin and domain randomisation were added: the paper's
# simulation must stay what it was, bit for bit. STRIDED_SEED_0: the physics baseline's strided
# integration since a strided step's contact is the root of its interpolant refined on the
# flight's Taylor expansion (`_bounce_step`; flight 7 bounces: 7e-13 m from the four secant
# steps before; see test_strided_integration_matches_step_by_step).
PAPER_FLIGHTS_SEED_11 = {
    (0, 0): [-0.002107022274588203, 1.3516070036705081, 0.30757123519693186],
    (1, 100): [-0.6693279604962847, 2.1183091138575914, 0.07382310994656772],
    (2, 150): [-0.66823825997639, 3.0939131770856143, 0.12970302249588903],
    (3, 215): [-3.1756471996544025, 5.3456459242125645, -0.8728473902432163],
}
STRIDED_SEED_0 = {
    (3, 77): [-1.9334848905293374, 1.0198906289080458, 0.5695006615359722],
    (7, 200): [-0.8382631600818974, 2.5152232219374895, -0.9687144910160022],
}


def _launches(n, seed):
    rng = np.random.default_rng(seed)
    return (rng.normal([0, 0, 0.3], [0.5, 1, 0.01], (n, 3)),
            rng.normal([-1.4, 4.5, 2.3], 1.0, (n, 3)))


def test_the_spin_free_simulation_is_unchanged_bit_for_bit():
    flights = BallSimulator().simulate(4, seed=11)
    for (i, j), xyz in PAPER_FLIGHTS_SEED_11.items():
        np.testing.assert_array_equal(flights[i].positions[j], xyz)
    np.testing.assert_array_equal(flights[0].times, np.arange(216) * (1 / 180))
    pos, vel = _launches(20, seed=0)
    strided = BallPhysics(drag=0.15, bounce=(0.85, 0.9, 0.8)).integrate(pos, vel, 216, 1 / 180, 8)
    for (i, j), xyz in STRIDED_SEED_0.items():
        np.testing.assert_array_equal(strided[i, j], xyz)
    # zero spin is no spin, exactly, in both integrators
    for stride in (1, 8):
        phys = BallPhysics(friction=0.0)
        np.testing.assert_array_equal(phys.integrate(pos, vel, 216, 1 / 180, stride, spin=0 * pos),
                                      phys.integrate(pos, vel, 216, 1 / 180, stride))


# Computed before the integrator's RK4 moved into reused buffers (c3aa89f): the rewrite does
# the same arithmetic in the same order, so spin, friction and per-flight parameters keep their
# bits too. Step by step the integrator has no BLAS product (elementwise arithmetic, and a
# two-term einsum at a bounce), so a digest of the whole output pins every bit of it (a point
# pin misses most one-ulp changes); the strided one interpolates by BLAS products, whose last
# bits may differ between CPUs, so points to 1e-12 m. Flight 2's contact lies between its
# steps 138 and 139: the interpolant before it and the one after it (re-pinned when the
# strided contact became the interpolant's root refined on the flight's Taylor expansion:
# the flight's height at the contact is now 1e-13 m from the table, where the four secant
# steps had left 7e-8 m; both points moved by about that, closer to the step-by-step
# flight).
PER_FLIGHT_SEED_3_SHA256 = "58ec2c94e69d5ac5de791edc35f24a99b291e1c4b8255144530fc701e707bbdc"
SPINNING_STRIDED_SEED_3 = {
    (2, 138): [-2.0874911692621767, 2.87970510562572, 0.004148257879900348],
    (2, 139): [-2.0929838359537043, 2.8916317626268966, 0.015293235490525577],
    (4, 100): [-1.1069181335833718, 1.3520147221239416, 0.5886265308443859],
}


def test_spin_friction_and_per_flight_parameters_keep_their_bits():
    rng = np.random.default_rng(3)
    pos = rng.normal([0, 0, 0.3], [0.5, 1, 0.01], (6, 3))
    vel = rng.normal([-1.4, 4.5, 2.3], 1.0, (6, 3))
    spin = rng.normal(0, 80, (6, 3))
    drag, friction = (0.1, 0.2, 0.15, 0.12, 0.18, 0.14), (0.2, 0.0, 0.3, 0.1, 0.25, 0.2)
    physics = [BallPhysics(drag=d, friction=f) for d, f in zip(drag, friction, strict=True)]
    dt = np.array([1 / 180, 1 / 120, 1 / 100, 1 / 150, 1 / 180, 1 / 110])
    flights = integrate_flights(physics, pos, vel, 216, dt, spin)
    assert (flights[:, :, 2].min(1) < 0.01).all()  # every flight bounced
    assert hashlib.sha256(flights.tobytes()).hexdigest() == PER_FLIGHT_SEED_3_SHA256
    phys = BallPhysics(drag=0.12, bounce=(0.85, 0.9, 0.8), friction=0.25)
    strided = phys.integrate(pos, vel, 216, 1 / 180, 14, spin=spin)
    for (i, j), xyz in SPINNING_STRIDED_SEED_3.items():
        np.testing.assert_allclose(strided[i, j], xyz, rtol=0, atol=1e-12)


def test_the_default_sim_config_is_the_papers_simulator(make_cfg):
    assert hydra.utils.instantiate(make_cfg().data.simulator) == BallSimulator()
    randomised = hydra.utils.instantiate(make_cfg("data=sim_random").data.simulator)
    assert isinstance(randomised.physics["drag"], Uniform)
    assert isinstance(randomised.spin, Uniform) and randomised.reverse_fraction == 0.5
    override = make_cfg("data.simulator.physics.bounce=[[0.8,0.8,0.7],[0.9,0.9,0.8]]")
    assert hydra.utils.instantiate(override.data.simulator).physics["bounce"] == Uniform(
        (0.8, 0.8, 0.7), (0.9, 0.9, 0.8))


@pytest.mark.parametrize("spin", [(-100.0, 0.0, 0.0), (100.0, 0.0, 0.0), (0.0, 0.0, 100.0),
                                  (30.0, 0.0, -80.0)])
def test_magnus_force_turns_the_velocity_about_the_spin(spin):
    """Without gravity and drag, k_m ω × v (ω ⊥ v) turns v at the rate k_m ‖ω‖ towards ω × v:
    a circle. For a ball flying +y, topspin is about -x (ẑ × ŷ) and dips the ball; spin
    about +z curves it to -x, to the left."""
    phys = BallPhysics(drag=0.0, gravity=0.0, max_bounces=0, magnus=0.005)
    v0, dt, n = np.array([0.0, 5.0, 0.0]), 1 / 500, 200
    traj = phys.integrate(np.zeros(3), v0, n, dt, spin=np.array(spin))
    rate = 0.005 * np.linalg.norm(spin)
    side = np.cross(spin, v0) / np.linalg.norm(np.cross(spin, v0))
    t = np.arange(n)[:, None] * dt
    expected = (5.0 / rate) * (np.sin(rate * t) * [0, 1, 0] + (1 - np.cos(rate * t)) * side)
    np.testing.assert_allclose(traj, expected, atol=1e-9)
    if spin == (-100.0, 0.0, 0.0):
        assert traj[-1, 2] < -0.05  # topspin dips: 0.1 m in 0.4 s
    if spin == (0.0, 0.0, 100.0):
        assert traj[-1, 0] < -0.05


def test_spin_along_the_flight_and_no_magnus_coefficient_change_nothing_in_flight():
    free = BallPhysics(max_bounces=0).integrate(np.zeros(3), [0, 5.0, 1.0], 100, 0.01)
    along = BallPhysics(max_bounces=0, gravity=0.0).integrate(
        np.zeros(3), [0, 5.0, 0], 100, 0.01, spin=np.array([0, 300.0, 0]))
    straight = BallPhysics(max_bounces=0, gravity=0.0).integrate(np.zeros(3), [0, 5.0, 0], 100,
                                                                   0.01)
    np.testing.assert_allclose(along, straight, atol=1e-12)
    no_magnus = BallPhysics(max_bounces=0, magnus=0.0).integrate(
        np.zeros(3), [0, 5.0, 1.0], 100, 0.01, spin=np.array([-300.0, 0, 0]))
    np.testing.assert_array_equal(no_magnus, free)


def _contact(vx, vz, spin_y=0.0, friction=0.5, e=0.9, tangential=1.0):
    vel = np.array([[vx, 0.0, vz]])
    spin = np.array([[0.0, spin_y, 0.0]])
    return rebound(vel, spin, np.array([[tangential, tangential, e]]), np.array([friction]),
                   np.array([0.02]))


def test_bounce_without_friction_is_the_spin_free_reflection():
    vel = np.array([[1.0, -2.0, -3.0], [0.5, 0.2, -1.0]])
    factors = np.array([[0.8, 0.7, 0.6]])
    out, spin = rebound(vel, None, factors, np.zeros(1), np.array([0.02]))
    np.testing.assert_array_equal(out, vel * [1, 1, -1] * factors)
    assert spin is None  # nothing spins, nothing starts to
    topspin = np.array([[0.0, 150.0, 20.0], [-30.0, 0.0, 0.0]])
    out2, spin2 = rebound(vel, topspin, factors, np.zeros(1), np.array([0.02]))
    np.testing.assert_array_equal(out2, out)
    np.testing.assert_array_equal(spin2, topspin)


def test_bounce_slides_with_little_friction_and_rolls_with_much():
    # sliding: the slip is opposed by μ (1 + e) |v_z| and the spin changes by 3/(2r) of that
    vel, spin = _contact(vx=2.0, vz=-3.0, friction=0.05)
    impulse = 0.05 * 1.9 * 3.0
    np.testing.assert_allclose(vel, [[2.0 - impulse, 0.0, 0.9 * 3.0]])
    np.testing.assert_allclose(spin, [[0.0, 1.5 * impulse / 0.02, 0.0]])
    # rolling: enough friction stops the slip; 2/5 of it goes, the rest becomes topspin
    vel, spin = _contact(vx=2.0, vz=-3.0, friction=0.5)
    np.testing.assert_allclose(vel[0, 0], 0.6 * 2.0)
    assert vel[0, 0] - 0.02 * spin[0, 1] == pytest.approx(0.0, abs=1e-12)  # rolls away
    # a topspinning ball kicks forward and loses spin; backspin brakes it harder
    fast, top = _contact(vx=2.0, vz=-3.0, spin_y=200.0)
    slow, back = _contact(vx=2.0, vz=-3.0, spin_y=-200.0)
    assert fast[0, 0] > 2.0 and 0 < top[0, 1] < 200.0
    assert slow[0, 0] < vel[0, 0] and -200.0 < back[0, 1] < 0
    # the tangential factors act after the friction impulse
    scaled, _ = _contact(vx=2.0, vz=-3.0, friction=0.05, tangential=0.8)
    assert scaled[0, 0] == pytest.approx(0.8 * (2.0 - impulse))


def test_bounce_never_adds_energy():
    rng = np.random.default_rng(0)
    n, r = 2000, 0.02
    vel = rng.normal(0, 4, (n, 3))
    vel[:, 2] = -np.abs(vel[:, 2])
    spin = rng.normal(0, 200, (n, 3))
    factors = rng.uniform(0.5, 1.0, (n, 3))
    out, spin_out = rebound(vel, spin, factors, rng.uniform(0, 1, n), np.full(n, r))

    def energy(v, w):  # per unit mass, thin shell: I = 2/3 m r²
        return 0.5 * (v**2).sum(1) + (r**2 / 3) * (w**2).sum(1)

    assert (energy(out, spin_out) <= energy(vel, spin) + 1e-9).all()
    assert (energy(out, spin_out) < energy(vel, spin)).mean() > 0.99


def test_a_bounce_with_friction_leaves_as_the_model_says():
    phys = BallPhysics(drag=0.0, bounce=(1.0, 1.0, 0.9), friction=0.1, magnus=0.0, table_z=0.5)
    dt = 1e-3
    traj = phys.integrate(np.array([0.0, 0.0, 0.501]), np.array([1.0, 2.0, -2.0]), 50, dt,
                          spin=np.array([0.0, 0.0, 10.0]))
    after = np.diff(traj, axis=0)[10] / dt
    v_contact = np.array([[1.0, 2.0, -(2.0 + 9.8 * 0.0005)]])
    expected, _ = rebound(v_contact, np.array([[0.0, 0.0, 10.0]]), np.array([[1.0, 1.0, 0.9]]),
                          np.array([0.1]), np.array([0.02]))
    np.testing.assert_allclose(after[:2], expected[0, :2], rtol=1e-6)
    assert np.hypot(*after[:2]) < np.hypot(1.0, 2.0)  # friction took some tangential speed


def test_strided_integration_with_spin_matches_step_by_step():
    phys = BallPhysics(drag=0.15, bounce=(1.0, 1.0, 0.9), friction=0.2)
    pos, vel = _launches(20, seed=1)
    spin = np.random.default_rng(2).normal(0, 150, (20, 3))
    ref = phys.integrate(pos, vel, 216, 1 / 180, spin=spin)
    assert not np.allclose(ref, phys.integrate(pos, vel, 216, 1 / 180), atol=0.05)
    np.testing.assert_allclose(phys.integrate(pos, vel, 216, 1 / 180, 8, spin=spin), ref,
                               atol=2e-5)


def test_integrate_flights_gives_each_flight_its_own_physics_and_time_step():
    pos, vel = _launches(3, seed=3)
    spin = np.array([[0, 0, 0], [-200.0, 0, 50], [10.0, 100, 0]])
    physics = [BallPhysics(), BallPhysics(drag=0.1, friction=0.2, table_z=0.1),
               BallPhysics(bounce=(0.7, 0.8, 0.95), magnus=0.004)]
    dt = np.array([1 / 180, 1 / 100, 1 / 240])
    together = integrate_flights(physics, pos, vel, 120, dt, spin)
    for i in range(3):
        alone = physics[i].integrate(pos[i], vel[i], 120, dt[i], spin=spin[i])
        np.testing.assert_allclose(together[i], alone, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="one per flight"):
        integrate_flights(physics[:2], pos, vel, 10, 0.01)
    with pytest.raises(ValueError, match="dt"):
        integrate_flights(physics, pos, vel, 10, np.array([0.01, -0.01, 0.01]))


RANDOMISED = dict(
    physics={"drag": [0.1, 0.2], "bounce": [[0.8, 0.85, 0.7], [0.9, 0.95, 0.9]],
             "table_z": [-0.1, 0.1], "magnus": [0.003, 0.006], "friction": [0.1, 0.3]},
    rate_hz=[90.0, 110.0], duration=[0.5, 0.6], noise_std=[0.001, 0.02], drop_rate=[0.0, 0.2],
    spin=[[-100.0, -50.0, -10.0], [100.0, 50.0, 10.0]], reverse_fraction=0.5,
    pos_mean=[[-0.5, -0.2, 0.25], [0.5, 0.2, 0.35]], pos_std=(0.0, 0.0, 0.0),
    vel_std=[[0.5, 0.5, 0.5], [1.0, 1.5, 1.0]],
)
SCALARS = ("rate_hz", "duration", "noise_std", "drop_rate", "spin", "pos_mean", "vel_std")


def test_randomised_parameters_stay_in_their_ranges_differ_and_are_seeded():
    sim = BallSimulator(**RANDOMISED)
    drawn = sim.draw_parameters(300, seed=5)
    values = {name: np.array([getattr(p, name) for p in drawn.physics])
              for name in RANDOMISED["physics"]}
    values.update({name: getattr(drawn, name) for name in SCALARS})
    for name, (low, high) in [*RANDOMISED["physics"].items(),
                              *((name, RANDOMISED[name]) for name in SCALARS)]:
        v = values[name]
        assert v.shape[0] == 300
        assert (v >= np.array(low)).all() and (v <= np.array(high)).all(), name
        assert (v.std(0) > 0.2 * (np.array(high) - np.array(low)) / np.sqrt(12)).all(), name
    assert 0.4 < drawn.turned.mean() < 0.6
    again, other = sim.draw_parameters(300, seed=5), sim.draw_parameters(300, seed=6)
    assert again.physics == drawn.physics and other.physics != drawn.physics
    np.testing.assert_array_equal(again.spin, drawn.spin)
    assert not np.allclose(other.rate_hz, drawn.rate_hz)
    # the flights are what was drawn
    flights = sim.simulate(300, seed=5)
    for f, rate, duration in zip(flights, drawn.rate_hz, drawn.duration, strict=True):
        assert np.diff(f.times).min() == pytest.approx(1 / rate)
        assert len(f.times) <= round(duration * rate) and f.times[0] == 0.0
    kept = np.array([len(f.times) / round(d * r)
                     for f, d, r in zip(flights, drawn.duration, drawn.rate_hz, strict=True)])
    assert np.corrcoef(kept, drawn.drop_rate)[0, 1] < -0.5
    forward = np.array([f.positions[5, 1] - f.positions[0, 1] for f in flights]) > 0
    np.testing.assert_array_equal(forward, ~drawn.turned)
    starts = np.array([f.positions[0] for f in flights])  # launches in the box (+ noise)
    starts[drawn.turned, :2] *= -1  # turned about (0, 0)
    np.testing.assert_allclose(starts, drawn.pos_mean, atol=0.1)
    for a, b in zip(sim.simulate(20, seed=7), sim.simulate(20, seed=7), strict=True):
        np.testing.assert_array_equal(a.times, b.times)
        np.testing.assert_array_equal(a.positions, b.positions)


def test_drawing_a_range_keeps_the_launches_and_noise_of_a_seed():
    fixed = BallSimulator().simulate(5, seed=1)
    drawn = BallSimulator(physics={"drag": [0.1, 0.2]}).simulate(5, seed=1)
    for a, b in zip(fixed, drawn, strict=True):
        np.testing.assert_array_equal(a.positions[0], b.positions[0])
        assert not np.array_equal(a.positions[-1], b.positions[-1])


def test_spin_is_in_the_flights_frame_and_turned_flights_mirror_the_others():
    still = dict(pos_std=(0, 0, 0), vel_std=(0, 0, 0), noise_std=0.0)
    plain = BallSimulator(**still).simulate(1, seed=0)[0].positions
    top = BallSimulator(**still, spin=(150.0, 0, 0)).simulate(1, seed=0)[0].positions
    left = BallSimulator(**still, spin=(0, 150.0, 0)).simulate(1, seed=0)[0].positions
    assert top[40, 2] < plain[40, 2] - 0.01  # topspin dips
    heading = np.array([-1.4, 4.5]) / np.hypot(-1.4, 4.5)
    assert (left[40, :2] - plain[40, :2]) @ [-heading[1], heading[0]] > 0.01  # curves left
    turned = BallSimulator(**still, spin=(150.0, 40.0, 20.0), reverse_fraction=1.0,
                           reverse_about=(0.5, 2.0)).simulate(1, seed=0)[0].positions
    ahead = BallSimulator(**still, spin=(150.0, 40.0, 20.0)).simulate(1, seed=0)[0].positions
    np.testing.assert_allclose(turned[:, :2], [1.0, 4.0] - ahead[:, :2], atol=1e-9)
    np.testing.assert_allclose(turned[:, 2], ahead[:, 2], atol=1e-9)


@pytest.mark.parametrize("kwargs, match", [
    ({"physics": {"drag": [0.2, 0.1]}}, "low <= high"),
    ({"physics": {"drag": [-0.1, 0.1]}}, "drag"),
    ({"physics": {"bounce": [[1, 1], [1, 1]]}}, "physics.bounce"),
    ({"physics": {"max_bounces": [0, 2]}}, "max_bounces"),
    ({"physics": {"spin": 1.0}}, "no parameter"),
    ({"physics": {"friction": -0.1}}, "friction"),
    ({"physics": {"gravity": [-9.8, 9.8]}}, "gravity must be a finite number >= 0"),
    ({"drop_rate": 1.0}, "drop_rate"),
    ({"rate_hz": [0.0, 100.0]}, "rate_hz"),
    ({"spin": [1.0, 2.0]}, "spin must be 3 numbers"),
    ({"noise_std": "loud"}, "noise_std"),
    ({"reverse_fraction": 2.0}, "reverse_fraction"),
    ({"reverse_about": (0.0,)}, "reverse_about"),
    ({"pos_std": [[-0.1, 0.0, 0.0], [0.1, 0.1, 0.1]]}, "pos_std must be in"),
])
def test_simulator_rejects_bad_ranges(kwargs, match):
    with pytest.raises(ValueError, match=match):
        BallSimulator(**kwargs)


@pytest.mark.parametrize("stride", [1, 8])
def test_integrating_no_flights_or_no_steps_gives_no_positions(stride):
    out = BallPhysics().integrate(np.zeros((0, 3)), np.zeros((0, 3)), 20, 0.01, stride)
    assert out.shape == (0, 20, 3)
    no_steps = BallPhysics().integrate(np.zeros((2, 3)), np.ones((2, 3)), 0, 0.01, stride)
    assert no_steps.shape == (2, 0, 3)


def test_a_simulator_whose_shortest_flight_has_under_two_frames_is_an_error():
    for duration in (0.002, [0.001, 0.5]):
        with pytest.raises(ValueError, match="duration × rate_hz must give a flight at least "
                                             "2 frames"):
            BallSimulator(duration=duration)
