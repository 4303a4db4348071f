"""Benchmarks of the project: ``python -m bench [NAME ...]``.

Adding a benchmark: create ``bench/<name>.py`` with a function ``run() -> dict`` (JSON-serializable;
numbers in SI or with the unit in the key, e.g. ``median_us``) and, optionally, a module string
``DESCRIPTION``. Nothing else to register: every module of this package whose name does not start
with ``_`` is a benchmark. ``python -m bench`` runs them all, ``python -m bench NAME`` one,
``python -m bench --list`` lists them. Each result is printed as a table and saved to
``bench/results/<name>.json`` together with the machine it ran on.
"""

from __future__ import annotations

import importlib
import json
import math
import os
import pkgutil
import platform
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

__all__ = ["RESULTS_DIR", "discover", "run_benchmark", "save_result", "format_result", "environment"]

#: Where results are saved (``<name>.json``).
RESULTS_DIR = Path(__file__).resolve().parent / "results"


def discover() -> list[str]:
    """Names of the benchmark modules in this package (``bench/<name>.py``, sorted)."""
    return sorted(
        m.name
        for m in pkgutil.iter_modules(__path__)
        if not m.name.startswith("_") and not m.ispkg
    )


def run_benchmark(name: str) -> dict[str, Any]:
    """Import ``bench.<name>`` and return its ``run()`` result.

    Raises
    ------
    KeyError
        If there is no such benchmark.
    TypeError
        If the module has no ``run()`` or it does not return a dict.
    """
    if name not in discover():
        raise KeyError(f"no benchmark {name!r} (available: {', '.join(discover()) or 'none'})")
    module = importlib.import_module(f"{__name__}.{name}")
    run = getattr(module, "run", None)
    if not callable(run):
        raise TypeError(f"bench/{name}.py has no run() function")
    result = run()
    if not isinstance(result, dict):
        raise TypeError(f"bench/{name}.py: run() returned {type(result).__name__}, expected dict")
    return result


def environment() -> dict[str, Any]:
    """The machine and library versions a result was measured with."""
    import numpy

    try:
        load = os.getloadavg()[0]
    except OSError:
        load = math.nan
    return {
        "utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "python": platform.python_version(),
        "implementation": platform.python_implementation(),
        "numpy": numpy.__version__,
        "machine": platform.machine(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "loadavg_1min": load,
    }


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if hasattr(x, "item") and callable(x.item):  # numpy scalar
        return _jsonable(x.item())
    return x


def save_result(name: str, result: dict[str, Any], directory: Path | None = None) -> Path:
    """Write ``{"benchmark", "environment", "result"}`` to ``<directory>/<name>.json`` atomically."""
    d = Path(directory) if directory is not None else RESULTS_DIR
    d.mkdir(parents=True, exist_ok=True)
    path = d / f"{name}.json"
    tmp = path.with_suffix(".json.tmp")
    payload = {"benchmark": name, "environment": environment(), "result": _jsonable(result)}
    tmp.write_text(json.dumps(payload, indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    return path


def _flatten(prefix: str, x: Any, out: list[tuple[str, str]]) -> None:
    if isinstance(x, dict):
        for k, v in x.items():
            _flatten(f"{prefix}.{k}" if prefix else str(k), v, out)
    elif isinstance(x, (list, tuple)) and x and all(isinstance(v, dict) for v in x):
        for i, v in enumerate(x):
            _flatten(f"{prefix}[{i}]", v, out)
    elif isinstance(x, float):
        out.append((prefix, f"{x:.4g}"))
    else:
        out.append((prefix, str(x)))


def format_result(name: str, result: dict[str, Any]) -> str:
    """A two-column ``metric  value`` table of a (nested) result dict."""
    rows: list[tuple[str, str]] = []
    _flatten("", result, rows)
    width = max([len("metric")] + [len(k) for k, _ in rows])
    lines = [f"== {name}", f"{'metric'.ljust(width)}  value", f"{'-' * width}  -----"]
    lines += [f"{k.ljust(width)}  {v}" for k, v in rows]
    return "\n".join(lines)
