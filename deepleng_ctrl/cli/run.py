"""The main job, ``deepleng run`` (what ``bash run.sh`` does).

1. Load the vehicle, print its parameters and a short passive-drift simulation.
2. Plan the maneuvers (pole balancing, quarter helix, the monotonic and the rest-to-rest
   steep elevation) with the planner, with a margin on the limits (each maneuver's own
   ``angle_margin`` / ``thrust_margin`` or the defaults, see
   :func:`deepleng_ctrl.studies.compare.plan_references`).
3. Track them with every controller (open-loop feedforward, TVLQR, the proxsuite QP tracker)
   in every scenario (nominal, model mismatch, current, noise, and the combined
   mismatch-plus-current robustness scenario) with Monte-Carlo seeds
   (:func:`deepleng_ctrl.studies.compare.run_comparison`).
4. Write the output folder: everything ``deepleng compare`` writes (``results.json``,
   ``table.txt``, ``trajectories/``, ``runs/``, ``figures/``), plus ``figures/plan__<m>.png``
   (the paper's Figures 3-5), ``playback/<m>__<controller>__<scenario>__s0.html`` (self-contained
   meshcat playback of seed 0 of TVLQR and the QP tracker, nominal and combined, reference as
   ghost, made by the workers with their runs) and ``report.md`` / ``report.html`` (a readable
   summary; the page is self-contained, figures embedded).
5. The runs execute on every core (a local dask cluster, see
   :mod:`deepleng_ctrl.studies.campaign`; ``--serial`` for one process) and an interrupted job
   continues with ``--resume``.

The output folder is never overwritten silently: an existing non-empty folder is refused
unless ``--force`` (or ``--resume``).  Every option of ``deepleng compare`` is accepted.
"""

from __future__ import annotations

import argparse
import io
import time
from contextlib import redirect_stdout

from ..model import load_vehicle
from ..trajectory import Trajectory
from ..studies.report import main_job_blocks, plan_rows, write_reports
from .compare import add_arguments, check_output_folder, check_study_options, execute as execute_comparison
from .info import passive_drift

__all__ = ["register", "run", "DEFAULT_RUN_SCENARIOS", "DEFAULT_RUN_SEEDS"]

DEFAULT_RUN_SCENARIOS = ("nominal", "mismatch", "current", "noise", "combined")
DEFAULT_RUN_SEEDS = 5
_PLAYBACK_CONTROLLERS = ("mpc", "tvlqr")
_PLAYBACK_SCENARIOS = ("nominal", "combined")


def register(subparsers) -> None:
    """Add the ``run`` sub-command to the ``deepleng`` parser."""
    p = subparsers.add_parser("run", help="the main job: plan, track, compare, write the report and figures",
                              description=__doc__.split("\n\n")[0])
    add_arguments(p)
    p.set_defaults(func=run, out="deepleng_out", scenarios=",".join(DEFAULT_RUN_SCENARIOS),
                   seeds=DEFAULT_RUN_SEEDS)
    p.add_argument("--no-html", action="store_true",
                   help="skip the curated HTML playback pages (TVLQR and QP tracker, nominal and combined, seed 0)")


def _drift_summary(vehicle) -> str:
    buf = io.StringIO()
    with redirect_stdout(buf):
        passive_drift(vehicle, pitch_deg=10.0, seconds=20.0)
    return buf.getvalue().rstrip()


def run(args: argparse.Namespace) -> int:
    t_start = time.perf_counter()
    check_study_options(args)  # before the summary and the 20 s drift
    out = check_output_folder(args)
    vehicle = load_vehicle(args.urdf)
    summary = vehicle.summary()
    print(summary)
    drift = _drift_summary(vehicle)
    print(drift)
    if not args.no_html and args.html == "none":  # the curated pages, made by the workers with their runs
        args.html = "first"
        args.html_only = tuple((c, s) for c in _PLAYBACK_CONTROLLERS for s in _PLAYBACK_SCENARIOS)
    out, results = execute_comparison(args, out)
    trajectories = {m: Trajectory.load(out / info["file"]) for m, info in results["references"].items()}

    from ..viz.figures import plot_trajectory  # lazily: matplotlib

    for name, traj in trajectories.items():
        plot_trajectory(traj, out / "figures" / f"plan__{name}.png", title=f"{name}: planned reference",
                        overwrite=args.force or args.resume)
    pages = [rec["playback"] for rec in results["runs"] if rec.get("playback")]
    blocks = main_job_blocks(summary, drift, plan_rows(results, trajectories), results, out, pages,
                             time.perf_counter() - t_start)
    write_reports(blocks, out, title="deepleng_ctrl run report", overwrite=args.force or args.resume)
    print(f"wrote {out / 'report.md'} and {out / 'report.html'} ({len(pages)} playback pages, "
          f"{time.perf_counter() - t_start:.0f} s in all)")
    return 0
