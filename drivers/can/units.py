"""Counts <-> SI units of every CAN channel: :class:`Units`, built from the ``[units]`` section
of the configuration (:class:`drivers.can.config.UnitsConfig`).

The driver decodes the TPDOs with it and the emulated devices encode their readings with it,
so both ends of the bus use one definition (the tests check that it round-trips).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from model.params import N_ANGLES, N_CABLES

if TYPE_CHECKING:
    from drivers.can.config import UnitsConfig


def _per_channel(value, n: int, dtype=float) -> np.ndarray:
    arr = np.asarray(value, dtype=dtype)
    out = np.broadcast_to(arr, (n,)).astype(dtype)
    out.setflags(write=False)
    return out


INT32 = (-(2**31), 2**31 - 1)
INT16 = (-(2**15), 2**15 - 1)


@dataclass(frozen=True)
class Units:
    """Counts <-> SI for every channel (arrays in cable / generalised-coordinate order).

    motor: L_s = (counts - zero) / counts_per_m      m
    table: x   = (counts - zero) / counts_per_m      m
    angle: a   = (counts - zero) / counts_per_rad    rad, order alpha_1, beta_1, ..., beta_6
    force: F   = (counts - zero) * n_per_count       N
    """

    drive_counts_per_m: np.ndarray       # (18,)
    drive_zero: np.ndarray               # (18,)
    table_counts_per_m: float
    table_zero: int
    angle_counts_per_rad: np.ndarray     # (12,)
    angle_zero: np.ndarray               # (12,)
    force_n_per_count: np.ndarray        # (18,)
    force_zero: np.ndarray               # (18,) float: a tare may set fractions of a count

    @classmethod
    def from_config(cls, u: UnitsConfig) -> "Units":
        return cls(_per_channel(u.drive_counts_per_m, N_CABLES), _per_channel(u.drive_zero_counts, N_CABLES),
                   float(u.table_counts_per_m), int(u.table_zero_counts),
                   _per_channel(u.angle_counts_per_rad, N_ANGLES), _per_channel(u.angle_zero_counts, N_ANGLES),
                   _per_channel(u.force_n_per_count, N_CABLES), _per_channel(u.force_zero_counts, N_CABLES))

    def with_force_zero(self, zero: np.ndarray) -> "Units":
        return Units(self.drive_counts_per_m, self.drive_zero, self.table_counts_per_m, self.table_zero,
                     self.angle_counts_per_rad, self.angle_zero, self.force_n_per_count,
                     _per_channel(zero, N_CABLES))

    # motor displacement L_s (m) <-> encoder counts
    def metres_from_drive_counts(self, counts, idx=slice(None)) -> np.ndarray:
        return (np.asarray(counts, dtype=float) - self.drive_zero[idx]) / self.drive_counts_per_m[idx]

    def drive_counts_from_metres(self, metres, idx=slice(None)) -> np.ndarray:
        c = np.rint(np.asarray(metres, dtype=float) * self.drive_counts_per_m[idx] + self.drive_zero[idx])
        return np.clip(c, *INT32).astype(np.int64)

    def metres_from_table_counts(self, counts) -> float:
        return (float(counts) - self.table_zero) / self.table_counts_per_m

    def table_counts_from_metres(self, metres: float) -> int:
        return int(np.clip(round(float(metres) * self.table_counts_per_m + self.table_zero), *INT32))

    def radians_from_angle_counts(self, counts, idx=slice(None)) -> np.ndarray:
        return (np.asarray(counts, dtype=float) - self.angle_zero[idx]) / self.angle_counts_per_rad[idx]

    def angle_counts_from_radians(self, radians, idx=slice(None)) -> np.ndarray:
        c = np.rint(np.asarray(radians, dtype=float) * self.angle_counts_per_rad[idx] + self.angle_zero[idx])
        return np.clip(c, *INT16).astype(np.int64)

    def newtons_from_force_counts(self, counts, idx=slice(None)) -> np.ndarray:
        return (np.asarray(counts, dtype=float) - self.force_zero[idx]) * self.force_n_per_count[idx]

    def force_counts_from_newtons(self, newtons, idx=slice(None)) -> np.ndarray:
        c = np.rint(np.asarray(newtons, dtype=float) / self.force_n_per_count[idx] + self.force_zero[idx])
        return np.clip(c, *INT16).astype(np.int64)

    def resolution(self) -> dict[str, float]:
        """Worst step of one count per kind, SI."""
        return {"motor_m": float(np.max(1.0 / np.abs(self.drive_counts_per_m))),
                "table_m": 1.0 / abs(self.table_counts_per_m),
                "angle_rad": float(np.max(1.0 / np.abs(self.angle_counts_per_rad))),
                "force_n": float(np.max(np.abs(self.force_n_per_count)))}
