"""The HTML report in a real browser: headless Chromium opens it from disk; the tables, a plot and the video must
render, and the console must stay clean.

Chromium (Debian package ``chromium``) is installed with apt-get when it is missing and this runs as root with
apt available; otherwise the test is skipped, saying why. Two Chromium runs: ``--dump-dom`` of a copy of the page
with a probe script injected first in ``<head>`` (it records errors, console errors and warnings, then writes
what it measured into the DOM once the video has its metadata), and ``--screenshot`` of the page itself.
"""

import json
import os
import re
import shutil
import subprocess

import numpy as np
import pytest
from test_report import make_results

from interact.viz.report import build_report

FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--no-first-run",
         "--disable-extensions", "--disable-sync", "--mute-audio"]
PROBE = """<script>
window.__probe = {errors: []};
window.addEventListener('error', function (e) {
  window.__probe.errors.push('error: ' + (e.message || (e.target && (e.target.src || e.target.currentSrc)) || e.type));
}, true);
window.addEventListener('unhandledrejection', function (e) { window.__probe.errors.push('rejection: ' + e.reason); });
['error', 'warn'].forEach(function (level) {
  var original = console[level];
  console[level] = function () {
    window.__probe.errors.push('console.' + level + ': ' + Array.prototype.join.call(arguments, ' '));
    original.apply(console, arguments);
  };
});
window.addEventListener('load', function () {
  var video = document.querySelector('video');
  function report() {
    var p = window.__probe;
    p.tables = document.querySelectorAll('table').length;
    p.summary_rows = document.querySelector('table').tBodies[0].rows.length;
    p.page_width = document.documentElement.scrollWidth;
    p.window_width = window.innerWidth;
    p.images = Array.prototype.map.call(document.images, function (i) { return [i.complete, i.naturalWidth]; });
    p.video = video ? {duration: video.duration, width: video.videoWidth, error: video.error && video.error.code}
                    : null;
    var out = document.createElement('pre');
    out.id = 'probe';
    out.textContent = JSON.stringify(p);
    document.body.appendChild(out);
  }
  if (!video || video.readyState >= 1) { report(); return; }
  video.addEventListener('loadedmetadata', report);
  video.addEventListener('error', report, true);
  video.querySelectorAll('source').forEach(function (s) { s.addEventListener('error', report); });
});
</script>"""


def _chromium() -> str:
    """The Chromium binary, installed with apt-get when missing and possible; skips the test otherwise."""
    for name in ("chromium", "chromium-browser"):
        if shutil.which(name):
            return shutil.which(name)
    if os.name != "posix" or os.geteuid() != 0 or not shutil.which("apt-get"):
        pytest.skip("Chromium is not installed and cannot be installed here (needs root and apt-get): "
                    "apt-get install -y chromium")
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    install = ["apt-get", "install", "-y", "--no-install-recommends", "chromium"]
    done = subprocess.run(install, env=env, capture_output=True, text=True, timeout=900)
    if done.returncode != 0:  # package lists may be empty (a fresh container): refresh them once
        subprocess.run(["apt-get", "update"], env=env, capture_output=True, text=True, timeout=600)
        done = subprocess.run(install, env=env, capture_output=True, text=True, timeout=900)
    if done.returncode != 0 or not shutil.which("chromium"):
        tail = (done.stderr or done.stdout).strip().splitlines()[-1:] or ["no output"]
        pytest.skip(f"Chromium is missing and `apt-get install -y chromium` failed: {tail[0]}")
    return shutil.which("chromium")


def _run(binary: str, args: list[str], cwd) -> subprocess.CompletedProcess:
    return subprocess.run([binary, *FLAGS, *args], cwd=cwd, capture_output=True, text=True, timeout=120)


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    root = tmp_path_factory.mktemp("browser")
    return build_report(make_results(root / "bench"), root / "site" / "report.html", videos=1)


def test_report_renders_in_chromium(report, tmp_path):
    binary = _chromium()
    probe_page = report.with_name("probe.html")  # beside the report, so its relative video links resolve
    probe_page.write_text(report.read_text().replace("<head>", "<head>" + PROBE, 1))
    dom = _run(binary, ["--enable-logging=stderr", "--v=0", "--virtual-time-budget=15000", "--window-size=1280,900",
                        "--dump-dom",
                        probe_page.as_uri()], tmp_path)
    match = re.search(r'<pre id="probe">(.*?)</pre>', dom.stdout, re.S)
    assert match, f"the probe never reported; chromium stderr:\n{dom.stderr[-2000:]}"
    probe = json.loads(match.group(1).replace("&quot;", '"').replace("&amp;", "&"))
    assert probe["errors"] == []
    assert probe["tables"] >= 6 and probe["summary_rows"] == 3
    assert len(probe["images"]) >= 2 and all(done and width > 100 for done, width in probe["images"])
    video = probe["video"]
    assert video["error"] is None and video["width"] == 960
    assert video["duration"] == pytest.approx(4.1, abs=0.15)  # 21 steps at 10 fps, the last held 2 s
    # The page's own script wrote the duration under the player.
    assert re.search(r'id="video-0-duration" data-duration="[0-9.]+">duration 4\.\d s<', dom.stdout)
    # It fits a laptop window: wide tables scroll inside their own box, the page does not.
    assert probe["page_width"] <= probe["window_width"] == 1280
    console = [line for line in dom.stderr.splitlines() if "CONSOLE" in line]
    assert console == [], console

    shot = tmp_path / "report.png"
    _run(binary, ["--hide-scrollbars", "--window-size=1280,1400", f"--screenshot={shot}", report.as_uri()], tmp_path)
    from PIL import Image

    pixels = np.asarray(Image.open(shot).convert("RGB"))
    assert pixels.shape[:2] == (1400, 1280)
    white = np.all(pixels > 245, axis=-1).mean()
    assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 50 and white < 0.97
