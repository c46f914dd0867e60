"""``deepleng view``: play a trajectory (and a simulation log) in the browser with meshcat.

::

    deepleng view traj.npz [--log run.npz] [--html out.html [--force]] [--open] [--speed S]
                  [--fps F] [--host H] [--port P] [--seconds N] [--urdf FILE]

``traj.npz`` is the reference (a :class:`deepleng_ctrl.trajectory.Trajectory` file),
``--log`` a simulation log (a Trajectory file with ``metadata["kind"] == "simulation"``),
drawn as the executed run.  With ``--html`` the scene is written to one self-contained HTML
file (no server needed to view it; refuses to overwrite without ``--force``); otherwise a
live meshcat server on 127.0.0.1 prints its URL and runs until Ctrl-C (or ``--seconds``).
See :mod:`deepleng_ctrl.viz.playback` for what is drawn.
"""

from __future__ import annotations

import contextlib
import ipaddress
import signal
import sys
import threading
import time
import warnings
from pathlib import Path

__all__ = ["register", "run"]


def register(subparsers) -> None:
    """Add the ``view`` sub-command to the ``deepleng`` parser."""
    p = subparsers.add_parser("view", help="play a trajectory in the browser (meshcat) or export it as HTML",
                              description="Play a trajectory (and a simulation log) in the browser with "
                                          "meshcat, or export it as one self-contained HTML file.")
    p.add_argument("trajectory", help="reference trajectory file (.npz)")
    p.add_argument("--log", default=None, help="simulation log (.npz, kind 'simulation') drawn as the executed run")
    p.add_argument("--html", default=None, metavar="OUT", help="write a self-contained HTML file instead of serving")
    p.add_argument("--force", action="store_true", help="overwrite an existing --html file")
    p.add_argument("--open", action="store_true", help="open the page in the default browser")
    p.add_argument("--speed", type=float, default=1.0, help="playback speed factor (default 1)")
    p.add_argument("--fps", type=float, default=30.0, help="key frames per trajectory second (default 30)")
    p.add_argument("--host", default="127.0.0.1", help="address of the live server (default 127.0.0.1, loopback)")
    p.add_argument("--port", type=int, default=None, help="web port of the live server (default: first free from 7000)")
    p.add_argument("--seconds", type=float, default=None, help="stop the live server after N seconds (default: Ctrl-C)")
    p.add_argument("--urdf", default=None, help="vehicle URDF (default: the packaged deepleng.urdf)")
    p.set_defaults(func=run)


@contextlib.contextmanager
def _sigterm_interrupts():
    """While serving, SIGTERM stops like Ctrl-C, so the server subprocess is closed too."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _is_loopback(host: str) -> bool:
    """``localhost`` or a loopback address (127.0.0.0/8)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def run(args) -> int:
    from .. import load_vehicle
    from ..trajectory import Trajectory
    from ..viz.playback import Playback, check_html_path, serve

    if args.seconds is not None and not (args.seconds > 0):
        raise ValueError(f"--seconds must be positive, got {args.seconds}")
    if args.html is not None and (args.seconds is not None or args.port is not None):
        raise ValueError("--seconds and --port apply to the live server, not to --html export")
    if args.html is not None:
        html = check_html_path(args.html)  # before loading anything
        for name, given in (("TRAJECTORY", args.trajectory), ("--log", args.log)):
            if given is not None and Path(given).resolve() == html.resolve():
                raise ValueError(f"--html {html} names the {name} input file")
    reference = Trajectory.load(args.trajectory)
    executed = None
    if args.log is not None:
        executed = Trajectory.load(args.log)
        kind = executed.metadata.get("kind")
        if kind != "simulation":
            raise ValueError(f"--log {args.log}: expected a simulation log (metadata kind 'simulation'), "
                             f"found kind {kind!r}")
    vehicle = load_vehicle(args.urdf)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        playback = Playback(vehicle, reference, executed, fps=args.fps, speed=args.speed)
    for w in caught:
        print(f"deepleng view: warning: {w.message}", file=sys.stderr)
    if args.html is not None:
        path = playback.save_html(args.html, overwrite=args.force)
        print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB, {len(playback.times)} key frames, "
              f"t = {playback.t_start:.2f} .. {playback.t_end:.2f} s, speed x{playback.speed:g})")
        if args.open:
            import webbrowser

            webbrowser.open(path.resolve().as_uri(), new=2)
        return 0
    if not _is_loopback(args.host):
        print(f"deepleng view: warning: serving on {args.host}, not loopback: other machines may connect",
              file=sys.stderr)
    try:
        server = serve(playback, host=args.host, port=args.port, open_browser=args.open)
    except RuntimeError as exc:  # the port is taken, the address is not this machine's ...
        print(f"deepleng view: error: {exc}", file=sys.stderr)
        return 1
    with server, _sigterm_interrupts():
        print(f"meshcat: {server.url}", flush=True)
        print("serving; Ctrl-C to stop" if args.seconds is None else f"serving for {args.seconds:g} s", flush=True)
        deadline = None if args.seconds is None else time.monotonic() + args.seconds
        try:
            while deadline is None or time.monotonic() < deadline:
                if server.process.poll() is not None:
                    print(f"deepleng view: error: the meshcat server stopped (exit code "
                          f"{server.process.returncode})", file=sys.stderr)
                    return 1
                time.sleep(0.2 if deadline is None else max(0.0, min(0.2, deadline - time.monotonic())))
        except KeyboardInterrupt:  # the normal way to stop a live server
            print("stopped", flush=True)
    return 0
