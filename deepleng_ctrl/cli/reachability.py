"""``deepleng reachability``: the command line of the reachability oracle
(:mod:`deepleng_ctrl.studies.reachability`)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from ..checks import check_positive
from ..io import atomic_write_json, check_target
from ..studies.reachability import (RESULTS_FORMAT, best_achievable, format_table, knowledge_ablation,
                                    reachable_from, recorded_scenario, run_key, select_runs, summarize_reachability,
                                    ablation_text)
from ..trajectory import Trajectory
from .common import csv_list, run_command

__all__ = ["add_arguments", "register", "run", "main"]

_APP_DOC = """Reachability of missed Monte-Carlo runs: physics or controller?

Reads a ``deepleng compare`` output folder (``results.json`` and ``trajectories/``), takes
the runs that missed the goal tolerance (or every run with ``--all``), and for each distinct
(maneuver, scenario, seed) runs :func:`deepleng_ctrl.studies.reachability.best_achievable`: the
smallest final position error any admissible input achieves on that run's true plant
(mismatched added mass and damping, the constant current) with perfect knowledge, the
planner's hard-goal status, and a closed-loop check (TVLQR on the true model).  Prints a
table and writes a JSON file (never overwriting one without ``--force``).  The file is
rewritten whole after every run (``"complete": false`` until the last), so an interrupted
check keeps what it did and ``--resume`` goes on from there::

    python apps/reachability.py /tmp/reach_mc                 # failed runs of any controller
    python apps/reachability.py /tmp/reach_mc --controllers mpc --out reach.json --force

Output JSON: ``format = "deepleng_ctrl.reachability"``, ``version = 1``, ``source`` (the
results folder), ``settings`` (tolerance, knots, hard_goal, refine, max_iter,
closed_loop_dt, selection), ``runs`` (one per (maneuver, scenario, seed): the oracle's dict
without the plan trajectory, plus ``tracker_errors`` {controller: final position error [m]}
and ``tracker_success`` {controller: bool} from ``results.json``), ``summary`` (per
maneuver: runs, reachable, unreachable), ``wall_time`` [s] (of this invocation),
``complete`` (bool: every selected run is in ``runs``).
"""



def _csv(text):
    return None if text is None else csv_list(text)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The app's options (``apps/reachability.py``; also usable as a ``deepleng`` sub-command)."""
    p.add_argument("results", help="a deepleng compare output folder (results.json, trajectories/)")
    p.add_argument("--all", action="store_true", help="every run, not only the failed ones")
    p.add_argument("--controllers", default=None,
                   help="comma-separated controllers whose failures count (default: all in the results)")
    p.add_argument("--maneuvers", default=None, help="comma-separated maneuvers (default: all)")
    p.add_argument("--tolerance", type=float, default=None,
                   help="success radius [m] (default: the comparison's goal_tolerance)")
    p.add_argument("--knots", type=int, default=None, help="oracle knots (default: the reference's)")
    p.add_argument("--no-hard-goal", action="store_true", help="skip the planner's hard-goal check")
    p.add_argument("--no-refine", action="store_true", help="only the start from the reference")
    p.add_argument("--no-closed-loop", action="store_true", help="skip the TVLQR-on-the-true-model checks")
    p.add_argument("--no-thrust-search", action="store_true",
                   help="skip the bisection for the smallest thrust limit that still reaches")
    p.add_argument("--current-search", action="store_true",
                   help="also search the largest current speed (realized direction) that still reaches")
    p.add_argument("--ablation", action="store_true",
                   help="also re-plan and track knowing only the current / only the mismatch / neither "
                        "(knowledge_ablation)")
    p.add_argument("--known-from", type=float, default=None, metavar="SECONDS",
                   help="also ask, per failed controller, whether the goal was still reachable from the "
                        "controller's own true state SECONDS after the start with the truth known from then on "
                        "(needs the run logs: deepleng compare --keep-logs failed or all)")
    p.add_argument("--max-iter", type=int, default=500, help="IPOPT iteration cap per solve (default 500)")
    p.add_argument("--limit", type=int, default=None, help="at most this many runs (the first ones)")
    p.add_argument("--out", default=None, help="output JSON (default: RESULTS/reachability.json)")
    p.add_argument("--force", action="store_true", help="overwrite the output JSON")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted check in --out: its runs are kept, the others checked "
                        "(the settings must be the same)")
    p.add_argument("--urdf", default=None, help="vehicle URDF (default: the packaged one)")


def register(subparsers) -> None:
    """Add a ``reachability`` sub-command to the ``deepleng`` parser."""
    p = subparsers.add_parser("reachability", help="could the missed Monte-Carlo runs have reached the goal?",
                              description=_APP_DOC.split("\n\n")[1].replace("\n", " ").replace("``", ""))
    add_arguments(p)
    p.set_defaults(func=run)


def main(argv=None) -> int:
    """Stand-alone entry point (``apps/reachability.py``); returns the exit code."""
    p = argparse.ArgumentParser(prog="reachability", description=_APP_DOC,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    return run_command(run, p.parse_args(argv), "reachability")


def _load_results(args) -> tuple:
    """The comparison's folder, its ``results.json``, the output path and the tolerance [m]."""
    folder = Path(args.results)
    res_path = folder / "results.json"
    if not res_path.is_file():
        raise FileNotFoundError(f"no results.json in {folder}")
    out = Path(args.out) if args.out else folder / "reachability.json"
    if args.resume and args.force:
        raise ValueError("--resume keeps the runs in --out and --force replaces them: give one")
    out = check_target(out, args.force or args.resume, "--out", how="--resume to continue it or --force")
    if args.resume and not out.is_file():
        raise FileNotFoundError(f"--resume: {out} not found (nothing to resume)")
    try:
        results = json.loads(res_path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{res_path} is not valid JSON ({exc})") from None
    fmt = results.get("format") if isinstance(results, dict) else None
    if fmt != "deepleng_ctrl.compare":
        raise ValueError(f"{res_path} is not a deepleng compare results file (format {fmt!r})")
    if not isinstance(results.get("settings"), dict):
        raise ValueError(f"{res_path} has no 'settings' (the comparison's dt and tolerance)")
    tol = args.tolerance if args.tolerance is not None else results["settings"].get("goal_tolerance", 0.5)
    tol = check_positive(tol, "--tolerance", "m")
    settle = results["settings"].get("settle", 0.0) or 0.0
    if settle != 0.0:
        raise ValueError(f"{res_path}: the comparison ran with --settle {settle} s, so its runs were judged "
                         f"{settle} s after the reference's end; the oracle plans to the reference's end and "
                         "would answer another question (not supported)")
    if args.known_from is not None:
        check_positive(args.known_from, "--known-from", "s")
    if args.limit is not None and args.limit < 1:
        raise ValueError(f"--limit must be >= 1, got {args.limit}")
    return folder, res_path, out, results, tol


def _reference(refs: dict, results: dict, folder: Path, man: str) -> Trajectory:
    """The comparison's reference of maneuver ``man`` (loaded once, cached in ``refs``)."""
    if man not in refs:
        info = results.get("references", {}).get(man) or {}
        path = folder / (info.get("file") or f"trajectories/{man}.npz")
        if not path.is_file():
            raise FileNotFoundError(f"reference {path} of maneuver {man!r} not found")
        refs[man] = Trajectory.load(path)
    return refs[man]


def _check_run(vehicle, ref: Trajectory, results: dict, key: tuple, ent: dict, tol: float, args) -> dict:
    """The oracle's row of one (maneuver, scenario, seed), with the trackers' errors."""
    man, scn, seed = key
    dt = float(results["settings"].get("dt", 0.05))
    scenario = recorded_scenario(results, scn)
    r = best_achievable(vehicle, ref, scenario, seed, tolerance=tol, knots=args.knots,
                        hard_goal=not args.no_hard_goal, refine=not args.no_refine, max_iter=args.max_iter,
                        thrust_search=not args.no_thrust_search, current_search=args.current_search,
                        closed_loop_dt=None if args.no_closed_loop else dt)
    r.pop("trajectory", None)
    r["maneuver"] = man
    r["tracker_errors"], r["tracker_success"] = ent["errors"], ent["success"]
    r["informed"] = None if args.known_from is None else _informed(vehicle, ref, scenario, seed, ent, tol, dt, args)
    r["ablation"] = None
    if args.ablation:
        r["ablation"] = knowledge_ablation(vehicle, ref, scenario, seed, knowledge=("current", "mismatch", "none"),
                                           tolerance=tol, dt=dt, max_iter=args.max_iter)
    return r


def _informed(vehicle, ref: Trajectory, scenario, seed: int, ent: dict, tol: float, dt: float, args) -> dict:
    """Per failed controller: :func:`reachable_from` its own logged true state at
    ``--known-from`` seconds (``{"error": ...}`` where the run's log was not kept)."""
    out = {}
    for ctrl, ok in ent["success"].items():
        if ok:
            continue
        log = ent["logs"].get(ctrl)
        path = None if log is None else Path(args.results) / log
        if path is None or not path.is_file():
            out[ctrl] = {"error": "run log not kept (deepleng compare --keep-logs failed)"}
            continue
        run_log = Trajectory.load(path)
        if run_log.t[-1] < ref.t0 + args.known_from - 1e-9:  # stopped early: no state there, only extrapolation
            out[ctrl] = {"error": f"run log ends at {run_log.t[-1] - ref.t0:.3f} s (status "
                                  f"{run_log.metadata.get('status', '?')}), before --known-from {args.known_from} s"}
            continue
        x_start = run_log.state(ref.t0 + args.known_from)
        out[ctrl] = reachable_from(vehicle, ref, scenario, seed, args.known_from, x_start, tolerance=tol,
                                   max_iter=args.max_iter, refine=not args.no_refine,
                                   closed_loop_dt=None if args.no_closed_loop else dt)
    return out


def _progress_line(i: int, n: int, key: tuple, ent: dict, r: dict, seconds: float) -> str:
    man, scn, seed = key
    errs = ", ".join(f"{c} {e:.3f}" for c, e in ent["errors"].items() if e is not None)
    cl = r.get("closed_loop") or {}
    tn = (r.get("thrust_needed") or {}).get("thrust_needed")
    return (f"[{i + 1}/{n}] {man} {scn} s{seed}: trackers {errs} m; oracle min "
            f"{r['min_error'] if r['min_error'] is None else round(r['min_error'], 4)} m ({r['status']}), "
            f"hard goal {(r.get('hard_goal') or {}).get('status', '-')}, true-model TVLQR on the plan "
            f"{cl.get('final_error_to_goal', float('nan')):.3f} m, thrust needed "
            f"{'-' if tn is None else f'{tn:.1f} N'}{ablation_text(r.get('ablation'))} ({seconds:.1f} s)")


def _print_summary(rows: list, summary: dict, tol: float, all_runs: bool) -> None:
    table_rows = [{**r, "controller": c, "tracker_error": e}
                  for r in rows for c, e in r["tracker_errors"].items() if all_runs or not r["tracker_success"][c]]
    print(format_table(table_rows))
    for man, s in summary.items():
        unsolved = s.get("no_feasible_solve", 0)
        print(f"{man}: {s['runs']} runs, {s['reachable']} reachable with perfect knowledge, {s['unreachable']} not"
              + (f", {unsolved} without a feasible solve (no verdict; see each run's status)" if unsolved else "") + "; "
              f"TVLQR on the true model within {tol} m in {s['closed_loop_within_tolerance']}")
        abl = {k[len("within_tolerance_knowing_"):]: v for k, v in s.items()
               if k.startswith("within_tolerance_knowing_")}
        if abl:
            print("  re-planned and tracked knowing only: " + ", ".join(f"{k} {v}/{s['runs']}" for k, v in abl.items())
                  + f" within {tol} m")


def _settings(args, tol: float) -> dict:
    """What decides the check's rows (a resumed file must have been made with the same)."""
    return {"tolerance": tol, "knots": args.knots, "hard_goal": not args.no_hard_goal,
            "refine": not args.no_refine, "max_iter": args.max_iter,
            "closed_loop": not args.no_closed_loop, "thrust_search": not args.no_thrust_search,
            "current_search": bool(args.current_search), "ablation": bool(args.ablation),
            "known_from": args.known_from, "all": bool(args.all),
            "controllers": _csv(args.controllers), "maneuvers": _csv(args.maneuvers)}


def _resumed_rows(out: Path, source: str, settings: dict) -> list:
    """The runs of the interrupted check in ``out`` (ValueError if it is another check's)."""
    try:
        old = json.loads(out.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"--resume: {out} is not valid JSON ({exc})") from None
    if not isinstance(old, dict) or old.get("format") != RESULTS_FORMAT or not isinstance(old.get("runs"), list):
        raise ValueError(f"--resume: {out} is not a deepleng reachability file")
    same_source = Path(str(old.get("source"))).resolve() == Path(source).resolve()  # "mc" and "/abs/mc" alike
    if not same_source or old.get("settings") != json.loads(json.dumps(settings)):
        raise ValueError(f"--resume: {out} was made from another results folder or with other options "
                         f"(source {old.get('source')!r}, settings {old.get('settings')}); use --force to start over")
    return old["runs"]


def run(args) -> int:
    """Run the app on parsed arguments (see :func:`add_arguments`); returns 0."""
    from .. import load_vehicle

    folder, res_path, out, results, tol = _load_results(args)
    selected = select_runs(results, all_runs=args.all, controllers=_csv(args.controllers),
                           maneuvers=_csv(args.maneuvers))
    if args.limit is not None:
        selected = selected[:args.limit]
    if not selected:
        print(f"reachability: no {'' if args.all else 'failed '}runs selected in {res_path}; nothing to check"
              + ("" if args.all else " (--all checks every run)"), file=sys.stderr)
    if args.known_from is not None:  # before any solve: a start after a maneuver's end has nothing to plan
        for man in sorted({key[0] for key, _ in selected}):
            duration = (results.get("references", {}).get(man) or {}).get("duration")
            if duration is not None and args.known_from >= float(duration):
                raise ValueError(f"--known-from {args.known_from} s is not inside maneuver {man!r} "
                                 f"(its reference lasts {float(duration):.3f} s)")
    settings = _settings(args, tol)
    rows = _resumed_rows(out, str(folder), settings) if args.resume else []
    done = {run_key(r) for r in rows}
    if args.resume:
        print(f"reachability: resuming {out}: {sum(k in done for k, _ in selected)} of {len(selected)} runs "
              "already checked", file=sys.stderr)
    vehicle = load_vehicle(args.urdf)
    refs: dict = {}
    t_all = time.perf_counter()
    doc = {"format": RESULTS_FORMAT, "version": 1, "source": str(folder),
           "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "command": list(sys.argv),
           "settings": settings}
    owned = args.force or args.resume  # after the first write the file is this check's own

    def save(complete: bool) -> None:
        nonlocal owned
        doc.update(runs=rows, summary=summarize_reachability(rows, tol), wall_time=time.perf_counter() - t_all,
                   complete=complete)
        atomic_write_json(out, doc, overwrite=owned)
        owned = True

    for i, (key, ent) in enumerate(selected):
        if key in done:
            continue
        t0 = time.perf_counter()
        rows.append(_check_run(vehicle, _reference(refs, results, folder, key[0]), results, key, ent, tol, args))
        print(_progress_line(i, len(selected), key, ent, rows[-1], time.perf_counter() - t0), file=sys.stderr)
        save(complete=False)
    rows.sort(key=run_key)
    save(complete=True)
    _print_summary(rows, doc["summary"], tol, args.all)
    print(f"wrote {out} ({len(rows)} runs, {doc['wall_time']:.0f} s)")
    return 0
