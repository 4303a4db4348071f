"""One OpenBLAS thread by default for a command-line process (issue 16: no work the user did not
ask for). Standard library only.

numpy's and scipy's wheels bundle OpenBLAS, which starts a helper thread per core when it loads
and lets them spin for a while after each call. Every matrix this project's commands multiply is
small (3 x 3 to 12 x 12 in the laws, the plants and the synthesis; the identification's 40 x 10 000
regressions run on one thread anyway, :mod:`offboard.ident.blas`), so the helpers only cost: on the
2-core reference machine ``import numpy`` took 0.19-0.22 s of CPU with them and 0.09-0.10 s with
one thread (2026-12-22, quiet, 3 alternating runs); the mock FCU's start 0.27-0.33 s against
0.16-0.18 s. The mock and ``offboard fly`` start once per flight, the test suite several hundred
times, and a companion computer has no core to spare.

OpenBLAS reads ``OPENBLAS_NUM_THREADS`` once, when it loads, so :func:`default_one_thread` must
run before anything imports numpy: the ``offboard`` command and ``python -m mock_fcu`` call it
first thing, and the processes they start (``offboard fly --mock``'s mock FCU) inherit it. A
value the user set is kept (``OPENBLAS_NUM_THREADS=4 offboard tune ...``).
"""

from __future__ import annotations

import os
import sys

__all__ = ["default_one_thread", "VARIABLE"]

#: the environment variable OpenBLAS reads at load
VARIABLE = "OPENBLAS_NUM_THREADS"


def default_one_thread() -> bool:
    """Set ``OPENBLAS_NUM_THREADS=1`` in this process's environment unless it is set.

    Only for a process's own entry point, never from a library call (it changes the process's
    environment). Returns True if it set the variable before numpy was loaded (so it takes
    effect here too), False if the user's value was kept or numpy was already loaded (then it
    takes effect only in the processes started from here).
    """
    if VARIABLE in os.environ:
        return False
    os.environ[VARIABLE] = "1"
    return "numpy" not in sys.modules
