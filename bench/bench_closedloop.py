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
  Every case is simulated ``--repeats`` times; per row of ``closed_loop_speed`` (its
  ``repeats`` says how many): ``real_time_factor_median`` is the median of the runs' real-time
  factors, ``controller_time_median_ms`` the median of the runs' controller-step medians,
  ``controller_time_p99_ms`` the median of the runs' p99s, ``simulated_s`` the median of the
  simulated durations (the same in every run of a deterministic loop), and ``status`` is
  ``"ok"`` if every run was, else the first other status.

Usage (from the repository root)::

    python -m bench.bench_closedloop [--out bench/results/closedloop.json] [--repeats 5]
                                     [--trajectories DIR]
"""

from __future__ import annotations

import statistics
import sys

from bench.common import (bench_parser, load_trajectories, machine_info, median_wall, print_table, time_call,
                          write_results)
from deepleng_ctrl import load_vehicle
from deepleng_ctrl.sim import simulate, smooth_reference
from deepleng_ctrl.control.tvlqr import TVLQR, OpenLoop, linearize_along

#: what each row of ``closed_loop_speed`` holds (written into the JSON beside it)
SPEED_FIELDS = ("medians over the row's `repeats` simulations: real_time_factor_median (of the runs' real-time "
                "factors), controller_time_median_ms (of the runs' controller-step medians), controller_time_p99_ms "
                "(of the runs' p99s), simulated_s; status: 'ok' if every run was ok, else the first other status")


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


def speed_row(results: list) -> dict:
    """One row of ``closed_loop_speed`` from the ``simulate`` results of its repeats
    (see :data:`SPEED_FIELDS`)."""
    def median(key):
        return statistics.median(r.metrics[key] for r in results)

    bad = [r.status for r in results if r.status != "ok"]
    return {"repeats": len(results), "simulated_s": median("simulated_time"), "status": bad[0] if bad else "ok",
            "real_time_factor_median": median("real_time_factor"),
            "controller_time_median_ms": median("controller_time_median_ms"),
            "controller_time_p99_ms": median("controller_time_p99_ms")}


def main(argv=None) -> int:
    parser = bench_parser(__doc__, "closedloop", repeats=5)
    parser.add_argument("--trajectories", default=None, help="folder of planned <maneuver>.npz references")
    args = parser.parse_args(argv)
    vehicle = load_vehicle()
    dt = 0.05
    ref = smooth_reference(vehicle, 10.0)
    x_mid, u_mid = ref.state(5.0), ref.input(5.0)

    base_lin = time_call(lambda: vehicle.linearize_error(x_mid, u_mid), number=200, repeats=args.repeats)
    base_dyn = time_call(lambda: vehicle.dynamics(x_mid, u_mid), number=1000, repeats=args.repeats)
    lin = linearize_along(vehicle, ref, dt)
    n_knots = lin.n_knots
    t_lin = median_wall(lambda: linearize_along(vehicle, ref, dt), args.repeats, warm_up=True).median
    t_ric = median_wall(lambda: TVLQR(vehicle, ref, dt, lin=lin), args.repeats, warm_up=True).median
    t_all = median_wall(lambda: TVLQR(vehicle, ref, dt), args.repeats, warm_up=True).median
    synthesis = {"knots": n_knots, "linearize_along_ms": t_lin * 1e3, "riccati_ms": t_ric * 1e3,
                 "total_ms": t_all * 1e3, "target_ms": 20.0,
                 "baseline_linearize_error_us": base_lin["median_us"], "baseline_dynamics_us": base_dyn["median_us"],
                 "floor_linearizations_ms": base_lin["median_us"] * n_knots * 1e-3}

    refs = {"smooth_reference": ref}
    if args.trajectories:
        refs.update(load_trajectories(args.trajectories))
    speed = []
    for name, r in refs.items():
        ctrls = _controllers(vehicle, r, dt)
        for cname, ctrl in ctrls.items():
            for step in (0.002, 0.001):
                if step == 0.001 and cname != "tvlqr":
                    continue
                runs = [simulate(vehicle, ctrl, r, step=step) for _ in range(args.repeats)]
                speed.append({"reference": name, "controller": cname, "fine_step": step, **speed_row(runs)})
    results = {"machine": machine_info(), "repeats": args.repeats, "tvlqr_synthesis": synthesis,
               "closed_loop_speed": speed, "closed_loop_speed_fields": SPEED_FIELDS, "target_real_time_factor": 20.0}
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
