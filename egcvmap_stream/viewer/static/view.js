// egcvmap live map: canvas 2D drawing of the tiles the server replicates.
// State arrives as a snapshot then change events on /events (Server-Sent Events); points
// are already in the view's metric frame (x east, y north, metres), so this file only
// pans, zooms and draws. window.egcvmapView exposes what is drawn, for tests and benches.
(() => {
  'use strict';

  const COLORS = { lane_divider: '#1f5bd8', stop_line: '#17a045', crosswalk: '#d7191c' };
  const FLASH = { added: '#22c55e', modified: '#f08c00', removed: '#e11d48' };
  const CLASSES = ['crosswalk', 'lane_divider', 'stop_line'];  // drawing order, bottom first
  const FLASH_MS = 2500;
  const ALPHA_LEVELS = 6;  // score -> opacity buckets, one path per (class, bucket)

  const canvas = document.getElementById('map');
  const ctx = canvas.getContext('2d');
  const $ = (id) => document.getElementById(id);
  const epochMs = () => performance.timeOrigin + performance.now();

  const S = {
    tiles: new Map(),          // qk -> {meta, elements: Map(id -> element)}
    seq: 0,
    skewMs: 0,                 // server clock minus this page's clock
    connected: false,
    truth: [],
    truthCount: 0,
    showTruth: false,
    showLabels: true,
    flashes: [],               // {tile, el, kind, t0}
    selected: null,            // tile qk whose panel is open
    pinned: null,              // {tile, version, elements: Map}
    hover: null,               // {tile, el}
    firstDrawAt: null,         // epoch ms of the first draw with a tile in it
    snapshots: 0,
    pendingDrawn: [],          // change records waiting for the next draw
    changeLog: [],             // {tile, version, created_at_ns, receivedMs, drawnMs}
  };
  const view = { cx: 0, cy: 0, scale: 4, fitted: false, userMoved: false, w: 0, h: 0, dpr: 1 };

  // ---- elements ------------------------------------------------------------------------------

  function prep(el) {
    let x0 = Infinity, y0 = Infinity, x1 = -Infinity, y1 = -Infinity;
    for (const [x, y] of el.pts) {
      if (x < x0) x0 = x; if (y < y0) y0 = y; if (x > x1) x1 = x; if (y > y1) y1 = y;
    }
    el.bbox = [x0, y0, x1, y1];
    return el;
  }

  let revs = 0;  // content stamp of a tile (cached raster layers are keyed on it)
  function makeTile(meta, elements) {
    const map = new Map();
    for (const el of elements || []) map.set(el.id, prep(el));
    return { meta, elements: map, rev: ++revs };
  }

  function applySnapshot(snap) {
    S.tiles = new Map();
    for (const [qk, t] of Object.entries(snap.tiles)) {
      // a snapshot's tile carries its element list where a change's meta carries the count
      const { elements, ...meta } = t;
      S.tiles.set(qk, makeTile({ ...meta, elements: elements.length }, elements));
    }
    S.seq = snap.seq;
    S.skewMs = snap.now_ns / 1e6 - Date.now();
    S.truthCount = snap.truth;
    S.historyLimit = snap.history;
    S.snapshots += 1;
    S.flashes = [];
    if (S.pinned && !S.tiles.has(S.pinned.tile)) S.pinned = null;
    if (S.showTruth) loadTruth();
    if (!view.userMoved) fit();
    updateCounts();
    if (S.selected) loadHistory(S.selected);
    mapChanged();
    requestDraw();
  }

  function applyChange(ev) {
    if (ev.seq <= S.seq) return;  // already in the snapshot this page holds
    S.seq = ev.seq;
    let tile = S.tiles.get(ev.tile);
    const isNew = !tile;
    if (isNew) { tile = makeTile(ev.meta, []); S.tiles.set(ev.tile, tile); }
    tile.meta = ev.meta;
    tile.rev = ++revs;
    const now = performance.now();
    for (const el of ev.removed) {
      tile.elements.delete(el.id);
      S.flashes.push({ tile: ev.tile, el: prep(el), kind: 'removed', t0: now });
    }
    for (const el of ev.added) {
      tile.elements.set(el.id, prep(el));
      if (!ev.resynced || ev.previous_version > 0) S.flashes.push({ tile: ev.tile, el, kind: 'added', t0: now });
    }
    for (const el of ev.modified) {
      tile.elements.set(el.id, prep(el));
      S.flashes.push({ tile: ev.tile, el, kind: 'modified', t0: now });
    }
    S.pendingDrawn.push({ tile: ev.tile, version: ev.version, created_at_ns: ev.meta.created_at_ns,
      receivedMs: epochMs(), drawnMs: null });
    if (isNew && !view.userMoved) fit();
    updateCounts();
    if (S.selected === ev.tile) addHistoryRow(ev.record, ev.version);
    if (isNew || (S.pinned && S.pinned.tile === ev.tile)) mapChanged(); else dirtyTiles.add(ev.tile);
    requestDraw();
  }

  // ---- event stream ----------------------------------------------------------------------------

  function connect() {
    const es = new EventSource('/events');
    es.addEventListener('open', () => setConn(true));
    es.addEventListener('error', () => setConn(false));
    es.addEventListener('snapshot', (m) => { setConn(true); applySnapshot(JSON.parse(m.data)); });
    es.addEventListener('change', (m) => applyChange(JSON.parse(m.data)));
    es.addEventListener('truth', (m) => {
      const ev = JSON.parse(m.data);
      if (ev.seq > S.seq) S.seq = ev.seq;
      S.truthCount = ev.count;
      if (S.showTruth) loadTruth();
      updateCounts();
    });
  }

  function setConn(on) {
    if (S.connected !== on) requestDraw();
    S.connected = on;
    const el = $('conn');
    el.className = 'conn ' + (on ? 'on' : 'off');
    el.textContent = on ? 'live' : 'reconnecting…';
  }

  async function getJson(url) {
    const r = await fetch(url, { cache: 'no-store' });
    if (!r.ok) throw new Error(url + ': ' + r.status);
    return r.json();
  }

  async function loadTruth() {
    const t = await getJson('/api/truth');
    S.truth = t.elements.map(prep);
    mapChanged();
    requestDraw();
  }

  // ---- view transform ---------------------------------------------------------------------------

  const sx = (x) => (x - view.cx) * view.scale + view.w / 2;
  const sy = (y) => view.h / 2 - (y - view.cy) * view.scale;
  const wx = (px) => (px - view.w / 2) / view.scale + view.cx;
  const wy = (py) => view.cy - (py - view.h / 2) / view.scale;

  function resize() {
    view.dpr = window.devicePixelRatio || 1;
    view.w = canvas.clientWidth; view.h = canvas.clientHeight;
    canvas.width = Math.round(view.w * view.dpr); canvas.height = Math.round(view.h * view.dpr);
    requestDraw();
  }

  function fit() {
    let x0 = Infinity, y0 = Infinity, x1 = -Infinity, y1 = -Infinity;
    for (const t of S.tiles.values()) {
      const [a, b, c, d] = t.meta.outline;
      x0 = Math.min(x0, a); y0 = Math.min(y0, b); x1 = Math.max(x1, c); y1 = Math.max(y1, d);
    }
    if (!isFinite(x0)) return;
    view.cx = (x0 + x1) / 2; view.cy = (y0 + y1) / 2;
    // Keep the tiles clear of the header, the legend and the open panel.
    const pad = 16, top = 56, bottom = $('legend').offsetHeight + 24, panel = S.selected ? 350 : 0;
    const availW = Math.max(50, view.w - 2 * pad - panel), availH = Math.max(50, view.h - top - bottom);
    view.scale = Math.max(1e-3, Math.min(availW / (x1 - x0 || 1), availH / (y1 - y0 || 1)));
    view.cx += (panel / 2) / view.scale;
    view.cy += ((top - bottom) / 2) / view.scale;
    view.fitted = true;
    hideTip();
    requestDraw();
  }

  function zoomAt(px, py, factor) {
    lastMove = performance.now();
    const x = wx(px), y = wy(py);
    view.scale = Math.min(400, Math.max(0.01, view.scale * factor));
    view.cx = x - (px - view.w / 2) / view.scale;
    view.cy = y + (py - view.h / 2) / view.scale;
    view.userMoved = true;
    hideTip();
    requestDraw();
  }

  function hideTip() {
    $('tip').hidden = true;
    S.hover = null;
  }

  // ---- drawing -----------------------------------------------------------------------------------

  let drawScheduled = false;
  function requestDraw() {
    if (drawScheduled) return;
    drawScheduled = true;
    requestAnimationFrame(frame);
  }

  function frame() {
    drawScheduled = false;
    draw();
    if (S.flashes.length) requestDraw();
  }

  function visibleBox() {
    return [wx(0), wy(view.h), wx(view.w), wy(0)];
  }
  const meets = (b, v) => b[0] <= v[2] && b[2] >= v[0] && b[1] <= v[3] && b[3] >= v[1];

  function shownElements(qk, tile) {
    return S.pinned && S.pinned.tile === qk ? S.pinned.elements : tile.elements;
  }

  function tracePath(path, el, ox = view.cx - view.w / 2 / view.scale, oy = view.cy + view.h / 2 / view.scale) {
    // Screen = (x - ox, oy - y) * scale: the window by default, a tile's layer otherwise.
    // Vertices within a pixel or two of the last one drawn are skipped (zoomed-out views).
    const p = el.pts, n = p.length, k = view.scale;
    let lx = (p[0][0] - ox) * k, ly = (oy - p[0][1]) * k;
    path.moveTo(lx, ly);
    for (let i = 1; i < n; i++) {
      const x = (p[i][0] - ox) * k, y = (oy - p[i][1]) * k;
      if (i < n - 1 && Math.abs(x - lx) + Math.abs(y - ly) < 1.5) continue;
      path.lineTo(x, y); lx = x; ly = y;
    }
    if (el.cls === 'crosswalk') path.closePath();
  }

  function widthOf(cls) {
    const m = cls === 'stop_line' ? 0.45 : cls === 'lane_divider' ? 0.22 : 0.2;
    return Math.min(8, Math.max(cls === 'stop_line' ? 2.2 : 1.4, m * view.scale));
  }

  // The map (tiles, truth, elements) is drawn into a cached layer, redrawn only when it or
  // the view changes; flashes, hover, labels and the scale go on top on every frame.
  const base = document.createElement('canvas');
  const bctx = base.getContext('2d');
  let baseKey = null, baseMap = -1, baseView = null, settleTimer = 0;
  let lastMove = -Infinity;  // performance.now() of the last pan or zoom step
  const SETTLE_MS = 120;
  let mapVersion = 0;
  const dirtyTiles = new Set();
  function mapChanged() { mapVersion += 1; }

  function redrawTile(qk) {
    // One tile changed: redraw the map layer inside its square (plus the widest line's
    // reach), with every element of the tiles there, instead of the whole map.
    const t = S.tiles.get(qk);
    if (!t) return;
    const [a, b, c, d] = t.meta.outline;
    const m = 6 / view.scale;
    const box = [a - m, b - m, c + m, d + m];
    const near = [];
    for (const [k, u] of S.tiles) if (meets(u.meta.outline, box)) near.push([k, u]);
    bctx.save();
    bctx.setTransform(view.dpr, 0, 0, view.dpr, 0, 0);
    bctx.beginPath();
    bctx.rect(sx(box[0]), sy(box[3]), (box[2] - box[0]) * view.scale, (box[3] - box[1]) * view.scale);
    bctx.clip();
    drawBase(bctx, box, near);
    bctx.restore();
  }

  // Each tile's elements are rasterised into a small canvas of its own, once per content
  // and scale; the map layer is then tile squares, truth, and one image per tile.
  const tileLayers = new Map();  // qk -> {canvas, key, w, h}
  const LAYER_MARGIN = 6;        // CSS px around a tile for line widths and caps
  const MAX_LAYER_PX = 2048;     // larger (zoomed far in): draw straight into the map layer

  function drawElements(g, elements, vis, ox, oy) {
    // One path per class and opacity bucket.
    const list = Array.isArray(elements) ? elements : [...elements];
    for (const cls of CLASSES) {
      const buckets = Array.from({ length: ALPHA_LEVELS }, () => null);
      for (const el of list) {
        if (el.cls !== cls || (vis && !meets(el.bbox, vis))) continue;
        const s = el.score == null ? 1 : Math.max(0, Math.min(1, el.score));
        const k = Math.min(ALPHA_LEVELS - 1, Math.floor(s * ALPHA_LEVELS));
        tracePath(buckets[k] || (buckets[k] = new Path2D()), el, ox, oy);
      }
      g.strokeStyle = COLORS[cls];
      g.fillStyle = COLORS[cls];
      g.lineWidth = widthOf(cls);
      // Round caps and joins only where lines are wide enough to show them (they cost).
      const round = g.lineWidth > 2.5;
      g.lineCap = round ? 'round' : 'butt'; g.lineJoin = round ? 'round' : 'miter';
      buckets.forEach((path, k) => {
        if (!path) return;
        const alpha = 0.25 + 0.75 * ((k + 1) / ALPHA_LEVELS);
        if (cls === 'crosswalk') { g.globalAlpha = alpha * 0.22; g.fill(path); }
        g.globalAlpha = alpha;
        g.stroke(path);
      });
      g.globalAlpha = 1;
    }
  }

  function tileLayer(qk, t) {
    const [a, b, c, d] = t.meta.outline;
    const M = LAYER_MARGIN, w = (c - a) * view.scale + 2 * M, h = (d - b) * view.scale + 2 * M;
    const W = Math.ceil(w * view.dpr), H = Math.ceil(h * view.dpr);
    if (W > MAX_LAYER_PX || H > MAX_LAYER_PX) return null;
    const pinned = S.pinned && S.pinned.tile === qk ? S.pinned.version : 0;
    const key = [t.rev, pinned, view.scale, view.dpr].join();
    let layer = tileLayers.get(qk);
    if (layer && layer.key === key) return layer;
    if (!layer) { layer = { canvas: document.createElement('canvas'), key: null, w: 0, h: 0 }; tileLayers.set(qk, layer); }
    if (layer.canvas.width !== W || layer.canvas.height !== H) { layer.canvas.width = W; layer.canvas.height = H; }
    const g = layer.canvas.getContext('2d');
    g.setTransform(1, 0, 0, 1, 0, 0);
    g.clearRect(0, 0, W, H);
    g.setTransform(view.dpr, 0, 0, view.dpr, 0, 0);
    drawElements(g, shownElements(qk, t).values(), null, a - M / view.scale, d + M / view.scale);
    Object.assign(layer, { key, w, h });
    return layer;
  }

  function drawBase(g, vis, tiles, whole) {
    g.setTransform(view.dpr, 0, 0, view.dpr, 0, 0);
    g.fillStyle = '#f4f2ed';
    g.fillRect(0, 0, view.w, view.h);
    g.lineWidth = 1;
    for (const [qk, t] of tiles) {
      const [a, b, c, d] = t.meta.outline;
      g.fillStyle = '#fbfaf7';
      g.fillRect(sx(a), sy(d), (c - a) * view.scale, (d - b) * view.scale);
      g.strokeStyle = qk === S.selected ? '#333' : '#c9c5bb';
      g.lineWidth = qk === S.selected ? 2 : 1;
      g.strokeRect(sx(a) + 0.5, sy(d) + 0.5, (c - a) * view.scale, (d - b) * view.scale);
    }
    if (S.showTruth && S.truth.length) {
      g.strokeStyle = 'rgba(90, 90, 90, 0.75)';
      g.lineWidth = 1;
      g.lineCap = 'butt'; g.lineJoin = 'miter';
      const path = new Path2D();
      for (const el of S.truth) if (meets(el.bbox, vis)) tracePath(path, el);
      g.stroke(path);
    }
    const used = new Set();
    for (const [qk, t] of tiles) {
      const layer = tileLayer(qk, t);
      if (layer) {
        used.add(qk);
        const [a, , , d] = t.meta.outline;
        // Whole CSS pixels: the image is not resampled (elements move by under half a pixel).
        g.drawImage(layer.canvas, Math.round(sx(a) - LAYER_MARGIN), Math.round(sy(d) - LAYER_MARGIN), layer.w, layer.h);
      } else {
        drawElements(g, shownElements(qk, t).values(), vis);
      }
    }
    if (whole) for (const qk of tileLayers.keys()) if (!used.has(qk)) tileLayers.delete(qk);
  }

  function draw(force) {
    const t0 = performance.now();
    const vis = visibleBox();
    const tiles = [];
    for (const [qk, t] of S.tiles) if (meets(t.meta.outline, vis)) tiles.push([qk, t]);
    const viewKey = [view.cx, view.cy, view.scale, view.w, view.h, view.dpr].join();
    const sized = base.width === canvas.width && base.height === canvas.height;
    const moving = performance.now() - lastMove < SETTLE_MS;
    const stale = viewKey !== baseKey || baseMap !== mapVersion;
    if (force === true || !sized || (stale && !moving)) {
      if (!sized) { base.width = canvas.width; base.height = canvas.height; }
      drawBase(bctx, vis, tiles, true);
      baseKey = viewKey; baseMap = mapVersion; dirtyTiles.clear();
      baseView = { cx: view.cx, cy: view.cy, scale: view.scale };
    } else if (!stale && dirtyTiles.size) {
      for (const qk of dirtyTiles) redrawTile(qk);
      dirtyTiles.clear();
    }
    ctx.setTransform(view.dpr, 0, 0, view.dpr, 0, 0);
    if (viewKey === baseKey) {
      ctx.drawImage(base, 0, 0, view.w, view.h);
    } else {
      // While panning or zooming, move the last map layer; redraw it once the view settles.
      ctx.fillStyle = '#f4f2ed';
      ctx.fillRect(0, 0, view.w, view.h);
      const k = view.scale / baseView.scale;
      ctx.translate(view.w / 2 + (baseView.cx - view.cx) * view.scale, view.h / 2 + (view.cy - baseView.cy) * view.scale);
      ctx.scale(k, k);
      ctx.drawImage(base, -view.w / 2, -view.h / 2, view.w, view.h);
      ctx.setTransform(view.dpr, 0, 0, view.dpr, 0, 0);
      clearTimeout(settleTimer);
      settleTimer = setTimeout(requestDraw, SETTLE_MS);
    }

    drawFlashes();
    if (S.hover) {
      const path = new Path2D();
      tracePath(path, S.hover.el);
      ctx.strokeStyle = '#111'; ctx.lineWidth = widthOf(S.hover.el.cls) + 2.5; ctx.globalAlpha = 0.35;
      ctx.stroke(path); ctx.globalAlpha = 1;
    }
    if (S.showLabels) drawLabels(tiles);
    if (!S.tiles.size) {
      ctx.font = '14px system-ui, sans-serif';
      ctx.fillStyle = '#777';
      ctx.textAlign = 'center';
      ctx.fillText(S.connected ? 'waiting for tiles: no worker has published one yet' : 'connecting…',
        view.w / 2, view.h / 2);
      ctx.textAlign = 'start';
    }
    drawScale();

    const done = epochMs();
    if (tiles.length && S.firstDrawAt === null) S.firstDrawAt = done;
    if (S.pendingDrawn.length) {
      for (const rec of S.pendingDrawn) { rec.drawnMs = done; S.changeLog.push(rec); }
      S.pendingDrawn = [];
      if (S.changeLog.length > 2000) S.changeLog.splice(0, S.changeLog.length - 2000);
    }
    lastDrawMs = performance.now() - t0;
  }
  let lastDrawMs = 0;

  function drawFlashes() {
    const now = performance.now();
    S.flashes = S.flashes.filter((f) => now - f.t0 < FLASH_MS);
    for (const f of S.flashes) {
      const life = 1 - (now - f.t0) / FLASH_MS;
      const path = new Path2D();
      tracePath(path, f.el);
      ctx.save();
      ctx.globalAlpha = Math.max(0, life);
      ctx.strokeStyle = FLASH[f.kind];
      ctx.lineCap = 'round'; ctx.lineJoin = 'round';
      if (f.kind === 'added') {
        ctx.shadowColor = FLASH.added; ctx.shadowBlur = 12;
        ctx.lineWidth = widthOf(f.el.cls) + 5;
      } else if (f.kind === 'modified') {
        ctx.lineWidth = widthOf(f.el.cls) + 3.5;
      } else {
        ctx.setLineDash([7, 5]);
        ctx.lineWidth = widthOf(f.el.cls) + 1.5;
      }
      ctx.stroke(path);
      ctx.restore();
    }
  }

  function ageText(ns) {
    const s = Math.max(0, (Date.now() + S.skewMs - ns / 1e6) / 1000);
    if (s < 60) return Math.floor(s) + ' s';
    if (s < 3600) return Math.floor(s / 60) + ' min';
    return (s / 3600).toFixed(1) + ' h';
  }

  function drawLabels(tiles) {
    ctx.font = '11px system-ui, sans-serif';
    ctx.textBaseline = 'top';
    for (const [qk, t] of tiles) {
      const [a, , c, d] = t.meta.outline;
      const wpx = (c - a) * view.scale;
      if (wpx < 70) continue;
      let text = 'v' + t.meta.version + ' · ' + ageText(t.meta.created_at_ns);
      if (S.pinned && S.pinned.tile === qk) text = 'showing v' + S.pinned.version + ' (live v' + t.meta.version + ')';
      const x = sx(a) + 4, y = sy(d) + 4;
      const w = ctx.measureText(text).width;
      ctx.fillStyle = S.pinned && S.pinned.tile === qk ? 'rgba(255, 236, 179, 0.95)' : 'rgba(255, 255, 255, 0.85)';
      ctx.fillRect(x - 2, y - 1, w + 4, 14);
      ctx.fillStyle = '#333';
      ctx.fillText(text, x, y);
      if (wpx > 200) {
        ctx.fillStyle = '#9a968c';
        ctx.fillText(qk.slice(12), x, y + 14);
      }
    }
  }

  function drawScale() {
    const target = 120 / view.scale;  // metres in about 120 px
    const p = Math.pow(10, Math.floor(Math.log10(target)));
    const m = [1, 2, 5, 10].map((k) => k * p).filter((v) => v <= target).pop() || p;
    $('scale-bar').style.width = (m * view.scale).toFixed(0) + 'px';
    $('scale-text').textContent = (m >= 1000 ? m / 1000 + ' km' : m + ' m');
  }

  // ---- hit testing and tooltip ----------------------------------------------------------------------

  function segDist2(px, py, ax, ay, bx, by) {
    const dx = bx - ax, dy = by - ay;
    const l = dx * dx + dy * dy;
    let t = l ? ((px - ax) * dx + (py - ay) * dy) / l : 0;
    t = Math.max(0, Math.min(1, t));
    const ex = ax + t * dx - px, ey = ay + t * dy - py;
    return ex * ex + ey * ey;
  }

  function inside(px, py, pts) {
    let c = false;
    for (let i = 0, j = pts.length - 1; i < pts.length; j = i++) {
      const [xi, yi] = pts[i], [xj, yj] = pts[j];
      if ((yi > py) !== (yj > py) && px < ((xj - xi) * (py - yi)) / (yj - yi) + xi) c = !c;
    }
    return c;
  }

  function hitTest(px, py) {
    const x = wx(px), y = wy(py), tol = 7 / view.scale;
    let best = null, bestD = tol * tol;
    for (const [qk, t] of S.tiles) {
      const [a, b, c, d] = t.meta.outline;
      if (x < a - tol || x > c + tol || y < b - tol || y > d + tol) continue;
      for (const el of shownElements(qk, t).values()) {
        const bb = el.bbox;
        if (x < bb[0] - tol || x > bb[2] + tol || y < bb[1] - tol || y > bb[3] + tol) continue;
        const p = el.pts, closed = el.cls === 'crosswalk';
        let dmin = Infinity;
        for (let i = 1; i < p.length; i++) dmin = Math.min(dmin, segDist2(x, y, p[i - 1][0], p[i - 1][1], p[i][0], p[i][1]));
        if (closed) {
          dmin = Math.min(dmin, segDist2(x, y, p[p.length - 1][0], p[p.length - 1][1], p[0][0], p[0][1]));
          if (inside(x, y, p)) dmin = Math.min(dmin, bestD * 0.5);
        }
        if (dmin < bestD) { bestD = dmin; best = { tile: qk, el }; }
      }
    }
    return best;
  }

  function tileAt(px, py) {
    const x = wx(px), y = wy(py);
    for (const [qk, t] of S.tiles) {
      const [a, b, c, d] = t.meta.outline;
      if (x >= a && x <= c && y >= b && y <= d) return qk;
    }
    return null;
  }

  const fmt = (v, digits) => (v == null ? '–' : typeof v === 'number' ? v.toFixed(digits) : String(v));

  function showTip(hit, px, py) {
    const tip = $('tip');
    if (!hit) { tip.hidden = true; return; }
    const t = S.tiles.get(hit.tile);
    const e = hit.el;
    let changed = e.changed_in == null ? '–' : 'v' + e.changed_in;
    if (t && e.changed_in === t.meta.first_version && t.meta.first_previous > 0) changed += ' or earlier';
    tip.innerHTML = '';
    const rows = [['id', e.id], ['class', e.cls.replace('_', ' ')], ['score', fmt(e.score, 3)],
      ['support', fmt(e.support, 0) + ' trips'], ['last changed', changed], ['tile', hit.tile]];
    for (const [k, v] of rows) {
      const line = document.createElement('div');
      const key = document.createElement('span'); key.className = 'muted'; key.textContent = k + ' ';
      const val = document.createElement('b'); val.textContent = v;
      line.append(key, val); tip.append(line);
    }
    tip.hidden = false;
    const r = tip.getBoundingClientRect();
    tip.style.left = Math.min(px + 14, view.w - r.width - 6) + 'px';
    tip.style.top = Math.min(py + 14, view.h - r.height - 6) + 'px';
  }

  // ---- pointer: pan, pinch, hover, click ---------------------------------------------------------------

  const pointers = new Map();
  let drag = null;   // {x, y, moved}
  let pinch = null;  // {d, mx, my}

  function pinchState() {
    const [p, q] = [...pointers.values()];
    return { d: Math.hypot(p.x - q.x, p.y - q.y), mx: (p.x + q.x) / 2, my: (p.y + q.y) / 2 };
  }

  canvas.addEventListener('pointerdown', (e) => {
    try { canvas.setPointerCapture(e.pointerId); } catch (err) { /* a synthetic pointer */ }
    pointers.set(e.pointerId, { x: e.offsetX, y: e.offsetY });
    if (pointers.size === 1) drag = { x: e.offsetX, y: e.offsetY, sx: e.offsetX, sy: e.offsetY, moved: false };
    if (pointers.size === 2) { pinch = pinchState(); drag = null; }
  });
  canvas.addEventListener('pointermove', (e) => {
    if (pointers.has(e.pointerId)) pointers.set(e.pointerId, { x: e.offsetX, y: e.offsetY });
    if (pinch && pointers.size === 2) {
      const now = pinchState();
      zoomAt(now.mx, now.my, now.d / (pinch.d || now.d));
      view.cx -= (now.mx - pinch.mx) / view.scale;
      view.cy += (now.my - pinch.my) / view.scale;
      pinch = now;
      requestDraw();
      return;
    }
    if (drag) {
      const dx = e.offsetX - drag.x, dy = e.offsetY - drag.y;
      if (Math.hypot(e.offsetX - drag.sx, e.offsetY - drag.sy) > 4) { drag.moved = true; canvas.classList.add('dragging'); }
      if (drag.moved) {
        view.cx -= dx / view.scale; view.cy += dy / view.scale; view.userMoved = true;
        lastMove = performance.now();
        drag.x = e.offsetX; drag.y = e.offsetY;
        $('tip').hidden = true;
        requestDraw();
        return;
      }
    }
    const hit = hitTest(e.offsetX, e.offsetY);
    if ((hit && hit.el) !== (S.hover && S.hover.el)) { S.hover = hit; requestDraw(); }
    showTip(hit, e.offsetX, e.offsetY);
  });
  function endPointer(e) {
    pointers.delete(e.pointerId);
    if (pointers.size < 2) pinch = null;
    if (drag && !drag.moved && e.type === 'pointerup') {
      const hit = hitTest(e.offsetX, e.offsetY);
      const qk = hit ? hit.tile : tileAt(e.offsetX, e.offsetY);
      if (qk) select(qk);
    }
    if (pointers.size === 0) { drag = null; canvas.classList.remove('dragging'); }
  }
  canvas.addEventListener('pointerup', endPointer);
  canvas.addEventListener('pointercancel', endPointer);
  canvas.addEventListener('pointerleave', () => { $('tip').hidden = true; if (S.hover) { S.hover = null; requestDraw(); } });
  canvas.addEventListener('wheel', (e) => {
    e.preventDefault();
    const unit = e.deltaMode === 1 ? 16 : e.deltaMode === 2 ? 400 : 1;
    zoomAt(e.offsetX, e.offsetY, Math.exp(-e.deltaY * unit * 0.0015));
  }, { passive: false });

  // ---- tile panel: history and versions ------------------------------------------------------------------

  let history = null;  // {tile, latest, versions: [...] newest first}

  async function select(qk) {
    S.selected = qk;
    $('panel').hidden = false;
    document.body.classList.add('panel-open');
    $('panel-title').textContent = qk;
    if (!view.userMoved) fit();
    mapChanged();
    requestDraw();
    await loadHistory(qk);
  }

  function closePanel() {
    S.selected = null;
    S.pinned = null;
    history = null;
    $('panel').hidden = true;
    document.body.classList.remove('panel-open');
    if (!view.userMoved) fit();
    mapChanged();
    requestDraw();
  }

  async function loadHistory(qk) {
    const h = await getJson('/api/tile/' + qk + '/history');
    if (S.selected !== qk) return;
    history = h;
    renderPanel();
  }

  function addHistoryRow(record, version) {
    if (!history || history.tile !== S.selected) return;
    if (history.versions.length && history.versions[0].version >= version) return;
    history.versions.unshift({ ...record, available: true });
    history.versions.length = Math.min(history.versions.length, S.historyLimit || 64);  // as the server keeps
    history.latest = version;
    renderPanel();
  }

  function clock(ns) {
    const d = new Date(ns / 1e6);
    return d.toLocaleTimeString([], { hour12: false });
  }

  function renderPanel() {
    if (!history) return;
    const t = S.tiles.get(history.tile);
    const meta = t ? t.meta : null;
    $('panel-meta').textContent = meta
      ? `v${meta.version} · ${meta.elements} elements · ${meta.trips} trips in window · ${meta.fuser || 'fuser ?'}`
      : '';
    const pinned = S.pinned && S.pinned.tile === history.tile ? S.pinned.version : null;
    $('panel-pinned').hidden = pinned === null;
    $('pinned-text').textContent = pinned === null ? '' : 'showing version ' + pinned;
    const maxDiff = Math.max(1, ...history.versions.map((v) => v.diff_size));
    const body = $('history').tBodies[0];
    body.innerHTML = '';
    for (const v of history.versions) {
      const tr = document.createElement('tr');
      tr.className = v.available ? 'row' : 'gone';
      if (v.version === history.latest) tr.classList.add('current');
      if (v.version === pinned) tr.classList.add('shown');
      tr.dataset.version = v.version;
      const cells = ['v' + v.version + (v.resynced ? ' ⟳' : ''), clock(v.created_at_ns), String(v.trips),
        `+${v.added} ~${v.modified} −${v.removed}`];
      for (const c of cells) { const td = document.createElement('td'); td.textContent = c; tr.append(td); }
      const td = document.createElement('td');
      const bar = document.createElement('span'); bar.className = 'bar';
      bar.style.width = Math.max(2, (36 * v.diff_size) / maxDiff) + 'px';
      td.append(bar); tr.append(td);
      if (v.available) tr.addEventListener('click', () => (v.version === history.latest ? unpin() : pinVersion(history.tile, v.version)));
      body.append(tr);
    }
  }

  async function pinVersion(qk, version) {
    const v = await getJson('/api/tile/' + qk + '/version/' + version);
    const elements = new Map();
    for (const el of v.elements) elements.set(el.id, prep(el));
    S.pinned = { tile: qk, version, elements, meta: v };
    renderPanel();
    mapChanged();
    requestDraw();
    return v.elements.length;
  }

  function unpin() { S.pinned = null; renderPanel(); mapChanged(); requestDraw(); }

  // ---- controls and counts ------------------------------------------------------------------------------

  function updateCounts() {
    const n = { lane_divider: 0, stop_line: 0, crosswalk: 0 };
    let total = 0;
    for (const t of S.tiles.values()) for (const el of t.elements.values()) { n[el.cls] += 1; total += 1; }
    for (const cls of Object.keys(n)) $('n-' + cls).textContent = n[cls];
    $('counts').textContent = `${S.tiles.size} tiles · ${total} elements`;
    $('n-truth').textContent = S.truthCount ? '(' + S.truthCount + ')' : '(none)';
  }

  $('truth-toggle').addEventListener('change', (e) => setTruthVisible(e.target.checked));
  $('labels-toggle').addEventListener('change', (e) => { S.showLabels = e.target.checked; requestDraw(); });
  $('fit').addEventListener('click', () => { view.userMoved = false; fit(); });
  $('panel-close').addEventListener('click', closePanel);
  $('unpin').addEventListener('click', unpin);
  window.addEventListener('resize', resize);
  window.addEventListener('keydown', (e) => { if (e.key === 'Escape') closePanel(); });
  setInterval(() => { if (S.tiles.size) requestDraw(); }, 1000);  // tile ages

  async function setTruthVisible(on) {
    S.showTruth = !!on;
    $('truth-toggle').checked = S.showTruth;
    if (S.showTruth) await loadTruth(); else { mapChanged(); requestDraw(); }
    return S.truth.length;
  }

  // ---- what tests and benches read ------------------------------------------------------------------------

  function measureFrames(n, mode = 'full') {
    // Redraw on every animation frame for n frames; intervals between frames and draw times.
    // 'full': every tile rasterised again each frame (a zoom, a snapshot); 'settled': the
    // map layer redrawn from the tiles' cached images (a pan that stopped); 'diff': one
    // tile's square each frame (a diff); 'pan': the view moves 2 px a frame (the map layer
    // is moved, redrawn once still); 'cached': the map layer as is, overlays on top.
    return new Promise((resolve) => {
      const intervals = [], draws = [];
      let last = null;
      function step(ts) {
        if (mode === 'full') tileLayers.clear();
        if (mode === 'pan') { view.cx += 2 / view.scale; lastMove = performance.now(); }
        if (mode === 'settled') view.cx += 2 / view.scale;
        if (mode === 'diff') { const qks = [...S.tiles.keys()]; dirtyTiles.add(qks[draws.length % qks.length]); }
        draw(mode === 'full' || mode === 'settled');
        draws.push(lastDrawMs);
        if (last !== null) intervals.push(ts - last);
        last = ts;
        if (draws.length < n) requestAnimationFrame(step);
        else resolve({ intervals, draws });
      }
      requestAnimationFrame(step);
    });
  }

  window.egcvmapView = {
    state() {
      const tiles = {};
      for (const [qk, t] of S.tiles) {
        tiles[qk] = {
          version: t.meta.version, trips: t.meta.trips,
          elements: [...t.elements.values()].map((e) => ({ id: e.id, class: e.cls, score: e.score,
            support: e.support, changed_in: e.changed_in })),
        };
      }
      return { seq: S.seq, connected: S.connected, snapshots: S.snapshots, tiles,
        selected: S.selected, pinned: S.pinned ? { tile: S.pinned.tile, version: S.pinned.version } : null,
        truth: { visible: S.showTruth, count: S.truth.length }, firstDrawAt: S.firstDrawAt,
        flashes: S.flashes.length, panelOpen: !$('panel').hidden,
        view: { cx: view.cx, cy: view.cy, scale: view.scale } };
    },
    changes: () => S.changeLog.slice(),
    measureFrames,
    fit: () => { view.userMoved = false; fit(); },
    select,
    pinVersion,
    unpin,
    setTruthVisible,
    screenOf: (x, y) => [sx(x), sy(y)],
    hoverAt: (px, py) => { const hit = hitTest(px, py); showTip(hit, px, py); return hit ? { tile: hit.tile, id: hit.el.id } : null; },
    historyRows: () => [...$('history').tBodies[0].rows].map((r) => Number(r.dataset.version)),
  };

  resize();
  updateCounts();
  connect();
})();
