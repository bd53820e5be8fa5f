"""The view page itself: the plotly figure of a :class:`~transcamp.view.scene.ViewData`, the data its
script reads, and the HTML, style and script around them (plotly's bundle inline: it opens offline)."""

from __future__ import annotations

import html
import json
import math

import numpy as np

from transcamp.poses import quat_to_matrix
from transcamp.view.scene import (
    EDGE_CLASSES,
    ERROR_SCALE,
    EVAL_COLOURS,
    FRUSTUM_SHARE,
    GENERATOR,
    GRAPH_SCALE,
    GT_COLOUR,
    TRAIN_COLOUR,
    ViewData,
    frustum_polylines,
)


def _segments(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``[N*3, 3]``: rows ``a_i, b_i, gap`` (NaN where either end is missing)."""
    seg = np.stack([a, b, np.full_like(a, np.nan)], 1)
    seg[~(np.isfinite(a).all(1) & np.isfinite(b).all(1))] = np.nan
    return seg.reshape(-1, 3)


def _rounded(x: np.ndarray, decimals: int) -> list:
    """A JSON-ready list of ``x`` rounded, NaN as None (plotly draws gaps there)."""
    x = np.round(np.asarray(x, np.float64), decimals)
    return [None if not math.isfinite(v) else v for v in x.tolist()]


def _finite(x) -> list:
    return [None if not math.isfinite(float(v)) else float(v) for v in np.asarray(x, np.float64).ravel()]


# --------------------------------------------------------------------------- the page

def _scatter(go, xyz: np.ndarray, decimals: int, **kw):
    return go.Scatter3d(x=_rounded(xyz[:, 0], decimals), y=_rounded(xyz[:, 1], decimals),
                        z=_rounded(xyz[:, 2], decimals), **kw)


def scene_box(view: ViewData, share: float = 0.01, pad: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """The box the scene draws: every camera with a true pose, and all but the outer ``share`` of
    the map points and of the estimates on each axis (one far-off point would shrink the rest),
    padded by ``pad`` of its size. What lies outside is clipped (zoom does not bring it back)."""
    def finite(x):
        return x[np.isfinite(x).all(1)] if len(x) else np.zeros((0, 3))

    cams = finite(np.concatenate([view.train.t, view.frames.t]))
    boxes = [cams.min(0), cams.max(0)] if len(cams) else []
    for cloud in [view.points] + [e.t for e in view.estimates]:
        cloud = finite(np.asarray(cloud, np.float64))
        if len(cloud):
            boxes += [np.quantile(cloud, share, 0), np.quantile(cloud, 1 - share, 0)]
    if not boxes:
        return -np.ones(3), np.ones(3)
    lo, hi = np.min(boxes, 0), np.max(boxes, 0)
    size = np.maximum(hi - lo, max(float((hi - lo).max()), 1e-6) * 0.05)
    mid = (lo + hi) / 2
    return mid - size * (0.5 + pad), mid + size * (0.5 + pad)


def figure(view: ViewData):
    """The plotly figure and the roles of its traces (read by the page's script)."""
    import plotly.graph_objects as go

    lo, hi = scene_box(view)
    extent = float(np.linalg.norm(hi - lo))
    depth = FRUSTUM_SHARE * extent
    dec = max(0, 4 - int(math.floor(math.log10(extent))))
    fig = go.Figure()
    roles: dict = {"filtered": [], "clicks": {}, "graph": []}

    def add(trace, role=None, owner=None, per=None) -> int:
        fig.add_trace(trace)
        i = len(fig.data) - 1
        if role is not None:
            roles["clicks"][i] = role
        if per is not None:
            roles["filtered"].append({"trace": i, "owner": owner, "per": per})
        return i

    if len(view.points):
        p = view.points.astype(np.float32)
        add(go.Scatter3d(x=p[:, 0], y=p[:, 1], z=p[:, 2], mode="markers", name=f"map ({len(p):,} points)",
                         marker=dict(size=1.6, color=view.colours), hoverinfo="skip"))
    tr = view.train
    add(_scatter(go, frustum_polylines(tr.q, tr.t, tr.K, tr.sizes, depth), dec, mode="lines",
                 name="training cameras", legendgroup="train", line=dict(color=TRAIN_COLOUR, width=1),
                 hoverinfo="skip"))
    add(_scatter(go, tr.t, dec, mode="markers", legendgroup="train", showlegend=False, name="training camera",
                 marker=dict(size=2.5, color=TRAIN_COLOUR), text=tr.names, hovertemplate="%{text}<extra></extra>"),
        role={"kind": "train"})
    fr = view.frames
    add(_scatter(go, frustum_polylines(fr.q, fr.t, fr.K, fr.sizes, depth), dec, mode="lines", name="ground truth",
                 legendgroup="gt", line=dict(color=GT_COLOUR, width=3), hoverinfo="skip"),
        owner=-1, per=12)
    add(_scatter(go, fr.t, dec, mode="markers", legendgroup="gt", showlegend=False, name="ground truth",
                 marker=dict(size=4, color=GT_COLOUR), text=fr.names,
                 hovertemplate="%{text}<br>ground truth<extra></extra>"), role={"kind": "frame"}, owner=-1, per=1)
    finite = np.concatenate([e.te[np.isfinite(e.te)] for e in view.estimates] + [np.zeros(0)])
    cmax = float(np.quantile(finite, 0.9)) if finite.size else 1.0
    cmax = cmax if cmax > 0 else 1.0
    for k, est in enumerate(view.estimates):
        colour = EVAL_COLOURS[est.eval_index % len(EVAL_COLOURS)][int(est.refined)]
        dash = "solid" if est.refined else "dash"
        add(_scatter(go, frustum_polylines(est.q, est.t, fr.K, fr.sizes, depth), dec, mode="lines", name=est.label,
                     legendgroup=est.label, line=dict(color=colour, width=2, dash=dash), hoverinfo="skip"),
            owner=k, per=12)
        hover = [f"{n}<br>{est.label}: {_fmt(a)} {view.units}, {_fmt(b)} deg" for n, a, b in zip(fr.names, est.te,
                                                                                                    est.re)]
        add(_scatter(go, est.t, dec, mode="markers", legendgroup=est.label, showlegend=False, name=est.label,
                     marker=dict(size=3, color=colour), text=hover, hovertemplate="%{text}<extra></extra>"),
            role={"kind": "frame", "estimate": k}, owner=k, per=1)
        err = np.repeat(np.nan_to_num(est.te, nan=0.0), 3)
        add(_scatter(go, _segments(fr.t, est.t), dec, mode="lines", legendgroup=est.label, showlegend=False,
                     name=f"{est.label}: error", hoverinfo="skip",
                     line=dict(color=_rounded(err, 6), colorscale=ERROR_SCALE, cmin=0.0, cmax=cmax, width=4,
                               showscale=k == 0, colorbar=dict(title=f"error [{view.units}]", len=0.5))),
            owner=k, per=3)
    for width, label in zip((2, 5, 9), ("m_ij < 1/3", "1/3 <= m_ij < 2/3", "m_ij >= 2/3")):
        roles["graph"].append(add(go.Scatter3d(x=[], y=[], z=[], mode="lines", name=f"view graph: {label}",
                                               legendgroup="graph", hovertemplate="%{text}<extra></extra>",
                                               line=dict(width=width, color=[], colorscale=GRAPH_SCALE, cmin=0,
                                                         cmax=1))))
    up = -np.nanmean(np.asarray(quat_to_matrix(tr.q))[:, :, 1], 0) if len(tr.q) else np.array([0, 0, 1.0])
    up = up / (np.linalg.norm(up) or 1.0)
    fig.update_layout(margin=dict(l=0, r=0, t=0, b=0), legend=dict(x=0.01, y=0.99, bgcolor="rgba(255,255,255,0.7)"),
                      scene=dict(aspectmode="manual", aspectratio=dict(zip("xyz", (hi - lo) / (hi - lo).max())),
                                 camera=dict(up=dict(x=up[0], y=up[1], z=up[2]), eye=dict(x=1.0, y=1.0, z=1.0)),
                                 **{f"{a}axis": dict(title=a, range=[lo[i], hi[i]]) for i, a in enumerate("xyz")}),
                      uirevision="keep",
                      paper_bgcolor="white")
    return fig, roles, dec


def _fmt(v) -> str:
    return "-" if not math.isfinite(float(v)) else f"{float(v):.4g}"


def page_data(view: ViewData, roles: dict, decimals: int) -> dict:
    """What the page's script reads: frames, estimates, evals, windows, thumbnails, trace roles."""
    fr, tr = view.frames, view.train
    return {
        "units": view.units, "thumbs": view.thumbs, "traces": roles,
        "frames": {"names": fr.names, "sequences": fr.sequences, "thumbs": fr.thumbs, "window": view.frame_window,
                   "centres": [_rounded(c, decimals) for c in fr.t]},
        "train": {"names": tr.names, "thumbs": tr.thumbs, "points": view.train_points},
        "estimates": [{"label": e.label, "eval": e.eval_index, "refined": e.refined, "te": _finite(e.te),
                       "re": _finite(e.re), "has": np.isfinite(e.t).all(1).tolist()} for e in view.estimates],
        "evals": [{"label": ev.label, "folder": str(ev.folder),
                   "rows": [None if r is None else {k: r.get(k) for k in ("path", "reason", "matches", "inliers",
                                                                        "window_inliers", "shift", "rotation_deg")}
                            for r in ev.rows]} for ev in view.evals],
        "windows": view.windows,
    }


def render_page(view: ViewData) -> str:
    """The whole HTML page: plotly's bundle inline, so that it opens offline."""
    import plotly.io as pio

    fig, roles, decimals = figure(view)
    plot = pio.to_html(fig, include_plotlyjs=True, full_html=False, div_id="scene",
                       default_width="100%", default_height="100%",
                       config={"displaylogo": False, "responsive": True},
                       post_script="transcampInit(document.getElementById('{plot_id}'));")
    data = json.dumps(page_data(view, roles, decimals), separators=(",", ":"), allow_nan=False)
    data = data.replace("</", "<\\/")
    notes = "".join(f"<li>{html.escape(n)}</li>" for n in view.notes)
    summaries = "".join(
        f"<section><h3>{html.escape(ev.label)}</h3><p class=small>{html.escape(str(ev.folder))}</p>"
        f"<pre>{html.escape(ev.summary)}</pre>"
        + (f'<img class=cdf alt="CDF of {html.escape(ev.label)}" src="{ev.cdf}">' if ev.cdf else "") + "</section>"
        for ev in view.evals)
    return PAGE.format(title=html.escape(view.title), generator=GENERATOR, notes=notes, summaries=summaries,
                       plot=plot, data=data, script=SCRIPT, style=STYLE)


STYLE = """
body { font-family: system-ui, sans-serif; margin: 0; color: #222; }
header { padding: 6px 12px; border-bottom: 1px solid #ddd; }
header h1 { font-size: 15px; margin: 0; } header ul { margin: 2px 0; padding-left: 18px; font-size: 12px; color: #555; }
main { display: flex; height: calc(100vh - 70px); }
#scene-box { flex: 1 1 0; min-width: 0; height: 100%; order: 1; } #scene-box > div { height: 100%; }
aside { order: 2; flex: 0 0 430px; overflow-y: auto; border-left: 1px solid #ddd; padding: 8px 10px; font-size: 13px; }
aside h2 { font-size: 14px; margin: 10px 0 4px; } aside h3 { font-size: 13px; margin: 8px 0 2px; }
pre { font-size: 11px; background: #f6f6f6; padding: 4px; white-space: pre-wrap; }
.small { font-size: 11px; color: #666; margin: 0; word-break: break-all; }
#thumb { max-width: 100%; display: none; border: 1px solid #ccc; }
#info table { border-collapse: collapse; } #info td { padding: 1px 6px 1px 0; vertical-align: top; }
img.cdf { max-width: 100%; } fieldset { border: 1px solid #ddd; margin: 4px 0; } label { margin-right: 8px; }
input[type=number] { width: 6em; }
"""

PAGE = """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><meta name="generator" content="{generator}">
<title>{title}</title><style>{style}</style>
<script type="application/json" id="transcamp-data">{data}</script>
<script>{script}</script></head>
<body>
<header><h1>{title}</h1><ul>{notes}</ul></header>
<main>
<aside>
<h2>Camera</h2>
<div id="panel"><img id="thumb" alt="thumbnail"><div id="info">Click a camera (its centre) to see it here.</div></div>
<h2>Filters</h2>
<div id="filters">
<fieldset><legend>estimates</legend><span id="f-labels"></span></fieldset>
<fieldset><legend>error above</legend>
<input id="f-te" type="number" min="0" step="any"> <span id="f-units"></span> or
<input id="f-re" type="number" min="0" step="any"> deg</fieldset>
<fieldset><legend>refinement path</legend><span id="f-paths"></span></fieldset>
<fieldset><legend>view graph</legend><select id="f-window"></select></fieldset>
<p id="f-count" class="small"></p>
</div>
<h2>Summary</h2>
{summaries}
</aside>
<div id="scene-box">{plot}</div>
</main>
</body></html>
"""

# the page's own script: the panel, the filters and the view graph (plotly draws the rest)
SCRIPT = r"""
function transcampInit(gd) {  // plotly calls it once the scene is drawn; the panel may still be parsing
  if (document.readyState === 'loading') document.addEventListener('DOMContentLoaded', () => transcampStart(gd));
  else transcampStart(gd);
}
function transcampStart(gd) {
  const D = JSON.parse(document.getElementById('transcamp-data').textContent);
  const T = D.traces, M = D.frames.names.length;
  const el = id => document.getElementById(id);
  const fmt = v => (v === null || v === undefined || isNaN(v)) ? '-' : Number(v).toPrecision(4);
  const pathOf = (e, k) => { const r = D.evals[e].rows[k]; return r ? r.path : 'not refined'; };
  const orig = {};
  for (const f of T.filtered) {
    const t = gd.data[f.trace];
    orig[f.trace] = {x: Array.from(t.x), y: Array.from(t.y), z: Array.from(t.z)};
  }

  // filters: estimates, error above a threshold, refinement path
  function box(parent, value, text) {
    const label = document.createElement('label'), input = document.createElement('input');
    input.type = 'checkbox'; input.checked = true; input.value = value;
    input.addEventListener('change', applyFilters);
    label.append(input, ' ' + text); parent.appendChild(label);
  }
  el('f-units').textContent = D.units;
  D.estimates.forEach((s, i) => box(el('f-labels'), i, s.label));
  const paths = new Set();
  D.estimates.forEach(s => s.has.forEach((has, k) => { if (has) paths.add(pathOf(s.eval, k)); }));
  Array.from(paths).sort().forEach(p => box(el('f-paths'), p, p));
  const checked = id => new Set(Array.from(el(id).querySelectorAll('input')).filter(c => c.checked).map(c => c.value));
  function above(s, k, te, re) {
    if (isNaN(te) && isNaN(re)) return true;
    return (!isNaN(te) && s.te[k] !== null && s.te[k] > te) || (!isNaN(re) && s.re[k] !== null && s.re[k] > re);
  }
  function shownMasks() {
    const labels = checked('f-labels'), ps = checked('f-paths');
    const te = parseFloat(el('f-te').value), re = parseFloat(el('f-re').value);
    const est = D.estimates.map((s, i) => s.has.map((has, k) =>
      has && labels.has(String(i)) && ps.has(pathOf(s.eval, k)) && above(s, k, te, re)));
    const gt = [];
    for (let k = 0; k < M; k++) {
      gt.push(labels.size ? est.some(m => m[k]) : D.estimates.some(s => s.has[k] && ps.has(pathOf(s.eval, k))));
    }
    return {est, gt};
  }
  function applyFilters() {
    const m = shownMasks(), xs = [], ys = [], zs = [], idx = [];
    for (const f of T.filtered) {
      const mask = f.owner < 0 ? m.gt : m.est[f.owner], o = orig[f.trace];
      const x = o.x.slice(), y = o.y.slice(), z = o.z.slice();
      for (let k = 0; k < M; k++) {
        if (mask[k]) continue;
        for (let j = k * f.per; j < (k + 1) * f.per; j++) { x[j] = null; y[j] = null; z[j] = null; }
      }
      xs.push(x); ys.push(y); zs.push(z); idx.push(f.trace);
    }
    Plotly.restyle(gd, {x: xs, y: ys, z: zs}, idx);
    el('f-count').textContent = 'showing ' + m.gt.filter(Boolean).length + ' of ' + M + ' evaluated frames';
    return m;
  }
  el('f-te').addEventListener('input', applyFilters);
  el('f-re').addEventListener('input', applyFilters);

  // the view graph of one window: edges between ground-truth centres, three widths by m_ij
  const sel = el('f-window');
  D.windows.forEach((w, i) => {
    const o = document.createElement('option');
    o.value = i; o.textContent = 'window ' + i + ': ' + w.frames.length + ' frames, ' + w.edges.length + ' edges';
    sel.appendChild(o);
  });
  if (!D.windows.length) {
    const o = document.createElement('option');
    o.textContent = 'no view graphs'; sel.appendChild(o); sel.disabled = true;
  }
  sel.addEventListener('change', () => drawWindow(parseInt(sel.value)));
  function drawWindow(w) {
    const win = D.windows[w];
    if (!win) return;
    const cls = [0, 1, 2].map(() => ({x: [], y: [], z: [], c: [], t: []}));
    for (const [a, b, m, inliers] of win.edges) {
      const fa = win.frames[a], fb = win.frames[b];
      if (fa < 0 || fb < 0) continue;
      const c = cls[m < %(lo)s ? 0 : (m < %(hi)s ? 1 : 2)];
      const text = D.frames.names[fa] + ' - ' + D.frames.names[fb] + '<br>m_ij ' + m.toFixed(3) + ', ' +
        inliers + ' inliers';
      for (const [p, t] of [[D.frames.centres[fa], text], [D.frames.centres[fb], text], [[null, null, null], '']]) {
        c.x.push(p[0]); c.y.push(p[1]); c.z.push(p[2]); c.c.push(m); c.t.push(t);
      }
    }
    Plotly.restyle(gd, {x: cls.map(c => c.x), y: cls.map(c => c.y), z: cls.map(c => c.z),
                        'line.color': cls.map(c => c.c), text: cls.map(c => c.t)}, T.graph);
    sel.value = String(w);
  }

  // the panel of the camera clicked
  function row(table, key, value) {
    const tr = table.insertRow();
    tr.insertCell().textContent = key; tr.insertCell().textContent = value;
  }
  function show(kind, k) {
    const info = el('info'), thumb = el('thumb'), table = document.createElement('table');
    const title = document.createElement('h3');
    const group = kind === 'train' ? D.train : D.frames, t = group.thumbs[k];
    info.replaceChildren(title, table);
    title.textContent = group.names[k];
    thumb.style.display = t >= 0 && D.thumbs[t] ? 'block' : 'none';
    if (t >= 0 && D.thumbs[t]) thumb.src = D.thumbs[t];
    if (kind === 'train') {
      row(table, 'camera', 'training view');
      row(table, 'map observations', String(D.train.points[k]));
      return {kind, k};
    }
    const w = D.frames.window[k], win = D.windows[w];
    row(table, 'sequence', D.frames.sequences[k]);
    row(table, 'window', w < 0 ? '-' : w + (win ? ' (' + win.frames.length + ' frames, ' + win.edges.length +
      ' edges)' : ''));
    D.estimates.forEach(s => {
      if (s.has[k]) row(table, s.label, fmt(s.te[k]) + ' ' + D.units + ', ' + fmt(s.re[k]) + ' deg');
    });
    D.evals.forEach(ev => {
      const r = ev.rows[k];
      if (!r) return;
      row(table, ev.label + ': path', r.path + (r.reason ? ' (' + r.reason + ')' : ''));
      row(table, ev.label + ': inliers', r.inliers + ' of ' + r.matches + ' matches; window ' + r.window_inliers);
      row(table, ev.label + ': shift', fmt(parseFloat(r.shift)) + ' ' + D.units + ', ' +
        fmt(parseFloat(r.rotation_deg)) + ' deg');
    });
    if (win) drawWindow(w);
    return {kind, k};
  }
  gd.on('plotly_click', ev => {
    const p = ev && ev.points && ev.points[0];
    const role = p && T.clicks[p.curveNumber];
    if (role) show(role.kind, p.pointNumber);
  });
  if (D.windows.length) {
    let best = 0;
    D.windows.forEach((w, i) => { if (w.edges.length > D.windows[best].edges.length) best = i; });
    drawWindow(best);
  }
  applyFilters();
  window.transcampView = {data: D, show, applyFilters, drawWindow, ready: true};
}
""" % {"lo": EDGE_CLASSES[0], "hi": EDGE_CLASSES[1]}
