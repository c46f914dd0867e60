"""Benchmark the real-time-iteration NMPC (deepleng_ctrl.control.nmpc) in closed loop, beside
the same NMPC solved to convergence by IPOPT every step.

For each reference (the exact smooth open-loop reference, plus planned maneuvers from
``--trajectories DIR``), in one run:

* wall clock (``perf_counter``) and thread CPU time (``thread_time``: without the time the OS
  gave to other processes, which on this shared machine dominates the wall-clock tails);
* the construction time (the compiled interval Function is cached on disk: the first build
  on a machine compiles it, about 55 s at -O2, and the -O1 variant's about 16 s; later builds
  load them);
* a closed-loop simulation (``deepleng_ctrl.sim.simulate``, scenario ``--scenario``, default
  ``recovery``: 1.5 m to the side, 1 m deep, 25 deg off in heading, 0.3 m/s slow) with the
  NMPC at N = ``--horizon`` intervals.  Every step records its wall
  times (``perf_counter``): the whole step (feedback + the preparation of the next step),
  the feedback phase (state in -> input out: one ``difference``, two matrix-vector
  products, the proxsuite update and warm-started solve), the preparation phase (shift,
  the batched linearization, condensing, the QP matrices), QP iterations, fallbacks, and the
  thread CPU time per phase of the default variant's warm steps (``NMPC.info["phase_cpu_time"]``:
  feedback, store, shift, linearize, condense, qp_update, qp_solve, sensitivity);
* the variants of :data:`VARIANTS` on the same run: the default NMPC (the preparation solves
  the QP for the predicted state, the feedback moves that solution to the measured state on
  its active set), the same with the QP solved in the feedback (``feedback="solve"``), and the
  previous default (``feedback="solve"``, shooting interval 0.1 s), and the default with its
  interval Function compiled at ``-O1`` instead of ``nmpc_model.INTERVAL_LEVEL`` (``-O2``;
  left out when ``$DEEPLENG_CFLAGS`` is set, which replaces both levels);
  per variant the number of warm steps whose input came from the sensitivity
  (``sensitivity_steps`` of ``warm_steps``);
* proxsuite's sparse backend on the same condensed QPs (re-solved from the recorded data
  with the same warm start), as the QP tracker's benchmark does;
* baselines in the same run: TVLQR's and the QP tracker's closed loops on the same scenario
  (step times and final errors), and the NMPC with IPOPT (``solver="ipopt"``: exact costs
  and constraints, exact Hessian, to convergence every step) on the first ``--ipopt-steps``
  control steps of the smooth reference's run (its step time is the upper bound on time,
  its input the bound on quality: the maximum difference to the RTI's input on the same
  steps is reported).

Each variant's closed loop runs ``--repeats`` times (default 5), the variants' order rotated
every repeat, after one untimed warm-up run of the default (which also records the QPs for
the sparse replay): a step statistic (median, p99, max over a run's steps) is the median of
its repeats' values, each repeat's step median and p99 are kept beside it (``repeats``).  On
this VM one run per variant was not enough: two runs of the same code two hours apart gave
the default 5.42 and 8.21 ms and the ``feedback_solve`` variant 9.36 and 4.50 ms.  The
machine is shared (2 cores): the 1-minute load average at start and end is recorded.

Usage (from the repository root)::

    python -m bench.bench_nmpc [--out bench/results/nmpc.json] [--trajectories DIR] [--scenario recovery]
                               [--repeats 5]
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np
from proxsuite import proxqp
import scipy.sparse as sp

from bench.common import (bench_parser, load_trajectories, machine_info, print_load_range, print_table, step_stats,
                          write_results)
from deepleng_ctrl import load_vehicle
from deepleng_ctrl.control.nmpc import NMPC
from deepleng_ctrl.control.nmpc_model import INTERVAL_LEVEL, BufferedFunction, NMPCModel, compile_function
from deepleng_ctrl.control.qp_tracker import QPTracker
from deepleng_ctrl.control.tvlqr import TVLQR
from deepleng_ctrl.sim import get_scenario, simulate, smooth_reference
from deepleng_ctrl.studies.compare import _vehicle_for


def _stats_ms(values) -> dict:
    """Step statistics in milliseconds of per-step times in seconds (:func:`bench.common.step_stats`)."""
    return step_stats(values, 1e3)


def _phase_stats(infos) -> dict:
    """Median thread CPU time [ms] per phase over ``infos`` and each phase's share of the total."""
    phases = [d.get("phase_cpu_time") or {} for d in infos]
    names = sorted({k for p in phases for k in p})
    total = sum(sum(p.values()) for p in phases) or 1.0
    return {k: {"median": float(np.median([p.get(k, 0.0) for p in phases]) * 1e3),
                "share": float(sum(p.get(k, 0.0) for p in phases) / total)} for k in names}


class _Recorder:
    """Wraps the NMPC: keeps every step's QP (for the sparse-backend replay)."""

    def __init__(self, ctrl):
        self.ctrl = ctrl
        self.dt, self.name = ctrl.dt, ctrl.name
        self.qps = []

    def reset(self):
        self.ctrl.reset()
        self.qps = []

    @property
    def info(self):
        return self.ctrl.info

    def adapt(self, est):
        self.ctrl.adapt(est)

    def __call__(self, t, x):
        u = self.ctrl(t, x)
        if self.ctrl.info.get("status") == "solved" and not self.ctrl.info.get("fallback"):
            q = self.ctrl.qp_data()
            self.qps.append((q, self.ctrl._slack.copy()))
        return u


def _sparse_replay(qps, eps_abs: float) -> dict:
    """proxsuite sparse on the recorded condensed QPs, warm-started from the dense solution's
    neighbourhood the same way (zero step, previous slacks, the dense multipliers)."""
    times, iters = [], []
    qp = None
    for q, _slack in qps:
        H, C = sp.csc_matrix(q["H"]), sp.csc_matrix(q["C"])
        t0 = time.perf_counter()
        if qp is None:
            qp = proxqp.sparse.QP(H.shape[0], 0, C.shape[0])
            s = qp.settings
            s.eps_abs, s.eps_rel, s.check_duality_gap = eps_abs, 0.0, True
            s.eps_primal_inf = s.eps_dual_inf = 1e-14
            s.initial_guess = proxqp.WARM_START
            qp.init(H=H, g=q["g"], C=C, l=q["l"], u=q["u"])
        else:
            qp.update(H=H, g=q["g"], C=C, l=q["l"], u=q["u"])
        x0 = np.zeros(H.shape[0])
        x0[-4:] = _slack
        qp.solve(x0, None, q["z"])
        times.append(time.perf_counter() - t0)
        iters.append(int(qp.results.info.iter))
    return {"update_solve_ms": _stats_ms(times), "iterations_median": float(np.median(iters)) if iters else None}


# the NMPC as built by default, and in the same run the variants it is compared with
VARIANTS = {
    "default": {},
    "feedback_solve": {"feedback": "solve"},  # proxsuite in the feedback phase
    "previous_default": {"feedback": "solve", "interval_steps": 2},  # before the sensitivity feedback and h = 0.3 s
}
#: the default NMPC with its interval Function swapped for the -O1 build (the level before
#: ``nmpc_model.INTERVAL_LEVEL``): the in-run baseline of that level
O1_VARIANT = "default_interval_O1"


def _warm_up(fun: BufferedFunction, like: BufferedFunction, calls: int = 400) -> None:
    """``calls`` untimed evaluations of ``fun`` on ``like``'s current inputs (a compiled
    library's first few hundred calls in a process are 2-3x slower)."""
    for dst, src in zip(fun.args, like.args):
        dst[:] = src
    for _ in range(calls):
        fun.evaluate()


def _intervals_at(vehicle, horizon: int, level: str) -> BufferedFunction:
    """The NMPC's ``horizon`` mapped intervals of ``vehicle`` compiled at gcc ``level``
    (what ``NMPCModel.intervals_buffered`` gives, at another level)."""
    fun = compile_function(NMPCModel(vehicle, compiled=False).interval, level=level)
    return BufferedFunction(fun.map(horizon, [False] * 5 + [True], [False] * 5, {}))


def _closed_loop(ctrl, vehicle, ref, args, scenario, record: bool):
    rec = _Recorder(ctrl) if record else ctrl
    res = simulate(vehicle, rec, ref, scenario, seed=args.seed, duration=ref.duration + args.tail)
    infos = [d for d in res.info if "step_time" in d]
    ok = [d for d in infos if not d.get("fallback")]
    warm = [d for d in ok if not d.get("cold") and not d.get("late")]
    paths = [d.get("qp_path", "") for d in warm]
    out = {
        "horizon": ctrl.horizon, "interval_s": ctrl.m * ctrl.dt, "feedback": ctrl.feedback,
        "n_variables": ctrl.n, "n_constraints": ctrl.m_rows, "steps": len(infos),
        "step_ms": _stats_ms(d["step_time"] for d in infos),
        "feedback_ms": _stats_ms(d["feedback_time"] for d in infos),
        "step_cpu_ms": _stats_ms(d["step_cpu_time"] for d in infos),
        "feedback_cpu_ms": _stats_ms(d["feedback_cpu_time"] for d in infos),
        "feedback_warm_ms": _stats_ms(d["feedback_time"] for d in warm) if warm else None,
        "preparation_ms": _stats_ms(d["preparation_time"] for d in ok) if ok else None,
        "qp_iterations": {"median": float(np.median([d["iterations"] for d in infos])),
                          "max": int(max(d["iterations"] for d in infos))},
        "sensitivity_steps": int(sum(p == "sensitivity" for p in paths)), "warm_steps": len(warm),
        # per phase (NMPC.info["phase_cpu_time"]): medians over the warm steps, and the share
        # of the summed step CPU time
        "phase_cpu_ms": _phase_stats(warm),
        "fallbacks": int(sum(bool(d.get("fallback")) for d in infos)),
        "cold_starts": int(sum(bool(d.get("cold")) for d in infos)),
        "late_preparations": int(sum(bool(d.get("late")) for d in infos)),
        "final_position_error": res.metrics["final_position_error"], "status": res.status,
    }
    return out, rec


# the timings taken as medians over the repeats (each repeat's own median, p99, max)
_TIMED = ("step_ms", "feedback_ms", "step_cpu_ms", "feedback_cpu_ms", "feedback_warm_ms", "preparation_ms")


def _median_of_repeats(runs: list) -> dict:
    """One variant's figures over its repeats: the first repeat's record with every timing
    statistic of :data:`_TIMED` and every phase's median replaced by the median over the
    repeats (their spread in ``repeats``); the non-timing fields are the same in every repeat
    (the same closed loop)."""
    out = dict(runs[0])
    for key in _TIMED:
        if all(r[key] is not None for r in runs):
            out[key] = {k: float(np.median([r[key][k] for r in runs])) for k in ("median", "p99", "max")}
            out[key]["n"] = runs[0][key]["n"]
    phases = sorted({ph for r in runs for ph in r["phase_cpu_ms"]})
    zero = {"median": 0.0, "share": 0.0}
    out["phase_cpu_ms"] = {ph: {k: float(np.median([r["phase_cpu_ms"].get(ph, zero)[k] for r in runs]))
                                for k in ("median", "share")} for ph in phases}
    out["repeats"] = [{"step_cpu_ms_median": r["step_cpu_ms"]["median"], "step_cpu_ms_p99": r["step_cpu_ms"]["p99"],
                       "feedback_ms_median": r["feedback_ms"]["median"],
                       "final_position_error": r["final_position_error"]} for r in runs]
    return out


def bench_reference(name, vehicle, ref, args, scenario) -> dict:
    """The variants' closed loops on ``ref``, ``--repeats`` times each, in an order rotated
    every repeat (this VM's speed drifts by up to 2x within a minute, so one run per
    variant ranks the variants by when they ran).  Before them one untimed run of the
    default records its QPs for the sparse-backend replay and warms the compiled code."""
    load0 = os.getloadavg()[0]
    tvlqr = TVLQR(vehicle, ref, args.dt)
    qp = QPTracker(vehicle, ref, dt=args.dt, horizon=20, tvlqr=tvlqr)
    ctrls, build = {}, {}
    for label, kw in VARIANTS.items():
        t0 = time.perf_counter()
        ctrls[label] = NMPC(vehicle, ref, args.dt, horizon=args.horizon, tvlqr=tvlqr, qp_tracker=qp, **kw)
        build[label] = time.perf_counter() - t0
    labels = list(VARIANTS)
    if "DEEPLENG_CFLAGS" not in os.environ:  # (which would replace both levels alike)
        ctrls[O1_VARIANT] = NMPC(vehicle, ref, args.dt, horizon=args.horizon, tvlqr=tvlqr, qp_tracker=qp)
        ctrls[O1_VARIANT]._fun = _intervals_at(vehicle, args.horizon, "-O1")
        build[O1_VARIANT] = None  # built beside the default, not timed
        labels.append(O1_VARIANT)
    warm_up, rec = _closed_loop(ctrls["default"], vehicle, ref, args, scenario, record=True)
    sparse = _sparse_replay(rec.qps, ctrls["default"]._eps_abs)
    if O1_VARIANT in ctrls:  # its library's first calls too, on the default's last inputs
        _warm_up(ctrls[O1_VARIANT]._fun, ctrls["default"]._fun)
    runs = {label: [] for label in labels}
    for r in range(args.repeats):
        for label in labels[r % len(labels):] + labels[:r % len(labels)]:
            runs[label].append(_closed_loop(ctrls[label], vehicle, ref, args, scenario, record=False)[0])
    variants = {label: {**_median_of_repeats(runs[label]), "build_s": build[label]} for label in labels}
    out = dict(variants["default"])
    out["sparse_backend_same_qps"] = sparse
    # kept for the record, not in the medians: the process's first closed loop (the compiled
    # code's first calls are 2-3x slower) with the QP copies for the replay between its steps
    out["warm_up_run"] = {k: warm_up[k] for k in ("step_cpu_ms", "feedback_ms", "phase_cpu_ms")}
    out["variants"] = variants
    duration = ref.duration + args.tail
    for label, base in (("tvlqr", tvlqr), ("qp_tracker", qp)):
        r = simulate(vehicle, base, ref, scenario, seed=args.seed, duration=duration)
        out[label] = {"final_position_error": r.metrics["final_position_error"],
                      "step_median_ms": r.metrics["controller_time_median_ms"],
                      "step_p99_ms": r.metrics["controller_time_p99_ms"]}
    out["load_average_1min"] = [load0, os.getloadavg()[0]]
    return out


def bench_ipopt(vehicle, ref, args, scenario) -> dict:
    """RTI and IPOPT NMPC on the first ``--ipopt-steps`` steps of the same run."""
    tvlqr = TVLQR(vehicle, ref, args.dt)
    duration = args.ipopt_steps * args.dt
    runs = {}
    for label, kw in (("rti", {}), ("ipopt", {"solver": "ipopt"})):
        ctrl = NMPC(vehicle, ref, args.dt, horizon=args.horizon, tvlqr=tvlqr, fallback="tvlqr", **kw)
        res = simulate(vehicle, ctrl, ref, scenario, seed=args.seed, duration=duration)
        infos = [d for d in res.info if "step_time" in d]
        runs[label] = {"step_ms": _stats_ms(d["step_time"] for d in infos),
                       "step_cpu_ms": _stats_ms(d["step_cpu_time"] for d in infos),
                       "fallbacks": int(sum(bool(d.get("fallback")) for d in infos)),
                       "statuses": sorted({d["status"] for d in infos}),
                       "final_position_error": float(np.linalg.norm(res.log.x[-1, :3] - ref.state(res.log.t[-1])[:3])),
                       "u": res.log.u[:-1]}
    du = np.abs(runs["rti"].pop("u") - runs["ipopt"].pop("u"))
    return {**runs, "steps": args.ipopt_steps, "max_input_difference": du.max(axis=0).tolist(),
            "step_time_ratio_ipopt_over_rti": runs["ipopt"]["step_ms"]["median"] / runs["rti"]["step_ms"]["median"]}


def main(argv=None) -> int:
    p = bench_parser(__doc__, "nmpc", repeats=5, repeats_help="closed loops per variant (medians over them)")
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--dt", type=float, default=0.05)
    p.add_argument("--scenario", default="recovery")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tail", type=float, default=2.0, help="seconds simulated past the reference's end")
    p.add_argument("--trajectories", default=None, help="folder of planned Trajectory .npz files")
    p.add_argument("--only", default=None, help="comma-separated reference names to run (default: all)")
    p.add_argument("--ipopt-steps", type=int, default=10, help="control steps of the IPOPT baseline (0: skip)")
    args = p.parse_args(argv)
    nominal = load_vehicle()
    scenario = get_scenario(args.scenario)
    refs = {"smooth_reference": smooth_reference(nominal)}
    if args.trajectories:
        refs.update(load_trajectories(args.trajectories))
    only = None if args.only is None else set(args.only.split(","))
    results = {"machine": machine_info(),
               "settings": {**vars(args), "interval_level": INTERVAL_LEVEL,
                            "DEEPLENG_CFLAGS": os.environ.get("DEEPLENG_CFLAGS")},
               "scenario": scenario.to_dict(),
               "targets": {"step_median_ms": 5.0, "step_p99_ms": 15.0, "feedback_median_ms": 1.0},
               "references": {}}
    rows = []
    for name, ref in refs.items():
        if only is not None and name not in only:
            continue
        print(f"bench_nmpc: {name} ({ref.duration:.1f} s) ...", file=sys.stderr, flush=True)
        vehicle = _vehicle_for(nominal, ref)
        r = bench_reference(name, vehicle, ref, args, scenario)
        results["references"][name] = r
        for label, v in r["variants"].items():
            fw = v["feedback_warm_ms"] or {"median": float("nan")}
            sparse = r["sparse_backend_same_qps"]["update_solve_ms"] if label == "default" else {"n": 0}
            rows.append([name, label, v["steps"], f"{v['interval_s']:.2f}", v["feedback"],
                         f"{v['step_ms']['median']:.2f}", f"{v['step_ms']['p99']:.2f}",
                         f"{v['step_cpu_ms']['median']:.2f}", f"{v['step_cpu_ms']['p99']:.2f}",
                         f"{v['feedback_ms']['median']:.2f}", f"{v['feedback_cpu_ms']['median']:.2f}",
                         f"{fw['median']:.2f}",
                         f"{v['preparation_ms']['median']:.2f}" if v["preparation_ms"] else "-",
                         f"{v['qp_iterations']['median']:.0f}/{v['qp_iterations']['max']}",
                         f"{v['sensitivity_steps']}/{v['warm_steps']}", v["fallbacks"],
                         f"{sparse['median']:.2f}" if sparse["n"] else "-",
                         f"{v['final_position_error']:.3f}", f"{r['tvlqr']['final_position_error']:.3f}",
                         f"{r['qp_tracker']['final_position_error']:.3f}"])
    if args.ipopt_steps > 0:
        print("bench_nmpc: IPOPT baseline on the smooth reference ...", file=sys.stderr, flush=True)
        results["ipopt"] = bench_ipopt(nominal, refs["smooth_reference"], args, scenario)
    write_results(args.out, results)
    print_table(rows, ["reference", "variant", "steps", "h s", "feedback", "step med ms", "step p99 ms",
                       "cpu med ms", "cpu p99 ms", "feedback med ms", "fb cpu med ms", "fb warm med ms",
                       "prep med ms", "QP iters med/max", "sensitivity/warm", "fallbacks", "sparse med ms",
                       "nmpc final m", "tvlqr final m", "qp final m"])
    for name, r in results["references"].items():  # where the default's step goes
        ph = r["variants"]["default"]["phase_cpu_ms"]
        print(f"{name}, default, CPU per phase (warm-step medians, ms; share of the total): "
              + ", ".join(f"{k} {v['median']:.2f} ({100 * v['share']:.0f} %)"
                          for k, v in sorted(ph.items(), key=lambda kv: -kv[1]["share"])))
    if "ipopt" in results:
        ip = results["ipopt"]
        print(f"IPOPT ({ip['steps']} steps): step median {ip['ipopt']['step_ms']['median']:.0f} ms "
              f"(RTI {ip['rti']['step_ms']['median']:.2f} ms), max |u_rti - u_ipopt| = {ip['max_input_difference']}")
    print_load_range(results)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
