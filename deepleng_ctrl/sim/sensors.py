"""What the controller sees of the truth state.

:class:`StateSensor` (a scenario's ``sensors = "state"``) hands the controller the exact
state, optionally perturbed in the tangent chart: ``x_est = integrate(x, n)``,
``n ~ N(0, diag(noise_std^2))``, drawn fresh at every control step from the run's
``noise`` stream (:func:`~deepleng_ctrl.sim.scenarios.run_streams`).
"""

from __future__ import annotations

import numpy as np

__all__ = ["StateSensor"]


class StateSensor:
    """The exact state plus optional tangent-chart noise.

    Parameters
    ----------
    vehicle : Vehicle whose chart ``integrate`` perturbs the state.
    noise_std : (16,) std of the noise in the tangent chart, or None for the exact state.
    rng : numpy Generator of the noise.
    """

    def __init__(self, vehicle, noise_std, rng: np.random.Generator):
        self._vehicle = vehicle
        self._std = None if noise_std is None else np.asarray(noise_std, dtype=float)
        self._rng = rng

    def estimate(self, t: float, x: np.ndarray) -> np.ndarray:
        """(17,) the state the controller is given at time ``t`` [s] for the true state ``x``."""
        if self._std is None:
            return x
        return self._vehicle.integrate(x, self._std * self._rng.standard_normal(16))
