"""Physical laws that the vehicle's dynamics must obey (each test fails on a sign/frame error)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from deepleng_ctrl.rotations import elevation, quat_to_matrix, rpy_to_quat
from conftest import assert_close, hold_thruster, rk4


def mechanical_energy(vehicle, x):
    """Kinetic energy 1/2 v'(M_RB + M_A)v plus the potential of weight and buoyancy."""
    q, v = x[:9], x[9:]
    kinetic = 0.5 * v @ vehicle.mass_matrix(q) @ v
    weight_pot = pin.computePotentialEnergy(vehicle.model, vehicle.data, q)
    z_cb = x[2] + (quat_to_matrix(x[3:7]) @ vehicle.hydro.center_of_buoyancy)[2]
    return kinetic + weight_pot - vehicle.hydro.buoyancy * z_cb


def test_energy_conserved_without_damping_and_thrust(vehicle):
    ideal = vehicle.modified(damping_scale=0.0)
    x = ideal.make_state(quaternion=rpy_to_quat(0.2, -0.3, 0.1), thruster=(0.2, -0.1),
                         linear_velocity=(1.0, 0.3, -0.2), angular_velocity=(0.3, -0.2, 0.25),
                         thruster_rates=(0.5, -0.4))
    u = np.zeros(3)
    e0 = mechanical_energy(ideal, x)
    x1 = rk4(ideal, x, u, 1e-3, 3000)
    e1 = mechanical_energy(ideal, x1)
    assert abs(e1 - e0) < 1e-7 * abs(e0), f"energy drifted from {e0:.10g} to {e1:.10g} J"
    # the state really moved (the test is not vacuous)
    assert np.linalg.norm(x1[:3] - x[:3]) > 1.0
    # damping dissipates
    e_damped = mechanical_energy(vehicle, rk4(vehicle, x, u, 1e-3, 3000))
    assert e_damped < 0.5 * e0


def test_added_mass_coriolis_is_power_free(vehicle):
    from deepleng_ctrl.model.hydro import hydro_force

    rng = np.random.default_rng(5)
    ideal = vehicle.modified(damping_scale=0.0, buoyancy_scale=0.0 + 1e-12)
    for _ in range(5):
        nu = rng.normal(size=6)
        h = hydro_force(ideal.hydro, np.array([0.0, 0.0, 0.0, 1.0]), nu) + np.r_[0, 0, ideal.hydro.buoyancy, 0, 0, 0]
        assert abs(nu @ h) < 1e-9 * np.linalg.norm(nu) ** 2 * np.abs(ideal.hydro.added_mass).max()


def test_munk_moment_destabilizes_forward_motion_with_sideslip(vehicle):
    """Forward at u with sway v > 0 (velocity to the left of the nose): the Munk moment
    N = -(Y_vdot - X_udot) u v turns the nose further right, away from the velocity."""
    from deepleng_ctrl.model.hydro import hydro_force

    u_fwd, v_side = 1.0, 0.1
    x = vehicle.make_state(linear_velocity=(u_fwd, v_side, 0.0))
    ma = vehicle.hydro.added_mass
    munk = (ma[1, 1] - ma[0, 0]) * u_fwd * v_side
    h = hydro_force(vehicle.hydro, x[3:7], x[9:15])
    # the fluid's yaw moment on the hull is -h[5]: damping has no yaw part at r = 0
    assert -h[5] == pytest.approx(-munk, rel=1e-12)
    a = vehicle.acceleration(x[:9], x[9:], np.zeros(3))
    assert a[5] < 0.0, "nose must turn right (negative yaw acceleration)"
    izz = vehicle.mass_matrix(x[:9])[5, 5]
    assert a[5] == pytest.approx(-munk / izz, rel=0.05)
    # in pitch: velocity below the nose (w < 0) gives M = (Z_wdot - X_udot) u w < 0 about +y,
    # i.e. nose up, again away from the velocity
    x = vehicle.make_state(linear_velocity=(u_fwd, 0.0, -v_side))
    h = hydro_force(vehicle.hydro, x[3:7], x[9:15])
    assert -h[4] == pytest.approx((ma[2, 2] - ma[0, 0]) * u_fwd * (-v_side), rel=1e-12)
    a = vehicle.acceleration(x[:9], x[9:], np.zeros(3))
    assert a[4] < 0.0


@pytest.mark.parametrize("theta_deg", [-60.0, -10.0, 15.0, 45.0, 90.0])
def test_restoring_pitch_moment(vehicle, theta_deg):
    """At rest with pitch theta (positive = nose down in FLU), weight below buoyancy gives
    M_y = -W * BG * sin(theta): it brings the nose back."""
    theta = np.radians(theta_deg)
    x = vehicle.make_state(quaternion=rpy_to_quat(0.0, theta, 0.0))
    q = x[:9]
    a = vehicle.acceleration(q, x[9:], np.zeros(3))
    generalized = vehicle.mass_matrix(q) @ a  # = restoring generalized force at rest
    bg = vehicle.hydro.center_of_buoyancy[2] - vehicle.center_of_gravity()[2]
    assert bg == pytest.approx(0.010, abs=1e-9)
    assert generalized[4] == pytest.approx(-vehicle.weight * bg * np.sin(theta), rel=1e-8, abs=1e-8)
    assert_close(generalized[[0, 1, 2, 3, 5]], np.zeros(5), rtol=0.0, atol=1e-8, what="other components")
    if theta_deg != 0.0:
        assert np.sign(a[4]) == -np.sign(theta), "restoring must turn the nose back to level"


def test_trimmed_vehicle_stays_at_rest(vehicle):
    x0 = vehicle.neutral_state()
    x1 = rk4(vehicle, x0, np.zeros(3), 0.05, 2000)  # 100 s
    assert np.abs(x1[:3]).max() < 1e-6
    assert np.abs(x1[9:]).max() < 1e-7


def test_constant_thrust_settles_at_the_drag_balance_speed(vehicle):
    f = 40.0
    d_lin = vehicle.hydro.linear_damping[0, 0]
    d_quad = vehicle.hydro.quadratic_damping[0]
    u_expected = (-d_lin + np.sqrt(d_lin**2 + 4 * d_quad * f)) / (2 * d_quad)
    x = rk4(vehicle, vehicle.neutral_state(), hold_thruster(f), 0.02, 10000)  # 200 s
    assert x[9] == pytest.approx(u_expected, rel=1e-5)
    assert abs(x[10]) < 1e-6 and abs(x[11]) < 1e-4
    assert abs(elevation(x[3:7])) < 1e-3  # level at steady state: no net pitch moment
    assert f == pytest.approx(d_lin * x[9] + d_quad * x[9] ** 2, rel=1e-5)
    # and reverse thrust moves it backward at the same speed
    x = rk4(vehicle, vehicle.neutral_state(), hold_thruster(-f), 0.02, 10000)
    assert x[9] == pytest.approx(-u_expected, rel=1e-5)


def test_surplus_buoyancy_accelerates_up(vehicle):
    light = vehicle.modified(buoyancy_scale=1.01)
    x = light.neutral_state()
    a = light.acceleration(x[:9], x[9:], np.zeros(3))
    surplus = light.hydro.buoyancy - light.weight
    expected = surplus / (light.mass + light.hydro.added_mass[2, 2])
    assert surplus > 0
    assert a[2] == pytest.approx(expected, rel=1e-9)
    assert_close(a[[0, 1, 3, 4, 5]], np.zeros(5), rtol=0.0, atol=1e-10, what="other accelerations")
    # upside down the body z axis points down: the hull accelerates along -z_body (still world up)
    x = light.make_state(quaternion=rpy_to_quat(np.pi, 0.0, 0.0))
    a = light.acceleration(x[:9], x[9:], np.zeros(3))
    assert a[2] == pytest.approx(-expected, rel=1e-6)


def test_vehicle_at_rest_drifts_with_the_current(vehicle):
    current = np.array([0.2, -0.15, 0.05])
    x = vehicle.make_state(quaternion=rpy_to_quat(0.0, 0.0, 0.7))
    x = rk4(vehicle, x, np.zeros(3), 0.05, 3000, current=current)  # 150 s
    world_velocity = quat_to_matrix(x[3:7]) @ x[9:12]
    assert_close(world_velocity, current, rtol=0.0, atol=1e-4, what="world velocity")
    assert np.abs(x[12:15]).max() < 1e-4


def test_per_axis_added_mass_in_the_mass_matrix(vehicle):
    rng = np.random.default_rng(0)
    q = vehicle.make_state(quaternion=rng.normal(size=4), thruster=(0.3, -0.2))[:9]
    m = vehicle.mass_matrix(q)
    m_rb = pin.crba(vehicle.model, vehicle.data, q)
    m_rb = np.triu(m_rb) + np.triu(m_rb, 1).T
    expected = m_rb.copy()
    expected[:6, :6] += vehicle.hydro.added_mass
    assert_close(m, expected, rtol=1e-14, atol=1e-12, what="M")
    assert_close(np.diag(m - m_rb)[:6], [2.35, 122, 122, 0.34, 51.4, 51.4], rtol=1e-12, what="added mass")
    assert np.allclose(m, m.T, rtol=0, atol=1e-12)
    assert np.linalg.eigvalsh(m).min() > 0
    # surge is light, sway heavy: the same force accelerates surge 2x more than sway
    a_surge = np.linalg.solve(m, np.r_[1.0, 0, 0, 0, 0, 0, 0, 0])[0]
    a_sway = np.linalg.solve(m, np.r_[0, 1.0, 0, 0, 0, 0, 0, 0])[1]
    assert a_surge > 1.9 * a_sway


@pytest.mark.parametrize("seed", range(4))
def test_without_added_mass_and_damping_equals_pinocchio_aba(vehicle, seed):
    """Pinocchio's own forward dynamics, with buoyancy and thrust as external forces."""
    rigid = vehicle.modified(added_mass_scale=0.0, damping_scale=0.0)
    rng = np.random.default_rng(seed)
    x = rigid.make_state(position=rng.normal(size=3), quaternion=rng.normal(size=4), thruster=(0.2, -0.3),
                         linear_velocity=rng.normal(size=3), angular_velocity=rng.normal(size=3),
                         thruster_rates=rng.normal(size=2))
    u = np.array([50.0, 0.3, -0.2])
    q, v = x[:9], x[9:]
    model, data = rigid.model, rigid.data
    fext = pin.StdVec_Force()
    for _ in range(model.njoints):
        fext.append(pin.Force.Zero())
    f_b = quat_to_matrix(q[3:7]).T @ np.array([0.0, 0.0, rigid.hydro.buoyancy])
    fext[1] = pin.Force(f_b, np.cross(rigid.hydro.center_of_buoyancy, f_b))
    frame = model.frames[rigid.thruster_frame_id]
    fext[frame.parentJoint] = frame.placement.act(pin.Force(np.array([u[0], 0.0, 0.0]), np.zeros(3)))
    tau = np.zeros(8)
    tau[6:] = u[1:]
    a_ref = pin.aba(model, data, q, v, tau, fext).copy()
    a = rigid.acceleration(q, v, u)
    assert_close(a, a_ref, rtol=1e-9, atol=1e-9 * np.abs(a_ref).max(), what="acceleration vs aba")


def test_thruster_sign_conventions(vehicle):
    """+psi turns the nose right, +phi pitches the nose up, +f pushes forward."""
    def acc(psi, phi, f=50.0):
        x = vehicle.make_state(thruster=(psi, phi))
        return vehicle.acceleration(x[:9], x[9:], np.array([f, 0.0, 0.0]))

    assert acc(0.0, 0.0)[0] > 0
    assert acc(0.3, 0.0)[5] < 0  # yaw rate about +z negative: nose right
    assert acc(0.0, 0.3)[4] < 0  # rotation about +y negative: nose up
    assert acc(0.0, -0.3)[4] > 0
