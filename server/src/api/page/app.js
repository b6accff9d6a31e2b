// The page's state and wiring: the token, the maps, the chosen map's places (listed
// once, then kept current by the map's live changes), its loop closures and alignments,
// robots, deletes and queries.
// URL fragment: #map=NAME picks a map; #token=T stores the admin token (then is removed).
'use strict';

(() => {
  const $ = (id) => document.getElementById(id);
  const { api, enc } = Net;
  const PAGE = 10000;
  /// Closures come in pages of at most this many (the server's most).
  const CLOSURE_PAGE = 1000;
  /// How often the closures changed since the last look are asked for (ms).
  const CLOSURE_POLL = 5000;
  const S = { maps: [], map: null, info: null, stats: null, places: new Map(), stream: null, gen: 0, lastSeq: '0', cl: null };

  /// A place as the page keeps it (ids and seqs stay strings: they are 64-bit).
  function norm(p) {
    const pose = p.pose;
    return {
      id: String(p.id || '0'), robot: p.robot_id || '', session: p.session_id || '',
      stamp: Number(p.stamp_ns || 0), seqNum: Number(p.seq || 0),
      x: pose ? pose.x || 0 : null, y: pose ? pose.y || 0 : null, z: pose ? pose.z || 0 : null,
    };
  }

  function fail(what, e) {
    if (e.code === 'UNAUTHENTICATED') {
      $('token-form').classList.add('needed');
      $('server-status').textContent = 'this server needs the admin token';
      Panels.say(`${what}: ${e.message}. Enter the admin token above.`);
    } else {
      Panels.say(`${what}: ${e.message}`);
    }
  }

  function setHash() {
    history.replaceState(null, '', S.map ? '#map=' + enc(S.map) : location.pathname);
  }

  // ---- maps ----

  async function refreshMaps() {
    try {
      const { maps } = await api('GET', '/v1/maps');
      S.maps = (maps || []).sort((a, b) => a.name.localeCompare(b.name));
      $('token-form').classList.remove('needed');
      const authText = Net.token() ? 'admin token set' : 'no token (auth off)';
      $('server-status').textContent = `connected · ${S.maps.length} map${S.maps.length === 1 ? '' : 's'} · ${authText}`;
      renderMaps();
      return true;
    } catch (e) {
      fail('Listing maps', e);
      return false;
    }
  }

  function renderMaps() {
    const ul = $('maps');
    ul.innerHTML = S.maps.map((m) => {
      const n = m.name === S.map ? S.places.size : Number(m.place_count || 0);
      return `<li data-map="${Plot.esc(m.name)}"${m.name === S.map ? ' class="selected"' : ''}>`
        + `<span class="map-name">${Plot.esc(m.name)}</span><span class="map-count" data-count="${n}">${n.toLocaleString('en')}</span></li>`;
    }).join('');
    $('maps-empty').hidden = S.maps.length > 0;
  }

  // ---- one map ----

  async function selectMap(name) {
    const gen = ++S.gen;
    if (S.stream) S.stream.close();
    S.stream = null;
    S.map = name;
    setHash();
    renderMaps();
    $('no-map').hidden = true;
    $('map-view').hidden = false;
    $('map-name').textContent = name;
    $('map-summary').textContent = 'loading…';
    $('place-detail').hidden = true;
    $('hits').hidden = true;
    $('query-info').textContent = '';
    Panels.hideToken();
    Panels.clearChanges();
    Panels.liveStatus('off', '');
    S.cl = null;
    showClosures(false);
    try {
      const [info, stats] = await Promise.all([api('GET', `/v1/maps/${enc(name)}`), api('GET', `/v1/maps/${enc(name)}/stats`)]);
      // Every change after this seq comes through the stream; listing after taking it
      // may show some of them already, which the stream then repeats harmlessly.
      const places = new Map();
      let cursor = '0';
      for (;;) {
        const page = await api('GET', `/v1/maps/${enc(name)}/places?after_seq=${cursor}&limit=${PAGE}`);
        for (const p of page.places || []) places.set(String(p.id), norm(p));
        if (!page.next_after_seq || gen !== S.gen) break;
        cursor = String(page.next_after_seq);
      }
      if (gen !== S.gen) return;
      Object.assign(S, { info, stats, places, lastSeq: String(stats.last_seq || 0) });
      Plot.setPlaces(places);
      renderAll();
      fillChannels();
      S.stream = Net.follow(name, S.lastSeq, {
        change: (ev) => gen === S.gen && onChange(ev),
        status: (state, text) => gen === S.gen && Panels.liveStatus(state, text),
        fatal: (e) => gen === S.gen && onStreamEnd(name, e),
      });
      loadRobots(gen);
      S.cl = newClosures();
      refreshClosures();
    } catch (e) {
      if (gen !== S.gen) return;
      $('map-summary').textContent = '';
      fail(`Loading map "${name}"`, e);
    }
  }

  function onChange(ev) {
    const p = ev.place || {};
    const id = String(p.id || '0');
    if (ev.kind === 'EVENT_ADDED') {
      // An addition since deleted carries no pose; its deletion follows.
      if (p.pose || !S.places.has(id)) S.places.set(id, norm(p));
      Plot.changed(id);
    } else if (ev.kind === 'EVENT_DELETED') {
      S.places.delete(id);
      Plot.changed();
    }
    S.lastSeq = ev.seq;
    Panels.addChange(ev);
    scheduleCounts();
    closuresSoon();
  }

  function onStreamEnd(name, e) {
    if (e.code === 'NOT_FOUND') {
      Panels.say(`Map "${name}" was deleted: ${e.message}`);
      S.map = null;
      S.cl = null;
      S.places = new Map();
      $('map-view').hidden = true;
      $('no-map').hidden = false;
      setHash();
      refreshMaps();
    } else if (e.code === 'OUT_OF_RANGE' || e.code === 'FAILED_PRECONDITION') {
      Panels.say(`Live changes of "${name}" could not resume (${e.message}); the map was loaded again.`, 'info');
      selectMap(name);
    } else {
      fail(`Live changes of "${name}" stopped`, e);
    }
  }

  let countsPending = false;
  function scheduleCounts() {
    if (countsPending) return;
    countsPending = true;
    setTimeout(() => { countsPending = false; renderAll(); }, 0);
  }

  function renderAll() {
    Panels.renderCounts(S.places);
    Panels.renderLink(S.stats.robot_bytes);
    renderMaps();
    const robots = new Set(), sessions = new Set();
    for (const p of S.places.values()) { robots.add(p.robot); sessions.add(p.robot + '\u0000' + p.session); }
    const mb = (Number(S.stats.bytes_on_disk || 0) / 1048576).toFixed(1);
    const ch = ((S.info.schema || {}).channels || []).map((c) => `${c.name} (${c.dim}-d ${(c.metric || '').replace('METRIC_', '').toLowerCase()})`).join(', ');
    $('map-summary').innerHTML = `<span id="place-count">${S.places.size.toLocaleString('en')}</span> places · ${robots.size} robots · `
      + `${sessions.size} sessions · last seq ${Plot.esc(S.lastSeq)} · ${mb} MB on disk · channels ${Plot.esc(ch || '—')}`;
  }

  // Bytes per robot come with the map's stats, asked for again every few seconds.
  async function refreshLink() {
    const name = S.map, gen = S.gen;
    try {
      const stats = await api('GET', `/v1/maps/${enc(name)}/stats`);
      if (gen === S.gen && S.stats) { S.stats = stats; Panels.renderLink(stats.robot_bytes); }
    } catch (_) { /* the next poll tries again; the stream reports a lost server */ }
  }

  function fillChannels() {
    const chans = (S.info.schema || {}).channels || [];
    $('query-channel').innerHTML = chans.map((c) => `<option value="${Plot.esc(c.name)}">${Plot.esc(c.name)} (${c.dim}-d)</option>`).join('');
  }

  // ---- loop closures ----
  // Listed once per map, then kept current: the event stream carries places only, so the
  // closures changed after the last seq seen are asked for every few seconds, shortly
  // after a place changes, and on Refresh; when any changed (or a trajectory appeared),
  // every trajectory's alignment is asked for again.

  const CLOSURE_STATE = { CLOSURE_PENDING: 'pending', CLOSURE_ACCEPTED: 'accepted', CLOSURE_REJECTED: 'rejected', CLOSURE_REVOKED: 'revoked' };
  const ALIGN_STATE = { ALIGNMENT_ALIGNED: 'aligned', ALIGNMENT_UNALIGNED: 'unaligned', ALIGNMENT_AMBIGUOUS: 'ambiguous' };

  function newClosures() {
    return { list: new Map(), seq: '0', aligns: new Map(), trajs: '', busy: false, again: false, full: false, shown: false };
  }

  function normClosure(c) {
    return {
      id: String(c.id || '0'), from: String(c.from_place || '0'), to: String(c.to_place || '0'),
      state: CLOSURE_STATE[c.state] || 'pending', inliers: c.inliers || 0, reason: c.reason || '',
      source: c.source || '', seq: String(c.seq || '0'),
    };
  }

  function normAlignment(a) {
    const T = (a.transform || []).length === 16 ? a.transform.map(Number) : null;
    const anchor = a.anchor_robot_id ? a.anchor_robot_id + (a.anchor_session_id ? ' / ' + a.anchor_session_id : '') : '';
    return { state: ALIGN_STATE[a.state] || 'unaligned', T, anchor, closures: a.closures || 0 };
  }

  function showClosures(on) {
    $('closures-card').hidden = !on;
    $('grid').classList.toggle('with-closures', on);
  }

  /// Merges the closures changed after `into.seq` into `into` (`cl` or a fresh list);
  /// true when there were any.
  async function fetchClosures(cl, into) {
    let any = false;
    for (;;) {
      const page = await api('GET', `/v1/maps/${enc(S.map)}/closures?after_seq=${into.seq}&limit=${CLOSURE_PAGE}`);
      if (cl !== S.cl) return false;
      const list = page.closures || [];
      for (const c of list) {
        const n = normClosure(c);
        into.list.set(n.id, n);
        into.seq = n.seq; // in seq order
      }
      any = any || list.length > 0;
      if (list.length < CLOSURE_PAGE) return any;
    }
  }

  /// Every trajectory's alignment, a few at a time.
  async function fetchAlignments(cl, trajs) {
    const out = new Map();
    const todo = [...trajs];
    const worker = async () => {
      for (let t = todo.pop(); t; t = todo.pop()) {
        const [key, robot, session] = t;
        try {
          out.set(key, normAlignment(await api('GET', `/v1/maps/${enc(S.map)}/alignment?${new URLSearchParams({ robot, session })}`)));
        } catch (e) {
          out.set(key, { state: 'error', error: e.message, T: null });
        }
      }
    };
    await Promise.all(Array.from({ length: 6 }, worker));
    if (cl === S.cl) cl.aligns = out;
  }

  /// Brings the closures view up to date (once at a time; a call meanwhile runs after);
  /// `full` lists them all again, the old ones shown until the new list is complete.
  async function refreshClosures(full) {
    const cl = S.cl;
    if (!cl) return;
    cl.full = cl.full || !!full;
    if (cl.busy) { cl.again = true; return; }
    cl.busy = true;
    try {
      const into = cl.full ? { list: new Map(), seq: '0' } : cl;
      const changed = (await fetchClosures(cl, into)) || cl.full;
      if (cl.full && cl === S.cl) Object.assign(cl, { list: into.list, seq: into.seq, full: false });
      const trajs = new Map();
      for (const p of S.places.values()) trajs.set(p.robot + '\u0000' + p.session, [p.robot + '\u0000' + p.session, p.robot, p.session]);
      const keys = [...trajs.keys()].sort().join('\u0001');
      if (cl !== S.cl) return;
      cl.shown = cl.shown || !!(S.info.schema || {}).closures || cl.list.size > 0;
      if (!cl.shown) return;
      if (changed || keys !== cl.trajs || !cl.aligns.size) {
        await fetchAlignments(cl, trajs.values());
        cl.trajs = keys;
      }
      if (cl !== S.cl) return;
      showClosures(true);
      drawClosures();
    } catch (e) {
      if (cl === S.cl) fail('Loading the loop closures', e);
    } finally {
      cl.busy = false;
      if (cl.again && cl === S.cl) { cl.again = false; refreshClosures(); }
    }
  }

  function drawClosures() {
    const cl = S.cl;
    if (!cl || !cl.shown) return;
    ClosurePlot.render({ places: S.places, closures: cl.list, aligns: cl.aligns, showRevoked: $('show-revoked').checked, seq: cl.seq });
  }

  let closuresTimer = null;
  /// After a place change: the trajectories redrawn, and their closures asked for, once
  /// for any number of changes close together.
  function closuresSoon() {
    if (closuresTimer) return;
    closuresTimer = setTimeout(() => { closuresTimer = null; drawClosures(); refreshClosures(); }, 400);
  }

  // ---- robots ----

  async function loadRobots(gen) {
    try {
      const { robots } = await api('GET', `/v1/maps/${enc(S.map)}/robots`);
      if (gen === undefined || gen === S.gen) Panels.renderRobots(robots || []);
    } catch (e) {
      fail('Listing robots', e);
    }
  }

  async function register(robot) {
    try {
      const r = await api('POST', `/v1/maps/${enc(S.map)}/robots`, { robot_id: robot });
      Panels.showToken(r.robot_id, r.token);
      $('register-robot').value = '';
      loadRobots();
    } catch (e) {
      fail(`Registering robot "${robot}"`, e);
    }
  }

  async function revoke(robot) {
    if (!await Panels.confirm(`Revoke the token of robot "${robot}" on map "${S.map}"? It stops working at once, open streams included. Its places stay.`, 'Revoke')) return;
    try {
      await api('DELETE', `/v1/maps/${enc(S.map)}/robots/${enc(robot)}`);
      Panels.say(`Robot "${robot}" revoked.`, 'info');
      loadRobots();
    } catch (e) {
      fail(`Revoking robot "${robot}"`, e);
    }
  }

  // ---- deletes ----

  async function deleteWhere(robot, session) {
    let n = 0;
    for (const p of S.places.values()) if (p.robot === robot && (session === undefined || p.session === session)) n++;
    const what = session === undefined ? `robot "${robot}"` : `robot "${robot}" in session "${session}"`;
    if (!await Panels.confirm(`Delete the ${n} place${n === 1 ? '' : 's'} of ${what} from map "${S.map}"? This cannot be undone.`)) return;
    const q = new URLSearchParams({ robot });
    if (session !== undefined) q.set('session', session);
    try {
      const r = await api('DELETE', `/v1/maps/${enc(S.map)}/places?${q}`);
      Panels.say(`Deleted ${r.deleted || 0} places of ${what}.`, 'info');
    } catch (e) {
      fail(`Deleting the places of ${what}`, e);
    }
  }

  async function deletePlace(id) {
    if (!await Panels.confirm(`Delete place ${id} from map "${S.map}"? This cannot be undone.`)) return;
    try {
      await api('DELETE', `/v1/maps/${enc(S.map)}/places/${enc(id)}`);
      $('place-detail').hidden = true;
    } catch (e) {
      fail(`Deleting place ${id}`, e);
    }
  }

  async function showPlace(id) {
    try {
      S.detail = await api('GET', `/v1/maps/${enc(S.map)}/places/${enc(id)}`);
      Panels.showPlace(S.detail, (S.info.schema || {}).channels || []);
    } catch (e) {
      fail(`Reading place ${id}`, e);
    }
  }

  // ---- query ----

  async function runQuery() {
    let vector;
    try {
      vector = Panels.parseVector($('query-vector').value);
    } catch (e) {
      Panels.say(`Query: ${e.message}`);
      return;
    }
    const body = { global_descriptor: vector, k: Number($('query-k').value) || 10, channel: $('query-channel').value };
    $('query-info').textContent = 'searching…';
    try {
      const r = await api('POST', `/v1/maps/${enc(S.map)}/query`, body);
      const hits = r.hits || [];
      Panels.renderHits(hits);
      Plot.setHits(hits.map((h) => String(h.place_id)));
      const ms = r.timing && r.timing.total_ms ? ` in ${r.timing.total_ms.toFixed(1)} ms` : '';
      $('query-info').textContent = `${hits.length} hit${hits.length === 1 ? '' : 's'}${ms}`;
    } catch (e) {
      $('query-info').textContent = '';
      fail('Query', e);
    }
  }

  // ---- wiring ----

  function wire() {
    $('message-close').onclick = Panels.unsay;
    $('token-form').onsubmit = (e) => {
      e.preventDefault();
      Net.setToken($('token-input').value.trim());
      $('token-input').value = '';
      Panels.unsay();
      start(S.map || S.wanted);
    };
    $('token-forget').onclick = () => { Net.setToken(''); refreshMaps(); };
    $('maps').onclick = (e) => { const li = e.target.closest('li'); if (li) selectMap(li.dataset.map); };
    $('counts').onclick = (e) => {
      const b = e.target.closest('button[data-del-robot]');
      if (b) deleteWhere(b.dataset.delRobot, b.dataset.delSession);
    };
    $('robots').onclick = (e) => { const b = e.target.closest('button[data-revoke]'); if (b) revoke(b.dataset.revoke); };
    $('register-form').onsubmit = (e) => { e.preventDefault(); register($('register-robot').value.trim()); };
    $('new-token-done').onclick = Panels.hideToken;
    $('new-token-copy').onclick = () => navigator.clipboard && navigator.clipboard.writeText($('new-token-value').textContent);
    $('query-form').onsubmit = (e) => { e.preventDefault(); runQuery(); };
    $('hits').onclick = (e) => { const tr = e.target.closest('tr[data-id]'); if (tr) showPlace(tr.dataset.id); };
    $('show-paths').onchange = (e) => Plot.setShowPaths(e.target.checked);
    $('place-detail').onclick = (e) => {
      const b = e.target.closest('button');
      if (!b) return;
      if (b.dataset.closeDetail) $('place-detail').hidden = true;
      if (b.dataset.deletePlace) deletePlace(b.dataset.deletePlace);
      if (b.dataset.queryWith) {
        const v = ((S.detail.global_descriptors || {})[b.dataset.queryWith] || {}).values || [];
        $('query-vector').value = v.map((x) => +x.toPrecision(6)).join(', ');
        $('query-channel').value = b.dataset.queryWith;
        runQuery();
      }
    };
    Plot.init($('plot'), $('plot-tip'), showPlace);
    ClosurePlot.init($('closure-plot'), $('closure-tip'));
    $('closures-refresh').onclick = () => refreshClosures(true);
    $('show-revoked').onchange = drawClosures;
  }

  /// Lists the maps and opens `wanted` (or the first); false when the server refused.
  async function start(wanted) {
    if (!await refreshMaps()) return false;
    const pick = S.maps.find((m) => m.name === wanted) || S.maps[0];
    if (wanted && !S.maps.some((m) => m.name === wanted)) Panels.say(`There is no map "${wanted}".`);
    if (pick) selectMap(pick.name);
    return true;
  }

  function boot() {
    const params = new URLSearchParams(location.hash.slice(1));
    if (params.has('token')) Net.setToken(params.get('token'));
    S.wanted = params.get('map');
    // The token leaves the address bar (and the history) at once.
    history.replaceState(null, '', S.wanted ? '#map=' + enc(S.wanted) : location.pathname);
    wire();
    start(S.wanted);
    // Other maps' counts change too; the chosen map's come live.
    setInterval(() => { if (S.maps.length && document.visibilityState !== 'hidden') refreshMaps(); }, 15000);
    setInterval(() => { if (S.map && document.visibilityState !== 'hidden') refreshClosures(); }, CLOSURE_POLL);
    setInterval(() => { if (S.map && document.visibilityState !== 'hidden') refreshLink(); }, CLOSURE_POLL);
  }

  boot();
})();
