// A minimal orbit view (canvas 2D, no library): camera poses as frusta in the reference camera's
// frame, optionally the current calibration's poses in grey and a merged point cloud.
// Drag or arrow keys rotate, wheel or +/- zoom, 0 resets.

const FRUSTUM_DEPTH_M = 0.25; // drawn length of a camera's view pyramid
const FRUSTUM_HALF_WIDTH_M = 0.14; // half size at that depth along the image's x
const FRUSTUM_HALF_HEIGHT_M = 0.08; // ... and y (a 16:9 sensor)
const ROTATE_STEP_RAD = Math.PI / 24; // per arrow key press
const ZOOM_STEP = 1.15; // per +/- press
const DRAG_RAD_PER_PX = 0.008;
const PITCH_LIMIT_RAD = (85 * Math.PI) / 180;
const DEFAULT_PITCH_RAD = (30 * Math.PI) / 180;
const YAW_SEARCH_STEPS = 36; // the start view is the yaw (of 36 over 180 deg) that separates the pillars best

const COLOURS = {
  ok: "#1a7f37",
  weak: "#b35900",
  failed: "#c62828",
  unchecked: "#1f5fbf",
  current: "#8a8f98",
  pillar: "#c9ced6",
  axis: ["#c62828", "#1a7f37", "#1f5fbf"],
};

const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const scale = (a, s) => [a[0] * s, a[1] * s, a[2] * s];
const norm = (a) => Math.hypot(a[0], a[1], a[2]);
const unit = (a) => { const n = norm(a); return n > 1e-12 ? scale(a, 1 / n) : null; };
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];

/** p_ref = T @ [p_cam, 1] for a 4x4 row-major nested array. */
export function transformPoint(T, p) {
  return [0, 1, 2].map((i) => T[i][0] * p[0] + T[i][1] * p[1] + T[i][2] * p[2] + T[i][3]);
}

export function cameraCentre(T) {
  return [T[0][3], T[1][3], T[2][3]];
}

/**
 * The display frame: centre of the cameras and "up" along the pillars (from each pillar's bottom
 * camera to its top one), falling back to the reference camera's -y.
 */
export function displayFrame(cameras) {
  const centres = cameras.map((c) => cameraCentre(c.T));
  const centre = scale(centres.reduce((s, p) => [s[0] + p[0], s[1] + p[1], s[2] + p[2]], [0, 0, 0]),
    1 / Math.max(1, centres.length));
  const byPillar = new Map();
  for (const camera of cameras) {
    if (!camera.col || !camera.row) continue;
    if (!byPillar.has(camera.col)) byPillar.set(camera.col, []);
    byPillar.get(camera.col).push(camera);
  }
  let up = [0, 0, 0];
  for (const pillar of byPillar.values()) {
    if (pillar.length < 2) continue;
    pillar.sort((a, b) => a.row - b.row);
    up = [0, 1, 2].map((i) => up[i] + cameraCentre(pillar[0].T)[i] - cameraCentre(pillar[pillar.length - 1].T)[i]);
  }
  up = unit(up) || [0, -1, 0];
  const reference = cameras.find((c) => c.reference) || cameras[0];
  const forward = reference ? [reference.T[0][2], reference.T[1][2], reference.T[2][2]] : [0, 0, 1];
  const e1 = unit(sub(forward, scale(up, dot(forward, up)))) || unit(cross(up, [1, 0, 0])) || [1, 0, 0];
  const e2 = cross(up, e1);
  const radius = Math.max(0.5, ...centres.map((p) => norm(sub(p, centre))));
  return { centre, up, e1, e2, radius };
}

export class PoseView {
  constructor(canvas) {
    this.canvas = canvas;
    this.context = canvas.getContext("2d");
    this.cameras = [];
    this.ghosts = [];
    this.cloud = null;
    this.frame = displayFrame([]);
    this.reset(false);
    this.pending = false;
    this.drag = null;
    canvas.addEventListener("pointerdown", (e) => this.pointerDown(e));
    canvas.addEventListener("pointermove", (e) => this.pointerMove(e));
    canvas.addEventListener("pointerup", (e) => this.pointerUp(e));
    canvas.addEventListener("pointercancel", (e) => this.pointerUp(e));
    canvas.addEventListener("wheel", (e) => { e.preventDefault(); this.zoom(Math.exp(e.deltaY * 0.001)); },
      { passive: false });
    canvas.addEventListener("keydown", (e) => this.key(e));
    this.resizer = new ResizeObserver(() => this.resize());
    this.resizer.observe(canvas);
  }

  /**
   * `cameras`: [{serial, row, col, T, verdict, reference}]; `ghosts`: the same shape, drawn grey;
   * `cloud`: {positions: Float32Array (x, y, z)..., colours: Uint8Array (r, g, b)... | null} or null.
   */
  setScene({ cameras, ghosts = [], cloud = null }) {
    this.cameras = cameras;
    this.ghosts = ghosts;
    this.cloud = cloud;
    this.frame = displayFrame(cameras.length ? cameras : ghosts);
    this.reset();
  }

  setGhostsVisible(visible) {
    this.showGhosts = visible;
    this.request();
  }

  /** The yaw at which the pillars' centres are farthest apart on screen (none hides another). */
  bestYaw() {
    const pillars = new Map();
    for (const camera of this.cameras) {
      if (!camera.col) continue;
      if (!pillars.has(camera.col)) pillars.set(camera.col, []);
      pillars.get(camera.col).push(cameraCentre(camera.T));
    }
    const centres = [...pillars.values()].map((points) => scale(points.reduce(
      (s, p) => [s[0] + p[0], s[1] + p[1], s[2] + p[2]], [0, 0, 0]), 1 / points.length));
    if (centres.length < 2) return 0;
    const { centre, e1, e2 } = this.frame;
    let best = 0;
    let bestGap = -1;
    for (let step = 0; step < YAW_SEARCH_STEPS; step += 1) {
      const yaw = (step * Math.PI) / YAW_SEARCH_STEPS;
      const xs = centres.map((p) => {
        const q = sub(p, centre);
        return dot(q, e1) * Math.cos(yaw) - dot(q, e2) * Math.sin(yaw);
      }).sort((a, b) => a - b);
      const gap = Math.min(...xs.slice(1).map((x, i) => x - xs[i]));
      if (gap > bestGap) { bestGap = gap; best = yaw; }
    }
    return best;
  }

  reset(draw = true) {
    this.yaw = this.bestYaw();
    this.pitch = DEFAULT_PITCH_RAD;
    this.distance = 2.6 * (this.frame?.radius || 1);
    this.showGhosts = this.showGhosts ?? true;
    if (draw) this.request();
  }

  rotate(yaw, pitch) {
    this.yaw += yaw;
    this.pitch = Math.max(-PITCH_LIMIT_RAD, Math.min(PITCH_LIMIT_RAD, this.pitch + pitch));
    this.request();
  }

  zoom(factor) {
    const r = this.frame.radius;
    this.distance = Math.max(1.2 * r, Math.min(12 * r, this.distance * factor));
    this.request();
  }

  key(event) {
    const actions = {
      ArrowLeft: () => this.rotate(-ROTATE_STEP_RAD, 0),
      ArrowRight: () => this.rotate(ROTATE_STEP_RAD, 0),
      ArrowUp: () => this.rotate(0, ROTATE_STEP_RAD),
      ArrowDown: () => this.rotate(0, -ROTATE_STEP_RAD),
      "+": () => this.zoom(1 / ZOOM_STEP),
      "=": () => this.zoom(1 / ZOOM_STEP),
      "-": () => this.zoom(ZOOM_STEP),
      0: () => this.reset(),
    };
    const action = actions[event.key];
    if (action) {
      event.preventDefault();
      action();
    }
  }

  pointerDown(event) {
    this.drag = { x: event.clientX, y: event.clientY };
    this.canvas.setPointerCapture(event.pointerId);
  }

  pointerMove(event) {
    if (!this.drag) return;
    const dx = event.clientX - this.drag.x;
    const dy = event.clientY - this.drag.y;
    this.drag = { x: event.clientX, y: event.clientY };
    this.rotate(dx * DRAG_RAD_PER_PX, dy * DRAG_RAD_PER_PX);
  }

  pointerUp(event) {
    this.drag = null;
    if (this.canvas.hasPointerCapture(event.pointerId)) this.canvas.releasePointerCapture(event.pointerId);
  }

  resize() {
    const ratio = window.devicePixelRatio || 1;
    const width = Math.round(this.canvas.clientWidth * ratio);
    const height = Math.round(this.canvas.clientHeight * ratio);
    if (width && height && (this.canvas.width !== width || this.canvas.height !== height)) {
      this.canvas.width = width;
      this.canvas.height = height;
    }
    this.request();
  }

  request() {
    if (this.pending) return;
    this.pending = true;
    requestAnimationFrame(() => { this.pending = false; this.draw(); });
  }

  /** Reference-frame point -> [screen x, screen y, depth] (depth <= 0: behind the viewer). */
  project(point) {
    const { centre, up, e1, e2 } = this.frame;
    const q = sub(point, centre);
    const a = dot(q, e1);
    const b = dot(q, e2);
    const z = dot(q, up);
    const cy = Math.cos(this.yaw);
    const sy = Math.sin(this.yaw);
    const x = a * cy - b * sy;
    const depth0 = a * sy + b * cy;
    const cp = Math.cos(this.pitch);
    const sp = Math.sin(this.pitch);
    const depth = this.distance + depth0 * cp - z * sp;
    const y = z * cp + depth0 * sp;
    const f = 1.1 * Math.min(this.canvas.width, this.canvas.height);
    return [this.canvas.width / 2 + (f * x) / depth, this.canvas.height / 2 - (f * y) / depth, depth];
  }

  draw() {
    const g = this.context;
    const { width, height } = this.canvas;
    g.clearRect(0, 0, width, height);
    if (!this.cameras.length && !this.ghosts.length) return;
    const ratio = window.devicePixelRatio || 1;
    this.drawCloud(g, ratio);
    this.drawPillars(g, this.cameras, ratio);
    if (this.showGhosts) for (const camera of this.ghosts) this.drawCamera(g, camera, COLOURS.current, ratio, true);
    for (const camera of this.cameras) {
      this.drawCamera(g, camera, COLOURS[camera.verdict] || COLOURS.unchecked, ratio, false);
    }
    this.drawAxes(g, ratio);
  }

  drawCloud(g, ratio) {
    if (!this.cloud?.positions?.length) return;
    const { positions, colours } = this.cloud;
    const size = Math.max(1, Math.round(1.5 * ratio));
    g.fillStyle = "#5b6470";
    for (let i = 0; i + 2 < positions.length; i += 3) {
      const [x, y, depth] = this.project([positions[i], positions[i + 1], positions[i + 2]]);
      if (depth <= 0) continue;
      if (colours) g.fillStyle = `rgb(${colours[i]},${colours[i + 1]},${colours[i + 2]})`;
      g.fillRect(x, y, size, size);
    }
  }

  drawPillars(g, cameras, ratio) {
    const byPillar = new Map();
    for (const camera of cameras) {
      if (!camera.col) continue;
      if (!byPillar.has(camera.col)) byPillar.set(camera.col, []);
      byPillar.get(camera.col).push(camera);
    }
    g.strokeStyle = COLOURS.pillar;
    g.lineWidth = 2 * ratio;
    for (const pillar of byPillar.values()) {
      pillar.sort((a, b) => a.row - b.row);
      g.beginPath();
      pillar.forEach((camera, index) => {
        const [x, y] = this.project(cameraCentre(camera.T));
        if (index === 0) g.moveTo(x, y);
        else g.lineTo(x, y);
      });
      g.stroke();
    }
  }

  drawCamera(g, camera, colour, ratio, ghost) {
    const d = FRUSTUM_DEPTH_M;
    const w = FRUSTUM_HALF_WIDTH_M;
    const v = FRUSTUM_HALF_HEIGHT_M;
    const apex = this.project(cameraCentre(camera.T));
    const corners = [[-w, -v, d], [w, -v, d], [w, v, d], [-w, v, d]].map((p) => this.project(transformPoint(camera.T, p)));
    const top = this.project(transformPoint(camera.T, [0, -1.6 * v, d])); // marks the image's top (-y)
    g.strokeStyle = colour;
    g.lineWidth = (ghost ? 1.25 : 2) * ratio;
    g.setLineDash(ghost ? [4 * ratio, 3 * ratio] : []);
    g.beginPath();
    for (const corner of corners) { g.moveTo(apex[0], apex[1]); g.lineTo(corner[0], corner[1]); }
    g.moveTo(corners[0][0], corners[0][1]);
    for (const corner of [...corners.slice(1), corners[0]]) g.lineTo(corner[0], corner[1]);
    g.moveTo(corners[0][0], corners[0][1]);
    g.lineTo(top[0], top[1]);
    g.lineTo(corners[1][0], corners[1][1]);
    g.stroke();
    g.setLineDash([]);
    if (!ghost) {
      g.fillStyle = colour;
      g.beginPath();
      g.arc(apex[0], apex[1], 3 * ratio, 0, 2 * Math.PI);
      g.fill();
      g.font = `${12 * ratio}px system-ui, sans-serif`;
      g.fillStyle = "#1d232b";
      g.fillText(camera.label || camera.serial, apex[0] + 6 * ratio, apex[1] - 6 * ratio);
    }
  }

  drawAxes(g, ratio) {
    const reference = this.cameras.find((c) => c.reference);
    if (!reference) return;
    const origin = this.project(cameraCentre(reference.T));
    const axes = [[0.25, 0, 0], [0, 0.25, 0], [0, 0, 0.25]];
    g.lineWidth = 2 * ratio;
    axes.forEach((axis, index) => {
      const end = this.project(transformPoint(reference.T, axis));
      g.strokeStyle = COLOURS.axis[index];
      g.beginPath();
      g.moveTo(origin[0], origin[1]);
      g.lineTo(end[0], end[1]);
      g.stroke();
    });
  }

  destroy() {
    this.resizer.disconnect();
  }
}
