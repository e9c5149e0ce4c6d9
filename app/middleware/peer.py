"""Who is on the other end: the peer address, or the client a trusted proxy names.

X-Forwarded-For and Forwarded are written by whoever sends the request, so they are
believed only when the connection comes from a proxy listed in `[web] trusted_proxies`;
then the client is the rightmost address in the header that is not itself a trusted
proxy (each proxy appends the address it saw; what is left of that was written by the
client and proves nothing). Everything else (rate limits, the audit log) uses this.

uvicorn's own proxy-header handling is switched off (app/server.py): by default it
believes these headers from 127.0.0.1, so on loopback any client could name itself.
"""

from __future__ import annotations

import ipaddress
from collections.abc import Iterable
from functools import lru_cache

from starlette.requests import HTTPConnection

from station.config import IPNetwork, ip_networks


def parse_networks(entries: Iterable[str]) -> tuple[IPNetwork, ...]:
    """The networks of `[web] trusted_proxies`; ValueError names a bad entry."""
    try:
        return ip_networks(entries)
    except ValueError as e:
        raise ValueError(f"trusted proxy {e}") from None


@lru_cache(maxsize=16)
def _networks(entries: tuple[str, ...]) -> tuple[IPNetwork, ...]:
    return parse_networks(entries)


def _address(text: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address | None:
    """An address of a forwarding header: `1.2.3.4`, `1.2.3.4:80`, `[::1]:80`, `::1`."""
    text = text.strip().strip('"')
    if text.startswith("["):
        text = text[1:].split("]", 1)[0]
    elif text.count(":") == 1:
        text = text.split(":", 1)[0]
    try:
        return ipaddress.ip_address(text)
    except ValueError:
        return None


def _trusted(address: str, networks: tuple[IPNetwork, ...]) -> bool:
    ip = _address(address)
    return ip is not None and any(ip in n for n in networks)


def forwarded_chain(conn: HTTPConnection) -> list[str]:
    """The addresses of `Forwarded: for=...` (RFC 7239), else of X-Forwarded-For, in
    order (client first)."""
    forwarded = conn.headers.getlist("forwarded")
    if forwarded:
        chain = []
        for element in ",".join(forwarded).split(","):
            for pair in element.split(";"):
                name, _, value = pair.partition("=")
                if name.strip().lower() == "for":
                    chain.append(value.strip())
        return chain
    return [a.strip() for a in ",".join(conn.headers.getlist("x-forwarded-for")).split(",")
            if a.strip()]


def client_address(conn: HTTPConnection, trusted_proxies: tuple[str, ...]) -> str:
    """The client's address: the peer, unless the peer is a trusted proxy."""
    peer = conn.client.host if conn.client else "unknown"
    networks = _networks(trusted_proxies)
    if not networks or not _trusted(peer, networks):
        return peer
    for entry in reversed(forwarded_chain(conn)):
        ip = _address(entry)
        if ip is None:
            # An obfuscated or garbled hop: nothing beyond it can be trusted; the proxy
            # is the client as far as the station can tell.
            return peer
        if not any(ip in n for n in networks):
            return str(ip)
    return peer
