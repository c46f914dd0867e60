"""Benchmark one adaptive control step (``mpc_adaptive``: the navigation filter's estimate,
``adapt``, the command) in a loop paced in real time, with the receding-horizon re-planning
running beside it, and the plain QP tracker's step (same filter) in the same run.

The loop runs at the controller's period in wall-clock time (the simulated time *is* real
time here, as on the vehicle; the tracker's worker runs with ``realtime=True``): before step
``k`` it sleeps until ``t_wall0 + k dt``, then times the observer's estimate (the simulator's
own choice, ``deepleng_ctrl.sim.loop._observer``: under the ``europa`` scenario's
``"navigation"`` sensors the error-state EKF fed by the sensor suite, for both controllers;
under ``current_steady`` the oracle's estimate for ``mpc_adaptive_oracle``, i.e. the
tracker's own step, and the exact state for the QP tracker) + ``adapt(estimate)`` +
``controller(t, x)`` (wall clock and thread CPU time), applies the command to the truth plant
of the scenario's seed (its constant current) and goes on.

What it shows:

* the step's median and p99 (target p99 <= 1 ms for estimator + tracker), in wall clock and
  in thread CPU time (the estimator's part alone too), overall and split
  into steps during which a re-plan job was running in the worker thread and steps without;
* that re-planning never delays a control step: in real time the worker is never waited
  for (``sim_wait`` stays 0; a job not done at ``t_request + L`` is an overrun), the jobs'
  compute times against the budget, and steps that started more than a period late;
* baseline in the same run: the plain QP tracker (``QPTracker``) with the same filter.

Usage (from the repository root)::

    python -m bench.bench_adaptive [--out bench/results/adaptive.json] [--repeats 2]
                                   [--maneuver pole_balancing] [--scenarios current_steady,europa]
                                   [--seed 1000]
"""

from __future__ import annotations

import os
import time

import numpy as np

from bench.common import bench_parser, machine_info, print_table, write_results
from deepleng_ctrl import load_vehicle
from deepleng_ctrl.control.adaptive import AdaptiveQPTracker
from deepleng_ctrl.control.qp_tracker import QPTracker
from deepleng_ctrl.control.tvlqr import TVLQR
from deepleng_ctrl.sim import CurrentProcess, Plant, StateSensor, get_scenario, run_streams
from deepleng_ctrl.studies.compare import _vehicle_for, plan_references


PACINGS = ("sleep", "spin", "none")


def wait_until(deadline: float, pacing: str = "sleep") -> float:
    """Wait for ``time.perf_counter()`` to reach ``deadline`` [s]: ``"sleep"`` (the OS
    sleeps the thread), ``"spin"`` (busy-wait, the core kept running) or ``"none"`` (no
    wait: back to back).  Returns how late the call already was [s] (0 if early)."""
    pause = deadline - time.perf_counter()
    if pacing == "sleep":
        if pause > 0.0:
            time.sleep(pause)
    elif pacing == "spin":
        while time.perf_counter() < deadline:
            pass
    elif pacing != "none":
        raise ValueError(f"pacing must be one of {PACINGS}, got {pacing!r}")
    return max(0.0, -pause)


def paced_run(vehicle, controller, ref, scenario, seed: int, *, n_sub: int = 25, pacing: str = "sleep") -> dict:
    """One real-time paced closed loop (see the module docstring); per-step records.  The
    observer is the simulator's for this controller and scenario (the navigation filter
    under ``"navigation"`` sensors, for either controller).  ``pacing``: how the loop waits
    for its next period (:func:`wait_until`; ``"sleep"`` is the real-time loop, the others
    are for ``bench/bench_pacing.py``; an unknown one is refused by :func:`wait_until` at
    the first step)."""
    from deepleng_ctrl.sim.loop import _observer  # the loop's own observer choice

    dt = controller.dt
    n = int(round(ref.duration / dt))
    real = scenario.realize(seed)
    truth = scenario.plant(vehicle, real)
    rngs = run_streams(seed)
    current = CurrentProcess(real["current"], 0.0, 30.0, dt, rngs["current_ou"])  # the constant part
    plant = Plant(truth, truth.integrate(ref.state(ref.t0), np.asarray(real["initial_offset"])), dt / n_sub)
    sensor = StateSensor(truth, scenario.noise_std, rngs["noise"])
    observer = _observer(vehicle, scenario, controller, real, rngs, sensor, plant.state(), ref.t0, dt / n_sub,
                         current)
    controller.reset()
    adaptive = hasattr(controller, "adapt")
    wall, cpu, est_wall, est_cpu = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n)
    busy, late = np.zeros(n, dtype=bool), np.zeros(n)
    u_app = np.zeros(3)
    c = current.value()
    t_wall0 = time.perf_counter()
    for k in range(n):
        t = ref.t0 + k * dt
        late[k] = wait_until(t_wall0 + k * dt, pacing)
        x = plant.state()
        w0, c0 = time.perf_counter(), time.thread_time()
        est = observer.estimate(t, x, u_app)
        est_wall[k], est_cpu[k] = time.perf_counter() - w0, time.thread_time() - c0
        if adaptive:
            busy[k] = controller._worker.busy
            controller.adapt(est)
        u = controller(t, est.x)
        cpu[k], wall[k] = time.thread_time() - c0, time.perf_counter() - w0
        if adaptive:
            busy[k] |= controller._worker.busy  # a job in flight at the start or the end of the step
        u_app = plant.saturate(np.asarray(u, dtype=float))
        observer.advance(plant, u_app, c, n_sub)
    final = float(np.linalg.norm(plant.state()[:3] - ref.state(ref.t0 + n * dt)[:3]))
    return {"wall": wall, "cpu": cpu, "est_wall": est_wall, "est_cpu": est_cpu, "busy": busy, "late": late,
            "final_error": final,
            "stats": dict(getattr(controller, "stats", {}))}


def plain_tracker_setup(maneuver: str, horizon: int = 20, dt: float = 0.05):
    """``(vehicle, reference, QPTracker)``: the built-in ``maneuver`` planned as ``deepleng
    compare`` plans it, the vehicle its reference was planned for, and the plain QP tracker
    of that reference (``horizon`` steps of ``dt`` [s]); SystemExit if planning fails."""
    base = load_vehicle()
    refs, _, failed = plan_references(base, [maneuver])
    if not refs:
        raise SystemExit(f"planning failed: {failed}")
    ref = refs[maneuver]
    vehicle = _vehicle_for(base, ref)
    return vehicle, ref, QPTracker(vehicle, ref, dt=dt, horizon=horizon, tvlqr=TVLQR(vehicle, ref, dt))


def _pct(a, q):
    return float(np.percentile(a, q)) * 1e3 if a.size else None


def summarize(runs: list) -> dict:
    """Medians and p99 [ms] over every step of the runs, split by whether a job was running."""
    cat = {k: np.concatenate([r[k] for r in runs]) for k in ("wall", "cpu", "est_wall", "est_cpu", "busy", "late")}
    wall, cpu, busy = cat["wall"], cat["cpu"], cat["busy"]
    out = {"steps": int(wall.size), "wall_median_ms": _pct(wall, 50), "wall_p99_ms": _pct(wall, 99),
           "wall_max_ms": float(wall.max()) * 1e3, "cpu_median_ms": _pct(cpu, 50), "cpu_p99_ms": _pct(cpu, 99),
           "estimator_wall_median_ms": _pct(cat["est_wall"], 50), "estimator_wall_p99_ms": _pct(cat["est_wall"], 99),
           "estimator_cpu_median_ms": _pct(cat["est_cpu"], 50), "estimator_cpu_p99_ms": _pct(cat["est_cpu"], 99),
           "steps_started_late_by_a_period": int(np.sum(cat["late"] > 0.05)),
           "final_errors_m": [r["final_error"] for r in runs]}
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


def _fmt(v) -> str:
    return "-" if v is None else f"{v:.3f}"


def _row(name: str, r: dict) -> list:
    job = "jobs" in r
    return [name, r["steps"], f"{r['wall_median_ms']:.3f}/{r['wall_p99_ms']:.3f}",
            f"{r['estimator_wall_median_ms']:.3f}/{r['estimator_wall_p99_ms']:.3f}",
            f"{r['estimator_cpu_median_ms']:.3f}/{r['estimator_cpu_p99_ms']:.3f}",
            f"{r['cpu_median_ms']:.3f}/{r['cpu_p99_ms']:.3f}",
            f"{_fmt(r['wall_p99_ms_job_running'])}/{_fmt(r['wall_p99_ms_no_job'])}" if job else "-",
            r["steps_started_late_by_a_period"], r.get("jobs", "-"), r.get("overruns", "-"),
            f"{r['sim_wait_s']:.3f}" if job else "-"]


def main(argv=None) -> int:
    parser = bench_parser(__doc__, "adaptive", repeats=2)
    parser.add_argument("--maneuver", default="pole_balancing")
    parser.add_argument("--horizon", type=int, default=20)
    parser.add_argument("--scenarios", default="current_steady,europa",
                        help="comma-separated; under a scenario with 'state' sensors the adaptive tracker is fed the "
                             "oracle's estimate (the tracker's own step), under 'navigation' the filter's")
    parser.add_argument("--seed", type=int, default=1000)
    args = parser.parse_args(argv)
    vehicle, ref, plain = plain_tracker_setup(args.maneuver, args.horizon)
    load0 = os.getloadavg()
    rows = {}
    for name in args.scenarios.split(","):
        scenario = get_scenario(name.strip())
        oracle = scenario.sensors != "navigation"
        adaptive = AdaptiveQPTracker(vehicle, ref, 0.05, args.horizon, tracker=plain, realtime=True, oracle=oracle)
        results = {adaptive.name: [], "mpc": []}
        for _ in range(args.repeats):
            results[adaptive.name].append(paced_run(vehicle, adaptive, ref, scenario, args.seed))
            results["mpc"].append(paced_run(vehicle, plain, ref, scenario, args.seed))
        rows.update({f"{n} {scenario.name}": summarize(runs) for n, runs in results.items()})
    doc = {"benchmark": "adaptive", "maneuver": args.maneuver, "duration_s": ref.duration,
           "repeats": args.repeats, "horizon": args.horizon, "latency_budget_s": adaptive.latency,
           "replan_period_s": adaptive.replan_period, "scenarios": args.scenarios, "seed": args.seed,
           "results": rows, "load_average": {"before": load0, "after": os.getloadavg()}, "machine": machine_info()}
    write_results(args.out, doc)
    headers = ["controller", "steps", "step wall med/p99 [ms]", "estimator wall med/p99 [ms]",
               "estimator cpu med/p99 [ms]", "cpu med/p99 [ms]",
               "p99 job running/none [ms]", "late", "jobs", "overruns", "sim wait [s]"]
    print_table([_row(n, r) for n, r in rows.items()], headers)
    print(f"load average before/after: {load0} / {os.getloadavg()}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
