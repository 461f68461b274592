// "What if": run a stored trial's recorded EMG through another controller, set-point map or
// object/plant model (POST /api/trials/{id}/replay, docs/trials.md "Replay through another
// controller"), then overlay the replay on the grip chart (target, estimated and true grip)
// and show the two trials' metrics side by side with the differences (the replay's
// metrics.replay, computed by the server: controller/trials/replay.py).
//
// The panel lives in the trials panel's replay bar: it opens with a trial shown in the charts
// (the "myohand:replay-open" event of trials.js) and closes with it ("myohand:replay-close").
// Offered only when the server's OpenAPI document has the replay route.

import { getJson, postJson } from "./api.js";

const REPLAY_PATH = "/api/trials/{trial_id}/replay";
const FINAL = new Set(["done", "aborted", "interrupted", "failed"]);
const POLL_MS = 250;
const WAIT_MS = 120000;

/** The grip chart's extra series while a replay is overlaid (columns of the overlay). */
export const OVERLAY_SERIES = [
  { column: "replay_target_grip_nmm", label: "replay target", color: "--replay-target", width: 1.5, dash: [2, 3] },
  { column: "replay_est_grip_nmm", label: "replay estimated", color: "--replay-estimate", width: 2, dash: [4, 3] },
  { column: "replay_true_grip_nmm", label: "replay true", color: "--replay-true", width: 2, dash: [10, 3] },
];
const OVERLAY_FROM = {
  replay_target_grip_nmm: "alpha_nmm",
  replay_est_grip_nmm: "xi_hat_nmm",
  replay_true_grip_nmm: "xi_true_nmm",
};

/** The request fields the form offers: name, label, unit, and where the source has it. */
const NUMBER_FIELDS = [
  { name: "epsilon", label: "epsilon", unit: "", from: (s) => s?.controller?.epsilon },
  { name: "rho", label: "rho", unit: "s", from: (s) => s?.controller?.rho },
  { name: "gain_nmm", label: "gain", unit: "N·mm", from: (s) => s?.setpoint?.gain_nmm },
  { name: "offset_nmm", label: "offset", unit: "N·mm", from: (s) => s?.setpoint?.offset_nmm },
  { name: "stiffness_nmm_per_rad", label: "object stiffness", unit: "N·mm/rad", from: (s) => s?.object?.stiffness_nmm_per_rad },
  { name: "contact_rad", label: "contact", unit: "rad", from: (s) => s?.object?.contact_rad },
  { name: "k_scale", label: "k scale", unit: "true/model", from: (s) => s?.plant?.k_scale },
  { name: "c_scale", label: "c scale", unit: "true/model", from: (s) => s?.plant?.c_scale },
];
const SELECT_FIELDS = [
  { name: "mode", label: "set point", options: ["proportional", "integrating"], from: (s) => s?.setpoint?.mode },
  { name: "object_kind", label: "object", options: ["none", "sponge", "rigid"], from: (s) => s?.object?.kind },
];

/** Rows of the comparison table: [key in metrics.replay.summary, label]. */
const SUMMARY_ROWS = [
  ["max_abs_steady_state_error_nmm", "largest |steady-state error| (N·mm)"],
  ["max_abs_estimation_error_nmm", "largest |estimation error| (N·mm)"],
  ["worst_settling_time_s", "worst settling time (s)"],
  ["max_overshoot_pct", "largest overshoot (%)"],
  ["max_grip_std_nmm", "largest grip variability (N·mm)"],
  ["unsettled_segments", "unsettled segments"],
];
const SEGMENT_ROWS = [
  ["target_grip_nmm", "target grip (N·mm)"],
  ["settled_grip_true_nmm", "settled true grip (N·mm)"],
  ["settled_grip_est_nmm", "settled estimated grip (N·mm)"],
  ["settling_time_s", "settling time (s)"],
  ["overshoot_pct", "overshoot (%)"],
];
const SAMPLE_ROWS = [
  ["alpha_nmm", "largest |Δ target| (N·mm)"],
  ["xi_hat_nmm", "largest |Δ estimated grip| (N·mm)"],
  ["xi_true_nmm", "largest |Δ true grip| (N·mm)"],
];

function num(v, digits = 4) {
  if (typeof v !== "number" || !Number.isFinite(v)) return "–";
  if (Number.isInteger(v)) return String(v);
  return Number(v.toPrecision(digits)).toString();
}

function signed(v) {
  if (typeof v !== "number" || !Number.isFinite(v)) return "–";
  return v > 0 ? `+${num(v)}` : num(v);
}

function el(tag, attrs = {}, text) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (text !== undefined) e.textContent = text;
  return e;
}

export class WhatIfPanel {
  constructor(app) {
    this.app = app;
    this.root = document.getElementById("whatif");
    this.source = null; // {id, detail, columns, stride}
    this.busy = false;
    this.enabled = false;
    this.runToken = 0;
  }

  /** @param {object} paths the server's OpenAPI paths */
  start(paths) {
    if (!this.root || !paths[REPLAY_PATH]) return;
    this.enabled = true;
    this.build();
    document.addEventListener("myohand:replay-open", (ev) => this.open(ev.detail));
    document.addEventListener("myohand:replay-close", () => this.close());
  }

  build() {
    const title = el("h3", { id: "whatif-title", class: "form-title" }, "What if: replay this trial's EMG through…");
    const help = el(
      "p",
      { class: "help", id: "whatif-help" },
      "The recorded EMG level, tick by tick, through the fast simulator with the values you " +
        "change (empty: the trial's own, shown greyed). The replay is stored as a new trial linked " +
        "to this one and drawn over the grip chart.",
    );
    const form = el("form", { id: "whatif-form", class: "whatif-grid", "aria-describedby": "whatif-help" });
    for (const f of NUMBER_FIELDS) {
      const id = `whatif-${f.name}`;
      const label = el("label", { for: id }, f.label);
      if (f.unit) label.append(" ", el("span", { class: "unit" }, f.unit));
      const input = el("input", { id, name: f.name, type: "text", inputmode: "decimal", autocomplete: "off" });
      const cell = el("div", { class: "whatif-field" });
      cell.append(label, input);
      form.append(cell);
    }
    for (const f of SELECT_FIELDS) {
      const id = `whatif-${f.name}`;
      const select = el("select", { id, name: f.name });
      select.append(el("option", { value: "" }, "the trial's"));
      for (const o of f.options) select.append(el("option", { value: o }, o));
      const cell = el("div", { class: "whatif-field" });
      cell.append(el("label", { for: id }, f.label), select);
      form.append(cell);
    }
    const run = el("button", { id: "whatif-run", class: "btn", type: "submit" }, "Run replay");
    const clear = el("button", { id: "whatif-clear", class: "btn btn-small", type: "button" }, "Clear overlay");
    clear.disabled = true;
    form.append(run, clear);
    form.addEventListener("submit", (ev) => {
      ev.preventDefault();
      this.run();
    });
    clear.addEventListener("click", () => this.clearOverlay());
    const msg = el("p", { id: "whatif-msg", class: "form-msg", role: "status", "aria-live": "polite" });
    const wrap = el("div", { id: "whatif-result", class: "table-wrap" });
    wrap.hidden = true;
    this.root.replaceChildren(title, help, form, msg, wrap);
  }

  setMessage(text, kind) {
    const m = document.getElementById("whatif-msg");
    m.textContent = text;
    m.className = `form-msg ${kind ?? ""}`;
  }

  open(source) {
    if (!this.enabled) return;
    this.runToken += 1; // a replay still running for the previous trial is not drawn here
    this.source = source;
    this.clearOverlay();
    const snap = source.detail?.snapshot ?? {};
    for (const f of NUMBER_FIELDS) {
      const input = document.getElementById(`whatif-${f.name}`);
      const v = f.from(snap);
      input.value = "";
      input.placeholder = typeof v === "number" ? num(v, 6) : "";
    }
    for (const f of SELECT_FIELDS) {
      const select = document.getElementById(`whatif-${f.name}`);
      select.value = "";
      const v = f.from(snap);
      select.options[0].textContent = v ? `the trial's (${v})` : "the trial's";
    }
    this.root.dataset.source = String(source.id);
    this.setMessage("");
    this.root.hidden = false;
    // A replay shown on its own: compare it with its source right away.
    const comparison = source.detail?.metrics?.replay;
    if (source.detail?.source_id && comparison) this.renderTable(comparison, source.id);
  }

  close() {
    this.runToken += 1;
    this.source = null;
    if (this.root) this.root.hidden = true;
    this.clearOverlay();
  }

  clearOverlay() {
    this.app.charts.setOverlay(null);
    const wrap = document.getElementById("whatif-result");
    if (wrap) {
      wrap.hidden = true;
      wrap.replaceChildren();
    }
    const clear = document.getElementById("whatif-clear");
    if (clear) clear.disabled = true;
    if (this.root) delete this.root.dataset.replay;
  }

  /** The request body from the form; throws naming the field. */
  body() {
    const out = {};
    for (const f of NUMBER_FIELDS) {
      const raw = document.getElementById(`whatif-${f.name}`).value.trim();
      if (raw === "") continue;
      const v = Number(raw);
      if (!Number.isFinite(v)) throw new Error(`${f.label}: a number, or empty for the trial's`);
      out[f.name] = v;
    }
    for (const f of SELECT_FIELDS) {
      const v = document.getElementById(`whatif-${f.name}`).value;
      if (v) out[f.name] = v;
    }
    return out;
  }

  async run() {
    if (!this.source || this.busy) return;
    let body;
    try {
      body = this.body();
    } catch (err) {
      this.setMessage(err.message, "error");
      return;
    }
    const token = ++this.runToken;
    const source = this.source;
    const btn = document.getElementById("whatif-run");
    this.busy = true;
    btn.disabled = true;
    try {
      const created = await postJson(`/api/trials/${encodeURIComponent(source.id)}/replay`, body);
      this.setMessage(`Replay ${created.id} running…`);
      let record = created;
      const deadline = performance.now() + WAIT_MS;
      while (!FINAL.has(record.status)) {
        if (performance.now() > deadline) throw new Error(`replay ${created.id} did not finish in time`);
        await new Promise((r) => setTimeout(r, POLL_MS));
        record = await getJson(`/api/trials/${encodeURIComponent(created.id)}`);
      }
      if (token !== this.runToken) return; // the operator moved on meanwhile
      if (record.status !== "done") {
        this.setMessage(`Replay ${record.id} ${record.status}${record.error ? `: ${record.error}` : ""}`, "error");
        return;
      }
      const cols = await getJson(`/api/trials/${encodeURIComponent(record.id)}/samples?format=json`, {
        timeoutMs: 30000,
      });
      if (token !== this.runToken) return;
      this.showOverlay(record.id, cols);
      this.renderTable(record.metrics?.replay ?? {}, record.id);
      const changed = Object.entries(body).map(([k, v]) => `${k} ${v}`).join(", ") || "nothing changed";
      this.setMessage(`Replay ${record.id} (${changed}) is drawn over the grip chart.`, "ok");
      this.app.trials?.refresh?.();
    } catch (err) {
      this.setMessage(`Replay refused: ${err.message}`, "error");
    } finally {
      this.busy = false;
      btn.disabled = false;
    }
  }

  /** The replay's grips at the source's samples (tick seq[j] of the replay), decimated like the charts. */
  showOverlay(replayId, cols) {
    const src = this.source.columns;
    const seq = Array.isArray(src.seq) ? src.seq : src.t_s.map((_, i) => i);
    const stride = this.source.stride ?? 1;
    const columns = {};
    for (const s of OVERLAY_SERIES) {
      const from = cols[OVERLAY_FROM[s.column]] ?? [];
      const out = new Array(Math.ceil(seq.length / stride));
      for (let j = 0, k = 0; j < seq.length; j += stride, k++) {
        const v = from[seq[j]];
        out[k] = v === null || v === undefined ? null : -v;
      }
      columns[s.column] = out;
    }
    this.app.charts.setOverlay({ id: replayId, series: OVERLAY_SERIES, columns });
    this.root.dataset.replay = String(replayId);
    document.getElementById("whatif-clear").disabled = false;
  }

  renderTable(comparison, replayId) {
    const table = el("table", { id: "whatif-table", class: "trials-table whatif-table" });
    const caption = el("caption", {}, `Trial ${comparison.source_id ?? "?"} and its replay ${replayId}: metrics side by side`);
    const head = el("thead");
    const hr = el("tr");
    for (const h of ["metric", "source", "replay", "difference (replay − source)"]) hr.append(el("th", { scope: "col" }, h));
    head.append(hr);
    const bodyEl = el("tbody");
    const row = (key, label, cell) => {
      const tr = el("tr", { "data-metric": key });
      tr.append(el("th", { scope: "row" }, label));
      tr.append(el("td", { "data-role": "source" }, num(cell?.source)));
      tr.append(el("td", { "data-role": "replay" }, num(cell?.replay)));
      const d = el("td", { "data-role": "diff" }, signed(cell?.diff));
      if (typeof cell?.diff === "number" && cell.diff !== 0) d.className = "whatif-changed";
      tr.append(d);
      bodyEl.append(tr);
    };
    for (const [key, label] of SUMMARY_ROWS) row(key, label, comparison.summary?.[key]);
    for (const seg of comparison.segments ?? []) {
      const where = `segment ${seg.index} (E ${num(seg.emg, 3)}, from ${num(seg.t_start_s, 3)} s)`;
      for (const [key, label] of SEGMENT_ROWS) row(`segment.${seg.index}.${key}`, `${where}: ${label}`, seg[key]);
    }
    const samples = comparison.samples ?? {};
    for (const [key, label] of SAMPLE_ROWS) {
      const v = samples.max_abs_diff?.[key];
      const rel = samples.max_abs_diff_rel_span?.[key];
      const tr = el("tr", { "data-metric": `samples.${key}` });
      tr.append(el("th", { scope: "row" }, label));
      tr.append(el("td", { "data-role": "source" }, ""), el("td", { "data-role": "replay" }, ""));
      const text = typeof rel === "number" ? `${num(v)} (${num(rel * 100, 3)} % of the target's span)` : num(v);
      tr.append(el("td", { "data-role": "diff" }, text));
      bodyEl.append(tr);
    }
    table.append(caption, head, bodyEl);
    const wrap = document.getElementById("whatif-result");
    wrap.replaceChildren(table);
    wrap.hidden = false;
  }
}
