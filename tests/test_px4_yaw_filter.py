"""``px4`` tier: ``offboard fly flights/yaw30.toml --px4-sitl DIR`` switches PX4's yaw torque
low-pass off for the ANT-X (docs/px4_sitl.md items 14, 28).

PX4's ``MulticopterRateControl`` low-passes the yaw torque at ``MC_YAW_TQ_CUTOFF`` (default
2 Hz). The ANT-X airframe sets it to 0 in its ``[params]`` (the Table 6.2 yaw loop is tuned
without such a filter) and the launcher pushes it with the other rate-loop parameters
(``offboard.sitl.px4.rate_params``). Read back from ``meta.json``'s parameters and from PX4's
own console (``MC_YAW_TQ_CUTOFF: curr: 2.0000 -> new: 0.0000``); the hierarchical yaw30
overshoot is then below 10 % (with PX4's 2 Hz: 13.9 % on the ANT-X mapping, 16.8-21.4 % on the
rigid-body comparison; without: 0.2-6.2 %). One PX4 at a time, instance ``PX4_SITL_INSTANCE``.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from _px4 import px4_dir, px4_instance, px4_tier  # noqa: F401 (fixtures)
from _shared import REPO, shipped_flight

OFFBOARD = [sys.executable, "-m", "offboard"]


@px4_tier
def test_yaw30_on_px4_sitl_flies_with_the_yaw_torque_filter_off(px4_dir, px4_instance, tmp_path):
    flight = shipped_flight("yaw30", tmp_path)
    r = subprocess.run([*OFFBOARD, "fly", str(flight), "--px4-sitl", str(px4_dir), "--px4-instance",
                        str(px4_instance), "--logs", str(tmp_path / "logs")], cwd=REPO, capture_output=True,
                       text=True, timeout=400)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    run = Path(r.stdout.strip().splitlines()[-1])
    meta = json.loads((run / "meta.json").read_text())
    assert meta["vehicle"]["vehicle"] == "PX4 SITL (SIH)" and meta["vehicle"]["instance"] == px4_instance
    assert meta["vehicle"]["params"]["MC_YAW_TQ_CUTOFF"] == 0.0
    console = (run / "px4_console.log").read_text()
    assert "MC_YAW_TQ_CUTOFF: curr: 2.0000 -> new: 0.0000" in console, console[-2000:]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["flight"]["law"] == "hierarchical"
    print(f"\nPX4 SITL yaw30 hierarchical, MC_YAW_TQ_CUTOFF 0: overshoot {summary['yaw_overshoot_pct']:.2f} %")
    assert summary["yaw_overshoot_pct"] < 10.0
