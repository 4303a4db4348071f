"""``offboard report``: the thesis's chapters 5 and 6 against runs of the shipped code.

:func:`generate` runs everything it reports (in parallel, through :mod:`offboard.analysis.compare`):

- ``offboard sim flights/rigidbody_spinup.toml`` (chapter 5: indices and figures);
- ``offboard tune tuning/antx.toml`` (Tables 6.2-6.4: gains of the default airframe);
- ``offboard fly FLIGHT --mock --lockstep`` for each flight of :func:`plan` (Tables 6.5-6.8,
  section 6.3, the mechanism runs, the same comparisons with PX4's integrator);

then checks the direction of each comparison the thesis makes (:data:`CHECKS`, pass/fail from
the numbers), flies a second batch where a direction fails (runs that isolate the cause) and
writes ``results.md``, ``results.json`` beside it and the figures in ``figures/results/``.

Every number of a "here" column is read from a file a run wrote (``summary.json`` of a run
folder, ``indices.json`` of the simulation, the gains file of the tuning); ``results.json``
records, for each table cell, the file and the key it comes from and the format it was
printed with, and for each run its folder and command. The thesis's numbers (and those of the
reference simulation of DESIGN.md) are typed in below, each with its table or equation.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import offboard
from offboard.analysis import compare as cmp
from offboard.files.userfile import UserFileError, read_toml

__all__ = [
    "ROOT",
    "THESIS_GAINS",
    "THESIS_T65",
    "THESIS_T66",
    "THESIS_T67",
    "THESIS_T68",
    "THESIS_E68",
    "THESIS_E69",
    "REFERENCE_SIM",
    "ReportError",
    "Planned",
    "CheckDef",
    "Cell",
    "Check",
    "plan",
    "checks_for",
    "generate",
]

#: The repository (flights/, tuning/, docs/).
ROOT = Path(offboard.__file__).resolve().parents[1]

# ----------------------------------------------------------------------------- the thesis's numbers
#: Table 6.2 (inner PID; "T_f" is the derivative filter coefficient N, DESIGN.md), Table 6.3
#: (K_bar) and Table 6.4 (K_r).
THESIS_GAINS = {
    "roll": {"Kp": 0.046, "Ki": 0.038, "Kd": 1e-3, "N": 108.76, "K_bar": 10.0, "K_r": 3.0},
    "pitch": {"Kp": 0.046, "Ki": 0.024, "Kd": 1e-3, "N": 104.67, "K_bar": 10.0, "K_r": 3.0},
    "yaw": {"Kp": 0.077, "Ki": 0.32, "Kd": 1.5e-3, "N": 99.82, "K_bar": 3.0, "K_r": 17.0},
}
#: Table 6.5, mean position error (cm), (feedforward, Omega rad/s) -> value.
THESIS_T65 = {(True, 1.5): 0.83, (True, 2.5): 3.61, (False, 1.5): 1.70, (False, 2.5): 9.1}
#: Table 6.6, RMS position error (cm).
THESIS_T66 = {(True, 1.5): 2.90, (True, 2.5): 5.83, (False, 1.5): 2.90, (False, 2.5): 12.26}
#: Table 6.7, yaw overshoot (%), (law, step deg) -> value.
THESIS_T67 = {("hierarchical", 30): 22.92, ("hierarchical", 120): 32.64,
              ("geodesic", 30): 4.64, ("geodesic", 120): 5.57}
#: Table 6.8, max |x_NED| (cm).
THESIS_T68 = {("hierarchical", 30): 14.9, ("hierarchical", 120): 15.3,
              ("geodesic", 30): 14.4, ("geodesic", 120): 8.65}
#: Eq. (6.8), experiment at 2 rad/s, RMS position error (printed "m", read as cm).
THESIS_E68 = {True: 7.07, False: 19.26}
#: Eq. (6.9), experiment at 2.5 rad/s, RMS position error (cm).
THESIS_E69 = {True: 6.52, False: 9.76}
#: DESIGN.md, "What a reference simulation of chapter 6 showed": (flight, law) ->
#: (yaw overshoot %, max |x| cm).
REFERENCE_SIM = {
    ("yaw30", "hierarchical"): (18.3, 9.4), ("yaw30", "geodesic"): (1.8, 3.7),
    ("yaw120", "hierarchical"): (27.5, 14.4), ("yaw120", "geodesic"): (8.5, 8.2),
    ("yaw90_sat70", "hierarchical"): (23.6, 3.4), ("yaw90_sat70", "geodesic"): (18.7, 11.2),
    ("yaw135", "hierarchical"): (23.0, 12.2), ("yaw135", "geodesic"): (6.1, 15.8),
}

#: Chapter 5 figures copied into the report (from ``offboard sim``'s output).
CH5_FIGURES = ("fig5_02_att_err", "fig5_04_tau_inf", "fig5_05_k_theta", "fig5_08_e_theta_variable_k",
               "fig5_13_att_err_geodesic_vs_hierarchical", "fig5_15_tau_inf_geodesic_vs_hierarchical")

LAWS = ("hierarchical", "geodesic")

#: Runs flown again (key -> extra flights ``key_rep``, ``key_rep2``, ...): the run-to-run spread.
REPEATS = {"yaw30_hier": 1, "yaw90_sat70_hier": 2, "yaw90_sat70_geo": 1, "c25_ff_wn20": 2}

#: Smallest difference that decides a direction, per summary metric (below it: "equal"): the
#: printed resolution of the thesis's tables, one 250 Hz control period for times.
RESOLUTION = {"yaw_overshoot_pct": 0.1, "max_abs_x_cm": 0.1, "pos_err_mean_cm": 0.05, "pos_err_rms_cm": 0.05,
              "rotor_saturation_time_s": 0.004, "max_rotors_saturated": 0.5, "t_05": 0.005, "tau_peak": 0.005,
              "att_final": 0.0, "att_peak_step": 5e-5}


def _rep_keys(base: str) -> list[str]:
    return [f"{base}_rep" + ("" if i == 1 else str(i)) for i in range(1, REPEATS.get(base, 0) + 1)]
_SHORT = {"hierarchical": "hier", "geodesic": "geo"}


class ReportError(ValueError):
    """The report cannot be made (missing repository files, unusable output folder)."""


# ----------------------------------------------------------------------------- the plan
@dataclass(frozen=True)
class Planned:
    """A flight of the report: a :class:`offboard.analysis.compare.RunSpec` with a stable key."""

    key: str
    flight: str                      # path relative to ROOT
    label: str
    law: str | None = None
    feedforward: bool | None = None
    integrator: str | None = None
    sets: tuple[tuple[str, Any], ...] = ()
    gains: str | None = None

    def spec(self) -> cmp.RunSpec:
        return cmp.RunSpec(key=self.key, flight=ROOT / self.flight, label=self.label, law=self.law,
                           feedforward=self.feedforward, integrator=self.integrator, gains=self.gains,
                           sets=self.sets, group=self.key)


_STEPS = {"yaw30": "flights/yaw30.toml", "yaw120": "flights/yaw120.toml",
          "yaw90_sat70": "flights/yaw90_sat70.toml", "yaw135": "flights/yaw135.toml"}
_QUICK_STEP_SETS = (("flight.duration", 4.0), ("flight.settle_time", 1.0))
_QUICK_CIRCLE_SETS = (("flight.duration", 6.0), ("flight.settle_time", 1.0), ("trajectory.circle.spinup", 2.0))
_WN20 = (("control.command_filter.omega_n", 20.0),)


def _laws(name: str, flight: str, integrator: str | None = None, sets=(), prefix: str = "") -> list[Planned]:
    tag = f" ({integrator})" if integrator else ""
    return [Planned(f"{prefix}{name}_{_SHORT[law]}", flight, law + tag, law=law, integrator=integrator, sets=sets)
            for law in LAWS]


def plan(quick: bool = False) -> list[Planned]:
    """The flights of the first batch.

    Full: Tables 6.5-6.6 (circles 1.5 and 2.5 rad/s with and without feedforward, command
    filter 20 rad/s as section 6.2.2 states), Tables 6.7-6.8 (yaw30, yaw120, both laws),
    section 6.3.3 (yaw90_sat70, yaw135, both laws), section 6.3.2 (circles 2 and 2.5 rad/s,
    filter 20 and 30 rad/s, (6.8)-(6.9)), the mechanism runs (hierarchical without
    feedforward), the step flights and the 2.5 rad/s pair again with PX4's integrator, and a
    repeat of yaw30 (repeatability). Quick: yaw30 both laws (4 s) and the 2.5 rad/s pair (6 s).
    """
    if quick:
        return (_laws("yaw30", _STEPS["yaw30"], sets=_QUICK_STEP_SETS)
                + [Planned("c25_ff_wn20", "flights/circle_2p5.toml", "feedforward on", sets=_QUICK_CIRCLE_SETS + _WN20),
                   Planned("c25_noff_wn20", "flights/circle_2p5_noff.toml", "feedforward off",
                           sets=_QUICK_CIRCLE_SETS + _WN20)])
    p: list[Planned] = []
    # 6.2.3, Tables 6.5-6.6 (omega_n = 20 rad/s, section 6.2.2)
    p += [Planned("c15_ff", "flights/circle_1p5.toml", "feedforward on"),
          Planned("c15_noff", "flights/circle_1p5_noff.toml", "feedforward off"),
          Planned("c25_ff_wn20", "flights/circle_2p5.toml", "feedforward on", sets=_WN20),
          Planned("c25_noff_wn20", "flights/circle_2p5_noff.toml", "feedforward off", sets=_WN20)]
    # 6.2.4 and 6.3.3, both laws
    for name, f in _STEPS.items():
        p += _laws(name, f)
    # 6.3.2, (6.8)-(6.9)
    p += [Planned("c20_ff", "flights/circle_2p0.toml", "feedforward on"),
          Planned("c20_noff", "flights/circle_2p0_noff.toml", "feedforward off"),
          Planned("c25_ff", "flights/circle_2p5.toml", "feedforward on"),
          Planned("c25_noff", "flights/circle_2p5_noff.toml", "feedforward off")]
    # the mechanism: the hierarchical law without its feedforward pulse
    for name in ("yaw30", "yaw120", "yaw135"):
        p.append(Planned(f"{name}_hier_noff", _STEPS[name], "hierarchical, feedforward off", law="hierarchical",
                         feedforward=False))
    # PX4's rate-integrator anti-windup
    for name, f in _STEPS.items():
        p += _laws(name, f, integrator="px4", prefix="px4_")
    p += [Planned("px4_c25_ff_wn20", "flights/circle_2p5.toml", "feedforward on (px4)", integrator="px4", sets=_WN20),
          Planned("px4_c25_noff_wn20", "flights/circle_2p5_noff.toml", "feedforward off (px4)", integrator="px4",
                  sets=_WN20)]
    # the saturation at 70 %: the same flight without its yaw step (section 6.3.3)
    p += _noyaw("yaw90_sat70")
    # repeatability: the run-to-run spread the margins of the checks are compared with
    for base in REPEATS:
        orig = next(q for q in p if q.key == base)
        for i, key in enumerate(_rep_keys(base), start=1):
            p.append(Planned(key, orig.flight, orig.label + f" (repeat {i})", law=orig.law,
                             feedforward=orig.feedforward, integrator=orig.integrator, sets=orig.sets))
    return p


def _noyaw(name: str) -> list[Planned]:
    """Both laws on ``name`` with the yaw step removed (isolates the translation's share)."""
    return [Planned(f"{name}_noyaw_{_SHORT[law]}", _STEPS[name], f"{law}, no yaw step", law=law,
                    sets=(("trajectory.steps[0].yaw_deg", 0.0),)) for law in LAWS]


def _torque_runs(gains: Path) -> list[Planned]:
    """yaw120 in torque mode (the inner PID (2.36) runs in offboard), Table 6.2 and tuned gains."""
    tq = (("control.setpoint_mode", "torque"),)
    out = []
    for law in LAWS:
        out.append(Planned(f"tq_yaw120_{_SHORT[law]}_t62", _STEPS["yaw120"], f"{law}, Table 6.2", law=law, sets=tq))
        out.append(Planned(f"tq_yaw120_{_SHORT[law]}_tuned", _STEPS["yaw120"], f"{law}, tuned", law=law, sets=tq,
                           gains=str(gains)))
    return out


# ----------------------------------------------------------------------------- checks
@dataclass(frozen=True)
class CheckDef:
    """A direction the thesis reports: ``a < b``.

    ``a`` and ``b`` are (source, name, key): ``("run", run key, summary key)`` or
    ``("ch5", variant, index key)``. ``investigate`` names the isolating runs flown when the
    direction fails (``"noyaw:<flight>"``).
    """

    id: str
    group: str
    claim: str
    thesis: str
    a: tuple[str, str, str]
    b: tuple[str, str, str]
    fmt: str
    investigate: str | None = None
    primary: bool = False


def _run(key: str, metric: str) -> tuple[str, str, str]:
    return ("run", key, metric)


_OS, _X, _RMS, _MEAN, _SAT = ("yaw_overshoot_pct", "max_abs_x_cm", "pos_err_rms_cm", "pos_err_mean_cm",
                              "rotor_saturation_time_s")


def checks_for(integrator: str = "antx") -> list[CheckDef]:
    """The comparisons of chapter 6 (``antx``: the shipped flights; ``px4``: the same with
    PX4's integrator, run keys prefixed ``px4_``)."""
    p = "" if integrator == "antx" else "px4_"
    c = "P" if p else "C"
    t = [
        CheckDef(f"{c}1", "6.2.4", "yaw overshoot % (6.6), 30 deg: geodesic < hierarchical",
                 "Table 6.7: 4.64 / 22.92", _run(f"{p}yaw30_geo", _OS), _run(f"{p}yaw30_hier", _OS), "%.2f",
                 primary=True),
        CheckDef(f"{c}2", "6.2.4", "yaw overshoot %, 120 deg: geodesic < hierarchical",
                 "Table 6.7: 5.57 / 32.64", _run(f"{p}yaw120_geo", _OS), _run(f"{p}yaw120_hier", _OS), "%.2f",
                 primary=True),
        CheckDef(f"{c}3", "6.3.3", "yaw overshoot %, 135 deg / 100 %: geodesic < hierarchical",
                 "Fig. 6.59 (no number)", _run(f"{p}yaw135_geo", _OS), _run(f"{p}yaw135_hier", _OS), "%.2f",
                 primary=True),
        CheckDef(f"{c}4", "6.2.4", "max \\|x_NED\\| cm (6.7), 120 deg: geodesic < hierarchical",
                 "Table 6.8: 8.65 / 15.3", _run(f"{p}yaw120_geo", _X), _run(f"{p}yaw120_hier", _X), "%.2f",
                 investigate="noyaw:yaw120", primary=True),
        CheckDef(f"{c}5", "6.2.3", "RMS position error cm (6.2), 2.5 rad/s: feedforward < no feedforward",
                 "Table 6.6: 5.83 / 12.26", _run(f"{p}c25_ff_wn20", _RMS), _run(f"{p}c25_noff_wn20", _RMS), "%.2f",
                 primary=True),
        CheckDef(f"{c}6", "6.2.4", "rotor saturation time s, 30 deg: geodesic < hierarchical",
                 "6.2.4 text: about equal, more rotors with hierarchical", _run(f"{p}yaw30_geo", _SAT),
                 _run(f"{p}yaw30_hier", _SAT), "%.3f", investigate="noyaw:yaw30", primary=True),
        CheckDef(f"{c}7", "6.2.4", "rotor saturation time s, 120 deg: geodesic < hierarchical",
                 "6.2.4 text: longer with hierarchical", _run(f"{p}yaw120_geo", _SAT), _run(f"{p}yaw120_hier", _SAT),
                 "%.3f", investigate="noyaw:yaw120", primary=True),
        CheckDef(f"{c}8", "6.3.3", "max \\|x_NED\\| cm, 90 deg / 70 %: hierarchical < geodesic (the reverse)",
                 "6.3.3 text: x benefit lost; reference sim. 3.4 / 11.2", _run(f"{p}yaw90_sat70_hier", _X),
                 _run(f"{p}yaw90_sat70_geo", _X), "%.2f", investigate="noyaw:yaw90_sat70", primary=True),
        CheckDef(f"{c}9", "6.2.4", "max \\|x_NED\\| cm, 30 deg: geodesic < hierarchical",
                 "Table 6.8: 14.4 / 14.9", _run(f"{p}yaw30_geo", _X), _run(f"{p}yaw30_hier", _X), "%.2f",
                 investigate="noyaw:yaw30"),
        CheckDef(f"{c}10", "6.3.3", "yaw overshoot %, 90 deg / 70 %: geodesic < hierarchical",
                 "Fig. 6.56 (no number); reference sim. 18.7 / 23.6", _run(f"{p}yaw90_sat70_geo", _OS),
                 _run(f"{p}yaw90_sat70_hier", _OS), "%.2f"),
        CheckDef(f"{c}11", "6.3.3", "rotor saturation time s, 90 deg / 70 %: geodesic < hierarchical",
                 "6.3.3 text: geodesic saturated for less time", _run(f"{p}yaw90_sat70_geo", _SAT),
                 _run(f"{p}yaw90_sat70_hier", _SAT), "%.3f", investigate="noyaw:yaw90_sat70"),
        CheckDef(f"{c}12", "6.3.3", "rotor saturation time s, 135 deg / 100 %: geodesic < hierarchical",
                 "6.3.3 text: geodesic not saturated, hierarchical saturated", _run(f"{p}yaw135_geo", _SAT),
                 _run(f"{p}yaw135_hier", _SAT), "%.3f", investigate="noyaw:yaw135"),
    ]
    if p:
        return t
    t += [
        CheckDef("C13", "6.2.3", "mean position error cm (6.2), 1.5 rad/s: feedforward < no feedforward",
                 "Table 6.5: 0.83 / 1.70", _run("c15_ff", _MEAN), _run("c15_noff", _MEAN), "%.2f"),
        CheckDef("C14", "6.2.3", "mean position error cm, 2.5 rad/s: feedforward < no feedforward",
                 "Table 6.5: 3.61 / 9.1", _run("c25_ff_wn20", _MEAN), _run("c25_noff_wn20", _MEAN), "%.2f"),
        CheckDef("C15", "6.2.3", "mean position error cm, feedforward on: 1.5 rad/s < 2.5 rad/s",
                 "Table 6.5: 0.83 / 3.61", _run("c15_ff", _MEAN), _run("c25_ff_wn20", _MEAN), "%.2f"),
        CheckDef("C16", "6.3.2", "RMS position error cm, 2 rad/s, filter 20 rad/s: feedforward < no feedforward",
                 "(6.8): 7.07 / 19.26", _run("c20_ff", _RMS), _run("c20_noff", _RMS), "%.2f"),
        CheckDef("C17", "6.3.2", "RMS position error cm, 2.5 rad/s, filter 30 rad/s: feedforward < no feedforward",
                 "(6.9): 6.52 / 9.76", _run("c25_ff", _RMS), _run("c25_noff", _RMS), "%.2f"),
    ]
    return t


def _ch5(variant: str, key: str) -> tuple[str, str, str]:
    return ("ch5", variant, key)


#: The claims of chapter 5 that the indices decide.
CH5_CHECKS = (
    CheckDef("K1", "5.2", "time to att_err < 0.05 s: feedback linearizing < proposed", "5.2: FL fastest",
             _ch5("feedback_linearizing", "t_05"), _ch5("proposed", "t_05"), "%.2f"),
    CheckDef("K2", "5.2", "time to att_err < 0.05 s: feedback linearizing < saturated", "5.2: FL fastest",
             _ch5("feedback_linearizing", "t_05"), _ch5("saturated", "t_05"), "%.2f"),
    CheckDef("K3", "5.2", "time to att_err < 0.05 s: proposed < saturated", "5.2: saturated slowest",
             _ch5("proposed", "t_05"), _ch5("saturated", "t_05"), "%.2f"),
    CheckDef("K4", "5.2", "peak torque N m: proposed < feedback linearizing", "5.2: FL highest peak",
             _ch5("proposed", "tau_peak"), _ch5("feedback_linearizing", "tau_peak"), "%.2f"),
    CheckDef("K5", "5.2", "final att_err: proposed < PD-like", "5.2: PD-like does not reject the disturbance",
             _ch5("proposed", "att_final"), _ch5("pd_like", "att_final"), "%.2e"),
    CheckDef("K6", "5.3", "time to att_err < 0.05 s: geodesic < hierarchical (proposed)",
             "5.3: geodesic reacts faster", _ch5("geodesic", "t_05"), _ch5("proposed", "t_05"), "%.2f"),
    CheckDef("K7", "5.3", "peak torque N m: hierarchical (proposed) < geodesic", "5.3: geodesic needs more effort",
             _ch5("proposed", "tau_peak"), _ch5("geodesic", "tau_peak"), "%.2f"),
    CheckDef("K8", "5.3", "peak att_err after the 15 s step: geodesic < hierarchical",
             "5.3: geodesic rejects disturbances better", _ch5("geodesic", "att_peak_step"),
             _ch5("proposed", "att_peak_step"), "%.4f"),
    CheckDef("K9", "5.3", "time to att_err < 0.05 s: classic (constant k) < variable k",
             "5.3: classic a little faster", _ch5("geodesic_const_k", "t_05"), _ch5("geodesic", "t_05"), "%.2f"),
    CheckDef("K10", "5.3", "peak torque N m: variable k < classic", "5.3: classic needs more effort",
             _ch5("geodesic", "tau_peak"), _ch5("geodesic_const_k", "tau_peak"), "%.2f"),
)


#: Isolating simulations for K3 (run when it fails): name -> (scenario edits, variants, caption).
K3_SIMS = {
    "w0": ((("initial.omega", [0.0, 0.0, 0.0]),), "proposed,saturated", "w(0) = 0 (no initial spin), M = 5.6 N m"),
    "M4": ((("hierarchical.M", 4.0),), "saturated", "w(0) = (3, 3, 3) rad/s, M = 4 N m"),
    "M8": ((("hierarchical.M", 8.0),), "saturated", "w(0) = (3, 3, 3) rad/s, M = 8 N m"),
}


def _k3_tasks(runs_dir: Path) -> list[cmp.Task]:
    """``offboard sim`` on copies of the chapter 5 scenario with the :data:`K3_SIMS` edits."""
    from offboard.flight.config import to_toml

    base = read_toml(ROOT / "flights/rigidbody_spinup.toml", "scenario")
    tasks = []
    for name, (edits, variants, _) in K3_SIMS.items():
        doc = json.loads(json.dumps(base))
        for k, v in edits:
            cmp.set_key(doc, k, v)
        folder = runs_dir / "chapter5_k3"
        folder.mkdir(parents=True, exist_ok=True)
        scen = folder / f"{name}.toml"
        scen.write_text(f"# flights/rigidbody_spinup.toml with {edits} (offboard report, K3)\n" + to_toml(doc),
                        encoding="utf-8")
        argv = [sys.executable, "-m", "offboard", "sim", str(scen), "--out", str(folder / name), "--variants",
                variants, "--no-plots", "--jobs", "1"]
        tasks.append(cmp.Task(f"chapter 5 K3 investigation: {name}", argv, folder / f"{name}.out",
                              folder / f"{name}.err", cwd=str(ROOT)))
    return tasks


# ----------------------------------------------------------------------------- cells and tables
@dataclass
class Cell:
    """A table cell: its text and, for a measured number, where it comes from.

    ``file`` (display path) and ``key`` (path inside the JSON / TOML file) locate the value;
    ``text == fmt % value`` (``n/a`` / ``never`` for a missing value).
    """

    text: str
    value: Any = None
    file: str | None = None
    key: list | None = None
    fmt: str | None = None
    run: str | None = None

    def to_dict(self) -> dict:
        return {"text": self.text, "value": self.value, "file": self.file, "key": self.key, "fmt": self.fmt,
                "run": self.run}


@dataclass
class Check:
    """An evaluated :class:`CheckDef`."""

    d: CheckDef
    a: Cell
    b: Cell
    integrator: str

    @property
    def resolution(self) -> float:
        """Differences below this are "equal" (:data:`RESOLUTION` of the metric)."""
        return RESOLUTION.get(self.d.a[2], 0.0)

    @property
    def passed(self) -> bool | None:
        """True if B - A > resolution, False otherwise; None without both numbers."""
        if not isinstance(self.a.value, (int, float)) or not isinstance(self.b.value, (int, float)):
            return None
        return bool(self.b.value - self.a.value > self.resolution)

    @property
    def mark(self) -> str:
        if self.passed is None:
            return "n/a"
        if self.passed:
            return "pass"
        return "**FAIL** (equal)" if abs(self.b.value - self.a.value) <= self.resolution else "**FAIL**"

    def to_dict(self) -> dict:
        return {"id": self.d.id, "section": self.d.group, "claim": self.d.claim.replace("\\|", "|"),
                "thesis": self.d.thesis, "integrator": self.integrator, "relation": "a < b",
                "a": self.a.to_dict(), "b": self.b.to_dict(), "resolution": self.resolution,
                "pass": self.passed, "primary": self.d.primary}


def _completed(r: cmp.RunResult) -> bool:
    return r.summary is not None and r.summary.get("status") == "completed"


def _md_escape(s: str) -> str:
    return s.replace("|", "\\|") if "\\|" not in s else s


class _Ctx:
    """What the sections read: runs, simulation, gains; collects the tables."""

    def __init__(self, runs: dict[str, cmp.RunResult], ch5_dir: Path | None, ch5_error: str | None,
                 gains_file: Path | None, gains_error: str | None, quick: bool):
        self.runs = runs
        self.ch5_dir = ch5_dir
        self.ch5_error = ch5_error
        self.gains_file = gains_file
        self.gains_error = gains_error
        self.quick = quick
        self.tables: list[dict] = []
        self.indices: dict | None = None
        if ch5_dir is not None:
            try:
                self.indices = json.loads((ch5_dir / "indices.json").read_text(encoding="utf-8"))
            except (OSError, ValueError) as exc:
                self.ch5_error = f"no indices.json: {exc}"
        #: isolating chapter 5 simulations: name -> (folder, indices.json content)
        self.sims: dict[str, tuple[Path, dict]] = {}
        self.gains: dict | None = None
        if gains_file is not None:
            try:
                self.gains = read_toml(gains_file, "gains")
            except UserFileError as exc:
                self.gains_error = f"unreadable gains file: {exc}"

    # cells
    def has(self, *keys: str) -> bool:
        """Every run of ``keys`` was flown (completed or not)."""
        return all(k in self.runs and self.runs[k].summary is not None for k in keys)

    def run_cell(self, key: str, metric: str, fmt: str) -> Cell:
        r = self.runs.get(key)
        if r is None:
            return Cell("not run")
        if r.summary is None:
            return Cell("failed")
        src = cmp.display_path(r.run_dir / "summary.json", ROOT)
        if not _completed(r):  # an aborted flight's metrics are not comparable
            return Cell("aborted", None, src, [metric], fmt, key)
        v = r.summary.get(metric)
        return Cell(cmp.metric_text(v, fmt), v, src, [metric], fmt, key)

    def value(self, key: str, metric: str):
        """``summary[metric]`` of a completed run, else None."""
        r = self.runs.get(key)
        return None if r is None or not _completed(r) else r.summary.get(metric)

    def ch5_cell(self, variant: str, key: str, fmt: str) -> Cell:
        if self.indices is None or variant not in self.indices.get("indices", {}):
            return Cell("not run")
        v = self.indices["indices"][variant].get(key)
        text = ("never" if key.startswith("t_") else "n/a") if v is None else fmt % v
        return Cell(text, v, cmp.display_path(self.ch5_dir / "indices.json", ROOT), ["indices", variant, key], fmt)

    def sim_cell(self, name: str, variant: str, key: str, fmt: str) -> Cell:
        """An index of an isolating chapter 5 simulation (:data:`K3_SIMS`)."""
        if name not in self.sims or variant not in self.sims[name][1].get("indices", {}):
            return Cell("not run")
        folder, doc = self.sims[name]
        v = doc["indices"][variant].get(key)
        text = ("never" if key.startswith("t_") else "n/a") if v is None else fmt % v
        return Cell(text, v, cmp.display_path(folder / "indices.json", ROOT), ["indices", variant, key], fmt)

    def gain_cell(self, axis: str, key: str, fmt: str) -> Cell:
        if self.gains is None:
            return Cell("n/a")
        v = self.gains.get(axis, {}).get(key)
        return Cell(cmp.metric_text(v, fmt), v, cmp.display_path(self.gains_file, ROOT), [axis, key], fmt)

    def source_cell(self, src: tuple[str, str, str], fmt: str) -> Cell:
        kind, name, key = src
        return self.run_cell(name, key, fmt) if kind == "run" else self.ch5_cell(name, key, fmt)

    def check(self, d: CheckDef, integrator: str = "antx") -> Check:
        return Check(d, self.source_cell(d.a, d.fmt), self.source_cell(d.b, d.fmt), integrator)

    def available(self, d: CheckDef) -> bool:
        """Both sides were planned (a failed run still shows, as ``n/a``)."""
        for kind, name, _ in (d.a, d.b):
            if kind == "run" and name not in self.runs:
                return False
            if kind == "ch5" and (self.indices is None or name not in self.indices.get("indices", {})):
                return False
        return True

    # tables
    def table(self, tid: str, header: Sequence[str], rows: Sequence[Sequence[Cell | str]]) -> str:
        """A Markdown table preceded by ``<!-- table: tid -->``; registered for results.json."""
        cells = [[c if isinstance(c, Cell) else Cell(str(c)) for c in row] for row in rows]
        self.tables.append({"id": tid, "header": [h.replace("\\|", "|") for h in header],
                            "rows": [[c.to_dict() for c in row] for row in cells]})
        lines = [f"<!-- table: {tid} -->", "| " + " | ".join(_md_escape(h) for h in header) + " |",
                 "|" + "|".join("---" for _ in header) + "|"]
        lines += ["| " + " | ".join(_md_escape(c.text) for c in row) + " |" for row in cells]
        return "\n".join(lines)


def _t(x: float, fmt: str = "%.2f") -> str:
    return cmp.metric_text(x, fmt)


def _ratio(a, b) -> float | None:
    if not isinstance(a, (int, float)) or not isinstance(b, (int, float)) or b == 0:
        return None
    return a / b


# ----------------------------------------------------------------------------- sections
def _margin(c: Check) -> float | None:
    """(B - A) / max(|A|, |B|): how decisively A < B (negative when it fails); None when the
    difference is within the metric's resolution (a ratio of two near-zero numbers means nothing)."""
    a, b = c.a.value, c.b.value
    if not isinstance(a, (int, float)) or not isinstance(b, (int, float)) or abs(b - a) <= c.resolution:
        return None
    return (b - a) / max(abs(a), abs(b))


def _spreads(ctx: _Ctx) -> dict[str, float]:
    """Largest relative run-to-run spread (max - min) / max |.| of each summary metric over the
    :data:`REPEATS` groups (differences within the metric's resolution count as none)."""
    out: dict[str, float] = {}
    for base in REPEATS:
        for k, _, _ in cmp.METRICS:
            vals = [ctx.value(key, k) for key in [base] + _rep_keys(base)]
            vals = [v for v in vals if isinstance(v, (int, float))]
            if len(vals) < 2:
                continue
            d = max(vals) - min(vals)
            top = max(abs(v) for v in vals)
            rel = d / top if top > 0 and d > RESOLUTION.get(k, 0.0) else 0.0
            out[k] = max(out.get(k, 0.0), rel)
    return out


def _undecided(ctx: _Ctx, checks: Sequence[Check]) -> list[Check]:
    """Checks whose margin is within twice the run-to-run spread of their metric."""
    sp = _spreads(ctx)
    out = []
    for c in checks:
        m = _margin(c)
        s = sp.get(c.d.a[2]) if c.d.a[0] == "run" else None
        if m is not None and s is not None and abs(m) <= 2.0 * s:
            out.append(c)
    return out


def _checks_table(ctx: _Ctx, tid: str, checks: Sequence[Check]) -> str:
    sp = _spreads(ctx)
    header = ["#", "comparison: A < B", "thesis (A / B)", "A here", "B here", "margin % (spread %)", "holds"]
    rows = []
    for c in checks:
        m = _margin(c)
        s = sp.get(c.d.a[2]) if c.d.a[0] == "run" else None
        mt = "-" if m is None else f"{m * 100:+.1f}" + ("" if s is None else f" ({s * 100:.1f})")
        rows.append([c.d.id, c.d.claim, c.d.thesis, c.a, c.b, mt, c.mark])
    text = ctx.table(tid, header, rows)
    und = _undecided(ctx, checks)
    if und:
        text += ("\n\nWithin twice the run-to-run spread of their metric (the direction is not decided by these "
                 "runs; [Repeatability](#repeatability)): " + ", ".join(c.d.id for c in und) + ".")
    return text


def _sec_intro(ctx: _Ctx, meta: dict) -> list[str]:
    q = ("\n**Quick mode** (`--quick`): a reduced set (yaw30 both laws for 4 s, the 2.5 rad/s circle pair "
         "for 6 s, two chapter 5 variants, one tuning start); sections without runs say so. The full "
         "report is `offboard report`.\n") if ctx.quick else ""
    return [
        "# Results: the thesis's chapters 5 and 6 on the shipped code",
        "",
        f"Generated by `{meta['command']}` on {meta['utc']} in {meta['wall_s']:.0f} s wall "
        f"({meta['jobs']} parallel processes on {meta['cores']} cores): {meta['n_runs']} flights on the mock FCU "
        "(`offboard fly FLIGHT --mock --lockstep`), the chapter 5 simulation (`offboard sim`) and the tuning "
        "(`offboard tune`). Regenerate with `offboard report` (about as long again). "
        "Every number in a *here* column is read from a file one of these runs wrote; "
        "[results.json](results.json) gives, for every cell, the file, the key and the format, and for "
        "every run its command and folder (runs under "
        f"`{meta['runs_dir']}`). The thesis's numbers are typed in, with their table or equation.",
        q,
        "Why numbers differ from the thesis (they are not expected to agree; the direction of each "
        "comparison should):",
        "",
        "- **Plant.** The mock flies the default airframe of DESIGN.md (roll/pitch 450.71/(s + 2.648), "
        "yaw 130/(s + 2.648) from normalized torque to rate, rotor lag 25 ms, X frame, 0.31 kg), not the "
        "ANT-X model the thesis identified with PBSID (its coefficients are not printed).",
        "- **Inner loop.** The mock's rate controller is PX4's with the Table 6.2 gains and, unless a section "
        "says otherwise, the ANT-X integrator (clamped at +-0.3, nothing else).",
        "- **Position loop.** DESIGN.md's P and D action (a = 4 e + 4 e', tilt <= 45 deg) in PX4's "
        "velocity-loop form with a windup-free integral (its zero on the slow pole, conditional "
        "integration, a velocity made consistent with the position: offboard/control/position.py, "
        "anti_windup = \"px4\"), not the MRAC / L1 law of [13]; it sets most of the position errors.",
        "- **Circles.** The radius is not printed; the flights use 1 m (|v_d| = r Omega).",
        "- **Mechanism.** Per DESIGN.md, the geodesic law's advantage in yaw overshoot comes from the "
        "hierarchical law's yaw feedforward pulse winding up the yaw-rate integrator; it depends on the "
        "integrator much more than on any plant value (sections below).",
        "",
    ]


def _sec_summary(ctx: _Ctx, antx: list[Check], px4: list[Check]) -> list[str]:
    out = ["## The thesis's comparisons, checked in direction", "",
           "Each row: the two numbers of this report (A, B) and whether A < B, as the thesis found; the margin "
           "is (B - A) / max(\\|A\\|, \\|B\\|), beside the largest run-to-run difference of the same metric "
           "measured by flying some runs more than once ([Repeatability](#repeatability)). "
           "Runs with the ANT-X integrator (the shipped flights):", ""]
    prim = [c for c in antx if c.d.primary]
    out.append(_checks_table(ctx, "checks", prim) if prim else "(no runs)")
    out.append("")
    sec = [c for c in antx if not c.d.primary]
    if sec:
        out += ["Further comparisons the thesis makes:", "", _checks_table(ctx, "checks_more", sec), ""]
    if px4:
        out += ["The same comparisons with PX4's rate-integrator anti-windup (`--integrator px4`, section "
                "[PX4's integrator](#px4s-integrator-anti-windup) below):", "",
                _checks_table(ctx, "checks_px4", px4), ""]
    elif ctx.quick:
        out += ["(The comparisons with PX4's integrator are not run in `--quick`.)", ""]
    failed = [c for c in antx if c.passed is False]
    if failed:
        out.append("Directions that do not hold with the ANT-X integrator: " + ", ".join(c.d.id for c in failed)
                   + "; each is investigated in [Investigations](#investigations).")
    else:
        out.append("Every direction checked holds with the ANT-X integrator." if antx else "")
    out.append("")
    return out


def _sec_ch5(ctx: _Ctx, figs: dict[str, list[Path]], md_dir: Path) -> tuple[list[str], list[Check]]:
    out = ["## Chapter 5: the ideal rigid body", ""]
    if ctx.indices is None:
        return out + [f"Not available: {ctx.ch5_error or 'the simulation did not run'}.", ""], []
    variants = list(ctx.indices["indices"])
    cols = (("t_05", "t att_err<0.05 s", "%.2f"), ("t_01", "t att_err<0.01 s", "%.2f"),
            ("att_final", "final att_err", "%.2e"), ("att_peak_step", "peak after 15 s", "%.4f"),
            ("t_rec_01", "recover s", "%.2f"), ("tau_peak", "tau peak N m", "%.2f"),
            ("d1", "d_theta1 rad", "%.3f"), ("d2", "d_theta2 rad", "%.3f"), ("d3", "d_theta3 rad", "%.3f"))
    rows = [[v] + [ctx.ch5_cell(v, k, f) for k, _, f in cols] for v in variants]
    out += ["`offboard sim flights/rigidbody_spinup.toml` (J = diag(1, 2, 3), disturbance (5.1), spin-up, "
            "Tables 5.1-5.2, (5.8)-(5.9); the scenario and its assumptions are in [chapter5.md](chapter5.md)). "
            "Indices (5.3), (5.7), (5.10); times are first crossings, *recover* the time after the 15 s step "
            "from which att_err stays below 0.01. The thesis prints no numbers for chapter 5, only the claims "
            "checked below.", "",
            ctx.table("ch5_indices", ["variant"] + [t for _, t, _ in cols], rows), ""]
    checks = [ctx.check(d, "-") for d in CH5_CHECKS if ctx.available(d)]
    if checks:
        out += [_checks_table(ctx, "ch5_checks", checks), ""]
    k3 = next((c for c in checks if c.d.id == "K3"), None)
    if k3 is not None and k3.passed is False:
        out += [f"K3 does not hold: with the printed gains the saturated variant reaches 0.05 at {k3.b.text} s, "
                f"the proposed one at {k3.a.text} s ([chapter5.md](chapter5.md): settling-type definitions give the "
                "same order, and (2.32) as printed, with its misprint, does not change it).", ""]
        if ctx.sims:
            rows = [["(5.2), M = 5.6 N m (above)", "proposed", ctx.ch5_cell("proposed", "t_05", "%.2f"),
                     ctx.ch5_cell("proposed", "t_01", "%.2f"), ctx.ch5_cell("proposed", "tau_peak", "%.2f")],
                    ["(5.2), M = 5.6 N m (above)", "saturated", ctx.ch5_cell("saturated", "t_05", "%.2f"),
                     ctx.ch5_cell("saturated", "t_01", "%.2f"), ctx.ch5_cell("saturated", "tau_peak", "%.2f")]]
            for name, (_, variants, caption) in K3_SIMS.items():
                for v in variants.split(","):
                    rows.append([caption, v, ctx.sim_cell(name, v, "t_05", "%.2f"),
                                 ctx.sim_cell(name, v, "t_01", "%.2f"),
                                 ctx.sim_cell(name, v, "tau_peak", "%.2f")])
            out += ["The simulation with one setting changed at a time isolates it:", "",
                    ctx.table("inv_K3",
                              ["case", "variant", "t att_err<0.05 s", "t att_err<0.01 s", "tau peak N m"], rows),
                    ""]
            wp, ws = (ctx.sims.get("w0", (None, {}))[1].get("indices", {}).get(v, {}).get("t_05")
                      for v in ("proposed", "saturated"))
            m4 = ctx.sims.get("M4", (None, {}))[1].get("indices", {}).get("saturated", {}).get("t_05")
            m8 = ctx.sims.get("M8", (None, {}))[1].get("indices", {}).get("saturated", {}).get("t_05")
            tp = ctx.sims.get("w0", (None, {}))[1].get("indices", {}).get("proposed", {}).get("tau_peak")
            t = []
            try:
                spinup = read_toml(ROOT / "flights/rigidbody_spinup.toml", "scenario")
                m_print = float(spinup["hierarchical"]["M"])
            except (KeyError, ValueError):  # UserFileError is a ValueError
                m_print = math.nan
            if None not in (wp, ws, tp):
                t.append(f"Without the initial spin the proposed law's torque peaks at {tp:.2f} N m"
                         + (" (below M, so the two variants are the same law" if tp < m_print else " (above M")
                         + f": 0.05 at {wp:.2f} and {ws:.2f} s).")
            if None not in (m4, m8):
                t.append(f"From the spinning start (5.2) the clip changes the path: 0.05 is reached at {m4:.2f} s with "
                         f"M = 4 N m, {k3.b.text} s with 5.6 and {m8:.2f} s with 8, against {k3.a.text} s unclipped.")
                if m4 > k3.a.value:
                    t.append("So the ordering is a property of the torque bound and of the initial condition, not of "
                             "saturation as such: with M = 4 N m the saturated variant is the slowest, as the thesis "
                             "says; with its printed M = 5.6 N m it is faster than the proposed law.")
            out += [" ".join(t), ""]
    for p in figs.get("ch5", []):
        out.append(f"![{p.stem}]({cmp.display_path(p, md_dir)})")
    out.append("")
    return out, checks


def _sec_gains(ctx: _Ctx) -> list[str]:
    out = ["## Tables 6.2-6.4: tuned gains of the default airframe", ""]
    if ctx.gains is None:
        return out + [f"Not available: {ctx.gains_error or 'the tuning did not run'}.", ""]
    axes = ("roll", "pitch", "yaw")
    rows = []
    for a in axes:
        th = THESIS_GAINS[a]
        rows.append([a, "%.3f" % th["Kp"], ctx.gain_cell(a, "Kp", "%.4f"), "%.3f" % th["Ki"],
                     ctx.gain_cell(a, "Ki", "%.4f"), "%.1e" % th["Kd"], ctx.gain_cell(a, "Kd", "%.2e"),
                     "%.2f" % th["N"], ctx.gain_cell(a, "N", "%.2f"), ctx.gain_cell(a, "J", "%.3f"),
                     ctx.gain_cell(a, "J_R", "%.3f")])
    g = ctx.gains
    meta = g.get("meta", {})
    out += [f"`offboard tune tuning/antx.toml` ({meta.get('starts', '?')} start(s), seed {meta.get('seed', '?')}): "
            "structured mixed-sensitivity H-inf of the 2-DOF rate PID (2.36) per axis with the Table 6.1 weights, "
            "J = \\|\\|W_S^-1 S\\|\\|_inf subject to \\|\\|W_R^-1 R\\|\\|_inf <= 1 (the bound is in the tuning file; "
            "[tuning.md](tuning.md)).", "",
            ctx.table("t6_2", ["axis", "Kp thesis", "Kp here", "Ki thesis", "Ki here", "Kd thesis", "Kd here",
                               "N (T_f) thesis", "N here", "J here", "J_R here"], rows), ""]
    rows = [[a, "%g" % THESIS_GAINS[a]["K_bar"], ctx.gain_cell(a, "K_bar", "%g"), "%g" % THESIS_GAINS[a]["K_r"],
             ctx.gain_cell(a, "K_r", "%g"), ctx.gain_cell(a, "separation", "%.2f")] for a in axes]
    out += [ctx.table("t6_3_4", ["axis", "K_bar thesis (6.3)", "K_bar here", "K_r thesis (6.4)", "K_r here",
                                 "w_B / K_bar here"], rows), ""]
    kp = [_ratio(g.get(a, {}).get("Kp"), THESIS_GAINS[a]["Kp"]) for a in axes]
    ki = [_ratio(g.get(a, {}).get("Ki"), THESIS_GAINS[a]["Ki"]) for a in axes]
    if all(x is not None for x in kp + ki):
        try:
            bounds = read_toml(ROOT / "tuning/antx.toml", "tuning")
        except UserFileError:
            bounds = {}
        at_bound = []
        for a in axes:
            for k in ("Kp", "Ki", "Kd"):
                b, v = bounds.get(a, {}).get(k), g.get(a, {}).get(k)
                if isinstance(b, list) and len(b) == 2 and isinstance(v, float):
                    side = ("lower" if math.isclose(v, b[0], rel_tol=1e-3)
                            else "upper" if math.isclose(v, b[1], rel_tol=1e-3) else None)
                    if side:
                        at_bound.append(f"{a} {k} at its {side} bound {v:g}")
        low = [a for a in axes if g.get(a, {}).get("separation_ok") is False]
        txt = [f"Kp lands at {min(kp):.2f}-{max(kp):.2f} x the thesis's: the control-effort bound W_R of the tuning "
               "file sets the torque kick per rad/s of rate step, and it was chosen at the thesis's effort level "
               "([tuning.md](tuning.md)).",
               f"Ki is {min(ki):.2f}-{max(ki):.2f} x the thesis's" + (" and " + ", ".join(at_bound) if at_bound else "")
               + ": the weights are the thesis's, the plant is not (the default airframe's pole at 2.648 rad/s and "
               "assumed gains, not the identified model), and the low- and high-frequency gains follow the plant.",
               "N is fixed at Table 6.2's roll value (PX4 has one derivative cutoff, IMU_DGYRO_CUTOFF). K_bar is "
               "Table 6.3 (an input: the thesis tunes the outer loop by hand) and K_r = tr(K_bar) I - 2 K_bar "
               "(section 3.2.2) gives Table 6.4 exactly."]
        if low:
            seps = [g[a]["separation"] for a in low]
            txt.append(f"The separation w_B / K_bar is below Prop. 3.3's 10 on {', '.join(low)} "
                       f"({min(seps):.1f}-{max(seps):.1f}): with Table 6.3's K_bar the outer loop is not much slower "
                       "than the tuned inner loop, so the two are not decoupled in the sense of Prop. 3.3.")
        out += [" ".join(txt), ""]
    return out


def _sec_gains_flown(ctx: _Ctx) -> list[str]:
    keys = [f"tq_yaw120_{_SHORT[law]}_{g}" for law in LAWS for g in ("t62", "tuned")]
    if not any(k in ctx.runs for k in keys):
        return []
    rows = []
    for law in LAWS:
        for g, name in (("t62", "Table 6.2"), ("tuned", "tuned (above)")):
            k = f"tq_yaw120_{_SHORT[law]}_{g}"
            rows.append([law, name, ctx.run_cell(k, _OS, "%.2f"), ctx.run_cell(k, _X, "%.2f"),
                         ctx.run_cell(k, _SAT, "%.3f")])
    out = ["### The tuned gains flown", "",
           "yaw120 in torque mode (`control.setpoint_mode = \"torque\"`: the inner PID (2.36) runs in offboard with "
           "the ANT-X integrator and the flight's or the gains file's values; in body-rate mode `--gains` changes "
           "K_r and starts the mock with the gains file's `[px4]` rate parameters, so PX4's rate controller flies "
           "the tuned gains there too):", "",
           ctx.table("gains_flown",
                     ["law", "inner gains", "yaw overshoot %", "max \\|x\\| cm", "sat. time s"], rows), ""]
    h62, ht = ctx.value("tq_yaw120_hier_t62", _OS), ctx.value("tq_yaw120_hier_tuned", _OS)
    g62, gt = ctx.value("tq_yaw120_geo_t62", _OS), ctx.value("tq_yaw120_geo_tuned", _OS)
    if None not in (h62, ht, g62, gt):
        holds = "holds" if (gt < ht and g62 < h62) else "does not hold"
        out += [f"The geodesic law's lower overshoot {holds} with both inner gain sets "
                f"(hierarchical {h62:.2f} / {ht:.2f} %, geodesic {g62:.2f} / {gt:.2f} %, Table 6.2 / tuned).", ""]
    return out


def _figs(figs: dict[str, list[Path]], group: str, md_dir: Path) -> list[str]:
    return ([f"![{p.stem}]({cmp.display_path(p, md_dir)})" for p in figs.get(group, [])]
            + ([""] if figs.get(group) else []))


def _sec_circles(ctx: _Ctx, figs, md_dir) -> list[str]:
    out = ["## Tables 6.5-6.6: circles with and without feedforward (section 6.2.3)", ""]
    if not (ctx.has("c25_ff_wn20") or ctx.has("c15_ff")):
        return out + ["No runs.", ""]
    out += ["Hierarchical law, circle of radius 1 m at z = -1.5 m, command filter omega_n = 20 rad/s (section "
            "6.2.2 states 20 rad/s for the simulations; the shipped `circle_2p5*.toml` use 30 rad/s, the value of "
            "the 6.3.2 experiment, so these runs set it to 20). Mean and RMS of \\|p - p_d\\| (6.2) after the 3 s "
            "spin-up" + (" (2 s in quick mode)" if ctx.quick else "") + ".", ""]
    for tid, metric, ref, title in (("t6_5", _MEAN, THESIS_T65, "Table 6.5, mean error cm"),
                                    ("t6_6", _RMS, THESIS_T66, "Table 6.6, RMS error cm")):
        rows = []
        for ff, tag in ((True, "ff"), (False, "noff")):
            rows.append(["feedforward" if ff else "no feedforward", "%.2f" % ref[(ff, 1.5)],
                         ctx.run_cell(f"c15_{tag}", metric, "%.2f"), "%.2f" % ref[(ff, 2.5)],
                         ctx.run_cell(f"c25_{tag}_wn20", metric, "%.2f")])
        out += [f"**{title}**", "", ctx.table(tid, ["", "1.5 rad/s thesis", "1.5 rad/s here", "2.5 rad/s thesis",
                                                    "2.5 rad/s here"], rows), ""]
    ff25, no25 = ctx.value("c25_ff_wn20", _RMS), ctx.value("c25_noff_wn20", _RMS)
    ff15, no15 = ctx.value("c15_ff", _RMS), ctx.value("c15_noff", _RMS)
    txt = []
    if ff25 is not None and no25 is not None:
        txt.append(f"At 2.5 rad/s the feedforward divides the RMS error by {no25 / ff25:.1f} here "
                   f"(thesis: {THESIS_T66[(False, 2.5)] / THESIS_T66[(True, 2.5)]:.1f}).")
    if ff15 is not None and no15 is not None:
        txt.append(f"At 1.5 rad/s by {no15 / ff15:.1f} (the thesis's RMS is the same, 2.90 cm, with and without "
                   "feedforward, while its mean halves).")
    txt.append("The absolute errors belong to this position loop and this radius: the desired acceleration on the "
               "circle is r Omega^2 (1 m here, unknown in the thesis), and without feedforward the attitude loop "
               "follows the rotating thrust direction with the lag of its feedback alone; the thesis's MRAC / L1 "
               "position law and its sensor noise are not modelled.")
    out += [" ".join(txt), ""]
    out += _figs(figs, "circle_2p5_wn20", md_dir) + _figs(figs, "circle_1p5", md_dir)
    return out


def _sec_steps(ctx: _Ctx, figs, md_dir, mech: list[str]) -> list[str]:
    out = ["## Tables 6.7-6.8: yaw steps, hierarchical against geodesic (section 6.2.4)", ""]
    if not ctx.has("yaw30_hier"):
        return out + ["No runs.", ""]
    q = " (4 s in quick mode)" if ctx.quick else ""
    out += ["Trajectory (6.5): from [0, 0, -1] a step of +4 m in y, -2 m in z and psi_hat in yaw at t = 1 s, "
            f"feedforward on, omega_n = 30 rad/s, gains (6.4) and Table 6.4, saturation 100 %{q}. "
            "Overshoot (6.6) on the unwrapped yaw, max \\|x - x_d\\| (6.7) with x_d = 0. *ref. sim.* is the "
            "independent simulation of DESIGN.md with the same defaults.", ""]
    for tid, metric, ref, ri, title in (("t6_7", _OS, THESIS_T67, 0, "Table 6.7, yaw overshoot %"),
                                        ("t6_8", _X, THESIS_T68, 1, "Table 6.8, max |x_NED| cm")):
        rows = []
        for law in LAWS:
            row: list = [law]
            for name, deg in (("yaw30", 30), ("yaw120", 120)):
                row += ["%.2f" % ref[(law, deg)], "%.1f" % REFERENCE_SIM[(name, law)][ri],
                        ctx.run_cell(f"{name}_{_SHORT[law]}", metric, "%.2f")]
            rows.append(row)
        out += [f"**{title}**", "",
                ctx.table(tid, ["law", "30 deg thesis", "30 deg ref. sim.", "30 deg here", "120 deg thesis",
                                "120 deg ref. sim.", "120 deg here"], rows), ""]
    rows = []
    for law in LAWS:
        row = [law]
        for name in ("yaw30", "yaw120"):
            k = f"{name}_{_SHORT[law]}"
            row += [ctx.run_cell(k, _SAT, "%.3f"), ctx.run_cell(k, "max_rotors_saturated", "%d"),
                    ctx.run_cell(k, "max_rotor_thrust_pct", "%.1f")]
        rows.append(row)
    out += ["**Rotor saturation** (time with at least one rotor at the limit; the thesis compares Figures 6.33, "
            "6.38, 6.43, 6.48 in words: about the same time at 30 deg with more rotors saturated under the "
            "hierarchical law, longer under the hierarchical law at 120 deg)", "",
            ctx.table("sat_6_2_4", ["law", "30 deg sat. time s", "30 deg max rotors", "30 deg peak %",
                                    "120 deg sat. time s", "120 deg max rotors", "120 deg peak %"], rows), ""]
    h30, g30 = ctx.value("yaw30_hier", _OS), ctx.value("yaw30_geo", _OS)
    h120, g120 = ctx.value("yaw120_hier", _OS), ctx.value("yaw120_geo", _OS)
    txt = []
    def gaps(deg: int, name: str, h, g) -> str:
        th = THESIS_T67[("hierarchical", deg)] - THESIS_T67[("geodesic", deg)]
        rs = REFERENCE_SIM[(name, "hierarchical")][0] - REFERENCE_SIM[(name, "geodesic")][0]
        return f"{h - g:.1f} points at {deg} deg (thesis {th:.1f}, reference simulation {rs:.1f})"

    if None not in (h30, g30):
        gap = "The gap hierarchical - geodesic in overshoot is " + gaps(30, "yaw30", h30, g30)
        if None not in (h120, g120):
            gap += " and " + gaps(120, "yaw120", h120, g120)
            lower = h120 < THESIS_T67[("hierarchical", 120)]
            gap += (f"; the hierarchical overshoot at 120 deg is {'below' if lower else 'above'} the thesis's "
                    f"({h120:.1f} against {THESIS_T67[('hierarchical', 120)]:.2f} %; the reference simulation, with "
                    f"the same default plant, has {REFERENCE_SIM[('yaw120', 'hierarchical')][0]:.1f} %)")
        txt.append(gap + ".")
    dx = [abs(ctx.value(f"{n}_{_SHORT[law]}", _X) - REFERENCE_SIM[(n, law)][1]) for n in ("yaw30", "yaw120")
          for law in LAWS if ctx.value(f"{n}_{_SHORT[law]}", _X) is not None]
    if dx:
        t = (f"max \\|x\\| is within {max(dx):.1f} cm of the reference simulation (same plant and position PID) "
             "in every cell")
        x30 = [ctx.value(f"yaw30_{_SHORT[law]}", _X) for law in LAWS]
        if None not in x30 and all(x < THESIS_T68[(law, 30)] for x, law in zip(x30, LAWS)):
            t += ("; the thesis's 30 deg values are larger for both laws (14.9 / 14.4 cm), so that difference "
                  "belongs to its plant and position loop rather than to either attitude law")
        txt.append(t + ".")
    txt.append("The overshoot is not an attitude-loop property alone: the hierarchical law feeds the command "
               "filter's yaw rate forward (2.23a), a short large pulse at the step, which the ANT-X rate "
               "integrator (clamp only) integrates into a yaw-torque bias that outlives the pulse; the geodesic "
               "law drops the yaw feedforward (section 6.2.4, feedforward mask [1, 1, 0]) and makes the "
               "yaw gain small while the thrust axis is off (4.21).")
    out += [" ".join(txt + mech), ""]
    out += _figs(figs, "yaw30", md_dir) + _figs(figs, "yaw120", md_dir)
    return out


def _sec_mechanism(ctx: _Ctx) -> tuple[list[str], list[str]]:
    """The mechanism table (its own section) and a sentence for the steps section."""
    names = [n for n in ("yaw30", "yaw120", "yaw135") if ctx.has(f"{n}_hier_noff")]
    if not names:
        return [], []
    rows = []
    for n in names:
        rows.append([n, ctx.run_cell(f"{n}_hier", _OS, "%.2f"), ctx.run_cell(f"{n}_hier_noff", _OS, "%.2f"),
                     ctx.run_cell(f"px4_{n}_hier", _OS, "%.2f"), ctx.run_cell(f"{n}_geo", _OS, "%.2f"),
                     ctx.run_cell(f"px4_{n}_geo", _OS, "%.2f")])
    out = ["### The mechanism, isolated", "",
           "Yaw overshoot % of the hierarchical law with its feedforward removed (`--no-feedforward`: no pulse) and "
           "with PX4's integrator (`--integrator px4`: the pulse is not integrated), beside the shipped flights:", "",
           ctx.table("mechanism", ["flight", "hierarchical", "hierarchical, no feedforward", "hierarchical, px4",
                                   "geodesic", "geodesic, px4"], rows), ""]
    parts, most = [], []
    for n in names:
        a, b, c, g = (ctx.value(k, _OS) for k in (f"{n}_hier", f"{n}_hier_noff", f"px4_{n}_hier", f"{n}_geo"))
        if None not in (a, b, c, g):
            parts.append(f"{n}: {a:.1f} % -> {b:.1f} % without feedforward, {c:.1f} % with PX4's integrator "
                         f"(geodesic {g:.1f} %)")
            most.append(a > 0 and b < 0.5 * a and c < 0.5 * a)
    sentence = []
    if parts:
        verdict = ("Removing either the pulse or its integration removes most of the hierarchical overshoot"
                   if all(most) else "Removing the pulse or its integration does not remove most of the hierarchical "
                   "overshoot in every case")
        sentence = [verdict + " (" + "; ".join(parts) + "; [the mechanism, isolated](#the-mechanism-isolated))."]
    return out, sentence


def _sec_633(ctx: _Ctx, figs, md_dir) -> list[str]:
    out = ["## Section 6.3.3: 90 deg at 70 % saturation, 135 deg at 100 %", ""]
    if not ctx.has("yaw90_sat70_hier"):
        return out + ["Not run" + (" in `--quick`." if ctx.quick else "."), ""]
    out += ["Trajectory (6.10)-(6.11): [0, -2, -0.5] -> [0, 2, -2.5] with a 90 deg yaw step, rotors limited to "
            "70 % of T_max, then 135 deg at 100 %; feedforward on, omega_n = 30 rad/s. The thesis gives these "
            "only as figures (6.56-6.61); the reference simulation's numbers are beside ours.", ""]
    rows = []
    for name, title in (("yaw90_sat70", "90 deg, 70 %"), ("yaw135", "135 deg, 100 %")):
        for law in LAWS:
            k = f"{name}_{_SHORT[law]}"
            ref = REFERENCE_SIM[(name, law)]
            rows.append([title, law, "%.1f" % ref[0], ctx.run_cell(k, _OS, "%.2f"), "%.1f" % ref[1],
                         ctx.run_cell(k, _X, "%.2f"), ctx.run_cell(k, _SAT, "%.3f"),
                         ctx.run_cell(k, "max_rotors_saturated", "%d")])
    out += [ctx.table("s6_3_3", ["experiment", "law", "overshoot % ref. sim.", "overshoot % here",
                                 "max \\|x\\| cm ref. sim.", "max \\|x\\| cm here", "sat. time s", "max rotors sat."],
                      rows), ""]
    h90, g90 = ctx.value("yaw90_sat70_hier", _X), ctx.value("yaw90_sat70_geo", _X)
    sh, sg = ctx.value("yaw90_sat70_hier", _SAT), ctx.value("yaw90_sat70_geo", _SAT)
    txt = []
    if None not in (h90, g90):
        closer = "hierarchical" if h90 < g90 else "geodesic"
        txt.append(f"At 90 deg / 70 % the {closer} law keeps x closer ({h90:.1f} cm hierarchical, {g90:.1f} cm "
                   "geodesic); the thesis's flights lost the geodesic law's x benefit here ('the beneficial effect of "
                   "displacement of x_NED is lost') and the reference simulation found the hierarchical law ahead "
                   "(3.4 / 11.2 cm). DESIGN.md notes that this x result reverses if R_e is taken from the filtered "
                   "R_d^f instead of the unfiltered R_d (the controller uses the unfiltered one).")
    if None not in (sh, sg):
        txt.append(f"Saturation lasts {sh:.3f} s (hierarchical) and {sg:.3f} s (geodesic) at 90 deg / 70 % "
                   "(the yaw step's share: [rotor saturation at 70 %](#rotor-saturation-at-70-)).")
    s1h, s1g = ctx.value("yaw135_hier", _SAT), ctx.value("yaw135_geo", _SAT)
    n1h, n1g = ctx.value("yaw135_hier", "max_rotors_saturated"), ctx.value("yaw135_geo", "max_rotors_saturated")
    if None not in (s1h, s1g, n1h, n1g):
        txt.append("At 135 deg / 100 % the thesis's geodesic flight did not saturate and the hierarchical one did; "
                   "here "
                   f"the geodesic law saturates for {s1g:.3f} s with at most {n1g} rotor(s) at once, the hierarchical "
                   f"for {s1h:.3f} s with up to {n1h}.")
    out += [" ".join(txt), ""]
    out += _figs(figs, "yaw90_sat70", md_dir) + _figs(figs, "yaw135", md_dir)
    return out


def _sec_632(ctx: _Ctx, figs, md_dir) -> list[str]:
    out = ["## Section 6.3.2: circles at 2 and 2.5 rad/s, (6.8)-(6.9)", ""]
    if not ctx.has("c20_ff"):
        return out + ["Not run" + (" in `--quick`." if ctx.quick else "."), ""]
    rows = [["2.0", "20", "(6.8)", "%.2f" % THESIS_E68[True], ctx.run_cell("c20_ff", _RMS, "%.2f"),
             "%.2f" % THESIS_E68[False], ctx.run_cell("c20_noff", _RMS, "%.2f")],
            ["2.5", "30", "(6.9)", "%.2f" % THESIS_E69[True], ctx.run_cell("c25_ff", _RMS, "%.2f"),
             "%.2f" % THESIS_E69[False], ctx.run_cell("c25_noff", _RMS, "%.2f")]]
    out += ["The thesis's experiments (hierarchical law, command filter 20 rad/s at 2 rad/s and 30 rad/s at "
            "2.5 rad/s); (6.8) is printed in m, its values are clearly cm. RMS of \\|p - p_d\\| after the spin-up:", "",
            ctx.table("s6_3_2", ["Omega rad/s", "omega_n rad/s", "eq.", "ff thesis", "ff here", "no ff thesis",
                                 "no ff here"], rows), ""]
    a, b = ctx.value("c25_ff", _RMS), ctx.value("c25_ff_wn20", _RMS)
    if None not in (a, b):
        out += [f"At 2.5 rad/s the faster command filter (30 against 20 rad/s, Table 6.6's runs) changes the "
                f"feedforward run's RMS error from {b:.2f} to {a:.2f} cm. "
                "The thesis's numbers here are flights (noise, "
                "estimator, the real vehicle); the ratio with / without feedforward is the comparable quantity.", ""]
    out += _figs(figs, "circle_2p0", md_dir) + _figs(figs, "circle_2p5", md_dir)
    return out


def _noyaw_block(ctx: _Ctx, name: str, tid: str, check_id: str | None = None) -> list[str]:
    """The flight ``name`` with and without its yaw step, both laws: what the yaw step adds."""
    kh, kg = f"{name}_noyaw_hier", f"{name}_noyaw_geo"
    if not ctx.has(kh, kg):
        return ["The isolating runs did not complete.", ""]
    rows = []
    for law, k0, k1 in (("hierarchical", f"{name}_hier", kh), ("geodesic", f"{name}_geo", kg)):
        rows.append([law, ctx.run_cell(k0, _SAT, "%.3f"), ctx.run_cell(k1, _SAT, "%.3f"),
                     ctx.run_cell(k0, _X, "%.2f"), ctx.run_cell(k1, _X, "%.2f")])
    out = [f"{name} without its yaw step (`--set trajectory.steps[0].yaw_deg=0`) separates what the position "
           "step does from what the yaw step adds:", "",
           ctx.table(tid, ["law", "sat. time s with yaw step", "sat. time s without", "max \\|x\\| cm with yaw step",
                           "max \\|x\\| cm without"], rows), ""]
    sh0, sh1 = ctx.value(f"{name}_hier", _SAT), ctx.value(kh, _SAT)
    sg0, sg1 = ctx.value(f"{name}_geo", _SAT), ctx.value(kg, _SAT)
    xh0, xh1 = ctx.value(f"{name}_hier", _X), ctx.value(kh, _X)
    xg0, xg1 = ctx.value(f"{name}_geo", _X), ctx.value(kg, _X)
    t = []
    if None not in (sh0, sh1, sg0, sg1) and max(sh0, sg0) > 0:
        share = "most" if max(sh1, sg1) >= 0.5 * max(sh0, sg0) else "a minor part"
        t.append(f"Without the yaw step the rotors saturate for {sh1:.3f} s (hierarchical) and {sg1:.3f} s (geodesic): "
                 f"{share} of the saturation ({sh0:.3f} / {sg0:.3f} s with it) comes from the position step, which "
                 f"both laws fly alike; the yaw step adds {sh0 - sh1:+.3f} s (hierarchical) and {sg0 - sg1:+.3f} s "
                 f"(geodesic). With the yaw step the laws differ by {abs(sg0 - sh0):.3f} s "
                 f"({abs(sg0 - sh0) / max(sh0, sg0) * 100:.0f} % of the longer).")
    if check_id is not None:
        twin = next((d for d in checks_for("px4") if d.id == "P" + check_id[1:]), None)
        if twin is not None and ctx.available(twin):
            tc = ctx.check(twin, "px4")
            t.append(f"With PX4's integrator ({twin.id}) the direction "
                     f"{'holds' if tc.passed else 'does not hold either'} "
                     f"({tc.a.text} against {tc.b.text}).")
    if None not in (xh0, xh1, xg0, xg1):
        t.append(f"max \\|x\\| without the yaw step: {xh1:.2f} / {xg1:.2f} cm (with it: {xh0:.2f} / {xg0:.2f} cm), "
                 "so the x excursion is the yaw step's coupling into the translation, law by law.")
    return out + [" ".join(t), ""]


def _sec_investigations(ctx: _Ctx, antx: list[Check], mech_table: list[str]) -> list[str]:
    out = ["## Investigations", ""]
    out += mech_table
    if ctx.has("yaw90_sat70_noyaw_hier"):
        out += ["### Rotor saturation at 70 %", ""]
        out += _noyaw_block(ctx, "yaw90_sat70", "inv_sat70", "C11")
    failed = [c for c in antx if c.passed is False]
    if not failed:
        out += ["Every direction checked holds with the ANT-X integrator; no further isolating runs were needed."
                if not ctx.quick else "(Isolating runs are not flown in `--quick`.)", ""]
        return out
    out += ["### Directions that do not hold", ""]
    und = {c.d.id for c in _undecided(ctx, failed)}
    for c in failed:
        if abs(c.b.value - c.a.value) <= c.resolution:
            note = (f" The two are equal within the resolution of the metric ({c.resolution:g}"
                    + (" s, one 250 Hz control period" if c.d.a[2] == _SAT else "") + ").")
        else:
            note = " The margin is within twice the run-to-run spread of the metric." if c.d.id in und else ""
        out += [f"**{c.d.id}** ({c.d.claim}): A = {c.a.text}, B = {c.b.text}.{note}", ""]
        inv = c.d.investigate
        if inv and inv.startswith("noyaw:"):
            name = inv.split(":", 1)[1]
            if name == "yaw90_sat70":
                out += ["See [rotor saturation at 70 %](#rotor-saturation-at-70-) above.", ""]
            else:
                out += _noyaw_block(ctx, name, f"inv_{c.d.id}", c.d.id)
        elif c.d.a[2] == _OS:
            out += ["The mechanism table above isolates the cause: the overshoot follows the feedforward pulse and "
                    "its integration, not the attitude law's gains.", ""]
        elif c.d.a[2] in (_RMS, _MEAN):
            out += ["The same pair with the 30 rad/s command filter is in section 6.3.2 (C17).", ""]
    return out


def _sec_px4(ctx: _Ctx, px4: list[Check], figs, md_dir) -> list[str]:
    out = ["## PX4's integrator anti-windup", ""]
    if not px4:
        return out + ["Not run" + (" in `--quick`." if ctx.quick else "."), ""]
    out += ["The same flights with the mock's rate controller integrating as stock PX4 does (`--integrator px4`: the "
            "integrator is reduced at large rate errors, `i_factor = max(0, 1 - (e / 400 deg/s)^2)`, and frozen in a "
            "saturated direction). Everything else is unchanged.", ""]
    rows = []
    for name in _STEPS:
        for law in LAWS:
            s = _SHORT[law]
            rows.append([name, law, ctx.run_cell(f"{name}_{s}", _OS, "%.2f"),
                         ctx.run_cell(f"px4_{name}_{s}", _OS, "%.2f"),
                         ctx.run_cell(f"{name}_{s}", _X, "%.2f"), ctx.run_cell(f"px4_{name}_{s}", _X, "%.2f"),
                         ctx.run_cell(f"{name}_{s}", _SAT, "%.3f"), ctx.run_cell(f"px4_{name}_{s}", _SAT, "%.3f")])
    out += [ctx.table("px4", ["flight", "law", "overshoot % antx", "overshoot % px4", "max \\|x\\| cm antx",
                              "max \\|x\\| cm px4", "sat. time s antx", "sat. time s px4"], rows), ""]
    rows = [["feedforward" if ff else "no feedforward", ctx.run_cell(f"c25_{tag}_wn20", _RMS, "%.2f"),
             ctx.run_cell(f"px4_c25_{tag}_wn20", _RMS, "%.2f")] for ff, tag in ((True, "ff"), (False, "noff"))]
    out += ["Circle at 2.5 rad/s (omega_n = 20 rad/s), RMS position error cm:", "",
            ctx.table("px4_circle", ["hierarchical law", "antx", "px4"], rows), ""]
    gaps_a, gaps_p = [], []
    for name in _STEPS:
        h, g = ctx.value(f"{name}_hier", _OS), ctx.value(f"{name}_geo", _OS)
        hp, gp = ctx.value(f"px4_{name}_hier", _OS), ctx.value(f"px4_{name}_geo", _OS)
        if None not in (h, g, hp, gp):
            gaps_a.append((name, h - g))
            gaps_p.append((name, hp - gp))
    if gaps_a:
        ma = max(abs(x) for _, x in gaps_a)
        mp = max(abs(x) for _, x in gaps_p)
        detail = "; ".join(f"{n} {a:+.1f} -> {p:+.1f}" for (n, a), (_, p) in zip(gaps_a, gaps_p))
        if mp <= 0.5 * ma:
            out.append(f"**A user flying stock PX4 in body-rate mode should expect little difference between the two "
                       f"laws.** The hierarchical-minus-geodesic overshoot is at most {mp:.1f} points with PX4's "
                       f"integrator against {ma:.1f} with the ANT-X one ({detail} points). PX4's anti-windup does not "
                       "integrate the hierarchical law's yaw-rate pulse, so the windup the geodesic law was designed "
                       "against does not build up; the thesis's comparison appears with a rate controller configured "
                       "like the ANT-X firmware (or in torque mode with the ANT-X inner loop).")
        else:
            out.append(f"Here PX4's integrator does not remove most of the difference: hierarchical-minus-geodesic "
                       f"overshoot at most {mp:.1f} points against {ma:.1f} with the ANT-X integrator ({detail}).")
        out.append("")
    xs = []
    for name in _STEPS:
        h, g = ctx.value(f"px4_{name}_hier", _X), ctx.value(f"px4_{name}_geo", _X)
        if None not in (h, g):
            xs.append(f"{name} {h:.1f} / {g:.1f}")
    if xs:
        rev = [n for n in ("yaw120", "yaw135") if None not in (ctx.value(f"px4_{n}_hier", _X),
                                                               ctx.value(f"px4_{n}_geo", _X))
               and ctx.value(f"px4_{n}_hier", _X) < ctx.value(f"px4_{n}_geo", _X)]
        line = "In max \\|x\\| (hierarchical / geodesic, cm, PX4's integrator): " + "; ".join(xs) + "."
        if rev:
            line += (f" With PX4's integrator the hierarchical law keeps x closer at {', '.join(rev)}: the geodesic "
                     "law's x advantage of Table 6.8 depends on the ANT-X integrator as its overshoot advantage does "
                     "(the hierarchical law's x excursion comes with its yaw windup).")
        out += [line, ""]
    fails = [c.d.id for c in px4 if c.passed is False]
    if fails:
        out += [f"Directions that do not hold with PX4's integrator: {', '.join(fails)}. That is the expected "
                "outcome, not a defect: the cause is isolated by flying the same flight with the two integrators "
                "(the table above and [the mechanism](#the-mechanism-isolated)); nothing else differs between the "
                "two sets of runs.", ""]
    out += _figs(figs, "px4_yaw120", md_dir)
    return out


def _sec_repeat(ctx: _Ctx) -> list[str]:
    groups = [b for b in REPEATS if ctx.has(b, *_rep_keys(b))]
    if not groups:
        return []
    rows = []
    for base in groups:
        for k in [base] + _rep_keys(base):
            rows.append([k] + [ctx.run_cell(k, m, f) for m, _, f in cmp.METRICS])
    out = ["## Repeatability", "",
           "Flights flown more than once in the same batch (other flights running beside them):", "",
           ctx.table("repeat", ["run"] + [t for _, t, _ in cmp.METRICS], rows), ""]
    sp = _spreads(ctx)
    same = "With `--lockstep` the mock steps only when the client has answered the last state, from the " \
           "client's first setpoint on (arming and the switch to OFFBOARD take effect at those barriers, what " \
           "the client sends after its setpoint counts for the next period, and the acks come with the next " \
           "state); `offboard fly` reacts to a state before it sends that state's setpoint, pairs each attitude " \
           "with the position of its own tick and computes its times from the integer vehicle clock, so a " \
           "flight's run does not depend on the machine's load. The report runs the mock with a lockstep " \
           f"timeout of {cmp.LOCKSTEP_TIMEOUT:g} s, so that a loaded machine never lets the mock run ahead of " \
           "the client."
    if sp and any(v > 0.0 for v in sp.values()):
        worst = ", ".join(f"{t} {sp[m] * 100:.2g} %" for m, t, _ in cmp.METRICS if sp.get(m, 0.0) > 0.0)
        out += [f"Largest relative spread per metric: {worst} (differences below the resolution of the "
                "checks count as none). " + same + " These repeats differ nevertheless, which they should "
                "not: a barrier that timed out is one cause (`mock_stats.json` in the run folder counts "
                "them); the e2e test `test_lockstep_flights_side_by_side_repeat` checks the rest.", ""]
    elif sp:
        out += ["The repeated runs agree in every metric (spread 0). " + same, ""]
    return out


def _sec_runs(ctx: _Ctx) -> list[str]:
    out = ["## Runs", "", "| key | flight flown | settings | status | run folder |", "|---|---|---|---|---|"]
    for k, r in ctx.runs.items():
        s = r.task.settings
        st = f"{s['law']}, ff {'on' if s['feedforward'] else 'off'}, sat {s['saturation']:g}, {s['integrator']}, " \
             f"{s['setpoint_mode']}, omega_n {s['omega_n']:g}, {s['duration']:g} s"
        out.append(f"| {k} | {cmp.display_path(r.task.flight_file, ROOT)} | {st} | {r.status} | "
                   f"{'-' if r.run_dir is None else cmp.display_path(r.run_dir, ROOT)} |")
    out.append("")
    return out


# ----------------------------------------------------------------------------- figures
def _figures(ctx: _Ctx, fig_dir: Path, quick: bool) -> dict[str, list[Path]]:
    groups = {
        "yaw30": (["yaw30_hier", "yaw30_geo"], ("attitude", "attitude_error", "trajectory", "rotors")),
        "yaw120": (["yaw120_hier", "yaw120_geo"], ("attitude", "attitude_error", "trajectory", "rotors")),
        "yaw90_sat70": (["yaw90_sat70_hier", "yaw90_sat70_geo"], ("attitude", "position_error", "rotors")),
        "yaw135": (["yaw135_hier", "yaw135_geo"], ("attitude", "position_error", "rotors")),
        "circle_1p5": (["c15_ff", "c15_noff"], ("trajectory", "attitude_error")),
        "circle_2p5_wn20": (["c25_ff_wn20", "c25_noff_wn20"], ("trajectory", "attitude_error", "position_error")),
        "circle_2p0": (["c20_ff", "c20_noff"], ("attitude", "position_error")),
        "circle_2p5": (["c25_ff", "c25_noff"], ("attitude", "position_error")),
        "px4_yaw120": (["yaw120_hier", "px4_yaw120_hier", "yaw120_hier_noff", "yaw120_geo", "px4_yaw120_geo"],
                       ("attitude", "rotors")),
    }
    if quick:
        groups = {"yaw30": (["yaw30_hier", "yaw30_geo"], ("attitude", "rotors")),
                  "circle_2p5_wn20": (["c25_ff_wn20", "c25_noff_wn20"], ("trajectory",))}
    fig_dir.mkdir(parents=True, exist_ok=True)
    for old in fig_dir.glob("*.png"):
        old.unlink()
    out: dict[str, list[Path]] = {}
    for group, (keys, kinds) in groups.items():
        curves = [(ctx.runs[k].spec.label, ctx.runs[k].run_dir, ctx.runs[k].task.settings["saturation"])
                  for k in keys if k in ctx.runs and ctx.runs[k].run_dir is not None]
        if curves:
            out[group] = cmp.plot_overlays(curves, fig_dir, group, kinds, title=f"{group} (offboard report)")
    if ctx.ch5_dir is not None:
        copied = []
        for name in CH5_FIGURES:
            src = ctx.ch5_dir / f"{name}.png"
            if src.is_file():
                dst = fig_dir / f"ch5_{name}.png"
                shutil.copyfile(src, dst)
                copied.append(dst)
        if copied:
            out["ch5"] = copied
    return out


# ----------------------------------------------------------------------------- generate
def _noyaw_needed(checks: Sequence[Check]) -> list[str]:
    names = []
    for c in checks:
        inv = c.d.investigate
        if c.passed is False and inv and inv.startswith("noyaw:"):
            n = inv.split(":", 1)[1]
            if n not in names:
                names.append(n)
    return names


def generate(out_md: str | Path | None = None, runs_dir: str | Path | None = None, *, quick: bool = False,
             jobs: int | None = None, progress: bool = True, stream=None) -> dict:
    """Run everything and write the report.

    Parameters
    ----------
    out_md : path, optional
        The Markdown file (default ``ROOT/docs/results.md``); ``results.json`` goes beside it,
        the figures into ``<its folder>/figures/results/``.
    runs_dir : path, optional
        Where the runs go (default ``ROOT/logs/report-<UTC time>/``).
    quick : bool
        The reduced set of :func:`plan` (for the tests).
    jobs : int, optional
        Parallel processes (default: the number of cores).
    progress : bool
        Progress on ``stream`` (stderr).

    Returns
    -------
    dict
        The content of ``results.json`` (plus ``"md"``, the path written, and ``"ok"``).

    Raises
    ------
    ReportError
        A repository file is missing or a shipped flight is refused.
    """
    t0 = time.monotonic()
    stamp = cmp.utc_stamp()
    out_md = Path(out_md) if out_md is not None else ROOT / "docs" / "results.md"
    runs_dir = Path(runs_dir) if runs_dir is not None else ROOT / "logs" / f"report-{stamp}"
    for need in ("flights", "tuning/antx.toml", "flights/rigidbody_spinup.toml"):
        if not (ROOT / need).exists():
            raise ReportError(f"{ROOT / need}: missing (offboard report runs from a source checkout)")
    jobs = jobs or os.cpu_count() or 1
    try:
        runs_dir.mkdir(parents=True, exist_ok=True)
        out_md.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ReportError(f"cannot create {runs_dir} / {out_md.parent}: {exc.strerror or exc}") from None

    planned = plan(quick)
    try:
        tasks = [cmp.prepare(p.spec(), runs_dir) for p in planned]
    except cmp.CompareError as exc:
        raise ReportError(str(exc)) from None

    py = [sys.executable, "-m", "offboard"]
    ch5_out = runs_dir / "chapter5"
    gains_file = runs_dir / "gains_antx.toml"
    sim_argv = py + ["sim", str(ROOT / "flights/rigidbody_spinup.toml"), "--out", str(ch5_out), "--jobs", "1"]
    if quick:
        sim_argv += ["--variants", "proposed,geodesic", "--no-plots"]
    tune_argv = (py + ["tune", str(ROOT / "tuning/antx.toml"), "--out", str(gains_file)]
                 + (["--starts", "1"] if quick else []))
    extra = [cmp.Task("chapter 5 simulation (offboard sim)", sim_argv, runs_dir / "sim.out", runs_dir / "sim.err",
                      cwd=str(ROOT)),
             cmp.Task("tuning (offboard tune tuning/antx.toml)", tune_argv, runs_dir / "tune.out",
                      runs_dir / "tune.err",
                      cwd=str(ROOT))]
    runs1, extra_res = cmp.fly_all(tasks, jobs, progress=progress, extra=extra, stream=stream)
    sim_res, tune_res = extra_res
    runs = {p.key: r for p, r in zip(planned, runs1)}

    def err(res: cmp.TaskResult) -> str | None:
        if res.returncode == 0:
            return None
        lines = [ln for ln in res.stderr_text().splitlines() if ln.strip()]
        return f"exit code {res.returncode}: " + (lines[-1] if lines else "(no output)")

    ctx = _Ctx(runs, ch5_out if sim_res.returncode == 0 else None, err(sim_res),
               gains_file if tune_res.returncode == 0 else None, err(tune_res), quick)

    # second batch: isolating runs for the directions that fail, and the tuned gains flown
    phase2: list[Planned] = []
    if not quick:
        antx0 = [ctx.check(d) for d in checks_for("antx") if ctx.available(d)]
        for name in _noyaw_needed(antx0):
            if not any(q.key == f"{name}_noyaw_hier" for q in planned):
                phase2 += _noyaw(name)
        if ctx.gains is not None:
            phase2 += _torque_runs(gains_file.absolute())
    extra2: list[cmp.Task] = []
    if not quick and ctx.indices is not None:
        k3 = next(d for d in CH5_CHECKS if d.id == "K3")
        if ctx.available(k3) and ctx.check(k3, "-").passed is False:
            extra2 = _k3_tasks(runs_dir)
    if phase2 or extra2:
        try:
            tasks2 = [cmp.prepare(p.spec(), runs_dir) for p in phase2]
        except cmp.CompareError as exc:
            raise ReportError(str(exc)) from None
        runs2, extra2_res = cmp.fly_all(tasks2, jobs, progress=progress, stream=stream, extra=extra2)
        for p, r in zip(phase2, runs2):
            runs[p.key] = r
        for name, res in zip(K3_SIMS, extra2_res):
            if res.returncode == 0:
                folder = runs_dir / "chapter5_k3" / name
                try:
                    ctx.sims[name] = (folder, json.loads((folder / "indices.json").read_text(encoding="utf-8")))
                except (OSError, ValueError):
                    pass

    antx = [ctx.check(d) for d in checks_for("antx") if ctx.available(d)]
    px4 = [ctx.check(d, "px4") for d in checks_for("px4") if ctx.available(d)]

    md_dir = out_md.parent
    fig_dir = md_dir / "figures" / "results"
    figs = _figures(ctx, fig_dir, quick)

    mech_table, mech_sentence = _sec_mechanism(ctx)
    ch5_lines, ch5_checks = _sec_ch5(ctx, figs, md_dir)
    body = (_sec_summary(ctx, antx, px4) + ch5_lines + _sec_gains(ctx) + _sec_gains_flown(ctx)
            + _sec_circles(ctx, figs, md_dir) + _sec_steps(ctx, figs, md_dir, mech_sentence)
            + _sec_633(ctx, figs, md_dir) + _sec_632(ctx, figs, md_dir) + _sec_investigations(ctx, antx, mech_table)
            + _sec_px4(ctx, px4, figs, md_dir) + _sec_repeat(ctx) + _sec_runs(ctx))
    wall = time.monotonic() - t0
    meta = {"command": "offboard report" + (" --quick" if quick else ""), "utc": stamp, "wall_s": wall,
            "jobs": jobs, "cores": os.cpu_count(), "n_runs": len(runs),
            "runs_dir": cmp.display_path(runs_dir, ROOT)}
    text = "\n".join(_sec_intro(ctx, meta) + body).rstrip() + "\n"
    out_md.write_text(text, encoding="utf-8")

    ok = all(r.ok for r in runs.values()) and sim_res.returncode == 0 and tune_res.returncode == 0
    doc = {
        "generated_utc": stamp,
        "command": meta["command"],
        "quick": quick,
        "wall_s": round(wall, 1),
        "jobs": jobs,
        "paths": "relative to the repository root when inside it, else absolute",
        "root": str(ROOT),
        "markdown": cmp.display_path(out_md, ROOT),
        "runs_dir": meta["runs_dir"],
        "chapter5": {"argv": sim_argv, "exit_code": sim_res.returncode, "wall_s": round(sim_res.wall_s, 2),
                     "out": cmp.display_path(ch5_out, ROOT)},
        "tuning": {"argv": tune_argv, "exit_code": tune_res.returncode, "wall_s": round(tune_res.wall_s, 2),
                   "gains_file": cmp.display_path(gains_file, ROOT)},
        "runs": {k: r.to_dict(root=ROOT) for k, r in runs.items()},
        "tables": ctx.tables,
        "checks": [c.to_dict() for c in antx + px4 + ch5_checks],
        "figures": {g: [cmp.display_path(p, ROOT) for p in ps] for g, ps in figs.items()},
        "ok": ok,
    }
    (md_dir / "results.json").write_text(json.dumps(doc, indent=1, default=str) + "\n", encoding="utf-8")
    doc["md"] = str(out_md)
    return doc
