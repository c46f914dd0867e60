"""Campaigns on dask.distributed: the same records serial or on 1 or 2 workers in any order,
resume after the driver is SIGKILLed, a killed worker's task retried elsewhere, settings
checked on resume.

Records are compared exactly, field by field, except the timing fields
(:data:`deepleng_ctrl.studies.campaign.TIMING_FIELDS`: wall-clock and controller times),
which measure the machine and are removed by ``strip_timing``.  Every cluster here binds to
127.0.0.1 and is shut down by its fixture or context.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from deepleng_ctrl.cli.compare import main as compare_main
from deepleng_ctrl.sim import Scenario, get_scenario, smooth_reference, trim_reference
from deepleng_ctrl.studies.campaign import (TIMING_FIELDS, WORKER_ENV, Execution, RunSettings, check_scheduler,
                                            connect_scheduler, content_hash, enumerate_runs, execute_runs,
                                            open_executor, prepare_folder, ship, strip_timing, synthesize)
from deepleng_ctrl.studies.compare import run_comparison

CONTROLLERS = ["open_loop", "tvlqr", "mpc"]  # mpc: bit for bit since the active-set polish
NOISY = Scenario("noisy", initial_offset_std=(0.1, 0.1, 0.1) + (0.0,) * 13, mismatch=0.2)
SCENARIOS = [NOISY, "combined"]
SEEDS = 3


@pytest.fixture(scope="module")
def refs(vehicle):
    return {"wig": smooth_reference(vehicle, 1.5), "trim": trim_reference(vehicle, duration=1.5)}


@pytest.fixture(scope="module")
def traj_dir(refs, tmp_path_factory):
    folder = tmp_path_factory.mktemp("refs")
    for name, ref in refs.items():
        ref.save(folder / f"{name}.npz")
    return folder


@pytest.fixture(scope="module")
def cluster():
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address="127.0.0.1:0", env=dict(WORKER_ENV)) as lc:
        yield lc


@pytest.fixture(scope="module")
def serial(vehicle, refs):
    """The reference answer: every run in this process, one after another."""
    res = run_comparison(vehicle, refs, CONTROLLERS, SCENARIOS, seeds=SEEDS, progress=False)
    return {_key(r): strip_timing(r) for r in res["runs"]}


def _key(r) -> str:
    return f"{r['maneuver']}__{r['controller']}__{r['scenario']}__s{r['seed']}"


def _same_as(serial: dict, runs, ignore=()) -> None:
    got = {_key(r): strip_timing(r) for r in runs}
    assert sorted(got) == sorted(serial)
    paths = ("log", "figure", "playback", "_series", *ignore)  # file paths: only where files are written
    for key, rec in got.items():
        have = {k: v for k, v in rec.items() if k not in paths}
        want = {k: v for k, v in serial[key].items() if k not in paths}
        assert have == want, f"{key} differs"


def test_timing_fields_are_the_only_ones_removed(serial):
    rec = next(iter(serial.values()))
    assert not set(TIMING_FIELDS) & set(rec["metrics"])
    assert {"final_position_error", "rms_position_error", "thrust_energy", "saturated_fraction"} <= set(rec["metrics"])


def test_strip_timing_removes_the_adaptive_jobs_compute_times_and_keeps_the_rest():
    job = {"t_request": 1.0, "t_usable": 2.0, "compute_time": 0.31, "overrun": False, "error": None}
    rec = {"metrics": {"final_position_error": 0.1, "wall_time": 3.0},
           "adaptation": {"sim_wait": 0.2, "overruns": 0, "jobs": [job]}}
    out = strip_timing(rec)
    assert out["metrics"] == {"final_position_error": 0.1}
    assert out["adaptation"] == {"overruns": 0, "jobs": [{k: v for k, v in job.items() if k != "compute_time"}]}
    assert rec["adaptation"]["sim_wait"] == 0.2 and "compute_time" in rec["adaptation"]["jobs"][0]  # not mutated


def test_same_records_on_two_local_workers_with_keep_logs_failed(vehicle, refs, serial, tmp_path):
    out = tmp_path / "two"
    out.mkdir()
    lines = []

    class Stream:
        def write(self, text):
            lines.append(text)

        def flush(self):
            pass

    import contextlib

    with contextlib.redirect_stderr(Stream()):
        res = run_comparison(vehicle, refs, CONTROLLERS, SCENARIOS, seeds=SEEDS, out=out, figures="none",
                             keep_logs="failed", goal_tolerance=0.12,
                             execution=Execution(workers=2, progress=False))
    printed = "".join(lines)
    assert "2 single-threaded worker processes" in printed and "dashboard: http://127.0.0.1:" in printed
    _same_as(serial, res["runs"], ignore=("success",))  # another goal tolerance
    assert all(r["success"] == (r["metrics"]["final_position_error"] <= 0.12) for r in res["runs"])
    failed = [r for r in res["runs"] if not r["success"]]
    assert 0 < len(failed) < len(res["runs"]), "the tolerance should make some runs fail"
    for r in res["runs"]:
        assert (r["log"] is not None) == (not r["success"])
        assert (out / "records" / f"{_key(r)}.json").is_file()
    assert sorted(p.stem for p in (out / "runs").iterdir()) == sorted(_key(r) for r in failed)


def test_same_records_on_one_worker_of_an_existing_cluster_and_in_reverse_order(vehicle, refs, serial):
    from distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address="127.0.0.1:0", env=dict(WORKER_ENV)) as lc:
        res = run_comparison(vehicle, refs, CONTROLLERS, SCENARIOS, seeds=SEEDS,
                             execution=Execution(scheduler=lc.scheduler_address, progress=False))
    _same_as(serial, res["runs"])
    # in process, the runs in the opposite order (the controllers' state is reset per run)
    settings = RunSettings()
    with open_executor(Execution(serial=True)) as ex:
        shipped = ship(ex, vehicle, refs)
        synthesize(ex, shipped, CONTROLLERS, settings)
        specs = enumerate_runs({m: CONTROLLERS for m in refs}, {(m, c) for m in refs for c in CONTROLLERS},
                               [NOISY, get_scenario("combined")], SEEDS)
        records = execute_runs(ex, specs[::-1], shipped, settings, progress=False)
    _same_as(serial, records.values())


_CLI = "import sys; from deepleng_ctrl.cli import main; sys.exit(main(sys.argv[1:]))"


def _records(out):
    return {p.stem: p.read_bytes() for p in (out / "records").glob("*.json")}


def _compare_argv(traj_dir, out, *extra):
    return ["--maneuvers", "wig,trim", "--trajectories", str(traj_dir), "--controllers", ",".join(CONTROLLERS),
            "--scenarios", "combined", "--seeds", "6", "--figures", "none", "--out", str(out), "--quiet", *extra]


def test_driver_killed_then_resumed_runs_each_run_once(cluster, traj_dir, tmp_path, capsys):
    out = tmp_path / "killed"
    argv = _compare_argv(traj_dir, out)
    total = len(CONTROLLERS) * 2 * 6  # controllers x maneuvers x seeds
    proc = subprocess.Popen([sys.executable, "-c", _CLI, "compare", *argv, "--workers", "2"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if (out / "records").is_dir() and len(list((out / "records").glob("*.json"))) >= 4:
                break
            time.sleep(0.02)
        assert proc.poll() is None, f"the campaign ended before it could be killed: {proc.stderr.read()[-2000:]}"
        os.killpg(proc.pid, signal.SIGKILL)  # the driver and its local cluster's processes
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.stderr.close()
    before = _records(out)
    assert 4 <= len(before) < total, len(before)
    assert not (out / "results.json").exists()
    # a resume with other settings is refused, naming them, and changes nothing
    other = list(argv)
    other[other.index("--seeds") + 1] = "5"
    assert compare_main(other + ["--dt", "0.04", "--resume", "--scheduler", cluster.scheduler_address]) == 2
    err = capsys.readouterr().err
    assert "seeds (6 there, 5 now)" in err and "run_settings.dt (0.05 there, 0.04 now)" in err, err
    assert _records(out) == before
    # the resume: the finished runs kept byte for byte, the others run once
    assert compare_main(argv + ["--resume", "--scheduler", cluster.scheduler_address]) == 0
    assert f"{len(before)} of {total} runs already done, {total - len(before)} to run" in capsys.readouterr().err
    after = _records(out)
    assert len(after) == total and all(after[k] == v for k, v in before.items())
    res = json.loads((out / "results.json").read_text())
    keys = [_key(r) for r in res["runs"]]
    assert len(keys) == total == len(set(keys)) and set(keys) == set(after)
    assert all((out / r["log"]).is_file() for r in res["runs"])


def test_worker_killed_mid_run_its_task_runs_elsewhere(vehicle, refs, serial, cluster, tmp_path):
    from distributed import Client

    with Client(cluster.scheduler_address) as client:
        pids = client.run(os.getpid)
    out = tmp_path / "workerkill"
    out.mkdir()
    killed = []

    def kill_one_worker():
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if len(list((out / "records").glob("*.json"))) >= 3:
                pid = sorted(pids.values())[0]
                os.kill(pid, signal.SIGKILL)  # a worker process of this test's cluster, busy with a run
                killed.append(pid)
                return
            time.sleep(0.01)

    thread = threading.Thread(target=kill_one_worker)
    thread.start()
    res = run_comparison(vehicle, refs, CONTROLLERS, SCENARIOS, seeds=SEEDS, out=out, figures="none",
                         execution=Execution(scheduler=cluster.scheduler_address, progress=False))
    thread.join()
    assert killed, "no worker was killed"
    _same_as(serial, res["runs"])
    assert len(list((out / "records").glob("*.json"))) == len(serial)
    with Client(cluster.scheduler_address) as client:
        client.wait_for_workers(2, timeout=60)
        assert killed[0] not in client.run(os.getpid).values()  # the nanny started a new worker


def test_a_scheduler_that_does_not_answer_fails_before_anything_is_planned_or_written(traj_dir, tmp_path, capsys):
    import socket

    with socket.socket() as s:  # a loopback port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(ConnectionError, match=f"no dask scheduler answers at tcp://127.0.0.1:{port} within 1 s"):
        connect_scheduler(f"tcp://127.0.0.1:{port}", timeout=1.0)
    out = tmp_path / "out"
    argv = ["--maneuvers", "wig", "--trajectories", str(traj_dir), "--controllers", "tvlqr",
            "--scenarios", "nominal", "--figures", "none", "--quiet", "--out", str(out)]
    assert compare_main(argv + ["--scheduler", "tcp://127.0.0.1:abc"]) == 2
    assert "the scheduler address 'tcp://127.0.0.1:abc' is not a dask address" in capsys.readouterr().err
    assert not out.exists()
    assert compare_main(argv + ["--scheduler", f"tcp://127.0.0.1:{port}"]) == 2  # the command's 10 s wait
    err = capsys.readouterr().err
    assert f"no dask scheduler answers at tcp://127.0.0.1:{port}" in err and "Traceback" not in err
    assert not out.exists()


def test_a_scheduler_without_workers_is_refused_by_name():
    from distributed import LocalCluster

    with LocalCluster(n_workers=0, host="127.0.0.1", dashboard_address=None) as lc:
        with pytest.raises(ConnectionError, match=f"the dask scheduler {lc.scheduler_address} has no worker after 1 s"):
            check_scheduler(lc.scheduler_address, timeout=1.0, worker_wait=1.0)


def test_only_the_clusters_connection_errors_become_one_line():
    """A connection that breaks for another reason is a failure, not a bad input: its
    traceback is kept."""
    from deepleng_ctrl.cli.common import run_command
    from deepleng_ctrl.studies.campaign import ClusterUnavailable

    def fails(exc):
        def run(args):
            raise exc
        return run

    assert run_command(fails(ClusterUnavailable("no dask scheduler answers")), None, "t") == 2
    with pytest.raises(ConnectionResetError):
        run_command(fails(ConnectionResetError("peer reset")), None, "t")


def test_prepare_folder_names_the_differences(tmp_path, vehicle, refs):
    base = {"kind": "compare", "seeds": 3, "run_settings": {"dt": 0.05, "keep_logs": "all"},
            "references": {m: content_hash(r) for m, r in refs.items()}, "vehicle": content_hash(vehicle)}
    prepare_folder(tmp_path, base, resume=False)
    assert prepare_folder(tmp_path, dict(base), resume=True)["settings"]["seeds"] == 3
    other = dict(base, seeds=4, run_settings={"dt": 0.05, "keep_logs": "none"})
    with pytest.raises(ValueError, match=r"run_settings.keep_logs \("):
        prepare_folder(tmp_path, other, resume=True)
    with pytest.raises(FileNotFoundError, match="nothing to resume"):
        prepare_folder(tmp_path / "empty", base, resume=True)
    # the vehicle's content hash is the same in another process
    code = ("from deepleng_ctrl import load_vehicle; from deepleng_ctrl.studies.campaign import content_hash; "
            "print(content_hash(load_vehicle()))")
    assert subprocess.check_output([sys.executable, "-c", code], text=True).strip() == content_hash(vehicle)


def test_resume_ignores_records_of_an_earlier_campaign_in_the_folder(vehicle, refs, tmp_path, capsys):
    from deepleng_ctrl.studies.compare import campaign_settings

    out = tmp_path / "forced"
    out.mkdir()
    one = {"wig": refs["wig"]}
    run_comparison(vehicle, one, ["open_loop"], [NOISY], seeds=2, out=out, figures="none", progress=False)
    # --force with another control period, interrupted before any run finished ...
    settings = RunSettings(dt=0.1, figures="none")
    prepare_folder(out, campaign_settings("compare", vehicle, one, ["open_loop"], [NOISY], 2, settings),
                   resume=False, overwrite=True)
    capsys.readouterr()
    # ... then resumed: the first campaign's records are not this one's
    res = run_comparison(vehicle, one, ["open_loop"], [NOISY], seeds=2, dt=0.1, out=out, figures="none",
                         progress=False, resume=True)
    assert "0 of 2 runs already done, 2 to run" in capsys.readouterr().err
    assert all(len(json.loads((out / "records" / f"{_key(r)}.json").read_text())["_campaign"]) == 64
               for r in res["runs"])
    assert all(r["metrics"]["simulated_time"] == pytest.approx(1.5) for r in res["runs"])


def test_resume_with_another_reference_is_refused_before_anything_is_written(vehicle, refs, tmp_path):
    """A resume given a reference other than the campaign's saved one fails and leaves the
    saved trajectory as it was (so the campaign can still be resumed with it)."""
    import hashlib

    out = tmp_path / "camp"
    out.mkdir()
    run_comparison(vehicle, {"wig": refs["wig"]}, ["open_loop"], [NOISY], seeds=1, out=out, figures="none",
                   progress=False)
    saved = out / "trajectories" / "wig.npz"
    before = hashlib.sha256(saved.read_bytes()).hexdigest()
    other = trim_reference(vehicle, duration=1.5)
    with pytest.raises(ValueError, match="reference 'wig' differs"):
        run_comparison(vehicle, {"wig": other}, ["open_loop"], [NOISY], seeds=1, out=out, figures="none",
                       progress=False, resume=True)
    assert hashlib.sha256(saved.read_bytes()).hexdigest() == before
    res = run_comparison(vehicle, {"wig": refs["wig"]}, ["open_loop"], [NOISY], seeds=1, out=out, figures="none",
                         progress=False, resume=True)  # still resumable with its own reference
    assert len(res["runs"]) == 1


def _slow_square(x):
    time.sleep(0.2)
    return x * x


def test_a_run_the_scheduler_cancels_is_submitted_again(cluster):
    """A future cancelled behind the campaign's back (the scheduler's "already forgotten" after
    a worker is killed) is resubmitted, not reported as a failed run, in the runs' stream and
    in the synthesis phase; one that is cancelled every time stops the campaign with an error
    naming it."""
    from distributed import Client

    from deepleng_ctrl.studies.campaign import _Dask

    class CancelsFirst(_Dask):
        def __init__(self, client, victims, times):
            super().__init__(client, retries=0, max_in_flight=3)
            self.victims, self.times, self.cancelled = victims, times, []

        def _submit(self, fn, key, args, worker=None):
            fut = super()._submit(fn, key, args, worker)
            if key in self.victims and self.cancelled.count(key) < self.times:
                self.cancelled.append(key)
                fut.cancel(reason="already forgotten")
            return fut

    calls = [(f"r{i}", (i,)) for i in range(6)]
    with Client(cluster.scheduler_address) as client:
        ex = CancelsFirst(client, {"r1", "r4"}, times=1)
        got = dict(ex.stream(_slow_square, calls))
        assert got == {f"r{i}": i * i for i in range(6)}
        assert sorted(ex.cancelled) == ["r1", "r4"]
        ex = CancelsFirst(client, {"r2"}, times=99)
        with pytest.raises(RuntimeError, match=r"run r2 was cancelled by the scheduler 4 times"):
            dict(ex.stream(_slow_square, calls))
        assert ex.cancelled.count("r2") == 4
        # the synthesis phase's map, on every worker and not: the same
        for everywhere in (True, False):
            ex = CancelsFirst(client, {"r0", "r5"}, times=2)
            assert ex.map(_slow_square, calls, everywhere=everywhere) == [i * i for i in range(6)]
            assert ex.cancelled.count("r0") == 2
        ex = CancelsFirst(client, {"r3"}, times=99)
        with pytest.raises(RuntimeError, match=r"r3 was cancelled by the scheduler 4 times"):
            ex.map(_slow_square, calls)


def _slow_pid(_):
    time.sleep(2.0)
    return os.getpid()


def test_a_worker_killed_while_every_worker_builds_its_controllers_does_not_hang(cluster):
    """``map(everywhere=True)`` (the synthesis phase) finishes when a worker dies in it: the
    dead worker's copies run elsewhere (strictly pinned they waited for ever)."""
    from distributed import Client

    from deepleng_ctrl.studies.campaign import _Dask

    with Client(cluster.scheduler_address) as client:
        client.wait_for_workers(2, timeout=60)
        ex = _Dask(client, retries=0, max_in_flight=None)
        victim = sorted(client.run(os.getpid).values())[0]
        killer = threading.Timer(0.7, os.kill, (victim, signal.SIGKILL))
        killer.start()
        done = {}
        runner = threading.Thread(target=lambda: done.update(r=ex.map(_slow_pid, [("a", (1,)), ("b", (2,))],
                                                                           everywhere=True)), daemon=True)
        runner.start()
        runner.join(90)
        killer.join()
        assert "r" in done, "map(everywhere=True) hung after a worker was killed"
        assert len(done["r"]) == 2 and victim not in done["r"]  # killed before any copy there ended
        client.wait_for_workers(2, timeout=60)  # the nanny's new worker, for the next tests


def _nbytes(obj):
    return len(obj)


def test_a_shipped_object_survives_the_death_of_every_worker_that_held_it(cluster):
    """What the driver ships (the vehicle, the references) is a task's result, so the
    scheduler computes it again when every worker holding it dies; scattered data was lost
    for good then, and every run that needed it was cancelled ("lost dependencies")."""
    from distributed import Client, wait

    from deepleng_ctrl.studies.campaign import _Dask

    with Client(cluster.scheduler_address) as client:
        client.wait_for_workers(2, timeout=60)
        ex = _Dask(client, retries=0, max_in_flight=None)
        shipped = ex.scatter(b"x" * 1000)
        wait([shipped])
        pids = client.run(os.getpid)
        holders = client.who_has([shipped])[shipped.key]
        assert holders
        for address in holders:
            os.kill(pids[address], signal.SIGKILL)
        assert client.submit(_nbytes, shipped, pure=False).result(timeout=120) == 1000
        client.wait_for_workers(2, timeout=60)  # the nannies' new workers, for the next tests


@pytest.mark.parametrize("field, value", [("mismatch", 0.3), ("current_speed", 0.1), ("buoyancy_surplus", 0.005),
                                          ("com_shift_max", 0.003), ("estimate_error_std", (0.1,) * 16),
                                          ("initial_offset_std", (0.1,) * 16)])
def test_a_scenario_that_draws_anything_runs_every_seed(field, value):
    """Every field that ``Scenario.realize`` draws from makes the scenario random (N seeds),
    and the draws then differ between seeds: one drawn field alone is enough."""
    from dataclasses import replace

    from deepleng_ctrl.studies.campaign import is_random, scenario_seeds

    quiet = Scenario("quiet")
    assert not is_random(quiet) and scenario_seeds(quiet, 5, 10) == range(10, 11)
    sc = replace(quiet, **{field: value})
    assert is_random(sc) and scenario_seeds(sc, 5, 10) == range(10, 15)
    assert json.dumps(sc.realize(0), sort_keys=True) != json.dumps(sc.realize(1), sort_keys=True)
    assert is_random(replace(quiet, sensors="navigation"))  # the sensors' noise is seeded


def _fails_on_three(x):
    if x == 3:
        raise ValueError("three is bad")
    return x


def test_a_serial_run_that_raises_is_named_as_on_a_cluster():
    with open_executor(Execution(serial=True)) as ex:
        got = ex.stream(_fails_on_three, [(f"r{i}", (i,)) for i in range(5)])
        assert [next(got), next(got), next(got)] == [("r0", 0), ("r1", 1), ("r2", 2)]
        with pytest.raises(RuntimeError, match=r"run r3 failed: ValueError: three is bad"):
            next(got)


@pytest.mark.parametrize("text, what", [('{"_campaign": "ab', "JSONDecodeError"), ("", "JSONDecodeError"),
                                        ("[1, 2]", "a JSON list"), (b"\xff\xfe{", "UnicodeDecodeError")])
def test_resume_refuses_a_record_file_that_is_not_a_record_by_name(tmp_path, text, what):
    from deepleng_ctrl.studies.campaign import load_records, record_path

    path = record_path(tmp_path, "m__c__s__s0")
    path.parent.mkdir(parents=True)
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(ValueError, match=rf"{path.name} is not a run record \({what}"):
        load_records(tmp_path, ["m__c__s__s0"], fingerprint="f" * 64)
    assert path.read_bytes() == (text if isinstance(text, bytes) else text.encode())  # left as it was


@pytest.mark.parametrize("host", ["::1", "[::1]", "", "127.0.0.1:8787", "local host", None])
def test_a_dashboard_host_the_cluster_cannot_bind_is_refused_by_name(host):
    with pytest.raises(ValueError, match="dashboard_host must be a host name or an IPv4 address"):
        Execution(dashboard_host=host)
