"""What :class:`~drivers.can.driver.CanDriver` is given instead of knowing what is on the other
end of its buses: a bus factory and a clock.

- :data:`BusFactory`: opens the python-can bus of one configured channel. The default,
  :func:`open_bus`, is ``can.Bus(**channel.bus_kwargs())``: SocketCAN, PCAN, ... or the host
  bus of the emulated devices' process, as the configuration says.
- :class:`Clock`: the driver's time, and who runs its bus cycle (the targets, the SYNC, the
  console heartbeat). A *free-running* clock (:class:`RealTimeClock`, the default) passes by
  itself: the driver sends the cycle from a thread of its own every SYNC period and watches
  the bus from another. A *stepped* clock passes only when its owner steps it, one bus cycle a
  step, and the driver starts no thread (the emulated bus in lockstep:
  :class:`drivers.can.emulator.LockstepClock`, paired with the buses it opens).

Timeouts of waiting for a device (an SDO answer, a boot-up, a 402 step) are not the driver's
time: they are this process's running time, whatever the clock.
"""

from __future__ import annotations

import time
from typing import Callable, Protocol

import can

from drivers.can.config import ChannelConfig

#: Opens the bus of one channel.
BusFactory = Callable[[ChannelConfig], can.BusABC]


def open_bus(channel: ChannelConfig) -> can.BusABC:
    """The bus the channel's configuration describes (python-can's ``can.Bus``)."""
    return can.Bus(**channel.bus_kwargs())


class Clock(Protocol):
    """The driver's time (s) and the pace of its bus cycle; see the module docstring."""

    #: True: time passes by itself and the driver's threads run the bus cycle every SYNC
    #: period. False: time passes when the clock's owner steps it, one cycle a step.
    free_running: bool

    def now(self) -> float:
        """Driver time, s: ``SensorFrame.time``, fault times, the nodes' silences."""

    def restart(self) -> None:
        """The driver connects: a free-running clock counts from 0 again; a stepped one goes on."""

    def wait(self, seconds: float, cycle: Callable[[], None]) -> None:
        """Let the bus run so that fresh answers are in: free-running, sleep ``seconds`` (the
        driver's thread sends the cycles meanwhile); stepped, run ``cycle`` once and return when
        the devices' answers to it are decoded, time standing still."""

    def wait_delivered(self) -> None:
        """Return once what the driver has sent has reached the devices: at once on a free-running
        clock; a stepped one waits, so that its next step finds the commands already taken."""


class RealTimeClock:
    """Monotonic time since the driver connected (s); waiting is sleeping."""

    free_running = True

    def __init__(self) -> None:
        self._t0 = time.monotonic()

    def now(self) -> float:
        return time.monotonic() - self._t0

    def restart(self) -> None:
        self._t0 = time.monotonic()

    def wait(self, seconds: float, cycle: Callable[[], None]) -> None:
        time.sleep(seconds)

    def wait_delivered(self) -> None:
        """A bus delivers in order; nothing to wait for."""
