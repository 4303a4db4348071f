"""A raw pymavlink MAVLink FTP client for the tests: one request, one reply, as the bytes go.

The same calls run against the mock and against PX4 SITL (tests/test_mock_ftp.py), so their
replies (opcodes, error codes, sizes, data) can be compared field by field. The payload layout
is :class:`mock_fcu.ftp.FtpPayload` (PX4's MavlinkFTP::PayloadHeader).
"""

from __future__ import annotations

import os
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from mock_fcu.ftp import MAX_DATA, FtpPayload, Op  # noqa: E402


class FtpClient:
    """FTP requests over a pymavlink connection that listens on ``port`` (``udpin``)."""

    def __init__(self, port: int, target_system: int = 1, target_component: int = 1):
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=246,
                                               source_component=190, dialect="common")
        self.target = (target_system, target_component)
        self.seq = 0

    def close(self) -> None:
        self.conn.close()

    def wait_heartbeat(self, timeout: float = 30.0) -> None:
        hb = self.conn.wait_heartbeat(timeout=timeout)
        assert hb is not None, "no HEARTBEAT"
        self.target = (hb.get_srcSystem(), hb.get_srcComponent())

    def send_raw(self, payload: bytes, target=None) -> None:
        ts, tc = target if target is not None else self.target
        self.conn.mav.file_transfer_protocol_send(0, ts, tc, list(payload))

    def replies(self, timeout: float = 3.0, count: int = 1) -> list[FtpPayload]:
        """Up to ``count`` FTP replies addressed to us, within ``timeout`` s."""
        out: list[FtpPayload] = []
        end = time.monotonic() + timeout
        while len(out) < count:
            left = end - time.monotonic()
            if left <= 0:
                break
            m = self.conn.recv_match(type="FILE_TRANSFER_PROTOCOL", blocking=True, timeout=left)
            if m is None:
                break
            if m.target_system in (0, 246):
                out.append(FtpPayload.unpack(m.payload))
        return out

    def request(self, op: int, data: bytes = b"", session: int = 0, offset: int = 0,
                size: int | None = None, seq: int | None = None, timeout: float = 5.0) -> FtpPayload:
        """Send one request and return its reply (AssertionError if none comes)."""
        if seq is None:
            seq = self.seq
        p = FtpPayload(seq_number=seq, session=session, opcode=op,
                       size=len(data) if size is None else size, offset=offset, data=data)
        self.send_raw(p.pack())
        self.seq = (seq + 2) & 0xFFFF
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for r in self.replies(end - time.monotonic()):
                if r.seq_number == (seq + 1) & 0xFFFF:
                    return r
        raise AssertionError(f"no reply to opcode {op} seq {seq}")

    # conveniences ---------------------------------------------------------
    def list_dir(self, path: str) -> list[str]:
        """Every entry of ``path`` (ListDirectory from offset 0 until EOF), skip entries as 'S'."""
        entries: list[str] = []
        while True:
            r = self.request(Op.LIST_DIRECTORY, path.encode(), offset=len(entries))
            if r.opcode == Op.NAK:
                assert r.error == 6, f"list {path}: NAK {list(r.data[:r.size])}"
                return entries
            got = [e.decode("utf-8", "replace") for e in r.data[:r.size].split(b"\0") if e]
            if not got:
                return entries
            entries += got

    def read_file(self, path: str) -> bytes:
        """OpenFileRO, ReadFile until EOF, TerminateSession."""
        r = self.request(Op.OPEN_FILE_RO, path.encode())
        assert r.opcode == Op.ACK, f"open {path}: {list(r.data[:r.size])}"
        out = b""
        while True:
            r = self.request(Op.READ_FILE, offset=len(out), size=MAX_DATA)
            if r.opcode == Op.NAK:
                break
            out += r.data[:r.size]
        self.request(Op.TERMINATE_SESSION)
        return out
