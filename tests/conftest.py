"""Shared fixtures for the whole suite."""

from __future__ import annotations

import numpy as np
import pytest

from model.params import RobotParams


@pytest.fixture(scope="session")
def params() -> RobotParams:
    return RobotParams()


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20230904)


def random_angles(rng: np.random.Generator, params: RobotParams, n: int | None = None,
                  fraction: float = 0.95) -> np.ndarray:
    """Seeded random joint angles inside the joint limits, shape (6, 2) or (n, 6, 2)."""
    lim = params.joint_limit_array() * fraction
    shape = (N := 1 if n is None else n, 6, 2)
    a = rng.uniform(lim[..., 0], lim[..., 1], size=shape)
    return a[0] if n is None else a
