// The EMG source and calibration panel (server/routes/emg.py): choose the source by URL
// (PUT /api/emg/source), see its rate, dropouts, level and processing delay, and run the
// guided calibration: record "relax", record "squeeze", apply (maps rest -> E = 0,
// max -> E = 1).
//
// The panel appears only when the server's OpenAPI document has the EMG routes.

import { getJson, postJson, putJson } from "./api.js";

const POLL_MS = 1000;
const POLL_RECORDING_MS = 200;
/** The processing delay the EMG chain should stay under, ms (issue 5: < 30 ms of the
 * 100-125 ms total controller delay myoelectric users tolerate best). */
export const DELAY_BUDGET_MS = 30;

const $ = (id) => document.getElementById(id);

function fmt(v, digits = 3) {
  return typeof v === "number" && Number.isFinite(v) ? Number(v.toPrecision(digits)).toString() : "–";
}

function fixed(v, digits) {
  return typeof v === "number" && Number.isFinite(v) ? v.toFixed(digits) : "–";
}

const PHASE_PROMPT = {
  rest: "Relax your arm",
  max: "Squeeze as hard as is comfortable",
};

export class EmgPanel {
  /**
   * @param {(settable: boolean, level: number | undefined) => void} onSettable tells the page
   *   whether the slider drives E now, and the slider's level when it does
   */
  constructor(onSettable) {
    this.onSettable = onSettable;
    this.panel = document.querySelector(".panel-emg");
    this.msg = $("emg-msg");
    this.calMsg = $("cal-msg");
    this.timer = null;
    this.urlEdited = false;
    this.busy = false;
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
    $("cal-apply").addEventListener("click", () => this.calAction("apply"));
    $("cal-cancel").addEventListener("click", () => this.calAction("cancel"));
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
    const panel = this.panel;
    panel.dataset.source = active.url ?? "";
    panel.dataset.kind = active.kind ?? "";
    $("emg-active").textContent = active.url ?? active.kind ?? "–";
    if (!this.urlEdited && document.activeElement !== $("emg-url")) $("emg-url").value = active.url ?? "";
    const st = active.stats ?? {};
    // Device streams report a link, rate and dropouts; the slider and a script have none.
    $("emg-stream-stats").hidden = st.connected === undefined;
    $("emg-rate").textContent = fmt(st.rate_hz ?? st.device_rate_hz, 4);
    $("emg-dropouts").textContent = Number.isFinite(st.dropouts) ? String(st.dropouts) : "–";
    $("emg-level").textContent = fixed(st.level, 3);
    $("emg-connected").textContent =
      st.connected === undefined
        ? "–"
        : st.connected
          ? "connected"
          : `not connected${st.last_error ? ` (${st.last_error})` : ""}`;
    const p = active.processing;
    $("emg-processing").hidden = !p;
    if (p) {
      const band = Array.isArray(p.band_hz) ? `${fmt(p.band_hz[0], 4)}–${fmt(p.band_hz[1], 4)} Hz` : "–";
      $("emg-band").textContent = `${band}, order ${p.band_order ?? "–"}`;
      $("emg-notch").textContent = p.notch_hz ? `${fmt(p.notch_hz)} Hz` : "off";
      $("emg-envelope").textContent =
        p.envelope === "rms" ? `RMS, ${fmt(p.rms_window_s * 1000)} ms window` : `low-pass ${fmt(p.envelope_cutoff_hz)} Hz`;
      // The delay the chain adds (a step in EMG amplitude to half the envelope's change,
      // measured on the chain as configured; controller/core/emg.py).
      const delay = $("emg-delay-ms");
      delay.textContent = fixed(p.delay_ms, 1);
      const within = Number.isFinite(p.delay_ms) && p.delay_ms < DELAY_BUDGET_MS;
      delay.className = `big-number ${within ? "emg-delay-ok" : "emg-delay-over"}`;
      $("emg-delay-detail").textContent =
        `(band-pass ${fixed(p.band_delay_ms, 1)} + envelope ${fixed(p.envelope_delay_ms, 1)}; ` +
        `${within ? "within" : "over"} the ${DELAY_BUDGET_MS} ms budget)`;
      $("emg-cal-values").textContent = `rest ${fmt(p.rest, 4)}, max ${fmt(p.max, 4)}`;
    }
    $("calibration").hidden = !active.calibratable;
    const settable = active.kind === "slider";
    this.onSettable(settable, settable && Number.isFinite(st.level) ? st.level : undefined);
  }

  /** Show the calibration flow; returns whether a recording runs (poll faster then). */
  showCalibration(cal) {
    const recording = cal.state === "recording";
    const results = cal.results ?? {};
    let stateText = "idle";
    if (recording) stateText = `${PHASE_PROMPT[cal.phase] ?? cal.phase}… (recording ${cal.phase})`;
    else if (cal.state === "failed") stateText = "recording failed";
    else if (results.rest && results.max) {
      const a = cal.applied;
      const inUse = a && a.rest === results.rest.level && a.max === results.max.level;
      if (inUse) stateText = "calibrated";
      else if (!(results.max.level > results.rest.level)) {
        // The server refuses this (max must exceed rest); say why before Apply is pressed.
        stateText = "max is not above rest: squeeze harder and record max again";
      } else stateText = "both recorded: apply";
    }
    else if (results.rest) stateText = "rest recorded: now record max";
    else if (results.max) stateText = "max recorded: now record rest";
    $("cal-state").textContent = stateText;
    const bar = $("cal-progress");
    bar.hidden = !recording;
    const progress = recording && Number.isFinite(cal.progress) ? cal.progress : 0;
    bar.value = progress;
    $("cal-progress-text").textContent = recording ? `${Math.round(progress * 100)} %` : "";
    for (const phase of ["rest", "max"]) {
      const r = results[phase];
      $(`cal-${phase}-result`).textContent = r
        ? `${fmt(r.level, 4)} ± ${fmt(r.std, 2)} (${r.n_samples} samples)`
        : "not recorded";
    }
    const a = cal.applied;
    $("cal-applied").textContent = a ? `rest ${fmt(a.rest, 4)}, max ${fmt(a.max, 4)}` : "not applied";
    $("cal-rest").disabled = recording;
    $("cal-max").disabled = recording;
    $("cal-cancel").disabled = !recording;
    $("cal-apply").disabled = recording || !cal.ready;
    if (cal.error) this.setMessage(this.calMsg, `Recording failed: ${cal.error}`, "error");
    return recording;
  }

  async setSource() {
    const url = $("emg-url").value.trim();
    if (!url) {
      this.setMessage(this.msg, "Enter a source URL, e.g. slider or lsl:MyEMG", "error");
      return;
    }
    if (this.busy) return;
    this.busy = true;
    const submit = $("emg-source-form").querySelector("button[type=submit]");
    submit.disabled = true;
    this.setMessage(this.msg, `Opening ${url}…`);
    try {
      await putJson("/api/emg/source", { url }, { timeoutMs: 15000 });
      this.urlEdited = false;
      this.setMessage(this.msg, `EMG source is now ${url}.`, "ok");
      this.setMessage(this.calMsg, "");
    } catch (err) {
      this.setMessage(this.msg, `Refused: ${err.message}`, "error");
    } finally {
      this.busy = false;
      submit.disabled = false;
    }
    this.refresh();
  }

  async record(phase) {
    const duration = Number($("cal-duration").value);
    try {
      await postJson("/api/emg/calibration/start", { phase, duration_s: duration });
      this.setMessage(this.calMsg, "");
    } catch (err) {
      this.setMessage(this.calMsg, `Recording refused: ${err.message}`, "error");
    }
    this.refresh();
  }

  async calAction(action) {
    try {
      const cal = await postJson(`/api/emg/calibration/${action}`);
      if (action === "apply") {
        const a = cal?.applied;
        this.setMessage(
          this.calMsg,
          a ? `Calibration applied: rest ${fmt(a.rest, 4)} → E = 0, max ${fmt(a.max, 4)} → E = 1.` : "Calibration applied.",
          "ok",
        );
      } else {
        this.setMessage(this.calMsg, "Recording cancelled.", "ok");
      }
    } catch (err) {
      const what = action === "apply" ? "Calibration refused" : "Cancel refused";
      this.setMessage(this.calMsg, `${what}: ${err.message}`, "error");
    }
    this.refresh();
  }
}
