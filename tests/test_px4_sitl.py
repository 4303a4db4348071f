"""``offboard fly --px4-sitl DIR`` and the PX4 SITL launcher (:mod:`offboard.sitl.px4`).

Part 1 (normal tier, no PX4 needed): the airframe -> SIH mapping, the one-line refusals of a
bad build folder / option, and the launcher's process handling against a *fake* ``bin/px4``
(a shell script): an exit before the first HEARTBEAT reported with the console's last lines,
no HEARTBEAT in time, a killed owner takes its PX4 with it (PR_SET_PDEATHSIG), stale work
folders removed. The fakes use instance 99 (ports 14549, 14679, 18669, ...), which no real
test instance uses.

Part 2 (``px4`` tier, tests/_px4.py): genuine PX4 SITL SIH from ``PX4_SITL_DIR``, started
one at a time on ``PX4_SITL_INSTANCE`` (+1, +2): launcher start / stop, ``offboard fly`` as a
process per transport, a killed client gives PX4's offboard-loss failsafe, a killed ``offboard
fly --px4-sitl`` leaves no PX4, ``offboard params push / pull`` read-back.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import pytest

from offboard.sitl.px4 import (
    PX4SITL,
    PX4SITLError,
    check_params,
    clean_stale_px4_dirs,
    decode_sw_version,
    parse_param_arg,
    rate_params,
    sih_params,
    validate_build_dir,
)
from offboard.vehicles.airframe import load_airframe

from _px4 import SKIP_REASON, px4_dir, px4_instance, px4_tier, start_px4  # noqa: F401 (fixtures)
from _shared import hover_flight, shipped_flight

REPO = Path(__file__).resolve().parents[1]
OFFBOARD = [sys.executable, "-m", "offboard"]
FAKE_INSTANCE = 99
# the fakes all bind instance 99's fixed ports: under `make test TEST_WORKERS=N` they run on one
# worker, one after another (on two workers at once they failed with "port 14549 in use")
pytestmark = pytest.mark.xdist_group("px4_fake_instance_99")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie (exited, not yet reaped by its parent) is not running
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def _wait_dead(pid: int, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if not _alive(pid):
            return True
        time.sleep(0.05)
    return not _alive(pid)


def fake_build(folder: Path, script: str, params: dict | None = None) -> Path:
    """A folder that looks like a PX4 SITL build: ``bin/px4`` is ``script`` (sh), an empty rcS,
    and a parameters.json with ``params`` (name -> (type, min, max))."""
    b = folder / "build"
    (b / "bin").mkdir(parents=True)
    (b / "etc" / "init.d-posix").mkdir(parents=True)
    (b / "etc" / "init.d-posix" / "rcS").write_text("# fake\n")
    px4 = b / "bin" / "px4"
    px4.write_text("#!/bin/sh\n" + textwrap.dedent(script))
    px4.chmod(0o755)
    doc = {"parameters": [{"name": n, "type": t, **({"min": lo} if lo is not None else {}),
                           **({"max": hi} if hi is not None else {})}
                          for n, (t, lo, hi) in (params or {}).items()]}
    (b / "parameters.json").write_text(json.dumps(doc))
    return b


def run_cli(*args, timeout: float = 120.0, env=None):
    return subprocess.run(OFFBOARD + [str(a) for a in args], capture_output=True, text=True, timeout=timeout,
                          cwd=str(REPO), env=env)


# ==================================================================================== part 1
def test_sih_mapping_of_the_antx_airframe():
    af = load_airframe()
    p, notes = sih_params(af)
    d = 0.07 / math.sqrt(2.0)
    assert p["SIH_MASS"] == 0.31 and p["SIH_T_MAX"] == 1.7
    assert p["SIH_Q_MAX"] == pytest.approx(0.02 * 1.7)
    assert p["SIH_L_ROLL"] == p["SIH_L_PITCH"] == pytest.approx(d, rel=1e-5)
    # J = torque unit / (C B): 4 d T_h / 450.71 (roll), 4 k_yaw T_h / 130 (yaw); DESIGN.md's 3.34e-4, 4.7e-4
    T_h = 0.31 * 9.80665 / 4
    assert p["SIH_IXX"] == p["SIH_IYY"] == pytest.approx(4 * d * T_h / 450.71, rel=1e-5)
    assert p["SIH_IXX"] == pytest.approx(3.34e-4, rel=2e-3)
    assert p["SIH_IZZ"] == pytest.approx(4 * 0.02 * T_h / 130.0, rel=1e-5)
    # the damper a J reproduces the roll pole 2.648 1/s; the yaw one cannot be (one KDW)
    assert p["SIH_KDW"] / p["SIH_IXX"] == pytest.approx(2.648, rel=1e-4)
    assert any("SIH_KDW for the three axes" in n for n in notes)
    assert p["SIH_T_TAU"] == 0.025 and p["SIH_KDV"] == pytest.approx(0.1)
    assert p["MPC_THR_HOVER"] == pytest.approx(0.31 * 9.80665 / (4 * 1.7), rel=1e-5)
    # the allocation geometry in 10040_sihsim_quadx's rotor order
    assert (p["CA_ROTOR0_PX"], p["CA_ROTOR0_PY"], p["CA_ROTOR0_KM"]) == pytest.approx((d, d, 0.02), rel=1e-5)
    assert (p["CA_ROTOR2_PX"], p["CA_ROTOR2_PY"], p["CA_ROTOR2_KM"]) == pytest.approx((d, -d, -0.02), rel=1e-5)
    assert any("per-axis plant is not flown" in n for n in notes)
    # rate gains: Table 6.2 from the airframe's [params], a gains file's [px4] on top
    r = rate_params(af, {"MC_ROLLRATE_P": 0.0523})
    assert r["MC_ROLLRATE_P"] == 0.0523 and r["MC_YAWRATE_I"] == 0.32 and r["IMU_DGYRO_CUTOFF"] == 17.31


def test_sih_quadx_airframe_is_sihs_rigid_body():
    """offboard/vehicles/airframes/sih_quadx.toml, the mock set to SIH's rigid body: mapped back it
    gives SIH exactly the parameters of the ANT-X mapping, with nothing lost (no damping, drag or
    saturation note), and each plant is SIH's J w' = tau - KDW w in the mock's torque unit:
    C B = torque_unit / SIH_I, pole = SIH_KDW / SIH_I (yaw 1.89 1/s: SIH's one damper)."""
    from offboard.sitl.px4 import sih_params

    sih = load_airframe(Path(__file__).resolve().parents[1] / "offboard" / "vehicles" / "airframes" / "sih_quadx.toml")
    p_sih, notes = sih_params(sih)
    p_antx, _ = sih_params(load_airframe())
    assert p_sih == p_antx
    assert len(notes) == 1 and notes[0].startswith("the identified per-axis plant is not flown")
    for i, axis in enumerate(("roll", "pitch", "yaw")):
        J = p_sih["SIH_I" + "XYZ"[i] * 2]
        P = sih.plants[axis]
        assert float((P.C @ P.B)[0, 0]) * J == pytest.approx(float(sih.torque_unit[i]), rel=1e-5)
        assert -float(P.A[0, 0]) * J == pytest.approx(p_sih["SIH_KDW"], rel=1e-5)
    assert -float(sih.plants["yaw"].A[0, 0]) == pytest.approx(1.890, abs=1e-3)
    assert sih.integrator == "px4" and sih.c_a == 0.0 and sih.saturation == 1.0


def test_px4_torque_unit_and_gains_in_px4_units():
    """PX4's allocator normalises the torque (ControlAllocationPseudoInverse): one unit is
    2 sqrt2 d T_max about x / y (each rotor +-1/sqrt2) and 4 k_yaw T_max about z (each +-1), for
    the ANT-X 0.238 / 0.136 N m against the mock's 4 d T_h = 0.1505 / 4 k_yaw T_h = 0.0608 N m.
    The converted gains give PX4 the mock's loop in N m per rad/s: x 0.632 roll / pitch, 0.447 yaw."""
    from offboard.sitl.px4 import px4_torque_unit, px4_unit_rate_params, rate_params

    af = load_airframe()
    assert px4_torque_unit(af) == pytest.approx((0.238, 0.238, 0.136), rel=1e-9)
    plain, conv = rate_params(af), px4_unit_rate_params(af)
    assert conv["MC_ROLLRATE_P"] == pytest.approx(0.046 * 0.150475 / 0.238, rel=1e-5)
    assert conv["MC_YAWRATE_I"] == pytest.approx(0.32 * 0.0608012 / 0.136, rel=1e-5)
    assert conv["MC_YR_INT_LIM"] == pytest.approx(0.3 * 0.0608012 / 0.136, rel=1e-5)
    for name in ("MC_ROLLRATE_K", "MC_YAWRATE_K", "IMU_DGYRO_CUTOFF", "MC_ROLLRATE_FF"):
        assert conv[name] == plain[name]
    for axis, unit in ((0, "ROLL"), (2, "YAW")):  # the same N m per rad/s as the mock
        assert conv[f"MC_{unit}RATE_P"] * px4_torque_unit(af)[axis] == pytest.approx(
            plain[f"MC_{unit}RATE_P"] * float(af.torque_unit[axis]), rel=1e-5)


def test_sih_mapping_floors_and_notes(tmp_path):
    import tomllib

    from offboard.vehicles.airframe import airframe_from_dict

    doc = tomllib.loads((REPO / "offboard/vehicles/airframes/antx.toml").read_text())
    doc["rotors"]["tau"] = 0.0
    doc["rotors"]["saturation"] = 0.7
    p, notes = sih_params(airframe_from_dict(doc))
    assert p["SIH_T_TAU"] == 0.004  # one SIH step: T_TAU = 0 would divide by zero in sih.cpp
    assert any("rotors.tau" in n for n in notes) and any("saturation = 0.7" in n for n in notes)


def test_param_arguments_and_checks():
    assert parse_param_arg("COM_OBL_RC_ACT=5") == ("COM_OBL_RC_ACT", 5)
    assert parse_param_arg(" MC_ROLLRATE_P = 0.05 ") == ("MC_ROLLRATE_P", 0.05)
    for bad in ("MC_ROLLRATE_P", "mc_x=1", "A=nan", "A=x", "TOO_LONG_NAME_OF_PARAM=1"):
        with pytest.raises(ValueError):
            parse_param_arg(bad)
    meta = {"MC_ROLLRATE_P": {"type": "Float", "min": 0.01, "max": 0.5}, "COM_OBL_RC_ACT": {"type": "Int32"}}
    assert check_params({"MC_ROLLRATE_P": 0.05, "COM_OBL_RC_ACT": 4}, meta) == []
    w = check_params({"MC_ROLLRATE_P": 0.005, "COM_OBL_RC_ACT": 4.5, "FOO": 1}, meta)
    assert any("below PX4's minimum 0.01" in x for x in w) and any("integer" in x for x in w)
    assert any(x.startswith("FOO: not a parameter") for x in w)
    assert decode_sw_version(0x01100000 | 0xFF) == "1.16.0" and decode_sw_version(0x010F0340) == "1.15.3-alpha"


def test_not_a_build_is_one_line(tmp_path):
    with pytest.raises(PX4SITLError, match="not a folder"):
        validate_build_dir(tmp_path / "nope")
    with pytest.raises(PX4SITLError, match="no executable bin/px4"):
        validate_build_dir(tmp_path)
    r = run_cli("fly", "flights/yaw30.toml", "--px4-sitl", tmp_path, "--logs", tmp_path / "logs")
    assert r.returncode == 2
    err = [ln for ln in r.stderr.splitlines() if "error" in ln]
    assert len(err) == 1 and "no executable bin/px4" in err[0] and "Traceback" not in r.stderr
    assert not (tmp_path / "logs").exists() or not any((tmp_path / "logs").iterdir())


def test_cli_refusals_before_anything_starts(tmp_path):
    marker = tmp_path / "started"
    b = fake_build(tmp_path, f"touch {marker}\nexit 1\n", {"MC_ROLLRATE_P": ("Float", 0.01, 0.5)})
    for extra, text in ((["--mock"], "--px4-sitl and --mock exclude each other"),
                        (["--url", "udpin://0.0.0.0:14540"], "--px4-sitl and --url exclude each other"),
                        (["--px4-param", "FOO_BAR=1"], "FOO_BAR: not a parameter of this PX4 build"),
                        (["--px4-param", "MC_ROLLRATE_P"], "expected NAME=VALUE"),
                        (["--px4-speed", "0"], "--px4-speed"),
                        (["--px4-instance", "100"], "--px4-instance")):
        r = run_cli("fly", "flights/yaw30.toml", "--px4-sitl", b, "--logs", tmp_path / "logs", *extra)
        assert r.returncode == 2, (extra, r.stderr)
        assert text in r.stderr and "Traceback" not in r.stderr, (extra, r.stderr)
    assert not marker.exists()  # PX4 was never started


def test_px4_exiting_before_heartbeat_reports_its_console(tmp_path):
    b = fake_build(tmp_path, 'echo "INFO  [px4] starting"\necho "ERROR [simulator_sih] no such model"\nexit 3\n')
    px4 = PX4SITL(b, instance=FAKE_INSTANCE, params={"SIH_MASS": 0.31})
    with pytest.raises(PX4SITLError) as ei:
        px4.start(timeout=20.0)
    msg = str(ei.value)
    assert "exited with code 3 before its first HEARTBEAT" in msg and "no such model" in msg
    assert "\n" not in msg
    assert not px4.workdir.exists()
    # through the CLI: one line, exit 2, no run folder, no work folder left
    r = run_cli("fly", "flights/yaw30.toml", "--px4-sitl", b, "--px4-instance", FAKE_INSTANCE,
                "--logs", tmp_path / "logs")
    assert r.returncode == 2 and "no such model" in r.stderr and "Traceback" not in r.stderr


def test_px4_environment_and_command_line(tmp_path):
    out = tmp_path / "seen"
    b = fake_build(tmp_path, f'echo "$@" > {out}.argv\nenv | grep ^PX4_ | sort > {out}.env\npwd > {out}.pwd\n'
                             "exit 1\n")
    px4 = PX4SITL(b, instance=FAKE_INSTANCE, speed=2.0, params={"SIH_MASS": 0.31, "COM_OBL_RC_ACT": 5})
    with pytest.raises(PX4SITLError):
        px4.start(timeout=10.0)
    argv = Path(f"{out}.argv").read_text().split()
    assert argv == ["-d", "-i", str(FAKE_INSTANCE), "-w", str(px4.workdir / "rootfs"), str(b / "etc")]
    env = Path(f"{out}.env").read_text().splitlines()
    assert {"PX4_SIMULATOR=sihsim", "PX4_SIM_MODEL=sihsim_quadx", "PX4_SIM_SPEED_FACTOR=2",
            "PX4_PARAM_SIH_MASS=0.31", "PX4_PARAM_COM_OBL_RC_ACT=5", "PX4_PARAM_SDLOG_BACKEND=0"} <= set(env)
    assert Path(f"{out}.pwd").read_text().strip() == str(px4.workdir)
    # instance > 9: PX4's onboard link sends to 14549 (px4-rc.mavlink); GCS to 14550 always
    assert (px4.url, px4.target_system, px4.gcs_port, px4.gcs_url) == (
        "udpin://0.0.0.0:14549", FAKE_INSTANCE + 1, 14550, f"udpout://127.0.0.1:{18570 + FAKE_INSTANCE}")
    assert PX4SITL(b, instance=3).url == "udpin://0.0.0.0:14543"
    # the default estimator is the motion capture: EKF2 set as a mocap lab sets it
    from offboard.sitl.mocap import EKF2_MOCAP_PARAMS

    assert {"PX4_PARAM_EKF2_EV_CTRL=11", "PX4_PARAM_EKF2_GPS_CTRL=0", "PX4_PARAM_EKF2_HGT_REF=3",
            "PX4_PARAM_EKF2_DELAY_MAX=20"} <= set(env)
    assert px4.describe()["estimator"] == "mocap" and px4.sih_display_port == 19410 + FAKE_INSTANCE
    gps = PX4SITL(b, instance=FAKE_INSTANCE, params={"EKF2_DELAY_MAX": 50.0}, estimator="gps")
    assert not set(EKF2_MOCAP_PARAMS) - {"EKF2_DELAY_MAX"} & set(gps.params)
    mc = PX4SITL(b, instance=FAKE_INSTANCE, params={"EKF2_DELAY_MAX": 50.0})
    assert mc.params["EKF2_DELAY_MAX"] == 50.0  # the user's value wins over the mapping
    with pytest.raises(PX4SITLError, match="--px4-estimator 'vio': expected mocap or gps"):
        PX4SITL(b, instance=FAKE_INSTANCE, estimator="vio")


def test_fly_pushes_the_gains_as_given_or_converted(tmp_path):
    """``--px4-convert-gains`` scales P, I, D, FF and the integrator limit by the ANT-X / PX4 torque
    units (0.632 roll / pitch, 0.447 yaw); without it the airframe's Table 6.2 values go as they are."""
    from offboard.sitl.px4 import px4_torque_unit

    seen = {}
    for flag in ([], ["--px4-convert-gains"]):
        out = tmp_path / ("conv" if flag else "raw")
        b = fake_build(tmp_path / out.name, f"env | grep ^PX4_PARAM_ | sort > {out}.env\nexit 1\n")
        r = run_cli("fly", "flights/yaw30.toml", "--px4-sitl", b, "--px4-instance", FAKE_INSTANCE,
                    "--logs", tmp_path / "logs", *flag)
        assert r.returncode == 2 and "Traceback" not in r.stderr
        seen[bool(flag)] = dict(ln.removeprefix("PX4_PARAM_").split("=", 1)
                                for ln in Path(f"{out}.env").read_text().splitlines())
    af = load_airframe()
    unit, unit_px4 = af.torque_unit, px4_torque_unit(af)
    assert float(seen[False]["MC_ROLLRATE_P"]) == pytest.approx(af.params["MC_ROLLRATE_P"], rel=1e-6)
    for name, ax in (("MC_ROLLRATE_P", 0), ("MC_PITCHRATE_I", 1), ("MC_YAWRATE_P", 2), ("MC_RR_INT_LIM", 0)):
        if name in af.params:
            k = float(seen[True][name]) / float(seen[False][name])
            assert k == pytest.approx(unit[ax] / unit_px4[ax], rel=1e-4)
    assert float(seen[True]["MC_ROLLRATE_P"]) / float(seen[False]["MC_ROLLRATE_P"]) == pytest.approx(0.632, abs=0.002)
    assert float(seen[True]["MC_YAWRATE_P"]) / float(seen[False]["MC_YAWRATE_P"]) == pytest.approx(0.447, abs=0.002)


def test_no_heartbeat_in_time_stops_px4(tmp_path):
    pidfile = tmp_path / "px4.pid"
    b = fake_build(tmp_path, f'echo $$ > {pidfile}\necho "INFO  [px4] waiting"\nexec sleep 600\n')
    px4 = PX4SITL(b, instance=FAKE_INSTANCE)
    t0 = time.monotonic()
    with pytest.raises(PX4SITLError, match=r"no HEARTBEAT from PX4 SITL instance 99 on UDP 14549 within 2 s"):
        px4.start(timeout=2.0)
    assert time.monotonic() - t0 < 15.0
    assert _wait_dead(int(pidfile.read_text()), 10.0)
    assert not px4.workdir.exists()


def test_ports_in_use_are_refused(tmp_path):
    b = fake_build(tmp_path, "exit 1\n")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("0.0.0.0", 14549))
        with pytest.raises(PX4SITLError, match="UDP port 14549 .* is in use"):
            PX4SITL(b, instance=FAKE_INSTANCE).start(timeout=5.0)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("0.0.0.0", 18570 + FAKE_INSTANCE))
        with pytest.raises(PX4SITLError, match="a PX4 instance 99 already runs"):
            PX4SITL(b, instance=FAKE_INSTANCE).start(timeout=5.0)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("0.0.0.0", 19410 + FAKE_INSTANCE))  # where the motion-capture relay listens
        with pytest.raises(PX4SITLError, match="UDP port 19509 \\(the motion-capture relay's"):
            PX4SITL(b, instance=FAKE_INSTANCE).start(timeout=5.0)


def test_signal_group_and_wait_terms_then_kills_a_group(tmp_path):
    """PX4SITL.stop's one helper (offboard.sitl.process.signal_group_and_wait): SIGTERM to a group
    whose leader ignores it leaves it running (None after the timeout), SIGKILL ends it (-9); a
    group already gone is not an error and gives the exit code."""
    from offboard.sitl.process import signal_group_and_wait

    code = "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); print('up', flush=True); time.sleep(60)"
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, start_new_session=True)
    try:
        assert p.stdout.readline().strip() == b"up"
        t0 = time.monotonic()
        assert signal_group_and_wait(p, signal.SIGTERM, 0.5) is None
        assert time.monotonic() - t0 >= 0.4
        assert signal_group_and_wait(p, signal.SIGKILL, 30.0) == -signal.SIGKILL
        assert signal_group_and_wait(p, signal.SIGKILL, 0.1) == -signal.SIGKILL  # gone: no error
    finally:
        if p.poll() is None:
            p.kill()
        p.wait()
        p.stdout.close()


def test_killed_owner_takes_px4_with_it(tmp_path):
    """SIGKILL of the process that started PX4 (no handler runs): the kernel's PR_SET_PDEATHSIG
    kills PX4 at once. Failed before (no death signal): the fake PX4 ran on for its 600 s."""
    pidfile = tmp_path / "px4.pid"
    b = fake_build(tmp_path, f'echo $$ > {pidfile}\nexec sleep 600\n')
    owner = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        from offboard.sitl.px4 import PX4SITL
        PX4SITL({str(b)!r}, instance={FAKE_INSTANCE}).start(timeout=600)
        """)], cwd=str(REPO))
    try:
        end = time.monotonic() + 30.0
        while not (pidfile.exists() and pidfile.read_text().strip()) and time.monotonic() < end:
            time.sleep(0.05)
        pid = int(pidfile.read_text())
        assert _alive(pid)
        owner.kill()
        owner.wait(10)
        assert _wait_dead(pid, 5.0), "PX4 outlived its killed owner"
    finally:
        if owner.poll() is None:
            owner.kill()
            owner.wait(10)
        try:
            os.kill(int(pidfile.read_text()), signal.SIGKILL)
        except (OSError, ValueError):
            pass
    # the work folder it left is stale now (owner dead): the next start removes it
    stale = [d for d in Path(tempfile.gettempdir()).glob(f"offboard-px4-{owner.pid}-*")]
    assert stale and all(d in clean_stale_px4_dirs() for d in stale)
    assert not any(d.exists() for d in stale)


def test_stale_work_folder_and_its_px4_are_removed(tmp_path):
    dead = subprocess.Popen(["true"])
    dead.wait()
    d = tmp_path / f"offboard-px4-{dead.pid}-abcd"
    d.mkdir()
    # a "PX4" still running from that folder (its command line names it), in its own group
    p = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)", str(d)], start_new_session=True,
                         cwd=str(d))
    try:
        (d / "px4.pid").write_text(str(p.pid))
        live = tmp_path / f"offboard-px4-{os.getpid()}-efgh"  # ours, alive: kept
        live.mkdir()
        assert clean_stale_px4_dirs(tmp_path) == [d]
        assert p.wait(10) == -signal.SIGKILL
        assert not d.exists() and live.exists()
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


# ==================================================================================== part 2
def _events(run_dir: Path) -> str:
    try:
        return (run_dir / "events.log").read_text(encoding="utf-8")
    except FileNotFoundError:  # the run folder exists a moment before its events log
        return ""


def _run_dir(stdout: str) -> Path:
    return Path(stdout.strip().splitlines()[-1])


def _no_px4_from(build: Path, instance: int) -> bool:
    """No process runs ``BUILD/bin/px4 ... -i N``."""
    needle = f"{build}/bin/px4 -d -i {instance} "
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                cmd = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if cmd.startswith(needle) and _alive(int(proc.name)):
                return False
    return True


@px4_tier
def test_launcher_starts_and_stops_genuine_px4(px4_dir, px4_instance, tmp_path):
    t0 = time.monotonic()
    px4 = start_px4(px4_dir, px4_instance, tmp_path, params={"COM_OBL_RC_ACT": 5})
    try:
        d = px4.describe()
        assert px4.running()
        # HEARTBEAT ~2 s after launch, "Ready for takeoff" ~5 s (seen 2.4-2.6 / 4.7-5.3 s)
        assert 0.0 < d["heartbeat_after_s"] < 40.0 and d["ready_after_s"] is not None
        assert d["vehicle"] == "PX4 SITL (SIH)" and d["instance"] == px4_instance
        assert d["target_system"] == px4_instance + 1
        assert re.fullmatch(r"[0-9a-f]{40}", d["git_hash"])
        # the vehicle's AUTOPILOT_VERSION carries the start of the same hash
        assert d["vehicle_git_hash_prefix"] and d["git_hash"].startswith(d["vehicle_git_hash_prefix"])
        assert isinstance(d["flight_sw_version"], int) and d["version"] == decode_sw_version(d["flight_sw_version"])
        rep = px4.params_report()
        assert float(rep["set"]["SIH_MASS"]) == pytest.approx(0.31)
        assert float(rep["set"]["SIH_T_MAX"]) == pytest.approx(1.7)
        assert rep["set"]["COM_OBL_RC_ACT"] == "5" and rep["set"]["SDLOG_BACKEND"] == "0"
        assert rep["not_found"] == []
        pid, workdir = px4.proc.pid, px4.workdir
    finally:
        code = px4.stop()
    assert code is not None and _wait_dead(pid, 10.0)
    with pytest.raises(ProcessLookupError):
        os.killpg(pid, 0)  # nothing of its process group is left
    assert _no_px4_from(px4_dir, px4_instance)
    assert not workdir.exists()
    console = (tmp_path / "px4_console.log").read_text()
    assert "SIH_MASS: curr: 1.0000 -> new: 0.3100" in console and "Ready for takeoff" in console
    assert time.monotonic() - t0 < 120.0


@px4_tier
@pytest.mark.parametrize("transport,speed", [("pymavlink", 1.0), ("mavsdk", 1.0), ("pymavlink", 2.0)])
def test_fly_yaw30_against_px4_sitl(px4_dir, px4_instance, tmp_path, transport, speed):
    flight = shipped_flight("yaw30", tmp_path)
    r = run_cli("fly", flight, "--px4-sitl", px4_dir, "--px4-instance", px4_instance + 1,
                "--transport", transport, "--px4-speed", speed, "--logs", tmp_path / "logs", timeout=400)
    assert _no_px4_from(px4_dir, px4_instance + 1), "PX4 left running"
    assert not list(Path(tempfile.gettempdir()).glob(f"offboard-px4-{os.getpid()}-*"))
    assert "Traceback" not in r.stderr, r.stderr
    # completes since the client follows PX4's arming verdict, flies the rate the link carries,
    # and lands on an EKF2 height that is off by up to 1 m (runner.py 030336c, 064cc4b)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    print(f"\n[{transport}] exit {r.returncode}\n{r.stdout}")
    run_dir = _run_dir(r.stdout)
    meta = json.loads((run_dir / "meta.json").read_text())
    v = meta["vehicle"]
    assert v["vehicle"] == "PX4 SITL (SIH)" and v["instance"] == px4_instance + 1 and v["speed"] == speed
    assert v["build_dir"] == str(px4_dir) and re.fullmatch(r"[0-9a-f]{40}", v["git_hash"])
    assert v["params"]["SIH_MASS"] == 0.31 and v["params"]["MC_ROLLRATE_P"] == 0.046
    assert v["params"]["COM_OBL_RC_ACT"] == 4 and v["params"]["SDLOG_BACKEND"] == 0
    console = (run_dir / "px4_console.log").read_text()
    assert "Ready for takeoff" in console and "Armed by external command" in console
    assert f"Simulation with {speed:.1f}x speedup" in console
    if speed != 1.0:  # rcS scales the offboard-loss timeout by the speed factor
        assert f"COM_OF_LOSS_T: curr: 1.0000 -> new: {speed:.4f}" in console
    # no logger, no ULog (SDLOG_MODE = -1 would still log from arming: seen)
    assert "logger started" not in console  # (flight.ulg is ours: offboard.flight.ulog)
    assert [p.name for p in run_dir.glob("*.ulg")] == ["flight.ulg"]
    flown = (run_dir / "flight.toml").read_text()
    assert f'url = "udpin://0.0.0.0:{14541 + px4_instance}"' in flown
    assert f"target_system = {px4_instance + 2}" in flown
    ev = _events(run_dir)
    # PX4 armed, took OFFBOARD and the experiment was flown
    for tag in ("PREFLIGHT_OK", "ARMED", "CONFIRMED the heartbeat says armed, OFFBOARD", "EXPERIMENT"):
        assert tag in ev, (tag, ev)
    assert "DISARMED flight complete" in ev and "CLOSED completed" in ev

    def t_of(tag):
        return float(next(ln for ln in ev.splitlines() if f" {tag} " in ln).split()[1])

    # landing to disarm: 6.1 / 10.2 s seen (descent from 3 m at 1 m/s + touchdown + disarm);
    # the mock takes about as long; 25 s is a wide margin for a loaded machine
    assert 0.0 < t_of("DISARMED") - t_of("LAND") < 25.0
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "completed"
    assert not (summary.get("realtime") or {}).get("degraded"), summary.get("realtime")  # vehicle clock at K x
    # PX4 delivers less than the 250 Hz asked (188-218 Hz seen): flown at what it carries
    assert 50.0 <= summary["state_rate_hz_flown"] <= 250.0
    over = summary["yaw_overshoot_pct"]
    assert over is not None and math.isfinite(over) and -5.0 < over < 60.0  # 15-24 % seen
    assert summary["max_abs_x_cm"] < 100.0  # 19-59 cm seen (EKF2 on SIH's simulated GPS wanders)
    import csv

    with open(run_dir / "timeseries.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    motors = [float(r[k]) for r in rows for k in ("motor1", "motor2", "motor3", "motor4")
              if r[k] not in ("", "nan")]
    assert motors and 0.0 <= min(motors) and max(motors) <= 1.0  # fractions of T_max, not PWM


@px4_tier
def test_killed_client_gives_px4s_offboard_loss_failsafe(px4_dir, px4_instance, tmp_path):
    """SIGKILL of a flying client: PX4's own failsafe (COM_OBL_RC_ACT = 5, Hold) after
    COM_OF_LOSS_T (1 s), seen in the HEARTBEAT of PX4's GCS link (its port 18570+N)."""
    from pymavlink import mavutil

    n = px4_instance + 2
    with start_px4(px4_dir, n, tmp_path, params={"COM_OBL_RC_ACT": 5}) as px4:
        flight = hover_flight(tmp_path, "px4hover", duration=60.0)
        flight.write_text(flight.read_text() + f'\n[link]\nurl = "{px4.url}"\ntarget_system = {px4.target_system}\n')
        # PX4's GCS link sends to 14550 for every instance until a tool speaks to its port 18570+N
        gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{px4.gcs_local_port}", source_system=250)
        gcs.mav.heartbeat_send(6, 8, 0, 0, 0)  # MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID
        client = subprocess.Popen(OFFBOARD + ["fly", str(flight), "--logs", str(tmp_path / "logs")], cwd=str(REPO),
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            end = time.monotonic() + 120.0
            run_dir = None
            while time.monotonic() < end and client.poll() is None:
                dirs = list((tmp_path / "logs").glob("px4hover-*"))
                if dirs and "EXPERIMENT" in _events(dirs[0]):
                    run_dir = dirs[0]
                    break
                time.sleep(0.2)
            assert run_dir is not None, f"the hover never started: {client.poll()}"
            # in OFFBOARD, armed, on the GCS link too
            end, seen = time.monotonic() + 10.0, None
            while time.monotonic() < end:  # heartbeats queued since the start come first
                hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=1)
                if hb is not None and hb.get_srcSystem() == px4.target_system:
                    seen = (hb.custom_mode, hb.base_mode & 128)
                    if seen == (0x00060000, 128):
                        break
            assert seen == (0x00060000, 128), seen
            client.kill()
            t_kill = time.monotonic()
            client.wait(10)
            mode = None
            while time.monotonic() - t_kill < 15.0:
                hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=1)
                if hb is not None and hb.get_srcSystem() == px4.target_system and hb.custom_mode != 0x00060000:
                    mode, t_mode = hb.custom_mode, time.monotonic() - t_kill
                    armed = bool(hb.base_mode & 128)
                    break
            assert mode == 0x03040000, f"mode after the client died: {mode!r}"  # AUTO_LOITER (Hold)
            assert armed  # Hold in the air: still armed, hovering
            # COM_OF_LOSS_T = 1 s + heartbeat period 1 s + a loaded machine: wide margin
            print(f"PX4 left OFFBOARD for {mode:#010x} {t_mode:.2f} s after the client was killed")
            assert 0.5 < t_mode < 8.0
        finally:
            if client.poll() is None:
                client.kill()
                client.wait(10)
            gcs.close()
    console = (tmp_path / "px4_console.log").read_text()
    # all PX4 prints of it (this version): no reason, no mode name
    assert "Failsafe activated" in console.split("Armed by external command", 1)[1], console[-2000:]
    assert "logger started" not in console  # SDLOG_BACKEND = 0: no ULog


@px4_tier
def test_killed_offboard_fly_leaves_no_px4(px4_dir, px4_instance, tmp_path):
    flight = shipped_flight("yaw30", tmp_path)
    n = px4_instance + 1
    p = subprocess.Popen(OFFBOARD + ["fly", str(flight), "--px4-sitl", str(px4_dir), "--px4-instance", str(n),
                                     "--logs", str(tmp_path / "logs")], cwd=str(REPO),
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        end = time.monotonic() + 120.0
        while time.monotonic() < end and p.poll() is None:
            dirs = list((tmp_path / "logs").glob("yaw30-*"))
            if dirs and "TAKEOFF" in _events(dirs[0]):
                break
            time.sleep(0.2)
        assert p.poll() is None and not _no_px4_from(px4_dir, n)
        p.kill()  # SIGKILL: no handler of offboard fly runs
        p.wait(10)
        end = time.monotonic() + 10.0
        while time.monotonic() < end and not _no_px4_from(px4_dir, n):
            time.sleep(0.1)
        assert _no_px4_from(px4_dir, n), "PX4 outlived the killed offboard fly"
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(10)
    # its work folder is removed by the next start
    stale = list(Path(tempfile.gettempdir()).glob(f"offboard-px4-{p.pid}-*"))
    assert stale and set(stale) <= set(clean_stale_px4_dirs())


@px4_tier
def test_params_push_and_pull_read_back_equal(px4_dir, px4_instance, tmp_path):
    """``offboard params push`` / ``pull`` against PX4 SITL, on the link PX4 sends to for this
    instance: the onboard link, udpin://0.0.0.0:14540+N (PX4's GCS link sends to 14550 for
    every instance, and params push waits for a HEARTBEAT before speaking, so
    udpout://127.0.0.1:18570+N gets none). PX4 latches the first partner: push and pull use
    the same port, one after the other."""
    from offboard.tools.params import float32

    new = {"MC_ROLLRATE_P": 0.0523, "MC_ROLLRATE_I": 0.105, "MC_ROLLRATE_D": 0.00057,
           "MC_YAWRATE_P": 0.0776, "MC_YAWRATE_I": 0.204, "IMU_DGYRO_CUTOFF": 17.31, "COM_OBL_RC_ACT": 4}
    f = tmp_path / "push.toml"
    f.write_text("[px4]\n" + "".join(f"{k} = {v!r}\n" for k, v in new.items()))
    with start_px4(px4_dir, px4_instance, tmp_path, params={"COM_OBL_RC_ACT": 5}) as px4:
        url = px4.url
        r = run_cli("params", "push", f, "--url", url, timeout=120)
        assert r.returncode == 0, r.stdout + r.stderr
        rows = {ln.split()[0]: ln.split() for ln in r.stdout.splitlines()[1:] if ln.split() and ln.split()[0].isupper()}
        assert set(rows) == set(new)
        for name, row in rows.items():
            assert row[-1] == "ok", row
            assert float32(float(row[3])) == float32(new[name]), row
        r = run_cli("params", "pull", "--url", url, "--names", ",".join(new), timeout=120)
        assert r.returncode == 0, r.stdout + r.stderr
        got = {ln.split()[0]: ln.split()[1] for ln in r.stdout.splitlines()[1:] if ln.split()}
        for name, v in new.items():
            assert float32(float(got[name])) == float32(v), (name, got.get(name))
        assert got["COM_OBL_RC_ACT"] == "4"


@px4_tier
def test_tuned_gains_fly_on_px4_sitl(px4_dir, px4_instance, tmp_path):
    """Issue 13: "the tuned gains of offboard tune fly on PX4 SITL": ``offboard tune`` writes a
    gains file, ``offboard fly yaw30 --px4-sitl --gains`` pushes its [px4] table (meta.json
    says so: the values PX4 was started with) and flies it to the end, yaw at the target."""
    import tomllib

    gains = tmp_path / "tuned.toml"
    r = run_cli("tune", "tuning/antx.toml", "--out", gains, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    px4_table = tomllib.loads(gains.read_text())["px4"]
    flight = shipped_flight("yaw30", tmp_path)
    r = run_cli("fly", flight, "--px4-sitl", px4_dir, "--px4-instance", px4_instance + 1, "--gains", gains,
                "--logs", tmp_path / "logs", timeout=400)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    run_dir = _run_dir(r.stdout)
    v = json.loads((run_dir / "meta.json").read_text())["vehicle"]
    for name, value in px4_table.items():
        if name.startswith("MC_") and "RATE_" in name:
            assert v["params"][name] == pytest.approx(value, rel=1e-6), name
    assert v["params"]["MC_ROLLRATE_P"] != 0.046  # not Table 6.2's
    s = json.loads((run_dir / "summary.json").read_text())
    print(f"\ntuned gains on PX4 SITL: {s['status']}, yaw overshoot {s['yaw_overshoot_pct']:.1f} %, "
          f"truth end {s['mocap']['end_error_true_m'] * 100:.1f} cm; {dict(sorted(px4_table.items()))}")
    assert s["status"] == "completed" and abs(s["yaw_overshoot_pct"]) < 30.0
    assert s["mocap"]["end_error_true_m"] < 0.15
