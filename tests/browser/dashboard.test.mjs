// The dashboard in a real browser: Debian's Chromium, headless, driven by
// playwright-core. A real server process with an admin token, a real edge agent
// streaming a simulated cart over zenoh, and the pages as a user meets them: the login
// refuses a wrong token, the running session appears, its plots advance, a tune through
// the form changes the session, a bad tune is shown at its field, and no page logs a
// console error. Screenshots go to target/browser-screenshots/ for a person to look at.

import { test, before, after } from "node:test";
import assert from "node:assert/strict";
import { spawn } from "node:child_process";
import { mkdirSync, mkdtempSync, rmSync } from "node:fs";
import { createServer } from "node:net";
import { tmpdir } from "node:os";
import { join, resolve } from "node:path";
import { chromium } from "playwright-core";

const ROOT = resolve(import.meta.dirname, "../..");
const BIN = join(ROOT, "target/release");
const SHOTS = join(ROOT, "target/browser-screenshots");
const TOKEN = "browser-s3cret";
const SESSION = "browser-cart";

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

let server, agent, browser, base, dataDir;

before(async () => {
  mkdirSync(SHOTS, { recursive: true });
  dataDir = mkdtempSync(join(tmpdir(), "zmpc-browser-"));
  const [zenohPort, httpPort] = [await freePort(), await freePort()];
  base = `http://127.0.0.1:${httpPort}`;
  server = start("zmpc-server", [
    "--listen", `tcp/127.0.0.1:${zenohPort}`, "--http", `127.0.0.1:${httpPort}`, "--data-dir", dataDir,
  ], { ZMPC_ADMIN_TOKEN: TOKEN });
  await eventually("the server answers /healthz", async () => (await fetch(`${base}/healthz`)).ok);
  // 35 s of a 50 Hz cart in real time: long enough for every check below.
  agent = start("zmpc-agent", [
    "run", "--connect", `tcp/127.0.0.1:${zenohPort}`, "--session", SESSION, "--realtime",
    "--scenario", join(ROOT, "agent/scenarios/lab-cart-50hz.json"),
  ]);
  await eventually("the agent's session steps", async () => {
    const { status, body } = await api(`/api/v1/sessions/${SESSION}`);
    return status === 200 && body.stats.steps > 0;
  });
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
  await page.waitForFunction(() => window.zmpcView && window.zmpcView.lastSeq !== null);
  const first = await page.evaluate(() => ({ seq: window.zmpcView.lastSeq, image: document.getElementById("plot-force").toDataURL() }));
  await page.waitForTimeout(1500);
  const later = await page.evaluate(() => ({
    seq: window.zmpcView.lastSeq,
    image: document.getElementById("plot-force").toDataURL(),
    events: window.zmpcView.events,
    drawn: window.zmpcView.plots.force.drawn,
  }));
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
