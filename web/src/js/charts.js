// The telemetry charts (uPlot): grip, angle, torque and EMG against time, sharing a cursor.
//
// Data arrive in batches (a websocket frame every ~20 ms); the charts redraw at most once per
// animation frame, from zero-copy views of the page's bounded sample window.

/* global uPlot */

const SYNC_KEY = "myohand-telemetry";
const CHART_HEIGHT_PX = 150;

function cssVar(name) {
  return getComputedStyle(document.documentElement).getPropertyValue(name).trim();
}

function fmt(digits) {
  return (_u, v) => (v == null || Number.isNaN(v) ? "–" : v.toFixed(digits));
}

/** Series layout of each chart: ring column per series. */
const CHART_SPECS = [
  {
    id: "chart-grip",
    series: [
      { column: "target_grip_nmm", label: "target −alpha", color: "--target", width: 2, digits: 1 },
      { column: "est_grip_nmm", label: "estimated −xi_hat", color: "--estimate", width: 2, digits: 1 },
      { column: "true_grip_nmm", label: "true −xi", color: "--true", width: 1.5, digits: 1, dash: [6, 4] },
      // The trust band (web/src/js/model.js): where the true grip is, given the estimate.
      { column: "trust_band_high_nmm", label: "trust band high", color: "--band", width: 0.5, digits: 1 },
      { column: "trust_band_low_nmm", label: "trust band low", color: "--band", width: 0.5, digits: 1 },
    ],
    bands: [["trust_band_high_nmm", "trust_band_low_nmm", "--band-fill"]],
  },
  { id: "chart-angle", series: [{ column: "theta_rad", label: "theta", color: "--ink", width: 1.5, digits: 4 }] },
  { id: "chart-torque", series: [{ column: "torque_nmm", label: "torque", color: "--bad", width: 1.5, digits: 1 }] },
  { id: "chart-emg", series: [{ column: "emg", label: "E", color: "--warn", width: 1.5, digits: 3 }] },
];

export const CHART_COLUMNS = [
  "t_s",
  ...new Set(CHART_SPECS.flatMap((spec) => spec.series.map((s) => s.column))),
];

export class TelemetryCharts {
  /**
   * @param {object} opts
   * @param {number} opts.windowS width of the scrolling time window, s
   */
  constructor({ windowS }) {
    this.windowS = windowS;
    this.source = null; // () => {t_s: ArrayLike, [column]: ArrayLike}
    this.mode = "live"; // "live": scroll with the newest sample; "replay": whole trial + cursor
    this.cursorT = null;
    this.overlay = null; // {columns: {[column]: array aligned with the source's t_s}, series}
    this.dirty = false;
    this.rafPending = false;
    this.plots = CHART_SPECS.map((spec) => this.makePlot(spec));
    this.observeSize();
  }

  makePlot(spec) {
    const el = document.getElementById(spec.id);
    const self = this;
    const opts = {
      width: Math.max(el.clientWidth, 200),
      height: CHART_HEIGHT_PX,
      pxAlign: false,
      cursor: { sync: { key: SYNC_KEY }, drag: { x: false, y: false } },
      legend: { live: true },
      scales: {
        x: {
          time: false,
          range: (_u, min, max) => {
            if (self.mode === "live") return [max - self.windowS, max];
            return [min, max > min ? max : min + 1];
          },
        },
        y: {
          range: (_u, min, max) => {
            // Keep a flat trace (a released hand, zero torque) readable instead of zoomed noise.
            if (!Number.isFinite(min) || !Number.isFinite(max)) return [0, 1];
            const span = max - min;
            const pad = span > 1e-9 ? span * 0.08 : Math.max(Math.abs(max) * 0.1, 1e-3);
            return [min - pad, max + pad];
          },
        },
      },
      axes: [
        { label: "t (s)", labelSize: 16, size: 36, values: (_u, ticks) => ticks.map((t) => t.toFixed(1)) },
        { size: 56 },
      ],
      series: [
        { label: "t", value: fmt(3) },
        ...spec.series.map((s) => ({
          label: s.label,
          stroke: cssVar(s.color),
          width: s.width,
          dash: s.dash,
          value: fmt(s.digits),
          spanGaps: false,
        })),
      ],
      hooks: { draw: [(u) => self.drawCursor(u)] },
    };
    const index = (column) => 1 + spec.series.findIndex((s) => s.column === column);
    if (spec.bands) {
      opts.bands = spec.bands.map(([hi, lo, fill]) => ({ series: [index(hi), index(lo)], fill: cssVar(fill) }));
    }
    const data = [[], ...spec.series.map(() => [])];
    const plot = new uPlot(opts, data, el);
    return { spec, plot, el };
  }

  observeSize() {
    const ro = new ResizeObserver(() => {
      for (const { plot, el } of this.plots) {
        const w = Math.max(el.clientWidth, 200);
        if (w !== plot.width) plot.setSize({ width: w, height: CHART_HEIGHT_PX });
      }
    });
    for (const { el } of this.plots) ro.observe(el);
  }

  /** Show or hide the true-grip trace (hidden on real hardware, where it does not exist). */
  setTrueGripAvailable(available) {
    const grip = this.plots[0];
    const idx = 1 + grip.spec.series.findIndex((s) => s.column === "true_grip_nmm");
    if (grip.plot.series[idx].show !== available) grip.plot.setSeries(idx, { show: available });
  }

  /**
   * Draw extra series on the grip chart (a replay's target, estimate and true grip over the
   * trial shown), or none (`null`). `overlay.series`: [{column, label, color, dash}], each
   * column an array aligned with the source's `t_s` (null where there is no value).
   */
  setOverlay(overlay) {
    const grip = this.plots[0];
    const base = 1 + grip.spec.series.length;
    while (grip.plot.series.length > base) grip.plot.delSeries(grip.plot.series.length - 1);
    this.overlay = overlay;
    for (const s of overlay?.series ?? []) {
      grip.plot.addSeries({
        label: s.label,
        stroke: cssVar(s.color),
        width: s.width ?? 1.5,
        dash: s.dash,
        value: fmt(1),
        spanGaps: false,
      });
    }
    grip.el.dataset.overlay = overlay ? String(overlay.id ?? "") : "";
    this.invalidate();
  }

  /** Use `source()` for the data and schedule a redraw. */
  setSource(source, mode) {
    this.source = source;
    this.mode = mode;
    this.invalidate();
  }

  setCursorTime(t) {
    this.cursorT = t;
    this.invalidate();
  }

  invalidate() {
    this.dirty = true;
    if (!this.rafPending) {
      this.rafPending = true;
      requestAnimationFrame(() => this.draw());
    }
  }

  draw() {
    this.rafPending = false;
    if (!this.dirty || !this.source) return;
    this.dirty = false;
    const cols = this.source();
    for (const [k, { spec, plot, el }] of this.plots.entries()) {
      // A source without a column (a replayed trial has no trust band) draws it empty.
      const empty = (s) => cols[s.column] ?? new Array(cols.t_s.length).fill(null);
      const extra = k === 0 && this.overlay ? this.overlay.series.map((s) => this.overlay.columns[s.column]) : [];
      plot.setData([cols.t_s, ...spec.series.map(empty), ...extra]);
      el.dataset.points = String(cols.t_s.length);
    }
  }

  drawCursor(u) {
    if (this.mode !== "replay" || this.cursorT == null) return;
    const x = u.valToPos(this.cursorT, "x", true);
    if (!Number.isFinite(x)) return;
    const { ctx, bbox } = u;
    ctx.save();
    ctx.strokeStyle = cssVar("--accent");
    ctx.lineWidth = 2 * devicePixelRatio;
    ctx.beginPath();
    ctx.moveTo(x, bbox.top);
    ctx.lineTo(x, bbox.top + bbox.height);
    ctx.stroke();
    ctx.restore();
  }
}
