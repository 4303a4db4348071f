"""The mock FCU's hot-path MAVLink: frames of the shared codec are pymavlink's, byte for byte.

The mock builds its frequent streams as ``(msg_id, fields)`` and encodes them with
:class:`offboard.link.mavlink_codec.FrameCodec`, and reads setpoint-only datagrams without
pymavlink's parser; both must be indistinguishable from pymavlink (a client decodes them with
pymavlink, and the handlers see the same message objects).
"""

from __future__ import annotations

import math
import random

import pytest
from pymavlink.dialects.v20 import common as m2

from mock_fcu.server import _FAST_OUT, Link
from offboard.link.mavlink_codec import FrameCodec

pytestmark = pytest.mark.skipif(FrameCodec(None).available is False, reason="needs fastcrc")


def _cases(r: random.Random, k: int):
    f = lambda: r.uniform(-5.0, 5.0)  # noqa: E731
    return [
        (m2.MAVLINK_MSG_ID_ATTITUDE, (k, f(), f(), f(), f(), f(), f())),
        (m2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, (k, f(), f(), f(), f(), f(), f(), f(), (0.0, 0.0, 0.0, 0.0))),
        (m2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, (k, f(), f(), f(), f(), f(), f())),
        (m2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, (k, 473977420 + k, 85455940, 488000, -1000, -5, 3, 0, 35999)),
        (m2.MAVLINK_MSG_ID_HIGHRES_IMU, (k * 1000, f(), f(), f(), f(), f(), f(), f(), f(), f(),
                                         1013.0, 0.0, 488.0, 15.0, 0x1BFF, 0)),
        (m2.MAVLINK_MSG_ID_ODOMETRY, (k * 1000, 1, 1, f(), f(), f(), (f(), f(), f(), f()), f(), f(), f(),
                                      f(), f(), f(), [math.nan] * 21, [r.random()] * 21, 0, 1, 0)),
        # zero payload tail: MAVLink 2 truncation of trailing zeros
        (m2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, (k, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)),
        # the mock's rotor stream, armed (PWM-like values, then 900s and zeros) and disarmed
        (m2.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS, (k * 4000, 16, [float(r.randint(1000, 2000)) for _ in range(4)]
                                                    + [900.0] * 12 + [0.0] * 16)),
        (m2.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS, (k * 4000 + 2 ** 40, 16, [900.0] * 16 + [0.0] * 16)),
    ]


def test_stream_frames_equal_pymavlink_frames():
    ref_mav = m2.MAVLink(None, srcSystem=1, srcComponent=1)
    codec = FrameCodec(m2.MAVLink(None, srcSystem=1, srcComponent=1), encode=_FAST_OUT)
    r = random.Random(1)
    n = 0
    for k in range(300):  # 300 x 9 frames, the sequence number wraps
        for mid, fields in _cases(r, k):
            ref = m2.mavlink_map[mid](*fields).pack(ref_mav)
            ref_mav.seq = (ref_mav.seq + 1) % 256
            assert codec.encode_fields(mid, *fields) == ref
            n += 1
    assert n == 2700


def test_setpoint_datagrams_decode_as_pymavlink_messages():
    link = Link("api", "onboard", "127.0.0.1", 0, ("127.0.0.1", 9), 1)
    try:
        s = m2.MAVLink(None, srcSystem=245, srcComponent=191)
        for k in range(100):
            f1 = s.set_attitude_target_encode(k, 1, 1, 128, [1, 0, 0, 0], 0.1 * k, -0.2, 0.0, 0.5).pack(s)
            s.seq = (s.seq + 1) % 256
            f2 = s.set_actuator_control_target_encode(k * 1000, 0, 1, 1, [0.1 * k, 0.2, 0.3, 0.4, 0, 0, 0, 0]).pack(s)
            s.seq = (s.seq + 1) % 256
            for data in (f1, f2, f1 + f2):
                got = link._fast_decode(data)
                p = m2.MAVLink(None)
                ref = p.parse_buffer(data)
                assert got is not None and len(got) == len(ref)
                for g, e in zip(got, ref):
                    assert g.get_type() == e.get_type() and g.to_dict() == e.to_dict()
                    assert (g.get_srcSystem(), g.get_srcComponent(), g.get_msgId()) == \
                        (e.get_srcSystem(), e.get_srcComponent(), e.get_msgId())
        # anything else is left to pymavlink: a heartbeat, a bad CRC, a cut frame, a stray byte
        hb = s.heartbeat_encode(18, 8, 0, 0, 4).pack(s)
        bad = bytearray(f1)
        bad[-1] ^= 0xFF
        for data in (hb, f1 + hb, bytes(bad), f1[:-3], f1 + b"\x00"):
            assert link._fast_decode(data) is None
    finally:
        link.close()
