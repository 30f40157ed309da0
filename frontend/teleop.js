// Tip teleoperation: arm the 3D gizmo, or drive with held keys. The deadman is the server's: every
// step refreshes it, and the robot holds when the steps stop (key up, lost focus, lost connection).
import { get } from "./api.js";
import { FollowPanel } from "./follow.js";
import { $, fmt, h, mm, num } from "./util.js";

const KEYS = {
  ArrowRight: [1, 0, 0], ArrowLeft: [-1, 0, 0],
  PageUp: [0, 1, 0], PageDown: [0, -1, 0],
  ArrowUp: [0, 0, 1], ArrowDown: [0, 0, -1],
};
const STEP_MS = 100;

export class TeleopPanel {
  constructor(app) {
    this.app = app;
    this.held = new Set();
    this.timer = null;
    this.visible = false;
    this.sending = false;
    this.follow = new FollowPanel(app);      // the follow-the-leader section of this tab
    $("#teleop-gizmo").addEventListener("change", async (ev) => {
      const mode = ev.target.checked ? "teleop" : "view";
      try {
        const s = await app.call("PUT", "/api/console/scene/mode", { mode }, { what: "arm the gizmo" });
        app.setScene(s);
        app.log("info", mode === "teleop" ? "3D tip gizmo armed" : "3D tip gizmo disarmed");
      } catch {
        ev.target.checked = !ev.target.checked;
      }
    });
    $("#teleop-keys").addEventListener("change", (ev) => {
      if (!ev.target.checked) this.releaseAll();
      app.log("info", ev.target.checked ? "keyboard teleoperation on" : "keyboard teleoperation off");
    });
    $("#tip-go").addEventListener("click", () => this.goTo());
    $("#tip-here").addEventListener("click", () => this.fillHere());
    app.sceneListeners.push((s) => { $("#teleop-gizmo").checked = s.mode === "teleop"; });
    setInterval(() => { if (this.visible || this.held.size) this.pollStatus(); }, 300);
  }

  onVisible(visible) {
    this.visible = visible;
    this.follow.onVisible(visible);
    if (visible && $("#tip-x").value === "") this.fillHere();
  }

  onAuth(auth) {
    this.follow.onAuth(auth);
    if (!auth.holdsLease) {
      this.releaseAll();
      $("#teleop-keys").checked = false;
    }
  }

  fillHere() {
    const tip = this.app.commandedTip();
    if (!tip) return;
    ["#tip-x", "#tip-y", "#tip-z"].forEach((sel, k) => { $(sel).value = mm(tip[k]).toFixed(0); });
  }

  async goTo() {
    const p = ["#tip-x", "#tip-y", "#tip-z"].map((s) => num($(s)) / 1000);
    if (p.some((v) => !Number.isFinite(v))) {
      this.app.notify("Give the tip target as three numbers (mm).", "bad");
      return;
    }
    try {
      await this.app.call("POST", "/api/commands/tip-target", { position: p }, { what: "move the tip" });
      this.app.log("info", `tip to [${p.map((v) => mm(v).toFixed(0)).join(", ")}] mm`);
    } catch { /* reported */ }
  }

  // ---------------------------------------------------------------- keyboard (held keys)
  onKey(ev, down) {
    if (this.follow.onKey(ev, down)) return;
    const dir = KEYS[ev.key];
    if (!dir || !$("#teleop-keys").checked || !this.app.auth.holdsLease) return;
    ev.preventDefault();
    if (down) {
      if (ev.repeat || this.held.has(ev.key)) return;
      this.held.add(ev.key);
      if (!this.timer) {
        this.lastStep = null;
        this.step();
        this.timer = setInterval(() => this.step(), STEP_MS);
      }
    } else {
      this.held.delete(ev.key);
      if (!this.held.size) this.releaseAll();
    }
  }

  async step() {
    if (!this.held.size || this.sending) return;
    const speed = Number($("#teleop-speed").value) / 1000;          // m/s
    const now = performance.now();
    // the step covers the time since the last one (a slow page or network sends fewer, longer steps)
    const dt = Math.min((now - (this.lastStep ?? now - STEP_MS)) / 1000, 0.3);
    this.lastStep = now;
    const d = [0, 0, 0];
    for (const k of this.held) KEYS[k].forEach((v, i) => { d[i] += v * speed * dt; });
    this.sending = true;
    try {
      const st = await this.app.call("POST", "/api/console/teleop", { delta: d }, { what: "teleoperation" });
      this.renderStatus(st);
    } catch {
      this.releaseAll();
    } finally {
      this.sending = false;
    }
  }

  /** Stop driving now (the server holds the robot). */
  releaseAll() {
    this.follow.releaseAll();
    const wasDriving = this.timer !== null;
    this.held.clear();
    clearInterval(this.timer);
    this.timer = null;
    if (wasDriving) {
      this.app.call("DELETE", "/api/console/teleop", undefined, { what: "stop teleoperation" }).catch(() => {});
    }
  }

  async pollStatus() {
    try {
      this.renderStatus(await get("/api/console/teleop"));
    } catch { /* try again */ }
  }

  renderStatus(st) {
    const rows = [["session", st.active ? `active (${st.source}, ${st.owner})` : "none"]];
    if (st.active) {
      rows.push(["target", `${st.target.map((v) => fmt(mm(v), 1)).join(", ")} mm`]);
      rows.push(["last update", `${fmt(st.age_s * 1000, 0)} ms ago`]);
      if (st.unreachable) rows.push(["unreachable", st.unreachable]);
    }
    if (st.last_end) rows.push(["last ended", st.last_end.reason]);
    rows.push(["deadman", `holds after ${fmt(st.timeout_s * 1000, 0)} ms without an update`]);
    const el = $("#teleop-status");
    el.dataset.active = String(st.active);
    el.replaceChildren(...rows.flatMap(([k, v]) => [h("dt", { text: k }), h("dd", { text: v })]));
  }
}
