"""The main job's report (``report.md`` of ``deepleng run``): the plan table, the closed-loop
table and the playback links, built from a comparison's ``results.json``.

What the main job does, step by step, is in :mod:`deepleng_ctrl.cli.run`.
"""

from __future__ import annotations

import math

__all__ = ["main_job_report", "plan_rows", "margin_text"]



def plan_rows(results: dict, trajectories: dict) -> list:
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


def margin_text(row: dict) -> str:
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


def main_job_report(vehicle_summary: str, drift: str, plan_rows: list, results: dict, table: str, pages: list,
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
                     f"{_fmt(r['replay_drift'], '.3f')} | {margin_text(r)} |")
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

