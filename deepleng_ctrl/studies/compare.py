"""Controller comparison: maneuvers x controllers x scenarios x Monte-Carlo seeds.

``deepleng compare`` (and ``apps/compare_controllers.py``) plans the maneuvers (or loads
them from ``--trajectories DIR/<maneuver>.npz``), builds each controller once per maneuver
(:data:`CONTROLLER_NAMES`: open-loop feedforward, TVLQR, ``tvlqr_i`` with integral action
on the position, the proxsuite QP tracker, the NMPC and the adaptive trackers that estimate
the current and the model in flight), runs every scenario
(:data:`deepleng_ctrl.sim.SCENARIOS`) with ``--seeds`` Monte-Carlo seeds (a scenario without
random elements, e.g. ``nominal``, runs once), prints a table and writes an output folder.
The runs are a campaign (:mod:`deepleng_ctrl.studies.campaign`): tasks on dask.distributed
(every core by default, an existing cluster with ``--scheduler``, in process with
``--serial``), each stored as it finishes, resumable with ``--resume``.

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
keep the nominal model and know neither the current nor the mismatch (the adaptive
trackers estimate both).

The output folder (refused if it exists and is not empty, unless ``--force``), the
``results.json`` schema (format ``"deepleng_ctrl.compare"``, version 1) and each field's
units: ``docs/file_formats.md``.
"""

from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..checks import check_integer, check_number
from ..sim import DEFAULT_STEP, Scenario, get_scenario
from ..trajectory import Trajectory
from .campaign import (Execution, RunSettings, content_hash, enumerate_runs, execute_runs, open_executor,
                       prepare_folder, scenario_seeds, ship, synthesize)

__all__ = [
    "DEFAULT_CONTROLLERS",
    "DEFAULT_MANEUVERS",
    "DEFAULT_PLAN_MARGIN",
    "DEFAULT_SCENARIOS",
    "DEFAULT_SCHEME",
    "DEFAULT_THRUST_MARGIN",
    "RESULTS_FORMAT",
    "build_controller",
    "campaign_settings",
    "format_table",
    "summary_table",
    "text_table",
    "group_runs",
    "check_margins",
    "plan_references",
    "reference_plant_limits",
    "run_campaign",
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
                    "mpc_adaptive_oracle", "nmpc", "nmpc_adaptive")
# the adaptive trackers (deepleng_ctrl.control.adaptive); "_oracle": fed the true current and parameters
ADAPTIVE_NAMES = ("tvlqr_adaptive", "mpc_adaptive", "tvlqr_adaptive_oracle", "mpc_adaptive_oracle", "nmpc_adaptive")


# ---------------------------------------------------------------------------- helpers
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


def check_margins(margin=None, thrust_margin=None, names=("the plan margin", "the thrust margin")) -> None:
    """ValueError naming it (``names``) unless each margin given (not None) is a number in (0, 1]."""
    for what, val in zip(names, (margin, thrust_margin)):
        if val is not None and not (0.0 < check_number(val, what) <= 1.0):
            raise ValueError(f"{what} must be in (0, 1], got {val}")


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

    check_margins(margin, thrust_margin)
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
    or the adaptive trackers ``tvlqr_adaptive``, ``mpc_adaptive``, their ``*_oracle``
    variants and ``nmpc_adaptive`` (:mod:`deepleng_ctrl.control.adaptive`; built on ``tvlqr``
    when given).

    Raises ImportError if a tracker needs a module that cannot be imported (proxsuite for the
    QP tracker, and through it ``mpc``, ``nmpc`` and the adaptive trackers built on them).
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
    if name == "nmpc":  # its own horizon (20 intervals of 5 periods: 5 s); the QP tracker as its fallback
        from ..control.nmpc import NMPC
        from ..control.qp_tracker import QPTracker

        tvlqr = tvlqr if tvlqr is not None else TVLQR(vehicle, ref, dt)
        return NMPC(vehicle, ref, dt=dt, tvlqr=tvlqr,
                    qp_tracker=QPTracker(vehicle, ref, dt=dt, horizon=horizon, tvlqr=tvlqr))
    if name == "nmpc_adaptive":  # the nmpc on the estimated plant, re-planning; built on the nominal nmpc
        from ..control.adaptive import AdaptiveNMPC

        base = build_controller("nmpc", vehicle, ref, dt=dt, horizon=horizon, tvlqr=tvlqr)
        return AdaptiveNMPC(vehicle, ref, dt, horizon, tracker=base)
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
    """What an adaptive tracker's run record keeps of its ``stats``: the counters, per
    background job its request/usable times, compute time [s] and whether it overran, the
    re-plan records and the times [s] the plan prior was dropped (``prior_conflicts``)."""
    keep = ("rejected_estimates", "held_steps", "adopted", "replans", "replan_failures", "overruns", "sim_wait")
    rec = {k: stats.get(k) for k in keep}
    rec["jobs"] = [{k: j[k] for k in ("t_request", "t_usable", "compute_time", "overrun", "error")}
                   for j in stats.get("jobs", [])]
    rec["failures"] = list(stats.get("failures", []))
    rec["prior_conflicts"] = list(stats.get("prior_conflicts", []))  # [s] when the plan prior was dropped
    from ..control.adaptive import PLAN_RECORDS

    rec.update({f"{key}s": list(stats.get(f"{key}s", [])) for key in PLAN_RECORDS})
    return rec


def _stats(values, percentiles=(95,)) -> dict:
    """``median``, ``mean``, ``max`` and ``p<q>`` for each of ``percentiles`` of the finite
    values (all None if there are none)."""
    arr = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    keys = ["median", "mean", *(f"p{q:g}" for q in percentiles), "max"]
    if arr.size == 0:
        return dict.fromkeys(keys)
    return {"median": float(np.median(arr)), "mean": float(arr.mean()),
            **{f"p{q:g}": float(np.percentile(arr, q)) for q in percentiles}, "max": float(arr.max())}


def group_runs(runs: list) -> dict:
    """(maneuver, controller, scenario) -> its run records, in first-seen order."""
    groups: dict = {}
    for r in runs:
        groups.setdefault((r["maneuver"], r["controller"], r["scenario"]), []).append(r)
    return groups


def summarize(runs: list, goal_tolerance: float = 0.5) -> list:
    """Aggregate run records (see the module docstring) per (maneuver, controller, scenario)."""
    out = []
    for (man, ctrl, sc), rs in group_runs(runs).items():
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


def summary_table(summary: list) -> tuple[list, list]:
    """The summary as (column heads, rows of strings): the table of ``table.txt`` and the reports."""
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
    return head, rows


def text_table(head: list, rows: list) -> str:
    """Columns of strings as a plain-text table, ``|``-separated and padded."""
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(head)]
    lines = [" | ".join(h.ljust(w) for h, w in zip(head, widths)), "-|-".join("-" * w for w in widths)]
    lines += [" | ".join(c.ljust(w) for c, w in zip(r, widths)) for r in rows]
    return "\n".join(lines)


def format_table(summary: list) -> str:
    """The summary as a plain-text table."""
    return text_table(*summary_table(summary))


def _error_figure(runs_by_ctrl: dict, path: Path, title: str, overwrite: bool) -> None:
    """Position error against time of each controller (``controller -> {t, position_error}``)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from ..viz.figures import save_figure

    fig = Figure(figsize=(8, 4.5), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    for ctrl, series in runs_by_ctrl.items():
        ax.semilogy(series["t"], np.maximum(series["position_error"], 1e-4), label=ctrl)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("position error |p - p_ref| [m]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    ax.set_title(title)
    save_figure(fig, path, overwrite=overwrite)


def _robustness_figures(summary: list, out: Path, overwrite: bool) -> None:
    """``figures/robustness__<maneuver>.png``: success rate (bars) and median final position
    error (dots, log scale) of each controller in each scenario."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from ..viz.figures import save_figure

    for man in dict.fromkeys(s["maneuver"] for s in summary):
        rows = [s for s in summary if s["maneuver"] == man]
        scen = list(dict.fromkeys(s["scenario"] for s in rows))
        ctrls = list(dict.fromkeys(s["controller"] for s in rows))
        fig = Figure(figsize=(max(6.0, 1.3 * len(scen) + 2.0), 5.5), layout="constrained")
        FigureCanvasAgg(fig)
        top, bottom = fig.subplots(2, 1, sharex=True)
        width = 0.8 / max(len(ctrls), 1)
        for j, c in enumerate(ctrls):
            by = {s["scenario"]: s for s in rows if s["controller"] == c}
            xs = [i - 0.4 + (j + 0.5) * width for i, sc in enumerate(scen) if sc in by]
            top.bar(xs, [100 * by[sc]["success_rate"] for sc in scen if sc in by], width, label=c)
            med = [by[sc]["final_position_error"]["median"] for sc in scen if sc in by]
            bottom.semilogy(xs, [max(m, 1e-4) if m is not None else np.nan for m in med], "o", label=c)
        top.set_ylabel(f"success [%] (<= {rows[0]['goal_tolerance']:g} m)")
        top.set_ylim(0, 105)
        top.legend(fontsize=8, ncols=min(len(ctrls), 4))
        bottom.set_ylabel("median final error [m]")
        bottom.set_xticks(range(len(scen)), scen)
        for ax in (top, bottom):
            ax.grid(True, axis="y", alpha=0.3)
        top.set_title(f"{man}: robustness per scenario")
        save_figure(fig, out / "figures" / f"robustness__{man}.png", overwrite=overwrite)


# ---------------------------------------------------------------------------- the run
def _check_comparison(controllers, scenarios, seeds) -> tuple[list, list]:
    """Validated controller names and Scenario objects (ValueError naming the problem; the
    run settings, ``settle`` among them, are checked by :class:`RunSettings`).  One name (or
    one Scenario) given alone is taken as a list of one, not split into characters."""
    controllers = [controllers] if isinstance(controllers, str) else list(controllers)
    scenarios = [scenarios] if isinstance(scenarios, (str, Scenario)) else scenarios
    for c in controllers:
        if c not in CONTROLLER_NAMES:
            raise ValueError(f"unknown controller {c!r}; choose from {CONTROLLER_NAMES}")
    scenarios = [get_scenario(s) if isinstance(s, str) else s for s in scenarios]
    for what, names in (("controllers", controllers), ("scenarios", [s.name for s in scenarios])):
        if not names:
            raise ValueError(f"{what}: none given (a comparison needs at least one)")
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            raise ValueError(f"{what} must be unique; {twice} given more than once")
    check_integer(seeds, "seeds", 1)
    return controllers, scenarios


def _results_header(vehicle, references: dict, controllers: list, scenarios: list, seeds: int,
                    settings: RunSettings) -> dict:
    """The ``results.json`` dictionary before any run (module docstring)."""
    return {
        "format": RESULTS_FORMAT, "version": 1,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "command": list(sys.argv),
        "settings": {"dt": settings.dt, "horizon": settings.horizon, "step": settings.step, "seeds": int(seeds),
                     "first_seed": settings.first_seed, "settle": settings.settle,
                     "goal_tolerance": settings.goal_tolerance, "maneuvers": list(references),
                     "controllers": controllers, "scenarios": {s.name: s.to_dict() for s in scenarios},
                     "keep_logs": settings.keep_logs, "figures": settings.figures},
        "vehicle": {"source": vehicle.source, "urdf_sha256": vehicle.urdf_sha256},
        "references": {}, "controllers": {}, "skipped": [], "runs": [],
    }


def _reference_entries(vehicle, references: dict, reference_info: dict | None, out: Path | None,
                       overwrite: bool, resume: bool = False) -> dict:
    """maneuver -> its ``results["references"]`` entry; the references saved to
    ``out/trajectories``.  On a ``resume`` a reference already saved there is not written
    again: it must be the same trajectory (ValueError naming it, before anything is written;
    rewriting it would leave a folder whose campaign can no longer be resumed)."""
    if out is not None and resume:
        for man, ref in references.items():
            path = out / "trajectories" / f"{man}.npz"
            if path.is_file() and content_hash(Trajectory.load(path)) != content_hash(ref):
                raise ValueError(f"resume: the reference {man!r} differs from the campaign's {path} "
                                 "(resume with the saved references, or start a new campaign)")
    entries = {}
    for man, ref in references.items():
        veh = _vehicle_for(vehicle, ref)
        info = {"duration": ref.duration, "knots": ref.n, "goal_position": ref.x[-1, :3].tolist(),
                "plant_limits": veh.limits.to_dict(), "planned_limits": ref.metadata.get("limits"),
                "file": None}
        info.update((reference_info or {}).get(man, {}))
        if out is not None:
            path = out / "trajectories" / f"{man}.npz"
            path.parent.mkdir(parents=True, exist_ok=True)
            if not (resume and path.is_file()):  # a resumed campaign's own file is kept as it is
                ref.save(path, overwrite=overwrite)
            info["file"] = f"trajectories/{man}.npz"
        entries[man] = info
    return entries


def _controller_entries(infos: dict, references: dict, stream=None) -> tuple[dict, list]:
    """``results["controllers"]`` and the skip records from the synthesis infos."""
    stream = sys.stderr if stream is None else stream
    controllers, skipped = {man: {} for man in references}, []
    for (man, c), info in infos.items():
        if "skipped" in info:
            skipped.append({"maneuver": man, "controller": c, "reason": info["skipped"]})
            print(f"deepleng compare: skipping {c} on {man}: {info['skipped']}", file=stream)
        else:
            controllers[man][c] = info
    return controllers, skipped


def campaign_settings(kind: str, vehicle, references: dict, controllers: list, scenarios: list, seeds: int,
                      settings: RunSettings, extra: dict | None = None) -> dict:
    """What a campaign's records depend on (its fingerprint, checked by ``--resume``)."""
    from dataclasses import asdict

    return {"kind": kind, "run_settings": asdict(settings), "seeds": int(seeds), "controllers": list(controllers),
            "scenarios": {s.name: s.to_dict() for s in scenarios},
            "references": {m: content_hash(r) for m, r in references.items()},
            "vehicle": content_hash(vehicle), **(extra or {})}


def run_campaign(kind: str, vehicle, references: dict, controllers: list, scenarios: list, seeds: int,
                 settings: RunSettings, *, out: Path | None = None, execution: Execution | None = None,
                 resume: bool = False, overwrite: bool = False, extra_settings: dict | None = None,
                 stream=None) -> tuple[dict, list, list]:
    """The runs of a comparison or a sweep, on ``execution`` (serial by default), stored in
    ``out`` as they finish (:mod:`deepleng_ctrl.studies.campaign`).

    Returns ``(synthesis infos, specs in canonical order, records by key)``.
    """
    execution = Execution(serial=True) if execution is None else execution
    if execution.workers is None and execution.scheduler is None:  # no more workers than runs
        most = len(references) * len(controllers) * sum(len(scenario_seeds(s, seeds, settings.first_seed))
                                                        for s in scenarios)
        execution = replace(execution, workers=max(1, min(os.cpu_count() or 1, most)))
    fingerprint = None
    if out is not None:
        fingerprint = prepare_folder(out, campaign_settings(kind, vehicle, references, controllers, scenarios, seeds,
                                                            settings, extra_settings),
                                     resume=resume, overwrite=overwrite or resume)["fingerprint"]
    with open_executor(execution, stream) as ex:
        shipped = ship(ex, vehicle, references)
        infos = synthesize(ex, shipped, controllers, settings)
        built = {pair for pair, info in infos.items() if "skipped" not in info}
        specs = enumerate_runs({m: controllers for m in references}, built, scenarios, seeds, settings.first_seed)
        records = execute_runs(ex, specs, shipped, settings, out=out, resume=resume, overwrite=overwrite,
                               progress=execution.progress, stream=stream, fingerprint=fingerprint)
    return infos, specs, records


def _remove_summary_figures(out: Path, references: dict, scenarios: list) -> None:
    """Delete the summary figures this study draws (``robustness__<m>``, ``errors__<m>__<s>``)
    that an earlier study left in ``out/figures`` (a fresh start with ``--force``): until this
    study has drawn its own (at its end, and never with ``figures="none"``), the folder would
    show the replaced study's figures under this study's names."""
    stems = [f"robustness__{m}" for m in references]
    stems += [f"errors__{m}__{s.name}" for m in references for s in scenarios]
    for stem in stems:
        (Path(out) / "figures" / f"{stem}.png").unlink(missing_ok=True)


def _error_figures(records: list, out: Path, overwrite: bool) -> None:
    """``figures/errors__<maneuver>__<scenario>.png``: every controller's position error on
    the first seed (from the series the runs carry when figures are made)."""
    groups: dict = {}
    for rec in records:
        series = rec.get("_series")
        if series is not None:
            groups.setdefault((rec["maneuver"], rec["scenario"], rec["seed"]), {})[rec["controller"]] = series
    for (man, scn, seed), by_ctrl in groups.items():
        _error_figure(by_ctrl, out / "figures" / f"errors__{man}__{scn}.png", f"{man}, scenario {scn}, seed {seed}",
                      overwrite)


def run_comparison(vehicle, references: dict, controllers, scenarios, *, seeds: int = 3, dt: float = 0.05,
                   horizon: int = 20, step: float = DEFAULT_STEP, settle: float = 0.0, goal_tolerance: float = 0.5,
                   out: Path | None = None, overwrite: bool = False, figures: str = "first", html: str = "none",
                   progress: bool = True, reference_info: dict | None = None, first_seed: int = 0,
                   keep_logs: str = "all", execution: Execution | None = None, resume: bool = False,
                   html_only=()) -> dict:
    """Run the comparison and return the ``results.json`` dictionary (module docstring).

    Parameters
    ----------
    vehicle : Vehicle (nominal model; the plant and the controllers take the reference's limits).
    references : maneuver name -> Trajectory.
    controllers : names from :data:`CONTROLLER_NAMES`.
    scenarios : Scenario objects or names (unique names).
    seeds : Monte-Carlo seeds per random scenario (``first_seed .. first_seed + seeds - 1``).
    dt, horizon, step : control period [s], QP tracker horizon, fine integration step [s].
    settle : extra simulated time after the reference's end [s].
    goal_tolerance : success radius on the final position error [m].
    out : output folder (created; must be prepared by the caller) or None for no files.
    overwrite : overwrite files in ``out``.
    figures, html : "none", "first" (the first seed of each combination) or "all".
    html_only : (controller, scenario) pairs whose runs get playback pages (empty: every pair).
    keep_logs : which run logs are written to ``out/runs``: "none", "failed" or "all".
    reference_info : maneuver -> dict merged into ``results["references"]``.
    execution : where the runs execute (:class:`~deepleng_ctrl.studies.campaign.Execution`;
        default serial, in this process); ``progress`` switches its progress bar.
    resume : continue the campaign in ``out`` (finished runs kept, the settings must match).
    """
    controllers, scenarios = _check_comparison(controllers, scenarios, seeds)
    RunSettings(figures=figures, html=html, keep_logs=keep_logs)  # ValueError naming a bad option
    files = out is not None
    settings = RunSettings(dt=dt, horizon=horizon, step=step, settle=settle, goal_tolerance=goal_tolerance,
                           first_seed=first_seed, figures=figures if files else "none",
                           html=html if files else "none", keep_logs=keep_logs if files else "none",
                           html_only=tuple(tuple(p) for p in html_only))
    execution = Execution(serial=True, progress=progress) if execution is None else execution
    results = _results_header(vehicle, references, controllers, scenarios, seeds, settings)
    results["references"] = _reference_entries(vehicle, references, reference_info, out, overwrite, resume)
    if files and overwrite and not resume:
        _remove_summary_figures(out, references, scenarios)
    infos, specs, records = run_campaign("compare", vehicle, references, controllers, scenarios, seeds, settings,
                                         out=out, execution=execution, resume=resume, overwrite=overwrite)
    results["controllers"], results["skipped"] = _controller_entries(infos, references)
    runs = [records[s.key] for s in specs]
    if files and settings.figures != "none":
        _error_figures(runs, out, overwrite or resume)
    results["runs"] = [{k: v for k, v in r.items() if not k.startswith("_")} for r in runs]
    results["summary"] = summarize(results["runs"], goal_tolerance)
    if files and settings.figures != "none":
        _robustness_figures(results["summary"], out, overwrite or resume)
    return results
