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


def _in_chromium(page, probe: str, tmp_path) -> dict:
    """Open ``page`` with ``probe`` (a ``<script>...</script></body>`` that writes JSON into a
    ``<pre id="probe">``) in headless Chromium; the probe's JSON."""
    import html as h
    import json

    page.write_text(page.read_text().replace("</body>", probe))
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu",
           "--disable-background-networking", "--disable-component-update", "--no-first-run",
           "--disable-sync", f"--user-data-dir={tmp_path / 'profile'}",
           "--virtual-time-budget=3000", "--dump-dom", page.as_uri()]
    dom = subprocess.run(cmd, capture_output=True, text=True, timeout=60).stdout
    m = re.search(r'<pre id="probe">(.*?)</pre>', dom, re.S)
    assert m, dom[-2000:]
    return json.loads(h.unescape(m.group(1)))


def test_report_is_self_contained(tmp_path):
    text = _report(tmp_path).read_text()
    assert "TF_DATA" in text and 'type="range"' in text
    # every src/href is a data: URI; nothing refers to the network
    for url in re.findall(r'(?:src|href)="([^"]*)"', text):
        assert url.startswith("data:"), url
    assert "http://" not in text and "https://" not in text


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is absent (apt-get install chromium)")
@pytest.mark.slow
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
    probe = _in_chromium(page, probe, tmp_path)
    (g0, im0, w0), (g1, im1, w1), (g2, im2, w2) = probe["states"]
    assert (g0, g1, g2) == ("10", "20", "0")  # starts at the suggested gamma
    assert im0 != im1 != im2 and w0 != w1 != w2
    assert w2.startswith("AU1L0.900") and w1.startswith("AU26")
    assert probe["resources"] == []  # no network request (data: URIs only)


@pytest.fixture(scope="module")
def anger_results():
    """Algorithm 1 on the demo's "extreme anger" sketch (built-in rig, the demo's twists) on 68
    landmarks with the Laplacian rebuild: the suggestion of the weights' own face and the
    paper's rule on the rebuilt mesh (which suggests gamma 42 there)."""
    import torch

    from torchface.builtin import load_builtin_rig
    from torchface.cli.demo import SKETCHES, twist
    from torchface.core.algorithm import optimize_expression

    rig = load_builtin_rig()
    g = torch.Generator().manual_seed(0)
    for name, (aus, _) in SKETCHES.items():  # the demo's order: the same random twists
        w = torch.zeros(rig.num_shapes)
        for au, v in aus.items():
            w[rig.index(au)] = v
        sketch = twist(rig, rig(w), generator=g)
        if name == "extreme anger":
            break
    kw = dict(gammas=range(101), vertex_ids="ibug68", rebuild="laplacian")
    return rig, [optimize_expression(rig, sketch, **kw),
                 optimize_expression(rig, sketch, suggest="rebuilt", **kw)]


def _renderer(rig):
    from torchface.builtin import builtin_vertex_colors
    from torchface.render.raster import fit_camera, render_mesh

    camera = fit_camera(rig.neutral, 32, margin=0.04)
    return lambda meshes: list(render_mesh(meshes, rig.faces, image_size=32, camera=camera,
                                           color=builtin_vertex_colors()))


def test_slider_from_result_stops_at_the_suggested_gamma(anger_results):
    rig, results = anger_results
    assert any(r.best_gamma % 5 for r in results)  # a suggestion between the 5-stops
    for res in results:
        s = GammaSlider.from_result("anger", res, _renderer(rig), every=5)
        assert s.gammas[s.best_index] == res.best_gamma
        assert set(range(0, 101, 5)) <= set(s.gammas) and len(s.images) == len(s.gammas)
        k = s.gammas.index(res.best_gamma)
        np.testing.assert_allclose(np.asarray(s.weights[k]), np.asarray(res.best_weights))
        assert s.rms[k] == pytest.approx(float(res.rms[res.best_index]))
        # the faces shown are the Laplacian rebuild: the weights' own e_rms is shown beside
        assert len(s.weights_rms) == len(s.gammas)
        if res.suggest == "weights":
            assert s.weights_rms[k] == min(s.weights_rms)
        assert len({bytes(b) for b in s.images}) > 1  # real, different renders
    with pytest.raises(ValueError, match="every"):
        GammaSlider.from_result("x", results[0], _renderer(rig), every=0)
    bad = GammaSlider("x", [0, 1], [b"", b""], np.zeros((2, 1)), ["a"], [0.1, 0.2], best_index=2)
    with pytest.raises(ValueError, match="best_index"):
        write_report("unused.html", title="t", sliders=[bad])


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is absent (apt-get install chromium)")
def test_slider_starts_at_the_suggested_gamma_in_chromium(anger_results, tmp_path):
    """Issue 13: the report said "suggested 42" while its slider stood at 40."""
    rig, results = anger_results
    sliders = [GammaSlider.from_result(f"anger {r.suggest}", r, _renderer(rig), every=5,
                                       note=f"Suggested gamma over 0..100: {r.best_gamma:g}")
               for r in results]
    page = write_report(tmp_path / "report.html", title="t", sections=[("sliders", "", [])],
                        sliders=sliders)
    probe = """<script>
window.addEventListener('load', function(){ setTimeout(function(){
  var out = [];
  for (var i = 0; i < 2; i++) { out.push(['gamma', 'suggested', 'isbest', 'wrms'].map(
    function(n){ return document.getElementById('tf-' + n + '-' + i).textContent; })); }
  var pre = document.createElement('pre'); pre.id = 'probe';
  pre.textContent = JSON.stringify(out); document.body.appendChild(pre); }, 50); });
</script></body>"""
    states = _in_chromium(page, probe, tmp_path)
    for (gamma, suggested, isbest, wrms), res in zip(states, results, strict=True):
        assert gamma == suggested == f"{res.best_gamma:g}" and isbest == " (suggested)"
        assert float(wrms) == pytest.approx(float(res.weights_rms[res.best_index]), abs=1e-4)
