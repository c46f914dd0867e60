"""Numeric forward dynamics of the vehicle and its exact linearization.

Equation of motion on the 8 generalized velocities (Fossen 2021 eq. 10.7 on the hull's six
free-flyer coordinates, Pinocchio's multibody terms on all eight)::

    (M_RB(q) + M_A) a + C_RB(q, v) v + g_w(q) - J_T(q)^T (f e_x) + S h(R, nu) = S_j tau_j

* ``M_RB``, ``C_RB v``, the weight ``g_w`` of every body and the thrust's generalized force
  come from one Pinocchio RNEA call with the thrust as an external force on the thruster
  body (so its direction moves with the thruster); ``M_RB`` from CRBA.
* ``h``: :func:`deepleng_ctrl.hydro.hydro_force` (added-mass Coriolis with Munk moments,
  damping, buoyancy, current) on the hull rows (``S`` selects them); ``M_A`` sits in the
  mass matrix, never applied as a force from an estimated acceleration.
* ``tau_j = (tau_psi, tau_phi)`` act on the two thruster joints.

Linearization: write the dynamics as inverse dynamics ``ID(q, v, a, u) = 0``.  Then
``da/dx = -M^-1 dID/dx`` at the solution ``a``; Pinocchio's ``computeRNEADerivatives``
(with the thrust as a body-fixed external force) gives the multibody part, and
:func:`deepleng_ctrl.hydro.hydro_force_derivatives` the hydrodynamic part, both in the
tangent chart of ``pinocchio.integrate``.  No finite differences.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from .hydro import hydro_force, hydro_force_derivatives
from .rotations import skew

__all__ = ["mass_matrix", "acceleration", "linearize", "se3_ad"]


def _factor_mass_matrix(vehicle, q: np.ndarray) -> None:
    """CRBA, add M_A on the hull block, sparse Cholesky; all inside ``vehicle.data``."""
    pin.crba(vehicle.model, vehicle.data, q)
    vehicle.data.M[:6, :6] += vehicle.hydro.added_mass
    pin.cholesky.decompose(vehicle.model, vehicle.data)


def mass_matrix(vehicle, q: np.ndarray) -> np.ndarray:
    """(8, 8) ``M_RB(q) + M_A`` (symmetric)."""
    m = pin.crba(vehicle.model, vehicle.data, q)  # a symmetric copy of data.M
    m[:6, :6] += vehicle.hydro.added_mass
    return m


def _bias(vehicle, q, v, u, current):
    """``ID(q, v, a, u) - M a`` (8,): everything but the inertial term."""
    vehicle._fext[vehicle._thrust_joint] = vehicle._thrust_unit * float(u[0])
    b = pin.rnea(vehicle.model, vehicle.data, q, v, vehicle._zero_v, vehicle._fext)
    b[:6] += hydro_force(vehicle.hydro, q[3:7], v[:6], current)
    b[6] -= u[1]
    b[7] -= u[2]
    return b


def acceleration(vehicle, q: np.ndarray, v: np.ndarray, u: np.ndarray, current=None) -> np.ndarray:
    """Generalized acceleration (8,); inputs are assumed validated (see ``Vehicle``)."""
    b = _bias(vehicle, q, v, u, current)
    _factor_mass_matrix(vehicle, q)
    return pin.cholesky.solve(vehicle.model, vehicle.data, -b)


def linearize(vehicle, x: np.ndarray, u: np.ndarray, current=None):
    """``A (16, 16)``, ``B (16, 3)``: Jacobians of ``[v; a(q, v, u)]`` in the tangent chart."""
    nq, nv = vehicle.nq, vehicle.nv
    q, v = x[:nq], x[nq:]
    b = _bias(vehicle, q, v, u, current)
    _factor_mass_matrix(vehicle, q)
    a = pin.cholesky.solve(vehicle.model, vehicle.data, -b)
    m_inv = pin.cholesky.computeMinv(vehicle.model, vehicle.data).copy()
    # multibody part of dID/dq, dID/dv at the solution acceleration (thrust body-fixed)
    dtau_dq, dtau_dv, _ = pin.computeRNEADerivatives(vehicle.model, vehicle.data, q, v, a, vehicle._fext)
    rhs = np.empty((nv, 2 * nv + 3))
    rhs[:, :nv] = dtau_dq
    rhs[:, nv:2 * nv] = dtau_dv
    dh_dtheta, dh_dnu = hydro_force_derivatives(vehicle.hydro, q[3:7], v[:6], current)
    rhs[:6, 3:6] += dh_dtheta
    rhs[:6, nv:nv + 6] += dh_dnu
    # dID/du: thrust enters as -J^T (f e_x) (thruster frame, local axes), joint torques as -tau
    jac = pin.computeFrameJacobian(vehicle.model, vehicle.data, q, vehicle.thruster_frame_id, pin.LOCAL)
    rhs[:, 2 * nv:] = 0.0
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


def se3_ad(nu: np.ndarray) -> np.ndarray:
    """(6, 6) adjoint ``ad(nu)`` of a twist ``nu = (v, w)``: ``ad(nu) y = nu x y`` (motion cross)."""
    ad = np.zeros((6, 6))
    sw = skew(nu[3:6])
    ad[:3, :3] = sw
    ad[:3, 3:] = skew(nu[:3])
    ad[3:, 3:] = sw
    return ad
