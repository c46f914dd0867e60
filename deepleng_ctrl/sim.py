"""Closed-loop simulator: truth plant, actuator limits, disturbances, logs and metrics.

Truth plant
-----------
The plant is the full :class:`~deepleng_ctrl.vehicle.Vehicle` dynamics (Fossen 2021 eq. 10.7:
rigid multibody + added mass, Munk moments, linear and quadratic damping with the *exact*
``|x|``, buoyancy, current), integrated with the classical 4th-order Runge-Kutta scheme on
the package's chart: stage states ``integrate(x, c h k_i)`` and the step
``integrate(x, h/6 (k1 + 2 k2 + 2 k3 + k4))`` (a Runge-Kutta-Munthe-Kaas-style RK4 with the
frozen-frame tangent increments; 4th order for this smooth flow).  The default fine step is
2 ms: the fastest plant mode is about 5 rad/s (roll / thruster reaction), so RK4's local error
at 2 ms is ~1e-12 and a 1 ms run agrees to ~1e-9 m (tested in ``tests/test_sim.py``); the
2 ms step doubles the speed, which the 20x-real-time target needs (one acceleration call
costs ~10 us).

The controller runs at its own period ``controller.dt`` with a zero-order hold (the fine step
is shrunk so that it divides the control period).

Actuator limits, enforced physically
------------------------------------
* thrust ``f`` and joint torques ``tau_psi, tau_phi`` saturate at ``Vehicle.limits`` (the
  commanded and the applied input are both logged);
* thruster angles have hard stops at ``limits.angle_lower/upper``: after every fine step an
  angle beyond a stop is set onto it and a joint rate pushing further out is zeroed (an
  inelastic stop);
* angle rates are clamped to ``|rate| <= limits.rate`` after every fine step (the actuators'
  top speed; this removes a little kinetic energy of the ~1.5 kg thruster without a reaction
  on the hull, negligible next to the hull's momentum).

Disturbances (:class:`Scenario`; all random draws from ``numpy.random.SeedSequence(seed)``,
one independent child stream per kind, so a seed reproduces a run exactly)
-----------------------------------------------------------------------------
* current: constant world-frame ``current`` plus ``current_speed`` in a random horizontal
  direction, plus a slowly varying horizontal Ornstein-Uhlenbeck part (stationary std
  ``current_ou_sigma``, correlation time ``current_ou_tau``, starting at 0), updated at the
  control rate and held in between;
* model mismatch: the plant is ``vehicle.modified(added_mass_scale, damping_scale,
  buoyancy_scale, fluid_density, com_shift)`` while the controller keeps its own (nominal)
  model; with ``mismatch = m > 0`` the added-mass and damping scales are each drawn
  uniformly from ``[1 - m, 1 + m]`` per seed (multiplying the fixed scales);
* state-estimate noise: the controller sees ``integrate(x, n)``, ``n ~ N(0, diag(noise_std^2))``
  in the tangent chart, drawn fresh every control step;
* initial offset: ``x(t0) = integrate(x_ref(t0), offset)``, ``offset = initial_offset +
  N(0, diag(initial_offset_std^2))``.

Metrics (:attr:`SimResult.metrics`; position error ``|p - p_ref(t)|`` in the world frame,
attitude error the angle of ``R_ref^T R``, both at the control instants and the end)
--------------------------------------------------------------------------------------
``rms_position_error`` [m], ``final_position_error`` [m] (at the end of the run),
``max_position_error`` [m], ``position_error_at_tf`` [m] (at the reference's end time, if
reached), ``worst_attitude_error`` [rad], ``final_attitude_error`` [rad], ``thrust_energy``
= integral of ``f^2 dt`` of the *applied* thrust [N^2 s], ``thrust_impulse`` = integral of
``|f| dt`` [N s], ``saturated_fraction`` (control steps whose command left the input box),
``max_command_excess`` (3,) (largest |commanded - applied| per input), ``angle_stop_fraction``
and ``rate_clamp_fraction`` (fine steps at an angle stop / with a rate clamp),
``controller_time_median_ms``, ``controller_time_p99_ms``, ``wall_time`` [s],
``real_time_factor`` (simulated / wall-clock seconds), ``status``.

Divergence: a non-finite state, a failing dynamics evaluation, a non-finite command or a
position error above ``Scenario.divergence_threshold`` stops the run with ``status =
"diverged"`` and the reason in ``SimResult.message``; nothing is raised.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np
import pinocchio as pin

from . import dynamics as _dyn
from .trajectory import Trajectory

__all__ = [
    "DEFAULT_NOISE_STD",
    "DEFAULT_STEP",
    "SCENARIOS",
    "Scenario",
    "SimResult",
    "attitude_error",
    "cruise_at_thrust",
    "get_scenario",
    "rk4_step",
    "simulate",
    "smooth_reference",
    "trim_reference",
]

DEFAULT_STEP = 0.002  # fine integration step [s] (see the module docstring)

# state-estimate noise (tangent chart): position 2 cm, attitude 0.01 rad, thruster angles
# 0.005 rad, linear velocity 0.02 m/s, angular velocity 0.01 rad/s, thruster rates 0.02 rad/s
DEFAULT_NOISE_STD = np.array([0.02, 0.02, 0.02, 0.01, 0.01, 0.01, 0.005, 0.005,
                              0.02, 0.02, 0.02, 0.01, 0.01, 0.01, 0.02, 0.02])


def _vec(value, n, name):
    if value is None:
        return None
    arr = np.asarray(value, dtype=float)
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"Scenario.{name} must be {n} finite numbers, got {value}")
    return arr


@dataclass(frozen=True)
class Scenario:
    """Disturbances of one closed-loop run (see the module docstring for their meaning).

    Attributes
    ----------
    name : label.
    current : (3,) constant world-frame current [m/s].
    current_speed : extra current [m/s] in a random horizontal direction (drawn per seed).
    current_ou_sigma, current_ou_tau : stationary std [m/s] and correlation time [s] of the
        slowly varying horizontal part (0 = none).
    added_mass_scale, damping_scale, buoyancy_scale : fixed plant parameter factors.
    mismatch : if > 0, added-mass and damping factors drawn from U[1 - m, 1 + m] per seed.
    fluid_density : plant fluid density [kg/m^3] (None = the vehicle's).
    com_shift : (3,) plant CG shift in hull axes [m].
    noise_std : (16,) std of the state-estimate noise in the tangent chart (None = exact).
    initial_offset : (16,) fixed tangent offset of the initial state.
    initial_offset_std : (16,) std of a random tangent offset of the initial state.
    divergence_threshold : position error [m] that ends a run as diverged.
    """

    name: str = "nominal"
    current: tuple = (0.0, 0.0, 0.0)
    current_speed: float = 0.0
    current_ou_sigma: float = 0.0
    current_ou_tau: float = 30.0
    added_mass_scale: float = 1.0
    damping_scale: float = 1.0
    buoyancy_scale: float = 1.0
    mismatch: float = 0.0
    fluid_density: float | None = None
    com_shift: tuple | None = None
    noise_std: tuple | None = None
    initial_offset: tuple | None = None
    initial_offset_std: tuple | None = None
    divergence_threshold: float = 5.0

    def __post_init__(self):
        _vec(self.current, 3, "current")
        _vec(self.com_shift, 3, "com_shift")
        for name in ("noise_std", "initial_offset", "initial_offset_std"):
            _vec(getattr(self, name), 16, name)
        for name in ("current_speed", "current_ou_sigma", "mismatch"):
            val = float(getattr(self, name))
            if not math.isfinite(val) or val < 0.0:
                raise ValueError(f"Scenario.{name} must be >= 0, got {val}")
        for name in ("current_ou_tau", "added_mass_scale", "damping_scale", "buoyancy_scale",
                     "divergence_threshold"):
            val = float(getattr(self, name))
            if not math.isfinite(val) or val <= 0.0:
                raise ValueError(f"Scenario.{name} must be > 0, got {val}")
        if self.mismatch >= 1.0:
            raise ValueError(f"Scenario.mismatch must be below 1 (scales stay positive), got {self.mismatch}")
        if self.noise_std is not None and np.any(np.asarray(self.noise_std) < 0):
            raise ValueError("Scenario.noise_std must be >= 0")

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, (tuple, np.ndarray)) else v) for k, v in asdict(self).items()}

    def realize(self, seed: int = 0) -> dict:
        """The per-seed draws: ``added_mass_scale``, ``damping_scale``, ``current`` (3,),
        ``initial_offset`` (16,) (plain floats/lists, JSON-ready)."""
        ss = np.random.SeedSequence(int(seed))
        rng_param, rng_current, rng_offset, _, _ = (np.random.default_rng(s) for s in ss.spawn(5))
        am, dmp = self.added_mass_scale, self.damping_scale
        if self.mismatch > 0.0:
            am *= float(rng_param.uniform(1.0 - self.mismatch, 1.0 + self.mismatch))
            dmp *= float(rng_param.uniform(1.0 - self.mismatch, 1.0 + self.mismatch))
        cur = np.array(self.current, dtype=float)
        if self.current_speed > 0.0:
            ang = float(rng_current.uniform(0.0, 2.0 * np.pi))
            cur = cur + self.current_speed * np.array([np.cos(ang), np.sin(ang), 0.0])
        off = np.zeros(16) if self.initial_offset is None else np.array(self.initial_offset, dtype=float)
        if self.initial_offset_std is not None:
            off = off + rng_offset.normal(0.0, 1.0, 16) * np.asarray(self.initial_offset_std)
        return {"seed": int(seed), "added_mass_scale": am, "damping_scale": dmp, "current": cur.tolist(),
                "initial_offset": off.tolist()}

    def plant(self, vehicle, realization: dict):
        """The truth vehicle for a realization (the nominal one if nothing is changed)."""
        am, dmp = realization["added_mass_scale"], realization["damping_scale"]
        if (am == 1.0 and dmp == 1.0 and self.buoyancy_scale == 1.0 and self.fluid_density is None
                and self.com_shift is None):
            return vehicle
        return vehicle.modified(added_mass_scale=am, damping_scale=dmp, buoyancy_scale=self.buoyancy_scale,
                                fluid_density=self.fluid_density, com_shift=self.com_shift)


SCENARIOS = {
    "nominal": Scenario("nominal"),
    "mismatch": Scenario("mismatch", mismatch=0.3),
    "current": Scenario("current", current_speed=0.1, current_ou_sigma=0.02, current_ou_tau=30.0),
    "noise": Scenario("noise", noise_std=tuple(DEFAULT_NOISE_STD),
                      initial_offset_std=(0.1, 0.1, 0.1, 0.03, 0.03, 0.03, 0.02, 0.02) + (0.0,) * 8),
    # the robustness target: +-30 % added mass and damping, 0.1 m/s random horizontal current
    "combined": Scenario("combined", mismatch=0.3, current_speed=0.1),
    # a fixed initial offset (0.2 m per axis, 0.03-0.05 rad): convergence from a wrong start
    "offset": Scenario("offset", initial_offset=(0.2, -0.2, 0.2, 0.03, 0.03, -0.05) + (0.0,) * 10),
}


def get_scenario(name: str) -> Scenario:
    """A predefined scenario by name (see :data:`SCENARIOS`)."""
    try:
        return SCENARIOS[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; choose from {sorted(SCENARIOS)}") from None


# ---------------------------------------------------------------------------- integration
def _rk4(vehicle, model, q, v, u, h, current):
    """One RK4 step on the chart with the unchecked internals; returns (q, v)."""
    acc = _dyn.acceleration
    a1 = acc(vehicle, q, v, u, current)
    v2 = v + (0.5 * h) * a1
    a2 = acc(vehicle, pin.integrate(model, q, (0.5 * h) * v), v2, u, current)
    v3 = v + (0.5 * h) * a2
    a3 = acc(vehicle, pin.integrate(model, q, (0.5 * h) * v2), v3, u, current)
    v4 = v + h * a3
    a4 = acc(vehicle, pin.integrate(model, q, h * v3), v4, u, current)
    q_new = pin.integrate(model, q, (h / 6.0) * (v + 2.0 * v2 + 2.0 * v3 + v4))
    v_new = v + (h / 6.0) * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
    return q_new, v_new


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
    if not math.isfinite(dt) or dt <= 0.0:
        raise ValueError(f"dt must be a positive number of seconds, got {dt}")
    q, v = _rk4(vehicle, vehicle.model, x[:vehicle.nq], x[vehicle.nq:], u, float(dt), current)
    return np.concatenate([q, v])


# ---------------------------------------------------------------------------- references
def cruise_at_thrust(vehicle, thrust: float = 30.0):
    """Straight level cruise at a given thrust: the surge speed where the drag equals ``thrust``
    [N] (the inverse of :func:`deepleng_ctrl.maneuvers.cruise_trim`, which takes the speed).

    Returns ``(x, u)``: state (17,) at the origin, level, thruster centred, body velocity
    ``(s, 0, 0)``; input ``(thrust, 0, 0)``.  Raises ValueError if the accelerations do not
    vanish to 1e-9 (the vehicle has no such trim).
    """
    from scipy.optimize import brentq

    u = np.array([float(thrust), 0.0, 0.0])
    vehicle.check_u(u)

    def surge_acc(s):
        return vehicle.dynamics(vehicle.make_state(linear_velocity=(s, 0.0, 0.0)), u)[8]

    hi = 1.0
    while surge_acc(hi) * surge_acc(-hi) > 0.0 and hi < 100.0:
        hi *= 2.0
    speed = brentq(surge_acc, -hi, hi, xtol=1e-14)
    x = vehicle.make_state(linear_velocity=(speed, 0.0, 0.0))
    acc = vehicle.dynamics(x, u)[8:]
    if np.abs(acc).max() > 1e-9:
        raise ValueError(f"no straight level trim at thrust {thrust} N: residual accelerations {acc}")
    return x, u


def trim_reference(vehicle, thrust: float = 30.0, duration: float = 10.0, *, yaw: float = 0.0,
                   position=(0.0, 0.0, 0.0)) -> Trajectory:
    """An exact reference: straight level cruise (:func:`cruise_at_thrust`) along heading ``yaw``
    [rad] from ``position`` (3,) [m] for ``duration`` [s] (2 knots; straight lines interpolate
    exactly)."""
    x0, u = cruise_at_thrust(vehicle, thrust)
    x0[:3] = position
    x0[3:7] = [0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0)]
    x1 = x0.copy()
    x1[:3] += duration * x0[9] * np.array([math.cos(yaw), math.sin(yaw), 0.0])
    return Trajectory([0.0, duration], [x0, x1], [u, u],
                      metadata={"kind": "plan", "maneuver": "cruise_trim", "thrust": float(thrust)})


def smooth_reference(vehicle, duration: float = 8.0, *, step: float = 0.002, knot_every: int = 5,
                     thrust=(20.0, 45.0), psi_amplitude: float = 0.12, phi_amplitude: float = 0.15) -> Trajectory:
    """An exact, time-varying reference: the open-loop response to smooth inputs.

    The thrust ramps from ``thrust[0]`` to ``thrust[1]`` [N] over 2 s; the thruster angles are
    servoed along sines (amplitudes [rad], 0.6 and 0.8 rad/s) by a joint PD whose torques are
    part of the recorded input, so ``(x, u)`` solve the dynamics (RK4 at ``step``, knots every
    ``knot_every`` steps; ``u`` is smooth, so ``Trajectory.input``'s linear interpolation
    reproduces it to ~1e-6).  The hull turns, pitches and climbs: a 3-D curving path.
    """
    x = vehicle.make_state(linear_velocity=(0.3, 0.0, 0.0))
    model, nq = vehicle.model, vehicle.nq
    ts, xs, us = [], [], []
    n = round(duration / step)
    for i in range(n + 1):
        t = i * step
        u = np.array([thrust[0] + (thrust[1] - thrust[0]) * min(t / 2.0, 1.0),
                      5.0 * (psi_amplitude * math.sin(0.6 * t) - x[7]) - x[15],
                      5.0 * (phi_amplitude * math.sin(0.8 * t) - x[8]) - x[16]])
        if i % knot_every == 0 or i == n:
            ts.append(t)
            xs.append(x.copy())
            us.append(u)
        q, v = _rk4(vehicle, model, x[:nq], x[nq:], u, step, None)
        x = np.concatenate([q, v])
    return Trajectory(ts, xs, us, metadata={"kind": "plan", "maneuver": "smooth_reference"})


# ---------------------------------------------------------------------------- metrics
def attitude_error(quat_ref: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """Angle [rad] of ``R_ref^T R`` for (x, y, z, w) quaternions, (4,) or (N, 4)."""
    quat_ref = np.asarray(quat_ref, dtype=float)
    quat = np.asarray(quat, dtype=float)
    dot = np.abs(np.sum(quat_ref * quat, axis=-1))
    return 2.0 * np.arccos(np.clip(dot / (np.linalg.norm(quat_ref, axis=-1) * np.linalg.norm(quat, axis=-1)),
                                   -1.0, 1.0))


@dataclass
class SimResult:
    """Outcome of :func:`simulate`.

    Attributes
    ----------
    status : "ok" or "diverged".
    message : why a run diverged ("" if ok).
    log : Trajectory (metadata kind "simulation", ``limits`` the plant's actuator limits,
        ``reference`` the reference's metadata): true states ``x`` and applied inputs ``u``
        at the control instants and the end; ``extra``: ``x_ref`` (N, 17), ``x_est`` (N, 17),
        ``u_cmd`` (N, 3), ``current`` (N, 3), ``ctrl_time`` (N,) [s], ``position_error`` (N,),
        ``attitude_error`` (N,), and ``info_<key>`` for numeric controller-info fields.
    metrics : dict (see the module docstring).
    realization : the per-seed draws (:meth:`Scenario.realize`).
    info : list of the controller's info dicts, one per control step.
    """

    status: str
    message: str
    log: Trajectory
    metrics: dict
    realization: dict
    info: list = field(default_factory=list)


def _numeric_info(infos: list) -> dict:
    keys = {}
    for d in infos:
        for k, val in d.items():
            if isinstance(val, (bool, int, float, np.integer, np.floating, np.bool_)):
                keys.setdefault(k, None)
    out = {}
    for k in keys:
        out["info_" + k] = np.array([float(d.get(k, np.nan)) if d.get(k) is not None else np.nan for d in infos])
    return out


def simulate(vehicle_plant, controller, reference: Trajectory, scenario: Scenario | None = None,
             duration: float | None = None, seed: int = 0, *, step: float = DEFAULT_STEP) -> SimResult:
    """Run ``controller`` on the plant built from ``vehicle_plant`` and ``scenario``.

    Parameters
    ----------
    vehicle_plant : Vehicle the truth plant is built from (the scenario's parameter mismatch
        is applied on top of it; the controller keeps whatever model it was built with).
    controller : object with ``__call__(t, x) -> u (3,)``, ``reset()``, ``dt``, ``info``,
        ``name``.
    reference : Trajectory; the run starts at ``reference.t0`` from ``x_ref(t0)`` (plus the
        scenario's initial offset) and errors are measured against it.
    scenario : Scenario (default nominal).
    duration : simulated time [s] (default: the reference's duration).
    seed : seed of all random draws.
    step : fine integration step [s] (shrunk to divide the control period).

    Returns
    -------
    SimResult (never raises for a diverging run).
    """
    scenario = SCENARIOS["nominal"] if scenario is None else scenario
    duration = reference.duration if duration is None else float(duration)
    if not math.isfinite(duration) or duration <= 0.0:
        raise ValueError(f"duration must be a positive number of seconds, got {duration}")
    dt_c = float(controller.dt)
    if not math.isfinite(dt_c) or dt_c <= 0.0:
        raise ValueError(f"controller.dt must be a positive number of seconds, got {controller.dt}")
    if not math.isfinite(step) or step <= 0.0:
        raise ValueError(f"step must be a positive number of seconds, got {step}")
    n_sub = max(1, math.ceil(dt_c / step - 1e-9))
    h = dt_c / n_sub
    n_ctrl = math.ceil(duration / dt_c - 1e-9)

    real = scenario.realize(seed)
    plant = scenario.plant(vehicle_plant, real)
    lim = plant.limits
    u_lo, u_hi = lim.u_lower, lim.u_upper
    a_lo, a_hi = [float(a) for a in lim.angle_lower], [float(a) for a in lim.angle_upper]
    rate = [float(r) for r in lim.rate]
    model, nq = plant.model, plant.nq
    ss = np.random.SeedSequence(int(seed)).spawn(5)
    rng_noise, rng_ou = np.random.default_rng(ss[3]), np.random.default_rng(ss[4])
    noise_std = None if scenario.noise_std is None else np.asarray(scenario.noise_std, dtype=float)
    cur0 = np.asarray(real["current"], dtype=float)
    ou = np.zeros(3)
    ou_decay = math.exp(-dt_c / scenario.current_ou_tau)
    ou_gain = scenario.current_ou_sigma * math.sqrt(1.0 - ou_decay ** 2)
    threshold = scenario.divergence_threshold

    t0 = reference.t0
    x = plant.integrate(reference.state(t0), np.asarray(real["initial_offset"]))
    q, v = x[:nq].copy(), x[nq:].copy()
    controller.reset()

    n_log = n_ctrl + 1
    log_t = np.empty(n_log)
    log_x = np.empty((n_log, 17))
    log_xr = np.empty((n_log, 17))
    log_xe = np.empty((n_log, 17))
    log_uc = np.empty((n_log, 3))
    log_ua = np.empty((n_log, 3))
    log_cur = np.empty((n_log, 3))
    log_ct = np.full(n_log, np.nan)
    infos: list = []
    status, message = "ok", ""
    stop_steps = clamp_steps = 0
    fine_steps = 0
    u_app = np.zeros(3)
    wall0 = time.perf_counter()
    i = 0
    for i in range(n_ctrl + 1):
        t = t0 + i * dt_c
        x = np.concatenate([q, v])
        x_ref = reference.state(t)
        log_t[i], log_x[i], log_xr[i] = t, x, x_ref
        current = cur0 + ou
        log_cur[i] = current
        err = math.dist(x[:3], x_ref[:3])
        if not math.isfinite(err) or err > threshold:
            status = "diverged"
            message = (f"position error {err:.3g} m > {threshold} m at t = {t:.3f} s" if math.isfinite(err)
                       else f"non-finite state at t = {t:.3f} s")
            log_xe[i], log_uc[i], log_ua[i] = x, u_app, u_app
            break
        if i == n_ctrl:  # the final state: no new command
            log_xe[i], log_uc[i], log_ua[i] = x, u_app, u_app
            break
        if noise_std is not None:
            x_est = plant.integrate(x, noise_std * rng_noise.standard_normal(16))
        else:
            x_est = x
        tic = time.perf_counter()
        u_cmd = controller(t, x_est)
        log_ct[i] = time.perf_counter() - tic
        infos.append(dict(getattr(controller, "info", {}) or {}))
        u_cmd = np.asarray(u_cmd, dtype=float)
        if u_cmd.shape != (3,) or not np.all(np.isfinite(u_cmd)):
            status, message = "diverged", f"controller returned {u_cmd!r} at t = {t:.3f} s"
            log_xe[i], log_uc[i], log_ua[i] = x_est, np.full(3, np.nan), u_app
            break
        u_app = np.minimum(np.maximum(u_cmd, u_lo), u_hi)
        log_xe[i], log_uc[i], log_ua[i] = x_est, u_cmd, u_app
        cur_arg = current if current.any() else None
        try:
            for _ in range(n_sub):
                q, v = _rk4(plant, model, q, v, u_app, h, cur_arg)
                fine_steps += 1
                hit = clamped = False
                for j in (0, 1):
                    ang, w = q[7 + j], v[6 + j]
                    if ang > a_hi[j]:
                        q[7 + j], hit = a_hi[j], True
                        if w > 0.0:
                            v[6 + j] = w = 0.0
                    elif ang < a_lo[j]:
                        q[7 + j], hit = a_lo[j], True
                        if w < 0.0:
                            v[6 + j] = w = 0.0
                    if w > rate[j]:
                        v[6 + j], clamped = rate[j], True
                    elif w < -rate[j]:
                        v[6 + j], clamped = -rate[j], True
                stop_steps += hit
                clamp_steps += clamped
        except (RuntimeError, ValueError, FloatingPointError) as exc:
            status, message = "diverged", f"dynamics failed at t = {t:.3f} s: {exc}"
            q = np.full(nq, np.nan)
        qn = math.sqrt(q[3] * q[3] + q[4] * q[4] + q[5] * q[5] + q[6] * q[6])
        if not math.isfinite(qn) or not math.isfinite(float(v @ v)):
            if status == "ok":
                status, message = "diverged", f"non-finite state after t = {t:.3f} s"
            break  # row i holds the last finite state
        q[3:7] /= qn
        if ou_gain > 0.0:
            ou = ou_decay * ou + ou_gain * np.array([*rng_ou.standard_normal(2), 0.0])
    wall = time.perf_counter() - wall0
    n_valid = i + 1
    sl = slice(0, n_valid)
    t_log, x_log, xr_log = log_t[sl], log_x[sl], log_xr[sl]
    pos_err = np.linalg.norm(x_log[:, :3] - xr_log[:, :3], axis=1)
    att_err = attitude_error(xr_log[:, 3:7], x_log[:, 3:7])
    ua, uc = log_ua[sl], log_uc[sl]
    ctrl_t = log_ct[sl]
    ctrl_t = ctrl_t[np.isfinite(ctrl_t)]
    f_app = ua[:-1, 0] if n_valid > 1 else np.zeros(0)
    excess = np.abs(np.nan_to_num(uc[:-1] - ua[:-1])) if n_valid > 1 else np.zeros((0, 3))
    sim_time = float(t_log[-1] - t0)
    tf_idx = np.flatnonzero(t_log >= reference.tf - 1e-9)
    metrics = {
        "status": status,
        "controller": getattr(controller, "name", type(controller).__name__),
        "simulated_time": sim_time,
        "rms_position_error": float(np.sqrt(np.mean(pos_err ** 2))),
        "final_position_error": float(pos_err[-1]),
        "max_position_error": float(pos_err.max()),
        "position_error_at_tf": float(pos_err[tf_idx[0]]) if tf_idx.size else None,
        "worst_attitude_error": float(att_err.max()),
        "final_attitude_error": float(att_err[-1]),
        "thrust_energy": float(np.sum(f_app ** 2) * dt_c),
        "thrust_impulse": float(np.sum(np.abs(f_app)) * dt_c),
        "saturated_fraction": float(np.mean(np.any(excess > 1e-12, axis=1))) if excess.size else 0.0,
        "max_command_excess": excess.max(axis=0).tolist() if excess.size else [0.0, 0.0, 0.0],
        "angle_stop_fraction": stop_steps / fine_steps if fine_steps else 0.0,
        "rate_clamp_fraction": clamp_steps / fine_steps if fine_steps else 0.0,
        "controller_time_median_ms": float(np.median(ctrl_t) * 1e3) if ctrl_t.size else None,
        "controller_time_p99_ms": float(np.percentile(ctrl_t, 99) * 1e3) if ctrl_t.size else None,
        "wall_time": wall,
        "real_time_factor": sim_time / wall if wall > 0 else None,
        "fine_step": h,
        "control_period": dt_c,
    }
    extra = {"x_ref": xr_log, "x_est": log_xe[sl], "u_cmd": uc, "current": log_cur[sl],
             "ctrl_time": log_ct[sl], "position_error": pos_err, "attitude_error": att_err}
    extra.update(_numeric_info(infos[:n_valid]) if infos else {})
    for k in list(extra):
        if k.startswith("info_") and extra[k].shape[0] != n_valid:
            extra[k] = np.concatenate([extra[k], np.full(n_valid - extra[k].shape[0], np.nan)])
    meta = {"kind": "simulation", "status": status, "message": message, "controller": metrics["controller"],
            "scenario": scenario.to_dict(), "realization": real, "metrics": metrics,
            "reference": dict(reference.metadata), "seed": int(seed),
            "limits": lim.to_dict()}
    if n_valid < 2:  # a Trajectory needs two knots; repeat the only one a hair later
        t_log = np.array([t_log[0], t_log[0] + 1e-9])
        x_log = np.repeat(x_log[:1], 2, axis=0)
        ua = np.repeat(ua[:1], 2, axis=0)
        extra = {k: np.repeat(val[:1], 2, axis=0) for k, val in extra.items()}
    log = Trajectory(t_log, x_log, np.nan_to_num(ua), metadata=meta, extra=extra)
    return SimResult(status=status, message=message, log=log, metrics=metrics, realization=real, info=infos)
