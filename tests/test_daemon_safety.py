"""The daemon against hostile and failing surroundings, as real processes with real signals:
`ctl load` of files that are not trajectories, clients that flood, stall or never finish, a
command that times out while the loop stands still, a log writer killed with SIGKILL, and a bus
whose vendor library is missing.

Slow profile of test_daemon (10 ms period, generous supervision). The durations measured here
are bounds a stuck implementation can never meet (tens of seconds), never tight timings.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from test_daemon import (
    START_TIMEOUT,
    TRAJECTORIES,
    WAIT,
    DaemonProcess,
    NotifyListener,
    make_config,
    run_to_exit,
    set_key,
)

from rtcontrol.runtime.control_socket import MAX_PAYLOAD, load_request, request

pytestmark = pytest.mark.timeout(600)

GENEROUS_S = 30.0     # "refused within 1 s" on an idle machine; a blocked read never ends


def wait_up(d: DaemonProcess) -> dict:
    """The daemon answers `status` in IDLE (the socket exists before it is served)."""
    deadline = time.monotonic() + START_TIMEOUT
    while True:
        assert d.proc.poll() is None, d.stderr()
        assert time.monotonic() < deadline, "daemon did not come up:\n" + d.stderr()
        try:
            st = d.status()
            if st["state"] == "IDLE" and st["cycle"] > 5:
                return st
        except OSError:
            pass
        time.sleep(0.1)   # polling until it serves


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    work = tmp_path_factory.mktemp("safety")
    cfg = make_config(work / "cfg")
    notify = NotifyListener()
    d = DaemonProcess(cfg, work, notify)
    d.notify = notify
    d.cfg = cfg
    d.work = work
    try:
        wait_up(d)
        yield d
    finally:
        d.kill()
        notify.close()


def rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


def ctl(daemon, *args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "rtcontrol", "ctl", "--socket", str(daemon.socket_path),
                           *args], capture_output=True, text=True, timeout=timeout)


class StatusProbe:
    """Another operator asking `status` over and over while something hostile goes on."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.replies: list[dict] = []
        self.errors: list[str] = []
        self._quit = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._quit.is_set():
            try:
                reply = request(self.path, "status", timeout=WAIT)
                assert reply.startswith("ok "), reply
                self.replies.append(json.loads(reply[3:]))
            except (OSError, AssertionError) as exc:
                self.errors.append(repr(exc))
            self._quit.wait(0.05)

    def stop(self) -> None:
        self._quit.set()
        self.thread.join(WAIT)


# -- item 10: a timed-out command never runs later ------------------------------------------------

def test_commands_that_time_out_during_a_stall_are_cancelled_and_never_run(daemon):
    st = daemon.wait_status(lambda st: st["state"] in ("IDLE", "HOLDING"))
    if st["state"] == "HOLDING":
        assert daemon.ctl("disable").startswith("ok")
        daemon.wait_status(lambda st: st["state"] == "IDLE")
    assert daemon.ctl("debug-stall 8").startswith("ok")   # below the daemon's 10 s stall exit
    last = daemon.status()["cycle"]
    while True:                             # the status reply is served while the loop sleeps
        time.sleep(0.3)
        now = daemon.status()["cycle"]
        if now == last:
            break
        last = now
    replies: dict[str, str] = {}

    def send(name, fn):
        replies[name] = fn()

    # both would be accepted in IDLE; each waits 2 s for the loop, then must be withdrawn
    threads = [threading.Thread(target=send, args=("enable", lambda: daemon.ctl("enable"))),
               threading.Thread(target=send, args=("load", lambda: load_request(
                   daemon.socket_path, TRAJECTORIES / "paper_spiral_arc.toml", timeout=WAIT)))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(WAIT)
    for name, reply in replies.items():
        assert reply.startswith("error timeout") and "cancelled" in reply, (name, reply)
    assert len(replies) == 2
    st = daemon.wait_status(lambda st: st["cycle"] > last + 100, 60)   # the loop runs again
    assert st["state"] == "IDLE", st        # the enable never ran ...
    assert "OPERATION_ENABLED" not in st["drive_state"]
    assert st["loaded"] is False            # ... nor the load


# -- item 2: load reads the file in the client ----------------------------------------------------

def test_ctl_load_sends_the_text_and_an_old_style_path_is_refused(daemon):
    out = ctl(daemon, "load", str(TRAJECTORIES / "line_arc.toml"))
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("trajectory loaded")
    assert daemon.status()["loaded"] is True
    # an old client's `load PATH`: the daemon refuses to open anything, and says why
    secret = daemon.work / "not-for-the-daemon.toml"
    secret.write_text("this is not TOML [")
    reply = daemon.ctl(f"load {secret}")
    assert reply.startswith("error 'load PATH' is not accepted"), reply
    assert "TOML" not in reply and "not-for-the-daemon" not in reply   # it never read the file


def _hostile_files(tmp: Path) -> dict[str, tuple[Path, str]]:
    fifo = tmp / "fifo.toml"
    os.mkfifo(fifo)
    big = tmp / "big.toml"
    with big.open("wb") as f:
        f.truncate(10 * 1000 * 1000)          # 10 MB (sparse)
    binary = tmp / "binary.toml"
    binary.write_bytes(b"name = 'x'\n\x00\x01\x02" * 100)
    latin = tmp / "latin1.toml"
    latin.write_bytes("name = 'caf\u00e9'\n".encode("latin-1"))
    empty = tmp / "empty.toml"
    empty.write_text("  \n")
    return {"dev-zero": (Path("/dev/zero"), "device"), "fifo": (fifo, "FIFO"),
            "10MB": (big, "more than"), "binary": (binary, "binary"), "latin-1": (latin, "UTF-8"),
            "empty": (empty, "empty"), "directory": (tmp, "directory"),
            "missing": (tmp / "no-such.toml", "cannot open")}


def test_hostile_files_are_refused_by_the_client_quickly_with_one_line(daemon, tmp_path):
    files = _hostile_files(tmp_path)
    pid = daemon.proc.pid
    rss_before = rss_kb(pid)
    probe = StatusProbe(daemon.socket_path)
    # a writer holds the FIFO open without ever writing: a blocking read would wait for good
    holder = os.open(files["fifo"][0], os.O_RDWR | os.O_NONBLOCK)
    try:
        for name, (path, words) in files.items():
            t0 = time.monotonic()
            out = ctl(daemon, "load", str(path))
            took = time.monotonic() - t0
            assert out.returncode == 3, (name, out)     # ExitCode.CONFIG: input unusable
            lines = out.stderr.strip().splitlines()
            assert len(lines) == 1 and "Traceback" not in out.stderr, (name, out.stderr)
            assert words in lines[0] and str(path) in lines[0], (name, lines[0])
            assert took < GENEROUS_S, (name, took)
    finally:
        os.close(holder)
        probe.stop()
    assert not probe.errors, probe.errors[:3]
    assert len(probe.replies) >= 2
    assert probe.replies[-1]["cycle"] > probe.replies[0]["cycle"]   # the loop ran meanwhile
    assert rss_kb(pid) - rss_before < 64 * 1024                       # nothing was read into it
    assert daemon.status()["state"] == "IDLE"


def test_the_reader_itself_never_blocks_nor_reads_without_bound(tmp_path):
    """The client's reader in-process: each refusal comes back at once (a blocking FIFO open, or
    reading /dev/zero to the end, never would)."""
    from rtcontrol.runtime.control_socket import TextFileError, read_text_file

    files = _hostile_files(tmp_path)
    for name, (path, words) in files.items():
        t0 = time.monotonic()
        with pytest.raises(TextFileError, match=words):
            read_text_file(path)
        assert time.monotonic() - t0 < GENEROUS_S, name
    exact = tmp_path / "exact.toml"
    exact.write_bytes(b"#" * (MAX_PAYLOAD - 1) + b"\n")
    assert len(read_text_file(exact)[1]) == MAX_PAYLOAD     # the limit itself is accepted


def _raw(path: Path) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(WAIT)
    s.connect(str(path))
    return s


def _line(s: socket.socket) -> str:
    data = b""
    while b"\n" not in data:
        chunk = s.recv(4096)
        if not chunk:
            break
        data += chunk
    return data.split(b"\n", 1)[0].decode(errors="replace")


def test_hostile_clients_do_not_starve_the_others(daemon):
    pid = daemon.proc.pid
    rss_before = rss_kb(pid)
    probe = StatusProbe(daemon.socket_path)
    held: list[socket.socket] = []
    try:
        # a payload announced larger than the limit: refused before a byte of it is read
        s = _raw(daemon.socket_path)
        s.sendall(f"load-text {10 * MAX_PAYLOAD} huge.toml\n".encode())
        assert _line(s).startswith(f"error text longer than {MAX_PAYLOAD} bytes")
        s.close()
        # binary bytes as the text
        data = b"x = 1\n\x00\x00"
        s = _raw(daemon.socket_path)
        s.sendall(f"load-text {len(data)} bin.toml\n".encode() + data)
        assert "binary" in _line(s)
        s.close()
        # the old /dev/zero case from the daemon's side: a client that streams without end
        s = _raw(daemon.socket_path)
        s.settimeout(2.0)
        sent = 0
        try:
            while sent < 64 << 20:
                sent += s.send(b"\0" * 65536)
        except OSError:      # the daemon stopped reading and closed the connection
            pass
        s.close()
        # a text that never completes, and silent connections filling every slot
        s = _raw(daemon.socket_path)
        s.sendall(b"load-text 1000 slow.toml\nname = ")
        held.append(s)
        for _ in range(10):
            try:
                held.append(_raw(daemon.socket_path))
            except OSError:
                break
        # a newcomer is still served: the connection idle longest makes room
        deadline = time.monotonic() + GENEROUS_S
        while True:
            reply = request(daemon.socket_path, "status", timeout=WAIT)
            if reply.startswith("ok "):
                break
            assert time.monotonic() < deadline, reply
            time.sleep(0.5)
        # the other operator keeps being served while the slots are held (eviction makes room)
        seen = len(probe.replies)
        deadline = time.monotonic() + GENEROUS_S
        while len(probe.replies) < seen + 2:
            assert time.monotonic() < deadline, probe.errors[-3:]
            time.sleep(0.2)
        # the unfinished text ends with an error line (its deadline, or it made room), not a hang
        assert _line(held[0]).startswith("error ")
    finally:
        for s in held:
            s.close()
        probe.stop()
    replies = probe.replies
    assert len(replies) >= 2 and replies[-1]["cycle"] > replies[0]["cycle"]
    assert rss_kb(pid) - rss_before < 64 * 1024
    st = daemon.status()
    assert st["state"] == "IDLE" and st["reason"] == "NONE"


# -- item 8: a dead log writer is noticed and replaced --------------------------------------------

def _mcap_records(path: Path):
    from mcap.reader import make_reader

    topics: dict[str, list] = {}
    with path.open("rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            topics.setdefault(channel.topic, []).append(message)
    return topics


def test_sigkill_of_the_log_writer_is_reported_and_a_new_writer_takes_over(tmp_path):
    cfg = make_config(tmp_path / "cfg")
    notify = NotifyListener()
    d = DaemonProcess(cfg, tmp_path, notify)
    try:
        wait_up(d)
        assert d.ctl("enable").startswith("ok")
        st = d.wait_status(lambda st: st["state"] == "HOLDING" and st["cycle"] > 200, WAIT)
        writer = st["log_writer"]["pid"]
        first_file = st["log_file"]
        assert writer and st["log_writer"]["restarts"] == 0
        killed_at = st["cycle"]
        os.kill(writer, signal.SIGKILL)
        st = d.wait_status(lambda st: st["log_writer"]["restarts"] == 1
                           and st["log_writer"]["state"] == "running", 60)
        assert st["log_writer"]["pid"] != writer
        assert st["log_file"] != first_file and Path(st["log_file"]).exists()
        assert "SIGKILL" in st["log_writer"]["problem"]
        assert st["state"] == "HOLDING"                   # the loop ran on
        notify.wait_for(lambda m: "log writer" in m.get("STATUS", ""), WAIT)
        after = st["cycle"]
        d.wait_status(lambda st: st["cycle"] > after + 200, WAIT)   # > 2 chunks into the new file
        d.proc.send_signal(signal.SIGTERM)
        assert d.wait(120) == 0
        err = d.stderr()
    finally:
        d.kill()
        notify.close()
    assert "SIGKILL" in err and "starting a new writer" in err            # the journal
    shutdown = [ln for ln in err.splitlines() if "shutdown: log:" in ln]
    assert len(shutdown) == 1 and "replaced 1 time" in shutdown[0], err   # what was lost
    files = sorted(Path(d.log_dir).glob("*.mcap"))
    assert [str(f) for f in files][0] == first_file and len(files) == 2
    new = _mcap_records(files[1])
    events = [json.loads(m.data) for m in new["/events"]]
    assert any("log writer restarted" in e["message"] and "SIGKILL" in e["message"] for e in events)
    snap = new["/snapshot"]
    assert len(snap) == 1 and snap[0].sequence <= killed_at + 1000
    # the two files together: cycles continue, with at most the counted loss in between
    from rtcontrol.runtime.replay import read_log

    old_cycles = read_log(files[0]).records["cycle"]
    new_cycles = read_log(files[1]).records["cycle"]
    assert new_cycles[0] > old_cycles[-1] if len(old_cycles) else True
    assert list(new_cycles) == list(range(int(new_cycles[0]), int(new_cycles[-1]) + 1))


# -- item 3: a bus python-can cannot open ---------------------------------------------------------

@pytest.mark.parametrize("interface", ["kvaser", "neovi", "pcan", "nosuch"])
def test_bus_that_python_can_cannot_load_gives_exit_4_and_one_line(tmp_path, interface):
    cfg = make_config(tmp_path / "cfg")
    set_key(cfg / "bus.toml", "interface", f'"{interface}"')
    set_key(cfg / "bus.toml", "channel", '"0"')
    code, err = run_to_exit(cfg, tmp_path, emulator=False)
    assert code == 4, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert "bus error" in lines[0] and interface in lines[0]
