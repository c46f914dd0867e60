"""The reachability oracle (deepleng_ctrl.studies.reachability) and its app."""

from __future__ import annotations

import json

import numpy as np
import pytest

from deepleng_ctrl.cli.reachability import main
from deepleng_ctrl.studies.reachability import (best_achievable, knowledge_ablation, plant_for, reachable_from,
                                                select_runs)
from deepleng_ctrl.sim import SCENARIOS, Scenario
from deepleng_ctrl.trajectory import Trajectory


@pytest.fixture(scope="module")
def reference(vehicle):
    """Pole balancing on 20 knots (about 1 s to plan), full limits, still water."""
    from deepleng_ctrl.planning.planner import plan

    return plan(vehicle, "pole_balancing", knots=20)


def test_plant_is_built_as_the_simulator_builds_it(vehicle, reference):
    ref = Trajectory(reference.t, reference.x, reference.u, metadata=dict(reference.metadata))
    full = {"thrust": [-70.0, 70.0], "angle_lower": [-0.5, -0.5], "angle_upper": [0.5, 0.5], "rate": [1.4, 1.4],
            "torque": [10.0, 10.0]}
    ref.metadata["plant_limits"] = full  # what compare writes for a plan with margins
    env = plant_for(vehicle, ref, "combined", 7)
    real = SCENARIOS["combined"].realize(7)
    assert env["realization"] == real
    np.testing.assert_allclose(env["current"], real["current"])
    assert abs(np.linalg.norm(env["current"]) - 0.1) < 1e-12 and env["current"][2] == 0.0
    np.testing.assert_allclose(env["plant"].hydro.added_mass, vehicle.hydro.added_mass * real["added_mass_scale"])
    np.testing.assert_allclose(env["plant"].hydro.linear_damping,
                               vehicle.hydro.linear_damping * real["damping_scale"])
    assert env["limits_source"] == "plant_limits"
    assert tuple(env["limits"].thrust) == (-70.0, 70.0)
    np.testing.assert_allclose(env["limits"].angle_upper, [0.5, 0.5])
    np.testing.assert_allclose(env["x0"], ref.x[0])
    assert env["ignored"] == []
    weak = vehicle.limits.replace(thrust=(-3.0, 3.0))
    env = plant_for(vehicle, ref, "combined", 7, limits=weak)
    assert env["limits_source"] == "argument" and tuple(env["plant"].limits.thrust) == (-3.0, 3.0)
    assert "slowly varying (OU) current" in plant_for(vehicle, ref, "current", 0)["ignored"]
    assert any("navigation sensors" in item for item in plant_for(vehicle, ref, "europa", 0)["ignored"])


def test_nominal_plant_reaches_the_reference_goal(vehicle, reference):
    r = best_achievable(vehicle, reference, "nominal", 0)
    assert r["reachable"] is True
    assert r["min_error"] < 1e-3, r["attempts"]
    assert r["status"] == "Solve_Succeeded"
    assert [a["start"] for a in r["attempts"]] == ["reference"]  # no refinement needed
    np.testing.assert_allclose(r["goal"], reference.x[-1, :3])
    assert abs(r["duration"] - reference.duration) < 1e-12 and r["knots"] == reference.n
    plan = r["trajectory"]
    np.testing.assert_allclose(plan.x[0], reference.x[0], atol=1e-9)
    assert abs(plan.duration - reference.duration) < 1e-9
    np.testing.assert_allclose(np.diff(plan.t), reference.duration / (reference.n - 1), rtol=1e-12)
    # the plan holds on the numeric model and within the plant's limits
    val = r["validation"]
    assert val["defect_max"] < 1e-6 and val["worst_bound_violation"] <= 1e-6
    d = r["diagnostics"]
    assert d["peak_thrust"] <= 70.0 + 1e-6 and d["thrust_limit"] == [-70.0, 70.0]
    assert 0.0 <= d["thrust_on_limit_fraction"] <= 1.0
    # the planner with the goal as a hard constraint agrees
    assert r["hard_goal"]["status"] == "Solve_Succeeded" and r["hard_goal"]["final_error"] < 1e-6
    # and a TVLQR on the true model flies the plan there in the simulator
    cl = r["closed_loop"]
    assert cl["status"] == "ok" and cl["final_error_to_goal"] < 0.1 and r["verified"] is True
    assert r["thrust_needed"] is None  # not asked for
    json.dumps({k: v for k, v in r.items() if k != "trajectory"}, allow_nan=False)


def test_combined_seed_is_reachable_where_open_loop_misses(vehicle, reference):
    """Perfect knowledge of the mismatched plant and its current beats the nominal inputs."""
    r = best_achievable(vehicle, reference, "combined", 3, hard_goal=False, thrust_search=True,
                        current_search=True)
    assert r["realization"]["damping_scale"] != 1.0 and np.linalg.norm(r["current"]) > 0.09
    assert r["diagnostics"]["open_loop_final_error"] > 0.5  # the reference's inputs drift off
    assert r["reachable"] and r["min_error"] < 0.01
    assert r["closed_loop"]["final_error_to_goal"] < 0.1
    assert r["hard_goal"] is None
    tn = r["thrust_needed"]
    assert 0.0 < tn["thrust_needed"] <= 70.0 and tn["thrust_limit"] == 70.0
    assert tn["peak_thrust_of_that_plan"] <= tn["thrust_needed"] + 1e-6
    # bisection: every accepted scale reached the goal, every rejected one missed it
    for sv in tn["solves"]:
        assert (sv["final_error"] <= 0.5) == (sv["scale"] >= tn["scale"])
    # the ablation's "full" level re-plans the same problem and flies it the same way
    ab = knowledge_ablation(vehicle, reference, "combined", 3, knowledge="full")
    assert ab["full"]["final_error_to_goal"] == pytest.approx(r["closed_loop"]["final_error_to_goal"], abs=1e-9)
    assert ab["full"]["within_tolerance"] is True
    ct = r["current_tolerated"]
    speed = np.linalg.norm(r["current"])
    np.testing.assert_allclose(np.asarray(ct["direction"]) * speed, r["current"], atol=1e-12)
    assert ct["speed_tolerated"] >= speed and not ct["capped"]
    assert ct["speed_tolerated"] < ct["first_unreachable_speed"] < 5.0
    for sv in ct["solves"]:
        assert (sv["final_error"] <= 0.5) == (sv["speed"] <= ct["speed_tolerated"])


def test_huge_current_is_out_of_reach_with_numbers(vehicle, reference):
    # 2.5 m/s along +x: more than the vehicle's top speed, for 10 s
    flood = Scenario("flood", current=(2.5, 0.0, 0.0))
    r = best_achievable(vehicle, reference, flood, 0, refine=False, max_iter=150, closed_loop_dt=None)
    assert r["reachable"] is False and r["verified"] is None
    assert r["min_error"] > 1.0
    assert isinstance(r["status"], str) and r["status"]
    assert r["hard_goal"]["status"] != "Solve_Succeeded" and not r["hard_goal"]["success"]
    # why: the thrust rides its limit, and the best end point lies downstream of the goal
    assert r["diagnostics"]["thrust_on_limit_fraction"] > 0.5
    assert r["diagnostics"]["peak_thrust"] == pytest.approx(70.0, abs=1e-3)
    miss = r["trajectory"].x[-1, :3] - reference.x[-1, :3]
    assert miss[0] > 0.5 * np.linalg.norm(miss)
    assert r["min_error"] < r["diagnostics"]["open_loop_final_error"]


def test_weak_thruster_is_out_of_reach(vehicle, reference):
    # a reference without limit metadata: the plant takes the (weak) vehicle's own limits
    meta = {k: v for k, v in reference.metadata.items() if k not in ("limits", "plant_limits")}
    ref = Trajectory(reference.t, reference.x, reference.u, metadata=meta, extra=reference.extra)
    weak = vehicle.modified(limits=vehicle.limits.replace(thrust=(-3.0, 3.0)))
    r = best_achievable(weak, ref, "nominal", 0, refine=False, max_iter=150, closed_loop_dt=None, replay_dt=None)
    assert r["limits_source"] == "vehicle" and r["limits"]["thrust"] == [-3.0, 3.0]
    assert r["reachable"] is False and r["min_error"] > 2.0
    assert r["diagnostics"]["peak_thrust"] <= 3.0 + 1e-6
    assert r["diagnostics"]["thrust_on_limit_fraction"] > 0.5
    assert r["hard_goal"]["status"] != "Solve_Succeeded"
    assert r["diagnostics"]["open_loop_final_error"] is None  # replay_dt=None: no replay


def test_bad_input_is_refused(vehicle, reference):
    with pytest.raises(ValueError, match="unknown scenario 'storm'"):
        best_achievable(vehicle, reference, "storm", 0)
    with pytest.raises(ValueError, match="vehicle must be"):
        best_achievable("deepleng", reference, "nominal", 0)
    with pytest.raises(ValueError, match="reference must be a Trajectory"):
        best_achievable(vehicle, reference.x, "nominal", 0)
    with pytest.raises(ValueError, match="scenario must be"):
        best_achievable(vehicle, reference, 3, 0)
    for seed in (-1, 1.5, True):
        with pytest.raises(ValueError, match="seed"):
            best_achievable(vehicle, reference, "nominal", seed)
    with pytest.raises(ValueError, match="tolerance"):
        best_achievable(vehicle, reference, "nominal", 0, tolerance=-0.5)
    with pytest.raises(ValueError, match="knots"):
        best_achievable(vehicle, reference, "nominal", 0, knots=2)
    with pytest.raises(ValueError, match="scheme"):
        best_achievable(vehicle, reference, "nominal", 0, scheme="rk4")
    with pytest.raises(ValueError, match="limits must be VehicleLimits"):
        best_achievable(vehicle, reference, "nominal", 0, plant_limits=(-3.0, 3.0))
    other = Trajectory(reference.t, reference.x, reference.u,
                       metadata={**reference.metadata, "vehicle_sha256": "0" * 64})
    with pytest.raises(ValueError, match="another vehicle"):
        best_achievable(vehicle, other, "nominal", 0)


def _fake_results(folder, reference):
    (folder / "trajectories").mkdir(parents=True)
    reference.save(folder / "trajectories" / "pole_balancing.npz")
    runs = []
    for seed, (err, ok) in enumerate(((0.2, True), (0.9, False))):
        for ctrl in ("tvlqr", "mpc"):
            runs.append({"maneuver": "pole_balancing", "controller": ctrl, "scenario": "combined", "seed": seed,
                         "status": "ok", "success": ok if ctrl == "mpc" else True,
                         "metrics": {"final_position_error": err}, "realization": {},
                         "log": f"runs/pole_balancing__{ctrl}__combined__s{seed}.npz" if not ok else None})
    (folder / "runs").mkdir()
    reference.save(folder / "runs" / "pole_balancing__mpc__combined__s1.npz")  # a run that flew the reference
    results = {"format": "deepleng_ctrl.compare", "version": 1,
               "settings": {"dt": 0.05, "goal_tolerance": 0.5,
                            "scenarios": {"combined": SCENARIOS["combined"].to_dict()}},
               "references": {"pole_balancing": {"file": "trajectories/pole_balancing.npz"}}, "runs": runs}
    (folder / "results.json").write_text(json.dumps(results))
    return results


def test_select_runs_takes_the_failed_keys(reference, tmp_path):
    results = _fake_results(tmp_path / "mc", reference)
    sel = select_runs(results)
    assert [k for k, _ in sel] == [("pole_balancing", "combined", 1)]
    assert sel[0][1]["errors"] == {"tvlqr": 0.9, "mpc": 0.9} and sel[0][1]["success"]["mpc"] is False
    assert select_runs(results, controllers=["tvlqr"]) == []
    assert len(select_runs(results, all_runs=True)) == 2
    with pytest.raises(ValueError, match="runs"):
        select_runs({"runs": None})


def test_app_writes_json_and_refuses_to_overwrite(reference, tmp_path, capsys):
    folder = tmp_path / "mc"
    _fake_results(folder, reference)
    args = [str(folder), "--no-refine", "--no-hard-goal", "--no-closed-loop"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "pole_balancing" in out and "oracle min [m]" in out
    doc = json.loads((folder / "reachability.json").read_text())
    assert doc["format"] == "deepleng_ctrl.reachability" and doc["version"] == 1
    assert len(doc["runs"]) == 1
    run = doc["runs"][0]
    assert run["seed"] == 1 and run["scenario"] == "combined" and run["tracker_errors"]["mpc"] == 0.9
    assert run["reachable"] is True and run["min_error"] < 0.01
    assert run["realization"] == SCENARIOS["combined"].realize(1)
    assert doc["summary"]["pole_balancing"]["reachable"] == 1
    # never overwritten silently
    assert main(args) == 2
    assert "exists" in capsys.readouterr().err
    assert main(args + ["--force", "--limit", "1"]) == 0
    assert main([str(tmp_path / "nowhere")]) == 2
    assert "no results.json" in capsys.readouterr().err
    # the same app as a sub-command of the deepleng command
    from deepleng_ctrl.cli import main as cli_main

    assert cli_main(["reachability", str(tmp_path / "nowhere")]) == 2
    assert "no results.json" in capsys.readouterr().err
    for text, says in (("[1, 2]", "not a deepleng compare results file"), ("{bad", "not valid JSON")):
        bad = tmp_path / f"bad{len(text)}"
        bad.mkdir()
        (bad / "results.json").write_text(text)
        assert main([str(bad)]) == 2
        err = capsys.readouterr().err
        assert says in err and str(bad / "results.json") in err and "Traceback" not in err
    # nothing failed for this controller: said so, an empty report written
    assert main([str(folder), "--controllers", "tvlqr", "--out", str(tmp_path / "none.json")]) == 0
    assert "no failed runs selected" in capsys.readouterr().err
    assert json.loads((tmp_path / "none.json").read_text())["runs"] == []
    # from the failed controller's own state 2 s in, with the truth known from then on
    assert main(args + ["--known-from", "2.0", "--out", str(tmp_path / "informed.json")]) == 0
    inf = json.loads((tmp_path / "informed.json").read_text())["runs"][0]["informed"]
    assert set(inf) == {"mpc"} and inf["mpc"]["start_time"] == 2.0 and inf["mpc"]["min_error"] is not None
    assert "informed min [m]" in capsys.readouterr().out
    assert main(args + ["--known-from", "-1", "--out", str(tmp_path / "bad.json")]) == 2
    assert "--known-from" in capsys.readouterr().err


def test_reachable_from_the_reference_itself(vehicle, reference):
    """In still water with the nominal plant the rest of the reference is a plan: from its
    own state half way the goal is reachable; from a state shoved far off it is not."""
    t_mid = 0.5 * reference.duration
    r = reachable_from(vehicle, reference, "nominal", 0, t_mid, reference.state(reference.t0 + t_mid),
                       closed_loop_dt=None)
    assert r["reachable"] and r["min_error"] < 1e-3 and r["start_time"] == t_mid
    far = vehicle.integrate(reference.state(reference.t0 + t_mid), np.r_[30.0, 0.0, 0.0, np.zeros(13)])
    r2 = reachable_from(vehicle, reference, "nominal", 0, t_mid, far, closed_loop_dt=None, refine=False)
    assert not r2["reachable"] and r2["min_error"] > 0.5
    for bad in (0.0, reference.duration, -1.0):
        with pytest.raises(ValueError, match="t_start"):
            reachable_from(vehicle, reference, "nominal", 0, bad, reference.x[0])


def test_refinement_tries_the_documented_starts_and_keeps_the_best(vehicle, reference):
    flood = Scenario("flood", current=(2.5, 0.0, 0.0))
    r = best_achievable(vehicle, reference, flood, 0, max_iter=150, hard_goal=False, closed_loop_dt=None,
                        replay_dt=None)
    starts = [a["start"] for a in r["attempts"]]
    n2 = 2 * reference.n - 1
    assert starts == ["reference", "reference shifted by -current * t", f"best solution on {n2} knots"]
    feasible = [a["final_error"] for a in r["attempts"] if a["success"] or a["constraint_violation"] <= 1e-6]
    assert r["min_error"] == pytest.approx(min(feasible))
    assert r["best_knots"] in (reference.n, n2) and r["trajectory"].n == r["best_knots"]
    assert r["reachable"] is False


def test_knowledge_levels_coincide_when_the_truth_is_nominal(vehicle, reference):
    ab = knowledge_ablation(vehicle, reference, "nominal", 0, knowledge=("full", "current", "mismatch", "none"))
    errs = [ab[lv]["final_error_to_goal"] for lv in ("full", "current", "mismatch", "none")]
    assert max(errs) - min(errs) < 1e-9 and max(errs) < 0.1
    assert all(ab[lv]["plan_error"] < 1e-3 for lv in ("full", "current", "mismatch", "none"))
    with pytest.raises(ValueError, match="unknown knowledge level 'psychic'"):
        knowledge_ablation(vehicle, reference, "nominal", 0, knowledge=("psychic",))


def test_thrust_schedule_is_applied_at_the_knots(vehicle, reference):
    """A degraded thruster in the oracle: the knots from the scheduled time on keep |f| <=
    f_max, the ones before may use the full limit, and the closed-loop check flies the plan
    with the schedule in the simulator."""
    peak = float(np.max(np.abs(reference.u[:, 0])))
    t_drop, f_max = 0.5 * reference.duration, 0.8 * peak
    sc = Scenario("degraded", thrust_limit_schedule=((t_drop, f_max),))
    env = plant_for(vehicle, reference, sc, 0)
    assert env["thrust_schedule"] == ((t_drop, f_max),) and env["ignored"] == []
    assert tuple(env["limits"].thrust) == tuple(vehicle.limits.thrust)  # full before the drop
    r = best_achievable(vehicle, reference, sc, 0, hard_goal=False, refine=False, replay_dt=None)
    plan = r["trajectory"]
    after = plan.t - plan.t0 >= t_drop - 1e-9
    assert after.any() and (~after).any()
    assert np.all(np.abs(plan.u[after, 0]) <= f_max + 1e-6)
    assert r["closed_loop"]["status"] in ("ok", "diverged")
    # the causal problem: from the reference's state at the drop, f_max from its start on
    c = r["causal"]
    assert c["start_time"] == t_drop and c["min_error"] is not None and c["min_error"] >= 0.0
    assert c["reachable"] == (c["min_error"] <= 0.5) and c["hard_goal_status"] is not None
    assert c["closed_loop_final_error"] is not None
    assert best_achievable(vehicle, reference, "nominal", 0, hard_goal=False, refine=False, replay_dt=None,
                           closed_loop_dt=None)["causal"] is None
    # without the schedule the same oracle plan uses more than f_max after the drop
    free = best_achievable(vehicle, reference, "nominal", 0, hard_goal=False, refine=False, replay_dt=None,
                           closed_loop_dt=None)["trajectory"]
    assert np.max(np.abs(free.u[after, 0])) > f_max + 1e-3


@pytest.mark.parametrize("scenario, seed", [("europa", 3), ("thruster_degraded", 0), ("combined", 7)])
def test_truth_scenario_is_the_realized_plant(vehicle, reference, scenario, seed):
    """The fixed scenario the oracle's closed-loop checks and the knowledge ablation fly builds
    the same plant as ``plant_for`` (two constructions that must agree): the seed's buoyancy
    and CG-shift draws, the scales, the current and the thrust-limit schedule."""
    from deepleng_ctrl.studies.reachability import _truth_scenario

    env = plant_for(vehicle, reference, scenario, seed)
    truth = _truth_scenario(env)
    again = truth.plant(env["base"], truth.realize(0))
    x = reference.state(0.5 * reference.duration)
    u = reference.input(0.5 * reference.duration)
    np.testing.assert_allclose(again.dynamics(x, u, env["current"]), env["plant"].dynamics(x, u, env["current"]),
                               rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(truth.realize(0)["current"], env["current"], atol=1e-15)
    assert truth.thrust_limit_schedule == env["thrust_schedule"]
    if scenario == "europa":  # it draws buoyancy and a CG shift: the nominal ones differ
        nominal = Scenario("n", added_mass_scale=truth.added_mass_scale, damping_scale=truth.damping_scale)
        assert not np.allclose(nominal.plant(env["base"], nominal.realize(0)).dynamics(x, u, env["current"]),
                               env["plant"].dynamics(x, u, env["current"]), rtol=1e-9, atol=1e-9)


def test_app_checks_its_output_first_and_resumes_an_interrupted_check(reference, tmp_path, capsys, monkeypatch):
    """A bad --out fails before any solve; every finished run is saved at once, so an
    interrupted check is resumed where it stopped (the finished runs are not solved again)."""
    import deepleng_ctrl.cli.reachability as app

    folder = tmp_path / "mc"
    _fake_results(folder, reference)
    fast = [str(folder), "--all", "--no-refine", "--no-hard-goal", "--no-closed-loop", "--no-thrust-search"]
    solved = []
    real_check = app._check_run

    def counting(vehicle, ref, results, key, ent, tol, args):
        solved.append(key)
        if len(solved) == 2 and interrupt:
            raise KeyboardInterrupt  # the second run never finishes
        return real_check(vehicle, ref, results, key, ent, tol, args)

    monkeypatch.setattr(app, "_check_run", counting)
    interrupt = True
    for bad, says in ((tmp_path, "is a directory"), (tmp_path / "nowhere" / "r.json", "does not exist")):
        assert main(fast + ["--out", str(bad)]) == 2
        assert says in capsys.readouterr().err and not solved
    out = tmp_path / "r.json"
    assert main(fast + ["--out", str(out)]) == 130  # Ctrl-C during the second run
    assert "interrupted" in capsys.readouterr().err
    part = json.loads(out.read_text())
    assert part["complete"] is False and [r["seed"] for r in part["runs"]] == [0]
    assert main(fast + ["--out", str(out)]) == 2  # not overwritten silently
    assert "--resume" in capsys.readouterr().err
    assert main(fast + ["--out", str(out), "--resume", "--max-iter", "100"]) == 2  # other settings
    assert "other options" in capsys.readouterr().err
    interrupt, solved[:] = False, []
    assert main(fast + ["--out", str(out), "--resume"]) == 0
    assert solved == [("pole_balancing", "combined", 1)]  # only the run that was not finished
    doc = json.loads(out.read_text())
    assert doc["complete"] is True and [r["seed"] for r in doc["runs"]] == [0, 1]
    assert doc["runs"][0] == part["runs"][0] and doc["summary"]["pole_balancing"]["runs"] == 2


def test_select_runs_names_unknown_names_and_malformed_runs(reference, tmp_path):
    results = _fake_results(tmp_path / "mc", reference)
    with pytest.raises(ValueError, match=r"controllers \['mcp'\] are not in results.json"):
        select_runs(results, controllers=["mcp"])
    with pytest.raises(ValueError, match=r"maneuvers \['helix'\]"):
        select_runs(results, maneuvers=["helix"])
    for broken, says in (({k: v for k, v in results["runs"][1].items() if k != "controller"}, "run 1 has no controller"),
                         (dict(results["runs"][1], seed=None), "run 1's seed")):
        bad = dict(results, runs=[results["runs"][0], broken])
        with pytest.raises(ValueError, match=says):
            select_runs(bad)


def test_app_refuses_what_it_would_answer_wrongly_before_any_solve(reference, tmp_path, capsys):
    """A study with --settle judged its runs after the reference's end; a --known-from at or
    after a maneuver's end has nothing to plan; a log that stops before --known-from has no
    state there (it was extrapolated); a resume names the folder either way."""
    folder = tmp_path / "mc"
    results = _fake_results(folder, reference)
    settled = tmp_path / "settled"
    settled.mkdir()
    (settled / "results.json").write_text(json.dumps(dict(results, settings=dict(results["settings"], settle=1.0))))
    assert main([str(settled)]) == 2
    assert "ran with --settle 1.0 s" in capsys.readouterr().err
    results["references"]["pole_balancing"]["duration"] = reference.duration
    (folder / "results.json").write_text(json.dumps(results))
    args = [str(folder), "--no-refine", "--no-hard-goal", "--no-closed-loop", "--no-thrust-search"]
    assert main(args + ["--known-from", str(reference.duration + 0.5), "--out", str(tmp_path / "late.json")]) == 2
    assert "is not inside maneuver 'pole_balancing'" in capsys.readouterr().err
    assert not (tmp_path / "late.json").exists()
    short = Trajectory(reference.t[:5], reference.x[:5], reference.u[:5], metadata={"status": "diverged"})
    short.save(folder / "runs" / "pole_balancing__mpc__combined__s1.npz", overwrite=True)
    out = tmp_path / "short.json"
    assert main(args + ["--known-from", str(0.8 * reference.duration), "--out", str(out)]) == 0
    inf = json.loads(out.read_text())["runs"][0]["informed"]["mpc"]
    assert "run log ends at" in inf["error"] and "status diverged" in inf["error"]
    # resumed with the same folder named another way
    relative = folder.relative_to(tmp_path)
    import os

    here = os.getcwd()
    try:
        os.chdir(tmp_path)
        assert main([str(relative)] + args[1:] + ["--known-from", str(0.8 * reference.duration), "--out", str(out),
                                                  "--resume"]) == 0
    finally:
        os.chdir(here)
    assert "1 of 1 runs already checked" in capsys.readouterr().err


def test_a_run_without_a_feasible_solve_gets_no_verdict():
    from deepleng_ctrl.studies.reachability import format_table, summarize_reachability

    rows = [{"maneuver": "m", "reachable": False, "min_error": None, "status": "Invalid_Number_Detected"},
            {"maneuver": "m", "reachable": False, "min_error": 0.9, "status": "Solve_Succeeded"},
            {"maneuver": "m", "reachable": True, "min_error": 0.1, "status": "Solve_Succeeded"}]
    assert summarize_reachability(rows, 0.5)["m"] == {"runs": 3, "reachable": 1, "unreachable": 1,
                                                      "no_feasible_solve": 1, "closed_loop_within_tolerance": 0}
    lines = format_table([dict(r, controller="mpc", tracker_error=1.0, seed=0, scenario="s") for r in rows])
    verdicts = [[c.strip() for c in line.split("|")][8:10] for line in lines.splitlines()[2:]]
    assert verdicts == [["?", "Invalid_Number_Detected"], ["NO", "Solve_Succeeded"], ["yes", "Solve_Succeeded"]]


def test_a_thrust_schedule_seen_from_a_later_start_and_on_the_limit(vehicle):
    from deepleng_ctrl.studies.reachability import _limit_usage, _schedule_from

    sched = ((2.0, 55.0), (4.0, 45.0))
    assert _schedule_from(sched, 6.0) == ((0.0, 45.0),)  # two changes before the start (it was refused)
    assert _schedule_from(sched, 3.0) == ((0.0, 55.0), (1.0, 45.0))
    assert _schedule_from(sched, 1.0) == ((1.0, 55.0), (3.0, 45.0))
    assert _schedule_from(None, 3.0) is None
    t = np.linspace(0.0, 8.0, 41)
    x = np.zeros((41, 17))
    x[:, 6] = 1.0
    u = np.zeros((41, 3))
    u[:, 0] = 45.0  # on the limit once 45 N is in force, far below the full 70 N
    limits = vehicle.limits  # +-70 N
    usage = _limit_usage(Trajectory(t, x, u), limits, sched)
    assert usage["thrust_on_limit_fraction"] == pytest.approx(np.mean(t >= 4.0 - 1e-9))
    assert _limit_usage(Trajectory(t, x, u), limits)["thrust_on_limit_fraction"] == 0.0
