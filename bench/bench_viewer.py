"""Benchmark: building the playback scene and its self-contained HTML.

For open-loop demo runs of several durations (reference + executed, 30 key frames/s) it
times :meth:`Playback.to_html` (scene commands + page, built fresh each repeat) against the
baseline of meshcat's own route to a static page: send the same commands to a running
meshcat server and ask it for ``static_html()`` (server start-up excluded).  Medians of
``--repeats`` runs; page sizes in MB.  Writes JSON to ``--out``.
"""

from __future__ import annotations

import platform

import zmq

from bench.common import bench_parser, machine_info, median_wall, write_results
from deepleng_ctrl import load_vehicle
from deepleng_ctrl.viz.playback import Playback, demo_runs, serve


def main(argv=None) -> int:
    parser = bench_parser(__doc__, "viewer", repeats=5)
    parser.add_argument("--durations", type=float, nargs="+", default=[5.0, 20.0, 60.0], help="run lengths [s]")
    parser.add_argument("--fps", type=float, default=30.0)
    args = parser.parse_args(argv)
    vehicle = load_vehicle()
    rows = []
    for seconds in args.durations:
        reference, executed = demo_runs(vehicle, seconds=seconds)

        def ours():
            return Playback(vehicle, reference, executed, fps=args.fps).to_html()

        ours_timing = median_wall(ours, args.repeats)
        t_ours, html = ours_timing.median, ours_timing.result
        pb = Playback(vehicle, reference, executed, fps=args.fps)
        with serve(pb) as server:  # the scene is already loaded once; re-sending overwrites it
            sock = zmq.Context.instance().socket(zmq.REQ)
            sock.setsockopt(zmq.LINGER, 0)
            sock.connect(server.zmq_url)

            def meshcat_route():
                server.send(Playback(vehicle, reference, executed, fps=args.fps).commands())
                sock.send(b"get_scene")
                return sock.recv().decode()

            base_timing = median_wall(meshcat_route, args.repeats)
            t_base, scene = base_timing.median, base_timing.result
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
              "machine": machine_info(), "rows": rows}
    write_results(args.out, result)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
