// A calibration job's live progress (Server-Sent Events, with polling when the stream is down):
// status, stage, observations done, elapsed time, cancel.

import { ApiError, api, post } from "./api.js";
import { announce, fmt, h, replace } from "./dom.js";

const JOB_KEY = "booth.job";
const POLL_MS = 2000; // only while the event stream is not open
const TERMINAL = new Set(["succeeded", "failed", "cancelled"]);

const STAGES = {
  queued: "Waiting for the worker",
  starting: "Starting the job",
  reading: "Reading the recordings",
  features: "Finding the cube in every recording",
  capturing: "Capturing the parked cube",
  drift: "Measuring each camera's drift",
  publishing: "Checking quality and storing the version",
};

export function stageLabel(stage) {
  return STAGES[stage] || (stage ? stage.charAt(0).toUpperCase() + stage.slice(1) : "Starting");
}

export class JobPanel {
  constructor(app, root) {
    this.app = app;
    this.root = root;
    this.job = null;
    this.baseline = null;
    this.stages = []; // [{name, started}] in the order seen
    this.done = null;
    this.total = null;
    this.cancelling = false;
    this.error = "";
    this.tick = null;
    this.poll = null;
  }

  get running() {
    return Boolean(this.job && !TERMINAL.has(this.job.status));
  }

  /** Resume the job this tab was following (after a reload). */
  async restore() {
    const saved = JSON.parse(sessionStorage.getItem(JOB_KEY) || "null");
    if (saved && saved.id) await this.track(saved.id, saved.baseline ?? null);
  }

  async track(jobId, baseline) {
    this.baseline = baseline;
    sessionStorage.setItem(JOB_KEY, JSON.stringify({ id: jobId, baseline }));
    this.stages = [];
    this.done = null;
    this.total = null;
    this.cancelling = false;
    this.error = "";
    try {
      this.job = await api(`/api/jobs/${jobId}`);
    } catch (error) {
      if (error instanceof ApiError && error.status === 404) {
        sessionStorage.removeItem(JOB_KEY);
        this.job = null;
        return;
      }
      this.job = { id: jobId, status: "queued", stage: "", progress: 0 };
    }
    this.noteStage(this.job.stage);
    this.render();
    if (this.running) {
      this.tick = setInterval(() => this.renderElapsed(), 1000);
      this.ensurePolling();
    } else {
      this.finished(false);
    }
  }

  noteStage(stage) {
    if (stage && this.stages[this.stages.length - 1]?.name !== stage) {
      this.stages.push({ name: stage, started: performance.now() });
    }
  }

  /** Poll GET /api/jobs/{id} while the event stream is not connected. */
  ensurePolling() {
    clearInterval(this.poll);
    this.poll = setInterval(async () => {
      if (!this.running) return clearInterval(this.poll);
      if (this.app.eventsOpen) return;
      try {
        this.apply(await api(`/api/jobs/${this.job.id}`));
      } catch {
        // try again at the next poll
      }
    }, POLL_MS);
  }

  onEvent(event) {
    if (event.kind !== "job" || !this.job || event.data.job_id !== this.job.id) return;
    const data = event.data;
    const update = { ...this.job };
    if (data.status) update.status = data.status;
    if (data.stage) update.stage = data.stage;
    if (typeof data.progress === "number") update.progress = data.progress;
    if ("version" in data) update.version = data.version;
    if ("error" in data) update.error = data.error;
    if (data.cancel_requested) update.cancel_requested = true;
    if (typeof data.done === "number") { this.done = data.done; this.total = data.total; }
    else if (data.stage && data.stage !== this.job.stage) { this.done = null; this.total = null; }
    this.apply(update);
  }

  apply(job) {
    const was = this.job?.status;
    this.job = job;
    this.noteStage(job.stage);
    this.render();
    if (TERMINAL.has(job.status) && !TERMINAL.has(was)) this.finished(true);
  }

  async finished(live) {
    clearInterval(this.tick);
    clearInterval(this.poll);
    if (live) {
      try { this.job = { ...this.job, ...(await api(`/api/jobs/${this.job.id}`)) }; } catch { /* as the events said */ }
      this.render();
      announce(`Calibration job ${this.job.id} ${this.job.status}`);
    }
    this.app.jobEnded(this.job, this.baseline);
  }

  async cancel() {
    if (!this.running) return;
    this.cancelling = true;
    this.render();
    try {
      this.apply({ ...this.job, ...(await post(`/api/jobs/${this.job.id}/cancel`)) });
    } catch (error) {
      this.error = `Cancel failed: ${error.message}`;
      this.cancelling = false;
      this.render();
    }
  }

  renderElapsed() {
    const elapsed = this.root.querySelector("#job-elapsed");
    if (elapsed && this.job?.started_at) {
      const seconds = Math.max(0, (Date.now() - Date.parse(this.job.started_at)) / 1000);
      elapsed.textContent = `${seconds.toFixed(0)} s`;
    }
  }

  render() {
    if (!this.job) {
      replace(this.root);
      return;
    }
    const job = this.job;
    const running = this.running;
    const fraction = typeof job.progress === "number" ? job.progress : 0;
    const counts = this.done !== null ? ` — ${this.done} of ${this.total}` : "";
    replace(this.root, h("section", { class: `job job-${job.status}`, "aria-labelledby": "job-title", id: "job" },
      h("h3", { id: "job-title" }, `Calibration job ${job.id}`, job.method ? ` · ${job.method}` : "",
        job.session_id ? ` · session ${job.session_id}` : ""),
      h("p", { class: "job-status" },
        h("span", { class: `badge badge-${job.status}`, id: "job-status" }, job.status),
        running ? h("span", { id: "job-stage" }, ` ${stageLabel(job.stage || "queued")}${counts}`) : null,
        running ? h("span", { class: "hint" }, " · elapsed ", h("span", { id: "job-elapsed" }, "0 s")) : null),
      running
        ? h("progress", { max: 1, value: fraction, "aria-label": `Stage progress: ${stageLabel(job.stage)}` })
        : null,
      this.stages.length
        ? h("ol", { class: "stages", "aria-label": "Stages" }, this.stages.map((stage, index) => h("li", {
          class: index === this.stages.length - 1 && running ? "stage-current" : "stage-done",
        }, stageLabel(stage.name))))
        : null,
      job.status === "failed" ? h("p", { class: "error", role: "alert", id: "job-error" }, `Failed: ${job.error}`) : null,
      job.status === "cancelled" ? h("p", { class: "notice", id: "job-cancelled" }, "Cancelled: nothing was published.") : null,
      job.status === "succeeded" && job.version == null
        ? h("p", { class: "notice" }, job.outcome?.reason || "Finished without a new version.")
        : null,
      this.error ? h("p", { class: "error", role: "alert" }, this.error) : null,
      running && this.app.canOperate
        ? h("button", { type: "button", id: "job-cancel", class: "button-danger",
          disabled: this.cancelling || job.cancel_requested, onclick: () => this.cancel() },
        this.cancelling || job.cancel_requested ? "Cancelling…" : "Cancel")
        : null,
      job.finished_at && job.started_at
        ? h("p", { class: "hint" }, `Took ${fmt((Date.parse(job.finished_at) - Date.parse(job.started_at)) / 1000, 0)} s.`)
        : null));
    this.renderElapsed();
  }

  destroy() {
    clearInterval(this.tick);
    clearInterval(this.poll);
    this.job = null;
    replace(this.root);
  }
}
