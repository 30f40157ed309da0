"""The robot's CAN devices emulated in this process, for tests, benchmarks and the hardware-free
console: every drive and sensor board as a canopen ``LocalNode`` on python-can's ``virtual``
bus, backed by the simulated plant.

- :mod:`.node` one emulated node (NMT, heartbeat, PDOs, errors); :mod:`.drive` the CiA 402
  drives; :mod:`.board` the force and angle boards;
- :mod:`.robot` :class:`CanEmulator`: every device of a configuration, the plant behind them,
  fault injection;
- :mod:`.bus` the master's end of an emulated channel (:class:`EmulatedBus`: a controller's
  error state over the virtual bus) and the stepped clock of the lockstep mode
  (:class:`LockstepClock`);
- :mod:`.driver` :class:`EmulatedCanDriver`: the hardware's master wired to them, with
  ``advance`` and ``truth``.

The emulator uses the protocol of :mod:`drivers.can.protocol` and :mod:`drivers.can.cia402`,
never the master's code.
"""

from drivers.can.emulator.bus import EmulatedBus, LockstepClock
from drivers.can.emulator.driver import EmulatedCanDriver
from drivers.can.emulator.robot import CanEmulator

__all__ = ["CanEmulator", "EmulatedBus", "EmulatedCanDriver", "LockstepClock"]
