"""An emulated sensor board (force or angle): :class:`EmulatedBoard`. Channel k is ``0x6401:k``
(CiA 401 analogue input), the measured quantity in counts (:class:`drivers.can.units.Units`)
of the plant's latest sensor frame; a channel without a valid reading sends
:data:`~drivers.can.protocol.NO_READING`."""

from __future__ import annotations

import numpy as np

from drivers.can.emulator.node import EmulatedNode
from drivers.can.protocol import NO_READING, OD_ANALOGUE_INPUT
from model.params import ANGLE_NAMES


class EmulatedBoard(EmulatedNode):
    """A sensor board: channel k is 0x6401:k, counts of the measured quantity."""

    def __init__(self, emu, cfg, node, channel):
        super().__init__(emu, cfg, node, channel)
        u = emu.units
        if cfg.type == "force_board":
            idx = np.array([c - 1 for c in cfg.cables])
            self.counts = lambda frame: _with_no_reading(
                u.force_counts_from_newtons(np.nan_to_num(frame.cable_forces[idx]), idx), frame.cable_forces[idx])
        else:
            idx = np.array([ANGLE_NAMES.index(a) for a in cfg.angles])
            self.counts = lambda frame: _with_no_reading(
                u.angle_counts_from_radians(np.nan_to_num(frame.joint_angles.reshape(-1)[idx]), idx),
                frame.joint_angles.reshape(-1)[idx])
        self._cache = (None, None)

    def _counts(self, frame):
        if self._cache[0] is not frame:
            self._cache = (frame, self.counts(frame))
        return self._cache[1]

    def source(self, entry):
        index, sub = entry
        if index == OD_ANALOGUE_INPUT and 1 <= sub <= self.cfg.channel_count:
            return lambda frame, k=sub - 1: int(self._counts(frame)[k])
        return super().source(entry)

    def on_read(self, index, subindex, od):
        if index == OD_ANALOGUE_INPUT and 1 <= subindex <= self.cfg.channel_count:
            return int(self._counts(self.emu._frame)[subindex - 1])
        return super().on_read(index, subindex, od)


def _with_no_reading(counts: np.ndarray, values: np.ndarray) -> np.ndarray:
    return np.where(np.isfinite(values), counts, NO_READING)

