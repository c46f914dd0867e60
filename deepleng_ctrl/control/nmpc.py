"""Nonlinear MPC on the full vehicle model with real-time iterations (RTI), QPs by proxsuite.

Problem (multiple shooting on the chart; Diehl, Bock & Schloeder 2005, "A real-time
iteration scheme for nonlinear optimization in optimal feedback control"; Gros et al. 2020,
"From linear to nonlinear MPC: bridging the gap via the real-time iteration")::

    min  sum_{j=1}^{N-1} w_j l(e_j) + 1/2 |e_N|^2_{S(tau_N)} + 1/2 sum_{j=0}^{N-1} w_j |u_j - ur_j|^2_R
         + w1 sum(s) + 1/2 w2 |s|^2
    s.t. x_0 = x (measured),  x_{j+1} = F(x_j, u_j, h_j; p)               (RK4 on the chart)
         u_lo <= u_j <= u_hi                                            (hard)
         lo_c - s_c <= x_j[c] <= hi_c + s_c, s >= 0, j in soft_steps (all)  (soft: thruster angles, rates)

with ``e_j = difference(xr(tau_j), x_j)`` (the TVLQR's error), ``w_j = h_j / dt`` (the TVLQR's
per-period weights Q, R of :func:`deepleng_ctrl.control.tvlqr.bryson`, summed over the
interval), ``S`` the TVLQR's cost-to-go at the terminal node's time (``S_inf`` past the
reference's end) and ``ur_j`` the mean reference input over interval ``j``.  ``p`` = current
and hydrodynamic factors (:mod:`.nmpc_model`), CasADi parameters set by :meth:`NMPC.adapt`.

Stage cost: the TVLQR's quadratic with a pseudo-Huber position term (``huber_position`` =
``kappa``, default 4; None: the plain ``1/2 |e|^2_Q``).  With ``e = (p, r)`` (``p`` [m]: the
error's first three components, the translation of the SE(3) log ``log6(M_ref^-1 M)``, in the
reference's body frame; it is the position error rotated into that frame when the attitude
error is zero, and at most ``(theta/2) / sin(theta/2)`` times its length otherwise: 1 % at
25 deg, 5 % at 64 deg; ``r``: the rest) and ``s^2 = p' Q_pp p`` (the position error in
tolerances: ``|p| / 0.05 m`` with Bryson's Q)::

    l(e) = kappa^2 (sqrt(1 + s^2 / kappa^2) - 1) + 1/2 r' Q_rr r

quadratic (``1/2 s^2``) within ``kappa`` tolerances and linear beyond (Charbonnier 1994;
Hartley & Zisserman 2004, A6.8).  Why: with the 0.05 m tolerance a 1.8 m start error costs
``1300 x`` a tolerated one, so the quadratic NMPC bought position with attitude (the
``recovery`` fast climb let the 25 deg heading error grow to 64 deg while closing the 1.5 m,
then drifted off again; docs/control.md, "A robust position cost"); the pseudo-Huber's pull on a
large position error is bounded, so the attitude and velocity terms keep their say.  Near
the reference ``l = 1/2 |e|^2_Q + O(s^4)``: the local feedback is the TVLQR's.  The Gauss-Newton
step reweighs (IRLS): node ``j``'s position block of ``Q`` is scaled by
``rho_j = (1 + s_j^2 / kappa^2)^(-1/2)`` at the guess, which gives the cost's gradient exactly
and a curvature ``rho Q_pp`` above the true one (a majorizer), so the fixed point of the
iterations is the NLP's KKT point (IPOPT solves the same ``l``).  The terminal cost stays the
TVLQR's ``S``.

Grid.  The control period is ``dt`` (0.05 s); the shooting interval ``h = interval_steps dt``
(default 5: 0.25 s, so ``N = 20`` spans 5 s; with 0.1 s and 2 s the NMPC diverged on the
time-optimal climb, where the thruster sits on its limits and the TVLQR's terminal cost,
which assumes unconstrained feedback, misjudges what lies beyond 2 s: docs/control.md).
The node times are anchored on the absolute grid ``t_0 + k h``: node 0 is the current time,
node 1 the next grid time (``h_0 = h`` on the grid, shorter in between), so that between two
control periods the nodes 1..N either stay or move by one (on the grid), and the shift is
exact.

One SQP iteration per period, Gauss-Newton Hessian.  The guess ``(xb_j, ub_j)`` is the last
solution shifted in time (the new last node: one RK4 step from the old one).  Linearizing
(:meth:`~.nmpc_model.NMPCModel.intervals`: all ``N`` intervals in one call of compiled C)
gives ``dx_{j+1} = gap_j + A_j dx_j + B_j du_j`` exactly to first order, and
``e_j ~ e_j(xb) + J_j dx_j``.  Condensing (:func:`condense_affine`: ``[c | Phi | Gamma]`` in one recursion)
with ``dX = Phi dx_0 + Gamma dU + c`` eliminates the nodes; the QP in the Jacobi-scaled input
step ``z = dU / D`` and the slacks is::

    min 1/2 z' (D H D) z + (g0 + G dx_0)' z + slack terms,   l0 - W dx_0 <= C [z; s] <= u0 - W dx_0
    H = Gamma' Qt Gamma + Rbar,  Qt_j = J_j' W_j J_j  (Gauss-Newton),  G = Gamma' Qt Phi

Preparation (after the previous input went out, before the state arrives): shift the last
solution (node 0: the measured state predicted with the input sent, one RK4 step), linearize,
condense, hand the QP to proxsuite and solve it for ``dx_0 = 0`` (the predicted initial
state; warm start: the shifted solution, i.e. step 0, and the shifted multipliers); on the
active set of that solution the KKT system is solved exactly once more, giving the solution
and its affine sensitivity in ``dx_0`` (:class:`ActiveSetSensitivity`; the parametric-QP view
of the online active-set strategy, Ferreau, Bock & Diehl 2008).  Feedback (the state arrived):
``dx_0 = difference(xb_0, x)``; if the active set stays optimal at ``dx_0`` (every other row
feasible, every multiplier of the right sign: one (m, 16) and two small matrix-vector
products) the solution is ``y_0 + S dx_0``, exactly the QP's (``info["qp_path"] =
"sensitivity"``); otherwise proxsuite solves the QP warm-started from that point and its
solution is recomputed on its active set (``"solve"``; :func:`~.active_set.polish_qp`, so that
the input does not carry proxsuite's last digit).  The input is ``ub_0 + D_0 z_0``; the feedback's time is
``info["feedback_time"]``.  ``feedback="solve"`` does no solve in the preparation and always
solves in the feedback.  The full step is taken (a damped update of the guess was measured
and did not pay: docs/control.md).  The first call, and the first after a fallback caused
by an exception or with no recent solution, does ``cold_iterations`` SQP iterations from the
reference.

Safeguards.  proxsuite's status is checked every step (``check_duality_gap`` on and the
infeasibility heuristic off, as measured for the QP tracker: :mod:`.qp_tracker`); iteration
caps ``max_iter``/``max_iter_in``.  A QP that is not solved, a non-finite linearization or an
exception falls back along ``fallback``: the QP tracker (itself falling back to TVLQR), then
TVLQR, then the reference input, recorded in ``info["fallback"]`` (bool), ``info["fallback_to"]`` (the name used),
``info["status"]`` and ``info["error"]``.  After an exception the next call starts cold; after
an unsolved QP it shifts the last solution (if it is at most half a horizon old) and prepares
inside the call (``info["late"]``), else it starts cold.  A state of the wrong shape or a
non-finite time raises ValueError instead (a caller's error).

``solver="ipopt"`` solves the same NLP (exact constraints and costs, no linearization) to
convergence with IPOPT every period, warm-started with the shifted solution: the upper bound
on quality and time (bench/bench_nmpc.py).  Measurements: ``docs/control.md``.
"""

from __future__ import annotations

import math
import time

import casadi as ca
import numpy as np
import pinocchio as pin
import scipy.linalg as sla
import scipy.sparse as sp
from proxsuite import proxqp

from ..checks import check_integer, check_positive
from .nmpc_model import NP, BufferedFunction, NMPCModel, nmpc_params, params_vector, per_vehicle
from .active_set import ActiveSetSensitivity, active_set_sensitivity, polish_qp
from .qp_tracker import (_STATUS_NAMES, check_input_box, configure_warm_started,
                         default_soft_steps)
from .tvlqr import _hold_mean_inputs, _states_at, check_weight

__all__ = ["NMPC", "ActiveSetSensitivity", "active_set_sensitivity", "condense_affine"]

_SOFT_TANGENT = np.array([6, 7, 14, 15])  # psi, phi, psi_dot, phi_dot in the tangent (16,)
_SOFT_STATE = np.array([7, 8, 15, 16])    # the same in the state (17,)
_NS = 4
_EYE16_FLAT = np.eye(16).reshape(-1)  # data of the banded QP's identity blocks (the dx_{j+1} columns)
_FAILURES = (ValueError, RuntimeError, FloatingPointError, np.linalg.LinAlgError)
_MODELS: dict = {}  # NMPCModel per (vehicle, compiled), per_vehicle: the compiled library is loaded once


def _model_for(vehicle, compiled: bool) -> NMPCModel:
    return per_vehicle(_MODELS, bool(compiled), vehicle, lambda: NMPCModel(vehicle, compiled=compiled))



def _check_huber(kappa, Q):
    """``huber_position`` checked: None or a positive number, with no position cross terms in Q."""
    if kappa is None:
        return None
    if isinstance(kappa, bool) or not isinstance(kappa, (int, float, np.floating, np.integer)) \
            or not (math.isfinite(float(kappa)) and float(kappa) > 0.0):
        raise ValueError(f"huber_position must be None or a positive number of tolerances, got {kappa!r}")
    if np.any(Q[:3, 3:] != 0.0):
        raise ValueError("huber_position needs a Q without position-to-other cross terms (Q[:3, 3:] = 0); "
                         "pass huber_position=None for this Q")
    return float(kappa)


def condense_affine(A, B, gap) -> np.ndarray:
    """Stacked predictions of the affine recursion ``dx_{j+1} = gap_j + A_j dx_j + B_j du_j``,
    ``j = 0..N-1``, in one array::

        dx_{j+1} = c_j + Phi_j dx_0 + Gamma_j dU = M_j [1; dx_0; dU],   M_j = [c_j | Phi_j | Gamma_j]

    (``Phi, Gamma`` of :func:`~.qp_tracker.condense`; ``c_j = gap_j + A_j c_{j-1}``, ``c_0 =
    gap_0``; ``dU = [du_0; ...; du_{N-1}]``).  One matrix product per stage: the affine map
    ``[dx; 1] -> [gap + A dx; 1]`` carries all three: with ``Mt_j = [M_j; e_0']`` (the last
    row picks the constant 1) and ``At_j = [[A_j, gap_j], [0, 1]]``, ``Mt_j = At_j Mt_{j-1}``
    plus ``B_j`` in the columns of ``du_j``.

    Parameters: ``A (N, nx, nx)``, ``B (N, nx, nu)``, ``gap (N, nx)``.  Returns ``M (N, nx, 1 +
    nx + N nu)`` (columns of inputs at or after the node's interval are zero).
    """
    A, B, gap = (np.asarray(a, dtype=float) for a in (A, B, gap))
    if A.ndim != 3 or A.shape[1] != A.shape[2] or B.ndim != 3 or B.shape[:2] != A.shape[:2] \
            or gap.shape != A.shape[:2]:
        raise ValueError(f"condense_affine needs A (N, nx, nx), B (N, nx, nu), gap (N, nx); got {A.shape}, "
                         f"{B.shape}, {gap.shape}")
    n, nx, nu = B.shape
    k = 1 + nx + n * nu
    At = np.zeros((n, nx + 1, nx + 1))  # the affine maps, constant in the last row/column
    At[:, :nx, :nx] = A
    At[:, :nx, nx] = gap
    At[:, nx, nx] = 1.0
    Mt = np.zeros((n, nx + 1, k))  # rows [M_j; e_0'] ([dx_{j+1}; 1] = Mt_j [1; dx_0; dU])
    Mt[:, nx, 0] = 1.0
    Mt[0, :nx, 0] = gap[0]
    Mt[0, :nx, 1:1 + nx] = A[0]
    stage = np.arange(n)
    Mt[:, :nx, 1 + nx:].reshape(n, nx, n, nu)[stage, :, stage, :] = B  # du_j's block of node j + 1
    for j in range(1, n):  # the columns before node j's own input block
        c = 1 + nx + j * nu
        np.matmul(At[j], Mt[j - 1, :, :c], out=Mt[j, :, :c])
    return Mt[:, :nx]


class NMPC:
    """Real-time-iteration nonlinear MPC tracking ``traj`` (see the module docstring).

    Parameters
    ----------
    vehicle : the controller's Vehicle (its ``limits`` are the constraints).
    traj : Trajectory, the reference.
    dt : control period [s].
    horizon : number of shooting intervals ``N``.
    interval_steps : shooting interval in control periods (``h = interval_steps dt``).
    Q, R : stage weights per control period (default the TVLQR's).  With ``tvlqr`` given they
        weigh the stages only: the terminal ``S`` and the fallbacks keep that TVLQR's own weights.
    tvlqr : TVLQR with the same ``dt`` (terminal cost ``S``, default weights, fallback);
        built here (with ``Q``, ``R``) when None.
    current : (3,) world-frame current [m/s] the model assumes (default 0); params :
        ``Vehicle.modified`` factors (default nominal).  Both changeable later: :meth:`adapt`.
    fallback : ``"qp_tracker"`` (default: a :class:`~.qp_tracker.QPTracker` built here or
        ``qp_tracker``) or ``"tvlqr"``.
    solver : ``"rti"`` (default) or ``"ipopt"`` (the NLP to convergence every step).
    max_iter, max_iter_in, eps_abs : proxsuite caps and tolerance (in the scaled variables).
    slack_weight, slack_linear_weight : ``w2``, ``w1`` on the soft-limit slacks.
    soft_steps : nodes (1..N) with soft angle/rate limits: ``"all"`` (default), ``"thinned"``
        (:func:`~.qp_tracker.default_soft_steps`: on the recovery runs the unconstrained nodes
        in between drifted and proxsuite hit its caps, see docs/control.md) or a sequence.
    cold_iterations : SQP iterations of a cold start (the first call; after a fallback, see
        the module docstring's safeguards).
    compiled : use the compiled C interval Function (False: CasADi's SX VM, ~15x slower).
    whiten : hand the condensed QP to proxsuite in whitened input variables (identity Hessian).
    backend : ``"dense"`` (condensed QP, proxsuite dense; the default) or ``"sparse"`` (the
        banded QP with the nodes and the dynamics as equalities, proxsuite sparse).
    ipopt_options : IPOPT options for ``solver="ipopt"``.
    huber_position : ``kappa``, the pseudo-Huber threshold of the stage cost's position term
        in tolerances of ``Q`` (module docstring; default 4: quadratic up to 0.2 m with
        Bryson's 0.05 m, linear beyond; chosen on tuning seeds, docs/control.md); None: the
        plain quadratic.  Needs a ``Q`` without position-to-other cross terms.
    feedback : ``"sensitivity"`` (default: the preparation solves the QP for the predicted
        initial state and the feedback moves that solution to the measured one on its active
        set, :class:`ActiveSetSensitivity`, solving the QP only when the active set changes) or
        ``"solve"`` (the feedback solves the QP, warm-started).  The sparse backend always solves.

    Attributes
    ----------
    info : dict of the last call: ``status`` (proxsuite status name or ``"ipopt:<status>"``),
        ``fallback`` (bool), ``fallback_to`` (``""`` or the controller whose input was used:
        ``"qp_tracker"``, ``"tvlqr"``, ``"feedforward"``), ``iterations``
        (QP iterations behind this input: its preparations' solves, which ran in the previous
        call, whose ``preparation_iterations`` they are, or in this one when cold or late,
        plus any solve in the feedback; IPOPT's iterations with ``solver="ipopt"``),
        ``feedback_time``, ``preparation_time`` (of this call, for
        the next step), ``step_time`` [s] (wall clock), ``step_cpu_time``,
        ``feedback_cpu_time`` [s] (thread CPU time: without the time the OS gave to other
        processes), ``qp_path`` (``"sensitivity"``: the prepared solution moved to the measured
        state; ``"solve"``: proxsuite in the feedback), ``preparation_iterations`` (QP iterations
        of the solve in this call's preparation, for the next step), ``cold`` (bool), ``late``
        (bool: prepared inside this call), ``slack`` (4,), ``u_nmpc`` (3,) or None, ``error``
        (message of a caught failure or ""), ``phase_cpu_time`` (dict: the call's thread CPU
        time [s] per phase, summing to ``step_cpu_time`` up to the last mark: ``feedback``
        (state in, input out), ``store`` (the solution kept as the next guess), ``shift``,
        ``linearize``, ``condense`` (condensing and the QP's matrices), ``qp_update``,
        ``qp_solve``, ``sensitivity`` (the preparation's phases) and ``other``; a cold or late
        call has its preparation's phases twice or more), ``polished`` (bool: the QP solution
        used is the exact one of its active set, :func:`~.active_set.polish_qp`; the
        ``"sensitivity"`` path always, the ``"solve"`` path of the dense backend unless the
        active set does not give the solution).
    stats : counters since ``reset()``: ``calls``, ``fallbacks``, ``cold_starts``,
        ``unpolished`` (feedback solves whose solution could not be polished: proxsuite's
        own was used).
    """

    name = "nmpc"

    def __init__(self, vehicle, traj, dt: float = 0.05, horizon: int = 20, interval_steps: int = 5,
                 Q=None, R=None, *, tvlqr=None, current=None, params=None, fallback: str = "qp_tracker",
                 qp_tracker=None, solver: str = "rti", max_iter: int = 100, max_iter_in: int = 50,
                 eps_abs: float = 1e-6, slack_weight: float = 1e6, slack_linear_weight: float = 1e4,
                 soft_steps="all", cold_iterations: int = 3, compiled: bool = True, ipopt_options=None,
                 whiten: bool = True, backend: str = "dense", feedback: str = "sensitivity",
                 huber_position: float | None = 4.0):
        dt = check_positive(dt, "dt", "s")
        for nm, val, lo in (("horizon", horizon, 1), ("interval_steps", interval_steps, 1),
                            ("max_iter", max_iter, 0), ("max_iter_in", max_iter_in, 0),
                            ("cold_iterations", cold_iterations, 1)):
            check_integer(val, nm, lo)
        if fallback not in ("qp_tracker", "tvlqr"):
            raise ValueError(f"fallback must be 'qp_tracker' or 'tvlqr', got {fallback!r}")
        if backend not in ("dense", "sparse"):
            raise ValueError(f"backend must be 'dense' (condensed) or 'sparse' (banded), got {backend!r}")
        if feedback not in ("sensitivity", "solve"):
            raise ValueError(f"feedback must be 'sensitivity' or 'solve', got {feedback!r}")
        if solver not in ("rti", "ipopt"):
            raise ValueError(f"solver must be 'rti' or 'ipopt', got {solver!r}")
        for nm, val in (("eps_abs", eps_abs), ("slack_weight", slack_weight),
                        ("slack_linear_weight", slack_linear_weight)):
            check_positive(val, nm)
        self.vehicle, self.traj, self.dt = vehicle, traj, dt
        self.horizon, self.m = int(horizon), int(interval_steps)
        self.solver, self.fallback_kind, self.whiten = solver, fallback, bool(whiten)
        self.backend = backend
        self.feedback = feedback if backend == "dense" else "solve"
        self.cold_iterations = int(cold_iterations)
        if tvlqr is None:
            from .tvlqr import TVLQR
            tvlqr = TVLQR(vehicle, traj, dt, Q, R)
        elif abs(float(tvlqr.dt) - dt) > 1e-12:
            raise ValueError(f"tvlqr.dt = {tvlqr.dt} differs from dt = {dt}")
        self.tvlqr = tvlqr
        self.Q = check_weight(tvlqr.Q if Q is None else Q, vehicle.ndx, "Q", definite=False)
        self.R = check_weight(tvlqr.R if R is None else R, vehicle.nu, "R", definite=True)
        self._S, self._S_inf = np.asarray(tvlqr.S), np.asarray(tvlqr.S_inf)
        self.huber_position = _check_huber(huber_position, self.Q)
        self._qp_tracker = qp_tracker if fallback == "qp_tracker" else None  # "tvlqr": not tried
        if fallback == "qp_tracker" and qp_tracker is None:
            from .qp_tracker import QPTracker
            self._qp_tracker = QPTracker(vehicle, traj, dt=dt, horizon=20, tvlqr=tvlqr)
        self.p = self._p_built = params_vector(vehicle, current, params)  # reset() returns to it
        self.model = _model_for(vehicle, compiled)
        self._fun = self.model.intervals_buffered(self.horizon)
        self._step = BufferedFunction(self.model.step)
        lim = vehicle.limits
        self._u_lo, self._u_hi = lim.u_lower.astype(float), lim.u_upper.astype(float)
        self._soft_lo = np.concatenate([lim.angle_lower, -lim.rate])
        self._soft_hi = np.concatenate([lim.angle_upper, lim.rate])
        N = self.horizon
        if isinstance(soft_steps, str):
            if soft_steps not in ("thinned", "all"):
                raise ValueError(f"soft_steps must be 'thinned', 'all' or a list of nodes, got {soft_steps!r}")
            soft_steps = default_soft_steps(N) if soft_steps == "thinned" else np.arange(1, N + 1)
        soft_steps = np.unique(np.asarray(soft_steps, dtype=int))
        if soft_steps.size == 0 or soft_steps[0] < 1 or soft_steps[-1] > N:
            raise ValueError(f"soft_steps must be nodes in 1..{N}, got {soft_steps.tolist()}")
        self.soft_steps = soft_steps
        self._node_index = np.arange(N)
        self._soft_tiles = (np.tile(self._soft_hi, soft_steps.size), np.tile(self._soft_lo, soft_steps.size),
                            np.tile(np.eye(_NS), (soft_steps.size, 1)))
        self.n_u = 3 * N
        self.n = self.n_u + _NS
        self.n_soft = _NS * soft_steps.size
        self.m_rows = self.n + 2 * self.n_soft  # [inputs | slacks >= 0 | soft upper | soft lower]
        self._w1, self._w2 = float(slack_linear_weight), float(slack_weight)
        # the whitened QP's Hessian: the same every step (identity on the inputs, w2 on the slacks)
        self._H_diag = np.r_[np.ones(self.n_u), np.full(_NS, self._w2)]
        self._H_white = np.diag(self._H_diag)
        self._H_white.flags.writeable = False
        self._box_key = None
        self._phases, self._clock_last = {}, 0.0  # CPU time per phase of the current call
        self._t0 = float(traj.t0)
        self._ticks_x = np.empty((0, vehicle.nx))
        self._ticks_u = np.empty((0, 3))
        self._ticks_csum = np.zeros((1, 3))  # [0; cumsum(_ticks_u)]: the grid's interval means
        self._extend_reference(max(int(tvlqr.lin.n_knots), 1) + self.m * (N + 2))
        self._max_iter, self._max_iter_in, self._eps_abs = int(max_iter), int(max_iter_in), float(eps_abs)
        self._scale = self._input_scale()
        self._d_all = np.tile(self._scale, N)
        if solver == "ipopt":
            self._build_nlp(ipopt_options)
        else:
            self._build_qp()
        self.reset()

    # ------------------------------------------------------------------ reference and grid
    def _extend_reference(self, n_ticks: int) -> None:
        """Reference states and hold-mean inputs at the control ticks ``t_0 + i dt``, i < n_ticks."""
        have = self._ticks_x.shape[0]
        if n_ticks <= have:
            return
        n_ticks = max(n_ticks, 2 * have)
        times = self._t0 + self.dt * np.arange(have, n_ticks)
        self._ticks_x = np.vstack([self._ticks_x, _states_at(self.traj, times)])
        self._ticks_u = np.vstack([self._ticks_u, _hold_mean_inputs(self.traj, times, self.dt)])
        # the running sum over every tick, once (cumsum adds in order: any prefix is the
        # prefix's own cumsum, bit for bit)
        self._ticks_csum = np.vstack([np.zeros(3), np.cumsum(self._ticks_u, axis=0)])

    def node_ticks(self, tick: int) -> np.ndarray:
        """Control ticks (N+1,) of the nodes for a call at tick ``tick`` (node 0 = ``tick``)."""
        m, N = self.m, self.horizon
        first = (tick // m + 1) * m
        return np.concatenate([[tick], first + m * np.arange(N)])

    def _grid(self, tick: int):
        """(node ticks, h (N,), reference at nodes 1..N (N, 17), mean reference input per interval (N, 3))."""
        nodes = self.node_ticks(tick)
        self._extend_reference(int(nodes[-1]) + self.m + 1)
        steps = np.diff(nodes)
        h = steps * self.dt
        csum = self._ticks_csum  # cached by _extend_reference
        ur = (csum[nodes[1:]] - csum[nodes[:-1]]) / steps[:, None]
        return nodes, h, self._ticks_x[nodes[1:]], ur

    def _terminal_weight(self, tick: int) -> np.ndarray:
        return self._S[tick] if tick < self._S.shape[0] else self._S_inf

    def _input_scale(self) -> np.ndarray:
        """Jacobi scale per input component from the Gauss-Newton Hessian of a cold start at
        ``t_0`` (fixed for the run, so that warm starts stay consistent): the joint torques
        act on ~0.01 kg m^2, their natural unit is far below their limit."""
        tick = 0
        nodes, h, xr, ur = self._grid(tick)
        xb = np.vstack([self._ticks_x[0], xr])
        lin = self._linearize(xb, ur.copy(), h, xr)
        H = self._condensed(lin, nodes, h, ur, ur)[0]
        diag = np.diag(H).reshape(self.horizon, 3)
        return 1.0 / np.sqrt(np.maximum(diag.mean(axis=0), 1e-12))

    # ------------------------------------------------------------------ model parameters
    def adapt(self, estimate) -> None:
        """Use an :class:`~deepleng_ctrl.estimation.estimate.Estimate`'s current and
        parameters from the next preparation on (CasADi parameters: nothing is rebuilt); a
        parameter that is not an NMPC parameter (a CG shift) is left out
        (:func:`~.nmpc_model.nmpc_params`)."""
        self.set_params(current=estimate.current, params=nmpc_params(estimate.params))

    def set_params(self, current=None, params=None) -> None:
        """Set the model's world current (3,) [m/s] and ``Vehicle.modified`` factors."""
        self.p = params_vector(self.vehicle, current, params)

    def set_input_limits(self, u_lower, u_upper) -> None:
        """Change the hard input bounds ``u_lower <= u <= u_upper`` (3,) [N, N m, N m] (e.g. a
        thrust limit that dropped): the QP's bound rows and the clipping of the command use them
        from the next call on (the step prepared for it is prepared again inside that call,
        ``info["late"]``; nothing is rebuilt).  The bounds need not lie within the vehicle's own
        limits.  A QP tracker fallback with the same method is told too.  ValueError for bounds
        that are not (3,), NaN, an infinite thrust or not ``lower < upper`` (+-inf torques:
        unbounded)."""
        lo, hi = check_input_box(u_lower, u_upper, 3)
        if np.array_equal(lo, self._u_lo) and np.array_equal(hi, self._u_hi):
            return
        self._u_lo, self._u_hi = lo, hi
        if self._prep is not None and self.solver == "rti":
            self._prep = None  # prepared with the old bounds: prepare again in the next call
        tracker_limits = getattr(self._qp_tracker, "set_input_limits", None)
        if tracker_limits is not None:
            tracker_limits(lo, hi)

    # ------------------------------------------------------------------ linearization
    def _linearize(self, xb, ub, h, xr) -> dict:
        """All intervals' linearization about the guess ``xb (N+1, 17), ub (N, 3)``."""
        N = self.horizon
        # column-major buffers: a (r, N) input is the C-order (N, r) array; the (16, 16 N)
        # output of N blocks is, C-ordered, (N, 16 columns, 16 rows): the blocks transposed
        gap, A, B, e, J = self._fun(xb[:-1].T, ub.T, xb[1:].T, h, xr.T, self.p)
        lin = {"gap": gap.reshape(N, 16).copy(), "A": A.reshape(N, 16, 16).transpose(0, 2, 1).copy(),
               "B": B.reshape(N, 3, 16).transpose(0, 2, 1).copy(), "e": e.reshape(N, 16).copy(),
               "J": J.reshape(N, 16, 16).transpose(0, 2, 1).copy(), "xb": xb, "ub": ub}
        for k in ("gap", "A", "B", "e", "J"):
            if not np.all(np.isfinite(lin[k])):
                bad = np.flatnonzero(~np.isfinite(lin[k]).reshape(N, -1).all(axis=1))
                raise FloatingPointError(f"the linearization about the guess is not finite: {k} of interval(s) "
                                         f"{bad.tolist()} (0..{N - 1})")
        return lin

    def position_weights(self, e) -> np.ndarray:
        """IRLS factors ``rho (n,)`` of the stage cost's position block for node errors
        ``e (n, 16)`` (``difference(x_ref, x)``; ``p = e[:, :3]`` in the reference's body frame,
        module docstring): ``(1 + p' Q_pp p / kappa^2)^(-1/2)``; ones without
        ``huber_position``."""
        e = np.asarray(e, dtype=float)
        if self.huber_position is None:
            return np.ones(e.shape[0])
        p = e[:, :3]
        s2 = np.einsum("ja,ab,jb->j", p, self.Q[:3, :3], p)
        return 1.0 / np.sqrt(1.0 + s2 / self.huber_position ** 2)

    def _node_weights(self, lin, nodes, h) -> np.ndarray:
        """Gauss-Newton weights ``W (N, 16, 16)`` of the errors at nodes 1..N: ``w_j Q`` with
        the position block reweighted (:meth:`position_weights`) on the stages, ``S`` at the
        terminal node."""
        w = h / self.dt
        W = np.empty((self.horizon, 16, 16))
        W[:-1] = w[1:, None, None] * self.Q  # node j (1..N-1) weighs interval j
        if self.huber_position is not None:
            W[:-1, :3, :3] *= self.position_weights(lin["e"][:-1])[:, None, None]
        W[-1] = self._terminal_weight(int(nodes[-1]))
        return W

    def _condensed(self, lin, nodes, h, ur, ub):
        """Condensed Gauss-Newton QP data in the unscaled input step dU (see module docstring):
        ``Hm (3N, 3N), g0 (3N,), G (3N, 16)`` and the predictions ``M (N, 16, 17 + 3N)`` of
        :func:`condense_affine` (``dX_j = M_j [1; dx_0; dU]``).

        With ``M`` the three products ``Gamma' Qt [c | Phi | Gamma]`` and ``Gamma' qt`` are one
        matrix product: ``P = Gamma' [Qt M | qt]`` (the stage blocks stacked)."""
        N = self.horizon
        M = condense_affine(lin["A"], lin["B"], lin["gap"])
        w = h / self.dt
        W = self._node_weights(lin, nodes, h)
        J, e = lin["J"], lin["e"]
        Qt = np.swapaxes(J, 1, 2) @ (W @ J)
        k = M.shape[2]
        QM = np.empty((N, 16, k + 1))  # [Qt_j M_j | qt_j]
        np.matmul(Qt, M, out=QM[:, :, :k])
        QM[:, :, k] = np.einsum("jba,jb->ja", J, np.einsum("jab,jb->ja", W, e))
        gamma = M.reshape(N * 16, k)[:, 17:]
        P = gamma.T @ QM.reshape(N * 16, k + 1)
        Hm = P[:, 17:k]
        Hm = 0.5 * (Hm + Hm.T)
        Hm.reshape(N, 3, N, 3)[self._node_index, :, self._node_index, :] += w[:, None, None] * self.R  # + Rbar
        g0 = P[:, 0] + P[:, k] + (w[:, None] * ((ub - ur) @ self.R)).reshape(-1)  # R symmetric
        return Hm, g0, P[:, 1:17], M

    # ------------------------------------------------------------------ QP
    def _proxsuite_settings(self, qp) -> None:
        configure_warm_started(qp, max_iter=self._max_iter, max_iter_in=self._max_iter_in, eps_abs=self._eps_abs)
        # the infeasibility test is off (thresholds 1e-14: the QP is feasible by construction);
        # not evaluating it at all saves its products every iteration (same iterates to 1e-13)
        qp.settings.frequence_infeasibility_check = 2 ** 31 - 1

    def _build_qp(self) -> None:
        if self.backend == "sparse":
            self._sparse_pattern()
            qp = proxqp.sparse.QP(self.n + 16 * self.horizon, 16 * self.horizon, self.m_rows)
        else:
            # whitened: the Hessian is diagonal (proxsuite's Diagonal type: the same iterates, fewer
            # products; docs/control.md)
            htype = proxqp.dense.HessianType.Diagonal if self.whiten else proxqp.dense.HessianType.Dense
            qp = proxqp.dense.QP(self.n, 0, self.m_rows, False, htype, proxqp.dense.DenseBackend.PrimalDualLDLT)
        self._proxsuite_settings(qp)
        self.qp = qp
        # set up once with a cold start's data at t_0, so that every step is an update
        prep = self._prepare(0, *self._cold_guess(0, self._ticks_x[0]))
        if self.backend == "sparse":
            qp.init(H=prep["H"], g=prep["g0"], A=prep["A"], b=prep["b0"], C=prep["C"], l=prep["l0"], u=prep["u0"])
        else:
            qp.init(H=prep["H"], g=prep["g0"], C=prep["C"], l=prep["l0"], u=prep["u0"])
        self._prep = None

    # ------------------------------------------------------------------ banded (sparse) QP
    def _sparse_pattern(self) -> None:
        """Fixed COO index lists of the banded QP (variables ``[z (3N); s (4); dX_1..dX_N (16N)]``):
        proxsuite's sparse ``update`` keeps the pattern given to ``init`` (explicit zeros kept)."""
        N, n_u, n = self.horizon, self.n_u, self.n
        blk = lambda r0, c0, nr, nc: (np.repeat(np.arange(r0, r0 + nr), nc), np.tile(np.arange(c0, c0 + nc), nr))
        hr, hc = zip(*([blk(3 * j, 3 * j, 3, 3) for j in range(N)] + [blk(n_u, n_u, _NS, _NS)]
                       + [blk(n + 16 * j, n + 16 * j, 16, 16) for j in range(N)]))
        ar, ac = [], []
        for j in range(N):
            for r, c in (blk(16 * j, n + 16 * j, 16, 16), blk(16 * j, 3 * j, 16, 3)):
                ar.append(r)
                ac.append(c)
            if j:
                r, c = blk(16 * j, n + 16 * (j - 1), 16, 16)
                ar.append(r)
                ac.append(c)
        self._sp_h = (np.concatenate(hr), np.concatenate(hc))
        self._sp_a = (np.concatenate(ar), np.concatenate(ac))
        self._sp_C = self._sparse_constraints()

    def _sparse_constraints(self):
        """The banded QP's inequality matrix (constant: built once): the input and slack rows,
        then the soft rows ``(dX - s) / sqrt 2 <= (hi - xb) / sqrt 2`` and ``(dX + s) / sqrt 2 >=
        (lo - xb) / sqrt 2`` at the soft nodes."""
        N, n_u, n = self.horizon, self.n_u, self.n
        sj, ns = self.soft_steps - 1, self.n_soft
        rows = [np.arange(n_u), n_u + np.arange(_NS)]
        cols = [np.arange(n_u), n_u + np.arange(_NS)]
        vals = [np.ones(n_u), np.ones(_NS)]
        xcols = (n + 16 * sj[:, None] + _SOFT_TANGENT[None, :]).reshape(-1)
        scols = np.tile(n_u + np.arange(_NS), sj.size)
        r2 = 1.0 / math.sqrt(2.0)
        for side, sign in ((0, -1.0), (1, 1.0)):
            r0 = n + side * ns + np.arange(ns)
            rows += [r0, r0]
            cols += [xcols, scols]
            vals += [np.full(ns, r2), np.full(ns, sign * r2)]
        return sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                             shape=(self.m_rows, n + 16 * N))

    def _qp_data_sparse(self, lin, nodes, h, ur) -> dict:
        """The banded QP of one preparation: dynamics as equalities, no condensing."""
        N, n_u, n = self.horizon, self.n_u, self.n
        nv = n + 16 * N
        d = self._scale
        w = h / self.dt
        W = self._node_weights(lin, nodes, h)
        J, e = lin["J"], lin["e"]
        Qt = np.swapaxes(J, 1, 2) @ (W @ J)
        qt = np.einsum("jba,jb->ja", J, np.einsum("jab,jb->ja", W, e))
        Rz = w[:, None, None] * (d[:, None] * self.R * d[None, :])[None]
        hdata = np.concatenate([Rz.reshape(-1), (self._w2 * np.eye(_NS)).reshape(-1), Qt.reshape(-1)])
        H = sp.csc_matrix((hdata, self._sp_h), shape=(nv, nv))
        g = np.concatenate([np.einsum("jab,jb->ja", Rz, (lin["ub"] - ur) / d).reshape(-1),
                            np.full(_NS, self._w1), qt.reshape(-1)])
        adata = []
        for j in range(N):
            adata += [_EYE16_FLAT, (-lin["B"][j] * d[None, :]).reshape(-1)]
            if j:
                adata.append(-lin["A"][j].reshape(-1))
        A = sp.csc_matrix((np.concatenate(adata), self._sp_a), shape=(16 * N, nv))
        b0 = lin["gap"].reshape(-1).copy()
        E = np.zeros((16 * N, 16))
        E[:16] = lin["A"][0]  # b = b0 + E dx_0
        m, ns = self.m_rows, self.n_soft
        sj = self.soft_steps - 1
        soft_hi, soft_lo, _ = self._soft_tiles
        lo_box, hi_box = self._box_tiles()
        l0, u0 = np.full(m, -np.inf), np.full(m, np.inf)
        ub = lin["ub"].reshape(-1)
        l0[:n_u] = (lo_box - ub) / self._d_all
        u0[:n_u] = (hi_box - ub) / self._d_all
        l0[n_u:n] = 0.0
        base = lin["xb"][1:][sj][:, _SOFT_STATE].reshape(-1)
        r2 = 1.0 / math.sqrt(2.0)
        u0[n:n + ns] = r2 * (soft_hi - base)
        l0[n + ns:] = r2 * (soft_lo - base)
        if not (np.all(np.isfinite(hdata)) and np.all(np.isfinite(g)) and np.all(np.isfinite(A.data))):
            raise FloatingPointError("the banded QP is not finite (the guess diverged)")
        return {"H": H, "g0": g, "A": A, "b0": b0, "E": E, "C": self._sp_C, "l0": l0, "u0": u0, "lin": lin, "nodes": nodes,
                "h": h}

    def _qp_data(self, lin, nodes, h, ur) -> dict:
        """The QP of one preparation (scaled variables ``[z; s]``)."""
        n_u, n = self.n_u, self.n
        Hm, g0, G, M = self._condensed(lin, nodes, h, ur, lin["ub"])
        d = self._d_all
        # whitened input step: D Hm D = L L' (Cholesky), z = T w with T = L'^-1, so the input
        # block of the Hessian is the identity (the condensed Hessian's condition number was
        # 1e6-1e12 on the recovery runs and proxsuite then hit its iteration caps)
        hz = d[:, None] * Hm * d[None, :]
        if not (np.all(np.isfinite(hz)) and np.all(np.isfinite(g0)) and np.all(np.isfinite(G))
                and np.all(np.isfinite(M))):
            raise FloatingPointError("the condensed QP is not finite (the guess diverged)")
        if self.whiten:
            L, info = sla.lapack.dpotrf(hz, lower=1, clean=1)
            if info != 0:
                raise np.linalg.LinAlgError(f"the condensed Hessian is not positive definite (dpotrf {info})")
            L_inv, info = sla.lapack.dtrtri(L, lower=1)
            if info != 0:
                raise np.linalg.LinAlgError(f"the condensed Hessian's Cholesky factor is singular (dtrtri {info})")
            T = L_inv.T  # upper triangular
            H = self._H_white  # the same every step (never written to)
        else:
            T = np.eye(n_u)
            H = np.zeros((n, n))
            H[:n_u, :n_u] = hz
            H[n_u:, n_u:] = self._w2 * np.eye(_NS)
        dT = d[:, None] * T  # dU = D T w
        g = np.empty(n)
        g[:n_u] = g0 @ dT
        g[n_u:] = self._w1
        Gz = np.zeros((n, 16))
        Gz[:n_u] = dT.T @ G
        m, ns = self.m_rows, self.n_soft
        up, lo = slice(n, n + ns), slice(n + ns, m)
        C = np.zeros((m, n))
        C[:n_u, :n_u] = T  # rows of z = dU / D = T w (the input bounds are in z)
        C[n_u:n, n_u:] = np.eye(_NS)
        soft_hi, soft_lo, smap = self._soft_tiles
        sj = self.soft_steps - 1  # rows of the predictions dX_j, nodes 1..N
        Ms = M[sj[:, None], _SOFT_TANGENT[None, :]].reshape(ns, M.shape[2])  # [c | Phi | Gamma] rows
        gc = Ms[:, 17:] @ dT
        C[up, :n_u], C[up, n_u:] = gc, -smap
        C[lo, :n_u], C[lo, n_u:] = gc, smap
        Wm = np.zeros((m, 16))
        Wm[up], Wm[lo] = Ms[:, 1:17], Ms[:, 1:17]
        lo_box, hi_box = self._box_tiles()
        ub = lin["ub"].reshape(-1)
        l0 = np.full(m, -np.inf)
        u0 = np.full(m, np.inf)
        l0[:n_u] = (lo_box - ub) / d
        u0[:n_u] = (hi_box - ub) / d
        l0[n_u:n] = 0.0
        base = lin["xb"][1:][sj][:, _SOFT_STATE].reshape(-1) + Ms[:, 0]
        u0[up] = soft_hi - base
        l0[lo] = soft_lo - base
        if not (np.all(np.isfinite(C[:n_u])) and np.all(np.isfinite(gc)) and np.all(np.isfinite(base))
                and np.all(np.isfinite(ub))):
            raise FloatingPointError("the condensed QP is not finite (the guess diverged)")
        norm = np.sqrt(np.einsum("ij,ij->i", C, C))  # unit rows
        C /= norm[:, None]
        Wm /= norm[:, None]
        l0 /= norm
        u0 /= norm
        return {"H": H, "g0": g, "G": Gz, "C": C, "l0": l0, "u0": u0, "W": Wm, "M": M, "dT": dT, "lin": lin,
                "nodes": nodes, "h": h}

    def _box_tiles(self):
        """The input box tiled over the horizon ``(lo (3N,), hi (3N,))`` (cached per box)."""
        key = (self._u_lo.tobytes(), self._u_hi.tobytes())
        if self._box_key != key:
            self._box_key = key
            self._box = (np.tile(self._u_lo, self.horizon), np.tile(self._u_hi, self.horizon))
        return self._box

    # ------------------------------------------------------------------ guesses
    def _cold_guess(self, tick: int, x):
        """Guess from the reference (node 0 = ``x``)."""
        nodes, h, xr, ur = self._grid(tick)
        xb = np.vstack([np.asarray(x, dtype=float), xr])
        return xb, ur.copy()

    def _shifted_guess(self, tick: int):
        """The last solution moved to the nodes of ``tick`` (exact on the anchored grid)."""
        old_nodes, X, U = self._sol_nodes, self._X, self._U
        nodes = self.node_ticks(tick)
        N = self.horizon
        xb = np.empty((N + 1, self.vehicle.nx))
        ub = np.empty((N, 3))
        pos = np.searchsorted(old_nodes, nodes)
        found = (pos <= N) & (old_nodes[np.minimum(pos, N)] == nodes)
        if 0 < nodes[0] - old_nodes[0] <= old_nodes[1] - old_nodes[0]:
            # inside the old first interval: the measured state predicted with the input sent
            u_sent = U[0] if self._u_applied is None else self._u_applied
            xb[0] = self._predict(X[0], u_sent, (nodes[0] - old_nodes[0]) * self.dt)
        elif found[0]:
            xb[0] = X[pos[0]]
        else:  # later than the old first interval
            xb[0] = self._predict(X[0], U[0], (nodes[0] - old_nodes[0]) * self.dt)
        kept = np.flatnonzero(found[1:]) + 1  # nodes that stay: the old solution's
        xb[kept] = X[pos[kept]]
        for j in np.flatnonzero(~found[1:]) + 1:  # past the old horizon, in order: one step from
            xb[j] = self._predict(xb[j - 1], U[-1], (nodes[j] - nodes[j - 1]) * self.dt)  # the previous node
        k_old = np.minimum(np.maximum(np.searchsorted(old_nodes, nodes[:-1], side="right") - 1, 0), N - 1)
        ub[:] = U[k_old]
        self._shift_map = (k_old, pos, found)
        return xb, ub

    def _predict(self, x, u, h: float) -> np.ndarray:
        out = self._step(x, u, h, self.p)[0].copy()
        quat = out[3:7]
        quat /= math.sqrt(quat @ quat)  # what np.linalg.norm computes, without its overhead
        return out

    def _shifted_multipliers(self) -> np.ndarray:
        """Previous multipliers moved with the shift (input rows per interval, soft rows per node)."""
        z_old = self._z
        k_old, pos, found = self._shift_map
        z = np.zeros(self.m_rows)
        z[:self.n_u] = z_old[:self.n_u].reshape(self.horizon, 3)[k_old].reshape(-1)
        z[self.n_u:self.n] = z_old[self.n_u:self.n]
        steps = self.soft_steps
        # soft rows of new node steps[i] come from the old row of node pos[steps[i]], if that had rows
        src = pos[steps]
        r = np.minimum(np.searchsorted(steps, src), steps.size - 1)
        keep = found[steps] & (steps[r] == src)
        for side in (0, 1):
            base = self.n + side * self.n_soft
            old = z_old[base:base + self.n_soft].reshape(-1, _NS)
            new = z[base:base + self.n_soft].reshape(-1, _NS)
            new[keep] = old[r[keep]]
        return z

    # ------------------------------------------------------------------ protocol
    def reset(self) -> None:
        """Forget the guess, the warm start, the counters, a box told by
        :meth:`set_input_limits` and the current and factors set since construction
        (:meth:`adapt`, :meth:`set_params`): a new run starts with the vehicle's limits and the
        model this NMPC was built with, whatever the last run estimated."""
        self.p = self._p_built
        lim = self.vehicle.limits
        self._u_lo, self._u_hi = lim.u_lower.astype(float), lim.u_upper.astype(float)
        self.info: dict = {}
        self.stats = {"calls": 0, "fallbacks": 0, "cold_starts": 0, "unpolished": 0}
        self._prep = None
        self._X = self._U = self._sol_nodes = None
        self._z = np.zeros(self.m_rows)
        self._slack = np.zeros(_NS)
        self._u_applied = None
        self._last_qp = None
        self._c_feedback_done = 0.0
        for c in (self.tvlqr, self._qp_tracker):
            if c is not None and hasattr(c, "reset"):
                c.reset()

    def tick(self, t: float) -> int:
        """Control tick ``floor((t - t_0) / dt)`` of time ``t`` (>= 0)."""
        return max(0, math.floor((float(t) - self._t0) / self.dt + 1e-9))

    def _prepare(self, tick: int, xb, ub) -> dict:
        nodes, h, xr, ur = self._grid(tick)
        with np.errstate(over="ignore", invalid="ignore"):  # non-finite data raise below
            lin = self._linearize(xb, ub, h, xr)
            self._clock("linearize")
            prep = (self._qp_data_sparse if self.backend == "sparse" else self._qp_data)(lin, nodes, h, ur)
            self._clock("condense")
        prep["tick"] = tick
        return prep

    def _clock(self, phase: str) -> None:
        """Charge the thread CPU time since the last mark to ``phase`` (``info["phase_cpu_time"]``)."""
        now = time.thread_time()
        self._phases[phase] = self._phases.get(phase, 0.0) + now - self._clock_last
        self._clock_last = now

    def _load_qp(self, prep) -> None:
        if self.backend == "sparse":
            self.qp.update(H=prep["H"], A=prep["A"], C=prep["C"], l=prep["l0"], u=prep["u0"])
        elif self.feedback == "sensitivity":
            if self.whiten:  # H is the same identity and slack block every step
                self.qp.update(g=prep["g0"], C=prep["C"], l=prep["l0"], u=prep["u0"])
            else:
                self.qp.update(H=prep["H"], g=prep["g0"], C=prep["C"], l=prep["l0"], u=prep["u0"])
            self._clock("qp_update")
            self._presolve(prep)
        else:
            self.qp.update(H=prep["H"], C=prep["C"])
            self._clock("qp_update")

    def _presolve(self, prep) -> None:
        """Preparation: solve the QP for the predicted initial state (``dx_0 = 0``) and take its
        affine sensitivity in ``dx_0`` under the active set found (``prep["sens"]``, or None
        when the solve failed: the feedback then solves the QP itself)."""
        qp = self.qp
        x_ws = np.zeros(self.n)
        x_ws[self.n_u:] = self._slack
        qp.solve(x_ws, None, self._z)
        self._clock("qp_solve")
        res = qp.results
        prep["iterations"] = int(res.info.iter)
        prep["sens"] = None
        if res.info.status != proxqp.PROXQP_SOLVED or not np.all(np.isfinite(res.x)):
            return
        prep["y0"], prep["z0"] = res.x.copy(), res.z.copy()
        prep["sens"] = active_set_sensitivity(prep["H"], prep["C"], prep["g0"], prep["l0"], prep["u0"],
                                              prep["G"], prep["W"], res.z, tol=self._eps_abs,
                                              hessian_diagonal=self._H_diag if self.whiten else None)
        self._clock("sensitivity")

    def __call__(self, t: float, x) -> np.ndarray:
        """Input ``u (3,)`` for the measured state ``x (17,)`` at time ``t`` [s].

        An ``x`` of the wrong shape or a non-finite ``t`` raises ValueError (the caller's
        error).  A state with non-finite values or a non-unit quaternion (a navigation fault at
        run time) goes down the fallback chain instead, with the reason in ``info["error"]``:
        the vehicle keeps getting a command."""
        t_start = time.perf_counter()
        c_start = time.thread_time()
        x = np.asarray(x, dtype=float)
        if x.shape != (self.vehicle.nx,):
            raise ValueError(f"x must be a state of shape ({self.vehicle.nx},), got shape {x.shape}")
        if not math.isfinite(float(t)):
            raise ValueError(f"t must be a finite time [s], got {t!r}")
        self._phases, self._clock_last = {}, c_start
        self.stats["calls"] += 1
        tick = self.tick(t)
        ready = self._prep is not None and self._prep["tick"] == tick and self._X is not None
        # not prepared (the last step fell back, or an irregular call): shift the last solution
        # now if it is recent, else start cold
        late = (not ready and self._X is not None and self._sol_nodes is not None
                and 0 < tick - int(self._sol_nodes[0]) <= self.m * self.horizon // 2)
        cold = not (ready or late)
        info = {"status": "", "fallback": False, "fallback_to": "", "iterations": 0, "cold": cold, "late": late,
                "error": "", "u_nmpc": None, "slack": np.full(_NS, np.nan), "feedback_time": 0.0,
                "preparation_time": 0.0, "qp_path": "", "preparation_iterations": 0, "polished": False}
        try:
            self.vehicle.check_x(x, "x")  # values: a fault here falls back (docstring)
            if self.solver == "ipopt":
                u = self._ipopt_step(tick, x, info)
            else:
                u = self._rti_step(tick, x, cold, info, t_start)
        except _FAILURES as exc:
            info["error"] = f"{type(exc).__name__}: {exc}"
            info["status"] = info["status"] or "error"
            u = None
        if u is None:
            u = self._fall_back(t, x, info)
            info["feedback_time"] = time.perf_counter() - t_start
        else:
            try:
                t_prep = time.perf_counter()
                if self.solver == "rti":
                    self._prepare_next(tick + 1)
                    info["preparation_iterations"] = self._prep.get("iterations", 0)
                info["preparation_time"] = time.perf_counter() - t_prep
            except _FAILURES as exc:  # the next call starts cold
                self._prep = None
                info["error"] = f"preparation for the next step: {type(exc).__name__}: {exc}"
        info["step_time"] = time.perf_counter() - t_start
        info["step_cpu_time"] = time.thread_time() - c_start
        self._clock("other")
        info["phase_cpu_time"] = self._phases
        info["feedback_cpu_time"] = self._c_feedback_done - c_start if info["feedback_time"] and not info["fallback"] \
            else info["step_cpu_time"]
        self.info = info
        return u

    def _rti_step(self, tick: int, x, cold: bool, info: dict, t_start: float):
        """Feedback (after a preparation); a cold start iterates ``cold_iterations`` times."""
        if cold:
            self.stats["cold_starts"] += 1
            xb, ub = self._cold_guess(tick, x)
            self._z = np.zeros(self.m_rows)
            self._slack = np.zeros(_NS)
            self._prep = self._prepare(tick, xb, ub)
            self._load_qp(self._prep)
            iters = self.cold_iterations
        else:
            if self._prep is None or self._prep["tick"] != tick:  # late: prepare now
                self._prepare_next(tick)
            iters = 1
        u = None
        for it in range(iters):
            if it > 0:  # another SQP iteration about the new solution, same nodes
                self._prep = self._prepare(tick, self._X.copy(), self._U.copy())
                self._load_qp(self._prep)
            u = self._feedback(x, info)
            if u is None:
                return None
        info["feedback_time"] = self._t_feedback_done - t_start
        return u

    def _feedback(self, x, info: dict):
        prep = self._prep
        xb0 = prep["lin"]["xb"][0]
        dx0 = self.vehicle.difference(xb0, x)
        sens = prep.get("sens")
        info["iterations"] += prep.get("iterations", 0)
        if sens is not None:  # the prepared solution moved to dx_0 under its active set
            sol, z = sens.evaluate(dx0)
            if sol is not None:
                info["qp_path"] = "sensitivity"
                info["polished"] = True  # the active set's exact solution
                info["status"] = "solved"
                info["pri_res"], info["dua_res"] = 0.0, 0.0
                self._last_qp = (prep, dx0, sol, z)
                return self._feedback_input(prep, x, dx0, sol, z, info)
        info["qp_path"] = "solve"
        qp = self.qp
        if self.backend == "sparse":  # only the first dynamics row block sees dx_0
            qp.update(g=prep["g0"], b=prep["b0"] + prep["E"] @ dx0)
            x_ws, z_ws = np.zeros(self.n + 16 * self.horizon), self._z
            x_ws[self.n_u:self.n] = self._slack
        else:
            wx = prep["W"] @ dx0
            g, lo, hi = prep["g0"] + prep["G"] @ dx0, prep["l0"] - wx, prep["u0"] - wx
            qp.update(g=g, l=lo, u=hi)
            if sens is not None:  # start from the prepared solution moved to dx_0
                x_ws, z_ws = sens.extrapolate(dx0)
            elif "y0" in prep:  # the prepared solve, without a usable active set
                x_ws, z_ws = prep["y0"], prep["z0"]
            else:
                x_ws, z_ws = np.zeros(self.n), self._z
                x_ws[self.n_u:self.n] = self._slack
        qp.solve(x_ws, None, z_ws)
        res = qp.results
        status = res.info.status
        info["status"] = _STATUS_NAMES.get(status, str(status))
        info["iterations"] += int(res.info.iter)
        info["pri_res"], info["dua_res"] = float(res.info.pri_res), float(res.info.dua_res)
        sol, z = res.x.copy(), res.z.copy()
        self._last_qp = (prep, dx0, sol, z)
        if status != proxqp.PROXQP_SOLVED or not np.all(np.isfinite(sol)):
            return None
        if self.backend == "dense":  # recomputed on its active set: no longer proxsuite's last digits
            exact = polish_qp(prep["H"], g, prep["C"], lo, hi, z, self._eps_abs,
                              hessian_diagonal=self._H_diag if self.whiten else None)
            info["polished"] = exact is not None
            if exact is None:
                self.stats["unpolished"] += 1
            else:
                sol, z = exact
                self._last_qp = (prep, dx0, sol, z)
        return self._feedback_input(prep, x, dx0, sol, z, info)

    def _feedback_input(self, prep, x, dx0, sol, z, info: dict) -> np.ndarray:
        """The input of the QP solution ``sol`` (clipped to the box); the timers stop here and
        the solution is stored as the next guess."""
        if self.backend == "sparse":
            du0 = self._scale * sol[:3]
        else:
            du0 = prep["dT"][:3] @ sol[:self.n_u]
        u_nmpc = prep["lin"]["ub"][0] + du0
        u = np.minimum(np.maximum(u_nmpc, self._u_lo), self._u_hi)
        self._u_applied = u
        self._t_feedback_done = time.perf_counter()
        self._c_feedback_done = time.thread_time()
        self._clock("feedback")
        info["u_nmpc"] = u_nmpc
        info["slack"] = sol[self.n_u:self.n].copy()
        dU = self._d_all * sol[:self.n_u] if self.backend == "sparse" else prep["dT"] @ sol[:self.n_u]
        self._store_solution(prep, x, dx0, dU, sol, z)
        self._clock("store")
        return u

    def _store_solution(self, prep, x, dx0, dU, sol, z) -> None:
        N = self.horizon
        if self.backend == "sparse":
            dX = sol[self.n:].reshape(N, 16)
        else:
            M = prep["M"]  # dX_j = c_j + Phi_j dx_0 + Gamma_j dU
            v = np.empty(M.shape[2])
            v[0], v[1:17], v[17:] = 1.0, dx0, dU
            dX = M @ v
        xb = prep["lin"]["xb"]
        X = np.empty_like(xb)
        X[0] = x
        nq, nv, model = self.vehicle.nq, self.vehicle.nv, self.vehicle.model
        X[1:, nq:] = xb[1:, nq:] + dX[:, nv:]
        for j in range(N):  # the chart's integrate (Vehicle.integrate) without its input checks
            X[j + 1, :nq] = pin.integrate(model, xb[j + 1, :nq], dX[j, :nv])
        self._X = X
        self._U = prep["lin"]["ub"] + dU.reshape(N, 3)
        self._sol_nodes = prep["nodes"]
        self._slack = sol[self.n_u:self.n].copy()
        self._z = z

    def _prepare_next(self, tick: int) -> None:
        xb, ub = self._shifted_guess(tick)
        z = self._shifted_multipliers()
        self._clock("shift")
        self._prep = self._prepare(tick, xb, ub)
        self._z = z
        self._load_qp(self._prep)

    def _fall_back(self, t: float, x, info: dict) -> np.ndarray:
        """QP tracker (which falls back to TVLQR itself), TVLQR, the reference input; the
        input returned is kept as the one sent (the next shift predicts the first node with
        it)."""
        self.stats["fallbacks"] += 1
        self._prep = None
        if info["error"]:  # an exception (non-finite data): the last solution is no guess
            self._X = None
        errors = [info["error"]] if info["error"] else []
        u, used = None, "feedforward"
        for name, ctrl in (("qp_tracker", self._qp_tracker), ("tvlqr", self.tvlqr)):
            if ctrl is None:
                continue
            try:
                u = np.asarray(ctrl(t, x), dtype=float)
            except _FAILURES as exc:
                errors.append(f"{name}: {type(exc).__name__}: {exc}")
                continue
            if np.all(np.isfinite(u)):  # the QP tracker says whether it fell back to TVLQR itself
                used = "tvlqr" if name == "tvlqr" or ctrl.info.get("fallback") else name
                break
            errors.append(f"{name}: non-finite input {u}")
            u = None
        if u is None:
            u = self._ticks_u[min(self.tick(t), self._ticks_u.shape[0] - 1)]
        info["fallback"], info["fallback_to"] = True, used
        info["error"] = "; ".join(errors)
        u = np.minimum(np.maximum(u, self._u_lo), self._u_hi)
        self._u_applied = u
        return u

    # ------------------------------------------------------------------ diagnostics
    def qp_data(self) -> dict:
        """The QP of the last feedback, ``min 1/2 y'Hy + g'y, l <= C y <= u`` (copies), its
        solution ``y`` and multipliers ``z`` (proxsuite's sign convention).  RuntimeError
        before the first QP of a run (and always with ``solver="ipopt"``, which solves no QP)."""
        if self.solver == "ipopt":
            raise RuntimeError("NMPC.qp_data: solver='ipopt' solves the NLP, not a QP")
        if self._last_qp is None:
            raise RuntimeError("NMPC.qp_data: no QP solved since reset()")
        prep, dx0, y, z = self._last_qp
        if self.backend == "sparse":  # the banded QP (its equality right-hand side also moves with dx_0)
            return {"H": prep["H"].copy(), "g": prep["g0"].copy(), "C": prep["C"].copy(), "l": prep["l0"].copy(),
                    "u": prep["u0"].copy(), "y": y.copy(), "z": z.copy()}
        wx = prep["W"] @ dx0
        return {"H": prep["H"].copy(), "g": prep["g0"] + prep["G"] @ dx0, "C": prep["C"].copy(),
                "l": prep["l0"] - wx, "u": prep["u0"] - wx, "y": y.copy(), "z": z.copy()}

    def plan(self) -> tuple[np.ndarray, np.ndarray]:
        """The last solution: node states (N+1, 17) and inputs (N, 3) (None before a solve)."""
        return (None, None) if self._X is None else (self._X.copy(), self._U.copy())

    # ------------------------------------------------------------------ IPOPT: the NLP to convergence
    def _build_nlp(self, ipopt_options) -> None:
        """The same NLP in tangent deviations about the guess (exact constraints, exact cost)."""
        N, nx = self.horizon, self.vehicle.nx
        core = self.model.core.map(N, [False] * 5 + [True, False, False, False], [False, False], {})
        dX = ca.MX.sym("dX", 16, N)
        dU = ca.MX.sym("dU", 3, N)
        s = ca.MX.sym("s", _NS)
        XB = ca.MX.sym("XB", nx, N + 1)
        UB = ca.MX.sym("UB", 3, N)
        Hh = ca.MX.sym("h", 1, N)
        XR = ca.MX.sym("XR", nx, N)
        UR = ca.MX.sym("UR", 3, N)
        P = ca.MX.sym("p", NP)
        S = ca.MX.sym("S", 16, 16)
        dx0 = ca.MX.zeros(16, 1)
        dxs = ca.horzcat(dx0, dX)
        gap, e = core(XB[:, :-1], UB, XB[:, 1:], Hh, XR, P, dxs[:, :-1], dU, dX)
        w = Hh / self.dt
        Qd, Qpp = ca.DM(self.Q), ca.DM(self.Q[:3, :3])
        kappa = self.huber_position
        cost = 0
        for j in range(N - 1):
            quad = 0.5 * ca.bilin(Qd, e[:, j], e[:, j])
            if kappa is not None:  # the position block's 1/2 s^2 becomes the pseudo-Huber (no cross terms)
                s2 = ca.bilin(Qpp, e[:3, j], e[:3, j])
                quad += kappa ** 2 * (ca.sqrt(1.0 + s2 / kappa ** 2) - 1.0) - 0.5 * s2
            cost += w[j + 1] * quad
        cost += 0.5 * ca.bilin(S, e[:, N - 1], e[:, N - 1])
        du_ref = UB + dU - UR
        for j in range(N):
            cost += 0.5 * w[j] * ca.bilin(ca.DM(self.R), du_ref[:, j], du_ref[:, j])
        cost += self._w1 * ca.sum1(s) + 0.5 * self._w2 * ca.sumsqr(s)
        g_dyn = ca.vec(gap - dX)
        soft = []
        for node in self.soft_steps:
            xs = XB[_SOFT_STATE, node] + dX[_SOFT_TANGENT, node - 1]
            soft += [xs - s, xs + s]
        g_all = ca.vertcat(g_dyn, *soft)
        wvar = ca.vertcat(ca.vec(dX), ca.vec(dU), s)
        par = ca.vertcat(ca.vec(XB), ca.vec(UB), ca.vec(Hh), ca.vec(XR), ca.vec(UR), P, ca.vec(S))
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.tol": 1e-8, "ipopt.max_iter": 200,
                "ipopt.warm_start_init_point": "yes", "ipopt.mu_init": 1e-4}
        opts.update(ipopt_options or {})
        self._nlp = ca.nlpsol("nmpc_ipopt", "ipopt", {"x": wvar, "f": cost, "g": g_all, "p": par}, opts)
        inf = np.inf  # unbounded side of the soft rows
        self._nlp_lbg = np.concatenate([np.zeros(16 * N)] + [np.r_[-inf * np.ones(_NS), self._soft_lo]
                                                             for _ in self.soft_steps])
        self._nlp_ubg = np.concatenate([np.zeros(16 * N)] + [np.r_[self._soft_hi, inf * np.ones(_NS)]
                                                             for _ in self.soft_steps])
        self.qp = None

    def _ipopt_step(self, tick: int, x, info: dict):
        N = self.horizon
        t0 = time.perf_counter()
        if self._X is None or self._sol_nodes is None:
            xb, ub = self._cold_guess(tick, x)
            info["cold"] = True
            self.stats["cold_starts"] += 1
        else:
            xb, ub = self._shifted_guess(tick)
            xb[0] = x
        nodes, h, xr, ur = self._grid(tick)
        lbx = np.concatenate([np.full(16 * N, -np.inf), (self._u_lo[None, :] - ub).reshape(-1), np.zeros(_NS)])
        ubx = np.concatenate([np.full(16 * N, np.inf), (self._u_hi[None, :] - ub).reshape(-1), np.full(_NS, np.inf)])
        # decision vector order: vec(dX) is column-major (node by node), vec(dU) likewise
        par = np.concatenate([xb.reshape(-1), ub.reshape(-1), h, xr.reshape(-1), ur.reshape(-1), self.p,
                              self._terminal_weight(int(nodes[-1])).reshape(-1, order="F")])
        w0 = np.zeros(16 * N + 3 * N + _NS)
        args = {"x0": w0, "p": par, "lbx": lbx, "ubx": ubx, "lbg": self._nlp_lbg, "ubg": self._nlp_ubg}
        sol = self._nlp(**args)
        st = self._nlp.stats()
        info["status"] = f"ipopt:{st['return_status']}"
        info["iterations"] = int(st.get("iter_count", 0))
        if not st["success"]:
            return None
        wopt = np.asarray(sol["x"]).ravel()
        dX = wopt[:16 * N].reshape(N, 16)
        dU = wopt[16 * N:16 * N + 3 * N].reshape(N, 3)
        X = np.empty_like(xb)
        X[0] = x
        for j in range(N):
            X[j + 1] = self.vehicle.integrate(xb[j + 1], dX[j])
        self._X, self._U, self._sol_nodes = X, ub + dU, nodes
        info["slack"] = wopt[-_NS:].copy()
        u_nmpc = self._U[0].copy()
        info["u_nmpc"] = u_nmpc
        info["feedback_time"] = time.perf_counter() - t0
        self._c_feedback_done = time.thread_time()
        self._u_applied = np.minimum(np.maximum(u_nmpc, self._u_lo), self._u_hi)
        return self._u_applied
