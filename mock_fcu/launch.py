"""The one mock launcher: ``python -m mock_fcu`` as a child process, ready through its ``--ready-file``.

:class:`MockLauncher` builds the mock's command line around the ports it is given (the caller
draws them by the one free-port policy, :func:`offboard.link.linkurl.free_udp_port`), starts
the process, waits for its ready file (the ports it bound) and stops it: SIGTERM, then SIGKILL.
``offboard fly --mock`` (:class:`offboard.commands.fly.MockFCU`: the flight's ``[mock]`` table
as options; ``offboard compare`` and ``offboard report`` fly through it) and the tests and
benchmarks (:func:`mock_fcu.testing.start_mock`) launch the mock through it.

Standard library only, and nothing of the mock itself: importing it costs ``offboard fly`` nothing.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Sequence

__all__ = ["MockLauncher", "MockStartError"]


class MockStartError(RuntimeError):
    """The mock exited before it was ready, or was not ready in time (:attr:`exited`: which)."""

    def __init__(self, message: str, exited: bool):
        super().__init__(message)
        self.exited = exited


class MockLauncher:
    """``python -m mock_fcu`` on the ports given, in ``workdir``.

    Parameters
    ----------
    api_port, gcs_port : int
        Where the mock's two links send (the local ports are the kernel's: ``--api-local-port 0``,
        ``--gcs-local-port 0``, read back from the ready file).
    workdir : path
        Holds the ready file and the statistics file (and the output, with ``log_name``).
    options : sequence of str
        The mock's options after the ports (:meth:`options` by default returns them).
    extra_args : sequence of str
        Options after ``--parent-pid`` (the last word: they override the ones before).
    parent_pid : bool
        Add ``--parent-pid`` (this process): the mock flies its failsafe and exits if this
        process dies without stopping it.
    ready_name, stats_name : str
        File names in ``workdir``.
    log_name : str or None
        The mock's stdout and stderr go to this file in ``workdir`` (else ``stdout`` / ``stderr``).
    stdout, stderr
        ``subprocess.Popen``'s, without ``log_name`` (default: discarded).
    new_session : bool
        Start the child in its own session (a Ctrl-C in the terminal reaches this process only).
    env : mapping or None
        More environment variables for the child.
    """

    def __init__(self, api_port: int, gcs_port: int, workdir: str | Path, options: Sequence[str] = (),
                 extra_args: Sequence[str] = (), *, parent_pid: bool = True, ready_name: str = "ready.json",
                 stats_name: str = "stats.json", log_name: str | None = None, stdout: Any = None,
                 stderr: Any = None, new_session: bool = False, env: dict[str, str] | None = None):
        self.api_port = int(api_port)
        self.gcs_port = int(gcs_port)
        self.workdir = Path(workdir)
        self._options = list(options)
        self.extra_args = list(extra_args)
        self.parent_pid = parent_pid
        self.ready_file = self.workdir / ready_name
        self.stats_path = self.workdir / stats_name
        self.log_path = self.workdir / log_name if log_name is not None else None
        self._stdout, self._stderr = stdout, stderr
        self.new_session = new_session
        self.env = env
        self.proc: subprocess.Popen | None = None
        self.ready: dict = {}
        self.argv: list[str] = []
        self._terminated = False

    def options(self) -> list[str]:
        """The mock's options between its ports and ``--parent-pid``."""
        return list(self._options)

    def command(self) -> list[str]:
        """The mock's command line."""
        argv = [sys.executable, "-m", "mock_fcu", "--api-port", str(self.api_port), "--api-local-port", "0",
                "--gcs-local-port", "0", "--gcs-port", str(self.gcs_port), "--ready-file", str(self.ready_file),
                "--stats-file", str(self.stats_path), *self.options()]
        if self.parent_pid:
            argv += ["--parent-pid", str(os.getpid())]
        return argv + self.extra_args

    def launch(self) -> None:
        """Start the mock's process (no waiting: see :meth:`wait_ready`)."""
        self.argv = self.command()
        self.workdir.mkdir(parents=True, exist_ok=True)
        try:
            self.ready_file.unlink()
        except FileNotFoundError:
            pass
        env = None if self.env is None else {**os.environ, **self.env}
        out = open(self.log_path, "wb") if self.log_path is not None else None
        try:
            self._t_launch = time.monotonic()
            self.proc = subprocess.Popen(
                self.argv, stdin=subprocess.DEVNULL,
                stdout=out if out is not None else (self._stdout if self._stdout is not None else subprocess.DEVNULL),
                stderr=subprocess.STDOUT if out is not None else (
                    self._stderr if self._stderr is not None else subprocess.DEVNULL),
                start_new_session=self.new_session, env=env)
        finally:
            if out is not None:
                out.close()

    def wait_ready(self, timeout: float = 20.0) -> dict:
        """Wait for the ready file of the launched mock, at most ``timeout`` s after its launch;
        returns its content (the ports it bound, its pid). Raises :class:`MockStartError` (after
        :meth:`stop` when it timed out)."""
        assert self.proc is not None, "launch() first"
        t_end = getattr(self, "_t_launch", time.monotonic()) + timeout
        while time.monotonic() < t_end:
            if self.proc.poll() is not None:
                raise MockStartError(f"the mock FCU exited with code {self.proc.returncode}: {self.tail()}", True)
            try:
                self.ready = json.loads(self.ready_file.read_text(encoding="utf-8"))
                return self.ready
            except (FileNotFoundError, json.JSONDecodeError):
                time.sleep(0.01)
        self.stop()
        raise MockStartError(f"the mock FCU did not get ready within {timeout:g} s: {self.tail()}", False)

    def start(self, timeout: float = 20.0) -> dict:
        """:meth:`launch` then :meth:`wait_ready`."""
        self.launch()
        return self.wait_ready(timeout)

    def tail(self, n: int = 3) -> str:
        """The last ``n`` lines of the mock's output (with ``log_name``), on one line."""
        if self.log_path is None:
            return "(output not kept)"
        try:
            lines = self.log_path.read_text(encoding="utf-8", errors="replace").strip().splitlines()
        except OSError:
            return "(no output)"
        return " | ".join(lines[-n:]) if lines else "(no output)"

    def terminate(self) -> None:
        """SIGTERM without waiting (the mock writes its statistics and exits meanwhile; then
        :meth:`stop`)."""
        p = self.proc
        if p is not None and p.poll() is None and not self._terminated:
            try:
                p.terminate()
                self._terminated = True
            except ProcessLookupError:
                pass

    def stop(self, timeout: float = 3.0) -> int | None:
        """SIGTERM (unless :meth:`terminate` sent it), then SIGKILL after ``timeout`` s; returns
        the exit code (idempotent)."""
        p = self.proc
        if p is None:
            return None
        if p.poll() is None:
            try:
                if not self._terminated:
                    p.terminate()
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout)
            except ProcessLookupError:
                pass
        return p.returncode
