// The live dashboard: cable tension bars (T_pre and T_max marked), desired against measured joint
// angles over a bounded history (uPlot) and the measured angles as numbers, loop statistics. Fed
// by telemetry snapshots; in replay mode (replay.js) by the recording's frames instead, while the
// live history keeps growing behind them for the return to live.
import { $, deg, fmt, h, mm, setClass, setStyle, setText, StampRate } from "./util.js";

const HISTORY_S = 30;                 // s of angle history kept
const JOINT_COLOURS = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf"];

export class TensionBars {
  constructor(root, { pretension, maxTension }) {
    this.root = root;
    this.tPre = pretension;
    this.tMax = maxTension;
    this.rows = [];
    root.replaceChildren();
    for (let j = 0; j < 18; j++) {
      const fill = h("div.fill");
      const desired = h("div.desired", { title: "desired tension T_T" });
      const track = h("div.track", {}, fill, desired,
        h("div.tmark.pre", { style: `left:${this.x(this.tPre)}%` }),
        h("div.tmark.max", { style: `left:${this.x(this.tMax)}%` }));
      const val = h("span.val", { text: "–" });
      const joint = (j % 6) + 1;
      const row = h("div.tbar", { dataset: { cable: String(j + 1) }, title: `C${j + 1}: ends on Link ${joint}, drives joint ${joint}` },
        h("span.name", { text: `C${j + 1}` }), track, val);
      if (j % 6 === 0 && j > 0) row.classList.add("group-start");
      root.append(row);
      this.rows.push({ row, fill, desired, val });
    }
    const ticks = [[0, "0"], [50, "50"]].filter(([v]) => v < 0.5 * this.tMax)
      .map(([v, label]) => h("span", { style: `left:${this.x(v)}%`, text: label }));
    const axis = h("div.tbar.taxis-row", {}, h("span.name"),
      h("div.ticks", {}, ...ticks,
        h("span.pre", { style: `left:${this.x(this.tPre)}%`, text: `T_pre ${this.tPre}` }),
        h("span.max", { style: `left:${this.x(this.tMax)}%`, text: `T_max ${this.tMax}` })),
      h("span"));
    root.append(axis);
  }

  /** Position (%) of a tension on the bars: a square-root scale, so 5-50 N is readable beside T_max. */
  x(t) {
    return Math.min(100, 100 * Math.sqrt(Math.max(t, 0) / (1.08 * this.tMax)));
  }

  /** Measured and desired tensions (18) N, and the service's tension class of each cable. */
  update(measured, desired, classes) {
    for (let j = 0; j < 18; j++) {
      const t = measured[j];
      const r = this.rows[j];
      const cls = classes ? classes[j] : "nominal";
      setClass(r.row, `tbar ${cls}${j % 6 === 0 && j > 0 ? " group-start" : ""}`);
      r.row.dataset.value = t === null ? "" : t.toFixed(3);
      setStyle(r.fill, "width", `${this.x(t ?? 0).toFixed(1)}%`);      // 0.1 % of a bar: a fifth of a pixel
      setText(r.val, t === null ? "–" : t.toFixed(1));
      const d = desired ? desired[j] : null;
      setStyle(r.desired, "left", d === null || d === undefined ? "-10px" : `calc(${this.x(d).toFixed(1)}% - 1px)`);
    }
  }
}

/** Decimals the ticks of an axis need (0.25 s apart: 2; 5 s apart: 0). */
function stepDigits(vals) {
  const step = vals.length > 1 ? Math.abs(vals[1] - vals[0]) : 1;
  let d = 0;
  while (d < 3 && Math.abs(step * 10 ** d - Math.round(step * 10 ** d)) > 1e-6) d++;
  return d;
}

/** Desired (dashed) against measured (solid) angles of the six joints, one chart for alpha or beta. */
class AngleChart {
  constructor(root, which) {
    this.root = root;
    this.which = which;                 // 0: alpha, 1: beta
    const series = [{ label: "t" }];
    for (let i = 0; i < 6; i++) {
      series.push({ label: `${which ? "β" : "α"}${i + 1}`, stroke: JOINT_COLOURS[i], width: 1.4, points: { show: false } });
      series.push({ label: `${which ? "β" : "α"}${i + 1} desired`, stroke: JOINT_COLOURS[i], width: 1, dash: [4, 3],
                    points: { show: false } });
    }
    this.sets = { live: series.map(() => []), replay: series.map(() => []) };
    this.data = this.sets.live;        // the set drawn
    const size = this.size();
    this.plot = new uPlot({
      width: size.width, height: size.height, series, legend: { show: false },
      cursor: { drag: { x: false, y: false }, points: { show: false } },
      scales: { x: { time: false }, y: { range: (u, lo, hi) => this.range(lo, hi) } },
      axes: [
        { size: 16, font: "10px system-ui", ticks: { size: 3 },
          values: (u, vals) => vals.map((v) => `${v.toFixed(stepDigits(vals))} s`) },
        { size: 34, font: "10px system-ui", ticks: { size: 3 }, label: which ? "β (deg)" : "α (deg)", labelSize: 12,
          labelFont: "bold 10px system-ui" },
      ],
    }, this.data, root);
    new ResizeObserver(() => this.plot.setSize(this.size())).observe(root);
  }

  size() {
    const r = this.root.getBoundingClientRect();
    return { width: Math.max(120, Math.floor(r.width)), height: Math.max(60, Math.floor(r.height)) };
  }

  range(lo, hi) {
    if (!Number.isFinite(lo) || !Number.isFinite(hi)) return [-1, 1];
    const pad = Math.max(0.5, 0.08 * (hi - lo));
    return [lo - pad, hi + pad];
  }

  /** Add a sample to a history ("live" or "replay"): t s, angles 6 x [alpha, beta] rad. */
  push(t, measured, desired, set = "live") {
    const data = this.sets[set];
    data[0].push(t);
    for (let i = 0; i < 6; i++) {
      data[1 + 2 * i].push(measured ? deg(measured[i][this.which]) : null);
      data[2 + 2 * i].push(desired ? deg(desired[i][this.which]) : null);
    }
    const cut = data[0].findIndex((x) => x >= t - HISTORY_S);
    if (cut > 0) for (const a of data) a.splice(0, cut);
  }

  /** Draw this history from now on. */
  show(set) {
    this.data = this.sets[set];
  }

  clear(set) {
    for (const a of this.sets[set]) a.length = 0;
  }

  draw() {
    const t = this.data[0];
    if (!t.length) return;
    const end = t[t.length - 1];
    this.plot.setData(this.data, false);
    this.plot.setScale("x", { min: Math.max(t[0], end - HISTORY_S), max: Math.max(end, t[0] + 1) });
  }
}

export class Dashboard {
  constructor(config) {
    this.config = config;
    this.bars = new TensionBars($("#tension-bars"), {
      pretension: config.pretension, maxTension: config.max_tension });
    this.alpha = new AngleChart($("#chart-alpha"), 0);
    this.beta = new AngleChart($("#chart-beta"), 1);
    $("#angle-legend").replaceChildren(...JOINT_COLOURS.map((c, i) => h("span", { style: `color:${c}`, text: `J${i + 1}` })));
    // the measured angles as numbers beside each chart, in the joints' colours
    this.readout = JOINT_COLOURS.map((c, i) => ["a", "b"].map((k) => {
      const el = h("span", { style: `color:${c}`, dataset: { angle: `${k}${i + 1}` }, text: "–",
                             title: `${k === "a" ? "α" : "β"}${i + 1} measured, deg` });
      $(k === "a" ? "#readout-alpha" : "#readout-beta").append(el);
      return el;
    }));
    this.replaying = false;
    this.t0 = null;
    this.lastDraw = 0;
    this.rate = new StampRate(1.0);     // of the live telemetry frames, by their stamps
    this.latest = null;
  }

  /** Hz, the live telemetry frames received, counted by their stamps. */
  get fps() {
    return this.rate.hz;
  }

  /** A live telemetry frame: counted and kept in the live history; drawn unless a replay is shown. */
  onFrame(s) {
    this.latest = s;
    // the rate the service sends at, from the frames' stamps: a burst after a blocked main thread
    // reads as what it is, not as 0 Hz and then 130 Hz
    this.rate.add(s.sent_time ?? s.wall_time ?? performance.now() / 1000);
    const now = performance.now();
    if (this.t0 === null || s.time < this.t0) this.t0 = s.time;
    const t = s.time - this.t0;
    this.alpha.push(t, s.measured_angles, s.desired_angles);
    this.beta.push(t, s.measured_angles, s.desired_angles);
    if (this.replaying || now - this.lastDraw < 100) return;           // draw at 10 Hz at most
    this.lastDraw = now;
    this.render(s, `t = ${s.time.toFixed(2)} s`);
    this.drawStats(s);
  }

  render(s, stampText) {
    this.bars.update(s.measured_tensions, s.desired_tensions, s.tension_classes);
    const stamp = $("#tension-stamp");
    stamp.textContent = stampText;
    stamp.dataset.tick = String(s.tick);
    this.readout.forEach((pair, i) => pair.forEach((el, k) => {
      const v = s.measured_angles[i][k];
      setText(el, v === null ? "–" : (deg(v) + 0).toFixed(1).replace(/^-(0\.0)$/, "$1"));
      el.dataset.value = v === null ? "" : String(v);
    }));
    this.alpha.draw();
    this.beta.draw();
  }

  // ---------------------------------------------------------------- replay (replay.js)
  /** Show the replay's frames from now on (the live ones are only kept). */
  startReplay() {
    this.replaying = true;
    for (const c of [this.alpha, this.beta]) { c.clear("replay"); c.show("replay"); }
  }

  /**
   * Replayed frames in time order (each with t_s, s in the recording), the last one shown;
   * `reset` starts the angle history again (a seek).
   */
  replayFrames(frames, { reset = false } = {}) {
    if (!this.replaying || !frames.length) return;
    for (const c of [this.alpha, this.beta]) {
      if (reset) c.clear("replay");
      for (const f of frames) c.push(f.t_s, f.measured_angles, f.desired_angles, "replay");
    }
    const s = frames[frames.length - 1];
    this.render(s, `at ${s.t_s.toFixed(2)} s`);
    $("#tension-stamp").dataset.replayT = String(s.t_s);
    this.drawStats(s, `${s.t_s.toFixed(2)} s`);
  }

  /** Back to the live frames (the live history kept meanwhile). */
  endReplay() {
    this.replaying = false;
    for (const c of [this.alpha, this.beta]) { c.show("live"); c.clear("replay"); }
    delete $("#tension-stamp").dataset.replayT;
    this.lastDraw = 0;
    if (this.latest) {
      this.render(this.latest, `t = ${this.latest.time.toFixed(2)} s`);
      this.drawStats(this.latest);
    }
  }

  /** The loop statistics of a frame; `replayAt` (a replayed frame's time) replaces the telemetry rate. */
  drawStats(s, replayAt = null) {
    const st = s.stats || {};
    const ms = (v) => (v === undefined || v === null ? "–" : (v * 1000).toFixed(2));
    const rows = [
      ["period", `${ms(st.period_p50)} · ${ms(st.period_p99)}`],
      ["jitter", `p99 ${ms(st.jitter_p99)}`],
      ["compute", `${ms(st.compute_p50)} · ${ms(st.compute_p99)}`],
      ["overruns", `${st.overruns ?? "–"}`],
      ["sensor holds", `${st.sensor_holds ?? "–"}`],
      ["ticks", `${st.ticks ?? s.tick}`],
      replayAt === null ? ["telemetry", `${this.fps.toFixed(0)} Hz`] : ["replay at", replayAt],
      ["table", `${fmt(mm(s.table_measured), 1)} mm`],
    ];
    const list = $("#loop-stats");
    if (list.children.length !== 2 * rows.length) {
      list.replaceChildren(...rows.flatMap(([k, v]) => [h("dt", { text: k }), h("dd", { text: v })]));
      return;
    }
    rows.forEach(([k, v], i) => {                 // in place: only what changed is laid out again
      setText(list.children[2 * i], k);
      setText(list.children[2 * i + 1], v);
    });
  }
}
