"""State, current and parameter estimation on the package's tangent chart.

* :mod:`.estimate`  :class:`Estimate`, what an estimator hands the controllers

Notes: ``docs/estimation.md``.
"""

from .estimate import Estimate

__all__ = ["Estimate"]
