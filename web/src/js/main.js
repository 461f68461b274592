// The operator console: wires the telemetry socket, the charts, the gauge, the operator's
// controls and the panels to the server's API (docs/design.md §7).

import { ApiError, OperatorLease, getJson, getToken, postJson, putJson, setToken } from "./api.js";
import { CHART_COLUMNS, TelemetryCharts } from "./charts.js";
import { ControllerPanel } from "./design.js";
import { FeedbackGauge, FeedbackTone, StepQuantiser } from "./gauge.js";
import { ColumnRing } from "./ring.js";
import { SimHandPanel } from "./simhand.js";
import { TelemetryClient } from "./telemetry.js";
import { LatencyPanel } from "./latency.js";
import { EmgPanel } from "./emg.js";
import { TrialsPanel } from "./trials.js";
import { StudiesPanel } from "./studies.js";
import { WhatIfPanel } from "./replay.js";
import { ModelPanel } from "./model.js";

const WINDOW_S = 10;
// Charts keep every 5th sample (200 Hz at a 1 kHz loop): smooth traces, 2000 points per chart.
const CHART_DECIMATE = 5;
const HEALTH_PERIOD_MS = 2000;

const $ = (id) => document.getElementById(id);

// A websocket `error` frame that is the lease gate's refusal (server.security's reasons).
const LEASE_REFUSAL_RE = /operator lease|observers cannot change state/;

/** One telemetry sample as the page shows it (grip = −xi_hat, target = −alpha). */
function sampleAt(frame, i) {
  const xiTrue = frame.xi_true_nmm ? frame.xi_true_nmm[i] : null;
  return {
    t_s: frame.t_s[i],
    emg: frame.emg[i],
    alpha_nmm: frame.alpha_nmm[i],
    xi_hat_nmm: frame.xi_hat_nmm[i],
    xi_true_nmm: xiTrue ?? NaN,
    theta_rad: frame.theta_rad[i],
    torque_nmm: frame.torque_nmm[i],
    feedback_level: frame.feedback_level[i],
    feedback_step: null,
  };
}

function ringRow(s) {
  return (c) => {
    switch (c) {
      case "t_s":
        return s.t_s;
      case "target_grip_nmm":
        return -s.alpha_nmm;
      case "est_grip_nmm":
        return -s.xi_hat_nmm;
      case "true_grip_nmm":
        return -s.xi_true_nmm;
      default:
        return s[c];
    }
  };
}

function fixed(v, digits) {
  return Number.isFinite(v) ? v.toFixed(digits) : "–";
}

class Console {
  constructor() {
    this.ring = new ColumnRing(CHART_COLUMNS, Math.ceil((WINDOW_S * 1000) / CHART_DECIMATE) + 1);
    this.charts = new TelemetryCharts({ windowS: WINDOW_S });
    this.liveSource = () => Object.fromEntries(CHART_COLUMNS.map((c) => [c, this.ring.view(c)]));
    this.charts.setSource(this.liveSource, "live");
    this.gauge = new FeedbackGauge();
    this.tone = new FeedbackTone();
    this.controller = new ControllerPanel();
    this.sim = new SimHandPanel();
    this.trials = new TrialsPanel(this);
    this.studies = new StudiesPanel(this);
    this.whatIf = new WhatIfPanel(this);
    this.model = new ModelPanel();
    this.emgPanel = new EmgPanel((settable, level) => this.setSliderEnabled(settable, level));

    this.paused = false;
    this.replaying = false;
    this.latest = null; // newest live sample
    this.shown = null; // sample the readouts show (live, or the replay cursor's)
    this.nextSeq = null;
    this.received = 0;
    this.dropped = 0;
    this.rateWindow = { t: performance.now(), n: 0 };
    this.hasTrue = null;
    this.uiPending = false;
    this.estopLatched = false;
    this.viserPort = undefined; // undefined: not known yet; null: the server has no 3D view
    this.simShown = false;
    this.released = false;

    this.operator = new OperatorLease();
    this.operator.addEventListener("change", (ev) => this.showOperator(ev.detail));
    this.operator.addEventListener("handover-request", (ev) => this.showHandoverRequest(ev.detail));
    this.operator.addEventListener("handover-closed", (ev) => this.closeHandoverRequest(ev.detail));
    this.handover = null; // the hand-over request on screen: { id, timer }

    this.socket = new TelemetryClient({
      onFrame: (type, frame) => this.onFrame(type, frame),
      onState: (state, retryS) => this.onSocketState(state, retryS),
    });
    this.latency = new LatencyPanel(this.socket);
    this.bindControls();
  }

  async start() {
    this.socket.start();
    this.showOperator(this.operator.state);
    await this.pollHealth();
    setInterval(() => this.pollHealth(), HEALTH_PERIOD_MS);
    setInterval(() => this.updateRate(), 1000);
    await this.loadInitialState();
    try {
      await this.takeControlIfFree();
    } catch (err) {
      this.operator.update({ message: `Take control: ${err.message}` });
    }
    this.controller.load();
    // Optional parts of the API (trials, EMG sources) are offered when the server has them.
    let paths = {};
    try {
      paths = (await getJson("/openapi.json")).paths ?? {};
    } catch {
      paths = {};
    }
    this.trials.start(paths);
    this.studies.start(paths);
    this.whatIf.start(paths);
    this.emgPanel.start(paths);
    this.model.start();
  }

  // ---- telemetry -------------------------------------------------------------------------

  onFrame(type, frame) {
    switch (type) {
      case "samples":
        this.onSamples(frame);
        break;
      case "status":
        this.onStatus(frame);
        break;
      case "event":
        if (frame.cause === "lease") this.operator.onEvent(frame);
        this.addEvent(frame);
        break;
      case "study":
        this.studies.onFrame(frame);
        break;
      case "error": {
        const text = String(frame.detail ?? frame.message ?? JSON.stringify(frame));
        this.showCommandError(`Server: ${text}`);
        if (LEASE_REFUSAL_RE.test(text)) this.onLeaseRefused(text);
        break;
      }
      default:
        break;
    }
  }

  onSamples(frame) {
    const n = frame.n ?? (frame.t_s ? frame.t_s.length : 0);
    if (!n) return;
    const seq0 = Number(frame.seq0);
    // A sequence number going backwards means the server restarted: start a fresh window.
    if (this.nextSeq !== null && seq0 < this.nextSeq) this.ring.clear();
    this.nextSeq = seq0 + n;
    this.received += n;
    this.rateWindow.n += n;
    this.dropped += Number(frame.dropped) || 0;

    const hasTrue = Array.isArray(frame.xi_true_nmm) && frame.xi_true_nmm.some((v) => v !== null);
    if (hasTrue !== this.hasTrue) {
      this.hasTrue = hasTrue;
      this.charts.setTrueGripAvailable(hasTrue);
      $("true-grip-row").hidden = !hasTrue;
    }
    if (!this.paused) {
      for (let i = 0; i < n; i++) {
        if ((seq0 + i) % CHART_DECIMATE !== 0) continue;
        const sample = sampleAt(frame, i);
        this.model.annotate(sample);
        this.ring.push(ringRow(sample));
      }
    }
    let step = null;
    for (const level of frame.feedback_level) step = this.gauge.track(level);
    this.latest = sampleAt(frame, n - 1);
    this.latest.feedback_step = step;
    if (!this.paused && !this.replaying) this.charts.invalidate();
    if (!this.replaying) this.showSample(this.latest);
  }

  updateRate() {
    const now = performance.now();
    const hz = (this.rateWindow.n * 1000) / (now - this.rateWindow.t);
    this.rateWindow = { t: now, n: 0 };
    $("sample-rate").textContent = this.socket.isOpen ? hz.toFixed(0) : "–";
  }

  /** Readouts, gauge and tone for a sample, written at most once per animation frame. */
  showSample(sample) {
    this.shown = sample;
    if (this.uiPending) return;
    this.uiPending = true;
    requestAnimationFrame(() => {
      this.uiPending = false;
      const s = this.shown;
      $("sample-count").textContent = String(this.received);
      $("sample-dropped").textContent = String(this.dropped);
      if (!s) return;
      $("target-grip").textContent = fixed(-s.alpha_nmm, 1);
      $("est-grip").textContent = fixed(-s.xi_hat_nmm, 1);
      $("true-grip").textContent = fixed(-s.xi_true_nmm, 1);
      $("angle").textContent = fixed(s.theta_rad, 4);
      $("torque").textContent = fixed(s.torque_nmm, 1);
      if (this.sliderEnabled === false && Number.isFinite(s.emg)) this.setSliderDisplay(Math.min(s.emg, 2));
      this.gauge.update(s.feedback_level, s.feedback_step);
      this.tone.setLevel(s.feedback_level);
    });
  }

  onSocketState(state, retryS) {
    const el = $("conn-state");
    if (state === "open") {
      el.textContent = "connected";
      el.className = "badge badge-ok";
    } else if (state === "connecting") {
      el.textContent = "connecting";
      el.className = "badge badge-warn";
    } else {
      el.textContent = `disconnected, retry in ${retryS.toFixed(1)} s`;
      el.className = "badge badge-bad";
    }
    document.body.dataset.connection = state;
  }

  // ---- health, safety, events -------------------------------------------------------------

  async pollHealth() {
    try {
      const [health, state] = await Promise.all([
        getJson("/api/health", { timeoutMs: 1500 }),
        getJson("/api/state", { timeoutMs: 1500 }),
      ]);
      this.onStatus(health);
      this.configureFrom(state);
      await this.operator.refresh();
    } catch {
      // The socket's state already tells the operator the server is unreachable.
    }
  }

  /** A status frame or the health document: loop stats, safety, hand, feedback, viser. */
  onStatus(s) {
    const loop = s.loop;
    if (loop) {
      $("loop-rate").textContent = fixed(loop.rate_hz ?? loop.target_rate_hz, 0);
      $("loop-p99").textContent = fixed(loop.lateness_p99_ms, 3);
      $("loop-overruns").textContent = Number.isFinite(loop.overruns) ? String(loop.overruns) : "–";
    }
    if (s.safety) this.showSafety(s.safety);
    if (s.trust) this.model.showTrust(s.trust);
    this.configureFrom(s);
  }

  /** Pick up what the page needs from a health, state or status document. */
  configureFrom(doc) {
    if (doc.feedback && typeof doc.feedback === "object") this.gauge.configure(doc.feedback);
    const ctl = doc.controller;
    if (ctl && typeof ctl === "object") {
      if (ctl.feedback && typeof ctl.feedback === "object") this.gauge.configure(ctl.feedback);
      const sp = ctl.setpoint;
      if (sp && Number.isFinite(sp.gain_nmm) && Number.isFinite(sp.offset_nmm)) {
        $("setpoint-law").textContent =
          `: alpha = ${sp.gain_nmm}·E ${sp.offset_nmm < 0 ? "−" : "+"} ${Math.abs(sp.offset_nmm)} N·mm`;
      }
      if (typeof ctl.released === "boolean") this.showReleased(ctl.released);
    }
    if (typeof doc.released === "boolean") this.showReleased(doc.released);
    if (typeof doc.emg_settable === "boolean") this.setSliderEnabled(doc.emg_settable);
    if (doc.emg && typeof doc.emg.settable === "boolean") {
      this.setSliderEnabled(doc.emg.settable, doc.emg.kind === "slider" ? doc.emg.level : undefined);
    }
    const hand = doc.hand;
    if (hand && typeof hand.kind === "string") {
      $("hand-kind").textContent = hand.kind;
      if (!this.simShown) {
        // Fill the simulated-hand forms once; later the operator's edits are theirs.
        this.simShown = true;
        this.sim.show({ plant: hand.plant, object: hand.plant?.contact, simulated: hand.kind === "sim" });
      }
    }
    // /api/health lists the viser scene service as "scene" with its port; a server started
    // with --viser-port 0 has no such entry, and the page then has no 3D view.
    if ("loop" in doc && "status" in doc) {
      const scene = doc.scene;
      const port = scene && typeof scene === "object" ? Number(scene.port) : NaN;
      this.setViserPort(Number.isInteger(port) && port > 0 ? port : null);
    }
  }

  /** The supervisor's state (controller.runtime.supervisor.SafetySupervisor.state). */
  showSafety(safety) {
    const latched = Boolean(safety.tripped);
    const el = $("safety-state");
    let text = "ok";
    let kind = "badge-ok";
    if (latched) {
      const what = safety.cause === "estop" ? "E-STOP latched" : `TRIPPED (${safety.cause ?? "unknown"})`;
      text = `${what} — Reset to clear`;
      kind = "badge-bad";
    } else if (safety.emg_stale) {
      text = "EMG stale";
      kind = "badge-warn";
    } else if (Array.isArray(safety.active_limits) && safety.active_limits.length) {
      text = `limit: ${safety.active_limits.join(", ")}`;
      kind = "badge-warn";
    }
    el.textContent = text;
    el.title = safety.message ?? "";
    el.className = `badge ${kind}`;
    this.estopLatched = latched;
    document.body.classList.toggle("estopped", latched);
    document.body.dataset.safety = latched ? "tripped" : "ok";
  }

  /** A supervisor event: {kind: trip|limit|clear|warning|info, cause, t_s, message}. */
  addEvent(ev) {
    const li = document.createElement("li");
    li.className = `ev-${ev.kind ?? "info"}`;
    const time = document.createElement("span");
    time.className = "ev-time";
    time.textContent = Number.isFinite(ev.t_s) ? `t = ${ev.t_s.toFixed(3)} s` : new Date().toLocaleTimeString();
    const kind = document.createElement("strong");
    kind.textContent = `${ev.kind ?? "event"}: `;
    li.append(time, kind, document.createTextNode(String(ev.message ?? ev.cause ?? "")));
    const list = $("events");
    list.prepend(li);
    while (list.children.length > 100) list.lastElementChild.remove();
    $("events-empty").hidden = true;
  }

  // ---- operator lease ----------------------------------------------------------------------

  /** The header's Operator control: who operates, and the button to take or give up control. */
  showOperator(state) {
    const el = $("operator-state");
    const btn = $("operator-take");
    const me = this.operator.clientId;
    const other = state.holder && state.holder !== me ? state.holder : null;
    let text = "observer";
    let kind = "badge-warn";
    if (state.role === "operator") {
      text = "operator (you)";
      kind = "badge-ok";
    } else if (other) {
      text = `held by ${other}`;
      kind = "badge-bad";
    } else if (state.holder === null) {
      text = "free";
    }
    el.textContent = text;
    el.className = `badge ${kind}`;
    el.title = `this page is ${me}`;
    btn.textContent = state.role === "operator" ? "Release control" : "Take control";
    btn.title =
      state.role === "operator"
        ? "Give the operator lease back (E-STOP keeps working)"
        : other
          ? `Ask ${other} to hand the operator lease over`
          : "Take the operator lease";
    const msg = $("operator-msg");
    msg.textContent = state.message || "";
    msg.hidden = !state.message;
    document.body.dataset.operator = state.role;
  }

  /** The gate refused a command for want of the lease: the page is (now) an observer. */
  onLeaseRefused(reason) {
    if (this.operator.isOperator) this.operator.drop(reason);
    else this.operator.update({ message: reason });
    // The handle goes back to the level the server has: an observer's drag changed nothing.
    if (this.latest && Number.isFinite(this.latest.emg)) this.setSliderDisplay(this.latest.emg);
  }

  /** A page never acts without the lease (server.security): it takes a free one at start. */
  async takeControlIfFree() {
    const doc = await this.operator.refresh();
    if (!doc || doc.held || this.operator.isOperator) return;
    try {
      await this.operator.take();
      this.socket.presentLease();
    } catch (err) {
      // Someone else was quicker, or the server needs the token first: stay an observer.
      if (!(err instanceof ApiError)) throw err;
    }
  }

  async takeControl() {
    const op = this.operator;
    if (op.isOperator) {
      await op.release().catch(() => {});
      return;
    }
    await op.refresh();
    const holder = op.state.holder && op.state.holder !== op.clientId ? op.state.holder : null;
    try {
      if (holder) {
        op.update({ message: `Asking ${holder} to hand control over (they have ${op.handoverTimeoutS} s to answer)…` });
        await op.askHandover();
      } else {
        try {
          await op.take();
        } catch (err) {
          // Someone took it between the read and the request: ask them instead.
          if (!(err instanceof ApiError && err.status === 409)) throw err;
          op.update({ message: `${err.message} — asking them to hand it over…` });
          await op.askHandover();
        }
      }
      this.socket.presentLease(); // the socket's commands now carry the lease too
      this.showCommandError("");
    } catch (err) {
      op.update({ message: `Take control: ${err.message}` });
    }
  }

  /** Someone asks this page, the operator, for the lease: Accept / Refuse, no answer = refused. */
  showHandoverRequest(ev) {
    this.closeHandoverRequest();
    const box = $("handover");
    const who = ev.peer ? `${ev.requester} (${ev.peer})` : ev.requester;
    $("handover-text").textContent = `${who} asks to take control of the hand.`;
    let left = Math.max(1, Math.round(Number(ev.timeout_s) || 5));
    const tick = () => {
      $("handover-left").textContent = `Refused automatically in ${left} s.`;
      if (left-- <= 0) this.closeHandoverRequest();
    };
    tick();
    this.handover = { id: ev.request_id, timer: setInterval(tick, 1000) };
    // Not focused: Space must stay the operator's e-stop (a focused button would take it).
    box.hidden = false;
  }

  closeHandoverRequest() {
    if (this.handover) clearInterval(this.handover.timer);
    this.handover = null;
    $("handover").hidden = true;
  }

  async answerHandover(accept) {
    const pending = this.handover;
    this.closeHandoverRequest();
    if (!pending) return;
    try {
      await this.operator.answerHandover(pending.id, accept);
    } catch (err) {
      this.operator.update({ message: `Hand-over: ${err.message}` });
    }
  }

  showCommandError(text) {
    const el = $("command-error");
    el.textContent = text;
    el.hidden = !text;
  }

  // ---- initial state, viser -----------------------------------------------------------------

  async loadInitialState() {
    try {
      const state = await getJson("/api/state");
      const s = state.sample;
      if (s && Number.isFinite(s.emg)) this.setSliderDisplay(s.emg);
      if (s && !this.latest) this.showSample({ ...s, xi_true_nmm: s.xi_true_nmm ?? NaN, feedback_step: null });
      if (state.safety) this.showSafety(state.safety);
      for (const ev of state.events ?? []) this.addEvent(ev);
      this.configureFrom(state);
    } catch (err) {
      this.showCommandError(`Could not read the state: ${err.message}`);
    }
  }

  setViserPort(port) {
    if (port === this.viserPort) return;
    this.viserPort = port;
    const panel = document.querySelector(".panel-viser");
    panel.hidden = port === null;
    const frame = $("viser-frame");
    if (port === null) {
      frame.removeAttribute("src");
      return;
    }
    const url = `${location.protocol}//${location.hostname}:${port}/`;
    $("viser-link").href = url; // works once the frame holds the view's session cookie
    if (!getToken()) {
      frame.src = url;
      return;
    }
    // With a token the view's gate wants a session: the frame's URL carries a single-use,
    // 30 s ticket (never the token), which the gate trades for an HttpOnly cookie.
    getJson("/api/scene/ticket")
      .then(({ ticket }) => {
        if (this.viserPort !== port) return; // the port changed meanwhile
        frame.src = `${url}?ticket=${encodeURIComponent(ticket)}`;
      })
      .catch((err) => this.showCommandError(`3D view: ${err.message}`));
  }

  /**
   * The slider drives E only with the slider source; otherwise it shows E read-only.
   * @param {boolean} enabled
   * @param {number} [level] the slider source's own level: shown when the slider takes over
   *   again, so the handle starts where the server's slider is, not at the device's last E
   */
  setSliderEnabled(enabled, level) {
    if (this.sliderEnabled === enabled) return;
    this.sliderEnabled = enabled;
    $("emg-slider").disabled = !enabled;
    $("emg-source-note").hidden = enabled;
    if (enabled && Number.isFinite(level)) this.setSliderDisplay(level);
  }

  showReleased(released) {
    this.released = released;
    const btn = $("release");
    btn.textContent = released ? "Grasp (follow EMG)" : "Release (open hand)";
    btn.setAttribute("aria-pressed", String(released));
  }

  // ---- operator controls -----------------------------------------------------------------

  setSliderDisplay(level) {
    const slider = $("emg-slider");
    slider.value = String(level);
    $("emg-value").textContent = Number(slider.value).toFixed(2);
    slider.setAttribute("aria-valuetext", `E = ${Number(slider.value).toFixed(2)}`);
  }

  /** A REST command; its error (the server's reason) is shown under the buttons. */
  async command(name, path, body) {
    this.showCommandError("");
    try {
      const answer = body === undefined ? await postJson(path) : await putJson(path, body);
      if (answer && answer.safety) this.showSafety(answer.safety);
      return answer;
    } catch (err) {
      this.showCommandError(`${name}: ${err.message}`);
      return null;
    }
  }

  sendLevel(level) {
    // The socket is the low-latency path for a dragged slider; REST when it is down.
    if (!this.socket.send({ type: "emg", level })) this.command("EMG level", "/api/emg", { level });
  }

  estop() {
    // Show the latch at once; the server's state confirms it a moment later. Both paths are
    // used so the stop gets through if either one is broken (the server's e-stop is idempotent).
    this.showSafety({ tripped: true, cause: "estop", message: "emergency stop (operator)" });
    this.socket.send({ type: "estop" });
    this.command("E-STOP", "/api/estop");
  }

  bindControls() {
    const slider = $("emg-slider");
    slider.addEventListener("input", () => {
      const level = Number(slider.value);
      this.setSliderDisplay(level);
      this.sendLevel(level);
    });
    $("estop").addEventListener("click", () => this.estop());
    $("release").addEventListener("click", async () => {
      const answer = this.released
        ? await this.command("Grasp", "/api/grasp")
        : await this.command("Release", "/api/release");
      if (answer && typeof answer.released === "boolean") this.showReleased(answer.released);
    });
    $("reset").addEventListener("click", () => this.command("Reset", "/api/reset"));

    document.addEventListener("keydown", (ev) => {
      if (ev.key === "Escape") {
        ev.preventDefault();
        this.estop();
        return;
      }
      const t = ev.target;
      const inControl = t instanceof HTMLElement && t.closest("input, select, textarea, button, a, iframe");
      if ((ev.key === " " || ev.code === "Space") && !inControl) {
        ev.preventDefault();
        this.estop();
      }
    });

    $("operator-take").addEventListener("click", () => this.takeControl());
    $("handover-accept").addEventListener("click", () => this.answerHandover(true));
    $("handover-refuse").addEventListener("click", () => this.answerHandover(false));
    document.addEventListener("myohand:lease-refused", (ev) => this.onLeaseRefused(ev.detail.reason));

    document.addEventListener("myohand:unauthorized", () => {
      $("token-form").hidden = false;
      $("token-input").focus();
    });
    $("token-form").addEventListener("submit", (ev) => {
      ev.preventDefault();
      setToken($("token-input").value.trim());
      $("token-form").hidden = true;
      this.showCommandError("");
      this.socket.reconnectNow(); // the socket presents the token when it connects
      // Everything read before the token was refused: read it again, and take a free lease.
      this.pollHealth()
        .then(() => this.loadInitialState())
        .then(() => this.takeControlIfFree())
        .then(() => this.controller.load())
        .catch(() => {});
    });

    const toneBtn = $("tone-toggle");
    toneBtn.addEventListener("click", () => {
      const on = toneBtn.getAttribute("aria-pressed") !== "true";
      toneBtn.setAttribute("aria-pressed", String(on));
      toneBtn.textContent = `Tone: ${on ? "on" : "off"}`;
      this.tone.setOn(on);
    });
    $("tone-volume").addEventListener("input", (ev) => this.tone.setVolume(Number(ev.target.value)));

    const pauseBtn = $("pause");
    pauseBtn.addEventListener("click", () => {
      this.paused = !this.paused;
      pauseBtn.setAttribute("aria-pressed", String(this.paused));
      pauseBtn.textContent = this.paused ? "Resume" : "Pause";
      this.updateModeBadge();
    });
  }

  updateModeBadge() {
    const el = $("chart-mode");
    if (this.replaying) {
      el.textContent = "replay";
      el.className = "badge badge-warn";
    } else if (this.paused) {
      el.textContent = "paused";
      el.className = "badge badge-warn";
    } else {
      el.textContent = "live";
      el.className = "badge badge-ok";
    }
  }

  // ---- replay (used by the trials panel) ---------------------------------------------------

  /**
   * Show a recorded trial in the charts.
   * @param {object} columns the trial's sample columns as arrays (full rate: the cursor's steps)
   * @param {object} chartColumns the same columns decimated for drawing (may be `columns`)
   */
  enterReplay(columns, chartColumns = columns) {
    this.replaying = true;
    const c = chartColumns;
    const n = c.t_s.length;
    const neg = (a) => (a ? a.map((v) => (v === null ? null : -v)) : new Array(n).fill(null));
    const data = {
      t_s: c.t_s,
      target_grip_nmm: neg(c.alpha_nmm),
      est_grip_nmm: neg(c.xi_hat_nmm),
      true_grip_nmm: neg(c.xi_true_nmm),
      theta_rad: c.theta_rad,
      torque_nmm: c.torque_nmm,
      emg: c.emg,
    };
    this.charts.setTrueGripAvailable(data.true_grip_nmm.some((v) => v !== null));
    // The vibrotactile steps the loop produced, replayed through the same quantiser.
    const q = this.gauge.quantiser;
    const replayQ = q ? new StepQuantiser(q.n, q.h) : null;
    this.replaySteps = (columns.feedback_level ?? []).map((v) => (replayQ ? replayQ.step(v ?? NaN) : null));
    this.charts.setSource(() => data, "replay");
    this.updateModeBadge();
  }

  /** Move the replay cursor to sample i of the trial's columns. */
  showReplaySample(columns, i) {
    this.charts.setCursorTime(columns.t_s[i]);
    const at = (c) => (columns[c] ? (columns[c][i] ?? NaN) : NaN);
    this.showSample({
      t_s: at("t_s"),
      emg: at("emg"),
      alpha_nmm: at("alpha_nmm"),
      xi_hat_nmm: at("xi_hat_nmm"),
      xi_true_nmm: at("xi_true_nmm"),
      theta_rad: at("theta_rad"),
      torque_nmm: at("torque_nmm"),
      feedback_level: at("feedback_level"),
      feedback_step: this.replaySteps ? (this.replaySteps[i] ?? null) : null,
    });
  }

  exitReplay() {
    this.replaying = false;
    this.charts.setTrueGripAvailable(Boolean(this.hasTrue));
    this.charts.setCursorTime(null);
    this.charts.setSource(this.liveSource, "live");
    if (this.latest) this.showSample(this.latest);
    this.updateModeBadge();
  }
}

const app = new Console();
app.start();
// Exposed for the browser test and for debugging from the developer console.
window.myohand = app;
