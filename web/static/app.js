'use strict';
// psfcam viewer (docs/viewer.md). Sessions come from the read-only REST view (/api/sessions/...);
// the live view and the controls use psfcamd's JSON-RPC methods and events over the WebSocket /ws,
// the same ones the Unix socket carries. Plain JS, no build step, nothing loaded from elsewhere.

const $ = (id) => document.getElementById(id);

// Everything the page knows; window.psfcam.state is read back by the browser test.
const state = {
  info: null,
  session: null,
  meta: null,
  mode: null,
  frameCount: 0,
  framesLoaded: 0,
  current: 0,
  target: null,
  animating: false,
  view: 'frames',
  maps: {},
  images: {},
  connected: false,
  authorised: false,
  daemonState: null,
  lastJob: null,
  lastDone: null,
  live: null,
  warnings: 0,
  lastPath: null,
  runs: [],
  charts: [],
};
window.psfcam = {state};

const frames = [];       // ImageBitmap per frame index (the session being viewed)
let framesReady = null;  // resolves once every frame is fetched
let animation = 0;       // id of the running refocus transition (a new click supersedes it)

// ---------------------------------------------------------------- messages

function say(text, error = false) {
  const m = $('message');
  m.textContent = text;
  m.className = error ? 'error' : '';
}

// Runs an async UI handler; a failure is shown on the page (never left as an unhandled rejection).
function guard(fn) {
  return (...args) =>
             Promise.resolve().then(() => fn(...args)).catch((e) => say(e.message || String(e), true));
}

// ---------------------------------------------------------------- REST

async function getJson(url) {
  const r = await fetch(url);
  const j = await r.json();
  if (!r.ok) throw new Error(j.error ? j.error.message : `${url}: ${r.status}`);
  return j;
}

async function getBitmap(url) {
  const r = await fetch(url);
  if (!r.ok) throw new Error(`${url}: ${r.status}`);
  return createImageBitmap(await r.blob());
}

const api = (session, rest = '') => `/api/sessions/${encodeURIComponent(session)}${rest}`;

// A float map: uint32 width, uint32 height, float32 values (little-endian), NaN = unknown.
async function getMap(session, name) {
  const r = await fetch(api(session, `/maps/${name}.f32`));
  if (!r.ok) throw new Error(`${name} map: ${r.status}`);
  const buf = await r.arrayBuffer();
  const dv = new DataView(buf);
  const w = dv.getUint32(0, true), h = dv.getUint32(4, true);
  const data = new Float32Array(buf, 8, w * h);
  const [lo, hi] = robustRange(data);
  return {name, w, h, data, lo, hi};
}

// 1st and 99th percentile of the finite values (from a sample), so a few outliers do not wash out the map.
function robustRange(data) {
  const sample = [];
  const step = Math.max(1, Math.floor(data.length / 20000));
  for (let i = 0; i < data.length; i += step)
    if (Number.isFinite(data[i])) sample.push(data[i]);
  if (!sample.length) return [0, 1];
  sample.sort((a, b) => a - b);
  const lo = sample[Math.floor(0.01 * (sample.length - 1))],
        hi = sample[Math.floor(0.99 * (sample.length - 1))];
  return hi > lo ? [lo, hi] : [lo, lo + 1];
}

// ---------------------------------------------------------------- colour maps

const VIRIDIS = [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]];

function viridis(t) {
  const x = Math.min(1, Math.max(0, t)) * (VIRIDIS.length - 1);
  const i = Math.min(VIRIDIS.length - 2, Math.floor(x)), f = x - i;
  return VIRIDIS[i].map((c, k) => Math.round(c + f * (VIRIDIS[i + 1][k] - c)));
}

const UNITS = {
  index: 'frame',
  depth: 'm',
  confidence: '',
  blur: 'px',
  diffusion: 'px'
};
// A diffusion session's depth is in mm behind the diffuser (docs/session-format.md).
const unitOf = (name) =>
    (name === 'depth' && state.mode === 'diffusion_pair' ? 'mm behind the diffuser' : UNITS[name]);

function mapRange(map) {
  if (map.name === 'index') return [0, Math.max(1, state.frameCount - 1)];
  if (map.name === 'confidence') return [0, 1];
  return [map.lo, map.hi];
}

function drawMap(canvas, map) {
  canvas.width = map.w;
  canvas.height = map.h;
  const ctx = canvas.getContext('2d');
  const img = ctx.createImageData(map.w, map.h);
  const [lo, hi] = mapRange(map);
  const lut = Array.from({length: 256}, (_, i) => viridis(i / 255));
  for (let i = 0; i < map.data.length; i++) {
    const v = map.data[i];
    const c = Number.isFinite(v) ? lut[Math.round(255 * Math.min(1, Math.max(0, (v - lo) / (hi - lo))))] :
                                   [0, 0, 0];
    img.data[4 * i] = c[0];
    img.data[4 * i + 1] = c[1];
    img.data[4 * i + 2] = c[2];
    img.data[4 * i + 3] = 255;
  }
  ctx.putImageData(img, 0, 0);
  drawColorbar(map, lo, hi);
}

function drawColorbar(map, lo, hi) {
  const bar = $('bar'), ctx = bar.getContext('2d');
  for (let y = 0; y < bar.height; y++) {
    const [r, g, b] = viridis(1 - y / (bar.height - 1));
    ctx.fillStyle = `rgb(${r},${g},${b})`;
    ctx.fillRect(0, y, bar.width, 1);
  }
  const digits = map.name === 'index' ? 0 : 3;
  $('bar-hi').textContent = hi.toFixed(digits);
  $('bar-lo').textContent = lo.toFixed(digits);
  $('bar-unit').textContent = `${map.name}${unitOf(map.name) ? ' (' + unitOf(map.name) + ')' : ''}`;
  $('colorbar').hidden = false;
}

// ---------------------------------------------------------------- session browser

async function loadSessions() {
  const list = await getJson('/api/sessions');
  const ul = $('sessions');
  ul.replaceChildren();
  for (const s of list) {
    const li = document.createElement('li');
    li.dataset.session = s.session;
    li.className = s.session === state.session ? 'active' : '';
    li.innerHTML = `<div></div><div class="sub"></div>`;
    li.firstChild.textContent = s.session;
    li.lastChild.textContent =
        `${s.mode} · ${s.status} · ${s.frames} frames${s.has_index ? ' · refocusable' : ''}`;
    li.addEventListener('click', guard(() => openSession(s.session)));
    ul.appendChild(li);
  }
  return list;
}

// ---------------------------------------------------------------- the rig's runs (a chart)

const MODE_COLOURS = {sweep: '#5fb3ff', coded_pair: '#ffb35f', diffusion_pair: '#6bd68a', coded_single: '#c58cff'};

// One point per processed session: pipeline time and the mean calibrated confidence, read from its
// report (the calibrate_confidence stage), with the regime the report declares.
function runOf(s, report) {
  if (!report || !Array.isArray(report.stages)) return null;
  const stage = report.stages.find((st) => st.name === 'calibrate_confidence');
  const mean = stage && stage.model ? stage.model.mean_confidence : undefined;
  if (typeof mean !== 'number' || typeof report.total_ms !== 'number') return null;
  const regime = report.regime || {};
  return {session: s.session, mode: s.mode, seconds: report.total_ms / 1000, expected: mean,
          state: regime.state || 'in_range', reasons: regime.reasons || []};
}

// A session's report is read once per status: only sessions not seen in their current status (and
// `fresh`, one a job has just finished) are fetched again when the list changes.
const runCache = new Map();  // session → {status, run (null: no report)}

async function loadRuns(list, fresh = null) {
  if (fresh) runCache.delete(fresh);
  const runs = [];
  for (const s of list.slice(0, 200)) {
    const seen = runCache.get(s.session);
    if (!seen || seen.status !== s.status) {
      const d = await getJson(api(s.session));
      runCache.set(s.session, {status: s.status, run: runOf(s, d.report)});
    }
    const r = runCache.get(s.session).run;
    if (r) runs.push(r);
  }
  state.runs = runs;
  drawRuns();
}

function drawRuns() {
  const runs = state.runs;
  $('runs').hidden = runs.length === 0;
  if (!runs.length) return;
  const c = $('runs-chart'), g = c.getContext('2d');
  const W = c.width, H = c.height, L = 56, R = 12, T = 10, B = 36;
  g.fillStyle = '#111';
  g.fillRect(0, 0, W, H);
  const ts = runs.map((r) => Math.max(r.seconds, 1e-3));
  const lo = Math.log10(Math.min(...ts)) - 0.2, hi = Math.log10(Math.max(...ts)) + 0.2;
  const x = (t) => L + (W - L - R) * (Math.log10(Math.max(t, 1e-3)) - lo) / Math.max(hi - lo, 1e-6);
  const y = (v) => T + (H - T - B) * (1 - v);
  g.strokeStyle = '#444';
  g.fillStyle = '#9aa0a8';
  g.font = '11px system-ui, sans-serif';
  for (const v of [0, 0.25, 0.5, 0.75, 1]) {
    g.beginPath();
    g.moveTo(L, y(v));
    g.lineTo(W - R, y(v));
    g.stroke();
    g.fillText(v.toFixed(2), 8, y(v) + 4);
  }
  for (let e = Math.ceil(lo); e <= Math.floor(hi); e++) g.fillText(`${Math.pow(10, e)} s`, x(Math.pow(10, e)) - 12, H - 20);
  g.fillText('pipeline time (log)', W / 2 - 40, H - 6);
  g.save();
  g.translate(14, H / 2 + 60);
  g.rotate(-Math.PI / 2);
  g.fillText('expected share right', 0, 0);
  g.restore();
  for (const r of runs) {
    const colour = MODE_COLOURS[r.mode] || '#e6e6e6';
    g.beginPath();
    g.arc(x(r.seconds), y(r.expected), 5, 0, 2 * Math.PI);
    if (r.state === 'out_of_range') {
      g.strokeStyle = colour;
      g.lineWidth = 2;
      g.stroke();
      g.lineWidth = 1;
    } else {
      g.fillStyle = colour;
      g.fill();
    }
    r.px = [x(r.seconds), y(r.expected)];
  }
  const table = $('runs-table');
  table.innerHTML = '<tr><th>session</th><th>mode</th><th>s</th><th>expected right</th><th>regime</th></tr>';
  for (const r of runs) {
    const tr = table.insertRow();
    for (const v of [r.session, r.mode, r.seconds.toFixed(2), r.expected.toFixed(3),
                     r.state === 'out_of_range' ? `out of range: ${r.reasons.join('; ')}` : 'in range'])
      tr.insertCell().textContent = v;
  }
}

function wireRuns() {
  $('runs-chart').addEventListener('click', guard(async (ev) => {
    const c = $('runs-chart'), b = c.getBoundingClientRect();
    const px = (ev.clientX - b.left) * c.width / b.width, py = (ev.clientY - b.top) * c.height / b.height;
    let best = null, dist = 100;
    for (const r of state.runs) {
      const d = Math.hypot(r.px[0] - px, r.px[1] - py);
      if (d < dist) [best, dist] = [r, d];
    }
    if (best) await openSession(best.session);
  }));
}

// ---------------------------------------------------------------- the reference charts (docs/results)

// The charts shipped with psfcam (/api/charts: groups and, per chart, its group, mode, title and
// caption), grouped; the first group (speed against accuracy) open. Text goes in as text only.
async function loadCharts() {
  const index = await getJson('/api/charts');
  state.charts = index.charts;
  const box = $('chart-groups');
  box.textContent = '';
  let first = true;
  for (const g of index.groups) {
    const charts = index.charts.filter((c) => c.group === g.group);
    if (!charts.length) continue;
    const details = document.createElement('details');
    details.open = first;
    details.dataset.group = g.group;
    first = false;
    const summary = document.createElement('summary');
    summary.textContent = `${g.title || g.group} (${charts.length})`;
    details.appendChild(summary);
    const row = document.createElement('div');
    row.className = 'charts-row';
    for (const c of charts) {
      const fig = document.createElement('figure');
      fig.dataset.mode = c.mode;
      fig.dataset.chart = c.name;
      const img = document.createElement('img');
      img.src = c.url;
      img.alt = c.title;
      const cap = document.createElement('figcaption');
      const title = document.createElement('strong');
      title.textContent = c.title;
      cap.append(title, c.caption);
      fig.append(img, cap);
      row.appendChild(fig);
    }
    details.appendChild(row);
    box.appendChild(details);
  }
  $('charts').hidden = state.charts.length === 0;
  markCharts();
}

// Outlines the reference charts of the open session's mode.
function markCharts() {
  for (const fig of document.querySelectorAll('#chart-groups figure'))
    fig.classList.toggle('match', Boolean(state.mode) && fig.dataset.mode === state.mode);
}

// ---------------------------------------------------------------- viewing a session

function viewsFor(mode, maps, files) {
  const has = (f) => files.includes(f);
  const views = [];
  if (mode === 'sweep') {
    views.push({id: 'frames', label: 'Frames (click to refocus)'});
    if (has('allfocus.tif')) views.push({id: 'allfocus', label: 'All-in-focus'});
  } else {
    if (has('deblurred.tif'))
      views.push({id: 'deblurred', label: 'Deblurred'});
    else if (has('allfocus.tif'))
      views.push({id: 'allfocus', label: 'Deblurred (all-in-focus)'});
    views.push({id: 'frames', label: 'Frames'});
  }
  for (const m of maps) views.push({id: m, label: m[0].toUpperCase() + m.slice(1)});
  return views;
}

async function openSession(id) {
  const d = await getJson(api(id));
  const n = d.meta.status === 'capturing' ? 0 : (d.meta.frames || []).length;
  Object.assign(state, {
    session: id,
    meta: d.meta,
    mode: d.meta.mode,
    frameCount: n,
    framesLoaded: 0,
    maps: {},
    images: {},
    current: Math.floor(n / 2),
    target: null,
    animating: false
  });
  animation++;
  location.hash = `session=${encodeURIComponent(id)}`;
  for (const li of $('sessions').children) li.className = li.dataset.session === id ? 'active' : '';
  $('viewer').hidden = false;
  $('title').textContent = `${id} (${d.meta.mode}, ${d.meta.status})`;
  markCharts();
  const files = d.files.map((f) => f.name);
  const views = viewsFor(d.meta.mode, d.maps, files);
  buildViewButtons(views);
  showPreviews(id, files);
  $('slider').max = Math.max(0, n - 1);
  $('slider').value = state.current;
  const mapsLoaded = Promise.all(d.maps.map(async (m) => {
    state.maps[m] = await getMap(id, m);
  }));
  const imagesLoaded =
      Promise.all(['allfocus', 'deblurred'].filter((i) => files.includes(`${i}.tif`)).map(async (i) => {
        state.images[i] = await getBitmap(api(id, `/images/${i}.png`));
      }));
  framesReady = prefetchFrames(id, n);
  await Promise.all([framesReady, mapsLoaded, imagesLoaded]);
  if (state.session !== id) return;
  await setView(views[0].id);
  say(`${id}: ${n} frames${d.maps.length ? ', maps: ' + d.maps.join(', ') : ''}`);
}

// Every frame is fetched once when a session opens, so a refocus transition needs no server round trip per
// frame.
async function prefetchFrames(id, n) {
  frames.length = 0;
  const width = state.meta.rig && state.meta.rig.optics ? state.meta.rig.optics.width : 1280;
  const scale = width > 1600 ? 2 : 1;
  await Promise.all(Array.from({length: n}, async (_, i) => {
    const bm = await getBitmap(api(id, `/frames/${i}.png?scale=${scale}`));
    if (state.session !== id) return;
    frames[i] = bm;
    state.framesLoaded++;
  }));
}

function buildViewButtons(views) {
  const g = $('views');
  g.replaceChildren();
  for (const v of views) {
    const b = document.createElement('button');
    b.textContent = v.label;
    b.dataset.view = v.id;
    b.addEventListener('click', guard(() => setView(v.id)));
    g.appendChild(b);
  }
}

function showPreviews(id, files) {
  const p = $('previews');
  p.replaceChildren();
  for (const f of files.filter((f) => f.endsWith('.png'))) {
    const img = document.createElement('img');
    img.src = api(id, `/files/${f}`);
    img.alt = img.title = f;
    p.appendChild(img);
  }
}

async function setView(view) {
  state.view = view;
  for (const b of $('views').children) b.className = b.dataset.view === view ? 'on' : '';
  const map = state.maps[view];
  const sideBySide = Boolean(map) && state.mode !== 'sweep';
  $('side-pane').hidden = !sideBySide;
  document.querySelector('.stage').classList.toggle('pair', sideBySide);
  $('colorbar').hidden = !map;
  if (sideBySide) {
    const image = state.images.deblurred || state.images.allfocus;
    drawImage($('view'), image || frames[0]);
    $('view-caption').textContent = image ? 'deblurred' : 'frame 0';
    drawMap($('side'), map);
    $('side-caption').textContent = `${view} map`;
  } else if (map) {
    drawMap($('view'), map);
    $('view-caption').textContent = `${view} map`;
  } else if (view === 'allfocus' || view === 'deblurred') {
    drawImage($('view'), state.images[view]);
    $('view-caption').textContent = view === 'allfocus' ? 'all-in-focus image' : 'deblurred image';
  } else {
    drawFrame(state.current);
  }
}

function fullSize() {
  const m = state.maps.index || state.maps.depth || Object.values(state.maps)[0];
  if (m) return [m.w, m.h];
  const o = state.meta && state.meta.rig && state.meta.rig.optics;
  return o ? [o.width, o.height] : [frames[0].width, frames[0].height];
}

function drawImage(canvas, bitmap) {
  if (!bitmap) return;
  const [w, h] = fullSize();
  if (canvas.width !== w || canvas.height !== h) {
    canvas.width = w;
    canvas.height = h;
  }
  canvas.getContext('2d').drawImage(bitmap, 0, 0, w, h);
}

function frameLabel(i) {
  const f = state.meta && state.meta.frames && state.meta.frames[i];
  const z = f && f.focus_distance_m;
  return `${i} / ${Math.max(0, state.frameCount - 1)}${
      z ? ` · in focus at ${z.toFixed(3)} m` :
          f && f.focus_at_infinity ? ' · at infinity' :
                                     ''}`;
}

// Draws frame `a`, blended towards frame `b` by `t` (0..1).
function drawFrame(a, b = a, t = 0) {
  const canvas = $('view');
  if (!frames[a]) return;
  drawImage(canvas, frames[a]);
  if (b !== a && frames[b] && t > 0) {
    const ctx = canvas.getContext('2d');
    ctx.globalAlpha = t;
    ctx.drawImage(frames[b], 0, 0, canvas.width, canvas.height);
    ctx.globalAlpha = 1;
  }
  $('view-caption').textContent = `frame ${frameLabel(a)}`;
  $('frame-label').textContent = frameLabel(a);
  $('slider').value = a;
}

// ---------------------------------------------------------------- refocus (thesis §6.5.3)

const STEP_MS = 120;  // per frame of the transition

// The view moves through every frame between the current one and the clicked pixel's in-focus
// frame, cross-fading from one to the next.
function transition(path) {
  const id = ++animation;
  state.animating = true;
  state.lastPath = path;
  return new Promise((resolve) => {
    const t0 = performance.now();
    const tick = (now) => {
      if (id !== animation) return resolve(false);
      const t = (now - t0) / STEP_MS;
      const i = Math.min(Math.floor(t), path.length - 1);
      if (i >= path.length - 1) {
        state.current = path[path.length - 1];
        drawFrame(state.current);
        state.animating = false;
        return resolve(true);
      }
      state.current = path[i];
      drawFrame(path[i], path[i + 1], t - i);
      requestAnimationFrame(tick);
    };
    requestAnimationFrame(tick);
  });
}

function pixelAt(ev, canvas) {
  const r = canvas.getBoundingClientRect();
  const x = Math.floor(((ev.clientX - r.left) * canvas.width) / r.width);
  const y = Math.floor(((ev.clientY - r.top) * canvas.height) / r.height);
  return [Math.min(canvas.width - 1, Math.max(0, x)), Math.min(canvas.height - 1, Math.max(0, y))];
}

async function refocusAt(x, y) {
  if (!state.maps.index) return say('this session has no index map: nothing to refocus', true);
  await framesReady;
  const plan = await getJson(api(state.session, `/refocus?x=${x}&y=${y}&current=${state.current}`));
  state.target = plan.target;
  if (state.view !== 'frames') await setView('frames');
  say(`refocus at (${x}, ${y}): frame ${state.current} → ${plan.target}`);
  await transition(plan.frames);
}

function readout(x, y) {
  const parts = [`x ${x}`, `y ${y}`];
  const at = (name) => {
    const m = state.maps[name];
    if (!m || x >= m.w || y >= m.h) return null;
    return m.data[y * m.w + x];
  };
  const fmt = (v, d) => (Number.isFinite(v) ? v.toFixed(d) : v === Infinity ? '∞' : 'unknown');
  const depth = at('depth'), index = at('index'), conf = at('confidence'), blur = at('blur'),
        diff = at('diffusion');
  if (depth !== null) parts.push(`depth ${fmt(depth, 3)} ${unitOf('depth')}`);
  if (index !== null) parts.push(`index ${fmt(index, 2)}`);
  if (conf !== null) parts.push(`confidence ${fmt(conf, 2)}`);
  if (blur !== null) parts.push(`blur ${fmt(blur, 2)} px`);
  if (diff !== null) parts.push(`diffusion ${fmt(diff, 2)} px`);
  $('readout').textContent = parts.join(' · ');
}

function wireCanvases() {
  for (const c of [$('view'), $('side')]) {
    c.addEventListener('mousemove', (ev) => {
      if (state.session) readout(...pixelAt(ev, c));
    });
    c.addEventListener(
        'click', guard((ev) => (state.mode === 'sweep' ? refocusAt(...pixelAt(ev, c)) : null)));
  }
  $('slider').addEventListener('input', () => {
    animation++;
    state.animating = false;
    state.current = Number($('slider').value);
    if (state.view !== 'frames')
      guard(setView)('frames');
    else
      drawFrame(state.current);
  });
}

// ---------------------------------------------------------------- JSON-RPC over the WebSocket

let ws = null, nextId = 1;
const pending = new Map();

function rpc(method, params = {}) {
  if (!ws || ws.readyState !== WebSocket.OPEN) return Promise.reject(new Error('not connected to psfcamd'));
  const id = nextId++;
  ws.send(JSON.stringify({jsonrpc: '2.0', id, method, params}));
  return new Promise((resolve, reject) => pending.set(id, {resolve, reject, method}));
}

function onMessage(ev) {
  const msg = JSON.parse(ev.data);
  if (msg.id !== undefined && msg.id !== null && pending.has(msg.id)) {
    const p = pending.get(msg.id);
    pending.delete(msg.id);
    if (msg.error)
      p.reject(new Error(`${p.method}: ${msg.error.message}`));
    else
      p.resolve(msg.result);
  } else if (msg.error) {
    say(msg.error.message, true);
  } else if (msg.method) {
    onEvent(msg.method, msg.params || {});
  }
}

function connect() {
  ws = new WebSocket(`ws://${location.host}/ws`);
  ws.onmessage = onMessage;
  ws.onopen = guard(async () => {
    state.connected = true;
    badge('server', 'psfcamd connected', 'ok');
    await rpc('events.subscribe', {});
    if (!state.info.token_required)
      await hello();
    else if (sessionStorage.getItem('psfcam-token'))
      await hello(sessionStorage.getItem('psfcam-token'));
    $('unlock').hidden = state.authorised;
    await refreshStatus();
  });
  ws.onclose = () => {
    state.connected = state.authorised = false;
    $('controls').hidden = true;
    badge('server', 'psfcamd disconnected', 'bad');
    for (const p of pending.values()) p.reject(new Error('the connection closed'));
    pending.clear();
    setTimeout(connect, 3000);
  };
}

async function hello(token) {
  const params = {client: 'psfcam viewer'};
  if (token) params.token = token;
  const h = await rpc('system.hello', params);
  state.authorised = true;
  if (token) sessionStorage.setItem('psfcam-token', token);
  const sel = $('mode');
  sel.replaceChildren();
  for (const m of h.capabilities.modes) sel.add(new Option(m, m, m === 'sweep', m === 'sweep'));
  $('controls').hidden = false;
  $('unlock').hidden = true;
}

function badge(id, text, cls) {
  const b = $(id);
  b.hidden = false;
  b.textContent = text;
  b.className = `badge ${cls || ''}`;
}

// ---------------------------------------------------------------- live view

function onEvent(method, p) {
  if (method === 'event.state') {
    state.daemonState = p.state;
    badge('state', p.state, p.state === 'fault' ? 'bad' : p.state === 'idle' ? '' : 'ok');
    if (p.state === 'capturing') $('live').hidden = false;
  } else if (method === 'event.frame') {
    guard(liveFrame)(p);
  } else if (method === 'event.progress') {
    if (state.live && p.job === state.live.job) {
      $('progress').value = p.fraction || 0;
      $('stage').textContent = `${p.stage || ''} ${Math.round(100 * (p.fraction || 0))} %`;
    }
  } else if (method === 'event.warning') {
    state.warnings++;
    say(`warning (${p.code}): ${p.message}`);
  } else if (method === 'event.done') {
    guard(jobDone)(p);
  }
}

// Shows a capture's live pane; called again for the same session (the reply to capture.start
// may come after its first frames) it only records the job.
async function startLive(session, job) {
  if (state.live && state.live.session === session) {
    if (job) state.live.job = job;
    return;
  }
  const live = {session, job, frames: 0, slots: 0, filled: new Set()};
  state.live = live;
  $('live').hidden = false;
  $('live-session').textContent = session;
  $('progress').value = 0;
  $('slots').replaceChildren();
  guard(pollCounters)();
  const d = await getJson(api(session));
  if (state.live !== live) return;
  live.slots = (d.meta.plan && d.meta.plan.frame_count) || 0;
  $('slots').replaceChildren(...Array.from({length: live.slots}, (_, i) => {
    const s = document.createElement('span');
    s.title = `slot ${i}`;
    if (live.filled.has(i)) s.className = 'filled';
    return s;
  }));
}

// A frame was exposed and saved: show it downscaled and fill its slot of the plan.
async function liveFrame(p) {
  if (!state.live || state.live.session !== p.session)
    startLive(p.session, p.job).catch((e) => say(e.message, true));
  state.live.frames++;
  state.live.filled.add(p.index);
  const slot = $('slots').children[p.index];
  if (slot) slot.className = 'filled';
  const bm = await getBitmap(api(p.session, `/frames/${p.index}.png?scale=4`));
  const c = $('live-frame');
  c.width = bm.width;
  c.height = bm.height;
  c.getContext('2d').drawImage(bm, 0, 0);
}

async function pollCounters() {
  const st = await refreshStatus();
  if (st && ['capturing', 'processing', 'armed', 'waiting_for_user'].includes(st.state))
    setTimeout(guard(pollCounters), 1000);
}

function showCounters(c) {
  const rows = [
    ['acquired', c.acquired], ['expected', c.expected], ['dropped', c.dropped], ['late', c.late],
    ['missing', c.missing], ['duplicate', c.duplicate], ['saved', c.saved]
  ];
  $('counters').innerHTML = '';
  for (const [k, v] of rows) {
    const tr = $('counters').insertRow();
    tr.insertCell().textContent = k;
    const td = tr.insertCell();
    td.textContent = v;
    if (['dropped', 'late', 'missing'].includes(k) && v > 0) td.className = 'bad';
  }
}

async function jobDone(p) {
  state.lastDone = p;
  if (state.live && p.job === state.live.job) {
    $('progress').value = 1;
    $('stage').textContent = p.state;
  }
  await refreshStatus();
  const list = await loadSessions();
  if (p.kind === 'capture' && p.state === 'done' && p.session) await openSession(p.session);
  await loadRuns(list, p.session || null);
}

// ---------------------------------------------------------------- controls (authorised clients only)

async function refreshStatus() {
  if (!state.connected) return null;
  const st = await rpc('system.status');
  state.daemonState = st.state;
  badge('state', st.state, st.state === 'fault' ? 'bad' : st.state === 'idle' ? '' : 'ok');
  showCounters(st.counters);
  if (state.authorised) $('status').textContent = JSON.stringify(st, null, 1);
  return st;
}

function captureParams() {
  try {
    return JSON.parse($('params').value || '{}');
  } catch (e) {
    throw new Error(`params: not JSON (${e.message})`);
  }
}

function wireControls() {
  $('plan').addEventListener('click', guard(async () => {
                               const plan = await rpc(
                                   'capture.plan', {mode: $('mode').value, params: captureParams()});
                               $('status').textContent = JSON.stringify(
                                   {
                                     feasible: plan.feasible,
                                     frame_count: plan.frame_count,
                                     estimated_time_s: plan.estimated_time_s,
                                     violations: plan.violations
                                   },
                                   null, 1);
                             }));
  $('start').addEventListener('click', guard(async () => {
                                const r = await rpc(
                                    'capture.start', {mode: $('mode').value, params: captureParams()});
                                state.lastJob = r.job;
                                say(`capture started: job ${r.job}, session ${r.session}`);
                                if (r.session) await startLive(r.session, r.job);
                              }));
  $('abort').addEventListener('click', guard(async () => say(JSON.stringify(await rpc('capture.abort')))));
  $('cancel').addEventListener('click', guard(async () => {
                                 if (!state.lastJob) return say('no job started from this page', true);
                                 say(JSON.stringify(await rpc('job.cancel', {job: state.lastJob})));
                               }));
  $('continue')
      .addEventListener('click', guard(async () => say(JSON.stringify(await rpc('capture.continue')))));
  $('status-btn')
      .addEventListener('click', guard(async () => {
                          await refreshStatus();
                          const devs = await rpc('device.list');
                          $('devices').innerHTML =
                              '<tr><th>device</th><th>kind</th><th>backend</th><th>connected</th></tr>';
                          for (const d of devs) {
                            const tr = $('devices').insertRow();
                            for (const v of [d.name, d.kind, d.backend, d.connected ? 'yes' : 'no'])
                              tr.insertCell().textContent = v;
                          }
                        }));
  $('unlock').addEventListener('submit', guard(async (ev) => {
                                 ev.preventDefault();
                                 await hello($('token').value);
                                 $('token').value = '';
                                 say('unlocked: the controls are available');
                               }));
  $('refresh').addEventListener('click', guard(loadSessions));
}

// ---------------------------------------------------------------- start

async function main() {
  wireCanvases();
  wireControls();
  wireRuns();
  state.info = await getJson('/api/info');
  badge('server', state.info.websocket ? 'psfcamd' : 'session folder', '');
  const list = await loadSessions();
  guard(loadCharts)();
  if (state.info.websocket) connect();
  const m = /session=([^&]+)/.exec(location.hash);
  const first = m ? decodeURIComponent(m[1]) : (list.find((s) => s.has_index) || list[0] || {}).session;
  if (first)
    await openSession(first);
  else
    say('no sessions yet');
  await loadRuns(list);
}

document.addEventListener('DOMContentLoaded', guard(main));
