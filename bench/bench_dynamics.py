"""Benchmark the vehicle dynamics against Pinocchio's own algorithms on the same model.

Measures the median time per call of ``Vehicle.acceleration``, ``Vehicle.dynamics``,
``Vehicle.linearize``, a central-difference linearization of the same dynamics (38 calls of
``dynamics``), and Pinocchio's ``aba`` and ``computeABADerivatives``, all in one run, over
seeded random states with a current.  Writes JSON and prints a table.

Usage (from the repository root): python -m bench.bench_dynamics [--out bench/results/dynamics.json] [--repeats 7]
"""

from __future__ import annotations

import sys

import numpy as np
import pinocchio as pin

from bench.common import benchmark_point, machine_info, print_table, time_call, timing_parser, write_results
from deepleng_ctrl import load_vehicle
from deepleng_ctrl.model import dynamics


def fd_linearize(vehicle, x, u, current, h=1e-6):
    a_mat = np.empty((16, 16))
    for j in range(16):
        e = np.zeros(16)
        e[j] = h
        a_mat[:, j] = (vehicle.dynamics(vehicle.integrate(x, e), u, current)
                       - vehicle.dynamics(vehicle.integrate(x, -e), u, current)) / (2 * h)
    b_mat = np.empty((16, 3))
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        b_mat[:, j] = (vehicle.dynamics(x, u + e, current) - vehicle.dynamics(x, u - e, current)) / (2 * h)
    return a_mat, b_mat


def main(argv=None) -> int:
    args = timing_parser(__doc__, "dynamics").parse_args(argv)

    vehicle = load_vehicle()
    x, u, current, rng = benchmark_point(vehicle)
    q, v = x[:9], x[9:]
    tau = np.zeros(8)
    tau[6:] = u[1:]
    model, data = vehicle.model, vehicle.data
    n, r = args.number, args.repeats
    cases = {
        "pinocchio.aba": time_call(lambda: pin.aba(model, data, q, v, tau), number=n, repeats=r),
        "pinocchio.computeABADerivatives": time_call(lambda: pin.computeABADerivatives(model, data, q, v, tau),
                                                     number=n, repeats=r),
        "Vehicle.acceleration": time_call(lambda: vehicle.acceleration(q, v, u, current), number=n, repeats=r),
        "dynamics.acceleration (no input checks; the simulator's hot path)":
            time_call(lambda: dynamics.acceleration(vehicle, q, v, u, current), number=n, repeats=r),
        "Vehicle.dynamics": time_call(lambda: vehicle.dynamics(x, u, current), number=n, repeats=r),
        "Vehicle.linearize": time_call(lambda: vehicle.linearize(x, u, current), number=n // 4, repeats=r),
        "central-difference linearize": time_call(lambda: fd_linearize(vehicle, x, u, current),
                                                  number=max(n // 40, 10), repeats=r),
    }
    med = {k: c["median_us"] for k, c in cases.items()}
    ratios = {
        "dynamics / aba (target <= 10)": med["Vehicle.dynamics"] / med["pinocchio.aba"],
        "linearize / computeABADerivatives (target <= 15)":
            med["Vehicle.linearize"] / med["pinocchio.computeABADerivatives"],
        "central-difference / linearize (target >= 10)":
            med["central-difference linearize"] / med["Vehicle.linearize"],
    }
    results = {"benchmark": "dynamics", "machine": machine_info(), "cases": cases, "ratios": ratios}
    write_results(args.out, results)
    print_table([(k, f"{c['median_us']:.2f}", f"{c['min_us']:.2f}", f"{c['max_us']:.2f}") for k, c in cases.items()],
                ["call", "median us", "min us", "max us"])
    print()
    print_table([(k, f"{val:.1f}") for k, val in ratios.items()], ["ratio", "value"])
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
