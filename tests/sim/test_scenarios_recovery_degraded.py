"""Tests of the scenarios where constraint-aware control must win: recovery (a world-frame
initial offset) and thruster_degraded (a thrust limit that drops during the run)."""

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from deepleng_ctrl import sim
from deepleng_ctrl.trajectory import Trajectory

DT = 0.05


def _yawed_reference(vehicle, yaw):
    """A straight, level 3 s run at 0.5 m/s with the nose at heading ``yaw``."""
    quat = (0.0, 0.0, math.sin(0.5 * yaw), math.cos(0.5 * yaw))
    ts = np.linspace(0.0, 3.0, 7)
    xs = [vehicle.make_state(position=(0.5 * t * math.cos(yaw), 0.5 * t * math.sin(yaw), -2.0), quaternion=quat,
                             linear_velocity=(0.5, 0.0, 0.0)) for t in ts]
    return Trajectory(ts, np.array(xs), np.zeros((ts.size, 3)))


@pytest.mark.parametrize("yaw", [0.0, 2.0])
def test_recovery_offset_is_where_it_should_be_in_the_world(vehicle, yaw):
    sc = sim.SCENARIOS["recovery"]
    ref = _yawed_reference(vehicle, yaw)
    x_ref = ref.state(0.0)
    x0 = sc.initial_state(vehicle, x_ref, sc.realize(0))
    d = x0[:3] - x_ref[:3]
    left = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    np.testing.assert_allclose(d, 1.5 * left + np.array([0.0, 0.0, -1.0]), atol=1e-12)  # 1.5 m left, 1 m deep
    # the nose turned 25 deg further left about the world vertical, still level
    rot = vehicle.integrate(x0, np.zeros(16))  # (a validity check of the state)
    qx, qy, qz, qw = rot[3:7]
    heading = math.atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
    assert abs((heading - yaw - math.radians(25.0) + math.pi) % (2 * math.pi) - math.pi) < 1e-12
    assert abs(qx) < 1e-12 and abs(qy) < 1e-12
    # 0.3 m/s slower along the body x axis, in the body frame
    np.testing.assert_allclose(x0[9:12], [0.2, 0.0, 0.0], atol=1e-12)
    json.dumps(sc.to_dict())


def test_thrust_limit_drops_at_5_s(vehicle):
    sc = sim.SCENARIOS["thruster_degraded"]
    assert sc.thrust_limit(4.999) is None and sc.thrust_limit(5.0) == 45.0 and sc.thrust_limit(9.0) == 45.0
    ref = _yawed_reference(vehicle, 0.0)

    class FullThrust:
        dt, name, info = DT, "full", {}

        def reset(self):
            pass

        def __call__(self, t, x):
            return np.array([70.0, 0.0, 0.0])

    res = sim.simulate(vehicle, FullThrust(), ref, sc, seed=0, duration=8.0)
    t, f = res.log.t[:-1], res.log.u[:-1, 0]  # the log's input is the applied one
    assert np.all(f[t < 5.0 - 1e-9] == 70.0) and np.all(f[t >= 5.0 - 1e-9] == 45.0)
    assert res.metrics["saturated_fraction"] == pytest.approx(np.mean(t >= 5.0 - 1e-9))
    json.dumps(sc.to_dict())
    with pytest.raises(ValueError, match="thrust_limit_schedule"):
        sim.Scenario("bad", thrust_limit_schedule=((5.0, 45.0), (4.0, 30.0)))
    with pytest.raises(ValueError, match="thrust_limit_schedule"):
        sim.Scenario("bad", thrust_limit_schedule=((5.0, -1.0),))
    with pytest.raises(ValueError, match="initial_world_offset"):
        sim.Scenario("bad", initial_world_offset=(0.0, 1.0))


class _Recorder:
    """Full thrust, recording what the loop tells it about its input box."""

    dt, name, info = DT, "recorder", {}

    def __init__(self):
        self.told = []

    def reset(self):
        self.told.clear()

    def set_input_limits(self, lo, hi):
        self.told.append((len(self.told), np.array(lo), np.array(hi)))

    def __call__(self, t, x):
        return np.array([70.0, 0.0, 0.0])


def test_reported_degradation_is_told_once_per_change(vehicle):
    ref = _yawed_reference(vehicle, 0.0)
    rec = _Recorder()
    far = {"divergence_threshold": 100.0}  # full thrust leaves the slow reference behind
    res = sim.simulate(vehicle, rec, ref, replace(sim.SCENARIOS["thruster_degraded_reported"], **far), seed=0,
                       duration=8.0)
    assert res.status == "ok" and len(rec.told) == 2  # the full box at the start, 45 N at 5 s
    (_, lo0, hi0), (_, lo1, hi1) = rec.told
    np.testing.assert_array_equal(lo0, vehicle.limits.u_lower)
    np.testing.assert_array_equal(hi0, vehicle.limits.u_upper)
    assert hi1[0] == 45.0 and lo1[0] == max(vehicle.limits.u_lower[0], -45.0)
    np.testing.assert_array_equal(hi1[1:], vehicle.limits.u_upper[1:])
    # not reported: nobody is told, the plant clips all the same
    rec2 = _Recorder()
    res2 = sim.simulate(vehicle, rec2, ref, replace(sim.SCENARIOS["thruster_degraded"], **far), seed=0, duration=8.0)
    assert rec2.told == [] and np.array_equal(res2.log.u, res.log.u)
    with pytest.raises(ValueError, match="thrust_limit_reported"):
        sim.Scenario("bad", thrust_limit_schedule=((5.0, 45.0),), thrust_limit_reported="yes")


def test_recovery_europa_is_recovery_under_europa(vehicle):
    """The recovery start with every disturbance, sensor and estimate error of europa; the
    filter starts near the true (off-plan) start, not near the plan."""
    eu, rec, sc = sim.SCENARIOS["europa"], sim.SCENARIOS["recovery"], sim.SCENARIOS["recovery_europa"]
    assert sc == replace(eu, name="recovery_europa", initial_offset=rec.initial_offset,
                         initial_world_offset=rec.initial_world_offset)
    ref = _yawed_reference(vehicle, 0.0)
    x0 = sc.initial_state(vehicle, ref.state(0.0), sc.realize(3))
    np.testing.assert_allclose(x0[:3] - ref.state(0.0)[:3], [0.0, 1.5, -1.0], atol=1e-12)
