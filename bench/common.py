"""Shared benchmark helpers: argument parsing, timing with medians of repeats, step
statistics, machine facts, JSON output."""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import subprocess
import time
from importlib import metadata
from pathlib import Path
from typing import Any, NamedTuple

from deepleng_ctrl.io import atomic_write_json

__all__ = ["time_call", "median_wall", "WallTiming", "step_stats", "load_trajectories", "machine_info",
           "write_results", "print_table", "print_load_range", "positive_int", "bench_parser", "timing_parser",
           "benchmark_point"]


def positive_int(text: str) -> int:
    """argparse ``type=`` for a count that must be at least 1 (``--repeats``, ``--number``):
    the int, or ``ArgumentTypeError`` (argparse turns it into a usage error naming the option)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def bench_parser(doc: str, name: str, repeats: int = 7, repeats_help: str = "repeats of each measurement"
                 ) -> argparse.ArgumentParser:
    """argparse parser with the options every benchmark takes: ``--out`` (default
    ``bench/results/<name>.json``) and ``--repeats`` (default ``repeats``, refused below 1;
    ``repeats_help`` says what is repeated).  The description is the first paragraph of
    ``doc``; a script adds its own options."""
    parser = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    parser.add_argument("--out", default=f"bench/results/{name}.json", help="where the JSON results are written")
    parser.add_argument("--repeats", type=positive_int, default=repeats, metavar="N",
                        help=f"{repeats_help}, >= 1 (default {repeats})")
    return parser


def timing_parser(doc: str, name: str, repeats: int = 7, number: int = 2000) -> argparse.ArgumentParser:
    """:func:`bench_parser` plus ``--number`` (calls per repeat, refused below 1): the options
    of every call-timing benchmark (:func:`time_call`)."""
    parser = bench_parser(doc, name, repeats)
    parser.add_argument("--number", type=positive_int, default=number, metavar="N",
                        help=f"calls per repeat, >= 1 (default {number})")
    return parser


def _check_count(what: str, value) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{what} must be an integer >= 1, got {value!r}")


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
    of ``number`` calls each (one warm-up run first).  ValueError unless both are integers >= 1."""
    _check_count("number", number)
    _check_count("repeats", repeats)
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


class WallTiming(NamedTuple):
    """What :func:`median_wall` measured: wall-clock seconds of one call of ``fn`` (median,
    min, max over the repeats) and the value ``fn`` returned in the last repeat."""
    median: float
    min: float
    max: float
    result: Any


def median_wall(fn, repeats: int, *, warm_up: bool = False) -> WallTiming:
    """Wall-clock time (``perf_counter``) of ``repeats`` calls of ``fn()``, one call per
    repeat, after one untimed call if ``warm_up``.  ValueError unless ``repeats`` is an
    integer >= 1."""
    _check_count("repeats", repeats)
    if warm_up:
        fn()
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return WallTiming(statistics.median(times), min(times), max(times), out)


def step_stats(values, scale: float = 1.0) -> dict:
    """``{"median", "p99", "max", "n"}`` of the per-step ``values`` times ``scale`` (e.g. 1e3
    for seconds -> ms; numpy's default linear-interpolation percentile).  None and
    non-finite values are dropped (``n`` counts the rest); with none left the three
    statistics are None."""
    import numpy as np

    a = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=float) * scale
    if a.size == 0:
        return {"median": None, "p99": None, "max": None, "n": 0}
    return {"median": float(np.median(a)), "p99": float(np.percentile(a, 99)), "max": float(a.max()),
            "n": int(a.size)}


def load_trajectories(folder) -> dict:
    """name -> :class:`~deepleng_ctrl.trajectory.Trajectory` of every ``*.npz`` in ``folder``
    (the name is the file's stem), in sorted file-name order: a ``--trajectories DIR``."""
    from deepleng_ctrl.trajectory import Trajectory

    return {path.stem: Trajectory.load(path) for path in sorted(Path(folder).glob("*.npz"))}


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
    """Write ``results`` to ``path`` as strict JSON (indented, keys sorted), atomically, and
    return the path; the parent folder is created if missing.  The file is replaced if it
    exists: a result file is meant to be replaced by the benchmark's next run.  Values pass
    through :func:`deepleng_ctrl.io.json_ready`: NaN and +-infinity are written as ``null``,
    numpy arrays and scalars as plain JSON, tuples as lists, dict keys as strings."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write_json(path, results, overwrite=True)


def print_table(rows, headers) -> None:
    widths = [max([len(str(h))] + [len(str(r[i])) for r in rows]) for i, h in enumerate(headers)]
    print(" | ".join(str(h).ljust(w) for h, w in zip(headers, widths)))
    print("-|-".join("-" * w for w in widths))
    for r in rows:
        print(" | ".join(str(c).ljust(w) for c, w in zip(r, widths)))


def print_load_range(results: dict) -> None:
    """Print the range of the 1-minute load averages recorded per reference
    (``results["references"][name]["load_average_1min"]``), so that a reader can judge the timings."""
    loads = [v for r in results["references"].values() for v in r["load_average_1min"]]
    if loads:
        print(f"1-minute load average during the run: {min(loads):.2f} .. {max(loads):.2f} ({os.cpu_count()} cores)")
