// Talking to the server: the REST API with the admin token, and a map's live changes
// (GET /v1/maps/{map}/events, server-sent events read through fetch so that the
// Authorization header goes along, which EventSource cannot do).
'use strict';

const Net = (() => {
  const TOKEN_KEY = 'placedb.admin_token';

  /// An error from the API in words: the server's JSON error message where it sent one.
  class ApiError extends Error {
    constructor(code, message, status) {
      super(message);
      this.code = code;
      this.status = status;
    }
  }

  function token() {
    try { return sessionStorage.getItem(TOKEN_KEY) || ''; } catch (_) { return ''; }
  }

  function setToken(t) {
    try {
      if (t) sessionStorage.setItem(TOKEN_KEY, t); else sessionStorage.removeItem(TOKEN_KEY);
    } catch (_) { /* storage disabled: the token lasts until reload */ }
    memoryToken = t || '';
  }
  let memoryToken = '';

  function headers(extra) {
    const h = Object.assign({}, extra || {});
    const t = token() || memoryToken;
    if (t) h.Authorization = 'Bearer ' + t;
    return h;
  }

  async function errorFrom(res) {
    const text = await res.text().catch(() => '');
    let body = null;
    try { body = JSON.parse(text); } catch (_) { /* not JSON */ }
    const e = body && body.error;
    if (e && e.message) return new ApiError(e.code || 'HTTP_' + res.status, e.message, res.status);
    const what = text.trim().slice(0, 200) || res.statusText || 'no details';
    return new ApiError('HTTP_' + res.status, `HTTP ${res.status}: ${what}`, res.status);
  }

  /// One REST call; resolves with the parsed JSON body, rejects with an ApiError.
  async function api(method, path, body) {
    const init = { method, headers: headers(body === undefined ? {} : { 'Content-Type': 'application/json' }), cache: 'no-store' };
    if (body !== undefined) init.body = JSON.stringify(body);
    let res;
    try {
      res = await fetch(path, init);
    } catch (e) {
      throw new ApiError('UNREACHABLE', `cannot reach the server (${e.message})`, 0);
    }
    if (!res.ok) throw await errorFrom(res);
    const text = await res.text();
    return text ? JSON.parse(text) : {};
  }

  const enc = encodeURIComponent;
  const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

  /// Reads an SSE body, calling `on(type, data)` per event; resolves when it ends.
  async function readSse(body, on) {
    const reader = body.getReader();
    const dec = new TextDecoder();
    let buf = '';
    for (;;) {
      const { value, done } = await reader.read();
      if (done) return;
      buf += dec.decode(value, { stream: true }).replace(/\r\n?/g, '\n');
      let cut;
      while ((cut = buf.indexOf('\n\n')) >= 0) {
        const block = buf.slice(0, cut);
        buf = buf.slice(cut + 2);
        let type = 'message';
        const data = [];
        for (const line of block.split('\n')) {
          if (!line || line.startsWith(':')) continue;
          const at = line.indexOf(':');
          const field = at < 0 ? line : line.slice(0, at);
          let v = at < 0 ? '' : line.slice(at + 1);
          if (v.startsWith(' ')) v = v.slice(1);
          if (field === 'event') type = v;
          else if (field === 'data') data.push(v);
        }
        if (data.length) on(type, JSON.parse(data.join('\n')));
      }
    }
  }

  /// Follows a map's changes after `afterSeq`, reconnecting (from the last seq seen) when
  /// the connection drops or the server restarts. `h.change(event)` per change,
  /// `h.status(state, text)` with state live | retrying | stopped, `h.fatal(err)` when
  /// resuming cannot work (map deleted, token refused, seq no longer in the log).
  function follow(map, afterSeq, h) {
    const abort = new AbortController();
    let closed = false;
    let seq = String(afterSeq || 0);
    const stop = (err) => { closed = true; h.status('stopped', err.message); h.fatal(err); };
    (async () => {
      let delay = 500;
      while (!closed) {
        let ended = null;
        try {
          const res = await fetch(`/v1/maps/${enc(map)}/events?after_seq=${seq}`, {
            headers: headers(), signal: abort.signal, cache: 'no-store',
          });
          if (!res.ok) {
            const err = await errorFrom(res);
            if (res.status !== 429 && res.status < 500) return stop(err);
            throw err;
          }
          h.status('live', 'following changes live');
          delay = 500;
          await readSse(res.body, (type, data) => {
            if (type === 'change') {
              seq = data.seq || seq;
              h.change(data);
            } else if (type === 'error') {
              ended = new ApiError(data.code, data.message, 0);
            }
          });
          if (ended && ended.code !== 'UNAVAILABLE') return stop(ended);
          if (!closed) h.status('retrying', ended ? ended.message : 'the event stream ended; reconnecting');
        } catch (e) {
          if (closed) return;
          h.status('retrying', `${e.message}; reconnecting`);
        }
        await sleep(delay);
        delay = Math.min(delay * 2, 15000);
      }
    })();
    return { close() { closed = true; abort.abort(); }, lastSeq: () => seq };
  }

  return { api, follow, token, setToken, ApiError, enc };
})();
