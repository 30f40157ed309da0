"""The master's buses: :class:`Channels`, one ``canopen.Network`` per configured channel on the
bus its bus factory opens, each with its :class:`~drivers.can.protocol.BusTap` (frame counts,
raw log, error frames), and the error each channel is in: a send that failed, or the
controller's bus-off error frame (cleared by its restart frame, or by
:mod:`drivers.can.recovery` at ``reset``)."""

from __future__ import annotations

import logging

import can
import canopen

from drivers.base import DriverError
from drivers.can.config import CanConfig
from drivers.can.protocol import CAN_ERR_BUSOFF, CAN_ERR_RESTARTED, NOTIFIER_CYCLE, BusTap, log_path_for
from drivers.can.timing import BusFactory

logger = logging.getLogger(__name__)

class Channels:
    """See the module docstring. ``errors[name]``: why the channel is in error, None if it is not."""

    def __init__(self) -> None:
        self.networks: dict[str, canopen.Network] = {}
        self.taps: dict[str, BusTap] = {}
        self.errors: dict[str, str | None] = {}

    def open(self, config: CanConfig, open_bus: BusFactory) -> None:
        """Open every configured channel, connected (receiving), in no error."""
        for ch in config.channels:
            try:
                bus = open_bus(ch)
            except (can.CanError, OSError, ValueError, ImportError) as exc:
                raise DriverError(f"cannot open CAN channel {ch.name} ({ch.interface} {ch.channel!r} at "
                                  f"{ch.bitrate} bit/s): {exc}") from exc
            net = canopen.Network(bus)
            net.NOTIFIER_CYCLE = NOTIFIER_CYCLE
            tap = BusTap(bus, ch.name, log_path_for(config.bus_log, ch.name),
                         on_error_frame=lambda msg, name=ch.name: self._on_error_frame(name, msg))
            net.listeners.append(tap)
            net.connect()
            self.networks[ch.name] = net
            self.taps[ch.name] = tap
            self.errors[ch.name] = None

    def close(self) -> None:
        for name, net in list(self.networks.items()):
            try:
                net.disconnect()
            except Exception as exc:  # noqa: BLE001 - closing must go on
                logger.warning("closing CAN channel %s: %s", name, exc)
        for tap in self.taps.values():
            tap.stop()
        self.networks.clear()
        self.taps.clear()

    def __contains__(self, name: str) -> bool:
        return name in self.networks

    def names(self) -> list[str]:
        return list(self.networks)

    def send(self, channel: str, cob_id: int, data: bytes) -> None:
        """One frame; a failure puts the channel in error and raises :class:`DriverError`."""
        try:
            self.networks[channel].send_message(cob_id, data)
        except (can.CanError, OSError) as exc:
            self.errors[channel] = f"sending 0x{cob_id:03X} failed: {exc}"
            raise DriverError(f"CAN channel {channel}: {self.errors[channel]}") from exc

    def send_all(self, cob_id: int, data: bytes) -> None:
        """The same frame on every channel."""
        for name in self.networks:
            self.send(name, cob_id, data)

    def _on_error_frame(self, channel: str, msg: can.Message) -> None:
        if msg.arbitration_id & CAN_ERR_RESTARTED:
            self.errors[channel] = None
        elif msg.arbitration_id & CAN_ERR_BUSOFF:
            self.errors[channel] = "the controller reported bus-off"

    def statistics(self) -> dict[str, dict[str, int]]:
        """Frames sent and received per channel since they were opened."""
        return {name: {"tx": tap.tx, "rx": tap.rx} for name, tap in self.taps.items()}
