"""One BLAS thread for the identification's small dense products (Linux; elsewhere a no-op).

The regressions of :mod:`offboard.ident.pbsid` multiply tall-and-thin matrices (40 x 10 000
at 250 Hz, p = 20): a few million flops each, which one core does in about 2 ms. OpenBLAS (numpy's
and scipy's wheels) splits such a product over every core it finds, and on a machine whose
cores are busy each thread waits for a time slice: measured on this project's 2-core machine
under load 28, ``Z @ Z.T`` of 40 x 7 000 took 367 ms with the default threads and 2.2 ms with
one (``OPENBLAS_NUM_THREADS=1``), and one ``identify_axis`` 29 s. The environment variable is
read when OpenBLAS loads, before ``offboard identify`` runs, so :func:`single_thread` sets the
count at run time through the libraries' own ``*openblas_set_num_threads*`` entry points (the
mechanism of threadpoolctl, which the project does not depend on), found among the shared
objects this process has mapped, and restores it on exit.
"""

from __future__ import annotations

import contextlib
import ctypes
import re
import sys

__all__ = ["single_thread", "set_single_thread", "thread_counts"]

_SETTERS = ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads", "openblas_set_num_threads64_",
            "openblas_set_num_threads")


def _openblas_libs() -> list:
    """(set, get) ctypes functions of every OpenBLAS this process has loaded (Linux /proc/self/maps)."""
    if not sys.platform.startswith("linux"):
        return []
    try:
        with open("/proc/self/maps") as f:
            paths = sorted(set(re.findall(r"(/\S*openblas\S*\.so[\w.]*)", f.read())))
    except OSError:
        return []
    out = []
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in _SETTERS:
            get = name.replace("set_num_threads", "get_num_threads")
            if hasattr(lib, name) and hasattr(lib, get):
                setter, getter = getattr(lib, name), getattr(lib, get)
                setter.argtypes, setter.restype = [ctypes.c_int], None
                getter.argtypes, getter.restype = [], ctypes.c_int
                out.append((setter, getter))
                break
    return out


def thread_counts() -> list[int]:
    """The thread count of every OpenBLAS this process has loaded (Linux; elsewhere [])."""
    out = []
    for _, getter in _openblas_libs():
        try:
            out.append(int(getter()))
        except Exception:  # noqa: BLE001 - a foreign library
            continue
    return out


def set_single_thread() -> list:
    """Every OpenBLAS this process has loaded by now on one thread, from now on (a worker
    process's setting: :func:`offboard.campaign.runner.worker_setup`); the ``(setter, previous
    count)`` of each, for :func:`single_thread` to restore."""
    before = []
    for setter, getter in _openblas_libs():
        try:
            before.append((setter, int(getter())))
            setter(1)
        except Exception:  # noqa: BLE001 - a foreign library: never fail the caller for it
            continue
    return before


@contextlib.contextmanager
def single_thread():
    """Run the body with every loaded OpenBLAS on one thread; the previous counts restored after."""
    # the OpenBLAS libraries loaded by now (numpy's; scipy's if scipy.linalg is: the identification
    # itself no longer imports it, models._zoh_continuous_eig)
    before = set_single_thread()
    try:
        yield
    finally:
        for setter, n in before:
            with contextlib.suppress(Exception):
                setter(max(1, n))
