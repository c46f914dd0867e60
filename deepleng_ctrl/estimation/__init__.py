"""State, current and parameter estimation on the package's tangent chart.

* :mod:`.estimate`  :class:`Estimate`, what an estimator hands the controllers
* :mod:`.oracle`    :class:`OracleObserver`, the truth as an Estimate (an upper-bound baseline)

Notes: ``docs/estimation.md``.
"""

from .estimate import Estimate
from .oracle import OracleObserver

__all__ = ["Estimate", "OracleObserver"]
