"""MAVLink FTP (FILE_TRANSFER_PROTOCOL, message 110) as PX4 serves it, over a sandboxed root.

A pure protocol class: :class:`FtpServer` takes the 251-byte ``payload`` of a request and
returns the payloads of the replies; it knows nothing of sockets or MAVLink framing (the mock's
server wraps it, one per link, as PX4 has one ``MavlinkFTP`` per ``mavlink`` instance).

Behaviour follows PX4 ``src/modules/mavlink/mavlink_ftp.{h,cpp}`` (main 02e73e3b) on POSIX
(SITL), including its quirks a client can see:

- one session per link (session id 0); opening a second is ``NoSessionsAvailable``;
- a request whose ``seq_number + 1`` equals the last kept reply's ``seq_number`` gets that reply
  again without being executed (replies are kept only when their ``size`` <= 4 and
  ``data[0]`` != NoSessionsAvailable, as ``MavlinkFTP::_reply`` does);
- a reply is the request changed in place: ``seq_number + 1``, ``req_opcode`` the request's
  opcode, ``opcode`` ACK (128) or NAK (129); a NAK carries the error in ``data[0]`` (and the
  errno in ``data[1]`` for FailErrno); errno EEXIST turns any error into FileExists and
  ENOENT turns FailErrno into FileNotFound. The errno is the server's last one (PX4's
  ``_our_errno`` is not cleared between requests, and some paths fail without setting it);
- ListDirectory: readdir order with ``.`` and ``..`` as skip entries (``S``), files as
  ``F<name>\\t<size>``, directories as ``D<name>``, each NUL-terminated, as many as fit into
  239 bytes, from the entry index in ``offset``; EOF when none was added;
- BurstReadFile: no ACK, then data packets (``seq_number`` counting on from the request's + 1)
  until the end of the file, which is answered with NAK EOF, ``burst_complete`` 0 (PX4 on UDP
  with room in its transmit buffer: it marks 35000-byte chunks complete only when the buffer
  runs short); :meth:`FtpServer.burst` hands them out;
- CalcFileCRC32: PX4's ``crc32part`` (table CRC-32, initial value 0, no final inversion);
- a session idle for :data:`SESSION_TIMEOUT` s is closed (``MavlinkFTP::send``).

Difference (on purpose): PX4 SITL prefixes the path with its root ``.`` (its working directory,
``rootfs``) and, as its header says, ``..`` still reaches the whole file system. Here every
path is resolved (``..``, symbolic links) and one that leaves the sandbox (``jail``: the root,
or the instance folder around it, see :func:`populate_px4_root`) is refused with
FileProtected (PX4's answer to writes outside its root on NuttX), whatever the operation.
"""

from __future__ import annotations

import errno as _errno
import os
import stat
import struct
import zlib
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path

__all__ = ["Op", "Err", "FtpPayload", "FtpServer", "crc32_px4", "PAYLOAD_LEN", "MAX_DATA",
           "SESSION_TIMEOUT", "populate_px4_root", "DATAMAN_SIZE"]

#: bytes of FILE_TRANSFER_PROTOCOL.payload
PAYLOAD_LEN = 251
#: PayloadHeader: seq_number, session, opcode, size, req_opcode, burst_complete, padding, offset
_HEADER = struct.Struct("<HBBBBBBI")
#: largest ``data`` (kMaxDataLength), bytes
MAX_DATA = PAYLOAD_LEN - _HEADER.size
#: PX4's path buffers: _work_buffer1 (kMaxDataLength) and _work_buffer2 (256), bytes with the NUL
_BUF1, _BUF2 = MAX_DATA, 256
#: seconds without a request after which an open session is closed (MavlinkFTP::send: 10 s)
SESSION_TIMEOUT = 10.0
#: bytes of PX4 SITL's ``dataman`` file (dataman's default backend, main 02e73e3b)
DATAMAN_SIZE = 1208528


class Op(IntEnum):
    """MavlinkFTP::Opcode."""

    NONE = 0
    TERMINATE_SESSION = 1
    RESET_SESSIONS = 2
    LIST_DIRECTORY = 3
    OPEN_FILE_RO = 4
    READ_FILE = 5
    CREATE_FILE = 6
    WRITE_FILE = 7
    REMOVE_FILE = 8
    CREATE_DIRECTORY = 9
    REMOVE_DIRECTORY = 10
    OPEN_FILE_WO = 11
    TRUNCATE_FILE = 12
    RENAME = 13
    CALC_FILE_CRC32 = 14
    BURST_READ_FILE = 15
    ACK = 128
    NAK = 129


class Err(IntEnum):
    """MavlinkFTP::ErrorCode (NAK ``data[0]``)."""

    NONE = 0
    FAIL = 1
    FAIL_ERRNO = 2
    INVALID_DATA_SIZE = 3
    INVALID_SESSION = 4
    NO_SESSIONS_AVAILABLE = 5
    EOF = 6
    UNKNOWN_COMMAND = 7
    FILE_EXISTS = 8
    FILE_PROTECTED = 9
    FILE_NOT_FOUND = 10


@dataclass
class FtpPayload:
    """The FILE_TRANSFER_PROTOCOL payload (MavlinkFTP::PayloadHeader and its data)."""

    seq_number: int = 0
    session: int = 0
    opcode: int = 0
    size: int = 0
    req_opcode: int = 0
    burst_complete: int = 0
    padding: int = 0
    offset: int = 0
    data: bytes = b""

    @classmethod
    def unpack(cls, payload) -> FtpPayload:
        """From the message's payload (bytes or a list of ints, shorter ones zero-padded)."""
        buf = bytes(payload)[:PAYLOAD_LEN].ljust(PAYLOAD_LEN, b"\0")
        return cls(*_HEADER.unpack_from(buf), data=buf[_HEADER.size:])

    def pack(self) -> bytes:
        """The 251 payload bytes (``data`` beyond ``size`` zeroed, as MavlinkFTP::_reply does)."""
        data = bytes(self.data)[:min(self.size, MAX_DATA)].ljust(MAX_DATA, b"\0")
        return _HEADER.pack(self.seq_number & 0xFFFF, self.session & 0xFF, self.opcode & 0xFF,
                            self.size & 0xFF, self.req_opcode & 0xFF, self.burst_complete & 0xFF,
                            self.padding & 0xFF, self.offset & 0xFFFFFFFF) + data

    @property
    def error(self) -> int | None:
        """A NAK's error code (``data[0]``), None for anything else."""
        return self.data[0] if self.opcode == Op.NAK and self.data else None


def crc32_px4(data: bytes, crc: int = 0) -> int:
    """PX4's ``crc32part`` (platforms/posix/src/px4/common/lib_crc32.c): the reflected CRC-32
    table, initial value ``crc`` (0), no inversion; = zlib's CRC-32 with both inversions undone."""
    return zlib.crc32(data, crc ^ 0xFFFFFFFF) ^ 0xFFFFFFFF


def populate_px4_root(folder: Path) -> Path:
    """Lay out ``folder`` as PX4 SITL's instance folder and return its ``rootfs`` (the FTP root).

    What ``ls /`` over FTP shows on PX4 SITL after boot (measured on main 02e73e3b,
    docs/px4_sitl.md): the directories ``log`` and ``eeprom`` (empty), the files ``dataman``
    (1208528 bytes; here a sparse file of zeros), ``parameters.bson`` and
    ``parameters_backup.bson`` (here an empty BSON document), and the symbolic links ``etc`` and
    ``test_data`` (listed as skip entries ``S``, as PX4 lists them); ``/etc`` holds ``extras``,
    ``init.d`` and ``init.d-posix``. The links point into ``folder`` (the sandbox: see
    :class:`FtpServer`'s ``jail``).
    """
    rootfs = folder / "rootfs"
    for d in ("log", "eeprom"):
        (rootfs / d).mkdir(parents=True, exist_ok=True)
    for d in ("extras", "init.d", "init.d-posix"):
        (folder / "etc" / d).mkdir(parents=True, exist_ok=True)
    (folder / "test_data").mkdir(exist_ok=True)
    with open(rootfs / "dataman", "wb") as fh:
        fh.truncate(DATAMAN_SIZE)
    for f in ("parameters.bson", "parameters_backup.bson"):
        (rootfs / f).write_bytes(b"\x05\0\0\0\0")  # an empty BSON document
    for link in ("etc", "test_data"):
        if not (rootfs / link).is_symlink():
            (rootfs / link).symlink_to(Path("..") / link)
    return rootfs


class FtpServer:
    """One link's MAVLink FTP server (PX4's MavlinkFTP) over the directory ``root``.

    Parameters
    ----------
    root : str or Path
        The directory clients see as ``/`` (must exist); nothing outside it is read or written.
    sysid, compid : int
        The server's ids: requests addressed elsewhere are ignored (see :meth:`accepts`).
    jail : str or Path, optional
        The directory no path may leave once resolved (default ``root``); a parent of ``root``
        lets ``root`` hold symbolic links to its siblings (:func:`populate_px4_root`).
    """

    def __init__(self, root, sysid: int = 1, compid: int = 1, jail=None):
        self.root = os.path.realpath(os.fsencode(root))
        self.jail = os.path.realpath(os.fsencode(jail)) if jail is not None else self.root
        if self.root != self.jail and not self.root.startswith(self.jail + b"/"):
            raise ValueError("the FTP root must lie inside its jail")
        self.sysid, self.compid = int(sysid), int(compid)
        self._fd = -1
        self._file_size = 0
        self._stream = False
        self._stream_offset = 0
        self._stream_seq = 0
        self._last_reply: bytes | None = None
        self._errno = 0
        self._last_access = 0.0
        #: requests handled, replies resent from the kept one, requests refused for leaving the root
        self.counts = {"requests": 0, "resent": 0, "escapes": 0}

    # ------------------------------------------------------------------ entry points
    def accepts(self, target_system: int, target_component: int) -> bool:
        """PX4's MavlinkFTP::handle_message filter: our ids or 0 (broadcast)."""
        return target_system in (0, self.sysid) and target_component in (0, self.compid)

    def handle(self, payload, now: float = 0.0) -> list[bytes]:
        """Answer one request (``payload``: its 251 bytes); returns the reply payloads (none for
        an accepted burst: :meth:`burst` sends its data). ``now``: seconds (session timeout)."""
        self.counts["requests"] += 1
        self._last_access = now
        req = FtpPayload.unpack(payload)
        if req.size > MAX_DATA:
            return self._finish(req, Err.INVALID_DATA_SIZE, stream=False)
        if self._last_reply is not None:
            last = FtpPayload.unpack(self._last_reply)
            if req.seq_number + 1 == last.seq_number:  # a resent request: its (n)ack got lost
                self.counts["resent"] += 1
                return [self._last_reply]
        op = req.opcode
        work = self._WORK.get(op)
        if work is None:
            err = Err.NONE if op == Op.NONE else Err.UNKNOWN_COMMAND
        else:
            try:
                err = work(self, req)
            except _Escape:
                self.counts["escapes"] += 1
                err = Err.FILE_PROTECTED
        return self._finish(req, err, stream=op == Op.BURST_READ_FILE)

    def burst(self, max_packets: int) -> list[bytes]:
        """Up to ``max_packets`` data packets of a running burst download (MavlinkFTP::send)."""
        out: list[bytes] = []
        while self._stream and len(out) < max_packets:
            p = FtpPayload(seq_number=self._stream_seq, session=0, opcode=Op.ACK,
                           req_opcode=Op.BURST_READ_FILE, offset=self._stream_offset)
            self._stream_seq = (self._stream_seq + 1) & 0xFFFF
            err = Err.EOF if self._stream_offset >= self._file_size else Err.NONE
            if err == Err.NONE:
                try:
                    os.lseek(self._fd, self._stream_offset, os.SEEK_SET)
                    chunk = os.read(self._fd, MAX_DATA)
                except OSError:
                    err = Err.FAIL_ERRNO  # PX4 leaves _our_errno as it was here
                else:
                    p.size, p.data = len(chunk), chunk
                    self._stream_offset += len(chunk)
            if err != Err.NONE:
                p.opcode, p.size = Op.NAK, 1
                p.data = bytes([err])
                if err == Err.FAIL_ERRNO:
                    p.size, p.data = 2, bytes([err, self._errno & 0xFF])
                self._stream = False
            out.append(self._reply(p))
        return out

    def poll(self, now: float) -> None:
        """Close a session idle for :data:`SESSION_TIMEOUT` s (MavlinkFTP::send)."""
        if self._fd >= 0 and now - self._last_access > SESSION_TIMEOUT:
            self._close_session()
            self._last_reply = None

    @property
    def busy(self) -> bool:
        """A session is open (or a burst is sending): :meth:`burst` and :meth:`poll` have work."""
        return self._fd >= 0 or self._stream

    @property
    def streaming(self) -> bool:
        """A burst download is sending."""
        return self._stream

    def close(self) -> None:
        """Close the open session's file, if any."""
        self._close_session()

    # ------------------------------------------------------------------ reply
    def _finish(self, req: FtpPayload, err: int, stream: bool) -> list[bytes]:
        req.seq_number = (req.seq_number + 1) & 0xFFFF
        req.req_opcode = req.opcode
        if err == Err.NONE:
            req.opcode = Op.ACK
        else:
            req.opcode, req.size = Op.NAK, 1
            if self._errno == _errno.EEXIST:
                err = Err.FILE_EXISTS
            elif self._errno == _errno.ENOENT and err == Err.FAIL_ERRNO:
                err = Err.FILE_NOT_FOUND
            req.data = bytes([err])
            if err == Err.FAIL_ERRNO:
                req.size, req.data = 2, bytes([err, self._errno & 0xFF])
        self._last_reply = None
        if stream and err == Err.NONE:
            return []
        return [self._reply(req)]

    def _reply(self, p: FtpPayload) -> bytes:
        raw = p.pack()
        if p.size <= 4 and raw[_HEADER.size] != Err.NO_SESSIONS_AVAILABLE:
            self._last_reply = raw
        return raw

    # ------------------------------------------------------------------ paths
    @staticmethod
    def _cstring(req: FtpPayload) -> bytes:
        """MavlinkFTP::_data_as_cstring: the data up to ``size`` (at most 238 bytes) and its NUL."""
        data = req.data[:req.size] if req.size < MAX_DATA else req.data[:MAX_DATA - 1]
        return data.split(b"\0", 1)[0]

    def _path(self, name: bytes, buf_len: int = _BUF1) -> bytes:
        """MavlinkFTP::_constructPath with PX4 SITL's root ``.`` (truncated to the buffer), then
        mapped into :attr:`root`; :class:`_Escape` if it resolves outside the root."""
        virtual = (b"." + (b"" if name.startswith(b"/") else b"/") + name)[:buf_len - 1]
        real = self.root + virtual[1:]
        resolved = os.path.realpath(real)
        if resolved != self.jail and not resolved.startswith(self.jail + b"/"):
            raise _Escape
        return real

    # ------------------------------------------------------------------ work
    def _close_session(self) -> None:
        if self._fd >= 0:
            try:
                os.close(self._fd)
            except OSError:
                pass
        self._fd = -1
        self._stream = False

    def _fail(self, exc: OSError) -> int:
        self._errno = exc.errno or 0
        return Err.FAIL_ERRNO

    def _work_terminate(self, req: FtpPayload) -> int:
        if req.session != 0 or self._fd < 0:
            return Err.INVALID_SESSION
        self._close_session()
        req.size = 0
        return Err.NONE

    def _work_reset(self, req: FtpPayload) -> int:
        self._close_session()
        req.size = 0
        return Err.NONE

    def _work_list(self, req: FtpPayload) -> int:
        path = self._path(self._cstring(req))
        try:
            names = sorted(os.listdir(path))
        except OSError as exc:
            self._errno = exc.errno or 0
            return Err.FILE_NOT_FOUND
        entries = [b".", b".."] + names
        out = bytearray()
        err = Err.NONE
        at_end = True
        for name in entries[req.offset:]:
            kind, text = b"S", b""
            if name not in (b".", b".."):
                try:
                    st = os.lstat(os.path.join(path, name))
                except OSError:
                    st = None
                if st is not None and stat.S_ISREG(st.st_mode):
                    kind, text = b"F", (name + b"\t" + str(st.st_size).encode())[:_BUF2 - 1]
                elif st is not None and stat.S_ISDIR(st.st_mode):
                    kind, text = b"D", name[:_BUF2 - 1]
            if len(out) + len(text) + 2 > MAX_DATA:
                at_end = False
                break
            out += kind + text + b"\0"
        if at_end:
            self._errno = 0  # PX4: `_our_errno = errno` after the last readdir (0 at the end)
        if not out:
            err = Err.EOF  # asked past the last entry (or an empty directory at offset 0)
        req.size, req.data = len(out), bytes(out)
        return err

    def _work_open(self, req: FtpPayload, flags: int) -> int:
        if self._fd >= 0:
            return Err.NO_SESSIONS_AVAILABLE
        path = self._path(self._cstring(req))
        try:
            size = os.stat(path).st_size
        except OSError:
            size = 0  # PX4's `oflag & O_RDONLY` is 0: a failed stat never fails the open
        try:
            fd = os.open(path, flags, 0o666)
        except OSError as exc:
            return self._fail(exc)
        self._fd, self._file_size, self._stream = fd, size & 0xFFFFFFFF, False
        req.session, req.size, req.data = 0, 4, struct.pack("<I", self._file_size)
        return Err.NONE

    def _work_open_ro(self, req: FtpPayload) -> int:
        return self._work_open(req, os.O_RDONLY)

    def _work_create(self, req: FtpPayload) -> int:
        return self._work_open(req, os.O_CREAT | os.O_TRUNC | os.O_WRONLY)

    def _work_open_wo(self, req: FtpPayload) -> int:
        return self._work_open(req, os.O_CREAT | os.O_WRONLY)

    def _work_read(self, req: FtpPayload) -> int:
        if req.session != 0 or self._fd < 0:
            return Err.INVALID_SESSION
        if req.offset >= self._file_size:
            return Err.EOF
        try:
            os.lseek(self._fd, req.offset, os.SEEK_SET)
            data = os.read(self._fd, req.size)
        except OSError as exc:
            return self._fail(exc)
        req.size, req.data = len(data), data
        return Err.NONE

    def _work_burst(self, req: FtpPayload) -> int:
        if req.session != 0 and self._fd < 0:
            return Err.INVALID_SESSION
        # (session 0 without an open file streams from fd -1 as PX4 does: EOF or FailErrno)
        self._stream, self._stream_offset = True, req.offset
        self._stream_seq = (req.seq_number + 1) & 0xFFFF
        return Err.NONE

    def _work_write(self, req: FtpPayload) -> int:
        if req.session != 0 and self._fd < 0:
            return Err.INVALID_SESSION
        try:
            os.lseek(self._fd, req.offset, os.SEEK_SET)
        except OSError:
            return Err.FAIL_ERRNO  # PX4 leaves _our_errno as it was
        try:
            n = os.write(self._fd, req.data[:req.size])
        except OSError as exc:
            return self._fail(exc)
        req.size, req.data = 4, struct.pack("<i", n)
        return Err.NONE

    def _path_op(self, req: FtpPayload, op) -> int:
        """``op(path)`` on the request's path; ACK with size 0, or FailErrno with its errno."""
        path = self._path(self._cstring(req))
        try:
            op(path)
        except OSError as exc:
            return self._fail(exc)
        req.size = 0
        return Err.NONE

    def _work_remove_file(self, req: FtpPayload) -> int:
        return self._path_op(req, os.unlink)

    def _work_truncate(self, req: FtpPayload) -> int:
        path = self._path(self._cstring(req))
        req.size = 0
        try:
            os.truncate(path, req.offset)
        except OSError:
            return Err.FAIL_ERRNO  # POSIX PX4: truncate()'s errno is not kept
        return Err.NONE

    def _work_rename(self, req: FtpPayload) -> int:
        old = self._cstring(req)
        if len(old) + 2 >= req.size:
            return Err.FAIL_ERRNO  # no new path (PX4 sets errno, not _our_errno)
        rest = req.data[len(old) + 1:req.size if req.size < MAX_DATA else MAX_DATA - 1]
        new = rest.split(b"\0", 1)[0]
        src, dst = self._path(old), self._path(new, _BUF2)
        try:
            os.rename(src, dst)
        except OSError as exc:
            return self._fail(exc)
        req.size = 0
        return Err.NONE

    def _work_rmdir(self, req: FtpPayload) -> int:
        return self._path_op(req, os.rmdir)

    def _work_mkdir(self, req: FtpPayload) -> int:
        return self._path_op(req, lambda p: os.mkdir(p, 0o777))

    def _work_crc32(self, req: FtpPayload) -> int:
        path = self._path(self._cstring(req), _BUF2)
        try:
            fd = os.open(path, os.O_RDONLY)
        except OSError:
            return Err.FAIL_ERRNO  # PX4 returns without setting _our_errno
        crc = 0
        try:
            while True:
                chunk = os.read(fd, _BUF2)
                crc = crc32_px4(chunk, crc)
                if len(chunk) < _BUF2:
                    break
        except OSError as exc:
            return self._fail(exc)
        finally:
            os.close(fd)
        req.size, req.data = 4, struct.pack("<I", crc)
        return Err.NONE

    _WORK = {Op.TERMINATE_SESSION: _work_terminate, Op.RESET_SESSIONS: _work_reset,
             Op.LIST_DIRECTORY: _work_list, Op.OPEN_FILE_RO: _work_open_ro,
             Op.READ_FILE: _work_read, Op.CREATE_FILE: _work_create, Op.WRITE_FILE: _work_write,
             Op.REMOVE_FILE: _work_remove_file, Op.CREATE_DIRECTORY: _work_mkdir,
             Op.REMOVE_DIRECTORY: _work_rmdir, Op.OPEN_FILE_WO: _work_open_wo,
             Op.TRUNCATE_FILE: _work_truncate, Op.RENAME: _work_rename,
             Op.CALC_FILE_CRC32: _work_crc32, Op.BURST_READ_FILE: _work_burst}


class _Escape(Exception):
    """A path that resolves outside the server's root."""
