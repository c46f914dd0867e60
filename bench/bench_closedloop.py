"""Benchmark closed-loop execution: TVLQR synthesis time and simulation speed vs real time.

Measures, in one run, medians over ``--repeats``:

* TVLQR synthesis for 200 knots (a 10 s reference at dt = 0.05 s): ``linearize_along``
  (linearization + batched exact ZOH), the Riccati recursion alone (``TVLQR(lin=...)``) and
  the total, beside the cost of one ``Vehicle.linearize_error`` and one ``Vehicle.dynamics``
  call measured in the same run (the baselines: 201 linearizations are the floor).
* Closed-loop simulation speed (simulated seconds per wall-clock second) at a 20 Hz
  controller for open loop (the plant's own cost, the baseline), TVLQR and the QP tracker
  (if :mod:`deepleng_ctrl.control.qp_tracker` is importable), at the default 2 ms and at a 1 ms fine step,
  on an exact smooth reference and on the planned maneuvers of ``--trajectories DIR``.

Usage (from the repository root)::

    python -m bench.bench_closedloop [--out bench/results/closedloop.json] [--repeats 5]
                                     [--trajectories DIR]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

from bench.common import machine_info, print_table, time_call, write_results
from deepleng_ctrl import load_vehicle
from deepleng_ctrl.sim import simulate, smooth_reference
from deepleng_ctrl.trajectory import Trajectory
from deepleng_ctrl.control.tvlqr import TVLQR, OpenLoop, linearize_along


def _median_time(fn, repeats: int) -> float:
    fn()  # warm-up
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        runs.append(time.perf_counter() - t0)
    return statistics.median(runs)


def _controllers(vehicle, ref, dt):
    tv = TVLQR(vehicle, ref, dt)
    out = {"open_loop": OpenLoop(ref, dt), "tvlqr": tv}
    try:
        from deepleng_ctrl.control.qp_tracker import QPTracker
    except ImportError as exc:
        print(f"bench_closedloop: QP tracker skipped ({exc})", file=sys.stderr)
        return out
    out["mpc"] = QPTracker(vehicle, ref, dt=dt, horizon=20, tvlqr=tv)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="bench/results/closedloop.json")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--trajectories", default=None, help="folder of planned <maneuver>.npz references")
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error("--repeats must be >= 1")
    vehicle = load_vehicle()
    dt = 0.05
    ref = smooth_reference(vehicle, 10.0)
    x_mid, u_mid = ref.state(5.0), ref.input(5.0)

    base_lin = time_call(lambda: vehicle.linearize_error(x_mid, u_mid), number=200, repeats=args.repeats)
    base_dyn = time_call(lambda: vehicle.dynamics(x_mid, u_mid), number=1000, repeats=args.repeats)
    lin = linearize_along(vehicle, ref, dt)
    n_knots = lin.n_knots
    t_lin = _median_time(lambda: linearize_along(vehicle, ref, dt), args.repeats)
    t_ric = _median_time(lambda: TVLQR(vehicle, ref, dt, lin=lin), args.repeats)
    t_all = _median_time(lambda: TVLQR(vehicle, ref, dt), args.repeats)
    synthesis = {"knots": n_knots, "linearize_along_ms": t_lin * 1e3, "riccati_ms": t_ric * 1e3,
                 "total_ms": t_all * 1e3, "target_ms": 20.0,
                 "baseline_linearize_error_us": base_lin["median_us"], "baseline_dynamics_us": base_dyn["median_us"],
                 "floor_linearizations_ms": base_lin["median_us"] * n_knots * 1e-3}

    refs = {"smooth_reference": ref}
    if args.trajectories:
        for path in sorted(Path(args.trajectories).glob("*.npz")):
            refs[path.stem] = Trajectory.load(path)
    speed = []
    for name, r in refs.items():
        ctrls = _controllers(vehicle, r, dt)
        for cname, ctrl in ctrls.items():
            for step in (0.002, 0.001):
                if step == 0.001 and cname != "tvlqr":
                    continue
                rtf = []
                status = "ok"
                for _ in range(args.repeats if step == 0.002 else 1):
                    res = simulate(vehicle, ctrl, r, step=step)
                    rtf.append(res.metrics["real_time_factor"])
                    status = res.status
                speed.append({"reference": name, "controller": cname, "fine_step": step,
                              "simulated_s": res.metrics["simulated_time"], "status": status,
                              "real_time_factor_median": statistics.median(rtf),
                              "controller_time_median_ms": res.metrics["controller_time_median_ms"],
                              "controller_time_p99_ms": res.metrics["controller_time_p99_ms"]})
    results = {"machine": machine_info(), "repeats": args.repeats, "tvlqr_synthesis": synthesis,
               "closed_loop_speed": speed, "target_real_time_factor": 20.0}
    write_results(args.out, results)

    print(f"TVLQR synthesis, {n_knots} knots (median of {args.repeats}):")
    print_table([["linearize_along (lin + ZOH)", f"{t_lin * 1e3:.2f}"],
                 ["Riccati recursion + DARE", f"{t_ric * 1e3:.2f}"],
                 ["total (target <= 20)", f"{t_all * 1e3:.2f}"],
                 [f"baseline: {n_knots} x linearize_error", f"{synthesis['floor_linearizations_ms']:.2f}"],
                 ["baseline: one dynamics call [us]", f"{base_dyn['median_us']:.2f}"]], ["item", "ms"])
    print("\nclosed-loop simulation at 20 Hz (simulated s per wall s, target >= 20):")
    print_table([[s["reference"], s["controller"], f"{s['fine_step'] * 1e3:.0f}", f"{s['simulated_s']:.1f}",
                  s["status"],
                  f"{s['real_time_factor_median']:.1f}", f"{s['controller_time_median_ms']:.3f}",
                  f"{s['controller_time_p99_ms']:.3f}"] for s in speed],
                ["reference", "controller", "step [ms]", "sim [s]", "status", "RTF", "ctrl med [ms]", "ctrl p99 [ms]"])
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
