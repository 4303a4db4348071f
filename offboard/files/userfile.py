"""The one reader of files named by the user: regular files only, bounded, UTF-8, one-line errors.

Every file the project reads because a user named it (a flight, a gains file, an airframe and
its ``.mat`` plant, a tuning file, a signing key, a QGroundControl ``.params`` file, a chapter 5
scenario) goes through :func:`read_bytes` / :func:`read_text` / :func:`read_toml`, so a hostile
or mistaken path gives one line saying why, never a hang, an unbounded read or a traceback:

* the path is resolved (symlinks followed) and ``os.stat``-ed: a directory, a character or
  block device (``/dev/zero``, ``/dev/urandom``), a FIFO or a socket is refused by its kind;
* the file is opened with ``O_NONBLOCK`` (opening a FIFO swapped in after the ``stat`` does not
  wait for a writer; on a regular file the flag does nothing) and ``os.fstat``-ed again, so what
  is read is what was checked (no time-of-check / time-of-use gap);
* at most ``limit + 1`` bytes are read, whatever ``st_size`` says (``/proc`` files report 0,
  a file may grow while it is read): a larger file is refused, not truncated;
* text must be UTF-8; the error names the byte offset of the first bad byte (and says so when
  the file is UTF-16: its byte-order mark). A UTF-8 byte-order mark (Windows Notepad) is skipped;
* TOML must parse (:mod:`tomllib`), and nest at most :data:`MAX_TOML_DEPTH` levels: tomllib is
  recursive and raises ``RecursionError`` on arrays nested a few thousand deep, and so would
  every recursive walk of the parsed document. Integers must fit 64 bits, as TOML 1.0 says
  (tomllib takes any size, and ``float()`` of a 400-digit one raises ``OverflowError``).

Size limits (:data:`LIMITS`), chosen per kind with a wide margin over what the project writes:

========== ========= ===============================================================
kind       limit     why
========== ========= ===============================================================
flight     1 MiB     the largest shipped flight is 4 KB; 1000 steps (the limit) ~ 80 KB
gains      1 MiB     ``offboard tune`` writes ~5 KB (three axes, plants and weights)
airframe   1 MiB     the ANT-X airframe is 5 KB; transfer functions / small matrices
tuning     1 MiB     the shipped tuning file is 2 KB
scenario   1 MiB     chapter 5 scenario, 2 KB
campaign   1 MiB     a Monte Carlo campaign file, 2 KB (a flight file's limit)
params     1 MiB     a full PX4 parameter dump (~1500 parameters) is ~90 KB
mat        64 MiB    a PBSID ``.mat`` plant: a few matrices, but identified models of
                     high order with their data can reach megabytes
signing    4 KiB     64 hex characters or a one-line passphrase (at most 1024 characters)
========== ========= ===============================================================

:class:`UserFileError` carries ``path`` and ``reason``. The TOML loaders of the five kinds of
user file (flight, gains, airframe, tuning, campaign) read through :func:`load_toml`, which turns it
into the loader's own :class:`KeyedFileError` subclass (``FlightFileError``, ``GainsError``,
``AirframeError``, ``TuningError``, ``CampaignError``): one line ``FILE: KEY: REASON``, with the key
``"<file>"`` (``"file"`` for a flight or a campaign) for the file as a whole.

The one TOML writer of the project is :func:`dump_toml` (the run folder's ``flight.toml``, gains
files, identified airframes): tables, arrays of tables, scalars, arrays; a header, comment lines
under a table's header and comments after a key; refuses what TOML cannot hold (``None``, a lone
surrogate) and, on request, non-finite numbers. Its text reads back equal with :mod:`tomllib`.
"""

from __future__ import annotations

import errno
import json
import math
import os
import re
import stat
import tomllib
from collections.abc import Mapping as _AbcMapping
from functools import lru_cache
from typing import Any, Callable, Mapping, Sequence

__all__ = ["UserFileError", "KeyedFileError", "KeyedReader", "LIMITS", "MAX_TOML_DEPTH", "read_bytes", "read_text",
           "read_toml", "load_toml", "number_reason", "parse_toml", "toml_depth", "describe_limit", "decode_utf8",
           "existing", "file_kind", "TomlWriteError", "dump_toml", "toml_value", "toml_key"]

MiB = 1 << 20

#: Largest file accepted, bytes, by kind (see the module docstring).
LIMITS: dict[str, int] = {
    "flight": MiB,
    "gains": MiB,
    "airframe": MiB,
    "tuning": MiB,
    "scenario": MiB,
    "campaign": MiB,
    "params": MiB,
    "mat": 64 * MiB,
    "signing": 4096,
}

#: Deepest nesting of tables / arrays accepted in a TOML file (a flight file needs 4:
#: ``control.hierarchical.K_r`` as a 3x3 matrix; a gains file 4 with its weights).
MAX_TOML_DEPTH = 32


class UserFileError(ValueError):
    """A user's file that cannot be used; ``str`` is ``"PATH: REASON"`` (one line)."""

    def __init__(self, path: str | os.PathLike, reason: str):
        self.path, self.reason = str(path), reason
        super().__init__(f"{self.path}: {reason}")


class KeyedFileError(ValueError):
    """A refused user file, naming the key: ``str`` is one line ``"FILE: KEY: REASON"``.

    The one error shape of the flight, gains, airframe and tuning loaders (their errors
    subclass it). ``key`` is dotted (``"roll.W_S.hf"``, ``"trajectory.steps[1].t"``), or
    ``"<file>"`` / ``"file"`` for the file as a whole.

    Attributes
    ----------
    file : str
        The file (``"<dict>"`` for an in-memory description).
    key : str
    reason : str
    """

    def __init__(self, file: str | os.PathLike, key: str, reason: str):
        self.file, self.key, self.reason = str(file), key, reason
        super().__init__(f"{self.file}: {key}: {reason}")


def number_reason(value: Any, integer: bool = False) -> str | None:
    """Why ``value`` (a parsed TOML value) is not a finite number, or None when it is: the one
    wording of the keyed loaders (tuning, airframe): ``"must be a number, got str 'x'"``
    (a boolean is not a number), ``"must be an integer, got float 1.5"``, ``"must be finite, got
    nan"``. numpy scalars count as numbers (an airframe's ``.mat`` plant)."""
    import numbers

    if isinstance(value, bool) or not isinstance(value, (numbers.Integral if integer else numbers.Real)):
        return f"must be {'an integer' if integer else 'a number'}, got {type(value).__name__} {value!r}"
    v = float(value)
    if not math.isfinite(v):
        return f"must be finite, got {v}"
    return None


class KeyedReader:
    """Typed access to a parsed TOML document, every error a :class:`KeyedFileError` naming the
    file and the key: the base of the tuning and airframe validators (``_Reader`` in
    :mod:`offboard.tuning.config` and :mod:`offboard.vehicles.airframe`).

    Subclasses set :attr:`error` (their error class) and :attr:`missing_table` (the reason for
    a required table that is absent).
    """

    error: Callable[[str, str, str], KeyedFileError] = KeyedFileError
    missing_table = "missing table"

    def __init__(self, src: str):
        self.src = src

    def err(self, key: str, reason: str) -> KeyedFileError:
        """The error for ``key`` (dotted) and ``reason``."""
        return self.error(self.src, key, reason)

    def finite(self, value: Any, key: str) -> float:
        """``value`` as a finite float, else the error of :func:`number_reason`."""
        why = number_reason(value)
        if why is not None:
            raise self.err(key, why)
        return float(value)

    def unknown(self, table: Mapping[str, Any], allowed: set[str], prefix: str) -> None:
        """Refuse the first key of ``table`` not in ``allowed``: ``"PREFIXKEY: unknown key (allowed: ...)"``."""
        for k in table:
            if k not in allowed:
                raise self.err(f"{prefix}{k}", f"unknown key (allowed: {', '.join(sorted(allowed))})")

    def table(self, data: Mapping[str, Any], name: str, key: str | None = None, required: bool = True) -> dict:
        """``data[name]``, which must be a table; ``{}`` when absent and not ``required``."""
        key = name if key is None else key
        if name not in data:
            if required:
                raise self.err(key, self.missing_table)
            return {}
        v = data[name]
        if not isinstance(v, dict):
            raise self.err(key, f"must be a table, got {type(v).__name__}")
        return v


def describe_limit(n: int) -> str:
    """``1048576 -> "1 MiB"``, ``4096 -> "4 KiB"``."""
    if n % MiB == 0:
        return f"{n // MiB} MiB"
    if n % 1024 == 0:
        return f"{n // 1024} KiB"
    return f"{n} bytes"


_KINDS = ((stat.S_ISREG, "a file"), (stat.S_ISDIR, "a directory"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISSOCK, "a socket"))


def file_kind(mode: int) -> str:
    """What a file of this ``st_mode`` is, for an error message: ``"a file"``, ``"a directory"``,
    ``"a character device"``, ``"a block device"``, ``"a FIFO (named pipe)"``, ``"a socket"``.

    The one wording of the project's "is X, not Y" errors (this reader, the log folder check of
    :func:`offboard.flight.log.prepare_log_root`, the run folder reader of
    :mod:`offboard.flight.export`)."""
    for test, name in _KINDS:
        if test(mode):
            return name
    return "a special file"


def _kind_of(mode: int) -> str | None:
    """Why a file of this ``st_mode`` is refused, or None for a regular file."""
    if stat.S_ISREG(mode):
        return None
    if stat.S_ISDIR(mode):
        return "is a directory, not a file"
    return f"is {file_kind(mode)}, not a regular file"


def _os_reason(exc: OSError) -> str:
    if isinstance(exc, FileNotFoundError):
        return "not found"
    if isinstance(exc, PermissionError):
        return "permission denied"
    if isinstance(exc, NotADirectoryError):
        return "not found (a folder in the path is a file)"
    if exc.errno == errno.ENAMETOOLONG:
        return "the file name is too long"
    if exc.errno == errno.ELOOP:
        return "too many levels of symbolic links"
    return f"cannot read: {exc.strerror or exc}"


def read_bytes(path: str | os.PathLike, kind: str, limit: int | None = None) -> bytes:
    """The content of a regular file of at most ``limit`` bytes (default ``LIMITS[kind]``).

    Raises
    ------
    UserFileError
        ``"not found"``, ``"permission denied"``, ``"is a directory, not a file"``, ``"is a
        device, not a regular file"``, ``"is a FIFO (named pipe), not a regular file"``,
        ``"larger than 1 MiB (N bytes)"``, ...
    """
    limit = LIMITS[kind] if limit is None else int(limit)
    p = os.fspath(path)
    if isinstance(p, bytes):  # pragma: no cover - the CLI gives str
        p = os.fsdecode(p)
    if "\0" in p:
        raise UserFileError(path, "the file name contains a NUL character")
    if not p:
        raise UserFileError(path, "empty file name")
    try:
        st = os.stat(p)  # follows symlinks: a link to /dev/zero is a device
    except OSError as exc:
        raise UserFileError(path, _os_reason(exc)) from None
    why = _kind_of(st.st_mode)
    if why:
        raise UserFileError(path, why)
    if st.st_size > limit:
        raise UserFileError(path, f"larger than {describe_limit(limit)} ({st.st_size} bytes); "
                                  f"not a {kind} file")
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0) \
        | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(p, flags)
    except OSError as exc:
        raise UserFileError(path, _os_reason(exc)) from None
    try:
        st2 = os.fstat(fd)  # what was opened, which may not be what was stat-ed
        why = _kind_of(st2.st_mode)
        if why:
            raise UserFileError(path, why)
        chunks: list[bytes] = []
        n = 0
        while n <= limit:
            try:
                b = os.read(fd, min(1 << 16, limit + 1 - n))
            except OSError as exc:
                raise UserFileError(path, _os_reason(exc)) from None
            if not b:
                break
            chunks.append(b)
            n += len(b)
        if n > limit:
            raise UserFileError(path, f"larger than {describe_limit(limit)}; not a {kind} file")
        return b"".join(chunks)
    finally:
        os.close(fd)


def decode_utf8(data: bytes, path: str | os.PathLike) -> str:
    """``data`` as UTF-8 text (a leading UTF-8 byte-order mark dropped).

    Raises
    ------
    UserFileError
        ``"not UTF-8 text: byte 0xff at offset 5"`` (``"... (a UTF-16 byte-order mark: save the
        file as UTF-8)"`` for UTF-16).
    """
    if data.startswith(b"\xef\xbb\xbf"):
        data = data[3:]
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        reason = f"not UTF-8 text: byte 0x{data[exc.start]:02x} at offset {exc.start}"
        if data[:2] in (b"\xff\xfe", b"\xfe\xff"):
            reason += " (a UTF-16 byte-order mark: save the file as UTF-8)"
        raise UserFileError(path, reason) from None


def read_text(path: str | os.PathLike, kind: str, limit: int | None = None) -> str:
    """:func:`read_bytes` decoded as UTF-8 (see :func:`decode_utf8`)."""
    return decode_utf8(read_bytes(path, kind, limit), path)


#: TOML 1.0: integers are 64-bit signed, "if an integer cannot be represented losslessly, an
#: error must be thrown" (tomllib accepts any size; float() of a 400-digit one overflows).
INT64 = (-(1 << 63), (1 << 63) - 1)


def _walk(doc: Any) -> tuple[int, str | None]:
    """``(depth, key of the first integer outside INT64 or None)``; iterative (no recursion)."""
    deepest = 0
    stack: list[tuple[Any, int, str]] = [(doc, 0, "")]
    while stack:
        v, d, key = stack.pop()
        if isinstance(v, bool):
            continue
        if isinstance(v, int):
            if not INT64[0] <= v <= INT64[1]:
                return deepest, key
            continue
        if isinstance(v, dict):
            items = [(x, f"{key}.{k}" if key else str(k)) for k, x in v.items()]
        elif isinstance(v, list):
            items = [(x, f"{key}[{i}]") for i, x in enumerate(v)]
        else:
            continue
        d += 1
        deepest = max(deepest, d)
        if d > MAX_TOML_DEPTH:
            return d, None
        stack.extend((x, d, k) for x, k in items)
    return deepest, None


def toml_depth(doc: Any) -> int:
    """Deepest nesting of tables and arrays in a parsed TOML document (iterative: no recursion)."""
    return _walk(doc)[0]


def parse_toml(text: str, path: str | os.PathLike) -> dict:
    """Parse TOML text; every failure (syntax, nesting too deep) is one :class:`UserFileError`."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise UserFileError(path, f"not valid TOML: {' '.join(str(exc).split())}") from None
    except RecursionError:
        raise UserFileError(path, f"not valid TOML here: arrays or tables nested more than "
                                  f"{MAX_TOML_DEPTH} deep") from None
    except (ValueError, TypeError, MemoryError) as exc:  # pragma: no cover - tomllib's own bugs
        raise UserFileError(path, f"not valid TOML: {type(exc).__name__}: {exc}") from None
    depth, big = _walk(doc)
    if depth > MAX_TOML_DEPTH:
        raise UserFileError(path, f"not valid TOML here: arrays or tables nested more than "
                                  f"{MAX_TOML_DEPTH} deep")
    if big is not None:
        raise UserFileError(path, f"not valid TOML: {big}: integer outside the 64-bit range TOML allows")
    return doc


def read_toml(path: str | os.PathLike, kind: str, limit: int | None = None) -> dict:
    """Read a TOML file of the given kind: :func:`read_text` then :func:`parse_toml`."""
    return parse_toml(read_text(path, kind, limit), path)


def load_toml(path: str | os.PathLike, kind: str, error: Callable[[str, str, str], Exception],
              key: str = "<file>", not_found: str = "file not found") -> dict:
    """:func:`read_toml`, every refusal raised as ``error(str(path), key, reason)``.

    The one TOML loader of the flight, gains, airframe, tuning and campaign files: the reason of a missing
    file is ``not_found`` ("file not found", "flight file not found"), every other is the
    :class:`UserFileError`'s ("is a directory, not a file", "not valid TOML: ...", ...).
    """
    try:
        return read_toml(path, kind)
    except UserFileError as exc:
        raise error(str(path), key, not_found if exc.reason == "not found" else exc.reason) from None


def existing(path: str | os.PathLike) -> bool:
    """True when something (of any kind) is at ``path``, following symlinks; for path lookup
    that lets :func:`read_bytes` say what is wrong with a directory or a device instead of
    ``"not found"``."""
    try:
        os.stat(path)
        return True
    except (OSError, ValueError):
        return False



# ---------------------------------------------------------------------------------- writing
class TomlWriteError(TypeError, ValueError):
    """A value TOML cannot hold (``None``, an object, a lone surrogate, a non-finite number when
    refused). A ``TypeError`` and a ``ValueError``: the writers it replaces raised either."""


_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


def _toml_string(s: str) -> str:
    """A TOML basic string: JSON's escapes (``\\"``, ``\\\\``, ``\\n``, ``\\uXXXX`` for
    the other control characters), which TOML 1.0 shares, and DEL (U+007F), which TOML forbids
    unescaped in a basic string and JSON leaves as it is."""
    if not s.isascii():
        try:
            s.encode("utf-8")
        except UnicodeEncodeError:
            raise TomlWriteError(f"not valid Unicode (a lone surrogate) in {s!r}") from None
    return json.dumps(s, ensure_ascii=False).replace("\x7f", "\\u007f")


@lru_cache(maxsize=4096)
def toml_key(k: str) -> str:
    """A TOML key: bare when it is ``A-Za-z0-9_-`` only, else a quoted basic string."""
    if not isinstance(k, str):
        raise TomlWriteError(f"a TOML key must be a string, got {type(k).__name__} {k!r}")
    return k if _BARE_KEY.fullmatch(k) else _toml_string(k)


def toml_value(v: Any, finite: bool = False) -> str:
    """One TOML value: boolean, integer, float (``repr``: the shortest text that reads back the
    same double; ``nan``, ``inf``, ``-inf``), string, array (lists, tuples, numpy arrays, also
    nested). numpy scalars are written as the Python number they hold.

    Raises
    ------
    TomlWriteError
        ``None``, a table inside an array, any other type; a non-finite float when ``finite``.
    """
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(int(v))
    if isinstance(v, float):  # also numpy's float64, a float subclass (its repr is "np.float64(...)")
        f = float(v)
        if math.isnan(f) or math.isinf(f):
            if finite:
                raise TomlWriteError(f"non-finite number {f!r}")
            return "nan" if math.isnan(f) else ("inf" if f > 0 else "-inf")
        return repr(f)
    if isinstance(v, str):
        return _toml_string(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join([toml_value(x, finite) for x in v]) + "]"
    if hasattr(v, "tolist") and not isinstance(v, bytes):  # a numpy array or scalar: its Python value
        return toml_value(v.tolist(), finite)
    raise TomlWriteError(f"cannot write {type(v).__name__} to TOML")


def _comment_lines(text: str) -> list[str]:
    """``# text`` lines (``#`` for an empty one); a line break in ``text`` starts a new comment
    line and other control characters are shown escaped (TOML allows none but tab in a comment)."""
    text = str(text)
    if text.isprintable():  # no line break, no control character: the common case
        return [f"# {text}" if text else "#"]
    out = []
    for line in text.splitlines() or [""]:
        line = "".join(c if c == "\t" or not (ord(c) < 32 or ord(c) == 127) else f"\\x{ord(c):02x}" for c in line)
        out.append(f"# {line}" if line else "#")
    return out


def _is_table(v: Any) -> bool:
    return isinstance(v, dict) or isinstance(v, _AbcMapping)  # dict first: an ABC check is slow


def _is_table_array(v: Any) -> bool:
    return isinstance(v, (list, tuple)) and bool(v) and all(_is_table(x) for x in v)


def dump_toml(data: Mapping[str, Any], *, header: Sequence[str] = (),
              comments: Mapping[str, Sequence[str]] | None = None,
              key_comments: Mapping[str, str] | None = None, finite: bool = False) -> str:
    """TOML text of a nested mapping: the one TOML writer (flight as flown, gains, airframes).

    Layout: the ``header`` comment lines, then the top-level keys; in every table its keys
    first, then its sub-tables ``[a.b]``, then its arrays of tables ``[[a.c]]`` (the order of
    the mapping within each group); a blank line before every table header (not at the file's
    start). ``tomllib.loads(dump_toml(d)) == d`` for data of TOML's types.

    Parameters
    ----------
    data : mapping
        Tables are mappings; arrays of tables non-empty lists of mappings.
    header : sequence of str
        Comment lines at the top (``""``: a bare ``#``).
    comments : mapping, optional
        Dotted table name (``""`` the top level) -> comment lines written under its header.
    key_comments : mapping, optional
        Key name -> a comment written after ``key = value`` in any table (``    # comment``).
    finite : bool
        Refuse ``nan`` and ``inf`` (an identified airframe must be finite); by default they are
        written as TOML's ``nan`` / ``inf`` (a gains file's infinite margins).

    Raises
    ------
    TomlWriteError
        A value TOML cannot hold (see :func:`toml_value`); a non-string key.
    """
    comments = comments or {}
    key_comments = key_comments or {}
    out: list[str] = []
    for h in header:
        out.extend(_comment_lines(h))

    def header_line(text: str) -> None:
        if out:
            out.append("")
        out.append(text)

    def emit(table: Mapping[str, Any], name: str) -> None:
        for c in comments.get(name, ()):
            out.extend(_comment_lines(c))
        subtables, arrays = [], []
        for k, v in table.items():
            if _is_table(v):
                subtables.append((k, v))
            elif _is_table_array(v):
                arrays.append((k, v))
            else:
                c = key_comments.get(k)
                out.append(f"{toml_key(k)} = {toml_value(v, finite)}"
                           + (f"    # {_comment_lines(c)[0][2:]}" if c else ""))
        prefix = f"{name}." if name else ""
        for k, v in subtables:
            header_line(f"[{prefix}{toml_key(k)}]")
            emit(v, f"{prefix}{toml_key(k)}")
        for k, v in arrays:
            for item in v:
                header_line(f"[[{prefix}{toml_key(k)}]]")
                emit(item, f"{prefix}{toml_key(k)}")

    emit(data, "")
    return "\n".join(out) + "\n"
