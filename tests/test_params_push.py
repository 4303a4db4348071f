"""``offboard params push / pull`` against the real mock FCU over UDP, and the protocol pieces.

* encoding: PX4's bytewise INT32 in the float field, float32 rounding of REAL32, and a PARAM_SET
  packet that carries the 4 bytes exactly (also a signalling-NaN pattern, which a float would lose);
* the tuned gains of ``offboard tune tuning/antx.toml`` pushed (GCS link, ``udpout``), read back
  equal, pulled again (API link, ``udpin``) equal, and read by a plain pymavlink client equal;
* INT32 parameters set and read as integers (and what a float-valued PARAM_SET does on PX4);
* QGC ``.params`` files, ``--dry-run``, unknown names, the armed refusal and ``--force``;
* retries and missing list indices over a lossy link (a UDP proxy that drops PARAM_VALUEs);
* the acceptance flight: the yaw-step experiment (``flights/yaw30.toml``) flown against a mock
  whose rate controller got the tuned gains by ``params push``, next to a mock booted with the
  same gains (``--param``) and one with the airframe's defaults: the pushed flight reproduces the
  booted one and differs from the default one.
"""

from __future__ import annotations

import json
import math
import select
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mock_fcu.testing import free_udp_port, start_mock
from offboard.cli import main as offboard_main
from offboard.tools.params import (
    MAV_PARAM_TYPE_INT32,
    MAV_PARAM_TYPE_REAL32,
    ParamClient,
    ParamsError,
    UnknownParameter,
    decode_param_bytes,
    encode_param_bytes,
    float32,
    read_param_file,
)
from offboard.tuning.gains import read_gains, read_qgc_params
from offboard.vehicles.airframe import load_airframe

from _shared import shipped_flight

REPO = Path(__file__).resolve().parents[1]
OFFBOARD = [sys.executable, "-c", "import sys; from offboard.cli import main; sys.exit(main())"]


# ---------------------------------------------------------------------------------- helpers
def cli(capsys, *argv) -> tuple[int, str, str]:
    """Run ``offboard ARGV`` in this process; (exit code, stdout, stderr)."""
    capsys.readouterr()
    rc = offboard_main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def gcs_url(mock) -> str:
    """A ground tool listens on the port the GCS link sends to (as one must with PX4, which
    latches the link's first sender for good: tools from other ports get no answers)."""
    return f"udpin://127.0.0.1:{mock.gcs_port}"


def bound_to_gcs_port(mock) -> socket.socket:
    """A UDP socket on the port the mock's GCS link sends to (SO_REUSEADDR, as pymavlink's
    udpin: the socket bound last gets the datagrams, the earlier one again once it closes)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.bind(("127.0.0.1", mock.gcs_port))
    return s


def api_url(mock) -> str:
    return f"udpin://127.0.0.1:{mock.api_port}"


def push_table(out: str) -> dict[str, tuple[str, str, str, str]]:
    """name -> (old, new, read-back, status) from the printed table."""
    rows = {}
    lines = out.splitlines()
    assert lines[0].split() == ["name", "old", "new", "read-back", "status"]
    for line in lines[1:]:
        f = line.split()
        if len(f) >= 5 and f[0].isupper():
            rows[f[0]] = (f[1], f[2], f[3], " ".join(f[4:]))
    return rows


class RawGCS:
    """A plain pymavlink client (no offboard code) on the mock's GCS link.

    It listens on the port the link sends to (:func:`gcs_url`), only while it sends and
    waits: :meth:`wait` releases the port once it has its answer, so that ``offboard params
    push`` can bind it in between (one ground tool on the port at a time, as with PX4).
    """

    def __init__(self, mock):
        self.mock = mock
        self.sock: socket.socket | None = None
        self.peer = ("127.0.0.1", mock.gcs_local_port)
        self.mav = mavlink2.MAVLink(None, srcSystem=254, srcComponent=190)

    def _bound(self) -> socket.socket:
        if self.sock is None:
            self.sock = bound_to_gcs_port(self.mock)
        return self.sock

    def send(self, msg) -> None:
        self._bound().sendto(msg.pack(self.mav), self.peer)

    def wait(self, pred, timeout: float = 3.0):
        sock = self._bound()
        end = time.monotonic() + timeout
        try:
            while time.monotonic() < end:
                if select.select([sock], [], [], 0.05)[0]:
                    for m in self.mav.parse_buffer(sock.recv(65535)) or []:
                        if pred(m):
                            return m
            raise AssertionError("no matching message")
        finally:
            self.close()

    def read(self, name: str):
        """PARAM_VALUE of ``name`` (one request; the mock answers on loopback)."""
        self.send(self.mav.param_request_read_encode(1, 1, name.encode(), -1))
        return self.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name)

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None


@pytest.fixture(scope="module")
def gains(tmp_path_factory):
    """A gains file and a QGC .params file from ``offboard tune tuning/antx.toml`` (2 seeded starts)."""
    d = tmp_path_factory.mktemp("gains")
    rc = offboard_main(["tune", str(REPO / "tuning" / "antx.toml"), "--out", str(d / "gains.toml"),
                        "--qgc", str(d / "gains.params"), "--starts", "2"])
    assert rc == 0
    doc = read_gains(d / "gains.toml")
    return {"toml": d / "gains.toml", "params": d / "gains.params", "px4": doc["px4"]}


@pytest.fixture(scope="module")
def mock():
    m = start_mock("--param", "COM_DISARM_PRFLT=0")
    try:
        yield m
    finally:
        m.stop()


@pytest.fixture(scope="module")
def client(mock):
    """One ParamClient on the mock's API link (udpin), connected once for the module."""
    with ParamClient(api_url(mock)) as c:
        yield c.connect(5.0)


# ---------------------------------------------------------------------------------- encoding
def test_bytewise_int32_and_float32_encoding():
    # INT32 4 travels as the bytes 04 00 00 00, i.e. the float 4 * 2^-149 (a denormal), as on PX4
    raw = encode_param_bytes(4, MAV_PARAM_TYPE_INT32)
    assert raw == b"\x04\x00\x00\x00"
    assert struct.unpack("<f", raw)[0] == 4 * 2.0 ** -149
    assert decode_param_bytes(raw, MAV_PARAM_TYPE_INT32) == 4
    assert encode_param_bytes(-1, MAV_PARAM_TYPE_INT32) == b"\xff\xff\xff\xff"
    assert decode_param_bytes(b"\xff\xff\xff\xff", MAV_PARAM_TYPE_INT32) == -1
    assert decode_param_bytes(encode_param_bytes(2 ** 31 - 1, 6), 6) == 2 ** 31 - 1
    # the float 4.0 read as INT32 is 0x40800000 = 1082130432 (what a naive client would set)
    assert decode_param_bytes(struct.pack("<f", 4.0), MAV_PARAM_TYPE_INT32) == 0x40800000
    # REAL32: single precision; 0.1 -> 0.100000001490116..., within half an ulp (2^-28) of 0.1
    v = decode_param_bytes(encode_param_bytes(0.1, MAV_PARAM_TYPE_REAL32), MAV_PARAM_TYPE_REAL32)
    assert v == float32(0.1) == 0.10000000149011612 and abs(v - 0.1) <= 2.0 ** -28
    for bad, t in ((2.5, 6), (2 ** 31, 6), (-(2 ** 31) - 1, 6), (math.nan, 9), (math.inf, 9), (1, 8)):
        with pytest.raises(ValueError):
            encode_param_bytes(bad, t)


def test_param_set_packet_carries_the_exact_bytes():
    # INT32 -5000000 = 0xFFB3B4C0 is a signalling NaN as a float: a float round trip flips a bit
    raw = encode_param_bytes(-5_000_000, MAV_PARAM_TYPE_INT32)
    assert raw == struct.pack("<i", -5_000_000)
    assert struct.pack("<f", struct.unpack("<f", raw)[0]) != raw
    port = free_udp_port()
    with ParamClient(f"udpout://127.0.0.1:{port}") as c:
        c.target_system, c.target_component = 1, 1
        pkt = c._param_set_packet("SYS_X", raw, MAV_PARAM_TYPE_INT32)
    assert pkt[10:14] == raw
    m = mavlink2.MAVLink(None).parse_buffer(pkt)[0]  # pymavlink checks the CRC
    assert m.get_type() == "PARAM_SET" and m.param_id == "SYS_X" and m.param_type == 6
    assert (m.target_system, m.target_component) == (1, 1)


# ---------------------------------------------------------------------------------- push / pull
def test_push_tuned_gains_read_back_and_pull_equal(capsys, mock, gains, tmp_path):
    px4 = gains["px4"]
    defaults = load_airframe(None).params
    # the tuned gains differ from the airframe's Table 6.2 values the mock boots with
    assert abs(px4["MC_ROLLRATE_P"] / defaults["MC_ROLLRATE_P"] - 1.0) > 0.05
    assert abs(px4["MC_YAWRATE_I"] / defaults["MC_YAWRATE_I"] - 1.0) > 0.2

    rc, out, err = cli(capsys, "params", "push", gains["toml"], "--url", gcs_url(mock))
    assert rc == 0, err
    rows = push_table(out)
    assert set(rows) == set(px4)
    for name, (old, new, rb, status) in rows.items():
        assert status == "ok"
        assert float32(float(new)) == float32(px4[name]) == float32(float(rb))
        assert float32(float(old)) == float32(defaults[name])

    # pulled over the other link (API, udpin) into a QGC file: equal in float32
    pulled = tmp_path / "pulled.params"
    rc, out, err = cli(capsys, "params", "pull", "--url", api_url(mock), "--out", pulled)
    assert rc == 0, err
    q = read_qgc_params(pulled)
    assert len(q) == int(out.split()[0]) > len(px4)
    for name, v in px4.items():
        assert q[name][1] == MAV_PARAM_TYPE_REAL32
        assert float32(q[name][0]) == float32(v), name
    assert q["COM_OBL_RC_ACT"][1] == MAV_PARAM_TYPE_INT32

    # and a plain pymavlink client reads the same float32 values
    g = RawGCS(mock)
    try:
        for name in ("MC_ROLLRATE_P", "MC_YAWRATE_I", "IMU_DGYRO_CUTOFF"):
            m = g.read(name)
            assert m.param_type == MAV_PARAM_TYPE_REAL32 and float32(m.param_value) == float32(px4[name])
    finally:
        g.close()

    # --prefix: only those names, values as pushed
    rc, out, err = cli(capsys, "params", "pull", "--url", gcs_url(mock), "--prefix", "MC_YAWRATE_")
    assert rc == 0, err
    got = {f[0]: f[1] for f in (ln.split() for ln in out.splitlines()[1:])}
    assert set(got) == {"MC_YAWRATE_P", "MC_YAWRATE_I", "MC_YAWRATE_D", "MC_YAWRATE_K", "MC_YAWRATE_FF",
                        "MC_YAWRATE_MAX"}
    assert float32(float(got["MC_YAWRATE_I"])) == float32(px4["MC_YAWRATE_I"])


def test_int32_parameters_are_sent_bytewise(capsys, mock, client, tmp_path):
    g = RawGCS(mock)
    try:
        # a REAL32-typed PARAM_SET of an INT32: genuine PX4 refuses the type mismatch (PARAM_ERROR
        # TYPE_MISMATCH, tests/test_third_party.py) and writes nothing
        g.send(g.mav.param_set_encode(1, 1, b"COM_OBL_RC_ACT", 4.0, MAV_PARAM_TYPE_REAL32))
        e = g.wait(lambda m: m.get_type() == "PARAM_ERROR" and m.param_id == "COM_OBL_RC_ACT")
        assert e is not None and e.error == 7
        p = client.read("COM_OBL_RC_ACT")
        assert (p.value, p.mav_type, p.type_name) == (0, MAV_PARAM_TYPE_INT32, "INT32")

        f = tmp_path / "int.toml"
        f.write_text("[px4]\nCOM_OBL_RC_ACT = 4\nSIM_RATE_INT = 0\nMC_YAWRATE_K = 1.0\n")
        rc, out, err = cli(capsys, "params", "push", f, "--url", gcs_url(mock))
        assert rc == 0, err
        rows = push_table(out)
        assert rows["COM_OBL_RC_ACT"] == ("0", "4", "4", "ok")
        assert rows["SIM_RATE_INT"][1:] == ("0", "0", "ok")
        # the vehicle's own PARAM_VALUE: type INT32, bytes of the integer 4
        m = g.read("COM_OBL_RC_ACT")
        assert m.param_type == MAV_PARAM_TYPE_INT32
        assert struct.unpack("<i", struct.pack("<f", m.param_value))[0] == 4

        # QGC file with an INT32 line (type 6, decimal value)
        q = tmp_path / "int.params"
        q.write_text("# Vehicle-Id Component-Id Name Value Type\n1\t1\tCOM_OBL_RC_ACT\t5\t6\n")
        rc, out, err = cli(capsys, "params", "push", q, "--url", gcs_url(mock))
        assert rc == 0, err
        assert push_table(out)["COM_OBL_RC_ACT"] == ("4", "5", "5", "ok")
        assert struct.unpack("<i", struct.pack("<f", g.read("COM_OBL_RC_ACT").param_value))[0] == 5
    finally:
        g.close()
    # refused before anything is sent: a REAL32-typed value for an INT32, a fraction for an INT32
    with pytest.raises(ParamsError, match="COM_OBL_RC_ACT: saved as REAL32, the vehicle has it as INT32"):
        client.push({"COM_OBL_RC_ACT": 3.0}, types={"COM_OBL_RC_ACT": MAV_PARAM_TYPE_REAL32})
    with pytest.raises(ParamsError, match="COM_OBL_RC_ACT: 2.5 is not an integer"):
        client.push({"MC_YAWRATE_K": 0.9, "COM_OBL_RC_ACT": 2.5})
    assert client.read("COM_OBL_RC_ACT").value == 5 and client.read("MC_YAWRATE_K").value == 1.0
    assert client.requests_sent["PARAM_SET"] == 0


def test_qgc_file_and_dry_run(capsys, mock, client, gains):
    q = {n: v[0] for n, v in read_qgc_params(gains["params"]).items()}
    assert all(r.ok for r in client.push({n: 0.5 * v for n, v in q.items()}))

    rc, out, err = cli(capsys, "params", "push", gains["params"], "--url", gcs_url(mock), "--dry-run")
    assert rc == 0, err
    rows = push_table(out)
    assert all(r[2] == "-" and r[3] == "dry run" for r in rows.values())
    assert all(float32(float(rows[n][0])) == float32(0.5 * v) for n, v in q.items())
    now = client.read_many(q)
    assert all(now[n].value == float32(0.5 * v) for n, v in q.items())  # nothing changed

    values, types = read_param_file(gains["params"])
    assert all(r.ok for r in client.push(values, types=types))
    now = client.read_many(q)
    assert all(now[n].value == float32(v) for n, v in q.items())


def test_unknown_parameter_names_it_and_changes_nothing(capsys, mock, client, tmp_path):
    before = client.read("MC_PITCHRATE_P").value
    f = tmp_path / "unknown.toml"
    f.write_text("[px4]\nMC_PITCHRATE_P = 0.0611\nMC_PITCHRATE_Q = 1.0\nXX_NOPE = 2.0\n")
    rc, out, err = cli(capsys, "params", "push", f, "--url", gcs_url(mock))
    assert rc == 2 and out == ""
    assert err.count("\n") == 1 and "MC_PITCHRATE_Q, XX_NOPE" in err and "nothing was changed" in err
    # PX4 main's PARAM_ERROR DOES_NOT_EXIST (the mock sends only that, as PX4 main) ends the wait
    # at once (silence would take 3 x 1 s)
    t0 = time.perf_counter()
    with pytest.raises(UnknownParameter, match="answered 'unknown param'"):
        client.read("XX_NOPE")
    assert time.perf_counter() - t0 < 0.5
    assert client.read("MC_PITCHRATE_P").value == before != float32(0.0611)
    with pytest.raises(UnknownParameter) as exc:
        client.read_many(["MC_PITCHRATE_P", "MC_PITCHRATE_Q"])
    assert exc.value.names == ["MC_PITCHRATE_Q"]


def test_a_param_set_the_vehicle_refuses_ends_at_once_with_its_reason(client):
    """PARAM_ERROR to a PARAM_SET (PX4 main: READ_ONLY for _HASH_CHECK, TYPE_MISMATCH, ...) ends
    the set with the vehicle's reason instead of three silent 1 s tries."""
    sent, t0 = client.requests_sent["PARAM_SET"], time.perf_counter()
    with pytest.raises(ParamsError, match=r"_HASH_CHECK: the vehicle refused the PARAM_SET: PARAM_ERROR "
                                          r"READ_ONLY \(5\); nothing was written"):
        client.set("_HASH_CHECK", 1, MAV_PARAM_TYPE_INT32)
    assert time.perf_counter() - t0 < 0.5
    assert client.requests_sent["PARAM_SET"] == sent + 1


def test_no_heartbeat_is_a_one_line_error(capsys, gains):
    rc, out, err = cli(capsys, "params", "push", gains["toml"], "--url", f"udpout://127.0.0.1:{free_udp_port()}",
                       "--connect-timeout", "0.3")
    assert rc == 2 and out == "" and err.count("\n") == 1 and "no autopilot HEARTBEAT" in err


class LossyProxy:
    """UDP proxy client <-> mock GCS link that drops chosen PARAM_VALUEs (once each).

    ``drop_after_set``: names whose first PARAM_VALUE after a PARAM_SET is dropped;
    ``drop_list_indices``: indices dropped from the stream that answers PARAM_REQUEST_LIST.
    """

    def __init__(self, mock, drop_after_set=(), drop_list_indices=()):
        self.down = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.down.bind(("127.0.0.1", 0))
        self.up = bound_to_gcs_port(mock)
        self.mock_addr = ("127.0.0.1", mock.gcs_local_port)
        self.client = None
        self.parse_up = mavlink2.MAVLink(None)
        self.parse_down = mavlink2.MAVLink(None)
        self.pending_set = set()
        self.drop_after_set = set(drop_after_set)
        self.drop_list = set(drop_list_indices)
        self.listing = False
        self.dropped: list[tuple[str, int]] = []
        self.sent_up: list = []
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    @property
    def url(self) -> str:
        return f"udpout://127.0.0.1:{self.down.getsockname()[1]}"

    def _drop(self, m) -> bool:
        if m.get_type() != "PARAM_VALUE":
            return False
        if m.param_id in self.pending_set:
            self.pending_set.discard(m.param_id)
            self.dropped.append((m.param_id, m.param_index))
            return True
        if self.listing and m.param_index in self.drop_list:
            self.drop_list.discard(m.param_index)
            self.dropped.append((m.param_id, m.param_index))
            return True
        return False

    def _run(self) -> None:
        while not self._stop.is_set():
            for s in select.select([self.down, self.up], [], [], 0.05)[0]:
                data, addr = s.recvfrom(65535)
                if s is self.down:
                    self.client = addr
                    for m in self.parse_up.parse_buffer(data) or []:
                        self.sent_up.append(m)
                        if m.get_type() == "PARAM_SET" and m.param_id in self.drop_after_set:
                            self.drop_after_set.discard(m.param_id)
                            self.pending_set.add(m.param_id)
                        elif m.get_type() == "PARAM_REQUEST_LIST":
                            self.listing = True
                    self.up.sendto(data, self.mock_addr)
                elif self.client is not None:
                    msgs = self.parse_down.parse_buffer(data) or []
                    if not any(self._drop(m) for m in msgs):
                        self.down.sendto(data, self.client)

    def close(self) -> None:
        self._stop.set()
        self.thread.join(2.0)
        self.down.close()
        self.up.close()


def test_retries_and_missing_indices_over_a_lossy_link(mock, client):
    ref = client.pull()
    names = list(ref)
    drop_idx = (3, 17, len(names) - 1)
    proxy = LossyProxy(mock, drop_after_set=("MC_YAWRATE_P", "MC_YAWRATE_D"), drop_list_indices=drop_idx)
    try:
        # 0.5 s per try: exact retry counts below, and a reply late by a loaded machine would add one
        with ParamClient(proxy.url, timeout=0.5) as c:
            c.connect(5.0)
            rows = c.push({"MC_YAWRATE_P": 0.0812, "MC_YAWRATE_D": 0.0021, "MC_YAWRATE_I": 0.25})
            assert [r.ok for r in rows] == [True, True, True]
            assert [r.readback for r in rows] == [float32(0.0812), float32(0.0021), float32(0.25)]
            # one retry per dropped reply, none for the third
            assert c.requests_sent["PARAM_SET"] == 3 + 2
            sets = [m.param_id for m in proxy.sent_up if m.get_type() == "PARAM_SET"]
            assert sets == ["MC_YAWRATE_P", "MC_YAWRATE_P", "MC_YAWRATE_D", "MC_YAWRATE_D", "MC_YAWRATE_I"]
            reads_before = c.requests_sent["PARAM_REQUEST_READ"]
            pulled = c.pull()
            # the three missing indices were asked for by index, exactly once each
            by_index = [m.param_index for m in proxy.sent_up
                        if m.get_type() == "PARAM_REQUEST_READ" and m.param_index >= 0]
            assert sorted(by_index) == sorted(drop_idx)
            assert c.requests_sent["PARAM_REQUEST_READ"] - reads_before == 3
        assert sorted(i for _, i in proxy.dropped[2:]) == sorted(drop_idx)
        assert list(pulled) == names  # complete, in index order
        assert pulled["MC_YAWRATE_P"].value == float32(0.0812)
        assert all(pulled[n].value == ref[n].value for n in names if not n.startswith("MC_YAWRATE_"))
    finally:
        proxy.close()


def test_refuses_while_armed_unless_forced(capsys, mock, tmp_path):
    m = mock
    g = RawGCS(m)
    try:
        g.send(g.mav.heartbeat_encode(6, 8, 0, 0, 4))
        g.send(g.mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        ack = g.wait(lambda x: x.get_type() == "COMMAND_ACK" and x.command == 400)
        assert ack.result == 0
        g.wait(lambda x: x.get_type() == "HEARTBEAT" and x.base_mode & 128)
        f = tmp_path / "armed.toml"
        f.write_text("[px4]\nMC_ROLLRATE_P = 0.0577\n")
        before = g.read("MC_ROLLRATE_P").param_value
        rc, out, err = cli(capsys, "params", "push", f, "--url", gcs_url(m))
        assert rc == 2 and "armed" in err and "--force" in err and out == ""
        assert g.read("MC_ROLLRATE_P").param_value == before != float32(0.0577)
        rc, out, err = cli(capsys, "params", "push", f, "--url", gcs_url(m), "--force")
        assert rc == 0 and "armed" in err and push_table(out)["MC_ROLLRATE_P"][2:] == (f"{float32(0.0577):.9g}", "ok")
        assert float32(g.read("MC_ROLLRATE_P").param_value) == float32(0.0577)
    finally:
        g.send(g.mav.command_long_encode(1, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0))
        g.wait(lambda x: x.get_type() == "HEARTBEAT" and not x.base_mode & 128)
        g.close()


# ---------------------------------------------------------------------------------- acceptance
def _fly(mock, gains_file, logs: Path) -> tuple[int, str, str, Path | None]:
    flight = shipped_flight("yaw30", logs.parent / f"{logs.name}-flight")  # three lockstep flights at once
    r = subprocess.run(OFFBOARD + ["fly", str(flight), "--url", api_url(mock),
                                   "--gains", str(gains_file), "--logs", str(logs), "--connect-timeout", "10"],
                       capture_output=True, text=True, timeout=120, cwd=str(REPO))
    last = r.stdout.strip().splitlines()[-1] if r.stdout.strip() else ""
    run_dir = Path(last) if last and Path(last).is_dir() else None
    return r.returncode, r.stdout, r.stderr, run_dir


def _experiment_yaw(run_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """(t since the experiment start, yaw rad) of the EXPERIMENT rows of a flight log."""
    import csv

    with open(run_dir / "timeseries.csv", newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if r["phase"] == "EXPERIMENT"]
    t = np.array([float(r["t"]) for r in rows])
    return t - t[0], np.unwrap(np.array([float(r["yaw"]) for r in rows]))


def test_yaw_step_flight_with_pushed_gains(tmp_path, gains):
    """The yaw-step experiment (eq. (6.5), 30 deg) with the tuned gains pushed to the mock's rate
    controller: completes, and flies as a mock booted with those gains does, not as the default."""
    lock = ("--lockstep", "--lockstep-timeout", "0.25", "--integrator", "antx", "--seed", "1",
            "--saturation", "1.0")
    boot = [a for n, v in gains["px4"].items() for a in ("--param", f"{n}={v!r}")]
    mocks = {"pushed": start_mock(*lock), "booted": start_mock(*lock, *boot), "default": start_mock(*lock)}
    results: dict = {}
    try:
        push = subprocess.run(OFFBOARD + ["params", "push", str(gains["toml"]), "--url", gcs_url(mocks["pushed"])],
                              capture_output=True, text=True, timeout=60)
        assert push.returncode == 0, push.stderr
        rows = push_table(push.stdout)
        assert len(rows) == len(gains["px4"]) and all(r[3] == "ok" for r in rows.values())

        def fly(key):
            results[key] = _fly(mocks[key], gains["toml"], tmp_path / key)

        threads = [threading.Thread(target=fly, args=(k,)) for k in mocks]
        for th in threads:
            th.start()
        for th in threads:
            th.join(150)
    finally:
        for m in mocks.values():
            m.stop()
    summaries, yaw = {}, {}
    for key, (rc, out, err, run_dir) in results.items():
        assert rc == 0, f"{key}: {err[-500:]}"
        assert "completed" in out and run_dir is not None
        summaries[key] = json.loads((run_dir / "summary.json").read_text())
        assert summaries[key]["status"] == "completed"
        assert summaries[key]["experiment"]["duration"] == pytest.approx(10.0, abs=0.01)
        yaw[key] = _experiment_yaw(run_dir)
    assert len(results) == 3
    ov = {k: s["yaw_overshoot_pct"] for k, s in summaries.items()}
    mx = {k: s["max_abs_x_cm"] for k, s in summaries.items()}
    # the yaw step was flown: it reached 30 deg with a bounded overshoot
    assert all(0.0 < v < 40.0 for v in ov.values()), ov
    t0, y0 = yaw["pushed"]
    tf = t0[-1] - 0.05
    grid = np.linspace(0.0, tf, 2000)
    ref = np.interp(grid, t0, y0)
    d_boot = np.sqrt(np.mean((np.interp(grid, *yaw["booted"]) - ref) ** 2))
    d_def = np.sqrt(np.mean((np.interp(grid, *yaw["default"]) - ref) ** 2))
    print(f"overshoot % {ov}, max|x| cm {mx}, rms yaw diff rad: booted {d_boot:.2e}, default {d_def:.2e}")
    # pushed == booted with the same gains (to the sampling jitter of two runs), != defaults
    assert abs(ov["pushed"] - ov["booted"]) < 0.4
    assert abs(mx["pushed"] - mx["booted"]) < 0.6
    assert abs(ov["pushed"] - ov["default"]) > 1.0
    assert abs(mx["pushed"] - mx["default"]) > 1.5
    assert d_boot < 0.2 * d_def  # measured: 3e-6 against 1.2e-2 rad


# ------------------------------------------------------------------ the vehicle that answered
MOCK_VEHICLE = ("system 1, component 1 (PX4 autopilot, QUADROTOR, firmware 1.14.0 release, git mockfcu)")


def test_reports_and_errors_name_the_vehicle_that_answered(capsys, mock, tmp_path):
    """system id, component, autopilot and type (HEARTBEAT), firmware version and git hash
    (AUTOPILOT_VERSION: the mock sends PX4 1.14.0 release and the custom version 'mockfcu')."""
    with ParamClient(gcs_url(mock)) as c:
        c.connect(5.0)
        assert (c.target_system, c.target_component, c.autopilot, c.mav_type) == (1, 1, 12, 2)
        assert c.version["major"] == 1 and c.version["minor"] == 14 and c.version["type"] == "release"
        assert c.version["uid"] == 0x4D4F434B00000001
        assert c.vehicle_text == MOCK_VEHICLE
    f = tmp_path / "p.toml"
    f.write_text("[px4]\nMC_ROLLRATE_P = 0.0577\n")
    rc, out, err = cli(capsys, "params", "push", f, "--url", gcs_url(mock), "--dry-run")
    assert rc == 0, err
    assert out.splitlines()[-1] == f"dry run: 1 parameters read from {MOCK_VEHICLE}, none changed"
    rc, out, err = cli(capsys, "params", "push", f, "--url", gcs_url(mock))
    assert rc == 0, err
    assert out.splitlines()[-1] == f"1 parameters set on {MOCK_VEHICLE}, each read back equal"
    # an unknown name: the error says which vehicle does not know it
    f.write_text("[px4]\nXX_NOPE = 1.0\n")
    rc, out, err = cli(capsys, "params", "push", f, "--url", gcs_url(mock))
    assert rc == 2 and err.count("\n") == 1
    assert "XX_NOPE" in err and err.rstrip().endswith(f"nothing was changed; vehicle {MOCK_VEHICLE}")
    # pull: the count line and the QGC file's header name it
    out_file = tmp_path / "pulled.params"
    rc, out, err = cli(capsys, "params", "pull", "--url", gcs_url(mock), "--names", "MC_ROLLRATE_P",
                       "--out", out_file)
    assert rc == 0, err
    assert out.splitlines()[0] == f"1 parameters from {MOCK_VEHICLE}"
    assert f"# Version: pulled by offboard params pull from {MOCK_VEHICLE}" in out_file.read_text()
    rc, out, err = cli(capsys, "params", "pull", "--url", gcs_url(mock), "--names", "MC_ROLLRATE_P")
    assert rc == 0 and err.strip() == f"1 parameters from {MOCK_VEHICLE}"


def test_a_second_vehicle_on_the_link_is_named(capsys, tmp_path):
    """Two vehicles whose GCS links send to the same port (the README's case: a URL that reached
    another vehicle of the machine): the one that answered is named, and the other is listed."""
    port = free_udp_port()
    a = start_mock("--sysid", "7", gcs_port=port)
    b = start_mock("--sysid", "8", gcs_port=port)
    try:
        f = tmp_path / "p.toml"
        f.write_text("[px4]\nMC_ROLLRATE_P = 0.0577\n")
        rc, out, err = cli(capsys, "params", "push", f, "--url", f"udpin://127.0.0.1:{port}", "--dry-run")
        assert rc == 0, err
        last = out.splitlines()[-1]
        m = __import__("re").search(r"read from system (\d), component 1 \(PX4 autopilot, QUADROTOR, firmware "
                                    r"1\.14\.0 release, git mockfcu\); also heard on this link: system (\d) "
                                    r"component 1 \(PX4\), none changed$", last)
        assert m, last
        assert {m.group(1), m.group(2)} == {"7", "8"}
    finally:
        a.stop()
        b.stop()
