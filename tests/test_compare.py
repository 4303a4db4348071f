"""``offboard compare`` and ``offboard report``.

Fast part: the expansion of the settings (order, labels), the flight-file copies that carry
what ``offboard fly`` has no option for (``mock.integrator``, ``--set`` edits, relative paths),
the parallel process pool, one-line CLI errors.

Slow part (flies the mock with ``--lockstep``): ``offboard report --quick`` into a temporary
folder, then every number of its tables is traced back to the file it claims to come from
(``results.json`` names the file and key of each cell: a run's ``summary.json``, the
simulation's ``indices.json``, the tuning's gains file) and re-formatted from there; the
pass / fail marks are recomputed from those numbers. And ``offboard compare`` of one flight with
two laws: its table against the two runs' summaries, its figures.
"""

from __future__ import annotations

import io
import json
import re
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

from offboard.analysis import compare as cmp
from offboard.flight.config import load_flight

REPO = Path(__file__).resolve().parents[1]
OFFBOARD = [sys.executable, "-m", "offboard"]


# ==================================================================================== helpers
def md_tables(text: str) -> dict[str, list[list[str]]]:
    """Tables after ``<!-- table: ID -->`` markers: id -> rows (header first), cells stripped."""
    out: dict[str, list[list[str]]] = {}
    lines = text.splitlines()
    for i, line in enumerate(lines):
        m = re.fullmatch(r"<!-- table: (\S+) -->", line.strip())
        if not m:
            continue
        rows = []
        for ln in lines[i + 1:]:
            if not ln.startswith("|"):
                break
            cells = [c.strip() for c in re.split(r"(?<!\\)\|", ln.strip())[1:-1]]
            if all(set(c) <= {"-"} for c in cells):
                continue  # the separator
            rows.append(cells)
        out[m.group(1)] = rows
    return out


def plain_table(text: str) -> list[list[str]]:
    """The first Markdown table of ``text`` (header first)."""
    rows = []
    for ln in text.splitlines():
        if ln.startswith("|"):
            cells = [c.strip() for c in re.split(r"(?<!\\)\|", ln.strip())[1:-1]]
            if not all(set(c) <= {"-"} for c in cells):
                rows.append(cells)
        elif rows:
            break
    return rows


def resolve(path: str) -> Path:
    p = Path(path)
    return p if p.is_absolute() else REPO / p


def lookup(file: str, key: list):
    p = resolve(file)
    doc = tomllib.loads(p.read_text()) if p.suffix == ".toml" else json.loads(p.read_text())
    for k in key:
        doc = doc[k]
    return doc


# ==================================================================================== fast
def test_product_nesting_order_labels_and_keys():
    specs = cmp.product(["flights/yaw30.toml", "flights/yaw120.toml"], law=["hierarchical", "geodesic"],
                        integrator=["antx", "px4"], feedforward=[True])
    assert len(specs) == 8
    got = [(s.flight.stem, s.law, s.integrator) for s in specs]
    assert got == [(f, law, i) for f in ("yaw30", "yaw120") for law in ("hierarchical", "geodesic")
                   for i in ("antx", "px4")]
    # only the dimensions with more than one value name the combination
    assert [s.label for s in specs[:4]] == ["hierarchical, antx", "hierarchical, px4", "geodesic, antx",
                                            "geodesic, px4"]
    assert len({s.key for s in specs}) == 8
    assert all(s.feedforward is True for s in specs)
    assert cmp.product(["flights/yaw30.toml"])[0].label == "as the file"


def test_parse_helpers():
    assert cmp.parse_bool_list("on,off,on", "--feedforward") == [True, False]
    assert cmp.parse_list("0.7,1.0", "--saturation", float) == [0.7, 1.0]
    assert cmp.parse_set("flight.duration=4") == ("flight.duration", 4)
    assert cmp.parse_set("mock.integrator=px4") == ("mock.integrator", "px4")
    assert cmp.parse_set("trajectory.start=[0.0, 1.0, -1.0]") == ("trajectory.start", [0.0, 1.0, -1.0])
    for bad in ("noequals", "=3", "a..b=1"):
        with pytest.raises(cmp.CompareError):
            cmp.parse_set(bad)
    with pytest.raises(cmp.CompareError, match="unknown value 'pid'"):
        cmp.parse_list("pid", "--integrator", choices=cmp.INTEGRATORS)
    doc = {"trajectory": {"steps": [{"t": 1.0, "yaw_deg": 30.0}]}}
    cmp.set_key(doc, "trajectory.steps[0].yaw_deg", 0.0)
    cmp.set_key(doc, "mock.integrator", "px4")
    assert doc == {"trajectory": {"steps": [{"t": 1.0, "yaw_deg": 0.0}]}, "mock": {"integrator": "px4"}}
    with pytest.raises(cmp.CompareError, match=r"steps\[1\] does not exist \(the file has 1\)"):
        cmp.set_key(doc, "trajectory.steps[1].t", 2.0)


def test_prepare_carries_integrator_and_edits_in_a_copy(tmp_path):
    spec = cmp.RunSpec(key="k1", flight=REPO / "flights/yaw120.toml", label="x", law="geodesic", integrator="px4",
                       sets=(("flight.duration", 3.0), ("trajectory.steps[0].yaw_deg", 45.0)))
    task = cmp.prepare(spec, tmp_path)
    assert task.flight_file == tmp_path / "flights" / "k1.toml"
    flown = load_flight(task.flight_file)
    orig = load_flight(REPO / "flights/yaw120.toml")
    assert orig.mock.integrator == "antx"
    if cmp.fly_supports("integrator"):
        # `offboard fly --integrator` exists: the setting travels on the command line
        assert flown.mock.integrator == "antx"
        assert task.argv[task.argv.index("--integrator") + 1] == "px4"
    else:
        assert flown.mock.integrator == "px4"
    assert flown.flight.duration == 3.0 and flown.trajectory.steps[0].yaw_deg == 45.0
    # nothing else changed (the law is an override on the command line, not in the copy)
    a, b = flown.to_dict(), orig.to_dict()
    a["flight"].pop("duration"), b["flight"].pop("duration")
    a["mock"].pop("integrator"), b["mock"].pop("integrator")
    a["trajectory"]["steps"][0].pop("yaw_deg"), b["trajectory"]["steps"][0].pop("yaw_deg")
    assert a == b
    argv = task.argv
    assert argv[argv.index("fly") + 1] == str(task.flight_file)
    assert {"--mock", "--lockstep"} <= set(argv) and argv[argv.index("--law") + 1] == "geodesic"
    assert argv[argv.index("--logs") + 1] == str(tmp_path / "runs" / "k1")
    assert ("--integrator" in argv) == cmp.fly_supports("integrator")
    assert task.settings["integrator"] == "px4" and task.settings["law"] == "geodesic"
    assert task.settings["duration"] == 3.0
    # without edits the original file is flown
    plain = cmp.prepare(cmp.RunSpec(key="k2", flight=REPO / "flights/yaw30.toml", law="hierarchical"), tmp_path)
    assert plain.flight_file == REPO / "flights/yaw30.toml"


def test_prepare_resolves_relative_airframe_of_the_original(tmp_path):
    from offboard.vehicles.airframe import default_airframe_path

    src = tmp_path / "src"
    (src / "af").mkdir(parents=True)
    shutil.copyfile(default_airframe_path(), src / "af" / "mine.toml")
    text = (REPO / "flights/yaw30.toml").read_text().replace('airframe = "antx"', 'airframe = "af/mine.toml"')
    (src / "f.toml").write_text(text)
    task = cmp.prepare(cmp.RunSpec(key="r", flight=src / "f.toml", integrator="px4"), tmp_path / "out")
    cfg = load_flight(task.flight_file)  # from another folder: the airframe must still be found
    assert Path(cfg.flight.airframe).resolve() == (src / "af" / "mine.toml").resolve()
    with pytest.raises(cmp.CompareError, match="no such flight file"):
        cmp.prepare(cmp.RunSpec(key="m", flight=tmp_path / "missing.toml"), tmp_path / "out")
    with pytest.raises(cmp.CompareError, match="unknown law"):
        cmp.prepare(cmp.RunSpec(key="b", flight=REPO / "flights/yaw30.toml", law="pid"), tmp_path / "out")


def test_run_tasks_parallel_in_order_with_progress(tmp_path):
    code = "import sys, time; time.sleep(float(sys.argv[1])); print('out', sys.argv[1]); sys.exit(int(sys.argv[2]))"
    tasks = [cmp.Task(f"t{i}", [sys.executable, "-c", code, str(d), str(rc)], tmp_path / f"{i}.out",
                      tmp_path / f"{i}.err")
             for i, (d, rc) in enumerate([(2.0, 0), (0.1, 3), (2.0, 0)])]
    stream = io.StringIO()
    prog = cmp.Progress(len(tasks), stream=stream, live=False)
    done = []
    t0 = time.monotonic()
    res = cmp.run_tasks(tasks, jobs=3,
                        on_done=lambda r: (done.append(r.task.name), prog.line(r.task.name, r.returncode == 0)),
                        progress=prog)
    wall = time.monotonic() - t0
    assert [r.task.name for r in res] == ["t0", "t1", "t2"]  # task order, not finishing order
    assert done[0] == "t1"                                   # the short one finished first
    assert [r.returncode for r in res] == [0, 3, 0]
    assert res[1].last_line() == "out 0.1"
    assert wall < 3.5  # three at once: about 2 s plus interpreter starts, not 4.1 s in series
    lines = stream.getvalue().splitlines()
    assert lines == ["[1/3] t1", "[2/3] t0", "[3/3] t2"] or lines == ["[1/3] t1", "[2/3] t2", "[3/3] t0"]
    assert prog.failed == 1


def test_cli_user_errors_are_one_line(tmp_path):
    for args, needle in ((["flights/yaw30.toml", "--law", "pid"], "unknown law 'pid'"),
                         (["flights/yaw30.toml", "--integrator", "foo"], "--integrator: unknown value 'foo'"),
                         (["flights/yaw30.toml", "--saturation", "1.5"], "--saturation"),
                         (["flights/yaw30.toml", "--set", "flight.duration"], "--set: expected KEY=VALUE")):
        p = subprocess.run(OFFBOARD + ["compare", *args, "--out", str(tmp_path / "o")], cwd=REPO,
                           capture_output=True, text=True, timeout=60)
        assert p.returncode == 2, p.stderr
        err = p.stderr.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("offboard compare: error: ") and needle in err[0], err
    assert not (tmp_path / "o" / "runs").exists()  # nothing flew


# ==================================================================================== slow
@pytest.mark.slow
def test_report_quick_numbers_come_from_the_runs(tmp_path):
    md = tmp_path / "docs" / "results.md"
    p = subprocess.run(OFFBOARD + ["report", "--quick", "--out", str(md), "--runs", str(tmp_path / "runs"), "--quiet"],
                       cwd=REPO, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr
    assert p.stdout.strip().splitlines()[-1] == str(md)
    doc = json.loads((md.parent / "results.json").read_text())
    tables = md_tables(md.read_text())
    assert doc["quick"] is True
    assert set(doc["runs"]) == {"yaw30_hier", "yaw30_geo", "c25_ff_wn20", "c25_noff_wn20"}

    measured = {}
    for t in doc["tables"]:
        rows = tables[t["id"]]
        assert rows[0] == t["header"] or [h.replace("\\|", "|") for h in rows[0]] == t["header"]
        assert len(rows) - 1 == len(t["rows"])
        n = 0
        for i, row in enumerate(t["rows"]):
            for j, cell in enumerate(row):
                assert rows[i + 1][j] == cell["text"], (t["id"], i, j)
                if cell["file"] is None:
                    continue
                v = lookup(cell["file"], cell["key"])
                if v is None:
                    assert cell["text"] in ("n/a", "never"), cell
                else:
                    assert cell["fmt"] % v == cell["text"], (t["id"], cell)
                if cell["run"] is not None:
                    run = doc["runs"][cell["run"]]
                    assert resolve(cell["file"]) == resolve(run["run_dir"]) / "summary.json"
                    assert (resolve(run["run_dir"]) / "timeseries.csv").stat().st_size > 10000
                n += 1
        measured[t["id"]] = n
    # each reproduced table carries numbers from runs (quick: the 30 deg and 2.5 rad/s columns)
    assert measured["t6_7"] == 2 and measured["t6_8"] == 2 and measured["sat_6_2_4"] == 6
    assert measured["t6_5"] == 2 and measured["t6_6"] == 2
    assert measured["t6_2"] == 3 * 6 and measured["t6_3_4"] == 3 * 3
    assert measured["ch5_indices"] == 2 * 9
    # the law and the feedforward of each run are what its column says
    assert lookup(doc["runs"]["yaw30_geo"]["summary_file"], ["flight", "law"]) == "geodesic"
    assert lookup(doc["runs"]["c25_noff_wn20"]["summary_file"], ["flight", "feedforward"]) is False
    meta = json.loads((resolve(doc["runs"]["yaw30_hier"]["run_dir"]) / "meta.json").read_text())
    argv = meta["mock_fcu"]["argv"]
    assert argv[argv.index("--lockstep-timeout") + 1] == repr(cmp.LOCKSTEP_TIMEOUT)

    # pass / fail recomputed from the numbers, and shown so in the Markdown
    checks = {c["id"]: c for c in doc["checks"]}
    assert {"C1", "C5", "C6", "C9", "K6", "K7", "K8"} <= set(checks)
    shown = {r[0]: r for tid in ("checks", "checks_more", "ch5_checks") for r in tables[tid][1:]}
    for cid, c in checks.items():
        a = lookup(c["a"]["file"], c["a"]["key"])
        b = lookup(c["b"]["file"], c["b"]["key"])
        assert c["a"]["value"] == a and c["b"]["value"] == b
        holds = b - a > c["resolution"]  # A < B by more than the metric's resolution
        assert c["pass"] == holds
        assert shown[cid][-1] == "pass" if holds else shown[cid][-1].startswith("**FAIL**")
    # the thesis's directions that the quick set can check hold on the default airframe
    assert checks["C1"]["pass"] and checks["C5"]["pass"] and checks["K6"]["pass"]
    # figures referenced by the report exist
    refs = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md.read_text())
    assert len(refs) >= 3 and all((md.parent / r).stat().st_size > 20000 for r in refs)


@pytest.mark.slow
def test_compare_one_flight_two_laws(tmp_path):
    out = tmp_path / "cmp"
    p = subprocess.run(OFFBOARD + ["compare", "flights/yaw30.toml", "--law", "hierarchical,geodesic",
                                   "--set", "flight.duration=3", "--set", "flight.settle_time=1", "--out", str(out)],
                       cwd=REPO, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr
    assert p.stdout.strip().splitlines()[-1] == str(out)
    # progress: one line per finished run on stderr
    prog = [ln for ln in p.stderr.splitlines() if re.match(r"\[\d/2\] yaw30: ", ln)]
    assert len(prog) == 2 and all("completed" in ln for ln in prog)

    doc = json.loads((out / "compare.json").read_text())
    runs = doc["runs"]
    assert [r["settings"]["law"] for r in runs] == ["hierarchical", "geodesic"]
    rows = plain_table((out / "compare.md").read_text())
    head = [h.replace("\\|", "|") for h in rows[0]]
    assert len(rows) == 3
    for r, row in zip(runs, rows[1:]):
        run_dir = out / r["run_dir"]
        summary = json.loads((run_dir / "summary.json").read_text())
        assert summary["flight"]["law"] == r["settings"]["law"] and summary["status"] == "completed"
        assert abs(summary["experiment"]["duration"] - 3.0) < 0.01
        for m in doc["metrics"]:
            v = summary[m["key"]]
            assert row[head.index(m["title"])] == cmp.metric_text(v, m["format"])
        assert row[head.index("law")] == r["settings"]["law"]
    # the two laws really differ where the thesis says they do (Table 6.7's direction)
    s_h, s_g = (json.loads((out / r["run_dir"] / "summary.json").read_text()) for r in runs)
    assert s_g["yaw_overshoot_pct"] < s_h["yaw_overshoot_pct"] - 5.0

    # overlaid figures, one curve per law
    import matplotlib.image as mpimg

    figs = [out / f for f in doc["figures"]["yaw30"]]
    assert [f.name for f in figs] == [f"yaw30_{k}.png" for k in cmp.FIGURE_KINDS]
    for f in figs:
        img = mpimg.imread(f)
        assert img.shape[0] >= 400 and img.shape[1] >= 700
        assert img[..., :3].std() > 0.05  # not blank


GAINS = """[roll]
Kp = 0.05
Ki = 0.04
Kd = 0.001
N = 100.0
K_bar = 12.0
K_r = 4.0
[pitch]
Kp = 0.05
Ki = 0.04
Kd = 0.001
N = 100.0
K_bar = 12.0
K_r = 4.0
[yaw]
Kp = 0.08
Ki = 0.3
Kd = 0.0015
N = 100.0
K_bar = 4.0
K_r = 20.0
[px4]
MC_ROLLRATE_P = 0.0577
MC_PITCHRATE_P = 0.0511
MC_YAWRATE_I = 0.29
"""


def test_gains_in_body_rate_mode_reach_k_r_and_the_mocks_rate_controller(tmp_path):
    """What `offboard compare --help` and docs/results.md say `--gains` does is what the code does:
    the fly command gets --gains, the flight's K_r is the file's, and the mock is started with the
    file's [px4] rate parameters (not only K_r, as both texts said)."""
    from offboard.commands.fly import MockFCU

    g = tmp_path / "g.toml"
    g.write_text(GAINS)
    task = cmp.prepare(cmp.RunSpec(key="k", flight=REPO / "flights/yaw30.toml", gains=str(g)), tmp_path)
    assert task.argv[task.argv.index("--gains") + 1] == str(g.absolute())
    cfg = load_flight(REPO / "flights/yaw30.toml", {"gains": str(g)})
    assert cfg.control.setpoint_mode == "body_rate"
    assert cfg.control.hierarchical.K_r == (4.0, 4.0, 20.0)
    argv = MockFCU(cfg, 14540, tmp_path / "mock").command()
    params = [argv[i + 1] for i, a in enumerate(argv) if a == "--param"]
    assert {"MC_ROLLRATE_P=0.0577", "MC_PITCHRATE_P=0.0511", "MC_YAWRATE_I=0.29"} <= set(params)
    # the texts
    import os

    help_text = subprocess.run([*OFFBOARD, "compare", "--help"], capture_output=True, text=True, cwd=REPO,
                               env={**os.environ, "COLUMNS": "1000"}).stdout
    flat = " ".join(help_text.split())
    assert "only K_r reaches the flight" not in flat
    assert "in body-rate mode the mock is started with the file's [px4] rate parameters" in flat
    results = (REPO / "docs" / "results.md").read_text()
    assert "changes only K_r" not in results
    assert "starts the mock with the gains file's `[px4]` rate parameters" in results
