"""The joystick flight (tests/_manual_script.py) against genuine PX4 SITL and the mock, compared.

``px4`` tier (tests/_px4.py). The same pymavlink client script flies both in real time: arming
without / with a joystick, Position take-off and climb by the throttle stick, the largest speed
at full forward stick, the stopping distance after release, Altitude's climb rate, Stabilized's
tilt, and what each does when the joystick stops. Tolerances are stated at each assertion.
"""

from __future__ import annotations

import json

from _manual_script import manual_flight

from mock_fcu.testing import running_mock

from _px4 import px4_dir, px4_instance, px4_tier, start_px4  # noqa: F401 (fixtures)


def _both(px4_dir, px4_instance, tmp_path):
    with start_px4(px4_dir, px4_instance, tmp_path, estimator="gps") as px4:
        px = manual_flight(px4.api_port, px4.target_system)
    with running_mock() as mock:
        mk = manual_flight(mock.api_port, 1)
    (tmp_path / "manual.json").write_text(json.dumps({"px4": px, "mock": mk}, indent=1, default=str))
    print(json.dumps({"px4": px, "mock": mk}, indent=1, default=str))
    return px, mk


@px4_tier
def test_joystick_flight_on_px4_sitl_and_the_mock(px4_dir, px4_instance, tmp_path):
    px, mk = _both(px4_dir, px4_instance, tmp_path)
    for k in ("posctl_disarmed_no_stick", "arm_no_stick", "posctl", "arm", "altctl", "stab", "posctl2"):
        assert px[k] == mk[k], k
    for k in ("rc_present_before", "rc_health_before", "rc_present_with", "rc_health_with",
              "rc_channels_with_joystick", "loss_mode", "disarmed_at_end"):
        assert px[k] == mk[k], k
    assert abs(px["climb_rate"] - mk["climb_rate"]) < 0.3  # m/s, both ~MPC_Z_VEL_MAX_UP 3
    assert abs(px["alt_climb_rate"] - mk["alt_climb_rate"]) < 0.3
    assert abs(px["max_speed"] - mk["max_speed"]) < 1.0  # m/s after 8 s full stick
    assert abs(px["stop_distance"] - mk["stop_distance"]) < 0.25 * abs(px["stop_distance"]) + 0.5
    assert abs(px["stab_max_roll_deg"] - mk["stab_max_roll_deg"]) < 4.0  # deg, MPC_MAN_TILT_MAX 35
    assert abs(px["loss_time"] - mk["loss_time"]) < 1.0  # s
