// The operator console: header (e-stop, state, lease, connection, sign-in), the embedded viser
// 3D scene, the live dashboard and the side panels, and the replay of a recording in the
// dashboard and the 3D view (replay.js). Plain ES modules, no build step.
import { ApiError, Telemetry, get, post, del, request, session } from "./api.js";
import { Dashboard } from "./dashboard.js";
import { JointsPanel } from "./joints.js";
import { PathPanel } from "./path.js";
import { TeleopPanel } from "./teleop.js";
import { ControlPanel } from "./control.js";
import { JobsPanel } from "./jobs.js";
import { ReplayMode } from "./replay.js";
import { $, $$, fmtTime, h, setAttr, setClass, setText } from "./util.js";

const LOG_MAX = 300;

class App {
  constructor(config) {
    this.config = config;
    this.snap = null;
    this.prev = null;
    this.auth = { authenticated: false, holdsLease: false, lease: null };
    this.scene = { waypoints: [], obstacles: [], view: {}, mode: "view", version: -1 };
    this.sceneListeners = [];
    this.frameListeners = [];
    this.lastFrameAt = 0;
    this.connected = false;
    this.noticeTimer = null;
    this.tab = "joints";
  }

  // ---------------------------------------------------------------- start
  start() {
    this.setupScene();
    this.dashboard = new Dashboard(this.config);
    this.panels = {
      joints: new JointsPanel(this), path: new PathPanel(this), teleop: new TeleopPanel(this),
      control: new ControlPanel(this), jobs: new JobsPanel(this),
    };
    this.replay = new ReplayMode(this);
    this.setupHeader();
    this.setupTabs();
    this.setupKeyboard();
    this.setupSignin();
    this.telemetry = new Telemetry({
      rate: 20,
      onFrame: (s) => this.onFrame(s),
      onStatus: (st) => {
        this.onConnection(st.connected);
        if (st.mismatch && st.mismatch.length) {
          this.log("warn", `the service speaks another version of the telemetry (${st.mismatch.slice(0, 3).join(", ")}`
            + `${st.mismatch.length > 3 ? ", ..." : ""}): reload the page`);
        }
      },
    });
    this.telemetry.start();
    this.refreshAuth();
    this.refreshScene();
    setInterval(() => this.refreshAuth(), 2000);
    setInterval(() => this.refreshScene(), 1000);
    setInterval(() => this.checkStale(), 500);
    this.log("info", "console loaded");
  }

  setupScene() {
    const frame = $("#scene");
    if (!this.config.scene_path) {
      frame.hidden = true;
      $(".scene-tools").hidden = true;
      $("#scene-off").hidden = false;
      return;
    }
    // ?sceneDpr=0.5 renders the 3D view at a lower resolution (a weak GPU, or software WebGL);
    // ?sceneMaxFps=N and ?sceneAntialias=1|0 set its frame cap and multisampling
    // (frontend/scene-software.js: without a GPU, 6 frames/s (24 while the camera moves) and none);
    // ?sceneHost=<another name of this machine> loads it from another site, which the browser
    // renders in a process of its own: with software WebGL the panels then stay responsive
    const params = new URLSearchParams(location.search);
    const sceneParams = new URLSearchParams();
    const number = /^\d*\.?\d+$/;
    for (const [ours, viewParam] of [["sceneDpr", "fixedDpr"], ["sceneMaxFps", "maxFps"], ["sceneAntialias", "antialias"]]) {
      const value = params.get(ours);
      if (value && number.test(value)) sceneParams.set(viewParam, value);
    }
    const query = sceneParams.toString();
    this.sceneQuery = query ? `?${query}` : "";
    const host = params.get("sceneHost");
    this.sceneOrigin = host && /^[A-Za-z0-9.-]+$/.test(host)
      ? `${location.protocol}//${host}${location.port ? ":" + location.port : ""}` : "";
    this.sceneSession = null;
    this.sceneBoundTo = undefined;
    // the 3D view is served on this origin, so Esc (e-stop) works while it has the keyboard too;
    // its other keys (WASD, arrows) stay the camera's
    frame.addEventListener("load", () => {
      try {
        frame.contentWindow.addEventListener("keydown", (ev) => {
          if (ev.key !== "Escape") return;
          ev.preventDefault();
          this.estop();
        }, true);
      } catch { /* not loaded from this origin */ }
    });
  }

  /**
   * Point the 3D view at a scene session that acts for this console's lease (a view only without
   * the token): the service lets drags and clicks act only through such a session. Called when
   * the token or the lease changes; the view reloads only when its session does.
   */
  async syncScene() {
    if (!this.config.scene_path) return;
    const bound = `${session.token ? "t" : ""}:${session.lease}`;
    if (bound === this.sceneBoundTo) return;
    this.sceneBoundTo = bound;
    let path = this.config.scene_path;
    if (session.token) {
      try {
        const out = await post("/api/console/scene-session", this.sceneSession ? { session: this.sceneSession } : {});
        this.sceneSession = out.session;
        this.sceneFailures = 0;
        path = out.path;
      } catch (e) {
        this.sceneBoundTo = undefined;
        if (e.status === 404 && this.sceneSession) {           // the service restarted: a new session
          this.sceneSession = null;
          return this.syncScene();
        }
        if (this.sceneSession) return;                          // keep the view it has; retried later
        // no session yet: a view-only scene now would load twice (seconds of software WebGL)
        // when the retry succeeds; only a refused token, or repeated failures, show it
        this.sceneFailures = (this.sceneFailures || 0) + 1;
        if (e.status !== 401 && e.status !== 403 && this.sceneFailures < 3) return;
        if (this.sceneFailures === 3) this.log("warn", `the 3D view shows without control: ${e.message}`);
      }
    }
    const src = this.sceneOrigin + path + this.sceneQuery;
    const frame = $("#scene");
    if (frame.getAttribute("src") !== src) frame.src = src;
    $("#scene-link").href = this.sceneOrigin + this.config.scene_path + this.sceneQuery;
  }

  // ---------------------------------------------------------------- telemetry
  /** The commanded tip, world frame [x, y, z] m (the service sends the joint centres with every
   *  frame); the straight arm's at the table's start before the first frame. */
  commandedTip() {
    const centres = this.snap && this.snap.joint_centres_desired;
    return centres ? centres[centres.length - 1] : [0.7, 0, 0];
  }

  /** A live frame: the header and the alarms always; the dashboard draws it unless a replay is shown. */
  onFrame(s) {
    this.prev = this.snap;
    this.snap = s;
    this.lastFrameAt = performance.now();
    this.dashboard.onFrame(s);
    this.detectAlarms(this.prev, s);
    this.renderHeader(s);
    for (const fn of this.frameListeners) fn(s);
  }

  onConnection(connected) {
    if (connected !== this.connected) {
      this.log(connected ? "good" : "bad", connected ? "telemetry connected" : "telemetry connection lost");
    }
    this.connected = connected;
    this.renderConnection();
  }

  checkStale() {
    this.renderConnection();
  }

  renderConnection() {
    const el = $("#conn");
    const age = performance.now() - this.lastFrameAt;
    const stale = this.connected && age > 1500;
    setClass(el, `conn ${!this.connected ? "down" : stale ? "down" : "live"}`);
    setText(el.querySelector(".conn-text"), !this.connected ? "disconnected"
      : stale ? `stale ${(age / 1000).toFixed(0)} s` : `live ${this.dashboard.fps.toFixed(0)} Hz`);
    if (!this.connected || stale) {
      const chip = $("#loop-state");
      setClass(chip, "chip stale");
      setText(chip, "no data");
    }
  }

  renderHeader(s) {
    const chip = $("#loop-state");
    const label = { running: "running", estop: "E-STOP", protective_stop: "protective stop", idle: "idle", stopped: "stopped" };
    setClass(chip, `chip ${s.state}`);
    const tensioning = s.state === "running" && s.tensioning;
    setText(chip, tensioning ? "tensioning up" : label[s.state] || s.state);
    setAttr(chip, "title", tensioning ? "the cables are being tensioned (start-up or after a reset): moves wait, teleoperation is refused" : "");
    setAttr(chip, "data-state", s.state);
    const mode = $("#mode-chip");
    setText(mode, `mode ${s.mode}`);
    setAttr(mode, "data-mode", s.mode);
    const faults = $("#faults");
    const items = [...(s.trips || []), ...(s.faults || [])];
    setText(faults, items.length ? items.map((t) => t.message).join(" · ") : "no faults");
    setAttr(faults, "title", items.length ? items.map((t) => `${t.code}: ${t.message}`).join("\n") : "no trips, no driver faults");
    faults.classList.toggle("bad", items.length > 0);
    $("#estop").classList.toggle("latched", s.state === "estop");
  }

  detectAlarms(prev, s) {
    if (!prev) {
      if (s.state !== "running") this.log("warn", `the control loop is ${s.state}`);
      return;
    }
    if (prev.state !== s.state) {
      const bad = s.state === "estop" || s.state === "protective_stop";
      const why = (s.trips || []).map((t) => t.message).join("; ");
      this.log(bad ? "bad" : s.state === "running" ? "good" : "warn", `loop ${prev.state} → ${s.state}${why ? ": " + why : ""}`);
    }
    const prevFaults = new Set((prev.faults || []).map((f) => f.code));
    for (const f of s.faults || []) if (!prevFaults.has(f.code)) this.log("bad", `driver fault ${f.code}: ${f.message}`);
    const prevTrips = new Set((prev.trips || []).map((t) => t.code + t.message));
    if (prev.state === s.state) {
      for (const t of s.trips || []) if (!prevTrips.has(t.code + t.message)) this.log("bad", `trip ${t.code}: ${t.message}`);
    }
    const pp = (prev.tension_problems || []).join("|"), sp = (s.tension_problems || []).join("|");
    if (sp && sp !== pp) this.log("warn", `tensions: ${s.tension_problems.join("; ")}`);
    if (s.state === "running" && prev.tension_classes && s.tension_classes) {
      for (let j = 0; j < 18; j++) {
        const a = prev.tension_classes[j], b = s.tension_classes[j];
        if (a !== b && (b === "slack" || b === "overload")) {
          this.log(b === "overload" ? "bad" : "warn", `C${j + 1} ${b} (${(s.measured_tensions[j] ?? 0).toFixed(1)} N)`);
        }
      }
    }
  }

  // ---------------------------------------------------------------- log and notices
  /** An entry of the alarm and event log (bad and warn ones in the dashboard's alarms too);
   *  `replay`: it is about the recording replayed, not the live robot (marked so). */
  log(level, text, { replay = false } = {}) {
    const li = h(`li.${level}${replay ? ".replay" : ""}`, {}, h("time", { text: fmtTime(Date.now() / 1000) }), text);
    const log = $("#log");
    log.prepend(li);
    while (log.children.length > LOG_MAX) log.lastChild.remove();
    if (level === "bad" || level === "warn") {
      const mini = $("#alarms-mini");
      const copy = li.cloneNode(true);
      copy.title = text;
      mini.prepend(copy);
      while (mini.children.length > 6) mini.lastChild.remove();
    }
  }

  notify(text, level = "info", seconds = 8) {
    const n = $("#notice");
    n.textContent = text;
    n.className = `notice ${level}`;
    n.hidden = false;
    clearTimeout(this.noticeTimer);
    this.noticeTimer = setTimeout(() => { n.hidden = true; }, seconds * 1000);
  }

  /** A command: reports errors to the operator (and the log), then rethrows. */
  async call(method, path, body, { what } = {}) {
    try {
      return await request(method, path, body);
    } catch (e) {
      const name = what || `${method} ${path}`;
      if (e instanceof ApiError && e.status === 401) {
        this.notify("The operator token was refused: sign in again.", "bad");
        this.refreshAuth();
      } else if (e instanceof ApiError && e.status === 403) {
        this.notify(`Not allowed: ${e.message}`, "bad");
        this.refreshAuth();
      } else {
        this.notify(`${name}: ${e.message}`, "bad");
      }
      this.log("bad", `${name}: ${e.message}`);
      throw e;
    }
  }

  // ---------------------------------------------------------------- auth
  async refreshAuth() {
    const seq = (this.authSeq = (this.authSeq || 0) + 1);
    const sentToken = session.token, sentLease = session.lease;
    let who;
    try {
      who = await get("/api/auth/whoami");
    } catch {
      return;
    }
    if (seq !== this.authSeq) return;              // a newer answer is on its way
    if (sentToken !== session.token || sentLease !== session.lease) return this.refreshAuth();
    if (!who.authenticated && session.token) {
      session.token = "";
      session.lease = "";
    }
    if (who.authenticated && session.lease && !who.holds_lease) {
      if (this.auth.holdsLease) this.log("warn", `the control lease was lost${who.lease ? " to " + who.lease.operator : ""}`);
      session.lease = "";
    }
    this.auth = { authenticated: who.authenticated, holdsLease: who.holds_lease, lease: who.lease };
    this.renderAuth();
    this.syncScene();
  }

  renderAuth() {
    const { authenticated, holdsLease, lease } = this.auth;
    document.body.classList.toggle("readonly", !authenticated);
    document.body.classList.toggle("has-lease", holdsLease);
    const info = $("#lease-info");
    info.textContent = lease ? `lease: ${lease.operator}${holdsLease ? " (you)" : ""}` : "lease: free";
    info.title = lease ? `control lease held by ${lease.operator} since ${fmtTime(lease.since)}` : "nobody holds the control lease";
    info.classList.toggle("mine", holdsLease);
    $("#who").textContent = authenticated ? session.operator || "operator" : "read-only";
    $("#take-control").hidden = !authenticated || holdsLease;
    $("#release").hidden = !holdsLease;
    $("#signin").textContent = authenticated ? "Account" : "Sign in";
    $("#estop").title = authenticated
      ? "Emergency stop: drives off at once, latched until reset (key: Esc)"
      : "Emergency stop (needs the operator token: sign in) (key: Esc)";
    for (const p of Object.values(this.panels)) p.onAuth?.(this.auth);
  }

  async takeLease(takeover = false) {
    const operator = session.operator || "operator";
    try {
      const lease = await post("/api/auth/lease", { operator, takeover });
      session.lease = lease.lease_id;
      this.log("good", `control lease taken by ${operator}${takeover ? " (takeover)" : ""}`);
      this.notify("You hold the control lease.", "good", 4);
    } catch (e) {
      if (e.status === 409 && !takeover) {
        const holder = e.message.match(/held by '([^']+)'/);
        if (confirm(`The control lease is held by ${holder ? holder[1] : "another operator"}. Take it over?`)) {
          return this.takeLease(true);
        }
      } else {
        this.notify(`Taking the lease: ${e.message}`, "bad");
      }
    }
    await this.refreshAuth();
  }

  setupSignin() {
    const dlg = $("#signin-dialog");
    $("#signin").addEventListener("click", () => {
      $("#signin-operator").value = session.operator;
      $("#signin-token").value = session.token;
      $("#signin-error").hidden = true;
      $("#signout").hidden = !this.auth.authenticated;
      dlg.showModal();
    });
    $("#signin-form").addEventListener("submit", async (ev) => {
      if (ev.submitter && ev.submitter.value !== "ok") return;
      ev.preventDefault();
      session.operator = $("#signin-operator").value.trim();
      session.token = $("#signin-token").value.trim();
      let who;
      try {
        who = await get("/api/auth/whoami");
      } catch (e) {
        who = { authenticated: false };
      }
      if (!who.authenticated) {
        session.token = "";
        const err = $("#signin-error");
        err.textContent = "That token is not the operator token.";
        err.hidden = false;
        return;
      }
      dlg.close();
      this.log("good", `signed in as ${session.operator}`);
      if ($("#signin-take").checked) await this.takeLease(false);
      else await this.refreshAuth();
    });
    $("#signout").addEventListener("click", async () => {
      if (this.auth.holdsLease) {
        try { await del("/api/auth/lease"); } catch { /* lapsed already */ }
      }
      session.token = "";
      session.lease = "";
      dlg.close();
      this.log("info", "signed out");
      await this.refreshAuth();
    });
    $("#take-control").addEventListener("click", () => this.takeLease(false));
    $("#release").addEventListener("click", async () => {
      try { await del("/api/auth/lease"); } catch { /* already gone */ }
      session.lease = "";
      this.log("info", "control lease released");
      await this.refreshAuth();
    });
  }

  // ---------------------------------------------------------------- header buttons
  setupHeader() {
    $("#estop").addEventListener("click", () => this.estop());
    $("#reset").addEventListener("click", async () => {
      try {
        await this.call("POST", "/api/commands/reset", undefined, { what: "reset" });
        this.log("info", "reset requested");
      } catch { /* reported */ }
    });
    $("#alarms-more").addEventListener("click", () => this.showTab("log"));
    $("#layers-toggle").addEventListener("click", () => {
      const box = $("#layers");
      box.hidden = !box.hidden;
      $("#layers-toggle").setAttribute("aria-expanded", String(!box.hidden));
    });
    for (const input of $$("#layers input[data-flag]")) {
      input.addEventListener("change", async () => {
        try {
          this.setScene(await this.call("PUT", "/api/console/view", { [input.dataset.flag]: input.checked },
                                        { what: "3D layers" }));
        } catch {
          input.checked = !input.checked;
        }
      });
    }
    this.sceneListeners.push((s) => {
      for (const input of $$("#layers input[data-flag]")) input.checked = Boolean(s.view[input.dataset.flag]);
    });
    for (const b of $$(".scene-tools button[data-view]")) {
      b.addEventListener("click", async () => {
        try { await this.call("POST", "/api/console/camera", { view: b.dataset.view }, { what: "3D view" }); } catch { /* reported */ }
      });
    }
    $("#log-clear").addEventListener("click", () => $("#log").replaceChildren());
  }

  async estop() {
    if (!session.token) {
      this.notify("The e-stop needs the operator token: sign in (or press the hardware e-stop).", "bad", 12);
      this.log("bad", "e-stop pressed without the operator token: refused");
      return;
    }
    this.panels.teleop.releaseAll();
    try {
      await request("POST", "/api/commands/estop", { reason: `e-stop pressed in the console by ${session.operator || "operator"}` });
      this.log("bad", "E-STOP pressed");
      this.notify("E-stop latched: drives off. Reset when it is safe.", "bad", 10);
    } catch (e) {
      this.notify(`E-STOP FAILED: ${e.message}`, "bad", 30);
      this.log("bad", `e-stop failed: ${e.message}`);
    }
  }

  // ---------------------------------------------------------------- tabs and keyboard
  setupTabs() {
    for (const b of $$(".tabs button")) b.addEventListener("click", () => this.showTab(b.dataset.tab));
  }

  showTab(name) {
    this.tab = name;
    for (const b of $$(".tabs button")) b.setAttribute("aria-selected", String(b.dataset.tab === name));
    for (const p of $$(".panel")) p.hidden = p.id !== `panel-${name}`;
    for (const [k, p] of Object.entries(this.panels)) p.onVisible?.(k === name);
  }

  setupKeyboard() {
    window.addEventListener("keydown", (ev) => this.onKeyDown(ev), true);
    window.addEventListener("keyup", (ev) => this.panels.teleop.onKey(ev, false), true);
    window.addEventListener("blur", () => this.panels.teleop.releaseAll());
  }

  onKeyDown(ev) {
    if (ev.key === "Escape") {
      ev.preventDefault();
      this.estop();
      return;
    }
    if (ev.altKey && /^[1-6]$/.test(ev.key)) {
      ev.preventDefault();
      this.showTab(["joints", "path", "teleop", "control", "jobs", "log"][Number(ev.key) - 1]);
      return;
    }
    const inField = typeof ev.target?.closest === "function" && ev.target.closest("input, select, textarea, dialog");
    if (inField) return;
    if (ev.key === "?") {
      this.showTab("log");
      return;
    }
    if (this.replay.active) return;                 // no teleoperation keys while a replay is shown
    this.panels.teleop.onKey(ev, true);
  }

  // ---------------------------------------------------------------- shared scene state
  async refreshScene() {
    let s;
    try {
      s = await get("/api/console/scene");
    } catch {
      return;
    }
    this.setScene(s);
  }

  setScene(s) {
    const changed = s.version !== this.scene.version || s.mode !== this.scene.mode;
    this.scene = s;
    if (changed) for (const fn of this.sceneListeners) fn(s);
  }
}

async function main() {
  let config;
  for (let attempt = 0; ; attempt++) {
    try {
      config = await get("/api/console/config");
      break;
    } catch (e) {
      $("#faults").textContent = `waiting for the service: ${e.message}`;
      await new Promise((r) => setTimeout(r, Math.min(500 * (attempt + 1), 3000)));
    }
  }
  const app = new App(config);
  window.csrConsole = app;          // for the browser tests and the curious
  app.start();
}

main();
