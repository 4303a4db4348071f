"""The compiled log-row formatter (offboard/native/logrow.c) against its reference,
``FlightLog._format_python`` (``fmt % row`` per row): the same bytes for random rows with NaN,
inf, signed zeros, denormals, extremes, ints, bools, numpy scalars, None, odd strings (commas,
newlines, non-ASCII, lone surrogates), and the same ValueError for a row of the wrong length."""

from __future__ import annotations

import math
import random
import struct
from pathlib import Path

import numpy as np
import pytest

from offboard.flight.config import load_flight
from offboard.flight.log import COLUMNS, STRING_COLUMNS, FlightLog

_logrow = pytest.importorskip("offboard.native._logrow", reason="compiled kernels not built (make native)")

FLIGHTS = Path(__file__).resolve().parents[1] / "flights"
SPECIAL = (math.nan, -math.nan, math.inf, -math.inf, 0.0, -0.0, 5e-324, 2.2250738585072014e-308,
           1.7976931348623157e308, -1.7976931348623157e308, 1e-5, 1e-4, 0.0001234567891, 123456789.0,
           1234567890.5, 1e16, 0.1, 1 / 3, -2.5, 999999999.5, 9999999995.0)


@pytest.fixture
def log(tmp_path):
    lg = FlightLog(load_flight(FLIGHTS / "yaw135.toml"), tmp_path, clock=lambda: 0.0, warn=lambda m: None)
    yield lg
    lg.close()


def _value(rng: random.Random, col: str, odd: bool):
    if col in STRING_COLUMNS:
        if odd and rng.random() < 0.4:
            return rng.choice(("", "a,b", "x\ny", "Höhe", "\ud800", None, 3, "OFFBOARD" * 20))
        return rng.choice(("OFFBOARD", "EXPERIMENT", "LAND", "POSCTL"))
    r = rng.random()
    if odd and r < 0.15:
        return rng.choice((True, False, None, 7, -3, 2**70, np.float64(0.5), np.float32(1.1), "x", [1]))
    if r < 0.35:
        return rng.choice(SPECIAL)
    if r < 0.5:
        return struct.unpack("<d", struct.pack("<Q", rng.getrandbits(64)))[0]  # any double, NaN payloads too
    return rng.uniform(-10, 10) * 10 ** rng.randint(-12, 12)


def test_same_bytes_as_reference(log):
    """2,000 rows (a fifth with values the %-operator refuses or converts): byte for byte."""
    assert log._codes and len(log._codes) == len(COLUMNS)
    rng = random.Random(16)
    rows = [tuple(_value(rng, c, odd=k % 5 == 0) for c in COLUMNS) for k in range(2000)]
    for chunk in range(0, 2000, 250):
        buf = rows[chunk:chunk + 250]
        assert log._format(buf) == log._format_python(buf)
    assert log._format([]) == b"" == log._format_python([])


def test_time_column_ten_digits(log):
    """The time column is "%.10g", the others "%.9g" (the same codes as the reference's format)."""
    row = tuple(1234.56789012345 if c == "t" else (2.0 / 3.0 if c not in STRING_COLUMNS else "M")
                for c in COLUMNS)
    text = log._format([row]).decode()
    assert text.startswith("1234.56789,0.666666667,") and text == log._format_python([row]).decode()


def test_wrong_length_raises_as_reference(log):
    good = tuple(0.0 if c not in STRING_COLUMNS else "M" for c in COLUMNS)
    for bad in (good[:-1], good + (1.0,)):
        with pytest.raises(ValueError, match="expected"):
            log._format_python([good, bad])
        with pytest.raises(ValueError, match="expected"):
            log._format([good, bad])


def test_format_rows_direct():
    """The kernel on its own: codes s / g / G, a slow path called only for what it cannot write."""
    calls = []

    def slow(row):
        calls.append(row)
        return b"SLOW\n"

    out = _logrow.format_rows(b"Ggs", [(1.0, math.nan, "a"), (2, -math.inf, "b"), (1.0, np.float64(2.0), "c"),
                                       (0.1, 1e-300, "ü")], slow)
    assert out == b"1,nan,a\n2,-inf,b\nSLOW\nSLOW\n"
    assert len(calls) == 2


def _double(rng: random.Random) -> float:
    r = rng.random()
    if r < 0.25:  # any bit pattern: every exponent, NaN payloads, denormals
        return struct.unpack("<d", struct.pack("<Q", rng.getrandbits(64)))[0]
    if r < 0.55:
        return rng.uniform(-1.0, 1.0) * 10.0 ** rng.uniform(-16.0, 32.0)
    if r < 0.8:  # what the log holds most: float32 telemetry
        return struct.unpack("<f", struct.pack("<f", rng.uniform(-10.0, 10.0)))[0]
    return round(rng.uniform(-1e4, 1e4), rng.randint(1, 12))  # short decimals: trailing zeros


@pytest.mark.parametrize("seed", range(3))
def test_dtoa_free_g_is_cpython_g(seed):
    """The formatter's own "%.9g" / "%.10g" (logrow.c fmt_g: no dtoa) is CPython's, character
    for character, over random doubles of every range; where it hands a value to dtoa (near a
    tie, beyond its exponent range) the result is still CPython's, and that is rare for the
    values a log holds."""
    rng = random.Random(seed)
    handed = 0
    n = 0
    for _ in range(60_000):
        x = _double(rng)
        for p in (9, 10):
            want = ("%%.%dg" % p) % x
            assert _logrow.format_g(x, p) == want, (x, p)
            fast = _logrow.fast_g(x, p)
            if fast is None:
                handed += 1
            else:
                assert fast == want, (x, p)
            n += 1
    assert handed < 0.3 * n  # the bit patterns of extreme exponents, about a quarter of the draws


def test_dtoa_free_g_edges():
    """Ties, powers of ten, carries into the next decade, the %g switch to the exponent form
    (below 1e-4, from 10^precision), signed zeros, NaN and the infinities."""
    xs = [0.0, -0.0, math.nan, math.inf, -math.inf, 1e-4, 9.9999999995e-5, 0.00012345, 99999.99995,
          999999999.5, 999999999.4, 9999999999.5, 1e9, 1e10, 2.5, 0.5, 5e-324, 1.7976931348623157e308]
    for k in range(-20, 35):
        for m in (1.0, 9.999999999, 9.9999999995, 9.99999999949, 5.0, 1.5, 1.0000000005, 123456789.5, 12345678.25):
            xs += [m * 10.0 ** k, -m * 10.0 ** k]
    for x in xs:
        for p in (9, 10):
            assert _logrow.format_g(x, p) == ("%%.%dg" % p) % x, (x, p)
    # float32 telemetry and vehicle-time differences: formatted without dtoa
    rng = random.Random(5)
    vals = [struct.unpack("<f", struct.pack("<f", rng.uniform(-10, 10)))[0] for _ in range(10_000)]
    assert sum(_logrow.fast_g(v, 9) is None for v in vals) <= 5
    with pytest.raises(ValueError):
        _logrow.format_g(1.0, 8)
