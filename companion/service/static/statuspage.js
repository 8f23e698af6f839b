// The live status page of `companion run` (companion/service/statuspage.py serves it).
// No libraries, no network beyond this host: the first snapshot from /status, then every new
// one from the server-sent event stream /events (the browser reconnects by itself).
// Everything from the service is written with textContent, never parsed as HTML.
"use strict";

(function () {
  const SVG = "http://www.w3.org/2000/svg";
  const VIEW = 640; // the plot's viewBox side, in SVG units
  const MARGIN = 44;
  const PALETTE = ["#e8590c", "#1c7ed6", "#2f9e44", "#ae3ec9", "#f08c00", "#0c8599", "#c2255c"];
  const colours = new Map();
  let last = null;
  let lastAt = 0;
  let intervalS = 0.5;

  const $ = (id) => document.getElementById(id);

  function colourOf(source) {
    if (!colours.has(source)) colours.set(source, PALETTE[colours.size % PALETTE.length]);
    return colours.get(source);
  }

  function el(tag, attrs, text) {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
    if (text !== undefined && text !== null) e.textContent = String(text);
    return e;
  }

  function svg(tag, attrs) {
    const e = document.createElementNS(SVG, tag);
    for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
    return e;
  }

  function fmt(x, digits) {
    if (x === null || x === undefined) return "–";
    if (typeof x !== "number") return String(x);
    return x.toFixed(digits === undefined ? 2 : digits);
  }

  function niceStep(span) {
    const raw = span / 6;
    const p = Math.pow(10, Math.floor(Math.log10(raw)));
    for (const m of [1, 2, 5, 10]) if (m * p >= raw) return m * p;
    return 10 * p;
  }

  // -- the plot: east to the right, north up, one metre the same length on both axes ------
  function drawPlot(s) {
    const track = s.track || [];
    const fixes = s.fixes || [];
    const pts = [];
    for (const p of track) pts.push([p[1], p[2]]);
    for (const f of fixes) pts.push([f[2], f[3]]);
    if (s.now) pts.push([s.now.north_m, s.now.east_m]);
    let nMin = -5, nMax = 5, eMin = -5, eMax = 5;
    if (pts.length) {
      nMin = Math.min(...pts.map((p) => p[0]));
      nMax = Math.max(...pts.map((p) => p[0]));
      eMin = Math.min(...pts.map((p) => p[1]));
      eMax = Math.max(...pts.map((p) => p[1]));
    }
    const span = Math.max(nMax - nMin, eMax - eMin, 2) * 1.1;
    const nMid = (nMin + nMax) / 2, eMid = (eMin + eMax) / 2;
    const k = (VIEW - 2 * MARGIN) / span; // SVG units per metre
    const x = (e) => MARGIN + (e - eMid) * k + (VIEW - 2 * MARGIN) / 2;
    const y = (n) => VIEW - MARGIN - ((n - nMid) * k + (VIEW - 2 * MARGIN) / 2);

    const grid = $("grid");
    grid.replaceChildren();
    grid.appendChild(svg("rect", { x: MARGIN, y: MARGIN, width: VIEW - 2 * MARGIN,
      height: VIEW - 2 * MARGIN, class: "frame" }));
    const step = niceStep(span);
    const lo = (c) => Math.ceil((c - span / 2) / step) * step;
    for (let e = lo(eMid); e <= eMid + span / 2; e += step) {
      grid.appendChild(svg("line", { x1: x(e), x2: x(e), y1: MARGIN, y2: VIEW - MARGIN,
        class: Math.abs(e) < step / 1e6 ? "axis" : "gridline" }));
      const t = svg("text", { x: x(e), y: VIEW - MARGIN + 16, class: "tick", "text-anchor": "middle" });
      t.textContent = fmt(e, step < 1 ? 1 : 0);
      grid.appendChild(t);
    }
    for (let n = lo(nMid); n <= nMid + span / 2; n += step) {
      grid.appendChild(svg("line", { x1: MARGIN, x2: VIEW - MARGIN, y1: y(n), y2: y(n),
        class: Math.abs(n) < step / 1e6 ? "axis" : "gridline" }));
      const t = svg("text", { x: MARGIN - 6, y: y(n) + 4, class: "tick", "text-anchor": "end" });
      t.textContent = fmt(n, step < 1 ? 1 : 0);
      grid.appendChild(t);
    }
    const en = svg("text", { x: VIEW - MARGIN, y: VIEW - 8, class: "axislabel", "text-anchor": "end" });
    en.textContent = "east (m) →";
    grid.appendChild(en);
    const nn = svg("text", { x: 8, y: MARGIN - 10, class: "axislabel" });
    nn.textContent = "↑ north (m)";
    grid.appendChild(nn);

    const fx = $("fixes");
    fx.replaceChildren();
    const counts = new Map();
    const kinds = new Map();
    // References (RTK: evaluation only, never an input) first, small, under the fixes.
    const ordered = fixes.filter((f) => f[5] === "reference").concat(fixes.filter((f) => f[5] !== "reference"));
    for (const f of ordered) {
      const [t, source, n, e, acc, kind] = f;
      counts.set(source, (counts.get(source) || 0) + 1);
      kinds.set(source, kind);
      const c = svg("circle", { cx: x(e), cy: y(n), r: kind === "reference" ? 1.8 : 3.5,
        class: `fix ${kind}`, "data-source": source, "data-kind": kind, fill: colourOf(source) });
      const title = svg("title");
      title.textContent = `${source} (${kind}) t=${fmt(t, 1)} N ${fmt(n)} E ${fmt(e)}` +
        (acc === null ? "" : ` ±${fmt(acc)} m`);
      c.appendChild(title);
      fx.appendChild(c);
    }

    const line = $("track");
    line.setAttribute("points", track.map((p) => `${x(p[2]).toFixed(1)},${y(p[1]).toFixed(1)}`).join(" "));
    line.setAttribute("data-n", String(track.length));

    const cur = $("current");
    cur.replaceChildren();
    if (s.now) {
      const cx = x(s.now.east_m), cy = y(s.now.north_m);
      const sigma = s.engine && s.engine.sigma_m;
      if (sigma) cur.appendChild(svg("circle", { cx, cy, r: Math.max(sigma * k, 2), class: "sigma" }));
      if (s.now.heading_deg !== null && s.now.heading_deg !== undefined) {
        const h = (s.now.heading_deg * Math.PI) / 180;
        cur.appendChild(svg("line", { x1: cx, y1: cy, x2: cx + 22 * Math.sin(h), y2: cy - 22 * Math.cos(h),
          class: "heading" }));
      }
      cur.appendChild(svg("circle", { cx, cy, r: 5, class: "vehicle", id: "vehicle" }));
    }
    $("plot-caption").textContent =
      `local frame, north up; grid ${fmt(step, step < 1 ? 1 : 0)} m; ${track.length} track points` +
      (s.track_spacing_s ? ` (every ${fmt(s.track_spacing_s, 2)} s)` : "");

    const legend = $("legend");
    legend.replaceChildren();
    const item = (cls, colour, label) => {
      const span = el("span", { class: "item" });
      const sw = el("span", { class: `swatch ${cls}` });
      if (colour) sw.style.background = colour;
      span.appendChild(sw);
      span.appendChild(document.createTextNode(label));
      legend.appendChild(span);
    };
    item("track", null, "estimate");
    item("vehicle", null, "now (circle: 1σ)");
    for (const [source, n] of counts) {
      item("fix", colourOf(source), `${source} ${kinds.get(source) === "reference" ? "reference" : "fixes"} (${n})`);
    }
  }

  // -- the panels ----------------------------------------------------------------------------
  function dl(id, rows) {
    const d = $(id);
    d.replaceChildren();
    for (const [k, v, state, title] of rows) {
      d.appendChild(el("dt", {}, k));
      const attrs = state ? { "data-state": state } : {};
      if (title) attrs.title = title;
      const dd = el("dd", attrs, v);
      d.appendChild(dd);
    }
  }

  function counts(obj) {
    const entries = Object.entries(obj || {});
    if (!entries.length) return "–";
    return entries.map(([k, v]) => `${k} ${v}`).join(", ");
  }

  function drawEngine(s) {
    const e = s.engine || {};
    const lat = s.latency_ms;
    dl("engine", [
      ["state", e.state, e.state],
      ["σ (1-sigma)", e.sigma_m === null || e.sigma_m === undefined ? "–" : `${fmt(e.sigma_m)} m`],
      ["position", e.north_m === null || e.north_m === undefined ? "–"
        : `N ${fmt(e.north_m)}  E ${fmt(e.east_m)} m`],
      ["heading", s.now && s.now.heading_deg !== null ? `${fmt(s.now.heading_deg, 1)}°` : "–"],
      ["model", `${e.model} (α ${fmt(e.alpha)}, β ${fmt(e.beta)})`],
      ["engine", e.engine ? `${e.engine}${e.default ? " (bundled default)" : " (not the default)"}` +
        (e.weight ? `, weight ${e.weight}` : "") : "–"],
      ["sent", e.output ? `σ ${fmt(e.output.sigma_m)} m, pending correction ${fmt(e.output.pending_m)} m`
        : "–"],
      ["steps", `${e.steps} (lost ${e.lost_steps})`],
      ["fixes used", counts(e.fixes)],
      ["solutions", s.solutions],
      // The ticks that wrote MAVLink bytes when there are any (what the autopilot waits on).
      ["latency", !lat ? "–" : lat.wrote_bytes && lat.wrote_bytes.n
        ? `p50 ${fmt(lat.wrote_bytes.p50)} / p99 ${fmt(lat.wrote_bytes.p99)} ms sending`
        : `p50 ${fmt(lat.p50)} / p99 ${fmt(lat.p99)} ms`],
    ]);
    const badge = $("engine-badge");
    badge.textContent = `engine: ${e.state || "?"}`;
    badge.setAttribute("data-state", e.state || "unknown");
  }

  function drawMavlink(s) {
    const m = s.mavlink;
    const badge = $("link-badge");
    if (!m) {
      dl("mavlink", [["link", "not configured"]]);
      badge.textContent = "MAVLink: off";
      badge.setAttribute("data-state", "off");
      return;
    }
    const up = m.link_up ? "up" : "down";
    dl("mavlink", [
      ["link", `${up} (${m.connection})`, up],
      ["autopilot", m.autopilot_address || "–"],
      ["origin", `${m.origin}${m.origin_source ? ` (${m.origin_source})` : ""}`, m.origin],
      ["position accepted", `${m.position_accepted} (` + (m.ekf_flags === null || m.ekf_flags === undefined
        ? "no EKF_STATUS_REPORT" : `EKF flags 0x${m.ekf_flags.toString(16).padStart(4, "0")}`) + ")",
        m.position_accepted],
      ["sent", counts(m.sent)],
      ["received", counts(m.received)],
      ["skipped", (Object.keys(m.skipped || {}).length ? counts(m.skipped) : "none") +
        (m.recent ? ` (last ${fmt(m.recent.s, 0)} s: ` +
          `${Object.keys(m.recent.skipped || {}).length ? counts(m.recent.skipped) : "none"})` : "")],
    ]);
    badge.textContent = `MAVLink: ${up}`;
    badge.setAttribute("data-state", up);
  }

  // The headline: green only when positions are sent and the vehicle's EKF uses them (the
  // rule is companion/service/headline.py's; the page only shows its verdict).
  const LEVEL_TEXT = { ok: "OK", warn: "CHECK", bad: "NOT OK", unknown: "…" };

  function showHeadline(level, reason, all) {
    const h = $("headline");
    h.setAttribute("data-level", level);
    h.title = all && all.length ? all.join("\n") : reason;
    $("headline-level").textContent = LEVEL_TEXT[level] || level;
    $("headline-reason").textContent = reason;
  }

  function drawHeadline(s) {
    const h = s.headline || { level: "unknown", reason: "no verdict in the status", reasons: [] };
    // The reason first, then the next two problems: "origin failed · no position sent: ...".
    const shown = h.reasons && h.reasons.length ? h.reasons.slice(0, 3) : [h.reason];
    const more = h.reasons && h.reasons.length > 3 ? ` (+${h.reasons.length - 3} more)` : "";
    showHeadline(h.level, shown.join(" · ") + more, h.reasons);
  }

  function latlon(lat, lon) {
    if (lat === null || lat === undefined || lon === null || lon === undefined) return "–";
    return `${fmt(Math.abs(lat), 6)}° ${lat < 0 ? "S" : "N"}, ${fmt(Math.abs(lon), 6)}° ${lon < 0 ? "W" : "E"}`;
  }

  function drawVehicle(s) {
    const v = s.vehicle || {};
    const d = v.dvl;
    const ap = v.autopilot;
    const rows = [
      ["depth", v.depth_m === null || v.depth_m === undefined ? "–" : `${fmt(v.depth_m)} m`],
      ["lat / lon", latlon(v.latitude_deg, v.longitude_deg)],
    ];
    if (d) {
      const vel = d.velocity_body_mps || [];
      rows.push(["DVL velocity", `${fmt(d.speed_mps)} m/s (fwd ${fmt(vel[0])}, right ${fmt(vel[1])}, ` +
        `down ${fmt(vel[2])})${d.valid ? "" : " invalid"}`, d.valid && d.used ? null : "degraded"]);
      rows.push(["bottom lock", `${d.bottom_lock ? "yes" : "no"}` +
        (d.altitude_m === null || d.altitude_m === undefined ? "" : `, altitude ${fmt(d.altitude_m)} m`) +
        ` (${fmt(d.age_s, 1)} s ago${d.used ? "" : ", not used: stale"})`, d.bottom_lock ? "ok" : "degraded"]);
    } else {
      rows.push(["DVL velocity", "no DVL data yet"]);
      rows.push(["bottom lock", "–"]);
    }
    const age = v.last_fix_age_s;
    rows.push(["last fix used", age === null || age === undefined ? "none yet"
      : `${fmt(age, 1)} s ago (${v.last_fix_kind})`]);
    if (ap) {
      const known = ap.depth_m !== null || ap.latitude_deg !== null;
      rows.push(["vehicle says", known ? `depth ${ap.depth_m === null ? "–" : `${fmt(ap.depth_m)} m`}, ` +
        latlon(ap.latitude_deg, ap.longitude_deg) : "no depth or GLOBAL_POSITION_INT yet"]);
    }
    dl("position", rows);
  }

  function drawService(s) {
    const o = s.origin;
    const lg = s.logging || {};
    const p = s.status_page || {};
    dl("service", [
      ["local origin", o ? `${fmt(o.latitude_deg, 7)}°, ${fmt(o.longitude_deg, 7)}°` : "not set yet"],
      ["field log", `${lg.state || "–"}${lg.dir ? ` (${lg.dir})` : ""}`, lg.state],
      ["overrides", (s.engine && s.engine.overrides && s.engine.overrides.length)
        ? `${s.engine.overrides.length}: ${s.engine.overrides[0]}${s.engine.overrides.length > 1 ? " …" : ""}`
        : "none", null, s.engine && s.engine.overrides ? s.engine.overrides.join("\n") : null],
      ["page clients", `${p.streams ?? "–"} (errors: ${counts(p.errors)})`],
    ]);
  }

  function drawSources(s) {
    const body = $("sources").tBodies[0];
    body.replaceChildren();
    const transports = s.transports || {};
    for (const [name, src] of Object.entries(s.sources || {})) {
      const tr = el("tr", { class: "source", "data-source": name, "data-state": src.state });
      const c = src.clock || {};
      const events = [];
      for (const k of ["dropped", "duplicates", "out_of_order", "jumps", "wraps"]) {
        if (c[k]) events.push(`${k.replace("_", " ")} ${c[k]}`);
      }
      const t = transports[name];
      let transport = "–";
      if (t) {
        const errs = Object.values(t.errors || {}).reduce((a, b) => a + b, 0);
        transport = `${t.open ? "open" : "closed"}${t.reopens ? `, ${t.reopens} reopens` : ""}` +
          `${errs ? `, ${errs} errors` : ""}`;
      }
      tr.appendChild(el("td", { class: "name" }, name));
      const st = el("td", {});
      st.appendChild(el("span", { class: "state", "data-state": src.state }, src.state));
      tr.appendChild(st);
      tr.appendChild(el("td", { class: "num" }, fmt(src.age_s, 2)));
      tr.appendChild(el("td", { class: "num rate" }, fmt(src.rate_hz, 1)));
      tr.appendChild(el("td", { class: "num" }, src.decoded));
      tr.appendChild(el("td", { class: "num" }, src.rejected));
      tr.appendChild(el("td", { class: "num" }, `${fmt(100 * (src.recent_reject_share || 0), 1)} %`));
      tr.appendChild(el("td", { class: "reasons" }, counts(src.rejected_by_reason)));
      tr.appendChild(el("td", { class: "num" }, fmt(c.skew_ppm, 1)));
      tr.appendChild(el("td", { class: "num" }, fmt(c.jitter_ms, 2)));
      tr.appendChild(el("td", {}, events.length ? events.join(", ") : "–"));
      tr.appendChild(el("td", {}, transport));
      body.appendChild(tr);
    }
    if (s.logging) {
      const tr = el("tr", { class: "health", "data-source": "logging", "data-state": s.logging.state });
      tr.appendChild(el("td", { class: "name" }, "logging"));
      const st = el("td", {});
      st.appendChild(el("span", { class: "state", "data-state": s.logging.state }, s.logging.state));
      tr.appendChild(st);
      tr.appendChild(el("td", { colspan: "10" }, s.logging.reason || s.logging.dir || ""));
      body.appendChild(tr);
    }
  }

  function drawMessages(s) {
    const body = $("messages").tBodies[0];
    body.replaceChildren();
    const msgs = (s.messages || []).slice().reverse();
    if (!msgs.length) {
      body.appendChild(el("tr", {}, "")).appendChild(el("td", { colspan: "4", class: "empty" }, "none yet"));
    }
    for (const m of msgs) {
      const tr = el("tr", { class: `msg ${m.kind}` });
      tr.appendChild(el("td", { class: "time" }, new Date(m.utc * 1000).toISOString().slice(11, 19)));
      tr.appendChild(el("td", {}, m.kind));
      tr.appendChild(el("td", {}, m.severity === null || m.severity === undefined ? "" : m.severity));
      tr.appendChild(el("td", {}, m.text));
      body.appendChild(tr);
    }
    if (s.mavlink && s.mavlink.last_statustext && !msgs.some((m) => m.kind === "received")) {
      const tr = el("tr", { class: "msg received" });
      tr.appendChild(el("td", {}, ""));
      tr.appendChild(el("td", {}, "received"));
      tr.appendChild(el("td", {}, ""));
      tr.appendChild(el("td", {}, s.mavlink.last_statustext));
      body.appendChild(tr);
    }
  }

  function render(s) {
    if (!s || s.starting) return;
    last = s;
    lastAt = Date.now();
    drawHeadline(s);
    drawPlot(s);
    drawVehicle(s);
    drawEngine(s);
    drawMavlink(s);
    drawService(s);
    drawSources(s);
    drawMessages(s);
    const p = s.status_page || {};
    if (p.interval_s) intervalS = p.interval_s;
    $("footer").textContent =
      `status page ${p.url || ""} · snapshot every ${fmt(intervalS, 2)} s · service clock ${fmt(s.t_monotonic_s, 1)} s` +
      (s.stopped ? " · service stopped" : "");
    document.body.setAttribute("data-updated", s.updated_utc || "");
    tickAge();
  }

  function tickAge() {
    const u = $("updated");
    if (!last) return;
    const age = (Date.now() - lastAt) / 1000;
    u.textContent = `updated ${(last.updated_utc || "").slice(11, 19)} UTC` +
      (age > 3 * intervalS + 1 ? ` (${age.toFixed(0)} s ago)` : "");
    u.setAttribute("data-stale", age > 3 * intervalS + 1 ? "true" : "false");
    if (age > 3 * intervalS + 1) {
      showHeadline("bad", `no update from the service for ${age.toFixed(0)} s`, []);
    }
  }

  function setConn(state, text) {
    const c = $("conn");
    c.setAttribute("data-state", state);
    c.textContent = text;
  }

  function connect() {
    if (!window.EventSource) {
      setConn("polling", "polling");
      setInterval(() => fetch("status").then((r) => r.json()).then(render).catch(() => {}), 2000);
      return;
    }
    const es = new EventSource("events");
    es.onopen = () => setConn("live", "live");
    es.onerror = () => setConn("reconnecting", "reconnecting…");
    es.addEventListener("status", (ev) => {
      setConn("live", "live");
      render(JSON.parse(ev.data));
    });
  }

  fetch("status")
    .then((r) => r.json())
    .then(render)
    .catch(() => setConn("reconnecting", "service not answering"));
  connect();
  setInterval(tickAge, 1000);
})();
