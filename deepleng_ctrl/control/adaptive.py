"""Adaptive trackers ``tvlqr_adaptive`` (:class:`AdaptiveTVLQR`), ``mpc_adaptive``
(:class:`AdaptiveQPTracker`) and ``nmpc_adaptive`` (:class:`AdaptiveNMPC`): TVLQR, the QP
tracker and the NMPC on the *estimated* plant, with receding-horizon re-planning in a worker
thread beside the control loop.

Each control period the caller hands ``adapt(estimate)`` an
:class:`~deepleng_ctrl.estimation.Estimate` (state, world current ``c``, ``Vehicle.modified``
parameters ``theta``; a non-finite one is rejected and counted), then asks ``u = ctrl(t, x)``.
When the estimate has moved, or every ``replan_period`` while ``min_remaining`` of the maneuver
is left, a job goes to the worker (:class:`LatencyWorker`): predict the state at ``t_request +
latency``, re-plan the rest of the maneuver from there to the reference's final position at
its end time with the estimated model and current (warm-started from the reference being
tracked; first input = the predicted thrust and the tracked plan's joint torques), and
synthesize the non-adaptive tracker of the new plan on the estimated model (linearized at
the estimated current).  The re-plan keeps
``1 - replan_margin`` of the limits for the feedback; one whose end misses the goal by more
than ``max_plan_miss`` is solved again on ``retry_margin`` of them (the full limits by
default) and not adopted if that one misses too, unless it ends clearly closer to the goal
than the running tracker is predicted to (``best_effort``).  Without a re-plan the
tracker of the rest of the tracked plan is re-synthesized with a feedforward made consistent
with the estimated plant (:func:`consistent_feedforward`, per-knot least squares in
generalized forces), always from the plan itself (the reference or the last adopted re-plan)
and the model it was planned on, so the feedforward follows the newest estimate.  A job's
result is usable at ``t_request + max(L, R)`` (``L = latency``, ``R`` its compute time;
``R > L`` is counted as an overrun), so a run whose jobs keep within ``L`` is reproducible for
a given maneuver, controller, scenario and seed whatever the load; an overrunning job's
adoption time, and so the run, depends on the machine's speed.  The switch is bumpless (the
command's jump is spread over ``blend_time``).  While the filter is unsure of the position,
the estimated position is fused with the tracked plan's (:func:`position_shrink`, the plan
prior) for the command and the jobs, unless the estimate contradicts the plan (a chi-square
conflict test, :func:`prior_conflict`: the vehicle really is off it).  With the nominal
model, zero current and no re-planning an adaptive tracker's commands are its non-adaptive
counterpart's (tested).

Derivations, the latency rule and measurements: ``docs/control.md`` ("Adaptive trackers").
"""

from __future__ import annotations

import dataclasses
import math
import sys
import threading
import time
from collections import OrderedDict
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from scipy.stats import chi2

from ..model.dynamics import acceleration, integrate_joint_limits, joint_stops, rk4_chart
from ..checks import check_integer, check_positive
from ..rotations import quat_to_matrix
from ..trajectory import Trajectory
from .tvlqr import TVLQR, linearize_along

__all__ = ["AdaptiveNMPC", "AdaptiveQPTracker", "AdaptiveTVLQR", "AdaptiveTracker", "LatencyWorker", "check_estimate",
           "consistent_feedforward", "position_shrink", "prior_conflict", "quantize_params", "remaining"]

_NQ, _NU = 9, 3
_EYE3 = np.eye(3)
_EYE3.setflags(write=False)
_PRIOR_NEGLIGIBLE = 0.01  # position_shrink: trace(P_pp) below this times prior_std^2 -> no prior
_SWITCH_DEFAULT = sys.getswitchinterval()
_SWITCH_BUSY = 5e-4  # s: the GIL hand-over bound while a background job runs
_busy_jobs = 0  # jobs running in this process (all LatencyWorkers): the interval is process-wide
_busy_lock = threading.Lock()


def _job_started() -> None:
    """The short switch interval from the first running job on (:class:`LatencyWorker`)."""
    global _busy_jobs
    with _busy_lock:
        _busy_jobs += 1
        if _busy_jobs == 1:
            sys.setswitchinterval(_SWITCH_BUSY)


def _job_ended() -> None:
    """The default switch interval once no job runs: a job that ends while another worker's
    still runs leaves the interval short."""
    global _busy_jobs
    with _busy_lock:
        _busy_jobs -= 1
        if _busy_jobs == 0:
            sys.setswitchinterval(_SWITCH_DEFAULT)


# ---------------------------------------------------------------------------- helpers
# the Vehicle.modified keywords an estimate may carry, and those that must be > 0
_PARAM_KEYS = frozenset({"added_mass_scale", "damping_scale", "buoyancy_scale", "fluid_density", "com_shift"})
_POSITIVE_KEYS = frozenset({"added_mass_scale", "damping_scale", "buoyancy_scale", "fluid_density"})


def check_estimate(estimate, nx: int = 17) -> str:
    """Why ``estimate`` cannot be used ("" if it can): the time, state (``nx``,), current
    (3,) and every parameter must be finite, the quaternion unit (to 1e-6 after the
    estimator's normalization); the parameters are ``Vehicle.modified`` keywords (the scales
    and ``fluid_density`` > 0, ``com_shift`` (3,)); a covariance, if any, is square and
    matches ``names``.  Runs every control step, so scalar parameters (the filter's) are
    checked as floats, without numpy round trips."""
    try:
        t = float(estimate.t)
        x = np.asarray(estimate.x, dtype=float)
        c = np.asarray(estimate.current, dtype=float)
    except (TypeError, ValueError, AttributeError) as exc:
        return f"malformed estimate ({exc})"
    if not math.isfinite(t):
        return f"non-finite time {t}"
    if x.shape != (nx,) or not np.isfinite(x).all():
        return f"state not {nx} finite numbers"
    quat = x[3:7]
    norm = math.sqrt(float(quat @ quat))
    if abs(norm - 1.0) > 1e-6:
        return f"quaternion norm {norm:.9g} is not 1"
    if c.shape != (3,) or not np.isfinite(c).all():
        return "current not 3 finite numbers"
    params = estimate.params or {}
    if not isinstance(params, Mapping):
        return f"params is a {type(params).__name__}, not a mapping of Vehicle.modified keywords"
    for key, val in params.items():
        why = _check_param(key, val)
        if why:
            return why
    cov = estimate.cov
    if cov is not None:
        shape = np.shape(cov)
        if len(shape) != 2 or shape[0] != shape[1] or (estimate.names and len(estimate.names) != shape[0]):
            return f"covariance of shape {shape} is not square or does not match its {len(estimate.names)} names"
    return ""


def _check_param(key, val) -> str:
    """Why one estimated parameter cannot be used ("" if it can); :func:`check_estimate`."""
    if key not in _PARAM_KEYS:
        return f"parameter {key!r} is not one of {sorted(_PARAM_KEYS)}"
    if isinstance(val, float):
        finite, positive, shape = math.isfinite(val), val > 0.0, ()
    else:
        try:
            arr = np.asarray(val, dtype=float)
        except (TypeError, ValueError):
            return f"parameter {key} = {val!r} is not a number"
        finite, positive, shape = bool(np.isfinite(arr).all()), bool((arr > 0.0).all()), arr.shape
    if not finite:
        return f"parameter {key} = {val} is not finite"
    if shape != ((3,) if key == "com_shift" else ()):
        return f"parameter {key} has shape {shape}, not {(3,) if key == 'com_shift' else 'a scalar'}"
    if key in _POSITIVE_KEYS and not positive:
        return f"parameter {key} = {val} must be > 0"
    return ""


# grids of the parameters the worker's models are built for: an estimate that wanders
# within a cell reuses the cell's model (the re-planning NLP takes the factors as parameters)
_LOG_GRID = math.log(1.02)  # added-mass and damping scales: 2 % steps
_ABS_GRID = {"buoyancy_scale": 2e-4, "com_shift": 5e-4, "fluid_density": 0.5}


def quantize_params(params: dict) -> dict:
    """``params`` (``Vehicle.modified`` keywords) on the worker's grids: scales in 2 % steps
    (log), buoyancy scale 2e-4 (0.02 % of the displaced volume, 0.2 N), CG shift 0.5 mm,
    density 0.5 kg/m^3; other keywords unchanged."""
    out = {}
    for key, val in params.items():
        arr = np.asarray(val, dtype=float)
        if key in _ABS_GRID:
            q = np.round(arr / _ABS_GRID[key]) * _ABS_GRID[key]
        elif key.endswith("_scale"):
            q = np.exp(np.round(np.log(arr) / _LOG_GRID) * _LOG_GRID)
        else:
            q = arr
        out[key] = float(q) if q.ndim == 0 else tuple(float(v) for v in q)
    return out


def remaining(traj: Trajectory, t: float) -> Trajectory:
    """The part of ``traj`` from time ``t`` on (``t0 <= t < tf``): the same states, inputs
    and trim continuation (the state at ``t`` is the interpolated one, which lies on the
    segment between its neighbouring knots, so interpolation is unchanged)."""
    if not traj.t0 <= t < traj.tf:
        raise ValueError(f"t = {t} is outside the reference's [{traj.t0}, {traj.tf})")
    keep = traj.t > t + 1e-9
    x0, u0 = traj.state(t), traj.input(t)
    return Trajectory(np.concatenate([[t], traj.t[keep]]), np.vstack([x0, traj.x[keep]]),
                      np.vstack([u0, traj.u[keep]]), metadata=dict(traj.metadata))


def consistent_feedforward(model, traj: Trajectory, current, ref_model, ref_current=None) -> Trajectory:
    """``traj`` with its knot inputs replaced by those that best reproduce its accelerations
    on ``model`` with ``current`` (module docstring, item 2).

    Parameters
    ----------
    model : Vehicle, the estimated plant.  current : (3,) world current [m/s] or None.
    traj : Trajectory, the reference.
    ref_model, ref_current : the model and current the reference was planned with (its
        accelerations ``a_ref,k = ref_model.acceleration(x_k, u_k, ref_current)``).

    Returns
    -------
    Trajectory with the corrected inputs (clipped to ``model.limits``) and
    ``metadata["feedforward_residual"]``: the max generalized-force residual left [N, N m].
    """
    u_new = np.empty_like(traj.u)
    worst = 0.0
    lo, hi = model.limits.u_lower, model.limits.u_upper
    for k, (xk, uk) in enumerate(zip(traj.x, traj.u)):
        q, v = xk[:_NQ], xk[_NQ:]
        a_ref = ref_model.acceleration(q, v, uk, ref_current)
        mass = model.mass_matrix(q)
        resid = mass @ (model.acceleration(q, v, uk, current) - a_ref)
        jac = mass @ model.linearize(xk, uk, current)[1][model.nv:]
        u_new[k] = np.clip(uk - np.linalg.lstsq(jac, resid, rcond=None)[0], lo, hi)
        left = mass @ (model.acceleration(q, v, u_new[k], current) - a_ref)
        worst = max(worst, float(np.abs(left).max()))
    meta = dict(traj.metadata, feedforward_residual=worst)
    return Trajectory(traj.t.copy(), traj.x.copy(), u_new, metadata=meta, extra=dict(traj.extra))


def position_shrink(estimate, prior_std: float | None):
    """The (3, 3) gain ``G = S0 (S0 + P_w)^-1`` of the plan prior, or None.

    The tracker is fed ``p_plan + G (p_hat - p_plan)`` instead of the estimated position
    ``p_hat``: the mean of the filter's ``N(p_hat, P_w)`` combined with the prior
    ``N(p_plan, S0)``, ``S0 = prior_std^2 I``, that the vehicle is where its tracked plan is
    (the tracker keeps it there).  The adaptive trackers use the fused state for the command
    and for their jobs' snapshots, so a re-plan starts from it too.  ``P_w = R P_pp R'`` is
    the filter's position covariance in the world frame (``P_pp``: the body-frame block of
    ``estimate.cov``, the chart's position error; ``R`` the estimated attitude).  While the
    navigation is far less sure of the position than ``prior_std`` (an unconverged start:
    0.3 m from 1 Hz acoustic fixes of 0.3 m), the tracker does not spend thrust on errors that
    are mostly the estimate's; once the filter has converged (``P_w << S0``) ``G -> I``.
    Measured in docs/control.md ("The plan prior"); :func:`prior_conflict` says when the
    prior contradicts the estimate.

    None (the estimate as it is) when ``prior_std`` is None, the estimate has no covariance,
    its first three error components are not the position (``estimate.names``), or the
    position is known to within a tenth of ``prior_std`` (``trace P_pp <= 0.01 prior_std^2``,
    every axis' gain above 0.99: exact-state and full-state scenarios are left as they were).
    """
    cov = getattr(estimate, "cov", None)
    if prior_std is None or cov is None or tuple(estimate.names[:3]) != ("px", "py", "pz"):
        return None
    s0 = prior_std * prior_std
    if float(cov[0, 0] + cov[1, 1] + cov[2, 2]) <= _PRIOR_NEGLIGIBLE * s0:
        return None  # every axis' gain >= 1 / (1 + 0.01): the estimate as is (exact-state scenarios bit for bit)
    rot = quat_to_matrix(estimate.x[3:7])
    p_w = rot @ cov[:3, :3] @ rot.T
    try:
        gain = s0 * np.linalg.inv(s0 * _EYE3 + 0.5 * (p_w + p_w.T))
    except np.linalg.LinAlgError:  # a covariance that is not one: the estimate as is
        return None
    return gain if math.isfinite(float(gain.sum())) else None


def prior_conflict(gain, prior_std: float, offset) -> float:
    """The plan prior's conflict statistic ``d^2 = e' (S0 + P_w)^-1 e`` of the offset
    ``e = p_hat - p_plan`` (3,) [m, world], from the gain ``G = S0 (S0 + P_w)^-1`` of
    :func:`position_shrink` (so ``(S0 + P_w)^-1 = G / prior_std^2``).

    If the vehicle is on its plan to within the prior (true offset ~ ``N(0, S0)``) and the
    filter is consistent (its error ~ ``N(0, P_w)``), ``e ~ N(0, S0 + P_w)`` and ``d^2`` is
    chi-square with 3 degrees of freedom: a value beyond its upper quantile says the vehicle
    is off its plan, not that the estimate is unsure (the prior-data conflict test of
    Bayesian model checking, e.g. Evans & Moshonov 2006)."""
    e = np.asarray(offset, dtype=float)
    return float(e @ gain @ e) / (prior_std * prior_std)


def _relative_change(a, b) -> float:
    """``max |b - a| / max(|a|, 1e-3)`` over the entries of two parameter values (floats, the
    filter's scalars, without numpy; or arrays)."""
    if isinstance(a, float) and isinstance(b, float):
        return abs(b - a) / max(abs(a), 1e-3)
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return float(np.max(np.abs(b - a) / np.maximum(np.abs(a), 1e-3)))


def _rk4(model, x, u, dt: float, current):
    """One RK4 step of ``model`` on the chart: the plant's integrator
    (:func:`~deepleng_ctrl.model.dynamics.rk4_chart`), for predictions."""
    nq = model.nq
    q, v = rk4_chart(model.model, x[:nq], x[nq:], dt, lambda qs, vs: acceleration(model, qs, vs, u, current))
    return np.concatenate([q, v])


def _compiled_step_or_none(vehicle):
    """:func:`~.nmpc_model.compiled_step` of ``vehicle`` behind a buffer, or None when it cannot
    be compiled (no C compiler: the roll-outs then use :func:`_rk4`)."""
    from .nmpc_model import BufferedFunction, compiled_step

    try:
        return BufferedFunction(compiled_step(vehicle))
    except RuntimeError:
        return None


def _law(tv: TVLQR, t: float, x) -> np.ndarray:
    """TVLQR's input ``u_ff - K e`` without touching its ``info`` (safe from another thread)."""
    k, _, u_ff, e = tv._reference_and_error(t, x)
    return u_ff - tv.K[k] @ e


# ---------------------------------------------------------------------------- the worker
class LatencyWorker:
    """One background job at a time, usable at ``t_request + max(latency, compute time)``.

    See the module docstring ("Charged latency").  ``submit`` starts a job at simulated time
    ``t_request``; ``poll(t)`` returns its result at the first ``t`` where it is usable
    (once), else None.

    Parameters
    ----------
    latency : the charged budget ``L`` [s] (>= 0).
    realtime : simulated time is wall-clock time (on the vehicle, ``bench_adaptive``):
        ``poll`` never waits; a job not finished at ``t_request + L`` is an overrun and is
        used once it has finished.  False (simulation, faster than real time): ``poll``
        waits for a job at ``t_request + L`` so that its compute time is known and the run
        reproducible.

    While a job runs, the interpreter's thread switch interval is 0.5 ms instead of 5 ms, so
    that the control thread gets the GIL back sooner when the job is in Python code (IPOPT
    itself runs without the GIL).  A lower OS priority for the worker was tried and made it
    worse on a loaded single core: a preempted low-priority thread holding the GIL blocks
    the control thread (priority inversion).

    Attributes
    ----------
    stats : ``jobs`` (list of dicts: ``t_request``, ``t_usable``, ``compute_time`` [s, the
        worker thread's CPU time], ``wall_time`` [s], ``overrun`` (compute time > L),
        ``error``), ``overruns``, ``sim_wait`` [s] (wall time the simulation waited for
        jobs, see the module docstring).
    """

    def __init__(self, latency: float, realtime: bool = False):
        self.realtime = bool(realtime)
        latency = float(latency)
        if not math.isfinite(latency) or latency < 0.0:
            raise ValueError(f"latency must be >= 0 s, got {latency}")
        self.latency = latency
        self._pool: ThreadPoolExecutor | None = None
        self._future = None
        self._t_request = 0.0
        self.last_wait = 0.0  # [s] the wait of the last poll
        self.reset_stats()

    def reset_stats(self) -> None:
        self.stats = {"jobs": [], "overruns": 0, "sim_wait": 0.0}

    @property
    def busy(self) -> bool:
        return self._future is not None

    def submit(self, fn, t_request: float) -> None:
        """Run ``fn()`` in the worker thread from simulated time ``t_request`` [s]."""
        if self._future is not None:
            raise RuntimeError("LatencyWorker.submit: a job is still running")
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="deepleng-adapt")

        def timed():
            c0, w0 = time.thread_time(), time.perf_counter()
            try:
                return fn(), None, time.thread_time() - c0, time.perf_counter() - w0
            except Exception as exc:  # reported in the job record, never swallowed silently
                return None, f"{type(exc).__name__}: {exc}", time.thread_time() - c0, time.perf_counter() - w0
            finally:
                _job_ended()

        self._t_request = float(t_request)
        _job_started()
        try:
            self._future = self._pool.submit(timed)
        except BaseException:
            _job_ended()
            raise

    def poll(self, t: float):
        """The job's result if it is usable at simulated time ``t`` [s] (else None); a job
        that raised is recorded (``error``) and yields None."""
        fut = self._future
        self.last_wait = 0.0
        if fut is None or t < self._t_request + self.latency - 1e-9:
            return None
        if not fut.done():
            if self.realtime:
                return None  # never wait in real time: an overrun, used once it is done
            w0 = time.perf_counter()
            fut.result()  # the simulation waits (faster than real time); see the module docstring
            self.last_wait = time.perf_counter() - w0
            self.stats["sim_wait"] += self.last_wait
        result, error, cpu, wall = fut.result()
        spent = wall if self.realtime else cpu
        if t < self._t_request + spent - 1e-9:
            return None  # an overrun: usable only once its compute time has passed
        self._future = None
        overrun = spent > self.latency
        self.stats["overruns"] += int(overrun)
        self.stats["jobs"].append({"t_request": self._t_request, "t_usable": float(t), "compute_time": cpu,
                                   "wall_time": wall, "overrun": overrun, "error": error})
        return None if error else result

    def drain(self) -> None:
        """Wait for a running job and discard it (between runs)."""
        if self._future is not None:
            self._future.result()
            self._future = None

    def close(self) -> None:
        self.drain()
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None


#: what a job can report about its re-plan, each kept in ``stats`` as a list under the plural
PLAN_RECORDS = ("rejected_plan", "retried_plan", "best_effort_plan")


def _failure(t_request: float, exc: Exception) -> dict:
    """The record of a re-plan that failed (a PlanningError carries IPOPT's status)."""
    return {"t_request": t_request, "status": getattr(exc, "status", type(exc).__name__), "message": str(exc)[:300]}


# ---------------------------------------------------------------------------- the trackers
class AdaptiveTracker:
    """The shared machinery of :class:`AdaptiveTVLQR` and :class:`AdaptiveQPTracker`
    (module docstring); subclasses say how a tracker is synthesized (``_synthesize``).

    Parameters
    ----------
    vehicle : Vehicle, the nominal model (with the plant's actuator limits).
    traj : Trajectory, the reference (planned with ``vehicle`` and its metadata's current).
    dt : control period [s].
    tracker : the non-adaptive tracker of ``traj`` for the nominal model, to reuse (built
        if None).
    replan : re-plan the rest of the maneuver in the worker (item 3).
    latency : charged latency budget ``L`` of a job [s]; default 1.0 (1.5 until the roll-outs
        kept the joint stops: docs/control.md, "Physical starts").
    replan_period : time between re-plan requests [s].
    min_remaining : no re-plan when less than this is left of the maneuver [s].
    knots : knots of a re-plan.
    blend_time : bumpless-transfer time [s] (0 = switch at once).
    current_tolerance : [m/s], param_tolerance : relative; an estimate that moved further
        than this from the one the running tracker was built for triggers a job.
    final_position_weight : soft final-position weight of a re-plan [1/m^2].
    max_plan_miss : [m] a re-plan whose own end misses the reference's final position by
        more than this is not adopted (counted in ``stats["rejected_plans"]``): the job
        re-synthesizes the tracker of the rest of the tracked plan on the estimated model
        instead.  Such a plan fails the maneuver by construction when followed, while the
        feedback on the old plan keeps the limits' full authority and can still catch up
        (europa pole balancing, tuning seed 15: every re-plan from 3 s on ended 2.3-2.8 m
        short at 63 N, the NMPC on the original reference ended within 0.5 m at 70 N).
    retry_margin : a re-plan that misses by more than ``max_plan_miss`` is solved once more
        with this fraction of the limits (warm-started from the first; both solves are
        charged to the job) and adopted if that one ends within ``max_plan_miss``
        (``stats["retried_plans"]``); None: no retry; at least ``replan_margin``.  Default 1.0: a goal that only the
        full authority reaches is flown on the limits rather than missed by construction
        (``docs/control.md``, "Re-plans on the full limits").
    best_effort : when the re-plan and its retry both miss by more than ``max_plan_miss``,
        adopt the closer of the two anyway if it ends at least ``max_plan_miss`` nearer the
        goal than the running tracker is predicted to (its TVLQR law, inputs clipped, rolled
        out on the estimated model from the predicted state to the reference's end;
        ``stats["best_effort_plans"]``, with ``keep_miss`` that prediction).  The rule above
        assumed that the running tracker, with the limits' full authority, can still catch
        up; this checks it (``docs/control.md``, "Best-effort re-plans").
    replan_margin : fraction of the plant's thrust, thruster-angle and rate limits a re-plan
        may use (the rest is left to the feedback); at least the reference's own margins
        (``metadata["plan_margin"]``, ``["thrust_margin"]``).  Not the reference's planning margins:
        the re-plan knows the current, which can need more thrust than the reference's
        margin allowed (a 0.1 m/s head current on the quarter helix: 59 N of 52.5).
    replan_max_iter : IPOPT's iteration cap of a re-plan.  The re-plans that converged took 8-51
        iterations (0.07-0.32 s; europa, tuning seeds), the infeasible ones were detected after
        26-260 (up to 1.9 s, a job then overran its budget): the cap bounds a job's compute
        time, and a plan that needs more is treated as failed (``docs/control.md``, "Bounded
        jobs").
    plan_prior_std : [m] the plan prior's standard deviation (:func:`position_shrink`): the
        estimated position is fused with the tracked plan's before the command and the jobs
        use it, so that the tracker does not brake or steer on position errors the filter is
        still unsure of (europa's unconverged start); None: the estimate as it is.  Default
        0.2 m (tuning seeds, docs/control.md "The plan prior").
    plan_prior_gate : probability of the conflict test (:func:`prior_conflict`): when the
        estimated offset from the tracked plan is beyond this chi-square quantile (3 degrees
        of freedom), the vehicle really is off its plan and the prior is dropped until a
        re-plan requested since then is adopted (``stats["prior_conflicts"]``: the times
        [s]); a plan made from the estimate is consistent with it again.  Default 0.99
        (``recovery_europa``, tuning seeds: docs/control.md "The plan prior").  None: never
        dropped.
    realtime : see :class:`LatencyWorker` (True when simulated time is wall-clock time).
    oracle : this instance is meant to be fed the truth (named ``*_oracle``; the simulator
        hands it the :class:`~deepleng_ctrl.estimation.OracleObserver`'s estimate).

    Attributes
    ----------
    stats : counters since ``reset()``: ``rejected_estimates``, ``held_steps``, ``adopted``
        (trackers switched to), ``replans`` (adopted re-plans), ``replan_failures`` (with
        ``failures``: their statuses), ``rejected_plans`` (request time, ``t_a`` and end miss
        [m] of each re-plan not adopted, see ``max_plan_miss``; ``retry_miss`` or
        ``retry_status`` of its retry and ``keep_miss``), ``retried_plans`` (the same of each retry
        adopted, with the first plan's ``first_miss``), ``best_effort_plans`` (each plan adopted
        by ``best_effort``: its ``miss``, ``first_miss``, ``keep_miss``), ``prior_conflicts`` (the
        times [s] the plan prior was dropped, see ``plan_prior_gate``), plus the worker's ``jobs``,
        ``overruns``, ``sim_wait``.
    info : the inner tracker's info of the last call plus ``plan`` (number of trackers
        adopted so far), ``blend`` (weight of the bumpless term) and ``sim_wait`` [s] (the
        simulation's wait for the worker in this step's ``adapt``, which the loop leaves
        out of the control time).
    """

    needs_estimator = True
    name = "adaptive"
    #: the tracker takes the estimate's current and factors every step itself (the NMPC's
    #: parameters): a job without a new plan changes nothing and adopts no tracker
    live_params = False

    def __init__(self, vehicle, traj: Trajectory, dt: float = 0.05, *, tracker=None, replan: bool = True,
                 latency: float = 1.0, replan_period: float = 2.0, min_remaining: float = 2.0, knots: int = 20,
                 blend_time: float = 0.5, current_tolerance: float = 0.01, param_tolerance: float = 0.03,
                 final_position_weight: float = 1e4, replan_margin: float = 0.9, oracle: bool = False,
                 realtime: bool = False, max_plan_miss: float = 0.25, retry_margin: float | None = 1.0,
                 best_effort: bool = True, replan_max_iter: int = 100, plan_prior_std: float | None = 0.2,
                 plan_prior_gate: float | None = 0.99):
        for what, val in (("replan_period", replan_period), ("min_remaining", min_remaining),
                          ("blend_time", blend_time), ("current_tolerance", current_tolerance),
                          ("param_tolerance", param_tolerance), ("final_position_weight", final_position_weight),
                          ("max_plan_miss", max_plan_miss)):
            check_positive(val, what, allow_zero=True)
        if plan_prior_std is not None:
            check_positive(plan_prior_std, "plan_prior_std", "m", note=" (or None)")
        check_integer(knots, "knots", 3)
        check_integer(replan_max_iter, "replan_max_iter", 1)
        dt = check_positive(dt, "dt", "s")
        if tracker is not None and abs(float(getattr(tracker, "dt", dt)) - dt) > 1e-12:
            raise ValueError(f"tracker.dt = {tracker.dt} differs from dt = {dt}: one control grid for both")
        self.vehicle, self.reference, self.dt = vehicle, traj, dt
        self.replan, self.knots = bool(replan), int(knots)
        self.replan_period, self.min_remaining = float(replan_period), float(min_remaining)
        self.blend_time, self.final_position_weight = float(blend_time), float(final_position_weight)
        self.current_tolerance, self.param_tolerance = float(current_tolerance), float(param_tolerance)
        self.oracle = bool(oracle)
        self.max_plan_miss = float(max_plan_miss)
        if not 0.0 < float(replan_margin) <= 1.0:
            raise ValueError(f"replan_margin must be in (0, 1], got {replan_margin}")
        self.replan_margin = float(replan_margin)
        if retry_margin is not None and not self.replan_margin <= float(retry_margin) <= 1.0:
            raise ValueError(f"retry_margin must be None or in [replan_margin, 1] = [{self.replan_margin}, 1] "
                             f"(a retry allows more than the first solve), got {retry_margin}")
        self.retry_margin = None if retry_margin is None else float(retry_margin)
        self.best_effort = bool(best_effort)
        self.plan_prior_std = None if plan_prior_std is None else float(plan_prior_std)
        if plan_prior_gate is not None and not 0.0 < float(plan_prior_gate) < 1.0:
            raise ValueError(f"plan_prior_gate must be None or a probability in (0, 1), got {plan_prior_gate}")
        self.plan_prior_gate = None if plan_prior_gate is None else float(plan_prior_gate)
        self._conflict_bound = None if plan_prior_gate is None else float(chi2.ppf(self.plan_prior_gate, 3))
        if oracle:
            self.name = f"{self.name}_oracle"
        self._ref_current = vehicle.check_current(traj.metadata.get("current"))
        self._base = tracker if tracker is not None else self._synthesize(vehicle, traj, None)
        self._worker = LatencyWorker(latency, realtime)
        self._models: OrderedDict = OrderedDict()  # params key -> Vehicle
        self._lock = threading.Lock()  # guards the model cache (main thread and worker)
        goal_spec = (traj.metadata.get("maneuver_spec") or {}).get("goal") or {}
        self._goal_orientation = goal_spec.get("quaternion") is not None
        self._u_box = None  # (u_lower, u_upper) told by set_input_limits, or None: the vehicle's
        self._limits_changed = False
        self._planner = None
        self._step_fun = None
        self._joint_stops = joint_stops(vehicle.limits)  # the plant's, for the roll-outs
        if self.replan:  # built now, not charged to a run; the estimate's factors are its parameters
            from ..planning.planner import Planner

            self._planner = Planner(vehicle, self.knots, "trapezoidal", goal_orientation=self._goal_orientation,
                                    ipopt_options={"max_iter": int(replan_max_iter)})
            self._step_fun = _compiled_step_or_none(vehicle)
        self.reset()

    # ------------------------------------------------------------------ subclass hooks
    def _synthesize(self, model, traj: Trajectory, current, params=None):
        """The non-adaptive tracker of ``traj`` on ``model`` with ``current`` (``model`` is
        ``vehicle.modified(**params)``; ``params`` None for the nominal model)."""
        raise NotImplementedError

    @staticmethod
    def _tvlqr_of(tracker) -> TVLQR:
        return getattr(tracker, "tvlqr", tracker)

    # ------------------------------------------------------------------ protocol
    @property
    def latency(self) -> float:
        return self._worker.latency

    def reset(self) -> None:
        """Back to the nominal tracker of the reference; forget the estimate, the counters and
        a box told by :meth:`set_input_limits` (a new run starts with the vehicle's limits)."""
        self._worker.drain()
        self._worker.reset_stats()
        self._u_box, self._limits_changed = None, False
        self._inner, self._tracked = self._base, self.reference
        # the plan the tracked reference comes from and the model it was planned on:
        # (trajectory, Vehicle.modified keywords, current); a segment's feedforward is made
        # consistent with the estimate from it, not from the last segment's inputs
        self._plan = (self.reference, {}, self._ref_current)
        self._inner.reset()
        self._built_for = ({}, np.zeros(3) if self._ref_current is None else self._ref_current.copy())
        self._estimate = None
        self._shrink = None  # (3, 3) world gain of the plan prior (position_shrink), None: the estimate as is
        self._conflict_t = None  # [s] when the prior contradicted the estimate (prior_conflict); None: no
        # conflict since the last plan made after one
        self._last_request = -math.inf
        self._u_prev = None
        self._blend = None  # (t_switch, du) of the bumpless transfer
        self._pending_blend = False
        self.info: dict = {}
        self.stats = {"rejected_estimates": 0, "held_steps": 0, "adopted": 0, "replans": 0, "replan_failures": 0,
                      **{f"{key}s": [] for key in PLAN_RECORDS}, "failures": [], "prior_conflicts": [],
                      **self._worker.stats}

    def adapt(self, estimate) -> bool:
        """Take an estimate (see the module docstring); False if it was rejected."""
        why = check_estimate(estimate, self.vehicle.nx)
        if why:
            self.stats["rejected_estimates"] += 1
            self.stats["last_rejection"] = why
            return False
        self._shrink = None if self._prior_dropped else position_shrink(estimate, self.plan_prior_std)
        if self._shrink is not None:
            t_e = float(estimate.t)
            p_plan = self._tracked.position(t_e)
            if (self._conflict_bound is not None and prior_conflict(
                    self._shrink, self.plan_prior_std, np.asarray(estimate.x[:3], dtype=float) - p_plan)
                    > self._conflict_bound):
                self._shrink, self._conflict_t = None, t_e  # off its plan: the estimate as it is
                self.stats["prior_conflicts"].append(t_e)
            else:  # the jobs' snapshots too: a re-plan starts from the fused position
                # (fused with the plan tracked so far; the command, after an adoption below, with the new one)
                estimate = dataclasses.replace(estimate, x=self._with_plan_prior(t_e, estimate.x, p_plan))
        self._estimate = estimate
        t = float(estimate.t)
        result = self._worker.poll(t)
        if result is not None:
            self._adopt(result)
        self._sync_stats()
        if not self._worker.busy and self._job_due(t, estimate):
            self._request(t, estimate)
        return True

    def set_input_limits(self, u_lower, u_upper) -> None:
        """The inputs may only use ``u_lower <= u <= u_upper`` ((3,) each; e.g. a derated
        thruster that reports its limit, ``Scenario.thrust_limit_reported``) from now on: the
        running tracker is told at once if it can use it (the QP tracker), every tracker a job
        synthesizes is told, re-plans use the box's thrust limit (times the re-plan margin),
        and a job is requested at the next :meth:`adapt` (a re-plan of the rest of the
        maneuver under the new limit).  :meth:`reset` (a new run) forgets it, as the QP
        tracker's and the NMPC's do; an adopted tracker is reset first, then told."""
        from .qp_tracker import check_input_box

        lo, hi = check_input_box(u_lower, u_upper, _NU)
        old_lo, old_hi = self._u_box or (self.vehicle.limits.u_lower, self.vehicle.limits.u_upper)
        if np.array_equal(lo, old_lo) and np.array_equal(hi, old_hi):
            return  # nothing changed (the loop tells the full box at a run's start)
        self._u_box = (lo, hi)
        self._limits_changed = True
        self._tell_limits(self._inner)

    def _tell_limits(self, tracker) -> None:
        """Hand the told box (if any) to ``tracker`` if it can use one."""
        tell = getattr(tracker, "set_input_limits", None)
        if self._u_box is not None and tell is not None:
            tell(*self._u_box)

    def __call__(self, t: float, x) -> np.ndarray:
        """``u (3,)`` for the estimated state ``x (17,)`` at time ``t`` [s]."""
        x = np.asarray(x, dtype=float)
        if not np.isfinite(x).all():
            self.stats["held_steps"] += 1
            u = np.zeros(_NU) if self._u_prev is None else self._u_prev.copy()
            self.info = {"held": True, "plan": self.stats["adopted"]}
            return u
        if self._shrink is not None:  # fused with the plan the inner tracker follows now
            x = self._with_plan_prior(t, x)
        u = np.asarray(self._inner(t, x), dtype=float)
        if self._pending_blend:
            self._pending_blend = False
            if self._u_prev is not None and self.blend_time > 0.0:
                self._blend = (float(t), self._u_prev - u)
        weight = 0.0
        if self._blend is not None:
            weight = 1.0 - (float(t) - self._blend[0]) / self.blend_time
            if weight > 0.0:
                u = u + weight * self._blend[1]
            else:
                self._blend, weight = None, 0.0
        self._u_prev = u.copy()
        self.info = {**dict(getattr(self._inner, "info", {}) or {}), "plan": self.stats["adopted"], "blend": weight,
                     "sim_wait": self._worker.last_wait}
        return u

    # ------------------------------------------------------------------ internals
    @property
    def _prior_dropped(self) -> bool:
        """The plan prior contradicted the estimate and no plan made since has been adopted."""
        return self._conflict_t is not None

    def _with_plan_prior(self, t: float, x, p_plan=None) -> np.ndarray:
        """``x`` with its position fused with the tracked plan's (:func:`position_shrink`);
        ``p_plan`` the plan's position at ``t`` if already interpolated."""
        x = np.array(x, dtype=float)
        if p_plan is None:
            p_plan = self._tracked.position(t)
        x[:3] = p_plan + self._shrink @ (x[:3] - p_plan)
        return x

    def _sync_stats(self) -> None:
        self.stats.update(jobs=self._worker.stats["jobs"], overruns=self._worker.stats["overruns"],
                          sim_wait=self._worker.stats["sim_wait"])

    def _moved(self, estimate) -> bool:
        params, current = self._built_for
        if float(np.abs(np.asarray(estimate.current, dtype=float) - current).max()) > self.current_tolerance:
            return True
        new = estimate.params or {}
        for key in set(params) | set(new):
            default = 1.0 if key.endswith("_scale") else 0.0
            if _relative_change(params.get(key, default), new.get(key, default)) > self.param_tolerance:
                return True
        return False

    def _grid_time(self, t: float) -> float:
        """The first control-grid time ``t0 + k dt`` at or after ``t``."""
        t0 = self.reference.t0
        return t0 + math.ceil((t - t0) / self.dt - 1e-9) * self.dt

    def _job_due(self, t: float, estimate) -> bool:
        t_a = self._grid_time(t + self.latency)
        if t_a + self.dt >= self.reference.tf:
            return False  # nothing left to re-synthesize
        can_plan = self.replan and self.reference.tf - t_a >= self.min_remaining
        periodic = can_plan and t - self._last_request >= self.replan_period - 1e-9
        return periodic or self._limits_changed or self._moved(estimate)

    def _request(self, t: float, estimate) -> None:
        self._last_request = t
        snapshot = {"t": t, "x": np.array(estimate.x, dtype=float), "current": np.array(estimate.current, dtype=float),
                    "params": dict(estimate.params or {}), "inner": self._inner, "tracked": self._tracked,
                    "plan": self._plan, "t_a": self._grid_time(t + self.latency), "u_box": self._u_box}
        self._limits_changed = False
        self._worker.submit(lambda: self._job(snapshot), t)

    def _adopt(self, result: dict) -> None:
        self._built_for = (result["params"], result["current"])
        if result.get("failure"):
            self.stats["replan_failures"] += 1
            self.stats["failures"].append(result["failure"])
        for key in PLAN_RECORDS:
            if result.get(key):
                self.stats[f"{key}s"].append(result[key])
        if result["tracker"] is None:  # no new plan, and the running tracker follows the estimate itself
            return
        self._inner, self._tracked, self._plan = result["tracker"], result["reference"], result["plan"]
        if self._prior_dropped and result.get("replanned") and result.get("t_request", -math.inf) >= self._conflict_t:
            # a plan made from the (unfused) estimate after the conflict: the prior is tested again.
            # Not a tracker re-synthesized on the old path (a re-plan rejected or not asked for),
            # nor a plan from a snapshot fused before the conflict (it starts partway off)
            self._conflict_t = None
        self._inner.reset()
        self._tell_limits(self._inner)
        self._pending_blend = True
        self.stats["adopted"] += 1
        if result.get("replanned"):
            self.stats["replans"] += 1

    def _model(self, params: dict):
        key = tuple(sorted((k, tuple(np.atleast_1d(np.asarray(v, dtype=float)).round(9))) for k, v in params.items()))
        with self._lock:
            model = self._models.get(key)
            if model is None:
                # always a private copy: Vehicle.dynamics works in the vehicle's pinocchio
                # Data, and the simulator may step a plant that is ``self.vehicle`` itself
                model = self.vehicle.modified(**params)
                self._models[key] = model
                while len(self._models) > 8:
                    self._models.popitem(last=False)
            return model, key

    def _job(self, snap: dict) -> dict:
        """The worker's job (module docstring); runs in the worker thread."""
        params = quantize_params(snap["params"])
        model, key = self._model(params)
        current = snap["current"] if np.any(snap["current"]) else None
        t_a, ref = snap["t_a"], self.reference
        out = {"params": snap["params"], "current": snap["current"].copy(), "replanned": False, "failure": None,
               "t_request": snap["t"]}
        new_ref = None
        if self.replan and ref.tf - t_a >= self.min_remaining:
            try:
                start = self._predict(model, current, snap, params)
                new_ref = self._replan(model, params, current, snap, start)
                out["replanned"] = True
            except (RuntimeError, ValueError) as exc:  # PlanningError carries IPOPT's status
                out["failure"] = _failure(snap["t"], exc)
            if new_ref is not None and self._plan_miss(new_ref) > self.max_plan_miss:
                new_ref = self._retry_or_reject(model, params, current, snap, start, new_ref, out)
                out["replanned"] = new_ref is not None
        if new_ref is None and self.live_params:  # nothing to re-synthesize: keep the running tracker
            out["tracker"], out["reference"] = None, snap["tracked"]
            return out
        if new_ref is None:  # the rest of the tracked plan, its feedforward that of the estimated plant
            plan, plan_params, plan_current = out["plan"] = snap["plan"]
            new_ref = consistent_feedforward(model, remaining(plan, t_a), current, self._model(plan_params)[0],
                                             plan_current)
        else:  # planned on the nominal vehicle with the estimate's factors (_plan_params)
            out["plan"] = (new_ref, self._plan_params(params), current)
        out["reference"] = new_ref
        out["tracker"] = self._synthesize(model, new_ref, current, params)
        return out

    def _goal_miss(self, x) -> float:
        """[m] distance of the state ``x``'s position from the reference's final position."""
        return float(np.linalg.norm(x[:3] - self.reference.x[-1, :3]))

    def _plan_miss(self, plan: Trajectory) -> float:
        """[m] distance of a plan's end from the reference's final position."""
        return self._goal_miss(plan.x[-1])

    def _retry_or_reject(self, model, params, current, snap, start, plan, out):
        """A re-plan ``plan`` that ends off the goal: solved again with ``retry_margin`` of the
        limits (when that allows more than the first solve did) and that one returned if it
        ends within ``max_plan_miss``; else the closer of the two if ``best_effort`` finds it
        clearly closer than the running tracker's predicted end (:meth:`_keep_miss`); else
        None, the rejection recorded in ``out``."""
        t_a, miss = snap["t_a"], self._plan_miss(plan)
        rejected = {"t_request": snap["t"], "t_a": t_a, "miss": miss}
        if self.retry_margin is not None and self._margins(self.retry_margin) != self._margins(self.replan_margin):
            try:
                retry = self._replan(model, params, current, snap, start, margin=self.retry_margin,
                                     warm=Trajectory(plan.t - t_a, plan.x, plan.u))
            except (RuntimeError, ValueError) as exc:
                rejected["retry_status"] = _failure(snap["t"], exc)["status"]
            else:
                retry_miss = self._plan_miss(retry)
                if retry_miss <= self.max_plan_miss:
                    out["retried_plan"] = {"t_request": snap["t"], "t_a": t_a, "miss": retry_miss,
                                           "first_miss": miss}
                    return retry
                rejected["retry_miss"] = retry_miss
                if retry_miss < miss:
                    plan, miss = retry, retry_miss
        keep = self._keep_miss(model, current, snap, start, params) if self.best_effort else None
        if keep is not None:
            rejected["keep_miss"] = keep
            if miss + self.max_plan_miss <= keep:  # clearly closer than the running tracker gets
                out["best_effort_plan"] = {"t_request": snap["t"], "t_a": t_a, "miss": miss, "keep_miss": keep,
                                           "first_miss": rejected["miss"]}
                return plan
        out["rejected_plan"] = rejected  # followed, it would miss by construction: keep the tracked plan
        return None

    def _keep_miss(self, model, current, snap, start, params=None) -> float | None:
        """[m] where the running tracker is predicted to end: its TVLQR law (inputs clipped to
        the box) rolled out on the estimated model from the predicted state at ``t_a`` to the
        reference's end (4 RK4 steps per control period, as :meth:`_predict`: one step was
        unstable on the thruster joints), the end's distance from the goal; None if the
        roll-out fails (then nothing is adopted on its account)."""
        tv = self._tvlqr_of(snap["inner"])
        try:
            x = self._rollout(model, current, tv, snap["t_a"], start[0], self.reference.tf, snap["u_box"], 4,
                              params=params)
        except (ValueError, FloatingPointError):  # a diverging roll-out (non-finite state)
            return None
        miss = self._goal_miss(x)
        return miss if math.isfinite(miss) else None

    def _replan(self, model, params, current, snap, start, *, margin=None, warm=None) -> Trajectory:
        """Plan from the predicted state at ``t_a`` (``start`` = ``(x_a, u_a)`` of
        :meth:`_predict`) to the reference's end (module docstring), within ``margin``
        (default ``replan_margin``) of the limits, warm-started from ``warm`` (times from
        ``t_a``; default the rest of the tracked plan)."""

        t_a, ref = snap["t_a"], self.reference
        x_a, u_a = start
        man = self._replan_maneuver(x_a, t_a, current, snap["u_box"], margin=margin)
        planner = self._planner
        tracked = snap["tracked"]
        if warm is None and t_a < tracked.tf:
            warm = remaining(tracked, t_a)
            warm = Trajectory(warm.t - t_a, warm.x, warm.u)
        box = man.limits.resolve(model.limits)
        u0 = np.clip(u_a, box.u_lower, box.u_upper)
        # the first knot's joint torques from the tracked plan's feedforward, not the law's: a
        # thruster joint weighs 0.013 kg m^2, so a feedback torque of a few N m fixed at the
        # first knot is ~480 rad/s^2 there, and the trapezoidal rule can only keep the rates
        # inside their bounds by alternating the torque's sign at every later knot (+-6 N m
        # on all 19 intervals of a 1.1 s knot spacing, the NMPC of that plan ill-conditioned:
        # docs/control.md, "Ringing re-plans"); the command's jump is the blend's to spread
        u0[1:] = np.clip(tracked.input(t_a)[1:], box.u_lower[1:], box.u_upper[1:])
        plan = planner.solve(man, warm_start=warm, validate_result=False, initial_input=u0,
                             params=self._plan_params(params))
        meta = dict(plan.metadata, replanned_at=t_a, reference=ref.metadata.get("maneuver"))
        return Trajectory(plan.t + t_a, plan.x, plan.u, metadata=meta, extra=dict(plan.extra))

    def _plan_params(self, params: dict) -> dict:
        """The re-planning NLP's parameters from ``Vehicle.modified`` keywords: the added-mass,
        damping and buoyancy factors (a fluid density folded into the buoyancy factor, which
        is all it changes).  A CG shift is not an NLP parameter: the plan is made without it
        (the tracker's model has it)."""
        from ..planning.planner import HYDRO_FACTORS

        out = {k: float(params[k]) for k in HYDRO_FACTORS if k in params}
        rho = params.get("fluid_density")
        if rho is not None:
            out["buoyancy_scale"] = out.get("buoyancy_scale", 1.0) * float(rho) / self.vehicle.hydro.fluid_density
        return out

    def _predict(self, model, current, snap, params=None):
        """The state at ``t_a`` and the command there: the running tracker's TVLQR law
        rolled out on the estimated model from the estimate (RK4, 4 steps per period)."""
        tv = self._tvlqr_of(snap["inner"])
        x = self._rollout(model, current, tv, snap["t"], snap["x"], snap["t_a"], snap["u_box"], 4, params=params)
        return x, _law(tv, snap["t_a"], x)

    def _rollout(self, model, current, tv, t: float, x, t_end: float, u_box, substeps: int, *, params=None):
        """The state at ``t_end``: ``tv``'s law, clipped to ``u_box`` (or the model's limits),
        held over each control period and integrated with ``substeps`` RK4 steps of
        :meth:`_stepper` (``params``: the ``Vehicle.modified`` keywords of ``model``, None if
        unknown), with the plant's thruster-angle stops and rate clamps within each step
        (:func:`~deepleng_ctrl.model.dynamics.integrate_joint_limits`, as the simulator's plant):
        the clipped TVLQR law alone drove the joints to 0.8-1.7 rad against 0.52 rad stops and
        rates of 2.2 rad/s against 1.43, and every re-plan from such a start was infeasible
        (europa, the fast climb, tuning seed 14; docs/control.md "Physical starts")."""
        lo, hi = u_box or (model.limits.u_lower, model.limits.u_upper)
        stops = self._joint_stops
        rk4 = self._stepper(model, params, current)
        while t < t_end - 1e-9:
            step = min(self.dt, t_end - t)
            u = np.clip(_law(tv, t, x), lo, hi)
            h = step / substeps
            for _ in range(substeps):
                x_old, x = x, rk4(x, u, h)  # a new array: the caller's state is never touched
                integrate_joint_limits(x_old[:9], x_old[9:], x[:9], x[9:], h, *stops)
            t += step
        return x

    def _stepper(self, model, params, current):
        """One RK4 step ``(x, u, h) -> x_next`` of ``model = vehicle.modified(**params)`` in
        ``current``: the compiled shooting map of the NMPC
        (:func:`~.nmpc_model.compiled_step`, the same RK4, tested equal to 1e-12; ~25x faster
        than four ``Vehicle.dynamics`` calls) with the parameter vector of ``params`` when
        those are its parameters, else :func:`_rk4` (a CG shift, no compiled map, ``params``
        None).  Raises ValueError on a non-finite state, as ``Vehicle.dynamics`` does.  Not
        thread safe: only the worker's job calls it."""
        fun = self._step_fun
        p = None
        if fun is not None and params is not None:
            from .nmpc_model import params_vector

            try:
                p = params_vector(self.vehicle, current, params)
            except ValueError:  # not a parameter of the compiled map (a CG shift): p stays None
                pass
        if p is None:
            return lambda x, u, h: _rk4(model, x, u, h, current)
        args = fun.args
        args[3][:] = p

        def step(x, u, h):
            args[0][:] = x
            args[1][:] = u
            args[2][0] = h
            out = fun.evaluate()[0].copy()
            if not math.isfinite(float(out.sum())):
                raise ValueError(f"the roll-out's state has non-finite entries: {out}")
            return out

        return step

    def _margins(self, margin: float) -> tuple[float, float]:
        """``(angle and rate, thrust)`` fractions of the limits a re-plan within ``margin``
        uses: never less than the reference itself used (a reference planned to the full
        limits cannot be re-planned within 0.9 of them: pole balancing, combined, seed 1000:
        the plans ended 0.5 m short)."""
        meta = self.reference.metadata
        return (max(margin, float(meta.get("plan_margin") or 0.0)),
                max(margin, float(meta.get("thrust_margin") or 0.0)))

    def _replan_maneuver(self, x_a, t_a: float, current, u_box=None, *, margin=None):
        """The re-plan as a :class:`~deepleng_ctrl.planning.maneuvers.Maneuver` within
        ``margin`` (default ``replan_margin``) of the limits (:meth:`_margins`)."""
        from ..planning.maneuvers import Goal, Maneuver, ManeuverLimits, Weights

        ref = self.reference
        spec = ref.metadata.get("maneuver_spec") or {}
        goal_spec = spec.get("goal") or {}
        xf = ref.x[-1]
        # only the final attitude stays a hard goal (if the maneuver fixes it): with the final
        # velocities and thruster angles fixed too, a re-plan into a head current was
        # infeasible even at the full thrust limit (quarter helix, 0.1 m/s), while with the
        # attitude alone it converged in ~11 iterations
        goal = Goal(trim=False, quaternion=xf[3:7] if goal_spec.get("quaternion") is not None else None)
        w = spec.get("weights") or {}
        defaults = Weights()
        weights = Weights(position=0.0, duration=0.0, final_position=self.final_position_weight,
                          input=w.get("input", defaults.input), input_rate=w.get("input_rate", defaults.input_rate),
                          thruster_rate=w.get("thruster_rate", defaults.thruster_rate),
                          thruster_angle=w.get("thruster_angle", defaults.thruster_angle))
        full = self.vehicle.limits
        m_angle, m_thrust = self._margins(self.replan_margin if margin is None else margin)
        thrust = np.asarray(full.thrust, dtype=float)
        if u_box is not None:  # a told (e.g. derated) thrust limit, within the vehicle's
            thrust = np.array([max(thrust[0], u_box[0][0]), min(thrust[1], u_box[1][0])])
        limits = ManeuverLimits(thrust=thrust * m_thrust, angle_lower=full.angle_lower * m_angle,
                                angle_upper=full.angle_upper * m_angle, rate=full.rate * m_angle)
        x0 = np.array(x_a, dtype=float)
        x0[3:7] /= np.linalg.norm(x0[3:7])
        # the start's thruster angles and rates into the re-plan's own limits: a tracker flying
        # on the plant's stops (0.524 rad) starts outside 0.9 of them (0.471 rad), and the NLP
        # with a fixed start outside its bounds is infeasible; the difference (at most 0.05 rad
        # and 0.14 rad/s at the 0.9 margin) is the tracker's to take up
        x0[7:9] = np.clip(x0[7:9], limits.angle_lower, limits.angle_upper)
        x0[15:17] = np.clip(x0[15:17], -limits.rate, limits.rate)
        h = (ref.tf - t_a) / (self.knots - 1)
        box = {}
        if spec.get("box_lower") is not None:  # the maneuver's box, widened to hold the start
            box = {"box_lower": np.minimum(np.asarray(spec["box_lower"], dtype=float), x0[:3] - 0.05),
                   "box_upper": np.maximum(np.asarray(spec["box_upper"], dtype=float), x0[:3] + 0.05)}
        return Maneuver(name=f"{ref.metadata.get('maneuver', 'reference')}_replan", x0=x0, goal=goal,
                        target=xf[:3], limits=limits, knots=self.knots, h_min=h, h_max=h, weights=weights,
                        scheme="trapezoidal", start_trim=False,
                        current=np.zeros(3) if current is None else current, **box)


class AdaptiveTVLQR(AdaptiveTracker):
    """``tvlqr_adaptive``: :class:`~deepleng_ctrl.control.tvlqr.TVLQR` on the estimated plant
    (see :class:`AdaptiveTracker` for the parameters)."""

    name = "tvlqr_adaptive"

    def _synthesize(self, model, traj, current, params=None):
        return TVLQR(model, traj, self.dt, current=current)


class AdaptiveQPTracker(AdaptiveTracker):
    """``mpc_adaptive``: the proxsuite :class:`~deepleng_ctrl.control.qp_tracker.QPTracker` on
    the estimated plant.  ``horizon`` [steps] as the QP tracker's; ``tracker`` may be a
    QPTracker of the reference to reuse.  Other parameters: :class:`AdaptiveTracker`."""

    name = "mpc_adaptive"

    def __init__(self, vehicle, traj, dt: float = 0.05, horizon: int = 20, **kwargs):
        self.horizon = int(horizon)
        super().__init__(vehicle, traj, dt, **kwargs)

    def _synthesize(self, model, traj, current, params=None):
        return _qp_tracker_on(model, traj, self.dt, self.horizon, current)


def _qp_tracker_on(model, traj, dt: float, horizon: int, current):
    """The QP tracker of ``traj`` on ``model`` with ``current`` (and its TVLQR: ``.tvlqr``),
    one linearization along the reference shared by both."""
    from .qp_tracker import QPTracker

    lin = linearize_along(model, traj, dt, extra_steps=horizon, current=current)
    tv = TVLQR(model, traj, dt, current=current, lin=lin)
    return QPTracker(model, traj, dt=dt, horizon=horizon, tvlqr=tv, current=current, lin=lin)


class AdaptiveNMPC(AdaptiveTracker):
    """``nmpc_adaptive``: the real-time-iteration :class:`~deepleng_ctrl.control.nmpc.NMPC` on
    the estimated plant, with the receding-horizon re-planning of :class:`AdaptiveTracker`.

    * Every step the estimate's world current and hydrodynamic factors become the running
      NMPC's parameters (:meth:`NMPC.adapt`, as for the plain ``nmpc`` under an estimator):
      its predictions are those of the estimated plant at once, not only from the next job.
    * A job's tracker is a new NMPC of the job's reference (the re-plan, or the rest of the
      tracked plan) built on the nominal vehicle's compiled model with the estimate's
      parameters (nothing is compiled in the worker), the TVLQR of the estimated model as its
      terminal cost and the QP tracker of the estimated model as its fallback.
    * A CG shift is not an NMPC parameter (it changes the rigid body): the NMPC predicts
      without it; the TVLQR terminal cost and the QP-tracker fallback have it.

    * ``best_effort`` is off by default: its prediction of the running tracker's end uses
      the TVLQR law, which underrates how far the NMPC (with the estimate's parameters every
      step) still catches up.  Measured on the tuning seeds (europa 10-19): seed 14's fast
      climb, predicted 1.0 m off, ended 0.29 m off on the old plan and 0.69 m off on the
      best-effort plan (docs/control.md, "Best-effort re-plans").
    * ``knots`` is 40 by default (:class:`AdaptiveTracker`'s 20 for the others): the NMPC
      follows a plan's interpolation over its 5 s horizon, and at 20 knots over the rest of
      a 10 s climb (0.48 s apart, twice the NMPC's 0.25 s interval) it could not.  On the
      full-limit fast climb (``combined``, seed 1663, where the misses were found) the first
      re-plan's NMPC let the vehicle drift 1.3 m sideways with the current it knew (1.58 m off
      at the end; 0.51 m at 40 knots); tuning seeds 30-49 flew 16 of 20 within 0.5 m at 20
      knots, 18 at 40, and the
      `europa` fast climb (10-21) and helix (10-15) flew the same runs (docs/control.md, "Re-plans the
      NMPC can follow").  A re-plan at 40 knots takes ~1.3-1.8x the compute.

    ``horizon`` [steps] is the fallback QP tracker's; the NMPC uses its defaults (20
    intervals of 0.25 s).  Other parameters: :class:`AdaptiveTracker`.
    """

    name = "nmpc_adaptive"
    #: re-plan knots (class docstring)
    DEFAULT_KNOTS = 40
    live_params = True

    def __init__(self, vehicle, traj, dt: float = 0.05, horizon: int = 20, **kwargs):
        self.horizon = int(horizon)
        kwargs.setdefault("best_effort", False)
        kwargs.setdefault("knots", self.DEFAULT_KNOTS)
        super().__init__(vehicle, traj, dt, **kwargs)

    def _synthesize(self, model, traj, current, params=None):
        from .nmpc import NMPC
        from .nmpc_model import nmpc_params

        qp = _qp_tracker_on(model, traj, self.dt, self.horizon, current)
        return NMPC(self.vehicle, traj, dt=self.dt, tvlqr=qp.tvlqr, qp_tracker=qp, current=current,
                    params=nmpc_params(params))

    def adapt(self, estimate) -> bool:
        """:meth:`AdaptiveTracker.adapt`, then the estimate's current and factors to the NMPC
        in use."""
        if not super().adapt(estimate):
            return False
        self._inner.adapt(estimate)
        return True

