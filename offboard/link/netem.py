"""A fault-injection UDP relay for MAVLink links (``netem`` for one UDP link, in Python).

The relay sits between a vehicle (PX4, PX4 SITL, the mock FCU) and a MAVLink client (MAVSDK,
pymavlink, ``offboard fly``, QGroundControl) and degrades the link in each direction with a
seeded fault model: drop, delay with jitter, duplicate, reorder, corrupt, and full link cuts.
It is meant for tests and for rehearsing a flight over a bad radio before flying it.

How a PX4 UDP link works, and where the relay goes
--------------------------------------------------
PX4 SITL (and the mock FCU) *sends* its offboard-API link to a remote port, 14540 by default,
where the client listens (MAVSDK ``udpin://0.0.0.0:14540``); the client answers to the source
address of the packets it received, and PX4 answers to whoever last talked to it. So the relay
has two sockets::

    vehicle --(sends to)--> [vehicle side, e.g. :14640]  RELAY  [client side, ephemeral] --> client :14540
    vehicle <-(learned: source of the vehicle's packets)-       -(client answers here)-- client

* the **vehicle side** socket is what the vehicle sends to (start the mock with
  ``--api-port <vehicle_side_port>``); the uplink goes to the source address of the vehicle's
  packets (or to ``vehicle=`` until the vehicle has spoken);
* the **client side** socket sends the downlink to ``client=`` (the client's listening port,
  unchanged: 14540) and receives what the client answers; with ``follow_client`` the downlink
  follows the source address of the client's packets (a client that connects with ``udpout``).

Directions: ``down`` = vehicle -> client (telemetry), ``up`` = client -> vehicle (commands and
setpoints). Each has its own :class:`Faults` and its own :class:`FaultModel`.

The fault model (pure, no sockets, no clock)
--------------------------------------------
Per datagram, in this order (:meth:`FaultModel.submit`):

1. **cut**: inside a cut window the datagram is discarded (a cut also discards datagrams that
   are due to leave during it: nothing leaves the relay while the link is cut);
2. **drop** with probability ``drop``;
3. **corrupt** with probability ``corrupt``: ``corrupt_bytes`` distinct bytes are XORed with a
   random non-zero value, inside the payload and checksum of the MAVLink frames (``corrupt_header``
   also hits the framing bytes). MAVLink's X.25 CRC-16 detects every error burst of at most
   16 bits, so with one byte every corrupted frame fails the receiver's CRC check; a header hit
   can instead make a stream parser lose the frame boundary (and the next frame with it);
4. **duplicate** with probability ``duplicate``: a second copy right after the first;
5. **reorder** with probability ``reorder``: the datagram is held and sent right after the next
   datagram of the same direction (or after ``reorder_timeout`` if none comes);
6. **delay** ``delay`` + uniform jitter in ``[-jitter, +jitter]`` (clipped at 0). As with Linux
   netem, jitter can reorder datagrams; ``keep_order=True`` never lets one overtake another.

Each fault draws from its own random stream, seeded from ``(seed, direction, fault)`` and drawn
once per datagram whatever the other faults do: the same seed gives the same drops for the same
datagram sequence, with or without delay, corruption or cuts.

Counters (:class:`DirectionStats`) per direction satisfy, at any time::

    received + duplicated == dropped + cut + sent + send_errors + no_peer + discarded + pending

Python API
----------
``Relay`` binds its sockets when constructed (so both ports are known at once) and runs either

* in the caller's event loop: ``async with Relay(...) as relay:`` (do not block that loop), or
* in a background thread with its own loop: ``with Relay(...) as relay:`` (for synchronous
  tests and scripts; the methods below are thread-safe).

Example (synchronous test with the mock FCU)::

    from offboard.link.netem import Faults, Relay
    from mock_fcu.testing import running_mock

    with Relay(client=("127.0.0.1", client_port), faults=Faults(drop=0.1), seed=1) as relay, \\
            running_mock(api_port=relay.vehicle_side_port):
        ...                       # the client listens on client_port as it would on 14540
        relay.cut(2.0)            # full link cut, now, for 2 s (failsafe tests)
        print(relay.stats.table())

``relay.stats`` is a consistent snapshot (:class:`RelayStats`), ``relay.set_faults(...)`` changes
the faults while running, ``relay.vehicle_addr`` / ``relay.client_addr`` are the peers in use.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import heapq
import logging
import math
import random
import socket
import threading
import time
from dataclasses import dataclass
from typing import Callable, Iterable, Sequence, Union

__all__ = [
    "DOWN",
    "UP",
    "DIRECTIONS",
    "Faults",
    "FaultModel",
    "DirectionStats",
    "RelayStats",
    "Relay",
    "parse_address",
    "corrupt_datagram",
    "mavlink_regions",
    "SetpointLink",
    "parse_setpoint_link",
]

log = logging.getLogger("offboard.link.netem")

#: vehicle -> client (telemetry)
DOWN = "down"
#: client -> vehicle (commands, setpoints)
UP = "up"
DIRECTIONS = (DOWN, UP)

Address = tuple[str, int]
AddressLike = Union[str, int, Sequence]

_STX_V2 = 0xFD
_STX_V1 = 0xFE
_HEADER_V2 = 10
_HEADER_V1 = 6
_SIGNATURE_LEN = 13
_IFLAG_SIGNED = 0x01


# ============================================================================ fault settings
@dataclass(frozen=True)
class Faults:
    """The fault settings of one direction (SI units: probabilities 0..1, times in s).

    Parameters
    ----------
    drop : float
        Probability that a datagram is discarded.
    delay : float
        Mean one-way delay added by the relay, s.
    jitter : float
        Half-width of the uniform delay spread, s: the delay is uniform in
        ``[delay - jitter, delay + jitter]``, clipped at 0.
    duplicate : float
        Probability that a datagram is sent twice (the copy right after the original).
    reorder : float
        Probability that a datagram is held and sent right after the next one.
    corrupt : float
        Probability that ``corrupt_bytes`` bytes of a datagram are flipped.
    corrupt_bytes : int
        Bytes flipped per corrupted datagram (distinct positions), >= 1.
    corrupt_header : bool
        Also flip MAVLink framing bytes (STX, length, flags, ids); default: payload and CRC only.
    reorder_timeout : float
        Longest hold of a reordered datagram when no next datagram comes, s.
    keep_order : bool
        Never let a datagram overtake an earlier one through jitter (FIFO delay line).
    cuts : tuple of (start, duration)
        Full link cuts, s after the relay started (e.g. ``((10.0, 2.0),)``).
    """

    drop: float = 0.0
    delay: float = 0.0
    jitter: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    corrupt: float = 0.0
    corrupt_bytes: int = 1
    corrupt_header: bool = False
    reorder_timeout: float = 0.2
    keep_order: bool = False
    cuts: tuple = ()

    def __post_init__(self) -> None:
        for name in ("drop", "duplicate", "reorder", "corrupt"):
            p = getattr(self, name)
            if not (isinstance(p, (int, float)) and 0.0 <= p <= 1.0):
                raise ValueError(f"{name}: a probability in [0, 1] is required, got {p!r}")
        for name in ("delay", "jitter"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name}: a finite time >= 0 s is required, got {v!r}")
        if not (isinstance(self.reorder_timeout, (int, float)) and 0.0 < self.reorder_timeout < math.inf):
            raise ValueError(f"reorder_timeout: a finite time > 0 s is required, got {self.reorder_timeout!r}")
        if int(self.corrupt_bytes) != self.corrupt_bytes or self.corrupt_bytes < 1:
            raise ValueError(f"corrupt_bytes: an integer >= 1 is required, got {self.corrupt_bytes!r}")
        cuts = []
        for c in self.cuts:
            start, duration = (float(x) for x in c)
            if not (math.isfinite(start) and start >= 0.0 and math.isfinite(duration) and duration > 0.0):
                raise ValueError(f"cuts: (start >= 0 s, duration > 0 s) required, got {c!r}")
            cuts.append((start, duration))
        object.__setattr__(self, "cuts", tuple(cuts))
        object.__setattr__(self, "corrupt_bytes", int(self.corrupt_bytes))

    @property
    def clean(self) -> bool:
        """True when the settings change nothing (a transparent relay)."""
        return not (self.drop or self.delay or self.jitter or self.duplicate or self.reorder
                    or self.corrupt or self.cuts)

    def describe(self) -> str:
        """One line for humans, e.g. ``drop 10 %, delay 20 ms +- 10 ms, cut 2 s at 10 s``."""
        parts = []
        if self.drop:
            parts.append(f"drop {100 * self.drop:g} %")
        if self.delay or self.jitter:
            parts.append(f"delay {1e3 * self.delay:g} ms" + (f" +- {1e3 * self.jitter:g} ms" if self.jitter else "")
                         + (" (in order)" if self.keep_order else ""))
        if self.duplicate:
            parts.append(f"duplicate {100 * self.duplicate:g} %")
        if self.reorder:
            parts.append(f"reorder {100 * self.reorder:g} %")
        if self.corrupt:
            parts.append(f"corrupt {100 * self.corrupt:g} % ({self.corrupt_bytes} byte"
                         f"{'s' if self.corrupt_bytes > 1 else ''}"
                         f"{', header too' if self.corrupt_header else ''})")
        for start, duration in self.cuts:
            parts.append(f"cut {duration:g} s at {start:g} s")
        return ", ".join(parts) if parts else "none"


# ============================================================================ counters
@dataclass
class DirectionStats:
    """Counters of one direction (datagrams).

    Attributes
    ----------
    received : int
        Datagrams that arrived at the relay.
    dropped : int
        Discarded by the random drop.
    cut : int
        Discarded by a link cut (arriving during one, or due to leave during one).
    delayed : int
        Given a non-zero delay by the delay stage.
    duplicated : int
        Datagrams sent twice (each adds one extra datagram).
    reordered : int
        Held and sent after a later datagram.
    corrupted : int
        Datagrams with flipped bytes.
    sent : int
        Datagrams handed to the socket.
    send_errors : int
        Datagrams the socket refused.
    no_peer : int
        Datagrams with nowhere to go (uplink before the vehicle has spoken, no ``vehicle=``).
    discarded : int
        Still queued (delayed or held) when the relay stopped.
    pending : int
        Queued now (delayed or held).
    lateness_max : float
        Largest delay of a send behind its scheduled time, s (timer and scheduling latency).
    """

    received: int = 0
    dropped: int = 0
    cut: int = 0
    delayed: int = 0
    duplicated: int = 0
    reordered: int = 0
    corrupted: int = 0
    sent: int = 0
    send_errors: int = 0
    no_peer: int = 0
    discarded: int = 0
    pending: int = 0
    lateness_max: float = 0.0

    #: the columns of :meth:`RelayStats.table`
    COLUMNS = ("received", "dropped", "cut", "delayed", "duplicated", "reordered", "corrupted",
               "sent", "send_errors", "no_peer", "pending", "discarded")

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)

    def copy(self) -> "DirectionStats":
        return dataclasses.replace(self)


@dataclass
class RelayStats:
    """A snapshot of the relay: counters per direction and the link's state."""

    down: DirectionStats
    up: DirectionStats
    seed: int
    elapsed: float
    vehicle_side: Address
    client_side: Address
    vehicle_addr: Address | None
    client_addr: Address | None

    def __getitem__(self, direction: str) -> DirectionStats:
        if direction == DOWN:
            return self.down
        if direction == UP:
            return self.up
        raise KeyError(direction)

    def as_dict(self) -> dict:
        return {
            "seed": self.seed, "elapsed": self.elapsed,
            "vehicle_side": _fmt_addr(self.vehicle_side), "client_side": _fmt_addr(self.client_side),
            "vehicle": _fmt_addr(self.vehicle_addr), "client": _fmt_addr(self.client_addr),
            DOWN: self.down.as_dict(), UP: self.up.as_dict(),
        }

    def table(self) -> str:
        """The counters as a fixed-width text table (one row per direction)."""
        cols = DirectionStats.COLUMNS
        widths = [max(len(c), 8) for c in cols]
        lines = ["direction              " + " ".join(c.rjust(w) for c, w in zip(cols, widths))
                 + "  late_max_ms"]
        for name, label in ((DOWN, "down (vehicle->client)"), (UP, "up   (client->vehicle)")):
            st = self[name]
            lines.append(f"{label:<23}" + " ".join(str(getattr(st, c)).rjust(w) for c, w in zip(cols, widths))
                         + f"  {1e3 * st.lateness_max:11.2f}")
        lines.append(f"seed {self.seed}, {self.elapsed:.1f} s, vehicle {_fmt_addr(self.vehicle_addr) or '-'}, "
                     f"client {_fmt_addr(self.client_addr) or '-'}")
        return "\n".join(lines)

    def line(self) -> str:
        """A one-line summary (for periodic printing)."""
        def one(st):
            return (f"in {st.received} out {st.sent} drop {st.dropped} cut {st.cut} dup {st.duplicated} "
                    f"reord {st.reordered} corr {st.corrupted} pend {st.pending}")
        return f"t={self.elapsed:7.1f}s  down: {one(self.down)} | up: {one(self.up)}"


def _fmt_addr(a) -> str | None:
    return None if a is None else f"{a[0]}:{a[1]}"


# ============================================================================ corruption
def mavlink_regions(data: bytes, header: bool = False) -> list[tuple[int, int]]:
    """Byte ranges ``[start, end)`` a corruption may hit, frame by frame.

    Walks the MAVLink 1 / 2 frames of the datagram. For each frame the range covers the payload
    and the CRC (``header=False``) or the whole frame from its STX to its CRC (``header=True``);
    a MAVLink 2 signature is never included (the CRC does not cover it). Bytes after the last
    complete frame (or a datagram that is not MAVLink) form one more range.

    Parameters
    ----------
    data : bytes
        One datagram.
    header : bool
        Include the framing bytes.

    Returns
    -------
    list of (int, int)
        Non-empty, disjoint, increasing ranges; empty only for an empty datagram.
    """
    out = []
    n = len(data)
    i = 0
    while i < n:
        stx = data[i]
        if stx == _STX_V2 and i + _HEADER_V2 <= n:
            hdr, sig = _HEADER_V2, (_SIGNATURE_LEN if data[i + 2] & _IFLAG_SIGNED else 0)
        elif stx == _STX_V1 and i + _HEADER_V1 <= n:
            hdr, sig = _HEADER_V1, 0
        else:
            break
        crc_end = i + hdr + data[i + 1] + 2
        if crc_end > n:
            break
        out.append((i if header else i + hdr, crc_end))
        i = min(crc_end + sig, n)
    if i < n:
        out.append((i, n))
    return out


def corrupt_datagram(data: bytes, rng: random.Random, nbytes: int = 1, header: bool = False) -> bytes:
    """Flip ``nbytes`` distinct bytes of ``data`` (XOR with a random non-zero value).

    Positions are uniform over :func:`mavlink_regions` (payload and CRC of each frame, or the
    whole frame with ``header``). Every flipped byte changes, so with one byte per frame the
    X.25 CRC-16 of MAVLink always detects it (it detects any burst of <= 16 bits).

    Parameters
    ----------
    data : bytes
    rng : random.Random
        The random stream (seeded by the caller).
    nbytes : int
        Number of bytes to flip (fewer if the datagram is shorter).
    header : bool
        See :func:`mavlink_regions`.

    Returns
    -------
    bytes
        The corrupted copy (``data`` itself if empty).
    """
    regions = mavlink_regions(data, header)
    total = sum(e - s for s, e in regions)
    if total == 0:
        return data
    buf = bytearray(data)
    for k in rng.sample(range(total), min(nbytes, total)):
        for s, e in regions:
            if k < e - s:
                buf[s + k] ^= rng.randrange(1, 256)
                break
            k -= e - s
    return bytes(buf)


# ============================================================================ the fault model
class FaultModel:
    """The per-datagram fault decisions of one direction: pure policy, no sockets, no clock.

    The caller (the socket layer, or a test with a fake clock) feeds every datagram with
    :meth:`submit` at time ``now``, takes what is due with :meth:`pop_due` and calls
    :meth:`pop_due` again at :meth:`next_deadline`. Times are in seconds on any monotonic clock.

    Parameters
    ----------
    faults : Faults
    seed : int
        Seed of the random streams (one per fault, see the module docstring).
    name : str
        The direction (``"down"`` / ``"up"``): part of the seed, so directions are independent.
    t0 : float
        Time origin of ``faults.cuts`` (the relay's start).
    """

    _STREAMS = ("drop", "delay", "duplicate", "reorder", "corrupt")

    def __init__(self, faults: Faults | None = None, seed: int = 0, name: str = DOWN, t0: float = 0.0):
        self.name = name
        self.seed = int(seed)
        self.stats = DirectionStats()
        self._rng = {k: random.Random(f"offboard.link.netem/{self.seed}/{name}/{k}") for k in self._STREAMS}
        self._queue: list = []  # heap of (release time, sequence, datagram)
        self._seq = 0
        self._held: tuple[list, float] | None = None  # (copies, held since)
        self._last_release = -math.inf
        self._manual_cuts: list[tuple[float, float]] = []
        self._t0 = float(t0)
        self.set_faults(faults if faults is not None else Faults())

    # ------------------------------------------------------------------ settings
    def set_faults(self, faults: Faults) -> None:
        """Replace the settings (the cuts of ``faults`` count from the time origin)."""
        self.faults = faults
        self._config_cuts = [(self._t0 + s, self._t0 + s + d) for s, d in faults.cuts]

    def set_origin(self, t0: float) -> None:
        """Move the time origin of ``faults.cuts`` (the relay calls it when it starts)."""
        self._t0 = float(t0)
        self.set_faults(self.faults)

    def cut(self, start: float, duration: float) -> None:
        """Add a full cut ``[start, start + duration)`` (absolute times, s)."""
        if not duration > 0.0:
            raise ValueError("cut duration must be > 0 s")
        self._manual_cuts.append((float(start), float(start) + float(duration)))

    def cut_active(self, now: float) -> bool:
        """True while ``now`` is inside a cut window."""
        for s, e in self._config_cuts:
            if s <= now < e:
                return True
        for s, e in self._manual_cuts:
            if s <= now < e:
                return True
        return False

    @property
    def pending(self) -> int:
        """Datagrams queued (delayed or held)."""
        return len(self._queue) + (len(self._held[0]) if self._held else 0)

    # ------------------------------------------------------------------ decisions
    def submit(self, data: bytes, now: float) -> None:
        """One datagram arrived at ``now``: decide its fate (see the module docstring)."""
        f = self.faults
        st = self.stats
        rng = self._rng
        st.received += 1
        # one draw per enabled fault and per datagram, whatever happens to it
        u_drop = rng["drop"].random() if f.drop else 1.0
        u_corrupt = rng["corrupt"].random() if f.corrupt else 1.0
        u_dup = rng["duplicate"].random() if f.duplicate else 1.0
        u_reorder = rng["reorder"].random() if f.reorder else 1.0
        delay = f.delay
        if f.jitter:
            delay = max(0.0, delay + f.jitter * (2.0 * rng["delay"].random() - 1.0))
        if self.cut_active(now):
            st.cut += 1
            return
        if u_drop < f.drop:
            st.dropped += 1
            return
        if u_corrupt < f.corrupt:
            data = corrupt_datagram(data, rng["corrupt"], f.corrupt_bytes, f.corrupt_header)
            st.corrupted += 1
        copies = [data]
        if u_dup < f.duplicate:
            copies.append(data)
            st.duplicated += 1
        held = self._held
        if held is None and u_reorder < f.reorder:
            self._held = (copies, now)
            return
        release = now + delay
        if f.keep_order and release < self._last_release:
            release = self._last_release
        if release > now:
            st.delayed += 1
        self._push(release, copies)
        if held is not None:
            self._held = None
            self._push(release, held[0])
            st.reordered += 1

    def _push(self, release: float, copies: Iterable[bytes]) -> None:
        for c in copies:
            heapq.heappush(self._queue, (release, self._seq, c))
            self._seq += 1
        if release > self._last_release:
            self._last_release = release

    def pop_due(self, now: float) -> list[bytes]:
        """The datagrams due at ``now``, in order (those due during a cut are discarded)."""
        if self._held is not None and now >= self._held[1] + self.faults.reorder_timeout:
            copies, _ = self._held
            self._held = None
            self._push(max(now, self._last_release) if self.faults.keep_order else now, copies)
        q = self._queue
        if not q or q[0][0] > now:
            return []
        st = self.stats
        cut = self.cut_active(now)
        out = []
        while q and q[0][0] <= now:
            release, _, data = heapq.heappop(q)
            if cut:
                st.cut += 1
                continue
            if now - release > st.lateness_max:
                st.lateness_max = now - release
            out.append(data)
        if self._manual_cuts and not cut:
            self._manual_cuts = [(s, e) for s, e in self._manual_cuts if e > now]
        return out

    def next_deadline(self) -> float | None:
        """When :meth:`pop_due` has something next (a release or a hold timeout); None: nothing queued."""
        t = self._queue[0][0] if self._queue else math.inf
        if self._held is not None:
            t = min(t, self._held[1] + self.faults.reorder_timeout)
        return None if t == math.inf else t

    def discard_pending(self) -> int:
        """Drop everything queued (at shutdown); returns how many, also added to ``discarded``."""
        n = self.pending
        self._queue.clear()
        self._held = None
        self.stats.discarded += n
        return n

    def snapshot(self) -> DirectionStats:
        """A copy of the counters with ``pending`` filled in."""
        s = self.stats.copy()
        s.pending = self.pending
        return s


# ============================================================================ addresses
def parse_address(value: AddressLike, default_host: str = "127.0.0.1") -> Address:
    """``"host:port"``, ``":port"``, ``port`` or ``(host, port)`` -> ``(host, port)`` (IPv4).

    Raises
    ------
    ValueError
        Not an address, or a port outside 0..65535.
    """
    if isinstance(value, int):
        host, port = default_host, value
    elif isinstance(value, str):
        host, sep, p = value.strip().rpartition(":")
        if not sep:
            host, p = default_host, value
        host = host.strip("[]") or default_host
        try:
            port = int(p)
        except ValueError:
            raise ValueError(f"not HOST:PORT: {value!r}") from None
    else:
        try:
            host, port = value
            port = int(port)
        except (TypeError, ValueError):
            raise ValueError(f"not (host, port): {value!r}") from None
    if not 0 <= port <= 65535:
        raise ValueError(f"port out of range: {port}")
    return str(host), port


# ============================================================================ the relay
class _Side(asyncio.DatagramProtocol):
    """The protocol of one relay socket: hands datagrams and errors to the relay."""

    def __init__(self, relay: "Relay", side: str):
        self.relay = relay
        self.side = side
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr) -> None:
        self.relay._on_datagram(self.side, data, addr)

    def error_received(self, exc: Exception) -> None:
        self.relay._on_error(self.side, exc)


class Relay:
    """A fault-injecting UDP relay between a vehicle and a MAVLink client.

    The two sockets are bound here, so :attr:`vehicle_side_port` and :attr:`client_side_port`
    are known before the relay runs. Run it with ``async with relay:`` in the current event loop
    or ``with relay:`` in a background thread (see the module docstring). A relay runs once.

    Parameters
    ----------
    client : address, optional
        Where the client listens (the downlink goes there), e.g. ``"127.0.0.1:14540"``.
        None: wait until a client talks to the client side socket.
    listen : address
        The vehicle side socket (the vehicle sends here: the mock's ``--api-port``); port 0 picks
        a free port. Default ``127.0.0.1:0``.
    vehicle : address, optional
        Where to send the uplink until the vehicle has sent something (then: its source address).
    client_bind : address, optional
        The client side socket; default a free port on 127.0.0.1 for a loopback client, on
        0.0.0.0 otherwise.
    faults : Faults, optional
        Faults of both directions.
    down, up : Faults, optional
        Per-direction faults (override ``faults`` for that direction).
    seed : int, optional
        Seed of every random decision; None: a random seed, reported in :attr:`seed` and the stats.
    follow_client : bool
        Send the downlink to the source address of the client's packets once it has sent any.
    rcvbuf : int
        SO_RCVBUF of both sockets, bytes (small datagrams cost about 1 kB of buffer each).

    Attributes
    ----------
    seed : int
    vehicle_side, client_side : (str, int)
        The bound addresses of the two sockets.
    models : dict
        ``{"down": FaultModel, "up": FaultModel}`` (use :meth:`set_faults` / :meth:`cut` to change them
        while running).
    """

    def __init__(self, client: AddressLike | None = "127.0.0.1:14540", *, listen: AddressLike = "127.0.0.1:0",
                 vehicle: AddressLike | None = None, client_bind: AddressLike | None = None,
                 faults: Faults | None = None, down: Faults | None = None, up: Faults | None = None,
                 seed: int | None = None, follow_client: bool = True, rcvbuf: int = 1 << 22):
        self.seed = int(seed) if seed is not None else random.SystemRandom().randrange(2 ** 31)
        base = faults if faults is not None else Faults()
        self.models = {DOWN: FaultModel(down if down is not None else base, self.seed, DOWN),
                       UP: FaultModel(up if up is not None else base, self.seed, UP)}
        self._client_addr = parse_address(client) if client is not None else None
        self._vehicle_addr = parse_address(vehicle) if vehicle is not None else None
        self.follow_client = bool(follow_client)
        listen_addr = parse_address(listen)
        if client_bind is not None:
            bind = parse_address(client_bind)
        else:
            loopback = self._client_addr is not None and (self._client_addr[0].startswith("127.")
                                                          or self._client_addr[0] == "localhost")
            bind = ("127.0.0.1" if loopback else "0.0.0.0", 0)
        self._socks = {}
        try:
            for side, addr in (("vehicle", listen_addr), ("client", bind)):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                self._socks[side] = s
                try:
                    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, int(rcvbuf))
                    s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, int(rcvbuf))
                except OSError:  # pragma: no cover - platform limits
                    pass
                s.bind(addr)
                s.setblocking(False)
        except OSError:
            self.close()
            raise
        self.vehicle_side: Address = self._socks["vehicle"].getsockname()[:2]
        self.client_side: Address = self._socks["client"].getsockname()[:2]
        self._loop: asyncio.AbstractEventLoop | None = None
        self._loop_thread: int | None = None
        self._protocols: dict[str, _Side] = {}
        self._timers: dict[str, asyncio.TimerHandle | None] = {DOWN: None, UP: None}
        self._send_failed = False
        self._t0 = time.monotonic()
        self._t_end: float | None = None
        self._state = "new"  # new -> running -> stopped
        self._thread: threading.Thread | None = None
        self._thread_stop: asyncio.Event | None = None

    # ------------------------------------------------------------------ ports and peers
    @property
    def vehicle_side_port(self) -> int:
        """The port the vehicle sends to (start the mock with ``--api-port`` this)."""
        return self.vehicle_side[1]

    @property
    def client_side_port(self) -> int:
        """The relay's port as the client sees it (source of the downlink)."""
        return self.client_side[1]

    @property
    def vehicle_addr(self) -> Address | None:
        """Where the uplink goes (the vehicle's source address once it has spoken)."""
        return self._vehicle_addr

    @property
    def client_addr(self) -> Address | None:
        """Where the downlink goes."""
        return self._client_addr

    @property
    def running(self) -> bool:
        """True between start and stop."""
        return self._state == "running"

    @property
    def started_at(self) -> float | None:
        """The loop clock (``time.monotonic()`` for asyncio's loops) when the relay started, s.

        ``Faults.cuts`` and ``cut(start=...)`` count from it; None before the start.
        """
        return self._t0 if self._state != "new" else None

    # ------------------------------------------------------------------ asyncio mode
    async def start(self) -> "Relay":
        """Start relaying in the running event loop (``async with`` calls it)."""
        if self._state != "new":
            raise RuntimeError(f"the relay is {self._state}: a Relay runs once")
        loop = asyncio.get_running_loop()
        self._loop = loop
        self._loop_thread = threading.get_ident()
        for side in ("vehicle", "client"):
            _, proto = await loop.create_datagram_endpoint(lambda side=side: _Side(self, side),
                                                           sock=self._socks[side])
            self._protocols[side] = proto
        self._t0 = loop.time()
        for m in self.models.values():
            m.set_origin(self._t0)
        self._state = "running"
        log.info("relay: vehicle side %s, client side %s -> client %s, seed %d",
                 _fmt_addr(self.vehicle_side), _fmt_addr(self.client_side), _fmt_addr(self._client_addr),
                 self.seed)
        return self

    async def stop(self) -> None:
        """Stop relaying: discard what is queued (counted in ``discarded``), close the sockets."""
        if self._state != "running":
            self.close()
            return
        self._t_end = self._loop.time()
        self._state = "stopped"
        for d, h in self._timers.items():
            if h is not None:
                h.cancel()
            self._timers[d] = None
        for m in self.models.values():
            m.discard_pending()
        for p in self._protocols.values():
            if p.transport is not None:
                p.transport.close()
        await asyncio.sleep(0)  # let the transports close
        self.close()

    async def __aenter__(self) -> "Relay":
        return await self.start()

    async def __aexit__(self, *exc) -> None:
        await self.stop()

    # ------------------------------------------------------------------ thread mode
    def start_thread(self, timeout: float = 5.0) -> "Relay":
        """Run the relay in a daemon thread with its own event loop (``with`` calls it)."""
        if self._thread is not None:
            raise RuntimeError("the relay thread is already started")
        ready = threading.Event()
        errors: list[BaseException] = []

        def target() -> None:
            loop = asyncio.new_event_loop()
            try:
                asyncio.set_event_loop(loop)
                self._thread_stop = asyncio.Event()
                try:
                    loop.run_until_complete(self.start())
                except BaseException as exc:  # reported to the caller of start_thread
                    errors.append(exc)
                    return
                finally:
                    ready.set()
                loop.run_until_complete(self._thread_stop.wait())
                loop.run_until_complete(self.stop())
            finally:
                loop.close()

        self._thread = threading.Thread(target=target, name="offboard-netem-relay", daemon=True)
        self._thread.start()
        if not ready.wait(timeout):
            raise TimeoutError("the relay thread did not start")
        if errors:
            self._thread.join(timeout)
            raise errors[0]
        return self

    def stop_thread(self, timeout: float = 5.0) -> None:
        """Stop the background thread started by :meth:`start_thread` and wait for it."""
        t = self._thread
        if t is None:
            self.close()
            return
        if t.is_alive() and self._loop is not None and self._thread_stop is not None:
            try:
                self._loop.call_soon_threadsafe(self._thread_stop.set)
            except RuntimeError:  # loop already closed
                pass
        t.join(timeout)
        if t.is_alive():  # pragma: no cover - a blocked loop
            raise TimeoutError("the relay thread did not stop")

    def __enter__(self) -> "Relay":
        return self.start_thread()

    def __exit__(self, *exc) -> None:
        self.stop_thread()

    def close(self) -> None:
        """Close the sockets of a relay that never ran (idempotent)."""
        for s in self._socks.values():
            try:
                s.close()
            except OSError:  # pragma: no cover
                pass

    # ------------------------------------------------------------------ control (thread-safe)
    def _call(self, fn: Callable, *args):
        """Run ``fn(*args)`` in the relay's loop (directly when already there or not running)."""
        loop = self._loop
        if (loop is None or self._state != "running" or threading.get_ident() == self._loop_thread
                or not loop.is_running()):
            return fn(*args)
        fut: concurrent.futures.Future = concurrent.futures.Future()

        def run() -> None:
            try:
                fut.set_result(fn(*args))
            except BaseException as exc:
                fut.set_exception(exc)

        loop.call_soon_threadsafe(run)
        return fut.result(timeout=5.0)

    def _now(self) -> float:
        return self._loop.time() if self._loop is not None else time.monotonic()

    def cut(self, duration: float, direction: str = "both", start: float | None = None) -> None:
        """Cut the link for ``duration`` s, from now (or from ``start`` s after the relay started).

        Parameters
        ----------
        duration : float
            Cut length, s.
        direction : {"both", "down", "up"}
        start : float, optional
            Start, s since the relay started (default: now).
        """
        dirs = _directions(direction)

        def apply() -> None:
            t = self._now() if start is None else self._t0 + float(start)
            for d in dirs:
                self.models[d].cut(t, duration)
        self._call(apply)

    def set_faults(self, faults: Faults | None = None, *, down: Faults | None = None,
                   up: Faults | None = None) -> None:
        """Change the faults while running (``faults`` for both, ``down`` / ``up`` per direction)."""
        new = {DOWN: down if down is not None else faults, UP: up if up is not None else faults}

        def apply() -> None:
            for d, f in new.items():
                if f is not None:
                    self.models[d].set_faults(f)
                    if self._state == "running":
                        self._service(d)
        self._call(apply)

    @property
    def stats(self) -> RelayStats:
        """A consistent snapshot of the counters (thread-safe)."""
        return self._call(self._snapshot)

    def _snapshot(self) -> RelayStats:
        end = self._t_end if self._t_end is not None else self._now()
        elapsed = end - self._t0 if self._state != "new" else 0.0
        return RelayStats(down=self.models[DOWN].snapshot(), up=self.models[UP].snapshot(), seed=self.seed,
                          elapsed=elapsed, vehicle_side=self.vehicle_side, client_side=self.client_side,
                          vehicle_addr=self._vehicle_addr, client_addr=self._client_addr)

    # ------------------------------------------------------------------ the data path
    def _on_datagram(self, side: str, data: bytes, addr) -> None:
        if self._state != "running":
            return
        addr = (addr[0], addr[1])
        if side == "vehicle":
            if addr != self._vehicle_addr:
                log.info("relay: vehicle at %s", _fmt_addr(addr))
                self._vehicle_addr = addr
            direction = DOWN
        else:
            if self.follow_client and addr != self._client_addr:
                log.info("relay: client at %s", _fmt_addr(addr))
                self._client_addr = addr
            direction = UP
        self.models[direction].submit(data, self._loop.time())
        self._service(direction)

    def _service(self, direction: str) -> None:
        """Send what is due in ``direction`` and arm its timer for the next deadline."""
        if self._state != "running":
            return
        model = self.models[direction]
        for data in model.pop_due(self._loop.time()):
            self._emit(direction, data)
        deadline = model.next_deadline()
        h = self._timers[direction]
        if deadline is None:
            return
        if h is not None and not h.cancelled() and h.when() <= deadline:
            return  # an earlier (or the same) wake-up is armed; it re-arms
        if h is not None:
            h.cancel()
        self._timers[direction] = self._loop.call_at(deadline, self._on_timer, direction)

    def _on_timer(self, direction: str) -> None:
        self._timers[direction] = None
        self._service(direction)

    def _emit(self, direction: str, data: bytes) -> None:
        st = self.models[direction].stats
        if direction == DOWN:
            dest, proto = self._client_addr, self._protocols["client"]
        else:
            dest, proto = self._vehicle_addr, self._protocols["vehicle"]
        if dest is None:
            st.no_peer += 1
            return
        self._send_failed = False
        proto.transport.sendto(data, dest)
        if self._send_failed:
            st.send_errors += 1
        else:
            st.sent += 1

    def _on_error(self, side: str, exc: Exception) -> None:
        # asyncio reports a synchronous sendto failure through error_received, inside sendto
        self._send_failed = True
        log.debug("relay: %s side socket error: %s", side, exc)


def _directions(direction: str) -> tuple[str, ...]:
    if direction == "both":
        return DIRECTIONS
    if direction in DIRECTIONS:
        return (direction,)
    raise ValueError(f"direction must be 'both', 'down' or 'up', got {direction!r}")



# ------------------------------------------------------------------ the setpoint link in vehicle time
_M64 = (1 << 64) - 1


def _unit(seed: int, k: int, j: int) -> float:
    """A uniform number in [0, 1) from ``(seed, k, j)`` alone (SplitMix64's finalizer on a
    mixed key): the draws of one setpoint do not depend on how many came before it."""
    x = (int(seed) * 0x9E3779B97F4A7C15 + int(k) * 0xBF58476D1CE4E5B9 + int(j) * 0x94D049BB133111EB
         + 0x632BE59BD9B4E019) & _M64
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _M64
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _M64
    x ^= x >> 31
    return (x >> 11) * (1.0 / 9007199254740992.0)


def parse_setpoint_link(text: str) -> tuple[float, float, float]:
    """``"LATENCY_S,JITTER_S,LOSS"`` -> three floats (latency, jitter in [0, 1] s, loss in [0, 1]);
    ValueError with the reason otherwise."""
    parts = str(text).split(",")
    try:
        vals = tuple(float(x) for x in parts)
    except ValueError:
        vals = ()
    if len(vals) != 3 or not all(math.isfinite(v) for v in vals) or not all(0.0 <= v <= 1.0 for v in vals):
        raise ValueError(f"expected LATENCY_S,JITTER_S,LOSS (each in [0, 1]), got {text!r}")
    return vals  # type: ignore[return-value]


def _idle(args) -> bool:
    """A setpoint of zeros (rates or controls and thrust): the client's idle answer."""
    for a in args:
        if isinstance(a, (tuple, list)):
            if any(x is not None and x != 0.0 for x in a):
                return False
        elif a is not None and a != 0.0:
            return False
    return True


class SetpointLink:
    """Latency, jitter and loss of the offboard setpoints, in vehicle time, in front of a
    :class:`mock_fcu.px4_autopilot.SimulatedPX4` (the mock FCU's ``--setpoint-link`` and the
    inproc campaign engine's ``link_latency`` / ``link_jitter`` / ``link_loss``).

    The relay above degrades a link in wall-clock time, which a lockstep flight does not see
    (the vehicle waits for each answer). This one acts on the vehicle's clock: a setpoint
    (``offboard_body_rate``, ``offboard_attitude``, ``offboard_actuator``) that reaches the
    vehicle when it has done ``k`` physics steps is

    * lost with probability ``loss`` (the vehicle keeps flying the last setpoint it has, as PX4
      does, and its offboard-loss timeout counts from the last one applied);
    * otherwise applied before physics step ``k + m + 1`` instead of ``k + 1``, with
      ``m = ceil(max(latency + jitter (2 u - 1), 0) / dt)`` physics steps (``u`` uniform in
      [0, 1): the delay is uniform in ``[latency - jitter, latency + jitter]``, clipped at 0,
      rounded up to the physics step); never before a setpoint received earlier (order kept).

    The link acts from the first setpoint flown: in OFFBOARD and not idle (not all zero: the
    take-off's first); before, setpoints pass at once. The draws of a setpoint come from
    ``(seed, k - k0, n)`` alone (``k0``: the physics steps done at that first setpoint, ``n``:
    its index among those of step ``k``), not from how many came before it,
    so two engines whose pre-flights differ in length (the real stack's stream set-up) lose and
    delay the same setpoints of the flight. With latency, jitter and loss 0 nothing changes
    (the setpoint acts at once). Commands (arm, mode) and telemetry are not delayed.

    Parameters
    ----------
    sim : SimulatedPX4
        Its ``step``, ``step_many`` and ``offboard_*`` methods are wrapped (instance attributes).
    latency, jitter : float
        s.
    loss : float
        Probability in [0, 1].
    seed : int
    """

    KINDS = ("offboard_body_rate", "offboard_attitude", "offboard_actuator")

    def __init__(self, sim, latency: float = 0.0, jitter: float = 0.0, loss: float = 0.0, seed: int = 0):
        for name, v in (("latency", latency), ("jitter", jitter), ("loss", loss)):
            if not (math.isfinite(float(v)) and 0.0 <= float(v) <= 1.0):
                raise ValueError(f"setpoint link {name} must be in [0, 1], got {v!r}")
        self.sim = sim
        self.latency, self.jitter, self.loss = float(latency), float(jitter), float(loss)
        self.seed = int(seed) & _M64
        self.dt = float(sim.dt)
        self.received = self.lost = self.applied = 0
        self._queue: list = []  # (due step, method, args), due steps non-decreasing
        self._head = 0
        self._last_k, self._n_at_k, self._last_due = -1, 0, -1
        self._k_ob = None  # physics steps at the first flown setpoint: the draws' step origin
        self._apply = {name: getattr(sim, name) for name in self.KINDS}
        self._step, self._step_many = sim.step, sim.step_many
        for name in self.KINDS:
            setattr(sim, name, self._submitter(name))
        sim.step, sim.step_many = self.step, self.step_many

    def _submitter(self, name: str):
        fn = self._apply[name]

        sim = self.sim

        def submit(*args):
            if self._k_ob is None:
                if not sim.in_offboard or _idle(args):
                    # before the flight (PX4 flies no setpoint outside OFFBOARD; the idle ones
                    # keep the vehicle on the ground): passed at once, not drawn, so that the
                    # draws start with the flight whatever the pre-flight's length
                    r = fn(*args)
                    return True if r is None else r
                self._k_ob = sim.steps
            self.received += 1
            k = sim.steps - self._k_ob
            if k != self._last_k:
                self._last_k, self._n_at_k = k, 0
            n = self._n_at_k
            self._n_at_k += 1
            u_loss, u_jit = _unit(self.seed, k, 2 * n), _unit(self.seed, k, 2 * n + 1)
            if u_loss < self.loss:
                self.lost += 1
                return True
            d = max(self.latency + self.jitter * (2.0 * u_jit - 1.0), 0.0)
            m = math.ceil(d / self.dt - 1e-9) if d > 0.0 else 0
            due = max(sim.steps + m, self._last_due)
            self._last_due = due
            if due <= sim.steps and self._head == len(self._queue):
                self.applied += 1
                r = fn(*args)
                return True if r is None else r
            self._queue.append((due, fn, args))
            return True
        return submit

    def _release(self) -> None:
        q, k = self._queue, self.sim.steps
        while self._head < len(q) and q[self._head][0] <= k:
            _, fn, args = q[self._head]
            self._head += 1
            self.applied += 1
            fn(*args)
        if self._head > 256 and self._head == len(q):
            q.clear()
            self._head = 0

    @property
    def pending(self) -> int:
        """Setpoints received, not lost, not applied yet."""
        return len(self._queue) - self._head

    def step(self) -> None:
        """The setpoints due, then one physics step."""
        if self._head < len(self._queue):
            self._release()
        self._step()

    def step_many(self, n: int) -> int:
        """``SimulatedPX4.step_many`` cut at the due times of the pending setpoints."""
        done = 0
        while done < n:
            if self._head < len(self._queue):
                self._release()
            left = n - done
            if self._head < len(self._queue):
                left = min(left, max(self._queue[self._head][0] - self.sim.steps, 1))
            r = self._step_many(left)
            done += r
            if r < left:
                break  # the autopilot stopped early (a navigation change, a STATUSTEXT)
        return done
