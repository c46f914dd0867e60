"""The filter's prediction as compiled C: the parametric linearization, the second-order
Taylor mean step and the state transition of the covariance in one call.

What and why
------------
:meth:`NavigationFilter.predict <deepleng_ctrl.estimation.ekf.NavigationFilter.predict>` needs,
per prediction, the error dynamics' Jacobians of
:meth:`ParametricDynamics.linearize <deepleng_ctrl.model.parameters.ParametricDynamics.linearize>`
(``error=True, inputs=False``).  Numerically (Pinocchio's ABA derivatives plus the hull-force
derivatives assembled in Python) that is ~170 us; the same quantities from a CasADi SX
expression compiled to C cost ~10 us (``docs/estimation.md``, section 9).

Equations (the same as :mod:`deepleng_ctrl.model.parameters`, derived here by AD)
--------------------------------------------------------------------------------
With ``r(q, v, a, u, v_c, s)`` the residual of the equations of motion of the plant
``Vehicle.modified(added_mass_scale=s_a, damping_scale=s_d, buoyancy_scale=s_b)``
(:attr:`SymbolicVehicle.inverse_dynamics_scaled
<deepleng_ctrl.model.symbolic.SymbolicVehicle>`, linear in ``a``) and the filter's parameters
``theta = (l_a, l_d, b, d)`` mapped as ``s = (exp l_a, exp l_d, 1 + b)`` and a hull CG moved
by ``d`` along the hull x axis (:func:`~deepleng_ctrl.model.parameters.modified_kwargs`;
``r_d`` the change of the hull rows, :func:`~deepleng_ctrl.model.symbolic.hull_com_shift_expr`)::

    r = r_scaled(q, v, a, u, v_c, s) + [r_d(q, v, a, d); 0]
    M = dr/da,   a = -M^-1 r(q, v, 0, u, v_c, s, d)
    z = (dx (16), v_c (3), theta (4)),   x(dx) = integrate(x, dx)
    da/dz = -M^-1 dr(x(dx), a, ...)/dz at dz = 0        (implicit-function theorem)
    f = [v; a],   A = [[-ad(nu) (6x6 in the top-left) | I_8 block]; da/ddx],
    G_c = [0; da/dv_c],   G_p = [0; da/dtheta]

``A`` is that of the error dynamics along a solution (``A[:6, :6] = -ad(nu)``, as
``Vehicle.linearize_error``).  Prediction over ``h`` (:meth:`CompiledPrediction.step`)::

    x+ = integrate(x, h f + h^2/2 [a; A[8:] f]),  quaternion renormalized
    F  = [A  G_c  G_p] (16 x 23) stacked over zeros (7 x 23)
    Phi = I + F h + (F h)^2 / 2                                   (23 x 23)
    Q_d = (Phi diag(q_c) Phi' + diag(q_c)) h / 2
    P  <- Phi P Phi' + Q_d

over the first ``n`` error components of the filter (state, current, parameters, and the
gyro bias for ``n = 26``); only the first 23 have ``F != 0``, the rest (gyro bias, USBL
clones) have an identity block in ``Phi``.

Both Functions are built once per vehicle and process (cached on the vehicle object) and
compiled by :func:`deepleng_ctrl.model.compiled.compile_function` (a cached shared library;
about 1.5 s the first time on this machine); they are evaluated through
:class:`~deepleng_ctrl.model.compiled.BufferedFunction` (no DM conversions).
"""

from __future__ import annotations

import weakref

import casadi as ca

from ..model.compiled import BufferedFunction, compile_function
from ..model.symbolic import SymbolicVehicle, hull_com_shift_expr

__all__ = ["CompiledPrediction", "N_CORE", "N_THETA", "prediction_functions"]

N_THETA = 4  # the filter's parameters: PARAMETER_NAMES and the CG shift (model.parameters)
N_CORE = 16 + 3 + N_THETA  # state error, current, parameters: the components with F != 0
_FUNCTIONS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()  # vehicle -> {"sym", "lin", n}


def _skew(w):
    return ca.vertcat(ca.horzcat(0, -w[2], w[1]), ca.horzcat(w[2], 0, -w[0]), ca.horzcat(-w[1], w[0], 0))


def _linearization_exprs(sym: SymbolicVehicle, x, u, cur, theta):
    """``f (16), A (16x16, error form), G_c (16x3), G_p (16 x N_THETA)`` as SX (module docstring)."""
    nq, nv = sym.nq, sym.nv
    dx, a = ca.SX.sym("dx", sym.ndx), ca.SX.sym("a", nv)
    scales = ca.vertcat(ca.exp(theta[0]), ca.exp(theta[1]), 1.0 + theta[2])
    xi = sym.integrate(x, dx)
    r = sym.inverse_dynamics_scaled(xi[:nq], xi[nq:], a, u, cur, scales)
    shift = hull_com_shift_expr(sym.vehicle.model, xi[3:7], xi[nq:nq + 6], a[0:6], theta[3])
    r = r + ca.vertcat(shift, ca.SX(nv - 6, 1))
    zero = ca.SX.zeros(sym.ndx + nv)
    mass = ca.substitute(ca.jacobian(r, a), dx, ca.SX.zeros(sym.ndx))  # r is linear in a
    minv = ca.solve(mass, ca.SX.eye(nv))
    acc = -ca.mtimes(minv, ca.substitute(r, ca.vertcat(dx, a), zero))
    jac = ca.jacobian(r, ca.vertcat(dx, cur, theta))
    jac = ca.substitute(jac, ca.vertcat(dx, a), ca.vertcat(ca.SX.zeros(sym.ndx), acc))
    sol = -ca.mtimes(minv, jac)  # da/dz
    nu = x[nq:nq + 6]
    w_hat, v_hat = _skew(nu[3:6]), _skew(nu[0:3])
    top = ca.horzcat(ca.SX.zeros(nv, nv), ca.SX.eye(nv))
    top[0:3, 0:3] = -w_hat
    top[0:3, 3:6] = -v_hat
    top[3:6, 3:6] = -w_hat
    n = sym.ndx
    f = ca.vertcat(x[nq:], acc)
    a_mat = ca.vertcat(top, sol[:, :n])
    g_c = ca.vertcat(ca.SX.zeros(nv, 3), sol[:, n:n + 3])
    g_p = ca.vertcat(ca.SX.zeros(nv, N_THETA), sol[:, n + 3:n + 3 + N_THETA])
    return f, a_mat, g_c, g_p


def _linearization_function(sym: SymbolicVehicle) -> ca.Function:
    x, u, cur, theta = ca.SX.sym("x", sym.nx), ca.SX.sym("u", 3), ca.SX.sym("current", 3), ca.SX.sym("theta", N_THETA)
    outs = _linearization_exprs(sym, x, u, cur, theta)
    return ca.Function("ekf_linearize", [x, u, cur, theta], [ca.densify(e) for e in outs],
                       ["x", "u", "current", "theta"], ["f", "A", "G_c", "G_p"])


def _step_function(sym: SymbolicVehicle, n: int) -> ca.Function:
    """The prediction step over the first ``n >= N_CORE`` error components (module docstring);
    the input ``P_t`` is the covariance read transposed (a C-ordered array in CasADi's
    column-major buffer)."""
    x, u, cur, theta = ca.SX.sym("x", sym.nx), ca.SX.sym("u", 3), ca.SX.sym("current", 3), ca.SX.sym("theta", N_THETA)
    h, qc, p_t = ca.SX.sym("h"), ca.SX.sym("qc", n), ca.SX.sym("P_t", n, n)
    f, a_mat, g_c, g_p = _linearization_exprs(sym, x, u, cur, theta)
    fdot = ca.vertcat(f[sym.nv:], ca.mtimes(a_mat[sym.nv:, :], f))
    x_new = sym.integrate(x, h * f + (0.5 * h * h) * fdot)
    quat = x_new[3:7]
    x_new = ca.vertcat(x_new[:3], quat / ca.norm_2(quat), x_new[7:])
    fdt = ca.vertcat(ca.horzcat(a_mat, g_c, g_p, ca.SX(sym.ndx, n - N_CORE)), ca.SX(n - sym.ndx, n)) * h
    phi = ca.SX.eye(n) + fdt + 0.5 * ca.mtimes(fdt, fdt)
    qdiag = ca.diag(qc)
    q_d = (0.5 * h) * (ca.mtimes(ca.mtimes(phi, qdiag), phi.T) + qdiag)
    p_next = ca.mtimes(ca.mtimes(phi, p_t.T), phi.T) + q_d
    return ca.Function(f"ekf_predict_{n}", [x, u, cur, theta, h, qc, p_t],
                       [ca.densify(e) for e in (f, x_new, phi, p_next)],
                       ["x", "u", "current", "theta", "h", "qc", "P_t"], ["f", "x_next", "Phi", "P_next"])


def prediction_functions(vehicle, n: int = N_CORE) -> tuple[ca.Function, ca.Function]:
    """The compiled ``(linearize, step over n components)`` Functions of ``vehicle`` (built
    and compiled once per vehicle object, ``n`` and process; the shared library is cached on
    disk: about 1.5 s the first time, 0.1 s to rebuild and load afterwards).

    Raises
    ------
    RuntimeError if no C compiler is found or compilation fails (the compiler's output).
    """
    funs = _FUNCTIONS.setdefault(vehicle, {})
    if n not in funs:
        sym = funs.get("sym") or SymbolicVehicle(vehicle)
        funs["sym"] = sym
        if "lin" not in funs:
            funs["lin"] = compile_function(_linearization_function(sym))
        funs[n] = compile_function(_step_function(sym, n))
    return funs["lin"], funs[n]


class CompiledPrediction:
    """Compiled linearization and prediction step of the filter for one ``vehicle`` (diagonal
    added mass, as :class:`~deepleng_ctrl.model.parameters.ParametricDynamics`).

    Each instance owns its buffers: the arrays returned are views into them, overwritten by
    the next call of the same method.  Inputs are not validated (hot path).

    Raises
    ------
    RuntimeError (from :func:`prediction_functions`) if the code cannot be compiled.
    """

    def __init__(self, vehicle, n: int = N_CORE):
        if n < N_CORE:
            raise ValueError(f"CompiledPrediction: n must be >= {N_CORE}, got {n}")
        lin, step = prediction_functions(vehicle, n)
        self.n = n
        self._lin = BufferedFunction(lin)
        self._step = BufferedFunction(step)
        nd = vehicle.ndx
        res = self._lin.res
        self._lin_out = (res[0], res[1].reshape(nd, nd, order="F"), res[2].reshape(nd, 3, order="F"),
                         res[3].reshape(nd, N_THETA, order="F"))
        res = self._step.res
        self._step_out = (res[0], res[1], res[2].reshape(n, n, order="F"), res[3].reshape(n, n, order="F"))
        args = self._step.args
        self._step_args = args[:6] + [args[6].reshape(n, n)]  # P written row by row: CasADi reads P'

    def linearize(self, x, u, current, theta):
        """``f (16,), A (16, 16), G_c (16, 3), G_p (16, 4)``: those of
        ``ParametricDynamics.linearize(x, u, current, theta, error=True, inputs=False)``."""
        self._lin(x, u, current, theta)
        return self._lin_out

    def step(self, x, u, current, theta, h: float, qc, p_mat):
        """One prediction over ``h`` [s] (module docstring) for the spectral densities ``qc``
        (n,) and the covariance ``p_mat`` (n, n) of the first ``n`` components: ``f (16,)``
        at the start, ``x_next (17,)`` (Taylor step, before the joint limits), ``Phi (n, n)``
        and ``Phi P Phi' + Q_d (n, n)``."""
        args = self._step_args
        args[0][:] = x
        args[1][:] = u
        args[2][:] = current
        args[3][:] = theta
        args[4][0] = h
        args[5][:] = qc
        args[6][:] = p_mat
        self._step.evaluate()
        return self._step_out
