"""The thruster joints' stops and rate clamps within a step (``clamped_joint_motion``) and
their users: the plant, the filter's prediction and the adaptive roll-outs must move the
joints alike whatever their step."""

from __future__ import annotations

import numpy as np
import pytest

from deepleng_ctrl.model.dynamics import clamped_joint_motion, enforce_joint_limits, joint_stops
from deepleng_ctrl.sim.plant import Plant

LO, HI, RATE = -0.5236, 0.5236, 1.43


def _fine_clamped(angle, rate, accel, h, n):
    """Reference: ``n`` steps of exact constant-acceleration motion, each followed by
    :func:`enforce_joint_limits` (converges to the continuous clamp as ``n`` grows)."""
    q, v = np.zeros(9), np.zeros(8)
    q[7], v[6] = angle, rate
    stops = ([LO, LO], [HI, HI], [RATE, RATE])
    enforce_joint_limits(q, v, *stops)
    dt = h / n
    for _ in range(n):
        q[7] += v[6] * dt + 0.5 * accel * dt * dt
        v[6] += accel * dt
        enforce_joint_limits(q, v, *stops)
    return q[7], v[6]


def _cases(n, seed):
    rng = np.random.default_rng(seed)
    return zip(rng.uniform(-0.6, 0.6, n), rng.uniform(-1.7, 1.7, n),
               rng.uniform(-200.0, 200.0, n) * rng.integers(0, 2, n), rng.uniform(1e-3, 0.3, n))


def test_exact_motion_agrees_with_a_fine_clamped_integration():
    """Two implementations: the piecewise-exact phases against 20,000 clamped sub-steps
    (whose error is O(accel dt^2 / 2) a sub-step, here <= 2.2e-8 rad each)."""
    worst = 0.0
    for angle, rate, accel, h in _cases(40, 7):
        a_ex, w_ex, _, _ = clamped_joint_motion(angle, rate, accel, h, LO, HI, RATE)
        a_fn, w_fn = _fine_clamped(angle, rate, accel, h, 20000)
        worst = max(worst, abs(a_ex - a_fn))
        assert a_ex == pytest.approx(a_fn, abs=1e-3) and w_ex == pytest.approx(w_fn, abs=1e-2)
    assert worst > 0.0


def test_exact_motion_does_not_depend_on_how_the_step_is_cut():
    """Over ``h`` at once or as three pieces with the same acceleration: the same end state
    (a clamp applied at the end of each piece instead gives a different angle per cut)."""
    moved = 0
    for angle, rate, accel, h in _cases(200, 8):
        once = clamped_joint_motion(angle, rate, accel, h, LO, HI, RATE)
        ang, w = angle, rate
        for piece in (0.2 * h, 0.5 * h, 0.3 * h):
            ang, w, _, _ = clamped_joint_motion(ang, w, accel, piece, LO, HI, RATE)
        assert once[0] == pytest.approx(ang, abs=1e-12) and once[1] == pytest.approx(w, abs=1e-9)
        assert LO <= once[0] <= HI and abs(once[1]) <= RATE
        moved += once[3] or once[2]
    assert moved > 50  # the limits were exercised


def test_free_motion_is_the_parabola_and_held_motion_the_clamp():
    ang, w, on_stop, clamped = clamped_joint_motion(0.1, 0.2, 3.0, 0.1, LO, HI, RATE)
    assert (ang, w) == pytest.approx((0.1 + 0.02 + 0.015, 0.5), abs=1e-15) and not (on_stop or clamped)
    # from rest with 100 rad/s^2: free until 1.43 rad/s (14.3 ms), then 1.43 rad/s exactly
    ang, w, on_stop, clamped = clamped_joint_motion(0.0, 0.0, 100.0, 0.1, LO, HI, RATE)
    t_c = RATE / 100.0
    assert ang == pytest.approx(0.5 * 100.0 * t_c ** 2 + RATE * (0.1 - t_c), abs=1e-14) and w == RATE and clamped
    # long enough to reach the stop: it stays there with zero rate while pushed
    assert clamped_joint_motion(0.0, 0.0, 100.0, 1.0, LO, HI, RATE) == (HI, 0.0, True, False)
    # on the stop, pulled back: leaves it as a free parabola
    ang, w, _, _ = clamped_joint_motion(HI, 0.0, -10.0, 0.1, LO, HI, RATE)
    assert (ang, w) == pytest.approx((HI - 0.05, -1.0), abs=1e-14)
    # a start outside the limits is put inside first (as enforce_joint_limits does)
    assert clamped_joint_motion(0.7, 2.0, 0.0, 0.0, LO, HI, RATE)[:2] == (HI, 0.0)
    assert clamped_joint_motion(0.0, -3.0, 0.0, 0.1, LO, HI, RATE)[:2] == pytest.approx((-0.143, -RATE), abs=1e-15)


def _plant_run(vehicle, fine_step, torque, duration=0.6):
    plant = Plant(vehicle, vehicle.neutral_state(), fine_step)
    u = np.array([0.0, torque, -torque])
    out = []
    for _ in range(int(round(duration / 0.05))):
        plant.advance(u, None, int(round(0.05 / fine_step)))
        out.append(plant.state())
    return np.array(out), plant


def test_the_plants_joints_do_not_depend_on_its_fine_step(vehicle):
    """2.4 N m on each joint (185 rad/s^2 against the 0.013 kg m^2 joint inertia): at the
    2 ms and the 0.5 ms fine step the joints reach the clamp, cross at 1.43 rad/s and stop
    alike; with the clamp only at the end of each fine step the 2 ms plant ran 13 % faster."""
    coarse, plant = _plant_run(vehicle, 2e-3, 2.4)
    fine, _ = _plant_run(vehicle, 5e-4, 2.4)
    lim = vehicle.limits
    np.testing.assert_allclose(coarse[:, 7:9], fine[:, 7:9], atol=2e-4)
    np.testing.assert_allclose(coarse[:, 15:17], fine[:, 15:17], atol=2e-3)
    # 0.1 s in: clamped, moving at the clamp's rate (within the first period's free part)
    assert coarse[1, 15] == lim.rate[0] and coarse[1, 16] == -lim.rate[1]
    assert coarse[2, 7] - coarse[1, 7] == pytest.approx(0.05 * lim.rate[0], abs=1e-9)
    assert coarse[-1, 7] == lim.angle_upper[0] and coarse[-1, 8] == lim.angle_lower[1]
    assert plant.stop_steps > 0 and plant.clamp_steps > 0


def test_the_filters_prediction_moves_the_joints_as_the_plant(vehicle):
    """One 0.05 s prediction under 2.4 N m from a joint already at its clamp: the filter's
    joint angles are the plant's (the clamp at the end of the step put them 0.23 rad ahead)."""
    from deepleng_ctrl.estimation import NavigationFilter

    x0 = vehicle.neutral_state()
    x0[15], x0[16] = vehicle.limits.rate[0], -vehicle.limits.rate[1]
    plant = Plant(vehicle, x0, 2e-3)
    u = np.array([0.0, 2.4, -2.4])
    plant.advance(u, None, 25)
    filt = NavigationFilter(vehicle, x0, np.full(16, 1e-3))
    filt.predict(0.05, u)
    np.testing.assert_allclose(filt.x[7:9], plant.q[7:9], atol=1e-6)
    np.testing.assert_allclose(filt.x[15:17], plant.v[6:8], atol=1e-9)
    assert abs(filt.x[7] - 0.05 * vehicle.limits.rate[0]) < 1e-6
    assert joint_stops(vehicle.limits)[2] == vehicle.limits.rate.tolist()


def test_a_non_finite_joint_state_stays_non_finite():
    """NaN in, NaN out (the plant's finiteness check then ends the run): never a silent
    number from a clamp."""
    for args in ((np.nan, 0.0, 1.0), (0.0, np.nan, 1.0), (0.0, 0.0, np.nan)):
        ang, w, _, _ = clamped_joint_motion(*args, 0.05, LO, HI, RATE)
        assert not (np.isfinite(ang) and np.isfinite(w))


def test_a_step_inside_the_limits_keeps_the_integrators_values():
    """No limit touched: the step's own (higher-order) values stay, bit for bit; a step whose
    ends are inside but whose parabola turns beyond a stop is caught by its turning point."""
    from deepleng_ctrl.model.dynamics import integrate_joint_limits

    stops = ([LO, LO], [HI, HI], [RATE, RATE])
    q0, v0 = np.zeros(9), np.zeros(8)
    q0[7], v0[6], q0[8], v0[7] = 0.1, 0.5, -0.2, -0.3
    q1, v1 = q0.copy(), v0.copy()
    q1[7], v1[6], q1[8], v1[7] = 0.1012345, 0.7, -0.2006789, -0.31
    before = (q1.copy(), v1.copy())
    assert integrate_joint_limits(q0, v0, q1, v1, 0.002, *stops) == (False, False)
    assert np.array_equal(q1, before[0]) and np.array_equal(v1, before[1])
    # towards the upper stop at +1 rad/s, turned round by -100 rad/s^2 over 20 ms: both ends
    # at the start angle, the apex 5 mm beyond it; from 10 mm below the stop it stays inside
    # (untouched), from 3 mm below it hits the stop, loses its rate and ends 13 mm below
    for gap, touches in ((0.01, False), (0.003, True)):
        q0[7], v0[6] = HI - gap, 1.0
        q1[7], v1[6] = HI - gap, -1.0
        integrate_joint_limits(q0, v0, q1, v1, 0.02, *stops)
        if touches:
            exact = clamped_joint_motion(HI - gap, 1.0, -100.0, 0.02, LO, HI, RATE)
            assert (q1[7], v1[6]) == pytest.approx(exact[:2], abs=1e-12)
            assert q1[7] < HI - gap - 0.005
        else:
            assert (q1[7], v1[6]) == (HI - gap, -1.0)
