"""The same bus tests on SocketCAN's vcan0, where the kernel has it; skipped with the reason here.

To run them on Linux: `sudo modprobe vcan && sudo ip link add dev vcan0 type vcan && sudo ip link set up vcan0`.
"""

import itertools
import re
import socket
import subprocess
import sys
import time

import can
import pytest

from drivers.can_daq import CanDaq
from drivers.codec import FrameCodec, load_database


def _no_vcan0() -> str | None:
    """Why vcan0 cannot be used here, or None."""
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no AF_CAN"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return f"no SocketCAN in this kernel ({exc.strerror})"
    try:
        s.bind(("vcan0",))
    except OSError as exc:
        return f"no vcan0 ({exc.strerror}): ip link add dev vcan0 type vcan && ip link set up vcan0"
    finally:
        s.close()
    return None


pytestmark = pytest.mark.skipif(_no_vcan0() is not None, reason=f"vcan0 tests: {_no_vcan0()}")


def test_every_message_round_trips_over_vcan0():
    db = load_database()
    tx_codec, rx_codec = FrameCodec(receives=()), FrameCodec(receives=tuple(m.name for m in db.messages))
    with can.Bus(interface="socketcan", channel="vcan0") as tx, can.Bus(interface="socketcan", channel="vcan0") as rx:
        for message, _ in itertools.product(db.messages, range(3)):
            values = {s.name: s.minimum + 0.37 * (s.maximum - s.minimum)
                      for s in message.signals if s.name not in ("Counter", "Checksum")}
            tx.send(tx_codec.encode(message.name, values))
            received = rx.recv(timeout=1.0)
            assert received is not None, message.name
            name, decoded = rx_codec.decode(received)
            assert name == message.name
            for s in message.signals:
                if s.name in values:
                    got = getattr(decoded[s.name], "value", decoded[s.name])
                    assert got == pytest.approx(values[s.name], abs=abs(s.scale) / 2 + 1e-12), s.name
    assert not any(rx_codec.errors.values()), rx_codec.errors


def test_rig_node_on_vcan0_in_another_process():
    """`vdlm-hil rig --interface socketcan --channel vcan0` and the `can` backend on vcan0: the
    rig's frames arrive fresh with no errors, the node takes the commands, SIGTERM stops it."""
    node = subprocess.Popen([sys.executable, "-m", "vdlm_hil.cli", "rig", "--interface", "socketcan",
                             "--channel", "vcan0"], stdout=subprocess.PIPE, text=True)
    try:
        assert "socketcan vcan0" in node.stdout.readline()
        with CanDaq("socketcan", "vcan0") as daq:
            deadline = time.monotonic() + 10
            fresh = 0
            while time.monotonic() < deadline and fresh < 500:
                m = daq.read(0.0, 1e-3)
                fresh += bool(m.fresh.all())
                daq.write(0.0, 1e-3, 0.0)
                time.sleep(1e-3)
            assert fresh >= 500 and m.rig_alive
            assert not any(m.errors.values()), m.errors
    finally:
        node.terminate()
        out, _ = node.communicate(timeout=10)
    assert node.returncode == 0 and "stopped after" in out
    assert int(re.search(r"(\d+) valve commands", out).group(1)) >= 500
