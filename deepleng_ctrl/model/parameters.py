"""The vehicle dynamics as a function of the hydrodynamic unknowns and the current, with
exact derivatives (what an estimator of the ocean and of the vehicle needs).

Parameters (the vector ``theta``, order :data:`PARAMETER_NAMES`)
------------------------------------------------------------------
* ``log_added_mass_scale`` ``l_a``: ``M_A -> s_a M_A`` with ``s_a = exp(l_a)``;
* ``log_damping_scale`` ``l_d``: ``D_lin, D_quad -> s_d D_lin, s_d D_quad``, ``s_d = exp(l_d)``
  (one scale for the linear and the quadratic terms and all six axes: the scenarios perturb
  them together, and the built-in maneuvers excite mostly surge, heave and pitch; see
  ``docs/estimation.md`` for the identifiability measured per maneuver);
* ``buoyancy_surplus`` ``b``: ``B -> (1 + b) B``, i.e. a fraction of the nominal buoyancy
  (of the weight for the neutrally buoyant default);
* optionally a fourth entry, ``com_shift_x`` ``d`` [m] (:data:`COM_SHIFT_NAME`): the hull's
  centre of gravity moved by ``d`` along the hull x axis (``Vehicle.modified(com_shift=(d, 0,
  0))``, its rotational inertia about the CG kept).  The navigation filter estimates it: an
  unmodelled CG offset of 3 mm puts a pitch moment of ``m g d = 3.4 N m`` on the hull, which
  the filter otherwise explains by a vertical current through the Munk moment
  (``docs/estimation.md``, section 10).

``theta = 0`` is the nominal vehicle; :func:`modified_kwargs` maps ``theta`` to the keywords
of :meth:`~deepleng_ctrl.model.vehicle.Vehicle.modified` that build the same plant.

Equations
---------
The hull term of :mod:`~deepleng_ctrl.model.hydro` is linear in each scale::

    h(theta) = s_a h_A + s_d h_D + (1 + b) h_B
    h_A = C_A(nu_r) nu_r - M_A nu_c_dot      (added mass, Fossen 2021 eq. 6.43)
    h_D = D(nu_r) nu_r                        (damping, eq. 6.59-6.62)
    h_B = -(f_B, r_B x f_B)                   (buoyancy, eq. 4.5 with z up)

and the equations of motion (Fossen eq. 10.7; module :mod:`.dynamics`) are
``(M_RB(q) + s_a S' M_A S) a = tau(q, v, u) - S' h(theta)`` with ``S`` the selection of the
hull's six free-flyer coordinates.  Differentiating at fixed ``(q, v, u)``::

    da/dl_a = -s_a M^-1 S' (M_A a_hull + h_A)      (M_A sits inside the mass matrix)
    da/dl_d = -s_d M^-1 S' h_D
    da/db   = -M^-1 S' h_B
    da/dd   = -M^-1 S' dF_hull/dd                     (the hull body's RNEA force, below)

The hull body's spatial force in the recursive Newton-Euler algorithm is ``F = I a_h +
v_h x* (I v_h)`` with ``a_h = (a_lin + R^T g_up, a_ang)`` (gravity as an acceleration of the
base, Featherstone 2008 sec. 5.3), ``v_h = nu`` and Pinocchio's inertia product
``I (l, w) = (f, I_c w + c x f)``, ``f = m (l - c x w)``, ``c`` the CG.  With ``c = c_0 + d e_x``::

    d(I (l, w))/dd = (-m e_x x w,  e_x x f + c x (-m e_x x w))
    dF/dd = d(I a_h)/dd + v_h x* d(I v_h)/dd

(:func:`com_shift_force_derivative`).  ``F`` is quadratic in ``d`` (``I_c`` fixed), and the
derivative is exact at every ``d`` (the private model's CG is moved to ``c_0 + d e_x``).

The current enters only through ``nu_r = nu - (R^T v_c, 0)`` and ``nu_c_dot =
(-w x R^T v_c, 0)``: with ``J_r = dh/dnu_r`` and ``c_B = R^T v_c``,
``dh/dv_c = (-J_r[:, :3] + s_a M_A[:, :3] S(w)) R^T`` and ``da/dv_c = -M^-1 S' dh/dv_c``.
The state derivatives are those of :func:`~deepleng_ctrl.model.dynamics.linearize` with
the scaled parameters.  All derivatives are exact (tested against central differences in
``tests/test_dynamics.py``).

Implementation: a private copy of the Pinocchio model whose armature holds ``s_a diag(M_A)``
(updated only when ``l_a`` changes), a fixed added-mass-only :class:`~.hydro.HydroParams` and
the diagonal damping in closed form, whose terms are scaled, so nothing is rebuilt per call:
no :meth:`Vehicle.modified` in the hot loop.  Diagonal ``M_A`` and ``D_lin`` only (the
armature path; the default vehicle).
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from .dynamics import se3_ad
from .hydro import (buoyancy_derivative, buoyancy_terms, hydro_force_derivatives, hydro_force_terms,
                    rotate_to_body)

__all__ = ["COM_SHIFT_NAME", "PARAMETER_NAMES", "ParametricDynamics", "com_shift_force_derivative",
           "modified_kwargs"]

PARAMETER_NAMES = ("log_added_mass_scale", "log_damping_scale", "buoyancy_surplus")
COM_SHIFT_NAME = "com_shift_x"  # the optional fourth entry of theta [m]
_DIAG6 = np.diag_indices(6)
_DIAG3 = np.diag_indices(3)


def modified_kwargs(theta) -> dict:
    """``Vehicle.modified`` keywords of the plant with parameters ``theta`` (3,) or (4,):
    ``added_mass_scale = exp(l_a)``, ``damping_scale = exp(l_d)``, ``buoyancy_scale = 1 + b``,
    and with a fourth entry ``com_shift = (d, 0, 0)``."""
    theta = [float(t) for t in theta]
    if len(theta) not in (3, 4):
        raise ValueError(f"theta must have 3 or 4 entries, got {len(theta)}")
    out = {"added_mass_scale": math.exp(theta[0]), "damping_scale": math.exp(theta[1]),
           "buoyancy_scale": 1.0 + theta[2]}
    if len(theta) == 4:
        out["com_shift"] = (theta[3], 0.0, 0.0)
    return out


def _cross3(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def com_shift_force_derivative(mass: float, lever, nu, a_hull) -> np.ndarray:
    """``dF/dd`` (6,) (linear; angular) [N/m, N m/m]: the derivative of the hull body's RNEA
    force ``F = I a_h + v_h x* (I v_h)`` with respect to a shift ``d`` of its CG along the
    hull x axis (module docstring), at the CG ``lever`` (3,) [m] in hull axes.

    ``nu`` (6,) the hull twist (linear; angular) in hull axes, ``a_hull`` (6,) its spatial
    acceleration including gravity, ``(a_lin + R^T g_up, a_ang)``."""
    def d_inertia(lin, ang):
        f = [mass * (li - ci) for li, ci in zip(lin, _cross3(lever, ang))]
        df = (0.0, mass * ang[2], -mass * ang[1])  # -m e_x x w
        cdf = _cross3(lever, df)
        dn = (cdf[0], -f[2] + cdf[1], f[1] + cdf[2])  # e_x x f = (0, -f_z, f_y)
        return df, dn

    da_f, da_n = d_inertia(a_hull[:3], a_hull[3:])
    lin, ang = nu[:3], nu[3:]
    dv_f, dv_n = d_inertia(lin, ang)
    # v x* (f, n) = (w x f, w x n + v x f)
    wf, wn, vf = _cross3(ang, dv_f), _cross3(ang, dv_n), _cross3(lin, dv_f)
    return np.array([da_f[0] + wf[0], da_f[1] + wf[1], da_f[2] + wf[2],
                     da_n[0] + wn[0] + vf[0], da_n[1] + wn[1] + vf[1], da_n[2] + wn[2] + vf[2]])


def _skew(w0, w1, w2) -> np.ndarray:
    return np.array([[0.0, -w2, w1], [w2, 0.0, -w0], [-w1, w0, 0.0]])


class ParametricDynamics:
    """``[v; a(q, v, u; v_c, theta)]`` of a vehicle and its exact Jacobians.

    Parameters
    ----------
    vehicle : the nominal Vehicle (diagonal added mass).  Its current keywords and
        behaviour are untouched: this object owns a copy of the Pinocchio model.

    Raises
    ------
    ValueError if the vehicle's added mass is not diagonal.
    """

    n_params = len(PARAMETER_NAMES)

    def __init__(self, vehicle):
        if vehicle._am is None:
            raise ValueError("ParametricDynamics needs a diagonal added-mass matrix (the armature path)")
        self.vehicle = vehicle
        self._model = pin.Model(vehicle.model)
        self._data = self._model.createData()
        self._arm0 = np.array(vehicle.model.armature, dtype=float)
        hydro = vehicle.hydro
        self._ma = np.diag(hydro.added_mass).copy()
        self._ma3 = np.ascontiguousarray(hydro.added_mass[:, :3])
        if not np.array_equal(hydro.linear_damping, np.diag(np.diag(hydro.linear_damping))):
            raise ValueError("ParametricDynamics needs a diagonal linear damping matrix")
        self._hp_a = hydro.replace(linear_damping=np.zeros(6), quadratic_damping=np.zeros(6))
        self._dlin = tuple(np.diag(hydro.linear_damping).tolist())
        self._dquad = tuple(hydro.quadratic_damping.tolist())
        self._eps = hydro.abs_eps
        self._hydro = hydro
        self._fext = pin.StdVec_Force()
        for _ in range(self._model.njoints):
            self._fext.append(pin.Force.Zero())
        self._thrust_joint = vehicle._thrust_joint
        self._thrust_unit = vehicle._thrust_unit
        self._frame = vehicle.thruster_frame_id
        self._la = None
        self._set_added_mass(0.0)
        hull = vehicle.model.inertias[1]
        self._hull = (float(hull.mass), np.array(hull.lever, dtype=float), np.array(hull.inertia, dtype=float))
        self._g_up = -np.array(vehicle.model.gravity.linear, dtype=float)
        self._d = 0.0

    # ------------------------------------------------------------------ internals
    def _set_added_mass(self, la: float) -> None:
        if la != self._la:
            arm = self._arm0.copy()
            arm[:6] += math.exp(la) * self._ma
            self._model.armature = arm
            self._la = la

    def _set_com_shift(self, d: float) -> None:
        """Move the private model's hull CG to ``c_0 + d e_x`` (only when ``d`` changes)."""
        if d != self._d:
            mass, lever, inertia = self._hull
            self._model.inertias[1] = pin.Inertia(mass, lever + np.array([d, 0.0, 0.0]), inertia)
            self._d = d

    def _damping(self, quat, nu, current):
        """``h_D = D_lin nu_r + D_quad |nu_r| nu_r`` (6,) and its diagonal Jacobian (6,) in
        ``nu_r``, in float arithmetic (numpy costs ~1 us per operation on 6-vectors)."""
        nr = list(nu)
        if current is not None:
            c0, c1, c2 = rotate_to_body(quat, current)
            nr[0] -= c0
            nr[1] -= c1
            nr[2] -= c2
        eps = self._eps
        h, jac = [], []
        for n, dl, dq in zip(nr, self._dlin, self._dquad):
            if eps == 0.0:
                mag = abs(n)
                slope = 2.0 * mag
            else:
                mag = math.sqrt(n * n + eps * eps)
                slope = mag + n * n / mag
            h.append(dl * n + dq * mag * n)
            jac.append(dl + dq * slope)
        return h, jac

    def hydro_parts(self, quat, nu, current):
        """``h_A, h_D, h_B`` (6,) each at the nominal parameters (module docstring)."""
        quat = quat.tolist() if isinstance(quat, np.ndarray) else quat
        nu = nu.tolist() if isinstance(nu, np.ndarray) else nu
        h_b = buoyancy_terms(self._hydro, quat)
        h_ab = hydro_force_terms(self._hp_a, quat, nu, current)
        h_d, _ = self._damping(quat, nu, current)
        return np.array(h_ab) - h_b, np.array(h_d), h_b

    def _tau(self, q, v, u, current, theta):
        """The scales, the hull parts ``h_A, h_D, h_B``, the generalized input (8,) and the thrust."""
        la, ld, b = float(theta[0]), float(theta[1]), float(theta[2])
        self._set_added_mass(la)
        self._set_com_shift(float(theta[3]) if len(theta) > 3 else 0.0)
        s_a, s_d = math.exp(la), math.exp(ld)
        h_a, h_d, h_b = self.hydro_parts(q[3:7], v[:6], current)
        tau = np.empty(8)
        tau[:6] = -(s_a * h_a + s_d * h_d + (1.0 + b) * h_b)
        tau[6:] = u[1:]
        self._fext[self._thrust_joint] = self._thrust_unit * float(u[0])
        return (s_a, s_d, b), (h_a, h_d, h_b), tau

    # ------------------------------------------------------------------ public
    def acceleration(self, q, v, u, current, theta) -> np.ndarray:
        """Generalized acceleration (8,) of the plant with parameters ``theta`` (3,) or (4,) in the
        world-frame ``current`` (3,) [m/s]; inputs are not validated (hot path)."""
        _, _, tau = self._tau(q, v, u, current, theta)
        return pin.aba(self._model, self._data, q, v, tau, self._fext).copy()

    def dynamics(self, x, u, current, theta) -> np.ndarray:
        """Tangent-space state derivative (16,) ``[v; a]`` (as :meth:`Vehicle.dynamics`)."""
        out = np.empty(16)
        out[:8] = x[9:]
        out[8:] = self.acceleration(x[:9], x[9:], u, current, theta)
        return out

    def linearize(self, x, u, current, theta, *, error: bool = False, inputs: bool = True):
        """Exact Jacobians of :meth:`dynamics`.

        Parameters
        ----------
        x : (17,) state.  u : (3,) input.  current : (3,) world current [m/s].
        theta : (3,) parameters (:data:`PARAMETER_NAMES`), or (4,) with the CG shift ``d``.
        error : if True, ``A`` is that of the error dynamics along a solution (the block
            ``A[:6, :6] = -ad(nu)`` of :meth:`Vehicle.linearize_error`).
        inputs : if False, ``B`` is left zero (not computed: the filter does not need it).

        Returns
        -------
        f : (16,) ``dynamics(x, u, current, theta)``.
        A : (16, 16) w.r.t. the tangent of ``x`` (perturbed with ``Vehicle.integrate``).
        B : (16, 3) w.r.t. ``u``.
        G_c : (16, 3) w.r.t. the world-frame current.
        G_p : (16, len(theta)) w.r.t. ``theta``.
        """
        q, v = x[:9], x[9:]
        (s_a, s_d, _b), (h_a, h_d, h_b), tau = self._tau(q, v, u, current, theta)
        beta = 1.0 + float(theta[2])
        model, data = self._model, self._data
        ddq_dq, ddq_dv, minv = pin.computeABADerivatives(model, data, q, v, tau, self._fext)
        acc = data.ddq.copy()
        a_mat = np.zeros((16, 16))
        a_mat[:8, 8:] = np.eye(8)
        a_mat[8:, :8] = ddq_dq  # copies out of Pinocchio's data
        a_mat[8:, 8:] = ddq_dv
        minv = minv.copy()
        quat, nu = q[3:7], v[:6]
        dth_a, jac_a = hydro_force_derivatives(self._hp_a, quat, nu, current)
        dth_b = buoyancy_derivative(self._hydro, quat)
        _, jd = self._damping(quat.tolist(), nu.tolist(), current)
        jd = np.array(jd)
        cb = (0.0, 0.0, 0.0) if current is None else rotate_to_body(quat, current)
        rot = pin.Quaternion(float(quat[3]), float(quat[0]), float(quat[1]), float(quat[2])).toRotationMatrix()
        # every hull-force derivative side by side, mapped through M^-1 S' in one product:
        # [dh/dtheta (3) | dh/dnu (6) | dh/dv_c (3) | dh/dl_a, dh/dl_d, dh/db (3)]
        rhs = np.empty((6, 15))
        # damping: d h_D/d nu = diag(jd); nu_r[:3] = nu[:3] - R^T v_c, d(R^T v_c)/d theta = S(c_B)
        rhs[:, 0:3] = s_a * (dth_a - dth_b) + beta * dth_b
        rhs[:3, 0:3] -= s_d * (jd[:3, None] * _skew(*cb))
        rhs[:, 3:9] = s_a * jac_a
        rhs[:, 3:9][_DIAG6] += s_d * jd
        # current: d(c_B)/d(v_c) = R^T; jac_a[:, :3] is d h_A / d nu_r[:3]
        dh_dcb = s_a * (self._ma3 @ _skew(*nu[3:6].tolist()) - jac_a[:, :3])
        dh_dcb[_DIAG3] -= s_d * jd[:3]
        rhs[:, 9:12] = dh_dcb @ rot.T
        rhs[:, 12] = s_a * (self._ma * acc[:6] + h_a)
        rhs[:, 13] = s_d * h_d
        rhs[:, 14] = h_b
        sol = minv[:, :6] @ rhs
        a_mat[8:, 3:6] -= sol[:, 0:3]
        a_mat[8:, 8:14] -= sol[:, 3:9]
        if error:
            a_mat[:6, :6] = -se3_ad(nu)
        b_mat = np.zeros((16, 3))
        if inputs:
            b_mat[8:, 1:] = minv[:, 6:]
            jac = pin.computeFrameJacobian(model, data, q, self._frame, pin.LOCAL)
            b_mat[8:, 0] = minv @ jac[0]
        g_c = np.zeros((16, 3))
        g_c[8:] = -sol[:, 9:12]
        g_p = np.zeros((16, len(theta)))
        g_p[8:, :3] = -sol[:, 12:15]
        if len(theta) > 3:
            mass, lever, _ = self._hull
            a_hull = acc[:6].copy()
            a_hull[:3] += rot.T @ self._g_up
            lever = (lever[0] + self._d, lever[1], lever[2])
            g_p[8:, 3] = -minv[:, :6] @ com_shift_force_derivative(mass, lever, nu.tolist(), a_hull.tolist())
        f = np.empty(16)
        f[:8] = v
        f[8:] = acc
        return f, a_mat, b_mat, g_c, g_p
