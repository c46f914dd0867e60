"""Real-browser tests: headless chromium renders the exported HTML and the live page.

How the screenshots are taken: ``chromium --headless ... --virtual-time-budget=MS
--screenshot=PNG URL`` with software WebGL (SwiftShader).  The exported page honours a
``#t=<seconds>`` fragment (it pauses the animation at that trajectory time, see
:mod:`deepleng_ctrl.viz.playback`), so two screenshots of one file at two times show whether
playback moves the vehicle.  The live page plays in real (virtual) time: two budgets give
two animation times.

Pixel checks: the hull colour (1.0, 0.78, 0.0) under Phong shading is "yellow" below
(red high, green 0.6-0.92 of red, little blue); the default camera looks from -y, so world
+x is to the right of the image and +z up.

Where chromium is missing the tests skip, unless the environment variable CI is set, in
which case they fail (CI installs Debian's ``chromium``).
"""

from __future__ import annotations

import os
import signal
import subprocess
import tempfile

import numpy as np
import pytest

from deepleng_ctrl.viz import playback as viewer
from deepleng_ctrl.rotations import rpy_to_quat
from deepleng_ctrl.trajectory import Trajectory
from deepleng_ctrl.viz.playback import Playback, demo_runs, serve

pytestmark = pytest.mark.browser

WIDTH, HEIGHT = 800, 600


# Headless chromium with --virtual-time-budget occasionally hangs without drawing (seen once in
# about a dozen suite runs here): each attempt gets a timeout, the whole process group is
# killed, and a fresh profile is tried again.  A screenshot normally takes 2-5 s.
_ATTEMPTS, _ATTEMPT_TIMEOUT = 3, 60


def _run_chromium(cmd: list, png) -> tuple[int, str]:
    """Run one chromium screenshot command; returns (exit code, stderr)."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        _, err = proc.communicate(timeout=_ATTEMPT_TIMEOUT)
        return proc.returncode, err
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        _, err = proc.communicate()
        if os.path.exists(png):
            os.unlink(png)
        return None, err


def screenshot(chromium, url: str, png, budget_ms: int = 3000) -> np.ndarray:
    """Render ``url`` headless and return the screenshot as an (H, W, 3) uint8 array."""
    from PIL import Image

    for attempt in range(_ATTEMPTS):
        with tempfile.TemporaryDirectory(prefix="deepleng-chromium-") as profile:
            cmd = [chromium, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                   "--disable-background-networking", "--disable-component-update", "--disable-sync",
                   "--disable-extensions", "--enable-unsafe-swiftshader", "--use-gl=angle",
                   "--use-angle=swiftshader", "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
                   f"--user-data-dir={profile}", f"--window-size={WIDTH},{HEIGHT}", "--hide-scrollbars",
                   f"--virtual-time-budget={budget_ms}", f"--screenshot={png}", url]
            code, err = _run_chromium(cmd, png)
        if code is not None:
            break
    assert code is not None, f"chromium hung {_ATTEMPTS} times ({_ATTEMPT_TIMEOUT} s each) on {url}"
    assert os.path.isfile(png), f"chromium wrote no screenshot (exit {code}); stderr tail:\n{err[-2000:]}"
    img = np.asarray(Image.open(png).convert("RGB"))
    assert img.shape == (HEIGHT, WIDTH, 3), img.shape
    return img


def yellow(img: np.ndarray) -> np.ndarray:
    r, g, b = (img[..., i].astype(float) for i in range(3))
    return (r > 150) & (g > 0.6 * r) & (g < 0.92 * r) & (b < 0.35 * r)


def red(img: np.ndarray) -> np.ndarray:
    r, g, b = (img[..., i].astype(float) for i in range(3))
    return (r > 140) & (g < 0.4 * r) & (b < 0.4 * r)


def centroid(mask: np.ndarray) -> np.ndarray:
    rows, cols = np.nonzero(mask)
    assert rows.size > 0, "empty mask"
    return np.array([cols.mean(), rows.mean()])  # (x to the right, y down) in pixels


def static_trajectory(vehicle, position=(20.0, 0.0, 0.0), quaternion=(0.0, 0.0, 0.0, 1.0), thruster=(0.0, 0.0),
                      thrust=0.0):
    x = vehicle.make_state(position=position, quaternion=quaternion, thruster=thruster)
    return Trajectory([0.0, 1.0], [x, x], [[thrust, 0.0, 0.0]] * 2, metadata={"kind": "plan"})


def write(tmp_path, name: str, html: str) -> str:
    path = tmp_path / name
    path.write_text(html)
    return path.as_uri()


def empty_scene(tmp_path, playback) -> str:
    """The same page and camera without any of the playback's objects."""
    view = [c for c in playback.commands() if c.lower()["type"] in ("set_transform", "set_property")
            and c.lower()["path"] in ("/meshcat/deepleng", "/Grid", "/Axes", "/Cameras/default/rotated/<object>")]
    assert len(view) == 5
    return write(tmp_path, "empty.html", viewer._page_html(view, title="empty", caption="", t0=0.0, speed=1.0))


@pytest.fixture(scope="module")
def demo(vehicle):
    return demo_runs(vehicle, seconds=6.0)


def test_exported_html_draws_the_vehicle_and_playback_moves_it(chromium, vehicle, demo, tmp_path):
    reference, executed = demo
    pb = Playback(vehicle, reference, executed)
    url = write(tmp_path, "run.html", pb.to_html())
    empty = screenshot(chromium, empty_scene(tmp_path, pb), tmp_path / "empty.png")
    early = screenshot(chromium, url + "#t=0.5", tmp_path / "early.png")
    late = screenshot(chromium, url + "#t=5.5", tmp_path / "late.png")
    n_empty, n_early, n_late = yellow(empty).sum(), yellow(early).sum(), yellow(late).sum()
    assert n_empty < 20, f"the empty scene has {n_empty} yellow pixels"
    assert n_early > 2000 and n_late > 2000, f"vehicle hardly visible: {n_early}, {n_late} yellow pixels"
    diff = np.abs(early.astype(int) - empty.astype(int)).sum(axis=2) > 30
    assert diff.sum() > 2000, f"the scene differs from an empty one in only {diff.sum()} pixels"
    # playback moved it: the yellow regions differ, and forward (+x world = right in the image)
    moved = yellow(early) ^ yellow(late)
    assert moved.sum() > 1000, f"only {moved.sum()} pixels changed between t = 0.5 s and 5.5 s"
    shift = centroid(yellow(late)) - centroid(yellow(early))
    assert shift[0] > 30, f"the vehicle did not move right (forward) on screen: shift {shift} px"


def test_speed_factor_keeps_trajectory_time(chromium, vehicle, demo, tmp_path):
    """At speed 2 the clip is half as long; ``#t=`` is trajectory time, so the same time
    shows the same picture at either speed, and another time a different one."""
    reference, executed = demo
    one = write(tmp_path, "x1.html", Playback(vehicle, reference, executed, speed=1.0).to_html())
    two = write(tmp_path, "x2.html", Playback(vehicle, reference, executed, speed=2.0).to_html())
    a = yellow(screenshot(chromium, one + "#t=4.0", tmp_path / "x1.png"))
    b = yellow(screenshot(chromium, two + "#t=4.0", tmp_path / "x2.png"))
    c = yellow(screenshot(chromium, two + "#t=2.0", tmp_path / "x2-early.png"))
    assert (a ^ b).sum() < 0.02 * a.sum(), f"speed changed the pose at t = 4 s: {(a ^ b).sum()} pixels differ"
    assert (b ^ c).sum() > 500, "t = 2 s and t = 4 s look the same"


def test_orientation_and_quaternion_order_in_the_browser(chromium, vehicle, tmp_path):
    # pitched nose-up by 30 deg (negative rotation about body y in FLU)
    pitched = Playback(vehicle, static_trajectory(vehicle, quaternion=rpy_to_quat(0.0, -np.radians(30.0), 0.0)))
    level = Playback(vehicle, static_trajectory(vehicle))
    yawed = Playback(vehicle, static_trajectory(vehicle, quaternion=rpy_to_quat(0.0, 0.0, np.radians(90.0))))
    imgs = {name: yellow(screenshot(chromium, write(tmp_path, f"{name}.html", pb.to_html()), tmp_path / f"{name}.png"))
            for name, pb in (("pitched", pitched), ("level", level), ("yawed", yawed))}
    mask = imgs["pitched"]
    cols = np.nonzero(mask)[1]
    mid = 0.5 * (cols.min() + cols.max())
    right, left = centroid(mask & (np.arange(WIDTH) > mid)), centroid(mask & (np.arange(WIDTH) < mid))
    assert right[1] < left[1] - 20, f"nose (right) not above the tail (left): rows {right[1]:.0f} vs {left[1]:.0f}"

    def aspect(m):
        rows, cols = np.nonzero(m)
        return (cols.max() - cols.min() + 1) / (rows.max() - rows.min() + 1)

    # level: a long body across the image; yawed 90 deg: nose along +y, away from the camera
    assert aspect(imgs["level"]) > 4.0, aspect(imgs["level"])
    assert aspect(imgs["yawed"]) < 0.6 * aspect(imgs["level"]), (aspect(imgs["yawed"]), aspect(imgs["level"]))


def test_thruster_and_thrust_arrow_follow_the_joints(chromium, vehicle, tmp_path):
    shots = {}
    for sign in (+1, -1):
        pb = Playback(vehicle, static_trajectory(vehicle, thruster=(0.0, sign * 0.5), thrust=70.0))
        img = screenshot(chromium, write(tmp_path, f"phi{sign}.html", pb.to_html()), tmp_path / f"phi{sign}.png")
        shots[sign] = (red(img), yellow(img))
    for sign, (arrow, hull) in shots.items():
        assert arrow.sum() > 200, f"phi = {sign * 0.5}: arrow hardly visible ({arrow.sum()} red pixels)"
        hull_rows, hull_cols = np.nonzero(hull)
        a = centroid(arrow)
        assert a[0] < hull_cols.min(), "the arrow is not behind the stern"
        # +phi tilts the thrust down (nose-up moment): the pushing arrow comes from above-behind
        where = f"phi = {sign * 0.5}: arrow row {a[1]:.0f}, hull rows around {hull_rows.mean():.0f}"
        if sign > 0:
            assert a[1] < hull_rows.mean() - 10, where + " (expected above)"
        else:
            assert a[1] > hull_rows.mean() + 10, where + " (expected below)"


def test_live_page_draws_and_plays(chromium, vehicle, demo, tmp_path):
    reference, executed = demo
    pb = Playback(vehicle, reference, executed)
    empty = screenshot(chromium, empty_scene(tmp_path, pb), tmp_path / "empty.png")
    with serve(pb) as server:
        assert server.url.startswith("http://127.0.0.1:")
        early = screenshot(chromium, server.url, tmp_path / "live-early.png", budget_ms=1000)
        late = screenshot(chromium, server.url, tmp_path / "live-late.png", budget_ms=5000)
    assert yellow(empty).sum() < 20
    assert yellow(early).sum() > 2000 and yellow(late).sum() > 2000, (yellow(early).sum(), yellow(late).sum())
    diff = np.abs(early.astype(int) - empty.astype(int)).sum(axis=2) > 30
    assert diff.sum() > 2000
    shift = centroid(yellow(late)) - centroid(yellow(early))
    assert (yellow(early) ^ yellow(late)).sum() > 1000 and shift[0] > 30, f"live playback did not move: {shift}"


def _dom(chromium, url: str, budget_ms: int = 3000) -> str:
    """The page's DOM after ``budget_ms`` of virtual time (``--dump-dom``)."""
    with tempfile.TemporaryDirectory(prefix="deepleng-chromium-") as profile:
        cmd = [chromium, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
               "--disable-background-networking", "--enable-unsafe-swiftshader", "--use-gl=angle",
               "--use-angle=swiftshader", f"--user-data-dir={profile}", f"--virtual-time-budget={budget_ms}",
               "--dump-dom", url]
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=_ATTEMPT_TIMEOUT, start_new_session=True)
    return out.stdout


def test_overlay_shows_the_playback_time(chromium, vehicle, demo, tmp_path):
    reference, executed = demo
    url = write(tmp_path, "t.html", Playback(vehicle, reference, executed, speed=2.0).to_html())
    for t in ("0.5", "4.25"):
        dom = _dom(chromium, url + f"#t={t}")
        assert f'<span id="deepleng-time">t = {float(t):.2f} s / 6.00 s</span>' in dom, dom[-600:]


def test_camera_frames_the_whole_path_or_follows_the_vehicle(chromium, vehicle, tmp_path):
    from deepleng_ctrl.sim import trim_reference

    ref = trim_reference(vehicle, duration=20.0)  # a straight cruise of about 20 m
    assert np.linalg.norm(ref.x[-1, :3] - ref.x[0, :3]) > 15.0
    url = write(tmp_path, "long.html", Playback(vehicle, ref).to_html())
    shots = {f"{mode}{t}": yellow(screenshot(chromium, url + f"#follow={mode}&t={t}", tmp_path / f"{mode}{t}.png"))
             for mode in (0, 1) for t in (0.5, 19.5)}
    centre = np.array([WIDTH / 2, HEIGHT / 2])
    for t in (0.5, 19.5):  # the overview: the hull well inside the image at both ends of the path
        rows, cols = np.nonzero(shots[f"0{t}"])
        assert rows.size > 100 and cols.min() > 10 and cols.max() < WIDTH - 10, (t, cols.min(), cols.max())
    travel = centroid(shots["019.5"])[0] - centroid(shots["00.5"])[0]
    assert travel > 0.4 * WIDTH, f"the overview does not show the whole path: the hull moved {travel:.0f} px"
    for t in (0.5, 19.5):  # following: the hull stays at the centre, much larger
        off = np.linalg.norm(centroid(shots[f"1{t}"]) - centre)
        assert off < 0.12 * WIDTH, f"t = {t}: the followed hull is {off:.0f} px from the centre"
        assert shots[f"1{t}"].sum() > 4 * shots[f"0{t}"].sum(), (shots[f"1{t}"].sum(), shots[f"0{t}"].sum())
