"""What an estimator hands the controllers: the state, the water current and the
hydrodynamic parameters it believes in, with the covariance of its tangent-space error."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Estimate"]


@dataclass(frozen=True)
class Estimate:
    """An estimate at time ``t``.

    Attributes
    ----------
    t : time [s].
    x : (17,) estimated state ``[q; v]`` (package layout, :mod:`deepleng_ctrl.model.vehicle`).
    current : (3,) estimated world-frame current [m/s].
    params : keyword arguments of :meth:`~deepleng_ctrl.model.vehicle.Vehicle.modified` that
        describe the estimated plant (for example ``added_mass_scale``, ``damping_scale``,
        ``buoyancy_scale``); empty = the nominal model.
    cov : (n, n) covariance of the estimator's tangent-space error (state, then current,
        then parameters, then the gyro bias when the estimator has one, as the navigation
        filter does with an IMU; in the order of ``names``), or None.
    names : labels of the ``n`` error components of ``cov``.
    """

    t: float
    x: np.ndarray
    current: np.ndarray = field(default_factory=lambda: np.zeros(3))
    params: dict = field(default_factory=dict)
    cov: np.ndarray | None = None
    names: tuple = ()

    def model(self, vehicle):
        """The estimated plant: ``vehicle.modified(**params)`` (``vehicle`` itself if none)."""
        return vehicle.modified(**self.params) if self.params else vehicle
