"""Tables, JSON and plots of the experiments (degrees at this edge, labelled)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from backend.experiments.protocols import caption, paper_ise
from backend.experiments.runner import CaseResult, ContinuousResult

ROW_NAMES = [f"joint {i}" for i in range(1, 7)]


def _fmt(v: float) -> str:
    return "   n/a  " if not np.isfinite(v) else f"{v:8.3f}"


def _plant_angles(res: CaseResult, mode: str) -> np.ndarray:
    """The angles (6, 2) deg the table shows for ``mode``: the plant's true ones when the run
    had them (the simulator), else the sensed ones."""
    truth = res.truth_deg.get(mode)
    return truth if truth is not None and np.isfinite(truth).any() else res.feedback_deg[mode]


def steady_table(protocol: str, results: list[CaseResult], modes: tuple[str, ...]) -> str:
    """Reference against the reached angles (deg) per mode, the paper's prototype beside each.

    The simulation's columns are the plant's **true** angles (what the robot really does), and
    each case's error line gives the sensed error beside the true one: the loops null the
    error of the angle sensors, which have calibration errors of their own. The paper's
    columns are its feedback (its sensors'), the only angles it reports.
    """
    lines = [f"{caption(protocol)} -- angles in degrees [alpha, beta]; sim = this simulation's true plant "
             f"angles, paper = the authors' prototype (its sensors)"]
    for k, res in enumerate(results):
        lines.append(f"\ncase {k + 1}")
        head = f"{'':8} {'reference':>18}"
        for m in modes:
            head += f" | {m + '-loop sim':>18} {m + '-loop paper':>18}"
        lines.append(head)
        for i in range(6):
            row = f"{ROW_NAMES[i]:8} {_fmt(res.reference_deg[i, 0])} {_fmt(res.reference_deg[i, 1])}  "
            for m in modes:
                sim = _plant_angles(res, m)[i]
                paper = res.paper_feedback_deg.get(m, np.full((6, 2), np.nan))[i]
                row += f" | {_fmt(sim[0])} {_fmt(sim[1])}  {_fmt(paper[0])} {_fmt(paper[1])}  "
            lines.append(row)
        for m in modes:
            if m in res.aborted:
                lines.append(f"  {m}-loop: {res.aborted[m]}")
        slack = [f"{m} C{int(np.argmin(res.min_tension[m])) + 1} {res.min_tension[m].min():.2f} N"
                 for m in modes if m in res.min_tension]
        if slack:
            lines.append("  smallest true tension during the move and settle: " + ", ".join(slack))
        err = "  max |error| deg:"
        for m in modes:
            true_err = np.abs(_plant_angles(res, m) - res.reference_deg).max()
            sensed_err = np.abs(res.feedback_deg[m] - res.reference_deg).max()
            paper_fb = res.paper_feedback_deg.get(m)
            paper_err = np.nanmax(np.abs(paper_fb - res.reference_deg)) if paper_fb is not None else np.nan
            err += f"  {m}: sim {true_err:.3f} true ({sensed_err:.3f} sensed), paper {paper_err:.3f};"
        lines.append(err)
    return "\n".join(lines)


def ise_table(result: ContinuousResult, modes: tuple[str, ...]) -> str:
    """ISE per angle of the true plant angles (the sensed ones' totals beside), the paper's beside."""
    paper = paper_ise()
    ise = result.ise_true or result.ise
    which = "true plant angles" if result.ise_true else "sensed angles"
    lines = [f"ISE of every joint angle over the continuous tip-following motion (eqs 35-36), deg^2 s, "
             f"sim = the {which}",
             f"{'':8}" + "".join(f" | {m + ' sim':>19} {m + ' paper':>19}" for m in modes)]
    for i in range(6):
        row = f"{ROW_NAMES[i]:8}"
        for m in modes:
            sim = ise[m][i]
            p = paper.get(m, np.full((6, 2), np.nan))[i]
            row += f" | {_fmt(sim[0])} {_fmt(sim[1])}  {_fmt(p[0])} {_fmt(p[1])} "
        lines.append(row)
    lines.append("  total: " + ", ".join(f"{m} {ise[m].sum():.4f}" for m in modes)
                 + (" (sensed: " + ", ".join(f"{m} {result.ise[m].sum():.4f}" for m in modes) + ")"
                    if result.ise_true else "")
                 + "  (paper: " + ", ".join(f"{m} {paper[m].sum():.3f}" for m in paper) + "; the paper's"
                 " prototype, its units and motion differ: compare the ratio between modes)")
    return "\n".join(lines)


def steady_json(results: list[CaseResult]) -> dict:
    def clean(a):
        return [[None if not np.isfinite(v) else float(v) for v in row] for row in np.asarray(a)]

    return {"cases": [{"reference_deg": r.reference_deg.tolist(),
                       "feedback_deg": {m: clean(v) for m, v in r.feedback_deg.items()},
                       "truth_deg": {m: clean(v) for m, v in r.truth_deg.items()},
                       "min_tension_n": {m: v.tolist() for m, v in r.min_tension.items()},
                       "aborted": dict(r.aborted)} for r in results]}


def continuous_json(result: ContinuousResult) -> dict:
    return {"cases": [], "ise": {m: v.tolist() for m, v in result.ise.items()},
            "ise_true": {m: v.tolist() for m, v in result.ise_true.items()},
            "duration_s": float(result.times[-1]) if len(result.times) else 0.0}


def plot_continuous(result: ContinuousResult, directory: Path) -> list[Path]:
    """PNGs like Figures 12-13: desired and measured angles, and their errors, against time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    t = result.times
    modes = list(result.measured_deg)
    fig, axes = plt.subplots(len(modes), 1, figsize=(9, 3.2 * len(modes)), sharex=True, squeeze=False)
    for ax, mode in zip(axes[:, 0], modes):
        for i in (3, 4, 5):
            line, = ax.plot(t, result.desired_deg[:, i, 0], lw=1.2, label=f"alpha_{i + 1} desired")
            ax.plot(t, result.measured_deg[mode][:, i, 0], lw=1.0, ls="--", color=line.get_color(),
                    label=f"alpha_({i + 1}) measured")
        ax.set_title(f"{mode}-loop: joint angles (Figure 12)")
        ax.set_ylabel("angle (deg)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=3)
    axes[-1, 0].set_xlabel("time (s)")
    fig.tight_layout()
    p = directory / "continuous_angles.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    fig, axes = plt.subplots(len(modes), 2, figsize=(11, 2.8 * len(modes)), sharex=True, sharey=True,
                             squeeze=False)
    colours = plt.cm.tab10(np.arange(6))
    for row, mode in enumerate(modes):
        err = result.measured_deg[mode] - result.desired_deg
        for k, name in enumerate(("alpha", "beta")):
            ax = axes[row, k]
            for i in range(6):
                ax.plot(t, err[:, i, k], lw=0.9, color=colours[i], label=f"{name}_{i + 1}")
            ax.set_title(f"{mode}-loop: {name} error (Figure 13)", fontsize=9)
            ax.set_ylabel("measured - desired (deg)")
            ax.grid(alpha=0.3)
            if row == 0:
                ax.legend(fontsize=7, ncol=3)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    fig.tight_layout()
    p = directory / "continuous_errors.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    return paths


def plot_steady(protocol: str, results: list[CaseResult], directory: Path) -> Path:
    """Bar chart of the steady-state error per joint angle and mode, sim beside paper."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    directory.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, len(results), figsize=(4.2 * len(results), 3.6), squeeze=False)
    labels = [f"{n}{i}" for i in range(1, 7) for n in ("a", "b")]
    x = np.arange(12)
    for k_case, (ax, res) in enumerate(zip(axes[0], results)):
        modes = list(res.feedback_deg)
        w = 0.8 / len(modes)
        for k, m in enumerate(modes):
            err = (_plant_angles(res, m) - res.reference_deg).ravel()
            ax.bar(x + k * w, err, w, label=f"{m} sim (true)")
        ax.set_xticks(x + 0.4 - w / 2, labels, fontsize=7)
        ax.set_ylabel("reached - reference (deg)")
        ax.set_title(f"case {k_case + 1}", fontsize=9)
        ax.grid(alpha=0.3, axis="y")
        ax.legend(fontsize=7)
    fig.suptitle(caption(protocol), fontsize=10)
    fig.tight_layout()
    p = directory / f"{protocol}_errors.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p
