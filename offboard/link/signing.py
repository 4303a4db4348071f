"""MAVLink 2 message signing: key files, signing and verification of raw frames.

Pure functions and one small stateful class (no I/O but reading the key file, no sockets),
shared by the client (:mod:`offboard.flight.transport.pymavlink_link`) and the mock FCU
(:mod:`mock_fcu.signing`, which adds PX4's accept / refuse policy).

The MAVLink signing spec (https://mavlink.io/en/guide/message_signing.html):

* a signed MAVLink 2 frame has ``incompat_flags & 0x01`` set and 13 bytes after the CRC:
  ``link_id`` (1 byte), ``timestamp`` (6 bytes, little endian, units of 10 us since
  2015-01-01 00:00:00 UTC) and ``signature`` (6 bytes);
* ``signature = SHA-256(secret_key + header + payload + crc + link_id + timestamp)[:6]``;
* replay protection: the receiver keeps the last timestamp accepted on each stream
  ``(sysid, compid, link_id)`` and refuses a frame whose timestamp is not newer; a stream seen
  for the first time is accepted only if its timestamp is at most one minute behind the
  receiver's own timestamp; the receiver's timestamp follows the largest one it accepted.

Key file (``KEY_FILE_FORMAT``): a UTF-8 text file holding either the 32-byte secret as 64
hexadecimal characters, or any other text, a passphrase, whose SHA-256 digest is the key
(what MAVProxy's ``signing setup PASSPHRASE`` does: ``hashlib.sha256(passphrase.encode())``).
Leading / trailing white space (the final newline) is ignored. The same 32 bytes work with
MAVProxy, QGroundControl (which also hashes a passphrase) and PX4's ``SETUP_SIGNING``.

The file is read by :func:`offboard.files.userfile.read_text`: a regular file (not a directory, device
or FIFO) of at most 4 KiB, UTF-8. What it holds must be a plausible key: ONE line (a multi-line
file such as ``/etc/passwd`` or ``/etc/shadow`` is refused, not hashed into a key), printable
characters only, a passphrase of at most :data:`PASSPHRASE_MAX` characters. Two things only warn
(:func:`key_file_warnings`), because a key that works must keep working: a passphrase shorter than
:data:`PASSPHRASE_MIN` characters (the signature of one captured frame lets anyone try every short
passphrase offline), and a file that group or others may read or write (ssh refuses such a private
key; the signing key is a secret shared with the vehicle and the ground station, often provisioned
by hand on a single-user companion computer, so refusing it would stop a flight for a file mode:
the warning says ``chmod 600``).

Note the order of the checks: the signature is verified *before* the timestamp is recorded.
pymavlink 2.4.x (``MAVLink.check_signature``) records the stream timestamp first, so a forged
frame with a far-future timestamp (no key needed) makes it refuse every genuine frame of
that stream afterwards; :class:`SignatureVerifier` does not have that hole.
"""

from __future__ import annotations

import hashlib
import struct
import time

__all__ = ["KEY_LENGTH", "KEY_FILE_FORMAT", "SIGNATURE_LEN", "IFLAG_SIGNED", "EPOCH_2015",
           "NEW_STREAM_WINDOW", "PASSPHRASE_MIN", "PASSPHRASE_MAX", "KeyFileError", "key_from_text",
           "key_from_passphrase", "load_key", "key_file_warnings",
           "signing_timestamp", "frame_signature_fields", "signature_of", "sign_frame",
           "SignatureVerifier", "Verdict"]

KEY_LENGTH = 32
SIGNATURE_LEN = 13  # link_id + 6-byte timestamp + 6-byte signature
IFLAG_SIGNED = 0x01
#: Unix time of 2015-01-01 00:00:00 UTC, the signing epoch (s)
EPOCH_2015 = 1420070400
#: a new stream may be this far behind our timestamp, in 10 us units (one minute)
NEW_STREAM_WINDOW = 6_000_000
KEY_FILE_FORMAT = ("a text file with the 32-byte secret as 64 hex characters, or a passphrase "
                   "(its SHA-256 is the key, as MAVProxy's 'signing setup')")
#: A passphrase shorter than this only warns (guessable offline from one signed frame).
PASSPHRASE_MIN = 8
#: Longest passphrase accepted, characters.
PASSPHRASE_MAX = 1024


class KeyFileError(ValueError):
    """The key file cannot be read or holds no usable key."""


def key_from_passphrase(passphrase: str) -> bytes:
    """The 32-byte key of a passphrase: SHA-256 of its UTF-8 bytes (MAVProxy's convention)."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def key_from_text(text: str) -> bytes:
    """The key a key file's text stands for (see the module docstring).

    Raises
    ------
    KeyFileError
        Empty text, more than one line, a non-printable character, a passphrase longer than
        :data:`PASSPHRASE_MAX` characters.
    """
    s = text.strip()
    if not s:
        raise KeyFileError("empty signing key")
    lines = s.splitlines()
    if len(lines) > 1:
        raise KeyFileError(f"{len(lines)} lines: a key file holds one line (64 hex characters or a "
                           "passphrase)")
    bad = next((i for i, ch in enumerate(s) if not ch.isprintable()), None)
    if bad is not None:
        raise KeyFileError(f"non-printable character U+{ord(s[bad]):04X} at position {bad}: not a key "
                           "or a passphrase")
    if len(s) > PASSPHRASE_MAX:
        raise KeyFileError(f"{len(s)} characters, longer than a passphrase ({PASSPHRASE_MAX} at most)")
    if len(s) == 2 * KEY_LENGTH:
        try:
            return bytes.fromhex(s)
        except ValueError:
            pass  # 64 characters that are not hex: a passphrase
    return key_from_passphrase(s)


def load_key(path) -> bytes:
    """Read a key file (``KEY_FILE_FORMAT``); returns 32 bytes.

    Raises
    ------
    KeyFileError
        Missing / unreadable / not a regular file / larger than 4 KiB / not UTF-8 / empty /
        not one printable line (one-line message naming the file).
    """
    from offboard.files.userfile import UserFileError, read_text

    try:
        text = read_text(path, "signing")
    except UserFileError as exc:
        raise KeyFileError(f"signing key file {path}: {exc.reason}") from None
    try:
        return key_from_text(text)
    except KeyFileError as exc:
        if str(exc) == "empty signing key":
            raise KeyFileError(f"signing key file {path} is empty") from None
        raise KeyFileError(f"signing key file {path}: {exc}") from None


def key_file_warnings(path) -> list[str]:
    """Warnings about a key file :func:`load_key` accepts: group / other access, a short passphrase.

    Returns
    -------
    list of str
        One line each (empty when there is nothing to say or the file cannot be read).
    """
    import os
    import stat

    from offboard.files.userfile import UserFileError, read_text

    out = []
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return out
    if mode & 0o077:
        out.append(f"signing key file {path} is accessible by group or others (mode "
                   f"{stat.S_IMODE(mode):04o}); chmod 600 it")
    try:
        s = read_text(path, "signing").strip()
    except UserFileError:
        return out
    is_hex = len(s) == 2 * KEY_LENGTH and all(c in "0123456789abcdefABCDEF" for c in s)
    if s and not is_hex and len(s) < PASSPHRASE_MIN:
        out.append(f"signing key file {path}: a passphrase of {len(s)} character(s) is guessed offline "
                   f"from one signed frame; use at least {PASSPHRASE_MIN} (or 64 hex characters)")
    return out


def signing_timestamp(unix_time: float | None = None) -> int:
    """Signing timestamp of ``unix_time`` (default now): 10 us units since 2015-01-01 UTC."""
    t = time.time() if unix_time is None else float(unix_time)
    return max(0, int((t - EPOCH_2015) * 100_000))


def frame_signature_fields(frame: bytes):
    """``(sysid, compid, link_id, timestamp)`` of a signed MAVLink 2 frame, or None if the frame
    is not one (not MAVLink 2, not flagged signed, or too short for its length byte)."""
    if len(frame) < 10 or frame[0] != 0xFD or not frame[2] & IFLAG_SIGNED:
        return None
    if len(frame) != 12 + frame[1] + SIGNATURE_LEN:
        return None
    link_id = frame[-13]
    ts = int.from_bytes(frame[-12:-6], "little")
    return frame[5], frame[6], link_id, ts


def signature_of(key: bytes, signed_part: bytes) -> bytes:
    """The 6-byte signature: first 6 bytes of SHA-256(key + frame up to the timestamp)."""
    return hashlib.sha256(key + bytes(signed_part)).digest()[:6]


def sign_frame(key: bytes, frame: bytes, link_id: int, timestamp: int) -> bytes:
    """Append the signature block to an *unsigned* MAVLink 2 frame, setting the signed flag.

    The CRC covers the header, ``incompat_flags`` included, so it is recomputed. For frames
    packed without signing (hand-packed ones, tests). Returns the new frame.
    """
    from pymavlink.dialects.v20 import common as mavlink2
    from pymavlink.generator.mavcrc import x25crc

    if frame[0] != 0xFD:
        raise ValueError("only MAVLink 2 frames can be signed")
    plen = frame[1]
    mid = frame[7] | frame[8] << 8 | frame[9] << 16
    extra = mavlink2.mavlink_map[mid].crc_extra
    hdr = bytes((frame[0], plen, frame[2] | IFLAG_SIGNED)) + bytes(frame[3:10])
    payload = bytes(frame[10:10 + plen])
    crc = x25crc(hdr[1:] + payload)
    crc.accumulate(bytes((extra,)))
    body = hdr + payload + struct.pack("<H", crc.crc) + bytes((link_id & 0xFF,)) + \
        int(timestamp).to_bytes(6, "little")
    return body + signature_of(key, body)


class Verdict:
    """Outcome names of :meth:`SignatureVerifier.check` (plain strings, also counter keys)."""

    OK = "ok"
    UNSIGNED = "unsigned"
    BAD_SIGNATURE = "bad_signature"
    REPLAY = "replay"          # timestamp not newer than the stream's last accepted one
    STALE_STREAM = "stale_stream"  # new stream more than one minute behind our timestamp


class SignatureVerifier:
    """Signature and replay check of incoming frames, as the MAVLink signing spec says.

    Parameters
    ----------
    key : bytes
        32-byte secret.
    timestamp : int, optional
        Our signing timestamp (10 us since 2015); default the wall clock now.

    Attributes
    ----------
    streams : dict[(sysid, compid, link_id), int]
        Last accepted timestamp of each stream.
    timestamp : int
        Our timestamp: the largest of the initial one and every accepted one.
    """

    def __init__(self, key: bytes, timestamp: int | None = None):
        if len(key) != KEY_LENGTH:
            raise ValueError(f"a MAVLink 2 signing key has {KEY_LENGTH} bytes, got {len(key)}")
        self.key = bytes(key)
        self.timestamp = signing_timestamp() if timestamp is None else int(timestamp)
        self.streams: dict[tuple[int, int, int], int] = {}

    def check(self, frame: bytes) -> str:
        """Verify one whole frame (header to signature); a :class:`Verdict` string.

        The stream timestamp is updated only for a frame whose signature is right.
        """
        f = frame_signature_fields(frame)
        if f is None:
            return Verdict.UNSIGNED
        sysid, compid, link_id, ts = f
        if signature_of(self.key, frame[:-6]) != bytes(frame[-6:]):
            return Verdict.BAD_SIGNATURE
        stream = (sysid, compid, link_id)
        last = self.streams.get(stream)
        if last is not None:
            if ts <= last:
                return Verdict.REPLAY
        elif ts + NEW_STREAM_WINDOW < self.timestamp:
            return Verdict.STALE_STREAM
        self.streams[stream] = ts
        if ts > self.timestamp:
            self.timestamp = ts
        return Verdict.OK
