// The API client of the page: every call carries the bearer token (kept in
// sessionStorage, so it ends with the tab), errors become ApiError with the
// server's problem+json, and job events are read from a fetch stream because
// EventSource cannot send an Authorization header.

const TOKEN_KEY = "cardiofuse.token";

export function token() {
  return sessionStorage.getItem(TOKEN_KEY) || "";
}

export function setToken(value) {
  if (value) sessionStorage.setItem(TOKEN_KEY, value);
  else sessionStorage.removeItem(TOKEN_KEY);
}

export class ApiError extends Error {
  constructor(status, problem, path) {
    super((problem && (problem.detail || problem.title)) || `HTTP ${status}`);
    this.status = status;
    this.problem = problem;
    this.path = path;
  }
}

function headers(extra) {
  const h = new Headers(extra || {});
  const t = token();
  if (t) h.set("Authorization", `Bearer ${t}`);
  return h;
}

async function failure(response, path) {
  let problem = null;
  try {
    problem = await response.json();
  } catch {
    problem = null;
  }
  return new ApiError(response.status, problem, path);
}

/// fetch with the token; resolves to the Response, rejects with ApiError when not 2xx.
export async function request(path, { method = "GET", body, headers: extra, signal } = {}) {
  const response = await fetch(path, { method, body, headers: headers(extra), signal });
  if (!response.ok) throw await failure(response, path);
  return response;
}

export async function getJson(path) {
  return (await request(path, { headers: { Accept: "application/json" } })).json();
}

export async function postJson(path, value, extra) {
  const response = await request(path, {
    method: "POST",
    body: JSON.stringify(value),
    headers: { "Content-Type": "application/json", ...(extra || {}) },
  });
  return response.json();
}

export async function getBuffer(path) {
  return (await request(path)).arrayBuffer();
}

/// What a person should read for an error: 401 and 403 say what to do about the token.
export function describe(error) {
  if (!(error instanceof ApiError)) {
    return `The server could not be reached (${error && error.message ? error.message : error}).`;
  }
  if (error.status === 401) {
    return token()
      ? "Access denied (401): the server refused your access token — it is wrong or has expired. Paste a valid token in the “Access token” field and press Save."
      : "Sign-in required (401): this server needs an access token. Paste your token in the “Access token” field at the top and press Save.";
  }
  if (error.status === 403) {
    return `Not allowed (403): your access token is valid but does not permit this action (${error.path}). Ask an administrator for a role that allows it.`;
  }
  const detail = error.problem && (error.problem.detail || error.problem.title);
  return `Request failed (${error.status})${detail ? `: ${detail}` : ""}.`;
}

/// Server-Sent Events of `path` as an async iterator of {event, id, data};
/// ends when the server ends the stream or `signal` aborts.
export async function* events(path, signal) {
  const response = await request(path, { headers: { Accept: "text/event-stream" }, signal });
  const reader = response.body.pipeThrough(new TextDecoderStream()).getReader();
  let buffer = "";
  let current = { event: "message", id: null, data: [] };
  for (;;) {
    const { value, done } = await reader.read();
    if (done) return;
    buffer += value;
    let nl;
    while ((nl = buffer.indexOf("\n")) >= 0) {
      const line = buffer.slice(0, nl).replace(/\r$/, "");
      buffer = buffer.slice(nl + 1);
      if (line === "") {
        if (current.data.length) yield { event: current.event, id: current.id, data: current.data.join("\n") };
        current = { event: "message", id: null, data: [] };
      } else if (!line.startsWith(":")) {
        const colon = line.indexOf(":");
        const field = colon < 0 ? line : line.slice(0, colon);
        const text = colon < 0 ? "" : line.slice(colon + 1).replace(/^ /, "");
        if (field === "event") current.event = text;
        else if (field === "id") current.id = text;
        else if (field === "data") current.data.push(text);
      }
    }
  }
}
