"""Closed-loop simulator: integration accuracy, limits, disturbances, divergence, seeds."""

import numpy as np
import pytest

from deepleng_ctrl.sim import (
    DEFAULT_STEP,
    SCENARIOS,
    Scenario,
    attitude_error,
    cruise_at_thrust,
    get_scenario,
    rk4_step,
    simulate,
    trim_reference,
)
from deepleng_ctrl.trajectory import Trajectory
from deepleng_ctrl.control.tvlqr import TVLQR, OpenLoop


class _Const:
    """A controller protocol stub returning a fixed command."""

    name = "const"

    def __init__(self, u, dt=0.05):
        self.u, self.dt, self.info = np.asarray(u, float), dt, {}

    def reset(self):
        self.info = {}

    def __call__(self, t, x):
        self.info = {"calls": 1}
        return self.u.copy()


def test_rk4_reproduces_trim_and_its_orders(vehicle):
    """Exact on a trim; on a turning, accelerating state the error falls 12-40x per halving
    of a large step (the 4th-order velocities dominate) and 4x once the step is small (the
    pose's frozen-frame composition is 2nd order: plant module docstring)."""
    traj = trim_reference(vehicle, 40.0, 5.0, yaw=0.4, position=(1, 2, -3))
    x = traj.x[0]
    for _ in range(500):
        x = rk4_step(vehicle, x, traj.u[0], 0.002)
    assert np.abs(vehicle.difference(traj.state(1.0), x)).max() < 1e-10
    # a turning, accelerating state: error ratio of one step vs two half steps ~ 2^4..2^5
    x0 = vehicle.make_state(quaternion=(0.1, 0.2, 0.3, 0.9), thruster=(0.2, -0.3),
                            linear_velocity=(0.8, 0.1, -0.1), angular_velocity=(0.3, -0.2, 0.4))
    u = np.array([50.0, 0.5, -0.5])
    exact = x0
    for _ in range(64):
        exact = rk4_step(vehicle, exact, u, 0.1 / 64)
    errs = []
    for n in (1, 2, 4):
        x = x0
        for _ in range(n):
            x = rk4_step(vehicle, x, u, 0.1 / n)
        errs.append(np.linalg.norm(vehicle.difference(exact, x)))
    assert 12.0 < errs[0] / errs[1] < 40.0 and 12.0 < errs[1] / errs[2] < 40.0, errs

    def pose_error(n, ref):
        x = x0
        for _ in range(n):
            x = rk4_step(vehicle, x, u, 0.8 / n)
        return np.linalg.norm(vehicle.difference(ref, x)[:6])

    fine = x0
    for _ in range(4096):
        fine = rk4_step(vehicle, fine, u, 0.8 / 4096)
    ratio = pose_error(256, fine) / pose_error(512, fine)
    assert 3.5 < ratio < 5.0, ratio  # 2nd order: 4 per halving
    with pytest.raises(ValueError):
        rk4_step(vehicle, x0, u, -1.0)


def test_cruise_at_thrust_balances_drag(vehicle):
    x, u = cruise_at_thrust(vehicle, 30.0)
    assert 0.5 < x[9] < 1.5 and np.abs(vehicle.dynamics(x, u)[8:]).max() < 1e-9
    x_back, _ = cruise_at_thrust(vehicle, -30.0)
    assert x_back[9] < 0.0


def test_fine_step_convergence(vehicle, smooth, tvlqr):
    """The default 2 ms step agrees with 1 ms on a closed-loop run (the justification for it).
    (Away from actuator-limit events: a rate clamp or angle stop acts at fine-step instants,
    which makes those events first order in the step.)"""
    sc = Scenario("offset", initial_offset=(0.06, -0.03, 0.03, 0.006, 0.01, -0.015) + (0.0,) * 10)
    a = simulate(vehicle, tvlqr, smooth, sc, step=DEFAULT_STEP)
    b = simulate(vehicle, tvlqr, smooth, sc, step=0.001)
    assert a.metrics["rate_clamp_fraction"] == 0.0 and a.metrics["angle_stop_fraction"] == 0.0
    assert a.metrics["fine_step"] == pytest.approx(0.002) and b.metrics["fine_step"] == pytest.approx(0.001)
    diff = max(np.linalg.norm(vehicle.difference(xa, xb)) for xa, xb in zip(a.log.x, b.log.x))
    assert diff < 1e-6, diff


def test_tvlqr_converges_from_initial_offset(vehicle, smooth, tvlqr):
    sc = Scenario("offset", initial_offset=(0.3, -0.3, 0.3, 0.05, 0.05, -0.1) + (0.0,) * 10)
    res = simulate(vehicle, tvlqr, smooth, sc)
    err = res.log.extra["position_error"]
    assert res.status == "ok"
    assert err[0] > 0.5 and res.metrics["final_position_error"] < 0.02
    assert res.metrics["position_error_at_tf"] == pytest.approx(res.metrics["final_position_error"])
    assert res.log.extra["attitude_error"][-1] < np.radians(1.0)
    # the open loop from the same offset stays off (the feedback is doing the work)
    ol = simulate(vehicle, OpenLoop(smooth), smooth, sc)
    assert ol.metrics["final_position_error"] > 10 * res.metrics["final_position_error"]


def test_tvlqr_on_trim_offset_and_constant_current(vehicle):
    traj = trim_reference(vehicle, 40.0, 20.0)
    ctrl = TVLQR(vehicle, traj, 0.05)
    off = (0.0, 0.2, -0.2) + (0.0,) * 13
    res = simulate(vehicle, ctrl, traj, Scenario("o", initial_offset=off))
    assert res.status == "ok" and res.metrics["final_position_error"] < 0.01
    assert res.log.extra["position_error"][0] > 0.25
    # a constant cross current: no integral action, so a steady, bounded lateral offset
    res = simulate(vehicle, ctrl, traj, Scenario("c", current=(0.0, 0.05, 0.0), initial_offset=off))
    err = res.log.x[:, :3] - res.log.extra["x_ref"][:, :3]
    assert res.status == "ok" and 0.05 < err[-1, 1] < 0.3  # pushed downstream (+y), held
    assert np.ptp(err[-100:, 1]) < 2e-3 and abs(err[-1, 2]) < 0.01


def test_nominal_tracking_is_exact(vehicle, smooth, tvlqr):
    res = simulate(vehicle, tvlqr, smooth)
    assert res.metrics["max_position_error"] < 2e-3 and res.metrics["saturated_fraction"] == 0.0
    assert res.log.metadata["kind"] == "simulation" and res.log.metadata["controller"] == "tvlqr"
    assert res.metrics["controller_time_median_ms"] > 0.0
    assert len(res.info) == res.log.n - 1 and "info_k" in res.log.extra


def test_actuator_limits_are_physical(vehicle, smooth):
    ctrl = _Const([500.0, 30.0, -30.0])
    res = simulate(vehicle, ctrl, smooth, duration=2.0)
    lim = vehicle.limits
    assert res.status == "ok"
    assert np.allclose(res.log.u[:-1], [lim.thrust[1], lim.torque[0], -lim.torque[1]])
    assert np.allclose(res.log.extra["u_cmd"][:-1], [500.0, 30.0, -30.0])
    assert res.metrics["saturated_fraction"] == 1.0
    assert np.allclose(res.metrics["max_command_excess"], [430.0, 20.0, 20.0])
    ang = res.log.x[:, 7:9]
    assert np.all(ang <= lim.angle_upper + 1e-12) and np.all(ang >= lim.angle_lower - 1e-12)
    assert np.isclose(ang[-1, 0], lim.angle_upper[0]) and np.isclose(ang[-1, 1], lim.angle_lower[1])
    assert np.all(np.abs(res.log.x[:, 15:17]) <= lim.rate + 1e-12)
    assert res.metrics["angle_stop_fraction"] > 0.5 and res.metrics["rate_clamp_fraction"] > 0.0


def test_divergence_is_reported_not_raised(vehicle, smooth):
    res = simulate(vehicle, OpenLoop(smooth), smooth, Scenario("tight", current=(0.0, 0.5, 0.0),
                                                               divergence_threshold=0.05))
    assert res.status == "diverged" and "position error" in res.message
    assert res.metrics["status"] == "diverged" and res.metrics["simulated_time"] < smooth.duration
    assert res.metrics["max_position_error"] > 0.05
    bad = simulate(vehicle, _Const([np.nan, 0.0, 0.0]), smooth)
    assert bad.status == "diverged" and "controller returned" in bad.message
    assert bad.log.n == 2  # only the initial state


def test_seeds_are_reproducible(vehicle, smooth, tvlqr):
    sc = Scenario("rand", mismatch=0.3, current_speed=0.1, current_ou_sigma=0.05,
                  noise_std=tuple(np.full(16, 0.01)), initial_offset_std=(0.1,) * 3 + (0.0,) * 13)
    a = simulate(vehicle, tvlqr, smooth, sc, duration=3.0, seed=7)
    b = simulate(vehicle, tvlqr, smooth, sc, duration=3.0, seed=7)
    c = simulate(vehicle, tvlqr, smooth, sc, duration=3.0, seed=8)
    assert np.array_equal(a.log.x, b.log.x) and np.array_equal(a.log.extra["x_est"], b.log.extra["x_est"])
    assert a.realization == b.realization and a.realization != c.realization
    assert not np.allclose(a.log.x, c.log.x)
    cur = np.array(a.realization["current"])
    assert cur[2] == 0.0 and np.linalg.norm(cur) == pytest.approx(0.1)
    assert 0.7 <= a.realization["added_mass_scale"] <= 1.3 and 0.7 <= a.realization["damping_scale"] <= 1.3
    # the slowly varying current moves, horizontally
    log_cur = a.log.extra["current"]
    assert np.ptp(log_cur[:, 0]) > 0 and np.all(log_cur[:, 2] == 0.0)


def test_mismatch_changes_the_plant_only(vehicle, smooth):
    sc = Scenario("heavy", added_mass_scale=1.3, damping_scale=0.7)
    real = sc.realize(0)
    plant = sc.plant(vehicle, real)
    assert plant is not vehicle
    assert np.allclose(plant.hydro.added_mass, 1.3 * vehicle.hydro.added_mass)
    assert np.allclose(plant.hydro.quadratic_damping, 0.7 * vehicle.hydro.quadratic_damping)
    # open loop at the reference's own input rate replays it exactly on the nominal plant only
    nominal = simulate(vehicle, OpenLoop(smooth, 0.01), smooth, duration=4.0)
    heavy = simulate(vehicle, OpenLoop(smooth, 0.01), smooth, sc, duration=4.0)
    assert nominal.metrics["final_position_error"] < 3e-3 and heavy.metrics["final_position_error"] > 0.03
    assert SCENARIOS["nominal"].plant(vehicle, SCENARIOS["nominal"].realize(3)) is vehicle


def test_log_round_trip(vehicle, smooth, tvlqr, tmp_path):
    res = simulate(vehicle, tvlqr, smooth, get_scenario("noise"), duration=1.0, seed=2)
    path = res.log.save(tmp_path / "run.npz")
    back = Trajectory.load(path)
    assert back.metadata["kind"] == "simulation" and back.metadata["seed"] == 2
    assert np.array_equal(back.x, res.log.x) and np.array_equal(back.extra["u_cmd"], res.log.extra["u_cmd"])
    assert back.metadata["metrics"]["status"] == "ok"
    with pytest.raises(FileExistsError):
        res.log.save(path)


def test_fluid_density_enters_the_true_buoyancy_surplus(vehicle):
    """The plant's buoyancy is rho g V times its scale: the filter's true theta says so."""
    rho0 = vehicle.hydro.fluid_density
    sc = Scenario("fresh", fluid_density=1000.0, buoyancy_scale=1.002)
    theta = sc.truth_parameters(sc.realize(0), rho0)
    assert theta[2] == pytest.approx(1.002 * 1000.0 / rho0 - 1.0, rel=1e-12)
    plant = sc.plant(vehicle, sc.realize(0))
    assert plant.hydro.buoyancy == pytest.approx((1.0 + theta[2]) * vehicle.hydro.buoyancy, rel=1e-12)  # scale included
    with pytest.raises(ValueError, match="nominal_density"):
        sc.truth_parameters(sc.realize(0))
    for bad in (-1.0, 0.0, float("nan"), "water"):
        with pytest.raises(ValueError, match="Scenario.fluid_density"):
            Scenario(fluid_density=bad)
    with pytest.raises(ValueError, match="initial_offset_std must be >= 0"):
        Scenario(initial_offset_std=[-1.0] + [0.0] * 15)


def test_navigation_log_final_row_and_labels(vehicle, smooth, tvlqr):
    """The log's last x_est is the filter's estimate (not the truth), and the estimator's
    columns are labelled in the metadata."""
    res = simulate(vehicle, tvlqr, smooth, SCENARIOS["europa"], seed=1, duration=1.0)
    log = res.log
    x_est, x = log.extra["x_est"], log.x
    assert np.linalg.norm(x_est[-1, :3] - x[-1, :3]) > 1e-4  # europa starts with a 0.3 m estimate error
    assert np.linalg.norm(x_est[-1, :3] - x_est[-2, :3]) < 0.2  # continuous with the row before
    names = log.metadata["est_names"]
    assert len(names) == log.extra["est_error"].shape[1] and names[:3] == ["px", "py", "pz"]


def test_simulate_takes_a_scenario_name_and_refuses_bad_steps(vehicle, smooth, tvlqr):
    from deepleng_ctrl.sim import Plant, smooth_reference

    by_name = simulate(vehicle, tvlqr, smooth, "current", duration=0.5, seed=1)
    by_object = simulate(vehicle, tvlqr, smooth, SCENARIOS["current"], duration=0.5, seed=1)
    np.testing.assert_array_equal(by_name.log.x, by_object.log.x)
    with pytest.raises(ValueError, match="no_such_scenario"):
        simulate(vehicle, tvlqr, smooth, "no_such_scenario", duration=0.5)
    with pytest.raises(TypeError, match="scenario must be a Scenario"):
        simulate(vehicle, tvlqr, smooth, 3, duration=0.5)
    with pytest.raises(ValueError, match="Plant: fine_step"):
        Plant(vehicle, smooth.x[0], -0.002)
    for kwargs, what in (({"step": 0.0}, "step"), ({"knot_every": 0}, "knot_every"), ({"duration": -1.0}, "duration")):
        with pytest.raises(ValueError, match=f"smooth_reference: {what}"):
            smooth_reference(vehicle, **kwargs)


def test_numeric_info_with_a_value_that_changes_type():
    from deepleng_ctrl.sim.log import _numeric_info

    out = _numeric_info([{"solver": 0, "ok": True}, {"solver": "max_iter"}, {"solver": 2.5, "ok": None}])
    np.testing.assert_array_equal(out["info_solver"], [0.0, np.nan, 2.5])
    np.testing.assert_array_equal(out["info_ok"], [1.0, np.nan, np.nan])


def test_bad_inputs(vehicle, smooth, tvlqr):
    with pytest.raises(ValueError, match="unknown scenario"):
        get_scenario("tsunami")
    with pytest.raises(ValueError, match="mismatch"):
        Scenario(mismatch=1.5)
    with pytest.raises(ValueError, match="noise_std"):
        Scenario(noise_std=(1.0, 2.0))
    with pytest.raises(ValueError, match="duration"):
        simulate(vehicle, tvlqr, smooth, duration=-1.0)
    for seed in (-1, 1.5, None):  # numpy's "expected non-negative integer" named nothing
        with pytest.raises(ValueError, match="seed must be an integer >= 0"):
            simulate(vehicle, tvlqr, smooth, duration=0.1, seed=seed)
    with pytest.raises(ValueError, match="t must be a finite number"):  # was int(NaN)'s message
        tvlqr(float("nan"), smooth.state(0.0))


def test_attitude_error():
    q0 = np.array([0.0, 0.0, 0.0, 1.0])
    q1 = np.array([0.0, np.sin(0.25), 0.0, np.cos(0.25)])
    assert attitude_error(q0, q1) == pytest.approx(0.5)
    assert attitude_error(q1, -q1) == pytest.approx(0.0, abs=1e-7)


def test_integral_tvlqr_rejects_a_constant_current(vehicle):
    from deepleng_ctrl.control.tvlqr import IntegralTVLQR

    traj = trim_reference(vehicle, 40.0, 40.0)
    sc = Scenario("c", current=(0.0, 0.05, 0.0), initial_offset=(0.0, 0.2, -0.2) + (0.0,) * 13)
    plain = simulate(vehicle, TVLQR(vehicle, traj, 0.05), traj, sc)
    ctrl = IntegralTVLQR(vehicle, traj, 0.05)
    assert ctrl.terminal_i["status"] == "stabilizing" and ctrl.K_i.shape == (ctrl.lin.n_knots, 3, 19)
    integ = simulate(vehicle, ctrl, traj, sc)
    assert integ.status == "ok"
    assert plain.metrics["final_position_error"] > 0.05
    assert integ.metrics["final_position_error"] < 0.2 * plain.metrics["final_position_error"]
    z = np.array(integ.info[-1]["integral"])
    assert 0.0 < z[1] < ctrl.integral_limit  # the downstream (+y) error it holds against, unsaturated
    ctrl.reset()
    assert np.all(ctrl._z == 0.0)


# ---------------------------------------------------------------------------- planned maneuvers
_MANEUVERS = ("pole_balancing", "quarter_helix", "steep_elevation_rest", "steep_elevation")


@pytest.fixture(scope="module")
def planned(vehicle):
    """The paper's maneuvers, planned once as the comparison plans them (each maneuver's own
    margins, else the comparison's defaults)."""
    from deepleng_ctrl.studies.compare import DEFAULT_SCHEME, _vehicle_for, plan_references

    refs, _, failed = plan_references(vehicle, _MANEUVERS, scheme=DEFAULT_SCHEME)
    return {name: (_vehicle_for(vehicle, ref), ref) for name, ref in refs.items()}, failed


@pytest.mark.slow
@pytest.mark.parametrize("maneuver", _MANEUVERS)
def test_tvlqr_on_planned_maneuver(planned, maneuver):
    """The Riccati recursion never fails; nominal tracking and convergence from an offset."""
    refs, failed = planned
    assert maneuver in refs, failed
    veh, ref = refs[maneuver]
    ctrl = TVLQR(veh, ref, 0.05)
    assert ctrl.terminal["status"] in ("stabilizing", "discounted"), ctrl.terminal
    assert ctrl.terminal["spectral_radius"] < 1.0
    assert np.all(np.isfinite(ctrl.K)) and np.all(np.isfinite(ctrl.S))
    assert np.all(np.linalg.eigvalsh(ctrl.S[0]) > -1e-8 * np.abs(ctrl.S[0]).max())
    nominal = simulate(veh, ctrl, ref)
    assert nominal.status == "ok" and nominal.metrics["final_position_error"] < 0.05, nominal.metrics
    sc = Scenario("offset", initial_offset=(0.2, -0.2, 0.2, 0.03, 0.03, -0.05) + (0.0,) * 10)
    res = simulate(veh, ctrl, ref, sc)
    err = res.log.extra["position_error"]
    assert res.status == "ok" and err[0] > 0.3
    assert res.metrics["final_position_error"] < 0.15, res.metrics
    ol = simulate(veh, OpenLoop(ref), ref, sc)
    assert ol.metrics["final_position_error"] > 2.0 * res.metrics["final_position_error"]


def test_log_records_plant_limits(vehicle, smooth):
    lim = vehicle.limits.replace(thrust=(-50.0, 50.0))
    res = simulate(vehicle.modified(limits=lim), _Const([80.0, 0.0, 0.0]), smooth, duration=0.5)
    assert res.log.metadata["limits"]["thrust"] == [-50.0, 50.0]
    assert np.allclose(res.log.u[:-1, 0], 50.0)
