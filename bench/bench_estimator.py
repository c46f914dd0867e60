"""Benchmark the navigation filter (issue 10: estimator update median <= 0.2 ms).

Measures, in one run and beside the baseline ``Vehicle.linearize_error`` (the exact Jacobian
every tracker already computes per step): the parametric linearization (state, current and
parameter Jacobians) numeric and compiled, one prediction over a control period (0.05 s) on
either path (``FilterConfig.linearization``), single-sensor updates, the stacked update of
the high-rate readings of one control step (AHRS + gyro + encoders, 10 rows), a full-state
update (16 rows), and the whole observer step of a closed-loop ``europa`` run (readings of
the period, prediction, updates: median and p99 over the run of the thread CPU time and of
the wall clock of each step), with the compiled and with the numeric prediction (three runs
each, alternating; the medians over the runs of the per-run figures).

Per-call figures are medians of repeats of the process CPU time (and of the wall clock,
which on a shared machine includes the waits for a core); the targets are judged on CPU
time.  The load average before and after is recorded.

Usage (from the repository root): python -m bench.bench_estimator [--out bench/results/estimator.json]
"""

from __future__ import annotations

import os
import statistics
import sys
import time

import numpy as np

from bench.common import benchmark_point, machine_info, print_table, time_call, timing_parser, write_results
from deepleng_ctrl import load_vehicle
from deepleng_ctrl.estimation import FilterConfig, NavigationFilter
from deepleng_ctrl.estimation.compiled import CompiledPrediction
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
    """Readings equal to the filter's own prediction (never gated)."""
    x = f.x
    return {
        "dvl": Measurement("dvl", f.t, x[9:12].copy(), np.full(3, 0.01)),
        "depth": Measurement("depth", f.t, np.array([-x[2]]), np.array([0.02])),
        "ahrs": Measurement("ahrs", f.t, x[3:7].copy(), np.full(3, 0.0035)),
        "gyro": Measurement("gyro", f.t, x[12:15].copy(), np.full(3, 0.0012)),
        "encoders": Measurement("encoders", f.t, x[[7, 8, 15, 16]].copy(), np.array([5e-4, 5e-4, 5e-3, 5e-3])),
    }


def _closed_loop(vehicle, linearization: str) -> dict:
    """A europa run (TVLQR on the filter's estimate, seed 0) with the filter's prediction on
    the given path; every observer step timed in thread CPU time and wall clock."""
    import dataclasses

    from deepleng_ctrl.control.tvlqr import TVLQR
    from deepleng_ctrl.estimation import FilterConfig
    from deepleng_ctrl.sim.observers import FilterObserver

    ref = smooth_reference(vehicle, 12.0)
    scenario = SCENARIOS["europa"]
    cfg = scenario.estimator or FilterConfig()
    scenario = dataclasses.replace(scenario, estimator=dataclasses.replace(cfg, linearization=linearization))
    cpu_steps = []
    estimate = FilterObserver.estimate

    def timed(self, *args):
        c0 = time.thread_time()
        out = estimate(self, *args)
        cpu_steps.append(time.thread_time() - c0)
        return out

    FilterObserver.estimate = timed
    try:
        cpu0 = time.process_time()
        res = simulate(vehicle, TVLQR(vehicle, ref, 0.05), ref, scenario, seed=0)
        cpu = time.process_time() - cpu0
    finally:
        FilterObserver.estimate = estimate
    et = res.log.extra["est_time"]
    et = et[np.isfinite(et)] * 1e6
    ct = res.log.extra["ctrl_time"]
    ct = ct[np.isfinite(ct)] * 1e6
    ec = np.array(cpu_steps) * 1e6
    return {"linearization": linearization, "observer_step_cpu_median_us": float(np.median(ec)),
            "observer_step_cpu_p99_us": float(np.percentile(ec, 99)),
            "observer_step_median_us": float(np.median(et)), "observer_step_p99_us": float(np.percentile(et, 99)),
            "tvlqr_step_median_us": float(np.median(ct)), "steps": int(et.size), "status": res.status,
            "wall_over_cpu": float(res.metrics["wall_time"] / cpu) if cpu > 0 else None,
            "final_current": res.log.extra["current_est"][-1].tolist(),
            "final_params": res.log.extra["params_est"][-1].tolist()}


def _summary(runs: list) -> dict:
    """The first run's record, its step figures replaced by the median over the runs (and
    each run's figures listed)."""
    keys = [k for k in runs[0] if k.startswith("observer_step_") or k in ("tvlqr_step_median_us", "wall_over_cpu")]
    out = dict(runs[0])
    out.update({k: float(np.median([r[k] for r in runs])) for k in keys})
    out["runs"] = [{k: r[k] for k in keys} for r in runs]
    return out


def main(argv=None) -> int:
    parser = timing_parser(__doc__, "estimator")
    parser.add_argument("--loop-repeats", type=int, default=3,
                        help="closed-loop runs per prediction path, alternating (median of their step medians)")
    args = parser.parse_args(argv)
    n, r = max(args.number // 10, 50), args.repeats
    load0 = os.getloadavg()
    vehicle = load_vehicle()
    x, u, current, _ = benchmark_point(vehicle)
    f = _filter(vehicle, x)
    theta = np.array([0.1, -0.2, 0.001, 0.002])  # the last: the hull CG offset [m]

    def predictor(filt):
        def predict():
            filt.predict(filt.t + 0.05, u)
        return predict

    g_num = NavigationFilter(vehicle, x, np.array(EUROPA_ESTIMATE_ERROR_STD), gyro_bias=True,
                             config=FilterConfig(linearization="numeric"))
    comp = CompiledPrediction(vehicle)
    cases = {
        "baseline: Vehicle.linearize_error": time_cpu(lambda: vehicle.linearize_error(x, u, current), number=n,
                                                       repeats=r),
        "ParametricDynamics.linearize (A, B, G_current, G_params)":
            time_cpu(lambda: f.dyn.linearize(x, u, current, theta, error=True), number=n, repeats=r),
        "ParametricDynamics.linearize (filter's outputs: no B)":
            time_cpu(lambda: f.dyn.linearize(x, u, current, theta, error=True, inputs=False), number=n, repeats=r),
        "CompiledPrediction.linearize (the same, compiled)":
            time_cpu(lambda: comp.linearize(x, u, current, theta), number=n, repeats=r),
        "predict (one 0.05 s control period), numeric": time_cpu(predictor(g_num), number=n, repeats=r),
        "predict (one 0.05 s control period)": time_cpu(predictor(f), number=n, repeats=r),
    }
    # readings built once (repeating a reading only pulls the estimate onto it: never gated)
    for kind in ("dvl", "depth", "ahrs", "encoders"):
        g = _filter(vehicle, x)
        m = _readings(g)[kind]
        cases[f"update {kind}"] = time_cpu(lambda g=g, m=m: g.update(m), number=n, repeats=r)
    g = _filter(vehicle, x)
    batch = [_readings(g)[k] for k in ("ahrs", "gyro", "encoders")]
    cases["stacked update ahrs + gyro + encoders (10 rows)"] = time_cpu(lambda: g.update_batch(batch), number=n,
                                                                        repeats=r)
    h = _filter(vehicle, x, bias=False)
    full = Measurement("state", h.t, h.x.copy(), np.full(16, 1e-3))
    cases["full-state update (16 rows, sensors='state')"] = time_cpu(lambda: h.update(full), number=n, repeats=r)
    med = {k: c["cpu_median_us"] for k, c in cases.items()}
    base = med["baseline: Vehicle.linearize_error"]
    runs = {"numeric": [], "compiled": []}
    for _ in range(args.loop_repeats):  # alternating, so that both see the same load
        for mode, out in runs.items():
            out.append(_closed_loop(vehicle, mode))
    loops = {mode: _summary(out) for mode, out in runs.items()}
    loop = loops["compiled"]
    ratios = {k + " / baseline": v / base for k, v in med.items() if not k.startswith("baseline")}
    targets = {
        "single update median <= 200 us (worst single-sensor update)":
            max(med[f"update {k}"] for k in ("dvl", "depth", "ahrs", "encoders")) <= 200.0,
        "stacked high-rate update median <= 200 us": med["stacked update ahrs + gyro + encoders (10 rows)"] <= 200.0,
        "whole observer step median <= 200 us (thread CPU time)": loop["observer_step_cpu_median_us"] <= 200.0,
    }
    results = {"benchmark": "estimator", "machine": machine_info(), "cases": cases, "ratios": ratios,
               "closed_loop_europa": loop, "closed_loop_europa_numeric": loops["numeric"], "targets_met": targets,
               "load_average": {"before": load0, "after": os.getloadavg()}}
    write_results(args.out, results)
    print_table([(k, f"{c['cpu_median_us']:.1f}", f"{c['median_us']:.1f}", f"{c['min_us']:.1f}", f"{med[k] / base:.2f}")
                 for k, c in cases.items()], ["call", "CPU median us", "wall median us", "wall min us", "x baseline"])
    for mode, lp in loops.items():
        print(f"closed loop (europa, TVLQR, 12 s, {mode} prediction): observer step CPU median "
              f"{lp['observer_step_cpu_median_us']:.0f} us, p99 {lp['observer_step_cpu_p99_us']:.0f} us; wall median "
              f"{lp['observer_step_median_us']:.0f} us, p99 {lp['observer_step_p99_us']:.0f} us")
    print(f"load average before / after: {load0} / {os.getloadavg()}")
    for k, ok in targets.items():
        print(f"target {k}: {'met' if ok else 'MISSED'}")
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
