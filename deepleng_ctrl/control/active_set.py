"""Equality-constrained QP solutions on an active set: the exact (polished) solution of a
convex QP and its affine sensitivity in a parameter, by the Schur complement.

The QP (proxsuite's form and sign convention, ``z > 0`` on upper and ``z < 0`` on lower
bounds)::

    min_y 1/2 y' H y + (g0 + G p)' y    s.t.   l0 - W p <= C y <= u0 - W p

On the active set ``A`` of a solution (the rows with a nonzero multiplier) the KKT
conditions are the linear system ``H y + g + C_A' z_A = 0``, ``C_A y = b_A``, solved with
``M = C_A H^-1 C_A'`` (Cholesky).  Two uses:

* :func:`polish_qp` (``p`` absent): a QP solver's solution recomputed on its active set with
  LAPACK.  The result satisfies the KKT conditions to rounding, not to the solver's
  tolerance, and depends on the QP's data and the active set only, not on the solver's
  iterates: proxsuite's dense solve rounds differently depending on where a QP object's
  workspace lies in memory (2 bit patterns over 12 objects built from the same data,
  measured), and in a closed loop that last digit is amplified (docs/campaigns.md).
* :func:`active_set_sensitivity`: the solution as an affine function of ``p``, the NMPC's
  feedback law (:mod:`.nmpc`).
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg as sla

__all__ = ["ActiveSetSensitivity", "active_set_sensitivity", "polish_qp"]


class ActiveSetSensitivity:
    """The solution of the parametric QP (proxsuite's sign convention, ``z > 0`` on upper and
    ``z < 0`` on lower bounds)::

        min_y 1/2 y' H y + (g0 + G p)' y    s.t.   l0 - W p <= C y <= u0 - W p

    as the affine function ``y(p) = y0 + Sy p``, ``z_A(p) = z_A0 + Sz p`` of the parameter
    ``p`` on a fixed active set ``A`` (upper rows ``U``, lower rows ``L``): the equality-constrained
    KKT system ``H y + g + C_A' z_A = 0``, ``C_A y = b_A`` solved with the Schur complement
    ``M = C_A H^-1 C_A'`` (Cholesky).  The point is the QP's exact solution as long as it stays
    primal feasible on the other rows and the multipliers keep their signs (the critical
    region of the active set: Bemporad, Morari, Dua & Pistikopoulos 2002; the homotopy of the
    online active-set strategy starts from it, Ferreau, Bock & Diehl 2008, "An online active
    set strategy to overcome the limitations of explicit MPC").  Built by
    :func:`active_set_sensitivity`; :meth:`evaluate` is a few matrix-vector products.

    Attributes: ``rows`` (active row indices), ``upper`` (bool per active row), ``y0`` (n,),
    ``z0`` (m,), ``Sy`` (n, p), ``Sz`` (|A|, p), ``tol`` (primal feasibility tolerance).
    """

    def __init__(self, rows, upper, y0, zA0, Sy, Sz, C, W, l0, u0, m: int, tol: float):
        self.rows, self.upper = rows, upper
        self.y0, self.Sy, self.zA0, self.Sz = y0, Sy, zA0, Sz
        self._cy0 = C @ y0
        self._P = C @ Sy + W  # C y(p) + W p = cy0 + P p must stay in [l0, u0]
        self._m, self.tol = m, float(tol)
        self._lo_tol, self._hi_tol = l0 - self.tol, u0 + self.tol
        self._sign = np.where(upper, 1.0, -1.0)  # sign * z_A >= 0 on the active set
        self.z0 = self._full(zA0)

    def _full(self, zA) -> np.ndarray:
        z = np.zeros(self._m)
        z[self.rows] = zA
        return z

    def feasible(self, p) -> bool:
        """Whether the active set is still optimal at ``p`` (primal feasible, multiplier signs)."""
        r = self._cy0 + self._P @ p
        if not (np.all(r <= self._hi_tol) and np.all(r >= self._lo_tol)):
            return False
        return bool(np.all(self._sign * (self.zA0 + self.Sz @ p) >= 0.0))

    def evaluate(self, p):
        """``(y, z)`` at ``p`` if the active set is still optimal there, else ``(None, None)``."""
        if not self.feasible(p):
            return None, None
        return self.y0 + self.Sy @ p, self._full(self.zA0 + self.Sz @ p)

    def extrapolate(self, p):
        """``(y, z)`` of the active set's affine law at ``p`` (a warm start when not optimal)."""
        zA = self.zA0 + self.Sz @ p
        zA = np.where(self.upper, np.maximum(zA, 0.0), np.minimum(zA, 0.0))
        return self.y0 + self.Sy @ p, self._full(zA)


def _active_rows(z, lo, hi):
    """``(rows, upper, bound)``: the active rows of the multipliers ``z`` (``|z| > 1e-8
    max(1, |z|_max)``), whether each is an upper bound (``z > 0``), and that bound's value.
    A row whose bound on that side is infinite cannot be active (its multiplier is a
    solver's rounding) and is left out."""
    az = np.abs(z)
    rows = np.flatnonzero(az > 1e-8 * max(1.0, float(az.max()) if az.size else 0.0))
    zr = z[rows]
    upper = zr > 0.0
    bound = np.where(upper, hi[rows], lo[rows])
    keep = np.isfinite(bound)  # not a sum of the bounds: inf + -inf warns
    if not keep.all():
        rows, upper, bound = rows[keep], upper[keep], bound[keep]
    return rows, upper, bound


def _hessian_solve(H, hessian_diagonal):
    """``b -> H^-1 b`` (b: (n,) or (n, k)), diagonal when ``H`` is (stated or checked), else
    by Cholesky; None if ``H`` is not positive definite."""
    hd = hessian_diagonal
    if hd is None:
        hd = np.diag(H).copy()
        if not (np.count_nonzero(H - np.diag(hd)) == 0 and np.all(hd > 0.0)):
            hd = None
    if hd is not None:  # the whitened QP: H diagonal
        hd2 = hd[:, None]
        return lambda b: b / (hd if b.ndim == 1 else hd2)
    Lh, info = sla.lapack.dpotrf(H, lower=1)
    if info != 0:
        return None
    return lambda b: sla.lapack.dpotrs(Lh, b, lower=1)[0]


def _kkt_on_active_set(hinv, C, rhs, rows, bound, W=None):
    """``(Y, Z_A)`` of the KKT system ``H y + r + C_A' z_A = 0``, ``C_A y = b_A - W_A p`` for
    ``rhs = r`` (n,) (then ``Y`` (n,), ``Z_A`` (|A|,)) or the columns of ``rhs = [g0 | G]``
    (n, k) with ``W`` (m, k - 1) the parameter's columns of the bounds; ``bound`` (|A|,) the
    active rows' bounds ``b_A``.  By the Schur complement ``C_A H^-1 C_A'`` (Cholesky); None
    if ``C_A`` is rank deficient or the result is not finite."""
    hr = hinv(rhs)  # H^-1 [g0 G]
    if rows.size:
        CA = C[rows]
        hca = hinv(CA.T)
        Lm, info = sla.lapack.dpotrf(CA @ hca, lower=1)
        if info != 0:  # C_A rank deficient
            return None
        b = CA @ hr
        if b.ndim == 1:
            b += bound
        else:
            b[:, 0] += bound
            if W is not None:
                b[:, 1:] -= W[rows]
        zs, info = sla.lapack.dpotrs(Lm, b, lower=1, overwrite_b=1)
        zs = -zs
        ys = hca @ zs
        ys += hr
        ys = -ys
    else:
        zs = np.zeros((0,) + rhs.shape[1:])
        ys = -hr
    if not math.isfinite(float(ys.sum()) + float(zs.sum())):  # a NaN or inf anywhere
        return None
    return ys, zs


def active_set_sensitivity(H, C, g0, l0, u0, G, W, z, tol: float, *, hessian_diagonal=None):
    """:class:`ActiveSetSensitivity` of the QP at ``p = 0`` on the active set of the
    multipliers ``z`` (m,) of a solution (rows with ``|z| > 1e-8 max(1, |z|_max)``), or None
    when that set does not give the QP's solution at ``p = 0`` (``C_A`` rank deficient, a
    multiplier of the wrong sign, or another row violated by more than ``tol``).
    ``hessian_diagonal`` (n,): the caller's statement that ``H = diag(hessian_diagonal)``
    (positive; the whitened QP), which saves checking it.

    The solution on the set is recomputed exactly (polished), so the returned ``y0`` satisfies
    the KKT conditions to rounding, not just to the solver's tolerance."""
    rows, upper, bound = _active_rows(z, l0, u0)
    hinv = _hessian_solve(H, hessian_diagonal)
    if hinv is None:
        return None
    rhs = np.empty((C.shape[1], 1 + G.shape[1]))
    rhs[:, 0], rhs[:, 1:] = g0, G
    out = _kkt_on_active_set(hinv, C, rhs, rows, bound, W)
    if out is None:
        return None
    ys, zs = out
    sens = ActiveSetSensitivity(rows, upper, ys[:, 0].copy(), zs[:, 0].copy(), ys[:, 1:].copy(), zs[:, 1:].copy(),
                                C, W, l0, u0, C.shape[0], tol)
    return sens if sens.feasible(np.zeros(G.shape[1])) else None


def polish_qp(H, g, C, l, u, z, tol: float, *, hessian_diagonal=None):
    """The solution ``(y (n,), z (m,))`` of ``min 1/2 y'Hy + g'y  s.t.  l <= C y <= u``
    recomputed exactly on the active set of the multipliers ``z`` (m,) of an approximate
    solution (proxsuite's sign convention; rows with ``|z| > 1e-8 max(1, |z|_max)``), or
    None when that set does not give the solution (``C_A`` rank deficient, a multiplier of
    the wrong sign, another row violated by more than ``tol``): the caller keeps its own.
    ``hessian_diagonal`` as in :func:`active_set_sensitivity`.  Module docstring: why."""
    rows, upper, bound = _active_rows(z, l, u)
    hinv = _hessian_solve(H, hessian_diagonal)
    if hinv is None:
        return None
    out = _kkt_on_active_set(hinv, C, g, rows, bound)
    if out is None:
        return None
    y, z_a = out
    cy = C @ y
    if (cy - u).max(initial=-np.inf) > tol or (l - cy).max(initial=-np.inf) > tol:  # another row violated (m may be 0)
        return None
    if z_a.size and (z_a[upper].min(initial=0.0) < 0.0 or z_a[~upper].max(initial=0.0) > 0.0):
        return None  # a multiplier of the wrong sign
    z_full = np.zeros(C.shape[0])
    z_full[rows] = z_a
    return y, z_full
