"""State, current and parameter estimation on the package's tangent chart.

* :mod:`.estimate`        :class:`Estimate`, what an estimator hands the controllers
* :mod:`.ekf`             :class:`NavigationFilter`, the error-state EKF of the state, the
  world current, the hydrodynamic parameters and the gyro bias (:class:`FilterConfig`)
* :mod:`.compiled`        :class:`CompiledPrediction`, the filter's prediction step compiled to C
* :mod:`.identifiability` what a run makes identifiable (the parameter covariance at its end)
* :mod:`.oracle`          :class:`OracleObserver`, the truth as an Estimate (an upper-bound baseline)

The parameter model and its exact derivatives: :mod:`deepleng_ctrl.model.parameters`.
Notes: ``docs/estimation.md``.
"""

from .ekf import STATE_NAMES, FilterConfig, NavigationFilter
from .estimate import Estimate
from .oracle import OracleObserver

__all__ = ["Estimate", "FilterConfig", "NavigationFilter", "OracleObserver", "STATE_NAMES"]
