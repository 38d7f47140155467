"""Operator control of a running campaign through `vdlm-hil ctl` from a second process: pause,
resume, abort with a typed reason, in simulated and in real-time pacing. The events are in
summary.json, run.mcap and run.rrd; while paused the displacement is held within the step's hold
criterion; the abort leaves the valve at its safe command and exits 3 with the reason."""

import json
import os
import pwd
import shutil
import stat
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from vdlm_hil.operator.channel import ChannelError, private_folder, send
from vdlm_hil.recording.mcap_log import read_run
from vdlm_hil.recording.recover import rerun_cli
from campaign_texts import HOLD_100

HOLD_WITHIN = HOLD_100
CAMPAIGN = f"""
[campaign]
name = "operated"
operator = "campaign-operator"
[controller]
kp_per_m = 49.29
ki_per_m_s = 1446.0
[safety]
overrun_budget = 500        # the rig's largest (rigs/sim.toml [limits]: a quarter of the periods within 2 s):
overrun_window_s = 2.0      # a shared machine's stalls are not what this test is about
[[step]]
name = "long hold"
speed_rpm = 40.0
delta_p_pa = 5e6
displacement = 1.0
duration_s = 300.0
[step.criteria]
hold_after_s = 0.5
hold_within = {HOLD_WITHIN}
[[step]]
name = "never reached"
speed_rpm = 40.0
delta_p_pa = 5e6
displacement = 1.0
duration_s = 1.0
"""


_cleanup = []


def request_cleanup(path):
    _cleanup.append(path)


@pytest.fixture(autouse=True)
def _remove_runtime_folders():
    yield
    while _cleanup:
        shutil.rmtree(_cleanup.pop(), ignore_errors=True)


def ctl(env, *args):
    return subprocess.run([sys.executable, "-m", "vdlm_hil.cli", "ctl", *args], env=env, capture_output=True,
                          text=True, timeout=60)


@pytest.mark.slow  # 20 s; ctl abort in the fast suite: test_control_channel.py
@pytest.mark.parametrize("pacing", ["simulated", "realtime"])
def test_pause_resume_abort_through_ctl(tmp_path, pacing, request):
    """(In real time: the shipped overrun budget, the run skipped where the machine cannot keep 1 kHz
    and its overruns judged against the machine's, tests/conftest.py.)"""
    beside = request.getfixturevalue("beside") if pacing == "realtime" else None
    runtime = Path(tempfile.mkdtemp(prefix="vh-", dir="/tmp"))  # a Unix socket's path has 107 bytes at most
    request_cleanup(runtime)
    env = {**os.environ, "XDG_RUNTIME_DIR": str(runtime)}
    path = tmp_path / "operated.toml"
    path.write_text(CAMPAIGN)
    out = tmp_path / "logs"
    proc = subprocess.Popen([sys.executable, "-m", "vdlm_hil.cli", "run", str(path), "--out", str(out), "--quiet",
                             "--pacing", pacing, "--operator", "tester"], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        if beside is not None:
            beside.start()
        folder = runtime / "vdlm-hil"
        deadline = time.monotonic() + 120
        while not list(folder.glob("*.sock")) and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
        (sock,) = folder.glob("*.sock")
        assert stat.S_IMODE(folder.stat().st_mode) == 0o700 and stat.S_IMODE(sock.stat().st_mode) == 0o600
        time.sleep(1.0)  # past the hold's start-up
        first = ctl(env, "pause")
        assert first.returncode == 0, first.stderr
        assert ctl(env, "pause").returncode == 1  # refused: already paused
        time.sleep(1.5)
        assert ctl(env, sock.stem, "note", "checked the gauges").returncode == 0
        resumed = ctl(env, "resume")
        assert resumed.returncode == 0, resumed.stderr
        time.sleep(0.5)
        assert ctl(env, "abort").returncode == 2  # a reason is required
        aborted = ctl(env, "abort", "--reason", "test: typed reason")
        assert aborted.returncode == 0, aborted.stderr
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        proc.kill()
        if beside is not None:
            beside.stop()
    assert not list(folder.glob("*.sock"))  # the socket goes with the run
    run_dir = next(out.iterdir())
    s = json.loads((run_dir / "summary.json").read_text())
    if beside is not None:
        beside.judge_overruns(s)
    assert proc.returncode == 3, stderr
    assert s["status"] == "aborted" and s["stop_reason"] == "operator abort: test: typed reason"
    assert s["operator"] == "tester"
    assert s["steps"][0]["failed_by"] == "operator abort: test: typed reason"
    assert "operator abort: test: typed reason" in stdout  # the step's line names it
    ops = [e for e in s["events"] if e["kind"] == "operator"]
    assert [e["action"] for e in ops] == ["pause", "note", "resume", "abort"]
    assert all(e["channel"].startswith("ctl pid") for e in ops) and ops[1]["cause"] == "note: checked the gauges"
    stop = [e for e in s["events"] if e["kind"] == "stop"][-1]
    assert stop["channel"] == "valve_command" and stop["value"] == 0.0  # the safe command, written last

    samples, events, meta = read_run(run_dir / "run.mcap")
    assert meta["complete"] and meta["stop"]["reason"] == "operator abort: test: typed reason"
    assert meta["stop"]["exit_status"] == "abort"
    assert [e.action for e in events if e.kind == "operator"] == ["pause", "note", "resume", "abort"]
    t_pause, t_resume = ops[0]["t_s"], ops[2]["t_s"]
    paused = samples[(samples["t_s"] > t_pause + 0.05) & (samples["t_s"] < t_resume)]
    assert len(paused) > 500 and (paused["step"] == -1).all()  # the step's clock stopped
    assert abs(paused["displacement"] - 1.0).max() <= HOLD_WITHIN  # held within the step's criterion
    assert not paused["safe_state"].any()  # on_pause = "hold": under control

    verify = subprocess.run([rerun_cli(), "rrd", "verify", str(run_dir / "run.rrd")], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr
    text = subprocess.run([rerun_cli(), "rrd", "print", "-vvv", str(run_dir / "run.rrd")], capture_output=True,
                          text=True).stdout
    for action in ("operator: pause", "operator: resume", "operator: abort: test: typed reason"):
        assert action in text, action


def test_socket_folder_must_be_private(tmp_path):
    """A folder others can open (a planted /tmp folder) carries no commands: one line, not a traceback."""
    loose = tmp_path / "loose"
    loose.mkdir()
    loose.chmod(0o755)
    with pytest.raises(ChannelError, match="mode 0755"):
        private_folder(loose)
    assert stat.S_IMODE(private_folder(tmp_path / "new").stat().st_mode) == 0o700
    with pytest.raises(ChannelError, match="no control socket"):
        send("nothing-running", "pause", folder=tmp_path / "new")


def test_two_runs_of_one_id_get_two_sockets_and_a_stale_one_is_replaced(tmp_path):
    """Two runs of the same id (the same second and campaign, from two log folders) each get a socket
    of their own, both answering; a socket file left by a killed run is taken over, not refused."""
    import socket as socketlib
    from types import SimpleNamespace

    from vdlm_hil.operator.channel import ControlServer, running_runs
    from vdlm_hil.operator.control import OperatorControl
    from vdlm_hil.run.samples import EventLog

    folder = private_folder(tmp_path / "sockets")
    stale = socketlib.socket(socketlib.AF_UNIX, socketlib.SOCK_STREAM)
    stale.bind(str(folder / "run-x.sock"))
    stale.close()  # the file stays, nobody listens: a killed run's
    logs = [EventLog(), EventLog()]
    controls = [OperatorControl(log, 1e-3) for log in logs]
    for control in controls:
        control.attach(SimpleNamespace(k=0, interrupt="", stop_requested=""))
    first, second = (ControlServer(control, "run-x", folder) for control in controls)
    try:
        assert (first.path.name, second.path.name) == ("run-x.sock", "run-x-2.sock")
        assert running_runs(folder) == ["run-x", "run-x-2"]
        for run, log in zip(("run-x", "run-x-2"), logs):
            assert send(run, "note", f"to {run}", folder=folder).ok, run
            assert [e.cause for e in log.all()] == [f"note: to {run}"]
    finally:
        first.close()
        second.close()


def test_keys_in_the_runs_terminal(tmp_path):
    """On a terminal (a pty here) the progress line shows the keys and the status line the live
    values in MPa; p pauses, r resumes, a asks and another key says no, a a aborts; the closing
    block names report.html."""
    import fcntl
    import pty
    import struct
    import termios
    import threading

    runtime = Path(tempfile.mkdtemp(prefix="vh-", dir="/tmp"))
    request_cleanup(runtime)
    env = {**os.environ, "XDG_RUNTIME_DIR": str(runtime)}
    path = tmp_path / "operated.toml"
    path.write_text(CAMPAIGN)
    out = tmp_path / "logs"
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 200, 0, 0))  # a terminal's size (tqdm fits it)
    def controlling_terminal():  # the pty is the run's terminal and the run its foreground, as in a shell
        os.setsid()
        fcntl.ioctl(0, termios.TIOCSCTTY, 0)

    proc = subprocess.Popen([sys.executable, "-m", "vdlm_hil.cli", "run", str(path), "--out", str(out), "--no-logs"],
                            env=env, stdin=slave, stdout=subprocess.PIPE, stderr=slave, text=True,
                            preexec_fn=controlling_terminal)
    os.close(slave)
    seen = []

    def drain():
        while True:
            try:
                data = os.read(master, 4096)
            except OSError:
                return
            if not data:
                return
            seen.append(data.decode(errors="replace"))

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 120
        while "keys: p pause" not in "".join(seen) and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.1)
        assert "keys: p pause, r resume, s skip, a a abort" in "".join(seen)
        os.write(master, b"p")
        time.sleep(1.0)
        os.write(master, b"r")
        time.sleep(0.5)
        os.write(master, b"a")
        time.sleep(0.5)
        os.write(master, b"x")  # not confirmed: the run goes on
        deadline = time.monotonic() + 30  # the answer as soon as the run's keyboard poll has it (later on a loaded machine)
        while "abort not confirmed" not in "".join(seen) and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.1)
        assert proc.poll() is None and "abort not confirmed: the run goes on" in "".join(seen)
        os.write(master, b"aa")
        stdout, _ = proc.communicate(timeout=120)
    finally:
        proc.kill()
        os.close(master)
    assert proc.returncode == 3
    s = json.loads((next(out.iterdir()) / "summary.json").read_text())
    ops = [e for e in s["events"] if e["kind"] == "operator"]
    assert [(e["action"], e["channel"]) for e in ops] == [("pause", "keyboard"), ("resume", "keyboard"),
                                                           ("abort", "keyboard")]
    assert s["stop_reason"] == "operator abort: abort key in the run's terminal"
    assert "OPERATOR pause" in "".join(seen)  # the console's line for it
    assert "abort? press a again within 3 s" in "".join(seen)
    assert "step 1/2 long hold | displacement " in "".join(seen) and " MPa | rod " in "".join(seen)  # the status line
    run_dir = next(out.iterdir())
    assert stdout.splitlines()[-4:] == [f"report:  {run_dir / 'report.html'}", f"summary: {run_dir / 'summary.md'}",
                                        "compare with the model: no run.mcap in the run folder (--no-logs), "
                                        "nothing to compare", f"run folder: {run_dir}"]
    assert "ABORTED in step 1 (long hold): " in stdout


def test_pause_in_safe_state_then_skip(tmp_path):
    """`on_pause = "safe_state"`: while paused the valve is at its safe command; resume re-approaches
    and the step goes on; skip ends the next step as skipped (exit 1), the rest runs."""
    import threading

    import numpy as np

    from vdlm_hil.run.campaign import load_campaign
    from vdlm_hil.run.runner import execute

    folder = Path(tempfile.mkdtemp(prefix="vh-", dir="/tmp"))
    request_cleanup(folder)
    head, hold, second = CAMPAIGN.split("[[step]]")
    # both steps far longer than the operator's commands take on any machine: the skips end them
    text = "[[step]]".join([head, hold, second.replace('"never reached"', '"skipped"').replace("duration_s = 1.0", "duration_s = 290.0")])
    text += '[[step]]\nname = "last"\nspeed_rpm = 40.0\ndelta_p_pa = 5e6\ndisplacement = 1.0\nduration_s = 0.5\n'
    text += '[safe_state]\non_pause = "safe_state"\n'
    path = tmp_path / "safe_pause.toml"
    path.write_text(text)
    replies = []

    def operate():
        deadline = time.monotonic() + 120
        while not list(folder.glob("*.sock")) and time.monotonic() < deadline:
            time.sleep(0.05)
        run = next(folder.glob("*.sock")).stem
        time.sleep(0.5)
        for action, wait in (("pause", 1.0), ("resume", 0.5), ("skip", 0.3), ("skip", 0.0)):
            replies.append(send(run, action, folder=folder))
            time.sleep(wait)

    helper = threading.Thread(target=operate, daemon=True)
    helper.start()
    result = execute(load_campaign(path), out=tmp_path / "logs", logs=False, socket_folder=folder)
    helper.join(5)
    assert all(r.ok for r in replies), replies
    s = result.summary
    assert [st["status"] for st in s["steps"]] == ["skipped", "skipped", "pass"] and result.exit_code == 1
    me = pwd.getpwuid(os.getuid()).pw_name  # the source: the peer's credentials, as the server reads them
    assert s["steps"][0]["failed_by"] == f"skipped: skipped by ctl pid {os.getpid()} ({me})"
    ops = {e.action: e.t_s for e in result.events if e.kind == "operator"}
    r = result.records
    paused = r[(r["t_s"] > ops["pause"] + 0.01) & (r["t_s"] < ops["resume"])]
    assert len(paused) > 300 and paused["safe_state"].all() and (paused["valve_command"] == 0.0).all()
    resumed = [e for e in result.events if e.kind == "recovery" and e.action == "resume"]
    assert len(resumed) == 1
    after = r[(r["t_s"] > ops["resume"] + 0.3) & (r["t_s"] < ops["skip"])]
    assert len(after) and not after["safe_state"].any()
    assert np.max(np.abs(after["displacement"] - 1.0)) <= HOLD_WITHIN  # back under control, holding


def test_ctl_exit_codes_are_the_readmes(tmp_path):
    """Bad input is 2, before any run is looked for (README, "Keys and vdlm-hil ctl"): abort
    without --reason, a note without its text, no action; no run running is 2 as well."""
    runtime = Path(tempfile.mkdtemp(prefix="vh-", dir="/tmp"))
    request_cleanup(runtime)
    env = {**os.environ, "XDG_RUNTIME_DIR": str(runtime)}
    for args, says in ((["abort"], "ctl abort: needs --reason TEXT"), (["note"], "ctl note: needs TEXT"),
                       (["some-run"], "expected an action"), (["pause"], "no run of this user is running")):
        proc = ctl(env, *args)
        assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and says in proc.stderr, (args, proc.stderr)
