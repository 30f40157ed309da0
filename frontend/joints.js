// Joint targets: 12 sliders with numeric entry inside the joint limits, applied as one synchronised
// move; home (the straight arm); jogging the sliding table. Degrees and millimetres here, SI on the wire.
import { $, deg, fmt, h, mm, num, rad, setText } from "./util.js";

export class JointsPanel {
  constructor(app) {
    this.app = app;
    this.limits = app.config.joint_limits.map((j) => j.map(([lo, hi]) => [deg(lo), deg(hi)]));
    this.inputs = [];           // [i][k] = {range, number, meas}
    this.synced = false;        // targets set from the reference once
    this.edited = false;
    const body = $("#joint-rows");
    for (let i = 0; i < 6; i++) {
      const pair = [];
      for (let k = 0; k < 2; k++) {
        const [lo, hi] = this.limits[i][k];
        const name = `${k ? "β" : "α"}${i + 1}`;
        const id = `j-${k ? "b" : "a"}${i + 1}`;
        const range = h("input", { type: "range", id, min: lo.toFixed(1), max: hi.toFixed(1), step: "0.1", value: "0",
                                   "aria-label": `${name} target (deg)`, title: `${name}: ${lo.toFixed(1)} to ${hi.toFixed(1)} deg` });
        const number = h("input.num", { type: "number", id: `${id}-num`, min: lo.toFixed(1), max: hi.toFixed(1), step: "0.1",
                                        value: "0", "aria-label": `${name} target (deg)` });
        const meas = h("td.meas", { id: `${id}-meas`, text: "–" });
        range.addEventListener("input", () => { number.value = range.value; this.edited = true; this.validate(); });
        number.addEventListener("input", () => {
          const v = num(number);
          if (Number.isFinite(v)) range.value = String(v);
          this.edited = true;
          this.validate();
        });
        number.addEventListener("keydown", (ev) => { if (ev.key === "Enter") this.apply(); });
        body.append(h(`tr.${k ? "beta" : "alpha"}`, {}, h("td.jname", { text: name }), h("td", {}, range),
                      h("td", {}, number), meas));
        pair.push({ range, number, meas });
      }
      this.inputs.push(pair);
    }
    $("#apply-joints").addEventListener("click", () => this.apply());
    $("#home").addEventListener("click", () => { this.setTargets(null); this.apply(); });
    $("#from-measured").addEventListener("click", () => {
      if (this.app.snap) this.setTargets(this.app.snap.measured_angles);
    });
    $("#hold").addEventListener("click", async () => {
      try { await app.call("POST", "/api/commands/hold", undefined, { what: "hold" }); } catch { /* reported */ }
    });
    const [tlo, thi] = app.config.table_travel.map(mm);
    const tableInput = $("#table-target");
    tableInput.min = String(tlo);
    tableInput.max = String(thi);
    tableInput.addEventListener("input", () => { this.tableEdited = true; this.validate(); });
    $("#jog-minus").addEventListener("click", () => this.jog(-1));
    $("#jog-plus").addEventListener("click", () => this.jog(+1));
    app.frameListeners.push((s) => this.onFrame(s));
    this.lastMeas = 0;
  }

  /** Targets (deg) from angles in rad (6 x [a, b]); null: the straight arm. */
  setTargets(angles) {
    for (let i = 0; i < 6; i++) for (let k = 0; k < 2; k++) {
      const v = angles ? deg(angles[i][k]) : 0;
      const { range, number } = this.inputs[i][k];
      range.value = v.toFixed(1);
      number.value = v.toFixed(1);
    }
    this.edited = true;
    this.validate();
  }

  targets() {
    return this.inputs.map((pair) => pair.map(({ number }) => num(number)));
  }

  /** Every target inside its limits and the table inside its travel; else say which is not. */
  validate() {
    const problems = [];
    for (let i = 0; i < 6; i++) for (let k = 0; k < 2; k++) {
      const { number } = this.inputs[i][k];
      const v = num(number);
      const [lo, hi] = this.limits[i][k];
      const bad = !Number.isFinite(v) || v < lo - 1e-9 || v > hi + 1e-9;
      number.classList.toggle("invalid", bad);
      if (bad) problems.push(`${k ? "β" : "α"}${i + 1} must be within ${lo.toFixed(1)}…${hi.toFixed(1)} deg`);
    }
    const t = $("#table-target");
    const [tlo, thi] = this.app.config.table_travel.map(mm);
    const tv = num(t);
    const tBad = t.value !== "" && (!Number.isFinite(tv) || tv < tlo || tv > thi);
    t.classList.toggle("invalid", tBad);
    if (tBad) problems.push(`the table target must be within ${tlo}…${thi} mm`);
    const err = $("#joint-error");
    err.textContent = problems.join("; ");
    err.hidden = problems.length === 0;
    $("#apply-joints").disabled = problems.length > 0;
    return problems.length === 0;
  }

  async apply() {
    if (!this.validate()) return;
    const angles = this.targets().map((pair) => pair.map(rad));
    const body = { angles };
    const t = $("#table-target");
    if (this.tableEdited && t.value !== "") body.table = num(t) / 1000;
    try {
      await this.app.call("POST", "/api/commands/joint-target", body, { what: "joint move" });
      this.app.log("info", `joint move to [${this.targets().flat().map((v) => v.toFixed(1)).join(", ")}] deg`
                           + (body.table !== undefined ? `, table ${mm(body.table).toFixed(0)} mm` : ""));
      this.edited = false;
      this.tableEdited = false;
    } catch { /* reported */ }
  }

  async jog(sign) {
    const s = this.app.snap;
    if (!s) return;
    const step = Number($("#jog-step").value) / 1000;
    const [lo, hi] = this.app.config.table_travel;
    const table = Math.min(hi, Math.max(lo, s.table_desired + sign * step));
    try {
      await this.app.call("POST", "/api/commands/joint-target", { angles: s.desired_angles, table }, { what: "table jog" });
      $("#table-target").value = mm(table).toFixed(0);
      this.app.log("info", `table jog to ${mm(table).toFixed(0)} mm`);
    } catch { /* reported */ }
  }

  onFrame(s) {
    if (!this.synced) {
      this.synced = true;
      this.setTargets(s.desired_angles);
      this.edited = false;
      $("#table-target").value = mm(s.table_desired).toFixed(0);
    }
    const now = performance.now();
    if (now - this.lastMeas < 200) return;
    this.lastMeas = now;
    for (let i = 0; i < 6; i++) for (let k = 0; k < 2; k++) {
      const v = s.measured_angles[i][k];
      const cell = this.inputs[i][k].meas;
      setText(cell, v === null ? "–" : deg(v).toFixed(1));
      const target = num(this.inputs[i][k].number);
      cell.classList.toggle("off", v !== null && Number.isFinite(target) && Math.abs(deg(v) - target) > 0.5);
    }
    setText($("#table-measured"), `${fmt(mm(s.table_measured), 1)} mm`);
    if (!this.tableEdited && document.activeElement !== $("#table-target")) {
      $("#table-target").value = mm(s.table_desired).toFixed(0);
    }
  }
}
