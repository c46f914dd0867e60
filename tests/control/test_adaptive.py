"""Adaptive trackers (deepleng_ctrl.control.adaptive): offset-free tracking of a steady
current, bumpless re-planning hand-over, rejected estimates, agreement with the
non-adaptive trackers, the charged-latency worker."""

import math
import time

import numpy as np
import pytest

from deepleng_ctrl.control.adaptive import (AdaptiveQPTracker, AdaptiveTVLQR, LatencyWorker, check_estimate,
                                            consistent_feedforward, remaining)
from deepleng_ctrl.control.qp_tracker import QPTracker
from deepleng_ctrl.control.tvlqr import TVLQR
from deepleng_ctrl.estimation import Estimate
from deepleng_ctrl.sim import Scenario, simulate, smooth_reference, trim_reference

CURRENT = Scenario("current_steady_test", current_speed=0.1)  # as current_steady: 0.1 m/s, random direction
SEED = 3


@pytest.fixture(scope="module")
def cruise(vehicle):
    return trim_reference(vehicle, thrust=30.0, duration=10.0)


@pytest.fixture(scope="module")
def current_runs(vehicle, cruise):
    """TVLQR and tvlqr_adaptive (the navigation filter fed by full-state readings, re-planning)
    on a steady cross current."""
    tv = TVLQR(vehicle, cruise, 0.05)
    adaptive = AdaptiveTVLQR(vehicle, cruise, 0.05, tracker=tv)
    plain = simulate(vehicle, tv, cruise, CURRENT, seed=SEED)
    runs = [simulate(vehicle, adaptive, cruise, CURRENT, seed=SEED) for _ in range(2)]
    return plain, runs, adaptive


def test_offset_free_tracking_of_a_steady_current(current_runs):
    plain, (run, _), adaptive = current_runs
    e_plain = plain.metrics["final_position_error"]
    e_adapt = run.metrics["final_position_error"]
    # the non-adaptive tracker is pushed off by the current; a physical bound for the adaptive
    # one: less than the current carries the vehicle in two control periods (0.1 m/s x 0.1 s)
    assert e_plain > 0.05
    assert e_adapt < 0.1 * 2 * 0.05, (e_adapt, e_plain)
    assert e_adapt < 0.2 * e_plain
    st = adaptive.stats
    assert st["replans"] >= 3 and st["replan_failures"] == 0 and st["rejected_estimates"] == 0


def test_replanned_run_is_reproducible(current_runs):
    _, (a, b), adaptive = current_runs
    assert adaptive.stats["overruns"] == 0  # within the budget, so the run cannot depend on load
    np.testing.assert_array_equal(a.log.x, b.log.x)
    np.testing.assert_array_equal(a.log.extra["u_cmd"], b.log.extra["u_cmd"])


def _switch_jumps(res):
    """Largest input change at the steps where a new tracker was adopted, and elsewhere."""
    u = res.log.extra["u_cmd"][:-1]
    plan = res.log.extra["info_plan"][:-1]
    du = np.abs(np.diff(u, axis=0)) / np.array([70.0, 10.0, 10.0])  # per unit of each limit
    switch = np.diff(plan) > 0
    return du[switch].max(axis=1), du[~switch].max(axis=1)


def test_replanning_hands_over_without_a_jump(vehicle, cruise, current_runs):
    _, (run, _), _ = current_runs
    at_switch, elsewhere = _switch_jumps(run)
    assert at_switch.size >= 3
    # no switch moves the command more than the largest ordinary step-to-step change
    assert at_switch.max() <= elsewhere.max() + 1e-12, (at_switch, elsewhere.max())


def test_bumpless_transfer_to_a_different_tracker(vehicle, cruise):
    """The switch itself: a tracker of a reference with 10 N more thrust is adopted; the first
    command equals the last one, the new tracker's own command is reached after blend_time
    (without the transfer the command would jump by 10 N)."""
    ctrl = AdaptiveTVLQR(vehicle, cruise, 0.05, replan=False, blend_time=0.5)
    x = cruise.state(1.0)
    assert ctrl.adapt(_estimate(1.0, x))
    u_prev = ctrl(1.0, x)
    pushed = type(cruise)(cruise.t, cruise.x, cruise.u + np.array([10.0, 0.0, 0.0]))
    other = TVLQR(vehicle, pushed, 0.05)
    ctrl._adopt({"tracker": other, "reference": pushed, "plan": (pushed, {}, None), "params": {},
                 "current": np.zeros(3)})
    u = [ctrl(1.05 + 0.05 * k, cruise.state(1.05 + 0.05 * k)) for k in range(12)]
    np.testing.assert_allclose(u[0], u_prev, atol=1e-12)
    assert abs(other(1.05, cruise.state(1.05))[0] - u_prev[0] - 10.0) < 1e-6  # what a raw switch would do
    steps = np.abs(np.diff(np.array(u)[:, 0]))
    assert steps.max() <= 10.0 * 0.05 / 0.5 + 1e-9  # spread linearly over blend_time
    np.testing.assert_allclose(u[-1], other(1.05 + 0.55, cruise.state(1.6)), atol=1e-12)


def _estimate(t, x, current=(0.0, 0.0, 0.0), **params):
    return Estimate(t=t, x=x, current=np.array(current, dtype=float), params=params)


def test_a_nan_estimate_is_rejected_and_counted(vehicle, cruise):
    ctrl = AdaptiveTVLQR(vehicle, cruise, 0.05, replan=False)
    x = cruise.state(0.0)
    assert ctrl.adapt(_estimate(0.0, x))
    u0 = ctrl(0.0, x)
    bad_x = x.copy()
    bad_x[9] = np.nan
    assert not ctrl.adapt(_estimate(0.05, bad_x))
    assert not ctrl.adapt(_estimate(0.05, x, current=(np.nan, 0.0, 0.0)))
    assert not ctrl.adapt(_estimate(0.05, x, damping_scale=-1.0))
    assert ctrl.stats["rejected_estimates"] == 3
    held = ctrl(0.05, bad_x)  # a non-finite state: the last command is held, counted
    np.testing.assert_array_equal(held, u0)
    assert ctrl.stats["held_steps"] == 1
    assert np.all(np.isfinite(ctrl(0.1, cruise.state(0.1))))
    assert "state" in check_estimate(_estimate(0.0, bad_x)) and check_estimate(_estimate(0.0, x)) == ""


def test_check_estimate_names_each_bad_parameter(cruise):
    """Scalar parameters (checked as floats) and array ones (as arrays) get the same verdicts."""
    x = cruise.state(0.0)
    assert check_estimate(_estimate(0.0, x, damping_scale=0.8, com_shift=(0.0, 0.0, 0.003))) == ""
    assert check_estimate(_estimate(0.0, x, damping_scale=np.float64(0.8))) == ""
    for value in (float("nan"), (1.0, float("inf"), 1.0), np.array([np.nan])):
        assert "damping_scale" in check_estimate(_estimate(0.0, x, damping_scale=value)) and "finite" in \
            check_estimate(_estimate(0.0, x, damping_scale=value))
    for value in (0.0, -0.5, np.float64(-0.5)):
        assert "must be > 0" in check_estimate(_estimate(0.0, x, added_mass_scale=value))
    for value in ((1.0, 0.0, 1.0), np.array([1.0, 1.0])):  # Vehicle.modified takes one factor
        assert "added_mass_scale has shape" in check_estimate(_estimate(0.0, x, added_mass_scale=value))
    assert check_estimate(_estimate(0.0, x, com_shift=(0.0, -0.003, 0.0))) == ""  # not a scale: may be negative
    bad_q = x.copy()
    bad_q[3:7] *= 1.01
    assert "quaternion norm" in check_estimate(_estimate(0.0, bad_q))
    # what a job or the NMPC would raise on later is refused here, by name
    assert "fluid_density = -5.0 must be > 0" in check_estimate(_estimate(0.0, x, fluid_density=-5.0))
    assert "damping_scale = 'a' is not a number" in check_estimate(_estimate(0.0, x, damping_scale="a"))
    assert "'thrust_scale' is not one of" in check_estimate(_estimate(0.0, x, thrust_scale=1.0))
    assert "com_shift has shape ()" in check_estimate(_estimate(0.0, x, com_shift=0.003))
    assert "damping_scale has shape (3,)" in check_estimate(_estimate(0.0, x, damping_scale=(1.0, 1.0, 1.0)))
    assert "not a mapping" in check_estimate(Estimate(t=0.0, x=x, params=[("damping_scale", 1.0)]))
    assert "covariance of shape (2, 2)" in check_estimate(Estimate(t=0.0, x=x, cov=np.eye(2),
                                                                   names=("px", "py", "pz")))
    assert check_estimate(Estimate(t=0.0, x=x, cov=np.eye(3), names=("px", "py", "pz"))) == ""


def test_the_last_rejection_is_the_newest_and_bad_options_are_named(vehicle, cruise):
    ctrl = AdaptiveTVLQR(vehicle, cruise, 0.05, replan=False)
    x = cruise.state(0.0)
    bad_x = x.copy()
    bad_x[9] = np.nan
    assert not ctrl.adapt(_estimate(0.0, bad_x))
    assert not ctrl.adapt(_estimate(0.05, x, damping_scale=-1.0))
    assert ctrl.stats["last_rejection"] == "parameter damping_scale = -1.0 must be > 0"
    tv = TVLQR(vehicle, cruise, 0.1)
    with pytest.raises(ValueError, match=r"tracker.dt = 0.1 differs from dt = 0.05"):
        AdaptiveTVLQR(vehicle, cruise, 0.05, tracker=tv, replan=False)
    for bad in (0.0, -0.05, float("nan")):
        with pytest.raises(ValueError, match="dt must be a finite number > 0"):
            AdaptiveTVLQR(vehicle, cruise, bad, tracker=tv, replan=False)
    with pytest.raises(ValueError, match=r"retry_margin must be None or in \[replan_margin, 1\]"):
        AdaptiveTVLQR(vehicle, cruise, 0.05, replan=False, replan_margin=0.9, retry_margin=0.5)


def test_the_switch_interval_is_short_while_any_job_runs():
    """Two workers' overlapping jobs: the first to end leaves the interval short for the
    other; the default comes back when none runs."""
    import sys
    import threading

    default = sys.getswitchinterval()
    a, b = LatencyWorker(0.0), LatencyWorker(0.0)
    go_a, go_b = threading.Event(), threading.Event()
    a.submit(lambda: go_a.wait(5.0), 0.0)
    b.submit(lambda: go_b.wait(5.0), 0.0)
    assert sys.getswitchinterval() < default
    go_a.set()
    a.drain()
    assert sys.getswitchinterval() < default  # b still runs
    go_b.set()
    b.drain()
    assert sys.getswitchinterval() == default


def test_without_a_replan_the_feedforward_follows_the_newest_estimate(vehicle, cruise):
    """Each re-synthesis on the rest of the plan makes its feedforward consistent with the
    estimated plant from the plan itself: after a second estimate the feedforward is that of
    the second plant, not the first's (it kept the first's once a segment was adopted)."""
    ctrl = AdaptiveTVLQR(vehicle, cruise, 0.05, replan=False, latency=0.1)

    def fly(t0, t1, **params):
        t = t0
        while t < t1 - 1e-9:
            ctrl.adapt(_estimate(t, cruise.state(t), **params))
            ctrl(t, cruise.state(t))
            t = round(t + 0.05, 10)

    fly(0.0, 1.0, damping_scale=1.3)
    first = ctrl._tracked.input(3.0).copy()
    fly(1.0, 2.0, damping_scale=1.6)
    assert ctrl.stats["adopted"] >= 2
    t_a = ctrl._tracked.t0
    from deepleng_ctrl.control.adaptive import quantize_params

    plant = vehicle.modified(**quantize_params({"damping_scale": 1.6}))  # the worker's model grid
    want = consistent_feedforward(plant, remaining(cruise, t_a), None, vehicle)
    np.testing.assert_allclose(ctrl._tracked.input(3.0), want.input(3.0), rtol=1e-9, atol=1e-9)
    assert ctrl._tracked.input(3.0)[0] > first[0] + 5.0  # more drag: more thrust


def _assert_same_commands(vehicle, ref, adaptive, plain, *, steps, sigma, seed, atol):
    """Both controllers, reset, on the same seeded states near ``ref`` (tangent noise ``sigma``);
    the adaptive one fed the true nominal estimate (zero current): equal commands."""
    rng = np.random.default_rng(seed)
    plain.reset()
    adaptive.reset()
    for k in range(steps):
        t = 0.05 * k
        x = vehicle.integrate(ref.state(t), rng.normal(0.0, sigma, 16))
        assert adaptive.adapt(_estimate(t, x))
        np.testing.assert_allclose(adaptive(t, x), plain(t, x), rtol=0, atol=atol)


@pytest.mark.parametrize("kind", ["tvlqr", "mpc"])
def test_with_the_nominal_model_the_adaptive_tracker_is_its_counterpart(vehicle, kind):
    ref = smooth_reference(vehicle, 3.0)
    tv = TVLQR(vehicle, ref, 0.05)
    if kind == "tvlqr":
        plain, adaptive = tv, AdaptiveTVLQR(vehicle, ref, 0.05, replan=False)
    else:
        plain = QPTracker(vehicle, ref, dt=0.05, horizon=20, tvlqr=tv)
        adaptive = AdaptiveQPTracker(vehicle, ref, 0.05, 20, replan=False)  # its own, independent build
    _assert_same_commands(vehicle, ref, adaptive, plain, steps=40, sigma=0.05, seed=7, atol=1e-9)
    assert adaptive.stats["adopted"] == 0  # nothing moved: no re-synthesis


def test_consistent_feedforward_is_exact_on_the_planned_model(vehicle):
    ref = smooth_reference(vehicle, 2.0)
    same = consistent_feedforward(vehicle, ref, None, vehicle)
    np.testing.assert_allclose(same.u, ref.u, atol=1e-9)
    assert same.metadata["feedforward_residual"] < 1e-8
    # a heavier-damped plant needs more thrust along a forward cruise
    cruise = trim_reference(vehicle, thrust=30.0, duration=4.0)
    draggy = consistent_feedforward(vehicle.modified(damping_scale=1.3), cruise, None, vehicle)
    assert np.all(draggy.u[:, 0] > cruise.u[:, 0] + 1.0)


def test_remaining_keeps_the_reference(vehicle):
    ref = smooth_reference(vehicle, 2.0)
    seg = remaining(ref, 0.73)
    for t in (0.73, 0.9, 1.5, 2.0, 2.4):
        np.testing.assert_allclose(seg.state(t), ref.state(t), atol=1e-12)
        np.testing.assert_allclose(seg.input(t), ref.input(t), atol=1e-12)
    with pytest.raises(ValueError, match="outside"):
        remaining(ref, 2.0)


def _burn(seconds):
    t0 = time.thread_time()
    while time.thread_time() - t0 < seconds:
        pass
    return "done"


def test_latency_worker_charges_the_budget_and_counts_overruns():
    w = LatencyWorker(0.5)
    w.submit(lambda: _burn(0.01), 1.0)
    assert w.poll(1.45) is None  # before t_request + L: never, however early it finished
    assert w.poll(1.5) == "done" and not w.busy
    job = w.stats["jobs"][-1]
    assert not job["overrun"] and job["t_usable"] == 1.5 and w.stats["overruns"] == 0
    w = LatencyWorker(0.01)
    w.submit(lambda: _burn(0.05), 2.0)
    assert w.poll(2.02) is None  # over budget: usable only after its compute time
    cpu = w._future.result()[2]
    assert w.poll(2.0 + cpu + 1e-6) == "done"
    assert w.stats["overruns"] == 1 and w.stats["jobs"][-1]["overrun"]
    w.submit(lambda: 1 / 0, 3.0)
    assert w.poll(3.1) is None and "ZeroDivisionError" in w.stats["jobs"][-1]["error"]
    with pytest.raises(ValueError):
        LatencyWorker(math.nan)
    w.close()


def test_quantized_parameters_share_a_model():
    from deepleng_ctrl.control.adaptive import quantize_params

    a = quantize_params({"damping_scale": 1.2034, "added_mass_scale": 0.7, "buoyancy_scale": 1.00305})
    b = quantize_params({"damping_scale": 1.2041, "added_mass_scale": 0.7001, "buoyancy_scale": 1.00308})
    assert a == b  # within one cell
    assert abs(a["damping_scale"] / 1.2034 - 1.0) <= 0.01 + 1e-12  # half a 2 % step at most
    assert abs(a["buoyancy_scale"] - 1.00305) <= 1e-4 + 1e-12
    assert quantize_params({"damping_scale": 1.0}) == {"damping_scale": 1.0}


def test_replans_pass_the_estimated_factors_to_one_nlp(vehicle, cruise):
    """The re-planning NLP takes the factors as parameters: a fluid density folds into the
    buoyancy factor, a CG shift is left to the tracker's model; the NLP is built once."""
    ctrl = AdaptiveTVLQR(vehicle, cruise, 0.05, replan=True)
    rho0 = vehicle.hydro.fluid_density
    got = ctrl._plan_params({"added_mass_scale": 1.2, "damping_scale": 0.8, "buoyancy_scale": 1.001,
                             "fluid_density": 1.01 * rho0, "com_shift": (0.002, 0.0, 0.0)})
    assert got == pytest.approx({"added_mass_scale": 1.2, "damping_scale": 0.8, "buoyancy_scale": 1.001 * 1.01})
    assert ctrl._plan_params({}) == {}
    nlp = ctrl._planner
    assert nlp is not None and nlp.vehicle is vehicle


def test_a_reported_thrust_drop_is_used_by_the_tracker_and_the_next_replan(vehicle, cruise):
    """Told a 25 N limit: the running QP tracker and every adopted one get the box, a job is
    requested at once, and the re-plan's thrust limit is the told one times the margin.
    Being told the vehicle's own box changes nothing."""
    ctrl = AdaptiveQPTracker(vehicle, cruise, 0.05, 20)
    lo, hi = vehicle.limits.u_lower.copy(), vehicle.limits.u_upper.copy()
    ctrl.set_input_limits(lo, hi)
    assert ctrl._u_box is None and not ctrl._limits_changed
    lo[0], hi[0] = max(lo[0], -25.0), 25.0
    drop = Scenario("drop", thrust_limit_schedule=((1.0, 25.0),), thrust_limit_reported=True)
    res = simulate(vehicle, ctrl, cruise, drop, seed=0, duration=4.0)
    assert res.status == "ok"
    np.testing.assert_array_equal(ctrl._u_box[1], hi)
    assert ctrl._inner._u_hi[0] == 25.0  # the tracker in use at the end was told
    requests = [j["t_request"] for j in ctrl.stats["jobs"]]
    # asked as soon as the worker was free after the drop (the periodic request would be at 2.0 s)
    assert any(1.0 - 1e-9 <= t < 2.0 - 1e-9 for t in requests), requests
    man = ctrl._replan_maneuver(res.log.x[-1], 2.0, None, ctrl._u_box)
    assert man.limits.thrust[1] == pytest.approx(25.0 * ctrl.replan_margin)
    assert np.all(np.abs(res.log.u[res.log.t >= 1.0 - 1e-9, 0]) <= 25.0 + 1e-9)  # the plant's limit, applied
    with pytest.raises(ValueError, match="lower < upper"):
        ctrl.set_input_limits(hi, lo)


def test_nmpc_adaptive_with_the_nominal_model_is_the_nmpc(vehicle):
    """nmpc_adaptive on the nominal model, zero current, no re-planning: the plain NMPC's
    commands; an estimate's factors become the running NMPC's parameters at once (a CG shift,
    not an NMPC parameter, is left out)."""
    from deepleng_ctrl.control.adaptive import AdaptiveNMPC
    from deepleng_ctrl.control.nmpc import NMPC
    from deepleng_ctrl.control.nmpc_model import params_vector

    ref = smooth_reference(vehicle, 3.0)
    tv = TVLQR(vehicle, ref, 0.05)
    plain = NMPC(vehicle, ref, 0.05, tvlqr=tv, fallback="tvlqr")
    adaptive = AdaptiveNMPC(vehicle, ref, 0.05, replan=False)  # its own, independent build
    _assert_same_commands(vehicle, ref, adaptive, plain, steps=20, sigma=0.02, seed=11, atol=1e-8)
    assert adaptive.stats["adopted"] == 0 and adaptive.info["fallback"] is False
    x = ref.state(1.0)
    assert adaptive.adapt(_estimate(1.0, x, current=(0.05, -0.02, 0.0), damping_scale=1.3, added_mass_scale=0.8,
                                    com_shift=(0.001, 0.0, 0.0)))
    np.testing.assert_array_equal(adaptive._inner.p, params_vector(vehicle, (0.05, -0.02, 0.0),
                                                                   {"damping_scale": 1.3, "added_mass_scale": 0.8}))
    # a new run forgets the last run's estimate (campaign workers reuse controllers): a run
    # whose first estimate is rejected flies the model it was built with
    adaptive.reset()
    np.testing.assert_array_equal(adaptive._inner.p, params_vector(vehicle, None, None))
    plain.set_params(current=(0.1, 0.0, 0.0))
    plain.reset()
    np.testing.assert_array_equal(plain.p, params_vector(vehicle, None, None))


def test_nmpc_adaptive_jobs_build_nmpcs_on_the_compiled_nominal_model(vehicle, cruise):
    """A job's tracker is an NMPC of the job's reference on the nominal vehicle's compiled
    model (nothing compiled in the worker) with the estimate's factors as parameters, the
    estimated model's TVLQR as terminal cost and QP tracker as fallback; a job without a new
    plan adopts nothing (the running NMPC follows the estimate itself)."""
    from deepleng_ctrl.control.adaptive import AdaptiveNMPC, remaining
    from deepleng_ctrl.control.nmpc import NMPC
    from deepleng_ctrl.control.qp_tracker import QPTracker

    ctrl = AdaptiveNMPC(vehicle, cruise, 0.05, replan=False)
    # its re-plans have 40 knots (the other adaptive trackers' 20; class docstring), and a
    # caller's count is kept
    assert ctrl.knots == AdaptiveNMPC.DEFAULT_KNOTS == 40
    assert AdaptiveNMPC(vehicle, cruise, 0.05, replan=False, knots=25).knots == 25
    base = ctrl._inner
    snap = {"t": 1.0, "x": cruise.state(1.0), "current": np.array([0.05, 0.0, 0.0]),
            "params": {"damping_scale": 1.3}, "inner": base, "tracked": cruise, "plan": (cruise, {}, None),
            "t_a": 2.5, "u_box": None}
    out = ctrl._job(snap)
    assert out["tracker"] is None and out["reference"] is cruise
    ctrl._adopt(out)
    assert ctrl._inner is base and ctrl.stats["adopted"] == 0 and not ctrl._moved(
        _estimate(1.0, snap["x"], current=(0.05, 0.0, 0.0), damping_scale=1.3))
    model, _ = ctrl._model({"damping_scale": 1.3})
    seg = remaining(cruise, 2.5)
    new = ctrl._synthesize(model, seg, snap["current"], {"damping_scale": 1.3, "com_shift": (0.001, 0.0, 0.0)})
    assert isinstance(new, NMPC) and new.model is base.model and new.vehicle is vehicle
    assert isinstance(new._qp_tracker, QPTracker) and new._qp_tracker.vehicle is model
    assert new.p[4] == pytest.approx(1.3) and new.p[0] == pytest.approx(0.05)
    x = cruise.state(2.5)
    new.reset()
    u = new(2.5, x)
    assert np.all(np.isfinite(u)) and not new.info["fallback"]


def test_a_replan_that_ends_off_the_goal_is_not_adopted(vehicle, cruise, monkeypatch):
    """A re-plan whose own end misses the reference's final position by more than
    max_plan_miss is recorded and not adopted: the QP tracker of the rest of the tracked
    reference is re-synthesized on the estimated model instead; one within it is adopted."""
    ctrl = AdaptiveQPTracker(vehicle, cruise, 0.05, 20, max_plan_miss=0.25)
    snap = {"t": 1.0, "x": cruise.state(1.0), "current": np.zeros(3), "params": {"damping_scale": 1.2},
            "inner": ctrl._inner, "tracked": cruise, "plan": (cruise, {}, None), "t_a": 2.5, "u_box": None}

    def plan_ending(offset):
        return lambda *a, **k: _plan_ending(cruise, 2.5, offset)

    monkeypatch.setattr(ctrl, "_replan", plan_ending(1.0))
    out = ctrl._job(snap)
    assert not out["replanned"] and out["rejected_plan"]["miss"] == pytest.approx(1.0)
    assert out["rejected_plan"]["retry_miss"] == pytest.approx(1.0)  # retried on the full limits: no better
    np.testing.assert_allclose(out["reference"].x[-1, :3], cruise.x[-1, :3])
    ctrl._adopt(out)
    assert ctrl.stats["replans"] == 0 and ctrl.stats["adopted"] == 1 and len(ctrl.stats["rejected_plans"]) == 1
    monkeypatch.setattr(ctrl, "_replan", plan_ending(0.1))
    out = ctrl._job(snap)
    assert out["replanned"] and "rejected_plan" not in out
    with pytest.raises(ValueError, match="max_plan_miss"):
        AdaptiveQPTracker(vehicle, cruise, 0.05, 20, max_plan_miss=-1.0)


def _plan_ending(traj, t_a: float, offset: float):
    """The rest of ``traj`` from ``t_a``, its end moved ``offset`` [m] along world x."""
    seg = remaining(traj, t_a)
    x = seg.x.copy()
    x[:, 0] += np.linspace(0.0, offset, len(seg.t))
    return type(seg)(seg.t, x, seg.u, metadata=dict(seg.metadata))


def test_a_replan_off_the_goal_is_retried_on_the_full_limits(vehicle, cruise, monkeypatch):
    """A re-plan that ends off the goal is solved again within retry_margin of the limits,
    warm-started from the first plan, and that one is adopted when it ends on the goal;
    without a retry margin it is rejected after the first solve."""
    snap = {"t": 1.0, "x": cruise.state(1.0), "current": np.zeros(3), "params": {"damping_scale": 1.2},
            "t_a": 2.5, "u_box": None, "tracked": cruise, "plan": (cruise, {}, None)}
    calls = []

    def replan(model, params, current, snap_, start, *, margin=None, warm=None):
        calls.append((margin, warm, start))
        return _plan_ending(cruise, 2.5, 0.1 if margin == 1.0 else 1.0)

    ctrl = AdaptiveQPTracker(vehicle, cruise, 0.05, 20)
    monkeypatch.setattr(ctrl, "_replan", replan)
    out = ctrl._job({**snap, "inner": ctrl._inner})
    assert out["replanned"] and "rejected_plan" not in out
    assert out["retried_plan"]["first_miss"] == pytest.approx(1.0) and out["retried_plan"]["miss"] == pytest.approx(0.1)
    (m1, w1, s1), (m2, w2, s2) = calls
    assert m1 is None and w1 is None and m2 == 1.0 and s2 is s1  # one predicted start for both solves
    first = _plan_ending(cruise, 2.5, 1.0)
    assert w2.t[0] == pytest.approx(0.0)  # the warm start's times count from t_a, as the planner's
    np.testing.assert_allclose(w2.x, first.x)
    np.testing.assert_allclose(out["reference"].x[-1, 0], cruise.x[-1, 0] + 0.1)
    ctrl._adopt(out)
    assert ctrl.stats["replans"] == 1 and len(ctrl.stats["retried_plans"]) == 1 and not ctrl.stats["rejected_plans"]

    calls.clear()
    off = AdaptiveQPTracker(vehicle, cruise, 0.05, 20, retry_margin=None)
    monkeypatch.setattr(off, "_replan", replan)
    out = off._job({**snap, "inner": off._inner})
    assert not out["replanned"] and "retry_miss" not in out["rejected_plan"] and len(calls) == 1

    # the re-plan's limits: replan_margin (0.9) of the plant's, the retry's the full ones
    x_a = cruise.state(2.5)
    thrust = np.asarray(vehicle.limits.thrust, dtype=float)
    np.testing.assert_allclose(ctrl._replan_maneuver(x_a, 2.5, None).limits.thrust, 0.9 * thrust)
    full = ctrl._replan_maneuver(x_a, 2.5, None, margin=1.0).limits
    np.testing.assert_allclose(full.thrust, thrust)
    np.testing.assert_allclose(full.angle_upper, vehicle.limits.angle_upper)
    for bad in (0.0, 1.5, float("nan")):
        with pytest.raises(ValueError, match="retry_margin"):
            AdaptiveQPTracker(vehicle, cruise, 0.05, 20, retry_margin=bad)


def test_a_told_box_does_not_outlive_its_run(vehicle, cruise):
    """A controller reused for another run (as a campaign does) starts it with the vehicle's
    own limits: reset() forgets a box told in the last run, for the QP tracker and for an
    adaptive tracker and the tracker it runs."""
    lo, hi = vehicle.limits.u_lower.copy(), vehicle.limits.u_upper.copy()
    lo[0], hi[0] = -25.0, 25.0
    qp = QPTracker(vehicle, cruise, dt=0.05, horizon=20)
    adaptive = AdaptiveQPTracker(vehicle, cruise, 0.05, 20, replan=False)
    for ctrl in (qp, adaptive):
        ctrl.set_input_limits(lo, hi)
        ctrl.reset()
    np.testing.assert_array_equal(qp._u_hi, vehicle.limits.u_upper)
    assert adaptive._u_box is None and not adaptive._limits_changed
    np.testing.assert_array_equal(adaptive._inner._u_hi, vehicle.limits.u_upper)
    x = cruise.state(0.0)
    fresh = QPTracker(vehicle, cruise, dt=0.05, horizon=20)
    np.testing.assert_allclose(qp(0.0, x), fresh(0.0, x), rtol=0, atol=1e-9)


def test_a_replan_off_the_goal_is_adopted_when_clearly_closer_than_the_running_tracker(vehicle, cruise,
                                                                                         monkeypatch):
    """When the re-plan and its retry both miss, the closer of the two is adopted if it ends at
    least max_plan_miss nearer the goal than the running tracker is predicted to (its TVLQR law
    rolled out on the estimated model); else it is rejected, the prediction recorded."""
    snap = {"t": 1.0, "x": cruise.state(1.0), "current": np.zeros(3), "params": {"damping_scale": 1.2},
            "t_a": 2.5, "u_box": None, "tracked": cruise, "plan": (cruise, {}, None)}

    def replan(model, params, current, snap_, start, *, margin=None, warm=None):
        return _plan_ending(cruise, 2.5, 0.6 if margin == 1.0 else 1.0)  # the retry is the closer one

    ctrl = AdaptiveQPTracker(vehicle, cruise, 0.05, 20)
    monkeypatch.setattr(ctrl, "_replan", replan)
    monkeypatch.setattr(ctrl, "_keep_miss", lambda *a: 0.9)
    out = ctrl._job({**snap, "inner": ctrl._inner})
    assert out["replanned"] and "rejected_plan" not in out
    best = out["best_effort_plan"]
    assert best["miss"] == pytest.approx(0.6) and best["first_miss"] == pytest.approx(1.0) and best["keep_miss"] == 0.9
    np.testing.assert_allclose(out["reference"].x[-1, 0], cruise.x[-1, 0] + 0.6)
    ctrl._adopt(out)
    assert ctrl.stats["replans"] == 1 and len(ctrl.stats["best_effort_plans"]) == 1

    monkeypatch.setattr(ctrl, "_keep_miss", lambda *a: 0.8)  # 0.6 + 0.25 > 0.8: not clearly closer
    out = ctrl._job({**snap, "inner": ctrl._inner})
    assert not out["replanned"] and out["rejected_plan"]["keep_miss"] == 0.8
    assert out["rejected_plan"]["retry_miss"] == pytest.approx(0.6)

    rollout = ctrl._rollout

    def diverging(model, current, tv, t, x, t_end, u_box, substeps, **kw):
        if t_end >= cruise.tf - 1e-9:  # the roll-out to the end (not the prediction to t_a)
            raise ValueError("x has non-finite entries")
        return rollout(model, current, tv, t, x, t_end, u_box, substeps, **kw)

    monkeypatch.setattr(ctrl, "_keep_miss", AdaptiveQPTracker._keep_miss.__get__(ctrl))
    monkeypatch.setattr(ctrl, "_rollout", diverging)  # no prediction: nothing adopted on its account
    out = ctrl._job({**snap, "inner": ctrl._inner})
    assert not out["replanned"] and "keep_miss" not in out["rejected_plan"]

    off = AdaptiveQPTracker(vehicle, cruise, 0.05, 20, best_effort=False)
    monkeypatch.setattr(off, "_replan", replan)
    monkeypatch.setattr(off, "_keep_miss", lambda *a: 5.0)
    out = off._job({**snap, "inner": off._inner})
    assert not out["replanned"] and "keep_miss" not in out["rejected_plan"]


def test_the_running_trackers_predicted_end(vehicle, cruise):
    """The prediction of where the running tracker ends: from the reference's own state on the
    model it was built for, its end is the goal; with 40 % more drag the feedback nearly
    catches up on the full thrust, not on a thrust told down to 40 N and then 32 N (the
    cruise needs 30 N nominally)."""
    ctrl = AdaptiveQPTracker(vehicle, cruise, 0.05, 20)
    snap = {"t": 2.0, "x": cruise.state(2.0), "current": np.zeros(3), "params": {}, "inner": ctrl._inner,
            "tracked": cruise, "plan": (cruise, {}, None), "t_a": 2.0, "u_box": None}
    start = (cruise.state(2.0), cruise.input(2.0))
    nominal = ctrl._keep_miss(vehicle, None, snap, start)
    assert nominal < 1e-6
    drag = vehicle.modified(damping_scale=1.4)
    lim = vehicle.limits
    ends = [ctrl._keep_miss(drag, None, {**snap, "u_box": (lim.u_lower, np.r_[cap, lim.u_upper[1:]])}, start)
            for cap in (70.0, 40.0, 32.0)]
    assert 0.0 < ends[0] < 0.1 < ends[1] < ends[2] and ends[2] > 0.5


def test_the_compiled_rollout_is_the_python_one(vehicle, cruise):
    """The roll-outs' compiled RK4 (the NMPC's shooting map with the parameter vector) and the
    Python RK4 on ``Vehicle.modified`` end in the same state (two implementations); a CG shift,
    not a parameter of the compiled map, takes the Python RK4; a non-finite state raises."""
    from deepleng_ctrl.control.adaptive import _rk4

    ctrl = AdaptiveQPTracker(vehicle, cruise, 0.05, 20)
    assert ctrl._step_fun is not None
    kw = {"damping_scale": 1.3, "added_mass_scale": 0.8, "buoyancy_scale": 1.002}
    model = vehicle.modified(**kw)
    cur = np.array([0.05, -0.03, 0.0])
    tv = ctrl._tvlqr_of(ctrl._inner)
    x0 = vehicle.integrate(cruise.state(1.0), 0.02 * np.ones(vehicle.ndx))
    fast = ctrl._rollout(model, cur, tv, 1.0, x0, 3.0, None, 4, params=kw)
    slow = ctrl._rollout(model, cur, tv, 1.0, x0, 3.0, None, 4)
    assert np.linalg.norm(fast[:3] - x0[:3]) > 0.5  # it went somewhere
    np.testing.assert_allclose(fast, slow, rtol=0, atol=1e-9)
    shifted = {"com_shift": (0.0, 0.0, 0.002)}
    m_shift = vehicle.modified(**shifted)
    u = cruise.input(1.0)
    np.testing.assert_array_equal(ctrl._stepper(m_shift, shifted, cur)(x0, u, 0.01), _rk4(m_shift, x0, u, 0.01, cur))
    bad = x0.copy()
    bad[10] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        ctrl._stepper(model, kw, cur)(bad, u, 0.01)


def test_rollouts_keep_the_plants_joint_stops_and_rate_clamps(vehicle, cruise, monkeypatch):
    """A roll-out (the prediction to ``t_a`` and of the running tracker's end) stops the
    thruster joints where the plant does: from a start 0.01 rad inside one stop at +5 rad/s
    and -3 rad/s on the other joint, every control period of 1 s ends inside the stops and
    the rate clamps and the first millisecond moves no joint faster than its clamp, while
    without them the angle passes its stop and the rates stay out; the caller's state is
    untouched."""
    from deepleng_ctrl.control import adaptive

    ctrl = AdaptiveQPTracker(vehicle, cruise, 0.05, 20)
    tv, lim = ctrl._tvlqr_of(ctrl._inner), vehicle.limits
    x0 = cruise.state(1.0).copy()
    x0[7], x0[8] = lim.angle_upper[0] - 0.01, 0.0
    x0[15], x0[16] = 5.0, -3.0
    before = x0.copy()

    def periods():
        x, out = x0, []
        for k in range(20):
            x = ctrl._rollout(vehicle, None, tv, 1.0 + 0.05 * k, x, 1.05 + 0.05 * k, None, 4, params={})
            out.append(x)
        return np.array(out)

    def one_ms():
        return ctrl._rollout(vehicle, None, tv, 1.0, x0, 1.001, None, 1, params={})

    inside, first = periods(), one_ms()
    np.testing.assert_array_equal(x0, before)
    assert np.all(inside[:, 7:9] <= lim.angle_upper + 1e-12) and np.all(inside[:, 7:9] >= lim.angle_lower - 1e-12)
    assert np.all(np.abs(inside[:, 15:17]) <= lim.rate + 1e-12)
    # the first millisecond starts from the clamped rates: no joint moves faster than its clamp
    assert np.all(np.abs(first[15:17]) <= lim.rate) and first[15] > 1.0 and first[16] < -1.0
    assert np.all(np.abs(first[7:9] - x0[7:9]) <= 1e-3 * lim.rate + 1e-15)
    monkeypatch.setattr(adaptive, "integrate_joint_limits", lambda q0, v0, q, v, h, lo, hi, rate: (False, False))
    free, first = periods(), one_ms()
    assert free[:, 7].max() > lim.angle_upper[0] + 0.02 and first[15] > 4.0 and first[16] < -2.5


def test_a_replan_starts_inside_its_own_limits(vehicle, cruise):
    """A tracker flying on the plant's thruster stops starts a re-plan outside 0.9 of them:
    the start's joint angles and rates are projected into the re-plan's limits (nothing else
    moves), and the plan from a start on the stops converges (it was infeasible)."""
    ctrl = AdaptiveQPTracker(vehicle, cruise, 0.05, 20)
    lim = vehicle.limits
    x_a = cruise.state(4.0).copy()
    x_a[7], x_a[8] = lim.angle_upper[0], lim.angle_lower[1]
    x_a[15], x_a[16] = lim.rate[0], -lim.rate[1]
    man = ctrl._replan_maneuver(x_a, 4.0, None)
    m = ctrl.replan_margin
    np.testing.assert_allclose(man.x0[7:9], [m * lim.angle_upper[0], m * lim.angle_lower[1]], rtol=1e-12)
    np.testing.assert_allclose(man.x0[15:17], [m * lim.rate[0], -m * lim.rate[1]], rtol=1e-12)
    keep = np.r_[0:7, 9:15]
    np.testing.assert_allclose(man.x0[keep], x_a[keep], rtol=0, atol=1e-12)
    snap = {"t": 3.0, "x": x_a, "current": np.zeros(3), "params": {}, "inner": ctrl._inner, "tracked": cruise,
            "plan": (cruise, {}, None), "t_a": 4.0, "u_box": None}
    plan = ctrl._replan(vehicle, {}, None, snap, (x_a, cruise.input(4.0)))
    assert plan.t[0] == pytest.approx(4.0) and ctrl._plan_miss(plan) < 0.05


def test_a_replan_keeps_the_tracked_joint_torques_and_does_not_ring(vehicle, cruise):
    """The law at a start whose joints are off commands joint torques of several N m; fixed
    at a re-plan's first knot they forced the trapezoidal plan to alternate the torque's sign
    at every knot (the 0.013 kg m^2 joints).  The first knot takes the tracked plan's joint
    torques, the predicted thrust, and the plan's torques stay at the reference's scale."""
    ctrl = AdaptiveQPTracker(vehicle, cruise, 0.05, 20)
    x_a = cruise.state(3.0).copy()
    x_a[7], x_a[8] = 0.2, -0.2
    u_a = np.array([35.0, -5.0, 5.0])  # a feedback command pulling the joints back
    snap = {"t": 2.0, "x": x_a, "current": np.zeros(3), "params": {}, "inner": ctrl._inner, "tracked": cruise,
            "plan": (cruise, {}, None), "t_a": 3.0, "u_box": None}
    plan = ctrl._replan(vehicle, {}, None, snap, (x_a, u_a))
    torque = plan.u[1:, 1:]  # after the first knot
    flips = np.abs(np.diff(np.sign(torque), axis=0)).sum(axis=0) / 2
    assert np.abs(torque).max() < 0.2 and flips.max() < 0.75 * (len(torque) - 1), (np.abs(torque).max(axis=0), flips)
    np.testing.assert_allclose(plan.u[0, 1:], cruise.input(3.0)[1:], atol=1e-6)
    assert plan.u[0, 0] == pytest.approx(35.0, abs=1e-6)


def _posed_estimate(vehicle, ref, t, p_body_std, yaw):
    """An estimate at ``ref``'s state at ``t``, 0.3 m off in world x and y, yawed by ``yaw``,
    with a diagonal body-frame position covariance ``p_body_std**2`` (the filter's names)."""
    from deepleng_ctrl.estimation.ekf import STATE_NAMES
    from deepleng_ctrl.rotations import rpy_to_quat

    x = ref.state(t)
    x[3:7] = rpy_to_quat(0.0, 0.0, yaw)
    x[:2] += 0.3
    cov = np.eye(16) * 1e-6
    cov[:3, :3] = np.diag(np.asarray(p_body_std, dtype=float) ** 2)
    return Estimate(t=t, x=x, cov=cov, names=STATE_NAMES)


def test_the_plan_prior_is_the_product_of_two_gaussians_in_the_world_frame(vehicle, cruise):
    """position_shrink's ``p_plan + G (p_hat - p_plan)`` against the information-form fusion of
    ``N(p_hat, R P R')`` and ``N(p_plan, s0^2 I)``; an anisotropic body covariance under a
    45 deg yaw catches a body/world frame mix-up."""
    from deepleng_ctrl.control.adaptive import position_shrink
    from deepleng_ctrl.rotations import quat_to_matrix

    est = _posed_estimate(vehicle, cruise, 1.0, (0.3, 0.02, 0.05), math.radians(45.0))
    s0 = 0.1
    gain = position_shrink(est, s0)
    rot = quat_to_matrix(est.x[3:7])
    p_w = rot @ est.cov[:3, :3] @ rot.T
    p_plan = cruise.state(1.0)[:3]
    info = np.linalg.inv(p_w) + np.eye(3) / s0**2
    fused = np.linalg.solve(info, np.linalg.solve(p_w, est.x[:3]) + p_plan / s0**2)
    np.testing.assert_allclose(p_plan + gain @ (est.x[:3] - p_plan), fused, rtol=0, atol=1e-12)
    # along the body x axis (uncertain) the error is mostly dropped, across it (sure) kept
    body_x = rot[:, 0]
    assert body_x @ gain @ body_x < 0.15 and rot[:, 1] @ gain @ rot[:, 1] > 0.95
    wrong = s0**2 * np.linalg.inv(s0**2 * np.eye(3) + est.cov[:3, :3])  # the body block as if world
    assert np.max(np.abs(wrong - gain)) > 0.3


def test_the_plan_prior_is_off_without_a_covariance_or_a_prior(vehicle, cruise):
    from deepleng_ctrl.control.adaptive import position_shrink

    est = _posed_estimate(vehicle, cruise, 1.0, (0.3, 0.3, 0.3), 0.0)
    assert position_shrink(_estimate(1.0, est.x), 0.1) is None  # no covariance (the oracle's)
    assert position_shrink(est, None) is None
    assert position_shrink(Estimate(t=1.0, x=est.x, cov=est.cov, names=("a",) * 16), 0.1) is None
    for bad in (0.0, -0.1, float("nan")):
        with pytest.raises(ValueError, match="plan_prior_std"):
            AdaptiveTVLQR(vehicle, cruise, 0.05, replan=False, plan_prior_std=bad)


def test_the_tracker_does_not_fight_a_position_error_the_filter_is_unsure_of(vehicle, cruise):
    """An estimate 0.3 m off with a 30 m position std: the command is the one for the plan's
    position; with a 1 mm std it is the one for the estimate (the prior then changes nothing)."""
    ctrl = AdaptiveTVLQR(vehicle, cruise, 0.05, replan=False)
    plain = TVLQR(vehicle, cruise, 0.05)
    t = 1.0
    on_plan = cruise.state(t)
    for std, x_expected in ((30.0, None), (1e-3, "estimate")):
        est = _posed_estimate(vehicle, cruise, t, (std, std, std), 0.0)
        est.x[3:7] = on_plan[3:7]
        ctrl.reset()
        assert ctrl.adapt(est)
        x_fed = est.x.copy() if x_expected else np.concatenate([on_plan[:3], est.x[3:]])
        np.testing.assert_allclose(ctrl(t, est.x), plain(t, x_fed), rtol=0, atol=0.05)
        # the jobs' snapshots take the same fused state (a re-plan starts from it)
        np.testing.assert_allclose(ctrl._estimate.x[:3], x_fed[:3], rtol=0, atol=1e-3)
    assert np.linalg.norm(plain(t, est.x) - plain(t, np.concatenate([on_plan[:3], est.x[3:]]))) > 5.0


def test_prior_conflict_is_the_offsets_mahalanobis_distance(vehicle, cruise):
    """``d^2 = e' (s0^2 I + R P R')^-1 e`` from the shrink gain, under a yawed anisotropic
    covariance (a frame mix-up changes it)."""
    from deepleng_ctrl.control.adaptive import position_shrink, prior_conflict
    from deepleng_ctrl.rotations import quat_to_matrix

    est = _posed_estimate(vehicle, cruise, 1.0, (0.3, 0.02, 0.05), math.radians(45.0))
    s0 = 0.2
    rot = quat_to_matrix(est.x[3:7])
    e = est.x[:3] - cruise.state(1.0)[:3]
    direct = e @ np.linalg.solve(s0**2 * np.eye(3) + rot @ est.cov[:3, :3] @ rot.T, e)
    assert prior_conflict(position_shrink(est, s0), s0, e) == pytest.approx(direct, rel=1e-12)
    wrong = e @ np.linalg.solve(s0**2 * np.eye(3) + est.cov[:3, :3], e)  # the body block as if world
    assert direct == pytest.approx(0.18 / 0.13) and abs(wrong - direct) > 1.0  # the offset lies along body x


def test_an_estimate_far_off_its_plan_drops_the_prior_until_a_new_plan(vehicle, cruise):
    """The vehicle 1.8 m off its plan with a 0.3 m position std (a recovery under the ice):
    d^2 = 26 > 11.3, so the tracker acts on the estimate (the prior would have hidden 70 % of
    the offset) for the command and the jobs' snapshots, and keeps doing so until a re-plan
    requested since the conflict is adopted; reset forgets it."""
    ctrl = AdaptiveTVLQR(vehicle, cruise, 0.05, replan=False, blend_time=0.0)  # (no bumpless term to undo)
    plain = TVLQR(vehicle, cruise, 0.05)
    t = 1.0
    far = _posed_estimate(vehicle, cruise, t, (0.3, 0.3, 0.3), 0.0)
    far.x[3:7] = cruise.state(t)[3:7]
    far.x[:2] += 1.0  # 1.3 m in x and y, 1.8 m in all
    assert ctrl.adapt(far)
    np.testing.assert_allclose(ctrl(t, far.x), plain(t, far.x), rtol=0, atol=1e-9)
    assert ctrl.stats["prior_conflicts"] == [t]
    assert ctrl._estimate.x[:3] == pytest.approx(far.x[:3])  # the jobs' snapshot: unfused
    near = _posed_estimate(vehicle, cruise, t, (30.0, 30.0, 30.0), 0.0)  # no conflict by itself
    near.x[3:7] = cruise.state(t)[3:7]
    assert ctrl.adapt(near)
    np.testing.assert_allclose(ctrl(t, near.x), plain(t, near.x), rtol=0, atol=1e-9)  # still dropped

    def adopt(replanned, t_request):
        ctrl._adopt({"params": {}, "current": np.zeros(3), "tracker": TVLQR(vehicle, cruise, 0.05),
                     "reference": cruise, "plan": (cruise, {}, None), "replanned": replanned,
                     "t_request": t_request})

    adopt(False, t)  # a tracker re-synthesized on the old path
    adopt(True, t - 0.5)  # a re-plan from a snapshot taken (fused) before the conflict
    assert ctrl.adapt(near) and ctrl._estimate.x[:3] == pytest.approx(near.x[:3])  # still dropped, snapshot too
    np.testing.assert_allclose(ctrl(t, near.x), plain(t, near.x), rtol=0, atol=1e-9)
    adopt(True, t)  # a plan made from the estimate since the conflict
    assert ctrl.adapt(near)  # tested again, and this estimate is consistent with it
    assert np.linalg.norm(ctrl(t, near.x) - plain(t, near.x)) > 1.0
    ctrl.reset()
    assert ctrl.stats["prior_conflicts"] == [] and not ctrl._prior_dropped
    gateless = AdaptiveTVLQR(vehicle, cruise, 0.05, replan=False, plan_prior_gate=None)
    assert gateless.adapt(far) and gateless.stats["prior_conflicts"] == []
    assert np.linalg.norm(gateless(t, far.x) - plain(t, far.x)) > 1.0
    for bad in (0.0, 1.0, float("nan")):
        with pytest.raises(ValueError, match="plan_prior_gate"):
            AdaptiveTVLQR(vehicle, cruise, 0.05, replan=False, plan_prior_gate=bad)
