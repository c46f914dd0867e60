"""Tests of the real-time-iteration NMPC (deepleng_ctrl.control.nmpc, .nmpc_model)."""

import numpy as np
import pytest
from proxsuite import proxqp

from deepleng_ctrl import sim
from deepleng_ctrl.control.nmpc import NMPC
from deepleng_ctrl.control.nmpc_model import params_vector
from deepleng_ctrl.control.tvlqr import TVLQR
from deepleng_ctrl.estimation.estimate import Estimate
from deepleng_ctrl.sim.plant import rk4_step

DT = 0.05


@pytest.fixture(scope="module")
def reference(vehicle):
    return sim.smooth_reference(vehicle, duration=6.0)


@pytest.fixture(scope="module")
def tvlqr(vehicle, reference):
    return TVLQR(vehicle, reference, DT)


@pytest.fixture(scope="module")
def nmpc(vehicle, reference, tvlqr):
    return NMPC(vehicle, reference, DT, tvlqr=tvlqr)


def _perturbation(scale=1.0):
    return scale * np.r_[0.3, -0.2, 0.15, 0.02, -0.03, 0.08, 0.05, -0.05, 0.1, 0.05, -0.05, 0.02, 0.02, -0.03,
                         0.1, -0.1]


def test_model_step_is_the_plants_rk4_with_parameters(vehicle, nmpc, reference):
    """The shooting map with parameters p = (current, scales) equals the truth plant's RK4
    on Vehicle.modified(...) in that current (two implementations)."""
    x, u = reference.state(2.0), reference.input(2.0)
    cur = np.array([0.1, -0.05, 0.02])
    kw = {"added_mass_scale": 1.2, "damping_scale": 0.8, "buoyancy_scale": 1.01}
    p = params_vector(vehicle, cur, kw)
    got = np.asarray(nmpc.model.step(x, u, 0.1, p)).ravel()
    want = rk4_step(vehicle.modified(**kw), x, u, 0.1, cur)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="com_shift"):
        params_vector(vehicle, cur, {"com_shift": (0.0, 0.0, 0.01)})
    for rho in (0.0, "1025", float("nan")):  # a string used to pass through float()
        with pytest.raises(ValueError, match=r"fluid_density must be a finite number > 0 \[kg/m\^3\]"):
            params_vector(vehicle, cur, {"fluid_density": rho})


def test_interval_jacobians_against_central_differences(vehicle, nmpc, reference):
    """A, B of the gap (exact AD of the compiled RK4) against central differences in the chart."""
    xb, ub = reference.state(1.0), reference.input(1.0)
    xbn = vehicle.integrate(reference.state(1.1), 0.01 * _perturbation())
    xrn = reference.state(1.1)
    p = params_vector(vehicle, [0.05, 0.0, 0.0], {"damping_scale": 1.1})
    gap, A, B, e, J = (np.asarray(o) for o in nmpc.model.interval(xb, ub, xbn, 0.1, xrn, p))

    def gap_at(dx, du):
        xn = rk4_step(vehicle.modified(damping_scale=1.1), vehicle.integrate(xb, dx), ub + du, 0.1, [0.05, 0, 0])
        return vehicle.difference(xbn, xn)

    np.testing.assert_allclose(gap.ravel(), gap_at(np.zeros(16), np.zeros(3)), atol=1e-12)
    eps = 1e-6
    fd_a = np.column_stack([(gap_at(eps * d, np.zeros(3)) - gap_at(-eps * d, np.zeros(3))) / (2 * eps)
                            for d in np.eye(16)])
    fd_b = np.column_stack([(gap_at(np.zeros(16), eps * d) - gap_at(np.zeros(16), -eps * d)) / (2 * eps)
                            for d in np.eye(3)])
    scale_a = max(1.0, np.abs(fd_a).max())
    assert np.abs(A - fd_a).max() < 1e-6 * scale_a, np.unravel_index(np.abs(A - fd_a).argmax(), A.shape)
    assert np.abs(B - fd_b).max() < 1e-6 * max(1.0, np.abs(fd_b).max())
    # the residual's Jacobian: e(dx) = difference(xr, xbn (+) dx)
    fd_j = np.column_stack([(vehicle.difference(xrn, vehicle.integrate(xbn, eps * d))
                             - vehicle.difference(xrn, vehicle.integrate(xbn, -eps * d))) / (2 * eps)
                            for d in np.eye(16)])
    np.testing.assert_allclose(e.ravel(), vehicle.difference(xrn, xbn), atol=1e-12)
    assert np.abs(J - fd_j).max() < 1e-7


def test_unconstrained_long_horizon_agrees_with_tvlqr(vehicle, reference, tvlqr):
    """With one control period per interval, a 3 s horizon, TVLQR's weights and S as terminal
    cost, and no active constraint, the NMPC's feedback about the reference is TVLQR's:
    ``u(x_ref (+) d) - u(x_ref) ~ -K d`` for a small ``d``.  What separates them: the NMPC
    linearizes the RK4 map about the actual nodes (TVLQR: the exact hold discretization of
    the continuous Jacobian at the knot, O(dt^2) apart per step) and its horizon is 60
    periods instead of the whole remaining reference (its terminal S makes that exact up to
    the same discretization difference).  Measured: 2e-4 of |K d| (N = 20 or 60); with
    two periods per interval 5 %.  Tolerance 1e-3."""
    ctrl = NMPC(vehicle, reference, DT, horizon=60, interval_steps=1, tvlqr=tvlqr, fallback="tvlqr",
                cold_iterations=6, eps_abs=1e-10)
    k = 20
    t = float(tvlqr.lin.times[k])
    d = _perturbation(2e-3)
    u0 = ctrl(t, tvlqr.lin.x[k])
    assert ctrl.info["fallback"] is False and ctrl.info["status"] == "solved"
    ctrl.reset()
    u1 = ctrl(t, vehicle.integrate(tvlqr.lin.x[k], d))
    assert ctrl.info["fallback"] is False
    assert np.all(np.abs(ctrl.info["slack"]) < 1e-8)
    want = -tvlqr.K[k] @ d
    got = u1 - u0
    assert np.linalg.norm(got - want) < 1e-3 * np.linalg.norm(want), (got, want)
    # and the feedforward itself is the reference's (the reference is exact): small offset
    assert np.abs(u0 - tvlqr.lin.u[k]).max() < 0.05 * np.abs(tvlqr.lin.u[k]).max()


def _tight(vehicle):
    return vehicle.modified(limits=vehicle.limits.replace(thrust=(0.0, 50.0), rate=(0.8, 0.8)))


def test_kkt_residuals_small_with_active_limits(vehicle, reference):
    """The last QP's KKT conditions (proxsuite's convention H y + g + C' z = 0, z > 0 on
    upper, z < 0 on lower bounds) hold, with some constraint active."""
    tight = _tight(vehicle)
    ctrl = NMPC(tight, reference, DT, eps_abs=1e-9, fallback="tvlqr")
    t = 1.0
    x = tight.integrate(reference.state(t), np.r_[-0.5, 0.3, -0.2, 0.0, 0.0, 0.1, 0.15, -0.15, np.zeros(8)])
    ctrl(t, x)
    ctrl(t + DT, x)
    assert ctrl.info["status"] == "solved"
    q = ctrl.qp_data()
    H, g, C, lo, hi, y, z = q["H"], q["g"], q["C"], q["l"], q["u"], q["y"], q["z"]
    stat = H @ y + g + C.T @ z
    assert np.abs(stat).max() < 1e-6 * max(1.0, np.abs(g).max())
    cy = C @ y
    assert np.all(cy <= hi + 1e-7) and np.all(cy >= lo - 1e-7)
    gap_u = np.where(np.isfinite(hi), hi - cy, 0.0)
    gap_l = np.where(np.isfinite(lo), cy - lo, 0.0)
    zmax = max(1.0, float(np.abs(z).max()))  # complementarity relative to the multipliers' size
    assert np.abs(np.maximum(z, 0.0) * gap_u).max() < 1e-6 * zmax
    assert np.abs(np.minimum(z, 0.0) * gap_l).max() < 1e-6 * zmax
    assert np.any(np.abs(z) > 1e-6)  # some constraint is active: a real KKT check


def _offset_plant(vehicle, reference):
    """A truth plant (5 ms steps) started 0.5 m / 0.3 m / 0.2 m and a few degrees off the
    reference's start: the closed-loop tests' run under tight limits."""
    scen = sim.Scenario("off", initial_offset=(-0.5, 0.3, -0.2, 0.0, 0.0, 0.1, 0.15, -0.15) + (0.0,) * 8)
    return sim.Plant(vehicle, scen.initial_state(vehicle, reference.state(0.0), scen.realize(0)), 0.005)


def _cold_solve(q):
    n, m = q["H"].shape[0], q["C"].shape[0]
    qp = proxqp.dense.QP(n, 0, m)
    qp.settings.eps_abs = 1e-11
    qp.settings.eps_rel = 0.0
    qp.settings.check_duality_gap = True
    qp.settings.max_iter = 10000
    qp.init(H=q["H"], g=q["g"], C=q["C"], l=q["l"], u=q["u"])
    qp.solve()
    assert qp.results.info.status == proxqp.PROXQP_SOLVED
    return qp.results.x.copy()


def test_shifted_warm_start_reproduces_a_cold_solve(vehicle, reference):
    """Warm-started (shifted solution and multipliers) closed-loop QPs, on and half way
    between the shooting grid, have the solution of a cold, tight solve of the same QP."""
    tight = _tight(vehicle)
    ctrl = NMPC(tight, reference, DT, eps_abs=1e-8, fallback="tvlqr")
    plant = _offset_plant(tight, reference)
    worst = 0.0
    for i in range(12):
        t = i * DT
        u = ctrl(t, plant.state())
        assert ctrl.info["fallback"] is False
        if i >= 2:
            assert not ctrl.info["cold"]
            q = ctrl.qp_data()
            y = _cold_solve(q)
            worst = max(worst, float(np.abs(y - q["y"]).max() / max(1.0, np.abs(y).max())))
        plant.advance(plant.saturate(u), None, 10)
    assert worst < 1e-4


def test_banded_sparse_backend_agrees_with_the_condensed_dense_one(vehicle, reference, tvlqr):
    """The banded QP (nodes and dynamics as equalities, proxsuite sparse) and the condensed
    one (proxsuite dense, whitened) are the same QP: same first input, same plan."""
    tight = _tight(vehicle)
    x = tight.integrate(reference.state(1.0), np.r_[-0.5, 0.3, -0.2, 0.0, 0.0, 0.1, 0.15, -0.15, np.zeros(8)])
    out = {}
    for backend in ("dense", "sparse"):
        ctrl = NMPC(tight, reference, DT, fallback="tvlqr", backend=backend, eps_abs=1e-10, cold_iterations=2)
        u1 = ctrl(1.0, x)
        u2 = ctrl(1.0 + DT, x)  # a warm (shifted, prepared) step too
        assert ctrl.info["status"] == "solved" and not ctrl.info["cold"]
        out[backend] = (u1, u2, ctrl.plan()[1])
    for a, b in zip(out["dense"], out["sparse"]):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-5 * 70.0)


def test_forced_failure_falls_back_and_says_so(vehicle, reference, tvlqr):
    ctrl = NMPC(vehicle, reference, DT, tvlqr=tvlqr, max_iter=1, max_iter_in=1, eps_abs=1e-12)
    t = 1.0
    x = vehicle.integrate(reference.state(t), _perturbation(1.0))
    u = ctrl(t, x)
    info = ctrl.info
    assert info["fallback"] is True and info["fallback_to"] in ("qp_tracker", "tvlqr")
    assert info["status"] not in ("solved", "")
    assert info["u_nmpc"] is None
    np.testing.assert_allclose(u, np.asarray(ctrl._qp_tracker.__call__(t, x)), atol=1e-9)
    assert ctrl.stats["fallbacks"] == 1
    assert ctrl._prep is None and ctrl._X is None  # a cold start failed: the next call starts cold
    # a NaN state: every level refuses it; the reference input is returned and the errors kept
    u = ctrl(t, np.full(17, np.nan))
    assert ctrl.info["fallback_to"] == "feedforward" and "ValueError" in ctrl.info["error"]
    assert np.all(np.isfinite(u))


def test_limits_hold_in_closed_loop_under_tight_limits(vehicle, reference):
    """Under the QP tracker tests' tight limits (thrust 0..50 N, rate 0.8 rad/s) the NMPC's
    commands stay in the box, no step falls back, and the thruster stays off its stops."""
    tight = _tight(vehicle)
    ctrl = NMPC(tight, reference, DT, fallback="tvlqr")
    scen = sim.Scenario("off", initial_offset=(0.3, -0.3, 0.3, 0.0, 0.0, 0.05) + (0.0,) * 10)
    res = sim.simulate(tight, ctrl, reference, scen, seed=0, duration=6.0)
    assert res.status == "ok"
    u = res.log.u[:-1]
    lo, hi = tight.limits.u_lower, tight.limits.u_upper
    assert np.all(u >= lo - 1e-9) and np.all(u <= hi + 1e-9)
    assert res.metrics["saturated_fraction"] == 0.0
    assert res.metrics["angle_stop_fraction"] < 0.02
    assert not any(d.get("fallback") for d in res.info)
    assert res.metrics["final_position_error"] < 0.1


def test_adapt_sets_the_model_parameters(vehicle, reference, nmpc):
    ctrl = nmpc
    est = Estimate(t=0.0, x=reference.state(0.0), current=np.array([0.1, 0.0, 0.0]),
                   params={"added_mass_scale": 1.1, "damping_scale": 0.9})
    ctrl.adapt(est)
    try:
        np.testing.assert_allclose(ctrl.p, [0.1, 0.0, 0.0, 1.1, 0.9, 1.0])
        x, u = reference.state(1.0), reference.input(1.0)
        np.testing.assert_allclose(ctrl._predict(x, u, 0.1),
                                   rk4_step(vehicle.modified(added_mass_scale=1.1, damping_scale=0.9), x, u, 0.1,
                                            [0.1, 0.0, 0.0]), atol=1e-9)
    finally:
        ctrl.set_params()
    np.testing.assert_allclose(ctrl.p, [0, 0, 0, 1, 1, 1])


def test_bad_arguments(vehicle, reference, tvlqr):
    with pytest.raises(ValueError, match="horizon"):
        NMPC(vehicle, reference, DT, horizon=0, tvlqr=tvlqr)
    with pytest.raises(ValueError, match="fallback"):
        NMPC(vehicle, reference, DT, tvlqr=tvlqr, fallback="pid")
    with pytest.raises(ValueError, match="dt"):
        NMPC(vehicle, reference, 0.1, tvlqr=tvlqr)
    with pytest.raises(ValueError, match="feedback"):
        NMPC(vehicle, reference, DT, tvlqr=tvlqr, feedback="explicit")
    for bad in (0.0, -1.0, float("nan"), float("inf"), True, "1"):
        with pytest.raises(ValueError, match="huber_position"):
            NMPC(vehicle, reference, DT, tvlqr=tvlqr, huber_position=bad)
    Q = tvlqr.Q.copy()
    Q[0, 3] = Q[3, 0] = 0.1 * Q[3, 3]
    with pytest.raises(ValueError, match="cross terms"):
        NMPC(vehicle, reference, DT, tvlqr=tvlqr, Q=Q)
    NMPC(vehicle, reference, DT, tvlqr=tvlqr, Q=Q, huber_position=None, fallback="tvlqr")  # the quadratic cost takes it
    for nm, bad in (("horizon", None), ("horizon", "20"), ("interval_steps", float("nan")), ("max_iter", 2.5),
                    ("eps_abs", "x"), ("slack_weight", None), ("slack_linear_weight", float("inf"))):
        with pytest.raises(ValueError, match=nm):  # named, not a bare TypeError of int()/float()
            NMPC(vehicle, reference, DT, tvlqr=tvlqr, **{nm: bad})


def test_call_rejects_a_malformed_state_and_falls_back_on_bad_values(vehicle, reference, tvlqr):
    """A state of the wrong shape or a NaN time is the caller's error (ValueError, nothing
    changes); a 17-vector with a zero quaternion is a navigation fault: the fallback answers,
    its reason names ``x``, and the input it sent is the one the next shift predicts with."""
    ctrl = NMPC(vehicle, reference, DT, tvlqr=tvlqr)
    with pytest.raises(RuntimeError, match="no QP"):
        ctrl.qp_data()
    x = reference.state(1.0)
    for bad_x, bad_t in ((np.zeros(5), 1.0), (x[None, :], 1.0), (x, float("nan"))):
        with pytest.raises(ValueError, match="shape|finite time"):
            ctrl(bad_t, bad_x)
    assert ctrl.stats["calls"] == 0 and ctrl.stats["fallbacks"] == 0
    ctrl(1.0, x)
    assert not ctrl.info["fallback"]
    ctrl.qp_data()  # a QP was solved: its data are there
    zero_quat = x.copy()
    zero_quat[3:7] = 0.0
    u = ctrl(1.05, zero_quat)
    assert ctrl.info["fallback"] and "x[3:7]" in ctrl.info["error"]
    np.testing.assert_array_equal(ctrl._u_applied, u)
    ctrl.reset()
    with pytest.raises(RuntimeError, match="no QP"):
        ctrl.qp_data()


def test_tvlqr_fallback_never_asks_the_qp_tracker(vehicle, reference, tvlqr):
    class Refuses:
        info: dict = {}

        def __call__(self, t, x):
            raise AssertionError("the QP tracker was asked although fallback='tvlqr'")

    ctrl = NMPC(vehicle, reference, DT, tvlqr=tvlqr, fallback="tvlqr", qp_tracker=Refuses(), max_iter=1,
                max_iter_in=1, eps_abs=1e-12)
    t = 1.0
    x = vehicle.integrate(reference.state(t), _perturbation(1.0))
    u = ctrl(t, x)
    assert ctrl.info["fallback_to"] == "tvlqr"
    np.testing.assert_allclose(u, np.clip(tvlqr(t, x), vehicle.limits.u_lower, vehicle.limits.u_upper))


@pytest.mark.slow
def test_rti_iterated_to_convergence_equals_ipopt(vehicle, reference, tvlqr):
    """Two solvers of the same NLP: the RTI's SQP iterated at one time (Gauss-Newton steps,
    converging to the same KKT point: the residuals are small near the reference) and IPOPT
    (exact Hessian, to convergence) give the same first input.  Short horizon (N = 5) so
    that IPOPT's exact Hessian through CasADi's virtual machine stays cheap."""
    x = vehicle.integrate(reference.state(1.0), _perturbation(0.5))
    rti = NMPC(vehicle, reference, DT, horizon=5, tvlqr=tvlqr, fallback="tvlqr", cold_iterations=12, eps_abs=1e-10)
    ipopt = NMPC(vehicle, reference, DT, horizon=5, tvlqr=tvlqr, fallback="tvlqr", solver="ipopt")
    u_rti, u_ipopt = rti(1.0, x), ipopt(1.0, x)
    assert rti.info["status"] == "solved" and ipopt.info["status"] == "ipopt:Solve_Succeeded"
    # the start (0.19 m off) is where the pseudo-Huber bends: the reweighting matters
    assert rti.position_weights(_perturbation(0.5)[None])[0] < 0.75
    # Gauss-Newton converges to the KKT point of the same NLP only up to the residual-weighted
    # curvature it leaves out; measured difference ~1e-4 of the input range
    tol = 1e-3 * np.abs(vehicle.limits.u_upper).max()
    np.testing.assert_allclose(u_rti, u_ipopt, atol=tol)
    # and the comparison can fail: the quadratic cost's NMPC is elsewhere
    quad = NMPC(vehicle, reference, DT, horizon=5, tvlqr=tvlqr, fallback="tvlqr", cold_iterations=12,
                eps_abs=1e-10, huber_position=None)
    assert np.abs(quad(1.0, x) - u_ipopt).max() > 10 * tol


def _pseudo_huber_stage(e, Q, kappa):
    """The stage cost of the module docstring, written out: ``kappa^2 (sqrt(1 + s^2/kappa^2) - 1)
    + 1/2 r' Q_rr r`` with ``s^2 = p' Q_pp p``."""
    s2 = e[:3] @ Q[:3, :3] @ e[:3]
    return kappa ** 2 * (np.sqrt(1.0 + s2 / kappa ** 2) - 1.0) + 0.5 * e[3:] @ Q[3:, 3:] @ e[3:]


def test_position_weights_give_the_pseudo_huber_gradient_and_a_majorizing_curvature(nmpc):
    """IRLS: ``rho Q e`` (the reweighted Gauss-Newton gradient) is the pseudo-Huber stage
    cost's gradient (central differences), and ``rho Q`` lies above its Hessian (a majorizer,
    so the reweighted step does not overshoot); at zero error ``rho = 1`` (the TVLQR's cost)."""
    rng = np.random.default_rng(7)
    Q, kappa = nmpc.Q, nmpc.huber_position
    assert kappa == 4.0 and nmpc.position_weights(np.zeros((1, 16)))[0] == 1.0
    h = 1e-6
    for scale in (0.01, 0.2, 2.0):  # within, near and far beyond the 0.2 m threshold
        e = rng.standard_normal(16) * np.r_[np.full(3, scale), np.full(13, 0.1)]
        rho = nmpc.position_weights(e[None])[0]
        W = Q.copy()
        W[:3, :3] *= rho
        fd = np.array([(_pseudo_huber_stage(e + h * d, Q, kappa) - _pseudo_huber_stage(e - h * d, Q, kappa)) / (2 * h)
                       for d in np.eye(16)])
        np.testing.assert_allclose(W @ e, fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())
        hp = 1e-4
        hess = np.array([[(_pseudo_huber_stage(e + hp * (a + b), Q, kappa) - _pseudo_huber_stage(e + hp * (a - b), Q, kappa)
                           - _pseudo_huber_stage(e - hp * (a - b), Q, kappa) + _pseudo_huber_stage(e - hp * (a + b), Q, kappa))
                          / (4 * hp * hp) for b in np.eye(16)[:3]] for a in np.eye(16)[:3]])
        assert np.linalg.eigvalsh(W[:3, :3] - 0.5 * (hess + hess.T)).min() > -1e-6 * np.abs(Q[:3, :3]).max()
    # far out the pull is bounded: |rho Q_pp p| -> kappa sqrt(q) for Bryson's isotropic Q_pp
    p = np.r_[10.0, 0.0, 0.0, np.zeros(13)]
    assert nmpc.position_weights(p[None])[0] * Q[0, 0] * 10.0 == pytest.approx(kappa * np.sqrt(Q[0, 0]), rel=1e-3)


def _random_parametric_qp(rng, n=8, m=14, npar=3):
    """A strictly convex QP with two-sided, one-sided and infinite bounds, parametrized as the
    NMPC's: ``g = g0 + G p``, bounds ``l0 - W p, u0 - W p``; ``W = C V`` keeps it feasible
    (``y = -V p`` is) for every ``p``."""
    L = rng.standard_normal((n, n))
    H = L @ L.T + n * np.eye(n)
    C = rng.standard_normal((m, n))
    l0 = -np.abs(rng.standard_normal(m)) * 0.3
    u0 = np.abs(rng.standard_normal(m)) * 0.3
    l0[:3] = -np.inf
    u0[3:5] = np.inf
    return H, rng.standard_normal(n) * 3.0, C, l0, u0, rng.standard_normal((n, npar)), C @ rng.standard_normal((n, npar))


def _proxsuite_solve(H, g, C, lo, hi):
    qp = proxqp.dense.QP(H.shape[0], 0, C.shape[0])
    qp.settings.eps_abs, qp.settings.eps_rel = 1e-11, 0.0
    qp.settings.eps_primal_inf = qp.settings.eps_dual_inf = 1e-14  # feasible by construction
    qp.settings.check_duality_gap = True
    qp.init(H=H, g=g, C=C, l=lo, u=hi)
    qp.solve()
    assert qp.results.info.status == proxqp.PROXQP_SOLVED
    return qp.results.x.copy(), qp.results.z.copy()


def test_active_set_sensitivity_is_the_parametric_qp_solution_in_its_critical_region():
    """Two solvers of the same parametric QP: the affine law on the active set at p = 0 equals
    proxsuite's solution at small p (same active set) and refuses a p where the active set
    changed (there proxsuite's solution differs from the extrapolated law)."""
    from deepleng_ctrl.control.nmpc import active_set_sensitivity

    rng = np.random.default_rng(3)
    inside = refused = 0
    for _ in range(20):
        H, g0, C, l0, u0, G, W = _random_parametric_qp(rng)
        y0, z0 = _proxsuite_solve(H, g0, C, l0, u0)
        sens = active_set_sensitivity(H, C, g0, l0, u0, G, W, z0, tol=1e-9)
        assert sens is not None
        np.testing.assert_allclose(sens.y0, y0, atol=1e-8)
        assert np.any(sens.rows.size)  # constraints are active: a real test of the law
        for scale in (1e-3, 3.0):
            p = scale * rng.standard_normal(G.shape[1])
            y, z = _proxsuite_solve(H, g0 + G @ p, C, l0 - W @ p, u0 - W @ p)
            ys, zs = sens.evaluate(p)
            if ys is not None:
                inside += 1
                np.testing.assert_allclose(ys, y, atol=1e-7)
                np.testing.assert_allclose(zs, z, atol=1e-6 * max(1.0, np.abs(z).max()))
            else:
                refused += 1
                assert np.abs(sens.extrapolate(p)[0] - y).max() > 1e-7
    assert inside >= 20 and refused >= 5


def test_sensitivity_feedback_equals_a_full_solve(vehicle, reference):
    """Closed loop under tight limits: the steps whose input came from the prepared solution
    moved to the measured state (``qp_path == "sensitivity"``) solve their QP (a cold, tight
    proxsuite solve of the same QP gives the same point), the others were solved in the
    feedback; both paths occur, and the inputs equal those of ``feedback="solve"`` on the
    same states."""
    tight = _tight(vehicle)
    ctrl = NMPC(tight, reference, DT, eps_abs=1e-8, fallback="tvlqr")
    solve = NMPC(tight, reference, DT, eps_abs=1e-8, fallback="tvlqr", feedback="solve")
    assert ctrl.feedback == "sensitivity" and solve.feedback == "solve"
    plant = _offset_plant(tight, reference)
    paths, worst, active = [], 0.0, 0
    for i in range(16):
        t = i * DT
        u = ctrl(t, plant.state())
        u_solve = solve(t, plant.state())
        assert not ctrl.info["fallback"] and ctrl.info["status"] == "solved"
        paths.append(ctrl.info["qp_path"])
        np.testing.assert_allclose(u, u_solve, atol=1e-4 * 50.0)
        assert solve.info["qp_path"] == "solve" and solve.info["polished"]
        if i >= 2:
            qs = solve.qp_data()  # the feedback's solve, polished on its active set: exact KKT too
            stat = qs["H"] @ qs["y"] + qs["g"] + qs["C"].T @ qs["z"]
            assert np.abs(stat).max() < 1e-8 * max(1.0, np.abs(qs["g"]).max())
            q = ctrl.qp_data()
            y = _cold_solve(q)
            worst = max(worst, float(np.abs(y - q["y"]).max() / max(1.0, np.abs(y).max())))
            stat = q["H"] @ q["y"] + q["g"] + q["C"].T @ q["z"]  # exact KKT on the sensitivity path
            if paths[-1] == "sensitivity":
                assert np.abs(stat).max() < 1e-8 * max(1.0, np.abs(q["g"]).max())
                active += int(np.any(np.abs(q["z"]) > 1e-6))
        plant.advance(plant.saturate(u), None, 10)
    assert worst < 1e-4
    assert "sensitivity" in paths[2:] and active > 0


def test_sensitivity_feedback_solves_when_the_active_set_changes(vehicle, reference):
    """A measured state far from the predicted one (a kick after the preparation) leaves the
    prepared active set's region: the feedback solves the QP (warm-started) and gets the QP's
    solution."""
    tight = _tight(vehicle)
    ctrl = NMPC(tight, reference, DT, eps_abs=1e-8, fallback="tvlqr")
    x = reference.state(1.0)
    ctrl(1.0, x)
    kick = np.r_[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.3, -0.3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, -1.0]
    ctrl(1.0 + DT, tight.integrate(ctrl.plan()[0][0], kick))
    assert ctrl.info["qp_path"] == "solve" and ctrl.info["status"] == "solved" and ctrl.info["polished"]
    q = ctrl.qp_data()
    np.testing.assert_allclose(q["y"], _cold_solve(q), atol=1e-4 * max(1.0, np.abs(q["y"]).max()))
    stat = q["H"] @ q["y"] + q["g"] + q["C"].T @ q["z"]
    assert np.abs(stat).max() < 1e-8 * max(1.0, np.abs(q["g"]).max()) and np.any(np.abs(q["z"]) > 1e-6)


def test_set_input_limits_bounds_the_plan_and_keeps_solving(vehicle, reference):
    """After ``set_input_limits`` with a 45 N thrust limit (both directions) the NMPC's own
    commands (before any clipping) stay within it on a run that asks for more (1 m off, 25 deg
    off in heading: the unrestricted NMPC commands more than 50 N), and every QP is solved."""
    scen = sim.Scenario("off", initial_offset=(-1.0, 0.8, 0.0, 0.0, 0.0, 0.44) + (0.0,) * 10)
    free = NMPC(vehicle, reference, DT, fallback="tvlqr")
    res = sim.simulate(vehicle, free, reference, scen, seed=0, duration=2.0)
    assert max(abs(d["u_nmpc"][0]) for d in res.info if "u_nmpc" in d) > 50.0  # the run asks for more
    ctrl = NMPC(vehicle, reference, DT, fallback="tvlqr")
    lo, hi = vehicle.limits.u_lower.copy(), vehicle.limits.u_upper.copy()
    lo[0], hi[0] = -45.0, 45.0
    ctrl.set_input_limits(lo, hi)
    ctrl.reset()  # a new run starts with the vehicle's box: a told one is forgotten
    np.testing.assert_array_equal(ctrl._u_hi, vehicle.limits.u_upper)
    told = sim.Scenario("off_told", initial_offset=scen.initial_offset, thrust_limit_schedule=((0.0, 45.0),),
                        thrust_limit_reported=True)  # the loop tells the NMPC 45 N at t = 0
    res = sim.simulate(vehicle, ctrl, reference, told, seed=0, duration=2.0)
    infos = [d for d in res.info if "u_nmpc" in d]
    assert infos and not any(d["fallback"] for d in infos)
    assert all(d["status"] == "solved" for d in infos)
    f = np.abs([d["u_nmpc"][0] for d in infos])
    assert f.max() <= 45.0 + 1e-6 and f.max() > 44.0  # on the new limit, not beyond
    assert np.all(np.abs(res.log.u[:-1, 0]) <= 45.0 + 1e-9)
    # changed limits between two calls: the next step is prepared again with them
    ctrl.set_input_limits(vehicle.limits.u_lower, vehicle.limits.u_upper)
    ctrl(2.0, res.log.x[-1])
    assert ctrl.info["late"] and ctrl.info["status"] == "solved"
    for bad_lo, bad_hi, what in ((lo[:2], hi, "shape"), (lo, np.r_[np.inf, hi[1:]], "finite"),
                                 (hi, lo, "lower < upper")):
        with pytest.raises(ValueError, match=what):
            ctrl.set_input_limits(bad_lo, bad_hi)


def test_adapt_leaves_out_what_is_not_an_nmpc_parameter(vehicle, reference):
    """An estimate with a CG shift (the filter estimates one): the NMPC takes the current and
    the factors and leaves the shift out, instead of raising."""
    from deepleng_ctrl.control.nmpc_model import params_vector
    from deepleng_ctrl.estimation import Estimate

    ctrl = NMPC(vehicle, reference, DT, fallback="tvlqr")
    est = Estimate(t=0.0, x=reference.state(0.0), current=np.array([0.03, 0.0, 0.0]),
                   params={"damping_scale": 1.2, "com_shift": (0.002, 0.0, 0.0)})
    ctrl.adapt(est)
    np.testing.assert_array_equal(ctrl.p, params_vector(vehicle, (0.03, 0.0, 0.0), {"damping_scale": 1.2}))
    with pytest.raises(ValueError, match="model rebuild"):
        ctrl.set_params(params={"com_shift": (0.002, 0.0, 0.0)})


def test_condense_affine_is_the_recursions_prediction():
    """``M_j [1; dx_0; dU]`` of :func:`condense_affine` equals rolling the affine recursion
    ``dx_{j+1} = gap_j + A_j dx_j + B_j du_j`` forward, and its blocks are
    ``qp_tracker.condense``'s ``Phi, Gamma`` (two implementations)."""
    from deepleng_ctrl.control.nmpc import condense_affine
    from deepleng_ctrl.control.qp_tracker import condense

    rng = np.random.default_rng(11)
    n, nx, nu = 7, 5, 2
    A = rng.standard_normal((n, nx, nx)) * 0.6
    B, gap = rng.standard_normal((n, nx, nu)), rng.standard_normal((n, nx))
    M = condense_affine(A, B, gap)
    assert M.shape == (n, nx, 1 + nx + n * nu)
    phi, gamma = condense(A, B)
    np.testing.assert_allclose(M[:, :, 1:1 + nx], phi, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(M[:, :, 1 + nx:], gamma, rtol=1e-13, atol=1e-13)
    dx0, dU = rng.standard_normal(nx), rng.standard_normal(n * nu)
    dx = dx0
    for j in range(n):
        dx = gap[j] + A[j] @ dx + B[j] @ dU[nu * j:nu * (j + 1)]
        np.testing.assert_allclose(M[j] @ np.r_[1.0, dx0, dU], dx, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="gap"):
        condense_affine(A, B, gap[:-1])


def _random_linearization(vehicle, ctrl, reference, rng):
    """The NMPC's linearization about the reference perturbed at every node (tick 7)."""
    nodes, h, xr, ur = ctrl._grid(7)
    N = ctrl.horizon
    xb = np.vstack([reference.state(7 * DT), xr])
    for j in range(N + 1):
        xb[j] = vehicle.integrate(xb[j], _perturbation(0.3) * rng.uniform(-1.0, 1.0, 16))
    ub = ur + rng.normal(0.0, [3.0, 0.05, 0.05], (N, 3))
    return ctrl._linearize(xb, ub, h, xr), nodes, h, ur


def _stagewise_condensed(ctrl, lin, nodes, h, ur, ub):
    """The condensed QP of ``NMPC._condensed`` written as the stage-wise sums it stands for
    (``qp_tracker.condense`` for Phi, Gamma; ``c`` rolled out): ``(Hm, g0, G, M)``."""
    from deepleng_ctrl.control.qp_tracker import condense

    N, n_u = ctrl.horizon, ctrl.n_u
    phi, gamma = condense(lin["A"], lin["B"])
    w = h / DT
    Rbar = np.kron(np.diag(w), ctrl.R)
    H_ref, G_ref, g_ref = Rbar.copy(), np.zeros((n_u, 16)), Rbar @ (ub - ur).reshape(-1)
    M = np.zeros((N, 16, 17 + n_u))
    c = np.zeros(16)
    for j in range(N):
        c = lin["gap"][j] + lin["A"][j] @ c
        M[j, :, 0], M[j, :, 1:17], M[j, :, 17:] = c, phi[j], gamma[j]
        Jj, ej = lin["J"][j], lin["e"][j]
        if j < N - 1:  # a stage: Q with its position block reweighted for the pseudo-Huber
            Wj = w[j + 1] * ctrl.Q.copy()
            if ctrl.huber_position is not None:
                s2 = ej[:3] @ ctrl.Q[:3, :3] @ ej[:3]
                Wj[:3, :3] /= np.sqrt(1.0 + s2 / ctrl.huber_position ** 2)
        else:
            Wj = ctrl._terminal_weight(int(nodes[-1]))
        Qt = Jj.T @ Wj @ Jj
        H_ref += gamma[j].T @ Qt @ gamma[j]
        G_ref += gamma[j].T @ Qt @ phi[j]
        g_ref += gamma[j].T @ (Qt @ c + Jj.T @ Wj @ ej)
    return 0.5 * (H_ref + H_ref.T), g_ref, G_ref, M


def test_condensed_qp_is_the_stage_wise_cost_and_the_rolled_out_constraints(vehicle, reference, nmpc):
    """The condensed QP built in one stacked product equals the stage-wise sums it stands for:
    ``H = sum_j Gamma_j' Qt_j Gamma_j + kron(diag w, R)``, ``G = sum Gamma_j' Qt_j Phi_j``,
    ``g0 = sum Gamma_j' (Qt_j c_j + qt_j) + Rbar (ub - ur)``; and the QP's rows, multiplied back
    by their norms, are the input steps and the soft limits on the nodes rolled out through
    the linearized dynamics (random guess off the reference, random ``dx_0``, ``dU``, slacks)."""
    rng = np.random.default_rng(5)
    ctrl = nmpc
    lin, nodes, h, ur = _random_linearization(vehicle, ctrl, reference, rng)
    N, n_u, n = ctrl.horizon, ctrl.n_u, ctrl.n
    Hm, g0, G, M = ctrl._condensed(lin, nodes, h, ur, lin["ub"])
    H_ref, g_ref, G_ref, M_ref = _stagewise_condensed(ctrl, lin, nodes, h, ur, lin["ub"])
    assert np.abs(M - M_ref).max() <= 1e-12 * np.abs(M_ref).max()
    for got, want in ((Hm, H_ref), (G, G_ref), (g0, g_ref)):
        assert np.abs(got - want).max() <= 1e-10 * np.abs(want).max()
    np.testing.assert_array_equal(Hm, Hm.T)

    q = ctrl._qp_data(lin, nodes, h, ur)
    C, W, l0, u0 = q["C"], q["W"], q["l0"], q["u0"]
    np.testing.assert_allclose(np.linalg.norm(C, axis=1), 1.0, rtol=1e-12)
    y = np.r_[rng.standard_normal(n_u), np.abs(rng.standard_normal(4))]
    dx0 = 0.01 * rng.standard_normal(16)
    dU = q["dT"] @ y[:n_u]
    np.testing.assert_allclose(q["H"], np.diag(np.r_[np.ones(n_u), np.full(4, ctrl._w2)]))
    # inputs: row i is z_i = dU_i / D_i scaled; its bounds the box about the guess
    d = ctrl._d_all
    s_in = np.linalg.norm(q["dT"] / d[:, None], axis=1)  # the norms of the rows of T (z = T y)
    np.testing.assert_allclose((C[:n_u] @ y) * s_in, dU / d, rtol=1e-9, atol=1e-9 * np.abs(dU / d).max())
    box_lo = (np.tile(vehicle.limits.u_lower, N) - lin["ub"].reshape(-1)) / d
    np.testing.assert_allclose(l0[:n_u] * s_in, box_lo, rtol=1e-12, atol=1e-12)
    # soft rows: node x_j = xb_j (+) dX_j, dX rolled out through the linearized dynamics
    dx, dX = dx0, []
    for j in range(N):
        dx = lin["gap"][j] + lin["A"][j] @ dx + lin["B"][j] @ dU[3 * j:3 * j + 3]
        dX.append(dx)
    soft = np.array([lin["xb"][j][[7, 8, 15, 16]] + dX[j - 1][[6, 7, 14, 15]] for j in ctrl.soft_steps])
    ns = ctrl.n_soft
    up, lo = slice(n, n + ns), slice(n + ns, C.shape[0])
    r_up = -1.0 / C[up, n_u:].sum(axis=1)  # the slack's coefficient is -1 / norm (upper), +1 / norm (lower)
    r_lo = 1.0 / C[lo, n_u:].sum(axis=1)
    s_rep = np.tile(y[n_u:], ctrl.soft_steps.size)
    hi_lim = np.tile(np.r_[vehicle.limits.angle_upper, vehicle.limits.rate], ctrl.soft_steps.size)
    lo_lim = np.tile(np.r_[vehicle.limits.angle_lower, -vehicle.limits.rate], ctrl.soft_steps.size)
    # upper: x - s <= hi  <=>  (C y + W dx0) r <= u0 r with u0 r = hi - (xb + c)
    np.testing.assert_allclose(r_up * (C[up] @ y + W[up] @ dx0 - u0[up]), soft.reshape(-1) - s_rep - hi_lim,
                               atol=1e-9)
    np.testing.assert_allclose(r_lo * (C[lo] @ y + W[lo] @ dx0 - l0[lo]), soft.reshape(-1) + s_rep - lo_lim,
                               atol=1e-9)


def test_active_set_sensitivity_with_a_stated_diagonal_hessian_is_the_checked_one():
    """Stating ``H = diag(h)`` (what the NMPC does for its whitened QP) gives the law of the
    general path (checked diagonal) and of the Cholesky path (the same H handed as dense
    with a rounding-level off-diagonal entry), on random parametric QPs."""
    from deepleng_ctrl.control.nmpc import active_set_sensitivity

    rng = np.random.default_rng(8)
    for _ in range(5):
        _, g0, C, l0, u0, G, W = _random_parametric_qp(rng)
        hd = rng.uniform(0.5, 3.0, C.shape[1])
        H = np.diag(hd)
        _, z0 = _proxsuite_solve(H, g0, C, l0, u0)
        stated = active_set_sensitivity(H, C, g0, l0, u0, G, W, z0, tol=1e-9, hessian_diagonal=hd)
        checked = active_set_sensitivity(H, C, g0, l0, u0, G, W, z0, tol=1e-9)
        Hd = H.copy()
        Hd[0, 1] = Hd[1, 0] = 1e-300  # not diagonal: the Cholesky path
        dense = active_set_sensitivity(Hd, C, g0, l0, u0, G, W, z0, tol=1e-9)
        assert stated is not None and checked is not None and dense is not None and stated.rows.size
        for other, tol in ((checked, 0.0), (dense, 1e-10)):
            np.testing.assert_allclose(stated.y0, other.y0, rtol=0, atol=tol)
            np.testing.assert_allclose(stated.Sy, other.Sy, rtol=0, atol=tol)
            np.testing.assert_allclose(stated.Sz, other.Sz, rtol=0, atol=tol * max(1.0, np.abs(other.Sz).max()))


def test_phase_times_account_for_the_step(vehicle, reference, nmpc):
    """``info["phase_cpu_time"]``: every phase of a warm step is there and they add up to the
    step's CPU time (what bench/bench_nmpc.py reports per phase)."""
    ctrl = nmpc
    ctrl.reset()
    x = reference.state(1.0)
    for i in range(3):
        ctrl(1.0 + i * DT, x)
    info = ctrl.info
    assert not info["cold"] and not info["late"] and info["status"] == "solved"
    ph = info["phase_cpu_time"]
    assert {"feedback", "store", "shift", "linearize", "condense", "qp_update", "qp_solve", "sensitivity"} <= set(ph)
    assert all(v >= 0.0 for v in ph.values())
    assert abs(sum(ph.values()) - info["step_cpu_time"]) <= 1e-3 + 0.05 * info["step_cpu_time"]
    ctrl.reset()


def test_closed_loop_commands_equal_those_of_the_stagewise_condensing(vehicle, reference):
    """Two implementations of the condensing in closed loop: the NMPC as built and the same
    NMPC condensing with the stage-wise sums (:func:`_stagewise_condensed`) give the same
    commands to 1e-8 on every step of a short run under tight limits (active constraints)."""
    import types

    tight = _tight(vehicle)
    fast = NMPC(tight, reference, DT, fallback="tvlqr")
    slow = NMPC(tight, reference, DT, fallback="tvlqr")
    slow._condensed = types.MethodType(_stagewise_condensed, slow)
    plant = _offset_plant(tight, reference)
    active = 0
    for i in range(12):
        t = i * DT
        u, u_ref = fast(t, plant.state()), slow(t, plant.state())
        assert fast.info["status"] == slow.info["status"] == "solved"
        np.testing.assert_allclose(u, u_ref, rtol=0, atol=1e-8)
        active += int(np.any(np.abs(fast.qp_data()["z"]) > 1e-6))
        plant.advance(plant.saturate(u), None, 10)
    assert active > 0
