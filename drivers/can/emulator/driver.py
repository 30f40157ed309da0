"""The CAN driver on the emulated devices: :class:`EmulatedCanDriver`.

A :class:`~drivers.can.driver.CanDriver` wired to a :class:`~drivers.can.emulator.robot.CanEmulator`:
its buses are the emulator's virtual channels (:meth:`CanEmulator.master_bus`), its clock real
time or, in lockstep, the emulated plant's (:class:`~drivers.can.emulator.bus.LockstepClock`).
It adds what only an emulation has, :meth:`~EmulatedCanDriver.advance` and
:meth:`~EmulatedCanDriver.truth`, and closes the emulator when it closes; the master itself is
the hardware's, unchanged.
"""

from __future__ import annotations

import math

from drivers.base import DriverError, DriverState, DriverStateError
from drivers.can.config import CanConfig
from drivers.can.driver import CanDriver
from drivers.can.emulator.bus import LockstepClock
from drivers.can.emulator.robot import CanEmulator
from drivers.can.timing import RealTimeClock


class EmulatedCanDriver(CanDriver):
    """The robot's CAN master on the devices of ``emulator``. ``lockstep``: time advances by
    :meth:`advance`, one SYNC exchange a call, as with the simulator in batch mode; else the
    SYNC runs in real time."""

    def __init__(self, config: CanConfig, emulator: CanEmulator, *, lockstep: bool = False):
        emulator.set_realtime(not lockstep)
        self._stepped = LockstepClock(emulator) if lockstep else None
        super().__init__(config, bus_factory=emulator.master_bus,
                         clock=self._stepped if lockstep else RealTimeClock())
        self.emulator = emulator

    @property
    def lockstep(self) -> bool:
        return self._stepped is not None

    @property
    def is_simulated(self) -> bool:
        return True

    def advance(self, dt: float) -> None:
        """Lockstep: one SYNC exchange with the plant stepped by ``dt`` s."""
        if self._stepped is None:
            raise DriverStateError("advance() is for the emulated bus in lockstep mode; this driver runs "
                                   "in real time (SYNC at the configured rate)")
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt >= 0.0):
            raise DriverError(f"advance(dt) needs a finite non-negative number of seconds; got {dt!r}")
        with self._lock:
            if self._state is DriverState.CLOSED:
                raise DriverStateError("advance() on a closed driver")
            if self._state is DriverState.DISCONNECTED:
                self.emulator.step(dt)
                return
            self._stepped.step(float(dt), self._cycle)
            self._poll()

    def truth(self):
        """The emulated plant's ground truth (``drivers.sim.TruthFrame``), as ``emulator.truth()``."""
        return self.emulator.truth()

    def _shutdown(self) -> None:
        self.emulator.close()
