"""MAVSDK-Python's upstream examples through the gRPC client (``mavsdk-grpc``) against the mock
(issue 14).

The gRPC MAVSDK-Python that most examples on the web are written for: PyPI ``mavsdk-grpc``
(4.0.5; it was ``mavsdk`` < 4), imported as ``mavsdk_grpc``, which starts its bundled
``mavsdk_server`` (MAVSDK's C++ core behind a gRPC server, on a free TCP port here) and talks
to it over gRPC. It lives in the project venv beside the native ``mavsdk`` 4 binding (other
import names; its protobuf 6.31 stubs load on the project's newer protobuf runtime): the
optional extra ``[grpc]``, which ``make setup`` (so ``.ci/run``) installs. Without it the
module is skipped with a reason, except under CI (``CI`` set), where a missing client fails.

Each test makes the calls of one upstream example (``mavlink/MAVSDK-Python: examples/*.py``,
read with the search tools, not copied) in the same order, through ``System()``,
``drone.connect(system_address=...)`` and ``drone.core.connection_state()`` as the examples
do, and asserts what the example relies on. The mock runs at ``--speed``
:data:`test_third_party_mavsdk.SPEED`; every ``asyncio.sleep`` of an example waits as long on
the vehicle's clock (:meth:`test_third_party_mavsdk.Drone.sleep`). The PX4 side of the same
calls: tests/test_px4_examples.py.
"""

from __future__ import annotations

import asyncio
import os
import time

import pytest
from test_mock_mavsdk import Latest
from test_third_party_mavsdk import (
    ATTITUDE_ROLLS,
    GOTO_LAT,
    GOTO_LON,
    POSITION_NED,
    VELOCITY_BODY,
    VELOCITY_NED,
    Drone,
    check_goto,
    check_offboard_position_ned,
    check_offboard_velocity_body,
    check_offboard_velocity_ned,
    check_rolls,
    fly_offboard_table,
    goto_offset,
    on_mock,
    velocity_body_sample,
    velocity_ned_sample,
    yaw_deg,
)

from mock_fcu.params import MAV_PARAM_TYPE_INT32, ParamStore, default_param_defs
from offboard.link.linkurl import free_tcp_port, free_udp_port
from offboard.vehicles.airframe import load_airframe

GRPC_SKIP = "mavsdk-grpc not installed (pip install -e '.[grpc]'; make setup installs it)"


def _import_grpc():
    """``mavsdk_grpc``, or None when it is not installed (an error under CI). Its import sets
    uvloop's event-loop policy for the whole process: the policy is put back, so the other
    tests' loops are what they were (grpc.aio runs on either)."""
    policy = asyncio.get_event_loop_policy()
    try:
        import mavsdk_grpc
    except ImportError:
        if os.environ.get("CI"):
            raise
        return None
    finally:
        asyncio.set_event_loop_policy(policy)
    return mavsdk_grpc


mavsdk_grpc = _import_grpc()
pytestmark = pytest.mark.skipif(mavsdk_grpc is None, reason=GRPC_SKIP)
if mavsdk_grpc is not None:
    from mavsdk_grpc.offboard import Attitude, PositionNedYaw, VelocityBodyYawspeed, VelocityNedYaw
    from mavsdk_grpc.telemetry import FixType, FlightMode, LandedState


class GrpcDrone(Drone):
    """A gRPC ``System`` and the plugins the examples use, with :class:`Drone`'s vehicle-clock
    :meth:`sleep` (the gRPC EulerAngle has the same ``timestamp_us``)."""

    def __init__(self, system):
        self.sdk, self.system = None, system
        self.action, self.telemetry, self.offboard = system.action, system.telemetry, system.offboard
        self.param, self.info, self.core = system.param, system.info, system.core
        self.subs: list[Latest] = []
        self.clock = self.latest(self.telemetry.attitude_euler())


class grpc_drone_at:
    """``async with grpc_drone_at(port) as d``: the examples' ``System()`` and
    ``connect(system_address="udpin://0.0.0.0:port")`` (its own mavsdk_server on a free gRPC
    port), then ``async for state in core.connection_state(): if state.is_connected: break``."""

    def __init__(self, port: int, wait_connected: bool = True):
        self.port, self.wait_connected = port, wait_connected

    async def __aenter__(self) -> GrpcDrone:
        self._system = mavsdk_grpc.System(port=free_tcp_port())
        try:
            await asyncio.wait_for(self._system.connect(system_address=f"udpin://0.0.0.0:{self.port}"), 30.0)
            if self.wait_connected:
                await asyncio.wait_for(self._connected(), 30.0)
            self.drone = GrpcDrone(self._system)
        except BaseException:
            self._system._stop_mavsdk_server()
            raise
        return self.drone

    async def _connected(self) -> None:
        async for state in self._system.core.connection_state():
            if state.is_connected:
                return

    async def __aexit__(self, *exc):
        self.drone.close()
        await asyncio.sleep(0)  # the subscriptions' tasks see their cancel before the channel goes
        self._system._stop_mavsdk_server()  # (the examples leave it to System.__del__)


class grpc_mock_drone(on_mock, grpc_drone_at):
    """``async with grpc_mock_drone() as d``: a fresh mock at SPEED x and the gRPC client on it."""

    def __init__(self, wait_connected: bool = True):
        grpc_drone_at.__init__(self, free_udp_port(), wait_connected)


async def grpc_health_ok(d: GrpcDrone, timeout: float = 30.0) -> None:
    """The examples' ``async for health in drone.telemetry.health(): if health.is_global_position_ok
    and health.is_home_position_ok: break``."""
    async def wait():
        async for health in d.telemetry.health():
            if health.is_global_position_ok and health.is_home_position_ok:
                return
    await asyncio.wait_for(wait(), timeout)


def _modes(d: GrpcDrone) -> list:
    """The flight modes seen, in order, each once per change (telemetry_flight_mode.py's loop)."""
    modes: list = []

    async def run():
        async for m in d.telemetry.flight_mode():
            if not modes or modes[-1] != m:
                modes.append(m)
    d.subs.append(_Task(run()))
    return modes


class _Task:
    """A background coroutine the drone's ``close`` cancels (as it does a :class:`Latest`)."""

    def __init__(self, coro):
        self._task = asyncio.ensure_future(coro)

    def cancel(self):
        self._task.cancel()


# ------------------------------------------------------------------------------- the examples
async def grpc_example_takeoff_and_land(d: GrpcDrone) -> dict:
    """examples/takeoff_and_land.py: health, arm, takeoff, 10 s, land (and the takeoff and RTL
    altitudes read first, as the v4 example and QGC do); then until landed and disarmed."""
    out: dict = {"takeoff_alt": await d.action.get_takeoff_altitude(),
                 "rtl_alt": await d.action.get_return_to_launch_altitude()}
    pos = d.latest(d.telemetry.position())
    landed = d.latest(d.telemetry.landed_state())
    armed = d.latest(d.telemetry.armed())
    status: list[str] = []

    async def status_text():  # the example's print_status_text task
        async for s in d.telemetry.status_text():
            status.append(s.text)
    d.subs.append(_Task(status_text()))
    await grpc_health_ok(d)
    await d.action.arm()
    await d.action.takeoff()
    await d.sleep(10)
    out["alt_10s"] = pos.value.relative_altitude_m
    await d.action.land()
    await landed.wait(lambda s: s == LandedState.ON_GROUND, 60.0)
    await armed.wait(lambda a: not a, 20.0)
    out["alt_end"] = pos.value.relative_altitude_m
    out["status"] = status
    return out


def check_takeoff_and_land(out: dict, end_alt: float = 0.3, alt_tol: float = 0.4) -> None:
    """The altitudes read, MIS_TAKEOFF_ALT (2.5 m) reached within ``alt_tol`` after the 10 s,
    landed and disarmed within ``end_alt`` of 0 (relative altitudes: EKF2's on PX4 SITL)."""
    assert out["takeoff_alt"] == pytest.approx(2.5) and out["rtl_alt"] == pytest.approx(30.0)
    assert out["alt_10s"] == pytest.approx(2.5, abs=alt_tol)
    assert out["alt_end"] == pytest.approx(0.0, abs=end_alt)


async def grpc_example_telemetry_takeoff_and_land(d: GrpcDrone) -> dict:
    """examples/telemetry_takeoff_and_land.py: altitude and flight-mode printers, the in-air
    observer, health, arm, set_takeoff_altitude(10), takeoff, 10 s, land, until back on the ground."""
    alts: list[int] = []

    async def print_altitude():
        async for p in d.telemetry.position():
            a = round(p.relative_altitude_m)
            if not alts or alts[-1] != a:
                alts.append(a)
    d.subs.append(_Task(print_altitude()))
    modes = _modes(d)

    async def observe_is_in_air():
        was_in_air = False
        async for in_air in d.telemetry.in_air():
            was_in_air = was_in_air or in_air
            if was_in_air and not in_air:
                return
    termination = asyncio.ensure_future(observe_is_in_air())
    await grpc_health_ok(d)
    await d.action.arm()
    await d.action.set_takeoff_altitude(10.0)
    await d.action.takeoff()
    await d.sleep(10)
    alt_10s = (await _first(d.telemetry.position())).relative_altitude_m
    await d.action.land()
    t0 = time.monotonic()
    await asyncio.wait_for(termination, 90.0)
    return {"alts": alts, "modes": [m.name for m in modes], "alt_10s": alt_10s,
            "land_wall_s": time.monotonic() - t0}


async def _first(agen):
    """The first item of a subscription (goto.py's ``async for ...: ...; break``), its stream
    closed."""
    try:
        async for v in agen:
            return v
    finally:
        await agen.aclose()


def check_telemetry_takeoff_and_land(out: dict) -> None:
    # rounded relative altitude, as printed; toward MIS_TAKEOFF_ALT 10 m on PX4's jerk-limited takeoff:
    # after 10 s PX4 SITL is at 6.85-7.24 m, the mock at 8.6-9.5 m (docs/px4_sitl.md item 38)
    assert 6 <= max(out["alts"]) <= 11 and out["alts"][-1] == 0
    assert 6.0 <= out["alt_10s"] <= 10.8
    m = out["modes"]
    assert m[0] == "HOLD" and "TAKEOFF" in m and "LAND" in m and m.index("TAKEOFF") < m.index("LAND"), m


async def grpc_example_offboard_attitude(d: GrpcDrone) -> dict:
    """examples/offboard_attitude.py: health, arm, zero setpoint, start, 70 % thrust level 2 s,
    roll +30 / -30 / 0 deg at 60 % 2 s each, stop, land."""
    att = d.latest(d.telemetry.attitude_euler())
    pos = d.latest(d.telemetry.position())
    modes = _modes(d)
    landed = d.latest(d.telemetry.landed_state())
    await grpc_health_ok(d)
    await d.action.arm()
    await d.offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.0))
    await d.offboard.start()
    out: dict = {"roll": [], "alt": []}
    for roll, thrust in ((0.0, 0.7), *((r, 0.6) for r in ATTITUDE_ROLLS)):
        await d.offboard.set_attitude(Attitude(roll, 0.0, 0.0, thrust))
        await d.sleep(2)
        out["roll"].append(att.value.roll_deg)
        out["alt"].append(pos.value.relative_altitude_m)
    out["offboard"] = modes[-1] == FlightMode.OFFBOARD
    await d.offboard.stop()
    await d.action.land()
    await landed.wait(lambda s: s == LandedState.ON_GROUND, 90.0)
    out["modes"] = [m.name for m in modes]
    return out


def check_offboard_attitude(out: dict) -> None:
    assert out["offboard"]
    check_rolls(out["roll"], (0.0, *ATTITUDE_ROLLS))
    assert out["alt"][0] > 0.5  # 70 % thrust climbs
    m = out["modes"]
    assert m.index("OFFBOARD") < m.index("LAND"), m


async def grpc_example_offboard_position_ned(d: GrpcDrone) -> dict:
    """examples/offboard_position_ned.py: health, arm, (0,0,0) setpoint, start, then
    :data:`POSITION_NED`, stop; returns each position and yaw at the end of its wait."""
    pv = d.latest(d.telemetry.position_velocity_ned())
    att = d.latest(d.telemetry.attitude_euler())

    def sample():
        p = pv.value.position
        return p.north_m, p.east_m, p.down_m, yaw_deg(att.value)
    return await fly_offboard_table(d, grpc_health_ok, d.offboard.set_position_ned, PositionNedYaw, POSITION_NED,
                                    sample)


async def grpc_example_offboard_velocity_ned(d: GrpcDrone) -> dict:
    """examples/offboard_velocity_ned.py: health, arm, zero setpoint, start, :data:`VELOCITY_NED`,
    stop; returns each velocity, down position and yaw at the end of its wait."""
    pv = d.latest(d.telemetry.position_velocity_ned())
    att = d.latest(d.telemetry.attitude_euler())
    return await fly_offboard_table(d, grpc_health_ok, d.offboard.set_velocity_ned, VelocityNedYaw, VELOCITY_NED,
                                    lambda: velocity_ned_sample(pv.value, att.value))


async def grpc_example_offboard_velocity_body(d: GrpcDrone) -> dict:
    """examples/offboard_velocity_body.py: health, arm, zero setpoint, start,
    :data:`VELOCITY_BODY`, stop; returns horizontal speed, down velocity and yaw rate."""
    pv = d.latest(d.telemetry.position_velocity_ned())
    w = d.latest(d.telemetry.attitude_angular_velocity_body())
    return await fly_offboard_table(d, grpc_health_ok, d.offboard.set_velocity_body, VelocityBodyYawspeed,
                                    VELOCITY_BODY, lambda: velocity_body_sample(pv.value, w.value))


async def grpc_example_goto(d: GrpcDrone) -> dict:
    """examples/goto.py: health, home's AMSL altitude (first item), arm, takeoff, 1 s, goto 20 m
    above home; then (the example loops forever) until there."""
    await grpc_health_ok(d)
    home = await _first(d.telemetry.home())
    absolute_altitude = home.absolute_altitude_m
    pos = d.latest(d.telemetry.position())
    modes = _modes(d)
    await d.action.arm()
    await d.action.takeoff()
    await d.sleep(1)
    await d.action.goto_location(GOTO_LAT, GOTO_LON, absolute_altitude + 20.0, 0)

    def off(p) -> tuple[float, float]:
        return goto_offset(p, absolute_altitude)
    start = await pos.wait(lambda p: True, 5.0)
    p = await pos.wait(lambda p: off(p)[0] < 1.0 and abs(off(p)[1]) < 0.5, 120.0)
    return {"dist0": off(start)[0], "off": off(p), "modes": [m.name for m in modes],
            "hold": modes[-1] == FlightMode.HOLD}


async def grpc_example_telemetry(d: GrpcDrone) -> dict:
    """examples/telemetry.py: battery, gps_info, in_air and position subscriptions (the example
    prints them forever); the first item of each."""
    subs = [d.latest(getattr(d.telemetry, n)()) for n in ("battery", "gps_info", "in_air", "position")]
    bat, gps, in_air, pos = [await s.wait(lambda v: True, 20.0) for s in subs]
    return {"battery": bat, "gps": gps, "in_air": in_air, "position": pos}


def check_telemetry(out: dict) -> None:
    assert 0.0 < out["battery"].remaining_percent <= 100.0  # percent (MAVSDK v2+), not a fraction
    assert out["gps"].fix_type in (FixType.FIX_3D, FixType.FIX_DGPS, FixType.RTK_FLOAT, FixType.RTK_FIXED)
    assert out["gps"].num_satellites >= 6
    assert out["in_air"] is False
    p = out["position"]
    assert p.latitude_deg == pytest.approx(47.3977, abs=0.001) and p.longitude_deg == pytest.approx(8.5456, abs=0.001)
    assert p.relative_altitude_m == pytest.approx(0.0, abs=1.0)


#: (upstream example, its calls, their check): each flown once on a fresh mock
EXAMPLES = [
    pytest.param(grpc_example_takeoff_and_land, check_takeoff_and_land, id="takeoff_and_land"),
    pytest.param(grpc_example_telemetry_takeoff_and_land, check_telemetry_takeoff_and_land,
                 id="telemetry_takeoff_and_land"),
    pytest.param(grpc_example_offboard_attitude, check_offboard_attitude, id="offboard_attitude"),
    pytest.param(grpc_example_offboard_position_ned, check_offboard_position_ned, id="offboard_position_ned",
                 marks=pytest.mark.slow),
    pytest.param(grpc_example_offboard_velocity_ned, check_offboard_velocity_ned, id="offboard_velocity_ned"),
    pytest.param(grpc_example_offboard_velocity_body, check_offboard_velocity_body, id="offboard_velocity_body",
                 marks=pytest.mark.slow),
    pytest.param(grpc_example_goto, check_goto, id="goto"),
    pytest.param(grpc_example_telemetry, check_telemetry, id="telemetry"),
]


@pytest.mark.parametrize("example, check", EXAMPLES)
async def test_grpc_example(example, check):
    async with grpc_mock_drone() as d:
        out = await example(d)
    print("mock:", out)
    check(out)


async def grpc_example_version_and_params(d: GrpcDrone) -> tuple:
    """examples/firmware_version.py (after connection_state) and all_params.py (which calls
    get_all_params right after connect): (version, int params, float params)."""
    v = await d.info.get_version()
    everything = await d.param.get_all_params()
    return (v, {p.name: p.value for p in everything.int_params},
            {p.name: p.value for p in everything.float_params})


async def test_grpc_examples_firmware_version_and_all_params():
    async with grpc_mock_drone() as d:
        v, ints, floats = await grpc_example_version_and_params(d)
    assert (v.flight_sw_major, v.flight_sw_minor, v.flight_sw_patch) == (1, 14, 0)
    store = ParamStore(default_param_defs(load_airframe()))
    assert set(ints) | set(floats) == set(store.names)
    assert {n for n in store.names if store.mav_type(n) == MAV_PARAM_TYPE_INT32} == set(ints)
    assert ints["SYS_AUTOSTART"] == 10040 and floats["RTL_RETURN_ALT"] == pytest.approx(30.0)


async def test_grpc_example_all_params_without_waiting_for_the_connection():
    """all_params.py asks right after ``connect``, before any connection_state: mavsdk_server
    waits for the system, and the list is whole."""
    async with grpc_mock_drone(wait_connected=False) as d:
        everything = await asyncio.wait_for(d.param.get_all_params(), 60.0)
    store = ParamStore(default_param_defs(load_airframe()))
    assert len(everything.int_params) + len(everything.float_params) == len(store.names)
