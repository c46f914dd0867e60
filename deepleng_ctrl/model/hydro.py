"""Fossen hydrodynamics of the hull, with exact analytic derivatives (numeric layer).

Equations (Fossen 2021, *Handbook of Marine Craft Hydrodynamics and Motion Control*, 2nd
ed.): with the hull's body velocity ``nu = (v_B, w_B)`` (Pinocchio's free-flyer velocity,
FLU body axes, about the hull origin CO), a constant irrotational world-frame current
``v_c`` and ``nu_c = (R^T v_c, 0)``, the relative velocity is ``nu_r = nu - nu_c`` and the
hull's equations of relative motion (eq. 10.1-10.7) read

    M_RB nu_dot + C_RB(nu) nu + M_A nu_r_dot + C_A(nu_r) nu_r + D(nu_r) nu_r + g(R) = tau

with ``nu_r_dot = nu_dot - nu_c_dot`` and ``nu_c_dot = (-w_B x R^T v_c, 0)``.  The
rigid-body part (``M_RB``, ``C_RB``, the weight of every body) is Pinocchio's.  This module
supplies everything else on the hull's six free-flyer coordinates:

    h(R, nu) = C_A(nu_r) nu_r + D(nu_r) nu_r - M_A nu_c_dot - (f_B, r_B x f_B)

so that ``(M_RB + M_A) nu_dot + C_RB nu + g_weight + h = tau``.

* ``C_A``: the skew-symmetric added-mass Coriolis matrix built from the whole 6x6 ``M_A``
  (Fossen eq. 6.43, his ``m2c``), Munk-moment terms kept.  With ``p = M_A nu_r``:
  ``C_A(nu_r) nu_r = (w_r x p_1, v_r x p_1 + w_r x p_2)``;  ``nu_r^T C_A nu_r = 0``.
* ``D(nu_r) nu_r = D_lin nu_r + D_quad |nu_r| nu_r`` (eq. 6.59-6.62, diagonal quadratic
  part); with ``abs_eps > 0`` the absolute value is smoothed to ``sqrt(x^2 + eps^2)``.
* Buoyancy ``B = rho g V`` acts along world +z at the centre of buoyancy ``r_B``:
  ``f_B = B R^T e_z`` (eq. 4.5 with z up).

Derivatives are taken with respect to the hull velocity ``nu`` and to a right (body-frame)
rotation perturbation ``R -> R Exp(dtheta)``, the same tangent convention as
``pinocchio.integrate`` on the free flyer.  Hydrodynamic parameters are stored positive:
``M_A = diag(-X_udot, ...)``, damping as dissipation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from ..checks import check_positive


__all__ = ["HydroParams", "buoyancy_derivative", "buoyancy_terms", "hydro_force", "hydro_force_terms", "hydro_force_derivatives", "rotate_to_body", "smooth_abs"]


def _as_matrix6(value, name: str, *, require_psd: bool) -> np.ndarray:
    arr = np.array(value, dtype=float)  # a copy: the stored one is made read-only, the caller's is not
    if arr.shape == (6,):
        arr = np.diag(arr)
    if arr.shape != (6, 6):
        raise ValueError(f"{name} must have 6 diagonal entries or be 6x6, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains non-finite values: {arr}")
    if not np.allclose(arr, arr.T, rtol=0.0, atol=1e-9 * max(1.0, np.abs(arr).max())):
        raise ValueError(f"{name} must be symmetric")
    if require_psd and np.linalg.eigvalsh(arr).min() < -1e-9 * max(1.0, np.abs(arr).max()):
        raise ValueError(f"{name} must be positive semi-definite (values are stored positive)")
    return arr


@dataclass(frozen=True, eq=False)
class HydroParams:
    """Hydrodynamic and hydrostatic parameters of the hull (SI units, FLU body axes).

    Attributes
    ----------
    link : name of the URDF link the parameters belong to (the free-flyer hull).
    fluid_density : rho [kg/m^3].
    volume : displaced volume V [m^3]; buoyancy is ``rho * gravity * V`` [N].
    center_of_buoyancy : r_B (3,) [m], in the hull frame, from the hull origin.
    added_mass : M_A (6, 6), symmetric positive semi-definite [kg, kg m, kg m^2].
    linear_damping : D_lin (6, 6), positive semi-definite [N s/m, N m s/rad].
    quadratic_damping : D_quad (6,) >= 0 [N s^2/m^2, N m s^2/rad^2].
    gravity : g [m/s^2] > 0 (taken from the Pinocchio model by the loader).
    abs_eps : smoothing of ``|x|`` in the quadratic damping; 0 means the exact ``|x|``.
    """

    link: str
    fluid_density: float
    volume: float
    center_of_buoyancy: np.ndarray
    added_mass: np.ndarray
    linear_damping: np.ndarray
    quadratic_damping: np.ndarray
    gravity: float = 9.81
    abs_eps: float = 0.0

    def __post_init__(self):
        for name in ("fluid_density", "volume", "gravity"):
            object.__setattr__(self, name, check_positive(getattr(self, name), f"hydrodynamics: {name}"))
        object.__setattr__(self, "abs_eps", check_positive(self.abs_eps, "hydrodynamics: abs_eps", allow_zero=True))
        r_b = np.array(self.center_of_buoyancy, dtype=float)  # copies (made read-only below), not the caller's
        if r_b.shape != (3,) or not np.all(np.isfinite(r_b)):
            raise ValueError(f"hydrodynamics: center_of_buoyancy must be 3 finite numbers, got {r_b}")
        object.__setattr__(self, "center_of_buoyancy", r_b)
        object.__setattr__(self, "added_mass", _as_matrix6(self.added_mass, "added_mass", require_psd=True))
        object.__setattr__(self, "linear_damping",
                           _as_matrix6(self.linear_damping, "linear_damping", require_psd=True))
        dq = np.array(self.quadratic_damping, dtype=float)
        if dq.shape != (6,) or not np.all(np.isfinite(dq)) or np.any(dq < 0.0):
            raise ValueError(f"hydrodynamics: quadratic_damping must be 6 finite numbers >= 0, got {dq}")
        object.__setattr__(self, "quadratic_damping", dq)
        for arr in (self.center_of_buoyancy, self.added_mass, self.linear_damping, self.quadratic_damping):
            arr.setflags(write=False)
        # precomputed forms for the hot path of hydro_force
        object.__setattr__(self, "_ma_dlin", np.vstack([self.added_mass, self.linear_damping]))
        ma_dlin_c = np.zeros((18, 9))
        ma_dlin_c[:6, :6] = self.added_mass
        ma_dlin_c[6:12, :6] = self.linear_damping
        ma_dlin_c[12:, 6:] = self.added_mass[:, :3]
        object.__setattr__(self, "_ma_dlin_c", ma_dlin_c)
        object.__setattr__(self, "_ma3", np.ascontiguousarray(self.added_mass[:, :3]))
        object.__setattr__(self, "_dquad", tuple(self.quadratic_damping.tolist()))
        object.__setattr__(self, "_buoyancy", self.fluid_density * self.gravity * self.volume)
        is_diag = all(np.array_equal(m, np.diag(np.diag(m))) for m in (self.added_mass, self.linear_damping))
        object.__setattr__(self, "_diagonal", tuple(np.diag(self.added_mass).tolist() + np.diag(
            self.linear_damping).tolist()) if is_diag else None)
        object.__setattr__(self, "_r_b", tuple(self.center_of_buoyancy.tolist()))

    @property
    def buoyancy(self) -> float:
        """Buoyant force B = rho g V [N]."""
        return self.fluid_density * self.gravity * self.volume

    def replace(self, **changes) -> "HydroParams":
        """A copy with some fields changed (validated again)."""
        return replace(self, **changes)


_DIAG6 = np.diag_indices(6)


def _dsmooth(x: float, eps: float) -> float:
    """d/dx of sqrt(x^2 + eps^2) x."""
    a = math.sqrt(x * x + eps * eps)
    return a + x * x / a


def smooth_abs(x: np.ndarray, eps: float) -> np.ndarray:
    """``|x|`` for ``eps == 0``, else ``sqrt(x^2 + eps^2)``."""
    return np.abs(x) if eps == 0.0 else np.sqrt(x * x + eps * eps)


def rotate_to_body(quat, vec) -> tuple:
    """``R^T vec`` as a float 3-tuple, for a unit quaternion (x, y, z, w) of R_WB.

    Plain float arithmetic: numpy costs about 1 us per operation on 3-vectors.
    """
    # plain floats: indexing a numpy array gives numpy scalars, ~10x slower per operation
    x, y, z, w = quat.tolist() if isinstance(quat, np.ndarray) else quat
    vx, vy, vz = vec.tolist() if isinstance(vec, np.ndarray) else vec
    # t = 2 (u x v) with u = -(x, y, z), the conjugate's vector part; R^T v = v + w t + u x t
    tx = 2.0 * (-y * vz + z * vy)
    ty = 2.0 * (-z * vx + x * vz)
    tz = 2.0 * (-x * vy + y * vx)
    return (vx + w * tx - y * tz + z * ty,
            vy + w * ty - z * tx + x * tz,
            vz + w * tz - x * ty + y * tx)


def _body_up(quat) -> tuple:
    """``R^T e_z`` (world up in body axes) for a unit quaternion (x, y, z, w)."""
    x, y, z, w = quat[0], quat[1], quat[2], quat[3]
    return (2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y))


def hydro_force(params: HydroParams, quat, nu, current=None) -> np.ndarray:
    """The hull's hydrodynamic and hydrostatic term ``h`` (6,) of the module docstring.

    Parameters
    ----------
    quat : (4,) unit quaternion (x, y, z, w) of R_WB, the hull orientation.
    nu : (6,) hull body velocity (linear, angular) [m/s, rad/s].
    current : None or (3,) world-frame water velocity [m/s].

    Returns
    -------
    (6,) generalized force on the LEFT-hand side of the equations of motion (so the fluid
    pushes the hull with ``-h``), in body axes about the hull origin.
    """
    return np.array(hydro_force_terms(params, quat, nu, current))


def hydro_force_terms(params: HydroParams, quat, nu, current=None) -> tuple:
    """:func:`hydro_force` as a tuple of six floats (the dynamics' hot path builds its own
    arrays from them)."""
    qx, qy, qz, qw = quat.tolist() if isinstance(quat, np.ndarray) else quat
    n0, n1, n2, n3, n4, n5 = nu.tolist() if isinstance(nu, np.ndarray) else nu
    bx, by, bz = _body_up((qx, qy, qz, qw))
    diag = params._diagonal
    if diag is not None:
        # diagonal M_A and D_lin (the default vehicle): all in floats, no matvec
        ma0, ma1, ma2, ma3, ma4, ma5, dl0, dl1, dl2, dl3, dl4, dl5 = diag
        if current is None:
            m0 = m1 = m2 = m3 = m4 = m5 = 0.0
        else:
            c0, c1, c2 = rotate_to_body((qx, qy, qz, qw), current)
            n0, n1, n2 = n0 - c0, n1 - c1, n2 - c2
            # M_A nu_c_dot with nu_c_dot = (v_cb x w, 0)
            m0, m1, m2 = ma0 * (c1 * n5 - c2 * n4), ma1 * (c2 * n3 - c0 * n5), ma2 * (c0 * n4 - c1 * n3)
            m3 = m4 = m5 = 0.0
        p0, p1, p2, p3, p4, p5 = ma0 * n0, ma1 * n1, ma2 * n2, ma3 * n3, ma4 * n4, ma5 * n5
        d0, d1, d2, d3, d4, d5 = dl0 * n0, dl1 * n1, dl2 * n2, dl3 * n3, dl4 * n4, dl5 * n5
    elif current is None:
        # one matvec for both M_A nu_r and D_lin nu_r
        p0, p1, p2, p3, p4, p5, d0, d1, d2, d3, d4, d5 = (params._ma_dlin @ np.array(
            [n0, n1, n2, n3, n4, n5])).tolist()
        m0 = m1 = m2 = m3 = m4 = m5 = 0.0
    else:
        c0, c1, c2 = rotate_to_body((qx, qy, qz, qw), current)
        n0, n1, n2 = n0 - c0, n1 - c1, n2 - c2
        # nu_c_dot = (v_cb x w, 0); one matvec gives M_A nu_r, D_lin nu_r and M_A nu_c_dot
        p0, p1, p2, p3, p4, p5, d0, d1, d2, d3, d4, d5, m0, m1, m2, m3, m4, m5 = (params._ma_dlin_c @ np.array(
            [n0, n1, n2, n3, n4, n5, c1 * n5 - c2 * n4, c2 * n3 - c0 * n5, c0 * n4 - c1 * n3])).tolist()
    eps = params.abs_eps
    if eps == 0.0:
        a0, a1, a2, a3, a4, a5 = abs(n0), abs(n1), abs(n2), abs(n3), abs(n4), abs(n5)
    else:
        e2 = eps * eps
        a0, a1, a2 = math.sqrt(n0 * n0 + e2), math.sqrt(n1 * n1 + e2), math.sqrt(n2 * n2 + e2)
        a3, a4, a5 = math.sqrt(n3 * n3 + e2), math.sqrt(n4 * n4 + e2), math.sqrt(n5 * n5 + e2)
    q0, q1, q2, q3, q4, q5 = params._dquad
    bb = params._buoyancy
    fx, fy, fz = bb * bx, bb * by, bb * bz
    rx, ry, rz = params._r_b
    # C_A(nu_r) nu_r = (w_r x p1, v_r x p1 + w_r x p2) (w_r = w), damping, -M_A nu_c_dot,
    # then -(f_B, r_B x f_B)
    return (
        n4 * p2 - n5 * p1 + d0 + q0 * a0 * n0 - m0 - fx,
        n5 * p0 - n3 * p2 + d1 + q1 * a1 * n1 - m1 - fy,
        n3 * p1 - n4 * p0 + d2 + q2 * a2 * n2 - m2 - fz,
        n1 * p2 - n2 * p1 + n4 * p5 - n5 * p4 + d3 + q3 * a3 * n3 - m3 - (ry * fz - rz * fy),
        n2 * p0 - n0 * p2 + n5 * p3 - n3 * p5 + d4 + q4 * a4 * n4 - m4 - (rz * fx - rx * fz),
        n0 * p1 - n1 * p0 + n3 * p4 - n4 * p3 + d5 + q5 * a5 * n5 - m5 - (rx * fy - ry * fx),
    )


def buoyancy_terms(params: HydroParams, quat) -> np.ndarray:
    """The hydrostatic part ``h_B = -(f_B, r_B x f_B)`` (6,) of :func:`hydro_force`, with
    ``f_B = B R^T e_z`` (buoyancy along world +z, in hull axes)."""
    quat = quat.tolist() if isinstance(quat, np.ndarray) else quat
    bx, by, bz = _body_up(quat)
    bb = params._buoyancy
    fx, fy, fz = bb * bx, bb * by, bb * bz
    rx, ry, rz = params._r_b
    return np.array((-fx, -fy, -fz, -(ry * fz - rz * fy), -(rz * fx - rx * fz), -(rx * fy - ry * fx)))


def buoyancy_derivative(params: HydroParams, quat) -> np.ndarray:
    """(6, 3) ``d h_B / d theta`` of :func:`buoyancy_terms` for a right rotation perturbation
    ``R Exp(theta)``: ``d f_B/d theta = S(f_B)``, rows ``-S(f_B)`` and
    ``-S(r_B) S(f_B) = (r_B . f_B) I - f_B r_B^T``."""
    quat = quat.tolist() if isinstance(quat, np.ndarray) else quat
    bx, by, bz = _body_up(quat)
    bb = params._buoyancy
    fx, fy, fz = bb * bx, bb * by, bb * bz
    rx, ry, rz = params._r_b
    return np.array([
        [0.0, fz, -fy],
        [-fz, 0.0, fx],
        [fy, -fx, 0.0],
        [ry * fy + rz * fz, -ry * fx, -rz * fx],
        [-rx * fy, rx * fx + rz * fz, -rz * fy],
        [-rx * fz, -ry * fz, rx * fx + ry * fy],
    ])


def hydro_force_derivatives(params: HydroParams, quat, nu, current=None):
    """Exact partial derivatives of :func:`hydro_force`.

    With ``p = M_A nu_r``: ``d(C_A(nu_r) nu_r)/d nu_r = C_A(nu_r) + [[S(w), 0], [S(v_r), S(w)]] M_A``;
    ``d|x|x/dx = 2|x|``; ``d(R^T y)/d theta = S(R^T y)`` for ``R -> R Exp(theta)``.

    Returns
    -------
    dh_dtheta : (6, 3) with respect to a right rotation perturbation ``R Exp(dtheta)``.
    dh_dnu : (6, 6) with respect to the hull body velocity.
    """
    quat = quat.tolist() if isinstance(quat, np.ndarray) else quat
    n0, n1, n2, n3, n4, n5 = nu.tolist() if isinstance(nu, np.ndarray) else nu
    w0, w1, w2 = n3, n4, n5
    if current is not None:
        c0, c1, c2 = rotate_to_body(quat, current)
        n0, n1, n2 = n0 - c0, n1 - c1, n2 - c2
    eps = params.abs_eps
    q0, q1, q2, q3, q4, q5 = params._dquad
    if eps == 0.0:  # d(|x| x)/dx
        g0, g1, g2, g3, g4, g5 = 2 * abs(n0), 2 * abs(n1), 2 * abs(n2), 2 * abs(n3), 2 * abs(n4), 2 * abs(n5)
    else:
        g0, g1, g2, g3, g4, g5 = (_dsmooth(n, eps) for n in (n0, n1, n2, n3, n4, n5))
    diag = params._diagonal
    if diag is not None:
        # diagonal M_A and D_lin: C_A(nu_r) + L M_A + D_lin + diag(D_quad g), entry by entry
        ma0, ma1, ma2, ma3, ma4, ma5, dl0, dl1, dl2, dl3, dl4, dl5 = diag
        p0, p1, p2, p3, p4, p5 = ma0 * n0, ma1 * n1, ma2 * n2, ma3 * n3, ma4 * n4, ma5 * n5
        jac = np.array([
            [dl0 + q0 * g0, -w2 * ma1, w1 * ma2, 0.0, p2, -p1],
            [w2 * ma0, dl1 + q1 * g1, -w0 * ma2, -p2, 0.0, p0],
            [-w1 * ma0, w0 * ma1, dl2 + q2 * g2, p1, -p0, 0.0],
            [0.0, p2 - n2 * ma1, n1 * ma2 - p1, dl3 + q3 * g3, p5 - w2 * ma4, w1 * ma5 - p4],
            [n2 * ma0 - p2, 0.0, p0 - n0 * ma2, w2 * ma3 - p5, dl4 + q4 * g4, p3 - w0 * ma5],
            [p1 - n1 * ma0, n0 * ma1 - p0, 0.0, p4 - w1 * ma3, w0 * ma4 - p3, dl5 + q5 * g5],
        ])
    else:
        ma = params.added_mass
        p0, p1, p2, p3, p4, p5 = (ma @ np.array([n0, n1, n2, n3, n4, n5])).tolist()
        # C_A(nu_r) = [[0, -S(p1)], [-S(p1), -S(p2)]]
        jac = np.array([
            [0.0, 0.0, 0.0, 0.0, p2, -p1],
            [0.0, 0.0, 0.0, -p2, 0.0, p0],
            [0.0, 0.0, 0.0, p1, -p0, 0.0],
            [0.0, p2, -p1, 0.0, p5, -p4],
            [-p2, 0.0, p0, -p5, 0.0, p3],
            [p1, -p0, 0.0, p4, -p3, 0.0],
        ])
        lever = np.array([
            [0.0, -w2, w1, 0.0, 0.0, 0.0],
            [w2, 0.0, -w0, 0.0, 0.0, 0.0],
            [-w1, w0, 0.0, 0.0, 0.0, 0.0],
            [0.0, -n2, n1, 0.0, -w2, w1],
            [n2, 0.0, -n0, w2, 0.0, -w0],
            [-n1, n0, 0.0, -w1, w0, 0.0],
        ])
        jac += lever @ ma
        jac += params.linear_damping
        jac[_DIAG6] += params.quadratic_damping * np.array([g0, g1, g2, g3, g4, g5])
    dh_dtheta = buoyancy_derivative(params, quat)
    if current is None:
        return dh_dtheta, jac
    s_c = np.array([[0.0, -c2, c1], [c2, 0.0, -c0], [-c1, c0, 0.0]])
    ma3 = params._ma3
    # nu_r[:3] = nu[:3] - R^T v_c: d/dtheta = -S(v_cb); and -M_A[:, :3] (v_cb x w):
    # d/dw = -M_A[:, :3] S(v_cb), d/dtheta = M_A[:, :3] S(w) S(v_cb)
    s_w = np.array([[0.0, -w2, w1], [w2, 0.0, -w0], [-w1, w0, 0.0]])
    dh_dtheta += (ma3 @ s_w - jac[:, :3]) @ s_c
    jac[:, 3:] -= ma3 @ s_c
    return dh_dtheta, jac
