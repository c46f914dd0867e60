"""The main job, ``deepleng run`` (what ``bash run.sh`` does).

1. Load the vehicle, print its parameters and a short passive-drift simulation.
2. Plan the maneuvers (pole balancing, quarter helix, the monotonic and the rest-to-rest
   steep elevation) with the planner, with a margin on the limits (each maneuver's own
   ``angle_margin`` / ``thrust_margin`` or the defaults, see
   :func:`deepleng_ctrl.compare.plan_references`).
3. Track them with every controller (open-loop feedforward, TVLQR, the proxsuite QP tracker)
   in every scenario (nominal, model mismatch, current, noise, and the combined
   mismatch-plus-current robustness scenario) with Monte-Carlo seeds
   (:func:`deepleng_ctrl.compare.run_comparison`).
4. Write the output folder: everything ``deepleng compare`` writes (``results.json``,
   ``table.txt``, ``trajectories/``, ``runs/``, ``figures/``), plus ``figures/plan__<m>.png``
   (the paper's Figures 3-5), ``playback/<m>__<controller>__<scenario>.html`` (self-contained
   meshcat playback of seed 0, reference as ghost) and ``report.md`` (a readable summary).

The output folder is never overwritten silently: an existing non-empty folder is refused
unless ``--force``.  Every option of ``deepleng compare`` is accepted.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import time
from contextlib import redirect_stdout
from pathlib import Path

from .io import atomic_write_text

__all__ = ["register", "run", "DEFAULT_RUN_SCENARIOS", "DEFAULT_RUN_SEEDS"]

DEFAULT_RUN_SCENARIOS = ("nominal", "mismatch", "current", "noise", "combined")
DEFAULT_RUN_SEEDS = 5
_PLAYBACK_CONTROLLERS = ("mpc", "tvlqr")
_PLAYBACK_SCENARIOS = ("nominal", "combined")


def register(subparsers) -> None:
    """Add the ``run`` sub-command to the ``deepleng`` parser."""
    from .compare import add_arguments

    p = subparsers.add_parser("run", help="the main job: plan, track, compare, write the report and figures",
                              description=__doc__.split("\n\n")[0])
    add_arguments(p)
    p.set_defaults(func=run, out="deepleng_out", scenarios=",".join(DEFAULT_RUN_SCENARIOS),
                   seeds=DEFAULT_RUN_SEEDS)
    p.add_argument("--no-html", action="store_true",
                   help="skip the curated HTML playback pages (TVLQR and QP tracker, nominal and combined, seed 0)")


def _drift_summary(vehicle) -> str:
    from .cli import passive_drift

    buf = io.StringIO()
    with redirect_stdout(buf):
        passive_drift(vehicle, pitch_deg=10.0, seconds=20.0)
    return buf.getvalue().rstrip()


def _plan_rows(results: dict, trajectories: dict) -> list:
    rows = []
    for name, info in results["references"].items():
        meta = trajectories[name].metadata
        val = meta.get("validation", {})
        rows.append({
            "maneuver": name,
            "scheme": meta.get("scheme"),
            "knots": meta.get("knots"),
            "duration": meta.get("duration"),
            "status": meta.get("solver_status"),
            "iterations": meta.get("iterations"),
            "solve_time": meta.get("solve_time"),
            "defect_max": val.get("defect_max"),
            "replay_drift": val.get("replay_final_position_error"),
            "plan_margin": info.get("plan_margin"),
            "thrust_margin": info.get("thrust_margin"),
            "margin_source": info.get("margin_source") or {},
            "continuation": info.get("continuation") or [],
        })
    return rows


def _margin_text(row: dict) -> str:
    """'0.7 (maneuver), 0.75': the angle and thrust margins, with the source of a margin that
    is the maneuver's own, and the continuation steps if the cold solve needed them."""
    src = row.get("margin_source") or {}
    parts = [f"{row.get(key)}" + (" (maneuver)" if src.get(which) == "maneuver" else "")
             for key, which in (("plan_margin", "angle"), ("thrust_margin", "thrust"))]
    text = ", ".join(parts)
    if row.get("continuation"):
        text += f"; by continuation in {len(row['continuation'])} solves"
    return text


def _fmt(value, spec: str) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return format(value, spec)


def _report(vehicle_summary: str, drift: str, plan_rows: list, results: dict, table: str, pages: list,
            wall: float) -> str:
    lines = ["# deepleng_ctrl run report", "",
             f"Created {results['created']} in {wall:.0f} s.  Settings: control period {results['settings']['dt']} s, "
             f"QP horizon {results['settings']['horizon']} steps, integration step {results['settings']['step']} s, "
             f"{results['settings']['seeds']} Monte-Carlo seeds per random scenario, success = final position error "
             f"<= {results['settings']['goal_tolerance']} m.", "",
             "## Vehicle", "", "```", vehicle_summary, "", drift, "```", "",
             "## Plans (paper Figures 3-5: `figures/plan__<maneuver>.png`)", "",
             "| maneuver | scheme | knots | duration [s] | IPOPT status | iterations | solve [s] | max defect "
             "(numeric model) | open-loop RK4 drift [m] | limits margin (angles, thrust) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in plan_rows:
        lines.append(f"| {r['maneuver']} | {r['scheme']} | {r['knots']} | {_fmt(r['duration'], '.2f')} | {r['status']} "
                     f"| {r['iterations']} | {_fmt(r['solve_time'], '.3f')} | {_fmt(r['defect_max'], '.1e')} | "
                     f"{_fmt(r['replay_drift'], '.3f')} | {_margin_text(r)} |")
    for s in results.get("skipped", []):
        lines.append(f"\nSkipped: {s.get('controller') or 'maneuver'} on {s['maneuver']}: {s['reason']}")
    lines += ["", "## Closed loop (paper Figures 6-8: `figures/<maneuver>__<controller>__<scenario>__s0.png`)", "",
              "Scenarios: " + "; ".join(f"**{name}** {_scenario_text(sc)}"
                                        for name, sc in results["settings"]["scenarios"].items()) + ".", "",
              "```", table, "```", ""]
    if pages:
        lines += ["## Playback in the browser", "",
                  "Self-contained pages (no server needed): the solid vehicle is the simulated run, the ghost the "
                  "reference, the red arrow the thrust force.", ""]
        lines += [f"* [{p}]({p})" for p in pages]
        lines.append("")
    lines += ["Full data: `results.json` (schema in `deepleng_ctrl/compare.py` and the README), simulation logs in "
              "`runs/` (`deepleng view trajectories/<m>.npz --log runs/<run>.npz`).", ""]
    return "\n".join(lines)


def _scenario_text(sc: dict) -> str:
    parts = []
    if sc.get("mismatch"):
        parts.append(f"added mass and damping x U[{1 - sc['mismatch']:.2f}, {1 + sc['mismatch']:.2f}]")
    if sc.get("current_speed"):
        parts.append(f"{sc['current_speed']} m/s current in a random horizontal direction")
    if sc.get("current_ou_sigma"):
        parts.append(f"slowly varying current (std {sc['current_ou_sigma']} m/s, {sc['current_ou_tau']} s)")
    if sc.get("noise_std") is not None:
        parts.append("state-estimate noise")
    if sc.get("initial_offset_std") is not None or sc.get("initial_offset") is not None:
        parts.append("initial offset")
    return ", ".join(parts) if parts else "(no disturbance)"


def run(args: argparse.Namespace) -> int:
    from . import load_vehicle
    from . import compare
    from .trajectory import Trajectory

    t_start = time.perf_counter()
    out = Path(args.out)
    if out.is_dir() and any(out.iterdir()) and not args.force:
        raise FileExistsError(f"output folder {out} exists and is not empty; pass --force to write into it")
    vehicle = load_vehicle(args.urdf)
    summary = vehicle.summary()
    print(summary)
    drift = _drift_summary(vehicle)
    print(drift)
    status = compare.run(args)
    if status != 0:
        return status
    results = json.loads((out / "results.json").read_text())
    trajectories = {m: Trajectory.load(out / info["file"]) for m, info in results["references"].items()}

    from .plots import plot_trajectory

    for name, traj in trajectories.items():
        plot_trajectory(traj, out / "figures" / f"plan__{name}.png", title=f"{name}: planned reference",
                        overwrite=args.force)
    pages = []
    if not args.no_html:
        from .viewer import Playback

        (out / "playback").mkdir(exist_ok=True)
        for rec in results["runs"]:
            if rec.get("playback"):  # already written by the comparison (--html)
                pages.append(rec["playback"])
            elif (rec["seed"] == 0 and rec["controller"] in _PLAYBACK_CONTROLLERS
                    and rec["scenario"] in _PLAYBACK_SCENARIOS and rec["log"]):
                log = Trajectory.load(out / rec["log"])
                rel = f"playback/{rec['maneuver']}__{rec['controller']}__{rec['scenario']}.html"
                Playback(vehicle, trajectories[rec["maneuver"]], log).save_html(out / rel, overwrite=args.force)
                pages.append(rel)
    table = (out / "table.txt").read_text().rstrip()
    report = _report(summary, drift, _plan_rows(results, trajectories), results, table, pages,
                     time.perf_counter() - t_start)
    atomic_write_text(out / "report.md", report, overwrite=args.force)
    print(f"wrote {out / 'report.md'} ({len(pages)} playback pages, {time.perf_counter() - t_start:.0f} s in all)")
    return 0
