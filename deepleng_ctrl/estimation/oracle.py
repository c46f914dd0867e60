"""The oracle observer: hands a controller the TRUE current and plant parameters of a run.

Not an estimator: an upper-bound baseline (what an adaptive controller could do if its
estimator were perfect) and the stand-in that the adaptive trackers
(:mod:`deepleng_ctrl.control.adaptive`) were developed against before the navigation
filter existed.  The state it hands over is the one the scenario's sensor gives (the exact
state, plus the scenario's noise if it has any); the current is the simulator's current at
that instant (constant part plus the slowly varying part); the parameters are the
scenario's realization (:meth:`~deepleng_ctrl.sim.scenarios.Scenario.realize`) as
:meth:`~deepleng_ctrl.model.vehicle.Vehicle.modified` keyword arguments.
"""

from __future__ import annotations

import numpy as np

from .estimate import Estimate

__all__ = ["OracleObserver", "PLANT_PARAMETERS"]

# the Vehicle.modified keywords a scenario can change, and their "unchanged" values
PLANT_PARAMETERS = {"added_mass_scale": 1.0, "damping_scale": 1.0, "buoyancy_scale": 1.0, "fluid_density": None,
                    "com_shift": None}


class OracleObserver:
    """The truth as an :class:`~deepleng_ctrl.estimation.estimate.Estimate`.

    Parameters
    ----------
    params : ``Vehicle.modified`` keyword arguments of the truth plant (only those that
        differ from the nominal vehicle are kept).
    """

    name = "oracle"
    uses_filter = False

    def __init__(self, params: dict, state_sensor=None, current=None):
        self.params = {k: v for k, v in params.items() if k in PLANT_PARAMETERS and v is not None
                       and not (np.isscalar(v) and v == PLANT_PARAMETERS[k])}
        self._sensor = state_sensor
        self._current = current

    @classmethod
    def for_run(cls, scenario, realization: dict, state_sensor=None, current=None) -> "OracleObserver":
        """The oracle of one run: a realization's draws win over the scenario's fixed values.
        ``state_sensor`` (``estimate(t, x)``) gives the state handed over (None: the exact
        state); ``current`` () -> (3,) the simulator's current now [m/s] (None: still water)."""
        return cls({k: realization.get(k, getattr(scenario, k, None)) for k in PLANT_PARAMETERS},
                   state_sensor, current)

    def estimate(self, t: float, x: np.ndarray, u_prev=None) -> Estimate:
        """The estimate at time ``t`` [s] for the true state ``x`` (17,): the sensed state,
        the true world current (3,) [m/s] and the true parameters (the loop's observer
        protocol, :mod:`deepleng_ctrl.sim.observers`; ``u_prev`` is not needed)."""
        x_est = x if self._sensor is None else self._sensor.estimate(t, x)
        current = np.zeros(3) if self._current is None else np.array(self._current(), dtype=float)
        return Estimate(t=float(t), x=x_est, current=current, params=dict(self.params))

    def advance(self, plant, u_app, current, n_sub: int) -> None:
        """Step the plant in one piece per control period (no sensors to serve)."""
        plant.advance(u_app, current, n_sub)
