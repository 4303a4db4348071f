"""Helpers shared by the test modules (pytest puts this folder on ``sys.path``)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


class FakeClock:
    """A clock for code that takes one (``FlightLog(clock=...)``): returns ``now``, set by the test."""

    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def shipped_flight(name: str, folder: Path, new_name: str | None = None) -> Path:
    """A copy of ``flights/<name>.toml`` in ``folder`` whose stale-telemetry timeout is 1 s
    instead of 0.25 s, optionally renamed (``flight.name`` and the file) to ``new_name``.

    Test flights run side by side, in lockstep or real time, on a shared 2-core machine: a
    client starved of the CPU for a quarter of a second would (rightly) abort. Nothing else of
    the file changes.
    """
    text = (REPO / "flights" / f"{name}.toml").read_text(encoding="utf-8")
    assert "telemetry_timeout = 0.25" in text
    text = text.replace("telemetry_timeout = 0.25", "telemetry_timeout = 1.0")
    if new_name is not None:
        assert f'name = "{name}"' in text
        text = text.replace(f'name = "{name}"', f'name = "{new_name}"')
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{new_name or name}.toml"
    path.write_text(text, encoding="utf-8")
    return path


#: A hover at 1 m for ``duration`` seconds with the thesis's hierarchical gains (Table 6.3 K_r);
#: ``.format(name=..., duration=...)``. The stale-telemetry timeout is 1 s, as in
#: :func:`shipped_flight`, for a shared machine.
HOVER_FLIGHT = """[flight]
name = "{name}"
duration = {duration}
settle_time = 0.5
[control]
law = "hierarchical"
[control.command_filter]
omega_n = 30.0
[control.hierarchical]
K_r = [3.0, 3.1, 17.0]
[trajectory]
kind = "hover"
start = [0.0, 0.0, -1.0]
[safety]
telemetry_timeout = 1.0
"""


def hover_flight(folder: Path, name: str, duration: float = 30.0) -> Path:
    """Write :data:`HOVER_FLIGHT` as ``folder/<name>.toml`` and return its path."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}.toml"
    path.write_text(HOVER_FLIGHT.format(name=name, duration=float(duration)), encoding="utf-8")
    return path


def fly_mock_args(*extra: str) -> list[str]:
    """What ``offboard fly --mock`` gives the mock (offboard/commands/fly.py: the default ANT-X
    airframe, 100 % saturation, the ANT-X integrator, seed 1, Land on offboard loss), real time;
    ``extra`` is appended (e.g. ``"--lockstep"``)."""
    from offboard.vehicles.airframe import default_airframe_path

    return ["--speed", "1.0", "--saturation", "1.0", "--seed", "1", "--airframe", str(default_airframe_path()),
            "--integrator", "antx", "--param", "COM_OBL_RC_ACT=4", *extra]


#: ``offboard fly`` as a child process with this interpreter (no console script needed): ``python -m
#: offboard``, the command as a user runs it (its process ends without the interpreter's teardown:
#: :func:`offboard.runtime.process_exit.leave`, issue 16)
OFFBOARD = [sys.executable, "-m", "offboard"]


def fly_both_laws(flight: Path, logs: Path, timeout: float = 240.0) -> dict:
    """``offboard fly FLIGHT --mock --lockstep`` with each law at once (each its own mock);
    returns {law: run folder}; a flight that fails fails the test with its output."""
    procs = {}
    for law in ("hierarchical", "geodesic"):
        cmd = [*OFFBOARD, "fly", str(flight), "--mock", "--lockstep", "--law", law, "--logs", str(logs / law)]
        procs[law] = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    runs = {}
    try:
        for law, p in procs.items():
            out, err = p.communicate(timeout=timeout)
            assert p.returncode == 0, f"{law}: exit {p.returncode}\n{out[-2000:]}\n{err[-2000:]}"
            runs[law] = Path(out.strip().splitlines()[-1])
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
    return runs
