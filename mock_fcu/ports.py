"""Who holds a UDP port: the words of ``mock-fcu``'s "address already in use" error.

Linux only, read from ``/proc`` as ``ss -lunp`` reads it: ``/proc/net/udp`` and
``/proc/net/udp6`` give the socket inode bound to a local port, ``/proc/PID/fd/*`` the
process whose descriptor is ``socket:[inode]``, ``/proc/PID/cmdline`` its command. Another
user's processes are not readable without privileges; then only the port is named. Nothing
here raises: on another OS, or with ``/proc`` unreadable, the answer is empty.
"""

from __future__ import annotations

import errno
import os

__all__ = ["udp_port_inodes", "udp_port_holders", "bind_error_text"]

_MAX_CMD = 120  # characters of a holder's command line in the error


def udp_port_inodes(port: int, proc: str = "/proc") -> set[int]:
    """Inodes of the UDP sockets (IPv4 and IPv6) bound to local ``port``."""
    out: set[int] = set()
    for name in ("udp", "udp6"):
        try:
            with open(os.path.join(proc, "net", name), encoding="ascii", errors="replace") as f:
                lines = f.readlines()[1:]
        except OSError:
            continue
        for line in lines:
            cols = line.split()
            if len(cols) < 10 or ":" not in cols[1]:
                continue
            try:
                if int(cols[1].rsplit(":", 1)[1], 16) == port and int(cols[9]) > 0:
                    out.add(int(cols[9]))
            except ValueError:
                continue
    return out


def udp_port_holders(port: int, proc: str = "/proc") -> list[tuple[int, str]]:
    """``(pid, command line)`` of each process with a socket bound to UDP ``port``, by pid;
    empty when none is visible (another user's process without privileges, no ``/proc``)."""
    inodes = udp_port_inodes(port, proc)
    if not inodes:
        return []
    wanted = {f"socket:[{i}]" for i in inodes}
    found: list[tuple[int, str]] = []
    try:
        pids = sorted(int(d) for d in os.listdir(proc) if d.isdigit())
    except OSError:
        return []
    for pid in pids:
        fd_dir = os.path.join(proc, str(pid), "fd")
        try:
            fds = os.listdir(fd_dir)
        except OSError:
            continue
        for fd in fds:
            try:
                if os.readlink(os.path.join(fd_dir, fd)) in wanted:
                    break
            except OSError:
                continue
        else:
            continue
        try:
            with open(os.path.join(proc, str(pid), "cmdline"), "rb") as f:
                cmd = " ".join(f.read().replace(b"\0", b" ").decode("utf-8", "replace").split())  # one line
        except OSError:
            cmd = ""
        if len(cmd) > _MAX_CMD:
            cmd = cmd[:_MAX_CMD - 3] + "..."
        found.append((pid, cmd or "?"))
    return found


def bind_error_text(exc: OSError, link: str, host: str, port: int, option: str,
                    proc: str = "/proc") -> str:
    """One line for a failed bind of ``link`` to ``host:port`` (set by ``option``): the OS
    error, the port and, for "address already in use", the processes holding it."""
    text = f"{link} link: cannot bind UDP {host}:{port} ({option}): {exc.strerror or exc}"
    if exc.errno == errno.EADDRINUSE:
        holders = udp_port_holders(port, proc)
        if holders:
            text += "; held by " + ", ".join(f"pid {pid} ({cmd})" for pid, cmd in holders)
        else:
            text += "; the process holding it is not visible here (another user's, or another network namespace)"
        text += f"; choose another {option} or stop that process"
    return text
