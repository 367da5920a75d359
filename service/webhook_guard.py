"""SSRF guard for webhook URLs: which addresses a webhook may reach, checked before connecting.

A webhook URL comes from a client, and the worker POSTs to it from inside the deployment, so
an unchecked URL lets a client make the worker call the cloud metadata service
(169.254.169.254), Redis on a private address, or anything on loopback. `check_webhook_url`
resolves the host (getaddrinfo) and refuses it when any address it resolves to is loopback,
private, link-local, multicast, reserved, unspecified or otherwise not globally routable, also
when that address hides inside IPv6 (IPv4-mapped `::ffff:a.b.c.d`, IPv4-compatible `::a.b.c.d`,
6to4 `2002::/16`, NAT64 `64:ff9b::/96`). Numeric host spellings other than dotted decimal
(`0xa9fea9fe`, `2130706433`, `127.1`, `0177.0.0.1`) are refused outright: resolvers read them
differently. `REGIONTX_WEBHOOK_ALLOWED_HOSTS` names hosts and networks that may be reached
anyway (an internal receiver, or a test's loopback receiver).

The API checks at submit (422 on refusal); the worker checks again right before each
delivery and connects to the address it checked, not to a name resolved a second time, so a
name that resolves to a public address at submit and to 127.0.0.1 later (DNS rebinding) is
refused too. Nothing here imports httpx or torch.
"""

from __future__ import annotations

import ipaddress
import re
import socket
from collections.abc import Iterable
from dataclasses import dataclass
from urllib.parse import urlsplit, urlunsplit

IPAddress = ipaddress.IPv4Address | ipaddress.IPv6Address
IPNetwork = ipaddress.IPv4Network | ipaddress.IPv6Network

_NUMERIC_HOST = re.compile(r"^(0x[0-9a-f]*|[0-9]+)(\.(0x[0-9a-f]*|[0-9]+)){0,3}\.?$", re.I)
_SIX_TO_FOUR = ipaddress.ip_network("2002::/16")
_NAT64 = ipaddress.ip_network("64:ff9b::/96")
_NAT64_LOCAL = ipaddress.ip_network("64:ff9b:1::/48")
_IPV4_COMPATIBLE = ipaddress.ip_network("::/96")
REDACTED = "***"


class WebhookUrlError(ValueError):
    """The webhook URL may not be delivered to; str(e) says why, for the client."""


@dataclass(frozen=True)
class WebhookAllowList:
    """Hosts (exact names) and networks a webhook may reach although they are not public."""

    hosts: frozenset[str] = frozenset()
    networks: tuple[IPNetwork, ...] = ()

    @classmethod
    def parse(cls, entries: Iterable[str]) -> WebhookAllowList:
        """Return the allow-list of `entries`: IP addresses, CIDR networks or host names."""
        hosts: set[str] = set()
        networks: list[IPNetwork] = []
        for entry in entries:
            entry = entry.strip().lower().strip("[]")
            if not entry:
                continue
            try:
                networks.append(ipaddress.ip_network(entry, strict=False))
            except ValueError:
                hosts.add(entry.rstrip("."))
        return cls(frozenset(hosts), tuple(networks))

    def allows_host(self, host: str) -> bool:
        """Return whether host name `host` is named in the list."""
        return host.lower().rstrip(".") in self.hosts

    def allows_address(self, address: IPAddress) -> bool:
        """Return whether `address` (or the IPv4 address it embeds) is in a listed network."""
        candidates = [address]
        embedded = embedded_ipv4(address) if isinstance(address, ipaddress.IPv6Address) else None
        if embedded is not None:
            candidates.append(embedded)
        return any(
            candidate.version == network.version and candidate in network
            for candidate in candidates
            for network in self.networks
        )


@dataclass(frozen=True)
class CheckedUrl:
    """A webhook URL that passed the guard, with the addresses it was checked against."""

    url: str
    scheme: str
    host: str  # the URL's host name (no brackets, lower case)
    port: int
    addresses: tuple[str, ...]  # resolved addresses, all allowed; connect to one of these

    @property
    def host_header(self) -> str:
        """Return the Host header value of the URL (host plus a non-default port)."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        default = 443 if self.scheme == "https" else 80
        return host if self.port == default else f"{host}:{self.port}"


def embedded_ipv4(address: ipaddress.IPv6Address) -> ipaddress.IPv4Address | None:
    """Return the IPv4 address an IPv6 address carries (mapped, compatible, 6to4, NAT64)."""
    if address.ipv4_mapped is not None:
        return address.ipv4_mapped
    if address.sixtofour is not None:
        return address.sixtofour
    if address in _NAT64:
        return ipaddress.IPv4Address(int(address) & 0xFFFFFFFF)
    if address in _IPV4_COMPATIBLE and int(address) > 1:
        return ipaddress.IPv4Address(int(address) & 0xFFFFFFFF)
    return None


def blocked_reason(address: IPAddress) -> str | None:
    """Return why a webhook may not reach `address` (e.g. "loopback"), or None when it may."""
    if isinstance(address, ipaddress.IPv6Address):
        if address in _NAT64_LOCAL:
            return "a local-use NAT64 address"
        embedded = embedded_ipv4(address)
        if embedded is not None:
            inner = blocked_reason(embedded)
            return None if inner is None else f"{inner} (embedded in IPv6 {address})"
        if address.is_site_local:
            return "site-local"
    checks = (
        ("unspecified", address.is_unspecified),
        ("loopback", address.is_loopback),
        ("link-local", address.is_link_local),
        ("multicast", address.is_multicast),
        ("private", address.is_private),
        ("reserved", address.is_reserved),
        ("not globally routable", not address.is_global),
    )
    for name, hit in checks:
        if hit:
            return name
    return None


def _literal(host: str) -> IPAddress | None:
    try:
        return ipaddress.ip_address(host)
    except ValueError:
        return None


def resolve(host: str, port: int) -> list[IPAddress]:
    """Return the addresses `host` resolves to (getaddrinfo, TCP); raises WebhookUrlError."""
    literal = _literal(host)
    if literal is not None:
        return [literal]
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except (OSError, UnicodeError) as exc:
        raise WebhookUrlError(f"webhook_url host {host!r} does not resolve ({exc})") from exc
    addresses: list[IPAddress] = []
    for info in infos:
        text = str(info[4][0]).split("%", 1)[0]
        address = _literal(text)
        if address is not None and address not in addresses:
            addresses.append(address)
    if not addresses:
        raise WebhookUrlError(f"webhook_url host {host!r} resolves to no address")
    return addresses


def parse_webhook_url(url: str) -> tuple[str, str, int]:
    """Return (scheme, host, port) of an absolute http(s) URL; raises WebhookUrlError."""
    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError as exc:
        raise WebhookUrlError(f"webhook_url is not a valid URL: {exc}") from exc
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise WebhookUrlError(
            f"webhook_url must be an absolute http:// or https:// URL, got {redact_url(url)!r}"
        )
    scheme = parts.scheme
    return scheme, parts.hostname, port or (443 if scheme == "https" else 80)


def check_webhook_url(
    url: str, allow: WebhookAllowList | None = None, *, resolve_host: bool = True
) -> CheckedUrl:
    """Return the checked URL with its allowed addresses; raises WebhookUrlError on refusal.

    Every address the host resolves to must be allowed (public, or in `allow`), since a
    connection could use any of them. `resolve_host=False` checks only the URL's form and an
    IP literal host (no DNS).
    """
    allow = allow or WebhookAllowList()
    scheme, host, port = parse_webhook_url(url)
    shown = redact_url(url)
    host_allowed = allow.allows_host(host)
    if _literal(host) is None and _NUMERIC_HOST.match(host) and not host_allowed:
        raise WebhookUrlError(
            f"webhook_url host {host!r} is a numeric address in a non-standard form; "
            "write an IPv4 address as four decimal numbers (a.b.c.d)"
        )
    if not resolve_host and _literal(host) is None:
        return CheckedUrl(url, scheme, host, port, ())
    addresses = resolve(host, port)
    if not host_allowed:
        for address in addresses:
            reason = blocked_reason(address)
            if reason is not None and not allow.allows_address(address):
                raise WebhookUrlError(
                    f"webhook_url {shown} points at {address}, a {reason} address; webhooks "
                    "may only reach public addresses (an operator can allow more with "
                    "REGIONTX_WEBHOOK_ALLOWED_HOSTS)"
                )
    return CheckedUrl(url, scheme, host, port, tuple(str(a) for a in addresses))


def redact_url(url: str) -> str:
    """Return `url` with any user name and password replaced by `***`."""
    try:
        parts = urlsplit(url)
    except ValueError:
        return url
    if "@" not in parts.netloc:
        return url
    host_port = parts.netloc.rsplit("@", 1)[1]
    return urlunsplit(parts._replace(netloc=f"{REDACTED}@{host_port}"))
