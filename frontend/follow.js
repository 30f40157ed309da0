// Follow-the-leader teleoperation: steer the tip and feed the arm in (or retract it) with held keys
// or a gamepad; every joint centre follows the tip's path. The deadman is the server's: every
// command refreshes it, and the robot comes to rest on the path when they stop.
import { get } from "./api.js";
import { $, fmt, h, mm } from "./util.js";

// key -> [feed sign, yaw sign, pitch sign]
const KEYS = {
  w: [1, 0, 0], s: [-1, 0, 0],
  a: [0, 1, 0], d: [0, -1, 0],
  r: [0, 0, 1], f: [0, 0, -1],
};
const SEND_MS = 100;
// the standard gamepad mapping (https://w3c.github.io/gamepad/#remapping)
export const PAD = { deadman: 0, retract: 6, advance: 7, yawAxis: 0, pitchAxis: 1, deadzone: 0.15 };

export class FollowPanel {
  constructor(app) {
    this.app = app;
    this.held = new Set();
    this.timer = null;
    this.sending = false;
    this.padDriving = false;
    this.padBlocked = false;
    this.visible = false;
    $("#follow-keys").addEventListener("change", (ev) => {
      if (!ev.target.checked) this.releaseAll();
      app.log("info", ev.target.checked ? "follow-the-leader keys on" : "follow-the-leader keys off");
    });
    $("#follow-pad").addEventListener("change", (ev) => {
      if (!ev.target.checked) this.releaseAll();
      app.log("info", ev.target.checked ? "gamepad on (hold A to drive)" : "gamepad off");
    });
    $("#follow-retract").addEventListener("click", () => this.retract());
    window.addEventListener("gamepadconnected", (ev) => this.renderPad(ev.gamepad));
    window.addEventListener("gamepaddisconnected", () => { this.renderPad(null); this.releaseAll(); });
    setInterval(() => this.pollPad(), SEND_MS);
    setInterval(() => { if (this.visible || this.timer) this.pollStatus(); }, 300);
  }

  onVisible(visible) { this.visible = visible; }

  onAuth(auth) {
    if (!auth.holdsLease) {
      this.releaseAll();
      $("#follow-keys").checked = false;
      $("#follow-pad").checked = false;
    }
  }

  /** The command (feed m/s, yaw and pitch rad/s) the held keys give; null when none is held. */
  keyCommand() {
    if (!this.held.size) return null;
    const feed = Number($("#follow-speed").value) / 1000;
    const rate = (Number($("#follow-rate").value) * Math.PI) / 180;
    const c = [0, 0, 0];
    for (const k of this.held) KEYS[k].forEach((v, i) => { c[i] += v; });
    return { feed: Math.sign(c[0]) * feed, yaw_rate: Math.sign(c[1]) * rate, pitch_rate: Math.sign(c[2]) * rate };
  }

  /** The command the first gamepad gives while its deadman is held; null otherwise. */
  padCommand() {
    if (!$("#follow-pad").checked || !navigator.getGamepads) return null;
    const pad = Array.from(navigator.getGamepads()).find((p) => p && p.connected);
    this.renderPad(pad || null);
    if (!pad || !pad.buttons[PAD.deadman]?.pressed) return null;
    const feed = Number($("#follow-speed").value) / 1000;
    const rate = (Number($("#follow-rate").value) * Math.PI) / 180;
    const axis = (i) => { const v = pad.axes[i] || 0; return Math.abs(v) < PAD.deadzone ? 0 : v; };
    const trigger = (i) => pad.buttons[i]?.value || 0;
    return {
      feed: feed * (trigger(PAD.advance) - trigger(PAD.retract)),
      yaw_rate: -rate * axis(PAD.yawAxis),          // stick right: heading to the right (-y)
      pitch_rate: -rate * axis(PAD.pitchAxis),      // stick up (negative axis): heading up (+z)
    };
  }

  // ---------------------------------------------------------------- keyboard (held keys)
  /** A key event for this panel; true when it was consumed. */
  onKey(ev, down) {
    const key = ev.key.length === 1 ? ev.key.toLowerCase() : ev.key;
    if (!KEYS[key] || !$("#follow-keys").checked || !this.app.auth.holdsLease) return false;
    ev.preventDefault();
    if (down) {
      if (ev.repeat || this.held.has(key)) return true;
      this.held.add(key);
      this.startSending();
    } else {
      this.held.delete(key);
      if (!this.held.size && !this.padDriving) this.releaseAll();
    }
    return true;
  }

  startSending() {
    if (this.timer) return;
    this.send();
    this.timer = setInterval(() => this.send(), SEND_MS);
  }

  pollPad() {
    if (!$("#follow-pad").checked || !this.app.auth.holdsLease) return;
    const cmd = this.padCommand();
    if (!cmd) this.padBlocked = false;              // a refused drive waits for the deadman's release
    if (cmd && this.padBlocked) return;
    if (cmd) {
      this.padDriving = true;
      this.startSending();
    } else if (this.padDriving) {
      this.padDriving = false;
      if (!this.held.size) this.releaseAll();
    }
  }

  async send() {
    const cmd = this.padCommand() || this.keyCommand();
    if (!cmd || this.sending) return;
    this.sending = true;
    try {
      const st = await this.app.call("POST", "/api/console/follow", cmd, { what: "follow-the-leader" });
      this.renderStatus(st);
    } catch {
      if (this.padDriving) this.padBlocked = true;  // (one message, not one per poll)
      this.releaseAll();
    } finally {
      this.sending = false;
    }
  }

  /** Stop driving now (the server brings the robot to rest on the path). */
  releaseAll() {
    const wasDriving = this.timer !== null;
    this.held.clear();
    this.padDriving = false;
    clearInterval(this.timer);
    this.timer = null;
    if (wasDriving) {
      this.app.call("DELETE", "/api/console/follow", undefined, { what: "stop follow-the-leader" }).catch(() => {});
    }
  }

  async retract() {
    try {
      const job = await this.app.call("POST", "/api/jobs/retract", {}, { what: "retract" });
      this.app.log("info", `retracting to the start of the path (job ${job.id})`);
    } catch { /* reported */ }
  }

  async pollStatus() {
    try {
      this.renderStatus(await get("/api/console/follow"));
    } catch { /* try again */ }
  }

  renderPad(pad) {
    $("#follow-pad-state").textContent = pad ? `gamepad: ${pad.id.slice(0, 40)}` : "no gamepad";
  }

  renderStatus(st) {
    const rows = [["session", st.active ? `active (${st.owner})` : "none"]];
    if (st.active) {
      rows.push(["command", `feed ${fmt(mm(st.feed), 0)} mm/s, yaw ${fmt((st.yaw_rate * 180) / Math.PI, 0)} °/s, `
        + `pitch ${fmt((st.pitch_rate * 180) / Math.PI, 0)} °/s`]);
      rows.push(["fed", `${fmt(mm(st.fed), 1)} mm along a ${fmt(mm(st.path_length), 0)} mm path`]);
      rows.push(["table travel left", `${fmt(mm(st.table_travel_left), 0)} mm`]);
      if (st.deviation_measured != null) {
        rows.push(["body off the path", `${fmt(mm(st.deviation_measured), 2)} mm measured`
          + (st.deviation_true != null ? `, ${fmt(mm(st.deviation_true), 2)} mm true` : "")]);
      }
      if (st.clearance != null) rows.push(["nearest obstacle", `${fmt(mm(st.clearance), 1)} mm clear`]);
      rows.push(["sharpest bend", `radius ${fmt(mm(st.min_bend_radius), 0)} mm`]);
      if (st.stopped_by) rows.push(["feed stopped by", st.stopped_by]);
    }
    if (st.last_end) rows.push(["last ended", st.last_end.reason]);
    const el = $("#follow-status");
    el.dataset.active = String(st.active);
    el.dataset.stoppedBy = st.stopped_by || "";
    el.replaceChildren(...rows.flatMap(([k, v]) => [h("dt", { text: k }), h("dd", { text: v })]));
  }
}
