/* skylanes airspace viewer: the unit graph, zones and flights on a 2D canvas.
 *
 * Data (columnar, typed arrays in base64) comes either inside the page (a run written by
 * `skylanes view`) or from the USS that serves the page (/view), read by LiveFeed as its
 * event stream says something changed.
 * Nothing else is fetched. window.skylanesViewer is a small read-only hook for tests and
 * benchmarks.
 */
(function () {
  "use strict";

  const NEVER = 2147483647;
  const COLORS = {
    graph: "#c3c9d1",
    moving: "#1565c0",
    hovering: "#f9a825",
    grounded: "#757575",
    rerouted: "#2e7d32",
    diverted: "#ef6c00",
    holding: "#00838f",
    nonconforming: "#c2185b",
    affected: "#6d4c41",
    zoneFill: "rgba(211, 47, 47, 0.28)",
    zoneLine: "rgba(198, 40, 40, 0.9)",
    selected: "#6a1b9a",
    ghost: "rgba(106, 27, 154, 0.75)",
  };
  // building, water, green, other land use (the basemap's kinds)
  const AREAS = [["#e4ded6", "#d3cbc0"], ["#b9dbe8", "#9ec9d9"], ["#d9ecc9", "#c3deac"], ["#efefec", "#e2e2dc"]];
  const MARKS = ["rerouted", "diverted", "holding", "nonconforming"];
  const OUTCOMES = MARKS.slice(0, 3); // the marks of a version's outcome
  // the mark an event of the USS's stream gives its drone (live)
  const EVENT_MARKS = {
    replanned: "rerouted", diverted: "diverted", contingent: "holding",
    nonconforming: "nonconforming", affected_by_zone: "affected",
  };
  const HEAT = ["#ffe082", "#ffca28", "#ffa000", "#ff6f00", "#e64a19", "#c62828", "#8e0000"];

  // ---- decoding ---------------------------------------------------------------------
  function bytes(b64) {
    const s = atob(b64);
    const n = s.length;
    const out = new Uint8Array(n);
    for (let i = 0; i < n; i++) out[i] = s.charCodeAt(i);
    return out;
  }
  function dec(b64, Type) {
    const u = bytes(b64);
    return new Type(u.buffer, 0, u.byteLength / Type.BYTES_PER_ELEMENT);
  }
  const VERTEX_TYPES = { u16: Uint16Array, i32: Int32Array };

  function decodeGraph(g) {
    return {
      source: g.source, crs: g.crs, d: g.d, origin: g.origin, size: g.size,
      nVertices: g.n_vertices, nEdges: g.n_edges,
      xy: dec(g.xy, Float32Array),
      pieces: dec(g.pieces, Int32Array),
      pieceStreet: dec(g.piece_street, Int32Array),
    };
  }

  function decodeZones(zones) {
    return zones.map((z) => ({
      id: z.id, reason: z.reason || "",
      start: z.start === null || z.start === undefined ? -Infinity : z.start,
      end: z.end === null || z.end === undefined ? Infinity : z.end,
      rings: z.rings.map((r) => dec(r, Float32Array)),
      pieces: dec(z.pieces, Int32Array),
      hover: dec(z.hover, Int32Array),
    }));
  }

  function decodeTraffic(tr) {
    const n = tr.count;
    const VT = VERTEX_TYPES[tr.vertex_type];
    const t = {
      count: n, ids: tr.ids,
      t0: dec(tr.t0, Int32Array), lengths: dec(tr.lengths, Int32Array),
      version: dec(tr.version, Int32Array),
      marks: Object.fromEntries(MARKS.map((m) => [m, tr.marks[m] ? dec(tr.marks[m], Int32Array) : new Int32Array(n).fill(NEVER)])),
      vertices: dec(tr.vertices, VT), air: bytes(tr.airborne),
      info: tr.info || {}, extra: tr.extra || null, versions: null,
    };
    t.offsets = new Int32Array(n + 1);
    let maxLen = 0;
    for (let k = 0; k < n; k++) {
      t.offsets[k + 1] = t.offsets[k] + t.lengths[k];
      if (t.lengths[k] > maxLen) maxLen = t.lengths[k];
    }
    t.maxLen = maxLen;
    // operations by take-off step: the ones in the air at s have t0 in (s - maxLen, s]
    t.order = Int32Array.from({ length: n }, (_, k) => k).sort((a, b) => t.t0[a] - t.t0[b]);
    t.sortedT0 = Int32Array.from(t.order, (k) => t.t0[k]);
    t.index = new Map(tr.ids.map((id, k) => [id, k]));
    if (tr.versions) {
      const v = tr.versions;
      const old = {
        count: v.count, op: dec(v.op, Int32Array), version: dec(v.version, Int32Array),
        outcome: v.outcome, since: dec(v.since, Int32Array), t0: dec(v.t0, Int32Array), lengths: dec(v.lengths, Int32Array),
        vertices: dec(v.vertices, VT), air: bytes(v.airborne),
      };
      old.offsets = new Int32Array(old.count + 1);
      for (let k = 0; k < old.count; k++) old.offsets[k + 1] = old.offsets[k] + old.lengths[k];
      t.versions = old;
    }
    return t;
  }

  function decodeBasemap(b) {
    if (!b) return null;
    return {
      count: b.count, kinds: bytes(b.kinds),
      polygonRings: dec(b.polygon_rings, Int32Array), ringPoints: dec(b.ring_points, Int32Array),
      xy: dec(b.xy, Float32Array),
    };
  }

  function decodeOccupancy(o) {
    return {
      interval: o.interval, max: o.max,
      starts: dec(o.starts, Int32Array), ptr: dec(o.ptr, Int32Array),
      streets: dec(o.streets, Int32Array), counts: dec(o.counts, Int32Array),
    };
  }

  // the service's streets view ({intervals: [{start, streets, operations}]}) as columns
  function occupancyFromService(page) {
    const starts = [], ptr = [0], streets = [], counts = [];
    let max = 0;
    for (const iv of page.intervals) {
      starts.push(iv.start.step);
      for (let j = 0; j < iv.streets.length; j++) {
        streets.push(iv.streets[j]);
        counts.push(iv.operations[j]);
        if (iv.operations[j] > max) max = iv.operations[j];
      }
      ptr.push(streets.length);
    }
    return {
      interval: page.interval_steps, max,
      starts: Int32Array.from(starts), ptr: Int32Array.from(ptr),
      streets: Int32Array.from(streets), counts: Int32Array.from(counts),
    };
  }

  // ---- state ------------------------------------------------------------------------
  const $ = (id) => document.getElementById(id);
  const canvas = $("map");
  const ctx = canvas.getContext("2d");
  const S = {
    ready: false, mode: "run", graph: null, zones: [], traffic: null, occupancy: null,
    tMin: 0, tMax: 1, t: 0, playing: false, speed: 10, selected: -1,
    view: { scale: 1, x: 0, y: 0 }, dpr: window.devicePixelRatio || 1,
    layers: { graph: true, zones: true, heat: false, basemap: false }, basemap: null,
    drawn: 0, counts: { moving: 0, hovering: 0, grounded: 0, rerouted: 0, diverted: 0, holding: 0, nonconforming: 0 },
    activeZones: [], screen: new Float32Array(0), screenOp: new Int32Array(0),
    frames: 0, lastFrameMs: 0, firstFrameAt: null, step_s: null, epoch: null, live: null,
    streetPieces: null, graphLayer: null, heatLayer: null, heatKey: "", dirty: true,
  };

  // ---- geometry ---------------------------------------------------------------------
  function fit() {
    const w = canvas.clientWidth, h = canvas.clientHeight;
    const [gw, gh] = S.graph.size;
    const scale = Math.min(w / Math.max(gw, 1), h / Math.max(gh, 1)) * 0.94;
    S.view = { scale, x: (w - gw * scale) / 2, y: (h + gh * scale) / 2 };
  }
  const sx = (x) => S.view.x + x * S.view.scale;
  const sy = (y) => S.view.y - y * S.view.scale;

  function resize() {
    S.dpr = window.devicePixelRatio || 1;
    canvas.width = Math.max(1, Math.round(canvas.clientWidth * S.dpr));
    canvas.height = Math.max(1, Math.round(canvas.clientHeight * S.dpr));
    S.graphLayer = null;
    S.heatKey = "";
    S.dirty = true;
  }

  function offscreen() {
    const c = document.createElement("canvas");
    c.width = canvas.width;
    c.height = canvas.height;
    const g = c.getContext("2d");
    g.setTransform(S.dpr, 0, 0, S.dpr, 0, 0);
    return [c, g];
  }

  function strokePieces(g, list, count) {
    const xy = S.graph.xy, p = S.graph.pieces;
    g.beginPath();
    for (let j = 0; j < count; j++) {
      const k = list === null ? j : list[j];
      const a = p[2 * k], b = p[2 * k + 1];
      g.moveTo(sx(xy[2 * a]), sy(xy[2 * a + 1]));
      g.lineTo(sx(xy[2 * b]), sy(xy[2 * b + 1]));
    }
    g.stroke();
  }

  function drawBasemap(g) {
    const b = S.basemap;
    for (let kind = AREAS.length - 1; kind >= 0; kind--) {
      g.beginPath();
      for (let k = 0; k < b.count; k++) {
        if (b.kinds[k] !== kind) continue;
        for (let r = b.polygonRings[k]; r < b.polygonRings[k + 1]; r++) {
          for (let i = b.ringPoints[r]; i < b.ringPoints[r + 1]; i++) {
            const x = sx(b.xy[2 * i]), y = sy(b.xy[2 * i + 1]);
            if (i === b.ringPoints[r]) g.moveTo(x, y); else g.lineTo(x, y);
          }
          g.closePath();
        }
      }
      g.fillStyle = AREAS[kind][0];
      g.strokeStyle = AREAS[kind][1];
      g.lineWidth = 0.8;
      g.fill("evenodd");
      g.stroke();
    }
  }

  function graphLayer() {
    if (S.graphLayer) return S.graphLayer;
    const [c, g] = offscreen();
    if (S.layers.basemap && S.basemap) drawBasemap(g);
    if (!S.layers.graph) { S.graphLayer = c; return c; }
    g.strokeStyle = COLORS.graph;
    g.lineWidth = 1;
    strokePieces(g, null, S.graph.pieces.length / 2);
    S.graphLayer = c;
    return c;
  }

  function streetPieces() {
    if (S.streetPieces) return S.streetPieces;
    const st = S.graph.pieceStreet;
    let n = 0;
    for (let k = 0; k < st.length; k++) if (st[k] + 1 > n) n = st[k] + 1;
    const ptr = new Int32Array(n + 1);
    for (let k = 0; k < st.length; k++) ptr[st[k] + 1]++;
    for (let s = 0; s < n; s++) ptr[s + 1] += ptr[s];
    const fill = ptr.slice(0, n), idx = new Int32Array(st.length);
    for (let k = 0; k < st.length; k++) idx[fill[st[k]]++] = k;
    S.streetPieces = { ptr, idx, n };
    return S.streetPieces;
  }

  // the interval of the occupancy counts that holds step s
  function heatInterval(s) {
    const o = S.occupancy;
    if (!o || !o.starts.length) return -1;
    let lo = 0, hi = o.starts.length - 1, found = -1;
    while (lo <= hi) {
      const mid = (lo + hi) >> 1;
      if (o.starts[mid] <= s) { found = mid; lo = mid + 1; } else hi = mid - 1;
    }
    if (found < 0 || s >= o.starts[found] + o.interval) return -1;
    return found;
  }

  function heatLayer(s) {
    const k = heatInterval(s);
    const key = k + ":" + S.view.scale + ":" + S.view.x + ":" + S.view.y + ":" + canvas.width;
    if (S.heatKey === key) return S.heatLayer;
    S.heatKey = key;
    if (k < 0) { S.heatLayer = null; return null; }
    const o = S.occupancy, sp = streetPieces();
    const [c, g] = offscreen();
    g.lineWidth = 3.5;
    g.lineCap = "round";
    g.globalAlpha = 0.6;
    const buckets = HEAT.map(() => []);
    const top = Math.max(o.max, 1);
    for (let j = o.ptr[k]; j < o.ptr[k + 1]; j++) {
      const street = o.streets[j];
      if (street >= sp.n) continue;
      const b = Math.min(HEAT.length - 1, Math.floor((o.counts[j] / top) * HEAT.length));
      for (let q = sp.ptr[street]; q < sp.ptr[street + 1]; q++) buckets[b].push(sp.idx[q]);
    }
    buckets.forEach((list, b) => {
      if (!list.length) return;
      g.strokeStyle = HEAT[b];
      strokePieces(g, list, list.length);
    });
    S.heatLayer = c;
    return c;
  }

  // ---- drones -----------------------------------------------------------------------
  function bit(bits, i) { return (bits[i >> 3] >> (i & 7)) & 1; }

  function upperBound(arr, x) {
    let lo = 0, hi = arr.length;
    while (lo < hi) { const m = (lo + hi) >> 1; if (arr[m] <= x) lo = m + 1; else hi = m; }
    return lo;
  }

  // the drones in the air at time t: from take-off to landing, ground stops included
  function positions(t) {
    const tr = S.traffic;
    const s = Math.floor(t), f = t - s;
    const xy = S.graph.xy;
    const hi = upperBound(tr.sortedT0, s);
    const lo = upperBound(tr.sortedT0, s - tr.maxLen);
    const cap = hi - lo;
    if (S.screen.length < 2 * cap) {
      S.screen = new Float32Array(2 * cap);
      S.screenOp = new Int32Array(cap);
      S.screenKind = new Uint8Array(cap);
    }
    let n = 0;
    const c = { moving: 0, hovering: 0, grounded: 0, rerouted: 0, diverted: 0, holding: 0, nonconforming: 0 };
    for (let q = lo; q < hi; q++) {
      const k = tr.order[q];
      const i = s - tr.t0[k];
      if (i >= tr.lengths[k] - 1) continue; // landed (or not yet: i < 0 cannot happen)
      const row = tr.offsets[k] + i;
      const a = tr.vertices[row], b = tr.vertices[row + 1];
      const air = bit(tr.air, row);
      let x = xy[2 * a], y = xy[2 * a + 1];
      if (air && a !== b) {
        x += (xy[2 * b] - x) * f;
        y += (xy[2 * b + 1] - y) * f;
      }
      let kind = 0; // 0 moving, 1 hovering, 2 grounded
      if (!air) { kind = 2; c.grounded++; } else if (a === b) { kind = 1; c.hovering++; } else c.moving++;
      const live = liveMark(k);
      for (const m of MARKS) if (tr.marks[m][k] <= s || live === m) c[m]++;
      S.screen[2 * n] = sx(x);
      S.screen[2 * n + 1] = sy(y);
      S.screenOp[n] = k;
      S.screenKind[n] = kind;
      n++;
    }
    S.drawn = n;
    S.counts = c;
    return n;
  }

  // the mark the event stream last gave operation k (live only), or null
  function liveMark(k) {
    if (!S.live || !S.live.marks.size) return null;
    return S.live.marks.get(S.traffic.ids[k]) || null;
  }

  function drawDrones(n, s) {
    const tr = S.traffic;
    const r = n > 1500 ? 2.2 : 3.2;
    const paths = [new Path2D(), new Path2D(), new Path2D()];
    const rings = Object.fromEntries([...MARKS, "affected"].map((m) => [m, new Path2D()]));
    for (let j = 0; j < n; j++) {
      const x = S.screen[2 * j], y = S.screen[2 * j + 1];
      paths[S.screenKind[j]].rect(x - r, y - r, 2 * r, 2 * r);
      const k = S.screenOp[j];
      // a ring per mark: rerouted, diverted and holding (a version's outcome) share the
      // inner ring (a drone has the latest), nonconforming the outer one
      let outcome = null;
      for (const m of OUTCOMES) if (tr.marks[m][k] <= s && (outcome === null || tr.marks[m][k] >= tr.marks[outcome][k])) outcome = m;
      const live = liveMark(k);
      if (live && live !== "nonconforming") outcome = live; // (the newest news)
      if (outcome) { rings[outcome].moveTo(x + r + 2.5, y); rings[outcome].arc(x, y, r + 2.5, 0, 6.2832); }
      if (tr.marks.nonconforming[k] <= s || live === "nonconforming") {
        rings.nonconforming.moveTo(x + r + 4.5, y); rings.nonconforming.arc(x, y, r + 4.5, 0, 6.2832);
      }
    }
    const fills = [COLORS.moving, COLORS.hovering, COLORS.grounded];
    for (let q = 0; q < 3; q++) { ctx.fillStyle = fills[q]; ctx.fill(paths[q]); }
    ctx.lineWidth = 1.6;
    for (const m of MARKS) { ctx.strokeStyle = COLORS[m]; ctx.stroke(rings[m]); }
    ctx.setLineDash([3, 2]);
    ctx.strokeStyle = COLORS.affected; ctx.stroke(rings.affected);
    ctx.setLineDash([]);
  }

  function zoneActive(z, s) { return z.start <= s && s < z.end; }

  function drawZones(s) {
    const active = [];
    for (const z of S.zones) {
      if (!zoneActive(z, s)) continue;
      active.push(z.id);
      if (!S.layers.zones) continue;
      ctx.fillStyle = COLORS.zoneFill;
      ctx.strokeStyle = COLORS.zoneLine;
      ctx.lineWidth = 1.5;
      if (z.rings.length) {
        ctx.beginPath();
        for (const ring of z.rings) {
          for (let i = 0; i < ring.length; i += 2) {
            const x = sx(ring[i]), y = sy(ring[i + 1]);
            if (i === 0) ctx.moveTo(x, y); else ctx.lineTo(x, y);
          }
          ctx.closePath();
        }
        ctx.fill("evenodd");
        ctx.stroke();
      }
      ctx.lineWidth = 3;
      strokePieces(ctx, z.pieces, z.pieces.length);
    }
    S.activeZones = active;
  }

  function trajectoryPath(vertices, offset, length) {
    const xy = S.graph.xy;
    const path = new Path2D();
    for (let i = 0; i < length; i++) {
      const v = vertices[offset + i];
      if (i === 0) path.moveTo(sx(xy[2 * v]), sy(xy[2 * v + 1]));
      else path.lineTo(sx(xy[2 * v]), sy(xy[2 * v + 1]));
    }
    return path;
  }

  function drawSelection() {
    const k = S.selected;
    if (k < 0) return;
    const tr = S.traffic;
    const old = tr.versions;
    if (old) {
      ctx.setLineDash([5, 4]);
      ctx.strokeStyle = COLORS.ghost;
      ctx.lineWidth = 2;
      for (let j = 0; j < old.count; j++) {
        if (old.op[j] === k && old.version[j] !== tr.version[k]) ctx.stroke(trajectoryPath(old.vertices, old.offsets[j], old.lengths[j]));
      }
      ctx.setLineDash([]);
    }
    const path = trajectoryPath(tr.vertices, tr.offsets[k], tr.lengths[k]);
    ctx.lineJoin = "round";
    ctx.strokeStyle = "#ffffff";
    ctx.lineWidth = 6;
    ctx.stroke(path);
    ctx.strokeStyle = COLORS.selected;
    ctx.lineWidth = 3;
    ctx.stroke(path);
    const xy = S.graph.xy;
    const first = tr.vertices[tr.offsets[k]], last = tr.vertices[tr.offsets[k + 1] - 1];
    ctx.fillStyle = "#2ca02c";
    ctx.beginPath(); ctx.arc(sx(xy[2 * first]), sy(xy[2 * first + 1]), 5, 0, 6.2832); ctx.fill();
    ctx.fillStyle = "#d62728";
    ctx.beginPath(); ctx.arc(sx(xy[2 * last]), sy(xy[2 * last + 1]), 5, 0, 6.2832); ctx.fill();
  }

  function draw() {
    const t0 = performance.now();
    const s = Math.floor(S.t);
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    if (S.layers.graph || (S.layers.basemap && S.basemap)) ctx.drawImage(graphLayer(), 0, 0);
    if (S.layers.heat) {
      const h = heatLayer(s);
      if (h) ctx.drawImage(h, 0, 0);
    }
    ctx.setTransform(S.dpr, 0, 0, S.dpr, 0, 0);
    drawZones(s);
    drawSelection();
    const n = S.traffic ? positions(S.t) : 0;
    if (n) drawDrones(n, s);
    for (let j = 0; j < n && S.selected >= 0; j++) {
      if (S.screenOp[j] !== S.selected) continue;
      ctx.strokeStyle = COLORS.selected;
      ctx.lineWidth = 2.5;
      ctx.beginPath();
      ctx.arc(S.screen[2 * j], S.screen[2 * j + 1], 9, 0, 6.2832);
      ctx.stroke();
    }
    S.frames++;
    S.lastFrameMs = performance.now() - t0;
    if (S.firstFrameAt === null) S.firstFrameAt = performance.now();
    S.dirty = false;
    updateClock();
  }

  // ---- controls ---------------------------------------------------------------------
  function stepLabel(s) {
    let text = "step " + s;
    if (S.epoch !== null && S.step_s) {
      const when = new Date(Date.parse(S.epoch) + s * S.step_s * 1000);
      text += " · " + when.toISOString().slice(11, 19) + " UTC";
    }
    return text;
  }

  function updateClock() {
    const s = Math.floor(S.t);
    $("clock").textContent = stepLabel(s);
    const c = S.counts;
    $("status").textContent = S.drawn + " drones in the air (" + c.moving + " flying, " +
      c.hovering + " hovering, " + c.grounded + " on the ground" +
      MARKS.map((m) => (c[m] ? ", " + c[m] + " " + m : "")).join("") + ")" +
      (S.activeZones.length ? " · zones in force: " + S.activeZones.join(", ") : "");
    const slider = $("time");
    if (document.activeElement !== slider) slider.value = String(S.t);
    const hl = $("heat-legend");
    hl.hidden = !S.layers.heat;
    if (S.occupancy) {
      const k = heatInterval(s);
      $("heat-window").textContent = k < 0 ? "no traffic here" :
        "steps " + S.occupancy.starts[k] + "–" + (S.occupancy.starts[k] + S.occupancy.interval - 1);
    }
  }

  function setTime(t) {
    S.t = Math.min(Math.max(t, S.tMin), S.tMax);
    S.dirty = true;
  }

  function setRange(tMin, tMax) {
    S.tMin = tMin;
    S.tMax = Math.max(tMax, tMin + 1);
    const slider = $("time");
    slider.min = String(S.tMin);
    slider.max = String(S.tMax);
    setTime(S.t);
  }

  let lastTick = null;
  function tick(now) {
    if (S.playing && lastTick !== null) {
      const dt = Math.min((now - lastTick) / 1000, 0.25);
      if (S.live && S.live.follow) setTime(S.live.nowStep());
      else {
        setTime(S.t + dt * S.speed);
        if (S.t >= S.tMax) setPlaying(false);
      }
      S.dirty = true;
    }
    lastTick = now;
    if (S.dirty && S.ready) draw();
    requestAnimationFrame(tick);
  }

  function setPlaying(on) {
    S.playing = on;
    if (on && S.t >= S.tMax && !S.live) setTime(S.tMin);
    $("play").innerHTML = on ? "&#10074;&#10074;" : "&#9654;";
  }

  function esc(text) {
    return String(text).replace(/[&<>"]/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;" })[c]);
  }

  function select(k) {
    S.selected = k;
    S.dirty = true;
    const box = $("details");
    if (k < 0) { box.innerHTML = '<p class="hint">Click a drone to see its operation.</p>'; return; }
    const tr = S.traffic;
    const t0 = tr.t0[k], tEnd = t0 + tr.lengths[k] - 1;
    const rows = [["take-off", stepLabel(t0)], ["landing", stepLabel(tEnd)],
      ["flight", (tEnd - t0) + " steps"], ["version", tr.version[k]]];
    for (const m of MARKS) if (tr.marks[m][k] !== NEVER) rows.push([m, "from " + stepLabel(tr.marks[m][k])]);
    const live = liveMark(k);
    if (live) rows.push(["last event", live]);
    for (const [name, values] of Object.entries(tr.info)) {
      const v = values[k];
      if (v !== null && v !== undefined) rows.push([name.replace(/_/g, " "), typeof v === "number" ? +v.toFixed(3) : v]);
    }
    const versions = [];
    const old = tr.versions;
    for (let j = 0; old && j < old.count; j++) {
      if (old.op[j] !== k) continue;
      const shown = old.version[j] === tr.version[k];
      versions.push("version " + old.version[j] + " " + old.outcome[j] + (shown ? " (drawn solid)" : " (dashed)") +
        (old.outcome[j] === "approved" ? "" : " from " + stepLabel(old.since[j])) + ": " +
        stepLabel(old.t0[j]) + " to " + stepLabel(old.t0[j] + old.lengths[j] - 1));
    }
    if (!versions.length) versions.push("version " + tr.version[k] + " (current): " + stepLabel(t0) + " to " + stepLabel(tEnd));
    box.innerHTML = '<h2 id="selected-id">' + esc(tr.ids[k]) + "</h2><table>" +
      rows.map(([a, b]) => "<tr><td>" + esc(a) + "</td><td>" + esc(b) + "</td></tr>").join("") +
      '</table><p>Versions</p><ul class="versions">' + versions.map((v) => "<li>" + esc(v) + "</li>").join("") + "</ul>";
  }

  function pick(px, py) {
    let best = -1, bestD = 100; // within 10 px
    for (let j = 0; j < S.drawn; j++) {
      const dx = S.screen[2 * j] - px, dy = S.screen[2 * j + 1] - py;
      const d = dx * dx + dy * dy;
      if (d < bestD) { bestD = d; best = S.screenOp[j]; }
    }
    return best;
  }

  function bindControls() {
    $("play").addEventListener("click", () => setPlaying(!S.playing));
    $("speed").addEventListener("change", (e) => { S.speed = Number(e.target.value); });
    $("time").addEventListener("input", (e) => setTime(Number(e.target.value)));
    for (const name of ["graph", "zones", "heat", "basemap"]) {
      $("layer-" + name).addEventListener("change", (e) => {
        S.layers[name] = e.target.checked;
        S.graphLayer = null;
        S.dirty = true;
      });
    }
    document.addEventListener("keydown", (e) => {
      if (e.code === "Space" && e.target.tagName !== "INPUT") { e.preventDefault(); setPlaying(!S.playing); }
    });
    let drag = null;
    canvas.addEventListener("mousedown", (e) => { drag = { x: e.offsetX, y: e.offsetY, vx: S.view.x, vy: S.view.y, moved: false }; });
    window.addEventListener("mouseup", (e) => {
      if (drag && !drag.moved && e.target === canvas) select(pick(e.offsetX, e.offsetY));
      drag = null;
    });
    canvas.addEventListener("mousemove", (e) => {
      if (!drag) return;
      const dx = e.offsetX - drag.x, dy = e.offsetY - drag.y;
      if (Math.abs(dx) + Math.abs(dy) > 3) drag.moved = true;
      if (drag.moved) {
        S.view.x = drag.vx + dx; S.view.y = drag.vy + dy;
        S.graphLayer = null; S.dirty = true;
      }
    });
    canvas.addEventListener("wheel", (e) => {
      e.preventDefault();
      const z = Math.exp(-e.deltaY * 0.0015);
      S.view.x = e.offsetX - (e.offsetX - S.view.x) * z;
      S.view.y = e.offsetY - (e.offsetY - S.view.y) * z;
      S.view.scale *= z;
      S.graphLayer = null; S.dirty = true;
    }, { passive: false });
    window.addEventListener("resize", () => { resize(); });
  }

  // ---- loading ----------------------------------------------------------------------
  function plural(n, word) { return n.toLocaleString("en-US") + " " + word + (n === 1 ? "" : "s"); }
  function summary(text) { $("summary").innerHTML = text; }

  function loadRun(data) {
    S.mode = "run";
    S.graph = decodeGraph(data.graph);
    S.zones = decodeZones(data.zones || []);
    S.traffic = decodeTraffic(data.traffic);
    S.occupancy = data.occupancy ? decodeOccupancy(data.occupancy) : null;
    S.basemap = decodeBasemap(data.basemap);
    $("basemap-toggle").hidden = !S.basemap;
    $("title").textContent = data.title || "skylanes viewer";
    summary("<p>" + esc(S.graph.source.split("/").pop()) + ": " + plural(S.traffic.count, "operation") +
      ", " + plural(S.zones.length, "zone") + ", d = " + S.graph.d + " m</p>");
    resize();
    fit();
    setRange(data.t_min, data.t_max);
    setTime(data.t_min);
    S.ready = true;
  }

  /* LiveFeed: the USS's own endpoints. A refresh reads the zones in force, the traffic
   * the caller may see in full (its own operations, with their earlier versions; an
   * authority and an admin: every one), and the occupancy per street (everybody's).
   * The USS's event stream (GET v1/events, Server-Sent Events) says when something
   * changed: it is read with fetch() and its body's reader (a browser's EventSource
   * sends no Authorization header), resumes after the last event seen (Last-Event-ID)
   * when it ends or breaks, and each event of an operation's flight (replanned,
   * diverted, contingent, nonconforming, affected_by_zone) marks that drone and
   * refreshes the traffic at once; new and ended operations refresh it too. The
   * polling goes on, slower while the stream is open. */
  class LiveFeed {
    constructor(key) {
      this.key = key;
      this.follow = true;
      this.interval = 5000; // polling while no stream is open
      this.slowInterval = 30000; // and while one is
      this.lastPoll = 0;
      this.timer = null;
      this.window = 900; // steps ahead of now that the page shows
      this.nowAt = null; // [step, performance.now() when read]
      this.lastEventId = null;
      this.streaming = false;
      this.events = 0; // events read
      this.opened = 0; // streams opened
      this.retryMs = 1000;
      this.marks = new Map(); // operation id -> the mark its latest event gave it
      this.wanted = new Set(); // parts to refresh once the one under way is done
      this.busy = null;
    }
    headers() { return { Authorization: "Bearer " + this.key }; }
    async get(path) {
      const r = await fetch(path, { headers: this.headers(), cache: "no-store" });
      if (!r.ok) {
        let detail = r.statusText;
        try { detail = (await r.json()).detail || detail; } catch (_e) { /* not JSON */ }
        throw new Error(r.status + ": " + detail);
      }
      return r.json();
    }
    nowStep() {
      if (!this.nowAt) return S.t;
      return this.nowAt[0] + (performance.now() - this.nowAt[1]) / 1000 / (S.step_s || 1);
    }
    async start() {
      const g = await (await fetch("v1/view/graph", { cache: "no-store" })).json();
      S.graph = decodeGraph(g);
      resize();
      fit();
      await this.refresh("all");
      this.lastPoll = performance.now();
      this.timer = setInterval(() => {
        const every = this.streaming ? this.slowInterval : this.interval;
        if (performance.now() - this.lastPoll >= every) this.onEvent("all");
      }, 1000);
      S.ready = true;
      S.dirty = true;
      this.listen();
    }
    // refresh a part now ("all", "zones", "operations" or "occupancy"), one at a time
    onEvent(kind) {
      this.wanted.add(kind);
      if (!this.busy) {
        this.busy = (async () => {
          while (this.wanted.size) {
            const parts = this.wanted.has("all") ? ["all"] : [...this.wanted];
            this.wanted.clear();
            for (const part of parts) {
              try { await this.refresh(part); } catch (e) { this.fail(e); }
            }
          }
          this.busy = null;
        })();
      }
      return this.busy;
    }
    // the event stream, read for as long as the page is open
    async listen() {
      for (;;) {
        try {
          const headers = { ...this.headers(), Accept: "text/event-stream" };
          if (this.lastEventId !== null) headers["Last-Event-ID"] = this.lastEventId;
          const r = await fetch("v1/events", { headers, cache: "no-store" });
          if (!r.ok) throw new Error(r.status + ": the event stream: " + r.statusText);
          this.streaming = true;
          this.opened++;
          const reader = r.body.pipeThrough(new TextDecoderStream()).getReader();
          let buffer = "";
          for (;;) {
            const { value, done } = await reader.read();
            if (done) break;
            buffer = (buffer + value).replace(/\r\n?/g, "\n");
            let cut;
            while ((cut = buffer.indexOf("\n\n")) >= 0) {
              this.frame(buffer.slice(0, cut));
              buffer = buffer.slice(cut + 2);
            }
          }
        } catch (e) {
          this.fail(e);
        }
        this.streaming = false;
        await new Promise((ok) => setTimeout(ok, this.retryMs));
      }
    }
    // one server-sent event: its id, kind and data (JSON)
    frame(text) {
      let id = null, kind = "message";
      const data = [];
      for (const line of text.split("\n")) {
        if (!line || line[0] === ":") continue;
        const colon = line.indexOf(":");
        const field = colon < 0 ? line : line.slice(0, colon);
        let value = colon < 0 ? "" : line.slice(colon + 1);
        if (value[0] === " ") value = value.slice(1);
        if (field === "id") id = value;
        else if (field === "event") kind = value;
        else if (field === "data") data.push(value);
        else if (field === "retry" && /^\d+$/.test(value)) this.retryMs = Number(value);
      }
      if (id !== null) this.lastEventId = id;
      if (!data.length) return;
      this.events++;
      let event = null;
      try { event = JSON.parse(data.join("\n")); } catch (_e) { return; }
      const mark = EVENT_MARKS[kind];
      if (mark && event && event.operation) {
        this.marks.set(String(event.operation), mark);
        if (mark === "affected") $("affected-legend").hidden = false;
      }
      if (kind === "ended" && event && event.operation) this.marks.delete(String(event.operation));
      this.onEvent(kind === "affected_by_zone" ? "all" : "operations");
    }
    fail(e) { $("status").textContent = "USS: " + e.message; }
    async refresh(kind) {
      const tr = await this.get("v1/view/traffic");
      S.step_s = tr.step_s;
      S.epoch = tr.epoch;
      this.nowAt = [tr.now, performance.now()];
      const from = tr.now, to = tr.now + this.window;
      if (kind === "all") this.lastPoll = performance.now();
      if (kind === "all" || kind === "operations") {
        const chosen = S.selected >= 0 ? S.traffic.ids[S.selected] : null;
        S.traffic = decodeTraffic(tr.traffic);
        const again = chosen === null ? undefined : S.traffic.index.get(chosen);
        if (again === undefined) select(-1); else select(again); // (its details anew)
      }
      if (kind === "all" || kind === "zones") {
        S.zones = decodeZones((await this.get("v1/view/zones")).zones);
      }
      if (kind === "all" || kind === "occupancy") {
        const interval = Math.max(60, tr.occupancy_interval);
        const o = await this.get("v1/airspace/occupancy?view=streets&interval=" + interval + "&from=" + from + "&to=" + to);
        S.occupancy = occupancyFromService(o);
        S.heatKey = "";
      }
      setRange(from, to);
      if (this.follow) setTime(this.nowStep());
      if (tr.scope === "own" && !this.heatShown) { // the others' traffic: as occupancy only
        this.heatShown = true;
        S.layers.heat = true;
        $("layer-heat").checked = true;
      }
      summary("<p>" + esc(S.graph.source) + " · signed in as " + esc(tr.caller) + " (" + esc(tr.role) +
        "): " + (tr.scope === "all" ? "every operation in full" : "your operations in full, the others as occupancy") +
        " · " + S.traffic.count.toLocaleString("en-US") + " shown, " + plural(S.zones.length, "zone") + "</p>");
      S.dirty = true;
    }
  }

  function startLive() {
    S.mode = "live";
    const form = $("connect");
    form.hidden = false;
    const go = (key) => {
      const feed = new LiveFeed(key);
      S.live = feed;
      feed.start().then(() => { form.hidden = true; setPlaying(true); }).catch((e) => feed.fail(e));
    };
    form.addEventListener("submit", (e) => {
      e.preventDefault();
      const key = $("key").value.trim();
      sessionStorage.setItem("skylanes-key", key);
      go(key);
    });
    const known = sessionStorage.getItem("skylanes-key");
    if (known) { $("key").value = known; go(known); }
  }

  window.skylanesViewer = Object.freeze({
    state() {
      return {
        ready: S.ready, mode: S.mode, t: S.t, step: Math.floor(S.t), tMin: S.tMin, tMax: S.tMax,
        playing: S.playing, speed: S.speed, drawn: S.drawn, counts: { ...S.counts },
        activeZones: S.activeZones.slice(), zones: S.zones.map((z) => z.id),
        basemapAreas: S.basemap ? S.basemap.count : 0,
        operations: S.traffic ? S.traffic.count : 0,
        selected: S.selected < 0 ? null : S.traffic.ids[S.selected],
        frames: S.frames, lastFrameMs: S.lastFrameMs, layers: { ...S.layers },
        // milliseconds from the start of the page's navigation to its first frame drawn
        firstFrameMs: S.firstFrameAt,
        version: S.selected < 0 ? null : S.traffic.version[S.selected],
        live: S.live ? {
          streaming: S.live.streaming, events: S.live.events, lastEventId: S.live.lastEventId,
          opened: S.live.opened,
          marks: Object.fromEntries(S.live.marks),
        } : null,
      };
    },
    // where operation `id` is drawn now (CSS pixels in the canvas), or null
    screenOf(id) {
      for (let j = 0; j < S.drawn; j++) {
        if (S.traffic.ids[S.screenOp[j]] === id) return [S.screen[2 * j], S.screen[2 * j + 1]];
      }
      return null;
    },
    // what the page holds of operation `id`: its version, every version it shows (with
    // the outcome of each), the steps it is marked from, and its latest event's mark
    operation(id) {
      const tr = S.traffic;
      const k = tr ? tr.index.get(id) : undefined;
      if (k === undefined) return null;
      const versions = [];
      for (let j = 0; tr.versions && j < tr.versions.count; j++) {
        if (tr.versions.op[j] === k) versions.push([tr.versions.version[j], tr.versions.outcome[j]]);
      }
      const marks = {};
      for (const m of MARKS) marks[m] = tr.marks[m][k] === NEVER ? null : tr.marks[m][k];
      return { version: tr.version[k], versions, marks, event: liveMark(k) };
    },
    // where the map point (x, y), in metres from the graph's origin, is on the screen
    toScreen(x, y) { return [sx(x), sy(y)]; },
    drawnIds() {
      return Array.from(S.screenOp.subarray(0, S.drawn), (k) => S.traffic.ids[k]);
    },
    // a point inside zone `id` on the screen (the middle of its first blocked piece)
    zonePoint(id) {
      const z = S.zones.find((q) => q.id === id);
      if (!z || !z.pieces.length) return null;
      const p = S.graph.pieces, xy = S.graph.xy, k = z.pieces[0];
      const a = p[2 * k], b = p[2 * k + 1];
      return [sx((xy[2 * a] + xy[2 * b]) / 2), sy((xy[2 * a + 1] + xy[2 * b + 1]) / 2)];
    },
  });

  bindControls();
  const data = JSON.parse($("skylanes-data").textContent);
  if (data) loadRun(data); else startLive();
  requestAnimationFrame(tick);
})();
