"""A control channel that stays up: a hostile message and idle connections do not take the
operator's abort away; a stale socket does not hide the live run; a socket folder planted by
someone else does not deny `vdlm-hil ctl`; the source of a command is the peer's credentials; a
channel that dies is said and, by default, stops the run with the valve safe."""

import json
import os
import pwd
import shutil
import socket
import stat
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from vdlm_hil.operator.channel import (ControlServer, MAX_MESSAGE_BYTES, live_runs, private_folder, remove_stale,
                                       send)
from vdlm_hil.operator.control import OperatorControl
from vdlm_hil.run.samples import EventLog

LONG = """
[campaign]
name = "channel"
[controller]
kp_per_m = 49.29
ki_per_m_s = 1446.0
[[step]]
name = "long hold"
speed_rpm = 40.0
delta_p_pa = 5e6
displacement = 1.0
duration_s = {duration}
{extra}
"""
HOSTILE = b"[" * 2000 + b"]" * 2000 + b"\n"  # 4001 bytes, 2000 deep: RecursionError in json.loads


@pytest.fixture
def runtime():
    """A private XDG_RUNTIME_DIR in /tmp (a Unix socket's path has 107 bytes at most)."""
    path = Path(tempfile.mkdtemp(prefix="vh-", dir="/tmp"))
    yield path
    shutil.rmtree(path, ignore_errors=True)


def start_run(tmp_path, runtime, duration=300.0, extra=""):
    path = tmp_path / "long.toml"
    path.write_text(LONG.format(duration=duration, extra=extra))
    env = {**os.environ, "XDG_RUNTIME_DIR": str(runtime)}
    proc = subprocess.Popen([sys.executable, "-m", "vdlm_hil.cli", "run", str(path), "--out", str(tmp_path / "logs"),
                             "--quiet"], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return proc, env


def wait_for_socket(folder, proc, known=()):
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        mine = [p for p in folder.glob("*/*.sock") if p not in known] + [p for p in folder.glob("*.sock") if p not in known]
        if mine:
            return mine[0]
        time.sleep(0.05)
    raise AssertionError(f"no control socket: {proc.communicate(timeout=30) if proc.poll() is not None else 'run alive'}")


def ctl(env, *args):
    start = time.monotonic()
    done = subprocess.run([sys.executable, "-m", "vdlm_hil.cli", "ctl", *args], env=env, capture_output=True, text=True,
                          timeout=60)
    return done, time.monotonic() - start


def exchange(path, data: bytes) -> dict:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(5.0)
        s.connect(str(path))
        s.sendall(data)
        return json.loads(s.makefile().readline())


def finished(proc, tmp_path):
    stdout, stderr = proc.communicate(timeout=120)
    run_dir = next((tmp_path / "logs").iterdir())
    return proc.returncode, json.loads((run_dir / "summary.json").read_text()), stderr, run_dir


def test_a_hostile_message_and_idle_connections_leave_the_abort_working(tmp_path, runtime):
    proc, env = start_run(tmp_path, runtime)
    idle = []
    try:
        sock = wait_for_socket(runtime / "vdlm-hil", proc)
        answer = exchange(sock, HOSTILE)
        assert answer["ok"] is False and "not a command" in answer["message"]
        assert exchange(sock, b"x" * (MAX_MESSAGE_BYTES + 10))["ok"] is False  # too long: answered, not fatal
        assert exchange(sock, b'{"action": ["pause"]}\n')["ok"] is False
        for _ in range(6):  # connections that never send a word (each held the old server for 5 s)
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.connect(str(sock))
            idle.append(s)
        done, took = ctl(env, "abort", "--reason", "hostile test: the abort still arrives")
        assert done.returncode == 0, done.stderr
        assert took < 5.0  # within ctl's own timeout, idle connections or not (the interpreter's start included)
        code, summary, stderr, _ = finished(proc, tmp_path)
    finally:
        for s in idle:
            s.close()
        proc.kill()
    assert code == 3, stderr
    assert summary["stop_reason"] == "operator abort: hostile test: the abort still arrives"
    (abort,) = [e for e in summary["events"] if e["kind"] == "operator" and e["action"] == "abort"]
    assert abort["channel"].startswith("ctl pid ")


def test_a_stale_socket_does_not_hide_the_live_run(tmp_path, runtime):
    """A run killed while another runs leaves its socket: the unnamed ctl reaches the live one
    (it said "2 runs … name one"); `vdlm-hil recover` removes the dead one's socket."""
    proc, env = start_run(tmp_path, runtime)
    try:
        folder = runtime / "vdlm-hil"
        live = wait_for_socket(folder, proc)
        stale_path = folder / f"{live.stem}-2.sock"  # a run of the same id, killed: its file stays, nobody listens
        stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        stale.bind(str(stale_path))
        stale.close()
        assert live_runs(folder) == ([live.stem], [stale_path])
        paused, _ = ctl(env, "pause")
        assert paused.returncode == 0 and paused.stdout.startswith(f"{live.stem}: pause"), paused.stderr
        aborted, _ = ctl(env, "abort", "--reason", "stale test")
        assert aborted.returncode == 0, aborted.stderr
        code, summary, stderr, run_dir = finished(proc, tmp_path)
    finally:
        proc.kill()
    assert code == 3 and summary["stop_reason"] == "operator abort: stale test", stderr
    assert stale_path.exists() and not live.exists()  # ctl leaves it; the run removed its own
    nothing, _ = ctl(env, "pause")
    assert nothing.returncode == 2 and "no run of this user is running (1 stale socket" in nothing.stderr
    recovered = subprocess.run([sys.executable, "-m", "vdlm_hil.cli", "recover", str(run_dir)], env=env,
                               capture_output=True, text=True, timeout=120)
    assert recovered.returncode == 0, recovered.stderr
    assert f"{stale_path}: control socket of a run that is not running (nobody answers): removed" in recovered.stdout
    assert not stale_path.exists()


def test_the_next_run_removes_stale_sockets(tmp_path):
    folder = private_folder(tmp_path / "s")
    for name in ("dead-1.sock", "dead-2.sock"):
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.bind(str(folder / name))
        s.close()
    control = OperatorControl(EventLog(), 1e-3)
    server = ControlServer(control, "next", folder)
    try:
        assert sorted(p.name for p in folder.iterdir()) == ["next.sock"]
    finally:
        server.close()
    assert list(folder.iterdir()) == []
    assert remove_stale([folder]) == []


@pytest.mark.slow
@pytest.mark.parametrize("planted", ["over-permissive", "another user's"])
def test_a_planted_socket_folder_gives_the_run_a_private_one(tmp_path, runtime, planted):
    """Someone pre-creates the socket folder (mode 0777, or theirs): the run takes a private folder
    beside it, names it, and the unnamed ctl finds the run there; the planted folder is left alone."""
    usual = runtime / "vdlm-hil"
    usual.mkdir()
    if planted == "over-permissive":
        usual.chmod(0o777)
    else:
        if os.geteuid() != 0:
            pytest.skip("a folder of another user can be made only as root here")
        os.chown(usual, 65534, 65534)
        usual.chmod(0o700)
    proc, env = start_run(tmp_path, runtime)
    try:
        sock = wait_for_socket(runtime, proc)
        own = sock.parent
        assert own != usual and own.name.startswith("vdlm-hil-") and stat.S_IMODE(own.stat().st_mode) == 0o700
        aborted, _ = ctl(env, "abort", "--reason", "planted folder test")
        assert aborted.returncode == 0, aborted.stderr
        code, summary, stderr, _ = finished(proc, tmp_path)
    finally:
        proc.kill()
    assert code == 3 and summary["stop_reason"] == "operator abort: planted folder test", stderr
    assert f"control socket folder {usual}: " in stderr and f"this run's control socket is in {own} instead" in stderr
    (said,) = [e for e in summary["events"] if e["kind"] == "operator" and e["action"] == "channel"]
    assert str(own) in said["cause"]
    assert list(usual.iterdir()) == [] and not own.exists()  # nothing went into the planted folder; the own one is gone


def test_the_source_is_the_peers_credentials_not_what_the_client_says(tmp_path):
    folder = private_folder(tmp_path / "s")
    log = EventLog()
    control = OperatorControl(log, 1e-3)
    control.attach(SimpleNamespace(k=0, interrupt="", stop_requested=""))
    server = ControlServer(control, "run", folder)
    try:
        message = {"action": "note", "text": "from a script", "source": "keyboard"}
        assert exchange(server.path, json.dumps(message).encode() + b"\n")["ok"]
        assert send("run", "note", "from ctl", folder=folder).ok
    finally:
        server.close()
    me = f"ctl pid {os.getpid()} ({pwd.getpwuid(os.getuid()).pw_name})"
    assert [(e.cause, e.channel) for e in log.all()] == [("note: from a script", me), ("note: from ctl", me)]


def _dead_server(monkeypatch):
    def fails(self):
        raise RuntimeError("injected: the control thread's bug")

    monkeypatch.setattr(ControlServer, "_serve", fails)


def _run_with_a_dead_channel(tmp_path, monkeypatch, extra: str = ""):
    """A 30 s (loop time) simulated run whose control thread fails at once: the result and its
    channel_lost event (30 s, so that the watch's first poll, 0.2 s of wall time, comes inside it)."""
    from vdlm_hil.run.campaign import load_campaign
    from vdlm_hil.run.runner import execute

    _dead_server(monkeypatch)
    path = tmp_path / "c.toml"
    path.write_text(LONG.format(duration=30.0, extra=extra))
    folder = Path(tempfile.mkdtemp(prefix="vh-", dir="/tmp"))
    try:
        result = execute(load_campaign(path), out=tmp_path / "logs", logs=False, socket_folder=folder / "s")
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    (lost,) = [e for e in result.events if e.kind == "operator" and e.action == "channel_lost"]
    return result, lost


def test_a_lost_channel_stops_the_run_before_its_line_is_written(tmp_path, monkeypatch):
    """on_control_lost = "abort": the stop is asked for before the console line, so a console write
    that takes 2 s (a slow terminal) does not let the run go on to its end meanwhile."""
    from vdlm_hil.operator import session

    write = session._write
    monkeypatch.setattr(session, "_write", lambda text: (time.sleep(2.0), write(text)))
    result, lost = _run_with_a_dead_channel(tmp_path, monkeypatch)
    assert result.exit_code == 3 and result.summary["stop_reason"].startswith("control channel lost: ")
    assert result.records["t_s"][-1] < lost.t_s + 0.5  # stopped where it was said, not 2 s of wall time on


@pytest.mark.parametrize("policy", ["abort", "continue"])
def test_a_control_channel_that_dies_is_said_and_the_policy_decides(tmp_path, monkeypatch, policy):
    result, lost = _run_with_a_dead_channel(tmp_path, monkeypatch, f'[safe_state]\non_control_lost = "{policy}"')
    assert lost.cause.startswith("control channel lost: the control thread failed: RuntimeError: injected")
    if policy == "abort":
        assert result.exit_code == 3 and result.summary["stop_reason"].startswith("control channel lost: ")
        stop = [e for e in result.summary["events"] if e["kind"] == "stop"][-1]
        assert stop["action"] == "safe_valve" and stop["value"] == 0.0  # the deactivation's safe command, last
    else:
        assert result.exit_code == 0 and result.summary["stop_reason"] == "completed"


def test_a_command_that_finds_the_socket_finds_the_run(runtime):
    """The session takes the loop before its socket exists: the first command is taken at once.
    Before: the runner attached the loop after the socket was up, and a note sent in between (seen
    under load) was refused, "the run has not started its steps yet"."""
    from vdlm_hil.operator.channel import send
    from vdlm_hil.operator.session import OperatorSession

    events = EventLog()
    loop = SimpleNamespace(k=7, interrupt="", stop_requested="")
    session = OperatorSession(events, 1e-3, "r1", loop, console=False, socket_folder=runtime)
    try:
        assert send("r1", "note", "first", folder=runtime).ok
        assert send("r1", "abort", "at once", folder=runtime).ok
        assert loop.stop_requested == "operator abort: at once"
    finally:
        session.close()
    assert [(e.t_s, e.action) for e in events.all() if e.kind == "operator"] == [(7e-3, "note"), (7e-3, "abort")]
