"""``python -m offboard.sitl.side_by_side`` (issue 13): the arithmetic of the mock vs PX4 SITL
comparison on synthetic run folders (time alignment on the experiment's t = 0, resampling,
RMS / max per channel, angle wrapping), the summary figures of a run, the generated blocks of
docs/px4_sitl.md, and the refusals without a PX4 build. No PX4 here (the px4 tier flies it:
tests/test_mock_vs_px4.py)."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from offboard.sitl import side_by_side as sbs

REPO = Path(__file__).resolve().parents[1]
COLS = ["t", "x", "y", "z", "x_d", "y_d", "z_d", "qw", "qx", "qy", "qz", "roll", "pitch", "yaw", "p", "q", "r",
        "yaw_sp", "phase"]


def _quat(roll, pitch, yaw):
    cr, sr, cp, sp, cy, sy = (math.cos(roll / 2), math.sin(roll / 2), math.cos(pitch / 2), math.sin(pitch / 2),
                              math.cos(yaw / 2), math.sin(yaw / 2))
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy)


def _run(folder: Path, rate_hz: float, t_start: float, duration: float, fn, summary: dict | None = None) -> Path:
    """A run folder: SETTLE rows before ``t_start``, EXPERIMENT rows for ``duration`` s after it
    (at ``rate_hz``), LAND rows after; ``fn(t_rel)`` gives a dict of the channels."""
    folder.mkdir(parents=True)
    lines = [",".join(COLS)]
    n = int(round((t_start + duration + 1.0) * rate_hz))
    for k in range(n + 1):
        t = k / rate_hz
        tr = t - t_start
        phase = "SETTLE" if tr < -1e-9 else ("EXPERIMENT" if tr <= duration + 1e-9 else "LAND")
        v = fn(tr)
        q = _quat(v["roll"], v["pitch"], v["yaw"])
        row = {"t": t, "qw": q[0], "qx": q[1], "qy": q[2], "qz": q[3], "phase": phase, **v}
        lines.append(",".join(str(row[c]) for c in COLS))
    (folder / "timeseries.csv").write_text("\n".join(lines) + "\n")
    s = {"status": "completed", "experiment": {"t_start": t_start, "duration": duration}}
    s.update(summary or {})
    (folder / "summary.json").write_text(json.dumps(s))
    return folder


def _base(tr):
    return {"x": 0.0, "y": 0.5 * tr, "z": -1.0, "x_d": 0.0, "y_d": 0.5 * tr, "z_d": -1.0, "roll": 0.0,
            "pitch": 0.0, "yaw": math.pi - 0.01, "p": 0.1, "q": 0.0, "r": 0.0, "yaw_sp": math.pi - 0.01}


def _other(tr):
    v = _base(tr)
    v["x"] += 0.1                                   # a constant offset: RMS = max = 0.1 m
    v["z"] += 0.2 * math.sin(2 * math.pi * tr / 2.0)  # four whole periods in 8 s: RMS 0.2/sqrt2
    v["yaw"] = -math.pi + 0.01                      # across +-180 deg: 0.02 rad apart, not 359 deg
    v["p"] += 0.5                                   # rad/s: 28.648 deg/s
    return v


def test_compare_aligns_on_the_experiment_start_resamples_and_gives_rms_and_max(tmp_path):
    """Two runs whose experiments start 1.3 s apart in their own clocks, sampled at 250 and
    200 Hz: aligned on t = 0 the ramp y = 0.5 t agrees to 1e-9 (misaligned by 1.3 s it would be
    0.65 m off), and the known differences come out as RMS and max."""
    a = _run(tmp_path / "a", 250.0, 2.0, 8.0, _base)
    b = _run(tmp_path / "b", 200.0, 3.3, 9.0, _other)
    res = sbs.compare_runs(a, b)
    ch = res["channels"]
    assert res["t_end"] == pytest.approx(8.0, abs=1e-9) and res["samples"] == 801  # the shorter experiment
    assert ch["y"]["max"] < 1e-9
    assert ch["x"]["rms"] == pytest.approx(0.1, abs=1e-9) and ch["x"]["max"] == pytest.approx(0.1, abs=1e-9)
    assert ch["z"]["rms"] == pytest.approx(0.2 / math.sqrt(2), rel=2e-3)
    assert ch["z"]["max"] == pytest.approx(0.2, rel=1e-3)
    assert ch["yaw"]["rms"] == pytest.approx(math.degrees(0.02), rel=1e-6)  # wrapped
    assert ch["att"]["max"] == pytest.approx(math.degrees(0.02), rel=1e-4)  # from the quaternions
    assert ch["p"]["rms"] == pytest.approx(math.degrees(0.5), rel=1e-9) and ch["p"]["unit"] == "deg/s"
    assert ch["roll"]["max"] == 0.0 and ch["q"]["max"] == 0.0
    pos = np.hypot(0.1, 0.2 * np.sin(2 * np.pi * np.arange(801) * 0.01 / 2.0))
    assert ch["pos"]["rms"] == pytest.approx(float(np.sqrt(np.mean(pos ** 2))), rel=2e-3)
    # the tolerance check names each channel outside
    assert sbs.within_tolerance(res) == []
    bad = sbs.within_tolerance(res, {"x": (0.2, 0.05), "y": (0.05, 0.05), "z": (0.1, 1.0)})
    assert bad == ["x: max |difference| 0.1 m > 0.05", "z: RMS difference 0.141 m > 0.1"]


def test_resample_interpolates_and_does_not_extrapolate():
    t = np.array([0.0, 0.1, 0.3])
    y = np.array([0.0, 1.0, 3.0])
    out = sbs.resample(t, y, np.array([-0.05, 0.0, 0.05, 0.2, 0.3, 0.31]))
    assert np.isnan(out[0]) and np.isnan(out[-1])
    assert out[1:5] == pytest.approx([0.0, 0.5, 2.0, 3.0])
    two = sbs.resample(t, np.stack([y, -y], axis=1), np.array([0.05]))
    assert two.shape == (1, 2) and two[0] == pytest.approx([0.5, -0.5])


def test_alignment_refuses_a_run_without_experiment(tmp_path):
    a = _run(tmp_path / "a", 100.0, 2.0, 1.0, _base)  # then no row is marked EXPERIMENT
    text = (a / "timeseries.csv").read_text().replace("EXPERIMENT", "SETTLE")
    (a / "timeseries.csv").write_text(text)
    (a / "summary.json").write_text("{}")
    with pytest.raises(sbs.SideBySideError, match="no EXPERIMENT rows"):
        sbs.aligned_series(a)
    (tmp_path / "empty").mkdir()
    with pytest.raises(sbs.SideBySideError, match="no timeseries.csv"):
        sbs.aligned_series(tmp_path / "empty")


def test_flight_figures_of_a_run(tmp_path):
    """Final position / yaw error at the last experiment row, settling into 10 cm for good,
    max tilt, and the summary's figures."""
    def fn(tr):
        v = _base(tr)
        v["y_d"] = 2.0 if tr >= 1.0 else 0.0
        v["y"] = 0.0 if tr < 1.0 else 2.0 - 2.0 * math.exp(-(tr - 1.0))  # enters 10 cm at 1 + ln 20
        v["yaw_sp"] = math.radians(30.0)
        v["yaw"] = math.radians(31.5)
        v["roll"] = math.radians(20.0) if 2.0 <= tr < 2.5 else 0.0
        v["pitch"] = math.radians(10.0) if 2.0 <= tr < 2.5 else 0.0
        return v
    d = _run(tmp_path / "r", 250.0, 3.0, 10.0, fn,
             {"state_rate_hz_flown": 204.0, "yaw_overshoot_pct": 12.5, "max_abs_x_cm": 3.0,
              "rotor_saturation_time_s": 0.24, "max_rotor_thrust_pct": 100.0,
              "mocap": {"end_error_true_m": 0.0421, "estimate_vs_truth_rms_m": 0.025}})
    f = sbs.flight_figures(d)
    assert f["truth_end_err_cm"] == pytest.approx(4.21)  # PX4 SITL's motion capture: SIH's truth
    row = sbs.render_flight_table("yaw30", {("PX4 SITL (mavsdk)", "hierarchical"): f}, "stamp").splitlines()
    head = [c.strip() for c in re.split(r"(?<!\\)\|", row[5])]
    cells = [c.strip() for c in re.split(r"(?<!\\)\|", row[7])]
    assert cells[head.index("truth: end err cm")] == "4.2" and cells[1] == "PX4 SITL (mavsdk)"
    assert f["status"] == "completed" and f["rate_hz"] == 204.0 and f["yaw_overshoot_pct"] == 12.5
    assert f["sat_s"] == 0.24 and f["peak_pct"] == 100.0 and f["error"] is None
    assert f["final_pos_err_cm"] == pytest.approx(200.0 * math.exp(-9.0), rel=1e-3)
    assert f["final_yaw_err_deg"] == pytest.approx(1.5, abs=1e-6)
    assert f["settling_s"] == pytest.approx(1.0 + math.log(20.0), abs=0.005)
    tilt = math.degrees(math.acos(math.cos(math.radians(20.0)) * math.cos(math.radians(10.0))))
    assert f["max_tilt_deg"] == pytest.approx(tilt, abs=1e-6)
    # not settled: outside the band at the end
    assert sbs.settling_time([0, 1, 2], [0.0, 0.0, 0.2]) is None
    assert sbs.settling_time([0, 1, 2], [0.0, 0.05, 0.0]) == 0.0
    # a folder that is not a run: the reason, no exception
    g = sbs.flight_figures(tmp_path / "missing")
    assert g["status"] is None and "no such folder" in g["error"]


def test_generated_blocks_keep_the_prose_and_other_flights(tmp_path):
    a = sbs.render_flight_table("yaw30", {("mock", "hierarchical"): {"status": "completed", "rate_hz": 250.0,
                                                                    "final_pos_err_cm": 3.0, "settling_s": None}},
                                "stamp A")
    b = sbs.render_flight_table("yaw120", {("PX4 SITL", "geodesic"): {"status": "completed"}}, "stamp B")
    assert "| mock | hierarchical | completed | 250 |" in a and "not settled" in a
    doc = "# Title\n\nProse before.\n\n" + sbs.TABLES_BEGIN + "\nold\n" + sbs.TABLES_END + "\n\nProse after.\n"
    inner = sbs.merge_flight_sections("", {"yaw30": a, "yaw120": b}, order=["yaw120", "yaw30"])
    doc2 = sbs.replace_block(doc, sbs.TABLES_BEGIN, sbs.TABLES_END, inner)
    assert doc2.startswith("# Title\n\nProse before.\n\n") and doc2.endswith("\n\nProse after.\n")
    assert "old" not in doc2 and doc2.index("#### yaw120") < doc2.index("#### yaw30")
    # a subset run replaces its own section only
    a2 = a.replace("stamp A", "stamp A2")
    inner2 = sbs.merge_flight_sections(sbs.block_inner(doc2, sbs.TABLES_BEGIN, sbs.TABLES_END), {"yaw30": a2})
    doc3 = sbs.replace_block(doc2, sbs.TABLES_BEGIN, sbs.TABLES_END, inner2)
    assert "stamp A2" in doc3 and "stamp A\n" not in doc3 and "stamp B" in doc3
    # no markers: appended; a lone marker: refused with the reason
    assert sbs.replace_block("x\n", sbs.RIGID_BEGIN, sbs.RIGID_END, "y").endswith(sbs.RIGID_END + "\n")
    with pytest.raises(sbs.SideBySideError, match="incomplete"):
        sbs.replace_block("x\n" + sbs.RIGID_END, sbs.RIGID_BEGIN, sbs.RIGID_END, "y")


def test_docs_px4_sitl_has_both_generated_blocks():
    text = (REPO / "docs" / "px4_sitl.md").read_text()
    for b, e in ((sbs.TABLES_BEGIN, sbs.TABLES_END), (sbs.RIGID_BEGIN, sbs.RIGID_END)):
        assert text.count(b) == 1 and text.count(e) == 1 and text.index(b) < text.index(e)
    assert "Differences found between the mock and genuine PX4" in text  # the prose stays


def test_shipped_flights_leave_out_the_chapter5_scenario():
    flights, skipped = sbs.shipped_flights()
    names = [p.stem for p in flights]
    shipped = sorted(p.stem for p in (REPO / "flights").glob("*.toml"))
    ident = [n for n in shipped if n.startswith("ident_")]
    assert "yaw135" in names and "circle_2p5_noff" in names and len(ident) == 3
    assert sorted(names) == [n for n in shipped if n != "rigidbody_spinup" and n not in ident]
    assert sorted(skipped) == sorted(["rigidbody_spinup", *ident]) and "offboard sim" in skipped["rigidbody_spinup"]
    assert all("identification flight" in skipped[n] for n in ident)


def test_rigid_body_flight_sets_the_mock_to_sih(tmp_path):
    from offboard.flight.config import load_flight

    out = sbs.rigid_body_flight(REPO / "flights" / "yaw30.toml", tmp_path / "yaw30_sih.toml")
    cfg = load_flight(out)
    assert cfg.flight.name == "yaw30_sih" and Path(cfg.flight.airframe) == sbs.SIH_AIRFRAME
    assert cfg.airframe.integrator == "px4" and cfg.mock.integrator == "px4" and cfg.mock.noise is False
    assert cfg.airframe.c_a == 0.0 and list(cfg.airframe.C_p) == [0.1, 0.1, 0.1]
    orig = tomllib.loads((REPO / "flights" / "yaw30.toml").read_text())
    assert tomllib.loads(out.read_text())["trajectory"] == orig["trajectory"]


@pytest.mark.parametrize("args, reason", [
    ([], "no PX4 SITL build"),
    (["--px4-sitl", "{tmp}"], "no executable bin/px4"),
    (["--px4-sitl", "{px4}", "--laws", "lqr"], "--laws lqr"),
    (["--px4-sitl", "{px4}", "--jobs", "0"], "--jobs 0"),
    (["--px4-sitl", "{px4}", "--transports", "pymavlink,grpc"], "--transports pymavlink,grpc"),
])
def test_refusals_are_one_line_and_fly_nothing(tmp_path, args, reason):
    fake = tmp_path / "build"
    (fake / "bin").mkdir(parents=True)
    (fake / "etc" / "init.d-posix").mkdir(parents=True)
    (fake / "bin" / "px4").write_text("#!/bin/sh\nexit 1\n")
    (fake / "bin" / "px4").chmod(0o755)
    (fake / "etc" / "init.d-posix" / "rcS").write_text("")
    out = tmp_path / "doc.md"
    out.write_text("unchanged\n")
    argv = [a.replace("{tmp}", str(tmp_path)).replace("{px4}", str(fake)) for a in args]
    env = {k: v for k, v in __import__("os").environ.items() if k != "PX4_SITL_DIR"}
    p = subprocess.run([sys.executable, "-m", "offboard.sitl.side_by_side", *argv, "--out", str(out),
                        "--runs-dir", str(tmp_path / "runs")], cwd=REPO, capture_output=True, text=True,
                       timeout=120, env=env)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and reason in lines[0], p.stderr
    assert out.read_text() == "unchanged\n" and not (tmp_path / "runs").exists()


@pytest.mark.slow
def test_a_subset_run_flies_the_mock_and_reports_a_px4_that_dies(tmp_path):
    """The whole command on a subset (yaw30, hierarchical, no rigid-body comparison) with a
    "PX4 build" whose bin/px4 exits at once: the mock flight is flown for real (lockstep, over
    UDP), the PX4 flight's failure is one row of the table with the reason, the prose and the
    other flights' sections of the document are kept, and tables.json has the figures."""
    fake = tmp_path / "build"
    (fake / "bin").mkdir(parents=True)
    (fake / "etc" / "init.d-posix").mkdir(parents=True)
    (fake / "bin" / "px4").write_text("#!/bin/sh\necho 'fake px4: no SIH here'\nexit 3\n")
    (fake / "bin" / "px4").chmod(0o755)
    (fake / "etc" / "init.d-posix" / "rcS").write_text("")
    other = sbs.render_flight_table("yaw120", {("mock", "geodesic"): {"status": "completed"}}, "kept stamp")
    out = tmp_path / "doc.md"
    out.write_text("# doc\n\nhand-written prose\n\n" + sbs.TABLES_BEGIN + "\n" + other + sbs.TABLES_END
                   + "\n\nmore prose\n")
    runs = tmp_path / "runs"
    p = subprocess.run([sys.executable, "-m", "offboard.sitl.side_by_side", "--px4-sitl", str(fake),
                        "--flights", "yaw30", "--laws", "hierarchical", "--rigid-flight", "none",
                        "--px4-instance-base", "5", "--out", str(out), "--runs-dir", str(runs)],
                       cwd=REPO, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    text = out.read_text()
    assert text.startswith("# doc\n\nhand-written prose\n\n") and text.endswith("\n\nmore prose\n")
    assert "kept stamp" in text and "#### yaw30" in text
    row_mock = next(ln for ln in text.splitlines() if ln.startswith("| mock | hierarchical |"))
    assert "| completed | 250 |" in row_mock
    row_px4 = next(ln for ln in text.splitlines() if ln.startswith("| PX4 SITL | hierarchical |"))
    assert "no run folder: exit 2" in row_px4 and "PX4 SITL exited with code 3" in row_px4
    figs = json.loads((runs / "tables.json").read_text())["yaw30"]["mock hierarchical"]
    assert figs["status"] == "completed" and 0.0 < figs["final_pos_err_cm"] < 10.0
    assert figs["yaw_overshoot_pct"] > 0.0 and figs["max_tilt_deg"] > 5.0
