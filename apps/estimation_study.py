"""What the navigation filter learns on the built-in maneuvers: identifiability (the parameter
and current std at the end of a run against their prior) and the accuracy of the current and
damping estimates, on a scenario with navigation sensors (default ``europa``).

The references are planned as ``deepleng compare`` plans them
(:func:`deepleng_ctrl.studies.compare.plan_references`) or loaded from ``--trajectories``;
each run is closed by a (non-adaptive) tracker fed with the filter's state estimate.

Example::

    python apps/estimation_study.py --seeds 0-9 --out /tmp/est_tune.json
    python apps/estimation_study.py --seeds 1000-1009 --out /tmp/est_heldout.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from deepleng_ctrl import load_vehicle
from deepleng_ctrl.cli.common import csv_list, run_command
from deepleng_ctrl.estimation.identifiability import IDENTIFIABLE_NAMES, identifiability
from deepleng_ctrl.io import atomic_write_json, check_target
from deepleng_ctrl.sim import get_scenario, simulate
from deepleng_ctrl.studies.compare import (CONTROLLER_NAMES, DEFAULT_MANEUVERS, _vehicle_for, build_controller,
                                           plan_references)
from deepleng_ctrl.trajectory import Trajectory


def _seeds(text: str) -> list:
    """``"0-9"``, ``"3,5,8"`` or a mix (``"0-2,5"``) -> the seeds, in order, each once;
    ValueError naming the part that is not a seed or a range ``a-b`` with ``a <= b``."""
    seeds = []
    for part in csv_list(text):
        lo, sep, hi = part.partition("-")
        try:
            a, b = int(lo), int(hi) if sep else int(lo)
        except ValueError:
            raise ValueError(f"--seeds: {part!r} is not a seed or a range a-b") from None
        if a < 0 or b < a:
            raise ValueError(f"--seeds: {part!r} must be seeds >= 0, a range a-b with a <= b")
        seeds.extend(range(a, b + 1))
    if not seeds:
        raise ValueError(f"--seeds: no seeds in {text!r}")
    return list(dict.fromkeys(seeds))


def _references(vehicle, names, folder):
    if folder is None:
        refs, _, failed = plan_references(vehicle, names)
        if failed:
            print("planning failed:", failed, file=sys.stderr)
        return refs
    return {n: Trajectory.load(Path(folder) / f"{n}.npz") for n in names}


def run(vehicle, refs: dict, scenario, seeds, controller: str) -> list:
    """One record per (maneuver, seed): status, errors, estimator metrics, identifiability."""
    rows = []
    for name, ref in refs.items():
        plant_vehicle = _vehicle_for(vehicle, ref)
        ctrl = build_controller(controller, plant_vehicle, ref)
        for seed in seeds:
            res = simulate(plant_vehicle, ctrl, ref, scenario, seed=seed)
            m = res.metrics
            rows.append({"maneuver": name, "seed": seed, "status": res.status,
                         "final_position_error": m["final_position_error"],
                         "current_error_rms_after_5s": m["current_error_rms_after_5s"],
                         "damping_scale_error_final": m["damping_scale_error_final"],
                         "added_mass_scale_error_final": m["added_mass_scale_error_final"],
                         "nees_mean": m["nees_mean"], "estimator_gated": m["estimator_gated"],
                         "estimator_time_median_ms": m["estimator_time_median_ms"],
                         "identifiability": identifiability(res)})
            print(f"{name} seed {seed}: {res.status}, current RMS after 5 s "
                  f"{m['current_error_rms_after_5s']:.4f} m/s, damping error {m['damping_scale_error_final']:+.3f}",
                  file=sys.stderr, flush=True)
    return rows


def summary(rows: list) -> str:
    """A markdown table per maneuver: median final std / prior std, fraction identifiable,
    current RMS after 5 s, |damping error| at the end."""
    lines = ["| maneuver | " + " | ".join(f"{n} std (ratio, identifiable)" for n in IDENTIFIABLE_NAMES)
             + " | current RMS > 5 s: median / max [m/s] | runs <= 0.02 | damping-scale error: median / max |",
             "|---" * (len(IDENTIFIABLE_NAMES) + 4) + "|"]
    for name in dict.fromkeys(r["maneuver"] for r in rows):
        sub = [r for r in rows if r["maneuver"] == name]
        cells = []
        for p in IDENTIFIABLE_NAMES:
            vals = [r["identifiability"]["parameters"][p] for r in sub]
            std = np.median([v["std_final"] for v in vals])
            ratio = np.median([v["ratio"] for v in vals])
            frac = np.mean([v["identifiable"] for v in vals])
            cells.append(f"{std:.3g} ({ratio:.2f}, {100 * frac:.0f} %)")
        cur = np.array([r["current_error_rms_after_5s"] for r in sub])
        dmp = np.abs([r["damping_scale_error_final"] for r in sub])
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {np.median(cur):.4f} / {cur.max():.4f} | "
                     f"{100 * np.mean(cur <= 0.02):.0f} % | {np.median(dmp):.3f} / {dmp.max():.3f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default="0-9", help="seeds: a-b, a,b,c or a mix such as 0-2,5 (default 0-9; >= 1000 "
                                                  "are held out)")
    p.add_argument("--maneuvers", default=",".join(DEFAULT_MANEUVERS))
    p.add_argument("--scenario", default="europa")
    p.add_argument("--controller", default="tvlqr")
    p.add_argument("--trajectories", default=None, help="folder of <maneuver>.npz references (default: plan)")
    p.add_argument("--out", required=True, help="JSON file for the records")
    p.add_argument("--force", action="store_true", help="overwrite --out")
    return run_command(_study, p.parse_args(argv), "estimation_study")


def _study(args) -> int:
    # every option checked before any planning or simulation
    out = check_target(args.out, args.force, "output file", "--force")
    scenario = get_scenario(args.scenario)
    if scenario.sensors != "navigation":
        raise ValueError(f"--scenario {args.scenario}: its sensors are {scenario.sensors!r}; this study needs the "
                         f"navigation filter (a scenario with sensors = 'navigation', e.g. europa)")
    if args.controller not in CONTROLLER_NAMES:
        raise ValueError(f"--controller {args.controller!r} is not one of {', '.join(CONTROLLER_NAMES)}")
    seeds = _seeds(args.seeds)
    vehicle = load_vehicle()
    refs = _references(vehicle, csv_list(args.maneuvers), args.trajectories)
    rows = run(vehicle, refs, scenario, seeds, args.controller)
    atomic_write_json(out, {"scenario": args.scenario, "controller": args.controller,
                            "seeds": args.seeds, "runs": rows}, overwrite=args.force)
    print(summary(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
