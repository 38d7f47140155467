"""A CAN bus across processes on one machine, without SocketCAN: this process serves the socketcand
protocol (raw mode) over TCP and is itself a node on the bus; every other node connects with
python-can's built-in client, `can.Bus(interface="socketcand", host=..., port=..., channel=...)`.

Why socketcand: the client ships with python-can (no extra package, unlike python-can-remote), the
protocol is the one the Linux socketcand daemon speaks, so any socketcand tool can listen in, and
TCP binds to 127.0.0.1 (python-can's `udp_multicast` bus cannot be kept off the network). The bus
is the server: a frame sent here goes to every client, a frame a client sends comes out of `recv()`
here and goes to every other client.

What the python-can client needs (DESIGN.md, measured): each handshake reply (`< hi >`, then
`< ok >` to `< open bus >`, then `< ok >` to `< rawmode >`) arrives as a read of its own, and frame
data is one run of hex digits. A client therefore gets frames only `FRAME_GUARD_S` after its last
`< ok >`, so that the reply is not read together with the first frames. Sockets are non-blocking: a
client that stops reading is buffered up to `MAX_BUFFERED_BYTES` and then dropped, never blocking
the node.
"""

from __future__ import annotations

import queue
import selectors
import socket
import threading
import time

import can

DEFAULT_PORT = 29536
FRAME_GUARD_S = 0.1
"""Frames reach a new client only this long after its rawmode `< ok >`."""
MAX_BUFFERED_BYTES = 1 << 20
"""A client with more unsent output than this (about 25 000 frames) is dropped."""


def frame_line(msg: can.Message) -> bytes:
    """A frame as socketcand sends it in raw mode: `< frame ID SECONDS.USECONDS HEXDATA >`."""
    can_id = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    if msg.is_error_frame:
        return f"< error {msg.arbitration_id:08X} {msg.timestamp:.6f} >".encode("ascii")
    return f"< frame {can_id} {msg.timestamp:.6f} {bytes(msg.data).hex().upper()} >".encode("ascii")


def parse_send(words: list[str], channel: str) -> can.Message | None:
    """A client's `< send ID DLC B0 B1 ... >` as a message, None when it is malformed."""
    try:
        can_id, dlc = int(words[1], 16), int(words[2], 16)
        data = bytes(int(b, 16) for b in words[3:])
    except (IndexError, ValueError):
        return None
    if dlc != len(data) or dlc > 8 or can_id > 0x1FFFFFFF:
        return None
    return can.Message(timestamp=time.time(), arbitration_id=can_id, is_extended_id=len(words[1]) > 3,
                       data=data, channel=channel, is_rx=True)


class _Client:
    """One TCP connection: its handshake state, input buffer and unsent output."""

    def __init__(self, sock: socket.socket):
        self.sock = sock
        self.state = "open"  # "open" → "bcm" (bus opened) → "raw"
        self.inbox = b""
        self.outbox = bytearray()
        self.ready_at = float("inf")  # time from which it gets frames
        self.lock = threading.Lock()
        self.closed = False

    def write(self, data: bytes) -> bool:
        """Queue and try to send; False when the client must be dropped (gone or not reading)."""
        with self.lock:
            if self.closed:
                return False
            if not self.outbox:
                try:
                    sent = self.sock.send(data)
                except BlockingIOError:
                    sent = 0
                except OSError:
                    return False
                data = data[sent:]
            self.outbox += data
            return len(self.outbox) <= MAX_BUFFERED_BYTES

    def flush(self) -> bool:
        with self.lock:
            try:
                sent = self.sock.send(self.outbox)
            except BlockingIOError:
                return True
            except OSError:
                return False
            del self.outbox[:sent]
            return True


class SocketcandServerBus(can.BusABC):
    """A python-can bus whose wire is the clients of the socketcand server it runs on host:port.

    port 0 lets the OS choose; `address` is where it listens. Raises OSError (the OS's words) when
    the address cannot be bound.
    """

    def __init__(self, channel: str = "can0", host: str = "127.0.0.1", port: int = DEFAULT_PORT, **kwargs):
        self._listener = socket.create_server((host, port))
        self._listener.setblocking(False)
        self.address: tuple[str, int] = self._listener.getsockname()[:2]
        self.channel_info = f"socketcand server for {channel} on {self.address[0]}:{self.address[1]}"
        self._bus_name = channel
        self._rx: queue.SimpleQueue[can.Message] = queue.SimpleQueue()
        self._clients: list[_Client] = []
        self._clients_lock = threading.Lock()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._stopping = False
        self.bad_commands = 0  # client lines that were not valid socketcand commands
        self._selector = selectors.DefaultSelector()
        self._selector.register(self._listener, selectors.EVENT_READ, None)
        self._selector.register(self._wake_r, selectors.EVENT_READ, None)
        self._thread = threading.Thread(target=self._serve, name="socketcand-server", daemon=True)
        self._thread.start()
        super().__init__(channel=channel, **kwargs)

    @property
    def n_clients(self) -> int:
        """Clients in raw mode (receiving frames)."""
        with self._clients_lock:
            return sum(c.state == "raw" for c in self._clients)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Put a frame on the bus: every client in raw mode gets it."""
        self._broadcast(frame_line(msg), exclude=None)

    def send_batch(self, msgs: list[can.Message]) -> None:
        """Put several frames on the bus in one write to each client (one TCP segment, not one each)."""
        if msgs:
            self._broadcast(b"".join(frame_line(m) for m in msgs), exclude=None)

    def _recv_internal(self, timeout: float | None):
        try:
            if timeout is not None and timeout <= 0:
                return self._rx.get_nowait(), False
            return self._rx.get(timeout=timeout), False
        except queue.Empty:
            return None, False

    def shutdown(self) -> None:
        if self._stopping:
            return
        self._stopping = True
        self._wake()
        self._thread.join(timeout=2.0)
        with self._clients_lock:
            for c in self._clients:  # what was sent before the stop still goes out (the last heartbeat)
                with c.lock:
                    try:
                        c.sock.settimeout(0.5)
                        c.sock.sendall(c.outbox)
                    except OSError:
                        pass
                c.sock.close()
            self._clients.clear()
        self._listener.close()
        self._wake_r.close()
        self._wake_w.close()
        self._selector.close()
        super().shutdown()

    def _wake(self) -> None:
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass

    def _broadcast(self, line: bytes, exclude: _Client | None) -> None:
        now = time.monotonic()
        with self._clients_lock:
            clients = [c for c in self._clients if c is not exclude and c.state == "raw" and now >= c.ready_at]
        backlog = False
        for c in clients:
            if not c.write(line):
                self._drop(c)
            backlog |= bool(c.outbox)
        if backlog:
            self._wake()  # the server thread watches for writability

    def _drop(self, c: _Client) -> None:
        with c.lock:
            c.closed = True
        with self._clients_lock:
            if c in self._clients:
                self._clients.remove(c)
        self._wake()

    def _serve(self) -> None:
        registered: dict[_Client, int] = {}
        while not self._stopping:
            with self._clients_lock:
                clients = list(self._clients)
            for c in list(registered):  # follow drops, and writability for clients with a backlog
                if c not in clients:
                    self._selector.unregister(c.sock)
                    c.sock.close()
                    del registered[c]
            for c in clients:
                events = selectors.EVENT_READ | (selectors.EVENT_WRITE if c.outbox else 0)
                if registered.get(c) != events:
                    if c in registered:
                        self._selector.modify(c.sock, events, c)
                    else:
                        self._selector.register(c.sock, events, c)
                    registered[c] = events
            for key, events in self._selector.select(timeout=0.5):
                if key.fileobj is self._listener:
                    self._accept()
                elif key.fileobj is self._wake_r:
                    try:
                        self._wake_r.recv(4096)
                    except BlockingIOError:
                        pass
                else:
                    c = key.data
                    if events & selectors.EVENT_WRITE and not c.flush():
                        self._drop(c)
                    elif events & selectors.EVENT_READ:
                        self._read(c)

    def _accept(self) -> None:
        try:
            sock, _ = self._listener.accept()
        except BlockingIOError:
            return
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setblocking(False)
        c = _Client(sock)
        with self._clients_lock:
            self._clients.append(c)
        c.write(b"< hi >")

    def _read(self, c: _Client) -> None:
        try:
            data = c.sock.recv(65536)
        except BlockingIOError:
            return
        except OSError:
            data = b""
        if not data:
            self._drop(c)
            return
        c.inbox += data
        while True:
            start, end = c.inbox.find(b"<"), c.inbox.find(b">")
            if start < 0 or end < 0:
                if start < 0:
                    c.inbox = b""
                break
            if end < start:
                c.inbox = c.inbox[start:]
                continue
            words = c.inbox[start + 1:end].decode("ascii", "replace").split()
            c.inbox = c.inbox[end + 1:]
            self._command(c, words)

    def _command(self, c: _Client, words: list[str]) -> None:
        verb = words[0] if words else ""
        if c.state == "open" and verb == "open":
            if len(words) == 2 and words[1] == self._bus_name:
                c.state = "bcm"
                c.write(b"< ok >")
            else:
                c.write(b"< error could not open bus >")
        elif c.state == "bcm" and verb == "rawmode":
            c.state = "raw"
            c.ready_at = time.monotonic() + FRAME_GUARD_S
            c.write(b"< ok >")
        elif c.state == "raw" and verb == "send":
            msg = parse_send(words, self._bus_name)
            if msg is None:
                self.bad_commands += 1
                return
            self._rx.put(msg)
            self._broadcast(frame_line(msg), exclude=c)
        elif verb == "echo":
            c.write(b"< echo >")
        else:
            self.bad_commands += 1
