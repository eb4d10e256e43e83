"""Network addresses: which interfaces are this machine only (no token, no exposure)."""

from __future__ import annotations

import ipaddress
import socket


def is_loopback(host: str) -> bool:
    """``localhost`` or a loopback address: reachable from this machine only."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _interface_addresses() -> list[str]:
    """IPv4 addresses of this machine's interfaces (Linux: SIOCGIFADDR), or []."""
    try:
        import fcntl
        import struct
    except ImportError:
        return []
    out = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for _, name in socket.if_nameindex():
            try:
                req = struct.pack("256s", name.encode()[:15])
                out.append(socket.inet_ntoa(fcntl.ioctl(s.fileno(), 0x8915, req)[20:24]))
            except OSError:
                continue  # an interface without an IPv4 address
    return out


def lan_address() -> str | None:
    """This machine's first non-loopback IPv4 address (what a tablet on the LAN opens when
    navapp listens on all interfaces), or None. Nothing is sent on the network."""
    candidates = []
    try:
        infos = socket.getaddrinfo(socket.gethostname(), None, socket.AF_INET)
        candidates = [addr[0] for *_, addr in infos]
    except OSError:
        pass
    for a in [*candidates, *_interface_addresses()]:
        if not ipaddress.ip_address(a).is_loopback:
            return a
    return None
