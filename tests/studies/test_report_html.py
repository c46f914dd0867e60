"""report.md and report.html of an output folder: one structure, two renderings; the page
renders in headless chromium with its table and embedded figures and requests nothing."""

from __future__ import annotations

import re
import subprocess
import tempfile

import numpy as np
import pytest

from deepleng_ctrl.studies.report import Block, to_html, to_markdown, write_reports



def _png(path, rgb):
    from PIL import Image

    Image.fromarray(np.full((40, 60, 3), rgb, dtype=np.uint8)).save(path)


@pytest.fixture
def folder(tmp_path):
    (tmp_path / "figures").mkdir()
    (tmp_path / "playback").mkdir()
    _png(tmp_path / "figures" / "robustness__m.png", (31, 119, 180))
    (tmp_path / "playback" / "m__tvlqr__nominal__s0.html").write_text("<!DOCTYPE html><p>page</p>")
    return tmp_path


def _blocks():
    return [Block("heading", "Title <x>", level=1), Block("text", "a **bold** word and `code`"),
            Block("table", head=["controller", "success"], rows=[["tvlqr", "100%"], ["mpc", "95%"], ["a|b", "0%"]]),
            Block("figure", path="figures/robustness__m.png", text="robustness"),
            Block("links", items=[("playback", "playback/m__tvlqr__nominal__s0.html")]), Block("code", "x < y")]


def test_markdown_and_html_hold_the_same_content(folder):
    md = to_markdown(_blocks())
    page = to_html(_blocks(), folder)
    assert "| tvlqr | 100% |" in md and "a\\|b" in md and "![robustness](figures/robustness__m.png)" in md
    assert "<td>tvlqr</td><td>100%</td>" in page and "Title &lt;x&gt;" in page and "<b>bold</b>" in page
    assert page.count("data:image/png;base64,") == 1 and "x &lt; y" in page
    assert 'href="playback/m__tvlqr__nominal__s0.html"' in page
    # nothing outside the folder: no absolute URL in any src/href/url(), no script
    refs = re.findall(r'(?:src|href)="([^"]+)"|url\(([^)]+)\)', page)
    assert all(r.startswith(("data:", "playback/")) for pair in refs for r in pair if r), refs
    assert "<script" not in page.lower() and "http" not in page
    with pytest.raises(ValueError, match="unknown report block"):
        to_markdown([Block("video")])
    md_path, html_path = write_reports(_blocks(), folder, title="t")
    assert md_path.read_text() == md
    with pytest.raises(FileExistsError):
        write_reports(_blocks(), folder, title="t")


def test_a_report_that_cannot_be_rendered_leaves_neither_file(tmp_path):
    blocks = [Block("heading", "t"), Block("figure", path="figures/gone.png", text="gone")]
    with pytest.raises(FileNotFoundError):
        write_reports(blocks, tmp_path, title="t")
    assert not (tmp_path / "report.md").exists() and not (tmp_path / "report.html").exists()
    (tmp_path / "report.html").write_text("earlier")
    with pytest.raises(FileExistsError, match="report.html"):  # checked before report.md is written
        write_reports(blocks[:1], tmp_path, title="t")
    assert not (tmp_path / "report.md").exists()


_PROBE = """<script>
window.addEventListener("load", function () {
  var imgs = Array.from(document.images).map(function (i) { return i.naturalWidth + "x" + i.naturalHeight; });
  var res = performance.getEntriesByType("resource").map(function (e) { return e.name; });
  var out = document.createElement("pre");
  out.id = "probe";
  out.textContent = JSON.stringify({rows: document.querySelectorAll("tbody tr").length, images: imgs,
                                    resources: res});
  document.body.appendChild(out);
});
</script>"""


def test_report_page_renders_in_chromium_without_requests(chromium, folder):
    import json

    page = to_html(_blocks(), folder).replace("</body>", _PROBE + "</body>")
    probe = folder / "probe.html"  # the page plus a probe script that reports what loaded
    probe.write_text(page)
    with tempfile.TemporaryDirectory(prefix="deepleng-chromium-") as profile:
        cmd = [chromium, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
               "--disable-background-networking", "--host-resolver-rules=MAP * ~NOTFOUND",
               f"--user-data-dir={profile}", "--virtual-time-budget=2000", "--dump-dom", probe.as_uri()]
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=90, start_new_session=True)
    m = re.search(r'<pre id="probe">(.*?)</pre>', out.stdout, re.S)
    assert m, f"chromium printed no probe (exit {out.returncode}): {out.stderr[-1500:]}"
    seen = json.loads(m.group(1).replace("&quot;", '"').replace("&amp;", "&"))
    assert seen["rows"] == 3
    assert seen["images"] == ["60x40"], seen  # the embedded PNG decoded at its size
    assert seen["resources"] == [], f"the page requested {seen['resources']}"
