"""FlightRunner without UDP: the real runner over an in-memory transport to the mock's autopilot.

:class:`SimTransport` is a :class:`~offboard.flight.transport.base.Transport` whose vehicle is
:class:`mock_fcu.px4_autopilot.SimulatedPX4` stepped in the runner's own event loop, in lockstep
(one state per 4 ms of vehicle time, the next physics only once the runner has answered it),
with the link's float32 fields, as the mock FCU and the pymavlink link carry them. The runner
(the component under test: sequence, plan, law, log, summary) is the real one; only the wire
is left out. What is asserted: the phase sequence, a completed flight and its log, and the
experiment's metrics equal to :func:`offboard.campaign.inproc.fly_inproc`'s to 1e-6, so the
runner, the in-process engine and (tests/test_campaign_inproc.py) the real stack fly one flight;
an envelope breach ending in ``safety.on_breach`` (land, hold), and an arm the vehicle refuses.
"""

from __future__ import annotations

import asyncio
import math
import struct
import time
from pathlib import Path

import pytest

from mock_fcu.px4_autopilot import PWM_DISARMED_US, SimulatedPX4, pwm_output_us
from mock_fcu.vehicle_fsm import CMD_COMPONENT_ARM_DISARM, CMD_DO_SET_MODE, MavResult
from offboard.campaign.inproc import _mock_airframe, fly_inproc, mock_params
from offboard.flight.config import load_flight
from offboard.flight.runner import FlightRunner, Phase, run_event_loop
from offboard.flight.transport.base import (
    MAV_AUTOPILOT_PX4,
    MAV_SYS_STATUS_PREARM_CHECK,
    CommandRejected,
    Mode,
    StateSample,
    Transport,
    motor_fractions,
    px4_mode_name,
)

from _shared import shipped_flight

_F3, _F4 = struct.Struct("<3f"), struct.Struct("<4f")


def _f32(st: struct.Struct, x):
    return st.unpack(st.pack(*x))


class SimTransport(Transport):
    """An in-memory link to :class:`SimulatedPX4` (see the module docstring)."""

    name = "sim"
    #: wall seconds a state waits for the runner's answer before the physics goes on (the
    #: runner answers every state while it streams setpoints; after an abort it sends none)
    answer_timeout = 0.05

    def __init__(self, config):
        super().__init__("sim://inproc")
        af = _mock_airframe(config)
        self.sim = SimulatedPX4(af, mock_params(config, af), seed=int(config.mock.seed))
        self._task = None
        self._answered = None
        self._seq = 0
        self._last_hb = -math.inf

    async def connect(self, timeout: float) -> None:
        self._answered = asyncio.Event()
        self._status(time.monotonic())
        self._task = asyncio.ensure_future(self._run())

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()

    async def request_streams(self, rates_hz):
        self.stream_report.update({n: "ACCEPTED" for n in rates_hz})
        return {n: True for n in rates_hz}

    def _status(self, now: float) -> None:
        sim, st = self.sim, self.status
        base, custom, system_status = sim.commander.heartbeat()
        if sim.t - self._last_hb >= 1.0 - 1e-9:  # 1 Hz HEARTBEAT in vehicle time
            self._last_hb = sim.t
            st.heartbeats += 1
        st.heartbeat_time = now
        st.autopilot = MAV_AUTOPILOT_PX4
        st.armed = sim.armed
        st.custom_mode = custom
        st.mode = px4_mode_name(custom)
        st.system_status = system_status
        st.sys_status_time = now
        st.sensors_health = MAV_SYS_STATUS_PREARM_CHECK
        st.landed_state = sim.landed_state()
        st.extended_time = now

    async def _run(self) -> None:
        sim = self.sim
        while True:
            for _ in range(4):
                sim.step()
            snap = sim.snapshot()
            now = time.monotonic()
            self._status(now)
            self.status.motors = motor_fractions([float(pwm_output_us(f)) if snap.armed else float(PWM_DISARMED_US)
                                                  for f in snap.rotor_frac])
            ms = sim.time_boot_ms
            self._seq += 1
            s = StateSample(ms, ms * 1e-3, _f32(_F3, snap.p), _f32(_F3, snap.v), _f32(_F4, snap.q),
                            _f32(_F3, snap.w), time.perf_counter(), self._seq, "ATTITUDE_QUATERNION")
            self._state = s
            self.stats.states += 1
            self._answered.clear()
            cb = self._on_state
            if cb is not None:
                cb(s)
            # lockstep: the next physics once the runner has answered (or 50 ms without an answer)
            try:
                await asyncio.wait_for(self._answered.wait(), self.answer_timeout)
            except asyncio.TimeoutError:
                pass

    def send_rate_setpoint(self, w_v, thrust, stamp_ms) -> None:
        r = _f32(_F4, (float(w_v[0]), float(w_v[1]), float(w_v[2]), float(thrust)))
        self.sim.offboard_body_rate(r[:3], r[3])
        self.stats.tx_setpoints += 1
        self._answered.set()

    def send_torque_setpoint(self, torque, thrust, stamp_ms) -> None:
        self.sim.offboard_actuator(_f32(_F4, (*(float(x) for x in torque), float(thrust))))
        self.stats.tx_setpoints += 1
        self._answered.set()

    def _command(self, what: str, command: int, params: tuple) -> None:
        r = self.sim.command(command, params)
        self.command_answers += 1  # every command is answered at once
        self._status(time.monotonic())
        if r != MavResult.ACCEPTED:
            raise CommandRejected(what, int(r))

    async def arm(self, force: bool = False) -> None:
        self._command("arm", CMD_COMPONENT_ARM_DISARM, (1.0, 21196.0 if force else 0.0, 0, 0, 0, 0, 0))

    async def disarm(self, force: bool = False) -> None:
        self._command("disarm", CMD_COMPONENT_ARM_DISARM, (0.0, 21196.0 if force else 0.0, 0, 0, 0, 0, 0))

    async def set_mode(self, mode: Mode) -> None:
        self._command(f"set mode {mode.name}", CMD_DO_SET_MODE, (1.0, float(mode.main), float(mode.sub), 0, 0, 0, 0))


def _short_yaw30(folder: Path) -> Path:
    path = shipped_flight("yaw30", folder, "yaw30sim")
    text = path.read_text(encoding="utf-8")
    path.write_text(text.replace("duration = 10.0", "duration = 3.0").replace("settle_time = 2.0", "settle_time = 1.0"),
                    encoding="utf-8")
    return path


def test_runner_flies_a_flight_without_udp_and_matches_the_inproc_engine(tmp_path):
    cfg = load_flight(_short_yaw30(tmp_path), {"lockstep": True})
    tr = SimTransport(cfg)
    runner = FlightRunner(cfg, tr, log_root=tmp_path / "logs", mock=True, status_file=None, handle_signals=False,
                          connect_timeout=2.0)
    res = run_event_loop(runner.run())
    assert res.status == "completed", res.events[-5:]
    assert res.exit_code == 0
    # the sequence, in order, each phase once
    order = [Phase.PREFLIGHT, Phase.PRESTREAM, Phase.ARM, Phase.OFFBOARD, Phase.TAKEOFF, Phase.SETTLE,
             Phase.EXPERIMENT, Phase.LAND, Phase.LANDED, Phase.DISARMED]
    seen = [state for _, state, _ in res.events if state in {p.value for p in order}]
    assert seen == [p.value for p in order]
    assert not tr.sim.armed
    s = res.summary
    assert s["experiment"]["rows"] == 750 and s["start"]["settled"] is True
    # the same flight in one process: the metrics of the experiment to 1e-6
    got = fly_inproc(cfg)
    for k in ("yaw_overshoot_pct", "max_abs_x_cm", "max_abs_y_cm", "max_abs_z_cm", "pos_err_mean_cm",
              "pos_err_rms_cm", "pos_err_max_cm", "rotor_saturation_time_s", "max_rotor_thrust_pct"):
        assert abs(got[k] - s[k]) <= 1e-6, (k, got[k], s[k])
    assert len(got["position_steps"]) == len(s["position_steps"]) == 1
    for a, b in zip(got["position_steps"], s["position_steps"]):
        assert a["err_end_cm"] > 0.0
        for k in ("err_after_cm", "err_end_cm", "settled_after_s"):  # None: past the end / not settled
            assert (a[k] is None and b[k] is None) or abs(a[k] - b[k]) <= 1e-6, (k, a[k], b[k])
    assert got["yaw_overshoot_pct"] > 0.5
    assert (Path(res.run_dir) / "timeseries.csv").is_file()


def _fly(cfg, tr, tmp_path):
    runner = FlightRunner(cfg, tr, log_root=tmp_path / "logs", mock=True, status_file=None, handle_signals=False,
                          connect_timeout=2.0)
    return run_event_loop(runner.run())


@pytest.mark.parametrize("action, mode", [("land", "LAND"), ("hold", "HOLD")])
def test_a_breach_stops_the_setpoints_and_commands_the_flight_files_action(tmp_path, action, mode):
    """safety.max_rate_deg_s = 20 is breached by the yaw step: the runner stops its setpoints in
    the state that breached, commands safety.on_breach (AUTO.LAND or AUTO.LOITER) and ends
    aborted (exit code 1); LAND is flown down to the vehicle's disarm."""
    path = _short_yaw30(tmp_path)
    text = path.read_text(encoding="utf-8").replace('on_breach = "land"', f'on_breach = "{action}"')
    path.write_text(text.replace("max_rate_deg_s = 900.0", "max_rate_deg_s = 20.0"), encoding="utf-8")
    cfg = load_flight(path, {"lockstep": True})
    tr = SimTransport(cfg)
    tr.answer_timeout = 0.001  # no setpoints after the abort: the vehicle lands at its own pace
    res = _fly(cfg, tr, tmp_path)
    assert res.status.startswith("aborted: body rate ") and "exceeds safety.max_rate_deg_s = 20" in res.status
    assert res.exit_code == 1
    states = [state for _, state, _ in res.events]
    assert "EXPERIMENT" in states and f"ABORT_{mode}" in states and "LANDED" not in states
    assert any(state == "COMMAND" and msg.startswith(f"{mode} accepted") for _, state, msg in res.events)
    assert ("ABORTED", f"vehicle in {mode}") in [(state, msg) for _, state, msg in res.events]  # the heartbeat said so
    # LAND ends disarmed on the ground (the runner waits for it), HOLD hovers
    assert tr.sim.armed is (action == "hold") and (states[-1] == "DISARMED") is (action == "land")
    assert res.summary["status"] == res.status


class _ArmRefused(SimTransport):
    async def arm(self, force: bool = False) -> None:
        self.arm_tries = getattr(self, "arm_tries", 0) + 1
        raise CommandRejected("arm", int(MavResult.FAILED))


def test_a_refused_arm_is_an_error_before_flying(tmp_path):
    cfg = load_flight(_short_yaw30(tmp_path), {"lockstep": True})
    tr = _ArmRefused(cfg)
    res = _fly(cfg, tr, tmp_path)
    assert res.status == "error: arm rejected by the vehicle: FAILED" and res.exit_code == 2
    states = [state for _, state, _ in res.events]
    assert "ARM" in states and not {"OFFBOARD", "TAKEOFF", "EXPERIMENT"} & set(states)
    assert not tr.sim.armed and tr.stats.tx_setpoints > 0  # idle setpoints streamed before the arm
