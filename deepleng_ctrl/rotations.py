"""Quaternion and rotation conventions: the one place where they are converted.

Conventions
-----------
* Pinocchio stores a free-flyer orientation as the quaternion ``(x, y, z, w)`` inside ``q``
  (``q[3:7]``).  ``pinocchio.Quaternion(w, x, y, z)`` takes ``w`` first.  meshcat and many
  plotting tools use ``(w, x, y, z)``.  Every array this package passes around uses
  Pinocchio's ``(x, y, z, w)``; convert with :func:`xyzw_to_wxyz` / :func:`wxyz_to_xyzw`.
* A quaternion ``(x, y, z, w)`` encodes ``R_WB`` (body axes expressed in the world frame).
* Roll-pitch-yaw angles are only for plots and printing, never for states:
  ``R = Rz(yaw) Ry(pitch) Rx(roll)``.  In the FLU body frame a positive pitch puts the nose
  *down*; :func:`elevation` gives the nose-up angle that people usually mean.

All functions accept a single quaternion ``(4,)`` or a stack ``(N, 4)``.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "xyzw_to_wxyz",
    "wxyz_to_xyzw",
    "quat_to_matrix",
    "matrix_to_quat",
    "quat_multiply",
    "quat_from_axis_angle",
    "quat_to_rpy",
    "rpy_to_quat",
    "slerp",
    "elevation",
    "skew",
]


def xyzw_to_wxyz(quat: np.ndarray) -> np.ndarray:
    """Reorder ``(..., 4)`` quaternions from Pinocchio's (x, y, z, w) to (w, x, y, z)."""
    quat = np.asarray(quat, dtype=float)
    return np.concatenate([quat[..., 3:4], quat[..., 0:3]], axis=-1)


def wxyz_to_xyzw(quat: np.ndarray) -> np.ndarray:
    """Reorder ``(..., 4)`` quaternions from (w, x, y, z) to Pinocchio's (x, y, z, w)."""
    quat = np.asarray(quat, dtype=float)
    return np.concatenate([quat[..., 1:4], quat[..., 0:1]], axis=-1)


def skew(w: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrix ``S(w)`` with ``S(w) @ y == cross(w, y)``; ``w`` is (3,)."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def quat_to_matrix(quat: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` from unit quaternions ``(..., 4)`` in (x, y, z, w)."""
    quat = np.asarray(quat, dtype=float)
    if quat.ndim == 0 or quat.shape[-1] != 4:
        raise ValueError(f"quaternions must have shape (..., 4) in (x, y, z, w), got shape {quat.shape}")
    if quat.shape == (4,):  # one quaternion (the control loop's case): floats, one array, ~5x faster
        x, y, z, w = quat.tolist()
        return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                         [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                         [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    x, y, z, w = (quat[..., i] for i in range(4))
    r = np.empty(quat.shape[:-1] + (3, 3))
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - z * w)
    r[..., 0, 2] = 2 * (x * z + y * w)
    r[..., 1, 0] = 2 * (x * y + z * w)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - x * w)
    r[..., 2, 0] = 2 * (x * z - y * w)
    r[..., 2, 1] = 2 * (y * z + x * w)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def matrix_to_quat(rot: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) with ``w >= 0`` from a rotation matrix (3, 3)."""
    rot = np.asarray(rot, dtype=float)
    if rot.shape != (3, 3):
        raise ValueError(f"rotation matrix must have shape (3, 3), got {rot.shape}")
    tr = np.trace(rot)
    if tr > 0.0:
        s = 2.0 * np.sqrt(tr + 1.0)
        quat = np.array([(rot[2, 1] - rot[1, 2]) / s, (rot[0, 2] - rot[2, 0]) / s,
                         (rot[1, 0] - rot[0, 1]) / s, 0.25 * s])
    else:
        i = int(np.argmax(np.diag(rot)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + rot[i, i] - rot[j, j] - rot[k, k])
        quat = np.empty(4)
        quat[i] = 0.25 * s
        quat[j] = (rot[j, i] + rot[i, j]) / s
        quat[k] = (rot[k, i] + rot[i, k]) / s
        quat[3] = (rot[k, j] - rot[j, k]) / s
    quat /= np.linalg.norm(quat)
    return quat if quat[3] >= 0 else -quat


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of (x, y, z, w) quaternions (rotation ``R_a R_b``)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    av, aw = a[..., :3], a[..., 3:4]
    bv, bw = b[..., :3], b[..., 3:4]
    vec = aw * bv + bw * av + np.cross(av, bv)
    w = aw * bw - np.sum(av * bv, axis=-1, keepdims=True)
    return np.concatenate([vec, w], axis=-1)


def quat_from_axis_angle(axis, angle: float) -> np.ndarray:
    """Quaternion (x, y, z, w) of a rotation by ``angle`` [rad] about ``axis`` (3,)."""
    axis = np.asarray(axis, dtype=float)
    n = np.linalg.norm(axis)
    if axis.shape != (3,) or not np.isfinite(n) or n == 0.0:
        raise ValueError(f"rotation axis must be a finite non-zero 3-vector, got {axis}")
    if not math.isfinite(float(angle)):
        raise ValueError(f"rotation angle must be a finite number [rad], got {angle!r}")
    half = 0.5 * float(angle)
    return np.concatenate([np.sin(half) * axis / n, [np.cos(half)]])


def rpy_to_quat(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Quaternion (x, y, z, w) of ``Rz(yaw) Ry(pitch) Rx(roll)`` (angles in rad)."""
    qx = quat_from_axis_angle([1.0, 0.0, 0.0], roll)
    qy = quat_from_axis_angle([0.0, 1.0, 0.0], pitch)
    qz = quat_from_axis_angle([0.0, 0.0, 1.0], yaw)
    return quat_multiply(qz, quat_multiply(qy, qx))


def quat_to_rpy(quat: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw ``(..., 3)`` [rad] of (x, y, z, w) quaternions (for plots only)."""
    r = quat_to_matrix(quat)
    roll = np.arctan2(r[..., 2, 1], r[..., 2, 2])
    pitch = np.arcsin(np.clip(-r[..., 2, 0], -1.0, 1.0))
    yaw = np.arctan2(r[..., 1, 0], r[..., 0, 0])
    return np.stack([roll, pitch, yaw], axis=-1)


def elevation(quat: np.ndarray) -> np.ndarray:
    """Nose-up angle [rad] of the body x axis above the world horizontal plane."""
    r = quat_to_matrix(quat)
    return np.arcsin(np.clip(r[..., 2, 0], -1.0, 1.0))


def slerp(q0: np.ndarray, q1: np.ndarray, s) -> np.ndarray:
    """Spherical interpolation between unit quaternions (x, y, z, w), ``s`` in [0, 1].

    Takes the short way round (``q`` and ``-q`` are the same rotation).  ``q0``, ``q1`` are
    (4,) or (N, 4); ``s`` is a scalar or (N,).
    """
    q0 = np.asarray(q0, dtype=float)
    q1 = np.asarray(q1, dtype=float)
    s = np.asarray(s, dtype=float)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0.0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_t = np.sin(theta)
    small = sin_t < 1e-9
    safe = np.where(small, 1.0, sin_t)
    w0 = np.where(small, 1.0 - s, np.sin((1.0 - s) * theta) / safe)
    w1 = np.where(small, s, np.sin(s * theta) / safe)
    out = w0 * q0 + w1 * q1
    return out / np.linalg.norm(out, axis=-1, keepdims=True)
