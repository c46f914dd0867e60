"""Metrics of a closed-loop run (:func:`run_metrics`) and the run's result type.

Position error ``|p - p_ref(t)|`` in the world frame and attitude error the angle of
``R_ref^T R``, both at the control instants and the end:

``rms_position_error`` [m], ``final_position_error`` [m] (at the end of the run),
``max_position_error`` [m], ``position_error_at_tf`` [m] (at the reference's end time, if
reached), ``worst_attitude_error`` [rad], ``final_attitude_error`` [rad], ``thrust_energy``
= integral of ``f^2 dt`` of the *applied* thrust [N^2 s], ``thrust_impulse`` = integral of
``|f| dt`` [N s], ``saturated_fraction`` (control steps whose command left the input box),
``max_command_excess`` (3,) (largest |commanded - applied| per input), ``angle_stop_fraction``
and ``rate_clamp_fraction`` (fine steps at an angle stop / with a rate clamp),
``controller_time_median_ms``, ``controller_time_p99_ms``, ``wall_time`` [s],
``real_time_factor`` (simulated / wall-clock seconds), ``status``.

Runs with the navigation filter add (:func:`estimator_metrics`): ``estimator_time_median_ms``,
``estimator_time_p99_ms`` (one observer step: sensor readings and filter), the filter's
counters as ``estimator_<name>`` (``updates``, ``rejected``, ``gated``, ``repaired``,
``clones_dropped``, ``skipped`` ...), ``current_error_rms_after_5s`` [m/s] (RMS of
``|v_c - v_c_hat|`` over ``t >= t0 + 5 s``), ``current_error_final`` [m/s],
``damping_scale_error_final`` and ``added_mass_scale_error_final`` (relative: estimated
scale / true scale - 1), ``damping_scale_std_final`` (the filter's std of the log damping
scale, i.e. relative), ``buoyancy_surplus_error_final``, ``com_shift_error_final`` [m] (the CG offset along the
hull x axis), ``nees_mean`` (mean NEES over the run).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..trajectory import Trajectory

__all__ = ["SimResult", "attitude_error", "estimator_metrics", "run_metrics"]


def attitude_error(quat_ref: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """Angle [rad] of ``R_ref^T R`` for (x, y, z, w) quaternions, (4,) or (N, 4)."""
    quat_ref = np.asarray(quat_ref, dtype=float)
    quat = np.asarray(quat, dtype=float)
    dot = np.abs(np.sum(quat_ref * quat, axis=-1))
    return 2.0 * np.arccos(np.clip(dot / (np.linalg.norm(quat_ref, axis=-1) * np.linalg.norm(quat, axis=-1)),
                                   -1.0, 1.0))


def run_metrics(t_log, x_log, xr_log, u_app, u_cmd, ctrl_time, *, t0: float, tf_ref: float, dt_c: float,
                plant, wall: float) -> tuple[dict, np.ndarray, np.ndarray]:
    """The metrics of one run from its logs (N rows each; see the module docstring), with the
    position and attitude error series (N,) they were computed from.

    ``u_app``/``u_cmd`` (N, 3): the applied and commanded input of each row (the last row
    holds no new command); ``ctrl_time`` (N,) [s], NaN where the controller was not called;
    ``plant`` the :class:`~deepleng_ctrl.sim.plant.Plant` (its step counters).
    """
    pos_err = np.linalg.norm(x_log[:, :3] - xr_log[:, :3], axis=1)
    att_err = attitude_error(xr_log[:, 3:7], x_log[:, 3:7])
    n_valid = t_log.shape[0]
    ct = ctrl_time[np.isfinite(ctrl_time)]
    f_app = u_app[:-1, 0] if n_valid > 1 else np.zeros(0)
    excess = np.abs(np.nan_to_num(u_cmd[:-1] - u_app[:-1])) if n_valid > 1 else np.zeros((0, 3))
    sim_time = float(t_log[-1] - t0)
    tf_idx = np.flatnonzero(t_log >= tf_ref - 1e-9)
    fine = plant.fine_steps
    return {
        "simulated_time": sim_time,
        "rms_position_error": float(np.sqrt(np.mean(pos_err ** 2))),
        "final_position_error": float(pos_err[-1]),
        "max_position_error": float(pos_err.max()),
        "position_error_at_tf": float(pos_err[tf_idx[0]]) if tf_idx.size else None,
        "worst_attitude_error": float(att_err.max()),
        "final_attitude_error": float(att_err[-1]),
        "thrust_energy": float(np.sum(f_app ** 2) * dt_c),
        "thrust_impulse": float(np.sum(np.abs(f_app)) * dt_c),
        "saturated_fraction": float(np.mean(np.any(excess > 1e-12, axis=1))) if excess.size else 0.0,
        "max_command_excess": excess.max(axis=0).tolist() if excess.size else [0.0, 0.0, 0.0],
        "angle_stop_fraction": plant.stop_steps / fine if fine else 0.0,
        "rate_clamp_fraction": plant.clamp_steps / fine if fine else 0.0,
        "controller_time_median_ms": float(np.median(ct) * 1e3) if ct.size else None,
        "controller_time_p99_ms": float(np.percentile(ct, 99) * 1e3) if ct.size else None,
        "wall_time": wall,
        "real_time_factor": sim_time / wall if wall > 0 else None,
        "fine_step": plant.h,
        "control_period": dt_c,
    }, pos_err, att_err


@dataclass
class SimResult:
    """Outcome of :func:`simulate`.

    Attributes
    ----------
    status : "ok" or "diverged".
    message : why a run diverged ("" if ok).
    log : Trajectory (metadata kind "simulation", ``limits`` the plant's actuator limits,
        ``reference`` the reference's metadata): true states ``x`` and applied inputs ``u``
        at the control instants and the end; ``extra``: ``x_ref`` (N, 17), ``x_est`` (N, 17),
        ``u_cmd`` (N, 3), ``current`` (N, 3), ``ctrl_time`` (N,) [s], ``position_error`` (N,),
        ``attitude_error`` (N,), and ``info_<key>`` for numeric controller-info fields.
    metrics : dict (see the module docstring).
    realization : the per-seed draws (:meth:`Scenario.realize`).
    info : list of the controller's info dicts, one per control step.
    """

    status: str
    message: str
    log: Trajectory
    metrics: dict
    realization: dict
    info: list = field(default_factory=list)


def estimator_metrics(est: dict, t_log, current_true, theta_true, counters: dict, *, t0: float) -> dict:
    """The estimator's metrics of one run (module docstring) from
    :meth:`~deepleng_ctrl.sim.log.RunLog.estimator_rows`, the true current (N, 3) and the true
    parameters ``theta`` (3,)."""
    out = {f"estimator_{k}": int(v) for k, v in counters.items()}
    if not est:  # the run stopped before the first estimate
        return out
    et = est["est_time"][np.isfinite(est["est_time"])]
    out["estimator_time_median_ms"] = float(np.median(et) * 1e3) if et.size else None
    out["estimator_time_p99_ms"] = float(np.percentile(et, 99) * 1e3) if et.size else None
    ok = np.isfinite(est["current_est"][:, 0])
    cerr = np.linalg.norm(est["current_est"] - current_true, axis=1)
    late = ok & (t_log >= t0 + 5.0 - 1e-9)
    out["current_error_rms_after_5s"] = float(np.sqrt(np.mean(cerr[late] ** 2))) if late.any() else None
    last = np.flatnonzero(ok)
    if last.size:
        j = last[-1]
        th = est["params_est"][j]
        out["current_error_final"] = float(cerr[j])
        out["added_mass_scale_error_final"] = float(np.exp(th[0] - theta_true[0]) - 1.0)
        out["damping_scale_error_final"] = float(np.exp(th[1] - theta_true[1]) - 1.0)
        out["damping_scale_std_final"] = float(est["est_std"][j, 20])
        out["buoyancy_surplus_error_final"] = float(th[2] - theta_true[2])
        if th.shape[0] > 3 and len(theta_true) > 3:
            out["com_shift_error_final"] = float(th[3] - theta_true[3])
    nees = est["nees"][np.isfinite(est["nees"])]
    out["nees_mean"] = float(np.mean(nees)) if nees.size else None
    return out
