"""The loop's observers: what turns the truth plant into the :class:`Estimate` a controller
gets, and how the plant is stepped so that the sensors see it at their own rates.

* :class:`StateObserver` (``sensors = "state"``, a controller without ``needs_estimator``):
  today's :class:`~.sensors.StateSensor`; the plant is stepped in one piece per control
  period (the numbers of every existing scenario are unchanged).
* :class:`FilterObserver`: the :class:`~deepleng_ctrl.estimation.ekf.NavigationFilter`,
  fed either by the :class:`~.sensors.NavigationSensors` (``sensors = "navigation"``; the
  plant is stepped in chunks that end on the sensors' sample times) or, for
  ``sensors = "state"`` and an adaptive controller, by one full-state reading per control
  step (the StateSensor's output, with the noise std it was given or a small floor).

Both have ``estimate(t, x, u_prev) -> Estimate`` (``u_prev`` the input applied over the
period that ends at ``t``) and ``advance(plant, u_app, current, n_sub)``.
"""

from __future__ import annotations

import numpy as np

from ..estimation.estimate import Estimate
from ..estimation.ekf import NavigationFilter, _vec
from .sensors import SENSOR_KINDS, Measurement, NavigationSensors, StateSensor

__all__ = ["StateObserver", "FilterObserver", "FULL_STATE_STD_FLOOR", "DECIMATED_KINDS"]

# the std a full-state reading is given when the scenario's state is exact: 1 mm, 1 mrad,
# 1 mm/s, 1 mrad/s (a positive R keeps the update well conditioned)
FULL_STATE_STD_FLOOR = np.array([1e-3] * 8 + [1e-3] * 8)
# high-rate readings the filter takes once per control step (the newest): docs/estimation.md
DECIMATED_KINDS = ("ahrs", "gyro", "encoders")


class StateObserver:
    """The exact (or noisy) state as an :class:`Estimate` without current or parameters."""

    uses_filter = False

    def __init__(self, sensor: StateSensor):
        self.sensor = sensor

    def estimate(self, t: float, x: np.ndarray, u_prev: np.ndarray) -> Estimate:
        return Estimate(t=t, x=self.sensor.estimate(t, x))

    def advance(self, plant, u_app, current, n_sub: int) -> None:
        plant.advance(u_app, current, n_sub)


class FilterObserver:
    """The navigation filter fed by the sensors (or by full-state readings).

    Parameters
    ----------
    filt : NavigationFilter (its ``t`` is the run's start).
    sensors : NavigationSensors, or None for full-state readings from ``state_sensor``.
    state_sensor : StateSensor of the full-state readings (used when ``sensors`` is None).
        One of ``sensors`` and ``state_sensor`` is needed (ValueError here otherwise: the
        filter would have nothing to read).
    state_std : (16,) std given to a full-state reading (floored at :data:`FULL_STATE_STD_FLOOR`).
    decimate : kinds taken once per control step (the newest reading of the period).
    """

    uses_filter = True

    def __init__(self, filt: NavigationFilter, sensors: NavigationSensors | None = None, *,
                 state_sensor: StateSensor | None = None, state_std=None, decimate=DECIMATED_KINDS):
        if sensors is None and state_sensor is None:
            raise ValueError("FilterObserver: needs sensors (NavigationSensors) or state_sensor (StateSensor) to "
                             "feed the filter, got neither")
        self.filter = filt
        self.sensors = sensors
        self.state_sensor = state_sensor
        # a reading's std is at least the floor (a zero std would reject every reading)
        if state_std is None:
            self.state_std = FULL_STATE_STD_FLOOR
        else:  # in the tangent chart
            self.state_std = np.maximum(_vec(state_std, 16, "state_std", owner="FilterObserver: "),
                                        FULL_STATE_STD_FLOOR)
        if isinstance(decimate, str) or any(k not in SENSOR_KINDS for k in decimate):
            raise ValueError(f"FilterObserver: decimate must be a sequence of sensor kinds from {SENSOR_KINDS}, "
                             f"got {decimate!r}")
        self.decimate = tuple(decimate)
        self._buffer: list = []
        self._k = 0  # fine step of the plant
        self.skipped = 0
        if sensors is not None:
            self._max_age = sensors.config.usbl_latency + 2.0 / sensors.config.usbl_rate

    def start(self, x0: np.ndarray) -> None:
        """The sensors' readings at step 0 (time t0) of the true initial state."""
        if self.sensors is not None:
            self._buffer.extend(self.sensors.sample(0, x0))

    def _readings(self, t: float, x: np.ndarray) -> list:
        if self.sensors is None:
            return [Measurement("state", t, self.state_sensor.estimate(t, x), self.state_std)]
        buf, self._buffer = self._buffer, []
        newest = {}
        for m in buf:
            if m.kind in self.decimate:
                newest[m.kind] = max(newest.get(m.kind, m.t), m.t)
        keep = [m for m in buf if m.kind not in self.decimate or m.t == newest[m.kind]]
        self.skipped += len(buf) - len(keep)
        return keep

    def estimate(self, t: float, x: np.ndarray, u_prev: np.ndarray) -> Estimate:
        filt = self.filter
        filt.process_all(self._readings(t, x), u_prev)
        filt.predict(t, u_prev)
        if self.sensors is not None:
            filt.drop_clones_before(t - self._max_age)
        return filt.estimate()

    def advance(self, plant, u_app, current, n_sub: int) -> None:
        sensors = self.sensors
        if sensors is None:
            plant.advance(u_app, current, n_sub)
            return
        k, k_end = self._k, self._k + n_sub
        while k < k_end:
            nxt = min(sensors.next_due(k), k_end)
            plant.advance(u_app, current, nxt - k)
            k = nxt
            if sensors.is_due(k):
                self._buffer.extend(sensors.sample(k, plant.state()))
        self._k = k

    def counters(self) -> dict:
        return {**self.filter.counters, "skipped": self.skipped}
