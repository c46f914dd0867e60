"""Trajectory optimization: short-horizon solves of the paper's maneuvers, checked with the
NUMERIC vehicle (not the symbolic model the NLP was built from), infeasibility reporting,
warm starts, files and the ``deepleng plan`` command."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from deepleng_ctrl.cli import main
from deepleng_ctrl.planning.maneuvers import ManeuverLimits, concatenate_quarters, load_maneuver, steep_elevation
from deepleng_ctrl.planning.planner import (
    Planner,
    PlanningError,
    _planner_for,
    plan,
    trim_input,
    validate,
)
from deepleng_ctrl.rotations import elevation, quat_to_rpy
from deepleng_ctrl.trajectory import Trajectory

KNOTS = 20
TOL = 1e-6


def _independent_defects(vehicle, traj, scheme):
    """Transcription defects recomputed here with Vehicle.dynamics/integrate/difference."""
    out = []
    for k in range(traj.n - 1):
        h = traj.t[k + 1] - traj.t[k]
        f1 = vehicle.dynamics(traj.x[k + 1], traj.u[k + 1])
        phi = f1 if scheme == "implicit_euler" else 0.5 * (vehicle.dynamics(traj.x[k], traj.u[k]) + f1)
        out.append(vehicle.difference(traj.x[k + 1], vehicle.integrate(traj.x[k], h * phi)))
    return np.abs(np.array(out)).max()


def _check_plan(vehicle, traj, man, scheme):
    meta = traj.metadata
    assert meta["solver_status"] == "Solve_Succeeded"
    assert meta["scheme"] == scheme and meta["knots"] == traj.n
    assert meta["vehicle_sha256"] == vehicle.urdf_sha256
    rep = meta["validation"]
    assert rep["ok"], rep
    assert rep["defect_max"] < TOL
    assert _independent_defects(vehicle, traj, scheme) < TOL
    assert meta["quat_norm_error_raw"] < 1e-9  # the solver's own quaternions, before normalization
    lim = man.limits.resolve(vehicle.limits)
    slack = 1e-6
    assert np.all(traj.u[:, 0] >= lim.thrust[0] - slack) and np.all(traj.u[:, 0] <= lim.thrust[1] + slack)
    assert np.all(np.abs(traj.u[:, 1:]) <= lim.torque + slack)
    assert np.all(traj.x[:, 7:9] >= lim.angle_lower - slack) and np.all(traj.x[:, 7:9] <= lim.angle_upper + slack)
    assert np.all(np.abs(traj.x[:, 15:17]) <= lim.rate + slack)
    h = np.diff(traj.t)
    assert np.all(h >= man.h_min - 1e-9) and np.all(h <= man.h_max + 1e-9)
    np.testing.assert_allclose(h, h[0], rtol=1e-12)
    np.testing.assert_allclose(traj.x[0], man.x0, atol=1e-9)
    # the last knot is a trim: numeric acceleration zero
    assert np.abs(vehicle.acceleration(traj.x[-1, :9], traj.x[-1, 9:], traj.u[-1])).max() < 1e-6
    return rep


@pytest.fixture(scope="module")
def plans(vehicle):
    out = {}
    for name in ("pole_balancing", "quarter_helix", "steep_elevation_rest"):
        for scheme in ("implicit_euler", "trapezoidal"):
            out[name, scheme] = plan(vehicle, name, knots=KNOTS, scheme=scheme, replay_dt=5e-3)
    for scheme in ("implicit_euler", "trapezoidal"):
        out["steep_monotonic", scheme] = plan(vehicle, "steep_elevation", knots=KNOTS, scheme=scheme,
                                              replay_dt=5e-3)
    return out


@pytest.mark.slow
@pytest.mark.parametrize("scheme", ["implicit_euler", "trapezoidal"])
def test_pole_balancing(vehicle, plans, scheme):
    traj = plans["pole_balancing", scheme]
    man = load_maneuver("pole_balancing")
    _check_plan(vehicle, traj, man, scheme)
    assert math.isclose(float(elevation(traj.x[-1, 3:7])), math.pi / 2, abs_tol=1e-6)
    assert traj.x[-1, 2] > traj.x[0, 2] + 0.5  # climbing
    # holding 90 deg needs a thrust tilt that counters W * BG = 11.4 N m about the pivot
    f, phi = traj.u[-1, 0], traj.x[-1, 8]
    assert f * math.sin(phi) > 0.0
    # the hull is planar (x-z plane): no yaw, no sideways motion
    assert np.abs(traj.x[:, 1]).max() < 1e-6 and np.abs(traj.x[:, 7]).max() < 1e-6


@pytest.mark.slow
@pytest.mark.parametrize("scheme", ["implicit_euler", "trapezoidal"])
def test_quarter_helix(vehicle, plans, scheme):
    traj = plans["quarter_helix", scheme]
    man = load_maneuver("quarter_helix")
    rep = _check_plan(vehicle, traj, man, scheme)
    np.testing.assert_allclose(traj.x[-1, :3], man.goal.position, atol=1e-8)
    np.testing.assert_allclose(quat_to_rpy(traj.x[-1, 3:7]), [0.0, 0.0, math.pi / 2], atol=1e-7)
    np.testing.assert_allclose(traj.x[-1, 9:], traj.x[0, 9:], atol=1e-8)
    assert rep["goal_error"]["position"] < 1e-8
    # quarters concatenate into a helix: four of them end straight below the start
    full = concatenate_quarters(traj, 4, tol=1e-6)
    np.testing.assert_allclose(full.x[-1, :3], [0.0, 0.0, 4 * man.goal.position[2]], atol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("scheme", ["implicit_euler", "trapezoidal"])
def test_steep_elevation_rest(vehicle, plans, scheme):
    traj = plans["steep_elevation_rest", scheme]
    man = load_maneuver("steep_elevation_rest")
    rep = _check_plan(vehicle, traj, man, scheme)
    assert np.all(traj.x[:, :2] >= man.box_lower[:2] - 1e-6) and np.all(traj.x[:, :2] <= man.box_upper[:2] + 1e-6)
    assert rep["bound_violation"]["box"] <= TOL
    np.testing.assert_allclose(traj.x[-1, :3], man.goal.position, atol=1e-8)
    np.testing.assert_allclose(traj.x[-1, 7:], 0.0, atol=1e-8)  # at rest, thruster centred
    assert rep["goal_error"]["orientation"] < 1e-8
    assert traj.x[:, 2].min() > -0.05 and traj.x[:, 2].max() > 0.5 * man.goal.position[2]
    # not monotonic: it overshoots the goal height and sinks back (why monotonic=True exists)
    assert traj.x[:, 2].max() > man.goal.position[2] + 0.05 and np.diff(traj.x[:, 2]).min() < -1e-3


@pytest.mark.slow
@pytest.mark.parametrize("scheme", ["implicit_euler", "trapezoidal"])
def test_steep_elevation_monotonic(vehicle, plans, scheme):
    traj = plans["steep_monotonic", scheme]
    man = steep_elevation(monotonic=True).replace(knots=KNOTS, scheme=scheme)
    rep = _check_plan(vehicle, traj, man, scheme)
    assert np.all(traj.x[:, :2] >= man.box_lower[:2] - 1e-6) and np.all(traj.x[:, :2] <= man.box_upper[:2] + 1e-6)
    assert rep["bound_violation"]["box"] <= TOL
    # monotonic: z non-decreasing at every knot (up to IPOPT's constraint tolerance 1e-9)
    dz = np.diff(traj.x[:, 2])
    assert dz.min() >= -1e-8, dz.min()
    assert rep["bound_violation"]["monotonic_climb"] <= 1e-8
    assert traj.x[-1, 2] == pytest.approx(man.goal.height, abs=1e-8) and rep["goal_error"]["height"] < 1e-8
    # tail-first: the hull ends pitched nose-down, moving backwards (body -x) and upwards
    # under reverse thrust, with the stern force up (f sin(phi) < 0 -> hull-z force -f sin(phi) > 0)
    assert float(elevation(traj.x[-1, 3:7])) < -math.radians(20.0)
    assert traj.x[-1, 9] < -0.3 and traj.u[-1, 0] < 0.0 and traj.u[-1, 0] * math.sin(traj.x[-1, 8]) < 0.0
    assert (traj.x[-1, 2] - traj.x[-2, 2]) / (traj.t[1] - traj.t[0]) > 0.3  # still climbing: a steady climb
    np.testing.assert_allclose(traj.x[-1, 12:15], 0.0, atol=1e-8)
    # planar: no sideways motion, no yaw
    assert np.abs(traj.x[:, 1]).max() < 1e-6 and np.abs(traj.x[:, 7]).max() < 1e-6


@pytest.mark.parametrize("scheme", ["trapezoidal", "implicit_euler"])
def test_steep_elevation_with_tracker_margins(vehicle, scheme):
    """The comparison app plans with 0.75 of the thrust and 0.9 of the thruster angles and
    rates: the monotonic climb must solve with those limits too."""
    man = steep_elevation(monotonic=True)  # default 40 knots
    full = vehicle.limits
    man = man.replace(limits=ManeuverLimits(thrust=np.asarray(full.thrust) * 0.75, angle_lower=full.angle_lower * 0.9,
                                            angle_upper=full.angle_upper * 0.9, rate=full.rate * 0.9),
                      scheme=scheme)
    traj = plan(vehicle, man, replay_dt=None)
    rep = _check_plan(vehicle, traj, man, scheme)
    assert np.diff(traj.x[:, 2]).min() >= -1e-8
    assert np.abs(traj.x[:, :2]).max() <= 3.0 + 1e-6 and rep["bound_violation"]["box"] <= TOL
    assert np.abs(traj.u[:, 0]).max() <= 52.5 + 1e-6
    assert traj.x[-1, 2] == pytest.approx(5.0, abs=1e-8)


def test_trim_input_recovers_cruise(vehicle):
    x = vehicle.make_state(linear_velocity=(1.0, 0.0, 0.0))
    u, resid = trim_input(vehicle, x)
    assert resid < 1e-10
    np.testing.assert_allclose(u, [43.3, 0.0, 0.0], atol=1e-9)
    # a hull pitched at rest is not a trim: the restoring moment turns it
    from deepleng_ctrl.rotations import rpy_to_quat

    _, resid = trim_input(vehicle, vehicle.make_state(quaternion=rpy_to_quat(0.0, 0.3, 0.0)))
    assert resid > 1e-3


def test_impossible_maneuver_raises_planning_error(vehicle):
    man = load_maneuver("steep_elevation").replace(limits=ManeuverLimits(thrust=(-1.0, 1.0)), knots=KNOTS)
    with pytest.raises(PlanningError) as info:
        plan(vehicle, man)
    err = info.value
    assert err.status in ("Infeasible_Problem_Detected", "Restoration_Failed", "Maximum_Iterations_Exceeded")
    assert err.status in str(err)
    assert err.iterations > 0 and err.constraint_violation > 1e-3
    assert err.stats["return_status"] == err.status
    # a start that needs more thrust than allowed is refused before solving, by name
    with pytest.raises(ValueError, match="start trim input"):
        plan(vehicle, load_maneuver("quarter_helix").replace(limits=ManeuverLimits(thrust=(-1.0, 1.0))))


def test_warm_start_and_reuse_without_rebuild(vehicle):
    man = load_maneuver("quarter_helix").replace(knots=KNOTS)
    cold = plan(vehicle, man, replay_dt=None)
    planner = _planner_for(vehicle, man, KNOTS, man.scheme, None, False)
    solver = planner._solver
    warm = plan(vehicle, man, warm_start=cold, replay_dt=None)
    assert planner._solver is solver  # same NLP object: nothing rebuilt
    assert warm.metadata["warm_start"] and warm.metadata["iterations"] < cold.metadata["iterations"]
    assert math.isclose(warm.metadata["cost"], cold.metadata["cost"], rel_tol=1e-5)
    # new numbers (a different depth change) reuse the same NLP and change the result
    deeper = man.replace(goal=man.goal.__class__(**{**man.goal.__dict__, "position": (10.0, 10.0, -4.0)}))
    other = plan(vehicle, deeper, warm_start=cold, replay_dt=None)
    assert _planner_for(vehicle, deeper, KNOTS, man.scheme, None, False)._solver is solver
    np.testing.assert_allclose(other.x[-1, 2], -4.0, atol=1e-8)
    # a warm start from a trajectory with other knots is resampled
    resampled = plan(vehicle, man.replace(knots=17), warm_start=cold, replay_dt=None)
    assert resampled.n == 17 and resampled.metadata["validation"]["defect_max"] < TOL


def test_params_plan_for_the_modified_vehicle_without_a_rebuild(vehicle):
    """Two implementations: a plan with ``params`` on the nominal vehicle's NLP is a solution
    of the NLP built for ``vehicle.modified(**params)`` (warm-started there, that NLP stays
    put; cold, the two may find different local optima); unknown or bad params raise."""
    man = load_maneuver("pole_balancing").replace(knots=KNOTS, start_trim=False)  # a trim of the nominal only
    params = {"added_mass_scale": 0.8, "damping_scale": 1.3, "buoyancy_scale": 1.003}
    mod = vehicle.modified(**params)
    planner = Planner(vehicle, KNOTS, man.scheme, goal_orientation=True)
    mine = planner.solve(man, params=params, replay_dt=1e-3)
    ref = Planner(mod, KNOTS, man.scheme, goal_orientation=True).solve(man, warm_start=mine, replay_dt=None)
    assert mine.metadata["success"] and ref.metadata["success"]
    np.testing.assert_allclose(ref.x, mine.x, atol=1e-6)
    np.testing.assert_allclose(ref.u, mine.u, atol=1e-5)
    assert ref.metadata["cost"] == pytest.approx(mine.metadata["cost"], rel=1e-8)
    assert mine.metadata["params"] == params
    assert mine.metadata["validation"]["defect_max"] < TOL  # validated on the modified vehicle
    nominal = planner.solve(man, replay_dt=None)
    assert np.max(np.abs(nominal.u[:, 0] - mine.u[:, 0])) > 1.0  # the factors matter
    with pytest.raises(ValueError, match="com_shift"):
        planner.solve(man, params={"com_shift": (0.0, 0.0, 0.001)})
    with pytest.raises(ValueError, match="positive factor"):
        planner.solve(man, params={"damping_scale": -1.0})


def test_planner_rejects_other_structure(vehicle):
    planner = Planner(vehicle, 10, "implicit_euler", goal_orientation=True)
    steep = load_maneuver("steep_elevation_rest").replace(knots=10, monotonic_climb=True)
    with pytest.raises(ValueError, match="constraint structure"):
        planner.solve(steep)
    with pytest.raises(ValueError, match="scheme"):
        Planner(vehicle, 10, "rk4")


def test_validate_detects_errors(vehicle, plans):
    traj = plans["quarter_helix", "implicit_euler"]
    x = traj.x.copy()
    x[7, 9] += 0.01  # a velocity kink at one knot
    bad = Trajectory(traj.t, x, traj.u, metadata=traj.metadata)
    rep = validate(vehicle, bad, replay_dt=None)
    assert not rep["ok"] and rep["defect_max"] > 1e-3 and rep["worst_defect_interval"] in (6, 7)
    u = traj.u.copy()
    u[3, 0] = 80.0  # above the 70 N limit
    rep = validate(vehicle, Trajectory(traj.t, traj.x, u, metadata=traj.metadata), replay_dt=None)
    assert rep["bound_violation"]["thrust"] == pytest.approx(10.0) and not rep["ok"]
    with pytest.raises(ValueError, match="scheme"):
        validate(vehicle, traj, scheme="euler")


def test_open_loop_replay_drift_reported(vehicle, plans):
    rep = plans["pole_balancing", "trapezoidal"].metadata["validation"]
    for key in ("replay_final_position_error", "replay_final_attitude_error", "replay_max_position_error"):
        assert key in rep and np.isfinite(rep[key]) and rep[key] >= 0.0


def test_save_load_round_trip(vehicle, plans, tmp_path):
    traj = plans["pole_balancing", "implicit_euler"]
    path = traj.save(tmp_path / "pole.npz")
    back = Trajectory.load(path)
    np.testing.assert_array_equal(back.t, traj.t)
    np.testing.assert_allclose(back.x, traj.x, rtol=0, atol=1e-15)  # quaternions renormalized on load
    np.testing.assert_array_equal(back.u, traj.u)
    np.testing.assert_array_equal(back.extra["acceleration"], traj.extra["acceleration"])
    for key in ("maneuver", "solver_status", "iterations", "solve_time", "cost", "scheme", "knots",
                "vehicle_sha256", "validation"):
        assert back.metadata[key] == traj.metadata[key]
    with pytest.raises(FileExistsError):
        traj.save(path)


def test_plot_written_atomically(plans, tmp_path):
    from deepleng_ctrl.viz.figures import plot_trajectory

    ref = plans["quarter_helix", "implicit_euler"]
    run = plans["quarter_helix", "trapezoidal"]
    fig = plot_trajectory(run, tmp_path / "f.png", reference=ref)
    assert len(fig.axes) == 4 and (tmp_path / "f.png").read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(FileExistsError):
        plot_trajectory(run, tmp_path / "f.png")
    with pytest.raises(ValueError, match="png"):
        plot_trajectory(run, tmp_path / "f.jpg")
    (tmp_path / "out.d").mkdir()
    with pytest.raises(ValueError, match="must end in .png"):  # no suffix: refused, not a silent PNG
        plot_trajectory(run, tmp_path / "out.d" / "fig")
    plot_trajectory(run, tmp_path / "out.d" / "FIG.PDF")
    assert (tmp_path / "out.d" / "FIG.PDF").read_bytes()[:4] == b"%PDF"
    # both joints' stops drawn in the thruster-angle panel (dotted lines)
    lim = run.metadata["limits"]
    bounds = np.unique(np.degrees(np.r_[lim["angle_lower"], lim["angle_upper"]]))
    dotted = sorted(ln.get_ydata()[0] for ln in fig.axes[2].get_lines() if ln.get_linestyle() == ":")
    np.testing.assert_allclose(dotted, bounds)


def test_cli_plan(tmp_path, capsys):
    out = tmp_path / "helix.npz"
    fig = tmp_path / "helix.png"
    rc = main(["plan", "quarter_helix", "--out", str(out), "--knots", "20", "--quiet", "--no-replay",
               "--plot", str(fig)])
    assert rc == 0 and out.is_file() and fig.is_file()
    text = capsys.readouterr().out
    assert "Solve_Succeeded" in text and "validation" in text and "defects" in text
    assert Trajectory.load(out).n == 20
    before = out.read_bytes()
    # refuses to overwrite without --force, before any solving
    assert main(["plan", "quarter_helix", "--out", str(out), "--knots", "20", "--quiet"]) == 2
    assert "exists" in capsys.readouterr().err and out.read_bytes() == before
    assert main(["plan", "quarter_helix", "--out", str(out), "--knots", "20", "--quiet", "--no-replay",
                 "--force"]) == 0
    # a helix of four quarters
    helix = tmp_path / "helix4.npz"
    assert main(["plan", "quarter_helix", "--out", str(helix), "--knots", "20", "--quiet", "--no-replay",
                 "--repeat", "4"]) == 0
    full = Trajectory.load(helix)
    assert full.n == 4 * 19 + 1 and full.metadata["concatenated"] == 4
    np.testing.assert_allclose(full.x[-1, :3], [0.0, 0.0, -12.0], atol=1e-6)
    assert main(["plan", "pole_balancing", "--out", str(tmp_path / "p.npz"), "--knots", "20", "--quiet",
                 "--no-replay", "--repeat", "2"]) == 2  # does not end in its start state
    assert not (tmp_path / "p.npz").exists()
    # outputs checked before any solving, the messages naming which file
    assert main(["plan", "quarter_helix", "--out", str(tmp_path / "nowhere" / "h.npz"), "--quiet"]) == 2
    assert "for the output file does not exist" in capsys.readouterr().err
    (tmp_path / "d.png").mkdir()
    assert main(["plan", "quarter_helix", "--out", str(tmp_path / "h2.npz"), "--plot", str(tmp_path / "d.png"),
                 "--quiet"]) == 2  # said whether or not --force is given
    assert f"figure {tmp_path / 'd.png'} is a directory" in capsys.readouterr().err
    assert not (tmp_path / "h2.npz").exists()
    (tmp_path / "afile").write_text("x")  # a figure "folder" that is a file: refused before solving
    assert main(["plan", "quarter_helix", "--out", str(tmp_path / "h3.npz"), "--plot",
                 str(tmp_path / "afile" / "f.png"), "--force", "--quiet"]) == 2
    assert f"folder {tmp_path / 'afile'} for the figure is a file, not a folder" in capsys.readouterr().err
    assert not (tmp_path / "h3.npz").exists()
    # unknown maneuver, bad knots
    assert main(["plan", "backflip", "--out", str(tmp_path / "x.npz")]) == 2
    assert main(["plan", "quarter_helix", "--out", str(tmp_path / "x.npz"), "--knots", "2"]) == 2


def test_fixed_thruster_values_outside_the_limits_are_refused(vehicle):
    """The NLP fixes the start's and the goal's thruster angles and rates at a knot, which
    would override the limits there: such values are refused before any solve."""
    base = load_maneuver("quarter_helix").replace(knots=12)
    x0 = base.x0.copy()
    x0[7] = 0.6  # the thruster-angle limit is 30 deg (0.524 rad)
    with pytest.raises(ValueError, match="the start's thruster angles"):
        plan(vehicle, base.replace(x0=x0))
    x0 = base.x0.copy()
    x0[16] = 50.0
    with pytest.raises(ValueError, match="the start's thruster rates"):
        plan(vehicle, base.replace(x0=x0))
    goal = dataclasses.replace(base.goal, thruster=(0.0, -0.6))
    with pytest.raises(ValueError, match="the goal's thruster angles"):
        plan(vehicle, base.replace(goal=goal))


def test_cli_plan_outputs_whole_or_neither(tmp_path, monkeypatch):
    """If the trajectory cannot be written after the figure was, the figure is put back: removed
    if it is new, its old bytes restored if ``--force`` replaced it; the old trajectory stays."""
    from deepleng_ctrl.cli.plan import _write_outputs

    traj = Trajectory(np.array([0.0, 1.0]), np.tile(np.r_[np.zeros(6), 1.0, np.zeros(10)], (2, 1)), np.zeros((2, 3)))
    out, fig = tmp_path / "t.npz", tmp_path / "t.png"
    _write_outputs(traj, out, fig, b"new figure", False)
    assert fig.read_bytes() == b"new figure" and Trajectory.load(out).n == 2

    def fail(self, path, *, overwrite=False):
        raise OSError("disk full")

    monkeypatch.setattr(Trajectory, "save", fail)
    old_traj = out.read_bytes()
    with pytest.raises(OSError, match="disk full"):
        _write_outputs(traj, out, fig, b"newer figure", True)
    assert fig.read_bytes() == b"new figure" and out.read_bytes() == old_traj
    fresh = tmp_path / "fresh.png"
    with pytest.raises(OSError, match="disk full"):
        _write_outputs(traj, tmp_path / "u.npz", fresh, b"figure", False)
    assert not fresh.exists() and not (tmp_path / "u.npz").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.npz", "t.png"]  # no temporary files left


def test_cli_infeasible_writes_nothing(tmp_path, capsys):
    toml = tmp_path / "weak.toml"
    toml.write_text('name = "weak_climb"\nknots = 12\n[goal]\nposition = [0.0, 0.0, 5.0]\n'
                    'linear_velocity = [0.0, 0.0, 0.0]\nangular_velocity = [0.0, 0.0, 0.0]\n'
                    'elevation_deg = 90.0\n[limits]\nthrust = [-1.0, 1.0]\n')
    out, fig = tmp_path / "t.npz", tmp_path / "t.png"
    rc = main(["plan", str(toml), "--out", str(out), "--plot", str(fig), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "IPOPT status" in err and "no output written" in err
    assert not out.exists() and not fig.exists()
    assert [p.name for p in tmp_path.iterdir()] == ["weak.toml"]  # no temporary files left


def test_monotonic_climb_constraint(vehicle):
    # a climbing quarter helix dips a few mm without the constraint and must not with it
    free = plan(vehicle, load_maneuver("quarter_helix").replace(knots=KNOTS), replay_dt=None)
    from deepleng_ctrl.planning.maneuvers import quarter_helix

    up = quarter_helix(depth_change=3.0, knots=KNOTS)
    dipping = plan(vehicle, up, replay_dt=None)
    assert np.diff(dipping.x[:, 2]).min() < -1e-4
    mono = plan(vehicle, up.replace(monotonic_climb=True), replay_dt=None)
    assert np.diff(mono.x[:, 2]).min() > -1e-7
    rep = mono.metadata["validation"]
    assert rep["ok"] and rep["bound_violation"]["monotonic_climb"] < 1e-7
    assert free.metadata["validation"]["ok"]


def test_plan_with_current(vehicle):
    # swing up from cruise in a 0.2 m/s current along +x: the start trim needs less thrust
    # (relative speed 0.8 m/s), and the defects vanish only with the same current in the check
    current = np.array([0.2, 0.0, 0.0])
    man = load_maneuver("pole_balancing").replace(knots=KNOTS, current=current)
    traj = plan(vehicle, man, replay_dt=None)
    d_lin, d_quad = vehicle.hydro.linear_damping[0, 0], vehicle.hydro.quadratic_damping[0]
    assert traj.u[0, 0] == pytest.approx(d_lin * 0.8 + d_quad * 0.64, rel=1e-6)
    rep = traj.metadata["validation"]
    assert rep["ok"] and rep["defect_max"] < TOL
    assert traj.metadata["current"] == current.tolist()
    still = validate(vehicle, traj, current=np.zeros(3), replay_dt=None)
    assert still["defect_max"] > 1e-3
    # a turn that ends across the current cannot end in the start's cruise trim
    with pytest.raises(ValueError, match="goal state is not a trim"):
        plan(vehicle, load_maneuver("quarter_helix").replace(knots=KNOTS, current=current))


def test_thruster_angle_weight_keeps_the_pitch_off_its_bound(vehicle):
    """Weights.thruster_angle adds w / N sum_k (psi_k^2, phi_k^2) to the cost: reported as its
    own cost term, zero by default (the paper's cost), and a positive weight trades thrust
    for angle, so the plan spends less of the pitch range."""
    from deepleng_ctrl.planning.maneuvers import Weights

    base = load_maneuver("pole_balancing").replace(knots=KNOTS, scheme="trapezoidal")
    plain = plan(vehicle, base, replay_dt=None)
    assert plain.metadata["cost_terms"]["thruster_angle"] == 0.0
    w = np.array([30.0, 200.0])
    man = base.replace(weights=Weights(position=1.0, duration=0.1, thruster_angle=w))
    traj = plan(vehicle, man, replay_dt=None)
    _check_plan(vehicle, traj, man, "trapezoidal")
    expected = float(np.sum(w * traj.x[:, 7:9] ** 2)) / traj.n
    assert traj.metadata["cost_terms"]["thruster_angle"] == pytest.approx(expected, rel=1e-9)
    assert expected > 0.0
    assert np.mean(traj.x[:, 8] ** 2) < 0.9 * np.mean(plain.x[:, 8] ** 2)
    bound = vehicle.limits.angle_upper[1]
    assert np.mean(np.abs(traj.x[:, 8]) > bound - 1e-4) < np.mean(np.abs(plain.x[:, 8]) > bound - 1e-4)


def test_final_position_weight_pulls_the_last_knot_to_the_target(vehicle):
    """Weights.final_position adds w_f |p_{N-1} - target|^2: its own cost term (zero by
    default), and a positive weight ends the plan closer to the target than the knot-averaged
    position cost alone, at a fixed time step (h_min == h_max) as the reachability oracle uses."""
    from deepleng_ctrl.planning.maneuvers import Weights

    free = plan(vehicle, load_maneuver("pole_balancing").replace(knots=KNOTS, scheme="trapezoidal"), replay_dt=None)
    h = 1.1 * free.metadata["h"]  # a fixed step, not the optimal one
    base = load_maneuver("pole_balancing").replace(
        knots=KNOTS, scheme="trapezoidal", h_min=h, h_max=h)
    plain = plan(vehicle, base, warm_start=free, replay_dt=None)
    np.testing.assert_allclose(np.diff(plain.t), h, rtol=1e-12)  # the step is fixed
    assert plain.metadata["cost_terms"]["final_position"] == 0.0
    miss_plain = float(np.linalg.norm(plain.x[-1, :3] - base.target))
    man = base.replace(weights=Weights(position=1.0, duration=0.1, final_position=50.0))
    traj = plan(vehicle, man, warm_start=plain, replay_dt=None)
    assert traj.metadata["solver_status"] == "Solve_Succeeded" and traj.metadata["validation"]["ok"]
    miss = float(np.linalg.norm(traj.x[-1, :3] - man.target))
    expected = 50.0 * float(np.sum((traj.x[-1, :3] - man.target) ** 2))
    assert traj.metadata["cost_terms"]["final_position"] == pytest.approx(expected, rel=1e-9)
    assert miss_plain > 1.0 and miss < 0.8 * miss_plain, (miss_plain, miss)  # measured 5.54 -> 3.20 m
    assert traj.metadata["cost"] == pytest.approx(sum(traj.metadata["cost_terms"].values()), rel=1e-9)


def test_failed_solve_can_return_the_last_iterate(vehicle):
    """raise_on_failure=False: IPOPT's last iterate with its status instead of PlanningError."""
    man = load_maneuver("quarter_helix").replace(knots=KNOTS)
    with pytest.raises(PlanningError):
        plan(vehicle, man, ipopt_options={"max_iter": 3}, replay_dt=None)
    traj = plan(vehicle, man, ipopt_options={"max_iter": 3}, replay_dt=None, raise_on_failure=False)
    meta = traj.metadata
    assert meta["success"] is False and meta["solver_status"] == "Maximum_Iterations_Exceeded"
    assert meta["iterations"] == 3 and meta["constraint_violation"] > 1e-6
    assert meta["solver_status"] in meta["message"]
    assert not meta["validation"]["ok"]
    np.testing.assert_allclose(np.linalg.norm(traj.x[:, 3:7], axis=1), 1.0, atol=1e-12)
