"""Shared benchmark helpers: timing with medians of repeats, machine facts, JSON output."""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import time
from importlib import metadata
from pathlib import Path

from deepleng_ctrl.io import atomic_write_text

__all__ = ["time_call", "machine_info", "write_results", "print_table", "timing_parser", "benchmark_point"]


def timing_parser(doc: str, name: str):
    """argparse parser with the options every call-timing benchmark takes
    (``--out bench/results/<name>.json``, ``--repeats``, ``--number``)."""
    import argparse

    parser = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    parser.add_argument("--out", default=f"bench/results/{name}.json")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--number", type=int, default=2000)
    return parser


def benchmark_point(vehicle, seed: int = 0):
    """The seeded state, input and current the call-timing benchmarks evaluate at:
    ``(x (17,), u (3,), current (3,), rng)`` (rotated hull, deflected and moving thruster)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    x = vehicle.make_state(position=rng.normal(size=3), quaternion=rng.normal(size=4), thruster=(0.2, -0.1),
                           linear_velocity=rng.normal(size=3), angular_velocity=0.5 * rng.normal(size=3),
                           thruster_rates=(0.3, -0.2))
    return x, np.array([40.0, 0.5, -0.3]), np.array([0.1, -0.05, 0.0]), rng


def time_call(fn, *, number: int = 1000, repeats: int = 7) -> dict:
    """Per-call time of ``fn()`` in microseconds: median, min and max over ``repeats`` runs
    of ``number`` calls each (one warm-up run first)."""
    fn()
    runs = []
    for _ in range(repeats + 1):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        runs.append((time.perf_counter() - t0) / number * 1e6)
    runs = runs[1:]
    return {"median_us": statistics.median(runs), "min_us": min(runs), "max_us": max(runs),
            "repeats": repeats, "number": number}


def machine_info() -> dict:
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    versions = {}
    for pkg in ("pin", "casadi", "proxsuite", "numpy", "scipy", "osqp"):
        try:
            versions[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            versions[pkg] = None
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                check=False).stdout.strip()
    except OSError:
        commit = ""
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "platform": platform.platform(), "packages": versions, "commit": commit,
            "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())}


def write_results(path, results: dict) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write_text(path, json.dumps(results, indent=2, sort_keys=True) + "\n", overwrite=True)


def print_table(rows, headers) -> None:
    widths = [max(len(str(h)), *(len(str(r[i])) for r in rows)) for i, h in enumerate(headers)]
    print(" | ".join(str(h).ljust(w) for h, w in zip(headers, widths)))
    print("-|-".join("-" * w for w in widths))
    for r in rows:
        print(" | ".join(str(c).ljust(w) for c, w in zip(r, widths)))


def print_load_range(results: dict) -> None:
    """Print the range of the 1-minute load averages recorded per reference
    (``results["references"][name]["load_average_1min"]``), so that a reader can judge the timings."""
    import os

    loads = [v for r in results["references"].values() for v in r["load_average_1min"]]
    if loads:
        print(f"1-minute load average during the run: {min(loads):.2f} .. {max(loads):.2f} ({os.cpu_count()} cores)")
