"""The benchmark scripts' shared helpers (bench/common.py) and the bookkeeping of the
scripts that the review found wrong; fast: nothing here runs a benchmark."""

from __future__ import annotations

import contextlib
import importlib
import json
import math
from types import SimpleNamespace
from unittest import mock

import pytest

from bench import common

# every script that parses --repeats (through bench.common.bench_parser / timing_parser)
SCRIPTS = ("bench_adaptive", "bench_campaign", "bench_closedloop", "bench_dynamics", "bench_estimator", "bench_mpc",
           "bench_nmpc", "bench_pacing", "bench_planner", "bench_symbolic", "bench_viewer")


def _strict(text: str):
    def refuse(c):
        raise ValueError(f"non-standard JSON constant {c}")

    return json.loads(text, parse_constant=refuse)


# ---------------------------------------------------------------------------- write_results
def test_write_results_is_strict_json_and_replaces(tmp_path):
    import numpy as np

    path = tmp_path / "new" / "r.json"  # the folder is created
    out = common.write_results(path, {"nan": float("nan"), "inf": float("inf"), "ninf": -math.inf,
                                      "arr": np.array([1.0, np.nan]), "n": np.int64(3), "t": (1, 2)})
    assert out == path
    assert _strict(path.read_text()) == {"nan": None, "inf": None, "ninf": None, "arr": [1.0, None], "n": 3,
                                         "t": [1, 2]}
    common.write_results(path, {"a": 1})  # a result file is replaced by the next run
    assert _strict(path.read_text()) == {"a": 1}


# ---------------------------------------------------------------------------- parsers
@pytest.mark.parametrize("bad", ["0", "-2", "x", "1.5"])
def test_parsers_refuse_counts_below_one(bad, capsys):
    for argv in (["--repeats", bad], ["--number", bad]):
        with pytest.raises(SystemExit) as exc:
            common.timing_parser("doc", "x").parse_args(argv)
        assert exc.value.code == 2
        assert argv[0] in capsys.readouterr().err
    with pytest.raises(SystemExit):
        common.bench_parser("doc", "x").parse_args(["--repeats", bad])


def test_parsers_defaults_and_values():
    args = common.timing_parser("First paragraph.\n\nMore.", "thing").parse_args([])
    assert (args.out, args.repeats, args.number) == ("bench/results/thing.json", 7, 2000)
    args = common.bench_parser("doc", "thing", repeats=3).parse_args(["--repeats", "1", "--out", "o.json"])
    assert (args.out, args.repeats) == ("o.json", 1)
    assert not hasattr(args, "number")


@pytest.mark.parametrize("name", SCRIPTS)
def test_every_script_refuses_zero_repeats(name, capsys):
    module = importlib.import_module(f"bench.{name}")
    with pytest.raises(SystemExit) as exc:
        module.main(["--repeats", "0"])
    assert exc.value.code == 2
    assert "--repeats: must be >= 1, got 0" in capsys.readouterr().err


# ---------------------------------------------------------------------------- timers
@pytest.mark.parametrize("kw", [{"repeats": 0}, {"number": 0}, {"repeats": -1}, {"number": 1.5}])
def test_time_call_refuses_bad_counts(kw):
    with pytest.raises(ValueError, match="must be an integer >= 1"):
        common.time_call(lambda: None, **kw)


def test_time_call_counts_calls():
    calls = []
    t = common.time_call(lambda: calls.append(1), number=3, repeats=2)
    assert len(calls) == 1 + 3 * (2 + 1)  # warm-up call, warm-up run, the repeats
    assert (t["repeats"], t["number"]) == (2, 3)
    assert t["min_us"] <= t["median_us"] <= t["max_us"]


def test_median_wall():
    calls = []

    def fn():
        calls.append(1)
        return len(calls)

    w = common.median_wall(fn, 3)
    assert (len(calls), w.result) == (3, 3)
    assert 0.0 <= w.min <= w.median <= w.max
    calls.clear()
    assert common.median_wall(fn, 2, warm_up=True).result == 3  # one untimed call first
    with pytest.raises(ValueError, match="repeats"):
        common.median_wall(fn, 0)


# ---------------------------------------------------------------------------- step statistics
def test_step_stats():
    import numpy as np

    s = common.step_stats([0.001, 0.003, None, float("nan"), 0.002, float("inf")], 1e3)
    assert s["n"] == 3
    assert s["median"] == pytest.approx(2.0) and s["max"] == pytest.approx(3.0)
    assert s["p99"] == pytest.approx(float(np.percentile([1.0, 2.0, 3.0], 99)))
    assert common.step_stats([]) == {"median": None, "p99": None, "max": None, "n": 0}
    assert common.step_stats(v for v in (1.0, 2.0))["median"] == 1.5  # a generator is fine


def test_script_step_stats_keep_their_keys_and_units():
    from bench import bench_mpc, bench_nmpc, bench_pacing
    import numpy as np

    times = [0.001, 0.002, 0.004]
    assert bench_mpc._us(times)["median"] == pytest.approx(2000.0)  # us
    assert set(bench_mpc._us(times)) == {"median", "p99", "max", "n"}
    assert bench_nmpc._stats_ms(times)["max"] == pytest.approx(4.0)  # ms
    assert set(bench_nmpc._stats_ms(times)) == {"median", "p99", "max", "n"}
    p = bench_pacing._stats([np.array(times[:2]), np.array(times[2:])])  # ms, over all runs' steps
    assert set(p) == {"median_ms", "p99_ms", "steps"}
    assert (p["median_ms"], p["steps"]) == (pytest.approx(2.0), 3)


# ---------------------------------------------------------------------------- trajectories
def test_load_trajectories(tmp_path, vehicle):
    from deepleng_ctrl.sim import smooth_reference

    assert common.load_trajectories(tmp_path) == {}
    ref = smooth_reference(vehicle, 1.0)
    for name in ("b", "a"):
        ref.save(tmp_path / f"{name}.npz")
    (tmp_path / "notes.txt").write_text("not a trajectory")
    refs = common.load_trajectories(tmp_path)
    assert list(refs) == ["a", "b"]
    assert refs["a"].duration == pytest.approx(ref.duration)


# ---------------------------------------------------------------------------- bench_closedloop
def test_closedloop_speed_row_over_repeats():
    from bench.bench_closedloop import speed_row

    def run(rtf, med, p99, status="ok"):
        return SimpleNamespace(status=status, metrics={"real_time_factor": rtf, "controller_time_median_ms": med,
                                                       "controller_time_p99_ms": p99, "simulated_time": 10.0})

    row = speed_row([run(10.0, 1.0, 5.0), run(30.0, 3.0, 2.0), run(20.0, 2.0, 9.0)])
    assert row == {"repeats": 3, "simulated_s": 10.0, "status": "ok", "real_time_factor_median": 20.0,
                   "controller_time_median_ms": 2.0, "controller_time_p99_ms": 5.0}
    bad = speed_row([run(1.0, 1.0, 1.0), run(1.0, 1.0, 1.0, "diverged"), run(1.0, 1.0, 1.0, "timeout")])
    assert bad["status"] == "diverged"


# ---------------------------------------------------------------------------- bench_campaign
def test_campaign_enumerates_only_built_pairs():
    from bench import bench_campaign
    from deepleng_ctrl.studies import campaign
    from deepleng_ctrl.sim import get_scenario
    from deepleng_ctrl.studies.campaign import Execution

    infos = {("wiggle", "tvlqr"): {}, ("wiggle", "mpc"): {"skipped": "not available (test)"}}
    seen = {}

    def execute_runs(ex, specs, shipped, settings, progress):
        seen["specs"] = specs
        return [None] * len(specs)

    with mock.patch.object(campaign, "open_executor", lambda *a, **k: contextlib.nullcontext(None)), \
            mock.patch.object(campaign, "ship", lambda *a: None), \
            mock.patch.object(campaign, "synthesize", lambda *a: infos), \
            mock.patch.object(campaign, "execute_runs", execute_runs):
        res = bench_campaign._campaign(Execution(serial=True, progress=False), None, {"wiggle": None},
                                       ["tvlqr", "mpc"], [get_scenario("combined")], 2, 0.0)
    assert res["runs"] == 2  # 2 seeds of tvlqr; the skipped mpc is not run (it was: 4)
    assert {s.controller for s in seen["specs"]} == {"tvlqr"}


def test_campaign_keeps_each_parts_machine(tmp_path):
    from bench import bench_campaign

    out = tmp_path / "campaign.json"
    old = {"commit": "old", "date": "then"}
    out.write_text(json.dumps({"machine": old, "sweep": {"runs": 5, "machine": old}}))
    new = {"commit": "new", "date": "now"}
    with mock.patch.object(bench_campaign, "machine_info", lambda: new), \
            mock.patch.object(bench_campaign, "throughput", lambda repeats, seeds: {
                "median": {"serial": {"runs_per_s": 1.0, "runs_s": 1.0, "cluster_start_s": 0.0,
                                      "ship_and_synthesis_s": 0.0, "close_s": 0.0}}, "ratio_2_over_1_workers": 1.9, "load_average_before": [], "load_average_after": []}):
        assert bench_campaign.main(["--out", str(out), "--repeats", "1"]) == 0
    doc = _strict(out.read_text())
    assert doc["sweep"] == {"runs": 5, "machine": old}  # the part not run keeps its own machine
    assert doc["throughput"]["machine"] == new
    assert doc["machine"] == new  # the last invocation's


def test_print_table_prints_the_headers_of_an_empty_table(capsys):
    common.print_table([], ["name", "ms"])
    assert capsys.readouterr().out.splitlines() == ["name | ms", "-----|---"]
