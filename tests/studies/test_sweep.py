"""deepleng sweep: the grid, the cells' numbers (same serial and on 2 workers), the JSON, the
heatmaps, resume, bad input."""

from __future__ import annotations

import json

import pytest

from deepleng_ctrl.cli import main as cli_main
from deepleng_ctrl.sim import get_scenario, smooth_reference
from deepleng_ctrl.studies.campaign import RunSettings
from deepleng_ctrl.studies.sweep import SWEEP_FORMAT, grid_scenarios, parse_grid, run_sweep

GRID = ["mismatch=0,0.3", "current_speed=0,0.15"]


@pytest.fixture(scope="module")
def traj_dir(vehicle, tmp_path_factory):
    folder = tmp_path_factory.mktemp("refs")
    smooth_reference(vehicle, 1.5).save(folder / "wig.npz")
    return folder


def test_parse_grid_and_cells():
    grid = parse_grid(["mismatch=0,0.1", "current_speed=0,0.05,0.1"])
    assert grid == {"mismatch": [0.0, 0.1], "current_speed": [0.0, 0.05, 0.1]}
    cells = grid_scenarios(get_scenario("noise"), grid)
    assert len(cells) == 6 and cells[1][0] == {"mismatch": 0.0, "current_speed": 0.05}
    sc = cells[5][1]
    assert sc.name == "mismatch0.1_current_speed0.1" and sc.mismatch == 0.1 and sc.current_speed == 0.1
    assert sc.noise_std == get_scenario("noise").noise_std  # the base's other fields are kept
    for bad, match in ((["storm=1"], "not a numeric Scenario field"), (["mismatch=a"], "numbers"),
                       (["mismatch=0", "mismatch=1"], "twice"), (["mismatch"], "FIELD="), ([], "at least one"),
                       (["noise_std=1"], "not a numeric")):
        with pytest.raises(ValueError, match=match):
            parse_grid(bad)
    with pytest.raises(ValueError, match="mismatch must be below 1"):
        grid_scenarios(get_scenario("nominal"), {"mismatch": [1.5]})
    with pytest.raises(ValueError, match="same name 'mismatch0.1'"):  # distinct values, one cell name
        grid_scenarios(get_scenario("nominal"), parse_grid(["mismatch=0.1000001,0.1000002"]))
    with pytest.raises(ValueError, match=r"grid fields \['bogus'\]"):  # the API, as parse_grid refuses it
        grid_scenarios(get_scenario("nominal"), {"bogus": [1.0]})


def test_sweep_on_two_workers_matches_serial_and_resumes(vehicle, traj_dir, tmp_path, capsys):
    from deepleng_ctrl.trajectory import Trajectory

    out = tmp_path / "sw"
    argv = ["sweep", "--maneuvers", "wig", "--trajectories", str(traj_dir), "--controllers", "open_loop,tvlqr",
            "--seeds", "4", "--goal-tolerance", "0.05", "--out", str(out), "--quiet", "--workers", "2"]
    for g in GRID:
        argv += ["--grid", g]
    assert cli_main(argv) == 0
    doc = json.loads((out / "sweep.json").read_text())
    assert doc["format"] == SWEEP_FORMAT and doc["version"] == 1
    assert doc["grid"] == {"mismatch": [0.0, 0.3], "current_speed": [0.0, 0.15]}
    assert doc["runs"] == 2 * (1 + 3 * 4)  # the cell without mismatch and current is deterministic
    cells = {(c["controller"], c["cell"]["mismatch"], c["cell"]["current_speed"]): c for c in doc["cells"]}
    assert len(cells) == 8 and cells[("tvlqr", 0.0, 0.0)]["runs"] == 1
    assert cells[("tvlqr", 0.0, 0.0)]["success_rate"] == 1.0
    for m in (0.0, 0.3):  # a current the controllers do not know pushes the final error up
        for c in ("open_loop", "tvlqr"):
            assert cells[(c, m, 0.15)]["final_position_error"]["median"] > cells[(c, m, 0.0)]["final_position_error"]["median"]
        # feedback beats the open loop under mismatch and current
        assert (cells[("tvlqr", m, 0.15)]["final_position_error"]["median"]
                < cells[("open_loop", m, 0.15)]["final_position_error"]["median"])
    for rel in doc["figures"]:
        assert (out / rel).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(doc["figures"]) == ["figures/sweep__wig__open_loop.png", "figures/sweep__wig__tvlqr.png"]
    # logs of failed runs only (the sweep's default)
    logs = sorted(p.stem for p in (out / "runs").iterdir())
    failed = [json.loads(p.read_text()) for p in (out / "records").iterdir()]
    assert logs == sorted(r["log"][5:-4] for r in failed if not r["success"]) and logs
    # serial, in memory: the same numbers
    ref = Trajectory.load(traj_dir / "wig.npz")
    mem = run_sweep(vehicle, {"wig": ref}, ["open_loop", "tvlqr"], parse_grid(GRID), seeds=4,
                    settings=RunSettings(goal_tolerance=0.05))
    assert mem["cells"] == doc["cells"]
    # a resume of a finished sweep runs nothing and writes the same numbers
    capsys.readouterr()
    assert cli_main(argv + ["--resume"]) == 0
    assert "26 of 26 runs already done, 0 to run" in capsys.readouterr().err
    assert json.loads((out / "sweep.json").read_text())["cells"] == doc["cells"]


def test_sweep_refuses_scenarios_and_bad_grid(traj_dir, tmp_path, capsys):
    base = ["sweep", "--maneuvers", "wig", "--trajectories", str(traj_dir), "--out", str(tmp_path / "x"), "--quiet"]
    assert cli_main(base + ["--scenarios", "nominal"]) == 2
    assert cli_main(base + ["--grid", "mismatch=2"]) == 2
    assert "mismatch must be below 1" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_sweep_json_lists_the_skips_made_before_it(vehicle, tmp_path):
    """Maneuvers whose planning failed (the command line's ``failed``) are in the file itself."""
    before = [{"maneuver": "helix", "controller": "", "reason": "planning failed: Infeasible_Problem_Detected"}]
    out = tmp_path / "sw"
    out.mkdir()
    doc = run_sweep(vehicle, {"wig": smooth_reference(vehicle, 1.5)}, ["open_loop"], {"mismatch": [0.0]}, seeds=1,
                    settings=RunSettings(figures="none", keep_logs="none"), out=out, skipped=before)
    assert doc["skipped"][:1] == before
    assert json.loads((out / "sweep.json").read_text())["skipped"][:1] == before


def test_a_sweep_given_integers_is_the_command_lines_sweep_and_resumes_it(vehicle, tmp_path, capsys):
    """``{"mismatch": [0]}`` and ``--grid mismatch=0`` are one sweep: the same fingerprint, so
    either resumes the other; a grid of non-numbers is refused by name."""
    out = tmp_path / "sw"
    out.mkdir()
    refs = {"wig": smooth_reference(vehicle, 1.0)}
    settings = RunSettings(figures="none", keep_logs="none")
    first = run_sweep(vehicle, refs, ["open_loop"], {"mismatch": [0]}, seeds=1, settings=settings, out=out)
    assert first["grid"] == {"mismatch": [0.0]}
    again = run_sweep(vehicle, refs, ["open_loop"], parse_grid(["mismatch=0"]), seeds=1, settings=settings, out=out,
                      resume=True)
    assert "1 of 1 runs already done" in capsys.readouterr().err
    assert again["cells"] == first["cells"]
    with pytest.raises(ValueError, match=r"grid mismatch: values must be a list of numbers, got \['a'\]"):
        run_sweep(vehicle, refs, ["open_loop"], {"mismatch": ["a"]}, seeds=1, settings=settings)


def test_resume_names_a_setting_that_changed_from_an_integer_to_a_float():
    from deepleng_ctrl.studies.campaign import _settings_diff

    assert _settings_diff({"grid": {"m": [0, 1]}}, {"grid": {"m": [0.0, 1.0]}}) == ["grid.m ([0, 1] there, [0.0, 1.0] now)"]
    assert _settings_diff({"a": {"b": 1.0}}, {"a": {"b": 1.0}}) == []
