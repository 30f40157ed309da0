"""The robot over CAN (CANopen with python-can): the hardware driver, its configuration, an
in-process emulation of the devices on python-can's ``virtual`` bus, and the bus-load arithmetic.

- :func:`make_driver` builds a :class:`CanDriver` (real hardware, or the emulated bus);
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

__all__ = ["CanConfig", "CanDriver", "default_config_path", "from_settings", "load_config", "make_driver"]

#: Emulated bus in real time: the devices live in this Python process, whose scheduling is not
#: real time; these floors keep a late thread from being reported as a lost node. The control
#: loop's supervisor still trips on sensor readings older than its own limit (20 ms).
EMULATED_REALTIME_FLOORS = {"heartbeat_timeout_s": 0.1, "pdo_timeout_s": 0.05, "drive_heartbeat_consumer_s": 0.25}


def make_driver(config_path: str | Path | None = None, emulate: bool = False, *, lockstep: bool = False,
                rate_hz: float | None = None, preset: str = "prototype", seed: int = 0, sim=None,
                bus_log: str | Path | None = None, **sections: Any) -> CanDriver:
    """A CAN driver (not yet connected: call ``connect(owner)``).

    config_path  CAN config TOML; None: ``drivers/can/robot.toml``
    emulate      replace the configured channels by python-can ``virtual`` buses with every
                 device emulated on them, backed by the simulated robot (``preset``, ``seed``,
                 or a ready ``sim``: a :class:`drivers.sim.SimDriver`)
    lockstep     (emulate only) time advances by ``driver.advance(dt)``, as with the simulator
                 in batch mode; else the SYNC runs in real time
    rate_hz      SYNC rate (= the control loop's rate); None: the config's ``bus.sync_rate_hz``
    bus_log      raw bus log (.blf, .asc, .log, ...), one file per channel
    sections     config sections to update, e.g. ``bus={"heartbeat_period_s": 0.02}``
    """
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
    if not emulate:
        if lockstep:
            raise ValueError("lockstep needs the emulated bus (emulate=True)")
        return CanDriver(config)
    from drivers.can.emulator import CanEmulator

    emulator = CanEmulator(config, sim=sim, preset=preset, seed=seed, realtime=not lockstep)
    return CanDriver(config, emulator=emulator, lockstep=lockstep)


def _truthy(value) -> bool:
    return str(value).strip().lower() in ("1", "true", "yes", "on")


def from_settings(settings) -> CanDriver:
    """The CAN driver the service's settings describe: ``can_config`` (path, else ``$CSR_CAN_CONFIG``,
    else the default), ``can_emulate`` (else ``$CSR_CAN_EMULATE``), the SYNC at ``loop_rate_hz``,
    the emulated plant from ``sim_preset`` / ``sim_seed``; real time."""
    config_path = getattr(settings, "can_config", None) or os.environ.get("CSR_CAN_CONFIG") or None
    emulate = getattr(settings, "can_emulate", None)
    if emulate is None:
        emulate = _truthy(os.environ.get("CSR_CAN_EMULATE", "0"))
    return make_driver(config_path, bool(emulate), rate_hz=getattr(settings, "loop_rate_hz", None),
                       preset=getattr(settings, "sim_preset", "prototype"), seed=getattr(settings, "sim_seed", 0),
                       bus_log=getattr(settings, "can_bus_log", None))
