"""The vehicle's dynamics against an independent 6-DoF implementation of Fossen's equations.

The reference below is written from the book (Fossen 2021), not from the package: M_RB with
the CG offset (eq. 3.44), C_RB and C_A in the Kirchhoff/``m2c`` form (eqs. 3.46, 6.43),
linear plus quadratic damping, restoring forces from weight at r_G and buoyancy at r_B, the
thrust of a thruster at the pivot, and a current through the relative velocity
(eqs. 10.1-10.7).  It needs a hull-only vehicle, so the test vehicle's thruster bodies get
negligible mass (1e-7 kg) and inertia.
"""

from __future__ import annotations

import re

import numpy as np
import pytest

from deepleng_ctrl import default_urdf_path, load_vehicle
from conftest import assert_close


def S(a):
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def m2c(m, nu):
    """Fossen's m2c: Coriolis-centripetal matrix from a 6x6 mass matrix (eq. 3.46 / 6.43)."""
    m = 0.5 * (m + m.T)
    nu1, nu2 = nu[:3], nu[3:]
    p1 = m[:3, :3] @ nu1 + m[:3, 3:] @ nu2
    p2 = m[3:, :3] @ nu1 + m[3:, 3:] @ nu2
    c = np.zeros((6, 6))
    c[:3, 3:] = -S(p1)
    c[3:, :3] = -S(p1)
    c[3:, 3:] = -S(p2)
    return c


def quat_to_R(qx, qy, qz, qw):
    return np.array([
        [1 - 2 * (qy**2 + qz**2), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
        [2 * (qx * qy + qz * qw), 1 - 2 * (qx**2 + qz**2), 2 * (qy * qz - qx * qw)],
        [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx**2 + qy**2)],
    ])


def fossen_acceleration(params, q, nu, u, current):
    """Hull acceleration nu_dot (6,) from Fossen's equations (FLU body, world z up)."""
    m, r_g, i_g = params["m"], params["r_g"], params["I_g"]
    ma, dl, dq = params["M_A"], params["D_lin"], params["D_quad"]
    w_weight, b, r_b = params["W"], params["B"], params["r_b"]
    r_p = params["r_pivot"]
    R = quat_to_R(*q[3:7])
    # M_RB about the body origin (eq. 3.44)
    m_rb = np.zeros((6, 6))
    m_rb[:3, :3] = m * np.eye(3)
    m_rb[:3, 3:] = -m * S(r_g)
    m_rb[3:, :3] = m * S(r_g)
    m_rb[3:, 3:] = i_g - m * S(r_g) @ S(r_g)
    v_c = R.T @ current
    nu_c = np.concatenate([v_c, np.zeros(3)])
    nu_r = nu - nu_c
    nu_c_dot = np.concatenate([-S(nu[3:]) @ v_c, np.zeros(3)])
    # restoring forces g(eta) (eq. 4.6 with z up): weight down at r_G, buoyancy up at r_B
    f_g = R.T @ np.array([0.0, 0.0, -w_weight])
    f_b = R.T @ np.array([0.0, 0.0, b])
    g_eta = -np.concatenate([f_g + f_b, np.cross(r_g, f_g) + np.cross(r_b, f_b)])
    psi, phi = q[7], q[8]
    d = np.array([np.cos(phi) * np.cos(psi), np.cos(phi) * np.sin(psi), -np.sin(phi)])
    tau = np.concatenate([u[0] * d, np.cross(r_p, u[0] * d)])
    damping = dl @ nu_r + dq * np.abs(nu_r) * nu_r
    rhs = tau - m2c(m_rb, nu) @ nu - m2c(ma, nu_r) @ nu_r - damping - g_eta + ma @ nu_c_dot
    return np.linalg.solve(m_rb + ma, rhs)


@pytest.fixture(scope="module")
def hull_only(tmp_path_factory):
    text = default_urdf_path().read_text()
    # negligible thruster bodies: the reference is a single rigid hull
    text = re.sub(r'<mass value="(0\.2|1\.3)"/>', '<mass value="1e-7"/>', text)
    text = re.sub(r'ixx="0\.0(01|08)" ixy="0" ixz="0" iyy="0\.0(01|12)" iyz="0" izz="0\.0(01|12)"',
                  'ixx="1e-9" ixy="0" ixz="0" iyy="1e-9" iyz="0" izz="1e-9"', text)
    path = tmp_path_factory.mktemp("urdf") / "hull_only.urdf"
    path.write_text(text)
    vehicle = load_vehicle(path)
    assert vehicle.mass == pytest.approx(114.5, abs=1e-6)
    inertia = vehicle.model.inertias[1]
    h = vehicle.hydro
    params = {
        "m": inertia.mass, "r_g": inertia.lever.copy(), "I_g": inertia.inertia.copy(),
        "M_A": h.added_mass, "D_lin": h.linear_damping, "D_quad": h.quadratic_damping,
        "W": vehicle.weight, "B": h.buoyancy, "r_b": h.center_of_buoyancy,
        "r_pivot": np.array([-1.325, 0.0, 0.0]),
    }
    return vehicle, params


@pytest.mark.parametrize("seed", range(6))
def test_hull_acceleration_matches_fossen(hull_only, seed):
    vehicle, params = hull_only
    rng = np.random.default_rng(seed)
    lim = vehicle.limits
    x = vehicle.make_state(position=rng.normal(size=3), quaternion=rng.normal(size=4),
                           thruster=rng.uniform(lim.angle_lower, lim.angle_upper),
                           linear_velocity=rng.normal(size=3), angular_velocity=0.5 * rng.normal(size=3))
    u = np.array([rng.uniform(-70, 70), 0.0, 0.0])
    current = rng.normal(scale=0.3, size=3)
    a = vehicle.acceleration(x[:9], x[9:], u, current)
    a_ref = fossen_acceleration(params, x[:9], x[9:15], u, current)
    assert_close(a[:6], a_ref, rtol=1e-6, atol=1e-6 * np.abs(a_ref).max(), what="hull acceleration")
