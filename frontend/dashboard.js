// The live dashboard: cable tension bars (T_pre and T_max marked), desired against measured joint
// angles over a bounded history (uPlot), loop statistics. Fed by telemetry snapshots.
import { $, deg, fmt, h, mm } from "./util.js";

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
      r.row.className = `tbar ${cls}${j % 6 === 0 && j > 0 ? " group-start" : ""}`;
      r.row.dataset.value = t === null ? "" : t.toFixed(3);
      r.fill.style.width = `${this.x(t ?? 0)}%`;
      r.val.textContent = t === null ? "–" : t.toFixed(1);
      const d = desired ? desired[j] : null;
      r.desired.style.left = d === null || d === undefined ? "-10px" : `calc(${this.x(d)}% - 1px)`;
    }
  }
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
    this.data = series.map(() => []);
    const size = this.size();
    this.plot = new uPlot({
      width: size.width, height: size.height, series, legend: { show: false },
      cursor: { drag: { x: false, y: false }, points: { show: false } },
      scales: { x: { time: false }, y: { range: (u, lo, hi) => this.range(lo, hi) } },
      axes: [
        { size: 16, font: "10px system-ui", ticks: { size: 3 }, values: (u, vals) => vals.map((v) => `${v.toFixed(0)} s`) },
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

  push(t, measured, desired) {
    this.data[0].push(t);
    for (let i = 0; i < 6; i++) {
      this.data[1 + 2 * i].push(measured ? deg(measured[i][this.which]) : null);
      this.data[2 + 2 * i].push(desired ? deg(desired[i][this.which]) : null);
    }
    const cut = this.data[0].findIndex((x) => x >= t - HISTORY_S);
    if (cut > 0) for (const a of this.data) a.splice(0, cut);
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
    this.t0 = null;
    this.lastDraw = 0;
    this.fps = 0;
    this._count = 0;
    this._countStart = performance.now();
    this.latest = null;
  }

  onFrame(s) {
    this.latest = s;
    this._count += 1;
    const now = performance.now();
    if (now - this._countStart > 1000) {
      this.fps = (1000 * this._count) / (now - this._countStart);
      this._count = 0;
      this._countStart = now;
    }
    if (this.t0 === null || s.time < this.t0) this.t0 = s.time;
    const t = s.time - this.t0;
    this.alpha.push(t, s.measured_angles, s.desired_angles);
    this.beta.push(t, s.measured_angles, s.desired_angles);
    if (now - this.lastDraw < 100) return;           // draw at 10 Hz at most
    this.lastDraw = now;
    this.bars.update(s.measured_tensions, s.desired_tensions, s.tension_classes);
    const stamp = $("#tension-stamp");
    stamp.textContent = `t = ${s.time.toFixed(2)} s`;
    stamp.dataset.tick = String(s.tick);
    this.alpha.draw();
    this.beta.draw();
    this.drawStats(s);
  }

  drawStats(s) {
    const st = s.stats || {};
    const ms = (v) => (v === undefined || v === null ? "–" : (v * 1000).toFixed(2));
    const rows = [
      ["period", `${ms(st.period_p50)} · ${ms(st.period_p99)}`],
      ["jitter", `p99 ${ms(st.jitter_p99)}`],
      ["compute", `${ms(st.compute_p50)} · ${ms(st.compute_p99)}`],
      ["overruns", `${st.overruns ?? "–"}`],
      ["ticks", `${st.ticks ?? s.tick}`],
      ["telemetry", `${this.fps.toFixed(0)} Hz`],
      ["table", `${fmt(mm(s.table_measured), 1)} mm`],
    ];
    $("#loop-stats").replaceChildren(...rows.flatMap(([k, v]) => [h("dt", { text: k }), h("dd", { text: v })]));
  }
}
