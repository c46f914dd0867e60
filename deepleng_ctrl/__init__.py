"""deepleng_ctrl: agile-maneuver planning and control for an underactuated vectored-thrust AUV.

The pipeline, one subpackage per job (data flows down the list):

* :mod:`~deepleng_ctrl.model`     URDF -> Vehicle: parameters, chart, Fossen terms, dynamics
* :mod:`~deepleng_ctrl.planning`  maneuvers and their trajectory optimization
* :mod:`~deepleng_ctrl.control`   TVLQR and the QP tracker
* :mod:`~deepleng_ctrl.sim`       scenarios, truth plant, sensors, the closed loop, metrics
* :mod:`~deepleng_ctrl.studies`   comparison, reachability, reports
* :mod:`~deepleng_ctrl.viz`       playback and figures
* :mod:`~deepleng_ctrl.cli`       the ``deepleng`` command

Shared small pieces: :mod:`.trajectory`, :mod:`.rotations`, :mod:`.io`.  The entry point is
:func:`load_vehicle`; the README links the design notes in ``docs/``.
"""

from .model import HydroParams, Vehicle, VehicleLimits, default_urdf_path, load_vehicle
from .trajectory import Trajectory

__all__ = ["HydroParams", "Trajectory", "Vehicle", "VehicleLimits", "default_urdf_path", "load_vehicle"]
__version__ = "0.1.0"
