"""CasADi mirror of the vehicle dynamics: Pinocchio's algorithms and Fossen's hull terms over SX.

pip's ``pin`` has no ``pinocchio.casadi``, so this module re-derives, from a plain
``pinocchio.Model`` (``joints``, ``parents``, ``jointPlacements``, ``inertias``, ``gravity``),
the expressions the numeric layer gets from Pinocchio:

* :func:`rnea_expr` - the recursive Newton-Euler algorithm (Featherstone 2008, Table 5.1;
  Pinocchio's ``rnea`` with external forces in the LOCAL joint frames)::

      v_i = iX_l v_l + S_i qd_i,     a_i = iX_l a_l + S_i qdd_i + v_i x (S_i qd_i),   a_0 = -g
      f_i = I_i a_i + v_i x* I_i v_i - fext_i,   tau_i = S_i^T f_i,   f_l += lX*_i f_i

* :func:`crba_expr` - the composite-rigid-body algorithm (Featherstone Table 6.2) for ``M_RB(q)``.
* :func:`integrate_expr` / :func:`difference_expr` - ``pinocchio.integrate`` /
  ``pinocchio.difference``: the SE(3) exponential / logarithm on a free flyer (right, body-frame
  perturbation ``M -> M Exp6(dq)``), Euclidean on bounded 1-dof joints.  Near zero angle the
  closed forms are replaced by Taylor series (``casadi.if_else``) so that values AND derivatives
  stay finite at ``dx = 0``.
* :func:`hydro_expr` - Fossen (2021) eq. 10.1-10.7 hull terms exactly as
  :func:`deepleng_ctrl.model.hydro.hydro_force`: ``h = C_A(nu_r) nu_r + D(nu_r) nu_r - M_A nu_c_dot -
  (f_B, r_B x f_B)`` (eq. 6.43 with Munk terms, eq. 6.59-6.62, eq. 4.5 with z up).

:class:`SymbolicVehicle` assembles these into ``casadi.Function`` objects for a
:class:`deepleng_ctrl.model.vehicle.Vehicle`; the equations of motion are (Fossen eq. 10.7)::

    r(q, v, a, u, v_c) = (M_RB(q) + M_A) a + C_RB(v) v + g_w(q) + h(R, nu, v_c) - tau(q, u) = 0

Spatial vectors are Pinocchio's (linear; angular) order, all expressed in joint (body) frames.
Quaternions are Pinocchio's (x, y, z, w).  All functions are SX; build them once and reuse them.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pinocchio as pin

__all__ = [
    "SymbolicVehicle",
    "rnea_expr",
    "rnea_function",
    "crba_expr",
    "crba_function",
    "integrate_expr",
    "difference_expr",
    "hydro_expr",
    "hydro_scale_terms",
    "hull_com_shift_expr",
    "quat_matrix_expr",
]

# Below these squared angles the exp / log coefficients switch to Taylor series.  The
# truncation error there is < 1e-20; the closed forms lose about eps / theta^2 < 1e-11.
_EXP_SERIES_THETA2 = 1e-4
_LOG_SERIES_SIN2 = 1e-4

_REVOLUTE_AXES = {"JointModelRX": (1.0, 0.0, 0.0), "JointModelRY": (0.0, 1.0, 0.0), "JointModelRZ": (0.0, 0.0, 1.0)}
_UNBOUNDED_AXES = {"JointModelRUBX": (1.0, 0.0, 0.0), "JointModelRUBY": (0.0, 1.0, 0.0),
                   "JointModelRUBZ": (0.0, 0.0, 1.0)}
_PRISMATIC_AXES = {"JointModelPX": (1.0, 0.0, 0.0), "JointModelPY": (0.0, 1.0, 0.0), "JointModelPZ": (0.0, 0.0, 1.0)}
_SUPPORTED = ("JointModelFreeFlyer, JointModelRX/RY/RZ, JointModelRevoluteUnaligned, JointModelRUBX/RUBY/RUBZ, "
              "JointModelPX/PY/PZ, JointModelPrismaticUnaligned, JointModelPlanar, JointModelSpherical, "
              "JointModelTranslation")


# ---------------------------------------------------------------------------- small algebra
def _cross(a, b):
    """Cross product of two 3x1 SX/DM columns (explicit, so SX simplifies zeros; columns only)."""
    return ca.vertcat(a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _skew(w):
    """(3, 3) skew matrix of a 3x1 SX column."""
    z = ca.SX(0)
    return ca.vertcat(ca.horzcat(z, -w[2], w[1]), ca.horzcat(w[2], z, -w[0]), ca.horzcat(-w[1], w[0], z))


def quat_matrix_expr(quat):
    """Rotation matrix (3x3 SX) of a quaternion (x, y, z, w), Eigen's ``toRotationMatrix``
    formula (the one Pinocchio uses; not normalized, exact for unit quaternions)."""
    x, y, z, w = quat[0], quat[1], quat[2], quat[3]
    tx, ty, tz = 2 * x, 2 * y, 2 * z
    twx, twy, twz = tx * w, ty * w, tz * w
    txx, txy, txz = tx * x, ty * x, tz * x
    tyy, tyz, tzz = ty * y, tz * y, tz * z
    return ca.vertcat(
        ca.horzcat(1 - (tyy + tzz), txy - twz, txz + twy),
        ca.horzcat(txy + twz, 1 - (txx + tzz), tyz - twx),
        ca.horzcat(txz - twy, tyz + twx, 1 - (txx + tyy)),
    )


def _axis_rotation(axis, c, s):
    """Rotation by angle (cos c, sin s) about a constant unit axis (Rodrigues), 3x3 SX."""
    ax = np.asarray(axis, dtype=float)
    out = ca.SX(3, 3)
    skew_a = np.array([[0.0, -ax[2], ax[1]], [ax[2], 0.0, -ax[0]], [-ax[1], ax[0], 0.0]])
    outer = np.outer(ax, ax)
    for i in range(3):
        for j in range(3):
            term = ca.SX(0)
            if i == j:
                term = term + c
            if skew_a[i, j] != 0.0:
                term = term + float(skew_a[i, j]) * s
            if outer[i, j] != 0.0:
                term = term + float(outer[i, j]) * (1 - c)
            out[i, j] = term
    return out


def _quat_mul(q1, q2):
    """Hamilton product of (x, y, z, w) quaternions as 4x1 SX."""
    x1, y1, z1, w1 = q1[0], q1[1], q1[2], q1[3]
    x2, y2, z2, w2 = q2[0], q2[1], q2[2], q2[3]
    return ca.vertcat(w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                      w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                      w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
                      w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2)


class _Xform:
    """A rigid transform ``aMb = (R, p)`` with SX (or numeric) entries; acts like pinocchio.SE3."""

    __slots__ = ("rot", "trans")

    def __init__(self, rot, trans):
        self.rot = rot
        self.trans = trans

    @classmethod
    def from_se3(cls, m: pin.SE3) -> "_Xform":
        return cls(ca.SX(ca.DM(m.rotation)), ca.SX(ca.DM(m.translation)))

    def compose(self, other: "_Xform") -> "_Xform":
        return _Xform(ca.mtimes(self.rot, other.rot), self.trans + ca.mtimes(self.rot, other.trans))

    def act_inv_motion(self, lin, ang):
        """``bX_a m`` for a motion (lin, ang) in frame a: (R^T (v - p x w), R^T w)."""
        rt = self.rot.T
        return ca.mtimes(rt, lin - _cross(self.trans, ang)), ca.mtimes(rt, ang)

    def act_force(self, lin, ang):
        """``aX*_b f`` for a force (lin, ang) in frame b: (R f, R n + p x R f)."""
        f = ca.mtimes(self.rot, lin)
        if f.shape[1] == 1:
            return f, ca.mtimes(self.rot, ang) + _cross(self.trans, f)
        # a force set (several columns, CRBA): _cross indexes entries, so use the matrix
        return f, ca.mtimes(self.rot, ang) + ca.mtimes(_skew(self.trans), f)

    def force_matrix(self):
        """6x6 ``aX*_b`` (linear; angular order)."""
        zero = ca.SX(3, 3)
        return ca.vertcat(ca.horzcat(self.rot, zero), ca.horzcat(ca.mtimes(_skew(self.trans), self.rot), self.rot))


def _motion_cross(v_lin, v_ang, m_lin, m_ang):
    """Spatial motion cross product ``v x m`` (Featherstone's crm)."""
    return _cross(v_ang, m_lin) + _cross(v_lin, m_ang), _cross(v_ang, m_ang)


def _force_cross(v_lin, v_ang, f_lin, f_ang):
    """Spatial force cross product ``v x* f`` (Featherstone's crf)."""
    return _cross(v_ang, f_lin), _cross(v_ang, f_ang) + _cross(v_lin, f_lin)


class _Inertia:
    """Spatial inertia (mass, lever c, rotational inertia at the CoM) with numeric parameters."""

    def __init__(self, inertia: pin.Inertia):
        self.mass = float(inertia.mass)
        self.lever = ca.DM(inertia.lever)
        self.rot_inertia = ca.DM(inertia.inertia)

    def mul(self, lin, ang):
        """``I m`` for a motion (lin, ang): f = m (v - c x w), n = I_c w + c x f (Pinocchio's)."""
        f = self.mass * (lin - _cross(self.lever, ang))
        return f, ca.mtimes(self.rot_inertia, ang) + _cross(self.lever, f)

    def matrix(self):
        """6x6 matrix about the body origin (linear; angular)."""
        m, c = self.mass, np.asarray(self.lever).ravel()
        sc = np.array([[0.0, -c[2], c[1]], [c[2], 0.0, -c[0]], [-c[1], c[0], 0.0]])
        out = np.zeros((6, 6))
        out[:3, :3] = m * np.eye(3)
        out[:3, 3:] = -m * sc
        out[3:, :3] = m * sc
        out[3:, 3:] = np.asarray(self.rot_inertia) - m * sc @ sc
        return ca.SX(ca.DM(out))


# ---------------------------------------------------------------------------- joint models
def _joint_info(jmodel):
    """(kind, constant data) of a Pinocchio joint model; NotImplementedError for others."""
    name = jmodel.shortname()
    if name == "JointModelFreeFlyer":
        return "freeflyer", None
    if name in _REVOLUTE_AXES:
        return "revolute", np.array(_REVOLUTE_AXES[name])
    if name == "JointModelRevoluteUnaligned":
        return "revolute", np.asarray(jmodel.extract().axis, dtype=float).copy()
    if name in _UNBOUNDED_AXES:
        return "unbounded", np.array(_UNBOUNDED_AXES[name])
    if name in _PRISMATIC_AXES:
        return "prismatic", np.array(_PRISMATIC_AXES[name])
    if name == "JointModelPrismaticUnaligned":
        return "prismatic", np.asarray(jmodel.extract().axis, dtype=float).copy()
    if name == "JointModelPlanar":
        return "planar", None
    if name == "JointModelSpherical":
        return "spherical", None
    if name == "JointModelTranslation":
        return "translation", None
    raise NotImplementedError(f"symbolic dynamics: joint type {name} is not supported (supported: {_SUPPORTED})")


def _motion_subspace(kind, axis):
    """Constant motion subspace S (6 x nv) in the joint's child frame (numpy)."""
    if kind == "freeflyer":
        return np.eye(6)
    if kind in ("revolute", "unbounded"):
        return np.concatenate([np.zeros(3), axis])[:, None]
    if kind == "prismatic":
        return np.concatenate([axis, np.zeros(3)])[:, None]
    if kind == "planar":
        s = np.zeros((6, 3))
        s[0, 0] = s[1, 1] = s[5, 2] = 1.0
        return s
    if kind == "spherical":
        return np.vstack([np.zeros((3, 3)), np.eye(3)])
    if kind == "translation":
        return np.vstack([np.eye(3), np.zeros((3, 3))])
    raise AssertionError(kind)


def _joint_transform(kind, axis, qj) -> _Xform:
    """Joint placement M_J(q_j) (parent-side joint frame -> child frame) as in Pinocchio's calc."""
    if kind == "freeflyer":
        return _Xform(quat_matrix_expr(qj[3:7]), qj[0:3])
    if kind == "revolute":
        return _Xform(_axis_rotation(axis, ca.cos(qj[0]), ca.sin(qj[0])), ca.SX(3, 1))
    if kind == "unbounded":
        return _Xform(_axis_rotation(axis, qj[0], qj[1]), ca.SX(3, 1))
    if kind == "prismatic":
        return _Xform(ca.SX(ca.DM.eye(3)), ca.SX(ca.DM(axis)) * qj[0])
    if kind == "planar":
        c, s = qj[2], qj[3]
        rot = ca.vertcat(ca.horzcat(c, -s, 0), ca.horzcat(s, c, 0), ca.horzcat(0, 0, 1))
        return _Xform(rot, ca.vertcat(qj[0], qj[1], 0))
    if kind == "spherical":
        return _Xform(quat_matrix_expr(qj[0:4]), ca.SX(3, 1))
    if kind == "translation":
        return _Xform(ca.SX(ca.DM.eye(3)), qj[0:3])
    raise AssertionError(kind)


class _Tree:
    """Constant per-joint data extracted once from a pinocchio.Model."""

    def __init__(self, model: pin.Model):
        self.model = model
        self.joints = []  # one dict per joint 1..njoints-1: ids, kind, axis, index ranges, S, placement, inertia
        for i in range(1, model.njoints):
            jmodel = model.joints[i]
            kind, axis = _joint_info(jmodel)
            s_mat = _motion_subspace(kind, axis)
            self.joints.append(dict(
                i=i, parent=int(model.parents[i]), kind=kind, axis=axis,
                iq=int(jmodel.idx_q), nq=int(jmodel.nq), iv=int(jmodel.idx_v), nv=int(jmodel.nv),
                S=ca.sparsify(ca.DM(s_mat)), S_np=s_mat,
                placement=_Xform.from_se3(model.jointPlacements[i]),
                inertia=_Inertia(model.inertias[i]),
            ))
        self.gravity = np.asarray(model.gravity.linear, dtype=float).copy()
        self.gravity_ang = np.asarray(model.gravity.angular, dtype=float).copy()

    def placements(self, q):
        """liMi(q) for every joint (list aligned with self.joints)."""
        return [jt["placement"].compose(_joint_transform(jt["kind"], jt["axis"], q[jt["iq"]:jt["iq"] + jt["nq"]]))
                for jt in self.joints]


def _as_sx(x, n: int, name: str):
    x = ca.SX(x) if not isinstance(x, ca.SX) else x
    if x.shape != (n, 1):
        if x.shape == (1, n):
            x = x.T
        else:
            raise ValueError(f"{name} must be a column of {n} entries, got shape {x.shape}")
    return x


def _fext_entry(fext, i):
    if fext is None:
        return None
    f = fext[i]
    if f is None:
        return None
    if isinstance(f, pin.Force):
        f = np.concatenate([f.linear, f.angular])
    f = ca.SX(f) if not isinstance(f, ca.SX) else f
    if f.numel() != 6:
        raise ValueError(f"fext[{i}] must have 6 entries (linear; angular), got {f.shape}")
    return ca.reshape(f, 6, 1)


# ---------------------------------------------------------------------------- algorithms
def rnea_expr(model: pin.Model, q, v, a, fext=None):
    """Joint torques ``tau`` (nv x 1 SX) of the recursive Newton-Euler algorithm.

    Mirrors ``pinocchio.rnea(model, data, q, v, a[, fext])``: gravity ``model.gravity`` is
    included; ``fext`` is an optional sequence of length ``model.njoints`` whose entries are
    ``None``, a ``pinocchio.Force`` or a 6-vector (linear; angular) [N, N m] expressed in the
    LOCAL frame of joint ``i`` (entry 0, the universe, is ignored).

    Parameters
    ----------
    model : pinocchio.Model with supported joint types (see module docstring).
    q, v, a : SX/DM/numpy columns (nq,), (nv,), (nv,).

    Raises
    ------
    NotImplementedError naming the joint type for unsupported joints; ValueError for bad shapes.
    """
    tree = model if isinstance(model, _Tree) else _Tree(model)
    m = tree.model
    q = _as_sx(q, m.nq, "q")
    v = _as_sx(v, m.nv, "v")
    a = _as_sx(a, m.nv, "a")
    if fext is not None and len(fext) != m.njoints:
        raise ValueError(f"fext must have model.njoints = {m.njoints} entries, got {len(fext)}")
    limi = tree.placements(q)
    n = len(tree.joints)
    vel = [None] * (n + 1)  # index by joint id; 0 = universe
    acc = [None] * (n + 1)
    vel[0] = (ca.SX(3, 1), ca.SX(3, 1))
    acc[0] = (ca.SX(ca.DM(-tree.gravity)), ca.SX(ca.DM(-tree.gravity_ang)))
    forces = [None] * (n + 1)
    for k, jt in enumerate(tree.joints):
        i, par = jt["i"], jt["parent"]
        xf = limi[k]
        vj = ca.mtimes(jt["S"], v[jt["iv"]:jt["iv"] + jt["nv"]])
        vj_lin, vj_ang = vj[0:3], vj[3:6]
        pv_lin, pv_ang = xf.act_inv_motion(*vel[par])
        v_lin, v_ang = pv_lin + vj_lin, pv_ang + vj_ang
        vel[i] = (v_lin, v_ang)
        sa = ca.mtimes(jt["S"], a[jt["iv"]:jt["iv"] + jt["nv"]])
        pa_lin, pa_ang = xf.act_inv_motion(*acc[par])
        cx_lin, cx_ang = _motion_cross(v_lin, v_ang, vj_lin, vj_ang)  # c_J = 0 for all supported joints
        a_lin, a_ang = pa_lin + sa[0:3] + cx_lin, pa_ang + sa[3:6] + cx_ang
        acc[i] = (a_lin, a_ang)
        ia_lin, ia_ang = jt["inertia"].mul(a_lin, a_ang)
        iv_lin, iv_ang = jt["inertia"].mul(v_lin, v_ang)
        vx_lin, vx_ang = _force_cross(v_lin, v_ang, iv_lin, iv_ang)
        f_lin, f_ang = ia_lin + vx_lin, ia_ang + vx_ang
        fe = _fext_entry(fext, i)
        if fe is not None:
            f_lin, f_ang = f_lin - fe[0:3], f_ang - fe[3:6]
        forces[i] = [f_lin, f_ang]
    tau = [None] * m.nv
    for k in range(n - 1, -1, -1):
        jt = tree.joints[k]
        i, par = jt["i"], jt["parent"]
        f_lin, f_ang = forces[i]
        t = ca.mtimes(jt["S"].T, ca.vertcat(f_lin, f_ang))
        for r in range(jt["nv"]):
            tau[jt["iv"] + r] = t[r]
        if par > 0:
            pf_lin, pf_ang = limi[k].act_force(f_lin, f_ang)
            forces[par][0] = forces[par][0] + pf_lin
            forces[par][1] = forces[par][1] + pf_ang
    return ca.vertcat(*tau)


def crba_expr(model: pin.Model, q):
    """Joint-space mass matrix ``M(q)`` (nv x nv SX, symmetric) by the composite-rigid-body
    algorithm, as ``pinocchio.crba`` (whole matrix, not only the upper triangle)."""
    tree = model if isinstance(model, _Tree) else _Tree(model)
    m = tree.model
    q = _as_sx(q, m.nq, "q")
    limi = tree.placements(q)
    n = len(tree.joints)
    ycrb = {jt["i"]: jt["inertia"].matrix() for jt in tree.joints}
    kofi = {jt["i"]: k for k, jt in enumerate(tree.joints)}
    mass = ca.SX(m.nv, m.nv)
    for k in range(n - 1, -1, -1):
        jt = tree.joints[k]
        i = jt["i"]
        iv, nv = jt["iv"], jt["nv"]
        force_set = ca.mtimes(ycrb[i], ca.SX(jt["S"]))  # 6 x nv_i, in frame i
        block = ca.mtimes(jt["S"].T, force_set)
        # exactly symmetric: mirror the upper triangle (rounding differs between the two)
        mass[iv:iv + nv, iv:iv + nv] = ca.triu(block) + ca.triu(block, False).T
        j = i
        while tree.joints[kofi[j]]["parent"] > 0:
            force_set = limi[kofi[j]].act_force(force_set[0:3, :], force_set[3:6, :])
            force_set = ca.vertcat(*force_set)
            j = tree.joints[kofi[j]]["parent"]
            jj = tree.joints[kofi[j]]
            block = ca.mtimes(jj["S"].T, force_set)
            mass[jj["iv"]:jj["iv"] + jj["nv"], iv:iv + nv] = block
            mass[iv:iv + nv, jj["iv"]:jj["iv"] + jj["nv"]] = block.T
        par = jt["parent"]
        if par > 0:
            xs = limi[k].force_matrix()
            ycrb[par] = ycrb[par] + ca.mtimes(ca.mtimes(xs, ycrb[i]), xs.T)
    return mass


def rnea_function(model: pin.Model) -> ca.Function:
    """``casadi.Function('rnea', [q, v, a], [tau])`` mirroring ``pinocchio.rnea`` (no fext)."""
    q = ca.SX.sym("q", model.nq)
    v = ca.SX.sym("v", model.nv)
    a = ca.SX.sym("a", model.nv)
    return ca.Function("rnea", [q, v, a], [rnea_expr(model, q, v, a)], ["q", "v", "a"], ["tau"])


def crba_function(model: pin.Model) -> ca.Function:
    """``casadi.Function('crba', [q], [M])`` mirroring ``pinocchio.crba`` (full symmetric M)."""
    q = ca.SX.sym("q", model.nq)
    return ca.Function("crba", [q], [crba_expr(model, q)], ["q"], ["M"])


# ---------------------------------------------------------------------------- Lie groups
def _series(x2, coeffs):
    """sum_k coeffs[k] x2^k (Horner)."""
    out = ca.SX(coeffs[-1])
    for c in reversed(coeffs[:-1]):
        out = c + x2 * out
    return out


def _quat_exp(w):
    """Unit quaternion (x, y, z, w) of ``Exp(w)``, w a 3x1 rotation vector; Taylor-safe at 0."""
    th2 = ca.dot(w, w)
    small = th2 < _EXP_SERIES_THETA2
    th = ca.sqrt(ca.if_else(small, 1.0, th2))  # never sqrt(0): keeps derivatives finite
    # sin(th/2)/th and cos(th/2)
    k_exact, c_exact = ca.sin(th / 2) / th, ca.cos(th / 2)
    k_series = _series(th2, [1 / 2, -1 / 48, 1 / 3840, -1 / 645120])
    c_series = _series(th2, [1.0, -1 / 8, 1 / 384, -1 / 46080])
    k = ca.if_else(small, k_series, k_exact)
    c = ca.if_else(small, c_series, c_exact)
    return ca.vertcat(k * w, c), th2, th, small


def _se3_exp_translation(lin, w, th2, th, small):
    """``V(w) lin`` of the SE(3) exponential (Barfoot & Furgale eq. 102), Taylor-safe."""
    # A = (1 - cos th) / th^2, B = (th - sin th) / th^3
    th2_safe = ca.if_else(small, 1.0, th2)
    a_exact = (1 - ca.cos(th)) / th2_safe
    b_exact = (th - ca.sin(th)) / (th2_safe * th)
    a_series = _series(th2, [1 / 2, -1 / 24, 1 / 720, -1 / 40320])
    b_series = _series(th2, [1 / 6, -1 / 120, 1 / 5040, -1 / 362880])
    a = ca.if_else(small, a_series, a_exact)
    b = ca.if_else(small, b_series, b_exact)
    wxv = _cross(w, lin)
    return lin + a * wxv + b * _cross(w, wxv)


def _integrate_rotation(quat, w):
    """Pinocchio's quaternion update: ``quat * Exp(w)``, sign chosen so that it stays on the
    hemisphere of ``quat`` (as pinocchio's integrate), then first-order normalized."""
    dq, th2, th, small = _quat_exp(w)
    out = _quat_mul(quat, dq)
    sign = ca.if_else(ca.dot(out, quat) < 0, -1.0, 1.0)
    out = sign * out
    return out * (3 - ca.dot(out, out)) / 2, (th2, th, small)


def integrate_expr(model: pin.Model, q, dq):
    """``pinocchio.integrate(model, q, dq)`` (nq x 1 SX).

    Free flyer: ``M -> M Exp6(dq[:6])`` with ``dq = (v, w)`` in the body frame; the quaternion
    is ``quat * Exp(w)`` on the hemisphere of ``quat``, first-order normalized as in Pinocchio.
    Spherical: the same on the quaternion.  Bounded 1-dof and translation joints: ``q + dq``.
    Unbounded revolute: rotation of (cos, sin).  Planar joints raise NotImplementedError.
    """
    tree = model if isinstance(model, _Tree) else _Tree(model)
    m = tree.model
    q = _as_sx(q, m.nq, "q")
    dq = _as_sx(dq, m.nv, "dq")
    out = [None] * m.nq
    for jt in tree.joints:
        iq, iv, kind = jt["iq"], jt["iv"], jt["kind"]
        qj, vj = q[iq:iq + jt["nq"]], dq[iv:iv + jt["nv"]]
        if kind == "freeflyer":
            quat = qj[3:7]
            new_quat, (th2, th, small) = _integrate_rotation(quat, vj[3:6])
            trans = qj[0:3] + ca.mtimes(quat_matrix_expr(quat), _se3_exp_translation(vj[0:3], vj[3:6], th2, th,
                                                                                      small))
            res = ca.vertcat(trans, new_quat)
        elif kind == "spherical":
            res, _ = _integrate_rotation(qj, vj)
        elif kind in ("revolute", "prismatic", "translation"):
            res = qj + vj
        elif kind == "unbounded":
            c, s = ca.cos(vj[0]), ca.sin(vj[0])
            res = ca.vertcat(c * qj[0] - s * qj[1], s * qj[0] + c * qj[1])
            res = res * (3 - ca.dot(res, res)) / 2
        else:
            raise NotImplementedError(f"symbolic integrate: joint kind {kind!r} is not supported")
        for r in range(jt["nq"]):
            out[iq + r] = res[r]
    return ca.vertcat(*out)


def _quat_log(quat):
    """Rotation vector (3x1) and its angle data of a unit quaternion, taking the short way."""
    sign = ca.if_else(quat[3] < 0, -1.0, 1.0)
    vec, w = sign * quat[0:3], sign * quat[3]
    n2 = ca.dot(vec, vec)
    small = n2 < _LOG_SERIES_SIN2
    n = ca.sqrt(ca.if_else(small, 1.0, n2))
    th_exact = 2 * ca.atan2(n, w)
    # theta / sin(theta/2) = (2 / w) atan(t) / t with t = n / w
    t2 = n2 / (w * w)
    k_series = (2 / w) * _series(t2, [1.0, -1 / 3, 1 / 5, -1 / 7, 1 / 9])
    k = ca.if_else(small, k_series, th_exact / n)
    omega = k * vec
    return omega, k, w, small


def _se3_log_translation(p, omega, k, w, small):
    """``V(omega)^-1 p`` with ``V^-1 = I - S/2 + C S^2``, ``C = (1 - (th/2) cot(th/2)) / th^2``."""
    th2 = ca.dot(omega, omega)
    # (th/2) cot(th/2) = k w / 2 for a unit quaternion (k = th / sin(th/2), w = cos(th/2))
    c_exact = (1 - k * w / 2) / ca.if_else(small, 1.0, th2)
    c_series = _series(th2, [1 / 12, 1 / 720, 1 / 30240, 1 / 1209600])
    c = ca.if_else(small, c_series, c_exact)
    wxp = _cross(omega, p)
    return p - wxp / 2 + c * _cross(omega, wxp)


def difference_expr(model: pin.Model, q0, q1):
    """``pinocchio.difference(model, q0, q1)`` (nv x 1 SX), the inverse of :func:`integrate_expr`.

    Free flyer: ``log6(M0^-1 M1)`` computed from the relative quaternion ``conj(q0) q1``
    (rotation angle below pi; unit quaternions assumed).  Bounded 1-dof / translation joints:
    ``q1 - q0``; unbounded revolute: the angle of ``conj(z0) z1``.
    """
    tree = model if isinstance(model, _Tree) else _Tree(model)
    m = tree.model
    q0 = _as_sx(q0, m.nq, "q0")
    q1 = _as_sx(q1, m.nq, "q1")
    out = [None] * m.nv
    for jt in tree.joints:
        iq, iv, kind = jt["iq"], jt["iv"], jt["kind"]
        a, b = q0[iq:iq + jt["nq"]], q1[iq:iq + jt["nq"]]
        if kind == "freeflyer":
            qa, qb = a[3:7], b[3:7]
            rel = _quat_mul(ca.vertcat(-qa[0], -qa[1], -qa[2], qa[3]), qb)
            omega, k, w, small = _quat_log(rel)
            p_rel = ca.mtimes(quat_matrix_expr(qa).T, b[0:3] - a[0:3])
            res = ca.vertcat(_se3_log_translation(p_rel, omega, k, w, small), omega)
        elif kind == "spherical":
            rel = _quat_mul(ca.vertcat(-a[0], -a[1], -a[2], a[3]), b)
            res = _quat_log(rel)[0]
        elif kind in ("revolute", "prismatic", "translation"):
            res = b - a
        elif kind == "unbounded":
            res = ca.atan2(a[0] * b[1] - a[1] * b[0], a[0] * b[0] + a[1] * b[1])
        else:
            raise NotImplementedError(f"symbolic difference: joint kind {kind!r} is not supported")
        for r in range(jt["nv"]):
            out[iv + r] = res[r]
    return ca.vertcat(*out)


# ---------------------------------------------------------------------------- hydrodynamics
def hydro_expr(params, quat, nu, current):
    """The hull term ``h`` (6x1 SX) of :func:`deepleng_ctrl.model.hydro.hydro_force`, term by term.

    Parameters
    ----------
    params : HydroParams (numeric; ``abs_eps == 0`` uses ``casadi.fabs``, else
        ``sqrt(x^2 + eps^2)``).
    quat : (4,) quaternion (x, y, z, w) of R_WB (unit).
    nu : (6,) hull body velocity (v_B, w_B) [m/s, rad/s].
    current : (3,) world-frame water velocity [m/s] (zeros for still water).

    Returns
    -------
    6x1 SX generalized force on the left-hand side of the equations of motion, body axes,
    about the hull origin: ``C_A(nu_r) nu_r + D(nu_r) nu_r - M_A nu_c_dot - (f_B, r_B x f_B)``.
    """
    quat = _as_sx(quat, 4, "quat")
    nu = _as_sx(nu, 6, "nu")
    current = _as_sx(current, 3, "current")
    rot_t = quat_matrix_expr(quat).T
    v_cb = ca.mtimes(rot_t, current)  # current in body axes
    w = nu[3:6]
    nu_r = ca.vertcat(nu[0:3] - v_cb, w)
    ma = ca.DM(params.added_mass)
    p = ca.mtimes(ma, nu_r)
    p1, p2 = p[0:3], p[3:6]
    v_r = nu_r[0:3]
    # Fossen eq. 6.43 (m2c) applied to nu_r, Munk terms kept
    coriolis = ca.vertcat(_cross(w, p1), _cross(v_r, p1) + _cross(w, p2))
    eps = float(params.abs_eps)
    absval = ca.fabs(nu_r) if eps == 0.0 else ca.sqrt(nu_r * nu_r + eps * eps)
    damping = ca.mtimes(ca.DM(params.linear_damping), nu_r) + ca.DM(params.quadratic_damping) * absval * nu_r
    # nu_c_dot = (-w x v_cb, 0) for a constant world current seen from the rotating body
    nu_c_dot_lin = _cross(v_cb, w)
    added = ca.mtimes(ma[:, 0:3], nu_c_dot_lin)
    f_b = params.buoyancy * ca.mtimes(rot_t, ca.DM([0.0, 0.0, 1.0]))
    r_b = ca.DM(params.center_of_buoyancy)
    buoy = ca.vertcat(f_b, _cross(r_b, f_b))
    return coriolis + damping - added - buoy


def hydro_scale_terms(params, quat, nu, current):
    """The hull term of :func:`hydro_expr` split by the factors of ``Vehicle.modified``:
    ``(h_AM, h_D, h_B)``, each 6x1 SX, with ``h = h_AM + h_D + h_B``.

    Every part is linear in its coefficients (Fossen 2021 eq. 6.43: ``C_A`` is linear in
    ``M_A``; eqs. 6.59-6.62: damping in ``D``; eq. 4.5: buoyancy in the volume), so a plant
    with ``added_mass_scale s_AM``, ``damping_scale s_D`` and ``buoyancy_scale s_B`` has the
    hull term ``s_AM h_AM + s_D h_D + s_B h_B`` and the added mass ``s_AM M_A``:

    * ``h_AM = C_A(nu_r) nu_r - M_A nu_c_dot`` (the terms with ``M_A``),
    * ``h_D = D(nu_r) nu_r`` (linear and quadratic damping),
    * ``h_B = -(f_B; r_B x f_B)`` (buoyancy).
    """
    zero6 = np.zeros((6, 6))
    h_b = hydro_expr(params.replace(added_mass=zero6, linear_damping=zero6, quadratic_damping=np.zeros(6)),
                     quat, nu, current)
    h_no_am = hydro_expr(params.replace(added_mass=zero6), quat, nu, current)
    return hydro_expr(params, quat, nu, current) - h_no_am, h_no_am - h_b, h_b


def hull_com_shift_expr(model: pin.Model, quat, nu, a_hull, d):
    """The change (6x1 SX, linear; angular, hull axes) of the hull body's RNEA force
    ``F = I a_h + v_h x* (I v_h)`` when its CG moves by ``d`` [m] along the hull x axis
    (``Vehicle.modified(com_shift=(d, 0, 0))``, rotational inertia about the CG kept):
    ``F(c_0 + d e_x) - F(c_0)``, exact (quadratic in ``d``).  The hull is the free-flyer root,
    so this is the change of the residual's first six rows; ``a_h = (a_hull[:3] + R^T g_up,
    a_hull[3:])`` with gravity as an acceleration of the base (as in :func:`rnea_expr`)."""
    hull = model.inertias[1]
    mass, c0, inertia_c = float(hull.mass), ca.DM(hull.lever), ca.DM(hull.inertia)
    rot = quat_matrix_expr(quat)
    g_up = ca.DM(-np.asarray(model.gravity.linear, dtype=float))
    acc_lin, acc_ang = a_hull[0:3] + ca.mtimes(rot.T, g_up), a_hull[3:6]
    v_lin, v_ang = nu[0:3], nu[3:6]

    def body_force(lever):
        def mul(lin, ang):
            f = mass * (lin - _cross(lever, ang))
            return f, ca.mtimes(inertia_c, ang) + _cross(lever, f)
        ia_f, ia_n = mul(acc_lin, acc_ang)
        iv_f, iv_n = mul(v_lin, v_ang)
        vx_f, vx_n = _force_cross(v_lin, v_ang, iv_f, iv_n)
        return ca.vertcat(ia_f + vx_f, ia_n + vx_n)

    return body_force(c0 + ca.vertcat(d, 0, 0)) - body_force(c0)


# ---------------------------------------------------------------------------- the vehicle
class SymbolicVehicle:
    """The vehicle's dynamics as ``casadi.Function`` objects (SX), built once here.

    Every Function takes and returns dense column vectors (numpy arrays, DM, SX or MX):

    ``inverse_dynamics(q(9), v(8), a(8), u(3), current(3)) -> r(8)``
        ``r = (M_RB + M_A) a + C_RB v + g_w + h - tau(q, u)``; zero at the true acceleration.
    ``inverse_dynamics_scaled(q, v, a, u, current, s(3)) -> r(8)``
        the same for the plant ``Vehicle.modified(added_mass_scale=s[0], damping_scale=s[1],
        buoyancy_scale=s[2])``: ``r + (s_AM - 1) (M_A a + h_AM) + (s_D - 1) h_D + (s_B - 1) h_B``
        on the hull rows (:func:`hydro_scale_terms`); equal to ``inverse_dynamics`` at ``s = 1``.
    ``mass_matrix(q) -> M(8x8)`` = ``M_RB(q) + M_A`` (CRBA).
    ``bias(q, v, u, current) -> b(8)`` = ``r`` at ``a = 0``.
    ``acceleration(q, v, u, current) -> a(8)`` = ``solve(M, -b)`` (symbolic solve).
    ``dynamics(x(17), u, current) -> xdot(16)`` = ``[v; a]`` like ``Vehicle.dynamics``.
    ``integrate(x(17), dx(16)) -> x(17)`` and ``difference(x0, x1) -> dx(16)``: the chart
    of ``Vehicle.integrate`` / ``Vehicle.difference`` (SE(3) exp / log on the free flyer).
    ``linearize(x, u, current) -> (A(16x16), B(16x3))``: Jacobians of
    ``dynamics(integrate(x, dx), u)`` at ``dx = 0`` and w.r.t. ``u`` (as ``Vehicle.linearize``).

    Thrust ``f = u[0]`` acts along the thruster frame's +x through its origin, as an external
    force on the thruster's joint (LOCAL frame); ``u[1], u[2]`` are the torques on the
    ``thruster_yaw`` / ``thruster_pitch`` joints.  ``current`` is the world-frame water
    velocity [m/s]; pass zeros for still water (identical to ``current=None`` numerically).

    Parameters
    ----------
    vehicle : deepleng_ctrl.model.vehicle.Vehicle (its model and parameters are copied into the
        expressions; later changes to the vehicle are not seen).
    """

    def __init__(self, vehicle):
        self.vehicle = vehicle
        model = vehicle.model
        self.nq, self.nv, self.nx, self.ndx, self.nu = vehicle.nq, vehicle.nv, vehicle.nx, vehicle.ndx, vehicle.nu
        tree = _Tree(model)
        nq, nv = self.nq, self.nv
        q = ca.SX.sym("q", nq)
        v = ca.SX.sym("v", nv)
        a = ca.SX.sym("a", nv)
        u = ca.SX.sym("u", 3)
        cur = ca.SX.sym("current", 3)

        frame = model.frames[vehicle.thruster_frame_id]
        unit = frame.placement.act(pin.Force(np.array([1.0, 0.0, 0.0]), np.zeros(3)))
        fext = [None] * model.njoints
        fext[frame.parentJoint] = ca.DM(np.concatenate([unit.linear, unit.angular])) * u[0]
        rows = [int(model.idx_vs[model.getJointId(n)]) for n in ("thruster_yaw", "thruster_pitch")]

        def residual(q, v, a, u, cur):
            r = rnea_expr(tree, q, v, a, fext)
            h = hydro_expr(vehicle.hydro, q[3:7], v[0:6], cur) + ca.mtimes(ca.DM(vehicle.hydro.added_mass), a[0:6])
            extra = ca.vertcat(h, ca.SX(nv - 6, 1))
            extra[rows[0]] -= u[1]
            extra[rows[1]] -= u[2]
            return r + extra

        # fext closes over the symbol u; substitute per call through a Function
        r_expr = residual(q, v, a, u, cur)
        self.inverse_dynamics = ca.Function("id", [q, v, a, u, cur], [r_expr], ["q", "v", "a", "u", "current"],
                                            ["r"])
        scales = ca.SX.sym("s", 3)
        h_am, h_d, h_b = hydro_scale_terms(vehicle.hydro, q[3:7], v[0:6], cur)
        extra6 = ((scales[0] - 1.0) * (h_am + ca.mtimes(ca.DM(vehicle.hydro.added_mass), a[0:6]))
                  + (scales[1] - 1.0) * h_d + (scales[2] - 1.0) * h_b)
        self.inverse_dynamics_scaled = ca.Function(
            "id_scaled", [q, v, a, u, cur, scales], [r_expr + ca.vertcat(extra6, ca.SX(nv - 6, 1))],
            ["q", "v", "a", "u", "current", "scales"], ["r"])
        m_expr = crba_expr(tree, q)
        m_expr[0:6, 0:6] = m_expr[0:6, 0:6] + ca.DM(vehicle.hydro.added_mass)
        self.mass_matrix = ca.Function("M", [q], [m_expr], ["q"], ["M"])
        b_expr = ca.substitute(r_expr, a, ca.SX.zeros(nv))
        self.bias = ca.Function("b", [q, v, u, cur], [b_expr], ["q", "v", "u", "current"], ["b"])
        acc_expr = ca.solve(m_expr, -b_expr)
        self.acceleration = ca.Function("a", [q, v, u, cur], [acc_expr], ["q", "v", "u", "current"], ["a"])

        x = ca.SX.sym("x", self.nx)
        dx = ca.SX.sym("dx", self.ndx)
        xq, xv = x[:nq], x[nq:]
        f_expr = ca.vertcat(xv, self.acceleration(xq, xv, u, cur))
        self.dynamics = ca.Function("f", [x, u, cur], [f_expr], ["x", "u", "current"], ["xdot"])
        x_new = ca.vertcat(integrate_expr(tree, xq, dx[:nv]), xv + dx[nv:])
        self.integrate = ca.Function("integrate", [x, dx], [x_new], ["x", "dx"], ["x_next"])
        x1 = ca.SX.sym("x1", self.nx)
        d_expr = ca.vertcat(difference_expr(tree, xq, x1[:nq]), x1[nq:] - xv)
        self.difference = ca.Function("difference", [x, x1], [d_expr], ["x0", "x1"], ["dx"])

        # Linearization by the implicit-function theorem on r(integrate(x, dx), a, u) = 0:
        # d a / d z = -M^-1 dr/dz at the solution acceleration (same as differentiating solve).
        xi = self.integrate(x, dx)
        r_pert = self.inverse_dynamics(xi[:nq], xi[nq:], a, u, cur)
        jac = ca.jacobian(r_pert, ca.vertcat(dx, u))
        jac = ca.substitute(jac, dx, ca.SX.zeros(self.ndx))
        jac = ca.substitute(jac, a, self.acceleration(xq, xv, u, cur))
        sol = ca.solve(self.mass_matrix(xq), jac)
        a_mat = ca.vertcat(ca.horzcat(ca.SX(nv, nv), ca.SX.eye(nv)), -sol[:, :self.ndx])
        b_mat = ca.vertcat(ca.SX(nv, 3), -sol[:, self.ndx:])
        self.linearize = ca.Function("lin", [x, u, cur], [a_mat, b_mat], ["x", "u", "current"], ["A", "B"])

    def __repr__(self) -> str:
        return f"SymbolicVehicle({self.vehicle!r})"

