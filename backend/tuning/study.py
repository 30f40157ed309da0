"""The tuning study: Optuna proposes gains, Ray runs every robot evaluation of a trial as a task.

:func:`run_study` keeps a few trials in flight (Optuna's ask-and-tell), each as one Ray task per
robot (:func:`backend.tuning.evaluate.evaluate`), and tells Optuna each trial's robust objective
(:meth:`backend.tuning.space.Objective.value`) as its tasks come back:

- a robot that stops or swings makes the trial **infeasible** at once: its other tasks are
  cancelled and the trial is told :data:`~backend.tuning.space.INFEASIBLE_VALUE`, with the reason
  in its ``infeasible`` user attribute;
- a trial whose worst robot so far already scores worse than the best feasible trial cannot
  become the best (the objective is a maximum over robots): it is **pruned** and its other tasks
  cancelled;
- gains no loop survives (refused by :class:`~model.gains.ControlGains`) are infeasible without
  running anything.

The study lives in an Optuna storage (SQLite under the data dir by default, an RDB URL for a
cluster). Run again with the same name and storage, it resumes: the trials an interruption left
running are marked failed and run again first, and only the missing trials are asked for. So
one command at a time drives a study (a second would take the first's running trials for
interrupted ones); a cluster scales it by its CPUs, not by more commands.

:func:`ray_session` starts a local Ray (one worker per CPU) and stops it again, leaving no process
behind, or joins a cluster at ``address``.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
import warnings
from dataclasses import dataclass, field
from typing import Callable, Iterator

from backend.tuning.evaluate import Protocol, Robot, RobotResult, evaluate
from backend.tuning.space import INFEASIBLE_VALUE, SearchSpace
from model.gains import ControlGains

#: environment of the Ray workers: one thread each, so that N workers use N CPUs
WORKER_ENV = {"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@contextlib.contextmanager
def ray_session(address: str | None = None, workers: int | None = None) -> Iterator[int]:
    """Ray, ready for tasks; yields the number of CPUs it offers. Without ``address``, a local
    Ray of ``workers`` CPUs (all of this machine's by default) that is shut down again on exit;
    with one, the cluster there (left running). If Ray is already up in this process, it is used
    as it is and left so."""
    import ray

    owned = False
    if not ray.is_initialized():
        kwargs = dict(include_dashboard=False, log_to_driver=False, configure_logging=True,
                      logging_level="warning", runtime_env={"env_vars": WORKER_ENV})
        if address:
            ray.init(address=address, **kwargs)
        else:
            ray.init(num_cpus=workers or os.cpu_count() or 1, **kwargs)
        owned = True
    try:
        yield int(ray.cluster_resources().get("CPU", 1))
    finally:
        if owned:
            ray.shutdown()


def evaluate_task(gains: dict, robot: Robot, protocol: Protocol) -> dict:
    """The Ray task: :func:`evaluate` with JSON in and out."""
    return evaluate(ControlGains(**gains), robot, protocol).as_json()


@dataclass(frozen=True)
class StudyConfig:
    """One study: what to search, on which robots, how many trials, where it is stored."""

    space: SearchSpace
    robots: tuple[Robot, ...]
    protocol: Protocol = Protocol()
    trials: int = 60                 # finished trials the study should have (resumed ones count)
    sampler: str = "cmaes"           # cmaes or tpe
    seed: int = 0
    storage: str = "sqlite:///tuning.sqlite3"
    study_name: str = "csr-tune"
    max_in_flight: int | None = None   # trials at once; None: enough to keep every CPU busy

    def __post_init__(self):
        if self.sampler not in ("cmaes", "tpe"):
            raise ValueError(f"unknown sampler {self.sampler!r}; use cmaes or tpe")
        if self.trials < 1:
            raise ValueError(f"trials must be >= 1, got {self.trials}")
        if not self.robots:
            raise ValueError("give at least one robot to tune on")


@dataclass
class TrialRecord:
    """One finished trial, as the report and the console show it."""

    number: int
    state: str                       # complete, pruned, infeasible, failed
    value: float | None
    params: dict
    reason: str = ""
    robots: list[dict] = field(default_factory=list)
    wall_s: float = 0.0

    @property
    def feasible(self) -> bool:
        return self.state == "complete"


@dataclass
class StudyOutcome:
    """The study's trials in order, the best feasible one and its gains."""

    name: str
    trials: list[TrialRecord]
    best: TrialRecord | None
    best_gains: ControlGains | None
    workers: int
    wall_s: float                    # of this run (not of earlier runs it resumed)
    ran: int                         # trials this run finished

    @property
    def trials_per_minute(self) -> float:
        return 60.0 * self.ran / self.wall_s if self.wall_s > 0 else math.nan


def _sampler(config: StudyConfig):
    import optuna

    if config.sampler == "tpe":
        return optuna.samplers.TPESampler(seed=config.seed, n_startup_trials=max(4, len(config.space.names)))
    with warnings.catch_warnings():
        # x0 is deprecated from Optuna 4.9 (removed in 6, which pyproject excludes) with no
        # replacement yet for a CMA-ES that starts from known gains; consider_pruned_trials is
        # experimental
        warnings.simplefilter("ignore", FutureWarning)
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        return optuna.samplers.CmaEsSampler(x0=config.space.start_values(), seed=config.seed,
                                            consider_pruned_trials=True, warn_independent_sampling=False)


def open_study(config: StudyConfig):
    """The Optuna study of ``config`` (created, or loaded to resume)."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return optuna.create_study(study_name=config.study_name, storage=config.storage, direction="minimize",
                               sampler=_sampler(config), load_if_exists=True)


def records(study) -> list[TrialRecord]:
    """Every finished trial of ``study`` as :class:`TrialRecord`, in order."""
    from optuna.trial import TrialState

    out = []
    for t in study.get_trials(deepcopy=False):
        if t.state == TrialState.RUNNING or t.state == TrialState.WAITING:
            continue
        a = t.user_attrs
        if t.state == TrialState.COMPLETE:
            state = "complete" if a.get("feasible", True) else "infeasible"
        else:
            state = {TrialState.PRUNED: "pruned", TrialState.FAIL: "failed"}.get(t.state, t.state.name.lower())
        value = t.value if t.state == TrialState.COMPLETE else (
            list(t.intermediate_values.values())[-1] if t.intermediate_values else None)
        out.append(TrialRecord(t.number, state, value, dict(t.params), a.get("reason", ""), a.get("robots", []),
                               float(a.get("wall_s", 0.0))))
    return out


def best_record(trials: list[TrialRecord]) -> TrialRecord | None:
    """The feasible complete trial of least objective (None if there is none)."""
    feasible = [t for t in trials if t.feasible and t.value is not None]
    return min(feasible, key=lambda t: (t.value, t.number)) if feasible else None


class _InFlight:
    """A trial whose robot tasks are running."""

    def __init__(self, trial, values: dict, refs: dict, started: float):
        self.trial, self.values, self.refs, self.started = trial, values, refs, started
        self.results: list[RobotResult] = []


def _resume(study, config: StudyConfig) -> None:
    """Mark the trials an interruption left running as failed, and queue their parameters again."""
    from optuna.trial import TrialState

    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        study.tell(t.number, state=TrialState.FAIL)
        if t.params:
            study.enqueue_trial(t.params, skip_if_exists=False)


def run_study(config: StudyConfig, progress: Callable[[TrialRecord, list[TrialRecord]], None] | None = None,
              should_stop: Callable[[], bool] | None = None, address: str | None = None,
              workers: int | None = None) -> StudyOutcome:
    """Run the study until it has ``config.trials`` finished trials (or ``should_stop()``); Ray
    as :func:`ray_session` gives it. ``progress(trial, all_trials)`` after every finished trial.
    An interruption (KeyboardInterrupt, ``should_stop``) cancels the running tasks and leaves the
    study resumable."""
    import ray
    from optuna.trial import TrialState

    study = open_study(config)
    _resume(study, config)
    if not study.trials:
        study.enqueue_trial(config.space.start_values())       # the start is trial 0
    finished = lambda: sum(t.state in (TrialState.COMPLETE, TrialState.PRUNED)    # noqa: E731
                           for t in study.get_trials(deepcopy=False))
    # the stability check (the least-damped plant) first: with few workers it fails soonest
    robots = sorted(config.robots, key=lambda r: r.preset != "ideal")
    started, ran = time.monotonic(), 0
    with ray_session(address, workers) as cpus:
        remote = ray.remote(num_cpus=1, max_retries=0)(evaluate_task)
        in_flight_max = config.max_in_flight or max(1, math.ceil(cpus / len(robots)) + 1)
        running: dict[int, _InFlight] = {}
        best = best_record(records(study))
        try:
            while not (should_stop is not None and should_stop()):
                while len(running) < in_flight_max and finished() + len(running) < config.trials:
                    trial = study.ask(config.space.distributions())
                    values = dict(trial.params)
                    try:
                        gains = config.space.gains(values)
                    except ValueError as exc:
                        ran += 1
                        _tell_infeasible(study, trial, f"invalid gains: {exc}", [], 0.0, progress,
                                         value=INFEASIBLE_VALUE + 100.0)
                        continue
                    payload = gains.model_dump(mode="json")
                    refs = {remote.remote(payload, r, config.protocol): r for r in robots}
                    running[trial.number] = _InFlight(trial, values, refs, time.monotonic())
                if not running:
                    break
                all_refs = [ref for f in running.values() for ref in f.refs]
                done, _ = ray.wait(all_refs, num_returns=1, timeout=1.0)
                for ref in done:
                    number = next(n for n, f in running.items() if ref in f.refs)
                    flight = running[number]
                    flight.refs.pop(ref)
                    flight.results.append(RobotResult.from_json(ray.get(ref)))
                    value, feasible, reason = config.space.objective.value(flight.results)
                    robots_json = [r.as_json() for r in flight.results]
                    wall = time.monotonic() - flight.started
                    if not feasible:
                        _cancel(flight)
                        del running[number]
                        ran += 1
                        _tell_infeasible(study, flight.trial, reason, robots_json, wall, progress, value=value)
                    elif flight.refs and best is not None and value > best.value:
                        _cancel(flight)
                        del running[number]
                        ran += 1
                        flight.trial.report(value, step=len(flight.results))
                        _set_attrs(flight.trial, robots_json, wall,
                                   reason=f"pruned: after {len(flight.results)} of {len(robots)} robots its worst "
                                          f"({value:.3f}) is already above the best ({best.value:.3f})")
                        study.tell(flight.trial, state=TrialState.PRUNED)
                        _report(study, number, progress)
                    elif not flight.refs:
                        del running[number]
                        ran += 1
                        _set_attrs(flight.trial, robots_json, wall, feasible=True)
                        study.tell(flight.trial, value)
                        best = best_record(_report(study, number, progress))
                    else:
                        flight.trial.report(value, step=len(flight.results))
        except BaseException:
            for flight in running.values():
                _cancel(flight)
            for flight in running.values():
                study.tell(flight.trial, state=TrialState.FAIL)
                study.enqueue_trial(flight.values, skip_if_exists=False)   # run again on resume
            raise
        else:
            for flight in running.values():      # stopped: the unfinished run again on resume, from the start
                _cancel(flight)
                study.tell(flight.trial, state=TrialState.FAIL)
                study.enqueue_trial(flight.values, skip_if_exists=False)
    trials = records(study)
    best = best_record(trials)
    return StudyOutcome(config.study_name, trials, best, config.space.gains(best.params) if best else None,
                        cpus, time.monotonic() - started, ran)


def _cancel(flight: _InFlight) -> None:
    import ray

    for ref in flight.refs:
        ray.cancel(ref)     # a running task gets a KeyboardInterrupt; its robot closes
    flight.refs.clear()


def _set_attrs(trial, robots_json: list, wall: float, *, feasible: bool | None = None, reason: str = "") -> None:
    trial.set_user_attr("robots", robots_json)
    trial.set_user_attr("wall_s", wall)
    if feasible is not None:
        trial.set_user_attr("feasible", feasible)
    if reason:
        trial.set_user_attr("reason", reason)


def _tell_infeasible(study, trial, reason: str, robots_json: list, wall: float, progress, *, value: float) -> None:
    _set_attrs(trial, robots_json, wall, feasible=False, reason=reason)
    study.tell(trial, value)
    _report(study, trial.number, progress)


def _report(study, number: int, progress) -> list[TrialRecord]:
    """Every finished trial (read once), after telling ``progress`` of trial ``number``."""
    trials = records(study)
    if progress is not None:
        progress(next(t for t in trials if t.number == number), trials)
    return trials
