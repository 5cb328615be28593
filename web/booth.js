// The booth view: one tile per camera, laid out as the booth (rows top to bottom, pillars left to
// right), each with a private live preview and a clear state.

import { ApiError, api, fetchImage } from "./api.js";
import { h, place, replace, shortPaths } from "./dom.js";

const PREVIEW_PERIOD_MS = 900; // each camera's image is asked for this often (the target is >= 1 Hz)
const PREVIEW_CONCURRENCY = 2; // preview requests in flight at once: the API stays responsive
const FIRST_ROUND_CONCURRENCY = 4; // until every camera has answered once (the first load)
const NO_FRAME_RETRY_MS = 3000; // a recorded booth has no image before the first capture
const BUSY_RETRY_MS = 1500; // a live booth answers 409 while a capture holds the cameras
const ERROR_RETRY_MS = 2000;
const HEALTH_PERIOD_MS = 3000; // camera list (connected, failed and why)

/** What a tile shows, by kind: symbol (also as text, never colour alone) and headline. */
export const STATES = {
  faces: { symbol: "✓", text: "Sees the cube's 3 faces" },
  partial: { symbol: "◐", text: "Sees part of the cube" },
  nocube: { symbol: "○", text: "No cube in view" },
  waiting: { symbol: "…", text: "No image yet" },
  checking: { symbol: "…", text: "Checking the last capture" },
  disconnected: { symbol: "✕", text: "Disconnected" },
  error: { symbol: "!", text: "Error" },
};

/** What is wrong with a camera and what to do about it, as its health says. */
const why = (health) => [health.detail, health.action].filter(Boolean).join(": ");

/**
 * The state of one camera from its health, its latest capture summary and its latest preview.
 * Returns {kind, reason}. Disconnected and errors win over what the last image showed.
 */
export function tileState({ health, capture, preview }) {
  if (health && health.connected === false) {
    return { kind: "disconnected", reason: why(health) || "the camera is not enumerated (unplugged?)" };
  }
  if (health && health.state === "failed") return { kind: "error", reason: why(health) || "its last capture failed" };
  if (capture && capture.error) return { kind: "error", reason: capture.error };
  if (preview?.status === "error") return { kind: "error", reason: preview.reason };
  if (preview?.status === "ok") {
    if (preview.threeFaces) return { kind: "faces", reason: "" };
    if (preview.cubeSeen) return { kind: "partial", reason: preview.note || "fewer than 3 faces visible" };
    return { kind: "nocube", reason: preview.note || "" };
  }
  if (capture && capture.ok) {
    if (capture.checking) return { kind: "checking", reason: "its cube check runs after the capture" };
    if (capture.three_faces) return { kind: "faces", reason: "at the last capture" };
    if (capture.cube_seen) return { kind: "partial", reason: capture.note || "at the last capture" };
    return { kind: "nocube", reason: capture.note || "at the last capture" };
  }
  return { kind: "waiting", reason: preview?.reason || "" };
}

/** Requests each camera's preview about every PREVIEW_PERIOD_MS, at most `concurrency` at a time. */
class PreviewLoop {
  constructor(serials, fetchOne) {
    this.fetchOne = fetchOne;
    this.due = new Map(serials.map((serial) => [serial, 0]));
    this.inFlight = new Set();
    this.concurrency = FIRST_ROUND_CONCURRENCY;
    this.answered = new Set();
    this.timer = null;
    this.controller = null;
  }

  start() {
    if (this.controller) return;
    this.controller = new AbortController();
    this.pump();
  }

  stop() {
    this.controller?.abort();
    this.controller = null;
    clearTimeout(this.timer);
    this.inFlight.clear();
  }

  /** Ask for every camera's image as soon as possible (after a capture). */
  now() {
    for (const serial of this.due.keys()) this.due.set(serial, 0);
    this.pump();
  }

  pump() {
    clearTimeout(this.timer);
    if (!this.controller) return;
    const now = performance.now();
    const ready = [...this.due]
      .filter(([serial, due]) => due <= now && !this.inFlight.has(serial))
      .sort((a, b) => a[1] - b[1]);
    while (this.inFlight.size < this.concurrency && ready.length) this.run(ready.shift()[0]);
    if (this.inFlight.size >= this.concurrency) return; // a finishing request pumps again
    const waiting = [...this.due].filter(([serial]) => !this.inFlight.has(serial)).map(([, due]) => due);
    if (waiting.length) this.timer = setTimeout(() => this.pump(), Math.max(0, Math.min(...waiting) - now));
  }

  async run(serial) {
    const controller = this.controller;
    this.inFlight.add(serial);
    const started = performance.now();
    let delay = PREVIEW_PERIOD_MS;
    try {
      delay = await this.fetchOne(serial, controller.signal);
    } finally {
      if (controller === this.controller) {
        this.answered.add(serial);
        if (this.answered.size === this.due.size && this.concurrency > PREVIEW_CONCURRENCY) {
          this.concurrency = PREVIEW_CONCURRENCY;
        }
        this.inFlight.delete(serial);
        this.due.set(serial, started + (delay ?? PREVIEW_PERIOD_MS));
        this.pump();
      }
    }
  }
}

export class BoothView {
  /** `app`: the page (role, notices); `grid`/`notice`: the elements to draw into. */
  constructor(app, grid, notice) {
    this.app = app;
    this.grid = grid;
    this.notice = notice;
    this.cameras = []; // from GET /api/cameras, in booth order
    this.tiles = new Map(); // serial -> {root, img, ...}
    this.health = new Map();
    this.captures = new Map(); // serial -> this camera's part of the latest capture
    this.previews = new Map(); // serial -> {status, cubeSeen, threeFaces, note, reason}
    this.urls = new Map(); // serial -> blob: URL on screen
    this.loop = null;
    this.healthTimer = null;
    this.active = false;
    this.firstImages = new Set();
    this.firstSettled = new Set();
  }

  /** Load the camera list and draw the tiles; previews start when the view is shown. */
  async load() {
    try {
      const page = await api("/api/cameras");
      this.cameras = page.data;
    } catch (error) {
      if (error instanceof ApiError && error.status === 403) {
        this.showNotice("Live previews and camera states need an operator token: this token can look at "
          + "calibrations only (Calibration and History).");
        return;
      }
      this.showNotice(`The cameras cannot be listed: ${error.message}`);
      return;
    }
    for (const camera of this.cameras) this.health.set(camera.serial, camera);
    this.draw();
    this.loop = new PreviewLoop(this.cameras.map((c) => c.serial), (serial, signal) => this.fetchPreview(serial, signal));
    if (this.active) this.resume();
  }

  showNotice(text) {
    this.notice.textContent = text;
    this.notice.hidden = false;
  }

  draw() {
    const rows = new Map();
    const loose = [];
    for (const camera of this.cameras) {
      if (camera.row && camera.col) {
        if (!rows.has(camera.row)) rows.set(camera.row, []);
        rows.get(camera.row).push(camera);
      } else {
        loose.push(camera);
      }
    }
    const pillars = Math.max(1, ...this.cameras.map((c) => c.col || 0));
    this.grid.style.setProperty("--pillars", String(pillars));
    const header = h("div", { class: "booth-row booth-header", "aria-hidden": "true" },
      h("span", { class: "row-label" }),
      Array.from({ length: pillars }, (_, i) => h("span", { class: "pillar-label" }, `Pillar ${i + 1}`)));
    const sorted = [...rows.keys()].sort((a, b) => a - b);
    const rowElements = sorted.map((row, index) => {
      const label = `Row ${row}${index === 0 ? " (top)" : index === sorted.length - 1 ? " (bottom)" : ""}`;
      const cells = Array.from({ length: pillars }, (_, i) => {
        const camera = rows.get(row).find((c) => c.col === i + 1);
        return camera ? this.tile(camera) : h("div", { class: "tile tile-empty", "aria-hidden": "true" });
      });
      return h("div", { class: "booth-row", role: "group", "aria-label": label },
        h("span", { class: "row-label" }, label), cells);
    });
    const extra = loose.length
      ? h("div", { class: "booth-row", role: "group", "aria-label": "Cameras not in booth.toml" },
        h("span", { class: "row-label" }, "Not in booth.toml"), loose.map((c) => this.tile(c)))
      : null;
    replace(this.grid, header, rowElements, extra);
    for (const camera of this.cameras) this.render(camera.serial);
  }

  tile(camera) {
    const id = `tile-${camera.serial}`;
    const img = h("img", { alt: `Camera ${camera.serial}: colour image with the cube tinted`, hidden: true,
      width: 424, height: 240, decoding: "async" });
    const placeholder = h("span", { class: "tile-placeholder" }, "No image yet");
    const symbol = h("span", { class: "state-symbol", "aria-hidden": "true" });
    const text = h("span", { class: "state-text" });
    const reason = h("p", { class: "tile-reason" });
    const busy = h("span", { class: "tile-busy", hidden: true }, "capturing…");
    const root = h("article", { class: "tile", id, "data-serial": camera.serial, "aria-labelledby": `${id}-name` },
      h("div", { class: "tile-image" }, img, placeholder, busy),
      h("div", { class: "tile-body" },
        h("p", { class: "tile-state" }, symbol, " ", text),
        reason,
        h("h3", { class: "tile-name", id: `${id}-name` }, camera.serial),
        h("p", { class: "tile-place" }, place(camera.row, camera.col))));
    this.tiles.set(camera.serial, { root, img, placeholder, symbol, text, reason, busy });
    return root;
  }

  render(serial) {
    const tile = this.tiles.get(serial);
    if (!tile) return;
    const state = tileState({ health: this.health.get(serial), capture: this.captures.get(serial),
      preview: this.previews.get(serial) });
    const look = STATES[state.kind];
    tile.root.dataset.state = state.kind;
    tile.symbol.textContent = look.symbol;
    tile.text.textContent = look.text;
    tile.reason.textContent = shortPaths(state.reason);
    tile.reason.title = state.reason;
    const health = this.health.get(serial);
    tile.busy.hidden = !(health?.state === "capturing" || this.previews.get(serial)?.busy);
  }

  /** Set what the latest capture said per camera ([{serial, ok, error, three_faces, ...}]). */
  async setCapture(cameras) {
    this.captures = new Map(cameras.map((c) => [c.serial, c]));
    for (const serial of this.tiles.keys()) this.render(serial);
    await this.refreshHealth();
    this.loop?.now();
  }

  /**
   * A recorded or virtual booth shows each camera's last capture since the service started: nothing
   * to ask for before its health reports a frame (a live booth takes a fresh frame for every preview).
   */
  hasFrame(serial) {
    if (this.app.boothKind === "live") return true;
    const health = this.health.get(serial);
    return !health || (health.last_frame_time_s !== null && health.last_frame_time_s !== undefined);
  }

  /** The view is on screen (and the page visible): previews run; otherwise they stop. */
  setActive(active) {
    this.active = active;
    if (active) this.resume();
    else this.pause();
  }

  resume() {
    if (!this.loop) return;
    this.loop.start();
    if (!this.healthTimer) this.healthTimer = setInterval(() => this.refreshHealth(), HEALTH_PERIOD_MS);
  }

  pause() {
    this.loop?.stop();
    clearInterval(this.healthTimer);
    this.healthTimer = null;
  }

  /** Sign-out: stop everything and forget every image. */
  destroy() {
    this.pause();
    for (const url of this.urls.values()) URL.revokeObjectURL(url);
    this.urls.clear();
    for (const tile of this.tiles.values()) tile.img.removeAttribute("src");
    this.tiles.clear();
    this.grid.replaceChildren();
  }

  async refreshHealth() {
    try {
      const page = await api("/api/cameras");
      for (const camera of page.data) this.health.set(camera.serial, camera);
      for (const serial of this.tiles.keys()) this.render(serial);
    } catch {
      // the next poll tries again; errors reach the tiles through the previews
    }
  }

  async fetchPreview(serial, signal) {
    const previous = this.previews.get(serial);
    if (!this.hasFrame(serial)) {
      if (previous?.status !== "ok") {
        this.previews.set(serial, { status: "none", reason: "Capture a position to see this camera (a recorded booth "
          + "shows each camera's last capture)" });
      }
      this.settled(serial, false);
      this.render(serial);
      return PREVIEW_PERIOD_MS; // no request was made: look again soon
    }
    try {
      const { blob, headers } = await fetchImage(`/api/cameras/${encodeURIComponent(serial)}/preview`, signal);
      this.previews.set(serial, {
        status: "ok",
        cubeSeen: headers.get("X-Cube-Seen") === "true",
        threeFaces: headers.get("X-Three-Faces") === "true",
        note: headers.get("X-Preview-Note") || "",
      });
      await this.show(serial, blob);
      this.settled(serial, true);
      this.render(serial);
      return PREVIEW_PERIOD_MS;
    } catch (error) {
      if (error.name === "AbortError" || signal.aborted) return PREVIEW_PERIOD_MS;
      const status = error instanceof ApiError ? error.status : 0;
      let delay = ERROR_RETRY_MS;
      if (status === 404) {
        this.previews.set(serial, { status: "none", reason: friendly(error.detail, serial) });
        delay = NO_FRAME_RETRY_MS;
      } else if (status === 409) {
        this.previews.set(serial, { ...(previous || { status: "none" }), busy: true });
        this.loop.concurrency = 1; // a live booth takes one preview at a time
        delay = BUSY_RETRY_MS;
      } else if (status === 403) {
        this.pause();
        this.showNotice("This token may not see the cameras.");
      } else if (status !== 401) {
        this.previews.set(serial, { status: "error", reason: error.message });
      }
      this.settled(serial, false);
      this.render(serial);
      return delay;
    }
  }

  show(serial, blob) {
    const tile = this.tiles.get(serial);
    if (!tile) return Promise.resolve();
    const url = URL.createObjectURL(blob);
    const old = this.urls.get(serial);
    this.urls.set(serial, url);
    return new Promise((resolve) => {
      const done = () => {
        if (old) URL.revokeObjectURL(old);
        tile.img.hidden = false;
        tile.placeholder.hidden = true;
        resolve();
      };
      tile.img.addEventListener("load", done, { once: true });
      tile.img.addEventListener("error", done, { once: true });
      tile.img.src = url;
    });
  }

  /** Performance marks for the first load: every camera answered; every camera has an image. */
  settled(serial, withImage) {
    this.firstSettled.add(serial);
    if (withImage) this.firstImages.add(serial);
    const total = this.tiles.size;
    if (this.firstSettled.size === total && !performance.getEntriesByName("booth:previews-settled").length) {
      performance.mark("booth:previews-settled");
    }
    if (this.firstImages.size === total && !performance.getEntriesByName("booth:previews-shown").length) {
      performance.mark("booth:previews-shown");
    }
  }
}

/** "camera X has no frame yet: capture a position first (...)" -> "No frame yet: capture a position first (...)". */
function friendly(detail, serial) {
  const text = (detail || "").replace(`camera ${serial} `, "").trim();
  return text ? text.charAt(0).toUpperCase() + text.slice(1) : "No image yet";
}
