"""Tests of the meshcat playback (no browser: see test_browser.py for the rendered pages).

The scene commands are decoded and checked against independent hand computations: hull
poses from the states, the thruster pose from the joint angles (pivot at x = -1.325 m,
yaw about hull z, pitch about the yawed y), arrow lengths from the thrust, trail timing.
"""

from __future__ import annotations

import base64
import json
import re
import socket
import sys
import urllib.request
import warnings

import numpy as np
import pytest
import umsgpack

from deepleng_ctrl.viz import playback as viewer
from deepleng_ctrl.cli import main as cli_main
from deepleng_ctrl.rotations import quat_to_matrix, rpy_to_quat
from deepleng_ctrl.trajectory import Trajectory
from deepleng_ctrl.viz.playback import HULL_COLOR, Playback, VehicleMismatchWarning, demo_runs, serve

PIVOT = np.array([-1.325, 0.0, 0.0])


def rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_y(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


@pytest.fixture(scope="module")
def runs(vehicle):
    return demo_runs(vehicle, seconds=3.0)


def swinging_trajectory(vehicle, n=25, duration=2.4, sha=None):
    """Hand-built states: moving, turning hull, thruster swinging, thrust changing sign."""
    t = np.linspace(0.0, duration, n)
    lim = vehicle.limits
    xs, us = [], []
    for k, tk in enumerate(t):
        quat = rpy_to_quat(0.3 * np.sin(tk), 0.4 * tk, -0.8 * tk)
        psi = 0.9 * lim.angle_upper[0] * np.sin(2.0 * tk)
        phi = 0.9 * lim.angle_lower[1] * np.cos(1.5 * tk)
        xs.append(vehicle.make_state(position=(0.5 * tk, -0.2 * tk, 0.1 * tk ** 2), quaternion=quat,
                                     thruster=(psi, phi)))
        us.append([70.0 * np.cos(1.3 * tk), 0.0, 0.0])
    meta = {"kind": "plan", "maneuver": "swing"}
    if sha is not None:
        meta["vehicle_sha256"] = sha
    return Trajectory(t, np.array(xs), np.array(us), metadata=meta)


def lowered(playback):
    return [c.lower() for c in playback.commands()]


def animation_of(playback):
    anim = [c for c in lowered(playback) if c["type"] == "set_animation"]
    assert len(anim) == 1
    return anim[0]


def tracks(playback, path):
    for a in animation_of(playback)["animations"]:
        if a["path"] == path:
            return {t["name"]: t for t in a["clip"]["tracks"]}
    raise AssertionError(f"no animation clip for {path}")


def track_values(track):
    return np.array([k["value"] for k in track["keys"]], dtype=float)


# ------------------------------------------------------------------------------ geometry
def test_visuals_come_from_the_urdf(vehicle):
    visuals = viewer._vehicle_visuals(vehicle)
    kinds = sorted((v.frame, v.kind) for v in visuals)
    assert kinds == [("hull", "cylinder"), ("hull", "sphere"), ("hull", "sphere"),
                     ("thruster", "cylinder"), ("thruster", "sphere")]
    hull = [v for v in visuals if v.frame == "hull"]
    for v in hull:
        assert np.allclose(v.rgba, HULL_COLOR + (1.0,), atol=1e-6)
    body = next(v for v in hull if v.kind == "cylinder")
    assert body.size == pytest.approx((0.14, 2.72))
    # URDF rpy (0, pi/2, 0): the cylinder's z axis lies along the hull's x axis
    assert np.allclose(body.placement[:3, 2], [1.0, 0.0, 0.0], atol=1e-9)
    noses = sorted(v.placement[0, 3] for v in hull if v.kind == "sphere")
    assert noses == pytest.approx([-1.36, 1.36])
    duct = next(v for v in visuals if v.frame == "thruster" and v.kind == "cylinder")
    assert duct.placement[0, 3] == pytest.approx(-0.12)  # behind the pivot, in the thruster frame


def test_hull_and_thruster_tracks_follow_the_states(vehicle):
    traj = swinging_trajectory(vehicle)
    pb = Playback(vehicle, traj, fps=10)
    assert len(pb.times) == 25 and pb.times[-1] == pytest.approx(2.4)
    xs, _ = traj.sample(pb.times)
    hull = tracks(pb, "/meshcat/deepleng/reference/hull")
    thr = tracks(pb, "/meshcat/deepleng/reference/thruster")
    p_h, q_h = track_values(hull[".position"]), track_values(hull[".quaternion"])
    p_t, q_t = track_values(thr[".position"]), track_values(thr[".quaternion"])
    assert hull[".quaternion"]["type"] == "quaternion" and hull[".position"]["type"] == "vector3"
    for k, x in enumerate(xs):
        r_wb = quat_to_matrix(x[3:7])
        assert np.allclose(p_h[k], x[:3], atol=1e-9)
        # three.js keys are (x, y, z, w), the package's order
        assert np.allclose(quat_to_matrix(q_h[k]), r_wb, atol=1e-9)
        # thruster: pivot on the hull axis, yaw about hull z then pitch about the yawed y
        assert np.allclose(p_t[k], x[:3] + r_wb @ PIVOT, atol=1e-9)
        assert np.allclose(quat_to_matrix(q_t[k]), r_wb @ rot_z(x[7]) @ rot_y(x[8]), atol=1e-9)
    # sign-continuous keys (three.js slerps key to key)
    assert np.all(np.sum(q_h[1:] * q_h[:-1], axis=1) > 0.0)


def test_thrust_arrow_scales_with_f_and_points_along_thruster_x(vehicle):
    traj = swinging_trajectory(vehicle)
    pb = Playback(vehicle, traj, fps=10, thrust_scale=0.02)
    _, us = traj.sample(pb.times)
    f = us[:, 0]
    assert f.max() > 10.0 and f.min() < -10.0
    fwd = track_values(tracks(pb, "/meshcat/deepleng/reference/thruster/thrust_forward")[".scale"])
    rev = track_values(tracks(pb, "/meshcat/deepleng/reference/thruster/thrust_reverse")[".scale"])
    assert np.allclose(fwd[:, 0], np.maximum(0.02 * f, 1e-6), atol=1e-12)
    assert np.allclose(rev[:, 0], np.maximum(-0.02 * f, 1e-6), atol=1e-12)
    assert np.allclose(fwd[:, 1:], 1.0) and np.allclose(rev[:, 1:], 1.0)
    # the unit arrows: forward head (cone tip) at x = 0 pointing +x, reverse tip at x = -1 pointing -x;
    # meshcat cones point along their local +y
    cmds = {c["path"]: c for c in lowered(pb) if c["type"] == "set_transform"}
    for label, tip_dir, tip_x in (("thrust_forward", 1.0, 0.0), ("thrust_reverse", -1.0, -1.0)):
        m = np.array(cmds[f"/meshcat/deepleng/reference/thruster/{label}/head"]["matrix"]).reshape(4, 4).T
        axis = m[:3, :3] @ np.array([0.0, 1.0, 0.0])
        assert np.allclose(axis, [tip_dir, 0.0, 0.0], atol=1e-12)
        assert m[0, 3] + 0.1 * axis[0] == pytest.approx(tip_x)  # cone of height 0.2 centred at m[0, 3]
        # anchored behind the duct (the duct reaches x = -0.2 in the thruster frame)
        anchor = track_values(tracks(pb, f"/meshcat/deepleng/reference/thruster/{label}")[".position"])
        assert np.all(anchor[:, 0] < -0.2) and np.allclose(anchor[:, 1:], 0.0)


def test_an_executed_run_that_stopped_early_stays_where_it_stopped(vehicle):
    """A log that ends before the reference (a diverged run) is held at its last state with
    no thrust, not extrapolated along the log's continuation."""
    ref = swinging_trajectory(vehicle)
    short = Trajectory(ref.t[:9], ref.x[:9], ref.u[:9], metadata={"kind": "simulation"})
    pb = Playback(vehicle, ref, short, fps=10)
    after = pb.times > short.tf + 1e-9
    assert after.sum() > 5
    hull = track_values(tracks(pb, "/meshcat/deepleng/executed/hull")[".position"])
    np.testing.assert_allclose(hull[after], np.tile(short.x[-1, :3], (after.sum(), 1)), atol=1e-12)
    fwd = track_values(tracks(pb, "/meshcat/deepleng/executed/thruster/thrust_forward")[".scale"])
    rev = track_values(tracks(pb, "/meshcat/deepleng/executed/thruster/thrust_reverse")[".scale"])
    assert np.allclose(fwd[after, 0], 1e-6) and np.allclose(rev[after, 0], 1e-6)  # no arrow
    ref_hull = track_values(tracks(pb, "/meshcat/deepleng/reference/hull")[".position"])
    np.testing.assert_allclose(ref_hull[-1], ref.x[-1, :3], atol=1e-9)  # the reference plays on


def test_ghost_reference_and_growing_trail(vehicle, runs):
    reference, executed = runs
    pb = Playback(vehicle, reference, executed, fps=20, speed=2.0)
    objs = {c["path"]: c for c in lowered(pb) if c["type"] == "set_object"}
    ghost = objs["/meshcat/deepleng/reference/hull/hull_0/shape"]["object"]["materials"][0]
    solid = objs["/meshcat/deepleng/executed/hull/hull_0/shape"]["object"]["materials"][0]
    assert ghost["transparent"] and ghost["opacity"] == pytest.approx(0.3)
    assert not solid["transparent"] and solid["opacity"] == 1.0
    assert solid["color"] == 0xFFC700  # (1.0, 0.78, 0.0)
    assert "/meshcat/deepleng/reference/thruster/thrust_forward/head" not in objs  # arrow only on the executed
    assert "/meshcat/deepleng/executed/thruster/thrust_forward/head" in objs
    anim = animation_of(pb)
    assert anim["options"]["play"] is True
    clips = anim["animations"]
    assert {c["clip"]["fps"] for c in clips} == {40.0}  # fps * speed: 1 s of trajectory plays in 0.5 s
    last = float(pb._frames[-1])
    assert all(max(k["time"] for t in c["clip"]["tracks"] for k in t["keys"]) == pytest.approx(last) for c in clips)
    trail = sorted(c["path"] for c in clips if "/executed_trail/" in c["path"])
    assert len(trail) >= 10
    appear = []
    for path in trail:
        keys = tracks(pb, path)[".visible"]["keys"]
        assert keys[0]["time"] == 0.0 and keys[-1]["value"] is True
        appear.append(next(k["time"] for k in keys if k["value"]))
    assert np.all(np.diff(appear) > 0) and appear[-1] == pytest.approx(last)
    # each piece holds the executed positions up to the frame where it appears
    hull = track_values(tracks(pb, "/meshcat/deepleng/executed/hull")[".position"])
    seg = objs[trail[3]]["object"]["geometries"][0]["data"]["attributes"]["position"]
    assert seg["itemSize"] == 3
    end_frame = int(round(appear[3]))
    pts = np.frombuffer(bytes(seg["array"].data), dtype=np.float32).reshape(-1, 3)
    assert np.allclose(pts[-1], hull[end_frame], atol=1e-5)
    # the reference path is the reference's knots
    ref_line = objs["/meshcat/deepleng/reference_path"]["object"]["geometries"][0]["data"]["attributes"]["position"]
    ref_pts = np.frombuffer(bytes(ref_line["array"].data), dtype=np.float32).reshape(-1, 3)
    assert np.allclose(ref_pts, reference.x[:, :3], atol=1e-5)


def test_time_grid_spans_both_runs(vehicle, runs):
    reference, executed = runs
    late = Trajectory(executed.t + 0.5, executed.x, executed.u, metadata=executed.metadata)
    pb = Playback(vehicle, reference, late, fps=10)
    assert pb.t_start == 0.0 and pb.t_end == pytest.approx(late.tf)
    assert np.allclose(np.diff(pb.times), 0.1)
    hull = track_values(tracks(pb, "/meshcat/deepleng/executed/hull")[".position"])
    assert np.allclose(hull[:6], late.x[0, :3])  # held before the log starts


# ------------------------------------------------------------------------------ HTML
def html_blobs(html):
    m = re.search(r"var commands = (\[.*?\]);", html, re.S)
    return json.loads(m.group(1))


def test_html_is_self_contained_and_carries_the_commands(vehicle, runs, tmp_path):
    reference, executed = runs
    pb = Playback(vehicle, reference, executed)
    html = pb.to_html()
    import meshcat

    js = (viewer._FsPath(meshcat.__file__).parent / "viewer" / "dist" / "main.min.js").read_text()
    assert js in html
    assert not re.search(r"""(src|href)\s*=\s*["']?\s*(https?:)?//""", html), "page references the network"
    assert "fetch(" not in html.replace(js, "")
    decoded = [umsgpack.unpackb(base64.b64decode(b)) for b in html_blobs(html)]
    assert [d["type"] for d in decoded] == [c["type"] for c in lowered(pb)]
    assert decoded[-1]["type"] == "set_animation"
    assert "window.deeplengSeek" in html and "#t=" not in html.split("<script>")[0]
    with pytest.raises(ValueError, match="must end in .html"):
        pb.save_html(tmp_path / "run.npz")  # a page never lands in a trajectory's name
    out = pb.save_html(tmp_path / "run.html")
    assert out.read_text() == html
    with pytest.raises(FileExistsError):
        pb.save_html(tmp_path / "run.html")
    Playback(vehicle, reference).save_html(tmp_path / "run.html", overwrite=True)
    assert out.read_text() != html


def test_html_scene_matches_meshcat_static_html(vehicle):
    """The export holds exactly the commands meshcat's own server puts in ``static_html()``."""
    pb = Playback(vehicle, swinging_trajectory(vehicle), fps=5)
    mine = set(html_blobs(pb.to_html()))
    with serve(pb) as server:
        import zmq

        sock = zmq.Context.instance().socket(zmq.REQ)
        sock.setsockopt(zmq.RCVTIMEO, 20000)
        sock.setsockopt(zmq.LINGER, 0)
        sock.connect(server.zmq_url)
        sock.send(b"get_scene")
        scene = sock.recv().decode()
        sock.close()
    theirs = set(re.findall(r'fetch\("data:application/octet-binary;base64,([^"]+)"\)', scene))
    assert theirs == mine


# ------------------------------------------------------------------------------ bad input
def test_bad_arguments_are_rejected(vehicle, runs):
    reference, _ = runs
    with pytest.raises(ValueError, match="reference must be a Trajectory"):
        Playback(vehicle, reference.x)
    with pytest.raises(ValueError, match="executed must be"):
        Playback(vehicle, reference, "run.npz")
    for kwargs, word in (({"fps": 0}, "fps"), ({"speed": -1.0}, "speed"), ({"speed": float("nan")}, "speed"),
                         ({"fps": "fast"}, "fps"), ({"thrust_scale": 0.0}, "thrust_scale")):
        with pytest.raises(ValueError, match=word):
            Playback(vehicle, reference, **kwargs)
    with pytest.raises(ValueError, match="host"):
        serve(Playback(vehicle, reference), host="0.0.0.0:80")
    with pytest.raises(ValueError, match="port"):
        serve(Playback(vehicle, reference), port=70000)
    with pytest.raises(ValueError, match="Playback"):
        serve(reference)


def test_trajectory_of_another_vehicle_warns(vehicle):
    with pytest.warns(VehicleMismatchWarning, match="another vehicle"):
        Playback(vehicle, swinging_trajectory(vehicle, sha="0" * 64))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        Playback(vehicle, swinging_trajectory(vehicle, sha=vehicle.urdf_sha256))
        Playback(vehicle, swinging_trajectory(vehicle))  # no hash: nothing to compare


# ------------------------------------------------------------------------------ CLI
@pytest.fixture()
def files(runs, tmp_path, vehicle):
    reference, executed = runs
    ref, log = tmp_path / "ref.npz", tmp_path / "log.npz"
    reference.save(ref)
    executed.save(log)
    return ref, log


def test_cli_html_export_and_overwrite(files, tmp_path, capsys):
    ref, log = files
    out = tmp_path / "out.html"
    assert cli_main(["view", str(ref), "--log", str(log), "--html", str(out), "--speed", "2"]) == 0
    first = out.read_text()
    assert "MeshCat.Viewer" in first and '"speed": 2.0' in first
    assert cli_main(["view", str(ref), "--html", str(out)]) == 2
    assert "exists" in capsys.readouterr().err
    assert out.read_text() == first  # untouched
    assert cli_main(["view", str(ref), "--html", str(out), "--force"]) == 0
    assert out.read_text() != first
    # the page must be .html, and never one of the inputs (even with --force)
    before = log.read_bytes()
    assert cli_main(["view", str(ref), "--log", str(log), "--html", str(log), "--force"]) == 2
    assert "must end in .html" in capsys.readouterr().err and log.read_bytes() == before
    same = tmp_path / "ref_copy.html"
    same.write_bytes(ref.read_bytes())
    assert cli_main(["view", str(same), "--html", str(same), "--force"]) == 2
    assert "names the TRAJECTORY input file" in capsys.readouterr().err


def test_cli_bad_input(files, tmp_path, capsys, runs):
    ref, log = files
    assert cli_main(["view", str(tmp_path / "missing.npz")]) == 2
    assert "not found" in capsys.readouterr().err
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"this is not an npz file")
    assert cli_main(["view", str(junk), "--html", str(tmp_path / "a.html")]) == 2
    assert "junk.npz" in capsys.readouterr().err
    other = tmp_path / "other.npz"
    np.savez(other, a=np.zeros(3))
    assert cli_main(["view", str(other), "--html", str(tmp_path / "a.html")]) == 2
    assert "expected a 'deepleng_ctrl.trajectory' file" in capsys.readouterr().err
    # --log must be a simulation log
    assert cli_main(["view", str(ref), "--log", str(ref), "--html", str(tmp_path / "a.html")]) == 2
    assert "simulation log" in capsys.readouterr().err
    assert not (tmp_path / "a.html").exists()
    # a trajectory of another vehicle: warned, still shown
    reference, _ = runs
    foreign = tmp_path / "foreign.npz"
    Trajectory(reference.t, reference.x, reference.u, metadata=dict(reference.metadata, vehicle_sha256="ab" * 32)
               ).save(foreign)
    assert cli_main(["view", str(foreign), "--html", str(tmp_path / "b.html")]) == 0
    assert "warning: the reference trajectory was made for another vehicle" in capsys.readouterr().err
    assert cli_main(["view", str(ref), "--html", str(tmp_path / "c.html"), "--seconds", "2"]) == 2


def test_cli_live_server_runs_for_given_seconds(files, capsys):
    ref, log = files
    assert cli_main(["view", str(ref), "--log", str(log), "--seconds", "0.5"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"meshcat: http://127\.0\.0\.1:\d+/static/", out)


def test_cli_live_server_on_a_taken_port_says_so_in_one_line(files, capsys):
    ref, _ = files
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert cli_main(["view", str(ref), "--port", str(port), "--seconds", "0.5"]) == 1
    err = capsys.readouterr().err
    assert "the meshcat server could not start" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1, err


# ------------------------------------------------------------------------------ live server
def listening_addresses(port: int) -> set:
    """Local addresses with a listening TCP socket on ``port`` (Linux /proc)."""
    found = set()
    for name, width in (("/proc/net/tcp", 8), ("/proc/net/tcp6", 32)):
        try:
            lines = open(name).read().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            addr, hex_port = fields[1].split(":")
            if fields[3] == "0A" and int(hex_port, 16) == port:  # 0A = LISTEN
                found.add(addr if width == 32 else socket.inet_ntoa(bytes.fromhex(addr)[::-1]))
    return found


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/net/tcp")
def test_live_server_binds_loopback_only(vehicle, runs):
    reference, executed = runs
    with serve(Playback(vehicle, reference, executed)) as server:
        assert server.url.startswith("http://127.0.0.1:") and server.zmq_url.startswith("tcp://127.0.0.1:")
        zmq_port = int(server.zmq_url.rsplit(":", 1)[1])
        assert listening_addresses(server.port) == {"127.0.0.1"}
        assert listening_addresses(zmq_port) == {"127.0.0.1"}
        with urllib.request.urlopen(server.url, timeout=10) as resp:
            page = resp.read().decode()
        assert resp.status == 200 and "MeshCat.Viewer" in page
        process = server.process
    assert process.poll() is not None  # stopped on exit
    assert listening_addresses(server.port) == set()


def test_view_is_centred_on_the_run(vehicle):
    """meshcat's camera orbits the viewer origin: the world is shifted by minus the run's centre."""
    traj = swinging_trajectory(vehicle)
    pb = Playback(vehicle, traj, fps=10)
    hull = track_values(tracks(pb, "/meshcat/deepleng/reference/hull")[".position"])
    centre = 0.5 * (hull.min(axis=0) + hull.max(axis=0))
    shifts = {c["path"]: np.array(c["matrix"]).reshape(4, 4).T for c in lowered(pb)
              if c["type"] == "set_transform" and c["path"] in ("/meshcat/deepleng", "/Grid", "/Axes")}
    assert set(shifts) == {"/meshcat/deepleng", "/Grid", "/Axes"}
    for m in shifts.values():
        assert np.allclose(m[:3, :3], np.eye(3)) and np.allclose(m[:3, 3], -centre, atol=1e-12)
    cam = {c["property"]: c["value"] for c in lowered(pb) if c["path"] == "/Cameras/default/rotated/<object>"}
    # camera frame is y-up: (a, c, -b) for world (a, b, c); looking from -y, above
    assert cam["position"][2] > 0.0 and cam["position"][1] > 0.0


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/net/tcp")
def test_live_server_stops_when_its_parent_is_killed(tmp_path, files):
    """A viewer process killed without closing its server leaves no server behind."""
    import subprocess
    import time

    ref, _ = files
    script = ("import sys, time\n"
              "from deepleng_ctrl import load_vehicle\n"
              "from deepleng_ctrl.trajectory import Trajectory\n"
              "from deepleng_ctrl.viz.playback import Playback, serve\n"
              "server = serve(Playback(load_vehicle(), Trajectory.load(sys.argv[1])))\n"
              "print(server.url, flush=True)\n"
              "time.sleep(120)\n")
    proc = subprocess.Popen([sys.executable, "-c", script, str(ref)], stdout=subprocess.PIPE, text=True)
    try:
        url = proc.stdout.readline().strip()
        port = int(url.rsplit(":", 1)[1].split("/")[0])
        assert listening_addresses(port) == {"127.0.0.1"}
    finally:
        proc.kill()
        proc.wait(timeout=10)
    deadline = time.monotonic() + 15.0
    while listening_addresses(port) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert listening_addresses(port) == set(), f"the orphaned server still listens on port {port}"
