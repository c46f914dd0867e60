"""TVLQR: discretization against the integrated plant, Riccati against scipy's DARE, the
final-trim DARE diagnostics, and the controller law."""

import numpy as np
import pytest
import scipy.linalg as sla

from deepleng_ctrl.trajectory import Trajectory
from deepleng_ctrl.control.tvlqr import MAX_COST_RATIO, TVLQR, OpenLoop, bryson, dlqr, linearize_along


def _rk4(v, x, u, h):
    k1 = v.dynamics(x, u)
    k2 = v.dynamics(v.integrate(x, 0.5 * h * k1), u)
    k3 = v.dynamics(v.integrate(x, 0.5 * h * k2), u)
    k4 = v.dynamics(v.integrate(x, h * k3), u)
    return v.integrate(x, h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4))


def _cruise(v, thrust=30.0, duration=10.0, yaw=0.3):
    """A straight level cruise trim: thrust = drag, thruster centred, constant body velocity
    (astern for ``thrust < 0``)."""
    from scipy.optimize import brentq

    surge = brentq(lambda s: v.dynamics(v.make_state(linear_velocity=(s, 0, 0)), np.array([thrust, 0, 0]))[8],
                   *((0.0, 5.0) if thrust > 0 else (-5.0, 0.0)), xtol=1e-14)
    quat = np.array([0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)])
    x0 = v.make_state(position=(1.0, -2.0, -3.0), quaternion=quat, linear_velocity=(surge, 0, 0))
    acc = v.dynamics(x0, np.array([thrust, 0, 0]))[8:]
    assert np.abs(acc).max() < 1e-9, acc
    x1 = x0.copy()
    x1[:3] += duration * surge * np.array([np.cos(yaw), np.sin(yaw), 0.0])
    return Trajectory([0.0, duration], [x0, x1], [[thrust, 0, 0]] * 2, metadata={"maneuver": "cruise"})


def _smooth_reference(v, duration=6.0, h=0.002):
    """An exact solution: thrust ramp, thruster angles servoed along sines by a joint PD
    (the recorded u is the input that produced x)."""
    x = v.make_state(linear_velocity=(0.3, 0, 0))
    ts, xs, us = [], [], []
    for i in range(round(duration / h) + 1):
        t = i * h
        u = np.array([20.0 + 20.0 * min(t / 2.0, 1.0),
                      5.0 * (0.1 * np.sin(0.6 * t) - x[7]) - x[15],
                      5.0 * (0.15 * np.sin(0.8 * t) - x[8]) - x[16]])
        if i % 5 == 0:
            ts.append(t)
            xs.append(x.copy())
            us.append(u)
        x = _rk4(v, x, u, h)
    return Trajectory(ts, xs, us, metadata={"maneuver": "smooth"})


def test_bryson_defaults_and_errors():
    q, r = bryson([0.5] * 16, [10.0, 2.0, 4.0])
    assert np.allclose(np.diag(q), 4.0) and np.allclose(np.diag(r), [0.01, 0.25, 0.0625])
    q, _ = bryson(np.r_[np.inf, np.ones(15)], [1.0, 1.0, 1.0])
    assert q[0, 0] == 0.0 and q[1, 1] == 1.0
    with pytest.raises(ValueError, match="max_error"):
        bryson(np.ones(15), [1, 1, 1])
    with pytest.raises(ValueError, match="max_input"):
        bryson(np.ones(16), [1, 0, 1])


def test_zoh_discretization_matches_rk4_plant_on_trim(vehicle):
    """On a trim the error dynamics are LTI: A_d, B_d must equal the finite-difference Jacobian
    of the RK4-integrated plant over dt, perturbed through integrate() and measured through
    difference()."""
    v, dt = vehicle, 0.05
    traj = _cruise(v)
    lin = linearize_along(v, traj, dt)
    k = 7
    x_ref, u_ref = lin.x[k], lin.u[k]
    assert np.allclose(u_ref, [30.0, 0, 0])

    def flow(x, u):
        for _ in range(25):
            x = _rk4(v, x, u, dt / 25)
        return x

    x_next = flow(x_ref, u_ref)
    assert np.allclose(v.difference(lin.x[k + 1], x_next), 0.0, atol=1e-9)  # the trim is exact
    eps = 1e-6  # small: the exact |x| x of the quadratic damping has no 2nd derivative at 0
    a_fd = np.empty((16, 16))
    for j in range(16):
        d = np.zeros(16)
        d[j] = eps
        plus = v.difference(x_next, flow(v.integrate(x_ref, d), u_ref))
        minus = v.difference(x_next, flow(v.integrate(x_ref, -d), u_ref))
        a_fd[:, j] = (plus - minus) / (2 * eps)
    b_fd = np.empty((16, 3))
    for j, e in enumerate([1e-3, 1e-5, 1e-5]):
        du = np.zeros(3)
        du[j] = e
        b_fd[:, j] = (v.difference(x_next, flow(x_ref, u_ref + du))
                      - v.difference(x_next, flow(x_ref, u_ref - du))) / (2 * e)
    err_a = np.abs(a_fd - lin.A[k]).max() / np.abs(lin.A[k]).max()
    err_b = np.abs(b_fd - lin.B[k]).max() / np.abs(lin.B[k]).max()
    assert err_a < 1e-6, (err_a, np.unravel_index(np.argmax(np.abs(a_fd - lin.A[k])), (16, 16)))
    assert err_b < 1e-6, (err_b, np.unravel_index(np.argmax(np.abs(b_fd - lin.B[k])), (16, 3)))


def test_zoh_discretization_along_time_varying_reference(vehicle):
    """Along a time-varying exact solution the ZOH model (A frozen at t_k) is first-order
    accurate in dt: the finite-difference propagation over dt matches within a few % of
    ||A_d - I|| (the variation of A over one period)."""
    v, dt = vehicle, 0.05
    traj = _smooth_reference(v)
    lin = linearize_along(v, traj, dt)
    k = 40  # t = 2 s
    x_ref, u_ff = lin.x[k], lin.u[k]

    def flow(x, u):
        for _ in range(25):
            x = _rk4(v, x, u, dt / 25)
        return x

    x_next = flow(x_ref, u_ff)
    # the held feedforward reproduces the reference over one period to O(dt^3 |u''|)
    assert np.linalg.norm(v.difference(lin.x[k + 1], x_next)[:6]) < 1e-5
    eps = 1e-6
    a_fd = np.empty((16, 16))
    for j in range(16):
        d = np.zeros(16)
        d[j] = eps
        a_fd[:, j] = (v.difference(x_next, flow(v.integrate(x_ref, d), u_ff))
                      - v.difference(x_next, flow(v.integrate(x_ref, -d), u_ff))) / (2 * eps)
    step = np.abs(lin.A[k] - np.eye(16)).max()
    assert np.abs(a_fd - lin.A[k]).max() < 0.05 * step
    # and a sign error anywhere (here: transposed transport block) would be far larger
    assert np.abs(a_fd - lin.A[k].T).max() > 0.05 * step


def test_tvlqr_converges_to_dare_on_trim(vehicle):
    """LTI trim: started from S_N = Q the backward recursion converges to scipy's DARE."""
    v, dt = vehicle, 0.05
    traj = _cruise(v, duration=30.0)
    q, r = bryson()
    ctrl = TVLQR(v, traj, dt, q, r, terminal_cost=q)
    a, b = ctrl.lin.A[0], ctrl.lin.B[0]
    s_ref = sla.solve_discrete_are(a, b, q, r)
    k_ref = np.linalg.solve(r + b.T @ s_ref @ b, b.T @ s_ref @ a)
    assert ctrl.terminal["status"] == "stabilizing"
    assert np.allclose(ctrl.S_inf, s_ref, rtol=1e-8, atol=1e-8 * np.abs(s_ref).max())
    n = ctrl.lin.final
    assert np.abs(ctrl.K[n - 1] - k_ref).max() > 1e-3 * np.abs(k_ref).max()  # starts away from it ...
    assert np.abs(ctrl.K[0] - k_ref).max() < 1e-6 * np.abs(k_ref).max()  # ... and converges
    assert np.abs(ctrl.S[0] - s_ref).max() < 1e-6 * np.abs(s_ref).max()
    assert np.max(np.abs(np.linalg.eigvals(a - b @ ctrl.K[0]))) < 1.0
    # with the DARE as terminal cost the recursion sits at its fixed point
    ctrl2 = TVLQR(v, traj, dt, q, r, lin=ctrl.lin)
    assert np.abs(ctrl2.K[0] - k_ref).max() < 1e-8 * np.abs(k_ref).max()


def test_rest_trim_dare_is_reported_and_discounted(vehicle):
    """At rest without thrust the lateral/vertical position is uncontrollable (discrete
    eigenvalue 1): the plain DARE is not stabilizing; dlqr says so and discounts."""
    v, dt = vehicle, 0.05
    x0 = v.neutral_state()
    traj = Trajectory([0.0, 2.0], [x0, x0], np.zeros((2, 3)))
    lin = linearize_along(v, traj, dt)
    q, r = bryson()
    s, _, info = dlqr(lin.A[-1], lin.B[-1], q, r)
    assert info["status"] == "discounted" and info["gamma"] < 1.0
    assert info["spectral_radius"] < 1.0
    assert info["spectral_radius_undiscounted"] >= 1.0 - 1e-9
    und = info["undiscounted"]
    assert "error" in und or und["spectral_radius"] >= 1.0 - 1e-9 or und["residual"] > 1e-6
    assert np.all(np.isfinite(s)) and np.allclose(s, s.T)
    ctrl = TVLQR(v, traj, dt, q, r, lin=lin)
    assert ctrl.terminal["status"] == "discounted"
    assert np.all(np.isfinite(ctrl.K))


def test_ill_conditioned_trim_is_discounted(vehicle):
    """Going astern at 0.94 m/s (40 N) the hull is slowly unstable (the fins lead) with
    almost no authority on that mode: the plain DARE is stabilizing but its S is ~1e8 x Q,
    gains that would swamp the recursion.  dlqr treats it like a non-stabilizing trim and
    discounts, and the discounted S is scipy's DARE of the scaled system."""
    v, dt = vehicle, 0.05
    traj = _cruise(v, thrust=-40.0)
    lin = linearize_along(v, traj, dt)
    a, b = lin.A[-1], lin.B[-1]
    q, r = bryson()
    plain = sla.solve_discrete_are(a, b, q, r)
    k_plain = np.linalg.solve(r + b.T @ plain @ b, b.T @ plain @ a)
    assert np.max(np.abs(np.linalg.eigvals(a - b @ k_plain))) < 1.0  # stabilizing ...
    assert np.abs(plain).max() > MAX_COST_RATIO * np.abs(q).max()  # ... but ill-conditioned
    s, k, info = dlqr(a, b, q, r)
    assert info["status"] == "discounted" and info["reason"] == "ill-conditioned" and info["gamma"] < 1.0
    assert info["undiscounted"]["cost_ratio"] > MAX_COST_RATIO and info["undiscounted"]["spectral_radius"] < 1.0
    assert info["cost_ratio"] <= MAX_COST_RATIO and "ill_conditioned" not in info
    g = np.sqrt(info["gamma"])
    s_ref = sla.solve_discrete_are(g * a, g * b, q, r)
    assert np.allclose(s, s_ref, rtol=1e-8, atol=1e-8 * np.abs(s_ref).max())
    assert np.abs(k).max() < 0.5 * np.abs(k_plain).max()
    # without the bound: the plain solution, as before
    s_inf, _, info_inf = dlqr(a, b, q, r, max_cost_ratio=np.inf)
    assert info_inf["status"] == "stabilizing"
    assert np.allclose(s_inf, plain, rtol=1e-6, atol=1e-6 * np.abs(plain).max())
    # nothing within a bound that small: the first usable solution, flagged
    _, _, info_tiny = dlqr(a, b, q, r, max_cost_ratio=1e-3)
    assert info_tiny["ill_conditioned"] and info_tiny["gamma"] == 1.0
    ctrl = TVLQR(v, traj, dt, q, r, lin=lin)
    assert ctrl.terminal["reason"] == "ill-conditioned" and np.all(np.isfinite(ctrl.K))
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="max_cost_ratio"):
            dlqr(a, b, q, r, max_cost_ratio=bad)


def test_well_posed_trim_is_not_discounted(vehicle):
    """Going astern slower (20 N, 0.54 m/s) the same hull is well controlled: the plain DARE."""
    lin = linearize_along(vehicle, _cruise(vehicle, thrust=-20.0), 0.05)
    q, r = bryson()
    s, _, info = dlqr(lin.A[-1], lin.B[-1], q, r)
    assert info["status"] == "stabilizing" and info["cost_ratio"] < 1e-2 * MAX_COST_RATIO
    assert np.allclose(s, sla.solve_discrete_are(lin.A[-1], lin.B[-1], q, r), rtol=1e-8, atol=1e-6)


def test_controller_law_and_protocol(vehicle):
    v, dt = vehicle, 0.05
    traj = _smooth_reference(v, duration=3.0)
    ctrl = TVLQR(v, traj, dt)
    assert ctrl.name == "tvlqr" and ctrl.dt == dt
    assert ctrl.K.shape == (ctrl.lin.n_knots, 3, 16) and ctrl.S.shape == (ctrl.lin.n_knots, 16, 16)
    k = 20
    t = ctrl.lin.times[k]
    assert np.allclose(ctrl(t, ctrl.lin.x[k]), ctrl.lin.u[k])  # on the reference: feedforward
    assert ctrl.info["k"] == k and ctrl.info["phase"] == "track"
    # a surge error behind the reference (x_ref ahead) must raise the thrust
    behind = v.integrate(ctrl.lin.x[k], np.r_[-0.2, np.zeros(15)])
    assert ctrl(t, behind)[0] > ctrl.lin.u[k][0] + 1.0
    d = np.zeros(16)
    d[13] = 0.1  # a thruster-pitch error: the joint torque pushes it back
    assert ctrl(t, v.integrate(ctrl.lin.x[k], d))[2] < ctrl.lin.u[k][2]
    # after the end: K_inf about the trim continuation
    t_late = traj.tf + 1.0
    x_late = traj.state(t_late)
    assert np.allclose(ctrl(t_late, x_late), traj.u[-1], atol=1e-9)
    assert ctrl.info["phase"] == "hold"
    assert np.array_equal(ctrl.K[-1], ctrl.K_inf)
    ctrl.reset()
    assert ctrl.info == {}
    ol = OpenLoop(traj, dt)
    assert np.allclose(ol(1.234, None), traj.input(1.234)) and ol.name == "open_loop"


def test_linearize_along_validates(vehicle):
    traj = _cruise(vehicle)
    with pytest.raises(ValueError, match="dt"):
        linearize_along(vehicle, traj, -0.1)
    with pytest.raises(ValueError, match="extra_steps"):
        linearize_along(vehicle, traj, 0.05, extra_steps=-1)
    lin = linearize_along(vehicle, traj, 0.05, extra_steps=20)
    assert lin.n_knots == lin.final + 21 and lin.final == 200
    assert np.allclose(lin.A[lin.final + 5], lin.A[lin.final], atol=1e-10)  # trim continuation
    with pytest.raises(ValueError, match="lin.dt"):
        TVLQR(vehicle, traj, 0.1, lin=lin)
    with pytest.raises(ValueError, match="terminal_cost"):
        TVLQR(vehicle, traj, 0.05, lin=lin, terminal_cost=-np.eye(16))


def test_vectorized_sampling_matches_trajectory(vehicle):
    from deepleng_ctrl.control.tvlqr import _inputs_at, _states_at

    traj = _smooth_reference(vehicle, duration=2.0)
    times = np.r_[-0.5, np.linspace(0.0, 2.0, 37), 2.0, 2.3, 3.1]
    xs, us = traj.sample(times)
    assert np.allclose(_states_at(traj, times), xs, rtol=0, atol=1e-12)
    assert np.allclose(_inputs_at(traj, times), us, rtol=0, atol=1e-12)


def test_expm_batched_matches_scipy():
    from deepleng_ctrl.control.tvlqr import expm_batched

    rng = np.random.default_rng(3)
    m = rng.normal(size=(20, 19, 19)) * np.linspace(0.01, 3.0, 20)[:, None, None]
    m[:, 16:] = 0.0  # the ZOH block structure [[A, B], [0, 0]]
    ref = np.array([sla.expm(mi) for mi in m])
    out = expm_batched(m)
    assert np.abs(out - ref).max() < 1e-11 * np.abs(ref).max()
    assert np.allclose(expm_batched(np.zeros((2, 4, 4))), np.eye(4))
    with pytest.raises(ValueError, match="non-finite"):
        expm_batched(np.full((1, 2, 2), np.nan))


def test_a_current_that_is_not_the_linearizations_is_refused(vehicle):
    """Gains reported for one plant but computed for another: a ``current`` other than the
    one ``lin`` was linearized with is refused; ``lin`` alone reports its own current."""
    from deepleng_ctrl.control.qp_tracker import QPTracker

    traj = _cruise(vehicle, duration=2.0)
    c = np.array([0.1, -0.05, 0.0])
    still = linearize_along(vehicle, traj, 0.05, extra_steps=20)
    moving = linearize_along(vehicle, traj, 0.05, extra_steps=20, current=c)
    with pytest.raises(ValueError, match="differs from the one lin was linearized with"):
        TVLQR(vehicle, traj, 0.05, current=c, lin=still)
    with pytest.raises(ValueError, match="differs from the one lin was linearized with"):
        QPTracker(vehicle, traj, 0.05, 20, current=c, lin=still)
    with pytest.raises(ValueError, match="differs from the one lin was linearized with"):
        TVLQR(vehicle, traj, 0.05, current=2 * c, lin=moving)
    assert np.array_equal(TVLQR(vehicle, traj, 0.05, lin=moving).current, c)
    assert np.array_equal(QPTracker(vehicle, traj, 0.05, 20, lin=moving).current, c)
    assert TVLQR(vehicle, traj, 0.05, current=np.zeros(3), lin=still).current is not None  # zero is no current
    n = moving.final + 1
    tv, own = TVLQR(vehicle, traj, 0.05, current=c, lin=moving), TVLQR(vehicle, traj, 0.05, current=c)
    np.testing.assert_allclose(tv.K[:n], own.K[:n], rtol=1e-9, atol=1e-9)
    assert np.abs(tv.K[:n] - TVLQR(vehicle, traj, 0.05, lin=still).K[:n]).max() > 1e-3  # the current matters


def test_one_weight_check_for_every_tracker(vehicle):
    """A weight TVLQR takes, the QP tracker built on that TVLQR takes too (they had two
    checks with other tolerances: a Q 5e-6 off symmetric passed one and failed the other)."""
    from deepleng_ctrl.control.qp_tracker import QPTracker

    traj = _cruise(vehicle, duration=2.0)
    lin = linearize_along(vehicle, traj, 0.05, extra_steps=20)
    q, r = bryson()
    skew = q.copy()
    skew[0, 1], skew[1, 0] = 1.0, 1.0 + 5e-6
    for build in (lambda Q: TVLQR(vehicle, traj, 0.05, Q, r, lin=lin),
                  lambda Q: QPTracker(vehicle, traj, 0.05, 20, Q, r, lin=lin)):
        with pytest.raises(ValueError, match="Q must be symmetric"):
            build(skew)
    near = q.copy()
    near[0, 1], near[1, 0] = 1.0, 1.0 + 1e-12
    tv = TVLQR(vehicle, traj, 0.05, near, r, lin=lin)
    assert QPTracker(vehicle, traj, 0.05, 20, tvlqr=tv, lin=lin).Q[0, 1] == tv.Q[0, 1]


def test_the_terminal_cost_is_the_cost_to_go_at_the_final_knot_only(vehicle):
    traj = _cruise(vehicle, duration=2.0)
    lin = linearize_along(vehicle, traj, 0.05, extra_steps=5)
    s_n = 3.0 * np.eye(16)
    tv = TVLQR(vehicle, traj, 0.05, lin=lin, terminal_cost=s_n)
    n = lin.final
    np.testing.assert_array_equal(tv.S[n], s_n)
    np.testing.assert_array_equal(tv.S[n + 1], tv.S_inf)
    np.testing.assert_array_equal(tv.K[n], tv.K_inf)


def test_bad_shapes_and_scalars_are_named(vehicle):
    from deepleng_ctrl.control.tvlqr import IntegralTVLQR, riccati_recursion

    q, r = bryson()
    A, B = np.eye(16), np.zeros((16, 3))
    with pytest.raises(ValueError, match=r"R must be a finite \(2, 2\) matrix"):
        dlqr(A, np.zeros((16, 2)), q, r)
    with pytest.raises(ValueError, match=r"dlqr needs A \(n, n\) and B \(n, p\)"):
        dlqr(A[:, :15], B, q, r)
    with pytest.raises(ValueError, match=r"riccati_recursion: Q must be \(16, 16\)"):
        riccati_recursion(A[None], B[None], q[:15, :15], r, q)
    with pytest.raises(ValueError, match=r"riccati_recursion needs A"):
        riccati_recursion(A, B, q, r, q)
    traj = _cruise(vehicle, duration=2.0)
    lin = linearize_along(vehicle, traj, 0.05)
    with pytest.raises(ValueError, match="dt must be a finite number > 0"):
        TVLQR(vehicle, traj, "a", lin=lin)
    with pytest.raises(ValueError, match="max_integral must be a finite number > 0"):
        IntegralTVLQR(vehicle, traj, 0.05, lin=lin, max_integral="a")
    with pytest.raises(ValueError, match="integral_limit must be a finite number > 0"):
        IntegralTVLQR(vehicle, traj, 0.05, lin=lin, integral_limit=0.0)
