"""Tests of the proxsuite QP tracker (linear time-varying MPC), deepleng_ctrl.control.qp_tracker."""

from dataclasses import replace

import numpy as np
import pytest

from deepleng_ctrl import sim
from deepleng_ctrl.control.qp_tracker import QPTracker, condense, default_soft_steps
from deepleng_ctrl.control.tvlqr import TVLQR, linearize_along

DT, N = 0.05, 20


@pytest.fixture(scope="module")
def reference(vehicle):
    # an exact, time-varying 3-D reference (open-loop response to smooth inputs)
    return sim.smooth_reference(vehicle, duration=6.0)


@pytest.fixture(scope="module")
def lin(vehicle, reference):
    return linearize_along(vehicle, reference, DT, extra_steps=N)


@pytest.fixture(scope="module")
def tvlqr(vehicle, reference, lin):
    return TVLQR(vehicle, reference, DT, lin=lin)


def _rollout(lin, k, e0, du):
    """Predicted errors e_1..e_N by the plain recursion (independent of the condensing)."""
    out, e = [], e0
    for j in range(du.shape[0]):
        e = lin.A[k + j] @ e + lin.B[k + j] @ du[j]
        out.append(e)
    return np.array(out)


def _du_sequence(tracker):
    """The QP solution of the last call as input deviations (N, 3)."""
    return tracker.plan()


def test_condense_matches_recursion():
    rng = np.random.default_rng(3)
    n, nx, nu = 6, 5, 2
    A = rng.normal(size=(n, nx, nx)) * 0.5
    B = rng.normal(size=(n, nx, nu))
    e0 = rng.normal(size=nx)
    du = rng.normal(size=(n, nu))
    phi, gamma = condense(A, B)
    e = e0
    for j in range(n):
        e = A[j] @ e + B[j] @ du[j]
        np.testing.assert_allclose(phi[j] @ e0 + gamma[j] @ du.ravel(), e, rtol=1e-12, atol=1e-12)
    # causality: e_j does not depend on inputs at or after step j
    assert np.all(gamma[2][:, 3 * nu:] == 0.0)


def test_default_soft_steps():
    np.testing.assert_array_equal(default_soft_steps(20), [1, 2, 3, 4, 7, 12, 20])
    np.testing.assert_array_equal(default_soft_steps(5), [1, 2, 3, 4, 5])
    for n in (8, 13, 40):
        s = default_soft_steps(n)
        assert s[0] == 1 and s[-1] == n and np.all(np.diff(s) > 0)


def test_unconstrained_first_input_equals_tvlqr(vehicle, reference, lin, tvlqr):
    """Finite-horizon LQR with the TVLQR's S_{k+N} as terminal cost == the Riccati gain."""
    mpc = QPTracker(vehicle, reference, DT, N, tvlqr=tvlqr, lin=lin, eps_abs=1e-11)
    rng = np.random.default_rng(0)
    final = lin.final
    assert mpc.nk == final + 1
    worst, feedback = 0.0, 0.0
    for k in (0, 7, 40, 77, final - N):
        t = float(lin.times[k])
        x = vehicle.integrate(lin.x[k], 0.01 * rng.standard_normal(16))
        mpc.reset()
        u = mpc(t, x)
        u_lqr = tvlqr(t, x)
        assert mpc.info["status"] == "solved" and not mpc.info["fallback"]
        assert np.all(np.abs(mpc.info["slack"]) < 1e-8)  # no soft constraint active
        worst = max(worst, float(np.abs(u - u_lqr).max()))
        feedback = max(feedback, float(np.abs(u_lqr - lin.u[k]).max()))
    assert feedback > 0.05  # the comparison is about a real feedback term
    assert worst < 1e-6, worst


def test_equals_tvlqr_with_default_construction(vehicle, reference):
    """Built without a TVLQR, the tracker builds its own with the same weights."""
    mpc = QPTracker(vehicle, reference, DT, 10, eps_abs=1e-11)
    lqr = mpc.tvlqr
    np.testing.assert_array_equal(mpc.Q, lqr.Q)
    x = vehicle.integrate(lqr.lin.x[30], np.r_[0.02, -0.01, 0.01, np.zeros(13)])
    t = float(lqr.lin.times[30])
    np.testing.assert_allclose(mpc(t, x), lqr(t, x), atol=1e-6)


@pytest.mark.parametrize("soft_steps", ["thinned", "all"])
def test_tight_limits_respected_and_solved(vehicle, reference, soft_steps):
    """Tight thrust and torque limits and soft rate bounds: the QP's input stays inside,
    the predicted thruster rates and angles stay inside, the status is solved."""
    lim = vehicle.limits
    u_ref_max = float(reference.u[:, 0].max())
    tight = vehicle.modified(limits=lim.replace(thrust=(0.0, u_ref_max + 3.0), torque=(0.3, 0.3),
                                                rate=(0.5, 0.5)))
    mpc = QPTracker(tight, reference, DT, N, eps_abs=1e-8, soft_steps=soft_steps)
    lqr = mpc.tvlqr
    k = 30
    t = float(lqr.lin.times[k])
    # 0.5 m behind and 0.3 m to the side, thruster 0.15 rad off: TVLQR saturates everything
    x = tight.integrate(lqr.lin.x[k], np.r_[-0.5, 0.3, -0.2, 0.0, 0.0, 0.1, 0.15, -0.15, np.zeros(8)])
    u_lqr = lqr(t, x)
    lo, hi = tight.limits.u_lower, tight.limits.u_upper
    assert np.any(u_lqr < lo - 1e-3) or np.any(u_lqr > hi + 1e-3)  # the limits do bind
    u = mpc(t, x)
    info = mpc.info
    assert info["status"] == "solved" and not info["fallback"]
    u_qp = info["u_qp"]
    assert np.all(u_qp >= lo - 1e-6) and np.all(u_qp <= hi + 1e-6), (u_qp, lo, hi)
    assert np.all(u >= lo) and np.all(u <= hi)
    # some input bound is active in the QP's plan
    du = _du_sequence(mpc)
    u_plan = mpc.lin.u[k:k + N] + du
    active = np.isclose(u_plan, lo, atol=1e-5) | np.isclose(u_plan, hi, atol=1e-5)
    assert active.any()
    assert np.all(u_plan >= lo - 1e-6) and np.all(u_plan <= hi + 1e-6)
    # predicted thruster angles and rates (recursion, not the condensed matrices) within
    # the bounds widened by the slacks, and the slacks are (nearly) unused here
    e_pred = _rollout(mpc.lin, k, tight.difference(lqr.lin.x[k], x), du)
    x_ref = mpc.lin.x[k + 1:k + N + 1]
    j = mpc.soft_steps - 1  # the constrained steps
    assert j.size == (N if soft_steps == "all" else 7) and j[0] == 0 and j[-1] == N - 1
    angles = (x_ref[:, 7:9] + e_pred[:, 6:8])[j]
    rates = (x_ref[:, 15:17] + e_pred[:, 14:16])[j]
    slack = info["slack"]
    assert np.all(slack >= -1e-8)
    tol = 1e-6
    assert np.all(angles <= tight.limits.angle_upper + slack[:2] + tol)
    assert np.all(angles >= tight.limits.angle_lower - slack[:2] - tol)
    assert np.all(np.abs(rates) <= tight.limits.rate + slack[2:] + tol)
    assert np.abs(rates).max() > 0.45  # the rate bound shapes the plan
    assert slack.max() < 0.05


def test_soft_bounds_keep_an_infeasible_state_solvable(vehicle, reference, lin, tvlqr):
    """A measured state far outside the thruster's angle and rate bounds (infeasible with
    hard state bounds) still gives a solved QP: the slacks open exactly the windows needed."""
    mpc = QPTracker(vehicle, reference, DT, N, tvlqr=tvlqr, lin=lin)
    k = 40
    t = float(lin.times[k])
    x = lin.x[k].copy()
    x[7:9] = [0.9, -0.8]     # beyond the +-0.52 rad stops
    x[15:17] = [6.0, -6.0]   # beyond the 1.43 rad/s rate limit
    u = mpc(t, x)
    info = mpc.info
    assert info["status"] == "solved" and not info["fallback"]
    assert info["iterations"] < 100
    assert np.all(np.isfinite(u))
    lim = vehicle.limits
    assert info["slack"][0] > 0.3 and info["slack"][1] > 0.2  # angles: at least the excess at step 1
    assert info["slack"][2] > 0.0 and info["slack"][3] > 0.0
    # the torques push the thruster back towards its range
    assert u[1] < 0.0 and u[2] > 0.0
    assert np.all(u >= lim.u_lower) and np.all(u <= lim.u_upper)


def test_kkt_residuals_small(vehicle, reference, lin, tvlqr):
    """The returned solution satisfies the QP's KKT conditions (our own residuals) and
    proxsuite's reported residuals are below its tolerance."""
    eps = 1e-7
    mpc = QPTracker(vehicle, reference, DT, N, tvlqr=tvlqr, lin=lin, eps_abs=eps)
    rng = np.random.default_rng(5)
    for k in (10, 60):
        t = float(lin.times[k])
        x = vehicle.integrate(lin.x[k], np.r_[0.4 * rng.standard_normal(3), 0.1 * rng.standard_normal(3),
                                              0.1, -0.1, np.zeros(8)])
        mpc(t, x)
        info = mpc.info
        assert info["status"] == "solved"
        assert info["pri_res"] <= eps and info["dua_res"] <= eps
        d = mpc.qp_data()
        z, y = mpc.qp.results.x, mpc.qp.results.z
        cz = d["C"] @ z
        stationarity = d["H"] @ z + d["g"] + d["C"].T @ y
        primal = np.maximum(np.maximum(d["l"] - cz, cz - d["u"]), 0.0)
        scale = 1.0 + np.abs(d["g"]).max()
        assert np.abs(stationarity).max() < 1e-5 * scale
        assert primal.max() < 1e-5
        # complementarity with proxsuite's sign convention (y > 0 at the upper, < 0 at the lower bound)
        gap_u = np.where(np.isfinite(d["u"]), d["u"] - cz, 0.0)
        gap_l = np.where(np.isfinite(d["l"]), cz - d["l"], 0.0)
        assert np.abs(np.maximum(y, 0.0) * gap_u).max() < 1e-5
        assert np.abs(np.minimum(y, 0.0) * gap_l).max() < 1e-5
        assert np.any(np.abs(y) > 1e-6)  # some constraint is active: a real KKT check


def test_forced_failure_falls_back_to_tvlqr(vehicle, reference, lin, tvlqr):
    mpc = QPTracker(vehicle, reference, DT, N, tvlqr=tvlqr, lin=lin, max_iter=1, max_iter_in=1, eps_abs=1e-12)
    k = 20
    t = float(lin.times[k])
    x = vehicle.integrate(lin.x[k], np.r_[0.5, -0.4, 0.3, 0.0, 0.0, 0.2, 0.2, -0.2, np.zeros(8)])
    u = mpc(t, x)
    info = mpc.info
    assert info["fallback"] is True
    assert info["status"] != "solved" and info["u_qp"] is None
    assert info["iterations"] <= 2  # proxsuite counts inner iterations: at most max_iter * (max_iter_in + 1)
    expected = np.clip(tvlqr(t, x), vehicle.limits.u_lower, vehicle.limits.u_upper)
    np.testing.assert_allclose(u, expected, rtol=0, atol=1e-12)
    assert mpc.stats["fallbacks"] == 1 and mpc.stats["calls"] == 1
    # and the failed iterate is not used as a warm start
    assert not mpc._have_prev


def test_sparse_backend_agrees_with_dense(vehicle, reference, lin, tvlqr):
    dense = QPTracker(vehicle, reference, DT, N, tvlqr=tvlqr, lin=lin, eps_abs=1e-9)
    sparse = QPTracker(vehicle, reference, DT, N, tvlqr=tvlqr, lin=lin, eps_abs=1e-9, backend="sparse")
    # several knots in a row: proxsuite's sparse update keeps the pattern given to init, so
    # every knot's matrices must come in one pattern (each knot's own nonzeros gave wrong inputs)
    for k in (25, 26, 40):
        t = float(lin.times[k])
        x = vehicle.integrate(lin.x[k], np.r_[-0.5, 0.3, -0.2, 0.0, 0.0, 0.1, 0.15, -0.15, np.zeros(8)])
        u_d, u_s = dense(t, x), sparse(t, x)
        assert dense.info["status"] == sparse.info["status"] == "solved"
        np.testing.assert_allclose(u_s, u_d, atol=1e-5 * (1 + np.abs(u_d).max()))


def test_precomputed_hessians(vehicle, reference, lin, tvlqr):
    mpc = QPTracker(vehicle, reference, DT, N, tvlqr=tvlqr, lin=lin)
    nk, n_u = lin.final + 1, 3 * N
    assert mpc.H.shape == (nk, n_u, n_u) and mpc.G.shape == (nk, n_u, 16)
    assert mpc.C.shape == (nk, mpc.n + 8 * 7, mpc.n)
    for k in (0, lin.final):
        np.testing.assert_allclose(mpc.H[k], mpc.H[k].T, atol=0)
        assert np.linalg.eigvalsh(mpc.H[k]).min() > 0.0
        # the innovation map: T lower triangular (causal), T' H T = I, M = -H^-1 G
        T = mpc.T[k]
        assert np.all(np.triu(T, 1) == 0.0) and np.all(np.diag(T) > 0.0)
        np.testing.assert_allclose(T.T @ mpc.H[k] @ T, np.eye(n_u), atol=1e-9)
        np.testing.assert_allclose(mpc.H[k] @ mpc.M[k], -mpc.G[k], atol=1e-9 * np.abs(mpc.G[k]).max())
    # unit rows in the innovation form; the QP's Hessian is constant
    np.testing.assert_allclose(np.linalg.norm(mpc.C, axis=2), 1.0, rtol=1e-12)
    # the Jacobi scaling leaves the input block's diagonal near 1 on average
    d = np.einsum("kii->ki", mpc.H)
    assert 0.5 < d.mean() < 2.0
    # no soft rows without state bounds
    plain = QPTracker(vehicle, reference, DT, N, tvlqr=tvlqr, lin=lin, state_bounds=False)
    assert plain.n == 3 * N and plain.m == 3 * N


def _cold_first_input(d):
    """First input deviation of the QP ``d`` (from ``qp_data``) by a fresh, tight proxsuite solve."""
    from proxsuite import proxqp

    qp = proxqp.dense.QP(d["H"].shape[0], 0, d["C"].shape[0])
    qp.settings.eps_abs, qp.settings.eps_rel = 1e-10, 0.0
    qp.settings.max_iter, qp.settings.max_iter_in = 10000, 1500
    qp.init(H=d["H"], g=d["g"], C=d["C"], l=d["l"], u=d["u"])
    qp.solve()
    assert qp.results.info.status == proxqp.PROXQP_SOLVED
    return d["plan_offset"][:3] + d["plan_map"][:3] @ qp.results.x


@pytest.mark.parametrize("variables", ["innovation", "input"])
def test_warm_started_steps_are_optimal(vehicle, reference, variables):
    """Along a closed loop where the limits bind, every warm-started step's input equals a
    cold, tight solve of the same QP: the warm start (previous solution, its multipliers
    included) must never end on a stationary, feasible but non-optimal point."""
    mpc = QPTracker(vehicle, reference, DT, N, variables=variables,
                    warm_start="previous" if variables == "innovation" else "shifted")
    # model mismatch, a current, estimate noise and an offset: the thrust sits on a bound
    scen = replace(sim.get_scenario("combined"), initial_offset=(0.3, -0.3, 0.2, 0.0, 0.0, 0.1, 0.1, -0.1) + (0.0,) * 8)
    res = sim.simulate(vehicle, mpc, reference, scen, seed=0, duration=2.0)
    assert res.status == "ok"
    scale = np.array([70.0, 10.0, 10.0])  # the input ranges
    active, worst = 0, 0.0
    mpc.reset()
    for i in range(res.log.n - 1):
        t, x = float(res.log.t[i]), res.log.extra["x_est"][i]
        mpc(t, x)
        info = mpc.info
        assert info["status"] == "solved", info["status"]
        d = mpc.qp_data()
        du_cold = _cold_first_input(d)
        worst = max(worst, float(np.max(np.abs(info["u_qp"] - mpc.lin.u[info["k"]] - du_cold) / scale)))
        z = mpc.qp.results.z
        active += bool(np.any(np.abs(z[:mpc.n_u]) > 1e-9) or np.any(np.abs(z[mpc.n:]) > 1e-9))
    # bounds bind at the start, then release: the case where a stale multiplier on a bound
    # that is no longer active passed proxsuite's residual tests at iteration 0 (first
    # input off by 0.1 of its range without the duality-gap test)
    assert active >= 2, active
    assert worst < 1e-4, worst


def test_formulations_agree(vehicle, reference, lin, tvlqr):
    """The innovation and the input variables describe one QP: same first input, same plan."""
    inno = QPTracker(vehicle, reference, DT, N, tvlqr=tvlqr, lin=lin, eps_abs=1e-9)
    inp = QPTracker(vehicle, reference, DT, N, tvlqr=tvlqr, lin=lin, eps_abs=1e-9, variables="input")
    assert inp.T is None and inno.T is not None
    k = 25
    t = float(lin.times[k])
    x = vehicle.integrate(lin.x[k], np.r_[-0.5, 0.3, -0.2, 0.0, 0.0, 0.1, 0.25, -0.25, np.zeros(8)])
    u_a, u_b = inno(t, x), inp(t, x)
    assert inno.info["status"] == inp.info["status"] == "solved"
    assert np.any(np.abs(inno.info["slack"]) > 0) or np.any(np.abs(inno.qp.results.z) > 1e-6)  # constrained
    np.testing.assert_allclose(u_a, u_b, atol=1e-5 * (1 + np.abs(u_b).max()))
    np.testing.assert_allclose(inno.plan(), inp.plan(), atol=1e-4 * (1 + np.abs(inp.plan()).max()))
    np.testing.assert_allclose(inno.info["slack"], inp.info["slack"], atol=1e-6)
    # the innovation form's QP: identity Hessian on w, constant linear term
    d = inno.qp_data()
    np.testing.assert_allclose(d["H"][:3 * N, :3 * N], np.eye(3 * N))
    np.testing.assert_array_equal(d["g"][:3 * N], 0.0)


def test_after_the_end_holds_the_trim(vehicle, reference, lin, tvlqr):
    mpc = QPTracker(vehicle, reference, DT, N, tvlqr=tvlqr, lin=lin)
    t = reference.tf + 1.3
    x = vehicle.integrate(reference.state(t), np.r_[0.1, 0.0, 0.0, np.zeros(13)])
    u = mpc(t, x)
    assert mpc.info["k"] == lin.final and mpc.info["status"] == "solved"
    assert np.all(np.isfinite(u))
    # pushed forward of the reference: less thrust than the trim's
    assert u[0] < lin.u[lin.final][0]


def test_closed_loop_converges_from_offset(vehicle, reference, lin, tvlqr):
    mpc = QPTracker(vehicle, reference, DT, N, tvlqr=tvlqr, lin=lin)
    scen = sim.Scenario("offset", initial_offset=(0.3, -0.3, 0.2, 0.0, 0.0, 0.1, 0.1, -0.1) + (0.0,) * 8)
    res = sim.simulate(vehicle, mpc, reference, scen, seed=2, duration=reference.duration + 2.0)
    assert res.status == "ok", res.message
    assert mpc.stats["fallbacks"] == 0 and mpc.stats["calls"] == 160
    err = res.log.extra["position_error"]
    assert err[0] > 0.45  # it started off the reference
    assert res.metrics["final_position_error"] < 0.1
    assert np.all(np.diff(err[:121:20]) < 0.0)  # and closed in steadily along the reference (6 s)


def test_closed_loop_keeps_commands_inside_tight_limits(vehicle, reference):
    """Where TVLQR's commands leave a tight input box and drive the thruster into its stops,
    the QP tracker's never leave the box and rarely touch the stops."""
    tight = vehicle.modified(limits=vehicle.limits.replace(thrust=(0.0, 50.0), rate=(0.8, 0.8)))
    mpc = QPTracker(tight, reference, DT, N)
    scen = sim.Scenario("offset", initial_offset=(-0.6, 0.4, -0.3, 0.0, 0.0, 0.15, 0.2, -0.2) + (0.0,) * 8)
    lqr_run = sim.simulate(tight, mpc.tvlqr, reference, scen, seed=0, duration=8.0).metrics
    res = sim.simulate(tight, mpc, reference, scen, seed=0, duration=8.0)
    qp_run = res.metrics
    assert res.status == "ok" and mpc.stats["fallbacks"] == 0
    assert lqr_run["saturated_fraction"] > 0.5 and lqr_run["max_command_excess"][0] > 10.0
    assert qp_run["saturated_fraction"] == 0.0 and np.all(np.asarray(qp_run["max_command_excess"]) < 1e-9)
    assert lqr_run["angle_stop_fraction"] > 0.1
    assert qp_run["angle_stop_fraction"] < 0.25 * lqr_run["angle_stop_fraction"]
    assert qp_run["rate_clamp_fraction"] < lqr_run["rate_clamp_fraction"]
    assert all(d["status"] == "solved" for d in res.info)


def test_bad_arguments(vehicle, reference, lin, tvlqr):
    with pytest.raises(ValueError, match="horizon"):
        QPTracker(vehicle, reference, DT, 0, tvlqr=tvlqr, lin=lin)
    with pytest.raises(ValueError, match="backend"):
        QPTracker(vehicle, reference, DT, N, tvlqr=tvlqr, lin=lin, backend="qpoases")
    with pytest.raises(ValueError, match="extra_steps"):
        QPTracker(vehicle, reference, DT, N, tvlqr=tvlqr, lin=linearize_along(vehicle, reference, DT))
    with pytest.raises(ValueError, match="dt"):
        QPTracker(vehicle, reference, 0.1, N, tvlqr=tvlqr)
    with pytest.raises(ValueError, match="max_iter"):
        QPTracker(vehicle, reference, DT, N, tvlqr=tvlqr, lin=lin, max_iter=0)
    with pytest.raises(ValueError, match="R must be"):
        QPTracker(vehicle, reference, DT, N, np.eye(16), -np.eye(3), tvlqr=tvlqr, lin=lin)
    with pytest.raises(ValueError, match="soft_steps"):
        QPTracker(vehicle, reference, DT, N, tvlqr=tvlqr, lin=lin, soft_steps=[0, 3])
    with pytest.raises(ValueError, match="soft_steps"):
        QPTracker(vehicle, reference, DT, N, tvlqr=tvlqr, lin=lin, soft_steps="some")
    with pytest.raises(ValueError, match=r"soft_steps must be whole horizon steps, got \[1.7, 3.9\]"):
        QPTracker(vehicle, reference, DT, N, tvlqr=tvlqr, lin=lin, soft_steps=[1.7, 3.9])
    with pytest.raises(RuntimeError, match="no step has been solved yet"):
        QPTracker(vehicle, reference, DT, N, tvlqr=tvlqr, lin=lin).qp_data()
    with pytest.raises(ValueError, match="slack_weight"):
        QPTracker(vehicle, reference, DT, N, tvlqr=tvlqr, lin=lin, slack_weight=-1.0)
    with pytest.raises(ValueError, match="variables"):
        QPTracker(vehicle, reference, DT, N, tvlqr=tvlqr, lin=lin, variables="states")
    with pytest.raises(ValueError, match="warm_start"):
        QPTracker(vehicle, reference, DT, N, tvlqr=tvlqr, lin=lin, warm_start="cold")


def test_certified_unconstrained_steps_equal_the_solver(vehicle, reference, lin, tvlqr):
    """With ``certify_unconstrained``, steps whose TVLQR plan meets every row skip proxsuite
    and return the same input as the solver (and TVLQR's); constrained steps still solve."""
    cert = QPTracker(vehicle, reference, DT, N, tvlqr=tvlqr, lin=lin, certify_unconstrained=True, eps_abs=1e-9)
    plain = QPTracker(vehicle, reference, DT, N, tvlqr=tvlqr, lin=lin, eps_abs=1e-9)
    rng = np.random.default_rng(4)
    n_cert = n_solved = 0
    for k in range(5, 100, 6):
        t = float(lin.times[k])
        big = k % 4 == 1  # a large offset that makes the limits bind
        dx = np.r_[rng.normal(scale=0.6 if big else 0.02, size=3), np.zeros(3),
                   (0.3 if big else 0.0) * np.ones(2), np.zeros(8)]
        x = vehicle.integrate(lin.x[k], dx)
        cert.reset(), plain.reset()
        u_c, u_p = cert(t, x), plain(t, x)
        assert cert.info["status"] == plain.info["status"] == "solved"
        np.testing.assert_allclose(u_c, u_p, atol=1e-6 * (1 + np.abs(u_p).max()))
        if cert.info["certified"]:
            n_cert += 1
            assert cert.info["iterations"] == 0 and np.all(cert.info["slack"] == 0.0)
            np.testing.assert_allclose(u_c, tvlqr(t, x), atol=1e-9)
            # it is the QP's exact KKT point
            d, z = cert.qp_data(), cert._z_prev
            np.testing.assert_allclose(d["g"] + d["C"].T @ z, 0.0, atol=1e-9)
        else:
            n_solved += 1
    assert n_cert >= 5 and n_solved >= 3, (n_cert, n_solved)
    with pytest.raises(ValueError, match="certify_unconstrained"):
        QPTracker(vehicle, reference, DT, N, tvlqr=tvlqr, lin=lin, variables="input", certify_unconstrained=True)


def test_told_input_limits_equal_a_tracker_built_with_them(vehicle, reference, lin, tvlqr):
    """Two implementations that must agree: a tracker told |f| <= 45 N by set_input_limits
    gives the same commands as one built on a vehicle whose limits are 45 N (the thrust
    limit enters the QP through its input rows only), and telling it the full box again
    gives the original tracker's commands."""
    lo, hi = vehicle.limits.u_lower.copy(), vehicle.limits.u_upper.copy()
    lo[0], hi[0] = max(lo[0], -45.0), min(hi[0], 45.0)
    weak = vehicle.modified(limits=vehicle.limits.replace(thrust=(lo[0], hi[0])))
    told = QPTracker(vehicle, reference, DT, N, lin=lin, tvlqr=tvlqr)
    built = QPTracker(weak, reference, DT, N, lin=lin, tvlqr=tvlqr)
    plain = QPTracker(vehicle, reference, DT, N, lin=lin, tvlqr=tvlqr)
    told.set_input_limits(lo, hi)
    rng = np.random.default_rng(3)
    hit = 0
    for k in (0, 11, 37, 60):
        t = reference.t0 + k * DT
        x = vehicle.integrate(reference.state(t), rng.normal(0.0, 0.15, 16))
        u_told, u_built = told(t, x), built(t, x)
        np.testing.assert_allclose(u_told, u_built, rtol=1e-6, atol=1e-6)
        assert told.info["status"] == "solved" and abs(u_told[0]) <= 45.0 + 1e-9
        hit += abs(told.info["u_qp"][0]) > 45.0 - 1e-3
    told.set_input_limits(vehicle.limits.u_lower, vehicle.limits.u_upper)
    t = reference.t0 + 20 * DT
    x = vehicle.integrate(reference.state(t), rng.normal(0.0, 0.15, 16))
    np.testing.assert_allclose(told(t, x), plain(t, x), rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="lower < upper"):
        told.set_input_limits(hi, lo)
    with pytest.raises(ValueError, match="numbers or"):
        told.set_input_limits([np.nan, -1.0, -1.0], hi)
    with pytest.raises(ValueError, match=r"thrust limits \(component 0\) must be finite"):
        told.set_input_limits(lo, [np.inf, 1.0, 1.0])
    with pytest.raises(ValueError, match=r"\(3,\)"):
        told.set_input_limits(lo[:2], hi)


def test_unbounded_joint_torques_are_a_box_the_tracker_takes_back(vehicle, reference, lin, tvlqr):
    """VehicleLimits allows unbounded joint torques; such a vehicle's own box can be told and
    restored by ``reset`` (it was refused as not finite), and a run that reports a thrust
    drop to such a tracker completes."""
    free = vehicle.modified(limits=vehicle.limits.replace(torque=(np.inf, np.inf)))
    assert np.isinf(free.limits.u_upper[1:]).all()
    qp = QPTracker(free, reference, DT, N, lin=lin, tvlqr=tvlqr)
    t = reference.t0 + 10 * DT
    x = vehicle.integrate(reference.state(t), np.r_[0.3, np.zeros(15)])
    u_fresh = qp(t, x)
    qp.set_input_limits([-40.0, -5.0, -5.0], [40.0, 5.0, 5.0])
    assert abs(qp(t, x)[0]) <= 40.0 + 1e-9
    qp.reset()
    np.testing.assert_allclose(qp(t, x), u_fresh, rtol=1e-9, atol=1e-9)
    scenario = sim.Scenario("told_drop", thrust_limit_schedule=((0.2, 45.0),), thrust_limit_reported=True)
    qp.reset()
    res = sim.simulate(free, qp, reference, scenario, duration=0.5)
    u_cmd = res.log.extra["u_cmd"]
    after = res.log.t[:len(u_cmd)] >= 0.2 + 1e-9
    assert res.status == "ok" and after.sum() >= 5
    assert np.abs(u_cmd[after, 0]).max() <= 45.0 + 1e-9
