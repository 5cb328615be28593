// The result of a calibration: per-camera verdicts with residuals, uncertainty and depth scale,
// the paper's Table 1, point-to-model distance histograms (when the service provides them), a 3D
// view of the poses, the per-camera change against the current calibration, and publish / keep.

import { api, optional, post } from "./api.js";
import { announce, fmt, h, place, replace, svg, when } from "./dom.js";
import { PoseView } from "./viewer3d.js";

const VERDICTS = {
  ok: { symbol: "✓", text: "ok" },
  weak: { symbol: "◐", text: "weak" },
  failed: { symbol: "✕", text: "failed" },
  unchecked: { symbol: "•", text: "not checked" },
};
const METRIC_COLUMNS = [
  ["position_error_mm", "Position error (mm)", 2],
  ["angle_error_deg", "Angle error (°)", 3],
  ["edge_error_mm", "Edge error (mm)", 2],
  ["plane_angle_error_deg", "Plane angle error (°)", 3],
];

function verdictOf(camera) {
  return VERDICTS[camera.verdict] ? camera.verdict : "unchecked";
}

function byPosition(a, b) {
  return (a.row || 99) - (b.row || 99) || (a.col || 99) - (b.col || 99) || a.serial.localeCompare(b.serial);
}

/** One camera's histogram of point-to-model distances as a small bar chart. */
export function histogram(camera, edges) {
  const counts = camera.counts || [];
  const max = Math.max(1, ...counts);
  const width = 160;
  const height = 56;
  const bar = width / Math.max(1, counts.length);
  const top = edges.length ? edges[edges.length - 1] : null;
  const title = `${camera.serial}: point-to-model distances`
    + (camera.median_mm !== undefined ? `, median ${fmt(camera.median_mm, 2)} mm` : "")
    + (camera.p95_mm !== undefined ? `, 95 % below ${fmt(camera.p95_mm, 2)} mm` : "");
  const chart = svg("svg", { viewBox: `0 0 ${width} ${height + 14}`, role: "img", "aria-label": title, class: "histogram" },
    ...counts.map((count, i) => svg("rect", {
      x: i * bar + 0.5, y: height - (height * count) / max, width: Math.max(1, bar - 1),
      height: (height * count) / max, class: "histogram-bar",
    })),
    svg("text", { x: 0, y: height + 12, class: "histogram-axis" }, `${fmt(edges[0] ?? 0, 1)}`),
    svg("text", { x: width, y: height + 12, class: "histogram-axis", "text-anchor": "end" }, `${fmt(top, 1)}+ mm`));
  return h("figure", { class: "histogram-figure" }, chart,
    h("figcaption", {}, camera.serial, camera.median_mm !== undefined ? ` · median ${fmt(camera.median_mm, 2)} mm` : ""));
}

/** A cloud from the service: {positions: [x, y, z, ...], colours: [r, g, b, ...]} in the reference frame. */
function toCloud(data) {
  if (!data || !Array.isArray(data.positions) || !data.positions.length) return null;
  return {
    positions: Float32Array.from(data.positions.flat ? data.positions.flat() : data.positions),
    colours: Array.isArray(data.colours) && data.colours.length
      ? Uint8Array.from(data.colours.flat ? data.colours.flat() : data.colours) : null,
  };
}

export class ResultPanel {
  constructor(app, root) {
    this.app = app;
    this.root = root;
    this.view = null;
    this.version = null;
    this.decision = "";
    this.error = "";
  }

  /** Show the current calibration (nothing to compare with), or say that there is none yet. */
  async showCurrent() {
    const ticket = (this.ticket = (this.ticket || 0) + 1);
    const current = await this.app.currentVersion();
    if (ticket !== this.ticket) return;
    if (current === null) {
      replace(this.root, h("p", { class: "notice", id: "no-calibration" },
        "No calibration has been published yet. Capture the cube at a few heights in Booth & capture, then calibrate."));
      return;
    }
    await this.show(current, null);
  }

  /** Show version `version`, compared with `baseline` (or with the current version if different). */
  async show(version, baseline) {
    const ticket = (this.ticket = (this.ticket || 0) + 1); // a later show() wins over an earlier one
    this.version = version;
    this.baseline = baseline;
    this.decision = "";
    this.error = "";
    replace(this.root, h("p", { class: "hint" }, `Loading version ${version}…`));
    try {
      await this.load();
    } catch (error) {
      if (ticket === this.ticket) {
        replace(this.root, h("p", { class: "error", role: "alert" }, `Version ${version} cannot be shown: ${error.message}`));
      }
      return;
    }
    if (ticket === this.ticket) this.render();
  }

  async load() {
    const version = this.version;
    const [document, report, history] = await Promise.all([
      api(`/api/extrinsics/${version}`),
      optional(`/api/calibrations/${version}/report`),
      api("/api/extrinsics/history"),
    ]);
    this.document = document;
    this.report = report;
    this.history = history.data;
    this.record = this.history.find((r) => r.version === version) || null;
    const current = this.history.find((r) => r.current)?.version ?? null;
    this.current = current;
    const candidates = [this.baseline, current].filter((v) => v !== null && v !== undefined && v !== version);
    this.compareTo = candidates.length ? candidates[0] : null;
    const [diff, other, residuals, cloud] = await Promise.all([
      this.compareTo !== null ? api(`/api/extrinsics/diff?a=${this.compareTo}&b=${version}`) : null,
      this.compareTo !== null ? api(`/api/extrinsics/${this.compareTo}`) : null,
      this.app.optionalRoute("/api/calibrations/{version}/residuals", `/api/calibrations/${version}/residuals`),
      this.app.optionalRoute("/api/calibrations/{version}/cloud", `/api/calibrations/${version}/cloud`),
    ]);
    this.diff = diff;
    this.other = other;
    this.residuals = residuals;
    this.cloud = cloud;
  }

  async activate(version, why) {
    this.error = "";
    try {
      await post(`/api/extrinsics/${version}/activate`);
      this.decision = why;
      announce(why);
      await this.app.refreshHealth();
      await this.load();
    } catch (error) {
      this.error = `Version ${version} could not be activated: ${error.message}`;
    }
    this.render();
  }

  keep() {
    this.decision = `Kept version ${this.current} in use; version ${this.version} stays stored (History can activate it later).`;
    announce(this.decision);
    this.render();
  }

  rows() {
    const cameras = this.document.cameras.map((c) => ({ ...c, calibrated: true }));
    const uncalibrated = (this.document.uncalibrated || this.report?.uncalibrated || []).map((u) => ({
      serial: u.serial, row: u.row, col: u.col, verdict: "failed", verdict_reason: u.reason, calibrated: false,
    }));
    return [...cameras, ...uncalibrated].sort(byPosition);
  }

  render() {
    this.view?.destroy();
    this.view = null;
    const rows = this.rows();
    const counts = { ok: 0, weak: 0, failed: 0, unchecked: 0 };
    for (const row of rows) counts[verdictOf(row)] += 1;
    const doc = this.document;
    replace(this.root, h("section", { class: "result", id: "result", "aria-labelledby": "result-title" },
      h("h3", { id: "result-title" }, `Version ${this.version}`,
        this.version === this.current ? h("span", { class: "badge badge-current" }, "current") : null),
      h("p", { class: "hint" }, `${doc.method} method · made ${when(doc.created_at)}`,
        doc.source?.session ? ` · session ${doc.source.session}` : "",
        doc.source?.positions ? ` · ${doc.source.positions} positions` : "",
        ` · reference camera ${doc.reference_camera}`),
      this.renderVerdict(rows, counts),
      this.renderDecision(counts),
      this.renderCameras(rows),
      this.renderMetrics(),
      this.renderHistograms(),
      this.renderView(),
      this.renderLeftOut()));
    this.startView();
  }

  renderVerdict(rows, counts) {
    const attention = rows.filter((r) => r.verdict === "failed" || r.verdict === "weak");
    const gate = this.report?.quality_gate || (this.record ? { passed: this.record.gate_passed, reasons: this.record.gate_reasons } : null);
    const bad = attention.length > 0 || (gate && !gate.passed);
    let headline;
    if (attention.length) {
      // the serials only: each camera's reason stands in its row of the table below
      headline = `${attention.length} camera${attention.length === 1 ? " needs" : "s need"} attention: `
        + attention.map((r) => `${r.serial} ${VERDICTS[r.verdict].text}`).join(", ")
        + ". The table below gives each one's reason and what to do.";
    } else if (counts.unchecked) {
      headline = `${rows.length} cameras calibrated. The ${this.document.method} method does not check cameras on `
        + "held-out positions: judge by the residuals and the change below.";
    } else {
      headline = `All ${rows.length} cameras calibrated and checked on held-out positions: ok.`;
    }
    const truth = this.report?.ground_truth;
    return h("div", { class: `verdict ${bad ? "verdict-bad" : "verdict-good"}`, id: "verdict", role: bad ? "alert" : null },
      h("p", { class: "verdict-headline" }, bad ? "⚠ " : "✓ ", headline),
      h("p", { class: "verdict-counts" },
        Object.entries(counts).filter(([, n]) => n).map(([kind, n]) => h("span", { class: `pill pill-${kind}` },
          `${VERDICTS[kind].symbol} ${n} ${VERDICTS[kind].text}`))),
      gate ? h("p", {}, gate.passed ? "Quality gate: passed." : `Quality gate: failed — ${gate.reasons.join("; ")}`) : null,
      truth ? h("p", { class: "hint" }, `Against the virtual booth's ground truth: worst camera ${fmt(truth.max_translation_mm, 1)} mm / `
        + `${fmt(truth.max_rotation_deg, 2)}°, mean ${fmt(truth.mean_translation_mm, 1)} mm / ${fmt(truth.mean_rotation_deg, 2)}°.`) : null);
  }

  renderDecision(counts) {
    const inUse = this.version === this.current;
    const reason = this.report?.publish_reason || "";
    const parts = [];
    if (inUse) {
      parts.push(h("p", { id: "decision-state" }, `Version ${this.version} is the calibration in use`,
        reason ? ` (${reason}).` : "."));
      if (this.app.canOperate && this.compareTo !== null) {
        parts.push(h("button", { type: "button", id: "revert", onclick: () => this.activate(this.compareTo,
          `Version ${this.compareTo} is in use again.`) }, `Go back to version ${this.compareTo}`));
      }
    } else {
      parts.push(h("p", { id: "decision-state" }, `Version ${this.version} is stored but not in use`,
        reason ? `: ${reason}.` : ".", this.current !== null ? ` Version ${this.current} is in use.` : ""));
      if (this.app.canOperate) {
        const risky = counts.failed > 0 || counts.weak > 0 || (this.record && !this.record.gate_passed);
        const confirm = risky ? h("input", { type: "checkbox", id: "confirm-risky" }) : null;
        const publish = h("button", { type: "button", class: "button-primary", id: "publish", disabled: risky,
          onclick: () => this.activate(this.version, `Version ${this.version} is now the calibration in use.`) },
        `Publish version ${this.version}`);
        confirm?.addEventListener("change", () => { publish.disabled = !confirm.checked; });
        if (risky) {
          parts.push(h("p", { class: "confirm" }, confirm, " ", h("label", { for: "confirm-risky" },
            "I have looked at the cameras marked weak or failed and the quality gate, and want to publish anyway.")));
        }
        parts.push(h("div", { class: "button-row" }, publish, this.current !== null
          ? h("button", { type: "button", id: "keep", onclick: () => this.keep() }, `Keep version ${this.current}`)
          : null));
      }
    }
    if (!this.app.canOperate) parts.push(h("p", { class: "hint" }, "Publishing needs an operator token."));
    if (this.decision) parts.push(h("p", { class: "message", id: "decision" }, this.decision));
    if (this.error) parts.push(h("p", { class: "error", role: "alert" }, this.error));
    return h("section", { class: "decision", "aria-labelledby": "decision-title" },
      h("h4", { id: "decision-title" }, "Publish"), parts);
  }

  renderCameras(rows) {
    const changes = new Map((this.diff?.cameras || []).map((c) => [c.serial, c]));
    const truth = new Map((this.report?.ground_truth?.cameras || []).map((c) => [c.serial, c]));
    const compare = this.compareTo;
    const headers = ["Camera", "Position", "Verdict", "Residual mm / °", "Held-out mm / °", "Predicted accuracy mm / °", "Uncertainty (1σ) mm / °",
      "Depth scale", "Observations"];
    if (compare !== null) headers.push(`Change vs version ${compare} mm / °`);
    if (truth.size) headers.push("Error vs truth mm / °");
    return h("section", { "aria-labelledby": "cameras-title" },
      h("h4", { id: "cameras-title" }, "Cameras"),
      h("div", { class: "table-scroll" }, h("table", { id: "camera-results" },
        h("thead", {}, h("tr", {}, headers.map((t) => h("th", { scope: "col" }, t)))),
        h("tbody", {}, rows.map((c) => {
          const verdict = verdictOf(c);
          const change = changes.get(c.serial);
          const gt = truth.get(c.serial);
          return h("tr", { class: `verdict-row-${verdict}`, "data-serial": c.serial },
            h("th", { scope: "row" }, c.serial, c.serial === this.document.reference_camera ? " (reference)" : ""),
            h("td", {}, place(c.row, c.col)),
            h("td", {}, h("span", { class: `pill pill-${verdict}` }, `${VERDICTS[verdict].symbol} ${VERDICTS[verdict].text}`),
              c.verdict_reason ? h("span", { class: "reason" }, ` ${c.verdict_reason}`) : null),
            h("td", {}, c.calibrated ? `${fmt(c.residual_mm, 2)} / ${fmt(c.residual_deg, 3)}` : "—"),
            h("td", {}, c.calibrated ? `${fmt(c.heldout_mm, 2)} / ${fmt(c.heldout_deg, 3)}` : "—"),
            h("td", {}, c.calibrated ? `${fmt(c.predicted_mm, 2)} / ${fmt(c.predicted_deg, 3)}` : "—"),
            h("td", {}, c.calibrated ? `${fmt(c.uncertainty_mm, 2)} / ${fmt(c.uncertainty_deg, 3)}` : "—"),
            h("td", {}, c.calibrated ? fmt(c.depth_scale, 4) : "—"),
            h("td", {}, c.calibrated ? String(c.observations) : "0"),
            compare !== null ? h("td", {}, change ? `${fmt(change.translation_mm, 1)} / ${fmt(change.rotation_deg, 2)}`
              : "not in both") : null,
            truth.size ? h("td", {}, gt ? `${fmt(gt.translation_mm, 1)} / ${fmt(gt.rotation_deg, 2)}` : "—") : null);
        })))));
  }

  renderMetrics() {
    const metrics = this.document.metrics || {};
    const groups = [
      ...Object.entries(metrics.per_row || {}).map(([name, m]) => [name, m]),
      ...Object.entries(metrics.inter_row || {}).map(([name, m]) => [name, m]),
      ...(metrics.total && Object.keys(metrics.total).length ? [["Total", metrics.total]] : []),
    ];
    if (!groups.length) return null;
    return h("section", { "aria-labelledby": "metrics-title" },
      h("h4", { id: "metrics-title" }, "Table 1 metrics (as in the paper)"),
      h("div", { class: "table-scroll" }, h("table", { id: "metrics" },
        h("thead", {}, h("tr", {}, h("th", { scope: "col" }, "Group"), h("th", { scope: "col" }, "Positions"),
          METRIC_COLUMNS.map(([, label]) => h("th", { scope: "col" }, label)))),
        h("tbody", {}, groups.map(([name, m]) => h("tr", { class: name === "Total" ? "total" : "" },
          h("th", { scope: "row" }, name), h("td", {}, m.positions ?? "—"),
          METRIC_COLUMNS.map(([key, , digits]) => h("td", {}, fmt(m[key], digits)))))))));
  }

  renderHistograms() {
    const data = this.residuals;
    const title = h("h4", { id: "histograms-title" }, "Point-to-model distances per camera");
    if (!data || !Array.isArray(data.cameras)) {
      return h("section", { "aria-labelledby": "histograms-title" }, title,
        h("p", { class: "hint", id: "histograms-missing" },
          "This service does not provide the distance histograms yet; the residuals above are per-camera RMS values."));
    }
    const edges = data.bin_edges_mm || [];
    return h("section", { "aria-labelledby": "histograms-title" }, title,
      h("div", { class: "histograms", id: "histograms" },
        [...data.cameras].sort(byPosition).map((c) => histogram(c, c.bin_edges_mm || edges))));
  }

  renderView() {
    const cloudNote = this.cloud ? "" : " The merged cube and scene cloud is not provided by this service yet.";
    const toggle = h("input", { type: "checkbox", id: "show-ghosts", checked: true });
    const canvas = h("canvas", { class: "pose-view", id: "pose-view", tabindex: 0, role: "img",
      "aria-label": `3D view of the camera poses of version ${this.version}. Arrow keys rotate, plus and minus zoom, 0 resets.` });
    this.canvas = canvas;
    this.ghostToggle = toggle;
    const button = (label, text, action) => h("button", { type: "button", class: "button-quiet", "aria-label": label, onclick: action }, text);
    return h("section", { "aria-labelledby": "view-title" },
      h("h4", { id: "view-title" }, "Camera poses in 3D"),
      h("p", { class: "hint" }, "Drag (or use the arrow keys) to orbit, scroll or +/− to zoom. Frusta point where each camera looks; "
        + "the small triangle marks the top of its image. Colours follow the verdict.", cloudNote),
      canvas,
      this.renderCloudLegend(),
      h("div", { class: "view-controls" },
        button("Rotate left", "⟲", () => this.view?.rotate(-Math.PI / 12, 0)),
        button("Rotate right", "⟳", () => this.view?.rotate(Math.PI / 12, 0)),
        button("Tilt up", "▲", () => this.view?.rotate(0, Math.PI / 24)),
        button("Tilt down", "▼", () => this.view?.rotate(0, -Math.PI / 24)),
        button("Zoom in", "+", () => this.view?.zoom(1 / 1.2)),
        button("Zoom out", "−", () => this.view?.zoom(1.2)),
        button("Reset view", "Reset", () => this.view?.reset()),
        this.other ? h("label", { class: "inline" }, toggle, ` Show version ${this.compareTo} in grey`) : null));
  }

  renderCloudLegend() {
    const cameras = this.cloud?.cameras;
    if (!Array.isArray(cameras) || !cameras.length) return null;
    // the cloud is coloured per camera, so a misaligned camera shows as a band of one colour
    return h("ul", { class: "cloud-legend", id: "cloud-legend", "aria-label": "Cloud colours per camera" },
      cameras.map((c) => {
        const swatch = h("span", { class: "swatch", "aria-hidden": "true" });
        swatch.style.background = `rgb(${c.colour.join(",")})`; // the CSP allows CSSOM styles, not style attributes
        return h("li", {}, swatch, c.serial);
      }));
  }

  startView() {
    if (!this.canvas) return;
    const scene = (doc) => doc.cameras.map((c) => ({
      serial: c.serial, row: c.row, col: c.col, T: c.T_reference_from_camera, verdict: verdictOf(c),
      reference: c.serial === doc.reference_camera, label: c.row && c.col ? `r${c.row}p${c.col}` : c.serial,
    }));
    this.view = new PoseView(this.canvas);
    this.view.setScene({
      cameras: scene(this.document),
      ghosts: this.other && this.other.reference_camera === this.document.reference_camera ? scene(this.other) : [],
      cloud: toCloud(this.cloud),
    });
    this.ghostToggle.addEventListener("change", () => this.view?.setGhostsVisible(this.ghostToggle.checked));
  }

  renderLeftOut() {
    const report = this.report;
    if (!report) return null;
    const rejected = report.rejected || [];
    const outliers = report.outliers || [];
    if (!rejected.length && !outliers.length) return null;
    return h("details", { class: "left-out" },
      h("summary", {}, `Observations left out: ${rejected.length} rejected, ${outliers.length} outliers`),
      h("ul", {},
        rejected.map((r) => h("li", {}, `${r.serial} at ${r.position}: ${r.reason}`)),
        outliers.map((o) => h("li", {}, `${o.serial} at ${o.position}: ${o.reason} (${fmt(o.distance_mm, 1)} mm, ${fmt(o.angle_deg, 2)}°)`))));
  }

  destroy() {
    this.ticket = (this.ticket || 0) + 1;
    this.view?.destroy();
    this.view = null;
    replace(this.root);
  }
}
