"""The vehicle: URDF -> Pinocchio model + hydrodynamic parameters + limits; state layout.

State layout (see also the README)
----------------------------------
``q`` (nq = 9), Pinocchio order::

    q = [p_WB (3) | quaternion of R_WB as (x, y, z, w) (4) | psi | phi]

``v`` (nv = 8)::

    v = [v_B (3) | w_B (3) | psi_dot | phi_dot]

``v_B`` and ``w_B`` are the hull's linear and angular velocity in hull (body) axes, i.e.
Pinocchio's free-flyer velocity and Fossen's ``nu``.  ``x = [q; v]`` (nx = 17), tangent
vectors ``dx = [dq; dv]`` (ndx = 16).  Input ``u = (f, tau_psi, tau_phi)``: thrust [N]
along the thruster's +x axis, torques [N m] on the two thruster joints.

Frames: world W z up, gravity (0, 0, -g); hull frame B x forward, y left, z up (FLU),
origin at the hull's centre of origin.

Thruster sign conventions
-------------------------
The pivot sits behind the hull origin (x = -1.325 m).  ``thruster_yaw`` turns about hull +z,
``thruster_pitch`` about the yawed +y axis; the thrust direction in hull axes is
``(cos phi cos psi, cos phi sin psi, -sin phi)``.  Hence with ``f > 0``:

* ``psi = phi = 0``: the vehicle is pushed forward (+x).
* ``psi > 0``: the stern is pushed left, the nose turns right (negative yaw moment).
* ``phi > 0``: the stern is pushed down, the nose pitches up (negative moment about +y).

The tangent chart (the only one in this package)
------------------------------------------------
``integrate(x, dx)`` is ``pinocchio.integrate`` on ``q`` (the SE(3) exponential on the
free flyer, right/body-frame perturbation: ``M_WB -> M_WB Exp6(dq[:6])``; Euclidean on the
joint angles) and plain addition on ``v``.  ``difference(x0, x1)`` is its inverse
(``pinocchio.difference``, ``log6(M0^-1 M1)``).  The planner, the linearization, TVLQR,
the MPC and the tests all use these two functions.
"""

from __future__ import annotations

import hashlib
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from ..checks import check_positive
from . import dynamics as _dyn
from .hydro import HydroParams

__all__ = ["Vehicle", "VehicleLimits", "load_vehicle", "default_urdf_path", "parse_hydrodynamics"]

QUAT_TOL = 1e-6  # accepted deviation of |quaternion| from 1


def _check_unit_quaternion(q: np.ndarray, name: str) -> None:
    """``q[3:7]`` (of a configuration or a state) must be a unit quaternion (x, y, z, w)."""
    x, y, z, w = q[3:7].tolist()  # float arithmetic: numpy scalars cost ~0.1 us per operation
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if abs(n - 1.0) > QUAT_TOL:
        raise ValueError(f"{name}[3:7] (quaternion x, y, z, w) must have unit norm, got norm {n:.9g}; "
                         "normalize it first")


def _check_finite(arr: np.ndarray, name: str) -> None:
    # a dot product is the cheapest finiteness test on small arrays (NaN and inf propagate)
    if not math.isfinite(arr @ arr):
        bad = np.flatnonzero(~np.isfinite(arr))
        raise ValueError(f"{name} has non-finite entries at indices {bad.tolist()}: {arr}")


def default_urdf_path() -> Path:
    """Path of the packaged ``deepleng.urdf`` (works for editable and normal installs)."""
    here = Path(__file__).resolve().parent
    for candidate in (here.parent / "data" / "deepleng.urdf", here.parent.parent / "urdf" / "deepleng.urdf"):
        if candidate.is_file():
            return candidate
    raise FileNotFoundError("the packaged deepleng.urdf was not found next to deepleng_ctrl")


@dataclass(frozen=True, eq=False)
class VehicleLimits:
    """Actuator limits (SI units, radians).

    Attributes
    ----------
    thrust : (min, max) thrust [N].
    angle_lower, angle_upper : (2,) thruster (psi, phi) angle bounds [rad].
    rate : (2,) thruster angle rate bounds |psi_dot|, |phi_dot| [rad/s].
    torque : (2,) joint torque bounds |tau_psi|, |tau_phi| [N m].
    """

    thrust: tuple
    angle_lower: np.ndarray
    angle_upper: np.ndarray
    rate: np.ndarray
    torque: np.ndarray

    def __post_init__(self):
        """Refuse limits no actuator has (ValueError naming the field): thrust finite with
        ``min < max``; angles (2,) with ``lower < upper``; rates and torques (2,) ``> 0`` (inf
        allowed: no limit)."""
        try:
            thrust = tuple(float(t) for t in self.thrust)
        except (TypeError, ValueError):
            raise ValueError(f"VehicleLimits.thrust must be (min, max) [N], got {self.thrust!r}") from None
        if len(thrust) != 2 or not all(math.isfinite(t) for t in thrust) or not thrust[0] < thrust[1]:
            raise ValueError(f"VehicleLimits.thrust must be finite (min, max) with min < max [N], got {self.thrust!r}")
        object.__setattr__(self, "thrust", thrust)
        for name in ("angle_lower", "angle_upper", "rate", "torque"):
            try:
                arr = np.array(getattr(self, name), dtype=float)
            except (TypeError, ValueError):
                raise ValueError(f"VehicleLimits.{name} must be 2 numbers, got {getattr(self, name)!r}") from None
            if arr.shape != (2,) or np.any(np.isnan(arr)):
                raise ValueError(f"VehicleLimits.{name} must be 2 numbers (psi, phi), got {getattr(self, name)!r}")
            object.__setattr__(self, name, arr)
        if not np.all(self.angle_lower < self.angle_upper):
            raise ValueError(f"VehicleLimits: thruster angle bounds need lower < upper, got {self.angle_lower}, "
                             f"{self.angle_upper}")
        for name in ("rate", "torque"):
            if np.any(getattr(self, name) <= 0.0):
                raise ValueError(f"VehicleLimits.{name} must be > 0 (a joint that cannot move is not a thruster), "
                                 f"got {getattr(self, name)}")

    @property
    def u_lower(self) -> np.ndarray:
        """(3,) lower input bounds (f, tau_psi, tau_phi)."""
        return np.array([self.thrust[0], -self.torque[0], -self.torque[1]])

    @property
    def u_upper(self) -> np.ndarray:
        """(3,) upper input bounds (f, tau_psi, tau_phi)."""
        return np.array([self.thrust[1], self.torque[0], self.torque[1]])

    def to_dict(self) -> dict:
        """JSON-ready ``{"thrust": [min, max], "angle_lower": [2], "angle_upper": [2], "rate": [2],
        "torque": [2]}`` (the form trajectory and results metadata store)."""
        return {"thrust": [float(t) for t in self.thrust], "angle_lower": self.angle_lower.tolist(),
                "angle_upper": self.angle_upper.tolist(), "rate": self.rate.tolist(),
                "torque": self.torque.tolist()}

    @classmethod
    def from_dict(cls, data: dict, what: str = "limits") -> VehicleLimits:
        """The inverse of :meth:`to_dict`; ValueError naming ``what`` if ``data`` is malformed."""
        try:
            return cls(thrust=tuple(float(t) for t in data["thrust"]),
                       angle_lower=np.asarray(data["angle_lower"], float),
                       angle_upper=np.asarray(data["angle_upper"], float),
                       rate=np.asarray(data["rate"], float), torque=np.asarray(data["torque"], float))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{what} is malformed: {data!r} ({exc})") from exc

    def replace(self, *, thrust=None, angle_lower=None, angle_upper=None, rate=None, torque=None):
        """A copy with some limits changed."""
        return VehicleLimits(
            thrust=tuple(float(t) for t in (self.thrust if thrust is None else thrust)),
            angle_lower=np.asarray(self.angle_lower if angle_lower is None else angle_lower, float),
            angle_upper=np.asarray(self.angle_upper if angle_upper is None else angle_upper, float),
            rate=np.asarray(self.rate if rate is None else rate, float),
            torque=np.asarray(self.torque if torque is None else torque, float),
        )


def _floats(text: str | None, n: int | None, what: str) -> np.ndarray:
    if text is None:
        raise ValueError(f"<hydrodynamics>: missing {what}")
    try:
        vals = np.array([float(t) for t in text.replace(",", " ").split()], dtype=float)
    except ValueError as exc:
        raise ValueError(f"<hydrodynamics>: {what} is not a list of numbers: {text!r}") from exc
    if n is not None and vals.size != n:
        raise ValueError(f"<hydrodynamics>: {what} needs {n} numbers, got {vals.size}: {text!r}")
    if not np.all(np.isfinite(vals)):
        raise ValueError(f"<hydrodynamics>: {what} has non-finite numbers: {text!r}")
    return vals


def _matrix_element(root: ET.Element, tag: str, allow_matrix: bool) -> np.ndarray:
    el = root.find(tag)
    if el is None:
        raise ValueError(f"<hydrodynamics>: missing <{tag}> element")
    diag, matrix = el.get("diag"), el.get("matrix")
    if (diag is None) == (matrix is None):
        raise ValueError(f"<hydrodynamics>: <{tag}> needs exactly one of diag=\"...\" (6 numbers)"
                         + (" or matrix=\"...\" (36 numbers, row-major)" if allow_matrix else ""))
    if matrix is not None:
        if not allow_matrix:
            raise ValueError(f"<hydrodynamics>: <{tag}> takes diag=\"...\" only")
        return _floats(matrix, 36, f"<{tag} matrix>").reshape(6, 6)
    return _floats(diag, 6, f"<{tag} diag>")


def parse_hydrodynamics(robot: ET.Element, gravity: float) -> HydroParams:
    """Read the ``<hydrodynamics>`` extension element of a parsed URDF ``<robot>``."""
    els = robot.findall("hydrodynamics")
    if not els:
        raise ValueError("URDF has no <hydrodynamics> element (see urdf/deepleng.urdf for the form)")
    if len(els) > 1:
        raise ValueError(f"URDF has {len(els)} <hydrodynamics> elements; exactly one is supported")
    el = els[0]
    link = el.get("link")
    if not link:
        raise ValueError("<hydrodynamics>: missing link=\"...\" attribute")
    cob = el.find("center_of_buoyancy")
    r_b = _floats(cob.get("xyz") if cob is not None else None, 3, "<center_of_buoyancy xyz>")
    return HydroParams(
        link=link,
        fluid_density=float(_floats(el.get("fluid_density"), 1, "fluid_density attribute")[0]),
        volume=float(_floats(el.get("volume"), 1, "volume attribute")[0]),
        center_of_buoyancy=r_b,
        added_mass=_matrix_element(el, "added_mass", True),
        linear_damping=_matrix_element(el, "linear_damping", True),
        quadratic_damping=_matrix_element(el, "quadratic_damping", False),
        gravity=gravity,
    )


def _parse_thruster(robot: ET.Element):
    el = robot.find("thruster")
    if el is None:
        raise ValueError("URDF has no <thruster link=... min_thrust=... max_thrust=...> element")
    link = el.get("link")
    if not link:
        raise ValueError("<thruster>: missing link=\"...\" attribute")
    lo = float(_floats(el.get("min_thrust"), 1, "<thruster min_thrust>")[0])
    hi = float(_floats(el.get("max_thrust"), 1, "<thruster max_thrust>")[0])
    if not lo < hi:
        raise ValueError(f"<thruster>: min_thrust {lo} must be below max_thrust {hi}")
    return link, (lo, hi)


def load_vehicle(path: str | Path | None = None) -> "Vehicle":
    """Load a vehicle from a URDF with the ``<hydrodynamics>`` and ``<thruster>`` extensions.

    Parameters
    ----------
    path : URDF file; ``None`` loads the packaged copy ``deepleng_ctrl/data/deepleng.urdf`` of the
        repository's ``urdf/deepleng.urdf`` (a test keeps the two identical).

    Raises
    ------
    FileNotFoundError if the file does not exist; ValueError if the URDF is malformed,
    misses a parameter, names a link that does not exist, or lacks the expected joints.
    """
    path = default_urdf_path() if path is None else Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"URDF file not found: {path}")
    text = path.read_text()
    return Vehicle.from_urdf_string(text, source=str(path))


def _check_joint_chain(model: pin.Model) -> None:
    """The layout every part of the package assumes (``u[1:]`` acts on ``v[6], v[7]``, the
    state's ``x[7:9]`` are ``(psi, phi)``): the free-flyer, then ``thruster_yaw`` on it, then
    ``thruster_pitch`` on the yaw joint, each with one coordinate (ValueError otherwise)."""
    yaw, pitch = model.getJointId("thruster_yaw"), model.getJointId("thruster_pitch")
    if model.parents[yaw] != 1 or model.parents[pitch] != yaw:
        raise ValueError("the thruster joints must form the chain root -> thruster_yaw -> thruster_pitch, got "
                         f"thruster_yaw on {model.names[model.parents[yaw]]!r} and thruster_pitch on "
                         f"{model.names[model.parents[pitch]]!r}")
    if (model.idx_qs[yaw], model.idx_vs[yaw], model.idx_qs[pitch], model.idx_vs[pitch]) != (7, 6, 8, 7):
        raise ValueError("the thruster joints must be one-coordinate (revolute) joints at q[7], q[8] / v[6], v[7] "
                         "(yaw, then pitch)")


def _check_inertias(model: pin.Model) -> None:
    """Every body's inertia physical: the hull's (the free-flyer's) mass > 0, the thruster
    bodies' >= 0 (a massless gimbal link is allowed), and principal moments of inertia >= 0
    that satisfy the triangle inequality (ValueError naming the joint that carries it)."""
    for joint in range(1, model.njoints):
        inertia = model.inertias[joint]
        name = model.names[joint]
        if not (math.isfinite(inertia.mass) and (inertia.mass > 0.0 if joint == 1 else inertia.mass >= 0.0)):
            bound = "> 0" if joint == 1 else ">= 0"
            raise ValueError(f"the body on joint {name!r} has mass {inertia.mass}: it must be {bound} [kg]")
        moments = np.linalg.eigvalsh(0.5 * (inertia.inertia + inertia.inertia.T))
        tol = 1e-9 * max(1.0, float(np.abs(moments).max()))
        a, b, c = moments
        if moments.min() < -tol or a + b < c - tol:
            raise ValueError(f"the body on joint {name!r} has principal moments of inertia {moments.round(6)} kg m^2: "
                             f"they must be >= 0 and each at most the sum of the other two")


class Vehicle:
    """A DeepLeng-like AUV: Pinocchio multibody model plus Fossen hydrodynamics.

    Create with :func:`load_vehicle`.  All arrays are SI, radians, shapes as in the module
    docstring; ``current`` arguments are a constant world-frame water velocity (3,) [m/s]
    or ``None``.  Methods validate their inputs and raise ``ValueError`` naming the problem.

    Attributes
    ----------
    model : pinocchio.Model (free-flyer root ``root_joint``, joints ``thruster_yaw``,
        ``thruster_pitch``).
    hydro : HydroParams of the hull.
    limits : VehicleLimits.
    nq, nv, nx, ndx, nu : 9, 8, 17, 16, 3.
    """

    nq, nv, nx, ndx, nu = 9, 8, 17, 16, 3

    def __init__(self, model: pin.Model, hydro: HydroParams, thruster_frame: str, limits: VehicleLimits,
                 *, urdf_text: str = "", source: str = "<memory>"):
        self.model = model
        self.data = model.createData()
        self._hydro = hydro
        self.limits = limits
        self.urdf_text = urdf_text
        self.source = source
        self.urdf_sha256 = hashlib.sha256(urdf_text.encode()).hexdigest()
        if model.nq != self.nq or model.nv != self.nv:
            raise ValueError(f"expected a free-flyer with two thruster joints (nq=9, nv=8), got nq={model.nq}, "
                             f"nv={model.nv}")
        for name in ("thruster_yaw", "thruster_pitch"):
            if not model.existJointName(name):
                raise ValueError(f"URDF has no joint named {name!r}")
        _check_joint_chain(model)
        _check_inertias(model)
        if not model.existFrame(hydro.link):
            raise ValueError(f"<hydrodynamics link={hydro.link!r}>: no such link in the URDF")
        hull = model.frames[model.getFrameId(hydro.link)]
        if hull.parentJoint != 1 or not hull.placement.isIdentity():
            raise ValueError(f"<hydrodynamics link={hydro.link!r}> must be the free-flyer root link (not a link "
                             f"fixed to it at an offset: its parameters are given in the root's frame)")
        if not model.existFrame(thruster_frame):
            raise ValueError(f"<thruster link={thruster_frame!r}>: no such link in the URDF")
        self.thruster_frame = thruster_frame
        self.thruster_frame_id = model.getFrameId(thruster_frame)
        frame = model.frames[self.thruster_frame_id]
        if frame.parentJoint != model.getJointId("thruster_pitch"):
            raise ValueError(f"<thruster link={thruster_frame!r}> must be carried by the joint 'thruster_pitch' "
                             f"(the thrust turns with both thruster angles), it is carried by "
                             f"{model.names[frame.parentJoint]!r}")
        self._thrust_joint = frame.parentJoint
        # unit thrust (+x of the thruster frame, through its origin) in its joint's frame
        self._thrust_unit = frame.placement.act(pin.Force(np.array([1.0, 0.0, 0.0]), np.zeros(3)))
        _dyn.prepare(self)

    @property
    def hydro(self) -> HydroParams:
        """Hydrodynamic parameters (read-only: use :meth:`modified` for a changed copy)."""
        return self._hydro

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_urdf_string(cls, text: str, source: str = "<string>") -> "Vehicle":
        """Build a vehicle from URDF text (see :func:`load_vehicle`)."""
        try:
            robot = ET.fromstring(text)
        except ET.ParseError as exc:
            raise ValueError(f"{source}: malformed URDF (XML error: {exc})") from exc
        if robot.tag != "robot":
            raise ValueError(f"{source}: not a URDF: the root element is <{robot.tag}>, expected <robot>")
        try:
            model = pin.buildModelFromXML(text, pin.JointModelFreeFlyer())
        except Exception as exc:  # pinocchio raises RuntimeError/ValueError from urdfdom
            raise ValueError(f"{source}: Pinocchio could not build a model from the URDF: {exc}") from exc
        gravity = float(np.linalg.norm(model.gravity.linear))
        try:
            hydro = parse_hydrodynamics(robot, gravity)
            thruster_link, thrust = _parse_thruster(robot)
        except ValueError as exc:
            raise ValueError(f"{source}: {exc}") from exc
        ids = [model.getJointId(n) for n in ("thruster_yaw", "thruster_pitch")]
        if any(i >= model.njoints for i in ids):
            raise ValueError(f"{source}: URDF needs revolute joints 'thruster_yaw' and 'thruster_pitch'")
        iq = [model.idx_qs[i] for i in ids]
        iv = [model.idx_vs[i] for i in ids]
        limits = VehicleLimits(
            thrust=thrust,
            angle_lower=model.lowerPositionLimit[iq].copy(),
            angle_upper=model.upperPositionLimit[iq].copy(),
            rate=model.velocityLimit[iv].copy(),
            torque=model.effortLimit[iv].copy(),
        )
        if not (np.all(np.isfinite(limits.angle_lower)) and np.all(limits.angle_lower < limits.angle_upper)):
            raise ValueError(f"{source}: thruster joints need finite lower < upper position limits")
        try:
            return cls(model, hydro, thruster_link, limits, urdf_text=text, source=source)
        except ValueError as exc:
            raise ValueError(f"{source}: {exc}") from exc

    def modified(self, *, added_mass_scale: float = 1.0, damping_scale: float = 1.0,
                 buoyancy_scale: float = 1.0, fluid_density: float | None = None,
                 com_shift=None, limits: VehicleLimits | None = None,
                 abs_eps: float | None = None) -> "Vehicle":
        """A copy with changed parameters (for model-mismatch studies).

        Parameters
        ----------
        added_mass_scale, damping_scale : factors on M_A and on both damping terms.
        buoyancy_scale : factor on the displaced volume (1.01 = 1 % surplus buoyancy).
        fluid_density : new rho [kg/m^3] (changes buoyancy and nothing else).
        com_shift : (3,) [m] shift of the hull's centre of gravity in hull axes.
        limits : replacement actuator limits.
        abs_eps : smoothing of ``|x|`` in the quadratic damping (0 = exact), see HydroParams.

        The added-mass and damping scales must be finite numbers >= 0 (0: an ablation without
        the term), the buoyancy scale and ``fluid_density`` > 0 (ValueError naming the argument).
        """
        if limits is not None and not isinstance(limits, VehicleLimits):
            raise ValueError(f"limits must be a VehicleLimits (e.g. vehicle.limits.replace(...)), got "
                             f"{type(limits).__name__}")
        check_positive(added_mass_scale, "added_mass_scale", allow_zero=True)
        check_positive(damping_scale, "damping_scale", allow_zero=True)
        check_positive(buoyancy_scale, "buoyancy_scale", note=" (it scales the displaced volume)")
        if fluid_density is not None:
            check_positive(fluid_density, "fluid_density", "kg/m^3")
        hydro = self.hydro.replace(
            added_mass=self.hydro.added_mass * added_mass_scale,
            linear_damping=self.hydro.linear_damping * damping_scale,
            quadratic_damping=self.hydro.quadratic_damping * damping_scale,
            volume=self.hydro.volume * buoyancy_scale,
            fluid_density=self.hydro.fluid_density if fluid_density is None else fluid_density,
            abs_eps=self.hydro.abs_eps if abs_eps is None else abs_eps,
        )
        model = pin.Model(self.model)
        if com_shift is not None:
            shift = np.asarray(com_shift, dtype=float)
            if shift.shape != (3,) or not np.all(np.isfinite(shift)):
                raise ValueError(f"com_shift must be 3 finite numbers, got {com_shift}")
            old = model.inertias[1]
            model.inertias[1] = pin.Inertia(old.mass, old.lever + shift, old.inertia)
        return Vehicle(model, hydro, self.thruster_frame, self.limits if limits is None else limits,
                       urdf_text=self.urdf_text, source=self.source)

    # ------------------------------------------------------------------ validation
    def check_q(self, q, name: str = "q") -> np.ndarray:
        """Validate a configuration (9,): finite, unit quaternion (to 1e-6)."""
        q = np.asarray(q, dtype=float)
        if q.shape != (self.nq,):
            raise ValueError(f"{name} must have shape ({self.nq},), got {q.shape}")
        _check_finite(q, name)
        _check_unit_quaternion(q, name)
        return q

    def check_v(self, v, name: str = "v") -> np.ndarray:
        """Validate a velocity (8,)."""
        v = np.asarray(v, dtype=float)
        if v.shape != (self.nv,):
            raise ValueError(f"{name} must have shape ({self.nv},), got {v.shape}")
        _check_finite(v, name)
        return v

    def check_x(self, x, name: str = "x") -> np.ndarray:
        """Validate a state (17,); see :meth:`check_q`."""
        x = np.asarray(x, dtype=float)
        if x.shape != (self.nx,):
            raise ValueError(f"{name} must have shape ({self.nx},), got {x.shape}")
        _check_finite(x, name)
        _check_unit_quaternion(x, name)
        return x

    def check_u(self, u, name: str = "u") -> np.ndarray:
        """Validate an input (3,) = (f, tau_psi, tau_phi)."""
        u = np.asarray(u, dtype=float)
        if u.shape != (self.nu,):
            raise ValueError(f"{name} must have shape ({self.nu},) = (f, tau_psi, tau_phi), got {u.shape}")
        _check_finite(u, name)
        return u

    @staticmethod
    def check_current(current) -> np.ndarray | None:
        if current is None:
            return None
        c = np.asarray(current, dtype=float)
        if c.shape != (3,):
            raise ValueError(f"current must be a world-frame velocity of shape (3,), got {c.shape}")
        _check_finite(c, "current")
        return c

    # ------------------------------------------------------------------ states and chart
    def neutral_state(self) -> np.ndarray:
        """(17,) level hull at the origin, thruster centred, at rest."""
        x = np.zeros(self.nx)
        x[6] = 1.0
        return x

    def make_state(self, position=(0.0, 0.0, 0.0), quaternion=(0.0, 0.0, 0.0, 1.0), thruster=(0.0, 0.0),
                   linear_velocity=(0.0, 0.0, 0.0), angular_velocity=(0.0, 0.0, 0.0),
                   thruster_rates=(0.0, 0.0)) -> np.ndarray:
        """Assemble a state (17,).  ``quaternion`` is (x, y, z, w) of R_WB and is normalized;
        velocities are in hull axes; ``thruster`` = (psi, phi) [rad]."""
        quat = np.asarray(quaternion, dtype=float)
        if quat.shape != (4,) or not np.all(np.isfinite(quat)) or np.linalg.norm(quat) < 1e-9:
            raise ValueError(f"quaternion must be 4 finite numbers (x, y, z, w), not all zero; got {quaternion}")
        x = np.concatenate([np.asarray(position, float), quat / np.linalg.norm(quat), np.asarray(thruster, float),
                            np.asarray(linear_velocity, float), np.asarray(angular_velocity, float),
                            np.asarray(thruster_rates, float)])
        return self.check_x(x)

    def integrate(self, x, dx) -> np.ndarray:
        """``x (+) dx``: (17,) from a state (17,) and a tangent vector (16,); see module docstring."""
        x = self.check_x(x)
        dx = np.asarray(dx, dtype=float)
        if dx.shape != (self.ndx,):
            raise ValueError(f"dx must have shape ({self.ndx},), got {dx.shape}")
        if not np.all(np.isfinite(dx)):
            raise ValueError(f"dx has non-finite entries: {dx}")
        out = np.empty(self.nx)
        out[:self.nq] = pin.integrate(self.model, x[:self.nq], dx[:self.nv])
        out[self.nq:] = x[self.nq:] + dx[self.nv:]
        return out

    def difference(self, x0, x1) -> np.ndarray:
        """``x1 (-) x0``: the tangent vector (16,) with ``integrate(x0, dx) == x1``."""
        x0 = self.check_x(x0, "x0")
        x1 = self.check_x(x1, "x1")
        out = np.empty(self.ndx)
        out[:self.nv] = pin.difference(self.model, x0[:self.nq], x1[:self.nq])
        out[self.nv:] = x1[self.nq:] - x0[self.nq:]
        return out

    # ------------------------------------------------------------------ dynamics
    def mass_matrix(self, q) -> np.ndarray:
        """(8, 8) ``M_RB(q) + M_A``; the added mass acts on the hull's six coordinates."""
        return _dyn.mass_matrix(self, self.check_q(q))

    def acceleration(self, q, v, u, current=None) -> np.ndarray:
        """Generalized acceleration ``v_dot`` (8,) with all hydrodynamic terms (Fossen eq. 10.7)."""
        return _dyn.acceleration(self, self.check_q(q), self.check_v(v), self.check_u(u), self.check_current(current))

    def _check_xuc(self, x, u, current):
        """:meth:`check_x`, :meth:`check_u`, :meth:`check_current` in one pass (one finiteness
        test for all three); on any problem the individual checks raise their messages."""
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        c = None if current is None else np.asarray(current, dtype=float)
        if (x.shape == (self.nx,) and u.shape == (self.nu,) and (c is None or c.shape == (3,))
                and math.isfinite(x @ x + u @ u + (0.0 if c is None else c @ c))):
            _check_unit_quaternion(x, "x")
            return x, u, c
        return self.check_x(x), self.check_u(u), self.check_current(current)

    def dynamics(self, x, u, current=None) -> np.ndarray:
        """Tangent-space state derivative (16,) ``[v; v_dot]``: ``integrate(x, h * f)`` advances
        the state by ``h`` to first order."""
        x, u, current = self._check_xuc(x, u, current)
        a = _dyn.acceleration(self, x[:self.nq], x[self.nq:], u, current)
        out = np.empty(self.ndx)
        out[:self.nv] = x[self.nq:]
        out[self.nv:] = a
        return out

    def linearize(self, x, u, current=None):
        """Exact Jacobians ``A (16, 16)``, ``B (16, 3)`` of :meth:`dynamics` in the chart:
        ``A[:, j] = d dynamics(integrate(x, e_j s), u) / ds`` at ``s = 0``."""
        return _dyn.linearize(self, *self._check_xuc(x, u, current))

    def linearize_error(self, x, u, current=None):
        """Jacobians of the *error* dynamics along a solution through ``(x, u)``.

        For ``e = difference(x_ref(t), x(t))`` with ``x_ref`` following the dynamics with input
        ``u_ref``, ``e_dot = A e + B (u - u_ref)`` to first order.  This is :meth:`linearize`
        plus the transport of the SE(3) chart: the block ``A[:6, :6] = -ad(nu_ref)``.
        """
        x, u, current = self._check_xuc(x, u, current)
        a_mat, b_mat = _dyn.linearize(self, x, u, current)
        a_mat[:6, :6] = -_dyn.se3_ad(x[self.nq:self.nq + 6])
        return a_mat, b_mat

    # ------------------------------------------------------------------ reporting
    def center_of_gravity(self, q=None) -> np.ndarray:
        """(3,) centre of gravity of all bodies in hull axes [m] (default: thruster centred)."""
        q = pin.neutral(self.model) if q is None else self.check_q(q)
        q = q.copy()
        q[:7] = [0, 0, 0, 0, 0, 0, 1]
        return pin.centerOfMass(self.model, self.data, q).copy()

    @property
    def mass(self) -> float:
        """Total mass of all bodies [kg]."""
        return float(sum(inertia.mass for inertia in self.model.inertias))

    @property
    def weight(self) -> float:
        return self.mass * self.hydro.gravity

    def summary(self) -> str:
        """Human-readable parameter summary."""
        h = self.hydro
        cg = self.center_of_gravity()
        bg = h.center_of_buoyancy - cg
        lines = [
            f"vehicle from {self.source}",
            f"  mass {self.mass:.3f} kg, weight {self.weight:.2f} N, buoyancy {h.buoyancy:.2f} N "
            f"(rho {h.fluid_density} kg/m^3, V {h.volume:.6f} m^3)",
            f"  CG {np.round(cg, 5)} m, CB {h.center_of_buoyancy} m, CB - CG {np.round(bg, 5)} m (hull axes)",
            f"  added mass diag {np.round(np.diag(h.added_mass), 3)}",
            f"  linear damping diag {np.round(np.diag(h.linear_damping), 3)}",
            f"  quadratic damping {np.round(h.quadratic_damping, 3)}",
            f"  thrust [{self.limits.thrust[0]}, {self.limits.thrust[1]}] N, thruster angles "
            f"[{np.degrees(self.limits.angle_lower).round(2)}, {np.degrees(self.limits.angle_upper).round(2)}] deg, "
            f"rates <= {self.limits.rate} rad/s, joint torques <= {self.limits.torque} N m",
        ]
        return "\n".join(lines)

    def __repr__(self) -> str:
        return f"Vehicle(source={self.source!r}, mass={self.mass:.3f} kg)"
