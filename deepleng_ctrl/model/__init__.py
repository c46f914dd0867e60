"""The vehicle model: URDF -> :class:`Vehicle` (parameters, limits, the tangent chart), the
Fossen hydrodynamic terms, the numeric dynamics with exact derivatives, and the CasADi mirror.

* :mod:`.vehicle`   loading, parameters, limits, the chart (``integrate`` / ``difference``)
* :mod:`.hydro`     added mass, Munk moments, damping, buoyancy, current (Fossen 2021)
* :mod:`.dynamics`  forward dynamics and its analytic derivatives (Pinocchio)
* :mod:`.symbolic`  the same equations over ``casadi.SX`` (for the planner and NMPC)

Derivations and conventions: ``docs/model.md``.
"""

from .hydro import HydroParams
from .vehicle import Vehicle, VehicleLimits, default_urdf_path, load_vehicle

__all__ = ["HydroParams", "Vehicle", "VehicleLimits", "default_urdf_path", "load_vehicle"]
