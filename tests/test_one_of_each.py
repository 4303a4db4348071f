"""Issue 17's "one of each": one TOML writer, one TOML loader error shape, one ``.params`` writer,
one URL grammar, one free-port policy.

The texts the project writes stay byte for byte what the old writers wrote: the expected texts in
``tests/fixtures/userfile/`` were written by the old code (the run folder's ``flight.toml`` of two
shipped flights, a gains file, the ``.params`` of ``offboard tune --qgc`` and of ``offboard params
pull``, an airframe as ``offboard identify`` wrote it) before the writers were merged. Where the
old writers were wrong (a line break or DEL in a string or a path, a key that is not bare, a
parameter name with a tab, ``udp://`` taken for ``udpin://``), the new behaviour is tested here.
"""

from __future__ import annotations

import math
import socket
import tomllib
from pathlib import Path

import numpy as np
import pytest

from offboard.files.qgcparams import read_qgc_params
from offboard.files.userfile import KeyedFileError, TomlWriteError, dump_toml
from offboard.flight.config import FlightFileError, load_flight, read_gains_file
from offboard.flight.transport.base import parse_url as transport_parse_url
from offboard.link.linkurl import FREE_PORT_RANGE, LinkUrl, free_udp_port, parse_url
from offboard.tools.params import Param, format_qgc_params
from offboard.tuning.config import TuningError, load_tuning
from offboard.tuning.gains import GainsError, dumps_gains, read_gains, write_qgc_params
from offboard.vehicles.airframe import AirframeError, load_airframe

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "tests" / "fixtures" / "userfile"


def _gains_doc() -> dict:
    """A gains document with every kind of value ``offboard tune`` writes (nan, inf, numpy)."""
    return {
        "meta": {"tuning_file": "tuning/antx.toml", "airframe": "/a/b c/antx.toml", "airframe_name": "ANT-X \"2\"",
                 "objective": "minimax", "starts": 2, "seed": np.int64(7), "separation_required": 10.0,
                 "N_px4": 99.82, "seconds": 1.25, "utc": "2026-12-21T04:30:00+00:00", "version": "0.1.0"},
        "roll": {"Kp": 0.046, "Ki": 0.038, "Kd": 0.001, "N": np.float64(108.76), "J": 0.9876543210123, "J_S": 0.5,
                 "J_R": 1.0000000000000002, "w_peak": 12.5, "feasible": True, "starts_feasible": 2,
                 "starts_spread": math.nan, "gain_margin": math.inf, "gain_margin_db": math.inf, "w_pc": math.nan,
                 "phase_margin_deg": 61.3, "w_gc": 20.1, "delay_margin": 0.05, "stability_margin": -math.inf,
                 "bandwidth": 30.0, "bandwidth_T": 45.0, "seconds": 0.6, "K_bar_rule": True,
                 "W_S": {"dc": 1e-4, "freq": 21.0, "mag": 1.0, "hf": 1.7}, "W_R": {"max": 0.06},
                 "plant": {"A": [[-1.0, 2.5e-07], [1.0, 0.0]], "B": [[1.0], [0.0]], "C": [[0.0, 1234.5]],
                           "D": [[0.0]], "rotor_tau": 0.03, "delay": 0.012, "pade_order": 3},
                 "K_bar": 10.0, "K_r": 10.0, "separation": 3.0, "separation_ok": False, "J_px4": 0.99},
        "px4": {"MC_ROLLRATE_P": 0.046, "MC_ROLLRATE_I": 0.038, "MC_ROLLRATE_D": 0.001, "MC_ROLLRATE_K": 1.0,
                "IMU_DGYRO_CUTOFF": 15.886619},
        "extra": {"note": "back\\slash", "list": [1, 2.0, "x", True, []]},
    }


# ---- byte for byte ------------------------------------------------------------------------------

@pytest.mark.parametrize("name, overrides", [("waypoints_box", {"seed": 3, "law": "geodesic"}),
                                             ("ident_roll", {"transport": "mavsdk"})])
def test_run_folder_flight_toml_is_the_old_text(name, overrides):
    """The file as flown (arrays of tables, excitation, overrides in the header) is unchanged."""
    text = load_flight(ROOT / "flights" / f"{name}.toml", overrides=overrides).to_toml()
    assert text.replace(str(ROOT), "{ROOT}") == (GOLDEN / f"{name}.as_flown.toml").read_text()


def test_gains_file_and_params_files_are_the_old_text(tmp_path):
    doc = _gains_doc()
    text = dumps_gains(doc)
    assert text == (GOLDEN / "gains.toml").read_text()
    back = tomllib.loads(text)
    assert math.isnan(back["roll"]["starts_spread"]) and back["roll"]["gain_margin"] == math.inf
    assert back["roll"]["stability_margin"] == -math.inf and back["meta"]["seed"] == 7
    write_qgc_params(doc["px4"], tmp_path / "g.params")
    assert (tmp_path / "g.params").read_text() == (GOLDEN / "gains.params").read_text()
    pulled = [Param("MC_ROLLRATE_P", 0.15000000596046448, 9, 0, 3), Param("SYS_AUTOSTART", 4001, 6, 1, 3),
              Param("IMU_DGYRO_CUTOFF", 30.0, 9, 2, 3), Param("COM_RC_IN_MODE", 1, 1, 3, 3)]
    assert format_qgc_params(pulled, 2, 1, header="pulled by offboard params pull from PX4 v1.16 (sys 2)") \
        == (GOLDEN / "pull.params").read_text()
    q = read_qgc_params(GOLDEN / "gains.params")
    assert q["IMU_DGYRO_CUTOFF"] == (15.886618614196777, 9, 1, 1) and len(q) == 5


def test_identify_airframe_text_by_the_one_writer():
    """``offboard identify``'s airframe layout (header, comments under a table, numpy values),
    written by :func:`dump_toml` with ``finite=True``: the old text; a nan is refused."""
    af = {"name": "antx_ident", "description_x": "id é",
          "body": {"mass": 0.8, "arm": np.float32(0.125), "frame": "x"},
          "plant": {"delay": 0.012, "roll": {"num": [np.float64(1234.5)], "den": np.array([1.0, 25.0, 0.0])},
                    "pitch": {"num": [1.0], "den": [1.0, 2.0]}},
          "rate_controller": {"integrator": "px4", "derivative_filter_N": np.int64(100)}}
    comments = {"plant": ["Identified by offboard identify (pbsid) from x.ulg", "fit 91.2 %"]}
    text = dump_toml(af, header=["ANT-X airframe", "", "identified"], comments=comments, finite=True)
    assert text == (GOLDEN / "identify_airframe.toml").read_text()
    with pytest.raises(ValueError, match=r"^non-finite number nan$"):
        dump_toml({"plant": {"delay": float("nan")}}, finite=True)


# ---- where the old writers were wrong ------------------------------------------------------------

def test_strings_keys_and_comments_that_broke_the_old_writers_read_back():
    """A line break, a quote, DEL and other control characters in a string (gains' writer wrote
    a raw line break; JSON's escaping, the flight writer's, leaves DEL raw, which TOML forbids),
    keys that are not bare (identify's wrote ``a.b = 1``: a dotted key), comments with breaks."""
    data = {"meta": {"note": 'two\nlines "q" \\ \x7f \x01 \t é', "a.b": 1, "": 2, "x y": [1.5, -0.0]},
            "t": {"s p": {"k": "v"}}, "arr": [{"i": 1}, {"i": 2, "sub": {"j": 3}}]}
    text = dump_toml(data, header=["path /tmp/x\ny.toml", "ctrl \x1b"], comments={"meta": ["c\nd"]},
                     key_comments={"note": "a\nb"})
    assert tomllib.loads(text) == data
    assert "\\u007f" in text and "\x7f" not in text
    assert tomllib.loads(dumps_gains({"meta": {"note": "line\nbreak \x7f"}}))["meta"]["note"] == "line\nbreak \x7f"


def test_flight_as_flown_reads_back_when_its_path_has_a_line_break(tmp_path):
    folder = tmp_path / "odd\nname"
    folder.mkdir()
    src = folder / "yaw135.toml"
    src.write_text((ROOT / "flights" / "yaw135.toml").read_text())
    cfg = load_flight(src, load_airframe=False)
    text = cfg.to_toml()
    assert text.startswith(f"# Flight file as flown, written by offboard from {tmp_path}/odd\n# name/yaw135.toml.\n")
    doc = tomllib.loads(text)
    assert doc["flight"]["name"] == cfg.flight.name


def test_writer_refuses_what_toml_cannot_hold():
    for bad, why in [({"a": None}, "cannot write NoneType"), ({"a": [{"b": 1}, 2]}, "cannot write dict"),
                     ({"a": "\ud800"}, "lone surrogate"), ({1: 2}, "key must be a string")]:
        with pytest.raises(TomlWriteError, match=why):
            dump_toml(bad)
    assert issubclass(TomlWriteError, TypeError) and issubclass(TomlWriteError, ValueError)


def test_params_writer_and_reader_refuse_broken_lines(tmp_path):
    with pytest.raises(ValueError, match=r"^not a PX4 parameter name: 'MC_ROLL\\tRATE'$"):
        write_qgc_params({"MC_ROLL\tRATE": 1.0}, tmp_path / "x.params")
    assert not (tmp_path / "x.params").exists()
    bad = tmp_path / "bad.params"
    bad.write_text("# x\n1\t1\tMC_ROLLRATE_P\t0.1\tREAL32\n")
    with pytest.raises(ValueError) as e:
        read_qgc_params(bad)
    assert str(e.value) == (f"{bad}:2: vehicle id, component id and type must be integers, "
                            "got '1', '1', 'REAL32'")
    bad.write_text("1\t1\tMC_ROLLRATE_P\tfast\t9\n")
    with pytest.raises(ValueError, match=r":1: MC_ROLLRATE_P: value 'fast' is not a number$"):
        read_qgc_params(bad)


# ---- one loader error shape ------------------------------------------------------------------------

def test_every_loader_names_file_key_reason_in_one_line(tmp_path):
    missing = tmp_path / "nope.toml"
    bad = tmp_path / "bad.toml"
    bad.write_text("a = [1,\n")
    cases = [(load_tuning, TuningError, "<file>", "file not found"),
             (load_airframe, AirframeError, "<file>", "file not found"),
             (read_gains, GainsError, "<file>", "file not found"),
             (load_flight, FlightFileError, "file", "flight file not found"),
             (read_gains_file, FlightFileError, "file", "gains file refused: file not found")]
    for load, cls, key, reason in cases:
        with pytest.raises(cls) as e:
            load(missing)
        assert isinstance(e.value, KeyedFileError)
        assert (e.value.file, e.value.key, e.value.reason) == (str(missing), key, reason)
        assert str(e.value) == f"{missing}: {key}: {reason}"
        with pytest.raises(cls) as e:
            load(tmp_path)
        assert str(e.value).endswith(f": {key}: " + ("gains file refused: " if load is read_gains_file else "")
                                     + "is a directory, not a file")
        with pytest.raises(cls) as e:
            load(bad)
        assert str(e.value).startswith(f"{bad}: {key}: ") and "not valid TOML" in str(e.value)
        assert "\n" not in str(e.value)
    with pytest.raises(FlightFileError) as e:
        load_flight(missing)
    assert e.value.path == str(missing)  # the flight error keeps its attribute name


def test_gains_rules_are_the_same_for_tune_and_fly(tmp_path):
    p = tmp_path / "g.toml"
    doc = {a: {"Kp": 0.1, "Ki": 0.1, "Kd": 0.0, "N": 100.0, "K_bar": 10.0, "K_r": 10.0} for a in ("roll", "pitch")}
    doc["yaw"] = {"Kp": 0.1, "Ki": 0.1, "Kd": -1.0, "N": 0.0, "K_bar": 10.0, "K_r": 10.0}
    p.write_text(dump_toml(doc))
    with pytest.raises(GainsError) as tune_err:
        read_gains(p)
    with pytest.raises(FlightFileError) as fly_err:
        read_gains_file(p)
    assert str(tune_err.value) == f"{p}: yaw.Kd: must be >= 0, got -1"
    assert str(fly_err.value) == f"{p}: yaw.Kd: gains file refused: must be >= 0, got -1"


# ---- one URL grammar -------------------------------------------------------------------------------

def test_one_url_grammar_for_the_transports_and_the_flight_file():
    assert parse_url("udpin://0.0.0.0:14540") == LinkUrl("udpin", host="0.0.0.0", port=14540)
    assert transport_parse_url("udpin://0.0.0.0:14540") == ("udpin", "0.0.0.0", 14540)
    assert transport_parse_url("tcpout://[::1]:5760") == ("tcpout", "::1", 5760)
    assert transport_parse_url("serial:///dev/ttyACM0:921600") == ("serial", "/dev/ttyACM0", 921600)
    assert transport_parse_url("udpin://127.0.0.1:0") == ("udpin", "127.0.0.1", 0)  # bind(2): the kernel picks
    for bad, why in [("udp://0.0.0.0:14540", "old spelling: write udpin://"),
                     ("udpout://127.0.0.1:0", "port 0 outside 1"),
                     ("serial:///dev/ttyS1", "expected serial:///dev/DEVICE:BAUD"),
                     ("serial:///dev/ttyS1:12345", "baud rate 12345"), ("udpin://:14540", "expected udpin://HOST:PORT"),
                     ("UDPIN://h:1", "bad URL"), ("udpin://h:70000", "outside 0..65535")]:
        for parse in (parse_url, transport_parse_url):
            with pytest.raises(ValueError, match=why):
                parse(bad)
    with pytest.raises(FlightFileError) as e:  # a flight's link must be found by the vehicle
        load_flight(ROOT / "flights" / "yaw135.toml", {"url": "udpin://0.0.0.0:0"}, load_airframe=False)
    assert e.value.key == "link.url" and "port 0 outside 1..65535" in e.value.reason


# ---- one free-port policy ----------------------------------------------------------------------------

def test_free_ports_are_drawn_not_asked_of_the_kernel():
    """Both helpers draw from 20000-59999, so some ports fall below the kernel's ephemeral range
    (its port-0 choices never do): a just-released kernel port is not handed out twice.
    P(no draw below 32768 in 100) = 0.68^100 ~ 2e-17."""
    from mock_fcu.testing import free_udp_port as mock_free_port

    lo_kernel = int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    ports = [mock_free_port() for _ in range(50)] + [free_udp_port() for _ in range(50)]
    assert all(FREE_PORT_RANGE[0] <= p < FREE_PORT_RANGE[1] for p in ports)
    assert any(p < lo_kernel for p in ports), (lo_kernel, sorted(ports)[:5])
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", ports[-1]))  # free right now


def _released_kernel_ports(source: str) -> list[int]:
    """Lines where ``source`` asks the kernel for a port (``bind((host, 0))`` on a
    ``with socket.socket(...) as s:``) and lets the number out of the ``with`` (returned, or a
    name assigned from ``s.getsockname()`` read after the block): a port released before it is
    used, which the one policy (:func:`offboard.link.linkurl.free_udp_port`) draws instead. A
    socket the code binds to port 0 and keeps (a test's scripted vehicle, a relay) is not one:
    nothing else can take its port while it is held."""
    import ast

    tree = ast.parse(source)
    parents = {c: n for n in ast.walk(tree) for c in ast.iter_child_nodes(n)}
    bad = []
    for w in ast.walk(tree):
        if not isinstance(w, ast.With):
            continue
        socks = {i.optional_vars.id for i in w.items if isinstance(i.optional_vars, ast.Name)
                 and isinstance(i.context_expr, ast.Call) and ast.unparse(i.context_expr.func) == "socket.socket"}
        body = [n for stmt in w.body for n in ast.walk(stmt)]
        binds_0 = any(isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute) and n.func.attr == "bind"
                      and ast.unparse(n.func.value) in socks and n.args and isinstance(n.args[0], ast.Tuple)
                      and isinstance(n.args[0].elts[-1], ast.Constant) and n.args[0].elts[-1].value == 0
                      for n in body)
        if not binds_0:
            continue
        if any(isinstance(n, ast.Return) and n.value is not None and "getsockname" in ast.unparse(n.value)
               for n in body):
            bad.append(w.lineno)
            continue
        names = {t.id for n in body if isinstance(n, ast.Assign) and "getsockname" in ast.unparse(n.value)
                 for t in n.targets if isinstance(t, ast.Name)}
        scope = w
        while scope in parents and not isinstance(scope, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Module)):
            scope = parents[scope]
        if any(isinstance(n, ast.Name) and isinstance(n.ctx, ast.Load) and n.id in names
               and n.lineno > (w.end_lineno or w.lineno) for n in ast.walk(scope)):
            bad.append(w.lineno)
    return bad


def test_released_kernel_port_finder_sees_the_old_helpers():
    held = 'with socket.socket() as s:\n    s.bind(("127.0.0.1", 0))\n    port = s.getsockname()[1]\n    use(port)\n'
    returned = 'def f():\n    with socket.socket() as s:\n        s.bind(("127.0.0.1", 0))\n' \
               '        return s.getsockname()[1]\n'
    escaped = 'def f():\n    with socket.socket() as s:\n        s.bind(("127.0.0.1", 0))\n' \
              '        port = s.getsockname()[1]\n    use(port)\n'
    drawn = 'with socket.socket() as s:\n    s.bind(("127.0.0.1", 14549))\n    port = 1\nuse(port)\n'
    assert [_released_kernel_ports(t) for t in (held, returned, escaped, drawn)] == [[], [2], [2], []]


def test_no_code_hands_out_a_released_kernel_port():
    """Every free port the tests and the code hand to another socket or process comes from the one
    policy; linkurl's own last resort (a full range) is the exception."""
    files = [p for d in ("offboard", "mock_fcu", "tests", "bench", "tools") for p in sorted((ROOT / d).rglob("*.py"))]
    bad = [f"{p.relative_to(ROOT)}:{line}" for p in files if p != ROOT / "offboard" / "link" / "linkurl.py"
           for line in _released_kernel_ports(p.read_text(encoding="utf-8"))]
    assert len(files) > 200 and bad == []


def test_free_tcp_port_is_drawn_from_the_same_range_and_listenable():
    """:func:`offboard.link.linkurl.free_tcp_port` (a gRPC server's port: tests/test_third_party_grpc.py)
    follows the same policy, for TCP."""
    from offboard.link.linkurl import free_tcp_port

    lo_kernel = int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    ports = [free_tcp_port() for _ in range(100)]
    assert all(FREE_PORT_RANGE[0] <= p < FREE_PORT_RANGE[1] for p in ports)
    assert any(p < lo_kernel for p in ports)
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", ports[-1]))
        s.listen(1)


def test_params_push_reads_a_gains_file_without_the_tuning_stack(tmp_path):
    """``offboard params push GAINS.toml`` checks the file by the one gains validator
    (:mod:`offboard.files.gainsfile`), not by importing :mod:`offboard.tuning` (scipy, the synthesis)."""
    import subprocess
    import sys

    p = tmp_path / "g.toml"
    gains = {"Kp": 0.1, "Ki": 0.1, "Kd": 0.0, "N": 100.0, "K_bar": 10.0, "K_r": 10.0}
    doc: dict = {a: dict(gains) for a in ("roll", "pitch", "yaw")}
    doc["px4"] = {"MC_ROLLRATE_P": 0.1, "IMU_DGYRO_CUTOFF": 15.9}
    p.write_text(dump_toml(doc))
    code = ("import sys; from offboard.tools.params import read_param_file; v, t = read_param_file(sys.argv[1]); "
            "print(sorted(v.items()), t, sorted(m for m in sys.modules if m.startswith('offboard.tuning')))")
    r = subprocess.run([sys.executable, "-c", code, str(p)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[('IMU_DGYRO_CUTOFF', 15.9), ('MC_ROLLRATE_P', 0.1)] None []"
    doc["yaw"]["Kd"] = -1.0
    p.write_text(dump_toml(doc))
    r = subprocess.run([sys.executable, "-c", code, str(p)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and r.stderr.strip().splitlines()[-1].endswith(f"{p}: yaw.Kd: must be >= 0, got -1")
