"""``deepleng info``: the vehicle's parameters and a short passive-drift simulation."""

from __future__ import annotations

import math

import numpy as np

from ..rotations import elevation, rpy_to_quat
from ..sim import rk4_step

__all__ = ["check_drift_options", "passive_drift", "register"]


def check_drift_options(pitch_deg: float, seconds: float) -> None:
    """ValueError naming the option unless the pitch is a finite angle in (-90, 90) deg and
    the duration a positive finite number of seconds."""
    if not (math.isfinite(pitch_deg) and -90.0 < pitch_deg < 90.0):
        raise ValueError(f"--pitch-deg must be a finite angle in (-90, 90) deg, got {pitch_deg}")
    if not (math.isfinite(seconds) and seconds > 0.0):
        raise ValueError(f"--seconds must be a positive finite duration [s], got {seconds}")


def passive_drift(vehicle, pitch_deg: float = 10.0, seconds: float = 20.0) -> None:
    """Print a passive-drift simulation: released with a pitch [deg] and a sideways push, no
    input, for ``seconds`` [s] (> 0; at least 0.05 s are simulated)."""
    check_drift_options(pitch_deg, seconds)
    x = vehicle.make_state(quaternion=rpy_to_quat(0.0, np.radians(pitch_deg), 0.0),
                           linear_velocity=(0.0, 0.1, 0.0))
    u = np.zeros(3)
    dt, steps = 0.01, max(5, int(round(seconds / 0.01)))
    print(f"passive drift from {pitch_deg:+.1f} deg pitch (nose down), 0.1 m/s sway, no input, "
          f"{steps * dt:g} s (RK4, dt = {dt} s):")
    for k in range(steps + 1):
        if k % int(round(steps / 5)) == 0:
            print(f"  t = {k * dt:6.2f} s  position {np.round(x[:3], 4)} m  elevation "
                  f"{np.degrees(elevation(x[3:7])):+7.3f} deg  speed {np.linalg.norm(x[9:12]):.4f} m/s")
        x = rk4_step(vehicle, x, u, dt)


def run(args) -> int:
    from .. import load_vehicle

    check_drift_options(args.pitch_deg, args.seconds)  # before loading anything
    vehicle = load_vehicle(args.urdf)
    print(vehicle.summary())
    passive_drift(vehicle, args.pitch_deg, args.seconds)
    return 0


def register(subparsers) -> None:
    """Add the ``info`` sub-command to the ``deepleng`` parser."""
    info = subparsers.add_parser("info", help="print the vehicle's parameters and a passive-drift summary",
                                 description="Print the vehicle's parameters (masses, added mass, damping, limits) "
                                             "and simulate it drifting with no thrust from a pitched start.")
    info.add_argument("--urdf", default=None, help="URDF file (default: the packaged deepleng.urdf)")
    info.add_argument("--pitch-deg", type=float, default=10.0, help="initial pitch [deg] (default 10)")
    info.add_argument("--seconds", type=float, default=20.0, help="drift duration [s] (default 20)")
    info.set_defaults(func=run)
