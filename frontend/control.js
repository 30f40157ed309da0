// Control mode (open, single, dual loop) and the gains of eqs 29-34 (a preset or values).
import { get } from "./api.js";
import { $, $$, h, num } from "./util.js";

const GAINS = {
  k_pf: "force loop P (m/N)", k_df: "force loop D (m/N)", e1_clamp: "|e1| bound per period (m)",
  k_pp: "pose loop P", k_dp: "pose loop D", e2_clamp: "|e2| bound per period (m)",
  k_pa: "PID P", k_da: "PID D", k_ia: "PID I", rho: "history weight ρ (eq 33)",
};

export class ControlPanel {
  constructor(app) {
    this.app = app;
    this.gains = null;
    for (const b of $$("#mode-switch button")) {
      b.addEventListener("click", async () => {
        try {
          await app.call("POST", "/api/commands/mode", { mode: b.dataset.mode }, { what: "mode switch" });
          app.log("info", `mode → ${b.dataset.mode}`);
        } catch { /* reported */ }
      });
    }
    const sel = $("#gain-preset");
    sel.replaceChildren(...app.config.gain_presets.map((p) => h("option", { value: p, text: p })));
    $("#gain-preset-apply").addEventListener("click", async () => {
      try {
        if (!sel.value) return;
        await app.call("PUT", "/api/gains", { preset: sel.value }, { what: "gain preset" });
        await this.load();
        app.log("info", `gains: preset ${sel.value}`);
      } catch { /* reported */ }
    });
    $("#gains-apply").addEventListener("click", () => this.apply());
    $("#gains-reload").addEventListener("click", () => this.load());
    app.frameListeners.push((s) => this.onFrame(s));
    this.load();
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
    this.render(r.gains);
    // show the preset the gains in use are, if they are one
    const same = Object.entries(r.presets).find(([, g]) => JSON.stringify(g) === JSON.stringify(r.gains));
    const sel = $("#gain-preset");
    $$("#gain-preset option[data-custom]").forEach((o) => o.remove());
    if (same) sel.value = same[0];
    else {
      sel.prepend(h("option", { value: "", text: "(custom)", "data-custom": "1", disabled: true }));
      sel.value = "";
    }
  }

  render(gains) {
    this.gains = gains;
    const rows = Object.entries(GAINS).map(([name, what]) => {
      const v = gains[name];
      const perCable = Array.isArray(v);
      const input = h("input.num", { type: "text", inputmode: "decimal", id: `gain-${name}`, "aria-label": name,
        value: perCable ? "" : String(v), placeholder: perCable ? `per cable ${Math.min(...v).toPrecision(3)}…${Math.max(...v).toPrecision(3)}` : "" });
      input.dataset.original = perCable ? "" : String(v);
      return h("tr", { title: what }, h("td", {}, h("code", { text: name })), h("td", {}, input), h("td.hint", { text: what }));
    });
    rows.push(h("tr", {}, h("td", {}, h("code", { text: "preload" })),
      h("td", {}, h("input", { type: "checkbox", id: "gain-preload", checked: gains.preload })),
      h("td.hint", { text: "haul in each cable by its expected stretch" })));
    $("#gain-rows").replaceChildren(...rows);
  }

  async apply() {
    const gains = {};
    for (const name of Object.keys(GAINS)) {
      const input = $(`#gain-${name}`);
      if (input.value.trim() === "" || input.value === input.dataset.original) continue;
      const v = num(input);
      if (!Number.isFinite(v)) {
        this.app.notify(`${name}: not a number`, "bad");
        return;
      }
      gains[name] = v;
    }
    const preload = $("#gain-preload").checked;
    if (this.gains && preload !== this.gains.preload) gains.preload = preload;
    if (!Object.keys(gains).length) {
      this.app.notify("No gain changed.", "info", 3);
      return;
    }
    try {
      await this.app.call("PUT", "/api/gains", { gains }, { what: "gains" });
      await this.load();
      this.app.log("info", `gains: ${Object.entries(gains).map(([k, v]) => `${k}=${v}`).join(", ")}`);
    } catch { /* reported */ }
  }

  onFrame(s) {
    for (const b of $$("#mode-switch button")) b.setAttribute("aria-pressed", String(b.dataset.mode === s.mode));
  }
}
