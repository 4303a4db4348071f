"""The tuning run end to end, the gains file (TOML) and QGroundControl's ``.params`` file.

:func:`tune` runs the structured synthesis of every axis (:mod:`offboard.tuning.synthesis`),
then analyses each tuned loop (margins, bandwidth), sets the outer loop (Table 6.3 ``K_bar``
from the file or the rule ``w_B / separation``; ``K_r = M K_bar``, section 3.2.2), checks
Proposition 3.3's separation and maps the gains to PX4 parameters. The result is a plain
nested dict, written by :func:`write_gains` and read back by :func:`read_gains`::

    [meta]    tuning file, airframe, seed, starts, objective, run time
    [roll]    Kp, Ki, Kd, N, K_bar, K_r, J, J_R, margins, bandwidth, Prop. 3.3 ratio, ...
    [roll.W_S] / [roll.W_R]   the weights (makeweight parameters, or max)
    [roll.plant]              the identified model (A, B, C, D), rotor_tau, delay, pade_order
    ... [pitch], [yaw] alike
    [px4]     MC_ROLLRATE_P/I/D/K, MC_PITCHRATE_*, MC_YAWRATE_*, IMU_DGYRO_CUTOFF

so a gains file holds everything needed to recompute its costs (:func:`problem_from_gains`).

PX4 has a single derivative cutoff ``IMU_DGYRO_CUTOFF`` for the three axes, while the synthesis
may give each axis its own ``N``: the smallest tuned ``N`` is used (the most filtering, so the
noise reaching the D term is never above what any axis was tuned for), and each axis reports
``J_px4`` / ``J_R_px4``, its costs with that common ``N``. PX4 filters the differentiated gyro
with a low-pass at that cutoff; (2.36)'s ``N s/(s + N)`` is its first-order model.
"""

from __future__ import annotations

import math
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from offboard.files.gainsfile import check_gains
from offboard.files.qgcparams import PARAM_INT32, PARAM_REAL32, format_qgc_params
from offboard.files.qgcparams import read_qgc_params as _read_qgc_params
from offboard.files.userfile import KeyedFileError, dump_toml, load_toml
from offboard.tuning.config import AXES, TuningConfig
from offboard.tuning.loops import PIDGains

__all__ = [
    "GainsError",
    "tune",
    "px4_params",
    "write_gains",
    "dumps_gains",
    "read_gains",
    "gains_of",
    "problem_from_gains",
    "write_qgc_params",
    "read_qgc_params",
    "write_figures",
    "PARAM_REAL32",
    "PARAM_INT32",
]

_PX4_PREFIX = {"roll": "MC_ROLLRATE", "pitch": "MC_PITCHRATE", "yaw": "MC_YAWRATE"}


class GainsError(KeyedFileError):
    """A refused gains file: ``"<file>: <key>: <reason>"`` (:class:`offboard.files.userfile.KeyedFileError`)."""


# ---- the run ---------------------------------------------------------------------------

def _weight_doc(spec: dict | None) -> dict | None:
    return None if spec is None else {k: float(v) for k, v in spec.items()}


def tune(cfg: TuningConfig, airframe=None, starts: int | None = None, seed: int | None = None,
         progress=None) -> dict:
    """Tune the three axes of a tuning file and analyse the result (sections 3.2.2, 6.1).

    Parameters
    ----------
    cfg : TuningConfig
    airframe : Airframe, optional
        Default: the one the file names.
    starts, seed : int, optional
        Override the file's multi-start count and seed.
    progress : callable, optional
        Called with ``(axis, AxisResult)`` after each axis.

    Returns
    -------
    dict
        The gains document (layout in the module docstring).
    """
    from offboard.control import lti
    from offboard.control.inner_loop import RatePID
    from offboard.control.outer_loop import kbar_to_kr
    from offboard.tuning.loops import inner_loop
    from offboard.tuning.robustness import bandwidth, loop_margins
    from offboard.tuning.synthesis import evaluate, tune_axis

    af = cfg.load_airframe() if airframe is None else airframe
    problems = cfg.problems(af)
    n_starts = cfg.starts if starts is None else int(starts)
    the_seed = cfg.seed if seed is None else int(seed)
    t0 = time.perf_counter()
    doc: dict[str, Any] = {}
    results = {}
    for axis in AXES:
        prob = problems[axis]
        res = tune_axis(prob, starts=n_starts, seed=the_seed, maxiter=cfg.maxiter)
        results[axis] = res
        if progress is not None:
            progress(axis, res)
    seconds = time.perf_counter() - t0

    for axis in AXES:
        prob, res, spec = problems[axis], results[axis], cfg.axes[axis]
        loop = inner_loop(prob.plant, res.gains)
        m = loop_margins(loop.L)
        bw = bandwidth(loop.S)
        Js = [s.J for s in res.starts if s.feasible]
        d: dict[str, Any] = {
            "Kp": res.gains.Kp, "Ki": res.gains.Ki, "Kd": res.gains.Kd, "N": res.gains.N,
            "J": res.J, "J_S": res.J_S,
        }
        if prob.W_R is not None:
            d["J_R"] = res.J_R
        d.update({
            "w_peak": res.w_peak,
            "feasible": bool(res.feasible),
            "starts_feasible": len(Js),
            "starts_spread": (max(Js) - min(Js)) / min(Js) if Js else math.nan,
            "gain_margin": m["gain_margin"], "gain_margin_db": m["gain_margin_db"],
            "w_pc": m["w_pc"], "phase_margin_deg": m["phase_margin_deg"], "w_gc": m["w_gc"],
            "delay_margin": m["delay_margin"], "stability_margin": m["stability_margin"],
            "bandwidth": bw["w_B"], "bandwidth_T": bw["w_BT"],
            "seconds": res.seconds,
        })
        d["W_S"] = _weight_doc(spec.W_S)
        if spec.W_R is not None:
            d["W_R"] = _weight_doc(spec.W_R)
        P = lti.ss(af.plants.matrices(axis))
        d["plant"] = {"A": np.asarray(P.A, float).tolist(), "B": np.asarray(P.B, float).tolist(),
                      "C": np.asarray(P.C, float).tolist(), "D": np.asarray(P.D, float).tolist(),
                      "rotor_tau": float(af.rotor_tau), "delay": float(af.delay) + cfg.extra_delay,
                      "pade_order": int(cfg.pade_order)}
        doc[axis] = d

    # outer loop: Table 6.3 or the rule, K_r = M K_bar (section 3.2.2), Prop. 3.3 separation
    kbar = []
    for axis in AXES:
        kb = cfg.axes[axis].K_bar
        if kb == "rule":
            if not math.isfinite(doc[axis]["bandwidth"]):
                raise ValueError(f"{axis}: K_bar = \"rule\" needs a finite inner bandwidth")
            kb = doc[axis]["bandwidth"] / cfg.separation
            doc[axis]["K_bar_rule"] = True
        kbar.append(float(kb))
    kr = kbar_to_kr(np.array(kbar))
    for i, axis in enumerate(AXES):
        d = doc[axis]
        d["K_bar"], d["K_r"] = kbar[i], float(kr[i])
        d["separation"] = d["bandwidth"] / kbar[i]
        d["separation_ok"] = bool(d["separation"] >= cfg.separation)

    # PX4: one derivative cutoff for all axes -> the smallest N; costs with it
    N_px4 = min(doc[a]["N"] for a in AXES)
    for axis in AXES:
        d = doc[axis]
        g = PIDGains(d["Kp"], d["Ki"], d["Kd"], N_px4)
        c = evaluate(problems[axis], g)
        d["J_px4"] = c["J_S"]
        if problems[axis].W_R is not None:
            d["J_R_px4"] = c["J_R"]
    i_lim = af.rate_gains()["i_limit"]
    pid = RatePID([doc[a]["Kp"] for a in AXES], [doc[a]["Ki"] for a in AXES],
                  [doc[a]["Kd"] for a in AXES], N_px4, dt=0.004, i_limit=i_lim, k=1.0)
    doc["px4"] = px4_params(pid.to_px4_params())

    doc["meta"] = {
        "tuning_file": cfg.source,
        "airframe": af.source,
        "airframe_name": af.name,
        "objective": cfg.objective,
        "starts": n_starts,
        "seed": the_seed,
        "separation_required": cfg.separation,
        "N_px4": N_px4,
        "seconds": seconds,
        "utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }
    try:
        from offboard import __version__
        doc["meta"]["version"] = __version__
    except ImportError:  # pragma: no cover
        pass
    return doc


def px4_params(params: dict) -> dict:
    """The rate-gain subset of PX4 parameters written to gains files and ``.params`` files.

    Keeps ``MC_{ROLL,PITCH,YAW}RATE_{P,I,D,K}`` and ``IMU_DGYRO_CUTOFF`` (Hz) from a
    ``RatePID.to_px4_params()`` dict, in that order; the feed-forward and integrator limits are
    left to the vehicle.
    """
    out = {}
    for prefix in _PX4_PREFIX.values():
        for s in ("P", "I", "D", "K"):
            out[f"{prefix}_{s}"] = float(params[f"{prefix}_{s}"])
    out["IMU_DGYRO_CUTOFF"] = float(params["IMU_DGYRO_CUTOFF"])
    return out


# ---- TOML writer / reader ---------------------------------------------------------------

_COMMENTS = {
    "Kp": "normalized torque per rad/s (PX4 MC_*RATE_P)",
    "Ki": "normalized torque per rad (PX4 MC_*RATE_I)",
    "Kd": "normalized torque per rad/s^2 (PX4 MC_*RATE_D)",
    "N": "rad/s, derivative filter of Kd s/(s/N + 1) (Table 6.2 'T_f')",
    "K_bar": "1/s, linearized outer gain (Table 6.3)",
    "K_r": "1/s, nonlinear outer gain K_r = M K_bar (section 3.2.2, Table 6.4)",
    "J": "||W_S^-1 S||_inf (3.77a), or the stacked norm for objective = stacked",
    "J_R": "||W_R^-1 R||_inf (3.77b), <= 1 is the constraint (3.79)",
    "J_px4": "J with PX4's common derivative cutoff (meta.N_px4)",
    "gain_margin_db": "dB, loop broken at the plant input",
    "phase_margin_deg": "deg",
    "delay_margin": "s",
    "bandwidth": "rad/s, |S| = -3 dB (sensitivity bandwidth w_B)",
    "bandwidth_T": "rad/s, |T| = -3 dB",
    "separation": "bandwidth / K_bar; Prop. 3.3 asks >= meta.separation_required",
    "IMU_DGYRO_CUTOFF": "Hz = N_px4 / (2 pi)",
}


def dumps_gains(doc: dict) -> str:
    """TOML text of a gains document (the tables ``[meta]``, the axes, ``[px4]``, then any other;
    comments on the units), by the one TOML writer :func:`offboard.files.userfile.dump_toml`.

    ``nan`` and ``inf`` are written as TOML's (an unbounded gain margin is ``inf``).
    """
    order = ["meta", *AXES, "px4"] + [k for k in doc if k not in ("meta", *AXES, "px4")]
    return dump_toml({k: doc[k] for k in order if k in doc},
                     header=["Gains of the hierarchical attitude controller, written by `offboard tune`",
                             "(thesis chapter 3: structured mixed-sensitivity H-inf tuning). SI units."],
                     key_comments=_COMMENTS)


def write_gains(doc: dict, path: str | Path) -> Path:
    """Write a gains document as TOML (parent folders created)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(dumps_gains(doc))
    return p


def read_gains(path: str | Path) -> dict:
    """Read and validate a gains file (for the flight config and ``offboard params push``).

    Returns
    -------
    dict
        The TOML document: ``doc["roll"]["Kp"]``, ..., ``doc["px4"]["MC_ROLLRATE_P"]``.

    Raises
    ------
    GainsError
        Missing file, bad TOML, a missing axis or key, or a non-finite / non-positive gain.
    """
    src = str(Path(path))
    doc = load_toml(src, "gains", GainsError)  # a regular file of at most 1 MiB, UTF-8, TOML
    return check_gains(doc, lambda key, reason: GainsError(src, key, reason))


def gains_of(doc: dict, axis: str) -> PIDGains:
    """The :class:`PIDGains` of one axis of a gains document."""
    t = doc[axis]
    return PIDGains(float(t["Kp"]), float(t["Ki"]), float(t["Kd"]), float(t["N"]))


def problem_from_gains(doc: dict, axis: str, **overrides):
    """Rebuild the synthesis problem of one axis from a gains file (gains fixed).

    The plant is ``[axis.plant]`` (A, B, C, D) with its rotor lag and Pade-approximated delay,
    the weights ``[axis.W_S]`` / ``[axis.W_R]``. Keyword ``overrides`` go to
    :class:`AxisProblem` (e.g. ``grid``).
    """
    from offboard.control import lti
    from offboard.tuning.config import weight_from_spec
    from offboard.tuning.loops import design_plant
    from offboard.tuning.synthesis import AxisProblem

    t = doc[axis]
    pl = t["plant"]
    G = lti.ss(np.array(pl["A"], float), np.array(pl["B"], float), np.array(pl["C"], float),
                   np.array(pl["D"], float))
    Pd = design_plant(G, float(pl["rotor_tau"]), float(pl["delay"]), int(pl["pade_order"]))
    g = gains_of(doc, axis)
    kw = dict(name=axis, plant=Pd, W_S=weight_from_spec(t["W_S"]),
              W_R=weight_from_spec(t["W_R"]) if "W_R" in t else None,
              bounds={n: (v, v) for n, v in zip(("Kp", "Ki", "Kd", "N"), g.as_tuple())})
    kw.update(overrides)
    return AxisProblem(**kw)


# ---- QGroundControl .params ------------------------------------------------------------

def write_qgc_params(params: dict, path: str | Path, vehicle_id: int = 1, component_id: int = 1) -> Path:
    """Write PX4 parameters as a QGroundControl ``.params`` file (Parameters > Tools > Load).

    The one ``.params`` writer, :func:`offboard.files.qgcparams.format_qgc_params`, every parameter a
    REAL32 (every rate-controller gain and ``IMU_DGYRO_CUTOFF`` is a float in PX4).

    Parameters
    ----------
    params : dict
        ``name -> value``.
    path : path
    vehicle_id, component_id : int
        MAVLink system and component of the autopilot (PX4: 1, 1).

    Raises
    ------
    ValueError
        A name that is not a PX4 parameter name (1-16 characters); nothing is written.
    """
    from offboard import __version__

    text = format_qgc_params(((n, v, PARAM_REAL32) for n, v in params.items()), vehicle_id, component_id,
                             version=f"rate gains from offboard tune {__version__}")
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(text)
    return p


def read_qgc_params(path: str | Path) -> dict:
    """Read a QGroundControl ``.params`` file: ``name -> (value, type, vehicle_id, component_id)``
    (:func:`offboard.files.qgcparams.read_qgc_params`; any refusal is a one-line ``ValueError``)."""
    return _read_qgc_params(path)


# ---- figures -----------------------------------------------------------------------------

def write_figures(doc: dict, folder: str | Path) -> list[Path]:
    """PNG figures like the thesis's 6.1-6.6 for every axis of a gains document.

    ``sensitivity_<axis>.png``: ``|S|`` and ``|T|`` against the bound ``|W_S|`` (dB);
    ``control_sensitivity_<axis>.png``: ``|R|`` (``w_v -> torque``) against ``|W_R|`` when given.

    Returns
    -------
    list of Path
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from offboard.tuning.loops import inner_loop

    out_dir = Path(folder)
    out_dir.mkdir(parents=True, exist_ok=True)
    w = np.logspace(-3, 4, 1200)
    s = 1j * w
    paths = []
    for axis in AXES:
        prob = problem_from_gains(doc, axis)
        loop = inner_loop(prob.plant, gains_of(doc, axis))
        S = np.asarray(loop.S(s)).ravel()
        R = np.asarray(loop.R(s)).ravel()
        WS = np.asarray(prob.W_S(s)).ravel()

        def db(x):
            return 20.0 * np.log10(np.abs(x))

        def save(fig, ax, name: str) -> None:
            ax.set_xlabel("frequency (rad/s)")
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(loc="lower right")
            fig.tight_layout()
            p = out_dir / f"{name}_{axis}.png"
            fig.savefig(p, dpi=110)
            plt.close(fig)
            paths.append(p)

        fig, ax = plt.subplots(figsize=(7, 4.2))
        ax.semilogx(w, db(S), label="|S| (w_v -> w_e)")
        ax.semilogx(w, db(1.0 - S), label="|T| (w_v -> w)", alpha=0.7)
        ax.semilogx(w, db(WS), "k--", label="|W_S| bound")
        d = doc[axis]
        ax.set_title(f"{axis}: sensitivity vs weight, J = {d['J']:.3f}\n"
                     f"Kp {d['Kp']:.3g}, Ki {d['Ki']:.3g}, Kd {d['Kd']:.3g}, N {d['N']:.4g}", fontsize=10)
        ax.set_ylabel("magnitude (dB)")
        ax.set_ylim(-90, 20)
        save(fig, ax, "sensitivity")

        fig, ax = plt.subplots(figsize=(7, 4.2))
        ax.semilogx(w, db(R), label="|R| (w_v -> torque)")
        title = f"{axis}: control sensitivity"
        if prob.W_R is not None:
            ax.semilogx(w, db(np.asarray(prob.W_R(s)).ravel()), "k--", label="|W_R| bound")
            title += f", J_R = {d['J_R']:.3f}"
        ax.set_title(title)
        ax.set_ylabel("magnitude (dB, normalized torque per rad/s)")
        save(fig, ax, "control_sensitivity")
    return paths
