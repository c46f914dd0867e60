"""The reports of an output folder, ``report.md`` and ``report.html``, built from one
structure (a list of :class:`Block`): the main job's (``deepleng run``: vehicle, plans, the
closed-loop table, figures, playback links) and a comparison's (``deepleng compare``: the
table, the error and robustness figures, the playback links).

``report.html`` is one self-contained page (inline CSS, figures embedded as base64 PNG, no
script, no request to anything): it opens from the folder, mailed or offline; the playback
pages it links are the folder's own files.

What the main job does, step by step, is in :mod:`deepleng_ctrl.cli.run`.
"""

from __future__ import annotations

import base64
import html as _html
import math
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["Block", "comparison_blocks", "header_blocks", "main_job_blocks", "main_job_report", "margin_text", "plan_rows",
           "to_html", "to_markdown", "write_reports"]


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


@dataclass
class Block:
    """One piece of a report.

    kind : "heading" (``text``, ``level`` 1-3), "text" (``text``, a paragraph; ``**x**`` is
        bold), "code" (``text``, preformatted), "table" (``head``, ``rows`` of strings),
        "figure" (``path`` relative to the folder, ``text`` the caption), "links"
        (``items``: (label, relative path) pairs).
    """

    kind: str
    text: str = ""
    level: int = 2
    head: list = field(default_factory=list)
    rows: list = field(default_factory=list)
    path: str = ""
    items: list = field(default_factory=list)


def _scenarios_text(results: dict) -> str:
    return "Scenarios: " + "; ".join(f"**{name}** {_scenario_text(sc)}"
                                     for name, sc in results["settings"]["scenarios"].items()) + "."


def _figure_blocks(folder: Path, stems, caption) -> list:
    """The figures ``folder/figures/<stem>.png`` of this study that exist, in the order of
    ``stems`` (named from the results, not globbed: a folder reused with ``--force`` may
    still hold an earlier study's figures)."""
    figures = Path(folder) / "figures"
    return [Block("figure", path=f"figures/{stem}.png", text=caption(stem))
            for stem in dict.fromkeys(stems) if (figures / f"{stem}.png").is_file()]


def comparison_blocks(results: dict, folder: Path, pages=()) -> list:
    """The closed-loop part of a report: the scenarios, the summary table, the robustness
    and error figures found in ``folder/figures``, and the playback pages (``pages`` plus
    those the runs recorded)."""
    from .compare import summary_table

    head, rows = summary_table(results["summary"])
    blocks = [Block("heading", "Closed loop (paper Figures 6-8: `figures/<maneuver>__<controller>__<scenario>__s0.png`)"),
              Block("text", _scenarios_text(results)), Block("table", head=head, rows=rows)]
    for s in results.get("skipped", []):
        blocks.append(Block("text", f"Skipped: {s.get('controller') or 'maneuver'} on {s['maneuver']}: {s['reason']}"))
    made = results["settings"].get("figures", "first") != "none"
    summary = results["summary"] if made else []
    robust = _figure_blocks(folder, [f"robustness__{r['maneuver']}" for r in summary],
                            lambda stem: f"{stem.split('__', 1)[1]}: success rate and "
                            "final position error per scenario and controller")
    errors = _figure_blocks(folder, [f"errors__{r['maneuver']}__{r['scenario']}" for r in summary],
                            lambda stem: "position error, first seed: "
                            + stem.split("__", 1)[1].replace("__", ", scenario "))
    if robust:
        blocks += [Block("heading", "Robustness", level=3), *robust]
    if errors:
        blocks += [Block("heading", "Position error of each controller", level=3), *errors]
    links = list(dict.fromkeys([*pages, *(r["playback"] for r in results["runs"] if r.get("playback"))]))
    if links:
        blocks += [Block("heading", "Playback in the browser"),
                   Block("text", "Self-contained pages (no server needed): the solid vehicle is the simulated run, "
                                 "the ghost the reference, the red arrow the thrust force."),
                   Block("links", items=[(p, p) for p in links])]
    blocks.append(Block("text", "Full data: `results.json` (schema in `deepleng_ctrl/studies/compare.py` and the "
                                "README), one record per run in `records/`, simulation logs in `runs/` (`deepleng "
                                "view trajectories/<m>.npz --log runs/<run>.npz`)."))
    return blocks


def header_blocks(title: str, results: dict, wall: float | None) -> list:
    """The title and the settings paragraph of a comparison's report."""
    st = results["settings"]
    took = "" if wall is None else f" in {wall:.0f} s"
    return [Block("heading", title, level=1),
            Block("text", f"Created {results['created']}{took}.  Settings: control period {st['dt']} s, "
                          f"QP horizon {st['horizon']} steps, integration step {st['step']} s, {st['seeds']} "
                          f"Monte-Carlo seeds per random scenario, success = final position error <= "
                          f"{st['goal_tolerance']} m.")]


def main_job_blocks(vehicle_summary: str, drift: str, plan_rows: list, results: dict, folder: Path, pages: list,
                    wall: float) -> list:
    """The main job's report: settings, vehicle, plans, then :func:`comparison_blocks`."""
    blocks = [*header_blocks("deepleng_ctrl run report", results, wall),
              Block("heading", "Vehicle"), Block("code", vehicle_summary + "\n\n" + drift),
              Block("heading", "Plans (paper Figures 3-5: `figures/plan__<maneuver>.png`)"),
              Block("table", head=["maneuver", "scheme", "knots", "duration [s]", "IPOPT status", "iterations",
                                   "solve [s]", "max defect (numeric model)", "open-loop RK4 drift [m]",
                                   "limits margin (angles, thrust)"],
                    rows=[[str(r["maneuver"]), str(r["scheme"]), str(r["knots"]), _fmt(r["duration"], ".2f"),
                           str(r["status"]), str(r["iterations"]), _fmt(r["solve_time"], ".3f"),
                           _fmt(r["defect_max"], ".1e"), _fmt(r["replay_drift"], ".3f"), margin_text(r)]
                          for r in plan_rows])]
    blocks += _figure_blocks(folder, [f"plan__{r['maneuver']}" for r in plan_rows],
                             lambda stem: f"{stem[6:]}: planned reference")
    return blocks + comparison_blocks(results, folder, pages)


def main_job_report(vehicle_summary: str, drift: str, plan_rows: list, results: dict, table: str, pages: list,
                    wall: float, folder: Path | None = None) -> str:
    """The main job's ``report.md`` (``table`` is unused: the table comes from the summary)."""
    return to_markdown(main_job_blocks(vehicle_summary, drift, plan_rows, results, folder or Path("."), pages, wall))


def _md_cell(text: str) -> str:
    return str(text).replace("|", "\\|")


def to_markdown(blocks: list) -> str:
    """The blocks as Markdown (figures as image links relative to the folder)."""
    lines = []
    for b in blocks:
        if b.kind == "heading":
            lines += ["#" * b.level + " " + b.text, ""]
        elif b.kind == "text":
            lines += [b.text, ""]
        elif b.kind == "code":
            lines += ["```", b.text, "```", ""]
        elif b.kind == "table":
            lines += ["| " + " | ".join(map(_md_cell, b.head)) + " |", "|" + "---|" * len(b.head)]
            lines += ["| " + " | ".join(map(_md_cell, r)) + " |" for r in b.rows]
            lines.append("")
        elif b.kind == "figure":
            lines += [f"![{b.text}]({b.path})", ""]
        elif b.kind == "links":
            lines += [f"* [{label}]({href})" for label, href in b.items] + [""]
        else:
            raise ValueError(f"unknown report block kind {b.kind!r}")
    return "\n".join(lines)


_CSS = """body { font: 15px/1.45 -apple-system, 'Segoe UI', Helvetica, Arial, sans-serif; color: #1b1f24;
  max-width: 1200px; margin: 2em auto; padding: 0 1.5em; }
h1, h2, h3 { line-height: 1.2; } h2 { border-bottom: 1px solid #d0d7de; padding-bottom: .3em; margin-top: 1.6em; }
pre { background: #f6f8fa; padding: .8em; overflow-x: auto; font-size: 12px; }
code { background: #f6f8fa; padding: 0 .25em; font-size: 90%; }
table { border-collapse: collapse; font-size: 12.5px; margin: .6em 0; display: block; overflow-x: auto; }
th, td { border: 1px solid #d0d7de; padding: 3px 7px; text-align: left; white-space: nowrap; }
th { background: #f0f3f6; } tr:nth-child(even) td { background: #fafbfc; }
figure { margin: 1em 0; } figure img { max-width: 100%; border: 1px solid #e5e8eb; }
figcaption { font-size: 13px; color: #57606a; }"""


def _inline(text: str) -> str:
    """Escaped text with ``**bold**`` and ```code``` spans."""
    import re

    out = _html.escape(text)
    out = re.sub(r"\*\*(.+?)\*\*", r"<b>\1</b>", out)
    return re.sub(r"`([^`]+)`", r"<code>\1</code>", out)


def _html_block(b: Block, folder: Path) -> str:
    if b.kind == "heading":
        return f"<h{b.level}>{_inline(b.text)}</h{b.level}>"
    if b.kind == "text":
        return f"<p>{_inline(b.text)}</p>"
    if b.kind == "code":
        return f"<pre>{_html.escape(b.text)}</pre>"
    if b.kind == "table":
        head = "".join(f"<th>{_html.escape(h)}</th>" for h in b.head)
        rows = "".join("<tr>" + "".join(f"<td>{_html.escape(c)}</td>" for c in r) + "</tr>" for r in b.rows)
        return f"<table><thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>"
    if b.kind == "figure":
        data = base64.b64encode((Path(folder) / b.path).read_bytes()).decode("ascii")
        return (f'<figure><img alt="{_html.escape(b.text)}" src="data:image/png;base64,{data}">'
                f"<figcaption>{_html.escape(b.text)} (<code>{_html.escape(b.path)}</code>)</figcaption></figure>")
    if b.kind == "links":
        return "<ul>" + "".join(f'<li><a href="{_html.escape(href)}">{_html.escape(label)}</a></li>'
                                for label, href in b.items) + "</ul>"
    raise ValueError(f"unknown report block kind {b.kind!r}")


def to_html(blocks: list, folder: Path, title: str = "deepleng_ctrl report") -> str:
    """The blocks as one self-contained HTML page: CSS inline, the figures (PNG files under
    ``folder``) embedded as base64, links relative to the folder."""
    body = "\n".join(_html_block(b, folder) for b in blocks)
    return (f'<!DOCTYPE html>\n<html lang="en">\n<head><meta charset="utf-8"><title>{_html.escape(title)}</title>\n'
            f'<meta name="viewport" content="width=device-width, initial-scale=1">\n<style>\n{_CSS}\n</style></head>\n'
            f"<body>\n{body}\n</body>\n</html>\n")


def write_reports(blocks: list, folder: Path, *, title: str, overwrite: bool = False) -> tuple[Path, Path]:
    """Write ``report.md`` and ``report.html`` of ``blocks`` into ``folder`` (atomically).

    Both are rendered before either is written, so a page that cannot be rendered (e.g. an
    unreadable figure) leaves neither file behind; without ``overwrite`` both names are
    checked first."""
    from ..io import atomic_write_text, check_target

    folder = Path(folder)
    paths = tuple(check_target(folder / name, overwrite) for name in ("report.md", "report.html"))
    texts = to_markdown(blocks), to_html(blocks, folder, title)
    return tuple(atomic_write_text(path, text, overwrite=overwrite) for path, text in zip(paths, texts))


def _scenario_text(sc: dict) -> str:
    """One line saying what a scenario (its ``Scenario.to_dict()``) changes from still water
    and the nominal plant."""
    parts = []
    if sc.get("added_mass_scale", 1.0) != 1.0 or sc.get("damping_scale", 1.0) != 1.0:
        parts.append(f"added mass x {sc.get('added_mass_scale', 1.0):g}, damping x {sc.get('damping_scale', 1.0):g}")
    if any(sc.get("current") or ()):
        parts.append(f"constant current {tuple(sc['current'])} m/s")
    if sc.get("mismatch"):
        parts.append(f"added mass and damping x U[{1 - sc['mismatch']:.2f}, {1 + sc['mismatch']:.2f}]")
    if sc.get("current_speed"):
        parts.append(f"{sc['current_speed']} m/s current in a random horizontal direction")
    if sc.get("current_ou_sigma"):
        parts.append(f"slowly varying current (std {sc['current_ou_sigma']} m/s, {sc['current_ou_tau']} s)")
    if sc.get("noise_std") is not None:
        parts.append("state-estimate noise")
    if sc.get("initial_offset_std") is not None or sc.get("initial_offset") is not None \
            or sc.get("initial_world_offset") is not None:
        parts.append("initial offset")
    if sc.get("buoyancy_surplus"):
        parts.append(f"buoyancy surplus U[-{100 * sc['buoyancy_surplus']:g}, +{100 * sc['buoyancy_surplus']:g}] % of "
                     "the weight")
    if sc.get("com_shift_max"):
        parts.append(f"CG shifted up to {1000 * sc['com_shift_max']:g} mm along the hull")
    for t, f in sc.get("thrust_limit_schedule") or ():
        parts.append(f"thrust limit {f:g} N from t = {t:g} s"
                     + (" (reported to the trackers)" if sc.get("thrust_limit_reported") else ""))
    if sc.get("sensors", "state") != "state":
        parts.append(f"{sc['sensors']} sensors and the filter")
    if sc.get("estimate_error_std") is not None:
        parts.append("initial estimate error")
    return ", ".join(parts) if parts else "(no disturbance)"

