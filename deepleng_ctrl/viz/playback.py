"""meshcat playback of trajectories: live in the browser, or as one self-contained HTML file.

What is drawn
-------------
* The vehicle from the URDF's visual geometry (primitives: cylinders, spheres, boxes, read
  with ``pinocchio.buildGeomFromUrdfString(model, urdf, pin.VISUAL)``, colours from the
  URDF's ``<material>``).  Each visual is attached to its link frame; the frames ``hull`` and
  ``thruster`` are posed in the world by forward kinematics of ``Vehicle.model``
  (``pinocchio.framesForwardKinematics`` on ``q = x[:9]``), so the thruster swivels with the
  joints ``thruster_yaw`` / ``thruster_pitch``.
* The thrust as the FORCE on the vehicle (not the jet): a red arrow along the thruster
  frame's +x axis for ``f > 0`` (along -x for ``f < 0``), of length ``|f| * thrust_scale``
  (default 1 m for 70 N).  It is drawn *behind* the duct, its head touching the duct for
  ``f > 0`` (pushing), its tail there for ``f < 0`` (pulling back): the force's line of
  action passes through the pivot, and drawn from the pivot forward it would hide in the hull.
* The reference: a green path line of the hull origin (whole run, static) and, when an
  executed run is given, a transparent ghost vehicle at the reference pose.
* The executed run (a simulation log): the solid vehicle with its thrust arrow and an orange
  trail of the hull origin that grows with time.  Without an executed run the reference
  vehicle is drawn solid with the reference thrust.

Both trajectories are sampled on one time grid and become meshcat animation key frames
(one second of trajectory plays in ``1 / speed`` seconds); the exported page pauses at
``#t=<seconds>``, shows the playback time, frames the whole run at the start and has a
"camera follows the vehicle" toggle (``#follow=1``).  Transforms cross to meshcat as 4x4
matrices; animation quaternions are ``(x, y, z, w)`` as everywhere in this package.
:func:`serve` binds meshcat's web server to loopback by default (meshcat 0.3.2's own binds
all interfaces); :meth:`Playback.to_html` needs no server and no network.  Details: the
time grid, the camera, the conventions and the live server in ``docs/playback.md``.
"""

from __future__ import annotations

import base64
import json
import math
import os
import subprocess
import sys
import tempfile
import time
import warnings
import webbrowser
from dataclasses import dataclass
from pathlib import Path as _FsPath

import numpy as np
import pinocchio as pin

from ..io import atomic_write_text
from ..rotations import matrix_to_quat
from ..trajectory import Trajectory

__all__ = [
    "Playback",
    "LiveServer",
    "serve",
    "check_html_path",
    "demo_runs",
    "VehicleMismatchWarning",
    "HULL_COLOR",
    "DEFAULT_THRUST_SCALE",
]

HULL_COLOR = (1.0, 0.78, 0.0)  # the URDF's deepleng_yellow (RGB, 0..1)
DEFAULT_THRUST_SCALE = 1.0 / 70.0  # arrow length per newton [m/N]: full thrust = 1 m

_ARROW_COLOR = (0.9, 0.1, 0.1)
_REFERENCE_PATH_COLOR = (0.1, 0.85, 0.35)
_TRAIL_COLOR = (1.0, 0.45, 0.1)
_GHOST_OPACITY = 0.3
_MAX_TRAIL_SEGMENTS = 120  # trail pieces that appear one after another (keeps the page small)
_MAX_FRAMES = 200_000
_FOLLOW_DISTANCE = 5.0  # [m] camera to vehicle when following it (the hull is about 2.3 m long)
_ROOT = ("meshcat", "deepleng")


class VehicleMismatchWarning(UserWarning):
    """A trajectory was made for another vehicle (its URDF hash differs)."""


# ---------------------------------------------------------------------------------- helpers
def _color_int(rgb) -> int:
    r, g, b = (int(round(255 * min(max(float(c), 0.0), 1.0))) for c in rgb[:3])
    return (r << 16) | (g << 8) | b


def _rot_z(angle: float) -> np.ndarray:
    m = np.eye(4)
    c, s = math.cos(angle), math.sin(angle)
    m[:2, :2] = [[c, -s], [s, c]]
    return m


def _rot_x(angle: float) -> np.ndarray:
    m = np.eye(4)
    c, s = math.cos(angle), math.sin(angle)
    m[1:3, 1:3] = [[c, -s], [s, c]]
    return m


def _y_up(p) -> list:
    """World (x, y, z) in meshcat's camera frame (y up, rotated by Rx(pi/2)): (x, z, -y)."""
    return [float(p[0]), float(p[2]), float(-p[1])]


def _translation(p) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = p
    return m


@dataclass(frozen=True)
class _Visual:
    """One visual primitive attached to a link frame."""

    name: str
    frame: str
    placement: np.ndarray  # (4, 4) pose of the primitive in the link frame (URDF convention)
    kind: str  # "sphere" | "cylinder" | "box"
    size: tuple  # sphere (r,), cylinder (r, length) along its z, box (lx, ly, lz)
    rgba: tuple


def _vehicle_visuals(vehicle) -> list[_Visual]:
    """The URDF's visual primitives, each placed in its parent link frame."""
    gmodel = pin.buildGeomFromUrdfString(vehicle.model, vehicle.urdf_text, pin.VISUAL)
    out = []
    for g in gmodel.geometryObjects:
        frame = vehicle.model.frames[g.parentFrame]
        # g.placement is relative to the parent joint; re-express it in the link frame
        placement = (frame.placement.inverse() * g.placement).homogeneous
        geom = g.geometry
        kind = type(geom).__name__
        if kind == "Sphere":
            spec = ("sphere", (float(geom.radius),))
        elif kind == "Cylinder":
            spec = ("cylinder", (float(geom.radius), 2.0 * float(geom.halfLength)))
        elif kind == "Box":
            spec = ("box", tuple(float(v) for v in 2.0 * np.asarray(geom.halfSide)))
        else:
            warnings.warn(f"viewer: visual {g.name!r} is a {kind}, which is not drawn (only spheres, "
                          "cylinders and boxes are)", stacklevel=3)
            continue
        out.append(_Visual(g.name, frame.name, placement, spec[0], spec[1],
                           tuple(float(c) for c in g.meshColor)))
    if not out:
        raise ValueError("the vehicle's URDF has no drawable <visual> geometry")
    return out


def _meshcat_shape(visual: _Visual):
    """(meshcat geometry, extra 4x4 transform) for a primitive; meshcat cylinders run along
    y, URDF cylinders along z, hence the rotation about x."""
    import meshcat.geometry as mg

    if visual.kind == "sphere":
        return mg.Sphere(visual.size[0]), np.eye(4)
    if visual.kind == "cylinder":
        return mg.Cylinder(visual.size[1], visual.size[0]), _rot_x(math.pi / 2)
    return mg.Box(list(visual.size)), np.eye(4)


def _bounding_extent_x(visual: _Visual) -> float:
    """Smallest x reached by a primitive in its link frame (rough: its bounding sphere)."""
    if visual.kind == "sphere":
        radius = visual.size[0]
    elif visual.kind == "cylinder":
        radius = math.hypot(visual.size[0], 0.5 * visual.size[1])
    else:
        radius = 0.5 * float(np.linalg.norm(visual.size))
    return float(visual.placement[0, 3] - radius)


def _sign_continuous(quats: np.ndarray) -> np.ndarray:
    out = quats.copy()
    for k in range(1, len(out)):
        if out[k] @ out[k - 1] < 0.0:
            out[k] = -out[k]
    return out


# ------------------------------------------------------------------------------ commands
class _Track:
    """A three.js keyframe track in meshcat's animation JSON (times in frames)."""

    def __init__(self, name: str, jstype: str, frames, values):
        self.name, self.jstype, self.frames, self.values = name, jstype, list(frames), list(values)

    def lower(self) -> dict:
        return {"name": "." + self.name, "type": self.jstype,
                "keys": [{"time": float(f), "value": v} for f, v in zip(self.frames, self.values)]}


class _SetAnimation:
    """meshcat's ``set_animation`` command, built from raw tracks (one clip per path)."""

    def __init__(self, clips: dict, fps: float, play: bool = True, repetitions: int = 1):
        self.clips, self.fps, self.play, self.repetitions = clips, float(fps), play, repetitions

    def lower(self) -> dict:
        return {"type": "set_animation", "path": "",
                "options": {"play": self.play, "repetitions": self.repetitions},
                "animations": [{"path": "/" + "/".join(path),
                                "clip": {"fps": self.fps, "name": "default",
                                         "tracks": [t.lower() for t in tracks]}}
                               for path, tracks in self.clips.items()]}


def _path(*parts, root=_ROOT):
    """A meshcat scene path under this module's root (``root=()`` for meshcat's own nodes)."""
    from meshcat.path import Path

    return Path(tuple(root) + tuple(parts))


class Playback:
    """A reference trajectory (and optionally an executed run) ready to play in meshcat.

    Parameters
    ----------
    vehicle : deepleng_ctrl.Vehicle whose URDF visuals and kinematics are drawn.
    reference : Trajectory, the planned reference (drawn as a green path line; as a ghost
        vehicle when ``executed`` is given, else as the solid vehicle).
    executed : Trajectory or None, what the vehicle did (a simulation log): solid vehicle,
        thrust arrow from its inputs, growing orange trail.
    fps : float, key frames per second of trajectory time (0 < fps <= 240).
    speed : float > 0, playback speed factor (2.0 plays twice as fast as real time).
    thrust_scale : float > 0, arrow length per newton of thrust [m/N].

    Warns
    -----
    VehicleMismatchWarning if a trajectory's ``metadata["vehicle_sha256"]`` differs from
    ``vehicle.urdf_sha256`` (it was made for another vehicle).
    """

    def __init__(self, vehicle, reference: Trajectory, executed: Trajectory | None = None, fps: float = 30,
                 speed: float = 1.0, *, thrust_scale: float = DEFAULT_THRUST_SCALE):
        if not isinstance(reference, Trajectory):
            raise ValueError(f"reference must be a Trajectory, got {type(reference).__name__}")
        if executed is not None and not isinstance(executed, Trajectory):
            raise ValueError(f"executed must be a Trajectory or None, got {type(executed).__name__}")
        for name, value, upper in (("fps", fps, 240.0), ("speed", speed, 1e3), ("thrust_scale", thrust_scale, 1e3)):
            try:
                value = float(value)
            except (TypeError, ValueError):
                raise ValueError(f"{name} must be a number, got {value!r}") from None
            if not (math.isfinite(value) and 0.0 < value <= upper):
                raise ValueError(f"{name} must be in (0, {upper:g}], got {value!r}")
        self.vehicle = vehicle
        self.reference = reference
        self.executed = executed
        self.fps = float(fps)
        self.speed = float(speed)
        self.thrust_scale = float(thrust_scale)
        for label, traj in (("reference", reference), ("executed", executed)):
            if traj is None:
                continue
            sha = traj.metadata.get("vehicle_sha256")
            if sha is not None and sha != vehicle.urdf_sha256:
                warnings.warn(f"the {label} trajectory was made for another vehicle (vehicle_sha256 "
                              f"{str(sha)[:12]}... != this vehicle's {vehicle.urdf_sha256[:12]}...)",
                              VehicleMismatchWarning, stacklevel=2)
        starts = [reference.t0] + ([executed.t0] if executed is not None else [])
        ends = [reference.tf] + ([executed.tf] if executed is not None else [])
        self.t_start, self.t_end = min(starts), max(ends)
        n_frames = int(math.floor((self.t_end - self.t_start) * self.fps + 1e-9))
        if n_frames + 2 > _MAX_FRAMES:
            raise ValueError(f"{n_frames} key frames ({self.t_end - self.t_start:.1f} s at {self.fps:g} fps) "
                             f"is too many; lower fps")
        frames = np.arange(n_frames + 1, dtype=float)
        last = (self.t_end - self.t_start) * self.fps
        if last - frames[-1] > 1e-9:
            frames = np.append(frames, last)
        self._frames = frames  # key times in frames (clip time = frame / (fps * speed))
        self.times = self.t_start + frames / self.fps
        self._visuals = _vehicle_visuals(vehicle)
        self._commands = None
        self._view: dict = {}

    # -------------------------------------------------------------------- sampling
    def _frame_poses(self, traj: Trajectory, *, hold_end: bool = False):
        """World poses (4x4) of the frames that carry visuals, and inputs, at ``self.times``.
        ``hold_end`` (an executed run): after the log's end the vehicle stays where the log
        ends, with no thrust, rather than following the trajectory's continuation (a run that
        stopped early, e.g. diverged, is not shown flying on)."""
        model = self.vehicle.model
        data = model.createData()
        names = sorted({v.frame for v in self._visuals} | {self.vehicle.thruster_frame})
        ids = {n: model.getFrameId(n) for n in names}
        if hold_end:
            xs, us = traj.sample(np.minimum(self.times, traj.tf))
            us[self.times > traj.tf + 1e-9] = 0.0
        else:
            xs, us = traj.sample(self.times)
        poses = {n: np.empty((len(self.times), 4, 4)) for n in names}
        for k, x in enumerate(xs):
            pin.framesForwardKinematics(model, data, x[:model.nq])
            for n in names:
                poses[n][k] = data.oMf[ids[n]].homogeneous
        return poses, us

    # -------------------------------------------------------------------- scene
    def _vehicle_commands(self, name: str, ghost: bool, poses: dict, inputs, clips: dict) -> list:
        import meshcat.commands as mc
        import meshcat.geometry as mg

        cmds = []
        for vis in self._visuals:
            geometry, extra = _meshcat_shape(vis)
            rgb = vis.rgba[:3]
            opacity = _GHOST_OPACITY if ghost else vis.rgba[3]
            material = mg.MeshPhongMaterial(color=_color_int(rgb), opacity=opacity,
                                            transparent=opacity < 1.0, depthWrite=not ghost)
            shape_path = _path(name, vis.frame, vis.name, "shape")
            cmds.append(mc.SetObject(geometry, material, shape_path))
            cmds.append(mc.SetTransform(vis.placement @ extra, shape_path))
        for frame, pose in poses.items():
            path = _path(name, frame)
            cmds.append(mc.SetTransform(pose[0], path))
            quats = _sign_continuous(np.array([matrix_to_quat(m[:3, :3]) for m in pose]))
            clips[path.entries] = [
                _Track("position", "vector3", self._frames, pose[:, :3, 3].tolist()),
                _Track("quaternion", "quaternion", self._frames, quats.tolist()),
            ]
        if inputs is not None:
            cmds += self._arrow_commands(name, inputs, clips)
        return cmds

    def _arrow_commands(self, name: str, inputs, clips: dict) -> list:
        """Two unit arrows behind the duct (forward / reverse thrust), stretched along x."""
        import meshcat.commands as mc
        import meshcat.geometry as mg

        frame = self.vehicle.thruster_frame
        on_thruster = [v for v in self._visuals if v.frame == frame]
        anchor = min((_bounding_extent_x(v) for v in on_thruster), default=0.0) - 0.02
        material = mg.MeshPhongMaterial(color=_color_int(_ARROW_COLOR))
        cmds = []
        f = np.asarray(inputs)[:, 0]
        for direction, label in ((1.0, "thrust_forward"), (-1.0, "thrust_reverse")):
            # unit arrow on x in [-1, 0]: head at 0 pointing +x (forward), or head at -1 pointing -x
            node = _path(name, frame, label)
            turn = _rot_z(-math.pi / 2) if direction > 0 else _rot_z(math.pi / 2)  # meshcat y axis -> +-x
            shaft_c, head_c = (-0.6, -0.1) if direction > 0 else (-0.4, -0.9)
            cmds.append(mc.SetObject(mg.Cylinder(0.8, 0.02), material, node.append("shaft")))
            cmds.append(mc.SetTransform(_translation([shaft_c, 0.0, 0.0]) @ turn, node.append("shaft")))
            cmds.append(mc.SetObject(mg.Cylinder(0.2, radiusTop=0.0, radiusBottom=0.05), material,
                                     node.append("head")))
            cmds.append(mc.SetTransform(_translation([head_c, 0.0, 0.0]) @ turn, node.append("head")))
            length = np.maximum(direction * f, 0.0) * self.thrust_scale
            scale = [[float(max(s, 1e-6)), 1.0, 1.0] for s in length]  # a zero scale is a singular matrix
            cmds.append(mc.SetTransform(_translation([anchor, 0.0, 0.0]) @ np.diag(scale[0] + [1.0]), node))
            clips[node.entries] = [
                _Track("position", "vector3", self._frames, [[anchor, 0.0, 0.0]] * len(self._frames)),
                _Track("scale", "vector3", self._frames, scale),
            ]
        return cmds

    def _line(self, path, points: np.ndarray, rgb):
        import meshcat.commands as mc
        import meshcat.geometry as mg

        geometry = mg.PointsGeometry(np.ascontiguousarray(points.T, dtype=np.float32))
        return mc.SetObject(mg.Line(geometry, mg.LineBasicMaterial(color=_color_int(rgb), linewidth=2)), path=path)

    def _camera_commands(self, positions: np.ndarray) -> list:
        """Frame the run: meshcat 0.3.2's orbit camera always looks at the viewer's origin, so
        the world (this scene, meshcat's grid and axes) is shifted to put the run's centre
        there, and the camera is placed to see the whole run."""
        import meshcat.commands as mc

        lo, hi = positions.min(axis=0), positions.max(axis=0)
        centre = 0.5 * (lo + hi)
        extent = float(np.max(hi - lo)) + 3.5  # + a vehicle length
        shift = _translation(-centre)
        cmds = [mc.SetTransform(shift, _path()), mc.SetTransform(shift, _path("Grid", root=())),
                mc.SetTransform(shift, _path("Axes", root=()))]
        # side view from -y, a little behind and above; meshcat's camera sits in a y-up frame
        # rotated by Rx(pi/2) from the world, so world (a, b, c) is (a, c, -b) there
        direction = np.array([-0.25, -1.0, 0.35]) / np.linalg.norm([-0.25, -1.0, 0.35])
        overview = 0.8 * extent * direction
        follow = min(_FOLLOW_DISTANCE, 0.8 * extent) * direction
        self._view = {"centre": centre.tolist(), "overview_camera": _y_up(overview),
                      "follow_camera": _y_up(follow)}
        obj = _path("Cameras", "default", "rotated", "<object>", root=())
        return cmds + [mc.SetProperty("position", _y_up(overview), obj),
                       mc.SetProperty("far", float(max(100.0, 10.0 * extent)), obj)]

    def commands(self) -> list:
        """The meshcat commands (objects with ``.lower()``) that build the scene and its
        animation, in the order they are sent.  Built once and cached."""
        if self._commands is not None:
            return list(self._commands)
        clips: dict = {}
        cmds = []
        ref_poses, ref_u = self._frame_poses(self.reference)
        hull = self.vehicle.hydro.link
        cmds.append(self._line(_path("reference_path"), self.reference.x[:, :3], _REFERENCE_PATH_COLOR))
        all_positions = [ref_poses[hull][:, :3, 3]]
        if self.executed is None:
            cmds += self._vehicle_commands("reference", False, ref_poses, ref_u, clips)
        else:
            cmds += self._vehicle_commands("reference", True, ref_poses, None, clips)
            exe_poses, exe_u = self._frame_poses(self.executed, hold_end=True)
            cmds += self._vehicle_commands("executed", False, exe_poses, exe_u, clips)
            cmds += self._trail_commands(exe_poses[hull][:, :3, 3], clips)
            all_positions.append(exe_poses[hull][:, :3, 3])
        cmds += self._camera_commands(np.vstack(all_positions))
        self._view["follow_path"] = list(_path("reference" if self.executed is None else "executed", hull).entries)
        cmds.append(_SetAnimation(clips, fps=self.fps * self.speed, play=True))
        self._commands = cmds
        return list(cmds)

    def _trail_commands(self, positions: np.ndarray, clips: dict) -> list:
        """The executed path in pieces that become visible as the vehicle passes them."""
        n = len(positions)
        n_seg = int(min(_MAX_TRAIL_SEGMENTS, max(1, n - 1)))
        edges = np.unique(np.linspace(0, n - 1, n_seg + 1).round().astype(int))
        cmds = []
        last = float(self._frames[-1])
        for i, (a, b) in enumerate(zip(edges[:-1], edges[1:])):
            path = _path("executed_trail", f"seg{i:03d}")
            cmds.append(self._line(path, positions[a:b + 1], _TRAIL_COLOR))
            # hidden until the vehicle reaches the piece's end; a key at the clip's end keeps
            # every clip as long as the others
            appear = float(self._frames[b])
            frames, values = [0.0], [False]
            if appear > 0.0:
                frames.append(appear)
                values.append(True)
            else:
                values[0] = True
            if frames[-1] < last:
                frames.append(last)
                values.append(True)
            clips[path.entries] = [_Track("visible", "boolean", frames, values)]
        return cmds

    # -------------------------------------------------------------------- output
    def to_html(self) -> str:
        """The scene and its animation as one self-contained HTML page (no server, no network).

        The page defines ``window.deeplengSeek(t)`` (pause at trajectory time ``t`` [s]) and
        ``window.deeplengFollow(on)`` (camera follows the vehicle, or frames the whole run),
        honours ``#t=<seconds>`` and ``follow=1`` in the URL fragment, and shows the playback
        time in an overlay.
        """
        meta = self.reference.metadata
        title = f"deepleng playback: {meta.get('maneuver', 'trajectory')}"
        caption = (f"{_html_escape(title)} &middot; t = {self.t_start:.2f} .. {self.t_end:.2f} s &middot; "
                   f"speed &times;{self.speed:g}<br>"
                   "<span style='color:#1ad95a'>&#9644;</span> reference path"
                   + (" (transparent: reference vehicle)" if self.executed is not None else "")
                   + (" &middot; <span style='color:#ff7319'>&#9644;</span> executed trail"
                      if self.executed is not None else "")
                   + " &middot; <span style='color:#e61a1a'>&#10148;</span> thrust force on the vehicle "
                   f"({1.0 / self.thrust_scale:.0f} N per m), drawn behind the thruster"
                   "<br>Open Controls &rarr; Animations: play, pause, time, timeScale")
        commands = self.commands()
        return _page_html(commands, title=title, caption=caption, t0=self.t_start, speed=self.speed,
                          view=self._view, t_end=self.t_end)

    def save_html(self, path, overwrite: bool = False) -> _FsPath:
        """Write :meth:`to_html` to ``path`` atomically; refuses to overwrite an existing file
        unless ``overwrite=True`` (FileExistsError), and a name that is not a page
        (:func:`check_html_path`)."""
        return atomic_write_text(check_html_path(path), self.to_html(), overwrite=overwrite)

    def __repr__(self) -> str:
        exe = "" if self.executed is None else f", executed={self.executed!r}"
        return (f"Playback(reference={self.reference!r}{exe}, fps={self.fps:g}, speed={self.speed:g}, "
                f"{len(self.times)} key frames)")


def check_html_path(path) -> _FsPath:
    """``path`` as a Path if it names a page (``.html`` or ``.htm``, any case), else
    ValueError naming it: a playback page never lands in a trajectory or log file."""
    path = _FsPath(path)
    if path.suffix.lower() not in (".html", ".htm"):
        raise ValueError(f"{path}: the page must end in .html or .htm")
    return path


def _page_html(commands, *, title: str, caption: str, t0: float, speed: float, view: dict | None = None,
               t_end: float | None = None) -> str:
    """A self-contained meshcat page that runs ``commands`` (objects with ``.lower()``).

    ``view`` (from :meth:`Playback.commands`): the scene centre, the overview and follow camera
    positions and the scene path of the vehicle to follow; without it the page has no
    follow toggle.  The overlay shows the playback time (trajectory seconds, of ``t_end``)."""
    import umsgpack

    blobs = [base64.b64encode(umsgpack.packb(c.lower())).decode("ascii") for c in commands]
    timing = {"t0": float(t0), "speed": float(speed), "t_end": None if t_end is None else float(t_end)}
    follow = ("" if not view else '<label id="deepleng-follow-label"><input type="checkbox" id="deepleng-follow"> '
              "camera follows the vehicle</label>")
    return _PAGE.format(title=_html_escape(title), mainminjs=_viewer_js(), caption=caption, follow=follow,
                        commands=json.dumps(blobs), seek=json.dumps(timing), view=json.dumps(view or None))


def _html_escape(text: str) -> str:
    return str(text).replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;").replace('"', "&quot;")


def _viewer_js() -> str:
    """meshcat's bundled viewer (three.js inside)."""
    import meshcat

    path = _FsPath(meshcat.__file__).parent / "viewer" / "dist" / "main.min.js"
    js = path.read_text(encoding="utf-8")
    if "</script" in js.lower():
        raise RuntimeError(f"{path} contains '</script', which cannot be inlined in a page")
    return js


_PAGE = """<!DOCTYPE html>
<html>
<head><meta charset="utf-8"><title>{title}</title>
<style>
body {{ margin: 0; }}
#meshcat-pane {{ width: 100vw; height: 100vh; overflow: hidden; }}
#deepleng-caption {{ position: absolute; left: 8px; bottom: 8px; max-width: 70vw; padding: 4px 8px;
  font: 12px sans-serif; color: #eeeeee; background: rgba(0, 0, 0, 0.45); border-radius: 4px; }}
#deepleng-hud {{ position: absolute; left: 8px; top: 8px; padding: 4px 8px; font: 14px monospace;
  color: #ffffff; background: rgba(0, 0, 0, 0.5); border-radius: 4px; }}
#deepleng-hud label {{ font: 12px sans-serif; margin-left: 10px; cursor: pointer; }}
</style></head>
<body>
<div id="meshcat-pane"></div>
<div id="deepleng-caption">{caption}</div>
<div id="deepleng-hud"><span id="deepleng-time">t = -</span>{follow}</div>
<script>
{mainminjs}
</script>
<script>
var viewer = new MeshCat.Viewer(document.getElementById("meshcat-pane"));
(function () {{
  var commands = {commands};
  for (var i = 0; i < commands.length; i++) {{
    var s = atob(commands[i]);
    var bytes = new Uint8Array(s.length);
    for (var j = 0; j < s.length; j++) bytes[j] = s.charCodeAt(j);
    viewer.handle_command_bytearray(bytes);
  }}
  var timing = {seek};
  // show trajectory time t [s]: clip time is (t - t0) / speed
  window.deeplengSeek = function (t) {{
    var a = viewer.animator;
    a.pause();
    var clip = Math.max(0, (t - timing.t0) / timing.speed);
    a.seek(clip);
    a.display_progress(Math.min(clip, a.duration));
  }};
  // the camera: the overview frames the whole run (the scene shifted so that its centre is
  // at the orbit camera's pivot); following, the scene is shifted every frame so that the
  // vehicle is at the pivot and the camera is brought close
  var view = {view};
  var followBox = document.getElementById("deepleng-follow");
  function node(path) {{ return viewer.scene_tree.find(path).object; }}
  function shiftWorld(p) {{
    [["meshcat", "deepleng"], ["Grid"], ["Axes"]].forEach(function (path) {{
      node(path).position.set(-p[0], -p[1], -p[2]);
    }});
  }}
  function setCamera(pos) {{
    viewer.camera.position.set(pos[0], pos[1], pos[2]);
    if (viewer.controls) viewer.controls.update();
  }}
  window.deeplengFollow = function (on) {{
    if (!view) return;
    followBox.checked = !!on;
    setCamera(on ? view.follow_camera : view.overview_camera);
    if (!on) shiftWorld(view.centre);
    viewer.set_dirty();
  }};
  if (followBox) followBox.addEventListener("change", function () {{ window.deeplengFollow(followBox.checked); }});
  var timeText = document.getElementById("deepleng-time");
  var end = timing.t_end === null ? "" : " / " + timing.t_end.toFixed(2) + " s";
  function tick() {{
    var t = timing.t0 + viewer.animator.time * timing.speed;
    timeText.textContent = "t = " + t.toFixed(2) + " s" + end;
    if (view && followBox.checked) {{
      var p = node(view.follow_path).position;
      shiftWorld([p.x, p.y, p.z]);
      viewer.set_dirty();
    }}
    window.requestAnimationFrame(tick);
  }}
  function fromHash() {{
    var f = /(?:^|[#&])follow=([01])/.exec(window.location.hash);
    if (f) window.deeplengFollow(f[1] === "1");
    var m = /(?:^|[#&])t=([-+0-9.eE]+)/.exec(window.location.hash);
    if (m) window.deeplengSeek(parseFloat(m[1]));
  }}
  window.addEventListener("hashchange", fromHash);
  fromHash();
  tick();
}})();
</script>
</body>
</html>
"""


# ------------------------------------------------------------------------------ live server
def _bridge_main(host: str, port: str, parent_pid: str) -> None:
    """Entry point of the server subprocess: meshcat's bridge with the web server on ``host``.

    The server stops by itself when its parent process is gone (killed without closing it),
    so no orphaned server keeps a port open.
    """
    import tornado.ioloop
    from meshcat.servers.zmqserver import ZMQWebSocketBridge

    class _HostBridge(ZMQWebSocketBridge):
        def make_app(self):
            app = super().make_app()
            listen, bind = app.listen, self.host

            def listen_on_host(port, address=None, **kwargs):  # meshcat passes no address
                return listen(port, address=bind, **kwargs)

            app.listen = listen_on_host
            return app

    try:
        bridge = _HostBridge(host=host, port=None if port == "auto" else int(port))
    except Exception as exc:  # a busy port, an address not on this machine: one line for serve()
        print(f"error={type(exc).__name__}: {exc} (host {host}, port {port})", flush=True)
        sys.exit(2)
    parent = int(parent_pid)

    def stop_if_orphaned():
        if os.getppid() != parent:
            bridge.ioloop.stop()

    tornado.ioloop.PeriodicCallback(stop_if_orphaned, 500).start()
    print(f"zmq_url={bridge.zmq_url}", flush=True)
    print(f"web_url={bridge.web_url}", flush=True)
    try:
        bridge.run()
    except KeyboardInterrupt:
        pass


class LiveServer:
    """A running meshcat server (subprocess) showing a :class:`Playback`.

    Attributes
    ----------
    url : str, the page to open (``http://<host>:<port>/static/``).
    zmq_url : str, the server's command socket.
    host : str, the address both sockets are bound to.
    process : subprocess.Popen of the server.

    Use as a context manager, or call :meth:`close` (idempotent).
    """

    def __init__(self, process, url: str, zmq_url: str, host: str, log):
        self.process, self.url, self.zmq_url, self.host, self._log = process, url, zmq_url, host, log

    @property
    def port(self) -> int:
        return int(self.url.rsplit(":", 1)[1].split("/")[0])

    def send(self, commands) -> None:
        """Send meshcat commands (objects with ``.lower()``) to the server."""
        import umsgpack
        import zmq

        ctx = zmq.Context.instance()
        sock = ctx.socket(zmq.REQ)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.RCVTIMEO, 20000)
        sock.setsockopt(zmq.SNDTIMEO, 20000)
        try:
            sock.connect(self.zmq_url)
            for cmd in commands:
                data = cmd.lower()
                sock.send_multipart([data["type"].encode(), data["path"].encode(), umsgpack.packb(data)])
                try:
                    reply = sock.recv()
                except zmq.Again:
                    raise RuntimeError(f"meshcat server at {self.zmq_url} did not answer a {data['type']} "
                                       f"command within 20 s{self._diagnostics()}") from None
                if reply != b"ok":
                    raise RuntimeError(f"meshcat server refused a {data['type']} command: {reply!r}")
        finally:
            sock.close()

    def _diagnostics(self) -> str:
        code = self.process.poll()
        state = "running" if code is None else f"exited with code {code}"
        try:
            self._log.seek(0)
            text = self._log.read().decode("utf-8", "replace")[-2000:]
        except (OSError, ValueError):
            text = ""
        return f" (server {state}; its output: {text.strip() or '<none>'})"

    def close(self) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(timeout=5)
        try:
            self._log.close()
        except OSError:
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __repr__(self) -> str:
        return f"LiveServer(url={self.url!r}, running={self.process.poll() is None})"


def serve(playback: Playback, host: str = "127.0.0.1", port: int | None = None, open_browser: bool = False,
          *, timeout: float = 30.0) -> LiveServer:
    """Start a live meshcat server showing ``playback`` and return it (it runs until closed).

    Parameters
    ----------
    playback : Playback to show.
    host : address to bind the web and command sockets to; loopback unless given explicitly.
    port : web port; ``None`` takes the first free one from 7000 (meshcat's default).
    open_browser : open the page in the default browser.
    timeout : seconds to wait for the server to start.

    Returns
    -------
    LiveServer (``.url`` is the page; ``.close()`` stops the server).

    Raises
    ------
    ValueError for a bad argument; RuntimeError naming the reason if the server cannot start
    (the port is taken, the address is not this machine's) or does not answer.
    """
    if not isinstance(playback, Playback):
        raise ValueError(f"serve() needs a Playback, got {type(playback).__name__}")
    if not isinstance(host, str) or not host or any(c in host for c in "/ :"):
        raise ValueError(f"host must be an IPv4 address or host name, got {host!r}")
    if port is not None and not (isinstance(port, int) and 0 < port < 65536):
        raise ValueError(f"port must be an integer in 1..65535 or None, got {port!r}")
    commands = playback.commands()  # build before starting anything
    log = tempfile.TemporaryFile()
    code = "import sys; from deepleng_ctrl.viz.playback import _bridge_main; _bridge_main(*sys.argv[1:4])"
    process = subprocess.Popen([sys.executable, "-u", "-c", code, host, "auto" if port is None else str(port),
                                str(os.getpid())],
                               stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                               start_new_session=True, env=dict(os.environ))
    server = LiveServer(process, "", "", host, log)
    try:
        deadline = time.monotonic() + timeout
        urls = {}
        while time.monotonic() < deadline:
            log.seek(0)
            for line in log.read().decode("utf-8", "replace").splitlines():
                key, _, value = line.partition("=")
                if key in ("zmq_url", "web_url") and value:
                    urls[key] = value.strip()
            if len(urls) == 2:
                break
            if process.poll() is not None:
                log.seek(0)
                said = [ln.partition("=")[2] for ln in log.read().decode("utf-8", "replace").splitlines()
                        if ln.startswith("error=")]
                if said:  # the server's own one-line reason (busy port, no such address)
                    raise RuntimeError(f"the meshcat server could not start: {said[-1]}")
                raise RuntimeError(f"the meshcat server failed to start{server._diagnostics()}")
            time.sleep(0.05)
        else:
            raise RuntimeError(f"the meshcat server did not start within {timeout:g} s{server._diagnostics()}")
        server.url, server.zmq_url = urls["web_url"], urls["zmq_url"]
        server.send(commands)
    except BaseException:
        server.close()
        raise
    if open_browser:
        webbrowser.open(server.url, new=2)
    return server


# ------------------------------------------------------------------------------ demo data
def demo_runs(vehicle, seconds: float = 6.0, *, thrust: float = 40.0, pitch: float = 0.3, dt: float = 0.02):
    """An example reference and "executed" run for trying the viewer without a planner.

    Both start at rest and are open loop (fixed-step RK4 of :meth:`Vehicle.dynamics` in the
    package's chart): constant thrust ``thrust`` [N], the thruster pitch driven to ``pitch``
    [rad] by a PD on its joint torque (yaw held at 0).  The reference flies the nominal
    vehicle; the "executed" run a mismatched one (added mass x1.2, damping x1.5), so the two
    drift apart.

    Returns
    -------
    (reference, executed) : Trajectory, Trajectory with metadata kind "plan" / "simulation".
    """
    if not (math.isfinite(seconds) and 0.0 < seconds <= 600.0):
        raise ValueError(f"seconds must be in (0, 600], got {seconds!r}")
    if not (math.isfinite(dt) and 0.0 < dt <= 0.1):
        raise ValueError(f"dt must be in (0, 0.1], got {dt!r}")
    steps = int(round(seconds / dt))

    def run(model):
        def policy(x):
            return np.array([thrust, -2.0 * x[7] - 0.3 * x[15], -2.0 * (x[8] - pitch) - 0.3 * x[16]])

        x = model.neutral_state()
        xs, us = [x], [policy(x)]
        for _ in range(steps):
            u = policy(x)
            k1 = model.dynamics(x, u)
            k2 = model.dynamics(model.integrate(x, 0.5 * dt * k1), u)
            k3 = model.dynamics(model.integrate(x, 0.5 * dt * k2), u)
            k4 = model.dynamics(model.integrate(x, dt * k3), u)
            x = model.integrate(x, dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4))
            xs.append(x)
            us.append(policy(x))
        return np.arange(steps + 1) * dt, np.array(xs), np.array(us)

    meta = {"maneuver": "demo", "vehicle_sha256": vehicle.urdf_sha256}
    t, x, u = run(vehicle)
    reference = Trajectory(t, x, u, metadata=dict(meta, kind="plan"))
    t, x, u = run(vehicle.modified(added_mass_scale=1.2, damping_scale=1.5))
    executed = Trajectory(t, x, u, metadata=dict(meta, kind="simulation"))
    return reference, executed
