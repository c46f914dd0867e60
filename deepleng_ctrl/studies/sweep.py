"""Robustness maps: success rate, final-error quantiles and saturation over a grid of
scenario fields (``deepleng sweep``).

A sweep takes a base :class:`~deepleng_ctrl.sim.Scenario` (default ``nominal``) and a grid of
values of its numeric fields, e.g. ``{"mismatch": [0, 0.1, 0.2], "current_speed": [0, 0.05,
0.1]}``; every cell of the grid is a scenario (the base with those fields replaced, named
``<field><value>_<field><value>``), flown by each controller on each maneuver with
``seeds`` Monte-Carlo seeds (a cell without random elements, e.g. mismatch 0 and no
current, runs once).  The runs are a campaign like ``deepleng compare``'s
(:func:`deepleng_ctrl.studies.compare.run_campaign`: the same dask execution, records and
``--resume``).

Per (maneuver, controller, cell): ``runs``, ``ok``, ``success_rate`` (status ok and final
position error <= goal tolerance), ``final_position_error`` statistics (median, mean,
p90, p95, max) [m], ``saturated_fraction`` mean and p95 (control steps whose command left the
input box), ``angle_stop_fraction_mean``.

Output folder: ``sweep.json`` (format ``"deepleng_ctrl.sweep"``, version 1: settings,
``grid`` (field -> values), ``base_scenario``, ``references``, ``controllers``, ``skipped``,
``cells``), ``figures/sweep__<maneuver>__<controller>.png`` (success rate over the first two
grid fields, the 95 % contour drawn; with more fields one figure per combination of the
others, ``..__<field><value>.png``), ``records/``, ``runs/`` (logs per ``--keep-logs``,
default failed), ``trajectories/``, ``campaign.json``.
"""

from __future__ import annotations

import itertools
import math
import sys
import time
from dataclasses import fields, replace
from pathlib import Path

import numpy as np

from ..io import atomic_write_json
from ..sim import Scenario, get_scenario
from .campaign import Execution, RunSettings
from .compare import _check_comparison, _controller_entries, _fmt, _reference_entries, _stats, group_runs, run_campaign

__all__ = ["SWEEP_FORMAT", "GRID_FIELDS", "cell_name", "grid_scenarios", "parse_grid", "run_sweep",
           "summarize_cells", "cell_table", "heatmap_figure"]

SWEEP_FORMAT = "deepleng_ctrl.sweep"
# the numeric Scenario fields a grid may range over
GRID_FIELDS = tuple(f.name for f in fields(Scenario)
                    if f.name in ("current_speed", "current_ou_sigma", "current_ou_tau", "added_mass_scale",
                                  "damping_scale", "buoyancy_scale", "mismatch", "fluid_density",
                                  "divergence_threshold"))


def parse_grid(items) -> dict:
    """``["mismatch=0,0.1", "current_speed=0,0.05"]`` -> ``{"mismatch": [0.0, 0.1], ...}``
    (ValueError for an unknown field, a repeated field, or values that are not numbers)."""
    grid = {}
    for item in items:
        name, sep, values = str(item).partition("=")
        name = name.strip()
        if not sep or not values.strip():
            raise ValueError(f"--grid takes FIELD=v1,v2,..., got {item!r}")
        if name not in GRID_FIELDS:
            raise ValueError(f"--grid: {name!r} is not a numeric Scenario field; choose from {GRID_FIELDS}")
        if name in grid:
            raise ValueError(f"--grid: {name!r} given twice")
        try:
            vals = [float(v) for v in values.split(",") if v.strip()]
        except ValueError:
            raise ValueError(f"--grid {name}: values must be numbers, got {values!r}") from None
        if len(set(vals)) != len(vals) or not all(math.isfinite(v) for v in vals):
            raise ValueError(f"--grid {name}: values must be finite and distinct, got {values!r}")
        grid[name] = vals
    if not grid:
        raise ValueError("a sweep needs at least one --grid FIELD=v1,v2,...")
    return grid


def cell_name(cell: dict) -> str:
    """``{"mismatch": 0.1, "current_speed": 0.05}`` -> ``"mismatch0.1_current_speed0.05"``."""
    return "_".join(f"{k}{v:g}" for k, v in cell.items())


def _float_grid(grid) -> dict:
    """``grid`` with every value a float, so that a grid given as ``{"mismatch": [0, 0.1]}``
    and the command line's ``mismatch=0,0.1`` are the same sweep (and resume each other)."""
    if not isinstance(grid, dict) or not grid:
        raise ValueError(f"grid must be a non-empty dict field -> values, got {grid!r}")
    out = {}
    for name, values in grid.items():
        try:
            out[name] = [float(v) for v in values]
        except (TypeError, ValueError):
            raise ValueError(f"grid {name}: values must be a list of numbers, got {values!r}") from None
    return out


def grid_scenarios(base: Scenario, grid: dict) -> list:
    """``[(cell dict, Scenario)]`` for every cell of the grid, in row-major order (the last
    field fastest); each Scenario validates its values (ValueError, e.g. mismatch >= 1)."""
    unknown = sorted(set(grid) - set(GRID_FIELDS))
    if unknown:
        raise ValueError(f"grid fields {unknown} are not numeric Scenario fields; choose from {GRID_FIELDS}")
    out, names = [], {}
    for values in itertools.product(*grid.values()):
        cell = dict(zip(grid, values))
        name = cell_name(cell)
        if name in names:  # values closer than cell_name's 6 significant digits
            raise ValueError(f"grid cells {names[name]} and {cell} have the same name {name!r}: values must differ "
                             "in their first 6 significant digits")
        names[name] = cell
        out.append((cell, replace(base, name=name, **cell)))
    return out


def summarize_cells(runs: list, cells: list) -> list:
    """The numbers of every (maneuver, controller, cell) (module docstring); ``cells`` is
    :func:`grid_scenarios`' list."""
    by_name = {sc.name: cell for cell, sc in cells}
    out = []
    for (man, ctrl, scn), rs in group_runs(runs).items():
        m = [r["metrics"] for r in rs]
        sat = [x["saturated_fraction"] for x in m]
        out.append({"maneuver": man, "controller": ctrl, "cell": by_name[scn], "scenario": scn, "runs": len(rs),
                    "ok": sum(r["status"] == "ok" for r in rs),
                    "success_rate": sum(bool(r["success"]) for r in rs) / len(rs),
                    "final_position_error": _stats((x["final_position_error"] for x in m), (90, 95)),
                    "saturated_fraction": {"mean": float(np.mean(sat)), "p95": float(np.percentile(sat, 95))},
                    "angle_stop_fraction_mean": float(np.mean([x["angle_stop_fraction"] for x in m]))})
    return out


def cell_table(doc: dict) -> tuple[list, list]:
    """The cells of a ``sweep.json`` dictionary as (column heads, rows of strings)."""
    names = list(doc["grid"])
    head = ["maneuver", "controller", *names, "runs", "success", "final median [m]", "final p95 [m]", "sat mean %"]
    rows = [[c["maneuver"], c["controller"], *(f"{c['cell'][f]:g}" for f in names), str(c["runs"]),
             f"{100 * c['success_rate']:.0f}%", _fmt(c["final_position_error"]["median"]),
             _fmt(c["final_position_error"]["p95"]), f"{100 * c['saturated_fraction']['mean']:.0f}"]
            for c in doc["cells"]]
    return head, rows


def heatmap_figure(cells: list, grid: dict, path: Path, title: str, overwrite: bool = False) -> None:
    """Success rate of one (maneuver, controller) over the first two grid fields (one row for
    a one-field grid) with each cell's value written in it and the 95 % contour; ``cells``
    must be that pair's cells at one value of any further field."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from ..viz.figures import save_figure

    names = list(grid)[:2]
    xs = grid[names[0]]
    ys = grid[names[1]] if len(names) > 1 else [0.0]
    z = np.full((len(ys), len(xs)), np.nan)
    for c in cells:
        i = ys.index(c["cell"][names[1]]) if len(names) > 1 else 0
        z[i, xs.index(c["cell"][names[0]])] = c["success_rate"]
    fig = Figure(figsize=(1.2 * len(xs) + 3.0, 0.9 * len(ys) + 2.2), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    im = ax.imshow(z, origin="lower", cmap="RdYlGn", vmin=0.0, vmax=1.0, aspect="auto",
                   extent=(-0.5, len(xs) - 0.5, -0.5, len(ys) - 0.5))
    for (i, j), val in np.ndenumerate(z):
        ax.text(j, i, "-" if np.isnan(val) else f"{100 * val:.0f}%", ha="center", va="center", fontsize=9)
    if len(xs) >= 2 and len(ys) >= 2 and np.nanmin(z) < 0.95 <= np.nanmax(z):
        cs = ax.contour(np.arange(len(xs)), np.arange(len(ys)), z, levels=[0.95], colors="k", linewidths=2)
        ax.clabel(cs, fmt={0.95: "95 %"}, fontsize=8)
    ax.set_xticks(range(len(xs)), [f"{v:g}" for v in xs])
    ax.set_xlabel(names[0])
    if len(names) > 1:
        ax.set_yticks(range(len(ys)), [f"{v:g}" for v in ys])
        ax.set_ylabel(names[1])
    else:
        ax.set_yticks([])
    fig.colorbar(im, ax=ax, label="success rate")
    ax.set_title(title, fontsize=10)
    save_figure(fig, path, overwrite=overwrite)


def _figures(cells: list, grid: dict, out: Path, goal_tolerance: float, overwrite: bool) -> list:
    """One heatmap per (maneuver, controller) and value combination of the fields past the
    second; returns their paths relative to ``out``."""
    rest = list(grid)[2:]
    (out / "figures").mkdir(parents=True, exist_ok=True)
    written = []
    pairs = sorted({(c["maneuver"], c["controller"]) for c in cells})
    for man, ctrl in pairs:
        mine = [c for c in cells if c["maneuver"] == man and c["controller"] == ctrl]
        for values in itertools.product(*(grid[f] for f in rest)):
            fixed = dict(zip(rest, values))
            sub = [c for c in mine if all(c["cell"][k] == v for k, v in fixed.items())]
            suffix = "".join(f"__{k}{v:g}" for k, v in fixed.items())
            rel = f"figures/sweep__{man}__{ctrl}{suffix}.png"
            title = (f"{man}, {ctrl}: success (final error <= {goal_tolerance:g} m)"
                     + "".join(f", {k} = {v:g}" for k, v in fixed.items()))
            heatmap_figure(sub, grid, out / rel, title, overwrite=overwrite)
            written.append(rel)
    return written


def run_sweep(vehicle, references: dict, controllers, grid: dict, *, base: Scenario | str = "nominal",
              seeds: int = 20, settings: RunSettings | None = None, out: Path | None = None,
              execution: Execution | None = None, resume: bool = False, overwrite: bool = False,
              reference_info: dict | None = None, stream=None, skipped: list | None = None) -> dict:
    """Run the sweep and return the ``sweep.json`` dictionary (module docstring); with ``out``
    the records, figures and ``sweep.json`` are written there.

    Parameters
    ----------
    vehicle, references, controllers : as for :func:`~deepleng_ctrl.studies.compare.run_comparison`.
    grid : field -> values (:func:`parse_grid`).
    base : the Scenario (or its name) whose fields the grid replaces.
    seeds : Monte-Carlo seeds per random cell (``settings.first_seed`` on).
    settings : the runs' settings (default :class:`RunSettings` with logs of failed runs kept).
    execution : where the runs execute (default serial).
    skipped : skip records made before the sweep (e.g. maneuvers whose planning failed),
        listed first in ``sweep.json``'s ``skipped``.
    """
    base = get_scenario(base) if isinstance(base, str) else base
    settings = RunSettings(keep_logs="failed") if settings is None else settings
    if out is None:
        settings = replace(settings, figures="none", html="none", keep_logs="none")
    grid = _float_grid(grid)  # one form for the cells, the fingerprint and sweep.json (0 and 0.0 alike)
    cells = grid_scenarios(base, grid)
    controllers, scenarios = _check_comparison(controllers, [sc for _, sc in cells], seeds)
    t0 = time.perf_counter()
    refs_info = _reference_entries(vehicle, references, reference_info, out, overwrite, resume)
    infos, specs, records = run_campaign("sweep", vehicle, references, controllers, scenarios, seeds, settings,
                                         out=out, execution=execution, resume=resume, overwrite=overwrite,
                                         extra_settings={"grid": grid, "base": base.to_dict()}, stream=stream)
    ctrl_info, not_built = _controller_entries(infos, references, stream)
    skipped = list(skipped or []) + not_built
    runs = [records[s.key] for s in specs]
    doc = {"format": SWEEP_FORMAT, "version": 1, "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
           "command": list(sys.argv), "settings": {**settings.__dict__, "seeds": int(seeds),
                                                   "maneuvers": list(references), "controllers": controllers},
           "grid": grid, "base_scenario": base.to_dict(), "references": refs_info, "controllers": ctrl_info,
           "skipped": skipped, "runs": len(runs), "cells": summarize_cells(runs, cells), "figures": []}
    if out is not None:
        doc["figures"] = _figures(doc["cells"], grid, out, settings.goal_tolerance, overwrite or resume)
    doc["wall_time"] = time.perf_counter() - t0
    if out is not None:
        atomic_write_json(out / "sweep.json", doc, overwrite=overwrite or resume)
    return doc
