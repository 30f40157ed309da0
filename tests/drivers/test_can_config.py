"""CAN configuration: loading and its error messages, unit conversions and PDO layouts that
round-trip, the EDS files, and the CiA 402 tables of the master and the emulated drives."""

from __future__ import annotations

import math

import canopen
import numpy as np
import pytest
from canopen.profiles.p402 import State402
from pydantic import ValidationError

from drivers.can.cia402 import (DEVICE_TRANSITIONS, OPERATION_ENABLED, STATE_BITS, TOWARDS_OPERATION_ENABLED,
                                command_from_controlword, state_from_statusword)
from drivers.can.config import NODE_TYPES, UnitsConfig, default_config_path, load_config, parse_entry
from drivers.can.pdo_layout import PdoLayout
from drivers.can.protocol import describe_emcy
from drivers.can.units import Units


@pytest.fixture(scope="module")
def config():
    return load_config()


def _data(config):
    return config.model_dump(mode="json")


# ------------------------------------------------------------------ loading
def test_default_config_describes_the_base_box(config):
    assert default_config_path().is_file()
    kinds = {t: len(config.nodes_of(t)) for t in NODE_TYPES}
    assert kinds == {"cable_drive": 18, "table_drive": 1, "force_board": 3, "angle_board": 3}
    assert len(config.channels) == 4
    assert config.bus.sync_period == pytest.approx(0.002)
    assert config.bus.heartbeat_timeout_s == pytest.approx(3 * config.bus.heartbeat_period_s)
    assert config.bus.pdo_timeout <= 0.02


@pytest.mark.parametrize("change, message", [
    (lambda d: d["nodes"].pop(3), r"cable drives must drive C1\.\.C18 once each"),
    (lambda d: d["nodes"][1].update(id=1), r"node id\(s\) \[1\] used twice"),
    (lambda d: d["nodes"][0].update(channel="can9"), r"node 1 is on channel 'can9'"),
    (lambda d: d["nodes"].append({"id": 60, "type": "table_drive", "channel": "can0"}), "exactly one table_drive"),
    (lambda d: d["pdo"]["cable_drive"]["tpdo"][0].update(entries=["0x6041"]), r"position 0x6064 must be in"),
    (lambda d: d["pdo"]["force_board"]["tpdo"][1].update(entries=["0x6401:5"]), r"channel 6 \(0x6401:6\)"),
    (lambda d: d["pdo"]["cable_drive"]["rpdo"][1].update(trans_type=1), "event-driven RPDO"),
    (lambda d: d["units"].update(force_zero_counts=[0] * 17), r"expected one value or 18; got 17"),
    (lambda d: d["bus"].update(heartbeat_timeout_s=0.005), "must exceed bus.heartbeat_period_s"),
])
def test_config_errors_name_the_problem(config, change, message):
    data = _data(config)
    change(data)
    with pytest.raises(ValidationError, match=message):
        type(config).model_validate(data)


def test_pdo_entries_parse_hex_and_decimal():
    assert parse_entry("0x6064") == (0x6064, 0)
    assert parse_entry("0x6401:3") == (0x6401, 3)
    assert parse_entry("0x6401:0x0A") == (0x6401, 10)
    with pytest.raises(ValueError, match="0xINDEX:SUB"):
        parse_entry("position")


def test_with_updates_revalidates(config):
    fast = config.with_updates(bus={"sync_rate_hz": 1000.0})
    assert fast.bus.sync_period == pytest.approx(0.001) and fast.bus.heartbeat_period_s == config.bus.heartbeat_period_s
    with pytest.raises(ValidationError):
        config.with_updates(bus={"sync_rate_hz": -1.0})


# ------------------------------------------------------------------ units
def test_counts_to_si_and_back_is_exact(config, rng):
    u = config.units_table
    counts = rng.integers(-10**6, 10**6, 18)
    np.testing.assert_array_equal(u.drive_counts_from_metres(u.metres_from_drive_counts(counts)), counts)
    angles = rng.integers(-8000, 8000, 12)
    np.testing.assert_array_equal(u.angle_counts_from_radians(u.radians_from_angle_counts(angles)), angles)
    forces = rng.integers(-3000, 30000, 18)
    np.testing.assert_array_equal(u.force_counts_from_newtons(u.newtons_from_force_counts(forces)), forces)
    assert u.table_counts_from_metres(u.metres_from_table_counts(123456)) == 123456


def test_si_to_counts_and_back_is_within_half_a_count(config, rng):
    u = config.units_table
    res = u.resolution()
    x = rng.uniform(-0.08, 0.08, 18)
    assert np.abs(u.metres_from_drive_counts(u.drive_counts_from_metres(x)) - x).max() <= res["motor_m"] / 2 + 1e-15
    a = rng.uniform(-1.2, 1.2, 12)
    assert np.abs(u.radians_from_angle_counts(u.angle_counts_from_radians(a)) - a).max() <= res["angle_rad"] / 2 + 1e-15
    f = rng.uniform(0.0, 250.0, 18)
    assert np.abs(u.newtons_from_force_counts(u.force_counts_from_newtons(f)) - f).max() <= res["force_n"] / 2 + 1e-12
    # the 15-bit angle sensor of the simulator is represented exactly
    k = rng.integers(-5000, 5000, 12)
    q = k * 2 * math.pi / 2**15
    np.testing.assert_array_equal(u.angle_counts_from_radians(q) - u.angle_zero, k)


def test_zero_offsets_and_signs_per_channel():
    cfg = UnitsConfig(drive_counts_per_m=tuple([-1000.0] + [1000.0] * 17), drive_zero_counts=tuple(range(18)),
                      force_n_per_count=0.5, force_zero_counts=10)
    u = Units.from_config(cfg)
    counts = u.drive_counts_from_metres(np.full(18, 0.002))
    assert counts[0] == -2 + 0 and counts[5] == 2 + 5            # a negative scale flips the direction
    assert u.newtons_from_force_counts(np.array([10, 30]), np.array([0, 1])).tolist() == [0.0, 10.0]
    tared = u.with_force_zero(np.full(18, 12.5))
    assert tared.newtons_from_force_counts(np.array([12.5]), np.array([3]))[0] == 0.0


def test_counts_saturate_at_the_field_width(config):
    u = config.units_table
    assert u.force_counts_from_newtons(np.array([1e9]), np.array([0]))[0] == 2**15 - 1
    assert u.drive_counts_from_metres(np.array([1e9]), np.array([0]))[0] == 2**31 - 1


# ------------------------------------------------------------------ EDS and PDO layouts
@pytest.mark.parametrize("kind", NODE_TYPES)
def test_eds_loads_for_local_and_remote_nodes(config, kind):
    path = str(config.eds_path(kind))
    local = canopen.LocalNode(7, path)
    remote = canopen.RemoteNode(7, path)
    od = remote.object_dictionary
    assert od[0x1018][2].default == local.object_dictionary[0x1018][2].default
    assert od[0x1800][1].default == 0x187                     # $NODEID resolved
    assert od[0x1000].default & 0xFFFF in (401, 402)
    pdos = config.pdo[kind]
    for p in pdos.tpdo:
        assert p.number in remote.tpdo.map
    for p in pdos.rpdo:
        assert p.number in remote.rpdo.map


@pytest.mark.parametrize("kind", NODE_TYPES)
def test_pdo_layouts_match_canopens_own_encoding(config, kind, rng):
    """Our byte layout and canopen's PdoVariable encoding agree, both ways, on random values."""
    node = canopen.LocalNode(9, str(config.eds_path(kind)))
    od = node.object_dictionary
    pdos = config.pdo[kind]
    for direction, maps, configured in (("tpdo", node.tpdo, pdos.tpdo), ("rpdo", node.rpdo, pdos.rpdo)):
        for p in configured:
            pdo_map = maps[p.number]
            pdo_map.clear()
            for index, sub in p.parsed_entries:
                pdo_map.add_variable(index, sub)
            pdo_map.cob_id = p.cob_id_for(9, direction == "tpdo")
            pdo_map.trans_type = p.trans_type
            layout = PdoLayout.from_od(od, p.parsed_entries, pdo_map.cob_id, p.trans_type)
            assert layout.size == len(pdo_map.data) <= 8
            for _ in range(20):
                values = []
                for var in pdo_map.map:
                    bits = len(var.od)
                    signed = var.od.data_type in (2, 3, 4)
                    lo, hi = (-(2 ** (bits - 1)), 2 ** (bits - 1) - 1) if signed else (0, 2**bits - 1)
                    values.append(int(rng.integers(lo, hi, endpoint=True)))
                for var, v in zip(pdo_map.map, values):
                    var.raw = v
                assert layout.pack(values) == bytes(pdo_map.data)
                assert list(layout.unpack(bytes(pdo_map.data))) == values
            assert PdoLayout.from_pdo_map(pdo_map) == layout
            with pytest.raises(ValueError, match="bytes, the mapping has"):
                layout.unpack(bytes(layout.size + 1))


def test_layout_refuses_more_than_eight_bytes(config):
    od = canopen.RemoteNode(3, str(config.eds_path("cable_drive"))).object_dictionary
    with pytest.raises(ValueError, match="holds 8"):
        PdoLayout.from_od(od, [(0x6064, 0), (0x607A, 0), (0x6041, 0)], 0x183, 1)


# ------------------------------------------------------------------ CiA 402 tables
def test_emulated_drive_obeys_every_master_transition():
    """Exhaustive: each controlword canopen's master uses for a transition moves our device model
    along the same edge, and the statusword of every state decodes back to it."""
    for (src, dst), controlword in State402.TRANSITIONTABLE.items():
        if src in ("START", "NOT READY TO SWITCH ON", "FAULT REACTION ACTIVE"):
            continue                                           # automatic transitions
        previous = 0x00 if src == "FAULT" else 0x06
        command = command_from_controlword(controlword, previous)
        got = DEVICE_TRANSITIONS.get((src, command))
        if dst == "QUICK STOP ACTIVE":
            assert got == "SWITCH ON DISABLED"                 # quick stop option code 2
        else:
            assert got == dst, (src, dst, hex(controlword), command)
    for state, bits in STATE_BITS.items():
        assert state_from_statusword(bits | 0x0200 | 0x0010 * (state == "SWITCHED ON")) == state


def test_the_masters_walk_is_canopens_path_to_operation_enabled():
    """Our table is canopen's ``State402`` path written out: from every state, the next state it
    chooses (direct if it can) and, last, the controlword of that transition."""
    for state in State402.SW_MASK:
        if state == OPERATION_ENABLED:
            assert state not in TOWARDS_OPERATION_ENABLED
            continue
        direct = (state, OPERATION_ENABLED) in State402.TRANSITIONTABLE
        expected = OPERATION_ENABLED if direct else State402.next_state_indirect(state)
        nxt, controlwords = TOWARDS_OPERATION_ENABLED[state]
        assert nxt == expected and controlwords[-1] == State402.TRANSITIONTABLE[(state, nxt)], state


def test_the_masters_walk_enables_the_emulated_drive_from_every_commanded_state():
    """Following the table, the device model reaches OPERATION ENABLED (the states a drive
    leaves by itself, NOT READY TO SWITCH ON and FAULT REACTION ACTIVE, are not commanded)."""
    for start in ("SWITCH ON DISABLED", "READY TO SWITCH ON", "SWITCHED ON", "FAULT", "QUICK STOP ACTIVE"):
        state, previous = start, 0x06
        for _ in range(len(TOWARDS_OPERATION_ENABLED)):
            if state == OPERATION_ENABLED:
                break
            _, controlwords = TOWARDS_OPERATION_ENABLED[state]
            for controlword in controlwords:
                command = command_from_controlword(controlword, previous)
                state = DEVICE_TRANSITIONS.get((state, command), state)
                previous = controlword
        assert state == OPERATION_ENABLED, start


def test_fault_reset_needs_a_rising_edge():
    assert command_from_controlword(0x80, 0x00) == "fault reset"
    assert command_from_controlword(0x80, 0x80) is None


def test_emcy_text_names_code_class_and_register():
    text = describe_emcy(0x7121, 0x03)
    assert "0x7121 motor blocked" in text and "error register: generic, current" in text
    assert "Monitoring" in describe_emcy(0x8130, 0x11)
