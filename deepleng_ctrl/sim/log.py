"""The log of a closed-loop run: preallocated rows, one per control instant, turned into a
:class:`~deepleng_ctrl.trajectory.Trajectory` at the end."""

from __future__ import annotations

import numpy as np

from ..trajectory import Trajectory

__all__ = ["RunLog"]


_NUMBER = (bool, int, float, np.integer, np.floating, np.bool_)


def _numeric_info(infos: list) -> dict:
    """``info_<key>`` (N,) arrays of the numeric fields of the controller's info dicts; a step
    where the key is missing or not a number (a status string in one step, a count in the
    next) gets NaN."""
    keys = {}
    for d in infos:
        for k, val in d.items():
            if isinstance(val, _NUMBER):
                keys.setdefault(k, None)
    return {"info_" + k: np.array([float(v) if isinstance(v := d.get(k), _NUMBER) else np.nan for d in infos])
            for k in keys}


class RunLog:
    """Rows ``0 .. n_rows - 1``: time, true state, reference state, estimate, commanded and
    applied input, current, controller time, and the controller's info dict.

    ``record_truth`` fills the truth part of row ``i``, ``record_control`` its control part;
    :meth:`trajectory` keeps the first ``n_valid`` rows.
    """

    def __init__(self, n_rows: int):
        self.t = np.empty(n_rows)
        self.x = np.empty((n_rows, 17))
        self.x_ref = np.empty((n_rows, 17))
        self.x_est = np.empty((n_rows, 17))
        self.u_cmd = np.empty((n_rows, 3))
        self.u_app = np.empty((n_rows, 3))
        self.current = np.empty((n_rows, 3))
        self.ctrl_time = np.full(n_rows, np.nan)
        self.infos: list = []

    def record_truth(self, i: int, t: float, x, x_ref, current) -> None:
        self.t[i], self.x[i], self.x_ref[i], self.current[i] = t, x, x_ref, current

    def record_control(self, i: int, x_est, u_cmd, u_app, ctrl_time: float | None = None, info=None) -> None:
        self.x_est[i], self.u_cmd[i], self.u_app[i] = x_est, u_cmd, u_app
        if ctrl_time is not None:
            self.ctrl_time[i] = ctrl_time
        if info is not None:
            self.infos.append(info)

    def record_estimate(self, i: int, est_time: float, estimate, theta, error=None, nees=None) -> None:
        """The estimator part of row ``i``: its time [s], ``current_est`` (3,), ``params_est``
        (the filter's ``theta`` (4,), :data:`~deepleng_ctrl.model.parameters.PARAMETER_NAMES` and the CG offset), ``est_std`` (n,) the square roots of ``diag(cov)``, and with
        the truth known, ``est_error`` (n,) = truth - estimate in the filter's coordinates and
        ``nees`` = ``est_error' cov^-1 est_error``.  Arrays are allocated at the first call."""
        if not hasattr(self, "est_time"):
            n_rows, n = self.t.shape[0], estimate.cov.shape[0]
            self.est_time = np.full(n_rows, np.nan)
            self.current_est = np.full((n_rows, 3), np.nan)
            self.params_est = np.full((n_rows, len(theta)), np.nan)
            self.est_std = np.full((n_rows, n), np.nan)
            self.est_error = np.full((n_rows, n), np.nan)
            self.nees = np.full(n_rows, np.nan)
            self.est_names = tuple(estimate.names)
        self.est_time[i] = est_time
        self.current_est[i] = estimate.current
        self.params_est[i] = theta
        self.est_std[i] = np.sqrt(np.maximum(np.diag(estimate.cov), 0.0))
        if error is not None:
            self.est_error[i] = error
            self.nees[i] = nees

    def estimator_rows(self, n_valid: int) -> dict:
        """The estimator series of the first ``n_valid`` rows ({} if none was recorded)."""
        if not hasattr(self, "est_time"):
            return {}
        sl = slice(0, n_valid)
        return {"est_time": self.est_time[sl], "current_est": self.current_est[sl], "params_est": self.params_est[sl],
                "est_std": self.est_std[sl], "est_error": self.est_error[sl], "nees": self.nees[sl]}

    def rows(self, n_valid: int) -> dict:
        """The first ``n_valid`` rows of every series, by name."""
        sl = slice(0, n_valid)
        return {"t": self.t[sl], "x": self.x[sl], "x_ref": self.x_ref[sl], "x_est": self.x_est[sl],
                "u_cmd": self.u_cmd[sl], "u_app": self.u_app[sl], "current": self.current[sl],
                "ctrl_time": self.ctrl_time[sl]}

    def trajectory(self, n_valid: int, metadata: dict, extra: dict) -> Trajectory:
        """The log as a Trajectory: states ``x`` and applied inputs at the first ``n_valid``
        rows; ``extra`` plus ``x_ref``, ``x_est``, ``u_cmd``, ``current``, ``ctrl_time`` and the
        controller's numeric info fields (``info_<key>``, NaN-padded to ``n_valid``)."""
        r = self.rows(n_valid)
        t_log, x_log, ua = r["t"], r["x"], r["u_app"]
        extra = {"x_ref": r["x_ref"], "x_est": r["x_est"], "u_cmd": r["u_cmd"], "current": r["current"],
                 "ctrl_time": r["ctrl_time"], **self.estimator_rows(n_valid), **extra}
        extra.update(_numeric_info(self.infos[:n_valid]) if self.infos else {})
        for k in list(extra):
            if k.startswith("info_") and extra[k].shape[0] != n_valid:
                extra[k] = np.concatenate([extra[k], np.full(n_valid - extra[k].shape[0], np.nan)])
        if n_valid < 2:  # a Trajectory needs two knots; repeat the only one a hair later
            t_log = np.array([t_log[0], t_log[0] + 1e-9])
            x_log = np.repeat(x_log[:1], 2, axis=0)
            ua = np.repeat(ua[:1], 2, axis=0)
            extra = {k: np.repeat(val[:1], 2, axis=0) for k, val in extra.items()}
        return Trajectory(t_log, x_log, np.nan_to_num(ua), metadata=metadata, extra=extra)
