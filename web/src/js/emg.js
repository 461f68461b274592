// The EMG source and calibration panel (server/routes/emg.py): choose the source by URL
// (PUT /api/emg/source), see its rate, dropouts and processing delay, and run the guided
// calibration: record "relax", record "squeeze", apply (maps rest -> E = 0, max -> E = 1).
//
// The panel appears only when the server's OpenAPI document has the EMG routes.

import { getJson, postJson, putJson } from "./api.js";

const POLL_MS = 1000;
const POLL_RECORDING_MS = 200;

const $ = (id) => document.getElementById(id);

function fmt(v, digits = 3) {
  return typeof v === "number" && Number.isFinite(v) ? Number(v.toPrecision(digits)).toString() : "–";
}

export class EmgPanel {
  /** @param {(settable: boolean) => void} onSettable tells the page whether the slider drives E */
  constructor(onSettable) {
    this.onSettable = onSettable;
    this.panel = document.querySelector(".panel-emg");
    this.msg = $("emg-msg");
    this.calMsg = $("cal-msg");
    this.timer = null;
    this.urlEdited = false;
  }

  async start(paths) {
    if (!paths["/api/emg/sources"]) return;
    this.panel.hidden = false;
    $("emg-source-form").addEventListener("submit", (ev) => {
      ev.preventDefault();
      this.setSource();
    });
    $("emg-url").addEventListener("input", () => {
      this.urlEdited = true;
    });
    $("cal-rest").addEventListener("click", () => this.record("rest"));
    $("cal-max").addEventListener("click", () => this.record("max"));
    $("cal-apply").addEventListener("click", () => this.calAction("apply", "Calibration applied."));
    $("cal-cancel").addEventListener("click", () => this.calAction("cancel", "Recording cancelled."));
    await this.refresh();
  }

  setMessage(el, text, kind) {
    el.textContent = text;
    el.className = `form-msg ${kind ?? ""}`;
  }

  schedule(ms) {
    clearTimeout(this.timer);
    this.timer = setTimeout(() => this.refresh(), ms);
  }

  async refresh() {
    let recording = false;
    try {
      const [sources, cal] = await Promise.all([getJson("/api/emg/sources"), getJson("/api/emg/calibration")]);
      this.showSources(sources);
      recording = this.showCalibration(cal);
    } catch (err) {
      this.setMessage(this.msg, `EMG status unavailable: ${err.message}`, "error");
    }
    this.schedule(recording ? POLL_RECORDING_MS : POLL_MS);
  }

  showSources({ kinds, active }) {
    const list = $("emg-kinds");
    if (!list.children.length && Array.isArray(kinds)) {
      list.replaceChildren(
        ...kinds.map((k) => {
          const li = document.createElement("li");
          const code = document.createElement("code");
          code.textContent = k.url;
          li.append(`${k.kind}: `, code);
          return li;
        }),
      );
    }
    if (!active) return;
    $("emg-active").textContent = active.url ?? active.kind ?? "–";
    if (!this.urlEdited && document.activeElement !== $("emg-url")) $("emg-url").value = active.url ?? "";
    const st = active.stats ?? {};
    $("emg-rate").textContent = fmt(st.rate_hz ?? st.device_rate_hz, 4);
    $("emg-dropouts").textContent = Number.isFinite(st.dropouts) ? String(st.dropouts) : "–";
    $("emg-connected").textContent =
      st.connected === undefined ? "–" : st.connected ? "connected" : `not connected${st.last_error ? ` (${st.last_error})` : ""}`;
    const p = active.processing;
    $("emg-processing").hidden = !p;
    if (p) {
      const band = Array.isArray(p.band_hz) ? `${fmt(p.band_hz[0])}–${fmt(p.band_hz[1])} Hz` : "–";
      $("emg-band").textContent = `${band}, order ${p.band_order ?? "–"}`;
      $("emg-notch").textContent = p.notch_hz ? `${fmt(p.notch_hz)} Hz` : "off";
      $("emg-envelope").textContent =
        p.envelope === "rms" ? `RMS, ${fmt(p.rms_window_s * 1000)} ms window` : `low-pass ${fmt(p.envelope_cutoff_hz)} Hz`;
      $("emg-delay").textContent = `${fmt(p.delay_ms)} ms`;
      $("emg-cal-values").textContent = `rest ${fmt(p.rest, 4)}, max ${fmt(p.max, 4)}`;
    }
    const calibratable = Boolean(active.calibratable);
    $("calibration").hidden = !calibratable;
    this.onSettable(active.kind === "slider");
  }

  /** Returns whether a recording runs (poll faster). */
  showCalibration(cal) {
    const recording = cal.state === "recording";
    const phaseText = cal.phase === "rest" ? "Relax your arm" : "Squeeze as hard as is comfortable";
    $("cal-state").textContent = recording ? `${phaseText}… (${cal.phase})` : cal.state;
    const bar = $("cal-progress");
    bar.hidden = !recording;
    bar.value = recording && Number.isFinite(cal.progress) ? cal.progress : 0;
    for (const phase of ["rest", "max"]) {
      const r = cal.results ? cal.results[phase] : undefined;
      $(`cal-${phase}-result`).textContent = r ? `${fmt(r.level, 4)} ± ${fmt(r.std, 2)} (${r.n_samples} samples)` : "not recorded";
    }
    $("cal-rest").disabled = recording;
    $("cal-max").disabled = recording;
    $("cal-cancel").disabled = !recording;
    $("cal-apply").disabled = recording || !cal.ready;
    if (cal.error) this.setMessage(this.calMsg, cal.error, "error");
    return recording;
  }

  async setSource() {
    const url = $("emg-url").value.trim();
    if (!url) {
      this.setMessage(this.msg, "Enter a source URL, e.g. slider or lsl:MyEMG", "error");
      return;
    }
    this.setMessage(this.msg, `Opening ${url}…`);
    try {
      await putJson("/api/emg/source", { url }, { timeoutMs: 15000 });
      this.urlEdited = false;
      this.setMessage(this.msg, `EMG source is now ${url}.`, "ok");
    } catch (err) {
      this.setMessage(this.msg, `Refused: ${err.message}`, "error");
    }
    this.refresh();
  }

  async record(phase) {
    const duration = Number($("cal-duration").value);
    try {
      await postJson("/api/emg/calibration/start", { phase, duration_s: duration });
      this.setMessage(this.calMsg, "");
    } catch (err) {
      this.setMessage(this.calMsg, `Refused: ${err.message}`, "error");
    }
    this.refresh();
  }

  async calAction(action, done) {
    try {
      await postJson(`/api/emg/calibration/${action}`);
      this.setMessage(this.calMsg, done, "ok");
    } catch (err) {
      this.setMessage(this.calMsg, `Refused: ${err.message}`, "error");
    }
    this.refresh();
  }
}
