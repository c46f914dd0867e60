"""Trackers that stabilize a planned :class:`~deepleng_ctrl.trajectory.Trajectory`.

Every controller has ``u = controller(t, x)`` (3,), ``reset()``, ``dt`` [s], ``info`` (dict
of the last step) and ``name``.

* :mod:`.tvlqr`       open loop, TVLQR, TVLQR with integral action, the linearization
* :mod:`.qp_tracker`  the proxsuite QP tracker (linear time-varying MPC)
* :mod:`.nmpc`        nonlinear MPC with real-time iterations on the full model
  (:mod:`.nmpc_model`: its CasADi model, compiled)
* :mod:`.active_set`  a QP's exact solution on its active set (the polish both MPCs apply
  to proxsuite's solutions) and its sensitivity
* :mod:`.adaptive`    the trackers on the estimated plant, with re-planning

Notes and measurements: ``docs/control.md``.
"""
