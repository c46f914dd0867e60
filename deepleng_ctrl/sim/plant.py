"""The truth plant: the full vehicle dynamics integrated with RK4 on the chart, with the
actuator limits enforced physically.

Integration
-----------
The plant is the full :class:`~deepleng_ctrl.model.vehicle.Vehicle` dynamics (Fossen 2021
eq. 10.7: rigid multibody + added mass, Munk moments, linear and quadratic damping with the
*exact* ``|x|``, buoyancy, current), integrated with the classical Runge-Kutta stages on
the package's chart: stage states ``integrate(x, c h k_i)`` and the step
``integrate(x, h/6 (k1 + 2 k2 + 2 k3 + k4))`` (frozen-frame tangent increments, in the style
of Runge-Kutta-Munthe-Kaas but without its commutator corrections).  The velocities are
4th-order accurate; the pose is 2nd order once the step is small, since the composition of
body-frame increments of a turning hull drops the ``[v_i, v_j]`` terms: over 0.8 s of a
turning, accelerating state the pose error falls 11x, 16x, then 4.0x per halving of the step
from h = 0.1 s (``tests/sim/test_sim.py``).  At the default fine step, 2 ms, that pose error
is about 1e-7 m per 0.8 s, far below anything measured; the step and why it suffices:
``docs/simulation.md``.

Actuator limits
---------------
* thrust ``f`` and joint torques ``tau_psi, tau_phi`` saturate at ``Vehicle.limits``
  (:meth:`Plant.saturate`);
* thruster angles have hard stops at ``limits.angle_lower/upper``: an angle that reaches a
  stop stays on it with zero rate while it is pushed outwards (an inelastic stop);
* angle rates are clamped to ``|rate| <= limits.rate`` (the actuators' top speed): held at the
  clamp while the joint acceleration pushes on.

Both are applied within every fine step, exactly for the step's mean joint acceleration
(:func:`~deepleng_ctrl.model.dynamics.integrate_joint_limits`; a step that touches no limit
keeps RK4's values).  Clamping only at the end of
a step let an angle run ``accel h^2 / 2`` past the held rate each step: 13 % faster than the
clamp at the 2.4 N m joint torques the NMPC commands, even at the 2 ms fine step (the joint
inertia is 0.013 kg m^2); the filter and the re-plans' roll-outs use the same function, so
their joints move as the plant's do whatever their step.
"""

from __future__ import annotations

import math

import numpy as np

from ..checks import check_positive
from ..model import dynamics as _dyn
from ..model.dynamics import integrate_joint_limits, joint_stops

__all__ = ["DEFAULT_STEP", "Plant", "PlantFailure", "rk4_step"]

DEFAULT_STEP = 0.002  # fine integration step [s] (docs/simulation.md)


def _rk4(vehicle, model, q, v, u, h, current):
    """One RK4 step on the chart with the unchecked internals (:func:`~deepleng_ctrl.model.dynamics.rk4_chart`);
    returns (q, v)."""
    acc = _dyn.acceleration
    return _dyn.rk4_chart(model, q, v, h, lambda qs, vs: acc(vehicle, qs, vs, u, current))


def rk4_step(vehicle, x, u, dt: float, current=None) -> np.ndarray:
    """One classical RK4 step of ``vehicle.dynamics`` on the chart (no actuator limits).

    Parameters
    ----------
    vehicle : Vehicle.  x : (17,) state.  u : (3,) input, held over the step.
    dt : step [s].  current : (3,) world-frame current [m/s] or None.

    Returns
    -------
    (17,) state at ``t + dt``.
    """
    x = vehicle.check_x(x)
    u = vehicle.check_u(u)
    current = vehicle.check_current(current)
    dt = check_positive(dt, "dt", "s")
    q, v = _rk4(vehicle, vehicle.model, x[:vehicle.nq], x[vehicle.nq:], u, dt, current)
    return np.concatenate([q, v])


class PlantFailure(RuntimeError):
    """The plant could not be stepped: ``dynamics`` (an evaluation failed; ``detail`` says
    why) or ``non_finite`` (the state is no longer finite)."""

    def __init__(self, kind: str, detail: str = ""):
        super().__init__(f"{kind}: {detail}" if detail else kind)
        self.kind, self.detail = kind, detail

    def describe(self, t: float) -> str:
        """The run's stop message for a failure in the control period starting at ``t`` [s]."""
        if self.kind == "dynamics":
            return f"dynamics failed at t = {t:.3f} s: {self.detail}"
        return f"non-finite state after t = {t:.3f} s"


class Plant:
    """The truth vehicle's state ``(q, v)`` and its stepping under the actuator limits.

    Parameters
    ----------
    vehicle : the truth Vehicle (its ``limits`` are the actuator limits).
    x0 : (17,) initial state.
    fine_step : RK4 step ``h`` [s].

    Counters (for the metrics): ``fine_steps``, ``stop_steps`` (fine steps that ended with an
    angle on a stop), ``clamp_steps`` (fine steps with a rate clamp).
    """

    def __init__(self, vehicle, x0, fine_step: float):
        self.vehicle = vehicle
        lim = vehicle.limits
        self.limits = lim
        self._u_lo, self._u_hi = lim.u_lower, lim.u_upper
        self._stops = joint_stops(lim)
        self.h = check_positive(fine_step, "Plant: fine_step", "s")
        x0 = np.asarray(x0, dtype=float)
        self.q, self.v = x0[:vehicle.nq].copy(), x0[vehicle.nq:].copy()
        self.fine_steps = self.stop_steps = self.clamp_steps = 0

    def state(self) -> np.ndarray:
        """(17,) the current state ``[q; v]`` (a copy)."""
        return np.concatenate([self.q, self.v])

    def set_thrust_limit(self, f_max: float | None) -> None:
        """Limit the thrust to ``|f| <= f_max`` [N] within the vehicle's own limits (None:
        the vehicle's limits again).  A degraded thruster (``Scenario.thrust_limit_schedule``)."""
        lo, hi = self.limits.u_lower.copy(), self.limits.u_upper.copy()
        if f_max is not None:
            f_max = check_positive(f_max, "f_max", "N")
            lo[0], hi[0] = max(lo[0], -f_max), min(hi[0], f_max)
        self._u_lo, self._u_hi = lo, hi

    def input_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """(3,), (3,) copies of the input box in force (lower, upper)."""
        return self._u_lo.copy(), self._u_hi.copy()

    def saturate(self, u_cmd: np.ndarray) -> np.ndarray:
        """(3,) the applied input: ``u_cmd`` clipped to the input box."""
        return np.minimum(np.maximum(u_cmd, self._u_lo), self._u_hi)

    def advance(self, u_app: np.ndarray, current: np.ndarray | None, n_steps: int) -> None:
        """``n_steps`` fine RK4 steps with ``u_app`` (3,) held and the world-frame ``current``
        (3,) [m/s] or None; the joint stops and rate clamps within each
        (:func:`~deepleng_ctrl.model.dynamics.integrate_joint_limits`: exact for the step's mean
        joint acceleration, so the joints' motion does not depend on the fine step).

        Raises PlantFailure (the state is then NaN) if the dynamics fail or the state is no
        longer finite; the quaternion is renormalized after the last step.
        """
        vehicle, model = self.vehicle, self.vehicle.model
        try:
            for _ in range(n_steps):
                q0, v0 = self.q, self.v
                self.q, self.v = _rk4(vehicle, model, q0, v0, u_app, self.h, current)  # new arrays
                self.fine_steps += 1
                hit, clamped = integrate_joint_limits(q0, v0, self.q, self.v, self.h, *self._stops)
                self.stop_steps += hit
                self.clamp_steps += clamped
        except (RuntimeError, ValueError, FloatingPointError) as exc:
            self.q = np.full(vehicle.nq, np.nan)
            raise PlantFailure("dynamics", str(exc)) from exc
        q = self.q
        qn = math.sqrt(q[3] * q[3] + q[4] * q[4] + q[5] * q[5] + q[6] * q[6])
        if not math.isfinite(qn) or not math.isfinite(float(self.v @ self.v)):
            raise PlantFailure("non_finite")
        q[3:7] /= qn
