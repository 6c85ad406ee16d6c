// The zmpc dashboard: the sessions at a glance, and a live page per session. Talks
// only to this server's admin API; with a token, the login's cookie authorises it.
"use strict";

const zmpc = (() => {
  const LIVE_AGE_S = 2;
  const WRITE_HEADERS = { "Content-Type": "application/json", "X-Zmpc-Dashboard": "1" };

  function toLogin() {
    const next = encodeURIComponent(location.pathname);
    location.href = `/login?next=${next}`;
  }

  async function api(path, options = {}) {
    const response = await fetch(path, { credentials: "same-origin", ...options });
    if (response.status === 401) { toLogin(); throw new Error("unauthorized"); }
    const text = await response.text();
    let body = null;
    try { body = text ? JSON.parse(text) : null; } catch (_) { body = text; }
    return { ok: response.ok, status: response.status, body };
  }

  function cell(row, text, className) {
    const td = document.createElement("td");
    if (text instanceof Node) td.appendChild(text); else td.textContent = text;
    if (className) td.className = className;
    row.appendChild(td);
    return td;
  }

  function counts(map) {
    const entries = Object.entries(map || {});
    return entries.length ? entries.map(([name, count]) => `${name}: ${count}`).join(", ") : "–";
  }

  function age(seconds) {
    if (seconds == null) return "never";
    if (seconds < 1) return `${(seconds * 1000).toFixed(0)} ms ago`;
    if (seconds < 120) return `${seconds.toFixed(1)} s ago`;
    return `${(seconds / 60).toFixed(0)} min ago`;
  }

  function shortId(id) { return id ? id.slice(0, 8) : "–"; }

  // ---- the sessions at a glance ----
  async function indexPage() {
    let cluster = null;
    async function refreshCluster() {
      try { cluster = (await api("/api/v1/cluster")).body; } catch (_) { return; }
      const servers = cluster && cluster.servers ? cluster.servers.length : 1;
      document.getElementById("cluster").textContent =
        servers > 1 ? `cluster of ${servers} servers · this is ${shortId(cluster.self)}` : "";
    }
    async function refresh() {
      let reply;
      try { reply = await api("/api/v1/sessions"); } catch (_) { return; }
      const status = document.getElementById("status");
      if (!reply.ok) { status.textContent = `error ${reply.status}`; status.className = "bad"; return; }
      const sessions = reply.body.sessions;
      status.textContent = `${sessions.length} session(s) · updated ${new Date().toLocaleTimeString()}`;
      status.className = "idle";
      const clustered = cluster && cluster.servers && cluster.servers.length > 1;
      const body = document.querySelector("#sessions tbody");
      body.replaceChildren();
      for (const session of sessions) {
        const row = document.createElement("tr");
        row.dataset.session = session.id;
        const link = document.createElement("a");
        link.href = `/sessions/${encodeURIComponent(session.id)}`;
        link.textContent = session.id;
        cell(row, link);
        const live = session.last_step_age_s != null && session.last_step_age_s < LIVE_AGE_S;
        cell(row, live ? "live" : "idle", live ? "live" : "idle");
        cell(row, age(session.last_step_age_s), "num");
        cell(row, String(session.steps), "num");
        cell(row, counts(session.errors_by_code), session.errors ? "bad" : "");
        cell(row, counts(session.statuses));
        cell(row, session.spectral_radius == null ? "–" : session.spectral_radius.toFixed(4), "num");
        cell(row, (session.warnings || []).join("; ") || "–", session.warnings && session.warnings.length ? "warn" : "");
        const mine = cluster && session.owner === cluster.self;
        cell(row, clustered ? `${shortId(session.owner)}${mine ? " (this)" : ""}` : "this server");
        body.appendChild(row);
      }
    }
    await refreshCluster();
    await refresh();
    setInterval(refresh, 1000);
    setInterval(refreshCluster, 5000);
  }

  // ---- one session ----
  function boundValues(value) {
    // [min, max] for every input, or one [min, max] per input.
    if (!Array.isArray(value)) return [];
    const pairs = Array.isArray(value[0]) ? value : [value];
    return pairs.flat().filter(Number.isFinite);
  }

  // How long the page holds samples, and how many at most.
  const HOLD_MS = 10 * 60 * 1000;
  const HOLD_POINTS = 30000;

  // The plots of a session: what each shows, read from its live points.
  function plotSpecs(config, shape, points, rates) {
    const cart = config.plant && config.plant.cart_pendulum !== undefined;
    // The cart's one output is its position x.
    const position = cart && shape.p === 1;
    const measured = (config.estimator && config.estimator.measured) || [];
    const constraints = config.constraints || {};
    const indexed = (name, count, i) => (count > 1 ? `${name}${i}` : name);
    const range = (count) => Array.from({ length: count }, (_, i) => i);
    const measuredSeries = (state, label) => {
      const at = measured.indexOf(state);
      return at < 0 ? [] : [{ label, value: (p) => (p.measured ? p.measured[at] : null), dots: true, color: "rgba(134, 142, 150, 0.6)" }];
    };
    const outputs = [
      ...(position ? measuredSeries(0, "x measured") : []),
      ...range(shape.p).map((i) => ({ label: indexed("y", shape.p, i), value: (p) => p.y[i], color: SCOPE_PALETTE[(2 * i) % SCOPE_PALETTE.length] })),
      ...range(shape.p).map((i) => ({ label: indexed("r", shape.p, i), value: (p) => p.r[i], dash: [6, 3], color: SCOPE_PALETTE[(2 * i + 1) % SCOPE_PALETTE.length] })),
    ];
    // The measured dots first, so that the estimate's line is drawn over them.
    const states = cart
      ? [...measuredSeries(2, "θ measured"), { label: measured.length ? "θ estimate" : "θ", value: (p) => p.x[2], color: SCOPE_PALETTE[0] }]
      : range(shape.n).flatMap((i) => [
        ...measuredSeries(i, `x${i} measured`),
        { label: measured.length ? `x${i} estimate` : `x${i}`, value: (p) => p.x[i], color: SCOPE_PALETTE[i % SCOPE_PALETTE.length] },
      ]);
    return {
      outputs: { label: position ? "x" : "y", unit: position ? "m" : "", series: outputs, minSpan: 1e-3, source: points },
      angle: { label: cart ? "θ" : "x", unit: cart ? "rad" : "", series: states, minSpan: 2e-3, source: points },
      force: {
        label: "u", unit: cart ? "N" : "", series: range(shape.m).map((j) => ({ label: indexed("u", shape.m, j), value: (p) => p.u[j] })),
        bounds: boundValues(constraints.u), minSpan: 0.02, statusBand: true, source: points,
      },
      du: {
        label: "Δu", unit: cart ? "N" : "", series: range(shape.m).map((j) => ({ label: indexed("Δu", shape.m, j), value: (p) => p.du[j] })),
        bounds: boundValues(constraints.du), minSpan: 0.02, source: points,
      },
      solve: { label: "solve", unit: "µs", series: [{ label: "solve", value: (p) => p.solve_us }], minSpan: 1, source: points },
      rate: { label: "rate", unit: "Hz", series: [{ label: "steps/s", value: (row) => row.rate }], minSpan: 1, source: rates },
    };
  }

  // The points of the shown window as CSV, with the live view's fields.
  function pointsCsv(points, shape, from, to) {
    const names = (name, count) => Array.from({ length: count }, (_, i) => `${name}${i}`);
    const header = ["seq", "at_ms", ...names("y", shape.p), ...names("r", shape.p), ...names("x", shape.n),
      ...names("measured", shape.measured), ...names("u", shape.m), ...names("du", shape.m), "solve_us", "status"];
    const cells = (values, count) => Array.from({ length: count }, (_, i) => (values && Number.isFinite(values[i]) ? values[i] : ""));
    const lines = [header.join(",")];
    for (const p of points) {
      const t = p.at_ms / 1000;
      if (t < from || t > to) continue;
      lines.push([p.seq, p.at_ms, ...cells(p.y, shape.p), ...cells(p.r, shape.p), ...cells(p.x, shape.n),
        ...cells(p.measured, shape.measured), ...cells(p.u, shape.m), ...cells(p.du, shape.m), p.solve_us, p.status].join(","));
    }
    return lines.join("\n") + "\n";
  }

  function download(blob, name) {
    const link = document.createElement("a");
    link.href = URL.createObjectURL(blob);
    link.download = name;
    document.body.appendChild(link);
    link.click();
    link.remove();
    setTimeout(() => URL.revokeObjectURL(link.href), 10000);
  }

  function statusLegend() {
    const legend = document.getElementById("status-legend");
    legend.replaceChildren();
    for (const [status, colour] of Object.entries(STATUS_COLOURS)) {
      const item = document.createElement("span");
      const swatch = document.createElement("i");
      swatch.style.background = colour;
      item.append(swatch, status.replace("_", " "));
      legend.appendChild(item);
    }
  }

  function fieldOf(message) {
    // "constraints.du: …" or "cannot decode tune: constraints.du: …".
    const match = /^(?:cannot decode [^:]+: )?([A-Za-z_][\w.\[\]]*): /.exec(message || "");
    return match ? match[1] : null;
  }

  async function sessionPage() {
    const id = decodeURIComponent(location.pathname.split("/")[2] || "");
    document.getElementById("session-id").textContent = id;
    document.title = `zmpc · ${id}`;
    const base = `/api/v1/sessions/${encodeURIComponent(id)}`;
    document.getElementById("download-mcap").href = `${base}/recording?format=mcap`;
    document.getElementById("download-csv").href = `${base}/recording?format=csv`;
    const points = [], rates = [];
    const titles = {};
    for (const panel of document.querySelectorAll("[data-plot]")) titles[panel.dataset.plot] = panel.querySelector("h2").textContent;
    const view = { events: 0, points: 0, lastSeq: null, shownSeq: null, config: null, shape: null, clockOffsetMs: 0 };
    const scope = new Scope({
      onState: ({ paused, zoomed, anchor }) => {
        const button = document.getElementById("pause");
        button.textContent = paused ? "Resume" : "Pause";
        const state = document.getElementById("view-state");
        state.textContent = !paused ? "live: 0 s is now"
          : `${zoomed ? "zoomed" : "paused"}: 0 s is ${new Date(anchor * 1000).toLocaleTimeString()}`;
        state.className = paused ? "warn" : "live";
        view.shownSeq = scope.shownSeq();
        document.getElementById("shown-seq").textContent = view.shownSeq ?? "–";
      },
    });
    view.scope = scope;
    window.zmpcView = view;
    statusLegend();
    scope.state();

    // (Re)builds the plots when the session's shape or configuration changes.
    function layout() {
      if (!view.config || !view.shape) return;
      const containers = {};
      for (const panel of document.querySelectorAll("[data-plot]")) containers[panel.dataset.plot] = panel.querySelector(".plot");
      for (const container of Object.values(containers)) container.replaceChildren();
      scope.setPlots(plotSpecs(view.config, view.shape, points, rates), containers);
      const cart = view.config.plant && view.config.plant.cart_pendulum !== undefined;
      document.getElementById("angle-title").textContent = cart ? "Angle θ" : "States x";
      titles.angle = document.getElementById("angle-title").textContent;
      document.getElementById("status-panel").hidden = false;
    }

    document.getElementById("pause").addEventListener("click", () => {
      if (scope.paused) scope.resume(); else scope.pause();
    });
    document.getElementById("window").addEventListener("change", (event) => {
      const value = event.target.value;
      scope.setWindow(value === "all" ? Infinity : Number(value));
    });
    document.getElementById("export-png").addEventListener("click", async () => {
      download(await scope.png(titles), `${id}-${Math.round(scope.anchor * 1000)}.png`);
    });
    document.getElementById("export-csv").addEventListener("click", () => {
      if (!view.shape || !scope.range) return;
      const csv = pointsCsv(points, view.shape, scope.range.from, scope.range.to);
      download(new Blob([csv], { type: "text/csv" }), `${id}-${Math.round(scope.anchor * 1000)}.csv`);
    });
    let tuneInitial = {};

    function showConfig(status) {
      const config = status.config;
      view.config = config;
      document.getElementById("config-json").value = JSON.stringify(config, null, 2);
      document.getElementById("radius").textContent =
        status.spectral_radius == null ? "–" : status.spectral_radius.toFixed(4);
      document.getElementById("owner").textContent = shortId(status.owner);
      document.getElementById("warnings").textContent = (status.warnings || []).join("; ");
      tuneInitial = {};
      for (const input of document.querySelectorAll("#tune-form input[data-field]")) {
        const value = config[input.dataset.field];
        input.value = value === undefined ? "" : JSON.stringify(value);
        tuneInitial[input.dataset.field] = input.value;
      }
      layout();
    }

    async function loadStatus() {
      const reply = await api(base);
      if (reply.ok) showConfig(reply.body);
      return reply;
    }

    function clearErrors(form) {
      for (const node of form.querySelectorAll(".has-error")) node.classList.remove("has-error");
      for (const node of form.querySelectorAll(".field-error")) node.textContent = "";
    }

    function showTuneError(message) {
      const field = fieldOf(message);
      const top = field ? field.split(/[.\[]/)[0] : null;
      const input = top && document.querySelector(`#tune-form input[data-field="${top}"]`);
      if (input) {
        input.classList.add("has-error");
        document.querySelector(`[data-error-for="${top}"]`).textContent = message;
      } else {
        document.getElementById("tune-result").textContent = message;
        document.getElementById("tune-result").className = "bad";
      }
    }

    document.getElementById("tune-form").addEventListener("submit", async (event) => {
      event.preventDefault();
      const form = event.target;
      clearErrors(form);
      const result = document.getElementById("tune-result");
      result.textContent = ""; result.className = "";
      const tune = {};
      for (const input of form.querySelectorAll("input[data-field]")) {
        const field = input.dataset.field;
        if (input.value === tuneInitial[field] || input.value.trim() === "") continue;
        try { tune[field] = JSON.parse(input.value); } catch (error) {
          showTuneError(`${field}: not JSON (${error.message})`);
          return;
        }
      }
      if (!Object.keys(tune).length) { result.textContent = "nothing changed"; return; }
      const reply = await api(base, { method: "PATCH", headers: WRITE_HEADERS, body: JSON.stringify(tune) });
      if (reply.ok) {
        showConfig(reply.body);
        result.textContent = `tuned: ${Object.keys(tune).join(", ")}`;
        result.className = "ok-note";
      } else {
        const error = reply.body && reply.body.error;
        showTuneError(error ? `${error.message} (${error.code})` : `error ${reply.status}`);
      }
    });

    document.getElementById("replace-form").addEventListener("submit", async (event) => {
      event.preventDefault();
      const textarea = document.getElementById("config-json");
      const message = document.getElementById("replace-error");
      const result = document.getElementById("replace-result");
      textarea.classList.remove("has-error"); message.textContent = ""; result.textContent = "";
      const reply = await api(base, { method: "PUT", headers: WRITE_HEADERS, body: textarea.value });
      if (reply.ok) {
        await loadStatus();
        result.textContent = "replaced"; result.className = "ok-note";
      } else {
        const error = reply.body && reply.body.error;
        const text = error ? `${error.message} (${error.code})` : `error ${reply.status}`;
        const field = error && fieldOf(error.message);
        textarea.classList.add("has-error");
        message.textContent = field ? `at ${field}: ${text}` : text;
      }
    });

    // Drops what is older than the page holds.
    function trim(rows) {
      const oldest = Date.now() + view.clockOffsetMs - HOLD_MS;
      let drop = Math.max(0, rows.length - HOLD_POINTS);
      while (drop < rows.length && rows[drop].at_ms < oldest) drop++;
      if (drop) rows.splice(0, drop);
    }

    let previous = null;
    function onUpdate(update) {
      view.events++;
      view.clockOffsetMs = update.now_ms - Date.now();
      for (const point of update.points) {
        const shape = { p: point.y.length, n: point.x.length, m: point.u.length, measured: point.measured ? point.measured.length : 0 };
        if (!view.shape || Object.keys(shape).some((key) => shape[key] !== view.shape[key])) {
          view.shape = shape;
          layout();
        }
        points.push(point);
        view.lastSeq = point.seq;
        view.points++;
      }
      trim(points);
      if (previous && update.now_ms > previous.now_ms) {
        const rate = (update.steps - previous.steps) / ((update.now_ms - previous.now_ms) / 1000);
        rates.push({ at_ms: update.now_ms, rate });
        trim(rates);
        document.getElementById("rate").textContent = rate.toFixed(1);
      }
      previous = update;
      document.getElementById("steps").textContent = update.steps;
      document.getElementById("errors").textContent = update.errors;
      const state = document.getElementById("live-state");
      const newest = update.points.length ? update.points[update.points.length - 1].at_ms : null;
      const live = newest != null && update.now_ms - newest < LIVE_AGE_S * 1000;
      if (live || update.points.length === 0) {
        state.textContent = live ? "live" : "idle";
        state.className = live ? "live" : "idle";
      }
    }

    const status = await loadStatus();
    if (!status.ok) {
      document.getElementById("live-state").textContent = (status.body && status.body.error && status.body.error.message) || `error ${status.status}`;
      document.getElementById("live-state").className = "bad";
      return;
    }
    // The warnings change while the session runs (an estimator's innovations).
    setInterval(async () => {
      const reply = await api(base);
      if (reply.ok) document.getElementById("warnings").textContent = (reply.body.warnings || []).join("; ");
    }, 2000);
    const source = new EventSource(`${base}/live`);
    source.addEventListener("update", (event) => onUpdate(JSON.parse(event.data)));
    source.addEventListener("end", (event) => {
      source.close();
      const state = document.getElementById("live-state");
      state.textContent = `ended: ${event.data}`; state.className = "bad";
    });
    source.onerror = () => {
      const state = document.getElementById("live-state");
      state.textContent = "reconnecting…"; state.className = "idle";
    };
    setInterval(() => {
      if (scope.paused) return;
      scope.draw((Date.now() + view.clockOffsetMs) / 1000);
      view.shownSeq = scope.shownSeq();
      document.getElementById("shown-seq").textContent = view.shownSeq ?? "–";
    }, 100);
  }

  function loginPage() {
    const next = new URLSearchParams(location.search).get("next");
    if (next) document.getElementById("next").value = next;
    const form = document.getElementById("login-form");
    form.action = `/login${location.search}`;
  }

  return { indexPage, sessionPage, loginPage };
})();

window.zmpc = zmpc;
