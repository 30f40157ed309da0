"""Gain presets as TOML files, and gain schedules by the declared payload.

A gain file holds one named preset: either one set of :class:`~model.gains.ControlGains`
(``[gains]``) or a schedule (``[[schedule]]`` entries, each ``payload_kg`` and its
``[schedule.gains]``) that the loop interpolates from the payload the robot model declares
(:attr:`model.params.RobotParams.payload`). ``csr tune`` writes them; ``csr experiment --gains
FILE``, ``PUT /api/gains`` (``preset`` = a file's name in ``data_dir/gains``) and the Control
panel's preset list read them. An optional ``[provenance]`` table says where the gains came from
(the tune's study, its objective, the robots it searched on). SI units throughout.

    name = "prototype-tuned"
    description = "csr tune on prototype seeds 1-3, ideal and 0.1 kg"
    [gains]
    k_pp = 0.012
    k_ia = 0.99
    ...
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import tomli_w
from pydantic import ValidationError

from model.gains import GAIN_NAMES, GAIN_PRESETS, ControlGains

#: payload points checked between two schedule entries: every interpolated set must be valid
_CHECK_POINTS = 16
#: a preset name that ``csr tune`` writes as ``NAME.toml``: never a path
PRESET_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


@dataclass(frozen=True)
class GainSchedule:
    """Gains per payload mass: ``payloads`` (K,) kg ascending, ``gains`` K sets. :meth:`at`
    interpolates every gain linearly (per cable) between the two entries around the mass;
    beyond the ends it keeps the nearest entry (:meth:`covers` says whether a mass is inside).
    The categorical fields (``preload``, ``force_error``) must agree across the entries."""

    payloads: tuple[float, ...]
    gains: tuple[ControlGains, ...]

    def __post_init__(self):
        if len(self.payloads) != len(self.gains) or not self.payloads:
            raise ValueError("a gain schedule needs one gain set per payload, and at least one")
        p = np.asarray(self.payloads, dtype=float)
        if not np.all(np.isfinite(p)) or np.any(p < 0):
            raise ValueError(f"gain schedule: payloads must be finite and >= 0 kg, got {list(self.payloads)}")
        if np.any(np.diff(p) <= 0):
            raise ValueError(f"gain schedule: payloads must be strictly ascending, got {list(self.payloads)}")
        first = self.gains[0]
        for g, m in zip(self.gains[1:], self.payloads[1:]):
            for name in ("preload", "force_error"):
                if getattr(g, name) != getattr(first, name):
                    raise ValueError(f"gain schedule: {name} is {getattr(g, name)!r} at {m:g} kg but "
                                     f"{getattr(first, name)!r} at {self.payloads[0]:g} kg; it cannot be interpolated")
        for k in range(len(p) - 1):                 # every interpolated set must be valid gains
            for m in np.linspace(p[k], p[k + 1], _CHECK_POINTS)[1:-1]:
                try:
                    self.at(float(m))
                except ValueError as exc:
                    raise ValueError(f"gain schedule: the gains interpolated at {m:.4g} kg are invalid: {exc}") from None

    def covers(self, mass: float) -> bool:
        """Whether ``mass`` kg lies within the scheduled payloads (no extrapolation needed)."""
        return self.payloads[0] - 1e-12 <= mass <= self.payloads[-1] + 1e-12

    def at(self, mass: float) -> ControlGains:
        """The gains for a payload of ``mass`` kg (the nearest end beyond the schedule)."""
        p = np.asarray(self.payloads)
        if mass <= p[0] or len(p) == 1:
            return self.gains[0]
        if mass >= p[-1]:
            return self.gains[-1]
        k = int(np.searchsorted(p, mass) - 1)
        w = (mass - p[k]) / (p[k + 1] - p[k])
        a, b = self.gains[k].arrays(), self.gains[k + 1].arrays()
        values = {}
        for name in GAIN_NAMES:
            v = a[name] + w * (b[name] - a[name])      # exact where the two agree
            per_cable = isinstance(getattr(self.gains[k], name), tuple) or isinstance(getattr(self.gains[k + 1], name), tuple)
            values[name] = tuple(float(x) for x in v) if per_cable else float(v[0])
        return ControlGains(**values, preload=self.gains[k].preload, force_error=self.gains[k].force_error)


@dataclass(frozen=True)
class GainPreset:
    """One named preset: fixed ``gains`` or a ``schedule`` (exactly one of them)."""

    name: str
    gains: ControlGains | None = None
    schedule: GainSchedule | None = None
    description: str = ""
    provenance: dict = field(default_factory=dict)
    path: Path | None = None        # the file it came from; None for the built-in presets

    def __post_init__(self):
        if (self.gains is None) == (self.schedule is None):
            raise ValueError(f"gain preset {self.name!r}: give either gains or a schedule")

    def for_payload(self, mass: float) -> ControlGains:
        """The gains to use with a declared payload of ``mass`` kg (0 without one)."""
        return self.gains if self.schedule is None else self.schedule.at(mass)

    def to_toml(self) -> str:
        data: dict = {"name": self.name}
        if self.description:
            data["description"] = self.description
        if self.gains is not None:
            data["gains"] = _gains_table(self.gains)
        else:
            data["schedule"] = [{"payload_kg": float(m), "gains": _gains_table(g)}
                                for m, g in zip(self.schedule.payloads, self.schedule.gains)]
        if self.provenance:
            data["provenance"] = self.provenance
        return tomli_w.dumps(data)

    def write(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(self.to_toml())
        tmp.replace(path)
        return path


def _gains_table(gains: ControlGains) -> dict:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in gains.model_dump(mode="json").items()}


def _gains_from(table, where: str) -> ControlGains:
    if not isinstance(table, dict):
        raise ValueError(f"{where}: expected a table of gains")
    try:
        return ControlGains(**table)
    except ValidationError as exc:
        raise ValueError(f"{where}: " + "; ".join(f"{'.'.join(map(str, e['loc'])) or 'gains'}: "
                                                  f"{e['msg'].removeprefix('Value error, ')}"
                                                  for e in exc.errors())) from None
    except TypeError as exc:
        raise ValueError(f"{where}: {exc}") from None


def load_gain_file(path: str | Path) -> GainPreset:
    """Read a gain file; a file that cannot be read, or whose gains are invalid, raises
    ValueError naming the file and the gain. The name defaults to the file's stem."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ValueError(f"gain file {path}: {exc}") from None
    unknown = set(data) - {"name", "description", "gains", "schedule", "provenance"}
    if unknown:
        raise ValueError(f"gain file {path}: unknown keys {sorted(unknown)}; expected name, description, "
                         f"gains or schedule, provenance")
    name = str(data.get("name", path.stem))
    if ("gains" in data) == ("schedule" in data):
        raise ValueError(f"gain file {path}: give either a [gains] table or [[schedule]] entries")
    if "gains" in data:
        gains, schedule = _gains_from(data["gains"], f"gain file {path}, [gains]"), None
    else:
        entries = data["schedule"]
        if not isinstance(entries, list) or not entries:
            raise ValueError(f"gain file {path}: [[schedule]] needs at least one entry")
        payloads, sets = [], []
        for k, e in enumerate(entries):
            if not isinstance(e, dict) or "payload_kg" not in e or "gains" not in e:
                raise ValueError(f"gain file {path}: schedule entry {k + 1} needs payload_kg and gains")
            try:
                payloads.append(float(e["payload_kg"]))
            except (TypeError, ValueError):
                raise ValueError(f"gain file {path}: schedule entry {k + 1}: payload_kg must be a number") from None
            sets.append(_gains_from(e["gains"], f"gain file {path}, schedule entry {k + 1}"))
        try:
            gains, schedule = None, GainSchedule(tuple(payloads), tuple(sets))
        except ValueError as exc:
            raise ValueError(f"gain file {path}: {exc}") from None
    return GainPreset(name, gains, schedule, str(data.get("description", "")), dict(data.get("provenance", {})), path)


def builtin_presets() -> dict[str, GainPreset]:
    """The presets of :data:`model.gains.GAIN_PRESETS` as :class:`GainPreset`."""
    return {k: GainPreset(k, g, description=f"built-in preset {k!r}") for k, g in GAIN_PRESETS.items()}


def gain_library(directory: str | Path | None, *, errors: list[str] | None = None) -> dict[str, GainPreset]:
    """The built-in presets and every ``*.toml`` gain file in ``directory`` (by name). A file
    that does not load, or whose name is taken, raises ValueError naming it; with an ``errors``
    list, its message goes there instead and the others still load."""
    presets = builtin_presets()
    if directory is None or not Path(directory).is_dir():
        return presets
    for path in sorted(Path(directory).glob("*.toml")):
        try:
            preset = load_gain_file(path)
            if preset.name in presets:
                other = presets[preset.name].path or "a built-in preset"
                raise ValueError(f"gain file {path}: the name {preset.name!r} is taken by {other}; rename one")
        except ValueError as exc:
            if errors is None:
                raise
            errors.append(str(exc))
            continue
        presets[preset.name] = preset
    return presets


def unknown_preset_message(name: str, presets, errors: list[str]) -> str:
    """Why ``name`` is no preset: the ones there are, and the gain files that did not load."""
    text = f"unknown gain preset {name!r}; use one of {', '.join(presets)}"
    return text + (f" (gain files that do not load: {'; '.join(errors)})" if errors else "")


def resolve_gains(spec: str, directory: str | Path | None = None) -> GainPreset:
    """A preset by name (built-in, or a file in ``directory``), or a gain file by path whose name
    no other preset has. ValueError names what is wrong; a gain file in ``directory`` that does
    not load hides no other and is named when ``spec`` is unknown."""
    errors: list[str] = []
    presets = gain_library(directory, errors=errors)
    if spec.endswith(".toml") or "/" in spec:
        if not Path(spec).is_file():
            raise ValueError(f"gain file {spec}: no such file")
        preset = load_gain_file(spec)
        other = presets.get(preset.name)
        if other is not None and (other.path is None or other.path.resolve() != Path(spec).resolve()):
            raise ValueError(f"gain file {spec}: the name {preset.name!r} is taken by "
                             f"{other.path or 'a built-in preset'}; rename one")
        return preset
    if spec not in presets:
        raise ValueError(unknown_preset_message(spec, presets, errors) + "; or give a gain file's path (.toml)")
    return presets[spec]
