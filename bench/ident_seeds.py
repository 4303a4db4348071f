"""Ground truth over seeds (issue 18): excitation flights on the mock, identified, against the known plant.

For each seed: the shipped ``flights/ident_<axis>.toml`` with its duration set (``--seconds``) and its
``seed`` keys (the excitation's and the mock's) set to the seed, flown by ``offboard fly --mock
--lockstep --mock-airframe AIRFRAME`` (the flight keeps its ANT-X airframe, as on a vehicle it does
not know), then ``offboard identify RUN --axes AXIS --out A.toml [extra]``; the DC gain and the slowest
pole of the written plant against the airframe's. The spread over the seeds is the figure
docs/identification.md ("The torque between two samples") quotes.

``python -m bench ident_seeds`` (roll on ``antx_other_plant.toml``, 20 s, seeds 1-5: about 40 s) or
``python -m bench.ident_seeds [--axis roll] [--seconds 20] [--airframe A.toml] [--seeds 1,2,3]
[--no-save] [-- IDENTIFY ARGS]``; the result goes to ``bench/results/ident_seeds.json``.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DESCRIPTION = "excitation flights on the mock over seeds, identified, DC gain and pole against the airframe's"
OTHER = ROOT / "offboard" / "vehicles" / "airframes" / "antx_other_plant.toml"


def _dc_pole(P) -> tuple[float, float]:
    dc = float((P.D - P.C @ np.linalg.solve(P.A, P.B))[0, 0])
    return dc, float(np.max(np.linalg.eigvals(P.A).real))


def run(axis: str = "roll", seconds: float = 20.0, airframe: str | Path = OTHER, seeds=(1, 2, 3, 4, 5),
        extra: list[str] | None = None) -> dict:
    from offboard.vehicles.airframe import load_airframe

    dc_t, pole_t = _dc_pole(load_airframe(airframe).plants.matrices(axis))
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    rows = []
    with tempfile.TemporaryDirectory(prefix="ident-seeds-") as tmp:
        d = Path(tmp)
        for s in seeds:
            text = (ROOT / "flights" / f"ident_{axis}.toml").read_text()
            text = re.sub(r"(?m)^duration = 40\.0", f"duration = {float(seconds)}", text)
            text = re.sub(r"(?m)^seed = 1\b", f"seed = {int(s)}", text)
            f = d / f"ident_{axis}_{s}.toml"
            f.write_text(text)
            p = subprocess.run([sys.executable, "-m", "offboard.cli", "fly", str(f), "--mock", "--lockstep",
                                "--mock-airframe", str(airframe), "--logs", str(d / "logs")],
                               cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
            if p.returncode:
                rows.append({"seed": s, "error": p.stderr.strip().splitlines()[-1:]})
                continue
            out = d / f"A{s}.toml"
            q = subprocess.run([sys.executable, "-m", "offboard.cli", "identify", p.stdout.strip().splitlines()[-1],
                                "--axes", axis, "--out", str(out)] + list(extra or []),
                               cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
            if q.returncode:
                rows.append({"seed": s, "error": q.stderr.strip().splitlines()[-1:]})
                continue
            dc, pole = _dc_pole(load_airframe(out).plants.matrices(axis))
            line = next(x for x in q.stdout.splitlines() if x.startswith(axis)).split()
            rows.append({"seed": s, "dc": dc, "pole": pole, "dc_err_pct": (dc / dc_t - 1) * 100,
                         "pole_err_pct": (pole / pole_t - 1) * 100, "delay_ms": float(line[3]),
                         "vaf_pct": float(line[-4])})
    ok = [r for r in rows if "error" not in r]
    e = np.array([[r["dc_err_pct"], r["pole_err_pct"]] for r in ok]) if ok else np.zeros((0, 2))
    return {"axis": axis, "seconds": seconds, "airframe": str(airframe), "identify_args": list(extra or []),
            "truth": {"dc": dc_t, "pole": pole_t}, "runs": rows,
            "dc_err_pct_range": [float(e[:, 0].min()), float(e[:, 0].max())] if ok else None,
            "pole_err_pct_range": [float(e[:, 1].min()), float(e[:, 1].max())] if ok else None,
            "max_abs_err_pct": float(np.abs(e).max()) if ok else None}


def main(argv=None) -> int:
    from bench import format_result, save_result

    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[:argv.index("--")] if "--" in argv else argv
    p = argparse.ArgumentParser(prog="python -m bench.ident_seeds", description=DESCRIPTION)
    p.add_argument("--axis", default="roll", choices=("roll", "pitch", "yaw"))
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--airframe", default=str(OTHER))
    p.add_argument("--seeds", default="1,2,3,4,5")
    p.add_argument("--no-save", action="store_true")
    args = p.parse_args(argv)
    result = run(args.axis, args.seconds, args.airframe, [int(s) for s in args.seeds.split(",")], extra)
    print(format_result("ident_seeds", result))
    if not args.no_save:
        print(f"saved {save_result('ident_seeds', result)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
