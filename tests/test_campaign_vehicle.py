"""A campaign trial's vehicle on both engines: the nominal controller against the dispersed
vehicle (mass, T_max, saturation reach the vehicle only), the initial pose (heading and N, E
position at rest on the ground), ``offboard fly --mock-airframe / --mock-initial-pose /
--mock-param`` and ``mock-fcu --initial-pose``, and the campaign file's per-axis lists.

Each engine test flies one short deterministic trial (no noise, no wind) on the mavlink engine
(``offboard fly --mock --lockstep`` as a process, the mock FCU its child) and on the inproc one,
and asks for the same metrics to 1e-6 (the inproc engine's equivalence, tests/test_campaign_inproc.py)."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_campaign_inproc import _compare

from offboard.campaign.config import CampaignError, load_campaign, sample_trial
from offboard.campaign.engines import InprocEngine, MavlinkEngine, write_trial_files
from offboard.campaign.runner import make_jobs, run_campaign
from offboard.commands.campaign import main as campaign_main
from offboard.flight.config import load_flight
from offboard.vehicles.airframe import load_airframe

from _shared import OFFBOARD, REPO

#: the flight's numbers compared between engines (summarize()'s, not the run's bookkeeping)
_SKIP = {"status", "rows", "engine", "sim_time_s", "physics_steps", "start", "_exit_code", "_run_dir", "t_start"}


def _short_flight(folder: Path) -> Path:
    """flights/yaw30.toml with a 2 s experiment, a 0.5 s settle, y 0.5 m / z -1.2 m, steps at 0.5 s."""
    s = (REPO / "flights" / "yaw30.toml").read_text()
    for a, b in (("duration = 10.0", "duration = 2.0"), ("settle_time = 2.0", "settle_time = 0.5"),
                 ("position = [0.0, 4.0, -3.0]", "position = [0.0, 0.5, -1.2]"), ("\nt = 1.0", "\nt = 0.5")):
        assert a in s
        s = s.replace(a, b)
    p = folder / "short.toml"
    p.write_text(s)
    return p


def _campaign(folder: Path, dispersions: str, name: str = "c.toml") -> Path:
    _short_flight(folder)
    p = folder / name
    p.write_text('[campaign]\nflight = "short.toml"\nseed = 5\ntrials = 2\nengine = "inproc"\ntimeout_s = 240.0\n'
                 'metrics = ["yaw_overshoot_pct", "pos_err_rms_cm", "max_abs_z_cm"]\n\n[[gains]]\nname = "thesis"\n\n'
                 + dispersions)
    return p


def _flight_numbers(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if k not in _SKIP}


def _both_engines(job):
    mav = MavlinkEngine().run(job)
    inp = InprocEngine().run(job)
    assert mav["status"] == inp["status"] == "completed", (mav["status"], inp["status"])
    # every number the inproc engine gives (summarize()'s), the real stack's own bookkeeping aside
    a = {k: mav[k] for k in _flight_numbers(inp) if k in mav}
    b = _flight_numbers(inp)
    assert set(a) >= {"yaw_overshoot_pct", "max_abs_x_cm", "max_abs_z_cm", "pos_err_rms_cm",
                      "rotor_saturation_time_s", "yaw_steps", "position_steps"}
    diff = _compare(a, {k: b.get(k) for k in a})
    assert not diff, f"the engines differ: {diff[:5]}"
    return mav, inp


def test_both_engines_fly_the_nominal_controller_against_the_dispersed_vehicle(tmp_path):
    """Mass, T_max and saturation dispersed: the vehicle changes, the controller (which uses the
    airframe's mass, T_max and saturation for its thrust) keeps the nominal airframe on both
    engines. Before, the mavlink engine gave the controller the dispersed airframe (its hover
    thrust guess followed the heavier vehicle) and neither engine's vehicle saw the saturation."""
    p = _campaign(tmp_path, '[dispersions.mass]\ndist = "constant"\nvalue = 1.25\n\n'
                            '[dispersions.T_max]\ndist = "constant"\nvalue = 0.92\n\n'
                            '[dispersions.saturation]\ndist = "constant"\nvalue = 0.8\n')
    (job, _), _ = make_jobs(load_campaign(p), [0, 1])
    assert job.vehicle_params == {"SIM_SAT": 0.8} and job.initial_pose is None
    af_path, fl_path = write_trial_files(job, tmp_path / "files")
    # the flight keeps the nominal airframe; the dispersed one is the mock's (--mock-airframe)
    assert load_flight(fl_path).airframe.mass == pytest.approx(load_airframe().mass, rel=1e-12)
    assert load_airframe(af_path).mass == pytest.approx(1.25 * load_airframe().mass, rel=1e-12)
    argv = MavlinkEngine().command(job, fl_path, tmp_path / "logs")
    assert argv[argv.index("--mock-airframe") + 1] == str(af_path) and "SIM_SAT=0.8" in argv
    mav, inp = _both_engines(job)
    # the vehicle is dispersed: a nominal flight differs (heavier, weaker rotors, lower ceiling)
    nominal = InprocEngine().run(make_jobs(load_campaign(_campaign(tmp_path, "", name="n.toml")), [0])[0][0])
    assert abs(nominal["max_abs_z_cm"] - inp["max_abs_z_cm"]) > 0.05
    print(f"mass x1.25, T_max x0.92, saturation 0.8: max |z| {inp['max_abs_z_cm']:.4f} cm (nominal "
          f"{nominal['max_abs_z_cm']:.4f}), yaw overshoot {inp['yaw_overshoot_pct']:.4f} % on both engines")


def test_a_dispersed_saturation_reaches_the_vehicle_only(tmp_path):
    """SIM_SAT (the mock's saturation, which limits the rotors) = the dispersed saturation; the
    controller's saturation stays the flight's mock.saturation. Before, SIM_SAT was always the
    flight's and the dispersion changed nothing."""
    nom = _campaign(tmp_path, "", name="n.toml")
    low = _campaign(tmp_path, '[dispersions.saturation]\ndist = "constant"\nvalue = 0.45\n', name="s.toml")
    a = InprocEngine().run(make_jobs(load_campaign(nom), [0])[0][0])
    job = make_jobs(load_campaign(low), [0])[0][0]
    assert job.vehicle_params == {"SIM_SAT": 0.45}
    b = InprocEngine().run(job)
    assert a["status"] == b["status"] == "completed"
    assert abs(a["pos_err_rms_cm"] - b["pos_err_rms_cm"]) > 0.01, (a["pos_err_rms_cm"], b["pos_err_rms_cm"])
    # the rotors (fractions of T_max in the log) stop at 45 %; the nominal vehicle's climb goes above
    from offboard.campaign.inproc import fly_inproc

    cfg = load_flight(load_campaign(low).flight, {"lockstep": True})
    hi = {}
    for name, opts in (("nominal", None), ("low", {"params": job.vehicle_params})):
        ts = fly_inproc(cfg, mock_options=opts, timeseries=True)["timeseries"]
        hi[name] = max(float(np.nanmax(ts[f"motor{i}"])) for i in range(1, 5))
    assert hi["low"] <= 0.45 + 1e-3 < hi["nominal"], hi


def test_initial_pose_on_both_engines_and_replayed_from_its_seed(tmp_path, capsys):
    """initial_yaw_deg and initial_position (N, E; D = 0) drawn, flown by the inproc campaign and
    replayed alone on the mavlink engine (--replay 1): the same metrics to 1e-6."""
    p = _campaign(tmp_path, '[dispersions.initial_yaw_deg]\ndist = "uniform"\nlow = -40.0\nhigh = 40.0\n\n'
                            '[dispersions.initial_position]\ndist = "uniform"\nlow = [-0.6, -0.6, 0.0]\n'
                            'high = [0.6, 0.6, 0.0]\nper_axis = true\n')
    camp = load_campaign(p)
    recs = run_campaign(camp, tmp_path / "out", workers=1, progress_stream=open(os.devnull, "w"))
    d = sample_trial(camp, 1)["dispersions"]
    assert d["initial_position"][2] == 0.0 and abs(d["initial_position"][0]) > 0.0
    (job, _), = make_jobs(camp, [1])
    assert job.initial_pose == (d["initial_position"][0], d["initial_position"][1], d["initial_yaw_deg"])
    assert [r["status"] for r in recs] == ["completed", "completed"]
    assert recs[0]["metrics"] != recs[1]["metrics"]
    # the flight starts where the vehicle stands: the inproc log's first row
    got = InprocEngine().run(job)
    assert got == InprocEngine().run(job)  # repeatable
    from offboard.campaign.inproc import fly_inproc

    ts = fly_inproc(load_flight(camp.flight, {"lockstep": True}), initial_pose=job.initial_pose,
                    timeseries=True)["timeseries"]
    assert ts["x"][0] == pytest.approx(job.initial_pose[0], abs=1e-6)
    assert ts["y"][0] == pytest.approx(job.initial_pose[1], abs=1e-6)
    assert math.degrees(ts["yaw"][0]) == pytest.approx(job.initial_pose[2], abs=1e-4)
    # replayed alone on the mavlink engine
    assert campaign_main([str(p), "--out", str(tmp_path / "out"), "--replay", "1"]) == 0
    rec = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rec["status"] == "completed", rec
    for m in camp.metrics:
        assert rec["metrics"][m] == pytest.approx(recs[1]["metrics"][m], abs=1e-6), m
    summary = json.loads((Path(rec["run_dir"]) / "summary.json").read_text())
    mine = _flight_numbers(got)
    assert not _compare({k: summary[k] for k in mine if k in summary}, mine)


def test_initial_tilt_on_both_engines_held_by_the_ground_until_lift_off(tmp_path):
    """initial_roll_deg and initial_pitch_deg (the initial attitude beside initial_yaw_deg): the
    vehicle rests tilted (a sloped pad) until it lifts off; both engines fly it to 1e-6, and the
    tilt changes the flight (not the level one's numbers)."""
    from mock_fcu.params import ParamStore, default_param_defs
    from mock_fcu.px4_autopilot import SimulatedPX4
    from mock_fcu.server import place_on_ground
    from offboard.control.so3 import rot_to_euler

    p = _campaign(tmp_path, '[dispersions.initial_roll_deg]\ndist = "uniform"\nlow = -8.0\nhigh = 8.0\n\n'
                            '[dispersions.initial_pitch_deg]\ndist = "uniform"\nlow = -8.0\nhigh = 8.0\n\n'
                            '[dispersions.initial_yaw_deg]\ndist = "constant"\nvalue = 10.0\n')
    camp = load_campaign(p)
    d = sample_trial(camp, 1)["dispersions"]
    (job, _), = make_jobs(camp, [1])
    assert job.initial_pose == (0.0, 0.0, 10.0, d["initial_roll_deg"], d["initial_pitch_deg"])
    assert min(abs(d["initial_roll_deg"]), abs(d["initial_pitch_deg"])) > 1.0
    # the mock's vehicle at rest: the tilt held (disarmed, 2 s), the position on the ground
    af = load_airframe()
    sim = SimulatedPX4(af, ParamStore(default_param_defs(af, sysid=1), {}), seed=1)
    place_on_ground(sim, job.initial_pose)
    sim.step_many(2000)
    st = sim.mr.state
    roll, pitch, yaw = (math.degrees(a) for a in rot_to_euler(st.R))
    assert (roll, pitch, yaw) == pytest.approx(job.initial_pose[3:] + (10.0,), abs=1e-9)
    assert st.landed and tuple(st.p) == (0.0, 0.0, 0.0)
    # the same flight on both engines (mock-fcu --initial-pose N,E,YAW,ROLL,PITCH on the real stack)
    assert "--mock-initial-pose=0.0,0.0,10.0," in " ".join(MavlinkEngine().command(job, tmp_path / "f.toml",
                                                                                    tmp_path / "l"))
    mav, inp = _both_engines(job)
    level = InprocEngine().run(dataclasses.replace(job, initial_pose=job.initial_pose[:3]))
    assert level["status"] == "completed" and level["max_abs_x_cm"] != inp["max_abs_x_cm"]


def test_a_setpoint_link_delays_and_loses_setpoints_in_vehicle_time():
    """offboard.link.netem.SetpointLink on the mock's own autopilot: whole physics steps of delay,
    order kept, loss at its rate, the draws of a setpoint from (seed, step, index) alone."""
    from mock_fcu.params import ParamStore, default_param_defs
    from mock_fcu.px4_autopilot import SimulatedPX4
    from mock_fcu.vehicle_fsm import CMD_COMPONENT_ARM_DISARM, CMD_DO_SET_MODE, MavResult
    from offboard.link.netem import SetpointLink

    af = load_airframe()

    def offboard(link):
        """Idle setpoints for 1 s (passed at once: not in OFFBOARD), arm, OFFBOARD (the inproc engine's start)."""
        s = link.sim
        for _ in range(250):
            s.offboard_body_rate((0.0, 0.0, 0.0), 0.0)
            s.step_many(4)
        assert s.command(CMD_COMPONENT_ARM_DISARM, (1.0, 0, 0, 0, 0, 0, 0)) == MavResult.ACCEPTED
        assert s.command(CMD_DO_SET_MODE, (1.0, 6.0, 0, 0, 0, 0, 0)) == MavResult.ACCEPTED and s.in_offboard
        s.offboard_body_rate((0.0, 0.0, 0.0), 0.0)  # idle in OFFBOARD: passed too (the flight starts later)
        s.step_many(4)
        assert link.received == link.lost == link.applied == 0
        return s

    def sim():
        return SimulatedPX4(af, ParamStore(default_param_defs(af, sysid=1), {}), seed=1)

    link = SetpointLink(sim(), latency=0.0105, jitter=0.0, loss=0.0, seed=3)  # 10.5 ms -> 11 steps of 1 ms
    s = offboard(link)
    k0 = s.steps
    s.offboard_body_rate((0.1, 0.0, 0.0), 0.5)
    assert link.pending == 1
    while s.steps < k0 + 11:  # (step_many also stops after a navigation change: the switch)
        s.step_many(k0 + 11 - s.steps)
    assert link.pending == 1 and s.steps == k0 + 11  # due before step 12
    s.step()
    assert link.pending == 0 and link.applied == 1
    # jitter: delays uniform in [latency - jitter, latency + jitter], rounded up, order kept
    link = SetpointLink(sim(), latency=0.010, jitter=0.004, loss=0.0, seed=3)
    s = offboard(link)
    due = []
    for _ in range(400):
        k = s.steps
        s.offboard_body_rate((0.0, 0.0, 0.0), 0.3)
        due.append(link._queue[-1][0] - k)
        s.step_many(4)
    assert min(due) >= 6 and max(due) <= 14 and np.all(np.diff([d + 4 * i for i, d in enumerate(due)]) >= 0)
    # uniform 6..14 ms rounded up (mean 10.5 steps), raised where order is kept (4 ms apart)
    assert max(due) - min(due) >= 6 and 10.0 < np.mean(due) < 12.5
    # loss: 20000 setpoints at 10 %: binomial sigma 0.21 %, the bound 4 sigma
    link = SetpointLink(sim(), loss=0.1, seed=9)
    s = offboard(link)
    for _ in range(20000):
        s.offboard_body_rate((0.0, 0.0, 0.0), 0.3)
    assert abs(link.lost / 20000 - 0.1) < 4 * math.sqrt(0.1 * 0.9 / 20000) and link.applied + link.lost == 20000
    # the same (seed, step, index): the same setpoints lost, whatever came at other steps
    # the same draws from the first setpoint in OFFBOARD on, however long the pre-flight
    la, lb = SetpointLink(sim(), loss=0.5, seed=4), SetpointLink(sim(), loss=0.5, seed=4)
    lb.sim.step_many(37)
    a, b = offboard(la), offboard(lb)
    assert b.steps == a.steps + 37
    lost = []
    for _ in range(50):
        a.offboard_body_rate((0.0, 0.0, 0.0), 0.3)
        b.offboard_body_rate((0.0, 0.0, 0.0), 0.3)
        a.step_many(4)
        b.step_many(4)
        lost.append((la.lost, lb.lost))
    assert all(x == y for x, y in lost) and 5 < la.lost < 45


def test_setpoint_link_on_both_engines(tmp_path):
    """link_latency / link_jitter / link_loss: the mock's --setpoint-link and the inproc engine's
    SetpointLink lose and delay the same setpoints (seeded identically): the same metrics to 1e-6;
    and the link changes the flight (a 12 ms delay adds yaw overshoot)."""
    p = _campaign(tmp_path, '[dispersions.link_latency]\ndist = "constant"\nvalue = 0.012\n\n'
                            '[dispersions.link_jitter]\ndist = "constant"\nvalue = 0.004\n\n'
                            '[dispersions.link_loss]\ndist = "constant"\nvalue = 0.2\n')
    (job, _), _ = make_jobs(load_campaign(p), [0, 1])
    assert job.setpoint_link == (0.012, 0.004, 0.2)
    mav, inp = _both_engines(job)
    nominal = InprocEngine().run(make_jobs(load_campaign(_campaign(tmp_path, "", name="n.toml")), [0])[0][0])
    assert inp["yaw_overshoot_pct"] > nominal["yaw_overshoot_pct"] + 0.2, (inp["yaw_overshoot_pct"],
                                                                           nominal["yaw_overshoot_pct"])
    print(f"setpoint link 12 +- 4 ms, 20 % loss: yaw overshoot {inp['yaw_overshoot_pct']:.4f} % on both engines "
          f"(no link {nominal['yaw_overshoot_pct']:.4f} %)")


@pytest.mark.parametrize("table, key, reason", [
    ('[dispersions.initial_position]\ndist = "uniform"\nlow = -1.0\nhigh = 1.0\nper_axis = true\n',
     "dispersions.initial_position", "D (the third axis) must be 0"),
    ('[dispersions.plant_gain]\ndist = "uniform"\nlow = [0.7, 0.7, 0.7]\nhigh = 1.3\n',
     "dispersions.plant_gain.low", "needs per_axis = true"),
    ('[dispersions.plant_gain]\ndist = "uniform"\nlow = [0.7, 0.7]\nhigh = 1.3\nper_axis = true\n',
     "dispersions.plant_gain.low", "3 numbers (one per axis), got 2"),
    ('[dispersions.plant_gain]\ndist = "uniform"\nlow = [0.7, 1.4, 0.7]\nhigh = 1.3\nper_axis = true\n',
     "dispersions.plant_gain.high", "must be >= low (1.4), got 1.3 (axis 1)"),
    ('[dispersions.plant_gain]\ndist = "uniform"\nlow = [0.7, "x", 0.7]\nhigh = 1.3\nper_axis = true\n',
     "dispersions.plant_gain.low[1]", "must be a number"),
    ('[dispersions.initial_yaw_deg]\ndist = "uniform"\nlow = 0.0\nhigh = 400.0\n',
     "dispersions.initial_yaw_deg", "leave the valid range"),
    ('[dispersions.initial_roll_deg]\ndist = "normal"\nmean = 0.0\nstd = 5.0\nlow = -40.0\nhigh = 40.0\n',
     "dispersions.initial_roll_deg", "leave the valid range [-30, 30]"),
    ('[dispersions.initial_pitch_deg]\ndist = "normal"\nmean = 0.0\nstd = 5.0\n',
     "dispersions.initial_pitch_deg.low", "needs low and high"),
    ('[dispersions.initial_pitch_deg]\ndist = "uniform"\nlow = -5.0\nhigh = 5.0\nper_axis = true\n',
     "dispersions.initial_pitch_deg.per_axis", "is one number, not per axis"),
])
def test_bad_vehicle_dispersions_are_one_line(tmp_path, capsys, table, key, reason):
    p = _campaign(tmp_path, table)
    with pytest.raises(CampaignError) as e:
        load_campaign(p)
    assert str(e.value).startswith(f"{p}: {key}: ") and reason in str(e.value), str(e.value)
    out = tmp_path / "out"
    assert campaign_main([str(p), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and key in err and not out.exists()


def test_per_axis_lists_draw_what_one_number_draws(tmp_path):
    one = load_campaign(_campaign(tmp_path, '[dispersions.plant_gain]\ndist = "uniform"\nlow = 0.7\nhigh = 1.3\n'
                                            'per_axis = true\n', name="a.toml"))
    three = load_campaign(_campaign(tmp_path, '[dispersions.plant_gain]\ndist = "uniform"\nlow = [0.7, 0.7, 0.7]\n'
                                              'high = [1.3, 1.3, 1.3]\nper_axis = true\n', name="b.toml"))
    for i in range(5):
        assert sample_trial(one, i) == sample_trial(three, i)
    mixed = load_campaign(_campaign(tmp_path, '[dispersions.plant_gain]\ndist = "normal"\nmean = [1.0, 1.0, 2.0]\n'
                                              'std = 0.1\nlow = [0.5, 0.5, 1.5]\nhigh = [1.5, 1.5, 2.5]\n'
                                              'per_axis = true\n', name="c.toml"))
    g = np.array([sample_trial(mixed, i)["dispersions"]["plant_gain"] for i in range(200)])
    assert abs(g[:, 0].mean() - 1.0) < 0.03 and abs(g[:, 2].mean() - 2.0) < 0.03  # 0.1 / sqrt(200) = 0.007
    assert g[:, :2].max() <= 1.5 and g[:, 2].min() >= 1.5


def test_mock_fcu_and_offboard_fly_refuse_a_bad_pose_or_vehicle_option_in_one_line(tmp_path):
    flight = _short_flight(tmp_path)
    cases = [
        ([sys.executable, "-m", "mock_fcu", "--initial-pose", "1,nan,0"], "expected N,E,YAW_DEG"),
        ([sys.executable, "-m", "mock_fcu", "--initial-pose", "0,0,0,31,0"], "|ROLL|, |PITCH| <= 30 deg"),
        ([*OFFBOARD, "fly", str(flight), "--mock", "--mock-initial-pose", "0,0,0,5", "--logs", str(tmp_path / "l")],
         "--mock-initial-pose: expected N,E,YAW_DEG[,ROLL_DEG,PITCH_DEG]"),
        ([*OFFBOARD, "fly", str(flight), "--mock", "--mock-initial-pose", "1,2", "--logs", str(tmp_path / "l")],
         "--mock-initial-pose: expected N,E,YAW_DEG"),
        ([*OFFBOARD, "fly", str(flight), "--mock-airframe", str(flight), "--logs", str(tmp_path / "l")],
         "only with --mock"),
        ([*OFFBOARD, "fly", str(flight), "--mock", "--mock-airframe", str(tmp_path / "no.toml"), "--logs",
          str(tmp_path / "l")], "airframe file not found"),
        ([*OFFBOARD, "fly", str(flight), "--mock", "--mock-param", "SIM_SAT=inf", "--logs", str(tmp_path / "l")],
         "--mock-param: expected NAME=VALUE"),
        ([sys.executable, "-m", "mock_fcu", "--setpoint-link", "0.01,0,2"], "expected LATENCY_S,JITTER_S,LOSS"),
        ([*OFFBOARD, "fly", str(flight), "--mock", "--mock-setpoint-link", "0.01,x,0", "--logs", str(tmp_path / "l")],
         "--mock-setpoint-link: expected LATENCY_S,JITTER_S,LOSS"),
    ]
    for argv, reason in cases:
        r = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=60)
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert r.returncode == 2 and reason in lines[-1], (argv, r.stderr)
        if "fly" in argv:
            assert len(lines) == 1 and not (tmp_path / "l").exists(), r.stderr
