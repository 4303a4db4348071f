"""The compiled control law (offboard/native/law.c) against the Python reference, bit for bit.

Two FlightControllers of the same flight in one process, ``native=False`` (the Python step, what
``OFFBOARD_NATIVE=0`` flies) and ``native=True`` (the kernel), are driven with the same random
states, setpoints and step lengths over thousands of steps, for every configuration a flight file
can select (both laws, a full and a diagonal K_r, Lee's and PX4's attitude rule, feedforward on and
off, both anti-windup modes, the speed limits, drag feedforward on and off, body-rate and torque
output with both rate-PID anti-windups, excitation). Every output of the Command (also the arrays
made from the kernel's packed doubles) and every internal state (position integral and velocity
correction, filter state, rate-PID integrator and derivative filter, last torque) must have the
same bits (NaN: both NaN). Hostile inputs (NaN, inf, wrong shapes and types) must give the same
exception type, or the same result, and never crash the process.
"""

from __future__ import annotations

import json
import math
import struct
import zlib

import numpy as np
import pytest

from offboard import native
from offboard.flight.config import load_flight
from offboard.flight.controller import FlightController
from offboard.flight.trajectory import Setpoint, make_trajectory

law = native.load("law")
pytestmark = pytest.mark.skipif(law is None, reason="offboard.native._law not built (or OFFBOARD_NATIVE=0)")

FLIGHT = "flights/yaw30.toml"

#: configurations a flight file can select (dotted overrides of yaw30.toml)
CONFIGS = {
    "hierarchical": {},
    "geodesic": {"control.law": "geodesic"},
    "hier_fullK_px4rule_noff": {"control.hierarchical.K_r": [[3.0, 0.5, 0.2], [0.5, 4.0, -0.3], [0.2, -0.3, 17.0]],
                                "control.attitude_rule": "px4", "control.feedforward": False},
    "geodesic_px4rule_nodrag": {"control.law": "geodesic", "control.attitude_rule": "px4",
                                "control.position.drag_compensation": False},
    "geodesic_n3_mask": {"control.law": "geodesic", "control.geodesic.n": 3,
                         "control.geodesic.feedforward_mask": [1, 0, 1]},
    "clamp": {"control.position.anti_windup": "clamp"},
    "speed_limits": {"control.position.vel_max_xy": 1.0, "control.position.vel_max_up": 0.7,
                     "control.position.vel_max_down": 0.5},
    "speed_limit_z_only": {"control.law": "geodesic", "control.position.vel_max_down": 0.4},
    "torque_antx": {"control.setpoint_mode": "torque", "control.inner.anti_windup": "antx"},
    "torque_px4_geodesic": {"control.setpoint_mode": "torque", "control.inner.anti_windup": "px4",
                            "control.law": "geodesic"},
}


def _pair(overrides: dict) -> tuple[FlightController, FlightController]:
    cfg = load_flight(FLIGHT, overrides)
    return FlightController.from_config(cfg, native=False), FlightController.from_config(cfg, native=True)


class _State:
    __slots__ = ("p", "v", "q", "w")

    def __init__(self, p, v, q, w) -> None:
        self.p, self.v, self.q, self.w = p, v, q, w


def _bits(x) -> bytes:
    return struct.pack("<d", float(x))


def _same(a, b) -> bool:
    """The same floats, bit for bit (NaN: both NaN), through nested tuples / arrays / bools."""
    if a is None or b is None:
        return a is b
    if isinstance(a, (bool, np.bool_)) or isinstance(b, (bool, np.bool_)):
        return bool(a) == bool(b) and type(a) is type(b)
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
        return a.shape == b.shape and all(_same(x, y) for x, y in zip(a.ravel(), b.ravel()))
    if isinstance(a, (tuple, list)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    fa, fb = float(a), float(b)
    if math.isnan(fa) or math.isnan(fb):
        return math.isnan(fa) and math.isnan(fb)
    return _bits(fa) == _bits(fb)


FIELDS = ("w_v_floats", "thrust_norm", "torque_norm", "att_err", "T_c", "euler_d", "yaw_sp", "rate_clamped",
          "w_v", "f_d", "R_d", "R_f", "w_d", "dw_d", "dw_v", "R_e", "gamma")


def _check_command(ca, cb, where) -> None:
    for f in FIELDS:
        assert _same(getattr(ca, f), getattr(cb, f)), (where, f, getattr(ca, f), getattr(cb, f))
    assert (ca.p_d is cb.p_d or _same(ca.p_d, cb.p_d)) and (ca.v_d is cb.v_d or _same(ca.v_d, cb.v_d))
    assert type(ca.w_v_floats) is type(cb.w_v_floats) is tuple
    assert type(ca.thrust_norm) is type(cb.thrust_norm) is float


def _check_state(a: FlightController, b: FlightController, where) -> None:
    st = b._native.get_state()
    pa = a._position
    assert _same(pa._ai, st["ai"]), (where, "ai", pa._ai, st["ai"])
    assert _same(pa._s4, st["s4"]), (where, "s4")
    assert pa.tilt_limited == st["tilt_limited"] and pa.thrust_limited == st["thrust_limited"], where
    fa = a._filter
    assert _same(fa._out, st["f_out"]), (where, "filter out")
    if fa._out is not None:
        for k, v in (("f_Rd", fa._Rd), ("f_eps", fa._eps), ("f_rc", fa._rc), ("f_w", fa._w)):
            assert _same(v, st[k]), (where, k, v, st[k])
    if a._inner is not None:
        i = a._inner
        assert _same(i._int, st["i_int"]) and _same(i._dwf, st["i_dwf"]), (where, "rate PID")
        assert _same(i._w_prev, st["i_wprev"]), (where, "w_prev")
        assert _same(a._last_torque, st["last_torque"]), (where, "last torque")


def _random_unit_quat(rng) -> tuple:
    q = rng.normal(size=4)
    return tuple((q / np.linalg.norm(q)).tolist())


def _drive(a, b, rng, n: int, excitation: bool = False) -> dict:
    """n steps of random, partly smooth, partly wild inputs; returns what the run went through."""
    p = np.array((0.0, 0.0, -1.0))
    v = np.zeros(3)
    yaw = 0.0
    q = (1.0, 0.0, 0.0, 0.0)
    seen = {"clamped": 0, "tilt": 0, "thrust": 0, "substeps": 0, "half_turns": 0}
    R_prev = None
    dtn = a.dt_nominal
    for k in range(n):
        r = rng.random()
        if r < 0.005:  # a jump: large errors, saturation, half turns of R_d
            p = rng.normal(scale=20.0, size=3)
            q = _random_unit_quat(rng)
        else:
            p = p + v * dtn + rng.normal(scale=0.002, size=3)  # near the position's own rate
            dq = rng.normal(scale=0.05, size=4)
            q = tuple(x + y for x, y in zip(q, dq.tolist()))  # not normalized: the law normalizes
        v = rng.normal(scale=3.0, size=3) if r < 0.01 else 0.99 * v + rng.normal(scale=0.05, size=3)
        w = rng.normal(scale=8.0 if r < 0.2 else 0.5, size=3)  # beyond max_rate at times
        yaw = float(rng.uniform(-12.0, 12.0)) if rng.random() < 0.05 else yaw + float(rng.normal(scale=0.01))
        near = rng.random() < 0.6  # tracking (no limit) or a large error (the tilt / thrust limits)
        if rng.random() < 0.1:  # an attitude far from the desired one: a large w_v (the envelope)
            q = _random_unit_quat(rng)
        sp = Setpoint(p + rng.normal(scale=0.2 if near else 3.0, size=3), rng.normal(scale=1.0, size=3),
                      rng.normal(scale=5.0 if r < 0.1 else 0.5, size=3), yaw, 0.0)
        if k % 3 == 0:  # the transports' tuples
            st = _State(tuple(p.tolist()), tuple(v.tolist()), q, tuple(w.tolist()))
        else:  # arrays, a list
            st = _State(p.copy(), list(v.tolist()), np.array(q), w.copy())
        c = rng.random()
        dt = dtn if c < 0.6 else (float(rng.uniform(0.0, 12.0 * dtn)) if c < 0.95 else
                                  float(rng.choice([0.0, -1.0, 1e9, math.nan, math.inf])))
        ex = None
        if excitation and rng.random() < 0.5:  # beyond the envelope / the torque clip at times
            ex = tuple(rng.normal(scale=20.0 if rng.random() < 0.05 else 0.3, size=3).tolist())
        if rng.random() < 0.05:
            a.landed = b.landed = not a.landed
        ca = a.step(st, sp, dt, ex)
        cb = b.step(st, sp, dt, ex)
        _check_command(ca, cb, k)
        assert cb.p_d is sp.p_d and cb.v_d is sp.v_d  # passed through, as the Python does
        _check_state(a, b, k)
        seen["clamped"] += ca.rate_clamped if ca.torque_norm is None else bool(np.any(np.abs(ca.torque_norm) == 1.0))
        seen["tilt"] += a._position.tilt_limited
        seen["thrust"] += a._position.thrust_limited
        if R_prev is not None:  # the filter's substeps (R_d jumps) and its log near a half turn
            c = 0.5 * (np.trace(R_prev.T @ ca.R_d) - 1.0)
            seen["substeps"] += c < math.cos(0.05)
            seen["half_turns"] += c < -0.9
        R_prev = ca.R_d
    return seen


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_random_steps_bit_for_bit(name):
    a, b = _pair(CONFIGS[name])
    assert b.native and not a.native
    n = 2000
    seen = _drive(a, b, np.random.default_rng(zlib.crc32(name.encode())), n, excitation=True)
    # the run went through the edges: the rate envelope, the tilt and the thrust limits
    print(name, seen)
    assert all(0.01 * n < seen[k] < 0.99 * n for k in ("clamped", "tilt", "thrust", "substeps")), seen
    assert seen["half_turns"] >= 5 or "noff" in name, seen


def test_excitation_body_rate_and_reset():
    a, b = _pair({})
    rng = np.random.default_rng(7)
    _drive(a, b, rng, 300, excitation=True)
    a.reset()
    b.reset()
    _check_state(a, b, "after reset")
    _drive(a, b, rng, 300, excitation=True)


def test_integrator_clamps_and_yaw_wrap():
    """A constant 5 m error for 60 s: the position integral sits on its clamp; yaw far beyond pi."""
    a, b = _pair({"control.position.anti_windup": "clamp"})
    st = _State((0.0, 0.0, -1.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    sp = Setpoint(np.array((5.0, -5.0, -6.0)), np.zeros(3), np.zeros(3), 7.0 * math.pi + 0.1, 0.0)
    for k in range(15000):
        _check_command(a.step(st, sp, 0.004), b.step(st, sp, 0.004), k)
    _check_state(a, b, "end")
    lim = a._position.i_limit
    assert [abs(x) for x in a._position._ai] == lim  # on the clamp, exactly
    assert b.position._ai == a._position._ai


def test_trajectory_setpoints_by_keyword_and_position_snapshot():
    """The flight file's trajectory as the plan gives it, passed by keyword; the snapshot the runner reads."""
    a, b = _pair({})
    gen = make_trajectory(load_flight(FLIGHT).trajectory)
    st = _State((0.1, 0.0, -1.0), (0.2, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    for k in range(600):
        sp = gen(k * 0.004)
        _check_command(a.step(st, setpoint=sp, dt=0.004), b.step(dt=0.004, state=st, setpoint=sp, excitation=None), k)
    assert _same(a.position.velocity_correction, b.position.velocity_correction)
    assert b.position.velocity_correction != (0.0, 0.0, 0.0)
    assert _same(a.filter.state[0], b.filter.state[0]) and _same(a.filter.state[1], b.filter.state[1])


def test_torque_snapshot_of_inner():
    a, b = _pair({"control.setpoint_mode": "torque", "control.inner.anti_windup": "px4"})
    rng = np.random.default_rng(3)
    _drive(a, b, rng, 200)
    assert _same(a.inner.integral, b.inner.integral) and _same(a.inner.dw_filtered, b.inner.dw_filtered)


def test_hypot_is_cpythons():
    """The kernel's math.hypot (CPython 3.11's vector_norm), bit for bit, also subnormal and huge."""
    rng = np.random.default_rng(11)
    xs = np.concatenate([rng.normal(size=20000), rng.normal(size=2000) * 1e-310, rng.normal(size=2000) * 1e300,
                         rng.normal(size=2000) * 1e-160, [0.0, -0.0, 5e-324, math.inf, -math.inf, math.nan]])
    ys = rng.permutation(xs)
    for x, y in zip(xs.tolist(), ys.tolist()):
        assert _same(law.hypot(x, y), math.hypot(x, y)), (x, y)


def _outcome(c, st, sp, dt=0.004, ex=None):
    try:
        return "ok", c.step(st, sp, dt, ex)
    except Exception as exc:  # noqa: BLE001 - the type is what is compared
        return type(exc), None


GOOD_SP = Setpoint(np.array((0.0, 1.0, -2.0)), np.zeros(3), np.zeros(3), 0.3, 0.0)
GOOD = dict(p=(0.0, 0.0, -1.0), v=(0.1, 0.0, 0.0), q=(1.0, 0.0, 0.0, 0.0), w=(0.0, 0.1, 0.0))
NAN, INF = math.nan, math.inf
HOSTILE = [
    ("p", (NAN, 0.0, 0.0)), ("p", (INF, 0.0, 0.0)), ("v", (0.0, -INF, 0.0)), ("v", (NAN, NAN, NAN)),
    ("q", (NAN, 0.0, 0.0, 0.0)), ("q", (0.0, 0.0, 0.0, 0.0)), ("q", (INF, 0.0, 0.0, 0.0)),
    ("w", (INF, 0.0, 0.0)), ("w", (NAN, 0.0, 0.0)), ("w", (1e308, -1e308, 1e308)),
    ("p", (1e308, 1e308, -1e308)), ("v", (1e200, 0.0, 0.0)),
    ("p", (0.0, 0.0)), ("p", (0.0, 0.0, 0.0, 0.0)), ("p", np.zeros(4)), ("p", np.zeros((3, 3))),
    ("p", None), ("p", "abc"), ("p", ("a", 0.0, 0.0)), ("p", [1.0, 2.0]), ("p", [1.0, 2.0, 3.0, 4.0]),
    ("q", (1.0, 0.0, 0.0)), ("q", np.zeros(2)), ("q", None), ("w", object()),
    ("p", np.zeros(3, dtype=np.float32) + 0.1), ("v", np.arange(3)), ("p", (1, 2, -3)),
    ("sp_yaw", NAN), ("sp_yaw", INF), ("sp_yaw", None), ("sp_yaw", "0.5"), ("sp_yaw", "x"), ("sp_yaw", 1e300),
    ("sp_p", (NAN, 0.0, 0.0)), ("sp_a", (0.0, 0.0, INF)), ("sp_v", np.zeros(2)),
    ("dt", NAN), ("dt", -INF), ("dt", "x"), ("dt", None),
    ("w", (0.0, 0.1, 0.0, 0.0)), ("v", np.zeros(4)), ("sp_a", (0.0, 0.0)), ("w", np.zeros((3, 3))),
    ("ex", (NAN, 0.0, 0.0)), ("ex", (1.0,)), ("ex", "abc"), ("ex", (INF, -INF, 0.0)),
]


@pytest.mark.parametrize("config", ["hierarchical", "geodesic", "torque_px4_geodesic", "speed_limits"])
@pytest.mark.parametrize("case", range(len(HOSTILE)))
def test_hostile_inputs_same_outcome(config, case):
    key, bad = HOSTILE[case]
    a, b = _pair(CONFIGS[config])
    # a few good steps first, so that the filter and the integrators have a state to lose
    st = _State(**GOOD)
    for _ in range(5):
        _check_command(a.step(st, GOOD_SP, 0.004), b.step(st, GOOD_SP, 0.004), "warm")
    fields = dict(GOOD)
    sp, dt, ex = GOOD_SP, 0.004, None
    if key in fields:
        fields[key] = bad
    elif key == "sp_yaw":
        sp = GOOD_SP._replace(yaw_d=bad)
    elif key.startswith("sp_"):
        sp = GOOD_SP._replace(**{key[3:] + "_d": bad})
    elif key == "dt":
        dt = bad
    else:
        ex = bad
    st = _State(**fields)
    for k in range(3):  # the same outcome, and again after it (the state after an error agrees too)
        ra, ca = _outcome(a, st, sp, dt, ex)
        rb, cb = _outcome(b, st, sp, dt, ex)
        assert ra == rb, (key, bad, ra, rb)
        if ca is not None:
            _check_command(ca, cb, (key, k))
        _check_state(a, b, (key, k))
    # and the controllers fly on with good inputs, still equal
    st = _State(**GOOD)
    for k in range(3):
        ra, ca = _outcome(a, st, GOOD_SP)
        rb, cb = _outcome(b, st, GOOD_SP)
        assert ra == rb
        if ca is not None:
            _check_command(ca, cb, ("after", k))


def test_bad_kernel_arguments_raise():
    a, b = _pair({})
    k = b._native
    with pytest.raises(TypeError):
        k.step(1, 2)
    st = _State(**GOOD)
    for bad in ((st, GOOD_SP), (st, GOOD_SP, 0.004, None, None), (st, None, 0.004)):  # the setpoint is required
        with pytest.raises(TypeError):
            k.step(*bad)
    with pytest.raises(TypeError):
        k.step(st, GOOD_SP, 0.004, t=0.0)  # no trajectory time any more
    assert not hasattr(k, "trajectory")
    with pytest.raises(TypeError):
        law.Law({}, None, int, None)
    with pytest.raises(KeyError):
        law.Law({}, print, int, print)


def test_fallback_when_disabled(monkeypatch):
    monkeypatch.setenv("OFFBOARD_NATIVE", "0")
    cfg = load_flight(FLIGHT)
    assert not FlightController.from_config(cfg).native
    with pytest.raises(RuntimeError):
        FlightController.from_config(cfg, native=True)
    monkeypatch.delenv("OFFBOARD_NATIVE")
    assert FlightController.from_config(cfg).native


# ============================================================================ end to end
def _fly_yaw30_both(tmp_path, *extra):
    """``offboard fly flights/yaw30.toml --mock --lockstep`` with OFFBOARD_NATIVE=0 and =1, side by side."""
    import csv
    import os
    import subprocess
    import sys
    from pathlib import Path

    from _shared import shipped_flight

    repo = Path(__file__).resolve().parents[1]
    flight = shipped_flight("yaw30", tmp_path)
    offboard = [sys.executable, "-c", "import sys; from offboard.cli import main; sys.exit(main(sys.argv[1:]))"]
    procs = []
    for flag in ("0", "1"):
        env = dict(os.environ, OFFBOARD_NATIVE=flag)
        cmd = [*offboard, "fly", str(flight), "--logs", str(tmp_path / f"logs{flag}"), "--mock", "--lockstep", *extra]
        procs.append(subprocess.Popen(cmd, cwd=repo, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                      text=True))
    runs = []
    try:
        for p in procs:
            out, err = p.communicate(timeout=240)
            assert p.returncode == 0, err[-2000:]
            run_dir = Path(out.strip().splitlines()[-1])
            rows = list(csv.reader(open(run_dir / "timeseries.csv", encoding="utf-8")))
            runs.append((rows[0], rows[1:], json.loads((run_dir / "summary.json").read_text())))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    return runs


@pytest.mark.slow
def test_yaw30_lockstep_native_0_and_1_log_the_same_numbers(tmp_path):
    """The lockstep flights repeat bit for bit (README "Known limits"; tests/test_fly_e2e.py
    test_lockstep_flights_side_by_side_repeat): the Python law and the compiled one log the
    same numbers, ARM through LAND, every column but the wall-clock ones and the 1 Hz mode."""
    assert FlightController.from_config(load_flight(FLIGHT)).native  # what the OFFBOARD_NATIVE=1 client flies
    (ha, ra, sa), (hb, rb, sb) = _fly_yaw30_both(tmp_path)
    assert ha == hb
    ip = ha.index("phase")
    keep = [j for j, h in enumerate(ha) if h not in ("t", "mode", "state_age_ms", "step_us")]

    def flown(rows):
        first = next(k for k, r in enumerate(rows) if r[ip] == "ARM")
        last = max(k for k, r in enumerate(rows) if r[ip] == "LAND")
        return [[r[j] for j in keep] for r in rows[first:last + 1]]

    a, b = flown(ra), flown(rb)
    n_exp = sum(1 for r in ra if r[ip] == "EXPERIMENT")
    assert n_exp == sum(1 for r in rb if r[ip] == "EXPERIMENT") > 2000  # 10 s at 250 Hz
    assert abs(len(a) - len(b)) <= 25  # the touchdown's 10 Hz landed state (see the e2e test)
    diff = [(k, x, y) for k, (x, y) in enumerate(zip(a, b)) if x != y]
    assert not diff, f"{len(diff)} of {len(a)} rows differ, the first: {diff[0]}"
    for k in ("yaw_overshoot_pct", "max_abs_x_cm", "pos_err_mean_cm", "pos_err_rms_cm"):
        assert sa[k] == sb[k], k
    print(f"yaw30 lockstep, OFFBOARD_NATIVE=0 vs 1: {len(a)} rows ARM..LAND identical; "
          f"yaw overshoot {sa['yaw_overshoot_pct']:.6f} %")


#: (not float32 arrays: indexed as the quaternion or the excitation, their np.float32 items make the
#: Python compute in float32, NumPy's promotion of a Python float with a float32 scalar; the kernel
#: computes in double; read with tolist() as the other vectors, they are the same; nor numpy scalars
#: in a tuple together with a 2-D array elsewhere, nor (3, 1) arrays: in the Python they broadcast
#: as numbers)
GARBAGE = [None, 1, 1.5, True, "abc", "1.5", b"abc", bytearray(b"\x01\x02\x03\x04"), (1.0, 2.0), (1.0, 2.0, 3.0, 4.0),
           [1.0], [1.0, 2.0, 3.0, 4.0], np.zeros(3), np.zeros(4), np.zeros((3, 3)), np.zeros((2, 3)),
           np.zeros(3, dtype=int), np.array(1.0), np.full(4, np.nan),
           memoryview(np.zeros(3)), memoryview(np.ones(5)), {1: 2}, {0: 1.0, 1: 2.0, 2: 3.0, 3: 4.0}, object(),
           range(3), range(5), ("a", "b", "c"), (None, None, None, None),
           (math.nan,) * 4, (1e308,) * 4, np.zeros(3)[::2], np.arange(6.0)[::2], [[1.0], [2.0], [3.0]]]


@pytest.mark.parametrize("config", ["hierarchical", "torque_px4_geodesic"])
def test_fuzz_garbage_never_crashes_and_fails_alike(config):
    """Every garbage value in every input slot: the same outcome (exception type or Command) as
    the Python, never a crash of the process."""
    rng = np.random.default_rng(5)
    slots = ["p", "v", "q", "w", "sp_p", "sp_v", "sp_a", "sp_yaw", "dt", "ex"]
    for k in range(600):
        a, b = _pair(CONFIGS[config]) if k % 50 == 0 else (a, b)  # noqa: F821 - set at k = 0
        fields = dict(GOOD)
        sp, dt, ex = GOOD_SP, 0.004, None
        for key in rng.choice(slots, size=int(rng.integers(1, 3)), replace=False):
            bad = GARBAGE[int(rng.integers(len(GARBAGE)))]
            if key in fields:
                fields[key] = bad
            elif key == "sp_yaw":
                sp = sp._replace(yaw_d=bad)
            elif key.startswith("sp_"):
                sp = sp._replace(**{key[3:] + "_d": bad})
            elif key == "dt":
                dt = bad
            else:
                ex = bad
        st = _State(**fields)
        ra, ca = _outcome(a, st, sp, dt, ex)
        rb, cb = _outcome(b, st, sp, dt, ex)
        assert ra == rb, (k, fields, sp, dt, ex, ra, rb)
        if ca is not None:
            _check_command(ca, cb, k)
        if ra != "ok":  # the Python may have kept part of a step (e.g. complex numbers): start afresh
            a, b = _pair(CONFIGS[config])
