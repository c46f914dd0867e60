"""Reachability oracle: could ANY admissible input have brought the true plant to the goal in time?

A Monte-Carlo run of ``deepleng compare`` misses when the vehicle ends more than the goal
tolerance (0.5 m) away from the reference at the end of the run (the reference's end time
rounded up to the control period: at most 50 ms later, a few cm along the final motion;
the oracle takes the reference's final position at its end time).
That can be the controller's fault (it knows neither the mismatch nor the current) or
physics: with +30 % drag and a 0.1 m/s current against the motion the thruster may simply
not have the authority.  This module separates the two: it re-plans the maneuver on the
*true* plant of that run with perfect knowledge and asks for the smallest final position
error any input sequence within the actuator limits achieves.

What is solved: the planner's own transcription (:class:`deepleng_ctrl.planning.planner.Planner`:
inverse-dynamics residuals of the seed paper's eq. maneqn at every knot, implicit-Euler /
trapezoidal integration on the SE(3) chart, its scaling and IPOPT settings) on the true
plant, with a maneuver built here (``_Oracle.maneuver``)::

    min   |p_{N-1} - p_goal|^2 / E^2  +  rho * R(u, psi_dot, phi_dot)
    s.t.  ID(q_k, v_k, a_k, u_k, v_c) = 0              every knot (true plant, true current)
          x_{k+1} = integrate(x_k, h phi_k)             every interval, h = T / (N - 1) FIXED
          f, tau_psi, tau_phi within the plant's input limits      (paper eq. ulimits)
          psi, phi within the angle stops, |psi_dot|, |phi_dot| <= rate  (eqs. psi - phid)
          x_0 = the run's start state

with ``T`` the reference's duration (``h_min = h_max = h``), ``E = 0.1 m`` and ``R`` the
planner's default input, input-rate and thruster-rate regularization
(:class:`deepleng_ctrl.planning.maneuvers.Weights`), weighted by ``rho = 1e-3`` so that it only
selects among near-optimal plans (it biases the final error by well under a millimetre) and
keeps IPOPT off the flat valleys of bang-bang inputs.  As planner weights:
``Weights(position=0, final_position=1 / E^2, duration=0, input, input_rate,
thruster_rate = rho * defaults, thruster_angle=0)`` (the planner's knot-averaged position
cost rewards hurrying towards the target, not ending at it, so it is off).  The final
attitude, velocity and thruster state are free (``Goal(trim=False)``), and so are the start
input (``start_trim=False``) and the final acceleration (the run starts from the
reference's state, which is not a trim of the mismatched plant in a current).  No box and
no monotonic-climb constraint: the closed-loop success criterion does not impose them
either, so the oracle asks only what the *physics* allows.  Solves use
``Planner.solve(..., raise_on_failure=False)``: an IPOPT failure returns its last iterate
and status instead of raising.  A scenario's thrust-limit schedule (``thruster_degraded``) is
a per-knot bound (``ManeuverLimits.thrust_schedule``): knot ``k`` at ``t_k = k h`` gets the
limit in force then (with the trapezoid, the one interval that straddles a change averages
the inputs of its two knots), and the closed-loop check flies the plan under the schedule
in the simulator.

The hard-goal check (:func:`best_achievable` with ``hard_goal=True``) is the same planner
with the final position fixed to the goal, everything else free, the same plant, limits
and fixed time step, warm-started from the best soft plan; IPOPT's status is reported
(``Solve_Succeeded`` proves reachability; ``Infeasible_Problem_Detected`` is IPOPT's local
certificate that it is not).

IPOPT finds a *local* optimum: "reachable" is constructive (a validated plan), "unreachable"
means only that the best plan found from the starts tried misses (``docs/studies.md``).

Also reported: limit usage, the smallest thrust limit and the largest current that still
reach (bisection), a closed-loop check (a TVLQR that knows the true model flies the plan in
:func:`deepleng_ctrl.sim.simulate`), and :func:`knowledge_ablation` (which knowledge closes
the gap).  Details and findings: ``docs/studies.md``.
"""

from __future__ import annotations

import math
import time

import numpy as np

from ..checks import check_integer, check_positive
from .compare import reference_plant_limits, text_table, vehicle_with_limits
from ..planning.maneuvers import SCHEMES, Goal, Maneuver, ManeuverLimits, Weights, thrust_limit_at
from ..sim import SCENARIOS, Scenario, get_scenario
from ..trajectory import Trajectory

__all__ = [
    "DEFAULT_TOLERANCE",
    "ERROR_SCALE",
    "KNOWLEDGE",
    "REGULARIZATION",
    "RESULTS_FORMAT",
    "ablation_text",
    "best_achievable",
    "format_table",
    "knowledge_ablation",
    "plant_for",
    "reachable_from",
    "recorded_scenario",
    "run_key",
    "select_runs",
    "summarize_reachability",
]

DEFAULT_TOLERANCE = 0.5  # [m], the comparison's goal tolerance
ERROR_SCALE = 0.1  # E [m]: the final error enters the cost as (|e| / E)^2
REGULARIZATION = 1e-3  # rho: weight of the planner's default regularization
_ON_LIMIT = 0.01  # a knot is "on a limit" within 1 % of the limit's range
_FEASIBLE_VIOLATION = 1e-6  # a solve IPOPT did not accept still counts below this constraint violation


def _feasible(r: dict) -> bool:
    """Whether a solve's point counts (:meth:`_Oracle.solve`'s dict): IPOPT accepted it, or
    it is (nearly) feasible anyway (e.g. stopped at the iteration cap)."""
    return r["success"] or r["constraint_violation"] <= _FEASIBLE_VIOLATION



# ---------------------------------------------------------------------------- the plant
def _check_inputs(vehicle, reference, scenario, seed):
    from ..model.vehicle import Vehicle

    if not isinstance(vehicle, Vehicle):
        raise ValueError(f"vehicle must be a deepleng_ctrl Vehicle, got {type(vehicle).__name__}")
    if not isinstance(reference, Trajectory):
        raise ValueError(f"reference must be a Trajectory, got {type(reference).__name__}")
    if isinstance(scenario, str):
        scenario = get_scenario(scenario)  # ValueError naming the unknown scenario
    elif not isinstance(scenario, Scenario):
        raise ValueError(f"scenario must be a Scenario or a scenario name, got {type(scenario).__name__}")
    check_integer(seed, "seed", 0)
    sha = reference.metadata.get("vehicle_sha256")
    if sha is not None and sha != vehicle.urdf_sha256:
        raise ValueError(f"the reference was planned for another vehicle (vehicle_sha256 {str(sha)[:12]}... != "
                         f"this vehicle's {vehicle.urdf_sha256[:12]}...)")
    if reference.n < 3 or reference.duration <= 0.0:
        raise ValueError(f"reference needs >= 3 knots and a positive duration, got {reference.n} knots, "
                         f"{reference.duration} s")
    return scenario, int(seed)


def plant_for(vehicle, reference: Trajectory, scenario, seed: int, *, limits=None):
    """The true plant of one simulated run, built as :func:`deepleng_ctrl.sim.simulate` does.

    Parameters
    ----------
    vehicle : nominal Vehicle.  reference : the run's reference Trajectory.
    scenario : Scenario or name (:data:`deepleng_ctrl.sim.SCENARIOS`).  seed : run seed.
    limits : VehicleLimits replacing the reference's plant limits (e.g. a hypothetical
        weaker thruster), or None.

    Returns
    -------
    dict with ``plant`` (Vehicle: ``Scenario.plant`` of the realization, with the full
    plant limits), ``realization`` (``Scenario.realize(seed)``), ``current`` (3,) world
    [m/s] (the constant part), ``x0`` (17,) the run's start state, ``limits``
    (VehicleLimits), ``limits_source``, ``ignored`` (list of disturbances the oracle does
    not model: the OU current, estimate noise, the navigation sensors' estimate errors: it
    plans on the exact state), ``scenario`` (Scenario), ``base`` (the
    vehicle with the plant limits, before the scenario's parameter changes).
    """
    from ..model.vehicle import VehicleLimits

    scenario, seed = _check_inputs(vehicle, reference, scenario, seed)
    if limits is None:
        limits, source = reference_plant_limits(vehicle, reference)
    elif isinstance(limits, VehicleLimits):
        source = "argument"
    else:
        raise ValueError(f"limits must be VehicleLimits or None, got {type(limits).__name__}")
    ignored = []
    base = vehicle_with_limits(vehicle, limits)
    real = scenario.realize(seed)
    plant = scenario.plant(base, real)
    x0 = scenario.initial_state(plant, reference.state(reference.t0), real)
    if scenario.current_ou_sigma > 0.0:
        ignored.append("slowly varying (OU) current")
    if scenario.noise_std is not None:
        ignored.append("state-estimate noise")
    if scenario.sensors == "navigation":
        ignored.append("navigation sensors and their filter's estimate error")
    return {"plant": plant, "realization": real, "current": np.asarray(real["current"], dtype=float),
            "x0": x0, "limits": plant.limits, "limits_source": source, "ignored": ignored,
            "scenario": scenario, "base": base, "thrust_schedule": scenario.thrust_limit_schedule}


# ---------------------------------------------------------------------------- the problem
def _oracle_weights(regularization: float) -> Weights:
    """The oracle's cost as planner weights: ``|p_{N-1} - goal|^2 / E^2`` (``final_position``)
    plus ``rho`` times the planner's default input, input-rate and thruster-rate weights."""
    d = Weights()
    return Weights(position=0.0, final_position=1.0 / ERROR_SCALE ** 2, duration=0.0,
                   input=regularization * d.input, input_rate=regularization * d.input_rate,
                   thruster_rate=regularization * d.thruster_rate, thruster_angle=(0.0, 0.0))


def _guess(traj: Trajectory, shift=None) -> Trajectory:
    """``traj`` as a warm start without its accelerations (the planner then computes them
    on the plant it solves for, in that solve's current); ``shift`` (3,) [m/s] adds
    ``shift * (t - t0)`` to the positions (e.g. ``-current``)."""
    x = np.array(traj.x, dtype=float)
    if shift is not None:
        x[:, 0:3] += np.outer(traj.t - traj.t0, np.asarray(shift, dtype=float))
    return Trajectory(traj.t, x, traj.u)


class _Oracle:
    """The soft-goal problem on one plant, solved with :class:`deepleng_ctrl.planning.planner.Planner`
    (one planner per knot count, built on first use and reused within one oracle call)."""

    def __init__(self, plant, x0, goal, duration, scheme, current, limits, regularization, max_iter,
                 thrust_schedule=None):
        self.plant, self.x0, self.goal, self.duration, self.scheme = plant, x0, goal, duration, scheme
        self.current, self.limits, self.max_iter = current, limits, int(max_iter)
        self.thrust_schedule = thrust_schedule
        self.weights = _oracle_weights(regularization)
        self.build_time = 0.0
        self._planners: dict = {}

    def planner(self, n: int):
        from ..planning.planner import Planner

        pl = self._planners.get(n)
        if pl is None:
            sym = next((p._sv for p in self._planners.values()), None)  # one symbolic plant for all
            pl = Planner(self.plant, n, self.scheme, goal_orientation=False,
                         ipopt_options={"max_iter": self.max_iter}, symbolic=sym)
            self.build_time += pl.build_time
            self._planners[n] = pl
        return pl

    def maneuver(self, n: int, *, current=None, limits=None, hard: bool = False, schedule_scale: float = 1.0
                 ) -> Maneuver:
        """Start x0 (no start trim), the goal position as the target (fixed at the last knot
        if ``hard``, else everything free), fixed step ``duration / (n - 1)``, full limits and
        the run's thrust-limit schedule (its limits times ``schedule_scale``) at the knots."""
        lim = self.limits if limits is None else limits
        schedule = None if self.thrust_schedule is None else tuple(
            (t, f * schedule_scale) for t, f in self.thrust_schedule)
        h = self.duration / (n - 1)
        return Maneuver(name="reachability_hard_goal" if hard else "reachability", x0=self.x0,
                        goal=Goal(position=self.goal if hard else None, trim=False), target=self.goal,
                        limits=ManeuverLimits(thrust=lim.thrust, angle_lower=lim.angle_lower,
                                              angle_upper=lim.angle_upper, rate=lim.rate, torque=lim.torque,
                                              thrust_schedule=schedule),
                        knots=n, h_min=h, h_max=h, scheme=self.scheme, start_trim=False,
                        weights=Weights(position=0.0, duration=0.0) if hard else self.weights,
                        current=self.current if current is None else current)

    def solve(self, guess: Trajectory, n: int, *, current=None, limits=None, schedule_scale: float = 1.0) -> dict:
        """One soft solve from ``guess``; IPOPT failures are returned, not raised.

        Returns
        -------
        dict: ``status`` (IPOPT return status), ``success``, ``iterations``, ``solve_time``
        [s], ``final_error`` [m] (|p_{N-1} - goal| of the returned point),
        ``constraint_violation`` (max, scaled units), ``trajectory``.
        """
        man = self.maneuver(n, current=current, limits=limits, schedule_scale=schedule_scale)
        traj = self.planner(n).solve(man, warm_start=guess, validate_result=False, raise_on_failure=False)
        m = traj.metadata
        return {"status": m["solver_status"], "success": bool(m["success"]), "iterations": m["iterations"],
                "solve_time": m["solve_time"], "final_error": float(np.linalg.norm(traj.x[-1, :3] - self.goal)),
                "constraint_violation": m["constraint_violation"], "trajectory": traj}


# ---------------------------------------------------------------------------- diagnostics
def _limit_usage(traj: Trajectory, limits, thrust_schedule=None) -> dict:
    """How much of the limits a plan uses; the thrust's at each knot is the limit in force
    there (``thrust_schedule`` from the plan's start, intersected with ``limits.thrust``)."""
    u, x = traj.u, traj.x
    f_lo, f_hi = float(limits.thrust[0]), float(limits.thrust[1])
    lo, hi = np.full(len(u), f_lo), np.full(len(u), f_hi)
    for k, t in enumerate(traj.t - traj.t0):
        cap = thrust_limit_at(thrust_schedule, float(t))
        if cap is not None:
            lo[k], hi[k] = max(f_lo, -cap), min(f_hi, cap)
    span_f = hi - lo
    on_f = (u[:, 0] >= hi - _ON_LIMIT * span_f) | (u[:, 0] <= lo + _ON_LIMIT * span_f)
    span_a = limits.angle_upper - limits.angle_lower
    on_a = ((x[:, 7:9] >= limits.angle_upper - _ON_LIMIT * span_a)
            | (x[:, 7:9] <= limits.angle_lower + _ON_LIMIT * span_a))
    on_r = np.abs(x[:, 15:17]) >= (1.0 - _ON_LIMIT) * limits.rate
    return {"peak_thrust": float(np.max(np.abs(u[:, 0]))), "thrust_limit": [f_lo, f_hi],
            "thrust_on_limit_fraction": float(on_f.mean()),
            "angle_on_limit_fraction": float(on_a.any(axis=1).mean()),
            "pitch_angle_on_limit_fraction": float(on_a[:, 1].mean()),
            "rate_on_limit_fraction": float(on_r.any(axis=1).mean()),
            "any_on_limit_fraction": float((on_f | on_a.any(axis=1) | on_r.any(axis=1)).mean())}


def _schedule_from(schedule, t_start: float):
    """A thrust-limit schedule as seen from ``t_start`` [s] after the run's start: the limit in
    force then from 0 on, the later changes shifted (None for no schedule)."""
    if schedule is None:
        return None
    now = thrust_limit_at(schedule, t_start)
    later = tuple((t - t_start, f) for t, f in schedule if t > t_start + 1e-9)
    return (((0.0, now),) if now is not None else ()) + later or None


def _validation(plant, traj, limits, current, goal, replay_dt) -> dict:
    from ..planning.planner import validate

    rep = validate(plant, traj, limits, scheme=traj.metadata["scheme"], current=current, replay_dt=replay_dt)
    keys = ("ok", "defect_max", "bound_violation", "replay_final_position_error", "replay_max_position_error")
    out = {k: rep[k] for k in keys if k in rep}
    out["worst_bound_violation"] = float(max(rep["bound_violation"].values()))
    return out


# ---------------------------------------------------------------------------- the oracle
def best_achievable(vehicle, reference: Trajectory, scenario, seed: int, *, tolerance: float = DEFAULT_TOLERANCE,
                    knots: int | None = None, scheme: str | None = None, hard_goal: bool = True,
                    refine: bool = True, max_iter: int = 500, regularization: float = REGULARIZATION,
                    replay_dt: float | None = 2e-3, closed_loop_dt: float | None = 0.05,
                    thrust_search: bool = False, current_search: bool = False, plant_limits=None,
                    causal: bool = True) -> dict:
    """The smallest final position error any admissible input achieves on a run's true plant.

    Parameters
    ----------
    vehicle : nominal Vehicle (the one the reference was planned for; checked against the
        reference's ``vehicle_sha256``).
    reference : the run's reference Trajectory; the goal is its final position
        ``reference.x[-1, :3]`` [m, world] at its end time, the horizon its duration.
    scenario : Scenario or name; seed : the run's seed (``Scenario.realize(seed)``: mismatch
        scales, constant current, initial offset).
    tolerance : success radius [m]; ``reachable = min_error <= tolerance``.
    knots : knot count (default: the reference's); ``h = duration / (knots - 1)`` is fixed.
    scheme : transcription scheme (default: the reference's ``metadata["scheme"]``, else
        trapezoidal).
    hard_goal : also solve with the final position fixed to the goal using
        :class:`deepleng_ctrl.planning.planner.Planner` and report IPOPT's status.
    refine : when the first start misses, also try the current-shifted start and a re-solve
        with ``2 knots - 1`` knots (see the module docstring).
    max_iter : IPOPT iteration cap per solve.  regularization : rho of the cost.
    replay_dt : RK4 step [s] of the validation replay (None: no replay).
    closed_loop_dt : control period [s] of the closed-loop check: a TVLQR built on the TRUE
        plant and current tracks the best plan in the simulator (None: skip it).
    thrust_search : if reachable, bisect on a factor of the thrust limits for the smallest
        thrust limit at which the goal stays within ``tolerance`` (``thrust_needed``).
    current_search : if reachable in a current, search the largest current speed in the same
        direction at which the goal stays within ``tolerance`` (``current_tolerated``:
        ``speed_tolerated`` [m/s], ``first_unreachable_speed`` [m/s] or None if still
        reachable at 5 m/s).
    plant_limits : VehicleLimits overriding the reference metadata's plant limits (e.g. a
        hypothetical weaker thruster).
    causal : under a thrust-limit schedule, also solve the causal problem (``causal``).

    Returns
    -------
    dict (JSON-ready apart from ``trajectory``): ``reachable`` (bool), ``min_error`` [m],
    ``tolerance``, ``status`` / ``iterations`` / ``solve_time`` of the best soft solve,
    ``attempts`` (each start: ``start``, ``knots``, ``status``, ``iterations``,
    ``final_error``, ``solve_time``), ``hard_goal`` (``status``, ``iterations``,
    ``final_error`` or ``message``; None if not tried), ``diagnostics``
    (:func:`_limit_usage` of the best plan: ``peak_thrust`` [N] and ``thrust_limit``,
    fractions of knots on the thrust / angle / rate limits; ``reference_peak_thrust`` [N];
    ``open_loop_final_error`` [m]), ``validation`` (of the best plan on the numeric plant),
    ``closed_loop`` (TVLQR with the true model and current tracking the best plan in
    :func:`deepleng_ctrl.sim.simulate`: ``status``, ``final_error_to_goal`` [m] at the run's
    end time, saturation and stop fractions; None if skipped), ``verified`` (that closed
    loop ended within ``tolerance``; None if skipped), ``thrust_needed`` (see
    ``thrust_search``), ``current_tolerated`` (see ``current_search``; both None if skipped),
    ``realization``, ``current`` (3,), ``current_heading_deg``, ``goal`` (3,), ``duration``
    [s], ``knots``, ``h`` [s], ``scheme``, ``limits``, ``ignored``, ``build_time`` [s],
    ``causal`` (under a thrust-limit schedule: the same question for a controller that
    learns of the drop when it happens, :func:`_causal`; None otherwise), and
    ``trajectory`` (the best plan, a Trajectory).

    Raises
    ------
    ValueError for an unknown scenario, wrong types, a reference planned for another
    vehicle, or bad numbers.  Solver failures are not raised: they are reported in
    ``status`` / ``attempts`` / ``hard_goal``.
    """
    tolerance = check_positive(tolerance, "tolerance")
    regularization = check_positive(regularization, "regularization", allow_zero=True)
    max_iter = check_integer(max_iter, "max_iter", 1)
    env = plant_for(vehicle, reference, scenario, seed, limits=plant_limits)
    plant, current, x0, limits = env["plant"], env["current"], env["x0"], env["limits"]
    n = reference.n if knots is None else knots
    n = check_integer(n, "knots", 3)
    scheme = scheme or reference.metadata.get("scheme") or "trapezoidal"
    if scheme not in SCHEMES:
        raise ValueError(f"scheme must be one of {SCHEMES}, got {scheme!r}")
    duration = float(reference.duration)
    goal = np.asarray(reference.x[-1, :3], dtype=float)

    oracle = _Oracle(plant, x0, goal, duration, scheme, current, limits, regularization, max_iter,
                     thrust_schedule=env["thrust_schedule"])
    oracle.planner(n)  # build first: build_time apart from the solve times
    h = duration / (n - 1)
    attempts, best = _soft_solves(oracle, reference, current, n, tolerance, refine)

    out = {
        "maneuver": reference.metadata.get("maneuver"), "scenario": env["scenario"].name, "seed": int(seed),
        "tolerance": tolerance, "goal": goal.tolist(), "duration": duration, "knots": n, "h": h, "scheme": scheme,
        "realization": env["realization"], "current": current.tolist(),
        "current_heading_deg": float(math.degrees(math.atan2(current[1], current[0]))) if np.any(current) else None,
        "limits": limits.to_dict(),
        "limits_source": env["limits_source"],
        "ignored": env["ignored"], "attempts": attempts, "build_time": oracle.build_time,
    }
    ref_usage = _limit_usage(reference, limits, env["thrust_schedule"])
    open_loop = _open_loop_error(plant, reference, limits, scheme, current, replay_dt)
    causal = _causal(env, reference, goal, scheme, regularization, max_iter, tolerance, refine,
                     closed_loop_dt) if causal else None
    if best is None:
        out.update({"reachable": False, "min_error": None, "status": attempts[-1]["status"],
                    "iterations": attempts[-1]["iterations"], "solve_time": attempts[-1]["solve_time"],
                    "diagnostics": {"reference_peak_thrust": ref_usage["peak_thrust"],
                                    "open_loop_final_error": open_loop},
                    "validation": None, "hard_goal": None, "closed_loop": None, "verified": None,
                    "thrust_needed": None,
                    "current_tolerated": None, "causal": causal, "trajectory": None})
        return out
    traj = best["trajectory"]
    diag = _limit_usage(traj, limits, env["thrust_schedule"])
    diag["reference_peak_thrust"] = ref_usage["peak_thrust"]
    diag["open_loop_final_error"] = open_loop
    out.update({"reachable": bool(best["final_error"] <= tolerance), "min_error": best["final_error"],
                "status": best["status"], "iterations": best["iterations"], "solve_time": best["solve_time"],
                "best_knots": traj.n, "diagnostics": diag,
                "validation": _validation(plant, traj, limits, current, goal, replay_dt), "trajectory": traj})
    out.update(_checks_of_best(oracle, env, plant, traj, goal, current, tolerance, replay_dt=replay_dt,
                               hard_goal=hard_goal, closed_loop_dt=closed_loop_dt, thrust_search=thrust_search,
                               current_search=current_search, reachable=out["reachable"]))
    out["causal"] = causal
    return out


def _causal(env: dict, reference: Trajectory, goal, scheme: str, regularization: float, max_iter: int,
            tolerance: float, refine: bool, closed_loop_dt) -> dict | None:
    """Reachability for a controller that learns of a thrust degradation only when it happens.

    The oracle above knows the schedule in advance and may bank on it (e.g. climb harder
    before the drop).  Here the problem starts at the first scheduled time ``t_d`` from the
    reference's state there (a tracker exactly on its reference until then) on the same true
    plant and current, with the degraded limits from its start on and the rest of the
    reference's horizon (:func:`_rest_of_run`).  None when the scenario has no schedule.
    """
    schedule = env["thrust_schedule"]
    if schedule is None:
        return None
    t_d = float(schedule[0][0])
    if not 0.0 < t_d < reference.duration:
        return None
    return _rest_of_run(env, reference, goal, t_d, reference.state(reference.t0 + t_d), scheme, regularization,
                        max_iter, tolerance, refine, closed_loop_dt)


def _rest_of_run(env: dict, reference: Trajectory, goal, t_start: float, x_start, scheme: str,
                 regularization: float, max_iter: int, tolerance: float, refine: bool, closed_loop_dt) -> dict:
    """The oracle's soft-goal problem for the rest of a run: from ``x_start`` (17,) at
    ``t_start`` [s after the reference's start] to the goal at the reference's end, on the
    run's true plant and current, the thrust schedule shifted to the new start.

    Returns
    -------
    dict: ``start_time`` [s], ``reachable``, ``min_error`` [m] (None if no solve was
    feasible), ``status``, ``attempts``, ``hard_goal_status`` (the planner with the goal
    fixed, warm-started from the best plan) and ``closed_loop_final_error`` [m] (TVLQR on
    the true model flying that plan from ``t_start``; None if skipped or nothing feasible).
    """
    from ..control.adaptive import remaining

    rest = remaining(reference, reference.t0 + t_start)
    schedule = env["thrust_schedule"]
    shifted = _schedule_from(schedule, t_start)
    n = max(3, int(np.count_nonzero(reference.t > reference.t0 + t_start + 1e-9)) + 1)
    oracle = _Oracle(env["plant"], np.asarray(x_start, dtype=float), goal, float(rest.duration), scheme,
                     env["current"], env["limits"], regularization, max_iter, thrust_schedule=shifted)
    attempts, best = _soft_solves(oracle, rest, env["current"], n, tolerance, refine)
    out = {"start_time": float(t_start), "reachable": False, "min_error": None, "status": attempts[-1]["status"],
           "attempts": attempts, "hard_goal_status": None, "closed_loop_final_error": None}
    if best is None:
        return out
    plan = best["trajectory"]
    out.update(reachable=bool(best["final_error"] <= tolerance), min_error=best["final_error"],
               status=best["status"], hard_goal_status=_hard_goal(oracle, plan, None)["status"])
    if closed_loop_dt is not None:
        cl = _closed_loop(dict(env, thrust_schedule=shifted), env["plant"], plan, goal, env["current"],
                          closed_loop_dt)
        out["closed_loop_final_error"] = cl["final_error_to_goal"]
    return out


def reachable_from(vehicle, reference: Trajectory, scenario, seed: int, t_start: float, x_start, *,
                   tolerance: float = DEFAULT_TOLERANCE, scheme: str | None = None, refine: bool = True,
                   max_iter: int = 500, regularization: float = REGULARIZATION, closed_loop_dt: float | None = 0.05,
                   plant_limits=None) -> dict:
    """Could the rest of a run still reach the goal from where the vehicle was at ``t_start``?

    The information-limited counterpart of :func:`best_achievable`, which knows the truth from
    the run's start: an adaptive controller learns the plant during the run, so a run can be
    reachable with knowledge from ``t = 0`` and out of reach for anyone who only knows it
    from ``t_start`` on (e.g. the latency of the first plan made on a converged estimate).
    Solved like the oracle (soft goal, true plant and current, full limits, the thrust
    schedule in force), from ``x_start`` (17,) at ``t_start`` [s after the reference's start,
    0 < t_start < duration] with the rest of the reference's horizon.  Returns the dict of
    :func:`_rest_of_run`.
    """
    t_start = check_positive(t_start, "t_start")
    if not 0.0 < t_start < reference.duration:
        raise ValueError(f"t_start must lie inside the run (0, {reference.duration:.3f}) s, got {t_start}")
    x_start = vehicle.check_x(x_start, "x_start")
    regularization = check_positive(regularization, "regularization", allow_zero=True)
    env = plant_for(vehicle, reference, scenario, seed, limits=plant_limits)
    scheme = scheme or reference.metadata.get("scheme") or "trapezoidal"
    if scheme not in SCHEMES:
        raise ValueError(f"scheme must be one of {SCHEMES}, got {scheme!r}")
    goal = np.asarray(reference.x[-1, :3], dtype=float)
    return _rest_of_run(env, reference, goal, t_start, x_start, scheme, regularization, int(max_iter),
                        check_positive(tolerance, "tolerance"), refine, closed_loop_dt)


def _soft_solves(oracle: _Oracle, reference: Trajectory, current: np.ndarray, n: int, tolerance: float,
                 refine: bool) -> tuple[list, dict | None]:
    """The soft-goal solves from the starts of the module docstring: the reference, and if it
    misses (``refine``) the current-shifted reference and the best plan on ``2n - 1`` knots.
    Returns the attempts' records and the best (nearly) feasible solve (None if none was)."""
    attempts, best = [], None

    def attempt(label, guess, nn):
        nonlocal best
        r = oracle.solve(guess, nn)
        attempts.append({"start": label, "knots": nn, "status": r["status"], "success": r["success"],
                         "iterations": r["iterations"], "final_error": r["final_error"],
                         "solve_time": r["solve_time"], "constraint_violation": r["constraint_violation"]})
        if _feasible(r) and (best is None or r["final_error"] < best["final_error"]):
            best = r

    attempt("reference", _guess(reference), n)
    if refine and (best is None or best["final_error"] > tolerance):
        attempt("reference shifted by -current * t", _guess(reference, shift=-current), n)
        n2 = 2 * n - 1
        src = best["trajectory"] if best is not None else reference
        attempt(f"best solution on {n2} knots", _guess(src), n2)
    return attempts, best


def _open_loop_error(plant, reference: Trajectory, limits, scheme: str, current, replay_dt) -> float | None:
    """Final position error [m] of the reference's inputs replayed open loop on the true plant."""
    if replay_dt is None:
        return None
    from ..planning.planner import validate

    rep = validate(plant, reference, limits, scheme=scheme, current=current, replay_dt=replay_dt)
    return rep.get("replay_final_position_error")


def _checks_of_best(oracle: _Oracle, env: dict, plant, traj: Trajectory, goal, current, tolerance: float, *,
                    replay_dt, hard_goal: bool, closed_loop_dt, thrust_search: bool, current_search: bool,
                    reachable: bool) -> dict:
    """The optional checks of the best plan: ``hard_goal``, ``closed_loop`` and ``verified``,
    ``thrust_needed``, ``current_tolerated`` (None where skipped)."""
    out = {"hard_goal": _hard_goal(oracle, traj, replay_dt) if hard_goal else None}
    out["closed_loop"] = out["verified"] = None
    if closed_loop_dt is not None:
        cl = out["closed_loop"] = _closed_loop(env, plant, traj, goal, current, closed_loop_dt)
        out["verified"] = bool(cl["status"] == "ok" and cl["final_error_to_goal"] <= tolerance)
    out["thrust_needed"] = None
    if thrust_search and reachable:
        out["thrust_needed"] = _thrust_needed(oracle, traj, tolerance)
    out["current_tolerated"] = None
    if current_search and reachable and np.linalg.norm(current) > 0.0:
        out["current_tolerated"] = _current_tolerated(oracle, traj, tolerance)
    return out


def _current_tolerated(oracle: _Oracle, plan: Trajectory, tolerance, top: float = 5.0, steps: int = 6) -> dict:
    """The largest speed of a current in the realized direction at which the soft oracle still
    ends within ``tolerance``: doubling from the realized speed (up to ``top`` m/s), then
    ``steps`` bisections, each warm-started from the last plan that reached.  A local optimum
    can make the true value larger, never smaller."""
    speed = float(np.linalg.norm(oracle.current))
    direction = np.asarray(oracle.current, dtype=float) / speed
    solves = []

    def reaches(c, guess):
        cur = c * direction
        r = oracle.solve(_guess(guess), plan.n, current=cur)
        ok = _feasible(r) and r["final_error"] <= tolerance
        solves.append({"speed": c, "status": r["status"], "final_error": r["final_error"]})
        return ok, r["trajectory"]

    lo, hi, best = speed, None, plan
    while hi is None and lo < top:
        c = min(2.0 * lo, top)
        ok, traj = reaches(c, best)
        if ok:
            lo, best = c, traj
        else:
            hi = c
    if hi is not None:
        for _ in range(steps):
            mid = 0.5 * (lo + hi)
            ok, traj = reaches(mid, best)
            if ok:
                lo, best = mid, traj
            else:
                hi = mid
    return {"speed_tolerated": lo, "first_unreachable_speed": hi, "direction": direction.tolist(),
            "direction_deg": float(math.degrees(math.atan2(direction[1], direction[0]))),
            "capped": hi is None, "solves": solves}


def _thrust_needed(oracle: _Oracle, plan: Trajectory, tolerance, steps: int = 7) -> dict:
    """Bisection on a factor ``s`` of the thrust limits: the smallest ``s`` (to ``2^-steps``)
    at which the soft oracle still ends within ``tolerance``, warm-started from the last
    plan that did.  Local optima can make the true value smaller, never larger."""
    limits = oracle.limits
    lo_s, hi_s, best = 0.0, 1.0, plan
    solves = []
    for _ in range(steps):
        mid = 0.5 * (lo_s + hi_s)
        lim = limits.replace(thrust=(limits.thrust[0] * mid, limits.thrust[1] * mid))
        r = oracle.solve(_guess(best), plan.n, limits=lim, schedule_scale=mid)
        ok = _feasible(r) and r["final_error"] <= tolerance
        solves.append({"scale": mid, "status": r["status"], "final_error": r["final_error"]})
        if ok:
            hi_s, best = mid, r["trajectory"]
        else:
            lo_s = mid
    f_max = max(abs(limits.thrust[0]), abs(limits.thrust[1]))
    return {"thrust_needed": hi_s * f_max, "thrust_limit": f_max, "scale": hi_s, "resolution": (hi_s - lo_s) * f_max,
            "peak_thrust_of_that_plan": float(np.max(np.abs(best.u[:, 0]))), "solves": solves}


def _truth_scenario(env, name: str = "truth", current=None) -> Scenario:
    """The realized plant of ``env`` (:func:`plant_for`) as a fixed Scenario, nothing drawn:
    the seed's added-mass and damping scales, buoyancy and CG shift (as drawn where the
    scenario draws them, e.g. ``europa``), the fluid density, ``env["thrust_schedule"]`` and
    the constant ``current`` (3,) [m/s] (default the realized one); no initial offset."""
    real, sc = env["realization"], env["scenario"]
    cur = env["current"] if current is None else current
    shift = real.get("com_shift", sc.com_shift)
    return Scenario(name, current=tuple(float(c) for c in cur), added_mass_scale=float(real["added_mass_scale"]),
                    damping_scale=float(real["damping_scale"]),
                    buoyancy_scale=float(real.get("buoyancy_scale", sc.buoyancy_scale)),
                    fluid_density=sc.fluid_density, com_shift=None if shift is None else tuple(float(v) for v in shift),
                    thrust_limit_schedule=env["thrust_schedule"])


def _closed_loop(env, plant, plan: Trajectory, goal, current, dt: float) -> dict:
    """TVLQR with the TRUE model and current tracking ``plan`` in :func:`deepleng_ctrl.sim.simulate`
    (zero-order hold at ``dt``, thrust saturation, angle stops, rate clamps) on the true plant."""
    from ..sim import simulate
    from ..control.tvlqr import TVLQR

    sc = _truth_scenario(env, "reachability", current)
    t0 = time.perf_counter()
    ctrl = TVLQR(plant, plan, dt, current=current)
    res = simulate(env["base"].modified(limits=plant.limits), ctrl, plan, sc, seed=0)
    p_end = res.log.x[-1, :3]
    return {"controller": "tvlqr (true model and current)", "dt": float(dt), "status": res.status,
            "message": res.message, "final_error_to_goal": float(np.linalg.norm(p_end - goal)),
            "end_time": float(res.log.t[-1]), "final_position_error_to_plan": res.metrics["final_position_error"],
            "saturated_fraction": res.metrics["saturated_fraction"],
            "angle_stop_fraction": res.metrics["angle_stop_fraction"], "time": time.perf_counter() - t0}


def _hard_goal(oracle: _Oracle, warm: Trajectory, replay_dt) -> dict:
    """The planner with the final position fixed to the goal (everything else free), the
    plant's limits, the fixed time step of ``warm`` and its knots, warm-started from it (the
    soft oracle's planner of that knot count: only bounds and weights differ)."""
    from ..planning.planner import PlanningError

    t0 = time.perf_counter()
    try:
        traj = oracle.planner(warm.n).solve(oracle.maneuver(warm.n, hard=True), warm_start=warm,
                                            validate_result=False)
    except PlanningError as exc:
        return {"status": exc.status, "success": False, "iterations": exc.iterations,
                "constraint_violation": exc.constraint_violation, "message": str(exc),
                "time": time.perf_counter() - t0}
    return {"status": traj.metadata["solver_status"], "success": True, "iterations": traj.metadata["iterations"],
            "final_error": float(np.linalg.norm(traj.x[-1, :3] - oracle.goal)),
            "validation": _validation(oracle.plant, traj, oracle.limits, oracle.current, oracle.goal, replay_dt),
            "time": time.perf_counter() - t0}


# ---------------------------------------------------------------------------- what knowledge is needed
KNOWLEDGE = ("full", "current", "mismatch", "none")


def knowledge_ablation(vehicle, reference: Trajectory, scenario, seed: int, *, knowledge=("current", "mismatch"),
                       tolerance: float = DEFAULT_TOLERANCE, dt: float = 0.05, max_iter: int = 500,
                       plant_limits=None) -> dict:
    """Which part of the truth closes the gap: plan AND track with a partially known plant.

    For each level in ``knowledge`` the oracle's problem (minimal final error, fixed
    duration, full limits, same start) is solved on a *model* of the run's plant, a TVLQR
    built on that same model (and its current) tracks the plan, and the run is simulated
    on the TRUE plant with :func:`deepleng_ctrl.sim.simulate`:

    * ``"full"``: the true hydrodynamics and current (the oracle's closed-loop check);
    * ``"current"``: the nominal hydrodynamics, the true constant current;
    * ``"mismatch"``: the true added-mass and damping scales, no current;
    * ``"none"``: the nominal plant in still water (a re-plan of the reference itself).

    Parameters as :func:`best_achievable`; ``dt`` is the TVLQR's control period [s].

    Returns
    -------
    dict: ``realization``, ``current`` (3,), ``goal`` (3,), and per level a dict with
    ``plan_error`` [m] (the model's own final error), ``plan_status`` (IPOPT),
    ``status`` (simulation), ``final_error_to_goal`` [m] on the true plant and
    ``within_tolerance``.
    """
    from ..sim import simulate
    from ..control.tvlqr import TVLQR

    levels = (knowledge,) if isinstance(knowledge, str) else tuple(knowledge)
    for lv in levels:
        if lv not in KNOWLEDGE:
            raise ValueError(f"unknown knowledge level {lv!r}; choose from {KNOWLEDGE}")
    tolerance = check_positive(tolerance, "tolerance")
    dt = check_positive(dt, "dt")
    env = plant_for(vehicle, reference, scenario, seed, limits=plant_limits)
    real, cur, sc = env["realization"], env["current"], env["scenario"]
    offset = tuple(float(o) for o in real["initial_offset"])
    # the truth as a fixed scenario; no initial offset: the plans start at the run's start state
    truth = _truth_scenario(env)
    buoy, shift = truth.buoyancy_scale, truth.com_shift
    base = env["base"]
    out = {"scenario": sc.name, "seed": int(seed), "realization": real, "current": cur.tolist(),
           "goal": reference.x[-1, :3].tolist(), "tolerance": tolerance, "dt": dt}
    for lv in levels:
        know_cur = lv in ("full", "current")
        know_par = lv in ("full", "mismatch")
        model_sc = Scenario(lv, current=tuple(float(c) for c in cur) if know_cur else (0.0, 0.0, 0.0),
                            added_mass_scale=float(real["added_mass_scale"]) if know_par else 1.0,
                            damping_scale=float(real["damping_scale"]) if know_par else 1.0,
                            buoyancy_scale=buoy if know_par else 1.0,
                            fluid_density=sc.fluid_density if know_par else None,
                            com_shift=shift if know_par else None, initial_offset=offset,
                            initial_world_offset=sc.initial_world_offset,
                            thrust_limit_schedule=sc.thrust_limit_schedule)
        r = best_achievable(base, reference, model_sc, 0, tolerance=tolerance, hard_goal=False, max_iter=max_iter,
                            replay_dt=None, closed_loop_dt=None, plant_limits=base.limits, causal=False)
        if r["trajectory"] is None:
            out[lv] = {"plan_error": None, "plan_status": r["status"], "status": None, "final_error_to_goal": None,
                       "within_tolerance": False}
            continue
        model = model_sc.plant(base, model_sc.realize(0))
        ctrl = TVLQR(model, r["trajectory"], dt, current=cur if know_cur else None)
        res = simulate(base, ctrl, r["trajectory"], truth, seed=0)
        err = float(np.linalg.norm(res.log.x[-1, :3] - reference.x[-1, :3]))
        out[lv] = {"plan_error": r["min_error"], "plan_status": r["status"], "status": res.status,
                   "message": res.message, "final_error_to_goal": err,
                   "within_tolerance": bool(res.status == "ok" and err <= tolerance)}
    return out


# ---------------------------------------------------------------------------- table
def format_table(rows: list) -> str:
    """Plain-text table of oracle results; each row a dict with the run's ``maneuver``,
    ``seed``, ``realization``, ``current_heading_deg``, optional ``tracker_error`` [m]
    and the oracle's ``min_error``, ``status``, ``hard_goal``, ``diagnostics``,
    ``thrust_needed``, ``closed_loop``."""
    head = ["maneuver", "ctrl", "seed", "am x", "damp x", "current dir [deg]", "tracker [m]", "oracle min [m]",
            "reachable", "IPOPT (soft)", "hard goal", "peak |f| / limit [N]", "f on limit %", "f needed [N]",
            "current tolerated [m/s]", "open loop [m]", "true-model TVLQR on plan [m]", "causal min [m]",
            "informed min [m]"]
    out_rows = []
    for r in rows:
        real = r.get("realization") or {}
        hg = r.get("hard_goal")
        d = r.get("diagnostics") or {}
        lim = d.get("thrust_limit")
        out_rows.append([
            str(r.get("maneuver")), str(r.get("controller", "-")), str(r.get("seed")),
            _f(real.get("added_mass_scale"), ".2f"), _f(real.get("damping_scale"), ".2f"),
            _f(r.get("current_heading_deg"), ".0f"), _f(r.get("tracker_error"), ".3f"),
            _f(r.get("min_error"), ".3f"), "yes" if r.get("reachable") else "NO" if r.get("min_error") is not None else "?", str(r.get("status")),
            "-" if hg is None else str(hg.get("status")),
            "-" if lim is None else f"{d['peak_thrust']:.1f} / {max(abs(lim[0]), abs(lim[1])):.0f}",
            _f(None if "thrust_on_limit_fraction" not in d else 100 * d["thrust_on_limit_fraction"], ".0f"),
            _f((r.get("thrust_needed") or {}).get("thrust_needed"), ".1f"),
            _current_cell(r.get("current_tolerated")),
            _f(d.get("open_loop_final_error"), ".2f"),
            _f((r.get("closed_loop") or {}).get("final_error_to_goal"), ".3f"),
            _f((r.get("causal") or {}).get("min_error"), ".3f"),
            _f(((r.get("informed") or {}).get(r.get("controller")) or {}).get("min_error"), ".3f")])
    return text_table(head, out_rows)


def ablation_text(ab) -> str:
    if not ab:
        return ""
    return "; knowing only " + ", ".join(f"{lv} {ab[lv]['final_error_to_goal']:.2f} m" for lv in KNOWLEDGE
                                         if lv in ab and ab[lv]["final_error_to_goal"] is not None)


def _current_cell(ct) -> str:
    if not ct:
        return "-"
    return f">= {ct['speed_tolerated']:.2f}" if ct["capped"] else f"{ct['speed_tolerated']:.2f}"


def _f(v, spec):
    return "-" if v is None else format(v, spec)


RESULTS_FORMAT = "deepleng_ctrl.reachability"


def recorded_scenario(results: dict, name: str) -> Scenario:
    """The scenario exactly as the comparison recorded it (else the built-in of that name)."""
    fields = (results.get("settings", {}).get("scenarios") or {}).get(name)
    if fields is None:
        if name not in SCENARIOS:
            raise ValueError(f"results.json has no settings for scenario {name!r} and it is not built in")
        return SCENARIOS[name]
    try:
        return Scenario(**fields)  # its vector fields back to tuples: equal to the recorded one
    except TypeError as exc:
        raise ValueError(f"results.json settings for scenario {name!r} are malformed: {exc}") from exc


def run_key(r: dict) -> tuple:
    """``(maneuver, scenario, seed)`` of a run record (of ``results.json`` or of the oracle's
    rows): what the oracle checks once, whatever the controllers."""
    return (r["maneuver"], r["scenario"], int(r["seed"]))


def select_runs(results: dict, *, all_runs: bool = False, controllers=None, maneuvers=None) -> list:
    """Distinct (maneuver, scenario, seed) of the failed (or all) runs, with every listed
    controller's final error, success and run log (its path in the results folder, or None
    when the comparison did not keep it) for that key."""
    runs = results.get("runs")
    if not isinstance(runs, list):
        raise ValueError("results.json has no 'runs' list")
    for i, r in enumerate(runs):
        missing = [k for k in ("maneuver", "scenario", "seed", "controller", "success") if not isinstance(r, dict)
                   or k not in r]
        if missing:
            raise ValueError(f"results.json: run {i} has no {', '.join(missing)}")
        check_integer(r["seed"], f"results.json: run {i}'s seed", 0)
    for what, given in (("controllers", controllers), ("maneuvers", maneuvers)):
        known = {r[what[:-1]] for r in runs}
        unknown = sorted(set(given or ()) - known)
        if unknown:
            raise ValueError(f"{what} {unknown} are not in results.json (its {what}: {sorted(known)})")
    by_key: dict = {}
    for r in runs:
        if controllers is not None and r["controller"] not in controllers:
            continue
        if maneuvers is not None and r["maneuver"] not in maneuvers:
            continue
        key = run_key(r)
        ent = by_key.setdefault(key, {"selected": False, "errors": {}, "success": {}, "logs": {}})
        ent["errors"][r["controller"]] = (r.get("metrics") or {}).get("final_position_error")
        ent["logs"][r["controller"]] = r.get("log")
        ent["success"][r["controller"]] = bool(r["success"])
        if all_runs or not r["success"]:
            ent["selected"] = True
    return [(k, v) for k, v in sorted(by_key.items()) if v["selected"]]


def summarize_reachability(rows: list, tolerance: float) -> dict:
    """Per maneuver: ``runs``, ``reachable``, ``unreachable`` (the best feasible plan ends
    farther than ``tolerance``), ``no_feasible_solve`` (no solve was feasible: no verdict),
    ``closed_loop_within_tolerance``
    (the true-model TVLQR ended within ``tolerance`` [m]) and, with an ablation,
    ``within_tolerance_knowing_<level>``, from the rows of :func:`best_achievable`."""
    summary: dict = {}
    for r in rows:
        s = summary.setdefault(r["maneuver"], {"runs": 0, "reachable": 0, "unreachable": 0, "no_feasible_solve": 0,
                                               "closed_loop_within_tolerance": 0})
        s["runs"] += 1
        # a run no solve was feasible for is not a physics verdict (the status says why)
        s["reachable" if r["reachable"] else "unreachable" if r.get("min_error") is not None
          else "no_feasible_solve"] += 1
        cl = r.get("closed_loop")
        if cl and cl["status"] == "ok" and cl["final_error_to_goal"] <= tolerance:
            s["closed_loop_within_tolerance"] += 1
        for lv, a in (r.get("ablation") or {}).items():
            if lv in KNOWLEDGE:
                s[f"within_tolerance_knowing_{lv}"] = s.get(f"within_tolerance_knowing_{lv}", 0) + a["within_tolerance"]
    return summary
