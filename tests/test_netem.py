"""The fault-injection relay (:mod:`offboard.link.netem`, ``offboard relay``).

Part 1: the pure fault model on a fake clock (exact rates, distributions, orderings).
Part 2: the relay on loopback UDP with pymavlink endpoints on both sides (a "vehicle" sending
ATTITUDE, a "client" sending SET_ATTITUDE_TARGET), each datagram numbered by time_boot_ms;
both run modes (background thread, the test's event loop) and the CLI.
Part 3: the mock FCU behind the relay: 10 % loss, then a 2 s cut -> offboard-loss failsafe.
"""

from __future__ import annotations

import asyncio
import json
import math
import random
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2
from scipy import stats as sps

from offboard.link.netem import (
    DOWN,
    UP,
    DirectionStats,
    FaultModel,
    Faults,
    Relay,
    corrupt_datagram,
    mavlink_regions,
    parse_address,
)

from _figures import record

REPO = Path(__file__).resolve().parents[1]
N_BIG = 5000


def balance(st: DirectionStats, released: int | None = None) -> int:
    """received + duplicated - (everything accounted for); 0 when no datagram is unaccounted for.

    ``released``: datagrams a bare FaultModel handed out (a relay counts them as sent,
    send_errors or no_peer).
    """
    out = st.sent + st.send_errors + st.no_peer if released is None else released
    return st.received + st.duplicated - (st.dropped + st.cut + out + st.discarded + st.pending)


def binomial_3sigma(n: int, p: float) -> float:
    return 3.0 * math.sqrt(p * (1.0 - p) / n)


def adjacent_swaps(order: list[int]) -> list[int]:
    """Positions k where order has (k+1, k): asserts order is 0..n-1 with disjoint adjacent swaps."""
    assert sorted(order) == list(range(len(order)))
    k, swaps = 0, []
    while k < len(order):
        if order[k] == k:
            k += 1
        else:
            assert order[k] == k + 1 and order[k + 1] == k, (k, order[k - 2:k + 3])
            swaps.append(k)
            k += 2
    return swaps


# ============================================================================ part 1: pure model
def _run_model(model: FaultModel, n: int, dt: float = 1e-3):
    """Feed n datagrams every dt s on a fake clock, service every deadline; [(t_out, t_in, index)].

    Each datagram is its index three times (4 bytes each), so one flipped byte cannot hide it.
    """
    out = []
    t_in = {}

    def payload(i: int) -> bytes:
        return i.to_bytes(4, "little") * 3

    def drain(now):
        for d in model.pop_due(now):
            a, b, c = (int.from_bytes(d[k:k + 4], "little") for k in (0, 4, 8))
            i = a if a in (b, c) else b
            out.append((now, t_in[i], i))

    now = 0.0
    for i in range(n):
        t = i * dt
        while (dl := model.next_deadline()) is not None and dl <= t:
            drain(dl)
        now = t
        t_in[i] = t
        model.submit(payload(i), now)
        drain(now)
    while (dl := model.next_deadline()) is not None:
        drain(dl)
    return out


def test_model_drop_rate_is_binomial_and_the_seed_fixes_which_packets():
    n, p = 20000, 0.1
    runs = {}
    for key, seed, extra in (("a", 5, {}), ("a2", 5, {}), ("b", 6, {}),
                             ("a_other_faults", 5, dict(delay=0.01, jitter=0.005, corrupt=0.3, duplicate=0.2))):
        m = FaultModel(Faults(drop=p, **extra), seed=seed, name=DOWN)
        out = _run_model(m, n)
        got = {i for _, _, i in out}
        runs[key] = set(range(n)) - got
        assert len(runs[key]) == m.stats.dropped
        assert balance(m.stats, len(out)) == 0
    rate = len(runs["a"]) / n
    assert abs(rate - p) <= binomial_3sigma(n, p)
    assert runs["a"] == runs["a2"]                  # same seed, same drops
    assert runs["a"] == runs["a_other_faults"]      # the drop stream is independent of the other faults
    assert len(runs["a"] ^ runs["b"]) > 0.15 * n    # another seed: about 2 p (1 - p) n differ
    up = FaultModel(Faults(drop=p), seed=5, name=UP)
    assert {i for _, _, i in _run_model(up, n)} != set(range(n)) - runs["a"]  # directions independent


def test_model_delay_is_uniform_in_delay_pm_jitter_and_keep_order_is_fifo():
    n = 5000
    m = FaultModel(Faults(delay=0.020, jitter=0.010), seed=1)
    out = _run_model(m, n)
    lat = np.array([to - ti for to, ti, _ in out])
    assert len(out) == n and m.stats.delayed == n
    assert lat.min() >= 0.010 - 1e-12 and lat.max() <= 0.030 + 1e-12
    assert sps.kstest(lat, sps.uniform(loc=0.010, scale=0.020).cdf).pvalue > 0.01
    assert abs(lat.mean() - 0.020) < 3 * 0.020 / math.sqrt(12 * n)
    order = [i for _, _, i in out]
    inversions = sum(1 for a, b in zip(order, order[1:]) if b < a)
    assert inversions > 0.1 * n  # 1 ms spacing, 20 ms spread: jitter reorders, as netem

    m2 = FaultModel(Faults(delay=0.020, jitter=0.010, keep_order=True), seed=1)
    out2 = _run_model(m2, n)
    assert [i for _, _, i in out2] == list(range(n))
    # same seed, same delay draws d_i: the FIFO release is max(t_i + d_i, previous release)
    d = {i: to - ti for to, ti, i in out}
    rel, expected = -math.inf, []
    for i in range(n):
        rel = max(i * 1e-3 + d[i], rel)
        expected.append(rel)
    assert np.allclose([to for to, _, _ in out2], expected, rtol=0, atol=1e-12)

    m3 = FaultModel(Faults(delay=0.005), seed=1)  # no jitter: constant, in order
    out3 = _run_model(m3, 100)
    assert [i for _, _, i in out3] == list(range(100))
    assert np.allclose([to - ti for to, ti, _ in out3], 0.005)


def test_model_duplicates_follow_their_original():
    n, p = 20000, 0.01
    m = FaultModel(Faults(duplicate=p), seed=3)
    order = [i for _, _, i in _run_model(m, n)]
    dups = [k for k in range(1, len(order)) if order[k] == order[k - 1]]
    assert len(order) == n + len(dups) and len(dups) == m.stats.duplicated
    assert sorted(set(order)) == list(range(n))
    assert abs(len(dups) / n - p) <= binomial_3sigma(n, p)
    assert balance(m.stats, len(order)) == 0


def test_model_reorder_swaps_a_held_packet_with_the_next():
    n, p = 20000, 0.05
    m = FaultModel(Faults(reorder=p), seed=4)
    out = _run_model(m, n)
    order = [i for _, _, i in out]
    at = adjacent_swaps(order)  # the output is the input with disjoint adjacent swaps
    assert all(out[k][0] == out[k + 1][0] for k in at)  # the held one leaves with its successor
    swaps = len(at)
    assert swaps == m.stats.reordered
    # a packet is held with probability p when none is held: p / (1 + p) of all packets
    assert abs(swaps / n - p / (1 + p)) <= binomial_3sigma(n, p / (1 + p))

    lone = FaultModel(Faults(reorder=1.0, reorder_timeout=0.2), seed=4)
    lone.submit(b"x", 10.0)
    assert lone.pop_due(10.1) == [] and lone.next_deadline() == pytest.approx(10.2)
    assert lone.pop_due(10.2) == [b"x"] and lone.stats.reordered == 0  # nothing overtook it


def _frames():
    """MAVLink 2 (plain and signed) and MAVLink 1 frames of different lengths."""
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    msgs = [mavlink2.MAVLink_heartbeat_message(2, 12, 129, 0x00060000, 4, 3),
            mavlink2.MAVLink_attitude_message(1234, 0.1, -0.2, 0.3, 1.0, -2.0, 3.0),
            mavlink2.MAVLink_statustext_message(4, b"Failsafe activated", 0, 0),
            mavlink2.MAVLink_set_attitude_target_message(99, 1, 1, 128, [1, 0, 0, 0], 0.1, 0.2, 0.3, 0.5)]
    out = [m.pack(mav) for m in msgs] + [m.pack(mav, force_mavlink1=True) for m in msgs[:2]]
    signer = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    signer.signing.secret_key = bytes(range(32))
    signer.signing.sign_outgoing = True
    signer.signing.link_id = 1
    signer.signing.timestamp = 1
    out += [m.pack(signer) for m in msgs[1:3]]
    return out


def test_corruption_hits_payload_or_crc_and_the_crc_rejects_every_corrupted_frame():
    frames = _frames()
    assert frames[-1][2] & 1  # the signed ones are signed
    rng = random.Random(0)
    hits: dict[int, set] = {}
    for j, buf in enumerate(frames):
        stx = buf[0]
        hdr = 10 if stx == 0xFD else 6
        crc_end = hdr + buf[1] + 2
        assert mavlink_regions(buf) == [(hdr, crc_end)]
        assert mavlink_regions(buf, header=True) == [(0, crc_end)]
        for _ in range(300):
            bad = corrupt_datagram(buf, rng, 1)
            diff = [k for k in range(len(buf)) if bad[k] != buf[k]]
            assert len(diff) == 1 and hdr <= diff[0] < crc_end  # never the header, never the signature
            hits.setdefault(j, set()).add(diff[0])
            rx = mavlink2.MAVLink(None)
            rx.robust_parsing = True
            if bad[2] & 1 and stx == 0xFD:
                rx.signing.secret_key = bytes(range(32))
            msgs = rx.parse_buffer(bad) or []
            assert [m.get_type() for m in msgs] == ["BAD_DATA"]
            assert "CRC" in msgs[0].reason and rx.total_receive_errors == 1
        good = mavlink2.MAVLink(None)
        good.robust_parsing = True
        parsed = good.parse_buffer(buf)
        assert len(parsed) == 1 and parsed[0].get_type() in ("HEARTBEAT", "ATTITUDE", "STATUSTEXT",
                                                             "SET_ATTITUDE_TARGET")
    # several frames in one datagram: one region per frame
    two = frames[0] + frames[1]
    l0 = len(frames[0])
    assert mavlink_regions(two) == [(10, l0), (l0 + 10, len(two))]
    # every position of the region is reachable (300 draws over 30 bytes); with header=True the header too
    assert hits[1] == set(range(10, len(frames[1])))
    hdr_hits = {[k for k in range(len(frames[1])) if c[k] != frames[1][k]][0]
                for c in (corrupt_datagram(frames[1], rng, 1, header=True) for _ in range(2000))}
    assert hdr_hits == set(range(len(frames[1])))
    # several bytes: distinct positions; a datagram that is not MAVLink is corrupted anywhere
    many = corrupt_datagram(frames[1], rng, 5)
    assert sum(a != b for a, b in zip(many, frames[1])) == 5
    junk = bytes(20)
    assert mavlink_regions(junk) == [(0, 20)] and corrupt_datagram(junk, rng, 1) != junk


def test_model_cuts_discard_arrivals_and_departures_and_counters_balance():
    m = FaultModel(Faults(delay=0.05, cuts=((1.0, 0.5),)), seed=0, t0=0.0)
    out = _run_model(m, 3000)
    arrived = {i for _, _, i in out}
    for i in range(3000):
        t_in, t_out = i * 1e-3, i * 1e-3 + 0.05
        in_cut = 1.0 <= t_in < 1.5 or 1.0 <= t_out < 1.5
        assert (i not in arrived) == in_cut, i
    assert m.stats.cut == 3000 - len(arrived) and balance(m.stats, len(out)) == 0
    # a manual cut, and set_origin moving the configured ones
    m2 = FaultModel(Faults(cuts=((1.0, 0.5),)), seed=0)
    m2.set_origin(10.0)
    assert not m2.cut_active(1.2) and m2.cut_active(11.2) and not m2.cut_active(11.5)
    m2.cut(20.0, 2.0)
    assert m2.cut_active(21.9) and not m2.cut_active(22.0)
    m2.submit(b"a", 21.0)
    assert m2.stats.cut == 1 and m2.pop_due(21.0) == []


def test_fault_settings_are_validated_and_addresses_parsed():
    for bad in (dict(drop=1.5), dict(drop=-0.1), dict(delay=-1.0), dict(jitter=math.inf),
                dict(corrupt_bytes=0), dict(cuts=((1.0, 0.0),)), dict(reorder_timeout=0.0)):
        with pytest.raises(ValueError):
            Faults(**bad)
    f = Faults(drop=0.1, delay=0.02, jitter=0.01, cuts=[(10, 2)])
    assert f.cuts == ((10.0, 2.0),) and not f.clean and Faults().clean
    assert f.describe() == "drop 10 %, delay 20 ms +- 10 ms, cut 2 s at 10 s"
    assert parse_address("127.0.0.1:14540") == ("127.0.0.1", 14540)
    assert parse_address(":14540") == ("127.0.0.1", 14540) and parse_address(14540) == ("127.0.0.1", 14540)
    assert parse_address(("0.0.0.0", "14550")) == ("0.0.0.0", 14550)
    for bad in ("host:port", "1.2.3.4:70000", ("a",)):
        with pytest.raises(ValueError):
            parse_address(bad)


# ============================================================================ part 2: UDP
class Endpoint:
    """A pymavlink peer on a loopback UDP socket; a thread timestamps every datagram received."""

    def __init__(self, sysid: int, compid: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.addr = self.sock.getsockname()
        self.mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.rx: list[tuple[float, bytes, tuple]] = []
        self._stop = False
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while not self._stop:
            try:
                data, addr = self.sock.recvfrom(65535)
            except socket.timeout:
                continue
            except OSError:
                return
            self.rx.append((time.monotonic(), data, addr))

    def close(self) -> None:
        self._stop = True
        self._thread.join(1.0)
        self.sock.close()

    def decode(self):
        """[(t, message)] of everything received, decoded one datagram at a time (BAD_DATA kept)."""
        p = mavlink2.MAVLink(None)
        p.robust_parsing = True
        out = []
        for t, data, _ in self.rx:
            for m in p.parse_buffer(data) or []:
                out.append((t, m))
        return out, p


def down_frames(ep: Endpoint, n: int) -> list[bytes]:
    """ATTITUDE from the vehicle, time_boot_ms = index."""
    return [ep.mav.attitude_encode(i, 1e-4 * i, -1e-4 * i, 0.5, 0.0, 0.0, 0.0).pack(ep.mav) for i in range(n)]


def up_frames(ep: Endpoint, n: int) -> list[bytes]:
    """SET_ATTITUDE_TARGET from the client, time_boot_ms = index."""
    return [ep.mav.set_attitude_target_encode(i, 1, 1, 128, [1, 0, 0, 0], 0.0, 0.0, 1e-4 * i, 0.5).pack(ep.mav)
            for i in range(n)]


class Link:
    """Vehicle and client endpoints around a relay (the relay in a background thread)."""

    def __init__(self, seed: int, **relay_kw):
        self.vehicle = Endpoint(1, 1)
        self.client = Endpoint(255, 190)
        self.relay = Relay(client=self.client.addr, seed=seed, **relay_kw)

    def __enter__(self):
        self.relay.start_thread()
        # the vehicle speaks first (the relay learns its address), the client learns the relay's
        self.vehicle.sock.sendto(self.vehicle.mav.heartbeat_encode(2, 12, 0, 0, 3).pack(self.vehicle.mav),
                                 self.relay.vehicle_side)
        wait_for(lambda: self.client.rx, 2.0)
        self.client_dest = self.client.rx[0][2]
        self.client.rx.clear()  # (the relay counted that heartbeat as down received / sent)
        return self

    def __exit__(self, *exc):
        self.relay.stop_thread()
        self.vehicle.close()
        self.client.close()

    def blast(self, down: list[bytes] | None, up: list[bytes] | None, burst: int = 25, pause: float = 0.002):
        """Send both lists interleaved, in bursts; return the send times [(t_down, t_up)]."""
        n = max(len(down or ()), len(up or ()))
        times = []
        vs, cs = self.vehicle.sock, self.client.sock
        vdest, cdest = self.relay.vehicle_side, self.client_dest
        for i in range(n):
            t = time.monotonic()
            if down is not None and i < len(down):
                vs.sendto(down[i], vdest)
            if up is not None and i < len(up):
                cs.sendto(up[i], cdest)
            times.append(t)
            if i % burst == burst - 1:
                time.sleep(pause)
        return times

    def settle(self, n_down: int, n_up: int, timeout: float = 10.0):
        """Wait until the relay got everything and both endpoints got all the relay sent."""
        def done():
            s = self.relay.stats
            return (s.down.received >= n_down and s.up.received >= n_up and s.down.pending == 0
                    and s.up.pending == 0 and len(self.client.rx) + 1 >= s.down.sent
                    and len(self.vehicle.rx) >= s.up.sent)
        wait_for(done, timeout)
        time.sleep(0.05)
        return self.relay.stats


def wait_for(cond, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise TimeoutError("condition not met in time")
        time.sleep(0.005)


def indices(ep: Endpoint, mtype: str) -> list[int]:
    msgs, _ = ep.decode()
    return [m.time_boot_ms for _, m in msgs if m.get_type() == mtype]


def run_drop(seed: int) -> dict:
    with Link(seed) as link:
        assert link.client_dest == link.relay.client_side  # the client answers to the relay's source
        assert link.relay.vehicle_addr == link.vehicle.addr  # learned from the vehicle's packets
        link.relay.set_faults(Faults(drop=0.1))
        link.blast(down_frames(link.vehicle, N_BIG), up_frames(link.client, N_BIG))
        st = link.settle(N_BIG + 1, N_BIG)
        got_down = indices(link.client, "ATTITUDE")
        got_up = indices(link.vehicle, "SET_ATTITUDE_TARGET")
    assert st.down.received == N_BIG + 1 and st.up.received == N_BIG  # no loss before the relay
    assert len(got_down) == st.down.sent - 1 and len(got_up) == st.up.sent  # nor after it
    assert balance(st.down) == 0 and balance(st.up) == 0
    return {DOWN: set(range(N_BIG)) - set(got_down), UP: set(range(N_BIG)) - set(got_up), "stats": st}


def test_udp_drop_10_percent_both_directions_and_same_seed_same_drops():
    a = run_drop(seed=11)
    b = run_drop(seed=11)
    for d in (DOWN, UP):
        rate = len(a[d]) / N_BIG
        assert abs(rate - 0.10) <= 0.03, (d, rate)
        assert a[d] == b[d], d                    # the same seed drops the same packets
        assert len(a[d]) == a["stats"][d].dropped
    assert a[DOWN] != a[UP]                        # each direction has its own stream
    print(f"drop: down {len(a[DOWN]) / N_BIG:.4f}, up {len(a[UP]) / N_BIG:.4f}")


async def test_udp_delay_and_jitter_latency_in_the_tests_event_loop():
    """Relay in this test's loop (``async with``); 20 +- 10 ms down, 5 ms up."""
    loop = asyncio.get_running_loop()
    n = 600
    sent: dict = {DOWN: {}, UP: {}}
    recv: dict = {DOWN: {}, UP: {}}

    class Rx(asyncio.DatagramProtocol):
        def __init__(self, direction):
            self.d = direction
            self.p = mavlink2.MAVLink(None)

        def datagram_received(self, data, addr):
            t = time.monotonic()
            for m in self.p.parse_buffer(data) or []:
                recv[self.d][m.time_boot_ms] = t

    c_tr, _ = await loop.create_datagram_endpoint(lambda: Rx(DOWN), local_addr=("127.0.0.1", 0))
    v_tr, _ = await loop.create_datagram_endpoint(lambda: Rx(UP), local_addr=("127.0.0.1", 0))
    v_ep = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    c_ep = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    client_addr = c_tr.get_extra_info("sockname")
    try:
        async with Relay(client=client_addr, vehicle=v_tr.get_extra_info("sockname"), seed=2,
                         down=Faults(delay=0.020, jitter=0.010), up=Faults(delay=0.005)) as relay:
            assert relay.running and relay.started_at is not None
            for i in range(n):
                t = time.monotonic()
                v_tr.sendto(v_ep.attitude_encode(i, 0, 0, 0, 0, 0, 0).pack(v_ep), relay.vehicle_side)
                c_tr.sendto(c_ep.set_attitude_target_encode(i, 1, 1, 128, [1, 0, 0, 0], 0, 0, 0, 0.5).pack(c_ep),
                            relay.client_side)
                sent[DOWN][i] = sent[UP][i] = t
                await asyncio.sleep(0.002)
            await asyncio.sleep(0.1)
            st = relay.stats
    finally:
        c_tr.close()
        v_tr.close()
    assert st.down.sent == n == st.up.sent and len(recv[DOWN]) == n == len(recv[UP])
    assert balance(st.down) == 0 and st.down.discarded == 0
    lat = {d: 1e3 * np.array([recv[d][i] - sent[d][i] for i in range(n)]) for d in (DOWN, UP)}
    ld = lat[DOWN]
    p1, p10, p50, p90, p99 = np.percentile(ld, [1, 10, 50, 90, 99])
    print(f"down latency ms: min {ld.min():.2f} p10 {p10:.2f} p50 {p50:.2f} p90 {p90:.2f} p99 {p99:.2f} "
          f"max {ld.max():.2f}; up: min {lat[UP].min():.2f} p50 {np.median(lat[UP]):.2f} "
          f"max {lat[UP].max():.2f}; relay late_max {1e3 * st.down.lateness_max:.2f} ms")
    assert ld.min() >= 10.0 - 1e-6                 # never early
    # [10, 30] ms + timer / scheduling latency: an idle machine gives p99 ~31 and max ~32 ms; the
    # bounds leave room for a loaded CI machine's stalls (a single 10-40 ms one moves only the max)
    assert p99 <= 40.0 and ld.max() <= 80.0
    # uniform on [10, 30] ms, shifted by the loop's wake-up latency (epoll rounds timeouts up to 1 ms)
    for p, expected in ((p10, 12.0), (p50, 20.0), (p90, 28.0)):
        assert -1.0 <= p - expected <= 4.0, (p, expected)
    assert lat[UP].min() >= 5.0 - 1e-6 and np.median(lat[UP]) < 8.0  # the other direction's own setting


def test_udp_duplicate_one_percent():
    with Link(seed=21, rcvbuf=1 << 22) as link:
        link.relay.set_faults(down=Faults(duplicate=0.01))
        link.blast(down_frames(link.vehicle, N_BIG), None)
        st = link.settle(N_BIG + 1, 0)
        order = indices(link.client, "ATTITUDE")
    dups = [k for k in range(1, len(order)) if order[k] == order[k - 1]]
    frac = len(dups) / N_BIG
    print(f"duplicates: {frac:.4f}")
    assert sorted(set(order)) == list(range(N_BIG)) and len(order) == N_BIG + len(dups)
    assert len(dups) == st.down.duplicated and abs(frac - 0.01) <= 0.005
    assert st.up.received == 0 and balance(st.down) == 0


def test_udp_reorder_is_observed_as_adjacent_swaps():
    n = 2000
    with Link(seed=31) as link:
        link.relay.set_faults(down=Faults(reorder=0.05))
        link.blast(down_frames(link.vehicle, n), None)
        st = link.settle(n + 1, 0)
        order = indices(link.client, "ATTITUDE")
    swapped = adjacent_swaps(order)  # each held datagram arrives right after its successor
    assert len(swapped) == st.down.reordered
    print(f"reordered: {len(swapped) / n:.4f}")
    assert 0.03 <= len(swapped) / n <= 0.07


def test_udp_corrupted_frames_fail_the_receivers_crc_and_the_rest_decode():
    with Link(seed=41) as link:
        link.relay.set_faults(down=Faults(corrupt=0.02), up=Faults(corrupt=0.02))
        link.blast(down_frames(link.vehicle, N_BIG), up_frames(link.client, N_BIG))
        st = link.settle(N_BIG + 1, N_BIG)
        down_msgs, down_parser = link.client.decode()
        up_msgs, up_parser = link.vehicle.decode()
    for d, msgs, parser, mtype in ((DOWN, down_msgs, down_parser, "ATTITUDE"),
                                   (UP, up_msgs, up_parser, "SET_ATTITUDE_TARGET")):
        bad = [m for _, m in msgs if m.get_type() == "BAD_DATA"]
        good = [m for _, m in msgs if m.get_type() == mtype]
        assert len(bad) == st[d].corrupted == parser.total_receive_errors
        assert all("invalid MAVLink CRC" in m.reason for m in bad)
        assert len(good) + len(bad) == N_BIG
        frac = len(bad) / N_BIG
        print(f"corrupted {d}: {frac:.4f}")
        assert abs(frac - 0.02) <= binomial_3sigma(N_BIG, 0.02)
        for m in good:  # what decodes is intact
            i = m.time_boot_ms
            if d == DOWN:
                assert m.roll == pytest.approx(1e-4 * i, abs=1e-7) and m.pitch == pytest.approx(-1e-4 * i, abs=1e-7)
            else:
                assert m.body_yaw_rate == pytest.approx(1e-4 * i, abs=1e-7) and m.thrust == 0.5


def test_udp_cut_drops_everything_for_its_duration():
    n, period = 600, 0.0025  # 1.5 s at 400 Hz per direction
    with Link(seed=51) as link:
        t0 = link.relay.started_at
        # down: a configured cut (s after the relay's start), up: a live cut started by the test
        rel = time.monotonic() - t0
        link.relay.set_faults(down=Faults(cuts=((rel + 0.5, 0.5),)))
        down, up = down_frames(link.vehicle, n), up_frames(link.client, n)
        times, t_live = [], None
        for i in range(n):
            t = time.monotonic()
            if t_live is None and t - t0 >= rel + 0.7:
                link.relay.cut(0.4, direction=UP)
                t_live = time.monotonic()
                t = t_live
            link.vehicle.sock.sendto(down[i], link.relay.vehicle_side)
            link.client.sock.sendto(up[i], link.client_dest)
            times.append(t - t0)
            time.sleep(max(0.0, t + period - time.monotonic()))
        st = link.settle(n + 1, n)
        got = {DOWN: set(indices(link.client, "ATTITUDE")), UP: set(indices(link.vehicle, "SET_ATTITUDE_TARGET"))}
    windows = {DOWN: (rel + 0.5, rel + 1.0), UP: (t_live - t0, t_live - t0 + 0.4)}
    # the relay's thread decides at receipt: a datagram sent just before a cut's edge and read just
    # after it is cut; eps allows that much lateness (well under 1 ms on an idle machine)
    eps = 0.05
    for d, (a, b) in windows.items():
        inside = [i for i, t in enumerate(times) if a + eps <= t <= b - eps]
        outside = [i for i, t in enumerate(times) if t < a - eps or t > b + eps]
        assert len(inside) > 0.5 * (b - a - 2 * eps) / period
        assert not got[d] & set(inside), d                 # nothing crosses a cut
        assert set(outside) <= got[d], d                   # everything else does
        assert st[d].cut == n - len(got[d]) and balance(st[d]) == 0
        print(f"cut {d}: {b - a:.3f} s, {st[d].cut} datagrams cut")


def test_relay_api_contracts():
    c = Endpoint(255, 190)
    try:
        r = Relay(client=c.addr, listen="127.0.0.1:0", seed=None)
        assert r.vehicle_side_port > 0 and r.client_side_port > 0 and r.vehicle_side_port != r.client_side_port
        assert isinstance(r.seed, int)  # a random seed, reported
        assert r.started_at is None and not r.running and r.stats.elapsed == 0.0
        with r:
            assert r.running
            with pytest.raises(RuntimeError):
                r.start_thread()
            # the uplink before the vehicle has spoken goes nowhere, and is counted
            c.sock.sendto(b"\xfd\x00", r.client_side)
            wait_for(lambda: r.stats.up.received == 1, 2.0)
            assert r.stats.up.no_peer == 1 and r.vehicle_addr is None
            r.set_faults(Faults(delay=5.0))
            v = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            v.sendto(b"late", r.vehicle_side)
            wait_for(lambda: r.stats.down.pending == 1, 2.0)
            v.close()
        st = r.stats
        assert st.down.discarded == 1 and st.down.pending == 0 and balance(st.down) == 0 and not r.running
        with pytest.raises(RuntimeError):
            asyncio.run(r.start())  # a relay runs once
        d = st.as_dict()
        assert d["down"]["received"] == 1 and d["seed"] == r.seed and "received" in st.table()
    finally:
        c.close()


def _cli(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "offboard.commands.relay", *args], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_cli_relays_with_per_direction_faults_and_prints_counters_on_sigint():
    client = Endpoint(255, 190)
    vehicle = Endpoint(1, 1)
    proc = _cli("--listen", "127.0.0.1:0", "--client", f"127.0.0.1:{client.addr[1]}", "--drop", "50%",
                "--up-drop", "0", "--seed", "3", "--json", "--stats-every", "0.2")
    try:
        line = proc.stderr.readline()
        port = int(line.split("vehicle side 127.0.0.1:")[1].split()[0])
        banner = [proc.stderr.readline() for _ in range(4)]
        assert "drop 50 %" in banner[1] and "up   (client->vehicle): none" in banner[2] and "seed 3" in banner[3]
        n = 1000
        frames = down_frames(vehicle, n)
        for i, f in enumerate(frames):
            vehicle.sock.sendto(f, ("127.0.0.1", port))
            if i % 50 == 49:
                time.sleep(0.002)
        wait_for(lambda: client.rx, 2.0)
        dest = client.rx[0][2]
        ups = up_frames(client, 200)
        for f in ups:
            client.sock.sendto(f, dest)
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
        client.close()
        vehicle.close()
    assert proc.returncode == 0, err
    st = json.loads(out)
    assert "t=" in err  # --stats-every lines
    assert st["seed"] == 3 and st["down"]["received"] == n and st["up"]["received"] == 200
    assert st["down"]["sent"] == len(client.rx) and st["up"]["sent"] == 200 == len(vehicle.rx)
    assert abs(st["down"]["dropped"] / n - 0.5) <= binomial_3sigma(n, 0.5)
    assert st["up"]["dropped"] == 0 and st["vehicle"] == f"127.0.0.1:{vehicle.addr[1]}"


def test_cli_duration_table_and_errors():
    proc = _cli("--listen", "127.0.0.1:0", "--duration", "0.3", "--delay", "10", "--cut-at", "1", "--cut-for", "2",
                "--quiet")
    out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0 and err == ""
    lines = out.splitlines()
    assert lines[0].split()[:3] == ["direction", "received", "dropped"] and len(lines) == 4
    assert lines[1].split()[:3] == ["down", "(vehicle->client)", "0"] and lines[3].startswith("seed ")
    for bad in (["--drop", "2"], ["--cut-at", "1"], ["--cut-at", "1", "--cut-at", "2", "--cut-for", "1",
                                                     "--cut-for", "1", "--cut-for", "1"]):
        proc = _cli("--listen", "127.0.0.1:0", "--duration", "0.1", *bad)
        _, err = proc.communicate(timeout=10)
        assert proc.returncode == 2 and ("error" in err), (bad, err)


def test_register_adds_the_relay_subcommand():
    import argparse

    from offboard.commands import relay as cmd

    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="command")
    cmd.register(sub)
    a = p.parse_args(["relay", "--drop", "10%", "--down-delay", "20", "--up-jitter", "5", "--cut-at", "3",
                      "--cut-for", "2", "--down-keep-order"])
    f = cmd.faults_from_args(a)
    assert f[DOWN] == Faults(drop=0.1, delay=0.02, keep_order=True, cuts=((3.0, 2.0),))
    assert f[UP] == Faults(drop=0.1, jitter=0.005, cuts=((3.0, 2.0),))
    assert a.func is cmd.run


# ============================================================================ part 3: mock FCU
OFFBOARD = 6 << 16
HOLD = (4 << 16) | (3 << 24)
LAND = (4 << 16) | (6 << 24)


class MavClient:
    """A pymavlink client listening like MAVSDK (udpin), plus a direct GCS-link observer."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.gcs.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.gcs.bind(("127.0.0.1", 0))
        self.gcs.setblocking(False)
        self.mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
        self.rx = mavlink2.MAVLink(None)
        self.rx.robust_parsing = True
        self.gcs_rx = mavlink2.MAVLink(None)
        self.peer = None
        self.msgs: list = []      # (t, msg) through the relay
        self.gcs_msgs: list = []  # (t, msg) on the GCS link (not relayed)
        self.setpoint = None
        self.next_sp = 0.0
        self.sent_t: list[float] = []  # when each setpoint left (time.monotonic)

    def close(self):
        self.sock.close()
        self.gcs.close()

    def send(self, msg):
        if self.peer is not None:
            self.sock.sendto(msg.pack(self.mav), self.peer)

    def pump(self, seconds: float, until=None):
        """Receive (and stream the setpoint at 50 Hz) for ``seconds`` or until ``until()``."""
        end = time.monotonic() + seconds
        while True:
            now = time.monotonic()
            if now >= end or (until is not None and until()):
                return
            if self.setpoint is not None and now >= self.next_sp:
                self.send(self.setpoint)
                self.sent_t.append(now)
                self.next_sp = now + 0.02
            timeout = max(0.0, min(end, self.next_sp if self.setpoint is not None else end) - now)
            ready = select.select([self.sock, self.gcs], [], [], timeout)[0]
            t = time.monotonic()
            if self.sock in ready:
                while True:
                    try:
                        data, addr = self.sock.recvfrom(65535)
                    except BlockingIOError:
                        break
                    self.peer = addr
                    for m in self.rx.parse_buffer(data) or []:
                        if m.get_type() == "BAD_DATA":
                            continue
                        self.msgs.append((t, m))
            if self.gcs in ready:
                while True:
                    try:
                        data, _ = self.gcs.recvfrom(65535)
                    except BlockingIOError:
                        break
                    for m in self.gcs_rx.parse_buffer(data) or []:
                        self.gcs_msgs.append((t, m))

    def command(self, command: int, *params: float, tries: int = 6) -> int:
        """COMMAND_LONG to 1/1 with 0.5 s retries (acks can be lost too); the result."""
        p = list(params) + [0.0] * (7 - len(params))
        for attempt in range(tries):
            start = len(self.msgs)
            self.send(self.mav.command_long_encode(1, 1, command, attempt, *p))
            self.pump(0.5, until=lambda: any(m.get_type() == "COMMAND_ACK" and m.command == command
                                             for _, m in self.msgs[start:]))
            acks = [m for _, m in self.msgs[start:] if m.get_type() == "COMMAND_ACK" and m.command == command]
            if acks:
                return acks[-1].result
        raise TimeoutError(f"no COMMAND_ACK for {command}")

    def heartbeats(self, msgs, t_from=-math.inf, t_to=math.inf):
        return [(t, m) for t, m in msgs if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1
                and t_from <= t <= t_to]


#: periodic streams of the mock's API link with a sample time: (message, stamp field, unit in us)
_STAMPED = (("ATTITUDE", "time_boot_ms", 1000), ("ATTITUDE_QUATERNION", "time_boot_ms", 1000),
            ("GLOBAL_POSITION_INT", "time_boot_ms", 1000), ("LOCAL_POSITION_NED", "time_boot_ms", 1000),
            ("HIGHRES_IMU", "time_usec", 1), ("ODOMETRY", "time_usec", 1),
            ("ATTITUDE_TARGET", "time_boot_ms", 1000), ("SERVO_OUTPUT_RAW", "time_usec", 1))


def stream_loss(msgs, t_from: float, t_to: float) -> tuple[int, int]:
    """(received, lost) of the periodic streams in [t_from, t_to], from the gaps in their sample times.

    Each stream is sent every fixed interval of simulated time; a gap of k intervals means k - 1
    messages lost. (The HEARTBEAT/MAVLink sequence number cannot be used: the mock leaves it at 0.)
    """
    seen = lost = 0
    for name, fld, unit in _STAMPED:
        stamps = np.array([getattr(m, fld) * unit for t, m in msgs
                           if t_from <= t <= t_to and m.get_type() == name], dtype=float)
        if len(stamps) < 10:
            continue
        diffs = np.diff(np.sort(stamps))
        interval = np.median(diffs)
        seen += len(stamps)
        lost += int(np.sum(np.maximum(np.rint(diffs / interval) - 1, 0)))
    return seen, lost


def statustexts(msgs) -> list[tuple[float, str]]:
    """[(t of the first chunk, text)], the chunks of a long STATUSTEXT (same id) joined."""
    out, parts = [], {}
    for t, m in msgs:
        if m.get_type() != "STATUSTEXT":
            continue
        text = m.text if isinstance(m.text, str) else m.text.decode()
        if m.id == 0:
            out.append((t, text))
            continue
        t0, chunks = parts.setdefault(m.id, (t, {}))
        chunks[m.chunk_seq] = text
        if len(text) < 50:  # the last chunk
            out.append((t0, "".join(chunks[k] for k in sorted(chunks))))
            del parts[m.id]
    return out


@pytest.mark.slow
def test_mock_behind_the_relay_10_percent_loss_then_a_cut_triggers_the_offboard_failsafe():
    from mock_fcu.testing import running_mock

    cl = MavClient()
    relay = Relay(client=cl.sock.getsockname(), faults=Faults(drop=0.10), seed=7)
    try:
        # offboard loss -> Hold (COM_OBL_RC_ACT 5) after COM_OF_LOSS_T = 0.5 s: Hold then lasts 1.5 s
        # of the 2 s cut, so the 1 Hz HEARTBEAT of the GCS link reports it at least once
        with relay, running_mock("--param", "COM_OBL_RC_ACT=5", "--param", "COM_OF_LOSS_T=0.5",
                                 api_port=relay.vehicle_side_port, gcs_port=cl.gcs.getsockname()[1]):
            cl.pump(15.0, until=lambda: cl.heartbeats(cl.msgs))
            assert cl.heartbeats(cl.msgs), "no heartbeat through the relay"
            assert cl.peer == relay.client_side
            # hold 1.5 m above the start point: position setpoints first, then arm, then OFFBOARD
            cl.setpoint = cl.mav.set_position_target_local_ned_encode(
                0, 1, 1, mavlink2.MAV_FRAME_LOCAL_NED, 56 | 448 | 2048, 0.0, 0.0, -1.5, 0, 0, 0, 0, 0, 0, 0.0, 0.0)
            cl.pump(0.5)
            assert cl.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) == mavlink2.MAV_RESULT_ACCEPTED
            assert cl.command(mavlink2.MAV_CMD_DO_SET_MODE, 1.0, 6.0) == mavlink2.MAV_RESULT_ACCEPTED
            t_ob = time.monotonic()
            cl.pump(3.0)
            hb = cl.heartbeats(cl.msgs, t_ob + 0.1)
            assert len(hb) >= 1 and all(m.custom_mode == OFFBOARD and m.base_mode & 128 for _, m in hb)
            seen, lost = stream_loss(cl.msgs, t_ob, time.monotonic())
            loss = lost / (seen + lost)
            st = relay.stats
            print(f"client-measured loss {loss:.4f} over {seen + lost} messages; relay: down "
                  f"{st.down.dropped}/{st.down.received}, up {st.up.dropped}/{st.up.received}")
            # ~330 stamped messages/s for 3 s (~990) at real time; a loaded machine sends fewer
            assert seen + lost > 500 and abs(loss - 0.10) <= binomial_3sigma(seen + lost, 0.10)
            assert abs(st.down.dropped / st.down.received - 0.10) <= binomial_3sigma(st.down.received, 0.10)

            t_cut = time.monotonic()
            relay.cut(2.0)
            n_before = len(cl.msgs)
            cl.pump(2.0)
            t_end = t_cut + 2.0
            cl.pump(2.5, until=lambda: cl.heartbeats(cl.msgs, t_end + 0.05))
            # PX4's smooth take-off (MPC_TKO_RAMP_T, the mock since de664fd) reaches 1 m about 4 s after
            # OFFBOARD and Hold holds where it is: the climb to 1.5 m ends after the cut
            cl.pump(6.0)
            st = relay.stats
    finally:
        cl.close()
    # through the relay: nothing during the cut, the link back after it
    during = [m for t, m in cl.msgs[n_before:] if t_cut + 0.01 <= t <= t_end - 0.01]
    assert during == []
    assert st.down.cut > 300 and st.up.cut >= 50  # ~300 msg/s telemetry, 50 Hz setpoints (~100), for 2 s
    after = cl.heartbeats(cl.msgs, t_end + 0.05)
    assert after, "no heartbeat after the cut"
    # the GCS link (not relayed) saw the failsafe: Hold COM_OF_LOSS_T = 0.5 s into the cut, and
    # OFFBOARD again as soon as the setpoints came back (PX4: the failsafe clears with its condition)
    # (times from the STATUSTEXTs that announce the mode changes, whatever their wording)
    texts = statustexts(cl.gcs_msgs)
    fs = [t for t, s in texts if t > t_cut and "Hold" in s]
    back = [t for t, s in texts if t > t_end - 0.01 and "Offboard" in s]
    assert fs and back, texts
    print(f"failsafe {fs[0] - t_cut:.3f} s after the cut started, OFFBOARD again {back[0] - t_end:.3f} s "
          f"after it ended; relay cut down {st.down.cut}, up {st.up.cut}")
    # the last setpoint before the cut + 0.5 s (~0.52 s measured); the upper bounds leave room for a
    # real-time mock that a loaded machine slows
    assert t_cut + 0.4 <= fs[0] <= t_cut + 1.0  # (Hold must last for one 1 Hz heartbeat before t_end)
    assert t_end - 0.01 <= back[0] <= t_end + 0.6
    # This process streams the setpoints and runs the relay: starved by a loaded machine for longer
    # than COM_OF_LOSS_T after the cut, it loses OFFBOARD again, as it would on PX4 (CI, 2026-12-22,
    # six workers at load 8: a Hold heartbeat after OFFBOARD came back). A second failsafe must follow
    # such a gap in the stream (>= 0.4 s: with the relay's 10 % losses it reaches 0.5 s); the checks
    # of the link after the cut then end there.
    sent = [t for t in cl.sent_t if t > back[0]]
    gap = max(np.diff(sent)) if len(sent) > 1 else 0.0
    again = [t for t, s in texts if t > back[0] + 0.01 and "Hold" in s]
    t_stop = again[0] if again else math.inf
    if again:
        print(f"failsafe again {again[0] - back[0]:.3f} s after OFFBOARD came back: the stream stalled "
              f"{gap:.3f} s")
        assert gap >= 0.4, (again, gap)
    gcs_hb = cl.heartbeats(cl.gcs_msgs)
    in_hold = [m.custom_mode for t, m in gcs_hb if fs[0] < t < t_end]
    assert len(in_hold) >= 1 and set(in_hold) == {HOLD}
    assert all(m.custom_mode == OFFBOARD for t, m in gcs_hb if t_ob < t < fs[0] - 0.01)
    assert all(m.custom_mode == OFFBOARD for t, m in gcs_hb if back[0] + 0.01 < t < t_stop)
    if not again:
        assert after[-1][1].custom_mode == OFFBOARD  # the client (through the relay) sees it too
    assert all(m.base_mode & 128 for t, m in gcs_hb if t > t_ob)  # armed throughout
    # the setpoints got through the lossy relay: the vehicle climbed to the 1.5 m setpoint and holds it
    # (the last 2 s of the 6 s after the cut; a second Hold holds wherever the climb was)
    t_last = max(t for t, _ in cl.msgs)
    z = [m.z for t, m in cl.msgs if m.get_type() == "LOCAL_POSITION_NED" and t > t_last - 2.0]
    print(f"altitude after the cut: {-np.mean(z):.3f} m")
    assert z and (again or max(abs(v + 1.5) for v in z) < 0.2)
    record("netem_loss_pct", 100.0 * loss, unit="%")
    record("netem_loss_messages", seen + lost)
    record("netem_cut_down", st.down.cut)
    record("netem_cut_up", st.up.cut)
    record("netem_failsafe_s", fs[0] - t_cut, unit="s")
    record("netem_back_s", back[0] - t_end, unit="s")
    record("netem_altitude_m", -float(np.mean(z)), unit="m")
