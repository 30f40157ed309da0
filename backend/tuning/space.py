"""What ``csr tune`` searches and how it scores: the search space and the robust objective.

A search-space TOML (``default_space.toml`` beside this file holds the defaults) names the base
gains every trial starts from, the gains searched (each with its range, log scale or not, and one
value for every cable or one per joint), optionally the first trial's values, and the objective's
scales:

    base = "tuned"
    [[gain]]
    name = "k_pp"
    low = 0.002
    high = 0.04
    log = true
    per_joint = false
    [objective]
    error_scale_deg = 0.05

The objective of a trial is robust: the **worst** over the robots of
``error / error_scale + settling / settling_scale + ISE / ise_scale + tension penalty`` (the ISE of
the sensed angles: :meth:`Objective.robot_value` says why), where the
tension penalty grows linearly, up to ``tension_weight``, as the smallest tension margin above
T_min falls from ``tension_floor_n`` to nothing. A trial on which any robot stopped (slack or overload) or swung is infeasible
(:data:`INFEASIBLE_VALUE` and more, never the best).
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydantic import ValidationError

from backend.tuning.evaluate import RobotResult
from model.gain_files import resolve_gains
from model.gains import GAIN_BOUNDS, ControlGains
from model.params import N_CABLES, N_JOINTS, cable_joint

DEFAULT_SPACE = Path(__file__).with_name("default_space.toml")
#: the least value an infeasible trial gets (plus up to 100, less the longer its robots lasted):
#: far above any feasible one, so no sampler prefers it
INFEASIBLE_VALUE = 1000.0
#: joint (0-based) of each cable (18,)
_CABLE_JOINT = np.array([cable_joint(j) - 1 for j in range(N_CABLES)])


@dataclass(frozen=True)
class Dimension:
    """One searched gain: its range (in the gain's SI unit), log scale, one value per joint or one
    for every cable."""

    gain: str
    low: float
    high: float
    log: bool = False
    per_joint: bool = False

    @property
    def names(self) -> list[str]:
        """The parameter names the study knows it by: ``k_pp``, or ``k_pp.j1`` ... ``k_pp.j6``."""
        return [f"{self.gain}.j{i + 1}" for i in range(N_JOINTS)] if self.per_joint else [self.gain]


@dataclass(frozen=True)
class Objective:
    """The scales of the objective's terms (a trial's term is its value over the scale)."""

    error_scale_deg: float = 0.05
    settling_scale_s: float = 0.5
    ise_scale_deg2s: float = 0.02     # of the sensed angles
    tension_floor_n: float = 2.5      # N of margin above T_min; below it a penalty ...
    tension_weight: float = 4.0       # ... of up to this, at no margin left
    min_tension_n: float = 0.5        # T_min, the supervisor's slack threshold

    def robot_value(self, r: RobotResult) -> float:
        """One robot's score (lower is better); assumes ``r`` is feasible. The tracking term is
        the ISE of the *sensed* angles: the true angles' adds the angle sensors' own errors (on the
        prototype ~0.15 deg^2 s of a ~0.17 total), which no gain can remove; the steady-state
        error term is the true one, so those errors still count once."""
        value = 0.0
        if np.isfinite(r.steady_error_deg):
            value += r.steady_error_deg / self.error_scale_deg + r.settling_s / self.settling_scale_s
        if np.isfinite(r.ise_sensed_deg2s):
            value += r.ise_sensed_deg2s / self.ise_scale_deg2s
        margin = r.min_tension_n - self.min_tension_n
        if self.tension_floor_n > 0 and margin < self.tension_floor_n:
            value += self.tension_weight * (self.tension_floor_n - margin) / self.tension_floor_n
        return float(value)

    def value(self, results: list[RobotResult]) -> tuple[float, bool, str]:
        """(objective, feasible, why not) of a trial's robot results: the worst robot's score."""
        bad = [r for r in results if not r.feasible]
        if bad:
            # ranked among themselves by how long they lasted, so that a sampler among nothing
            # but infeasible trials still learns which way stability lies
            lasted = min(r.sim_s for r in bad)
            return INFEASIBLE_VALUE + 100.0 / (1.0 + lasted), False, f"{bad[0].robot}: {bad[0].reason}"
        return max(self.robot_value(r) for r in results), True, ""


@dataclass(frozen=True)
class SearchSpace:
    """The base gains, the searched dimensions, the first trial and the objective."""

    base: ControlGains
    dims: tuple[Dimension, ...]
    objective: Objective = Objective()
    start: dict = field(default_factory=dict)     # parameter name -> value of the first trial
    base_name: str = "tuned"

    def __post_init__(self):
        seen = set()
        for d in self.dims:
            if d.gain in seen:
                raise ValueError(f"search space: {d.gain} is listed twice")
            seen.add(d.gain)
        unknown = set(self.start) - set(self.names)
        if unknown:
            raise ValueError(f"search space: start names {sorted(unknown)}, which are not searched "
                             f"(searched: {', '.join(self.names)})")
        for name, v in self.start_values().items():
            d = self._dim(name)
            if not d.low <= v <= d.high:
                raise ValueError(f"search space: the start {name} = {v:g} is outside its range "
                                 f"[{d.low:g}, {d.high:g}]")

    @property
    def names(self) -> list[str]:
        return [n for d in self.dims for n in d.names]

    def _dim(self, name: str) -> Dimension:
        return next(d for d in self.dims if name in d.names)

    def suggest(self, trial) -> dict[str, float]:
        """Ask an Optuna ``trial`` for every parameter."""
        return {n: trial.suggest_float(n, d.low, d.high, log=d.log) for d in self.dims for n in d.names}

    def distributions(self) -> dict:
        import optuna

        return {n: optuna.distributions.FloatDistribution(d.low, d.high, log=d.log)
                for d in self.dims for n in d.names}

    def gains(self, values: dict[str, float]) -> ControlGains:
        """The base gains with ``values`` in; ValueError (naming the gain and bound) when the
        combination is one no loop survives (:class:`ControlGains`' validation)."""
        update: dict = {}
        for d in self.dims:
            if d.per_joint:
                per_joint = np.array([values[n] for n in d.names])
                update[d.gain] = tuple(float(v) for v in per_joint[_CABLE_JOINT])
            else:
                update[d.gain] = float(values[d.gain])
        try:
            return self.base.model_copy(update=update)
        except ValidationError as exc:
            raise ValueError("; ".join(e["msg"].removeprefix("Value error, ") for e in exc.errors())) from None

    def start_values(self) -> dict[str, float]:
        """The first trial: ``start`` where given, else the base gains' values (their median over a
        joint's cables for per-joint dimensions), moved into the range."""
        arrays = self.base.arrays()
        out = {}
        for d in self.dims:
            for k, n in enumerate(d.names):
                if n in self.start:
                    out[n] = float(self.start[n])
                    continue
                a = arrays[d.gain]
                v = float(np.median(a[_CABLE_JOINT == k] if d.per_joint else a))
                out[n] = float(np.clip(v, d.low, d.high))
        return out


def _number(table: dict, key: str, where: str, default=None) -> float:
    if key not in table:
        if default is None:
            raise ValueError(f"{where}: {key} is missing")
        return default
    v = table[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
        raise ValueError(f"{where}: {key} must be a number, got {v!r}")
    return float(v)


def load_space(path: str | Path | None = None, gains_dir: str | Path | None = None) -> SearchSpace:
    """A :class:`SearchSpace` from a TOML file (:data:`DEFAULT_SPACE` when None); errors name the
    file and the entry."""
    path = Path(path) if path is not None else DEFAULT_SPACE
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ValueError(f"search space {path}: {exc}") from None
    unknown = set(data) - {"base", "gain", "objective", "start"}
    if unknown:
        raise ValueError(f"search space {path}: unknown keys {sorted(unknown)}; expected base, gain, objective, start")
    base_name = str(data.get("base", "tuned"))
    base = resolve_gains(base_name, gains_dir)
    if base.gains is None:
        raise ValueError(f"search space {path}: base {base_name!r} is a schedule; name one set of gains")
    dims = []
    for k, g in enumerate(data.get("gain", [])):
        where = f"search space {path}, gain entry {k + 1}"
        if not isinstance(g, dict) or "name" not in g:
            raise ValueError(f"{where}: needs a name")
        name = g["name"]
        if name not in GAIN_BOUNDS:
            raise ValueError(f"{where}: unknown gain {name!r}; use one of {', '.join(GAIN_BOUNDS)}")
        extra = set(g) - {"name", "low", "high", "log", "per_joint"}
        if extra:
            raise ValueError(f"{where} ({name}): unknown keys {sorted(extra)}")
        low, high = _number(g, "low", where), _number(g, "high", where)
        bound = GAIN_BOUNDS[name]
        if not low < high:
            raise ValueError(f"{where} ({name}): low {low:g} must be below high {high:g}")
        if low < bound.min or (bound.min_exclusive and low <= bound.min) or high > bound.max:
            raise ValueError(f"{where} ({name}): [{low:g}, {high:g}] leaves the gain's bounds "
                             f"{'(' if bound.min_exclusive else '['}{bound.min:g}, {bound.max:g}] {bound.unit}")
        log = bool(g.get("log", False))
        if log and low <= 0:
            raise ValueError(f"{where} ({name}): a log-scale range must start above 0, got low = {low:g}")
        dims.append(Dimension(name, low, high, log, bool(g.get("per_joint", False))))
    if not dims:
        raise ValueError(f"search space {path}: no [[gain]] entries: nothing to search")
    obj = data.get("objective", {})
    allowed = set(Objective.__dataclass_fields__)
    if set(obj) - allowed:
        raise ValueError(f"search space {path}: unknown objective keys {sorted(set(obj) - allowed)}; "
                         f"use {', '.join(sorted(allowed))}")
    objective = Objective(**{k: _number(obj, k, f"search space {path}, [objective]") for k in obj})
    for k in ("error_scale_deg", "settling_scale_s", "ise_scale_deg2s"):
        if getattr(objective, k) <= 0:
            raise ValueError(f"search space {path}, [objective]: {k} must be > 0")
    try:
        return SearchSpace(base.gains, tuple(dims), objective, dict(data.get("start", {})), base_name)
    except ValueError as exc:
        raise ValueError(f"search space {path}: {exc}".replace("search space: ", "")) from None
