"""Benchmark the CasADi mirror (deepleng_ctrl.model.symbolic) beside the numeric Vehicle in one run.

Measures the construction of ``SymbolicVehicle`` (median of repeats), the size of each
``casadi.Function`` (SX instructions), the median time per Python call of each Function next
to its numeric counterpart (``Vehicle`` / ``pinocchio``), and a batched evaluation
(``Function.map``) of ``inverse_dynamics`` over 100 knots, as a transcription would use it.
Writes JSON and prints a table.

Usage (from the repository root): python -m bench.bench_symbolic [--out bench/results/symbolic.json] [--repeats 7]
"""

from __future__ import annotations

import sys

import numpy as np

from bench.common import (benchmark_point, machine_info, median_wall, print_table, time_call, timing_parser,
                          write_results)
from deepleng_ctrl import load_vehicle
from deepleng_ctrl.model.symbolic import SymbolicVehicle

KNOTS = 100


def main(argv=None) -> int:
    args = timing_parser(__doc__, "symbolic").parse_args(argv)

    vehicle = load_vehicle()
    built = median_wall(lambda: SymbolicVehicle(vehicle), args.repeats)
    sym = built.result
    x, u, current, rng = benchmark_point(vehicle)
    q, v = x[:9], x[9:]
    a = vehicle.acceleration(q, v, u, current)
    dx = 0.1 * rng.normal(size=16)
    x1 = vehicle.integrate(x, dx)
    n, r = args.number, args.repeats

    pairs = [  # (name, symbolic call, numeric counterpart, its name)
        ("inverse_dynamics", lambda: sym.inverse_dynamics(q, v, a, u, current),
         lambda: vehicle.mass_matrix(q) @ a, "Vehicle.mass_matrix @ a (a lower bound)"),
        ("mass_matrix", lambda: sym.mass_matrix(q), lambda: vehicle.mass_matrix(q), "Vehicle.mass_matrix"),
        ("acceleration", lambda: sym.acceleration(q, v, u, current),
         lambda: vehicle.acceleration(q, v, u, current), "Vehicle.acceleration"),
        ("dynamics", lambda: sym.dynamics(x, u, current), lambda: vehicle.dynamics(x, u, current),
         "Vehicle.dynamics"),
        ("integrate", lambda: sym.integrate(x, dx), lambda: vehicle.integrate(x, dx), "Vehicle.integrate"),
        ("difference", lambda: sym.difference(x, x1), lambda: vehicle.difference(x, x1), "Vehicle.difference"),
        ("linearize", lambda: sym.linearize(x, u, current), lambda: vehicle.linearize(x, u, current),
         "Vehicle.linearize"),
    ]
    cases = {}
    rows = []
    for name, f_sym, f_num, num_name in pairs:
        fun = getattr(sym, name)
        t_sym = time_call(f_sym, number=n, repeats=r)
        t_num = time_call(f_num, number=n, repeats=r)
        cases[name] = {"symbolic": t_sym, "numeric": t_num, "numeric_call": num_name,
                       "sx_instructions": int(fun.n_instructions())}
        rows.append((name, fun.n_instructions(), f"{t_sym['median_us']:.1f}", num_name, f"{t_num['median_us']:.1f}"))

    mapped = sym.inverse_dynamics.map(KNOTS)
    qs, vs, as_ = np.tile(q, (KNOTS, 1)).T, np.tile(v, (KNOTS, 1)).T, np.tile(a, (KNOTS, 1)).T
    us, cs = np.tile(u, (KNOTS, 1)).T, np.tile(current, (KNOTS, 1)).T
    t_map = time_call(lambda: mapped(qs, vs, as_, us, cs), number=max(n // 20, 10), repeats=r)
    t_loop = time_call(lambda: [vehicle.acceleration(q, v, u, current) for _ in range(KNOTS)],
                       number=max(n // 200, 5), repeats=r)
    cases[f"inverse_dynamics.map({KNOTS})"] = {"symbolic": t_map, "numeric": t_loop,
                                               "numeric_call": f"{KNOTS} x Vehicle.acceleration"}
    rows.append((f"inverse_dynamics.map({KNOTS})", "", f"{t_map['median_us']:.1f}", f"{KNOTS} x Vehicle.acceleration",
                 f"{t_loop['median_us']:.1f}"))

    build = {"median_ms": built.median * 1e3, "min_ms": built.min * 1e3, "max_ms": built.max * 1e3,
             "repeats": args.repeats}
    results = {"benchmark": "symbolic", "machine": machine_info(), "build_SymbolicVehicle": build, "cases": cases}
    write_results(args.out, results)
    print(f"SymbolicVehicle(vehicle) build: median {build['median_ms']:.1f} ms over {args.repeats} repeats\n")
    print_table(rows, ["casadi Function", "SX instr.", "median us/call", "numeric baseline", "median us/call"])
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
