"""Hostile and meaningless input (issue 12, points 7-9): every case is one line, exit 2, nothing started.

One table (:data:`CASES`) of hostile files and physically meaningless values. Each is given to
``offboard check FILE`` and to ``offboard fly FILE --mock --lockstep --logs DIR`` as real
subprocesses: the exit code is 2, stderr is exactly one line naming the file, the key and the
reason, there is no traceback, no run folder in ``--logs DIR``, and no mock was started (the
mock's work folder ``offboard-mock-*`` is made in the subprocess's private ``TMPDIR``, which
stays empty). Every subprocess runs under a 4 GiB address-space limit, so the unbounded reads of
``/dev/zero`` the issue measured (7.3 GB in 12 s) end in a MemoryError here instead of taking the
machine, and under a timeout (a FIFO used to hang the reader forever).
"""

from __future__ import annotations

import math
import os
import random
import re
import resource
import subprocess
import sys
import time
from pathlib import Path

import pytest

from offboard.files.userfile import LIMITS, UserFileError, read_bytes, read_text, read_toml
from offboard.flight.config import MAX_STEPS, load_flight
from offboard.link.signing import KeyFileError, key_file_warnings, load_key

from _figures import record

ROOT = Path(__file__).resolve().parents[1]
FLIGHTS = ROOT / "flights"
OFFBOARD = Path(sys.executable).with_name("offboard")
BASE = (FLIGHTS / "yaw30.toml").read_text()
GIB = 1 << 30


def edit(old: str, new: str, text: str = BASE) -> str:
    assert text.count(old) == 1, old
    return text.replace(old, new)


def _signing(tmp: Path, content: bytes | None = None, target: str | None = None) -> str:
    """yaw30 with link.signing_key = a key file holding ``content`` (or naming ``target``)."""
    if target is None:
        key = tmp / "key.txt"
        key.write_bytes(content)
        target = str(key)
    return edit('transport = "pymavlink" ', f'signing_key = "{target}"\ntransport = "pymavlink" ')


def _hover(text: str = BASE) -> str:
    """yaw30 as a hover at its start point (no steps)."""
    head, tail = text.split("[[trajectory.steps]]", 1)
    return edit('kind = "steps"', 'kind = "hover"', head) + "[safety]" + tail.split("[safety]", 1)[1]


def _steps(n: int, dt: float) -> str:
    """yaw30 with ``n`` yaw steps ``dt`` apart from t = 1 s (an inline array: ~25 bytes a step)."""
    head, tail = BASE.split("[[trajectory.steps]]", 1)
    tail = tail.split("[safety]", 1)[1]
    steps = ", ".join(f"{{t = {1.0 + i * dt!r}, yaw_deg = {30.0 + i % 2}}}" for i in range(n))
    head = edit("yaw_smoothing = 0.0\n", f"yaw_smoothing = 0.0\nsteps = [{steps}]\n", head)
    return head + "[safety]" + tail


# Each case: make(tmp) -> (flight file, extra command-line args, file named in the error line or
# None for the flight file itself, key, regex of the reason). Paths made inside ``tmp``.
# Before the fix (commit 0a403f5) 41 of these 46 cases (K_r_1e308, added later, is the 47th) failed
# both tests (a traceback, a hang, a flight that started, or "not found" for a device / directory);
# five were already refused with one line and are kept as regression guards: name_newline,
# directory, missing, kp_nan, K_r_inf.
def _write(tmp: Path, data: str | bytes, name: str = "f.toml") -> Path:
    p = tmp / name
    p.write_bytes(data.encode() if isinstance(data, str) else data)
    return p


def _fifo(tmp: Path) -> Path:
    p = tmp / "fifo.toml"
    os.mkfifo(p)
    return p


def _link(tmp: Path, target: str) -> Path:
    p = tmp / "link.toml"
    p.symlink_to(target)
    return p


_FF_AT = BASE.index("\n") + 1     # an 0xFF byte at the start of the second line (a comment)
_RAND = random.Random(12)


def _bin(n: int) -> bytes:
    return bytes(_RAND.randrange(256) for _ in range(n)) if n < 100 else \
        bytes([0xB1]) + random.Random(n).randbytes(n - 1)


CASES = {
    # ---- point 7: tracebacks instead of one line
    "random_4k": (lambda t: (_write(t, _bin(4096)), []), None, "file", r"not UTF-8 text: byte 0xb1 at offset 0"),
    "utf16": (lambda t: (_write(t, BASE.encode("utf-16")), []), None, "file", r"not UTF-8 .*UTF-16"),
    "one_0xff": (lambda t: (_write(t, BASE[:_FF_AT].encode() + b"\xff" + BASE[_FF_AT:].encode()), []),
                 None, "file", rf"not UTF-8 text: byte 0xff at offset {_FF_AT}$"),
    "nested_5000": (lambda t: (_write(t, "x = " + "[" * 5000 + "]" * 5000 + "\n"), []), None, "file",
                    r"nested more than 32 deep"),
    "nested_table_5000": (lambda t: (_write(t, "x = " + "{a = " * 5000 + "1" + "}" * 5000 + "\n"), []), None,
                          "file", r"nested more than 32 deep"),
    "int_400_digits": (lambda t: (_write(t, edit("kp = [4.0, 4.0, 4.0]", f"kp = [{'9' * 400}, 4.0, 4.0]")), []),
                       None, "file", r"not valid TOML: control.position.kp\[0\]: integer outside the 64-bit range"),
    "binary_gains": (lambda t: (_write(t, BASE), ["--gains", str(_write(t, _bin(2000), "g.bin"))]),
                     "g.bin", "file", r"gains file refused: not UTF-8 text: byte 0xb1 at offset 0"),
    "name_300": (lambda t: (_write(t, edit('name = "yaw30"', f'name = "{"a" * 300}"')), []), None,
                 "flight.name", r"300 characters, more than the 64 allowed"),
    "name_dash": (lambda t: (_write(t, edit('name = "yaw30"', 'name = "-rf"')), []), None, "flight.name",
                  r"starting with a letter or a digit"),
    "name_newline": (lambda t: (_write(t, edit('name = "yaw30"', 'name = "a\\nb"')), []), None, "flight.name",
                     r"is not a folder name"),
    # ---- point 8: special files
    "link_dev_zero": (lambda t: (_link(t, "/dev/zero"), []), None, "file",
                      r"is a character device, not a regular file"),
    "link_dev_urandom": (lambda t: (_link(t, "/dev/urandom"), []), None, "file", r"is a character device"),
    "fifo": (lambda t: (_fifo(t), []), None, "file", r"is a FIFO \(named pipe\), not a regular file"),
    "directory": (lambda t: ((t / "d.toml").mkdir() or t / "d.toml", []), None, "file", r"is a directory"),
    "missing": (lambda t: (t / "nope.toml", []), None, "file", r"flight file not found"),
    "over_1mib": (lambda t: (_write(t, BASE + ("#" * 99 + "\n") * (LIMITS["flight"] // 100 + 1)), []), None,
                  "file", r"larger than 1 MiB \(\d+ bytes\)"),
    "gains_dev_zero": (lambda t: (_write(t, BASE), ["--gains", "/dev/zero"]), "/dev/zero", "file",
                       r"gains file refused: is a character device"),
    "gains_directory": (lambda t: (_write(t, BASE), ["--gains", str(t)]), ".", "file",
                        r"gains file refused: is a directory"),
    "airframe_dev_zero": (lambda t: (_write(t, edit('airframe = "antx"', 'airframe = "/dev/zero"')), []), None,
                          "flight.airframe", r"/dev/zero: <file>: is a character device"),
    "airframe_directory": (lambda t: (_write(t, edit('airframe = "antx"', f'airframe = "{t}"')), []), None,
                           "flight.airframe", r"is a directory"),
    "key_dev_zero": (lambda t: (_write(t, _signing(t, target="/dev/zero")), []), None, "link.signing_key",
                     r"signing key file /dev/zero: is a character device"),
    "key_directory": (lambda t: (_write(t, _signing(t, target=str(t))), []), None, "link.signing_key",
                      r"is a directory"),
    "key_shadow_like": (lambda t: (_write(t, _signing(t, b"root:$6$abc:19000:0:99999:7:::\n"
                                                         b"daemon:*:19000:0:99999:7:::\n"
                                                         b"bin:*:19000:0:99999:7:::\n")), []),
                        None, "link.signing_key", r"3 lines: a key file holds one line"),
    "key_binary": (lambda t: (_write(t, _signing(t, _bin(300))), []), None, "link.signing_key", r"not UTF-8"),
    "key_control_char": (lambda t: (_write(t, _signing(t, b"pass\x1bword-long\n")), []), None, "link.signing_key",
                         r"non-printable character U\+001B"),
    "key_over_4k": (lambda t: (_write(t, _signing(t, b"a" * 5000)), []), None, "link.signing_key",
                    r"larger than 4 KiB"),
    # ---- point 9: nonsense that passed `check` and flew
    "kp_0": (lambda t: (_write(t, edit("kp = [4.0, 4.0, 4.0]", "kp = [0.0, 4.0, 4.0]")), []), None,
             "control.position.kp[0]", r"value 0 1/s\^2 out of range \(0, inf\)"),
    "kp_1e300": (lambda t: (_write(t, edit("kp = [4.0, 4.0, 4.0]", "kp = [1e300, 4.0, 4.0]")), []), None,
                 "control.position.kp[0]", r"not slower than the attitude loop"),
    "kp_nan": (lambda t: (_write(t, edit("kp = [4.0, 4.0, 4.0]", "kp = [4.0, nan, 4.0]")), []), None,
               "control.position.kp[1]", r"must be finite, got nan"),
    "kd_0": (lambda t: (_write(t, edit("kd = [4.0, 4.0, 4.0]", "kd = [4.0, 4.0, 0.0]")), []), None,
             "control.position.kd[2]", r"out of range \(0, inf\)"),
    "ki_unstable": (lambda t: (_write(t, edit("ki = [0.8, 0.8, 0.8]", "ki = [0.8, 20.0, 0.8]")), []), None,
                    "control.position.ki[1]", r"not below kd kp = 16.*Routh-Hurwitz"),
    "K_r_1e299": (lambda t: (_write(t, edit("K_r = [3.0, 3.0, 17.0]", "K_r = [1e299, 1e299, 1e299]")), []), None,
                  "control.hierarchical.K_r", r"largest K_bar eigenvalue 1e\+299 1/s.*gyro's range 2000 deg/s"),
    "K_r_1e308": (lambda t: (_write(t, edit("K_r = [3.0, 3.0, 17.0]", "K_r = [1e308, 1e308, 1e308]")), []), None,
                  "control.hierarchical.K_r", r"entries must be below 1e300"),  # eigvalsh diverged: traceback
    "K_r_inf": (lambda t: (_write(t, edit("K_r = [3.0, 3.0, 17.0]", "K_r = [3.0, inf, 17.0]")), []), None,
                "control.hierarchical.K_r[1]", r"must be finite, got inf"),
    "k2_1e300": (lambda t: (_write(t, edit("k2 = 5.0", "k2 = 1e300")), ["--law", "geodesic"]), None,
                 "control.geodesic.k2", r"the largest rate \(4.20\) commands"),
    "duration_1e-300": (lambda t: (_write(t, _hover(edit("duration = 10.0 ", "duration = 1e-300 "))), []), None,
                        "flight.duration", r"shorter than one control period \(1/control.rate_hz = 0.004 s\)"),
    "steps_20000_1us": (lambda t: (_write(t, _steps(20000, 1e-6)), []), None, "trajectory.steps",
                        rf"20000 steps, more than the {MAX_STEPS} allowed"),
    "steps_1us_apart": (lambda t: (_write(t, _steps(2, 1e-6)), []), None, "trajectory.steps[1].t",
                        r"less than one control period"),
    "description_10mb": (lambda t: (_write(t, edit('description = "', 'description = "' + "d" * (10 << 20))), []),
                         None, "file", r"larger than 1 MiB"),
    "description_2000": (lambda t: (_write(t, edit('description = "', 'description = "' + "d" * 2000)), []), None,
                         "flight.description", r"characters, more than the 1000 allowed"),
    "omega_n_1e-300": (lambda t: (_write(t, edit("omega_n = 30.0", "omega_n = 1e-300")), []), None,
                       "control.command_filter.omega_n", r"time constant 1/\(xi omega_n\) = 1e\+300 s, longer than"),
    "omega_n_above_nyquist": (lambda t: (_write(t, edit("omega_n = 30.0", "omega_n = 200.0",
                                                        edit("rate_hz = 250 ", "rate_hz = 50 "))),
                                         ["--lockstep"]), None,
                              "control.command_filter.omega_n", r"above the Nyquist frequency .* 157.1 rad/s"),
    "smoothing_1e-300": (lambda t: (_write(t, edit("smoothing = 0.0 ", "smoothing = 1e-300 ")), []), None,
                         "trajectory.smoothing", r"neither 0 nor at least one control period"),
    "takeoff_speed_1e-300": (lambda t: (_write(t, edit("takeoff_speed = 1.0 ", "takeoff_speed = 1e-300 ")), []),
                             None, "trajectory.takeoff_speed", r"out of range \[0.05, 5\]"),
    "torque_Kp_1e3": (lambda t: (_write(t, edit('setpoint_mode = "body_rate"', 'setpoint_mode = "torque"',
                                                edit("[control.position]",
                                                     "[control.inner]\nKp = [0.046, 1000.0, 0.077]\n\n"
                                                     "[control.position]"))), []), None,
                      "control.inner.Kp[1]", r"pitch: the rate loop's crossover b Kp = 450.7 x 1000 .* above 0.5 "
                                             r"control.rate_hz = 125"),
    "torque_N_1e6": (lambda t: (_write(t, edit('setpoint_mode = "body_rate"', 'setpoint_mode = "torque"',
                                               edit("[control.position]", "[control.inner]\nN = [1e6, 100.0, 100.0]\n\n"
                                                    "[control.position]"))), []), None,
                     "control.inner.N[0]", r"roll: derivative filter N = 1e\+06 rad/s is above the Nyquist"),
    "max_rate_above_gyro": (lambda t: (_write(t, edit("max_rate_deg_s = 900.0", "max_rate_deg_s = 1e9")), []),
                            None, "safety.max_rate_deg_s", r"out of range \(0, 2000\]"),
}


def _limits():  # in the child: bounded memory (the old reader of /dev/zero took 7.3 GB)
    resource.setrlimit(resource.RLIMIT_AS, (4 * GIB, 4 * GIB))


def _popen(argv, tmpdir: Path, cwd: Path) -> subprocess.Popen:
    env = dict(os.environ, TMPDIR=str(tmpdir))
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, errors="replace",
                            env=env, cwd=cwd, preexec_fn=_limits)


def _wait(p: subprocess.Popen, deadline: float) -> tuple[int, str, str]:
    try:
        so, se = p.communicate(timeout=max(1.0, deadline - time.monotonic()))
    except subprocess.TimeoutExpired:
        p.kill()
        so, se = p.communicate()
        se += "\n<timed out: the command hung>"
    return p.returncode, so, se


def _make_cases(tmp_path: Path) -> dict:
    """name -> (flight file, extra args, file named in the error, key, reason, tmpdir, logs, case dir)."""
    out = {}
    for name, (make, named, key, reason) in CASES.items():
        d = tmp_path / name
        d.mkdir()
        flight, extra = make(d)
        (d / "tmpdir").mkdir()
        err_file = flight if named is None else (d if named == "." else Path(named) if named.startswith("/")
                                                   else d / named)
        out[name] = (flight, extra, err_file, key, reason, d / "tmpdir", d / "logs", d)
    return out


def _check_one_line(command: str, name: str, rc: int, lines: list[str], err_file: Path, key: str,
                    reason: str) -> None:
    assert rc == 2, (name, rc, lines[-20:])
    assert not any("Traceback" in ln for ln in lines), (name, lines[-30:])
    assert len(lines) == 1, (name, lines[:5])
    head = f"offboard {command}: error: {err_file}: {key}: "
    assert lines[0].startswith(head), (name, lines[0][:300], head)
    assert re.search(reason, lines[0][len(head):]), (name, lines[0][:300], reason)
    assert len(lines[0]) < 600, (name, len(lines[0]))  # one readable line, not a dump of the input


@pytest.mark.slow  # dozens of subprocesses at once: 15-50 s on a loaded 2-core machine
def test_check_refuses_every_hostile_or_meaningless_file_with_one_line(tmp_path):
    """``offboard check`` of each case: one line each. The cases with the same options are checked
    by one ``offboard check F1 F2 ...`` (each refused file one line, in order, exit 2); three are
    also checked alone (the one-file path: exit 2 through the CLI's error handler)."""
    cases = _make_cases(tmp_path)
    groups: dict[tuple, list[str]] = {}
    for name, c in cases.items():
        groups.setdefault(tuple(c[1]), []).append(name)
    procs = []
    for extra, names in groups.items():
        argv = [str(OFFBOARD), "check", *[str(cases[n][0]) for n in names], *extra]
        procs.append((names, _popen(argv, tmp_path, tmp_path)))
    for name in ("fifo", "link_dev_zero", "nested_5000"):
        procs.append(([name], _popen([str(OFFBOARD), "check", str(cases[name][0])], tmp_path, tmp_path)))
    deadline = time.monotonic() + 240.0
    for names, p in procs:
        rc, so, se = _wait(p, deadline)
        lines = se.strip().splitlines()
        assert rc == 2 and len(lines) == len(names) and "Traceback" not in se, (names, rc, se[-3000:])
        assert "OK" not in so, (names, so[-2000:])
        for name, line in zip(names, lines):
            _flight, _extra, err_file, key, reason, *_ = cases[name]
            _check_one_line("check", name, rc, [line], err_file, key, reason)
    record("badinput_check_cases", len(cases))  # docs/reliability.md, section 7


@pytest.mark.slow  # dozens of subprocesses at once: 15-50 s on a loaded 2-core machine
def test_fly_refuses_them_before_anything_starts(tmp_path):
    """``offboard fly FILE --mock --lockstep --logs DIR`` of each case: exit 2, one line, no run
    folder, no mock (its work folder would be in the private, still empty TMPDIR), nothing on stdout."""
    cases = _make_cases(tmp_path)
    procs = {}
    for name, (flight, extra, err_file, key, reason, tmpdir, logs, d) in cases.items():
        argv = [str(OFFBOARD), "fly", str(flight), *extra, "--mock", "--lockstep", "--logs", str(logs),
                "--connect-timeout", "5"]
        procs[name] = _popen(argv, tmpdir, d)
    deadline = time.monotonic() + 240.0
    for name, p in procs.items():
        rc, so, se = _wait(p, deadline)
        flight, extra, err_file, key, reason, tmpdir, logs, d = cases[name]
        _check_one_line("fly", name, rc, se.strip().splitlines(), err_file, key, reason)
        assert not logs.exists() or not any(logs.iterdir()), (name, list(logs.iterdir()))  # no run folder
        assert not any(tmpdir.iterdir()), (name, list(tmpdir.iterdir()))  # no mock work folder: no mock
        assert so == "", (name, so[:500])
    record("badinput_fly_cases", len(cases))  # docs/reliability.md, section 7


# --------------------------------------------------------------------- what stays valid
@pytest.mark.parametrize("path", sorted(p.name for p in FLIGHTS.glob("*.toml") if p.name != "rigidbody_spinup.toml"))
@pytest.mark.parametrize("law", ["hierarchical", "geodesic"])
def test_shipped_flights_pass_the_limits_with_both_laws(path, law):
    cfg = load_flight(FLIGHTS / path, {"law": law})
    assert cfg.control.law == law


def test_limits_reject_only_the_step_over_them(tmp_path):
    """The bounds are where the docs say: one control period, 1000 steps, 64 characters."""
    ok = [(_steps(MAX_STEPS, 0.004), None),                                   # 1000 steps one period apart
          (edit('name = "yaw30"', f'name = "{"n" * 64}"'), None),
          (edit("omega_n = 30.0", "omega_n = 250.0", edit("duration = 10.0 ", "duration = 0.004 ",
                edit("\nt = 1.0\n", "\nt = 0.0\n"))), None),
          (edit("smoothing = 0.0 ", "smoothing = 0.004 "), None),
          (edit("omega_n = 30.0", "omega_n = 0.1"), None)]                    # tau = 10 s = the duration
    for i, (text, _) in enumerate(ok):
        p = tmp_path / f"ok{i}.toml"
        p.write_text(text)
        load_flight(p, load_airframe=False)
    bad = [_steps(MAX_STEPS + 1, 0.004), _steps(2, 0.0039),
           edit('name = "yaw30"', f'name = "{"n" * 65}"'),
           edit("omega_n = 30.0", "omega_n = 0.099")]
    for i, text in enumerate(bad):
        p = tmp_path / f"bad{i}.toml"
        p.write_text(text)
        with pytest.raises(Exception):
            load_flight(p, load_airframe=False)


# --------------------------------------------------------------------- the reader itself
def test_reader_reads_regular_files_and_says_why_not(tmp_path):
    f = tmp_path / "a.toml"
    f.write_bytes(b"\xef\xbb\xbfa = 1\n")                       # a UTF-8 byte-order mark is skipped
    assert read_toml(f, "flight") == {"a": 1}
    assert read_bytes(f, "flight", limit=9) == f.read_bytes()    # exactly at the limit: read
    with pytest.raises(UserFileError, match=r"larger than 8 bytes"):
        read_bytes(f, "flight", limit=8)
    os.mkfifo(tmp_path / "p")
    t0 = time.monotonic()
    with pytest.raises(UserFileError, match="FIFO"):
        read_text(tmp_path / "p", "flight")
    assert time.monotonic() - t0 < 5.0                           # refused, not waited on
    with pytest.raises(UserFileError, match="is a character device"):
        read_bytes("/dev/zero", "flight")
    # /proc files say st_size 0: the read itself is bounded
    with pytest.raises(UserFileError, match="larger than 16 bytes"):
        read_bytes("/proc/self/status", "flight", limit=16)
    if os.geteuid() != 0:
        f.chmod(0)
        with pytest.raises(UserFileError, match="permission denied"):
            read_bytes(f, "flight")


def test_a_flight_file_linked_to_dev_zero_is_refused_at_once_in_little_memory(tmp_path):
    """``offboard check`` of a flight file that is a symlink to /dev/zero: refused (exit 2, one
    line) in about the interpreter's start-up time and memory (the issue: 7.3 GB in 12 s, read
    without bound). The peak memory is the process's own ``VmHWM`` (/proc/self/status, read as
    it exits): the rusage of a child forked from pytest counts pytest's pages too. Bounds wide
    for a loaded machine; the figures go to docs/reliability.md."""
    link = _link(tmp_path, "/dev/zero")
    status = tmp_path / "status"
    code = ("import sys\ntry:\n    from offboard.cli import main\n    rc = main(sys.argv[2:])\nfinally:\n"
            "    open(sys.argv[1], 'w').write(open('/proc/self/status').read())\nsys.exit(rc)\n")
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, "-c", code, str(status), "check", str(link)], capture_output=True,
                       text=True, timeout=60, preexec_fn=_limits)
    took = time.monotonic() - t0
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1 and "is a character device, not a regular file" in lines[0], lines
    peak_mb = int(re.search(r"^VmHWM:\s+(\d+) kB", status.read_text(), re.M).group(1)) / 1024.0
    assert peak_mb < 400.0, peak_mb        # the interpreter and its imports, not the device
    assert took < 30.0, took
    record("badinput_dev_zero_check_s", took, unit="s")
    record("badinput_dev_zero_check_peak_mb", peak_mb, unit="MB")


def test_the_reader_refuses_special_files_in_microseconds(tmp_path):
    """The reader's refusal of /dev/zero and of a FIFO: an ``lstat``/``open(O_NONBLOCK)``/
    ``fstat``, never a read (best of 200 calls each; the bound is a thousand times the figure)."""
    fifo = tmp_path / "p"
    os.mkfifo(fifo)
    best = {}
    for what, path in (("dev_zero", "/dev/zero"), ("fifo", fifo)):
        t_best = math.inf
        for _ in range(200):
            t0 = time.perf_counter()
            try:
                read_bytes(path, "flight")
            except UserFileError:
                pass
            else:
                raise AssertionError(f"{path} was read")
            t_best = min(t_best, time.perf_counter() - t0)
        best[what] = t_best
    assert best["dev_zero"] < 0.05 and best["fifo"] < 0.05, best
    record("reader_dev_zero_us", best["dev_zero"] * 1e6, unit="us")  # docs/reliability.md, section 7
    record("reader_fifo_us", best["fifo"] * 1e6, unit="us")


def test_signing_key_rules_and_warnings(tmp_path):
    key = tmp_path / "k"
    key.write_text("correct horse battery staple\n")
    key.chmod(0o600)
    assert len(load_key(key)) == 32 and key_file_warnings(key) == []
    key.chmod(0o644)                                             # ssh would refuse; we warn
    assert any("accessible by group or others (mode 0644); chmod 600" in w for w in key_file_warnings(key))
    key.write_text("x\n")
    key.chmod(0o600)
    assert any("passphrase of 1 character(s)" in w for w in key_file_warnings(key))
    key.write_text("ab" * 32)                                    # 64 hex: a key, not a short passphrase
    assert key_file_warnings(key) == []
    key.write_text("a" * 1025)
    with pytest.raises(KeyFileError, match="longer than a passphrase"):
        load_key(key)
    key.write_text("line one\nline two\n")
    with pytest.raises(KeyFileError, match="2 lines"):
        load_key(key)


# --------------------------------------------------------------------- the other commands' files
#: command -> (argv before the file, argv after, prefix of the error line after the file)
COMMANDS = {
    "tune": (["tune"], [], "offboard tune: error: {f}: <file>: "),
    "tune_robustness": (["tune", "--robustness"], [], "offboard tune: error: {f}: <file>: "),
    "sim": (["sim"], ["--no-plots"], "offboard sim: error: {f}: "),
    "params_push": (["params", "push"], ["--connect-timeout", "1"], "offboard params: error: {f}: "),
}
#: hostile file -> (make(dir) -> path, regex of the reason). Before the fix each hung (FIFO), read
#: without bound (/dev/zero) or ended in a UnicodeDecodeError / RecursionError traceback.
FILES = {
    "fifo": (_fifo, r"is a FIFO"),
    "link_dev_zero": (lambda t: _link(t, "/dev/zero"), r"is a character device, not a regular file"),
    "random_4k": (lambda t: _write(t, _bin(4096)), r"not UTF-8 text: byte 0xb1 at offset 0"),
    "nested_5000": (lambda t: _write(t, "x = " + "[" * 5000 + "]" * 5000 + "\n"), r"nested more than 32 deep"),
}


@pytest.mark.slow  # dozens of subprocesses at once: 15-50 s on a loaded 2-core machine
def test_tune_sim_and_params_refuse_hostile_files_with_one_line(tmp_path):
    procs = {}
    for cmd, (pre, post, head) in COMMANDS.items():
        for kind, (make, reason) in FILES.items():
            d = tmp_path / f"{cmd}-{kind}"
            d.mkdir()
            f = make(d)
            out = d / "out"
            extra = ["--out", str(out)] if cmd == "sim" else []
            procs[(cmd, kind)] = (_popen([str(OFFBOARD), *pre, str(f), *post, *extra], tmp_path, d), f, head, reason,
                                  out)
    deadline = time.monotonic() + 240.0
    for (cmd, kind), (p, f, head, reason, out) in procs.items():
        rc, so, se = _wait(p, deadline)
        lines = se.strip().splitlines()
        assert rc == 2 and len(lines) == 1 and "Traceback" not in se, (cmd, kind, rc, se[-1500:])
        assert lines[0].startswith(head.format(f=f)), (cmd, kind, lines[0][:300])
        assert re.search(reason, lines[0]), (cmd, kind, lines[0][:300])
        assert not out.exists(), (cmd, kind)  # nothing written
    record("badinput_other_commands_cases", len(procs))  # docs/reliability.md, section 7


def test_longest_flight_name_makes_a_run_folder(tmp_path):
    """flight.name of 300 characters failed with OSError 36 (ENAMETOOLONG) after connecting; the
    longest name accepted now (64) gives a run folder name far below NAME_MAX (255 bytes)."""
    from offboard.flight.log import FlightLog

    p = tmp_path / "long.toml"
    p.write_text(edit('name = "yaw30"', f'name = "{"n" * 64}"'))
    cfg = load_flight(p, load_airframe=False)
    logs = [FlightLog(cfg, tmp_path / "logs") for _ in range(2)]  # the second gets a "-2" suffix
    try:
        names = sorted(lg.path.name for lg in logs)
        assert all(lg.path.is_dir() for lg in logs) and len(set(names)) == 2
        assert max(len(n.encode()) for n in names) <= 64 + 17 + 2 < os.pathconf(tmp_path, "PC_NAME_MAX")
    finally:
        for lg in logs:
            lg.close()
