"""Numeric forward dynamics of the vehicle and its exact linearization.

Equation of motion on the 8 generalized velocities (Fossen 2021 eq. 10.7 on the hull's six
free-flyer coordinates, Pinocchio's multibody terms on all eight)::

    (M_RB(q) + S' M_A S) a + C_RB(q, v) v + g_w(q) = J_T(q)' (f e_x) - S' h(R, nu) + S_j' tau_j

* ``M_RB``, ``C_RB v``, the weight ``g_w`` of every body: Pinocchio.
* ``h``: :func:`deepleng_ctrl.model.hydro.hydro_force` (added-mass Coriolis with Munk moments,
  damping, buoyancy, current) acts on the hull as the wrench ``-h`` in hull axes, i.e. the
  generalized force of the free-flyer coordinates; the thrust ``f e_x`` is an external force fixed in the
  thruster frame, so its direction moves with the joints; ``tau_j`` act on the joints.
* ``M_A`` sits inside the mass matrix, never applied as a force computed from an estimated
  acceleration.

Two implementations of the same equation:

* **diagonal M_A** (the default vehicle): ``diag(M_A)`` is Pinocchio's *armature* on the six
  free-flyer coordinates of a private copy of the model, so ``pinocchio.aba`` and
  ``pinocchio.computeABADerivatives`` (with external forces) solve the hydrodynamic
  equations directly, O(n) and without forming M.
* **general symmetric M_A** (``matrix="..."`` in the URDF): CRBA, ``M_A`` added to the hull
  block, sparse Cholesky; derivatives from ``computeRNEADerivatives`` at the solution.

Linearization, both paths: ``a = a(q, v, u, w(q, v))`` with the hull wrench ``w = -h``
held fixed by Pinocchio's derivatives, plus the chain rule through
:func:`deepleng_ctrl.model.hydro.hydro_force_derivatives`:
``da/dx += M^-1[:, :6] (-dh/dx)``.  All in the tangent chart of ``pinocchio.integrate``;
no finite differences.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from .hydro import hydro_force_derivatives, hydro_force_terms
from ..rotations import skew

__all__ = ["prepare", "mass_matrix", "acceleration", "linearize", "acceleration_general",
           "linearize_general", "rk4_chart", "se3_ad", "enforce_joint_limits", "joint_stops", "clamped_joint_motion",
           "integrate_joint_limits"]


def prepare(vehicle) -> None:
    """Build the per-vehicle caches used by the hot paths (called by ``Vehicle``)."""
    model = vehicle.model
    fext = pin.StdVec_Force()
    for _ in range(model.njoints):
        fext.append(pin.Force.Zero())
    vehicle._fext = fext
    a_template = np.zeros((2 * model.nv, 2 * model.nv))
    a_template[:model.nv, model.nv:] = np.eye(model.nv)
    vehicle._a_template = a_template
    vehicle._zero_v = np.zeros(model.nv)
    ma = vehicle.hydro.added_mass
    if np.array_equal(ma, np.diag(np.diag(ma))):
        am_model = pin.Model(model)
        armature = np.array(am_model.armature, dtype=float)
        armature[:6] += np.diag(ma)
        am_model.armature = armature
        vehicle._am = (am_model, am_model.createData())
    else:
        vehicle._am = None


def _forces(vehicle, q, v, u, current):
    """Generalized input (8,) and external forces for Pinocchio: the hull wrench ``-h`` in
    hull axes is the root joint's generalized force (its motion subspace is the identity in
    the local frame), the thrust an external force fixed in the thruster frame."""
    h0, h1, h2, h3, h4, h5 = hydro_force_terms(vehicle.hydro, q[3:7], v[:6], current)
    f, tau_psi, tau_phi = u.tolist()
    fext = vehicle._fext
    fext[vehicle._thrust_joint] = vehicle._thrust_unit * f
    return np.array((-h0, -h1, -h2, -h3, -h4, -h5, tau_psi, tau_phi)), fext


def mass_matrix(vehicle, q: np.ndarray) -> np.ndarray:
    """(8, 8) ``M_RB(q) + M_A`` (symmetric)."""
    m = pin.crba(vehicle.model, vehicle.data, q)  # a symmetric copy of data.M
    m[:6, :6] += vehicle.hydro.added_mass
    return m


def acceleration(vehicle, q: np.ndarray, v: np.ndarray, u: np.ndarray, current=None) -> np.ndarray:
    """Generalized acceleration (8,); inputs are assumed validated (see ``Vehicle``)."""
    if vehicle._am is None:
        return acceleration_general(vehicle, q, v, u, current)
    tau, fext = _forces(vehicle, q, v, u, current)
    model, data = vehicle._am
    return pin.aba(model, data, q, v, tau, fext)


def rk4_chart(model, q: np.ndarray, v: np.ndarray, h: float, acc, a1=None):
    """One classical RK4 step of ``(q, v)' = (v, acc(q, v))`` on the chart, ``(q_new, v_new)``.

    ``model`` is the pinocchio model whose ``integrate`` moves the configuration (``q (nq,)``,
    ``v (nv,)``, body-frame twist for the free flyer); ``acc(q, v) -> (nv,)`` the generalized
    acceleration with the input and current held over the step; ``a1``, if given, is
    ``acc(q, v)`` already computed.  The stages are those of the plant, the filter's
    prediction and the adaptive trackers' roll-outs (one implementation, so they agree to the
    bit); the pose is 2nd order (no commutator terms, docs/simulation.md)."""
    a1 = acc(q, v) if a1 is None else a1
    v2 = v + (0.5 * h) * a1
    a2 = acc(pin.integrate(model, q, (0.5 * h) * v), v2)
    v3 = v + (0.5 * h) * a2
    a3 = acc(pin.integrate(model, q, (0.5 * h) * v2), v3)
    v4 = v + h * a3
    a4 = acc(pin.integrate(model, q, h * v3), v4)
    q_new = pin.integrate(model, q, (h / 6.0) * (v + 2.0 * v2 + 2.0 * v3 + v4))
    v_new = v + (h / 6.0) * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
    return q_new, v_new


def linearize(vehicle, x: np.ndarray, u: np.ndarray, current=None):
    """``A (16, 16)``, ``B (16, 3)``: Jacobians of ``[v; a(q, v, u)]`` in the tangent chart."""
    if vehicle._am is None:
        return linearize_general(vehicle, x, u, current)
    nv = vehicle.nv
    q, v = x[:vehicle.nq], x[vehicle.nq:]
    tau, fext = _forces(vehicle, q, v, u, current)
    model, data = vehicle._am
    ddq_dq, ddq_dv, minv = pin.computeABADerivatives(model, data, q, v, tau, fext)
    dh_dtheta, dh_dnu = hydro_force_derivatives(vehicle.hydro, q[3:7], v[:6], current)
    a_mat = vehicle._a_template.copy()  # zeros with the identity block d(q_dot)/d(dv)
    a_mat[nv:, :nv] = ddq_dq
    a_mat[nv:, nv:] = ddq_dv
    m6 = minv[:, :6]
    a_mat[nv:, 3:6] -= m6 @ dh_dtheta
    a_mat[nv:, nv:nv + 6] -= m6 @ dh_dnu
    b_mat = np.zeros((2 * nv, 3))
    b_mat[nv:, 1:] = minv[:, 6:]
    jac = pin.computeFrameJacobian(model, data, q, vehicle.thruster_frame_id, pin.LOCAL)
    b_mat[nv:, 0] = minv @ jac[0]
    return a_mat, b_mat


# ---------------------------------------------------------------------- general M_A
def _factor_mass_matrix(vehicle, q: np.ndarray) -> None:
    """CRBA, add M_A on the hull block, sparse Cholesky; all inside ``vehicle.data``."""
    pin.crba(vehicle.model, vehicle.data, q)
    vehicle.data.M[:6, :6] += vehicle.hydro.added_mass
    pin.cholesky.decompose(vehicle.model, vehicle.data)


def _bias(vehicle, q, v, u, current):
    """``ID(q, v, a, u) - M a`` (8,): everything but the inertial term."""
    tau, fext = _forces(vehicle, q, v, u, current)
    return pin.rnea(vehicle.model, vehicle.data, q, v, vehicle._zero_v, fext) - tau


def acceleration_general(vehicle, q, v, u, current=None) -> np.ndarray:
    """:func:`acceleration` for any symmetric M_A (CRBA + Cholesky)."""
    b = _bias(vehicle, q, v, u, current)
    _factor_mass_matrix(vehicle, q)
    return pin.cholesky.solve(vehicle.model, vehicle.data, -b)


def linearize_general(vehicle, x, u, current=None):
    """:func:`linearize` for any symmetric M_A (RNEA derivatives at the solution)."""
    nq, nv = vehicle.nq, vehicle.nv
    q, v = x[:nq], x[nq:]
    b = _bias(vehicle, q, v, u, current)
    _factor_mass_matrix(vehicle, q)
    a = pin.cholesky.solve(vehicle.model, vehicle.data, -b)
    m_inv = pin.cholesky.computeMinv(vehicle.model, vehicle.data).copy()
    # dID/dq, dID/dv at the solution: multibody part (wrenches fixed in their local frames)
    dtau_dq, dtau_dv, _ = pin.computeRNEADerivatives(vehicle.model, vehicle.data, q, v, a, vehicle._fext)
    rhs = np.zeros((nv, 2 * nv + 3))
    rhs[:, :nv] = dtau_dq
    rhs[:, nv:2 * nv] = dtau_dv
    dh_dtheta, dh_dnu = hydro_force_derivatives(vehicle.hydro, q[3:7], v[:6], current)
    rhs[:6, 3:6] += dh_dtheta
    rhs[:6, nv:nv + 6] += dh_dnu
    jac = pin.computeFrameJacobian(vehicle.model, vehicle.data, q, vehicle.thruster_frame_id, pin.LOCAL)
    rhs[:, 2 * nv] = -jac[0]
    rhs[6, 2 * nv + 1] = -1.0
    rhs[7, 2 * nv + 2] = -1.0
    sol = m_inv @ rhs
    a_mat = np.zeros((2 * nv, 2 * nv))
    a_mat[:nv, nv:] = np.eye(nv)
    a_mat[nv:] = -sol[:, :2 * nv]
    b_mat = np.zeros((2 * nv, 3))
    b_mat[nv:] = -sol[:, 2 * nv:]
    return a_mat, b_mat


def enforce_joint_limits(q: np.ndarray, v: np.ndarray, a_lo, a_hi, rate) -> tuple[bool, bool]:
    """The thruster's inelastic angle stops and rate clamps, in place on ``q`` (9,) and ``v``
    (8,): an angle beyond a stop is set onto it and a rate pushing further out is zeroed;
    rates are clamped to ``|rate|``.  Returns (an angle was on a stop, a rate was clamped).

    The clamp of a state, applied once: no simulator step uses it since the ninth session (the
    plant, the filter and the roll-outs call :func:`integrate_joint_limits`); it stays as the
    discrete model that :func:`clamped_joint_motion` is the limit of (the tests' reference)."""
    hit = clamped = False
    for j in (0, 1):
        ang, w = q[7 + j], v[6 + j]
        if ang > a_hi[j]:
            q[7 + j], hit = a_hi[j], True
            if w > 0.0:
                v[6 + j] = w = 0.0
        elif ang < a_lo[j]:
            q[7 + j], hit = a_lo[j], True
            if w < 0.0:
                v[6 + j] = w = 0.0
        if w > rate[j]:
            v[6 + j], clamped = rate[j], True
        elif w < -rate[j]:
            v[6 + j], clamped = -rate[j], True
    return hit, clamped


def _first_stop_hit(angle: float, rate: float, accel: float, stop: float, horizon: float) -> float:
    """Earliest ``s`` in ``(0, horizon]`` with ``angle + rate s + accel s^2 / 2 = stop``, or inf."""
    c = angle - stop
    if accel == 0.0:
        if rate == 0.0:
            return math.inf
        s = -c / rate
        return s if 0.0 < s <= horizon else math.inf
    disc = rate * rate - 2.0 * accel * c
    if disc < 0.0:
        return math.inf
    root = math.sqrt(disc)
    # the two roots without cancellation: q = -(rate + sign(rate) root), s = q / accel, 2 c / q
    qv = -(rate + math.copysign(root, rate))
    cands = [qv / accel] + ([2.0 * c / qv] if qv != 0.0 else [])
    hits = [s for s in cands if 0.0 < s <= horizon]
    return min(hits) if hits else math.inf


def clamped_joint_motion(angle: float, rate: float, accel: float, h: float, lo: float, hi: float,
                         rate_max: float) -> tuple[float, float, bool, bool]:
    """Exact motion over ``h`` [s] of one thruster joint with a constant acceleration
    ``accel`` [rad/s^2] under the rate clamp ``|rate| <= rate_max`` and the inelastic stops
    ``lo <= angle <= hi`` [rad], from ``(angle, rate)``.

    Continuous-time version of :func:`enforce_joint_limits`: the rate follows ``rate + accel t``
    until it reaches ``+-rate_max`` and is held there while ``accel`` pushes on; an angle that
    reaches a stop stays on it with zero rate while ``accel`` pushes outwards, and leaves it
    when ``accel`` turns.  A start outside the limits is first put inside them (as
    :func:`enforce_joint_limits` would).  Piecewise exact: free phases are parabolas, held
    phases lines, so the result does not depend on how a step is cut up (a clamp applied only
    after a step of length ``h`` lets the angle run ``accel h^2 / 2`` further than the held rate
    allows: 0.23 rad in a 0.05 s step at the 2.4 N m the NMPC commands, against a joint
    inertia of 0.013 kg m^2).

    Returns ``(angle, rate, on_stop, rate_clamped)`` at ``t + h``: the flags say the end state
    is on a stop or at the rate clamp.
    """
    a = accel
    if angle >= hi:
        angle, rate = hi, min(rate, 0.0)
    elif angle <= lo:
        angle, rate = lo, max(rate, 0.0)
    rate = min(max(rate, -rate_max), rate_max)
    t = float(h)
    for _ in range(8):  # phases: free, held rate, on a stop, free again, ...; never more than 5
        if t <= 0.0:
            break
        if (angle >= hi and a >= 0.0 and rate >= 0.0) or (angle <= lo and a <= 0.0 and rate <= 0.0):
            return (hi if angle >= hi else lo), 0.0, True, False  # pushed onto its stop: stays
        if (rate >= rate_max and a >= 0.0) or (rate <= -rate_max and a <= 0.0):
            stop = hi if rate > 0.0 else lo  # held at the clamp until the stop
            t_hit = (stop - angle) / rate
            if t_hit >= t:
                return angle + rate * t, rate, False, True
            angle, rate, t = stop, 0.0, t - t_hit
            continue
        s_end = t  # free: until the clamp, a stop or the end of the step
        if a > 0.0:
            s_end = min(s_end, (rate_max - rate) / a)
        elif a < 0.0:
            s_end = min(s_end, (-rate_max - rate) / a)
        s_hi = _first_stop_hit(angle, rate, a, hi, s_end)
        s_lo = _first_stop_hit(angle, rate, a, lo, s_end)
        s = min(s_end, s_hi, s_lo)
        rate_s = rate + a * s
        if s == s_hi or s == s_lo:
            angle = hi if s == s_hi else lo
            rate = 0.0 if (rate_s > 0.0) == (s == s_hi) else rate_s  # inelastic: an outward rate is lost
        else:
            angle += rate * s + 0.5 * a * s * s
            rate = rate_s if s == t else math.copysign(rate_max, a)
        t -= s
    rate = min(max(rate, -rate_max), rate_max)
    angle = min(max(angle, lo), hi)
    return angle, rate, angle in (lo, hi), abs(rate) >= rate_max


def integrate_joint_limits(q0, v0, q1: np.ndarray, v1: np.ndarray, h: float, a_lo, a_hi, rate) -> tuple[bool, bool]:
    """Replace the two thruster joints of a step ``(q0 (9,), v0 (8,)) -> (q1, v1)`` over ``h``
    [s], in place on ``q1``, ``v1``, by :func:`clamped_joint_motion` with the step's mean joint
    acceleration ``(v1 - v0) / h``: the stops and rate clamps of :func:`enforce_joint_limits`,
    applied exactly within the step instead of once at its end.  A joint that touches no
    limit within the step (its rate inside the clamp at both ends, so throughout, and its
    angle's parabola inside the stops) keeps the step's own values: the integrator's
    higher-order result, and the common case at a tenth of the cost.  ``a_lo, a_hi, rate`` as
    :func:`joint_stops` gives them.  Returns (a joint ends on a stop, a rate ends clamped)."""
    hit = clamped = False
    for j in (0, 1):
        lo, hi, r = a_lo[j], a_hi[j], rate[j]
        ang0, w0, ang1, w1 = float(q0[7 + j]), float(v0[6 + j]), float(q1[7 + j]), float(v1[6 + j])
        if -r < w0 < r and -r < w1 < r and lo < ang0 < hi and lo < ang1 < hi:
            if w0 * w1 >= 0.0 or lo < ang0 - w0 * w0 * h / (2.0 * (w1 - w0)) < hi:  # the turning point inside
                continue
        ang, w, on_stop, on_clamp = clamped_joint_motion(ang0, w0, (w1 - w0) / h, h, lo, hi, r)
        q1[7 + j], v1[6 + j] = ang, w
        hit |= on_stop
        clamped |= on_clamp
    return hit, clamped


def joint_stops(limits) -> tuple[list, list, list]:
    """``(angle_lower, angle_upper, rate)`` of ``limits`` (a ``Limits``) as float lists, the
    last three arguments of :func:`integrate_joint_limits` and :func:`enforce_joint_limits`
    (lists: they read them element by element, which is cheaper than indexing numpy arrays)."""
    return limits.angle_lower.tolist(), limits.angle_upper.tolist(), limits.rate.tolist()


def se3_ad(nu: np.ndarray) -> np.ndarray:
    """(6, 6) adjoint ``ad(nu)`` of a twist ``nu = (v, w)``: ``ad(nu) y = nu x y`` (motion cross)."""
    ad = np.zeros((6, 6))
    sw = skew(nu[3:6])
    ad[:3, :3] = sw
    ad[:3, 3:] = skew(nu[:3])
    ad[3:, 3:] = sw
    return ad
