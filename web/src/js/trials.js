// The trials panel: list trials (GET /api/trials), record the live session
// (POST /api/trials {"kind": "recording"}, Stop: POST /api/trials/{id}/stop), add markers,
// abort a running trial, replay a trial in the charts with a time cursor, download its
// samples as CSV, delete it (server/routes/trials.py).
//
// The panel appears only when the server's OpenAPI document has the trial routes.

import { deleteJson, getJson, postJson } from "./api.js";

const POLL_MS = 2000;
const ACTIVE = new Set(["queued", "running"]);

const $ = (id) => document.getElementById(id);


export class TrialsPanel {
  constructor(app) {
    this.app = app;
    this.panel = document.querySelector(".panel-trials");
    this.body = $("trials-body");
    this.msg = $("trials-msg");
    this.recordBtn = $("record");
    this.markerBtn = $("marker");
    this.recordingId = null;
    this.replay = null; // {id, columns}
    this.timer = null;
    this.enabled = false;
  }

  /** @param {object} paths the server's OpenAPI paths */
  async start(paths) {
    if (!paths["/api/trials"]) return;
    this.enabled = true;
    this.panel.hidden = false;
    this.recordBtn.addEventListener("click", () => (this.recordingId ? this.stop() : this.record()));
    this.markerBtn.addEventListener("click", () => this.mark());
    $("trials-refresh").addEventListener("click", () => this.refresh());
    $("replay-exit").addEventListener("click", () => this.exitReplay());
    $("replay-cursor").addEventListener("input", (ev) => this.moveCursor(Number(ev.target.value)));
    this.body.addEventListener("click", (ev) => this.onTableClick(ev));
    await this.refresh();
    this.timer = setInterval(() => this.refresh(), POLL_MS);
  }

  setMessage(text, kind) {
    this.msg.textContent = text;
    this.msg.className = `form-msg ${kind ?? ""}`;
  }

  async refresh() {
    let trials;
    try {
      trials = (await getJson("/api/trials")).trials ?? [];
    } catch (err) {
      this.setMessage(`Trial list unavailable: ${err.message}`, "error");
      return;
    }
    if (this.recordingId !== null) {
      const mine = trials.find((t) => String(t.id) === String(this.recordingId));
      if (mine && !ACTIVE.has(mine.status)) this.setRecording(null);
    }
    this.render(trials);
  }

  render(trials) {
    const rows = trials.map((t) => {
      const tr = document.createElement("tr");
      tr.dataset.id = String(t.id);
      const cells = [
        t.id,
        t.name ?? "",
        Number.isFinite(t.progress) && ACTIVE.has(t.status)
          ? `${t.status} ${Math.round(t.progress * 100)} %`
          : t.status,
        t.kind === "recording" ? "recording" : (t.pace ?? ""),
        t.n_samples ?? "",
        t.created_at ? new Date(t.created_at).toLocaleString() : "",
      ];
      for (const c of cells) tr.insertCell().textContent = String(c ?? "");
      const actions = tr.insertCell();
      if (ACTIVE.has(t.status) && String(t.id) !== String(this.recordingId)) {
        const abort = document.createElement("button");
        abort.className = "btn btn-small";
        abort.type = "button";
        abort.dataset.action = "abort";
        abort.textContent = "Abort";
        actions.append(abort);
      }
      const replay = document.createElement("button");
      replay.className = "btn btn-small";
      replay.type = "button";
      replay.dataset.action = "replay";
      replay.textContent = "Replay";
      const csv = document.createElement("a");
      csv.className = "btn btn-small";
      csv.href = `/api/trials/${encodeURIComponent(t.id)}/samples?format=csv`;
      csv.download = `trial-${t.id}.csv`;
      csv.textContent = "CSV";
      const del = document.createElement("button");
      del.className = "btn btn-small";
      del.type = "button";
      del.dataset.action = "delete";
      del.textContent = "Delete";
      del.disabled = ACTIVE.has(t.status);
      actions.append(replay, csv, del);
      return tr;
    });
    this.body.replaceChildren(...rows);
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
    try {
      const answer = await postJson("/api/trials", body);
      this.setRecording(answer.id);
      this.setMessage(`Recording trial ${answer.id}.`, "ok");
      this.refresh();
    } catch (err) {
      this.setMessage(`Record refused: ${err.message}`, "error");
    }
  }

  async stop() {
    const id = this.recordingId;
    try {
      await postJson(`/api/trials/${encodeURIComponent(id)}/stop`);
      this.setMessage(`Recording ${id} stopped.`, "ok");
    } catch (err) {
      this.setMessage(`Stop failed: ${err.message}`, "error");
    }
    this.setRecording(null);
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
      await postJson(`/api/trials/${encodeURIComponent(this.recordingId)}/markers`, { label });
      this.setMessage(`Marker "${label}" added.`, "ok");
    } catch (err) {
      this.setMessage(`Marker refused: ${err.message}`, "error");
    }
  }

  async remove(id) {
    try {
      await deleteJson(`/api/trials/${encodeURIComponent(id)}`);
      if (this.replay && this.replay.id === id) this.exitReplay();
      this.refresh();
    } catch (err) {
      this.setMessage(`Delete refused: ${err.message}`, "error");
    }
  }

  async startReplay(id) {
    this.setMessage(`Loading trial ${id}…`);
    let columns;
    try {
      // {"id", "n", "columns": [...], "seq": [...], "<column>": [...]}, NaN as null.
      columns = await getJson(`/api/trials/${encodeURIComponent(id)}/samples?format=json`, {
        timeoutMs: 30000,
      });
    } catch (err) {
      this.setMessage(`Replay failed: ${err.message}`, "error");
      return;
    }
    if (!columns.t_s || columns.t_s.length === 0) {
      this.setMessage(`Trial ${id} has no samples yet.`, "error");
      return;
    }
    this.replay = { id, columns };
    const t = columns.t_s;
    const cursor = $("replay-cursor");
    cursor.min = String(t[0]);
    cursor.max = String(t[t.length - 1]);
    cursor.step = String(Math.max((t[t.length - 1] - t[0]) / 2000, 1e-3));
    cursor.value = String(t[0]);
    $("replay-title").textContent = `Trial ${id}: ${t.length} samples`;
    $("replay-bar").hidden = false;
    this.app.enterReplay(columns);
    this.moveCursor(t[0]);
    this.setMessage("");
  }

  moveCursor(tS) {
    if (!this.replay) return;
    const t = this.replay.columns.t_s;
    // Binary search: the last sample at or before the cursor.
    let lo = 0;
    let hi = t.length - 1;
    while (lo < hi) {
      const mid = (lo + hi + 1) >> 1;
      if (t[mid] <= tS) lo = mid;
      else hi = mid - 1;
    }
    $("replay-time").textContent = t[lo].toFixed(3);
    this.app.showReplaySample(this.replay.columns, lo);
  }

  exitReplay() {
    this.replay = null;
    $("replay-bar").hidden = true;
    this.app.exitReplay();
  }
}
