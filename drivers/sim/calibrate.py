"""Open-loop errors of a simulator preset against the paper's Tables 2-5.

Runs the nominal open-loop command (no feedback) for every reference of Tables 2-5 on a
preset and prints the errors of the true joint angles beside the paper's open-loop errors::

    .venv/bin/python -m drivers.sim.calibrate                 # prototype, seed 0
    .venv/bin/python -m drivers.sim.calibrate --preset ideal --seeds 0 1 2

Each case starts from a fresh plant: ramp to the straight arm's command, settle, ramp to the
target's command over ``--ramp`` s, settle ``--settle`` s, read the true angles.

``open_loop_command`` is the nominal open-loop cable command the tests use too (the control
package will own the real one): L_s = L_T - stretch, with L_T = C_s(A) - C_s(0) and the
preload ``stretch_j = T_j l_j / EA`` that hauls each cable in by its elastic stretch under the
model's static tensions T (``model.dynamics``), l_j its free length at the target
(l = path - stretch, so stretch = T path / (EA + T)).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from model.dynamics import static_tensions
from model.export import cable_length_offsets
from model.kinematics import cable_lengths
from model.params import RobotParams

from drivers.sim.config import SimConfig, load_config
from drivers.sim.plant import Plant

#: The paper's tables as data: ../shared/paper/tables.json beside the project, else the copy
#: the experiments package ships (backend/experiments/paper_tables.json).
_HERE = Path(__file__).resolve()
TABLES = next((p for p in (_HERE.parents[3] / "shared" / "paper" / "tables.json",
                           _HERE.parents[2] / "backend" / "experiments" / "paper_tables.json") if p.is_file()),
              _HERE.parents[3] / "shared" / "paper" / "tables.json")
TABLE_KEYS = ("single-joint", "multi-pitch", "multi-yaw", "composite")


def open_loop_command(angles, params: RobotParams, tensions=None) -> np.ndarray:
    """Nominal open-loop motor displacements L_s (18,) m for target ``angles`` (6, 2) rad.

    ``tensions`` (18,) N defaults to the model's static tensions at the target.
    """
    a = np.asarray(angles, dtype=float)
    c = cable_lengths(a, params)
    c0 = cable_lengths(np.zeros_like(a), params)
    t = static_tensions(a, params).tensions if tensions is None else np.asarray(tensions, dtype=float)
    path = params.cable_base_length + cable_length_offsets(params) + c
    stretch = t * path / (params.cable_axial_stiffness + t)
    return (c - c0) - stretch


def ramp_to(plant: Plant, goal: np.ndarray, duration: float, table=None) -> None:
    """Move the drive setpoints from where they are to ``goal`` along a cosine ramp."""
    start = plant.motor_setpoints
    n = max(1, int(round(duration / plant.dt)))
    chunk = 5                                                # setpoint update every 5 steps
    for k in range(chunk, n + chunk, chunk):
        s = min(1.0, k / n)
        plant.set_motor_setpoints(start + (goal - start) * (0.5 - 0.5 * np.cos(np.pi * s)))
        plant.step(chunk)


def run_open_loop(plant: Plant, angles, params: RobotParams | None = None, *, ramp: float = 1.5,
                  settle: float = 1.0, from_straight: bool = True) -> np.ndarray:
    """Drive ``plant`` open loop to ``angles`` (6, 2) rad; returns the true angles at rest."""
    params = plant.config.robot if params is None else params
    if not plant.drives_on:
        plant.set_drives(True)
    if from_straight:
        ramp_to(plant, open_loop_command(np.zeros((6, 2)), params), 0.5)
        plant.advance(0.3)
    ramp_to(plant, open_loop_command(angles, params), ramp)
    plant.advance(settle)
    return plant.truth().angles


def paper_cases(path: Path = TABLES):
    """(table key, case index, reference (6, 2) rad, paper open-loop feedback (6, 2) rad)."""
    data = json.loads(Path(path).read_text())
    for key in TABLE_KEYS:
        for k, case in enumerate(data[key]["cases"]):
            ref = np.radians(np.array(case["reference_deg"], dtype=float))
            fb = np.array([[np.nan if v is None else v for v in row] for row in case["feedback_deg"]["open"]])
            yield key, k, ref, np.radians(fb)


def summarise(ref: np.ndarray, err: np.ndarray) -> tuple[float, float, float]:
    """(mean |error| of the driven angles, max |error| of the driven angles, RMS of the others), deg."""
    e = np.degrees(np.abs(err))
    driven = ref != 0.0
    rest = e[~driven & np.isfinite(e)]
    return float(np.nanmean(e[driven])), float(np.nanmax(e[driven])), float(np.sqrt(np.mean(rest ** 2)))


def calibrate(config: SimConfig, *, ramp: float = 1.5, settle: float = 1.0, verbose: bool = True,
              tables: Path = TABLES):
    """Run every case on ``config``; returns a list of (key, case, sim summary, paper summary, sim error)."""
    rows = []
    plant = Plant(config)
    for key, k, ref, paper in paper_cases(tables):
        plant.reset_state()
        got = run_open_loop(plant, ref, ramp=ramp, settle=settle)
        err, perr = got - ref, paper - ref
        sim_s, pap_s = summarise(ref, err), summarise(ref, perr)
        rows.append((key, k, sim_s, pap_s, err))
        if verbose:
            driven = np.degrees(ref[ref != 0.0])
            print(f"{key:12s} case {k} ({driven.min():+.0f}..{driven.max():+.0f} deg): "
                  f"driven mean/max |err| sim {sim_s[0]:.3f}/{sim_s[1]:.3f} paper {pap_s[0]:.3f}/{pap_s[1]:.3f}; "
                  f"others rms sim {sim_s[2]:.3f} paper {pap_s[2]:.3f} deg")
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="prototype", help="preset name or TOML path")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--ramp", type=float, default=1.5)
    parser.add_argument("--settle", type=float, default=1.0)
    parser.add_argument("--errors", action="store_true", help="print every case's error matrix (deg)")
    parser.add_argument("--tables", type=Path, default=TABLES, help="the paper's tables as JSON")
    args = parser.parse_args(argv)
    totals = []
    for seed in args.seeds:
        print(f"--- preset {args.preset}, seed {seed}")
        rows = calibrate(load_config(args.preset, seed=seed), ramp=args.ramp, settle=args.settle,
                         tables=args.tables)
        if args.errors:
            for key, k, _, _, err in rows:
                print(key, k, np.array2string(np.degrees(err), precision=3, suppress_small=True))
        totals.append([r[2] for r in rows])
        paper = [r[3] for r in rows]
    sim = np.array(totals)                                   # (seeds, cases, 3)
    pap = np.array(paper)
    print("--- over all cases: driven mean |err|, driven max |err|, others rms (deg)")
    print(f"sim   (mean over seeds) {sim[..., 0].mean():.3f}  {sim[..., 1].mean():.3f}  {sim[..., 2].mean():.3f}")
    print(f"paper                   {pap[:, 0].mean():.3f}  {pap[:, 1].mean():.3f}  {pap[:, 2].mean():.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
