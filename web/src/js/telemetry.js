import { getLease, getToken } from "./api.js";

// The /ws/telemetry client: connects, reconnects with exponential back-off, dispatches
// frames by type and sends commands. Commands sent while disconnected are not queued:
// a stale EMG level or e-stop replayed later would be wrong, so callers fall back to REST.

const WS_PROTOCOL = "myohand";
const BACKOFF_MIN_MS = 250;
const BACKOFF_MAX_MS = 8000;

export class TelemetryClient {
  /**
   * @param {object} handlers { onFrame(type, frame), onState(state, detail) }
   *   state is "connecting" | "open" | "closed" (detail: seconds until the next attempt).
   */
  constructor(handlers) {
    this.handlers = handlers;
    this.ws = null;
    this.backoffMs = BACKOFF_MIN_MS;
    this.retryTimer = null;
    this.stopped = false;
    this.decimate = 1;
    this.taps = []; // (frame, receivedMs) after the handlers, e.g. the latency budget
  }

  /** Also give every frame to `tap(frame, receivedMs)` (performance.now() at arrival). */
  addTap(tap) {
    this.taps.push(tap);
  }

  url() {
    const scheme = location.protocol === "https:" ? "wss:" : "ws:";
    return `${scheme}//${location.host}/ws/telemetry`;
  }

  /** The subprotocols offered: "myohand", and the token as "myohand.token.<base64url>" (a
   * browser's websocket cannot send headers, and a URL ends up in logs). */
  protocols() {
    const token = getToken();
    if (!token) return [WS_PROTOCOL];
    const bytes = new TextEncoder().encode(token);
    const b64 = btoa(String.fromCharCode(...bytes)).replace(/\+/g, "-").replace(/\//g, "_").replace(/=+$/, "");
    return [WS_PROTOCOL, `${WS_PROTOCOL}.token.${b64}`];
  }

  /** Drop the connection and connect again now (e.g. with a new token). */
  reconnectNow() {
    this.backoffMs = BACKOFF_MIN_MS;
    const ws = this.ws;
    this.ws = null;
    if (ws) {
      ws.onclose = null;
      ws.close();
    }
    this.connect();
  }

  start() {
    this.stopped = false;
    this.connect();
  }

  stop() {
    this.stopped = true;
    clearTimeout(this.retryTimer);
    if (this.ws) this.ws.close();
  }

  connect() {
    clearTimeout(this.retryTimer);
    this.handlers.onState("connecting");
    let ws;
    try {
      ws = new WebSocket(this.url(), this.protocols());
    } catch (err) {
      this.scheduleRetry();
      return;
    }
    this.ws = ws;
    ws.onopen = () => {
      this.backoffMs = BACKOFF_MIN_MS;
      if (this.decimate !== 1) this.send({ type: "subscribe", decimate: this.decimate });
      // The lease goes in a message, not the URL (URLs end up in logs); commands that follow
      // on this socket are then the operator's.
      this.presentLease();
      this.handlers.onState("open");
    };
    ws.onmessage = (ev) => {
      const receivedMs = performance.now();
      let frame;
      try {
        frame = JSON.parse(ev.data);
      } catch {
        return; // the server only sends JSON; anything else is ignored, not fatal
      }
      if (!frame || typeof frame.type !== "string") return;
      this.handlers.onFrame(frame.type, frame);
      for (const tap of this.taps) tap(frame, receivedMs);
    };
    ws.onclose = () => {
      if (this.ws === ws) this.ws = null;
      if (!this.stopped) this.scheduleRetry();
    };
    // onerror is always followed by onclose, which reconnects.
    ws.onerror = () => {};
  }

  scheduleRetry() {
    // Full jitter keeps many pages from reconnecting in lock-step after a server restart.
    const delay = Math.round(this.backoffMs * (0.5 + Math.random() * 0.5));
    this.backoffMs = Math.min(this.backoffMs * 2, BACKOFF_MAX_MS);
    this.handlers.onState("closed", delay / 1000);
    this.retryTimer = setTimeout(() => this.connect(), delay);
  }

  get isOpen() {
    return this.ws !== null && this.ws.readyState === WebSocket.OPEN;
  }

  /** Tell the server which operator lease this socket's commands carry (after taking it). */
  presentLease() {
    const leaseId = getLease();
    if (leaseId) this.send({ type: "lease", lease_id: leaseId });
  }

  /** Send a command; answers false when the socket is not open (the caller uses REST). */
  send(msg) {
    if (!this.isOpen) return false;
    this.ws.send(JSON.stringify(msg));
    return true;
  }
}
