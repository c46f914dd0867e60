"""Benchmark the navigation filter (issue 10: estimator update median <= 0.2 ms).

Measures, in one run and beside the baseline ``Vehicle.linearize_error`` (the exact Jacobian
every tracker already computes per step): the parametric linearization (state, current and
parameter Jacobians), one prediction over a control period (0.05 s), single-sensor updates,
the stacked update of the high-rate readings of one control step (AHRS + gyro + encoders,
10 rows), a full-state update (16 rows), and the whole observer step of a closed-loop
``europa`` run (readings of the period, prediction, updates: median and p99 over the run).

Per-call figures are medians of repeats of the process CPU time (and of the wall clock,
which on a shared machine includes the waits for a core); the targets are judged on CPU time.

Usage (from the repository root): python -m bench.bench_estimator [--out bench/results/estimator.json]
"""

from __future__ import annotations

import statistics
import sys
import time

import numpy as np

from bench.common import benchmark_point, machine_info, print_table, time_call, timing_parser, write_results
from deepleng_ctrl import load_vehicle
from deepleng_ctrl.estimation import NavigationFilter
from deepleng_ctrl.sim import SCENARIOS, Measurement, simulate, smooth_reference
from deepleng_ctrl.sim.scenarios import EUROPA_ESTIMATE_ERROR_STD


def time_cpu(fn, *, number: int, repeats: int) -> dict:
    """:func:`bench.common.time_call` plus the per-call *CPU* time of this process (median of
    the repeats, ``cpu_median_us``): on a shared machine the wall-clock figure includes the
    waits for a core, the CPU figure does not."""
    out = time_call(fn, number=number, repeats=repeats)
    runs = []
    for _ in range(repeats):
        t0 = time.process_time()
        for _ in range(number):
            fn()
        runs.append((time.process_time() - t0) / number * 1e6)
    out["cpu_median_us"] = statistics.median(runs)
    return out


def _filter(vehicle, x, bias=True):
    return NavigationFilter(vehicle, x, np.array(EUROPA_ESTIMATE_ERROR_STD), gyro_bias=bias)


def _readings(f):
    """Readings equal to the filter's own prediction (never gated, same cost every call)."""
    x = f.x
    return {
        "dvl": Measurement("dvl", f.t, x[9:12].copy(), np.full(3, 0.01)),
        "depth": Measurement("depth", f.t, np.array([-x[2]]), np.array([0.02])),
        "ahrs": Measurement("ahrs", f.t, x[3:7].copy(), np.full(3, 0.0035)),
        "gyro": Measurement("gyro", f.t, x[12:15].copy(), np.full(3, 0.0012)),
        "encoders": Measurement("encoders", f.t, x[[7, 8, 15, 16]].copy(), np.array([5e-4, 5e-4, 5e-3, 5e-3])),
    }


def _closed_loop(vehicle) -> dict:
    from deepleng_ctrl.control.tvlqr import TVLQR

    ref = smooth_reference(vehicle, 12.0)
    cpu0 = time.process_time()
    res = simulate(vehicle, TVLQR(vehicle, ref, 0.05), ref, SCENARIOS["europa"], seed=0)
    cpu = time.process_time() - cpu0
    et = res.log.extra["est_time"]
    et = et[np.isfinite(et)] * 1e6
    ct = res.log.extra["ctrl_time"]
    ct = ct[np.isfinite(ct)] * 1e6
    return {"observer_step_median_us": float(np.median(et)), "observer_step_p99_us": float(np.percentile(et, 99)),
            "tvlqr_step_median_us": float(np.median(ct)), "steps": int(et.size), "status": res.status,
            "wall_over_cpu": float(res.metrics["wall_time"] / cpu) if cpu > 0 else None}


def main(argv=None) -> int:
    args = timing_parser(__doc__, "estimator").parse_args(argv)
    n, r = max(args.number // 10, 50), args.repeats
    vehicle = load_vehicle()
    x, u, current, _ = benchmark_point(vehicle)
    f = _filter(vehicle, x)
    theta = np.array([0.1, -0.2, 0.001])
    clock = [0.0]

    def predict():
        clock[0] += 0.05
        f.predict(clock[0], u)

    cases = {
        "baseline: Vehicle.linearize_error": time_cpu(lambda: vehicle.linearize_error(x, u, current), number=n,
                                                       repeats=r),
        "ParametricDynamics.linearize (A, B, G_current, G_params)":
            time_cpu(lambda: f.dyn.linearize(x, u, current, theta, error=True), number=n, repeats=r),
        "predict (one 0.05 s control period)": time_cpu(predict, number=n, repeats=r),
    }
    for kind in ("dvl", "depth", "ahrs", "encoders"):
        g = _filter(vehicle, x)
        cases[f"update {kind}"] = time_cpu(lambda g=g, kind=kind: g.update(_readings(g)[kind]), number=n,
                                            repeats=r)
    g = _filter(vehicle, x)
    cases["stacked update ahrs + gyro + encoders (10 rows)"] = time_cpu(
        lambda: g.update_batch([_readings(g)[k] for k in ("ahrs", "gyro", "encoders")]), number=n, repeats=r)
    h = _filter(vehicle, x, bias=False)
    cases["full-state update (16 rows, sensors='state')"] = time_cpu(
        lambda: h.update(Measurement("state", h.t, h.x.copy(), np.full(16, 1e-3))), number=n, repeats=r)
    med = {k: c["cpu_median_us"] for k, c in cases.items()}
    base = med["baseline: Vehicle.linearize_error"]
    loop = _closed_loop(vehicle)
    ratios = {k + " / baseline": v / base for k, v in med.items() if not k.startswith("baseline")}
    targets = {
        "single update median <= 200 us (worst single-sensor update)":
            max(med[f"update {k}"] for k in ("dvl", "depth", "ahrs", "encoders")) <= 200.0,
        "stacked high-rate update median <= 200 us": med["stacked update ahrs + gyro + encoders (10 rows)"] <= 200.0,
        "whole observer step median <= 200 us (wall / (wall / CPU of the run))":
            loop["observer_step_median_us"] / (loop["wall_over_cpu"] or 1.0) <= 200.0,
    }
    results = {"benchmark": "estimator", "machine": machine_info(), "cases": cases, "ratios": ratios,
               "closed_loop_europa": loop, "targets_met": targets}
    write_results(args.out, results)
    print_table([(k, f"{c['cpu_median_us']:.1f}", f"{c['median_us']:.1f}", f"{c['min_us']:.1f}", f"{med[k] / base:.2f}")
                 for k, c in cases.items()], ["call", "CPU median us", "wall median us", "wall min us", "x baseline"])
    print(f"\nclosed loop (europa, TVLQR, 12 s): observer step median {loop['observer_step_median_us']:.0f} us, "
          f"p99 {loop['observer_step_p99_us']:.0f} us (wall clock; wall / CPU of the run "
          f"{loop['wall_over_cpu']:.2f}); TVLQR step median {loop['tvlqr_step_median_us']:.0f} us")
    for k, ok in targets.items():
        print(f"target {k}: {'met' if ok else 'MISSED'}")
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
