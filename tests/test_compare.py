"""Controller comparison app: a Monte-Carlo smoke run, the results schema, no silent overwrite."""

import json

import numpy as np
import pytest

from deepleng_ctrl import load_vehicle
from deepleng_ctrl.cli import main as cli_main
from deepleng_ctrl.compare import format_table, main, run_comparison, summarize
from deepleng_ctrl.sim import Scenario, smooth_reference


@pytest.fixture(scope="module")
def traj_dir(tmp_path_factory):
    v = load_vehicle()
    folder = tmp_path_factory.mktemp("refs")
    smooth_reference(v, 3.0).save(folder / "wiggle.npz")
    return folder


def test_compare_smoke_writes_results_and_refuses_overwrite(traj_dir, tmp_path, capsys):
    out = tmp_path / "cmp"
    argv = ["--maneuvers", "wiggle", "--trajectories", str(traj_dir), "--controllers", "open_loop,tvlqr",
            "--scenarios", "nominal,noise", "--seeds", "2", "--html", "first", "--out", str(out), "--quiet"]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "wiggle" in printed and "tvlqr" in printed and "results.json" in printed
    res = json.loads((out / "results.json").read_text())
    assert res["format"] == "deepleng_ctrl.compare" and res["version"] == 1
    for key in ("settings", "vehicle", "references", "controllers", "skipped", "runs", "summary"):
        assert key in res
    # nominal is deterministic (1 run per controller), noise random (2 seeds each)
    assert len(res["runs"]) == 2 * 1 + 2 * 2
    by = {(r["controller"], r["scenario"], r["seed"]): r for r in res["runs"]}
    nominal = by[("tvlqr", "nominal", 0)]
    assert nominal["status"] == "ok" and nominal["success"]
    assert nominal["metrics"]["final_position_error"] < 0.01
    assert by[("tvlqr", "noise", 0)]["realization"] != by[("tvlqr", "noise", 1)]["realization"]
    for r in res["runs"]:
        assert (out / r["log"]).is_file()
    assert (out / by[("tvlqr", "noise", 0)]["figure"]).is_file()
    assert by[("tvlqr", "noise", 1)]["figure"] is None  # figures for seed 0 only by default
    page = out / by[("tvlqr", "noise", 0)]["playback"]  # --html first: a playback page for seed 0
    assert page.is_file() and page.read_text().lstrip().lower().startswith("<!doctype html")
    assert by[("tvlqr", "noise", 1)]["playback"] is None
    assert (out / "figures" / "errors__wiggle__noise.png").is_file()
    assert (out / "trajectories" / "wiggle.npz").is_file() and (out / "table.txt").is_file()
    summ = {(s["controller"], s["scenario"]): s for s in res["summary"]}
    assert summ[("tvlqr", "noise")]["runs"] == 2 and summ[("tvlqr", "nominal")]["success_rate"] == 1.0
    assert res["controllers"]["wiggle"]["tvlqr"]["terminal"]["status"] in ("stabilizing", "discounted")
    # the folder is not overwritten silently: the CLI refuses with exit 2 ...
    before = (out / "results.json").read_bytes()
    assert cli_main(["compare"] + argv) == 2
    assert "not empty" in capsys.readouterr().err
    assert (out / "results.json").read_bytes() == before
    # ... unless --force
    assert main(argv[:-1] + ["--figures", "none", "--force", "--quiet"]) == 0
    assert json.loads((out / "results.json").read_text())["created"]


def test_compare_bad_arguments(traj_dir, tmp_path):
    base = ["--trajectories", str(traj_dir), "--out", str(tmp_path / "o"), "--quiet"]
    assert main(["--maneuvers", "wiggle", "--controllers", "pid"] + base) == 2
    assert main(["--maneuvers", "wiggle", "--scenarios", "storm"] + base) == 2
    assert main(["--maneuvers", "nothere"] + base) == 2
    assert not (tmp_path / "o").exists()


def test_run_comparison_in_memory_and_summary():
    v = load_vehicle()
    ref = smooth_reference(v, 2.0)
    sc = Scenario("offset", initial_offset=(0.2,) + (0.0,) * 15)
    res = run_comparison(v, {"w": ref}, ["open_loop", "tvlqr"], [sc, "nominal"], seeds=3, progress=False)
    assert len(res["runs"]) == 4  # both scenarios are deterministic
    summ = summarize(res["runs"], goal_tolerance=0.05)
    tv = next(s for s in summ if s["controller"] == "tvlqr" and s["scenario"] == "offset")
    ol = next(s for s in summ if s["controller"] == "open_loop" and s["scenario"] == "offset")
    assert tv["final_position_error"]["median"] < ol["final_position_error"]["median"]
    assert np.isclose(ol["final_position_error"]["median"], 0.2, atol=0.1)
    text = format_table(summ)
    assert "offset" in text and "tvlqr" in text
    with pytest.raises(ValueError, match="controller"):
        run_comparison(v, {"w": ref}, ["lqg"], ["nominal"])


def test_plant_limits_come_from_the_reference():
    from deepleng_ctrl.compare import _vehicle_for

    v = load_vehicle()
    ref = smooth_reference(v, 1.0)
    assert _vehicle_for(v, ref) is v  # no limits recorded: the vehicle's own
    lim = v.limits
    planned = {"thrust": [-63.0, 63.0], "angle_lower": (0.9 * lim.angle_lower).tolist(),
               "angle_upper": (0.9 * lim.angle_upper).tolist(), "rate": lim.rate.tolist(),
               "torque": lim.torque.tolist()}
    ref.metadata["limits"] = planned
    assert _vehicle_for(v, ref).limits.thrust == (-63.0, 63.0)
    ref.metadata["plant_limits"] = dict(planned, thrust=[-90.0, 90.0])  # e.g. pole balancing's raise
    veh = _vehicle_for(v, ref)
    assert veh.limits.thrust == (-90.0, 90.0) and np.allclose(veh.limits.angle_upper, 0.9 * lim.angle_upper)
    ref.metadata["plant_limits"] = {"thrust": [1.0]}
    with pytest.raises(ValueError, match="malformed"):
        _vehicle_for(v, ref)


def test_run_comparison_with_the_qp_tracker():
    pytest.importorskip("deepleng_ctrl.mpc")
    v = load_vehicle()
    ref = smooth_reference(v, 6.0)
    res = run_comparison(v, {"w": ref}, ["tvlqr", "mpc"], ["offset"], progress=False)
    assert res["skipped"] == [] and res["controllers"]["w"]["mpc"]["class"] == "QPTracker"
    runs = {r["controller"]: r for r in res["runs"]}
    assert runs["mpc"]["status"] == "ok" and "fallbacks" in runs["mpc"]
    initial = 0.2 * np.sqrt(3)  # the offset scenario's position offset
    assert runs["mpc"]["metrics"]["final_position_error"] < 0.3 * initial
    assert runs["tvlqr"]["metrics"]["final_position_error"] < 0.3 * initial
    assert runs["mpc"]["metrics"]["saturated_fraction"] == 0.0  # the QP respects the input box
