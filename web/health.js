// Booth health: `booth doctor` on the page. One check watches every camera's stream for a few seconds
// (GET /api/doctor, operator role) and lists what it found, worst first, each with its fix; then a row
// per camera (link and host, firmware, frame rate, drops, temperature, depth) and per host (bandwidth,
// clock offset). A check runs when the view is first opened and again on request, never on a timer:
// each one takes the cameras' time.

import { ApiError, api } from "./api.js";
import { announce, fmt, h, place, replace, when } from "./dom.js";

const VERDICTS = {
  ok: { symbol: "✓", text: "Healthy", pill: "pill-ok" },
  warn: { symbol: "!", text: "Needs a look", pill: "pill-weak" },
  fail: { symbol: "✕", text: "Needs fixing", pill: "pill-failed" },
};
const RANK = { fail: 0, warn: 1, ok: 2 };

/** A verdict as a pill with its symbol and word (never colour alone). */
export function verdictPill(verdict) {
  const v = VERDICTS[verdict] || VERDICTS.warn;
  return h("span", { class: `pill ${v.pill}`, dataset: { verdict } }, `${v.symbol} ${v.text}`);
}

/** Every finding of a report with whom it is about, worst first. */
export function findings(report) {
  const all = [
    ...report.findings.map((f) => ({ ...f, subject: "Booth" })),
    ...report.cameras.flatMap((c) => c.findings.map((f) => ({
      ...f, subject: `Camera ${c.serial}`, where: place(c.row, c.col),
    }))),
    ...report.hosts.flatMap((host) => host.findings.map((f) => ({ ...f, subject: `Host ${host.name}` }))),
  ];
  return all.sort((a, b) => RANK[a.severity] - RANK[b.severity]);
}

function percent(value) {
  return typeof value === "number" ? `${Math.round(value * 100)} %` : "—";
}

export class HealthPanel {
  constructor(app, root) {
    this.app = app;
    this.root = root;
    this.report = null;
    this.error = "";
    this.running = false;
    this.checked = false;
  }

  /** Run the first check when the view is first shown. */
  show() {
    if (!this.checked && this.app.canOperate) this.check();
    else this.render();
  }

  async check() {
    if (this.running) return;
    this.running = true;
    this.checked = true;
    this.error = "";
    this.render();
    try {
      this.report = await api("/api/doctor", { signal: this.app.controller?.signal });
      announce(`Booth health: ${VERDICTS[this.report.verdict]?.text || this.report.verdict}`);
    } catch (error) {
      if (error.name === "AbortError") return;
      this.error = error instanceof ApiError && error.status === 403
        ? "Booth health needs an operator token." : `The check failed: ${error.message}`;
    } finally {
      this.running = false;
      this.render();
    }
  }

  render() {
    if (!this.app.canOperate) {
      replace(this.root, h("p", { class: "notice" }, "Booth health is visible with an operator token."));
      return;
    }
    const button = h("button", { type: "button", class: "button-primary", id: "health-check",
      disabled: this.running, onclick: () => this.check() },
    this.running ? "Checking…" : this.report ? "Check again" : "Check the booth");
    const head = h("div", { class: "button-row" }, button,
      this.running ? h("span", { class: "hint", role: "status" }, "Watching every camera's stream for a few seconds…")
        : null);
    const parts = [h("p", { class: "hint" }, "The RealSense Viewer's and Depth Quality Tool's checks for every "
      + "camera at once: link, firmware, frame rate, drops, temperature, depth; and each camera host's bandwidth "
      + "and clock. Nothing is started or stopped for it."), head];
    if (this.error) parts.push(h("p", { class: "error", role: "alert" }, this.error));
    if (this.report) parts.push(this.renderReport(this.report));
    replace(this.root, ...parts);
  }

  renderReport(report) {
    const list = findings(report);
    const problems = list.filter((f) => f.severity !== "ok");
    const summary = h("div", { class: `verdict ${report.verdict === "ok" ? "verdict-good" : "verdict-bad"}`,
      id: "health-verdict" },
    h("p", { class: "verdict-headline" }, verdictPill(report.verdict), " ",
      report.verdict === "ok" ? "Every camera streams as asked." : `${problems.length} finding(s) to look at.`),
    h("p", { class: "hint" }, `Checked ${when(report.created_at)}; streams watched ${fmt(report.window_s, 1)} s`
      + ` (${report.backend} booth).`));
    const items = problems.map((f) => h("li", { class: `finding finding-${f.severity}` },
      verdictPill(f.severity), " ", h("strong", {}, f.subject), f.where ? ` (${f.where})` : "", `: ${f.check}: `,
      f.detail, f.fix ? h("div", { class: "fix" }, h("span", { class: "visually-hidden" }, "Fix: "), `→ ${f.fix}`)
        : null));
    return h("div", { id: "health-report" }, summary,
      items.length ? h("section", { "aria-labelledby": "health-findings-title" },
        h("h3", { id: "health-findings-title" }, "Findings"), h("ul", { class: "findings", id: "health-findings" }, items))
        : null,
      this.renderCameras(report.cameras), report.hosts.length ? this.renderHosts(report.hosts) : null);
  }

  renderCameras(cameras) {
    const rows = cameras.map((c) => h("tr", { dataset: { serial: c.serial, verdict: c.verdict },
      class: c.verdict === "ok" ? "" : `verdict-row-${c.verdict === "fail" ? "failed" : "weak"}` },
    h("th", { scope: "row" }, c.serial), h("td", {}, place(c.row, c.col)),
    h("td", {}, c.host ? `${c.link} · ${c.host}` : c.link || "—"), h("td", {}, c.firmware || "—"),
    h("td", {}, c.depth_size ? `${c.depth_size} / ${c.color_size || "no colour"}` : "—"),
    h("td", {}, fmt(c.fps, 1)), h("td", {}, String(c.dropped_frames)), h("td", {}, fmt(c.temperature_c, 1)),
    h("td", {}, percent(c.fill_rate)), h("td", {}, c.surface ? `${fmt(c.surface.subpixel_rms_px, 2)} px` : "—"),
    h("td", {}, verdictPill(c.verdict))));
    return h("section", { "aria-labelledby": "health-cameras-title" },
      h("h3", { id: "health-cameras-title" }, "Cameras"),
      h("div", { class: "table-scroll" }, h("table", { id: "health-cameras" },
        h("thead", {}, h("tr", {}, ...["Camera", "Place", "Link", "Firmware", "Depth / colour", "fps", "Dropped",
          "°C", "Fill", "Flatness", "Verdict"].map((t) => h("th", { scope: "col" }, t)))),
        h("tbody", {}, rows))));
  }

  renderHosts(hosts) {
    const rows = hosts.map((host) => h("tr", { dataset: { host: host.name, verdict: host.verdict } },
      h("th", { scope: "row" }, host.name), h("td", {}, host.link), h("td", {}, String(host.cameras.length)),
      h("td", {}, `${fmt(host.in_use_mb_s, 0)} / ${fmt(host.planned_mb_s, 0)} / ${fmt(host.budget_mb_s, 0)}`),
      h("td", {}, host.clock_offset_ms === null ? "—" : `${fmt(host.clock_offset_ms, 1)} ms`),
      h("td", {}, verdictPill(host.verdict))));
    return h("section", { "aria-labelledby": "health-hosts-title" },
      h("h3", { id: "health-hosts-title" }, "Hosts"),
      h("div", { class: "table-scroll" }, h("table", { id: "health-hosts" },
        h("thead", {}, h("tr", {}, ...["Host", "Link", "Cameras", "MB/s used / planned / link", "Clock offset",
          "Verdict"].map((t) => h("th", { scope: "col" }, t)))),
        h("tbody", {}, rows))));
  }

  destroy() {
    replace(this.root);
  }
}
