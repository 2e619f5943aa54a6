"""A self-contained HTML report: figures and, per sketch, a gamma slider (the paper's
interactive adjustment of gamma).

One file, no network: images are embedded as ``data:`` URIs, the script is inline, no fonts or
styles are fetched. Moving a slider shows the optimised face of that gamma, its e_rms and its
largest AU weights; the suggested gamma is marked, and the slider starts there.
:meth:`GammaSlider.from_result` makes a slider from Algorithm 1's result with the suggested
gamma always one of its stops (a slider over every 5th gamma alone would start at 40 for a
suggested 42).
"""

from __future__ import annotations

import base64
import html
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["GammaSlider", "write_report", "data_uri"]


def data_uri(png) -> str:
    """``data:image/png;base64,...`` of PNG bytes or a PNG file path."""
    if isinstance(png, (str, Path)):
        png = Path(png).read_bytes()
    return "data:image/png;base64," + base64.b64encode(png).decode("ascii")


@dataclass
class GammaSlider:
    """One slider: the optimised face and weights of a sketch for each gamma.

    Attributes:
        title: e.g. ``"smile: full mesh"``.
        gammas: ``G`` gamma values.
        images: ``G`` PNG byte strings (renders of the optimised face per gamma).
        weights: ``(G, N)`` weights.
        names: ``N`` shape names.
        rms: ``G`` e_rms values of the faces shown (rig units).
        best_index: index of the suggested gamma (where the slider starts).
        sketch_image: PNG bytes of the sketch (shown beside), optional.
        units: rig units.
        note: a line of text under the title.
        top_k: how many of the largest weights the table lists.
        weights_rms: ``G`` e_rms of the weights' own face ``rig(W)``, shown beside ``rms``
            where the faces shown are a Laplacian rebuild (the suggestion minimises it), or
            ``None``.

    Raises:
        ValueError: (from :func:`write_report`) lengths that differ, ``best_index`` outside
            the gammas.
    """

    title: str
    gammas: Sequence[float]
    images: Sequence[bytes]
    weights: object
    names: Sequence[str]
    rms: Sequence[float]
    best_index: int
    sketch_image: bytes | None = None
    units: str = "cm"
    note: str = ""
    top_k: int = 8
    extra: dict = field(default_factory=dict)
    weights_rms: Sequence[float] | None = None

    @classmethod
    def from_result(cls, title: str, result, render, *, every: int = 5, **fields) -> GammaSlider:
        """A slider over Algorithm 1's sweep: every ``every``-th gamma of ``result`` and its
        suggested gamma, which is always a stop and where the slider starts.

        Args:
            title: the slider's title.
            result: an :class:`~torchface.core.algorithm.ExpressionResult` (``gammas (G,)``,
                ``weights (G, N)``, ``meshes (G, V, 3)``, ``rms``, ``best_index``, ...).
            render: ``(k, V, 3)`` meshes -> ``k`` images (``(H, W, 3)`` uint8 arrays or PNG
                bytes).
            every: the step between stops, in positions of ``result.gammas``.
            fields: other :class:`GammaSlider` fields (``sketch_image``, ``note``, ...).

        Raises:
            ValueError: ``every < 1``, or ``render`` giving another number of images.
        """
        from torchface.export.figures import png_bytes

        if int(every) < 1:
            raise ValueError(f"every must be >= 1, got {every}")
        best = int(result.best_index)
        idx = sorted(set(range(0, len(result.gammas), int(every))) | {best})
        images = [im if isinstance(im, bytes) else png_bytes(im)
                  for im in render(result.meshes[idx])]
        if len(images) != len(idx):
            raise ValueError(f"render gave {len(images)} images for {len(idx)} meshes")
        wr = getattr(result, "weights_rms", None)
        shown_wr = None
        if getattr(result, "rebuild", "blendshape") != "blendshape" and wr is not None:
            shown_wr = [float(wr[i]) for i in idx]
        return cls(title=title, gammas=[float(result.gammas[i]) for i in idx], images=images,
                   weights=result.weights[idx], names=list(result.names),
                   rms=[float(result.rms[i]) for i in idx], best_index=idx.index(best),
                   units=getattr(result, "units", "cm"), weights_rms=shown_wr, **fields)


_CSP = (
    "default-src 'none'; img-src data:; style-src 'unsafe-inline'; script-src 'unsafe-inline'"
)

_CSS = """
body{font-family:sans-serif;margin:1.5em auto;max-width:1100px;color:#222}
h1{font-size:1.5em}h2{font-size:1.2em;margin-top:1.6em;border-bottom:1px solid #ccc}
.slider{border:1px solid #ddd;border-radius:6px;padding:.8em;margin:1em 0;display:flex;gap:1em;
flex-wrap:wrap}.slider img{width:230px;height:230px;border:1px solid #eee}
.ctl{min-width:300px;flex:1}.ctl input[type=range]{width:100%}
table.w{border-collapse:collapse;font-size:.85em}table.w td{padding:1px 6px}
.bar{background:#3a78c2;height:.8em;display:inline-block}
.best{color:#b03030;font-weight:bold}figure{margin:1em 0}figure img{max-width:100%}
figcaption{font-size:.85em;color:#555}
"""

_JS = """
function tfShow(i, k){
  var d = TF_DATA[i]; var s = document.getElementById('tf-range-' + i);
  if (k === undefined) { k = parseInt(s.value); } else { s.value = k; }
  document.getElementById('tf-img-' + i).src = d.images[k];
  document.getElementById('tf-gamma-' + i).textContent = d.gammas[k];
  document.getElementById('tf-rms-' + i).textContent = d.rms[k].toFixed(4);
  if (d.weights_rms) {
    document.getElementById('tf-wrms-' + i).textContent = d.weights_rms[k].toFixed(4);
  }
  var w = d.weights[k]; var idx = w.map(function(v, j){return j;});
  idx.sort(function(a, b){return w[b] - w[a];});
  var rows = '';
  for (var n = 0; n < d.top_k && n < idx.length; n++) {
    var j = idx[n]; if (w[j] <= 0.005) break;
    rows += '<tr><td>' + d.names[j] + '</td><td>' + w[j].toFixed(3) + '</td><td><span class="bar"'
      + ' style="width:' + Math.round(120 * Math.min(w[j], 1.2)) + 'px"></span></td></tr>';
  }
  document.getElementById('tf-weights-' + i).innerHTML = rows || '<tr><td>(all zero)</td></tr>';
  document.getElementById('tf-isbest-' + i).textContent = (k === d.best) ? ' (suggested)' : '';
}
window.addEventListener('load', function(){
  for (var i = 0; i < TF_DATA.length; i++) { tfShow(i, TF_DATA[i].best); }
});
"""


def _slider_html(i: int, s: GammaSlider) -> str:
    g = [float(x) for x in s.gammas]
    best = int(s.best_index)
    sketch = ""
    if s.sketch_image is not None:
        sketch = f'<div><img alt="sketch" src="{data_uri(s.sketch_image)}"><br>sketch</div>'
    note = f"<p>{html.escape(s.note)}</p>" if s.note else ""
    wrms = "" if s.weights_rms is None else (
        f' (the weights\' own face: <span id="tf-wrms-{i}"></span>)')
    return f"""
<div class="slider" id="tf-slider-{i}">
  {sketch}
  <div><img id="tf-img-{i}" alt="optimised face"><br>optimised face</div>
  <div class="ctl">
    <b>{html.escape(s.title)}</b>{note}
    <p>gamma = <span id="tf-gamma-{i}"></span><span class="best" id="tf-isbest-{i}"></span>,
    e_rms = <span id="tf-rms-{i}"></span> {html.escape(s.units)}{wrms};
    suggested gamma: <span class="best" id="tf-suggested-{i}">{g[best]:g}</span>
    <button onclick="tfShow({i}, TF_DATA[{i}].best)">show suggested</button></p>
    <input type="range" id="tf-range-{i}" min="0" max="{len(g) - 1}" step="1" value="{best}"
      oninput="tfShow({i})" aria-label="gamma">
    <table class="w" id="tf-weights-{i}"></table>
  </div>
</div>"""


def write_report(
    path,
    *,
    title: str,
    intro: str = "",
    sections: Sequence[tuple[str, str, Sequence]] = (),
    sliders: Sequence[GammaSlider] = (),
) -> Path:
    """Write the report.

    Args:
        path: output ``.html``.
        title: page title.
        intro: a paragraph of plain text.
        sections: ``(heading, text, figures)`` where ``figures`` are ``(caption, png)``
            pairs (``png``: bytes or a file path). Sliders go after the section whose heading is
            ``"sliders"`` (its figures list may be empty), or at the end.
        sliders: :class:`GammaSlider` per sketch and fit.

    Returns:
        The path written.
    """
    data = []
    for s in sliders:
        w = np.asarray(s.weights.detach().cpu() if hasattr(s.weights, "detach") else s.weights,
                       dtype=float)
        if len(s.images) != len(s.gammas) or w.shape[0] != len(s.gammas) or len(s.rms) != len(
                s.gammas) or (s.weights_rms is not None and len(s.weights_rms) != len(s.gammas)):
            raise ValueError(f"slider {s.title!r}: images, weights, e_rms and gammas differ in "
                             "length")
        if not 0 <= int(s.best_index) < len(s.gammas):
            raise ValueError(f"slider {s.title!r}: best_index {s.best_index} is not one of its "
                             f"{len(s.gammas)} gammas")
        data.append({
            "gammas": [float(x) for x in s.gammas],
            "images": [data_uri(b) for b in s.images],
            "weights": np.round(w, 4).tolist(),
            # shown through innerHTML: escaped here, so a name is text, never markup
            "names": [html.escape(str(n)) for n in s.names],
            "rms": [float(x) for x in s.rms],
            "weights_rms": None if s.weights_rms is None else [float(x) for x in s.weights_rms],
            "best": int(s.best_index),
            "top_k": int(s.top_k),
        })
    body = [f"<h1>{html.escape(title)}</h1>"]
    if intro:
        body.append(f"<p>{html.escape(intro)}</p>")
    slider_html = "".join(_slider_html(i, s) for i, s in enumerate(sliders))
    placed = False
    for heading, text, figs in sections:
        if heading == "sliders":
            body.append("<h2>Interactive gamma</h2>")
            if text:
                body.append(f"<p>{html.escape(text)}</p>")
            body.append(slider_html)
            placed = True
            continue
        body.append(f"<h2>{html.escape(heading)}</h2>")
        if text:
            body.append(f"<p>{html.escape(text)}</p>")
        for caption, png in figs:
            body.append(
                f'<figure><img alt="{html.escape(caption)}" src="{data_uri(png)}">'
                f"<figcaption>{html.escape(caption)}</figcaption></figure>"
            )
    if not placed and sliders:
        body.append("<h2>Interactive gamma</h2>" + slider_html)
    doc = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<meta http-equiv="Content-Security-Policy" content="{_CSP}">
<title>{html.escape(title)}</title><style>{_CSS}</style></head>
<body>
{"".join(body)}
<script>var TF_DATA = {_script_json(data)};
{_JS}</script>
</body></html>
"""
    path = Path(path)
    # through a temporary file: a failed write never leaves half a report
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        tmp.write_text(doc, encoding="utf-8")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def _script_json(data) -> str:
    """JSON safe inside ``<script>``: no ``</script>`` or ``<!--`` can end the block."""
    text = json.dumps(data)
    return text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")
