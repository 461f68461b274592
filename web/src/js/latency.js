// The latency budget, live (server/latency.py): a stacked bar of where the delay between the
// muscle and this screen goes, stage by stage (p50 widths, p95 in the table), and the page's
// part of the measurement: an NTP-style clock exchange with the server and reports of when
// samples frames arrived and were drawn. The reports change nothing on the console; the
// server bounds and rate-limits them (at most 10 messages a second; this page sends ~3).

const REPORT_PERIOD_MS = 500;
const CLOCK_PERIOD_MS = 2000;
const MAX_REPORT_FRAMES = 32; // server.latency.MAX_REPORT_FRAMES
const CLOCK_SAMPLES = 8;

/** Offset (server minus page) and round trip of one exchange, from its four stamps (ms). */
export function clockOffset(t0, t1, t2, t3) {
  return { offsetMs: (t1 - t0 + (t2 - t3)) / 2, rttMs: t3 - t0 - (t2 - t1) };
}

function ms(v) {
  return Number.isFinite(v) ? v.toFixed(v < 10 ? 2 : 1) : "–";
}

export class LatencyPanel {
  /** @param {import("./telemetry.js").TelemetryClient} socket */
  constructor(socket) {
    this.socket = socket;
    this.undrawn = []; // [last_seq, rx_ms] received, waiting for the next animation frame
    this.frames = []; // [last_seq, rx_ms, drawn_ms] waiting for the next report
    this.rafPending = false;
    this.answer = null; // [t0, t3] of the newest clock answer, for the next report
    this.samples = []; // recent exchanges, {offsetMs, rttMs}
    this.estimate = null; // the one with the smallest round trip
    this.budget = null;
    socket.addTap((frame, rx) => this.onFrame(frame, rx));
    setInterval(() => this.report(), REPORT_PERIOD_MS);
    setInterval(() => this.sync(), CLOCK_PERIOD_MS);
  }

  onFrame(frame, rx) {
    switch (frame.type) {
      case "samples": {
        const n = Number(frame.n) || 0;
        if (!n) return;
        const k = Number(frame.decimate) || 1;
        this.undrawn.push([Number(frame.seq0) + (n - 1) * k, rx]);
        if (this.undrawn.length > MAX_REPORT_FRAMES) this.undrawn.shift();
        if (!this.rafPending) {
          // Registered after the charts' own request for this frame (the tap runs after the
          // page's handler), so this runs once they are drawn.
          this.rafPending = true;
          requestAnimationFrame(() => this.drawn());
        }
        break;
      }
      case "clock":
        this.onClock(frame, rx);
        break;
      case "status":
        if (frame.latency && typeof frame.latency === "object") this.show(frame.latency);
        break;
      default:
        break;
    }
  }

  drawn() {
    this.rafPending = false;
    const t = performance.now();
    for (const [seq, rx] of this.undrawn) this.frames.push([seq, rx, t]);
    this.undrawn = [];
    if (this.frames.length > MAX_REPORT_FRAMES) this.frames.splice(0, this.frames.length - MAX_REPORT_FRAMES);
  }

  sync() {
    if (this.socket.isOpen) this.socket.send({ type: "clock", t0: performance.now() });
  }

  onClock(frame, t3) {
    const { t0, t1, t2 } = frame;
    if (![t0, t1, t2].every(Number.isFinite)) return;
    this.answer = [t0, t3];
    this.samples.push(clockOffset(t0, t1, t2, t3));
    if (this.samples.length > CLOCK_SAMPLES) this.samples.shift();
    this.estimate = this.samples.reduce((a, b) => (b.rttMs < a.rttMs ? b : a));
  }

  report() {
    if (!this.socket.isOpen) return;
    if (!this.estimate) this.sync(); // the first exchange, soon after connecting
    if (!this.frames.length && !this.answer) return;
    this.socket.send({ type: "latency", clock: this.answer, frames: this.frames });
    this.answer = null;
    this.frames = [];
  }

  /** Draw the budget (the `latency` of a status frame or of /api/health). */
  show(budget) {
    const stages = Array.isArray(budget.stages) ? budget.stages : [];
    this.budget = budget;
    const bar = document.getElementById("latency-bar");
    const rows = document.getElementById("latency-rows");
    if (!bar || !rows) return;
    const live = stages.filter((s) => s.n > 0 && Number.isFinite(s.p50_ms));
    const total = live.reduce((a, s) => a + Math.max(s.p50_ms, 0), 0);
    bar.replaceChildren(
      ...live.map((s) => {
        const seg = document.createElement("span");
        seg.className = `latency-seg latency-${s.stage}`;
        seg.style.flexGrow = String(total > 0 ? Math.max(s.p50_ms, 0) / total : 0);
        seg.dataset.stage = s.stage;
        seg.dataset.p50 = String(s.p50_ms);
        seg.title = `${s.label}: p50 ${ms(s.p50_ms)} ms, p95 ${ms(s.p95_ms)} ms`;
        return seg;
      }),
    );
    bar.dataset.stages = String(live.length);
    rows.replaceChildren(
      ...stages.map((s) => {
        const tr = document.createElement("tr");
        tr.dataset.stage = s.stage;
        const key = document.createElement("td");
        const swatch = document.createElement("span");
        swatch.className = `latency-swatch latency-${s.stage}`;
        key.append(swatch, document.createTextNode(` ${s.label}`));
        const cells = [ms(s.p50_ms), ms(s.p95_ms), String(s.n ?? 0)].map((text) => {
          const td = document.createElement("td");
          td.textContent = text;
          return td;
        });
        tr.append(key, ...cells);
        return tr;
      }),
    );
    const totalEl = document.getElementById("latency-total");
    if (totalEl) totalEl.textContent = `${ms(budget.total_p50_ms)} ms (p50 sum), ${ms(budget.total_p95_ms)} ms (p95 sum)`;
    const clockEl = document.getElementById("latency-clock");
    if (clockEl) {
      const e = this.estimate;
      clockEl.textContent = e
        ? `clock offset ${e.offsetMs.toFixed(1)} ms ± ${(e.rttMs / 2).toFixed(2)} ms (round trip ${e.rttMs.toFixed(2)} ms)`
        : "clock offset: not measured yet";
    }
  }
}
