"""Build PX4 Flight Review's pages for ULogs, headless, with Flight Review's own code, and print
what they draw as JSON (one object per file): the ``viewers`` test tier's driver
(tests/test_viewers.py), run by the Python that has Flight Review's requirements.

    FLIGHT_REVIEW_PYTHON FLIGHT_REVIEW_DIR/... python flight_review_page.py FLIGHT_REVIEW_DIR A.ulg [B.ulg ...]

Flight Review (github.com/PX4/flight_review) is a bokeh server app: ``app/plot_app/main.py`` loads
the log (``helper.load_ulog_file``), wraps it (``pyulog.px4.PX4ULog``) and builds the plot page
(``configured_plots.generate_plots``) and the PID-analysis page
(``pid_analysis_plots.get_pid_analysis_plots``). This script calls those same functions with no
browser: the only stand-in is the request's headers (``curdoc().session_context``, read for the
User-Agent), which a headless document does not have.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import sys
import types


def _describe(plots) -> list[dict]:
    out = []
    for p in plots:
        title = getattr(getattr(p, "title", None), "text", None)
        n = sum(1 for r in (getattr(p, "renderers", None) or [])
                if getattr(getattr(r, "data_source", None), "data", None))
        out.append({"kind": type(p).__name__, "title": title, "renderers": n})
    return out


def main(argv: list[str]) -> int:
    root = os.path.abspath(argv[0])
    sys.path.insert(0, os.path.join(root, "app", "plot_app"))
    os.chdir(os.path.join(root, "app"))
    import configured_plots
    from bokeh.io import curdoc
    from configured_plots import generate_plots
    from db_entry import DBData
    from helper import load_ulog_file
    from pid_analysis_plots import get_pid_analysis_plots
    from pyulog.px4 import PX4ULog

    doc = curdoc()

    class _Doc:  # a request with no headers: what a headless document lacks
        session_context = types.SimpleNamespace(request=types.SimpleNamespace(headers={}))

        def __getattr__(self, k):
            return getattr(doc, k)

    configured_plots.curdoc = lambda: _Doc()
    for f in argv[1:]:
        ulog = load_ulog_file(f)
        px4 = PX4ULog(ulog)
        px4.add_roll_pitch_yaw()
        printed = io.StringIO()
        with contextlib.redirect_stdout(printed):
            plots = generate_plots(ulog, px4, DBData(), None, "3d", "pid")
            pid = get_pid_analysis_plots(ulog, px4, DBData(), "main")
        print(json.dumps({"file": f, "mav_type": px4.get_mav_type(),
                          "topics": sorted({d.name for d in ulog.data_list}),
                          "logged_messages": len(ulog.logged_messages),
                          "plots": _describe(plots), "pid_analysis": _describe(pid),
                          "printed": [x for x in printed.getvalue().splitlines() if x.strip()]}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
