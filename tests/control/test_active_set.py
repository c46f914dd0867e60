"""Tests of the active-set polish (deepleng_ctrl.control.active_set.polish_qp) and of what it
is for: QP-tracker runs that repeat bit for bit whatever proxsuite's last digit."""

import numpy as np
import pytest

from deepleng_ctrl import sim
from deepleng_ctrl.control.active_set import polish_qp
from deepleng_ctrl.control.qp_tracker import QPTracker

DT, N = 0.05, 20


@pytest.fixture(scope="module")
def reference(vehicle):
    return sim.smooth_reference(vehicle, duration=6.0)


@pytest.fixture(scope="module")
def tight(vehicle):
    return vehicle.modified(limits=vehicle.limits.replace(thrust=(0.0, 50.0), rate=(0.8, 0.8)))


@pytest.fixture(scope="module")
def solved(tight, reference):
    """A QP tracker step far off the reference (the limits bind), solved to proxsuite's
    default 1e-5: its QP data and proxsuite's raw solution."""
    mpc = QPTracker(tight, reference, DT, N)
    k = 30
    x = tight.integrate(mpc.lin.x[k], np.r_[-0.5, 0.3, -0.2, 0.0, 0.0, 0.1, 0.15, -0.15, np.zeros(8)])
    mpc(float(mpc.lin.times[k]), x)
    assert mpc.info["status"] == "solved" and mpc.info["polished"]
    res = mpc.qp.results
    return mpc, mpc.qp_data(), res.x.copy(), res.z.copy()


def _kkt_residual(d, y, z) -> float:
    """max of the stationarity, primal violation and complementarity residuals."""
    cy = d["C"] @ y
    stat = d["H"] @ y + d["g"] + d["C"].T @ z
    primal = np.maximum(np.maximum(d["l"] - cy, cy - d["u"]), 0.0)
    gap_u = np.where(np.isfinite(d["u"]), d["u"] - cy, 0.0)
    gap_l = np.where(np.isfinite(d["l"]), cy - d["l"], 0.0)
    comp = np.maximum(z, 0.0) * gap_u - np.minimum(z, 0.0) * gap_l
    return float(max(np.abs(stat).max(), primal.max(), np.abs(comp).max()))


def test_the_polished_solution_meets_the_kkt_conditions_to_rounding(solved):
    mpc, d, y_raw, z_raw = solved
    raw = _kkt_residual(d, y_raw, z_raw)
    y, z = polish_qp(d["H"], d["g"], d["C"], d["l"], d["u"], z_raw, 1e-5)
    exact = _kkt_residual(d, y, z)
    scale = 1.0 + np.abs(d["g"]).max() + np.abs(z).max()
    assert exact < 1e-12 * scale, (exact, scale)
    assert exact < 1e-3 * raw, (exact, raw)  # proxsuite's was tolerance-sized
    big = np.abs(z_raw) > 1e-8 * np.abs(z_raw).max()
    assert big.sum() >= 4 and np.array_equal(z != 0.0, big)  # proxsuite's active set, kept
    assert np.abs(y - y_raw).max() < 1e-3  # the same solution, sharpened
    # the tracker used the polished solution (its plan is the polished one's)
    assert np.array_equal(mpc.plan().ravel(), d["plan_offset"] + d["plan_map"] @ y)
    # the stated diagonal Hessian (the tracker's fast path) gives the checked one's numbers
    y_d, z_d = polish_qp(d["H"], d["g"], d["C"], d["l"], d["u"], z_raw, 1e-5, hessian_diagonal=np.diag(d["H"]))
    assert np.allclose(y_d, y, rtol=0, atol=1e-13) and np.allclose(z_d, z, rtol=0, atol=1e-9)


def test_the_polish_depends_on_the_active_set_only(solved):
    """Multipliers that differ in their last digits (as proxsuite's do between QP objects)
    give the same solution bit for bit."""
    _, d, _, z_raw = solved
    rng = np.random.default_rng(3)
    ref = polish_qp(d["H"], d["g"], d["C"], d["l"], d["u"], z_raw, 1e-5)
    for _ in range(5):
        z = z_raw * (1.0 + 1e-9 * rng.standard_normal(z_raw.shape))
        z[np.abs(z_raw) < 1e-12] = 1e-15 * rng.standard_normal(int(np.sum(np.abs(z_raw) < 1e-12)))
        y2, z2 = polish_qp(d["H"], d["g"], d["C"], d["l"], d["u"], z, 1e-5)
        assert np.array_equal(y2, ref[0]) and np.array_equal(z2, ref[1])


def test_a_wrong_active_set_is_not_polished(solved):
    """Releasing a binding row (its multiplier set to zero) moves the solution across it:
    the polish refuses, and the caller keeps its own solution."""
    _, d, _, z_raw = solved
    active = np.flatnonzero(np.abs(z_raw) > 1e-3 * np.abs(z_raw).max())
    assert active.size
    for i in active[:3]:
        z = z_raw.copy()
        z[i] = 0.0
        assert polish_qp(d["H"], d["g"], d["C"], d["l"], d["u"], z, 1e-5) is None
    # a not positive definite Hessian: no polish
    h_bad = d["H"].copy()
    h_bad[0, 0] = -1.0
    assert polish_qp(h_bad, d["g"], d["C"], d["l"], d["u"], z_raw, 1e-5) is None


def test_qp_tracker_runs_repeat_bit_for_bit_on_any_qp_object(tight, reference):
    """Eight trackers (eight proxsuite workspaces at different addresses) on the same closed
    loop whose limits bind give the same commands bit for bit.  Without the polish, two of
    eight differed by 1e-13 N on this run when this test was written."""
    scen = sim.Scenario("offset", initial_offset=(-0.6, 0.4, -0.3, 0.0, 0.0, 0.15, 0.2, -0.2) + (0.0,) * 8)
    runs, keep = [], []
    for i in range(8):
        keep.append(np.zeros(3 * i + 1))  # move the next tracker's allocations
        mpc = QPTracker(tight, reference, DT, N)
        res = sim.simulate(tight, mpc, reference, scen, seed=0, duration=4.0)
        assert mpc.stats["unpolished"] == 0 and mpc.stats["fallbacks"] == 0
        runs.append(res.log.extra["u_cmd"])
    assert max(int(r["iterations"]) for r in res.info) > 3  # proxsuite iterated: the limits bind
    for r in runs[1:]:
        assert np.array_equal(r, runs[0])


def test_unpolished_tracker_keeps_proxsuites_solution(tight, reference):
    mpc = QPTracker(tight, reference, DT, N, polish=False)
    k = 30
    x = tight.integrate(mpc.lin.x[k], np.r_[-0.5, 0.3, -0.2, 0.0, 0.0, 0.1, 0.15, -0.15, np.zeros(8)])
    mpc(float(mpc.lin.times[k]), x)
    assert mpc.info["status"] == "solved" and not mpc.info["polished"]
    d = mpc.qp_data()
    assert np.array_equal(mpc.plan().ravel(), d["plan_offset"] + d["plan_map"] @ mpc.qp.results.x)


def test_a_multiplier_on_an_infinite_bound_is_not_an_active_row(solved):
    """proxsuite can return a small multiplier of the wrong side on a row whose bound there
    is infinite (a slack's ``s >= 0`` row, ``u = inf``): that row cannot be active, and the
    polish is the same as without it."""
    _, d, _, z_raw = solved
    ref = polish_qp(d["H"], d["g"], d["C"], d["l"], d["u"], z_raw, 1e-5)
    rows = np.flatnonzero(~np.isfinite(d["u"]) & (np.abs(z_raw) < 1e-12))
    assert rows.size
    z = z_raw.copy()
    z[rows[0]] = 1e-3 * np.abs(z_raw).max()  # "upper side" of a row without an upper bound
    y2, z2 = polish_qp(d["H"], d["g"], d["C"], d["l"], d["u"], z, 1e-5)
    assert np.array_equal(y2, ref[0]) and np.array_equal(z2, ref[1])


def test_wrong_side_multipliers_on_both_infinite_sides_are_dropped_without_a_warning(solved):
    """Two such multipliers at once, one on a row without an upper bound and one on a row
    without a lower bound: both are left out (the polish is the one without them), and no
    ``inf + -inf`` reaches numpy (it warned in a study's log)."""
    import warnings

    _, d, _, z_raw = solved
    ref = polish_qp(d["H"], d["g"], d["C"], d["l"], d["u"], z_raw, 1e-5)
    small = np.abs(z_raw) < 1e-12
    no_upper = np.flatnonzero(~np.isfinite(d["u"]) & small)
    no_lower = np.flatnonzero(~np.isfinite(d["l"]) & small)
    assert no_upper.size and no_lower.size
    z = z_raw.copy()
    z[no_upper[0]] = 1e-3 * np.abs(z_raw).max()
    z[no_lower[0]] = -1e-3 * np.abs(z_raw).max()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        y2, z2 = polish_qp(d["H"], d["g"], d["C"], d["l"], d["u"], z, 1e-5)
    assert np.array_equal(y2, ref[0]) and np.array_equal(z2, ref[1])


def test_a_qp_without_inequality_rows_is_its_unconstrained_minimizer():
    """``min 1/2 y'Hy + g'y`` with no rows: the polish returns ``-H^-1 g`` (it raised on the
    empty row set)."""
    H = np.array([[2.0, 0.5], [0.5, 1.0]])
    g = np.array([1.0, -1.0])
    y, z = polish_qp(H, g, np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0), 1e-9)
    np.testing.assert_allclose(H @ y, -g, atol=1e-12)
    assert z.shape == (0,)
