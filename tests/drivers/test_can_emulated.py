"""The whole stack over the emulated CAN bus (real canopen on python-can's virtual bus, no mocks):
boot, enable, a dual-loop move against the direct simulator, disable; the raw bus log; the tare;
the real-time mode; connection errors."""

from __future__ import annotations

import threading
import time

import can
import numpy as np
import pytest

from backend.control.loop import ControlLoop, LoopConfig
from backend.control.snapshot import LoopState
from drivers.base import DriverError, DriverState, DriverStateError
from drivers.can import make_driver
from drivers.can.config import load_config
from drivers.can.driver import CanDriver
from drivers.can.emulator import CanEmulator, EmulatedCanDriver
from drivers.sim import SimDriver
from model.params import RobotParams

TARGET = np.zeros((6, 2))
TARGET[2, 0], TARGET[3, 1], TARGET[5, 0] = np.radians(5.0), np.radians(-5.0), np.radians(10.0)
TOLERANCE_DEG = 0.05


def _can_threads():
    return {t for t in threading.enumerate() if t.name.startswith(("can.", "can-")) and t.is_alive()}


@pytest.fixture(autouse=True)
def no_leaked_can_threads():
    before = _can_threads()
    yield
    deadline = time.monotonic() + 2.0
    while (_can_threads() - before) and time.monotonic() < deadline:
        time.sleep(0.02)
    leaked = _can_threads() - before
    assert not leaked, f"test leaked CAN threads: {sorted(t.name for t in leaked)}"


@pytest.fixture
def rig():
    made = []

    def build(**kw):
        kw.setdefault("lockstep", True)
        drv = make_driver(None, emulate=True, **kw)
        made.append(drv)
        drv.connect("tests")
        return drv

    yield build
    for drv in made:
        drv.close()


def move_and_settle(driver, truth, settle: float = 2.0) -> float:
    """Dual-loop move to TARGET, settle, disable; the worst true angle error (deg)."""
    loop = ControlLoop(driver, RobotParams(), LoopConfig(mode="dual"))
    loop.activate()
    loop.run_for(0.01)           # see the report: a move posted before the first tick would start at t = 0
    loop.set_joint_target(TARGET)
    snap = loop.run_until(lambda s: s.reference_done, 5.0)
    assert snap.reference_done and snap.state is LoopState.RUNNING, (snap.state, snap.trips)
    snap = loop.run_for(settle)
    assert snap.state is LoopState.RUNNING and not snap.trips, snap.trips
    err = float(np.abs(np.degrees(truth().angles - TARGET)).max())
    loop.stop()
    return err


def test_dual_loop_move_over_can_reaches_the_target_as_the_simulator_does(rig):
    sim = SimDriver.from_preset("prototype", seed=0)
    sim.connect("tests")
    try:
        err_sim = move_and_settle(sim, sim.truth)
        # the loop nulls the sensed error: the true one is left at the angle sensors' calibration error
        sensors = sim.sensors
        misread = float(np.degrees(np.abs(sensors.angle_scales * TARGET + sensors.angle_offsets)).max())
    finally:
        sim.close()
    drv = rig(seed=0)
    err_can = move_and_settle(drv, drv.emulator.truth)
    assert err_sim <= TOLERANCE_DEG + misread
    assert abs(err_can - err_sim) <= 0.02, f"over CAN {err_can:.4f} deg, direct {err_sim:.4f} deg"
    # disabled: the driver inactive, every emulated drive switched off, the plant's brakes on
    assert drv.state is DriverState.INACTIVE
    assert {d.state for d in drv.emulator.drives} == {"READY TO SWITCH ON"}
    assert drv.emulator.sim.state is DriverState.INACTIVE


def test_boot_configures_every_node_and_the_first_read_is_complete(rig):
    drv = rig()
    frame = drv.read()
    assert frame.all_valid and not drv.faults()
    emu, cfg = drv.emulator, drv.config
    for node in cfg.nodes:
        dev = emu.device(node.id)
        assert dev.nmt == 5 and dev.hb_period == pytest.approx(cfg.bus.heartbeat_period_s)
        assert [layout.cob_id for layout, _ in dev.tpdos] == [p.cob_id_for(node.id, True)
                                                            for p in cfg.pdos_of(node).tpdo]
        if node.type.endswith("drive"):
            assert dev.mode == 8 and dev.consumer == (127, pytest.approx(0.1))
    # the sensors arrive in SI units as the plant's own sensor model gives them
    truth = emu.truth()
    np.testing.assert_allclose(frame.motor_positions, truth.motor_positions, atol=1.5e-6)
    sensors = emu.sim.sensors                             # (their calibration errors included)
    np.testing.assert_allclose(frame.joint_angles, truth.angles * (1 + sensors.angle_scales) + sensors.angle_offsets,
                               atol=1e-3)
    np.testing.assert_allclose(frame.cable_forces, truth.tensions, atol=1.0)
    assert frame.table_position == pytest.approx(truth.table_position, abs=2e-6)
    drv.advance(0.05)
    assert set(drv.node_states().values()) == {"OPERATIONAL"}
    assert drv.time == pytest.approx(emu.time) and frame.time < drv.time


def test_lockstep_is_deterministic(rig):
    a, b = rig(seed=3), rig(seed=3)
    for drv in (a, b):
        drv.enable()
        for _ in range(20):
            drv.advance(0.002)
    fa, fb = a.read(), b.read()
    np.testing.assert_array_equal(fa.cable_forces, fb.cable_forces)
    np.testing.assert_array_equal(fa.joint_angles, fb.joint_angles)
    assert fa.time == fb.time


def test_raw_bus_log(rig, tmp_path):
    drv = rig(bus_log=tmp_path / "bus.asc")
    drv.advance(0.01)
    drv.close()
    files = sorted(p.name for p in tmp_path.iterdir())
    assert files == ["bus-can0.asc", "bus-can1.asc", "bus-can2.asc", "bus-can3.asc"]
    ids = [(m.arbitration_id, m.is_rx) for m in can.LogReader(str(tmp_path / "bus-can0.asc"))]
    assert (0x080, False) in ids                                   # our SYNC
    assert (0x181, True) in ids and (0x1A1, True) in ids           # drive C1 and force board TPDOs
    assert (0x701, True) in ids                                    # boot-up / heartbeat


def test_force_tare_at_start(rig):
    drv = rig(units={"force_tare_at_start": True, "force_tare_reference_n": 10.0, "force_tare_samples": 30})
    forces = np.array([drv.read().cable_forces for _ in range(1)])
    assert np.abs(forces.mean(axis=0) - 10.0).max() < 0.2          # noise 0.05 N, 1 sample
    assert not np.allclose(drv.units.force_zero, drv.config.units_table.force_zero)


def test_realtime_mode_runs_the_sync_itself(rig):
    drv = rig(lockstep=False, rate_hz=200.0)
    with pytest.raises(DriverStateError, match="lockstep"):
        drv.advance(0.002)
    before = drv.bus_statistics()["can0"]["tx"]
    t0 = drv.read().time
    frames = []
    for _ in range(6):
        time.sleep(0.05)
        frames.append(drv.read())
    assert 0.25 < frames[-1].time - t0 < 0.6
    # a loaded machine may starve a thread now and then: most reads are complete and fresh
    fresh = [f for f in frames if f.all_valid and float(f.motor_positions_age.max()) < 0.05]
    assert len(fresh) >= 4
    sent = drv.bus_statistics()["can0"]["tx"] - before
    assert 20 < sent < 150                                          # ~60 SYNCs (+ heartbeats) in 0.3 s


def test_connect_names_a_node_that_does_not_boot():
    emu_cfg = load_config()
    nodes = [n.model_dump() for n in emu_cfg.nodes]
    for n in nodes:
        if n["type"] == "table_drive":
            n["id"] = 20
    drv_cfg = emu_cfg.model_validate({**emu_cfg.model_dump(), "nodes": nodes,
                                      "bus": {**emu_cfg.bus.model_dump(), "boot_timeout_s": 0.2}})
    drv = EmulatedCanDriver(drv_cfg, CanEmulator(emu_cfg), lockstep=True)
    try:
        with pytest.raises(DriverError, match=r"no boot-up within 0.2 s from can3: node 20 \(table drive\)"):
            drv.connect("tests")
        assert drv.state is DriverState.DISCONNECTED
    finally:
        drv.close()


def test_the_master_does_not_know_the_emulation():
    """No module of the master imports the emulator (python-can's masters never learn that a bus
    is virtual); only the factories that build the emulated robot do."""
    import ast
    from pathlib import Path

    import drivers.can

    for path in Path(drivers.can.__file__).parent.glob("*.py"):
        if path.name in ("__init__.py", "device.py"):
            continue
        tree = ast.parse(path.read_text())
        modules = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
        modules |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        assert not any(m and m.startswith("drivers.can.emulator") for m in modules), path.name


def test_lockstep_needs_the_emulator():
    with pytest.raises(ValueError, match="emulate=True"):
        make_driver(None, emulate=False, lockstep=True)


def test_from_settings_builds_the_emulated_driver_at_the_loop_rate():
    from types import SimpleNamespace

    from drivers.can import from_settings

    drv = from_settings(SimpleNamespace(can_emulate=True, can_config=None, loop_rate_hz=250.0,
                                        sim_preset="ideal", sim_seed=2))
    try:
        assert drv.is_simulated and not drv.lockstep
        assert drv.config.bus.sync_rate_hz == 250.0
        assert drv.emulator.sim.config.name == "ideal"
        assert drv.config.bus.heartbeat_timeout_s >= 0.1          # floors of the emulated real-time mode
    finally:
        drv.close()
    hardware = CanDriver(load_config())
    assert not hardware.is_simulated and not hasattr(hardware, "truth") and not hasattr(hardware, "advance")
