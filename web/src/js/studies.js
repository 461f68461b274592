// The studies panel (server/routes/studies.py, docs/trials.md "Studies"): start a grid study,
// list the studies (progress from the websocket's `study` frames, refreshed every 2 s), show a
// heat map of a chosen metric over two chosen parameters (each cell: the worst — largest —
// value over the other parameters), and the worst runs, each one click from a replay: the
// run's document is posted as a fast trial and opened in the trials panel when it is done.
//
// The panel appears only when the server's OpenAPI document has the study routes.

import { getJson, postJson } from "./api.js";

const POLL_MS = 2000;
const ACTIVE = new Set(["queued", "running"]);
export const PARAMS = ["epsilon", "rho", "stiffness", "k_scale", "c_scale"];
export const METRICS = [
  "max_abs_steady_state_error_nmm",
  "mean_abs_steady_state_error_nmm",
  "max_abs_estimation_error_nmm",
  "mean_abs_estimation_error_nmm",
  "worst_settling_time_s",
  "max_overshoot_pct",
  "max_grip_std_nmm",
  "unsettled_segments",
];
/** Distinct values up to which a parameter is one heat-map column per value; beyond, bins. */
const MAX_LEVELS = 16;
const BINS = 10;

const $ = (id) => document.getElementById(id);

function fmt(v, digits = 4) {
  return typeof v === "number" && Number.isFinite(v) ? Number(v.toPrecision(digits)).toString() : "–";
}

/** Cell edges of one axis: its distinct values, or BINS equal bins when there are many. */
export function axisLevels(values) {
  const distinct = [...new Set(values.filter((v) => Number.isFinite(v)))].sort((a, b) => a - b);
  if (distinct.length <= MAX_LEVELS) {
    return { labels: distinct.map((v) => fmt(v, 3)), index: (v) => distinct.indexOf(v) };
  }
  const lo = distinct[0];
  const hi = distinct[distinct.length - 1];
  const w = (hi - lo) / BINS;
  const labels = Array.from({ length: BINS }, (_, k) => `${fmt(lo + k * w, 3)}–${fmt(lo + (k + 1) * w, 3)}`);
  return { labels, index: (v) => Math.min(BINS - 1, Math.max(0, Math.floor((v - lo) / w))) };
}

/** The heat map's grid: `cells[iy][ix]` = the largest `metric` over the runs in that cell. */
export function heatGrid(columns, metric, xParam, yParam) {
  const xs = columns[xParam];
  const ys = columns[yParam];
  const zs = columns[metric];
  const ax = axisLevels(xs);
  const ay = axisLevels(ys);
  const cells = ay.labels.map(() => ax.labels.map(() => null));
  for (let i = 0; i < zs.length; i++) {
    const z = zs[i];
    if (typeof z !== "number" || !Number.isFinite(z)) continue;
    const ix = ax.index(xs[i]);
    const iy = ay.index(ys[i]);
    if (ix < 0 || iy < 0) continue;
    if (cells[iy][ix] === null || z > cells[iy][ix]) cells[iy][ix] = z;
  }
  return { xLabels: ax.labels, yLabels: ay.labels, cells };
}

/** Light yellow (low) to dark red (high). */
function colour(t) {
  const r = Math.round(255 - 80 * t);
  const g = Math.round(240 - 210 * t);
  const b = Math.round(180 - 160 * t);
  return `rgb(${r},${g},${b})`;
}

export class StudiesPanel {
  constructor(app) {
    this.app = app;
    this.panel = document.querySelector(".panel-studies");
    this.body = $("studies-body");
    this.msg = $("studies-msg");
    this.progress = new Map(); // study id -> latest `study` frame
    this.selected = null; // {id, columns, study}
    this.timer = null;
    this.refreshing = false;
  }

  /** @param {object} paths the server's OpenAPI paths */
  async start(paths) {
    if (!paths["/api/studies"]) return;
    this.panel.hidden = false;
    for (const [id, names] of [["study-metric", METRICS], ["study-x", PARAMS], ["study-y", PARAMS]]) {
      $(id).replaceChildren(...names.map((n) => new Option(n, n)));
    }
    $("study-x").value = "epsilon";
    $("study-y").value = "k_scale";
    for (const id of ["study-metric", "study-x", "study-y"]) {
      $(id).addEventListener("change", () => this.draw());
    }
    $("study-start").addEventListener("click", () => this.create());
    $("studies-refresh").addEventListener("click", () => this.refresh());
    this.body.addEventListener("click", (ev) => this.onTableClick(ev));
    $("study-worst").addEventListener("click", (ev) => {
      const btn = ev.target.closest("button[data-run]");
      if (btn) this.replay(Number(btn.dataset.run));
    });
    await this.refresh();
    this.timer = setInterval(() => this.refresh(), POLL_MS);
  }

  setMessage(text, kind) {
    this.msg.textContent = text;
    this.msg.className = `form-msg ${kind ?? ""}`;
  }

  /** A `study` frame from the websocket (server/routes/studies.py). */
  onFrame(frame) {
    this.progress.set(String(frame.id), frame);
    const row = this.body.querySelector(`tr[data-id="${CSS.escape(String(frame.id))}"]`);
    if (row) row.cells[3].textContent = this.statusText({ id: frame.id, status: frame.status });
    if (!ACTIVE.has(frame.status)) this.refresh();
  }

  statusText(s) {
    const p = this.progress.get(String(s.id));
    if (!ACTIVE.has(s.status) || !p || !ACTIVE.has(p.status)) return s.status;
    const rate = p.runs_per_s ? `${p.runs_per_s.toFixed(0)} runs/s` : "";
    const eta = Number.isFinite(p.eta_s) ? `ETA ${Math.ceil(p.eta_s)} s` : "";
    return `${p.done}/${p.total} ${rate} ${eta}`.trim();
  }

  async refresh() {
    if (this.refreshing) return;
    this.refreshing = true;
    let studies;
    try {
      studies = (await getJson("/api/studies")).studies ?? [];
    } catch (err) {
      this.setMessage(`Study list unavailable: ${err.message}`, "error");
      return;
    } finally {
      this.refreshing = false;
    }
    this.render(studies);
  }

  render(studies) {
    const rows = studies.map((s) => {
      const tr = document.createElement("tr");
      const id = String(s.id);
      tr.dataset.id = id;
      tr.dataset.status = s.status;
      if (this.selected && this.selected.id === id) tr.setAttribute("aria-current", "true");
      const cells = [id, s.name ?? "", s.kind, this.statusText(s), `${s.n_done}/${s.n_runs}`,
        s.created_at ? new Date(s.created_at).toLocaleString() : ""];
      cells.forEach((c) => {
        tr.insertCell().textContent = String(c ?? "");
      });
      if (s.error) tr.cells[3].title = s.error;
      const actions = tr.insertCell();
      const label = s.name ? `${s.name} (${id})` : id;
      const show = this.button("show", "Show", `Show study ${label}`);
      show.disabled = !s.n_done;
      actions.append(show);
      if (ACTIVE.has(s.status)) actions.append(this.button("cancel", "Cancel", `Cancel study ${label}`));
      for (const format of ["csv", "parquet"]) {
        const a = document.createElement("a");
        a.className = "btn btn-small";
        a.href = `/api/studies/${encodeURIComponent(id)}/runs?format=${format}`;
        a.download = `study-${id}.${format}`;
        a.textContent = format.toUpperCase();
        a.setAttribute("aria-label", `Download the runs of study ${label} as ${format}`);
        actions.append(a);
      }
      return tr;
    });
    this.body.replaceChildren(...rows);
    $("studies-empty").hidden = rows.length > 0;
  }

  button(action, text, label) {
    const b = document.createElement("button");
    b.className = "btn btn-small";
    b.type = "button";
    b.dataset.action = action;
    b.textContent = text;
    b.setAttribute("aria-label", label);
    return b;
  }

  onTableClick(ev) {
    const btn = ev.target.closest("button[data-action]");
    if (!btn) return;
    const id = btn.closest("tr").dataset.id;
    if (btn.dataset.action === "show") this.show(id);
    if (btn.dataset.action === "cancel") this.cancel(id);
  }

  /** The grid of the form: `{param: [values]}` from the comma-separated fields. */
  formGrid() {
    const grid = {};
    for (const p of PARAMS) {
      const raw = $(`study-grid-${p}`).value.trim();
      if (!raw) continue;
      const values = raw.split(",").map((v) => Number(v.trim()));
      if (values.some((v) => !Number.isFinite(v) || v <= 0)) {
        throw new Error(`${p}: comma-separated numbers > 0`);
      }
      grid[p] = values;
    }
    return grid;
  }

  async create() {
    let grid;
    const duration = Number($("study-duration").value);
    try {
      grid = this.formGrid();
      if (!Number.isFinite(duration) || duration <= 0) throw new Error("duration: a number of seconds > 0");
    } catch (err) {
      this.setMessage(err.message, "error");
      return;
    }
    const body = {
      name: $("study-name").value.trim(),
      kind: "grid",
      preset: "paper-grasp",
      duration_s: duration,
      grid,
    };
    try {
      const study = await postJson("/api/studies", body);
      this.setMessage(`Study ${study.id} queued: ${study.n_runs} runs.`, "ok");
      this.refresh();
    } catch (err) {
      this.setMessage(`Study refused: ${err.message}`, "error");
    }
  }

  async cancel(id) {
    try {
      await postJson(`/api/studies/${encodeURIComponent(id)}/cancel`);
      this.setMessage(`Study ${id} cancelled.`, "ok");
    } catch (err) {
      this.setMessage(`Cancel failed: ${err.message}`, "error");
    }
    this.refresh();
  }

  async show(id) {
    try {
      const [study, runs] = await Promise.all([
        getJson(`/api/studies/${encodeURIComponent(id)}`),
        getJson(`/api/studies/${encodeURIComponent(id)}/runs`),
      ]);
      this.selected = { id, study, columns: runs.columns };
    } catch (err) {
      this.setMessage(`Study ${id} unavailable: ${err.message}`, "error");
      return;
    }
    $("study-view").hidden = false;
    $("study-title").textContent = `Study ${id}${this.selected.study.name ? ` — ${this.selected.study.name}` : ""}`;
    const metric = this.selected.study.spec?.metric;
    if (metric) $("study-metric").value = metric;
    // Default axes: the first two parameters the study varies.
    const varied = PARAMS.filter((p) => new Set(this.selected.columns[p]).size > 1);
    if (varied.length >= 2) {
      $("study-x").value = varied[0];
      $("study-y").value = varied[1];
    }
    this.draw();
    this.renderSummary();
    this.refresh();
  }

  renderSummary() {
    const s = this.selected?.study?.summary;
    const out = $("study-summary");
    if (!s) {
      out.textContent = "No summary yet (the study has not ended).";
      $("study-worst").replaceChildren();
      return;
    }
    const pct = s.percentiles?.[s.metric];
    out.textContent =
      `${s.n_ok}/${s.n_runs} runs ok; failed ${fmt(s.fraction_failed, 3)}, unsettled ` +
      `${fmt(s.fraction_unsettled, 3)}, unstable ${fmt(s.fraction_unstable, 3)}` +
      (pct ? `; ${s.metric} p5 ${fmt(pct.p5)} · p50 ${fmt(pct.p50)} · p95 ${fmt(pct.p95)}` : "");
    const items = (s.worst ?? []).map((w) => {
      const li = document.createElement("li");
      const params = PARAMS.map((p) => `${p} ${fmt(w[p])}`).join(", ");
      li.append(`run ${w.run}: ${s.metric} ${fmt(w[s.metric])} (${params}) `);
      const b = document.createElement("button");
      b.className = "btn btn-small";
      b.type = "button";
      b.dataset.run = String(w.run);
      b.textContent = "Replay";
      b.setAttribute("aria-label", `Replay run ${w.run} as a trial`);
      li.append(b);
      return li;
    });
    $("study-worst").replaceChildren(...items);
  }

  draw() {
    if (!this.selected) return;
    const metric = $("study-metric").value;
    const xp = $("study-x").value;
    const yp = $("study-y").value;
    const { xLabels, yLabels, cells } = heatGrid(this.selected.columns, metric, xp, yp);
    const canvas = $("study-heatmap");
    const ctx = canvas.getContext("2d");
    const left = 90;
    const bottom = 46;
    const top = 10;
    const right = 10;
    const w = canvas.width - left - right;
    const h = canvas.height - top - bottom;
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    const flat = cells.flat().filter((v) => v !== null);
    const lo = Math.min(...flat);
    const hi = Math.max(...flat);
    const cw = w / Math.max(1, xLabels.length);
    const ch = h / Math.max(1, yLabels.length);
    ctx.font = "11px system-ui, sans-serif";
    ctx.textAlign = "center";
    ctx.textBaseline = "middle";
    cells.forEach((row, iy) => {
      row.forEach((v, ix) => {
        const x = left + ix * cw;
        const y = top + (yLabels.length - 1 - iy) * ch; // low values at the bottom
        ctx.fillStyle = v === null ? "#eee" : colour(hi > lo ? (v - lo) / (hi - lo) : 0.5);
        ctx.fillRect(x, y, cw - 1, ch - 1);
        if (cw > 34 && ch > 14) {
          ctx.fillStyle = "#222";
          ctx.fillText(v === null ? "" : fmt(v, 3), x + cw / 2, y + ch / 2);
        }
      });
    });
    ctx.fillStyle = "#333";
    xLabels.forEach((l, ix) => ctx.fillText(l, left + (ix + 0.5) * cw, top + h + 12));
    ctx.fillText(xp, left + w / 2, top + h + 32);
    ctx.textAlign = "right";
    yLabels.forEach((l, iy) => ctx.fillText(l, left - 6, top + (yLabels.length - 0.5 - iy) * ch));
    ctx.save();
    ctx.translate(12, top + h / 2);
    ctx.rotate(-Math.PI / 2);
    ctx.textAlign = "center";
    ctx.fillText(yp, 0, 0);
    ctx.restore();
    $("study-scale").textContent = flat.length
      ? `${metric}: worst over the other parameters per cell, ${fmt(lo)} (light) to ${fmt(hi)} (dark)`
      : `${metric}: no values`;
    canvas.dataset.cells = String(flat.length);
  }

  /** Run the worst run's document as a fast trial, then open it in the trials panel. */
  async replay(run) {
    const w = (this.selected?.study?.summary?.worst ?? []).find((x) => x.run === run);
    if (!w) return;
    let trial;
    try {
      trial = await postJson("/api/trials", w.document);
    } catch (err) {
      this.setMessage(`Replay refused: ${err.message}`, "error");
      return;
    }
    this.setMessage(`Run ${run} is trial ${trial.id}: running…`, "ok");
    for (let k = 0; k < 600; k++) {
      const t = await getJson(`/api/trials/${encodeURIComponent(trial.id)}`);
      if (t.status === "done") {
        this.setMessage(`Run ${run} replayed as trial ${trial.id}.`, "ok");
        await this.app.trials.refresh();
        await this.app.trials.startReplay(String(trial.id));
        document.querySelector(".panel-trials")?.scrollIntoView({ block: "start" });
        return;
      }
      if (!ACTIVE.has(t.status)) {
        this.setMessage(`Trial ${trial.id} ended ${t.status}${t.error ? `: ${t.error}` : ""}.`, "error");
        return;
      }
      await new Promise((r) => setTimeout(r, 200));
    }
  }
}
