// REST helpers. Every call resolves to the parsed JSON body or throws an ApiError whose
// message is the server's reason (FastAPI's `detail`, a string or a list of field errors).

export class ApiError extends Error {
  constructor(status, message, body) {
    super(message);
    this.name = "ApiError";
    this.status = status;
    this.body = body;
  }
}

/** Turn a FastAPI error body into one readable line. */
export function describeDetail(body, fallback) {
  const detail = body && typeof body === "object" ? body.detail : undefined;
  if (typeof detail === "string") return detail;
  if (Array.isArray(detail)) {
    return detail
      .map((d) => {
        const loc = Array.isArray(d.loc) ? d.loc.filter((p) => p !== "body").join(".") : "";
        return loc ? `${loc}: ${d.msg}` : String(d.msg ?? JSON.stringify(d));
      })
      .join("; ");
  }
  if (detail && typeof detail === "object") return JSON.stringify(detail);
  return fallback;
}

const TOKEN_KEY = "myohand.token";
const CLIENT_ID_KEY = "myohand.client_id";
// The lease id outlives a reload of the tab (sessionStorage is per tab and per origin), so a
// reloaded page presents it and keeps the lease; knowing the client id alone gets nothing.
const LEASE_KEY = "myohand.lease";
export const LEASE_HEADER = "X-Myohand-Lease";
// Server refusals (server.security) that mean "you are not the operator" (body `code`).
const LEASE_REFUSAL_CODES = new Set(["observer", "lease_held", "lease_lost"]);

let leaseId = sessionStorage.getItem(LEASE_KEY) || "";

/** The operator lease this page holds ("" for none); sent on every request (see request()). */
export function getLease() {
  return leaseId;
}

export function setLease(id) {
  leaseId = id || "";
  if (leaseId) sessionStorage.setItem(LEASE_KEY, leaseId);
  else sessionStorage.removeItem(LEASE_KEY);
}

/** The operator token (a server started with MYOHAND_TOKEN wants it on every state change). */
export function getToken() {
  return sessionStorage.getItem(TOKEN_KEY) || "";
}

export function setToken(token) {
  if (token) sessionStorage.setItem(TOKEN_KEY, token);
  else sessionStorage.removeItem(TOKEN_KEY);
}

/** The token and lease headers every request carries (also for fetches made elsewhere). */
export function authHeaders() {
  const headers = {};
  const token = getToken();
  if (token) headers.Authorization = `Bearer ${token}`;
  // The one place the lease is attached: every state change needs it, and GET /api/operator
  // answers "you" from it (reads ignore it otherwise, so sending it on every call is harmless).
  if (leaseId) headers[LEASE_HEADER] = leaseId;
  return headers;
}

async function request(method, path, body, { timeoutMs = 5000 } = {}) {
  const ctrl = new AbortController();
  const timer = setTimeout(() => ctrl.abort(), timeoutMs);
  const headers = authHeaders();
  if (body !== undefined) headers["Content-Type"] = "application/json";
  let resp;
  try {
    resp = await fetch(path, {
      method,
      headers,
      body: body === undefined ? undefined : JSON.stringify(body),
      signal: ctrl.signal,
      cache: "no-store",
    });
  } catch (err) {
    const why = err.name === "AbortError" ? "timed out" : "server unreachable";
    throw new ApiError(0, `${method} ${path}: ${why}`, null);
  } finally {
    clearTimeout(timer);
  }
  const text = await resp.text();
  let parsed = null;
  if (text) {
    try {
      parsed = JSON.parse(text);
    } catch {
      parsed = text;
    }
  }
  if (resp.status === 401) document.dispatchEvent(new CustomEvent("myohand:unauthorized"));
  if ((resp.status === 403 || resp.status === 409) && LEASE_REFUSAL_CODES.has(parsed?.code)) {
    // The gate refused a state change for want of the lease: the page drops to observer.
    const reason = describeDetail(parsed, `HTTP ${resp.status}`);
    document.dispatchEvent(new CustomEvent("myohand:lease-refused", { detail: { status: resp.status, reason } }));
  }
  if (!resp.ok) {
    throw new ApiError(resp.status, describeDetail(parsed, `${method} ${path}: HTTP ${resp.status}`), parsed);
  }
  return parsed;
}

export const getJson = (path, opts) => request("GET", path, undefined, opts);
export const putJson = (path, body, opts) => request("PUT", path, body, opts);
export const postJson = (path, body, opts) => request("POST", path, body, opts);
export const deleteJson = (path, opts) => request("DELETE", path, undefined, opts);

/** GET that answers null for a 404 (an endpoint another part of the server has not grown yet). */
export async function getOptional(path) {
  try {
    return await getJson(path);
  } catch (err) {
    if (err instanceof ApiError && (err.status === 404 || err.status === 405)) return null;
    throw err;
  }
}

/** This page's operator name (stable across reloads of the tab, so a reload keeps the lease). */
export function clientId() {
  let id = sessionStorage.getItem(CLIENT_ID_KEY);
  if (!id) {
    const rand = Math.random().toString(36).slice(2, 8);
    id = `page-${rand}`;
    sessionStorage.setItem(CLIENT_ID_KEY, id);
  }
  return id;
}

/**
 * The operator lease (server.security.leases; docs/SECURITY.md): take it while it is free,
 * ask its holder to hand it over, answer such a request, renew every ttl/3, release. Emits
 * "change" (detail: the state) on every change of who operates, and "handover-request"
 * (detail: the request event) when someone asks this page, the operator, for the lease.
 *
 * state: { role: "operator" | "observer", holder: client id or null, leaseMode, message }
 */
export class OperatorLease extends EventTarget {
  constructor(id = clientId()) {
    super();
    this.clientId = id;
    this.state = { role: "observer", holder: null, leaseMode: null, message: "" };
    this.renewTimer = null;
    this.handoverTimeoutS = 5;
  }

  get isOperator() {
    return this.state.role === "operator";
  }

  update(patch) {
    this.state = { ...this.state, ...patch };
    this.dispatchEvent(new CustomEvent("change", { detail: this.state }));
  }

  /** Take the free lease (409 while someone holds it). Answers the lease reply. */
  async take() {
    const reply = await postJson("/api/operator/lease", { client_id: this.clientId });
    this.granted(reply);
    return reply;
  }

  /** Ask the holder to hand the lease over; resolves when they accept (or it was free),
   * throws the refusal (409) when they refuse or do not answer in time. */
  async askHandover() {
    const timeoutMs = (this.handoverTimeoutS + 3) * 1000;
    const reply = await postJson("/api/operator/handover", { client_id: this.clientId }, { timeoutMs });
    this.granted(reply);
    return reply;
  }

  /** The operator's answer to a hand-over request. */
  async answerHandover(requestId, accept) {
    await postJson(`/api/operator/handover/${encodeURIComponent(requestId)}`, { accept });
  }

  granted(reply, message) {
    setLease(reply.lease_id);
    const ttlS = Number(reply.ttl_s) || Number(reply.expires_s) || 15;
    clearInterval(this.renewTimer);
    // A third of the lifetime: two renewals may be lost before the lease expires.
    this.renewTimer = setInterval(() => this.renew(), Math.max(250, (ttlS * 1000) / 3));
    const from = reply.previous_client_id ? ` (from ${reply.previous_client_id})` : "";
    this.update({ role: "operator", holder: reply.client_id, message: message ?? `You are the operator${from}.` });
  }

  async renew() {
    if (!getLease()) return;
    try {
      await putJson("/api/operator/lease", {});
    } catch (err) {
      // Unreachable: keep the lease id (the server may still hold it); refused: it is gone.
      if (err instanceof ApiError && err.status !== 0) this.drop(err.message);
    }
  }

  /** Give the lease back (the page becomes an observer). */
  async release() {
    if (!getLease()) return;
    try {
      await deleteJson("/api/operator/lease");
    } finally {
      this.drop("You released the operator lease.");
    }
  }

  /** Forget the lease (lost, refused or handed over) and show why. */
  drop(message) {
    clearInterval(this.renewTimer);
    this.renewTimer = null;
    setLease("");
    const holder = this.state.holder === this.clientId ? null : this.state.holder;
    this.update({ role: "observer", holder, message });
    this.refresh();
  }

  /** Re-read who operates (GET /api/operator). A lease the server no longer has is dropped;
   * the one this tab held before a reload is resumed. Answers the document (or null). */
  async refresh() {
    let doc;
    const asked = getLease();
    try {
      doc = await getJson("/api/operator", { timeoutMs: 1500 });
    } catch {
      return null; // unreachable: the link badge says so
    }
    if (!doc || typeof doc !== "object") return null;
    // A lease taken or given up while the question was out makes its answer stale (it was
    // asked with the old lease id): dropping on it would drop the lease just taken.
    if (asked !== getLease()) return doc;
    if (Number(doc.handover_timeout_s) > 0) this.handoverTimeoutS = Number(doc.handover_timeout_s);
    const holder = doc.held ? doc.client_id : null;
    if (this.isOperator && doc.you !== "operator") {
      this.drop(holder ? `The operator lease is now held by ${holder}.` : "The operator lease expired.");
      return doc;
    }
    if (!this.isOperator && doc.you === "operator" && getLease()) {
      // This tab's lease, kept across a reload.
      this.granted({ lease_id: getLease(), client_id: doc.client_id, ttl_s: doc.ttl_s }, "You are the operator.");
      return doc;
    }
    if (holder !== this.state.holder || doc.lease_mode !== this.state.leaseMode) {
      this.update({ holder, leaseMode: doc.lease_mode ?? null });
    }
    return doc;
  }

  /** A `lease` event from the websocket (server.security.leases publishes every change). */
  onEvent(ev) {
    switch (ev.change) {
      case "handover_request":
        if (this.isOperator) this.dispatchEvent(new CustomEvent("handover-request", { detail: ev }));
        return;
      case "handover_refused":
      case "handover_expired":
        this.dispatchEvent(new CustomEvent("handover-closed", { detail: ev }));
        return;
      default:
        break;
    }
    const holder = ev.client_id ?? null;
    if (this.isOperator && holder !== this.clientId) {
      this.drop(ev.message || `The operator lease is now held by ${holder}.`);
      return;
    }
    if (!this.isOperator && holder !== this.state.holder) this.update({ holder });
  }
}
