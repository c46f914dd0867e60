"""``deepleng sweep``: a robustness map over a grid of scenario fields (the study is
:func:`deepleng_ctrl.studies.sweep.run_sweep`).

Every option of ``deepleng compare`` applies (references, simulation, execution, --resume)
except ``--scenarios``: the scenarios are the cells of ``--grid`` around ``--base-scenario``.
"""

from __future__ import annotations

import argparse
import time

from ..sim import SCENARIOS, get_scenario
from ..studies import sweep as _study
from ..studies.campaign import RunSettings
from ..studies.compare import text_table
from .common import csv_list
from .compare import (add_arguments, check_output_folder, check_study_options, execution_from_args,
                      prepared_references)

__all__ = ["register", "run", "DEFAULT_GRID"]

DEFAULT_GRID = ("mismatch=0,0.1,0.2,0.3", "current_speed=0,0.05,0.1")


def register(subparsers) -> None:
    """Add the ``sweep`` sub-command to the ``deepleng`` parser."""
    p = subparsers.add_parser("sweep", help="success rate and final errors over a grid of mismatch x current x ...",
                              description=_study.__doc__.split("\n\n")[0])
    add_arguments(p)
    for action in p._actions:  # compare's --scenarios: the sweep's scenarios are the grid's cells
        if action.dest == "scenarios":
            action.help = argparse.SUPPRESS
    p.add_argument("--grid", action="append", default=None, metavar="FIELD=v1,v2,...",
                   help=f"values of a Scenario field, repeatable (fields: {', '.join(_study.GRID_FIELDS)}; "
                        f"default: {' '.join(DEFAULT_GRID)})")
    p.add_argument("--base-scenario", default="nominal",
                   help=f"the scenario the grid changes, from {','.join(SCENARIOS)} (default %(default)s)")
    p.set_defaults(func=run, out="sweep_out", controllers="tvlqr,mpc", seeds=20, scenarios=None, figures="none",
                   keep_logs="failed")


def run(args: argparse.Namespace) -> int:
    from .. import load_vehicle

    if args.scenarios is not None:
        raise ValueError("deepleng sweep takes --grid and --base-scenario, not --scenarios")
    grid = _study.parse_grid(args.grid or DEFAULT_GRID)
    base = get_scenario(args.base_scenario)
    check_study_options(args, scenarios=False)
    controllers = csv_list(args.controllers)
    _study.grid_scenarios(base, grid)  # invalid values fail here, before anything is planned
    out = check_output_folder(args)
    execution = execution_from_args(args)
    settings = RunSettings(dt=args.dt, horizon=args.horizon, step=args.step, settle=args.settle,
                           goal_tolerance=args.goal_tolerance, first_seed=getattr(args, "first_seed", 0),
                           figures=args.figures, html=args.html, keep_logs=args.keep_logs)
    vehicle = load_vehicle(args.urdf)
    refs, info, failed = prepared_references(args, vehicle, out)
    t0 = time.perf_counter()
    doc = _study.run_sweep(vehicle, refs, controllers, grid, base=base, seeds=args.seeds, settings=settings,
                           out=out, execution=execution, resume=args.resume, overwrite=args.force,
                           reference_info=info, skipped=failed)
    print(_table(doc))
    print(f"wrote {out / 'sweep.json'} ({doc['runs']} runs in {len(doc['cells'])} cells, "
          f"{time.perf_counter() - t0:.0f} s) and {len(doc['figures'])} figures")
    return 0


def _table(doc: dict) -> str:
    from ..studies.sweep import cell_table

    return text_table(*cell_table(doc))
