"""The hardware path's bus-off handling, run on python-can's virtual bus.

The driver is the hardware's ``CanDriver`` with its real-time clock; its bus factory gives
:class:`EmulatedBus` wrappers of the virtual channels (a controller's error state, sends it
can refuse), and the devices are emulated on the other end. A failed send puts the channel in
error (``can.bus_off``: drives off, as any latched fault); ``reset`` clears it only once the
interface's own state (python-can ``bus.state``) is no longer bus-off (``BusState.ERROR``).
"""

from __future__ import annotations

import time

import can
import pytest

from drivers.base import DriverError, DriverState, DriverStateError
from drivers.can import make_config
from drivers.can.driver import CanDriver
from drivers.can.emulator import CanEmulator, EmulatedBus
from drivers.can.recovery import BUS_OFF

CHANNEL = "can2"


@pytest.fixture
def hardware_on_virtual_bus():
    """The hardware driver, connected and enabled, on EmulatedBus wrappers (by channel name). At
    50 Hz, heartbeats and TPDOs timing out after 1.5 s: the bus-off below is far shorter, so it
    is the only fault even on a loaded machine."""
    config = make_config(None, emulate=True, rate_hz=50.0,
                         bus={"pdo_timeout_s": 1.5, "heartbeat_timeout_s": 1.5, "drive_heartbeat_consumer_s": 3.0})
    emulator = CanEmulator(config, seed=1, realtime=True)
    buses: dict[str, EmulatedBus] = {}

    def open_bus(channel):
        buses[channel.name] = bus = EmulatedBus(emulator.channel_ids[channel.name])
        return bus

    drv = CanDriver(config, bus_factory=open_bus)
    try:
        drv.connect("tests")
        drv.enable()
        yield drv, buses, emulator
    finally:
        drv.close()
        emulator.close()


def wait_until(predicate, timeout: float = 2.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.005)
    return predicate()


@pytest.mark.parametrize("recovered", [can.BusState.ACTIVE, can.BusState.PASSIVE], ids=["error-active", "error-passive"])
def test_bus_off_stops_the_drives_and_is_cleared_only_when_the_interface_is_back(hardware_on_virtual_bus, recovered):
    drv, buses, emulator = hardware_on_virtual_bus
    assert drv.state is DriverState.ACTIVE and not drv.faults()
    bus = buses[CHANNEL]
    bus.state = can.BusState.ERROR
    bus.refuse_sends("bus-off")                          # the controller left the bus: sends fail

    assert wait_until(lambda: BUS_OFF in {f.code for f in drv.faults()}), drv.faults()
    (fault,) = drv.faults()
    assert fault.source == f"channel {CHANNEL}" and "sending 0x" in fault.message and "failed" in fault.message
    assert drv.faulted and drv.state is DriverState.INACTIVE and drv.read().faulted
    elsewhere = [d for d in emulator.drives if d.channel != CHANNEL]
    assert wait_until(lambda: {d.state for d in elsewhere} == {"READY TO SWITCH ON"})   # shut down
    with pytest.raises(DriverStateError, match="can.bus_off"):
        drv.enable()

    bus.refuse_sends(None)                               # frames go out again, but the interface
    with pytest.raises(DriverStateError, match="can.bus_off"):   # still says bus-off: it is trusted
        drv.reset()

    bus.state = recovered
    drv.reset()
    assert not drv.faults()
    drv.enable()
    assert drv.state is DriverState.ACTIVE and not drv.faults()


def test_a_reset_whose_frames_are_refused_fails_with_the_driver_s_error(hardware_on_virtual_bus):
    """The interface says error-active again but its sends still fail: the reset's SDO transfers
    fail (each one logged, naming the node), the fault stays, and the caller gets the driver's
    error saying so (not python-can's own exception from inside canopen)."""
    drv, buses, _ = hardware_on_virtual_bus
    bus = buses[CHANNEL]
    bus.state = can.BusState.ERROR
    bus.refuse_sends("bus-off")
    assert wait_until(lambda: BUS_OFF in {f.code for f in drv.faults()}), drv.faults()
    bus.state = can.BusState.ACTIVE                      # the interface claims to be back ...
    with pytest.raises(DriverError, match="can.bus_off .* still present") as caught:   # ... frames do not go out
        drv.reset()
    assert not isinstance(caught.value, can.CanError)
    assert drv.faulted and drv.state is not DriverState.ACTIVE
    bus.refuse_sends(None)
    drv.reset()
    assert not drv.faults()
    drv.enable()
    assert drv.state is DriverState.ACTIVE
