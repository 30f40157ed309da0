"""One emulated CANopen node: :class:`EmulatedNode`, a canopen ``LocalNode`` (its object
dictionary from the device type's EDS, canopen's SDO server and EMCY producer) with what a
``LocalNode`` leaves to the application done here:

- NMT: reset node / reset communication (boot-up message, back to PRE-OPERATIONAL, the
  communication objects back to their EDS values), start, stop, pre-operational. Entering
  OPERATIONAL reads the PDO mapping the master wrote by SDO.
- heartbeats every 0x1017 ms of *simulated* time;
- PDOs: the RPDOs the master sends, the TPDOs sampled from the plant's latest sensor frame;
- the error register 0x1001, the error history 0x1003 and EMCYs.

The drives and the sensor boards (:mod:`.drive`, :mod:`.board`) say what their objects mean.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import canopen

from drivers.can.config import NodeConfig
from drivers.can.pdo_layout import PdoLayout
from drivers.can.protocol import (HEARTBEAT_BASE, NMT_OPERATIONAL, NMT_PRE_OP, NMT_PRE_OPERATIONAL,
                                  NMT_RESET_COMM, NMT_RESET_NODE, NMT_START, NMT_STOP, NMT_STOPPED,
                                  OD_ERROR_REGISTER)

if TYPE_CHECKING:
    from drivers.can.emulator.robot import CanEmulator


class EmulatedNode:
    """One emulated node on ``channel``: its LocalNode, NMT state, heartbeat and PDOs (see the module docstring)."""

    def __init__(self, emu: "CanEmulator", cfg: NodeConfig, node: canopen.LocalNode, channel: str):
        self.emu = emu
        self.cfg = cfg
        self.node = node
        self.channel = channel
        self.network: canopen.Network = emu._networks[channel]
        self.alive = True
        self.nmt = NMT_PRE_OPERATIONAL
        self.hb_period = 0.0
        self.next_hb = math.inf
        self.tpdos: list[tuple[PdoLayout, list]] = []
        self.rpdos: list[tuple[PdoLayout, object]] = []
        self._subscribed: list[tuple[int, object]] = []
        self.error_register = 0
        self.errors: list[int] = []
        self.sdo_losses = 0                    # SDO requests still to be lost on the bus
        od = node.object_dictionary
        self._hb_default = int(od[0x1017].default or 0) / 1000.0
        node.nmt.start_heartbeat = lambda ms: self.set_heartbeat(ms / 1000.0)   # simulated time, not a thread
        node.nmt.stop_heartbeat = lambda: self.set_heartbeat(0.0)
        node.add_read_callback(self.on_read)
        node.add_write_callback(self.on_write)
        self.set_heartbeat(self._hb_default)

    @property
    def silent(self) -> bool:
        return not self.alive or self.channel in self.emu._silent

    @property
    def label(self) -> str:
        return f"node {self.cfg.id} ({self.cfg.label})"

    # -- heartbeat
    def set_heartbeat(self, period: float) -> None:
        self.hb_period = float(period)
        self.next_hb = self.emu.time + self.hb_period if period > 0 else math.inf

    def heartbeat_due(self, now: float) -> None:
        if self.silent or self.hb_period <= 0 or now + 1e-9 < self.next_hb:
            return
        self.emu._send(self.channel, HEARTBEAT_BASE + self.cfg.id, bytes([self.nmt]))
        self.next_hb = max(self.next_hb + self.hb_period, now + 0.5 * self.hb_period)

    # -- NMT
    def nmt_command(self, command: int) -> None:
        if command == NMT_START:
            self.enter(NMT_OPERATIONAL)
        elif command == NMT_STOP:
            self.enter(NMT_STOPPED)
        elif command == NMT_PRE_OP:
            self.enter(NMT_PRE_OPERATIONAL)
        elif command == NMT_RESET_NODE:
            self.reset_node()
        elif command == NMT_RESET_COMM:
            self.reset_communication()

    def enter(self, state: int) -> None:
        if state == NMT_OPERATIONAL and self.nmt != NMT_OPERATIONAL:
            self._read_pdo_mapping()
        elif state != NMT_OPERATIONAL:
            self._drop_pdos()
        self.nmt = state
        self.node.nmt._state = state

    def reset_communication(self) -> None:
        """Communication objects back to the EDS values, boot-up message, PRE-OPERATIONAL."""
        self._drop_pdos()
        for index in [i for i in self.node.data_store if 0x1000 <= i < 0x2000]:
            del self.node.data_store[index]
        self.set_heartbeat(self._hb_default)
        self.nmt = NMT_PRE_OPERATIONAL
        self.node.nmt._state = NMT_PRE_OPERATIONAL
        if not self.silent:
            self.emu._send(self.channel, HEARTBEAT_BASE + self.cfg.id, b"\x00")

    def reset_node(self) -> None:
        self.node.data_store.clear()
        self.error_register = 0
        self.errors.clear()
        self.reset_application()
        self.reset_communication()

    def reset_application(self) -> None:
        """Device-specific power-on state."""

    # -- PDOs
    def _read_pdo_mapping(self) -> None:
        self._drop_pdos()
        node = self.node
        node.tpdo.read()
        node.rpdo.read()
        for pdo_map in list(node.tpdo.map.values()) + list(node.rpdo.map.values()):
            if pdo_map.enabled:
                self.network.unsubscribe(pdo_map.cob_id, pdo_map.on_message)   # canopen's buffer: not used
        for pdo_map in node.tpdo.map.values():
            if pdo_map.enabled and pdo_map.map:
                layout = PdoLayout.from_pdo_map(pdo_map)
                self.tpdos.append((layout, [self.source(e) for e in layout.entries]))
        for pdo_map in node.rpdo.map.values():
            if pdo_map.enabled and pdo_map.map:
                layout = PdoLayout.from_pdo_map(pdo_map)
                handler = (lambda cid, data, ts, lay=layout: self.emu._guard(self, self.on_rpdo, lay, data))
                self.network.subscribe(layout.cob_id, handler)
                self._subscribed.append((layout.cob_id, handler))
                self.rpdos.append((layout, handler))

    def _drop_pdos(self) -> None:
        for cob_id, handler in self._subscribed:
            try:
                self.network.unsubscribe(cob_id, handler)
            except (KeyError, ValueError):
                pass
        self._subscribed.clear()
        self.tpdos.clear()
        self.rpdos.clear()

    def source(self, entry: tuple[int, int]):
        """What fills a TPDO entry: a callable of the latest sensor frame, returning counts."""
        if entry == OD_ERROR_REGISTER:
            return lambda frame: self.error_register
        raise ValueError(f"{self.label}: cannot send 0x{entry[0]:04X}:{entry[1]} in a TPDO")

    def on_sync(self) -> None:
        """Latch what the RPDOs brought (synchronous RPDOs take effect at the SYNC)."""

    def on_rpdo(self, layout: PdoLayout, data) -> None:
        if len(data) != layout.size:
            self.emcy(0x8210, 0x10)                          # PDO not processed: length error
            return

    def publish(self, frame) -> None:
        if self.silent or self.nmt != NMT_OPERATIONAL:
            return
        for layout, sources in self.tpdos:
            values = [src(frame) for src in sources]
            self.emu._send(self.channel, layout.cob_id, layout.pack(values))

    # -- SDO hooks
    def on_read(self, index, subindex, od):
        if index == 0x1001:
            return self.error_register
        if index == 0x1003:
            return len(self.errors) if subindex == 0 else (self.errors[-subindex] if subindex <= len(self.errors)
                                                           else 0)
        return None

    def on_write(self, index, subindex, od, data):
        if index == 0x1003 and subindex == 0:
            self.errors.clear()

    # -- errors
    def emcy(self, code: int, register: int = 0x01, data: bytes = b"") -> None:
        self.error_register |= register
        self.errors.append(code)
        del self.errors[:-4]
        if not self.silent:
            self.node.emcy.send(code, self.error_register, data)

    def clear_errors(self) -> None:
        had = self.error_register != 0
        self.error_register = 0
        if had and not self.silent:
            self.node.emcy.reset()

