"""Maneuvers as data: built-ins, the TOML loader and its errors, trims, concatenation."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from deepleng_ctrl.planning.maneuvers import (
    BUILTIN_MANEUVERS,
    Goal,
    Maneuver,
    ManeuverLimits,
    Weights,
    concatenate_quarters,
    cruise_trim,
    load_maneuver,
    maneuver_from_dict,
    pole_balancing,
    quarter_helix,
    steep_elevation,
    steep_elevation_rest,
)
from deepleng_ctrl.rotations import elevation, quat_to_rpy, rpy_to_quat
from deepleng_ctrl.trajectory import Trajectory

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "maneuver_example.toml"


def _minimal(**extra) -> dict:
    data = {"name": "m", "goal": {"position": [1.0, 0.0, 0.0]}}
    data.update(extra)
    return data


def test_builtins_are_consistent():
    for name in BUILTIN_MANEUVERS:
        m = load_maneuver(name)
        assert m.name == name
        assert m.x0.shape == (17,) and abs(np.linalg.norm(m.x0[3:7]) - 1.0) < 1e-12
        assert m.knots >= 3 and 0.0 < m.h_min <= m.h_max
        assert m.goal.trim
    pole = load_maneuver("pole_balancing")
    assert math.isclose(float(elevation(pole.goal.quaternion)), math.pi / 2, abs_tol=1e-12)
    assert pole.goal.position is None and pole.goal.linear_velocity is None  # "hold" = steady climb
    helix = load_maneuver("quarter_helix")
    # ends in the start's cruise, turned +90 deg about world z (a left turn)
    np.testing.assert_allclose(helix.goal.linear_velocity, helix.x0[9:12])
    np.testing.assert_allclose(quat_to_rpy(helix.goal.quaternion), [0.0, 0.0, math.pi / 2], atol=1e-12)
    assert helix.goal.position[0] > 0 and helix.goal.position[1] > 0 and helix.goal.position[2] < 0
    steep = load_maneuver("steep_elevation_rest")  # rest to rest (not monotonic)
    assert steep.box_lower is not None and np.all(np.abs(steep.box_lower[:2]) <= 3.0)
    assert steep.goal.position[2] == 5.0 and np.all(steep.goal.linear_velocity == 0.0)  # rest to rest
    assert not steep.monotonic_climb and steep.initial_guess == "interpolate"
    mono = load_maneuver("steep_elevation")
    assert mono.name == "steep_elevation" and steep.name == "steep_elevation_rest"
    assert np.all(mono.box_lower[:2] == steep.box_lower[:2]) and np.all(mono.box_upper[:2] == -mono.box_lower[:2])
    assert mono.box_upper[2] == np.inf
    # monotonic climb from rest, ending at z = 5 m in a steady climb (x, y, velocity free)
    assert mono.monotonic_climb and mono.initial_guess == "tail_first"
    assert mono.goal.height == 5.0 and mono.goal.position is None and mono.goal.linear_velocity is None
    assert mono.goal.trim and np.all(mono.goal.angular_velocity == 0.0)
    assert mono.goal.tangent_mask()[2] and not mono.goal.tangent_mask()[:2].any()
    np.testing.assert_allclose(mono.x0[9:], 0.0)  # from rest
    with pytest.raises(ValueError, match="goal.height"):
        Goal(position=(0.0, 0.0, 1.0), height=1.0)
    with pytest.raises(ValueError, match="initial_guess"):
        mono.replace(initial_guess="straight")
    toml = maneuver_from_dict({"name": "up", "goal": {"height": 2.0, "trim": False}, "target": [0.0, 0.0, 2.0],
                               "initial_guess": "tail_first",
                               "monotonic_climb": True})
    assert toml.goal.height == 2.0 and toml.initial_guess == "tail_first" and toml.monotonic_climb
    with pytest.raises(ValueError, match="unknown field"):
        maneuver_from_dict({"name": "up", "start": {"height": 2.0}})


def test_goal_tangent_mask():
    g = Goal(position=(0, 0, 1), quaternion=(0, 0, 0, 1), thruster_rates=(0, 0))
    mask = g.tangent_mask()
    assert mask[:6].all() and not mask[6:14].any() and mask[14:].all()


def test_cruise_trim_matches_surge_damping(vehicle):
    x, u = cruise_trim(vehicle, 1.0)
    d_lin = vehicle.hydro.linear_damping[0, 0]
    d_quad = vehicle.hydro.quadratic_damping[0]
    assert math.isclose(u[0], d_lin * 1.0 + d_quad * 1.0, rel_tol=1e-9)
    np.testing.assert_allclose(vehicle.acceleration(x[:9], x[9:], u), 0.0, atol=1e-9)
    x, u = cruise_trim(vehicle, -0.5)  # backwards cruise needs negative thrust
    assert u[0] < 0.0
    with pytest.raises(ValueError, match="outside the limits"):
        cruise_trim(vehicle, 3.0)
    with pytest.raises(ValueError, match="no straight cruise trim"):
        cruise_trim(vehicle, 1.0, quaternion=rpy_to_quat(0.0, 0.5, 0.0))


def test_limits_resolve(vehicle):
    lim = ManeuverLimits(thrust=(-100.0, 100.0)).resolve(vehicle.limits)
    assert lim.thrust == (-100.0, 100.0)
    np.testing.assert_array_equal(lim.rate, vehicle.limits.rate)
    with pytest.raises(ValueError, match="min < max"):
        ManeuverLimits(thrust=(5.0, 1.0))
    with pytest.raises(ValueError, match="lower < upper"):
        ManeuverLimits(angle_lower=(0.1, 0.1), angle_upper=(0.0, 0.2)).resolve(vehicle.limits)


def test_example_toml_plans_as_its_comments_say(tmp_path):
    """The README's example: planned with its own scheme, then refined with trapezoidal
    from that plan (the commands in the file's comments)."""
    from deepleng_ctrl.cli import main

    euler, trap = tmp_path / "turn_euler.npz", tmp_path / "turn.npz"
    assert main(["plan", str(EXAMPLE), "--out", str(euler), "--quiet"]) == 0
    assert main(["plan", str(EXAMPLE), "--scheme", "trapezoidal", "--warm-start", str(euler), "--out", str(trap),
                 "--quiet"]) == 0
    for path, scheme in ((euler, "implicit_euler"), (trap, "trapezoidal")):
        t = Trajectory.load(path)
        assert t.metadata["solver_status"] == "Solve_Succeeded" and t.metadata["scheme"] == scheme
        np.testing.assert_allclose(t.x[-1, :3], [5.66, 2.34, -1.0], atol=1e-6)


def test_example_toml_loads_and_converts_degrees():
    m = load_maneuver(EXAMPLE)
    assert m.name == "gentle_left_turn" and m.knots == 30 and m.scheme == "implicit_euler"
    np.testing.assert_allclose(m.goal.quaternion, rpy_to_quat(0.0, 0.0, math.radians(45.0)), atol=1e-15)
    np.testing.assert_allclose(m.x0[9:12], [1.0, 0.0, 0.0])
    assert m.box_upper[2] == np.inf
    np.testing.assert_allclose(m.weights.input, [1e-3, 10.0, 10.0])
    # elevation_deg is nose-up: a positive value must give a positive elevation
    m2 = maneuver_from_dict(_minimal(goal={"position": [1, 0, 0], "elevation_deg": 30.0}))
    assert math.isclose(float(elevation(m2.goal.quaternion)), math.radians(30.0), abs_tol=1e-12)


@pytest.mark.parametrize("data, match", [
    ({"goal": {"position": [1, 0, 0]}}, "missing required field 'name'"),
    (_minimal(colour="red"), r"unknown field\(s\) \['colour'\]"),
    (_minimal(goal={"position": [1, 0, 0], "speed": 1.0}), r"\[goal\]: unknown field"),
    (_minimal(weights={"positon": 1.0}), r"\[weights\]: unknown field"),
    (_minimal(goal={"position": [1, 0]}), r"goal\]\.position must have shape \(3,\)"),
    (_minimal(goal={"position": [1, float("nan"), 0]}), "NaN"),
    (_minimal(start={"quaternion": [0, 0, 0, 2]}), "unit quaternion"),
    (_minimal(start={"quaternion": [0, 0, 0, 1], "heading_deg": 10.0}), "either quaternion or"),
    (_minimal(scheme="rk4"), "scheme must be one of"),
    (_minimal(h_min=0.5, h_max=0.1), "h_min"),
    (_minimal(knots=2), "knots must be an integer >= 3"),
    (_minimal(box={"lower": [1, 1, 1], "upper": [0, 2, 2]}), "box.lower must be < box.upper"),
    (_minimal(box={"lower": [1, 1, 1], "upper": [2, 2, 2]}), "outside the box"),
    (_minimal(box={"lower": [-1, -1, -1]}), "needs both"),
    (_minimal(goal={"position": [1, 0, 0], "trim": "yes"}), "true or false"),
    ({"name": "m"}, "target"),
    (_minimal(limits={"thrust": [10, -10]}), "min < max"),
    (_minimal(angle_margin=0.0), r"angle_margin must be in \(0, 1\]"),
    (_minimal(angle_margin=1.2), r"angle_margin must be in \(0, 1\]"),
    (_minimal(thrust_margin=-0.5), r"thrust_margin must be in \(0, 1\]"),
    (_minimal(thrust_margin="lots"), "thrust_margin must be a finite number"),
    (_minimal(weights={"thruster_angle": [1.0]}), r"weights\.thruster_angle must have shape \(2,\)"),
    (_minimal(weights={"thruster_angle": [1.0, -1.0]}), r"weights\.thruster_angle must be >= 0"),
    (_minimal(weights={"final_position": -1.0}), r"weights\.final_position must be a finite number >= 0"),
    (_minimal(weights={"final_position": float("inf")}), r"weights\.final_position must be a finite number"),
    (_minimal(weights={"final_position": [1.0, 2.0]}), r"weights\.final_position must be a finite number"),
])
def test_toml_errors(data, match):
    with pytest.raises(ValueError, match=match):
        maneuver_from_dict(data)


def test_toml_file_errors(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n[goal]\nposition = [1, 0, 0]\nvelocity = [1, 0, 0]\n')
    with pytest.raises(ValueError, match=r"bad\.toml: \[goal\]: unknown field\(s\) \['velocity'\]"):
        load_maneuver(bad)
    broken = tmp_path / "broken.toml"
    broken.write_text('name = "x\n')
    with pytest.raises(ValueError, match="not valid TOML"):
        load_maneuver(broken)
    nan = tmp_path / "nan.toml"
    nan.write_text('name = "x"\n[goal]\nposition = [1, nan, 0]\n')
    with pytest.raises(ValueError, match="NaN"):
        load_maneuver(nan)
    with pytest.raises(FileNotFoundError):
        load_maneuver(tmp_path / "missing.toml")
    with pytest.raises(ValueError, match="unknown maneuver"):
        load_maneuver("backflip")


def test_maneuver_validation_in_python():
    x0 = np.zeros(17)
    x0[6] = 1.0
    with pytest.raises(ValueError, match="x0 must have shape"):
        Maneuver(name="m", x0=np.zeros(16), goal=Goal(position=(1, 0, 0)))
    with pytest.raises(ValueError, match="unit quaternion"):
        Maneuver(name="m", x0=np.zeros(17), goal=Goal(position=(1, 0, 0)))
    with pytest.raises(ValueError, match="weights.input must be >= 0"):
        Weights(input=(-1.0, 0.0, 0.0))
    m = Maneuver(name="m", x0=x0, goal=Goal(position=(1, 0, 0)))
    assert m.replace(knots=12).knots == 12
    with pytest.raises(ValueError):
        m.replace(knots=1)
    assert m.to_dict()["goal"]["position"] == [1.0, 0.0, 0.0]


@pytest.mark.parametrize("build, match", [
    (lambda: pole_balancing(thrust_limit=-5.0), "pole_balancing: thrust_limit must be a finite number > 0"),
    (lambda: pole_balancing(start_speed=float("nan")), "pole_balancing: start_speed must be"),
    (lambda: quarter_helix(radius=-10.0), "quarter_helix: radius must be a finite number > 0"),
    (lambda: quarter_helix(speed=0.0), "quarter_helix: speed must be a finite number > 0"),
    (lambda: steep_elevation(height=-2.0), "steep_elevation: height must be a finite number > 0"),
    (lambda: steep_elevation(half_width=0.0), "steep_elevation: half_width must be a finite number > 0"),
    (lambda: steep_elevation_rest(height=float("inf")), "steep_elevation_rest: height must be a finite number"),
])
def test_builtin_maneuver_arguments_are_checked_by_name(build, match):
    """A bad argument of a built-in maneuver is named, not a field derived from it."""
    with pytest.raises(ValueError, match=match):
        build()


def test_a_goal_outside_the_box_or_below_a_monotonic_start_is_refused():
    base = steep_elevation_rest()
    with pytest.raises(ValueError, match="goal position .* outside the box"):
        base.replace(goal=Goal(position=(5.6, 0.0, 5.0), quaternion=(0.0, 0.0, 0.0, 1.0)))
    climb = steep_elevation()
    with pytest.raises(ValueError, match="goal height 9.0 m lies outside the box"):
        climb.replace(box_lower=(-3.0, -3.0, -1.0), box_upper=(3.0, 3.0, 8.0), goal=Goal(height=9.0))
    with pytest.raises(ValueError, match="monotonic_climb: the goal height -1.0 m lies below"):
        climb.replace(goal=Goal(height=-1.0))


def test_builtin_maneuver_arguments_that_are_fine():
    assert steep_elevation_rest(height=-2.0).goal.position[2] == -2.0  # rest to rest may dive
    assert pole_balancing(start_speed=0.0, thrust_limit=60.0).limits.thrust[1] == 60.0


def test_margins_and_thruster_angle_weight():
    # per-maneuver tracking margins: None by default, fractions in (0, 1] from Python and TOML
    m = maneuver_from_dict(_minimal(angle_margin=0.7, thrust_margin=0.6, weights={"thruster_angle": [2.0, 3.0]}))
    assert m.angle_margin == 0.7 and m.thrust_margin == 0.6
    np.testing.assert_allclose(m.weights.thruster_angle, [2.0, 3.0])
    d = maneuver_from_dict(_minimal())
    assert d.angle_margin is None and d.thrust_margin is None
    np.testing.assert_allclose(d.weights.thruster_angle, [0.0, 0.0])  # the paper's cost
    assert m.to_dict()["angle_margin"] == 0.7 and m.to_dict()["weights"]["thruster_angle"] == [2.0, 3.0]
    assert m.replace(angle_margin=None).angle_margin is None
    with pytest.raises(ValueError, match="angle_margin"):
        m.replace(angle_margin=1.5)
    with pytest.raises(ValueError, match="thrust_margin"):
        m.replace(thrust_margin=float("nan"))
    # the built-ins that ride their pitch bound plan their tracking references at 0.7
    assert load_maneuver("pole_balancing").angle_margin == 0.7
    assert load_maneuver("steep_elevation_rest").angle_margin == 0.7
    mono = load_maneuver("steep_elevation")
    assert mono.angle_margin is None and np.all(mono.weights.thruster_angle > 0.0)


def test_concatenate_quarters_of_an_exact_turn():
    # an exact steady turn: constant body twist, 90 deg of heading with a descent
    speed, rate, sink = 1.0, 0.1, -0.2
    nu = np.array([speed, 0.0, sink, 0.0, 0.0, rate])
    duration = 0.5 * math.pi / rate
    t = np.linspace(0.0, duration, 21)
    x = np.zeros((t.size, 17))
    for k, tk in enumerate(t):
        x[k, :7] = pin.SE3ToXYZQUAT(pin.exp6(pin.Motion(nu * tk)))
        x[k, 9:15] = nu
    u = np.tile([40.0, 0.0, 0.0], (t.size, 1))
    quarter = Trajectory(t, x, u, metadata={"maneuver": "turn"})
    full = concatenate_quarters(quarter, 4)
    assert full.n == 4 * 20 + 1
    np.testing.assert_allclose(full.t[-1], 4 * duration)
    assert np.all(np.diff(full.t) > 0)
    # after four quarters: back to the start heading, straight below the start (helix axis
    # through (0, speed / rate)), 4 times the quarter's depth change
    np.testing.assert_allclose(full.x[-1, 3:7] * np.sign(full.x[-1, 6]), [0, 0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(full.x[-1, :3], [0.0, 0.0, 4 * sink * duration], atol=1e-9)
    # every copy follows the same exact turn: compare with the analytic pose at the same time
    for k in (25, 47, 66):
        expect = pin.SE3ToXYZQUAT(pin.exp6(pin.Motion(nu * full.t[k])))
        np.testing.assert_allclose(full.x[k, :3], expect[:3], atol=1e-9)
    assert full.metadata["concatenated"] == 4
    bad = Trajectory(t, x, np.tile([40.0, 0.0, 0.0], (t.size, 1)) + np.linspace(0, 1, t.size)[:, None])
    with pytest.raises(ValueError, match="cannot be concatenated"):
        concatenate_quarters(bad, 2)
    with pytest.raises(ValueError, match="n must be"):
        concatenate_quarters(quarter, 0)


def test_final_position_weight():
    # 0 by default (the current cost), from Python and TOML, validated by name
    assert Weights().final_position == 0.0
    assert maneuver_from_dict(_minimal()).weights.final_position == 0.0
    m = maneuver_from_dict(_minimal(weights={"final_position": 25.0}))
    assert m.weights.final_position == 25.0 and m.to_dict()["weights"]["final_position"] == 25.0
    with pytest.raises(ValueError, match="weights.final_position must be a finite number >= 0"):
        Weights(final_position=-0.1)
    with pytest.raises(ValueError, match="weights.final_position must be a finite number"):
        Weights(final_position=True)
    # a fixed time step (h_min == h_max) is a valid maneuver
    assert m.replace(h_min=0.1, h_max=0.1).h_min == 0.1


def test_thrust_schedule_validation():
    from deepleng_ctrl.planning.maneuvers import ManeuverLimits, check_thrust_schedule, pole_balancing, thrust_limit_at

    sched = check_thrust_schedule([[5, 45], [8.0, 30.0]])
    assert sched == ((5.0, 45.0), (8.0, 30.0))
    assert thrust_limit_at(sched, 4.9) is None and thrust_limit_at(sched, 5.0) == 45.0
    assert thrust_limit_at(sched, 9.0) == 30.0 and thrust_limit_at(None, 9.0) is None
    for bad in ([(5.0, 45.0), (4.0, 30.0)], [(5.0, 0.0)], [(-1.0, 45.0)], [(5.0,)], "x", []):
        with pytest.raises(ValueError, match="limits.thrust_schedule"):
            ManeuverLimits(thrust_schedule=bad)
    man = pole_balancing()
    with pytest.raises(ValueError, match="fixed time step"):
        man.replace(limits=ManeuverLimits(thrust_schedule=((1.0, 40.0),)))
    fixed = man.replace(h_min=0.3, h_max=0.3, limits=ManeuverLimits(thrust_schedule=((1.0, 40.0),)))
    assert fixed.limits.thrust_schedule == ((1.0, 40.0),)
