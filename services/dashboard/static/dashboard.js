// dcmg dashboard: the live page of a running grid (served by services/dashboard/server.py).
// Hand-written, no library.  /api/grid once (the grid's structure), then /api/stream (Server-
// Sent Events): a JSON frame about every 0.1 s with the telemetry points since the previous
// frame and the state (DGs, lines, links, epochs, faults, log).  For tests and scripts:
// window.dcmg = {samples: telemetry points received, frames: stream frames received, ...}.
"use strict";
(function () {
  const COLORS = ["#4fa3ff", "#ff5f56", "#3ddc84", "#c38bff", "#ffb020", "#22d3ee", "#f472b6", "#a3e635",
                  "#e5e7eb", "#fb923c"];
  const MAXPTS = 40000;  // points kept in the page (at 200 telemetry samples/s: 200 s)
  const dcmg = window.dcmg = {samples: 0, frames: 0, connected: false, errors: 0, reconnects: 0,
                              grid: null, dgCount: 0, dgs: [], links: [], epoch: null, last: null};
  const buf = {t: [], V: [], s: []};
  let grid = null, win = 2, lastSeq = 0, Vr = [], redesignKey = "";
  const $ = (id) => document.getElementById(id);
  const color = (i) => COLORS[i % COLORS.length];
  const fmt = (x, d) => (x === null || x === undefined || !isFinite(x)) ? "-" : Number(x).toFixed(d);
  const SVGNS = "http://www.w3.org/2000/svg";

  function svg(tag, attrs, parent) {
    const e = document.createElementNS(SVGNS, tag);
    for (const k in attrs) e.setAttribute(k, attrs[k]);
    if (parent) parent.appendChild(e);
    return e;
  }
  const px = (d) => 9 + 82 * d.x, py = (d) => 6 + 42 * d.y;  // the SVGs' viewBox: 100 x 54

  // ------------------------------------------------------------------ set-up from /api/grid
  function build() {
    $("grid-name").textContent = `grid ${grid.name} (${grid.dgs.length} DGs, ${grid.lines.length} lines)`;
    $("band").textContent = (100 * grid.band).toFixed(0);
    document.title = `dcmg ${grid.name}`;
    const lg = $("legend");
    grid.dgs.forEach((d, i) => {
      const s = document.createElement("span");
      s.innerHTML = `<i style="background:${color(i)}"></i>${d.name}`;
      lg.appendChild(s);
    });
    const tb = document.querySelector("#dgs tbody");
    grid.dgs.forEach((d, i) => {
      const tr = document.createElement("tr");
      tr.className = "dg";
      tr.dataset.dg = i;
      tr.innerHTML = `<td><span class="swatch" style="background:${color(i)}"></span>${d.name}</td>` +
        `<td><span class="state unknown">unknown</span></td><td class="num V">-</td><td class="num I">-</td>` +
        `<td class="num s">-</td><td class="num">${fmt(d.P_n, 4)}</td><td class="num ep">-</td>` +
        `<td class="num vr">-</td><td class="peers">-</td><td class="stale">-</td>`;
      tb.appendChild(tr);
    });
    for (const id of ["phys", "comm"]) {
      const root = $(id);
      const edges = svg("g", {class: "edges"}, root);
      if (id === "phys") {
        grid.lines.forEach((ln, k) => {
          const a = grid.dgs[ln.from], b = grid.dgs[ln.to];
          const l = svg("line", {x1: px(a), y1: py(a), x2: px(b), y2: py(b), class: "closed", "data-line": k}, edges);
          svg("title", {}, l).textContent = `${ln.name}: ${a.name}-${b.name}, R = ${ln.R} ohm, L = ${ln.L} H`;
          const t = svg("text", {x: (px(a) + px(b)) / 2 + 1.2, y: (py(a) + py(b)) / 2 - 1.2, class: "lname"}, root);
          t.textContent = ln.name;
        });
      }
      const nodes = svg("g", {class: "nodes"}, root);
      grid.dgs.forEach((d, i) => {
        const c = svg("circle", {cx: px(d), cy: py(d), r: 3, class: "unknown", "data-dg": i}, nodes);
        svg("title", {}, c).textContent = d.name;
        const t = svg("text", {x: px(d) + 3.8, y: py(d) + 1.2}, nodes);
        t.textContent = d.name;
      });
    }
    dcmg.dgCount = grid.dgs.length;
    for (const b of document.querySelectorAll(".window button")) {
      b.addEventListener("click", () => {
        win = Number(b.dataset.w);
        for (const o of document.querySelectorAll(".window button")) o.classList.toggle("on", o === b);
        draw();
      });
    }
    window.addEventListener("resize", draw);
  }

  // ------------------------------------------------------------------ the stream
  function connect() {
    const es = new EventSource("/api/stream");
    es.onopen = () => setConn(true);
    es.onerror = () => { setConn(false); dcmg.reconnects++; };  // EventSource retries by itself
    es.onmessage = (ev) => {
      let f;
      try { f = JSON.parse(ev.data); } catch (e) { dcmg.errors++; return; }
      try { onFrame(f); } catch (e) { dcmg.errors++; console.error(e); }
    };
  }
  function setConn(up) {
    dcmg.connected = up;
    const c = $("conn");
    c.textContent = up ? "live" : "disconnected";
    c.className = "conn " + (up ? "up" : "down");
  }

  function onFrame(f) {
    dcmg.frames++;
    dcmg.last = f;
    const p = f.pts, n = p.t.length;
    if (p.seq < lastSeq) { clear(); lastSeq = 0; }  // the server restarted
    const first = p.seq - n + 1;  // seqs of this frame's points: first .. p.seq
    for (let k = Math.max(0, lastSeq + 1 - first); k < n; k++) {
      const tl = buf.t.length ? buf.t[buf.t.length - 1] : -Infinity;
      if (p.t[k] < tl - 1e-9) clear();  // plant time went back: a new run
      buf.t.push(p.t[k]); buf.V.push(p.V[k]); buf.s.push(p.s[k]);
      dcmg.samples++;
    }
    lastSeq = Math.max(lastSeq, p.seq);
    if (buf.t.length > MAXPTS) {
      const cut = buf.t.length - MAXPTS;
      buf.t.splice(0, cut); buf.V.splice(0, cut); buf.s.splice(0, cut);
    }
    Vr = f.dgs.map((d) => d.V_r);
    header(f);
    table(f);
    graphs(f);
    redesigns(f);
    faults(f);
    events(f);
    dcmg.dgs = f.dgs.map((d) => ({name: d.name, state: d.state}));
    dcmg.links = f.links;
    dcmg.epoch = f.epoch;
    draw();
  }
  function clear() { buf.t.length = 0; buf.V.length = 0; buf.s.length = 0; }

  function header(f) {
    $("tick").textContent = f.tick === null ? "-" : f.tick;
    $("time").textContent = fmt(f.t, 3);
    $("epoch").textContent = f.epoch;
    $("pending").textContent = f.pending !== null && f.pending !== undefined ? ` (next ${f.pending} pending)` : "";
    $("samples").textContent = f.samples;
    $("manager").textContent = f.manager || "-";
    $("plant").textContent = (f.plant || "-") + (f.final ? " (run over)" : "");
    const c = f.counters, bad = [];
    if (c.malformed) bad.push(`${c.malformed} malformed`);
    if (c.handler_errors) bad.push(`${c.handler_errors} rejected`);
    $("bad").textContent = bad.length ? "dropped samples: " + bad.join(", ") : "";
  }

  function names(js) { return js.length ? js.map((j) => grid.dgs[j] ? grid.dgs[j].name : j).join(", ") : "-"; }

  function table(f) {
    for (const tr of document.querySelectorAll("#dgs tbody tr")) {
      const d = f.dgs[Number(tr.dataset.dg)];
      if (!d) continue;
      const st = tr.querySelector(".state");
      st.textContent = d.state + (d.dead ? ", de-energised" : "");
      st.className = "state " + d.state;
      tr.dataset.state = d.state;
      tr.querySelector(".V").textContent = fmt(d.V, 3);
      tr.querySelector(".I").textContent = fmt(d.I_t, 3);
      tr.querySelector(".s").textContent = fmt(d.s, 3);
      tr.querySelector(".ep").textContent = d.epoch === null ? "-" : d.epoch + (d.pending !== null ? ` (${d.pending})` : "");
      tr.querySelector(".vr").textContent = fmt(d.V_r, 3);
      const sec = d.sec.filter((j) => d.peers.indexOf(j) < 0);
      tr.querySelector(".peers").textContent = names(d.peers) + (sec.length ? ` (+ secondary ${names(sec)})` : "");
      tr.querySelector(".stale").textContent = names(d.stale);
    }
  }

  function graphs(f) {
    for (const l of document.querySelectorAll("#phys line[data-line]")) {
      const k = Number(l.dataset.line), ln = f.lines[k];
      if (!ln) continue;
      l.setAttribute("class", ln.held ? "held" : (ln.closed === false ? "open" : "closed"));
    }
    for (const c of document.querySelectorAll("circle[data-dg]")) {
      const d = f.dgs[Number(c.dataset.dg)];
      if (d) c.setAttribute("class", d.state);
    }
    const g = document.querySelector("#comm g.edges");
    while (g.firstChild) g.removeChild(g.firstChild);
    for (const lk of f.links) {
      const a = grid.dgs[lk.a], b = grid.dgs[lk.b];
      const l = svg("line", {x1: px(a), y1: py(a), x2: px(b), y2: py(b), class: lk.state,
                             "data-a": lk.a, "data-b": lk.b}, g);
      svg("title", {}, l).textContent = `${a.name}-${b.name}: ${lk.state}` + (lk.dirs.length ? ` (${lk.dirs.join(", ")})` : "");
    }
  }

  function redesigns(f) {
    const key = JSON.stringify(f.redesigns);
    if (key === redesignKey) return;
    redesignKey = key;
    const tb = document.querySelector("#redesigns tbody");
    tb.innerHTML = "";
    for (const r of f.redesigns.slice().reverse()) {
      const tr = document.createElement("tr");
      tr.innerHTML = `<td class="num">${r.epoch}</td><td class="num">${r.activation_tick}</td>` +
        `<td class="num">${r.dgs}</td><td class="num">${r.active}/${r.dgs}</td><td class="reason"></td>`;
      tr.querySelector(".reason").textContent = r.reason || "-";
      tb.appendChild(tr);
    }
  }

  function faults(f) {
    const ul = $("faults");
    const key = JSON.stringify(f.faults);
    if (ul.dataset.key === key) return;
    ul.dataset.key = key;
    ul.innerHTML = "";
    if (!f.faults.length) { ul.innerHTML = '<li class="none">none</li>'; return; }
    for (const x of f.faults) { const li = document.createElement("li"); li.textContent = x; ul.appendChild(li); }
  }

  function events(f) {
    const ol = $("log");
    for (const e of f.log) {
      if (Number(ol.dataset.seq || 0) >= e.seq) continue;
      ol.dataset.seq = e.seq;
      const li = document.createElement("li");
      li.className = e.kind;
      li.innerHTML = `<span class="t"></span><span class="kind"></span><span class="x"></span>`;
      li.querySelector(".t").textContent = e.t === null ? "" : `${e.t.toFixed(3)} s`;
      li.querySelector(".kind").textContent = e.kind;
      li.querySelector(".x").textContent = e.text;
      ol.insertBefore(li, ol.firstChild);
    }
    while (ol.childNodes.length > 400) ol.removeChild(ol.lastChild);
  }

  // ------------------------------------------------------------------ the scope
  function ticks(lo, hi, n) {
    const span = hi - lo, raw = span / Math.max(1, n);
    const mag = Math.pow(10, Math.floor(Math.log10(raw)));
    const step = [1, 2, 2.5, 5, 10].map((m) => m * mag).find((s) => s >= raw) || raw;
    const out = [];
    for (let v = Math.ceil(lo / step) * step; v <= hi + 1e-12; v += step) out.push(v);
    return {v: out, step};
  }
  function decimals(step) {  // enough decimals to print every multiple of step exactly (0.25: 2)
    let d = Math.max(0, Math.ceil(-Math.log10(step) - 1e-9));
    while (d < 6 && Math.abs(step * Math.pow(10, d) - Math.round(step * Math.pow(10, d))) > 1e-6) d++;
    return d;
  }
  function lower(a, x) { let lo = 0, hi = a.length; while (lo < hi) { const m = (lo + hi) >> 1; if (a[m] < x) lo = m + 1; else hi = m; } return lo; }

  function plot(canvas, ys, opt) {
    const dpr = window.devicePixelRatio || 1;
    if (!canvas.dataset.h) canvas.dataset.h = canvas.getAttribute("height");
    const H = Number(canvas.dataset.h), W = canvas.clientWidth || 600;
    canvas.style.height = H + "px";
    if (canvas.width !== Math.round(W * dpr) || canvas.height !== Math.round(H * dpr)) {
      canvas.width = Math.round(W * dpr); canvas.height = Math.round(H * dpr);
    }
    const c = canvas.getContext("2d");
    c.setTransform(dpr, 0, 0, dpr, 0, 0);
    c.clearRect(0, 0, W, H);
    const L = 54, R = 22, T = 8, B = 22, w = W - L - R, h = H - T - B;
    const t = buf.t, n = t.length;
    const t1 = n ? Math.max(t[n - 1], win) : win, t0 = t1 - win;
    const i0 = lower(t, t0), i1 = n;
    let lo = Infinity, hi = -Infinity;
    for (let k = i0; k < i1; k++) for (const y of ys[k]) if (y !== null) { if (y < lo) lo = y; if (y > hi) hi = y; }
    [lo, hi] = opt.range(lo, hi);
    const X = (tt) => L + (tt - t0) / win * w, Y = (y) => T + (hi - y) / (hi - lo) * h;
    // grid and axes
    c.font = "11px ui-monospace, 'DejaVu Sans Mono', monospace";
    c.strokeStyle = "#27313b"; c.fillStyle = "#9aa6b2"; c.lineWidth = 1;
    const ty = ticks(lo, hi, 5), dec = decimals(ty.step);
    c.textAlign = "right"; c.textBaseline = "middle";
    for (const v of ty.v) { const y = Math.round(Y(v)) + 0.5; c.beginPath(); c.moveTo(L, y); c.lineTo(L + w, y); c.stroke(); c.fillText(v.toFixed(dec), L - 5, y); }
    const tx = ticks(t0, t1, 8), dx = decimals(tx.step);
    c.textAlign = "center"; c.textBaseline = "top";
    for (const v of tx.v) { const x = Math.round(X(v)) + 0.5; c.beginPath(); c.moveTo(x, T); c.lineTo(x, T + h); c.stroke(); c.fillText(v.toFixed(dx), x, T + h + 5); }
    c.textAlign = "right"; c.fillText("t [s]", L - 17, T + h + 5);
    c.save();
    c.beginPath(); c.rect(L, T, w, h); c.clip();
    if (opt.under) opt.under(c, X, Y, L, w);
    // one trace per DG: min/max per pixel column when there are more points than pixels
    const cols = Math.max(1, Math.floor(w));
    for (let d = 0; d < (ys[i0] || []).length || d < dcmg.dgCount; d++) {
      c.strokeStyle = color(d); c.lineWidth = 1.4; c.beginPath();
      let pen = false;
      if (i1 - i0 > 2 * cols) {
        let col = -1, mn = 0, mx = 0;
        const flush = () => { if (col >= 0) { const x = L + col; if (!pen) { c.moveTo(x, Y(mn)); pen = true; } else c.lineTo(x, Y(mn)); c.lineTo(x, Y(mx)); } };
        for (let k = i0; k < i1; k++) {
          const y = ys[k][d];
          if (y === null || y === undefined) { flush(); col = -1; pen = false; continue; }
          const cc = Math.floor((t[k] - t0) / win * w);
          if (cc !== col) { flush(); col = cc; mn = mx = y; } else { if (y < mn) mn = y; if (y > mx) mx = y; }
        }
        flush();
      } else {
        for (let k = i0; k < i1; k++) {
          const y = ys[k][d];
          if (y === null || y === undefined) { pen = false; continue; }
          if (!pen) { c.moveTo(X(t[k]), Y(y)); pen = true; } else c.lineTo(X(t[k]), Y(y));
        }
      }
      c.stroke();
    }
    c.restore();
    c.strokeStyle = "#44515e"; c.strokeRect(L + 0.5, T + 0.5, w, h);
    if (!n) { c.fillStyle = "#9aa6b2"; c.textAlign = "center"; c.fillText("waiting for telemetry ...", L + w / 2, T + h / 2); }
  }

  function draw() {
    if (!grid) return;
    const Vref = grid.V_ref, lo5 = grid.V_lo, hi5 = grid.V_hi, bw = hi5 - lo5;
    plot($("vplot"), buf.V, {
      range: (lo, hi) => [Math.min(lo5 - 0.25 * bw, isFinite(lo) ? lo - 0.05 * bw : Infinity),
                          Math.max(hi5 + 0.25 * bw, isFinite(hi) ? hi + 0.05 * bw : -Infinity)],
      under: (c, X, Y, L, w) => {
        c.fillStyle = "rgba(79, 163, 255, 0.10)";
        c.fillRect(L, Y(hi5), w, Y(lo5) - Y(hi5));
        c.strokeStyle = "rgba(79, 163, 255, 0.55)"; c.lineWidth = 1; c.setLineDash([]);
        for (const v of [lo5, hi5]) { c.beginPath(); c.moveTo(L, Y(v)); c.lineTo(L + w, Y(v)); c.stroke(); }
        c.setLineDash([6, 4]); c.strokeStyle = "#c9d1d9";
        c.beginPath(); c.moveTo(L, Y(Vref)); c.lineTo(L + w, Y(Vref)); c.stroke();
        c.setLineDash([1, 3]);
        const seen = new Set();
        Vr.forEach((v, i) => {
          if (v === null || seen.has(v) || Math.abs(v - Vref) < 1e-6) return;
          seen.add(v); c.strokeStyle = color(i);
          c.beginPath(); c.moveTo(L, Y(v)); c.lineTo(L + w, Y(v)); c.stroke();
        });
        c.setLineDash([]);
        c.fillStyle = "rgba(201, 209, 217, 0.8)"; c.textAlign = "left"; c.textBaseline = "bottom";
        c.fillText(`+${(100 * grid.band).toFixed(0)} %`, L + 4, Y(hi5) - 1);
        c.textBaseline = "top"; c.fillText(`-${(100 * grid.band).toFixed(0)} %`, L + 4, Y(lo5) + 1);
      },
    });
    plot($("splot"), buf.s, {
      range: (lo, hi) => {
        if (!isFinite(lo)) return [0, 1];
        const mid = (lo + hi) / 2, span = Math.max(hi - lo, 0.04 * Math.abs(mid), 0.1);
        return [mid - 0.6 * span, mid + 0.6 * span];
      },
    });
  }

  async function init() {
    try {
      const r = await fetch("/api/grid");
      grid = await r.json();
    } catch (e) {
      dcmg.errors++;
      setTimeout(init, 1000);
      return;
    }
    dcmg.grid = grid;
    build();
    draw();
    connect();
  }
  init();
})();
