"""Controller comparison app: a Monte-Carlo smoke run, the results schema, no silent overwrite."""

import json

import numpy as np
import pytest

from deepleng_ctrl import load_vehicle
from deepleng_ctrl.cli import main as cli_main
from deepleng_ctrl.cli.compare import main
from deepleng_ctrl.studies.compare import format_table, run_comparison, summarize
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
    # ... unless --force, which removes the summary figures this study would draw (with
    # --figures none it draws none, and the replaced study's must not stand in), and nothing else
    (out / "figures" / "unrelated.png").write_bytes(b"kept")
    assert (out / "figures" / "robustness__wiggle.png").is_file()
    assert main(argv[:-1] + ["--figures", "none", "--force", "--quiet"]) == 0
    assert json.loads((out / "results.json").read_text())["created"]
    assert not (out / "figures" / "errors__wiggle__noise.png").exists()
    assert not (out / "figures" / "robustness__wiggle.png").exists()
    assert (out / "figures" / "unrelated.png").read_bytes() == b"kept"


def test_compare_bad_arguments(traj_dir, tmp_path, capsys):
    base = ["--trajectories", str(traj_dir), "--out", str(tmp_path / "o"), "--quiet"]
    assert main(["--maneuvers", "wiggle", "--controllers", "pid"] + base) == 2
    assert main(["--maneuvers", "wiggle", "--scenarios", "storm"] + base) == 2
    assert main(["--maneuvers", "nothere"] + base) == 2
    capsys.readouterr()
    assert main(["--maneuvers", "wiggle", "--plan-margin", "1"] + base) == 2  # a loaded reference is not planned
    assert "--plan-margin applies to planning" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("command", ["compare", "run", "sweep"])
@pytest.mark.parametrize("option, value, says", [
    ("--horizon", "0", "--horizon must be an integer >= 1"), ("--step", "0", "--step must be a finite number > 0"),
    ("--step", "0.1", "--step must not exceed dt"), ("--settle", "-1", "--settle must be a finite number >= 0"),
    ("--goal-tolerance", "-1", "--goal-tolerance must be a finite number > 0"), ("--dt", "nan", "--dt must be a finite number > 0"),
    ("--seeds", "0", "--seeds must be an integer >= 1"), ("--controllers", "pid", "unknown controller 'pid'"),
    ("--controllers", "tvlqr,tvlqr", "controllers must be unique"),
    ("--plan-margin", "2", "--plan-margin must be in (0, 1]"), ("--thrust-margin", "0", "--thrust-margin must be in"),
    ("--workers", "0", "--workers must be an integer >= 1"), ("--retries", "-1", "--retries must be an integer >= 0")])
def test_study_commands_refuse_bad_options_before_planning(command, option, value, says, tmp_path, capsys,
                                                           monkeypatch):
    """Every bad run option fails fast with its name (exit 2), before a reference is planned
    or the main job prints the vehicle and simulates its drift."""
    import deepleng_ctrl.cli.compare as cli_compare

    def no_planning(*args, **kwargs):
        raise AssertionError("planned although an option was bad")

    monkeypatch.setattr(cli_compare, "plan_references", no_planning)
    out = tmp_path / "o"
    assert cli_main([command, option, value, "--out", str(out), "--quiet"]) == 2
    captured = capsys.readouterr()
    assert says in captured.err and "Traceback" not in captured.err
    assert "passive drift" not in captured.out
    assert not out.exists()


def test_run_settings_name_the_bad_field():
    from deepleng_ctrl.studies.campaign import RunSettings

    for field, value in (("dt", 0.0), ("horizon", 0), ("step", float("inf")), ("settle", -0.1),
                         ("goal_tolerance", 0.0)):
        with pytest.raises(ValueError, match=field):
            RunSettings(**{field: value})
    with pytest.raises(ValueError, match="must not exceed dt"):
        RunSettings(dt=0.05, step=0.06)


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
    from deepleng_ctrl.studies.compare import _vehicle_for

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
    pytest.importorskip("deepleng_ctrl.control.qp_tracker")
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


# ---------------------------------------------------------------------------- tracking margins
def test_continuation_path_tightens_in_small_steps():
    from deepleng_ctrl.studies.compare import _continuation_path

    path = _continuation_path(0.7, 0.75)
    assert path[0] == (0.9, 0.75) and path[-1] == pytest.approx((0.7, 0.75))
    assert len(path) == 3 and all(abs(a - b) <= 0.1 + 1e-12 for (a, _), (b, _) in zip(path, path[1:]))
    # tighter thrust than the default: start from the full limits
    path = _continuation_path(0.95, 0.5)
    assert path[0] == (1.0, 1.0) and path[-1] == pytest.approx((0.95, 0.5)) and len(path) == 6


def test_plan_references_uses_the_maneuvers_margins_and_continuation(monkeypatch):
    import deepleng_ctrl.planning.planner as planner
    from deepleng_ctrl.studies.compare import DEFAULT_THRUST_MARGIN, plan_references
    from deepleng_ctrl.planning.maneuvers import load_maneuver

    v = load_vehicle()
    man = load_maneuver("pole_balancing").replace(knots=20, angle_margin=0.7)
    full = v.limits
    refs, info, failed = plan_references(v, [man], scheme="trapezoidal")
    assert not failed
    ref = refs["pole_balancing"]
    lim = ref.metadata["limits"]  # what the planner was given
    np.testing.assert_allclose(lim["angle_upper"], 0.7 * full.angle_upper)
    np.testing.assert_allclose(lim["rate"], 0.7 * full.rate)
    np.testing.assert_allclose(lim["thrust"], DEFAULT_THRUST_MARGIN * np.asarray(full.thrust))
    assert ref.metadata["plant_limits"]["angle_upper"] == full.angle_upper.tolist()
    assert np.abs(ref.x[:, 8]).max() <= 0.7 * full.angle_upper[1] + 1e-8
    assert info["pole_balancing"]["plan_margin"] == 0.7 and ref.metadata["plan_margin"] == 0.7
    assert info["pole_balancing"]["margin_source"] == {"angle": "maneuver", "thrust": "default"}
    assert info["pole_balancing"]["continuation"] == []
    # an explicit margin wins over the maneuver's
    refs, info, _ = plan_references(v, [man], margin=0.9, thrust_margin=0.8, scheme="trapezoidal")
    np.testing.assert_allclose(refs["pole_balancing"].metadata["limits"]["angle_upper"], 0.9 * full.angle_upper)
    assert info["pole_balancing"]["margin_source"] == {"angle": "given", "thrust": "given"}
    with pytest.raises(ValueError, match="plan margin"):
        plan_references(v, [man], margin=1.5)
    with pytest.raises(ValueError, match="thrust margin"):
        plan_references(v, [man], thrust_margin=0.0)

    # a cold solve that fails at the tight margins is reached by warm-started continuation
    real_plan, calls = planner.plan, []

    def flaky_plan(vehicle, maneuver, **kw):
        upper = maneuver.limits.angle_upper[1]
        calls.append((round(upper / full.angle_upper[1], 6), kw.get("warm_start") is not None))
        if kw.get("warm_start") is None and upper < 0.85 * full.angle_upper[1]:
            raise planner.PlanningError("stalled", status="Maximum_Iterations_Exceeded", stats={}, iterations=500,
                                        constraint_violation=1e-11)
        return real_plan(vehicle, maneuver, **kw)

    monkeypatch.setattr(planner, "plan", flaky_plan)
    refs, info, failed = plan_references(v, [man], scheme="trapezoidal")
    assert not failed
    assert calls == [(0.7, False), (0.9, False), (0.8, True), (0.7, True)]
    np.testing.assert_allclose(info["pole_balancing"]["continuation"], [[0.9, 0.75], [0.8, 0.75], [0.7, 0.75]])
    assert np.abs(refs["pole_balancing"].x[:, 8]).max() <= 0.7 * full.angle_upper[1] + 1e-8
    # a continuation that fails too is reported with both failures, not raised
    monkeypatch.setattr(planner, "plan", lambda *a, **k: (_ for _ in ()).throw(
        planner.PlanningError("stalled", status="Maximum_Iterations_Exceeded", stats={}, iterations=500,
                              constraint_violation=1e-11)))
    refs, _, failed = plan_references(v, [man.replace(scheme="trapezoidal")], scheme="trapezoidal")
    assert not refs and "continuation from margins 0.9/0.75 failed" in failed[0]["reason"]


def test_first_seed_runs_the_seeds_from_there():
    v = load_vehicle()
    ref = smooth_reference(v, 1.0)
    sc = Scenario("cur", current_speed=0.1)
    res = run_comparison(v, {"w": ref}, ["tvlqr"], [sc, "nominal"], seeds=2, first_seed=1000, progress=False)
    assert res["settings"]["first_seed"] == 1000 and res["settings"]["seeds"] == 2
    seeds = sorted(r["seed"] for r in res["runs"] if r["scenario"] == "cur")
    assert seeds == [1000, 1001]
    by_seed = {r["seed"]: r for r in res["runs"] if r["scenario"] == "cur"}
    assert by_seed[1001]["realization"] == sc.realize(1001)  # the draws of that seed, not of seed 1
    with pytest.raises(ValueError, match="first_seed"):
        run_comparison(v, {"w": ref}, ["tvlqr"], [sc], first_seed=-1, progress=False)


def test_steep_elevation_fast_has_the_papers_cost():
    from deepleng_ctrl.planning.maneuvers import BUILTIN_MANEUVERS, load_maneuver

    fast, slow = load_maneuver("steep_elevation_fast"), load_maneuver("steep_elevation")
    assert "steep_elevation_fast" in BUILTIN_MANEUVERS and fast.name == "steep_elevation_fast"
    assert fast.weights.position == 0.3 and fast.weights.duration == 0.1
    assert np.all(fast.weights.thruster_angle == 0.0)  # the paper's cost: no angle term
    assert fast.monotonic_climb and fast.goal.height == slow.goal.height
    assert np.all(fast.box_lower == slow.box_lower) and fast.initial_guess == "tail_first"


@pytest.mark.parametrize("exc", [ValueError("bad value"), FileNotFoundError("no such file"),
                                 FileExistsError("exists"), IsADirectoryError("is a directory"),
                                 NotADirectoryError("not a folder"), PermissionError("no permission")])
def test_run_command_turns_user_errors_into_exit_2(exc, capsys):
    from deepleng_ctrl.cli.common import run_command

    def fails(args):
        raise exc

    assert run_command(fails, None, "deepleng x") == 2
    assert capsys.readouterr().err == f"deepleng x: error: {exc}\n"
    with pytest.raises(RuntimeError):  # a bug is not a user error: it keeps its traceback
        run_command(lambda args: (_ for _ in ()).throw(RuntimeError("bug")), None, "deepleng x")


@pytest.mark.parametrize("controllers, scenarios, says", [
    (["open_loop", "open_loop"], ["nominal"], r"controllers must be unique; \['open_loop'\]"),
    ([], ["nominal"], "controllers: none given"), (["open_loop"], [], "scenarios: none given"),
    (["open_loop"], ["nominal", "nominal"], r"scenarios must be unique; \['nominal'\]")])
def test_comparison_refuses_duplicate_and_empty_lists_before_writing(vehicle, controllers, scenarios, says, tmp_path):
    from deepleng_ctrl.sim import smooth_reference
    from deepleng_ctrl.studies.compare import run_comparison

    out = tmp_path / "o"
    with pytest.raises(ValueError, match=says):
        run_comparison(vehicle, {"wig": smooth_reference(vehicle, 1.5)}, controllers, scenarios, seeds=1, out=out,
                       figures="none", progress=False)
    assert not out.exists()


def test_one_controller_or_scenario_name_is_a_list_of_one():
    from deepleng_ctrl.studies.compare import _check_comparison

    controllers, scenarios = _check_comparison("tvlqr", "nominal", 1)
    assert controllers == ["tvlqr"] and [s.name for s in scenarios] == ["nominal"]
    with pytest.raises(ValueError, match="unknown controller 'tvlqr,mpc'"):
        _check_comparison("tvlqr,mpc", "nominal", 1)
