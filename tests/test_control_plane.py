"""The control socket in a process of its own (rtcontrol/runtime/control_plane.py).

Unit level: the shared-memory snapshot (a seqlock with a checksum) returns exactly what was
published, never a torn copy, and refuses what does not fit; the server answers published
commands without its worker. Process level, with the real daemon (`rtcontrol run --emulator`) and
real signals: the socket is served by another process than the daemon's, answers from the
snapshot and forwards commands; a killed control-plane process is replaced on the same socket;
one that keeps dying makes the daemon stop the robot and exit 1; a killed daemon takes its
control-plane process with it.
"""

from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import threading
import time
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_daemon import START_TIMEOUT, WAIT, DaemonProcess, make_config  # noqa: I001

from rtcontrol.runtime import control_plane
from rtcontrol.runtime.control_plane import MAX_RESTARTS, ControlPlane, _published
from rtcontrol.runtime.control_socket import ControlServer, request
from rtcontrol.runtime.snapshot import SharedSnapshot, SnapshotError

pytestmark = pytest.mark.timeout(600)


# -- the snapshot --------------------------------------------------------------------------------

@settings(max_examples=60, deadline=None)
@given(st.lists(st.binary(max_size=5000), min_size=1, max_size=5))
def test_snapshot_reader_gets_the_last_publication(blobs):
    snap = SharedSnapshot.create(capacity=8192)
    reader = SharedSnapshot.attach(os.dup(snap.fd))
    try:
        assert reader.read() is None            # nothing published yet
        for blob in blobs:
            snap.publish(blob)
            assert reader.read() == blob
        assert reader.sequence() == 2 * len(blobs)   # even: no write under way
    finally:
        reader.close()
        snap.close()


def test_snapshot_refuses_oversize_and_a_reader_cannot_write():
    snap = SharedSnapshot.create(capacity=100)
    reader = SharedSnapshot.attach(os.dup(snap.fd))
    try:
        with pytest.raises(SnapshotError):
            snap.publish(b"x" * 101)
        with pytest.raises(SnapshotError):
            reader.publish(b"x")
    finally:
        reader.close()
        snap.close()


def test_snapshot_never_returns_a_torn_or_half_written_copy():
    snap = SharedSnapshot.create(capacity=1024)
    reader = SharedSnapshot.attach(os.dup(snap.fd))
    raw = SharedSnapshot.attach(os.dup(snap.fd))
    try:
        snap.publish(b"a" * 100)
        assert reader.read() == b"a" * 100
        # a writer that died half-way: odd sequence number
        struct.pack_into("<Q", snap._mm, 0, 3)
        with pytest.raises(SnapshotError):
            reader.read(timeout_s=0.01)
        # an even sequence number but data that does not match its checksum (a torn copy)
        struct.pack_into("<Q", snap._mm, 0, 4)
        snap._mm[16:20] = b"bbbb"
        with pytest.raises(SnapshotError):
            raw.read(timeout_s=0.01)
    finally:
        raw.close()
        reader.close()
        snap.close()


def test_a_publisher_stuck_in_mid_write_leaves_the_last_consistent_answer():
    """The daemon's publisher preempted between its two sequence writes (seen at load 7): a
    status request is answered from the last consistent snapshot, or forwarded (None) before the
    first, never with an error; the next publication is read as soon as it is complete."""
    snap = SharedSnapshot.create(capacity=4096)
    reader = SharedSnapshot.attach(os.dup(snap.fd))
    try:
        answer = _published(reader)
        struct.pack_into("<Q", snap._mm, 0, 1)            # the first publication, stuck
        assert answer("status", "") is None
        snap._seq = 0
        snap.publish(json.dumps({"status": "ok one"}).encode())
        assert answer("status", "") == "ok one"
        struct.pack_into("<Q", snap._mm, 0, snap._seq + 1)   # the next one, stuck
        assert answer("status", "") == "ok one"
        snap.publish(json.dumps({"status": "ok two"}).encode())
        assert answer("status", "") == "ok two"
    finally:
        reader.close()
        snap.close()


_json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2**53, 2**53) | st.text(max_size=20)
    | st.floats(allow_nan=False, allow_infinity=False),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12)
_parts = st.dictionaries(st.text(min_size=1, max_size=8), _json_values, max_size=6)


@settings(max_examples=80, deadline=None)
@given(fast=_parts, slow=_parts, help_text=st.text(max_size=40))
def test_a_status_in_two_parts_reads_back_as_one_merged_reply(fast, slow, help_text):
    """The publisher splices the daemon's part (serialised once per SLOW_PUBLISH_S) beside the
    loop's; the reader's reply equals one JSON object of both, the slow part's keys last, as a
    dict merge computes it; a string reply passes through as it is."""
    snap = SharedSnapshot.create(capacity=1 << 16)
    reader = SharedSnapshot.attach(os.dup(snap.fd))
    try:
        enc = control_plane._dumps
        snap.publish(control_plane.compose_publication(
            {"status": enc(fast)}, {"status": enc(slow), "help": enc("ok " + help_text)}))
        answer = _published(reader)
        reply = answer("status", "")
        assert reply is not None and reply.startswith("ok ")
        assert json.loads(reply[3:]) == {**fast, **slow}
        assert list(json.loads(reply[3:])) == list({**fast, **slow})
        assert answer("help", "") == "ok " + help_text
        assert answer("status", "x") is None          # with an argument: forwarded
        assert answer("nothing", "") is None
    finally:
        reader.close()
        snap.close()


def test_the_daemons_part_is_rebuilt_seldom_and_the_loops_every_time(monkeypatch):
    """publish(everything=False) (the publication thread) builds the slow part once per
    SLOW_PUBLISH_S, the fast part every time; publish() (after a command) builds both."""
    now = [1000.0]
    monkeypatch.setattr(control_plane.time, "monotonic", lambda: now[0])
    calls = {"slow": 0, "fast": 0}

    def slow():
        calls["slow"] += 1
        return {"status": {"pid": calls["slow"]}, "help": "ok help"}

    def fast():
        calls["fast"] += 1
        return {"status": {"cycle": calls["fast"]}}

    plane = ControlPlane("/nonexistent/ctl.sock", 0o600, lambda c, a: "", lambda c, n, t: "", slow,
                         publish_fast=fast)
    plane.snapshot = SharedSnapshot.create(capacity=4096)
    reader = SharedSnapshot.attach(os.dup(plane.snapshot.fd))
    answer = _published(reader)
    try:
        plane.publish(everything=False)
        for _ in range(3):
            now[0] += control_plane.SLOW_PUBLISH_S / 4
            plane.publish(everything=False)
        assert calls == {"slow": 1, "fast": 4}
        assert json.loads(answer("status", "")[3:]) == {"cycle": 4, "pid": 1}
        now[0] += control_plane.SLOW_PUBLISH_S
        plane.publish(everything=False)
        assert calls == {"slow": 2, "fast": 5}
        plane.publish()                                   # after a forwarded command
        assert calls == {"slow": 3, "fast": 6}
        assert json.loads(answer("status", "")[3:]) == {"cycle": 6, "pid": 3}
    finally:
        reader.close()
        plane.snapshot.close()


def test_snapshot_under_concurrent_writes_reads_only_published_values():
    """A writer thread publishes distinct patterns as fast as it can; every copy a reader gets
    is one of them, whole (each pattern is one repeated byte of a length derived from it)."""
    snap = SharedSnapshot.create(capacity=4096)
    reader = SharedSnapshot.attach(os.dup(snap.fd))
    stop = threading.Event()

    def write():
        i = 0
        while not stop.is_set():
            b = i % 251
            snap.publish(bytes([b]) * (100 + 13 * b))
            i += 1

    snap.publish(b"\x00" * 100)
    t = threading.Thread(target=write)
    t.start()
    try:
        for _ in range(3000):
            data = reader.read(timeout_s=5.0)
            assert data is not None
            b = data[0]
            assert data == bytes([b]) * (100 + 13 * b)
    finally:
        stop.set()
        t.join()
        reader.close()
        snap.close()


# -- the server's inline answers -----------------------------------------------------------------

def test_answer_inline_replies_without_the_worker_and_defers_the_rest(tmp_path):
    seen = []

    def handler(command, argument):
        seen.append((command, argument, threading.current_thread().name))
        return f"ok ran {command}"

    published = {"status": "ok from the snapshot"}
    server = ControlServer(tmp_path / "s.sock", handler, rate=None, inline=frozenset(),
                           answer_inline=lambda c, a: None if a else published.get(c))
    server.start()
    try:
        assert request(tmp_path / "s.sock", "status") == "ok from the snapshot"
        assert request(tmp_path / "s.sock", "status now") == "ok ran status"
        assert request(tmp_path / "s.sock", "enable") == "ok ran enable"
    finally:
        server.close()
    assert seen == [("status", "now", "control-worker"), ("enable", "", "control-worker")]


# -- the daemon ----------------------------------------------------------------------------------

def _start(tmp_path: Path) -> DaemonProcess:
    cfg = make_config(tmp_path / "cfg")
    d = DaemonProcess(cfg, tmp_path, None)
    deadline = time.monotonic() + START_TIMEOUT
    while True:
        try:
            if d.status()["cycle"] > 5:
                return d
        except (OSError, AssertionError):
            pass
        if d.proc.poll() is not None or time.monotonic() > deadline:
            d.kill()
            raise AssertionError(f"the daemon did not come up:\n{d.stderr()}")
        time.sleep(0.2)   # polling for the daemon to come up


def _gone(pid: int, timeout: float = WAIT) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            return True
        if state == "Z":          # exited, not yet reaped by its (dying) parent
            return True
        time.sleep(0.05)          # polling the process table
    return False


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _new_plane(d: DaemonProcess, old_pid: int) -> dict:
    return d.wait_status(lambda s: s["control_plane"]["pid"] not in (None, old_pid), timeout=WAIT)


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    d = _start(tmp_path_factory.mktemp("plane"))
    yield d
    d.kill()


def test_the_socket_is_served_by_a_process_of_its_own(daemon):
    st = daemon.status()
    plane = st["control_plane"]
    assert plane["mode"] == "process"
    assert plane["pid"] != daemon.proc.pid and plane["pid"] != os.getpid()
    assert "rtcontrol.runtime.control_plane" in _cmdline(plane["pid"])
    # its parent is the daemon
    ppid = int(Path(f"/proc/{plane['pid']}/stat").read_text().rsplit(")", 1)[1].split()[1])
    assert ppid == daemon.proc.pid
    # status comes from the snapshot, commands reach the loop
    assert st["state"] == "IDLE" and st["pid"] == daemon.proc.pid
    assert daemon.ctl("status now") == "error 'status' takes no argument"
    assert daemon.ctl("help").startswith("ok status")
    assert daemon.ctl("bogus").startswith("error unknown command")
    assert daemon.ctl("enable").startswith("ok")
    held = daemon.wait_status(lambda s: s["state"] == "HOLDING")
    assert held["reason"] == "NONE"


def test_a_killed_control_plane_is_replaced_on_the_same_socket(daemon):
    before = daemon.status()
    pid = before["control_plane"]["pid"]
    os.kill(pid, signal.SIGKILL)
    assert _gone(pid)
    after = _new_plane(daemon, pid)
    assert after["control_plane"]["restarts"] == before["control_plane"]["restarts"] + 1
    # the robot did not notice: still holding, cycles going on, commands still reach it
    assert after["state"] == "HOLDING" and after["reason"] == "NONE"
    assert after["cycle"] > before["cycle"]
    assert daemon.ctl("disable").startswith("ok")
    daemon.wait_status(lambda s: s["state"] == "IDLE")
    assert "control socket process ended" in daemon.stderr()


def test_sigterm_ends_the_control_plane_with_the_daemon(daemon):
    pid = daemon.status()["control_plane"]["pid"]
    daemon.proc.send_signal(signal.SIGTERM)
    assert daemon.wait(120) == 0, daemon.stderr()
    assert _gone(pid)
    assert not daemon.socket_path.exists()


def test_a_killed_daemon_leaves_no_control_plane_behind(tmp_path):
    d = _start(tmp_path)
    try:
        pid = d.status()["control_plane"]["pid"]
        os.kill(d.proc.pid, signal.SIGKILL)
        d.proc.wait(30)
        assert _gone(pid), f"control-plane process {pid} outlived the daemon: {_cmdline(pid)}"
    finally:
        d.kill()


def test_a_control_plane_that_keeps_dying_stops_the_robot(tmp_path):
    d = _start(tmp_path)
    try:
        assert d.ctl("enable").startswith("ok")
        d.wait_status(lambda s: s["state"] == "HOLDING")
        for _ in range(MAX_RESTARTS):
            pid = d.status()["control_plane"]["pid"]
            os.kill(pid, signal.SIGKILL)
            _new_plane(d, pid)
        os.kill(d.status()["control_plane"]["pid"], signal.SIGKILL)
        code = d.wait(120)
        err = d.stderr()
        assert code == 1, err
        assert "keeps ending: stopping the robot" in err
        assert "drives disabled, log closed" in err
        logs = list(d.log_dir.glob("*.mcap"))
        assert logs
        from rtcontrol.runtime.replay import read_log

        log = read_log(sorted(logs)[-1])
        assert log.complete
        assert int(log.records["state"][-1]) != 2, "still holding at the end of the log"
    finally:
        d.kill()


def test_bench_variant_thread_still_serves_in_process(tmp_path):
    """The in-process server (CONTROL_PLANE = "thread") stays usable: the benchmark compares."""
    import sys

    cfg = make_config(tmp_path / "cfg")
    code = ("import sys; import rtcontrol.daemon as d; d.CONTROL_PLANE = 'thread'; "
            "from rtcontrol.cli import main; sys.exit(main(sys.argv[1:]))")
    sock = tmp_path / "ctl.sock"
    err = (tmp_path / "err").open("wb")
    proc = subprocess.Popen([sys.executable, "-c", code, "run", "--config", str(cfg), "--emulator",
                             "--log-dir", str(tmp_path / "logs"), "--socket", str(sock)],
                            stdout=err, stderr=err, stdin=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + START_TIMEOUT
        while True:
            try:
                st = json.loads(request(sock, "status", timeout=WAIT)[3:])
                break
            except OSError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise
                time.sleep(0.2)   # polling for the daemon to come up
        assert st["control_plane"] == {"mode": "thread", "pid": proc.pid, "restarts": 0}
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(120) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        err.close()
