"""Benchmark what a real-time loop's pacing costs on this machine: the same control steps,
and the same fixed workload that is none of this package's code, timed while the loop
sleeps between periods, busy-waits, or runs back to back.

``bench/bench_adaptive.py`` times the adaptive step in a loop that sleeps until each control
period starts, as a real-time loop does.  There, the navigation filter's step costs several
times its back-to-back cost in ``bench/bench_estimator.py``.  This benchmark separates the
machine's share from the code's: each case runs under three pacings of the same 20 Hz loop
(:func:`bench.bench_adaptive.wait_until`), interleaved so that all three see the same phase
of the machine:

* ``sleep``: the OS sleeps the thread until the period starts (the real-time loop);
* ``spin``: the loop busy-waits until then (the core never idles);
* ``none``: no wait, back to back.

Cases, each step timed in thread CPU time:

* ``workload``: a fixed numpy workload (60 times ``x <- a x a' + p`` on 30 x 30 matrices,
  about 1 ms): the baseline that is not this package's code;
* ``europa observer`` and ``europa step``: the plain QP tracker's closed loop on ``europa``
  (the navigation filter's step, and filter + tracker), as in ``bench_adaptive``.

If ``sleep`` costs more than ``none`` for the workload by about the same factor as for the
filter, the penalty is the machine's (a core woken from idle), not the filter's.

Usage (from the repository root)::

    python -m bench.bench_pacing [--out bench/results/pacing.json] [--repeats 3] [--seed 1000]
"""

from __future__ import annotations

import os
import time

import numpy as np

from bench.bench_adaptive import PACINGS, paced_run, plain_tracker_setup, wait_until
from bench.common import bench_parser, machine_info, print_table, step_stats, write_results
from deepleng_ctrl.sim import get_scenario

DT = 0.05  # s: the control period of every case


def workload_run(pacing: str, steps: int, seed: int = 0) -> np.ndarray:
    """Thread CPU time [s] of each of ``steps`` calls of a fixed numpy workload (60 times
    ``x <- a x a' + p``, 30 x 30), one per ``DT`` period under ``pacing``."""
    rng = np.random.default_rng(seed)
    a, p = 0.1 * rng.standard_normal((30, 30)), rng.standard_normal((30, 30))
    out = np.empty(steps)
    t0 = time.perf_counter()
    for k in range(steps):
        wait_until(t0 + k * DT, pacing)
        c0 = time.thread_time()
        x = p
        for _ in range(60):
            x = a @ x @ a.T + p
        out[k] = time.thread_time() - c0
    return out


def _stats(samples: list) -> dict:
    """Median and p99 [ms] over all steps of the runs' per-step times [s] (this file's keys)."""
    s = step_stats(np.concatenate(samples), 1e3)
    return {"median_ms": s["median"], "p99_ms": s["p99"], "steps": s["n"]}


def main(argv=None) -> int:
    parser = bench_parser(__doc__, "pacing", repeats=3)
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--maneuver", default="pole_balancing")
    args = parser.parse_args(argv)
    vehicle, ref, tracker = plain_tracker_setup(args.maneuver, 20, DT)
    scenario = get_scenario("europa")
    steps = int(round(ref.duration / DT))
    samples = {p: {"workload": [], "europa observer": [], "europa step": []} for p in PACINGS}
    load0 = os.getloadavg()
    paced_run(vehicle, tracker, ref, scenario, args.seed, pacing="none")  # warm-up (compiled code, caches)
    for _ in range(args.repeats):
        for pacing in PACINGS:  # interleaved: each pacing sees the same phase of the machine
            samples[pacing]["workload"].append(workload_run(pacing, steps))
            run = paced_run(vehicle, tracker, ref, scenario, args.seed, pacing=pacing)
            samples[pacing]["europa observer"].append(run["est_cpu"])
            samples[pacing]["europa step"].append(run["cpu"])
    results = {p: {case: _stats(s) for case, s in cases.items()} for p, cases in samples.items()}
    ratios = {case: results["sleep"][case]["median_ms"] / results["none"][case]["median_ms"]
              for case in results["none"]}
    doc = {"benchmark": "pacing", "maneuver": args.maneuver, "scenario": scenario.name, "seed": args.seed,
           "control_period_s": DT, "repeats": args.repeats, "results": results,
           "sleep_over_none_median": ratios,
           "load_average": {"before": load0, "after": os.getloadavg()}, "machine": machine_info()}
    write_results(args.out, doc)
    rows = [[case, *(f"{results[p][case]['median_ms']:.3f} / {results[p][case]['p99_ms']:.3f}" for p in PACINGS),
             f"{ratios[case]:.2f}"] for case in results["none"]]
    print_table(rows, ["case (thread CPU)", *(f"{p}: median / p99 [ms]" for p in PACINGS), "sleep / none"])
    print(f"load average before/after: {load0} / {os.getloadavg()}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
