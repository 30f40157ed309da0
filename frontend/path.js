// Tip path planning: the waypoint and obstacle draft (shared with the 3D scene), plan (a preview
// job the scene draws), animate it, execute it, cancel. Millimetres here, metres on the wire.
import { get } from "./api.js";
import { $, $$, fmt, h, mm, num } from "./util.js";

const ADD_STEP = 0.04;        // m beyond the last waypoint (or the tip) a new one is put

export class PathPanel {
  constructor(app) {
    this.app = app;
    this.job = null;               // the path job being watched {id, action}
    this.lastPlan = null;
    this.drawnVersion = -1;
    app.sceneListeners.push((s) => this.onScene(s));
    for (const b of $$("#scene-mode button")) {
      b.addEventListener("click", () => this.setMode(b.dataset.mode));
    }
    $("#wp-add").addEventListener("click", () => this.addWaypoint());
    $("#wp-clear").addEventListener("click", () => this.send("PUT", "/api/console/waypoints", { waypoints: [] }, "clear waypoints"));
    $("#obs-add").addEventListener("click", () => this.addObstacle());
    $("#course-load").addEventListener("click", () => this.loadCourse());
    get("/api/console/courses").then((courses) => {
      $("#course").append(...courses.map((c) => h("option", { value: c.name, text: c.name, title: c.description })));
    }).catch(() => {});
    $("#plan").addEventListener("click", () => this.submit("preview"));
    $("#execute").addEventListener("click", () => this.submit("execute"));
    $("#path-cancel").addEventListener("click", () => this.cancel());
    $("#preview-play").addEventListener("click", () => this.send("POST", "/api/console/preview/play", undefined, "preview"));
    $("#trace-clear").addEventListener("click", () => this.send("POST", "/api/console/trace/clear", undefined, "clear trace"));
  }

  async send(method, path, body, what) {
    try {
      const s = await this.app.call(method, path, body, { what });
      if (s && s.version !== undefined) this.app.setScene(s);
      return s;
    } catch {
      return null;
    }
  }

  async loadCourse() {
    const name = $("#course").value;
    if (!name) {
      this.app.notify("Pick a course first.", "bad");
      return;
    }
    if (await this.send("PUT", "/api/console/course", { name }, "load the course")) {
      this.app.log("info", `course ${name} loaded as the obstacles`);
      // frame the arm and the course (the scene's "All" view)
      await this.send("POST", "/api/console/camera", { view: "scene" }, "3D view");
    }
  }

  setMode(mode) {
    return this.send("PUT", "/api/console/scene/mode", { mode }, "3D input mode");
  }

  /** The tip the draft continues from: the commanded tip, in the world frame (m). */
  addWaypoint() {
    const pts = this.app.scene.waypoints;
    const last = pts.length ? pts[pts.length - 1] : this.app.commandedTip();
    const p = [last[0] + ADD_STEP, last[1], last[2]];
    return this.send("POST", "/api/console/waypoints", { position: p }, "add waypoint");
  }

  addObstacle() {
    const tip = this.app.commandedTip();
    const obstacles = [...this.app.scene.obstacles,
      { center: [tip[0] + 0.06, tip[1] + 0.06, tip[2]], radius: 0.02, name: `sphere ${this.app.scene.obstacles.length + 1}` }];
    return this.send("PUT", "/api/console/obstacles", { obstacles }, "add obstacle");
  }

  onScene(s) {
    for (const b of $$("#scene-mode button")) {
      b.setAttribute("aria-pressed", String(b.dataset.mode === s.mode || (b.dataset.mode === "view" && s.mode === "teleop")));
    }
    if (s.version === this.drawnVersion) return;
    // do not rebuild a table while the operator types in it
    const active = document.activeElement;
    if (active && (active.closest("#wp-rows") || active.closest("#obs-rows"))) {
      setTimeout(() => this.onScene(this.app.scene), 800);
      return;
    }
    this.drawnVersion = s.version;
    this.renderWaypoints(s.waypoints);
    this.renderObstacles(s.obstacles);
  }

  cell(value, onChange, label) {
    const input = h("input.num", { type: "number", step: "1", value: mm(value).toFixed(1), "aria-label": label });
    input.addEventListener("change", () => {
      const v = num(input);
      if (Number.isFinite(v)) onChange(v / 1000);
      else input.classList.add("invalid");
    });
    return h("td", {}, input);
  }

  renderWaypoints(points) {
    const body = $("#wp-rows");
    body.replaceChildren(...points.map((p, i) => h("tr", { dataset: { index: String(i) } },
      h("td", { text: `W${i + 1}` }),
      ...[0, 1, 2].map((k) => this.cell(p[k], (v) => {
        const q = [...p];
        q[k] = v;
        this.send("PUT", `/api/console/waypoints/${i}`, { position: q }, `move W${i + 1}`);
      }, `W${i + 1} ${"xyz"[k]} (mm)`)),
      h("td", {}, h("button.del", { title: `delete W${i + 1}`, "data-needs": "lease",
        onclick: () => this.send("DELETE", `/api/console/waypoints/${i}`, undefined, `delete W${i + 1}`), text: "✕" })))));
    if (!points.length) body.append(h("tr", {}, h("td.hint", { colspan: "5", text: "No waypoints: add some here or in the 3D view." })));
  }

  renderObstacles(obstacles) {
    $("#obs-count").textContent = obstacles.length ? `(${obstacles.length})` : "";
    const put = (list) => this.send("PUT", "/api/console/obstacles", { obstacles: list }, "obstacles");
    $("#obs-rows").replaceChildren(...obstacles.map((o, i) => h("tr", {},
      h("td", { text: String(i + 1) }),
      ...[0, 1, 2].map((k) => this.cell(o.center[k], (v) => {
        const list = structuredClone(obstacles);
        list[i].center[k] = v;
        put(list);
      }, `obstacle ${i + 1} ${"xyz"[k]} (mm)`)),
      this.cell(o.radius, (v) => {
        const list = structuredClone(obstacles);
        list[i].radius = v;
        put(list);
      }, `obstacle ${i + 1} radius (mm)`),
      h("td", {}, h("button.del", { title: "delete", "data-needs": "lease",
        onclick: () => put(obstacles.filter((_, k) => k !== i)), text: "✕" })))));
  }

  request(action) {
    const speed = num($("#path-speed"));
    return {
      action,
      waypoints: this.app.scene.waypoints,
      obstacles: this.app.scene.obstacles.map((o) => ({ center: o.center, radius: o.radius, name: o.name.replace(/[^\w .@-]/g, "") || "sphere" })),
      limits: Number.isFinite(speed) ? { path_speed: speed / 1000 } : {},
    };
  }

  async submit(action) {
    if (!this.app.scene.waypoints.length) {
      this.report(null, "Add at least one waypoint first.", "bad");
      return;
    }
    let job;
    try {
      job = await this.app.call("POST", "/api/jobs/tip-path", this.request(action), { what: action === "execute" ? "execute path" : "plan" });
    } catch {
      return;
    }
    this.job = { id: job.id, action };
    this.app.log("info", `${action === "execute" ? "path execution" : "planning"} job ${job.id} submitted`);
    this.report(null, action === "execute" ? "Executing…" : "Planning…", "");
    this.watch(job.id, action);
  }

  async watch(id, action) {
    for (;;) {
      let job;
      try {
        job = await get(`/api/jobs/${id}`);
      } catch {
        await new Promise((r) => setTimeout(r, 500));
        continue;
      }
      if (!this.job || this.job.id !== id) return;
      const pct = `${(100 * job.progress).toFixed(0)} %`;
      if (job.state === "queued" || job.state === "running") {
        this.report(job, `${action === "execute" ? "Executing" : "Planning"}: ${job.message || job.state} (${pct})`, "");
        await new Promise((r) => setTimeout(r, 300));
        continue;
      }
      this.job = null;
      if (job.state === "succeeded") {
        if (action !== "execute") this.lastPlan = job.result;
        const level = job.result.report && !job.result.report.feasible ? "bad" : "good";
        this.report(job, action === "execute" ? "Path executed." : "Plan ready: it is drawn in the 3D view.", level);
        this.app.log("good", `${action === "execute" ? "path executed" : "path planned"} (job ${id})`);
      } else {
        this.report(job, `${action === "execute" ? "Execution" : "Planning"} ${job.state}: ${job.error || job.message}`, "bad");
        this.app.log("bad", `path job ${id} ${job.state}: ${job.error || job.message}`);
      }
      return;
    }
  }

  async cancel() {
    if (!this.job) return;
    try {
      await this.app.call("POST", `/api/jobs/${this.job.id}/cancel`, undefined, { what: "cancel path" });
    } catch { /* reported */ }
  }

  report(job, text, level) {
    const el = $("#plan-report");
    el.className = `report ${level || ""}`;
    el.dataset.state = job ? job.state : "";
    el.dataset.job = job ? job.id : "";
    const parts = [h("div", { text })];
    const r = job && job.result;
    if (r && r.report) {
      const rep = r.report;
      parts.push(h("dl.stats.wide", {},
        h("dt", { text: "feasible" }), h("dd", { text: rep.feasible ? "yes" : "no" }),
        h("dt", { text: "duration" }), h("dd", { text: `${fmt(r.duration, 1)} s` }),
        h("dt", { text: "table" }), h("dd", { text: `${fmt(mm(r.start_table), 0)} → ${fmt(mm(r.end_table), 0)} mm` }),
        h("dt", { text: "min clearance" }), h("dd", { text: Number.isFinite(rep.min_clearance) ? `${fmt(mm(rep.min_clearance), 1)} mm` : "no obstacles" }),
        h("dt", { text: "peak tip speed" }), h("dd", { text: `${fmt(mm(rep.peak_path_speed), 1)} mm/s` }),
        r.max_angle_error_deg !== undefined ? [h("dt", { text: "arrival error" }), h("dd", { text: `${fmt(r.max_angle_error_deg, 2)} deg` })] : []));
      if (rep.problems && rep.problems.length) parts.push(h("ul", {}, ...rep.problems.map((p) => h("li", { text: p.message }))));
    }
    el.replaceChildren(...parts);
  }
}
