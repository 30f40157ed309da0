// Replay mode: a recording shown in the dashboard and in this console's 3D view instead of the live
// robot. The header (state, connection, faults), the e-stop and Esc stay live, and the live frames
// keep arriving (the dashboard keeps their history for the return); the panels that command the
// robot are inert meanwhile. Frames come a window at a time (GET /api/recordings/{name}/replay/frames,
// the next window fetched while playing, a seek fetching the window at its time), never the whole
// file. The 3D views of this console's scene session draw each shown frame
// (PUT /api/console/replay, at most ~12 a second); other consoles keep seeing the live arm.
import { request } from "./api.js";
import { $, $$, fmt, h } from "./util.js";

const RATE_HZ = 25;           // frames per second of recording time asked for
const WINDOW_S = 8;           // s of recording one request asks for (the service allows 30)
const PREFETCH_S = 4;         // the next window is asked for this long before the buffer ends
const BEHIND_S = 2;           // s before a seek's time fetched with it (the angle history)
const KEEP_S = 12;            // s of frames kept behind the time shown
const TICK_MS = 40;
const SCENE_MS = 80;          // the 3D view gets a frame at most this often
const CLASSES = new Set(["slack", "nominal", "high", "overload"]);

/** Index of the last frame at or before t (frames in time order); -1 when none. */
export function frameAt(frames, t) {
  let lo = 0, hi = frames.length - 1, out = -1;
  while (lo <= hi) {
    const mid = (lo + hi) >> 1;
    if (frames[mid].t_s <= t + 1e-9) { out = mid; lo = mid + 1; } else hi = mid - 1;
  }
  return out;
}

/** The level of a recording's event in the log. */
function eventLevel(ev) {
  if (ev.kind === "estop" || ev.kind === "loop.lost") return "bad";
  if (ev.kind === "state" && /estop|protective_stop/.test(ev.message)) return "bad";
  if (ev.kind === "job.end" && /fail|cancel|error/i.test(ev.message)) return "warn";
  return "info";
}

export class ReplayMode {
  constructor(app) {
    this.app = app;
    this.active = false;
    this.name = null;
    this.meta = null;
    this.frames = [];             // the buffer, in time order
    this.bufStart = 0;            // s: the buffer covers [bufStart, bufEnd] of the recording
    this.bufEnd = -1;
    this.fetching = null;         // the window being fetched {start, end}
    this.generation = 0;          // bumped by a seek: older answers are dropped
    this.t = 0;
    this.playing = false;
    this.speed = 1;
    this.shown = null;            // the frame shown
    this.eventIndex = 0;          // the next recording event to log
    this.scene = { sent: null, session: null, inFlight: false, at: 0 };
    this.timer = null;
    this.sliding = false;
    this.seekTimer = null;
    $("#replay-play").addEventListener("click", () => (this.playing ? this.pause() : this.play()));
    $("#replay-speed").addEventListener("change", (ev) => { this.speed = Number(ev.target.value); });
    $("#replay-leave").addEventListener("click", () => this.leave());
    const slider = $("#replay-slider");
    slider.addEventListener("pointerdown", () => { this.sliding = true; });
    slider.addEventListener("pointerup", () => { this.sliding = false; });
    slider.addEventListener("input", () => this.seek(Number(slider.value), { debounce: true }));
    slider.addEventListener("change", () => { this.sliding = false; this.seek(Number(slider.value)); });
  }

  // ---------------------------------------------------------------- enter and leave
  /** Replay recording `name` (from its start, paused). */
  async open(name) {
    let meta;
    try {
      meta = await request("GET", `/api/recordings/${encodeURIComponent(name)}/replay`);
    } catch (e) {
      this.app.notify(`Replay of ${name}: ${e.message}`, "bad");
      this.app.log("bad", `replay of ${name}: ${e.message}`);
      return false;
    }
    const was = this.active;
    this.pause();
    this.active = true;
    this.name = name;
    this.meta = meta;
    this.frames = [];
    this.bufEnd = -1;
    this.shown = null;
    this.events = [...(meta.events || [])].sort((a, b) => a.t_s - b.t_s);
    if (!was) this.enter();
    $("#replay-name").textContent = name;
    $("#replay-name").title = `${name}: ${fmt(meta.duration_s, 1)} s, ${meta.snapshots} snapshots`
      + `${meta.active ? " (still being recorded)" : ""}${meta.truncated ? " (torn file: up to its last whole chunk)" : ""}`;
    const slider = $("#replay-slider");
    slider.max = String(meta.duration_s);
    slider.value = "0";
    this.drawMarks();
    this.app.log("info", `replay of ${name} (${fmt(meta.duration_s, 1)} s): the dashboard and the 3D view show the recording`,
                 { replay: true });
    this.app.panels.jobs?.markReplaying?.(name);
    this.t = 0;
    this.eventIndex = 0;
    this.logEventsUpTo(0);                         // those at or before its first snapshot
    await this.seek(0);
    return true;
  }

  enter() {
    document.body.classList.add("replaying");
    $("#replay-bar").hidden = false;
    $("#replay-scene-badge").hidden = false;
    // nothing may steer the live robot while the operator watches a recording: the held-key and
    // gamepad drives stop, and the panels that command the robot are inert until the replay ends
    this.app.panels.teleop.releaseAll();
    for (const sel of ["#teleop-keys", "#follow-keys", "#follow-pad"]) {
      const box = $(sel);
      if (box.checked) {
        box.checked = false;
        box.dispatchEvent(new Event("change"));
      }
    }
    for (const el of $$(".commanding")) el.inert = true;
    this.app.dashboard.startReplay();
    this.timer = setInterval(() => this.tick(), TICK_MS);
  }

  /** Back to the live robot: the dashboard follows the telemetry again, the 3D view the live arm. */
  async leave() {
    if (!this.active) return;
    const name = this.name;
    this.pause();
    this.active = false;
    clearInterval(this.timer);
    clearTimeout(this.seekTimer);
    this.timer = null;
    this.generation += 1;
    this.frames = [];
    this.shown = null;
    document.body.classList.remove("replaying");
    $("#replay-bar").hidden = true;
    $("#replay-scene-badge").hidden = true;
    for (const el of $$(".commanding")) el.inert = false;
    this.app.dashboard.endReplay();
    this.app.panels.jobs?.markReplaying?.(null);
    this.app.log("info", `left the replay of ${name}: live view`, { replay: true });
    await this.sceneLeave();
  }

  // ---------------------------------------------------------------- time
  play() {
    if (!this.active) return;
    if (this.t >= this.meta.duration_s - 1e-6) this.seek(0);
    this.playing = true;
    this.lastTick = performance.now();
    $("#replay-play").textContent = "❚❚ Pause";
  }

  pause() {
    this.playing = false;
    $("#replay-play").textContent = "▶ Play";
  }

  /** Show time t (s in the recording); fetches the window there unless it is in the buffer. */
  async seek(t, { debounce = false } = {}) {
    if (!this.active) return;
    const d = this.meta.duration_s;
    this.t = Math.min(Math.max(0, t), d);
    this.eventIndex = this.events.findIndex((e) => e.t_s > this.t + 1e-9);
    if (this.eventIndex < 0) this.eventIndex = this.events.length;
    if (this.covered(this.t)) {
      this.show(true);
      return;
    }
    clearTimeout(this.seekTimer);
    if (debounce) {
      this.seekTimer = setTimeout(() => this.refill(), 120);
      return;
    }
    await this.refill();
  }

  covered(t) {
    return this.frames.length > 0 && t >= this.bufStart - 1e-9 && t <= this.bufEnd + 1e-9
      && frameAt(this.frames, t) >= 0;
  }

  /** A new buffer around the time shown (a seek outside the buffer). */
  async refill() {
    const gen = ++this.generation;
    const t = this.t;
    const start = Math.max(0, t - BEHIND_S);
    this.frames = [];
    this.bufEnd = -1;
    this.fetching = null;
    this.status("loading…");
    const got = await this.fetchWindow(start, Math.min(this.meta.duration_s, t + WINDOW_S), gen);
    if (got && gen === this.generation) this.show(true);
  }

  /** Fetch [start, end] and add it to the buffer; false when it failed or a seek overtook it. */
  async fetchWindow(start, end, gen) {
    end = Math.max(end, start + 0.05);
    this.fetching = { start, end };
    let out;
    try {
      out = await request("GET", `/api/recordings/${encodeURIComponent(this.name)}/replay/frames`
        + `?start_s=${start.toFixed(3)}&end_s=${end.toFixed(3)}&rate_hz=${RATE_HZ}`, undefined, { timeout: 20000 });
    } catch (e) {
      if (gen === this.generation) {
        this.fetching = null;
        this.retryAt = performance.now() + 3000;
        this.status(`failed: ${e.message}`);
        this.app.log("bad", `replay of ${this.name}: frames ${fmt(start, 1)}–${fmt(end, 1)} s: ${e.message}`, { replay: true });
        this.pause();
      }
      return false;
    }
    if (gen !== this.generation || !this.active) return false;
    this.fetching = null;
    const last = this.frames.length ? this.frames[this.frames.length - 1].t_s : -Infinity;
    if (!this.frames.length) this.bufStart = start;
    for (const f of out.frames) if (f.t_s > last + 1e-9) this.frames.push(f);
    this.bufEnd = Math.max(this.bufEnd, Math.min(end, this.meta.duration_s));
    if (end >= this.meta.duration_s) this.bufEnd = Math.max(this.bufEnd, this.meta.duration_s);
    this.status("");
    return true;
  }

  /** Every TICK_MS: advance while playing, prefetch, log the events passed, feed the 3D view. */
  tick() {
    if (!this.active) return;
    const now = performance.now();
    const d = this.meta.duration_s;
    if (this.playing) {
      const dt = Math.min(0.5, (now - this.lastTick) / 1000) * this.speed;
      const next = Math.min(d, this.t + dt);
      if (next <= this.bufEnd + 1e-9 || this.bufEnd >= d) {
        this.t = next;
        this.show(false);
        this.logEventsUpTo(this.t);
        if (this.t >= d - 1e-9) {
          this.logEventsUpTo(Infinity);            // those after the last snapshot (a job's end)
          this.pause();
          this.status("end");
        }
      } else {
        this.status("loading…");                   // waits for the next window
      }
    }
    this.lastTick = now;
    // the next window before this one runs out; old frames dropped
    if (this.bufEnd >= 0 && !this.fetching && this.bufEnd < d && this.t > this.bufEnd - PREFETCH_S
        && now >= (this.retryAt || 0)) {
      this.fetchWindow(this.bufEnd, Math.min(d, this.bufEnd + WINDOW_S), this.generation);
    }
    const keep = frameAt(this.frames, this.t - KEEP_S);
    if (keep > 0) {
      this.frames.splice(0, keep);
      this.bufStart = this.frames[0].t_s;
    }
    this.pushScene(now);
  }

  /** Draw the frame at the time shown; `reset` (a seek) draws its angle history again. */
  show(reset) {
    const slider = $("#replay-slider");
    if (!this.sliding) slider.value = String(this.t);          // (not under the operator's drag)
    $("#replay-time").textContent = `${fmt(this.t, 1)} / ${fmt(this.meta.duration_s, 1)} s`;
    $("#replay-bar").dataset.t = String(this.t);
    const k = frameAt(this.frames, this.t);
    if (k < 0) return;
    const frame = this.frames[k];
    if (reset) {
      const from = frameAt(this.frames, this.t - 30);
      this.app.dashboard.replayFrames(this.frames.slice(Math.max(0, from), k + 1), { reset: true });
    } else if (frame !== this.shown) {
      const prev = this.shown ? this.frames.indexOf(this.shown) : -1;
      this.app.dashboard.replayFrames(this.frames.slice(prev >= 0 && prev < k ? prev + 1 : k, k + 1));
    }
    this.shown = frame;
    $("#replay-bar").dataset.frameT = String(frame.t_s);
  }

  logEventsUpTo(t) {
    while (this.eventIndex < this.events.length && this.events[this.eventIndex].t_s <= t + 1e-9) {
      const ev = this.events[this.eventIndex++];
      this.app.log(eventLevel(ev), `replay ${fmt(ev.t_s, 1)} s: ${ev.kind} ${ev.message}`, { replay: true });
    }
  }

  status(text) {
    $("#replay-status").textContent = text;
  }

  drawMarks() {
    const d = this.meta.duration_s || 1;
    // (events before the first snapshot or after the last one at the ends)
    $("#replay-marks").replaceChildren(...this.events.map((e) => h(`span.${eventLevel(e)}`, {
      style: `left:${(100 * Math.min(Math.max(e.t_s, 0), d)) / d}%`, title: `${fmt(e.t_s, 1)} s: ${e.kind} ${e.message}` })));
  }

  // ---------------------------------------------------------------- the 3D view
  /** What the scene draws of a frame (PUT /api/console/replay's `frame`). */
  static sceneFrame(f) {
    const classes = Array.isArray(f.tension_classes) && f.tension_classes.length === 18
      && f.tension_classes.every((c) => CLASSES.has(c)) ? f.tension_classes : null;
    return {
      t_s: Math.max(0, f.t_s), measured_angles: f.measured_angles, desired_angles: f.desired_angles,
      table_measured: f.table_measured, table_desired: f.table_desired, measured_tensions: f.measured_tensions,
      tension_classes: classes,
    };
  }

  /** Send the frame shown to this console's 3D views (when it or the scene session changed). */
  pushScene(now) {
    const sc = this.scene;
    const sessionId = this.app.sceneSession;
    if (!sessionId || !this.shown || sc.inFlight || now - sc.at < SCENE_MS) return;
    if (sc.sent === this.shown && sc.session === sessionId) return;
    const frame = this.shown;
    sc.inFlight = true;
    sc.at = now;
    request("PUT", "/api/console/replay", { session: sessionId, frame: ReplayMode.sceneFrame(frame) })
      .then(() => { sc.sent = frame; sc.session = sessionId; sc.failed = false; })
      .catch((e) => {
        if (!sc.failed) this.app.log("warn", `the 3D view cannot show the replay: ${e.message}`, { replay: true });
        sc.failed = true;
        sc.sent = frame;                             // not again until the next frame
        sc.session = sessionId;
      })
      .finally(() => { sc.inFlight = false; });
  }

  /** The 3D views back to the live arm (after the update in flight, if any). */
  async sceneLeave() {
    const sc = this.scene;
    for (let i = 0; sc.inFlight && i < 50; i++) await new Promise((r) => setTimeout(r, 20));
    const sessionId = sc.session || this.app.sceneSession;
    sc.sent = null;
    sc.session = null;
    sc.failed = false;
    if (!sessionId || this.active) return;
    try {
      await request("PUT", "/api/console/replay", { session: sessionId, frame: null });
    } catch { /* a restarted service has no replay to end */ }
  }
}
