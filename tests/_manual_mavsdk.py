"""MAVSDK v4's ManualControl plugin (its upstream manual_control example's calls, in order)
against an autopilot that sends to ``port``: used by tests/test_mock_manual.py (the mock) and
tests/test_px4_manual.py (PX4 SITL). Returns what it saw (rc_status, modes, speeds)."""

from __future__ import annotations

import asyncio
import time

from mavsdk.asyncio.plugins.manual_control import ManualControlAsync
from test_third_party_mavsdk import drone_at, wait_health


async def mavsdk_manual_flight(port: int) -> dict:
    out: dict = {}
    async with drone_at(port) as d:
        mc = ManualControlAsync(d.system)
        rc = d.latest(d.telemetry.subscribe_rc_status())
        mode = d.latest(d.telemetry.subscribe_flight_mode())
        vel = d.latest(d.telemetry.subscribe_velocity_ned())
        pos = d.latest(d.telemetry.subscribe_position_velocity_ned())
        await wait_health(d)
        await asyncio.sleep(2.0)
        out["rc_before"] = None if rc.value is None else (rc.value.was_available_once, rc.value.is_available)
        # the example: a first input, arm, take off, then inputs and start_position_control
        for _ in range(10):
            await mc.set_manual_control_input(0.0, 0.0, 0.5, 0.0)
            await asyncio.sleep(0.05)
        await d.action.arm()
        await d.action.set_takeoff_altitude(8.0)
        await d.action.takeoff()
        t0 = time.monotonic()
        while time.monotonic() - t0 < 10.0:
            await mc.set_manual_control_input(0.0, 0.0, 0.5, 0.0)
            await asyncio.sleep(0.05)
        out["rc_with"] = (rc.value.was_available_once, rc.value.is_available)
        out["alt_after_takeoff"] = -pos.value.position.down_m
        await mc.start_position_control()
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.5:  # the mode as the 1 Hz HEARTBEAT reports it
            await mc.set_manual_control_input(0.0, 0.0, 0.5, 0.0)
            await asyncio.sleep(0.05)
        out["mode"] = getattr(mode.value, "name", str(mode.value))
        vmax = 0.0
        t0 = time.monotonic()
        while time.monotonic() - t0 < 6.0:
            await mc.set_manual_control_input(1.0, 0.0, 0.5, 0.0)  # x: forward
            await asyncio.sleep(0.05)
            vmax = max(vmax, vel.value.north_m_s)
        out["max_north_speed_6s"] = vmax
        t0 = time.monotonic()
        while time.monotonic() - t0 < 6.0:
            await mc.set_manual_control_input(0.0, 0.0, 0.5, 0.0)
            await asyncio.sleep(0.05)
        out["north_speed_after_release"] = vel.value.north_m_s
        await d.action.land()
        t0 = time.monotonic()
        while time.monotonic() - t0 < 30.0 and await d.telemetry.armed():
            await mc.set_manual_control_input(0.0, 0.0, 0.5, 0.0)  # the joystick stays connected
            await asyncio.sleep(0.05)
        out["disarmed_at_end"] = not await d.telemetry.armed()
    return out
