// A small time-series plot on a canvas: lines over the last `windowS` seconds, with
// dashed horizontal bounds, axes and a legend. No dependencies.
"use strict";

const PALETTE = ["#1f5fbf", "#d9480f", "#2b8a3e", "#7048e8", "#c2255c", "#0b7285", "#5c940d", "#862e9c"];

class Plot {
  constructor(canvas, { windowS = 10, maxPoints = 4000 } = {}) {
    this.canvas = canvas;
    this.windowS = windowS;
    this.maxPoints = maxPoints;
    this.series = new Map();
    this.bounds = [];
    this.drawn = 0;
  }

  // Adds one point to series `name` at time `t` (seconds).
  push(name, t, value, style = {}) {
    if (!Number.isFinite(value)) return;
    let series = this.series.get(name);
    if (!series) {
      series = { name, points: [], color: style.color || PALETTE[this.series.size % PALETTE.length], dash: style.dash || [] };
      this.series.set(name, series);
    }
    series.points.push([t, value]);
    if (series.points.length > this.maxPoints) series.points.splice(0, series.points.length - this.maxPoints);
  }

  // Dashed horizontal lines, e.g. a force's bounds.
  setBounds(bounds) {
    this.bounds = bounds.filter((bound) => Number.isFinite(bound.value));
  }

  // How many points the plot holds in all.
  pointCount() {
    let count = 0;
    for (const series of this.series.values()) count += series.points.length;
    return count;
  }

  draw(now) {
    const canvas = this.canvas;
    const ratio = window.devicePixelRatio || 1;
    const width = canvas.clientWidth, height = canvas.clientHeight;
    if (canvas.width !== Math.round(width * ratio)) canvas.width = Math.round(width * ratio);
    if (canvas.height !== Math.round(height * ratio)) canvas.height = Math.round(height * ratio);
    const g = canvas.getContext("2d");
    g.setTransform(ratio, 0, 0, ratio, 0, 0);
    g.clearRect(0, 0, width, height);
    const left = 52, right = 8, top = 18, bottom = 20;
    const t1 = now, t0 = now - this.windowS;
    let lo = Infinity, hi = -Infinity;
    for (const series of this.series.values()) {
      while (series.points.length > 1 && series.points[1][0] < t0) series.points.shift();
      for (const [t, v] of series.points) if (t >= t0) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
    }
    for (const bound of this.bounds) { lo = Math.min(lo, bound.value); hi = Math.max(hi, bound.value); }
    if (!Number.isFinite(lo)) { lo = -1; hi = 1; }
    if (hi - lo < 1e-12) { const pad = Math.max(Math.abs(hi) * 0.1, 1e-6); lo -= pad; hi += pad; }
    const span = hi - lo; lo -= 0.06 * span; hi += 0.06 * span;
    const x = (t) => left + ((t - t0) / (t1 - t0)) * (width - left - right);
    const y = (v) => top + (1 - (v - lo) / (hi - lo)) * (height - top - bottom);
    g.strokeStyle = "#d8dce6"; g.fillStyle = "#687086"; g.font = "11px system-ui, sans-serif"; g.lineWidth = 1;
    g.textAlign = "right"; g.textBaseline = "middle";
    for (let i = 0; i <= 4; i++) {
      const v = lo + (i / 4) * (hi - lo);
      g.beginPath(); g.moveTo(left, y(v)); g.lineTo(width - right, y(v)); g.stroke();
      g.fillText(formatTick(v), left - 4, y(v));
    }
    g.textAlign = "center"; g.textBaseline = "top";
    for (let s = 0; s <= this.windowS; s += 2) g.fillText(`-${this.windowS - s}s`, x(t0 + s), height - bottom + 4);
    for (const bound of this.bounds) {
      g.save(); g.setLineDash([5, 4]); g.strokeStyle = bound.color || "#c62828";
      g.beginPath(); g.moveTo(left, y(bound.value)); g.lineTo(width - right, y(bound.value)); g.stroke(); g.restore();
    }
    let legendX = left + 4;
    g.textAlign = "left"; g.textBaseline = "top";
    let drawn = 0;
    for (const series of this.series.values()) {
      g.save(); g.strokeStyle = series.color; g.setLineDash(series.dash); g.lineWidth = 1.5; g.beginPath();
      let started = false;
      for (const [t, v] of series.points) {
        if (t < t0) continue;
        if (started) g.lineTo(x(t), y(v)); else { g.moveTo(x(t), y(v)); started = true; }
        drawn++;
      }
      g.stroke(); g.restore();
      g.fillStyle = series.color; g.fillText(series.name, legendX, 2);
      legendX += g.measureText(series.name).width + 14;
    }
    this.drawn = drawn;
  }
}

function formatTick(v) {
  const a = Math.abs(v);
  if (a !== 0 && (a < 1e-3 || a >= 1e5)) return v.toExponential(1);
  return Number(v.toPrecision(3)).toString();
}

window.Plot = Plot;
