"""The navigation filter: consistency (NEES over Monte-Carlo runs), convergence of the current,
the loop protocol, USBL cloning, and every bad input rejected with a clear error or counted."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.stats import chi2

from deepleng_ctrl.estimation import Estimate, FilterConfig, NavigationFilter
from deepleng_ctrl.estimation.ekf import COM_SHIFT_STD
from deepleng_ctrl.estimation.identifiability import identifiability
from deepleng_ctrl.model.parameters import modified_kwargs
from deepleng_ctrl.sim import (SCENARIOS, FilterObserver, Measurement, NavigationSensors, Plant, Scenario,
                               SensorConfig, run_streams, simulate)
from deepleng_ctrl.sim.scenarios import EUROPA_ESTIMATE_ERROR_STD

H, DT = 0.002, 0.05
STD0 = np.array(EUROPA_ESTIMATE_ERROR_STD)
# the consistency runs: the truth gets the white-noise accelerations the filter assumes
MATCHED = FilterConfig(accel_noise=(0.01, 0.01, 0.01, 0.005, 0.005, 0.005, 0.05, 0.05), current_walk=(1e-6,) * 3,
                       param_walk=(1e-7,) * 4)


def _policy(t, x):
    """Known, exciting inputs: thrust steps in a sine, thruster angles driven by a PD."""
    return np.array([40.0 + 15.0 * math.sin(0.6 * t), 2.0 * (0.15 * math.sin(0.5 * t) - x[7]) - 0.3 * x[15],
                     2.0 * (0.1 * math.sin(0.35 * t) - x[8]) - 0.3 * x[16]])


def _mc_run(vehicle, seed: int, duration: float, cfg: FilterConfig):
    """One run whose truth is the filter's model: parameters, current, initial state error and
    gyro bias drawn from the prior, and every control period a random velocity increment
    ``accel_noise sqrt(dt) n`` (the discrete white-noise acceleration of the filter's Q).
    Returns the NEES (T,) and the filter."""
    rng = np.random.default_rng(seed)
    theta, current = rng.normal(0.0, cfg.param_std), rng.normal(0.0, cfg.current_std)
    truth = vehicle.modified(**modified_kwargs(theta))
    x0 = vehicle.make_state(position=(0.0, 0.0, -20.0), linear_velocity=(0.8, 0.0, 0.0))
    filt = NavigationFilter(vehicle, vehicle.integrate(x0, STD0 * rng.standard_normal(16)), STD0, gyro_bias=True,
                            config=cfg)
    sensors = NavigationSensors(SensorConfig(), run_streams(seed), H)
    obs = FilterObserver(filt, sensors)
    obs.start(x0)
    plant = Plant(truth, x0, H)
    kick = np.asarray(cfg.accel_noise) * math.sqrt(DT)
    u, nees = np.zeros(3), []
    for i in range(int(round(duration / DT)) + 1):
        t, x = i * DT, plant.state()
        obs.estimate(t, x, u)
        nees.append(filt.nees(filt.mean_vector_error(x, current, theta, sensors.gyro_bias)))
        u = _policy(t, x)
        plant.v += kick * rng.standard_normal(8)
        obs.advance(plant, u, current, int(round(DT / H)))
    return np.array(nees), filt


def test_nees_is_inside_its_chi_square_band(vehicle):
    """20 Monte-Carlo runs of 10 s: the NEES averaged over the runs (n = 26) is inside the
    two-sided 95 % band of chi2(N n) / N at t0, on average, and at >= 90 % of the control
    instants (measured: 98 %, docs/estimation.md); no reading rejected or repaired."""
    n_runs = 20
    runs = [_mc_run(vehicle, seed, 10.0, MATCHED) for seed in range(n_runs)]
    n = runs[0][1].n
    anees = np.mean([r[0] for r in runs], axis=0)
    lo, hi = chi2.ppf(0.025, n_runs * n) / n_runs, chi2.ppf(0.975, n_runs * n) / n_runs
    inside = (anees >= lo) & (anees <= hi)
    assert lo <= anees[0] <= hi, f"ANEES at t0 = {anees[0]:.2f} outside [{lo:.2f}, {hi:.2f}] (n = {n})"
    assert lo <= anees.mean() <= hi, f"mean ANEES {anees.mean():.2f} outside [{lo:.2f}, {hi:.2f}]"
    worst = int(np.argmax(np.abs(anees - 0.5 * (lo + hi))))
    assert inside.mean() >= 0.9, (f"ANEES inside [{lo:.2f}, {hi:.2f}] at only {100 * inside.mean():.0f} % of the "
                                  f"instants; worst {anees[worst]:.2f} at t = {DT * worst:.2f} s")
    counts = {k: sum(f.counters[k] for _, f in runs) for k in ("rejected", "repaired", "gated", "updates")}
    assert counts["rejected"] == counts["repaired"] == 0
    # a 0.9999 gate drops about 1 in 10^4 good readings
    assert counts["gated"] <= 5e-4 * counts["updates"], counts


def test_current_converges_on_a_europa_run(vehicle, smooth, tvlqr):
    """A seeded europa run (navigation sensors, +-50 % parameters, CG shift, slowly varying
    current): the current estimate is within 0.02 m/s RMS after the first 5 s."""
    res = simulate(vehicle, tvlqr, smooth, SCENARIOS["europa"], seed=3)
    m = res.metrics
    assert res.status == "ok"
    assert m["current_error_rms_after_5s"] <= 0.02, m["current_error_rms_after_5s"]
    extra = res.log.extra
    n_rows = res.log.t.shape[0]
    for key, width in (("current_est", 3), ("params_est", 4), ("est_std", 26), ("est_error", 26)):
        assert extra[key].shape == (n_rows, width), key
    assert np.all(np.isfinite(extra["nees"])) and m["estimator_rejected"] == 0
    # the controller was given the filter's state, not the truth
    assert not np.allclose(extra["x_est"][:, :3], res.log.x[:, :3])
    assert np.abs(extra["x_est"][-1, :3] - res.log.x[-1, :3]).max() < 0.3


def _cg_run(vehicle, smooth, tvlqr, cg_std: float):
    """europa with the hull CG moved 3 mm forward (a 3.4 N m pitch moment), the filter's CG
    prior ``cg_std`` [m] (1e-9: the filter without the CG parameter)."""
    sc = replace(SCENARIOS["europa"], com_shift=(0.003, 0.0, 0.0), com_shift_max=0.0,
                 estimator=FilterConfig(param_std=(0.3, 0.3, 0.003, cg_std)))
    res = simulate(vehicle, tvlqr, smooth, sc, seed=3)
    assert res.status == "ok"
    t, extra = res.log.t, res.log.extra
    late = t >= t[0] + 5.0 - 1e-9
    vertical = float(np.sqrt(np.mean((extra["current_est"][late, 2] - extra["current"][late, 2]) ** 2)))
    return res.metrics, vertical, float(extra["est_std"][-1, 22])


def test_cg_offset_is_estimated_instead_of_a_vertical_current(vehicle, smooth, tvlqr):
    """The miss of issue 10's current target (docs/estimation.md, section 10): an unmodelled
    CG offset's pitch moment was explained by a vertical current (through the Munk moment).
    With the CG offset in the filter, the current is within 0.02 m/s RMS after 5 s, its
    vertical part within 5 mm/s, and the CG offset is learned (measured: 0.64 mm error, std
    0.59 mm; without it: 0.038 m/s, vertical 0.014 m/s)."""
    m, vertical, cg_std = _cg_run(vehicle, smooth, tvlqr, COM_SHIFT_STD)
    assert m["current_error_rms_after_5s"] <= 0.02, m["current_error_rms_after_5s"]
    assert vertical <= 0.005, vertical
    assert abs(m["com_shift_error_final"]) <= min(3.0 * cg_std, 1.5e-3), (m["com_shift_error_final"], cg_std)
    assert abs(m["damping_scale_error_final"]) <= 0.025, m["damping_scale_error_final"]
    m0, vertical0, _ = _cg_run(vehicle, smooth, tvlqr, 1e-9)
    assert m0["current_error_rms_after_5s"] > 0.02 and vertical0 > 2.0 * vertical, (m0, vertical0)


class _Adaptive:
    """A controller stub with the adaptive protocol: records what it is given."""

    name, dt, needs_estimator = "adaptive_stub", 0.05, True

    def __init__(self, inner):
        self.inner, self.info, self.seen = inner, {}, []

    def reset(self):
        self.inner.reset()
        self.seen = []

    def adapt(self, estimate):
        self.seen.append(estimate)

    def __call__(self, t, x):
        assert self.seen and self.seen[-1].t == pytest.approx(t) and x is self.seen[-1].x
        return self.inner(t, x)


def test_adaptive_protocol_under_exact_state(vehicle, smooth, tvlqr):
    """sensors = "state" and needs_estimator: adapt(Estimate) before every call; the filter
    runs on full-state readings and finds the steady current."""
    ctrl = _Adaptive(tvlqr)
    res = simulate(vehicle, ctrl, smooth, SCENARIOS["current_steady"], seed=5)
    assert len(ctrl.seen) == res.log.t.shape[0] - 1
    est = ctrl.seen[-1]
    assert isinstance(est, Estimate) and est.cov.shape == (23, 23) and len(est.names) == 23
    assert set(est.params) == {"added_mass_scale", "damping_scale", "buoyancy_scale"}
    truth = np.array(res.realization["current"])
    assert np.linalg.norm(est.current - truth) < 0.01
    assert res.metrics["current_error_rms_after_5s"] < 0.01
    # the controller's state is the filter's, within the readings' 1 mm / 1 mrad
    assert np.abs(res.log.extra["x_est"][:-1] - res.log.x[:-1]).max() < 0.01


def test_state_scenarios_do_not_run_a_filter(vehicle, smooth, tvlqr):
    res = simulate(vehicle, tvlqr, smooth, SCENARIOS["combined"], seed=1, duration=2.0)
    assert "nees" not in res.log.extra and "estimator_updates" not in res.metrics
    assert np.array_equal(res.log.extra["x_est"], res.log.x)


# ---------------------------------------------------------------- the filter's bad inputs
@pytest.fixture()
def filt(vehicle):
    x0 = vehicle.make_state(position=(0.0, 0.0, -10.0), linear_velocity=(0.5, 0.0, 0.0))
    return NavigationFilter(vehicle, x0, STD0, gyro_bias=True)


def test_nan_and_bad_readings_are_rejected_and_counted(filt):
    x0, p0 = filt.x.copy(), filt.P.copy()
    assert not filt.update(Measurement("dvl", 0.0, np.array([np.nan, 0.0, 0.0]), np.full(3, 0.01)))
    assert not filt.update(Measurement("depth", 0.0, np.array([10.0]), np.array([np.nan])))
    assert not filt.update(Measurement("depth", 0.0, np.array([10.0]), np.array([0.0])))
    assert not filt.update(Measurement("usbl", 0.0, np.zeros(3), np.full(3, 0.3)))  # no ping: no clone
    assert filt.counters["rejected"] == 4 and filt.counters["updates"] == 0
    assert np.array_equal(filt.x, x0) and np.array_equal(filt.P, p0)
    with pytest.raises(ValueError, match="unknown measurement kind"):
        filt.update(Measurement("sonar", 0.0, np.zeros(3), np.ones(3)))


def test_stale_and_non_finite_times_and_inputs_change_nothing(filt):
    """A reading older than the filter, or at a NaN time, is not used (counted as stale); a
    ping at such a time makes no clone; a NaN time or a bad input to ``predict`` raises
    before the mean or the covariance change."""
    u = np.array([30.0, 0.0, 0.0])
    filt.predict(1.0, u)
    x1, p1, t1 = filt.x.copy(), filt.P.copy(), filt.t
    assert not filt.process(Measurement("dvl", 0.5, np.array([0.5, 0.0, 0.0]), np.full(3, 0.01)), u)
    assert not filt.process(Measurement("depth", np.nan, np.array([10.0]), np.array([0.02])), u)
    assert not filt.process(Measurement("usbl_ping", 0.5, None, None), u) and not filt.clones
    filt.process_all([Measurement("ahrs", 0.9, x1[3:7], np.full(3, 0.01)),
                      Measurement("gyro", 0.9, np.zeros(3), np.full(3, 1e-3))], u)
    assert filt.counters["stale"] == 5 and filt.counters["updates"] == 0
    for t, uu in ((np.nan, u), (np.inf, u), (2.0, np.array([np.nan, 0.0, 0.0])), (2.0, np.array([30.0]))):
        with pytest.raises(ValueError, match="predict"):
            filt.predict(t, uu)
    assert filt.t == t1 and np.array_equal(filt.x, x1) and np.array_equal(filt.P, p1)


def test_a_refused_reading_changes_nothing_not_even_the_time(vehicle, filt):
    """A reading of an unknown kind, of the wrong shape, or a gyro reading without the bias
    state raises ValueError from ``process`` and ``process_all`` before the prediction to
    its time: the filter is untouched (a stale one of an unknown kind raises too)."""
    u = np.array([30.0, 0.0, 0.0])
    x0, p0 = filt.x.copy(), filt.P.copy()
    good = Measurement("dvl", 0.5, np.array([0.5, 0.0, 0.0]), np.full(3, 0.01))
    for bad, match in ((Measurement("sonar", 0.5, np.zeros(3), np.ones(3)), "unknown measurement kind 'sonar'"),
                       (Measurement("dvl", 1.0, np.zeros(2), np.ones(2)), "'dvl' reading needs a value of shape"),
                       (Measurement("usbl", 1.0, np.zeros(2), np.ones(3)), "'usbl' reading needs a value of shape")):
        with pytest.raises(ValueError, match=match):
            filt.process(bad, u)
        with pytest.raises(ValueError, match=match):  # the good reading before it is not used either
            filt.process_all([good, bad], u)
    assert filt.t == 0.0 and filt.counters["predictions"] == filt.counters["updates"] == 0
    assert np.array_equal(filt.x, x0) and np.array_equal(filt.P, p0)
    no_bias = NavigationFilter(vehicle, x0, STD0)
    with pytest.raises(ValueError, match="gyro_bias=True"):
        no_bias.process(Measurement("gyro", 0.5, np.zeros(3), np.full(3, 1e-3)), u)
    assert no_bias.t == 0.0
    filt.predict(1.0, u)
    with pytest.raises(ValueError, match="unknown measurement kind"):
        filt.process(Measurement("sonar", 0.5, np.zeros(3), np.ones(3)), u)
    assert filt.counters["stale"] == 0


def test_predicting_backwards_is_refused(filt):
    """``predict`` to a time before the filter's (by more than STALE_TOLERANCE) raises
    ValueError naming both times; within the tolerance it is a no-op."""
    u = np.array([30.0, 0.0, 0.0])
    filt.predict(1.0, u)
    x1, p1 = filt.x.copy(), filt.P.copy()
    with pytest.raises(ValueError, match=r"predict: t = 0.5 s is earlier than the filter's time 1.0 s"):
        filt.predict(0.5, u)
    filt.predict(1.0 - 1e-12, u)  # the rounding of a sample time
    assert filt.t == 1.0 and np.array_equal(filt.x, x1) and np.array_equal(filt.P, p1)
    assert filt.counters["predictions"] == 20


def test_a_long_prediction_is_split_into_steps_of_at_most_max_step(vehicle):
    """``predict`` over 0.5 s equals ten predictions over 0.05 s (the default ``max_step``),
    to rounding."""
    x0 = vehicle.make_state(position=(0.0, 0.0, -10.0), linear_velocity=(0.5, 0.0, 0.0))
    u = np.array([40.0, 0.1, -0.05])
    one, ten = (NavigationFilter(vehicle, x0, STD0, gyro_bias=True) for _ in range(2))
    one.predict(0.5, u)
    for k in range(1, 11):
        ten.predict(0.05 * k, u)
    assert one.counters["predictions"] == 10
    np.testing.assert_allclose(one.x, ten.x, rtol=0.0, atol=1e-12)
    np.testing.assert_allclose(one.P, ten.P, rtol=1e-10, atol=1e-15)
    with pytest.raises(ValueError, match="max_step"):
        FilterConfig(max_step=0.0)


def test_readings_of_the_wrong_shape_and_usbl_in_a_batch_are_refused(filt):
    with pytest.raises(ValueError, match="'dvl' reading needs a value of shape \\(3,\\)"):
        filt.update(Measurement("dvl", 0.0, np.zeros(2), np.full(2, 0.01)))
    with pytest.raises(ValueError, match="'dvl' reading"):  # the stds' total length is right, their split is not
        filt.update_batch([Measurement("dvl", 0.0, np.zeros(3), np.full(2, 0.01)),
                           Measurement("depth", 0.0, np.array([10.0]), np.full(2, 0.02))])
    with pytest.raises(ValueError, match="'depth' reading"):
        filt.update(Measurement("depth", 0.0, 10.0, 0.02))  # numbers, not (1,) arrays
    with pytest.raises(ValueError, match="process"):
        filt.update_batch([Measurement("dvl", 0.0, np.zeros(3), np.full(3, 0.01)),
                           Measurement("usbl", 0.0, np.zeros(3), np.full(3, 0.3))])
    assert filt.counters["updates"] == 0
    with pytest.raises(ValueError, match="bias_true"):
        filt.mean_vector_error(filt.x, np.zeros(3), np.zeros(4))


def test_outliers_are_gated(filt):
    assert filt.update(Measurement("depth", 0.0, np.array([10.05]), np.array([0.02])))
    assert not filt.update(Measurement("depth", 0.0, np.array([25.0]), np.array([0.02])))
    assert filt.counters["gated"] == 1 and filt.counters["updates"] == 1


def test_non_positive_covariance_is_repaired_or_reported(filt):
    filt.P[:3, :3] = -np.eye(3)  # not positive definite
    ok = filt.update(Measurement("depth", 0.0, np.array([10.0]), np.array([0.02])))
    assert filt.counters["repaired"] == 1 and ok
    assert np.linalg.eigvalsh(filt.P).min() > 0.0
    filt.P[0, 0] = np.nan
    with pytest.raises(FloatingPointError, match="covariance"):
        filt.predict(0.05, np.zeros(3))


def test_a_batch_with_a_non_positive_block_repairs_like_a_single_update(filt):
    filt.P[8, 8] = -1.0  # the DVL's block of S is not positive definite
    used = filt.update_batch([Measurement("dvl", 0.0, np.array([0.5, 0.0, 0.0]), np.full(3, 0.01)),
                              Measurement("depth", 0.0, np.array([10.0]), np.array([0.02]))])
    assert used == 2 and filt.counters["repaired"] == 1 and filt.counters["rejected"] == 0
    assert np.linalg.eigvalsh(filt.P).min() > 0.0


def test_bad_configuration_is_rejected(vehicle):
    x0 = vehicle.neutral_state()
    with pytest.raises(ValueError, match=r"NavigationFilter: state_std must be 16 finite numbers > 0"):
        NavigationFilter(vehicle, x0, np.zeros(16))
    with pytest.raises(ValueError, match="NavigationFilter: t0 must be a finite number"):
        NavigationFilter(vehicle, x0, np.full(16, 0.01), t0=float("nan"))
    with pytest.raises(ValueError, match="accel_noise"):
        FilterConfig(accel_noise=(np.nan,) * 8)
    with pytest.raises(ValueError, match="gate_probability"):
        FilterConfig(gate_probability=1.0)
    with pytest.raises(ValueError, match="integrator"):
        FilterConfig(integrator="euler")
    with pytest.raises(ValueError, match="param_std"):
        FilterConfig(param_std=(0.3,) * 5)
    # the three hydrodynamic values only: the CG offset gets its default
    assert FilterConfig(param_std=(0.3, 0.3, 0.003)).param_std == (0.3, 0.3, 0.003, COM_SHIFT_STD)
    with pytest.raises(ValueError, match="theta0"):
        NavigationFilter(vehicle, x0, STD0, theta0=np.zeros(2))
    f = NavigationFilter(vehicle, x0, STD0, gyro_bias=False)
    with pytest.raises(ValueError, match="gyro_bias=True"):
        f.update(Measurement("gyro", 0.0, np.zeros(3), np.full(3, 1e-3)))


def test_usbl_fix_uses_its_clone_after_the_latency(filt):
    """A fix that arrives 0.5 s after its ping updates the position through the clone; the
    clone is then dropped; a ping whose fix never comes is dropped by age."""
    u = np.array([30.0, 0.0, 0.0])
    filt.process(Measurement("usbl_ping", 0.0, None, None), u)
    assert filt.P.shape == (29, 29) and len(filt.clones) == 1
    for k in range(1, 11):
        filt.predict(0.05 * k, u)
    var_before = np.diag(filt.P)[:3].sum()
    p_ping = filt.clones[0].p.copy()
    assert filt.process(Measurement("usbl", 0.0, p_ping + np.array([0.2, -0.1, 0.05]), np.full(3, 0.3)), u)
    assert filt.P.shape == (26, 26) and not filt.clones
    assert np.diag(filt.P)[:3].sum() < var_before
    filt.process(Measurement("usbl_ping", 1.0, None, None), u)
    filt.drop_clones_before(2.5)
    assert not filt.clones and filt.counters["clones_dropped"] == 1 and filt.P.shape == (26, 26)


def test_a_rejected_or_gated_usbl_fix_drops_its_clone(filt):
    """A fix that is not used (non-finite value, zero std, an outlier) drops its ping's
    clone: it is counted as rejected or gated, never later as a clone dropped by age (a
    ping whose fix never came)."""
    u = np.array([30.0, 0.0, 0.0])
    for k, fix in enumerate((np.array([np.nan, 0.0, 0.0]), None, "zero std", "outlier")):
        t = float(k)
        filt.process(Measurement("usbl_ping", t, None, None), u)
        filt.predict(t + 0.5, u)
        assert len(filt.clones) == 1 and filt.P.shape == (29, 29)
        p_ping = filt.clones[0].p
        z, std = fix, np.full(3, 0.3)
        if isinstance(fix, str):
            z = p_ping.copy() if fix == "zero std" else p_ping + 50.0
            std = np.zeros(3) if fix == "zero std" else std
        assert not filt.process(Measurement("usbl", t, z, std), u)
        assert not filt.clones and filt.P.shape == (26, 26)
    filt.drop_clones_before(10.0)
    assert filt.counters["rejected"] == 3 and filt.counters["gated"] == 1
    assert filt.counters["clones_dropped"] == 0 and filt.counters["updates"] == 0


def test_identifiability_report(vehicle, smooth, tvlqr):
    res = simulate(vehicle, tvlqr, smooth, SCENARIOS["europa"], seed=2, duration=6.0)
    rep = identifiability(res)
    assert set(rep["parameters"]) == {"log_added_mass_scale", "log_damping_scale", "buoyancy_surplus",
                                      "com_shift_x", "current_x", "current_y", "current_z"}
    cfg = FilterConfig()
    walks = dict(zip(("log_added_mass_scale", "log_damping_scale", "buoyancy_surplus", "com_shift_x"), cfg.param_walk))
    walks.update(zip(("current_x", "current_y", "current_z"), cfg.current_walk))
    for name, row in rep["parameters"].items():
        # learning only shrinks the std; the random walk grows it by at most walk^2 t
        bound = math.sqrt(row["std_prior"] ** 2 + walks[name] ** 2 * rep["t_final"])
        assert row["std_final"] <= bound * (1 + 1e-9), (name, row["std_final"], bound)
        assert row["identifiable"] == (row["std_final"] <= 0.1 * row["std_prior"])
    with pytest.raises(ValueError, match="no estimator"):
        identifiability(simulate(vehicle, tvlqr, smooth, SCENARIOS["nominal"], seed=0, duration=1.0))
    for bad in (0.0, -0.1, 1.5, float("nan"), "0.1", True):
        with pytest.raises(ValueError, match="threshold"):
            identifiability(res, threshold=bad)


def test_scenario_estimator_override(vehicle, smooth, tvlqr):
    sc = Scenario("x", sensors="navigation", estimator={"gate_probability": 0.5},
                  estimate_error_std=EUROPA_ESTIMATE_ERROR_STD)
    res = simulate(vehicle, tvlqr, smooth, sc, seed=0, duration=2.0)
    assert res.metrics["estimator_gated"] > 0  # a 50 % gate throws away about half


def test_an_estimator_failure_ends_the_run_as_diverged(vehicle, smooth, tvlqr, monkeypatch):
    def broken(self, t, u):
        raise FloatingPointError("NavigationFilter: covariance became non-finite")

    monkeypatch.setattr(NavigationFilter, "predict", broken)
    res = simulate(vehicle, tvlqr, smooth, SCENARIOS["europa"], seed=0, duration=1.0)
    assert res.status == "diverged" and "estimator failed at t = 0.000 s" in res.message
