"""Paper-style figures of trajectories (Rust et al., Figures 3-8).

:func:`plot_trajectory` draws four panels against time: hull position (world x, y, z),
orientation (roll, pitch, yaw and the nose-up elevation, in degrees - for plots only; the
states hold quaternions; roll and yaw are left blank within 3 deg of +-90 deg pitch, where
they are undefined), thruster angles (psi, phi in degrees) and thrust f.  With
``reference=`` an executed run is overlaid on its reference (dashed), as in the paper's
Figures 6-8.  Figures are drawn with matplotlib's non-interactive Agg canvas (no display
needed, no global backend switch) and written atomically through :mod:`deepleng_ctrl.io`.
"""

from __future__ import annotations

import io as _io
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ..io import atomic_write_bytes
from ..rotations import elevation, quat_to_rpy

__all__ = ["FIGURE_SUFFIXES", "check_figure_path", "plot_trajectory", "render_figure", "save_figure"]


def _angles_deg(x: np.ndarray) -> np.ndarray:
    rpy = quat_to_rpy(x[:, 3:7])
    rpy[:, 2] = np.unwrap(rpy[:, 2])  # continuous heading through +-180 deg
    # roll and yaw are undefined at +-90 deg pitch (gimbal lock): blank them there instead
    # of drawing 180 deg jumps
    near_lock = np.cos(rpy[:, 1]) < 0.05
    rpy[near_lock, 0] = np.nan
    rpy[near_lock, 2] = np.nan
    return np.degrees(rpy)


FIGURE_SUFFIXES = (".png", ".pdf", ".svg")


def check_figure_path(path) -> Path:
    """``path`` as a Path if its suffix names a figure format (:data:`FIGURE_SUFFIXES`, any
    case), else ValueError naming it."""
    path = Path(path)
    if path.suffix.lower() not in FIGURE_SUFFIXES:
        raise ValueError(f"{path}: figure files must end in .png, .pdf or .svg")
    return path


def render_figure(fig: Figure, path, *, dpi: int = 120) -> bytes:
    """``fig`` rendered in memory in the format of ``path``'s suffix (:func:`check_figure_path`)."""
    buf = _io.BytesIO()
    fig.savefig(buf, format=check_figure_path(path).suffix.lower().lstrip("."), dpi=dpi)
    return buf.getvalue()


def save_figure(fig: Figure, path, *, overwrite: bool = False, dpi: int = 120) -> None:
    """Render ``fig`` to PNG/PDF/SVG bytes (by the file suffix) and write them atomically."""
    atomic_write_bytes(path, render_figure(fig, path, dpi=dpi), overwrite=overwrite)


def plot_trajectory(traj, path=None, reference=None, title=None, *, overwrite: bool = False,
                    labels=("executed", "reference")) -> Figure:
    """Position, orientation, thruster angles and thrust of ``traj`` against time.

    Parameters
    ----------
    traj : Trajectory (planned or simulated).
    path : optional file (.png/.pdf/.svg) to write the figure to (atomically; an existing
        file is refused unless ``overwrite``).
    reference : optional Trajectory drawn dashed underneath (e.g. the plan a controller tracked).
    title : figure title (default: the maneuver name from the metadata).
    labels : legend names of ``traj`` and ``reference`` when a reference is given.

    Returns
    -------
    matplotlib.figure.Figure (not attached to any pyplot state).
    """
    fig = Figure(figsize=(11, 7.5), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 2, sharex=True)
    colors = ("tab:blue", "tab:orange", "tab:green", "tab:red")
    runs = [(traj, "-", labels[0] if reference is not None else None)]
    if reference is not None:
        runs.insert(0, (reference, "--", labels[1]))
    for run, style, label in runs:
        t, x, u = run.t, run.x, run.u
        alpha = 0.8 if style == "--" else 1.0
        suffix = f" ({label})" if label else ""
        ax = axes[0, 0]
        for i, name in enumerate("xyz"):
            ax.plot(t, x[:, i], style, color=colors[i], alpha=alpha, label=f"{name}{suffix}")
        ax = axes[0, 1]
        ang = _angles_deg(x)
        for i, name in enumerate(("roll", "pitch (+ nose down)", "yaw")):
            ax.plot(t, ang[:, i], style, color=colors[i], alpha=alpha, label=f"{name}{suffix}")
        ax.plot(t, np.degrees(elevation(x[:, 3:7])), style, color=colors[3], alpha=alpha,
                label=f"elevation (nose up){suffix}")
        ax = axes[1, 0]
        ax.plot(t, np.degrees(x[:, 7]), style, color=colors[0], alpha=alpha, label=f"psi (yaw){suffix}")
        ax.plot(t, np.degrees(x[:, 8]), style, color=colors[1], alpha=alpha, label=f"phi (pitch){suffix}")
        ax = axes[1, 1]
        ax.plot(t, u[:, 0], style, color=colors[0], alpha=alpha, label=f"thrust f{suffix}")
    limits = traj.metadata.get("limits") or (reference.metadata.get("limits") if reference is not None else None)
    if limits:
        for bound in np.unique(np.concatenate([np.ravel(limits["angle_lower"]), np.ravel(limits["angle_upper"])])):
            axes[1, 0].axhline(np.degrees(bound), color="grey", lw=0.8, ls=":")  # both joints' stops
        for bound in limits["thrust"]:
            axes[1, 1].axhline(bound, color="grey", lw=0.8, ls=":")
    axes[0, 0].set_ylabel("position [m] (world, z up)")
    axes[0, 1].set_ylabel("orientation [deg]")
    axes[1, 0].set_ylabel("thruster angle [deg]")
    axes[1, 1].set_ylabel("thrust [N]")
    for ax in axes.ravel():
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    for ax in axes[1]:
        ax.set_xlabel("time [s]")
    meta = traj.metadata
    fig.suptitle(title or f"{meta.get('maneuver', 'trajectory')} "
                 f"({meta.get('scheme', meta.get('kind', ''))}, {traj.n} knots, {traj.duration:.2f} s)")
    if path is not None:
        save_figure(fig, path, overwrite=overwrite)
    return fig
