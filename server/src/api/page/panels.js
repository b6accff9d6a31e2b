// The page's panels: messages, the confirmation dialog, places per robot and session,
// recent changes, robots and their tokens, query hits, one place's details.
'use strict';

const Panels = (() => {
  const $ = (id) => document.getElementById(id);
  const esc = Plot.esc;
  const MAX_CHANGES = 100;

  /// A message to the person: an error (default) or information.
  function say(text, kind) {
    $('message-text').textContent = text;
    $('message').className = kind === 'info' ? 'info' : '';
    $('message').hidden = false;
  }
  function unsay() { $('message').hidden = true; }

  /// Asks before something that cannot be undone; resolves true on "Delete".
  function confirm(text, okLabel) {
    const d = $('confirm');
    $('confirm-text').textContent = text;
    $('confirm-ok').textContent = okLabel || 'Delete';
    d.returnValue = '';
    return new Promise((resolve) => {
      d.addEventListener('close', () => resolve(d.returnValue === 'ok'), { once: true });
      d.showModal();
    });
  }

  function nsDate(ns) {
    const ms = Number(ns || 0) / 1e6;
    if (!ms) return '—';
    const d = new Date(ms);
    const pad = (n) => String(n).padStart(2, '0');
    return `${d.getFullYear()}-${pad(d.getMonth() + 1)}-${pad(d.getDate())} ${pad(d.getHours())}:${pad(d.getMinutes())}`;
  }

  /// Places per robot, and per session within each robot, with delete buttons.
  function renderCounts(places) {
    const byRobot = new Map();
    for (const p of places.values()) {
      if (!byRobot.has(p.robot)) byRobot.set(p.robot, new Map());
      const s = byRobot.get(p.robot);
      s.set(p.session, (s.get(p.session) || 0) + 1);
    }
    let rows = '';
    for (const robot of [...byRobot.keys()].sort()) {
      const sessions = byRobot.get(robot);
      const total = [...sessions.values()].reduce((a, b) => a + b, 0);
      const r = esc(robot);
      rows += `<tr class="robot-row" data-robot="${r}"><td><span class="swatch" style="background:${Plot.colorOf(robot)}"></span>${r}</td>`
        + `<td class="num">${total}</td><td class="actions"><button class="link" data-del-robot="${r}" title="delete every place of this robot">delete</button></td></tr>`;
      for (const session of [...sessions.keys()].sort()) {
        const s = esc(session);
        rows += `<tr class="session-row" data-robot="${r}" data-session="${s}"><td>${s || '<span class="muted">(no session)</span>'}</td>`
          + `<td class="num">${sessions.get(session)}</td><td class="actions"><button class="link" data-del-robot="${r}" data-del-session="${s}" title="delete this session's places">delete</button></td></tr>`;
      }
    }
    if (!rows) rows = '<tr><td colspan="3" class="muted">No places.</td></tr>';
    $('counts').tBodies[0].innerHTML = rows;
  }

  /** Bytes like 1.2 MB: what a person compares against a radio's budget. */
  function bytes(n) {
    const v = Number(n || 0);
    if (v < 1024) return `${v} B`;
    const units = ['KB', 'MB', 'GB', 'TB'];
    let x = v / 1024, i = 0;
    while (x >= 1024 && i < units.length - 1) { x /= 1024; i++; }
    return `${x.toFixed(x < 10 ? 1 : 0)} ${units[i]}`;
  }

  function renderLink(robotBytes) {
    const rows = Object.keys(robotBytes || {}).sort().map((robot) => {
      const b = robotBytes[robot] || {};
      return `<tr data-robot="${esc(robot)}"><td><span class="swatch" style="background:${Plot.colorOf(robot)}"></span>${esc(robot)}</td>`
        + `<td class="num">${bytes(b.received_global)}</td><td class="num">${bytes(b.received_local)}</td>`
        + `<td class="num">${bytes(b.received_other)}</td><td class="num">${bytes(b.sent)}</td></tr>`;
    });
    $('link-card').hidden = rows.length === 0;
    $('link').tBodies[0].innerHTML = rows.join('');
  }

  function describe(ev) {
    const p = ev.place || {};
    const added = ev.kind === 'EVENT_ADDED';
    const pose = p.pose ? ` (${Plot.fmt(p.pose.x || 0)}, ${Plot.fmt(p.pose.y || 0)})` : '';
    const who = esc(p.robot_id || '?') + (added && p.session_id ? ' / ' + esc(p.session_id) : '');
    return `<span class="seq">${esc(ev.seq)}</span><span class="${added ? 'kind-added' : 'kind-deleted'}">${added ? 'added' : 'deleted'}</span>`
      + `<span>place ${esc(p.id || '?')} · ${who}${added ? pose : ''}</span>`;
  }

  /// One change at the top of the list of recent changes.
  function addChange(ev) {
    const li = document.createElement('li');
    li.className = 'fresh';
    li.dataset.seq = ev.seq;
    li.dataset.kind = ev.kind;
    li.innerHTML = describe(ev);
    const list = $('changes');
    list.prepend(li);
    while (list.children.length > MAX_CHANGES) list.lastElementChild.remove();
    $('changes-empty').hidden = true;
  }

  function clearChanges() {
    $('changes').innerHTML = '';
    $('changes-empty').hidden = false;
  }

  function liveStatus(state, text) {
    const pill = $('live-status');
    pill.className = 'pill ' + state;
    pill.textContent = { live: 'live', retrying: 'reconnecting', stopped: 'stopped' }[state] || state;
    pill.title = text || '';
  }

  function renderRobots(robots) {
    const rows = robots.map((r) => {
      const id = esc(r.robot_id);
      return `<tr data-robot="${id}"><td>${id}</td><td class="muted small">${nsDate(r.created_ns)}</td>`
        + `<td class="actions"><button class="link" data-revoke="${id}">revoke</button></td></tr>`;
    }).join('');
    $('robots').tBodies[0].innerHTML = rows;
    $('robots-empty').hidden = robots.length > 0;
  }

  function showToken(robot, token) {
    $('new-token-robot').textContent = robot;
    $('new-token-value').textContent = token;
    $('new-token').hidden = false;
  }
  function hideToken() {
    $('new-token-value').textContent = '';
    $('new-token').hidden = true;
  }

  /// A pasted vector: a JSON array or numbers separated by commas, spaces or newlines.
  function parseVector(text) {
    const t = text.trim();
    if (!t) throw new Error('paste a vector first');
    const parts = t.replace(/^\[|\]$/g, '').split(/[\s,;]+/).filter(Boolean);
    return parts.map((s, i) => {
      const v = Number(s);
      if (!Number.isFinite(v)) throw new Error(`value ${i + 1} (${JSON.stringify(s.slice(0, 20))}) is not a number`);
      return v;
    });
  }

  function renderHits(hits) {
    const rows = hits.map((h, i) => {
      const pose = h.pose ? `${Plot.fmt(h.pose.x || 0)}, ${Plot.fmt(h.pose.y || 0)}` : '—';
      return `<tr data-id="${esc(h.place_id)}"${h.is_match ? ' class="match"' : ''}><td>${i + 1}</td><td>${esc(h.place_id)}</td>`
        + `<td><span class="swatch" style="background:${Plot.colorOf(h.robot_id || '')}"></span>${esc(h.robot_id || '')}</td><td>${esc(h.session_id || '')}</td>`
        + `<td class="num">${(h.global_distance || 0).toFixed(4)}</td><td class="num">${(h.score || 0).toFixed(4)}</td>`
        + `<td>${h.is_match ? 'yes' : ''}</td><td class="num">${pose}</td></tr>`;
    }).join('');
    $('hits').tBodies[0].innerHTML = rows || '<tr><td colspan="8" class="muted">No hits (the map may be empty or the filters exclude everything).</td></tr>';
    $('hits').hidden = false;
  }

  /// One place's details under the plot, with actions.
  function showPlace(p, channels) {
    const pose = p.pose || {};
    const labels = Object.entries(p.labels || {}).map(([k, v]) => `${esc(k)}=${esc(v)}`).join(', ') || '—';
    const globals = Object.entries(p.global_descriptors || {});
    const usable = globals.filter(([name]) => channels.some((c) => c.name === name));
    $('place-detail').innerHTML = `<strong>place ${esc(p.id)}</strong> · ${esc(p.robot_id || '')} / ${esc(p.session_id || '')}`
      + ` · stamp ${esc(p.stamp_ns || 0)} ns · seq ${esc(p.seq || 0)}<br>`
      + `pose (${Plot.fmt(pose.x || 0)}, ${Plot.fmt(pose.y || 0)}, ${Plot.fmt(pose.z || 0)})`
      + `${pose.frame ? ' in ' + esc(pose.frame) : ''} · labels ${labels} · `
      + `descriptors ${globals.map(([n, v]) => `${esc(n)} (${(v.values || []).length}-d)`).join(', ') || '—'}`
      + '<div class="row">'
      + (usable.length ? `<button type="button" data-query-with="${esc(usable[0][0])}">Query with its descriptor</button>` : '')
      + `<button type="button" class="quiet" data-delete-place="${esc(p.id)}">Delete this place</button>`
      + '<button type="button" class="quiet" data-close-detail="1">Close</button></div>';
    $('place-detail').hidden = false;
  }

  return {
    say, unsay, confirm, renderCounts, renderLink, addChange, clearChanges, liveStatus, renderRobots,
    showToken, hideToken, parseVector, renderHits, showPlace, nsDate,
  };
})();
