"""The bytes of one PDO: :class:`PdoLayout`, the mapped entries in order, packed little-endian,
byte-aligned, built from an object dictionary (the master's EDS) or from a canopen ``PdoMap``
as a device has it configured (the emulated devices)."""

from __future__ import annotations

import struct
from dataclasses import dataclass
from functools import cached_property

# CiA 301 data types -> struct codes (little-endian on the bus).
_STRUCT_CODES = {0x0001: "?", 0x0002: "b", 0x0003: "h", 0x0004: "i", 0x0005: "B", 0x0006: "H", 0x0007: "I",
                 0x0008: "f", 0x0015: "q", 0x001B: "Q", 0x0011: "d"}


@dataclass(frozen=True)
class PdoLayout:
    """The bytes of one PDO: mapped entries in order, packed little-endian, byte-aligned.

    ``entries`` ((index, subindex), ...), ``codes`` their struct codes; ``size`` in bytes.
    """

    cob_id: int
    trans_type: int
    entries: tuple[tuple[int, int], ...]
    codes: str

    @cached_property
    def struct(self) -> struct.Struct:
        return struct.Struct("<" + self.codes)

    @property
    def size(self) -> int:
        return self.struct.size

    @property
    def bits(self) -> int:
        return 8 * self.size

    def pack(self, values) -> bytes:
        return self.struct.pack(*values)

    def unpack(self, data) -> tuple:
        """Values from the bytes; raises ``ValueError`` if the length is not the layout's."""
        if len(data) != self.struct.size:
            raise ValueError(f"PDO 0x{self.cob_id:03X}: {len(data)} bytes, the mapping has {self.struct.size}")
        return self.struct.unpack(bytes(data))

    def position(self, entry: tuple[int, int]) -> int:
        return self.entries.index(entry)

    @classmethod
    def from_od(cls, od, entries, cob_id: int, trans_type: int) -> "PdoLayout":
        """Layout of ``entries`` with the data types of the object dictionary ``od`` (canopen)."""
        codes = []
        for index, sub in entries:
            try:
                obj = od[index]
                if not hasattr(obj, "data_type"):
                    obj = obj[sub]
            except KeyError:
                raise ValueError(f"PDO 0x{cob_id:03X}: 0x{index:04X}:{sub:02X} is not in the object "
                                 f"dictionary") from None
            if not getattr(obj, "pdo_mappable", True):
                raise ValueError(f"PDO 0x{cob_id:03X}: 0x{index:04X}:{sub:02X} ({obj.name}) is not PDO-mappable")
            code = _STRUCT_CODES.get(obj.data_type)
            if code is None:
                raise ValueError(f"PDO 0x{cob_id:03X}: 0x{index:04X}:{sub:02X} has data type "
                                 f"0x{obj.data_type:04X}, which cannot be mapped byte-aligned")
            codes.append(code)
        layout = cls(int(cob_id), int(trans_type), tuple((int(i), int(s)) for i, s in entries), "".join(codes))
        if layout.size > 8:
            raise ValueError(f"PDO 0x{cob_id:03X}: {layout.size} bytes mapped; a classic CAN PDO holds 8")
        return layout

    @classmethod
    def from_pdo_map(cls, pdo_map) -> "PdoLayout":
        """Layout of a canopen ``PdoMap`` as its node currently has it configured."""
        od = pdo_map.pdo_node.node.object_dictionary
        entries = [(v.index, v.subindex) for v in pdo_map.map if v.length]
        for v in pdo_map.map:
            if v.length and v.length != len(v.od):
                raise ValueError(f"PDO 0x{pdo_map.cob_id:03X}: 0x{v.index:04X} mapped with {v.length} bits, "
                                 f"not its {len(v.od)}")
        return cls.from_od(od, entries, pdo_map.cob_id, pdo_map.trans_type or 0)
