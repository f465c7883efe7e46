/* sinelab live view: polls api/state and draws the sweeps with Plotly.js.
 *
 * The server's feed (sinelab.sweep.live.feed) sends what changed after the last change
 * number seen: sweeps' meta data and their new points (rows in measured order):
 *   row = {i, f, r: {NAME: [re, im, u, dB, deg]}, s: settled, why, fl: [flags], pl}
 * Per response a card holds a Bode plot (magnitude dB over phase deg, log frequency) and,
 * for an open loop, a Nyquist plot. Every trace carries meta {sweep, response, kind}.
 */
"use strict";

(function () {
  const POLL_MS = 250;          // a point shows within a second
  const DRAWN = (window.sinelabDrawn = []);   // [time_s, response, points drawn] per draw
  const RETRY_MS = 1000;
  const MAX_RETRIES = 5;        // then the page stays as it is: disconnected
  const BAND_K = 2;             // the band: |R| -+ 2 u_c, u_c = u / sqrt 2 (one component)
  const BAND_FLOOR_DB = 40;     // lower band edge at most this far below |R|
  const PALETTE = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b",
                   "#e377c2", "#7f7f7f", "#bcbd22", "#17becf"];
  const PRED_STYLES = {"-pred": "dash", "-fit": "dashdot", "-hb": "dot"};
  const ENDED = ["finished", "interrupted", "failed", "view"];
  const NYQUIST_SPAN = 3;       // the Nyquist view of a large loop: Re -3..1, Im -2..2

  const S = {
    epoch: null, seq: -1, head: null,
    sweeps: new Map(),      // name -> {meta, rows, sorted, colour}
    responses: new Map(),   // name -> {name, expression, unit, open_loop, view, els}
    colours: new Map(), nextColour: 0,
    failures: 0, stopped: false, disconnected: false,
  };

  const $ = (id) => document.getElementById(id);
  const el = (tag, attrs, text) => {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) {
      if (k === "class") e.className = v; else e.setAttribute(k, v);
    }
    if (text !== undefined) e.textContent = text;
    return e;
  };

  // -- sweeps, colours, predictions -----------------------------------------------------
  function predictionOf(name) {
    // [owner, dash] when NAME-pred / NAME-fit / NAME-hb belongs to a measured NAME
    for (const [sfx, dash] of Object.entries(PRED_STYLES)) {
      if (name.endsWith(sfx)) {
        const owner = S.sweeps.get(name.slice(0, -sfx.length));
        if (owner && owner.meta.kind === "measurement") return [owner.meta.name, dash];
      }
    }
    const sw = S.sweeps.get(name);
    if (sw && sw.meta.kind !== "measurement") return [null, "dash"];
    return null;
  }

  function colourOf(name) {
    const pred = predictionOf(name);
    if (pred && pred[0]) return colourOf(pred[0]);
    if (!S.colours.has(name)) {
      S.colours.set(name, PALETTE[S.nextColour % PALETTE.length]);
      S.nextColour += 1;
    }
    return S.colours.get(name);
  }

  function sortedRows(sw) {
    if (!sw.sorted) {
      sw.sorted = sw.rows.map((r, k) => [r, k])
        .sort((a, b) => (a[0].f - b[0].f) || (a[1] - b[1])).map((a) => a[0]);
    }
    return sw.sorted;
  }

  function unwrapDeg(values) {
    const out = [];
    let offset = 0, prev = null;
    for (const v of values) {
      if (v === null || v === undefined) { out.push(null); continue; }
      let w = v + offset;
      if (prev !== null) {
        while (w - prev > 180) { offset -= 360; w -= 360; }
        while (w - prev < -180) { offset += 360; w += 360; }
      }
      out.push(w);
      prev = w;
    }
    return out;
  }

  function rgba(hex, alpha) {
    const n = parseInt(hex.slice(1), 16);
    return `rgba(${(n >> 16) & 255},${(n >> 8) & 255},${n & 255},${alpha})`;
  }

  // -- response cards -----------------------------------------------------------------
  function ensureResponse(r) {
    if (S.responses.has(r.name)) {
      const known = S.responses.get(r.name);
      if (!known.expression && r.expression) { known.expression = r.expression; known.unit = r.unit; titleCard(known); }
      known.open_loop = known.open_loop || r.open_loop;
      return known;
    }
    const entry = {name: r.name, expression: r.expression, unit: r.unit,
                   open_loop: r.open_loop, view: "bode", els: null,
                   visible: true, stale: false};
    S.responses.set(r.name, entry);
    const card = el("section", {class: "card", id: `card-${r.name}`});
    const h = el("h2");
    const title = el("span", {class: "title"});
    const unit = el("span", {class: "unit"});
    h.append(title, unit);
    const bode = el("div", {class: "plot bode", id: `bode-${r.name}`});
    const nyq = el("div", {class: "plot nyquist", id: `nyquist-${r.name}`});
    nyq.hidden = true;
    const tabs = el("span", {class: "tabs"});
    for (const view of ["bode", "nyquist"]) {
      const b = el("button", {type: "button", "data-view": view, "data-response": r.name},
                   view === "bode" ? "Bode" : "Nyquist");
      if (view === "bode") b.classList.add("active");
      b.addEventListener("click", () => setView(entry, view));
      tabs.append(b);
    }
    h.append(tabs);
    card.append(h, bode, nyq);
    $("responses").append(card);
    entry.els = {card, title, unit, bode, nyq, tabs};
    titleCard(entry);
    if (VISIBILITY) VISIBILITY.observe(card);
    return entry;
  }

  // a card off the screen is drawn when it comes into view, not at every new point: a
  // campaign's many responses do not slow the page down
  const VISIBILITY = "IntersectionObserver" in window ? new IntersectionObserver((seen) => {
    for (const e of seen) {
      const entry = S.responses.get(e.target.id.slice("card-".length));
      if (!entry) continue;
      entry.visible = e.isIntersecting;
      if (entry.visible && entry.stale) draw(entry);
    }
  }, {rootMargin: "200px"}) : null;

  function titleCard(entry) {
    const e = entry.els;
    e.title.textContent = entry.expression ? `${entry.name} = ${entry.expression}` : entry.name;
    e.unit.textContent = entry.unit ? `(${entry.unit})` : "";
    e.tabs.hidden = !entry.open_loop;
  }

  function setView(entry, view) {
    entry.view = view;
    const e = entry.els;
    for (const b of e.tabs.querySelectorAll("button")) {
      b.classList.toggle("active", b.dataset.view === view);
    }
    e.bode.hidden = view !== "bode";
    e.nyq.hidden = view !== "nyquist";
    draw(entry);
    Plotly.Plots.resize(view === "bode" ? e.bode : e.nyq);
  }

  // -- traces ---------------------------------------------------------------------------
  function label(sw) {
    let text = sw.meta.name;
    if (sw.meta.status === "running") text += " (measuring)";
    else if (sw.meta.status === "partial") text += " (partial)";
    return text;
  }

  function markerSize(n) {
    // 6 px up to 60 points, down to 3 px from 300 on: dense sweeps stay readable
    return Math.max(3, Math.min(6, 6 - 3 * (n - 60) / 240));
  }

  function symbolOf(row, hollowFlags) {
    const events = row.fl.filter((f) => !hollowFlags.includes(f));
    if (events.length) return "x";
    if (!row.s || row.fl.some((f) => hollowFlags.includes(f))) return "circle-open";
    return "circle";
  }

  function bodeTraces(entry) {
    const hollow = (S.head && S.head.hollow_flags) || [];
    const traces = [];
    const name = entry.name;
    for (const sw of S.sweeps.values()) {
      if (!sw.meta.responses.some((r) => r.name === name) || !sw.rows.length) continue;
      const rows = sortedRows(sw).filter((r) => r.r[name]);
      const colour = colourOf(sw.meta.name);
      const pred = predictionOf(sw.meta.name);
      const f = rows.map((r) => r.f);
      const db = rows.map((r) => r.r[name][3]);
      let ph = unwrapDeg(rows.map((r) => r.r[name][4]));
      const group = sw.meta.name;
      const common = {type: "scatter", x: f, legendgroup: group, customdata: rows.map((r, k) => k),
                      hovertemplate: "%{x:.6g} Hz<extra>" + sw.meta.name + "</extra>"};
      if (pred) {
        const owner = pred[0] && S.sweeps.get(pred[0]);
        if (owner && owner.rows.length && ph.length && ph[0] !== null) {
          // the branch of the measured curve's phase at the first point
          const ref = unwrapDeg(sortedRows(owner).filter((r) => r.r[name]).map((r) => r.r[name][4]));
          if (ref.length && ref[0] !== null) {
            const shift = 360 * Math.round((ref[0] - ph[0]) / 360);
            ph = ph.map((v) => (v === null ? null : v + shift));
          }
        }
        const line = {color: colour, width: 1.6, dash: pred[1]};
        traces.push({...common, mode: "lines", y: db, xaxis: "x", yaxis: "y", line,
                     name: label(sw) + (pred[0] ? "" : " (prediction)"), showlegend: true,
                     uid: `${sw.meta.name}|mag`, meta: {sweep: sw.meta.name, response: name, kind: "mag", prediction: true}});
        traces.push({...common, mode: "lines", y: ph, xaxis: "x2", yaxis: "y2", line,
                     showlegend: false, name: sw.meta.name,
                     uid: `${sw.meta.name}|phase`, meta: {sweep: sw.meta.name, response: name, kind: "phase", prediction: true}});
        continue;
      }
      // the band of BAND_K standard uncertainties of one component
      const bx = [], bhi = [], blo = [], phi = [], plo = [];
      rows.forEach((r, k) => {
        const [re, im, u] = r.r[name];
        if (re === null || im === null || u === null || ph[k] === null) return;
        const m = Math.hypot(re, im);
        if (!(m > 0)) return;
        const du = BAND_K * u / Math.SQRT2;
        bx.push(r.f);
        bhi.push(20 * Math.log10(m + du));
        blo.push(20 * Math.log10(Math.max(m - du, m * Math.pow(10, -BAND_FLOOR_DB / 20))));
        const w = Math.min(du / m * 180 / Math.PI, 180);
        phi.push(ph[k] + w);
        plo.push(ph[k] - w);
      });
      const band = {type: "scatter", mode: "lines", fill: "toself", fillcolor: rgba(colour, 0.16),
                    line: {width: 0, color: colour}, hoverinfo: "skip", showlegend: false,
                    legendgroup: group, x: bx.concat(bx.slice().reverse())};
      traces.push({...band, xaxis: "x", yaxis: "y", y: bhi.concat(blo.slice().reverse()),
                   name: sw.meta.name + " band", uid: `${sw.meta.name}|band-mag`, meta: {sweep: sw.meta.name, response: name, kind: "band-mag"}});
      traces.push({...band, xaxis: "x2", yaxis: "y2", y: phi.concat(plo.slice().reverse()),
                   name: sw.meta.name + " band", uid: `${sw.meta.name}|band-phase`, meta: {sweep: sw.meta.name, response: name, kind: "band-phase"}});
      const symbols = rows.map((r) => symbolOf(r, hollow));
      const marker = {color: colour, size: markerSize(rows.length), symbol: symbols,
                      line: {color: colour, width: 1.2}};
      const line = {color: colour, width: 1.5};
      traces.push({...common, mode: "lines+markers", y: db, xaxis: "x", yaxis: "y", line, marker,
                   name: label(sw), showlegend: true,
                   uid: `${sw.meta.name}|mag`, meta: {sweep: sw.meta.name, response: name, kind: "mag"}});
      traces.push({...common, mode: "lines+markers", y: ph, xaxis: "x2", yaxis: "y2", line, marker,
                   name: sw.meta.name, showlegend: false,
                   uid: `${sw.meta.name}|phase`, meta: {sweep: sw.meta.name, response: name, kind: "phase"}});
    }
    return traces;
  }

  function bodeLayout(entry) {
    const ref = entry.unit && entry.unit !== "1" ? ` re 1 ${entry.unit}` : "";
    return {
      uirevision: "keep", height: 540, margin: {l: 72, r: 16, t: 8, b: 48},
      hovermode: "closest", font: {size: 12},
      legend: {orientation: "h", x: 0, y: -0.13, yanchor: "top", font: {size: 11}},
      xaxis: {type: "log", anchor: "y", matches: "x2", showticklabels: false, dtick: 1,
              gridcolor: "#d5dae2", minor: {dtick: "D1", showgrid: true, gridcolor: "#eef1f5"}},
      yaxis: {domain: [0.40, 1], title: {text: `|${entry.name}| [dB${ref}]`},
              gridcolor: "#e3e7ed", zeroline: false},
      xaxis2: {type: "log", anchor: "y2", title: {text: "frequency [Hz]", standoff: 4},
               dtick: 1, gridcolor: "#d5dae2", exponentformat: "none",
               minor: {dtick: "D1", showgrid: true, gridcolor: "#eef1f5"}},
      yaxis2: {domain: [0, 0.34], title: {text: `arg ${entry.name} [deg]`},
               gridcolor: "#e3e7ed", zeroline: false},
    };
  }

  function nyquistTraces(entry) {
    const traces = [];
    const name = entry.name;
    const circle = [];
    for (let k = 0; k <= 120; k++) circle.push(2 * Math.PI * k / 120);
    traces.push({type: "scatter", mode: "lines", x: circle.map(Math.cos), y: circle.map(Math.sin),
                 line: {color: "#9aa3af", width: 1, dash: "dot"}, hoverinfo: "skip",
                 name: "unit circle", showlegend: false, meta: {kind: "reference"}});
    traces.push({type: "scatter", mode: "markers", x: [-1], y: [0], hoverinfo: "skip",
                 marker: {symbol: "cross-thin", size: 14, line: {color: "#000", width: 2}},
                 name: "-1", showlegend: false, meta: {kind: "reference"}});
    const hollow = (S.head && S.head.hollow_flags) || [];
    for (const sw of S.sweeps.values()) {
      if (!sw.meta.responses.some((r) => r.name === name) || !sw.rows.length) continue;
      const rows = sortedRows(sw).filter((r) => r.r[name]);
      const colour = colourOf(sw.meta.name);
      const pred = predictionOf(sw.meta.name);
      const t = {type: "scatter", x: rows.map((r) => r.r[name][0]), y: rows.map((r) => r.r[name][1]),
                 customdata: rows.map((r, k) => k), legendgroup: sw.meta.name, name: label(sw),
                 hovertemplate: "%{x:.4g} %{y:+.4g}j<extra>" + sw.meta.name + "</extra>",
                 uid: `${sw.meta.name}|nyquist`, meta: {sweep: sw.meta.name, response: name, kind: "nyquist", prediction: !!pred}};
      if (pred) {
        t.mode = "lines";
        t.line = {color: colour, width: 1.6, dash: pred[1]};
      } else {
        t.mode = "lines+markers";
        t.line = {color: colour, width: 1.5};
        t.marker = {color: colour, size: markerSize(rows.length),
                    symbol: rows.map((r) => symbolOf(r, hollow)),
                    line: {color: colour, width: 1.2}};
      }
      traces.push(t);
    }
    return traces;
  }

  function nyquistLayout(entry, traces) {
    // the loop near -1 is what matters (the margins); a loop with a large gain is shown
    // there first, as the report's Nyquist figure: Re -3..1, Im -2..2 (autoscale: all)
    let far = false;
    for (const t of traces) {
      if (!t.meta || t.meta.kind !== "nyquist") continue;
      t.x.forEach((x, k) => { if (Math.hypot(x || 0, t.y[k] || 0) > 4 * NYQUIST_SPAN) far = true; });
    }
    const layout = {
      uirevision: "keep", height: 540, margin: {l: 72, r: 16, t: 24, b: 48},
      hovermode: "closest", font: {size: 12},
      legend: {orientation: "h", x: 0, y: -0.13, yanchor: "top", font: {size: 11}},
      xaxis: {title: {text: `Re ${entry.name}`}, gridcolor: "#e3e7ed", zerolinecolor: "#b8c0cc"},
      yaxis: {title: {text: `Im ${entry.name}`}, gridcolor: "#e3e7ed", zerolinecolor: "#b8c0cc",
              scaleanchor: "x", scaleratio: 1},
    };
    if (far) {
      layout.xaxis.range = [-NYQUIST_SPAN, NYQUIST_SPAN / 3];
      layout.yaxis.range = [-2 * NYQUIST_SPAN / 3, 2 * NYQUIST_SPAN / 3];
      layout.annotations = [{text: "near the critical point -1; autoscale (the toolbar) shows all",
                             xref: "paper", yref: "paper", x: 0, y: 1.0, yanchor: "bottom",
                             showarrow: false, font: {size: 11, color: "#5b6677"}}];
    }
    return layout;
  }

  const CONFIG = {responsive: true, displaylogo: false, showLink: false, showSendToCloud: false,
                  modeBarButtonsToRemove: ["lasso2d", "select2d"],
                  toImageButtonOptions: {format: "svg", filename: "sinelab-bode"}};

  function draw(entry) {
    if (!entry.visible) { entry.stale = true; return; }
    entry.stale = false;
    const e = entry.els;
    if (entry.view === "nyquist") {
      const traces = nyquistTraces(entry);
      Plotly.react(e.nyq, traces, nyquistLayout(entry, traces), CONFIG);
      if (!e.nyq.dataset.hooked) { hookHover(e.nyq); e.nyq.dataset.hooked = "1"; }
    } else {
      Plotly.react(e.bode, bodeTraces(entry), bodeLayout(entry), CONFIG);
      if (!e.bode.dataset.hooked) { hookHover(e.bode); e.bode.dataset.hooked = "1"; }
    }
  }

  // -- the cursor readout ---------------------------------------------------------------
  function hookHover(div) {
    div.on("plotly_hover", (ev) => {
      const p = ev && ev.points && ev.points[0];
      if (!p || !p.data || !p.data.meta || !p.data.meta.sweep) return;
      showReadout(p.data.meta, p.pointNumber);
    });
  }

  function fmt(v, how) {
    if (v === null || v === undefined || !isFinite(v)) return "\u2013";
    if (how === "f") return Number(v).toPrecision(7);
    if (how === "db") return Number(v).toFixed(3);
    if (how === "deg") return Number(v).toFixed(2);
    return Number(v).toPrecision(4);
  }

  function showReadout(meta, k) {
    const sw = S.sweeps.get(meta.sweep);
    if (!sw) return;
    const rows = sortedRows(sw).filter((r) => r.r[meta.response]);
    const row = rows[k];
    if (!row) return;
    const [, , u, db, deg] = row.r[meta.response];
    const resp = S.responses.get(meta.response) || {unit: ""};
    const flags = row.fl.slice();
    if (!row.s) flags.push("unsettled" + (row.why ? ` (${row.why})` : ""));
    const out = $("readout");
    out.textContent = "";
    out.dataset.sweep = meta.sweep;
    out.dataset.response = meta.response;
    out.dataset.index = String(row.i);
    const part = (key, field, value, unit) => {
      const wrap = el("span", {class: "item"});
      wrap.append(el("span", {class: "k"}, key + " = "), el("span", {class: "v", "data-field": field}, value));
      if (unit) wrap.append(" " + unit);
      out.append(wrap, el("span", {class: "sep"}, "|"));
    };
    out.append(el("span", {class: "v", "data-field": "sweep"}, meta.sweep),
               el("span", {class: "sep"}, "|"));
    part("f", "f", fmt(row.f, "f"), "Hz");
    part(`|${meta.response}|`, "mag_db", fmt(db, "db"), "dB");
    part(`\u2220${meta.response}`, "phase_deg", fmt(deg, "deg"), "deg");
    part("u", "u", fmt(u, "u"), resp.unit || "");
    if (row.pl) part("placed", "placement", row.pl, "");
    const fl = el("span", {class: "item"});
    fl.append(el("span", {class: "k"}, "flags: "),
              el("span", {class: "v", "data-field": "flags"}, flags.length ? flags.join(", ") : "none"));
    out.append(fl);
  }

  // -- the head: state, progress, sweeps ------------------------------------------------
  function showState(text, cls) {
    const s = $("state");
    s.textContent = text;
    s.className = `state state-${cls}`;
  }

  function renderHead() {
    const h = S.head;
    if (!h) return;
    document.title = `sinelab ${h.mode === "view" ? "view" : "live"}: ${h.title}`;
    $("title").textContent = h.title || (h.mode === "view" ? "sweep view" : "live view");
    if (!S.disconnected) {
      const texts = {waiting: "waiting for the first point", running: "measuring",
                     finished: "finished", interrupted: "interrupted", failed: "failed",
                     view: "finished files"};
      let text = texts[h.state] || h.state;
      if (h.message) text += `: ${h.message}`;
      showState(text, h.state);
    }
    const p = h.progress;
    const count = $("progress-count");
    if (p.auto) {
      count.textContent = `${p.done} points (${p.total} planned, up to ${p.max})`;
    } else {
      count.textContent = `${p.done}/${p.total} points`;
    }
    const frac = p.total ? Math.min(p.done / (p.auto && p.max ? p.max : p.total), 1) : 0;
    $("bar-fill").style.width = `${(ENDED.includes(h.state) && h.state !== "interrupted" && h.state !== "failed" ? 1 : frac) * 100}%`;
    let eta = "";
    if (h.state === "running" || h.state === "waiting") eta = p.eta ? `ETA ${p.eta}` : "ETA estimating";
    else if (h.state === "view") eta = S.sweeps.size === 1 ? "1 sweep" : `${S.sweeps.size} sweeps`;
    else eta = `${h.state} after ${elapsed(h.elapsed_s)}`;
    $("progress-eta").textContent = eta;
    $("progress-line").textContent = p.text || "";
    renderSweeps();
  }

  function elapsed(s) {
    if (!(s >= 0)) return "";
    if (s < 60) return `${s.toFixed(1)} s`;
    const m = Math.floor(s / 60), r = Math.round(s - 60 * m);
    return `${m} min ${String(r).padStart(2, "0")} s`;
  }

  function renderSweeps() {
    const body = document.querySelector("#sweeps tbody");
    body.textContent = "";
    for (const sw of S.sweeps.values()) {
      const m = sw.meta;
      const tr = el("tr", {"data-sweep": m.name});
      if (m.status === "running") tr.classList.add("running");
      const sw_td = el("td");
      const pred = predictionOf(m.name);
      const swatch = el("span", {class: "swatch" + (pred ? " dashed" : "")});
      swatch.style.background = colourOf(m.name);
      swatch.style.borderColor = colourOf(m.name);
      sw_td.append(swatch);
      const status = m.status === "running" ? "measuring" : m.status;
      const n = m.planned && m.kind === "measurement" ? `${m.n}/${m.planned}` : `${m.n}`;
      tr.append(sw_td, el("td", {}, m.name), el("td", {}, m.group || ""),
                el("td", {class: `status status-${m.status}`}, status),
                el("td", {class: "num"}, n), el("td", {}, m.kind));
      body.append(tr);
    }
  }

  // -- applying a snapshot ----------------------------------------------------------------
  function reset() {
    for (const r of S.responses.values()) {
      Plotly.purge(r.els.bode);
      Plotly.purge(r.els.nyq);
    }
    $("responses").textContent = "";
    S.sweeps.clear();
    S.responses.clear();
    S.colours.clear();
    S.nextColour = 0;
  }

  function apply(snap) {
    if (snap.full || snap.epoch !== S.epoch) {
      if (S.epoch !== null) reset();
      S.epoch = snap.epoch;
    }
    const dirty = new Set();
    for (const meta of snap.sweeps) {
      let sw = S.sweeps.get(meta.name);
      if (!sw) {
        sw = {meta, rows: [], sorted: null};
        S.sweeps.set(meta.name, sw);
      }
      const was = sw.meta;
      sw.meta = meta;
      for (const r of meta.responses) ensureResponse(r);
      if (was.status !== meta.status || was === meta) meta.responses.forEach((r) => dirty.add(r.name));
    }
    for (const [name, part] of Object.entries(snap.points)) {
      const sw = S.sweeps.get(name);
      if (!sw) continue;
      if (sw.rows.length !== part.start) sw.rows.length = Math.min(sw.rows.length, part.start);
      for (const row of part.rows) sw.rows.push(row);
      sw.sorted = null;
      sw.meta.responses.forEach((r) => dirty.add(r.name));
    }
    S.seq = snap.seq;
    S.head = snap;
    renderHead();
    for (const name of dirty) {
      const entry = S.responses.get(name);
      if (entry) {
        draw(entry);
        // when each response's points were drawn (epoch seconds, points on its magnitude
        // plot): what the page itself can say about its latency (the tests read it)
        DRAWN.push([Date.now() / 1000, name, drawnPoints(name)]);
      }
    }
  }

  function drawnPoints(name) {
    const gd = document.getElementById(`bode-${name}`);
    if (!gd || !gd.data) return 0;
    return gd.data.filter((t) => t.meta && t.meta.kind === "mag")
      .reduce((n, t) => n + t.x.length, 0);
  }

  // -- polling ----------------------------------------------------------------------------
  async function poll() {
    const started = performance.now();
    let delay = POLL_MS;
    try {
      const q = `since=${S.seq}` + (S.epoch ? `&epoch=${encodeURIComponent(S.epoch)}` : "");
      const resp = await fetch(`api/state?${q}`, {cache: "no-store"});
      if (!resp.ok) throw new Error(`HTTP ${resp.status}`);
      const snap = await resp.json();
      S.failures = 0;
      S.disconnected = false;
      apply(snap);
      if (ENDED.includes(snap.state)) { S.stopped = true; return; }
      // every POLL_MS from the start of this poll, drawing included (not after it)
      delay = Math.max(50, POLL_MS - (performance.now() - started));
    } catch (err) {
      S.failures += 1;
      S.disconnected = true;
      showState("disconnected: the data shown are the last received", "disconnected");
      if (S.failures > MAX_RETRIES) { S.stopped = true; return; }
      delay = RETRY_MS;
    }
    setTimeout(poll, delay);
  }

  poll();
})();
