"""The CasADi mirror (deepleng_ctrl.model.symbolic) against Pinocchio and the numeric Vehicle."""

from __future__ import annotations

import os
import sys

import casadi as ca
import numpy as np
import pinocchio as pin
import pytest

from conftest import assert_close, random_input, random_state
from deepleng_ctrl.model.symbolic import (SymbolicVehicle, crba_function, difference_expr, integrate_expr, rnea_expr,
                                    rnea_function)
from deepleng_ctrl.model.vehicle import Vehicle

SEEDS = [0, 1, 2, 3, 4, 5]
TOL = 1e-9


@pytest.fixture(scope="module")
def sym(vehicle):
    return SymbolicVehicle(vehicle)


def _np(x):
    return np.array(ca.DM(x)).squeeze(axis=-1) if ca.DM(x).shape[1] == 1 else np.array(ca.DM(x))


def _scaled(expected):
    """Absolute tolerance TOL scaled by the magnitude of the whole array (at least 1)."""
    return TOL * max(1.0, float(np.abs(expected).max()))


def _case(vehicle, seed, with_current=True, speed=1.0):
    rng = np.random.default_rng(seed)
    x = random_state(vehicle, rng, speed=speed)
    u = random_input(vehicle, rng)
    current = rng.normal(scale=0.3, size=3) if with_current else None
    return x, u, current


def _cur(current):
    return np.zeros(3) if current is None else current


# ---------------------------------------------------------------------------- vehicle dynamics
@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("with_current", [False, True])
def test_inverse_dynamics_vanishes_at_true_acceleration(vehicle, sym, seed, with_current):
    x, u, current = _case(vehicle, seed, with_current)
    q, v = x[:9], x[9:]
    a = vehicle.acceleration(q, v, u, current)
    r = _np(sym.inverse_dynamics(q, v, a, u, _cur(current)))
    # scale: the size of the generalized forces balanced in r (M a and the bias)
    m_a = vehicle.mass_matrix(q) @ a
    assert_close(r, np.zeros(8), rtol=0.0, atol=TOL * max(1.0, np.abs(m_a).max()), what="r(a_true)")
    # and it is not trivially zero: a wrong acceleration leaves a residual M da
    da = np.zeros(8)
    da[4] = 1e-3
    r2 = _np(sym.inverse_dynamics(q, v, a + da, u, _cur(current)))
    assert_close(r2, vehicle.mass_matrix(q) @ da, rtol=1e-9, atol=1e-9, what="r(a + da)")


@pytest.mark.parametrize("seed", SEEDS)
def test_scaled_inverse_dynamics_is_the_modified_vehicles(vehicle, sym, seed):
    """Two implementations: the factor-parametric residual of the nominal vehicle equals the
    residual of the vehicle rebuilt with those factors, and vanishes at its acceleration."""
    x, u, current = _case(vehicle, seed, True)
    q, v = x[:9], x[9:]
    s = np.array([0.6, 1.4, 1.004]) if seed % 2 else np.array([1.3, 0.7, 0.997])
    mod = vehicle.modified(added_mass_scale=s[0], damping_scale=s[1], buoyancy_scale=s[2])
    a = mod.acceleration(q, v, u, current)
    r = _np(sym.inverse_dynamics_scaled(q, v, a, u, current, s))
    m_a = mod.mass_matrix(q) @ a
    assert_close(r, np.zeros(8), rtol=0.0, atol=TOL * max(1.0, np.abs(m_a).max()), what="r_s(a_true)")
    a_any = np.random.default_rng(seed).normal(size=8)
    r_any = _np(sym.inverse_dynamics_scaled(q, v, a_any, u, current, s))
    assert_close(r_any, _np(SymbolicVehicle(mod).inverse_dynamics(q, v, a_any, u, current)), rtol=1e-10,
                 atol=1e-10, what="r_s vs the rebuilt vehicle")
    # and the nominal factors give the nominal residual exactly
    r_nom = _np(sym.inverse_dynamics_scaled(q, v, a_any, u, current, np.ones(3)))
    np.testing.assert_array_equal(r_nom, _np(sym.inverse_dynamics(q, v, a_any, u, current)))


@pytest.mark.parametrize("seed", SEEDS)
def test_mass_matrix_and_bias(vehicle, sym, seed):
    x, u, current = _case(vehicle, seed)
    q, v = x[:9], x[9:]
    m_num = vehicle.mass_matrix(q)
    m_sym = _np(sym.mass_matrix(q))
    assert_close(m_sym, m_num, rtol=0.0, atol=_scaled(m_num), what="M")
    assert np.array_equal(m_sym, m_sym.T)
    a = vehicle.acceleration(q, v, u, current)
    b = _np(sym.bias(q, v, u, _cur(current)))
    assert_close(b, -m_num @ a, rtol=0.0, atol=_scaled(m_num @ a), what="bias")


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("with_current", [False, True])
def test_acceleration_and_dynamics(vehicle, sym, seed, with_current):
    x, u, current = _case(vehicle, seed, with_current)
    q, v = x[:9], x[9:]
    a_num = vehicle.acceleration(q, v, u, current)
    assert_close(_np(sym.acceleration(q, v, u, _cur(current))), a_num, rtol=TOL, atol=TOL, what="acceleration")
    f_num = vehicle.dynamics(x, u, current)
    assert_close(_np(sym.dynamics(x, u, _cur(current))), f_num, rtol=TOL, atol=TOL, what="dynamics")


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("with_current", [False, True])
def test_linearize(vehicle, sym, seed, with_current):
    x, u, current = _case(vehicle, seed, with_current)
    a_num, b_num = vehicle.linearize(x, u, current)
    a_sym, b_sym = (_np(m) for m in sym.linearize(x, u, _cur(current)))
    # entries are scaled by their column (the joint columns are large: light thruster bodies)
    assert_close(a_sym, a_num, rtol=TOL, atol=TOL * np.maximum(1.0, np.abs(a_num).max(axis=0)), what="A")
    assert_close(b_sym, b_num, rtol=TOL, atol=TOL * np.maximum(1.0, np.abs(b_num).max(axis=0)), what="B")


def test_linearize_is_jacobian_of_symbolic_dynamics(vehicle, sym):
    """Independent of the implicit-function shortcut: differentiate dynamics(integrate(x, dx))."""
    x, u, current = _case(vehicle, 11)
    xs, dxs, us = ca.SX.sym("x", 17), ca.SX.sym("dx", 16), ca.SX.sym("u", 3)
    f = sym.dynamics(sym.integrate(xs, dxs), us, _cur(current))
    jac = ca.Function("j", [xs, dxs, us], [ca.jacobian(f, dxs), ca.jacobian(f, us)])
    a_ad, b_ad = (_np(m) for m in jac(x, np.zeros(16), u))
    a_sym, b_sym = (_np(m) for m in sym.linearize(x, u, _cur(current)))
    assert_close(a_sym, a_ad, rtol=TOL, atol=TOL * np.maximum(1.0, np.abs(a_ad).max(axis=0)), what="A")
    assert_close(b_sym, b_ad, rtol=TOL, atol=TOL * np.maximum(1.0, np.abs(b_ad).max(axis=0)), what="B")


def test_smoothed_abs_matches_numeric(vehicle):
    hydro = vehicle.hydro.replace(abs_eps=1e-3)
    smooth = Vehicle(vehicle.model, hydro, vehicle.thruster_frame, vehicle.limits)
    sym_s = SymbolicVehicle(smooth)
    sym_exact = SymbolicVehicle(vehicle)
    for seed in SEEDS:
        # slow speeds, of the order of eps, where the smoothing matters
        x, u, current = _case(smooth, seed, with_current=True, speed=2e-3)
        current = current * 1e-2
        q, v = x[:9], x[9:]
        a_num = smooth.acceleration(q, v, u, current)
        a_sym = _np(sym_s.acceleration(q, v, u, current))
        assert_close(a_sym, a_num, rtol=TOL, atol=TOL, what=f"acceleration (eps, seed {seed})")
        a_mat, b_mat = smooth.linearize(x, u, current)
        a_s, b_s = (_np(m) for m in sym_s.linearize(x, u, current))
        assert_close(a_s, a_mat, rtol=TOL, atol=TOL * np.maximum(1.0, np.abs(a_mat).max(axis=0)), what="A (eps)")
        assert_close(b_s, b_mat, rtol=TOL, atol=TOL * np.maximum(1.0, np.abs(b_mat).max(axis=0)), what="B (eps)")
        # the smoothing is really in the expression: it differs from the exact |x| here
        a_exact = _np(sym_exact.acceleration(q, v, u, current))
        assert np.abs(a_exact - a_sym).max() > 1e3 * TOL


def test_current_changes_the_dynamics(vehicle, sym):
    x, u, _ = _case(vehicle, 3, with_current=False)
    f0 = _np(sym.dynamics(x, u, np.zeros(3)))
    f1 = _np(sym.dynamics(x, u, np.array([0.5, 0.0, 0.0])))
    assert np.abs(f1 - f0).max() > 1e-3
    assert_close(f1, vehicle.dynamics(x, u, np.array([0.5, 0.0, 0.0])), rtol=TOL, atol=TOL, what="f(current)")


# ---------------------------------------------------------------------------- the chart
def _tangent(rng, angle_scale):
    dx = rng.normal(size=16)
    dx[3:6] *= angle_scale / np.linalg.norm(dx[3:6]) if angle_scale > 0 else 0.0
    return dx


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-8, 1e-5, 5e-3, 9e-3, 1.1e-2, 1.9e-2, 2.1e-2, 0.3, 2.0, 3.0])
def test_integrate_and_difference_match_pinocchio(vehicle, sym, angle):
    rng = np.random.default_rng(int(1e4 * angle) + 17)
    x = random_state(vehicle, rng)
    dx = _tangent(rng, angle)
    x1_num = vehicle.integrate(x, dx)
    x1_sym = _np(sym.integrate(x, dx))
    assert_close(x1_sym, x1_num, rtol=0.0, atol=TOL * max(1.0, np.abs(x1_num).max()), what="integrate")
    d_num = vehicle.difference(x, x1_num)
    d_sym = _np(sym.difference(x, x1_num))
    assert_close(d_sym, d_num, rtol=0.0, atol=TOL * max(1.0, np.abs(d_num).max()), what="difference")
    assert_close(d_sym, dx, rtol=0.0, atol=TOL * max(1.0, np.abs(dx).max()), what="difference(integrate)")


def test_integrate_at_zero_and_tiny_rotation(vehicle, sym):
    rng = np.random.default_rng(5)
    x = random_state(vehicle, rng)
    assert_close(_np(sym.integrate(x, np.zeros(16))), x, rtol=0.0, atol=1e-15, what="integrate(x, 0)")
    assert_close(_np(sym.difference(x, x)), np.zeros(16), rtol=0.0, atol=1e-15, what="difference(x, x)")
    dx = np.zeros(16)
    dx[3] = 1e-10  # only a tiny roll
    assert_close(_np(sym.integrate(x, dx)), vehicle.integrate(x, dx), rtol=0.0, atol=1e-15, what="tiny roll")


def test_chart_derivatives_finite_at_zero(vehicle, sym):
    """First and second derivatives (IPOPT needs both) are finite at dx = 0 and at x1 = x0,
    and d difference(x, integrate(x, dx)) / d dx = I there."""
    rng = np.random.default_rng(9)
    x = random_state(vehicle, rng)
    xs, dxs, x1s = ca.SX.sym("x", 17), ca.SX.sym("dx", 16), ca.SX.sym("x1", 17)
    xi = sym.integrate(xs, dxs)
    rt = sym.difference(xs, xi)
    w = ca.DM(rng.normal(size=16))
    fun = ca.Function("d", [xs, dxs], [ca.jacobian(xi, dxs), ca.jacobian(rt, dxs),
                                       ca.hessian(ca.dot(w, rt), dxs)[0],
                                       ca.hessian(ca.dot(w[:9], xi[:9]) + ca.dot(w[9:], xi[9:16]), dxs)[0]])
    j_int, j_rt, h_rt, h_int = (_np(m) for m in fun(x, np.zeros(16)))
    for name, m in (("d integrate", j_int), ("d round trip", j_rt), ("hess round trip", h_rt),
                    ("hess integrate", h_int)):
        assert np.all(np.isfinite(m)), f"{name} has non-finite entries at dx = 0"
    assert_close(j_rt, np.eye(16), rtol=0.0, atol=1e-12, what="d difference(x, integrate(x, dx)) / d dx")
    # against central differences of pinocchio.integrate
    h = 1e-6
    fd = np.stack([(vehicle.integrate(x, h * e) - vehicle.integrate(x, -h * e)) / (2 * h) for e in np.eye(16)], 1)
    assert_close(j_int, fd, rtol=0.0, atol=1e-8, what="d integrate / d dx (FD)")
    diff_fun = ca.Function("dd", [xs, x1s], [ca.jacobian(sym.difference(xs, x1s), x1s),
                                             ca.hessian(ca.dot(w, sym.difference(xs, x1s)), x1s)[0]])
    j_d, h_d = (_np(m) for m in diff_fun(x, x))
    assert np.all(np.isfinite(j_d)) and np.all(np.isfinite(h_d)), "difference derivatives not finite at x1 = x0"


# ---------------------------------------------------------------------------- generic bridge
def _robots_dir():
    for p in sys.path:
        d = os.path.join(p, "cmeel.prefix", "share", "example-robot-data", "robots")
        if os.path.isdir(d):
            return d
    return None


def _load(rel, floating):
    robots = _robots_dir()
    if robots is None:
        pytest.skip("example-robot-data (cmeel.prefix/share/example-robot-data/robots) is not installed")
    urdf = os.path.join(robots, rel)
    if floating:
        return pin.buildModelFromUrdf(urdf, pin.JointModelFreeFlyer())
    return pin.buildModelFromUrdf(urdf)


def _random_qva(model, rng):
    q = pin.integrate(model, pin.neutral(model), rng.normal(size=model.nv))
    return q, rng.normal(size=model.nv), rng.normal(size=model.nv)


ROBOTS = [("ur_description/urdf/ur5_robot.urdf", False), ("panda_description/urdf/panda.urdf", False),
          ("solo_description/robots/solo12.urdf", True), ("anymal_b_simple_description/robots/anymal.urdf", True)]


@pytest.mark.parametrize("rel,floating", ROBOTS, ids=[r[0].split("/")[-1] for r in ROBOTS])
def test_rnea_and_crba_match_pinocchio_on_robots(rel, floating):
    model = _load(rel, floating)
    data = model.createData()
    rnea, crba = rnea_function(model), crba_function(model)
    rng = np.random.default_rng(42)
    for _ in range(4):
        q, v, a = _random_qva(model, rng)
        tau = pin.rnea(model, data, q, v, a).copy()
        assert_close(_np(rnea(q, v, a)), tau, rtol=0.0, atol=_scaled(tau), what=f"rnea {rel}")
        m = pin.crba(model, data, q)
        m = np.triu(m) + np.triu(m, 1).T
        assert_close(_np(crba(q)), m, rtol=0.0, atol=_scaled(m), what=f"crba {rel}")
    if floating:  # the chart is generic too
        qs, dqs, q1s = ca.SX.sym("q", model.nq), ca.SX.sym("dq", model.nv), ca.SX.sym("q1", model.nq)
        chart = ca.Function("c", [qs, dqs, q1s], [integrate_expr(model, qs, dqs), difference_expr(model, qs, q1s)])
        q, dq, _ = _random_qva(model, rng)
        q1 = pin.integrate(model, q, dq)
        q1_sym, d_sym = (_np(m) for m in chart(q, dq, q1))
        assert_close(q1_sym, q1, rtol=0.0, atol=TOL * max(1.0, np.abs(q1).max()), what="integrate")
        assert_close(d_sym, pin.difference(model, q, q1), rtol=0.0, atol=TOL * max(1.0, np.abs(dq).max()),
                     what="difference")


def _all_joints_model(rng):
    """A chain and a branch with every supported joint type, random placements and inertias."""
    model = pin.Model()
    joints = [pin.JointModelFreeFlyer(), pin.JointModelRX(), pin.JointModelRevoluteUnaligned(np.array([0.6, 0.0, 0.8])),
              pin.JointModelRUBZ(), pin.JointModelPY(), pin.JointModelPrismaticUnaligned(np.array([0.0, 0.8, 0.6])),
              pin.JointModelSpherical(), pin.JointModelTranslation(), pin.JointModelPlanar(), pin.JointModelRZ()]
    parents = [0, 1, 2, 3, 4, 5, 6, 7, 2, 9]  # joint 9 branches off joint 2
    for k, (jm, par) in enumerate(zip(joints, parents)):
        placement = pin.SE3(pin.exp3(rng.normal(size=3)), rng.normal(size=3))
        jid = model.addJoint(par, jm, placement, f"j{k}")
        lever = rng.normal(scale=0.2, size=3)
        rot = pin.exp3(rng.normal(size=3))
        inertia = rot @ np.diag(rng.uniform(0.1, 1.0, 3)) @ rot.T
        model.appendBodyToJoint(jid, pin.Inertia(rng.uniform(0.5, 2.0), lever, inertia), pin.SE3.Identity())
    return model


def test_rnea_with_fext_on_every_joint_type():
    rng = np.random.default_rng(3)
    model = _all_joints_model(rng)
    data = model.createData()
    qs, vs, as_ = ca.SX.sym("q", model.nq), ca.SX.sym("v", model.nv), ca.SX.sym("a", model.nv)
    fsym = ca.SX.sym("f", 6 * model.njoints)
    fext_sym = [None] + [fsym[6 * i:6 * i + 6] for i in range(1, model.njoints)]
    fun = ca.Function("r", [qs, vs, as_, fsym], [rnea_expr(model, qs, vs, as_, fext_sym)])
    crba = crba_function(model)
    for _ in range(4):
        q, v, a = _random_qva(model, rng)
        forces = rng.normal(size=(model.njoints, 6))
        fext = pin.StdVec_Force()
        for i in range(model.njoints):
            fext.append(pin.Force(forces[i, :3], forces[i, 3:]) if i > 0 else pin.Force.Zero())
        tau = pin.rnea(model, data, q, v, a, fext).copy()
        assert_close(_np(fun(q, v, a, forces.ravel())), tau, rtol=0.0, atol=_scaled(tau), what="rnea with fext")
        # fext given as pinocchio.Force objects, as pinocchio.rnea takes them
        tau_f = _np(rnea_expr(model, q, v, a, list(fext)))
        assert_close(tau_f, tau, rtol=0.0, atol=_scaled(tau), what="rnea with fext (pin.Force)")
        m = pin.crba(model, data, q)
        m = np.triu(m) + np.triu(m, 1).T
        assert_close(_np(crba(q)), m, rtol=0.0, atol=_scaled(m), what="crba (all joint types)")


def test_unsupported_joint_is_named():
    model = pin.Model()
    jid = model.addJoint(0, pin.JointModelSphericalZYX(), pin.SE3.Identity(), "zyx")
    model.appendBodyToJoint(jid, pin.Inertia.Random(), pin.SE3.Identity())
    with pytest.raises(NotImplementedError, match="JointModelSphericalZYX"):
        rnea_function(model)


def _general_vehicle(vehicle, rng):
    """Full symmetric M_A and D_lin, CB off the origin, CG shifted: every term of h is exercised
    (the default vehicle has diagonal matrices and CB at the origin)."""
    base = vehicle.modified(com_shift=np.array([0.01, -0.005, 0.002]))
    g = rng.normal(scale=0.3, size=(6, 6))
    added = base.hydro.added_mass + g @ g.T
    h = rng.normal(scale=2.0, size=(6, 6))
    damping = base.hydro.linear_damping + h @ h.T
    hydro = base.hydro.replace(added_mass=added, linear_damping=damping,
                               center_of_buoyancy=np.array([0.02, -0.01, 0.015]))
    return Vehicle(base.model, hydro, base.thruster_frame, base.limits)


@pytest.mark.parametrize("seed", SEEDS[:3])
def test_general_hydrodynamics_match_numeric(vehicle, seed):
    rng = np.random.default_rng(100 + seed)
    gen = _general_vehicle(vehicle, rng)
    sym_g = SymbolicVehicle(gen)
    x, u, current = _case(gen, seed, with_current=True)
    q, v = x[:9], x[9:]
    assert_close(_np(sym_g.mass_matrix(q)), gen.mass_matrix(q), rtol=0.0, atol=_scaled(gen.mass_matrix(q)),
                 what="M (full M_A)")
    a_num = gen.acceleration(q, v, u, current)
    assert_close(_np(sym_g.acceleration(q, v, u, current)), a_num, rtol=TOL, atol=TOL, what="acceleration (general)")
    r = _np(sym_g.inverse_dynamics(q, v, a_num, u, current))
    assert_close(r, np.zeros(8), rtol=0.0, atol=TOL * max(1.0, np.abs(gen.mass_matrix(q) @ a_num).max()),
                 what="r (general)")
    a_mat, b_mat = gen.linearize(x, u, current)
    a_s, b_s = (_np(m) for m in sym_g.linearize(x, u, current))
    assert_close(a_s, a_mat, rtol=TOL, atol=TOL * np.maximum(1.0, np.abs(a_mat).max(axis=0)), what="A (general)")
    assert_close(b_s, b_mat, rtol=TOL, atol=TOL * np.maximum(1.0, np.abs(b_mat).max(axis=0)), what="B (general)")


@pytest.mark.parametrize("angle", [3.5, 5.0, 7.0])
def test_integrate_beyond_pi_matches_pinocchio(vehicle, sym, angle):
    """Past pi Pinocchio flips the quaternion onto the hemisphere of the start; so do we."""
    rng = np.random.default_rng(int(10 * angle))
    x = random_state(vehicle, rng)
    dx = _tangent(rng, angle)
    x1_num = vehicle.integrate(x, dx)
    assert_close(_np(sym.integrate(x, dx)), x1_num, rtol=0.0, atol=TOL * max(1.0, np.abs(x1_num).max()),
                 what="integrate past pi")
    # difference takes the short way: it equals pinocchio's
    assert_close(_np(sym.difference(x, x1_num)), vehicle.difference(x, x1_num), rtol=0.0, atol=1e-9,
                 what="difference past pi")


def test_functions_accept_mx_and_give_exact_hessians(vehicle, sym):
    """The planner calls the Functions on MX; second derivatives must exist and be finite."""
    x, u, current = _case(vehicle, 21)
    q, v = x[:9], x[9:]
    a_true = vehicle.acceleration(q, v, u, current)
    am = ca.MX.sym("a", 8)
    r = sym.inverse_dynamics(q, v, am, u, current)
    obj = ca.sumsqr(r)
    hess, grad = ca.hessian(obj, am)
    fun = ca.Function("h", [am], [obj, grad, hess])
    val, g, hmat = (np.array(m) for m in fun(a_true))
    assert val < 1e-18 and np.abs(g).max() < 1e-7
    m = vehicle.mass_matrix(q)
    assert_close(hmat, 2 * m.T @ m, rtol=1e-9, atol=1e-9, what="hessian of |r|^2 in a")
