"""Benchmark of ``csr tune``'s throughput on Ray: 1 worker against 2 (or ``--workers``).

Run: ``.venv/bin/python -m benchmarks.bench_tune [--trials 8] [--robots 4]``.

Two figures per worker count, each from its own local Ray started and stopped here:

- *evaluations*: the same fixed batch of trials (the start gains and seeded perturbations of
  them, each on every robot, no pruning) run as Ray tasks: trials per minute and the median
  wall time of one robot evaluation. The batch is identical for every worker count, so the
  ratio is the scaling alone.
- *study*: a real study of the same size (CMA-ES, pruning on), trials per minute. Its trials
  differ between the runs (which trials a sampler proposes depends on what finished first, and
  pruning cuts some short), so it is the figure a user sees rather than a clean ratio.

Ray's start-up (~3 s) is excluded from both; the machine's other load is not: run it idle.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import numpy as np

from backend.tuning.evaluate import Protocol, Robot
from backend.tuning.space import load_space
from backend.tuning.study import StudyConfig, evaluate_task, ray_session, run_study


def _batch(trials: int, seed: int = 0) -> list[dict]:
    """``trials`` gain sets: the default space's start, then seeded perturbations inside it."""
    space = load_space()
    rng = np.random.default_rng(seed)
    start = space.start_values()
    out = [space.gains(start).model_dump(mode="json")]
    while len(out) < trials:
        values = {}
        for d in space.dims:
            for n in d.names:
                lo, hi = (np.log(d.low), np.log(d.high)) if d.log else (d.low, d.high)
                x = np.log(start[n]) if d.log else start[n]
                v = float(np.clip(x + rng.normal(0.0, 0.1 * (hi - lo)), lo, hi))
                values[n] = float(np.exp(v)) if d.log else v
        try:
            out.append(space.gains(values).model_dump(mode="json"))
        except ValueError:
            continue
    return out


def evaluations(workers: int, batch: list[dict], robots: list[Robot], protocol: Protocol) -> dict:
    import ray

    with ray_session(workers=workers):
        remote = ray.remote(num_cpus=1, max_retries=0)(evaluate_task)
        ray.get([remote.remote(batch[0], robots[0], Protocol(cases=("composite:1",), settle_window=0.6,
                                                             average=0.2, continuous=False))
                 for _ in range(workers)])                      # workers up and imported
        started = time.monotonic()
        results = ray.get([remote.remote(g, r, protocol) for g in batch for r in robots])
        wall = time.monotonic() - started
    return {"workers": workers, "trials": len(batch), "wall_s": wall, "trials_per_min": 60.0 * len(batch) / wall,
            "median_eval_s": statistics.median(r["wall_s"] for r in results),
            "infeasible": sum(not r["feasible"] for r in results)}


def study(workers: int, trials: int, robots: list[Robot], protocol: Protocol) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        config = StudyConfig(load_space(), tuple(robots), protocol, trials=trials,
                             storage=f"sqlite:///{tmp}/bench.sqlite3", study_name=f"bench-{workers}")
        with ray_session(workers=workers):
            outcome = run_study(config)
    states = {s: sum(t.state == s for t in outcome.trials) for s in ("complete", "pruned", "infeasible")}
    return {"workers": workers, "trials_per_min": outcome.trials_per_minute, "wall_s": outcome.wall_s, **states}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=8)
    parser.add_argument("--robots", type=int, default=4, help="robots per trial: prototype seeds 1.. and ideal")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--no-study", dest="study", action="store_false")
    args = parser.parse_args()
    robots = [Robot("prototype", s) for s in range(1, args.robots)] + [Robot("ideal", 0)]
    protocol = Protocol()
    batch = _batch(args.trials)
    print(f"tune benchmark: {args.trials} trials x {len(robots)} robots "
          f"({', '.join(r.label for r in robots)}), the default protocol")
    base = None
    for w in args.workers:
        e = evaluations(w, batch, robots, protocol)
        base = base or e["trials_per_min"]
        print(f"  evaluations, {w} worker(s): {e['trials_per_min']:6.2f} trials/min ({e['wall_s']:.0f} s), "
              f"median robot evaluation {e['median_eval_s']:.1f} s, x{e['trials_per_min'] / base:.2f} of the first; "
              f"{e['infeasible']} infeasible evaluations", flush=True)
    if args.study:
        for w in args.workers:
            s = study(w, args.trials, robots, protocol)
            print(f"  study, {w} worker(s): {s['trials_per_min']:6.2f} trials/min ({s['wall_s']:.0f} s; "
                  f"{s['complete']} complete, {s['pruned']} pruned, {s['infeasible']} infeasible)", flush=True)


if __name__ == "__main__":
    main()
