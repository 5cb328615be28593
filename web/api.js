// The REST API: the bearer token (kept in sessionStorage only), JSON calls, problem+json errors,
// private image fetches. Nothing here is ever cached by the browser or written to the console.

const TOKEN_KEY = "booth.token";

/** An HTTP error from the service, with the problem+json detail when there is one. */
export class ApiError extends Error {
  constructor(status, detail, body = null) {
    super(detail || `HTTP ${status}`);
    this.name = "ApiError";
    this.status = status;
    this.detail = detail;
    this.body = body;
  }
}

/** Listeners for "unauthorized": the token was refused (revoked or wrong); the page signs out. */
export const authEvents = new EventTarget();

export function getToken() {
  try {
    return sessionStorage.getItem(TOKEN_KEY);
  } catch {
    return null;
  }
}

export function setToken(token) {
  sessionStorage.setItem(TOKEN_KEY, token);
}

export function clearToken() {
  try {
    sessionStorage.removeItem(TOKEN_KEY);
  } catch {
    // storage disabled: nothing was kept
  }
}

function headers(token, extra = {}) {
  return { ...extra, Authorization: `Bearer ${token}` };
}

async function errorOf(response) {
  let body = null;
  let detail = "";
  try {
    const text = await response.text();
    body = text ? JSON.parse(text) : null;
    detail = body && typeof body.detail === "string" ? body.detail : "";
  } catch {
    detail = "";
  }
  if (!detail) detail = `${response.status} ${response.statusText || "error"}`;
  return new ApiError(response.status, detail, body);
}

async function send(path, { method = "GET", body, signal, extraHeaders = {}, token = getToken() } = {}) {
  if (!token) throw new ApiError(401, "not signed in");
  const init = {
    method,
    headers: headers(token, extraHeaders),
    cache: "no-store",
    credentials: "omit",
    signal,
  };
  if (body !== undefined) {
    init.headers["Content-Type"] = "application/json";
    init.body = JSON.stringify(body);
  }
  let response;
  try {
    response = await fetch(path, init);
  } catch (error) {
    if (error.name === "AbortError") throw error;
    throw new ApiError(0, "the service cannot be reached (network error)");
  }
  if (!response.ok) {
    const error = await errorOf(response);
    if (response.status === 401) authEvents.dispatchEvent(new CustomEvent("unauthorized", { detail: error.detail }));
    throw error;
  }
  return response;
}

/** GET/POST a JSON route; resolves to the parsed body (null for 204). */
export async function api(path, options = {}) {
  const response = await send(path, options);
  if (response.status === 204) return null;
  return response.json();
}

/** POST a JSON body. */
export function post(path, body, options = {}) {
  return api(path, { ...options, method: "POST", body });
}

/** GET a route that may not exist on this service yet: null on 404/405 instead of an error. */
export async function optional(path, options = {}) {
  try {
    return await api(path, options);
  } catch (error) {
    if (error instanceof ApiError && (error.status === 404 || error.status === 405)) return null;
    throw error;
  }
}

/**
 * A private image: fetched with the bearer header and `cache: "no-store"`, returned as a Blob with
 * the response headers (the page turns it into a blob: URL; nothing lands in the HTTP cache).
 */
export async function fetchImage(path, signal) {
  const response = await send(path, { signal, extraHeaders: { Accept: "image/jpeg" } });
  const blob = await response.blob();
  return { blob, headers: response.headers };
}

/** Check a token before keeping it: resolves to {token_id, role}. */
export function whoami(token) {
  return api("/api/whoami", { token });
}

/** An Idempotency-Key (crypto.randomUUID needs a secure context; a booth tablet may use plain http). */
export function idempotencyKey() {
  const bytes = crypto.getRandomValues(new Uint8Array(16));
  return Array.from(bytes, (b) => b.toString(16).padStart(2, "0")).join("");
}

/** Roles in order: a role allows everything the ones before it allow. */
const RANK = { reader: 0, operator: 1, admin: 2 };

export function allows(role, needed) {
  return (RANK[role] ?? -1) >= RANK[needed];
}

/**
 * Download a route's answer as a file: fetched with the bearer header (never a token in the URL)
 * and `cache: "no-store"`, handed to the browser as a Blob, the blob: URL revoked right after.
 */
export async function downloadFile(path, filename) {
  const response = await send(path);
  const url = URL.createObjectURL(await response.blob());
  const link = document.createElement("a");
  link.href = url;
  link.download = filename;
  link.hidden = true;
  document.body.append(link);
  try {
    link.click();
  } finally {
    link.remove();
    setTimeout(() => URL.revokeObjectURL(url), 0);
  }
}
