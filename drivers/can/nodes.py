"""The devices as the master knows them: :class:`RemoteDevice` (a node's canopen ``RemoteNode``,
its PDO layouts and what the receive callbacks last recorded of it), its configuration by SDO
at start-up and after a reboot (:func:`configure`), and the drives' CiA 402 walk to OPERATION
ENABLED by SDO (:func:`walk_to_operation_enabled`).

Configuration: check the identity against the EDS (0x1018:2 product code, 0x1000 device
type), the heartbeat 0x1017 and cycle period 0x1006, every PDO of the EDS (the configured ones
mapped and enabled, the others disabled), and for the drives cyclic synchronous position mode
0x6060 = 8, the interpolation period 0x60C2, software limits 0x607D (counts of the configured
travel) and the console-heartbeat consumer 0x1016.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import canopen
import numpy as np

from drivers.base import DriverError
from drivers.can.cia402 import (MODE_CYCLIC_SYNCHRONOUS_POSITION, OPERATION_ENABLED, TOWARDS_OPERATION_ENABLED,
                                interpolation_period, state_from_statusword)
from drivers.can.config import DRIVE_TYPES, CanConfig, NodeConfig
from drivers.can.pdo_layout import PdoLayout
from drivers.can.protocol import OD_CONTROLWORD, OD_TARGET_POSITION, RPDO1_BASE, TPDO1_BASE
from drivers.can.sdo import sdo_read, sdo_write, stall_tolerant_sdo
from drivers.can.units import Units
from model.params import N_CABLES

#: Steps of the longest 402 walk (from FAULT REACTION ACTIVE: 5) and a last look.
WALK_STEPS = 6


@dataclass
class Tpdo:
    """One TPDO the driver decodes: its layout and where each mapped value goes."""

    k: int                                   # index into the sensor image's per-TPDO arrays
    device: "RemoteDevice"
    layout: PdoLayout
    sinks: list[tuple[str, int]]             # (channel kind, channel index) per mapped value


@dataclass
class RemoteDevice:
    """One node on a channel. The fields after ``tpdos`` are what the receive callbacks recorded
    (under the driver's receive lock); times are the driver clock's (s)."""

    cfg: NodeConfig
    remote: canopen.RemoteNode
    product_code: int                        # expected, from the EDS
    device_type: int
    drive_index: int | None = None           # 0..17 cable drives, 18 the table drive
    rpdo_target: PdoLayout | None = None
    rpdo_control: PdoLayout | None = None
    tpdos: list[Tpdo] = field(default_factory=list)
    hb_time: float | None = None             # last heartbeat
    hb_state: int | None = None
    bootups: int = 0
    configured: bool = False
    expect_operational: bool = False
    started_at: float = -math.inf            # the NMT start
    emcy_active: tuple[int, int, bytes] | None = None
    emcy_time: float = 0.0
    malformed: str | None = None
    malformed_time: float = -math.inf

    @classmethod
    def from_config(cls, ncfg: NodeConfig, config: CanConfig) -> "RemoteDevice":
        """The node of ``ncfg`` with its EDS, its SDO client timed and retried as ``config.bus`` says."""
        remote = canopen.RemoteNode(ncfg.id, str(config.eds_path(ncfg.type)))
        od = remote.object_dictionary
        remote.sdo.RESPONSE_TIMEOUT = config.bus.sdo_timeout_s
        stall_tolerant_sdo(remote.sdo)
        remote.sdo.MAX_RETRIES = config.bus.sdo_retries + 1     # canopen counts the first try too
        drive_index = None
        if ncfg.type == "cable_drive":
            drive_index = ncfg.cable - 1
        elif ncfg.type == "table_drive":
            drive_index = N_CABLES
        return cls(ncfg, remote, int(od[0x1018][2].default), int(od[0x1000].default), drive_index)

    @property
    def channel(self) -> str:
        return self.cfg.channel

    @property
    def label(self) -> str:
        return f"node {self.cfg.id} ({self.cfg.label})"

    @property
    def is_drive(self) -> bool:
        return self.cfg.type in DRIVE_TYPES

    def sdo_read(self, index: int, sub: int = 0):
        return sdo_read(self.remote.sdo, self.label, index, sub)

    def sdo_write(self, index: int, sub: int, value) -> None:
        sdo_write(self.remote.sdo, self.label, index, sub, value)

    def _alone(self, layout: PdoLayout, entry: tuple[int, int], what: str) -> PdoLayout:
        """``layout``, which must map ``entry`` and nothing else."""
        if len(layout.entries) != 1:
            raise DriverError(f"{self.label}: the {what} RPDO must map 0x{entry[0]:04X} alone")
        return layout

    def tpdo_layouts(self, config: CanConfig) -> list[PdoLayout]:
        """The byte layouts of the node's TPDOs (config and EDS); sets its RPDO layouts too."""
        pdos = config.pdos_of(self.cfg)
        od = self.remote.object_dictionary
        for p in pdos.rpdo:
            layout = PdoLayout.from_od(od, p.parsed_entries, p.cob_id_for(self.cfg.id, False), p.trans_type)
            if OD_TARGET_POSITION in p.parsed_entries:
                self.rpdo_target = self._alone(layout, OD_TARGET_POSITION, "target")
            if OD_CONTROLWORD in p.parsed_entries:
                self.rpdo_control = self._alone(layout, OD_CONTROLWORD, "controlword")
        return [PdoLayout.from_od(od, p.parsed_entries, p.cob_id_for(self.cfg.id, True), p.trans_type)
                for p in pdos.tpdo]


def configure(device: RemoteDevice, config: CanConfig, units: Units, network: canopen.Network,
              on_tpdo: Callable[[Tpdo, bytes], None]) -> None:
    """Check the identity, then write the node's communication and device parameters (see the
    module docstring); its TPDOs go to ``on_tpdo``. Sets ``device.configured``."""
    bus, period = config.bus, config.bus.sync_period
    product = device.sdo_read(0x1018, 2)
    device_type = device.sdo_read(0x1000)
    if product != device.product_code or device_type != device.device_type:
        raise DriverError(f"{device.label}: the device reports product code 0x{product:08X} and device "
                          f"type 0x{device_type:08X}; its EDS ({device.cfg.type}) expects "
                          f"0x{device.product_code:08X} and 0x{device.device_type:08X}: wrong node id or wrong device")
    device.sdo_write(0x1017, 0, int(round(bus.heartbeat_period_s * 1000)))
    device.sdo_write(0x1006, 0, int(round(period * 1e6)))
    _configure_pdos(device, config, network, on_tpdo)
    if device.is_drive:
        device.sdo_write(0x6060, 0, MODE_CYCLIC_SYNCHRONOUS_POSITION)
        try:
            value, index = interpolation_period(period)
        except ValueError as exc:
            raise DriverError(str(exc)) from None
        device.sdo_write(0x60C2, 1, value)
        device.sdo_write(0x60C2, 2, index)
        ends = _travel_counts(device, config, units)
        device.sdo_write(0x607D, 1, int(ends.min()))
        device.sdo_write(0x607D, 2, int(ends.max()))
        consumer = bus.drive_heartbeat_consumer_s if bus.master_heartbeat_period_s > 0 else 0.0
        device.sdo_write(0x1016, 1, (bus.master_node_id << 16) | int(round(consumer * 1000)))
    device.configured = True


def _travel_counts(device: RemoteDevice, config: CanConfig, units: Units) -> np.ndarray:
    """Encoder counts of the two ends of the drive's configured travel."""
    if device.cfg.type == "cable_drive":
        j = device.drive_index
        return units.drive_counts_from_metres(np.array(config.limits.motor_travel_m), np.array([j, j]))
    return np.array([units.table_counts_from_metres(x) for x in config.limits.table_travel_m])


def _configure_pdos(device: RemoteDevice, config: CanConfig, network: canopen.Network,
                    on_tpdo: Callable[[Tpdo, bytes], None]) -> None:
    """Every PDO of the EDS: the configured ones mapped and enabled, the others disabled."""
    pdos = config.pdos_of(device.cfg)
    node_id = device.cfg.id
    for maps, configured, transmit in ((device.remote.rpdo, pdos.rpdo, False), (device.remote.tpdo, pdos.tpdo, True)):
        kind = "TPDO" if transmit else "RPDO"
        wanted = {p.number: p for p in configured}
        for number, pdo_map in maps.map.items():
            p = wanted.pop(number, None)
            pdo_map.clear()
            if p is None:
                pdo_map.cob_id = pdo_map.predefined_cob_id or (TPDO1_BASE if transmit else RPDO1_BASE) + node_id
                pdo_map.enabled = False
                pdo_map.trans_type = None
            else:
                for index, sub in p.parsed_entries:
                    if pdo_map.add_variable(index, sub) is None:
                        raise DriverError(f"{device.label}: cannot map 0x{index:04X}:{sub} (not in its EDS)")
                pdo_map.cob_id = p.cob_id_for(node_id, transmit)
                pdo_map.trans_type = p.trans_type
                pdo_map.enabled = True
            pdo_map.rtr_allowed = False
            try:
                pdo_map.save()
            except (canopen.SdoAbortedError, canopen.SdoCommunicationError) as exc:
                raise DriverError(f"{device.label}: configuring {kind}{number} failed: {exc}") from exc
            if pdo_map.enabled:
                network.unsubscribe(pdo_map.cob_id, pdo_map.on_message)    # we decode ourselves
        if wanted:
            raise DriverError(f"{device.label}: its EDS has no {kind} {sorted(wanted)}")
    for tp in device.tpdos:
        network.subscribe(tp.layout.cob_id, lambda cid, data, ts, t=tp: on_tpdo(t, data))


def walk_to_operation_enabled(drives: list[RemoteDevice], timeout: float,
                              running_time_since: Callable[[float], float]) -> list[tuple[RemoteDevice, str]]:
    """Walk every drive's 402 state machine to OPERATION ENABLED (the steps of
    :data:`~drivers.can.cia402.TOWARDS_OPERATION_ENABLED`), all drives a step at a time, the
    controlword written and the statusword read by SDO. A drive has ``timeout`` s per step,
    of the console's running time (``running_time_since(monotonic start)``). Returns the
    drives that did not get there, with the state each is stuck in."""
    pending = {d.cfg.id: d for d in drives}
    current = {i: state_from_statusword(d.sdo_read(0x6041)) for i, d in pending.items()}
    refused: list[tuple[RemoteDevice, str]] = []
    for _ in range(WALK_STEPS):
        steps: dict[int, str | None] = {}
        for i, d in list(pending.items()):
            if current[i] == OPERATION_ENABLED:
                del pending[i]
                continue
            nxt, controlwords = TOWARDS_OPERATION_ENABLED.get(current[i], (None, ()))
            for controlword in controlwords:
                d.sdo_write(0x6040, 0, controlword)
            steps[i] = nxt                      # an unknown state: nothing to write, it will not move
        if not pending:
            break
        t0 = time.monotonic()
        for i, d in list(pending.items()):
            while True:
                current[i] = state_from_statusword(d.sdo_read(0x6041))
                if current[i] == steps[i] or running_time_since(t0) > timeout:
                    break
                time.sleep(0.001)
            if current[i] != steps[i]:
                refused.append((d, current[i]))
                del pending[i]
    return refused + [(d, current[i]) for i, d in pending.items()]
