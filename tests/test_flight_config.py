"""Flight files: the shipped flights against the thesis, the key table, validation errors,
overrides, gains files, the file as flown, and `offboard check` as a command."""

from __future__ import annotations

import math
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from offboard.flight.config import (
    KEYS,
    OVERRIDES,
    SECTIONS,
    FlightFileError,
    keys_markdown,
    load_flight,
    parse_url,
    to_toml,
)

ROOT = Path(__file__).resolve().parents[1]
FLIGHTS = ROOT / "flights"
OFFBOARD = Path(sys.executable).with_name("offboard")

MINIMAL = """\
[flight]
name = "t"
duration = 5.0

[control]
law = "hierarchical"

[control.command_filter]
omega_n = 30.0

[control.hierarchical]
K_r = [3.0, 3.0, 17.0]

[trajectory]
kind = "steps"
start = [0.0, 0.0, -1.0]

[[trajectory.steps]]
t = 1.0
position = [0.0, 4.0, -3.0]
yaw_deg = 30.0
"""


def write(tmp_path: Path, text: str, name: str = "f.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def edit(text: str, old: str, new: str) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


def refused(tmp_path: Path, text: str, **kw) -> FlightFileError:
    p = write(tmp_path, text)
    with pytest.raises(FlightFileError) as ei:
        load_flight(p, **kw)
    err = ei.value
    assert str(err).startswith(f"{p}: {err.key}: ")
    assert "\n" not in str(err)
    return err


# --------------------------------------------------------------------- shipped flights
@pytest.mark.parametrize("name, yaw, start, final, sat", [
    ("yaw30", 30.0, (0, 0, -1), (0, 4, -3), 1.0),      # (6.5) from 1 m up: y + 4, z - 2
    ("yaw120", 120.0, (0, 0, -1), (0, 4, -3), 1.0),
    ("yaw90_sat70", 90.0, (0, -2, -0.5), (0, 2, -2.5), 0.7),   # (6.10)-(6.11), 70 %
    ("yaw135", 135.0, (0, -2, -0.5), (0, 2, -2.5), 1.0),
])
def test_yaw_step_flights_are_the_thesis_experiments(name, yaw, start, final, sat):
    cfg = load_flight(FLIGHTS / f"{name}.toml")
    assert cfg.flight.name == name
    c = cfg.control
    assert (c.law, c.feedforward, c.attitude_rule) == ("hierarchical", True, "lee")
    assert c.command_filter.omega_n == 30.0
    assert c.hierarchical.K_r == (3.0, 3.0, 17.0)                  # Table 6.4
    np.testing.assert_allclose(c.hierarchical.K_bar, (10.0, 10.0, 3.0))  # Table 6.3
    g = c.geodesic
    assert (g.k_max, g.k_min, g.k2, g.feedforward_mask) == (3.0, 0.01, 5.0, (1, 1, 0))  # (6.4)
    tr = cfg.trajectory
    assert tr.kind == "steps" and tr.start == start and tr.start_yaw_deg == 0.0
    assert tr.smoothing == 0.0 and tr.yaw_smoothing == 0.0                 # ideal steps
    assert len(tr.steps) == 1
    st = tr.steps[0]
    assert (st.t, st.position, st.yaw_deg) == (1.0, final, yaw)
    assert np.allclose(np.subtract(final, start), (0, 4, -2))          # 4 m east, 2 m up
    assert cfg.flight.duration - st.t >= 8.0                            # time to settle
    assert cfg.mock.saturation == sat and cfg.mock.integrator == "antx"
    assert cfg.link.url == "udpin://0.0.0.0:14540"
    assert cfg.airframe is not None and cfg.airframe.mass == pytest.approx(0.31)
    # Table 6.4 has two equal eigenvalues: a warning, not an error; one short line (it opens
    # every hierarchical flight), the long form for the flight log
    (w,) = cfg.warnings
    assert w.endswith("control.hierarchical.K_r: warning: equal eigenvalues [3, 3, 17] (Prop. 2.2 only warns; "
                      "see the log)")
    assert len(w) - len(cfg.path) < 110
    (d,) = cfg.warning_details
    assert "Proposition 2.2 assumes distinct eigenvalues" in d and "locally exponentially stable" in d


@pytest.mark.parametrize("tag, omega, omega_n", [("1p5", 1.5, 20.0), ("2p0", 2.0, 20.0), ("2p5", 2.5, 30.0)])
def test_circle_flights(tag, omega, omega_n):
    for suffix, ff in (("", True), ("_noff", False)):
        cfg = load_flight(FLIGHTS / f"circle_{tag}{suffix}.toml", load_airframe=False)
        ci = cfg.trajectory.circle
        assert cfg.trajectory.kind == "circle"
        assert ci.center == (0.0, 0.0, -1.5) and ci.radius == 1.0 and ci.omega == omega
        assert cfg.control.command_filter.omega_n == omega_n
        assert cfg.control.feedforward is ff and cfg.control.law == "hierarchical"
        assert cfg.trajectory.start == pytest.approx((1.0, 0.0, -1.5))  # the circle's first point
        assert cfg.flight.duration - ci.spinup >= 10.0


def test_feedforward_override_equals_the_noff_file():
    a = load_flight(FLIGHTS / "circle_2p5.toml", {"feedforward": False}, load_airframe=False)
    b = load_flight(FLIGHTS / "circle_2p5_noff.toml", load_airframe=False)
    assert a.to_dict()["control"] == b.to_dict()["control"]
    assert a.to_dict()["trajectory"] == b.to_dict()["trajectory"]


# --------------------------------------------------------------------- key table and docs
def test_doc_lists_every_key_and_is_up_to_date():
    doc = (ROOT / "docs" / "flight_schema.md").read_text()
    for k in KEYS:
        assert f"`{k.name}`" in doc, k.name
    block = doc.split("<!-- KEYS:BEGIN")[1].split("\n", 1)[1].split("<!-- KEYS:END -->")[0]
    assert block.strip() == keys_markdown().strip()
    for name in OVERRIDES:
        assert f"`{name}`" in doc


def test_every_key_has_doc_and_a_default_file_of_every_key_loads(tmp_path):
    names = [k.name for k in KEYS]
    assert len(names) == len(set(names))
    for k in KEYS:
        assert k.help and k.type
        assert k.name.rsplit(".", 1)[0] in SECTIONS
    # a file that sets every key with a default to that default is the same flight
    base = tomllib.loads(MINIMAL)
    full = tomllib.loads(MINIMAL)
    for k in KEYS:
        if k.required or k.default is None or "[]" in k.name or k.name.startswith(
                ("trajectory.circle.", "trajectory.lemniscate.", "trajectory.csv.", "excitation.")):
            continue  # (circle / lemniscate / csv keys belong to their kind; [excitation] needs its axis)
        parts = k.name.split(".")
        t = full
        for part in parts[:-1]:
            t = t.setdefault(part, {})
        if parts[-1] not in t:
            t[parts[-1]] = list(k.default) if isinstance(k.default, tuple) else k.default
    a = load_flight(write(tmp_path, MINIMAL, "a.toml"), load_airframe=False)
    b = load_flight(write(tmp_path, to_toml(full), "b.toml"), load_airframe=False)
    assert a == b
    assert base != full


def gains_doc(K_bar=(12.0, 12.0, 4.0), K_r=None):
    """A gains document as `offboard tune` writes it (meta and weight sub-tables included)."""
    K_r = K_r or tuple(sum(K_bar) - 2 * k for k in K_bar)
    doc = {"meta": {"tuning_file": "tuning/antx.toml", "seed": 1}}
    for i, (ax, kp, ki, kd, n) in enumerate((("roll", 0.05, 0.04, 0.001, 100.0), ("pitch", 0.05, 0.03, 0.001, 100.0),
                                            ("yaw", 0.08, 0.3, 0.002, 90.0))):
        doc[ax] = {"Kp": kp, "Ki": ki, "Kd": kd, "N": n, "K_bar": K_bar[i], "K_r": K_r[i], "J": 0.9,
                   "W_S": {"dc": 1e-4, "freq": 21.0, "mag": 1.0, "hf": 1.7}}
    doc["px4"] = {"MC_ROLLRATE_P": 0.05}
    return doc


def test_flown_file_round_trip(tmp_path):
    from offboard.tuning.gains import write_gains

    gains = write_gains(gains_doc(), tmp_path / "g.toml")
    ov = {"law": "geodesic", "feedforward": False, "saturation": 0.7, "seed": 7, "speed": 2.0,
          "lockstep": True, "url": "udpout://127.0.0.1:14580", "transport": "mavsdk", "gains": str(gains)}
    cfg = load_flight(FLIGHTS / "yaw135.toml", ov, load_airframe=False)
    assert cfg.control.law == "geodesic" and cfg.control.feedforward is False
    assert (cfg.mock.saturation, cfg.mock.seed, cfg.mock.speed, cfg.mock.lockstep) == (0.7, 7, 2.0, True)
    assert (cfg.link.url, cfg.link.transport) == ("udpout://127.0.0.1:14580", "mavsdk")
    assert cfg.overrides["control.law"] == "geodesic" and len(cfg.overrides) == len(ov)
    # gains file: inner gains replaced, K_r = tr(K_bar) I - 2 K_bar = 28 - 2 (12, 12, 4)
    assert cfg.control.inner.Kp == (0.05, 0.05, 0.08) and cfg.control.inner.N == (100.0, 100.0, 90.0)
    assert cfg.control.hierarchical.K_r == pytest.approx((4.0, 4.0, 20.0))
    assert cfg.control.hierarchical.source == "gains file"
    assert any("replaced by the gains file" in w for w in cfg.warnings)
    text = cfg.to_toml()
    assert "Overrides applied" in text and "control.gains" not in tomllib.loads(text)["control"]
    flown = write(tmp_path, text, "flight.toml")
    gains.unlink()  # the flown file does not need the gains file any more
    again = load_flight(flown, load_airframe=False)
    assert again == cfg and again.overrides == {}


def test_kbar_is_converted_to_table_6_4(tmp_path):
    text = edit(MINIMAL, "K_r = [3.0, 3.0, 17.0]", "K_bar = [10.0, 10.0, 3.0]")
    cfg = load_flight(write(tmp_path, text), load_airframe=False)
    assert cfg.control.hierarchical.K_r == pytest.approx((3.0, 3.0, 17.0))
    assert cfg.control.hierarchical.source == "K_bar"


def test_distinct_eigenvalues_only_warn_and_full_matrix_accepted(tmp_path):
    text = edit(MINIMAL, "K_r = [3.0, 3.0, 17.0]", "K_r = [[4.0, 1.0, 0.0], [1.0, 5.0, 0.0], [0.0, 0.0, 7.0]]")
    cfg = load_flight(write(tmp_path, text), load_airframe=False)
    assert cfg.warnings == ()
    M = cfg.control.hierarchical.K_r_matrix
    np.testing.assert_allclose(np.asarray(cfg.control.hierarchical.K_bar), (np.trace(M) * np.eye(3) - M) / 2)


# --------------------------------------------------------------------- errors
@pytest.mark.parametrize("old, new, key, reason", [
    ('name = "t"\n', "", "flight.name", "missing required key"),
    ("duration = 5.0", 'duration = "5"', "flight.duration", "expected a number, got string '5'"),
    ("duration = 5.0", "duration = -1.0", "flight.duration", "out of range (0, 3600]"),
    ("omega_n = 30.0", "omega_n = 30.0\nomega = 3.0", "control.command_filter.omega", "did you mean 'omega_n'"),
    ('law = "hierarchical"', 'law = "pid"', "control.law", "unknown law 'pid'"),
    ('law = "hierarchical"', 'law = "hierarchical"\nfeedfoward = true', "control.feedfoward",
     "did you mean 'feedforward'"),
    ("[control.command_filter]", "[control.comand_filter]", "control.comand_filter", "unknown key"),
    ("K_r = [3.0, 3.0, 17.0]", "K_r = [3.0, 3.0, -3.0]", "control.hierarchical.K_r", "Proposition 2.2"),
    ("K_r = [3.0, 3.0, 17.0]", "K_r = [-3.0, 1.0, 2.0]", "control.hierarchical.K_r", "not positive definite"),
    ("K_r = [3.0, 3.0, 17.0]", "K_r = [[4.0, 1.0, 0.0], [0.0, 5.0, 0.0], [0.0, 0.0, 7.0]]",
     "control.hierarchical.K_r", "not symmetric"),
    ("K_r = [3.0, 3.0, 17.0]", "K_r = [3.0, 17.0]", "control.hierarchical.K_r", "expected a list of 3 numbers"),
    ("K_r = [3.0, 3.0, 17.0]", "K_r = [3.0, 3.0, 17.0]\nK_bar = [10.0, 10.0, 3.0]", "control.hierarchical", "not both"),
    ("K_r = [3.0, 3.0, 17.0]", "", "control.hierarchical", "missing K_r or K_bar"),
    ("K_r = [3.0, 3.0, 17.0]", "K_bar = [10.0, 0.0, 3.0]", "control.hierarchical.K_bar[1]", "out of range"),
    ('kind = "steps"', 'kind = "spiral"', "trajectory.kind", "unknown kind 'spiral'"),
    ("t = 1.0", "t = 6.0", "trajectory.steps[0].t", "not before the end of the experiment"),
    ("position = [0.0, 4.0, -3.0]", "position = [0.0, 9.0, -3.0]", "trajectory.steps[0].position", "geofence"),
    ("start = [0.0, 0.0, -1.0]", "start = [0.0, 0.0, 0.0]", "trajectory.start", "not above the ground"),
    ("yaw_deg = 30.0", "yaw_deg = 30.0\nyaw = 1.0", "trajectory.steps[0].yaw", "did you mean 'yaw_deg'"),
    ("[flight]", '[link]\nurl = "udp://0.0.0.0:14540"\n\n[flight]', "link.url", "bad URL"),
    ("[flight]", '[link]\nurl = "udpin://0.0.0.0:99999"\n\n[flight]', "link.url", "port 99999"),
    ("[flight]", '[link]\nurl = "serial:///dev/ttyS1:12345"\n\n[flight]', "link.url", "baud rate 12345"),
    ("[flight]", '[link]\ntransport = "ros"\n\n[flight]', "link.transport", "unknown transport 'ros'"),
    ('name = "t"', 'name = "t"\nairframe = "nope.toml"', "flight.airframe", "not found"),
    ('law = "hierarchical"', 'law = "hierarchical"\ngains = "missing_gains.toml"', "control.gains", "not found"),
    ("[flight]", "[mock]\nsaturation = 1.5\n\n[flight]", "mock.saturation", "out of range (0, 1]"),
    ("[flight]", "[mock]\nnoise = 1\n\n[flight]", "mock.noise", "expected true or false"),
    ("[flight]", "[safety]\nmax_tilt_deg = 40.0\n\n[flight]", "safety.max_tilt_deg", "does not exceed"),
    ("[[trajectory.steps]]", "[[trajectory.stepz]]", "trajectory.stepz", "did you mean 'steps'"),
    ("[[trajectory.steps]]\nt = 1.0\nposition = [0.0, 4.0, -3.0]\nyaw_deg = 30.0\n", "steps = 3\n",
     "trajectory.steps", "expected an array of tables"),
])
def test_refused_files_name_file_key_and_reason(tmp_path, old, new, key, reason):
    err = refused(tmp_path, edit(MINIMAL, old, new), load_airframe=False)
    assert err.key == key, str(err)
    assert reason in err.reason, str(err)


def test_toml_syntax_and_missing_file(tmp_path):
    err = refused(tmp_path, MINIMAL + "\nbroken =\n")
    assert err.key == "file" and "not valid TOML" in err.reason and "line" in err.reason
    with pytest.raises(FlightFileError, match="flight file not found"):
        load_flight(tmp_path / "nope.toml")


def test_override_is_validated_and_named(tmp_path):
    p = write(tmp_path, MINIMAL)
    with pytest.raises(FlightFileError) as ei:
        load_flight(p, {"law": "lqr"}, load_airframe=False)
    assert ei.value.key == "control.law" and ei.value.reason.endswith("(from --law)")
    with pytest.raises(FlightFileError) as ei:
        load_flight(p, {"saturation": 0.0}, load_airframe=False)
    assert ei.value.key == "mock.saturation" and "(from --saturation)" in ei.value.reason
    with pytest.raises(FlightFileError) as ei:
        load_flight(p, {"colour": "red"}, load_airframe=False)
    assert ei.value.key == "--colour"
    # None means "not given"
    assert load_flight(p, {"law": None}, load_airframe=False).control.law == "hierarchical"


def test_geodesic_law_does_not_need_hierarchical_gains(tmp_path):
    text = edit(edit(MINIMAL, "K_r = [3.0, 3.0, 17.0]", ""), 'law = "hierarchical"', 'law = "geodesic"')
    cfg = load_flight(write(tmp_path, text), load_airframe=False)
    assert cfg.control.hierarchical is None
    with pytest.raises(FlightFileError, match="missing K_r or K_bar"):
        load_flight(tmp_path / "f.toml", {"law": "hierarchical"}, load_airframe=False)


def _drop(doc, axis, key):
    del doc[axis][key]
    return doc


def _set(doc, axis, key, value):
    doc[axis][key] = value
    return doc


@pytest.mark.parametrize("doc, key, reason", [
    ({"roll": gains_doc()["roll"]}, "pitch", "missing table"),
    (_drop(gains_doc(), "yaw", "N"), "yaw.N", "missing"),
    (_set(gains_doc(), "roll", "Kp", "a"), "roll.Kp", "not a number"),
    (_set(gains_doc(), "pitch", "K_bar", -1.0), "pitch.K_bar", "must be > 0"),
    (gains_doc(K_r=(3.0, 3.0, 17.0)), "K_r", "disagrees with K_bar"),
    ("not toml [", "file", "not valid TOML"),
])
def test_bad_gains_files(tmp_path, doc, key, reason):
    from offboard.tuning.gains import dumps_gains

    g = write(tmp_path, doc if isinstance(doc, str) else dumps_gains(doc), "gains.toml")
    p = write(tmp_path, MINIMAL)
    with pytest.raises(FlightFileError) as ei:
        load_flight(p, {"gains": str(g)}, load_airframe=False)
    assert ei.value.key == key and reason in ei.value.reason, str(ei.value)
    assert ei.value.path == str(g)   # the error names the gains file


def test_airframe_refused_by_load_airframe(tmp_path):
    write(tmp_path, '[body]\nmass = 0.31\n', "af.toml")
    err = refused(tmp_path, edit(MINIMAL, 'name = "t"', 'name = "t"\nairframe = "af.toml"'))
    assert err.key == "flight.airframe" and "airframe refused" in err.reason and "af.toml" in err.reason


def test_parse_url():
    u = parse_url("udpin://0.0.0.0:14540")
    assert (u.scheme, u.host, u.port, u.pymavlink()) == ("udpin", "0.0.0.0", 14540, "udpin:0.0.0.0:14540")
    u = parse_url("serial:///dev/ttyS1:921600")
    assert (u.scheme, u.device, u.baud) == ("serial", "/dev/ttyS1", 921600)
    assert parse_url("tcpout://[::1]:5760").host == "::1"
    for bad in ("udpin://:14540", "udpin://host", "udpout://h:0", "tcpout://h:0", "14540", "serial://ttyS1:57600",
                "http://x:1", "udp://h:1", "serial:///dev/ttyS1"):
        with pytest.raises(ValueError):
            parse_url(bad)
    # port 0 only for a listener (bind(2): the kernel picks); a flight file refuses it (test_one_of_each)
    assert parse_url("udpin://h:0").port == 0


# --------------------------------------------------------------------- `offboard check`
BAD_FILES = {
    # name: (edit old, edit new, key expected in the message)
    "missing": ("duration = 5.0\n", "", "flight.duration"),
    "type": ("omega_n = 30.0", 'omega_n = "fast"', "control.command_filter.omega_n"),
    "prop22": ("K_r = [3.0, 3.0, 17.0]", "K_r = [1.0, 1.0, -1.0]", "control.hierarchical.K_r"),
    "law": ('law = "hierarchical"', 'law = "lqr"', "control.law"),
    "unknown": ("[trajectory]", "[trajectory]\nstart_yaw = 10.0", "trajectory.start_yaw"),
    "url": ("[flight]", '[link]\nurl = "udpin//0.0.0.0:14540"\n\n[flight]', "link.url"),
}


def test_offboard_check_command(tmp_path):
    assert OFFBOARD.exists(), OFFBOARD
    procs = {}
    for name, (old, new, key) in BAD_FILES.items():
        p = write(tmp_path, edit(MINIMAL, old, new), f"{name}.toml")
        procs[name] = (p, key, subprocess.Popen([str(OFFBOARD), "check", str(p)], stdout=subprocess.PIPE,
                                                stderr=subprocess.PIPE, text=True))
    good = subprocess.Popen([str(OFFBOARD), "check", str(FLIGHTS / "yaw135.toml"), "--law", "geodesic",
                             "--saturation", "0.7"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for name, (p, key, proc) in procs.items():
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 2, (name, out, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1, (name, err)
        assert lines[0].startswith(f"offboard check: error: {p}: {key}: "), (name, lines[0])
        assert out == ""
    out, err = good.communicate(timeout=60)
    assert good.returncode == 0, err
    assert re.search(r"law\s+geodesic, feedforward on", out)
    assert "K_r = [3, 3, 17]" in out and "mock        saturation 0.7" in out
    assert "step      t = 1 s -> [0, 2, -2.5] m, yaw 135 deg" in out
    assert "overrides   control.law = \"geodesic\", mock.saturation = 0.7" in out
    assert err == ""  # (the Prop. 2.2 "distinct" warning concerns the hierarchical law only)
    assert out.strip().endswith("yaw135.toml: OK")


def test_relative_paths_are_taken_from_the_flight_file_folder(tmp_path, monkeypatch):
    from offboard.tuning.gains import write_gains
    from offboard.vehicles.airframe import default_airframe_path

    sub = tmp_path / "flights"
    sub.mkdir()
    write_gains(gains_doc(), tmp_path / "gains" / "g.toml")
    (tmp_path / "af.toml").write_text(default_airframe_path().read_text())
    text = edit(MINIMAL, 'law = "hierarchical"', 'law = "hierarchical"\ngains = "../gains/g.toml"')
    text = edit(text, 'name = "t"', 'name = "t"\nairframe = "../af.toml"')
    monkeypatch.chdir(tmp_path / "gains")     # not where the paths are relative to
    cfg = load_flight(write(sub, text))
    assert cfg.gains_path == str((tmp_path / "gains" / "g.toml").resolve())
    assert cfg.flight.airframe == str((tmp_path / "af.toml").resolve()) and cfg.airframe.mass == pytest.approx(0.31)
    assert cfg.control.inner.Kp == (0.05, 0.05, 0.08)


# --------------------------------------------------------------------- waypoints, csv, lemniscate
WAYPOINTS = MINIMAL.split("[[trajectory.steps]]")[0].replace('kind = "steps"', 'kind = "waypoints"') + """
[[trajectory.waypoints]]
t = 2.0
position = [1.0, 0.0, -1.0]

[[trajectory.waypoints]]
position = [1.0, 1.0, -1.5]
yaw_deg = 30.0
"""
LEMNISCATE = MINIMAL.split("[trajectory]")[0] + """[trajectory]
kind = "lemniscate"

[trajectory.lemniscate]
center = [0.0, 0.0, -1.5]
half_length = 1.0
omega = 1.0
yaw_deg = 10.0
"""
CSV_FLIGHT = MINIMAL.split("[trajectory]")[0] + """[trajectory]
kind = "csv"

[trajectory.csv]
file = "path.csv"
"""
CSV_TEXT = "# a planner's export\nt,x,y,z,yaw_deg\n" + "".join(
    f"{0.5 * i:g},{0.1 * i:g},0,-1.5,{2.0 * i:g}\n" for i in range(5)) + "2.5,0.4,0,-1.5,8\n"


def test_waypoints_resolved_times_and_round_trip(tmp_path):
    cfg = load_flight(write(tmp_path, WAYPOINTS), load_airframe=False)
    w = cfg.trajectory.waypoints
    assert [x.position for x in w] == [(1.0, 0.0, -1.0), (1.0, 1.0, -1.5)]
    assert [x.yaw_deg for x in w] == [0.0, 30.0]
    # the second is timed by trajectory.waypoint_speed (0.5 m/s): sqrt(1.25) m / 0.5 m/s after 2 s
    assert w[1].t == pytest.approx(2.0 + math.sqrt(1.25) / 0.5)
    again = load_flight(write(tmp_path, cfg.to_toml(), "flown.toml"), load_airframe=False)
    assert again == cfg
    assert "waypoint  t = 2 s -> [1, 0, -1] m" in cfg.summary()


def test_lemniscate_defaults_and_start(tmp_path):
    cfg = load_flight(write(tmp_path, LEMNISCATE), load_airframe=False)
    le = cfg.trajectory.lemniscate
    assert le.half_width == 0.5  # Gerono's own, half_length / 2
    assert cfg.trajectory.start == (0.0, 0.0, -1.5)
    assert cfg.trajectory.start_yaw_deg == 10.0
    assert load_flight(write(tmp_path, cfg.to_toml(), "flown.toml"), load_airframe=False) == cfg


def test_csv_read_relative_to_the_flight_file(tmp_path, monkeypatch):
    (tmp_path / "path.csv").write_text(CSV_TEXT)
    monkeypatch.chdir("/")
    cfg = load_flight(write(tmp_path, CSV_FLIGHT), load_airframe=False)
    d = cfg.trajectory.csv
    assert d.file == str(tmp_path / "path.csv")
    assert d.rows == 6 and d.columns == ("t", "x", "y", "z", "yaw_deg")
    np.testing.assert_allclose(d.yaw, np.radians([0, 2, 4, 6, 8, 8]))
    assert cfg.trajectory.start == (0.0, 0.0, -1.5)
    assert load_flight(write(tmp_path, cfg.to_toml(), "flown.toml"), load_airframe=False) == cfg


@pytest.mark.parametrize("text, key, reason", [
    (WAYPOINTS.replace("t = 2.0\n", "t = 2.0\nspeed = 1.0\n"), "trajectory.waypoints[0].speed",
     "give t or speed, not both"),
    (WAYPOINTS.replace("t = 2.0", "t = 6.0"), "trajectory.waypoints[0].t",
     "6 s is after the end of the experiment (flight.duration = 5 s)"),
    (WAYPOINTS.replace("position = [1.0, 1.0, -1.5]\nyaw_deg = 30.0", "t = 2.001\nposition = [1.0, 1.0, -1.5]"),
     "trajectory.waypoints[1].t", "is not at least one control period (0.004 s) after the previous point (2 s)"),
    (WAYPOINTS.replace("position = [1.0, 1.0, -1.5]\nyaw_deg = 30.0", "position = [1.0, 0.0, -1.0]"),
     "trajectory.waypoints[1]", "the same position and yaw as the previous point: give t to hold there"),
    (WAYPOINTS.replace("t = 2.0\nposition = [1.0, 0.0, -1.0]", "t = 2.0"), "trajectory.waypoints[0]",
     "a waypoint needs position and/or yaw_deg"),
    # 2 m in 0.3 s: the spline asks a tilt far beyond 45 deg
    (WAYPOINTS.replace("t = 2.0\nposition = [1.0, 0.0, -1.0]", "t = 0.3\nposition = [2.0, 0.0, -1.0]"),
     "trajectory.waypoints[0]", "a tilt of"),
    # a dive close to the ground: the spline overshoots below z = -0.1 between the waypoints
    # (measured: z reaches +0.06 m between the two, 21 cm past the first waypoint)
    (WAYPOINTS.replace("[1.0, 0.0, -1.0]", "[1.0, 0.0, -0.15]").replace("[1.0, 1.0, -1.5]", "[1.0, 1.0, -1.0]")
     .replace("yaw_deg = 30.0", "t = 3.0"), "trajectory.waypoints[", "not above the ground"),
    (MINIMAL.replace("[[trajectory.steps]]", "[[trajectory.waypoints]]"), "trajectory.waypoints",
     "[[trajectory.waypoints]] is only used with kind = \"waypoints\" (kind = 'steps')"),
    (MINIMAL.split("[[trajectory.steps]]")[0].replace('kind = "steps"', 'kind = "waypoints"'),
     "trajectory.waypoints", "needs at least one [[trajectory.waypoints]]"),
    (LEMNISCATE.replace("omega = 1.0", "omega = 0.0"), "trajectory.lemniscate.omega", "must not be 0"),
    (LEMNISCATE.replace("omega = 1.0", "omega = 4.0"), "trajectory.lemniscate", "a tilt of"),
    (LEMNISCATE.replace("omega = 1.0", "omega = 1.0\nspinup = 5.0"), "trajectory.lemniscate.spinup",
     "5 s is not shorter than flight.duration = 5 s"),
    (LEMNISCATE.replace('kind = "lemniscate"', 'kind = "lemniscate"\nstart = [0.0, 1.0, -1.5]'),
     "trajectory.start", "is not the lemniscate's first point (its centre) [0, 0, -1.5]"),
    (LEMNISCATE.replace("half_length = 1.0", "half_length = 6.5").replace("omega = 1.0", "omega = 0.3"),
     "trajectory.lemniscate",
     "outside the geofence"),
    (LEMNISCATE.replace("[trajectory.lemniscate]\ncenter", "[trajectory.lemniscate]\ncentre"),
     "trajectory.lemniscate.centre", "unknown key in [trajectory.lemniscate] (did you mean 'center'?)"),
    (LEMNISCATE.split("[trajectory.lemniscate]")[0], "trajectory.lemniscate", "missing table"),
])
def test_new_kinds_refused_with_file_key_reason(tmp_path, text, key, reason):
    err = refused(tmp_path, text, load_airframe=False)
    assert err.key.startswith(key), str(err)
    assert reason in err.reason, str(err)


@pytest.mark.parametrize("csv_text, reason", [
    (None, "not found"),
    ("", "empty (expected a header line"),
    ("t,x,y,z,yaw\n0,0,0,-1,0\n", "1 data row(s); at least 2 are needed"),
    ("t,x,y,zz\n", "unknown column 'zz'"),
    ("t,x,y,y\n", "column 'y' appears twice"),
    ("t,x,y\n", "missing column 'z'"),
    ("t,x,y,z,yaw,yaw_deg\n", "give yaw (rad) or yaw_deg, not both"),
    ("t,x,y,z,vx,vy,vz\n", "columns vx, vy, vz without ax, ay, az"),
    ("t,x,y,z\n0,0,0,-1\n1,0,0\n", "line 3: 3 values, the header has 4 columns"),
    ("t,x,y,z\n0,0,0,-1\n1,0,abc,-1\n", "line 3: y: 'abc' is not a number"),
    ("t,x,y,z\n0,0,0,-1\n1,0,nan,-1\n", "line 3: y: must be finite"),
    ("t,x,y,z\n0,0,0,-1\n1,0,inf,-1\n", "line 3: y: must be finite"),
    ("t,x,y,z\n0,0,0,-1\n1,0,0,-1\n1,0,0,-1\n", "t is not strictly increasing: row 3 (t = 1 s)"),
    ("t,x,y,z,vx,vy,vz,ax,ay,az\n0,0,0,-1,0,0,0,0,0,0\n" + "".join(
        f"{i},0,{0.5 * i},-1,0,0.5,0,0,0,0\n" for i in range(1, 4)), "moving at 0.5 m/s"),
    ("t,x,y,z\n0,0,0,-1\n0.5,3,0,-1\n5,3,0,-1\n", "a tilt of"),
    ("t,x,y,z\n0,0,0,-1\n7200,0,0,-1\n", "spans 7200 s, more than 1 h"),
    # hostile values: an overflow in the spline crashed `offboard check` with a scipy traceback
    ("t,x,y,z\n0,0,0,-1\n1,1e308,0,-1\n2,-1e308,0,-1\n", "line 3: x: 1e+308 is beyond +-10000"),
])
def test_csv_refused_with_file_key_line_reason(tmp_path, csv_text, reason):
    if csv_text is not None:
        (tmp_path / "path.csv").write_text(csv_text)
    err = refused(tmp_path, CSV_FLIGHT, load_airframe=False)
    assert err.key == "trajectory.csv.file", str(err)
    assert reason in err.reason, str(err)
    if csv_text is not None:
        assert str(tmp_path / "path.csv") in err.reason


def test_csv_size_and_row_limits(tmp_path, monkeypatch):
    import offboard.flight.config as config

    (tmp_path / "path.csv").write_text("t,x,y,z\n" + "".join(f"{i * 0.01:.2f},0,0,-1\n" for i in range(50)))
    monkeypatch.setattr(config, "CSV_MAX_ROWS", 20)
    err = refused(tmp_path, CSV_FLIGHT, load_airframe=False)
    assert "more than the 20 rows allowed" in err.reason
    monkeypatch.setattr(config, "CSV_MAX_BYTES", 100)
    err = refused(tmp_path, CSV_FLIGHT, load_airframe=False)
    assert "larger than" in err.reason


@pytest.mark.parametrize("name, kind", [("waypoints_box", "waypoints"), ("waypoints_speed", "waypoints"),
                                        ("lemniscate", "lemniscate"), ("csv_helix", "csv")])
def test_shipped_trajectory_flights_load_with_the_airframe(name, kind):
    cfg = load_flight(FLIGHTS / f"{name}.toml")
    assert cfg.trajectory.kind == kind
    assert cfg.trajectory.has_feedforward
    assert cfg.flight.name == name


# --------------------------------------------------------------------- [excitation] (issue 18)
EXCITATION = MINIMAL.split("[[trajectory.steps]]")[0].replace('kind = "steps"', 'kind = "hover"') + """
[excitation]
axis = "yaw"
amplitude = 0.5
"""


def test_excitation_signal_is_built_at_load_at_the_control_rate(tmp_path):
    from offboard.ident import signals

    cfg = load_flight(write(tmp_path, EXCITATION), load_airframe=False)
    e = cfg.excitation
    assert (e.axis, e.index, e.signal, e.clock_period, e.bits, e.seed) == ("yaw", 2, "prbs", 0.02, 10, 1)
    assert (e.start, e.duration, e.dt) == (0.0, 5.0, 0.004)
    assert e.values.shape == (1250,)
    np.testing.assert_array_equal(e.values, signals.prbs(5.0, 0.004, 0.02, 0.5, bits=10, seed=1))
    assert e.at(0.0) == e.values[0] and e.at(4.996) == e.values[-1] and e.at(5.0) == 0.0 and e.at(-0.004) == 0.0
    assert "excitation  prbs on yaw, amplitude 0.5 rad/s" in cfg.summary()
    # the file as flown reads back to the same flight and signal
    again = load_flight(write(tmp_path, cfg.to_toml(), "flown.toml"), load_airframe=False)
    assert again == cfg
    np.testing.assert_array_equal(again.excitation.values, e.values)
    # without the table: none
    assert load_flight(write(tmp_path, MINIMAL, "m.toml"), load_airframe=False).excitation is None

    ms = EXCITATION.replace("amplitude = 0.5", 'amplitude = 0.3\nsignal = "multisine"\nf_lo = 0.5\n'
                            "f_hi = 3.0\nstart = 1.0\nduration = 4.0\nperiod = 2.0")
    e = load_flight(write(tmp_path, ms, "ms.toml"), load_airframe=False).excitation
    np.testing.assert_array_equal(e.values, signals.multisine(4.0, 0.004, 0.5, 3.0, 0.3, period=2.0))
    assert abs(e.values).max() == pytest.approx(0.3) and e.at(0.996) == 0.0 and e.at(1.0) == e.values[0]
    d = EXCITATION.replace("amplitude = 0.5", 'amplitude = 0.2\nsignal = "3211"\nunit = 0.2\naxis = "roll"')
    d = d.replace('axis = "yaw"\n', "")
    e = load_flight(write(tmp_path, d, "d.toml"), load_airframe=False).excitation
    assert e.index == 0 and e.values.shape == (1250,)
    np.testing.assert_array_equal(e.values[:350], signals.doublet_3211(0.004, 0.2, 0.2))
    assert not e.values[350:].any()
    # torque mode: the amplitude is a normalized torque, bounded by 0.25
    tq = EXCITATION.replace('law = "hierarchical"', 'law = "hierarchical"\nsetpoint_mode = "torque"')
    tq = tq.replace("amplitude = 0.5", "amplitude = 0.05")
    cfg = load_flight(write(tmp_path, tq, "tq.toml"), load_airframe=False)
    assert cfg.excitation.amplitude == 0.05 and "amplitude 0.05 normalized torque" in cfg.summary()


@pytest.mark.parametrize("old, new, key, reason", [
    ('axis = "yaw"', 'axis = "yawn"', "excitation.axis", "unknown axis 'yawn' (expected one of: roll, pitch, yaw)"),
    ('axis = "yaw"\n', "", "excitation.axis", "missing required key"),
    ("amplitude = 0.5", 'amplitude = 0.5\nsignal = "chirp"', "excitation.signal", "unknown signal 'chirp'"),
    # safety.max_rate_deg_s = 900 deg/s: a quarter is 3.927 rad/s
    ("amplitude = 0.5", "amplitude = 4.0", "excitation.amplitude",
     "4 rad/s exceeds safety.max_rate_deg_s / 4 = 3.927 rad/s (body_rate mode)"),
    ("amplitude = 0.5", "amplitude = -0.5", "excitation.amplitude", "out of range (0, inf)"),
    ("amplitude = 0.5", "amplitude = 0.5\nduration = 4.5\nstart = 1.0", "excitation.duration",
     "start + duration = 5.5 s runs past the experiment (flight.duration = 5 s)"),
    ("amplitude = 0.5", "amplitude = 0.5\nstart = 5.0", "excitation.start", "is not before the end of the experiment"),
    ("amplitude = 0.5", "amplitude = 0.5\nclock_period = 0.01", "excitation.clock_period",
     "0.01 s is not a whole number (>= 1) of control periods (0.004 s)"),
    ("amplitude = 0.5", "amplitude = 0.5\nclock_period = 0.002", "excitation.clock_period", "not a whole number"),
    ("amplitude = 0.5", "amplitude = 0.5\nbits = 17", "excitation.bits", "out of range [3, 16]"),
    # control.rate_hz = 250: Nyquist 125 Hz
    ("amplitude = 0.5", 'amplitude = 0.5\nsignal = "multisine"\nf_hi = 130.0', "excitation.f_hi",
     "130 Hz is not below the Nyquist frequency of the control rate (125 Hz)"),
    ("amplitude = 0.5", 'amplitude = 0.5\nsignal = "multisine"\nf_lo = 3.0\nf_hi = 2.0', "excitation.f_lo",
     "3 Hz exceeds excitation.f_hi = 2 Hz"),
    ("amplitude = 0.5", 'amplitude = 0.5\nsignal = "multisine"\nf_lo = 0.1\nf_hi = 0.15\nperiod = 2.0',
     "excitation.period", "no harmonic of 1/period = 0.5 Hz"),
    ("amplitude = 0.5", 'amplitude = 0.5\nsignal = "multisine"\nperiod = 6.0', "excitation.period",
     "longer than excitation.duration = 5 s"),
    ("amplitude = 0.5", 'amplitude = 0.5\nsignal = "3211"\nunit = 1.0', "excitation.unit",
     "the 3-2-1-1 lasts 7 units = 7 s, longer than excitation.duration = 5 s"),
    ("amplitude = 0.5", "amplitude = 0.5\nclock_periods = 0.02", "excitation.clock_periods",
     "unknown key in [excitation] (did you mean 'clock_period'?)"),
    ('law = "hierarchical"', 'law = "hierarchical"\nsetpoint_mode = "torque"', "excitation.amplitude",
     "0.5 (normalized torque, torque mode) exceeds 0.25"),
])
def test_bad_excitation_keys_refused(tmp_path, old, new, key, reason):
    text = EXCITATION.replace("[excitation]", "[excitation]", 1)
    if old.startswith("law"):
        text = text.replace(old, new, 1)
    else:
        head, tail = text.split("[excitation]")
        text = head + "[excitation]" + tail.replace(old, new, 1)
    err = refused(tmp_path, text, load_airframe=False)
    assert err.key == key, str(err)
    assert reason in err.reason, str(err)


@pytest.mark.parametrize("axis", ["roll", "pitch", "yaw"])
def test_shipped_identification_flights(axis):
    cfg = load_flight(FLIGHTS / f"ident_{axis}.toml")
    e = cfg.excitation
    assert cfg.flight.name == f"ident_{axis}" and cfg.trajectory.kind == "hover"
    assert cfg.control.setpoint_mode == "body_rate" and cfg.mock.noise is True
    assert (e.axis, e.signal, e.amplitude, e.clock_period, e.start, e.duration) == (axis, "prbs", 0.5, 0.2, 0.0, 40.0)
    assert e.values.shape == (10000,) and set(np.unique(e.values)) == {-0.5, 0.5}
    # within the envelope: a quarter of max_rate at most (3 % here)
    assert e.amplitude <= cfg.safety.max_rate / 4.0 and e.amplitude / cfg.safety.max_rate < 0.035


def test_a_huge_multisine_is_refused_not_built(tmp_path, monkeypatch):
    """Lines x samples is bounded (a 0.001-499 Hz band over 1 h at 1 kHz would need 6.5e12
    cosines: a MemoryError, not a one-line refusal); here the bound is lowered to reach it."""
    import offboard.flight.config as config

    monkeypatch.setattr(config, "EXCITATION_MAX_WORK", 1e5)
    text = EXCITATION.replace("amplitude = 0.5", 'amplitude = 0.5\nsignal = "multisine"\nf_lo = 1.0\nf_hi = 100.0')
    err = refused(tmp_path, text, load_airframe=False)
    assert err.key == "excitation.f_hi"
    assert "496 lines over 1250 samples (6.2e+05 cosines) exceed 1e+05" in err.reason
