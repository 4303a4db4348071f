"""The ``px4`` test tier: tests against genuine PX4 SITL (SIH), skipped without a PX4 build.

A px4-tier test runs only when the environment variable ``PX4_SITL_DIR`` names a PX4 SITL
build (``PX4-Autopilot/build/px4_sitl_default``: ``bin/px4`` and ``etc/init.d-posix/rcS``);
otherwise it is skipped with :data:`SKIP_REASON` (CI has no PX4, and the suite stays green)::

    from _px4 import px4_tier, px4_dir, px4_instance, start_px4

    @px4_tier
    def test_something(px4_dir, px4_instance, tmp_path):
        with start_px4(px4_dir, px4_instance, tmp_path) as px4:
            ...  # px4.url (udpin://0.0.0.0:14540+N), px4.gcs_port, px4.target_system

    PX4_SITL_DIR=/path/to/build/px4_sitl_default .venv/bin/python -m pytest -q -m px4 tests/

``PX4_SITL_INSTANCE`` (default 0) is the first PX4 instance number the tests may use (ports
14540+N, 14550+N, 18570+N, 14580+N): engineers and CI jobs running side by side each take
their own. A test that needs more than one instance uses ``px4_instance + k``. Each PX4 takes
most of a core: a test runs one at a time and always stops it (the fixture, a ``with``).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

SKIP_REASON = "PX4_SITL_DIR not set (the px4 tier needs a PX4 SITL build: build/px4_sitl_default)"


def px4_build_dir() -> Path | None:
    """The PX4 SITL build named by ``PX4_SITL_DIR``, or None (unset or not a build)."""
    d = os.environ.get("PX4_SITL_DIR", "").strip()
    if not d:
        return None
    p = Path(d).expanduser().resolve()
    if (p / "bin" / "px4").is_file() and (p / "etc" / "init.d-posix" / "rcS").is_file():
        return p
    return None


#: skip unless ``PX4_SITL_DIR`` names a build
requires_px4 = pytest.mark.skipif(px4_build_dir() is None, reason=SKIP_REASON)


def px4_tier(f):
    """Decorator: the ``px4`` marker (``-m px4`` selects these, ``-m "not px4"`` leaves them) and
    the skip without a build."""
    return pytest.mark.px4(requires_px4(f))


@pytest.fixture
def px4_dir() -> Path:
    """The PX4 SITL build (skips the test without one)."""
    d = px4_build_dir()
    if d is None:
        pytest.skip(SKIP_REASON)
    return d


@pytest.fixture
def px4_instance() -> int:
    """The first PX4 instance number this test run may use (``PX4_SITL_INSTANCE``, default 0)."""
    try:
        n = int(os.environ.get("PX4_SITL_INSTANCE", "0"))
    except ValueError:
        pytest.fail("PX4_SITL_INSTANCE must be an integer 0-99")
    assert 0 <= n <= 96, "PX4_SITL_INSTANCE must leave room for 3 instances (0-96)"
    return n


def start_px4(build_dir, instance: int, folder: Path, params: dict | None = None, speed: float = 1.0,
              airframe=None, timeout: float = 60.0, estimator: str = "mocap"):
    """A started :class:`offboard.sitl.px4.PX4SITL` (a context manager: stops it on exit), set
    up as ``offboard fly --px4-sitl`` sets it for ``airframe`` (default: the ANT-X), with
    ``params`` on top; its console is copied to ``folder/px4_console.log`` at stop.

    ``timeout``: seconds for the first HEARTBEAT (wide: a loaded 2-core machine). ``estimator``:
    ``"mocap"`` (as ``offboard fly --px4-sitl``: the motion-capture relay, PX4's altitude 0 at the
    floor) or ``"gps"`` (SIH's default sensors, home at SIH's 489.4 m AMSL)."""
    from offboard.sitl.px4 import PX4SITL, rate_params, sih_params
    from offboard.vehicles.airframe import load_airframe

    af = airframe if airframe is not None else load_airframe()
    p, _ = sih_params(af)
    p.update(rate_params(af))
    p.update(params or {})
    px4 = PX4SITL(build_dir, instance=instance, speed=speed, params=p,
                  console_path=Path(folder) / "px4_console.log", estimator=estimator)
    px4.start(timeout=timeout, ready_timeout=30.0)
    return px4
