// History: every stored version (date, method, source, quality), the diff between two, activate
// (rollback), and the nightly runs with what each decided.

import { ApiError, api, post } from "./api.js";
import { announce, fmt, h, replace, svg, when } from "./dom.js";
import { DownloadsSection } from "./downloads.js";

const QUALITY_VERSIONS = 20; // the newest versions whose documents are read for the quality column

/** One line on a version's quality: cameras calibrated, verdicts, worst residual. */
export function quality(document) {
  const cameras = document.cameras || [];
  const uncalibrated = (document.uncalibrated || []).length;
  const worstMm = Math.max(...cameras.map((c) => c.residual_mm ?? 0));
  const worstDeg = Math.max(...cameras.map((c) => c.residual_deg ?? 0));
  const bad = cameras.filter((c) => c.verdict === "weak" || c.verdict === "failed").length + uncalibrated;
  return `${cameras.length} of ${cameras.length + uncalibrated} cameras · worst residual ${fmt(worstMm, 2)} mm / `
    + `${fmt(worstDeg, 3)}°${bad ? ` · ${bad} weak or failed` : ""}`;
}

const DRIFT_NIGHTS = 14; // the newest nights that measured drift, shown per camera as a trend

/** Each camera's drift on the nights that measured it (oldest first), and the newest thresholds. */
export function driftByCamera(runs) {
  const measured = runs.filter((r) => (r.details?.drift || []).length)
    .sort((a, b) => a.started_at.localeCompare(b.started_at)).slice(-DRIFT_NIGHTS);
  const cameras = new Map();
  for (const run of measured) {
    for (const d of run.details.drift) {
      if (!cameras.has(d.serial)) cameras.set(d.serial, []);
      cameras.get(d.serial).push({ slot: run.slot, mm: d.mm, deg: d.deg, note: d.note });
    }
  }
  const thresholds = measured.length ? measured[measured.length - 1].details.thresholds || {} : {};
  return { nights: measured.map((r) => r.slot), cameras, thresholds };
}

/** A small line of a camera's drift (mm) over the nights, the threshold dashed. */
function trend(points, thresholdMm) {
  const width = 140;
  const height = 32;
  const values = points.map((p) => p.mm).filter((v) => typeof v === "number");
  const top = Math.max(thresholdMm || 0, ...values, 0.001);
  const x = (i) => (points.length > 1 ? (i * width) / (points.length - 1) : width / 2);
  const y = (v) => height - (v / top) * (height - 2) - 1;
  const line = points.map((p, i) => (typeof p.mm === "number" ? `${x(i).toFixed(1)},${y(p.mm).toFixed(1)}` : null))
    .filter(Boolean).join(" ");
  const label = `drift over ${points.length} nights: ${points.map((p) => fmt(p.mm, 2)).join(", ")} mm`;
  return svg("svg", { viewBox: `0 0 ${width} ${height}`, class: "drift-trend", role: "img", "aria-label": label },
    thresholdMm ? svg("line", { x1: 0, x2: width, y1: y(thresholdMm), y2: y(thresholdMm), class: "drift-threshold" }) : "",
    svg("polyline", { points: line, class: "drift-line" }),
    ...points.map((p, i) => (typeof p.mm === "number"
      ? svg("circle", { cx: x(i), cy: y(p.mm), r: 2, class: p.mm > (thresholdMm || Infinity) ? "drift-over" : "drift-point" })
      : "")));
}

/** The drift table: per camera the last night's drift (mm, deg) and its trend across nights. */
function renderDrift(runs) {
  const { nights, cameras, thresholds } = driftByCamera(runs);
  if (!nights.length) return null;
  const over = (p) => p && ((p.mm ?? 0) > (thresholds.mm ?? Infinity) || (p.deg ?? 0) > (thresholds.deg ?? Infinity));
  return h("div", { id: "drift" },
    h("h4", {}, `Drift per camera, last ${nights.length} ${nights.length === 1 ? "night" : "nights"}`
      + (thresholds.mm ? ` (recalibrates beyond ${fmt(thresholds.mm, 1)} mm or ${fmt(thresholds.deg, 2)}°)` : "")),
    h("div", { class: "table-scroll" }, h("table", { id: "drift-table" },
      h("thead", {}, h("tr", {}, ["Camera", "Last night (mm)", "(°)", "Trend"].map((t) => h("th", { scope: "col" }, t)))),
      h("tbody", {}, [...cameras].map(([serial, points]) => {
        const last = points[points.length - 1];
        return h("tr", { dataset: { serial }, class: over(last) ? "drifted" : null },
          h("th", { scope: "row" }, serial), h("td", {}, fmt(last.mm, 2)), h("td", {}, fmt(last.deg, 3)),
          h("td", { title: last.note || null }, trend(points, thresholds.mm)));
      })))));
}

export class HistoryPanel {
  constructor(app, root) {
    this.app = app;
    this.root = root;
    this.versions = [];
    this.nightly = null; // null: not loaded; {forbidden} when the token may not see them
    this.diff = null;
    this.a = null;
    this.b = null;
    this.message = "";
    this.error = "";
    this.quality = new Map(); // version -> quality line (documents never change)
  }

  async loadQuality() {
    const wanted = this.versions.slice(0, QUALITY_VERSIONS).filter((v) => !this.quality.has(v.version));
    await Promise.all(wanted.map(async (v) => {
      try {
        this.quality.set(v.version, quality(await api(`/api/extrinsics/${v.version}`)));
      } catch {
        this.quality.set(v.version, "—");
      }
    }));
  }

  async load() {
    try {
      this.versions = (await api("/api/extrinsics/history")).data;
    } catch (error) {
      replace(this.root, h("p", { class: "error", role: "alert" }, `The history cannot be loaded: ${error.message}`));
      return;
    }
    try {
      this.nightly = { runs: (await api("/api/nightly")).data };
    } catch (error) {
      this.nightly = { error: error instanceof ApiError && error.status === 403
        ? "Nightly runs are visible with an operator token." : error.message };
    }
    await this.loadQuality();
    if (this.versions.length >= 2 && this.a === null) {
      this.b = this.versions[0].version;
      this.a = (this.versions.find((v) => v.current && v.version !== this.b) || this.versions[1]).version;
    }
    this.render();
  }

  async compare() {
    this.error = "";
    try {
      this.diff = await api(`/api/extrinsics/diff?a=${this.a}&b=${this.b}`);
    } catch (error) {
      this.diff = null;
      this.error = `The versions cannot be compared: ${error.message}`;
    }
    this.render();
    this.root.querySelector("#diff-result")?.focus();
  }

  async activate(version) {
    this.error = "";
    try {
      await post(`/api/extrinsics/${version}/activate`);
      this.message = `Version ${version} is now the calibration in use.`;
      announce(this.message);
      await this.app.refreshHealth();
    } catch (error) {
      this.error = `Version ${version} could not be activated: ${error.message}`;
    }
    await this.load();
  }

  render() {
    replace(this.root,
      this.message ? h("p", { class: "message", id: "history-message" }, this.message) : null,
      this.error ? h("p", { class: "error", role: "alert" }, this.error) : null,
      this.renderVersions(),
      this.renderDownloads(),
      this.renderDiff(),
      this.renderNightly());
  }

  renderVersions() {
    if (!this.versions.length) {
      return h("p", { class: "notice", id: "no-versions" }, "No calibration has been stored yet.");
    }
    const operator = this.app.canOperate;
    return h("section", { "aria-labelledby": "versions-title" },
      h("h3", { id: "versions-title" }, "Versions"),
      h("div", { class: "table-scroll" }, h("table", { id: "versions" },
        h("thead", {}, h("tr", {}, ["Version", "Made", "Method", "Source", "Quality", "Quality gate", "In use", ""].map(
          (t) => h("th", { scope: "col" }, t)))),
        h("tbody", {}, this.versions.map((v) => h("tr", { "data-version": v.version, class: v.current ? "current" : "" },
          h("th", { scope: "row" }, `v${v.version}`),
          h("td", {}, when(v.created_at)),
          h("td", {}, v.method),
          h("td", {}, [v.origin, v.session_id ? `session ${v.session_id}` : "", v.job_id ? `job ${v.job_id}` : ""]
            .filter(Boolean).join(" · ")),
          h("td", {}, this.quality.get(v.version) || "—"),
          h("td", {}, v.gate_passed ? "✓ passed" : `✕ ${v.gate_reasons.join("; ") || "failed"}`),
          h("td", {}, v.current ? h("span", { class: "badge badge-current" }, "current") : ""),
          h("td", {}, h("div", { class: "actions" },
            h("button", { type: "button", class: "button-quiet", onclick: () => this.app.showVersion(v.version) },
              "View"),
            operator && !v.current
              ? h("button", { type: "button", class: "button-quiet", "data-activate": v.version,
                onclick: () => this.activate(v.version) }, `Activate v${v.version}`)
              : null))))))));
  }

  renderDownloads() {
    const current = this.versions.find((v) => v.current) || this.versions[0];
    if (!current) return null;
    this.downloads ??= new DownloadsSection(this.app.canOperate, (message, error) => {
      this.message = message;
      this.error = error;
      this.render();
    });
    this.downloadVersion ??= current.version;
    const chooser = h("select", { id: "downloads-version", onchange: (e) => {
      this.downloadVersion = Number(e.target.value);
      this.render();
    } }, this.versions.map((v) => h("option", { value: v.version, selected: v.version === this.downloadVersion },
      `v${v.version}${v.current ? " (in use)" : ""}`)));
    return this.downloads.render(this.downloadVersion,
      h("span", { class: "field" }, h("label", { for: "downloads-version" }, "Version"), chooser));
  }

  renderDiff() {
    if (this.versions.length < 2) return null;
    const choice = (id, label, value, set) => h("span", { class: "field" },
      h("label", { for: id }, label),
      h("select", { id, onchange: (e) => set(Number(e.target.value)) },
        this.versions.map((v) => h("option", { value: v.version, selected: v.version === value }, `v${v.version}`))));
    const rows = this.diff?.cameras || [];
    return h("section", { "aria-labelledby": "diff-title" },
      h("h3", { id: "diff-title" }, "Compare two versions"),
      h("div", { class: "calibrate-row" },
        choice("diff-a", "From", this.a, (v) => { this.a = v; }),
        choice("diff-b", "To", this.b, (v) => { this.b = v; }),
        h("button", { type: "button", id: "diff-run", onclick: () => this.compare() }, "Compare")),
      this.diff
        ? h("div", { id: "diff-result", tabindex: -1 },
          h("p", {}, `Per-camera change from v${this.diff.a} to v${this.diff.b}, in the reference camera's frame.`),
          h("div", { class: "table-scroll" }, h("table", { id: "diff" },
            h("thead", {}, h("tr", {}, ["Camera", "Moved (mm)", "Turned (°)"].map((t) => h("th", { scope: "col" }, t)))),
            h("tbody", {}, rows.map((c) => h("tr", {},
              h("th", { scope: "row" }, c.serial), h("td", {}, fmt(c.translation_mm, 2)), h("td", {}, fmt(c.rotation_deg, 3))))))),
          this.diff.only_in_a.length ? h("p", {}, `Only in v${this.diff.a}: ${this.diff.only_in_a.join(", ")}`) : null,
          this.diff.only_in_b.length ? h("p", {}, `Only in v${this.diff.b}: ${this.diff.only_in_b.join(", ")}`) : null)
        : null);
  }

  renderNightly() {
    const title = h("h3", { id: "nightly-title" }, "Nightly runs");
    if (!this.nightly) return null;
    if (this.nightly.error) {
      return h("section", { "aria-labelledby": "nightly-title" }, title, h("p", { class: "hint" }, this.nightly.error));
    }
    const runs = this.nightly.runs;
    return h("section", { "aria-labelledby": "nightly-title" }, title,
      runs.length
        ? h("div", { class: "table-scroll" }, h("table", { id: "nightly" },
          h("thead", {}, h("tr", {}, ["Night", "Status", "Decision", "Why", "Version"].map((t) => h("th", { scope: "col" }, t)))),
          h("tbody", {}, runs.map((r) => h("tr", {},
            h("th", { scope: "row" }, r.slot), h("td", {}, r.status), h("td", {}, r.action), h("td", {}, r.reason),
            h("td", {}, r.version ? `v${r.version}` : "—"))))))
        : h("p", { class: "hint" }, "No nightly run yet."),
      renderDrift(runs));
  }

  destroy() {
    replace(this.root);
  }
}
