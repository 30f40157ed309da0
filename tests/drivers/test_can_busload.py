"""Bus-load arithmetic: frame lengths against hand counts, the robot's cycle, and the split."""

from __future__ import annotations

import pytest

from drivers.can import busload
from drivers.can.busload import BUSES, BusKind, classic_frame_bits, fd_frame_bits, fd_length
from drivers.can.config import load_config


@pytest.fixture(scope="module")
def config():
    return load_config()


def test_classic_frame_lengths_by_hand():
    # 47 fixed bits + data + worst-case stuffing of the 34 + 8n stuffed bits
    assert classic_frame_bits(0) == 55          # SYNC
    assert classic_frame_bits(1) == 65          # heartbeat
    assert classic_frame_bits(8) == 135
    assert classic_frame_bits(8, stuffing=False) == 111
    with pytest.raises(ValueError, match="0..8 bytes"):
        classic_frame_bits(9)


def test_fd_frame_lengths_and_padding():
    assert [fd_length(n) for n in (0, 8, 9, 13, 33, 64)] == [0, 8, 12, 16, 48, 64]
    nominal, data = fd_frame_bits(8)
    assert nominal == 17 + 4 + 12
    assert data == 5 + 64 + (69 - 1) // 4 + 4 + 17 + 6 + 1
    assert fd_frame_bits(20)[1] > fd_frame_bits(16)[1] + 32   # longer CRC beyond 16 bytes
    fd = BusKind("fd", 1e6, 5e6)
    assert busload.frame_time(8, fd) < busload.frame_time(8, BUSES[0]) / 1.5


def test_cycle_of_the_robot(config):
    counts = busload.frames_per_cycle(config)
    assert counts["SYNC"] == 1 and counts["RPDO"] == 19
    assert counts["TPDO"] == 19 + 3 * 2 + 3            # drives, force boards (4 + 2 channels), angle boards
    assert counts["heartbeat"] == pytest.approx(25 * 0.2 + 0.1)


def test_which_rates_fit_one_bus(config):
    classic = BUSES[0]
    loads = {r: busload.one_bus_load(config, r, classic) for r in busload.RATES_HZ}
    assert loads[100.0] < busload.UTILISATION_LIMIT < loads[200.0]
    assert loads[1000.0] == pytest.approx(2 * loads[500.0], rel=0.05)   # heartbeats do not scale
    assert busload.buses_needed(config, 500.0, classic) == 4
    assert busload.buses_needed(config, 100.0, classic) == 1
    assert busload.buses_needed(config, 500.0, BUSES[2]) < 4           # CAN FD needs fewer


def test_the_configured_split_fits_at_the_default_rate(config):
    loads = busload.channel_loads(config)
    assert set(loads) == {"can0", "can1", "can2", "can3"}
    assert max(loads.values()) <= busload.UTILISATION_LIMIT
    assert min(loads.values()) > 0.6                                    # balanced


def test_main_prints_the_table(capsys):
    assert busload.main([]) == 0
    out = capsys.readouterr().out
    assert "500 Hz" in out and "needs 4 classic buses" in out
