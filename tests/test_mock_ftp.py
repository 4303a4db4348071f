"""MAVLink FTP on the mock as PX4 serves it (issue 14, points 5 and 7: "MAVLink FTP get no reply").

One client script (:func:`ftp_script`, raw pymavlink FILE_TRANSFER_PROTOCOL requests through
:mod:`_ftp_client`) runs against the mock and, in the px4 tier, against genuine PX4 SITL; the
replies (opcode, request opcode, size, error code / errno, data) must be the same.
:data:`PX4_SCRIPT` is what PX4 SITL (main 02e73e3b, SIH, instance 3) answered. MAVSDK v4's
native ``Ftp`` plugin (list_directory, download with and without burst, upload, remove_file,
create_directory, rename, are_files_identical, remove_directory) runs against the mock.

Before: the mock had no FTP server (every request went unanswered; capabilities without FTP).
"""

from __future__ import annotations

import asyncio
import os
import struct
from pathlib import Path

from _ftp_client import FtpClient

from mock_fcu.ftp import DATAMAN_SIZE, MAX_DATA, Err, FtpPayload, FtpServer, Op, crc32_px4, populate_px4_root
from mock_fcu.testing import free_udp_port, running_mock

from _px4 import px4_dir, px4_instance, px4_tier, start_px4  # noqa: F401 (fixtures)

HELLO = b"hello world"


def ftp_script(c: FtpClient) -> dict:
    """The requests, in order, and a comparable digest of each reply:
    ``(opcode, req_opcode, size, data[:size] for NAKs and small ACKs)``."""
    out: dict = {}

    def rec(name, r: FtpPayload):
        body = list(r.data[:r.size]) if (r.opcode == Op.NAK or r.size <= 4) else r.size
        out[name] = (r.opcode, r.req_opcode, r.size, body)
        return r

    rec("reset", c.request(Op.RESET_SESSIONS))
    out["ls /"] = sorted(c.list_dir("/"))
    out["ls empty path"] = sorted(c.list_dir(""))
    out["ls /etc"] = sorted(c.list_dir("/etc"))
    out["ls /log"] = c.list_dir("/log")
    rec("list missing dir", c.request(Op.LIST_DIRECTORY, b"/nope"))
    rec("list past the end", c.request(Op.LIST_DIRECTORY, b"/log", offset=2))
    rec("open missing", c.request(Op.OPEN_FILE_RO, b"/nope.txt"))
    rec("crc missing (stale errno)", c.request(Op.CALC_FILE_CRC32, b"/nope.txt"))
    rec("mkdir", c.request(Op.CREATE_DIRECTORY, b"/hc_dir"))
    rec("mkdir existing", c.request(Op.CREATE_DIRECTORY, b"/hc_dir"))
    rec("read bad session after EEXIST", c.request(Op.READ_FILE, session=3, size=10))
    rec("remove missing file", c.request(Op.REMOVE_FILE, b"/nope.txt"))
    rec("read without session", c.request(Op.READ_FILE, size=10))
    rec("terminate without session", c.request(Op.TERMINATE_SESSION))
    rec("unknown opcode", c.request(77))
    rec("none", c.request(Op.NONE))
    rec("size above 239", c.request(Op.LIST_DIRECTORY, b"/", size=240))
    rec("create", c.request(Op.CREATE_FILE, b"/hc_dir/a.txt"))
    rec("create while open", c.request(Op.CREATE_FILE, b"/hc_dir/b.txt"))
    rec("write", c.request(Op.WRITE_FILE, HELLO, offset=0))
    rec("terminate", c.request(Op.TERMINATE_SESSION))
    rec("crc", c.request(Op.CALC_FILE_CRC32, b"/hc_dir/a.txt"))
    out["ls /hc_dir"] = sorted(c.list_dir("/hc_dir"))
    out["read"] = c.read_file("/hc_dir/a.txt")
    rec("rename", c.request(Op.RENAME, b"/hc_dir/a.txt\0/hc_dir/c.txt\0"))
    rec("rename without new path", c.request(Op.RENAME, b"/hc_dir/c.txt"))
    rec("rename missing", c.request(Op.RENAME, b"/hc_dir/zz.txt\0/hc_dir/y.txt\0"))
    rec("truncate", c.request(Op.TRUNCATE_FILE, b"/hc_dir/c.txt", offset=5))
    out["after truncate"] = c.read_file("/hc_dir/c.txt")
    rec("rmdir not empty", c.request(Op.REMOVE_DIRECTORY, b"/hc_dir"))
    r = rec("open a directory", c.request(Op.OPEN_FILE_RO, b"/hc_dir"))
    out["open a directory"] = (r.opcode, r.size)  # its st_size depends on the file system
    rec("read a directory", c.request(Op.READ_FILE, size=10))
    rec("terminate 2", c.request(Op.TERMINATE_SESSION))
    rec("remove file", c.request(Op.REMOVE_FILE, b"/hc_dir/c.txt"))
    rec("rmdir", c.request(Op.REMOVE_DIRECTORY, b"/hc_dir"))
    rec("rmdir again", c.request(Op.REMOVE_DIRECTORY, b"/hc_dir"))
    # a request resent with the same sequence number gets the kept reply, unexecuted
    rec("list, seq 1000", c.request(Op.LIST_DIRECTORY, b"/nope", seq=1000))
    rec("mkdir, seq 1000 again", c.request(Op.CREATE_DIRECTORY, b"/hc_dir2", seq=1000))
    rec("rmdir of the unexecuted mkdir", c.request(Op.REMOVE_DIRECTORY, b"/hc_dir2"))
    # burst download of a file of 1000 bytes
    rec("create burst file", c.request(Op.CREATE_FILE, b"/burst.bin"))
    body = bytes(range(256)) * 3 + bytes(232)
    for off in range(0, len(body), 200):
        rec(f"write at {off}", c.request(Op.WRITE_FILE, body[off:off + 200], offset=off))
    rec("terminate 3", c.request(Op.TERMINATE_SESSION))
    rec("open burst file", c.request(Op.OPEN_FILE_RO, b"/burst.bin"))
    c.send_raw(FtpPayload(seq_number=2000, opcode=Op.BURST_READ_FILE, size=MAX_DATA).pack())
    packets = c.replies(5.0, count=6)
    out["burst"] = [(p.seq_number, p.opcode, p.req_opcode, p.size, p.offset, p.burst_complete,
                     p.error) for p in packets]
    out["burst data"] = b"".join(p.data[:p.size] for p in packets if p.opcode == Op.ACK) == body
    c.seq = 2100
    rec("terminate 4", c.request(Op.TERMINATE_SESSION))
    rec("remove burst file", c.request(Op.REMOVE_FILE, b"/burst.bin"))
    return out


#: genuine PX4 SITL's answers to :func:`ftp_script` (main 02e73e3b, SIH, instance 3; from the
#: measurement of the script's first version, the burst with PX4's own parameters.bson)
ACK, NAK = Op.ACK, Op.NAK
PX4_SCRIPT = {
    "reset": (ACK, 2, 0, []),
    "ls /": sorted(["Dlog", "S", "Fdataman\t1208528", "S", "Fparameters_backup.bson\tSIZE",
                    "Fparameters.bson\tSIZE", "S", "S", "Deeprom"]),
    "ls /etc": ["Dextras", "Dinit.d", "Dinit.d-posix", "S", "S"],
    "ls /log": ["S", "S"],
    "list missing dir": (NAK, 3, 1, [Err.FILE_NOT_FOUND]),
    "list past the end": (NAK, 3, 1, [Err.EOF]),
    "open missing": (NAK, 4, 1, [Err.FILE_NOT_FOUND]),
    "crc missing (stale errno)": (NAK, 14, 1, [Err.FILE_NOT_FOUND]),
    "mkdir": (ACK, 9, 0, []),
    "mkdir existing": (NAK, 9, 1, [Err.FILE_EXISTS]),
    "read bad session after EEXIST": (NAK, 5, 1, [Err.FILE_EXISTS]),  # PX4's stale errno
    "remove missing file": (NAK, 8, 1, [Err.FILE_NOT_FOUND]),
    "read without session": (NAK, 5, 1, [Err.INVALID_SESSION]),
    "terminate without session": (NAK, 1, 1, [Err.INVALID_SESSION]),
    "unknown opcode": (NAK, 77, 1, [Err.UNKNOWN_COMMAND]),
    "none": (ACK, 0, 0, []),
    "size above 239": (NAK, 3, 1, [Err.INVALID_DATA_SIZE]),
    "create": (ACK, 6, 4, [0, 0, 0, 0]),
    "create while open": (NAK, 6, 1, [Err.NO_SESSIONS_AVAILABLE]),
    "write": (ACK, 7, 4, [11, 0, 0, 0]),
    "terminate": (ACK, 1, 0, []),
    "crc": (ACK, 14, 4, list(struct.pack("<I", 0x66CDA069))),
    "ls /hc_dir": ["Fa.txt\t11", "S", "S"],
    "read": HELLO,
    "rename": (ACK, 13, 0, []),
    "rename without new path": (NAK, 13, 2, [Err.FAIL_ERRNO, 0]),
    "rename missing": (NAK, 13, 1, [Err.FILE_NOT_FOUND]),
    "truncate": (ACK, 12, 0, []),
    "after truncate": HELLO[:5],
    "rmdir not empty": (NAK, 10, 2, [Err.FAIL_ERRNO, 39]),  # ENOTEMPTY
    "open a directory": (ACK, 4),
    "read a directory": (NAK, 5, 2, [Err.FAIL_ERRNO, 21]),  # EISDIR
    "terminate 2": (ACK, 1, 0, []),
    "remove file": (ACK, 8, 0, []),
    "rmdir": (ACK, 10, 0, []),
    "rmdir again": (NAK, 10, 1, [Err.FILE_NOT_FOUND]),
    "list, seq 1000": (NAK, 3, 1, [Err.FILE_NOT_FOUND]),
    "mkdir, seq 1000 again": (NAK, 3, 1, [Err.FILE_NOT_FOUND]),  # the kept reply, resent
    "rmdir of the unexecuted mkdir": (NAK, 10, 1, [Err.FILE_NOT_FOUND]),
}


#: what MAVSDK v4.1's Ftp plugin got from genuine PX4 SITL for :func:`_mavsdk_ftp`
#: (main 02e73e3b; "ls /" is checked apart). The downloads after the failed create_directory
#: report FILE_EXISTS although the whole file arrives: PX4's stale ``_our_errno`` (EEXIST) turns
#: the NAK that ends the transfer into FileExists; the mock does the same.
MAVSDK_PX4 = {
    "mkdir": "SUCCESS", "mkdir again": "FILE_EXISTS", "upload": "SUCCESS", "identical": True,
    "not identical": False, "rename": "SUCCESS",
    "download burst=False": "FILE_EXISTS", "downloaded burst=False": True,
    "download burst=True": "FILE_EXISTS", "downloaded burst=True": True,
    "download missing": "FILE_DOES_NOT_EXIST", "remove": "SUCCESS",
    "remove again": "FILE_DOES_NOT_EXIST", "rmdir": "SUCCESS",
}


def _comparable(script: dict) -> dict:
    """File sizes PX4 and the mock cannot share (parameters.bson) replaced by SIZE."""
    out = dict(script)
    for key in ("ls /", "ls empty path"):
        if key in out:
            out[key] = sorted(e.split("\t")[0] + "\tSIZE" if e.startswith("Fparameters") else e
                              for e in out[key])
    return out


def _burst_expected() -> list:
    """The burst of the 1000-byte file as PX4 sends it: no ACK, data packets of 239 bytes
    numbered on from the request's seq + 1, the last short one, then NAK EOF."""
    rows, off, seq = [], 0, 2001
    while off < 1000:
        n = min(MAX_DATA, 1000 - off)
        rows.append((seq, ACK, Op.BURST_READ_FILE, n, off, 0, None))
        off, seq = off + n, seq + 1
    rows.append((seq, NAK, Op.BURST_READ_FILE, 1, 1000, 0, Err.EOF))
    return rows


def _check_script(got: dict) -> None:
    got = _comparable(got)
    for key, want in PX4_SCRIPT.items():
        assert got[key] == want, key
    assert got["ls empty path"] == got["ls /"]
    assert got["burst"] == _burst_expected()
    assert got["burst data"] is True
    for key in ("create burst file", "open burst file", "terminate 3", "terminate 4", "remove burst file"):
        assert got[key][0] == ACK, key


# ------------------------------------------------------------------------------ pure protocol
def _req(op, data=b"", **kw) -> bytes:
    return FtpPayload(opcode=op, size=kw.pop("size", len(data)), data=data, **kw).pack()


def test_crc32_is_px4s_crc32part():
    """PX4's crc32part has no inversions: CRC of "hello world" measured on PX4 SITL."""
    assert crc32_px4(HELLO) == 0x66CDA069
    assert crc32_px4(b"") == 0
    assert crc32_px4(HELLO[5:], crc32_px4(HELLO[:5])) == 0x66CDA069


def test_root_laid_out_as_px4_sitl(tmp_path):
    root = populate_px4_root(tmp_path)
    assert sorted(p.name for p in root.iterdir()) == ["dataman", "eeprom", "etc", "log", "parameters.bson",
                                                       "parameters_backup.bson", "test_data"]
    assert (root / "dataman").stat().st_size == DATAMAN_SIZE
    assert (root / "etc").is_symlink() and (root / "etc" / "init.d-posix").is_dir()


def test_paths_that_leave_the_root_are_refused(tmp_path):
    """PX4 SITL lets ``..`` reach its whole file system (mavlink_ftp.h says so; measured: ``ls
    /../../..`` listed the host's /); the mock refuses every path that resolves outside its
    sandbox with FileProtected and touches nothing there."""
    root = tmp_path / "root"
    root.mkdir()
    outside = tmp_path / "outside.txt"
    outside.write_bytes(b"secret")
    (root / "link").symlink_to(outside)
    (root / "dirlink").symlink_to(tmp_path)
    ftp = FtpServer(root)
    cases = [(Op.LIST_DIRECTORY, b"/.."), (Op.LIST_DIRECTORY, b"../../.."), (Op.OPEN_FILE_RO, b"/../outside.txt"),
             (Op.OPEN_FILE_RO, b"/link"), (Op.REMOVE_FILE, b"/../outside.txt"),
             (Op.REMOVE_FILE, b"/dirlink/outside.txt"),
             (Op.CREATE_FILE, b"/../new.txt"), (Op.CREATE_DIRECTORY, b"/../newdir"), (Op.CALC_FILE_CRC32, b"/link"),
             (Op.TRUNCATE_FILE, b"/link"), (Op.RENAME, b"/../outside.txt\0/x\0"), (Op.RENAME, b"/x\0/../y\0"),
             (Op.REMOVE_DIRECTORY, b"/.."), (Op.OPEN_FILE_WO, b"/dirlink/outside.txt")]
    for seq, (op, path) in enumerate(cases):
        (r,) = ftp.handle(_req(op, path, seq_number=2 * seq))
        p = FtpPayload.unpack(r)
        assert (p.opcode, p.error) == (Op.NAK, Err.FILE_PROTECTED), (op, path)
    assert outside.read_bytes() == b"secret"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["outside.txt", "root"]
    assert ftp.counts["escapes"] == len(cases)
    # inside the root, ".." that stays inside is fine
    (root / "d").mkdir()
    (r,) = ftp.handle(_req(Op.LIST_DIRECTORY, b"/d/../d", seq_number=500))
    p = FtpPayload.unpack(r)
    assert (p.opcode, p.data[:p.size]) == (Op.ACK, b"S\0S\0")


def test_hostile_requests_never_raise(tmp_path):
    """Bad sizes, offsets, sessions, opcodes, non-UTF-8 and over-long names, short payloads."""
    ftp = FtpServer(populate_px4_root(tmp_path))
    rng = __import__("random").Random(7)
    raw = [b"", b"\x00", bytes(300), bytes([0xFF] * 251)]
    for seq in range(3000):
        op = rng.choice(list(range(0, 20)) + [128, 129, 255])
        data = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 240)))
        if rng.random() < 0.3:
            data = b"/" + bytes(rng.choice(b"ab./\xff\xfe\x00") for _ in range(rng.randrange(1, 60)))
        p = FtpPayload(seq_number=seq * 2, session=rng.choice([0, 0, 1, 255]), opcode=op,
                       size=rng.choice([len(data), 0, 238, 239, 240, 255]),
                       offset=rng.choice([0, 1, 2 ** 31, 2 ** 32 - 1, rng.randrange(5000)]), data=data)
        for reply in ftp.handle(p.pack(), now=seq * 0.01) + ftp.burst(3):
            assert len(reply) == 251
        ftp.poll(seq * 0.01)
    for r in raw:
        for reply in ftp.handle(r):
            assert len(reply) == 251
    # nothing left the sandbox
    assert sorted(os.listdir(tmp_path)) == ["etc", "rootfs", "test_data"]


def test_non_utf8_names_round_trip(tmp_path):
    ftp = FtpServer(tmp_path)
    name = b"/\xff\xfeweird"
    (r,) = ftp.handle(_req(Op.CREATE_DIRECTORY, name, seq_number=0))
    assert FtpPayload.unpack(r).opcode == Op.ACK
    (r,) = ftp.handle(_req(Op.LIST_DIRECTORY, b"/", seq_number=2))
    p = FtpPayload.unpack(r)
    assert b"D\xff\xfeweird\0" in p.data[:p.size]


def test_idle_session_closes_after_10_s(tmp_path):
    """MavlinkFTP::send closes a session without a request for 10 s."""
    (tmp_path / "f").write_bytes(b"x")
    ftp = FtpServer(tmp_path)
    assert FtpPayload.unpack(ftp.handle(_req(Op.OPEN_FILE_RO, b"/f", seq_number=0), now=1.0)[0]).opcode == Op.ACK
    ftp.poll(10.5)
    assert ftp.busy
    ftp.poll(11.5)
    assert not ftp.busy
    p = FtpPayload.unpack(ftp.handle(_req(Op.READ_FILE, size=10, seq_number=2), now=12.0)[0])
    assert p.error == Err.INVALID_SESSION


# ------------------------------------------------------------------------- over UDP: the mock
def _run_script(port: int) -> dict:
    """:func:`ftp_script` from a client listening on ``port`` (the autopilot's API link)."""
    c = FtpClient(port)
    try:
        c.wait_heartbeat(30.0)
        return ftp_script(c)
    finally:
        c.close()


def test_ftp_script_against_the_mock_as_px4():
    port = free_udp_port()
    with running_mock("--speed", "1", api_port=port, ready_timeout=60.0):
        got = _run_script(port)
    _check_script(got)


def test_ftp_on_the_gcs_link_and_a_given_root(tmp_path):
    """PX4 SITL starts every link with -x (FTP on); ``--ftp-root`` serves a given folder."""
    (tmp_path / "flight.plan").write_bytes(b"{}")
    port = free_udp_port()
    with running_mock("--ftp-root", str(tmp_path), gcs_port=port, ready_timeout=60.0):
        c = FtpClient(port)
        try:
            c.wait_heartbeat(15.0)
            assert c.list_dir("/") == ["S", "S", "Fflight.plan\t2"]
            assert c.read_file("/flight.plan") == b"{}"
            r = c.request(Op.LIST_DIRECTORY, b"/..")
            assert (r.opcode, r.error) == (Op.NAK, Err.FILE_PROTECTED)
            c.target = (9, 1)  # another system: PX4 ignores it
            c.send_raw(FtpPayload(seq_number=77, opcode=Op.NONE).pack())
            assert c.replies(1.0) == []
        finally:
            c.close()


def test_hostile_ftp_and_fence_messages_over_udp_leave_the_mock_serving():
    """Random FTP payloads and mission items with absurd fields over the API link: no handler
    error (the stats file counts them), the vehicle stays disarmed on the ground, FTP answers."""
    import json
    import random

    from pymavlink import mavutil

    rng = random.Random(3)
    port = free_udp_port()
    with running_mock("--speed", "1", api_port=port, ready_timeout=60.0) as mock:
        c = FtpClient(port)
        try:
            c.wait_heartbeat(30.0)
            mav = c.conn.mav
            for i in range(300):
                payload = bytes(rng.randrange(256) for _ in range(rng.choice([0, 12, 100, 251])))
                c.send_raw(payload.ljust(251, b"\0") if rng.random() < 0.5 else payload + bytes(251 - len(payload)))
                if i % 10 == 0:
                    mav.mission_count_send(1, 1, rng.choice([1, 3, 65, 65535]), 1)
                    mav.mission_item_int_send(1, 1, 0, rng.choice([0, 5, 6, 255]), rng.choice([5001, 5003, 16, 0]),
                                              0, 1, rng.choice([float("nan"), 1e38, -5.0, 4.0]), 0, 0, 0,
                                              rng.randrange(-2**31, 2**31), rng.randrange(-2**31, 2**31),
                                              rng.choice([float("inf"), 0.0]), 1)
                    mav.mission_request_int_send(1, 1, rng.randrange(65536), 1)
            # let the mock answer the burst and read its NAKs first: a request sent into a full socket
            # buffer (the mock's or ours, behind 390 datagrams, on a loaded machine) is lost on the way,
            # which says nothing of whether the mock still serves
            while c.replies(1.0, count=10**6):
                pass
            c.seq = 40000
            assert c.list_dir("/log") == ["S", "S"]
            hb = c.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=5)
            assert hb is not None and not hb.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        finally:
            c.close()
        assert mock.stop() == 0
        stats = json.loads(mock.stats_file.read_text())
    assert stats["rx_drops"]["handler_error"] == 0


async def _mavsdk_ftp(port: int, local: Path) -> dict:
    """MAVSDK v4's native Ftp plugin, every call a ground station makes, in order; each step's
    result ("SUCCESS", a value, or the FtpError's result name)."""
    from mavsdk.asyncio.plugins.ftp import FtpAsync
    from mavsdk.plugins.ftp import FtpError
    from test_third_party_mavsdk import drone_at

    out: dict = {}

    async def step(name, coro):
        try:
            value = await coro
            out[name] = "SUCCESS" if value is None else getattr(value, "name", value)
        except FtpError as e:
            out[name] = str(e).split(";")[0]

    async def drain(agen):
        async for _ in agen:
            pass

    src = local / "up.bin"
    src.write_bytes(os.urandom(3000))
    other = local / "other.bin"
    other.write_bytes(b"x" * 3000)
    async with drone_at(port) as d:
        ftp = FtpAsync(d.system)
        try:
            listing = await ftp.list_directory("/")
            out["ls /"] = sorted((e.name, int(e.entry_type)) for e in listing.entries)
            await step("mkdir", ftp.create_directory("/mavsdk"))
            await step("mkdir again", ftp.create_directory("/mavsdk"))
            await step("upload", drain(ftp.upload(str(src), "/mavsdk")))
            await step("identical", ftp.are_files_identical(str(src), "/mavsdk/up.bin"))
            await step("not identical", ftp.are_files_identical(str(other), "/mavsdk/up.bin"))
            await step("rename", ftp.rename("/mavsdk/up.bin", "/mavsdk/moved.bin"))
            for burst in (False, True):
                dest = local / f"down{int(burst)}"
                dest.mkdir()
                await step(f"download burst={burst}", drain(ftp.download("/mavsdk/moved.bin", str(dest), burst)))
                got = dest / "moved.bin"
                out[f"downloaded burst={burst}"] = got.exists() and got.read_bytes() == src.read_bytes()
            await step("download missing", drain(ftp.download("/mavsdk/missing.bin", str(local), False)))
            await step("remove", ftp.remove_file("/mavsdk/moved.bin"))
            await step("remove again", ftp.remove_file("/mavsdk/moved.bin"))
            await step("rmdir", ftp.remove_directory("/mavsdk"))
            listing = await ftp.list_directory("/")
            out["ls / after"] = sorted((e.name, int(e.entry_type)) for e in listing.entries)
        finally:
            ftp.destroy()
    return out


def test_mavsdk_ftp_plugin_against_the_mock(tmp_path):
    """MAVSDK v4's native Ftp plugin: every call a ground station makes works on the mock."""
    port = free_udp_port()
    with running_mock("--speed", "1", api_port=port, ready_timeout=60.0):
        out = asyncio.run(asyncio.wait_for(_mavsdk_ftp(port, tmp_path), 120.0))
    print(out)
    assert out["ls /"] == [("dataman", 1), ("eeprom", 2), ("log", 2), ("parameters.bson", 1),
                           ("parameters_backup.bson", 1)]
    assert out == MAVSDK_PX4 | {"ls /": out["ls /"], "ls / after": out["ls /"]}


# ------------------------------------------------------------------------------ the px4 tier
@px4_tier
def test_ftp_script_against_px4_sitl(px4_dir, px4_instance, tmp_path):  # noqa: F811
    """The same script against genuine PX4 SITL: its answers are :data:`PX4_SCRIPT`."""
    with start_px4(px4_dir, px4_instance, tmp_path) as px4:
        got = _run_script(px4.api_port)
    _check_script(got)


@px4_tier
def test_mavsdk_ftp_plugin_against_px4_sitl(px4_dir, px4_instance, tmp_path):  # noqa: F811
    """The same MAVSDK calls against genuine PX4 SITL: its results are :data:`MAVSDK_PX4`."""
    with start_px4(px4_dir, px4_instance, tmp_path) as px4:
        out = asyncio.run(asyncio.wait_for(_mavsdk_ftp(px4.api_port, tmp_path), 120.0))
    print(out)
    assert out == MAVSDK_PX4 | {"ls /": out["ls /"], "ls / after": out["ls /"]}
