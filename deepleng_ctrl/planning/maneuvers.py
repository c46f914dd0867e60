"""Maneuvers as data: start, goal, limits, knots, time-step range, cost weights, box.

A :class:`Maneuver` is everything the planner (:mod:`deepleng_ctrl.planning.planner`) needs besides
the vehicle: it is the paper's optimization problem (Rust et al., "AUV trajectory
optimization with hydrodynamic forces for Icy Moon Exploration", eqs. costs, ulimits,
hlimit, psi-phid and the boundary conditions) with the numbers filled in.

Built-in maneuvers (the paper's three case studies, Results section)
--------------------------------------------------------------------
All three default to 40 knots and the trapezoidal scheme (converges in the fewest
iterations here and is second order; ``implicit_euler`` is the paper's).

``pole_balancing``
    From straight level cruise (1 m/s) swing the hull up to 90 deg nose-up and hold it.
    The vehicle is neutrally buoyant with its CG 10 mm below the CB, so at 90 deg the
    restoring moment ``W * BG = 11.4 N m`` has to be countered by tilting the thrust
    (``asin(W BG / (f 1.325 m))``, 7 deg at 70 N).  Thrust along the hull axis also pushes
    the vehicle along it, so there is no equilibrium at rest at 90 deg: "hold" means ending
    in a steady nose-up climb (final acceleration zero, final velocity free).  Its
    tracking reference keeps 0.7 of the thruster angle limits (``angle_margin``).
``quarter_helix``
    A 90 deg left turn (heading +x to +y) of radius 10 m with a 3 m descent, from and to
    straight level cruise at 1 m/s, so that quarters concatenate (:func:`concatenate_quarters`).
``steep_elevation``
    A monotonic 5 m climb from rest (z never decreases from knot to knot) with the hull
    origin kept inside a +-3 m box in x and y (the hull is 3 m long), ending at z = 5 m in a
    steady tail-first climb (stern up, reverse thrust; see :func:`steep_elevation` for why
    tail-first), slowly and with the thruster pitch kept off its bound (its weights).
``steep_elevation_rest``
    The same climb rest to rest, not monotonic (it overshoots 0.3-0.8 m and sinks back):
    far easier to track under model mismatch (see :func:`steep_elevation`); its tracking
    reference keeps 0.7 of the thruster angle limits.
``steep_elevation_fast``
    The monotonic climb with the seed paper's time-optimal cost (the former weights of
    ``steep_elevation``): about 12.2 s, thruster pitch on its planned bound most of the climb.

Maneuvers also load from TOML files (:func:`load_maneuver` with a ``.toml`` path; the format
is in ``docs/planning.md`` and ``examples/maneuver_example.toml``).  Unknown keys, missing
required keys, wrong shapes, NaN and non-unit quaternions raise ``ValueError`` naming the key.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np
import pinocchio as pin

from ..rotations import rpy_to_quat
from ..checks import check_integer, check_number, check_positive

__all__ = [
    "BUILTIN_MANEUVERS",
    "INITIAL_GUESSES",
    "SCHEMES",
    "Goal",
    "Maneuver",
    "ManeuverLimits",
    "Weights",
    "concatenate_quarters",
    "cruise_trim",
    "load_maneuver",
    "maneuver_from_dict",
    "pole_balancing",
    "quarter_helix",
    "steep_elevation",
    "steep_elevation_fast",
    "steep_elevation_rest",
    "check_thrust_schedule",
    "thrust_limit_at",
]

SCHEMES = ("implicit_euler", "trapezoidal")
INITIAL_GUESSES = ("interpolate", "tail_first")
_QUAT_TOL = 1e-6


# ---------------------------------------------------------------------------- validators
def _vec(value, n: int, name: str, *, allow_inf: bool = False) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be {n} numbers, got {value!r}") from exc
    if arr.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got shape {arr.shape}: {value!r}")
    if np.any(np.isnan(arr)) or (not allow_inf and not np.all(np.isfinite(arr))):
        raise ValueError(f"{name} must be finite numbers (no NaN{'' if allow_inf else '/inf'}), got {arr}")
    arr.setflags(write=False)
    return arr


def check_thrust_schedule(value, what: str = "thrust_schedule"):
    """A degraded thruster's limit schedule ``((t, f_max), ...)`` as a tuple of float pairs.

    From ``t`` [s] after the start on (times >= 0, strictly increasing), the thrust is
    limited to ``|f| <= f_max`` [N] (> 0), intersected with the other thrust limits.
    None passes through.  Raises ValueError naming ``what`` for anything else.
    """
    if value is None:
        return None
    try:
        pairs = tuple((float(t), float(f)) for t, f in value)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be (time [s], thrust [N]) pairs, got {value!r}") from None
    times = [t for t, _ in pairs]
    if not pairs or any(not (math.isfinite(t) and t >= 0.0) for t in times) or times != sorted(set(times)):
        raise ValueError(f"{what} needs strictly increasing times >= 0 [s], got {value!r}")
    if any(not (math.isfinite(f) and f > 0.0) for _, f in pairs):
        raise ValueError(f"{what} thrust limits must be > 0 [N], got {value!r}")
    return pairs


def thrust_limit_at(schedule, t_rel: float) -> float | None:
    """The limit [N] of a validated ``schedule`` in force at ``t_rel`` [s] after the start
    (None before its first time, or for no schedule)."""
    out = None
    for t, f in schedule or ():
        if t_rel >= t - 1e-9:
            out = f
    return out


def _quat(value, name: str) -> np.ndarray:
    q = _vec(value, 4, name).copy()
    n = float(np.linalg.norm(q))
    if abs(n - 1.0) > _QUAT_TOL:
        raise ValueError(f"{name} (x, y, z, w) must be a unit quaternion, got norm {n:.9g}")
    q /= n
    q.setflags(write=False)
    return q


def _scalar(value, name: str, *, positive: bool = False, nonnegative: bool = False) -> float:
    if positive or nonnegative:
        return check_positive(value, name, allow_zero=nonnegative)
    return check_number(value, name)


#: The state fields a start or a goal may fix, with their slices of the (17,) state (the
#: orientation, a quaternion, apart): one table for the goal's checks, the TOML loader, the
#: planner's bounds, initial guess, final trim and validation.
STATE_FIELDS = (("position", slice(0, 3)), ("thruster", slice(7, 9)), ("linear_velocity", slice(9, 12)),
                ("angular_velocity", slice(12, 15)), ("thruster_rates", slice(15, 17)))


def _width(sl: slice) -> int:
    return sl.stop - sl.start


# ---------------------------------------------------------------------------- data classes
@dataclass(frozen=True, eq=False)
class Goal:
    """Final-knot conditions; ``None`` = free.  SI units, body-frame velocities.

    Attributes
    ----------
    position : (3,) final hull position in the world frame [m] or None.
    quaternion : (4,) final orientation (x, y, z, w) of R_WB or None.
    thruster : (2,) final thruster angles (psi, phi) [rad] or None.
    linear_velocity : (3,) final v_B [m/s] or None.
    angular_velocity : (3,) final w_B [rad/s] or None.
    thruster_rates : (2,) final (psi_dot, phi_dot) [rad/s] or None.
    height : final world z [m] or None; only with ``position=None`` (the final x and y are
        then free, e.g. a climb that ends anywhere inside its box).
    trim : final generalized acceleration zero (the maneuver ends in a steady motion that
        :class:`~deepleng_ctrl.trajectory.Trajectory` continues after its end).
    """

    position: np.ndarray | None = None
    quaternion: np.ndarray | None = None
    thruster: np.ndarray | None = None
    linear_velocity: np.ndarray | None = None
    angular_velocity: np.ndarray | None = None
    thruster_rates: np.ndarray | None = None
    trim: bool = True
    height: float | None = None

    def __post_init__(self):
        if self.height is not None:
            if self.position is not None:
                raise ValueError("goal.height fixes the final z when goal.position is free: give one, not both")
            object.__setattr__(self, "height", _scalar(self.height, "goal.height"))
        for name, sl in STATE_FIELDS:
            val = getattr(self, name)
            if val is not None:
                object.__setattr__(self, name, _vec(val, _width(sl), f"goal.{name}"))
        if self.quaternion is not None:
            object.__setattr__(self, "quaternion", _quat(self.quaternion, "goal.quaternion"))
        if not isinstance(self.trim, (bool, np.bool_)):
            raise ValueError(f"goal.trim must be true or false, got {self.trim!r}")
        object.__setattr__(self, "trim", bool(self.trim))

    def fixed_values(self) -> list:
        """``(name, slice of the state, value)`` of every fixed field of :data:`STATE_FIELDS`
        (the quaternion and ``height`` apart)."""
        return [(name, sl, val) for name, sl in STATE_FIELDS if (val := getattr(self, name)) is not None]

    def tangent_mask(self) -> np.ndarray:
        """(16,) bool: which tangent coordinates of the final state are fixed (orientation
        as its 3 rotation coordinates)."""
        m = np.zeros(16, dtype=bool)
        m[0:3] = self.position is not None
        m[2] |= self.height is not None
        m[3:6] = self.quaternion is not None
        m[6:8] = self.thruster is not None
        m[8:11] = self.linear_velocity is not None
        m[11:14] = self.angular_velocity is not None
        m[14:16] = self.thruster_rates is not None
        return m


@dataclass(frozen=True, eq=False)
class Weights:
    """Cost weights (see :mod:`deepleng_ctrl.planning.planner` for the cost).

    Attributes
    ----------
    position : weight on |p_k - target|^2, averaged over the knots [1/m^2].
    input : (3,) weights on f^2, tau_psi^2, tau_phi^2, averaged over the knots [1/N^2, 1/(N m)^2].
    input_rate : (3,) weights on the knot-to-knot change (u_{k+1} - u_k)^2, averaged.
    duration : weight on the duration squared (T h)^2 [1/s^2].
    thruster_rate : (2,) weights on psi_dot^2, phi_dot^2, averaged over the knots [s^2/rad^2].
    thruster_angle : (2,) weights on psi^2, phi^2, averaged over the knots [1/rad^2] (default
        0: the paper's cost).  Minimizing thrust alone puts the thruster on its angle bound
        wherever a moment is needed (the largest lever per newton); this term trades a little
        thrust for angle, which leaves the trackers pitch authority.
    final_position : weight on |p_{N-1} - target|^2, the final knot only [1/m^2] (default
        0: the paper's cost).  ``position`` averages over all knots and so rewards hurrying
        towards the target; this term rewards ending at it (with ``position = 0``: the
        smallest final miss of a soft goal, as :mod:`deepleng_ctrl.studies.reachability` asks).
    """

    position: float = 1.0
    input: np.ndarray = field(default_factory=lambda: np.array([1e-3, 1e3, 1e3]))
    input_rate: np.ndarray = field(default_factory=lambda: np.array([1e-2, 1.0, 1.0]))
    duration: float = 0.1
    thruster_rate: np.ndarray = field(default_factory=lambda: np.array([1.0, 1.0]))
    thruster_angle: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0]))
    final_position: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "position", _scalar(self.position, "weights.position", nonnegative=True))
        object.__setattr__(self, "final_position",
                           _scalar(self.final_position, "weights.final_position", nonnegative=True))
        object.__setattr__(self, "duration", _scalar(self.duration, "weights.duration", nonnegative=True))
        for name in ("input", "input_rate"):
            arr = _vec(getattr(self, name), 3, f"weights.{name}")
            if np.any(arr < 0.0):
                raise ValueError(f"weights.{name} must be >= 0, got {arr}")
            object.__setattr__(self, name, arr)
        for name in ("thruster_rate", "thruster_angle"):
            arr = _vec(getattr(self, name), 2, f"weights.{name}")
            if np.any(arr < 0.0):
                raise ValueError(f"weights.{name} must be >= 0, got {arr}")
            object.__setattr__(self, name, arr)


@dataclass(frozen=True, eq=False)
class ManeuverLimits:
    """Per-maneuver actuator limits; a field left ``None`` keeps the vehicle's limit.

    Attributes
    ----------
    thrust : (min, max) [N].  angle_lower, angle_upper : (2,) [rad].  rate : (2,) [rad/s].
    torque : (2,) [N m].
    thrust_schedule : ``((t, f_max), ...)`` or None: a degraded thruster, ``|f| <= f_max``
        at the knots from ``t`` [s] after the start on (:func:`check_thrust_schedule`; the
        planner applies it at each knot's time, so it needs a fixed time step,
        ``h_min == h_max``).  The reachability oracle's model of
        ``Scenario.thrust_limit_schedule``.
    """

    thrust: np.ndarray | None = None
    angle_lower: np.ndarray | None = None
    angle_upper: np.ndarray | None = None
    rate: np.ndarray | None = None
    torque: np.ndarray | None = None
    thrust_schedule: tuple | None = None

    def __post_init__(self):
        object.__setattr__(self, "thrust_schedule", check_thrust_schedule(self.thrust_schedule,
                                                                           "limits.thrust_schedule"))
        for name in ("thrust", "angle_lower", "angle_upper", "rate", "torque"):
            val = getattr(self, name)
            if val is not None:
                object.__setattr__(self, name, _vec(val, 2, f"limits.{name}"))
        if self.thrust is not None and not self.thrust[0] < self.thrust[1]:
            raise ValueError(f"limits.thrust must be (min, max) with min < max, got {self.thrust}")
        for name in ("rate", "torque"):
            val = getattr(self, name)
            if val is not None and np.any(val <= 0.0):
                raise ValueError(f"limits.{name} must be > 0, got {val}")

    def resolve(self, base):
        """A :class:`~deepleng_ctrl.model.vehicle.VehicleLimits` = ``base`` with these overrides
        (ValueError from ``VehicleLimits`` if they cross the base's bounds, e.g. a lower angle
        bound above the base's upper one)."""
        return base.replace(thrust=self.thrust, angle_lower=self.angle_lower, angle_upper=self.angle_upper,
                            rate=self.rate, torque=self.torque)


@dataclass(frozen=True, eq=False)
class Maneuver:
    """One trajectory-optimization problem (without the vehicle).

    Attributes
    ----------
    name : identifier (recorded in the trajectory's metadata).
    x0 : (17,) start state (package layout, unit quaternion).
    goal : :class:`Goal` for the final knot.
    target : (3,) world position [m] the position cost pulls towards (default ``goal.position``).
    limits : :class:`ManeuverLimits` overrides of the vehicle's limits.
    knots : number of knots N >= 3 (N - 1 intervals of one shared step h).
    h_min, h_max : bounds on the time step [s], 0 < h_min <= h_max (equal: a fixed step).
    weights : :class:`Weights`.
    box_lower, box_upper : (3,) optional bounds on the hull position at every knot [m]
        (``inf`` allowed for an open side), or None.
    scheme : default integration scheme, one of :data:`SCHEMES`.
    start_trim : initial acceleration zero (the maneuver starts from a steady motion).
    monotonic_climb : z_{k+1} >= z_k at every interval.
    current : (3,) constant world-frame water velocity [m/s].
    duration_guess : initial-guess duration [s] or None (mid of the h range).
    initial_guess : one of :data:`INITIAL_GUESSES`: ``"interpolate"`` (cubic path from the
        start to the goal position, slerped attitude) or ``"tail_first"`` (a tail-first
        climb: hull pitching nose-down to 45 deg, reverse thrust, moving backwards to the
        box's edge; see :func:`steep_elevation`).
    angle_margin, thrust_margin : fractions in (0, 1] of the thruster angle and angle-rate
        limits and of the thrust limits that a reference planned *for tracking* may use
        (:func:`deepleng_ctrl.studies.compare.plan_references`, ``deepleng compare`` and ``deepleng
        run``), so that the feedback keeps authority under model mismatch; None = the
        comparison's defaults (:data:`deepleng_ctrl.studies.compare.DEFAULT_PLAN_MARGIN`,
        :data:`~deepleng_ctrl.studies.compare.DEFAULT_THRUST_MARGIN`).  :func:`deepleng_ctrl.planning.planner.plan`
        itself plans with ``limits`` and ignores them.
    description : free text.
    """

    name: str
    x0: np.ndarray
    goal: Goal
    target: np.ndarray | None = None
    limits: ManeuverLimits = field(default_factory=ManeuverLimits)
    knots: int = 40
    h_min: float = 0.02
    h_max: float = 0.5
    weights: Weights = field(default_factory=Weights)
    box_lower: np.ndarray | None = None
    box_upper: np.ndarray | None = None
    scheme: str = "implicit_euler"
    start_trim: bool = True
    monotonic_climb: bool = False
    current: np.ndarray = field(default_factory=lambda: np.zeros(3))
    duration_guess: float | None = None
    initial_guess: str = "interpolate"
    description: str = ""
    angle_margin: float | None = None
    thrust_margin: float | None = None

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ValueError("maneuver name must be a non-empty string")
        x0 = _vec(self.x0, 17, "x0").copy()
        x0[3:7] = _quat(x0[3:7], "x0 quaternion (x0[3:7])")
        x0.setflags(write=False)
        object.__setattr__(self, "x0", x0)
        if not isinstance(self.goal, Goal):
            raise ValueError(f"goal must be a Goal, got {type(self.goal).__name__}")
        if not isinstance(self.limits, ManeuverLimits):
            raise ValueError(f"limits must be ManeuverLimits, got {type(self.limits).__name__}")
        if not isinstance(self.weights, Weights):
            raise ValueError(f"weights must be Weights, got {type(self.weights).__name__}")
        target = self.goal.position if self.target is None else self.target
        if target is None:
            raise ValueError("a maneuver needs a cost target position: give target or goal.position")
        object.__setattr__(self, "target", _vec(target, 3, "target"))
        object.__setattr__(self, "knots", check_integer(self.knots, "knots", 3))
        h_min = _scalar(self.h_min, "h_min", positive=True)
        h_max = _scalar(self.h_max, "h_max", positive=True)
        if h_min > h_max:
            raise ValueError(f"h_min ({h_min}) must be <= h_max ({h_max})")
        if self.limits.thrust_schedule is not None and h_min != h_max:
            raise ValueError(f"limits.thrust_schedule needs a fixed time step (h_min == h_max), got h in "
                             f"[{h_min}, {h_max}]")
        object.__setattr__(self, "h_min", h_min)
        object.__setattr__(self, "h_max", h_max)
        if (self.box_lower is None) != (self.box_upper is None):
            raise ValueError("give both box_lower and box_upper, or neither")
        if self.box_lower is not None:
            lo = _vec(self.box_lower, 3, "box.lower", allow_inf=True)
            hi = _vec(self.box_upper, 3, "box.upper", allow_inf=True)
            if np.any(lo >= hi):
                raise ValueError(f"box.lower must be < box.upper, got {lo} and {hi}")
            if np.any(x0[:3] < lo) or np.any(x0[:3] > hi):
                raise ValueError(f"the start position {x0[:3]} lies outside the box [{lo}, {hi}]")
            goal = self.goal
            if goal.position is not None and (np.any(goal.position < lo) or np.any(goal.position > hi)):
                raise ValueError(f"the goal position {goal.position} lies outside the box [{lo}, {hi}]")
            if goal.height is not None and not lo[2] <= goal.height <= hi[2]:
                raise ValueError(f"the goal height {goal.height} m lies outside the box's z range [{lo[2]}, {hi[2]}]")
            object.__setattr__(self, "box_lower", lo)
            object.__setattr__(self, "box_upper", hi)
        if self.scheme not in SCHEMES:
            raise ValueError(f"scheme must be one of {SCHEMES}, got {self.scheme!r}")
        if self.initial_guess not in INITIAL_GUESSES:
            raise ValueError(f"initial_guess must be one of {INITIAL_GUESSES}, got {self.initial_guess!r}")
        for name in ("start_trim", "monotonic_climb"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValueError(f"{name} must be true or false, got {getattr(self, name)!r}")
            object.__setattr__(self, name, bool(getattr(self, name)))
        goal = self.goal
        z_goal = goal.height if goal.height is not None else None if goal.position is None else goal.position[2]
        if self.monotonic_climb and z_goal is not None and z_goal < x0[2]:
            raise ValueError(f"monotonic_climb: the goal height {float(z_goal)} m lies below the start's "
                             f"{float(x0[2])} m, which a climb that never sinks cannot reach")
        object.__setattr__(self, "current", _vec(self.current, 3, "current"))
        if self.duration_guess is not None:
            object.__setattr__(self, "duration_guess",
                               _scalar(self.duration_guess, "duration_guess", positive=True))
        for name in ("angle_margin", "thrust_margin"):
            val = getattr(self, name)
            if val is not None:
                val = _scalar(val, name)
                if not 0.0 < val <= 1.0:
                    raise ValueError(f"{name} must be in (0, 1] (a fraction of the limits), got {val}")
                object.__setattr__(self, name, val)

    def replace(self, **changes) -> Maneuver:
        """A validated copy with some fields changed."""
        return replace(self, **changes)

    def to_dict(self) -> dict:
        """A JSON-friendly summary (for trajectory metadata)."""
        def conv(v):
            if isinstance(v, np.ndarray):
                return [float(a) for a in v]
            if isinstance(v, (Goal, Weights, ManeuverLimits)):
                return {f.name: conv(getattr(v, f.name)) for f in fields(v)}
            return v
        return {f.name: conv(getattr(self, f.name)) for f in fields(self)}


# ---------------------------------------------------------------------------- trims
def cruise_trim(vehicle, speed: float, *, position=(0.0, 0.0, 0.0), quaternion=(0.0, 0.0, 0.0, 1.0),
                tol: float = 1e-10):
    """Straight cruise at ``speed`` [m/s] along the body x axis, thruster centred.

    Solves ``acceleration(q, v, (f, 0, 0))[0] = 0`` for the thrust f by Newton's method on
    the numeric vehicle (exact derivative from ``Vehicle.linearize``) (for a level hull, f = D_lin,u U + D_quad,u U |U|).

    Returns
    -------
    x : (17,) trim state.  u : (3,) trim input.

    Raises
    ------
    ValueError if the trim needs thrust outside the vehicle's limits or the remaining
    accelerations are not zero (e.g. a pitched hull that would rotate).
    """
    speed = _scalar(speed, "speed")
    x = vehicle.make_state(position=position, quaternion=quaternion, linear_velocity=(speed, 0.0, 0.0))
    q, v = x[:9], x[9:]
    f = 0.0
    for _ in range(50):
        u = np.array([f, 0.0, 0.0])
        a0 = vehicle.acceleration(q, v, u)[0]
        da = vehicle.linearize(x, u)[1][8, 0]  # exact d(surge acceleration)/df
        step = -a0 / da
        f += step
        if abs(step) < tol:
            break
    u = np.array([f, 0.0, 0.0])
    a = vehicle.acceleration(q, v, u)
    if np.max(np.abs(a)) > 1e-8:
        raise ValueError(f"no straight cruise trim at {speed} m/s with this orientation: residual accelerations {a}")
    lo, hi = vehicle.limits.thrust
    if not lo <= f <= hi:
        raise ValueError(f"cruise at {speed} m/s needs {f:.2f} N of thrust, outside the limits [{lo}, {hi}] N")
    return x, u


def _level_state(position=(0.0, 0.0, 0.0), quaternion=(0.0, 0.0, 0.0, 1.0), speed: float = 0.0) -> np.ndarray:
    x = np.zeros(17)
    x[:3] = position
    x[3:7] = quaternion
    x[9] = speed
    return x


# ---------------------------------------------------------------------------- built-ins
def pole_balancing(*, start_speed: float = 1.0, knots: int = 40, thrust_limit: float | None = None,
                   target=(2.0, 0.0, 4.0)) -> Maneuver:
    """Swing the hull from straight level cruise at ``start_speed`` [m/s] up to 90 deg
    nose-up and end in a steady nose-up climb (final acceleration and thruster rates zero,
    final position and velocity free).  ``thrust_limit`` [N] raises/lowers the symmetric
    thrust bound (None: the vehicle's limit); ``target`` is the cost's target position."""
    check_positive(start_speed, "pole_balancing: start_speed", "m/s", allow_zero=True)
    if thrust_limit is not None:
        thrust_limit = check_positive(thrust_limit, "pole_balancing: thrust_limit", "N")
    up = rpy_to_quat(0.0, -0.5 * math.pi, 0.0)  # +90 deg elevation: negative pitch in FLU
    limits = ManeuverLimits() if thrust_limit is None else ManeuverLimits(thrust=(-thrust_limit, thrust_limit))
    return Maneuver(
        name="pole_balancing",
        description="swing up from level cruise to 90 deg nose-up and hold it in a steady climb",
        x0=_level_state(speed=start_speed),
        goal=Goal(quaternion=up, thruster_rates=(0.0, 0.0), angular_velocity=(0.0, 0.0, 0.0), trim=True),
        target=target,
        limits=limits,
        knots=knots,
        scheme="trapezoidal",
        h_min=0.02,
        h_max=1.0,
        duration_guess=8.0,
        weights=Weights(position=1.0, duration=0.1),
        # the swing-up rides the planned pitch bound for most of its duration: with 0.9 of
        # the angle limits the trackers sat on the thruster's stop and 3 of 50 combined
        # runs of the QP tracker missed (0.51-0.82 m); with 0.7 none did (max 0.36 m)
        angle_margin=0.7,
    )


def quarter_helix(*, speed: float = 1.0, radius: float = 10.0, depth_change: float = -3.0,
                  knots: int = 40) -> Maneuver:
    """A 90 deg left turn (heading +x -> +y) of ``radius`` [m] about a vertical axis with a
    depth change ``depth_change`` [m] (negative = descend), from straight level cruise at
    ``speed`` [m/s] at the origin to the same cruise at ``(radius, radius, depth_change)``.
    The end state equals the start state up to a rigid motion, so copies concatenate
    (:func:`concatenate_quarters`)."""
    speed = check_positive(speed, "quarter_helix: speed", "m/s")
    radius = check_positive(radius, "quarter_helix: radius", "m")
    end_q = rpy_to_quat(0.0, 0.0, 0.5 * math.pi)
    return Maneuver(
        name="quarter_helix",
        description=f"90 deg left turn, radius {radius} m, depth change {depth_change} m, cruise {speed} m/s",
        x0=_level_state(speed=speed),
        goal=Goal(position=(radius, radius, depth_change), quaternion=end_q, thruster=(0.0, 0.0),
                  linear_velocity=(speed, 0.0, 0.0), angular_velocity=(0.0, 0.0, 0.0),
                  thruster_rates=(0.0, 0.0), trim=True),
        knots=knots,
        scheme="trapezoidal",
        h_min=0.02,
        h_max=1.2,
        duration_guess=0.5 * math.pi * radius / max(abs(speed), 0.1),
        # the paper's pull towards the goal cuts the corner of a turn: keep it weak
        weights=Weights(position=0.01, duration=0.01),
    )


def steep_elevation(*, height: float = 5.0, half_width: float = 3.0, knots: int = 40,
                    monotonic: bool = True) -> Maneuver:
    """Climb ``height`` [m] from rest with the hull origin inside ``|x|, |y| <= half_width``
    [m] at every knot.

    ``monotonic=True``: the paper's "monotonic elevation in a tight space ... a fast way to
    reach the surface".  Constraint ``z_{k+1} >= z_k`` (exact, no tolerance band) at every
    interval; the climb ends at ``z = height`` in a steady climb (final acceleration,
    angular velocity and thruster rates zero; final x, y, attitude, velocity and thruster
    angles free), which :class:`~deepleng_ctrl.trajectory.Trajectory` continues after its
    end (the continued trim leaves the box: the plan ends at its edge, moving outwards).

    ``monotonic=False`` (the built-in ``steep_elevation_rest``): rest to rest, level hull at
    rest at ``(0, 0, height)``; it overshoots the goal height by 0.3-0.8 m and sinks back.
    It is far easier to track under model mismatch (it ends at rest with slack in its
    attitude), so its tracking reference keeps 0.7 of the thruster angle limits
    (``angle_margin``): at 0.9 its level-out rides the planned pitch bound and 3 of 50
    combined-scenario runs ended 0.6-0.75 m low.

    The monotonic climb's cost (``weights``): a weak duration and position pull (0.01 and
    0.03, against 0.1 and 0.3 for the rest-to-rest climb) and a thruster-angle weight of
    50 / rad^2.  With the former time-optimal weights it climbed in 12.2 s at 0.93 m/s
    with the thruster pitch on its planned 27 deg bound from 3.5 s to 10.5 s (the cost
    of thrust alone puts the pitch on its bound wherever a moment is needed: the largest
    lever per newton), so the trackers had no pitch authority left: the thruster sat on
    its 30 deg stop in 42-59 % of the fine steps of the combined-scenario runs, 7 of 50
    ended within 0.5 m, and TVLQR from the ``offset`` start of ``tests/sim/test_sim.py``
    ended 0.40 m off.  The duration weight has a threshold: 0.02 and above still give the
    fast climb (at 0.02, with a thruster-angle weight of 20: 13.5 s, QP tracker 12 %
    and TVLQR 54 % within 0.5 m), 0.01 a slow one.  With the current weights the pitch touches its planned bound at 2 of 40 knots, TVLQR from the
    ``offset`` start ends 2 mm off, and 50 of 50 combined runs end within 0.5 m (both
    trackers, see the README).

    Why tail-first: the only force the vehicle can steer is the thrust at the pivot 1.325 m
    behind the hull origin, direction ``(cos phi cos psi, cos phi sin psi, -sin phi)`` in
    hull axes.  Its hull-z component ``-f sin phi`` always comes with the pitch moment
    ``1.325 m * (-f sin phi)`` of the "stern up" sign: an *upward* force on the hull always
    pitches the nose *down*, and a nose-up pitch can only be started with a downward force
    (the restoring moment of the CG 10 mm below the CB, ``W BG`` = 11.4 N m at 90 deg, only
    ever levels the hull).  So a nose-up climb from rest must sink first, but a tail-first
    climb need not: push the stern up (upward hull-z force, nose pitches down) and run the
    thrust in reverse (``f < 0``, ``phi > 0``: force along -x and +z of the hull), and the
    hull rises stern first, up and backwards.  The monotonic optimum (40 knots,
    trapezoidal, with the trackers' thrust x 0.75 and angle/rate x 0.9 margins) first runs
    forward nearly level across the box to ``x = +half_width`` at up to 0.8 m/s, tilts the
    thruster down (``phi < 0``) so that the stern force pitches the nose down, then
    reverses the thrust (``f < 0``, ``phi > 0``) and climbs stern first, pitching to
    36 deg nose-down, and reaches the box's far edge ``x = -half_width`` at ``z = height``
    after 17.4 s (18.0 s with the full limits), 25 deg nose-down, moving at 0.54 m/s
    (climbing at 0.27 m/s).

    Solving it: from the generic straight-up guess with a level hull, IPOPT's multipliers
    of the monotonic constraints blow up (dual infeasibility 1e10) and it hits the
    iteration limit in about half of the scheme/limit/knot combinations.  From the
    ``"tail_first"`` guess (:data:`INITIAL_GUESSES`) it converges in 18-66 iterations
    (0.1-1.8 s) for both schemes, 20, 40 and 60 knots, full limits and the trackers'
    margins, box +-3 m; with +-2 m in 22-161 iterations, except trapezoidal at 20 knots
    with the margins (iteration limit).  With the former time-optimal weights, ending the
    monotonic climb at rest instead converged only with a large box (+-10 m: 2188
    iterations, 22 s), since the hull has to run forward 4.5 m first so that
    the backward climb and a level return leave it at x = 0; ending it in a fixed -70 or
    -90 deg attitude did not converge with the margins.

    ``half_width`` must be > 0, and ``height`` > 0 for the monotonic climb (a goal below
    the start cannot be reached by a climb that never sinks): ValueError naming them.
    """
    half_width = check_positive(half_width, "steep_elevation: half_width", "m")
    height = check_positive(height, "steep_elevation: height", "m") if monotonic else \
        check_number(height, "steep_elevation_rest: height")
    if not monotonic:
        return Maneuver(
            name="steep_elevation_rest",
            description=f"rest-to-rest climb of {height} m inside a +-{half_width} m x-y box (not monotonic)",
            x0=_level_state(),
            goal=Goal(position=(0.0, 0.0, height), quaternion=(0.0, 0.0, 0.0, 1.0), thruster=(0.0, 0.0),
                      linear_velocity=(0.0, 0.0, 0.0), angular_velocity=(0.0, 0.0, 0.0),
                      thruster_rates=(0.0, 0.0), trim=True),
            box_lower=(-half_width, -half_width, -np.inf),
            box_upper=(half_width, half_width, np.inf),
            monotonic_climb=False,
            knots=knots,
            scheme="trapezoidal",
            h_min=0.02,
            h_max=1.5,
            # 18 s: with the 0.7 margin a 15 s guess ends in a worse local optimum (23.6 s,
            # cost 70.7 against 62.4) after 172 iterations, 18 s converges in 87
            duration_guess=18.0,
            weights=Weights(position=0.3, duration=0.1),
            # 0.9 of the angle limits: the level-out rides the pitch bound and the hull
            # lags 20 deg, 3 of 50 combined runs ended 0.6-0.75 m low; 0.7: none (max 0.32 m)
            angle_margin=0.7,
        )
    return Maneuver(
        name="steep_elevation",
        description=f"monotonic tail-first climb of {height} m from rest inside a +-{half_width} m x-y box, "
                    "ending in a steady climb",
        x0=_level_state(),
        goal=Goal(height=height, angular_velocity=(0.0, 0.0, 0.0), thruster_rates=(0.0, 0.0), trim=True),
        target=(0.0, 0.0, height),
        box_lower=(-half_width, -half_width, -np.inf),
        box_upper=(half_width, half_width, np.inf),
        monotonic_climb=True,
        initial_guess="tail_first",
        knots=knots,
        scheme="trapezoidal",
        h_min=0.02,
        h_max=1.5,
        duration_guess=15.0,
        # a slow climb (weak duration and position weights) with the thruster pitch kept
        # off its bound (thruster-angle weight): the trackers keep pitch authority
        weights=Weights(position=0.03, duration=0.01, thruster_angle=(50.0, 50.0)),
    )


def steep_elevation_rest(**kwargs) -> Maneuver:
    """The rest-to-rest (not monotonic) climb: ``steep_elevation(monotonic=False, ...)``."""
    return steep_elevation(monotonic=False, **kwargs)


def steep_elevation_fast(**kwargs) -> Maneuver:
    """The seed paper's time-optimal monotonic climb: :func:`steep_elevation` with the cost
    it had before the tracking-friendly weights (commit 7d49005): position pull 0.3,
    duration weight 0.1, no thruster-angle term (``Weights.thruster_angle = 0``, the
    paper's cost), initial-guess duration 11 s.

    Planned as ``deepleng compare`` plans it (trapezoidal, 40 knots, thrust x 0.75 and
    angle/rate x 0.9) it climbs in about 12.2 s with the thruster pitch on its planned
    bound for most of the climb (3.5 s to 10.5 s in the measurement recorded in
    :func:`steep_elevation`), so a tracker has little pitch authority left: the non-adaptive
    trackers ended 7 of 50 combined-scenario runs within 0.5 m.  It is the hard case that
    the adaptive trackers (:mod:`deepleng_ctrl.control.adaptive`) are measured on.
    ``kwargs`` as :func:`steep_elevation` (``monotonic`` is always True).
    """
    kwargs.pop("monotonic", None)
    man = steep_elevation(monotonic=True, **kwargs)
    return man.replace(name="steep_elevation_fast",
                       description=man.description.replace("monotonic", "time-optimal monotonic", 1),
                       duration_guess=11.0, weights=Weights(position=0.3, duration=0.1))


BUILTIN_MANEUVERS = {
    "pole_balancing": pole_balancing,
    "quarter_helix": quarter_helix,
    "steep_elevation": steep_elevation,
    "steep_elevation_rest": steep_elevation_rest,
    "steep_elevation_fast": steep_elevation_fast,
}


# ---------------------------------------------------------------------------- TOML
_TOP_KEYS = {"name", "description", "knots", "h_min", "h_max", "scheme", "duration_guess", "current", "target",
             "monotonic_climb", "initial_guess", "angle_margin", "thrust_margin", "start", "goal", "limits", "weights",
             "box"}
_STATE_KEYS = {"position", "quaternion", "thruster", "linear_velocity", "angular_velocity", "thruster_rates",
               "trim", "heading_deg", "elevation_deg", "roll_deg"}
_DEG_KEYS = ("heading_deg", "elevation_deg", "roll_deg")


def _check_keys(table, allowed, where: str) -> dict:
    if not isinstance(table, dict):
        raise ValueError(f"{where} must be a table, got {type(table).__name__}")
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise ValueError(f"{where}: unknown field(s) {unknown}; allowed: {sorted(allowed)}")
    return table


def _orientation(table: dict, where: str):
    has_deg = any(k in table for k in _DEG_KEYS)
    if "quaternion" in table and has_deg:
        raise ValueError(f"{where}: give either quaternion or heading_deg/elevation_deg/roll_deg, not both")
    if "quaternion" in table:
        return _quat(table["quaternion"], f"{where}.quaternion")
    if has_deg:
        heading, elev, roll = (math.radians(_scalar(table.get(k, 0.0), f"{where}.{k}")) for k in _DEG_KEYS)
        return rpy_to_quat(roll, -elev, heading)
    return None


def _bool(value, name: str) -> bool:
    if not isinstance(value, bool):
        raise ValueError(f"{name} must be true or false, got {value!r}")
    return value


def maneuver_from_dict(data: dict, *, source: str = "<dict>") -> Maneuver:
    """Build a :class:`Maneuver` from a dict with the TOML layout (module docstring)."""
    try:
        _check_keys(data, _TOP_KEYS, "maneuver")
        if "name" not in data:
            raise ValueError("missing required field 'name'")
        start = _check_keys(data.get("start", {}), _STATE_KEYS, "[start]")
        goal = _check_keys(data.get("goal", {}), _STATE_KEYS | {"height"}, "[goal]")
        quat0 = _orientation(start, "[start]")
        x0 = np.zeros(17)
        x0[6] = 1.0
        for key, sl in STATE_FIELDS:
            if key in start:
                x0[sl] = _vec(start[key], _width(sl), f"[start].{key}")
        if quat0 is not None:
            x0[3:7] = quat0
        goal_kw = {k: goal[k] for k, _ in STATE_FIELDS if k in goal}
        goal_kw["quaternion"] = _orientation(goal, "[goal]")
        goal_kw["trim"] = _bool(goal.get("trim", True), "[goal].trim")
        if "height" in goal:
            goal_kw["height"] = _scalar(goal["height"], "[goal].height")
        for k, sl in STATE_FIELDS:  # named as in the file (Goal would say goal.<field>)
            if k in goal_kw:
                goal_kw[k] = _vec(goal_kw[k], _width(sl), f"[goal].{k}")
        lim = _check_keys(data.get("limits", {}), {"thrust", "angle_lower", "angle_upper", "rate", "torque"},
                          "[limits]")
        wts = _check_keys(data.get("weights", {}), {"position", "input", "input_rate", "duration", "thruster_rate",
                                                    "thruster_angle", "final_position"}, "[weights]")
        box = _check_keys(data.get("box", {}), {"lower", "upper"}, "[box]")
        if box and set(box) != {"lower", "upper"}:
            raise ValueError("[box] needs both 'lower' and 'upper'")
        kw = dict(
            name=data["name"],
            description=str(data.get("description", "")),
            x0=x0,
            goal=Goal(**goal_kw),
            target=data.get("target"),
            limits=ManeuverLimits(**lim),
            weights=Weights(**wts),
            box_lower=box.get("lower"),
            box_upper=box.get("upper"),
            start_trim=_bool(start.get("trim", True), "[start].trim"),
            monotonic_climb=_bool(data.get("monotonic_climb", False), "monotonic_climb"),
            current=data.get("current", (0.0, 0.0, 0.0)),
            duration_guess=data.get("duration_guess"),
        )
        for key in ("knots", "h_min", "h_max", "scheme", "initial_guess", "angle_margin", "thrust_margin"):
            if key in data:
                kw[key] = data[key]
        return Maneuver(**kw)
    except ValueError as exc:
        raise ValueError(f"{source}: {exc}") from exc


def load_maneuver(name_or_path) -> Maneuver:
    """A built-in maneuver by name (:data:`BUILTIN_MANEUVERS`) or one read from a TOML file.

    Raises
    ------
    ValueError for an unknown name or an invalid file (naming the field);
    FileNotFoundError for a ``.toml`` path that does not exist.
    """
    if isinstance(name_or_path, Maneuver):
        return name_or_path
    text = str(name_or_path)
    if text in BUILTIN_MANEUVERS:
        return BUILTIN_MANEUVERS[text]()
    path = Path(text)
    if path.suffix.lower() != ".toml":
        raise ValueError(f"unknown maneuver {text!r}: use one of {sorted(BUILTIN_MANEUVERS)} or a .toml file")
    if not path.is_file():
        raise FileNotFoundError(f"maneuver file not found: {path}")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML ({exc})") from exc
    return maneuver_from_dict(data, source=str(path))


# ---------------------------------------------------------------------------- helix
def concatenate_quarters(traj, n: int, *, tol: float = 1e-4):
    """Chain ``n`` copies of a quarter (or any) maneuver that ends in the state it started in,
    up to a rigid motion.

    Copy ``i`` is the planned trajectory moved by ``G^i`` with ``G = M_T M_0^-1`` (the world
    transformation that takes the start pose to the end pose), shifted in time by ``i`` times
    the duration; body velocities, thruster states and inputs are unchanged.  The joint knot
    is kept once.

    Parameters
    ----------
    traj : Trajectory of one quarter.  n : number of copies >= 1.
    tol : allowed mismatch between the body-frame start and end states (velocities, thruster
        angles and rates) and inputs.

    Raises
    ------
    ValueError if the end state does not match the start state in body terms.
    """
    from ..trajectory import Trajectory

    n = check_integer(n, "n", 1)
    x, u, t = np.asarray(traj.x), np.asarray(traj.u), np.asarray(traj.t)
    mismatch = max(np.max(np.abs(x[-1, 7:] - x[0, 7:])), np.max(np.abs(u[-1] - u[0])))
    if mismatch > tol:
        raise ValueError(f"the trajectory does not end in its start state up to a rigid motion (body-frame "
                         f"mismatch {mismatch:.3g} > {tol}); it cannot be concatenated")
    m0 = pin.XYZQUATToSE3(x[0, :7])
    g = pin.XYZQUATToSE3(x[-1, :7]) * m0.inverse()
    poses = [pin.XYZQUATToSE3(xk[:7]) for xk in x]
    ts, xs, us = [t], [x], [u]
    gi = pin.SE3.Identity()
    for i in range(1, n):
        gi = g * gi
        xi = x[1:].copy()
        for j, pose in enumerate(poses[1:]):
            xi[j, :7] = pin.SE3ToXYZQUAT(gi * pose)
        ts.append(t[1:] + i * (t[-1] - t[0]))
        xs.append(xi)
        us.append(u[1:])
    meta = dict(traj.metadata)
    meta["concatenated"] = int(n)
    meta["maneuver"] = f"{meta.get('maneuver', 'maneuver')}x{n}"
    return Trajectory(np.concatenate(ts), np.concatenate(xs), np.concatenate(us), metadata=meta)
