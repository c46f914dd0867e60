"""Constraint-aware linearized tracker: a linear time-varying MPC solved with proxsuite.

The tracker works on the error state ``e = Vehicle.difference(x_ref, x)`` (16,) in the
package's one tangent chart and on the input deviation ``du = u - u_ff`` (3,), with the
TVLQR's discrete error dynamics (:mod:`deepleng_ctrl.control.tvlqr`: exact zero-order-hold
discretization of ``Vehicle.linearize_error``, hydrodynamics included)
``e_{k+1} = A_k e_k + B_k du_k``.  At knot ``k`` the QP over the horizon ``N`` is the
finite-horizon LQR problem (Bryson & Ho, *Applied Optimal Control*, ch. 2) with
constraints, condensed (Borrelli, Bemporad & Morari, *Predictive Control for Linear and
Hybrid Systems*, sec. 11.3)::

    min  1/2 sum_{j<N} (e_j' Q e_j + du_j' R du_j) + 1/2 e_N' S_{k+N} e_N + w1 sum(s) + 1/2 w2 |s|^2
    s.t. e_0 = e (measured),  e_{j+1} = A_{k+j} e_j + B_{k+j} du_j
         u_lo <= u_ff_{k+j} + du_j <= u_hi              (hard, j = 0..N-1: f, tau_psi, tau_phi)
         lo_c - s_c <= x_ref_{k+j}[c] + e_j[c] <= hi_c + s_c,   s >= 0
                 (soft, j in soft_steps; c = psi, phi: angle limits; psi_dot, phi_dot: rate limits)

``S_{k+N}`` is the TVLQR's cost-to-go, so without active constraints the first input is
exactly the TVLQR's (tested to 1e-6).  One slack per soft component keeps the QP feasible.

Innovation variables (default): with the unconstrained minimizer ``z* = M_k e`` and the
reverse Cholesky factor ``H_k = L' L``, ``T_k = L^-1``, the inputs are ``z = M_k e + T_k w``:
the Hessian is the identity, the linear term constant, the measured error moves only the
bounds, and ``w = 0`` is the TVLQR's plan.  Everything independent of the measured state is
precomputed per start knot; a control step is one ``difference``, one matrix-vector product
and a warm-started proxsuite ``update`` + ``solve``, whose solution is then recomputed on its
active set (``polish``, :func:`~.active_set.polish_qp`: runs repeat bit for bit in any
process).  ``variables="input"`` keeps the plain condensed form.

Two solver settings are needed for correctness: ``check_duality_gap`` (warm-started stale
multipliers otherwise pass the residual tests at iteration 0) and a vanishing
``eps_primal_inf`` (proxsuite's infeasibility heuristic flags these feasible QPs).  A QP
that is not solved is replaced by the TVLQR's input for that step and counted in ``info``.

Derivation, solver notes, the settings measured and dropped, and the comparison with OSQP:
``docs/control.md``.
"""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as _sparse
from proxsuite import proxqp

from .active_set import polish_qp
from .tvlqr import check_lin_current, check_weight
from ..checks import check_integer, check_positive

__all__ = ["QPTracker", "check_input_box", "condense", "configure_warm_started", "default_soft_steps"]

# soft state components: thruster angles (psi, phi) and their rates
_SOFT_TANGENT = np.array([6, 7, 14, 15])  # indices in the tangent error (16,)
_SOFT_STATE = np.array([7, 8, 15, 16])    # the same components in the state (17,)
_NS = _SOFT_TANGENT.size

_DENSE_BACKEND = proxqp.dense.DenseBackend.PrimalDualLDLT
_N_SOFT_STEPS = 7  # default number of horizon steps with soft angle and rate bounds
_MU_IN = 1e-3

_STATUS_NAMES = {
    proxqp.PROXQP_SOLVED: "solved",
    proxqp.PROXQP_MAX_ITER_REACHED: "max_iter_reached",
    proxqp.PROXQP_PRIMAL_INFEASIBLE: "primal_infeasible",
    proxqp.PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE: "solved_closest_primal_feasible",
    proxqp.PROXQP_DUAL_INFEASIBLE: "dual_infeasible",
    proxqp.PROXQP_NOT_RUN: "not_run",
}


def default_soft_steps(horizon: int) -> np.ndarray:
    """Horizon steps where the soft thruster angle and rate bounds are imposed by default:
    about 7 steps, geometrically spaced from 1 to ``horizon`` (dense where the plan is applied,
    sparse further out; all steps for ``horizon <= 7``).  For N = 20: 1, 2, 3, 4, 7, 12, 20."""
    horizon = int(horizon)
    if horizon <= _N_SOFT_STEPS:
        return np.arange(1, horizon + 1)
    return np.unique(np.rint(np.geomspace(1.0, horizon, _N_SOFT_STEPS)).astype(int))


def condense(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Stacked prediction matrices of ``e_{j+1} = A_j e_j + B_j du_j``, ``j = 0..N-1``.

    Parameters
    ----------
    A : (N, nx, nx) discrete state matrices along the horizon.
    B : (N, nx, nu) discrete input matrices.

    Returns
    -------
    Phi : (N, nx, nx), ``Phi[j-1] = A_{j-1} ... A_0`` so that ``e_j = Phi[j-1] e_0 + ...``.
    Gamma : (N, nx, N nu), ``e_j = Phi[j-1] e_0 + Gamma[j-1] dU`` with
        ``dU = [du_0; ...; du_{N-1}]`` (columns of inputs at or after step ``j`` are zero).
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    if A.ndim != 3 or A.shape[1] != A.shape[2] or B.ndim != 3 or B.shape[:2] != A.shape[:2]:
        raise ValueError(f"condense needs A (N, nx, nx) and B (N, nx, nu), got {A.shape} and {B.shape}")
    n, nx, nu = B.shape
    phi = np.empty((n, nx, nx))
    gamma = np.zeros((n, nx, n * nu))
    phi[0] = A[0]
    gamma[0, :, :nu] = B[0]
    for j in range(1, n):
        phi[j] = A[j] @ phi[j - 1]
        gamma[j, :, :j * nu] = A[j] @ gamma[j - 1, :, :j * nu]
        gamma[j, :, j * nu:(j + 1) * nu] = B[j]
    return phi, gamma


def check_input_box(u_lower, u_upper, nu: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """``(u_lower, u_upper)`` as float arrays ``(nu,)`` with lower < upper, or ValueError.

    The thrust (component 0) must be finite; the others (the joint torques) may be unbounded
    (``-inf`` / ``+inf``), as :class:`~deepleng_ctrl.model.VehicleLimits` allows: the vehicle's
    own box must pass, since ``reset`` and a told limit hand it back.  NaN is refused."""
    lo, hi = np.array(u_lower, dtype=float), np.array(u_upper, dtype=float)
    if lo.shape != (nu,) or hi.shape != (nu,):
        raise ValueError(f"input limits must be two ({nu},) arrays, got shapes {lo.shape} and {hi.shape}")
    if np.any(np.isnan(lo)) or np.any(np.isnan(hi)):
        raise ValueError(f"input limits must be numbers or +-inf, got {lo} and {hi}")
    if not (np.isfinite(lo[0]) and np.isfinite(hi[0])):
        raise ValueError(f"the thrust limits (component 0) must be finite, got {lo[0]} and {hi[0]}")
    if not np.all(lo < hi):
        raise ValueError(f"input limits need lower < upper in every component, got {lo} and {hi}")
    return lo, hi


def _reverse_cholesky_inverse(h: np.ndarray) -> np.ndarray:
    """Batched ``T`` lower triangular with ``T' h T = I`` (``h = L' L``, ``T = L^-1``).

    h : (K, n, n) symmetric positive definite.  Returns T (K, n, n).  The reverse
    (upper-lower) factorization keeps ``T`` causal: the input at step ``j`` depends on the
    innovations ``w_0 .. w_j`` only, like the Riccati form ``du_j = -K_j e_j + W_j^(-1/2) w_j``."""
    flipped = np.linalg.cholesky(h[:, ::-1, ::-1])  # P h P = F F', F lower
    upper = np.ascontiguousarray(np.swapaxes(flipped, 1, 2))  # F' upper; P F' P = L lower
    eye = np.broadcast_to(np.eye(h.shape[1]), h.shape)
    inv_upper = np.linalg.solve(upper, eye)  # (F')^-1, upper triangular
    return np.ascontiguousarray(inv_upper[:, ::-1, ::-1])  # T = P (F')^-1 P = L^-1


def _fixed_pattern_csc(mat: np.ndarray, pattern: np.ndarray):
    """CSC matrix holding ``mat``'s entries at every True of ``pattern`` (zeros included)."""
    rows, cols = np.nonzero(pattern.T)[::-1]  # column-major order
    return _sparse.csc_matrix((mat[rows, cols], (rows, cols)), shape=mat.shape)


def configure_warm_started(qp, *, max_iter: int, max_iter_in: int, eps_abs: float) -> None:
    """Settings of a warm-started proxsuite QP that is feasible by construction (soft state
    bounds, a non-empty input box): iteration caps, absolute tolerance only, and

    * termination on the duality gap too: with a warm start from the previous solution the
      primal and dual residuals alone can pass at iteration 0 with stale multipliers on
      constraints that are no longer active (a non-optimal point; seen here, tested);
    * proxsuite's infeasibility test effectively off: it is a heuristic on one inner step's
      dual direction, and with its default threshold it flagged feasible QPs (3 of 260 steps
      on the monotonic climb, a cold start under tight limits); the caps bound the work.
    """
    s = qp.settings
    s.max_iter = int(max_iter)
    s.max_iter_in = int(max_iter_in)
    s.eps_abs = float(eps_abs)
    s.eps_rel = 0.0
    s.initial_guess = proxqp.WARM_START
    s.check_duality_gap = True
    s.eps_primal_inf = 1e-14
    s.eps_dual_inf = 1e-14
    s.compute_timings = False
    s.verbose = False


def _soft_steps(soft_steps, horizon: int) -> np.ndarray:
    """The horizon steps (1..N) with soft angle and rate rows: ``"all"``, ``"thinned"``
    (:func:`default_soft_steps`) or a list."""
    if isinstance(soft_steps, str):
        if soft_steps == "all":
            soft_steps = np.arange(1, horizon + 1)
        elif soft_steps == "thinned":
            soft_steps = default_soft_steps(horizon)
        else:
            raise ValueError(f"soft_steps must be 'all', 'thinned' or a list of steps, got {soft_steps!r}")
    try:
        steps = np.asarray(soft_steps, dtype=float).ravel()
    except (TypeError, ValueError):
        raise ValueError(f"soft_steps must be 'all', 'thinned' or a list of steps, got {soft_steps!r}") from None
    if not np.all(np.isfinite(steps)) or np.any(steps != np.rint(steps)):
        raise ValueError(f"soft_steps must be whole horizon steps, got {steps.tolist()}")
    soft_steps = np.unique(steps.astype(int))
    if soft_steps.size == 0 or soft_steps[0] < 1 or soft_steps[-1] > horizon:
        raise ValueError(f"soft_steps must be horizon steps in 1..{horizon}, got {soft_steps.tolist()}")
    return soft_steps


def _check_options(*, dt, horizon, backend, variables, warm_start, certify_unconstrained, max_iter, max_iter_in,
                   eps_abs, slack_weight, slack_linear_weight) -> tuple[float, int]:
    """Validate :class:`QPTracker`'s scalar options; returns ``(dt, horizon)`` as float, int."""
    dt = check_positive(dt, "dt", "s")
    horizon = check_integer(horizon, "horizon", 1, " (steps)")
    if backend not in ("dense", "sparse"):
        raise ValueError(f"backend must be 'dense' or 'sparse', got {backend!r}")
    if variables not in ("innovation", "input"):
        raise ValueError(f"variables must be 'innovation' or 'input', got {variables!r}")
    if warm_start not in ("previous", "shifted"):
        raise ValueError(f"warm_start must be 'previous' or 'shifted', got {warm_start!r}")
    if certify_unconstrained and variables != "innovation":
        raise ValueError("certify_unconstrained needs variables='innovation' (w = 0 is the unconstrained minimizer there)")
    for name, val in (("max_iter", max_iter), ("max_iter_in", max_iter_in)):
        check_integer(val, name, 1)
    for name, val in (("eps_abs", eps_abs), ("slack_weight", slack_weight),
                      ("slack_linear_weight", slack_linear_weight)):
        check_positive(val, name)
    return dt, horizon


class QPTracker:
    """Linear time-varying MPC around a reference trajectory, solved with proxsuite.

    A controller in the package's protocol: ``u = tracker(t, x)``, ``reset()``, ``dt``,
    ``info`` (dict describing the last call) and ``name``.

    Parameters
    ----------
    vehicle : :class:`deepleng_ctrl.model.vehicle.Vehicle` (the controller's model; its
        ``limits`` are the constraints).
    traj : :class:`deepleng_ctrl.trajectory.Trajectory`, the reference.
    dt : control period [s] (also the discretization step).
    horizon : number of steps ``N`` (>= 1).
    Q, R : (16, 16) and (3, 3) stage weights on the tangent error and the input deviation;
        default the TVLQR's.  The terminal weight is always the TVLQR's ``S``.
    tvlqr : a :class:`deepleng_ctrl.control.tvlqr.TVLQR` with the same ``dt``; supplies ``S``, the
        default weights and the fallback controller.  Built here (with ``Q``, ``R``,
        ``current``) when ``None``.
    current : (3,) world-frame water velocity [m/s] assumed by the linearization, or None.
    backend : ``"dense"`` (proxsuite dense, the default) or ``"sparse"`` (proxsuite sparse
        on the same condensed QP; slower here, kept for comparison).
    max_iter, max_iter_in : proxsuite iteration caps (outer, inner); bound the worst case.
    eps_abs : proxsuite absolute tolerance (``eps_rel = 0``) in the QP's own variables and
        rows (see ``variables``).
    slack_weight : quadratic weight ``w2`` on the slacks [per rad^2 or (rad/s)^2].
    slack_linear_weight : linear (exact-penalty) weight ``w1`` on the slacks [per rad or rad/s].
    state_bounds : if False, the thruster angle and rate bounds are left out of the QP
        (input bounds only).
    soft_steps : horizon steps (1..N) where the angle and rate bounds apply: ``"thinned"``
        (default, :func:`default_soft_steps`), ``"all"``, or a sequence of ints.
    lin : a precomputed ``ReferenceLinearization`` with at least ``horizon`` knots past its
        final knot (default: ``linearize_along(vehicle, traj, dt, extra_steps=horizon,
        current=current)``).
    variables : the QP's decision variables besides the slacks: ``"innovation"`` (default)
        ``w`` with ``z = M_k e + T_k w``: the deviation from the unconstrained (TVLQR)
        solution, whitened by the Hessian, so that the Hessian is the identity, the linear
        term a constant and the measured error enters the bounds only; or ``"input"``: the
        Jacobi-scaled input deviations ``z = du / D`` (the condensed Hessian and the linear
        term ``G_k e`` change every step; the earlier formulation, kept for comparison).
    warm_start : ``"previous"`` (default: the last solution as it is) or ``"shifted"`` (the
        last solution shifted one step forward in time when the knot advanced).
    certify_unconstrained : innovation form only.  If True, a step whose unconstrained
        minimizer (``w = 0, s = 0``: the TVLQR's plan) satisfies every row (``l <= 0 <= u``)
        returns it without calling proxsuite: it is the QP's exact solution (the KKT
        conditions hold exactly with the slack rows' multipliers at ``-w1``), reported with
        status ``"solved"``, 0 iterations and ``info["certified"] = True``.  Off by default,
        so that every step is a proxsuite solve (the benchmark's solver comparison).
    polish : if True (default), proxsuite's solution is recomputed on its active set with
        LAPACK (:func:`~.active_set.polish_qp`): the KKT conditions then hold to rounding, and
        the output depends on the QP's data and the active set only, so that runs repeat bit
        for bit in any process (proxsuite's last digit depends on where the QP object's
        workspace lies in memory).  When the active set does not give the solution (rank
        deficient, a wrong-signed multiplier, a row violated by more than ``eps_abs``)
        proxsuite's solution is used and counted in ``stats["unpolished"]``.  A step whose
        unconstrained minimizer meets every row (the innovation form's ``l <= 0 <= u``) gets
        its closed-form solution instead (as ``certify_unconstrained``, after the solve).

    Attributes
    ----------
    nk : number of start knots (the reference's knots up to its final knot).
    n, m : QP size: ``n = 3N + 4`` variables (``3N`` without state bounds), ``m = n + 8
        len(soft_steps)`` inequality rows ``[input bounds (3N) | slacks >= 0 (4) | soft
        upper | soft lower]``.
    H : (nk, 3N, 3N) condensed Hessians of the scaled input deviations ``z`` per start knot.
    G : (nk, 3N, 16) their linear-term maps: the cost's linear term in ``z`` is ``G[k] @ e``.
    C : (nk, m, n) inequality matrices in the QP's variables (``variables``); rows
        normalized to unit length in the ``"innovation"`` form.
    T, M : (nk, 3N, 3N), (nk, 3N, 16) the innovation map ``z = M[k] e + T[k] w`` (``T``
        lower triangular, ``T' H T = I``, ``M = -H^-1 G``); None in the ``"input"`` form.
    tvlqr : the TVLQR (terminal cost, fallback).
    info : dict of the last call: ``k`` (start knot), ``status`` (str), ``iterations``
        (proxsuite's total inner iterations), ``solve_time`` [s] (update + solve),
        ``step_time`` [s] (the whole call, wall clock), ``step_cpu_time`` [s] (the same in
        thread CPU time), ``fallback`` (bool: the TVLQR's input was used), ``pri_res``,
        ``dua_res`` (proxsuite's residuals), ``slack`` (4,) window widening for psi, phi [rad],
        psi_dot, phi_dot [rad/s] (NaN on fallback), ``u_qp`` (3,) the QP's input before the
        final clip to the limits (None on fallback), ``certified`` (bool: solved in closed
        form, see ``certify_unconstrained``), ``polished`` (bool: see ``polish``).
    stats : counters since ``reset()``: ``calls``, ``fallbacks``, ``iterations`` (total),
        ``max_iterations``, ``unpolished`` (solved QPs whose solution could not be polished).

    Notes
    -----
    The output is clipped to the input limits (removing tolerance-size excursions; the
    fallback TVLQR input is clipped too).  Calls on the grid ``t_0 + k dt`` use the knot's
    reference ``lin.x[k]``; an off-grid call uses ``traj.state(t)`` with knot ``floor``'s QP.
    After the final knot the final knot's QP (the trim) is reused with the trim
    continuation as the reference.
    """

    name = "qp_tracker"

    def __init__(self, vehicle, traj, dt: float = 0.05, horizon: int = 20, Q=None, R=None, *,
                 tvlqr=None, current=None, backend: str = "dense", max_iter: int = 100,
                 max_iter_in: int = 50, eps_abs: float = 1e-5, slack_weight: float = 1e6,
                 slack_linear_weight: float = 1e4, state_bounds: bool = True, soft_steps="thinned", lin=None,
                 variables: str = "innovation", warm_start: str = "previous", certify_unconstrained: bool = False,
                 polish: bool = True):
        dt, horizon = _check_options(dt=dt, horizon=horizon, backend=backend, variables=variables,
                                     warm_start=warm_start, certify_unconstrained=certify_unconstrained,
                                     max_iter=max_iter, max_iter_in=max_iter_in, eps_abs=eps_abs,
                                     slack_weight=slack_weight, slack_linear_weight=slack_linear_weight)
        current = vehicle.check_current(current)

        if lin is None:
            from .tvlqr import linearize_along
            lin = linearize_along(vehicle, traj, dt, extra_steps=horizon, current=current)
        elif abs(float(lin.dt) - dt) > 1e-12:
            raise ValueError(f"lin.dt = {lin.dt} differs from dt = {dt}")
        else:
            current = check_lin_current(lin, current)
        final = int(lin.final)
        if lin.n_knots < final + 1 + horizon:
            raise ValueError(f"the linearization has {lin.n_knots} knots; the tracker needs {final + 1 + horizon} "
                             f"(final knot {final} plus the horizon {horizon}): use "
                             f"linearize_along(..., extra_steps={horizon})")
        if abs(float(lin.times[0]) - float(traj.t0)) > 1e-9:
            raise ValueError(f"lin starts at t = {lin.times[0]}, the reference at {traj.t0}")
        if tvlqr is None:
            from .tvlqr import TVLQR
            tvlqr = TVLQR(vehicle, traj, dt, Q, R, current=current, lin=lin)
        else:
            if abs(float(tvlqr.dt) - dt) > 1e-12:
                raise ValueError(f"tvlqr.dt = {tvlqr.dt} differs from dt = {dt}; both must use one discretization")
            if int(tvlqr.lin.final) != final or not np.allclose(tvlqr.lin.A[:final + 1], lin.A[:final + 1]):
                raise ValueError("tvlqr was built on a different linearization (other reference, model or current)")
        Q = tvlqr.Q if Q is None else Q
        R = tvlqr.R if R is None else R
        self.Q = check_weight(Q, vehicle.ndx, "Q", definite=False)
        self.R = check_weight(R, vehicle.nu, "R", definite=True)
        nk = final + 1  # start knots: the reference's; after the final knot its trim QP is reused

        self.vehicle, self.traj, self.dt, self.horizon = vehicle, traj, dt, horizon
        self.tvlqr, self.lin, self.current, self.backend = tvlqr, lin, current, backend
        self.variables, self.warm_start = variables, warm_start
        self.certify_unconstrained = bool(certify_unconstrained)
        self.polish = bool(polish)
        self._innovation = variables == "innovation"
        self.state_bounds = bool(state_bounds)
        self.nk = nk
        lim = vehicle.limits
        self._u_lo, self._u_hi = lim.u_lower.astype(float), lim.u_upper.astype(float)
        n_u = vehicle.nu * horizon
        ns = _NS if self.state_bounds else 0
        self.n_u, self.n_s, self.n = n_u, ns, n_u + ns
        self.soft_steps = soft_steps = _soft_steps(soft_steps, horizon)
        self.n_soft = _NS * soft_steps.size if self.state_bounds else 0  # rows per side
        # rows: [input bounds (n_u) | slacks >= 0 (ns) | soft upper (n_soft) | soft lower (n_soft)]
        self.m = self.n + 2 * self.n_soft
        self._max_iter, self._max_iter_in, self._eps_abs = int(max_iter), int(max_iter_in), float(eps_abs)
        self._g0 = np.zeros(self.n)
        self._g0[n_u:] = float(slack_linear_weight)
        self._precompute(tvlqr, float(slack_weight))
        self._g, self._l, self._u = self._g0.copy(), self._l0[0].copy(), self._u0[0].copy()
        # KKT multipliers of the unconstrained minimizer (only the slacks' rows s >= 0 active)
        self._z_cert = np.zeros(self.m)
        self._z_cert[n_u:self.n] = -self._g0[n_u:]  # the slack rows are unit rows [0 | I]
        self._shift_x, self._shift_z = self._shift_maps()
        self._build_qp()
        self.reset()

    # ------------------------------------------------------------------ before the run
    def _precompute(self, tvlqr, w2: float) -> None:
        """Condensed matrices for every start knot (they depend on the reference only)."""
        N, nk = self.horizon, self.nk
        nx, nu = self.vehicle.ndx, self.vehicle.nu
        S = np.asarray(tvlqr.S, dtype=float)
        S_inf = np.asarray(tvlqr.S_inf, dtype=float)
        if S.ndim != 3 or S.shape[1:] != (nx, nx) or S_inf.shape != (nx, nx):
            raise ValueError(f"tvlqr.S must be (K+1, {nx}, {nx}) and S_inf ({nx}, {nx}); got {S.shape}, "
                             f"{S_inf.shape}")
        h_u_all, g_all, gc_all, p_all = self._condense_knots(S, S_inf)
        # Jacobi scale per input component (du = D z): the joint torques act on tiny
        # thruster inertias, so their natural unit is far below their limit and the
        # unscaled Hessian spans ~7 decades
        diag = np.einsum("kii->ki", h_u_all).reshape(nk, N, nu)
        self._scale = 1.0 / np.sqrt(diag.mean(axis=(0, 1)))
        d_all = np.tile(self._scale, N)
        self._d_all = d_all
        self.H = d_all[None, :, None] * h_u_all * d_all[None, None, :]
        self.G = d_all[None, :, None] * g_all
        C, W, l0, u0 = self._scaled_rows(gc_all, p_all)
        self._h_slack = w2
        self._in_norm = np.ones((self.nk, self.n_u))  # the rows' scaling (innovation form: unit rows)
        if self._innovation:
            self._to_innovation(C, W, l0, u0)
        else:
            self.T = self.M = None
        self.C, self._W, self._l0, self._u0 = C, W, l0, u0

    def _condense_knots(self, S: np.ndarray, S_inf: np.ndarray) -> tuple:
        """Pass 1: per start knot, the unscaled condensed Hessian ``(nk, 3N, 3N)``, linear map
        ``(nk, 3N, 16)``, and the soft rows' input and error maps (``Gc``, ``P``)."""
        lin, N, nk = self.lin, self.horizon, self.nk
        nx, n_u = self.vehicle.ndx, self.n_u
        r_bar = np.kron(np.eye(N), self.R)
        h_u_all = np.empty((nk, n_u, n_u))
        g_all = np.empty((nk, n_u, nx))
        sj = self.soft_steps - 1  # block rows of the constrained predictions e_j
        n_sj = _NS * sj.size
        gc_all = np.empty((nk, n_sj, n_u))
        p_all = np.empty((nk, n_sj, nx))  # soft rows of Phi: y = P e + Gc dU
        for k in range(nk):
            phi, gamma = condense(lin.A[k:k + N], lin.B[k:k + N])
            s_term = S[k + N] if k + N < S.shape[0] else S_inf  # the TVLQR's cost-to-go
            qbar_gamma = np.empty_like(gamma)  # Qbar Gamma, block rows j = 1..N
            qbar_gamma[:-1] = np.einsum("ab,jbc->jac", self.Q, gamma[:-1])
            qbar_gamma[-1] = s_term @ gamma[-1]
            gamma2 = gamma.reshape(N * nx, n_u)
            qg2 = qbar_gamma.reshape(N * nx, n_u)
            h_u = gamma2.T @ qg2 + r_bar
            h_u_all[k] = 0.5 * (h_u + h_u.T)
            g_all[k] = qg2.T @ phi.reshape(N * nx, nx)
            gc_all[k] = gamma[sj][:, _SOFT_TANGENT, :].reshape(n_sj, n_u)
            p_all[k] = phi[sj][:, _SOFT_TANGENT, :].reshape(n_sj, nx)
        return h_u_all, g_all, gc_all, p_all

    def _scaled_rows(self, gc_all: np.ndarray, p_all: np.ndarray) -> tuple:
        """Pass 2: the QP's rows in the scaled input deviations ``z = du / D`` and the slacks,
        ``l0 - W e <= C [z; s] <= u0 - W e``, per start knot: ``C (nk, m, n)``, ``W (nk, m, 16)``,
        ``l0, u0 (nk, m)``."""
        lin, nk = self.lin, self.nk
        nx, n_u, ns, n, n_soft, m = self.vehicle.ndx, self.n_u, self.n_s, self.n, self.n_soft, self.m
        d_all = self._d_all
        sj = self.soft_steps - 1
        lo_soft = np.concatenate([self.vehicle.limits.angle_lower, -self.vehicle.limits.rate])
        hi_soft = np.concatenate([self.vehicle.limits.angle_upper, self.vehicle.limits.rate])
        C = np.zeros((nk, m, n))
        C[:, :n, :] = np.eye(n)
        W = np.zeros((nk, m, nx))  # the error's effect on the rows' bounds
        l0 = np.full((nk, m), -np.inf)
        u0 = np.full((nk, m), np.inf)
        l0[:, :n_u], u0[:, :n_u] = self._input_rows()
        if ns:
            l0[:, n_u:n] = 0.0  # slacks >= 0
            up, lo = slice(n, n + n_soft), slice(n + n_soft, m)
            slack_map = np.tile(np.eye(_NS), (sj.size, 1))  # row (j, c) -> slack c
            gc = gc_all * d_all[None, None, :]
            C[:, up, :n_u] = gc
            C[:, up, n_u:] = -slack_map
            C[:, lo, :n_u] = gc
            C[:, lo, n_u:] = slack_map
            W[:, up] = p_all
            W[:, lo] = p_all
            x_ref = lin.x[1 + sj[None, :] + np.arange(nk)[:, None]][..., _SOFT_STATE].reshape(nk, -1)
            u0[:, up] = np.tile(hi_soft, sj.size)[None, :] - x_ref
            l0[:, lo] = np.tile(lo_soft, sj.size)[None, :] - x_ref
        return C, W, l0, u0

    def _input_rows(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounds ``(nk, 3N)`` of the input rows in ``z = du / D`` (before the rows' scaling):
        ``(u_lo - u_ref) / D`` and ``(u_hi - u_ref) / D`` over each start knot's horizon."""
        N, nk = self.horizon, self.nk
        u_ref = self.lin.u[np.arange(nk)[:, None] + np.arange(N)[None, :]].reshape(nk, -1)
        return ((np.tile(self._u_lo, N)[None, :] - u_ref) / self._d_all,
                (np.tile(self._u_hi, N)[None, :] - u_ref) / self._d_all)

    def set_input_limits(self, u_lower, u_upper) -> None:
        """Constrain the inputs to ``u_lower <= u <= u_upper`` ((3,) each: thrust [N], joint
        torques [N m]) from the next call on, e.g. a derated thruster that reports its limit
        (``Scenario.thrust_limit_reported``).  Only the bounds of the input rows change
        (nothing is re-condensed); :meth:`reset` (a new run) goes back to the vehicle's limits."""
        self._u_lo, self._u_hi = check_input_box(u_lower, u_upper, self.vehicle.nu)
        lo, hi = self._input_rows()
        n_u = self.n_u
        self._l0[:, :n_u] = lo / self._in_norm
        self._u0[:, :n_u] = hi / self._in_norm

    def _to_innovation(self, C: np.ndarray, W: np.ndarray, l0: np.ndarray, u0: np.ndarray) -> None:
        """Rewrite the rows (in place) for ``z = M e + T w``: ``M e`` is the unconstrained
        minimizer (TVLQR's plan), ``T`` whitens ``H``; rows scaled to unit length."""
        nk, n_u = self.nk, self.n_u
        T = _reverse_cholesky_inverse(self.H)
        M = np.empty_like(self.G)
        for k in range(nk):  # 2-D products (BLAS); batched matmul on strided views is slow
            M[k] = -(T[k] @ (T[k].T @ self.G[k]))
            c_z = np.ascontiguousarray(C[k, :, :n_u])
            W[k] += c_z @ M[k]
            C[k, :, :n_u] = c_z @ T[k]
        # unit rows (the input-bound rows of T span the inputs' scales; slack rows are unit)
        norm = np.linalg.norm(C, axis=2)
        C /= norm[:, :, None]
        W /= norm[:, :, None]
        l0 /= norm
        u0 /= norm
        self._in_norm = norm[:, :n_u].copy()
        self.T, self.M = T, M
        self._first = np.ascontiguousarray(self._d_all[None, :3, None] * T[:, :3, :3])  # du_0 from w_0
        self._first_e = np.ascontiguousarray(self._d_all[None, :3, None] * M[:, :3, :])  # du_0 from e

    def _qp_hessian(self, k: int) -> np.ndarray:
        """The QP's Hessian at start knot ``k`` in its own variables."""
        if self._innovation:
            h = np.eye(self.n)
        else:
            h = np.zeros((self.n, self.n))
            h[:self.n_u, :self.n_u] = self.H[k]
        h[self.n_u:, self.n_u:] = self._h_slack * np.eye(self.n_s)
        return h

    def _sparse_c(self, k: int):
        """``C[k]`` as CSC in the union pattern of all knots (explicit zeros kept)."""
        return _fixed_pattern_csc(self.C[k], self._c_pattern)

    def _sparse_hessian(self, k: int):
        """The QP's Hessian at knot ``k`` as CSC in one pattern for all knots."""
        h = self._qp_hessian(k)
        if self._innovation:
            return _sparse.csc_matrix(h)  # the identity (and slack weights) at every knot
        pattern = np.zeros((self.n, self.n), dtype=bool)
        pattern[:self.n_u, :self.n_u] = self._h_pattern
        pattern[self.n_u:, self.n_u:] = np.eye(self.n_s, dtype=bool)
        return _fixed_pattern_csc(h, pattern)

    def _shift_maps(self):
        """Index maps that shift a solution one step forward in time (last step repeated),
        for the ``"shifted"`` warm start of the next knot's QP."""
        N, nu = self.horizon, self.vehicle.nu
        step = np.minimum(np.arange(N) + 1, N - 1)
        shift_u = (step[:, None] * nu + np.arange(nu)).reshape(-1)
        sx = np.concatenate([shift_u, self.n_u + np.arange(self.n_s)])
        parts = [sx]
        if self.n_soft:
            # the row of step j moves to the constrained step at or after j + 1
            steps = self.soft_steps
            nxt = np.minimum(np.searchsorted(steps, steps + 1), steps.size - 1)
            soft = (nxt[:, None] * _NS + np.arange(_NS)).reshape(-1)
            parts += [self.n + soft, self.n + self.n_soft + soft]
        return sx, np.concatenate(parts)

    def _build_qp(self) -> None:
        n, m = self.n, self.m
        if self.backend == "dense":
            # input bounds as rows (in the innovation form they are general rows anyway)
            qp = proxqp.dense.QP(n, 0, m, False, proxqp.dense.HessianType.Dense, _DENSE_BACKEND)
        else:
            qp = proxqp.sparse.QP(n, 0, m)
        configure_warm_started(qp, max_iter=self._max_iter, max_iter_in=self._max_iter_in, eps_abs=self._eps_abs)
        # the warm start is close: start the inequality duals' proximal step small
        qp.settings.default_mu_in = _MU_IN
        self.qp = qp
        self._H_qp = self._qp_hessian(0)
        self._H_diag = np.diag(self._H_qp).copy()  # the innovation form's Hessian is diagonal
        # set the QP up now with the first knot's data (zero error), so that the first control
        # step is an update like every other one instead of a fresh init (0.6-0.9 ms here)
        h, c = self._H_qp, self.C[0]
        if self.backend == "sparse":
            # proxsuite's sparse update keeps the sparsity pattern given to init: every knot's
            # matrices are handed over in one pattern, the union over the knots
            self._h_pattern = np.abs(self.H).max(axis=0) > 0.0 if not self._innovation else None
            self._c_pattern = np.abs(self.C).max(axis=0) > 0.0
            h, c = self._sparse_hessian(0), self._sparse_c(0)
        qp.init(H=h, g=self._g0, C=c, l=self._l0[0], u=self._u0[0])
        self._qp_k = 0  # start knot whose matrices the QP holds
        self._free = False  # whether this step's unconstrained minimizer meets every row

    # ------------------------------------------------------------------ protocol
    def reset(self) -> None:
        """Forget the warm start, the counters and a box told by :meth:`set_input_limits`
        (call before a new run: a run starts with the vehicle's own limits)."""
        lim = self.vehicle.limits
        if not (np.array_equal(self._u_lo, lim.u_lower) and np.array_equal(self._u_hi, lim.u_upper)):
            self.set_input_limits(lim.u_lower, lim.u_upper)
        self._x_prev = np.zeros(self.n)
        self._z_prev = np.zeros(self.m)
        self._have_prev = False
        self.info: dict = {}
        self.stats = {"calls": 0, "fallbacks": 0, "iterations": 0, "max_iterations": 0, "unpolished": 0}
        if hasattr(self.tvlqr, "reset"):
            self.tvlqr.reset()

    def qp_data(self) -> dict:
        """The QP solved in the last call, ``min 1/2 x'Hx + g'x  s.t.  l <= C x <= u`` in the
        QP's variables ``x = [w or z; s]`` (see ``variables``): ``H (n, n)``, ``g (n,)``,
        ``C (m, n)``, ``l, u (m,)``; and the affine map from a solution ``x`` to the planned
        input deviations ``dU = plan_offset + plan_map @ x`` [N, N m] (``plan_offset (3N,)``,
        ``plan_map (3N, n)``; the first three entries are the applied step's), ``D (3N,)``.
        Copies; for other solvers and for KKT checks.  RuntimeError before the first call."""
        if "k" not in self.info:
            raise RuntimeError("qp_data: no step has been solved yet (call the tracker first)")
        k = self.info["k"]
        d = self._d_all
        pmap = np.zeros((self.n_u, self.n))
        if self._innovation:
            offset = d * (self.M[k] @ self._e)
            pmap[:, :self.n_u] = d[:, None] * self.T[k]
        else:
            offset = np.zeros(self.n_u)
            pmap[:, :self.n_u] = np.diag(d)
        return {"H": self._qp_hessian(k), "g": self._g.copy(), "C": self.C[k].copy(), "l": self._l.copy(),
                "u": self._u.copy(), "D": d.copy(), "plan_offset": offset, "plan_map": pmap}

    def plan(self) -> np.ndarray:
        """The last solved QP's planned input deviations ``du_j = u_j - u_ff`` (N, 3)
        [N, N m] (NaN after a fallback)."""
        if not self._have_prev or self.info.get("fallback", True):
            return np.full((self.horizon, 3), np.nan)
        d = self.qp_data()
        return (d["plan_offset"] + d["plan_map"] @ self._x_prev).reshape(self.horizon, 3)

    def __call__(self, t: float, x) -> np.ndarray:
        """Input ``u (3,)`` for the measured state ``x (17,)`` at time ``t`` [s]."""
        t_start = time.perf_counter()
        c_start = time.thread_time()
        lin = self.lin
        j = lin.knot(t)
        k = min(j, self.nk - 1)  # past the final knot: the final knot's QP (a trim)
        if abs(float(t) - float(lin.times[j])) < 1e-9:
            x_ref = lin.x[j]  # on the grid (also the trim continuation's knots)
        else:
            x_ref = self.traj.state(t)
        e = self.vehicle.difference(x_ref, x)
        self._e = e

        w = self._W[k] @ e
        self._l = self._l0[k] - w
        self._u = self._u0[k] - w
        # the unconstrained minimizer (w = 0, s = 0: the TVLQR's plan) meets every row
        self._free = self._innovation and bool(np.all(self._l <= 0.0) and np.all(self._u >= 0.0))
        if self.certify_unconstrained and self._free:
            return self._certified(t_start, c_start, k, e)
        t_qp = time.perf_counter()
        shifted = self._update_qp(k, e)
        self._warm_solve(shifted)
        solve_time = time.perf_counter() - t_qp

        res = self.qp.results
        info = res.info
        status = info.status
        ok = status == proxqp.PROXQP_SOLVED
        iters = int(info.iter)
        st = self.stats
        st["calls"] += 1
        st["iterations"] += iters
        st["max_iterations"] = max(st["max_iterations"], iters)
        polished = False
        if ok:
            sol, z = res.x, res.z
            if self.polish:
                exact = self._polished(k, z)
                if exact is None:
                    st["unpolished"] += 1
                else:
                    (sol, z), polished = exact, True
            u, u_qp, slack = self._accept(k, e, sol, z)
        else:
            st["fallbacks"] += 1
            u_qp = None
            u = np.minimum(np.maximum(np.asarray(self.tvlqr(t, x), dtype=float), self._u_lo), self._u_hi)
            self._have_prev = False  # a failed iterate is no warm start
            slack = np.full(_NS, np.nan)
        self.info = {
            "k": k, "status": _STATUS_NAMES.get(status, str(status)), "iterations": iters,
            "solve_time": solve_time, "fallback": not ok, "pri_res": float(info.pri_res),
            "dua_res": float(info.dua_res), "slack": slack, "u_qp": u_qp,
            "certified": False, "polished": polished,
            "step_time": time.perf_counter() - t_start, "step_cpu_time": time.thread_time() - c_start,
        }
        return u

    def _update_qp(self, k: int, e: np.ndarray) -> bool:
        """Hand start knot ``k``'s data and the error's bounds (and, in the ``"input"`` form,
        its linear term) to proxsuite; the matrices only on a knot change.  Returns whether
        the knot moved on by exactly one (the ``"shifted"`` warm start applies)."""
        qp = self.qp
        new_knot = k != self._qp_k
        if self._innovation:
            if new_knot:
                c = self._sparse_c(k) if self.backend == "sparse" else self.C[k]
                qp.update(C=c, l=self._l, u=self._u)
            else:
                qp.update(l=self._l, u=self._u)
        else:
            self._g = self._g0.copy()
            self._g[:self.n_u] += self.G[k] @ e
            if new_knot:
                if self.backend == "sparse":
                    h, c = self._sparse_hessian(k), self._sparse_c(k)
                else:
                    h, c = self._qp_hessian(k), self.C[k]
                qp.update(H=h, g=self._g, C=c, l=self._l, u=self._u)
            else:
                qp.update(g=self._g, l=self._l, u=self._u)
        shifted = new_knot and k == self._qp_k + 1
        self._qp_k = k
        return shifted

    def _warm_solve(self, shifted: bool) -> None:
        """Solve, warm-started from the previous solution (shifted one step if asked)."""
        if self._have_prev:
            if shifted and self.warm_start == "shifted":
                self.qp.solve(self._x_prev[self._shift_x], None, self._z_prev[self._shift_z])
            else:
                self.qp.solve(self._x_prev, None, self._z_prev)
        else:
            self.qp.solve(None, None, None)

    def _polished(self, k: int, z: np.ndarray):
        """``(x, z)`` of the step's QP recomputed on the active set of proxsuite's multipliers
        ``z`` (:func:`~.active_set.polish_qp`), or None.  When the unconstrained minimizer
        meets every row it is the exact solution (``x = 0`` with the certificate's multipliers,
        see ``certify_unconstrained``) and nothing is solved."""
        if self._free:
            return np.zeros(self.n), self._z_cert.copy()
        h = self._H_qp if self._innovation else self._qp_hessian(k)
        return polish_qp(h, self._g, self.C[k], self._l, self._u, z, self._eps_abs,
                         hessian_diagonal=self._H_diag if self._innovation else None)

    def _accept(self, k: int, e: np.ndarray, sol: np.ndarray, z: np.ndarray) -> tuple:
        """The applied input of a solved QP's solution ``sol`` and multipliers ``z`` (clipped),
        the QP's input and the slacks; keeps the solution and its multipliers as the next
        warm start."""
        if self._innovation:
            u_qp = self.lin.u[k] + self._first_e[k] @ e + self._first[k] @ sol[:3]
        else:
            u_qp = self.lin.u[k] + self._d_all[:3] * sol[:3]
        u = np.minimum(np.maximum(u_qp, self._u_lo), self._u_hi)  # removes tolerance-size excursions
        self._x_prev = sol.copy()
        self._z_prev = z.copy()
        self._have_prev = True
        slack = sol[self.n_u:].copy() if self.n_s else np.zeros(_NS)
        return u, u_qp, slack

    def _certified(self, t_start: float, c_start: float, k: int, e: np.ndarray) -> np.ndarray:
        """The step's QP solved in closed form: its unconstrained minimizer is feasible."""
        st = self.stats
        st["calls"] += 1
        u_qp = self.lin.u[k] + self._first_e[k] @ e
        u = np.minimum(np.maximum(u_qp, self._u_lo), self._u_hi)
        self._x_prev = np.zeros(self.n)
        self._z_prev = self._z_cert.copy()
        self._have_prev = True
        self.info = {
            "k": k, "status": "solved", "iterations": 0, "solve_time": 0.0, "fallback": False,
            "pri_res": 0.0, "dua_res": 0.0, "slack": np.zeros(_NS), "u_qp": u_qp, "certified": True, "polished": True,
            "step_time": time.perf_counter() - t_start, "step_cpu_time": time.thread_time() - c_start,
        }
        return u
