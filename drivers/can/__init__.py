"""The robot over CAN (CANopen with python-can): the hardware driver, its configuration, an
emulation of the devices (on python-can's ``virtual`` bus in this process,
:mod:`drivers.can.emulator`, or in a process of its own on the host bus ``csr_host``:
:mod:`drivers.can.device`), and the bus-load arithmetic.

- :func:`make_driver` builds a :class:`CanDriver` (real hardware), or for the emulated bus an
  :class:`~drivers.can.emulator.EmulatedCanDriver` (the same master on the emulated devices);
- :func:`from_settings` does it from the service's settings (``backend.runtime.make_driver``
  looks for it);
- ``drivers/can/robot.toml`` is the default configuration, ``drivers/can/eds/`` the EDS files;
- ``python -m drivers.can.busload`` prints the bus-load arithmetic.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from drivers.can.config import CanConfig, default_config_path, load_config
from drivers.can.driver import CanDriver

__all__ = ["CanConfig", "CanDriver", "default_config_path", "from_settings", "load_config", "make_config", "make_driver",
           "settings_config"]

#: Emulated bus in real time: the devices are Python threads (in this process, or in the device
#: process of :mod:`drivers.can.device`), whose timing is not a drive's; these floors keep a late
#: thread from being reported as a lost node (and the drives' heartbeat consumer from faulting on
#: a late master heartbeat). The control loop's supervisor still trips on sensor readings older
#: than its own limit (20 ms).
EMULATED_REALTIME_FLOORS = {"heartbeat_timeout_s": 0.1, "pdo_timeout_s": 0.05, "drive_heartbeat_consumer_s": 0.25}


def make_config(config_path: str | Path | None = None, emulate: bool = False, *, lockstep: bool = False,
                rate_hz: float | None = None, bus_log: str | Path | None = None, **sections: Any) -> CanConfig:
    """The CAN configuration :func:`make_driver` uses (same arguments): the TOML file, the SYNC
    at ``rate_hz``, and for the emulated bus in real time the floors of ``EMULATED_REALTIME_FLOORS``."""
    config = load_config(config_path)
    updates: dict[str, Any] = dict(sections)
    if rate_hz is not None:
        updates["bus"] = {**updates.get("bus", {}), "sync_rate_hz": float(rate_hz)}
    if bus_log is not None:
        updates["bus_log"] = str(bus_log)
    if updates:
        config = config.with_updates(**updates)
    if emulate and not lockstep:
        bus = config.bus
        floors = {k: max(v, getattr(bus, k) if k != "pdo_timeout_s" else bus.pdo_timeout)
                  for k, v in EMULATED_REALTIME_FLOORS.items()}
        config = config.with_updates(bus=floors)
    return config


def make_driver(config_path: str | Path | None = None, emulate: bool = False, *, lockstep: bool = False,
                rate_hz: float | None = None, preset: str = "prototype", seed: int = 0, sim=None,
                bus_log: str | Path | None = None, **sections: Any) -> CanDriver:
    """A CAN driver (not yet connected: call ``connect(owner)``).

    config_path  CAN config TOML; None: ``drivers/can/robot.toml``
    emulate      replace the configured channels by python-can ``virtual`` buses with every
                 device emulated on them, in this process, backed by the simulated robot
                 (``preset``, ``seed``, or a ready ``sim``: a :class:`drivers.sim.SimDriver`);
                 the service runs them in a process of their own instead (:mod:`drivers.can.device`)
    lockstep     (emulate only) time advances by ``driver.advance(dt)``, as with the simulator
                 in batch mode; else the SYNC runs in real time
    rate_hz      SYNC rate (= the control loop's rate); None: the config's ``bus.sync_rate_hz``
    bus_log      raw bus log (.blf, .asc, .log, ...), one file per channel
    sections     config sections to update, e.g. ``bus={"heartbeat_period_s": 0.02}``
    """
    if lockstep and not emulate:
        raise ValueError("lockstep needs the emulated bus (emulate=True)")
    config = make_config(config_path, emulate, lockstep=lockstep, rate_hz=rate_hz, bus_log=bus_log, **sections)
    if not emulate:
        return CanDriver(config)
    from drivers.can.emulator import CanEmulator, EmulatedCanDriver

    emulator = CanEmulator(config, sim=sim, preset=preset, seed=seed, realtime=not lockstep)
    return EmulatedCanDriver(config, emulator, lockstep=lockstep)


def _truthy(value) -> bool:
    return str(value).strip().lower() in ("1", "true", "yes", "on")


def settings_config(settings) -> tuple[CanConfig, bool]:
    """The service's CAN configuration and whether its devices are emulated: ``can_config`` (path,
    else ``$CSR_CAN_CONFIG``, else the default), ``can_emulate`` (else ``$CSR_CAN_EMULATE``), the
    SYNC at ``loop_rate_hz``, ``can_bus_log``; real time."""
    config_path = getattr(settings, "can_config", None) or os.environ.get("CSR_CAN_CONFIG") or None
    emulate = getattr(settings, "can_emulate", None)
    if emulate is None:
        emulate = _truthy(os.environ.get("CSR_CAN_EMULATE", "0"))
    config = make_config(config_path, bool(emulate), rate_hz=getattr(settings, "loop_rate_hz", None),
                         bus_log=getattr(settings, "can_bus_log", None))
    return config, bool(emulate)


def from_settings(settings) -> CanDriver:
    """The CAN driver the service's settings describe (see :func:`settings_config`), the emulated
    devices (if so) in this process, backed by ``sim_preset`` / ``sim_seed``."""
    config, emulate = settings_config(settings)
    if not emulate:
        return CanDriver(config)
    from drivers.can.emulator import CanEmulator, EmulatedCanDriver

    emulator = CanEmulator(config, preset=getattr(settings, "sim_preset", "prototype"),
                           seed=getattr(settings, "sim_seed", 0), realtime=True)
    return EmulatedCanDriver(config, emulator)
