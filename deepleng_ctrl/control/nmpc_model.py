"""The NMPC's CasADi model: parametric dynamics, the RK4 shooting map on the chart, and the
batched linearization of all shooting intervals (built once per vehicle).

Parameters ``p = (v_c (3), s_AM, s_D, s_B)``: the world-frame current [m/s] and factors on
the added mass, on both damping terms and on the buoyancy (``Vehicle.modified``'s
``added_mass_scale``, ``damping_scale``, ``buoyancy_scale``).  Every hydrodynamic term is
linear in its coefficient matrix (Fossen 2021 eq. 6.43 ``C_A`` is linear in ``M_A``, eq.
6.59-6.62 damping in ``D``, eq. 4.5 buoyancy in ``V``), so with the nominal terms split by
:func:`deepleng_ctrl.model.symbolic.hydro_expr` evaluated on zeroed coefficients::

    r(q, v, a, u; p) = r_nom(q, v, a, u, v_c) + (s_AM - 1) (M_A a + h_AM) + (s_D - 1) h_D + (s_B - 1) h_B
    M(q; p) = M_RB(q) + s_AM M_A

and ``a = -M^-1 r(q, v, 0, u; p)``.  ``p`` is a CasADi parameter: estimated values change no
Function.

Shooting map ``F(x, u, h; p)``: one classical RK4 step on the chart, the same stages as the
truth plant (:func:`deepleng_ctrl.sim.plant.rk4_step`).  Interval function (one per shooting
interval ``j``; :meth:`NMPCModel.intervals` maps it over ``N`` intervals in one call)::

    gap_j   = difference(xb_{j+1}, F(xb_j (+) dx_j, ub_j + du_j, h_j; p))     (16,)
    A_j, B_j = d gap_j / d (dx_j, du_j) at 0                                 exact (AD)
    e_{j+1}  = difference(xr_{j+1}, xb_{j+1} (+) dx_{j+1}),  J_{j+1} = d e / d dx_{j+1} at 0

The node ``x_{j+1} = xb_{j+1} (+) dx_{j+1}`` is the chart coordinate about the guess, so the
continuity ``x_{j+1} = F(x_j, u_j)`` is exactly ``dx_{j+1} = gap_j(dx_j, du_j)`` (``integrate(x,
difference(x, y)) = y``): its Jacobian in ``dx_{j+1}`` is exactly ``-I``.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..model.compiled import BufferedFunction, compile_function
from ..checks import check_positive
from ..model.symbolic import SymbolicVehicle, hydro_scale_terms

__all__ = ["BufferedFunction", "NMPCModel", "PARAM_NAMES", "SUPPORTED_PARAMS", "compile_function", "compiled_step",
           "nmpc_params", "params_vector", "per_vehicle"]

PARAM_NAMES = ("current_x", "current_y", "current_z", "added_mass_scale", "damping_scale", "buoyancy_scale")
NP = len(PARAM_NAMES)
#: the ``Vehicle.modified`` keywords that are NMPC parameters (anything else needs a rebuild)
SUPPORTED_PARAMS = ("added_mass_scale", "damping_scale", "buoyancy_scale", "fluid_density")
#: gcc level of the interval Function (the other compiled Functions keep -O1): measured 0.87-0.91
#: ms for 20 intervals against 0.99-1.19 ms at -O1 (thread time, same process; about 55 s of
#: compiling once, against 16-20 s), results equal to -O1's to 4e-12 (fused multiply-adds).
#: ``$DEEPLENG_CFLAGS``, if set, replaces it like every other flag (compile_function).
INTERVAL_LEVEL = "-O2"


def nmpc_params(params) -> dict:
    """The NMPC's parameters among ``Vehicle.modified`` keywords (:data:`SUPPORTED_PARAMS`:
    the scale factors and the fluid density); anything else, such as a CG shift (which
    changes the rigid body), is dropped: the NMPC predicts without it."""
    return {k: v for k, v in (params or {}).items() if k in SUPPORTED_PARAMS}


def params_vector(vehicle, current=None, params: dict | None = None) -> np.ndarray:
    """The NMPC parameter vector (6,) from a world current (3,) [m/s] and ``Vehicle.modified``
    keyword arguments (``added_mass_scale``, ``damping_scale``, ``buoyancy_scale``,
    ``fluid_density`` [kg/m^3]: folded into the buoyancy factor).  Anything else (e.g.
    ``com_shift``, which changes the rigid body) is not a parameter: ValueError."""
    cur = np.zeros(3) if current is None else np.asarray(current, dtype=float)
    if cur.shape != (3,) or not np.all(np.isfinite(cur)):
        raise ValueError(f"current must be 3 finite numbers [m/s], got {current!r}")
    params = dict(params or {})
    unknown = sorted(set(params) - set(SUPPORTED_PARAMS))
    if unknown:
        raise ValueError(f"NMPC parameters are {SUPPORTED_PARAMS}; {unknown} would need a model rebuild")
    scales = []
    for name in SUPPORTED_PARAMS[:3]:
        scales.append(check_positive(params.get(name, 1.0), name))
    rho = params.get("fluid_density")
    if rho is not None:
        scales[2] *= check_positive(rho, "fluid_density", "kg/m^3") / vehicle.hydro.fluid_density
    return np.concatenate([cur, scales])


class NMPCModel:
    """CasADi Functions of the NMPC (SX, built once; see the module docstring).

    Attributes
    ----------
    acceleration : ``(q (9), v (8), u (3), p (6)) -> a (8)``.
    step : ``(x (17), u (3), h, p (6)) -> x_next (17)``, RK4 on the chart.
    compiled : whether ``interval`` and ``step`` are compiled C (:func:`compile_function`).
    interval : ``(xb, ub, xb_next, h, xr_next, p) -> (gap (16), A (16x16), B (16x3), e (16), J (16x16))``.
    core : ``(xb, ub, xb_next, h, xr_next, p, dx, du, dx_next) -> (gap, e)`` the unlinearized
        interval (for a full NLP, :class:`~deepleng_ctrl.control.nmpc.NMPC` with ``solver="ipopt"``).
    symbolic : the :class:`~deepleng_ctrl.model.symbolic.SymbolicVehicle`.
    """

    def __init__(self, vehicle, symbolic=None, *, compiled: bool = True, cache_dir=None):
        self.vehicle = vehicle
        self.compiled = bool(compiled)
        sym = SymbolicVehicle(vehicle) if symbolic is None else symbolic
        self.symbolic = sym
        nx, ndx = vehicle.nx, vehicle.ndx
        self.acceleration, self.step = _shooting_functions(vehicle, sym)
        p, h = ca.SX.sym("p", NP), ca.SX.sym("h")
        xb, xbn, xrn = ca.SX.sym("xb", nx), ca.SX.sym("xbn", nx), ca.SX.sym("xrn", nx)
        ub = ca.SX.sym("ub", 3)
        dx, du, dxn = ca.SX.sym("dx", ndx), ca.SX.sym("du", 3), ca.SX.sym("dxn", ndx)
        x_j = sym.integrate(xb, dx)
        x_n = sym.integrate(xbn, dxn)
        gap = sym.difference(xbn, self.step(x_j, ub + du, h, p))
        e = sym.difference(xrn, x_n)
        self.core = ca.Function("interval_core", [xb, ub, xbn, h, xrn, p, dx, du, dxn], [gap, e],
                                ["xb", "ub", "xbn", "h", "xrn", "p", "dx", "du", "dxn"], ["gap", "e"])
        jac_ab = ca.jacobian(gap, ca.vertcat(dx, du))
        jac_e = ca.jacobian(e, dxn)
        outs = [gap, jac_ab[:, :ndx], jac_ab[:, ndx:], e, jac_e]
        outs = ca.substitute(outs, [dx, du, dxn], [ca.SX.zeros(ndx), ca.SX.zeros(3), ca.SX.zeros(ndx)])
        outs = [ca.densify(o) for o in outs]  # dense results: fixed layouts for the buffers
        self.interval = ca.Function("nmpc_interval", [xb, ub, xbn, h, xrn, p], outs,
                                    ["xb", "ub", "xbn", "h", "xrn", "p"], ["gap", "A", "B", "e", "J"])
        if self.compiled:
            self.interval = compile_function(self.interval, cache_dir, level=INTERVAL_LEVEL)
            self.step = _compile_step(vehicle, self.step, cache_dir)
        self._mapped: dict = {}

    def intervals_buffered(self, n: int) -> BufferedFunction:
        """:meth:`intervals` behind a :class:`BufferedFunction` (a new buffer per call of this
        method: one per controller)."""
        return BufferedFunction(self.intervals(n))

    def intervals(self, n: int) -> ca.Function:
        """:attr:`interval` mapped over ``n`` intervals (serial; built once per ``n``): inputs
        column-stacked ``xb (17, n), ub (3, n), xbn (17, n), h (1, n), xrn (17, n), p (6, 1)``;
        outputs ``gap (16, n)``, ``A (16, 16 n)``, ``B (16, 3 n)``, ``e (16, n)``, ``J (16, 16 n)``."""
        n = int(n)
        if n not in self._mapped:
            self._mapped[n] = self.interval.map(n, [False] * 5 + [True], [False] * 5, {})
        return self._mapped[n]


def _acceleration_expr(vehicle, sym: SymbolicVehicle, q, v, u, p):
    """``a = -M(q; p)^-1 r(q, v, 0, u; p)`` (module docstring), SX."""
    nv = vehicle.nv
    hp = vehicle.hydro
    cur, s_am, s_d, s_b = p[0:3], p[3], p[4], p[5]
    ham, hd, hb = hydro_scale_terms(hp, q[3:7], v[0:6], cur)
    ma = ca.DM(hp.added_mass)
    b_nom = sym.bias(q, v, u, cur)
    extra6 = (s_am - 1.0) * ham + (s_d - 1.0) * hd + (s_b - 1.0) * hb
    b = b_nom + ca.vertcat(extra6, ca.SX(nv - 6, 1))
    m = sym.mass_matrix(q)
    m[0:6, 0:6] = m[0:6, 0:6] + (s_am - 1.0) * ma
    return ca.solve(m, -b)


def _rk4_expr(vehicle, sym: SymbolicVehicle, acc: ca.Function, x, u, h, p):
    """Classical RK4 on the chart, the stages of :func:`deepleng_ctrl.sim.plant.rk4_step`."""
    nq, nv = vehicle.nq, vehicle.nv
    q, v = x[:nq], x[nq:]
    zv = ca.SX.zeros(nv)

    def move(dq):  # pin.integrate on the configuration only
        return sym.integrate(ca.vertcat(q, zv), ca.vertcat(dq, zv))[:nq]

    a1 = acc(q, v, u, p)
    v2 = v + 0.5 * h * a1
    a2 = acc(move(0.5 * h * v), v2, u, p)
    v3 = v + 0.5 * h * a2
    a3 = acc(move(0.5 * h * v2), v3, u, p)
    v4 = v + h * a3
    a4 = acc(move(h * v3), v4, u, p)
    q_new = move(h / 6.0 * (v + 2.0 * v2 + 2.0 * v3 + v4))
    v_new = v + h / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
    return ca.vertcat(q_new, v_new)


def _shooting_functions(vehicle, sym: SymbolicVehicle) -> tuple[ca.Function, ca.Function]:
    """``(acceleration (q, v, u, p) -> a, step (x, u, h, p) -> x_next)`` as SX Functions."""
    q, v, u = ca.SX.sym("q", vehicle.nq), ca.SX.sym("v", vehicle.nv), ca.SX.sym("u", 3)
    p = ca.SX.sym("p", NP)
    acc = ca.Function("acc_p", [q, v, u, p], [_acceleration_expr(vehicle, sym, q, v, u, p)],
                      ["q", "v", "u", "p"], ["a"])
    x, h = ca.SX.sym("x", vehicle.nx), ca.SX.sym("h")
    step = ca.Function("rk4", [x, u, h, p], [_rk4_expr(vehicle, sym, acc, x, u, h, p)], ["x", "u", "h", "p"],
                       ["x_next"])
    return acc, step


def _compile_step(vehicle, step: ca.Function, cache_dir=None) -> ca.Function:
    """``step`` (SX) as compiled C, named ``nmpc_rk4``."""
    x, u, h, p = ca.SX.sym("x", vehicle.nx), ca.SX.sym("u", 3), ca.SX.sym("h"), ca.SX.sym("p", NP)
    return compile_function(ca.Function("nmpc_rk4", [x, u, h, p], [step(x, u, h, p)], ["x", "u", "h", "p"],
                                        ["x_next"]), cache_dir)


def per_vehicle(cache: dict, key, vehicle, build):
    """``build()`` once per vehicle object and ``key`` in ``cache`` (keyed by ``id(vehicle)``
    and ``key``, the vehicle kept beside the value so that a recycled id is not mistaken for
    it; cleared past 16 entries): what the compiled Functions' owners share per process."""
    hit = cache.get((id(vehicle), key))
    if hit is None or hit[0] is not vehicle:
        if len(cache) > 16:
            cache.clear()
        hit = (vehicle, build())
        cache[(id(vehicle), key)] = hit
    return hit[1]


_STEPS: dict = {}  # compiled shooting map per vehicle (per_vehicle)


def compiled_step(vehicle) -> ca.Function:
    """The compiled shooting map ``(x (17), u (3), h, p (6)) -> x_next (17)`` of ``vehicle``
    alone (what :attr:`NMPCModel.step` is, without building the interval Jacobians): one RK4
    step of the plant on the chart with the parameters ``p`` of :func:`params_vector`.  Built
    and compiled once per vehicle object and process (the library is cached on disk)."""
    return per_vehicle(_STEPS, None, vehicle,
                       lambda: _compile_step(vehicle, _shooting_functions(vehicle, SymbolicVehicle(vehicle))[1]))
