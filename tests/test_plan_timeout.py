"""A plan that runs past the planner's time limit is refused in one line, its worker is replaced,
and the next load plans normally (a valid but enormous trajectory cannot hold up the next load)."""

from __future__ import annotations

from pathlib import Path

from test_integration import APP

from rtcontrol.checker import PlanRequest, TrajectoryChecker

TS = 0.002
SHORT = (Path(__file__).resolve().parent / "data" / "short_line.toml").read_text()
# valid, inside the workspace, but 500 s long: minutes of planning and checking at 2 ms
SLOW = """name = "slow line"
start = [0.0, 0.0, 0.0]
v_max = 0.0001
[[segments]]
type = "line"
to = [0.02, 0.0]
"""


def test_a_plan_past_the_limit_is_refused_and_its_worker_replaced():
    checker = TrajectoryChecker(APP.robot, plan_timeout_s=1.0)
    try:
        checker.warm_up()
        first = checker.plan(PlanRequest("text", TS, SHORT, "short_line.toml"))
        assert first.traj is not None and not first.failure
        slow = checker.plan(PlanRequest("text", TS, SLOW, "slow.toml"))
        assert slow.traj is None and slow.error is None
        assert slow.failure.startswith("planning stopped: it took longer than 1 s")
        assert "\n" not in slow.failure
        assert checker.timeouts == 1 and checker.restarts == 1
        again = checker.plan(PlanRequest("text", TS, SHORT, "short_line.toml"))
        assert again.traj is not None and not again.failure
        assert again.pid not in (0, first.pid)     # a new worker planned it
        assert checker.in_process is False          # no fallback to the controller process
    finally:
        checker.close()


def test_the_default_limit_answers_before_the_control_link_gives_up():
    from rtcontrol.checker import PLAN_TIMEOUT_S
    from rtcontrol.runtime.control_plane import LINK_TIMEOUT_S

    assert PLAN_TIMEOUT_S < LINK_TIMEOUT_S


def test_ctl_waits_past_the_daemons_own_limits_and_says_what_a_timeout_means(tmp_path, capsys):
    """`ctl load`/`move` wait longer than the planner's limit and the control link's, so their
    reply is the daemon's verdict; a client that still times out says the command may apply."""
    import socket
    import threading

    from rtcontrol.checker import PLAN_TIMEOUT_S
    from rtcontrol.cli import main
    from rtcontrol.commands.ctl import DEFAULT_TIMEOUT_S, PLANNING_TIMEOUT_S
    from rtcontrol.exitcodes import ExitCode
    from rtcontrol.runtime.control_plane import LINK_TIMEOUT_S

    assert PLAN_TIMEOUT_S < LINK_TIMEOUT_S < PLANNING_TIMEOUT_S
    assert DEFAULT_TIMEOUT_S < PLANNING_TIMEOUT_S
    path = tmp_path / "silent.sock"
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    server.bind(str(path))
    server.listen(1)
    held: list[socket.socket] = []

    def accept() -> None:                 # a daemon that takes the request and never answers
        conn, _ = server.accept()
        held.append(conn)

    t = threading.Thread(target=accept, daemon=True)
    t.start()
    try:
        code = main(["ctl", "--socket", str(path), "--timeout", "0.3", "stop"])
    finally:
        t.join(5)
        for c in held:
            c.close()
        server.close()
    err = capsys.readouterr().err
    assert code == ExitCode.UNREACHABLE
    assert "no reply" in err and "may still carry the command out" in err
