// The dashboard in a real browser: Debian's Chromium, headless, driven by
// playwright-core. A real server process with an admin token, real edge agents
// streaming simulated carts over zenoh (one of them through an estimator, with noisy
// sensors), and the pages as a user meets them: the login refuses a wrong token, the
// running session appears, its plots advance with readable ticks, pause freezes them
// while samples keep arriving, a drag zooms every plot, the shown window exports as PNG
// and CSV, a tune through the form changes the session, a bad tune is shown at its
// field, and no page logs a console error. Screenshots go to
// target/browser-screenshots/ for a person to look at.

import { test, before, after } from "node:test";
import assert from "node:assert/strict";
import { spawn } from "node:child_process";
import { mkdirSync, mkdtempSync, readFileSync, rmSync, writeFileSync } from "node:fs";
import { createServer } from "node:net";
import { tmpdir } from "node:os";
import { join, resolve } from "node:path";
import { chromium } from "playwright-core";

const ROOT = resolve(import.meta.dirname, "../..");
const BIN = join(ROOT, "target/release");
const SHOTS = join(ROOT, "target/browser-screenshots");
const TOKEN = "browser-s3cret";
const SESSION = "browser-cart";
const ESTIMATING = "browser-estimating-cart";
const SWING = "browser-swing-up";

async function freePort() {
  return new Promise((done, failed) => {
    const server = createServer();
    server.once("error", failed);
    server.listen(0, "127.0.0.1", () => {
      const { port } = server.address();
      server.close(() => done(port));
    });
  });
}

function within(ms, promise, what) {
  let timer;
  const timeout = new Promise((_, failed) => {
    timer = setTimeout(() => failed(new Error(`timed out after ${ms} ms: ${what}`)), ms);
  });
  return Promise.race([promise, timeout]).finally(() => clearTimeout(timer));
}

function start(binary, args, env = {}) {
  const child = spawn(join(BIN, binary), args, {
    env: { ...process.env, RUST_LOG: "warn", ...env },
    stdio: ["ignore", "pipe", "pipe"],
  });
  child.output = "";
  child.stdout.on("data", (chunk) => { child.output += chunk; });
  child.stderr.on("data", (chunk) => { child.output += chunk; });
  return child;
}

async function stop(child) {
  if (!child || child.exitCode !== null) return;
  const exited = new Promise((done) => child.once("exit", done));
  child.kill("SIGTERM");
  await within(15000, exited, "process exit").catch(() => child.kill("SIGKILL"));
}

async function api(path, options = {}) {
  const response = await within(10000, fetch(`${base}${path}`, {
    ...options,
    headers: { Authorization: `Bearer ${TOKEN}`, "Content-Type": "application/json", ...(options.headers || {}) },
  }), `fetch ${path}`);
  return { status: response.status, body: await response.json().catch(() => null) };
}

async function eventually(what, check, ms = 15000) {
  const until = Date.now() + ms;
  let last;
  while (Date.now() < until) {
    try { last = await check(); if (last) return last; } catch (error) { last = error; }
    await new Promise((done) => setTimeout(done, 100));
  }
  throw new Error(`never: ${what} (last: ${last})`);
}

let server, agent, estimatingAgent, swingAgent, browser, base, dataDir;

before(async () => {
  mkdirSync(SHOTS, { recursive: true });
  dataDir = mkdtempSync(join(tmpdir(), "zmpc-browser-"));
  const [zenohPort, httpPort] = [await freePort(), await freePort()];
  base = `http://127.0.0.1:${httpPort}`;
  server = start("zmpc-server", [
    "--listen", `tcp/127.0.0.1:${zenohPort}`, "--http", `127.0.0.1:${httpPort}`, "--data-dir", dataDir,
  ], { ZMPC_ADMIN_TOKEN: TOKEN });
  await eventually("the server answers /healthz", async () => (await fetch(`${base}/healthz`)).ok);
  // 90 s of the 50 Hz lab cart in real time: longer than every check below.
  const labCart = JSON.parse(readFileSync(join(ROOT, "agent/scenarios/lab-cart-50hz.json"), "utf8"));
  const scenario = join(dataDir, "lab-cart.json");
  writeFileSync(scenario, JSON.stringify({ ...labCart, steps: 4500 }));
  agent = start("zmpc-agent", [
    "run", "--connect", `tcp/127.0.0.1:${zenohPort}`, "--session", SESSION, "--realtime", "--scenario", scenario,
  ]);
  // The same cart, whose edge measures only x and θ, with sensor noise that the
  // estimator is told: the server estimates the state.
  const estimating = join(dataDir, "estimating-cart.json");
  writeFileSync(estimating, JSON.stringify({
    ...labCart,
    session: { ...labCart.session, estimator: { kind: "kalman", measured: [0, 2], measurement_noise: [4e-8, 4e-6] } },
    steps: 4500,
    measurement: { measured: [0, 2], noise: [2e-4, 2e-3], seed: 3 },
  }));
  estimatingAgent = start("zmpc-agent", [
    "run", "--connect", `tcp/127.0.0.1:${zenohPort}`, "--session", ESTIMATING, "--realtime", "--scenario", estimating,
  ]);
  // A nonlinear session swinging the pendulum up from hanging (θ = π), then holding it.
  const swingUp = join(dataDir, "swing-up.json");
  writeFileSync(swingUp, JSON.stringify({
    session: { plant: { cart_pendulum: {} }, nonlinear: {} },
    x0: [0, 0, Math.PI, 0], steps: 1800, reference: [[0, 0]],
  }));
  swingAgent = start("zmpc-agent", [
    "run", "--connect", `tcp/127.0.0.1:${zenohPort}`, "--session", SWING, "--realtime", "--scenario", swingUp,
  ]);
  for (const id of [SESSION, ESTIMATING, SWING]) {
    await eventually(`the agent's session ${id} steps`, async () => {
      const { status, body } = await api(`/api/v1/sessions/${id}`);
      return status === 200 && body.stats.steps > 0;
    });
  }
  // A fresh profile directory of its own, as the flags below ask for.
  browser = await within(30000, chromium.launchPersistentContext(mkdtempSync(join(tmpdir(), "zmpc-chromium-")), {
    executablePath: "/usr/bin/chromium",
    headless: true,
    viewport: { width: 1400, height: 1000 },
    args: [
      "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
      "--disable-component-update", "--disable-sync",
    ],
  }), "chromium starts");
});

after(async () => {
  await browser?.close().catch(() => {});
  await stop(agent);
  await stop(estimatingAgent);
  await stop(swingAgent);
  await stop(server);
  if (dataDir) rmSync(dataDir, { recursive: true, force: true });
});

// A page with no cookies yet, whose console errors go to `errors`.
async function newPage(errors) {
  const context = browser;
  await context.clearCookies();
  const page = await context.newPage();
  page.setDefaultTimeout(15000);
  page.on("console", (message) => {
    if (message.type() === "error") errors.push(`${page.url()}: ${message.text()}`);
  });
  page.on("pageerror", (error) => errors.push(`${page.url()}: ${error.message}`));
  return { context, page };
}

test("a wrong token is refused, at the login and as a cookie", async () => {
  const errors = [];
  const { context, page } = await newPage(errors);
  await page.goto(`${base}/`);
  assert.match(page.url(), /\/login\?next=\/$/);
  await page.fill("#token", "not-the-token");
  const [response] = await Promise.all([page.waitForResponse((r) => r.url().includes("/login") && r.request().method() === "POST"), page.click("button[type=submit]")]);
  assert.equal(response.status(), 401);
  await page.waitForSelector("#refused");
  await page.screenshot({ path: join(SHOTS, "login-refused.png") });
  // A forged cookie is no better.
  await context.addCookies([{ name: "zmpc_token", value: "forged", url: base }]);
  await page.goto(`${base}/sessions/${SESSION}`);
  assert.match(page.url(), /\/login\?next=/);
  const refused = await page.evaluate(async (id) => (await fetch(`/api/v1/sessions/${id}`)).status, SESSION);
  assert.equal(refused, 401);
  // The browser logs the two refusals, and nothing else.
  assert.equal(errors.length, 2, errors.join("\n"));
  assert.ok(errors.every((error) => error.includes("401 (Unauthorized)")), errors.join("\n"));
  await page.close();
});

test("the running session appears, its plots advance, and a tune through the form changes it", async () => {
  const errors = [];
  const { page } = await newPage(errors);
  await page.goto(`${base}/sessions/${SESSION}`);
  await page.fill("#token", TOKEN);
  await Promise.all([page.waitForURL(`${base}/sessions/${SESSION}`), page.click("button[type=submit]")]);
  // The overview lists the session as live.
  await page.goto(`${base}/`);
  const row = page.locator(`tr[data-session="${SESSION}"]`);
  await row.locator("td.live").waitFor();
  const steps = Number(await row.locator("td").nth(3).textContent());
  assert.ok(steps > 0, `steps ${steps}`);
  assert.match(await row.locator("td").nth(5).textContent(), /optimal|unconstrained/);
  assert.match(await row.locator("td").nth(6).textContent(), /^0\.\d{4}$/);
  await page.screenshot({ path: join(SHOTS, "sessions.png") });

  // The session's page: the live plots advance.
  await row.locator("a").click();
  await page.waitForURL(`${base}/sessions/${SESSION}`);
  await page.waitForFunction(() => window.zmpcView && window.zmpcView.shownSeq !== null);
  const shown = () => ({
    seq: window.zmpcView.shownSeq,
    image: document.querySelector("#plot-force canvas").toDataURL(),
    events: window.zmpcView.events,
    drawn: window.zmpcView.scope.plots.force.drawn,
  });
  const first = await page.evaluate(shown);
  await page.waitForTimeout(1500);
  const later = await page.evaluate(shown);
  assert.ok(later.seq > first.seq + 25, `the view follows the 50 Hz cart: seq ${first.seq} → ${later.seq}`);
  assert.notEqual(later.image, first.image, "the force plot is redrawn with new samples");
  assert.ok(later.events >= 10, `about ten events a second: ${later.events}`);
  assert.ok(later.drawn > 50, `points on the force plot: ${later.drawn}`);
  assert.match(await page.textContent("#live-state"), /live/);
  await page.screenshot({ path: join(SHOTS, "session-live.png"), fullPage: true });
  assert.deepEqual(errors, [], "the pages load and run with no console error");

  // A bad tune is refused and shown at its field; the session keeps its config.
  await page.fill("#tune-rw", "-1");
  await page.click("#tune-submit");
  const fieldError = page.locator('[data-error-for="rw"]');
  await fieldError.filter({ hasText: "rw" }).waitFor();
  assert.match(await fieldError.textContent(), /bad_config/);
  assert.ok(await page.locator("#tune-rw.has-error").count() === 1);
  await page.screenshot({ path: join(SHOTS, "tune-refused.png"), fullPage: true });
  // The browser logs the refused PATCH, and nothing else.
  assert.equal(errors.length, 1, errors.join("\n"));
  assert.match(errors[0], /400 \(Bad Request\)/);
  const unchanged = (await api(`/api/v1/sessions/${SESSION}`)).body.config;
  assert.ok(unchanged.rw === undefined || unchanged.rw === 0.001, `rw unchanged: ${unchanged.rw}`);

  // A good tune changes the running session, which keeps stepping.
  const before = (await api(`/api/v1/sessions/${SESSION}`)).body.stats.steps;
  await page.fill("#tune-rw", "0.002");
  await page.click("#tune-submit");
  await page.locator("#tune-result", { hasText: "tuned: rw" }).waitFor();
  const tuned = await api(`/api/v1/sessions/${SESSION}`);
  assert.equal(tuned.body.config.rw, 0.002);
  await eventually("the tuned session keeps stepping", async () => (await api(`/api/v1/sessions/${SESSION}`)).body.stats.steps > before + 20);
  await page.screenshot({ path: join(SHOTS, "tuned.png"), fullPage: true });
  await page.close();
});

// The significant digits of a tick label: "1.000" has 4, "0.995" 3, "-10" 1, "0" none.
function significantDigits(label) {
  const unsigned = label.replace(/^-/, "");
  let digits = unsigned.replace(".", "").replace(/^0+/, "");
  if (!unsigned.includes(".")) digits = digits.replace(/0+$/, "");
  return digits.length;
}

// Every plot's tick labels on both axes, as the page last drew them.
const allTicks = () => Object.fromEntries(Object.entries(window.zmpcView.scope.plots).map(([name, plot]) => [name, plot.ticks]));
// Each plot's y range and plotting height, for a failure's message.
const yScales = () => Object.fromEntries(Object.entries(window.zmpcView.scope.plots).map(([name, plot]) =>
  [name, [plot.uplot.scales.y.min, plot.uplot.scales.y.max, plot.uplot.bbox.height / devicePixelRatio, plot.drawn]]));

function checkTicks(ticks, scales = {}) {
  for (const [name, axes] of Object.entries(ticks)) {
    for (const [axis, labels] of Object.entries(axes)) {
      const where = `${name}.${axis}: ${JSON.stringify(labels)} (y range, height, rows: ${JSON.stringify(scales[name])})`;
      assert.ok(labels.length >= 2, `at least two ticks, ${where}`);
      assert.equal(new Set(labels).size, labels.length, `distinct ticks, ${where}`);
      for (const label of labels) {
        assert.match(label, /^-?\d+(\.\d+)?$/, `a plain number, ${where}`);
        assert.ok(significantDigits(label) <= 4, `at most 4 significant digits, ${where}`);
      }
      const decimals = new Set(labels.filter((label) => label !== "0").map((label) => (label.split(".")[1] || "").length));
      assert.ok(decimals.size <= 1, `one format per axis, ${where}`);
    }
  }
}

async function logIn(page, path) {
  await page.goto(`${base}${path}`);
  await page.fill("#token", TOKEN);
  await Promise.all([page.waitForURL(`${base}${path}`), page.click("button[type=submit]")]);
  await page.waitForFunction(() => window.zmpcView && window.zmpcView.shownSeq !== null);
}

// The newest seq the plots show, the live counters, and each plot's time axis.
const viewState = () => ({
  shown: window.zmpcView.shownSeq,
  received: window.zmpcView.lastSeq,
  steps: Number(document.getElementById("steps").textContent),
  axes: Object.fromEntries(Object.entries(window.zmpcView.scope.plots).map(([name, plot]) => [name, [plot.uplot.scales.x.min, plot.uplot.scales.x.max]])),
});

test("the plots read like a scope: ticks, pause, zoom, window, PNG and CSV", async () => {
  const errors = [];
  const { page } = await newPage(errors);
  await logIn(page, `/sessions/${SESSION}`);
  // Readable ticks on every axis, frame after frame while the cart moves and settles.
  for (let frame = 0; frame < 6; frame++) {
    checkTicks(await page.evaluate(allTicks), await page.evaluate(yScales));
    await page.waitForTimeout(500);
  }
  const legend = await page.locator("#plot-force .u-legend").textContent();
  assert.match(legend, /u/, `the force plot's legend names its series: ${legend}`);
  assert.ok(await page.locator("#status-panel").isVisible(), "the solver's status band has its legend");

  // Pause: the plots stop at a seq while the samples keep arriving.
  await page.click("#pause");
  const paused = await page.evaluate(viewState);
  await page.waitForTimeout(1500);
  const stillPaused = await page.evaluate(viewState);
  assert.equal(stillPaused.shown, paused.shown, "the plots stay where they were paused");
  assert.ok(stillPaused.received > paused.received + 25, `samples keep arriving: ${paused.received} → ${stillPaused.received}`);
  assert.ok(stillPaused.steps > paused.steps, `the live counter goes on: ${paused.steps} → ${stillPaused.steps}`);
  assert.deepEqual(stillPaused.axes, paused.axes, "the time axes stay frozen");
  assert.match(await page.textContent("#view-state"), /paused/);
  await page.screenshot({ path: join(SHOTS, "session-paused.png"), fullPage: true });
  // Resume jumps to live.
  await page.click("#pause");
  await page.waitForTimeout(500);
  const resumed = await page.evaluate(viewState);
  assert.ok(resumed.shown > stillPaused.shown + 25, `resume shows the newest samples: ${stillPaused.shown} → ${resumed.shown}`);

  // Drag on the force plot: every plot zooms to the same, shorter time range.
  const over = await page.locator("#plot-force .u-over").boundingBox();
  await page.mouse.move(over.x + 0.3 * over.width, over.y + over.height / 2);
  await page.mouse.down();
  await page.mouse.move(over.x + 0.6 * over.width, over.y + over.height / 2, { steps: 8 });
  await page.mouse.up();
  await page.waitForTimeout(300);
  const zoomed = await page.evaluate(viewState);
  const spans = Object.values(zoomed.axes).map(([min, max]) => max - min);
  for (const [name, axis] of Object.entries(zoomed.axes)) {
    assert.deepEqual(axis, zoomed.axes.force, `${name} zooms with the force plot`);
    assert.notDeepEqual(axis, resumed.axes[name], `${name}'s time axis changed`);
  }
  assert.ok(spans.every((span) => span > 2 && span < 4), `a 3 s zoom of the 10 s window: ${spans}`);
  assert.match(await page.textContent("#view-state"), /zoomed/);
  checkTicks(await page.evaluate(allTicks), await page.evaluate(yScales));
  await page.screenshot({ path: join(SHOTS, "session-zoomed.png"), fullPage: true });

  // The zoomed window as PNG and CSV.
  const [png] = await Promise.all([page.waitForEvent("download"), page.click("#export-png")]);
  const pngBytes = readFileSync(await png.path());
  assert.ok(pngBytes.length > 5000, `a PNG of the plots: ${pngBytes.length} bytes`);
  assert.deepEqual([...pngBytes.subarray(0, 8)], [0x89, 0x50, 0x4e, 0x47, 0x0d, 0x0a, 0x1a, 0x0a], "the PNG signature");
  assert.match(png.suggestedFilename(), /\.png$/);
  const [csv] = await Promise.all([page.waitForEvent("download"), page.click("#export-csv")]);
  const lines = readFileSync(await csv.path(), "utf8").trim().split("\n");
  const header = lines[0].split(",");
  assert.deepEqual(header, ["seq", "at_ms", "y0", "r0", "x0", "x1", "x2", "x3", "u0", "du0", "solve_us", "status"]);
  const rows = lines.slice(1).map((line) => line.split(","));
  assert.ok(rows.length > 100, `3 s of a 50 Hz cart: ${rows.length} rows`);
  const [from, to] = zoomed.axes.force;
  for (const [i, row] of rows.entries()) {
    assert.equal(row.length, header.length, `row ${i} has every column`);
    assert.ok(row.slice(0, 11).every((cell) => Number.isFinite(Number(cell)) && cell !== ""), `row ${i} is numbers: ${row}`);
    assert.match(row[11], /^(unconstrained|optimal|iteration_limit|infeasible)$/);
    assert.ok(Number(row[1]) / 1000 >= from && Number(row[1]) / 1000 <= to, `row ${i} lies in the zoomed window`);
    if (i) assert.ok(Number(row[0]) > Number(rows[i - 1][0]), "seq increases");
  }

  // A double-click returns to live; the window is selectable.
  await page.dblclick("#plot-force .u-over");
  await page.waitForTimeout(300);
  assert.match(await page.textContent("#view-state"), /live/);
  await page.selectOption("#window", "60");
  await page.waitForTimeout(300);
  const minute = await page.evaluate(viewState);
  for (const [name, [min, max]] of Object.entries(minute.axes)) assert.ok(Math.abs(max - min - 60) < 1e-6, `${name} spans 60 s`);
  await page.selectOption("#window", "all");
  await page.waitForTimeout(300);
  const whole = await page.evaluate(viewState);
  const pageAge = await page.evaluate(() => performance.now() / 1000);
  const span = whole.axes.force[1] - whole.axes.force[0];
  assert.ok(span > pageAge + 2, `the whole recording, from the first event, reaches back before the page: ${span} s, the page ${pageAge} s old`);
  checkTicks(await page.evaluate(allTicks), await page.evaluate(yScales));
  await page.screenshot({ path: join(SHOTS, "session-whole-recording.png"), fullPage: true });
  assert.deepEqual(errors, [], "no console error");
  await page.close();
});

test("an estimating session shows its measured values beside the estimate", async () => {
  const errors = [];
  const { page } = await newPage(errors);
  await logIn(page, `/sessions/${ESTIMATING}`);
  await page.waitForTimeout(1000);
  const angle = await page.evaluate(() => {
    const plot = window.zmpcView.scope.plots.angle;
    return { labels: plot.spec.series.map((s) => s.label), data: plot.uplot.data.slice(1).map((column) => column.filter((v) => v != null).length) };
  });
  assert.deepEqual(angle.labels, ["θ measured", "θ estimate"]);
  assert.ok(angle.data.every((count) => count > 20), `both series have points: ${angle.data}`);
  const outputs = await page.evaluate(() => window.zmpcView.scope.plots.outputs.spec.series.map((s) => s.label));
  assert.deepEqual(outputs, ["x measured", "y", "r"]);
  checkTicks(await page.evaluate(allTicks), await page.evaluate(yScales));
  await page.screenshot({ path: join(SHOTS, "session-estimating.png"), fullPage: true });
  assert.deepEqual(errors, [], "no console error");
  await page.close();
});

// What the dashboard shows of a nonlinear session: θ over its whole range, from hanging
// (π) through the swing, not clipped to ±π. Where the swing ends is the controller's
// business (tests/integration/swing_up.rs): on this machine, loaded by Chromium's start in
// the swing's first seconds, it has been seen to swing over to 2π.
test("a nonlinear session's angle plot spans the whole swing", async () => {
  const errors = [];
  const { page } = await newPage(errors);
  await logIn(page, `/sessions/${SWING}`);
  await page.selectOption("#window", "all");
  await page.waitForTimeout(1000);
  const angle = await page.evaluate(() => {
    const plot = window.zmpcView.scope.plots.angle;
    const values = plot.uplot.data.slice(1).flat().filter((v) => v != null);
    return { min: Math.min(...values), max: Math.max(...values), scale: [plot.uplot.scales.y.min, plot.uplot.scales.y.max] };
  });
  assert.ok(angle.max > 3 && angle.max - angle.min > 2.5, `the swing from π is in the data: ${JSON.stringify(angle)}`);
  assert.ok(angle.scale[0] <= angle.min && angle.scale[1] >= angle.max, `the y axis spans it: ${JSON.stringify(angle)}`);
  checkTicks(await page.evaluate(allTicks), await page.evaluate(yScales));
  await page.screenshot({ path: join(SHOTS, "session-swing-up.png"), fullPage: true });
  assert.deepEqual(errors, [], "no console error");
  await page.close();
});
