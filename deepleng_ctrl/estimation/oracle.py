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

    def __init__(self, params: dict):
        self.params = {k: v for k, v in params.items() if k in PLANT_PARAMETERS and v is not None
                       and not (np.isscalar(v) and v == PLANT_PARAMETERS[k])}

    @classmethod
    def for_run(cls, scenario, realization: dict) -> "OracleObserver":
        """The oracle of one run: a realization's draws win over the scenario's fixed values."""
        return cls({k: realization.get(k, getattr(scenario, k, None)) for k in PLANT_PARAMETERS})

    def estimate(self, t: float, x: np.ndarray, current: np.ndarray) -> Estimate:
        """The estimate at time ``t`` [s]: state ``x`` (17,), world current (3,) [m/s]."""
        return Estimate(t=float(t), x=x, current=np.array(current, dtype=float), params=dict(self.params))
