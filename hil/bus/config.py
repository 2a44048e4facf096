"""Bus specification, safety policy and opening the CAN bus.

The plant emulator and the controller firmware run as separate processes and talk only through CAN
frames on whatever bus python-can opens. This module turns a user's bus specification into a
:class:`BusConfig`, refuses configurations that would put frames on a real network unless the user
opted in, and opens the bus with every driver failure turned into a :class:`BusConfigError`.

Specification syntax: ``INTERFACE[:CHANNEL]`` plus ``KEY=VALUE`` options, for example
``udp_multicast:ff11::e45:6869:6c00`` with ``port=50123``, ``socketcan:vcan0``, ``virtual`` or
``pcan:PCAN_USBBUS1`` with ``bitrate=500000``. The spec is split on the *first* colon only, so IPv6
channels need no quoting.

Default bus: when no spec is given, python-can's own configuration is used (config files
``~/can.conf``, ``/etc/can.conf``, ``~/.can``, ``~/.canrc`` and the ``CAN_INTERFACE``,
``CAN_CHANNEL``, ``CAN_BITRATE``, ``CAN_CONFIG`` environment variables) if it names an interface.
Otherwise the project default is ``udp_multicast`` on :data:`INTERFACE_LOCAL_GROUP`.

Safety policy: frames never leave the host unless the user passes ``--allow-network``
(:mod:`hil.bus.safety`).
"""

from __future__ import annotations

import difflib
import ipaddress
import re
import socket
from collections.abc import Sequence
from dataclasses import dataclass, field

import can
import can.interfaces
import can.util

from hil.errors import BusConfigError

from .safety import INTERFACE_LOCAL_GROUP, PYTHON_CAN_DEFAULT_GROUP, UDP_MULTICAST, check_safety

#: Options the udp_multicast interface understands. Anything else would be ignored silently by
#: python-can (a typo in ``port`` would put two runs on the same default port), so it is refused.
#: ``bitrate``/``data_bitrate`` are accepted and ignored because python-can's CAN_BITRATE applies
#: to every interface.
_UDP_MULTICAST_OPTIONS = frozenset({"port", "hop_limit", "fd", "bitrate", "data_bitrate"})

_KEY_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_HEX_RE = re.compile(r"^[-+]?0[xX][0-9a-fA-F]+$")
_FLOAT_RE = re.compile(r"^[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?$")

# Keys of the python-can configuration that are not can.Bus keyword options of ours.
_CONFIG_KEYS_NOT_OPTIONS = frozenset({"interface", "channel", "bustype", "timing"})


@dataclass(frozen=True)
class BusConfig:
    """A bus to open: a python-can interface name, its channel and extra ``can.Bus`` keywords."""

    interface: str
    channel: str | None = None
    #: Extra ``can.Bus`` keyword arguments (port, bitrate, hop_limit, ...), values already typed.
    options: dict[str, object] = field(default_factory=dict)

    def __post_init__(self) -> None:
        # Own copy, so a caller's dict mutated later cannot change a frozen config.
        object.__setattr__(self, "options", dict(self.options))

    def describe(self) -> str:
        """Human readable form, e.g. ``udp_multicast:ff11::e45:6869:6c00 (port 50123)``."""
        if self.channel is not None:
            text = f"{self.interface}:{self.channel}"
        elif self.interface == UDP_MULTICAST:
            text = f"{self.interface}:{PYTHON_CAN_DEFAULT_GROUP} (python-can default group)"
        else:
            text = self.interface
        if self.options:
            opts = ", ".join(f"{k} {_format_value(v)}" for k, v in sorted(self.options.items()))
            text += f" ({opts})"
        return text

    def to_args(self, *, allow_network: bool = False) -> list[str]:
        """Command-line arguments that reproduce this configuration in a child process.

        The result names the interface explicitly, so the child does not depend on its own
        python-can configuration. ``allow_network=True`` appends ``--allow-network``.
        """
        spec = self.interface if self.channel is None else f"{self.interface}:{self.channel}"
        args = ["--bus", spec]
        for key, value in sorted(self.options.items()):
            args += ["--bus-option", f"{key}={_format_value(value)}"]
        if allow_network:
            args.append("--allow-network")
        return args

    def with_options(self, **options: object) -> BusConfig:
        """A copy with ``options`` added or replaced."""
        return BusConfig(self.interface, self.channel, {**self.options, **options})


def _format_value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def parse_option_value(text: str) -> int | float | bool | str:
    """Type a ``--bus-option`` value: int (decimal or 0x hex), float, bool (true/false), else str."""
    text = text.strip()
    if re.match(r"^[-+]?\d+$", text):
        return int(text)
    if _HEX_RE.match(text):
        return int(text, 16)
    if _FLOAT_RE.match(text):
        return float(text)
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    return text


def parse_options(options: Sequence[str]) -> dict[str, object]:
    """Parse ``KEY=VALUE`` strings into a dict of typed values."""
    if isinstance(options, str):  # a single string would otherwise be iterated per character
        options = [options]
    result: dict[str, object] = {}
    for item in options:
        key, sep, value = str(item).partition("=")
        key = key.strip()
        if not sep or not _KEY_RE.match(key):
            raise BusConfigError(
                f"malformed bus option {item!r}: expected KEY=VALUE, e.g. port=50123 or "
                f"bitrate=500000"
            )
        if key in ("interface", "channel", "bustype"):
            raise BusConfigError(
                f"bus option {item!r}: give the interface and channel with --bus "
                f"INTERFACE[:CHANNEL], not as an option"
            )
        result[key] = parse_option_value(value)
    return result


def _check_interface(name: str) -> None:
    if name in can.interfaces.VALID_INTERFACES:
        return
    close = difflib.get_close_matches(name, sorted(can.interfaces.VALID_INTERFACES), n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    raise BusConfigError(
        f"unknown CAN interface {name!r}{hint}; valid interfaces: "
        + ", ".join(sorted(can.interfaces.VALID_INTERFACES))
    )


def _python_can_names_interface() -> bool:
    """Whether python-can's configuration (can.rc, env vars, config files) names an interface.

    ``can.util.load_config`` raises when nothing names one, so look before calling it.
    """
    sources = [
        dict(can.rc),
        can.util.load_environment_config(),
        can.util.load_file_config(),
    ]
    return any(src.get("interface") or src.get("bustype") for src in sources)


def _from_python_can_config(options: dict[str, object]) -> BusConfig | None:
    try:
        if not _python_can_names_interface():
            return None
        raw = can.util.load_config()
    except can.CanInterfaceNotImplementedError as exc:
        # The configured name is not a python-can interface: report it with the valid names.
        names = [
            src.get("interface") or src.get("bustype")
            for src in (dict(can.rc), can.util.load_environment_config(), can.util.load_file_config())
        ]
        name = next((str(n) for n in names if n), str(exc))
        try:
            _check_interface(name)
        except BusConfigError as err:
            raise BusConfigError(
                f"python-can configuration (CAN_INTERFACE / can.conf): {err}"
            ) from exc
        raise BusConfigError(f"python-can configuration is invalid: {exc}") from exc
    except (ValueError, TypeError) as exc:  # e.g. a non-numeric port, malformed CAN_CONFIG JSON
        raise BusConfigError(f"python-can configuration is invalid: {exc}") from exc
    interface = str(raw["interface"])
    channel = raw.get("channel")
    opts = {
        k: v
        for k, v in raw.items()
        if k not in _CONFIG_KEYS_NOT_OPTIONS and isinstance(v, (int, float, bool, str))
    }
    opts.update(options)
    return BusConfig(interface, None if channel in (None, "") else str(channel), opts)


def parse_bus_spec(spec: str | None, options: Sequence[str] = ()) -> BusConfig:
    """Build a :class:`BusConfig` from ``INTERFACE[:CHANNEL]`` and ``KEY=VALUE`` options.

    ``spec=None`` uses python-can's configuration if it names an interface, else the project
    default (udp_multicast on :data:`INTERFACE_LOCAL_GROUP`). ``options`` are applied on top in
    both cases.

    :raises BusConfigError: unknown interface (the message lists the valid ones), malformed option.
    """
    opts = parse_options(options)
    if spec is None:
        cfg = _from_python_can_config(opts)
        if cfg is None:
            cfg = BusConfig(UDP_MULTICAST, INTERFACE_LOCAL_GROUP, opts)
    else:
        interface, sep, channel = spec.strip().partition(":")
        interface = interface.strip()
        if not interface:
            raise BusConfigError(
                f"malformed bus spec {spec!r}: expected INTERFACE[:CHANNEL], e.g. "
                f"udp_multicast:{INTERFACE_LOCAL_GROUP} or socketcan:vcan0"
            )
        channel = channel.strip()
        cfg = BusConfig(interface, channel or None, opts)
    _check_interface(cfg.interface)
    _check_options(cfg)
    return cfg


def _check_options(cfg: BusConfig) -> None:
    if cfg.interface != UDP_MULTICAST:
        return
    unknown = sorted(set(cfg.options) - _UDP_MULTICAST_OPTIONS)
    if unknown:
        raise BusConfigError(
            f"unknown udp_multicast option(s) {', '.join(unknown)}; udp_multicast accepts "
            + ", ".join(sorted(_UDP_MULTICAST_OPTIONS - {"bitrate", "data_bitrate"}))
        )
    port = cfg.options.get("port")
    if port is not None and (
        isinstance(port, bool) or not isinstance(port, int) or not 0 < port < 65536
    ):
        raise BusConfigError(f"udp_multicast port must be an integer 1..65535, got {port!r}")
    hop_limit = cfg.options.get("hop_limit")
    if hop_limit is not None and (
        isinstance(hop_limit, bool) or not isinstance(hop_limit, int) or not 0 <= hop_limit <= 255
    ):
        raise BusConfigError(f"udp_multicast hop_limit must be an integer 0..255, got {hop_limit!r}")


def fresh_port() -> int:
    """A free UDP port for one run, so two runs on one host never hear each other.

    Binds a UDP socket to port 0 on ``::1`` (``127.0.0.1`` if IPv6 loopback is missing), reads the
    port the kernel chose and closes the socket. The port is free now, not reserved.
    """
    for family, host in ((socket.AF_INET6, "::1"), (socket.AF_INET, "127.0.0.1")):
        try:
            with socket.socket(family, socket.SOCK_DGRAM) as sock:
                sock.bind((host, 0))
                return int(sock.getsockname()[1])
        except OSError:
            continue
    raise BusConfigError("cannot find a free UDP port: neither ::1 nor 127.0.0.1 can be bound")


def with_fresh_port(cfg: BusConfig) -> BusConfig:
    """For udp_multicast without an explicit port, add a fresh one; other configs unchanged."""
    if cfg.interface != UDP_MULTICAST or "port" in cfg.options:
        return cfg
    return cfg.with_options(port=fresh_port())


def _group_prefix(channel: str) -> str:
    """The /16 route prefix of an IPv6 multicast group (``ff11::/16``), for hints."""
    try:
        addr = ipaddress.IPv6Address(channel or PYTHON_CAN_DEFAULT_GROUP)
    except ValueError:
        return "ff11::/16"
    return f"{addr.packed[0]:02x}{addr.packed[1]:02x}::/16"


def _hint(cfg: BusConfig, exc: BaseException) -> str:
    text = f"{exc} {exc.__cause__ or ''}".lower()
    chan = cfg.channel or ""
    if cfg.interface == "socketcan":
        if getattr(exc, "errno", None) == 97 or "address family not supported" in text:
            return ("this kernel has no SocketCAN support (try: modprobe can_raw vcan), or use "
                    f"the default bus --bus udp_multicast:{INTERFACE_LOCAL_GROUP}")
        if chan.startswith("vcan"):
            return f"create it: ip link add dev {chan} type vcan && ip link set up {chan}"
        if chan:
            return (f"check that {chan} exists and is up: ip link set {chan} up type can "
                    f"bitrate 500000")
        return "give a channel, e.g. --bus socketcan:vcan0"
    if cfg.interface == UDP_MULTICAST:
        if "msgpack" in text:
            return "udp_multicast needs msgpack: install python-can[multicast]"
        if "network is unreachable" in text or "could not connect" in text or "no such device" in text:
            prefix = _group_prefix(chan)
            return (f"no route for the multicast group, e.g. in a network namespace with only "
                    f"loopback; add one: ip link set lo up && ip -6 route add {prefix} dev lo")
        if "address already in use" in text:
            return "another program holds the port without SO_REUSEPORT; pick another port"
        return "check the group address and the port"
    if isinstance(exc, (ImportError, can.CanInterfaceNotImplementedError)) or "library" in text:
        return (f"the driver library of {cfg.interface} is not installed or not supported on "
                f"this system")
    if isinstance(exc, (ValueError, TypeError)):
        return f"check the --bus-option names and values for {cfg.interface}"
    return f"check that the {cfg.interface} adapter is connected and the channel name is right"


def open_bus(
    cfg: BusConfig, *, allow_network: bool = False, receive_own_messages: bool = False
) -> can.BusABC:
    """Open the bus described by ``cfg`` after :func:`check_safety`.

    udp_multicast is opened with ``fd=True`` unless ``fd`` is given: the nodes send classic frames
    only, but with ``fd=False`` python-can drops a received CAN FD frame unseen, and a node should
    count every frame on its bus (as ``fd_frame``). Note that
    udp_multicast always hands a sender its own frames back, and python-can refuses
    ``receive_own_messages=True`` for it, so that flag is not passed to udp_multicast: filter own
    frames by arbitration ID. For other interfaces the flag is passed through.

    :raises BusConfigError: refused by the safety policy, or the driver failed to open; the message
        names the interface, the channel, the cause and a hint.
    """
    check_safety(cfg, allow_network)
    _check_options(cfg)
    kwargs: dict[str, object] = dict(cfg.options)
    if cfg.interface == UDP_MULTICAST:
        kwargs.setdefault("fd", True)
        kwargs.pop("bitrate", None)
        kwargs.pop("data_bitrate", None)
    elif receive_own_messages:
        kwargs["receive_own_messages"] = True
    if cfg.channel is not None:
        kwargs["channel"] = cfg.channel
    try:
        return can.Bus(interface=cfg.interface, **kwargs)
    except Exception as exc:  # noqa: BLE001 - drivers raise anything; the cause stays chained
        cause = f"{type(exc).__name__}: {exc}"
        if exc.__cause__ is not None and str(exc.__cause__) not in cause:
            cause += f" ({exc.__cause__})"
        cause = cause.rstrip(". ")
        raise BusConfigError(
            f"cannot open CAN bus {cfg.describe()} (interface {cfg.interface}, channel "
            f"{cfg.channel if cfg.channel is not None else 'default'}): {cause}. "
            f"Hint: {_hint(cfg, exc)}"
        ) from exc
