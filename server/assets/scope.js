// The session page's plots, read like a lab scope: uPlot (server/assets/vendor/uplot)
// draws them; this file decides what they show. A `Scope` is a group of plots on one
// time axis: live (the window ends now), paused (the window is frozen while samples keep
// arriving) or zoomed (a dragged time range, paused); a cursor shared by all of them; and
// the shown plots as one PNG. Each `ScopePlot` reads its rows from a source (an array of
// objects with `at_ms`, oldest first) through its series' `value`.
"use strict";

const SCOPE_PALETTE = ["#1f5fbf", "#d9480f", "#2b8a3e", "#7048e8", "#c2255c", "#0b7285", "#5c940d", "#862e9c"];

// The colour of each solver status in the band under the force plot.
const STATUS_COLOURS = {
  unconstrained: "#b2bac8",
  optimal: "#2b8a3e",
  iteration_limit: "#e8890c",
  infeasible: "#c62828",
};

// Tick steps of 1, 2 and 5 × 10ⁿ, from 1e-9 to 1e9.
const NICE_STEPS = (() => {
  const steps = [];
  for (let exponent = -9; exponent <= 9; exponent++) {
    for (const mantissa of [1, 2, 5]) steps.push(Number(`${mantissa}e${exponent}`));
  }
  return steps;
})();

// The decimals that tick values spaced `step` apart need: 0.05 → 2, 2 → 0.
function stepDecimals(step) {
  return Math.max(0, -Math.floor(Math.log10(step) + 1e-9));
}

// A tick value with the axis's common decimals; zero is "0", never "-0.000".
function formatTick(value, decimals) {
  if (Math.abs(value) < 0.5 * 10 ** -decimals) return "0";
  return value.toFixed(decimals);
}

// A value read under the cursor: four significant digits.
function formatReading(value) {
  if (value == null || !Number.isFinite(value)) return "–";
  if (value !== 0 && Math.abs(value) < 1e-4) return value.toExponential(3);
  return String(Number(value.toPrecision(4)));
}

// The ticks at whole multiples of `step` from `origin` in [min, max], with the step: the
// next smaller nice step while fewer than three fit (uPlot chooses its step by the
// ticks' spacing alone, which on a short axis can leave one tick).
function ticksFrom(origin, min, max, step) {
  for (;;) {
    const first = Math.ceil((min - origin) / step - 1e-9);
    const last = Math.floor((max - origin) / step + 1e-9);
    const smaller = NICE_STEPS[NICE_STEPS.indexOf(step) - 1];
    if (last - first + 1 >= 3 || smaller === undefined) {
      const ticks = [];
      for (let k = first; k <= last; k++) ticks.push(origin + k * step);
      return { ticks, step };
    }
    step = smaller;
  }
}

// The index of the first row at or after time `t` (seconds) in rows sorted by `at_ms`.
function firstAtOrAfter(rows, t) {
  let lo = 0, hi = rows.length;
  while (lo < hi) {
    const mid = (lo + hi) >> 1;
    if (rows[mid].at_ms / 1000 < t) lo = mid + 1; else hi = mid;
  }
  return lo;
}

class ScopePlot {
  // `spec`: {label, unit, series: [{label, value(row), color?, dash?, dots?}],
  // bounds: [numbers], minSpan, statusBand, source}.
  constructor(scope, container, spec) {
    this.scope = scope;
    this.container = container;
    this.spec = spec;
    this.ticks = { x: [], y: [] };
    this.steps = { x: 1, y: 1 };
    this.rows = [];
    this.drawn = 0;
    this.newestSeq = null;
    const yLabel = spec.unit ? `${spec.label} (${spec.unit})` : spec.label;
    const series = [{ label: "t (s)", value: (u, t) => (t == null ? "–" : (t - scope.anchor).toFixed(2)) }];
    spec.series.forEach((s, i) => {
      const color = s.color || SCOPE_PALETTE[i % SCOPE_PALETTE.length];
      series.push({
        label: s.label,
        stroke: color,
        width: s.dots ? 0 : 1.5,
        dash: s.dash,
        spanGaps: true,
        paths: s.dots ? () => null : undefined,
        points: s.dots ? { show: true, size: 3, fill: color, stroke: color } : { show: false },
        value: (u, v) => formatReading(v),
      });
    });
    const plot = this;
    this.uplot = new uPlot({
      width: Math.max(200, container.clientWidth),
      height: 200,
      series,
      scales: {
        x: { time: false, auto: false, range: (u, min, max) => [min, max] },
        y: { auto: true, range: (u, min, max) => plot.yRange(min, max) },
      },
      axes: [
        {
          label: "t (s)",
          labelSize: 16,
          incrs: NICE_STEPS,
          space: 50,
          splits: (u, axis, min, max, step) => plot.splits("x", scope.anchor, min, max, step),
          values: (u, splits) => plot.labels("x", splits, scope.anchor),
        },
        {
          label: yLabel,
          labelSize: 16,
          incrs: NICE_STEPS,
          space: 28,
          size: (u, values) => 16 + 8 * Math.max(2, ...(values || []).map((v) => v.length)),
          splits: (u, axis, min, max, step) => plot.splits("y", 0, min, max, step),
          values: (u, splits) => plot.labels("y", splits, 0),
        },
      ],
      cursor: {
        // The cursor is shared; a drag stays on its plot, which then zooms them all.
        sync: { key: scope.syncKey, setSeries: false, scales: ["x", null], filters: { pub: (type) => type !== "mousedown" && type !== "mouseup", sub: () => true } },
        drag: { x: true, y: false, setScale: false },
        bind: { dblclick: () => () => { scope.resume(); return null; } },
      },
      legend: { live: true },
      hooks: {
        setSelect: [(u) => plot.selected(u)],
        draw: [(u) => plot.drawExtras(u)],
      },
    }, [[]].concat(spec.series.map(() => [])), container);
  }

  // The y range: the data and the bounds, never narrower than the plot's least span nor
  // 2 % of the largest magnitude (so that ticks need at most four significant digits),
  // with a margin of 6 %.
  yRange(min, max) {
    let lo = min, hi = max;
    for (const bound of this.spec.bounds || []) {
      if (!Number.isFinite(bound)) continue;
      lo = lo == null ? bound : Math.min(lo, bound);
      hi = hi == null ? bound : Math.max(hi, bound);
    }
    if (lo == null || !Number.isFinite(lo) || !Number.isFinite(hi)) { lo = -1; hi = 1; }
    const least = Math.max(this.spec.minSpan || 1e-3, 0.02 * Math.max(Math.abs(lo), Math.abs(hi)));
    if (hi - lo < least) {
      const middle = (hi + lo) / 2;
      lo = middle - least / 2; hi = middle + least / 2;
    }
    const margin = 0.06 * (hi - lo);
    return [lo - margin, hi + margin];
  }

  // An axis's ticks, at whole steps from `origin`: zero for a value, the anchor (now,
  // or the instant of the pause) for time. Keeps the step for the labels.
  splits(axis, origin, min, max, step) {
    const { ticks, step: used } = ticksFrom(origin, min, max, step);
    this.steps[axis] = used;
    return ticks;
  }

  // The labels of an axis's ticks, counted from `origin`, with the decimals its step
  // needs; kept for the page's tests.
  labels(axis, splits, origin) {
    const decimals = stepDecimals(this.steps[axis]);
    this.ticks[axis] = splits.map((value) => formatTick(value - origin, decimals));
    return this.ticks[axis];
  }

  // A drag on the plot zooms every plot of the scope to its time range.
  selected(u) {
    if (u.select.width < 3) return;
    const from = u.posToVal(u.select.left, "x");
    const to = u.posToVal(u.select.left + u.select.width, "x");
    u.setSelect({ left: 0, top: 0, width: 0, height: 0 }, false);
    this.scope.zoom(from, to);
  }

  // The dashed bounds, and the solver's status as a band along the bottom.
  drawExtras(u) {
    const ctx = u.ctx, box = u.bbox, ratio = devicePixelRatio || 1;
    ctx.save();
    ctx.beginPath();
    ctx.rect(box.left, box.top, box.width, box.height);
    ctx.clip();
    ctx.setLineDash([5 * ratio, 4 * ratio]);
    ctx.strokeStyle = "#c62828";
    ctx.lineWidth = ratio;
    for (const bound of this.spec.bounds || []) {
      if (!Number.isFinite(bound)) continue;
      const y = u.valToPos(bound, "y", true);
      ctx.beginPath(); ctx.moveTo(box.left, y); ctx.lineTo(box.left + box.width, y); ctx.stroke();
    }
    if (this.spec.statusBand) {
      const times = u.data[0], height = 6 * ratio;
      for (let i = 0; i < this.rows.length; i++) {
        const x0 = u.valToPos(times[i], "x", true);
        const x1 = i + 1 < times.length ? u.valToPos(times[i + 1], "x", true) : x0 + ratio;
        ctx.fillStyle = STATUS_COLOURS[this.rows[i].status] || "#000";
        ctx.fillRect(x0, box.top + box.height - height, Math.max(ratio, x1 - x0), height);
      }
    }
    ctx.restore();
  }

  // Shows the rows of the source in [from, to] seconds.
  render(from, to) {
    const source = this.spec.source;
    const first = Math.max(0, firstAtOrAfter(source, from) - 1);
    const last = Math.min(source.length, firstAtOrAfter(source, to));
    this.rows = source.slice(first, last);
    const data = [this.rows.map((row) => row.at_ms / 1000)];
    for (const series of this.spec.series) {
      data.push(this.rows.map((row) => {
        const value = series.value(row);
        return value == null || !Number.isFinite(value) ? null : value;
      }));
    }
    this.drawn = this.rows.length;
    this.newestSeq = this.rows.length && this.rows[this.rows.length - 1].seq != null ? this.rows[this.rows.length - 1].seq : null;
    this.uplot.setData(data, false);
    this.uplot.setScale("x", { min: from, max: to });
    // Without a cursor on the plot, the legend reads the newest sample.
    if (this.uplot.cursor.left < 0 && this.rows.length) this.uplot.setLegend({ idx: this.rows.length - 1 });
  }

  resize() {
    this.uplot.setSize({ width: Math.max(200, this.container.clientWidth), height: 200 });
  }

  destroy() {
    this.uplot.destroy();
  }
}

class Scope {
  constructor({ windowS = 10, onState = () => {} } = {}) {
    this.syncKey = `zmpc-${Math.random().toString(36).slice(2)}`;
    this.plots = {};
    this.windowS = windowS;
    this.paused = false;
    this.zoomed = false;
    this.range = null;
    this.anchor = 0;
    this.onState = onState;
    addEventListener("resize", () => { for (const plot of Object.values(this.plots)) plot.resize(); this.draw(this.anchor); });
  }

  // Replaces the plots with those of `specs` ({name: spec}), in `containers` ({name: element}).
  setPlots(specs, containers) {
    for (const plot of Object.values(this.plots)) plot.destroy();
    this.plots = {};
    for (const [name, spec] of Object.entries(specs)) this.plots[name] = new ScopePlot(this, containers[name], spec);
    if (this.paused) this.draw(this.anchor);
  }

  // Redraws at `now` (seconds) when live; a paused scope keeps its window.
  draw(now) {
    if (!this.paused) {
      this.anchor = now;
      const oldest = this.oldest();
      const from = Number.isFinite(this.windowS) ? now - this.windowS : Math.min(oldest, now - 1);
      this.range = { from, to: now };
    }
    if (!this.range) return;
    for (const plot of Object.values(this.plots)) plot.render(this.range.from, this.range.to);
  }

  oldest() {
    let oldest = Infinity;
    for (const plot of Object.values(this.plots)) {
      if (plot.spec.source.length) oldest = Math.min(oldest, plot.spec.source[0].at_ms / 1000);
    }
    return oldest;
  }

  // The newest seq shown on the plots.
  shownSeq() {
    let seq = null;
    for (const plot of Object.values(this.plots)) if (plot.newestSeq != null) seq = Math.max(seq ?? -Infinity, plot.newestSeq);
    return seq;
  }

  pause() {
    if (this.paused) return;
    this.paused = true;
    this.state();
  }

  resume() {
    this.paused = false;
    this.zoomed = false;
    this.state();
  }

  // Zooms every plot to [from, to] seconds, and pauses.
  zoom(from, to) {
    if (!(to > from)) return;
    this.paused = true;
    this.zoomed = true;
    this.range = { from, to };
    this.draw(this.anchor);
    this.state();
  }

  // The window's length in seconds, or Infinity for everything held.
  setWindow(seconds) {
    this.windowS = seconds;
    if (this.paused) {
      const from = Number.isFinite(seconds) ? this.anchor - seconds : Math.min(this.oldest(), this.anchor - 1);
      this.range = { from, to: this.anchor };
      this.zoomed = false;
      this.draw(this.anchor);
    }
    this.state();
  }

  state() {
    this.onState({ paused: this.paused, zoomed: this.zoomed, anchor: this.anchor });
  }

  // The shown window as one PNG: each plot's canvas under its title, two to a row.
  png(titles) {
    const plots = Object.entries(this.plots);
    const ratio = devicePixelRatio || 1;
    const cell = plots.length ? plots[0][1].uplot.ctx.canvas : { width: 0, height: 0 };
    const titleHeight = Math.round(22 * ratio), columns = 2;
    const out = document.createElement("canvas");
    out.width = columns * cell.width;
    out.height = Math.ceil(plots.length / columns) * (cell.height + titleHeight);
    const g = out.getContext("2d");
    g.fillStyle = "#fff"; g.fillRect(0, 0, out.width, out.height);
    g.fillStyle = "#1d2330"; g.font = `${Math.round(13 * ratio)}px system-ui, sans-serif`; g.textBaseline = "middle";
    plots.forEach(([name, plot], i) => {
      const x = (i % columns) * cell.width, y = Math.floor(i / columns) * (cell.height + titleHeight);
      g.fillText(titles[name] || name, x + 8 * ratio, y + titleHeight / 2);
      g.drawImage(plot.uplot.ctx.canvas, x, y + titleHeight);
    });
    return new Promise((done) => out.toBlob(done, "image/png"));
  }
}

window.Scope = Scope;
