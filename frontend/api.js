// The console's link to the service: REST calls with the operator token and the control lease,
// and the telemetry WebSocket. SI units on the wire (rad, m, N, s).

import { frameMismatch, watched } from "./wirecheck.js";

const TOKEN_KEY = "csr.token";
const LEASE_KEY = "csr.lease";
const OPERATOR_KEY = "csr.operator";

export class ApiError extends Error {
  constructor(status, message, body) {
    super(message);
    this.status = status;
    this.body = body;
  }
}

/** The message an operator should read from a FastAPI error body. */
function errorText(status, body) {
  if (body && typeof body.detail === "string") return body.detail;
  if (body && Array.isArray(body.detail)) {
    return body.detail.map((d) => {
      const loc = Array.isArray(d.loc) ? d.loc.filter((x) => x !== "body").join(".") : "";
      return (loc ? loc + ": " : "") + d.msg;
    }).join("; ");
  }
  return `HTTP ${status}`;
}

export const session = {
  get token() { return sessionStorage.getItem(TOKEN_KEY) || ""; },
  set token(v) { v ? sessionStorage.setItem(TOKEN_KEY, v) : sessionStorage.removeItem(TOKEN_KEY); },
  get lease() { return sessionStorage.getItem(LEASE_KEY) || ""; },
  set lease(v) { v ? sessionStorage.setItem(LEASE_KEY, v) : sessionStorage.removeItem(LEASE_KEY); },
  get operator() { return localStorage.getItem(OPERATOR_KEY) || ""; },
  set operator(v) { v ? localStorage.setItem(OPERATOR_KEY, v) : localStorage.removeItem(OPERATOR_KEY); },
};

/** fetch JSON; throws ApiError with the operator's message on a non-2xx answer. */
export async function request(method, path, body, { timeout = 10000 } = {}) {
  const headers = { Accept: "application/json" };
  if (session.token) headers.Authorization = `Bearer ${session.token}`;
  if (session.lease) headers["X-CSR-Lease"] = session.lease;
  if (body !== undefined) headers["Content-Type"] = "application/json";
  const ctrl = new AbortController();
  const timer = setTimeout(() => ctrl.abort(), timeout);
  let res;
  try {
    res = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body),
                              signal: ctrl.signal, cache: "no-store" });
  } catch (e) {
    throw new ApiError(0, e.name === "AbortError" ? "the service did not answer in time" : "the service is unreachable");
  } finally {
    clearTimeout(timer);
  }
  let data = null;
  const text = await res.text();
  if (text) {
    try { data = JSON.parse(text); } catch { data = text; }
  }
  if (!res.ok) throw new ApiError(res.status, errorText(res.status, data), data);
  return data;
}

export const get = (path) => request("GET", path);
export const post = (path, body) => request("POST", path, body);
export const put = (path, body) => request("PUT", path, body);
export const del = (path) => request("DELETE", path);

/**
 * Telemetry: snapshots at `rate` Hz. Reconnects with backoff; calls onFrame(snapshot) and
 * onStatus({connected, mismatch}); `mismatch` (after a connection's first frame) lists how the
 * frames differ from the schema this page was built with ([] when they agree).
 */
export class Telemetry {
  constructor({ rate = 20, onFrame, onStatus }) {
    this.rate = rate;
    this.onFrame = onFrame;
    this.onStatus = onStatus;
    this.ws = null;
    this.backoff = 250;
    this.frames = 0;
    this.closed = false;
  }

  start() {
    this.closed = false;
    this._connect();
  }

  stop() {
    this.closed = true;
    if (this.ws) this.ws.close();
  }

  _connect() {
    const scheme = location.protocol === "https:" ? "wss" : "ws";
    const ws = new WebSocket(`${scheme}://${location.host}/api/telemetry?rate=${this.rate}`);
    this.ws = ws;
    let first = true;
    ws.onopen = () => {
      this.backoff = 250;
      this.onStatus({ connected: true });
    };
    ws.onmessage = (ev) => {
      this.frames += 1;
      try {
        const frame = JSON.parse(ev.data);
        if (first) {
          first = false;
          this.onStatus({ connected: true, mismatch: frameMismatch(frame) });
        }
        this.onFrame(watched(frame));
      } catch (e) {
        console.error("telemetry frame", e);
      }
    };
    ws.onclose = () => {
      this.onStatus({ connected: false });
      if (this.closed) return;
      setTimeout(() => this._connect(), this.backoff);
      this.backoff = Math.min(this.backoff * 2, 4000);
    };
    ws.onerror = () => ws.close();
  }
}
