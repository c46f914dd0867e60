"""Exact references for tests and benchmarks: trajectories that solve the dynamics by
construction (a straight trim cruise, the open-loop response to smooth inputs)."""

from __future__ import annotations

import math

import numpy as np

from ..checks import check_integer, check_positive
from ..trajectory import Trajectory
from .plant import _rk4

__all__ = ["cruise_at_thrust", "smooth_reference", "trim_reference"]


def cruise_at_thrust(vehicle, thrust: float = 30.0):
    """Straight level cruise at a given thrust: the surge speed where the drag equals ``thrust``
    [N] (the inverse of :func:`deepleng_ctrl.planning.maneuvers.cruise_trim`, which takes the speed).

    Returns ``(x, u)``: state (17,) at the origin, level, thruster centred, body velocity
    ``(s, 0, 0)``; input ``(thrust, 0, 0)``.  Raises ValueError if the accelerations do not
    vanish to 1e-9 (the vehicle has no such trim).
    """
    from scipy.optimize import brentq

    u = np.array([float(thrust), 0.0, 0.0])
    vehicle.check_u(u)

    def surge_acc(s):
        return vehicle.dynamics(vehicle.make_state(linear_velocity=(s, 0.0, 0.0)), u)[8]

    hi = 1.0
    while surge_acc(hi) * surge_acc(-hi) > 0.0 and hi < 100.0:
        hi *= 2.0
    speed = brentq(surge_acc, -hi, hi, xtol=1e-14)
    x = vehicle.make_state(linear_velocity=(speed, 0.0, 0.0))
    acc = vehicle.dynamics(x, u)[8:]
    if np.abs(acc).max() > 1e-9:
        raise ValueError(f"no straight level trim at thrust {thrust} N: residual accelerations {acc}")
    return x, u


def trim_reference(vehicle, thrust: float = 30.0, duration: float = 10.0, *, yaw: float = 0.0,
                   position=(0.0, 0.0, 0.0)) -> Trajectory:
    """An exact reference: straight level cruise (:func:`cruise_at_thrust`) along heading ``yaw``
    [rad] from ``position`` (3,) [m] for ``duration`` [s] (2 knots; straight lines interpolate
    exactly)."""
    x0, u = cruise_at_thrust(vehicle, thrust)
    x0[:3] = position
    x0[3:7] = [0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0)]
    x1 = x0.copy()
    x1[:3] += duration * x0[9] * np.array([math.cos(yaw), math.sin(yaw), 0.0])
    return Trajectory([0.0, duration], [x0, x1], [u, u],
                      metadata={"kind": "plan", "maneuver": "cruise_trim", "thrust": float(thrust)})


def smooth_reference(vehicle, duration: float = 8.0, *, step: float = 0.002, knot_every: int = 5,
                     thrust=(20.0, 45.0), psi_amplitude: float = 0.12, phi_amplitude: float = 0.15) -> Trajectory:
    """An exact, time-varying reference: the open-loop response to smooth inputs.

    The thrust ramps from ``thrust[0]`` to ``thrust[1]`` [N] over 2 s; the thruster angles are
    servoed along sines (amplitudes [rad], 0.6 and 0.8 rad/s) by a joint PD whose torques are
    part of the recorded input, so ``(x, u)`` solve the dynamics (RK4 at ``step``, knots every
    ``knot_every`` steps; ``u`` is smooth, so ``Trajectory.input``'s linear interpolation
    reproduces it to ~1e-6).  The hull turns, pitches and climbs: a 3-D curving path.
    """
    check_positive(duration, "smooth_reference: duration", "s")
    check_positive(step, "smooth_reference: step", "s")
    check_integer(knot_every, "smooth_reference: knot_every", 1)
    x = vehicle.make_state(linear_velocity=(0.3, 0.0, 0.0))
    model, nq = vehicle.model, vehicle.nq
    ts, xs, us = [], [], []
    n = round(duration / step)
    for i in range(n + 1):
        t = i * step
        u = np.array([thrust[0] + (thrust[1] - thrust[0]) * min(t / 2.0, 1.0),
                      5.0 * (psi_amplitude * math.sin(0.6 * t) - x[7]) - x[15],
                      5.0 * (phi_amplitude * math.sin(0.8 * t) - x[8]) - x[16]])
        if i % knot_every == 0 or i == n:
            ts.append(t)
            xs.append(x.copy())
            us.append(u)
        q, v = _rk4(vehicle, model, x[:nq], x[nq:], u, step, None)
        x = np.concatenate([q, v])
    return Trajectory(ts, xs, us, metadata={"kind": "plan", "maneuver": "smooth_reference"})
