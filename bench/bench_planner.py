"""Benchmark the trajectory optimizer on the paper's three maneuvers.

For every maneuver with its default knots (40) and scheme (trapezoidal), in one run:

* NLP build time (casadi Functions + nlpsol, once per structure);
* cold-start solve time (median of ``--repeats``, each from the interpolated initial guess)
  and IPOPT iterations, with MUMPS (the default);
* the same cold solve with the paper's implicit Euler scheme, and with SPRAL (baselines);
* a warm-started re-solve from the cold solution (the case of a re-plan);
* the share of the solve spent evaluating the NLP functions (casadi's ``t_wall_nlp_*``).

Target (issue 3): each maneuver solved to IPOPT's optimality tolerance in <= 2 s.

SPRAL uses OpenMP; with the default thread count on this shared 2-core machine it was more
than 100 times slower than MUMPS (thread oversubscription), so this script sets
``OMP_NUM_THREADS=1`` before casadi loads IPOPT (unless the variable is already set).

Usage (from the repository root)::

    python -m bench.bench_planner [--out bench/results/planner.json] [--repeats 3] [--no-spral]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before IPOPT/SPRAL's OpenMP runtime starts

import statistics
import sys

from bench.common import bench_parser, machine_info, print_table, write_results
from deepleng_ctrl import load_vehicle
from deepleng_ctrl.planning.maneuvers import BUILTIN_MANEUVERS, load_maneuver
from deepleng_ctrl.planning.planner import Planner, PlanningError

_EVAL_KEYS = ("t_wall_nlp_f", "t_wall_nlp_g", "t_wall_nlp_grad_f", "t_wall_nlp_jac_g", "t_wall_nlp_hess_l")


def _solve_stats(planner, man, repeats: int, warm_start=None):
    times, iters, statuses, eval_share, cost, traj = [], [], [], [], None, None
    for _ in range(repeats):
        try:
            traj = planner.solve(man, warm_start=warm_start, validate_result=False)
        except PlanningError as exc:
            return {"status": exc.status, "iterations": exc.iterations, "solve_time_median_s": None,
                    "error": str(exc)}, None
        meta = traj.metadata
        times.append(meta["solve_time"])
        iters.append(meta["iterations"])
        statuses.append(meta["solver_status"])
        cost = meta["cost"]
        stats = planner._solver.stats()
        total = stats.get("t_wall_total", meta["solve_time"]) or meta["solve_time"]
        eval_share.append(sum(stats.get(k, 0.0) for k in _EVAL_KEYS) / total)
    return {"status": statuses[-1], "iterations": iters[-1], "solve_time_median_s": statistics.median(times),
            "solve_time_min_s": min(times), "solve_time_max_s": max(times), "repeats": repeats,
            "function_eval_share": statistics.median(eval_share), "cost": cost,
            "duration_s": traj.metadata["duration"]}, traj


def main(argv=None) -> int:
    ap = bench_parser(__doc__, "planner", repeats=3)
    ap.add_argument("--no-spral", action="store_true", help="skip the SPRAL baseline")
    ap.add_argument("--target", type=float, default=2.0, help="solve-time target [s]")
    args = ap.parse_args(argv)
    vehicle = load_vehicle()
    results = {"machine": machine_info(), "target_s": args.target, "omp_num_threads": os.environ.get(
        "OMP_NUM_THREADS"), "maneuvers": {}}
    rows = []
    sym = None
    for name in BUILTIN_MANEUVERS:
        man = load_maneuver(name)
        entry = {"knots": man.knots, "scheme": man.scheme}
        variants = [("default (mumps)", man, {}), ("implicit_euler (mumps)", man.replace(scheme="implicit_euler"), {})]
        if not args.no_spral:
            variants.append(("spral", man, {"linear_solver": "spral"}))
        for label, m, opts in variants:
            planner = Planner(vehicle, m.knots, m.scheme, goal_orientation=m.goal.quaternion is not None,
                              monotonic_climb=m.monotonic_climb, ipopt_options=opts, symbolic=sym)
            sym = planner._sv
            res, traj = _solve_stats(planner, m, args.repeats)
            res["build_time_s"] = planner.build_time
            entry[label] = res
            rows.append([name, label, res["status"], res["iterations"],
                         "-" if res["solve_time_median_s"] is None else f"{res['solve_time_median_s']:.3f}",
                         f"{planner.build_time:.2f}",
                         f"{res.get('function_eval_share', float('nan')):.0%}" if "function_eval_share" in res else "-"])
            if label.startswith("default") and traj is not None:
                wres, _ = _solve_stats(planner, m, args.repeats, warm_start=traj)
                entry["warm start (mumps)"] = wres
                rows.append([name, "warm start (mumps)", wres["status"], wres["iterations"],
                             "-" if wres["solve_time_median_s"] is None else f"{wres['solve_time_median_s']:.3f}",
                             "(reused)", f"{wres.get('function_eval_share', float('nan')):.0%}"])
        default = entry["default (mumps)"]
        entry["meets_target"] = bool(default["status"] == "Solve_Succeeded" and default["solve_time_median_s"]
                                     is not None and default["solve_time_median_s"] <= args.target)
        results["maneuvers"][name] = entry
    print(f"planner benchmark: median of {args.repeats} cold solves, default knots, "
          f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}")
    print_table(rows, ["maneuver", "variant", "status", "iters", "solve [s]", "build [s]", "f-eval share"])
    ok = all(e["meets_target"] for e in results["maneuvers"].values())
    print(f"target <= {args.target} s per maneuver (default variant): {'met' if ok else 'NOT met'}")
    path = write_results(args.out, results)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
