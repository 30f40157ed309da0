"""A CAN bus between processes of this host: python-can's interface ``csr_host``.

python-can's ``virtual`` bus joins buses inside one process only; its ``udp_multicast`` bus
crosses processes but hears its own frames (a CAN controller does not) and reaches the local
network. :class:`HostBus` is the bus the emulated devices and the master share when they live
in different processes (:mod:`drivers.can.device`): every ``csr_host`` bus on the same
``(channel, port)`` receives what every *other* one sends, in order, and nothing leaves this host:

- one UDP datagram per frame, to an IPv4 multicast group (``channel``) and ``port``, time to
  live 0 (this host only), multicast loop on;
- each datagram carries the sending bus's random id: a bus drops its own frames;
- a datagram is ``MAGIC, sender id, arbitration id, flags, length, data`` (CAN FD lengths too).

``can.Bus(interface="csr_host", channel="239.74.163.2", port=47000)``. Like any UDP transport
it has no arbitration and no error frames; on loopback it loses nothing unless a receiver
stops reading for long enough to fill its socket buffer (4 MB).
"""

from __future__ import annotations

import os
import select
import socket
import struct
import time

import can

MAGIC = b"CSRc"
HEADER = struct.Struct("!4s8sIBB")             # magic, sender id, arbitration id, flags, data length
F_EXTENDED, F_REMOTE, F_ERROR, F_FD, F_BRS, F_ESI = 1, 2, 4, 8, 16, 32
DEFAULT_GROUP = "239.74.163.2"
RECEIVE_BUFFER = 4 << 20


class HostBus(can.BusABC):
    """See the module docstring. ``channel``: an IPv4 multicast group; ``port``: the bus's port."""

    def __init__(self, channel: str = DEFAULT_GROUP, port: int = 47000, receive_own_messages: bool = False,
                 **kwargs):
        super().__init__(channel=channel, **{k: v for k, v in kwargs.items() if k in ("can_filters",)})
        self._group = str(channel)
        self._port = int(port)
        self._own = os.urandom(8)
        self._receive_own = bool(receive_own_messages)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if hasattr(socket, "SO_REUSEPORT"):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER)
            sock.bind((self._group, self._port))
            membership = struct.pack("4s4s", socket.inet_aton(self._group), socket.inet_aton("0.0.0.0"))
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, membership)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        except OSError as exc:
            sock.close()
            raise can.CanInitializationError(f"csr_host bus {self._group}:{self._port}: {exc}") from exc
        self._sock = sock
        self.channel_info = f"csr_host {self._group}:{self._port}"

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        flags = ((F_EXTENDED if msg.is_extended_id else 0) | (F_REMOTE if msg.is_remote_frame else 0)
                 | (F_ERROR if msg.is_error_frame else 0) | (F_FD if msg.is_fd else 0)
                 | (F_BRS if msg.bitrate_switch else 0) | (F_ESI if msg.error_state_indicator else 0))
        data = bytes(msg.data)
        packet = HEADER.pack(MAGIC, self._own, msg.arbitration_id, flags, msg.dlc if msg.is_remote_frame else len(data))
        try:
            self._sock.sendto(packet + data, (self._group, self._port))
        except OSError as exc:
            raise can.CanOperationError(f"{self.channel_info}: send failed: {exc}") from exc

    def _recv_internal(self, timeout: float | None):
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            wait = None if deadline is None else max(deadline - time.monotonic(), 0.0)
            try:
                ready, _, _ = select.select([self._sock], [], [], wait)
            except (OSError, ValueError):            # closed under us: shutting down
                return None, False
            if not ready:
                return None, False
            try:
                packet = self._sock.recv(HEADER.size + 64)
            except OSError:
                return None, False
            if len(packet) < HEADER.size:
                continue
            magic, sender, arbitration_id, flags, length = HEADER.unpack_from(packet)
            if magic != MAGIC or (sender == self._own and not self._receive_own):
                continue
            data = packet[HEADER.size:]
            msg = can.Message(timestamp=time.time(), arbitration_id=arbitration_id,
                              is_extended_id=bool(flags & F_EXTENDED), is_remote_frame=bool(flags & F_REMOTE),
                              is_error_frame=bool(flags & F_ERROR), is_fd=bool(flags & F_FD),
                              bitrate_switch=bool(flags & F_BRS), error_state_indicator=bool(flags & F_ESI),
                              dlc=length, data=None if flags & F_REMOTE else data, channel=self.channel_info,
                              check=False)
            return msg, False

    def fileno(self) -> int:
        return self._sock.fileno()

    def shutdown(self) -> None:
        super().shutdown()
        try:
            self._sock.close()
        except OSError:
            pass

