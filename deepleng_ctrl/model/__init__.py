"""The vehicle model: URDF -> :class:`Vehicle` (parameters, limits, the tangent chart), the
Fossen hydrodynamic terms, the numeric dynamics with exact derivatives, and the CasADi mirror.

* :mod:`.vehicle`   loading, parameters, limits, the chart (``integrate`` / ``difference``)
* :mod:`.hydro`     added mass, Munk moments, damping, buoyancy, current (Fossen 2021)
* :mod:`.dynamics`  forward dynamics and its analytic derivatives (Pinocchio)
* :mod:`.parameters` the dynamics as a function of the hydrodynamic unknowns and the current,
  with exact derivatives (for the estimator)
* :mod:`.symbolic`  the same equations over ``casadi.SX`` (for the planner and NMPC)

Derivations and conventions: ``docs/model.md``.
"""

from .hydro import HydroParams
from .parameters import PARAMETER_NAMES, ParametricDynamics, modified_kwargs
from .vehicle import Vehicle, VehicleLimits, default_urdf_path, load_vehicle

__all__ = ["PARAMETER_NAMES", "HydroParams", "ParametricDynamics", "Vehicle", "modified_kwargs", "VehicleLimits", "default_urdf_path", "load_vehicle"]
