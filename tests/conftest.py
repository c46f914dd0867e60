"""Shared fixtures: the default vehicle and seeded random states."""

from __future__ import annotations

import os
import shutil

import numpy as np
import pytest

from deepleng_ctrl import load_vehicle


@pytest.fixture(scope="session")
def vehicle():
    return load_vehicle()


@pytest.fixture(scope="module")
def smooth(vehicle):
    """A smooth 12 s reference on the exact dynamics (:func:`deepleng_ctrl.sim.smooth_reference`)."""
    from deepleng_ctrl.sim import smooth_reference

    return smooth_reference(vehicle, 12.0)


@pytest.fixture(scope="module")
def tvlqr(vehicle, smooth):
    """TVLQR on :func:`smooth` at 0.05 s."""
    from deepleng_ctrl.control.tvlqr import TVLQR

    return TVLQR(vehicle, smooth, 0.05)


def random_state(vehicle, rng: np.random.Generator, *, speed: float = 1.0) -> np.ndarray:
    """A random state: arbitrary position and orientation, thruster within its limits,
    hull speeds of order ``speed``, moving joints."""
    lim = vehicle.limits
    quat = rng.normal(size=4)
    return vehicle.make_state(
        position=rng.uniform(-5, 5, 3),
        quaternion=quat,
        thruster=rng.uniform(0.9 * lim.angle_lower, 0.9 * lim.angle_upper),
        linear_velocity=speed * rng.normal(size=3),
        angular_velocity=0.5 * speed * rng.normal(size=3),
        thruster_rates=rng.uniform(-1.0, 1.0, 2),
    )


def random_input(vehicle, rng: np.random.Generator) -> np.ndarray:
    return rng.uniform(0.8 * vehicle.limits.u_lower, 0.8 * vehicle.limits.u_upper)


def rk4(vehicle, x, u, dt, steps, current=None):
    """``steps`` fixed RK4 steps (:func:`deepleng_ctrl.sim.rk4_step`, no actuator limits).
    ``u`` is an input (3,) or a function ``u(x)`` evaluated once per step (zero-order hold)."""
    from deepleng_ctrl.sim import rk4_step

    policy = u if callable(u) else (lambda _x, _u=np.asarray(u, dtype=float): _u)
    for _ in range(steps):
        x = rk4_step(vehicle, x, policy(x), dt, current)
    return x


def central(fun, n, h):
    """Fourth-order central differences of ``fun(s * e_j)`` at ``s = 0`` for ``j < n``
    (truncation O(h^4), round-off O(eps / h): about 1e-11 relative at h = 1e-4)."""
    cols = []
    for j in range(n):
        e = np.zeros(n)
        e[j] = h
        cols.append((-fun(2 * e) + 8 * fun(e) - 8 * fun(-e) + fun(-2 * e)) / (12 * h))
    return np.stack(cols, axis=1)


def assert_close(actual, expected, rtol, atol=0.0, what="value"):
    """Element-wise ``|a - e| <= atol + rtol * |e|``; the message names the worst entry."""
    actual = np.asarray(actual, dtype=float)
    expected = np.asarray(expected, dtype=float)
    assert actual.shape == expected.shape, f"{what}: shape {actual.shape} != {expected.shape}"
    err = np.abs(actual - expected)
    tol = atol + rtol * np.abs(expected)
    ratio = err / np.maximum(tol, 1e-300)
    worst = np.unravel_index(int(np.argmax(ratio)), ratio.shape) if ratio.size else ()
    assert np.all(err <= tol), (
        f"{what}: worst entry {worst}: got {actual[worst]:.12g}, expected {expected[worst]:.12g} "
        f"(error {err[worst]:.3g} > tolerance {tol[worst]:.3g})")


def hold_thruster(f: float, kp: float = 2.0, kd: float = 0.3):
    """Input policy: constant thrust ``f``, thruster joints held at 0 by a stiff PD.

    With zero joint torques the gimbal is free and the thruster swivels (the thrust passes
    through the pivot, so nothing holds it): any test that flies needs the joints held."""
    return lambda x: np.array([f, -kp * x[7] - kd * x[15], -kp * x[8] - kd * x[16]])


def find_chromium():
    for name in (os.environ.get("DEEPLENG_CHROMIUM"), "chromium", "chromium-browser", "google-chrome"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


@pytest.fixture(scope="session")
def chromium():
    """Path of a headless chromium; skips without one (fails under CI=true, where .ci/run installs it)."""
    exe = find_chromium()
    if exe is None:
        if os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no"):
            pytest.fail("CI is set but chromium was not found (apt-get install -y chromium)")
        pytest.skip("chromium not found (apt-get install -y chromium); set CI=true to make this a failure")
    return exe
