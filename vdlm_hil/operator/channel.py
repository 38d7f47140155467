"""The control channel of a running campaign: a Unix socket only the same user on the same machine
can reach, its server (in the run) and its client (`vdlm-hil ctl`).

Where: `$XDG_RUNTIME_DIR/vdlm-hil/` if that variable is set, else `/tmp/vdlm-hil-<uid>/`, made with
mode 0700. A folder there that is not this user's alone (another user's, a symlink, a mode others
can open: planted in /tmp to deny ctl or to carry commands) is left as it is: the run makes a
private folder of its own beside it (`tempfile.mkdtemp`: `/tmp/vdlm-hil-<uid>-k3j2x9_q/`), says so
on the console, and removes it at its end; `vdlm-hil ctl` looks in both (this user's private
folders only). One socket per run, `<run-id>.sock`, mode 0600, bound under a temporary name and
linked to its own only once it listens (a socket that has its name always answers).

The server is one thread with a selector over the listening socket and every open connection, all
non-blocking, so that no client can hold it: a connection has `READ_TIMEOUT_S` to send its line
(`MAX_MESSAGE_BYTES` at most), else it is answered and closed; at most `MAX_CONNECTIONS` are open,
and a new one beyond closes the oldest. Whatever a client sends that is not a command (not JSON,
nested 2000 deep, too long, not an object of strings) is answered with a refusal and ends only that
connection. Should the thread end anyway, or the socket file be removed under it, `health()` says
why; the run's session watches it (`vdlm_hil.operator.session`).

Who: the server reads each peer's credentials (SO_PEERCRED), refuses other users, and records the
command's source as `ctl pid N (user)` from them: a client cannot say it is the keyboard.

Stale sockets: a socket file nobody listens on (its run was killed) is stale. `live_runs` leaves it
out (the connection is refused), so the unnamed `vdlm-hil ctl` finds the one run that is live; the
next run's server removes the stale ones in its folder, `vdlm-hil recover` a run's own (and a run's
own folder that a killed run left empty).

Protocol: one JSON object per connection, `{"action": …, "text": …}` and a newline; one line back,
`{"ok": true|false, "message": …}`.
"""

from __future__ import annotations

import errno
import json
import os
import pwd
import re
import secrets
import selectors
import socket
import stat
import struct
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from vdlm_hil.operator.control import OperatorControl, Reply

CLIENT_TIMEOUT_S = 5.0
"""How long `vdlm-hil ctl` waits for the run's answer (the server answers at once; the loop acts
within a period)."""
READ_TIMEOUT_S = 1.0
"""How long the server waits for a connection's command line (ctl sends it as it connects)."""
MAX_MESSAGE_BYTES = 4096
MAX_CONNECTIONS = 32
PROBE_TIMEOUT_S = 0.5
SOCKET_PATH_BYTES = 107
"""The longest path a Unix socket can be bound or reached at (sun_path, less its terminating zero)."""


class ChannelError(Exception):
    """The control channel cannot be used: one line saying why."""


def socket_folder() -> Path:
    """The usual folder of the runs' control sockets (see the module docstring)."""
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    return Path(runtime) / "vdlm-hil" if runtime else Path(f"/tmp/vdlm-hil-{os.getuid()}")


def _not_private(folder: Path) -> str:
    """Why `folder` is not a folder of this user that only this user can open ("" if it is)."""
    try:
        st = folder.lstat()
    except FileNotFoundError:
        return "does not exist (no run has been started)"
    except OSError as exc:
        return f"cannot be read: {exc.strerror or exc}"
    if not stat.S_ISDIR(st.st_mode):
        return "not a folder"
    if st.st_uid != os.getuid():
        return f"belongs to uid {st.st_uid}, not to this user"
    if st.st_mode & 0o077:
        return f"mode {stat.S_IMODE(st.st_mode):04o}, others could reach it (must be 0700)"
    return ""


def private_folder(folder: Path | None = None, create: bool = True) -> Path:
    """The socket folder, made 0700 if missing; ChannelError if it is not this user's alone."""
    folder = Path(folder or socket_folder())
    if create:
        try:
            folder.mkdir(mode=0o700, parents=False, exist_ok=True)
        except FileExistsError:
            pass  # a file or a link in its place: said below
        except OSError as exc:
            raise ChannelError(f"control socket folder {folder}: cannot create: {exc.strerror or exc}") from None
    why = _not_private(folder)
    if why:
        raise ChannelError(f"control socket folder {folder}: {why}")
    return folder


def run_folder(folder: Path | None = None) -> tuple[Path, str]:
    """The folder this run's socket goes in and, when it is not the usual one (which is not this
    user's alone), the line that says so; ChannelError if neither can be had."""
    usual = Path(folder or socket_folder())
    try:
        return private_folder(usual), ""
    except ChannelError as exc:
        try:
            own = Path(tempfile.mkdtemp(prefix=f"{usual.name}-", dir=usual.parent))  # 0700, a name nobody can plant
        except OSError as err:
            raise ChannelError(f"{exc}; a private folder beside it cannot be made either: {err.strerror or err}") from None
        return own, f"{exc}; this run's control socket is in {own} instead (`vdlm-hil ctl` finds it there)"


def socket_folders(folder: Path | None = None) -> list[Path]:
    """This user's private socket folders: the usual one, then the runs' own beside it."""
    usual = Path(folder or socket_folder())
    candidates = [usual, *sorted(usual.parent.glob(f"{usual.name}-*"))] if usual.parent.is_dir() else [usual]
    return [f for f in candidates if not _not_private(f)]


def probe(path: Path) -> bool:
    """False if nobody listens on the socket file (stale: the connection is refused, or the file has
    gone); True if a server accepts it, or if that cannot be told (a full backlog: not known dead)."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(PROBE_TIMEOUT_S)
        try:
            s.connect(str(path))
        except (ConnectionRefusedError, FileNotFoundError):
            return False
        except OSError:
            return True
    return True


def _of_run(path: Path, run_id: str) -> bool:
    return re.fullmatch(re.escape(run_id) + r"(-\d+)?", path.name.removesuffix(".sock")) is not None


def remove_stale(folders: list[Path] | None = None, run_id: str | None = None, prune: bool = False) -> list[Path]:
    """Remove the stale sockets (nobody listens) in this user's socket folders (or `folders`), only
    the run's own with `run_id`; with `prune` also a run's own folder (beside the usual one) left
    empty by a run that was killed. The sockets removed."""
    usual = socket_folder()
    removed = []
    for folder in folders if folders is not None else socket_folders():
        for path in sorted(folder.glob("*.sock")):
            if (run_id is None or _of_run(path, run_id)) and not probe(path):
                path.unlink(missing_ok=True)
                removed.append(path)
        if prune and folder != usual and folder.name.startswith(f"{usual.name}-"):
            try:
                folder.rmdir()  # fails unless empty: a live run's holds its socket
            except OSError:
                pass
    return removed


def _peer(conn: socket.socket) -> tuple[int, int]:
    """(pid, uid) of the process at the other end of a Unix socket, from the kernel."""
    pid, uid, _gid = struct.unpack("3i", conn.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i")))
    return pid, uid


def _user(uid: int) -> str:
    try:
        return pwd.getpwuid(uid).pw_name
    except KeyError:
        return f"uid {uid}"


@dataclass
class _Connection:
    """What the server holds of one open connection."""

    source: str
    deadline: float
    data: bytearray = field(default_factory=bytearray)


class ControlServer:
    """Serves `control` on `<folder>/<run_id>.sock` from its own thread until `close` (module docstring).
    `notice`: a line for the console when the socket is not where `vdlm-hil ctl` looks first."""

    def __init__(self, control: OperatorControl, run_id: str, folder: Path | None = None):
        self.control = control
        self.folder, self.notice = run_folder(folder)
        self._own_folder = bool(self.notice)
        remove_stale([self.folder])  # the sockets of runs that were killed
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            self.path = self._bind(run_id)
        except BaseException:
            self._sock.close()
            raise
        self._inode = self.path.stat().st_ino
        self._sock.setblocking(False)
        self.failure = ""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="vdlm-hil control", daemon=True)
        self._thread.start()

    def _bind(self, run_id: str) -> Path:
        """Listen under a temporary name, then give the socket its own name with link(), which fails
        where the name is taken: a stale socket there (nobody answers) is replaced, a live one (a run
        of the same id from another log folder) gives `<run_id>-2.sock`, …"""
        temporary = self.folder / f".{secrets.token_hex(4)}.bind"
        names = [self.folder / (f"{run_id}.sock" if k == 1 else f"{run_id}-{k}.sock") for k in range(1, 100)]
        longest = max(len(str(p).encode()) for p in (temporary, names[0]))
        if longest > SOCKET_PATH_BYTES:
            raise ChannelError(f"control socket {names[0]}: path longer than a Unix socket allows ({SOCKET_PATH_BYTES} bytes)")
        old = os.umask(0o177)  # born 0600: no moment in which others may connect
        try:
            self._sock.bind(str(temporary))
        except OSError as exc:
            raise ChannelError(f"control socket {temporary}: {exc.strerror or exc}") from None
        finally:
            os.umask(old)
        try:
            os.chmod(temporary, 0o600)
            self._sock.listen(16)
            for path in names:
                for _attempt in range(2):
                    try:
                        os.link(temporary, path)
                        return path
                    except FileExistsError:
                        if probe(path):
                            break  # a live run's: the next name
                        path.unlink(missing_ok=True)  # stale: taken over
                    except OSError as exc:
                        raise ChannelError(f"control socket {path}: {exc.strerror or exc}") from None
            raise ChannelError(f"control socket {names[0]}: 99 runs of this id hold sockets")
        finally:
            temporary.unlink(missing_ok=True)

    def health(self) -> str:
        """Why the channel no longer works ("" while it does): its thread ended, or its socket file
        was removed or replaced (nobody could reach the run by its name)."""
        if self.failure:
            return self.failure
        if not self._thread.is_alive() and not self._stop.is_set():
            return "the control thread ended"
        try:
            if self.path.stat().st_ino != self._inode:
                return f"the socket file {self.path} was replaced"
        except FileNotFoundError:
            return f"the socket file {self.path} was removed"
        except OSError as exc:
            return f"the socket file {self.path}: {exc.strerror or exc}"
        return ""

    def _run(self) -> None:
        try:
            self._serve()
        except BaseException as exc:  # a bug: said by health(), the run decides ([safe_state] on_control_lost)
            self.failure = f"the control thread failed: {type(exc).__name__}: {exc}"

    def _serve(self) -> None:
        with selectors.DefaultSelector() as selector:
            selector.register(self._sock, selectors.EVENT_READ, None)
            open_: dict[socket.socket, _Connection] = {}
            try:
                while not self._stop.is_set():
                    for key, _ in selector.select(timeout=0.1):
                        if key.data is None:
                            self._accept(selector, open_)
                            continue
                        try:
                            self._read(selector, open_, key.fileobj)
                        except Exception as exc:  # whatever one client causes ends its connection, never the channel
                            self._finish(selector, open_, key.fileobj, Reply(False, f"not a command ({type(exc).__name__})"))
                    now = time.monotonic()
                    for conn in [c for c, state in open_.items() if state.deadline <= now]:
                        self._finish(selector, open_, conn, Reply(False, f"no command within {READ_TIMEOUT_S:g} s"))
            finally:
                for conn in list(open_):
                    self._finish(selector, open_, conn, Reply(False, "the run has ended"))

    def _accept(self, selector, open_: dict) -> None:
        try:
            conn, _ = self._sock.accept()
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            if exc.errno in (errno.EMFILE, errno.ENFILE, errno.ENOBUFS, errno.ENOMEM):
                time.sleep(0.05)  # out of descriptors: the idle connections time out and free some
                return
            raise
        try:
            conn.setblocking(False)
            pid, uid = _peer(conn)
            if uid != os.getuid():
                _answer(conn, Reply(False, "refused: not the user running this campaign"))
                conn.close()
                return
            if len(open_) >= MAX_CONNECTIONS:  # the oldest goes: idle connections cannot shut the newest out
                oldest = min(open_, key=lambda c: open_[c].deadline)
                self._finish(selector, open_, oldest, Reply(False, f"closed: more than {MAX_CONNECTIONS} connections open"))
            state = _Connection(f"ctl pid {pid} ({_user(uid)})", time.monotonic() + READ_TIMEOUT_S)
            selector.register(conn, selectors.EVENT_READ, state)
            open_[conn] = state
        except Exception:  # this connection only
            open_.pop(conn, None)
            conn.close()

    def _read(self, selector, open_: dict, conn: socket.socket) -> None:
        state = open_[conn]
        try:
            chunk = conn.recv(MAX_MESSAGE_BYTES + 1 - len(state.data))
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            chunk = b""
        state.data += chunk
        line, newline, _ = bytes(state.data).partition(b"\n")
        if newline or (not chunk and line):
            self._finish(selector, open_, conn, self._command(line, state.source))
        elif len(state.data) > MAX_MESSAGE_BYTES:
            self._finish(selector, open_, conn, Reply(False, f"not a command: longer than {MAX_MESSAGE_BYTES} bytes"))
        elif not chunk:  # closed without a word (a probe): nothing to answer
            self._finish(selector, open_, conn, None)

    def _command(self, line: bytes, source: str) -> Reply:
        try:
            message = json.loads(line.decode("utf-8"))
        except (ValueError, RecursionError):  # not UTF-8, not JSON, nested beyond the parser's depth
            return Reply(False, 'not a command: expected one line {"action": ..., "text": ...}')
        if not (isinstance(message, dict) and all(isinstance(message.get(k, ""), str) for k in ("action", "text"))):
            return Reply(False, 'not a command: expected an object {"action": ..., "text": ...} of strings')
        return self.control.submit(message.get("action", ""), message.get("text", ""), source)

    @staticmethod
    def _finish(selector, open_: dict, conn: socket.socket, reply: Reply | None) -> None:
        if reply is not None:
            _answer(conn, reply)
        open_.pop(conn, None)
        try:
            selector.unregister(conn)
        except (KeyError, ValueError):
            pass
        conn.close()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self._sock.close()
        try:
            if self.path.stat().st_ino == self._inode:  # ours: not a socket another run has bound there since
                self.path.unlink()
        except FileNotFoundError:
            pass
        if self._own_folder:
            try:
                self.folder.rmdir()
            except OSError:
                pass


def _answer(conn: socket.socket, reply: Reply) -> None:
    try:
        conn.send((json.dumps({"ok": reply.ok, "message": reply.message}) + "\n").encode())
    except OSError:
        pass  # a client gone before its answer, or one that does not read


def live_runs(folder: Path | None = None) -> tuple[list[str], list[Path]]:
    """Run ids with a live control socket in this user's socket folders (sorted), and the stale
    socket files (nobody answers: runs that were killed)."""
    live, stale = [], []
    for f in socket_folders(folder):
        for path in sorted(f.glob("*.sock")):
            if probe(path):
                live.append(path.name.removesuffix(".sock"))
            else:
                stale.append(path)
    return sorted(set(live)), stale


def running_runs(folder: Path | None = None) -> list[str]:
    """Run ids with a live control socket (see `live_runs`)."""
    return live_runs(folder)[0]


def find_socket(run_id: str, folder: Path | None = None) -> Path:
    """The control socket of a run in this user's socket folders; ChannelError if there is none."""
    usual = Path(folder or socket_folder())
    for f in socket_folders(folder):
        if (f / f"{run_id}.sock").exists():
            return f / f"{run_id}.sock"
    why = _not_private(usual)
    raise ChannelError(f"run {run_id}: no control socket in {usual}" + (f" ({why})" if why else "")
                       + (" or beside it" if usual.parent.is_dir() else "") + " (not running?)")


def send(run_id: str, action: str, text: str = "", folder: Path | None = None) -> Reply:
    """Send one command to the run's socket and return its answer; ChannelError if it cannot."""
    path = find_socket(run_id, folder)
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(CLIENT_TIMEOUT_S)
        try:
            s.connect(str(path))
            s.sendall((json.dumps({"action": action, "text": text}) + "\n").encode())
            data = b""
            while not data.endswith(b"\n"):
                chunk = s.recv(MAX_MESSAGE_BYTES)
                if not chunk:
                    break
                data += chunk
        except (ConnectionRefusedError, FileNotFoundError):
            raise ChannelError(f"run {run_id}: the socket {path} does not answer (stale: the run ended without removing "
                               "it; the next run or `vdlm-hil recover` removes it)") from None
        except OSError as exc:
            raise ChannelError(f"run {run_id}: {path}: {exc.strerror or exc}") from None
    try:
        answer = json.loads(data.decode())
        return Reply(bool(answer["ok"]), str(answer["message"]))
    except (ValueError, KeyError, TypeError):
        raise ChannelError(f"run {run_id}: no answer from {path}") from None
