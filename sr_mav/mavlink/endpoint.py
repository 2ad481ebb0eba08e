"""MAVLink endpoint URLs checked before use, and the UDP sockets behind them opened by us, not by pymavlink.

Every URL a user or a launcher hands in is parsed here first: a known scheme, a host that resolves (within
:data:`RESOLVE_TIMEOUT_S`), a port in 1-65535. A bad one is one :class:`~sr_mav.errors.UsageError` line, never
pymavlink's ``socket.gaierror`` or ``OverflowError`` from deep inside a child.

A listening UDP socket is bound here *without* ``SO_REUSEADDR``: pymavlink's ``udpin`` sets it, and on Linux two
UDP sockets that both set it bind the same port, so a second flight on a port silently shared the first one's
datagrams. Bound exclusively, the kernel refuses the second bind atomically (``EADDRINUSE``: "in use", one line);
a probe bind before pymavlink's own would leave a window between the probe and the real bind.
"""

from __future__ import annotations

import errno
import os
import socket
import threading
from dataclasses import dataclass

from sr_mav.errors import UsageError

#: The FC's default links (``sr-mav sim``): a ground station and a companion on localhost, the ports
#: MAVProxy and a companion computer listen on by convention.
DEFAULT_GCS_URL = "udpout:127.0.0.1:14550"
DEFAULT_COMPANION_URL = "udpout:127.0.0.1:14540"

#: Schemes taking ``HOST:PORT`` that sr-mav accepts (pymavlink's spelling). ``udp`` listens, as pymavlink's does.
UDP_SCHEMES = ("udpin", "udpout", "udp", "udpbcast")
TCP_SCHEMES = ("tcp", "tcpin")
LISTENING = ("udpin", "udp", "tcpin")
#: A serial device (``/dev/ttyACM0`` or ``/dev/ttyACM0,57600``), a companion computer's usual link.
SERIAL_PREFIX = "/dev/"
#: Name resolution gets this long (wall seconds); a resolver that hangs is one line, not a hang.
RESOLVE_TIMEOUT_S = 5.0
#: The longest URL taken (a host name is at most 253 characters).
MAX_URL_CHARS = 300
NONE = "none"
"""Where a command takes it, ``none`` drops the link."""


@dataclass(frozen=True)
class Endpoint:
    """A checked URL: its scheme, host (as given), resolved IPv4 address and port (0 for a serial device)."""

    url: str
    scheme: str
    host: str = ""
    address: str = ""
    port: int = 0

    @property
    def udp(self) -> bool:
        return self.scheme in UDP_SCHEMES

    @property
    def listening(self) -> bool:
        return self.scheme in LISTENING

    @property
    def pymavlink_url(self) -> str:
        """The URL with the host resolved once (pymavlink would resolve it on every datagram it sends)."""
        return self.url if not self.port else f"{self.scheme}:{self.address}:{self.port}"


def check_port(value: object, what: str = "port") -> int:
    """A UDP/TCP port, 1-65535 (``what`` names it in the error)."""
    text = str(value).strip()
    if not (text.isascii() and text.isdigit()) or not 1 <= int(text) <= 65535:
        raise UsageError(f"{what} must be a whole number in 1-65535, got {str(value)[:40]!r}")
    return int(text)


def resolve(host: str, what: str) -> str:
    """``host``'s IPv4 address (pymavlink's sockets are AF_INET), in :data:`RESOLVE_TIMEOUT_S` at most."""
    result: list = []

    def lookup() -> None:
        try:
            result.append(socket.getaddrinfo(host, None, socket.AF_INET, socket.SOCK_DGRAM)[0][4][0])
        except (OSError, UnicodeError, IndexError) as exc:
            result.append(exc)

    worker = threading.Thread(target=lookup, daemon=True)  # a hung resolver is left behind, not waited for
    worker.start()
    worker.join(RESOLVE_TIMEOUT_S)
    if not result:
        raise UsageError(f"{what}: host {host!r} did not resolve within {RESOLVE_TIMEOUT_S:g} s")
    if isinstance(result[0], BaseException):
        reason = getattr(result[0], "strerror", None) or result[0]
        raise UsageError(f"{what}: cannot resolve host {host!r} ({reason})")
    return result[0]


def parse_endpoint(url: str, what: str = "endpoint") -> Endpoint:
    """Check ``url`` (``SCHEME:HOST:PORT`` or a serial device) and resolve its host; UsageError if it is bad."""
    if not isinstance(url, str) or not url or len(url) > MAX_URL_CHARS or not url.isprintable():
        raise UsageError(f"{what} {str(url)[:60]!r} is not a MAVLink URL (e.g. udpin:127.0.0.1:14540)")
    if url.startswith(SERIAL_PREFIX):
        return Endpoint(url, "serial")
    scheme, _, rest = url.partition(":")
    if scheme not in UDP_SCHEMES + TCP_SCHEMES:
        raise UsageError(f"{what} {url!r}: unknown scheme {scheme!r} (use one of "
                         f"{', '.join(UDP_SCHEMES + TCP_SCHEMES)}, as SCHEME:HOST:PORT, or a serial device /dev/...)")
    host, sep, port = rest.rpartition(":")
    if not sep or not host:
        raise UsageError(f"{what} {url!r}: expected {scheme}:HOST:PORT")
    number = check_port(port, f"{what} {url!r}: the port")
    return Endpoint(url, scheme, host, resolve(host, f"{what} {url!r}"), number)


def bind_udp(address: str, port: int, what: str) -> socket.socket:
    """A UDP socket bound to ``address:port`` exclusively (no ``SO_REUSEADDR``), non-blocking, not inherited."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind((address, port))
    except OSError as exc:
        sock.close()
        if exc.errno == errno.EADDRINUSE:
            raise UsageError(f"{what}: UDP port {port} on {address} is in use (another flight or program has it)"
                             ) from None
        raise UsageError(f"{what}: cannot bind UDP {address}:{port} ({exc.strerror or exc})") from None
    sock.setblocking(False)
    return sock


def adopt_udp(fd: int, what: str) -> socket.socket:
    """The bound UDP socket a launcher handed over as file descriptor ``fd`` (it chose and holds the port)."""
    try:
        sock = socket.socket(fileno=fd)
    except (OSError, ValueError) as exc:
        raise UsageError(f"{what}: file descriptor {fd} is not an open socket "
                         f"({getattr(exc, 'strerror', None) or exc})") from None
    if sock.type != socket.SOCK_DGRAM or sock.family != socket.AF_INET:
        sock.detach()
        raise UsageError(f"{what}: file descriptor {fd} is not an IPv4 UDP socket")
    os.set_inheritable(fd, False)
    sock.setblocking(False)
    return sock


def udp_socket(endpoint: Endpoint, what: str, fd: int | None = None) -> socket.socket:
    """The socket of a UDP endpoint: the handed-over ``fd``, else bound exclusively (listening) or unbound
    (sending: the kernel picks the source port at the first datagram, as pymavlink's ``udpout``)."""
    if fd is not None:
        return adopt_udp(fd, what)
    if endpoint.listening:
        return bind_udp(endpoint.address, endpoint.port, what)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    if endpoint.scheme == "udpbcast":
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
    sock.setblocking(False)
    return sock


def parse_address(text: str, what: str) -> tuple[str, int]:
    """``HOST:PORT`` (e.g. ``--autopilot-address``) as a resolved (IPv4, port)."""
    host, sep, port = str(text).rpartition(":")
    if not sep or not host or len(text) > MAX_URL_CHARS:
        raise UsageError(f"{what} must be HOST:PORT, got {str(text)[:60]!r}")
    return resolve(host, f"{what} {text!r}"), check_port(port, f"{what} {text!r}: the port")
