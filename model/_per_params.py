"""A cache of what is derived from a :class:`~model.params.RobotParams`, per params object.

Hashing a params object is slow (an as-built robot carries hundreds of per-hole values: ~6 us
a hash), and the hot paths (a control tick calls the cable kinematics several times) must not
pay it. The cache holds the object itself, so an id cannot be reused while its entry lives.
"""

from __future__ import annotations

import functools
from typing import Callable, TypeVar

T = TypeVar("T")

#: entries a cache holds before it starts afresh (a process uses a handful of robots)
MAX_ENTRIES = 32


def per_params(build: Callable[[object], T]) -> Callable[[object], T]:
    """``build(params)`` computed once per params object (params are frozen, so never stale)."""
    cache: dict[int, tuple[object, T]] = {}

    @functools.wraps(build)
    def cached(params) -> T:
        hit = cache.get(id(params))
        if hit is not None and hit[0] is params:
            return hit[1]
        if len(cache) >= MAX_ENTRIES:
            cache.clear()
        value = build(params)
        cache[id(params)] = (params, value)
        return value

    cached.cache_clear = cache.clear            # type: ignore[attr-defined]
    return cached
