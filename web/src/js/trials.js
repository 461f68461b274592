// The trials panel (server/routes/trials.py, docs/trials.md): list the trials (newest first,
// refreshed every 2 s), record the live session (POST /api/trials {"kind": "recording"};
// Stop: POST /api/trials/{id}/stop), add markers, abort a running trial, replay a trial in
// the charts with a time cursor, download its samples as CSV, delete it.
//
// The panel appears only when the server's OpenAPI document has the trial routes.
//
// Replay: the charts and readouts show the recorded samples, and the viser 3D view (drawn by
// the server) shows the stored sample at the cursor: PUT /api/scene/replay {"trial_id", "t_s"}
// as the cursor moves (at most every SCENE_THROTTLE_MS, the latest position wins), DELETE
// /api/scene/replay when the replay is closed or the page is left (server/routes/scene.py).

import { authHeaders, deleteJson, getJson, postJson, putJson } from "./api.js";

const POLL_MS = 2000;
const ACTIVE = new Set(["queued", "running"]);
/** Most points a replayed trial puts in each chart (uPlot stays smooth); the cursor's readout
 * always reads the full-rate samples. */
export const REPLAY_MAX_POINTS = 4000;
/** Shortest interval between two cursor updates sent to the 3D view, ms. */
export const SCENE_THROTTLE_MS = 100;
const SCENE_REPLAY_URL = "/api/scene/replay";

const $ = (id) => document.getElementById(id);

function fixed(v, digits) {
  return typeof v === "number" && Number.isFinite(v) ? v.toFixed(digits) : "–";
}

function samplesUrl(id, format) {
  return `/api/trials/${encodeURIComponent(id)}/samples?format=${format}`;
}

/** Every `stride`-th sample of each column (the charts' copy of a long trial). */
function decimate(columns, names, stride) {
  if (stride <= 1) return columns;
  const out = { ...columns };
  for (const c of names) {
    const a = columns[c];
    if (!Array.isArray(a)) continue;
    const d = new Array(Math.ceil(a.length / stride));
    for (let i = 0, j = 0; i < a.length; i += stride, j++) d[j] = a[i];
    out[c] = d;
  }
  return out;
}

/** Index of the last sample at or before `tS` (the first one if `tS` precedes them all). */
export function sampleIndexAt(t, tS) {
  let lo = 0;
  let hi = t.length - 1;
  while (lo < hi) {
    const mid = (lo + hi + 1) >> 1;
    if (t[mid] <= tS) lo = mid;
    else hi = mid - 1;
  }
  return lo;
}

export class TrialsPanel {
  constructor(app) {
    this.app = app;
    this.panel = document.querySelector(".panel-trials");
    this.body = $("trials-body");
    this.msg = $("trials-msg");
    this.recordBtn = $("record");
    this.markerBtn = $("marker");
    this.recordingId = null;
    this.replay = null; // {id, columns, stride, markers}
    this.timer = null;
    this.enabled = false;
    this.refreshing = false;
    // The 3D view's replay (only when the server has /api/scene/replay).
    this.sceneReplay = false;
    this.scenePending = null; // {trial_id, t_s} not sent yet
    this.sceneTimer = null;
    this.sceneBusy = false;
    this.sceneWarned = false;
  }

  /** @param {object} paths the server's OpenAPI paths */
  async start(paths) {
    if (!paths["/api/trials"]) return;
    this.enabled = true;
    this.panel.hidden = false;
    this.recordBtn.addEventListener("click", () => (this.recordingId ? this.stop() : this.record()));
    this.markerBtn.addEventListener("click", () => this.mark());
    $("marker-label").addEventListener("keydown", (ev) => {
      if (ev.key === "Enter" && this.recordingId) this.mark();
    });
    $("trials-refresh").addEventListener("click", () => this.refresh());
    this.sceneReplay = Boolean(paths[SCENE_REPLAY_URL]);
    // Leaving the page mid-replay hands the 3D view back to the live hand.
    window.addEventListener("pagehide", () => {
      if (this.replay) this.sceneLive({ keepalive: true });
    });
    $("replay-exit").addEventListener("click", () => this.exitReplay());
    $("replay-cursor").addEventListener("input", (ev) => this.moveCursor(Number(ev.target.value)));
    $("replay-markers").addEventListener("click", (ev) => {
      const btn = ev.target.closest("button[data-t]");
      if (btn) this.seek(Number(btn.dataset.t));
    });
    this.body.addEventListener("click", (ev) => this.onTableClick(ev));
    await this.refresh();
    this.timer = setInterval(() => this.refresh(), POLL_MS);
  }

  setMessage(text, kind) {
    this.msg.textContent = text;
    this.msg.className = `form-msg ${kind ?? ""}`;
  }

  async refresh() {
    if (this.refreshing) return; // a slow server: skip a beat rather than pile up requests
    this.refreshing = true;
    let trials;
    try {
      trials = (await getJson("/api/trials")).trials ?? [];
    } catch (err) {
      this.setMessage(`Trial list unavailable: ${err.message}`, "error");
      return;
    } finally {
      this.refreshing = false;
    }
    if (this.recordingId !== null) {
      const mine = trials.find((t) => String(t.id) === String(this.recordingId));
      if (!mine || !ACTIVE.has(mine.status)) {
        const why = mine ? `ended (${mine.status}${mine.error ? `: ${mine.error}` : ""})` : "is gone";
        this.setMessage(`Recording ${this.recordingId} ${why}.`, mine && mine.status === "done" ? "ok" : "error");
        this.setRecording(null);
      }
    } else {
      // A recording started before this page was opened (or in another tab) is the live
      // session's: offer its Stop and markers here too.
      const live = trials.find((t) => t.kind === "recording" && ACTIVE.has(t.status));
      if (live) this.setRecording(live.id);
    }
    this.render(trials);
  }

  render(trials) {
    const rows = trials.map((t) => {
      const tr = document.createElement("tr");
      const id = String(t.id);
      tr.dataset.id = id;
      tr.dataset.status = t.status;
      tr.dataset.samples = String(t.n_samples ?? "");
      if (this.replay && this.replay.id === id) tr.setAttribute("aria-current", "true");
      const cells = [
        id,
        t.name ?? "",
        // progress is a percentage (docs/trials.md)
        Number.isFinite(t.progress) && ACTIVE.has(t.status) && t.kind !== "recording"
          ? `${t.status} ${Math.round(t.progress)} %`
          : t.status,
        t.kind === "recording" ? "recording" : (t.pace ?? ""),
        t.n_samples ?? "",
        t.created_at ? new Date(t.created_at).toLocaleString() : "",
      ];
      const classes = ["id", "name", "status", "pace", "samples", "created"];
      cells.forEach((c, i) => {
        const td = tr.insertCell();
        td.className = `col-${classes[i]}`;
        td.textContent = String(c ?? "");
      });
      if (t.error) tr.cells[2].title = t.error;
      if (t.source_id) {
        // A replay (web/src/js/replay.js): linked to the trial whose EMG it re-ran.
        tr.dataset.source = String(t.source_id);
        tr.cells[1].title = `replay of trial ${t.source_id}`;
      }
      const actions = tr.insertCell();
      actions.className = "col-actions";
      const label = t.name ? `${t.name} (${id})` : id;
      if (ACTIVE.has(t.status) && id !== String(this.recordingId)) {
        actions.append(this.button("abort", "Abort", `Abort trial ${label}`));
      }
      const replay = this.button("replay", "Replay", `Replay trial ${label} in the charts`);
      replay.disabled = !t.n_samples;
      const csv = document.createElement("a");
      csv.className = "btn btn-small";
      csv.href = samplesUrl(id, "csv");
      csv.download = `trial-${id}.csv`;
      csv.textContent = "CSV";
      csv.setAttribute("aria-label", `Download the samples of trial ${label} as CSV`);
      const del = this.button("delete", "Delete", `Delete trial ${label}`);
      del.disabled = ACTIVE.has(t.status);
      actions.append(replay, csv, del);
      return tr;
    });
    this.body.replaceChildren(...rows);
    $("trials-empty").hidden = rows.length > 0;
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
    if (btn.dataset.action === "replay") this.startReplay(id);
    if (btn.dataset.action === "delete") this.remove(id);
    if (btn.dataset.action === "abort") this.abort(id);
  }

  setRecording(id) {
    this.recordingId = id;
    this.recordBtn.setAttribute("aria-pressed", String(id !== null));
    this.recordBtn.textContent = id !== null ? "Stop" : "Record";
    this.markerBtn.disabled = id === null;
  }

  async record() {
    const name = $("record-name").value.trim() || "live session";
    const raw = $("record-duration").value.trim();
    const body = { kind: "recording", name };
    if (raw !== "") {
      const duration = Number(raw);
      if (!Number.isFinite(duration) || duration <= 0) {
        this.setMessage("stop after: a number of seconds > 0, or empty for no limit", "error");
        return;
      }
      body.max_duration_s = duration;
    }
    this.recordBtn.disabled = true;
    try {
      const answer = await postJson("/api/trials", body);
      this.setRecording(String(answer.id));
      this.setMessage(`Recording trial ${answer.id}: press Stop to end it.`, "ok");
      this.refresh();
    } catch (err) {
      this.setMessage(`Record refused: ${err.message}`, "error");
    } finally {
      this.recordBtn.disabled = false;
    }
  }

  async stop() {
    const id = this.recordingId;
    this.recordBtn.disabled = true;
    try {
      const answer = await postJson(`/api/trials/${encodeURIComponent(id)}/stop`);
      this.setMessage(`Recording ${id} stopped: ${answer?.n_samples ?? "?"} samples.`, "ok");
      this.setRecording(null);
    } catch (err) {
      this.setMessage(`Stop failed: ${err.message}`, "error");
      // A recording that has already ended (409) is no longer ours to stop.
      if (err.status === 404 || err.status === 409) this.setRecording(null);
    } finally {
      this.recordBtn.disabled = false;
    }
    this.refresh();
  }

  async abort(id) {
    try {
      await postJson(`/api/trials/${encodeURIComponent(id)}/abort`);
      this.setMessage(`Trial ${id} aborted.`, "ok");
    } catch (err) {
      this.setMessage(`Abort refused: ${err.message}`, "error");
    }
    this.refresh();
  }

  async mark() {
    const label = $("marker-label").value.trim() || "marker";
    try {
      const m = await postJson(`/api/trials/${encodeURIComponent(this.recordingId)}/markers`, { label });
      this.setMessage(`Marker "${label}" at t = ${fixed(m?.t_s, 3)} s.`, "ok");
    } catch (err) {
      this.setMessage(`Marker refused: ${err.message}`, "error");
    }
  }

  async remove(id) {
    try {
      await deleteJson(`/api/trials/${encodeURIComponent(id)}`);
      if (this.replay && this.replay.id === id) this.exitReplay();
      this.setMessage(`Trial ${id} deleted.`, "ok");
      this.refresh();
    } catch (err) {
      this.setMessage(`Delete refused: ${err.message}`, "error");
    }
  }

  async startReplay(id) {
    this.setMessage(`Loading trial ${id}…`);
    let columns;
    let detail;
    try {
      // {"id", "n", "columns": [...], "seq": [...], "<column>": [...]}, NaN as null.
      [columns, detail] = await Promise.all([
        getJson(samplesUrl(id, "json"), { timeoutMs: 30000 }),
        getJson(`/api/trials/${encodeURIComponent(id)}`),
      ]);
    } catch (err) {
      this.setMessage(`Replay failed: ${err.message}`, "error");
      return;
    }
    const t = columns.t_s;
    if (!Array.isArray(t) || t.length === 0) {
      this.setMessage(`Trial ${id} has no samples yet.`, "error");
      return;
    }
    const stride = Math.max(1, Math.ceil(t.length / REPLAY_MAX_POINTS));
    const names = Array.isArray(columns.columns) ? columns.columns : Object.keys(columns);
    const dt = t.length > 1 ? t[1] - t[0] : 1e-3;
    this.replay = { id, columns, stride, dt, markers: detail.markers ?? [] };

    const cursor = $("replay-cursor");
    cursor.min = String(t[0]);
    cursor.max = String(t[t.length - 1]);
    // One arrow-key step is one sample of the trial.
    cursor.step = String(dt > 0 ? Number(dt.toPrecision(6)) : 1e-3);
    cursor.value = String(t[0]);
    const name = detail.name ? `${detail.name} (${id})` : id;
    $("replay-title").textContent = `Replay of trial ${name}: ${t.length} samples, ${fixed(t[t.length - 1] - t[0], 3)} s`;
    $("replay-stride").textContent = stride === 1 ? "every" : `every ${stride}th`;
    const bar = $("replay-bar");
    bar.dataset.trial = id;
    bar.dataset.samples = String(t.length);
    bar.dataset.stride = String(stride);
    const download = $("replay-download");
    download.href = samplesUrl(id, "csv");
    download.download = `trial-${id}.csv`;
    this.showMarkers(this.replay.markers);
    bar.hidden = false;
    this.app.enterReplay(columns, decimate(columns, names, stride));
    this.moveCursor(t[0]);
    for (const tr of this.body.rows) tr.toggleAttribute("aria-current", tr.dataset.id === id);
    this.setMessage(`Replaying trial ${id}.`, "ok");
    // The "what if" replay (web/src/js/replay.js) offers to re-run this trial's EMG.
    document.dispatchEvent(new CustomEvent("myohand:replay-open", { detail: { id, detail, columns, stride } }));
  }

  showMarkers(markers) {
    const items = markers.map((m) => {
      const li = document.createElement("li");
      const b = document.createElement("button");
      b.type = "button";
      b.className = "btn btn-small";
      b.dataset.t = String(m.t_s);
      b.textContent = `${m.label} @ ${fixed(m.t_s, 3)} s`;
      b.setAttribute("aria-label", `Move the cursor to marker ${m.label} at ${fixed(m.t_s, 3)} s`);
      li.append(b);
      return li;
    });
    $("replay-markers").replaceChildren(...items);
    $("replay-markers-wrap").hidden = items.length === 0;
  }

  seek(tS) {
    const cursor = $("replay-cursor");
    cursor.value = String(tS);
    this.moveCursor(tS);
  }

  moveCursor(tS) {
    if (!this.replay) return;
    const cols = this.replay.columns;
    // The sample nearest the cursor: a range input's value is min + k·step in floating point,
    // a hair off the sample's own time stamp either way.
    const i = sampleIndexAt(cols.t_s, tS + this.replay.dt / 2);
    const at = (c) => (Array.isArray(cols[c]) && cols[c][i] !== null ? cols[c][i] : NaN);
    $("replay-time").textContent = fixed(at("t_s"), 3);
    $("replay-cursor").setAttribute("aria-valuetext", `t = ${fixed(at("t_s"), 3)} s`);
    $("replay-emg").textContent = fixed(at("emg"), 3);
    $("replay-target").textContent = fixed(-at("alpha_nmm"), 1);
    $("replay-est").textContent = fixed(-at("xi_hat_nmm"), 1);
    $("replay-true").textContent = fixed(-at("xi_true_nmm"), 1);
    $("replay-theta").textContent = fixed(at("theta_rad"), 4);
    $("replay-torque").textContent = fixed(at("torque_nmm"), 1);
    $("replay-bar").dataset.index = String(i);
    this.app.showReplaySample(cols, i);
    this.sceneCursor(this.replay.id, at("t_s"));
  }

  /** Ask the 3D view for the sample at `tS` (s): throttled, the latest position wins. */
  sceneCursor(id, tS) {
    if (!this.sceneReplay || !Number.isFinite(tS)) return;
    this.scenePending = { trial_id: id, t_s: tS };
    if (!this.sceneBusy && this.sceneTimer === null) this.sceneFlush();
  }

  async sceneFlush() {
    const body = this.scenePending;
    if (body === null) return;
    this.scenePending = null;
    this.sceneBusy = true;
    try {
      await putJson(SCENE_REPLAY_URL, body);
    } catch (err) {
      // An observer (no lease) or a trial deleted meanwhile: the charts still replay; say it once.
      if (!this.sceneWarned) {
        this.sceneWarned = true;
        this.setMessage(`The 3D view stays live: ${err.message}`, "error");
      }
    } finally {
      this.sceneBusy = false;
    }
    // The replay was closed while the request was out: make sure the view is live again.
    if (!this.replay) {
      this.scenePending = null;
      this.sceneLive();
      return;
    }
    this.sceneTimer = setTimeout(() => {
      this.sceneTimer = null;
      if (this.scenePending !== null) this.sceneFlush();
    }, SCENE_THROTTLE_MS);
  }

  /** Hand the 3D view back to the live hand. */
  sceneLive({ keepalive = false } = {}) {
    if (!this.sceneReplay) return;
    this.scenePending = null;
    if (this.sceneTimer !== null) {
      clearTimeout(this.sceneTimer);
      this.sceneTimer = null;
    }
    if (this.sceneBusy && !keepalive) return; // sceneFlush sends it when its PUT is answered
    if (keepalive) {
      // The page is going away: a plain fetch that outlives it.
      fetch(SCENE_REPLAY_URL, { method: "DELETE", headers: authHeaders(), keepalive: true }).catch(
        () => {},
      );
      return;
    }
    deleteJson(SCENE_REPLAY_URL).catch(() => {});
  }

  exitReplay() {
    if (this.replay) document.dispatchEvent(new CustomEvent("myohand:replay-close"));
    this.replay = null;
    $("replay-bar").hidden = true;
    for (const tr of this.body.rows) tr.removeAttribute("aria-current");
    this.app.exitReplay();
    this.sceneLive();
    this.sceneWarned = false;
    this.setMessage("");
  }
}
