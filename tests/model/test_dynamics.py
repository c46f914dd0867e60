"""Exact linearization and the tangent chart, checked against central finite differences."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from conftest import assert_close, central, random_input, random_state

SEEDS = [0, 1, 2, 3, 4]


def fd_jacobians(vehicle, x, u, current, h=1e-4):
    """Central differences of ``dynamics`` through ``integrate`` (tangent chart)."""
    a_fd = central(lambda e: vehicle.dynamics(vehicle.integrate(x, e), u, current), 16, h)
    b_fd = central(lambda e: vehicle.dynamics(x, u + e, current), 3, h)
    return a_fd, b_fd


def _scale_tol(jac):
    # relative 1e-6 of each entry, floored at 1e-6 of the column's largest entry, and at the
    # finite differences' own noise (1e-9 of the matrix's largest entry) for columns that are 0
    return np.maximum(1e-6 * np.maximum(np.abs(jac), np.abs(jac).max(axis=0, keepdims=True)),
                      1e-9 * np.abs(jac).max())


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("with_current", [False, True])
def test_linearize_matches_central_differences(vehicle, seed, with_current):
    rng = np.random.default_rng(seed)
    x = random_state(vehicle, rng)
    u = random_input(vehicle, rng)
    current = rng.normal(scale=0.3, size=3) if with_current else None
    a_mat, b_mat = vehicle.linearize(x, u, current)
    a_fd, b_fd = fd_jacobians(vehicle, x, u, current)
    assert a_mat.shape == (16, 16) and b_mat.shape == (16, 3)
    assert_close(a_mat, a_fd, rtol=0.0, atol=_scale_tol(a_fd), what="A")
    assert_close(b_mat, b_fd, rtol=0.0, atol=_scale_tol(b_fd), what="B")
    # the structure that the chart implies: d(q_dot)/d(dv) = I, d(q_dot)/d(dq) = 0
    assert np.array_equal(a_mat[:8, 8:], np.eye(8))
    assert not np.any(a_mat[:8, :8])


def test_linearize_with_smoothed_abs(vehicle):
    v2 = vehicle.modified(abs_eps=1e-2)
    rng = np.random.default_rng(7)
    x = random_state(v2, rng, speed=0.02)  # speeds of the order of eps, where smoothing matters
    u = random_input(v2, rng)
    a_mat, _ = v2.linearize(x, u, None)
    a_fd, _ = fd_jacobians(v2, x, u, None, h=1e-5)
    assert_close(a_mat, a_fd, rtol=0.0, atol=_scale_tol(a_fd), what="A (smoothed |x|)")


def _error_rate(vehicle, x_ref, x, u_ref, u, current):
    """Exact d/dt difference(x_ref, x) when both follow the dynamics (pinocchio's dDifference)."""
    model = vehicle.model
    f_ref = vehicle.dynamics(x_ref, u_ref, current)
    f = vehicle.dynamics(x, u, current)
    j0 = pin.dDifference(model, x_ref[:9], x[:9], pin.ARG0)
    j1 = pin.dDifference(model, x_ref[:9], x[:9], pin.ARG1)
    return np.concatenate([j0 @ f_ref[:8] + j1 @ f[:8], f[8:] - f_ref[8:]])


@pytest.mark.parametrize("seed", SEEDS[:3])
def test_linearize_error_is_the_error_dynamics(vehicle, seed):
    rng = np.random.default_rng(100 + seed)
    x = random_state(vehicle, rng)
    u = random_input(vehicle, rng)
    current = rng.normal(scale=0.2, size=3)
    a_err, b_err = vehicle.linearize_error(x, u, current)
    a_fd = central(lambda e: _error_rate(vehicle, x, vehicle.integrate(x, e), u, u, current), 16, 1e-4)
    assert_close(a_err, a_fd, rtol=0.0, atol=_scale_tol(a_fd), what="A_err")
    _, b_mat = vehicle.linearize(x, u, current)
    assert np.array_equal(b_err, b_mat)
    # the transport block is present whenever the hull moves
    assert np.abs(a_err[:6, :6]).max() > 0.1


@pytest.mark.parametrize("seed", SEEDS)
def test_chart_round_trips(vehicle, seed):
    rng = np.random.default_rng(200 + seed)
    x = random_state(vehicle, rng)
    dx = rng.normal(size=16)
    dx[3:6] *= 0.5  # rotation angle well below pi, where log is the inverse of exp
    x1 = vehicle.integrate(x, dx)
    assert_close(vehicle.difference(x, x1), dx, rtol=0.0, atol=1e-10, what="difference(x, integrate(x, dx))")
    assert_close(vehicle.difference(x, x), np.zeros(16), rtol=0.0, atol=1e-14, what="difference(x, x)")
    assert abs(np.linalg.norm(x1[3:7]) - 1.0) < 1e-12
    # integrate then go back: the state itself, with q and -q the same rotation
    back = vehicle.integrate(x1, vehicle.difference(x1, x))
    assert_close(back[:3], x[:3], rtol=0.0, atol=1e-10, what="position")
    assert abs(abs(back[3:7] @ x[3:7]) - 1.0) < 1e-12
    assert_close(back[7:], x[7:], rtol=0.0, atol=1e-10, what="joints and velocity")


def test_chart_is_the_se3_exponential_with_body_perturbation(vehicle):
    """integrate moves the pose by M_WB Exp6(dq): a body-x step moves along the rotated nose."""
    from deepleng_ctrl.rotations import quat_to_matrix, rpy_to_quat

    x = vehicle.make_state(quaternion=rpy_to_quat(0.0, -np.pi / 2, 0.0))  # nose up
    dx = np.zeros(16)
    dx[0] = 0.5  # along body x
    x1 = vehicle.integrate(x, dx)
    assert_close(x1[:3], [0.0, 0.0, 0.5], rtol=0.0, atol=1e-12, what="nose-up step goes up")
    dx = np.zeros(16)
    dx[5] = 0.3  # about body z
    x2 = vehicle.integrate(x, dx)
    r_expected = quat_to_matrix(x[3:7]) @ pin.exp3(np.array([0.0, 0.0, 0.3]))
    assert_close(quat_to_matrix(x2[3:7]), r_expected, rtol=0.0, atol=1e-12, what="R Exp(dtheta)")


def test_dynamics_layout(vehicle):
    rng = np.random.default_rng(3)
    x = random_state(vehicle, rng)
    u = random_input(vehicle, rng)
    f = vehicle.dynamics(x, u)
    assert f.shape == (16,)
    assert np.array_equal(f[:8], x[9:])
    assert_close(f[8:], vehicle.acceleration(x[:9], x[9:], u), rtol=0.0, atol=0.0, what="acceleration")


@pytest.fixture(scope="module")
def general_vehicle(tmp_path_factory):
    """A vehicle with a full (coupled) added-mass matrix, coupled linear damping and the CB off
    the origin: exercises the general CRBA path and every lever arm."""
    from deepleng_ctrl import default_urdf_path, load_vehicle

    ma = np.diag([2.35, 122, 122, 0.34, 51.4, 51.4])
    ma[1, 5] = ma[5, 1] = 4.0
    ma[2, 4] = ma[4, 2] = -3.0
    ma[0, 3] = ma[3, 0] = 0.2
    dl = np.diag([30.0, 80, 80, 5, 200, 200])
    dl[1, 5] = dl[5, 1] = 6.0
    text = default_urdf_path().read_text()
    text = text.replace('<added_mass diag="2.35 122 122 0.34 51.4 51.4"/>',
                        f'<added_mass matrix="{" ".join(map(str, ma.ravel()))}"/>')
    text = text.replace('<linear_damping diag="30 80 80 5 200 200"/>',
                        f'<linear_damping matrix="{" ".join(map(str, dl.ravel()))}"/>')
    text = text.replace('<center_of_buoyancy xyz="0 0 0"/>', '<center_of_buoyancy xyz="0.05 -0.02 0.03"/>')
    path = tmp_path_factory.mktemp("urdf") / "general.urdf"
    path.write_text(text)
    v = load_vehicle(path)
    assert v._am is None  # the general path
    return v


@pytest.mark.parametrize("seed", SEEDS[:3])
def test_general_added_mass_path(vehicle, general_vehicle, seed):
    from deepleng_ctrl.model import dynamics

    rng = np.random.default_rng(300 + seed)
    x = random_state(general_vehicle, rng)
    u = random_input(general_vehicle, rng)
    current = rng.normal(scale=0.3, size=3)
    a_mat, b_mat = general_vehicle.linearize(x, u, current)
    a_fd, b_fd = fd_jacobians(general_vehicle, x, u, current)
    assert_close(a_mat, a_fd, rtol=0.0, atol=_scale_tol(a_fd), what="A (general M_A)")
    assert_close(b_mat, b_fd, rtol=0.0, atol=_scale_tol(b_fd), what="B (general M_A)")
    # on the default (diagonal) vehicle both implementations agree
    q, v = x[:9], x[9:]
    assert_close(dynamics.acceleration_general(vehicle, q, v, u, current),
                 vehicle.acceleration(q, v, u, current), rtol=1e-10, atol=1e-10, what="general vs ABA path")
    lin_fast = vehicle.linearize(x, u, current)
    lin_gen = dynamics.linearize_general(vehicle, x, u, current)
    for fast, gen in zip(lin_fast, lin_gen):
        assert_close(gen, fast, rtol=1e-9, atol=1e-9 * np.abs(fast).max(), what="general vs ABA linearization")


def test_cb_offset_on_the_armature_path(tmp_path):
    """The diagonal (ABA) path with the CB off the origin."""
    from deepleng_ctrl import default_urdf_path, load_vehicle

    text = default_urdf_path().read_text().replace('<center_of_buoyancy xyz="0 0 0"/>',
                                                   '<center_of_buoyancy xyz="-0.04 0.03 0.02"/>')
    path = tmp_path / "cb.urdf"
    path.write_text(text)
    v = load_vehicle(path)
    assert v._am is not None
    rng = np.random.default_rng(11)
    x = random_state(v, rng)
    u = random_input(v, rng)
    a_mat, b_mat = v.linearize(x, u, None)
    a_fd, b_fd = fd_jacobians(v, x, u, None)
    assert_close(a_mat, a_fd, rtol=0.0, atol=_scale_tol(a_fd), what="A (CB offset)")


# ---------------------------------------------------------------- parameters and current
from deepleng_ctrl.model.parameters import ParametricDynamics, modified_kwargs  # noqa: E402


@pytest.fixture(scope="module")
def parametric(vehicle):
    return ParametricDynamics(vehicle)


def _random_theta(rng):
    """log added-mass and damping scales, buoyancy surplus, CG shift along the hull x [m]."""
    return np.array([rng.uniform(-0.5, 0.4), rng.uniform(-0.5, 0.4), rng.uniform(-0.005, 0.005),
                     rng.uniform(-0.01, 0.01)])


@pytest.mark.parametrize("seed", SEEDS[:3])
def test_parametric_dynamics_is_the_modified_vehicle(vehicle, parametric, seed):
    """Two implementations: scaled terms on one model vs. Vehicle.modified (a rebuilt model)."""
    rng = np.random.default_rng(200 + seed)
    x, u = random_state(vehicle, rng), random_input(vehicle, rng)
    current, theta = rng.normal(scale=0.2, size=3), _random_theta(rng)
    plant = vehicle.modified(**modified_kwargs(theta))
    assert_close(parametric.dynamics(x, u, current, theta), plant.dynamics(x, u, current), rtol=1e-10,
                 atol=1e-10, what="dynamics(theta)")
    assert_close(parametric.dynamics(x, u, current, np.zeros(3)), vehicle.dynamics(x, u, current), rtol=1e-10,
                 atol=1e-10, what="dynamics(0)")


@pytest.mark.parametrize("seed", SEEDS)
def test_parametric_derivatives_match_central_differences(vehicle, parametric, seed):
    rng = np.random.default_rng(300 + seed)
    x, u = random_state(vehicle, rng), random_input(vehicle, rng)
    current, theta = rng.normal(scale=0.2, size=3), _random_theta(rng)
    f, a_mat, b_mat, g_c, g_p = parametric.linearize(x, u, current, theta)
    dyn = parametric.dynamics
    assert_close(f, dyn(x, u, current, theta), rtol=1e-12, atol=1e-12, what="f")
    checks = {
        "A": (a_mat, central(lambda e: dyn(vehicle.integrate(x, e), u, current, theta), 16, 1e-4)),
        "B": (b_mat, central(lambda e: dyn(x, u + e, current, theta), 3, 1e-4)),
        "G_c (current)": (g_c, central(lambda e: dyn(x, u, current + e, theta), 3, 1e-4)),
        "G_p (parameters)": (g_p, central(lambda e: dyn(x, u, current, theta + e), 4, 1e-4)),
    }
    for what, (exact, fd) in checks.items():
        assert_close(exact, fd, rtol=0.0, atol=_scale_tol(fd), what=what)
    # three parameters: the CG where the vehicle has it, the same first three columns
    _, a3, _, _, g_p3 = parametric.linearize(x, u, current, theta[:3])
    _, a4, _, _, g_p4 = parametric.linearize(x, u, current, np.append(theta[:3], 0.0))
    assert g_p3.shape == (16, 3)
    assert_close(g_p3, g_p4[:, :3], rtol=1e-12, atol=1e-12, what="G_p (3 vs 4 parameters)")
    assert_close(a3, a4, rtol=1e-12, atol=1e-12, what="A (3 vs 4 parameters)")
    # at theta = 0 the state Jacobians are the Vehicle's
    _, a0, b0, _, _ = parametric.linearize(x, u, current, np.zeros(3), error=True)
    a_ref, b_ref = vehicle.linearize_error(x, u, current)
    assert_close(a0, a_ref, rtol=1e-9, atol=1e-9, what="A_err(theta = 0)")
    assert_close(b0, b_ref, rtol=1e-9, atol=1e-9, what="B(theta = 0)")


def test_parametric_dynamics_rejects_general_added_mass(general_vehicle):
    with pytest.raises(ValueError, match="diagonal added-mass"):
        ParametricDynamics(general_vehicle)
