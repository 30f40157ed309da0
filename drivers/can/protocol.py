"""CANopen as this robot speaks it, shared by the master (:mod:`drivers.can.driver`) and the
emulated devices (:mod:`drivers.can.emulator`): the CiA 301 constants (NMT, SYNC, COB-ID
bases), the objects the driver gives a meaning to, SocketCAN's error-frame classes, EMCY
decoding, and :class:`BusTap`, the frame counter and raw logger of one bus.

The CiA 402 drive state machine is in :mod:`drivers.can.cia402`.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Callable

import can
from canopen.emcy import EMCY_STRUCT, EmcyError

# ---------------------------------------------------------------------------------- CiA 301
NMT_BOOTUP = 0
NMT_STOPPED = 4
NMT_OPERATIONAL = 5
NMT_PRE_OPERATIONAL = 127
NMT_NAMES = {NMT_BOOTUP: "boot-up", NMT_STOPPED: "STOPPED", NMT_OPERATIONAL: "OPERATIONAL",
             NMT_PRE_OPERATIONAL: "PRE-OPERATIONAL"}
#: NMT commands (first byte of a frame to COB-ID 0x000; the second is the node id, 0 for all).
NMT_START, NMT_STOP, NMT_PRE_OP, NMT_RESET_NODE, NMT_RESET_COMM = 0x01, 0x02, 0x80, 0x81, 0x82

NMT_COB_ID = 0x000
SYNC_COB_ID = 0x080
EMCY_BASE = 0x080                 # + node id
HEARTBEAT_BASE = 0x700            # + node id
TPDO1_BASE, RPDO1_BASE = 0x180, 0x200
SDO_TX_BASE, SDO_RX_BASE = 0x580, 0x600

# Objects (index, subindex) the driver gives a meaning to (CiA 301 / 402 / 401).
OD_ERROR_REGISTER = (0x1001, 0)
OD_CONTROLWORD = (0x6040, 0)
OD_STATUSWORD = (0x6041, 0)
OD_MODE = (0x6060, 0)
OD_POSITION_ACTUAL = (0x6064, 0)
OD_TARGET_POSITION = (0x607A, 0)
OD_ANALOGUE_INPUT = 0x6401          # 0x6401:k is channel k of a sensor board (CiA 401)

#: Force/angle board value meaning "no reading" (sensor error): the most negative count.
NO_READING = -(2**15)

# SocketCAN error-frame classes (linux/can/error.h), as python-can reports them.
CAN_ERR_BUSOFF = 0x040
CAN_ERR_RESTARTED = 0x100

#: Receive threads wake up this often to see a stop request (s): closing takes at most this long.
NOTIFIER_CYCLE = 0.05

# ---------------------------------------------------------------------------------- EMCY
#: EMCY codes the drives and boards of this robot use (CiA 301 / CiA 402), beyond the classes.
EMCY_CODES = {
    0x0000: "error reset / no error", 0x1000: "generic error", 0x2310: "continuous over-current",
    0x3210: "DC link over-voltage", 0x3220: "DC link under-voltage", 0x4210: "excess temperature (device)",
    0x5000: "device hardware", 0x6100: "internal software", 0x7121: "motor blocked",
    0x7305: "position sensor fault", 0x8110: "CAN overrun (objects lost)", 0x8120: "CAN error passive",
    0x8130: "heartbeat or life guard error", 0x8140: "recovered from bus off", 0x8611: "following error",
}
ERROR_REGISTER_BITS = ("generic", "current", "voltage", "temperature", "communication", "device profile",
                       "reserved", "manufacturer")


def decode_emcy(data: bytes) -> tuple[int, int, bytes]:
    """(error code, error register, manufacturer data) of an 8-byte EMCY frame."""
    return EMCY_STRUCT.unpack(bytes(data))


def is_error_reset(code: int) -> bool:
    """An EMCY of the class 0x00xx says the device's errors are gone."""
    return code & 0xFF00 == 0


def describe_emcy(code: int, register: int, data: bytes = b"") -> str:
    """Human text of an EMCY: ``0x7121 motor blocked (Additional Modules); error register: generic``."""
    cls = EmcyError(code, register, data, 0.0).get_desc()
    text = f"0x{code:04X} {EMCY_CODES.get(code, cls or 'unknown')}"
    if cls and cls.lower() not in text.lower():
        text += f" ({cls})"
    bits = [name for k, name in enumerate(ERROR_REGISTER_BITS) if register >> k & 1]
    if bits:
        text += "; error register: " + ", ".join(bits)
    if data and any(data):
        text += f"; data {bytes(data).hex()}"
    return text


# ---------------------------------------------------------------------------------- bus tap
class BusTap(can.Listener):
    """Counts the frames a bus sends and receives, writes them to a raw log if asked, and hands
    error frames to a callback. It wraps the bus's ``send`` (so python-can's periodic tasks are
    seen too) and is a listener of the bus's notifier (installed after canopen's own)."""

    def __init__(self, bus: can.BusABC, name: str, log_path: str | Path | None = None,
                 on_error_frame: Callable[[can.Message], None] | None = None):
        self.bus = bus
        self.name = name
        self.tx = 0
        self.rx = 0
        self._cond = threading.Condition()
        self._log_lock = threading.Lock()
        self._writer = None
        if log_path is not None:
            Path(log_path).parent.mkdir(parents=True, exist_ok=True)
            self._writer = can.Logger(str(log_path))
        self.on_error_frame = on_error_frame
        self._send = bus.send
        bus.send = self.send          # an instance attribute shadows the method

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._send(msg, timeout)
        with self._cond:
            self.tx += 1
        if self._writer is not None:
            out = can.Message(timestamp=time.time(), arbitration_id=msg.arbitration_id,
                              is_extended_id=msg.is_extended_id, is_remote_frame=msg.is_remote_frame,
                              is_error_frame=msg.is_error_frame, dlc=msg.dlc, data=msg.data, is_rx=False,
                              is_fd=msg.is_fd, channel=self.name)
            with self._log_lock:
                self._writer.on_message_received(out)

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame and self.on_error_frame is not None:
            self.on_error_frame(msg)
        if self._writer is not None:
            with self._log_lock:
                self._writer.on_message_received(msg)
        with self._cond:
            self.rx += 1
            self._cond.notify_all()

    def wait_rx(self, count: int, timeout: float) -> bool:
        """Block until ``count`` frames have been received (and processed by the listeners before)."""
        with self._cond:
            return self._cond.wait_for(lambda: self.rx >= count, timeout)

    def stop(self) -> None:
        if self._writer is not None:
            with self._log_lock:
                self._writer.stop()
                self._writer = None


def log_path_for(template: str | Path | None, channel: str) -> Path | None:
    """``var/can.blf`` and channel ``can0`` -> ``var/can-can0.blf``."""
    if template is None:
        return None
    p = Path(template)
    return p.with_name(f"{p.stem}-{channel}{p.suffix}")
