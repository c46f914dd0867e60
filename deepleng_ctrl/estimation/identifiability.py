"""What a run makes identifiable: the filter's parameter and current covariance at its end.

A parameter counts as *identifiable* on a run when its posterior std at the end is at most
``threshold`` (default 10 %) of its prior std: the maneuver's excitation, seen through the
sensors, has pinned it down.  The std of a log scale is a relative std of the scale itself
(0.05 = 5 %).  The numbers measured on the built-in maneuvers are in ``docs/estimation.md``.
"""

from __future__ import annotations

import numpy as np

from ..checks import check_positive
from ..model.parameters import COM_SHIFT_NAME, PARAMETER_NAMES

__all__ = ["IDENTIFIABLE_NAMES", "identifiability"]

IDENTIFIABLE_NAMES = PARAMETER_NAMES + (COM_SHIFT_NAME, "current_x", "current_y", "current_z")


def identifiability(result, threshold: float = 0.1) -> dict:
    """Per parameter and current component of a run with the navigation filter: prior and
    final std, the final estimate and error against the truth, and whether it is identifiable.

    Parameters
    ----------
    result : SimResult of :func:`~deepleng_ctrl.sim.loop.simulate` with a filter (its log
        holds ``est_std``, ``est_error``, ``params_est``, ``current_est``).
    threshold : final std / prior std at or below which a quantity is identifiable.

    Returns
    -------
    ``{"t_final": s, "threshold": ..., "parameters": {name: {"std_prior", "std_final",
    "ratio", "estimate_final", "error_final", "identifiable"}}}`` (JSON-ready floats).

    Raises
    ------
    ValueError if the run had no estimator, its log has no finite estimate, or ``threshold``
    is not a number in (0, 1].

    ``std_prior`` is the first logged std (the filter's prior: the readings at the start time
    touch neither the parameters nor the current).
    """
    if check_positive(threshold, "identifiability: threshold", note=" (a ratio of stds)") > 1.0:
        raise ValueError(f"identifiability: threshold must be a ratio of stds in (0, 1], got {threshold!r}")
    extra = result.log.extra
    if "est_std" not in extra:
        raise ValueError("identifiability: the run had no estimator (use sensors='navigation' or an adaptive "
                         "controller)")
    std, err = extra["est_std"], extra["est_error"]
    ok = np.flatnonzero(np.isfinite(std[:, 0]))
    if not ok.size:
        raise ValueError("identifiability: the run's log has no finite estimate")
    first, last = ok[0], ok[-1]
    # columns: state 16, current 3 (16:19), parameters 3 (19:22), the CG offset (22)
    cols = {name: 19 + i for i, name in enumerate(PARAMETER_NAMES + (COM_SHIFT_NAME,))}
    cols.update({f"current_{a}": 16 + i for i, a in enumerate("xyz")})
    est_final = np.concatenate([extra["current_est"][last], extra["params_est"][last]])
    rows = {}
    names = [n for n in IDENTIFIABLE_NAMES if n != COM_SHIFT_NAME or extra["params_est"].shape[1] > 3]
    for name in names:
        c = cols[name]
        prior, final = float(std[first, c]), float(std[last, c])
        rows[name] = {"std_prior": prior, "std_final": final, "ratio": final / prior,
                      "estimate_final": float(est_final[c - 16]), "error_final": float(err[last, c]),
                      "identifiable": bool(final <= threshold * prior)}
    return {"t_final": float(result.log.t[last]), "threshold": float(threshold), "parameters": rows}
