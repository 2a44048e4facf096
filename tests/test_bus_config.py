"""Bus specification parsing, python-can configuration, safety policy and opening the bus.

Wide multicast groups are only ever passed to ``check_safety`` (or refused by ``open_bus`` before
any socket exists); nothing here sends on a group that could leave the host.
"""

from __future__ import annotations

import argparse
import ipaddress
import time

import can
import can.util
import pytest

from hil.bus.args import add_bus_arguments, bus_config_from_args
from hil.bus.config import (
    INTERFACE_LOCAL_GROUP,
    PYTHON_CAN_DEFAULT_GROUP,
    BusConfig,
    check_safety,
    fresh_port,
    open_bus,
    parse_bus_spec,
    with_fresh_port,
)
from hil.errors import BusConfigError, HilError

CAN_ENV = ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG")


@pytest.fixture(autouse=True)
def empty_python_can_config(monkeypatch, tmp_path):
    """No python-can configuration from the environment, config files or can.rc."""
    for name in CAN_ENV:
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setattr(can.util, "CONFIG_FILES", [str(tmp_path / "can.conf")])
    monkeypatch.setattr(can, "rc", {})
    return tmp_path


# ---------------------------------------------------------------------------------------------
# parsing


@pytest.mark.parametrize(
    "spec, interface, channel",
    [
        ("udp_multicast:ff11::1", "udp_multicast", "ff11::1"),
        (f"udp_multicast:{INTERFACE_LOCAL_GROUP}", "udp_multicast", INTERFACE_LOCAL_GROUP),
        ("udp_multicast:ff15:7079:7468:6f6e:6465:6d6f:6d63:6173", "udp_multicast",
         PYTHON_CAN_DEFAULT_GROUP),
        ("socketcan:vcan0", "socketcan", "vcan0"),
        ("virtual", "virtual", None),
        ("virtual:", "virtual", None),
        ("virtual:bench", "virtual", "bench"),
        ("pcan:PCAN_USBBUS1", "pcan", "PCAN_USBBUS1"),
        (" socketcan : can0 ", "socketcan", "can0"),
    ],
)
def test_spec_split_on_first_colon(spec, interface, channel):
    cfg = parse_bus_spec(spec)
    assert cfg.interface == interface
    assert cfg.channel == channel
    assert cfg.options == {}


def test_options_are_typed():
    cfg = parse_bus_spec(
        "pcan:PCAN_USBBUS1",
        ["bitrate=500000", "fd=false", "receive_own=True", "sjw=0x10", "gain=1.5",
         "tiny=1e-3", "neg=-3", "name=abc", "empty="],
    )
    assert cfg.options == {
        "bitrate": 500000, "fd": False, "receive_own": True, "sjw": 16, "gain": 1.5,
        "tiny": 1e-3, "neg": -3, "name": "abc", "empty": "",
    }
    assert isinstance(cfg.options["bitrate"], int) and not isinstance(cfg.options["bitrate"], bool)


def test_option_value_may_contain_equals():
    cfg = parse_bus_spec("virtual", ["note=a=b"])
    assert cfg.options == {"note": "a=b"}


@pytest.mark.parametrize("bad", ["port", "=5", "1x=2", "a b=1", ""])
def test_malformed_option_names_it(bad):
    with pytest.raises(BusConfigError) as info:
        parse_bus_spec("virtual", [bad])
    assert repr(bad) in str(info.value)
    assert "KEY=VALUE" in str(info.value)


def test_interface_as_option_refused():
    with pytest.raises(BusConfigError, match="--bus"):
        parse_bus_spec("virtual", ["channel=x"])


def test_unknown_interface_lists_valid_names():
    with pytest.raises(BusConfigError) as info:
        parse_bus_spec("vcan0")
    msg = str(info.value)
    assert "'vcan0'" in msg
    for name in ("udp_multicast", "socketcan", "virtual", "pcan"):
        assert name in msg
    assert isinstance(info.value, HilError)


def test_unknown_interface_suggests_close_match():
    with pytest.raises(BusConfigError, match="did you mean 'socketcan'"):
        parse_bus_spec("socketcn:vcan0")


@pytest.mark.parametrize("spec", ["", ":ff11::1", "   "])
def test_empty_interface_refused(spec):
    with pytest.raises(BusConfigError):
        parse_bus_spec(spec)


def test_udp_multicast_option_typo_refused():
    # python-can would silently ignore "prot" and use its default port 43113
    with pytest.raises(BusConfigError, match="prot"):
        parse_bus_spec(f"udp_multicast:{INTERFACE_LOCAL_GROUP}", ["prot=50123"])


@pytest.mark.parametrize("port", ["0", "70000", "abc", "true"])
def test_udp_multicast_bad_port_refused(port):
    with pytest.raises(BusConfigError, match="port"):
        parse_bus_spec(f"udp_multicast:{INTERFACE_LOCAL_GROUP}", [f"port={port}"])


# ---------------------------------------------------------------------------------------------
# default and python-can configuration


def test_default_is_interface_local_udp_multicast():
    cfg = parse_bus_spec(None)
    assert cfg == BusConfig("udp_multicast", INTERFACE_LOCAL_GROUP, {})
    check_safety(cfg, allow_network=False)


def test_default_with_options():
    cfg = parse_bus_spec(None, ["port=50123"])
    assert cfg == BusConfig("udp_multicast", INTERFACE_LOCAL_GROUP, {"port": 50123})


def test_interface_local_group_constant():
    addr = ipaddress.IPv6Address(INTERFACE_LOCAL_GROUP)
    assert addr.is_multicast
    assert addr.packed[1] & 0x0F == 1


def test_python_can_env_vars(monkeypatch):
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "hilbench")
    monkeypatch.setenv("CAN_BITRATE", "500000")
    cfg = parse_bus_spec(None)
    assert cfg.interface == "virtual"
    assert cfg.channel == "hilbench"
    assert cfg.options == {"bitrate": 500000}


def test_python_can_env_interface_only(monkeypatch):
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    cfg = parse_bus_spec(None, ["x=1"])
    assert cfg.interface == "virtual"
    assert cfg.channel is None
    assert cfg.options == {"x": 1}


def test_python_can_env_channel_without_interface_uses_project_default(monkeypatch):
    monkeypatch.setenv("CAN_CHANNEL", "vcan0")
    cfg = parse_bus_spec(None)
    assert cfg.interface == "udp_multicast"
    assert cfg.channel == INTERFACE_LOCAL_GROUP


def test_python_can_env_unknown_interface(monkeypatch):
    monkeypatch.setenv("CAN_INTERFACE", "virtul")
    with pytest.raises(BusConfigError) as info:
        parse_bus_spec(None)
    assert "virtul" in str(info.value)
    assert "did you mean 'virtual'" in str(info.value)
    assert "udp_multicast" in str(info.value)


def test_python_can_config_file(empty_python_can_config):
    (empty_python_can_config / "can.conf").write_text(
        "[default]\ninterface = udp_multicast\nchannel = ff11::abcd\nport = 50999\n"
    )
    cfg = parse_bus_spec(None)
    assert cfg == BusConfig("udp_multicast", "ff11::abcd", {"port": 50999})


def test_python_can_config_explicit_options_win(monkeypatch):
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_BITRATE", "500000")
    cfg = parse_bus_spec(None, ["bitrate=250000"])
    assert cfg.options["bitrate"] == 250000


def test_explicit_spec_ignores_python_can_config(monkeypatch):
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_BITRATE", "500000")
    cfg = parse_bus_spec("socketcan:vcan0")
    assert cfg == BusConfig("socketcan", "vcan0", {})


# ---------------------------------------------------------------------------------------------
# safety


@pytest.mark.parametrize(
    "channel", [INTERFACE_LOCAL_GROUP, "ff11::1", "ff01::1", "ff31::1", "FF11::E45:6869:6C00"]
)
def test_interface_local_accepted(channel):
    check_safety(BusConfig("udp_multicast", channel, {}), allow_network=False)
    check_safety(BusConfig("udp_multicast", channel, {"hop_limit": 1}), allow_network=False)


WIDE = [
    PYTHON_CAN_DEFAULT_GROUP,
    "ff02::1",
    "ff05::1",
    "ff0e::1",
    "ff12::1",
    "239.74.163.2",
    "224.0.0.1",
    "224.0.0.251",
    None,
]


@pytest.mark.parametrize("channel", WIDE)
def test_wide_groups_refused(channel):
    cfg = BusConfig("udp_multicast", channel, {})
    with pytest.raises(BusConfigError) as info:
        check_safety(cfg, allow_network=False)
    msg = str(info.value)
    assert "--allow-network" in msg
    assert "network" in msg.replace("--allow-network", "")


def test_missing_channel_names_python_can_default():
    with pytest.raises(BusConfigError, match=PYTHON_CAN_DEFAULT_GROUP):
        check_safety(BusConfig("udp_multicast", None, {}), allow_network=False)


@pytest.mark.parametrize("channel", WIDE)
def test_wide_groups_accepted_with_allow_network(channel):
    # check only: nothing is opened or sent on these groups
    check_safety(BusConfig("udp_multicast", channel, {}), allow_network=True)


@pytest.mark.parametrize("channel", ["fe80::1", "::1", "127.0.0.1", "localhost", "not-an-address"])
def test_non_multicast_or_unverifiable_refused(channel):
    with pytest.raises(BusConfigError):
        check_safety(BusConfig("udp_multicast", channel, {}), allow_network=False)


def test_hop_limit_above_one_refused():
    cfg = BusConfig("udp_multicast", INTERFACE_LOCAL_GROUP, {"hop_limit": 2})
    with pytest.raises(BusConfigError, match="hop_limit"):
        check_safety(cfg, allow_network=False)
    check_safety(cfg, allow_network=True)


@pytest.mark.parametrize("spec", ["socketcan:vcan0", "virtual", "pcan:PCAN_USBBUS1"])
def test_other_interfaces_pass_safety(spec):
    check_safety(parse_bus_spec(spec), allow_network=False)


def test_open_bus_refuses_wide_group_before_opening(monkeypatch):
    opened = []
    monkeypatch.setattr(can, "Bus", lambda *a, **k: opened.append(k))
    with pytest.raises(BusConfigError, match="--allow-network"):
        open_bus(BusConfig("udp_multicast", PYTHON_CAN_DEFAULT_GROUP, {"port": 50000}))
    with pytest.raises(BusConfigError):
        open_bus(BusConfig("udp_multicast", "239.74.163.2", {}))
    assert opened == []


def test_open_bus_kwargs(monkeypatch):
    seen = []
    monkeypatch.setattr(can, "Bus", lambda **k: seen.append(k) or "bus")
    open_bus(BusConfig("udp_multicast", INTERFACE_LOCAL_GROUP, {"port": 5000, "bitrate": 500000}),
             receive_own_messages=True)
    open_bus(BusConfig("virtual", "x", {}), receive_own_messages=True)
    open_bus(BusConfig("virtual", None, {}))
    assert seen[0] == {"interface": "udp_multicast", "channel": INTERFACE_LOCAL_GROUP,
                       "port": 5000, "fd": True}  # so that a node sees, and counts, CAN FD frames
    assert seen[1] == {"interface": "virtual", "channel": "x", "receive_own_messages": True}
    assert seen[2] == {"interface": "virtual"}


# ---------------------------------------------------------------------------------------------
# open_bus error wrapping


def test_open_bus_socketcan_missing_channel_is_bus_config_error():
    with pytest.raises(BusConfigError) as info:
        open_bus(parse_bus_spec("socketcan:nosuchcan0"))
    msg = str(info.value)
    assert "socketcan" in msg
    assert "nosuchcan0" in msg
    assert "Hint:" in msg
    assert info.value.__cause__ is not None


def test_open_bus_missing_driver_is_bus_config_error():
    with pytest.raises(BusConfigError) as info:
        open_bus(parse_bus_spec("serial:/dev/nonexistent-hil-tty"))
    assert "serial" in str(info.value)
    assert "/dev/nonexistent-hil-tty" in str(info.value)


@pytest.mark.parametrize(
    "exc",
    [
        can.CanInitializationError("init failed"),
        can.CanInterfaceNotImplementedError("no driver"),
        OSError(19, "No such device"),
        ImportError("No module named 'vendorlib'"),
        ValueError("bad kwarg"),
        TypeError("unexpected keyword"),
        RuntimeError("msgpack is not installed"),
    ],
)
def test_open_bus_wraps_driver_exceptions(monkeypatch, exc):
    def fail(**kwargs):
        raise exc

    monkeypatch.setattr(can, "Bus", fail)
    with pytest.raises(BusConfigError) as info:
        open_bus(BusConfig("kvaser", "0", {"bitrate": 500000}))
    msg = str(info.value)
    assert "kvaser" in msg and "channel 0" in msg
    assert str(exc).strip(".") in msg
    assert info.value.__cause__ is exc


def test_open_bus_vcan_hint(monkeypatch):
    def fail(**kwargs):
        raise can.CanInitializationError("No such device")

    monkeypatch.setattr(can, "Bus", fail)
    with pytest.raises(BusConfigError, match="ip link add dev vcan0 type vcan"):
        open_bus(BusConfig("socketcan", "vcan0", {}))


# ---------------------------------------------------------------------------------------------
# ports


def test_fresh_ports_differ():
    ports = [fresh_port() for _ in range(20)]
    assert all(0 < p < 65536 for p in ports)
    assert len(set(ports)) >= 18  # the kernel picks at random; a rare repeat is allowed


def test_with_fresh_port():
    base = BusConfig("udp_multicast", INTERFACE_LOCAL_GROUP, {})
    a, b = with_fresh_port(base), with_fresh_port(base)
    assert isinstance(a.options["port"], int)
    assert base.options == {}
    assert a.interface == base.interface and a.channel == base.channel
    fixed = BusConfig("udp_multicast", INTERFACE_LOCAL_GROUP, {"port": 50123})
    assert with_fresh_port(fixed) == fixed
    other = BusConfig("socketcan", "vcan0", {})
    assert with_fresh_port(other) == other
    assert "port" in a.describe()
    del b


# ---------------------------------------------------------------------------------------------
# loopback delivery on the interface-local group (root namespace is fine: scope 1 never leaves)


def _drain(bus, arb_id, want, timeout):
    got = 0
    deadline = time.monotonic() + timeout
    while got < want and time.monotonic() < deadline:
        msg = bus.recv(timeout=0.2)
        if msg is not None and msg.arbitration_id == arb_id:
            got += 1
    return got


@pytest.mark.bus
def test_ports_isolate_runs_same_port_delivers():
    p, q = fresh_port(), fresh_port()
    while q == p:
        q = fresh_port()
    base = BusConfig("udp_multicast", INTERFACE_LOCAL_GROUP, {})
    sender = open_bus(base.with_options(port=p))
    same = open_bus(base.with_options(port=p))
    other = open_bus(base.with_options(port=q))
    try:
        assert sender.protocol == can.CanProtocol.CAN_FD  # receives FD frames too; the nodes send classic ones
        n = 20
        for i in range(n):
            sender.send(can.Message(arbitration_id=0x321, data=[i, 1, 2, 3], is_extended_id=False))
            time.sleep(0.001)
        assert _drain(same, 0x321, n, timeout=10.0) == n
        # the other port hears nothing, given ample time
        assert _drain(other, 0x321, 1, timeout=1.0) == 0
        # and the other way round
        other.send(can.Message(arbitration_id=0x322, data=[9], is_extended_id=False))
        assert _drain(same, 0x322, 1, timeout=1.0) == 0
    finally:
        for bus in (sender, same, other):
            bus.shutdown()


# ---------------------------------------------------------------------------------------------
# command line


def _parse(argv):
    parser = argparse.ArgumentParser()
    add_bus_arguments(parser)
    return parser.parse_args(argv)


@pytest.mark.parametrize(
    "cfg",
    [
        BusConfig("udp_multicast", INTERFACE_LOCAL_GROUP, {"port": 50123}),
        BusConfig("udp_multicast", "ff11::1", {"port": 1, "hop_limit": 0, "fd": True}),
        BusConfig("socketcan", "vcan0", {}),
        BusConfig("virtual", None, {"gain": 1.5, "flag": False, "name": "x y", "neg": -2}),
        BusConfig("pcan", "PCAN_USBBUS1", {"bitrate": 500000, "tiny": 1e-7}),
    ],
)
def test_to_args_round_trip(cfg):
    assert bus_config_from_args(_parse(cfg.to_args())) == cfg


def test_to_args_form():
    cfg = BusConfig("udp_multicast", INTERFACE_LOCAL_GROUP, {"port": 50123})
    assert cfg.to_args() == ["--bus", f"udp_multicast:{INTERFACE_LOCAL_GROUP}",
                             "--bus-option", "port=50123"]
    assert cfg.to_args(allow_network=True)[-1] == "--allow-network"


def test_to_args_pins_python_can_config(monkeypatch):
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "bench")
    cfg = parse_bus_spec(None)
    monkeypatch.delenv("CAN_INTERFACE")
    monkeypatch.delenv("CAN_CHANNEL")
    assert bus_config_from_args(_parse(cfg.to_args())) == cfg


def test_args_defaults_and_safety():
    ns = _parse([])
    assert ns.bus is None and ns.bus_options == [] and ns.allow_network is False
    assert bus_config_from_args(ns) == BusConfig("udp_multicast", INTERFACE_LOCAL_GROUP, {})
    wide = ["--bus", f"udp_multicast:{PYTHON_CAN_DEFAULT_GROUP}"]
    with pytest.raises(BusConfigError, match="--allow-network"):
        bus_config_from_args(_parse(wide))
    assert bus_config_from_args(_parse(wide + ["--allow-network"])).channel == (
        PYTHON_CAN_DEFAULT_GROUP
    )


def test_help_texts():
    parser = argparse.ArgumentParser()
    add_bus_arguments(parser)
    text = parser.format_help()
    for flag in ("--bus ", "--bus-option", "--allow-network", INTERFACE_LOCAL_GROUP):
        assert flag in text


def test_describe():
    assert parse_bus_spec("socketcan:vcan0").describe() == "socketcan:vcan0"
    text = BusConfig("udp_multicast", INTERFACE_LOCAL_GROUP, {"port": 50123}).describe()
    assert text == f"udp_multicast:{INTERFACE_LOCAL_GROUP} (port 50123)"
    assert PYTHON_CAN_DEFAULT_GROUP in BusConfig("udp_multicast", None, {}).describe()


def test_config_is_frozen_and_owns_its_options():
    opts = {"port": 1}
    cfg = BusConfig("udp_multicast", INTERFACE_LOCAL_GROUP, opts)
    opts["port"] = 2
    assert cfg.options == {"port": 1}
    with pytest.raises(AttributeError):
        cfg.interface = "virtual"  # type: ignore[misc]


@pytest.mark.parametrize("argv", [
    ["-i", "udp_multicast", "-c", "ff11::1", "--bus-kwargs", "port=5", "hop_limit=0"],
    ["--interface", "udp_multicast", "--channel", "ff11::1", "--bus-option", "port=5", "--bus-kwargs", "hop_limit=0"],
    ["--bus", "udp_multicast", "-c", "ff11::1", "--bus-kwargs", "port=5", "hop_limit=0"],
])
def test_python_can_spellings_of_the_bus_are_the_same_bus(argv):
    ours = ["--bus", "udp_multicast:ff11::1", "--bus-option", "port=5", "--bus-option", "hop_limit=0"]
    assert bus_config_from_args(_parse(argv)) == bus_config_from_args(_parse(ours)) == BusConfig(
        "udp_multicast", "ff11::1", {"port": 5, "hop_limit": 0})


@pytest.mark.parametrize("argv, message", [
    (["--bus", "virtual", "-i", "virtual"], "not both"),
    (["-c", "vcan0"], "-c/--channel needs -i/--interface"),
    (["--bus", "socketcan:vcan0", "-c", "vcan1"], "names a channel already"),
    (["-i", "udp_multicast", "-c", PYTHON_CAN_DEFAULT_GROUP], "--allow-network"),
])
def test_conflicting_or_unsafe_bus_spellings_are_refused(argv, message):
    with pytest.raises(BusConfigError, match=message):
        bus_config_from_args(_parse(argv))
