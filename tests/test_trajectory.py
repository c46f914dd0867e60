"""Trajectory container: interpolation, the trim continuation, the .npz format, safe files."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from deepleng_ctrl.io import FileFormatError, atomic_write_json, atomic_write_text, json_ready, save_npz
from deepleng_ctrl.rotations import quat_from_axis_angle, quat_to_matrix
from deepleng_ctrl.trajectory import Trajectory


def straight_line(vehicle, n=5, speed=1.0, yaw_rate=0.0):
    t = np.linspace(0.0, 2.0, n)
    x = np.zeros((n, 17))
    for k, tk in enumerate(t):
        x[k] = vehicle.make_state(position=(speed * tk, 0.0, 0.0),
                                 quaternion=quat_from_axis_angle([0, 0, 1], yaw_rate * tk),
                                 linear_velocity=(speed, 0.0, 0.0), angular_velocity=(0.0, 0.0, yaw_rate))
    u = np.tile([40.0, 0.0, 0.0], (n, 1))
    return Trajectory(t, x, u, metadata={"maneuver": "line"})


def test_interpolation(vehicle):
    traj = straight_line(vehicle, yaw_rate=0.4)
    mid = traj.state(0.25)
    assert mid[0] == pytest.approx(0.25)
    # slerp: the yaw halfway between knots, unit norm
    r = quat_to_matrix(mid[3:7])
    assert np.arctan2(r[1, 0], r[0, 0]) == pytest.approx(0.4 * 0.25, abs=1e-12)
    assert np.linalg.norm(mid[3:7]) == pytest.approx(1.0, abs=1e-12)
    assert np.array_equal(traj.state(-1.0), traj.x[0])
    assert np.array_equal(traj.input(0.3), [40.0, 0.0, 0.0])
    states, inputs = traj.sample([0.0, 1.0, 2.0])
    assert states.shape == (3, 17) and inputs.shape == (3, 3)


def test_position_is_the_states_position_everywhere(vehicle):
    """``position(t)`` (the control step's cheap path) equals ``state(t)[:3]`` before, on, between
    and after the knots (after the end: the constant-twist continuation)."""
    traj = straight_line(vehicle, yaw_rate=0.4)
    for t in (-1.0, 0.0, 0.1, 0.5, 0.77, traj.tf - 1e-9, traj.tf, traj.tf + 1.5):
        np.testing.assert_array_equal(traj.position(t), traj.state(t)[:3])


def test_continuation_after_the_end_is_the_constant_twist_motion(vehicle):
    """A straight cruise continues straight; a turning trim continues on its circle."""
    traj = straight_line(vehicle)
    later = traj.state(traj.tf + 3.0)
    assert later[0] == pytest.approx(traj.x[-1, 0] + 3.0)
    assert np.allclose(later[1:3], 0.0)
    turning = straight_line(vehicle, yaw_rate=0.5)
    dt = 2.0
    x = turning.state(turning.tf + dt)
    # exact SE(3) exponential of a constant twist (u forward, r yaw): a circle of radius u / r
    x_ref = vehicle.integrate(turning.x[-1], np.concatenate([dt * turning.x[-1, 9:17], np.zeros(8)]))
    assert np.allclose(x, x_ref, atol=1e-12)
    radius = 1.0 / 0.5
    p0, p1 = turning.x[-1, :2], x[:2]
    assert np.linalg.norm(p1 - p0) == pytest.approx(2 * radius * np.sin(0.5 * 0.5 * dt), rel=1e-12)


def test_save_load_round_trip(vehicle, tmp_path):
    traj = straight_line(vehicle)
    traj.metadata.update({"solver": {"status": "Solve_Succeeded", "iterations": 12}, "cost": 1.5})
    path = traj.save(tmp_path / "t.npz")
    back = Trajectory.load(path)
    assert np.array_equal(back.t, traj.t) and np.array_equal(back.x, traj.x) and np.array_equal(back.u, traj.u)
    assert back.metadata == traj.metadata
    with pytest.raises(FileExistsError, match="exists"):
        traj.save(path)
    traj.save(path, overwrite=True)
    with pytest.raises(ValueError, match=".npz"):
        traj.save(tmp_path / "t.txt")
    # no temporary files are left behind
    assert sorted(os.listdir(tmp_path)) == ["t.npz"]


def test_loading_bad_files(vehicle, tmp_path):
    with pytest.raises(FileNotFoundError):
        Trajectory.load(tmp_path / "missing.npz")
    text = tmp_path / "text.npz"
    text.write_text("hello")
    with pytest.raises(FileFormatError, match="zip header"):
        Trajectory.load(text)
    other = tmp_path / "other.npz"
    save_npz(other, "something.else", 1, {"t": np.arange(3.0)}, {})
    with pytest.raises(FileFormatError, match="expected a 'deepleng_ctrl.trajectory' file"):
        Trajectory.load(other)
    newer = tmp_path / "newer.npz"
    save_npz(newer, "deepleng_ctrl.trajectory", 99, {"t": np.arange(3.0)}, {})
    with pytest.raises(FileFormatError, match="version 99"):
        Trajectory.load(newer)
    missing = tmp_path / "missing_keys.npz"
    save_npz(missing, "deepleng_ctrl.trajectory", 1, {"t": np.arange(3.0)}, {})
    with pytest.raises(FileFormatError, match="missing arrays"):
        Trajectory.load(missing)
    bad_shape = tmp_path / "bad_shape.npz"
    save_npz(bad_shape, "deepleng_ctrl.trajectory", 1,
             {"t": np.arange(3.0), "x": np.zeros((3, 16)), "u": np.zeros((3, 3))}, {})
    with pytest.raises(FileFormatError, match=r"shape \(3, 17\)"):
        Trajectory.load(bad_shape)
    # a plain numpy .npz with an object array would need pickle: refused
    pickled = tmp_path / "pickled.npz"
    np.savez(pickled, format=np.array("deepleng_ctrl.trajectory"), version=np.array(1),
             t=np.array([{"a": 1}], dtype=object))
    with pytest.raises(FileFormatError, match="not a readable"):
        Trajectory.load(pickled)


def test_bad_arrays():
    x = np.zeros((3, 17))
    x[:, 6] = 1.0
    u = np.zeros((3, 3))
    with pytest.raises(ValueError, match="strictly increasing"):
        Trajectory([0.0, 1.0, 1.0], x, u)
    with pytest.raises(ValueError, match=r"x must have shape \(3, 17\)"):
        Trajectory([0.0, 1.0, 2.0], x[:, :16], u)
    bad = x.copy()
    bad[1, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        Trajectory([0.0, 1.0, 2.0], bad, u)
    bad = x.copy()
    bad[2, 3:7] = [0.0, 0.0, 0.0, 3.0]
    with pytest.raises(ValueError, match=r"x\[2, 3:7\] is not a unit quaternion"):
        Trajectory([0.0, 1.0, 2.0], bad, u)
    # a slightly off quaternion (a planner's norm band) is normalized, as documented
    ok = x.copy()
    ok[:, 6] = 1.0005
    assert np.allclose(np.linalg.norm(Trajectory([0.0, 1.0, 2.0], ok, u).x[:, 3:7], axis=1), 1.0)


def test_atomic_text_writer(tmp_path):
    path = tmp_path / "r.json"
    atomic_write_text(path, json.dumps({"a": 1}))
    with pytest.raises(FileExistsError):
        atomic_write_text(path, "{}")
    assert json.loads(path.read_text()) == {"a": 1}
    with pytest.raises(FileNotFoundError, match="does not exist"):
        atomic_write_text(tmp_path / "no" / "r.json", "{}")


def test_json_writer_makes_strict_json(tmp_path):
    obj = {1: np.array([1.5, np.nan]), "b": (np.int64(3), np.float32(np.inf), np.bool_(True)), "p": tmp_path}
    want = {"1": [1.5, None], "b": [3, None, True], "p": str(tmp_path)}
    assert json_ready(obj) == want
    path = atomic_write_json(tmp_path / "r.json", obj)
    assert json.loads(path.read_text()) == want
    with pytest.raises(FileExistsError):
        atomic_write_json(path, {})
    atomic_write_json(path, {"x": 1}, overwrite=True)
    assert json.loads(path.read_text()) == {"x": 1}


def test_atomic_writes_get_the_usual_mode_and_never_replace_a_file_that_appears(tmp_path, monkeypatch):
    import os
    import stat

    from deepleng_ctrl import io as dio

    mask = os.umask(0o022)
    os.umask(mask)
    path = dio.atomic_write_text(tmp_path / "a.txt", "one")
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~mask  # not mkstemp's private 0600
    # a file that appears between the check and the rename is kept, and no temporary is left
    target = tmp_path / "b.txt"
    real_check = dio.check_target

    def racing(p, overwrite):
        out = real_check(p, overwrite)
        target.write_text("theirs")
        return out

    monkeypatch.setattr(dio, "check_target", racing)
    with pytest.raises(FileExistsError, match="exists"):
        dio.atomic_write_text(target, "mine")
    assert target.read_text() == "theirs" and sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "b.txt"]
    dio.atomic_write_text(target, "mine", overwrite=True)
    assert target.read_text() == "mine"


@pytest.mark.parametrize("name", ["allow_pickle", "file", "metadata", "format", "version"])
def test_save_npz_refuses_reserved_array_names(tmp_path, name):
    # "allow_pickle" used to be taken by numpy as its flag and the array silently not saved;
    # the others collided with the file's own entries or numpy's parameter (TypeError)
    path = tmp_path / "a.npz"
    with pytest.raises(ValueError, match=rf"array name\(s\) \['{name}'\] are reserved"):
        save_npz(path, "something", 1, {name: np.arange(3.0), "t": np.arange(2.0)}, {})
    assert not path.exists()


@pytest.mark.parametrize("t", [float("nan"), float("inf"), -float("inf"), None, "1.0"])
def test_interpolation_refuses_a_time_that_is_not_finite(t):
    traj = Trajectory(np.array([0.0, 1.0]), np.tile(np.r_[np.zeros(6), 1.0, np.zeros(10)], (2, 1)), np.ones((2, 3)))
    for method in (traj.state, traj.input):  # input(NaN) returned NaN inputs before
        with pytest.raises(ValueError, match="t must be a finite number"):
            method(t)
