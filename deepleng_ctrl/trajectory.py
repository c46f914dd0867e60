"""Trajectories: time-stamped states and inputs, interpolation, and the ``.npz`` file format.

A :class:`Trajectory` holds knots ``t (N,)``, states ``x (N, 17)`` and inputs ``u (N, 3)``
in the package's state layout (see :mod:`deepleng_ctrl.model.vehicle`), plus JSON metadata.
Planned references and simulation logs use the same container (``metadata["kind"]`` is
``"plan"`` or ``"simulation"``).

Interpolation (:meth:`Trajectory.state`): positions, thruster angles and velocities are
linear between knots, the hull quaternion is slerped.  Inputs (:meth:`Trajectory.input`)
are linear between knots.  Before ``t[0]`` the first knot is held.  After ``t[-1]`` the
reference continues as the final state's steady motion: the hull moves with the final body
twist held constant (``M(t) = M_f Exp6(nu_f (t - t_f))``, the exact solution of a trim with
constant body velocity), thruster angles stay at their final values, velocities and
inputs stay at their final values.  For a final state at rest this is simply "hold".

File format (version 1), an ``.npz`` loaded with ``allow_pickle=False``:

========== ============ ====================================================
key        shape/dtype  meaning
========== ============ ====================================================
format     str          ``"deepleng_ctrl.trajectory"``
version    int          1
t          (N,) float   time [s], strictly increasing
x          (N, 17)      states
u          (N, 3)       inputs (f [N], tau_psi, tau_phi [N m])
metadata   str          JSON object (maneuver, solver status, iterations, solve
                        time, cost, scheme, vehicle file hash, ...)
(extra)    any numeric  optional arrays, e.g. simulation logs' ``x_est``
========== ============ ====================================================
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin

from .checks import check_number
from .io import FileFormatError, load_npz, save_npz
from .rotations import slerp

__all__ = ["Trajectory", "TRAJECTORY_FORMAT"]

TRAJECTORY_FORMAT = "deepleng_ctrl.trajectory"
_VERSION = 1
_NX, _NU = 17, 3


class Trajectory:
    """Knots ``t (N,)``, states ``x (N, 17)``, inputs ``u (N, 3)`` and metadata.

    Quaternions are normalized on construction (a norm off by more than 1e-2 is an error,
    a sign that the array is not a state in this package's layout).  ``extra`` holds
    optional per-knot or per-run numeric arrays (saved with the file).
    """

    def __init__(self, t, x, u, metadata: dict | None = None, extra: dict | None = None):
        t = np.array(t, dtype=float)
        x = np.array(x, dtype=float)
        u = np.array(u, dtype=float)
        if t.ndim != 1 or t.size < 2:
            raise ValueError(f"t must be 1-D with at least 2 knots, got shape {t.shape}")
        n = t.size
        if x.shape != (n, _NX):
            raise ValueError(f"x must have shape ({n}, {_NX}), got {x.shape}")
        if u.shape != (n, _NU):
            raise ValueError(f"u must have shape ({n}, {_NU}), got {u.shape}")
        for name, arr in (("t", t), ("x", x), ("u", u)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{name} has non-finite entries")
        if np.any(np.diff(t) <= 0.0):
            raise ValueError("t must be strictly increasing")
        norms = np.linalg.norm(x[:, 3:7], axis=1)
        worst = int(np.argmax(np.abs(norms - 1.0)))
        if abs(norms[worst] - 1.0) > 1e-2:
            raise ValueError(f"x[{worst}, 3:7] is not a unit quaternion (norm {norms[worst]:.6g})")
        x[:, 3:7] /= norms[:, None]
        self.t, self.x, self.u = t, x, u
        for arr in (self.t, self.x, self.u):
            arr.setflags(write=False)
        self.metadata = dict(metadata or {})
        self.extra = {k: np.asarray(v) for k, v in (extra or {}).items()}

    # ------------------------------------------------------------------ basics
    @property
    def n(self) -> int:
        """Number of knots."""
        return self.t.size

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])

    @property
    def t0(self) -> float:
        return float(self.t[0])

    @property
    def tf(self) -> float:
        return float(self.t[-1])

    def __len__(self) -> int:
        return self.n

    def __repr__(self) -> str:
        name = self.metadata.get("maneuver", "?")
        return f"Trajectory({name!r}, N={self.n}, t=[{self.t0:.3f}, {self.tf:.3f}] s)"

    # ------------------------------------------------------------------ interpolation
    def _locate(self, t: float):
        k = int(np.searchsorted(self.t, t, side="right")) - 1
        k = min(max(k, 0), self.n - 2)
        s = (t - self.t[k]) / (self.t[k + 1] - self.t[k])
        return k, s

    def position(self, t: float) -> np.ndarray:
        """``state(t)[:3]``, the interpolated world position (3,) [m] at ``t`` [s], without the
        attitude's slerp (a control step's cost: about a tenth of :meth:`state`)."""
        t = float(t)
        if not (self.t[0] < t < self.t[-1]):
            return self.state(t)[:3]
        k, s = self._locate(t)
        return (1.0 - s) * self.x[k, :3] + s * self.x[k + 1, :3]

    def state(self, t: float) -> np.ndarray:
        """Interpolated state (17,) at time ``t`` [s] (see the module docstring)."""
        t = check_number(t, "t")  # NaN would interpolate to NaN
        if t <= self.t[0]:
            return self.x[0].copy()
        if t >= self.t[-1]:
            return self._extrapolate(t - self.t[-1])
        k, s = self._locate(t)
        x0, x1 = self.x[k], self.x[k + 1]
        out = (1.0 - s) * x0 + s * x1
        out[3:7] = slerp(x0[3:7], x1[3:7], s)
        return out

    def _extrapolate(self, dt: float) -> np.ndarray:
        xf = self.x[-1]
        out = xf.copy()
        if dt > 0.0:
            pose = pin.XYZQUATToSE3(xf[:7])
            pose = pose * pin.exp6(pin.Motion(xf[9:12] * dt, xf[12:15] * dt))
            out[:7] = pin.SE3ToXYZQUAT(pose)
        return out

    def input(self, t: float) -> np.ndarray:
        """Interpolated input (3,) at time ``t`` [s]; the end values are held outside the knots."""
        t = check_number(t, "t")  # NaN would interpolate to NaN
        if t <= self.t[0]:
            return self.u[0].copy()
        if t >= self.t[-1]:
            return self.u[-1].copy()
        k, s = self._locate(t)
        return (1.0 - s) * self.u[k] + s * self.u[k + 1]

    def sample(self, times) -> tuple[np.ndarray, np.ndarray]:
        """States (M, 17) and inputs (M, 3) at ``times`` (M,)."""
        times = np.asarray(times, dtype=float)
        return (np.array([self.state(ti) for ti in times]), np.array([self.input(ti) for ti in times]))

    # ------------------------------------------------------------------ files
    def save(self, path, *, overwrite: bool = False) -> Path:
        """Write the trajectory to ``path`` (``.npz``), atomically; refuses to overwrite an
        existing file unless ``overwrite=True``."""
        arrays = {"t": self.t, "x": self.x, "u": self.u}
        for k, v in self.extra.items():
            if k in arrays:  # the file's header names and numpy's are save_npz's to refuse
                raise ValueError(f"extra array name {k!r} is reserved")
            arrays[k] = v
        return save_npz(path, TRAJECTORY_FORMAT, _VERSION, arrays, self.metadata, overwrite=overwrite)

    @classmethod
    def load(cls, path) -> "Trajectory":
        """Read a file written by :meth:`save` (no pickle).  Raises FileNotFoundError, or
        :class:`deepleng_ctrl.io.FileFormatError` naming what is wrong."""
        arrays, metadata, _ = load_npz(path, TRAJECTORY_FORMAT, _VERSION, ("t", "x", "u"))
        t, x, u = arrays.pop("t"), arrays.pop("x"), arrays.pop("u")
        try:
            return cls(t, x, u, metadata=metadata, extra=arrays)
        except ValueError as exc:
            raise FileFormatError(f"{path}: {exc}") from exc
