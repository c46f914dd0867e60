"""deepleng_ctrl: agile-maneuver planning and control for an underactuated vectored-thrust AUV.

The public entry point is :func:`load_vehicle`; see the README for the state layout, the
tangent chart and the command-line tools.
"""

from .hydro import HydroParams
from .vehicle import Vehicle, VehicleLimits, default_urdf_path, load_vehicle

__all__ = ["HydroParams", "Vehicle", "VehicleLimits", "default_urdf_path", "load_vehicle"]
__version__ = "0.1.0"
