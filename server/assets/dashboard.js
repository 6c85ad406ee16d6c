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
  function boundLines(value) {
    // [min, max] for every input, or one [min, max] per input.
    if (!Array.isArray(value)) return [];
    const pairs = Array.isArray(value[0]) ? value : [value];
    return pairs.flat().map((bound) => ({ value: bound }));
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
    const plots = {
      outputs: new Plot(document.getElementById("plot-outputs")),
      angle: new Plot(document.getElementById("plot-angle")),
      force: new Plot(document.getElementById("plot-force")),
      du: new Plot(document.getElementById("plot-du")),
      solve: new Plot(document.getElementById("plot-solve")),
      rate: new Plot(document.getElementById("plot-rate")),
    };
    const view = { events: 0, points: 0, lastSeq: null, plots, config: null, clockOffsetMs: 0 };
    window.zmpcView = view;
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
      const cart = config.plant && config.plant.cart_pendulum !== undefined;
      document.getElementById("angle-title").textContent = cart ? "Angle θ (rad)" : "States x";
      const constraints = config.constraints || {};
      plots.force.setBounds(boundLines(constraints.u));
      plots.du.setBounds(boundLines(constraints.du));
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

    let previous = null;
    function onUpdate(update) {
      view.events++;
      view.clockOffsetMs = update.now_ms - Date.now();
      const cart = view.config && view.config.plant && view.config.plant.cart_pendulum !== undefined;
      for (const point of update.points) {
        const t = point.at_ms / 1000;
        point.y.forEach((value, i) => plots.outputs.push(point.y.length > 1 ? `y${i}` : "y", t, value));
        point.r.forEach((value, i) => plots.outputs.push(point.r.length > 1 ? `r${i}` : "r", t, value, { dash: [6, 3] }));
        if (cart) plots.angle.push("θ", t, point.x[2]);
        else point.x.forEach((value, i) => plots.angle.push(`x${i}`, t, value));
        point.u.forEach((value, j) => plots.force.push(point.u.length > 1 ? `u${j}` : "u", t, value));
        point.du.forEach((value, j) => plots.du.push(point.du.length > 1 ? `Δu${j}` : "Δu", t, value));
        plots.solve.push("solve", t, point.solve_us);
        view.lastSeq = point.seq;
        view.points++;
      }
      if (previous && update.now_ms > previous.now_ms) {
        const rate = (update.steps - previous.steps) / ((update.now_ms - previous.now_ms) / 1000);
        plots.rate.push("steps/s", update.now_ms / 1000, rate);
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
      const now = (Date.now() + view.clockOffsetMs) / 1000;
      for (const plot of Object.values(plots)) plot.draw(now);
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
