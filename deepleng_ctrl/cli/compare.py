"""``deepleng compare``: the controller comparison's command line (the study itself is
:func:`deepleng_ctrl.studies.compare.run_comparison`)."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from .common import csv_list, run_command
from ..io import atomic_write_json, atomic_write_text
from ..sim import DEFAULT_STEP, SCENARIOS, get_scenario
from ..studies.compare import (CONTROLLER_NAMES, DEFAULT_CONTROLLERS, DEFAULT_MANEUVERS, DEFAULT_PLAN_MARGIN,
                               DEFAULT_SCENARIOS, DEFAULT_SCHEME, DEFAULT_THRUST_MARGIN, format_table,
                               plan_references, run_comparison)
from ..studies import compare as _study
from ..trajectory import Trajectory

__all__ = ["add_arguments", "add_campaign_arguments", "check_output_folder", "check_study_options",
           "execution_from_args", "execute",
           "register", "run", "main"]

def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--maneuvers", default=",".join(DEFAULT_MANEUVERS),
                   help="comma-separated maneuver names or TOML files (default: %(default)s)")
    p.add_argument("--controllers", default=",".join(DEFAULT_CONTROLLERS),
                   help=f"comma-separated from {','.join(CONTROLLER_NAMES)} (default: %(default)s)")
    p.add_argument("--scenarios", default=",".join(DEFAULT_SCENARIOS),
                   help=f"comma-separated from {','.join(SCENARIOS)} (default: %(default)s)")
    p.add_argument("--seeds", type=int, default=3, help="Monte-Carlo seeds per random scenario (default %(default)s)")
    p.add_argument("--first-seed", type=int, default=0,
                   help="run seeds FIRST_SEED .. FIRST_SEED + SEEDS - 1 (default 0; seeds >= 1000 are held out "
                        "from tuning)"),
    p.add_argument("--out", default="compare_out", help="output folder (default: %(default)s)")
    p.add_argument("--force", action="store_true", help="write into an existing non-empty output folder")
    p.add_argument("--trajectories", default=None,
                   help="folder with <maneuver>.npz references (default: plan them with the planner)")
    p.add_argument("--plan-margin", type=float, default=None,
                   help="plan with thruster angle and rate limits scaled by this factor for every maneuver, "
                        f"simulate with the full ones (default: each maneuver's angle_margin, else "
                        f"{DEFAULT_PLAN_MARGIN})")
    p.add_argument("--thrust-margin", type=float, default=None,
                   help="plan with the thrust limits scaled by this factor for every maneuver (default: each "
                        f"maneuver's thrust_margin, else {DEFAULT_THRUST_MARGIN})")
    p.add_argument("--scheme", default=DEFAULT_SCHEME,
                   help="transcription scheme to plan with ('maneuver' = each maneuver's own; on failure the "
                        "maneuver's own is tried) (default %(default)s)")
    p.add_argument("--dt", type=float, default=0.05, help="control period [s] (default %(default)s)")
    p.add_argument("--horizon", type=int, default=20, help="QP tracker horizon in steps (default %(default)s)")
    p.add_argument("--step", type=float, default=DEFAULT_STEP, help="fine integration step [s] (default %(default)s)")
    p.add_argument("--settle", type=float, default=0.0, help="simulate this long after the reference ends [s]")
    p.add_argument("--goal-tolerance", type=float, default=0.5, help="success radius [m] (default %(default)s)")
    p.add_argument("--html", choices=("none", "first", "all"), default="none",
                   help="self-contained meshcat playback page per run: none, first (the first seed) or all "
                        "(about 1.5 MB each) (default %(default)s)")
    p.add_argument("--figures", choices=("none", "first", "all"), default="first",
                   help="per-run figures: none, first (the first seed) or all (default %(default)s)")
    p.add_argument("--urdf", default=None, help="vehicle URDF (default: the packaged one)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--keep-logs", choices=("none", "failed", "all"), default="all",
                   help="which run logs to write to runs/: none, failed (not a success) or all (default %(default)s)")
    add_campaign_arguments(p)


def add_campaign_arguments(p: argparse.ArgumentParser) -> None:
    """Where the runs execute and how a campaign resumes (shared by compare, run and sweep)."""
    g = p.add_argument_group("execution (dask.distributed)")
    g.add_argument("--workers", type=int, default=None,
                   help="worker processes of the local dask cluster (default: one per core; 1 = serial)")
    g.add_argument("--serial", action="store_true", help="run in this process, one run after another")
    g.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="use an existing dask scheduler (e.g. tcp://10.0.0.5:8786) instead of a local cluster")
    g.add_argument("--dashboard-host", default="127.0.0.1",
                   help="interface the local cluster's dashboard binds to (default %(default)s)")
    g.add_argument("--retries", type=int, default=2, help="re-runs of a task that raised (default 2)")
    g.add_argument("--resume", action="store_true",
                   help="continue an interrupted campaign in --out: finished runs are kept, the settings must match")


def register(subparsers) -> None:
    """Add the ``compare`` sub-command to the ``deepleng`` parser."""
    p = subparsers.add_parser("compare", help="compare the controllers (open loop, TVLQR, QP tracker, NMPC, adaptive) "
                              "on maneuvers x scenarios x seeds",
                              description=_study.__doc__.split("\n\n")[0])
    add_arguments(p)
    p.set_defaults(func=run)


def _load_references(vehicle, names, folder, margin, thrust_margin, scheme):
    if folder is None:
        refs, info, failed = plan_references(vehicle, names, margin=margin, thrust_margin=thrust_margin,
                                             scheme=scheme)
        if not refs:
            raise ValueError("no maneuver could be planned: " + "; ".join(f["reason"] for f in failed))
        return refs, info, failed
    folder = Path(folder)
    if not folder.is_dir():
        if folder.exists():
            raise ValueError(f"--trajectories {folder} is not a folder (it must hold <maneuver>.npz files)")
        raise FileNotFoundError(f"--trajectories folder not found: {folder}")
    refs, info = {}, {}
    for name in names:
        key = Path(name).stem if name.endswith(".toml") else name
        path = folder / f"{key}.npz"
        if not path.is_file():
            raise FileNotFoundError(f"no reference {path} for maneuver {name!r}")
        refs[key] = Trajectory.load(path)
        info[key] = {"source": "loaded", "loaded_from": str(path), "plan_time": None,
                     "plan_margin": refs[key].metadata.get("plan_margin"),
                     "thrust_margin": refs[key].metadata.get("thrust_margin")}
    return refs, info, []


def check_study_options(args, *, scenarios: bool = True) -> None:
    """Fail fast, before anything is planned: the controller (and, unless ``scenarios`` is
    False, the scenario) names, ``--seeds``, ``--first-seed``, ``--workers``, ``--retries``,
    the margins (in (0, 1], and only when planning: not with ``--trajectories``) and the run
    settings (``--dt``, ``--horizon``, ``--step``, ``--settle``, ``--goal-tolerance``: the
    checks of :class:`~deepleng_ctrl.studies.campaign.RunSettings`, reported with the option's
    name)."""
    from ..studies.campaign import RunSettings

    # the names: known, unique, at least one of each (the sweep's scenarios are its grid's)
    try:
        _study._check_comparison(csv_list(args.controllers), csv_list(args.scenarios) if scenarios else ["nominal"],
                                 args.seeds)
    except ValueError as exc:
        raise _option_error(exc, ("seeds",)) from None
    if args.trajectories is not None:
        given = [f"--{n.replace('_', '-')}" for n in ("plan_margin", "thrust_margin") if getattr(args, n) is not None]
        if given:
            raise ValueError(f"{' and '.join(given)} appl{'y' if len(given) > 1 else 'ies'} to planning; the "
                             "references of --trajectories are already planned (their margins are in their "
                             "metadata): leave them out")
    else:
        _study.check_margins(args.plan_margin, args.thrust_margin, names=("--plan-margin", "--thrust-margin"))
    try:
        RunSettings(dt=args.dt, horizon=args.horizon, step=args.step, settle=args.settle,
                    goal_tolerance=args.goal_tolerance, first_seed=args.first_seed)
    except ValueError as exc:
        raise _option_error(exc, ("dt", "horizon", "step", "settle", "goal_tolerance", "first_seed")) from None
    _execution(args)  # --workers, --retries


def _option_error(exc: ValueError, fields) -> ValueError:
    """A library check's ``"<field> must ..."`` as the command line's ``"--<field> must ..."``
    (for the ``fields`` that are options of the same name)."""
    field, _, rest = str(exc).partition(" ")
    return ValueError(f"--{field.replace('_', '-')} {rest}" if field in fields else str(exc))


def _execution(args):
    from ..studies.campaign import Execution

    try:
        return Execution(workers=args.workers, serial=args.serial, scheduler=args.scheduler,
                         dashboard_host=args.dashboard_host, progress=not args.quiet, retries=args.retries)
    except ValueError as exc:
        raise _option_error(exc, ("workers", "retries")) from None


def execution_from_args(args):
    """The :class:`~deepleng_ctrl.studies.campaign.Execution` of the command-line options;
    with ``--scheduler``, ConnectionError unless a scheduler answers there (before anything
    is planned)."""
    from ..studies.campaign import check_scheduler

    execution = _execution(args)
    if args.scheduler is not None:
        check_scheduler(args.scheduler)
    return execution


def check_output_folder(args) -> Path:
    """``--out`` as a Path; refused if it is a file, or a non-empty folder without --force or
    --resume; with --resume it must hold a campaign."""
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"--out {out} exists and is not a folder")
    if args.resume and not (out / "campaign.json").is_file():
        raise FileNotFoundError(f"--resume: {out / 'campaign.json'} not found (nothing to resume in {out})")
    if out.is_dir() and any(out.iterdir()) and not (args.force or args.resume):
        raise FileExistsError(f"output folder {out} exists and is not empty; pass --force to write into it "
                              "or --resume to continue its campaign")
    return out


def resumed_references(out: Path, names) -> tuple[dict, dict, list]:
    """The references and their info saved by the interrupted campaign in ``out``."""
    info = json.loads((out / "references.json").read_text())
    refs = {}
    for name in names:
        key = Path(name).stem if name.endswith(".toml") else name
        if key not in info["references"]:
            raise ValueError(f"--resume: maneuver {key!r} is not in the campaign in {out}")
        refs[key] = Trajectory.load(out / "trajectories" / f"{key}.npz")
    return refs, {k: info["references"][k] for k in refs}, info["failed"]


def prepared_references(args, vehicle, out: Path) -> tuple[dict, dict, list]:
    """Planned or loaded references (or, with --resume, the campaign's own), their info and
    the maneuvers that failed; the info is kept in ``out/references.json`` for a resume."""
    names = csv_list(args.maneuvers)
    if args.resume:
        return resumed_references(out, names)
    refs, info, failed = _load_references(vehicle, names, args.trajectories, args.plan_margin,
                                          args.thrust_margin, None if args.scheme == "maneuver" else args.scheme)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "references.json", {"references": info, "failed": failed}, overwrite=args.force)
    return refs, info, failed


def execute(args, out: Path | None = None) -> tuple[Path, dict]:
    """Run the comparison of the options ``args`` (on the execution they choose); returns
    the output folder and the results (results.json, table.txt written).  ``out``: the folder
    a caller already had checked (:func:`check_study_options` and :func:`check_output_folder`
    ran), else both run here."""
    from .. import load_vehicle

    if out is None:
        check_study_options(args)
        out = check_output_folder(args)
    controllers = csv_list(args.controllers)
    scenarios = [get_scenario(s) for s in csv_list(args.scenarios)]
    execution = execution_from_args(args)
    vehicle = load_vehicle(args.urdf)
    refs, info, failed = prepared_references(args, vehicle, out)
    t0 = time.perf_counter()
    results = run_comparison(vehicle, refs, controllers, scenarios, seeds=args.seeds, dt=args.dt,
                             horizon=args.horizon, step=args.step, settle=args.settle,
                             goal_tolerance=args.goal_tolerance, out=out, overwrite=args.force,
                             figures=args.figures, html=args.html, progress=not args.quiet, reference_info=info,
                             first_seed=args.first_seed, keep_logs=args.keep_logs,
                             execution=execution, resume=args.resume, html_only=getattr(args, "html_only", ()))
    results["wall_time"] = time.perf_counter() - t0
    results["skipped"] = failed + results["skipped"]
    table = format_table(results["summary"])
    print(table)
    for s in results["skipped"]:
        print(f"skipped: {s['controller'] or 'maneuver'} on {s['maneuver']}: {s['reason']}")
    atomic_write_text(out / "table.txt", table + "\n", overwrite=args.force or args.resume)
    atomic_write_json(out / "results.json", results, overwrite=args.force or args.resume)
    print(f"wrote {out / 'results.json'} ({len(results['runs'])} runs, {results['wall_time']:.0f} s)")
    return out, results


def run(args) -> int:
    from ..studies.report import comparison_blocks, header_blocks, write_reports

    out, results = execute(args)
    blocks = header_blocks(f"deepleng compare: {out.name}", results, results["wall_time"]) + comparison_blocks(
        results, out)
    write_reports(blocks, out, title=f"deepleng compare: {out.name}", overwrite=args.force or args.resume)
    print(f"wrote {out / 'report.html'} and {out / 'report.md'}")
    return 0


def main(argv=None) -> int:
    """Stand-alone entry point (``apps/compare_controllers.py``)."""
    parser = argparse.ArgumentParser(prog="compare_controllers", description=_study.__doc__.split("\n\n")[0])
    add_arguments(parser)
    return run_command(run, parser.parse_args(argv), "compare")
