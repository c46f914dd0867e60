"""Closed-loop simulation: scenarios, the truth plant, sensors, the loop, metrics.

* :mod:`.scenarios`   disturbances of a run (:class:`Scenario`, :data:`SCENARIOS`)
* :mod:`.plant`       the truth plant and its actuator limits (:class:`Plant`, :func:`rk4_step`)
* :mod:`.sensors`     what the vehicle sees of the state (exact state, navigation suite)
* :mod:`.observers`   sensors + estimator as the loop uses them
* :mod:`.loop`        :func:`simulate`: one run of a controller on a scenario
* :mod:`.log`         the run's log; :mod:`.metrics` its metrics and :class:`SimResult`
* :mod:`.references`  exact references for tests and benchmarks
"""

from .log import RunLog
from .loop import simulate
from .metrics import SimResult, attitude_error, run_metrics
from .plant import DEFAULT_STEP, Plant, PlantFailure, rk4_step
from .references import cruise_at_thrust, smooth_reference, trim_reference
from .scenarios import DEFAULT_NOISE_STD, SCENARIOS, CurrentProcess, Scenario, get_scenario, run_streams
from .observers import FilterObserver, StateObserver
from .sensors import Measurement, NavigationSensors, SensorConfig, StateSensor

__all__ = ["DEFAULT_NOISE_STD", "DEFAULT_STEP", "SCENARIOS", "CurrentProcess", "FilterObserver", "Measurement",
           "NavigationSensors", "Plant", "PlantFailure", "RunLog", "Scenario", "SensorConfig", "SimResult",
           "StateObserver", "StateSensor", "attitude_error", "cruise_at_thrust", "get_scenario", "rk4_step",
           "run_metrics", "run_streams", "simulate", "smooth_reference", "trim_reference"]
