"""What the vehicle sees of the truth state.

Two kinds (a scenario's ``sensors``):

* ``"state"``: :class:`StateSensor` hands the controller the exact state, optionally
  perturbed in the tangent chart: ``x_est = integrate(x, n)``, ``n ~ N(0, diag(noise_std^2))``,
  drawn fresh at every control step from the run's ``noise`` stream
  (:func:`~deepleng_ctrl.sim.scenarios.run_streams`).
* ``"navigation"``: :class:`NavigationSensors`, the suite a vehicle under ice carries, each
  sensor at its own rate with its own noise and its own random stream, in this package's
  frames (world z up, hull FLU, ``x = [q; v]``):

  ============  ===========================================  =====  ======================
  kind          measures                                     rate   noise (1 sigma)
  ============  ===========================================  =====  ======================
  ``ahrs``      attitude ``R_WB Exp(n)`` as a quaternion      100    0.2 deg per axis
  ``gyro``      ``w_B + b_g + n`` (bias random walk)         100    0.07 deg/s per sample
  ``dvl``       ``v_B`` over ground, body axes (dropouts)    5      1 cm/s
  ``depth``     ``-z`` of the hull origin                    5      2 cm
  ``usbl``      ``p_WB`` world, latency 0.5 s, dropouts      1      0.3 m
  ``encoders``  thruster ``(psi, phi, psi_dot, phi_dot)``    100    5e-4 rad, 5e-3 rad/s
  ============  ===========================================  =====  ======================

  Defaults and their sources (datasheet figures of common AUV hardware):

  - AHRS/IMU: Xsens MTi-300 AHRS (roll/pitch 0.2 deg RMS dynamic; gyro noise density
    0.01 deg/s/sqrt(Hz), bias instability 10 deg/h) -- 0.2 deg is used on all three axes,
    since under ice heading comes from a north-seeking FOG (e.g. iXblue Phins: 0.01 deg
    heading) rather than a magnetometer, and 0.2 deg is the pessimistic figure; gyro white
    noise 0.07 deg/s per 100 Hz sample (0.007 deg/s/sqrt(Hz), 0.7 of the MTi-300's density:
    a better-than-datasheet gyro, chosen so, not derived); bias: initial std 0.05 deg/s, random
    walk 1e-4 rad/s/sqrt(s) (not derived from the 10 deg/h instability either: it is faster,
    1e-3 rad/s = 206 deg/h of std after 100 s, so the filter must track a bias that moves more
    than the datasheet's).
  - DVL: Nortek DVL1000 / Teledyne RDI Workhorse Navigator (single-ping std about 0.5-1 cm/s
    at 1 m/s, 2-8 Hz), bottom (or ice-ceiling) lock with 5 % independent dropouts per ping.
  - Pressure depth: Keller Series 33X (0.01-0.02 % of full scale: 2 cm on a 100 m range).
  - USBL: Sonardyne Ranger 2 / Evologics S2C R USBL (0.1-1 % of the slant range: 0.3 m at
    about 30-100 m), 1 Hz interrogation, fix delivered 0.5 s after the ping (acoustic travel
    plus processing), 10 % dropouts.  The vehicle interrogates, so it knows the ping times.
  - Thruster encoders: 12-bit absolute magnetic encoders (quantum 1.5e-3 rad, std
    quantum / sqrt(12) = 4.4e-4 rad, rounded to 5e-4); the rates with 5e-3 rad/s white noise,
    as from the servo drive's own velocity estimate (an assumption: differences of two such
    angles 0.01 s apart would have a std of about 0.06 rad/s, correlated between samples).

  Simplifications (stated, not hidden): all sensors sit at the hull origin (no lever arms);
  the DVL sees the ground velocity (bottom or ice track, not water track); the AHRS output
  is modelled as the true attitude plus white noise (its internal filter is not simulated).

Sample times are multiples of each sensor's period from the run's start, on the plant's
fine-step grid (a period is rounded to a whole number of fine steps; the effective rate is
``1 / (n h)``).  A measurement is a :class:`Measurement` (kind, the time the quantity refers
to, the value, the noise std).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import NamedTuple

import numpy as np
import pinocchio as pin

from ..checks import check_positive

__all__ = ["StateSensor", "Measurement", "SensorConfig", "NavigationSensors", "SENSOR_KINDS"]

SENSOR_KINDS = ("ahrs", "gyro", "dvl", "depth", "usbl", "encoders")


def _state_noise_std(value) -> np.ndarray:
    """``value`` as the (16,) tangent-chart std of :class:`StateSensor`; ValueError naming
    ``StateSensor: noise_std`` unless it is 16 finite numbers >= 0."""
    message = f"StateSensor: noise_std must be None or 16 finite stds >= 0 (tangent chart), got {value!r}"
    try:
        std = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(message) from None
    if std.shape != (16,) or not np.all(np.isfinite(std)) or np.any(std < 0.0):
        raise ValueError(message)
    return std


class StateSensor:
    """The exact state plus optional tangent-chart noise.

    Parameters
    ----------
    vehicle : Vehicle whose chart ``integrate`` perturbs the state.
    noise_std : (16,) std of the noise in the tangent chart, finite and >= 0 (ValueError
        here otherwise, not a broadcast error at the first :meth:`estimate`), or None for
        the exact state.
    rng : numpy Generator of the noise.
    """

    def __init__(self, vehicle, noise_std, rng: np.random.Generator):
        self._vehicle = vehicle
        self._std = None if noise_std is None else _state_noise_std(noise_std)
        self._rng = rng

    def estimate(self, t: float, x: np.ndarray) -> np.ndarray:
        """(17,) the state the controller is given at time ``t`` [s] for the true state ``x``."""
        if self._std is None:
            return x
        return self._vehicle.integrate(x, self._std * self._rng.standard_normal(16))


class Measurement(NamedTuple):
    """One sensor reading.

    kind : one of :data:`SENSOR_KINDS` or ``"usbl_ping"`` (the vehicle interrogated the
        station at ``t``; its fix, if any, follows as ``"usbl"`` with the same ``t``) or
        ``"state"`` (a full-state reading).
    t : time [s] the measured quantity refers to.
    z : the value (shape per kind: ahrs (4,) quaternion (x, y, z, w); gyro (3,) [rad/s];
        dvl (3,) [m/s]; depth (1,) [m]; usbl (3,) [m]; encoders (4,) [rad, rad/s];
        state (17,)); None for a ping.
    std : noise std, one per residual component (ahrs 3 [rad], state 16), None for a ping.
    """

    kind: str
    t: float
    z: np.ndarray | None
    std: np.ndarray | None


@dataclass(frozen=True)
class SensorConfig:
    """Rates [Hz], noise std, dropout probabilities and latency of the navigation suite
    (defaults and their sources: module docstring).  Every field is validated: a rate or
    a measurement noise std of zero or below (the filter rejects readings with a zero std),
    a NaN, a negative bias std or walk or latency, a dropout outside [0, 1) raise ValueError."""

    imu_rate: float = 100.0
    attitude_std: float = math.radians(0.2)          # [rad] per axis
    gyro_std: float = math.radians(0.07)             # [rad/s] per sample
    gyro_bias_std: float = math.radians(0.05)        # [rad/s] initial bias per axis
    gyro_bias_walk: float = 1e-4                     # [rad/s/sqrt(s)]
    dvl_rate: float = 5.0
    dvl_std: float = 0.01                            # [m/s] per axis
    dvl_dropout: float = 0.05
    depth_rate: float = 5.0
    depth_std: float = 0.02                          # [m]
    usbl_rate: float = 1.0
    usbl_std: float = 0.3                            # [m] per axis
    usbl_latency: float = 0.5                        # [s]
    usbl_dropout: float = 0.1
    encoder_rate: float = 100.0
    encoder_angle_std: float = 5e-4                  # [rad]
    encoder_rate_std: float = 5e-3                   # [rad/s]

    def __post_init__(self):
        for name in ("imu_rate", "dvl_rate", "depth_rate", "usbl_rate", "encoder_rate"):
            check_positive(getattr(self, name), f"SensorConfig.{name}")
        for name in ("attitude_std", "gyro_std", "dvl_std", "depth_std", "usbl_std", "encoder_angle_std",
                     "encoder_rate_std"):
            check_positive(getattr(self, name), f"SensorConfig.{name}",
                           note=" (a reading with a zero std is not used by the filter)")
        for name in ("gyro_bias_std", "gyro_bias_walk", "usbl_latency"):
            check_positive(getattr(self, name), f"SensorConfig.{name}", allow_zero=True)
        for name in ("dvl_dropout", "usbl_dropout"):
            p = check_positive(getattr(self, name), f"SensorConfig.{name}", allow_zero=True)
            if p >= 1.0:
                raise ValueError(f"SensorConfig.{name} must be below 1, got {p}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict | None) -> "SensorConfig":
        """The inverse of :meth:`to_dict` (None = the defaults); unknown keys raise ValueError."""
        if data is None:
            return cls()
        unknown = set(data) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"SensorConfig: unknown fields {sorted(unknown)}")
        return cls(**data)


#: the random streams NavigationSensors draws from (keys of ``rngs``)
_SENSOR_STREAMS = ("imu", "dvl", "depth", "usbl", "encoders")
#: sensor kind -> the SensorConfig field of its rate
_RATE_FIELDS = {"imu": "imu_rate", "dvl": "dvl_rate", "depth": "depth_rate", "usbl": "usbl_rate",
                "encoders": "encoder_rate"}


def _period_steps(rate: float, fine_step: float, name: str) -> int:
    """The sample period of ``rate`` [Hz] in whole fine steps; ValueError naming the rate if
    the nearest whole period is more than 1 % off it (a 300 Hz IMU on 2 ms steps would
    otherwise run at 250 Hz, its per-sample noise unchanged)."""
    steps = max(1, int(round(1.0 / (rate * fine_step))))
    achieved = 1.0 / (steps * fine_step)
    if abs(achieved - rate) > 0.01 * rate:
        raise ValueError(f"SensorConfig.{name} = {rate:g} Hz is not a whole number of the plant's "
                         f"{fine_step * 1e3:g} ms fine steps (the nearest is {achieved:g} Hz): choose a rate whose "
                         f"period is a multiple of the step")
    return steps


def _quat_mul_exp(quat, rotvec) -> np.ndarray:
    """``R Exp(rotvec)`` as a quaternion (x, y, z, w), normalized."""
    r = pin.Quaternion(float(quat[3]), float(quat[0]), float(quat[1]), float(quat[2])).toRotationMatrix()
    out = pin.Quaternion(r @ pin.exp3(rotvec))
    out.normalize()
    return np.array([out.x, out.y, out.z, out.w])


class NavigationSensors:
    """The navigation suite of a run, sampled on the plant's fine-step grid.

    Parameters
    ----------
    config : SensorConfig (TypeError otherwise, e.g. for a dict: ``SensorConfig.from_dict``).
    rngs : dict of numpy Generators with keys ``imu``, ``dvl``, ``depth``, ``usbl``,
        ``encoders`` (the run's streams, :func:`~deepleng_ctrl.sim.scenarios.run_streams`;
        ValueError naming the missing keys).
    fine_step : the plant's RK4 step h [s]; sample periods are whole multiples of it (a rate
        more than 1 % off the nearest is refused, ValueError; the USBL latency is rounded to
        whole steps).
    t0 : start time [s] of the run (step 0).

    Attributes
    ----------
    gyro_bias : (3,) the gyro's true bias now [rad/s] (the truth, for NEES).
    periods : dict kind -> period in fine steps.
    """

    def __init__(self, config: SensorConfig, rngs: dict, fine_step: float, t0: float = 0.0):
        if not isinstance(config, SensorConfig):
            raise TypeError(f"NavigationSensors: config must be a SensorConfig (SensorConfig.from_dict makes one "
                            f"from a dict), got {type(config).__name__} {config!r}")
        if not isinstance(rngs, Mapping):
            raise TypeError(f"NavigationSensors: rngs must be a dict of numpy Generators by stream name "
                            f"(run_streams(seed)), got {type(rngs).__name__}")
        missing = [k for k in _SENSOR_STREAMS if k not in rngs]
        if missing:
            raise ValueError(f"NavigationSensors: rngs lacks the streams {missing} (needs {list(_SENSOR_STREAMS)}, as "
                             f"run_streams(seed) gives them), got the keys {sorted(map(str, rngs))}")
        self.config = config
        self.h = check_positive(fine_step, "NavigationSensors: fine_step", "s")
        self.t0 = float(t0)
        c = config
        self.periods = {kind: _period_steps(getattr(c, field), self.h, field) for kind, field in _RATE_FIELDS.items()}
        self._latency_steps = int(round(c.usbl_latency / self.h))
        self._rng = {k: rngs[k] for k in _SENSOR_STREAMS}
        self.gyro_bias = c.gyro_bias_std * self._rng["imu"].standard_normal(3)
        self._pending = []  # (arrival step, Measurement) of USBL fixes in flight
        self._std = {"ahrs": np.full(3, c.attitude_std), "gyro": np.full(3, c.gyro_std),
                     "dvl": np.full(3, c.dvl_std), "depth": np.array([c.depth_std]),
                     "usbl": np.full(3, c.usbl_std),
                     "encoders": np.array([c.encoder_angle_std] * 2 + [c.encoder_rate_std] * 2)}

    def is_due(self, k: int) -> bool:
        """Whether any sensor samples (or a USBL fix arrives) at fine step ``k``."""
        return any(k % p == 0 for p in self.periods.values()) or any(a == k for a, _ in self._pending)

    def next_due(self, k: int) -> int:
        """The first fine step after ``k`` at which :meth:`sample` returns something."""
        nxt = min((k // p + 1) * p for p in self.periods.values())
        for arrival, _ in self._pending:
            if k < arrival < nxt:
                nxt = arrival
        return nxt

    def sample(self, k: int, x: np.ndarray) -> list:
        """The measurements at fine step ``k`` (time ``t0 + k h``) of the true state ``x`` (17,),
        in a fixed order (imu, encoders, dvl, depth, usbl ping, usbl fixes arriving)."""
        t = self.t0 + k * self.h
        out = []
        per = self.periods
        if k % per["imu"] == 0:
            out.extend(self._imu(t, x, per["imu"] * self.h, first=(k == 0)))
        if k % per["encoders"] == 0:
            out.append(self._noisy("encoders", t, np.concatenate([x[7:9], x[15:17]])))
        if k % per["dvl"] == 0 and self._rng["dvl"].random() >= self.config.dvl_dropout:
            out.append(self._noisy("dvl", t, x[9:12]))
        if k % per["depth"] == 0:
            out.append(self._noisy("depth", t, np.array([-x[2]])))
        if k % per["usbl"] == 0:
            out.append(Measurement("usbl_ping", t, None, None))
            rng = self._rng["usbl"]
            noise = self._std["usbl"] * rng.standard_normal(3)
            if rng.random() >= self.config.usbl_dropout:
                self._pending.append((k + self._latency_steps, Measurement("usbl", t, x[:3] + noise,
                                                                           self._std["usbl"])))
        arrived = [m for a, m in self._pending if a <= k]
        if arrived:
            self._pending = [(a, m) for a, m in self._pending if a > k]
            out.extend(arrived)
        return out

    def _noisy(self, kind: str, t: float, value: np.ndarray) -> Measurement:
        std = self._std[kind]
        return Measurement(kind, t, value + std * self._rng[kind].standard_normal(value.shape[0]), std)

    def _imu(self, t: float, x: np.ndarray, period: float, first: bool) -> list:
        c, rng = self.config, self._rng["imu"]
        if not first:  # the bias walks between samples
            self.gyro_bias = self.gyro_bias + c.gyro_bias_walk * math.sqrt(period) * rng.standard_normal(3)
        att = _quat_mul_exp(x[3:7], self._std["ahrs"] * rng.standard_normal(3))
        gyro = x[12:15] + self.gyro_bias + self._std["gyro"] * rng.standard_normal(3)
        return [Measurement("ahrs", t, att, self._std["ahrs"]), Measurement("gyro", t, gyro, self._std["gyro"])]
