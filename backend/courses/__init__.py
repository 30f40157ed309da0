"""Confined-space courses: obstacle presets for trying follow-the-leader (and for its tests).

A course is a TOML file in this folder (or anywhere, by path): a ``description`` and
``[[ring]]`` entries, each a circle of ``spheres`` spheres of ``sphere_radius`` (m) whose centres
lie ``radius`` (m) from the ring's ``center`` (world frame, m), in the plane normal to its
``axis`` (by default the direction from the ring before to the ring after it; +X for the first
of a lone ring), and ``[[sphere]]`` entries (``center``, ``radius``, ``name``). Loading one
gives the console's obstacles (spheres): ``PUT /api/console/course``; its rings' centres, in
order, are the course's *gates*, the points to steer through (``GET /api/console/courses``,
:func:`model.planning.pursuit_rates`).
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import NamedTuple

import numpy as np

COURSES_DIR = Path(__file__).resolve().parent


class CourseError(ValueError):
    """A course file that cannot be loaded; the message names the file and the entry."""


class Course(NamedTuple):
    """A loaded course: its description, its obstacles (spheres: ``{"center": [x, y, z],
    "radius": r, "name": ...}``, m) and its gates (the rings' centres in order, (3,) m each)."""

    description: str
    obstacles: list[dict]
    gates: list[list[float]]


def course_names() -> list[str]:
    """The courses shipped in this folder (file names without ``.toml``)."""
    return sorted(p.stem for p in COURSES_DIR.glob("*.toml"))


def _vector(value, what: str) -> np.ndarray:
    v = np.asarray(value, dtype=float) if isinstance(value, (list, tuple)) else None
    if v is None or v.shape != (3,) or not np.all(np.isfinite(v)):
        raise CourseError(f"{what} must be 3 finite numbers (m); got {value!r}")
    return v


def _positive(value, what: str) -> float:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise CourseError(f"{what} must be a positive number (m); got {value!r}")
    return float(value)


def load_course(name: str | Path) -> Course:
    """The course ``name`` (one of :func:`course_names`, or a path to a TOML file)."""
    path = Path(name)
    if path.suffix != ".toml":
        if str(name) not in course_names():
            raise CourseError(f"no course {str(name)!r}; there are: {', '.join(course_names())}")
        path = COURSES_DIR / f"{name}.toml"
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise CourseError(f"{path.name}: {exc}") from None
    rings = data.get("ring", [])
    out: list[dict] = []
    centres = [_vector(r.get("center"), f"{path.name}: ring {k + 1} center") for k, r in enumerate(rings)]
    for k, ring in enumerate(rings):
        what = f"{path.name}: ring {k + 1}"
        radius = _positive(ring.get("radius"), f"{what} radius")
        ball = _positive(ring.get("sphere_radius"), f"{what} sphere_radius")
        count = ring.get("spheres", 12)
        if not (isinstance(count, int) and 3 <= count <= 48):
            raise CourseError(f"{what} spheres must be a whole number from 3 to 48; got {count!r}")
        if "axis" in ring:
            axis = _vector(ring["axis"], f"{what} axis")
        else:
            before = centres[k - 1] if k > 0 else centres[k] - np.array([1.0, 0.0, 0.0])
            after = centres[k + 1] if k + 1 < len(centres) else centres[k] + (centres[k] - before)
            axis = after - before
        norm = float(np.linalg.norm(axis))
        if norm <= 0:
            raise CourseError(f"{what} axis must not be zero")
        axis = axis / norm
        u = np.cross(axis, [0.0, 0.0, 1.0] if abs(axis[2]) < 0.9 else [1.0, 0.0, 0.0])
        u /= np.linalg.norm(u)
        w = np.cross(axis, u)
        label = str(ring.get("name") or f"ring {k + 1}")
        for j in range(count):
            phi = 2 * math.pi * j / count
            c = centres[k] + radius * (math.cos(phi) * u + math.sin(phi) * w)
            out.append({"center": c.tolist(), "radius": ball, "name": f"{label}.{j + 1}"})
    for k, sphere in enumerate(data.get("sphere", [])):
        what = f"{path.name}: sphere {k + 1}"
        out.append({"center": _vector(sphere.get("center"), f"{what} center").tolist(),
                    "radius": _positive(sphere.get("radius"), f"{what} radius"),
                    "name": str(sphere.get("name") or f"sphere {k + 1}")})
    if not out:
        raise CourseError(f"{path.name}: no [[ring]] or [[sphere]] entries")
    return Course(str(data.get("description", "")), out, [c.tolist() for c in centres])
