"""Benchmark Monte-Carlo campaigns on dask.distributed: throughput on 1 and 2 workers, the
fixed overhead, and a 10,000-run sweep interrupted and resumed.

``--part throughput`` (default): a 200-run campaign (the exact smooth reference of 2.5 s,
TVLQR and the QP tracker, scenario ``combined``, 100 seeds), each repeat timed in process
(serial, the baseline), on a local cluster of 1 worker and of 2 workers (the configurations
interleaved per repeat, so a change of the machine's load hits all alike); per
configuration the medians over ``--repeats`` of: cluster start (LocalCluster + Client),
shipping the vehicle and references and building the controllers (one synthesis task per
pair), the runs, the shutdown; runs per second = 200 / runs time; the 2-worker / 1-worker
ratio.  The load average before and after is recorded: the 2 cores are shared.

``--part sweep``: ``deepleng sweep`` over 5 short exact references (2 s each) x TVLQR, QP
tracker x mismatch {0, .06, .12, .18, .24, .3} x current speed {0, .025, .05, .075, .1} x
35 seeds (the mismatch-0, current-0 cell is deterministic: 1 run) = 10,160 runs, started as
a subprocess, SIGKILLed (with its cluster's processes) once ``--kill-at`` of the runs are
recorded, then resumed.  Recorded: the driver's peak RSS in each part (``VmHWM`` of
``/proc/<pid>/status``, polled), the wall times, the records before the kill (all still
byte-identical after the resume, so none was rerun) and the final count (none lost, none
twice).

The results file keeps the part not run: each part's section (``throughput``, ``sweep``)
holds the ``machine`` facts (commit, date, packages) of the run that measured it; the
top-level ``machine`` is the last invocation's, whichever part it ran.

Usage (from the repository root)::

    python -m bench.bench_campaign [--part throughput|sweep] [--repeats 3] [--out bench/results/campaign.json]
"""

from __future__ import annotations

import json
import os
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

from bench.common import bench_parser, machine_info, print_table, write_results

_CLI = "import sys; from deepleng_ctrl.cli import main; sys.exit(main(sys.argv[1:]))"


# ---------------------------------------------------------------------------- throughput
def _campaign(execution, vehicle, refs, controllers, scenarios, seeds, scheduler_start: float) -> dict:
    from deepleng_ctrl.studies.campaign import (RunSettings, enumerate_runs, execute_runs, open_executor, ship,
                                                synthesize)

    settings = RunSettings(keep_logs="none")
    t0 = time.perf_counter()
    with open_executor(execution, stream=open(os.devnull, "w")) as ex:
        t1 = time.perf_counter()
        shipped = ship(ex, vehicle, refs)
        infos = synthesize(ex, shipped, controllers, settings)
        t2 = time.perf_counter()
        # the pairs that were built, as deepleng_ctrl.studies.compare.run_campaign takes them
        built = {pair for pair, info in infos.items() if "skipped" not in info}
        specs = enumerate_runs({m: controllers for m in refs}, built, scenarios, seeds)
        records = execute_runs(ex, specs, shipped, settings, progress=False)
        t3 = time.perf_counter()
    t4 = time.perf_counter()
    assert len(records) == len(specs)
    return {"cluster_start_s": scheduler_start + (t1 - t0), "ship_and_synthesis_s": t2 - t1, "runs_s": t3 - t2,
            "close_s": t4 - t3, "runs": len(specs), "runs_per_s": len(specs) / (t3 - t2)}


def _with_cluster(n_workers: int, fn) -> dict:
    """``fn(execution, start seconds)`` on a fresh local cluster of ``n_workers``, shut down after."""
    from distributed import LocalCluster

    from deepleng_ctrl.studies.campaign import WORKER_ENV, Execution

    t0 = time.perf_counter()
    cluster = LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                           dashboard_address="127.0.0.1:0", env=dict(WORKER_ENV))
    start = time.perf_counter() - t0
    try:
        res = fn(Execution(scheduler=cluster.scheduler_address, progress=False), start)
    finally:
        t1 = time.perf_counter()
        cluster.close()
    res["cluster_close_s"] = time.perf_counter() - t1
    res["total_s"] = time.perf_counter() - t0
    return res


def throughput(repeats: int, seeds: int = 100) -> dict:
    from deepleng_ctrl import load_vehicle
    from deepleng_ctrl.sim import get_scenario, smooth_reference
    from deepleng_ctrl.studies.campaign import Execution

    vehicle = load_vehicle()
    refs = {"wiggle": smooth_reference(vehicle, 2.5)}
    controllers, scenarios = ["tvlqr", "mpc"], [get_scenario("combined")]
    load_before = os.getloadavg()
    samples: dict = {"serial": [], "1 worker": [], "2 workers": []}
    for rep in range(repeats):
        for name in samples:
            if name == "serial":
                t0 = time.perf_counter()
                res = _campaign(Execution(serial=True, progress=False), vehicle, refs, controllers, scenarios,
                                seeds, 0.0)
                res["total_s"] = time.perf_counter() - t0
            else:
                n = 1 if name == "1 worker" else 2
                res = _with_cluster(n, lambda ex, start: _campaign(ex, vehicle, refs, controllers, scenarios,
                                                                   seeds, start))
            res["load_average_1min_after"] = os.getloadavg()[0]
            samples[name].append(res)
            print(f"repeat {rep}: {name}: {res['runs_per_s']:.2f} runs/s ({res['runs_s']:.1f} s of runs, "
                  f"start {res['cluster_start_s']:.1f} s, ship+synthesis {res['ship_and_synthesis_s']:.2f} s)",
                  flush=True)
    med = {name: {k: statistics.median(s[k] for s in rs) for k in rs[0] if isinstance(rs[0][k], (int, float))}
           for name, rs in samples.items()}
    ratio = med["2 workers"]["runs_per_s"] / med["1 worker"]["runs_per_s"]
    per_repeat = [b["runs_per_s"] / a["runs_per_s"] for a, b in zip(samples["1 worker"], samples["2 workers"])]
    return {"campaign": {"reference": "smooth_reference 2.5 s", "controllers": controllers,
                         "scenario": "combined", "seeds": seeds, "runs": 2 * seeds},
            "repeats": repeats, "median": med, "samples": samples,
            "ratio_2_over_1_workers": ratio, "ratio_per_repeat": per_repeat, "target_ratio": 1.8,
            "target_met": ratio >= 1.8, "load_average_before": list(load_before),
            "load_average_after": list(os.getloadavg())}


# ---------------------------------------------------------------------------- the sweep
SWEEP_GRID = ("mismatch=0,0.06,0.12,0.18,0.24,0.3", "current_speed=0,0.025,0.05,0.075,0.1")


def _references(folder: Path) -> list:
    from deepleng_ctrl import load_vehicle
    from deepleng_ctrl.sim import smooth_reference, trim_reference

    v = load_vehicle()
    refs = {"cruise": trim_reference(v, duration=2.0), "wiggle": smooth_reference(v, 2.0),
            "surge": smooth_reference(v, 2.0, thrust=(30.0, 60.0)),
            "turn": smooth_reference(v, 2.0, psi_amplitude=0.3, phi_amplitude=0.05),
            "climb": smooth_reference(v, 2.0, psi_amplitude=0.02, phi_amplitude=0.3)}
    folder.mkdir(parents=True, exist_ok=True)
    for name, ref in refs.items():
        ref.save(folder / f"{name}.npz", overwrite=True)
    return list(refs)


def _peak_rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def _watch(proc, records: Path, kill_at: int | None) -> dict:
    """Poll the driver until it exits (or, with ``kill_at``, until that many records exist,
    then SIGKILL its process group); its peak RSS and the wall time."""
    t0, peak, killed = time.perf_counter(), 0.0, False
    while proc.poll() is None:
        peak = max(peak, _peak_rss_mb(proc.pid) or 0.0)
        if kill_at is not None and records.is_dir() and sum(1 for _ in records.glob("*.json")) >= kill_at:
            os.killpg(proc.pid, signal.SIGKILL)
            killed = True
            break
        time.sleep(0.5)
    proc.wait()
    return {"wall_s": time.perf_counter() - t0, "driver_peak_rss_mb": peak, "killed": killed,
            "returncode": proc.returncode}


def sweep(out: Path, seeds: int, kill_fraction: float) -> dict:
    import hashlib

    names = _references(out.parent / "sweep_refs")
    argv = ["sweep", "--maneuvers", ",".join(names), "--trajectories", str(out.parent / "sweep_refs"),
            "--controllers", "tvlqr,mpc", "--seeds", str(seeds), "--out", str(out), "--keep-logs", "failed"]
    for g in SWEEP_GRID:
        argv += ["--grid", g]
    expected = len(names) * 2 * (29 * seeds + 1)
    log = open(out.parent / "sweep_driver.log", "w")
    t0 = time.perf_counter()
    first = _watch(subprocess.Popen([sys.executable, "-c", _CLI, *argv], stdout=log, stderr=log,
                                    start_new_session=True), out / "records", int(kill_fraction * expected))
    before = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in (out / "records").glob("*.json")}
    second = _watch(subprocess.Popen([sys.executable, "-c", _CLI, *argv, "--resume"], stdout=log, stderr=log,
                                     start_new_session=True), out / "records", None)
    wall = time.perf_counter() - t0
    after = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in (out / "records").glob("*.json")}
    doc = json.loads((out / "sweep.json").read_text()) if (out / "sweep.json").is_file() else {}
    return {"argv": argv, "expected_runs": expected, "grid": list(SWEEP_GRID), "seeds": seeds,
            "references": "5 exact references of 2 s (trim cruise, 4 smooth-input responses)",
            "first_part": first, "resumed_part": second, "wall_s_both_parts": wall,
            "records_before_kill": len(before), "records_after_resume": len(after),
            "records_kept_unchanged": sum(after.get(k) == v for k, v in before.items()),
            "runs_in_sweep_json": doc.get("runs"), "none_lost_or_repeated": (
                len(after) == expected and doc.get("runs") == expected
                and all(after.get(k) == v for k, v in before.items())),
            "driver_peak_rss_mb": max(first["driver_peak_rss_mb"], second["driver_peak_rss_mb"]),
            "load_average_after": list(os.getloadavg())}


def main(argv=None) -> int:
    parser = bench_parser(__doc__, "campaign", repeats=3, repeats_help="throughput: repeats per configuration")
    parser.add_argument("--part", choices=("throughput", "sweep"), default="throughput")
    parser.add_argument("--runs", type=int, default=200, help="throughput: runs of the campaign (half per controller)")
    parser.add_argument("--seeds", type=int, default=35, help="sweep: seeds per random cell")
    parser.add_argument("--kill-at", type=float, default=0.4, help="sweep: fraction of runs recorded at the kill")
    parser.add_argument("--sweep-out", default="/tmp/deepleng_bench_sweep/sweep",
                        help="sweep: its output folder (must not exist)")
    args = parser.parse_args(argv)
    path = Path(args.out)
    results = json.loads(path.read_text()) if path.is_file() else {}
    machine = machine_info()
    results["machine"] = machine  # the last invocation's; each part keeps its own below
    if args.part == "throughput":
        results["throughput"] = {**throughput(args.repeats, args.runs // 2), "machine": machine}
        t = results["throughput"]
        print_table([[n, f"{m['runs_per_s']:.2f}", f"{m['runs_s']:.1f}", f"{m['cluster_start_s']:.2f}",
                      f"{m['ship_and_synthesis_s']:.2f}", f"{m['close_s'] + m.get('cluster_close_s', 0):.2f}"]
                     for n, m in t["median"].items()],
                    ["configuration", "runs/s", "runs [s]", "cluster start [s]", "ship+synthesis [s]", "close [s]"])
        print(f"2 workers / 1 worker: {t['ratio_2_over_1_workers']:.2f} (target 1.8); load {t['load_average_before']}"
              f" -> {t['load_average_after']}")
    else:
        out = Path(args.sweep_out)
        if out.exists():
            raise SystemExit(f"{out} exists; remove it or give another --sweep-out")
        results["sweep"] = {**sweep(out, args.seeds, args.kill_at), "machine": machine}
        print(json.dumps({k: v for k, v in results["sweep"].items() if k not in ("argv", "machine")}, indent=1))
    write_results(path, results)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
