// Control mode (open, single, dual loop) and the gains of eqs 29-34 (a preset or values).
import { get } from "./api.js";
import { $, $$, fmt, h, num, setAttr } from "./util.js";
import { cableResiduals } from "./jobs.js";

const GAINS = {
  k_pf: "force loop P (m/N)", k_df: "force loop D (m/N)", e1_clamp: "|e1| bound per period (m)",
  k_pp: "pose loop P", k_dp: "pose loop D", e2_clamp: "|e2| bound per period (m)",
  k_pa: "PID P", k_da: "PID D", k_ia: "PID I", rho: "history weight ρ (eq 33)",
};

// Units when the service sends no bounds (older service): the form still works, unchecked.
const UNITS = { k_pf: "m/N", k_df: "m/N", e1_clamp: "m", e2_clamp: "m" };

/** 4 significant digits, small values as 2.306e-5. */
function fmtBound(v) {
  const x = Number(Number(v).toPrecision(4));
  return x !== 0 && Math.abs(x) < 1e-3 ? x.toExponential() : String(x);
}

/** "[0, 3]" or "(0, 0.0001] m" for a bound {min, max, unit, min_exclusive}. */
function rangeText(b) {
  return `${b.min_exclusive ? "(" : "["}${fmtBound(b.min)}, ${fmtBound(b.max)}]${b.unit ? " " + b.unit : ""}`;
}

/** Why value v of a gain is out of its bound b, or "" when it is inside (or there is no bound). */
export function boundProblem(name, v, b) {
  if (!b || !Number.isFinite(b.min) || !Number.isFinite(b.max)) return "";
  const low = b.min_exclusive ? v <= b.min : v < b.min;
  if (!low && v <= b.max) return "";
  const unit = b.unit ? " " + b.unit : "";
  return `${name} = ${v}${unit} is outside ${rangeText(b)}: ${b.reason}`;
}

export class ControlPanel {
  constructor(app) {
    this.app = app;
    this.gains = null;
    this.bounds = {};                          // {name: {min, max, unit, reason, min_exclusive}} from the service
    this.presetInfo = {};                      // {name: {description, source, schedule_payloads_kg, covers_payload}}
    this.payloadKg = null;                     // the robot model's declared payload, kg (0: none)
    for (const b of $$("#mode-switch button")) {
      b.addEventListener("click", async () => {
        try {
          await app.call("POST", "/api/commands/mode", { mode: b.dataset.mode }, { what: "mode switch" });
          app.log("info", `mode → ${b.dataset.mode}`);
        } catch { /* reported */ }
      });
    }
    const cfg = app.config;
    $("#robot-model").textContent = cfg.robot_model + (cfg.robot_params_file ? ` — ${cfg.robot_params_file}` : "");
    const cal = cfg.robot_calibration;
    if (cal) {
      $("#robot-calibration").replaceChildren(
        h("div.hint", { text: `calibrated from ${cal.source}, ${cal.created.replace("T", " ").replace("+00:00", " UTC")}; ${cal.poses} poses` }),
        h("div.hint", { text: `residual RMS ${fmt(cal.residual_rms_nominal * 1e6, 1)} µm nominal → ${fmt(cal.residual_rms * 1e6, 1)} µm calibrated; ${cal.identified} parameters identified, ${cal.weakly_determined} weakly, ${cal.not_identified} not identifiable` }),
        h("details.sub", {}, h("summary", { text: "residual per cable" }), cableResiduals(cal.cable_residual_rms)));
    }
    const sel = $("#gain-preset");
    sel.replaceChildren(...app.config.gain_presets.map((p) => h("option", { value: p, text: p })));
    sel.addEventListener("change", () => this.describePreset());
    $("#gain-preset-apply").addEventListener("click", async () => {
      try {
        if (!sel.value) return;
        const r = await app.call("PUT", "/api/gains", { preset: sel.value }, { what: "gain preset" });
        await this.load();
        app.log("info", `gains: preset ${sel.value}`);
        this.showWarnings(r);
      } catch { /* reported */ }
    });
    $("#payload-declare").addEventListener("click", () => this.declarePayload());
    $("#gains-apply").addEventListener("click", () => this.apply());
    $("#gains-reload").addEventListener("click", () => this.load());
    app.frameListeners.push((s) => this.onFrame(s));
    this.load();
  }

  /** PUT /api/robot/payload with the entered mass (kg; 0 clears it); the model line and the gains follow. */
  async declarePayload() {
    const text = $("#payload-kg").value.trim();
    const mass = Number(text);
    if (text === "" || !Number.isFinite(mass)) {
      this.app.log("error", `payload: "${text}" is not a mass in kg`);
      return;
    }
    try {
      const r = await this.app.call("PUT", "/api/robot/payload", { mass_kg: mass }, { what: "payload" });
      $("#robot-model").textContent = r.robot_model;
      this.app.log("info", `payload declared: ${mass > 0 ? `${fmtBound(mass)} kg` : "none"}; gains in use ${r.gains_in_use}`);
      await this.load();
    } catch { /* reported */ }
  }

  onVisible(visible) {
    if (visible) this.load();
  }

  async load() {
    let r;
    try {
      r = await get("/api/gains");
    } catch {
      return;                                   // the service is starting
    }
    this.bounds = r.bounds && typeof r.bounds === "object" ? r.bounds : {};
    this.presetInfo = r.preset_info && typeof r.preset_info === "object" ? r.preset_info : {};
    this.payloadKg = Number.isFinite(r.payload_kg) ? r.payload_kg : null;
    this.render(r.gains);
    // every preset on offer now (gain files may have been added since the page loaded)
    const sel = $("#gain-preset");
    const names = Object.keys(r.presets);
    sel.replaceChildren(...names.map((p) => h("option", { value: p, text: this.presetInfo[p]?.schedule_payloads_kg ? `${p} (schedule)` : p })));
    // the preset the gains in use are (an older service sends no in_use: compare the values)
    const inUse = typeof r.in_use === "string" ? r.in_use
      : (Object.entries(r.presets).find(([, g]) => JSON.stringify(g) === JSON.stringify(r.gains)) || ["custom"])[0];
    if (names.includes(inUse)) sel.value = inUse;
    else {
      sel.prepend(h("option", { value: "", text: "(custom)", "data-custom": "1", disabled: true }));
      sel.value = "";
    }
    $("#gains-in-use").textContent = inUse;
    $("#gains-payload").textContent = this.payloadKg === null ? "–" : this.payloadKg > 0 ? `${fmtBound(this.payloadKg)} kg` : "none";
    if (this.payloadKg !== null && document.activeElement !== $("#payload-kg")) $("#payload-kg").value = String(this.payloadKg);
    const errors = Array.isArray(r.preset_errors) ? r.preset_errors.filter((e) => typeof e === "string") : [];
    $("#gain-preset-errors").replaceChildren(...errors.map((e) => h("div.gain-file-error", { text: `not offered: ${e}` })));
    this.describePreset();
  }

  /** Under the preset list: the selected preset's description, file and schedule (and at what payload). */
  describePreset() {
    const name = $("#gain-preset").value;
    const info = (this.presetInfo || {})[name];
    const parts = [];
    if (info) {
      if (info.description) parts.push(info.description);
      const kg = info.schedule_payloads_kg;
      if (Array.isArray(kg) && kg.length) {
        const at = this.payloadKg === null ? ""
          : `; applied at ${this.payloadKg > 0 ? `the declared ${fmtBound(this.payloadKg)} kg` : "0 kg (no payload declared)"}` +
            (info.covers_payload === false ? ", outside them: the nearest end's gains" : "");
        parts.push(`schedule at payloads ${kg.map(fmtBound).join(", ")} kg${at}`);
      }
      parts.push(info.source ? `file ${info.source}` : "built in");
    }
    $("#gain-preset-note").textContent = parts.join(" · ");
  }

  render(gains) {
    this.gains = gains;
    const rows = Object.entries(GAINS).map(([name, what]) => {
      const v = gains[name];
      const perCable = Array.isArray(v);
      const b = this.bounds[name];
      const unit = b ? b.unit : UNITS[name] || "";
      const input = h("input.num", { type: "text", inputmode: "decimal", id: `gain-${name}`, "aria-label": name,
        value: perCable ? "" : String(v), placeholder: perCable ? `per cable ${Math.min(...v).toPrecision(3)}…${Math.max(...v).toPrecision(3)}` : "",
        min: b ? String(b.min) : undefined, max: b ? String(b.max) : undefined,
        title: b ? `${name} in ${rangeText(b)}: ${b.reason}` : undefined });
      input.dataset.original = perCable ? "" : String(v);
      input.addEventListener("input", () => this.check(name, input));
      const tip = b ? `${what}; allowed ${rangeText(b)}: ${b.reason}` : what;
      return h("tr", { title: tip }, h("td", {}, h("code", { text: name })),
        h("td", {}, input, unit ? h("span.unit", { text: ` ${unit}` }) : null),
        h("td.hint", { text: b ? `${what}, ${rangeText(b)}` : what }));
    });
    rows.push(h("tr", {}, h("td", {}, h("code", { text: "preload" })),
      h("td", {}, h("input", { type: "checkbox", id: "gain-preload", checked: gains.preload })),
      h("td.hint", { text: "haul in each cable by its expected stretch" })));
    $("#gain-rows").replaceChildren(...rows);
  }

  /** Mark an input whose value is not a number or out of its bound; returns the problem or "". */
  check(name, input) {
    let problem = "";
    if (input.value.trim() !== "" && input.value !== input.dataset.original) {
      const v = num(input);
      problem = Number.isFinite(v) ? boundProblem(name, v, this.bounds[name]) : `${name}: not a number`;
    }
    input.classList.toggle("invalid", Boolean(problem));
    input.setAttribute("aria-invalid", String(Boolean(problem)));
    return problem;
  }

  async apply() {
    const gains = {};
    for (const name of Object.keys(GAINS)) {
      const input = $(`#gain-${name}`);
      if (input.value.trim() === "" || input.value === input.dataset.original) continue;
      const problem = this.check(name, input);
      if (problem) {
        this.app.notify(`Not sent: ${problem}`, "bad", 12);
        input.focus();
        return;
      }
      gains[name] = num(input);
    }
    const preload = $("#gain-preload").checked;
    if (this.gains && preload !== this.gains.preload) gains.preload = preload;
    if (!Object.keys(gains).length) {
      this.app.notify("No gain changed.", "info", 3);
      return;
    }
    try {
      const r = await this.app.call("PUT", "/api/gains", { gains }, { what: "gains" });
      await this.load();
      this.app.log("info", `gains: ${Object.entries(gains).map(([k, v]) => `${k}=${v}`).join(", ")}`);
      this.showWarnings(r);
    } catch { /* reported */ }
  }

  /** The advisory warnings of a PUT /api/gains answer (accepted gains beyond measured limits). */
  showWarnings(r) {
    const warnings = r && Array.isArray(r.warnings) ? r.warnings.filter((w) => typeof w === "string") : [];
    for (const w of warnings) this.app.log("warn", `gains: ${w}`);
    if (warnings.length) this.app.notify(`Gains accepted with ${warnings.length === 1 ? "a warning" : `${warnings.length} warnings`}: ${warnings.join(" · ")}`, "warn", 20);
  }

  onFrame(s) {
    for (const b of $$("#mode-switch button")) setAttr(b, "aria-pressed", String(b.dataset.mode === s.mode));
  }
}
