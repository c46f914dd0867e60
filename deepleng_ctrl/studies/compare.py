"""Controller comparison: maneuvers x controllers x scenarios x Monte-Carlo seeds.

``deepleng compare`` (and ``apps/compare_controllers.py``) plans the maneuvers (or loads
them from ``--trajectories DIR/<maneuver>.npz``), builds each controller once per maneuver
(open-loop feedforward, TVLQR, the proxsuite QP tracker; optionally ``tvlqr_i``, TVLQR with
integral action on the position), runs every scenario
(:data:`deepleng_ctrl.sim.SCENARIOS`) with ``--seeds`` Monte-Carlo seeds (a scenario without
random elements, e.g. ``nominal``, runs once), prints a table and writes an output folder.

Scheme.  Maneuvers are planned with trapezoidal collocation by default (``--scheme``), which
matches the piecewise-linear reference input the controllers and the plant see; a plan
that fails with it is retried with the maneuver's own scheme.

Limits and margin.  The planner is given the thruster-angle and angle-rate limits scaled by
an angle margin and the thrust limits scaled by a thrust margin: ``--plan-margin`` /
``--thrust-margin`` for every maneuver if given, else the maneuver's own
(``Maneuver.angle_margin`` / ``thrust_margin``: 0.7 for the angles of pole balancing and
the rest-to-rest climb), else 0.9 and 0.75 (enough for +30 % drag).  The plant and the
controllers get the full limits (the maneuver's own, e.g. a raised thrust limit): a
time-optimal plan rides its limits, and a reference at the plant's limits leaves the
feedback nothing to correct with (the seed paper kept such a margin).  For loaded references the plant limits
are ``metadata["plant_limits"]`` if present, else ``metadata["limits"]``.  The controllers
keep the nominal model and know neither the current nor the mismatch.

Output folder (refused if it exists and is not empty, unless ``--force``, which overwrites
files of the same name and leaves other files alone)::

    results.json                  the schema below
    table.txt                     the printed table
    trajectories/<maneuver>.npz   the references (Trajectory files)
    runs/<maneuver>__<controller>__<scenario>__s<seed>.npz    simulation logs (Trajectory,
                                  metadata kind "simulation"; see deepleng_ctrl.sim.SimResult)
    figures/<same stem>.png       position, orientation, thruster angles and thrust against
                                  the reference (paper Figures 6-8); by default for the first seed
    figures/errors__<maneuver>__<scenario>.png   position error of every controller, first seed
    playback/<same stem>.html     with --html: self-contained meshcat playback of the run
                                  against its reference (deepleng_ctrl.viz.playback.Playback)

``results.json`` schema (format "deepleng_ctrl.compare", version 1)
-------------------------------------------------------------------
==================  ===============================================================
key                 content
==================  ===============================================================
format, version     ``"deepleng_ctrl.compare"``, ``1``
created             UTC time stamp; ``command``: the argument list
settings            ``dt`` [s] control period, ``horizon`` (QP tracker steps), ``step``
                    [s] fine integration step, ``seeds``, ``first_seed``, ``settle`` [s] simulated past
                    the reference's end, ``goal_tolerance`` [m], ``maneuvers``,
                    ``controllers``, ``scenarios`` (name -> Scenario fields)
vehicle             ``source``, ``urdf_sha256``
references          maneuver -> ``file``, ``source`` ("planned"/"loaded"), ``duration``
                    [s], ``knots``, ``plan_time`` [s] or null, ``plan_margin``,
                    ``thrust_margin``, ``margin_source`` ({angle, thrust} ->
                    "given"/"maneuver"/"default"), ``continuation`` ([] or the
                    [angle, thrust] margin pairs solved in turn), ``scheme``,
                    ``goal_position`` (3,), ``plant_limits`` (the simulated actuator
                    limits), ``planned_limits`` (those the planner used)
controllers         maneuver -> controller -> ``class``, ``synthesis_time`` [s], and for
                    TVLQR ``terminal`` (the final-trim DARE status, see
                    deepleng_ctrl.control.tvlqr.dlqr)
skipped             list of ``{maneuver, controller, reason}`` (e.g. mpc not available)
runs                list of ``{maneuver, controller, scenario, seed, status, message,
                    success, realization, metrics, log, figure, playback}`` (plus ``fallbacks``,
                    the QP tracker's steps that fell back to TVLQR); ``metrics`` as in
                    deepleng_ctrl.sim (SI units, angles in rad), ``success`` = status ok
                    and final position error <= goal_tolerance, ``log``/``figure``/``playback``
                    paths relative to the folder (figure, playback null if not written)
summary             list of ``{maneuver, controller, scenario, runs, ok, diverged,
                    success_rate, final_position_error {median, mean, p95, max},
                    rms_position_error {median, max}, worst_attitude_error_deg {median,
                    max}, thrust_energy_median [N^2 s], saturated_fraction_mean,
                    angle_stop_fraction_mean, controller_time_median_ms (median over
                    runs), controller_time_p99_ms (max over runs), real_time_factor_median,
                    fallbacks (QP tracker steps that fell back to TVLQR)}``
wall_time           [s] of the whole comparison (CLI only)
==================  ===============================================================
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np

from ..sim import DEFAULT_STEP, Scenario, get_scenario, simulate
from ..trajectory import Trajectory

__all__ = [
    "DEFAULT_CONTROLLERS",
    "DEFAULT_MANEUVERS",
    "DEFAULT_PLAN_MARGIN",
    "DEFAULT_SCENARIOS",
    "DEFAULT_SCHEME",
    "DEFAULT_THRUST_MARGIN",
    "RESULTS_FORMAT",
    "build_controller",
    "format_table",
    "plan_references",
    "reference_plant_limits",
    "run_comparison",
    "summarize",
    "vehicle_with_limits",
]

RESULTS_FORMAT = "deepleng_ctrl.compare"
DEFAULT_MANEUVERS = ("pole_balancing", "quarter_helix", "steep_elevation", "steep_elevation_rest")
DEFAULT_CONTROLLERS = ("open_loop", "tvlqr", "mpc")
DEFAULT_SCENARIOS = ("nominal", "mismatch", "current", "noise", "combined")
DEFAULT_PLAN_MARGIN = 0.9
# thrust: +30 % damping needs up to 1.3x the planned thrust where drag dominates, so a plan
# at <= 1/1.3 ~ 0.77 of the limit stays flyable; at 0.9 the time-optimal pole balancing
# rides 61 N of 63 for 96 % of its duration and no run with damping x > 1.2 ended within
# 0.5 m (0 of 7), at 0.75 98 % of 50 combined-scenario runs did (TVLQR)
DEFAULT_THRUST_MARGIN = 0.75
# trapezoidal collocation matches the piecewise-linear input the controllers and the plant
# see; with implicit Euler (40 knots, h ~ 0.3-0.4 s) the reference is off the dynamics by
# O(h) and TVLQR's nominal final error was 7-9 cm, with trapezoidal 1-3 mm (quarter helix,
# pole balancing; see the README)
DEFAULT_SCHEME = "trapezoidal"
CONTROLLER_NAMES = ("open_loop", "tvlqr", "mpc", "tvlqr_i", "tvlqr_adaptive", "mpc_adaptive", "tvlqr_adaptive_oracle",
                    "mpc_adaptive_oracle", "nmpc")
# the adaptive trackers (deepleng_ctrl.control.adaptive); "_oracle": fed the true current and parameters
ADAPTIVE_NAMES = ("tvlqr_adaptive", "mpc_adaptive", "tvlqr_adaptive_oracle", "mpc_adaptive_oracle")


# ---------------------------------------------------------------------------- helpers
def _is_random(sc: Scenario) -> bool:
    return bool(sc.mismatch > 0 or sc.current_speed > 0 or sc.current_ou_sigma > 0 or sc.noise_std is not None
                or sc.initial_offset_std is not None)


def reference_plant_limits(vehicle, ref: Trajectory):
    """The actuator limits of the plant that flies ``ref``, and where they came from:
    ``(limits, "plant_limits")`` from ``metadata["plant_limits"]`` (written when the plan kept
    a margin, see :func:`plan_references`), else ``(limits, "limits")`` from
    ``metadata["limits"]`` (the limits it was planned with, e.g. the raised thrust of pole
    balancing), else ``(vehicle.limits, "vehicle")``.  ValueError for malformed metadata."""
    from ..model.vehicle import VehicleLimits

    key = "plant_limits" if ref.metadata.get("plant_limits") else "limits"
    lm = ref.metadata.get(key)
    if not lm:
        return vehicle.limits, "vehicle"
    return VehicleLimits.from_dict(lm, f"reference metadata {key!r}"), key


def vehicle_with_limits(vehicle, limits):
    """``vehicle`` itself if it already has ``limits`` (VehicleLimits), else a copy with them."""
    if limits.to_dict() == vehicle.limits.to_dict():
        return vehicle
    return vehicle.modified(limits=limits)


def _vehicle_for(vehicle, ref: Trajectory):
    """The vehicle with the actuator limits of the plant for this reference
    (:func:`reference_plant_limits`)."""
    return vehicle_with_limits(vehicle, reference_plant_limits(vehicle, ref)[0])


def _margins_for(man, margin, thrust_margin):
    """The (angle, thrust) margins and their source for one maneuver: an explicit value wins,
    then the maneuver's own (:attr:`Maneuver.angle_margin` / ``thrust_margin``), then the
    defaults."""
    am = margin if margin is not None else man.angle_margin
    tm = thrust_margin if thrust_margin is not None else man.thrust_margin
    source = {"angle": "given" if margin is not None else ("maneuver" if man.angle_margin is not None else "default"),
              "thrust": "given" if thrust_margin is not None else
              ("maneuver" if man.thrust_margin is not None else "default")}
    am = DEFAULT_PLAN_MARGIN if am is None else float(am)
    tm = DEFAULT_THRUST_MARGIN if tm is None else float(tm)
    return am, tm, source


def _with_margins(man, full, am: float, tm: float):
    from ..planning.maneuvers import ManeuverLimits

    if am >= 1.0 and tm >= 1.0:
        return man
    return man.replace(limits=ManeuverLimits(thrust=np.asarray(full.thrust) * tm, angle_lower=full.angle_lower * am,
                                             angle_upper=full.angle_upper * am, rate=full.rate * am,
                                             torque=full.torque))


def _continuation_path(am: float, tm: float) -> list:
    """Margin pairs from an easy start (the defaults if they are looser, else the full
    limits) down to ``(am, tm)`` in steps of at most 0.1."""
    a0, t0 = ((DEFAULT_PLAN_MARGIN, DEFAULT_THRUST_MARGIN)
              if DEFAULT_PLAN_MARGIN >= am and DEFAULT_THRUST_MARGIN >= tm else (1.0, 1.0))
    steps = max(1, math.ceil(max(a0 - am, t0 - tm) / 0.1 - 1e-9))
    return [(a0 + (am - a0) * i / steps, t0 + (tm - t0) * i / steps) for i in range(steps + 1)]


def _plan_margined(vehicle, man, full, am: float, tm: float):
    """Plan ``man`` with the margins; if the cold solve fails, by continuation: solve with
    looser margins and tighten them step by step, each solve warm-started from the last
    (IPOPT stalls from the generic guess on some tight-margin problems that it solves from
    a nearby solution in a few dozen iterations).  Returns (trajectory, continuation path:
    [] for a cold solve, else the margin pairs solved)."""
    from ..planning.planner import PlanningError, plan

    try:
        return plan(vehicle, _with_margins(man, full, am, tm)), []
    except PlanningError as cold:
        path = _continuation_path(am, tm)
        if len(path) < 2:
            raise
        prev = None
        try:
            for a, t in path:
                prev = plan(vehicle, _with_margins(man, full, a, t), warm_start=prev)
        except PlanningError as exc:
            raise PlanningError(f"{cold}; continuation from margins {path[0][0]:g}/{path[0][1]:g} failed at "
                                f"{a:.3g}/{t:.3g}: {exc}", status=exc.status, stats=exc.stats,
                                iterations=exc.iterations, constraint_violation=exc.constraint_violation) from exc
        return prev, [[float(a), float(t)] for a, t in path]


def plan_references(vehicle, names, *, margin: float | None = None, thrust_margin: float | None = None,
                    scheme: str | None = None, stream=None):
    """Plan maneuvers (names or TOML paths) with the planner, keeping a margin on the limits.

    ``scheme`` overrides the maneuvers' transcription scheme (e.g. ``"trapezoidal"``); if
    planning with it fails, the maneuver's own scheme is tried before giving up (recorded in
    the info as ``scheme`` and ``scheme_fallback``).

    The planner gets thruster-angle and angle-rate limits scaled by the angle margin and
    thrust limits scaled by the thrust margin (both in (0, 1]; the joint torques are left
    alone), so that the feedback has authority left (the seed paper kept such a margin for
    its TVLQR).  ``margin`` / ``thrust_margin`` given: for every maneuver; None: each
    maneuver's own (:attr:`~deepleng_ctrl.planning.maneuvers.Maneuver.angle_margin`,
    ``thrust_margin``), else :data:`DEFAULT_PLAN_MARGIN` / :data:`DEFAULT_THRUST_MARGIN`.
    If the solve with the margins fails, they are reached by continuation (warm-started
    solves with the margins tightened in steps of 0.1, recorded as ``continuation``).
    The full limits the plant will have are written to ``metadata["plant_limits"]``, the
    scaled ones the planner used stay in ``metadata["limits"]``, the margins in
    ``metadata["plan_margin"]``, ``["thrust_margin"]`` and ``["margin_source"]`` (per
    margin ``"given"``, ``"maneuver"`` or ``"default"``).

    Returns
    -------
    (references: name -> Trajectory, info: name -> dict, failed: list of skip records).
    A planning failure skips that maneuver (recorded), it does not raise.

    Raises
    ------
    ValueError for a margin outside (0, 1].
    """
    from ..planning.maneuvers import load_maneuver

    for what, val in (("plan margin", margin), ("thrust margin", thrust_margin)):
        if val is not None and not (0.0 < float(val) <= 1.0):
            raise ValueError(f"the {what} must be in (0, 1], got {val}")
    stream = sys.stderr if stream is None else stream
    refs, info, failed = {}, {}, []
    for name in names:
        man = load_maneuver(name)
        full = man.limits.resolve(vehicle.limits)
        am, tm, source = _margins_for(man, margin, thrust_margin)
        t0 = time.perf_counter()
        schemes = [man.scheme] if scheme is None or scheme == man.scheme else [scheme, man.scheme]
        ref, errors, path = None, [], []
        for sch in schemes:
            print(f"deepleng compare: planning {man.name} ({sch}, angle/rate limits x {am:g}, thrust x "
                  f"{tm:g}) ...", file=stream)
            try:
                ref, path = _plan_margined(vehicle, man.replace(scheme=sch), full, am, tm)
                break
            except RuntimeError as exc:  # PlanningError: the planner says why
                print(f"deepleng compare: planning {man.name} with {sch} failed: {exc}", file=stream)
                errors.append(f"{sch}: {exc}")
        if ref is None:
            failed.append({"maneuver": man.name, "controller": None, "reason": "planning failed: " + "; ".join(errors)})
            continue
        ref.metadata["plant_limits"] = full.to_dict()
        ref.metadata["plan_margin"] = am
        ref.metadata["thrust_margin"] = tm
        ref.metadata["margin_source"] = source
        ref.metadata["continuation"] = path
        refs[man.name] = ref
        info[man.name] = {"source": "planned", "plan_time": time.perf_counter() - t0, "plan_margin": am,
                          "thrust_margin": tm, "margin_source": source, "continuation": path,
                          "scheme": sch, "scheme_fallback": bool(errors), "plan_errors": errors}
    return refs, info, failed


def build_controller(name: str, vehicle, ref: Trajectory, *, dt: float = 0.05, horizon: int = 20, tvlqr=None):
    """A controller by name: ``open_loop``, ``tvlqr``, ``mpc`` (the QP tracker, imported lazily),
    ``tvlqr_i`` (TVLQR with integral action on the position, :class:`~deepleng_ctrl.control.tvlqr.IntegralTVLQR`),
    ``nmpc`` (:class:`~deepleng_ctrl.control.nmpc.NMPC`, falling back to the QP tracker),
    or the adaptive trackers ``tvlqr_adaptive``, ``mpc_adaptive`` and their ``*_oracle``
    variants (:mod:`deepleng_ctrl.control.adaptive`; built on ``tvlqr`` when given).

    Raises ImportError if ``mpc`` is requested and :mod:`deepleng_ctrl.control.qp_tracker` is not there.
    """
    from ..control.tvlqr import TVLQR, IntegralTVLQR, OpenLoop

    if name == "open_loop":
        return OpenLoop(ref, dt)
    if name == "tvlqr":
        return tvlqr if tvlqr is not None else TVLQR(vehicle, ref, dt)
    if name == "tvlqr_i":
        return IntegralTVLQR(vehicle, ref, dt, lin=None if tvlqr is None else tvlqr.lin)
    if name == "mpc":
        from ..control.qp_tracker import QPTracker  # lazily: another module, optional

        return QPTracker(vehicle, ref, dt=dt, horizon=horizon, tvlqr=tvlqr)
    if name == "nmpc":  # its own horizon (20 intervals of 2 periods); the QP tracker as its fallback
        from ..control.nmpc import NMPC
        from ..control.qp_tracker import QPTracker

        tvlqr = tvlqr if tvlqr is not None else TVLQR(vehicle, ref, dt)
        return NMPC(vehicle, ref, dt=dt, tvlqr=tvlqr,
                    qp_tracker=QPTracker(vehicle, ref, dt=dt, horizon=horizon, tvlqr=tvlqr))
    if name in ADAPTIVE_NAMES:
        from ..control.adaptive import AdaptiveQPTracker, AdaptiveTVLQR

        oracle = name.endswith("_oracle")
        if name.startswith("tvlqr"):
            base = tvlqr if tvlqr is not None else TVLQR(vehicle, ref, dt)
            return AdaptiveTVLQR(vehicle, ref, dt, tracker=base, oracle=oracle)
        from ..control.qp_tracker import QPTracker

        base = QPTracker(vehicle, ref, dt=dt, horizon=horizon, tvlqr=tvlqr)
        return AdaptiveQPTracker(vehicle, ref, dt, horizon, tracker=base, oracle=oracle)
    raise ValueError(f"unknown controller {name!r}; choose from {CONTROLLER_NAMES}")


def _adaptation_record(stats: dict) -> dict:
    """What an adaptive tracker's run record keeps of its ``stats``: the counters, and per
    background job its request/usable times, compute time [s] and whether it overran."""
    keep = ("rejected_estimates", "held_steps", "adopted", "replans", "replan_failures", "overruns", "sim_wait")
    rec = {k: stats.get(k) for k in keep}
    rec["jobs"] = [{k: j[k] for k in ("t_request", "t_usable", "compute_time", "overrun", "error")}
                   for j in stats.get("jobs", [])]
    rec["failures"] = list(stats.get("failures", []))
    return rec


def _stats(values) -> dict:
    arr = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    if arr.size == 0:
        return {"median": None, "mean": None, "p95": None, "max": None}
    return {"median": float(np.median(arr)), "mean": float(arr.mean()), "p95": float(np.percentile(arr, 95)),
            "max": float(arr.max())}


def summarize(runs: list, goal_tolerance: float = 0.5) -> list:
    """Aggregate run records (see the module docstring) per (maneuver, controller, scenario)."""
    groups: dict = {}
    for r in runs:
        groups.setdefault((r["maneuver"], r["controller"], r["scenario"]), []).append(r)
    out = []
    for (man, ctrl, sc), rs in groups.items():
        m = [r["metrics"] for r in rs]
        ok = sum(r["status"] == "ok" for r in rs)
        succ = sum(bool(r["success"]) for r in rs)
        p99 = [x["controller_time_p99_ms"] for x in m if x.get("controller_time_p99_ms") is not None]
        med = [x["controller_time_median_ms"] for x in m if x.get("controller_time_median_ms") is not None]
        out.append({
            "maneuver": man, "controller": ctrl, "scenario": sc, "runs": len(rs), "ok": ok,
            "diverged": len(rs) - ok, "success_rate": succ / len(rs), "goal_tolerance": goal_tolerance,
            "final_position_error": _stats(x["final_position_error"] for x in m),
            "rms_position_error": {k: v for k, v in _stats(x["rms_position_error"] for x in m).items()
                                   if k in ("median", "max")},
            "worst_attitude_error_deg": {k: (None if v is None else math.degrees(v)) for k, v in
                                         _stats(x["worst_attitude_error"] for x in m).items()
                                         if k in ("median", "max")},
            "thrust_energy_median": _stats(x["thrust_energy"] for x in m)["median"],
            "saturated_fraction_mean": float(np.mean([x["saturated_fraction"] for x in m])),
            "angle_stop_fraction_mean": float(np.mean([x["angle_stop_fraction"] for x in m])),
            "controller_time_median_ms": float(np.median(med)) if med else None,
            "controller_time_p99_ms": float(np.max(p99)) if p99 else None,
            "real_time_factor_median": _stats(x.get("real_time_factor") for x in m)["median"],
            "fallbacks": int(sum(r.get("fallbacks", 0) for r in rs)),
        })
    return out


def _fmt(v, spec=".3f"):
    return "-" if v is None else format(v, spec)


def format_table(summary: list) -> str:
    """The summary as a plain-text table."""
    head = ["maneuver", "controller", "scenario", "runs", "ok", "success", "final med [m]", "final max [m]",
            "rms med [m]", "att max [deg]", "sat %", "stop %", "ctrl med/p99 [ms]", "RTF"]
    rows = []
    for s in summary:
        fe, rms, att = s["final_position_error"], s["rms_position_error"], s["worst_attitude_error_deg"]
        rows.append([s["maneuver"], s["controller"], s["scenario"], str(s["runs"]), str(s["ok"]),
                     f"{100 * s['success_rate']:.0f}%", _fmt(fe["median"]), _fmt(fe["max"]), _fmt(rms["median"]),
                     _fmt(att["max"], ".1f"), f"{100 * s['saturated_fraction_mean']:.0f}",
                     f"{100 * s['angle_stop_fraction_mean']:.0f}",
                     f"{_fmt(s['controller_time_median_ms'])}/{_fmt(s['controller_time_p99_ms'])}",
                     _fmt(s["real_time_factor_median"], ".0f")])
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(head)]
    lines = [" | ".join(h.ljust(w) for h, w in zip(head, widths)), "-|-".join("-" * w for w in widths)]
    lines += [" | ".join(c.ljust(w) for c, w in zip(r, widths)) for r in rows]
    return "\n".join(lines)


class _Progress:
    """Plain-text progress on stderr: one rewritten line on a terminal, else every ~5 %."""

    def __init__(self, total: int, stream=None):
        self.total, self.done, self.t0 = max(total, 1), 0, time.perf_counter()
        self.stream = sys.stderr if stream is None else stream
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._last_pct = -100.0

    def step(self, text: str) -> None:
        self.done += 1
        el = time.perf_counter() - self.t0
        eta = el / self.done * (self.total - self.done)
        pct = 100.0 * self.done / self.total
        bar = "#" * int(pct / 5) + "." * (20 - int(pct / 5))
        line = f"[{bar}] {self.done}/{self.total} {text}  ({el:.0f} s, eta {eta:.0f} s)"
        if self.tty:
            self.stream.write("\r" + line[:150].ljust(150))
            if self.done == self.total:
                self.stream.write("\n")
        elif pct - self._last_pct >= 5.0 or self.done == self.total:
            self.stream.write(line + "\n")
            self._last_pct = pct
        self.stream.flush()


def _error_figure(runs_by_ctrl: dict, path: Path, title: str, overwrite: bool) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from ..viz.figures import save_figure

    fig = Figure(figsize=(8, 4.5), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    for ctrl, log in runs_by_ctrl.items():
        ax.semilogy(log.t, np.maximum(log.extra["position_error"], 1e-4), label=ctrl)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("position error |p - p_ref| [m]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    ax.set_title(title)
    save_figure(fig, path, overwrite=overwrite)


# ---------------------------------------------------------------------------- the run
def run_comparison(vehicle, references: dict, controllers, scenarios, *, seeds: int = 3, dt: float = 0.05,
                   horizon: int = 20, step: float = DEFAULT_STEP, settle: float = 0.0, goal_tolerance: float = 0.5,
                   out: Path | None = None, overwrite: bool = False, figures: str = "first", html: str = "none",
                   progress: bool = True, reference_info: dict | None = None, first_seed: int = 0) -> dict:
    """Run the comparison and return the ``results.json`` dictionary (module docstring).

    Parameters
    ----------
    vehicle : Vehicle (nominal model; the plant and the controllers take the reference's limits).
    references : maneuver name -> Trajectory.
    controllers : names from ``("open_loop", "tvlqr", "mpc")``.
    scenarios : Scenario objects or names.
    seeds : Monte-Carlo seeds per random scenario (``first_seed .. first_seed + seeds - 1``).
    dt, horizon, step : control period [s], QP tracker horizon, fine integration step [s].
    settle : extra simulated time after the reference's end [s].
    goal_tolerance : success radius on the final position error [m].
    out : output folder (created; must be prepared by the caller) or None for no files.
    overwrite : overwrite files in ``out``.
    figures : "none", "first" (the first seed of each combination) or "all".
    reference_info : maneuver -> dict merged into ``results["references"]``.
    first_seed : the first Monte-Carlo seed (seeds >= 1000 are the project's held-out ones;
        a scenario without random elements runs once, with seed ``first_seed``).
    """
    controllers = list(controllers)
    for c in controllers:
        if c not in CONTROLLER_NAMES:
            raise ValueError(f"unknown controller {c!r}; choose from {CONTROLLER_NAMES}")
    scenarios = [get_scenario(s) if isinstance(s, str) else s for s in scenarios]
    if int(seeds) != seeds or seeds < 1:
        raise ValueError(f"seeds must be a positive integer, got {seeds}")
    if isinstance(first_seed, bool) or int(first_seed) != first_seed or first_seed < 0:
        raise ValueError(f"first_seed must be a non-negative integer, got {first_seed}")
    first_seed = int(first_seed)
    if html not in ("none", "first", "all"):
        raise ValueError(f"html must be 'none', 'first' or 'all', got {html!r}")
    if figures not in ("none", "first", "all"):
        raise ValueError(f"figures must be 'none', 'first' or 'all', got {figures!r}")
    if not math.isfinite(settle) or settle < 0.0:
        raise ValueError(f"settle must be >= 0 s, got {settle}")
    plot = None
    if out is not None and figures != "none":
        try:
            from ..viz.figures import plot_trajectory as plot
        except ImportError as exc:
            print(f"deepleng compare: figures skipped: {exc}", file=sys.stderr)
            plot = None
    if out is not None:
        for sub in ("trajectories", "runs", "figures"):
            (out / sub).mkdir(parents=True, exist_ok=True)

    results = {
        "format": RESULTS_FORMAT, "version": 1,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "command": list(sys.argv),
        "settings": {"dt": dt, "horizon": horizon, "step": step, "seeds": int(seeds), "first_seed": first_seed,
                     "settle": settle,
                     "goal_tolerance": goal_tolerance, "maneuvers": list(references), "controllers": controllers,
                     "scenarios": {s.name: s.to_dict() for s in scenarios}},
        "vehicle": {"source": vehicle.source, "urdf_sha256": vehicle.urdf_sha256},
        "references": {}, "controllers": {}, "skipped": [], "runs": [],
    }
    built: dict = {}
    for man, ref in references.items():
        veh = _vehicle_for(vehicle, ref)
        info = {"duration": ref.duration, "knots": ref.n, "goal_position": ref.x[-1, :3].tolist(),
                "plant_limits": veh.limits.to_dict(), "planned_limits": ref.metadata.get("limits"),
                "file": None}
        info.update((reference_info or {}).get(man, {}))
        if out is not None:
            ref.save(out / "trajectories" / f"{man}.npz", overwrite=overwrite)
            info["file"] = f"trajectories/{man}.npz"
        results["references"][man] = info
        results["controllers"][man] = {}
        tv = None
        if any(c in controllers for c in ("tvlqr", "mpc", "tvlqr_i") + ADAPTIVE_NAMES):
            from ..control.tvlqr import TVLQR

            t0 = time.perf_counter()
            tv = TVLQR(veh, ref, dt)
            tv_time = time.perf_counter() - t0
        for c in controllers:
            t0 = time.perf_counter()
            try:
                ctrl = build_controller(c, veh, ref, dt=dt, horizon=horizon, tvlqr=tv)
            except ImportError as exc:
                reason = f"deepleng_ctrl.control.qp_tracker is not available ({exc})"
                results["skipped"].append({"maneuver": man, "controller": c, "reason": reason})
                print(f"deepleng compare: skipping {c} on {man}: {reason}", file=sys.stderr)
                continue
            except (ValueError, RuntimeError, np.linalg.LinAlgError) as exc:
                reason = f"{type(exc).__name__}: {exc}"
                results["skipped"].append({"maneuver": man, "controller": c, "reason": reason})
                print(f"deepleng compare: skipping {c} on {man}: {reason}", file=sys.stderr)
                continue
            syn = time.perf_counter() - t0 + (tv_time if c == "tvlqr" else 0.0)
            cinfo = {"class": type(ctrl).__name__, "synthesis_time": syn}
            if c in ("tvlqr", "tvlqr_i"):
                cinfo["terminal"] = ctrl.terminal
            if c == "tvlqr_i":
                cinfo["terminal_integral"] = ctrl.terminal_i
            results["controllers"][man][c] = cinfo
            built[(man, c)] = (veh, ctrl)

    jobs = []
    for man, ref in references.items():
        for sc in scenarios:
            for seed in (range(first_seed, first_seed + int(seeds)) if _is_random(sc) else (first_seed,)):
                for c in controllers:
                    if (man, c) in built:
                        jobs.append((man, c, sc, seed))
    bar = _Progress(len(jobs)) if progress else None
    first_logs: dict = {}
    for man, c, sc, seed in jobs:
        ref = references[man]
        veh, ctrl = built[(man, c)]
        res = simulate(veh, ctrl, ref, sc, duration=ref.duration + settle, seed=seed, step=step)
        stem = f"{man}__{c}__{sc.name}__s{seed}"
        rec = {"maneuver": man, "controller": c, "scenario": sc.name, "seed": int(seed), "status": res.status,
               "message": res.message, "realization": res.realization, "metrics": res.metrics,
               "success": res.status == "ok" and res.metrics["final_position_error"] <= goal_tolerance,
               "log": None, "figure": None, "playback": None}
        if c == "mpc":
            rec["fallbacks"] = int(sum(bool(d.get("fallback")) for d in res.info))
        if c in ADAPTIVE_NAMES:
            rec["adaptation"] = _adaptation_record(ctrl.stats)
        if out is not None:
            res.log.save(out / "runs" / f"{stem}.npz", overwrite=overwrite)
            rec["log"] = f"runs/{stem}.npz"
            if plot is not None and (figures == "all" or seed == first_seed):
                title = (f"{man}: {c}, scenario {sc.name}, seed {seed} ({res.status}, final error "
                         f"{res.metrics['final_position_error']:.3f} m)")
                plot(res.log, out / "figures" / f"{stem}.png", reference=ref, title=title, overwrite=overwrite)
                rec["figure"] = f"figures/{stem}.png"
            if html == "all" or (html == "first" and seed == first_seed):
                from ..viz.playback import Playback  # lazily: meshcat

                (out / "playback").mkdir(exist_ok=True)
                Playback(veh, ref, res.log).save_html(out / "playback" / f"{stem}.html", overwrite=overwrite)
                rec["playback"] = f"playback/{stem}.html"
        if seed == first_seed:
            first_logs.setdefault((man, sc.name), {})[c] = res.log
        results["runs"].append(rec)
        if bar is not None:
            bar.step(f"{man} {c} {sc.name} s{seed}: {res.status}, final {res.metrics['final_position_error']:.3f} m")
    if out is not None and plot is not None:
        for (man, scn), logs in first_logs.items():
            _error_figure(logs, out / "figures" / f"errors__{man}__{scn}.png",
                          f"{man}, scenario {scn}, seed {first_seed}", overwrite)
    results["summary"] = summarize(results["runs"], goal_tolerance)
    return results
