// Downloads of one calibration version: the extrinsics document, the paper's calibrationFile.cfg,
// the Open3D export, the report, and (operators only: it shows the inside of the booth) a scan of
// one capture of the version's session fused with it. Every file is fetched with the token in the
// Authorization header and handed over as a Blob: no token ever appears in a URL.

import { downloadFile } from "./api.js";
import { h } from "./dom.js";

/** The files a version offers: [id, label, route, file name, role needed]. */
function files(version) {
  return [
    ["json", "Extrinsics (JSON)", `/api/extrinsics/${version}`, `booth-v${version}-extrinsics.json`, "reader"],
    ["calibmarker", "calibrationFile.cfg", `/api/extrinsics/${version}?format=calibmarker`,
      `booth-v${version}-calibrationFile.cfg`, "reader"],
    ["open3d", "Open3D (zip)", `/api/extrinsics/${version}/open3d`, `booth-v${version}-open3d.zip`, "reader"],
    ["report", "Report (JSON)", `/api/calibrations/${version}/report`, `booth-v${version}-report.json`, "reader"],
    ["ply", "Scan of a capture (PLY)", `/api/calibrations/${version}/scan.ply`, `booth-v${version}-scan.ply`,
      "operator"],
  ];
}

export class DownloadsSection {
  /** `canOperate`: whether the signed-in role may fetch captures; `onDone(message, error)` reports. */
  constructor(canOperate, onDone) {
    this.canOperate = canOperate;
    this.onDone = onDone;
    this.busy = null;
  }

  async download(id, label, route, filename, button) {
    if (this.busy) return;
    this.busy = id;
    button.disabled = true;
    button.setAttribute("aria-busy", "true");
    try {
      await downloadFile(route, filename);
      this.onDone(`Downloaded ${filename}.`, null);
    } catch (error) {
      this.onDone(null, `${label} could not be downloaded: ${error.message}`);
    } finally {
      this.busy = null;
      button.disabled = false;
      button.removeAttribute("aria-busy");
    }
  }

  /** The section for `version`, with `chooser` (the version select) under its heading. */
  render(version, chooser) {
    if (version === null || version === undefined) return null;
    const offered = files(version).filter(([, , , , role]) => role === "reader" || this.canOperate);
    return h("section", { "aria-labelledby": "downloads-title", id: "downloads", "data-version": version },
      h("h3", { id: "downloads-title" }, "Downloads"),
      chooser,
      h("p", { class: "hint" }, "The Open3D export holds each camera's intrinsics, pose and depth-correction map; "
        + "the scan fuses one capture of the calibration's session and takes a few seconds."),
      h("div", { class: "actions" }, offered.map(([id, label, route, filename]) => {
        const button = h("button", { type: "button", class: "button-quiet", "data-download": id }, label);
        button.addEventListener("click", () => this.download(id, label, route, filename, button));
        return button;
      })));
  }
}
