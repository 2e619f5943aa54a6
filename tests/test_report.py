"""report.html in headless Chromium: the slider changes gamma, image and weights; no network."""

from __future__ import annotations

import re
import shutil
import subprocess

import numpy as np
import pytest

from torchface.export.figures import png_bytes
from torchface.export.report import GammaSlider, write_report

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _report(tmp_path):
    imgs = [png_bytes(np.full((8, 8, 3), 20 * i, np.uint8)) for i in range(3)]
    w = np.array([[0.9, 0.1, 0.0], [0.5, 0.4, 0.2], [0.2, 0.3, 0.6]])
    s = GammaSlider("test sketch", [0, 10, 20], imgs, w, ["AU1L", "AU12R", "AU26"],
                    [0.3, 0.1, 0.2], best_index=1)
    return write_report(tmp_path / "report.html", title="t", sections=[("sliders", "", [])],
                        sliders=[s])


def test_report_is_self_contained(tmp_path):
    text = _report(tmp_path).read_text()
    assert "TF_DATA" in text and 'type="range"' in text
    # every src/href is a data: URI; nothing refers to the network
    for url in re.findall(r'(?:src|href)="([^"]*)"', text):
        assert url.startswith("data:"), url
    assert "http://" not in text and "https://" not in text


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is absent (apt-get install chromium)")
def test_slider_in_headless_chromium(tmp_path):
    page = _report(tmp_path)
    probe = """<script>
window.addEventListener('load', function(){ setTimeout(function(){
  var out = []; function snap(){ out.push([document.getElementById('tf-gamma-0').textContent,
    document.getElementById('tf-img-0').src.length + ':' +
    document.getElementById('tf-img-0').src.slice(-24),
    document.getElementById('tf-weights-0').textContent]); }
  snap(); var r = document.getElementById('tf-range-0');
  r.value = 2; r.dispatchEvent(new Event('input')); snap();
  r.value = 0; r.dispatchEvent(new Event('input')); snap();
  var res = performance.getEntriesByType('resource').map(function(e){return e.name;});
  var pre = document.createElement('pre'); pre.id = 'probe';
  pre.textContent = JSON.stringify({states: out, resources: res});
  document.body.appendChild(pre); }, 50); });
</script></body>"""
    html = page.read_text().replace("</body>", probe)
    page.write_text(html)
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu",
           "--disable-background-networking", "--disable-component-update", "--no-first-run",
           "--disable-sync", f"--user-data-dir={tmp_path / 'profile'}",
           "--virtual-time-budget=3000", "--dump-dom", page.as_uri()]
    dom = subprocess.run(cmd, capture_output=True, text=True, timeout=60).stdout
    m = re.search(r'<pre id="probe">(.*?)</pre>', dom, re.S)
    assert m, dom[-2000:]
    import html as h
    import json

    probe = json.loads(h.unescape(m.group(1)))
    (g0, im0, w0), (g1, im1, w1), (g2, im2, w2) = probe["states"]
    assert (g0, g1, g2) == ("10", "20", "0")  # starts at the suggested gamma
    assert im0 != im1 != im2 and w0 != w1 != w2
    assert w2.startswith("AU1L0.900") and w1.startswith("AU26")
    assert probe["resources"] == []  # no network request (data: URIs only)
