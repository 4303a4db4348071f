"""The mock's model of PX4's yaw torque low-pass (``MC_YAW_TQ_CUTOFF``, docs/px4_sitl.md items 14, 28).

PX4's ``MulticopterRateControl`` (src/modules/mc_rate_control/MulticopterRateControl.cpp)
filters the rate controller's yaw torque, after the PID (its integrator and anti-windup) and
before the allocation: ``torque_setpoint(2) = _output_lpf_yaw.update(torque_setpoint(2), dt)``,
an ``AlphaFilter`` (src/lib/mathlib/math/filter/AlphaFilter.hpp) with time constant
``1 / (2 pi MC_YAW_TQ_CUTOFF)`` (0: no filter) and ``alpha = dt / (tau + dt)`` per sample.

- unit: the rate controller's yaw torque step response is PX4's ``1 - (1 - alpha)^n`` after n
  steps, roll / pitch untouched; 0 Hz is no filter; a PARAM_SET changes the coefficient;
- flight (normal tier, the real mock over UDP in lockstep, the real client, pymavlink):
  flights/yaw30.toml with PX4's integrator (``--integrator px4``) and ``--param
  MC_YAW_TQ_CUTOFF=2`` against the ANT-X airframe's 0 Hz: the filter changes the response
  (the geodesic law overshoots 11.9 %, the hierarchical peak comes 2.6 s earlier), but the
  hierarchical overshoot stays 0.0 %: the mock does NOT reproduce genuine PX4's 16.8-21.4 %
  with this filter alone (what is measured is asserted; see the test);
- the ANT-X airframe switches the filter off, and ``offboard fly --px4-sitl`` pushes that.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from mock_fcu.testing import free_udp_port, start_mock

from _shared import REPO, fly_mock_args, shipped_flight

OFFBOARD = [sys.executable, "-m", "offboard"]


def _px4_alpha(dt: float, cutoff_hz: float) -> float:
    """AlphaFilter::setCutoffFreq(fc) then update(x, dt): setParameters(dt, tau), written out."""
    tau = 1.0 / (2.0 * math.pi * cutoff_hz) if cutoff_hz > 1.1920929e-07 else 0.0
    return dt / (tau + dt)


def _rate_controller(cutoff_hz: float, dt: float = 0.001):
    from mock_fcu.params import ParamStore, default_param_defs
    from mock_fcu.px4_autopilot import RateController

    # P-only rate loops (torque = P e), so a rate-setpoint step is a torque step
    over = {f"MC_{a}RATE_{s}": 0.0 for a in ("ROLL", "PITCH", "YAW") for s in ("I", "D", "FF")}
    over.update({"MC_ROLLRATE_P": 1.0, "MC_PITCHRATE_P": 1.0, "MC_YAWRATE_P": 1.0,
                 "MC_YAW_TQ_CUTOFF": cutoff_hz, "SIM_RATE_INT": 0})
    store = ParamStore(default_param_defs(None), over)
    return store, RateController(store, dt)


def test_default_is_px4s_2hz_and_the_antx_airframe_switches_it_off():
    from mock_fcu.params import ParamStore, default_param_defs
    from offboard.sitl.px4 import rate_params
    from offboard.vehicles.airframe import load_airframe

    (d,) = [d for d in default_param_defs(None) if d.name == "MC_YAW_TQ_CUTOFF"]
    assert d.default == 2.0 and d.mav_type == 9  # REAL32, PX4's mc_rate_control_params.c
    af = load_airframe(None)
    assert af.params["MC_YAW_TQ_CUTOFF"] == 0.0
    assert ParamStore(default_param_defs(af))["MC_YAW_TQ_CUTOFF"] == 0.0
    # offboard fly --px4-sitl pushes it with the other rate-loop parameters
    assert rate_params(af)["MC_YAW_TQ_CUTOFF"] == 0.0


@pytest.mark.parametrize("cutoff_hz, dt", [(2.0, 0.001), (2.0, 0.004), (5.0, 0.001)])
def test_yaw_torque_step_response_is_px4s_alpha_filter(cutoff_hz, dt):
    _, rc = _rate_controller(cutoff_hz, dt)
    alpha = _px4_alpha(dt, cutoff_hz)
    assert rc.yaw_alpha == pytest.approx(alpha, rel=1e-12)
    step = 0.1  # rad/s yaw-rate setpoint, measured 0: unfiltered yaw torque 0.1 each step
    for n in range(1, 301):
        tau = rc.update((0.2, -0.3, step), (0.0, 0.0, 0.0), False)
        assert tau[0] == pytest.approx(0.2, abs=1e-12) and tau[1] == pytest.approx(-0.3, abs=1e-12)
        assert tau[2] == pytest.approx(step * (1.0 - (1.0 - alpha) ** n), rel=1e-9, abs=1e-15)
    # e.g. 2 Hz at 1 kHz: 63.4 % of the step after one time constant (80 steps), 97.6 % after 300
    if (cutoff_hz, dt) == (2.0, 0.001):
        assert tau[2] / step == pytest.approx(1.0 - (1.0 - 0.0124125) ** 300, rel=1e-4)


def test_zero_cutoff_is_no_filter_and_a_param_set_changes_the_coefficient():
    from mock_fcu.px4_autopilot import SimulatedPX4
    from offboard.vehicles.airframe import load_airframe

    store, rc = _rate_controller(0.0)
    assert rc.yaw_alpha == 1.0
    assert rc.update((0.0, 0.0, 0.25), (0.0, 0.0, 0.0), False)[2] == pytest.approx(0.25, abs=1e-12)
    # the simulated PX4 caches the coefficient and updates it on PARAM_SET (no per-step lookup)
    sim = SimulatedPX4(load_airframe(None), store)
    assert sim.rate.yaw_alpha == 1.0
    store.set("MC_YAW_TQ_CUTOFF", 2.0)
    assert sim.rate.yaw_alpha == pytest.approx(_px4_alpha(sim.dt, 2.0), rel=1e-6)
    store.set("MC_YAW_TQ_CUTOFF", -1.0)  # PX4: a cutoff <= FLT_EPSILON is no filter
    assert sim.rate.yaw_alpha == 1.0


def _fly(flight: Path, logs: Path, law: str, *mock_extra: str):
    """``offboard fly FLIGHT --url`` against a mock started as ``offboard fly --mock --lockstep``
    starts it, plus ``mock_extra``; returns (mock, client process)."""
    port = free_udp_port()
    mock = start_mock(*fly_mock_args("--lockstep", "--lockstep-timeout", "0.25", *mock_extra), api_port=port)
    client = subprocess.Popen([*OFFBOARD, "fly", str(flight), "--law", law, "--logs", str(logs),
                               "--url", f"udpin://127.0.0.1:{port}"], cwd=REPO,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return mock, client


def test_yaw30_with_px4s_2hz_yaw_torque_filter_on_the_mock(tmp_path):
    flight = shipped_flight("yaw30", tmp_path)
    cases = {
        "hierarchical-2hz": ("hierarchical", "--integrator", "px4", "--param", "MC_YAW_TQ_CUTOFF=2"),
        "geodesic-2hz": ("geodesic", "--integrator", "px4", "--param", "MC_YAW_TQ_CUTOFF=2"),
        # the ANT-X airframe's own MC_YAW_TQ_CUTOFF (0: no filter)
        "hierarchical-off": ("hierarchical", "--integrator", "px4"),
    }
    running, summaries = {}, {}
    try:
        for name, (law, *extra) in cases.items():
            running[name] = _fly(flight, tmp_path / name, law, *extra)
        for name, (mock, client) in running.items():
            out, err = client.communicate(timeout=240)
            assert client.returncode == 0, f"{name}: exit {client.returncode}\n{out[-2000:]}\n{err[-2000:]}"
            run = Path(out.strip().splitlines()[-1])
            summaries[name] = json.loads((run / "summary.json").read_text())
            assert summaries[name]["status"] == "completed", name
            assert summaries[name]["flight"]["law"] == cases[name][0]
    finally:
        for mock, client in running.values():
            if client.poll() is None:
                client.kill()
                client.wait()
            mock.stop()
    ov = {n: s["yaw_overshoot_pct"] for n, s in summaries.items()}
    t_peak = {n: s["yaw_steps"][0]["t_peak"] for n, s in summaries.items()}
    # Measured (lockstep, deterministic, 2026-12-20): without the filter hierarchical 0.0 %
    # (peak at t = 6.17 s: a slow, monotone approach); with 2 Hz hierarchical 0.0 % (peak at
    # 3.54 s: the filtered torque keeps r at 136 deg/s after r_d fell to 40, then the yaw sags
    # from 26 to 23 deg before settling) and geodesic 11.9 % (peak 33.6 deg at 1.22 s).
    # NOT the thesis comparison: genuine PX4 SITL overshoots 16.8-21.4 % hierarchical with it
    # (0.2-6.2 % without); the mock's filter alone does not reproduce that (docs/px4_sitl.md 28).
    assert ov["hierarchical-off"] < 1.0, ov
    assert ov["hierarchical-2hz"] < 1.0, ov
    assert 8.0 < ov["geodesic-2hz"] < 16.0, ov
    # the filter does act on the hierarchical response: its yaw peaks seconds earlier
    assert t_peak["hierarchical-2hz"] < t_peak["hierarchical-off"] - 1.5, t_peak
