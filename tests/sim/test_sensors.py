"""Navigation sensors: rates, noise levels, latency and dropouts, seeds, bad configurations;
and the run streams that existing scenarios depend on."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from deepleng_ctrl.sim.scenarios import SCENARIOS, Scenario, run_streams
from deepleng_ctrl.sim.sensors import NavigationSensors, SensorConfig, StateSensor

H = 0.002


def _run(config, seed, x, n_steps):
    sensors = NavigationSensors(config, run_streams(seed), H)
    out = []
    for k in range(n_steps + 1):
        if sensors.is_due(k):
            out.extend(sensors.sample(k, x))
    return sensors, out


@pytest.fixture(scope="module")
def moving_state(vehicle):
    return vehicle.make_state(position=(1.0, -2.0, -30.0), quaternion=(0.1, -0.2, 0.3, 0.9), thruster=(0.1, -0.05),
                              linear_velocity=(1.0, 0.1, -0.05), angular_velocity=(0.02, -0.03, 0.05),
                              thruster_rates=(0.2, -0.1))


def test_sensors_are_reproducible_by_seed(moving_state):
    _, a = _run(SensorConfig(), 5, moving_state, 1000)
    _, b = _run(SensorConfig(), 5, moving_state, 1000)
    _, c = _run(SensorConfig(), 6, moving_state, 1000)
    assert [m.kind for m in a] == [m.kind for m in b]
    assert all((m.z is None and n.z is None) or np.array_equal(m.z, n.z) for m, n in zip(a, b))
    dvl_a = np.array([m.z for m in a if m.kind == "dvl"])
    dvl_c = np.array([m.z for m in c if m.kind == "dvl"])
    assert dvl_a.shape[0] > 0 and not np.array_equal(dvl_a[:3], dvl_c[:3])


def test_rates_noise_and_dropouts(moving_state):
    """10 s: counts per kind, noise std within sampling error, latency, dropout fractions."""
    cfg = SensorConfig()
    x = moving_state
    sensors, out = _run(cfg, 1, x, 5000)
    by = {}
    for m in out:
        by.setdefault(m.kind, []).append(m)
    assert len(by["ahrs"]) == len(by["gyro"]) == len(by["encoders"]) == 1001
    assert len(by["depth"]) == 51 and len(by["usbl_ping"]) == 11
    assert 0.85 * 51 <= len(by["dvl"]) <= 51  # 5 % dropouts
    assert len(by["usbl"]) <= 11
    # noise levels (1001 / 51 samples: the std of a std estimate is ~ std / sqrt(2 n))
    dvl = np.array([m.z for m in by["dvl"]]) - x[9:12]
    assert abs(dvl.std() / cfg.dvl_std - 1.0) < 0.2
    depth = np.array([m.z[0] for m in by["depth"]]) + x[2]
    assert abs(depth.std() / cfg.depth_std - 1.0) < 0.3
    rot = pin.Quaternion(x[6], x[3], x[4], x[5]).toRotationMatrix()
    att = np.array([pin.log3(rot.T @ pin.Quaternion(m.z[3], m.z[0], m.z[1], m.z[2]).toRotationMatrix())
                    for m in by["ahrs"]])
    assert abs(att.std() / cfg.attitude_std - 1.0) < 0.1
    enc = np.array([m.z for m in by["encoders"]]) - np.concatenate([x[7:9], x[15:17]])
    assert abs(enc[:, :2].std() / cfg.encoder_angle_std - 1.0) < 0.1
    # the gyro: bias + white noise; its residual minus the final bias is small but not zero
    gyro = np.array([m.z for m in by["gyro"]]) - x[12:15]
    assert np.abs(gyro.mean(axis=0)).max() < 5 * cfg.gyro_bias_std
    # USBL: the fix refers to its ping's time and is 0.3 m noisy
    pings = [m.t for m in by["usbl_ping"]]
    assert all(any(abs(m.t - p) < 1e-12 for p in pings) for m in by["usbl"])
    usbl = np.array([m.z for m in by["usbl"]]) - x[:3]
    assert np.abs(usbl).max() < 5 * cfg.usbl_std


def test_usbl_fix_arrives_after_the_latency(moving_state):
    cfg = SensorConfig(usbl_dropout=0.0, usbl_latency=0.5)
    sensors = NavigationSensors(cfg, run_streams(0), H)
    arrival = {}
    for k in range(1300):
        if sensors.is_due(k):
            for m in sensors.sample(k, moving_state):
                if m.kind == "usbl":
                    arrival[m.t] = k * H
    assert sorted(arrival) == [0.0, 1.0, 2.0]
    assert all(math.isclose(arrival[t] - t, 0.5, abs_tol=1e-9) for t in arrival)
    assert sensors.next_due(0) == 5  # the next IMU sample


def test_gyro_bias_walks(moving_state):
    cfg = SensorConfig(gyro_bias_walk=1e-3)
    sensors = NavigationSensors(cfg, run_streams(2), H)
    b0 = sensors.gyro_bias.copy()
    for k in range(0, 50001, 5):
        sensors.sample(k, moving_state)
    # 100 s of walk: displacement ~ 1e-3 * sqrt(100) = 0.01 rad/s per axis
    step = np.abs(sensors.gyro_bias - b0)
    assert step.max() > 1e-3 and step.max() < 0.05


@pytest.mark.parametrize("field, value", [("imu_rate", 0.0), ("dvl_rate", -5.0), ("usbl_rate", float("nan")),
                                          ("dvl_std", float("nan")), ("depth_std", -0.1), ("dvl_dropout", 1.0),
                                          ("usbl_latency", float("inf")), ("attitude_std", 0.0),
                                          ("encoder_rate_std", 0.0), ("dvl_rate", "5"), ("gyro_std", None)])
def test_bad_sensor_configs_are_rejected(field, value):
    with pytest.raises(ValueError, match=field):
        SensorConfig(**{field: value})


def test_a_sensor_without_bias_or_latency_is_a_valid_config():
    cfg = SensorConfig(gyro_bias_std=0.0, gyro_bias_walk=0.0, usbl_latency=0.0)
    assert cfg.gyro_bias_walk == 0.0 and cfg.usbl_latency == 0.0


def test_filter_observer_checks_its_options(vehicle):
    from deepleng_ctrl.estimation import NavigationFilter
    from deepleng_ctrl.sim import FilterObserver

    filt = NavigationFilter(vehicle, vehicle.neutral_state(), np.full(16, 0.01))
    exact = StateSensor(vehicle, None, np.random.default_rng(0))
    for bad in (np.full(3, 0.01), np.full(16, np.nan), -np.ones(16), "abc"):
        with pytest.raises(ValueError, match="FilterObserver: state_std"):
            FilterObserver(filt, state_sensor=exact, state_std=bad)
    for bad in ("ahrs", ("ahrs", "sonar")):
        with pytest.raises(ValueError, match="decimate"):
            FilterObserver(filt, state_sensor=exact, decimate=bad)
    assert FilterObserver(filt, state_sensor=exact, state_std=0.0).state_std.shape == (16,)


def test_a_filter_observer_without_any_sensor_is_refused(vehicle):
    """Neither ``sensors`` nor ``state_sensor``: ValueError at construction, not an
    AttributeError at the first estimate."""
    from deepleng_ctrl.estimation import NavigationFilter
    from deepleng_ctrl.sim import FilterObserver

    filt = NavigationFilter(vehicle, vehicle.neutral_state(), np.full(16, 0.01))
    with pytest.raises(ValueError, match="FilterObserver: needs sensors .* or state_sensor"):
        FilterObserver(filt)


def test_state_sensor_checks_its_noise_std(vehicle):
    """``noise_std`` must be None or 16 finite stds >= 0: refused at construction with its
    name, not by a numpy broadcast error at the first reading."""
    rng = np.random.default_rng(0)
    for bad in ([0.1] * 3, np.full(16, np.nan), np.r_[-0.1, np.zeros(15)], 0.1, "abc"):
        with pytest.raises(ValueError, match="StateSensor: noise_std"):
            StateSensor(vehicle, bad, rng)
    x = vehicle.neutral_state()
    assert StateSensor(vehicle, None, rng).estimate(0.0, x) is x
    assert np.array_equal(StateSensor(vehicle, np.zeros(16), rng).estimate(0.0, x), x)


def test_navigation_sensors_check_their_config_and_streams():
    """A dict as ``config`` (TypeError naming SensorConfig) and ``rngs`` without a stream
    (ValueError naming the missing keys) are refused at construction."""
    with pytest.raises(TypeError, match="NavigationSensors: config must be a SensorConfig.*got dict"):
        NavigationSensors({"imu_rate": 100.0}, run_streams(0), H)
    streams = {k: v for k, v in run_streams(0).items() if k not in ("usbl", "dvl")}
    with pytest.raises(ValueError, match=r"NavigationSensors: rngs lacks the streams \['dvl', 'usbl'\]"):
        NavigationSensors(SensorConfig(), streams, H)
    with pytest.raises(TypeError, match="NavigationSensors: rngs must be a dict"):
        NavigationSensors(SensorConfig(), None, H)


def test_scenario_sensor_fields_are_validated():
    with pytest.raises(ValueError, match="sensors"):
        Scenario("x", sensors="sonar")
    with pytest.raises(ValueError, match="imu_rate"):
        Scenario("x", sensors="navigation", sensor_config={"imu_rate": 0.0})
    with pytest.raises(ValueError, match="sensor_config"):
        Scenario("x", sensors="navigation", sensor_config={"no_such_rate": 1.0})
    with pytest.raises(ValueError, match="sensor_config configures the navigation sensors"):
        Scenario("x", sensor_config={"imu_rate": 50.0})  # sensors = "state" would ignore it
    with pytest.raises(ValueError, match="estimate_error_std"):
        Scenario("x", estimate_error_std=(0.1,) * 15)


def test_scenarios_round_trip_through_json_ready_dicts():
    import json

    for name, sc in SCENARIOS.items():
        again = Scenario(**json.loads(json.dumps(sc.to_dict())))  # Scenario turns the lists back to tuples
        assert again == sc and hash(again) == hash(sc), name
    arrays = Scenario("a", current=np.array([0.1, 0.0, 0.0]), noise_std=np.full(16, 1e-3))
    assert arrays.current == (0.1, 0.0, 0.0) and hash(arrays) == hash(Scenario(**arrays.to_dict()))


def test_a_rate_off_the_fine_step_grid_is_refused():
    """Sample periods are whole fine steps: a rate more than 1 % off the nearest is named."""
    with pytest.raises(ValueError, match="imu_rate = 300 Hz .* nearest is 250 Hz"):
        NavigationSensors(SensorConfig(imu_rate=300.0), run_streams(0), 0.002)
    with pytest.raises(ValueError, match="encoder_rate = 2000 Hz"):
        NavigationSensors(SensorConfig(encoder_rate=2000.0), run_streams(0), 0.002)
    sensors = NavigationSensors(SensorConfig(imu_rate=50.0, dvl_rate=4.0), run_streams(0), 0.002)
    assert sensors.periods == {"imu": 10, "dvl": 125, "depth": 100, "usbl": 500, "encoders": 5}


def test_existing_streams_keep_their_draws():
    """The first five streams are the first five children of SeedSequence(seed), whatever was
    appended after them: existing scenarios keep their numbers."""
    for seed in (0, 7, 1003):
        children = np.random.SeedSequence(seed).spawn(5)
        streams = run_streams(seed)
        for name, child in zip(("parameters", "current", "offset", "noise", "current_ou"), children):
            assert np.array_equal(streams[name].random(4), np.random.default_rng(child).random(4)), name
    # and the realizations of the existing scenarios carry no new keys
    for name in ("nominal", "mismatch", "current", "noise", "combined", "offset"):
        assert set(SCENARIOS[name].realize(3)) == {"seed", "added_mass_scale", "damping_scale", "current",
                                                   "initial_offset"}


def test_europa_and_current_steady_draws():
    eu = SCENARIOS["europa"]
    reals = [eu.realize(s) for s in range(200)]
    am = np.array([r["added_mass_scale"] for r in reals])
    dmp = np.array([r["damping_scale"] for r in reals])
    buoy = np.array([r["buoyancy_scale"] for r in reals])
    shift = np.array([r["com_shift"] for r in reals])
    cur = np.array([r["current"] for r in reals])
    assert am.min() >= 0.5 and am.max() <= 1.5 and am.std() > 0.2 and abs(np.corrcoef(am, dmp)[0, 1]) < 0.2
    assert np.all(np.abs(buoy - 1.0) <= 0.005) and np.abs(buoy - 1).max() > 0.004
    assert np.all(np.abs(shift[:, 0]) <= 0.003) and not np.any(shift[:, 1:])
    assert np.allclose(np.linalg.norm(cur[:, :2], axis=1), 0.1) and not np.any(cur[:, 2])
    assert eu.sensors == "navigation" and eu.current_ou_sigma > 0
    err = np.array([r["estimate_error"] for r in reals])
    assert abs(err[:, 0].std() / 0.3 - 1.0) < 0.15 and abs(err[:, 3].std() / math.radians(2.0) - 1.0) < 0.15
    cs = SCENARIOS["current_steady"]
    r = cs.realize(4)
    assert cs.sensors == "state" and math.isclose(np.linalg.norm(r["current"]), 0.1)
    assert r["added_mass_scale"] == r["damping_scale"] == 1.0 and cs.current_ou_sigma == 0.0
