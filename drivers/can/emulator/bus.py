"""The master's end of an emulated channel, and the stepped clock paired with it.

- :class:`EmulatedBus`: python-can's ``virtual`` bus with what a CAN controller adds: an error
  state (``bus.state``: ``BusState.ACTIVE`` / ``PASSIVE`` / ``ERROR``, i.e. error active,
  error passive, bus-off) and sends it can refuse, as a controller in bus-off does. It counts
  the frames the master sent and has processed, for :class:`LockstepClock`.
- :class:`LockstepClock`: the :class:`drivers.can.timing.Clock` of the lockstep mode. Its time
  is the emulated plant's; a step runs the master's bus cycle, waits until the devices have
  received it, steps the plant and lets the devices answer, and returns once the master has
  processed every answer: one deterministic SYNC exchange, as fast as the machine allows.

The master (:class:`drivers.can.driver.CanDriver`) sees a python-can bus and a clock: it does
not know they are emulated.
"""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING, Callable

import can

from drivers.base import DriverError

if TYPE_CHECKING:
    from drivers.can.emulator.robot import CanEmulator

#: s to wait for the other end of an emulated channel in a lockstep exchange.
EXCHANGE_TIMEOUT = 2.0
DELIVERY_TIMEOUT = 1.0


class EmulatedBus(can.BusABC):
    """The master's bus on the virtual channel ``channel_id`` (see the module docstring).

    ``processed``: frames received and handled by the bus's reader. The reader is one thread
    (python-can's ``Notifier``, which canopen runs) that hands a frame to every listener
    before it asks for the next, so a frame counts as processed when the next is asked for.
    """

    def __init__(self, channel_id: str, **kwargs):
        self._virtual = can.Bus(interface="virtual", channel=channel_id, receive_own_messages=False)
        super().__init__(channel=channel_id, **kwargs)
        self.channel_info = f"emulated {channel_id}"
        self._state = can.BusState.ACTIVE
        self._refusal: str | None = None
        self._counted = threading.Condition()
        self.sent = 0
        self.processed = 0
        self._returned = 0
        self.closed = False

    @property
    def state(self) -> can.BusState:
        return self._state

    @state.setter
    def state(self, new_state: can.BusState) -> None:
        self._state = can.BusState(new_state)

    def refuse_sends(self, reason: str | None) -> None:
        """Every send raises ``can.CanOperationError(reason)`` from now on; None: sends go again."""
        self._refusal = reason

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._refusal is not None:
            raise can.CanOperationError(f"{self.channel_info}: {self._refusal}")
        self._virtual.send(msg, timeout)
        with self._counted:
            self.sent += 1

    def _recv_internal(self, timeout: float | None):
        with self._counted:
            if self.processed < self._returned:
                self.processed = self._returned
                self._counted.notify_all()
        msg = self._virtual.recv(timeout)
        if msg is not None:
            self._returned += 1
        return msg, False

    def wait_processed(self, count: int, timeout: float) -> bool:
        """Block until ``count`` frames have been received and handled."""
        with self._counted:
            return self._counted.wait_for(lambda: self.processed >= count, timeout)

    def shutdown(self) -> None:
        self.closed = True
        self._virtual.shutdown()
        super().shutdown()


class LockstepClock:
    """Stepped time (s): the emulated plant's; see the module docstring. The buses it steps are
    the ones the emulator opened for the master (:meth:`CanEmulator.master_bus`)."""

    free_running = False

    def __init__(self, emulator: "CanEmulator"):
        self.emulator = emulator

    def now(self) -> float:
        return self.emulator.time

    def restart(self) -> None:
        """Simulated time goes on across connections."""

    def step(self, dt: float, cycle: Callable[[], None]) -> None:
        """One bus exchange: ``cycle`` (the master's targets and SYNC), the plant stepped by
        ``dt`` s, every device's answer processed by the master."""
        emu = self.emulator
        cycle()
        for name, bus in self._buses():
            if not emu.wait_received(name, bus.sent, timeout=EXCHANGE_TIMEOUT):
                raise DriverError(f"the emulated bus {name} did not deliver the SYNC within {EXCHANGE_TIMEOUT:g} s")
        emu.step(dt)
        for name, bus in self._buses():
            if not bus.wait_processed(emu.sent(name), timeout=EXCHANGE_TIMEOUT):
                raise DriverError(f"the emulated devices on {name} did not answer within {EXCHANGE_TIMEOUT:g} s")

    def wait(self, seconds: float, cycle: Callable[[], None]) -> None:
        """Fresh answers without moving time: one exchange of ``dt = 0``."""
        self.step(0.0, cycle)

    def wait_delivered(self) -> None:
        for name, bus in self._buses():
            self.emulator.wait_received(name, bus.sent, timeout=DELIVERY_TIMEOUT)

    def _buses(self) -> list[tuple[str, EmulatedBus]]:
        return [(name, bus) for name, bus in self.emulator.master_buses.items() if not bus.closed]
