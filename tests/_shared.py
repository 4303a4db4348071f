"""Helpers shared by the test modules (pytest puts this folder on ``sys.path``)."""

from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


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
