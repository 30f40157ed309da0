"""Settings of the CAN hardware: channels, nodes, PDO mappings and unit conversions, from TOML.

One :class:`CanConfig` describes the robot's CAN side (``drivers/can/robot.toml`` is the
default; ``load_config(path)`` reads another):

- ``[bus]``: SYNC rate, heartbeat period and timeouts, the master's heartbeat, time-outs of
  the boot and the 402 state machine (:class:`BusConfig`);
- ``[[channels]]``: one entry per CAN channel (python-can ``interface``, ``channel``, bitrate,
  CAN FD and its data bitrate, extra ``can.Bus`` options) (:class:`ChannelConfig`);
- ``nodes``: one entry per device: node id, type (``cable_drive``, ``table_drive``,
  ``force_board``, ``angle_board``), the channel it is on, and what it measures or drives
  (:class:`NodeConfig`);
- ``[pdo.<type>]``: the PDO mapping of each device type, entries as ``"0xINDEX:SUB"``
  (:class:`DevicePdos`); a node may override its type's mapping;
- ``[units]``: counts per metre of cable of each drive, counts per rad of each angle sensor,
  N per count of each force channel, and the zero offsets in counts (:class:`UnitsConfig`);
- ``[limits]``: travel and plausibility limits in SI units (:class:`LimitsConfig`).

What the configuration describes is used elsewhere: the counts <-> SI conversions of the
``[units]`` section are :class:`drivers.can.units.Units` (``CanConfig.units_table``), the bytes
of a PDO :class:`drivers.can.pdo_layout.PdoLayout`, the CANopen objects named here
:mod:`drivers.can.protocol`.
"""

from __future__ import annotations

import math
import re
import tomllib
from functools import cached_property
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field, field_validator, model_validator

from drivers.can.protocol import (OD_ANALOGUE_INPUT, OD_CONTROLWORD, OD_POSITION_ACTUAL, OD_STATUSWORD,
                                  OD_TARGET_POSITION)
from drivers.can.units import Units
from model.fields import Finite, FrozenSection, NonNegative, Positive
from model.params import ANGLE_NAMES, N_ANGLES, N_CABLES

NodeType = Literal["cable_drive", "table_drive", "force_board", "angle_board"]
NODE_TYPES: tuple[str, ...] = ("cable_drive", "table_drive", "force_board", "angle_board")
DRIVE_TYPES = ("cable_drive", "table_drive")

DEFAULT_CONFIG = "robot.toml"


# ---------------------------------------------------------------------------------- entries
_ENTRY = re.compile(r"^\s*(0x[0-9a-fA-F]{1,4}|\d+)\s*(?::\s*(0x[0-9a-fA-F]{1,2}|\d+))?\s*$")


def parse_entry(text: str) -> tuple[int, int]:
    """``"0x6064"`` or ``"0x6401:3"`` -> (index, subindex). The index is hexadecimal with ``0x`` (or
    decimal), the subindex decimal unless written ``0x..``."""
    m = _ENTRY.match(str(text))
    if m is None:
        raise ValueError(f"PDO entry {text!r}: write it as '0xINDEX' or '0xINDEX:SUB' (e.g. '0x6401:3')")
    index = int(m.group(1), 0)
    sub = int(m.group(2), 0 if m.group(2).lower().startswith("0x") else 10) if m.group(2) else 0
    if not 0 < index <= 0xFFFF or not 0 <= sub <= 0xFF:
        raise ValueError(f"PDO entry {text!r}: index must be 0x0001..0xFFFF and subindex 0..255")
    return index, sub


def format_entry(entry: tuple[int, int]) -> str:
    return f"0x{entry[0]:04X}:{entry[1]}"


class PdoConfig(FrozenSection):
    """One PDO: its number (1 = RPDO1/TPDO1...), COB-ID (None: the predefined connection set),
    transmission type (1..240: every n-th SYNC; 254/255: event-driven) and mapped entries."""

    number: int = Field(ge=1, le=512)
    cob_id: int | None = Field(None, ge=0x001, le=0x7FF, description="11-bit COB-ID; None: predefined")
    trans_type: int = Field(1, ge=0, le=255)
    entries: tuple[str, ...] = Field(min_length=1, max_length=8)

    @field_validator("entries")
    @classmethod
    def _entries(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        parsed = [parse_entry(e) for e in value]
        if len(set(parsed)) != len(parsed):
            raise ValueError(f"an entry is mapped twice in {list(value)}")
        return tuple(format_entry(p) for p in parsed)

    @property
    def parsed_entries(self) -> tuple[tuple[int, int], ...]:
        return tuple(parse_entry(e) for e in self.entries)

    @property
    def synchronous(self) -> bool:
        return 1 <= self.trans_type <= 240

    def cob_id_for(self, node_id: int, transmit: bool) -> int:
        """COB-ID on the bus: the configured one or the CiA 301 predefined connection set."""
        if self.cob_id is not None:
            return self.cob_id
        if self.number > 4:
            raise ValueError(f"{'TPDO' if transmit else 'RPDO'}{self.number} needs an explicit cob_id "
                             f"(the predefined connection set covers PDOs 1-4)")
        base = 0x180 if transmit else 0x200
        return base + 0x100 * (self.number - 1) + node_id


class DevicePdos(FrozenSection):
    """The PDO mapping of a device type: RPDOs (master -> device) and TPDOs (device -> master)."""

    rpdo: tuple[PdoConfig, ...] = ()
    tpdo: tuple[PdoConfig, ...] = ()

    @model_validator(mode="after")
    def _numbers(self) -> "DevicePdos":
        for name, pdos in (("rpdo", self.rpdo), ("tpdo", self.tpdo)):
            numbers = [p.number for p in pdos]
            if len(set(numbers)) != len(numbers):
                raise ValueError(f"{name}: PDO numbers {numbers} repeat")
        return self

    def rpdo_with(self, entry: tuple[int, int]) -> PdoConfig | None:
        return next((p for p in self.rpdo if entry in p.parsed_entries), None)

    def tpdo_with(self, entry: tuple[int, int]) -> PdoConfig | None:
        return next((p for p in self.tpdo if entry in p.parsed_entries), None)


def _drive_pdos() -> DevicePdos:
    return DevicePdos(
        rpdo=(PdoConfig(number=1, trans_type=1, entries=("0x607A",)),       # target: at the next SYNC
              PdoConfig(number=2, trans_type=255, entries=("0x6040",))),    # controlword: at once
        tpdo=(PdoConfig(number=1, trans_type=1, entries=("0x6041", "0x6064")),))


def _default_pdos() -> dict[str, DevicePdos]:
    return {
        "cable_drive": _drive_pdos(),
        "table_drive": _drive_pdos(),
        "force_board": DevicePdos(tpdo=(
            PdoConfig(number=1, trans_type=1, entries=("0x6401:1", "0x6401:2", "0x6401:3", "0x6401:4")),
            PdoConfig(number=2, trans_type=1, entries=("0x6401:5", "0x6401:6")))),
        "angle_board": DevicePdos(tpdo=(
            PdoConfig(number=1, trans_type=1, entries=("0x6401:1", "0x6401:2", "0x6401:3", "0x6401:4")),)),
    }


# ---------------------------------------------------------------------------------- sections
class BusConfig(FrozenSection):
    """Timing of the CANopen services (s, Hz)."""

    sync_rate_hz: Positive = Field(500.0, description="SYNC rate = control rate, Hz")
    sync_producer: Literal["thread", "periodic"] = Field(
        "thread", description="real time: 'thread' (one console thread sends every channel's targets, then "
        "its SYNC, each period) or 'periodic' (python-can periodic tasks; SocketCAN runs them in the kernel, "
        "but targets are then sent when written, not just before the SYNC)")
    heartbeat_period_s: Positive = Field(0.010, description="producer heartbeat of every node (0x1017)")
    heartbeat_timeout_s: Positive = Field(0.030, description="a node silent this long is lost")
    master_node_id: int = Field(127, ge=1, le=127, description="node id of the console's own heartbeat")
    master_heartbeat_period_s: NonNegative = Field(0.020, description="console heartbeat; 0: none")
    drive_heartbeat_consumer_s: NonNegative = Field(0.100, description="drives fault if the console's "
                                                    "heartbeat stops this long (0x1016); 0: not monitored")
    pdo_timeout_s: Positive | None = Field(None, description="a cyclic TPDO older than this is stale; "
                                           "None: 3 SYNC periods, at least 15 ms")
    boot_timeout_s: Positive = Field(1.0, description="wait for every boot-up message, s (wall clock)")
    sdo_timeout_s: Positive = Field(0.3, description="one SDO request, s")
    sdo_retries: int = Field(3, ge=0, le=10, description="retransmissions of an SDO request that timed out "
                                                        "(configuration only: the cyclic exchange is PDOs)")
    enable_timeout_s: Positive = Field(0.5, description="one 402 state transition of a drive, s")
    recover_timeout_s: Positive = Field(0.3, description="wait for a lost node's boot-up at reset(), s")

    @property
    def sync_period(self) -> float:
        return 1.0 / self.sync_rate_hz

    @property
    def pdo_timeout(self) -> float:
        return self.pdo_timeout_s if self.pdo_timeout_s is not None else max(3.0 * self.sync_period, 0.015)

    @model_validator(mode="after")
    def _timeouts(self) -> "BusConfig":
        if self.heartbeat_timeout_s <= self.heartbeat_period_s:
            raise ValueError(f"bus.heartbeat_timeout_s ({self.heartbeat_timeout_s}) must exceed "
                             f"bus.heartbeat_period_s ({self.heartbeat_period_s})")
        if not 0.001 <= self.heartbeat_period_s <= 65.535:
            raise ValueError("bus.heartbeat_period_s must be 1 ms .. 65.535 s (0x1017 holds ms)")
        if self.pdo_timeout <= self.sync_period:
            raise ValueError(f"bus.pdo_timeout_s ({self.pdo_timeout}) must exceed one SYNC period "
                             f"({self.sync_period})")
        return self


class ChannelConfig(FrozenSection):
    """One CAN channel (python-can): ``interface`` socketcan, pcan, kvaser, vector, virtual, ..."""

    name: str = Field(min_length=1, description="name the nodes refer to")
    interface: str = "socketcan"
    channel: str | int = "can0"
    bitrate: int = Field(1_000_000, gt=0, description="nominal (arbitration) bitrate, bit/s")
    fd: bool = Field(False, description="CAN FD")
    data_bitrate: int | None = Field(None, gt=0, description="CAN FD data-phase bitrate, bit/s")
    options: dict[str, Any] = Field(default_factory=dict, description="extra keyword arguments of can.Bus")

    @model_validator(mode="after")
    def _fd(self) -> "ChannelConfig":
        if self.data_bitrate is not None and not self.fd:
            raise ValueError(f"channel {self.name}: data_bitrate needs fd = true")
        return self

    def bus_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of ``can.Bus`` for this channel."""
        kw: dict[str, Any] = {"interface": self.interface, "channel": self.channel, "bitrate": self.bitrate}
        if self.fd:
            kw["fd"] = True
            if self.data_bitrate is not None:
                kw["data_bitrate"] = self.data_bitrate
        kw.update(self.options)
        return kw


class NodeConfig(FrozenSection):
    """One device on a channel. ``cable`` (1..18) for a cable drive; ``cables`` (1..18, in channel
    order) for a force board; ``angles`` (``alpha_1`` .. ``beta_6``, in channel order) for an
    angle board. ``pdo`` overrides the type's mapping."""

    id: int = Field(ge=1, le=127)
    type: NodeType
    channel: str
    name: str | None = None
    cable: int | None = Field(None, ge=1, le=N_CABLES)
    cables: tuple[int, ...] = ()
    angles: tuple[str, ...] = ()
    pdo: DevicePdos | None = None

    @model_validator(mode="after")
    def _what(self) -> "NodeConfig":
        t = self.type
        if (t == "cable_drive") != (self.cable is not None):
            raise ValueError(f"node {self.id}: 'cable' is for cable drives (and they need one)")
        if (t == "force_board") != bool(self.cables):
            raise ValueError(f"node {self.id}: 'cables' is for force boards (and they need it)")
        if (t == "angle_board") != bool(self.angles):
            raise ValueError(f"node {self.id}: 'angles' is for angle boards (and they need it)")
        if any(not 1 <= c <= N_CABLES for c in self.cables):
            raise ValueError(f"node {self.id}: cables must be 1..{N_CABLES}; got {list(self.cables)}")
        bad = [a for a in self.angles if a not in ANGLE_NAMES]
        if bad:
            raise ValueError(f"node {self.id}: unknown angle(s) {bad}; use {ANGLE_NAMES[0]} .. {ANGLE_NAMES[-1]}")
        return self

    @property
    def label(self) -> str:
        if self.name:
            return self.name
        if self.type == "cable_drive":
            return f"drive C{self.cable}"
        if self.type == "table_drive":
            return "table drive"
        if self.type == "force_board":
            return f"force board C{self.cables[0]}-C{self.cables[-1]}" if len(self.cables) > 1 else \
                f"force board C{self.cables[0]}"
        return f"angle board {self.angles[0]}-{self.angles[-1]}"

    @property
    def channel_count(self) -> int:
        return len(self.cables) if self.type == "force_board" else len(self.angles)


Scalar_or_list = float | tuple[float, ...]
Int_or_list = int | tuple[int, ...]


class UnitsConfig(FrozenSection):
    """Counts <-> SI. A scalar applies to every channel of its kind; a list gives one per channel
    (18 drives in cable order, 12 angles in the order alpha_1, beta_1, ..., 18 forces).
    A negative scale flips the direction."""

    drive_counts_per_m: Scalar_or_list = Field(2.0e6, description="encoder counts per m of cable (L_s)")
    drive_zero_counts: Int_or_list = Field(0, description="encoder count at L_s = 0")
    table_counts_per_m: float = Field(1.0e6, description="table encoder counts per m")
    table_zero_counts: int = Field(0, description="table encoder count at position 0")
    angle_counts_per_rad: Scalar_or_list = Field(2**15 / (2 * math.pi), description="angle sensor counts per rad")
    angle_zero_counts: Int_or_list = Field(0, description="angle sensor count at angle 0")
    force_n_per_count: Scalar_or_list = Field(0.01, description="N per ADC count")
    force_zero_counts: Int_or_list = Field(0, description="ADC count at 0 N")
    force_tare_at_start: bool = Field(False, description="at connect, re-zero every force channel so that "
                                      "it reads force_tare_reference_n (cables in a known state)")
    force_tare_reference_n: NonNegative = Field(0.0, description="N each cable carries during the tare")
    force_tare_samples: int = Field(20, ge=1, le=10_000, description="SYNC cycles averaged by the tare")

    @model_validator(mode="after")
    def _lengths(self) -> "UnitsConfig":
        for name, n in (("drive_counts_per_m", N_CABLES), ("drive_zero_counts", N_CABLES),
                        ("angle_counts_per_rad", N_ANGLES), ("angle_zero_counts", N_ANGLES),
                        ("force_n_per_count", N_CABLES), ("force_zero_counts", N_CABLES)):
            value = getattr(self, name)
            if isinstance(value, tuple) and len(value) != n:
                raise ValueError(f"units.{name}: expected one value or {n}; got {len(value)}")
            arr = np.atleast_1d(np.asarray(value, dtype=float))
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"units.{name}: every value must be finite")
            if "per" in name and np.any(arr == 0.0):
                raise ValueError(f"units.{name}: a scale of zero cannot be inverted")
        if self.table_counts_per_m == 0.0 or not math.isfinite(self.table_counts_per_m):
            raise ValueError("units.table_counts_per_m must be finite and non-zero")
        return self


class LimitsConfig(FrozenSection):
    """Travel and plausibility limits (SI). A reading outside them counts as a malformed PDO."""

    motor_travel_m: tuple[Finite, Finite] = (-0.08, 0.08)
    table_travel_m: tuple[Finite, Finite] = (0.0, 0.60)
    motor_speed_max: Positive = Field(0.5, description="m/s; a faster encoder jump is implausible")
    table_speed_max: Positive = Field(1.0, description="m/s")
    joint_rate_max: Positive = Field(20.0, description="rad/s; a faster angle jump is implausible")
    angle_range_rad: Positive = Field(math.pi / 2, description="|angle| readings beyond are implausible")
    force_range_n: tuple[Finite, Finite] = (-50.0, 400.0)

    @model_validator(mode="after")
    def _ranges(self) -> "LimitsConfig":
        for name in ("motor_travel_m", "table_travel_m", "force_range_n"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                raise ValueError(f"limits.{name}: lower {lo} must be below upper {hi}")
        lo, hi = self.motor_travel_m
        if not lo < 0.0 < hi:
            raise ValueError(f"limits.motor_travel_m = {self.motor_travel_m}: need lower < 0 < upper (m)")
        return self


class CanConfig(FrozenSection):
    """Everything the CAN driver and the emulator need; see the module docstring."""

    name: str = "custom"
    description: str = ""
    bus: BusConfig = Field(default_factory=BusConfig)
    channels: tuple[ChannelConfig, ...] = Field(min_length=1)
    nodes: tuple[NodeConfig, ...] = Field(min_length=1)
    pdo: dict[NodeType, DevicePdos] = Field(default_factory=_default_pdos)
    eds: dict[NodeType, str] = Field(default_factory=lambda: {t: f"eds/{t}.eds" for t in NODE_TYPES},
                                     description="EDS file per device type, relative to drivers/can/")
    units: UnitsConfig = Field(default_factory=UnitsConfig)
    limits: LimitsConfig = Field(default_factory=LimitsConfig)
    bus_log: str | None = Field(None, description="raw bus log file (.blf, .asc, .log, .csv ...); one per "
                                "channel, the channel name inserted before the suffix")

    @field_validator("pdo", mode="before")
    @classmethod
    def _merge_pdo(cls, value):
        merged: dict[str, Any] = dict(_default_pdos())
        for key, item in (value or {}).items():
            merged[key] = item
        return merged

    @field_validator("eds", mode="before")
    @classmethod
    def _merge_eds(cls, value):
        merged = {t: f"eds/{t}.eds" for t in NODE_TYPES}
        merged.update(value or {})
        return merged

    @model_validator(mode="after")
    def _consistent(self) -> "CanConfig":
        names = [c.name for c in self.channels]
        if len(set(names)) != len(names):
            raise ValueError(f"channel names repeat: {names}")
        ids = [n.id for n in self.nodes]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ValueError(f"node id(s) {dup} used twice (ids are unique across all channels)")
        if self.bus.master_node_id in ids:
            raise ValueError(f"bus.master_node_id {self.bus.master_node_id} is also a device's node id")
        for n in self.nodes:
            if n.channel not in names:
                raise ValueError(f"node {n.id} is on channel {n.channel!r}, which is not in channels {names}")
        by_type = {t: [n for n in self.nodes if n.type == t] for t in NODE_TYPES}
        cables = sorted(n.cable for n in by_type["cable_drive"])
        if cables != list(range(1, N_CABLES + 1)):
            raise ValueError(f"cable drives must drive C1..C{N_CABLES} once each; got cables {cables}")
        if len(by_type["table_drive"]) != 1:
            raise ValueError(f"need exactly one table_drive; got {len(by_type['table_drive'])}")
        forces = sorted(c for n in by_type["force_board"] for c in n.cables)
        if forces != list(range(1, N_CABLES + 1)):
            raise ValueError(f"force boards must measure C1..C{N_CABLES} once each; got {forces}")
        angles = sorted(ANGLE_NAMES.index(a) for n in by_type["angle_board"] for a in n.angles)
        if angles != list(range(N_ANGLES)):
            missing = [ANGLE_NAMES[k] for k in range(N_ANGLES) if k not in angles]
            raise ValueError(f"angle boards must measure the {N_ANGLES} angles once each; missing or "
                             f"repeated: {missing or 'a repeat'}")
        for n in self.nodes:
            self._check_mapping(n)
        return self

    def _check_mapping(self, node: NodeConfig) -> None:
        pdos = self.pdos_of(node)
        where = f"node {node.id} ({node.label})"
        for p in pdos.rpdo + pdos.tpdo:
            p.cob_id_for(node.id, transmit=p in pdos.tpdo)
        if node.type in DRIVE_TYPES:
            target = pdos.rpdo_with(OD_TARGET_POSITION)
            if target is None or not target.synchronous:
                raise ValueError(f"{where}: the target position 0x607A must be in a synchronous RPDO "
                                 f"(trans_type 1..240)")
            cw = pdos.rpdo_with(OD_CONTROLWORD)
            if cw is None or cw.synchronous:
                raise ValueError(f"{where}: the controlword 0x6040 must be in an event-driven RPDO "
                                 f"(trans_type 254 or 255), so that a disable acts at once")
            for entry, what in ((OD_STATUSWORD, "statusword 0x6041"), (OD_POSITION_ACTUAL, "position 0x6064")):
                p = pdos.tpdo_with(entry)
                if p is None or not p.synchronous:
                    raise ValueError(f"{where}: the {what} must be in a synchronous TPDO")
        else:
            for k in range(1, node.channel_count + 1):
                p = pdos.tpdo_with((OD_ANALOGUE_INPUT, k))
                if p is None or not p.synchronous:
                    raise ValueError(f"{where}: channel {k} (0x6401:{k}) must be in a synchronous TPDO")
        for p in pdos.tpdo:
            if not p.synchronous:
                raise ValueError(f"{where}: TPDO{p.number} must be synchronous (the cycle runs on SYNC)")

    # ------------------------------------------------------------------ lookups
    def pdos_of(self, node: NodeConfig) -> DevicePdos:
        return node.pdo if node.pdo is not None else self.pdo[node.type]

    def channel(self, name: str) -> ChannelConfig:
        return next(c for c in self.channels if c.name == name)

    def nodes_on(self, channel: str) -> list[NodeConfig]:
        return [n for n in self.nodes if n.channel == channel]

    def nodes_of(self, node_type: str) -> list[NodeConfig]:
        return [n for n in self.nodes if n.type == node_type]

    def node(self, node_id: int) -> NodeConfig:
        for n in self.nodes:
            if n.id == node_id:
                return n
        raise KeyError(f"no node {node_id} in the CAN config")

    def eds_path(self, node_type: str) -> Path:
        path = Path(self.eds[node_type])
        if path.is_absolute():
            return path
        return Path(str(resources.files("drivers.can"))) / path

    @cached_property
    def units_table(self) -> Units:
        return Units.from_config(self.units)

    def with_updates(self, **sections: Any) -> "CanConfig":
        """A validated copy with sections replaced or merged: ``cfg.with_updates(bus={"sync_rate_hz": 200})``."""
        data = self.model_dump()
        for key, value in sections.items():
            if isinstance(value, dict) and isinstance(data.get(key), dict) and key != "pdo":
                data[key] = {**data[key], **value}
            else:
                data[key] = value
        return CanConfig.model_validate(data)


def default_config_path() -> Path:
    return Path(str(resources.files("drivers.can") / DEFAULT_CONFIG))


def load_config(source: str | Path | None = None, **sections: Any) -> CanConfig:
    """A :class:`CanConfig` from a TOML file (None: the default ``drivers/can/robot.toml``);
    ``sections`` update it (e.g. ``bus={"sync_rate_hz": 200.0}``)."""
    path = default_config_path() if source is None else Path(source)
    if not path.is_file():
        raise FileNotFoundError(f"CAN config {str(path)!r}: no such file")
    with open(path, "rb") as f:
        data = tomllib.load(f)
    config = CanConfig.model_validate(data)
    return config.with_updates(**sections) if sections else config
