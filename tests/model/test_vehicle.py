"""Loading the vehicle, its default parameters, and bad input."""

from __future__ import annotations

import dataclasses
import re
import subprocess
import sys

import numpy as np
import pytest

from deepleng_ctrl import default_urdf_path, load_vehicle
from deepleng_ctrl.model.vehicle import Vehicle


@pytest.fixture(scope="module")
def urdf_text():
    return default_urdf_path().read_text()


def load_text(tmp_path, text):
    path = tmp_path / "v.urdf"
    path.write_text(text)
    return load_vehicle(path)


def test_default_vehicle(vehicle):
    assert (vehicle.nq, vehicle.nv, vehicle.nx, vehicle.ndx, vehicle.nu) == (9, 8, 17, 16, 3)
    assert vehicle.model.nq == 9 and vehicle.model.nv == 8
    names = list(vehicle.model.names)
    assert names == ["universe", "root_joint", "thruster_yaw", "thruster_pitch"]
    assert vehicle.mass == pytest.approx(116.0)
    # neutrally buoyant and trimmed: CG straight below CB, 10 mm
    assert vehicle.hydro.buoyancy == pytest.approx(vehicle.weight, rel=1e-12)
    cg = vehicle.center_of_gravity()
    assert abs(cg[0] - vehicle.hydro.center_of_buoyancy[0]) < 1e-9
    assert cg[2] == pytest.approx(-0.010, abs=1e-9)
    assert np.allclose(np.diag(vehicle.hydro.added_mass), [2.35, 122, 122, 0.34, 51.4, 51.4])
    assert vehicle.limits.thrust == (-70.0, 70.0)
    assert np.allclose(vehicle.limits.angle_upper, np.radians(30.0))
    assert np.allclose(vehicle.limits.rate, 1.43)
    x = vehicle.neutral_state()
    assert x.shape == (17,) and x[6] == 1.0 and np.count_nonzero(x) == 1
    # the trim holds for every thruster angle (the gimbal's mass sits on the pivot)
    for psi, phi in [(0.4, 0.0), (-0.3, 0.5)]:
        assert np.allclose(vehicle.center_of_gravity(vehicle.make_state(thruster=(psi, phi))[:9]), cg)


def test_packaged_urdf_found_from_an_installed_package(tmp_path):
    """default_urdf_path() does not depend on the repository layout: it is package data."""
    code = ("import deepleng_ctrl, pathlib; p = deepleng_ctrl.default_urdf_path(); "
            "assert p.is_file() and p.parent.name == 'data', p; print(p)")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr


def test_full_matrix_form(tmp_path, urdf_text):
    ma = np.diag([2.35, 122, 122, 0.34, 51.4, 51.4])
    ma[1, 5] = ma[5, 1] = 3.0  # sway-yaw coupling
    text = urdf_text.replace('<added_mass diag="2.35 122 122 0.34 51.4 51.4"/>',
                             f'<added_mass matrix="{" ".join(map(str, ma.ravel()))}"/>')
    v = load_text(tmp_path, text)
    assert np.array_equal(v.hydro.added_mass, ma)


@pytest.mark.parametrize("edit, message", [
    (lambda t: re.sub(r"<hydrodynamics.*?</hydrodynamics>", "", t, flags=re.S), "no <hydrodynamics>"),
    (lambda t: t.replace('link="hull" fluid_density', 'link="fuselage" fluid_density'), "fuselage"),
    (lambda t: t.replace('<added_mass diag="2.35 122 122 0.34 51.4 51.4"/>', '<added_mass diag="1 2 3"/>'),
     "needs 6 numbers"),
    (lambda t: t.replace('<linear_damping diag="30 80 80 5 200 200"/>', ""), "missing <linear_damping>"),
    (lambda t: t.replace('<quadratic_damping diag="13.3', '<quadratic_damping diag="nan'), "non-finite"),
    (lambda t: t.replace('<quadratic_damping diag="13.3', '<quadratic_damping diag="-13.3'), ">= 0"),
    (lambda t: t.replace('<quadratic_damping diag="13.3', '<quadratic_damping diag="abc'), "not a list of numbers"),
    (lambda t: t.replace('volume="0.11284046692607"', ""), "volume"),
    (lambda t: t.replace('fluid_density="1028.0"', 'fluid_density="-1"'), "fluid_density"),
    (lambda t: t.replace('<center_of_buoyancy xyz="0 0 0"/>', '<center_of_buoyancy xyz="0 0"/>'),
     "center_of_buoyancy"),
    (lambda t: t.replace('<linear_damping diag="30 80 80 5 200 200"/>',
                         '<linear_damping diag="30 80 80 5 200 200" matrix="1"/>'), "exactly one of"),
    (lambda t: t.replace('<added_mass diag="2.35 122 122 0.34 51.4 51.4"/>',
                         '<added_mass diag="2.35 -122 122 0.34 51.4 51.4"/>'), "positive semi-definite"),
    (lambda t: t.replace('<thruster link="thruster"', '<thruster link="propeller"'), "propeller"),
    (lambda t: re.sub(r"<thruster link=.*?/>", "", t), "no <thruster"),
    (lambda t: t.replace('min_thrust="-70.0"', 'min_thrust="80"'), "below max_thrust"),
    (lambda t: t.replace('name="thruster_pitch"', 'name="tilt"'), "thruster_pitch"),
    (lambda t: t.replace('name="thruster_yaw"', 'name="TMP"').replace('name="thruster_pitch"', 'name="thruster_yaw"')
     .replace('name="TMP"', 'name="thruster_pitch"'), "root -> thruster_yaw -> thruster_pitch"),
    (lambda t: t.replace('<mass value="114.5"/>', '<mass value="-114.5"/>'), "must be > 0 [kg]"),
    (lambda t: t.replace('<mass value="0.2"/>', '<mass value="-0.2"/>'), "must be >= 0 [kg]"),
    (lambda t: t.replace('ixx="1.14"', 'ixx="500"'), "principal moments of inertia"),
    (lambda t: t.replace('<thruster link="thruster"', '<thruster link="hull"'),
     "must be carried by the joint 'thruster_pitch'"),
    (lambda t: t.replace('<hydrodynamics link="hull"', '<hydrodynamics link="sonar"').replace(
        "</robot>", '<link name="sonar"/><joint name="sonar_mount" type="fixed"><parent link="hull"/>'
        '<child link="sonar"/><origin xyz="1.2 0 0.1" rpy="0 0 1.57"/></joint></robot>'),
     "must be the free-flyer root link"),
    (lambda t: t.replace("</robot>", ""), "malformed URDF"),
    (lambda t: t.replace("<robot", "<robt").replace("</robot>", "</robt>"), "not a URDF"),
])
def test_bad_urdf_gets_a_clear_error(tmp_path, urdf_text, edit, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        load_text(tmp_path, edit(urdf_text))


def test_missing_file():
    with pytest.raises(FileNotFoundError, match="not found"):
        load_vehicle("/nonexistent/deepleng.urdf")


def test_file_of_the_wrong_format(tmp_path):
    path = tmp_path / "traj.urdf"
    path.write_bytes(b"PK\x03\x04 not xml at all")
    with pytest.raises(ValueError, match="malformed URDF"):
        load_vehicle(path)


def test_bad_arrays_get_clear_errors(vehicle):
    x = vehicle.neutral_state()
    u = np.zeros(3)
    with pytest.raises(ValueError, match=r"shape \(17,\)"):
        vehicle.dynamics(x[:16], u)
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        vehicle.dynamics(x, np.zeros(2))
    bad = x.copy()
    bad[10] = np.nan
    with pytest.raises(ValueError, match="non-finite entries at indices \\[10\\]"):
        vehicle.dynamics(bad, u)
    with pytest.raises(ValueError, match="non-finite"):
        vehicle.acceleration(x[:9], x[9:], np.array([np.inf, 0, 0]))
    bad = x.copy()
    bad[3:7] = [0.0, 0.0, 0.0, 2.0]
    with pytest.raises(ValueError, match="unit norm"):
        vehicle.linearize(bad, u)
    with pytest.raises(ValueError, match="current"):
        vehicle.dynamics(x, u, current=[0.1, 0.2])
    with pytest.raises(ValueError, match="current"):
        vehicle.dynamics(x, u, current=[0.1, np.nan, 0.0])
    with pytest.raises(ValueError, match=r"dx must have shape \(16,\)"):
        vehicle.integrate(x, np.zeros(17))
    with pytest.raises(ValueError, match="quaternion"):
        vehicle.make_state(quaternion=(0, 0, 0, 0))
    # make_state normalizes a quaternion it is given (documented)
    assert np.isclose(np.linalg.norm(vehicle.make_state(quaternion=(0, 0, 1, 1))[3:7]), 1.0)


def test_modified_vehicle_is_independent(vehicle):
    heavy = vehicle.modified(added_mass_scale=1.3, damping_scale=0.7, buoyancy_scale=1.02, com_shift=(0.0, 0.0, -0.01))
    assert np.allclose(heavy.hydro.added_mass, 1.3 * vehicle.hydro.added_mass)
    assert np.allclose(heavy.hydro.quadratic_damping, 0.7 * vehicle.hydro.quadratic_damping)
    assert heavy.hydro.buoyancy == pytest.approx(1.02 * vehicle.hydro.buoyancy)
    assert heavy.center_of_gravity()[2] < vehicle.center_of_gravity()[2] - 0.009
    assert vehicle.center_of_gravity()[2] == pytest.approx(-0.010, abs=1e-9)  # original untouched
    with pytest.raises(ValueError, match="com_shift"):
        vehicle.modified(com_shift=(0.0, 0.0))
    for name, value, says in (("damping_scale", -1.0, ">= 0"), ("added_mass_scale", float("nan"), ">= 0"),
                              ("buoyancy_scale", None, "> 0"), ("buoyancy_scale", 0.0, "> 0"),
                              ("fluid_density", 0.0, r"> 0 \[kg/m\^3\]")):  # the unit: not HydroParams' message
        with pytest.raises(ValueError, match=f"^{name} must be a finite number {says}"):
            vehicle.modified(**{name: value})
    assert np.all(vehicle.modified(added_mass_scale=0.0).hydro.added_mass == 0.0)  # an ablation: allowed


def test_a_massless_gimbal_link_is_a_valid_urdf(tmp_path, urdf_text):
    text = urdf_text.replace('<mass value="0.2"/>', '<mass value="0.0"/>').replace(
        '<inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/>',
        '<inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>')
    v = load_text(tmp_path, text)
    assert v.model.inertias[v.model.getJointId("thruster_yaw")].mass == 0.0
    assert np.all(np.isfinite(v.acceleration(v.neutral_state()[:9], np.zeros(8), np.array([10.0, 0.0, 0.0]))))


def test_hydro_params_are_read_only(vehicle):
    with pytest.raises(ValueError):
        vehicle.hydro.added_mass[0, 0] = 5.0
    assert isinstance(vehicle, Vehicle)
    # the stored arrays are copies: the caller's own arrays stay writable and unshared
    h = vehicle.hydro
    mine = {"center_of_buoyancy": np.array(h.center_of_buoyancy), "added_mass": np.array(h.added_mass),
            "linear_damping": np.array(h.linear_damping), "quadratic_damping": np.array(h.quadratic_damping)}
    params = dataclasses.replace(h, **mine)
    for name, arr in mine.items():
        assert arr.flags.writeable, name
        arr[...] = 0.0
        assert np.array_equal(getattr(params, name), getattr(h, name)), name


def test_impossible_limits_are_refused_by_name(vehicle):
    lim = vehicle.limits
    for kwargs, says in (({"thrust": (10.0, -10.0)}, "thrust"), ({"thrust": (0.0, float("inf"))}, "thrust"),
                         ({"rate": (0.0, 1.0)}, "rate must be > 0"), ({"torque": (1.0, -1.0)}, "torque must be > 0"),
                         ({"angle_lower": (0.6, 0.0)}, "lower < upper"), ({"rate": (1.0,)}, "rate must be 2 numbers")):
        with pytest.raises(ValueError, match=says):
            lim.replace(**kwargs)
    assert np.all(lim.replace(rate=(np.inf, np.inf)).rate == np.inf)  # no limit is a limit
    with pytest.raises(ValueError, match="limits must be a VehicleLimits"):
        vehicle.modified(limits="x")


def test_limits_dict_round_trip_and_malformed_input():
    lim = load_vehicle().limits.replace(thrust=(-50.0, 60.0), rate=(0.5, 0.7))
    d = lim.to_dict()
    assert d["thrust"] == [-50.0, 60.0] and d["rate"] == [0.5, 0.7] and all(type(v) is list for v in d.values())
    back = type(lim).from_dict(d)
    assert back.to_dict() == d and back.thrust == (-50.0, 60.0)
    np.testing.assert_array_equal(back.angle_upper, lim.angle_upper)
    with pytest.raises(ValueError, match="plan metadata is malformed"):
        type(lim).from_dict({"thrust": [1.0]}, "plan metadata")
    with pytest.raises(ValueError, match="limits is malformed"):
        type(lim).from_dict({**d, "thrust": "x"})
