"""viewers tier (issue 18, "ULog out"): PX4 Flight Review and PlotJuggler open our flight.ulg as
they open PX4's, checked with the viewers' OWN code, not with a reader of ours.

Runs only when the environment names the viewers' sources (skipped otherwise: CI has neither,
and neither is a dependency of the project)::

    FLIGHT_REVIEW_DIR=.../flight_review FLIGHT_REVIEW_PYTHON=.../python \\
    PLOTJUGGLER_DIR=.../PlotJuggler .venv/bin/python -m pytest -q -m viewers tests/test_viewers.py

- ``FLIGHT_REVIEW_DIR``: a checkout of github.com/PX4/flight_review; ``FLIGHT_REVIEW_PYTHON``: a
  Python with its ``app/requirements.txt`` (bokeh 3.8.2, pyulog, scipy, pyfftw, simplekml, smopy,
  pycryptodome, jinja2, requests; default: this Python). tests/viewers/flight_review_page.py
  builds the plot page and the PID-analysis page with Flight Review's own functions, headless.
- ``PLOTJUGGLER_DIR``: a checkout of github.com/facontidavide/PlotJuggler; its ULog parser
  (``plotjuggler_plugins/DataLoadULog/ulog_parser.cpp``) is compiled with tests/viewers/plotjuggler_ulog.cpp
  (g++, C++17, QDebug stubbed) and reads the file as PlotJuggler's ULog loader does.

Measured 2026-12-21 (flight_review 26c87079, PlotJuggler ddcbd05b, yaw30 on the mock): Flight
Review names the vehicle "Quadrotor" (MAV_TYPE), draws 17 plots with data (attitude and rate with
setpoints, local position X/Y/Z each with its setpoint, velocity, actuator controls and their FFT,
motor outputs, the rate PSD) and 8 PID-analysis plots with the step responses of the roll, pitch and
yaw rates; PlotJuggler reads all 13 topics with one sample per log row, MAV_TYPE and every event.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from offboard.flight.export import read_timeseries
from offboard.flight.ulog import TOPICS

REPO = Path(__file__).resolve().parents[1]
OFFBOARD = [sys.executable, "-m", "offboard"]
HERE = Path(__file__).resolve().parent / "viewers"

FR_DIR = os.environ.get("FLIGHT_REVIEW_DIR", "").strip()
FR_PY = os.environ.get("FLIGHT_REVIEW_PYTHON", "").strip() or sys.executable
PJ_DIR = os.environ.get("PLOTJUGGLER_DIR", "").strip()
PJ_PARSER = Path(PJ_DIR) / "plotjuggler_plugins" / "DataLoadULog" if PJ_DIR else None

viewers = pytest.mark.viewers
needs_fr = pytest.mark.skipif(not (FR_DIR and (Path(FR_DIR) / "app" / "plot_app" / "configured_plots.py").is_file()),
                              reason="FLIGHT_REVIEW_DIR not set (a PX4/flight_review checkout)")
needs_pj = pytest.mark.skipif(not (PJ_PARSER and (PJ_PARSER / "ulog_parser.cpp").is_file() and shutil.which("g++")),
                              reason="PLOTJUGGLER_DIR not set (a PlotJuggler checkout) or no g++")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """yaw30 flown lockstep on the mock: its run folder (with flight.ulg)."""
    logs = tmp_path_factory.mktemp("viewers") / "logs"
    p = subprocess.run([*OFFBOARD, "fly", str(REPO / "flights" / "yaw30.toml"), "--mock", "--lockstep",
                        "--logs", str(logs)], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    return Path(p.stdout.strip().splitlines()[-1])


@viewers
@needs_pj
def test_plotjuggler_reads_every_topic_the_parameters_and_the_events(run, tmp_path):
    stub = tmp_path / "stub"
    stub.mkdir()
    (stub / "QDebug").write_text("#pragma once\n#include <functional>\n")  # the parser's only Qt include
    exe = tmp_path / "pj_ulog"
    cc = subprocess.run(["g++", "-std=c++17", "-O1", f"-I{stub}", f"-I{PJ_PARSER}", "-o", str(exe),
                         str(HERE / "plotjuggler_ulog.cpp"), str(PJ_PARSER / "ulog_parser.cpp")],
                        capture_output=True, text=True, timeout=300)
    assert cc.returncode == 0, cc.stderr[-2000:]
    out = subprocess.run([str(exe), str(run / "flight.ulg")], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = out.stdout.splitlines()
    topics = {ln.split()[1]: int(ln.split()[2].split("=")[1]) for ln in lines if ln.startswith("topic ")}
    _, cols, _ = read_timeseries(run / "timeseries.csv")
    n = cols["t"].size
    assert set(TOPICS) | {"offboard_log"} <= set(topics), sorted(topics)
    for name in ("vehicle_attitude", "vehicle_local_position", "vehicle_angular_velocity", "vehicle_rates_setpoint",
                 "vehicle_torque_setpoint", "actuator_motors", "vehicle_local_position_setpoint", "offboard_log"):
        assert topics[name] == n, (name, topics[name], n)
    assert "param MAV_TYPE 2" in lines
    events = (run / "events.log").read_text().splitlines()
    logs = [ln for ln in lines if ln.startswith("log ")]
    assert len(logs) == len(events)
    assert [ln.split()[3] for ln in logs] == [e.split()[2] for e in events]
    assert any(ln.startswith("log 4 ") and " WARNING " in ln for ln in logs)  # the K_r warning, level 4


@viewers
@needs_fr
def test_flight_review_builds_its_plot_and_pid_pages(run):
    p = subprocess.run([FR_PY, str(HERE / "flight_review_page.py"), FR_DIR, str(run / "flight.ulg")],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    page = json.loads(p.stdout.strip().splitlines()[-1])
    assert page["mav_type"] == "Quadrotor"
    drawn = {x["title"]: x["renderers"] for x in page["plots"] if x["kind"] == "figure"}
    print(f"\nFlight Review: {len(drawn)} figures: {drawn}; PID: {page['pid_analysis']}")
    for title in ("Roll Angle", "Pitch Angle", "Yaw Angle", "Roll Angular Rate", "Pitch Angular Rate",
                  "Yaw Angular Rate"):
        assert drawn.get(title, 0) >= 2, (title, drawn)  # the estimate and its setpoint
    for axis in "XYZ":
        assert drawn.get(f"Local Position {axis}", 0) >= 2, drawn  # the position and its setpoint
    for title in ("Velocity", "Actuator Controls", "Motor Outputs", "Angular Velocity FFT"):
        assert drawn.get(title, 0) >= 1, (title, drawn)
    pid = {x["title"] for x in page["pid_analysis"] if x["renderers"]}
    for axis in ("Roll", "Pitch", "Yaw"):
        assert f"Step Response for {axis} Rate" in pid, pid
    assert page["logged_messages"] == len((run / "events.log").read_text().splitlines())
