"""The closed loop: :func:`simulate` runs a controller on the truth plant of a scenario.

One control period, in order (each part is its own object, testable alone):

1. **log** the truth: time, state, reference state, current (:class:`~.log.RunLog`);
2. **check** divergence: a non-finite state or a position error above
   ``Scenario.divergence_threshold`` ends the run with ``status = "diverged"``;
3. **sense and estimate**: an :class:`~deepleng_ctrl.estimation.estimate.Estimate` from the
   run's observer (:mod:`~.observers`): with ``Scenario.sensors == "state"`` and a controller
   without ``needs_estimator = True``, the :class:`~.sensors.StateSensor` (exact state plus
   optional noise); with ``"navigation"`` sensors, or for a controller with
   ``needs_estimator = True``, the navigation filter fed by the sensors (or by one
   full-state reading per step under ``"state"``) and by the applied input;
   A controller with ``oracle = True`` (the ``*_oracle`` adaptive trackers, an upper-bound
   baseline) gets :class:`~deepleng_ctrl.estimation.oracle.OracleObserver`'s estimate instead:
   the sensed state with the TRUE current and plant parameters;
4. **adapt and control**: under ``Scenario.thrust_limit_reported``, the plant's input box
   to ``controller.set_input_limits(u_lower, u_upper)`` when it changes (if the controller
   has it); ``controller.adapt(estimate)`` if the controller has ``adapt``,
   then ``u_cmd = controller(t, estimate.x)``, timed, zero-order hold over the period;
5. **actuate**: ``u_app`` = ``u_cmd`` saturated, the plant stepped with the joint stops and
   rate clamps (:class:`~.plant.Plant`), in chunks ending on the sensors' sample times
   under ``"navigation"``;
6. **disturb**: the slowly varying current moves on (:class:`~.scenarios.CurrentProcess`).

The controller runs at its own period ``controller.dt``; the fine step is shrunk so that it
divides the control period.  Divergence (a non-finite state, a failing dynamics evaluation,
a non-finite command, a failing estimator, a position error above the threshold) stops the run with ``status =
"diverged"`` and the reason in ``SimResult.message``; nothing is raised.  Metrics:
:mod:`~deepleng_ctrl.sim.metrics`; the design notes: ``docs/simulation.md``.
"""

from __future__ import annotations

import math
import time

import numpy as np

from ..checks import check_positive
from ..estimation.oracle import OracleObserver
from ..trajectory import Trajectory
from .log import RunLog
from .metrics import SimResult, estimator_metrics, run_metrics
from .plant import DEFAULT_STEP, Plant, PlantFailure
from .observers import FilterObserver, StateObserver
from .scenarios import SCENARIOS, CurrentProcess, Scenario, get_scenario, run_streams
from .sensors import NavigationSensors, SensorConfig, StateSensor

__all__ = ["simulate"]


def _divergence(x, x_ref, t: float, threshold: float) -> str:
    """Why the run must stop at time ``t`` ("" if it may go on)."""
    err = math.dist(x[:3], x_ref[:3])
    if math.isfinite(err) and err <= threshold:
        return ""
    return (f"position error {err:.3g} m > {threshold} m at t = {t:.3f} s" if math.isfinite(err)
            else f"non-finite state at t = {t:.3f} s")


def _observer(vehicle_nominal, scenario: Scenario, controller, real: dict, rngs: dict, state_sensor,
              x0: np.ndarray, t0: float, fine_step: float, current: CurrentProcess):
    """The run's observer (module docstring, step 3)."""
    if getattr(controller, "oracle", False):  # an upper-bound baseline: told the truth
        return OracleObserver.for_run(scenario, real, state_sensor, current.value)
    navigation = scenario.sensors == "navigation"
    if not navigation and not getattr(controller, "needs_estimator", False):
        return StateObserver(state_sensor)
    from ..estimation.ekf import NavigationFilter  # the filter only where it is used

    err_std = scenario.estimate_error_std
    x_hat0 = x0 if "estimate_error" not in real else vehicle_nominal.integrate(x0, np.asarray(real["estimate_error"]))
    std0 = np.asarray(err_std, dtype=float) if err_std is not None else np.full(16, 1e-3)
    filt = NavigationFilter(vehicle_nominal, x_hat0, np.maximum(std0, 1e-6), t0=t0, config=scenario.estimator,
                            gyro_bias=navigation)
    if not navigation:
        return FilterObserver(filt, state_sensor=state_sensor, state_std=scenario.noise_std)
    sensors = NavigationSensors(scenario.sensor_config or SensorConfig(), rngs, fine_step, t0)
    obs = FilterObserver(filt, sensors)
    obs.start(x0)
    return obs


def _limit_teller(scenario: Scenario, controller):
    """Step 4's prelude under ``Scenario.thrust_limit_reported``: a function ``(plant, told)
    -> told`` that hands the plant's input box to ``controller.set_input_limits`` when it
    differs from the last one told (None: nobody is told)."""
    set_limits = getattr(controller, "set_input_limits", None)
    if not scenario.thrust_limit_reported or set_limits is None:
        return None

    def tell(plant: Plant, told):
        lo, hi = plant.input_limits()
        if told is None or not (np.array_equal(lo, told[0]) and np.array_equal(hi, told[1])):
            set_limits(lo, hi)
            told = (lo, hi)
        return told

    return tell


def _estimate(observer, log: RunLog, i: int, t: float, x, c, u_prev, theta_true):
    """Step 3: the estimate at ``t`` (logged with its error against the truth when filtered)."""
    tic = time.perf_counter()
    est = observer.estimate(t, x, u_prev)
    est_time = time.perf_counter() - tic
    if observer.uses_filter:
        filt = observer.filter
        bias = observer.sensors.gyro_bias if observer.sensors is not None else None
        err = filt.mean_vector_error(x, c, theta_true, bias)
        log.record_estimate(i, est_time, est, filt.theta, err, filt.nees(err))
    return est


def simulate(vehicle_plant, controller, reference: Trajectory, scenario: Scenario | None = None,
             duration: float | None = None, seed: int = 0, *, step: float = DEFAULT_STEP) -> SimResult:
    """Run ``controller`` on the plant built from ``vehicle_plant`` and ``scenario``.

    Parameters
    ----------
    vehicle_plant : Vehicle the truth plant is built from (the scenario's parameter mismatch
        is applied on top of it; the controller keeps whatever model it was built with).
    controller : object with ``__call__(t, x) -> u (3,)``, ``reset()``, ``dt``, ``info``,
        ``name``; optionally ``adapt(estimate)`` and ``needs_estimator`` (module docstring).
    reference : Trajectory; the run starts at ``reference.t0`` from ``x_ref(t0)`` (plus the
        scenario's initial offset) and errors are measured against it.
    scenario : Scenario, or a built-in's name (default nominal).
    duration : simulated time [s] (default: the reference's duration), rounded up to whole
        control periods of the controller's ``dt`` (the log's last row is at that time).
    seed : seed of all random draws.
    step : fine integration step [s] (shrunk to divide the control period).

    Returns
    -------
    SimResult (never raises for a diverging run).
    """
    scenario = SCENARIOS["nominal"] if scenario is None else scenario
    if isinstance(scenario, str):  # a built-in's name (ValueError listing them if unknown)
        scenario = get_scenario(scenario)
    if not isinstance(scenario, Scenario):
        raise TypeError(f"simulate: scenario must be a Scenario or a built-in's name, got {type(scenario).__name__}")
    duration = check_positive(reference.duration if duration is None else duration, "duration", "s")
    dt_c = check_positive(controller.dt, "controller.dt", "s")
    step = check_positive(step, "step", "s")
    n_sub = max(1, math.ceil(dt_c / step - 1e-9))
    n_ctrl = math.ceil(duration / dt_c - 1e-9)

    real = scenario.realize(seed)
    vehicle = scenario.plant(vehicle_plant, real)
    rngs = run_streams(seed)
    sensor = StateSensor(vehicle, scenario.noise_std, rngs["noise"])
    current = CurrentProcess(real["current"], scenario.current_ou_sigma, scenario.current_ou_tau, dt_c,
                             rngs["current_ou"])
    t0 = reference.t0
    plant = Plant(vehicle, scenario.initial_state(vehicle, reference.state(t0), real), dt_c / n_sub)
    observer = _observer(vehicle_plant, scenario, controller, real, rngs, sensor, plant.state(), t0, dt_c / n_sub,
                         current)
    theta_true = scenario.truth_parameters(real, vehicle_plant.hydro.fluid_density)
    adapt = getattr(controller, "adapt", None)
    tell_limits = _limit_teller(scenario, controller)
    told = None
    controller.reset()
    log = RunLog(n_ctrl + 1)
    status, message = "ok", ""
    u_app = np.zeros(3)
    wall0 = time.perf_counter()
    i = 0
    for i in range(n_ctrl + 1):
        t = t0 + i * dt_c
        x, c = plant.state(), current.value()
        log.record_truth(i, t, x, reference.state(t), c)
        message = _divergence(x, log.x_ref[i], t, scenario.divergence_threshold)
        if message or i == n_ctrl:  # diverged, or the final state: no new command
            status = "diverged" if message else status
            x_est = x  # the estimate's column: the filter's at the final instant, else the truth
            if observer.uses_filter and not message:
                x_est = _estimate(observer, log, i, t, x, c, u_app, theta_true).x
            log.record_control(i, x_est, u_app, u_app)
            break
        if scenario.thrust_limit_schedule is not None:
            plant.set_thrust_limit(scenario.thrust_limit(t - t0))
            if tell_limits is not None:
                told = tell_limits(plant, told)
        try:
            est = _estimate(observer, log, i, t, x, c, u_app, theta_true)
        except FloatingPointError as exc:  # the filter's covariance or state became non-finite
            status, message = "diverged", f"estimator failed at t = {t:.3f} s: {exc}"
            log.record_control(i, x, np.full(3, np.nan), u_app)
            break
        x_est = est.x
        tic = time.perf_counter()
        if adapt is not None:
            adapt(est)
        u_cmd = np.asarray(controller(t, x_est), dtype=float)
        ctrl_time = time.perf_counter() - tic
        info = dict(getattr(controller, "info", {}) or {})
        # the simulation's wait for a background job (it runs faster than real time; zero
        # on the vehicle, see docs/control.md "Charged latency") is not control time
        ctrl_time -= float(info.get("sim_wait", 0.0) or 0.0)
        if u_cmd.shape != (3,) or not np.all(np.isfinite(u_cmd)):
            status, message = "diverged", f"controller returned {u_cmd!r} at t = {t:.3f} s"
            log.record_control(i, x_est, np.full(3, np.nan), u_app, ctrl_time, info)
            break
        u_app = plant.saturate(u_cmd)
        log.record_control(i, x_est, u_cmd, u_app, ctrl_time, info)
        try:
            observer.advance(plant, u_app, c if c.any() else None, n_sub)
        except PlantFailure as exc:
            status, message = "diverged", exc.describe(t)
            break  # row i holds the last finite state
        current.advance()
    wall = time.perf_counter() - wall0
    return _result(log, i + 1, status, message, plant, controller, reference, scenario, real, seed, dt_c, wall,
                   observer, theta_true)


def _result(log: RunLog, n_valid: int, status: str, message: str, plant: Plant, controller, reference,
            scenario: Scenario, real: dict, seed: int, dt_c: float, wall: float, observer=None,
            theta_true=None) -> SimResult:
    """Metrics and the log Trajectory of a finished (or stopped) run (``theta_true``: the
    plant's parameters, :meth:`Scenario.truth_parameters`, for the estimator's metrics)."""
    r = log.rows(n_valid)
    metrics, pos_err, att_err = run_metrics(r["t"], r["x"], r["x_ref"], r["u_app"], r["u_cmd"], r["ctrl_time"],
                                            t0=reference.t0, tf_ref=reference.tf, dt_c=dt_c, plant=plant,
                                            wall=wall)
    metrics = {"status": status, "controller": getattr(controller, "name", type(controller).__name__), **metrics}
    if observer is not None and observer.uses_filter:
        metrics.update(estimator_metrics(log.estimator_rows(n_valid), r["t"], r["current"],
                                         theta_true, observer.counters(), t0=reference.t0))
    meta = {"kind": "simulation", "status": status, "message": message, "controller": metrics["controller"],
            "scenario": scenario.to_dict(), "realization": real, "metrics": metrics,
            "reference": dict(reference.metadata), "seed": int(seed), "limits": plant.limits.to_dict()}
    if hasattr(log, "est_names"):  # the labels of the est_error / est_std columns
        meta["est_names"] = list(log.est_names)
    traj = log.trajectory(n_valid, meta, {"position_error": pos_err, "attitude_error": att_err})
    return SimResult(status=status, message=message, log=traj, metrics=metrics, realization=real,
                     info=log.infos)
