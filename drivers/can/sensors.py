"""The latest reading of every channel as the TPDOs brought it: :class:`SensorImage`.

Each TPDO is decoded into counts (its :class:`~drivers.can.pdo_layout.PdoLayout`) and checked
before it is taken: a value beyond the configured ranges (``[limits]``), or an encoder or
angle that jumped further than its maximum speed allows since the TPDO before, makes the
whole TPDO malformed (recorded on its node, not taken). :meth:`SensorImage.frame` turns the
counts into a :class:`~drivers.base.SensorFrame` in SI units, with an age per channel.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Callable

import numpy as np

from drivers.base import SensorFrame
from drivers.can.config import DRIVE_TYPES, LimitsConfig
from drivers.can.nodes import RemoteDevice, Tpdo
from drivers.can.pdo_layout import PdoLayout
from drivers.can.protocol import NO_READING, OD_ANALOGUE_INPUT, OD_POSITION_ACTUAL, OD_STATUSWORD
from drivers.can.units import Units
from model.params import ANGLE_NAMES, N_ANGLES, N_CABLES

# Channel kinds a mapped value goes to ("" for mapped but not used).
MOTOR, TABLE, STATUS, ANGLE, FORCE = "motor", "table", "status", "angle", "force"


def sink_of(device: RemoteDevice, entry: tuple[int, int]) -> tuple[str, int]:
    """(channel kind, channel index) of a value a node maps into a TPDO."""
    t = device.cfg.type
    if t in DRIVE_TYPES:
        if entry == OD_POSITION_ACTUAL:
            return (MOTOR, device.drive_index) if t == "cable_drive" else (TABLE, 0)
        if entry == OD_STATUSWORD:
            return STATUS, device.drive_index
        return "", 0
    index, sub = entry
    if index != OD_ANALOGUE_INPUT or not 1 <= sub <= device.cfg.channel_count:
        return "", 0
    if t == "force_board":
        return FORCE, device.cfg.cables[sub - 1] - 1
    return ANGLE, ANGLE_NAMES.index(device.cfg.angles[sub - 1])


class SensorImage:
    """Counts of every channel (cable order; angles alpha_1, beta_1, ...), the statusword of
    every drive (the table's last), and when each TPDO came (driver clock ``rx``, and wall).

    ``lock`` guards all of it, and the receive callbacks' records on the nodes too.
    ``source[kind][i]``: the TPDO that carries channel i.
    """

    def __init__(self, limits: LimitsConfig):
        self.limits = limits
        self.lock = threading.Lock()
        self.counts = {MOTOR: np.zeros(N_CABLES), TABLE: np.zeros(1), ANGLE: np.zeros(N_ANGLES),
                       FORCE: np.zeros(N_CABLES), STATUS: np.zeros(N_CABLES + 1, dtype=np.int64)}
        self.source = {kind: np.zeros(len(values), dtype=np.int64) for kind, values in self.counts.items()}
        self.tpdos: list[Tpdo] = []
        self.rx = np.zeros(0)
        self.rx_wall = np.zeros(0)

    def add_tpdo(self, device: RemoteDevice, layout: PdoLayout) -> Tpdo:
        """Decode this TPDO of ``device`` into its channels."""
        tp = Tpdo(len(self.tpdos), device, layout, [sink_of(device, entry) for entry in layout.entries])
        for kind, i in tp.sinks:
            if kind:
                self.source[kind][i] = tp.k
        device.tpdos.append(tp)
        self.tpdos.append(tp)
        return tp

    def clear(self) -> None:
        """No TPDO yet (the channels are rebuilt: :meth:`add_tpdo`)."""
        self.tpdos.clear()
        self.rx = np.zeros(0)
        self.rx_wall = np.zeros(0)

    def reset_times(self) -> None:
        """Every TPDO added is still to come."""
        self.rx = np.full(len(self.tpdos), -math.inf)
        self.rx_wall = np.full(len(self.tpdos), -math.inf)

    def take(self, tp: Tpdo, data: bytes, now: float, units: Units, period: float) -> None:
        """A TPDO came at ``now``: checked, then taken, or its node's ``malformed`` set."""
        try:
            values = tp.layout.unpack(data)
        except ValueError as exc:
            self._malformed(tp.device, str(exc), now)
            return
        with self.lock:
            problem = self._implausible(tp, values, now, units, period)
            if problem is not None:
                tp.device.malformed = tp.device.malformed or f"TPDO 0x{tp.layout.cob_id:03X}: {problem}"
                tp.device.malformed_time = now
                return
            for (kind, i), v in zip(tp.sinks, values):
                if kind:
                    self.counts[kind][i] = v
            self.rx[tp.k] = now
            self.rx_wall[tp.k] = time.monotonic()

    def note_malformed(self, device: RemoteDevice, what: str, now: float) -> None:
        """A frame of ``device`` could not be decoded."""
        self._malformed(device, what, now)

    def _malformed(self, device: RemoteDevice, what: str, now: float) -> None:
        with self.lock:
            if device.malformed is None:
                device.malformed = what
            device.malformed_time = now

    def _implausible(self, tp: Tpdo, values, now: float, u: Units, period: float) -> str | None:
        """What is wrong with the TPDO's values (lock held), None if nothing: a reading out of
        range, or a jump faster than the channel's maximum speed since the last TPDO."""
        lim, counts = self.limits, self.counts
        seen = math.isfinite(self.rx[tp.k])
        dt = max(now - self.rx[tp.k], 0.0) + period if seen else math.inf
        for (kind, i), v in zip(tp.sinks, values):
            if kind == MOTOR:
                jump = abs(v - counts[MOTOR][i])
                if seen and jump > lim.motor_speed_max * dt * abs(u.drive_counts_per_m[i]) + 2:
                    return f"encoder of C{i + 1} jumped {jump:.0f} counts"
            elif kind == TABLE:
                if seen and abs(v - counts[TABLE][0]) > lim.table_speed_max * dt * abs(u.table_counts_per_m) + 2:
                    return "table encoder jumped"
            elif kind == ANGLE and v != NO_READING:
                a = (v - u.angle_zero[i]) / u.angle_counts_per_rad[i]
                last = counts[ANGLE][i]
                if abs(a) > lim.angle_range_rad:
                    return f"{ANGLE_NAMES[i]} reads {math.degrees(a):.1f} deg"
                if seen and last != NO_READING and \
                        abs(v - last) > lim.joint_rate_max * dt * abs(u.angle_counts_per_rad[i]) + 3:
                    return f"{ANGLE_NAMES[i]} jumped {abs(v - last):.0f} counts"
            elif kind == FORCE and v != NO_READING:
                f = (v - u.force_zero[i]) * u.force_n_per_count[i]
                if not lim.force_range_n[0] <= f <= lim.force_range_n[1]:
                    return f"force of C{i + 1} reads {f:.1f} N"
        return None

    def no_reading(self, kind: str) -> np.ndarray:
        """Channels of ``kind`` (ANGLE or FORCE) whose board reports no reading."""
        with self.lock:
            return np.flatnonzero(self.counts[kind] == NO_READING)

    def frame(self, now: float, age_of: Callable[[np.ndarray], np.ndarray], timeout: float,
              units: Units) -> SensorFrame:
        """The SI frame at ``now``. ``age_of``: the age (s) of TPDOs received at the given times; a
        channel whose TPDO is older than ``timeout`` is invalid (NaN)."""
        with self.lock:
            counts = {kind: values.copy() for kind, values in self.counts.items()}
            rx = self.rx.copy()
        ages = age_of(rx)

        def age_valid(kind):
            age = ages[self.source[kind]]
            return np.where(np.isfinite(age), np.maximum(age, 0.0), np.inf), np.isfinite(age) & (age <= timeout)

        m_age, m_ok = age_valid(MOTOR)
        a_age, a_ok = age_valid(ANGLE)
        f_age, f_ok = age_valid(FORCE)
        t_age, t_ok = age_valid(TABLE)
        a_ok &= counts[ANGLE] != NO_READING
        f_ok &= counts[FORCE] != NO_READING
        motor_m = np.where(m_ok, units.metres_from_drive_counts(counts[MOTOR]), np.nan)
        angle_rad = np.where(a_ok, units.radians_from_angle_counts(counts[ANGLE]), np.nan)
        force_n = np.where(f_ok, units.newtons_from_force_counts(counts[FORCE]), np.nan)
        table_m = units.metres_from_table_counts(float(counts[TABLE][0])) if t_ok[0] else math.nan
        return SensorFrame(
            time=now,
            joint_angles=angle_rad.reshape(6, 2), joint_angles_valid=a_ok.reshape(6, 2),
            joint_angles_age=a_age.reshape(6, 2),
            cable_forces=force_n, cable_forces_valid=f_ok, cable_forces_age=f_age,
            motor_positions=motor_m, motor_positions_valid=m_ok, motor_positions_age=m_age,
            table_position=table_m, table_position_valid=bool(t_ok[0]), table_position_age=float(t_age[0]))
