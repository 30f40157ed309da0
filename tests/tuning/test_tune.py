"""``csr tune``'s machinery on real simulated robots, a real local Ray and a real SQLite study.

Each study here is small (a few trials of a short protocol on two robots), so that the search's
behaviour is checked, not its figures (those are the README's, from ``csr tune`` itself).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from backend.tuning.evaluate import Protocol, Robot
from backend.tuning.space import INFEASIBLE_VALUE, load_space
from backend.tuning.study import StudyConfig, open_study, records, run_study
from backend.tuning.tune import TuneRequest, tune
from model.gain_files import load_gain_file, resolve_gains
from model.gains import TUNED_GAINS

SHORT = Protocol(cases=("composite:3",), settle_window=2.0, continuous=False)
ROBOTS = (Robot("prototype", 1), Robot("ideal", 0))


def _space(tmp_path: Path, start: float, low: float = 0.001, high: float = 0.014, extra: str = "") -> Path:
    """A one-gain search space: K_PP from ``start``, the rest the tuned preset's."""
    path = tmp_path / "space.toml"
    path.write_text(f'base = "tuned"\n[start]\nk_pp = {start}\n[[gain]]\nname = "k_pp"\nlow = {low}\n'
                    f'high = {high}\nlog = true\n{extra}')
    return path


def _ray_processes() -> set[int]:
    """PIDs of Ray's own processes (its GCS, raylet, workers) on this machine."""
    out = set()
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            cmd = Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ")
        except OSError:
            continue
        if any(k in cmd for k in (b"raylet", b"gcs_server", b"ray::", b"default_worker.py", b"ray/dashboard")):
            out.add(int(entry))
    return out


def test_a_small_tune_from_a_poor_start_improves_and_writes_a_preset_that_loads(tmp_path):
    before = _ray_processes()
    request = TuneRequest(name="small", space=str(_space(tmp_path, start=0.0012)), seeds=(1,), trials=6,
                          protocol=SHORT, compare=False, workers=2)
    result = tune(request, tmp_path)
    outcome = result.studies[0.0]
    start, best = outcome.trials[0], outcome.best
    assert start.number == 0 and start.params["k_pp"] == pytest.approx(0.0012)
    assert start.feasible and best.feasible
    assert best.value < 0.9 * start.value, (start.value, best.value)
    # the preset is a gains file the rest of the console reads: by path, and by name in data_dir/gains
    preset = load_gain_file(result.preset_path)
    assert result.preset_path == tmp_path / "gains" / "small.toml"
    assert preset.gains.k_pp == pytest.approx(best.params["k_pp"])
    assert preset.gains.model_dump(exclude={"k_pp"}) == TUNED_GAINS.model_dump(exclude={"k_pp"})
    assert resolve_gains("small", tmp_path / "gains").gains == preset.gains
    assert preset.provenance["studies"][0]["best_trial"] == best.number
    for name in ("report.json", "report.png", "report.txt"):
        assert (result.report_dir / name).stat().st_size > 0
    # the local Ray the command started is gone again, processes and all
    deadline = time.monotonic() + 15.0
    while _ray_processes() - before and time.monotonic() < deadline:
        time.sleep(0.5)
    assert not _ray_processes() - before


def test_an_unstable_trial_is_infeasible_never_the_best(tmp_path):
    """K_PP = 0.03 makes the least-damped (ideal) plant oscillate into a slack trip."""
    space = load_space(_space(tmp_path, start=0.03, high=0.04))
    config = StudyConfig(space, (Robot("ideal", 0),), SHORT, trials=2, sampler="tpe",
                         storage=f"sqlite:///{tmp_path}/s.db", study_name="unstable")
    study = open_study(config)
    study.enqueue_trial({"k_pp": 0.03})
    study.enqueue_trial({"k_pp": 0.006})
    outcome = run_study(config, workers=2)
    first = next(t for t in outcome.trials if t.number == 0)
    assert first.state == "infeasible" and first.value >= INFEASIBLE_VALUE
    assert "ideal#0" in first.reason and ("slack" in first.reason or "swing" in first.reason), first.reason
    assert outcome.best is not None and outcome.best.number != 0
    assert outcome.best.params["k_pp"] == pytest.approx(0.006)


def test_gains_no_loop_survives_are_infeasible_without_running(tmp_path):
    """K_IA + rho > 1 is refused by ControlGains: the trial is infeasible at once, naming why."""
    path = tmp_path / "space.toml"
    path.write_text('base = "tuned"\n[[gain]]\nname = "k_ia"\nlow = 0.9\nhigh = 1.0\n[[gain]]\nname = "rho"\n'
                    'low = 0.01\nhigh = 0.5\n')
    config = StudyConfig(load_space(path), ROBOTS, SHORT, trials=1, sampler="tpe",
                         storage=f"sqlite:///{tmp_path}/s.db", study_name="invalid")
    open_study(config).enqueue_trial({"k_ia": 0.99, "rho": 0.4})
    outcome = run_study(config, workers=1)
    (trial,) = outcome.trials
    assert trial.state == "infeasible" and "k_ia + rho" in trial.reason and trial.robots == []
    assert outcome.best is None


def test_an_interrupted_study_resumes_where_it_stopped(tmp_path):
    space = load_space(_space(tmp_path, start=0.004))
    config = StudyConfig(space, ROBOTS, SHORT, trials=4, sampler="cmaes", storage=f"sqlite:///{tmp_path}/s.db",
                         study_name="resume", max_in_flight=2)
    seen = []

    def stop_after_two():
        return len(seen) >= 2

    first = run_study(config, lambda trial, trials: seen.append(trial.number), should_stop=stop_after_two,
                      workers=2)
    done_first = {t.number: t for t in first.trials if t.state != "failed"}
    assert 2 <= len(done_first) < 4
    # Ctrl-C in the middle of a trial: the trials in flight are failed and queued again
    with pytest.raises(KeyboardInterrupt):
        def interrupt(trial, trials):
            raise KeyboardInterrupt
        run_study(config, interrupt, workers=2)
    before = records(open_study(config))
    failed = [t for t in before if t.state == "failed"]
    second = run_study(config, workers=2)
    finished = [t for t in second.trials if t.state in ("complete", "pruned", "infeasible")]
    assert len(finished) == 4                        # the study's total, not 4 more
    for number, t in done_first.items():             # what the first run found is kept as it was
        kept = next(s for s in second.trials if s.number == number)
        assert (kept.state, kept.value, kept.params) == (t.state, t.value, t.params)
    for f in failed:                                 # every interrupted trial ran again, same gains
        assert any(t.params == f.params and t.number > f.number for t in finished), f
    assert second.ran == 4 - sum(t.state != "failed" for t in before)
