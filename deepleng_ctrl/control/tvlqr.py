"""Time-varying LQR around a reference trajectory, in the package's tangent chart.

Error state and linearization
-----------------------------
The error is ``e = vehicle.difference(x_ref(t), x)`` (16,), the one chart of
:mod:`deepleng_ctrl.model.vehicle` (SE(3) logarithm on the hull pose, body frame; plain
differences on angles and velocities).  This replaces the seed paper's reduced quaternion
(Section "Trajectory Stabilization", whose ``q_w = 1 - sqrt(...)`` is wrong anyway) and
includes the hydrodynamic terms the paper's ``A`` matrix left out: the continuous error
dynamics ``e_dot = A_c e + B_c (u - u_ref)`` come from :meth:`Vehicle.linearize_error`
(the exact Jacobian of the full Fossen model, Fossen 2021 eq. 10.7, plus the SE(3) transport
block ``-ad(nu_ref)``).

Discretization (zero-order hold, exact): the controller runs at period ``dt`` and holds its
output.  At each knot ``t_k = t_0 + k dt``, ``A_c, B_c`` are evaluated at
``(x_ref(t_k), u_ref(t_k))`` and discretized exactly for a held input,
``[[A_d, B_d], [0, I]] = expm([[A_c, B_c], [0, 0]] dt)``, giving the discrete error dynamics

    e_{k+1} = A_k e_k + B_k (u_k - u_ff_k).

The feedforward ``u_ff_k`` stored in ``ReferenceLinearization.u`` is the mean of
``u_ref(t)`` over the hold interval ``[t_k, t_k + dt]`` (Simpson's rule on the reference's
piecewise-linear input): the held input that best reproduces the reference (the sample
``u_ref(t_k)`` would lag the reference by ``dt / 2``).  Knots after the trajectory's end
``t_f`` follow its trim continuation (final body twist and input held, see
:class:`deepleng_ctrl.trajectory.Trajectory`).

Riccati recursion (discrete, backward)
--------------------------------------
The final knot ``N`` is the first knot at or after ``t_f``.  The infinite-horizon LQR of the
trim there (``scipy.linalg.solve_discrete_are`` on ``A_N, B_N``) gives ``S_inf, K_inf``: the
terminal cost ``S_N = S_inf`` and the controller after ``t_f`` (seed paper, eq. for ``K^f``).
Then, for ``k = N-1 ... 0``::

    K_k = (R + B_k^T S_{k+1} B_k)^-1 B_k^T S_{k+1} A_k            (LU solve)
    S_k = Q + K_k^T R K_k + (A_k - B_k K_k)^T S_{k+1} (A_k - B_k K_k)   (Joseph form)

symmetrized at every step.  The Joseph form is a sum of positive semi-definite terms, so
``S_k`` stays symmetric PSD and ``R + B^T S B`` stays positive definite: the recursion
cannot fail the way the seed paper's continuous Riccati ODE with the infinite-horizon
terminal cost did (Discussion).

A trim at rest is not stabilizable (no thrust, no lateral authority): where the final DARE
has no stabilizing solution this is detected and a discounted DARE is used, recorded in
``TVLQR.terminal`` (``docs/control.md``).

Ill-conditioned final trims
---------------------------
A trim can also be stabilizable only just: a mode that is slowly unstable (the hull coasting
backwards, where its fins are ahead and destabilize yaw) and almost without authority (the
thrust near zero, so the vectored thruster hardly pushes sideways).  Then the plain DARE has
a finite, stabilizing solution, but an enormous one (``max|S| / max|Q|`` 1e7-2e8 against at
most 4e4 for the well-posed trims of the tuning runs), and its gains (``~ 1 / authority``)
travel back through the recursion into the maneuver: the fast climb's TVLQR had gains of
1.8e4 on its last knots, and a re-plan ending at zero thrust while still moving (europa,
monotonic climb) got thrust gains of 2600 N/m on a lateral error, so a 1 cm error drove the
thruster onto its stops.  Such a solution (``max|S| > MAX_COST_RATIO max|Q|``) is treated like
a non-stabilizing one: the discounted DARE is used, ``reason="ill-conditioned"`` in
``TVLQR.terminal``.  The mode left alone grows e-fold in about 100 s (the fast climb's final trim:
eigenvalue 1.0005 per 0.05 s step), far beyond the maneuver (``docs/control.md``).

Controller protocol (shared by every controller the simulator runs): ``u = ctrl(t, x)``,
``ctrl.reset()``, ``ctrl.dt`` (control period [s]), ``ctrl.info`` (dict of the last call),
``ctrl.name``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from ..checks import check_integer, check_number, check_positive
from ..model import dynamics as _dyn
from ..rotations import quat_to_matrix, slerp

__all__ = [
    "DEFAULT_MAX_ERROR",
    "DEFAULT_MAX_INPUT",
    "MAX_COST_RATIO",
    "TVLQR",
    "IntegralTVLQR",
    "OpenLoop",
    "ReferenceLinearization",
    "bryson",
    "check_lin_current",
    "check_weight",
    "dlqr",
    "expm_batched",
    "linearize_along",
    "riccati_recursion",
]

# Bryson's rule defaults: the error (tangent chart, 16) and input deviation (3) one would
# accept.  Position 0.05 m, attitude 0.2 rad, thruster angles 0.2 rad, linear velocity
# 0.2 m/s, angular velocity 0.2 rad/s, thruster rates 1 rad/s; thrust 20 N, joint torques
# 1 N m (the joints are light: 1 N m accelerates the thruster at ~80 rad/s^2).  Chosen on
# the planned maneuvers (bench/compare runs): a tighter position than attitude weight lets
# the hull crab into a current instead of drifting with it, and 0.05 m (vs 0.1 m) cut the
# nominal and mismatch final errors by 10-50 % at the cost of more noise sensitivity.
DEFAULT_MAX_ERROR = np.array([0.05, 0.05, 0.05, 0.2, 0.2, 0.2, 0.2, 0.2,
                              0.2, 0.2, 0.2, 0.2, 0.2, 0.2, 1.0, 1.0])
DEFAULT_MAX_INPUT = np.array([20.0, 1.0, 1.0])

_NX, _NDX, _NU = 17, 16, 3
_DISCOUNTS = (0.999, 0.99, 0.95, 0.9)
#: :func:`dlqr` uses a final-trim DARE solution only if ``max|S| <= MAX_COST_RATIO * max|Q|``
#: (module docstring, "Ill-conditioned final trims"): with Bryson's weights ``S_ii / Q_ii`` is
#: the cost-to-go of a tolerable error in control periods, and 1e6 periods (14 h at 20 Hz)
#: is beyond any maneuver; 25x above the largest ratio of a well-posed trim on the tuning
#: runs (4e4), 10-200x below the ill-posed ones (1e7-2e8).
MAX_COST_RATIO = 1e6


@dataclass(frozen=True, eq=False)
class ReferenceLinearization:
    """The reference sampled at the control period, with its discrete error dynamics.

    ``e_{k+1} = A[k] e_k + B[k] (u_k - u[k])`` for ``e = vehicle.difference(x[k], x)``.

    Attributes
    ----------
    dt : control period [s].
    times : (K+1,) knot times ``t_0 + k dt`` [s].
    x : (K+1, 17) reference states at the knots.
    u : (K+1, 3) feedforward inputs (mean of the reference input over ``[t_k, t_k + dt]``).
    A : (K+1, 16, 16) discrete (zero-order hold) error transition matrices.
    B : (K+1, 16, 3) discrete input matrices.
    final : index ``N`` of the final knot (first knot at or after the trajectory's end);
        knots after it (``extra_steps``) follow the trim continuation.
    A_c, B_c : (K+1, 16, 16), (K+1, 16, 3) the continuous Jacobians at the knots.
    current : (3,) world-frame current the linearization assumed, or None.
    """

    dt: float
    times: np.ndarray
    x: np.ndarray
    u: np.ndarray
    A: np.ndarray
    B: np.ndarray
    final: int
    A_c: np.ndarray
    B_c: np.ndarray
    current: np.ndarray | None = None

    @property
    def n_knots(self) -> int:
        return int(self.times.size)

    def knot(self, t: float) -> int:
        """Index of the knot whose hold interval contains ``t`` (clamped to ``[0, K]``);
        ValueError for a time that is not finite."""
        k = math.floor((check_number(t, "t") - self.times[0]) / self.dt + 1e-9)
        return min(max(k, 0), self.times.size - 1)


def _inputs_at(traj, times: np.ndarray) -> np.ndarray:
    """``traj.input`` at many times (N, 3): linear between knots, end values held outside
    (exactly ``Trajectory.input``, vectorized with ``np.interp``)."""
    return np.stack([np.interp(times, traj.t, traj.u[:, j]) for j in range(_NU)], axis=1)


def _hold_mean_inputs(traj, times: np.ndarray, dt: float) -> np.ndarray:
    """Mean of ``traj.input`` over ``[t, t + dt]`` for each ``t``: composite Simpson on 4
    sub-intervals, exact for linear pieces and within a few % of dt^2 |u''| at knots."""
    offsets = np.linspace(0.0, dt, 5)
    weights = np.array([1.0, 4.0, 2.0, 4.0, 1.0]) / 12.0
    samples = _inputs_at(traj, (times[:, None] + offsets[None, :]).ravel()).reshape(times.size, 5, _NU)
    return np.einsum("j,kjc->kc", weights, samples)


def _states_at(traj, times: np.ndarray) -> np.ndarray:
    """``traj.state`` at sorted ``times`` (N, 17): vectorized inside ``[t0, tf]`` (linear
    interpolation, slerp of the quaternion: the same formulas as ``Trajectory.state``), the
    trajectory's own trim continuation after ``tf``."""
    out = np.empty((times.size, _NX))
    inside = (times > traj.t[0]) & (times < traj.t[-1])
    out[times <= traj.t[0]] = traj.x[0]
    idx = np.flatnonzero(inside)
    if idx.size:
        k = np.clip(np.searchsorted(traj.t, times[idx], side="right") - 1, 0, traj.n - 2)
        s = (times[idx] - traj.t[k]) / (traj.t[k + 1] - traj.t[k])
        x0, x1 = traj.x[k], traj.x[k + 1]
        out[idx] = (1.0 - s)[:, None] * x0 + s[:, None] * x1
        out[idx, 3:7] = slerp(x0[:, 3:7], x1[:, 3:7], s)
    for i in np.flatnonzero(times >= traj.t[-1]):
        out[i] = traj.state(times[i])
    return out


def expm_batched(M: np.ndarray, order: int = 12) -> np.ndarray:
    """Matrix exponentials of a stack ``M (n, m, m)``: scaling and squaring of a Taylor series.

    One scaling ``2^-s`` for the whole stack brings every 1-norm to <= 0.25, where the
    order-12 Taylor remainder is below 0.25^13 / 13! ~ 1e-17; then ``s`` squarings.  Agrees
    with ``scipy.linalg.expm`` to ~1e-14 here (tested).  Written out because scipy's batched
    expm goes through multi-threaded BLAS, which on a loaded 2-core machine stalled for
    seconds (thread oversubscription); these small stacked products stay single-threaded
    and take ~7 ms for 400 19x19 blocks.
    """
    M = np.asarray(M, dtype=float)
    norm = float(np.abs(M).sum(axis=-2).max()) if M.size else 0.0
    if not math.isfinite(norm):
        raise ValueError("expm_batched: the matrices have non-finite entries")
    s = max(0, math.ceil(math.log2(norm / 0.25))) if norm > 0.25 else 0
    x = M / 2.0 ** s
    eye = np.eye(M.shape[-1])
    e = eye + x / order
    for j in range(order - 1, 0, -1):  # Horner: I + X/1 (I + X/2 (... (I + X/order)))
        e = eye + (x @ e) / j
    for _ in range(s):
        e = e @ e
    return e


def linearize_along(vehicle, traj, dt: float, *, extra_steps: int = 0, current=None) -> ReferenceLinearization:
    """Sample ``traj`` every ``dt`` and discretize its error dynamics (zero-order hold).

    Parameters
    ----------
    vehicle : Vehicle (the controller's model).
    traj : Trajectory, the reference.
    dt : control period [s] > 0.
    extra_steps : number of knots beyond the final knot (trim continuation), e.g. an MPC
        horizon.
    current : (3,) world-frame current [m/s] assumed by the model, or None.

    Returns
    -------
    ReferenceLinearization with ``K + 1 = N + 1 + extra_steps`` knots, ``N =
    ceil(duration / dt)``.
    """
    dt = check_positive(dt, "dt", "s")
    check_integer(extra_steps, "extra_steps", 0)
    current = vehicle.check_current(current)
    n_final = math.ceil(traj.duration / dt - 1e-9)
    if n_final < 1:
        raise ValueError(f"the trajectory ({traj.duration} s) is shorter than one control period ({dt} s)")
    times = traj.t0 + dt * np.arange(n_final + 1 + int(extra_steps))
    xs, us_sample = _states_at(traj, times), _inputs_at(traj, times)
    u_ff = _hold_mean_inputs(traj, times, dt)
    nk = times.size
    a_c = np.empty((nk, _NDX, _NDX))
    b_c = np.empty((nk, _NDX, _NU))
    blocks = np.zeros((nk, _NDX + _NU, _NDX + _NU))
    for k in range(nk):
        x = vehicle.check_x(xs[k], f"reference state at t = {times[k]:.4f} s")
        a, b = _dyn.linearize(vehicle, x, us_sample[k], current)
        a[:6, :6] = -_dyn.se3_ad(x[vehicle.nq:vehicle.nq + 6])  # as Vehicle.linearize_error
        a_c[k], b_c[k] = a, b
    blocks[:, :_NDX, :_NDX] = a_c * dt
    blocks[:, :_NDX, _NDX:] = b_c * dt
    expo = expm_batched(blocks)
    a_d = np.ascontiguousarray(expo[:, :_NDX, :_NDX])
    b_d = np.ascontiguousarray(expo[:, :_NDX, _NDX:])
    if not (np.all(np.isfinite(a_d)) and np.all(np.isfinite(b_d))):
        bad = int(np.flatnonzero(~np.isfinite(a_d).all(axis=(1, 2)) | ~np.isfinite(b_d).all(axis=(1, 2)))[0])
        raise ValueError(f"the discretized linearization is not finite at knot {bad} (t = {times[bad]:.4f} s)")
    for arr in (times, xs, u_ff, a_d, b_d, a_c, b_c):
        arr.setflags(write=False)
    return ReferenceLinearization(dt=dt, times=times, x=xs, u=u_ff, A=a_d, B=b_d, final=n_final,
                                  A_c=a_c, B_c=b_c, current=current)


def bryson(max_error=None, max_input=None):
    """Bryson's rule: ``Q = diag(1 / max_error^2)``, ``R = diag(1 / max_input^2)``.

    Parameters
    ----------
    max_error : (16,) acceptable error per tangent-chart component (position [m], rotation
        [rad], thruster angles [rad], body linear velocity [m/s], angular velocity [rad/s],
        thruster rates [rad/s]); ``inf`` means unweighted.  Default :data:`DEFAULT_MAX_ERROR`.
    max_input : (3,) acceptable input deviation (thrust [N], joint torques [N m]).
        Default :data:`DEFAULT_MAX_INPUT`.

    Returns
    -------
    Q (16, 16), R (3, 3) diagonal.
    """
    e = DEFAULT_MAX_ERROR if max_error is None else np.asarray(max_error, dtype=float)
    m = DEFAULT_MAX_INPUT if max_input is None else np.asarray(max_input, dtype=float)
    if e.shape != (_NDX,):
        raise ValueError(f"max_error must have shape ({_NDX},), got {e.shape}")
    if m.shape != (_NU,):
        raise ValueError(f"max_input must have shape ({_NU},), got {m.shape}")
    if np.any(np.isnan(e)) or np.any(e <= 0.0):
        raise ValueError(f"max_error entries must be > 0 (inf allowed), got {e}")
    if not np.all(np.isfinite(m)) or np.any(m <= 0.0):
        raise ValueError(f"max_input entries must be finite and > 0, got {m}")
    return np.diag(1.0 / e ** 2), np.diag(1.0 / m ** 2)


def check_weight(mat, n: int, name: str, *, definite: bool) -> np.ndarray:
    """``mat`` as a finite symmetric ``(n, n)`` weight, positive definite (``definite``) or
    semidefinite, symmetrized; ValueError naming ``name`` otherwise.  One check for every
    tracker (TVLQR, the QP tracker, the NMPC), so a weight one accepts the others accept:
    symmetric to 1e-9 relative, eigenvalues above ``-1e-10 max|mat|`` (semidefinite)."""
    mat = np.asarray(mat, dtype=float)
    if mat.shape != (n, n) or not np.all(np.isfinite(mat)):
        raise ValueError(f"{name} must be a finite ({n}, {n}) matrix, got shape {mat.shape}")
    if not np.allclose(mat, mat.T, rtol=1e-9, atol=1e-12 * max(1.0, float(np.abs(mat).max()))):
        raise ValueError(f"{name} must be symmetric")
    low = float(np.linalg.eigvalsh(mat).min())
    if (definite and low <= 0.0) or low < -1e-10 * max(1.0, float(np.abs(mat).max())):
        kind = "positive definite" if definite else "positive semidefinite"
        raise ValueError(f"{name} must be {kind}; its smallest eigenvalue is {low:.3g}")
    return 0.5 * (mat + mat.T)


def _check_weights(Q, R, nx: int = _NDX, nu: int = _NU):
    return check_weight(Q, nx, "Q", definite=False), check_weight(R, nu, "R", definite=True)


def check_lin_current(lin, current):
    """The current a tracker built on ``lin`` assumes: ``current`` if given (it must be the
    one ``lin`` was linearized with, None and zero alike), else ``lin.current``.  ValueError
    when they differ: the gains would be those of another plant than the one reported."""
    if current is None:
        return lin.current
    have = np.zeros(3) if lin.current is None else np.asarray(lin.current, dtype=float)
    want = np.asarray(current, dtype=float)
    if want.shape != have.shape or not np.allclose(want, have, rtol=0.0, atol=1e-12):
        raise ValueError(f"current {want.tolist()} differs from the one lin was linearized with "
                         f"({None if lin.current is None else have.tolist()}): linearize with it, or pass lin alone")
    return current


def _gain(a, b, s, r):
    """``(R + B^T S B)^-1 B^T S A`` by Cholesky."""
    sb = s @ b
    h = r + b.T @ sb
    return sla.cho_solve(sla.cho_factor(0.5 * (h + h.T)), sb.T @ a)


def dlqr(A, B, Q, R, max_cost_ratio: float | None = None):
    """Infinite-horizon discrete LQR with a checked, possibly discounted, solution.

    Parameters
    ----------
    A (16, 16), B (16, 3) : discrete system.  Q (16, 16), R (3, 3) : weights.
    max_cost_ratio : a solution is used only if ``max|S| <= max_cost_ratio * max|Q|``
        (default :data:`MAX_COST_RATIO`; None: the default).  A trim that is stabilizable
        only through a mode with almost no authority has a finite but enormous ``S`` whose
        gains (``~ 1 / authority``) the backward recursion carries into the maneuver (module
        docstring, "Ill-conditioned final trims"); the next discount is tried instead.

    Returns
    -------
    S (16, 16), K (3, 16), info dict: ``status`` ("stabilizing", or "discounted" when the
    plain DARE has no stabilizing solution or an ill-conditioned one, see the module
    docstring), ``gamma`` (1 or the discount used), ``spectral_radius`` of ``A - B K``,
    ``max_abs_S``, ``cost_ratio`` (``max|S| / max|Q|``), ``residual`` (relative DARE
    residual), and for a fallback ``undiscounted`` (what the plain DARE gave) and
    ``reason`` ("not stabilizing" or "ill-conditioned").  If every solution found is over
    the cost bound, the first of them is returned with ``ill_conditioned=True``.

    Raises
    ------
    ValueError if no discount in (0.999, 0.99, 0.95, 0.9) gives a finite solution either.
    """
    A, B = np.asarray(A, dtype=float), np.asarray(B, dtype=float)
    if A.ndim != 2 or A.shape[0] != A.shape[1] or B.ndim != 2 or B.shape[0] != A.shape[0]:
        raise ValueError(f"dlqr needs A (n, n) and B (n, p), got {A.shape} and {B.shape}")
    Q, R = _check_weights(Q, R, A.shape[0], B.shape[1])
    ratio_max = MAX_COST_RATIO if max_cost_ratio is None else float(max_cost_ratio)
    if not ratio_max > 0.0:
        raise ValueError(f"max_cost_ratio must be positive, got {max_cost_ratio}")
    q_scale = max(float(np.abs(Q).max()), 1e-300)
    attempts, over_bound = [], None
    for gamma in (1.0,) + _DISCOUNTS:
        g = math.sqrt(gamma)
        try:
            s = sla.solve_discrete_are(g * A, g * B, Q, R)
        except (np.linalg.LinAlgError, ValueError) as exc:
            attempts.append({"gamma": gamma, "error": str(exc)})
            continue
        s = 0.5 * (s + s.T)
        k = _gain(g * A, g * B, s, R)
        acl = g * (A - B @ k)
        rho = float(np.max(np.abs(np.linalg.eigvals(acl))))
        ga, gb = g * A, g * B
        res = ga.T @ s @ ga - s - ga.T @ s @ gb @ k + Q
        rel = float(np.abs(res).max() / max(1.0, np.abs(s).max()))
        rec = {"gamma": gamma, "spectral_radius": rho, "max_abs_S": float(np.abs(s).max()),
               "cost_ratio": float(np.abs(s).max()) / q_scale, "residual": rel,
               "spectral_radius_undiscounted": float(np.max(np.abs(np.linalg.eigvals(A - B @ k))))}
        if np.all(np.isfinite(s)) and rho < 1.0 - 1e-9 and rel < 1e-6:
            if rec["cost_ratio"] <= ratio_max:
                return s, k, _dlqr_info(rec, attempts, over_bound)
            if over_bound is None:
                over_bound = (s, k, rec, list(attempts))
        attempts.append(rec)
    if over_bound is not None:  # nothing within the bound: the first usable solution, flagged
        s, k, rec, before = over_bound
        return s, k, dict(_dlqr_info(rec, before, None), ill_conditioned=True)
    raise ValueError(f"the final-trim DARE has no usable solution, even discounted: {attempts}")


def _dlqr_info(rec: dict, attempts: list, over_bound) -> dict:
    """:func:`dlqr`'s ``info`` for the solution ``rec`` after the rejected ``attempts``;
    ``over_bound`` the first usable solution rejected by the cost bound (None if none was):
    the plain DARE's was ill-conditioned if it is that one."""
    if rec["gamma"] == 1.0:
        return dict(rec, status="stabilizing")
    ill = over_bound is not None and over_bound[2]["gamma"] == 1.0
    return dict(rec, status="discounted", undiscounted=attempts[0], attempts=attempts,
                reason="ill-conditioned" if ill else "not stabilizing")


def riccati_recursion(A, B, Q, R, S_N, times=None):
    """Backward discrete Riccati recursion (Joseph form, see the module docstring).

    Parameters
    ----------
    A (n, m, m), B (n, m, p) : discrete system at knots ``0 .. n-1``.
    Q (m, m), R (p, p) : weights.  S_N (m, m) : terminal cost at knot ``n``.
    times : (>= n,) knot times, only for error messages.

    Returns
    -------
    K (n, p, m), S (n, m, m) with ``u_k = -K_k e_k`` optimal for ``sum e^T Q e + u^T R u +
    e_n^T S_N e_n``.  Raises ValueError if S becomes non-finite (it cannot for PSD ``S_N``,
    PSD ``Q`` and PD ``R``; reported with the knot if it does).
    """
    A, B = np.asarray(A, dtype=float), np.asarray(B, dtype=float)
    if A.ndim != 3 or A.shape[1] != A.shape[2] or B.ndim != 3 or B.shape[:2] != A.shape[:2]:
        raise ValueError(f"riccati_recursion needs A (n, m, m) and B (n, m, p), got {A.shape} and {B.shape}")
    m, p = B.shape[1:]
    for name, mat, size in (("Q", Q, m), ("R", R, p), ("S_N", S_N, m)):
        if np.shape(mat) != (size, size):
            raise ValueError(f"riccati_recursion: {name} must be ({size}, {size}), got {np.shape(mat)}")
    n = A.shape[0]
    K = np.empty((n, B.shape[2], A.shape[1]))
    S = np.empty((n, A.shape[1], A.shape[1]))
    solve = np.linalg.solve
    s = S_N
    for k in range(n - 1, -1, -1):
        a, b = A[k], B[k]
        sb = s @ b
        # R + B^T S B is positive definite by construction (S PSD, R PD); a small LU solve is
        # the cheapest accurate way here (scipy's cho_* wrappers cost more than the solve)
        kk = solve(R + b.T @ sb, sb.T @ a)
        acl = a - b @ kk
        s = Q + kk.T @ (R @ kk) + acl.T @ (s @ acl)
        s = 0.5 * (s + s.T)
        K[k] = kk
        S[k] = s
    finite = np.isfinite(S).all(axis=(1, 2))
    if not finite.all():
        bad = int(np.flatnonzero(~finite).max())
        when = "" if times is None else f" (t = {times[bad]:.3f} s)"
        raise ValueError(f"Riccati recursion produced a non-finite S at knot {bad}{when}")
    return K, S


class OpenLoop:
    """Open-loop feedforward: ``u = traj.input(t)`` (the planned input, no feedback).

    Follows the controller protocol (``__call__(t, x)``, ``reset()``, ``dt``, ``info``,
    ``name``).  ``dt`` [s] is the rate at which the simulator samples it.
    """

    name = "open_loop"

    def __init__(self, traj, dt: float = 0.05):
        self.traj = traj
        self.dt = check_positive(dt, "dt", "s")
        self.info: dict = {}

    def reset(self) -> None:
        self.info = {}

    def __call__(self, t: float, x) -> np.ndarray:
        return self.traj.input(t)


class TVLQR:
    """Time-varying LQR tracking ``traj`` (see the module docstring for the equations).

    Parameters
    ----------
    vehicle : Vehicle, the controller's (nominal) model.
    traj : Trajectory, the reference.
    dt : control period [s] (the simulator holds the output for ``dt``).
    Q (16, 16), R (3, 3) : weights on the error ``difference(x_ref, x)`` and on
        ``u - u_ff``; default :func:`bryson` with its defaults.
    current : (3,) world-frame current [m/s] the model assumes, or None.
    lin : a ReferenceLinearization to reuse (its ``dt`` must equal ``dt``).
    terminal_cost : (16, 16) PSD ``S_N`` replacing the final-trim DARE solution in the
        recursion (``K_inf``, ``S_inf`` and the controller after ``t_f`` are still the DARE's).

    Attributes
    ----------
    K : (K+1, 3, 16) gains at the knots (``K[k] = K_inf`` for ``k >= N``).
    S : (K+1, 16, 16) cost-to-go matrices (``S[k] = S_inf`` for ``k > N``; ``S[N]`` is
        ``terminal_cost`` if given, else ``S_inf``).
    current : the world current [m/s] the model assumes (``lin.current`` if not given).
    K_inf (3, 16), S_inf (16, 16) : infinite-horizon LQR of the final trim.
    terminal : dict from :func:`dlqr` (status of the final-trim DARE).
    lin : ReferenceLinearization.
    info : dict of the last call: ``k`` (knot), ``phase`` ("track" or "hold"), ``error_norm``.
    """

    name = "tvlqr"

    def __init__(self, vehicle, traj, dt: float = 0.05, Q=None, R=None, *, current=None, lin=None,
                 terminal_cost=None):
        self.vehicle = vehicle
        self.traj = traj
        dt = check_positive(dt, "dt", "s")
        if lin is None:
            lin = linearize_along(vehicle, traj, dt, current=current)
        elif abs(lin.dt - dt) > 1e-12:
            raise ValueError(f"lin.dt = {lin.dt} differs from dt = {dt}")
        self.current = check_lin_current(lin, current)
        self.lin = lin
        self.dt = lin.dt
        if Q is None or R is None:
            q0, r0 = bryson()
            Q = q0 if Q is None else Q
            R = r0 if R is None else R
        self.Q, self.R = _check_weights(Q, R)
        n = lin.final
        self.S_inf, self.K_inf, self.terminal = dlqr(lin.A[n], lin.B[n], self.Q, self.R)
        nk = lin.n_knots
        self.K = np.empty((nk, _NU, _NDX))
        self.S = np.empty((nk, _NDX, _NDX))
        self.K[n:] = self.K_inf
        self.S[n:] = self.S_inf
        s_n = self.S_inf
        if terminal_cost is not None:
            s_n = self.S[n] = check_weight(terminal_cost, _NDX, "terminal_cost", definite=False)
        self.K[:n], self.S[:n] = riccati_recursion(lin.A[:n], lin.B[:n], self.Q, self.R, s_n, lin.times)
        for arr in (self.K, self.S):
            arr.setflags(write=False)
        self._t_hold = float(lin.times[n])
        self._nq = vehicle.nq
        self.info: dict = {}

    def reset(self) -> None:
        self.info = {}

    def _reference_and_error(self, t: float, x):
        """(knot k, reference state, feedforward input, tangent error difference(x_ref, x))."""
        lin = self.lin
        k = lin.knot(t)
        if abs(t - lin.times[k]) < 1e-9:
            x_ref, u_ff = lin.x[k], lin.u[k]
        else:
            x_ref, u_ff = self.traj.state(t), (lin.u[-1] if t > lin.times[-1] else self.traj.input(t))
        return k, x_ref, u_ff, self.vehicle.difference(x_ref, x)

    def __call__(self, t: float, x) -> np.ndarray:
        """``u = u_ff_k - K_k difference(x_ref(t), x)`` with ``k`` the knot of ``t``.

        On a knot the reference is ``lin.x[k]`` and the feedforward ``lin.u[k]``; between knots
        (an off-grid call) ``traj.state(t)`` and ``traj.input(t)``.  After the last knot the
        trim continuation with ``K_inf``.  The output is not clipped: the plant saturates.
        """
        k, x_ref, u_ff, e = self._reference_and_error(t, x)
        u = u_ff - self.K[k] @ e
        self.info = {"k": k, "phase": "track" if t < self._t_hold else "hold", "error_norm": float(e @ e) ** 0.5}
        return u


class IntegralTVLQR(TVLQR):
    """TVLQR with integral action on the position error (rejects a constant current).

    The plain design (``K``, ``S``, ``K_inf``, ``S_inf``, ``lin``: what the QP tracker reuses)
    is built as in :class:`TVLQR`; on top, the error is augmented with the integral of the
    world-frame position error ``z_W = int (p - p_ref) dt`` [m s], expressed in the
    reference's body axes for the gain (``z = R_ref^T z_W``, the axes of the tangent position
    components ``e[:3]``), with the discrete model ``z_{k+1} = z_k + dt e_k[:3]``
    (the rotation of the reference frame over one period is neglected in the design).  The
    augmented system's final-trim DARE (:func:`dlqr`, discounted if needed) and Riccati
    recursion give ``K_i (K+1, 3, 19)``; the law is ``u = u_ff - K_i [e; z]``.

    Anti-windup: ``z_W`` is clamped to ``|z| <= integral_limit`` per axis.

    Parameters
    ----------
    max_integral : Bryson scale of the integral state [m s] (``Q_z = I / max_integral^2``).
    integral_limit : clamp of each integral component [m s] (default ``3 max_integral``).
    Other parameters as :class:`TVLQR`.

    Attributes
    ----------
    K_i (K+1, 3, 19), S_i (K+1, 19, 19), terminal_i (the augmented DARE's status); ``info``
    adds ``integral`` (3,) [m s] (world axes).
    """

    name = "tvlqr_i"

    def __init__(self, vehicle, traj, dt: float = 0.05, Q=None, R=None, *, current=None, lin=None,
                 max_integral: float = 1.0, integral_limit: float | None = None):
        super().__init__(vehicle, traj, dt, Q, R, current=current, lin=lin)
        max_integral = check_positive(max_integral, "max_integral", "m s")
        self.integral_limit = (3.0 * max_integral if integral_limit is None
                               else check_positive(integral_limit, "integral_limit", "m s"))
        lin, nk, n, na = self.lin, self.lin.n_knots, self.lin.final, _NDX + 3
        a = np.zeros((nk, na, na))
        a[:, :_NDX, :_NDX] = lin.A
        a[:, _NDX:, _NDX:] = np.eye(3)
        a[:, _NDX:, :3] = self.dt * np.eye(3)
        b = np.zeros((nk, na, _NU))
        b[:, :_NDX] = lin.B
        q = np.zeros((na, na))
        q[:_NDX, :_NDX] = self.Q
        q[_NDX:, _NDX:] = np.eye(3) / max_integral ** 2
        s_inf, k_inf, self.terminal_i = dlqr(a[n], b[n], q, self.R)
        self.K_i = np.empty((nk, _NU, na))
        self.S_i = np.empty((nk, na, na))
        self.K_i[n:], self.S_i[n:] = k_inf, s_inf
        self.K_i[:n], self.S_i[:n] = riccati_recursion(a[:n], b[:n], q, self.R, s_inf, lin.times)
        for arr in (self.K_i, self.S_i):
            arr.setflags(write=False)
        self.reset()

    def reset(self) -> None:
        self.info = {}
        self._z = np.zeros(3)

    def __call__(self, t: float, x) -> np.ndarray:
        """``u = u_ff_k - K_i[k] [difference(x_ref, x); R_ref^T z_W]``, then ``z_W += dt (p - p_ref)``."""
        k, x_ref, u_ff, e = self._reference_and_error(t, x)
        rot = quat_to_matrix(x_ref[3:7])
        kk = self.K_i[k]
        u = u_ff - kk[:, :_NDX] @ e - kk[:, _NDX:] @ (rot.T @ self._z)
        np.clip(self._z + self.dt * (np.asarray(x, dtype=float)[:3] - x_ref[:3]), -self.integral_limit,
                self.integral_limit, out=self._z)
        self.info = {"k": k, "phase": "track" if t < self._t_hold else "hold", "error_norm": float(e @ e) ** 0.5,
                     "integral": self._z.tolist()}
        return u
