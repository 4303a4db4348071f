"""MAVLink 2 signing in the mock FCU: PX4's accept / refuse policy on top of the signature check.

PX4 (``src/modules/mavlink/mavlink_sign_control.cpp``, 2026): with a key loaded and
``MAV_SIGN_CFG`` = 1 (sign on every link but USB) or 2 (always), an incoming message is
accepted only if its signature is right and its timestamp new (the MAVLink spec's replay
check, on streams ``(sysid, compid, link_id)`` shared by all links: PX4 keeps one
``mavlink_signing_streams_t`` for every instance), except a short allow-list that is accepted
unsigned: RADIO_STATUS, ADSB_VEHICLE and COLLISION. HEARTBEAT is *not* on it: an unsigned
HEARTBEAT is dropped like any other message. PX4 signs everything it sends once a key is
loaded (``MAVLINK_SIGNING_FLAG_SIGN_OUTGOING``). The mock's UDP links are not USB, so a key
given with ``--signing-key`` behaves as ``MAV_SIGN_CFG`` = 1 or 2.

A refused message is dropped silently (PX4 answers nothing either) and counted by reason.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink

from offboard.link.signing import SignatureVerifier, Verdict, load_key, signing_timestamp

__all__ = ["UNSIGNED_ALLOWED", "SigningPolicy", "load_key"]

#: messages PX4 accepts unsigned even with signing required (mavlink_sign_control.cpp)
UNSIGNED_ALLOWED = frozenset((mavlink.MAVLINK_MSG_ID_RADIO_STATUS, mavlink.MAVLINK_MSG_ID_ADSB_VEHICLE,
                              mavlink.MAVLINK_MSG_ID_COLLISION))


class SigningPolicy:
    """Which incoming messages the mock accepts with signing on, and the counters.

    Parameters
    ----------
    key : bytes
        32-byte secret.
    timestamp : int, optional
        Initial signing timestamp (10 us since 2015-01-01); default the wall clock now.

    Attributes
    ----------
    verifier : offboard.link.signing.SignatureVerifier
    counts : dict[str, int]
        ``accepted``, ``allowed_unsigned`` and one key per refusal reason
        (``unsigned``, ``bad_signature``, ``replay``, ``stale_stream``).
    """

    def __init__(self, key: bytes, timestamp: int | None = None):
        self.key = bytes(key)
        self.verifier = SignatureVerifier(self.key, timestamp)
        #: the last message :meth:`accept` saw was correctly signed (only such a message may
        #: latch a link's partner address: an allowed unsigned RADIO_STATUS may not)
        self.last_signed = False
        self.counts = {"accepted": 0, "allowed_unsigned": 0, Verdict.UNSIGNED: 0,
                       Verdict.BAD_SIGNATURE: 0, Verdict.REPLAY: 0, Verdict.STALE_STREAM: 0}

    @classmethod
    def from_file(cls, path) -> "SigningPolicy":
        """A policy with the key of a key file (:func:`offboard.link.signing.load_key`)."""
        return cls(load_key(path))

    def accept(self, msg_id: int, frame: bytes) -> bool:
        """True if the message (id, whole raw frame) may be handled."""
        v = self.verifier.check(frame)
        self.last_signed = v == Verdict.OK
        if v == Verdict.OK:
            self.counts["accepted"] += 1
            return True
        if v == Verdict.UNSIGNED and msg_id in UNSIGNED_ALLOWED:
            self.counts["allowed_unsigned"] += 1
            return True
        self.counts[v] += 1
        return False

    def setup_encoder(self, mav, link_id: int) -> None:
        """Make a pymavlink encoder sign what it packs (``sign_outgoing``), with our key,
        ``link_id`` and a timestamp from the wall clock (never behind the verifier's)."""
        s = mav.signing
        s.secret_key = self.key
        s.sign_outgoing = True
        s.link_id = int(link_id) & 0xFF
        s.timestamp = max(signing_timestamp(), self.verifier.timestamp)

    @property
    def refused(self) -> int:
        """Messages refused so far."""
        return sum(v for k, v in self.counts.items() if k not in ("accepted", "allowed_unsigned"))
