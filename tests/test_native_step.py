"""The compiled per-step glue of the flight runner (``offboard.native._step``) against the Python
it stands in for: ``FlightRunner._row`` (the log row, bit for bit) and ``envelope_breach``'s fast
exit (``inside``: True exactly when every count is within the envelope, and then the Python
``envelope_breach`` says None).

Seeded random states and commands: finite, huge, NaN and infinite values, zero and unnormalised
quaternions (roll / pitch / yaw through atan2's and asin's edge cases), commands with tuples and
ndarrays, in torque mode and not, no command in idle and flying phases, motors unknown.
"""

from __future__ import annotations

import math
import random
import struct
from types import SimpleNamespace

import numpy as np
import pytest

from offboard import native
from offboard.flight.controller import Command
from offboard.flight.plan import Phase
from offboard.flight.runner import _IDLE, FlightRunner, envelope_breach
from offboard.flight.transport.base import StateSample, VehicleStatus

step = native.load("step")
pytestmark = pytest.mark.skipif(step is None, reason="compiled kernels not built")


def _bits(x):
    if isinstance(x, float):
        return ("f", struct.pack("<d", x))
    if isinstance(x, (tuple, list)):
        return tuple(_bits(v) for v in x)
    return (type(x).__name__, x)


def _f(rng: random.Random, scale: float = 1.0) -> float:
    r = rng.random()
    if r < 0.02:
        return math.nan
    if r < 0.03:
        return rng.choice([math.inf, -math.inf])
    if r < 0.06:
        return rng.choice([0.0, -0.0])
    if r < 0.07:
        return rng.uniform(-1e30, 1e30)
    return rng.uniform(-scale, scale)


def _quat(rng: random.Random):
    r = rng.random()
    if r < 0.05:
        return (0.0, 0.0, 0.0, 0.0)
    if r < 0.1:  # pitch at +-90 deg (r20 at +-1 and a hair beyond)
        s = math.sqrt(0.5)
        return (s, 0.0, rng.choice([s, -s]) * (1 + rng.choice([0, 1e-16, -1e-16])), 0.0)
    return tuple(_f(rng) for _ in range(4))


def _vec(rng, n=3, scale=5.0, as_array=False):
    v = tuple(_f(rng, scale) for _ in range(n))
    return np.array(v) if as_array else v


def _command(rng: random.Random, torque: bool):
    arr = rng.random() < 0.5
    return Command(_vec(rng), _f(rng), (_vec(rng, as_array=arr) if torque else None), _f(rng), _f(rng, 20.0),
                   _vec(rng), _vec(rng, as_array=arr), _vec(rng), _f(rng, 3.0), False, None, None, None, None)


@pytest.mark.parametrize("seed", range(4))
def test_row_is_the_python_row_bit_for_bit(seed):
    rng = random.Random(seed)
    phases = list(Phase)
    for k in range(3000):
        st = VehicleStatus()
        st.mode = rng.choice(["OFFBOARD", "POSCTL", "UNKNOWN"])
        if rng.random() < 0.8:
            st.motors = tuple(_f(rng) for _ in range(4))
            st.motors_vehicle_t = rng.uniform(0.0, 300.0) if rng.random() < 0.95 else math.nan
        s = StateSample(rng.randrange(10**6), rng.uniform(0.0, 300.0), _vec(rng), _vec(rng), _quat(rng), _vec(rng),
                        rng.uniform(0.0, 1e5), k, "ATTITUDE_QUATERNION")
        phase = rng.choice(phases)
        cmd = None if rng.random() < 0.3 else _command(rng, torque=rng.random() < 0.3)
        exc = (math.nan,) * 3 if rng.random() < 0.5 else _vec(rng)
        t = round(rng.uniform(0.0, 100.0), 9)
        t_start = s.t_rx + rng.uniform(0.0, 0.01)
        t_sent = t_start + rng.uniform(0.0, 0.001)
        me = SimpleNamespace(transport=SimpleNamespace(status=st), _exc_now=exc)
        want = FlightRunner._row(me, s, t, cmd, phase, t_start, t_sent)
        got = step.row(t, s, cmd, phase._value_, phase in _IDLE, st, t_start, t_sent, exc)
        assert type(got) is tuple and len(got) == len(want)
        assert _bits(got) == _bits(want), k


@pytest.mark.parametrize("seed", range(4))
def test_inside_is_true_exactly_when_every_count_is_within_the_envelope(seed, monkeypatch):
    """``inside`` against the pure-Python ``envelope_breach`` (its compiled fast exit off), and
    ``envelope_breach`` with the fast exit gives the same verdicts and messages."""
    import offboard.flight.runner as runner

    def python_breach(*args):
        with monkeypatch.context() as m:
            m.setattr(runner, "_inside", None)
            return envelope_breach(*args)

    rng = random.Random(100 + seed)
    safety = SimpleNamespace(max_tilt_deg=35.0, max_rate_deg_s=400.0)
    tilt_cos, rate2 = math.cos(math.radians(35.0)), math.radians(400.0) ** 2
    lo, hi = (-10.0, -10.0, -8.0), (10.0, 10.0, 0.5)
    n_inside = n_out = 0
    for _ in range(20000):
        scale = rng.choice([0.3, 1.0, 8.0])
        p = tuple(rng.uniform(-12.0, 12.0) if rng.random() < 0.97 else _f(rng) for _ in range(3))
        q = _quat(rng) if rng.random() < 0.3 else (1.0, _f(rng, 0.4), _f(rng, 0.4), _f(rng, 0.4))
        w = tuple(_f(rng, scale) for _ in range(3))
        ok = step.inside(p, q, w, tilt_cos, rate2, lo, hi)
        for landing in (False, True):
            breach = python_breach(p, q, w, safety, tilt_cos, rate2, lo, hi, landing)
            assert envelope_breach(p, q, w, safety, tilt_cos, rate2, lo, hi, landing) == breach
            if ok:
                assert breach is None
        # False exactly when the reference's fast exit (all three counts inside) is not taken
        qw, qx, qy, qz = q
        n2 = qw * qw + qx * qx + qy * qy + qz * qz
        r22 = 1.0 - 2.0 * (qx * qx + qy * qy) / (n2 or 1.0)
        w2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
        want = (not r22 < tilt_cos) and (not w2 > rate2) and all(lo[i] <= p[i] <= hi[i] for i in range(3))
        assert ok is want
        n_inside += ok
        n_out += not ok
    assert n_inside > 1000 and n_out > 10000
