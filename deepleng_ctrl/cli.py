"""The ``deepleng`` command.

Sub-commands live in their own modules, each exposing ``register(subparsers)`` that adds a
parser whose ``func(args) -> int`` runs it:

* ``info``      vehicle parameters and a short passive-drift simulation (this module)
* ``plan``      trajectory optimization (:mod:`deepleng_ctrl.plan_cli`)
* ``view``      meshcat playback and HTML export (:mod:`deepleng_ctrl.view_cli`)
* ``compare``   controller comparison (:mod:`deepleng_ctrl.compare`)
* ``run``       the main job: plan, track, compare, report (:mod:`deepleng_ctrl.mainjob`)
* ``reachability``  could the missed runs of a comparison have reached the goal
  (:mod:`deepleng_ctrl.reachability`)
"""

from __future__ import annotations

import argparse
import importlib
import sys

import numpy as np

__all__ = ["main", "build_parser"]

_SUBCOMMAND_MODULES = (
    "deepleng_ctrl.plan_cli",
    "deepleng_ctrl.view_cli",
    "deepleng_ctrl.compare",
    "deepleng_ctrl.mainjob",
    "deepleng_ctrl.reachability",
)


def passive_drift(vehicle, pitch_deg: float = 10.0, seconds: float = 20.0) -> None:
    """Print a passive-drift simulation: released with a pitch and a sideways push, no input."""
    from .rotations import elevation, rpy_to_quat
    from .sim import rk4_step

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


def _cmd_info(args) -> int:
    from . import load_vehicle

    vehicle = load_vehicle(args.urdf)
    print(vehicle.summary())
    passive_drift(vehicle, args.pitch_deg, args.seconds)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="deepleng", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    info = sub.add_parser("info", help="print the vehicle's parameters and a passive-drift summary")
    info.add_argument("--urdf", default=None, help="URDF file (default: the packaged deepleng.urdf)")
    info.add_argument("--pitch-deg", type=float, default=10.0, help="initial pitch [deg] (default 10)")
    info.add_argument("--seconds", type=float, default=20.0, help="drift duration [s] (default 20)")
    info.set_defaults(func=_cmd_info)
    for name in _SUBCOMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:
                raise
            continue
        module.register(sub)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError, FileExistsError) as exc:
        print(f"deepleng {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"deepleng {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
