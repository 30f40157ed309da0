"""``csr tune`` and the tune job: studies per load, the gains preset, the held-out report.

:func:`tune` runs one study (:mod:`backend.tuning.study`) per payload of ``loads`` on the search
robots (as-built seeds of a preset and the least-damped ``ideal`` plant, all carrying that payload,
declared to the controller), writes the best gains as a preset (one load) or a schedule by payload
(several; :class:`model.gain_files.GainSchedule`) into ``data_dir/gains``, and, unless told not to,
compares them with ``tuned`` and ``paper`` on held-out seeds the search never saw. The report goes
to ``data_dir/tuning/<name>/`` (``report.json``, ``report.png``, ``report.txt``).
"""

from __future__ import annotations

import json
import math
import statistics
import time
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

from backend.tuning import report as reports
from backend.tuning.evaluate import Protocol, Robot
from backend.tuning.space import DEFAULT_SPACE, load_space
from backend.tuning.study import StudyConfig, StudyOutcome, TrialRecord, best_record, ray_session, run_study
from model.gain_files import PRESET_NAME, GainPreset, GainSchedule
from model.gains import GAIN_PRESETS, PAPER_GAINS, TUNED_GAINS

#: as-built seeds the search uses by default, and the held-out ones the report compares on
SEARCH_SEEDS = (1, 2, 3)
HELD_OUT_SEEDS = (21, 22, 23)


@dataclass(frozen=True)
class TuneRequest:
    """What to tune: see :func:`tune`. ``loads`` kg at the tip (one study each); ``storage`` an
    Optuna storage URL (None: SQLite in ``data_dir/tuning/<name>/study.sqlite3``)."""

    name: str = "auto-tuned"
    space: str | None = None
    preset: str = "prototype"
    seeds: tuple[int, ...] = SEARCH_SEEDS
    ideal: bool = True
    loads: tuple[float, ...] = (0.0,)
    trials: int = 60
    sampler: str = "cmaes"
    seed: int = 0
    protocol: Protocol = Protocol()
    held_out: tuple[int, ...] = HELD_OUT_SEEDS
    compare: bool = True
    storage: str | None = None
    address: str | None = None
    workers: int | None = None

    def __post_init__(self):
        if not PRESET_NAME.match(self.name):
            raise ValueError(f"preset name {self.name!r}: use letters, digits, '.', '_' or '-' (up to 64), "
                             f"starting with a letter or digit")
        if self.name in GAIN_PRESETS:
            raise ValueError(f"preset name {self.name!r} is a built-in preset's; choose another")
        if not self.seeds and not self.ideal:
            raise ValueError("give at least one search robot (seeds, or the ideal plant)")
        if not self.loads or any(not (0.0 <= m <= 1.0) for m in self.loads):
            raise ValueError(f"loads must be payload masses in [0, 1] kg, got {list(self.loads)}")
        if len(set(self.loads)) != len(self.loads):
            raise ValueError(f"loads must differ, got {list(self.loads)}")
        overlap = set(self.seeds) & set(self.held_out)
        if overlap:
            raise ValueError(f"held-out seeds {sorted(overlap)} are also search seeds: the comparison must be "
                             f"on robots the search never saw")

    def robots(self, load: float) -> tuple[Robot, ...]:
        robots = tuple(Robot(self.preset, s, load) for s in self.seeds)
        return robots + ((Robot("ideal", 0, load),) if self.ideal else ())


@dataclass
class TuneResult:
    preset_path: Path
    report_dir: Path
    studies: dict[float, StudyOutcome]
    summaries: dict[str, dict] = field(default_factory=dict)
    table: str = ""


def report_dir(data_dir: Path, name: str) -> Path:
    """Where tune ``name`` keeps its study and report: ``data_dir/tuning/<name>``."""
    return Path(data_dir) / "tuning" / name


def report_png_name(load: float, loads) -> str:
    """The report plot's file name of ``load``'s study among ``loads``."""
    return "report.png" if len(loads) <= 1 else f"report-{load:g}kg.png"


def study_label(name: str, load: float, loads: tuple[float, ...]) -> str:
    return name if len(loads) == 1 else f"{name}@{load:g}kg"


def tune(request: TuneRequest, data_dir: Path, *, progress: Callable[[str], None] | None = None,
         on_trial: Callable[[float, TrialRecord, list[TrialRecord]], None] | None = None,
         should_stop: Callable[[], bool] | None = None) -> TuneResult:
    """Run the studies, write the preset and the report; see the module docstring. Raises
    ValueError on bad input or when a load's study found no feasible gains; an interruption
    (``should_stop``, KeyboardInterrupt) leaves the studies resumable and writes nothing."""
    say = progress or (lambda text: None)
    space = load_space(request.space, Path(data_dir) / "gains")
    directory = report_dir(data_dir, request.name)
    directory.mkdir(parents=True, exist_ok=True)
    storage = request.storage or f"sqlite:///{directory / 'study.sqlite3'}"
    studies: dict[float, StudyOutcome] = {}
    with ray_session(request.address, request.workers) as cpus:
        say(f"Ray ready: {cpus} CPUs")
        for load in request.loads:
            label = study_label(request.name, load, request.loads)
            robots = request.robots(load)
            say(f"study {label}: {request.trials} trials on {', '.join(r.label for r in robots)}")
            config = StudyConfig(space, robots, request.protocol, request.trials, request.sampler, request.seed,
                                 storage, label)

            def trial_done(record: TrialRecord, trials: list[TrialRecord], load=load):
                best = best_record(trials)
                say(f"  {label} trial {record.number}: {record.state}"
                    + (f" {record.value:.3f}" if record.value is not None and record.state != "infeasible" else "")
                    + (f" ({record.reason})" if record.reason else "")
                    + (f"; best {best.value:.3f} (trial {best.number})" if best else ""))
                if on_trial:
                    on_trial(load, record, trials)

            studies[load] = run_study(config, trial_done, should_stop)
            if should_stop is not None and should_stop():
                raise InterruptedError("tuning stopped; run it again with the same name to resume")
            if studies[load].best is None:
                first = next((t for t in studies[load].trials if t.number == 0), None)
                start = f"; its start (trial 0) was infeasible too: {first.reason}" if first and first.reason else ""
                raise ValueError(f"study {label}: no feasible gains in {request.trials} trials{start}; start the "
                                 f"search from gains that hold this robot (the space's base or [start]), or widen "
                                 f"it (every trial's reason is in {storage})")
        preset = _preset(request, studies, storage)
        preset_path = preset.write(Path(data_dir) / "gains" / f"{request.name}.toml")
        say(f"gains written to {preset_path}")
        result = TuneResult(preset_path, directory, studies)
        if request.compare:
            _compare(request, preset, result, say, should_stop)
    _write_report(request, result, space_path=request.space or str(DEFAULT_SPACE), storage=storage)
    return result


def _preset(request: TuneRequest, studies: dict[float, StudyOutcome], storage: str) -> GainPreset:
    provenance = {"tool": "csr tune", "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                  "storage": storage, "sampler": request.sampler, "preset": request.preset,
                  "seeds": list(request.seeds), "ideal": request.ideal,
                  "studies": [{"name": o.name, "load_kg": float(m), "trials": len(o.trials),
                               "best_trial": o.best.number, "objective": o.best.value}
                              for m, o in studies.items()]}
    robots = f"{request.preset} seeds {', '.join(map(str, request.seeds)) or 'none'}" + (" and ideal" if request.ideal else "")
    if len(studies) == 1:
        (_, outcome), = studies.items()
        return GainPreset(request.name, gains=outcome.best_gains, provenance=provenance,
                          description=f"csr tune on {robots}, {outcome.best.value:.3f} after {len(outcome.trials)} trials")
    loads = sorted(studies)
    schedule = GainSchedule(tuple(float(m) for m in loads), tuple(studies[m].best_gains for m in loads))
    return GainPreset(request.name, schedule=schedule, provenance=provenance,
                      description=f"csr tune on {robots}, scheduled by payload {', '.join(f'{m:g}' for m in loads)} kg")


def _compare(request: TuneRequest, preset: GainPreset, result: TuneResult, say, should_stop=None) -> None:
    held_out = [Robot(request.preset, s) for s in request.held_out] + [Robot("ideal", 0)]
    sets = {request.name: preset, "tuned": TUNED_GAINS, "paper": PAPER_GAINS}
    say(f"held-out comparison on {', '.join(r.label for r in held_out)}")
    started = time.monotonic()
    out = reports.compare(sets, held_out, should_stop=should_stop)
    result.summaries = {name: reports.summary(rs) for name, rs in out.items()}
    heavy = max(request.loads)
    if heavy > 0:
        loaded = [Robot(request.preset, s, heavy) for s in request.held_out]
        undeclared = [Robot(request.preset, s, heavy, declared=False) for s in request.held_out]
        say(f"with {heavy:g} kg at the tip on {', '.join(r.label for r in loaded)}")
        both = reports.compare({f"{request.name} (declared)": preset, "tuned (declared)": TUNED_GAINS}, loaded,
                               should_stop=should_stop)
        both.update(reports.compare({"tuned (undeclared)": TUNED_GAINS}, undeclared, should_stop=should_stop))
        result.summaries.update({f"{name} +{heavy:g} kg": reports.summary(rs) for name, rs in both.items()})
    tables = [reports.comparison_table({k: v for k, v in result.summaries.items() if "kg" not in k})]
    if heavy > 0:
        tables.append(reports.comparison_table({k: v for k, v in result.summaries.items() if "kg" in k},
                                               reference=f"tuned (declared) +{heavy:g} kg"))
    result.table = "\n\n".join(tables)
    say(f"compared in {time.monotonic() - started:.0f} s")


def _write_report(request: TuneRequest, result: TuneResult, *, space_path: str, storage: str) -> None:
    import optuna

    studies_json = {}
    for load, outcome in result.studies.items():
        per_trial = [t.wall_s for t in outcome.trials if t.wall_s > 0]
        study = optuna.load_study(study_name=outcome.name, storage=storage)
        importance = reports.importances(study)
        studies_json[f"{load:g}"] = {
            "name": outcome.name, "load_kg": load, "best": asdict(outcome.best) if outcome.best else None,
            "trials": [asdict(t) for t in outcome.trials], "importances": importance,
            "workers": outcome.workers, "wall_s": outcome.wall_s, "ran": outcome.ran,
            "trials_per_minute": outcome.trials_per_minute,
            "median_trial_s": statistics.median(per_trial) if per_trial else None,
            "states": {s: sum(t.state == s for t in outcome.trials) for s in ("complete", "pruned", "infeasible", "failed")}}
        reports.plot(result.report_dir / report_png_name(load, result.studies),
                     outcome.trials, importance, result.summaries if load == max(result.studies) else None,
                     title=f"csr tune {outcome.name}")
    data = {"name": request.name, "preset_file": str(result.preset_path), "space": space_path, "storage": storage,
            "request": asdict(request), "studies": studies_json, "comparison": result.summaries,
            "table": result.table}
    (result.report_dir / "report.json").write_text(json.dumps(_clean(data), indent=1, allow_nan=False))
    (result.report_dir / "report.txt").write_text(result.table + "\n")


def _clean(value):
    """JSON-ready: NaN and infinities as None, tuples as lists, paths as text."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    return value
