"""The closed loop: :func:`simulate` runs a controller on the truth plant of a scenario.

One control period, in order (each part is its own object, testable alone):

1. **log** the truth: time, state, reference state, current (:class:`~.log.RunLog`);
2. **check** divergence: a non-finite state or a position error above
   ``Scenario.divergence_threshold`` ends the run with ``status = "diverged"``;
3. **sense and estimate**: the controller's view of the state (:class:`~.sensors.StateSensor`);
4. **control**: ``u_cmd = controller(t, x_est)``, timed, zero-order hold over the period;
5. **actuate**: ``u_app`` = ``u_cmd`` saturated, the plant stepped with the joint stops and
   rate clamps (:class:`~.plant.Plant`);
6. **disturb**: the slowly varying current moves on (:class:`~.scenarios.CurrentProcess`).

The controller runs at its own period ``controller.dt``; the fine step is shrunk so that it
divides the control period.  Divergence (a non-finite state, a failing dynamics evaluation,
a non-finite command, a position error above the threshold) stops the run with ``status =
"diverged"`` and the reason in ``SimResult.message``; nothing is raised.  Metrics:
:mod:`~deepleng_ctrl.sim.metrics`; the design notes: ``docs/simulation.md``.
"""

from __future__ import annotations

import math
import time

import numpy as np

from ..trajectory import Trajectory
from .log import RunLog
from .metrics import SimResult, run_metrics
from .plant import DEFAULT_STEP, Plant, PlantFailure
from .scenarios import SCENARIOS, CurrentProcess, Scenario, run_streams
from .sensors import StateSensor

__all__ = ["simulate"]


def _positive(value, what: str) -> float:
    value = float(value)
    if not math.isfinite(value) or value <= 0.0:
        raise ValueError(f"{what} must be a positive number of seconds, got {value}")
    return value


def _divergence(x, x_ref, t: float, threshold: float) -> str:
    """Why the run must stop at time ``t`` ("" if it may go on)."""
    err = math.dist(x[:3], x_ref[:3])
    if math.isfinite(err) and err <= threshold:
        return ""
    return (f"position error {err:.3g} m > {threshold} m at t = {t:.3f} s" if math.isfinite(err)
            else f"non-finite state at t = {t:.3f} s")


def simulate(vehicle_plant, controller, reference: Trajectory, scenario: Scenario | None = None,
             duration: float | None = None, seed: int = 0, *, step: float = DEFAULT_STEP) -> SimResult:
    """Run ``controller`` on the plant built from ``vehicle_plant`` and ``scenario``.

    Parameters
    ----------
    vehicle_plant : Vehicle the truth plant is built from (the scenario's parameter mismatch
        is applied on top of it; the controller keeps whatever model it was built with).
    controller : object with ``__call__(t, x) -> u (3,)``, ``reset()``, ``dt``, ``info``,
        ``name``.
    reference : Trajectory; the run starts at ``reference.t0`` from ``x_ref(t0)`` (plus the
        scenario's initial offset) and errors are measured against it.
    scenario : Scenario (default nominal).
    duration : simulated time [s] (default: the reference's duration).
    seed : seed of all random draws.
    step : fine integration step [s] (shrunk to divide the control period).

    Returns
    -------
    SimResult (never raises for a diverging run).
    """
    scenario = SCENARIOS["nominal"] if scenario is None else scenario
    duration = _positive(reference.duration if duration is None else duration, "duration")
    dt_c = _positive(controller.dt, "controller.dt")
    step = _positive(step, "step")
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
            log.record_control(i, x, u_app, u_app)
            break
        if scenario.thrust_limit_schedule is not None:
            plant.set_thrust_limit(scenario.thrust_limit(t - t0))
        x_est = sensor.estimate(t, x)
        tic = time.perf_counter()
        u_cmd = np.asarray(controller(t, x_est), dtype=float)
        ctrl_time = time.perf_counter() - tic
        info = dict(getattr(controller, "info", {}) or {})
        if u_cmd.shape != (3,) or not np.all(np.isfinite(u_cmd)):
            status, message = "diverged", f"controller returned {u_cmd!r} at t = {t:.3f} s"
            log.record_control(i, x_est, np.full(3, np.nan), u_app, ctrl_time, info)
            break
        u_app = plant.saturate(u_cmd)
        log.record_control(i, x_est, u_cmd, u_app, ctrl_time, info)
        try:
            plant.advance(u_app, c if c.any() else None, n_sub)
        except PlantFailure as exc:
            status, message = "diverged", exc.describe(t)
            break  # row i holds the last finite state
        current.advance()
    wall = time.perf_counter() - wall0
    return _result(log, i + 1, status, message, plant, controller, reference, scenario, real, seed, dt_c, wall)


def _result(log: RunLog, n_valid: int, status: str, message: str, plant: Plant, controller, reference,
            scenario: Scenario, real: dict, seed: int, dt_c: float, wall: float) -> SimResult:
    """Metrics and the log Trajectory of a finished (or stopped) run."""
    r = log.rows(n_valid)
    metrics, pos_err, att_err = run_metrics(r["t"], r["x"], r["x_ref"], r["u_app"], r["u_cmd"], r["ctrl_time"],
                                            t0=reference.t0, tf_ref=reference.tf, dt_c=dt_c, plant=plant,
                                            wall=wall)
    metrics = {"status": status, "controller": getattr(controller, "name", type(controller).__name__), **metrics}
    meta = {"kind": "simulation", "status": status, "message": message, "controller": metrics["controller"],
            "scenario": scenario.to_dict(), "realization": real, "metrics": metrics,
            "reference": dict(reference.metadata), "seed": int(seed), "limits": plant.limits.to_dict()}
    traj = log.trajectory(n_valid, meta, {"position_error": pos_err, "attitude_error": att_err})
    return SimResult(status=status, message=message, log=traj, metrics=metrics, realization=real,
                     info=log.infos)
