// triax dashboard: Server-Sent Events → 3D model (2D canvas, own projection), time plots,
// RMS and health tables. No libraries. Conventions: quaternions [w, x, y, z] body→NED;
// the world frame is NED (x north, y east, z down); angles in the events are degrees.
"use strict";

(() => {
  const PALETTE = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b",
    "#e377c2", "#17becf", "#bcbd22", "#7f7f7f"];
  const PREFERRED = ["ekf_dcm_ext", "ekf_dcm", "ekf_quaternion", "madgwick", "gauss_newton"];
  // what the health table's "problems" cell shows, and its tooltip (the server picks the
  // problem counters: server.py PROBLEM)
  const PROBLEMS_HELP = "Counters of something going wrong (errors, drops, losses, gaps, " +
    "invalid or foreign messages, …), shown when nonzero; 'none' on a healthy run. " +
    "Totals that grow on a healthy run are not problems: e.g. the evaluator's refs_retired " +
    "counts every reference retired after --max-lag, used or not; refs_unused the ones no " +
    "variant used.";
  const RMS_FIELDS = ["roll_deg", "pitch_deg", "yaw_deg", "total_deg", "heading_deg",
    "inclination_deg"];
  // the RMS table's column headers, explained (BROAD's definitions: docs/evaluation.md)
  const RMS_HELP = {
    roll_deg: "roll error: the estimate's Z-Y-X roll minus the reference's, wrapped",
    pitch_deg: "pitch error: the estimate's Z-Y-X pitch minus the reference's",
    yaw_deg: "yaw error: the estimate's Z-Y-X yaw (with the declination) minus the reference's, wrapped",
    total_deg: "total error: the angle of the whole rotation between estimate and reference",
    heading_deg: "heading error: the rotation about the vertical between estimate and " +
      "reference (BROAD's heading)",
    inclination_deg: "inclination error: the tilt error, the angle between the estimate's " +
      "vertical and the reference's (BROAD's inclination)",
  };

  // the claimed-σ columns of both tables (FilterState: a Kalman variant's own covariance)
  const CLAIM_FIELDS = ["heading_deg", "tilt_deg"];
  const CLAIM_HELP = {
    heading_deg: "claimed heading σ: the 1-σ heading error the variant's own covariance " +
      "claims now (– without a covariance, before it runs, or with no magnetometer); set it " +
      "beside the head. RMS it reaches",
    tilt_deg: "claimed tilt σ: the RMS tilt error the variant's own covariance claims now " +
      "(– without a covariance or before it runs); set it beside the incl. RMS it reaches",
  };

  // the agreement table's headers (no reference: each variant against the others' consensus)
  const AGREE_FIELDS = ["roll_deg", "pitch_deg", "yaw_deg", "total_deg"];
  const AGREE_HELP = {
    roll_deg: "roll deviation: this variant's Z-Y-X roll minus the others' consensus's, wrapped",
    pitch_deg: "pitch deviation: this variant's Z-Y-X pitch minus the others' consensus's",
    yaw_deg: "yaw deviation: this variant's Z-Y-X yaw minus the others' consensus's, wrapped",
    total_deg: "total deviation: the angle of the whole rotation between this variant and the " +
      "chordal mean of the other variants, at the same IMU sample",
    run_total_deg: "total deviation over the whole run",
    n_run: "IMU samples (input_seq) this variant was compared at, with at least one other",
    missing: "IMU samples the other variants estimated and this one did not (lost, or late)",
  };

  // Every name in the page comes from the bus and is hostile until shown: tables keyed by it
  // have no prototype ("__proto__" is just a name), and it reaches the page only as text
  // (textContent, DOM properties) — never as markup.
  const dict = () => Object.create(null);
  const S = {
    config: { rate_hz: 25, history_s: 30, health_silent_s: 3, rig: "" }, magcal: null,
    variants: [], colors: dict(), hidden: dict(), refHidden: false, selected: null,
    att: dict(), ref: [], stats: dict(), claims: dict(), health: dict(), healthSeen: dict(),
    consensus: null, agreeUpdates: 0,
    connected: false, lastData: 0, dropped: 0, updates: 0, rmsUpdates: 0,
    tNow: null,
  };
  const $ = (id) => document.getElementById(id);
  // <tag class=cls>children…</tag>; strings become text nodes
  function el(tag, cls, ...children) {
    const e = document.createElement(tag);
    if (cls) e.className = cls;
    e.append(...children);
    return e;
  }
  function swatch(color) {
    const i = el("i");
    i.style.background = color;
    return i;
  }
  const STATES = new Set(["running", "starting", "connecting", "waiting", "idle", "stalled",
    "no-frames", "silent", "disconnected", "stopped", "error"]); // the styled ones

  // ---- quaternion math -----------------------------------------------------------------
  function quatToMat(q) { // body→NED rotation matrix, rows
    let [w, x, y, z] = q;
    const n = Math.hypot(w, x, y, z) || 1;
    w /= n; x /= n; y /= n; z /= n;
    return [
      [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
      [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
      [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ];
  }
  const mul = (m, v) => [m[0][0] * v[0] + m[0][1] * v[1] + m[0][2] * v[2],
    m[1][0] * v[0] + m[1][1] * v[1] + m[1][2] * v[2],
    m[2][0] * v[0] + m[2][1] * v[1] + m[2][2] * v[2]];
  const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
  const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
  const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
    a[0] * b[1] - a[1] * b[0]];
  const norm = (a) => { const n = Math.hypot(...a) || 1; return [a[0] / n, a[1] / n, a[2] / n]; };

  // ---- camera: NED world, viewed from south-east and above, "up" on screen = −z (up) -----
  const CAM0 = { az: 135, el: 28, dist: 6.6 }; // az from north towards east, degrees
  const cam = { ...CAM0 };
  const model = $("model");
  const mctx = model.getContext("2d");

  function camera() {
    const az = cam.az * Math.PI / 180, el = cam.el * Math.PI / 180;
    const pos = [cam.dist * Math.cos(el) * Math.cos(az), cam.dist * Math.cos(el) * Math.sin(az),
      -cam.dist * Math.sin(el)];
    const f = norm(sub([0, 0, 0.3], pos));
    const r = norm(cross(f, [0, 0, -1]));
    const u = cross(r, f);
    return { pos, f, r, u };
  }

  // world (NED) point → [screen x, screen y, depth] in CSS pixels of the model canvas
  function project(p, c = camera()) {
    const d = sub(p, c.pos);
    const z = dot(d, c.f);
    const W = model.clientWidth || 460, H = model.clientHeight || 380;
    const fpx = 0.95 * Math.min(W, H) * 2.0;
    const k = fpx / Math.max(z, 0.1);
    return [W / 2 + k * dot(d, c.r) * 0.5, H / 2 - k * dot(d, c.u) * 0.5, z];
  }

  // The IMU as a box (body axes), and its faces with outward normals.
  const HX = 1.3, HY = 0.9, HZ = 0.4, AXIS_LEN = 2.0;
  const VERTS = [];
  for (const sx of [-1, 1]) for (const sy of [-1, 1]) for (const sz of [-1, 1]) {
    VERTS.push([sx * HX, sy * HY, sz * HZ]);
  }
  const vi = (sx, sy, sz) => ((sx > 0) << 2) | ((sy > 0) << 1) | (sz > 0);
  const FACES = [
    { n: [1, 0, 0], v: [vi(1, -1, -1), vi(1, 1, -1), vi(1, 1, 1), vi(1, -1, 1)], c: [242, 196, 196] },
    { n: [-1, 0, 0], v: [vi(-1, -1, -1), vi(-1, -1, 1), vi(-1, 1, 1), vi(-1, 1, -1)], c: [205, 210, 220] },
    { n: [0, 1, 0], v: [vi(-1, 1, -1), vi(-1, 1, 1), vi(1, 1, 1), vi(1, 1, -1)], c: [196, 232, 196] },
    { n: [0, -1, 0], v: [vi(-1, -1, -1), vi(1, -1, -1), vi(1, -1, 1), vi(-1, -1, 1)], c: [205, 210, 220] },
    { n: [0, 0, 1], v: [vi(-1, -1, 1), vi(1, -1, 1), vi(1, 1, 1), vi(-1, 1, 1)], c: [190, 208, 245] },
    { n: [0, 0, -1], v: [vi(-1, -1, -1), vi(-1, 1, -1), vi(1, 1, -1), vi(1, -1, -1)], c: [214, 219, 230] },
  ];
  const EDGES = [];
  for (let a = 0; a < 8; a++) for (let b = a + 1; b < 8; b++) {
    const d = a ^ b; if (d === 1 || d === 2 || d === 4) EDGES.push([a, b]);
  }
  const AXES = [
    { v: [1, 0, 0], face: HX, color: "#d62728", label: "x" },
    { v: [0, 1, 0], face: HY, color: "#2ca02c", label: "y" },
    { v: [0, 0, 1], face: HZ, color: "#1f5fd6", label: "z" },
  ];
  const LIGHT = norm([-0.4, 0.5, -1.0]); // towards the light: above, a little south-east

  function arrow(ctx, a, b, color, width, label) {
    ctx.strokeStyle = color; ctx.fillStyle = color; ctx.lineWidth = width;
    ctx.beginPath(); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); ctx.stroke();
    const ang = Math.atan2(b[1] - a[1], b[0] - a[0]), h = 4 + 2.5 * width;
    ctx.beginPath(); ctx.moveTo(b[0], b[1]);
    ctx.lineTo(b[0] - h * Math.cos(ang - 0.4), b[1] - h * Math.sin(ang - 0.4));
    ctx.lineTo(b[0] - h * Math.cos(ang + 0.4), b[1] - h * Math.sin(ang + 0.4));
    ctx.closePath(); ctx.fill();
    if (label) {
      ctx.font = "bold 14px system-ui, sans-serif";
      ctx.fillText(label, b[0] + 6 * Math.cos(ang) - 4, b[1] + 8 * Math.sin(ang) + 5);
    }
  }

  function drawGround(ctx, c) {
    const zg = 1.6, ext = 3.0;
    ctx.lineWidth = 1; ctx.strokeStyle = "#cfd5e0";
    for (let i = -ext; i <= ext + 1e-9; i += 0.5) {
      let a = project([i, -ext, zg], c), b = project([i, ext, zg], c);
      ctx.beginPath(); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); ctx.stroke();
      a = project([-ext, i, zg], c); b = project([ext, i, zg], c);
      ctx.beginPath(); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); ctx.stroke();
    }
    ctx.font = "bold 13px system-ui, sans-serif"; ctx.fillStyle = "#5b6478";
    for (const [p, t] of [[[ext + 0.5, 0, zg], "N"], [[-ext - 0.5, 0, zg], "S"],
      [[0, ext + 0.5, zg], "E"], [[0, -ext - 0.5, zg], "W"]]) {
      const s = project(p, c); ctx.fillText(t, s[0] - 4, s[1] + 4);
    }
    // world NED triad at the south-west corner of the grid
    const o = [-ext, -ext, zg], so = project(o, c);
    arrow(ctx, so, project([-ext + 1, -ext, zg], c), "#8a93a6", 1.5, "N");
    arrow(ctx, so, project([-ext, -ext + 1, zg], c), "#8a93a6", 1.5, "E");
    arrow(ctx, so, project([-ext, -ext, zg + 1], c), "#8a93a6", 1.5, "D");
    // plumb line from the box centre down to the grid
    const a = project([0, 0, 0], c), b = project([0, 0, zg], c);
    ctx.setLineDash([3, 3]); ctx.strokeStyle = "#aab2c5";
    ctx.beginPath(); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); ctx.stroke();
    ctx.setLineDash([]);
  }

  function drawBox(ctx, c, q) {
    const R = quatToMat(q);
    const pts = VERTS.map((v) => project(mul(R, v), c));
    const visible = FACES.map((fc) => {
      const nW = mul(R, fc.n);
      const centre = mul(R, fc.n.map((s, i) => s * [HX, HY, HZ][i]));
      return dot(nW, sub(c.pos, centre)) > 0;
    });
    const axisFront = AXES.map((ax, i) => visible[2 * i]);
    const drawAxis = (ax) => {
      const a = project(mul(R, ax.v.map((s) => s * ax.face)), c);
      const b = project(mul(R, ax.v.map((s) => s * AXIS_LEN)), c);
      arrow(ctx, a, b, ax.color, 3, ax.label);
    };
    AXES.forEach((ax, i) => { if (!axisFront[i]) drawAxis(ax); });
    FACES.forEach((fc, i) => {
      if (!visible[i]) return;
      const nW = mul(R, fc.n);
      const shade = 0.62 + 0.38 * Math.max(0, dot(nW, LIGHT));
      ctx.fillStyle = `rgb(${fc.c.map((x) => Math.round(x * shade)).join(",")})`;
      ctx.strokeStyle = "#4a5366"; ctx.lineWidth = 1.5;
      ctx.beginPath();
      fc.v.forEach((k, j) => (j ? ctx.lineTo(pts[k][0], pts[k][1]) : ctx.moveTo(pts[k][0], pts[k][1])));
      ctx.closePath(); ctx.fill(); ctx.stroke();
    });
    AXES.forEach((ax, i) => { if (axisFront[i]) drawAxis(ax); });
  }

  function drawGhost(ctx, c, q) {
    const R = quatToMat(q);
    const pts = VERTS.map((v) => project(mul(R, v), c));
    ctx.save();
    ctx.globalAlpha = 0.75; ctx.setLineDash([5, 4]); ctx.lineWidth = 1.5; ctx.strokeStyle = "#222";
    for (const [a, b] of EDGES) {
      ctx.beginPath(); ctx.moveTo(pts[a][0], pts[a][1]); ctx.lineTo(pts[b][0], pts[b][1]); ctx.stroke();
    }
    ctx.setLineDash([2, 3]); ctx.lineWidth = 1.5;
    for (const ax of AXES) {
      const a = project([0, 0, 0], c), b = project(mul(R, ax.v.map((s) => s * AXIS_LEN)), c);
      ctx.strokeStyle = ax.color;
      ctx.beginPath(); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); ctx.stroke();
    }
    ctx.restore();
  }

  function fitCanvas(cv) {
    const dpr = window.devicePixelRatio || 1;
    const w = Math.round(cv.clientWidth * dpr), h = Math.round(cv.clientHeight * dpr);
    if (cv.width !== w || cv.height !== h) { cv.width = w; cv.height = h; }
    const ctx = cv.getContext("2d");
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    return ctx;
  }

  function drawModel() {
    const ctx = fitCanvas(model);
    const W = model.clientWidth, H = model.clientHeight;
    ctx.clearRect(0, 0, W, H);
    const c = camera();
    drawGround(ctx, c);
    const est = S.selected && S.att[S.selected] && S.att[S.selected].at(-1);
    const ref = S.ref.at(-1);
    if (est && est.q.every(Number.isFinite)) drawBox(ctx, c, est.q);
    if (ref && ref.q.every(Number.isFinite)) drawGhost(ctx, c, ref.q);
    if (!est && !ref) {
      ctx.fillStyle = "#6b7385"; ctx.font = "italic 16px system-ui, sans-serif";
      ctx.textAlign = "center"; ctx.fillText("waiting for data", W / 2, H / 2 - 40);
      ctx.textAlign = "left";
    }
    ctx.fillStyle = "#6b7385"; ctx.font = "11px system-ui, sans-serif";
    ctx.fillText(`view from az ${Math.round(cam.az)}° (from N), el ${Math.round(cam.el)}° · NED, z down`, 8, H - 8);
    model.dataset.quat = est ? est.q.join(",") : "";
    model.dataset.refQuat = ref ? ref.q.join(",") : "";
    model.dataset.variant = S.selected || "";
    model.dataset.updates = String(S.updates);
  }

  // drag to turn the view, double-click to reset
  let drag = null;
  model.addEventListener("pointerdown", (e) => { drag = [e.clientX, e.clientY]; model.setPointerCapture(e.pointerId); });
  model.addEventListener("pointermove", (e) => {
    if (!drag) return;
    cam.az -= (e.clientX - drag[0]) * 0.4;
    cam.el = Math.max(-80, Math.min(85, cam.el + (e.clientY - drag[1]) * 0.4));
    drag = [e.clientX, e.clientY];
  });
  model.addEventListener("pointerup", () => { drag = null; });
  model.addEventListener("dblclick", () => Object.assign(cam, CAM0));

  // ---- time plots ----------------------------------------------------------------------
  const plots = [...document.querySelectorAll("canvas.plot")];

  function niceStep(span, n) {
    const raw = span / n, p = Math.pow(10, Math.floor(Math.log10(raw)));
    for (const m of [1, 2, 5, 10]) if (m * p >= raw) return m * p;
    return 10 * p;
  }

  function seriesList(kind, axis) {
    const out = [];
    for (const v of S.variants) {
      if (S.hidden[v]) continue;
      out.push({ pts: S.att[v] || [], get: (p) => (p[kind] ? p[kind][axis] : null), color: S.colors[v], dash: [] });
    }
    if (kind === "e" && !S.refHidden) {
      out.push({ pts: S.ref, get: (p) => p.e[axis], color: "#111", dash: [6, 4], width: 1.6 });
    }
    return out;
  }

  // Where a series has no samples for longer than a few of its sample periods (its median
  // spacing), the line breaks: nothing is drawn across a gap. Not under GAP_MIN_S: the shown
  // points are picked by arrival time, so a late batch (a loaded machine) spaces them unevenly.
  const GAP_PERIODS = 4, GAP_MIN_S = 1.0;
  const gapMemo = new WeakMap(); // series → [length, last t, threshold]: once per change
  function gapAfter(pts) {
    const m = gapMemo.get(pts), last = pts.length ? pts.at(-1).t : null;
    if (m && m[0] === pts.length && m[1] === last) return m[2];
    const g = medianGap(pts);
    gapMemo.set(pts, [pts.length, last, g]);
    return g;
  }
  function medianGap(pts) {
    const dts = [];
    for (let i = 1; i < pts.length; i++) { const d = pts[i].t - pts[i - 1].t; if (d > 0) dts.push(d); }
    if (dts.length < 3) return Infinity;
    dts.sort((a, b) => a - b);
    return Math.max(GAP_MIN_S, GAP_PERIODS * dts[Math.floor(dts.length / 2)]);
  }

  function drawPlot(cv) {
    const ctx = fitCanvas(cv);
    const W = cv.clientWidth, H = cv.clientHeight;
    const kind = cv.dataset.kind, axis = Number(cv.dataset.axis);
    const L = 44, Rm = 8, T = 16, B = 20, pw = W - L - Rm, ph = H - T - B;
    ctx.clearRect(0, 0, W, H);
    ctx.fillStyle = "#fff"; ctx.fillRect(0, 0, W, H);
    const span = S.config.history_s, t1 = S.tNow, t0 = t1 === null ? 0 : t1 - span;
    const list = seriesList(kind, axis);
    let lo = Infinity, hi = -Infinity;
    if (t1 !== null) for (const s of list) for (const p of s.pts) {
      if (p.t < t0) continue; const y = s.get(p);
      if (y !== null && Number.isFinite(y)) { lo = Math.min(lo, y); hi = Math.max(hi, y); }
    }
    const minSpan = kind === "e" ? 10 : 2;
    if (!Number.isFinite(lo)) { lo = -minSpan / 2; hi = minSpan / 2; }
    if (kind === "err") { const m = Math.max(Math.abs(lo), Math.abs(hi)); lo = -m; hi = m; }
    if (hi - lo < minSpan) { const mid = (hi + lo) / 2; lo = mid - minSpan / 2; hi = mid + minSpan / 2; }
    const pad = 0.08 * (hi - lo); lo -= pad; hi += pad;
    const lim = axis === 1 && kind === "e" ? 95 : 185; lo = Math.max(lo, -lim); hi = Math.min(hi, lim);
    const X = (t) => L + (t - t0) / span * pw, Y = (v) => T + (hi - v) / (hi - lo) * ph;
    // grid and axes
    ctx.font = "10px system-ui, sans-serif"; ctx.strokeStyle = "#e6e9ef"; ctx.fillStyle = "#4a5366";
    ctx.lineWidth = 1;
    const ys = niceStep(hi - lo, 5);
    ctx.textAlign = "right";
    for (let v = Math.ceil(lo / ys) * ys; v <= hi; v += ys) {
      const y = Y(v); ctx.beginPath(); ctx.moveTo(L, y); ctx.lineTo(L + pw, y); ctx.stroke();
      ctx.fillText(String(Math.round(v * 100) / 100), L - 4, y + 3);
    }
    ctx.textAlign = "center";
    for (let s = 0; s <= span + 1e-9; s += niceStep(span, 6)) {
      const x = L + pw - s / span * pw;
      ctx.beginPath(); ctx.moveTo(x, T); ctx.lineTo(x, T + ph); ctx.stroke();
      ctx.fillText(s === 0 ? "now" : `−${s} s`, x, T + ph + 13);
    }
    ctx.textAlign = "left";
    ctx.strokeStyle = "#9aa3b5"; ctx.strokeRect(L, T, pw, ph);
    if (kind === "err" && lo < 0 && hi > 0) {
      ctx.strokeStyle = "#9aa3b5"; ctx.beginPath(); ctx.moveTo(L, Y(0)); ctx.lineTo(L + pw, Y(0)); ctx.stroke();
    }
    ctx.fillStyle = "#1d2330"; ctx.font = "bold 11px system-ui, sans-serif";
    ctx.fillText(cv.dataset.title, L + 2, 11);
    // series
    ctx.save(); ctx.beginPath(); ctx.rect(L, T, pw, ph); ctx.clip();
    let gaps = 0;
    for (const s of list) {
      ctx.strokeStyle = s.color; ctx.lineWidth = s.width || 1.4; ctx.setLineDash(s.dash);
      ctx.beginPath();
      const maxDt = gapAfter(s.pts);
      let prev = null, tPrev = null;
      for (const p of s.pts) {
        if (p.t < t0 - 1) continue;
        const y = s.get(p);
        if (y === null || !Number.isFinite(y)) { prev = null; continue; }
        const gap = tPrev !== null && p.t - tPrev > maxDt;
        if (gap && p.t >= t0) gaps++;
        // a jump of more than 180° is the ±180° wrap: break the line there too
        if (prev === null || gap || Math.abs(y - prev) > 180) ctx.moveTo(X(p.t), Y(y));
        else ctx.lineTo(X(p.t), Y(y));
        prev = y; tPrev = p.t;
      }
      ctx.stroke();
    }
    ctx.restore();
    cv.dataset.gaps = String(gaps); // lines broken at missing samples (for tests)
    if (t1 === null) {
      ctx.fillStyle = "#6b7385"; ctx.font = "italic 12px system-ui, sans-serif"; ctx.textAlign = "center";
      ctx.fillText("waiting for data", L + pw / 2, T + ph / 2 + 4); ctx.textAlign = "left";
    }
  }

  function buildLegend() {
    const box = $("legend");
    if (!S.variants.length && !S.ref.length) {
      box.replaceChildren(el("span", "waiting-text", "waiting for data")); return;
    }
    const entry = (label, mark, hidden, toggle) => {
      const s = el("span", hidden ? "off" : "", mark, label);
      s.title = "click to hide/show";
      s.onclick = () => { toggle(); buildLegend(); };
      return s;
    };
    box.replaceChildren(
      ...S.variants.map((v) => {
        const s = entry(v, swatch(S.colors[v]), S.hidden[v], () => { S.hidden[v] = !S.hidden[v]; });
        s.dataset.key = v;
        return s;
      }),
      entry("reference", el("i", "ref"), S.refHidden, () => { S.refHidden = !S.refHidden; }));
  }

  // ---- tables --------------------------------------------------------------------------
  const fmt = (x, nd = 2) => (x === null || x === undefined || !Number.isFinite(x) ? "–" : x.toFixed(nd));

  function emptyRow(cols) {
    const td = el("td", "", "waiting for data");
    td.colSpan = cols;
    return el("tr", "empty", td);
  }

  // No reference (nothing scores the variants, the consensus event has two or more to
  // compare): the agreement table in place of the RMS table. With any statistics, the RMS
  // table as ever; with one variant alone, its line saying there is no reference.
  function agreementMode() {
    return !Object.keys(S.stats).length && S.consensus !== null &&
      Object.keys(S.consensus.variants).length > 1;
  }

  function renderRms() {
    const agree = agreementMode();
    $("scored").hidden = agree; $("agree").hidden = !agree;
    $("rms-title").textContent = agree ? "Agreement between variants" : "RMS error per variant";
    $("rms-sub").textContent = agree ? "degrees, no reference" : "degrees (thesis table 4.2)";
    if (agree) { renderAgreement(); return; }
    const tb = $("rms").tBodies[0];
    const names = [...new Set([...S.variants, ...Object.keys(S.stats)])].sort(
      (a, b) => S.variants.indexOf(a) - S.variants.indexOf(b));
    if (!Object.keys(S.stats).length) { tb.replaceChildren(emptyRow(15)); renderLeader([], 0); return; }
    const best = dict();
    for (const part of ["run", "window"]) for (const f of RMS_FIELDS) {
      let m = Infinity;
      for (const v of names) { const x = S.stats[v] && S.stats[v][part] && S.stats[v][part][f]; if (Number.isFinite(x)) m = Math.min(m, x); }
      best[`${part}.${f}`] = m;
    }
    let nRun = 0, winS = 0;
    const rows = names.map((v) => {
      const st = S.stats[v];
      const tr = el("tr", v === S.selected ? "selected" : "",
        el("td", "", swatch(S.colors[v] || "#999"), v));
      tr.dataset.variant = v;
      for (const part of ["run", "window"]) for (const f of RMS_FIELDS) {
        const x = st && st[part] ? st[part][f] : null;
        const key = `${part}.${f}`;
        const td = el("td", Number.isFinite(x) && x === best[key] && names.length > 1 ? "best" : "",
          fmt(x));
        td.dataset.field = key;
        tr.append(td);
      }
      tr.append(...claimCells(v));
      if (st) { nRun = Math.max(nRun, st.n_run || 0); winS = st.window_s || winS; }
      tr.onclick = () => { S.userSelected = true; select(v); };
      return tr;
    });
    tb.replaceChildren(...rows);
    $("run-n").textContent = nRun ? `(n = ${nRun})` : "";
    $("win-s").textContent = winS ? `(last ${winS} s)` : "";
    renderLeader(names, winS);
    $("rms").dataset.updates = String(S.rmsUpdates);
  }

  const count = (x) => (Number.isFinite(x) ? String(x) : "–");

  // the σ the variant's covariance claims (its latest FilterState), one cell per field
  function claimCells(v) {
    const c = S.claims[v];
    return CLAIM_FIELDS.map((f) => {
      const x = c && c.phase === "running" ? c[f] : null;
      const td = el("td", "claim", fmt(x));
      td.dataset.claim = f;
      return td;
    });
  }

  function renderAgreement() {
    const C = S.consensus, vs = C.variants;
    const names = Object.keys(vs).sort((a, b) => {
      const ia = S.variants.indexOf(a), ib = S.variants.indexOf(b);
      return (ia < 0 ? 1e9 : ia) - (ib < 0 ? 1e9 : ib) || (a < b ? -1 : a > b ? 1 : 0);
    });
    const apart = typeof C.worst === "string" && C.worst in vs && names.length > 1 ? C.worst : null;
    const rows = names.map((v) => {
      const x = vs[v] || {};
      const tr = el("tr", v === S.selected ? "selected" : "",
        el("td", "", swatch(S.colors[v] || "#999"), v));
      tr.dataset.variant = v;
      for (const f of AGREE_FIELDS) {
        const td = el("td", f === "total_deg" && v === apart ? "apart" : "", fmt(x[f]));
        td.dataset.field = f;
        tr.append(td);
      }
      for (const [f, text] of [["run_total_deg", fmt(x.run_total_deg)], ["n_run", count(x.n_run)],
        ["missing", count(x.missing)]]) {
        const td = el("td", "", text);
        td.dataset.field = f;
        tr.append(td);
      }
      tr.append(...claimCells(v));
      tr.onclick = () => { S.userSelected = true; select(v); };
      return tr;
    });
    $("agreement").tBodies[0].replaceChildren(...rows);
    const win = Number.isFinite(C.window_s) ? C.window_s : null;
    $("agree-win").textContent = win ? `(last ${win} s)` : "";
    const box = $("agree-spread");
    if (Number.isFinite(C.spread_deg)) {
      const parts = [`spread across the variants: ${fmt(C.spread_deg)}° RMS` +
        (win ? ` over the last ${win} s` : "")];
      if (apart) parts.push(`; furthest from the others: `, el("b", "", apart),
        `, ${fmt(vs[apart].total_deg)}° from their consensus`);
      box.replaceChildren(...parts);
    } else {
      box.textContent = "waiting for two variants' estimates of the same IMU samples";
    }
    box.dataset.spread = Number.isFinite(C.spread_deg) ? String(C.spread_deg) : "";
    box.dataset.apart = apart || "";
    $("agreement").dataset.updates = String(S.agreeUpdates);
  }

  // Which variant leads and by how much: the lowest total RMS over the window (the run's
  // when no variant has a window yet), against the next best.
  function leader(names, winS) {
    const part = names.some((v) => S.stats[v] && S.stats[v].window) ? "window" : "run";
    const ranked = names.map((v) => [v, S.stats[v] && S.stats[v][part] && S.stats[v][part].total_deg])
      .filter(([, x]) => Number.isFinite(x)).sort((a, b) => a[1] - b[1]);
    if (!ranked.length) return null;
    const over = part === "window" && winS ? `over the last ${winS} s` : "over the run";
    const [v, x] = ranked[0];
    const out = { variant: v, total: x, over, next: null, ratio: null };
    if (ranked.length > 1) { out.next = ranked[1][0]; out.ratio = x > 0 ? ranked[1][1] / x : Infinity; }
    return out;
  }

  function renderLeader(names, winS) {
    const box = $("leader"), L = leader(names, winS);
    if (!L) {
      box.textContent = S.variants.length && !S.ref.length ?
        "no reference on the bus: the attitudes are shown, but there is nothing to score them against" :
        "waiting for the evaluator's statistics";
      box.dataset.variant = "";
      return;
    }
    const ratio = (r) => (!Number.isFinite(r) ? "∞" : r < 1.1 ? r.toFixed(2) : r.toFixed(1));
    box.replaceChildren(el("b", "", L.variant), ` leads: total ${fmt(L.total)}° RMS ${L.over}` +
      (L.next === null ? " (the only variant scored)" :
        `, ${ratio(L.ratio)}× better than the next, ${L.next}`));
    box.dataset.variant = L.variant;
    box.dataset.next = L.next || "";
    box.dataset.ratio = L.ratio === null ? "" : String(L.ratio);
  }

  // the magnetometer calibration: what it waits for now, and why the last fit was refused
  function magcalText(m) {
    const cov = `${fmt(m.coverage_pct, 0)} % of the sphere of directions seen`;
    const refused = m.refusals ? `${m.refusals} fit${m.refusals === 1 ? "" : "s"} refused so far` : "";
    if (m.state === "collecting") {
      let text;
      if (!(m.coverage_pct >= m.min_coverage_pct)) {
        text = `collecting: ${cov}; a fit is tried from ${fmt(m.min_coverage_pct, 0)} %: ` +
          "keep turning the sensor through new orientations";
      } else if (m.refusals && m.last_refusal) {
        text = `collecting: ${cov}, enough to try a fit, but the last one was refused: ` +
          `${m.last_refusal}`;
      } else {
        text = `collecting: ${cov}, enough to try a fit: fitting every few seconds`;
      }
      if (m.refusals) text += ` (${refused})`;
      return [text, "collecting"];
    }
    if (m.state === "applied") {
      return [`${m.mode === "auto" ? `calibrated (fit ${m.fits}, refining)` : "calibrated from a file"}: ` +
        `residual ${fmt(m.residual_mgauss, 2)} mG, field ${fmt(m.field_gauss, 3)} G, ` +
        `offset ${(m.offset_mgauss || []).map((v) => fmt(v, 1)).join(" / ")} mG`, "applied"];
    }
    return ["raw (no calibration: ingest --mag-cal off)", "off"];
  }

  function renderMagcal() {
    const m = S.magcal, box = $("magcal");
    if (!m) return;
    const [text, cls] = magcalText(m);
    box.replaceChildren(el("b", "", "magnetometer "), el("span", cls, text));
    box.title = "hard and soft iron, fitted while the sensor turns (ingest --mag-cal auto); " +
      `${m.n_points} samples held` + (m.refusals && m.last_refusal ?
      `; ${m.refusals} fit(s) refused, the last: ${m.last_refusal}` : "");
    box.dataset.state = String(m.state);
  }

  function ago(s) { return s < 1 ? "now" : s < 60 ? `${s.toFixed(0)} s ago` : `${(s / 60).toFixed(0)} min ago`; }

  function renderHealth() {
    const tb = $("health").tBodies[0];
    const names = Object.keys(S.health).sort();
    if (!names.length) { tb.replaceChildren(emptyRow(7)); return; }
    const now = performance.now();
    tb.replaceChildren(...names.map((n) => {
      const h = S.health[n];
      const age = (now - S.healthSeen[n]) / 1000;
      const silent = age > S.config.health_silent_s;
      const rates = Object.entries(h.rates_hz || {}).map(([k, v]) => `${k} ${fmt(v, 1)}`).join(", ");
      const all = Object.entries(h.counters || {});
      const problems = Object.entries(h.problems || {}).map(([k, v]) => `${k} ${v}`).join(", ");
      const state = el("td", "state", silent ? `silent (${h.state})` : String(h.state));
      const cls = silent ? "silent" : String(h.state);
      if (STATES.has(cls)) state.classList.add(cls);
      const errors = el("td", problems ? "small problem" : "small", problems || "none");
      errors.title = `${PROBLEMS_HELP}\n\nAll counters of ${n}:\n` +
        all.map(([k, v]) => `${k} ${v}`).join("\n");
      const seen = el("td", "nowrap", ago(age));
      seen.dataset.k = "seen";
      const tr = el("tr", "", el("td", "", n), state, el("td", "small", rates || "–"), errors,
        el("td", "small", h.last_error ? String(h.last_error) : "–"),
        el("td", "nowrap", `${fmt(h.uptime_s, 0)} s`), seen);
      tr.dataset.service = n;
      return tr;
    }));
  }

  function renderReadout() {
    const est = S.selected && S.att[S.selected] && S.att[S.selected].at(-1);
    const ref = S.ref.at(-1);
    const cells = $("readout").querySelectorAll("td");
    const val = { e: est ? est.e : [], r: ref ? ref.e : [], d: est && est.err ? est.err : [] };
    for (const td of cells) { const k = td.dataset.k; td.textContent = fmt(val[k[0]][Number(k[1])], 2); }
    $("readout-name").textContent = S.selected || "estimate";
    $("model-variant").textContent = S.selected || "–";
  }

  for (const th of document.querySelectorAll("#rms th[data-f]")) th.title = RMS_HELP[th.dataset.f];
  for (const th of document.querySelectorAll("#agreement th[data-f]")) th.title = AGREE_HELP[th.dataset.f];
  for (const th of document.querySelectorAll("th[data-c]")) th.title = CLAIM_HELP[th.dataset.c];

  // ---- state updates -------------------------------------------------------------------
  function colorOf(v) {
    if (!S.colors[v]) {
      const i = PREFERRED.indexOf(v);
      const used = new Set(Object.values(S.colors));
      S.colors[v] = i >= 0 && !used.has(PALETTE[i]) ? PALETTE[i] : PALETTE.find((c) => !used.has(c)) || "#555";
    }
    return S.colors[v];
  }

  function addVariant(v) {
    if (S.variants.includes(v)) return;
    S.variants.push(v); S.variants.sort();
    colorOf(v);
    dirtyTables = true;
    const sel = $("variant");
    sel.disabled = false;
    sel.replaceChildren(...S.variants.map((x) => new Option(x, x)));
    if (!S.userSelected) { // until someone picks one: the thesis's best variant if present
      S.selected = PREFERRED.find((p) => S.variants.includes(p)) || S.variants[0];
    }
    sel.value = S.selected;
    buildLegend();
  }

  function select(v) {
    if (!S.variants.includes(v)) return;
    S.selected = v; $("variant").value = v;
    renderRms(); renderReadout();
  }
  $("variant").addEventListener("change", (e) => { S.userSelected = true; select(e.target.value); });

  function trim(arr) {
    if (S.tNow === null) return;
    const cut = S.tNow - S.config.history_s - 2;
    let i = 0; while (i < arr.length && arr[i].t < cut) i++;
    if (i) arr.splice(0, i);
  }

  function pushPoint(arr, p) {
    if (p.t === null) return;
    if (arr.length && p.t < arr.at(-1).t - 1) arr.length = 0; // device clock went back
    arr.push(p);
    if (S.tNow === null || p.t > S.tNow || p.t < S.tNow - 5) S.tNow = p.t;
    trim(arr);
  }

  function onAtt(p) {
    addVariant(p.v);
    pushPoint(S.att[p.v] || (S.att[p.v] = []), p);
    if (p.v === S.selected) S.updates++;
    S.lastData = performance.now();
  }
  function onRef(p) { pushPoint(S.ref, p); S.lastData = performance.now(); if (S.ref.length === 1) buildLegend(); }
  function onStats(s) { addVariant(s.v); S.stats[s.v] = s; S.rmsUpdates++; dirtyTables = true; }
  function onClaim(c) { S.claims[c.v] = c; dirtyTables = true; }
  function onMagcal(m) { S.magcal = m; renderMagcal(); }
  function onConsensus(c) { // the unscored variants' agreement (server: consensus.py)
    if (!c || typeof c !== "object" || !c.variants || typeof c.variants !== "object") {
      S.consensus = null;
    } else {
      const variants = dict();
      for (const [v, x] of Object.entries(c.variants)) if (x && typeof x === "object") variants[v] = x;
      S.consensus = { ...c, variants };
    }
    S.agreeUpdates++; dirtyTables = true;
  }
  function onForget(f) { // the server dropped a name to stay bounded: so does the page
    if (f.variant !== undefined) {
      const v = f.variant;
      S.variants = S.variants.filter((x) => x !== v);
      delete S.att[v]; delete S.stats[v]; delete S.claims[v]; delete S.colors[v];
      if (S.consensus) delete S.consensus.variants[v];
      if (S.selected === v) S.selected = PREFERRED.find((p) => S.variants.includes(p)) || S.variants[0] || null;
      $("variant").replaceChildren(...S.variants.map((x) => new Option(x, x)));
      if (S.selected) $("variant").value = S.selected;
      buildLegend();
    }
    if (f.service !== undefined) { delete S.health[f.service]; delete S.healthSeen[f.service]; }
    dirtyTables = true;
  }
  function onHealth(h) {
    S.health[h.service] = h; S.healthSeen[h.service] = performance.now() - 1000 * (h.age_s || 0);
    dirtyTables = true;
  }

  function applySnapshot(snap) {
    Object.assign(S.config, snap.config || {});
    $("rig").textContent = `rig ${S.config.rig}`;
    $("rate").textContent = String(S.config.rate_hz);
    $("plot-span").textContent = `last ${S.config.history_s} s`;
    S.att = dict(); S.ref = []; S.stats = dict(); S.claims = dict(); S.health = dict();
    S.tNow = null;
    for (const v of snap.variants || []) addVariant(v);
    for (const [v, pts] of Object.entries(snap.attitude || {})) for (const p of pts) onAtt(p);
    for (const p of snap.reference || []) onRef(p);
    for (const s of Object.values(snap.stats || {})) onStats(s);
    for (const c of Object.values(snap.claims || {})) onClaim(c);
    for (const h of Object.values(snap.health || {})) onHealth(h);
    if (snap.magcal) onMagcal(snap.magcal);
    onConsensus(snap.consensus || null);
    buildLegend();
  }

  function updateStatus() {
    const st = $("status");
    let state, text;
    const age = (performance.now() - S.lastData) / 1000;
    if (!S.connected) { state = "disconnected"; text = "disconnected — retrying"; }
    else if (!S.lastData) { state = "waiting"; text = "waiting for data"; }
    else if (age > 2) { state = "stale"; text = `no data for ${age.toFixed(0)} s`; }
    else { state = "live"; text = "live"; }
    st.className = `badge ${state}`; st.textContent = text;
    document.body.dataset.state = state;
  }

  // ---- the event stream ----------------------------------------------------------------
  let dirtyTables = true;
  const es = new EventSource("/events");
  const on = (name, fn) => es.addEventListener(name, (e) => {
    try { fn(JSON.parse(e.data)); } catch (err) { console.error(name, err); }
  });
  es.onopen = () => { S.connected = true; updateStatus(); };
  es.onerror = () => { S.connected = false; updateStatus(); };
  on("snapshot", (s) => { S.connected = true; applySnapshot(s); dirtyTables = true; });
  on("att", onAtt);
  on("ref", onRef);
  on("stats", onStats);
  on("claim", onClaim);
  on("health", onHealth);
  on("magcal", onMagcal);
  on("consensus", onConsensus);
  on("forget", onForget);
  on("status", (s) => { S.dropped = s.dropped || 0; $("dropped").textContent = String(S.dropped); });

  // ---- drawing loop --------------------------------------------------------------------
  let lastTables = 0, lastDraw = 0;
  function frame(ts) {
    requestAnimationFrame(frame);
    if (ts - lastDraw < 30) return; // ~30 frames/s is plenty
    lastDraw = ts;
    drawModel();
    for (const cv of plots) drawPlot(cv);
    renderReadout();
    if (dirtyTables && ts - lastTables > 200) { renderRms(); dirtyTables = false; lastTables = ts; }
  }
  setInterval(() => { updateStatus(); renderHealth(); }, 500);
  requestAnimationFrame(frame);

  // for tests and the curious: the displayed state and the projection
  window.triaxDash = { state: S, camera: cam, project: (p) => project(p) };
})();
