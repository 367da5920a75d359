"""The SSRF guard of webhook URLs (service/webhook_guard.py) and the delivery that uses it.

Refused addresses must be refused before any connection is attempted: the tests record every
`socket.socket.connect` / `socket.create_connection` call and assert none happened. Delivery
to an allowed name must connect to the address that was checked (a loopback receiver sees the
URL's host name only in the Host header).
"""

from __future__ import annotations

import http.server
import ipaddress
import socket
import threading
from collections.abc import Iterator
from typing import Any, ClassVar

import pytest

from service.records import JobRecord
from service.schemas import job_view
from service.webhook_guard import (
    WebhookAllowList,
    WebhookUrlError,
    blocked_reason,
    check_webhook_url,
    redact_url,
)
from worker import webhooks

HOSTILE_URLS = [
    "http://169.254.169.254/latest/meta-data/",  # cloud metadata, link-local
    "http://10.0.0.1:6379/",  # private
    "http://192.168.1.10/",
    "http://172.16.0.1/",
    "http://100.64.0.1/",  # shared address space (CGNAT): not global
    "http://127.0.0.1:8000/",
    "http://localhost/",
    "http://[::1]/",
    "http://[::]/",
    "http://0.0.0.0/",
    "http://[::ffff:169.254.169.254]/",  # IPv4-mapped
    "http://[::ffff:127.0.0.1]/",
    "http://[::127.0.0.1]/",  # IPv4-compatible
    "http://[2002:a9fe:a9fe::1]/",  # 6to4 of 169.254.169.254
    "http://[64:ff9b::a00:1]/",  # NAT64 of 10.0.0.1
    "http://[64:ff9b:1::1]/",  # local-use NAT64
    "http://[fe80::1]/",  # link-local
    "http://[fc00::1]/",  # unique local
    "http://[fec0::1]/",  # site-local
    "http://[ff02::1]/",  # multicast
    "http://224.0.0.1/",
    "http://240.0.0.1/",  # reserved
    "http://255.255.255.255/",
    "http://0xa9fea9fe/",  # hex
    "http://2852039166/",  # decimal
    "http://0251.0376.0251.0376/",  # octal
    "http://127.1/",  # short form
    "http://0x7f.1/",
    "http://010.0.0.1/",
    "ftp://example.org/hook",
    "http:///nohost",
    "not a url",
    "http://no-such-host.invalid/hook",  # does not resolve
]


@pytest.fixture
def connections(monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    """Record (and refuse) every outgoing connection attempt made during the test."""
    calls: list[Any] = []

    def connect(self: socket.socket, address: Any) -> None:
        calls.append(address)
        raise AssertionError(f"a connection to {address} was attempted")

    def create_connection(address: Any, *args: Any, **kwargs: Any) -> socket.socket:
        calls.append(address)
        raise AssertionError(f"a connection to {address} was attempted")

    monkeypatch.setattr(socket.socket, "connect", connect)
    monkeypatch.setattr(socket.socket, "connect_ex", connect)
    monkeypatch.setattr(socket, "create_connection", create_connection)
    return calls


@pytest.mark.parametrize("url", HOSTILE_URLS)
def test_hostile_urls_are_refused_before_any_connection(url: str, connections: list) -> None:
    with pytest.raises(WebhookUrlError):
        check_webhook_url(url)
    with pytest.raises(WebhookUrlError):
        webhooks.post_once(url, {"id": "j"}, "job.succeeded", "secret", "d1")
    assert connections == []


def test_public_addresses_pass_and_embedded_public_ones_too() -> None:
    for text in ("93.184.215.14", "2606:4700::1111", "2002:5db8:d70e::1", "64:ff9b::5db8:d70e"):
        assert blocked_reason(ipaddress.ip_address(text)) is None, text
    checked = check_webhook_url("https://93.184.215.14:8443/hook?x=1")
    assert checked.addresses == ("93.184.215.14",)
    assert checked.host_header == "93.184.215.14:8443"
    assert blocked_reason(ipaddress.ip_address("169.254.169.254")) == "link-local"
    assert "embedded" in str(blocked_reason(ipaddress.ip_address("::ffff:10.1.2.3")))


def test_allow_list_names_hosts_and_networks() -> None:
    allow = WebhookAllowList.parse(["127.0.0.1", "10.0.0.0/8", "Hooks.Internal.", "[::1]", ""])
    assert check_webhook_url("http://127.0.0.1:9/x", allow).addresses == ("127.0.0.1",)
    assert check_webhook_url("http://10.2.3.4/", allow).addresses == ("10.2.3.4",)
    assert check_webhook_url("http://[::1]:8080/", allow).host_header == "[::1]:8080"
    assert check_webhook_url("http://[::ffff:10.9.9.9]/", allow)  # embeds an allowed address
    for url in ("http://127.0.0.2/", "http://169.254.169.254/", "http://192.168.0.1/"):
        with pytest.raises(WebhookUrlError, match="REGIONTX_WEBHOOK_ALLOWED_HOSTS"):
            check_webhook_url(url, allow)
    assert allow.allows_host("hooks.internal")


def test_a_name_is_refused_when_any_of_its_addresses_is(monkeypatch: pytest.MonkeyPatch) -> None:
    def getaddrinfo(host: str, port: int, *args: Any, **kwargs: Any) -> list[Any]:
        return [
            (socket.AF_INET, socket.SOCK_STREAM, 6, "", ("93.184.215.14", port)),
            (socket.AF_INET, socket.SOCK_STREAM, 6, "", ("10.0.0.5", port)),
        ]

    monkeypatch.setattr(socket, "getaddrinfo", getaddrinfo)
    with pytest.raises(WebhookUrlError, match=r"10\.0\.0\.5, a private address"):
        check_webhook_url("https://hooks.example.com/x")


def test_credentials_are_redacted_in_urls_and_job_views() -> None:
    url = "https://user:s3cret@hooks.example.com:8443/path?q=1"
    assert redact_url(url) == "https://***@hooks.example.com:8443/path?q=1"
    assert redact_url("https://hooks.example.com/x") == "https://hooks.example.com/x"
    record = JobRecord(
        id="j",
        owner="o",
        created_at="2026-01-01T00:00:00Z",
        params={"webhook_url": url, "method": "dbscan"},
    )
    view = job_view(record)
    assert view["params"]["webhook_url"] == "https://***@hooks.example.com:8443/path?q=1"
    assert "s3cret" not in str(view)


class _Receiver(http.server.BaseHTTPRequestHandler):
    """Records the Host header and body of every POST; answers 204."""

    seen: ClassVar[list[tuple[str, bytes]]] = []

    def do_POST(self) -> None:
        body = self.rfile.read(int(self.headers["Content-Length"]))
        self.seen.append((self.headers["Host"], body))
        self.send_response(204)
        self.end_headers()

    def log_message(self, *args: Any) -> None:
        return


@pytest.fixture
def receiver() -> Iterator[int]:
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Receiver)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    _Receiver.seen.clear()
    yield int(server.server_address[1])
    server.shutdown()
    server.server_close()


def test_delivery_connects_to_the_checked_address_not_a_second_lookup(
    receiver: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """DNS rebinding: the first lookup gives the allowed loopback address, any later one a
    different address; the POST still reaches the receiver, so it used the checked address."""
    real = socket.getaddrinfo
    lookups: list[str] = []

    def getaddrinfo(host: str, port: Any, *args: Any, **kwargs: Any) -> list[Any]:
        if host == "hooks.test":
            lookups.append(host)
            target = "127.0.0.1" if len(lookups) == 1 else "192.0.2.1"  # TEST-NET: unroutable
            return [(socket.AF_INET, socket.SOCK_STREAM, 6, "", (target, port))]
        return real(host, port, *args, **kwargs)

    monkeypatch.setattr(socket, "getaddrinfo", getaddrinfo)
    allow = WebhookAllowList.parse(["127.0.0.1"])
    url = f"http://hooks.test:{receiver}/done"
    status = webhooks.post_once(url, {"id": "j1"}, "job.succeeded", "k", "d1", 5.0, allow=allow)
    assert status == 204
    assert lookups == ["hooks.test"]  # resolved once, by the guard
    assert _Receiver.seen == [(f"hooks.test:{receiver}", b'{"id":"j1"}')]


def test_delivery_time_check_refuses_a_name_that_now_points_inside(
    connections: list, monkeypatch: pytest.MonkeyPatch
) -> None:
    def getaddrinfo(host: str, port: int, *args: Any, **kwargs: Any) -> list[Any]:
        return [(socket.AF_INET, socket.SOCK_STREAM, 6, "", ("169.254.169.254", port))]

    monkeypatch.setattr(socket, "getaddrinfo", getaddrinfo)
    with pytest.raises(WebhookUrlError, match="link-local"):
        webhooks.post_once("https://rebound.example.com/", {"id": "j"}, "job.failed", None, "d")
    assert connections == []
