"""The main job's report: the plan table shows each maneuver's margins and their source."""

from deepleng_ctrl.studies.report import margin_text as _margin_text, plan_rows as _plan_rows
from deepleng_ctrl.trajectory import Trajectory

import numpy as np


def test_plan_rows_show_margins_and_their_source():
    traj = Trajectory(np.array([0.0, 1.0]), np.tile(np.r_[np.zeros(6), 1.0, np.zeros(10)], (2, 1)), np.zeros((2, 3)),
                      metadata={"scheme": "trapezoidal", "knots": 2, "solver_status": "Solve_Succeeded"})
    results = {"references": {
        "a": {"plan_margin": 0.7, "thrust_margin": 0.75, "margin_source": {"angle": "maneuver", "thrust": "default"},
              "continuation": []},
        "b": {"plan_margin": 0.6, "thrust_margin": 0.5, "margin_source": {"angle": "given", "thrust": "given"},
              "continuation": [[0.9, 0.75], [0.8, 0.65], [0.7, 0.55], [0.6, 0.5]]},
        "c": {"source": "loaded", "plan_margin": None, "thrust_margin": None}}}
    rows = {r["maneuver"]: r for r in _plan_rows(results, {"a": traj, "b": traj, "c": traj})}
    assert _margin_text(rows["a"]) == "0.7 (maneuver), 0.75"
    assert _margin_text(rows["b"]) == "0.6, 0.5; by continuation in 4 solves"
    assert _margin_text(rows["c"]) == "None, None"  # a loaded reference without margins
    assert rows["a"]["scheme"] == "trapezoidal" and rows["a"]["status"] == "Solve_Succeeded"


def test_every_built_in_scenario_is_described_by_what_it_changes():
    """The report's scenario line names each disturbance; only still water on the nominal
    plant is "(no disturbance)" (it once said so of ``thruster_degraded``)."""
    from deepleng_ctrl.sim import SCENARIOS
    from deepleng_ctrl.studies.report import _scenario_text

    for name, sc in SCENARIOS.items():
        text = _scenario_text(sc.to_dict())
        assert (text == "(no disturbance)") == (name == "nominal"), (name, text)
    assert "thrust limit 45 N from t = 5 s" in _scenario_text(SCENARIOS["thruster_degraded"].to_dict())
    assert "reported" in _scenario_text(SCENARIOS["thruster_degraded_reported"].to_dict())
    europa = _scenario_text(SCENARIOS["europa"].to_dict())
    assert "navigation sensors" in europa and "CG shifted up to 3 mm" in europa and "buoyancy" in europa


def test_the_report_lists_this_studys_figures_not_an_earlier_ones(tmp_path):
    """A folder reused with --force may hold another study's figures: only those named by
    the results are listed, and none when the study made no figures."""
    from deepleng_ctrl.studies.report import comparison_blocks

    figures = tmp_path / "figures"
    figures.mkdir()
    for stem in ("robustness__a", "errors__a__nominal", "robustness__old", "errors__old__nominal"):
        (figures / f"{stem}.png").write_bytes(b"png")
    stat = {"median": 0.1, "max": 0.1}
    summary = [{"maneuver": "a", "scenario": "nominal", "controller": "tvlqr", "runs": 1, "ok": 1, "success_rate": 1.0,
                "final_position_error": stat, "rms_position_error": stat, "worst_attitude_error_deg": stat,
                "saturated_fraction_mean": 0.0, "angle_stop_fraction_mean": 0.0, "controller_time_median_ms": 0.1,
                "controller_time_p99_ms": 0.1, "real_time_factor_median": 10.0, "goal_tolerance": 0.5}]
    results = {"settings": {"figures": "first", "scenarios": {}}, "summary": summary, "runs": []}
    listed = [b.path for b in comparison_blocks(results, tmp_path) if b.kind == "figure"]
    assert listed == ["figures/robustness__a.png", "figures/errors__a__nominal.png"]
    results["settings"]["figures"] = "none"
    assert not [b for b in comparison_blocks(results, tmp_path) if b.kind == "figure"]
