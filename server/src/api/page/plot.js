// The places drawn by position (x, y), one SVG circle per place (data-id, data-robot),
// coloured by robot, with each session's path in stamp order, a grid in metres, a
// legend, and the hits of the last query ringed and numbered.
'use strict';

const Plot = (() => {
  const PALETTE = ['#2563eb', '#e4572e', '#16a34a', '#9333ea', '#f59e0b', '#0891b2', '#db2777', '#65a30d', '#7c3aed', '#475569'];
  /// More circles than this and only the newest are drawn (the legend says so).
  const MAX_POINTS = 50000;
  const HEIGHT = 440;
  const colors = new Map();
  let svg, tip, onPick, places = new Map(), hits = [], fresh = new Map(), showPaths = true;
  let view = null; // the current data → pixel transform

  const esc = (s) => String(s).replace(/[&<>"']/g, (c) => ({ '&': '&amp;', '<': '&lt;', '>': '&gt;', '"': '&quot;', "'": '&#39;' }[c]));
  const fmt = (v) => (Math.abs(v) >= 1000 || Number.isInteger(v) ? v.toFixed(0) : v.toFixed(Math.abs(v) < 10 ? 2 : 1));

  function colorOf(robot) {
    if (!colors.has(robot)) {
      const i = colors.size;
      colors.set(robot, i < PALETTE.length ? PALETTE[i] : `hsl(${(i * 137.508) % 360} 65% 45%)`);
    }
    return colors.get(robot);
  }

  function init(el, tipEl, pick) {
    svg = el; tip = tipEl; onPick = pick;
    svg.addEventListener('mousemove', (e) => {
      const c = e.target.closest && e.target.closest('#place-layer circle');
      if (!c) { tip.hidden = true; return; }
      const p = places.get(c.dataset.id);
      if (!p) return;
      tip.textContent = `place ${p.id} · ${p.robot} / ${p.session} · (${fmt(p.x)}, ${fmt(p.y)})`;
      const box = svg.getBoundingClientRect();
      tip.style.left = `${e.clientX - box.left + 12}px`;
      tip.style.top = `${e.clientY - box.top + 12}px`;
      tip.hidden = false;
    });
    svg.addEventListener('mouseleave', () => { tip.hidden = true; });
    svg.addEventListener('click', (e) => {
      const c = e.target.closest && e.target.closest('#place-layer circle');
      if (c) onPick(c.dataset.id);
    });
    window.addEventListener('resize', () => render());
  }

  /// Assigns colours to robots in name order (then in order of appearance).
  function resetColors(robots) {
    colors.clear();
    [...robots].sort().forEach(colorOf);
  }

  function niceStep(span) {
    const raw = span / 6;
    const p = Math.pow(10, Math.floor(Math.log10(raw)));
    const m = raw / p;
    return (m < 1.5 ? 1 : m < 3.5 ? 2 : m < 7.5 ? 5 : 10) * p;
  }

  function fit(pts, w, h) {
    let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
    for (const p of pts) {
      if (p.x < x0) x0 = p.x; if (p.x > x1) x1 = p.x;
      if (p.y < y0) y0 = p.y; if (p.y > y1) y1 = p.y;
    }
    if (!pts.length) { x0 = -10; x1 = 10; y0 = -10; y1 = 10; }
    const pad = Math.max(x1 - x0, y1 - y0, 2) * 0.06;
    x0 -= pad; x1 += pad; y0 -= pad; y1 += pad;
    const m = 28;
    const s = Math.min((w - 2 * m) / (x1 - x0), (h - 2 * m) / (y1 - y0));
    const cx = (x0 + x1) / 2, cy = (y0 + y1) / 2;
    return { s, cx, cy, w, h, px: (x) => w / 2 + (x - cx) * s, py: (y) => h / 2 - (y - cy) * s };
  }

  function gridSvg(v) {
    const xs = [(0 - v.w / 2) / v.s + v.cx, (v.w / 2) / v.s + v.cx];
    const ys = [v.cy - (v.h / 2) / v.s, v.cy + (v.h / 2) / v.s];
    const step = niceStep(Math.max(xs[1] - xs[0], ys[1] - ys[0]));
    let out = '';
    for (let x = Math.ceil(xs[0] / step) * step; x <= xs[1]; x += step) {
      const px = v.px(x).toFixed(1);
      out += `<line x1="${px}" x2="${px}" y1="0" y2="${v.h}"${Math.abs(x) < step / 1e6 ? ' class="axis"' : ''}/>`;
      out += `<text x="${+px + 3}" y="${v.h - 4}">${fmt(+x.toPrecision(12))} m</text>`;
    }
    for (let y = Math.ceil(ys[0] / step) * step; y <= ys[1]; y += step) {
      const py = v.py(y).toFixed(1);
      out += `<line x1="0" x2="${v.w}" y1="${py}" y2="${py}"${Math.abs(y) < step / 1e6 ? ' class="axis"' : ''}/>`;
      out += `<text x="3" y="${+py - 3}">${fmt(+y.toPrecision(12))} m</text>`;
    }
    return out;
  }

  function pathsSvg(v, pts) {
    const bySession = new Map();
    for (const p of pts) {
      const key = p.robot + '\u0000' + p.session;
      if (!bySession.has(key)) bySession.set(key, []);
      bySession.get(key).push(p);
    }
    let out = '';
    for (const list of bySession.values()) {
      if (list.length < 2) continue;
      list.sort((a, b) => a.stamp - b.stamp || a.seqNum - b.seqNum);
      const d = list.map((p) => `${v.px(p.x).toFixed(1)},${v.py(p.y).toFixed(1)}`).join(' ');
      out += `<polyline stroke="${colorOf(list[0].robot)}" points="${d}"/>`;
    }
    return out;
  }

  let pending = false;
  /// Redraws at the next turn of the event loop, once for any number of changes.
  function schedule() {
    if (pending) return;
    pending = true;
    setTimeout(() => { pending = false; render(); }, 0);
  }

  function render() {
    if (!svg) return;
    const w = Math.max(200, Math.round(svg.clientWidth || 600));
    svg.setAttribute('viewBox', `0 0 ${w} ${HEIGHT}`);
    let pts = [];
    for (const p of places.values()) if (p.x !== null) pts.push(p);
    const unposed = places.size - pts.length;
    const capped = pts.length > MAX_POINTS ? pts.length : 0;
    if (capped) pts = pts.sort((a, b) => a.seqNum - b.seqNum).slice(-MAX_POINTS);
    const v = (view = fit(pts, w, HEIGHT));
    const r = pts.length > 5000 ? 2 : pts.length > 1000 ? 2.6 : 3.4;
    const now = Date.now();
    for (const [id, t] of fresh) if (now - t > 2500) fresh.delete(id);
    let circles = '';
    for (const p of pts) {
      // A point added in the last moments keeps pulsing where its animation had got to.
      const cls = fresh.has(p.id) ? ` class="fresh" style="animation-delay:-${now - fresh.get(p.id)}ms"` : '';
      circles += `<circle cx="${v.px(p.x).toFixed(1)}" cy="${v.py(p.y).toFixed(1)}" r="${r}" fill="${colorOf(p.robot)}" data-id="${esc(p.id)}" data-robot="${esc(p.robot)}"${cls}/>`;
    }
    svg.querySelector('#grid-layer').innerHTML = gridSvg(v);
    svg.querySelector('#path-layer').innerHTML = showPaths ? pathsSvg(v, pts) : '';
    const layer = svg.querySelector('#place-layer');
    layer.innerHTML = circles;
    layer.dataset.count = String(pts.length);
    renderHits();
    renderLegend(unposed, capped);
  }

  function renderHits() {
    let out = '';
    hits.forEach((h, i) => {
      const p = places.get(h);
      if (!p || p.x === null || !view) return;
      const x = view.px(p.x), y = view.py(p.y);
      out += `<circle cx="${x.toFixed(1)}" cy="${y.toFixed(1)}" r="7"/><text x="${(x + 8).toFixed(1)}" y="${(y - 6).toFixed(1)}">${i + 1}</text>`;
    });
    svg.querySelector('#hit-layer').innerHTML = out;
  }

  function renderLegend(unposed, capped) {
    const counts = new Map();
    for (const p of places.values()) counts.set(p.robot, (counts.get(p.robot) || 0) + 1);
    const robots = [...counts.keys()].sort();
    let out = robots.map((r) => `<span class="item" data-robot="${esc(r)}"><span class="swatch" style="background:${colorOf(r)}"></span>${esc(r)} <span class="muted">${counts.get(r)}</span></span>`).join('');
    if (!robots.length) out = '<span class="note">No places in this map yet.</span>';
    if (unposed) out += `<span class="note">${unposed} without a pose (not drawn)</span>`;
    if (capped) out += `<span class="note">drawing the newest ${MAX_POINTS} of ${capped}</span>`;
    document.getElementById('legend').innerHTML = out;
  }

  return {
    init,
    /// The place set to draw (a Map id → place, shared with the caller).
    setPlaces(map) { places = map; resetColors(new Set([...map.values()].map((p) => p.robot))); hits = []; render(); },
    changed(id) { if (id !== undefined) fresh.set(id, Date.now()); schedule(); },
    setHits(ids) { hits = ids; renderHits(); },
    setShowPaths(on) { showPaths = on; render(); },
    colorOf,
    esc,
    fmt,
  };
})();
