"""Play a trajectory in the browser with meshcat, or export it as one self-contained HTML file.

Examples::

    python apps/playback.py --demo --html demo.html        # no planner needed: an open-loop example
    python apps/playback.py plan.npz --log run.npz          # live server on 127.0.0.1, Ctrl-C to stop
    python apps/playback.py plan.npz --html plan.html --speed 2

The reference is drawn as a green path (and a transparent ghost when a log is given), the
executed run as the solid vehicle with an orange trail, the thrust as a red arrow (the force
on the vehicle, drawn behind the thruster).  Same engine as ``deepleng view``
(:mod:`deepleng_ctrl.viz.playback`).
"""

from __future__ import annotations

import argparse
import sys
import time

from deepleng_ctrl import load_vehicle
from deepleng_ctrl.trajectory import Trajectory
from deepleng_ctrl.viz.playback import Playback, demo_runs, serve


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("trajectory", nargs="?", help="reference trajectory (.npz)")
    parser.add_argument("--log", help="simulation log (.npz) drawn as the executed run")
    parser.add_argument("--demo", action="store_true", help="play a built-in open-loop example instead of files")
    parser.add_argument("--html", help="write a self-contained HTML file instead of serving")
    parser.add_argument("--force", action="store_true", help="overwrite an existing --html file")
    parser.add_argument("--speed", type=float, default=1.0, help="playback speed factor (default 1)")
    parser.add_argument("--seconds", type=float, default=None, help="stop the live server after N seconds")
    parser.add_argument("--open", action="store_true", help="open the page in the default browser")
    args = parser.parse_args(argv)
    if args.demo == (args.trajectory is not None):
        parser.error("give either a trajectory file or --demo")
    vehicle = load_vehicle()
    try:
        if args.demo:
            reference, executed = demo_runs(vehicle)
        else:
            reference = Trajectory.load(args.trajectory)
            executed = Trajectory.load(args.log) if args.log else None
            if executed is not None and executed.metadata.get("kind") != "simulation":
                raise ValueError(f"--log {args.log}: expected a simulation log, found kind "
                                 f"{executed.metadata.get('kind')!r}")
        playback = Playback(vehicle, reference, executed, speed=args.speed)
        if args.html:
            print(f"wrote {playback.save_html(args.html, overwrite=args.force)}")
            return 0
    except (ValueError, FileNotFoundError, FileExistsError) as exc:
        print(f"playback: error: {exc}", file=sys.stderr)
        return 2
    with serve(playback, open_browser=args.open) as server:
        print(f"meshcat: {server.url}", flush=True)
        deadline = None if args.seconds is None else time.monotonic() + args.seconds
        try:
            while (deadline is None or time.monotonic() < deadline) and server.process.poll() is None:
                time.sleep(0.2)
        except KeyboardInterrupt:
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
