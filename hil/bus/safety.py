"""The bus safety rule: frames never leave the host unless the user opts in (``--allow-network``).

python-can's default udp_multicast groups (``ff15:…`` site-local, and ``239.74.163.2``) are
routed onto the LAN, so two HIL runs on different hosts would drive each other's plant, and frames
would be visible to every host on the segment. Only groups with IPv6 multicast scope 1
(interface-local, ``ff01::/16``, ``ff11::/16``, ...) are accepted without the opt-in.
"""

from __future__ import annotations

import ipaddress
from typing import TYPE_CHECKING

from hil.errors import BusConfigError

if TYPE_CHECKING:  # the config module builds on this one
    from .config import BusConfig

#: The project's default udp_multicast group.
#:
#: Scope nibble 1 makes it *interface-local* (RFC 4291 section 2.7): the kernel loops such packets
#: back to the sockets of the same host and never transmits them on a non-loopback link (Linux
#: drops them in ``ip6_finish_output2``), whatever the routing table says. Every process on one
#: host therefore hears the frames, while nothing reaches the network. Flag nibble 1 (transient,
#: i.e. not an IANA-assigned group). The low bytes spell "EHil" in ASCII.
INTERFACE_LOCAL_GROUP = "ff11::e45:6869:6c00"

#: python-can's own udp_multicast default group (site-local scope 5: reaches the LAN).
PYTHON_CAN_DEFAULT_GROUP = "ff15:7079:7468:6f6e:6465:6d6f:6d63:6173"


UDP_MULTICAST = "udp_multicast"


_OPT_IN = "pass --allow-network to send CAN frames onto the network anyway"


def check_safety(cfg: BusConfig, allow_network: bool) -> None:
    """Refuse a bus that would put frames on a real network, unless ``allow_network``.

    Applies to ``udp_multicast``: only an IPv6 multicast group with scope 1 (interface-local,
    ``ff01::/16``, ``ff11::/16``, ...) stays on the host. Link-local (``ff02``), site-local
    (``ff05``, ``ff15`` = python-can's default), wider scopes and every IPv4 group (including
    ``224.0.0.x`` and python-can's ``239.74.163.2``) leave the host. A missing channel means
    python-can's default ``ff15:…`` group. ``hop_limit`` above 1 is refused as well.
    Other interfaces (socketcan, virtual, vendor adapters) are what the user asked for and pass.

    :raises BusConfigError: with the reason and the ``--allow-network`` opt-in.
    """
    if cfg.interface != UDP_MULTICAST or allow_network:
        return
    hop_limit = cfg.options.get("hop_limit")
    if isinstance(hop_limit, (int, float)) and not isinstance(hop_limit, bool) and hop_limit > 1:
        raise BusConfigError(
            f"udp_multicast hop_limit={hop_limit} lets frames be routed beyond this host's "
            f"link; {_OPT_IN}"
        )
    if cfg.channel is None:
        raise BusConfigError(
            f"udp_multicast without a channel uses python-can's default group "
            f"{PYTHON_CAN_DEFAULT_GROUP} (site-local scope): frames would reach the network. "
            f"Use the interface-local group with --bus udp_multicast:{INTERFACE_LOCAL_GROUP}, "
            f"or {_OPT_IN}"
        )
    group = cfg.channel
    try:
        addr = ipaddress.ip_address(group)
    except ValueError:
        raise BusConfigError(
            f"udp_multicast channel {cfg.channel!r} is not a literal IP multicast address, so "
            f"its scope cannot be checked; use an interface-local IPv6 group such as "
            f"{INTERFACE_LOCAL_GROUP}, or {_OPT_IN}"
        ) from None
    if isinstance(addr, ipaddress.IPv4Address):
        raise BusConfigError(
            f"udp_multicast group {group} is IPv4: IPv4 multicast has no interface-local scope "
            f"and follows the default route, so frames would reach the network. Use an "
            f"interface-local IPv6 group such as {INTERFACE_LOCAL_GROUP}, or {_OPT_IN}"
        )
    if not addr.is_multicast:
        raise BusConfigError(
            f"udp_multicast channel {group} is not a multicast address (ff00::/8); use an "
            f"interface-local IPv6 group such as {INTERFACE_LOCAL_GROUP}"
        )
    scope = addr.packed[1] & 0x0F
    if scope != 1:
        names = {0: "reserved", 2: "link-local", 3: "realm-local", 4: "admin-local",
                 5: "site-local", 8: "organization-local", 14: "global"}
        raise BusConfigError(
            f"udp_multicast group {group} has multicast scope {scope:x} "
            f"({names.get(scope, 'unassigned')}): frames would reach the network. Only "
            f"interface-local groups (scope 1, e.g. {INTERFACE_LOCAL_GROUP}) stay on this host; "
            f"{_OPT_IN}"
        )
