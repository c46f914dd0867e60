"""Trajectory optimization by direct transcription (CasADi + IPOPT), after the seed paper.

The paper's problem (Rust et al., Trajectory Optimization section, eqs. costs - phid) on
N knots ``k = 0 .. N-1`` with one time step ``h`` shared by all intervals::

    min   w_p / N  sum_k |p_k - p_target|^2                        (paper: sum (s_p^t - s_p^f)^2)
        + 1 / N    sum_k u_k^T W_u u_k                             (paper: sum u_t^2)
        + 1/(N-1)  sum_k (u_{k+1} - u_k)^T W_r (u_{k+1} - u_k)     (added: smooth inputs)
        + w_T ((N - 1) h)^2                                         (paper: (T d)^2)
        + 1 / N    sum_k (psi_dot_k, phi_dot_k)^T W_t (psi_dot_k, phi_dot_k)  (added: smooth angles)
        + 1 / N    sum_k (psi_k, phi_k)^T W_a (psi_k, phi_k)                  (added: angles off their bounds)
        + w_f |p_{N-1} - p_target|^2                                (added: end at the target)
    s.t.  ID(q_k, v_k, a_k, u_k, v_c) = 0        every knot         (paper eq. maneqn)
          x_{k+1} = integrate(x_k, h * phi_k)    every interval     (paper eqs. posint, velint)
          h_min <= h <= h_max                                       (eq. hlimit)
          thrust and joint-torque bounds, thruster angle and angle-rate bounds at every knot
          (eqs. ulimits, psi - phid), optional position box, optional monotonic climb,
          x_0 = x_init, the goal's fixed parts at the last knot, trims at the ends.

The position and input sums are divided by the number of knots so that the same weights
mean the same thing for any N (for a fixed N this is the paper's cost with scaled weights);
the input-rate and thruster-rate terms are additions that give the trackers (TVLQR/MPC at
20 Hz) smooth references; set their weights to zero for the paper's cost.  The final-position
term (``Weights.final_position``, default 0) is the cost of a soft goal that should be *ended*
at rather than hurried towards: with ``w_p = 0`` and ``h_min == h_max`` (a fixed time step) it
is the smallest-final-miss problem of :mod:`deepleng_ctrl.studies.reachability`.

Decision variables are the states ``x_k`` (17 coordinates), inputs ``u_k``, generalized
accelerations ``a_k`` (8) and ``h``; the dynamics enter as *inverse* dynamics residuals
(``SymbolicVehicle.inverse_dynamics``: no mass-matrix inverse in the NLP, sparse exact
Hessians).  Integration happens on the manifold with the package's one chart
(``SymbolicVehicle.integrate`` = ``Vehicle.integrate``, the SE(3) exponential on the free
flyer):

* ``implicit_euler`` (the paper's): ``phi_k = [v_{k+1}; a_{k+1}]``.
* ``trapezoidal`` (second order): ``phi_k = ([v_k; a_k] + [v_{k+1}; a_{k+1}]) / 2``; on
  SE(3) this is the trapezoidal rule in the Lie algebra, whose error against the Magnus
  expansion is O(h^3) per step.

Integration on the manifold keeps every quaternion unit without the paper's norm band; the
start and end trims and the scaling are explained in ``docs/planning.md``.

IPOPT settings (MUMPS, monotone mu, ``tol = 1e-6`` with ``constr_viol_tol = 1e-9``), the
torque and thruster-rate regularization, the initial guesses, and what each fixes:
``docs/planning.md``.

The NLP (casadi Functions and the nlpsol object) is built once per vehicle, knot count,
scheme and constraint structure (:class:`Planner`); new maneuver numbers (start, goal,
limits, weights, box, current) and warm starts only change bounds, parameters and the
initial point.  :func:`plan` keeps the 16 most recently used planners.
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .maneuvers import SCHEMES, Maneuver, load_maneuver, thrust_limit_at
from ..checks import check_integer
from ..rotations import quat_multiply, quat_to_matrix, rpy_to_quat, slerp
from ..trajectory import Trajectory
from ..model.vehicle import VehicleLimits

__all__ = [
    "DEFAULT_IPOPT_OPTIONS",
    "HYDRO_FACTORS",
    "Planner",
    "PlanningError",
    "plan",
    "trim_input",
    "validate",
    "validation_summary",
]

# the Vehicle.modified factors that Planner.solve(params=...) takes as NLP parameters
HYDRO_FACTORS = ("added_mass_scale", "damping_scale", "buoyancy_scale")

DEFAULT_IPOPT_OPTIONS = {
    "linear_solver": "mumps",
    "tol": 1e-6,
    "constr_viol_tol": 1e-9,
    "max_iter": 500,
    "mu_strategy": "monotone",
}

_POS_SCALE = 5.0
_NX, _NDX, _NQ, _NV, _NU = 17, 16, 9, 8, 3
_NZ = _NX + _NU + _NV  # variables per knot
# names of the cost terms, in the order of the NLP's cost (metadata["cost_terms"])
_COST_TERMS = ("position", "input", "input_rate", "duration", "thruster_rate", "thruster_angle", "final_position")


class PlanningError(RuntimeError):
    """The solver did not find a (locally) optimal feasible trajectory.

    Attributes
    ----------
    status : IPOPT's return status string (e.g. ``"Infeasible_Problem_Detected"``).
    stats : the solver's statistics dict (casadi ``solver.stats()``).
    iterations : number of IPOPT iterations.
    constraint_violation : max violation of the constraints and bounds at the returned
        point, in the NLP's scaled units.
    """

    def __init__(self, message: str, *, status: str, stats: dict, iterations: int, constraint_violation: float):
        super().__init__(message)
        self.status = status
        self.stats = stats
        self.iterations = iterations
        self.constraint_violation = constraint_violation


def trim_input(vehicle, x, current=None):
    """The input (3,) that makes ``x`` a trim (zero acceleration), by least squares.

    The acceleration is affine in ``u`` (the thrust direction depends on the state only).

    Returns
    -------
    u : (3,) input.  residual : max |acceleration| at ``(x, u)``.
    """
    x = vehicle.check_x(x)
    q, v = x[:_NQ], x[_NQ:]
    a0 = vehicle.acceleration(q, v, np.zeros(3), current)
    cols = np.column_stack([vehicle.acceleration(q, v, e, current) - a0 for e in np.eye(3)])
    u = np.linalg.lstsq(cols, -a0, rcond=None)[0]
    # one refinement step against round-off
    r = vehicle.acceleration(q, v, u, current)
    u = u - np.linalg.lstsq(cols, r, rcond=None)[0]
    return u, float(np.max(np.abs(vehicle.acceleration(q, v, u, current))))


def _symbolic(vehicle):
    from ..model.symbolic import SymbolicVehicle

    return SymbolicVehicle(vehicle)


@dataclass(frozen=True)
class _Structure:
    knots: int
    scheme: str
    goal_orientation: bool
    monotonic_climb: bool


class Planner:
    """The transcribed NLP for one vehicle, knot count, scheme and constraint structure.

    Parameters
    ----------
    vehicle : Vehicle.
    knots : N >= 3.
    scheme : one of ``"implicit_euler"``, ``"trapezoidal"``.
    goal_orientation : whether the goal fixes the final orientation.
    monotonic_climb : whether ``z_{k+1} >= z_k`` is imposed.
    ipopt_options : overrides of :data:`DEFAULT_IPOPT_OPTIONS` (IPOPT option names, e.g.
        ``{"linear_solver": "spral"}``).
    verbose : IPOPT prints its iteration table (objective, inf_pr = constraint violation,
        inf_du) when True.
    expand : expand the MX graph to SX before solving (faster evaluation, slower build).

    Build once, then call :meth:`solve` for any maneuver with the same structure.
    """

    def __init__(self, vehicle, knots: int, scheme: str = "implicit_euler", *, goal_orientation: bool = True,
                 monotonic_climb: bool = False, ipopt_options: dict | None = None, verbose: bool = False,
                 expand: bool = True, symbolic=None):
        knots = check_integer(knots, "knots", 3)
        if scheme not in SCHEMES:
            raise ValueError(f"scheme must be one of {SCHEMES}, got {scheme!r}")
        t_build = time.perf_counter()
        self.vehicle = vehicle
        self.structure = _Structure(int(knots), scheme, bool(goal_orientation), bool(monotonic_climb))
        self.knots = n = int(knots)
        self.scheme = scheme
        self.verbose = bool(verbose)
        opts = dict(DEFAULT_IPOPT_OPTIONS)
        opts.update(ipopt_options or {})
        self.ipopt_options = opts
        sv = _symbolic(vehicle) if symbolic is None else symbolic
        self._sv = sv

        # scaling of the variables: z = scale * z_scaled
        xs = np.ones(_NX)
        xs[0:3] = _POS_SCALE
        us = np.array([max(abs(vehicle.limits.thrust[0]), abs(vehicle.limits.thrust[1])), 1.0, 1.0])
        as_ = np.ones(_NV)
        self._zscale = np.concatenate([xs, us, as_])
        self._hscale = 0.25
        self._rscale = np.abs(np.diag(vehicle.mass_matrix(vehicle.neutral_state()[:_NQ])))
        self._gscale_int = xs

        w = ca.MX.sym("w", 1 + _NZ * n)
        p = ca.MX.sym("p", 26)
        h = w[0] * self._hscale
        zmat = ca.reshape(w[1:], _NZ, n) * ca.DM(self._zscale)  # column k = [x_k; u_k; a_k], SI units
        xk, uk, ak = zmat[:_NX, :], zmat[_NX:_NX + _NU, :], zmat[_NX + _NU:, :]
        target, q_goal, current = p[0:3], p[3:7], p[7:10]
        w_pos, w_u, w_rate, w_dur, w_thr, w_ang = p[10], p[11:14], p[14:17], p[17], p[18:20], p[20:22]
        w_fin = p[22]
        scales = p[23:26]  # added-mass, damping, buoyancy factors (solve's ``params``)

        # dynamics at every knot (paper eq. maneqn), residuals scaled to accelerations
        id_map = sv.inverse_dynamics_scaled.map(n)
        res = id_map(xk[:_NQ, :], xk[_NQ:, :], ak, uk, ca.repmat(current, 1, n), ca.repmat(scales, 1, n))
        g_dyn = res / ca.DM(self._rscale)
        # integration on the manifold
        vel = ca.vertcat(xk[_NQ:, :], ak)  # (16, n) state derivatives in the chart
        if scheme == "implicit_euler":
            phi = vel[:, 1:]
        else:
            phi = 0.5 * (vel[:, :-1] + vel[:, 1:])
        int_map = sv.integrate.map(n - 1)
        x_next = int_map(xk[:, :-1], h * phi)
        g_int = (xk[:, 1:] - x_next) / ca.DM(self._gscale_int)
        g_parts = [ca.vec(g_dyn), ca.vec(g_int)]
        self._n_dyn, self._n_int = _NV * n, _NX * (n - 1)
        if goal_orientation:
            qf = xk[3:7, n - 1]
            # vector part of conj(q_goal) * q_f (quaternions x, y, z, w)
            gv, gw = -q_goal[0:3], q_goal[3]
            fv, fw = qf[0:3], qf[3]
            g_parts.append(gw * fv + fw * gv + ca.cross(gv, fv))
        if monotonic_climb:
            g_parts.append((xk[2, 1:] - xk[2, :-1]).T / _POS_SCALE)
        g = ca.vertcat(*g_parts)

        dp = xk[0:3, :] - ca.repmat(target, 1, n)
        du = uk[:, 1:] - uk[:, :-1]
        rates = xk[15:17, :]
        angles = xk[7:9, :]
        terms = [w_pos / n * ca.sumsqr(dp),
                 ca.sum1(ca.mtimes(ca.diag(w_u), uk * uk) @ ca.DM.ones(n, 1)) / n,
                 ca.sum1(ca.mtimes(ca.diag(w_rate), du * du) @ ca.DM.ones(n - 1, 1)) / (n - 1),
                 w_dur * ((n - 1) * h) ** 2,
                 ca.sum1(ca.mtimes(ca.diag(w_thr), rates * rates) @ ca.DM.ones(n, 1)) / n,
                 ca.sum1(ca.mtimes(ca.diag(w_ang), angles * angles) @ ca.DM.ones(n, 1)) / n,
                 w_fin * ca.sumsqr(dp[:, n - 1])]
        cost = terms[0] + terms[1] + terms[2] + terms[3] + terms[4] + terms[5] + terms[6]
        self._cost_terms = ca.Function("cost_terms", [w, p], terms)
        self.n_w, self.n_g = w.numel(), g.numel()
        nlp_opts = {"expand": bool(expand), "print_time": False, "error_on_fail": False,
                    "ipopt": {**opts, "print_level": 5 if verbose else 0, "sb": "yes"}}
        self._solver = ca.nlpsol("deepleng_planner", "ipopt", {"x": w, "p": p, "f": cost, "g": g}, nlp_opts)
        self.build_time = time.perf_counter() - t_build

    # ------------------------------------------------------------------ helpers
    def _pack(self, h: float, x: np.ndarray, u: np.ndarray, a: np.ndarray) -> np.ndarray:
        z = np.concatenate([x, u, a], axis=1) / self._zscale  # (n, 28)
        return np.concatenate([[h / self._hscale], z.reshape(-1)])

    def _unpack(self, w: np.ndarray):
        h = float(w[0]) * self._hscale
        z = np.asarray(w[1:]).reshape(self.knots, _NZ) * self._zscale
        return h, z[:, :_NX].copy(), z[:, _NX:_NX + _NU].copy(), z[:, _NX + _NU:].copy()

    def _bounds(self, man: Maneuver, limits, u_start, u_end):
        n = self.knots
        inf = np.inf
        lo = np.full((n, _NZ), -inf)
        hi = np.full((n, _NZ), inf)
        # thruster angles and rates (eqs. psi - phid), inputs (eq. ulimits)
        lo[:, 7:9], hi[:, 7:9] = limits.angle_lower, limits.angle_upper
        lo[:, 15:17], hi[:, 15:17] = -limits.rate, limits.rate
        lo[:, _NX:_NX + _NU], hi[:, _NX:_NX + _NU] = limits.u_lower, limits.u_upper
        if man.limits.thrust_schedule is not None:  # a fixed step (Maneuver checks): knot k at k h
            f_max = [thrust_limit_at(man.limits.thrust_schedule, k * man.h_min) for k in range(n)]
            for k, f in enumerate(f_max):
                if f is not None:
                    lo[k, _NX] = max(lo[k, _NX], -f)
                    hi[k, _NX] = min(hi[k, _NX], f)
        if man.box_lower is not None:
            lo[:, 0:3], hi[:, 0:3] = man.box_lower, man.box_upper
        # start state fixed
        lo[0, :_NX] = hi[0, :_NX] = man.x0
        if u_start is not None:
            lo[0, _NX:_NX + _NU] = hi[0, _NX:_NX + _NU] = u_start
        goal = man.goal
        last = n - 1
        for _, sl, val in goal.fixed_values():
            lo[last, sl] = hi[last, sl] = val
        if goal.height is not None:
            lo[last, 2] = hi[last, 2] = goal.height
        if goal.trim:
            if u_end is not None:
                lo[last, _NX:_NX + _NU] = hi[last, _NX:_NX + _NU] = u_end
            else:
                lo[last, _NX + _NU:] = hi[last, _NX + _NU:] = 0.0
        lbx = np.concatenate([[man.h_min / self._hscale], (lo / self._zscale).reshape(-1)])
        ubx = np.concatenate([[man.h_max / self._hscale], (hi / self._zscale).reshape(-1)])
        lbg = np.zeros(self.n_g)
        ubg = np.zeros(self.n_g)
        if self.structure.monotonic_climb:
            ubg[-(n - 1):] = inf
        return lbx, ubx, lbg, ubg

    def _initial_guess(self, man: Maneuver, u_start, u_end, limits):
        if man.initial_guess == "tail_first":
            return self._tail_first_guess(man, u_start, limits)
        n = self.knots
        s = np.linspace(0.0, 1.0, n)
        x0, goal = man.x0, man.goal
        duration = man.duration_guess if man.duration_guess is not None else 0.5 * (man.h_min + man.h_max) * (n - 1)
        h = float(np.clip(duration / (n - 1), man.h_min, man.h_max))
        x = np.tile(x0, (n, 1))
        p_end = goal.position if goal.position is not None else man.target
        if goal.height is not None:
            p_end = np.array([p_end[0], p_end[1], goal.height])
        # cubic Hermite path through the start and end positions with the start and end
        # world velocities as tangents (an arc for a turn, a line for rest-to-rest)
        tan0 = quat_to_matrix(x0[3:7]) @ x0[9:12] * duration
        tan1 = np.zeros(3)
        if goal.quaternion is not None and goal.linear_velocity is not None:
            tan1 = quat_to_matrix(goal.quaternion) @ goal.linear_velocity * duration
        h00, h10 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s
        h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
        x[:, 0:3] = (h00[:, None] * x0[0:3] + h10[:, None] * tan0 + h01[:, None] * p_end + h11[:, None] * tan1)
        if goal.quaternion is not None:
            x[:, 3:7] = slerp(x0[3:7], goal.quaternion, s)
        for name, sl, val in goal.fixed_values():
            if name != "position":  # the position follows the Hermite curve above
                x[:, sl] = (1 - s)[:, None] * x0[sl] + s[:, None] * val
        ua = np.zeros(3) if u_start is None else u_start
        ub = ua if u_end is None else u_end
        u = (1 - s)[:, None] * ua + s[:, None] * ub
        # Thrust multiplies the thruster angles in the dynamics: with f = 0 the linearized
        # attitude and heave/sway rows lose their input and the constraint Jacobian turns
        # rank deficient (rest-to-rest guesses).  Keep the interior thrust at >= 30 % of max.
        f_lift = max(0.0, 0.3 * limits.thrust[1] - float(np.max(np.abs(u[:, 0]))))
        u[:, 0] += 4.0 * s * (1.0 - s) * f_lift
        u = np.clip(u, limits.u_lower, limits.u_upper)
        a = np.zeros((n, _NV))
        return h, x, u, a

    def _tail_first_guess(self, man: Maneuver, u_start, limits):
        """A stern-first climb: the hull pitches nose-down to 45 deg over the first half while
        it moves backwards (against its start heading) to the box's edge and up to the goal
        height on a smoothstep path, reverse thrust at 80 % of its limit with the thruster
        tilted to 80 % of its upper pitch angle (stern force up); body velocities and the
        pitch rate consistent with the path, accelerations from the numeric dynamics.  From
        rest this is the only way up without sinking first (see
        :func:`deepleng_ctrl.planning.maneuvers.steep_elevation`)."""
        n, x0, goal = self.knots, man.x0, man.goal
        duration = man.duration_guess if man.duration_guess is not None else 0.5 * (man.h_min + man.h_max) * (n - 1)
        h = float(np.clip(duration / (n - 1), man.h_min, man.h_max))
        t = h * np.arange(n)
        s = np.linspace(0.0, 1.0, n)
        smooth = s * s * (3.0 - 2.0 * s)
        p0 = x0[0:3]
        z_end = goal.position[2] if goal.position is not None else (
            goal.height if goal.height is not None else man.target[2])
        climb = float(z_end - p0[2])
        heading = quat_to_matrix(x0[3:7])[:, 0].copy()
        heading[2] = 0.0
        nrm = float(np.linalg.norm(heading))
        heading = heading / nrm if nrm > 1e-6 else np.array([1.0, 0.0, 0.0])
        travel = abs(climb)  # 45 deg without a box
        if man.box_lower is not None:
            for i in range(2):
                if abs(heading[i]) > 1e-9:
                    edge = man.box_lower[i] if heading[i] > 0 else man.box_upper[i]
                    if np.isfinite(edge):
                        travel = min(travel, abs((p0[i] - edge) / heading[i]))
        x = np.tile(x0, (n, 1))
        x[:, 0:3] = p0 + smooth[:, None] * (-travel * heading + np.array([0.0, 0.0, climb]))
        ramp = np.clip(2.0 * s, 0.0, 1.0)
        pitch = math.radians(45.0) * ramp * ramp * (3.0 - 2.0 * ramp)  # body-y rotation: nose down
        for k in range(n):
            x[k, 3:7] = quat_multiply(x0[3:7], rpy_to_quat(0.0, pitch[k], 0.0))
        p_dot = np.gradient(x[:, 0:3], t, axis=0)
        for k in range(n):
            x[k, 9:12] = quat_to_matrix(x[k, 3:7]).T @ p_dot[k]
        x[:, 12:15] = 0.0
        x[:, 13] = np.gradient(pitch, t)
        start = np.clip(4.0 * s, 0.0, 1.0)
        x[:, 7] = 0.0
        x[:, 8] = 0.8 * limits.angle_upper[1] * start
        x[:, 15] = 0.0
        x[:, 16] = np.gradient(x[:, 8], t)
        x[0] = x0
        u = np.zeros((n, _NU))
        u[:, 0] = 0.8 * limits.thrust[0] * start
        if u_start is not None:
            u[0] = u_start
        u = np.clip(u, limits.u_lower, limits.u_upper)
        a = np.array([self.vehicle.acceleration(xk[:_NQ], xk[_NQ:], uk, man.current) for xk, uk in zip(x, u)])
        return h, x, u, a

    def _warm_guess(self, man: Maneuver, traj: Trajectory, vehicle=None):
        vehicle = self.vehicle if vehicle is None else vehicle
        n = self.knots
        times = np.linspace(traj.t0, traj.tf, n)
        x, u = traj.sample(times)
        h = float(np.clip((traj.tf - traj.t0) / (n - 1), man.h_min, man.h_max))
        acc = traj.extra.get("acceleration")
        if acc is not None and np.shape(acc) == (n, _NV) and np.allclose(times, traj.t):
            a = np.asarray(acc, dtype=float)
        else:
            a = np.array([vehicle.acceleration(xk[:_NQ], xk[_NQ:], uk, man.current) for xk, uk in zip(x, u)])
        return h, x, u, a

    # ------------------------------------------------------------------ solve
    def solve(self, maneuver, *, warm_start: Trajectory | None = None, validate_result: bool = True,
              replay_dt: float = 1e-3, raise_on_failure: bool = True, initial_input=None,
              params: dict | None = None) -> Trajectory:
        """Solve the NLP for ``maneuver`` and return the planned :class:`Trajectory`.

        Parameters
        ----------
        maneuver : Maneuver (or a built-in name / TOML path); its constraint structure must
            match this planner's (ValueError otherwise); it is solved on this planner's knots
            and scheme, which replace its own (also in ``metadata["maneuver_spec"]``).
        warm_start : an earlier Trajectory used as the initial point (resampled to the knots).
        validate_result : run :func:`validate` and store its dict in the metadata.
        replay_dt : RK4 step of the open-loop replay in the validation [s].
        raise_on_failure : when IPOPT does not succeed, raise :class:`PlanningError` (True,
            the default) or return IPOPT's last iterate (False) with ``metadata["success"]``
            False, its ``solver_status``, ``iterations``, ``constraint_violation`` (max,
            scaled units: judge with it whether the point is usable) and ``message``; its
            quaternions are normalized (the raw error is in ``quat_norm_error_raw``).  For
            studies that need the best point of a solve that may not converge (the
            reachability oracle); a plan for tracking should keep the default.
        initial_input : (3,) input fixed at the first knot (replaces the start trim's input);
            a re-plan that starts where a controller is (its commanded input) hands over
            without a jump (:mod:`deepleng_ctrl.control.adaptive`).  None: free, or the start
            trim's input if the maneuver starts in a trim.
        params : plan for ``vehicle.modified(**params)`` without building another NLP:
            ``added_mass_scale``, ``damping_scale``, ``buoyancy_scale`` (positive factors, NLP
            parameters; :meth:`~deepleng_ctrl.model.symbolic.SymbolicVehicle` ``inverse_dynamics_scaled``).
            The trims, the warm start's accelerations and the validation use that vehicle too;
            recorded in ``metadata["params"]``.  None: the planner's vehicle.

        Raises
        ------
        PlanningError when IPOPT does not converge (unless ``raise_on_failure=False``);
        ValueError for an inconsistent maneuver.
        """
        man = load_maneuver(maneuver)
        st = self.structure
        if (man.goal.quaternion is not None) != st.goal_orientation or man.monotonic_climb != st.monotonic_climb:
            raise ValueError(f"maneuver {man.name!r} does not have this planner's constraint structure {st}")
        if (man.knots, man.scheme) != (self.knots, self.scheme):
            man = man.replace(knots=self.knots, scheme=self.scheme)  # what is solved, and recorded
        scales, params = _check_params(params)
        vehicle = self.vehicle if not params else self.vehicle.modified(**params)
        limits = man.limits.resolve(vehicle.limits)
        _check_joint_values(man.goal.thruster, man.goal.thruster_rates, limits, f"maneuver {man.name!r}: the goal's")
        u_start, u_end = _trim_inputs(vehicle, man, limits)
        if initial_input is not None:
            u_start = np.asarray(initial_input, dtype=float)
            if u_start.shape != (_NU,) or not np.all(np.isfinite(u_start)):
                raise ValueError(f"initial_input must be {_NU} finite numbers, got {initial_input!r}")
            _check_input(u_start, limits, f"maneuver {man.name!r}: initial_input")
        goal = man.goal
        lbx, ubx, lbg, ubg = self._bounds(man, limits, u_start, u_end)
        if warm_start is not None:
            if not isinstance(warm_start, Trajectory):
                raise ValueError(f"warm_start must be a Trajectory, got {type(warm_start).__name__}")
            guess = self._warm_guess(man, warm_start, vehicle)
        else:
            guess = self._initial_guess(man, u_start, u_end, limits)
        w0 = np.clip(self._pack(*guess), lbx, ubx)
        q_goal = goal.quaternion if goal.quaternion is not None else np.array([0.0, 0.0, 0.0, 1.0])
        wt = man.weights
        p = np.concatenate([man.target, q_goal, man.current, [wt.position], wt.input, wt.input_rate, [wt.duration],
                            wt.thruster_rate, wt.thruster_angle, [wt.final_position], scales])

        t0 = time.perf_counter()
        sol = self._solver(x0=w0, p=p, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        solve_time = time.perf_counter() - t0
        stats = self._solver.stats()
        w_opt = np.asarray(sol["x"]).ravel()
        g_opt = np.asarray(sol["g"]).ravel()
        viol = _violation(w_opt, g_opt, lbx, ubx, lbg, ubg)
        status = str(stats.get("return_status", "unknown"))
        iters = int(stats.get("iter_count", -1))
        success = bool(stats.get("success", False))
        message = None
        if not success:
            message = (f"planning {man.name!r} failed: IPOPT status {status} after {iters} iterations "
                       f"(max scaled constraint violation {viol:.3g}, {solve_time:.2f} s)")
            if raise_on_failure:
                raise PlanningError(message, status=status, stats=_plain_stats(stats), iterations=iters,
                                    constraint_violation=viol)

        h, x, u, a = self._unpack(w_opt)
        qn = np.linalg.norm(x[:, 3:7], axis=1)
        quat_err = float(np.max(np.abs(qn - 1.0)))
        # an unconverged iterate may be off the unit sphere by more than Trajectory accepts
        x[:, 3:7] /= np.where(qn > 0.0, qn, 1.0)[:, None]
        terms = [float(t) for t in self._cost_terms(w_opt, p)]
        meta = {
            "kind": "plan",
            "maneuver": man.name,
            "maneuver_spec": man.to_dict(),
            "solver_status": status,
            "success": success,
            "iterations": iters,
            "solve_time": solve_time,
            "build_time": self.build_time,
            "cost": float(sol["f"]),
            "cost_terms": dict(zip(_COST_TERMS, terms)),
            "constraint_violation": viol,
            "scheme": self.scheme,
            "knots": self.knots,
            "h": h,
            "duration": h * (self.knots - 1),
            "limits": limits.to_dict(),
            "current": man.current.tolist(),
            "params": dict(params),
            "vehicle_sha256": vehicle.urdf_sha256,
            "vehicle_source": vehicle.source,
            "linear_solver": self.ipopt_options.get("linear_solver"),
            "warm_start": warm_start is not None,
            "quat_norm_error_raw": quat_err,
        }
        if message is not None:
            meta["message"] = message
        traj = Trajectory(h * np.arange(self.knots), x, u, metadata=meta, extra={"acceleration": a})
        if validate_result:
            report = validate(vehicle, traj, limits, scheme=self.scheme, current=man.current, maneuver=man,
                              replay_dt=replay_dt)
            report["quat_norm_error_raw"] = quat_err
            traj.metadata["validation"] = report
        return traj


def _check_params(params) -> tuple[np.ndarray, dict]:
    """The NLP's scale parameters (3,) and the plain dict of ``Planner.solve``'s ``params``."""
    params = dict(params or {})
    unknown = sorted(set(params) - set(HYDRO_FACTORS))
    if unknown:
        raise ValueError(f"params may set {HYDRO_FACTORS}; {unknown} would need another NLP (build a Planner "
                         f"for that vehicle)")
    out = {}
    for name in HYDRO_FACTORS:
        if name in params:
            val = float(params[name])
            if not (math.isfinite(val) and val > 0.0):
                raise ValueError(f"params[{name!r}] must be a positive factor, got {params[name]!r}")
            out[name] = val
    return np.array([out.get(name, 1.0) for name in HYDRO_FACTORS]), out


def _trim_inputs(vehicle, man, limits) -> tuple:
    """The trim inputs (3,) that a trimmed start and a fully fixed trimmed goal impose (None
    where the maneuver leaves them free); ValueError if such a state is not a trim or its
    trim input lies outside the limits."""
    u_start = u_end = None
    if man.start_trim:
        u_start, resid = trim_input(vehicle, man.x0, man.current)
        if resid > 1e-7:
            raise ValueError(f"maneuver {man.name!r}: the start state is not a trim (residual acceleration "
                             f"{resid:.3g}); give a trim start or set start trim = false")
        _check_input(u_start, limits, f"maneuver {man.name!r}: the start trim input")
    goal = man.goal
    if goal.trim and goal.tangent_mask()[3:].all():
        xf = np.zeros(_NX)  # the position, if free, at the origin (the trim does not depend on it)
        xf[3:7] = goal.quaternion
        for _, sl, val in goal.fixed_values():
            xf[sl] = val
        u_end, resid = trim_input(vehicle, xf, man.current)
        if resid > 1e-7:
            raise ValueError(f"maneuver {man.name!r}: the goal state is not a trim (residual acceleration "
                             f"{resid:.3g}); free part of the goal or set goal trim = false")
        _check_input(u_end, limits, f"maneuver {man.name!r}: the goal trim input")
    return u_start, u_end


def _violation(w, g, lbx, ubx, lbg, ubg) -> float:
    """The largest violation of the NLP's bounds at ``w`` with constraint values ``g`` (scaled units)."""
    return float(max(np.max(np.maximum(lbg - g, 0.0), initial=0.0), np.max(np.maximum(g - ubg, 0.0), initial=0.0),
                     np.max(np.maximum(lbx - w, 0.0), initial=0.0), np.max(np.maximum(w - ubx, 0.0), initial=0.0)))


def _check_joint_values(angles, rates, limits, what: str) -> None:
    """Fixed thruster ``angles`` (2,) [rad] and ``rates`` (2,) [rad/s] (either None) must lie
    within ``limits`` (1e-9 slack): the NLP fixes them at a knot, and a fixed value outside its
    limit would override the limit there instead of being refused (ValueError naming it)."""
    if angles is not None:
        a = np.asarray(angles, dtype=float)
        if np.any(a < limits.angle_lower - 1e-9) or np.any(a > limits.angle_upper + 1e-9):
            raise ValueError(f"{what} thruster angles {np.round(a, 4)} rad lie outside the angle limits "
                             f"[{limits.angle_lower}, {limits.angle_upper}]")
    if rates is not None:
        r = np.asarray(rates, dtype=float)
        if np.any(np.abs(r) > np.asarray(limits.rate) + 1e-9):
            raise ValueError(f"{what} thruster rates {np.round(r, 4)} rad/s exceed the rate limits {limits.rate}")


def _check_input(u, limits, what: str) -> None:
    if np.any(u < limits.u_lower - 1e-9) or np.any(u > limits.u_upper + 1e-9):
        raise ValueError(f"{what} {np.round(u, 4)} lies outside the input bounds "
                         f"[{limits.u_lower}, {limits.u_upper}]")


def _plain_stats(stats: dict) -> dict:
    out = {}
    for k, v in stats.items():
        if isinstance(v, (str, int, float, bool)):
            out[k] = v
    return out


# ---------------------------------------------------------------------------- plan()
# Planners built by plan(), most recently used last.  Bounded: each one holds its vehicle
# and an nlpsol (a few MB), and studies that plan with many modified vehicles would
# otherwise keep all of them alive.
_PLANNERS: OrderedDict = OrderedDict()
_MAX_PLANNERS = 16


def _planner_for(vehicle, man: Maneuver, knots: int, scheme: str, ipopt_options, verbose: bool) -> Planner:
    key = (id(vehicle), knots, scheme, man.goal.quaternion is not None, man.monotonic_climb,
           tuple(sorted((ipopt_options or {}).items())), bool(verbose))
    planner = _PLANNERS.get(key)
    if planner is not None and planner.vehicle is vehicle:
        _PLANNERS.move_to_end(key)
        return planner
    # the symbolic mirror of this vehicle, if an earlier planner built it
    sym = next((pl._sv for pl in _PLANNERS.values() if pl.vehicle is vehicle), None)
    planner = Planner(vehicle, knots, scheme, goal_orientation=key[3], monotonic_climb=key[4],
                      ipopt_options=ipopt_options, verbose=verbose, symbolic=sym)
    _PLANNERS[key] = planner
    while len(_PLANNERS) > _MAX_PLANNERS:
        _PLANNERS.popitem(last=False)
    return planner


def plan(vehicle, maneuver, *, knots: int | None = None, scheme: str | None = None,
         warm_start: Trajectory | None = None, verbose: bool = False, ipopt_options: dict | None = None,
         validate_result: bool = True, replay_dt: float = 1e-3, raise_on_failure: bool = True) -> Trajectory:
    """Plan a trajectory for ``maneuver`` (a :class:`Maneuver`, a built-in name or a TOML path).

    Parameters
    ----------
    vehicle : Vehicle (its symbolic mirror is built once and cached with the NLP).
    maneuver : Maneuver, name or path.
    knots, scheme : override the maneuver's.
    warm_start : an earlier Trajectory as the initial point.
    verbose : print IPOPT's iteration table.
    ipopt_options : IPOPT options overriding :data:`DEFAULT_IPOPT_OPTIONS`.
    validate_result, replay_dt, raise_on_failure : see :meth:`Planner.solve`.

    Returns
    -------
    Trajectory with ``t`` (N,), ``x`` (N, 17), ``u`` (N, 3), ``extra["acceleration"]``
    (N, 8) and metadata (maneuver, solver status, iterations, solve time, cost, scheme,
    knots, vehicle hash, validation).

    Raises
    ------
    PlanningError on solver failure or infeasibility (with ``.status``; unless
    ``raise_on_failure=False``); ValueError for a bad maneuver or options, or a start or goal
    whose fixed thruster angles or rates lie outside the limits.
    """
    man = load_maneuver(maneuver)
    if knots is not None or scheme is not None:
        man = man.replace(knots=man.knots if knots is None else knots, scheme=man.scheme if scheme is None else scheme)
    # a user's plan must start within the limits (the re-plans from a tracker's state call
    # Planner.solve after putting their start inside the limits: docs/control.md "Physical starts")
    _check_joint_values(man.x0[7:9], man.x0[15:17], man.limits.resolve(vehicle.limits),
                        f"maneuver {man.name!r}: the start's")
    planner = _planner_for(vehicle, man, man.knots, man.scheme, ipopt_options, verbose)
    return planner.solve(man, warm_start=warm_start, validate_result=validate_result, replay_dt=replay_dt,
                         raise_on_failure=raise_on_failure)


# ---------------------------------------------------------------------------- validation
def _rk4_replay(vehicle, traj: Trajectory, dt: float, current):
    steps = max(1, int(math.ceil(traj.duration / dt)))
    dt = traj.duration / steps
    x = traj.x[0].copy()
    t = traj.t0
    pos_err = 0.0
    for i in range(steps):
        u0, um, u1 = traj.input(t), traj.input(t + 0.5 * dt), traj.input(t + dt)
        k1 = vehicle.dynamics(x, u0, current)
        k2 = vehicle.dynamics(vehicle.integrate(x, 0.5 * dt * k1), um, current)
        k3 = vehicle.dynamics(vehicle.integrate(x, 0.5 * dt * k2), um, current)
        k4 = vehicle.dynamics(vehicle.integrate(x, dt * k3), u1, current)
        x = vehicle.integrate(x, dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4))
        t = traj.t0 + (i + 1) * dt
        if not np.all(np.isfinite(x)):
            break
        if i % 10 == 9 or i == steps - 1:
            pos_err = max(pos_err, float(np.linalg.norm(x[:3] - traj.state(t)[:3])))
    return x, pos_err


def _rotation_angle(qa, qb) -> float:
    rel = quat_multiply(np.array([-qa[0], -qa[1], -qa[2], qa[3]]), qb)
    return float(2.0 * math.atan2(np.linalg.norm(rel[:3]), abs(rel[3])))


def validate(vehicle, traj: Trajectory, limits=None, *, scheme: str | None = None, current=None,
             maneuver: Maneuver | None = None, replay_dt: float | None = 1e-3, tol: float = 1e-6) -> dict:
    """Check a planned trajectory with the NUMERIC vehicle model.

    Parameters
    ----------
    vehicle : Vehicle (numeric dynamics: ``Vehicle.dynamics`` / ``integrate`` / ``difference``).
    traj : planned Trajectory (uniform time step).
    limits : VehicleLimits to check (default: ``traj.metadata["limits"]`` or the vehicle's).
    scheme : transcription scheme (default ``traj.metadata["scheme"]``).
    current : (3,) world-frame current [m/s] (default ``traj.metadata["current"]`` or none).
    maneuver : optional Maneuver: also checks its box, start and goal.
    replay_dt : RK4 step [s] of the open-loop replay of the planned inputs (interpolated as
        ``Trajectory.input``); None skips the replay.
    tol : threshold for ``ok``: defects and bound violations at most ``tol`` (SI units).

    Returns
    -------
    dict with ``defect_max`` (inf-norm of ``difference(x_{k+1}, integrate(x_k, h phi_k))``
    over the intervals, tangent units m, rad, m/s, rad/s), ``defect_position_max``,
    ``defect_rotation_max``, ``defect_velocity_max``, ``bound_violation`` (per bound, <= 0
    means satisfied, SI units), ``quat_norm_error``, ``step_nonuniformity``, goal errors,
    replay drift (``replay_final_position_error`` [m], ``replay_final_attitude_error``
    [rad], ``replay_max_position_error`` [m]) and ``ok``.
    """
    meta = traj.metadata
    scheme = scheme or meta.get("scheme", "implicit_euler")
    if scheme not in SCHEMES:
        raise ValueError(f"scheme must be one of {SCHEMES}, got {scheme!r}")
    if limits is None:
        if "limits" in meta:
            limits = VehicleLimits.from_dict(meta["limits"], "trajectory metadata 'limits'")
        else:
            limits = vehicle.limits
    if current is None:
        current = meta.get("current")
    current = None if current is None else np.asarray(current, dtype=float)
    x, u, t = traj.x, traj.u, traj.t
    n = traj.n
    steps = np.diff(t)
    h = float(np.mean(steps))
    f = np.array([vehicle.dynamics(x[k], u[k], current) for k in range(n)])
    defects = np.empty((n - 1, _NDX))
    for k in range(n - 1):
        phi = f[k + 1] if scheme == "implicit_euler" else 0.5 * (f[k] + f[k + 1])
        defects[k] = vehicle.difference(x[k + 1], vehicle.integrate(x[k], steps[k] * phi))
    absd = np.abs(defects)
    viol = {
        "thrust": float(max(np.max(limits.thrust[0] - u[:, 0]), np.max(u[:, 0] - limits.thrust[1]))),
        "torque": float(np.max(np.abs(u[:, 1:3]) - limits.torque)),
        "thruster_angle": float(max(np.max(limits.angle_lower - x[:, 7:9]), np.max(x[:, 7:9] - limits.angle_upper))),
        "thruster_rate": float(np.max(np.abs(x[:, 15:17]) - limits.rate)),
    }
    report = {
        "scheme": scheme,
        "knots": n,
        "h": h,
        "defect_max": float(absd.max()),
        "defect_position_max": float(absd[:, 0:3].max()),
        "defect_rotation_max": float(absd[:, 3:6].max()),
        "defect_velocity_max": float(absd[:, 8:].max()),
        "worst_defect_interval": int(np.argmax(absd.max(axis=1))),
        "quat_norm_error": float(np.max(np.abs(np.linalg.norm(x[:, 3:7], axis=1) - 1.0))),
        "step_nonuniformity": float(np.max(np.abs(steps - h))),
    }
    if maneuver is not None:
        if maneuver.box_lower is not None:
            viol["box"] = float(max(np.max(maneuver.box_lower - x[:, 0:3]), np.max(x[:, 0:3] - maneuver.box_upper)))
        if maneuver.monotonic_climb:
            viol["monotonic_climb"] = float(np.max(-np.diff(x[:, 2]), initial=0.0))
        viol["time_step"] = float(max(maneuver.h_min - h, h - maneuver.h_max))
        report["start_error"] = float(np.max(np.abs(vehicle.difference(maneuver.x0, x[0]))))
        g = maneuver.goal
        goal_err = {}
        if g.position is not None:
            goal_err["position"] = float(np.linalg.norm(x[-1, 0:3] - g.position))
        if g.height is not None:
            goal_err["height"] = float(abs(x[-1, 2] - g.height))
        if g.quaternion is not None:
            goal_err["orientation"] = _rotation_angle(g.quaternion, x[-1, 3:7])
        for name, sl, val in g.fixed_values():
            if name != "position":  # its error is the distance, above
                goal_err[name] = float(np.max(np.abs(x[-1, sl] - val)))
        if g.trim:
            goal_err["final_acceleration"] = float(np.max(np.abs(f[-1, _NV:])))
        report["goal_error"] = goal_err
    report["bound_violation"] = viol
    ok = report["defect_max"] <= tol and all(v <= tol for v in viol.values())
    if maneuver is not None:
        ok = ok and report["start_error"] <= tol and all(v <= 1e-5 for v in report["goal_error"].values())
    if replay_dt is not None:
        xr, max_pos = _rk4_replay(vehicle, traj, float(replay_dt), current)
        report["replay_dt"] = float(replay_dt)
        if np.all(np.isfinite(xr)):
            report["replay_final_position_error"] = float(np.linalg.norm(xr[:3] - x[-1, :3]))
            report["replay_final_attitude_error"] = _rotation_angle(x[-1, 3:7], xr[3:7] / np.linalg.norm(xr[3:7]))
        else:
            report["replay_final_position_error"] = float("inf")
            report["replay_final_attitude_error"] = float("inf")
        report["replay_max_position_error"] = max_pos
    report["ok"] = bool(ok)
    return report


def validation_summary(report: dict) -> str:
    """A few human-readable lines from a :func:`validate` report."""
    lines = [f"validation ({report['scheme']}, {report['knots']} knots, h = {report['h']:.4f} s): "
             f"{'OK' if report['ok'] else 'NOT OK'}",
             f"  defects (numeric Vehicle): max {report['defect_max']:.2e} (position {report['defect_position_max']:.2e}"
             f" m, rotation {report['defect_rotation_max']:.2e} rad, velocity {report['defect_velocity_max']:.2e})",
             f"  quaternion norm error {report.get('quat_norm_error_raw', report['quat_norm_error']):.1e}"
             + (" (solver output, before normalization)" if "quat_norm_error_raw" in report else "")]
    viol = report["bound_violation"]
    worst = max(viol, key=viol.get)
    lines.append(f"  bounds: worst margin {worst} {viol[worst]:+.2e} (<= 0 holds) over "
                 f"{', '.join(sorted(viol))}")
    if "goal_error" in report:
        ge = ", ".join(f"{k} {v:.1e}" for k, v in report["goal_error"].items())
        lines.append(f"  goal errors: {ge}")
    if "replay_final_position_error" in report:
        lines.append(f"  open-loop RK4 replay (dt {report['replay_dt']:.0e} s): final drift "
                     f"{report['replay_final_position_error']:.3f} m, "
                     f"{math.degrees(report['replay_final_attitude_error']):.2f} deg attitude; max position error "
                     f"{report['replay_max_position_error']:.3f} m")
    return "\n".join(lines)
