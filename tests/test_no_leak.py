"""Frames never leave the host on the default bus.

Two private network namespaces are joined by a veth pair. In namespace A the veth end is the only
non-loopback interface and carries the default IPv6 route, so any multicast group wider than
interface-local WOULD go out on it. In namespace B a raw AF_PACKET socket counts every packet that
arrives on the far end. In A a child opens the project's default bus (``parse_bus_spec(None)``
with an empty python-can configuration) and sends frames; a receiver in A proves they were
delivered locally; B must count no UDP packet to that port.

Positive control, same test: python-can's default group ``ff15:…`` opened directly with
``can.Bus`` (bypassing the safety policy) in A; B must see its packets, which proves the probe
works. Every frame is sent from inside namespace A only: each sending child checks that its network
namespace differs from the test's own before it opens a socket, and refuses otherwise.

This file doubles as the children's script: ``python test_no_leak.py sniff|recv|send ...``.
"""

from __future__ import annotations

import json
import os
import secrets
import select
import shutil
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ARB_ID = 0x5A5
N_FRAMES = 200
PYTHON_CAN_DEFAULT_GROUP = "ff15:7079:7468:6f6e:6465:6d6f:6d63:6173"
VETH_A, VETH_B = "hilvA", "hilvB"


# =============================================================================================
# children (run inside the namespaces)


def _netns_inode() -> int:
    return os.stat("/proc/self/ns/net").st_ino


def _guard(parent_ns: int) -> None:
    """Refuse to send anything from the test's own (root) network namespace."""
    if _netns_inode() == parent_ns:
        print(json.dumps({"error": "child runs in the parent's network namespace"}), flush=True)
        sys.exit(3)
    names = sorted(os.listdir("/sys/class/net"))
    if names != sorted(["lo", VETH_A]):
        print(json.dumps({"error": f"unexpected interfaces {names}"}), flush=True)
        sys.exit(3)


def _isolate_python_can_config() -> None:
    """Empty python-can configuration: no CAN_* variables, no config file, empty can.rc."""
    import can
    import can.util

    for name in list(os.environ):
        if name.startswith("CAN_"):
            del os.environ[name]
    can.util.CONFIG_FILES[:] = [os.path.join(os.environ["HOME"], "can.conf")]
    can.rc.clear()


def _open(mode: str, port: int):
    import can

    if mode == "default":
        from hil.bus.config import open_bus, parse_bus_spec

        _isolate_python_can_config()
        cfg = parse_bus_spec(None, [f"port={port}"])
        return open_bus(cfg), cfg.describe(), cfg.channel
    if mode == "ff15":
        bus = can.Bus(interface="udp_multicast", channel=PYTHON_CAN_DEFAULT_GROUP, port=port,
                      fd=False)
        return bus, f"udp_multicast:{PYTHON_CAN_DEFAULT_GROUP} (port {port})", \
            PYTHON_CAN_DEFAULT_GROUP
    raise SystemExit(f"unknown mode {mode}")


def child_send(mode: str, port: int, n: int, parent_ns: int) -> None:
    import can

    _guard(parent_ns)
    bus, desc, channel = _open(mode, port)
    try:
        for i in range(n):
            bus.send(can.Message(arbitration_id=ARB_ID, data=struct.pack("<I", i),
                                 is_extended_id=False))
            time.sleep(0.001)
    finally:
        bus.shutdown()
    print(json.dumps({"sent": n, "bus": desc, "channel": channel}), flush=True)


def child_recv(mode: str, port: int, n: int, parent_ns: int) -> None:
    _guard(parent_ns)
    bus, desc, channel = _open(mode, port)
    print("ready", flush=True)
    got = 0
    deadline = time.monotonic() + 30.0
    last = None
    try:
        while got < n and time.monotonic() < deadline:
            # after the first frame, give up 3 s after the last one
            if last is not None and time.monotonic() - last > 3.0:
                break
            msg = bus.recv(timeout=0.2)
            if msg is not None and msg.arbitration_id == ARB_ID:
                got += 1
                last = time.monotonic()
    finally:
        bus.shutdown()
    print(json.dumps({"received": got, "bus": desc, "channel": channel}), flush=True)


def _udp_dport(frame: bytes) -> int | None:
    """Destination port of an Ethernet/IPv6/UDP frame (walking extension headers), else None."""
    if len(frame) < 14 + 40 or frame[12:14] != b"\x86\xdd":
        return None
    nxt = frame[14 + 6]
    off = 14 + 40
    for _ in range(8):
        if nxt == 17:
            if len(frame) < off + 4:
                return None
            return struct.unpack_from("!H", frame, off + 2)[0]
        if nxt in (0, 43, 60) and len(frame) >= off + 2:  # hop-by-hop, routing, destination
            nxt, length = frame[off], frame[off + 1]
            off += 8 + 8 * length
        elif nxt == 44 and len(frame) >= off + 8:  # fragment
            nxt = frame[off]
            off += 8
        else:
            return None
    return None


def child_sniff(iface: str, port: int) -> None:
    """Count every packet arriving on ``iface`` until a line arrives on stdin."""
    eth_p_all = 0x0003
    sock = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(eth_p_all))
    sock.bind((iface, 0))
    print("ready", flush=True)
    counts = {"packets": 0, "ipv6": 0, "udp": 0, "udp_to_port": 0}
    stdin = sys.stdin.fileno()
    while True:
        ready, _, _ = select.select([sock, stdin], [], [], 1.0)
        if sock in ready:
            frame, addr = sock.recvfrom(65535)
            if addr[2] == socket.PACKET_OUTGOING:
                continue
            counts["packets"] += 1
            if frame[12:14] == b"\x86\xdd":
                counts["ipv6"] += 1
            dport = _udp_dport(frame)
            if dport is not None:
                counts["udp"] += 1
                if dport == port:
                    counts["udp_to_port"] += 1
        if stdin in ready:
            break
    sock.close()
    print(json.dumps(counts), flush=True)


def _child_main(argv: list[str]) -> None:
    role = argv[0]
    if role == "sniff":
        child_sniff(argv[1], int(argv[2]))
    elif role == "send":
        child_send(argv[1], int(argv[2]), int(argv[3]), int(argv[4]))
    elif role == "recv":
        child_recv(argv[1], int(argv[2]), int(argv[3]), int(argv[4]))
    else:
        raise SystemExit(f"unknown role {role}")


if __name__ == "__main__":
    sys.path.insert(0, str(REPO))
    _child_main(sys.argv[1:])
    sys.exit(0)


# =============================================================================================
# the test

import pytest  # noqa: E402

pytestmark = pytest.mark.netns


def _not_permitted(text: str) -> bool:
    """Whether a failure is the machine refusing namespaces (a skip), not something broken (a failure)."""
    return any(w in text for w in ("Operation not permitted", "Permission denied", "EPERM"))


def _run(*args: str) -> None:
    proc = subprocess.run(args, capture_output=True, text=True, timeout=30)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(args)}: {proc.stderr.strip() or proc.returncode}")


@pytest.fixture
def netns_pair(tmp_path):
    """Namespaces (A, B) joined by veth hilvA <-> hilvB; A routes IPv6 default via the veth."""
    if os.geteuid() != 0:
        pytest.skip("needs root to create network namespaces")
    if shutil.which("ip") is None:
        pytest.skip("iproute2 'ip' is not available")
    if not hasattr(socket, "AF_PACKET"):
        pytest.skip("AF_PACKET raw sockets are not available")
    tag = secrets.token_hex(4)
    ns_a, ns_b = f"hilleakA{tag}", f"hilleakB{tag}"
    created = []
    try:
        try:
            for ns in (ns_a, ns_b):
                _run("ip", "netns", "add", ns)
                created.append(ns)
            # created directly inside A, peer moved straight into B: never in the root namespace
            _run("ip", "-n", ns_a, "link", "add", VETH_A, "type", "veth", "peer", "name", VETH_B,
                 "netns", ns_b)
            for ns, dev, addr in ((ns_a, VETH_A, "fe80::a"), (ns_b, VETH_B, "fe80::b")):
                _run("ip", "-n", ns, "link", "set", dev, "addrgenmode", "none")
                _run("ip", "-n", ns, "link", "set", "lo", "up")
                _run("ip", "-n", ns, "-6", "addr", "add", f"{addr}/64", "dev", dev, "nodad")
                _run("ip", "-n", ns, "link", "set", dev, "up")
            _run("ip", "-n", ns_a, "-6", "route", "add", "default", "via", "fe80::b",
                 "dev", VETH_A)
            _run("ip", "netns", "exec", ns_a, "true")
        except (RuntimeError, OSError, subprocess.SubprocessError) as exc:
            if _not_permitted(str(exc)):
                pytest.skip(f"this machine does not permit private network namespaces: {exc}")
            pytest.fail(f"setting up the private network namespaces failed: {exc}")
        yield ns_a, ns_b
    finally:
        for ns in created:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=30)


def _child_env(home: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    env["HOME"] = str(home)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _spawn(ns: str, env: dict[str, str], *args: str, stdin=None) -> subprocess.Popen:
    return subprocess.Popen(
        ["ip", "netns", "exec", ns, sys.executable, __file__, *args],
        stdin=stdin, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )


def _await_ready(proc: subprocess.Popen, what: str, timeout: float = 30.0) -> None:
    ready, _, _ = select.select([proc.stdout], [], [], timeout)
    line = proc.stdout.readline() if ready else ""
    if line.strip() != "ready":
        proc.kill()
        _, err = proc.communicate(timeout=10)
        raise AssertionError(f"{what} did not start: {line!r} {err}")


def _last_json(text: str) -> dict:
    lines = [ln for ln in text.splitlines() if ln.startswith("{")]
    assert lines, f"no result from child: {text!r}"
    return json.loads(lines[-1])


def _trial(ns_a: str, ns_b: str, env: dict[str, str], mode: str, port: int) -> dict:
    """Sniff on B, receive and send on A; return the sniffer's and receiver's counts."""
    parent_ns = str(_netns_inode())
    procs: list[subprocess.Popen] = []
    try:
        sniffer = _spawn(ns_b, env, "sniff", VETH_B, str(port), stdin=subprocess.PIPE)
        procs.append(sniffer)
        _await_ready(sniffer, "sniffer")
        receiver = _spawn(ns_a, env, "recv", mode, str(port), str(N_FRAMES), parent_ns)
        procs.append(receiver)
        _await_ready(receiver, "receiver")
        send = subprocess.run(
            ["ip", "netns", "exec", ns_a, sys.executable, __file__, "send", mode, str(port),
             str(N_FRAMES), parent_ns],
            capture_output=True, text=True, env=env, timeout=120,
        )
        assert send.returncode == 0, f"sender failed: {send.stdout} {send.stderr}"
        sent = _last_json(send.stdout)
        out, err = receiver.communicate(timeout=60)
        assert receiver.returncode == 0, f"receiver failed: {out} {err}"
        received = _last_json(out)
        time.sleep(0.5)  # let the last packets reach the far end
        out, err = sniffer.communicate("stop\n", timeout=30)
        assert sniffer.returncode == 0, f"sniffer failed: {out} {err}"
        wire = _last_json(out)
        return {"sent": sent, "received": received, "wire": wire}
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)


def test_default_bus_frames_never_leave_the_host(netns_pair, tmp_path):
    from hil.bus.config import INTERFACE_LOCAL_GROUP

    ns_a, ns_b = netns_pair
    env = _child_env(tmp_path)

    # the project's default bus
    default = _trial(ns_a, ns_b, env, "default", 47311)
    assert default["sent"]["channel"] == INTERFACE_LOCAL_GROUP, default
    assert default["sent"]["sent"] == N_FRAMES
    assert default["received"]["received"] > 0, f"not delivered locally: {default}"
    assert default["wire"]["udp_to_port"] == 0, f"frames reached the wire: {default}"

    # positive control: python-can's default group does reach the far end
    control = _trial(ns_a, ns_b, env, "ff15", 47312)
    assert control["received"]["received"] > 0, f"control not delivered locally: {control}"
    assert control["wire"]["udp_to_port"] > 0, f"probe saw nothing: {control}"

    print(f"\ndefault bus: {default}\ncontrol ff15: {control}")


def test_udp_header_parser():
    eth = b"\x00" * 12 + b"\x86\xdd"
    ip6 = bytearray(40)
    ip6[6] = 17
    udp = struct.pack("!HHHH", 1234, 47311, 8, 0)
    assert _udp_dport(eth + bytes(ip6) + udp) == 47311
    ip6[6] = 0  # hop-by-hop header, then UDP
    hbh = bytes([17, 0]) + b"\x00" * 6
    assert _udp_dport(eth + bytes(ip6) + hbh + udp) == 47311
    ip6[6] = 58  # ICMPv6 (MLD, router solicitation): not UDP
    assert _udp_dport(eth + bytes(ip6) + udp) is None
    assert _udp_dport(b"\x00" * 12 + b"\x08\x00" + b"\x00" * 60) is None


_LOOPBACK_ONLY_CHILD = r"""
import can
from hil.bus.config import open_bus, parse_bus_spec, with_fresh_port
from hil.errors import BusConfigError
try:
    cfg = with_fresh_port(parse_bus_spec("udp_multicast:ff11::e45:6869:6c00"))
    a, b = open_bus(cfg), open_bus(cfg)
except BusConfigError as exc:
    print("refused:", exc)
else:
    a.send(can.Message(arbitration_id=0x11, data=b"x", is_extended_id=False))
    msg = b.recv(5.0)
    print("delivered" if msg is not None and msg.arbitration_id == 0x11 else "lost")
    a.shutdown(); b.shutdown()
"""


def _in_private_netns(setup: str, tmp_path) -> str:
    if os.geteuid() != 0 or shutil.which("unshare") is None or shutil.which("ip") is None:
        pytest.skip("needs root, unshare and ip")
    proc = subprocess.run(
        ["unshare", "-n", "sh", "-c", f'{setup} && exec "$0" -c "$1"', sys.executable,
         _LOOPBACK_ONLY_CHILD],
        capture_output=True, text=True, timeout=60, env=_child_env(tmp_path),
    )
    if proc.returncode != 0 and "unshare" in proc.stderr:
        if _not_permitted(proc.stderr):
            pytest.skip(f"this machine does not permit unshare -n: {proc.stderr.strip()}")
        pytest.fail(f"unshare -n failed: {proc.stderr.strip()}")
    return proc.stdout


def test_loopback_only_namespace_needs_a_group_route(tmp_path):
    """With only lo, joining the group fails (no route): a BusConfigError with the fix."""
    out = _in_private_netns("ip link set lo up", tmp_path)
    assert "refused:" in out, out
    assert "ip -6 route add ff11::/16 dev lo" in out


def test_loopback_only_namespace_with_group_route_delivers(tmp_path):
    out = _in_private_netns("ip link set lo up && ip -6 route add ff11::/16 dev lo", tmp_path)
    assert out.strip() == "delivered", out
