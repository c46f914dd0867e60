"""Benchmark: building the playback scene and its self-contained HTML.

For open-loop demo runs of several durations (reference + executed, 30 key frames/s) it
times :meth:`Playback.to_html` (scene commands + page, built fresh each repeat) against the
baseline of meshcat's own route to a static page: send the same commands to a running
meshcat server and ask it for ``static_html()`` (server start-up excluded).  Medians of
``--repeats`` runs; page sizes in MB.  Writes JSON to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import zmq

from deepleng_ctrl import load_vehicle
from deepleng_ctrl.io import atomic_write_text
from deepleng_ctrl.viz.playback import Playback, demo_runs, serve


def median_time(fn, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--durations", type=float, nargs="+", default=[5.0, 20.0, 60.0], help="run lengths [s]")
    parser.add_argument("--fps", type=float, default=30.0)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", default="bench/results/viewer.json")
    args = parser.parse_args(argv)
    vehicle = load_vehicle()
    rows = []
    for seconds in args.durations:
        reference, executed = demo_runs(vehicle, seconds=seconds)

        def ours():
            return Playback(vehicle, reference, executed, fps=args.fps).to_html()

        t_ours, html = median_time(ours, args.repeats)
        pb = Playback(vehicle, reference, executed, fps=args.fps)
        with serve(pb) as server:  # the scene is already loaded once; re-sending overwrites it
            sock = zmq.Context.instance().socket(zmq.REQ)
            sock.setsockopt(zmq.LINGER, 0)
            sock.connect(server.zmq_url)

            def meshcat_route():
                server.send(Playback(vehicle, reference, executed, fps=args.fps).commands())
                sock.send(b"get_scene")
                return sock.recv().decode()

            t_base, scene = median_time(meshcat_route, args.repeats)
            sock.close()
        rows.append({"seconds": seconds, "key_frames": len(pb.times), "to_html_s": t_ours,
                     "meshcat_server_static_html_s": t_base, "html_MB": len(html) / 1e6,
                     "meshcat_static_html_MB": len(scene) / 1e6})
    print(f"{'run [s]':>8} {'frames':>7} {'to_html [s]':>12} {'meshcat route [s]':>18} {'page [MB]':>10} "
          f"{'meshcat page [MB]':>18}")
    for r in rows:
        print(f"{r['seconds']:8.0f} {r['key_frames']:7d} {r['to_html_s']:12.3f} "
              f"{r['meshcat_server_static_html_s']:18.3f} {r['html_MB']:10.2f} {r['meshcat_static_html_MB']:18.2f}")
    result = {"benchmark": "viewer", "fps": args.fps, "repeats": args.repeats, "python": platform.python_version(),
              "machine": platform.machine(), "rows": rows}
    atomic_write_text(args.out, json.dumps(result, indent=2), overwrite=True)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
