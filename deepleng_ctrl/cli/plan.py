"""``deepleng plan``: trajectory optimization from the command line.

    deepleng plan <maneuver or file.toml> --out traj.npz [--knots N] [--scheme S]
                  [--plot fig.png] [--force] [--quiet] [--urdf FILE] [--linear-solver NAME]
                  [--warm-start old.npz] [--repeat N] [--no-replay]

Progress: IPOPT's iteration table (objective, ``inf_pr`` = constraint violation,
``inf_du`` = dual infeasibility) unless ``--quiet``.  Exit status 0 on success; 2 when the
solver fails or the problem is infeasible (the message names IPOPT's status), for a bad
maneuver or option, or when an output file exists and ``--force`` is not given.  Nothing is
half-written: output files are checked before solving, the figure is rendered in memory,
and both files are written atomically after a successful solve, the figure first; if the
trajectory then cannot be written, the figure is put back as it was (removed, or its old
bytes restored under ``--force``), so a failed write leaves both files as they were.
"""

from __future__ import annotations

import sys
from pathlib import Path

__all__ = ["register", "run"]


def register(subparsers) -> None:
    """Add the ``plan`` sub-command to ``deepleng``'s sub-parsers."""
    from ..planning.maneuvers import BUILTIN_MANEUVERS, SCHEMES

    p = subparsers.add_parser(
        "plan", help="plan a maneuver by trajectory optimization (CasADi + IPOPT)",
        description="Plan a maneuver by direct transcription and save the trajectory (.npz).")
    p.add_argument("maneuver", help=f"built-in maneuver ({', '.join(sorted(BUILTIN_MANEUVERS))}) or a .toml file")
    p.add_argument("--out", required=True, help="output trajectory file (.npz)")
    p.add_argument("--knots", type=int, default=None, help="number of knots (default: the maneuver's)")
    p.add_argument("--scheme", choices=SCHEMES, default=None, help="integration scheme (default: the maneuver's)")
    p.add_argument("--plot", default=None, help="also write a figure (.png, .pdf or .svg)")
    p.add_argument("--force", action="store_true", help="overwrite existing output files")
    p.add_argument("--quiet", action="store_true", help="no IPOPT iteration output")
    p.add_argument("--urdf", default=None, help="vehicle URDF (default: the packaged deepleng.urdf)")
    p.add_argument("--linear-solver", default=None, choices=("mumps", "spral"),
                   help="IPOPT linear solver (default mumps; for spral set OMP_NUM_THREADS=1 in the environment)")
    p.add_argument("--warm-start", default=None, help="an earlier trajectory (.npz) as the initial guess")
    p.add_argument("--no-replay", action="store_true", help="skip the open-loop RK4 replay in the validation")
    p.add_argument("--repeat", type=int, default=1, metavar="N",
                   help="save N chained copies (e.g. a helix from quarter_helix); the maneuver must end in "
                        "its start state up to a rigid motion")
    p.set_defaults(func=run)


def run(args) -> int:
    """Run ``deepleng plan``; returns the exit status."""
    from .. import load_vehicle
    from ..io import check_target
    from ..planning.maneuvers import load_maneuver
    from ..planning.planner import PlanningError, plan, validation_summary
    from ..trajectory import Trajectory

    out = Path(args.out)
    if out.suffix != ".npz":
        raise ValueError(f"--out {out}: the trajectory file must end in .npz")
    check_target(out, args.force, "output file", "--force")
    plot_path = None
    if args.plot is not None:
        from ..viz.figures import check_figure_path

        plot_path = check_figure_path(args.plot)
        if plot_path.resolve() == out.resolve():
            raise ValueError("--plot and --out name the same file")
        check_target(plot_path, args.force, "figure", "--force")
    if args.repeat < 1:
        raise ValueError(f"--repeat must be >= 1, got {args.repeat}")
    if args.knots is not None and args.knots < 3:
        raise ValueError(f"--knots must be >= 3, got {args.knots}")
    maneuver = load_maneuver(args.maneuver)
    vehicle = load_vehicle(args.urdf)
    warm = Trajectory.load(args.warm_start) if args.warm_start else None
    options = {"linear_solver": args.linear_solver} if args.linear_solver else None
    knots = args.knots or maneuver.knots
    scheme = args.scheme or maneuver.scheme
    print(f"planning {maneuver.name!r}: {knots} knots, {scheme}, h in [{maneuver.h_min}, {maneuver.h_max}] s "
          f"(building the NLP ...)", flush=True)
    try:
        traj = plan(vehicle, maneuver, knots=knots, scheme=scheme, warm_start=warm, verbose=not args.quiet,
                    ipopt_options=options, replay_dt=None if args.no_replay else 1e-3)
    except PlanningError as exc:
        sys.stdout.flush()
        print(f"deepleng plan: error: {exc}", file=sys.stderr)
        print(f"deepleng plan: no output written (IPOPT status {exc.status})", file=sys.stderr)
        return 2
    meta = traj.metadata
    sys.stdout.flush()
    print(f"solved: status {meta['solver_status']}, {meta['iterations']} iterations, "
          f"{meta['solve_time']:.3f} s solve ({meta['build_time']:.2f} s build), cost {meta['cost']:.6g}, "
          f"duration {meta['duration']:.3f} s, h {meta['h']:.4f} s")
    report = meta["validation"]
    print(validation_summary(report))
    if args.repeat > 1:
        from ..planning.maneuvers import concatenate_quarters

        traj = concatenate_quarters(traj, args.repeat, tol=1e-6)
        print(f"chained {args.repeat} copies: {traj.n} knots, {traj.duration:.3f} s, end position "
              f"{traj.x[-1, :3].round(3)} m")
    fig_bytes = None
    if plot_path is not None:
        from ..viz.figures import plot_trajectory, render_figure

        fig_bytes = render_figure(plot_trajectory(traj), plot_path)
    _write_outputs(traj, out, plot_path, fig_bytes, args.force)
    if not report["ok"]:
        print("deepleng plan: warning: the validation found defects or bound violations above 1e-6 "
              "(see above)", file=sys.stderr)
    return 0


def _write_outputs(traj, out: Path, plot_path: Path | None, fig_bytes: bytes | None, force: bool) -> None:
    """Write the figure (if any), then the trajectory, each atomically; if the trajectory
    fails, the figure is restored to what it was (module docstring) and the error raised."""
    from ..io import atomic_write_bytes

    old = None  # the figure's bytes before this write (None: there was none)
    if fig_bytes is not None:
        old = plot_path.read_bytes() if plot_path.is_file() else None
        atomic_write_bytes(plot_path, fig_bytes, overwrite=force)  # a failure here changed nothing
    try:
        traj.save(out, overwrite=force)
    except BaseException:
        if fig_bytes is not None:
            if old is None:
                plot_path.unlink(missing_ok=True)
            else:
                atomic_write_bytes(plot_path, old, overwrite=True)
        raise
    print(f"wrote {out}")
    if fig_bytes is not None:
        print(f"wrote {plot_path}")
