"""Monte-Carlo campaigns on ``dask.distributed``: every core by default, an existing cluster
when given, resumable, loss-free, with bounded driver memory.

A campaign is a list of runs, each named by its :class:`RunSpec` ``(maneuver, controller,
scenario, seed)``.  A run depends on nothing else: the plant, the disturbances and the
controller's model are functions of the spec and of the campaign's :class:`RunSettings`
(every random draw comes from ``SeedSequence(seed)``, see :mod:`deepleng_ctrl.sim.scenarios`,
and a controller is reset before each run), so the records are identical, figure for
figure, serial or on any number of workers and in any completion order.  Only the timing
fields (:data:`TIMING_FIELDS`: wall-clock and controller times) differ, and, for the
adaptive trackers, the compute-time records of their background jobs (``adaptation``:
``sim_wait`` and each job's ``compute_time``); :func:`strip_timing` removes both.  One
exception: an adaptive run whose job overran its latency budget uses that plan from
``t_request + R`` on, ``R`` the job's measured CPU time, so such a run depends on the
machine (counted in ``overruns``; docs/control.md, "Charged latency").

Execution (:class:`Execution`)
------------------------------
* default: a ``distributed.LocalCluster`` with one single-threaded worker *process* per core
  (``n_workers = os.cpu_count(), threads_per_worker = 1, processes = True``), BLAS pinned to
  one thread in the workers (``OPENBLAS/OMP/MKL_NUM_THREADS=1``), scheduler, workers and the
  dashboard bound to 127.0.0.1 (``dashboard_host`` to expose the dashboard elsewhere); the
  dashboard address is printed;
* ``workers=1`` (or ``serial=True``): a plain loop in this process (debuggers, profilers);
* ``scheduler="tcp://host:8786"``: an existing cluster, e.g. started with
  ``dask scheduler`` and ``dask worker tcp://host:8786 --nthreads 1 --nworkers N`` (the
  workers need this package installed).

Shipping.  The nominal vehicle and the references are sent to the cluster once, each as the
result of a task that returns it (so that the scheduler computes it again if the workers that
held it die; scattered data would be lost for good); each worker builds a controller once per
(vehicle, reference, controller, dt, horizon) and keeps it in a process-level cache keyed by
content hashes (:func:`content_hash`), resetting it before every run.  The driver first
has every worker run one *synthesis* task per (maneuver, controller) (filling its cache;
the first worker's answers are the controllers' info and the skipped ones), then streams
the runs: at most ``max_in_flight`` tasks are submitted at a
time and results are consumed with ``distributed.as_completed``, so neither the scheduler
nor the driver holds the whole campaign.  A worker that dies mid-run loses its task to the
scheduler, which reschedules it on another worker (``distributed.scheduler.allowed-failures``);
a task that raises is retried ``retries`` times before the campaign stops with the error;
a task the scheduler cancels (not this driver) is submitted again, up to three times.  The
shipped vehicle and references are tasks' results, which the scheduler computes again when
their holders die (:meth:`_Dask.scatter`).

Files (``out`` given).  The worker returns the run's record and the bytes of the files it
made (its log per ``keep_logs``, its figure, its playback page); the driver writes those
atomically, then the record ``records/<key>.json`` (:func:`record_path`), which marks the
run done.  ``campaign.json`` holds the settings and their fingerprint; a ``resume`` checks
them (:func:`prepare_folder`: a clear error naming every differing setting), keeps the
finished runs and runs only the others, so none is lost or duplicated.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import sys
import tempfile
import time
import uuid
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..io import atomic_write_bytes, atomic_write_json, json_ready
from ..checks import check_integer, check_positive
from ..sim import DEFAULT_STEP, Scenario, simulate

__all__ = [
    "CAMPAIGN_FORMAT",
    "KEEP_LOGS",
    "TIMING_FIELDS",
    "WORKER_ENV",
    "WORKER_WAIT",
    "ClusterUnavailable",
    "check_scheduler",
    "connect_scheduler",
    "wait_for_a_worker",
    "Execution",
    "RunSettings",
    "RunSpec",
    "Shipment",
    "content_hash",
    "enumerate_runs",
    "execute_runs",
    "is_random",
    "load_records",
    "open_executor",
    "prepare_folder",
    "record_path",
    "scenario_seeds",
    "ship",
    "strip_timing",
    "synthesize",
]

CAMPAIGN_FORMAT = "deepleng_ctrl.campaign"
KEEP_LOGS = ("none", "failed", "all")
# metrics that measure the machine, not the run: excluded when runs are compared
TIMING_FIELDS = ("wall_time", "controller_time_median_ms", "controller_time_p99_ms", "estimator_time_median_ms",
                 "estimator_time_p99_ms", "real_time_factor")
WORKER_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
#: [s] how long a campaign waits for the first worker of an existing scheduler
WORKER_WAIT = 60.0


# ---------------------------------------------------------------------------- specs
@dataclass(frozen=True)
class RunSpec:
    """One run of a campaign: ``maneuver`` (reference name), ``controller`` name, the
    :class:`~deepleng_ctrl.sim.Scenario` and the ``seed`` of its random draws."""

    maneuver: str
    controller: str
    scenario: Scenario
    seed: int

    @property
    def key(self) -> str:
        """``<maneuver>__<controller>__<scenario>__s<seed>``: the stem of its record and files."""
        return f"{self.maneuver}__{self.controller}__{self.scenario.name}__s{self.seed}"


@dataclass(frozen=True)
class RunSettings:
    """What every run of a campaign shares.

    dt, horizon, step : control period [s], QP tracker horizon, fine integration step [s].
    settle : simulated time after the reference's end [s].
    goal_tolerance : success radius on the final position error [m].
    first_seed : the first Monte-Carlo seed (seeds ``first_seed .. first_seed + seeds - 1``).
    figures, html : "none", "first" (the first seed) or "all": per-run figure / playback page.
    keep_logs : "none", "failed" (runs that are not a success) or "all": which logs are saved.
    html_only : (controller, scenario) pairs that get playback pages (empty: all of them).
    """

    dt: float = 0.05
    horizon: int = 20
    step: float = DEFAULT_STEP
    settle: float = 0.0
    goal_tolerance: float = 0.5
    first_seed: int = 0
    figures: str = "none"
    html: str = "none"
    keep_logs: str = "all"
    html_only: tuple = ()

    def __post_init__(self):
        for name in ("figures", "html"):
            if getattr(self, name) not in ("none", "first", "all"):
                raise ValueError(f"{name} must be 'none', 'first' or 'all', got {getattr(self, name)!r}")
        if self.keep_logs not in KEEP_LOGS:
            raise ValueError(f"keep_logs must be one of {KEEP_LOGS}, got {self.keep_logs!r}")
        check_integer(self.first_seed, "first_seed", 0)
        check_integer(self.horizon, "horizon", 1, " (QP tracker steps)")
        for name, unit in (("dt", "s"), ("step", "s"), ("goal_tolerance", "m")):
            check_positive(getattr(self, name), name, unit)
        if self.step > self.dt:
            raise ValueError(f"step must not exceed dt (the fine step divides the control period), got step = "
                             f"{self.step} s > dt = {self.dt} s")
        check_positive(self.settle, "settle", "s", allow_zero=True)


@dataclass(frozen=True)
class Execution:
    """Where the runs execute (see the module docstring).

    workers : worker processes of the local cluster (None: ``os.cpu_count()``; 1: serial).
    serial : a plain loop in this process, whatever ``workers`` says.
    scheduler : address of an existing scheduler (then ``workers`` is ignored).
    dashboard_host : interface the local dashboard binds to (default loopback).
    progress : show a progress bar (rich) on stderr.
    retries : re-runs of a task that raised before the campaign stops.
    max_in_flight : tasks submitted at a time (None: 4 per worker + 8).
    """

    workers: int | None = None
    serial: bool = False
    scheduler: str | None = None
    dashboard_host: str = "127.0.0.1"
    progress: bool = True
    retries: int = 2
    max_in_flight: int | None = None

    def __post_init__(self):
        if self.workers is not None:
            check_integer(self.workers, "workers", 1)
        check_integer(self.retries, "retries", 0)
        host = self.dashboard_host
        if not isinstance(host, str) or not host or ":" in host or any(ch.isspace() for ch in host):
            raise ValueError(f"dashboard_host must be a host name or an IPv4 address such as 127.0.0.1 or "
                             f"0.0.0.0 (no port; IPv6 addresses are not supported), got {host!r}")
        if self.max_in_flight is not None:
            check_integer(self.max_in_flight, "max_in_flight", 1)

    @property
    def in_process(self) -> bool:
        return self.scheduler is None and (self.serial or self.workers == 1)


def is_random(sc: Scenario) -> bool:
    """Whether a scenario depends on its seed (:attr:`Scenario.is_random`; a deterministic one
    runs once)."""
    return sc.is_random


def scenario_seeds(sc: Scenario, seeds: int, first_seed: int = 0) -> range:
    """The seeds a scenario runs with: ``first_seed .. first_seed + seeds - 1``, or only
    ``first_seed`` for a deterministic scenario."""
    return range(int(first_seed), int(first_seed) + (int(seeds) if is_random(sc) else 1))


def enumerate_runs(maneuvers, pairs, scenarios, seeds: int, first_seed: int = 0) -> list:
    """Every :class:`RunSpec`, in the canonical order (maneuver, scenario, seed, controller);
    ``pairs`` is the set of (maneuver, controller) that were built."""
    return [RunSpec(man, c, sc, seed) for man, ctrls in maneuvers.items() for sc in scenarios
            for seed in scenario_seeds(sc, seeds, first_seed) for c in ctrls if (man, c) in pairs]


def content_hash(obj) -> str:
    """sha256 (hex, 16 digits) of what a run takes from ``obj``: a Trajectory's arrays and
    metadata; a Vehicle's URDF, hydrodynamic parameters, limits and link inertias (its
    pickle is not used: lazily built caches inside it change it); else the pickle."""
    h = hashlib.sha256()
    if hasattr(obj, "t") and hasattr(obj, "x") and hasattr(obj, "u") and hasattr(obj, "metadata"):
        for arr in (obj.t, obj.x, obj.u):
            h.update(np.ascontiguousarray(arr, dtype=float).tobytes())
        h.update(json.dumps(json_ready(obj.metadata), sort_keys=True).encode())
    elif hasattr(obj, "urdf_text") and hasattr(obj, "hydro"):
        from dataclasses import asdict

        inertias = [[i.mass, *np.asarray(i.lever).tolist(), *np.asarray(i.inertia).ravel().tolist()]
                    for i in obj.model.inertias]
        h.update(json.dumps(json_ready({"urdf": obj.urdf_text, "hydro": asdict(obj.hydro),
                                        "limits": obj.limits.to_dict(), "thruster": obj.thruster_frame,
                                        "inertias": inertias}), sort_keys=True).encode())
    else:
        h.update(pickle.dumps(obj, protocol=4))
    return h.hexdigest()[:16]


def strip_timing(record: dict) -> dict:
    """A run record without its timing fields: :data:`TIMING_FIELDS` of its metrics and, for
    an adaptive tracker, ``adaptation["sim_wait"]`` and each job's ``compute_time``.  What is
    left must agree between two executions of one spec (see the module docstring for the
    one exception, a job that overran)."""
    out = dict(record)
    out["metrics"] = {k: v for k, v in record["metrics"].items() if k not in TIMING_FIELDS}
    if "adaptation" in record:
        adaptation = {k: v for k, v in record["adaptation"].items() if k != "sim_wait"}
        adaptation["jobs"] = [{k: v for k, v in job.items() if k != "compute_time"}
                              for job in record["adaptation"].get("jobs", [])]
        out["adaptation"] = adaptation
    return out


# ---------------------------------------------------------------------------- workers
# per process: (kind, content hashes, ...) -> (object, build seconds); a worker builds each
# controller once and resets it per run
_CACHE: dict = {}


def _cached(key, build):
    if key not in _CACHE:
        t0 = time.perf_counter()
        obj = build()
        _CACHE[key] = (obj, time.perf_counter() - t0)
    return _CACHE[key]


@dataclass(frozen=True)
class Shipment:
    """The data of one maneuver as the workers get it: the nominal vehicle and the reference
    (values in process, futures of the shipping tasks on a cluster) and their content hashes."""

    vehicle: object
    reference: object
    vehicle_hash: str
    reference_hash: str


def _plant_vehicle(vehicle, vh, ref, rh):
    from .compare import _vehicle_for

    return _cached(("plant", vh, rh), lambda: _vehicle_for(vehicle, ref))[0]


def _controller(vehicle, vh, ref, rh, name: str, dt: float, horizon: int):
    """(plant vehicle, controller, synthesis seconds) from the worker's cache."""
    from .compare import build_controller

    veh = _plant_vehicle(vehicle, vh, ref, rh)
    tv, tv_time = None, 0.0
    if name != "open_loop":
        from ..control.tvlqr import TVLQR

        tv, tv_time = _cached(("tvlqr", vh, rh, dt), lambda: TVLQR(veh, ref, dt))
    ctrl, syn = _cached(("controller", vh, rh, name, dt, horizon),
                        lambda: build_controller(name, veh, ref, dt=dt, horizon=horizon, tvlqr=tv))
    return veh, ctrl, syn + (tv_time if name == "tvlqr" else 0.0)


def synthesis_task(vehicle, vh: str, ref, rh: str, name: str, dt: float, horizon: int) -> dict:
    """Build (and cache) one controller; its info ``{class, synthesis_time, terminal...}`` or
    ``{"skipped": reason}`` if it cannot be built."""
    try:
        _, ctrl, syn = _controller(vehicle, vh, ref, rh, name, dt, horizon)
    except ImportError as exc:
        what = "deepleng_ctrl.control.qp_tracker" if name == "mpc" else f"controller {name!r}"
        return {"skipped": f"{what} is not available ({exc})"}
    except (ValueError, RuntimeError, np.linalg.LinAlgError) as exc:
        return {"skipped": f"{type(exc).__name__}: {exc}"}
    info = {"class": type(ctrl).__name__, "synthesis_time": syn}
    if name in ("tvlqr", "tvlqr_i"):
        info["terminal"] = ctrl.terminal
    if name == "tvlqr_i":
        info["terminal_integral"] = ctrl.terminal_i
    return info


def _file_bytes(write, suffix: str) -> bytes:
    """The bytes a writer ``write(path)`` puts in a file (a temporary one named ``*suffix``)."""
    with tempfile.TemporaryDirectory(prefix="deepleng-run-") as tmp:
        path = Path(tmp) / f"file{suffix}"
        write(path)
        return path.read_bytes()


def _wanted(option: str, first: bool) -> bool:
    return option == "all" or (option == "first" and first)


def _run_files(spec: RunSpec, settings: RunSettings, veh, ref, res, record: dict) -> dict:
    """relative path -> bytes of the files of a finished run (and their paths in ``record``)."""
    files, stem = {}, spec.key
    first = spec.seed == settings.first_seed
    keep = settings.keep_logs == "all" or (settings.keep_logs == "failed" and not record["success"])
    if keep:
        record["log"] = f"runs/{stem}.npz"
        files[record["log"]] = _file_bytes(res.log.save, ".npz")
    if _wanted(settings.figures, first):
        try:
            from ..viz.figures import plot_trajectory
        except ImportError:
            plot_trajectory = None
        if plot_trajectory is not None:
            title = (f"{spec.maneuver}: {spec.controller}, scenario {spec.scenario.name}, seed {spec.seed} "
                     f"({res.status}, final error {res.metrics['final_position_error']:.3f} m)")
            record["figure"] = f"figures/{stem}.png"
            files[record["figure"]] = _file_bytes(
                lambda p: plot_trajectory(res.log, p, reference=ref, title=title), ".png")
    if _wanted(settings.html, first) and (not settings.html_only or
                                          (spec.controller, spec.scenario.name) in settings.html_only):
        from ..viz.playback import Playback  # lazily: meshcat

        record["playback"] = f"playback/{stem}.html"
        files[record["playback"]] = Playback(veh, ref, res.log).to_html().encode("utf-8")
    return files


def run_task(spec: RunSpec, settings: RunSettings, vehicle, vh: str, ref, rh: str) -> tuple:
    """Execute one run (in a worker or in process): ``(record, files)``, the run record (see
    :mod:`deepleng_ctrl.studies.compare`) and relative path -> bytes of its files."""
    from .compare import ADAPTIVE_NAMES, _adaptation_record

    veh, ctrl, _ = _controller(vehicle, vh, ref, rh, spec.controller, settings.dt, settings.horizon)
    res = simulate(veh, ctrl, ref, spec.scenario, duration=ref.duration + settings.settle, seed=spec.seed,
                   step=settings.step)
    record = {"maneuver": spec.maneuver, "controller": spec.controller, "scenario": spec.scenario.name,
              "seed": int(spec.seed), "status": res.status, "message": res.message,
              "realization": res.realization, "metrics": res.metrics,
              "success": bool(res.status == "ok" and res.metrics["final_position_error"] <= settings.goal_tolerance),
              "log": None, "figure": None, "playback": None}
    if any("fallback" in d for d in res.info):  # the QP tracker, NMPC and the trackers built on them
        record["fallbacks"] = int(sum(bool(d.get("fallback")) for d in res.info))
    if spec.controller in ADAPTIVE_NAMES:
        record["adaptation"] = _adaptation_record(ctrl.stats)
    if spec.seed == settings.first_seed and settings.figures != "none":  # for the error figures
        record["_series"] = {"t": res.log.t.tolist(), "position_error": res.log.extra["position_error"].tolist()}
    files = _run_files(spec, settings, veh, ref, res, record)
    return json_ready(record), files


# ---------------------------------------------------------------------------- executors
class _InProcess:
    """The serial executor: the same tasks, called one after another in this process."""

    workers = 1
    dashboard = None

    def scatter(self, obj):
        return obj

    def map(self, fn, calls, everywhere: bool = False):
        return [fn(*args) for _, args in calls]

    def stream(self, fn, calls):
        """Yield ``(key, result)`` of each call in turn; a run that raises stops the campaign
        with an error naming it, as :meth:`_Dask.stream` does."""
        for key, args in calls:
            try:
                result = fn(*args)
            except Exception as exc:
                raise RuntimeError(f"run {key} failed: {type(exc).__name__}: {exc}") from exc
            yield key, result


def _shipped(obj):
    """The identity: the task whose result is an object shipped to the workers (:meth:`_Dask.scatter`)."""
    return obj


class _Dask:
    """Tasks on a ``distributed.Client``, streamed with ``as_completed``."""

    def __init__(self, client, retries: int, max_in_flight: int | None, wait: float = WORKER_WAIT):
        self.client, self.retries = client, int(retries)
        self.resubmits = 3  # a run the scheduler cancels (not one that raised) is submitted again
        wait_for_a_worker(client, wait)
        self.workers = max(1, len(client.scheduler_info(n_workers=-1)["workers"]))
        self.max_in_flight = max_in_flight or 4 * self.workers + 8
        self.dashboard = getattr(client, "dashboard_link", None)

    def scatter(self, obj):
        """``obj`` on the cluster, as the result of a task that returns it, not with
        ``client.scatter``: the scheduler's active memory manager drops the replicas of
        broadcast data down to one, and scattered data whose last holder dies is lost for good
        (every run that needs it is cancelled, "lost dependencies": seen when the test's
        worker was killed on a loaded machine), while a task's result is computed again."""
        return self.client.submit(_shipped, obj, key=f"shipped-{uuid.uuid4().hex[:8]}", pure=False)

    def _submit(self, fn, key, args, worker=None):
        """``fn(*args)`` as a task named after ``key``; with ``worker`` pinned to it loosely
        (it runs elsewhere if that worker dies: :meth:`map`)."""
        where = {} if worker is None else {"workers": [worker], "allow_other_workers": True}
        return self.client.submit(fn, *args, key=f"{key}-{uuid.uuid4().hex[:8]}", pure=False, retries=self.retries,
                                  **where)

    def _count_cancel(self, counts: dict, key, exc) -> None:
        """Count a future of ``key`` that the scheduler cancelled; raise once there were more
        than :attr:`resubmits` (the caller submits it again otherwise)."""
        n = counts[key] = counts.get(key, 0) + 1
        if n > self.resubmits:
            raise RuntimeError(f"{key} was cancelled by the scheduler {n} times (last: {exc}); "
                               "the cluster is losing its tasks") from exc

    def _result(self, fut, submit_again, key, counts: dict):
        """``fut``'s result; a cancelled future is submitted again (:meth:`_count_cancel`)."""
        from concurrent.futures import CancelledError

        while True:
            try:
                return fut.result()
            except CancelledError as exc:
                self._count_cancel(counts, key, exc)
                fut = submit_again()

    def map(self, fn, calls, everywhere: bool = False):
        """``fn(*args)`` of each call; with ``everywhere`` on every worker (the results of the
        first worker returned), e.g. to fill every worker's cache before the runs.

        ``everywhere`` pins each copy to its worker *loosely* (``allow_other_workers``): a
        copy whose worker dies runs on another one.  Strictly pinned, it waited for a worker
        of the dead one's address, which never comes back (the nanny restarts it on another
        port), and the campaign hung in this phase (tested).  A copy the scheduler cancels is
        submitted again (the first worker's) or left (the others': they only fill caches, and
        a worker without them builds the controllers on its first runs)."""
        from concurrent.futures import CancelledError

        from distributed import wait

        calls = list(calls)
        workers = sorted(self.client.scheduler_info(n_workers=-1)["workers"]) if everywhere else [None]
        futures = {w: [self._submit(fn, key, args, w) for key, args in calls] for w in workers}
        first, counts = workers[0], {}
        results = [self._result(fut, lambda key=key, args=args: self._submit(fn, key, args, first), key, counts)
                   for fut, (key, args) in zip(futures[first], calls)]
        try:  # the other workers' caches filled; their errors are the first worker's
            wait([fut for w in workers[1:] for fut in futures[w]])
        except CancelledError:  # a copy the scheduler dropped: that worker builds on its first runs
            pass
        return results

    def stream(self, fn, calls):
        """Yield ``(key, result)`` as tasks finish, keeping at most ``max_in_flight`` submitted.

        A future that comes back *cancelled* was not cancelled here (this method cancels
        only on exit): the scheduler dropped it (e.g. "already forgotten", which a run whose
        scattered inputs were lost got before the inputs became tasks' results).  The run has
        not failed, so it is submitted again, at most
        :attr:`resubmits` times per run before the campaign stops with an error naming it.
        """
        from concurrent.futures import CancelledError

        from distributed import as_completed

        pending = iter(calls)
        items, resubmitted, ac = {}, {}, as_completed()

        def submit(item) -> None:
            fut = self._submit(fn, *item)
            items[fut.key] = item
            ac.add(fut)

        def submit_next() -> bool:
            item = next(pending, None)
            if item is not None:
                submit(item)
            return item is not None

        for _ in range(self.max_in_flight):
            if not submit_next():
                break
        try:
            for fut in ac:
                item = items.pop(fut.key)
                key = item[0]
                try:
                    result = fut.result()
                except CancelledError as exc:
                    self._count_cancel(resubmitted, f"run {key}", exc)
                    fut.release()
                    submit(item)
                    continue
                except Exception as exc:
                    raise RuntimeError(f"run {key} failed after {self.retries} retries: "
                                       f"{type(exc).__name__}: {exc}") from exc
                fut.release()
                submit_next()
                yield key, result
        finally:
            for fut in list(ac.futures):
                fut.cancel()


def _local_cluster(execution: Execution):
    from distributed import LocalCluster
    import logging

    n = execution.workers or os.cpu_count() or 1
    return LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                        dashboard_address=f"{execution.dashboard_host}:0", env=dict(WORKER_ENV),
                        silence_logs=logging.ERROR)


class ClusterUnavailable(ConnectionError):
    """An existing dask cluster that cannot run the campaign: no scheduler answers at the
    address, or it has no worker (the command line reports it in one line, exit 2)."""


def connect_scheduler(address: str, timeout: float | None = None):
    """A ``distributed.Client`` of the existing scheduler at ``address``; ``timeout`` [s] to
    connect (None: distributed's ``comm.timeouts.connect``, which the client also keeps as
    its reconnect window, so the campaign's own client uses the default).

    Raises ValueError for an address dask cannot parse and :class:`ClusterUnavailable`,
    naming the address, when no scheduler answers in time (instead of distributed's
    traceback)."""
    from distributed import Client

    try:
        return Client(address) if timeout is None else Client(address, timeout=timeout)
    except ValueError as exc:
        raise ValueError(f"the scheduler address {address!r} is not a dask address ({exc}); "
                         "e.g. tcp://10.0.0.5:8786") from None
    except (FileNotFoundError, PermissionError):  # e.g. a TLS certificate: not the scheduler's silence
        raise
    except OSError as exc:  # distributed's "Timed out trying to connect", refused connections
        within = "" if timeout is None else f" within {timeout:g} s"
        raise ClusterUnavailable(f"no dask scheduler answers at {address}{within} ({exc}); start one there "
                                 "(`dask scheduler`) or run on a local cluster instead") from None


def wait_for_a_worker(client, wait: float = WORKER_WAIT) -> None:
    """Return once the client's scheduler has a worker; :class:`ClusterUnavailable` naming
    the scheduler if none joined within ``wait`` [s]."""
    try:
        client.wait_for_workers(1, timeout=wait)
    except TimeoutError:
        address = client.scheduler.address
        raise ClusterUnavailable(f"the dask scheduler {address} has no worker after {wait:g} s (start some: "
                                 f"dask worker {address} --nthreads 1)") from None


def check_scheduler(address: str, timeout: float = 10.0, worker_wait: float = WORKER_WAIT) -> None:
    """Fail fast (before anything is planned) unless a dask scheduler answers at ``address``
    within ``timeout`` [s] and has a worker within ``worker_wait`` [s] (the campaign's own
    wait; :func:`connect_scheduler`'s and :func:`wait_for_a_worker`'s errors)."""
    client = connect_scheduler(address, timeout)
    try:
        wait_for_a_worker(client, worker_wait)
    finally:
        client.close()


@contextmanager
def open_executor(execution: Execution | None = None, stream=None):
    """The executor of ``execution`` (serial, a local cluster started here and shut down on
    exit, or a client of an existing scheduler); prints where the dashboard is."""
    execution = Execution() if execution is None else execution
    stream = sys.stderr if stream is None else stream
    if execution.in_process:
        yield _InProcess()
        return
    from distributed import Client

    t0 = time.perf_counter()
    cluster = None if execution.scheduler else _local_cluster(execution)
    client = connect_scheduler(execution.scheduler) if cluster is None else Client(cluster)
    try:
        ex = _Dask(client, execution.retries, execution.max_in_flight)
        ex.start_time = time.perf_counter() - t0
        where = execution.scheduler or f"a local cluster of {ex.workers} single-threaded worker processes"
        print(f"deepleng: running on {where} (started in {ex.start_time:.1f} s); dashboard: {ex.dashboard}",
              file=stream)
        yield ex
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def ship(executor, vehicle, references: dict) -> dict:
    """maneuver -> :class:`Shipment`: the vehicle and each reference sent to the workers once."""
    vh = content_hash(vehicle)
    veh = executor.scatter(vehicle)
    return {man: Shipment(veh, executor.scatter(ref), vh, content_hash(ref)) for man, ref in references.items()}


def synthesize(executor, shipped: dict, controllers, settings: RunSettings) -> dict:
    """(maneuver, controller) -> info of :func:`synthesis_task`: every worker builds every
    controller once, before the runs (their cache; a worker that joins later, e.g. one the
    nanny restarted, builds them on its first runs)."""
    calls = [((man, c), (s.vehicle, s.vehicle_hash, s.reference, s.reference_hash, c, settings.dt,
                         settings.horizon)) for man, s in shipped.items() for c in controllers]
    infos = executor.map(synthesis_task, [(f"synthesis-{m}-{c}", args) for (m, c), args in calls], everywhere=True)
    return {pair: info for (pair, _), info in zip(calls, infos)}


# ---------------------------------------------------------------------------- folders
def record_path(out: Path, key: str) -> Path:
    return Path(out) / "records" / f"{key}.json"


def _settings_diff(old: dict, new: dict, prefix: str = "") -> list:
    diffs = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k, "<absent>"), new.get(k, "<absent>")
        if isinstance(a, dict) and isinstance(b, dict):
            diffs += _settings_diff(a, b, f"{prefix}{k}.")
        elif json.dumps(a, sort_keys=True) != json.dumps(b, sort_keys=True):  # 0 and 0.0 differ here too
            diffs.append(f"{prefix}{k} ({json.dumps(a)[:80]} there, {json.dumps(b)[:80]} now)")
    return diffs


def prepare_folder(out: Path, settings: dict, *, resume: bool, overwrite: bool = False) -> dict:
    """Create ``out/records`` and write ``out/campaign.json`` (settings and fingerprint), or
    with ``resume`` check that the stored settings equal ``settings``.

    Raises
    ------
    FileNotFoundError : resume without a ``campaign.json``.
    ValueError : resume with other settings (the message names each difference).
    """
    out = Path(out)
    settings = json_ready(settings)
    fingerprint = hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()
    path = out / "campaign.json"
    if resume:
        if not path.is_file():
            raise FileNotFoundError(f"--resume: {path} not found (nothing to resume in {out})")
        stored = json.loads(path.read_text())
        if stored.get("format") != CAMPAIGN_FORMAT:
            raise ValueError(f"--resume: {path} is not a {CAMPAIGN_FORMAT} file")
        if stored["fingerprint"] != fingerprint:
            diffs = _settings_diff(stored["settings"], settings)
            raise ValueError(f"--resume: the settings differ from those of the campaign in {out}: "
                             + ("; ".join(diffs) or "(fingerprint only)"))
        (out / "records").mkdir(parents=True, exist_ok=True)
        return stored
    (out / "records").mkdir(parents=True, exist_ok=True)
    doc = {"format": CAMPAIGN_FORMAT, "version": 1, "fingerprint": fingerprint, "settings": settings,
           "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    atomic_write_json(path, doc, overwrite=overwrite)
    return doc


def load_records(out: Path, keys, fingerprint: str | None = None) -> dict:
    """key -> record of the finished runs among ``keys`` (``records/<key>.json`` present and,
    if ``fingerprint`` is given, written by a campaign with that settings fingerprint: a
    record left by an earlier campaign of other settings, e.g. before ``--force``, is not
    one of this campaign's)."""
    done = {}
    for key in keys:
        path = record_path(out, key)
        if path.is_file():
            rec = _read_record(path)
            if fingerprint is None or rec.get("_campaign") == fingerprint:
                done[key] = rec
    return done


def _read_record(path: Path) -> dict:
    """A run's record file; one that is not a JSON object is refused, naming the file.  This
    package writes records whole (:func:`~deepleng_ctrl.io.atomic_write_json`), so such a file
    is not one of its records, and it is not replaced silently."""
    try:
        rec = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"--resume: {path} is not a run record ({type(exc).__name__}: {exc}); "
                         "move or delete it, then resume again") from None
    if not isinstance(rec, dict):
        raise ValueError(f"--resume: {path} is not a run record (a JSON {type(rec).__name__}, not an object); "
                         "move or delete it, then resume again")
    return rec


def _store(out: Path, key: str, record: dict, files: dict, overwrite: bool) -> None:
    """Write a run's files, then its record (which marks it done), each atomically."""
    for rel, data in files.items():
        path = out / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(path, data, overwrite=overwrite)
    atomic_write_json(record_path(out, key), record, overwrite=overwrite)


# ---------------------------------------------------------------------------- the runs
class _Bar:
    """A rich progress bar with runs per second and the ETA (nothing if disabled)."""

    def __init__(self, total: int, done: int, enabled: bool):
        self.progress, self.counts, self.success = None, {}, 0
        if not enabled:
            return
        from rich.console import Console
        from rich.progress import (BarColumn, MofNCompleteColumn, Progress, ProgressColumn, TextColumn,
                                   TimeElapsedColumn, TimeRemainingColumn)
        from rich.text import Text

        class RateColumn(ProgressColumn):
            def render(self, task):
                return Text("- runs/s" if not task.speed else f"{task.speed:.2f} runs/s")

        self.progress = Progress(TextColumn("[bold]runs"), BarColumn(bar_width=20), MofNCompleteColumn(), RateColumn(),
                                 TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
                                 TextColumn("{task.description}"), console=Console(stderr=True),
                                 speed_estimate_period=60.0)
        self.progress.start()
        self.task = self.progress.add_task("", total=total, completed=done)

    def advance(self, record: dict) -> None:
        self.counts[record["status"]] = self.counts.get(record["status"], 0) + 1
        self.success += bool(record["success"])
        if self.progress is not None:
            text = f"{self.success} success, " + ", ".join(f"{n} {s}" for s, n in sorted(self.counts.items()))
            self.progress.update(self.task, advance=1, description=text)

    def close(self) -> None:
        if self.progress is not None:
            self.progress.stop()


def execute_runs(executor, specs: list, shipped: dict, settings: RunSettings, *, out: Path | None = None,
                 resume: bool = False, overwrite: bool = False, progress: bool = True, stream=None,
                 fingerprint: str | None = None) -> dict:
    """Run ``specs`` (all, or with ``resume`` those without a record of this campaign, i.e.
    of ``fingerprint``, in ``out``), storing each as it finishes, stamped with
    ``fingerprint`` (``_campaign``); returns key -> record of every spec (finished before or
    now)."""
    stream = sys.stderr if stream is None else stream
    keys = [s.key for s in specs]
    if len(set(keys)) != len(keys):
        raise ValueError("two runs of the campaign have the same key (scenario names must be unique)")
    records = load_records(out, keys, fingerprint) if (resume and out is not None) else {}
    todo = [s for s in specs if s.key not in records]
    if resume:
        print(f"deepleng: resuming: {len(records)} of {len(specs)} runs already done, {len(todo)} to run",
              file=stream)
    calls = ((s.key, (s, settings, shipped[s.maneuver].vehicle, shipped[s.maneuver].vehicle_hash,
                      shipped[s.maneuver].reference, shipped[s.maneuver].reference_hash)) for s in todo)
    bar = _Bar(len(specs), len(records), progress)
    try:
        for key, (record, files) in executor.stream(run_task, calls):
            if fingerprint is not None:
                record["_campaign"] = fingerprint
            if out is not None:
                _store(Path(out), key, record, files, overwrite or resume)
            records[key] = record
            bar.advance(record)
    finally:
        bar.close()
    return records
