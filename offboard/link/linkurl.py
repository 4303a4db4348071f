"""Where a MAVLink link points: the one URL grammar and the one free-port policy.

URL grammar (:func:`parse_url`), MAVSDK's connection URLs, which PX4's documentation uses for
the offboard API link (``udpin://0.0.0.0:14540``):

====================================  ===============================================================
``udpin://HOST:PORT``                 listen on HOST:PORT (the peer is whoever sends first)
``udpout://HOST:PORT``                send to HOST:PORT (QGC's way to a PX4 GCS link, 18570)
``tcpin://HOST:PORT``                 accept one TCP connection on HOST:PORT
``tcpout://HOST:PORT``                connect to HOST:PORT (PX4 SITL's simulator port, 4560)
``serial:///dev/DEVICE:BAUD``         a serial device at a standard baud rate (:data:`BAUDS`)
====================================  ===============================================================

The strict grammar was chosen over the lenient one the transports had (issue 17): a typo must be
a one-line error before anything is flown, not a link that silently waits on the wrong port.
Refused, with the reason: MAVSDK's old ``udp://`` (deprecated by MAVSDK for the explicit
``udpin://``; which direction was meant is not guessed); a missing host (``udpin://:14540``);
port 0 for a link that sends (``udpout``, ``tcpout``: nothing listens on port 0); a serial URL
without its baud (MAVSDK's own default differs between versions; PX4's TELEM ports are set per
board, so a guessed 57600 mostly fails silently) or with a non-standard one. Port 0 is accepted
for the listening schemes ``udpin`` / ``tcpin`` only, with ``bind(2)``'s meaning (the kernel
picks a free port): what a test uses to listen before it knows its port. A flight file refuses
it as well (:func:`offboard.flight.config.flight_from_dict`: the vehicle could not find it).

Free-port policy (:func:`free_udp_port`): a port drawn at random from 20000-59999 and bound to
check it is free, not the kernel's port 0: two flights or mocks started at the same moment were
often given the same just-released port by the kernel (seen: the second client's bind failed
with "Address already in use"). The policy is for a port number handed to another socket or
process; a socket that binds port 0 itself and keeps it (a test's scripted vehicle, a relay, a
``udpin`` link on port 0) holds its port, so nothing else can be given it meanwhile
(tests/test_one_of_each.py::test_no_code_hands_out_a_released_kernel_port). A drawn port is
free when drawn only: until its user binds it, any bind may take it, a kernel port-0 pick
included (seen once under load: ``offboard fly --mock``'s client port, drawn before the mock
starts and bound after, taken meanwhile; the draw makes such a clash rare, not impossible).
"""

from __future__ import annotations

import random
import re
import socket
from dataclasses import dataclass

__all__ = ["LinkUrl", "parse_url", "BAUDS", "NET_SCHEMES", "LISTEN_SCHEMES", "free_udp_port",
           "free_tcp_port", "FREE_PORT_RANGE"]

#: network schemes; the listening ones may bind port 0
NET_SCHEMES = ("udpin", "udpout", "tcpin", "tcpout")
LISTEN_SCHEMES = ("udpin", "tcpin")
#: standard serial baud rates (termios' list from 1200 up, as MAVSDK's serial port accepts)
BAUDS = (1200, 2400, 4800, 9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 921600,
         1000000, 1500000, 2000000, 3000000)
#: ports :func:`free_udp_port` draws from (below Linux's ephemeral range 32768-60999 in part,
#: above the registered MAVLink ports 14540-14560, 18570)
FREE_PORT_RANGE = (20000, 60000)

_NET_RE = re.compile(r"^(udpin|udpout|tcpin|tcpout)://(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.\-]+):([0-9]{1,5})$")
_SERIAL_RE = re.compile(r"^serial://(/[^:\s]+):([0-9]{1,8})$")


@dataclass(frozen=True)
class LinkUrl:
    """A parsed MAVLink URL (MAVSDK syntax).

    Attributes
    ----------
    scheme : str
        ``"udpin"``, ``"udpout"``, ``"tcpin"``, ``"tcpout"`` or ``"serial"``.
    host : str
        Address (network schemes, IPv6 without its brackets), ``""`` for serial.
    port : int
        UDP/TCP port, 0 for serial (or a listening link on a port the kernel picks).
    device : str
        Serial device path, ``""`` for network schemes.
    baud : int
        Serial baud rate, 0 for network schemes.
    """

    scheme: str
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    def pymavlink(self) -> str:
        """The same link in pymavlink's ``mavutil.mavlink_connection`` syntax."""
        if self.scheme == "serial":
            return self.device
        return f"{self.scheme}:{self.host}:{self.port}"

    def split(self) -> tuple[str, str, int]:
        """``(scheme, host or device, port or baud)``."""
        if self.scheme == "serial":
            return self.scheme, self.device, self.baud
        return self.scheme, self.host, self.port


def parse_url(url: str) -> LinkUrl:
    """Parse a MAVLink URL (the grammar in the module docstring).

    Raises
    ------
    ValueError
        One line with the reason: not a string, unknown scheme, missing host or port, port
        outside 1..65535 (0..65535 when listening), baud rate not a standard one.
    """
    if not isinstance(url, str):
        raise ValueError(f"expected a string, got {type(url).__name__}")
    m = _NET_RE.match(url)
    if m:
        scheme, port = m.group(1), int(m.group(3))
        lo = 0 if scheme in LISTEN_SCHEMES else 1
        if not lo <= port <= 65535:
            raise ValueError(f"port {port} outside {lo}..65535 in {url!r}")
        return LinkUrl(scheme, host=m.group(2).strip("[]"), port=port)
    m = _SERIAL_RE.match(url)
    if m:
        baud = int(m.group(2))
        if baud not in BAUDS:
            raise ValueError(f"baud rate {baud} is not a standard one in {url!r}")
        return LinkUrl("serial", device=m.group(1), baud=baud)
    scheme = url.split("://", 1)[0] if "://" in url else ""
    if scheme in NET_SCHEMES:
        raise ValueError(f"bad URL {url!r}: expected {scheme}://HOST:PORT")
    if scheme == "serial":
        raise ValueError(f"bad URL {url!r}: expected serial:///dev/DEVICE:BAUD")
    hint = " (udp:// is MAVSDK's old spelling: write udpin:// to listen or udpout:// to send)" \
        if scheme == "udp" else ""
    raise ValueError(
        f"bad URL {url!r}: expected udpin://HOST:PORT, udpout://HOST:PORT, tcpin://HOST:PORT, "
        f"tcpout://HOST:PORT or serial:///dev/DEVICE:BAUD{hint}")


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port free on ``host`` right now (bound then released), drawn at random from
    :data:`FREE_PORT_RANGE` (the policy in the module docstring); the kernel's choice only after
    200 draws all failed."""
    return _free_port(host, socket.SOCK_DGRAM)


def reserve_udp_port(host: str = "127.0.0.1") -> tuple[int, socket.socket]:
    """A free UDP port of :data:`FREE_PORT_RANGE` and a socket that keeps it taken: bound with
    ``SO_REUSEADDR``, so that a link socket that also sets it (``PymavlinkLink``) can bind the port
    while the reservation holds it, and nothing else can (another process's
    :func:`free_udp_port` draw binds without it and moves on; the kernel's ephemeral choice skips
    a port in use). :func:`free_udp_port` releases its port at once: with several flights starting
    at once (the parallel test suite) a port drawn for a link could be taken by another process
    in the half second before the link bound it ("Address already in use"). The caller closes the
    socket once its link is bound (or right before a link that cannot share the port binds)."""
    port, s = _draw_port(host, socket.SOCK_DGRAM, keep=True)
    assert s is not None  # keep=True
    return port, s


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """:func:`free_udp_port` for a TCP port (a gRPC server's, e.g. ``mavsdk_server -p``)."""
    return _free_port(host, socket.SOCK_STREAM)


def _free_port(host: str, kind: int) -> int:
    return _draw_port(host, kind, keep=False)[0]


def _draw_port(host: str, kind: int, keep: bool) -> tuple[int, socket.socket | None]:
    """A port of :data:`FREE_PORT_RANGE` that binds now, drawn at random (the kernel's choice after
    200 failed draws), and, with ``keep``, the socket still bound to it (``SO_REUSEADDR`` set:
    :func:`reserve_udp_port`); without, the socket is closed and None."""
    rng = random.SystemRandom()
    ports = [rng.randrange(*FREE_PORT_RANGE) for _ in range(200)] + [0]  # 0: a full range
    for port in ports:
        s = socket.socket(socket.AF_INET, kind)
        try:
            if keep:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((host, port))
        except OSError:
            s.close()
            continue
        port = s.getsockname()[1]
        if keep:
            return port, s
        s.close()
        return port, None
    raise OSError(f"no free port on {host}")  # pragma: no cover - not even the kernel's choice
