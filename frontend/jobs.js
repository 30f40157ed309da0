// Jobs (moves, paths, experiments, calibration, gain tuning): progress, cancel, results (an
// experiment's tables and plots, a tune's best objective per trial and its report); recordings to
// download or replay in the dashboard and the 3D view (replay.js).
import { get } from "./api.js";
import { $, fmt, fmtBytes, fmtTime, h } from "./util.js";

const MODE_COLOURS = { open: "#d62728", single: "#ff7f0e", dual: "#1f77b4" };
const ANGLES = ["α1", "β1", "α2", "β2", "α3", "β3", "α4", "β4", "α5", "β5", "α6", "β6"];

const SVG = "http://www.w3.org/2000/svg";
const LOAD_COLOURS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#8c564b"];

function svg(tag, attrs = {}, ...children) {
  const el = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs)) if (v !== undefined && v !== null) el.setAttribute(k, v);
  for (const c of children) if (c) el.append(c instanceof Node ? c : document.createTextNode(String(c)));
  return el;
}

/** "1, 2 3" -> [1, 2, 3]; null when an entry is not a number. */
export function numberList(text) {
  const parts = String(text).split(/[\s,;]+/).filter((t) => t !== "");
  const values = parts.map(Number);
  return values.every(Number.isFinite) ? values : null;
}

/** A tune's trials (history: {load_kg, number, state, value, best}) as an SVG: the best objective so
 * far per trial on a log scale (one line per payload), each trial's value a dot (pruned grey),
 * infeasible trials a red cross along the top. */
export function tunePlot(history, { width = 320, height = 120 } = {}) {
  const W = width, H = height, L = 38, R = 6, T = 8, B = 18;
  const root = svg("svg", { class: "tune-plot", viewBox: `0 0 ${W} ${H}`, width: W, height: H, role: "img",
                            "aria-label": "best objective so far per trial (log scale)" });
  const finite = (v) => typeof v === "number" && Number.isFinite(v) && v > 0;
  const shown = history.filter((e) => e.state !== "infeasible" && finite(e.value)).map((e) => e.value)
    .concat(history.filter((e) => finite(e.best)).map((e) => e.best));
  if (!history.length) {
    root.append(svg("text", { x: W / 2, y: H / 2, "text-anchor": "middle", class: "muted" }, "no trial yet"));
    return root;
  }
  let lo = shown.length ? Math.log10(Math.min(...shown)) : 0, hi = shown.length ? Math.log10(Math.max(...shown)) : 1;
  if (hi - lo < 0.1) { lo -= 0.05; hi += 0.05; }
  const pad = 0.05 * (hi - lo);
  lo -= pad; hi += pad;
  const n = history.length;
  const x = (i) => L + (n === 1 ? (W - L - R) / 2 : (i * (W - L - R)) / (n - 1));
  const y = (v) => T + (H - T - B) * (1 - (Math.log10(v) - lo) / (hi - lo));
  root.append(svg("rect", { x: L, y: T, width: W - L - R, height: H - T - B, class: "frame" }));
  for (const v of [10 ** hi, 10 ** ((lo + hi) / 2), 10 ** lo]) {
    root.append(svg("text", { x: L - 3, y: y(v) + 3, "text-anchor": "end", class: "tick" }, v.toPrecision(3)));
  }
  root.append(svg("text", { x: L, y: H - 4, class: "tick" }, "1"),
              svg("text", { x: W - R, y: H - 4, "text-anchor": "end", class: "tick" }, `trial ${n}`));
  const loads = [...new Set(history.map((e) => e.load_kg))];
  loads.forEach((load, k) => {
    const pts = history.map((e, i) => [i, e]).filter(([, e]) => e.load_kg === load && finite(e.best))
      .map(([i, e]) => `${x(i).toFixed(1)},${y(e.best).toFixed(1)}`);
    if (pts.length) root.append(svg("polyline", { points: pts.join(" "), class: "best", stroke: LOAD_COLOURS[k % 5] }));
  });
  history.forEach((e, i) => {
    if (e.state === "infeasible" || e.state === "failed") {
      const cx = x(i), cy = T + 4;
      root.append(svg("path", { d: `M${cx - 3},${cy - 3}L${cx + 3},${cy + 3}M${cx - 3},${cy + 3}L${cx + 3},${cy - 3}`,
                                class: e.state === "failed" ? "failed" : "infeasible" },
                      svg("title", {}, `trial ${e.number}: ${e.state}`)));
    } else if (finite(e.value)) {
      root.append(svg("circle", { cx: x(i).toFixed(1), cy: y(e.value).toFixed(1), r: 2.2, class: e.state },
                      svg("title", {}, `trial ${e.number}: ${e.state} ${e.value.toPrecision(4)}`)));
    }
  });
  return root;
}

/** The plot of a tune's trials with what its marks mean (and which line is which payload). */
function tuneFigure(history, loads) {
  const lines = loads.length > 1 ? loads.map((kg, k) => h("span", { style: `color:${LOAD_COLOURS[k % 5]}`, text: `— ${kg} kg` })) : [];
  return h("div.tune-figure", {}, tunePlot(history),
    h("div.hint", {}, "best objective so far per trial (log scale, lower is better); ● a trial's value (grey: pruned), × infeasible ", ...lines));
}

/** A calibration's residual RMS per cable (18 values, m) as labelled bars, in µm. */
export function cableResiduals(rms) {
  const top = Math.max(...rms, 1e-9);
  return h("div.cable-residuals", { title: "residual RMS of motor position per cable after the calibration, µm" },
    ...rms.map((v, j) => h("div.bar-row", {},
      h("span.bar-label", { text: `C${j + 1}` }),
      h("span.bar", { style: `width:${(100 * v / top).toFixed(1)}%` }),
      h("span.bar-value", { text: `${fmt(v * 1e6, 1)} µm` }))));
}

/** An objective value: 4 significant digits. */
function fmtObjective(v) {
  return typeof v === "number" && Number.isFinite(v) ? v.toPrecision(4) : "–";
}

export class JobsPanel {
  constructor(app) {
    this.app = app;
    this.visible = false;
    this.open = new Set();
    this.rendered = new Map();        // job id -> signature of what is drawn
    $("#exp-run").addEventListener("click", () => this.runExperiment());
    $("#cal-run").addEventListener("click", () => this.runCalibration());
    $("#tune-run").addEventListener("click", () => this.runTune());
    this.poll();
    // a job listing carries every result (plans, experiments): ask for it sparingly
    setInterval(() => this.poll(), 2500);
    setInterval(() => { if (this.visible) this.pollRecordings(); }, 4000);
  }

  onVisible(visible) {
    this.visible = visible;
    if (visible) {
      this.poll(true);
      this.pollRecordings();
    }
  }

  async poll(force = false) {
    if (!this.visible && !force) return;
    let jobs;
    try {
      jobs = (await get("/api/jobs?limit=10")).jobs;
    } catch {
      return;
    }
    const list = $("#job-list");
    const ids = jobs.map((j) => j.id);
    for (const el of Array.from(list.children)) if (!ids.includes(el.dataset.id)) el.remove();
    jobs.forEach((job, i) => {
      const sig = `${job.state}|${job.progress.toFixed(2)}|${job.message}|${this.open.has(job.id)}`;
      let el = list.querySelector(`[data-id="${job.id}"]`);
      if (el && this.rendered.get(job.id) === sig) return;
      const fresh = this.renderJob(job);
      if (el) el.replaceWith(fresh);
      else list.insertBefore(fresh, list.children[i] || null);
      this.rendered.set(job.id, sig);
    });
    if (!jobs.length) list.replaceChildren(h("li.hint", { text: "No jobs yet." }));
  }

  renderJob(job) {
    const active = job.state === "queued" || job.state === "running";
    const kind = job.kind === "tip_path" ? `tip path (${job.params.action})` : job.kind === "move_to" ? "move to"
      : job.kind === "calibrate" ? `calibration (${job.params.poses} poses)`
      : job.kind === "tune" ? `tune ${job.params.name} (${job.params.trials} trials${job.params.loads && job.params.loads.length > 1 ? ` × ${job.params.loads.length} loads` : ""})`
      : `${job.kind} ${job.params.protocol || ""}`;
    const head = h("div.job-head", {},
      h("span.job-kind", { text: kind, title: kind }), h(`span.chip.${job.state}`, { text: job.state }),
      active ? h("button.btn", { "data-needs": "lease", text: "Cancel", onclick: () => this.cancel(job.id) }) : null,
      !active ? h("button.btn", { text: this.open.has(job.id) ? "Hide" : "Result", onclick: () => this.toggle(job) }) : null);
    const li = h("li.job", { dataset: { id: job.id, state: job.state } }, head);
    if (active) li.append(h("div.progress", {}, h("div", { style: `width:${(100 * job.progress).toFixed(0)}%` })));
    const msg = job.error || job.message;
    li.append(h(`div.job-msg${job.error ? ".bad" : ""}`, {},
      h("span.job-id", { text: `${job.id} · ${fmtTime(job.created)}`, title: `by ${job.operator || "?"}` }), msg || ""));
    if (active && job.kind === "tune") li.append(this.tuneLive(job));
    else if (this.open.has(job.id)) li.append(this.renderResult(job));
    return li;
  }

  toggle(job) {
    if (this.open.has(job.id)) this.open.delete(job.id);
    else this.open.add(job.id);
    this.rendered.delete(job.id);
    this.poll(true);
  }

  async cancel(id) {
    try {
      await this.app.call("POST", `/api/jobs/${id}/cancel`, undefined, { what: "cancel job" });
      this.app.log("info", `job ${id} cancel requested`);
    } catch { /* reported */ }
    this.poll(true);
  }

  renderResult(job) {
    const box = h("div.job-result");
    const r = job.result;
    if (!r) {
      box.append(h("div.hint", { text: job.error ? "No result: the job failed." : "No result." }));
      return box;
    }
    if (job.kind === "move_to") {
      box.append(h("dl.stats.wide", {},
        h("dt", { text: "duration" }), h("dd", { text: `${fmt(r.duration, 1)} s` }),
        h("dt", { text: "max angle error" }), h("dd", { text: `${fmt(r.max_angle_error_deg, 3)} deg` })));
    } else if (job.kind === "tip_path") {
      box.append(h("dl.stats.wide", {},
        h("dt", { text: "duration" }), h("dd", { text: `${fmt(r.duration, 1)} s` }),
        h("dt", { text: "feasible" }), h("dd", { text: r.report && r.report.feasible ? "yes" : "no" }),
        r.max_angle_error_deg !== undefined ? [h("dt", { text: "arrival error" }), h("dd", { text: `${fmt(r.max_angle_error_deg, 3)} deg` })] : []),
        r.report && r.report.summary ? h("pre", { text: r.report.summary }) : null);
    } else if (job.kind === "calibrate") {
      box.append(h("dl.stats.wide", {},
        h("dt", { text: "residual RMS" }), h("dd", { text: `${fmt(r.residual_rms_nominal * 1e6, 1)} µm nominal → ${fmt(r.residual_rms * 1e6, 1)} µm calibrated` }),
        h("dt", { text: "parameters" }), h("dd", { text: `${r.identified} identified, ${r.weakly_determined} weakly determined, ${r.not_identified} not identifiable (left at nominal)` }),
        h("dt", { text: "model file" }), h("dd", { text: r.robot_params_file, title: r.use })),
        cableResiduals(r.cable_residual_rms),
        h("div.hint", {}, "Load it: ", h("code", { text: r.use })),
        h("pre", { text: r.report || "" }));
    } else if (job.kind === "tune") {
      this.tuneResult(job, box);
    } else if (job.kind === "experiment") {
      if (r.results && r.results.protocols) {
        for (const [protocol, data] of Object.entries(r.results.protocols)) box.append(this.experimentPlot(protocol, data));
      }
      box.append(h("pre", { text: r.report || "" }));
    } else {
      box.append(h("pre", { text: JSON.stringify(r, null, 1).slice(0, 4000) }));
    }
    if (job.recording) {
      box.append(h("div", {}, "recording: ", h("a", { href: `/api/recordings/${encodeURIComponent(job.recording)}`, download: job.recording, text: job.recording }),
        " ", this.replayButton(job.recording)));
    }
    return box;
  }

  /** Per joint angle and mode: the largest steady |reached - reference| (deg), or the ISE; of
   * the plant's true angles when the run has them (the simulator), else of the sensed ones. */
  experimentPlot(protocol, data) {
    const series = {};
    let label;
    if (data.ise) {
      const truth = data.ise_true && Object.keys(data.ise_true).length ? data.ise_true : null;
      label = `${protocol}: ISE per angle (deg² s, ${truth ? "true" : "sensed"} angles)`;
      for (const [mode, v] of Object.entries(truth || data.ise)) series[mode] = v.flat();
    } else {
      const truth = (data.cases || []).every((c) => c.truth_deg && Object.keys(c.truth_deg).length);
      label = `${protocol}: max steady |error| per angle (deg, ${truth ? "true" : "sensed"} angles)`;
      for (const c of data.cases || []) {
        for (const [mode, fb] of Object.entries(truth ? c.truth_deg : c.feedback_deg)) {
          const err = fb.flat().map((v, k) => (v === null ? null : Math.abs(v - c.reference_deg.flat()[k])));
          series[mode] = (series[mode] || err.map(() => 0)).map((x, k) => Math.max(x, err[k] ?? 0));
        }
      }
    }
    const div = h("div.exp-plot", {}, h("div.hint", { text: label }));
    const modes = Object.keys(series);
    if (!modes.length) return div;
    const x = ANGLES.map((_, k) => k + 1);
    const plotEl = h("div");
    div.append(plotEl);
    requestAnimationFrame(() => {
      const width = Math.max(240, plotEl.getBoundingClientRect().width || 300);
      new uPlot({
        width, height: 150, legend: { show: true }, cursor: { drag: { x: false, y: false } },
        scales: { x: { time: false, range: [0.5, 12.5] } },
        axes: [{ values: (u, vals) => vals.map((v) => ANGLES[Math.round(v) - 1] || ""), incrs: [1], size: 20, font: "10px system-ui" },
               { size: 50, font: "10px system-ui" }],
        series: [{ label: "angle" }, ...modes.map((m) => ({ label: m, stroke: MODE_COLOURS[m] || "#333", width: 1.5,
                                                         points: { show: true, size: 5 } }))],
      }, [x, ...modes.map((m) => series[m])], plotEl);
    });
    return div;
  }

  /** A running tune: trial k of N, the best so far, the last trial's state (and why), the plot. */
  tuneLive(job) {
    const r = job.result || {};
    const box = h("div.tune-live");
    const best = Object.entries(r.best || {});
    const last = r.last;
    box.append(h("div.tune-status", {},
      h("span", { text: r.stage === "comparing" ? "comparing on held-out robots" : `trial ${r.finished ?? 0} of ${r.trials ?? job.params.trials * (job.params.loads || [0]).length}` }),
      h("span", { text: best.length ? `best ${best.map(([kg, b]) => `${fmtObjective(b.value)} (trial ${b.number}${best.length > 1 ? `, ${kg} kg` : ""})`).join(", ")}`
                                    : "best: none feasible yet" })));
    if (last) {
      box.append(h(`div.tune-last.${last.state}`, { text: `last: trial ${last.number} ${last.state}` +
        (last.state !== "infeasible" && last.value !== null ? ` ${fmtObjective(last.value)}` : "") + (last.reason ? ` — ${last.reason}` : "") }));
    }
    box.append(tuneFigure(r.history || [], r.loads_kg || job.params.loads || []));
    return box;
  }

  tuneResult(job, box) {
    const r = job.result;
    const name = r.preset || job.params.name;
    if (job.state === "succeeded") {
      const best = Object.entries(r.best || {});
      box.append(h("div.tune-done", {}, "preset ", h("strong", { text: name }), " is now in the Control panel's list"),
        h("dl.stats.wide", {},
          h("dt", { text: "best objective" }), h("dd", { text: best.map(([kg, b]) => `${fmtObjective(b.value)} (trial ${b.number}${best.length > 1 ? `, ${kg} kg` : ""})`).join(", ") || "–" }),
          h("dt", { text: "trials" }), h("dd", { text: `${r.finished} of ${r.trials}` }),
          h("dt", { text: "preset file" }), h("dd", { text: r.preset_file || "–" }),
          h("dt", { text: "report" }), h("dd", { text: r.report_dir || "–" })));
    } else if (r.resume) {
      box.append(h("div.hint", { text: r.resume }));
    }
    box.append(tuneFigure(r.history || [], r.loads_kg || job.params.loads || []));
    if (job.state !== "succeeded") return;
    box.append(r.table ? h("pre.tune-table", { text: r.table })
      : h("div.hint", { text: "No held-out comparison (compare was off)." }));
    for (const [kg, url] of Object.entries(r.report_pngs || (r.report_png ? { "": r.report_png } : {}))) {
      box.append(h("img.tune-report", { src: `${url}${url.includes("?") ? "&" : "?"}v=${job.finished}`, alt: `report plot of tune ${name}${kg ? ` at ${kg} kg` : ""}` }));
    }
  }

  async runTune() {
    const seeds = numberList($("#tune-seeds").value), loads = numberList($("#tune-loads").value);
    if (!seeds || !loads) {
      this.app.notify(`${!seeds ? "seeds" : "loads (kg)"}: give numbers separated by commas`, "bad");
      return;
    }
    const body = {
      name: $("#tune-name").value.trim(), trials: Number($("#tune-trials").value), seeds, loads,
      ideal: $("#tune-ideal").checked, short: $("#tune-short").checked, compare: $("#tune-compare").checked,
    };
    try {
      const job = await this.app.call("POST", "/api/jobs/tune", body, { what: "tune" });
      this.app.log("info", `tune ${body.name} (${body.trials} trials) submitted as job ${job.id}`);
      this.open.add(job.id);                       // its result shows when it is done
      this.poll(true);
    } catch { /* reported */ }
  }

  async runCalibration() {
    const body = {
      poses: Number($("#cal-poses").value), amplitude_deg: Number($("#cal-amplitude").value),
      seed: Number($("#cal-seed").value) || 0, per_hole: $("#cal-per-hole").checked,
    };
    try {
      const job = await this.app.call("POST", "/api/jobs/calibrate", body, { what: "calibration" });
      this.app.log("info", `calibration (${body.poses} poses) submitted as job ${job.id}`);
      this.poll(true);
    } catch { /* reported */ }
  }

  async runExperiment() {
    const body = { protocol: $("#exp-protocol").value, mode: $("#exp-mode").value, seed: Number($("#exp-seed").value) || 0 };
    try {
      const job = await this.app.call("POST", "/api/jobs/experiment", body, { what: "experiment" });
      this.app.log("info", `experiment ${body.protocol} (${body.mode}) submitted as job ${job.id}`);
      this.poll(true);
    } catch { /* reported */ }
  }

  async pollRecordings() {
    let recs;
    try {
      recs = (await get("/api/recordings")).recordings;
    } catch {
      return;
    }
    const replaying = this.app.replay?.active ? this.app.replay.name : null;
    $("#recordings").replaceChildren(...recs.slice(0, 30).map((r) => h(`li${r.name === replaying ? ".replaying" : ""}`,
      { dataset: { name: r.name } },
      h("a", { href: `/api/recordings/${encodeURIComponent(r.name)}`, download: r.name, text: r.name, title: `download ${r.name}` }),
      h("span.meta", { text: `${fmtBytes(r.size)} · ${fmtTime(r.modified)}${r.active ? " · recording" : ""}` }),
      this.replayButton(r.name))));
    if (!recs.length) $("#recordings").append(h("li.hint", { text: "No recordings yet." }));
  }

  /** A button that shows the recording in the dashboard and the 3D view (replay mode). */
  replayButton(name) {
    return h("button.btn.replay-open", { text: "Replay", dataset: { recording: name },
      title: `replay ${name} in the dashboard and this console's 3D view (the live robot stays in the header)`,
      onclick: () => this.app.replay.open(name) });
  }

  /** Mark the recording being replayed in the list (null: none). */
  markReplaying(name) {
    for (const li of $("#recordings").children) li.classList.toggle("replaying", name !== null && li.dataset.name === name);
  }
}
