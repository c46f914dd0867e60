"""``deepleng info``: the vehicle's parameters and a short passive-drift simulation."""

from __future__ import annotations

import numpy as np

from ..rotations import elevation, rpy_to_quat
from ..sim import rk4_step

__all__ = ["passive_drift", "register"]


def passive_drift(vehicle, pitch_deg: float = 10.0, seconds: float = 20.0) -> None:
    """Print a passive-drift simulation: released with a pitch and a sideways push, no input."""
    x = vehicle.make_state(quaternion=rpy_to_quat(0.0, np.radians(pitch_deg), 0.0),
                           linear_velocity=(0.0, 0.1, 0.0))
    u = np.zeros(3)
    dt, steps = 0.01, max(5, int(round(seconds / 0.01)))
    print(f"passive drift from {pitch_deg:+.1f} deg pitch (nose down), 0.1 m/s sway, no input, "
          f"{seconds:.0f} s (RK4, dt = {dt} s):")
    for k in range(steps + 1):
        if k % int(round(steps / 5)) == 0:
            print(f"  t = {k * dt:6.2f} s  position {np.round(x[:3], 4)} m  elevation "
                  f"{np.degrees(elevation(x[3:7])):+7.3f} deg  speed {np.linalg.norm(x[9:12]):.4f} m/s")
        x = rk4_step(vehicle, x, u, dt)


def run(args) -> int:
    from .. import load_vehicle

    vehicle = load_vehicle(args.urdf)
    print(vehicle.summary())
    passive_drift(vehicle, args.pitch_deg, args.seconds)
    return 0


def register(subparsers) -> None:
    """Add the ``info`` sub-command to the ``deepleng`` parser."""
    info = subparsers.add_parser("info", help="print the vehicle's parameters and a passive-drift summary")
    info.add_argument("--urdf", default=None, help="URDF file (default: the packaged deepleng.urdf)")
    info.add_argument("--pitch-deg", type=float, default=10.0, help="initial pitch [deg] (default 10)")
    info.add_argument("--seconds", type=float, default=20.0, help="drift duration [s] (default 20)")
    info.set_defaults(func=run)
