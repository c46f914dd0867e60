"""The log of a closed-loop run: preallocated rows, one per control instant, turned into a
:class:`~deepleng_ctrl.trajectory.Trajectory` at the end."""

from __future__ import annotations

import numpy as np

from ..trajectory import Trajectory

__all__ = ["RunLog"]


def _numeric_info(infos: list) -> dict:
    """``info_<key>`` (N,) arrays of the numeric fields of the controller's info dicts."""
    keys = {}
    for d in infos:
        for k, val in d.items():
            if isinstance(val, (bool, int, float, np.integer, np.floating, np.bool_)):
                keys.setdefault(k, None)
    return {"info_" + k: np.array([float(d.get(k, np.nan)) if d.get(k) is not None else np.nan for d in infos])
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
                 "ctrl_time": r["ctrl_time"], **extra}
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
