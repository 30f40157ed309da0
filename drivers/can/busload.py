"""Bus load of the robot's CAN traffic, from the frame layout: which control rates fit one bus,
and how many buses the real robot needs.

Frame lengths (11-bit identifiers, worst-case bit stuffing, 3-bit interframe space included):

- classic CAN, ``n`` data bytes: ``47 + 8 n`` bits, plus at most one stuff bit per 4 bits of
  the ``34 + 8 n`` stuffed bits (SOF to CRC): ``floor((34 + 8 n - 1) / 4)``. 8 bytes: 135
  bits, 0 bytes (SYNC): 55 bits, 1 byte (heartbeat): 65 bits.
- CAN FD with bitrate switching: the arbitration part (SOF, ID, RRS, IDE, FDF, res, BRS: 17
  bits + 4 stuff bits) and the end (ACK, ACK delimiter, EOF, IFS: 12 bits) at the nominal
  rate; ESI, DLC, the data (padded to a valid FD length) with worst-case stuffing, the stuff
  count (4), the CRC (17 bits up to 16 bytes, else 21) with its fixed stuff bits and the CRC
  delimiter at the data rate.

The traffic of one SYNC cycle comes from a :class:`~drivers.can.config.CanConfig`: per
channel one SYNC, every drive's synchronous target RPDO, every device's TPDOs, and the
heartbeats (every node's at ``heartbeat_period_s``, the console's at
``master_heartbeat_period_s``) as a fraction per cycle. Event-driven traffic (controlword
RPDOs, EMCY, SDO) is not cyclic and is what the headroom is for: a bus "fits" at
``UTILISATION_LIMIT`` (80 %) or less.

``python -m drivers.can.busload [config.toml]`` prints the table.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from functools import lru_cache

from drivers.can.config import DRIVE_TYPES, CanConfig, NodeConfig, load_config
from drivers.can.protocol import OD_TARGET_POSITION

UTILISATION_LIMIT = 0.80
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
RATES_HZ = (100.0, 200.0, 500.0, 1000.0)


@dataclass(frozen=True)
class BusKind:
    """A bus: nominal (arbitration) bitrate and, for CAN FD, the data-phase bitrate (bit/s)."""

    name: str
    nominal: float = 1e6
    data: float | None = None           # None: classic CAN

    @property
    def fd(self) -> bool:
        return self.data is not None


BUSES = (BusKind("classic CAN 1 Mbit/s"), BusKind("CAN FD 1/2 Mbit/s", 1e6, 2e6),
         BusKind("CAN FD 1/5 Mbit/s", 1e6, 5e6), BusKind("CAN FD 1/8 Mbit/s", 1e6, 8e6))


# ---------------------------------------------------------------------------------- frames
def classic_frame_bits(n_bytes: int, stuffing: bool = True) -> int:
    """Bits on the wire of a classic CAN frame with ``n_bytes`` (0..8) of data, 11-bit ID."""
    if not 0 <= n_bytes <= 8:
        raise ValueError(f"a classic CAN frame carries 0..8 bytes, not {n_bytes}")
    stuff = (34 + 8 * n_bytes - 1) // 4 if stuffing else 0
    return 47 + 8 * n_bytes + stuff


def fd_length(n_bytes: int) -> int:
    """The CAN FD payload length ``n_bytes`` is padded to."""
    for length in FD_LENGTHS:
        if length >= n_bytes:
            return length
    raise ValueError(f"a CAN FD frame carries at most 64 bytes, not {n_bytes}")


def fd_frame_bits(n_bytes: int, stuffing: bool = True) -> tuple[int, int]:
    """(nominal-rate bits, data-rate bits) of a CAN FD frame with bitrate switching, 11-bit ID."""
    n = fd_length(n_bytes)
    arbitration = 17 + (4 if stuffing else 0)
    tail = 12
    crc = 17 if n <= 16 else 21
    data_field = 5 + 8 * n
    data = data_field + ((data_field - 1) // 4 if stuffing else 0) + 4 + crc + math.ceil((4 + crc) / 4) + 1
    return arbitration + tail, data


def frame_time(n_bytes: int, bus: BusKind, stuffing: bool = True) -> float:
    """Seconds one frame of ``n_bytes`` occupies the bus."""
    if bus.fd:
        nominal, data = fd_frame_bits(n_bytes, stuffing)
        return nominal / bus.nominal + data / bus.data
    return classic_frame_bits(n_bytes, stuffing) / bus.nominal


# ---------------------------------------------------------------------------------- traffic
@dataclass(frozen=True)
class Frame:
    """A frame of the cycle: what it is, its payload, how many per SYNC cycle (heartbeats < 1)."""

    what: str
    n_bytes: int
    per_cycle: float
    node: int | None = None


def node_frames(config: CanConfig, node: NodeConfig, *, merge_board_tpdos: bool = False) -> list[Frame]:
    """The cyclic frames one device adds to a SYNC cycle."""
    from drivers.can.pdo_layout import PdoLayout

    pdos = config.pdos_of(node)
    od = _object_dictionary(str(config.eds_path(node.type)))
    rate = config.bus.sync_rate_hz
    frames = []
    for p in pdos.rpdo:
        if p.synchronous and OD_TARGET_POSITION in p.parsed_entries:
            size = PdoLayout.from_od(od, p.parsed_entries, p.cob_id_for(node.id, False), p.trans_type).size
            frames.append(Frame(f"RPDO{p.number} {node.label}", size, 1.0 / p.trans_type, node.id))
    sizes = [PdoLayout.from_od(od, p.parsed_entries, p.cob_id_for(node.id, True), p.trans_type).size
             for p in pdos.tpdo]
    if merge_board_tpdos and node.type not in DRIVE_TYPES:
        frames.append(Frame(f"TPDO (merged) {node.label}", sum(sizes), 1.0, node.id))
    else:
        for p, size in zip(pdos.tpdo, sizes):
            frames.append(Frame(f"TPDO{p.number} {node.label}", size, 1.0 / p.trans_type, node.id))
    frames.append(Frame(f"heartbeat {node.label}", 1, 1.0 / (rate * config.bus.heartbeat_period_s), node.id))
    return frames


@lru_cache(maxsize=16)
def _object_dictionary(path: str):
    from canopen.objectdictionary import import_od

    return import_od(path, 1)                 # sizes only: the node id does not matter


def channel_overhead(config: CanConfig) -> list[Frame]:
    """Frames every channel carries once: the SYNC and the console's heartbeat."""
    out = [Frame("SYNC", 0, 1.0)]
    if config.bus.master_heartbeat_period_s > 0:
        out.append(Frame("console heartbeat", 1, 1.0 / (config.bus.sync_rate_hz * config.bus.master_heartbeat_period_s)))
    return out


def cycle_time(frames: list[Frame], bus: BusKind, stuffing: bool = True) -> float:
    """Seconds of bus time the frames take per SYNC cycle."""
    return sum(f.per_cycle * frame_time(f.n_bytes, bus, stuffing) for f in frames)


def with_rate(config: CanConfig, rate_hz: float) -> CanConfig:
    return config.with_updates(bus={"sync_rate_hz": float(rate_hz)})


def one_bus_load(config: CanConfig, rate_hz: float, bus: BusKind) -> float:
    """Utilisation (fraction) if every device were on one bus at ``rate_hz``."""
    config = with_rate(config, rate_hz)
    frames = channel_overhead(config)
    for node in config.nodes:
        frames += node_frames(config, node, merge_board_tpdos=bus.fd)
    return cycle_time(frames, bus) * rate_hz


def buses_needed(config: CanConfig, rate_hz: float, bus: BusKind, limit: float = UTILISATION_LIMIT) -> int | None:
    """Fewest buses that carry the robot at ``rate_hz``, each at most ``limit`` utilised (devices
    whole, first-fit decreasing); None if one device alone does not fit."""
    config = with_rate(config, rate_hz)
    budget = limit / rate_hz
    overhead = cycle_time(channel_overhead(config), bus)
    loads = sorted((cycle_time(node_frames(config, n, merge_board_tpdos=bus.fd), bus) for n in config.nodes),
                   reverse=True)
    if loads and loads[0] + overhead > budget:
        return None
    bins: list[float] = []
    for load in loads:
        for k, used in enumerate(bins):
            if used + load <= budget:
                bins[k] += load
                break
        else:
            bins.append(overhead + load)
    return len(bins)


def channel_loads(config: CanConfig, bus: BusKind | None = None) -> dict[str, float]:
    """Utilisation of each configured channel at the configured rate (classic CAN at the
    channel's bitrate unless ``bus`` says otherwise)."""
    out = {}
    for ch in config.channels:
        kind = bus or (BusKind(ch.name, ch.bitrate, ch.data_bitrate) if ch.fd and ch.data_bitrate
                       else BusKind(ch.name, ch.bitrate))
        frames = channel_overhead(config)
        for node in config.nodes_on(ch.name):
            frames += node_frames(config, node, merge_board_tpdos=kind.fd)
        out[ch.name] = cycle_time(frames, kind) * config.bus.sync_rate_hz
    return out


def frames_per_cycle(config: CanConfig) -> dict[str, float]:
    """Frame counts of one cycle, whole robot on one bus, by kind."""
    counts: dict[str, float] = {"SYNC": 1.0, "RPDO": 0.0, "TPDO": 0.0, "heartbeat": 0.0}
    for f in channel_overhead(config)[1:]:
        counts["heartbeat"] += f.per_cycle
    for node in config.nodes:
        for f in node_frames(config, node):
            key = f.what.split(" ")[0].rstrip("0123456789")
            counts[key] = counts.get(key, 0.0) + f.per_cycle
    return counts


# ---------------------------------------------------------------------------------- report
def table(config: CanConfig, rates=RATES_HZ, buses=BUSES) -> str:
    lines = ["Bus load of one SYNC cycle (worst-case stuffing), whole robot on one bus: utilisation; "
             f"buses needed at <= {UTILISATION_LIMIT:.0%} each",
             ""]
    head = f"{'rate':>8}  " + "  ".join(f"{b.name:>24}" for b in buses)
    lines.append(head)
    for rate in rates:
        cells = []
        for b in buses:
            load = one_bus_load(config, rate, b)
            need = buses_needed(config, rate, b)
            mark = "fits" if load <= UTILISATION_LIMIT else f"{need} buses" if need else "no"
            cells.append(f"{load:>10.0%} ({mark:>9})")
        lines.append(f"{rate:>6.0f} Hz  " + "  ".join(f"{c:>24}" for c in cells))
    return "\n".join(lines)


def report(config: CanConfig) -> str:
    fpc = frames_per_cycle(config)
    frames = channel_overhead(config)
    for n in config.nodes:
        frames += node_frames(config, n)
    classic = BUSES[0]
    bits = cycle_time(frames, classic) * classic.nominal
    out = [f"Frames per SYNC cycle (one bus): SYNC 1, RPDO {fpc['RPDO']:.0f}, TPDO {fpc['TPDO']:.0f}, "
           f"heartbeats {fpc['heartbeat']:.2f} (every {config.bus.heartbeat_period_s * 1e3:g} ms); "
           f"{bits:.0f} bit times on classic CAN",
           "", table(config), "",
           f"The configured split ({len(config.channels)} channels) at {config.bus.sync_rate_hz:g} Hz:"]
    for name, load in channel_loads(config).items():
        n = len(config.nodes_on(name))
        out.append(f"  {name}: {n:2d} nodes, {load:6.1%} {'ok' if load <= UTILISATION_LIMIT else 'OVER'}")
    rate = config.bus.sync_rate_hz
    need = buses_needed(config, rate, classic)
    fd_need = buses_needed(config, rate, BUSES[2])
    fits = [r for r in RATES_HZ if one_bus_load(config, r, classic) <= UTILISATION_LIMIT]
    out += ["", f"One classic 1 Mbit/s bus fits {', '.join(f'{r:g} Hz' for r in fits) or 'none of the rates'}; "
                f"at the default {rate:g} Hz the robot needs {need} classic buses ({fd_need} on CAN FD 1/5 Mbit/s)."]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m drivers.can.busload", description=__doc__.split("\n\n")[0])
    parser.add_argument("config", nargs="?", help="CAN config TOML (default: drivers/can/robot.toml)")
    args = parser.parse_args(argv)
    print(report(load_config(args.config)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
