// Server-Sent Events from /api/events, read with fetch() because EventSource cannot send the
// Authorization header (and the token must never go into a URL). Reconnects with ?after=<last id>.

import { getToken, authEvents } from "./api.js";
import { sleep } from "./dom.js";

const RETRY_MIN_MS = 500;
const RETRY_MAX_MS = 8000;

/** Parse the text/event-stream blocks in `buffer`; returns [events, rest of the buffer]. */
export function parseEvents(buffer) {
  const events = [];
  const blocks = buffer.split(/\r?\n\r?\n/);
  const rest = blocks.pop();
  for (const block of blocks) {
    const event = { id: null, event: "message", data: [] };
    for (const line of block.split(/\r?\n/)) {
      if (!line || line.startsWith(":")) continue;
      const colon = line.indexOf(":");
      const field = colon < 0 ? line : line.slice(0, colon);
      const value = colon < 0 ? "" : line.slice(colon + 1).replace(/^ /, "");
      if (field === "id") event.id = value;
      else if (field === "event") event.event = value;
      else if (field === "data") event.data.push(value);
    }
    if (event.data.length) events.push(event);
  }
  return [events, rest];
}

/**
 * Follow the event stream until `signal` aborts. `onEvent({id, at, kind, data})` gets each event;
 * `onState("open" | "reconnecting" | "closed" | "forbidden")` the connection's state.
 */
export async function followEvents({ onEvent, onState, signal }) {
  let lastId = null;
  let retryMs = RETRY_MIN_MS;
  while (!signal.aborted) {
    const url = lastId === null ? "/api/events" : `/api/events?after=${encodeURIComponent(lastId)}`;
    try {
      const response = await fetch(url, {
        headers: { Authorization: `Bearer ${getToken()}`, Accept: "text/event-stream" },
        cache: "no-store",
        credentials: "omit",
        signal,
      });
      if (response.status === 401) {
        authEvents.dispatchEvent(new CustomEvent("unauthorized", { detail: "the token was refused" }));
        onState("closed");
        return;
      }
      if (response.status === 403) {
        onState("forbidden");
        return;
      }
      if (!response.ok || !response.body) throw new Error(`HTTP ${response.status}`);
      onState("open");
      retryMs = RETRY_MIN_MS;
      const reader = response.body.pipeThrough(new TextDecoderStream()).getReader();
      let buffer = "";
      for (;;) {
        const { value, done } = await reader.read();
        if (done) break;
        buffer += value;
        const [events, rest] = parseEvents(buffer);
        buffer = rest;
        for (const raw of events) {
          if (raw.id !== null) lastId = raw.id;
          let payload;
          try {
            payload = JSON.parse(raw.data.join("\n"));
          } catch {
            continue;
          }
          onEvent(payload);
        }
      }
    } catch (error) {
      if (signal.aborted || error.name === "AbortError") break;
    }
    if (signal.aborted) break;
    onState("reconnecting");
    await sleep(retryMs, signal);
    retryMs = Math.min(RETRY_MAX_MS, retryMs * 2);
  }
  onState("closed");
}
