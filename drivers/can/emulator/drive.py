"""An emulated CiA 402 position drive: :class:`EmulatedDrive`, a cable drive or the table drive.

The device side of the 402 state machine (:data:`drivers.can.cia402.DEVICE_TRANSITIONS`),
the statusword from the state, cyclic synchronous position (0x6060 = 8) with the targets
clamped to the software limits 0x607D, and the consumer of the console's heartbeat 0x1016
(silent longer than its time: FAULT, EMCY 0x8130). The plant's power follows the drives (see
:meth:`drivers.can.emulator.robot.CanEmulator._update_power`).
"""

from __future__ import annotations

import math

from canopen.sdo import SdoAbortedError

from drivers.can.cia402 import DEVICE_TRANSITIONS, MODE_CYCLIC_SYNCHRONOUS_POSITION, STATE_BITS, \
    command_from_controlword
from drivers.can.emulator.node import EmulatedNode
from drivers.can.protocol import OD_CONTROLWORD, OD_POSITION_ACTUAL, OD_STATUSWORD, OD_TARGET_POSITION
from model.params import N_CABLES


class EmulatedDrive(EmulatedNode):
    """A CiA 402 position drive: a cable drive (``cable`` set) or the table drive."""

    def __init__(self, emu, cfg, node, channel):
        self.cable = cfg.cable - 1 if cfg.cable is not None else None
        self.reset_application()
        super().__init__(emu, cfg, node, channel)

    def reset_application(self) -> None:
        self.state = "SWITCH ON DISABLED"
        self.controlword = 0
        self.mode = 0
        self.target = None                 # counts, latched at SYNC
        self.pending = None                # counts, from the last RPDO
        self.limits = (-(2**31), 2**31 - 1)
        self.refuse = False
        self.error_code = 0
        self.consumer = (0, 0.0)           # (master node id, timeout s)

    # counts of the latest frame
    def actual(self, frame) -> int:
        if frame is self.emu._frame:
            return int(self.emu._counts[N_CABLES if self.cable is None else self.cable])
        u = self.emu.units
        if self.cable is None:
            x = frame.table_position
            return u.table_counts_from_metres(x) if math.isfinite(x) else 0
        x = frame.motor_positions[self.cable]
        return int(u.drive_counts_from_metres(x, self.cable)) if math.isfinite(x) else 0

    @property
    def statusword(self) -> int:
        sw = STATE_BITS[self.state] | 0x0200                          # bit 9: remote
        if self.state in ("SWITCHED ON", "OPERATION ENABLED", "QUICK STOP ACTIVE"):
            sw |= 0x0010                                              # bit 4: voltage enabled
        if self.state == "OPERATION ENABLED" and self.mode == MODE_CYCLIC_SYNCHRONOUS_POSITION:
            sw |= 0x1000                                              # bit 12: follows the command value
        return sw

    def source(self, entry):
        if entry == OD_STATUSWORD:
            return lambda frame: self.statusword
        if entry == OD_POSITION_ACTUAL:
            return self.actual
        if entry == (0x6061, 0):
            return lambda frame: self.mode
        if entry == (0x603F, 0):
            return lambda frame: self.error_code
        if entry in ((0x606C, 0), (0x6077, 0)):
            return lambda frame: 0
        return super().source(entry)

    def on_read(self, index, subindex, od):
        if index == 0x6041:
            return self.statusword
        if index == 0x6064:
            return self.actual(self.emu._frame)
        if index == 0x6061:
            return self.mode
        if index == 0x603F:
            return self.error_code
        if index == 0x607A:
            return self.target if self.target is not None else self.actual(self.emu._frame)
        return super().on_read(index, subindex, od)

    def on_write(self, index, subindex, od, data):
        value = od.decode_raw(data)
        if index == 0x6040:
            self.set_controlword(value)
        elif index == 0x6060:
            if value not in (0, 1, 8):
                raise SdoAbortedError(0x06090030)                     # value range exceeded
            self.mode = value
        elif index == 0x607A:
            self.target = self._clamp(value)
        elif index == 0x607D:
            lo, hi = self.limits
            self.limits = (value, hi) if subindex == 1 else (lo, value)
        elif index == 0x1016 and subindex == 1:
            self.consumer = ((value >> 16) & 0x7F, (value & 0xFFFF) / 1000.0)
        super().on_write(index, subindex, od, data)

    def _clamp(self, counts: int) -> int:
        lo, hi = self.limits
        return int(min(max(counts, lo), hi))

    def set_controlword(self, controlword: int) -> None:
        command = command_from_controlword(controlword, self.controlword)
        self.controlword = controlword
        if command is None:
            return
        nxt = DEVICE_TRANSITIONS.get((self.state, command))
        if nxt is None:
            return
        if nxt == "OPERATION ENABLED" and self.refuse:
            return                                                    # e.g. no power-stage voltage
        if nxt == "OPERATION ENABLED":
            self.target = self.actual(self.emu._frame)                # restart from where it is
            self.pending = None
        if command == "fault reset":
            self.error_code = 0
            self.clear_errors()
            self.emu._clear_plant_faults()
        self.state = nxt
        self.emu._update_power()

    def fault(self, code: int, register: int = 0x01) -> None:
        if self.state == "FAULT":
            return
        self.state = "FAULT"
        self.error_code = code
        self.emcy(code, register)
        self.emu._update_power()

    def on_sync(self) -> None:
        if self.pending is not None:
            self.target = self.pending
            self.pending = None

    def on_rpdo(self, layout, data) -> None:
        if len(data) != layout.size:
            super().on_rpdo(layout, data)
            return
        values = layout.unpack(data)
        for entry, value in zip(layout.entries, values):
            if entry == OD_TARGET_POSITION:
                if self.state == "OPERATION ENABLED" and self.mode == MODE_CYCLIC_SYNCHRONOUS_POSITION:
                    if 1 <= layout.trans_type <= 240:
                        self.pending = self._clamp(value)
                    else:
                        self.target = self._clamp(value)
            elif entry == OD_CONTROLWORD:
                self.set_controlword(value)

    def check_consumer(self, now: float) -> None:
        master, timeout = self.consumer
        last = self.emu._master_hb.get(self.channel)
        if timeout > 0 and last is not None and now - last > timeout and self.state != "FAULT":
            self.fault(0x8130, 0x11)                                  # heartbeat error: communication

