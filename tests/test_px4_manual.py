"""The joystick and RC-override flights (tests/_manual_script.py) against genuine PX4 SITL and
the mock, compared.

``px4`` tier (tests/_px4.py). The same pymavlink client scripts fly both in real time (PX4 SITL
SIH with its GPS estimator, as the mock has a global position): arming without / with a
joystick, Position take-off and climb by the throttle stick, the largest speed at full forward
stick, the stopping distance after release, Altitude's climb rate, Stabilized's tilt, what each
does when the joystick stops; RC_CHANNELS_OVERRIDE with PX4 SITL's COM_RC_IN_MODE 1 and with
COM_RC_IN_MODE 0 and an RC mapping. Tolerances (stated at each assertion) cover the spread of
repeated PX4 runs and the mock's documented differences (docs/px4_sitl.md).
"""

from __future__ import annotations

import asyncio
import json

from _manual_mavsdk import mavsdk_manual_flight
from _manual_script import manual_flight, rc_override_flight

from mock_fcu.testing import free_udp_port, running_mock

from _px4 import px4_dir, px4_instance, px4_tier, start_px4  # noqa: F401 (fixtures)


def _run(script, px4_dir, px4_instance, tmp_path, name):
    with start_px4(px4_dir, px4_instance, tmp_path, estimator="gps") as px4:
        px = script(px4.api_port, px4.target_system)
    with running_mock() as mock:
        mk = script(mock.api_port, 1)
    both = json.dumps({"px4": px, "mock": mk}, indent=1, default=str)
    (tmp_path / f"{name}.json").write_text(both)
    print(both)
    return px, mk


def _modes(r):
    return [tuple(m) for _, m in r["loss_modes"]]


@px4_tier
def test_joystick_flight_on_px4_sitl_and_the_mock(px4_dir, px4_instance, tmp_path):
    px, mk = _run(manual_flight, px4_dir, px4_instance, tmp_path, "joystick")
    for k in ("posctl_disarmed_no_stick", "arm_no_stick", "posctl", "arm", "altctl", "stab", "posctl2",
              "rc_present_before", "rc_health_before", "rc_present_with", "rc_health_with",
              "rc_channels_with_joystick", "disarmed_at_end"):
        assert px[k] == mk[k], k
    strip = [t.rstrip("\t") for t in px["loss_texts"][:2]]
    assert strip == mk["loss_texts"][:2] == ["Failsafe activated: entering Hold for 5 seconds", "Failsafe activated"]
    assert _modes(px)[1:] == _modes(mk)[1:] == [(4, 3), (4, 5)]  # Hold, then Return
    # seen: PX4 1.42 / mock 1.34 m/s (MPC_TKO_SPEED below MPC_LAND_ALT2)
    assert abs(px["climb_rate"] - mk["climb_rate"]) < 0.3
    # seen: PX4 2.07-2.15 / mock 2.27 m/s (the ground slowdown between MPC_LAND_ALT2 and ALT1)
    assert abs(px["alt_climb_rate"] - mk["alt_climb_rate"]) < 0.4
    # seen: PX4 9.34-9.35 / mock 8.81 m/s after 8 s (the mock's vehicle lags its setpoint 1 m/s)
    assert abs(px["max_speed"] - mk["max_speed"]) < 1.0
    # seen: PX4 14.4-15.7 / mock 14.4-14.5 m, both 4.4-4.6 s to below 0.2 m/s
    assert abs(px["stop_distance"] - mk["stop_distance"]) < 0.25 * px["stop_distance"] + 0.5
    assert abs(px["stop_time"] - mk["stop_time"]) < 1.0
    # seen: PX4 34.96-35.13 / mock 35.86 deg (MPC_MAN_TILT_MAX 35)
    assert abs(px["stab_max_roll_deg"] - mk["stab_max_roll_deg"]) < 2.0
    # the first failsafe text after the last MANUAL_CONTROL: PX4 0.63 / mock 0.47 s (COM_RC_LOSS_T 0.5)
    assert abs(px["loss_text_time"] - mk["loss_text_time"]) < 0.5
    hold_px = px["loss_modes"][2][0] - px["loss_modes"][1][0]
    hold_mk = mk["loss_modes"][2][0] - mk["loss_modes"][1][0]
    assert abs(hold_px - hold_mk) < 1.2  # COM_FAIL_ACT_T 5 s, by the 1 Hz HEARTBEAT


@px4_tier
def test_rc_override_on_px4_sitl_and_the_mock(px4_dir, px4_instance, tmp_path):
    px, mk = _run(rc_override_flight, px4_dir, px4_instance, tmp_path, "rc_override")
    for k in ("rc_present_mode1", "posctl_mode1", "arm_mode1", "rc_present_mode0", "rc_health_mode0",
              "posctl_mode0", "arm_mode0", "disarmed_at_end"):
        assert px[k] == mk[k], k
    assert px["rc_channels_per_s_mode1"] > 12 and mk["rc_channels_per_s_mode1"] > 12  # one per override
    assert abs(px["rc_climb_rate"] - mk["rc_climb_rate"]) < 0.3  # seen: PX4 1.30 / mock 1.34 m/s


@px4_tier
def test_mavsdk_manual_control_on_px4_sitl_and_the_mock(px4_dir, px4_instance, tmp_path):
    with start_px4(px4_dir, px4_instance, tmp_path, estimator="gps") as px4:
        px = asyncio.run(mavsdk_manual_flight(px4.api_port))
    port = free_udp_port()
    with running_mock(api_port=port):
        mk = asyncio.run(mavsdk_manual_flight(port))
    print(json.dumps({"px4": px, "mock": mk}, default=str))
    for k in ("rc_before", "rc_with", "mode", "disarmed_at_end"):
        assert px[k] == mk[k], k
    assert abs(px["max_north_speed_6s"] - mk["max_north_speed_6s"]) < 1.5  # seen: PX4 8.98 / mock 7.9-8.4
