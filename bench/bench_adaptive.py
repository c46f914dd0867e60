"""Benchmark one adaptive control step (``mpc_adaptive``: estimate in, command out) in a loop
paced in real time, with the receding-horizon re-planning running beside it, and the plain
QP tracker's step in the same run.

The loop runs at the controller's period in wall-clock time (the simulated time *is* real
time here, as on the vehicle): before step ``k`` it sleeps until ``t_wall0 + k dt``, then
times ``controller.adapt(estimate)`` + ``controller(t, x)`` (wall clock and thread CPU
time), applies the command to the plant (``deepleng_ctrl.sim.Plant``, a steady 0.1 m/s
cross current) and goes on.  The estimate is the oracle's (the true state, current and
parameters: ``deepleng_ctrl.estimation.OracleObserver``); the navigation filter's own update
cost is measured by its benchmark and adds to these figures.

What it shows:

* the step's median and p99 (target p99 <= 1 ms), overall and split into steps during
  which a re-plan job was running in the worker thread and steps without one;
* that re-planning never delays a control step: the time the step spent waiting for the
  worker (``stats["sim_wait"]``: nonzero only when simulated time runs ahead of the job's
  real compute time, which cannot happen in real time unless a job overruns its budget),
  the jobs' compute times against the budget, and missed deadlines (a step that started
  more than one period late);
* baseline in the same run: the plain QP tracker (``QPTracker``) on the same reference and
  plant, paced the same way.

Usage (from the repository root)::

    python -m bench.bench_adaptive [--out bench/results/adaptive.json] [--repeats 2]
                                   [--maneuver pole_balancing]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from bench.common import machine_info, print_table, write_results
from deepleng_ctrl import load_vehicle
from deepleng_ctrl.control.adaptive import AdaptiveQPTracker
from deepleng_ctrl.control.qp_tracker import QPTracker
from deepleng_ctrl.control.tvlqr import TVLQR
from deepleng_ctrl.estimation import OracleObserver
from deepleng_ctrl.sim import Plant
from deepleng_ctrl.studies.compare import _vehicle_for, plan_references

CURRENT = np.array([0.0, 0.1, 0.0])  # m/s, world: a steady cross current


def paced_run(vehicle, controller, ref, *, n_sub: int = 25) -> dict:
    """One real-time paced closed loop (see the module docstring); per-step records."""
    dt = controller.dt
    n = int(round(ref.duration / dt))
    plant = Plant(vehicle, ref.state(ref.t0), dt / n_sub)
    oracle = OracleObserver({})
    controller.reset()
    adaptive = hasattr(controller, "adapt")
    wall, cpu, busy, late = np.zeros(n), np.zeros(n), np.zeros(n, dtype=bool), np.zeros(n)
    t_wall0 = time.perf_counter()
    for k in range(n):
        t = ref.t0 + k * dt
        pause = t_wall0 + k * dt - time.perf_counter()
        if pause > 0.0:
            time.sleep(pause)
        late[k] = max(0.0, -pause)
        x = plant.state()
        w0, c0 = time.perf_counter(), time.thread_time()
        if adaptive:
            busy[k] = controller._worker.busy
            controller.adapt(oracle.estimate(t, x, CURRENT))
        u = controller(t, x)
        cpu[k], wall[k] = time.thread_time() - c0, time.perf_counter() - w0
        if adaptive:
            busy[k] |= controller._worker.busy  # a job in flight at the start or the end of the step
        plant.advance(plant.saturate(np.asarray(u, dtype=float)), CURRENT, n_sub)
    final = float(np.linalg.norm(plant.state()[:3] - ref.state(ref.t0 + n * dt)[:3]))
    return {"wall": wall, "cpu": cpu, "busy": busy, "late": late, "final_error": final,
            "stats": dict(getattr(controller, "stats", {}))}


def _pct(a, q):
    return float(np.percentile(a, q)) * 1e3 if a.size else None


def summarize(runs: list) -> dict:
    wall = np.concatenate([r["wall"] for r in runs])
    cpu = np.concatenate([r["cpu"] for r in runs])
    busy = np.concatenate([r["busy"] for r in runs])
    late = np.concatenate([r["late"] for r in runs])
    dt_missed = int(np.sum(late > 0.05))
    out = {"steps": int(wall.size), "wall_median_ms": _pct(wall, 50), "wall_p99_ms": _pct(wall, 99),
           "wall_max_ms": float(wall.max()) * 1e3, "cpu_median_ms": _pct(cpu, 50), "cpu_p99_ms": _pct(cpu, 99),
           "steps_started_late_by_a_period": dt_missed, "final_errors_m": [r["final_error"] for r in runs]}
    if busy.any():
        out.update(steps_with_job_running=int(busy.sum()), wall_p99_ms_job_running=_pct(wall[busy], 99),
                   wall_p99_ms_no_job=_pct(wall[~busy], 99), cpu_p99_ms_job_running=_pct(cpu[busy], 99),
                   cpu_p99_ms_no_job=_pct(cpu[~busy], 99))
        jobs = [j for r in runs for j in r["stats"].get("jobs", [])]
        comp = np.array([j["compute_time"] for j in jobs])
        out.update(jobs=len(jobs), job_compute_time_median_s=float(np.median(comp)),
                   job_compute_time_max_s=float(comp.max()), overruns=int(sum(j["overrun"] for j in jobs)),
                   sim_wait_s=float(sum(r["stats"].get("sim_wait", 0.0) for r in runs)),
                   replans=int(sum(r["stats"].get("replans", 0) for r in runs)))
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="bench/results/adaptive.json")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--maneuver", default="pole_balancing")
    parser.add_argument("--horizon", type=int, default=20)
    args = parser.parse_args(argv)
    base = load_vehicle()
    refs, _, failed = plan_references(base, [args.maneuver])
    if not refs:
        raise SystemExit(f"planning failed: {failed}")
    ref = refs[args.maneuver]
    vehicle = _vehicle_for(base, ref)
    tv = TVLQR(vehicle, ref, 0.05)
    plain = QPTracker(vehicle, ref, dt=0.05, horizon=args.horizon, tvlqr=tv)
    adaptive = AdaptiveQPTracker(vehicle, ref, 0.05, args.horizon, tracker=plain, realtime=True)
    load0 = os.getloadavg()
    results = {"mpc_adaptive": [], "mpc": []}
    for _ in range(args.repeats):
        results["mpc_adaptive"].append(paced_run(vehicle, adaptive, ref))
        results["mpc"].append(paced_run(vehicle, plain, ref))
    rows = {name: summarize(runs) for name, runs in results.items()}
    doc = {"benchmark": "adaptive", "maneuver": args.maneuver, "duration_s": ref.duration,
           "repeats": args.repeats, "horizon": args.horizon, "latency_budget_s": adaptive.latency,
           "replan_period_s": adaptive.replan_period, "current": CURRENT.tolist(), "results": rows,
           "load_average": {"before": load0, "after": os.getloadavg()}, "machine": machine_info()}
    write_results(args.out, doc)
    headers = ["controller", "steps", "wall med/p99 [ms]", "cpu med/p99 [ms]", "p99 job running/none [ms]",
               "late", "jobs", "overruns", "sim wait [s]"]
    print_table([[n, r["steps"], f"{r['wall_median_ms']:.3f}/{r['wall_p99_ms']:.3f}",
                  f"{r['cpu_median_ms']:.3f}/{r['cpu_p99_ms']:.3f}",
                  (f"{r['wall_p99_ms_job_running']:.3f}/{r['wall_p99_ms_no_job']:.3f}" if "jobs" in r else "-"),
                  r["steps_started_late_by_a_period"], r.get("jobs", "-"), r.get("overruns", "-"),
                  (f"{r['sim_wait_s']:.3f}" if "jobs" in r else "-")] for n, r in rows.items()], headers)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
