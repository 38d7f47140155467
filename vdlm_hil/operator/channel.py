"""The control channel of a running campaign: a Unix socket only the same user on the same machine
can reach, and its client (`vdlm-hil ctl`).

Where: `$XDG_RUNTIME_DIR/vdlm-hil/` if that variable is set, else `/tmp/vdlm-hil-<uid>/`; the folder
is made with mode 0700 and refused (one line) if it is not a folder of this user that only this user
can open (a folder planted by someone else in /tmp must not carry commands). One socket per run,
`<run-id>.sock`, mode 0600; the server also checks the peer's user id (SO_PEERCRED) and answers
others with a refusal. A Unix socket has no network side: only processes on this machine reach it.

Protocol: one JSON object per connection, `{"action": …, "text": …, "source": …}` and one line
back, `{"ok": true|false, "message": …}`.
"""

from __future__ import annotations

import errno
import json
import os
import socket
import stat
import struct
import threading
from pathlib import Path

from vdlm_hil.operator.control import OperatorControl, Reply

CLIENT_TIMEOUT_S = 5.0
"""How long `vdlm-hil ctl` waits for the run's answer (the server answers at once; the loop acts
within a period)."""
MAX_MESSAGE_BYTES = 4096


class ChannelError(Exception):
    """The control channel cannot be used: one line saying why."""


def socket_folder() -> Path:
    """The folder of the runs' control sockets (see the module docstring)."""
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    return Path(runtime) / "vdlm-hil" if runtime else Path(f"/tmp/vdlm-hil-{os.getuid()}")


def private_folder(folder: Path | None = None, create: bool = True) -> Path:
    """The socket folder, made 0700 if missing; ChannelError if it is not this user's alone."""
    folder = Path(folder or socket_folder())
    if create:
        try:
            folder.mkdir(mode=0o700, parents=False, exist_ok=True)
        except OSError as exc:
            raise ChannelError(f"control socket folder {folder}: cannot create: {exc.strerror or exc}") from None
    try:
        st = folder.lstat()
    except FileNotFoundError:
        raise ChannelError(f"control socket folder {folder}: does not exist (no run has been started)") from None
    if not stat.S_ISDIR(st.st_mode):
        raise ChannelError(f"control socket folder {folder}: not a folder")
    if st.st_uid != os.getuid():
        raise ChannelError(f"control socket folder {folder}: belongs to uid {st.st_uid}, not to this user")
    if st.st_mode & 0o077:
        raise ChannelError(f"control socket folder {folder}: mode {stat.S_IMODE(st.st_mode):04o}, "
                           "others could reach it (must be 0700)")
    return folder


def _peer_uid(conn: socket.socket) -> int:
    creds = conn.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    return struct.unpack("3i", creds)[1]


class ControlServer:
    """Serves `control` on `<folder>/<run_id>.sock` from its own thread until `close`."""

    def __init__(self, control: OperatorControl, run_id: str, folder: Path | None = None):
        self.control = control
        self.folder = private_folder(folder)
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        old = os.umask(0o177)  # the socket is born 0600: no window in which others may connect
        try:
            self.path = self._bind(run_id)
        finally:
            os.umask(old)
        os.chmod(self.path, 0o600)
        self._sock.listen(4)
        self._sock.settimeout(0.2)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="vdlm-hil control", daemon=True)
        self._thread.start()

    def _bind(self, run_id: str) -> Path:
        """Bind `<run_id>.sock`; a socket file nobody answers on (a run that was killed) is replaced,
        one a live run holds (a run of the same id from another log folder) gives `<run_id>-2.sock`, …"""
        for k in range(1, 100):
            path = self.folder / (f"{run_id}.sock" if k == 1 else f"{run_id}-{k}.sock")
            if len(str(path).encode()) > 107:
                raise ChannelError(f"control socket {path}: path longer than a Unix socket allows (107 bytes)")
            try:
                self._sock.bind(str(path))
                return path
            except OSError as exc:
                if exc.errno != errno.EADDRINUSE:
                    raise ChannelError(f"control socket {path}: {exc.strerror or exc}") from None
            with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as probe:
                try:
                    probe.connect(str(path))
                    continue  # a live run's: the next name
                except OSError:
                    path.unlink(missing_ok=True)  # stale: nobody listens
            try:
                self._sock.bind(str(path))
                return path
            except OSError as exc:
                raise ChannelError(f"control socket {path}: {exc.strerror or exc}") from None
        raise ChannelError(f"control socket {self.folder / run_id}: 99 runs of this id hold sockets")

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            with conn:
                conn.settimeout(CLIENT_TIMEOUT_S)
                try:
                    reply = self._answer(conn)
                    conn.sendall((json.dumps({"ok": reply.ok, "message": reply.message}) + "\n").encode())
                except OSError:
                    pass  # a client gone before its answer

    def _answer(self, conn: socket.socket) -> Reply:
        if _peer_uid(conn) != os.getuid():
            return Reply(False, "refused: not the user running this campaign")
        data = b""
        while not data.endswith(b"\n") and len(data) < MAX_MESSAGE_BYTES:
            chunk = conn.recv(MAX_MESSAGE_BYTES)
            if not chunk:
                break
            data += chunk
        try:
            message = json.loads(data.decode())
            action, text, source = (str(message.get(k, "")) for k in ("action", "text", "source"))
        except (ValueError, AttributeError):
            return Reply(False, "not a command (one JSON object per connection)")
        return self.control.submit(action, text, source or "ctl")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self._sock.close()
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass


def running_runs(folder: Path | None = None) -> list[str]:
    """Run ids with a control socket in the folder (newest last)."""
    folder = Path(folder or socket_folder())
    if not folder.is_dir():
        return []
    return sorted(p.name.removesuffix(".sock") for p in folder.glob("*.sock"))


def send(run_id: str, action: str, text: str = "", source: str = "", folder: Path | None = None) -> Reply:
    """Send one command to the run's socket and return its answer; ChannelError if it cannot."""
    path = private_folder(folder, create=False) / f"{run_id}.sock"
    if not path.exists():
        raise ChannelError(f"run {run_id}: no control socket at {path} (not running?)")
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(CLIENT_TIMEOUT_S)
        try:
            s.connect(str(path))
            s.sendall((json.dumps({"action": action, "text": text, "source": source}) + "\n").encode())
            data = b""
            while not data.endswith(b"\n"):
                chunk = s.recv(MAX_MESSAGE_BYTES)
                if not chunk:
                    break
                data += chunk
        except (ConnectionRefusedError, FileNotFoundError):
            raise ChannelError(f"run {run_id}: the socket {path} does not answer (the run ended without "
                               "removing it?)") from None
        except OSError as exc:
            raise ChannelError(f"run {run_id}: {path}: {exc.strerror or exc}") from None
    try:
        answer = json.loads(data.decode())
        return Reply(bool(answer["ok"]), str(answer["message"]))
    except (ValueError, KeyError, TypeError):
        raise ChannelError(f"run {run_id}: no answer from {path}") from None
