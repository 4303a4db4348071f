"""The flight client against what genuine PX4 SITL (SIH) does (issue 13, engineer P2).

Normal tier (no PX4): the rules the client now follows, from what PX4 SITL was seen to send
(PX4 main 02e73e3b, SIH quadx):

- SYS_STATUS: enabled 0x0201402F, health 0x1320D03F: the RC receiver bit 0x10000 enabled and
  unhealthy (no RC), the prearm bit 0x10000000 set in health (only there) when PX4's own arming
  checks pass (src/modules/mavlink/streams/SYS_STATUS.hpp). PX4 arms such a vehicle: the client
  follows PX4's verdict (``safety.sensor_check = "auto"``), our stricter rule is ``"all"``.
- ACTUATOR_OUTPUT_STATUS / SERVO_OUTPUT_RAW carry PWM: 900 disarmed, 1000-2000 armed (PWMSim.hpp),
  not fractions: 1500 was read as 150000 % of T_max.
- AUTOPILOT_VERSION: flight_sw_version 0x000000ff (0.0.0: a build without a git tag),
  capabilities 0xE8FF: no SET_ACTUATOR_TARGET (1024): torque mode is refused before arming.
  The mock announces the capability (it takes torque setpoints) and so still flies torque mode.

``px4`` tier (tests/_px4.py): the same against PX4 SITL itself.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from mock_fcu.testing import start_mock
from offboard.flight.config import FlightFileError, flight_from_dict
from offboard.flight.transport import make_transport
from offboard.flight.transport.base import (
    CAP_SET_ACTUATOR_TARGET,
    MAV_AUTOPILOT_PX4,
    VehicleStatus,
    motor_fractions,
    torque_support,
)

from _px4 import px4_dir, px4_instance, px4_tier  # noqa: F401 (fixtures)
from _shared import fly_mock_args, hover_flight

REPO = Path(__file__).resolve().parents[1]
OFFBOARD = [sys.executable, "-m", "offboard"]

# what PX4 SITL (main 02e73e3b, SIH quadx, no RC) sent, disarmed, ready to arm
PX4_SITL_ENABLED = 33636399    # 0x0201402F
PX4_SITL_HEALTH = 320915519    # 0x1320D03F
PX4_SITL_CAPS = 59647          # 0xE8FF
PX4_SITL_VERSION = 0x000000FF  # 0.0.0, release type


def _ver(major, minor, patch, kind=0xFF):
    return (major << 24) | (minor << 16) | (patch << 8) | kind


# ------------------------------------------------------------------ rotor outputs
def test_pwm_outputs_are_fractions_of_t_max():
    """PX4 SITL's ACTUATOR_OUTPUT_STATUS: 900 us disarmed, 1000-2000 armed -> 0..1 (SIH's thrust
    is T_MAX (pwm - 1000) / 1000). Failed before: 1500 was 1500.0 (150000 %)."""
    assert motor_fractions((900.0, 1000.0, 1500.0, 2000.0)) == (0.0, 0.0, 0.5, 1.0)
    assert motor_fractions((1250.0, 1750.0, 2100.0, 1000.0)) == (0.25, 0.75, 1.0, 0.0)
    # fractions (the mock) as they are
    assert motor_fractions((0.0, 0.25, 0.5, 1.0)) == (0.0, 0.25, 0.5, 1.0)


# ------------------------------------------------------------------ torque support
def test_torque_support_rule():
    # PX4 SITL main as seen: version 0.0.0, no capability -> refused, with the reason
    ok, why = torque_support(MAV_AUTOPILOT_PX4, PX4_SITL_VERSION, PX4_SITL_CAPS)
    assert ok is False and "1.14" in why and "0xe8ff" in why
    # a tagged PX4 >= 1.14
    ok, why = torque_support(MAV_AUTOPILOT_PX4, _ver(1, 16, 0), PX4_SITL_CAPS)
    assert ok is False and "PX4 1.16.0" in why
    # PX4 1.13 (takes SET_ACTUATOR_CONTROL_TARGET; it announced the capability too)
    assert torque_support(MAV_AUTOPILOT_PX4, _ver(1, 13, 3), PX4_SITL_CAPS & ~CAP_SET_ACTUATOR_TARGET)[0] is True
    assert torque_support(MAV_AUTOPILOT_PX4, PX4_SITL_VERSION, PX4_SITL_CAPS | CAP_SET_ACTUATOR_TARGET)[0] is True
    # no AUTOPILOT_VERSION at all: unknown (PX4's reaction will tell)
    assert torque_support(MAV_AUTOPILOT_PX4, None, None)[0] is None


@pytest.mark.parametrize("transport", ["pymavlink", "mavsdk"])
async def test_mock_announces_torque_setpoints(transport):
    """Both links read AUTOPILOT_VERSION and the HEARTBEAT's autopilot; the mock is a PX4
    (autopilot 12) that announces SET_ACTUATOR_TARGET, so torque mode still flies on it."""
    mock = start_mock(*fly_mock_args())
    tr = make_transport(transport, f"udpin://127.0.0.1:{mock.api_port}")
    try:
        await tr.connect(15.0)
        assert await tr.request_autopilot_version(5.0)
        st = tr.status
        assert st.autopilot == MAV_AUTOPILOT_PX4
        assert st.capabilities & CAP_SET_ACTUATOR_TARGET
        assert torque_support(st.autopilot, st.flight_sw_version, st.capabilities)[0] is True
    finally:
        await tr.close()
        mock.stop()


# ------------------------------------------------------------------ health rule
def test_px4_sitl_sys_status_prearm_verdict():
    """PX4 SITL's SYS_STATUS: the RC bit is unhealthy (our stricter rule fails: the issue's
    ``unhealthy 0x10000``), PX4's own verdict (the prearm bit) says it can arm."""
    st = VehicleStatus(sys_status_time=1.0, autopilot=MAV_AUTOPILOT_PX4,
                       sensors_enabled=PX4_SITL_ENABLED, sensors_health=PX4_SITL_HEALTH)
    assert st.unhealthy_bits() == 0x10000 and not st.health_ok
    assert st.prearm_reported and st.prearm_ok
    st.sensors_health &= ~0x10000000  # PX4 refuses now (e.g. "heading estimate not stable")
    assert st.prearm_reported and not st.prearm_ok
    # a non-PX4 vehicle without the bit: no verdict of its own, our rule applies
    other = VehicleStatus(sys_status_time=1.0, autopilot=3, sensors_enabled=1, sensors_health=1)
    assert not other.prearm_reported and other.health_ok


def _hover(**safety):
    data = {"flight": {"name": "h", "duration": 1.0}, "trajectory": {"kind": "hover", "start": [0.0, 0.0, -1.0]},
            "control": {"law": "hierarchical", "command_filter": {"omega_n": 30.0},
                        "hierarchical": {"K_r": [3.0, 3.1, 17.0]}}, "safety": safety}
    return flight_from_dict(data)


def test_sensor_check_key():
    assert _hover().safety.sensor_check == "auto"
    assert _hover(sensor_check="all").safety.sensor_check == "all"
    assert _hover(sensor_check="off").to_dict()["safety"]["sensor_check"] == "off"
    with pytest.raises(FlightFileError, match="sensor_check"):
        _hover(sensor_check="strict")


def _fly(flight: Path, logs: Path, *args: str, timeout: float = 240.0):
    p = subprocess.run([*OFFBOARD, "fly", str(flight), "--logs", str(logs), *args], cwd=REPO,
                       capture_output=True, text=True, timeout=timeout)
    return p.returncode, p.stdout, p.stderr


def _with_safety(path: Path, line: str) -> Path:
    text = path.read_text().replace("[safety]\n", f"[safety]\n{line}\n")
    path.write_text(text)
    return path


@pytest.mark.slow
def test_arming_refused_by_the_vehicle_says_its_reason(tmp_path):
    """The mock as a PX4 whose gyro check fails (SIM_FAIL_ARM = 1): the client no longer refuses
    by its own rule ("vehicle not healthy ... 0x1" before), it waits for the vehicle's verdict,
    tries the arm, and the error carries the vehicle's COMMAND_ACK and STATUSTEXT reason."""
    flight = hover_flight(tmp_path, "armfail", 2.0)
    mock = start_mock(*fly_mock_args("--param", "SIM_FAIL_ARM=1"))
    try:
        rc, out, err = _fly(flight, tmp_path / "logs", "--url", f"udpin://127.0.0.1:{mock.api_port}")
    finally:
        mock.stop()
    assert rc == 2, err
    line = [ln for ln in err.splitlines() if ln.startswith("offboard fly: error:")][-1]
    assert "arm rejected by the vehicle" in line, line
    assert "prearm bit clear" in out + err
    assert "vehicle not healthy" not in line


@pytest.mark.slow
def test_sensor_check_all_is_our_named_rule(tmp_path):
    """``safety.sensor_check = "all"``: our stricter rule, named in the error, before arming."""
    flight = _with_safety(hover_flight(tmp_path, "strict", 2.0), 'sensor_check = "all"')
    mock = start_mock(*fly_mock_args("--param", "SIM_FAIL_ARM=1"))
    try:
        rc, out, err = _fly(flight, tmp_path / "logs", "--url", f"udpin://127.0.0.1:{mock.api_port}")
    finally:
        mock.stop()
    assert rc == 2, err
    line = [ln for ln in err.splitlines() if ln.startswith("offboard fly: error:")][-1]
    bits = int(re.search(r"unhealthy 0x([0-9a-f]+) ", line).group(1), 16)
    assert bits & 1, line  # the gyro
    assert 'safety.sensor_check = "all"' in line and '"off" skips it' in line


# ------------------------------------------------------------------ px4 tier
def _run_dir(out: str) -> Path:
    return Path(out.strip().splitlines()[-1])


@px4_tier
@pytest.mark.slow
@pytest.mark.parametrize("transport", ["pymavlink", "mavsdk"])
def test_px4_hover_completes_with_rotor_fractions_and_quick_landing(tmp_path, px4_dir, px4_instance, transport):
    """A hover on PX4 SITL: arms despite the RC bit (PX4's verdict), rotor outputs 0..1 (PWM
    normalised), lands and disarms within 20 s of the end of the experiment (50 s before)."""
    flight = hover_flight(tmp_path, f"px4hover_{transport}", 5.0)
    rc, out, err = _fly(flight, tmp_path / "logs", "--px4-sitl", str(px4_dir), "--px4-instance",
                        str(px4_instance), "--transport", transport, timeout=300)
    assert rc == 0, err[-3000:]
    run = _run_dir(out)
    summary = json.loads((run / "summary.json").read_text())
    ev = (run / "events.log").read_text()
    assert "not required, the vehicle decides" in ev or "prearm checks pass" in ev
    import csv
    rows = list(csv.DictReader(open(run / "timeseries.csv")))
    flying = [r for r in rows if r["phase"] in ("SETTLE", "EXPERIMENT")]
    m = [float(r[f"motor{i}"]) for r in flying for i in range(1, 5) if r[f"motor{i}"] not in ("", "nan")]
    assert m and 0.0 <= min(m) and max(m) <= 1.0 and 0.2 < sum(m) / len(m) < 0.8
    t_land = next(float(r["t"]) for r in rows if r["phase"] == "LAND")
    t_end = float(rows[-1]["t"])
    assert t_end - t_land < 20.0, (t_land, t_end)
    # the summary's rotor figures are fractions of T_max (the issue: "peak 200000.0 %")
    assert 0.0 < summary["max_rotor_thrust_pct"] <= 100.0, summary
    assert summary["rotor_saturation_time_s"] < 1.0, summary


@px4_tier
@pytest.mark.slow
def test_px4_refuses_torque_mode_before_arming(tmp_path, px4_dir, px4_instance):
    flight = hover_flight(tmp_path, "px4torque", 2.0)
    flight.write_text(flight.read_text().replace('law = "hierarchical"',
                                                 'law = "hierarchical"\nsetpoint_mode = "torque"'))
    rc, out, err = _fly(flight, tmp_path / "logs", "--px4-sitl", str(px4_dir), "--px4-instance",
                        str(px4_instance), timeout=200)
    assert rc == 2, err[-3000:]
    line = [ln for ln in err.splitlines() if ln.startswith("offboard fly: error:")][-1]
    assert "torque mode refused" in line and "SET_ACTUATOR" in line
    assert "ARMED" not in (_run_dir(out) / "events.log").read_text()


# ------------------------------------------------------------------ landing with a wrong height
class _HeightLiar:
    """A relay that makes the mock look like PX4 SITL on the ground after a flight: once the
    vehicle is armed and low (true z > -0.25 m) its LOCAL_POSITION_NED says ``bias`` m higher
    than it is, and its land detector never says ON_GROUND (EXTENDED_SYS_STATE IN_AIR)."""

    def __new__(cls, client_port: int, bias: float, from_start: bool = False, hide_ground: bool = True):
        from pymavlink.dialects.v20 import common as mavlink2

        from offboard.link.netem import Faults, Relay

        class Liar(Relay):
            def _on_datagram(self, side, data, addr):
                if side == "vehicle":
                    data = self._lie(data)
                super()._on_datagram(side, data, addr)

            def _lie(self, data: bytes) -> bytes:
                parser = mavlink2.MAVLink(None)
                parser.robust_parsing = True
                try:
                    msgs = parser.parse_buffer(data) or []
                except Exception:
                    return data
                for m in msgs:
                    if m.get_msgId() == 0 and m.get_srcComponent() == 1:
                        self.armed_once |= bool(m.base_mode & 128)
                if not msgs or not any(m.get_msgId() in (32, 245) for m in msgs):
                    return data
                out = b""
                for m in msgs:
                    mid = m.get_msgId()
                    if mid == 32 and (self.armed_once or from_start) and m.z > -0.25:
                        m.z -= bias
                        self.lied += 1
                    elif mid == 245 and hide_ground and self.armed_once and m.landed_state == 1:
                        m.landed_state = 2
                    else:
                        out += m.get_msgbuf()
                        continue
                    enc = mavlink2.MAVLink(None, srcSystem=m.get_srcSystem(), srcComponent=m.get_srcComponent())
                    enc.seq = m.get_seq()
                    out += m.pack(enc)
                return out

        r = Liar(client=("127.0.0.1", client_port), down=Faults(), up=Faults(), seed=1)
        r.armed_once = False
        r.lied = 0
        return r


def _fly_behind_height_liar(tmp_path, name: str, offset: float, **liar):
    """A 2 s hover flight ``name`` on the mock seen through :class:`_HeightLiar` (``offset`` m,
    ``liar`` its options); returns ``(relay, rc, stdout, stderr)`` with the mock and relay stopped."""
    from mock_fcu.testing import free_udp_port

    port = free_udp_port()
    relay = _HeightLiar(port, offset, **liar)
    relay.start_thread()
    mock = start_mock(*fly_mock_args(), api_port=relay.vehicle_side_port)
    flight = hover_flight(tmp_path, name, 2.0)
    try:
        rc, out, err = _fly(flight, tmp_path / "logs", "--url", f"udpin://127.0.0.1:{port}", timeout=150)
    finally:
        mock.stop()
        relay.close()
    return relay, rc, out, err


@pytest.mark.slow
def test_landing_ends_when_the_height_estimate_is_off_and_no_land_detector(tmp_path):
    """PX4 SITL seen: on the ground after a flight EKF2 said 0.3 m below to 1.8 m above the
    take-off height and PX4's land detector said "in air": the landing never ended (aborted by
    SIGTERM after 110 s) or breached the geofence. The pressed-down rule ends it: low thrust, no
    vertical motion for 1 s (the flight hung in LAND before)."""
    relay, rc, out, err = _fly_behind_height_liar(tmp_path, "liar", 0.6)
    assert rc == 0, err[-2000:]
    assert relay.lied > 50
    ev = (_run_dir(out) / "events.log").read_text()
    assert "pressed down" in ev, ev[-1500:]
    import csv
    rows = list(csv.DictReader(open(_run_dir(out) / "timeseries.csv")))
    t_land = next(float(r["t"]) for r in rows if r["phase"] == "LAND")
    t_landed = next(float(r["t"]) for r in rows if r["phase"] == "LANDED")
    assert t_landed - t_land < 8.0, (t_land, t_landed)  # 1 m at 1 m/s, 0.3 m more at 0.25, 1 s pressed


@pytest.mark.slow
def test_take_off_and_landing_with_a_height_estimate_below_the_ground(tmp_path):
    """PX4 SITL seen just after start-up: EKF2 put the vehicle resting on the ground 0.55 m below
    the local origin, outside the geofence's lower face (z <= 0.5): the take-off was aborted at
    once ("z = 0.55 m outside the geofence"). In TAKEOFF and our descent the ground bounds the
    box from below, so the flight completes."""
    relay, rc, out, err = _fly_behind_height_liar(tmp_path, "below", -0.55, from_start=True, hide_ground=False)
    assert relay.lied > 50
    assert rc == 0, err[-2000:]
    ev = (_run_dir(out) / "events.log").read_text()
    assert "geofence" not in ev and "ABORT" not in ev, ev[-1500:]
