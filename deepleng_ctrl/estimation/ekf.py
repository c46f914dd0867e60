"""Error-state extended Kalman filter of the vehicle, the water current and the hydrodynamic
unknowns, on the package's tangent chart.

Filter state (mean, and the error its covariance ``P`` describes)
-----------------------------------------------------------------
===============  ======  =============================================================
block            size    error
===============  ======  =============================================================
state ``x``      16      ``e_x = difference(x_hat, x)`` (``x = integrate(x_hat, e_x)``)
current ``v_c``  3       ``v_c - v_c_hat`` [m/s], world frame; random walk
parameters       4       ``theta - theta_hat`` (:data:`~deepleng_ctrl.model.parameters.PARAMETER_NAMES`:
                         log added-mass scale, log damping scale, buoyancy surplus; and
                         ``com_shift_x``, the hull CG offset along the hull x axis [m]);
                         random walk
gyro bias        0 or 3  ``b_g - b_g_hat`` [rad/s]; random walk (only with an IMU)
USBL clones      3 each  world position at a pending ping (stochastic cloning)
===============  ======  =============================================================

Prediction (from ``t`` to ``t + dt`` with the input ``u`` held)
--------------------------------------------------------------
Mean: the dynamics of :class:`~deepleng_ctrl.model.parameters.ParametricDynamics` (the
filter's own nominal vehicle with the estimated ``v_c`` and ``theta``), integrated on the
chart with a second-order Taylor step built from the step's linearization
(``integrate(x, dt f + dt^2/2 [a; A f])``, default) or one classical RK4 step as in
:func:`~deepleng_ctrl.sim.plant.rk4_step` (``FilterConfig.integrator``), then the plant's
thruster stops and rate clamps.  Covariance: with ``F`` the exact Jacobian of
the error dynamics at the start of the step (``A`` of the error form, ``G_c``, ``G_p``,
zeros for bias and clones),
``Phi = I + F dt + (F dt)^2 / 2`` and ``P <- Phi P Phi' + (Phi Q_c Phi' + Q_c) dt / 2``
(trapezoidal discretization of white process noise of spectral density ``Q_c``).  The
prediction runs at the control rate (0.05 s) by default; the measurement models below
relate each reading to the state at its own time, and a reading between filter steps
makes the filter predict to it first.  The linearization, the Taylor step, ``Phi`` and the
propagated covariance of the filter's own components (state, current, parameters, gyro
bias) come from one compiled C call (:class:`~.compiled.CompiledPrediction`,
``FilterConfig.linearization``; the numeric path gives the same numbers to rounding); the
USBL clones (``F = 0``, no noise) are propagated by blocks.

Measurement models (``r`` the residual, ``H`` its Jacobian in the error)
-----------------------------------------------------------------------
* ``ahrs``: ``z = R Exp(n)``; ``r = Log(R_hat' R_z)``, ``H = [I]`` on the rotation error.
* ``gyro``: ``z = w_B + b_g + n``; ``H = [I]`` on ``w_B`` and on the bias.
* ``dvl``: ``z = v_B + n`` (ground velocity, body axes).
* ``depth``: ``z = -p_z + n``; ``H = -e_z' R_hat`` on the body-frame position error.
* ``usbl_ping``: clone ``p_WB`` (mean ``p_hat``, error ``R_hat e_p``) into the state;
  ``usbl``: ``z = p_WB(t_ping) + n``, ``H = [I]`` on that clone, which is then dropped
  (also when the fix is gated or rejected: ``clones_dropped`` counts the pings whose fix
  never came).
  The clone carries the ping's position error and its correlations with the rest through
  the predictions, so a fix of any latency updates the present state consistently, to the
  same first order as the rest of the filter (the clone's Jacobian is taken at the ping, the
  error reset is the identity).  Stochastic cloning: Roumeliotis and Burdick, "Stochastic
  cloning: a generalized framework for processing relative state measurements", ICRA 2002,
  written for relative measurements; here it is used for a delayed absolute one.
* ``encoders``: ``z = (psi, phi, psi_dot, phi_dot) + n``.
* ``state``: ``z = x`` (a full-state reading); ``r = difference(x_hat, z)``, ``H = [I]``.

Updates use the Joseph form ``P <- (I - K H) P (I - K H)' + K R K'``.  Every reading is
gated: ``r' S^-1 r`` above the chi-square quantile ``gate_probability`` of its dimension is
not used and counted in ``counters["gated"]``; a non-finite reading or std is not used and
counted in ``counters["rejected"]``.  If ``S`` is not positive definite (Cholesky fails) the
covariance is repaired once (symmetrized, eigenvalues clipped to ``min_eigenvalue``,
``counters["repaired"]``); if it still fails the reading is rejected.  A non-finite
covariance after a prediction raises ``FloatingPointError`` naming the step.  The reset of
the error after injecting a correction is the identity (first order).

Why an EKF and not a UKF or MHE: the exact Jacobians of the dynamics with respect to the
state, the current and the parameters are available in closed form (numerically about
0.2 ms per linearization, compiled about 10 us: ``docs/estimation.md`` section 9), so one
linearization per control step gives a filter well inside the compute budget; a UKF over the
26 components (23 without an IMU) needs 53 sigma-point propagations per step (about 53 x 4
accelerations), and MHE a nonlinear solve per step.  Notes and measurements:
``docs/estimation.md``.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from scipy.linalg.lapack import dpotrf, dpotrs
from scipy.stats import chi2

from ..checks import check_number
from ..model.dynamics import integrate_joint_limits, joint_stops, rk4_chart
from ..model.parameters import COM_SHIFT_NAME, PARAMETER_NAMES, ParametricDynamics, modified_kwargs
from .compiled import N_CORE, N_THETA, CompiledPrediction
from .estimate import Estimate

__all__ = ["FilterConfig", "LINEARIZATIONS", "NavigationFilter", "STATE_NAMES", "transition"]

STATE_NAMES = ("px", "py", "pz", "rx", "ry", "rz", "psi", "phi",
               "vx", "vy", "vz", "wx", "wy", "wz", "psi_dot", "phi_dot")
_X, _C, _P = slice(0, 16), slice(16, 19), slice(19, 19 + N_THETA)
_B = slice(N_CORE, N_CORE + 3)  # the gyro bias, when it is a state
# the CG offset's prior and walk when a configuration gives only the three hydrodynamic ones:
# 3 mm (the europa scenario draws U[-3, 3] mm, std 1.7 mm) and an (almost) constant offset
COM_SHIFT_STD, COM_SHIFT_WALK = 0.003, 1e-6
_ENC = np.array([7, 8, 15, 16])  # thruster angles and rates in x
LINEARIZATIONS = ("auto", "compiled", "numeric")
#: [s] a reading older than the filter's time by more than this is stale (not used, counted)
STALE_TOLERANCE = 1e-9


def _vec(value, n: int, what: str, *, positive: bool = False, owner: str = "FilterConfig.") -> np.ndarray:
    """``value`` broadcast to ``(n,)``: finite and >= 0 (> 0 with ``positive``), else a
    ValueError naming ``owner + what``."""
    bound = "> 0" if positive else ">= 0"
    count = "a finite number" if n == 1 else f"{n} finite numbers"
    message = f"{owner}{what} must be {count} {bound}{'' if n == 1 else ' (or one for all)'}, got {value}"
    try:
        arr = np.broadcast_to(np.asarray(value, dtype=float), (n,)).copy()
    except (TypeError, ValueError):
        raise ValueError(message) from None
    if not np.all(np.isfinite(arr)) or np.any(arr < 0.0) or (positive and np.any(arr <= 0.0)):
        raise ValueError(message)
    return arr


@dataclass(frozen=True)
class FilterConfig:
    """Process noise, priors and gating of :class:`NavigationFilter` (SI units).

    Attributes
    ----------
    accel_noise : (8,) spectral density std of white noise on the generalized accelerations
        [m/s^2/sqrt(Hz), rad/s^2/sqrt(Hz)]: model error the parameters do not explain
        (linearization, the slowly varying current, the joint stops between steps; a CG
        offset along the hull is a parameter, ``com_shift_x``).
    current_walk : (3,) random walk of the world current [m/s/sqrt(s)].
    param_walk : (4,) random walk of the parameters [1/sqrt(s); m/sqrt(s) for the CG offset]
        (3 values: the CG offset gets ``COM_SHIFT_WALK``).
    gyro_bias_walk : random walk of the gyro bias [rad/s/sqrt(s)].
    current_std, param_std, gyro_bias_std : prior std, (3,), (4,) (3 values: the CG offset
        gets ``COM_SHIFT_STD`` [m]) and a number [rad/s].  A CG prior of ~1e-9 m is the filter
        without the CG parameter (``docs/estimation.md``, section 10).
    gate_probability : chi-square gate of every reading.
    min_eigenvalue : floor of the eigenvalues when a covariance is repaired.
    integrator : mean propagation, ``"taylor2"`` (second-order Taylor from the step's
        linearization, no further dynamics calls) or ``"rk4"`` (three more calls).
    linearization : how a prediction gets its Jacobians: ``"compiled"`` (the CasADi
        prediction step compiled to C, :mod:`.compiled`: ~15x faster; RuntimeError if it
        cannot be compiled), ``"numeric"`` (``ParametricDynamics.linearize`` and numpy), or
        ``"auto"`` (compiled, else numeric with a RuntimeWarning that names the reason).
        Both give the same numbers to rounding (tested).
    max_step : longest prediction step [s]; a longer prediction is split into equal steps
        (one step of the Taylor scheme over 0.2 s is 6e-3 off the sub-stepped mean, over
        0.5 s 4e-2, with a covariance several times too small; the control loop predicts
        over 0.05 s or less).
    """

    accel_noise: tuple = (0.005, 0.005, 0.005, 0.01, 0.01, 0.01, 0.5, 0.5)
    current_walk: tuple = (0.005, 0.005, 0.001)
    param_walk: tuple = (1e-3, 1e-3, 1e-5, COM_SHIFT_WALK)
    gyro_bias_walk: float = 1e-4
    current_std: tuple = (0.1, 0.1, 0.005)
    param_std: tuple = (0.3, 0.3, 0.003, COM_SHIFT_STD)
    gyro_bias_std: float = math.radians(0.05)
    gate_probability: float = 0.9999
    min_eigenvalue: float = 1e-12
    integrator: str = "taylor2"
    linearization: str = "auto"
    max_step: float = 0.05

    def __post_init__(self):
        _vec(self.accel_noise, 8, "accel_noise")
        _vec(self.current_walk, 3, "current_walk")
        for name, extra in (("param_walk", COM_SHIFT_WALK), ("param_std", COM_SHIFT_STD)):
            value = getattr(self, name)
            if np.ndim(value) == 1 and len(value) == 3:  # the three hydrodynamic ones only
                object.__setattr__(self, name, tuple(value) + (extra,))
        _vec(self.param_walk, N_THETA, "param_walk")
        _vec(self.gyro_bias_walk, 1, "gyro_bias_walk")
        _vec(self.current_std, 3, "current_std", positive=True)
        _vec(self.param_std, N_THETA, "param_std", positive=True)
        _vec(self.gyro_bias_std, 1, "gyro_bias_std", positive=True)
        if not 0.0 < float(self.gate_probability) < 1.0:
            raise ValueError(f"FilterConfig.gate_probability must be in (0, 1), got {self.gate_probability}")
        _vec(self.min_eigenvalue, 1, "min_eigenvalue", positive=True)
        if self.integrator not in ("taylor2", "rk4"):
            raise ValueError(f"FilterConfig.integrator must be 'taylor2' or 'rk4', got {self.integrator!r}")
        if self.linearization not in LINEARIZATIONS:
            raise ValueError(f"FilterConfig.linearization must be one of {LINEARIZATIONS}, got {self.linearization!r}")
        _vec(self.max_step, 1, "max_step", positive=True)


def transition(a_mat, g_c, g_p, dt: float, qc) -> tuple[np.ndarray, np.ndarray]:
    """``Phi = I + F dt + (F dt)^2 / 2`` and ``Q_d = (Phi diag(qc) Phi' + diag(qc)) dt / 2``
    (n, n) each, ``n = len(qc) >= 23``, of ``F = [[A, G_c, G_p, 0]; 0]`` on the state, current
    and parameter errors (and the gyro bias, ``F = 0``); numpy, the same as
    :meth:`.compiled.CompiledPrediction.step` computes in C."""
    k = len(qc)
    fdt = np.zeros((k, k))
    fdt[:16, :16] = a_mat
    fdt[:16, _C] = g_c
    fdt[:16, _P] = g_p
    fdt *= dt
    phi = fdt + 0.5 * (fdt @ fdt)
    _diag(phi)[:] += 1.0
    q_d = (0.5 * dt) * ((phi * qc) @ phi.T)
    _diag(q_d)[:] += (0.5 * dt) * qc
    return phi, q_d


def _compiled_prediction(vehicle, mode: str, n: int):
    """The :class:`CompiledPrediction` of ``vehicle`` for ``FilterConfig.linearization``
    ``mode``, or None for the numeric path (``"auto"`` warns when it has to fall back)."""
    if mode == "numeric":
        return None
    try:
        return CompiledPrediction(vehicle, n)
    except RuntimeError as exc:  # no C compiler, or compilation failed
        if mode == "compiled":
            raise RuntimeError(f"NavigationFilter: the compiled prediction is unavailable ({exc}); "
                               "use FilterConfig(linearization='numeric')") from exc
        warnings.warn(f"NavigationFilter: compiled prediction unavailable, using the numeric one (~15x slower): "
                      f"{exc}", RuntimeWarning, stacklevel=3)
        return None


#: (value, std) lengths of a reading of each kind (``state``: the 17-vector and its 16 tangent stds)
READING_SIZES = {"ahrs": (4, 3), "gyro": (3, 3), "dvl": (3, 3), "depth": (1, 1), "usbl": (3, 3),
                 "encoders": (4, 4), "state": (17, 16)}


def _check_reading_shapes(kind: str, z_shape, std_shape) -> None:
    """ValueError naming the reading's kind unless its value and std have their lengths."""
    nz, ns = READING_SIZES[kind]
    if tuple(z_shape) != (nz,) or tuple(std_shape) != (ns,):
        raise ValueError(f"NavigationFilter: a {kind!r} reading needs a value of shape ({nz},) and a std of shape "
                         f"({ns},), got {tuple(z_shape)} and {tuple(std_shape)}")


def _usable(z: np.ndarray, std: np.ndarray) -> bool:
    """Whether a reading's value and std (1-d float arrays) can be used: all finite and every
    std > 0 (a zero std would make ``S`` singular); the one check of :meth:`NavigationFilter.update`
    and :meth:`NavigationFilter.update_batch` (there on all the readings stacked)."""
    return math.isfinite(z @ z + std @ std) and std.min() > 0.0


def _diag(mat: np.ndarray) -> np.ndarray:
    """A view of the diagonal of a C-contiguous square array (``flat[::n + 1]`` costs ~4 us)."""
    if not mat.flags.c_contiguous:  # reshape would copy: an update of the copy would be lost
        raise ValueError("_diag needs a C-contiguous array")
    return mat.reshape(-1)[::mat.shape[0] + 1]


def _attitude_residual(quat_hat, quat_z):
    """``Log(R_hat' R_z)`` (3,) [rad] of two quaternions (x, y, z, w), either not normalized,
    from the relative quaternion ``q_hat^-1 q_z`` in float arithmetic (as ``pin.log3`` of
    the rotation matrices, tested); None for a zero quaternion."""
    hx, hy, hz, hw = quat_hat.tolist()
    zx, zy, zz, zw = quat_z.tolist()
    # conj(q_hat) * q_z:  (w_h v_z - w_z v_h - v_h x v_z,  w_h w_z + v_h . v_z)
    vx = hw * zx - zw * hx - (hy * zz - hz * zy)
    vy = hw * zy - zw * hy - (hz * zx - hx * zz)
    vz = hw * zz - zw * hz - (hx * zy - hy * zx)
    w = hw * zw + hx * zx + hy * zy + hz * zz
    if w < 0.0:
        vx, vy, vz, w = -vx, -vy, -vz, -w
    sin_half = math.sqrt(vx * vx + vy * vy + vz * vz)
    norm = math.hypot(sin_half, w)
    if not 1e-9 < norm < math.inf:
        return None
    if sin_half < 1e-8 * norm:  # 2 atan2(s, w) / s = (2 / w) (1 - s^2 / (3 w^2) + ...)
        scale = 2.0 / w
    else:
        scale = 2.0 * math.atan2(sin_half, w) / sin_half
    return np.array([scale * vx, scale * vy, scale * vz])


def _rotation(quat) -> np.ndarray:
    return pin.Quaternion(float(quat[3]), float(quat[0]), float(quat[1]), float(quat[2])).toRotationMatrix()


@dataclass
class _Clone:
    t: float
    p: np.ndarray  # (3,) world position at the ping


class NavigationFilter:
    """Error-state EKF (module docstring).

    Parameters
    ----------
    vehicle : the filter's nominal Vehicle (diagonal added mass).
    x0 : (17,) initial state estimate.
    state_std : (16,) prior std of the state error (tangent chart).
    t0 : initial time [s].
    config : FilterConfig.
    gyro_bias : whether the gyro bias is a filter state (True with an IMU).
    current0, theta0 : initial current (3,) and parameter (4,) estimates (default 0; 3
        values: CG offset 0).

    Attributes
    ----------
    t, x, current, theta, gyro_bias : the mean.  P : the covariance ``(n + 3k, n + 3k)``: the
        filter's own ``n`` components (23, or 26 with the gyro bias) and ``k`` pending USBL
        clones.
    linearization : ``"compiled"`` or ``"numeric"``, the prediction path in use.
    counters : dict ``updates``, ``rejected``, ``gated``, ``repaired``, ``clones_dropped``,
        ``predictions``, ``stale`` (readings older than the filter's time, not used).
    names : labels of the error components (without clones).
    """

    def __init__(self, vehicle, x0, state_std, *, t0: float = 0.0, config: FilterConfig | None = None,
                 gyro_bias: bool = False, current0=None, theta0=None):
        self.config = FilterConfig() if config is None else config
        cfg = self.config
        self.vehicle = vehicle
        self.dyn = ParametricDynamics(vehicle)
        self.t = check_number(t0, "NavigationFilter: t0")
        self.x = vehicle.check_x(x0, "x0").copy()
        self.current = np.zeros(3) if current0 is None else vehicle.check_current(current0).copy()
        self.theta = np.zeros(N_THETA)
        if theta0 is not None:
            th0 = np.asarray(theta0, dtype=float)
            if th0.shape not in ((3,), (N_THETA,)) or not np.all(np.isfinite(th0)):
                raise ValueError(f"theta0 must be 3 or {N_THETA} finite numbers, got {theta0}")
            self.theta[:th0.shape[0]] = th0
        self.has_bias = bool(gyro_bias)
        self.gyro_bias = np.zeros(3)
        self.n = N_CORE + (3 if self.has_bias else 0)
        bias_std = [np.full(3, float(cfg.gyro_bias_std))] if self.has_bias else []
        std0 = np.concatenate([_vec(state_std, 16, "state_std", positive=True, owner="NavigationFilter: "),
                               _vec(cfg.current_std, 3, "current_std"), _vec(cfg.param_std, N_THETA, "param_std"),
                               *bias_std])
        self.P = np.diag(std0 ** 2)
        self.prior_std = std0
        qc = np.zeros(self.n)
        qc[8:16] = _vec(cfg.accel_noise, 8, "accel_noise") ** 2
        qc[_C] = _vec(cfg.current_walk, 3, "current_walk") ** 2
        qc[_P] = _vec(cfg.param_walk, N_THETA, "param_walk") ** 2
        if self.has_bias:
            qc[_B] = float(cfg.gyro_bias_walk) ** 2
        self._qc = qc
        self._compiled = _compiled_prediction(vehicle, cfg.linearization, self.n)
        self.linearization = "numeric" if self._compiled is None else "compiled"
        self.names = STATE_NAMES + ("current_x", "current_y", "current_z") + PARAMETER_NAMES + (COM_SHIFT_NAME,) + (
            ("gyro_bias_x", "gyro_bias_y", "gyro_bias_z") if self.has_bias else ())
        self._limits = joint_stops(vehicle.limits)
        self.clones: list[_Clone] = []
        self.counters = {"predictions": 0, "updates": 0, "rejected": 0, "gated": 0, "repaired": 0,
                         "clones_dropped": 0, "stale": 0}
        self._gate = {m: float(chi2.ppf(cfg.gate_probability, m)) for m in range(1, 17)}
        self._h_base = self._base_jacobians()
        self._h_cache: dict = {}
        self._h_stacks: dict = {}
        self._blocks: dict = {}
        self._eyes: dict = {}
        self._models = {"ahrs": self._h_ahrs, "gyro": self._h_gyro, "dvl": self._h_dvl, "depth": self._h_depth,
                        "usbl": self._h_usbl, "encoders": self._h_encoders, "state": self._h_state}

    # ------------------------------------------------------------------ output
    def estimate(self) -> Estimate:
        """The current :class:`Estimate` (copies; ``cov`` without the clones; ``params`` the
        three hydrodynamic factors, the CG offset only in ``cov`` and :attr:`theta`)."""
        n = self.n
        return Estimate(t=self.t, x=self.x.copy(), current=self.current.copy(), params=modified_kwargs(self.theta[:3]),
                        cov=self.P[:n, :n].copy(), names=self.names)

    def mean_vector_error(self, x_true, current_true, theta_true, bias_true=None) -> np.ndarray:
        """(n,) the error ``truth - estimate`` in the filter's coordinates (for NEES);
        ``theta_true`` (4,), or (3,) for a plant whose CG is not shifted."""
        th = np.zeros(N_THETA)
        th[:len(theta_true)] = theta_true
        parts = [self.vehicle.difference(self.x, x_true), np.asarray(current_true, float) - self.current,
                 th - self.theta]
        if self.has_bias:
            if bias_true is None:
                raise ValueError("mean_vector_error: this filter estimates a gyro bias; pass bias_true (3,)")
            parts.append(np.asarray(bias_true, float) - self.gyro_bias)
        return np.concatenate(parts)

    def nees(self, error: np.ndarray) -> float:
        """``e' P^-1 e`` for an error (n,) from :meth:`mean_vector_error`."""
        n = self.n
        return float(error @ np.linalg.solve(self.P[:n, :n], error))

    # ------------------------------------------------------------------ prediction
    def predict(self, t: float, u) -> None:
        """Propagate the mean and covariance to time ``t`` [s] with the input ``u`` (3,) held,
        in steps of at most ``FilterConfig.max_step``.  A ``t`` at the filter's time (within
        ``STALE_TOLERANCE`` before it, the rounding of sample times) changes nothing.  A
        non-finite ``t``, a ``t`` earlier than that (the filter cannot go back: a silent no-op
        would leave the caller's clock and the filter's apart), or an input that is not 3
        finite numbers raises ValueError before anything changes."""
        t = float(t)
        if not math.isfinite(t):
            raise ValueError(f"NavigationFilter.predict: t must be a finite time [s], got {t}")
        dt = t - self.t
        if dt <= 1e-12:
            if dt < -STALE_TOLERANCE:
                raise ValueError(f"NavigationFilter.predict: t = {t!r} s is earlier than the filter's time "
                                 f"{self.t!r} s (by {-dt:.3g} s, more than STALE_TOLERANCE = {STALE_TOLERANCE:g} s): "
                                 "the filter only predicts forward")
            return
        u = np.asarray(u, dtype=float)
        if u.shape != (3,) or not math.isfinite(u @ u):
            raise ValueError(f"NavigationFilter.predict: u must be 3 finite numbers (f, tau_psi, tau_phi), got {u}")
        n_steps = max(1, math.ceil(dt / self.config.max_step - 1e-9))
        t0 = self.t
        for i in range(1, n_steps + 1):
            self._predict_step(t if i == n_steps else t0 + dt * i / n_steps, u)

    def _predict_step(self, t: float, u: np.ndarray) -> None:
        dt = t - self.t
        cur, th, n = self.current, self.theta, self.n
        if self._compiled is not None:
            f1, x_new, phi, p_core = self._compiled.step(self.x, u, cur, th, dt, self._qc, self.P[:n, :n])
            x_new = self._rk4(f1, u, dt) if self.config.integrator == "rk4" else x_new.copy()
        else:
            f1, a_mat, _, g_c, g_p = self.dyn.linearize(self.x, u, cur, th, error=True, inputs=False)
            x_new = self._rk4(f1, u, dt) if self.config.integrator == "rk4" else self._taylor2(f1, a_mat, dt)
            phi, q_d = transition(a_mat, g_c, g_p, dt, self._qc)
            p_core = phi @ self.P[:n, :n] @ phi.T
            p_core += q_d
        # the plant's stops and rate clamps, exact within the step (a clamp at its end let the
        # joint angles run ahead by accel dt^2 / 2: docs/estimation.md section 12)
        integrate_joint_limits(self.x[:9], self.x[9:], x_new[:9], x_new[9:], dt, *self._limits)
        if not math.isfinite(x_new @ x_new):
            raise FloatingPointError(f"NavigationFilter: the state became non-finite predicting to t = {t:.3f} s")
        self._propagate_covariance(phi, p_core, t)  # raises before the mean changes if P is not finite
        self.x = x_new
        self.t = float(t)
        self.counters["predictions"] += 1

    def _propagate_covariance(self, phi, p_core, t: float) -> None:
        """``P <- Phi P Phi' + Q_d`` by blocks: ``p_core`` (n, n) is the block of the filter's
        own components, already propagated; the USBL clones (``F = 0``, no noise) keep
        their block and their correlations are ``Phi P[:n, n:]``."""
        p_old, n = self.P, self.n
        if p_old.shape[0] == n:
            p_new = np.array(p_core)
        else:
            p_new = np.empty_like(p_old)
            p_new[:n, :n] = p_core
            cross = phi @ p_old[:n, n:]
            p_new[:n, n:] = cross
            p_new[n:, :n] = cross.T
            p_new[n:, n:] = p_old[n:, n:]
        if not math.isfinite(p_new.sum()):
            raise FloatingPointError(f"NavigationFilter: covariance became non-finite predicting to t = {t:.3f} s")
        self.P = p_new

    def _taylor2(self, f1, a_mat, h) -> np.ndarray:
        """Second-order Taylor step on the chart from the linearization already computed:
        ``x <- integrate(x, h f + h^2/2 f')`` with ``f' = [a; A[8:] f]`` (no further dynamics
        evaluations; the BCH terms of the SE(3) increment enter at O(h^3))."""
        fdot = np.empty(16)
        fdot[:8] = f1[8:]
        fdot[8:] = a_mat[8:] @ f1
        dx = h * f1 + (0.5 * h * h) * fdot
        out = np.empty(17)
        qn = pin.integrate(self.vehicle.model, self.x[:9], dx[:8])
        out[:9] = qn
        out[3:7] /= math.sqrt(qn[3:7] @ qn[3:7])
        out[9:] = self.x[9:] + dx[8:]
        return out

    def _rk4(self, f1, u, h) -> np.ndarray:
        """The plant's RK4 step (:func:`~deepleng_ctrl.model.dynamics.rk4_chart`) on the filter's
        model, its first stage ``f1`` (17,) given; the quaternion renormalized."""
        acc, cur, th = self.dyn.acceleration, self.current, self.theta
        qn, vn = rk4_chart(self.vehicle.model, self.x[:9], self.x[9:], h, lambda q, v: acc(q, v, u, cur, th),
                           a1=f1[8:])
        out = np.empty(17)
        out[:9] = qn
        out[3:7] /= math.sqrt(qn[3:7] @ qn[3:7])
        out[9:] = vn
        return out

    # ------------------------------------------------------------------ measurements
    def process(self, meas, u) -> bool:
        """Predict to the reading's time (if later than the filter's) and use it.

        Returns True if the reading changed the estimate (a USBL ping: if it was cloned).  A
        reading (other than a USBL fix, which refers to its ping) older than the filter's time
        by more than ``STALE_TOLERANCE``, or with a non-finite time, is not used: counted in
        ``counters["stale"]``, returns False (a stale ping makes no clone).  A reading the
        filter cannot take whatever its values (an unknown kind, a value or std of the wrong
        shape, a gyro reading without the bias state) raises ValueError before anything
        changes, so before the prediction to its time."""
        if meas.kind != "usbl_ping":
            self._check_reading(meas)
        if meas.kind != "usbl" and not self._is_current(meas.t):
            return False
        if meas.t > self.t + 1e-12 and meas.kind != "usbl":
            self.predict(meas.t, u)
        if meas.kind == "usbl_ping":
            self._clone(meas.t)
            return True
        return self._update(meas)

    def _is_current(self, t) -> bool:
        """Whether a reading at time ``t`` can be used now (finite, not older than the filter
        by more than ``STALE_TOLERANCE``); counts it as stale if not."""
        if math.isfinite(t) and t >= self.t - STALE_TOLERANCE:
            return True
        self.counters["stale"] += 1
        return False

    def process_all(self, readings, u) -> None:
        """:meth:`process` a time-ordered list of readings, those of one time (other than
        USBL pings and fixes) in one stacked update (:meth:`update_batch`).  Every reading is
        checked first as :meth:`process` checks it: one it refuses raises ValueError before
        any reading is used."""
        for m in readings:
            if m.kind != "usbl_ping":
                self._check_reading(m)
        i, n = 0, len(readings)
        while i < n:
            m = readings[i]
            if m.kind in ("usbl", "usbl_ping"):
                self.process(m, u)
                i += 1
                continue
            j = i + 1
            while j < n and readings[j].t == m.t and readings[j].kind not in ("usbl", "usbl_ping"):
                j += 1
            if not self._is_current(m.t):
                self.counters["stale"] += j - i - 1  # the group shares the time
                i = j
                continue
            if m.t > self.t + 1e-12:
                self.predict(m.t, u)
            if j == i + 1:
                self._update(m)
            else:
                self._update_batch(readings[i:j])
            i = j

    def _check_reading(self, meas) -> None:
        """ValueError naming the reading unless the filter can take its kind: a known kind
        (not a ping: :meth:`process` clones those), the gyro only with the bias state, a value
        and a std of the kind's shapes (:data:`READING_SIZES`; a missing value or std is not
        refused here, it is counted as rejected).  Changes nothing, so it runs before a
        prediction.  Run once per reading, at the public entry points (:meth:`process`,
        :meth:`process_all`, :meth:`update`, :meth:`update_batch`); what they call trusts it."""
        kind = meas.kind
        if kind not in self._models:
            raise ValueError(f"NavigationFilter: unknown measurement kind {kind!r} (one of "
                             f"{tuple(self._models)}, or 'usbl_ping' through process())")
        if kind == "gyro" and not self.has_bias:
            raise ValueError("NavigationFilter: a gyro reading needs gyro_bias=True")
        if meas.z is not None and meas.std is not None:
            _check_reading_shapes(kind, np.shape(meas.z), np.shape(meas.std))

    def _residual(self, meas):
        """``(r, H, std, clone index or None)`` of a reading, or None if it is unusable
        (counted).  ``H`` (m, n_all) may be a cached read-only array: never modify it.  The
        reading passed :meth:`_check_reading`."""
        z, std = meas.z, meas.std
        if z is None or std is None:
            self.counters["rejected"] += 1
            return None
        z, std = np.asarray(z, dtype=float), np.asarray(std, dtype=float)
        if not _usable(z, std):
            self.counters["rejected"] += 1
            return None
        out = self._models[meas.kind](meas, z)
        if out is None:  # e.g. a USBL fix without its clone, a zero quaternion
            self.counters["rejected"] += 1
            return None
        return out[0], out[1], std, out[2]

    def _residuals_valid(self, readings):
        """``(parts, stds)``: :meth:`_residual` of every reading (without its std) after one
        validity check of all values and stds, and the stds stacked; None if any reading
        is unusable or of an unknown kind (the caller checks them one by one and counts)."""
        models = self._models
        try:
            fns = [models[m.kind] for m in readings]
            z_all = np.concatenate([m.z for m in readings])
            std_all = np.concatenate([m.std for m in readings])
        except (KeyError, TypeError, ValueError):  # an unknown kind, a None value, a 0-d array
            return None
        if not _usable(z_all, std_all):
            return None
        parts = []
        for fn, m in zip(fns, readings):
            out = fn(m, np.asarray(m.z, dtype=float))
            if out is None:
                return None
            parts.append((out[0], out[1], None, out[2]))
        return parts, std_all

    def update(self, meas) -> bool:
        """Use one reading (a :class:`~deepleng_ctrl.sim.sensors.Measurement`) at the filter's
        time; returns False if it was rejected or gated (and counts it).  A USBL fix, used,
        gated or rejected, drops its ping's clone (a clone is the fix's only use, and
        ``counters["clones_dropped"]`` counts only pings whose fix never came)."""
        self._check_reading(meas)
        return self._update(meas)

    def _update(self, meas) -> bool:
        """:meth:`update` of a reading that passed :meth:`_check_reading`."""
        res = self._residual(meas)
        if res is None:
            if meas.kind == "usbl":  # e.g. a non-finite fix: its clone has no other use
                i = self._clone_index(meas.t)
                if i is not None:
                    self._drop_clone(i)
            return False
        r, h_mat, std, drop_clone = res
        ok = self._kalman(r, h_mat, std)
        if drop_clone is not None:
            self._drop_clone(drop_clone)
        return ok

    def update_batch(self, readings) -> int:
        """Use several readings of the filter's time (no USBL) in one Joseph update, each
        gated on its own marginal innovation ``r_i' S_ii^-1 r_i``; returns how many were used.
        USBL pings and fixes go through :meth:`process` (ValueError here)."""
        for m in readings:
            if m.kind in ("usbl", "usbl_ping"):
                raise ValueError(f"NavigationFilter.update_batch: a {m.kind!r} reading goes through process(), "
                                 "which keeps its clone")
        for m in readings:  # a refused one raises before any is used or counted
            self._check_reading(m)
        return self._update_batch(readings)

    def _update_batch(self, readings) -> int:
        """:meth:`update_batch` of readings that passed :meth:`_check_reading` (no USBL)."""
        fast = self._residuals_valid(readings)
        if fast is None:  # some reading is unusable: take them one by one (and count)
            parts, std = [res for res in map(self._residual, readings) if res is not None], None
        else:
            parts, std = fast
        if not parts:
            return 0
        if len(parts) == 1:
            r, h_mat = parts[0][:2]
        else:
            r = np.concatenate([p[0] for p in parts])
            h_mat = self._stacked_h(parts)
        if std is None:
            std = parts[0][2] if len(parts) == 1 else np.concatenate([p[2] for p in parts])
        sizes = tuple(p[0].shape[0] for p in parts)
        var = std * std
        ph = self.P @ h_mat.T
        s_mat = h_mat @ ph
        _diag(s_mat)[:] += var
        if len(sizes) > 1:
            # r' S^-1 r >= every marginal r_i' S_ii^-1 r_i (their difference is a Schur-complement
            # quadratic form): inside the smallest gate, every reading is inside its own
            chol, info = dpotrf(s_mat, lower=1, clean=1)
            if info == 0:
                w, _ = dpotrs(chol, r, lower=1)
                if r @ w <= self._gate[min(min(sizes), 16)]:
                    return len(sizes) if self._kalman(r, h_mat, std=None, var=var, gate=False, count=len(sizes),
                                                      pre=(ph, s_mat, chol)) else 0
        keep = self._marginal_gates(r, s_mat, sizes)
        if keep is None:  # a block of S is not positive definite: repair P once, as a single update does
            self._repair()
            ph, s_mat = self._innovation(h_mat, var)
            keep = self._marginal_gates(r, s_mat, sizes, one_by_one=True)
        used = len(keep)
        if not used:
            return 0
        if used < len(sizes):
            rows = np.concatenate(keep)
            r, h_mat, var = r[rows], h_mat[rows], var[rows]
            ph, s_mat = ph[:, rows], s_mat[np.ix_(rows, rows)]
        return used if self._kalman(r, h_mat, std=None, var=var, gate=False, count=used, pre=(ph, s_mat)) else 0

    def _marginal_gates(self, r, s_mat, sizes, *, one_by_one: bool = False) -> list | None:
        """Row indices (one array per kept reading) of the readings whose marginal statistic
        ``r_i' S_ii^-1 r_i`` is inside the gate (gated readings counted).  One factorization
        of the block diagonal of ``S`` (its Cholesky factor is the blocks' factors); if it
        fails, None, or with ``one_by_one`` the blocks checked one at a time, those that are
        not positive definite rejected and counted."""
        info_key = self._blocks.get(sizes)
        if info_key is None:
            starts = np.cumsum((0,) + sizes[:-1])
            mask = np.zeros((sum(sizes), sum(sizes)))
            for a, m in zip(starts, sizes):
                mask[a:a + m, a:a + m] = 1.0
            gates = np.array([self._gate[min(m, 16)] for m in sizes])
            rows = [np.arange(a, a + m) for a, m in zip(starts, sizes)]
            info_key = self._blocks[sizes] = (starts, mask, gates, rows)
        starts, mask, gates, rows = info_key
        if len(sizes) > 1:
            chol, info = dpotrf(s_mat * mask, lower=1, clean=1)
        else:
            chol, info = dpotrf(s_mat, lower=1, clean=1)
        if info == 0:
            w, _ = dpotrs(chol, r, lower=1)
            stats = np.add.reduceat(r * w, starts)
            ok = stats <= gates
            n_ok = int(ok.sum())
            self.counters["gated"] += len(sizes) - n_ok
            return rows if n_ok == len(sizes) else [rows[i] for i in np.flatnonzero(ok)]
        if not one_by_one:
            return None
        keep = []  # a block is not PD: one by one
        for blk in rows:
            c_b, info = dpotrf(s_mat[np.ix_(blk, blk)], lower=1, clean=1)
            if info != 0:
                self.counters["rejected"] += 1
                continue
            w, _ = dpotrs(c_b, r[blk], lower=1)
            if r[blk] @ w > self._gate[min(blk.shape[0], 16)]:
                self.counters["gated"] += 1
            else:
                keep.append(blk)
        return keep

    def _stacked_h(self, parts) -> np.ndarray:
        """The rows of the readings' ``H`` stacked (cached when every part is a cached constant)."""
        hs = [p[1] for p in parts]
        const = all(not h.flags.writeable for h in hs)
        key = tuple(id(h) for h in hs) if const else None
        if key is not None:
            h_mat = self._h_stacks.get(key)
            if h_mat is not None:
                return h_mat
        h_mat = np.vstack(hs)
        if key is not None:
            h_mat.setflags(write=False)
            self._h_stacks[key] = h_mat
        return h_mat

    def _innovation(self, h_mat, var):
        """``P H'`` and ``S = H P H' + R``."""
        ph = self.P @ h_mat.T
        s = h_mat @ ph
        _diag(s)[:] += var
        return ph, s

    def _kalman(self, r, h_mat, std, *, var=None, gate: bool = True, count: int = 1, pre=None) -> bool:
        """Gate (unless ``gate`` is False), then the Joseph-form update; LAPACK directly
        (numpy.linalg costs ~8 us a call).  ``count`` readings are counted as used; ``pre``
        = ``(P H', S)`` or ``(P H', S, chol(S))`` if already computed."""
        var = std * std if var is None else var
        if pre is not None and len(pre) == 3:
            ph, s, chol = pre
            info = 0
        else:
            ph, s = self._innovation(h_mat, var) if pre is None else pre
            chol, info = dpotrf(s, lower=1, clean=1)
        if info != 0:
            self._repair()
            ph, s = self._innovation(h_mat, var)
            chol, info = dpotrf(s, lower=1, clean=1)
            if info != 0:
                self.counters["rejected"] += count
                return False
        if gate:
            w, _ = dpotrs(chol, r, lower=1)
            if r @ w > self._gate[min(r.shape[0], 16)]:
                self.counters["gated"] += count
                return False
        sol, _ = dpotrs(chol, ph.T, lower=1)  # K' = S^-1 H P
        k = sol.T
        a = self._identity(ph.shape[0]) - k @ h_mat  # I - K H
        p_new = a @ self.P @ a.T
        p_new += (k * var) @ k.T
        self._inject(k @ r)  # raises before the covariance changes if the correction is not finite
        self.P = p_new
        self.counters["updates"] += count
        return True

    def _identity(self, n: int) -> np.ndarray:
        eye = self._eyes.get(n)
        if eye is None:
            eye = self._eyes[n] = np.eye(n)
            eye.setflags(write=False)
        return eye

    def _repair(self) -> None:
        p = 0.5 * (self.P + self.P.T)
        if not np.isfinite(p).all():
            raise FloatingPointError("NavigationFilter: the covariance is not finite")
        vals, vecs = np.linalg.eigh(p)
        self.P = (vecs * np.maximum(vals, float(self.config.min_eigenvalue))) @ vecs.T
        self.counters["repaired"] += 1

    def _inject(self, dx) -> None:
        x = np.empty(17)
        x[:9] = pin.integrate(self.vehicle.model, self.x[:9], dx[:8])
        np.add(self.x[9:], dx[8:16], out=x[9:])
        if not math.isfinite(x @ x):
            raise FloatingPointError("NavigationFilter: a correction made the state non-finite")
        self.x = x
        self.current = self.current + dx[_C]
        self.theta = self.theta + dx[_P]
        if self.has_bias:
            self.gyro_bias = self.gyro_bias + dx[_B]
        base = self.n  # the clones follow the filter's own components (as in _h_usbl, _drop_clone)
        for i, c in enumerate(self.clones):
            c.p = c.p + dx[base + 3 * i: base + 3 * i + 3]

    def _h_fixed(self, kind: str) -> np.ndarray:
        """The constant ``H`` (m, n_all) of ``kind`` at the present width (clones included),
        read-only and cached."""
        n_all = self.P.shape[0]
        h = self._h_cache.get((kind, n_all))
        if h is None:
            base = self._h_base[kind]
            h = np.zeros((base.shape[0], n_all))
            h[:, :base.shape[1]] = base
            h.setflags(write=False)
            self._h_cache[(kind, n_all)] = h
        return h

    def _base_jacobians(self) -> dict:
        """The constant measurement Jacobians over the first ``n`` error components."""
        def rows(m, *blocks):
            h = np.zeros((m, self.n))
            for row, col, val in blocks:
                h[row, col] = val
            return h
        eye3 = np.arange(3)
        out = {"ahrs": rows(3, (eye3, 3 + eye3, 1.0)), "dvl": rows(3, (eye3, 8 + eye3, 1.0)),
               "encoders": rows(4, (np.arange(4), [6, 7, 14, 15], 1.0)),
               "state": rows(16, (np.arange(16), np.arange(16), 1.0))}
        if self.has_bias:
            out["gyro"] = rows(3, (eye3, 11 + eye3, 1.0), (eye3, N_CORE + eye3, 1.0))
        return out

    def _h_ahrs(self, meas, z):
        r = _attitude_residual(self.x[3:7], z)
        return None if r is None else (r, self._h_fixed("ahrs"), None)

    def _h_gyro(self, meas, z):  # gyro_bias=True: checked by _check_reading
        return z - self.x[12:15] - self.gyro_bias, self._h_fixed("gyro"), None

    def _h_dvl(self, meas, z):
        return z - self.x[9:12], self._h_fixed("dvl"), None

    def _h_depth(self, meas, z):
        h = np.zeros((1, self.P.shape[0]))
        qx, qy, qz, qw = self.x[3:7].tolist()
        # -e_z' R: the third row of R(q), negated
        h[0, 0], h[0, 1], h[0, 2] = (-2.0 * (qx * qz - qw * qy), -2.0 * (qy * qz + qw * qx),
                                     -(1.0 - 2.0 * (qx * qx + qy * qy)))
        return z + self.x[2:3], h, None

    def _h_encoders(self, meas, z):
        return z - self.x[_ENC], self._h_fixed("encoders"), None

    def _h_state(self, meas, z):
        return self.vehicle.difference(self.x, z), self._h_fixed("state"), None

    # ------------------------------------------------------------------ USBL clones
    def _clone(self, t: float) -> None:
        """Append the world position now as a clone (augments P)."""
        n_all = self.P.shape[0]
        j = np.zeros((3, n_all))
        j[:, 0:3] = _rotation(self.x[3:7])
        pj = self.P @ j.T
        p_new = np.empty((n_all + 3, n_all + 3))
        p_new[:n_all, :n_all] = self.P
        p_new[:n_all, n_all:] = pj
        p_new[n_all:, :n_all] = pj.T
        p_new[n_all:, n_all:] = j @ pj
        self.P = p_new
        self.clones.append(_Clone(float(t), self.x[:3].copy()))

    def _clone_index(self, t: float) -> int | None:
        """The index of the (first) clone of the ping at time ``t`` (within 1e-9 s), or None."""
        for i, c in enumerate(self.clones):
            if abs(c.t - t) < 1e-9:
                return i
        return None

    def _h_usbl(self, meas, z):
        i = self._clone_index(meas.t)
        if i is None:
            return None
        h = np.zeros((3, self.P.shape[0]))
        col = self.n + 3 * i
        h[:, col:col + 3] = np.eye(3)
        return z - self.clones[i].p, h, i

    def _drop_clone(self, i: int) -> None:
        col = self.n + 3 * i
        keep = np.r_[0:col, col + 3:self.P.shape[0]]
        self.P = self.P[np.ix_(keep, keep)]
        del self.clones[i]

    def drop_clones_before(self, t: float) -> None:
        """Forget pings older than ``t`` whose fix never came (a dropout)."""
        i = 0
        while i < len(self.clones):
            if self.clones[i].t < t - 1e-9:
                self._drop_clone(i)
                self.counters["clones_dropped"] += 1
            else:
                i += 1
