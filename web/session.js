// The session panel: start or continue a session, "capture height N", the per-camera summary of
// every capture, the paper's 6 heights x 4 captures checklist, and "calibrate" once the graph of
// co-observations is connected.

import { ApiError, api, idempotencyKey, post } from "./api.js";
import { announce, fmt, h, replace, shortPaths, when } from "./dom.js";
import { coObservation, observed } from "./graph.js";

const SESSION_KEY = "booth.session";
export const PROTOCOL_HEIGHTS = 6; // the paper's recommended protocol: 6 heights x 4 captures
export const PROTOCOL_CAPTURES = 4;
const RECENT_SESSIONS = 5;
const CAPTURE_RETRIES = 1; // a capture whose answer was lost is asked again with the same Idempotency-Key

export const METHODS = [
  { value: "", label: "Service default" },
  { value: "global", label: "Global refinement (recommended)" },
  { value: "paper", label: "Paper's graph method" },
];

export class SessionPanel {
  constructor(app, root) {
    this.app = app;
    this.root = root;
    this.session = null;
    this.sessions = [];
    this.capturing = null; // {height, started}
    this.error = "";
    this.message = "";
    this.messageBad = false;
    this.method = "";
    this.timer = null;
    this.heights = null; // from the service when it says (GET /api/booth), else the paper's protocol
    this.lastCapture = null; // the position this page captured last: its cube check's event updates the message
  }

  get canAct() {
    return this.app.canOperate;
  }

  async load() {
    if (!this.canAct) {
      replace(this.root, h("p", { class: "notice" }, "Capturing and calibrating need an operator token."));
      return;
    }
    const booth = await this.app.boothInfo();
    if (booth && Array.isArray(booth.heights) && booth.heights.length) this.heights = booth.heights;
    const saved = Number(sessionStorage.getItem(SESSION_KEY));
    if (saved) {
      try {
        this.session = await api(`/api/sessions/${saved}`);
      } catch {
        sessionStorage.removeItem(SESSION_KEY);
      }
    }
    if (!this.session) {
      try {
        this.sessions = (await api("/api/sessions")).data;
      } catch {
        this.sessions = [];
      }
    }
    this.render();
  }

  /** The latest capture's per-camera summary goes to the booth tiles. */
  publishLatest() {
    const positions = this.session?.positions || [];
    if (positions.length) this.app.booth.setCapture(positions[positions.length - 1].cameras);
  }

  async start() {
    this.error = "";
    try {
      const created = await post("/api/sessions", {});
      await this.open(created.id);
      announce(`Session ${created.id} started`);
    } catch (error) {
      this.error = `The session could not be started: ${error.message}`;
      this.render();
    }
  }

  async open(id) {
    this.session = await api(`/api/sessions/${id}`);
    sessionStorage.setItem(SESSION_KEY, String(id));
    this.error = "";
    this.render();
    this.publishLatest();
  }

  async reload() {
    if (!this.session) return;
    try {
      this.session = await api(`/api/sessions/${this.session.id}`);
      this.render();
    } catch {
      // keep what is shown; the next event reloads again
    }
  }

  leave() {
    sessionStorage.removeItem(SESSION_KEY);
    this.session = null;
    this.error = "";
    this.message = "";
    this.load();
  }

  /**
   * An event from /api/events: captures made elsewhere (another tablet) show up here too, and each
   * capture's cube check, which ends after the capture's answer.
   */
  onEvent(event) {
    if (!this.session || event.data.session_id !== this.session.id) return;
    if (event.kind === "capture_check") {
      if (this.lastCapture === event.data.position) this.setCaptureMessage(event.data.position, event.data.cameras);
      this.reload().then(() => this.publishLatest());
    } else if (event.kind === "capture" && event.data.status === "done" && !this.capturing) {
      this.reload().then(() => this.publishLatest());
    }
  }

  /** The capture message: who recorded, who saw the cube's 3 faces (or that the check is running). */
  setCaptureMessage(position, cameras) {
    const missed = cameras.filter((c) => !c.ok);
    const checking = cameras.some((c) => c.checking);
    this.messageBad = missed.length > 0;
    this.message = `${position}: ${cameras.length - missed.length} of ${cameras.length} cameras recorded, `
      + (checking ? "checking the cube's faces…" : `${cameras.filter(observed).length} saw the cube's 3 faces`)
      + (missed.length ? `; missed: ${missed.map((c) => c.serial).join(", ")}` : "");
    announce(this.message);
    if (!this.capturing) this.render();
  }

  async capture(height) {
    if (this.capturing || !this.session) return;
    this.capturing = { height, started: performance.now() };
    this.error = "";
    this.message = "";
    this.render();
    this.timer = setInterval(() => this.renderProgress(), 200);
    const key = idempotencyKey();
    try {
      let result = null;
      for (let attempt = 0; ; attempt += 1) {
        try {
          result = await post(`/api/sessions/${this.session.id}/captures`, { height },
            { extraHeaders: { "Idempotency-Key": key } });
          break;
        } catch (error) {
          if (!(error instanceof ApiError && error.status === 0) || attempt >= CAPTURE_RETRIES) throw error;
        }
      }
      this.lastCapture = result.position;
      this.setCaptureMessage(result.position, result.cameras);
      this.app.booth.setCapture(result.cameras);
      await this.reload();
      // a check that ended before the answer was read (or a repeated request's saved answer)
      const recorded = this.session?.positions?.find((p) => p.name === result.position);
      if (recorded && !recorded.cameras.some((c) => c.checking)) {
        this.setCaptureMessage(recorded.name, recorded.cameras);
        this.publishLatest();
      }
    } catch (error) {
      this.error = error instanceof ApiError && error.status === 409
        ? `Another capture is running: ${error.message}`
        : `Capture of height ${height} failed: ${error.message}`;
      announce(this.error);
    } finally {
      clearInterval(this.timer);
      this.capturing = null;
      this.render();
    }
  }

  async calibrate() {
    if (!this.session) return;
    this.error = "";
    const body = this.method ? { method: this.method } : {};
    try {
      const baseline = await this.app.currentVersion();
      const created = await post(`/api/sessions/${this.session.id}/calibrate`, body);
      this.app.jobStarted(created.job_id, baseline);
    } catch (error) {
      this.error = `The calibration could not start: ${error.message}`;
      this.render();
    }
  }

  renderProgress() {
    const bar = this.root.querySelector("#capture-elapsed");
    if (bar && this.capturing) bar.textContent = `${((performance.now() - this.capturing.started) / 1000).toFixed(1)} s`;
  }

  render() {
    if (!this.canAct) return;
    if (!this.session) {
      replace(this.root, this.renderStart());
      return;
    }
    const positions = this.session.positions || [];
    const serials = this.app.booth.cameras.map((c) => c.serial);
    const graph = coObservation(serials.length ? serials : uniqueSerials(positions), positions);
    replace(this.root,
      h("p", { class: "session-meta" },
        `Session ${this.session.id}`, this.session.name ? ` · ${this.session.name}` : "",
        ` · started ${when(this.session.created_at)} · ${positions.length} capture${positions.length === 1 ? "" : "s"}`,
        " ", h("button", { type: "button", class: "button-quiet", onclick: () => this.leave() }, "New session")),
      this.renderButtons(positions),
      this.renderStatus(),
      this.renderCalibrate(graph, positions),
      this.renderChecklist(positions),
      this.renderCaptures(positions));
  }

  renderStart() {
    const recent = this.sessions.slice(0, RECENT_SESSIONS);
    const select = h("select", { id: "resume-session" },
      recent.map((s) => h("option", { value: s.id }, `Session ${s.id} · ${when(s.created_at)}`)));
    return [
      h("p", {}, "Start a session, then place the cube at each height and capture it."),
      h("button", { type: "button", class: "button-primary", id: "start-session", onclick: () => this.start() },
        "Start a new session"),
      recent.length
        ? h("div", { class: "resume" },
          h("label", { for: "resume-session" }, "or continue"), select,
          h("button", { type: "button", onclick: () => this.open(Number(select.value)) }, "Continue"))
        : null,
      this.error ? h("p", { class: "error", role: "alert" }, this.error) : null,
    ];
  }

  heightList(positions) {
    const base = this.heights || Array.from({ length: PROTOCOL_HEIGHTS }, (_, i) => i + 1);
    const extra = positions.map((p) => p.height).filter((height) => !base.includes(height));
    return [...new Set([...base, ...extra])].sort((a, b) => a - b);
  }

  renderButtons(positions) {
    const counts = countByHeight(positions);
    return h("div", { class: "capture-buttons", role: "group", "aria-label": "Capture a cube height" },
      this.heightList(positions).map((height) => {
        const count = counts.get(height) || 0;
        return h("button", {
          type: "button", class: "capture-button", "data-height": height,
          disabled: Boolean(this.capturing), onclick: () => this.capture(height),
          "aria-describedby": `count-h${height}`,
        }, h("span", { class: "capture-label" }, `Capture height ${height}`),
        h("span", { class: "capture-count", id: `count-h${height}` },
          `${count} of ${PROTOCOL_CAPTURES} captured`));
      }));
  }

  renderStatus() {
    return h("div", { class: "capture-status", id: "capture-status" },
      this.capturing
        ? h("div", { class: "progress-line", role: "status" },
          h("progress", { "aria-label": `Capturing height ${this.capturing.height}` }),
          h("span", {}, `Capturing height ${this.capturing.height} on every camera… `),
          h("span", { id: "capture-elapsed" }, "0.0 s"))
        : null,
      this.message
        ? h("p", { class: this.messageBad ? "warning" : "message", id: "capture-message" }, this.message)
        : null,
      this.error ? h("p", { class: "error", role: "alert", id: "session-error" }, this.error) : null);
  }

  renderCalibrate(graph, positions) {
    const total = this.app.booth.cameras.length || graph.unseen.length + graph.components.flat().length;
    const linked = graph.components[0]?.length || 0;
    const running = this.app.jobRunning();
    let status;
    if (!positions.length) status = "Capture at least one height first.";
    else if (!graph.connected) {
      status = graph.components.length > 1
        ? `The cameras form ${graph.components.length} separate groups: capture a height that cameras of both `
          + `groups see (${graph.components.slice(1).flat().join(", ")} are not linked to the rest).`
        : "Not enough cameras saw the cube together yet.";
    } else {
      status = `${linked} of ${total} cameras are linked through shared captures: ready to calibrate.`;
      if (graph.unseen.length) status += ` Not seen yet, so not calibrated: ${graph.unseen.join(", ")}.`;
    }
    const protocolDone = positions.length >= PROTOCOL_HEIGHTS * PROTOCOL_CAPTURES;
    const method = h("select", { id: "calibrate-method", onchange: (e) => { this.method = e.target.value; } },
      METHODS.map((m) => h("option", { value: m.value, selected: m.value === this.method }, m.label)));
    const ready = graph.connected && !running && !this.capturing;
    return h("section", { class: "calibrate", "aria-labelledby": "calibrate-title" },
      h("h3", { id: "calibrate-title" }, "Calibrate"),
      h("p", { id: "graph-status", class: graph.connected ? "ok-text" : "" }, status),
      graph.connected && !protocolDone
        ? h("p", { class: "hint" }, `The paper recommends ${PROTOCOL_HEIGHTS} heights × ${PROTOCOL_CAPTURES} captures; `
          + `more captures give a better calibration.`)
        : null,
      running ? h("p", { class: "hint" }, "A calibration is running (see Calibration).") : null,
      h("div", { class: "calibrate-row" },
        h("label", { for: "calibrate-method" }, "Method"), method,
        h("button", { type: "button", class: "button-primary", id: "calibrate", disabled: !ready,
          "aria-describedby": "graph-status", onclick: () => this.calibrate() }, "Calibrate")));
  }

  renderChecklist(positions) {
    const grid = new Map(positions.map((p) => [`${p.height}-${p.capture}`, p]));
    const heights = this.heightList(positions);
    const captures = Math.max(PROTOCOL_CAPTURES, ...positions.map((p) => p.capture));
    return h("details", { class: "checklist", open: true },
      h("summary", {}, `Protocol checklist: ${Math.min(positions.length, PROTOCOL_HEIGHTS * PROTOCOL_CAPTURES)} of `
        + `${PROTOCOL_HEIGHTS * PROTOCOL_CAPTURES} (paper: ${PROTOCOL_HEIGHTS} heights × ${PROTOCOL_CAPTURES} captures)`),
      h("table", { id: "checklist" },
        h("thead", {}, h("tr", {}, h("th", { scope: "col" }, "Height"),
          Array.from({ length: captures }, (_, i) => h("th", { scope: "col" }, `Capture ${i + 1}`)))),
        h("tbody", {}, heights.map((height) => h("tr", {},
          h("th", { scope: "row" }, `Height ${height}`),
          Array.from({ length: captures }, (_, i) => {
            const position = grid.get(`${height}-${i + 1}`);
            if (!position) return h("td", { class: "todo" }, h("span", { class: "visually-hidden" }, "not yet"), "–");
            const seen = position.cameras.filter(observed).length;
            const all = position.cameras.length;
            return h("td", { class: seen === all ? "done" : "partial", title: position.name },
              seen === all ? "✓ " : "◐ ", `${seen}/${all}`);
          }))))));
  }

  renderCaptures(positions) {
    if (!positions.length) return null;
    const latest = [...positions].reverse();
    return h("section", { class: "captures", "aria-labelledby": "captures-title" },
      h("h3", { id: "captures-title" }, "Captures"),
      latest.map((position) => renderCapture(position)));
  }
}

function uniqueSerials(positions) {
  return [...new Set(positions.flatMap((p) => p.cameras.map((c) => c.serial)))];
}

function countByHeight(positions) {
  const counts = new Map();
  for (const position of positions) counts.set(position.height, (counts.get(position.height) || 0) + 1);
  return counts;
}

/** One capture: a summary line that says who missed and why, and the per-camera table. */
export function renderCapture(position) {
  const missed = position.cameras.filter((c) => !c.ok);
  const checking = position.cameras.some((c) => c.checking);
  const partial = position.cameras.filter((c) => c.ok && !c.checking && !observed(c));
  const seen = position.cameras.filter(observed).length;
  const summary = (checking ? `${position.name}: checking the cube's faces…`
    : `${position.name}: ${seen} of ${position.cameras.length} cameras saw the cube's 3 faces`)
    + (missed.length ? ` · missed: ${missed.map((c) => c.serial).join(", ")}` : "")
    + (partial.length ? ` · partial: ${partial.map((c) => c.serial).join(", ")}` : "");
  // open when something went wrong: a capture every camera saw needs no more than its summary line
  return h("details", { class: `capture ${missed.length ? "capture-missed" : ""}`, open: missed.length + partial.length > 0,
    "data-position": position.name },
    h("summary", {}, summary),
    missed.length
      ? h("ul", { class: "missed" }, missed.map((c) => h("li", { title: c.error || "" }, h("strong", {}, c.serial),
        `: ${shortPaths(c.error) || "no recording"}`)))
      : null,
    h("table", {},
      h("thead", {}, h("tr", {}, ["Camera", "Result", "Frames", "Depth fill", "Note"].map((t) => h("th", { scope: "col" }, t)))),
      h("tbody", {}, position.cameras.map((c) => h("tr", { class: c.ok ? (observed(c) ? "" : "row-partial") : "row-missed" },
        h("th", { scope: "row" }, c.serial),
        h("td", {}, !c.ok ? "✕ missed" : c.checking ? "… checking" : c.three_faces ? "✓ 3 faces"
          : c.cube_seen ? "◐ part of cube" : "○ no cube"),
        h("td", {}, c.frames_kept ?? "—"),
        h("td", {}, typeof c.depth_fill_rate === "number" ? `${fmt(100 * c.depth_fill_rate, 0)} %` : "—"),
        h("td", { class: "note" }, shortPaths(c.error || c.note || "")))))));
}
