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

/** The operator token (a server started with MYOHAND_TOKEN wants it on every state change). */
export function getToken() {
  return sessionStorage.getItem(TOKEN_KEY) || "";
}

export function setToken(token) {
  if (token) sessionStorage.setItem(TOKEN_KEY, token);
  else sessionStorage.removeItem(TOKEN_KEY);
}

async function request(method, path, body, { timeoutMs = 5000 } = {}) {
  const ctrl = new AbortController();
  const timer = setTimeout(() => ctrl.abort(), timeoutMs);
  const headers = body === undefined ? {} : { "Content-Type": "application/json" };
  const token = getToken();
  if (token) headers.Authorization = `Bearer ${token}`;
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
