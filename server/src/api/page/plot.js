// The places drawn by position (x, y), one SVG circle per place (data-id, data-robot),
// coloured by robot, with each session's path in stamp order, a grid in metres, a
// legend, and the hits of the last query ringed and numbered. Then ClosurePlot: each
// trajectory in the map frame with its loop closures, coloured by state.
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
    fit,
    gridSvg,
  };
})();

// Each trajectory (robot, session) of the chosen map drawn top-down in the map frame
// (its alignment applied to its poses) with its loop closures as lines between their two
// places: accepted, rejected and pending by colour, revoked only when asked for. A
// trajectory not aligned is drawn grey in its own frame, and the notes say so. Polylines
// carry data-robot, data-session, data-alignment; lines data-id, data-state; the SVG
// data-scale (pixels per metre).
const ClosurePlot = (() => {
  const { esc } = Plot;
  const HEIGHT = 440;
  const STATES = ['accepted', 'rejected', 'pending', 'revoked'];
  /// More closure lines than this and the rest are only counted.
  const MAX_LINES = 20000;
  const GREY = '#a3a9b4';
  let svg, tip, last = null;
  const $ = (id) => document.getElementById(id);

  /// (x, y) of a place under a row-major 4×4 (none: as stored).
  function apply(T, p) {
    if (!T) return { x: p.x, y: p.y };
    const z = p.z || 0;
    return { x: T[0] * p.x + T[1] * p.y + T[2] * z + T[3], y: T[4] * p.x + T[5] * p.y + T[6] * z + T[7] };
  }

  function init(el, tipEl) {
    svg = el; tip = tipEl;
    svg.addEventListener('mousemove', (e) => {
      const text = last && e.target.closest && describe(e.target.closest('[data-id], polyline[data-robot]'));
      if (!text) { tip.hidden = true; return; }
      tip.textContent = text;
      const box = svg.getBoundingClientRect();
      tip.style.left = `${e.clientX - box.left + 12}px`;
      tip.style.top = `${e.clientY - box.top + 12}px`;
      tip.hidden = false;
    });
    svg.addEventListener('mouseleave', () => { tip.hidden = true; });
    window.addEventListener('resize', () => { if (last && !$('closures-card').hidden) render(last); });
  }

  function describe(el) {
    if (!el) return '';
    if (el.dataset.robot !== undefined) {
      return `${el.dataset.robot} / ${el.dataset.session} · ${el.dataset.points} places · ${el.dataset.alignment}`;
    }
    const c = last.closures.get(el.dataset.id);
    if (!c) return '';
    return `closure ${c.id} · place ${c.from} → ${c.to} · ${c.state} · ${c.inliers} inliers`
      + `${c.source ? ' · ' + c.source : ''}${c.reason ? ' · ' + c.reason : ''}`;
  }

  /// The trajectories in name order, their points in stamp order (map frame where
  /// aligned), and each place's drawn position by id.
  function trajectories(places, aligns) {
    const by = new Map();
    for (const p of places.values()) {
      if (p.x === null) continue;
      const k = p.robot + '\u0000' + p.session;
      if (!by.has(k)) by.set(k, { robot: p.robot, session: p.session, key: k, list: [] });
      by.get(k).list.push(p);
    }
    const trajs = [...by.values()].sort((a, b) => a.robot.localeCompare(b.robot) || a.session.localeCompare(b.session));
    const pos = new Map();
    for (const t of trajs) {
      t.align = aligns.get(t.key) || { state: 'asking' };
      t.inMap = t.align.state === 'aligned' && !!t.align.T;
      t.list.sort((a, b) => a.stamp - b.stamp || a.seqNum - b.seqNum);
      t.pts = t.list.map((p) => {
        const q = apply(t.inMap ? t.align.T : null, p);
        pos.set(p.id, q);
        return q;
      });
    }
    return { trajs, pos };
  }

  function alignText(t) {
    const a = t.align;
    if (a.state === 'aligned') {
      return a.anchor === `${t.robot} / ${t.session}` ? 'anchor: the map frame' : `aligned · ${a.closures} closure${a.closures === 1 ? '' : 's'}`;
    }
    if (a.state === 'unaligned' || a.state === 'ambiguous') return `${a.state}: own frame`;
    if (a.state === 'error') return `unknown (${a.error})`;
    return 'asking…';
  }

  /// Draws `m` = { places, closures (id → closure), aligns (trajectory → alignment), showRevoked }.
  function render(m) {
    last = m;
    if (!svg) return;
    const w = Math.max(200, Math.round(svg.clientWidth || 600));
    svg.setAttribute('viewBox', `0 0 ${w} ${HEIGHT}`);
    const { trajs, pos } = trajectories(m.places, m.aligns);
    const v = Plot.fit(trajs.flatMap((t) => t.pts), w, HEIGHT);
    svg.dataset.scale = String(v.s);
    const xy = (q) => `${v.px(q.x).toFixed(1)},${v.py(q.y).toFixed(1)}`;
    svg.querySelector('#closure-grid').innerHTML = Plot.gridSvg(v);

    // Own-frame trajectories underneath, then the aligned ones; a dot where each starts.
    let paths = '', starts = '', labels = '';
    for (const t of [...trajs].sort((a, b) => a.inMap - b.inMap)) {
      const colour = t.inMap ? Plot.colorOf(t.robot) : GREY;
      paths += `<polyline class="${t.inMap ? 'in-map' : 'own-frame'}" stroke="${colour}" points="${t.pts.map(xy).join(' ')}"`
        + ` data-robot="${esc(t.robot)}" data-session="${esc(t.session)}" data-alignment="${t.align.state}" data-points="${t.pts.length}"/>`;
      const [x, y] = xy(t.pts[0]).split(',');
      starts += `<circle cx="${x}" cy="${y}" r="3.2" fill="${colour}"/>`;
      if (trajs.length <= 12) labels += `<text x="${+x + 6}" y="${+y - 5}"${t.inMap ? '' : ' class="own-frame"'}>${esc(t.robot)}${t.session ? ' / ' + esc(t.session) : ''}</text>`;
    }
    svg.querySelector('#closure-traj').innerHTML = paths + starts;

    const counts = { accepted: 0, rejected: 0, pending: 0, revoked: 0 };
    const lines = { accepted: '', rejected: '', pending: '', revoked: '' };
    let ends = '', undrawn = 0, drawn = 0, capped = 0;
    for (const c of m.closures.values()) {
      counts[c.state]++;
      if (c.state === 'revoked' && !m.showRevoked) continue;
      const a = pos.get(c.from), b = pos.get(c.to);
      if (!a || !b) { undrawn++; continue; }
      if (drawn++ >= MAX_LINES) { capped++; continue; }
      const [x1, y1] = xy(a).split(','), [x2, y2] = xy(b).split(',');
      lines[c.state] += `<line x1="${x1}" y1="${y1}" x2="${x2}" y2="${y2}" data-id="${esc(c.id)}" data-state="${c.state}"/>`;
      // Accepted closures join places that coincide in the map frame: their ends show them.
      if (c.state === 'accepted') ends += `<circle cx="${x1}" cy="${y1}" r="2.4"/><circle cx="${x2}" cy="${y2}" r="2.4"/>`;
    }
    svg.querySelector('#closure-lines').innerHTML = ['revoked', 'rejected', 'pending', 'accepted']
      .map((s) => `<g class="s-${s}">${lines[s]}</g>`).join('') + `<g class="ends">${ends}</g>`;
    svg.querySelector('#closure-labels').innerHTML = labels;

    $('closure-legend').innerHTML = STATES.map((s) => `<span class="item" data-state="${s}" data-count="${counts[s]}">`
      + `<span class="line-swatch s-${s}"></span>${s} <b>${counts[s].toLocaleString('en')}</b>`
      + `${s === 'revoked' && !m.showRevoked && counts[s] ? ' <span class="muted">(hidden)</span>' : ''}</span>`).join('');
    const rows = trajs.map((t) => `<tr data-robot="${esc(t.robot)}" data-session="${esc(t.session)}" data-alignment="${t.align.state}"${t.inMap ? '' : ' class="own-frame"'}>`
      + `<td><span class="swatch" style="background:${t.inMap ? Plot.colorOf(t.robot) : GREY}"></span>${esc(t.robot)}${t.session ? ' / ' + esc(t.session) : ''}</td>`
      + `<td class="num">${t.pts.length}</td><td>${esc(alignText(t))}</td></tr>`).join('');
    $('closure-trajs').tBodies[0].innerHTML = rows || '<tr><td colspan="3" class="muted">No places with a pose.</td></tr>';

    const anchor = [...m.aligns.values()].find((a) => a.anchor);
    $('closure-frame').textContent = anchor ? `map frame: ${anchor.anchor}` : '';
    const own = trajs.filter((t) => !t.inMap).map((t) => `${t.robot}${t.session ? ' / ' + t.session : ''}`);
    const notes = [];
    if (own.length) notes.push(`Not in the map frame, drawn grey in ${own.length === 1 ? 'its' : 'their'} own frame: ${own.join(', ')}.`);
    if (undrawn) notes.push(`${undrawn} closure${undrawn === 1 ? '' : 's'} not drawn: a place without a pose or no longer in the map.`);
    if (capped) notes.push(`Drawing ${MAX_LINES} of ${MAX_LINES + capped} closures.`);
    if (!m.closures.size) notes.push('No loop closures in this map yet.');
    $('closure-note').textContent = notes.join(' ');
    svg.dataset.seq = m.seq;
  }

  return { init, render };
})();
