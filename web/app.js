// The operator page: sign-in, views (booth & capture, calibration, history), live events.
// Without a token nothing but the sign-in form is shown and nothing is asked of the API.

import { ApiError, allows, api, authEvents, clearToken, getToken, optional, setToken, whoami } from "./api.js";
import { BoothView } from "./booth.js";
import { announce } from "./dom.js";
import { followEvents } from "./events.js";
import { HealthPanel } from "./health.js";
import { HistoryPanel } from "./history.js";
import { JobPanel } from "./job.js";
import { ResultPanel } from "./result.js";
import { SessionPanel } from "./session.js";

const VIEWS = ["booth", "calibration", "history", "health"];
const READER_HEALTH_MS = 10000; // readers get no event stream: the current version is polled
const BOOTH_NAMES = { live: "Live booth", playback: "Recorded booth (playback)", virtual: "Virtual booth" };
const $ = (id) => document.getElementById(id);

class App {
  constructor() {
    this.role = null;
    this.eventsOpen = false;
    this.current = null;
    this.boothKind = "";
    this.routes = null; // Promise of the set of route templates the service has
    this.controller = null;
    this.healthTimer = null;
    this.shownVersion = false;
  }

  get canOperate() {
    return allows(this.role, "operator");
  }

  async start() {
    $("signin-form").addEventListener("submit", (event) => this.signIn(event));
    $("sign-out").addEventListener("click", () => this.signOut(""));
    authEvents.addEventListener("unauthorized", () => {
      if (this.role) this.signOut("The token was refused (revoked or wrong): sign in again.");
    });
    window.addEventListener("hashchange", () => this.route());
    document.addEventListener("visibilitychange", () => this.updateActive());
    const token = getToken();
    if (!token) {
      this.showSignIn("");
      return;
    }
    try {
      await this.enter(await whoami(token));
    } catch (error) {
      if (error instanceof ApiError && error.status === 401) clearToken();
      this.showSignIn(error instanceof ApiError && error.status === 401
        ? "The saved token was refused: sign in again." : `Cannot reach the service: ${error.message}`);
    }
  }

  showSignIn(message) {
    $("signin").hidden = false;
    for (const id of ["views-nav", "topbar-status", "topbar-user"]) $(id).hidden = true;
    for (const view of VIEWS) $(`view-${view}`).hidden = true;
    $("signin-error").textContent = message;
    $("signin-token").value = "";
    $("signin-token").focus();
  }

  async signIn(event) {
    event.preventDefault();
    const input = $("signin-token");
    const token = input.value.trim();
    const error = $("signin-error");
    if (!token) {
      error.textContent = "Enter a token.";
      input.focus();
      return;
    }
    error.textContent = "";
    const button = event.target.querySelector("button[type=submit]");
    button.disabled = true;
    try {
      const who = await whoami(token);
      setToken(token);
      input.value = "";
      await this.enter(who);
    } catch (failure) {
      error.textContent = failure instanceof ApiError && failure.status === 401
        ? "This token is unknown or revoked." : `Cannot sign in: ${failure.message}`;
      input.focus();
    } finally {
      button.disabled = false;
    }
  }

  async enter(who) {
    this.role = who.role;
    document.body.dataset.role = who.role;
    $("signin").hidden = true;
    $("views-nav").hidden = false;
    $("topbar-status").hidden = false;
    $("topbar-user").hidden = false;
    $("role-badge").textContent = this.canOperate ? `${who.role}` : `${who.role} (view only)`;
    this.controller = new AbortController();
    this.booth = new BoothView(this, $("booth-grid"), $("booth-notice"));
    this.session = new SessionPanel(this, $("session-body"));
    this.job = new JobPanel(this, $("job-panel"));
    this.result = new ResultPanel(this, $("result-panel"));
    this.history = new HistoryPanel(this, $("history-panel"));
    this.health = new HealthPanel(this, $("health-panel"));
    if (!location.hash) history.replaceState(null, "", this.canOperate ? "#booth" : "#calibration");
    // the booth (camera list, then previews) first; the rest beside it
    const booth = this.booth.load();
    await this.refreshHealth();
    this.route();
    if (this.canOperate) {
      this.followEvents();
    } else {
      $("events-state").hidden = true;
      this.healthTimer = setInterval(() => this.refreshHealth(), READER_HEALTH_MS);
    }
    const { session, job, controller } = this;
    await booth;
    if (controller.signal.aborted) return; // signed out meanwhile
    await session.load();
    session.publishLatest();
    if (this.canOperate && !controller.signal.aborted) await job.restore();
    announce(`Signed in as ${who.role}`);
  }

  signOut(message) {
    this.controller?.abort();
    clearInterval(this.healthTimer);
    for (const part of [this.booth, this.job, this.result, this.history, this.health]) part?.destroy();
    $("session-body").replaceChildren();
    this.booth = this.session = this.job = this.result = this.history = this.health = null;
    this.role = null;
    this.shownVersion = false;
    delete document.body.dataset.role;
    clearToken();
    for (const key of Object.keys(sessionStorage)) if (key.startsWith("booth.")) sessionStorage.removeItem(key);
    history.replaceState(null, "", location.pathname);
    this.showSignIn(message);
  }

  followEvents() {
    const badge = $("events-state");
    badge.hidden = false;
    const labels = { open: "live", reconnecting: "reconnecting…", closed: "offline", forbidden: "no live updates" };
    followEvents({
      signal: this.controller.signal,
      onState: (state) => {
        this.eventsOpen = state === "open";
        badge.textContent = labels[state] || state;
        badge.dataset.state = state;
      },
      onEvent: (event) => this.onEvent(event),
    });
  }

  onEvent(event) {
    this.session?.onEvent(event);
    this.job?.onEvent(event);
    if (event.kind === "version") {
      this.refreshHealth();
      if (this.view === "history") this.history.load();
    } else if (event.kind === "nightly" && this.view === "history") {
      this.history.load();
    }
  }

  route() {
    if (!this.role) return;
    const wanted = location.hash.replace(/^#/, "");
    this.view = VIEWS.includes(wanted) ? wanted : this.canOperate ? "booth" : "calibration";
    for (const view of VIEWS) $(`view-${view}`).hidden = view !== this.view;
    for (const link of document.querySelectorAll("#views-nav a")) {
      if (link.dataset.view === this.view) link.setAttribute("aria-current", "page");
      else link.removeAttribute("aria-current");
    }
    document.title = `${$(`view-${this.view}`).querySelector("h2").textContent} · Booth calibration`;
    if (this.view === "history") this.history.load();
    if (this.view === "health") this.health.show();
    if (this.view === "calibration" && !this.shownVersion && !this.job.running) {
      this.shownVersion = true;
      this.result.showCurrent();
    }
    this.updateActive();
  }

  navigate(view) {
    if (location.hash === `#${view}`) this.route();
    else location.hash = view;
  }

  updateActive() {
    this.booth?.setActive(this.view === "booth" && document.visibilityState === "visible");
  }

  async refreshHealth() {
    try {
      const health = await api("/api/health");
      this.current = health.current_version;
      this.boothKind = health.booth;
      $("booth-kind").textContent = BOOTH_NAMES[health.booth] || health.booth;
      $("current-version").textContent = health.current_version === null
        ? "no calibration yet" : `in use: v${health.current_version}`;
    } catch {
      // the header keeps the last known state
    }
  }

  async currentVersion() {
    await this.refreshHealth();
    return this.current;
  }

  /**
   * A route the page uses when the service has it: the service's OpenAPI document (no token needed)
   * says which routes exist, so a missing one is never asked for (no 404s in the console or logs).
   */
  async optionalRoute(template, path) {
    this.routes ??= fetch("/openapi.json", { cache: "no-store", credentials: "omit" })
      .then((response) => (response.ok ? response.json() : { paths: {} }))
      .then((spec) => new Set(Object.keys(spec.paths || {})))
      .catch(() => new Set());
    if (!(await this.routes).has(template)) return null;
    try {
      return await optional(path);
    } catch {
      return null;
    }
  }

  boothInfo() {
    return this.optionalRoute("/api/booth", "/api/booth");
  }

  jobRunning() {
    return Boolean(this.job?.running);
  }

  jobStarted(jobId, baseline) {
    this.shownVersion = true;
    this.result.destroy();
    this.navigate("calibration");
    this.job.track(jobId, baseline).then(() => this.session.render());
  }

  jobEnded(job, baseline) {
    this.session?.render();
    if (job.status === "succeeded" && job.version !== null && job.version !== undefined) {
      this.shownVersion = true;
      this.result.show(job.version, baseline);
    } else if (!this.shownVersion) {
      this.shownVersion = true;
      this.result.showCurrent();
    }
  }

  showVersion(version) {
    this.shownVersion = true;
    this.navigate("calibration");
    this.result.show(version, null);
  }
}

new App().start();
