"""The filter's compiled prediction: equal to the numeric path (two implementations), its
Jacobians against central differences in the tangent chart, and the fallback when it
cannot be compiled."""

from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import assert_close, central, random_input, random_state
from deepleng_ctrl.estimation import FilterConfig, NavigationFilter, ekf
from deepleng_ctrl.estimation.compiled import CompiledPrediction
from deepleng_ctrl.model.dynamics import se3_ad
from deepleng_ctrl.model.parameters import ParametricDynamics
from deepleng_ctrl.sim import FilterObserver, NavigationSensors, Plant, SensorConfig, run_streams
from deepleng_ctrl.sim.scenarios import EUROPA_ESTIMATE_ERROR_STD

SEEDS = range(5)


@pytest.fixture(scope="module")
def compiled(vehicle):
    return CompiledPrediction(vehicle)


@pytest.fixture(scope="module")
def parametric(vehicle):
    return ParametricDynamics(vehicle)


def _point(vehicle, seed):
    rng = np.random.default_rng(700 + seed)
    x, u = random_state(vehicle, rng), random_input(vehicle, rng)
    current = rng.normal(scale=0.2, size=3)
    theta = np.array([rng.uniform(-0.5, 0.4), rng.uniform(-0.5, 0.4), rng.uniform(-0.005, 0.005),
                      rng.uniform(-0.01, 0.01)])  # the last: the hull CG shift along x [m]
    return x, u, current, theta


def _tol(jac):
    """1e-6 of each entry, floored at 1e-6 of its column's largest and 1e-9 of the largest."""
    return np.maximum(1e-6 * np.maximum(np.abs(jac), np.abs(jac).max(axis=0, keepdims=True)),
                      1e-9 * np.abs(jac).max())


@pytest.mark.parametrize("seed", SEEDS)
def test_compiled_linearization_is_the_numeric_one(vehicle, compiled, parametric, seed):
    """CasADi AD of the scaled inverse dynamics vs. Pinocchio derivatives + hull terms."""
    x, u, current, theta = _point(vehicle, seed)
    f_n, a_n, _, gc_n, gp_n = parametric.linearize(x, u, current, theta, error=True, inputs=False)
    f_c, a_c, gc_c, gp_c = (np.array(o) for o in compiled.linearize(x, u, current, theta))
    for what, got, ref in (("f", f_c, f_n), ("A", a_c, a_n), ("G_c", gc_c, gc_n), ("G_p", gp_c, gp_n)):
        assert_close(got, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max(), what=what)


@pytest.mark.parametrize("seed", SEEDS)
def test_compiled_jacobians_match_central_differences(vehicle, compiled, seed):
    """Rows 8: of ``A`` (accelerations) through ``integrate`` (tangent chart), ``G_c``, ``G_p``
    against differences of the compiled ``f`` itself; the kinematic rows are ``[-ad(nu), 0; 0, I]``
    (the error form)."""
    x, u, current, theta = _point(vehicle, seed)
    _, a_mat, g_c, g_p = (np.array(o) for o in compiled.linearize(x, u, current, theta))

    def acc(x_, c_=current, th_=theta):
        return np.array(compiled.linearize(x_, u, c_, th_)[0][8:])

    checks = {"A (accelerations)": (a_mat[8:], central(lambda e: acc(vehicle.integrate(x, e)), 16, 1e-4)),
              "G_c (current)": (g_c[8:], central(lambda e: acc(x, c_=current + e), 3, 1e-4)),
              "G_p (parameters)": (g_p[8:], central(lambda e: acc(x, th_=theta + e), 4, 1e-4))}
    for what, (exact, fd) in checks.items():
        assert_close(exact, fd, rtol=0.0, atol=_tol(fd), what=what)
    top = np.zeros((8, 16))
    top[:, 8:] = np.eye(8)
    top[:6, :6] = -se3_ad(x[9:15])
    assert_close(a_mat[:8], top, rtol=0.0, atol=1e-14, what="A (kinematics)")
    assert not g_c[:8].any() and not g_p[:8].any()


@pytest.mark.parametrize("seed, n", [(0, 23), (1, 26), (2, 26)])
def test_compiled_step_is_the_numeric_step(vehicle, parametric, seed, n):
    """Taylor mean step, ``Phi`` and ``Phi P Phi' + Q_d``: compiled vs. the filter's numpy path
    (a non-symmetric ``P``, so that a transposed read would show)."""
    x, u, current, theta = _point(vehicle, seed)
    dt = 0.05
    rng = np.random.default_rng(seed)
    qc = rng.uniform(0.0, 1e-3, n)
    p_mat = rng.normal(size=(n, n))
    f_c, x_c, phi_c, pn_c = (np.array(o) for o in CompiledPrediction(vehicle, n).step(x, u, current, theta, dt,
                                                                                      qc, p_mat))
    f_n, a_n, _, gc_n, gp_n = parametric.linearize(x, u, current, theta, error=True, inputs=False)
    filt = NavigationFilter(vehicle, x, np.full(16, 0.1), config=FilterConfig(linearization="numeric"))
    x_n = filt._taylor2(f_n, a_n, dt)
    phi_n, qd_n = ekf.transition(a_n, gc_n, gp_n, dt, qc)
    assert_close(f_c, f_n, rtol=1e-9, atol=1e-12, what="f")
    assert_close(x_c, x_n, rtol=1e-10, atol=1e-12, what="x_next")
    assert_close(phi_c, phi_n, rtol=1e-9, atol=1e-12, what="Phi")
    assert_close(pn_c, phi_n @ p_mat @ phi_n.T + qd_n, rtol=1e-9, atol=1e-12, what="Phi P Phi' + Q_d")
    # the transition against its definition with the full F (n x n)
    fm = np.zeros((n, n))
    fm[:16, :16], fm[:16, 16:19], fm[:16, 19:23] = a_n, gc_n, gp_n
    phi_def = np.eye(n) + fm * dt + 0.5 * (fm * dt) @ (fm * dt)
    assert_close(phi_n, phi_def, rtol=1e-12, atol=1e-14, what="Phi (definition)")
    assert_close(qd_n, 0.5 * dt * (phi_def @ np.diag(qc) @ phi_def.T + np.diag(qc)), rtol=1e-12, atol=1e-18,
                 what="Q_d (definition)")


def _navigation_run(vehicle, mode: str, seed: int = 3, duration: float = 3.0):
    """A short run of the filter on the navigation sensors (constant input, a current): the
    filter after it."""
    rng = np.random.default_rng(seed)
    std0 = np.array(EUROPA_ESTIMATE_ERROR_STD)
    x0 = vehicle.make_state(position=(0.0, 0.0, -20.0), linear_velocity=(0.8, 0.0, 0.0))
    filt = NavigationFilter(vehicle, vehicle.integrate(x0, std0 * rng.standard_normal(16)), std0, gyro_bias=True,
                            config=FilterConfig(linearization=mode))
    h, dt = 0.002, 0.05
    obs = FilterObserver(filt, NavigationSensors(SensorConfig(), run_streams(seed), h))
    obs.start(x0)
    truth = vehicle.modified(added_mass_scale=1.2, damping_scale=0.8)
    plant, current = Plant(truth, x0, h), np.array([0.05, -0.08, 0.0])
    u = np.array([40.0, 0.2, -0.1])
    for i in range(int(round(duration / dt)) + 1):
        obs.estimate(i * dt, plant.state(), u)
        obs.advance(plant, u, current, int(round(dt / h)))
    return filt


def test_filter_paths_agree_on_a_run(vehicle):
    """The whole filter (predictions, updates, USBL clones) with either path: the same
    estimate and covariance to rounding."""
    a, b = _navigation_run(vehicle, "compiled"), _navigation_run(vehicle, "numeric")
    assert a.linearization == "compiled" and b.linearization == "numeric"
    assert a.counters == b.counters and a.counters["updates"] > 100
    assert_close(a.x, b.x, rtol=1e-9, atol=1e-10, what="x")
    assert_close(a.current, b.current, rtol=0.0, atol=1e-10, what="current")
    assert_close(a.theta, b.theta, rtol=0.0, atol=1e-10, what="theta")
    assert a.P.shape == b.P.shape
    assert_close(a.P, b.P, rtol=1e-7, atol=1e-12 * np.abs(b.P).max(), what="P")


def test_no_compiler_falls_back_or_raises(vehicle, monkeypatch):
    def fail(_vehicle, _n):
        raise RuntimeError("compile_function: no C compiler (cc/gcc) found; set CC")

    monkeypatch.setattr(ekf, "CompiledPrediction", fail)
    x0 = vehicle.make_state()
    with pytest.warns(RuntimeWarning, match="no C compiler"):
        filt = NavigationFilter(vehicle, x0, np.full(16, 0.1))
    assert filt.linearization == "numeric"
    filt.predict(0.05, np.zeros(3))
    assert math.isfinite(filt.P.sum())
    with pytest.raises(RuntimeError, match="linearization='numeric'"):
        NavigationFilter(vehicle, x0, np.full(16, 0.1), config=FilterConfig(linearization="compiled"))


def test_bad_linearization_option_is_a_value_error():
    with pytest.raises(ValueError, match="linearization"):
        FilterConfig(linearization="fast")


def test_attitude_residual_is_log3_of_the_rotations():
    """The float-arithmetic quaternion log vs. ``pin.log3(R_hat' R_z)`` (two implementations),
    including angles near 0 and near pi, non-unit quaternions and sign flips; a zero
    quaternion is refused."""
    import pinocchio as pin

    rng = np.random.default_rng(11)

    def rot(q):
        q = q / np.linalg.norm(q)
        return pin.Quaternion(q[3], q[0], q[1], q[2]).toRotationMatrix()

    cases = []
    for _ in range(200):
        qh = rng.normal(size=4)
        qh /= np.linalg.norm(qh)
        axis = rng.normal(size=3)
        angle = rng.choice([1e-12, 1e-7, 1e-3, 0.5, 3.0, math.pi - 1e-6]) * rng.uniform(0.5, 1.0)
        dq = np.concatenate([math.sin(angle / 2) * axis / np.linalg.norm(axis), [math.cos(angle / 2)]])
        qz = np.array([*(qh[3] * dq[:3] + dq[3] * qh[:3] + np.cross(qh[:3], dq[:3])), qh[3] * dq[3] - qh[:3] @ dq[:3]])
        cases.append((qh, qz * rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 2.0)))
    for qh, qz in cases:
        got = ekf._attitude_residual(qh, qz)
        ref = pin.log3(rot(qh).T @ rot(qz))
        if np.linalg.norm(ref) < math.pi - 1e-3:  # at pi the axis' sign is arbitrary
            assert_close(got, ref, rtol=1e-9, atol=1e-12, what="attitude residual")
        assert abs(np.linalg.norm(got) - np.linalg.norm(ref)) < 1e-9
    assert ekf._attitude_residual(np.array([0.0, 0.0, 0.0, 1.0]), np.zeros(4)) is None


def test_zero_quaternion_reading_is_rejected_and_counted(vehicle):
    from deepleng_ctrl.sim import Measurement

    filt = NavigationFilter(vehicle, vehicle.make_state(), np.full(16, 0.1))
    p0 = filt.P.copy()
    assert not filt.update(Measurement("ahrs", 0.0, np.zeros(4), np.full(3, 0.0035)))
    assert filt.counters["rejected"] == 1 and filt.counters["updates"] == 0
    assert np.array_equal(filt.P, p0)


def test_full_statistic_bounds_every_marginal_one():
    """The premise of the batch gate's shortcut: ``r' S^-1 r >= r_i' S_ii^-1 r_i`` for every
    diagonal block of a positive-definite ``S``."""
    rng = np.random.default_rng(5)
    for _ in range(50):
        sizes = (3, 3, 4)
        m = sum(sizes)
        a = rng.normal(size=(m, m))
        s = a @ a.T + 1e-3 * np.eye(m)
        r = rng.normal(size=m) * rng.uniform(0.1, 10.0)
        full = r @ np.linalg.solve(s, r)
        start = 0
        for k in sizes:
            blk = slice(start, start + k)
            assert r[blk] @ np.linalg.solve(s[blk, blk], r[blk]) <= full * (1 + 1e-12)
            start += k


def test_batch_gates_each_reading_on_its_own(vehicle):
    """An outlier among a batch's readings is gated alone (marginal gate); the others are used;
    a batch of consistent readings is used whole (the shortcut)."""
    from deepleng_ctrl.sim import Measurement

    x0 = vehicle.make_state(linear_velocity=(0.8, 0.0, 0.0))
    filt = NavigationFilter(vehicle, x0, np.full(16, 0.01), gyro_bias=True)

    def batch(gyro_offset):
        return [Measurement("ahrs", 0.0, x0[3:7].copy(), np.full(3, 0.0035)),
                Measurement("gyro", 0.0, x0[12:15] + gyro_offset, np.full(3, 0.0012)),
                Measurement("encoders", 0.0, x0[[7, 8, 15, 16]].copy(), np.array([5e-4, 5e-4, 5e-3, 5e-3]))]

    assert filt.update_batch(batch(0.0)) == 3
    assert filt.counters["updates"] == 3 and filt.counters["gated"] == 0
    assert filt.update_batch(batch(np.array([0.5, 0.0, 0.0]))) == 2  # 0.5 rad/s: hundreds of sigma
    assert filt.counters["gated"] == 1 and filt.counters["updates"] == 5
