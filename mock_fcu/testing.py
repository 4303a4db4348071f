"""Start the mock FCU as a separate process on free ports, for the tests and benchmarks, by the one
mock launcher (:mod:`mock_fcu.launch`, which ``offboard fly --mock`` starts its mock by too).

    with running_mock("--speed", "2") as mock:
        conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{mock.api_port}")
        ...

The mock is started with ``--ready-file`` and the context waits until it is listening; on
exit (also on an exception) the process is terminated, then killed if it does not stop.
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

from mock_fcu.launch import MockLauncher, MockStartError
from offboard.link.linkurl import free_udp_port as _free_udp_port

__all__ = ["free_udp_port", "MockProcess", "running_mock", "start_mock"]


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that nothing is bound to right now: the project's one free-port
    policy, :func:`offboard.link.linkurl.free_udp_port` (a random draw, not the kernel's port 0, whose
    just-released port two mocks started together were often both given)."""
    return _free_udp_port("127.0.0.1")


@dataclass
class MockProcess:
    """A running mock: the process, its ports (from the ready file) and its stats file."""

    proc: subprocess.Popen
    api_port: int
    gcs_port: int
    api_local_port: int
    gcs_local_port: int
    stats_file: Path
    workdir: Path
    launcher: MockLauncher | None = None

    def stats(self) -> dict:
        """The statistics the mock wrote at exit (after :meth:`stop`)."""
        return json.loads(self.stats_file.read_text())

    def stop(self, timeout: float = 5.0) -> int:
        """SIGTERM, wait, SIGKILL if needed; returns the exit code."""
        if self.launcher is not None:
            return self.launcher.stop(timeout)
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout)
        return self.proc.returncode

    def wait(self, timeout: float) -> int:
        """Wait for a mock started with ``--duration`` to finish by itself."""
        return self.proc.wait(timeout)


def start_mock(*args: str, api_port: int | None = None, gcs_port: int | None = None,
               ready_timeout: float = 20.0, log_level: str = "WARNING",
               stderr=None) -> MockProcess:
    """Start ``python -m mock_fcu`` with free ports and wait until it listens, by the one mock
    launcher (:class:`mock_fcu.launch.MockLauncher`).

    Parameters
    ----------
    *args : str
        Extra command-line arguments (``--speed``, ``--param``, ...).
    api_port, gcs_port : int, optional
        Remote ports the links send to (default: free ports).
    ready_timeout : float
        Seconds to wait for the ready file.

    Raises
    ------
    RuntimeError
        The mock exited before listening.
    TimeoutError
        It did not get ready within ``ready_timeout`` s (it is stopped).
    """
    work = Path(tempfile.mkdtemp(prefix="mockfcu-"))
    # a killed test run (SIGKILL, a CI timeout) leaves no mock behind: --parent-pid, unless args
    # name their own; the mock flies its failsafe and exits --orphan-grace s later (a lockstep
    # mock with no client spun on for hours)
    launcher = MockLauncher(api_port or free_udp_port(), gcs_port or free_udp_port(), work,
                            ["--log-level", log_level, *args], parent_pid="--parent-pid" not in args,
                            stderr=stderr, env={"PYTHONUNBUFFERED": "1"})
    try:
        ports = launcher.start(ready_timeout)
    except MockStartError as exc:
        if exc.exited:
            raise RuntimeError(f"{exc}: {' '.join(launcher.argv)}") from None
        raise TimeoutError(str(exc)) from None
    assert launcher.proc is not None
    return MockProcess(launcher.proc, launcher.api_port, launcher.gcs_port, ports["api_local_port"],
                       ports["gcs_local_port"], launcher.stats_path, work, launcher)


@contextlib.contextmanager
def running_mock(*args: str, **kwargs):
    """Context manager around :func:`start_mock` that always stops the process."""
    mock = start_mock(*args, **kwargs)
    try:
        yield mock
    finally:
        mock.stop()
