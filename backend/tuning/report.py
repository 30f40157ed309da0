"""The tune's report: the found gains against others on held-out robots, as a table, JSON and PNG.

:func:`compare` runs gain sets on robots the search never saw (Ray tasks, as the trials);
:func:`summary` reduces each set's results to the figures the issue's targets name (worst
true-angle steady-state error, longest settling of Table 5's cases, worst continuous ISE, smallest
tension, all feasible); :func:`plot` draws the optimisation history, the parameter importances and
the comparison. Degrees at this edge, labelled.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from backend.tuning.evaluate import Protocol, Robot, RobotResult
from backend.tuning.study import TrialRecord, evaluate_task, ray_session
from model.gain_files import GainPreset
from model.gains import ControlGains

#: the protocol of the held-out comparison: the search's cases, all of Table 5's, the whole motion
HELD_OUT_PROTOCOL = Protocol(cases=("single-joint:3", "multi-pitch:2", "multi-yaw:2",
                                    "composite:1", "composite:2", "composite:3"))
TABLE5 = ("composite:1", "composite:2", "composite:3")


def _gains_on(spec: ControlGains | GainPreset, robot: Robot) -> ControlGains:
    if isinstance(spec, ControlGains):
        return spec
    return spec.for_payload(robot.payload_kg if robot.declared else 0.0)


def compare(gain_sets: dict[str, ControlGains | GainPreset], robots: list[Robot],
            protocol: Protocol = HELD_OUT_PROTOCOL, *, address: str | None = None,
            workers: int | None = None, should_stop=None) -> dict[str, list[RobotResult]]:
    """Every gain set on every robot (a schedule at the robot's declared payload): name -> results.
    ``should_stop()`` true cancels what still runs and raises InterruptedError."""
    import ray

    with ray_session(address, workers):
        remote = ray.remote(num_cpus=1, max_retries=0)(evaluate_task)
        refs = {remote.remote(_gains_on(g, r).model_dump(mode="json"), r, protocol): (name, k)
                for name, g in gain_sets.items() for k, r in enumerate(robots)}
        out = {name: [None] * len(robots) for name in gain_sets}
        pending = list(refs)
        while pending:
            if should_stop is not None and should_stop():
                for ref in pending:
                    ray.cancel(ref)
                raise InterruptedError("the comparison was stopped; the preset is written, run csr tune again "
                                       "with the same name for the report")
            done, pending = ray.wait(pending, num_returns=1, timeout=1.0)
            for ref in done:
                name, k = refs[ref]
                out[name][k] = RobotResult.from_json(ray.get(ref))
    return out


def summary(results: list[RobotResult]) -> dict:
    """The figures of one gain set over its robots (worst over them; None where none ran)."""
    ok = [r for r in results if r.feasible]

    def worst(values, fn=max):
        values = [v for v in values if v is not None and np.isfinite(v)]
        return float(fn(values)) if values else None

    table5 = [c["settling_s"] for r in ok for k, c in r.per_case.items() if k in TABLE5]
    return {"feasible": len(ok) == len(results),
            "infeasible": [f"{r.robot}: {r.reason}" for r in results if not r.feasible],
            "steady_error_deg": worst(r.steady_error_deg for r in ok),
            "table5_settling_s": worst(table5),
            "settling_s": worst(r.settling_s for r in ok),
            "ise_deg2s": worst(r.ise_deg2s for r in ok),
            "ise_sensed_deg2s": worst(r.ise_sensed_deg2s for r in ok),
            "min_tension_n": worst((r.min_tension_n for r in ok), min),
            "max_tension_n": worst(r.max_tension_n for r in ok)}


def comparison_table(summaries: dict[str, dict], reference: str = "tuned") -> str:
    """A text table of :func:`summary` per gain set, with the ratio to ``reference`` (x better)."""
    cols = [("steady_error_deg", "worst error deg"), ("table5_settling_s", "Table 5 settling s"),
            ("ise_sensed_deg2s", "ISE sensed deg^2 s"), ("ise_deg2s", "ISE true deg^2 s"),
            ("min_tension_n", "min tension N")]
    lines = [f"{'gains':24}" + "".join(f" {title:>20}" for _, title in cols) + "  feasible"]
    ref = summaries.get(reference)
    for name, s in summaries.items():
        row = f"{name:24}"
        for key, _ in cols:
            v = s.get(key)
            cell = "n/a" if v is None else f"{v:.4g}"
            if ref and name != reference and s["feasible"] and v and ref.get(key) and key != "min_tension_n":
                cell += f" ({ref[key] / v:.2f}x)"
            row += f" {cell:>20}"
        row += "  " + ("yes" if s["feasible"] else "NO: " + "; ".join(s["infeasible"]))
        lines.append(row)
    lines.append(f"  (n.nnx: {reference}'s figure over this one's: above 1 is better; worst over the robots)")
    return "\n".join(lines)


def importances(study) -> dict[str, float]:
    """Parameter importances of the study's complete trials (PED-ANOVA); {} with too few trials."""
    import optuna

    try:
        return {k: float(v) for k, v in optuna.importance.get_param_importances(
            study, evaluator=optuna.importance.PedAnovaImportanceEvaluator()).items()}
    except (RuntimeError, ValueError, ZeroDivisionError):
        return {}


def plot(path: Path, trials: list[TrialRecord], importance: dict[str, float],
         summaries: dict[str, dict] | None = None, title: str = "") -> Path:
    """A PNG: the objective per trial with the best so far, the importances, the comparison."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = 2 + (1 if summaries else 0)
    fig, axes = plt.subplots(1, panels, figsize=(5.2 * panels, 4.2))
    ax = axes[0]
    best, best_so_far = math.inf, []
    for t in trials:
        if t.feasible and t.value is not None:
            best = min(best, t.value)
        best_so_far.append(best if math.isfinite(best) else np.nan)
    n = [t.number for t in trials]
    for state, style in (("complete", dict(c="tab:blue", marker="o")), ("pruned", dict(c="tab:gray", marker=".")),
                         ("infeasible", dict(c="tab:red", marker="x"))):
        sel = [t for t in trials if t.state == state and t.value is not None]
        if state == "infeasible":
            top = np.nanmax(best_so_far) * 3 if np.isfinite(np.nanmax(best_so_far + [np.nan])) else 1.0
            ax.scatter([t.number for t in sel], [top] * len(sel), label=f"infeasible ({len(sel)})", **style)
        else:
            ax.scatter([t.number for t in sel], [t.value for t in sel], label=f"{state} ({len(sel)})", s=14, **style)
    ax.step(n, best_so_far, where="post", c="k", label="best feasible so far")
    ax.set_yscale("log")
    ax.set_xlabel("trial")
    ax.set_ylabel("objective (worst robot; lower is better)")
    ax.set_title("optimisation history")
    ax.legend(fontsize=8)
    ax = axes[1]
    if importance:
        names = list(importance)[::-1]
        ax.barh(names, [importance[k] for k in names], color="tab:green")
    else:
        ax.text(0.5, 0.5, "too few trials", ha="center", transform=ax.transAxes)
    ax.set_xlabel("importance (PED-ANOVA)")
    ax.set_title("parameter importances")
    if summaries:
        ax = axes[2]
        keys = [("steady_error_deg", "error\ndeg"), ("table5_settling_s", "Table 5\nsettling s"),
                ("ise_sensed_deg2s", "ISE sensed\ndeg² s"), ("ise_deg2s", "ISE true\ndeg² s")]
        x = np.arange(len(keys))
        width = 0.8 / max(1, len(summaries))
        for k, (name, s) in enumerate(summaries.items()):
            label = name if s["feasible"] else f"{name}: stopped on {len(s['infeasible'])} robot(s)"
            ax.bar(x + k * width, [s.get(key) or np.nan for key, _ in keys], width, label=label,
                   hatch=None if s["feasible"] else "//", alpha=1.0 if s["feasible"] else 0.5)
        ax.set_xticks(x + 0.4 - width / 2, [t for _, t in keys])
        ax.set_yscale("log")
        ax.set_title("held-out robots (worst over those that finished)")
        ax.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
