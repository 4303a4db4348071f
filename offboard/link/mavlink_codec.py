"""MAVLink 2 frames of the hot messages with one ``struct`` call: the fast path of both ends.

pymavlink's byte-by-byte parser costs about 9 us per message and its ``encode`` + ``pack``
4-5 us (measured here, Python 3.11). Both the companion-computer link
(:mod:`offboard.flight.transport.pymavlink_link`) and the mock FCU (:mod:`mock_fcu.server`)
exchange a few messages every control step (ATTITUDE_QUATERNION, LOCAL_POSITION_NED one way,
SET_ATTITUDE_TARGET the other), so those go through :class:`FrameCodec`, everything else
through pymavlink.

The codec takes the payload layout (``struct`` format in wire order), the payload length and
the CRC_EXTRA byte from pymavlink's generated message classes, computes the same checksum
(CRC-16/MCRF4XX over header and payload, then CRC_EXTRA, with ``fastcrc`` as pymavlink does),
truncates trailing zero bytes on sending and restores them on reading (MAVLink 2), so its
frames are byte for byte the ones pymavlink writes and accepts (tests compare the two).
It handles unsigned MAVLink 2 frames only: a signed frame, MAVLink 1, anything that does not
tile a datagram exactly or fails its CRC is left to pymavlink (``None`` is returned).

Values are in *wire order* (pymavlink's ``ordered_fieldnames``: fields sorted by type size,
arrays flattened), the order of the class's ``unpacker``.

The compiled form (``offboard/native/codec.c``, ``offboard.native._codec``) takes over
:meth:`FrameCodec.decode`, :meth:`FrameCodec.decode_frames` and :meth:`FrameCodec.encode` when it
is built (``native=None``, the default; ``OFFBOARD_NATIVE=0`` or ``native=False`` keep the
Python methods here, the reference the tests hold it to, value for value and byte for byte).
Measured (timeit, one process, under load 9 on the 2-core VM, 2026-12-21): a datagram of
ATTITUDE_QUATERNION + LOCAL_POSITION_NED 8.1 -> 3.6 us through ``decode_frames``, one
ATTITUDE_QUATERNION 8.9 -> 1.4 us through ``decode``, a SET_ATTITUDE_TARGET 5.2 -> 1.6 us through
``encode``; 100,000 hostile datagrams (tests/test_fuzz.py's) 0.68 -> 0.26 us each (CPU). The
slices, the concatenations and the CRC call of the Python form are most of its cost.
"""

from __future__ import annotations

import struct
from typing import Iterable

try:  # pymavlink's own CRC accelerator (CRC-16/MCRF4XX, the MAVLink checksum)
    from fastcrc.crc16 import mcrf4xx as crc16
except ImportError:  # pragma: no cover - then every message goes through pymavlink
    crc16 = None

__all__ = ["FrameCodec", "crc16"]

_HEADER = struct.Struct("<BBBBBBBHB")  # magic, len, incompat, compat, seq, sys, comp, id lo16, id hi8
_CRC = struct.Struct("<H")


class FrameCodec:
    """Encoder / decoder of unsigned MAVLink 2 frames for a fixed set of messages.

    Parameters
    ----------
    mav : pymavlink ``MAVLink``
        Supplies ``srcSystem``, ``srcComponent`` and the sequence number ``seq``, which
        :meth:`encode` advances as ``MAVLink.send`` does (one counter with pymavlink's frames).
    decode : iterable of pymavlink message classes
        Messages :meth:`decode` / :meth:`decode_frames` read.
    encode : iterable of pymavlink message classes
        Messages :meth:`encode` writes.

    Attributes
    ----------
    available : bool
        False without ``fastcrc``: then every method returns None and callers use pymavlink.
    """

    def __init__(self, mav, decode: Iterable = (), encode: Iterable = (), native: bool | None = None) -> None:
        self.mav = mav
        decode, encode = tuple(decode), tuple(encode)
        self.available = crc16 is not None
        #: msg id -> (struct, wire size, CRC_EXTRA byte)
        self.decoders = {c.id: (c.unpacker, c.unpacker.size, bytes((c.crc_extra,))) for c in decode}
        self._enc = {c.id: (c.unpacker, bytes((c.crc_extra,))) for c in encode}
        #: msg id -> wire order as (index in ``fieldnames``, array length or 0), for encode_fields
        # (pymavlink: ``orders[i]`` is the wire position of ``fieldnames[i]``, ``array_lengths[j]``
        # the length of the wire field j, 0 for a scalar)
        self._plan = {c.id: tuple((c.orders.index(j), c.array_lengths[j]) for j in range(len(c.orders)))
                      for c in encode}
        self._flat = {mid for mid, plan in self._plan.items() if all(n == 0 for _, n in plan)}
        #: the compiled codec in use (``offboard.native._codec.Codec``), or None
        self.native = None
        if native is not False:
            from offboard import native as _native

            mod = _native.load("codec")
            if mod is None and native:
                raise ImportError("offboard.native._codec is not built (python setup.py build_ext --inplace)")
            if mod is not None:
                try:
                    self.native = mod.Codec(mav, [(c.id, c.unpacker.format, c.crc_extra) for c in decode],
                                            [(c.id, c.unpacker.format, c.crc_extra) for c in encode])
                except ValueError:  # a layout the compiled codec does not read (char arrays)
                    if native:
                        raise
        if self.native is not None:
            # the bound C methods replace the Python ones on this instance (no wrapper call)
            self.decode = self.native.decode  # type: ignore[method-assign]
            self.decode_frames = self.native.decode_frames  # type: ignore[method-assign]
            self.encode = self.native.encode  # type: ignore[method-assign]
            self.available = True

    def decode(self, data: bytes):
        """The field values (wire order) of a datagram holding exactly one unsigned MAVLink 2
        frame of a decodable message, or None (another message, not one whole frame, bad CRC)."""
        n = len(data)
        if n < 12 or data[0] != 0xFD or data[2] & 1 or n != 12 + data[1]:
            return None
        dec = self.decoders.get(data[7] | data[8] << 8 | data[9] << 16)
        if dec is None:
            return None
        return self._payload(data, 0, data[1], dec)

    @staticmethod
    def _payload(data: bytes, start: int, plen: int, dec):
        """The values of the frame at ``start`` (payload length ``plen``) of a decodable message,
        ``dec = (struct, size, CRC_EXTRA)``, or None for a bad CRC; a payload cut of its trailing
        zeros is padded, a longer one (newer extensions) truncated."""
        st, size, extra = dec
        end = start + 10 + plen
        # one CRC call over header + payload + CRC_EXTRA (the same CRC as accumulating the
        # pieces one after the other, as pymavlink does)
        if crc16(data[start + 1:end] + extra) != (data[end] | data[end + 1] << 8):
            return None
        payload = data[start + 10:end]
        if plen < size:
            payload += bytes(size - plen)
        elif plen > size:
            payload = payload[:size]
        return st.unpack(payload)

    def decode_frames(self, data: bytes):
        """All frames of a datagram of unsigned MAVLink 2 frames that tile it exactly.

        Returns a list of ``(msg_id, src_system, src_component, values)`` with ``values`` the
        wire-order field tuple for a decodable message, or None for any other message (its
        CRC is not checked here); or None for the whole datagram if it is anything else
        (signed or MAVLink 1 frames, garbage, a frame cut short, a bad CRC of a decodable
        frame): then the caller parses it with pymavlink, which counts what is wrong.
        """
        out = []
        i, n = 0, len(data)
        decoders, payload = self.decoders, self._payload
        while i < n:
            if n - i < 12 or data[i] != 0xFD or data[i + 2] & 1:
                return None
            plen = data[i + 1]
            end = i + 12 + plen
            if end > n:
                return None
            mid = data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16
            dec = decoders.get(mid)
            if dec is None:
                out.append((mid, data[i + 5], data[i + 6], None))
            else:
                values = payload(data, i, plen, dec)
                if values is None:  # a bad CRC
                    return None
                out.append((mid, data[i + 5], data[i + 6], values))
            i = end
        return out

    def encode_fields(self, msg_id: int, *fields) -> bytes:
        """:meth:`encode` from the fields in pymavlink's ``<name>_encode`` argument order
        (``fieldnames``, arrays as sequences, every extension field given)."""
        plan = self._plan[msg_id]
        if msg_id in self._flat:
            return self.encode(msg_id, *[fields[i] for i, _ in plan])
        values = []
        for i, n in plan:
            if n:
                values.extend(fields[i])
            else:
                values.append(fields[i])
        return self.encode(msg_id, *values)

    def encode(self, msg_id: int, *values) -> bytes:
        """One unsigned MAVLink 2 frame of an encodable message from its values (wire order)."""
        st, extra = self._enc[msg_id]
        payload = st.pack(*values).rstrip(b"\0") or b"\0"
        mav = self.mav
        seq = mav.seq
        mav.seq = (seq + 1) & 0xFF
        body = _HEADER.pack(0xFD, len(payload), 0, 0, seq, mav.srcSystem, mav.srcComponent,
                            msg_id & 0xFFFF, msg_id >> 16) + payload
        crc = crc16(body[1:] + extra)  # header (without the magic) + payload + CRC_EXTRA, one call
        return body + _CRC.pack(crc)
