"""``csr tune``: search robust control gains on simulated robots with Optuna, run on Ray.

Every trial runs the closed-loop protocol (:mod:`backend.tuning.evaluate`) on the search robots:
as-built seeds of the preset and the least-damped ``ideal`` plant, each a Ray task; the objective
is the worst robot's (:mod:`backend.tuning.space`). The best gains become a preset in the data
dir's ``gains/`` (``csr experiment --gains NAME``, ``PUT /api/gains``, the Control panel), a
schedule by payload with ``--loads``. The study is stored (SQLite under the data dir, or
``--storage URL``): run the same command again and it resumes. Without ``--address`` a local Ray
with one worker per CPU is started and stopped; with it, the command joins that cluster.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading
import time

NAME = "tune"
HELP = "search robust control gains on simulated robots (Optuna on Ray); write a gains preset and a report"


def _numbers(kind):
    def parse(text: str):
        try:
            return tuple(kind(v) for v in text.split(",") if v.strip() != "")
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected comma-separated {kind.__name__}s, got {text!r}") from None
    return parse


def configure(parser: argparse.ArgumentParser):
    from backend.tuning.tune import HELD_OUT_SEEDS, SEARCH_SEEDS

    parser.add_argument("--name", default="auto-tuned", help="the preset written (data dir gains/NAME.toml) "
                        "and the study's name: the same name resumes it (default auto-tuned)")
    parser.add_argument("--trials", type=int, default=60, help="trials the study should have (default 60)")
    parser.add_argument("--space", metavar="FILE", help="search-space TOML (default: backend/tuning/default_space.toml)")
    parser.add_argument("--preset", default="prototype", help="simulator preset of the search robots")
    parser.add_argument("--seeds", type=_numbers(int), default=SEARCH_SEEDS, metavar="S,S,...",
                        help=f"as-built seeds searched on (default {','.join(map(str, SEARCH_SEEDS))})")
    parser.add_argument("--no-ideal", dest="ideal", action="store_false",
                        help="leave the ideal plant (the stability check) out of the search")
    parser.add_argument("--loads", type=_numbers(float), default=(0.0,), metavar="KG,KG,...",
                        help="payloads at the tip, kg: one study each; several write a schedule by payload")
    parser.add_argument("--held-out", type=_numbers(int), default=HELD_OUT_SEEDS, metavar="S,S,...",
                        help=f"seeds of the report's comparison (default {','.join(map(str, HELD_OUT_SEEDS))})")
    parser.add_argument("--no-compare", dest="compare", action="store_false", help="skip the held-out comparison")
    parser.add_argument("--short", action="store_true", help="a short protocol (one case, 2 s, no continuous "
                        "motion): for trying the tool, not for gains to use")
    parser.add_argument("--sampler", default="cmaes", choices=["cmaes", "tpe"])
    parser.add_argument("--seed", type=int, default=0, help="the sampler's seed")
    parser.add_argument("--workers", type=int, default=None, help="CPUs of the local Ray (default: all)")
    parser.add_argument("--address", default=None, help="join the Ray cluster at this address (e.g. "
                        "ray://head:10001 or auto) instead of starting a local one")
    parser.add_argument("--json-progress", action="store_true", help="print one JSON object per line on "
                        "stdout for every finished trial ({\"event\": \"trial\", ...}) and at the end "
                        "({\"event\": \"done\", ...}), for programs (the console's tune job)")
    parser.add_argument("--storage", default=None, help="Optuna storage URL (default: SQLite in the data "
                        "dir's tuning/NAME/); an RDB URL (postgresql://...) for a cluster")

    def run(args: argparse.Namespace) -> int:
        from backend.config import default_data_dir
        from backend.tuning.evaluate import Protocol
        from backend.tuning.tune import TuneRequest, tune

        protocol = Protocol(cases=("composite:3",), settle_window=2.0, continuous=False) if args.short else Protocol()
        request = TuneRequest(name=args.name, space=args.space, preset=args.preset, seeds=args.seeds,
                              ideal=args.ideal, loads=args.loads, trials=args.trials, sampler=args.sampler,
                              seed=args.seed, protocol=protocol, held_out=args.held_out, compare=args.compare,
                              storage=args.storage, address=args.address, workers=args.workers)
        # Ctrl-C or SIGTERM: stop at the next check (within a second), the running trials cancelled
        # and queued again, Ray shut down: resumable. A second one interrupts at once. A flag, not
        # an exception: raised from a signal handler, a KeyboardInterrupt can land in a callback
        # of Ray's and be lost. Installed even where SIGINT was ignored (a shell's background job).
        stop = threading.Event()

        def on_signal(signum, frame):
            if stop.is_set():
                raise KeyboardInterrupt
            stop.set()
            print(f"csr tune: {signal.Signals(signum).name}: stopping after the trials in flight are "
                  f"cancelled (again to interrupt at once)", file=sys.stderr, flush=True)

        signal.signal(signal.SIGINT, on_signal)
        signal.signal(signal.SIGTERM, on_signal)
        started = time.monotonic()

        def progress(text: str) -> None:
            print(f"[{time.monotonic() - started:7.1f} s] {text}", file=sys.stderr, flush=True)

        def emit(event: dict) -> None:
            print(json.dumps(event, allow_nan=False), flush=True)

        def on_trial(load, record, trials) -> None:
            from backend.tuning.study import best_record

            best = best_record(trials)
            emit({"event": "trial", "load_kg": load, "number": record.number, "state": record.state,
                  "value": record.value if record.value is not None and math.isfinite(record.value) else None,
                  "reason": record.reason, "best": best.value if best else None,
                  "best_number": best.number if best else None, "finished": len(trials), "trials": args.trials})

        try:
            result = tune(request, default_data_dir(), progress=progress,
                          on_trial=on_trial if args.json_progress else None, should_stop=stop.is_set)
        except InterruptedError as exc:
            progress(str(exc))
            return 130
        if args.json_progress:
            emit({"event": "done", "preset": args.name, "preset_file": str(result.preset_path),
                  "report_dir": str(result.report_dir), "table": result.table,
                  "comparison": json.loads((result.report_dir / "report.json").read_text())["comparison"]})
            return 0
        if result.table:
            print(result.table)
        print(f"preset {args.name} written to {result.preset_path}; report in {result.report_dir}")
        print(f"use it: csr experiment all --gains {args.name}, or pick it in the console's Control panel")
        return 0

    return run
