"""Obstacles as exact signed distance functions, and the clearance of the arm's backbone.

Every obstacle has ``distance(points) -> signed distance`` (m): positive outside, zero on the
surface, negative inside. Each is an exact Euclidean signed distance, hence 1-Lipschitz, which
is what makes :func:`backbone_clearance` conservative: the arm is checked at points spaced at
most ``spacing`` apart along each link, and ``spacing / 2`` is taken off the result.

The backbone is the chain of segments Link_0 (from its proximal end to O_m1) and Link_i (O_mi
to O_m(i+1)); each link is a tube of radius ``params.disc_radius`` around its segment.
Coordinates are in whatever frame the caller uses for both (the planner: the world frame).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from model._obstacle_kernels import _sphere_clearances
from model.params import N_LINKS


class ObstacleError(ValueError):
    """An obstacle with no geometric meaning (negative radius, non-finite centre...)."""


@runtime_checkable
class Obstacle(Protocol):
    """Anything with a ``name`` and an exact signed distance ``distance(points (..., 3)) -> (...)``."""

    name: str

    def distance(self, points) -> np.ndarray: ...


def _vec3(value, what: str) -> tuple[float, float, float]:
    a = np.asarray(value, dtype=float)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ObstacleError(f"{what} must be 3 finite numbers (m); got {value!r}")
    return tuple(float(x) for x in a)


def _positive(value, what: str) -> float:
    v = float(value)
    if not (np.isfinite(v) and v > 0.0):
        raise ObstacleError(f"{what} must be a positive finite length (m); got {value!r}")
    return v


@dataclass(frozen=True)
class Sphere:
    """A ball of ``radius`` (m) around ``center`` (3,) m."""

    center: tuple[float, float, float]
    radius: float
    name: str = "sphere"

    def __post_init__(self):
        object.__setattr__(self, "center", _vec3(self.center, f"{self.name}: center"))
        object.__setattr__(self, "radius", _positive(self.radius, f"{self.name}: radius"))

    def distance(self, points) -> np.ndarray:
        """Signed distance (...,) m of ``points`` (..., 3) m."""
        p = np.asarray(points, dtype=float)
        return np.linalg.norm(p - np.asarray(self.center), axis=-1) - self.radius


@dataclass(frozen=True)
class Box:
    """A box of ``half_extents`` (3,) m about ``center`` (3,) m; ``rotation`` (3, 3) has its axes as columns."""

    center: tuple[float, float, float]
    half_extents: tuple[float, float, float]
    rotation: tuple = field(default=((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)))
    name: str = "box"

    def __post_init__(self):
        object.__setattr__(self, "center", _vec3(self.center, f"{self.name}: center"))
        h = _vec3(self.half_extents, f"{self.name}: half_extents")
        if min(h) <= 0.0:
            raise ObstacleError(f"{self.name}: half_extents must be positive (m); got {h}")
        object.__setattr__(self, "half_extents", h)
        r = np.asarray(self.rotation, dtype=float)
        if r.shape != (3, 3) or not np.allclose(r.T @ r, np.eye(3), atol=1e-9) or np.linalg.det(r) < 0:
            raise ObstacleError(f"{self.name}: rotation must be a proper 3x3 rotation matrix")
        object.__setattr__(self, "rotation", tuple(tuple(float(x) for x in row) for row in r))

    def distance(self, points) -> np.ndarray:
        """Signed distance (...,) m of ``points`` (..., 3) m."""
        p = np.asarray(points, dtype=float) - np.asarray(self.center)
        local = p @ np.asarray(self.rotation)               # coordinates along the box axes
        q = np.abs(local) - np.asarray(self.half_extents)
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
        inside = np.minimum(q.max(axis=-1), 0.0)
        return outside + inside


@dataclass(frozen=True)
class Cylinder:
    """A solid cylinder of ``radius`` (m) with flat ends, its axis from ``start`` to ``end`` (3,) m."""

    start: tuple[float, float, float]
    end: tuple[float, float, float]
    radius: float
    name: str = "cylinder"

    def __post_init__(self):
        object.__setattr__(self, "start", _vec3(self.start, f"{self.name}: start"))
        object.__setattr__(self, "end", _vec3(self.end, f"{self.name}: end"))
        object.__setattr__(self, "radius", _positive(self.radius, f"{self.name}: radius"))
        if np.linalg.norm(np.subtract(self.end, self.start)) <= 0.0:
            raise ObstacleError(f"{self.name}: start and end coincide; the axis has no length")

    def distance(self, points) -> np.ndarray:
        """Signed distance (...,) m of ``points`` (..., 3) m."""
        a, b = np.asarray(self.start), np.asarray(self.end)
        length = float(np.linalg.norm(b - a))
        axis = (b - a) / length
        p = np.asarray(points, dtype=float) - 0.5 * (a + b)
        along = p @ axis
        radial = np.linalg.norm(p - along[..., None] * axis, axis=-1)
        q = np.stack([radial - self.radius, np.abs(along) - 0.5 * length], axis=-1)
        return np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(axis=-1), 0.0)


def check_obstacles(obstacles) -> tuple:
    """Return ``obstacles`` as a tuple, or raise ObstacleError naming the one without ``distance``."""
    out = tuple(obstacles)
    for k, ob in enumerate(out):
        if not isinstance(ob, Obstacle):
            raise ObstacleError(f"obstacles[{k}] ({ob!r}) has no name and distance(points) method")
    return out


def backbone_clearance(obstacle: Obstacle, joint_centers, base, link_radius: float,
                       spacing: float = 0.002) -> np.ndarray:
    """Conservative clearance (m) of each link tube from ``obstacle``, shape (..., 7).

    ``joint_centers`` (..., 7, 3) are O_m1..O_m7 and ``base`` (..., 3) the proximal end of
    Link_0; column 0 is Link_0, column i is Link_i (O_mi to O_m(i+1)). A link is sampled at
    most ``spacing`` apart; the result is ``min distance - link_radius - spacing / 2``, which
    never exceeds the true clearance of the tube (signed distances are 1-Lipschitz).
    """
    c = np.asarray(joint_centers, dtype=float)
    b = np.asarray(base, dtype=float)
    starts = np.concatenate([b[..., None, :], c[..., :-1, :]], axis=-2)   # (..., 7, 3)
    ends = c
    longest = np.linalg.norm(ends - starts, axis=-1).reshape(-1, N_LINKS).max(axis=0)   # (7,)
    out = np.empty(c.shape[:-1])
    for k in range(N_LINKS):
        m = max(2, int(np.ceil(float(longest[k]) / spacing)) + 1)
        f = np.linspace(0.0, 1.0, m)
        pts = starts[..., k, None, :] + f[:, None] * (ends[..., k, None, :] - starts[..., k, None, :])
        out[..., k] = obstacle.distance(pts).min(axis=-1)
    return out - link_radius - 0.5 * spacing


def sphere_clearances(centres, radii, joint_centers, base, link_radius: float) -> np.ndarray:
    """Exact clearance (K, 7) m of each link tube from each of K spheres at once.

    ``centres`` (K, 3) m and ``radii`` (K,) m are the spheres; ``joint_centers`` (7, 3) are
    O_m1..O_m7 and ``base`` (3,) the proximal end of Link_0, as for :func:`backbone_clearance`.
    Entry (k, i) is the distance from sphere k's centre to link i's segment, less the sphere's
    radius and ``link_radius``: the tube's true clearance (negative when they overlap). One
    compiled pass (a few microseconds for a course's 48 spheres), as the feed checks it at every
    look-ahead step.
    """
    c = np.ascontiguousarray(joint_centers, dtype=float)
    centres = np.ascontiguousarray(centres, dtype=float).reshape(-1, 3)
    radii = np.ascontiguousarray(radii, dtype=float).reshape(-1)
    if c.shape != (N_LINKS, 3) or len(radii) != len(centres):
        raise ValueError(f"joint_centers must be ({N_LINKS}, 3) and radii one per centre; got {c.shape}, "
                         f"{len(radii)} radii for {len(centres)} centres")
    out = np.empty((len(centres), N_LINKS))
    _sphere_clearances(centres, radii, np.ascontiguousarray(base, dtype=float), c, float(link_radius), out)
    return out
