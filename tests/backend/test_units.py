"""The service's parts on their own (no server): settings, lease, telemetry fan-out, job store,
recording repair."""

from __future__ import annotations

import asyncio
import json
import os
import time
from pathlib import Path

import pytest

from backend.auth import LeaseError, LeaseManager, bearer_token, load_or_create_token
from backend.config import Settings
from backend.jobs.model import JobState
from backend.jobs.store import JobStore
from backend.recording import McapFile, is_complete, read_messages, repair


# ----------------------------------------------------------------------------- settings
def test_settings_from_toml_then_env_then_flags(tmp_path, monkeypatch):
    cfg = tmp_path / "csr.toml"
    cfg.write_text('port = 8100\nsim_seed = 3\ntelemetry_rate_hz = 20.0\ndata_dir = "/tmp/x"\n')
    monkeypatch.setenv("CSR_CONFIG", str(cfg))
    monkeypatch.setenv("CSR_SIM_SEED", "5")
    s = Settings(telemetry_rate_hz=25.0)
    assert s.port == 8100 and s.sim_seed == 5 and s.telemetry_rate_hz == 25.0
    assert s.data_dir == Path("/tmp/x") and s.config_file == cfg
    assert s.host == "127.0.0.1" and s.is_loopback


def test_settings_refuse_bad_values(tmp_path, monkeypatch):
    monkeypatch.delenv("CSR_CONFIG", raising=False)
    cfg = tmp_path / "bad.toml"
    cfg.write_text("prot = 1\n")
    with pytest.raises(ValueError, match="prot"):
        Settings(config_file=cfg)
    with pytest.raises(ValueError, match="telemetry_rate_hz"):
        Settings(loop_rate_hz=100.0, telemetry_rate_hz=200.0)
    with pytest.raises(ValueError, match="gain preset"):
        Settings(gains="fast")
    with pytest.raises(FileNotFoundError):
        Settings(config_file=tmp_path / "missing.toml")


def test_non_loopback_bind_needs_a_configured_token(monkeypatch):
    monkeypatch.delenv("CSR_TOKEN", raising=False)
    with pytest.raises(ValueError, match="requires an operator token"):
        Settings(host="0.0.0.0").check_safe_to_serve()
    Settings(host="0.0.0.0", token="s3cret-token-of-24-chars").check_safe_to_serve()
    Settings(host="localhost").check_safe_to_serve()
    Settings(host="::1").check_safe_to_serve()


# ----------------------------------------------------------------------------- auth
def test_token_generated_once_and_kept(tmp_path):
    path = tmp_path / "token"
    token, generated = load_or_create_token(None, path)
    assert generated and len(token) >= 24 and oct(os.stat(path).st_mode & 0o777) == "0o600"
    assert load_or_create_token(None, path) == (token, False)
    assert load_or_create_token("configured", path) == ("configured", False)
    assert bearer_token(f"Bearer {token}") == token and bearer_token("Basic abc") is None


def test_one_lease_at_a_time_takeover_is_explicit():
    events = []
    leases = LeaseManager(on_change=lambda kind, new, old: events.append(
        (kind, new and new.operator, old and old.operator)))
    with pytest.raises(LeaseError, match="take it with"):
        leases.check(None)
    ana = leases.acquire("ana")
    assert leases.acquire("ana", lease_id=ana.lease_id).lease_id == ana.lease_id   # renewing keeps the id
    with pytest.raises(LeaseError, match="'ana'") as info:
        leases.acquire("ben")
    assert info.value.holder.operator == "ana"
    ben = leases.acquire("ben", takeover=True)
    with pytest.raises(LeaseError, match="'ben'"):
        leases.check(ana.lease_id)
    assert leases.check(ben.lease_id).operator == "ben"
    leases.release(ben.lease_id)
    assert leases.holder is None
    assert events == [("taken", "ana", None), ("takeover", "ben", "ana"), ("released", None, "ben")]


def test_a_lease_id_is_a_bearer_secret_the_holders_name_proves_nothing():
    leases = LeaseManager()
    ana = leases.acquire("ana")
    with pytest.raises(LeaseError, match="held by 'ana'"):
        leases.acquire("ana")                                          # the name alone: refused
    with pytest.raises(LeaseError, match="held by 'ana'"):
        leases.acquire("ana", lease_id="guessed")
    assert leases.holder.lease_id == ana.lease_id                      # nothing changed hands
    taken = leases.acquire("ana", takeover=True)                       # explicit, and a new id
    assert taken.lease_id != ana.lease_id


def test_lease_lapses_when_unused():
    leases = LeaseManager(timeout=0.01)
    lease = leases.acquire("ana")
    import time

    time.sleep(0.03)
    assert leases.holder is None
    with pytest.raises(LeaseError):
        leases.check(lease.lease_id)


# ----------------------------------------------------------------------------- telemetry
class _Snap:
    def __init__(self, tick):
        self.tick = tick
        self.state = "running"


def test_slow_clients_drop_frames_and_never_block(monkeypatch):
    import backend.telemetry as telemetry

    monkeypatch.setattr(telemetry, "snapshot_json",
                        lambda snap, wall, params=None, tension_window=None, sent_time=None: b'{"tick":%d}' % snap.tick)

    async def scenario():
        hub = telemetry.TelemetryHub(loop_rate_hz=500.0, telemetry_rate_hz=500.0)
        hub.attach(asyncio.get_running_loop())
        fast, slow = hub.add_client(None), hub.add_client(None)
        got = []
        for tick in range(1, 51):
            hub.on_tick(_Snap(tick))                          # what the loop thread does
            await asyncio.sleep(0)                            # let _publish run
            got.append(json.loads(await asyncio.wait_for(hub.next_frame(fast), 5.0))["tick"])
        last = json.loads(await asyncio.wait_for(hub.next_frame(slow), 5.0))["tick"]  # the slow one reads once, at the end
        return got, last, slow

    got, last, slow = asyncio.run(scenario())
    assert got == list(range(1, 51))
    assert last == 50 and slow.dropped == 49


def test_shutting_the_telemetry_down_from_another_thread_ends_every_stream_at_once():
    import threading

    import backend.telemetry as telemetry

    async def scenario():
        hub = telemetry.TelemetryHub(loop_rate_hz=500.0, telemetry_rate_hz=50.0)
        hub.attach(asyncio.get_running_loop())
        clients = [hub.add_client(None) for _ in range(3)]
        # the service's shut-down runs in a worker thread while the asyncio loop idles
        threading.Timer(0.1, hub.detach).start()
        t0 = time.monotonic()
        ended = await asyncio.wait_for(asyncio.gather(*(hub.next_frame(c) for c in clients)), 5.0)
        return ended, time.monotonic() - t0, hub.attached

    ended, took, attached = asyncio.run(scenario())
    assert ended == [None, None, None] and not attached
    assert took < 1.0, took          # woken by the detach itself, not by whatever next wakes the loop


# ----------------------------------------------------------------------------- job store
def test_jobs_survive_a_restart_and_running_ones_fail(tmp_path):
    db = tmp_path / "jobs.sqlite"
    store = JobStore(db)
    a = store.create("move_to", {"angles": [[0.0, 0.0]] * 6}, "ana")
    b = store.create("move_to", {}, "ana")
    c = store.create("move_to", {}, "ana")
    store.update(a.id, state=JobState.RUNNING, progress=0.4)
    store.update(c.id, state=JobState.SUCCEEDED, result={"ok": 1.5})
    store.close()
    store = JobStore(db)
    assert store.get(a.id).state is JobState.FAILED and "restarted" in store.get(a.id).error
    assert store.get(b.id).state is JobState.CANCELLED
    assert store.get(c.id).result == {"ok": 1.5} and store.get(a.id).params == {"angles": [[0.0, 0.0]] * 6}
    assert [j.id for j in store.list()] == [c.id, b.id, a.id]
    assert [j.id for j in store.list(state=JobState.FAILED)] == [a.id]
    store.close()


# ----------------------------------------------------------------------------- recordings
def test_a_cut_recording_reads_up_to_its_last_flush_and_repairs(tmp_path):
    path = tmp_path / "r.mcap"
    rec = McapFile(path, {"kind": "test"})
    for i in range(50):
        rec.write("/csr/events", i, json.dumps({"kind": "x", "message": str(i)}).encode())
        if i == 29:
            rec._writer.flush()
    # simulate a SIGKILL: the process vanishes, nothing after the last flush reaches the file
    rec._file.close()
    size = path.stat().st_size
    assert is_complete(path, verify=True)            # each checkpoint leaves a complete file behind
    assert [m[2]["message"] for m in read_messages(path)] == [str(i) for i in range(30)]
    with open(path, "ab") as f:                               # and a torn record at the end
        f.write(b"\x05\x10\x00\x00")
    assert len(list(read_messages(path))) == 30
    assert repair(path) == 30 and is_complete(path)
    assert len(list(read_messages(path))) == 30 and path.stat().st_size > size // 2


# ----------------------------------------------------------------------------- hardening
def test_blank_or_spaced_tokens_are_refused_and_a_remote_bind_needs_a_long_one(monkeypatch):
    monkeypatch.delenv("CSR_TOKEN", raising=False)
    for bad in ("", "   ", "\t", "two words", "line\nbreak"):
        with pytest.raises(ValueError, match="operator token"):
            Settings(token=bad)
    with pytest.raises(ValueError, match="shorter than 16"):
        Settings(host="0.0.0.0", token="short-token").check_safe_to_serve()
    Settings(host="127.0.0.1", token="t").check_safe_to_serve()        # loopback: any usable token


def test_host_policy_allows_own_names_and_ip_literals_only():
    from backend.api.guard import HostPolicy

    policy = HostPolicy(["robot.lab"], loopback_only=True)
    for host in ("127.0.0.1:8000", "localhost", "LOCALHOST:1", "[::1]:8000", "10.0.0.7:8000", "robot.lab:8000"):
        assert policy.host_allowed(host), host
    for host in ("evil.example", "evil.example:8000", "127.0.0.1.evil.example", "", None, "a b", "x:notaport",
                 "user@127.0.0.1"):
        assert not policy.host_allowed(host), host
    ok = "127.0.0.1:8000"
    assert policy.origin_allowed(None, ok)                               # not a browser
    assert policy.origin_allowed("http://127.0.0.1:8000", ok)
    assert policy.origin_allowed("http://localhost:9999", ok)            # loopback page, loopback server
    for origin in ("http://127.0.0.1:8000.evil.example", "http://evil.example", "null", "file://",
                   "http://127.0.0.1:8000/path", "ftp://127.0.0.1:8000"):
        assert not policy.origin_allowed(origin, ok), origin
    remote = HostPolicy(["robot.lab"], ["https://proxy.lab"], loopback_only=False)
    assert remote.origin_allowed("http://robot.lab:8000", "robot.lab:8000")
    assert remote.origin_allowed("https://proxy.lab", "robot.lab:8000")
    assert not remote.origin_allowed("http://localhost:8000", "robot.lab:8000")   # not when listening beyond


def test_strict_json_names_the_field_of_a_non_finite_number():
    from fastapi import HTTPException

    from backend.api.guard import brief_errors, parse_json_strict

    assert parse_json_strict(b'{"a": [1, 2.5e3, -0.0]}') == {"a": [1, 2500.0, -0.0]}
    for text, loc in (('{"a": NaN}', ["body", "a"]), ('[0, {"b": [Infinity]}]', ["body", 1, "b", 0]),
                      ('{"t": -Infinity}', ["body", "t"]), ('{"x": 1e999}', ["body", "x"]), ('{"x": {', ["body"])):
        with pytest.raises(HTTPException) as info:
            parse_json_strict(text)
        assert info.value.status_code == 422 and info.value.detail[0]["loc"] == loc, (text, info.value.detail)
    errors = [{"loc": ("body", "angles"), "msg": "too long", "type": "too_long", "input": list(range(10**6))}] * 30
    brief = brief_errors(errors)
    assert len(brief) == 11 and brief[0]["input"] == "a list of 1000000 items" and "20 more" in brief[-1]["msg"]
    assert brief_errors([{"loc": ("body",), "msg": "m", "type": "t", "input": float("nan")}])[0]["input"] == "nan"
