"""MAVSDK's upstream examples, as a new user runs them, against the mock (issue 14, point 6).

Each test makes the calls of one upstream example in the same order, through the native MAVSDK
v4 binding (``mavsdk`` 4.x, ``mavsdk.asyncio``), and asserts what the example relies on. The
examples read (with the search tools, not copied): the v4 binding's own
``mavlink/MAVSDK: examples/takeoff_and_land.py, telemetry.py, params.py`` and the gRPC
``mavlink/MAVSDK-Python: examples/telemetry_takeoff_and_land.py, offboard_attitude.py,
offboard_position_ned.py, offboard_velocity_ned.py, offboard_velocity_body.py, goto.py,
firmware_version.py, all_params.py``, whose calls exist in the v4 binding under the same
names. The mock runs at ``--speed`` :data:`SPEED` and every ``asyncio.sleep`` of an example
waits as long on the vehicle's clock (:meth:`Drone.sleep`). The same examples through the gRPC
client (``mavsdk-grpc``): tests/test_third_party_grpc.py; against PX4 SITL:
tests/test_px4_examples.py (the ``example_*`` and ``check_*`` here serve all three).

Before: ``takeoff_and_land`` failed before arming with ``ActionError: PARAMETER_ERROR; origin:
get_return_to_launch_altitude()`` (the mock had no RTL_RETURN_ALT).
"""

from __future__ import annotations

import asyncio
import math

import pytest
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.info import InfoAsync
from mavsdk.asyncio.plugins.offboard import (
    Attitude,
    OffboardAsync,
    PositionNedYaw,
    VelocityBodyYawspeed,
    VelocityNedYaw,
)
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync
from test_mock_mavsdk import Latest

from mock_fcu.params import MAV_PARAM_TYPE_INT32, ParamStore, default_param_defs
from mock_fcu.testing import free_udp_port, running_mock
from offboard.vehicles.airframe import load_airframe

SPEED = 3.0




class Drone:
    """A native MAVSDK v4 connection to a fresh mock and the plugins the examples use."""

    def __init__(self, sdk, system):
        self.sdk, self.system = sdk, system
        self.action, self.telemetry = ActionAsync(system), TelemetryAsync(system)
        self.offboard, self.param, self.info = OffboardAsync(system), ParamAsync(system), InfoAsync(system)
        self.subs: list[Latest] = []
        self.clock = self.latest(self.telemetry.subscribe_attitude_euler())  # timestamp_us: vehicle time

    async def sleep(self, t: float) -> None:
        """An example's ``asyncio.sleep(t)``, on the vehicle's clock (ATTITUDE's time_boot_ms
        through MAVSDK's EulerAngle.timestamp_us): the mock runs about SPEED x, slower when
        the machine is loaded."""
        e = await self.clock.wait(lambda v: True, 10.0)
        t_end = e.timestamp_us + t * 1e6
        await self.clock.wait(lambda v: v.timestamp_us >= t_end, 3.0 * t + 10.0)

    def latest(self, agen) -> Latest:
        s = Latest(agen)
        self.subs.append(s)
        return s

    def close(self):
        for s in self.subs:
            s.cancel()


class drone_at:
    """``async with drone_at(port) as d``: MAVSDK connected to the autopilot that sends to
    ``port`` (``udpin://0.0.0.0:port``, as the examples connect to PX4 SITL)."""

    def __init__(self, port: int):
        self.port = port

    async def __aenter__(self) -> Drone:
        config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        self._sdk = Mavsdk(config)
        await self._sdk.__aenter__()
        await self._sdk.add_any_connection(f"udpin://0.0.0.0:{self.port}")
        system = await self._sdk.first_autopilot(timeout_s=30.0)
        assert system is not None and await system.has_autopilot() and await system.is_connected()
        self.drone = Drone(self._sdk, system)
        return self.drone

    async def __aexit__(self, *exc):
        self.drone.close()
        await self._sdk.__aexit__(*exc)


class on_mock:
    """Mixin before a client's ``async with`` class (``port`` attribute): a fresh mock at SPEED
    x sending to that port, started before the client connects and stopped after it closed."""

    port: int

    async def __aenter__(self):
        self._mock = running_mock("--speed", f"{SPEED:g}", "--seed", "5", api_port=self.port)
        self._mock.__enter__()
        try:
            return await super().__aenter__()
        except BaseException:
            self._mock.__exit__(None, None, None)
            raise

    async def __aexit__(self, *exc):
        try:
            await super().__aexit__(*exc)
        finally:
            self._mock.__exit__(*exc)


class mock_drone(on_mock, drone_at):
    """``async with mock_drone() as d``: a fresh mock at SPEED x and MAVSDK connected to it."""

    def __init__(self):
        drone_at.__init__(self, free_udp_port())


async def wait_health(d: Drone, home: bool = True) -> None:
    """The examples' ``async for health in telemetry.health(): if ...ok: break``."""
    h = d.latest(d.telemetry.subscribe_health())
    await h.wait(lambda v: v.is_global_position_ok and (v.is_home_position_ok or not home), 15.0)


def yaw_deg(att) -> float:
    return att.yaw_deg % 360.0


def angle_diff(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


# ------------------------------------------------------------------------------- the examples
async def test_example_takeoff_and_land():
    """MAVSDK examples/takeoff_and_land.py (v4): takeoff and RTL altitudes, arm, takeoff, 2 s, land."""
    async with mock_drone() as d:
        await example_takeoff_and_land(d)


async def example_takeoff_and_land(d: Drone, end_alt: float = 0.3) -> None:
    """The calls of examples/takeoff_and_land.py (v4), then until landed and disarmed; the relative
    altitude at the end within ``end_alt`` (m) of 0 (the mock's estimate is the truth; on PX4 SITL
    EKF2's baro height drifts: the px4 tier passes its own bound)."""
    alt = d.latest(d.telemetry.subscribe_position())
    landed = d.latest(d.telemetry.subscribe_landed_state())
    assert await d.action.get_takeoff_altitude() == pytest.approx(2.5)  # MIS_TAKEOFF_ALT
    assert await d.action.get_return_to_launch_altitude() == pytest.approx(30.0)  # RTL_RETURN_ALT
    await wait_health(d)  # (not in the example: PX4 SITL refuses to arm for ~5 s after boot)
    await d.action.arm()
    await d.action.takeoff()
    await d.sleep(2)
    await d.action.land()
    # (the example ends here; the vehicle lands and disarms)
    armed = d.latest(d.telemetry.subscribe_armed())
    await landed.wait(lambda s: s == LandedState.ON_GROUND, 40.0)
    await armed.wait(lambda a: not a, 15.0)
    assert alt.value.relative_altitude_m == pytest.approx(0.0, abs=end_alt)


async def test_example_telemetry_takeoff_and_land():
    """MAVSDK-Python examples/telemetry_takeoff_and_land.py (and the v4 telemetry.py): altitude,
    flight mode and in-air subscriptions, health, arm, takeoff to 10 m, 10 s, land, wait landed."""
    async with mock_drone() as d:
        pos = d.latest(d.telemetry.subscribe_position())
        modes: list = []

        async def flight_modes():
            async for m in d.telemetry.subscribe_flight_mode():
                if not modes or modes[-1] != m:
                    modes.append(m)
        mode_task = asyncio.ensure_future(flight_modes())
        in_air = d.latest(d.telemetry.subscribe_in_air())
        await wait_health(d)
        await d.action.arm()
        await d.action.set_takeoff_altitude(10.0)
        await d.action.takeoff()
        top = 0.0

        async def watch_top():
            nonlocal top
            while True:
                top = max(top, pos.value.relative_altitude_m if pos.value else 0.0)
                await asyncio.sleep(0.02)
        top_task = asyncio.ensure_future(watch_top())
        await d.sleep(10)
        top_task.cancel()
        now = await d.telemetry.position()  # the v4 example's synchronous poll
        # PX4's takeoff trajectory (MPC_TKO_SPEED 1.5 m/s at 0.5 m/s^2 below MPC_LAND_ALT1): not
        # at 10 m after 10 s (PX4 SITL 6.85-7.24 m, the mock 8.6-9.5 m: docs/px4_sitl.md item 38)
        assert 6.0 <= now.relative_altitude_m <= 10.8
        await d.action.land()
        await in_air.wait(lambda a: a is False, 40.0)
        mode_task.cancel()
        assert 6.0 <= top <= 10.8  # toward MIS_TAKEOFF_ALT 10 m, landing after 10 s
        assert modes[:1] == [FlightMode.HOLD] and FlightMode.TAKEOFF in modes and FlightMode.LAND in modes
        assert modes.index(FlightMode.TAKEOFF) < modes.index(FlightMode.LAND)


async def test_example_offboard_attitude():
    """MAVSDK-Python examples/offboard_attitude.py: roll +30 / -30 / 0 deg at 60 % thrust."""
    async with mock_drone() as d:
        out = await example_offboard_attitude(d)
    assert out["offboard"] and out["hold_after_stop"]
    check_rolls(out["roll"])


async def example_offboard_attitude(d: Drone) -> dict:
    """The calls of offboard_attitude.py (as it was when this test was written: the 70 % thrust
    step of today's example is in test_third_party_grpc): the roll at the end of each 2 s."""
    att = d.latest(d.telemetry.subscribe_attitude_euler())
    mode = d.latest(d.telemetry.subscribe_flight_mode())
    await wait_health(d)  # (PX4 SITL refuses to arm for ~5 s after boot)
    await d.action.arm()
    await d.offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.0))
    await d.offboard.start()
    rolls = []
    for target in ATTITUDE_ROLLS:
        await d.offboard.set_attitude(Attitude(target, 0.0, 0.0, 0.6))
        await d.sleep(2)
        rolls.append(att.value.roll_deg)
    out = {"roll": rolls, "offboard": mode.value == FlightMode.OFFBOARD}
    await d.offboard.stop()
    await mode.wait(lambda m: m == FlightMode.HOLD, 5.0)
    out["hold_after_stop"] = True
    await d.action.land()  # (the example's last call)
    return out


#: offboard_attitude.py's roll setpoints (deg, 2 s each at 60 % thrust)
ATTITUDE_ROLLS = (30.0, -30.0, 0.0)


def check_rolls(rolls, want=ATTITUDE_ROLLS, tol: float = 3.0) -> None:
    for got, w in zip(rolls, want, strict=True):
        assert got == pytest.approx(w, abs=tol), rolls


async def fly_offboard_table(d, health, setter, make, table, sample) -> dict:
    """What offboard_position_ned / velocity_ned / velocity_body.py do: ``health(d)``, arm, a
    zero setpoint ``setter(make(0, 0, 0, 0))``, start, then each setpoint of ``table`` ((values,
    wait s), ...) for its wait, stop; ``{"got": [sample() at the end of each wait]}``. The same
    for both clients (``setter``/``make``: the client's call and setpoint type)."""
    await health(d)
    await d.action.arm()
    await setter(make(0.0, 0.0, 0.0, 0.0))
    await d.offboard.start()
    got = []
    for sp, t in table:
        await setter(make(*sp))
        await d.sleep(t)
        got.append(sample())
    await d.offboard.stop()
    return {"got": got}


#: examples/offboard_position_ned.py's setpoints (north, east, down m; yaw deg) and waits (s)
POSITION_NED = (((0.0, 0.0, -5.0, 0.0), 10), ((5.0, 0.0, -5.0, 90.0), 10), ((5.0, 10.0, -5.0, 90.0), 15),
                ((0.0, 10.0, 0.0, 180.0), 10))


@pytest.mark.slow
async def test_example_offboard_position_ned():
    """MAVSDK-Python examples/offboard_position_ned.py: (0,0,-5), (5,0,-5) facing east,
    (5,10,-5), then (0,10,0) facing south; each reached by the end of its wait."""
    async with mock_drone() as d:
        out = await example_offboard_position_ned(d)
    check_offboard_position_ned(out)


async def example_offboard_position_ned(d: Drone) -> dict:
    """The calls of offboard_position_ned.py: each position and yaw at the end of its wait."""
    pv = d.latest(d.telemetry.subscribe_position_velocity_ned())
    att = d.latest(d.telemetry.subscribe_attitude_euler())

    def sample():
        p = pv.value.position
        return p.north_m, p.east_m, p.down_m, yaw_deg(att.value)
    return await fly_offboard_table(d, wait_health, d.offboard.set_position_ned, PositionNedYaw, POSITION_NED, sample)


def check_offboard_position_ned(out: dict, tol: float = 0.35, ground_tol: float = 1.2) -> None:
    """Each airborne setpoint within ``tol`` m and 5 deg of yaw; the last one is on the ground:
    the mock touched down 0.97 m past it (its position loop overshoots a 5 m step while
    descending; PX4's MPC_* acceleration and jerk limits are not modelled: issue 14, point 6)."""
    for (sp, _), g in zip(POSITION_NED, out["got"], strict=True):
        assert math.dist(g[:3], sp[:3]) < (tol if sp[2] < 0.0 else ground_tol), (g, sp)
        if sp[2] < 0.0:
            assert angle_diff(g[3], sp[3]) < 5.0, (g, sp)


#: examples/offboard_velocity_ned.py's setpoints (north, east, down m/s; yaw deg) and waits (s)
VELOCITY_NED = (((0.0, 0.0, -2.0, 0.0), 4), ((2.0, 0.0, 0.0, 90.0), 4), ((-2.0, 0.0, 0.0, 270.0), 4),
                ((0.0, -2.0, 0.0, 90.0), 4), ((0.0, 2.0, 0.0, 90.0), 4), ((0.0, 0.0, 0.0, 180.0), 2),
                ((0.0, 0.0, 1.0, 0.0), 4))


async def test_example_offboard_velocity_ned():
    """MAVSDK-Python examples/offboard_velocity_ned.py: up 2 m/s, north / south / west / east
    2 m/s with yaw, turn south, down 1 m/s."""
    async with mock_drone() as d:
        out = await example_offboard_velocity_ned(d)
    check_offboard_velocity_ned(out)


async def example_offboard_velocity_ned(d: Drone) -> dict:
    """The calls of offboard_velocity_ned.py: each velocity, down position and yaw at the end of
    its wait."""
    pv = d.latest(d.telemetry.subscribe_position_velocity_ned())
    att = d.latest(d.telemetry.subscribe_attitude_euler())
    return await fly_offboard_table(d, wait_health, d.offboard.set_velocity_ned, VelocityNedYaw, VELOCITY_NED,
                                    lambda: velocity_ned_sample(pv.value, att.value))


def velocity_ned_sample(pv, att) -> tuple:
    """(north, east, down m/s, down m, yaw deg) of a PositionVelocityNed and an EulerAngle."""
    v = pv.velocity
    return v.north_m_s, v.east_m_s, v.down_m_s, pv.position.down_m, yaw_deg(att)


def check_offboard_velocity_ned(out: dict, tol: float = 0.3, climb_tol: float = 0.6, steps: int | None = None) -> None:
    """Each velocity within ``tol`` m/s and the yaw within 5 deg at the end of its wait.

    (Before: the mock integrated a velocity setpoint into a position reference, so a stop from
    2 m/s still moved back at 0.47 m/s 2 s later, and -2 m/s overshot to -2.9.) The first climb
    starts on the ground: PX4's smooth takeoff (COM_SPOOLUP_TIME 1 s after the arm, then the
    climb limit ramps from -g / MPC_Z_VEL_P_ACC to MPC_Z_VEL_MAX_UP over MPC_TKO_RAMP_T 3 s)
    still holds it below 2 m/s 4 s later (the mock: -1.61 m/s; test_third_party's
    check_offboard_takeoff compares the ramp with PX4 SITL's): ``climb_tol``. The slower first
    climb (3.4 m) makes the last 4 s down at 1 m/s reach the ground: landed, PX4 idles (no yaw
    control). ``steps``: only the first ones (PX4 SITL: tests/test_px4_examples.py)."""
    for (sp, _), g in list(zip(VELOCITY_NED, out["got"], strict=True))[:steps]:
        want = sp[:3]
        if sp[2] > 0.0 and g[3] > -0.3:
            want = (0.0, 0.0, 0.0)
        assert math.dist(g[:3], want) < (climb_tol if sp == VELOCITY_NED[0][0] else tol), (g, sp)
        if want == sp[:3]:
            assert angle_diff(g[4], sp[3]) < 5.0, (g, sp)


#: examples/offboard_velocity_body.py's setpoints (forward, right, down m/s; yaw rate deg/s), waits
VELOCITY_BODY = (((0.0, 0.0, -1.0, 60.0), 5), ((0.0, 0.0, 0.0, -60.0), 5), ((0.0, 0.0, 0.0, 0.0), 2),
                 ((5.0, 0.0, 0.0, 30.0), 15), ((0.0, 0.0, 0.0, 0.0), 5), ((0.0, -5.0, 0.0, 30.0), 15),
                 ((0.0, 0.0, 0.0, 0.0), 8))


@pytest.mark.slow
async def test_example_offboard_velocity_body():
    """MAVSDK-Python examples/offboard_velocity_body.py: climb turning 60 deg/s, turn back,
    circles forward and sideways at 5 m/s turning 30 deg/s."""
    async with mock_drone() as d:
        out = await example_offboard_velocity_body(d)
    check_offboard_velocity_body(out)


async def example_offboard_velocity_body(d: Drone) -> dict:
    """The calls of offboard_velocity_body.py: horizontal speed, down velocity and yaw rate at
    the end of each wait."""
    pv = d.latest(d.telemetry.subscribe_position_velocity_ned())
    w = d.latest(d.telemetry.subscribe_attitude_angular_velocity_body())
    return await fly_offboard_table(d, wait_health, d.offboard.set_velocity_body, VelocityBodyYawspeed, VELOCITY_BODY,
                                    lambda: velocity_body_sample(pv.value, w.value))


def velocity_body_sample(pv, w) -> tuple:
    """(horizontal speed m/s, down m/s, yaw rate deg/s, down m) of a PositionVelocityNed and an
    AngularVelocityBody."""
    v = pv.velocity
    return math.hypot(v.north_m_s, v.east_m_s), v.down_m_s, math.degrees(w.yaw_rad_s), pv.position.down_m


def check_offboard_velocity_body(out: dict, speed_tol: float = 0.8, yaw_rate_tol: float = 5.0,
                                 steps: int | None = None, climb_tol: float = 0.3) -> None:
    """Speed within ``speed_tol``, down velocity 0.3 m/s, yaw rate ``yaw_rate_tol`` deg/s. Circles:
    the setpoint turns at 30 deg/s in the world frame, which PX4's velocity PID (P_vel 1.8,
    I_vel 0.4) follows with a lag (2.6 m/s^2 of centripetal acceleration): 4.4 m/s seen on the
    mock for 5. ``steps``: only the first ones; ``climb_tol``: the first climb's down velocity
    (it starts on the ground: PX4's smooth takeoff, see :func:`check_offboard_velocity_ned`)."""
    for (sp, _), g in list(zip(VELOCITY_BODY, out["got"], strict=True))[:steps]:
        assert g[0] == pytest.approx(math.hypot(sp[0], sp[1]), abs=speed_tol), (g, sp)
        assert g[1] == pytest.approx(sp[2], abs=climb_tol if sp == VELOCITY_BODY[0][0] else 0.3), (g, sp)
        assert g[2] == pytest.approx(sp[3], abs=yaw_rate_tol), (g, sp)


#: examples/goto.py's target (deg), 193 m from PX4 SITL's (and the mock's) home
GOTO_LAT, GOTO_LON = 47.397606, 8.543060


def goto_offset(p, absolute_altitude: float) -> tuple[float, float]:
    """(horizontal distance m, height error m) of a position from goto.py's target, 20 m above
    the home altitude ``absolute_altitude``."""
    dn = (p.latitude_deg - GOTO_LAT) * 111_195.0
    de = (p.longitude_deg - GOTO_LON) * 111_195.0 * math.cos(math.radians(GOTO_LAT))
    return math.hypot(dn, de), p.absolute_altitude_m - absolute_altitude - 20.0


async def test_example_goto():
    """MAVSDK-Python examples/goto.py: home AMSL altitude, arm, takeoff, 1 s, goto 20 m above
    home at (47.397606, 8.543060), 193 m from the mock's (PX4 SITL's) home."""
    async with mock_drone() as d:
        out = await example_goto(d)
    check_goto(out)


async def example_goto(d: Drone) -> dict:
    """The calls of goto.py, then (the example loops forever) until there: the distance at the
    goto, the offset reached, the modes seen."""
    await wait_health(d)
    home = await d.telemetry.home()
    absolute_altitude = home.absolute_altitude_m
    pos = d.latest(d.telemetry.subscribe_position())
    mode = d.latest(d.telemetry.subscribe_flight_mode())
    await d.action.arm()
    await d.action.takeoff()
    await d.sleep(1)
    await d.action.goto_location(GOTO_LAT, GOTO_LON, absolute_altitude + 20.0, 0)
    start = await pos.wait(lambda p: True, 5.0)
    await mode.wait(lambda m: m == FlightMode.HOLD, 5.0)  # PX4: DO_REPOSITION -> Hold
    # 193 m at MPC_XY_CRUISE 5 m/s: ~45 s of vehicle time
    p = await pos.wait(lambda p: goto_offset(p, absolute_altitude)[0] < 1.0
                       and abs(goto_offset(p, absolute_altitude)[1]) < 0.5, 120.0)
    return {"dist0": goto_offset(start, absolute_altitude)[0], "off": goto_offset(p, absolute_altitude),
            "hold": mode.value == FlightMode.HOLD}


def check_goto(out: dict) -> None:
    assert 185.0 < out["dist0"] < 200.0
    assert out["off"][0] < 1.0 and abs(out["off"][1]) < 0.5
    assert out["hold"]  # DO_REPOSITION: Hold


async def example_version_and_params(d: Drone) -> tuple:
    """The calls of firmware_version.py and all_params.py: (version, int params, float params)."""
    v = await d.info.get_version()
    everything = await d.param.get_all_params()
    return (v, {p.name: p.value for p in everything.int_params},
            {p.name: p.value for p in everything.float_params})


async def test_examples_firmware_version_and_all_params():
    """MAVSDK-Python examples/firmware_version.py and all_params.py (v4: examples/params.py
    get_all): the version the mock reports, and every parameter with PX4's type."""
    async with mock_drone() as d:
        v, ints, floats = await example_version_and_params(d)
        assert (v.flight_sw_major, v.flight_sw_minor, v.flight_sw_patch) == (1, 14, 0)
        store = ParamStore(default_param_defs(load_airframe()))
        assert set(ints) | set(floats) == set(store.names)  # all of them, no _HASH_CHECK
        assert {n for n in store.names if store.mav_type(n) == MAV_PARAM_TYPE_INT32} == set(ints)
        assert ints["SYS_AUTOSTART"] == 10040 and floats["RTL_RETURN_ALT"] == pytest.approx(30.0)
        # the v4 params.py "get": float first, then int
        assert await d.param.get_param_float("MIS_TAKEOFF_ALT") == pytest.approx(2.5)
        assert await d.param.get_param_int("COM_OBL_RC_ACT") == 0


async def example_streams(d: Drone) -> dict:
    """What the telemetry and info examples subscribe to beyond position and attitude (issue
    14, point 7): flight information, scaled pressure, distance sensor, and the set_rate calls
    of rc_status / scaled_imu / raw_imu; returns what came and what each set_rate raised."""
    from mavsdk.asyncio.plugins.telemetry import TelemetryError

    out: dict = {}
    fi = d.latest(d.info.subscribe_flight_information())
    pr = d.latest(d.telemetry.subscribe_scaled_pressure())
    ds = d.latest(d.telemetry.subscribe_distance_sensor())
    out["flight_information"] = await fi.wait(lambda v: True, 15.0)
    out["pressure"] = await pr.wait(lambda v: True, 15.0)
    out["distance"] = await ds.wait(lambda v: True, 15.0)
    for name in ("rc_status", "scaled_imu", "raw_imu"):
        try:
            await getattr(d.telemetry, f"set_rate_{name}")(10.0)
            out[name] = "ok"
        except TelemetryError as exc:
            out[name] = str(exc)
    imu = d.latest(d.telemetry.subscribe_scaled_imu())
    out["scaled_imu"] = (out["scaled_imu"], await imu.wait(lambda v: True, 10.0))
    return out


async def test_example_streams_flight_information_pressure_distance_and_set_rates():
    """Issue 14 (7): info.flight_information never delivered (REQUEST_MESSAGE 264 DENIED),
    scaled_pressure / distance_sensor never came, set_rate_rc_status / scaled_imu were
    answered FAILED. As PX4 SITL: delivered; set_rate accepted for rc_status (and nothing
    comes, no RC) and scaled_imu (which then comes); raw_imu FAILED (not a PX4 stream)."""
    async with mock_drone() as d:
        out = await example_streams(d)
    check_example_streams(out)


def check_example_streams(out: dict) -> None:
    """What genuine PX4 SITL gave the same calls (tests/test_px4_third_party.py)."""
    assert out["flight_information"].time_boot_ms > 0 and out["flight_information"].flight_uid == 0
    assert 940.0 < out["pressure"].absolute_pressure_hpa < 970.0
    assert out["distance"].current_distance_m == pytest.approx(0.0, abs=0.05)
    assert out["distance"].maximum_distance_m == pytest.approx(100.0)
    assert out["rc_status"] == "ok"
    assert out["scaled_imu"][0] == "ok"
    assert out["scaled_imu"][1].acceleration_frd.down_m_s2 == pytest.approx(-9.81, abs=0.2)
    # MAVSDK v4 reports PX4's (and the mock's) MAV_RESULT_FAILED for it as UNKNOWN
    assert out["raw_imu"].startswith("UNKNOWN; origin: set_rate_raw_imu()"), out["raw_imu"]
