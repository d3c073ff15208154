// quadlink live dashboard (read-only). Hand-written, no dependencies.
// Messages from /ws: {"type":"state","records":[...]} on connect (the server's snapshot),
// then {"type":"batch","records":[...]} up to ~20 times a second. Records are the flight-log
// records of docs/DASHBOARD.md; unknown types and fields are ignored.
"use strict";

(function () {
  const WINDOW_S = 30;            // chart window, seconds of flight time
  const BACKOFF_MIN_MS = 250;
  const BACKOFF_MAX_MS = 2000;
  const STATUS_STALE_MS = 3000;   // relay status older than this is drawn faded
  const PITCH_PX_PER_DEG = 2;     // horizon: viewBox units per degree
  const STICK_TILT_DEG = 30;      // full deflection of the right stick drawn
  const STICK_YAW_DPS = 90;       // full deflection of the left stick (yaw rate) drawn
  const EVENTS_SHOWN = 40;

  const $ = (id) => document.getElementById(id);
  const body = document.body;

  // Debug/test hook: counters only; the page has nothing to control.
  const dbg = {
    connected: false, connects: 0, reconnectAttempts: 0, messages: 0, snapshots: 0,
    batches: 0, records: 0, byType: {}, lastT: null, relayState: null, alert: null,
    attitude: null, chartDraws: 0, bannerShown: 0, errors: 0, titles: {},
  };
  window.__dash = dbg;

  // ------------------------------------------------------------------ formatting
  const num = (v) => typeof v === "number" && isFinite(v);
  const f1 = (v, unit = "") => (num(v) ? (Math.round(v * 10) / 10 || 0).toFixed(1) + unit : "—");
  const f0 = (v, unit = "") => (num(v) ? (Math.round(v) || 0) + unit : "—");
  const pct = (v) => (num(v) ? (v * 100).toFixed(0) + " %" : "—");
  const int = (v) => (num(v) ? String(Math.round(v)) : "—");
  function dur(s) {
    if (!num(s)) return "—";
    s = Math.max(0, s);
    const m = Math.floor(s / 60);
    const r = s - m * 60;
    return m > 0 ? `${m}:${r.toFixed(0).padStart(2, "0")}` : r.toFixed(1) + " s";
  }
  function setText(id, text) {
    const el = $(id);
    if (el && el.textContent !== text) el.textContent = text;
  }
  function setPill(el, text, cls) {
    el.textContent = text;
    el.className = "pill" + (cls ? " " + cls : "");
  }

  // ------------------------------------------------------------------ static SVG parts
  const SVGNS = "http://www.w3.org/2000/svg";
  function svg(tag, attrs, parent) {
    const el = document.createElementNS(SVGNS, tag);
    for (const k in attrs) el.setAttribute(k, attrs[k]);
    if (parent) parent.appendChild(el);
    return el;
  }
  (function buildInstruments() {
    const ladder = $("ladder");
    for (let d = -60; d <= 60; d += 10) {
      if (d === 0) continue;
      const y = -d * PITCH_PX_PER_DEG;
      const w = d % 20 === 0 ? 26 : 14;
      svg("line", { x1: -w, y1: y, x2: w, y2: y }, ladder);
      if (d % 20 === 0) {
        svg("text", { x: w + 4, y: y }, ladder).textContent = String(Math.abs(d));
      }
    }
    const roll = $("roll-scale");
    for (const a of [-60, -45, -30, -20, -10, 0, 10, 20, 30, 45, 60]) {
      const len = a % 30 === 0 ? 10 : 6;
      svg("line", { x1: 0, y1: -88, x2: 0, y2: -88 + len, transform: `rotate(${a})` }, roll);
    }
    const ticks = $("compass-ticks");
    for (let a = 0; a < 360; a += 10) {
      const major = a % 30 === 0;
      // Labels increase counter-clockwise: angle_z is a right-handed rotation about Z (up),
      // and the card turns so that the value under the lubber line is the heading.
      svg("line", {
        x1: 0, y1: -90, x2: 0, y2: major ? -78 : -84, class: major ? "major" : "",
        transform: `rotate(${-a})`,
      }, ticks);
      if (major) {
        const v = a > 180 ? a - 360 : a;
        const t = svg("text", { x: 0, y: -68, transform: `rotate(${-a})` }, ticks);
        t.textContent = String(v);
      }
    }
  })();

  // ------------------------------------------------------------------ charts
  class Series {
    constructor(label, color, opts = {}) {
      this.label = label; this.color = color; this.dash = opts.dash || null;
      this.wrap = opts.wrap || null; // e.g. 360 for headings: no line across the ±180 seam
      this.width = opts.width || 1.6; this.t = []; this.v = [];
    }
    push(t, v) {
      if (!num(t)) return;
      const n = this.t.length;
      if (n && t < this.t[n - 1]) { this.t.length = 0; this.v.length = 0; }
      this.t.push(t); this.v.push(num(v) ? v : null);
    }
    trim(tMin) {
      let i = 0;
      while (i < this.t.length - 1 && this.t[i + 1] < tMin) i++;
      if (i > 0) { this.t.splice(0, i); this.v.splice(0, i); }
    }
    clear() { this.t.length = 0; this.v.length = 0; }
    last() {
      for (let i = this.v.length - 1; i >= 0; i--) if (this.v[i] !== null) return this.v[i];
      return null;
    }
  }

  class Chart {
    constructor(canvas, title, unit, series, opts = {}) {
      this.canvas = canvas; this.title = title; this.unit = unit; this.series = series;
      this.min = opts.min; this.max = opts.max; this.minSpan = opts.minSpan || 1;
      this.scale = opts.scale || 1; this.digits = opts.digits ?? 1; this.dirty = true;
    }
    clear() { for (const s of this.series) s.clear(); this.dirty = true; }
    draw(tNow) {
      const c = this.canvas;
      const dpr = window.devicePixelRatio || 1;
      const w = Math.max(50, c.clientWidth), h = Math.max(50, c.clientHeight);
      if (c.width !== Math.round(w * dpr) || c.height !== Math.round(h * dpr)) {
        c.width = Math.round(w * dpr); c.height = Math.round(h * dpr);
      }
      const g = c.getContext("2d");
      g.setTransform(dpr, 0, 0, dpr, 0, 0);
      g.clearRect(0, 0, w, h);
      // legend layout first (it may wrap on a narrow chart), then the plot area below it
      g.font = "600 12px system-ui, sans-serif";
      // the title always fits its chart: cut with an ellipsis where the canvas is narrow
      let title = this.title;
      while (title.length > 1 && g.measureText(title).width > w - 12) title = title.slice(0, -2) + "…";
      this.shownTitle = title;
      dbg.titles[this.canvas.id] = { title: this.title, shown: title };
      const titleW = g.measureText(title).width;
      g.font = "11px ui-monospace, monospace";
      const items = [];
      let lx = 6 + titleW + 10, ly = 5;
      for (const s of this.series) {
        const v = s.last();
        const text = `${s.label} ${v === null ? "—" : (v * this.scale).toFixed(this.digits)}${this.unit}`;
        const iw = 13 + g.measureText(text).width + 8;
        if (lx + iw > w - 4 && lx > 6 + titleW + 10) { lx = 6; ly += 14; }
        items.push([s, text, lx, ly]);
        lx += iw;
      }
      const L = 40, R = 8, T = ly + 17, B = 18;
      const pw = w - L - R, ph = h - T - B;
      const t1 = num(tNow) ? tNow : WINDOW_S, t0 = t1 - WINDOW_S;
      for (const s of this.series) s.trim(t0 - 1);
      // y range: fixed bounds where given, otherwise fit the visible data
      let lo = Infinity, hi = -Infinity;
      for (const s of this.series) {
        for (let i = 0; i < s.t.length; i++) {
          const v = s.v[i];
          if (v === null || s.t[i] < t0) continue;
          if (v < lo) lo = v;
          if (v > hi) hi = v;
        }
      }
      if (this.min !== undefined) lo = this.min;
      if (this.max !== undefined) hi = Math.max(this.max, hi === -Infinity ? this.max : hi);
      if (!isFinite(lo) || !isFinite(hi)) { lo = -this.minSpan / 2; hi = this.minSpan / 2; }
      if (hi - lo < this.minSpan) { const m = (hi + lo) / 2; lo = m - this.minSpan / 2; hi = m + this.minSpan / 2; if (this.min !== undefined && lo < this.min) { hi += this.min - lo; lo = this.min; } }
      const pad = (hi - lo) * 0.08; if (this.min === undefined) lo -= pad; hi += pad;
      const X = (t) => L + ((t - t0) / WINDOW_S) * pw;
      const Y = (v) => T + (1 - (v - lo) / (hi - lo)) * ph;
      // grid
      g.font = "11px ui-monospace, monospace";
      g.strokeStyle = "#222a33"; g.fillStyle = "#8b98a5"; g.lineWidth = 1;
      const step = niceStep((hi - lo) / 4);
      g.textAlign = "right"; g.textBaseline = "middle";
      for (let v = Math.ceil(lo / step) * step; v <= hi + 1e-9; v += step) {
        const y = Math.round(Y(v)) + 0.5;
        g.beginPath(); g.moveTo(L, y); g.lineTo(L + pw, y); g.stroke();
        g.fillText(fmtTick(v * this.scale), L - 4, y);
      }
      g.textAlign = "center"; g.textBaseline = "top";
      for (let k = 0; k <= WINDOW_S; k += 5) {
        const x = Math.round(X(t0 + k)) + 0.5;
        g.beginPath(); g.moveTo(x, T); g.lineTo(x, T + ph); g.stroke();
        if (k > 0 && k < WINDOW_S) g.fillText(`-${WINDOW_S - k}s`, x, T + ph + 3);
      }
      // lines
      g.save();
      g.beginPath(); g.rect(L, T, pw, ph); g.clip();
      for (const s of this.series) {
        g.strokeStyle = s.color; g.lineWidth = s.width; g.setLineDash(s.dash || []);
        g.beginPath();
        let pen = false, prev = null;
        for (let i = 0; i < s.t.length; i++) {
          const v = s.v[i];
          if (v === null) { pen = false; continue; }
          if (s.wrap && prev !== null && Math.abs(v - prev) > s.wrap / 2) pen = false;
          prev = v;
          const x = X(s.t[i]), y = Y(v);
          if (pen) g.lineTo(x, y); else { g.moveTo(x, y); pen = true; }
        }
        g.stroke();
      }
      g.restore();
      g.setLineDash([]);
      // title + legend with current values
      g.textAlign = "left"; g.textBaseline = "top"; g.font = "600 12px system-ui, sans-serif";
      g.fillStyle = "#e6edf3"; g.fillText(this.shownTitle, 6, 4);
      g.font = "11px ui-monospace, monospace";
      for (const [s, text, x, y] of items) {
        g.fillStyle = s.color; g.fillRect(x, y + 4, 10, 3);
        g.fillStyle = "#c9d1d9"; g.fillText(text, x + 13, y);
      }
      this.dirty = false;
      dbg.chartDraws++;
    }
  }
  function niceStep(raw) {
    const p = Math.pow(10, Math.floor(Math.log10(raw || 1)));
    const m = raw / p;
    return (m <= 1 ? 1 : m <= 2 ? 2 : m <= 5 ? 5 : 10) * p;
  }
  function fmtTick(v) {
    const a = Math.abs(v);
    return a >= 100 || a === 0 || Number.isInteger(v) ? v.toFixed(0) : a >= 1 ? v.toFixed(1) : v.toFixed(2);
  }

  const MOTOR_COLORS = ["#f0883e", "#a371f7", "#3fb950", "#e3b341"];
  const S = {
    spX: new Series("sp", "#ff4fd8", { dash: [6, 3], width: 2 }), mX: new Series("meas", "#39c5ff", { width: 2 }),
    spY: new Series("sp", "#ff4fd8", { dash: [6, 3], width: 2 }), mY: new Series("meas", "#39c5ff", { width: 2 }),
    spZ: new Series("sp", "#ff4fd8", { dash: [6, 3], width: 2, wrap: 360 }), mZ: new Series("meas", "#39c5ff", { width: 2, wrap: 360 }),
    power: new Series("power", "#e6edf3", { width: 2.2, dash: [6, 3] }),
    m: MOTOR_COLORS.map((c, i) => new Series(`m${i + 1}`, c, { width: 1.4 })),
    rtt50: new Series("p50", "#39c5ff", { width: 2 }), rtt95: new Series("p95", "#d29922", { width: 1.5 }),
    gap: new Series("silence", "#bc8cff", { width: 1.2 }),
    loss: new Series("loss", "#f85149", { width: 2 }),
    hEst: new Series("h est", "#39c5ff", { width: 2 }), vzEst: new Series("vz est", "#d29922", { width: 1.5 }),
    hTrue: new Series("h truth", "#39c5ff", { width: 1.2, dash: [2, 3] }), vzTrue: new Series("vz truth", "#d29922", { width: 1.0, dash: [2, 3] }),
  };
  const charts = [
    new Chart($("chart-x"), "angle X", "°", [S.spX, S.mX], { minSpan: 10 }),
    new Chart($("chart-y"), "angle Y", "°", [S.spY, S.mY], { minSpan: 10 }),
    new Chart($("chart-z"), "heading Z", "°", [S.spZ, S.mZ], { minSpan: 20 }),
    new Chart($("chart-power"), "power & motors", "%", [S.power, ...S.m], { min: 0, max: 1, minSpan: 1, scale: 100, digits: 0 }),
    new Chart($("chart-rtt"), "link rtt, silence (30 s)", " ms", [S.rtt50, S.rtt95, S.gap], { min: 0, minSpan: 50, digits: 0 }),
    new Chart($("chart-loss"), "link loss", " %", [S.loss], { min: 0, max: 5, minSpan: 5, digits: 1 }),
    new Chart($("chart-height"), "height m, vz m/s", "", [S.hEst, S.vzEst, S.hTrue, S.vzTrue], { minSpan: 2, digits: 1 }),
  ];

  // ------------------------------------------------------------------ state
  let st;
  function freshState() {
    return {
      tNow: null, start: null, setpoint: null, attitude: null, motors: null, relay: null, vertical: null,
      relayAt: 0, link: null, progress: null, sticks: null, eventAlert: null, end: null,
      events: [], mode: null,
    };
  }
  function resetAll() {
    st = freshState();
    for (const c of charts) c.clear();
    $("events").textContent = "";
  }
  resetAll();

  const ALERT_EVENTS = {
    failsafe: ["FAILSAFE", "the relay lost the ground station: the controller levels and lands itself"],
    abort: ["ABORT", "the controller levels and lands itself (descent_rate), disarming on touchdown"],
    abort_disarm: ["ABORT — DISARMED", "second Ctrl-C: motors stopped at once"],
    landed: ["LANDED", "failsafe descent finished; the controller is disarmed"],
  };

  function ingest(r) {
    if (!r || typeof r !== "object") return;
    const type = r.type;
    dbg.records++;
    dbg.byType[type] = (dbg.byType[type] || 0) + 1;
    const t = num(r.t) ? r.t : null;
    if (type === "start") {
      resetAll();
      st.start = r; st.mode = r.mode || null;
    }
    if (t !== null) {
      if (st.tNow !== null && t < st.tNow - 1) { for (const c of charts) c.clear(); st.tNow = t; }
      if (st.tNow === null || t > st.tNow) st.tNow = t;
      dbg.lastT = st.tNow;
    }
    switch (type) {
      case "setpoint":
        st.setpoint = r;
        S.spX.push(t, r.angle_x); S.spY.push(t, r.angle_y); S.spZ.push(t, r.angle_z); S.power.push(t, r.power);
        mark(0, 1, 2, 3);
        break;
      case "attitude":
        st.attitude = r;
        S.mX.push(t, r.angle_x); S.mY.push(t, r.angle_y); S.mZ.push(t, r.angle_z);
        mark(0, 1, 2);
        break;
      case "vertical":
        st.vertical = r;
        S.hEst.push(t, r.height); S.vzEst.push(t, r.vz);
        mark(6);
        break;
      case "truth":
        S.hTrue.push(t, r.height); S.vzTrue.push(t, r.vz);
        mark(6);
        break;
      case "motors":
        st.motors = r;
        if (Array.isArray(r.m)) for (let i = 0; i < 4; i++) S.m[i].push(t, r.m[i]);
        mark(3);
        break;
      case "link":
        st.link = r;
        S.rtt50.push(t, r.rtt_p50_ms); S.rtt95.push(t, r.rtt_p95_ms); S.loss.push(t, r.loss_pct);
        S.gap.push(t, num(r.longest_gap_s) ? r.longest_gap_s * 1000 : null);
        mark(4, 5);
        break;
      case "relay_status":
        if (r.state === "HOLD" && (!st.relay || st.relay.state !== "HOLD")) st.holds = (st.holds || 0) + 1;
        st.relay = r; st.relayAt = Date.now();
        break;
      case "progress":
        st.progress = r; if (!st.mode) st.mode = "table";
        break;
      case "sticks":
        st.sticks = r; if (!st.mode) st.mode = "joystick";
        break;
      case "event": {
        const a = ALERT_EVENTS[r.name];
        if (a) st.eventAlert = { title: a[0], detail: r.detail ? `${a[1]} (${r.detail})` : a[1], t };
        else if (r.name === "control_back") st.eventAlert = null;
        addEvent(r);
        break;
      }
      case "error":
        addEvent(r);
        break;
      case "end":
        st.end = r; st.eventAlert = null; addEvent(r);
        break;
      default:
        break; // unknown types are ignored (forward compatibility)
    }
  }
  function mark(...idx) { for (const i of idx) charts[i].dirty = true; }

  function addEvent(r) {
    const li = document.createElement("li");
    const ts = document.createElement("span");
    ts.className = "t";
    ts.textContent = num(r.t) ? r.t.toFixed(1).padStart(6) : "     ?";
    li.appendChild(ts);
    let text, cls = "";
    if (r.type === "event") {
      text = String(r.name) + (r.detail ? ` — ${r.detail}` : "");
      if (["failsafe", "abort", "abort_disarm", "link_lost", "kill", "device_removed", "landed"].includes(r.name)) cls = "bad";
      else if (["control_back", "link_back", "armed"].includes(r.name)) cls = "ok";
    } else if (r.type === "error") {
      text = "error — " + String(r.message); cls = "bad";
    } else {
      text = `end — ${r.result}` + (num(r.exit_code) ? ` (exit ${r.exit_code})` : "");
      cls = r.result === "completed" ? "ok" : "bad";
    }
    li.appendChild(document.createTextNode(text));
    if (cls) li.className = cls;
    const list = $("events");
    list.insertBefore(li, list.firstChild);
    while (list.childNodes.length > EVENTS_SHOWN) list.removeChild(list.lastChild);
  }

  // ------------------------------------------------------------------ rendering
  function renderPanels() {
    // attitude instruments
    const a = st.attitude, sp = st.setpoint;
    if (a && num(a.angle_x) && num(a.angle_y)) {
      // angle_x drawn as bank (positive: right side down), angle_y as pitch (positive: nose
      // down), for body X forward, Y left, Z up (right-handed rotations).
      $("horizon-world").setAttribute("transform", `rotate(${(-a.angle_x).toFixed(2)}) translate(0 ${(-a.angle_y * PITCH_PX_PER_DEG).toFixed(2)})`);
      $("roll-pointer").setAttribute("transform", `rotate(${(-a.angle_x).toFixed(2)})`);
      dbg.attitude = { x: a.angle_x, y: a.angle_y, z: a.angle_z };
    }
    if (a && num(a.angle_z)) {
      $("compass-card").setAttribute("transform", `rotate(${a.angle_z.toFixed(2)})`);
      setText("heading-text", f0(a.angle_z, "°"));
    }
    if (sp && num(sp.angle_x) && num(sp.angle_y)) {
      // The setpoint horizon: where the horizon line would be at the commanded attitude
      // (it lies on the real horizon line when the vehicle holds its setpoint).
      $("horizon-sp").setAttribute("transform", `rotate(${(-sp.angle_x).toFixed(2)}) translate(0 ${(-sp.angle_y * PITCH_PX_PER_DEG).toFixed(2)})`);
      $("roll-pointer-sp").setAttribute("transform", `rotate(${(-sp.angle_x).toFixed(2)})`);
    }
    if (sp && num(sp.angle_z)) $("heading-bug").setAttribute("transform", `rotate(${(-sp.angle_z).toFixed(2)})`);
    setText("ax-x", f1(a && a.angle_x, "°")); setText("ax-y", f1(a && a.angle_y, "°")); setText("ax-z", f1(a && a.angle_z, "°"));
    setText("rt-x", f0(a && a.rate_x, "°/s")); setText("rt-y", f0(a && a.rate_y, "°/s")); setText("rt-z", f0(a && a.rate_z, "°/s"));
    setText("sp-x", f1(sp && sp.angle_x, "°")); setText("sp-y", f1(sp && sp.angle_y, "°")); setText("sp-z", f1(sp && sp.angle_z, "°"));
    setText("sp-p", pct(sp && sp.power)); setText("sp-src", sp && sp.source ? String(sp.source) : "—");
    const v = st.vertical;
    setText("est-h", v && num(v.height) ? v.height.toFixed(1) + " m" : "—");
    setText("est-vz", v && num(v.vz) ? v.vz.toFixed(1) + " m/s" : "—");
    const m = st.motors && Array.isArray(st.motors.m) ? st.motors.m.filter(num) : [];
    setText("motors-avg", m.length ? pct(m.reduce((x, y) => x + y, 0) / m.length) : "—");

    // relay + link
    const r = st.relay;
    const stale = r && Date.now() - st.relayAt > STATUS_STALE_MS && !(st.end);
    const rs = r && typeof r.state === "string" ? r.state : null;
    const stateCls = { LINKED: "ok", WAITING: "warn", HOLD: "warn", FAILSAFE: "bad", LANDED: "bad" }[rs] || "";
    setPill($("relay-state"), rs ? `relay ${rs}` : "relay —", stateCls + (stale ? " stale" : ""));
    setPill($("serial"), r ? (r.serial_up ? "serial up" : "serial DOWN") : "serial —", r ? (r.serial_up ? "ok" : "bad") : "");
    setText("st-state", rs || "—");
    setText("st-serial", r ? (r.serial_up ? "up" : "DOWN") : "—");
    setText("st-uptime", r && num(r.uptime_ms) ? dur(r.uptime_ms / 1000) : "—");
    setText("st-rx", r ? `${int(r.rx_accepted)} / ${int(r.rx_rejected)}` : "—");
    setText("st-serial-frames", r ? `${int(r.serial_tx_frames)} / ${int(r.serial_rx_frames)}` : "—");
    setText("st-failsafes", r ? int(r.failsafe_count) : "—");
    setText("st-age", r ? ((Date.now() - st.relayAt) / 1000).toFixed(1) + " s ago" : "—");
    body.dataset.relayState = rs || "";
    dbg.relayState = rs;
    const l = st.link;
    setText("st-rtt", l ? `${f0(l.rtt_p50_ms)} / ${f0(l.rtt_p95_ms)} ms` : "—");
    setText("st-loss", l ? f1(l.loss_pct, " %") : "—");
    setText("st-req", l ? `${int(l.requests)} / ${int(l.responses)} / ${int(l.timeouts)}` : "—");
    const gap = l && num(l.longest_gap_s) ? l.longest_gap_s : null;
    setText("st-gap", gap === null ? "—" : `${gap.toFixed(2)} s`);
    setText("st-holds", String(st.holds || 0));
    let lossCls = l && num(l.loss_pct) ? (l.loss_pct >= 20 ? "bad" : l.loss_pct >= 2 ? "warn" : "ok") : "";
    if (gap !== null && gap >= 0.5 && lossCls === "ok") lossCls = "warn";  // >= link_timeout: a hold
    const gapText = gap === null ? "" : ` · gap ${gap.toFixed(1)} s`;
    setPill($("link-summary"), l ? `rtt ${f0(l.rtt_p50_ms)}/${f0(l.rtt_p95_ms, " ms")} · loss ${f1(l.loss_pct, " %")}${gapText}` : "rtt — · loss —", lossCls);

    // flight
    const s0 = st.start;
    const parts = [];
    if (s0) parts.push(`${s0.mode || "?"}${s0.sim ? " (sim)" : ""}`);
    if (s0 && s0.table) parts.push(String(s0.table).split("/").pop());
    if (num(st.tNow)) parts.push(`t ${st.tNow.toFixed(1)} s`);
    if (st.end) parts.push(`ended: ${st.end.result}`);
    setText("flight-meta", parts.length ? parts.join(" · ") : "no flight yet");
    const mode = st.mode;
    $("table-view").hidden = mode !== "table";
    $("stick-view").hidden = mode !== "joystick";
    $("flight-none").hidden = mode === "table" || mode === "joystick";
    setText("flight-title", mode === "table" ? "Table flight" : mode === "joystick" ? "Joystick flight" : "Flight");
    const p = st.progress;
    if (mode === "table" && p) {
      const row = num(p.row) ? p.row : null, rows = num(p.rows) ? p.rows : null;
      setText("tb-row", row !== null ? `row ${row + 1}${rows !== null ? " / " + rows : ""}` : "row —");
      setText("tb-left", `${dur(p.time_left)} left`);
      setText("tb-rowleft", `this row: ${dur(p.row_time_left)} left`);
      const frac = rows ? Math.min(1, Math.max(0, (row + 1) / rows)) : 0;
      $("tb-bar").style.width = (frac * 100).toFixed(1) + "%";
      renderNextRows(p, sp);
    }
    const k = st.sticks;
    if (mode === "joystick" && k) {
      const clamp = (v) => Math.max(-1, Math.min(1, v));
      const lx = num(k.yaw_rate) ? clamp(k.yaw_rate / STICK_YAW_DPS) : 0;
      const ly = num(k.power) ? clamp(k.power * 2 - 1) : -1;
      const rx = num(k.angle_x) ? clamp(k.angle_x / STICK_TILT_DEG) : 0;
      const ry = num(k.angle_y) ? clamp(k.angle_y / STICK_TILT_DEG) : 0;
      const dl = $("stick-left-dot"), dr = $("stick-right-dot");
      dl.setAttribute("cx", (lx * 38).toFixed(1)); dl.setAttribute("cy", (-ly * 38).toFixed(1));
      dr.setAttribute("cx", (rx * 38).toFixed(1)); dr.setAttribute("cy", (-ry * 38).toFixed(1));
      setText("sk-power", pct(k.power)); setText("sk-yaw", f0(k.yaw_rate, "°/s"));
      setText("sk-x", f1(k.angle_x, "°")); setText("sk-y", f1(k.angle_y, "°")); setText("sk-z", f0(k.angle_z, "°"));
      setPill($("sk-armed"), k.armed ? "ARMED" : "disarmed", k.armed ? "bad" : "");
    }

    // banner
    let title = null, detail = "";
    if (rs === "FAILSAFE") { title = "FAILSAFE"; detail = "relay reports FAILSAFE: no ground-station traffic, levelling and descending"; }
    else if (rs === "LANDED") { title = "LANDED (FAILSAFE)"; detail = "relay failsafe descent finished; the controller is disarmed"; }
    if (st.eventAlert) {
      if (!title) { title = st.eventAlert.title; detail = st.eventAlert.detail; }
      else if (st.eventAlert.title !== title) detail += ` · ${st.eventAlert.title}`;
    }
    const banner = $("banner");
    if (title) {
      if (banner.hidden) dbg.bannerShown++;
      banner.hidden = false;
      setText("banner-title", title); setText("banner-detail", detail);
    } else banner.hidden = true;
    body.dataset.alert = title || "";
    dbg.alert = title;
  }

  // a vertical row's power column (height / climb / land), only in these shapes: the
  // cell is written as HTML, so anything else from the log shows as a dash
  const KIND_RE = /^(land|climb [+-]?[0-9]+(\.[0-9]+)?|[0-9]+(\.[0-9]+)? m)$/;
  const powerCell = (v) => (typeof v === "string" ? (KIND_RE.test(v) ? v : "—") : f0(v, "%"));
  function spPower(sp) {
    if (sp.mode === "height") return num(sp.target) ? `${f1(sp.target)} m` : "—";
    if (sp.mode === "climb") return num(sp.target) ? `climb ${f1(sp.target)}` : "—";
    if (num(sp.flags) && sp.flags & 2) return "land"; // a table's FAILSAFE row is its land row
    return sp.power * 100;
  }
  function renderNextRows(p, sp) {
    const tb = $("tb-next");
    const rows = [];
    if (sp && sp.source === "table") {
      rows.push(["now", spPower(sp), sp.angle_x, sp.angle_y, sp.angle_z, null, true]);
    }
    if (Array.isArray(p.next_rows)) {
      const kinds = Array.isArray(p.next_kinds) ? p.next_kinds : [];
      p.next_rows.forEach((r, i) => {
        if (!Array.isArray(r)) return;
        const k = kinds[i];
        const power = typeof k === "string" && !k.endsWith("%") ? k : r[0];
        rows.push([`+${i + 1}`, power, r[1], r[2], r[3], r[4], false]);
      });
    }
    const html = rows.map((r) => `<tr${r[6] ? ' class="current"' : ""}><td>${r[0]}</td><td>${powerCell(r[1])}</td><td>${f1(r[2])}</td><td>${f1(r[3])}</td><td>${f1(r[4])}</td><td>${r[5] === null ? "" : f1(r[5])}</td></tr>`).join("");
    if (tb.dataset.html !== html) { tb.innerHTML = html; tb.dataset.html = html; }
  }

  let framePending = false;
  let lastChartDraw = 0;
  const CHART_MIN_INTERVAL_MS = 66; // ~15 fps is plenty for 30 s charts
  function schedule() {
    if (framePending) return;
    framePending = true;
    requestAnimationFrame(frame);
  }
  function frame(now) {
    framePending = false;
    try {
      renderPanels();
      if (now - lastChartDraw >= CHART_MIN_INTERVAL_MS) {
        lastChartDraw = now;
        for (const c of charts) if (c.dirty) c.draw(st.tNow);
      } else if (charts.some((c) => c.dirty)) {
        setTimeout(schedule, CHART_MIN_INTERVAL_MS);
      }
    } catch (e) {
      dbg.errors++;
      console.error(e);
    }
  }
  window.addEventListener("resize", () => { for (const c of charts) c.dirty = true; schedule(); });
  setInterval(schedule, 1000); // status age, staleness

  // ------------------------------------------------------------------ connection
  let ws = null, backoff = BACKOFF_MIN_MS, retryTimer = null;
  // "live" (a flight in progress) or "replay" (a log played back): the server says which.
  let pageMode = "live";
  function setMode(m) {
    pageMode = m;
    dbg.mode = m;
    setText("mode", m);
    document.title = "quadlink · " + m;
    if (dbg.connected) setPill($("conn"), m, "ok");
  }
  function setConnected(on, text) {
    dbg.connected = on;
    body.dataset.connected = on ? "true" : "false";
    setPill($("conn"), text, on ? "ok" : "bad");
  }
  function connect() {
    retryTimer = null;
    const url = (location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/ws";
    let sock;
    try { sock = new WebSocket(url); } catch (e) { retry(); return; }
    ws = sock;
    sock.onopen = () => {
      dbg.connects++;
      backoff = BACKOFF_MIN_MS;
      setConnected(true, pageMode);
    };
    sock.onmessage = (ev) => {
      let msg;
      try { msg = JSON.parse(ev.data); } catch (e) { dbg.errors++; return; }
      dbg.messages++;
      if (!msg || !Array.isArray(msg.records)) return;
      if (msg.type === "state") {
        dbg.snapshots++;
        resetAll();
        setMode(msg.meta && msg.meta.mode === "replay" ? "replay" : "live");
      }
      else if (msg.type === "batch") dbg.batches++;
      else return;
      for (const r of msg.records) ingest(r);
      schedule();
    };
    sock.onclose = () => {
      if (ws !== sock) return;
      ws = null;
      setConnected(false, "reconnecting…");
      retry();
    };
    sock.onerror = () => { /* onclose follows */ };
  }
  function retry() {
    if (retryTimer !== null) return;
    dbg.reconnectAttempts++;
    retryTimer = setTimeout(connect, backoff);
    backoff = Math.min(BACKOFF_MAX_MS, backoff * 2);
  }
  connect();
  schedule();
})();
