"""Disturbances of a closed-loop run: :class:`Scenario`, the built-in :data:`SCENARIOS`, and
the current that a scenario makes (:class:`CurrentProcess`).

Every random draw comes from ``numpy.random.SeedSequence(seed)``, one independent child
stream per kind (parameters, current direction, initial offset, estimate noise, the
slowly varying current), so a seed reproduces a run exactly and adding a kind of
disturbance does not change the draws of the others.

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
  N(0, diag(initial_offset_std^2))`` (body-frame tangent of the reference's start), then
  the world-frame offset ``initial_world_offset = (forward, left, up, yaw)`` in the heading
  frame of the reference's start (world z up, x the horizontal projection of the hull's
  nose): the position moves by ``R_h (forward, left, up)``, the attitude turns by ``yaw``
  about the world vertical (:meth:`Scenario.initial_state`);
* thruster degradation: ``thrust_limit_schedule = ((t, f_max), ...)``, from ``t`` [s] after
  the run's start on, the plant's thrust is limited to ``|f| <= f_max`` [N] (intersected
  with the vehicle's limits; :meth:`Scenario.thrust_limit`).  The controllers are not told,
  unless ``thrust_limit_reported``: then the loop hands the plant's input box to every
  controller with ``set_input_limits(u_lower, u_upper)`` whenever it changes (a thruster
  drive that reports its derating; :func:`deepleng_ctrl.sim.loop.simulate`).
* buoyancy surplus: with ``buoyancy_surplus = s > 0`` the plant's buoyancy is multiplied by
  ``1 + U[-s, s]`` (a fraction of the weight for the neutral default), on top of
  ``buoyancy_scale``;
* CG shift: with ``com_shift_max = d > 0`` the hull's CG moves by ``U[-d, d]`` along the
  hull's x axis (on top of ``com_shift``);
* sensors: ``"state"`` (the exact state plus optional ``noise_std``) or ``"navigation"``
  (:class:`~deepleng_ctrl.sim.sensors.NavigationSensors` with ``sensor_config`` and the
  navigation filter, started at ``integrate(x(t0), N(0, diag(estimate_error_std^2)))``);
  ``estimator`` configures that filter (:class:`~deepleng_ctrl.estimation.ekf.FilterConfig`).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from ..checks import check_integer, check_positive
from ..estimation.ekf import FilterConfig
from ..planning.maneuvers import check_thrust_schedule, thrust_limit_at
from .sensors import SensorConfig

__all__ = ["DEFAULT_NOISE_STD", "EUROPA_ESTIMATE_ERROR_STD", "SCENARIOS", "SENSOR_MODES", "Scenario", "CurrentProcess", "get_scenario", "run_streams"]

# the order of the child streams of SeedSequence(seed); never reorder (it would change every run)
_STREAMS = ("parameters", "current", "offset", "noise", "current_ou",
            # issue 10 (estimation): the navigation sensors, the initial estimate error, the
            # buoyancy surplus and the CG shift
            "imu", "dvl", "depth", "usbl", "encoders", "estimate", "buoyancy", "com_shift")
SENSOR_MODES = ("state", "navigation")


def run_streams(seed: int) -> dict:
    """The independent random generators of one run, by kind (see the module docstring);
    ``seed`` an integer >= 0 (ValueError naming it otherwise)."""
    children = np.random.SeedSequence(check_integer(seed, "seed", 0)).spawn(len(_STREAMS))
    return {name: np.random.default_rng(child) for name, child in zip(_STREAMS, children)}


# state-estimate noise (tangent chart): position 2 cm, attitude 0.01 rad, thruster angles
# 0.005 rad, linear velocity 0.02 m/s, angular velocity 0.01 rad/s, thruster rates 0.02 rad/s
DEFAULT_NOISE_STD = np.array([0.02, 0.02, 0.02, 0.01, 0.01, 0.01, 0.005, 0.005,
                              0.02, 0.02, 0.02, 0.01, 0.01, 0.01, 0.02, 0.02])


# initial estimate error of the europa scenario (tangent chart): 0.3 m, 2 deg, thruster
# angles 0.01 rad, 0.05 m/s, 0.01 rad/s, thruster rates 0.02 rad/s
EUROPA_ESTIMATE_ERROR_STD = (0.3, 0.3, 0.3) + (math.radians(2.0),) * 3 + (0.01, 0.01, 0.05, 0.05, 0.05) + (
    0.01,) * 3 + (0.02, 0.02)


def _config(value, cls, name):
    """A config dataclass from itself, a dict (as ``to_dict``/JSON give it back) or None."""
    if value is None or isinstance(value, cls):
        return value
    if isinstance(value, dict):
        try:
            return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in value.items()})
        except TypeError as exc:
            raise ValueError(f"Scenario.{name} is malformed: {exc}") from exc
    raise ValueError(f"Scenario.{name} must be a {cls.__name__}, a dict or None, got {type(value).__name__}")


def _heading_frame(quat) -> np.ndarray:
    """(3, 3) world-from-heading rotation: z world up, x the horizontal projection of the
    body x axis of ``quat`` (x, y, z, w) (world x if the nose points straight up or down)."""
    x, y, z, w = (float(c) for c in quat)
    nose = np.array([1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + w * z)])  # first column of R, (x, y)
    n = math.hypot(*nose)
    c, s = (nose / n) if n > 1e-9 else (1.0, 0.0)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _quat_yaw(quat, yaw: float) -> np.ndarray:
    """``quat`` (x, y, z, w) turned by ``yaw`` [rad] about the world z axis (left-multiplied)."""
    x, y, z, w = (float(c) for c in quat)
    cz, sz = math.cos(0.5 * yaw), math.sin(0.5 * yaw)  # q_z = (0, 0, sz, cz)
    out = np.array([cz * x - sz * y, cz * y + sz * x, cz * z + sz * w, cz * w - sz * z])
    return out / np.linalg.norm(out)


def _vec(value, n, name):
    if value is None:
        return None
    arr = np.asarray(value, dtype=float)
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"Scenario.{name} must be {n} finite numbers, got {value}")
    return arr


#: Scenario's vector fields: (name, length, a standard deviation that must be >= 0)
_VECTOR_FIELDS = (("current", 3, False), ("com_shift", 3, False), ("noise_std", 16, True),
                  ("initial_offset", 16, False), ("initial_offset_std", 16, True),
                  ("initial_world_offset", 4, False), ("estimate_error_std", 16, True))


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
    initial_world_offset : (4,) ``(forward, left, up)`` [m] and ``yaw`` [rad] in the
        heading frame of the reference's start (see the module docstring), or None.
    thrust_limit_schedule : ``((t, f_max), ...)`` times [s] after the start (increasing)
        and thrust limits ``|f| <= f_max`` [N] from then on, or None.
    thrust_limit_reported : the controllers are told the limit in force (module docstring).
    divergence_threshold : position error [m] that ends a run as diverged.
    buoyancy_surplus : half-width of the uniform buoyancy surplus draw (fraction, 0 = none).
    com_shift_max : half-width [m] of the uniform CG shift draw along the hull x axis.
    sensors : ``"state"`` or ``"navigation"`` (module docstring).
    sensor_config : SensorConfig (or its dict) of the navigation sensors (None = defaults;
        only with ``sensors = "navigation"``, ValueError otherwise).
    estimate_error_std : (16,) std of the filter's initial state error (None = 1e-3 floor).
    estimator : FilterConfig (or its dict) of the navigation filter (None = defaults).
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
    initial_world_offset: tuple | None = None
    thrust_limit_schedule: tuple | None = None
    thrust_limit_reported: bool = False
    divergence_threshold: float = 5.0
    buoyancy_surplus: float = 0.0
    com_shift_max: float = 0.0
    sensors: str = "state"
    sensor_config: SensorConfig | None = None
    estimate_error_std: tuple | None = None
    estimator: FilterConfig | None = None

    def __post_init__(self):
        if self.sensors not in SENSOR_MODES:
            raise ValueError(f"Scenario.sensors must be one of {SENSOR_MODES}, got {self.sensors!r}")
        object.__setattr__(self, "sensor_config", _config(self.sensor_config, SensorConfig, "sensor_config"))
        if self.sensor_config is not None and self.sensors != "navigation":
            raise ValueError("Scenario.sensor_config configures the navigation sensors: it needs sensors = "
                             f"'navigation' (got sensors = {self.sensors!r}, which would ignore it)")
        object.__setattr__(self, "estimator", _config(self.estimator, FilterConfig, "estimator"))
        # one canonical form, ((t, f), ...), however it was given (a JSON list of lists included)
        object.__setattr__(self, "thrust_limit_schedule",
                           check_thrust_schedule(self.thrust_limit_schedule, "Scenario.thrust_limit_schedule"))
        if not isinstance(self.thrust_limit_reported, (bool, np.bool_)):
            raise ValueError(f"Scenario.thrust_limit_reported must be true or false, got {self.thrust_limit_reported!r}")
        object.__setattr__(self, "thrust_limit_reported", bool(self.thrust_limit_reported))
        for name in ("current_speed", "current_ou_sigma", "mismatch", "buoyancy_surplus", "com_shift_max"):
            val = float(getattr(self, name))
            if not math.isfinite(val) or val < 0.0:
                raise ValueError(f"Scenario.{name} must be >= 0, got {val}")
        for name in ("current_ou_tau", "added_mass_scale", "damping_scale", "buoyancy_scale",
                     "divergence_threshold"):
            val = float(getattr(self, name))
            if not math.isfinite(val) or val <= 0.0:
                raise ValueError(f"Scenario.{name} must be > 0, got {val}")
        if self.buoyancy_surplus >= 1.0:
            raise ValueError(f"Scenario.buoyancy_surplus must be below 1, got {self.buoyancy_surplus}")
        if self.mismatch >= 1.0:
            raise ValueError(f"Scenario.mismatch must be below 1 (scales stay positive), got {self.mismatch}")
        if self.fluid_density is not None:
            object.__setattr__(self, "fluid_density",
                               check_positive(self.fluid_density, "Scenario.fluid_density", "kg/m^3"))
        # the vector fields: checked, and kept in one canonical form, tuples, however they were
        # given (the JSON lists of to_dict() included): Scenario(**s.to_dict()) == s, hashable
        for name, n, is_std in _VECTOR_FIELDS:
            arr = _vec(getattr(self, name), n, name)
            if arr is not None:
                if is_std and np.any(arr < 0):
                    raise ValueError(f"Scenario.{name} must be >= 0")
                object.__setattr__(self, name, tuple(float(v) for v in arr))

    def to_dict(self) -> dict:
        """JSON-ready fields (``Scenario(**d)`` rebuilds it, lists as tuples)."""
        def plain(v):
            if isinstance(v, dict):
                return {k: plain(x) for k, x in v.items()}
            if isinstance(v, (tuple, list, np.ndarray)):
                return [plain(e) for e in v]
            return float(v) if isinstance(v, np.floating) else v
        return {k: plain(v) for k, v in asdict(self).items()}

    def initial_state(self, vehicle, x_ref0, realization: dict) -> np.ndarray:
        """The run's start state (17,): ``integrate(x_ref0, realization["initial_offset"])``,
        then :attr:`initial_world_offset` applied in the heading frame of ``x_ref0`` (the
        world z axis, so "up" and "left" keep their world meaning for any start pose)."""
        x0 = vehicle.integrate(np.asarray(x_ref0, dtype=float), np.asarray(realization["initial_offset"], dtype=float))
        if self.initial_world_offset is not None:
            off = np.asarray(self.initial_world_offset, dtype=float)
            frame = _heading_frame(np.asarray(x_ref0, dtype=float)[3:7])
            x0[:3] += frame @ off[:3]
            x0[3:7] = _quat_yaw(x0[3:7], float(off[3]))
        return x0

    def thrust_limit(self, t_rel: float) -> float | None:
        """The scheduled thrust limit [N] at ``t_rel`` [s] after the start (None: the vehicle's)."""
        return thrust_limit_at(self.thrust_limit_schedule, t_rel)

    @property
    def is_random(self) -> bool:
        """Whether a run of this scenario depends on its seed: :meth:`realize` draws something
        (parameters, current, offsets, buoyancy, CG shift, estimate error) or the run does
        (the OU current, noise on the state, navigation sensors).  A deterministic scenario
        needs one seed."""
        return bool(self.mismatch > 0 or self.current_speed > 0 or self.current_ou_sigma > 0
                    or self.noise_std is not None or self.initial_offset_std is not None
                    or self.buoyancy_surplus > 0 or self.com_shift_max > 0 or self.estimate_error_std is not None
                    or self.sensors != "state")

    def realize(self, seed: int = 0) -> dict:
        """The per-seed draws: ``added_mass_scale``, ``damping_scale``, ``current`` (3,),
        ``initial_offset`` (16,) (plain floats/lists, JSON-ready)."""
        rngs = run_streams(seed)
        rng_param, rng_current, rng_offset = rngs["parameters"], rngs["current"], rngs["offset"]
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
        out = {"seed": int(seed), "added_mass_scale": am, "damping_scale": dmp, "current": cur.tolist(),
               "initial_offset": off.tolist()}
        # the draws of issue 10 only appear where a scenario uses them (older results unchanged)
        if self.buoyancy_surplus > 0.0:
            out["buoyancy_scale"] = self.buoyancy_scale * (
                1.0 + float(rngs["buoyancy"].uniform(-self.buoyancy_surplus, self.buoyancy_surplus)))
        if self.com_shift_max > 0.0:
            shift = np.zeros(3) if self.com_shift is None else np.array(self.com_shift, dtype=float)
            shift[0] += float(rngs["com_shift"].uniform(-self.com_shift_max, self.com_shift_max))
            out["com_shift"] = shift.tolist()
        if self.estimate_error_std is not None:
            out["estimate_error"] = (rngs["estimate"].normal(0.0, 1.0, 16)
                                     * np.asarray(self.estimate_error_std)).tolist()
        return out

    def truth_parameters(self, realization: dict, nominal_density: float | None = None) -> np.ndarray:
        """(4,) the plant's ``theta`` (:data:`~deepleng_ctrl.model.parameters.PARAMETER_NAMES`
        and the CG offset): log added-mass scale, log damping scale, buoyancy surplus (relative
        to the nominal) and the hull CG shift along the hull x axis [m].

        The buoyancy is ``rho g V`` times the buoyancy scale, so a plant :attr:`fluid_density`
        enters the surplus as ``scale * rho / rho_nominal - 1``: ``nominal_density`` [kg/m^3]
        is then required (the vehicle's ``hydro.fluid_density``; ValueError without it)."""
        shift = realization.get("com_shift", self.com_shift)
        buoyancy = float(realization.get("buoyancy_scale", self.buoyancy_scale))
        if self.fluid_density is not None:
            if nominal_density is None:
                raise ValueError(f"Scenario {self.name!r} sets fluid_density: truth_parameters needs the vehicle's "
                                 f"nominal_density [kg/m^3]")
            buoyancy *= float(self.fluid_density) / check_positive(nominal_density, "nominal_density", "kg/m^3")
        return np.array([math.log(realization["added_mass_scale"]), math.log(realization["damping_scale"]),
                         buoyancy - 1.0, 0.0 if shift is None else float(shift[0])])

    def plant(self, vehicle, realization: dict):
        """The truth vehicle for a realization (the nominal one if nothing is changed)."""
        am, dmp = realization["added_mass_scale"], realization["damping_scale"]
        buoy = realization.get("buoyancy_scale", self.buoyancy_scale)
        shift = realization.get("com_shift", self.com_shift)
        if am == 1.0 and dmp == 1.0 and buoy == 1.0 and self.fluid_density is None and shift is None:
            return vehicle
        return vehicle.modified(added_mass_scale=am, damping_scale=dmp, buoyancy_scale=buoy,
                                fluid_density=self.fluid_density, com_shift=shift)


# europa's disturbances, sensors and estimate error, and the recovery start (below), each
# written once: the scenarios that combine them share these
_EUROPA = dict(mismatch=0.5, buoyancy_surplus=0.005, com_shift_max=0.003, current_speed=0.1, current_ou_sigma=0.02,
               current_ou_tau=30.0, sensors="navigation", estimate_error_std=EUROPA_ESTIMATE_ERROR_STD)
_RECOVERY_START = dict(initial_offset=(0.0,) * 8 + (-0.3,) + (0.0,) * 7,
                       initial_world_offset=(0.0, 1.5, -1.0, math.radians(25.0)))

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
    # issue 10: the ocean under the ice. Added mass and damping each x U[0.5, 1.5], buoyancy
    # surplus U[-0.5 %, 0.5 %] of the weight, CG up to 3 mm along the hull, 0.1 m/s current in a
    # random horizontal direction plus the slowly varying part, navigation sensors and filter
    "europa": Scenario("europa", **_EUROPA),
    # a constant 0.1 m/s current in a random horizontal direction, exact state
    "current_steady": Scenario("current_steady", current_speed=0.1),
    # recovery: 1.5 m to the left of the start's heading, 1 m deeper, the nose turned 25 deg
    # further left (away from the path), 0.3 m/s slower along the body x axis
    "recovery": Scenario("recovery", **_RECOVERY_START),
    # the thruster loses authority: |f| <= 45 N from 5 s after the start (the plan and the
    # trackers are not told)
    "thruster_degraded": Scenario("thruster_degraded", thrust_limit_schedule=((5.0, 45.0),)),
    # the same two with the combined scenario's random mismatch and current (seeds matter)
    "recovery_combined": Scenario("recovery_combined", mismatch=0.3, current_speed=0.1, **_RECOVERY_START),
    # recovery under the ice: the recovery start with everything of europa (the filter starts at
    # the true, off-plan state plus europa's estimate error): a vehicle really off its plan while
    # its navigation is still unsure of where it is
    "recovery_europa": Scenario("recovery_europa", **_EUROPA, **_RECOVERY_START),
    "thruster_degraded_combined": Scenario("thruster_degraded_combined", mismatch=0.3, current_speed=0.1,
                                           thrust_limit_schedule=((5.0, 45.0),)),
    # the same degradation, reported by the thruster's drive: the trackers that can use an
    # input box (the QP tracker, the NMPC) are told the limit in force
    "thruster_degraded_reported": Scenario("thruster_degraded_reported", thrust_limit_schedule=((5.0, 45.0),),
                                           thrust_limit_reported=True),
    "thruster_degraded_reported_combined": Scenario("thruster_degraded_reported_combined", mismatch=0.3,
                                                    current_speed=0.1, thrust_limit_schedule=((5.0, 45.0),),
                                                    thrust_limit_reported=True),
}


def get_scenario(name: str) -> Scenario:
    """A predefined scenario by name (see :data:`SCENARIOS`)."""
    try:
        return SCENARIOS[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; choose from {sorted(SCENARIOS)}") from None


class CurrentProcess:
    """The world-frame current of a run: a constant part plus a horizontal Ornstein-Uhlenbeck
    part, advanced once per control period ``dt`` [s] and held in between.

    ``ou_{k+1} = a ou_k + sigma sqrt(1 - a^2) n_k``, ``a = exp(-dt / tau)``, ``n_k ~ N(0, I_2)``:
    the exact discretization of an OU process with stationary std ``sigma`` [m/s] and
    correlation time ``tau`` [s], started at 0.
    """

    def __init__(self, constant, sigma: float, tau: float, dt: float, rng: np.random.Generator):
        self.constant = np.asarray(constant, dtype=float)
        self._ou = np.zeros(3)
        self._decay = math.exp(-dt / tau)
        self._gain = sigma * math.sqrt(1.0 - self._decay ** 2)
        self._rng = rng

    def value(self) -> np.ndarray:
        """(3,) current [m/s] in the world frame now."""
        return self.constant + self._ou

    def advance(self) -> None:
        """Move the slowly varying part on by one control period."""
        if self._gain > 0.0:
            self._ou = self._decay * self._ou + self._gain * np.array([*self._rng.standard_normal(2), 0.0])
