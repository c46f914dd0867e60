"""Benchmark the proxsuite QP tracker (deepleng_ctrl.control.qp_tracker) step in closed loop, beside OSQP.

For each reference (an exact smooth open-loop reference, plus planned maneuvers from
``--trajectories DIR`` or ``--plan``), in one run:

* the precomputation (condensed matrices for every knot) and the whole construction time;
* a closed-loop simulation (``deepleng_ctrl.sim.simulate``, scenario ``--scenario``, default
  ``combined``: +-30 % added mass / damping, 0.1 m/s current, plus an initial offset) with
  the QP tracker at N = ``--horizon``.  Every control step is timed with everything in the
  loop (``difference``, the linear term, bounds, proxsuite update + warm-started solve,
  status check): wall clock (``perf_counter``) and thread CPU time (``thread_time``, which
  leaves out time the OS gave to other processes; this 2-core machine is shared);
* OSQP solving the SAME QP at every step of the same run (same matrices, bounds, warm start
  from its own previous solution taken the same way as the tracker's, ``eps_abs`` the same,
  ``eps_rel = 0``, no polishing, termination checked every iteration: OSQP's default of
  every 25 would make it run at least 25 iterations on QPs it solves in one), timed for its
  ``update`` + ``warm_start`` + ``solve`` only (its matrices are also precomputed): a
  baseline, reported as the ratios of OSQP's median and 99th percentile over the tracker's
  whole-step median and p99 ("solver-only": over proxsuite's update + solve).  The earlier
  target "3x faster than OSQP at the median" is retired (issue 12): both solvers need about
  one iteration on these well-conditioned QPs, so the ratio measures overheads, not the
  solver; the p99 ratio says how the worst steps compare;
* baselines in the same run: TVLQR's step, the former formulation (``variables="input"``,
  shifted warm start) with OSQP on its QPs too, proxsuite's sparse backend on the same QPs,
  a fresh ``init`` per step instead of ``update``, the tracker with the soft angle/rate
  bounds on all N steps (``soft_steps="all"``) instead of the default thinned set, and the
  ``certify_unconstrained`` option (steps whose TVLQR plan meets every row skip the solver;
  not a solver comparison, so OSQP is not run against it), and the tracker without the
  active-set polish (``polish=False``: proxsuite's solution as it is) beside the default
  tracker run the same way (``without_osqp_twin``: no OSQP solve between its steps, which
  cools the caches of the main run): their difference is the polish's cost.

Medians and 99th percentiles are taken over all steps of ``--repeats`` closed-loop runs.

Usage (from the repository root)::

    python -m bench.bench_mpc [--out bench/results/mpc.json] [--repeats 3] [--horizon 20]
                              [--trajectories DIR | --plan] [--scenario combined] [--only NAMES]

The run-to-run spread on the shared 2-core VM is large (wall p99 especially, when other
processes preempt the loop): compare the CPU-time columns and the load average printed.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import replace

import numpy as np
import scipy.sparse as sp

from bench.common import (bench_parser, load_trajectories, machine_info, print_load_range, print_table, step_stats,
                          write_results)
from deepleng_ctrl import load_vehicle
from deepleng_ctrl.control.qp_tracker import QPTracker
from deepleng_ctrl.sim import get_scenario, simulate, smooth_reference
from deepleng_ctrl.control.tvlqr import TVLQR, linearize_along

OFFSET = (0.3, -0.3, 0.2, 0.0, 0.0, 0.1, 0.1, -0.1) + (0.0,) * 8  # m, rad: start off the reference


class _OsqpTwin:
    """OSQP on the QPs of a QPTracker: fixed sparsity, matrices precomputed per knot."""

    def __init__(self, tracker: QPTracker, eps_abs: float, max_iter: int, check_every: int = 1):
        import osqp

        self.tracker = tracker
        n = tracker.n
        hess = np.stack([tracker._qp_hessian(k) for k in range(tracker.nk)])
        p_pat = sp.csc_matrix(np.triu((np.abs(hess) > 0.0).any(axis=0)).astype(float))
        c_pat = sp.csc_matrix((np.abs(tracker.C) > 0.0).any(axis=0).astype(float))
        self._p_idx = (p_pat.indices, np.repeat(np.arange(n), np.diff(p_pat.indptr)))
        self._a_idx = (c_pat.indices, np.repeat(np.arange(n), np.diff(c_pat.indptr)))
        self.Px = np.ascontiguousarray(hess[:, self._p_idx[0], self._p_idx[1]])
        self._p_const = bool(np.all(self.Px == self.Px[0]))  # innovation form: one Hessian
        self.Ax = np.ascontiguousarray(tracker.C[:, self._a_idx[0], self._a_idx[1]])
        self._p_pat, self._a_pat = p_pat, c_pat
        self._osqp = osqp
        # OSQP's defaults otherwise (adaptive rho); termination checked every iteration: the
        # warm-started QPs converge in a few iterations, the default check every 25 would
        # make it run at least 25
        self.settings = {"eps_abs": eps_abs, "eps_rel": 0.0, "polishing": False, "warm_starting": True,
                         "verbose": False, "max_iter": max_iter, "check_termination": check_every}
        self.reset()

    def reset(self):
        self.solver = None
        self.k = -1
        self.x = self.y = None

    def solve(self, d: dict, k: int):
        """Solve the tracker's last QP; returns (first du (3,), wall s, cpu s, status, iterations)."""
        w0, c0 = time.perf_counter(), time.thread_time()
        if self.solver is None:
            P = sp.csc_matrix((self.Px[k], self._p_pat.indices, self._p_pat.indptr), shape=self._p_pat.shape)
            A = sp.csc_matrix((self.Ax[k], self._a_pat.indices, self._a_pat.indptr), shape=self._a_pat.shape)
            self.solver = self._osqp.OSQP()
            self.solver.setup(P=P, q=d["g"], A=A, l=d["l"], u=d["u"], **self.settings)
        elif k != self.k:
            if self._p_const:
                self.solver.update(q=d["g"], l=d["l"], u=d["u"], Ax=self.Ax[k])
            else:
                self.solver.update(q=d["g"], l=d["l"], u=d["u"], Px=self.Px[k], Ax=self.Ax[k])
        else:
            self.solver.update(q=d["g"], l=d["l"], u=d["u"])
        if self.x is not None:
            tr = self.tracker
            if k == self.k + 1 and tr.warm_start == "shifted":
                self.solver.warm_start(x=self.x[tr._shift_x], y=self.y[tr._shift_z])
            else:
                self.solver.warm_start(x=self.x, y=self.y)
        res = self.solver.solve()
        wall, cpu = time.perf_counter() - w0, time.thread_time() - c0
        status = str(res.info.status)
        ok = status == "solved"
        if ok:
            self.x, self.y = res.x.copy(), res.y.copy()
        self.k = k
        du0 = d["plan_offset"][:3] + d["plan_map"][:3] @ res.x if ok else np.full(3, np.nan)
        return du0, wall, cpu, status, int(res.info.iter)


class _Probe:
    """A controller wrapper: runs the tracker, then (untimed by the tracker) OSQP on its QP."""

    def __init__(self, tracker: QPTracker, twin: _OsqpTwin | None):
        self.tracker, self.twin = tracker, twin
        self.dt, self.name = tracker.dt, tracker.name
        self.rows: list = []
        self.info: dict = {}

    def reset(self):
        self.tracker.reset()
        if self.twin is not None:
            self.twin.reset()

    def __call__(self, t, x):
        u = self.tracker(t, x)
        info = self.tracker.info
        row = {"wall": info["step_time"], "cpu": info["step_cpu_time"], "solve": info["solve_time"],
               "iters": info["iterations"], "fallback": info["fallback"], "k": info["k"],
               "certified": bool(info.get("certified", False))}
        if self.twin is not None and not info["fallback"]:
            d = self.tracker.qp_data()
            du0, wall, cpu, status, iters = self.twin.solve(d, info["k"])
            row.update(osqp_wall=wall, osqp_cpu=cpu, osqp_ok=status == "solved", osqp_iters=iters,
                       du_diff=float(np.abs(du0 - (info["u_qp"] - self.tracker.lin.u[info["k"]])).max()))
        self.rows.append(row)
        self.info = info
        return u


def _us(values) -> dict:
    """Step statistics in microseconds of per-step times in seconds (None / non-finite dropped)."""
    return step_stats(values, 1e6)


def _fresh_init_replay(tracker: QPTracker, steps: list) -> dict:
    """Re-solve recorded QPs with a fresh proxsuite object + init per step (no warm start)."""
    from proxsuite import proxqp

    from deepleng_ctrl.control import qp_tracker as _mpc

    walls = []
    for d in steps:
        w0 = time.perf_counter()
        qp = proxqp.dense.QP(tracker.n, 0, tracker.m, False, proxqp.dense.HessianType.Dense, _mpc._DENSE_BACKEND)
        qp.settings.eps_abs = tracker._eps_abs
        qp.settings.eps_rel = 0.0
        qp.settings.max_iter = tracker._max_iter
        qp.settings.max_iter_in = tracker._max_iter_in
        qp.init(H=d["H"], g=d["g"], C=d["C"], l=d["l"], u=d["u"])
        qp.solve()
        walls.append(time.perf_counter() - w0)
    return _us(walls)


def bench_reference(name, vehicle, ref, args, scenario):
    dt, N = args.dt, args.horizon
    duration = ref.duration + args.tail
    load_start = os.getloadavg()[0]
    t0 = time.perf_counter()
    lin = linearize_along(vehicle, ref, dt, extra_steps=N)
    t_lin = time.perf_counter() - t0
    t0 = time.perf_counter()
    lqr = TVLQR(vehicle, ref, dt, lin=lin)
    t_lqr = time.perf_counter() - t0
    t0 = time.perf_counter()
    tracker = QPTracker(vehicle, ref, dt, N, tvlqr=lqr, lin=lin, eps_abs=args.eps)
    t_pre = time.perf_counter() - t0
    twin = None if args.no_osqp else _OsqpTwin(tracker, args.eps, args.osqp_max_iter, args.osqp_check_termination)
    probe = _Probe(tracker, twin)
    metrics = []
    first = None
    for _ in range(args.repeats):
        res = simulate(vehicle, probe, ref, scenario, seed=args.seed, duration=duration)
        metrics.append({k: res.metrics[k] for k in ("final_position_error", "rms_position_error",
                                                    "saturated_fraction", "angle_stop_fraction")})
        metrics[-1]["status"] = res.status
        first = res if first is None else first
    rows = probe.rows
    # the first run's QPs again (same estimated states), for the fresh-init replay
    replay_steps = []
    tracker.reset()
    for i in range(min(args.replay, first.log.n - 1)):
        tracker(float(first.log.t[i]), first.log.extra["x_est"][i])
        replay_steps.append(tracker.qp_data())
    fresh = _fresh_init_replay(tracker, replay_steps)

    # baselines in the same run: TVLQR alone, proxsuite's sparse backend, the soft bounds on
    # every step, and the former formulation (input variables, shifted warm start)
    res_lqr = simulate(vehicle, lqr, ref, scenario, seed=args.seed, duration=duration)
    base = {}
    for label, kw in (("sparse_backend", {"backend": "sparse"}), ("all_soft_steps", {"soft_steps": "all"}),
                      ("input_variables", {"variables": "input", "warm_start": "shifted"}),
                      ("certify_unconstrained", {"certify_unconstrained": True}),
                      ("without_osqp_twin", {}), ("no_polish", {"polish": False})):
        other = QPTracker(vehicle, ref, dt, N, tvlqr=lqr, lin=lin, eps_abs=args.eps, **kw)
        # OSQP on the former formulation's QPs too (they are harder for it)
        otwin = (_OsqpTwin(other, args.eps, args.osqp_max_iter, args.osqp_check_termination)
                 if label == "input_variables" and not args.no_osqp else None)
        oprobe = _Probe(other, otwin)
        res_o = simulate(vehicle, oprobe, ref, scenario, seed=args.seed, duration=duration)
        base[label] = {"step_wall_us": _us(r["wall"] for r in oprobe.rows),
                       "step_cpu_us": _us(r["cpu"] for r in oprobe.rows),
                       "iterations": {"median": float(np.median([r["iters"] for r in oprobe.rows])),
                                      "max": int(max(r["iters"] for r in oprobe.rows))},
                       "fallbacks": int(sum(r["fallback"] for r in oprobe.rows)),
                       "certified_fraction": float(np.mean([r["certified"] for r in oprobe.rows])),
                       "final_position_error": res_o.metrics["final_position_error"]}
        if otwin is not None:
            orows = [r for r in oprobe.rows if "osqp_wall" in r]
            base[label]["osqp_update_solve_wall_us"] = _us(r["osqp_wall"] for r in orows)
            base[label]["osqp_iterations_median"] = float(np.median([r["osqp_iters"] for r in orows]))
            base[label]["speedup_vs_osqp_wall"] = (base[label]["osqp_update_solve_wall_us"]["median"]
                                                   / base[label]["step_wall_us"]["median"])

    out = {
        "knots": int(tracker.nk), "n_variables": int(tracker.n), "n_constraints": int(tracker.m),
        "linearize_s": t_lin, "tvlqr_s": t_lqr, "precompute_s": t_pre,
        "step_wall_us": _us(r["wall"] for r in rows),
        "step_cpu_us": _us(r["cpu"] for r in rows),
        "proxsuite_update_solve_us": _us(r["solve"] for r in rows),
        "iterations": {"median": float(np.median([r["iters"] for r in rows])), "max": int(max(r["iters"] for r in rows))},
        "fallbacks": int(sum(r["fallback"] for r in rows)), "steps": len(rows),
        "tvlqr_step_us": {"median": res_lqr.metrics["controller_time_median_ms"] * 1e3,
                          "p99": res_lqr.metrics["controller_time_p99_ms"] * 1e3},
        "tvlqr_final_position_error": res_lqr.metrics["final_position_error"],
        "fresh_init_solve_wall_us": fresh,
        "soft_steps": tracker.soft_steps.tolist(), "variables": tracker.variables,
        "warm_start": tracker.warm_start, "baselines": base,
        "closed_loop": metrics, "load_average_1min": [load_start, os.getloadavg()[0]],
    }
    if twin is not None:
        orows = [r for r in rows if "osqp_wall" in r]
        out["osqp_update_solve_wall_us"] = _us(r["osqp_wall"] for r in orows)
        out["osqp_update_solve_cpu_us"] = _us(r["osqp_cpu"] for r in orows)
        out["osqp_iterations"] = {"median": float(np.median([r["osqp_iters"] for r in orows])),
                                  "max": int(max(r["osqp_iters"] for r in orows))}
        out["osqp_not_solved"] = int(sum(not r["osqp_ok"] for r in orows))
        diffs = [r["du_diff"] for r in orows if r["osqp_ok"]]
        out["max_first_input_difference"] = float(max(diffs)) if diffs else None
        out["speedup_vs_osqp_wall"] = out["osqp_update_solve_wall_us"]["median"] / out["step_wall_us"]["median"]
        out["speedup_vs_osqp_cpu"] = out["osqp_update_solve_cpu_us"]["median"] / out["step_cpu_us"]["median"]
        out["p99_ratio_vs_osqp_wall"] = out["osqp_update_solve_wall_us"]["p99"] / out["step_wall_us"]["p99"]
        out["p99_ratio_vs_osqp_cpu"] = out["osqp_update_solve_cpu_us"]["p99"] / out["step_cpu_us"]["p99"]
        out["speedup_solver_only_wall"] = (out["osqp_update_solve_wall_us"]["median"]
                                           / out["proxsuite_update_solve_us"]["median"])
    return out


def _fmt(v) -> str:
    return "-" if v is None else f"{v:.0f}"


def _references(vehicle, args):
    refs = {"smooth_reference": smooth_reference(vehicle)}
    if args.trajectories:
        refs.update(load_trajectories(args.trajectories))
    elif args.plan:
        from deepleng_ctrl.studies.compare import plan_references

        # planned as `deepleng compare` plans them (each maneuver's own margins)
        planned, _, failed = plan_references(vehicle, ["pole_balancing", "quarter_helix", "steep_elevation"])
        refs.update(planned)
        for f in failed:
            print(f"bench_mpc: {f['maneuver']} skipped: {f['reason']}", file=sys.stderr)
    return refs


def main(argv=None) -> int:
    p = bench_parser(__doc__, "mpc", repeats=3)
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--dt", type=float, default=0.05)
    p.add_argument("--eps", type=float, default=None, help="eps_abs for both solvers (default: QPTracker's)")
    p.add_argument("--osqp-max-iter", type=int, default=4000)
    p.add_argument("--osqp-check-termination", type=int, default=1,
                   help="OSQP checks convergence every this many iterations (its default is 25)")
    p.add_argument("--only", default=None, help="comma-separated reference names to run (default: all)")
    p.add_argument("--scenario", default="combined", help="sim scenario name (an initial offset is added)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tail", type=float, default=2.0, help="seconds simulated past the reference's end")
    p.add_argument("--replay", type=int, default=60, help="steps re-solved with a fresh init per step")
    p.add_argument("--trajectories", default=None, help="folder of planned Trajectory .npz files")
    p.add_argument("--plan", action="store_true", help="plan the three maneuvers in this run (needs IPOPT)")
    p.add_argument("--no-osqp", action="store_true")
    args = p.parse_args(argv)
    if args.eps is None:
        import inspect

        args.eps = inspect.signature(QPTracker).parameters["eps_abs"].default
    vehicle = load_vehicle()
    base = get_scenario(args.scenario)
    scenario = replace(base, name=base.name + "+offset", initial_offset=OFFSET)
    results = {"machine": machine_info(), "settings": {k: v for k, v in vars(args).items()},
               "scenario": scenario.to_dict(), "targets": {"step_median_us": 250.0, "step_p99_us": 1500.0},
               "baselines": {"osqp": "same QPs; ratios speedup_vs_osqp_* (median) and p99_ratio_vs_osqp_* "
                                     "(the former 3x-at-the-median target is retired)"},
               "references": {}}
    rows = []
    only = None if args.only is None else set(args.only.split(","))
    for name, ref in _references(vehicle, args).items():
        if only is not None and name not in only:
            continue
        print(f"bench_mpc: {name} ({ref.duration:.1f} s) ...", file=sys.stderr, flush=True)
        r = bench_reference(name, vehicle, ref, args, scenario)
        results["references"][name] = r
        b = r["baselines"]
        rows.append([name, r["knots"], f"{r['precompute_s'] * 1e3:.0f}",
                     _fmt(r["step_wall_us"]["median"]), _fmt(r["step_wall_us"]["p99"]),
                     _fmt(r["step_cpu_us"]["median"]), _fmt(r["step_cpu_us"]["p99"]),
                     f"{r['iterations']['median']:.0f}/{r['iterations']['max']}", r["fallbacks"],
                     _fmt(r.get("osqp_update_solve_wall_us", {}).get("median")),
                     _fmt(r.get("osqp_update_solve_wall_us", {}).get("p99")),
                     f"{r['speedup_vs_osqp_wall']:.1f}" if "speedup_vs_osqp_wall" in r else "-",
                     f"{r['speedup_vs_osqp_cpu']:.1f}" if "speedup_vs_osqp_cpu" in r else "-",
                     f"{r['p99_ratio_vs_osqp_wall']:.1f}" if "p99_ratio_vs_osqp_wall" in r else "-",
                     f"{r['speedup_solver_only_wall']:.1f}" if "speedup_solver_only_wall" in r else "-",
                     _fmt(r["tvlqr_step_us"]["median"]), _fmt(b["input_variables"]["step_wall_us"]["median"]),
                     _fmt(b["input_variables"]["step_wall_us"]["p99"]),
                     f"{b['input_variables']['iterations']['median']:.0f}",
                     f"{b['input_variables'].get('speedup_vs_osqp_wall', float('nan')):.1f}",
                     _fmt(b["sparse_backend"]["step_wall_us"]["median"]),
                     _fmt(r["fresh_init_solve_wall_us"]["median"]), _fmt(b["all_soft_steps"]["step_wall_us"]["median"]),
                     _fmt(b["all_soft_steps"]["step_wall_us"]["p99"]),
                     _fmt(b["certify_unconstrained"]["step_wall_us"]["median"]),
                     _fmt(b["certify_unconstrained"]["step_wall_us"]["p99"]),
                     f"{100 * b['certify_unconstrained']['certified_fraction']:.0f}"])
    write_results(args.out, results)
    print_table(rows, ["reference", "knots", "precomp ms", "step med us", "step p99 us", "cpu med us",
                       "cpu p99 us", "iters med/max", "fallbacks", "osqp med us", "osqp p99 us", "x vs osqp", "x vs osqp cpu",
                       "p99 x vs osqp",
                       "solver-only x",
                       "tvlqr med us", "input-vars med us", "input-vars p99 us", "input-vars iters", "input-vars x vs osqp",
                       "sparse med us", "fresh-init med us", "all-steps med us", "all-steps p99 us",
                       "certify med us", "certify p99 us", "certified %"])
    print_load_range(results)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
