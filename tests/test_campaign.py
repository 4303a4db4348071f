"""`offboard campaign`: the campaign file's validation, the seeding, the dispersed airframe, the
runner (serial, process pool, Ray local mode, resume, crashed / timed-out runs), the statistics and
the mavlink engine's replay. Flights are a short yaw-step flight (2 s experiment) on the inproc
engine (about 1 s each) and one on the mavlink engine (mock FCU + offboard fly, lockstep)."""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from offboard.campaign.config import DISPERSIONS, SIM_KEY, CampaignError, load_campaign, sample_trial, trial_seed
from offboard.campaign.report import markdown_table, summarize, write_figures
from offboard.campaign.runner import make_jobs, read_records, run_campaign, run_job
from offboard.campaign.trial import disperse_airframe
from offboard.commands.campaign import main as campaign_main
from offboard.vehicles.airframe import load_airframe
from offboard.vehicles.wind import low_altitude

ROOT = Path(__file__).resolve().parents[1]
METRICS = ["yaw_overshoot_pct", "pos_err_rms_cm"]


def _short_flight(folder: Path) -> Path:
    s = (ROOT / "flights" / "yaw30.toml").read_text()
    s = s.replace("duration = 10.0", "duration = 2.0").replace("settle_time = 2.0", "settle_time = 0.5")
    s = s.replace("position = [0.0, 4.0, -3.0]", "position = [0.0, 0.5, -1.2]").replace("\nt = 1.0", "\nt = 0.5")
    p = folder / "short.toml"
    p.write_text(s)
    return p


CAMPAIGN = """\
[campaign]
flight = "short.toml"
seed = 11
trials = {trials}
engine = "inproc"
timeout_s = {timeout}
metrics = ["yaw_overshoot_pct", "pos_err_rms_cm"]
turbulence = "mil-f-8785c"
worst = 2

[[gains]]
name = "thesis"
{extra_gains}
[dispersions.plant_gain]
dist = "uniform"
low = 0.7
high = 1.3
per_axis = true

[dispersions.plant_pole]
dist = "uniform"
low = 0.5
high = 1.5

[dispersions.delay]
dist = "uniform"
low = 0.0
high = 0.015

[dispersions.wind_speed]
dist = "uniform"
low = 0.0
high = 3.0

[dispersions.wind_direction_deg]
dist = "uniform"
low = 0.0
high = 360.0
"""


def _campaign(folder: Path, trials=3, timeout=120.0, extra_gains="", name="c.toml") -> Path:
    _short_flight(folder)
    p = folder / name
    p.write_text(CAMPAIGN.format(trials=trials, timeout=timeout, extra_gains=extra_gains))
    return p


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return tmp_path_factory.mktemp("campaign")


@pytest.fixture(scope="module")
def serial(folder):
    """The reference: 3 trials flown one after the other in this process."""
    camp = load_campaign(_campaign(folder))
    return camp, run_campaign(camp, folder / "serial", workers=1, progress_stream=open(os.devnull, "w"))


# ---- the campaign file ------------------------------------------------------------------

@pytest.mark.parametrize("edit, key, reason", [
    (lambda s: s.replace('flight = "short.toml"', 'flight = "nope.toml"'), "campaign.flight", "not found"),
    (lambda s: s.replace("seed = 11", "seed = -1"), "campaign.seed", "must be in"),
    (lambda s: s.replace("trials = 3", 'trials = "many"'), "campaign.trials", "must be an integer"),
    (lambda s: s.replace('engine = "inproc"', 'engine = "gazebo"'), "campaign.engine", "must be one of"),
    (lambda s: s.replace("low = 0.7", "low = 1.7"), "dispersions.plant_gain.high", "must be >= low"),
    (lambda s: s.replace('dist = "uniform"\nlow = 0.5', 'dist = "gamma"\nlow = 0.5'), "dispersions.plant_pole.dist",
     "must be one of"),
    (lambda s: s.replace("[dispersions.delay]", "[dispersions.dealy]"), "dispersions.dealy", "unknown dispersion"),
    (lambda s: s.replace("high = 0.015", "high = 0.015\nper_axis = true"), "dispersions.delay.per_axis",
     "not per axis"),
    (lambda s: s.replace("high = 3.0", "high = 300.0"), "dispersions.wind_speed", "leave the valid range"),
    (lambda s: s.replace('name = "thesis"', 'name = "a b"'), "gains[0].name", "1-64 characters"),
    (lambda s: s.replace('name = "thesis"', 'name = "thesis"\nfile = "missing_gains.toml"'), "gains[0].file",
     "gains file refused"),
    (lambda s: s + "\n[dispersions.link_loss]\ndist = \"uniform\"\nlow = 0.0\nhigh = 1.5\n", "dispersions.link_loss",
     "leave the valid range [0, 1]"),
    (lambda s: s + "\n[extra]\n", "extra", "unknown key"),
    (lambda s: s.replace("[campaign]", "[campaign\n"), "file", "not valid TOML"),
])
def test_bad_campaign_file_is_one_line_naming_file_and_key(tmp_path, capsys, edit, key, reason):
    p = _campaign(tmp_path)
    p.write_text(edit(p.read_text()))
    out = tmp_path / "out"
    assert campaign_main([str(p), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"offboard campaign: error: {p}: {key}: ") and reason in err, err
    assert "\n" not in err and not out.exists()  # nothing flown or written


def test_hostile_paths_do_not_crash(tmp_path, capsys):
    for path in ("/dev/zero", str(tmp_path), str(tmp_path / "none.toml")):
        assert campaign_main([path]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"offboard campaign: error: {path}: file: ") and "\n" not in err


# ---- seeding ------------------------------------------------------------------------------

def test_trial_draws_come_from_seed_and_index_alone(tmp_path):
    """Trial i of a 3-trial and of a 5000-trial campaign draw the same, = spawn()[i] spawned again."""
    small = load_campaign(_campaign(tmp_path, trials=3))
    big = load_campaign(_campaign(tmp_path, trials=5000, name="big.toml"))
    assert sample_trial(small, 2) == sample_trial(big, 2)
    assert sample_trial(small, 1) != sample_trial(small, 2)
    child = np.random.SeedSequence(11).spawn(3)[2]
    k = list(DISPERSIONS).index("delay")
    expect = np.random.default_rng(child.spawn(k + 1)[k]).uniform(0.0, 0.015)
    assert sample_trial(small, 2)["dispersions"]["delay"] == expect
    assert sample_trial(small, 2)["sim_seed"] == int(trial_seed(11, 2, SIM_KEY).generate_state(1)[0])
    # removing a dispersion leaves the others' draws alone
    s = (tmp_path / "c.toml").read_text()
    (tmp_path / "less.toml").write_text(
        s.replace("[dispersions.plant_pole]\ndist = \"uniform\"\nlow = 0.5\nhigh = 1.5\n", ""))
    less = load_campaign(tmp_path / "less.toml")
    a, b = sample_trial(small, 2)["dispersions"], sample_trial(less, 2)["dispersions"]
    assert "plant_pole" not in b and all(b[k] == a[k] for k in b)


def test_dispersed_airframe_numbers():
    af = load_airframe()
    d = {"plant_gain": [0.7, 1.0, 1.3], "plant_pole": 1.5, "inertia": [1.0, 2.0, 1.0], "delay": 0.012,
         "mass": 1.1, "T_max": 0.9, "rotor_tau": 2.0, "wind_speed": 2.0, "wind_direction_deg": 90.0,
         "sensor_noise": 0.5}
    out, noise = disperse_airframe(af, d, "mil-f-8785c", 1.5)
    hf0, hf = af.high_frequency_gain, out.high_frequency_gain
    np.testing.assert_allclose(hf / hf0, [0.7, 0.5, 1.3], rtol=1e-12)  # C B: gain / inertia, pole kept
    for a in ("roll", "pitch", "yaw"):
        np.testing.assert_allclose(np.linalg.eigvals(out.plants[a].A), 1.5 * np.linalg.eigvals(af.plants[a].A))
    assert out.delay == pytest.approx(0.012) and out.mass == pytest.approx(0.341) and noise
    assert out.T_max == pytest.approx(1.53) and out.rotor_tau == pytest.approx(0.05)
    assert out.noise.gyro == pytest.approx(0.5 * af.noise.gyro)
    np.testing.assert_allclose(out.wind.mean, (0.0, 2.0, 0.0), atol=1e-12)  # blowing east
    sigma, L = low_altitude(1.5, 2.0)
    assert out.wind.dryden_sigma == pytest.approx(sigma) and out.wind.dryden_L == pytest.approx(L)
    assert out.wind.airspeed == 2.0
    # too heavy to hover: refused by the airframe itself (a trial recorded as invalid)
    with pytest.raises(ValueError, match="cannot hover"):
        disperse_airframe(af, {"mass": 2.5, "T_max": 0.5})


# ---- the runner ---------------------------------------------------------------------------

def test_serial_campaign_records_every_run_with_numbers(serial):
    camp, recs = serial
    assert [(r["trial"], r["gains"], r["status"]) for r in recs] == [(i, "thesis", "completed") for i in range(3)]
    for r in recs:
        assert r["dispersions"] == sample_trial(camp, r["trial"])["dispersions"]
        assert 0.0 < r["metrics"]["yaw_overshoot_pct"] < 100.0 and 0.0 < r["metrics"]["pos_err_rms_cm"] < 100.0
    # the dispersions fly: three vehicles, three different overshoots
    assert len({r["metrics"]["yaw_overshoot_pct"] for r in recs}) == 3


def test_trial_alone_is_the_trial_in_the_campaign(serial):
    camp, recs = serial
    (job, info), = make_jobs(camp, [2])
    alone = run_job("inproc", job, camp.metrics)
    assert alone["metrics"] == recs[2]["metrics"] and alone["sim_seed"] == recs[2]["sim_seed"]


def test_process_pool_gives_the_serial_results(serial, folder):
    camp, recs = serial
    pooled = run_campaign(camp, folder / "pool", workers=2, progress_stream=open(os.devnull, "w"))
    assert [(r["trial"], r["metrics"]) for r in pooled] == [(r["trial"], r["metrics"]) for r in recs]


def test_ray_local_gives_the_pool_results(serial, folder):
    """A local Ray (2 CPUs; Ray 2.x has no in-process local mode) flies the same records."""
    ray = pytest.importorskip("ray", reason="ray is not installed (pip install 'antx-offboard[cluster]')")
    camp, recs = serial
    try:
        got = run_campaign(camp, folder / "ray", ray="auto", workers=2, progress_stream=open(os.devnull, "w"))
    finally:
        ray.shutdown()
    assert [(r["trial"], r["metrics"]) for r in got] == [(r["trial"], r["metrics"]) for r in recs]


def _blas_threads() -> list[int]:
    from offboard.ident.blas import thread_counts

    return thread_counts()


def test_runs_fly_on_one_blas_thread_and_the_caller_keeps_its_own(serial, tmp_path):
    """OpenBLAS's helper threads spun ~80 ms per 250 ms run after the vehicle's few BLAS calls
    (the pool's 1.6 x on 2 cores): a pool worker flies on one thread; the serial loop too, the
    caller's count restored after it."""
    import concurrent.futures as cf

    from offboard.campaign.runner import _pool_context, _worker_init
    from offboard.ident.blas import _openblas_libs

    camp, _ = serial
    libs = _openblas_libs()
    before = _blas_threads()
    try:
        for setter, _ in libs:  # a caller of two threads (the suite's processes run on one)
            setter(2)
        run_campaign(camp, tmp_path / "out", workers=1, trials=1,
                     progress_stream=open(os.devnull, "w"))
        assert libs and _blas_threads() == [2] * len(libs)
    finally:
        for (setter, _), n in zip(libs, before):
            setter(n)
    with cf.ProcessPoolExecutor(1, mp_context=_pool_context(), initializer=_worker_init) as pool:
        counts = pool.submit(_blas_threads).result(timeout=120)
    assert counts and set(counts) == {1}, counts


def test_the_engine_reads_the_flight_once_and_gives_the_runs_flight(serial):
    """InprocEngine.flight_config: the flight file read once per engine (a campaign), the run's
    seed set on it: equal to load_flight with the run's overrides, overrides in the same order."""
    from offboard.campaign.engines import InprocEngine
    from offboard.flight.config import load_flight

    camp, _ = serial
    eng = InprocEngine()
    for job, _ in make_jobs(camp, range(3)):
        ov = {"seed": job.sim_seed, "lockstep": True}
        if job.gains_file:
            ov["gains"] = job.gains_file
        if job.noise:
            ov["mock.noise"] = True
        got, want = eng.flight_config(job), load_flight(job.flight, ov)
        assert got == want and list(got.overrides.items()) == list(want.overrides.items())
        assert got.to_toml() == want.to_toml() and got.mock.seed == job.sim_seed
    assert len(eng._flights) == 1  # one flight, one gain set


def test_ray_tasks_carry_a_few_runs_each():
    from offboard.campaign.runner import ray_chunk_size

    assert ray_chunk_size(1500, 2) == 8  # the shipped campaign on 2 CPUs: 188 tasks
    assert ray_chunk_size(40, 2) == 5 and ray_chunk_size(7, 2) == 1 and ray_chunk_size(0, 2) == 1
    assert ray_chunk_size(1500, 64) == 5  # a cluster: every CPU still gets at least 4 tasks


def test_each_record_is_in_the_file_as_it_is_made(serial, tmp_path):
    """Flushed to the OS per record (a killed campaign loses none; the fsync is at most 1 s apart)."""
    camp, _ = serial
    out = tmp_path / "flushed"
    seen = []

    def hook(rec):
        last = (out / "trials.jsonl").read_text().splitlines()[-1]
        seen.append(json.loads(last)["trial"] == rec["trial"])

    run_campaign(camp, out, workers=1, trials=2, progress_stream=open(os.devnull, "w"), record_hook=hook)
    assert seen == [True, True]


def _processes_with(token: str) -> list[int]:
    """Pids of the processes whose environment holds ``token`` (a campaign's and its children's)."""
    out = []
    for name in os.listdir("/proc"):
        if name.isdigit():
            try:
                with open(f"/proc/{name}/environ", "rb") as f:
                    if token.encode() in f.read():
                        out.append(int(name))
            except OSError:
                pass
    return out


@pytest.mark.skipif(not Path("/proc/self/environ").exists(), reason="needs /proc")
def test_a_killed_campaign_leaves_no_pool_workers(serial, folder, tmp_path):
    """SIGTERM of the campaign process: its fork server and pool workers (their own sessions, the
    fork server's children) leave within a few seconds, not waiting on their call queue for ever."""
    import signal
    import subprocess
    import sys
    import time
    import uuid

    token = f"CAMPAIGN_TEST_TOKEN={uuid.uuid4().hex}"
    out = tmp_path / "killed"
    code = ("import os, sys; from offboard.campaign.config import load_campaign; "
            "from offboard.campaign.runner import run_campaign\n"
            "if __name__ == '__main__':\n"
            f"    run_campaign(load_campaign({str(folder / 'c.toml')!r}, {{'trials': 40}}), {str(out)!r}, workers=2, "
            "progress_stream=open(os.devnull, 'w'))\n")
    script = tmp_path / "killed.py"
    script.write_text(code)
    env = dict(os.environ, CAMPAIGN_TEST_TOKEN=token.split("=", 1)[1])
    proc = subprocess.Popen([sys.executable, str(script)], env=env, cwd=ROOT)
    try:
        deadline = time.monotonic() + 120
        while not (out / "trials.jsonl").is_file() or not (out / "trials.jsonl").read_text().strip():
            assert proc.poll() is None and time.monotonic() < deadline, "the campaign did not start"
            time.sleep(0.1)
        assert len(_processes_with(token)) >= 3  # the campaign, the fork server, the workers
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
        deadline = time.monotonic() + 10
        while _processes_with(token) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert _processes_with(token) == []
    finally:
        for pid in [proc.pid] + _processes_with(token):
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass


def test_resume_flies_only_what_is_missing(serial, folder, tmp_path):
    camp, recs = serial
    out = tmp_path / "resume"
    out.mkdir()
    # a campaign killed after trial 0, with a torn line being written
    lines = (folder / "serial" / "trials.jsonl").read_text().splitlines()
    (out / "trials.jsonl").write_text(lines[0] + "\n" + lines[1][:40])
    (out / "meta.json").write_text((folder / "serial" / "meta.json").read_text())
    with pytest.raises(CampaignError, match="--resume to go on"):
        run_campaign(camp, out, workers=1)
    got = run_campaign(camp, out, workers=1, resume=True, progress_stream=open(os.devnull, "w"))
    assert [(r["trial"], r["metrics"]) for r in got] == [(r["trial"], r["metrics"]) for r in recs]
    stored = read_records(out / "trials.jsonl")
    assert sorted(r["trial"] for r in stored) == [0, 1, 2]  # trial 0 not flown again
    assert stored[0]["wall_s"] == json.loads(lines[0])["wall_s"]
    # another campaign in that folder is refused
    other = (folder / "c.toml").read_text().replace("seed = 11", "seed = 12")
    (tmp_path / "other.toml").write_text(other)
    (tmp_path / "short.toml").write_text((folder / "short.toml").read_text())
    with pytest.raises(CampaignError, match="holds another campaign"):
        run_campaign(load_campaign(tmp_path / "other.toml"), out, workers=1, resume=True)


def test_crashed_and_timed_out_runs_are_recorded(tmp_path):
    """A gains file gone after validation crashes its runs; a 0.05 s limit times runs out; both recorded."""
    gains = tmp_path / "g.toml"
    gains.write_text((ROOT / "tests" / "fixtures").joinpath("gains_tune.toml").read_text()
                     if (ROOT / "tests" / "fixtures" / "gains_tune.toml").exists() else _gains_text())
    p = _campaign(tmp_path, trials=1, extra_gains=f'[[gains]]\nname = "gone"\nfile = "{gains}"\n')
    camp = load_campaign(p)
    gains.unlink()
    recs = run_campaign(camp, tmp_path / "out", workers=1, progress_stream=open(os.devnull, "w"))
    by = {r["gains"]: r for r in recs}
    assert by["thesis"]["status"] == "completed"
    assert by["gone"]["status"] == "crash" and "g.toml" in by["gone"]["error"]
    assert by["gone"]["metrics"] == {m: None for m in METRICS}
    stats = summarize(camp, recs)
    assert (stats["gains"]["gone"]["failure_rate"]["crash"] == 1.0
            and stats["gains"]["thesis"]["failure_rate"]["any"] == 0.0)
    fast = load_campaign(_campaign(tmp_path, trials=1, timeout=0.05, name="fast.toml"))
    rec, = run_campaign(fast, tmp_path / "out_fast", workers=1, progress_stream=open(os.devnull, "w"))
    assert rec["status"] == "timeout" and "0.05 s" in rec["error"] and rec["wall_s"] < 5.0


def _gains_text() -> str:
    from offboard.tuning.gains import dumps_gains

    axes = {}
    for a, (kp, ki, kd, n, kb) in {"roll": (0.15, 0.2, 0.003, 100.0, 10.0), "pitch": (0.15, 0.2, 0.003, 100.0, 10.0),
                                   "yaw": (0.2, 0.1, 0.0, 100.0, 3.0)}.items():
        axes[a] = {"Kp": kp, "Ki": ki, "Kd": kd, "N": n, "K_bar": kb}
    tr = sum(v["K_bar"] for v in axes.values())
    for v in axes.values():
        v["K_r"] = tr - 2.0 * v["K_bar"]
    return dumps_gains(axes)


def test_statistics_and_figures(serial, tmp_path):
    camp, recs = serial
    stats = summarize(camp, recs)
    s = stats["gains"]["thesis"]
    x = np.array([r["metrics"]["yaw_overshoot_pct"] for r in recs])
    m = s["metrics"]["yaw_overshoot_pct"]
    assert m["mean"] == pytest.approx(x.mean()) and m["worst"] == x.max()
    assert m["p50"] == pytest.approx(np.median(x)) and m["p95"] == pytest.approx(np.percentile(x, 95))
    assert [w["trial"] for w in s["worst"]] == list(np.argsort(-x)[:2])
    assert s["worst"][0]["dispersions"] == recs[int(np.argmax(x))]["dispersions"]
    table = markdown_table(camp, stats)
    assert f"| thesis | 3 | {x.mean():.4g} |" in table
    paths = write_figures(tmp_path, camp, recs)
    assert [p.name for p in paths] == ["hist_yaw_overshoot_pct.png", "hist_pos_err_rms_cm.png",
                                       "scatter_yaw_overshoot_pct.png"]
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in paths)


def test_worst_trials_are_completed_runs_and_failed_runs_are_listed_apart(tmp_path):
    """Synthetic records (no flights): aborted / crashed / timed-out / invalid runs never enter
    the worst-trials ranking (an aborted step's overshoot of -50 % used to head it), and are
    listed apart with their reason, sim seed and dispersions, in the summary and in
    docs/robustness.md's text."""
    from offboard.campaign.report import robustness_markdown

    camp = load_campaign(_campaign(tmp_path, trials=8))  # worst = 2

    def rec(trial, status, overshoot, error=None):
        return {"trial": trial, "gains": "thesis", "sim_seed": 1000 + trial, "status": status,
                "metrics": {"yaw_overshoot_pct": overshoot, "pos_err_rms_cm": 1.0}, "error": error,
                "dispersions": {"plant_gain": [0.7 + 0.01 * trial, 1.0, 1.1], "delay": 0.001 * trial}}

    recs = [rec(0, "completed", 20.0), rec(1, "aborted", -50.47, "aborted: geofence breach (x 3.2 m)"),
            rec(2, "completed", 35.0), rec(3, "crash", None, "worker process died: boom"),
            rec(4, "completed", 30.0), rec(5, "timeout", -41.1, "timeout: 12.0 s of vehicle time in experiment"),
            rec(6, "completed", None), rec(7, "invalid", None, "plant gain refused")]
    recs[7].pop("dispersions")  # an invalid trial's record has none
    s = summarize(camp, recs)["gains"]["thesis"]
    assert [w["trial"] for w in s["worst"]] == [2, 4]
    assert all(w["status"] == "completed" for w in s["worst"])
    assert [w["yaw_overshoot_pct"] for w in s["worst"]] == [35.0, 30.0]
    assert [(f["trial"], f["status"]) for f in s["failed"]] == [(1, "aborted"), (3, "crash"), (5, "timeout"),
                                                                (7, "invalid")]
    assert s["failed"][0]["reason"] == "aborted: geofence breach (x 3.2 m)" and s["failed"][0]["sim_seed"] == 1001
    assert s["failed"][0]["dispersions"] == recs[1]["dispersions"]
    assert "yaw_overshoot_pct" not in s["failed"][0]  # no metric for a run that ended early
    # the stats are the completed runs' (the failed runs' -50 % is not the best value)
    assert s["metrics"]["yaw_overshoot_pct"]["n"] == 3 and s["metrics"]["yaw_overshoot_pct"]["worst"] == 35.0
    # a campaign whose worst count exceeds the completed runs: the one without the number comes last
    camp5 = dataclasses.replace(camp, worst=5)
    assert [w["trial"] for w in summarize(camp5, recs)["gains"]["thesis"]["worst"]] == [2, 4, 0, 6]

    stats = summarize(camp, recs)
    md = robustness_markdown(camp, stats, {"trials": 8, "engine": "inproc", "backend": "a process pool of 1 workers",
                                           "run_wall_s": 1.0, "load": 1.0}, "offboard campaign c.toml")
    worst = md.split("## Worst trials")[1].split("## Failed trials")[0]
    failed = md.split("## Failed trials")[1].split("## What this does")[0]
    assert "-50" not in worst and "aborted" not in worst and "-41" not in worst
    assert "- trial 2: yaw_overshoot_pct 35; sim seed 1002; plant_gain [0.72, 1, 1.1], delay 0.002" in worst
    assert "`thesis`: 4 of 8 runs:" in failed
    assert ("- trial 1 (breach): aborted: geofence breach (x 3.2 m); sim seed 1001; plant_gain [0.71, 1, 1.1], "
            "delay 0.001") in failed
    assert "- trial 3 (crash): worker process died: boom; sim seed 1003" in failed
    assert "- trial 5 (timeout): timeout: 12.0 s of vehicle time in experiment; sim seed 1005" in failed
    assert "- trial 7 (invalid): plant gain refused; sim seed 1007; " in failed
    assert "-50" not in failed and "-41" not in failed


def test_cli_writes_campaign_json(serial, folder, capsys):
    camp, recs = serial
    out = folder / "cli"
    doc_path = folder / "robustness.md"
    assert campaign_main([str(folder / "c.toml"), "--out", str(out), "--trials", "2", "--workers", "1",
                          "--no-figures", "--doc", str(doc_path)]) == 0
    cap = capsys.readouterr()
    assert cap.out.strip().splitlines()[-1] == str(out)
    assert "runs/s, ETA" in cap.err
    doc = json.loads((out / "campaign.json").read_text())
    assert [r["metrics"] for r in doc["records"]] == [r["metrics"] for r in recs[:2]]
    assert doc["summary"]["gains"]["thesis"]["runs"] == 2 and doc["campaign"]["seed"] == 11
    md = doc_path.read_text()
    assert (f"Regenerate: `offboard campaign {folder / 'c.toml'} --trials 2 --workers 1 --out {out} "
            f"--doc {doc_path}`") in md
    assert "## Which holds up better" in md
    assert f"| thesis | 2 | {np.mean([r['metrics']['yaw_overshoot_pct'] for r in recs[:2]]):.4g} |" in md
    assert json.loads((out / "meta.json").read_text())["elapsed_s"] > 0.0


def test_replay_flies_the_trial_on_the_mavlink_engine_and_keeps_its_folder(serial, folder, capsys):
    """The real stack (mock FCU + offboard fly, lockstep) on trial 1's dispersed airframe."""
    camp, recs = serial
    out = folder / "replay_out"
    assert campaign_main([str(folder / "c.toml"), "--out", str(out), "--replay", "1"]) == 0
    rec = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rec["status"] == "completed" and rec["trial"] == 1
    run_dir = Path(rec["run_dir"])
    assert (run_dir / "summary.json").is_file() and run_dir.is_relative_to(out / "replay" / "trial00001-thesis")
    flown = load_airframe(out / "replay" / "trial00001-thesis" / "airframe.toml")
    d = recs[1]["dispersions"]
    np.testing.assert_allclose(flown.high_frequency_gain / load_airframe().high_frequency_gain, d["plant_gain"],
                               rtol=1e-9)
    assert flown.wind.mean[0] == pytest.approx(d["wind_speed"] * math.cos(math.radians(d["wind_direction_deg"])))
    # the same vehicle and the same (nominal) controller on both engines: the same metrics to
    # 1e-6, turbulence included: the mock holds the Dryden gusts until the first lift-off
    # (Multirotor.hold_gusts), so the real stack's longer pre-flight (stream set-up, prearm)
    # meets the same gusts (when they ran from boot: yaw overshoot 45.369 vs 45.358 %)
    for m in METRICS:
        assert rec["metrics"][m] == pytest.approx(recs[1]["metrics"][m], rel=0.0, abs=1e-6), m


def test_mavlink_trial_files_load_as_the_flight_with_the_dispersed_airframe(tmp_path):
    """flight.toml keeps the flight and its nominal airframe (the controller's), turns the mock's
    noise on; airframe.toml is the dispersed vehicle (the mock's, --mock-airframe); both load."""
    from offboard.campaign.engines import MavlinkEngine, write_trial_files
    from offboard.flight.config import load_flight

    p = _campaign(tmp_path, trials=1)
    s = p.read_text() + "\n[dispersions.sensor_noise]\ndist = \"constant\"\nvalue = 2.0\n"
    p.write_text(s)
    camp = load_campaign(p)
    (job, info), = make_jobs(camp, [0])
    assert job.noise
    af_path, fl_path = write_trial_files(job, tmp_path / "trial")
    cfg = load_flight(fl_path)
    assert cfg.mock.noise and cfg.flight.airframe == load_flight(tmp_path / "short.toml").flight.airframe == "antx"
    argv = MavlinkEngine().command(job, fl_path, tmp_path / "logs")
    assert argv[argv.index("--mock-airframe") + 1] == str(af_path)
    af = load_airframe(af_path)
    assert af.noise.gyro == pytest.approx(2.0 * load_airframe().noise.gyro)
    np.testing.assert_allclose(af.high_frequency_gain / load_airframe().high_frequency_gain,
                               info["dispersions"]["plant_gain"], rtol=1e-12)
    assert cfg.trajectory.steps == load_flight(tmp_path / "short.toml").trajectory.steps
