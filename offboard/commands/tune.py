"""``offboard tune``: structured mixed-sensitivity H-infinity tuning of the gains (thesis chapter 3).

::

    offboard tune TUNING.toml [--out GAINS.toml] [--figures DIR] [--qgc FILE.params]
                              [--seed N] [--starts N] [--tradeoff R1,R2,...] [--bound]
    offboard tune --robustness GAINS.toml [--gain-range 0.7,1.3] [--pole-range 0.5,2] [--points 5]
    offboard tune --robustness GAINS.toml --band AIRFRAME.ident.json

The first form tunes the three rate loops of the tuning file (``tuning/antx.toml``), prints a
table of gains, costs, margins and the Proposition 3.3 separation, and writes the gains file,
the figures (|S| against |W_S|, |R| against |W_R|, like Figures 6.1-6.6) and a QGroundControl
parameter file. ``--tradeoff`` re-tunes with the control-effort bound ``max|R|`` set to each
value (``inf``: no bound) and prints J against the effort; ``--bound`` adds python-control's
full-order ``hinfsyn`` optimum of the stacked problem beside the structured one.
The second form evaluates a gains file over a grid of plant gain and pole factors; the third on
the plants of the identified model's 99 % jackknife confidence band (``offboard identify``'s
sidecar: the refits and their spread to the band, :func:`offboard.tuning.robustness.band_plants`),
exit 1 if a band plant's loop is unstable.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys

from offboard.cli import CommandError

__all__ = ["register", "run", "format_summary"]


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``tune`` subcommand to the ``offboard`` parser (see :mod:`offboard.cli`)."""
    p = subparsers.add_parser(
        "tune",
        help="mixed-sensitivity H-infinity tuning of the gains",
        description="Structured mixed-sensitivity H-inf tuning of the rate PID of each axis "
        "(thesis chapter 3, Table 6.1 weights): minimize ||W_S^-1 S||_inf subject to "
        "||W_R^-1 R||_inf <= 1; outer gains from the file (Table 6.3) or the bandwidth rule.",
    )
    p.add_argument("tuning", nargs="?", help="tuning file (TOML), e.g. tuning/antx.toml")
    p.add_argument("--out", metavar="GAINS.toml", help="write the gains file here")
    p.add_argument("--figures", metavar="DIR", help="write |S|/|W_S| and |R|/|W_R| PNG figures here")
    p.add_argument("--qgc", metavar="FILE", help="write a QGroundControl .params file of the PX4 rate gains")
    p.add_argument("--seed", type=int, help="override the file's multi-start seed")
    p.add_argument("--starts", type=int, help="override the file's number of starts")
    p.add_argument("--tradeoff", metavar="R1,R2,...",
                   help="sweep the flat control-effort bound max|R| (normalized torque per rad/s; "
                   "'inf' = none) and print J against it")
    p.add_argument("--bound", action="store_true",
                   help="also compute the full-order hinfsyn optimum of the stacked problem")
    p.add_argument("--robustness", metavar="GAINS.toml",
                   help="evaluate a gains file over plant gain / pole variations instead of tuning")
    p.add_argument("--gain-range", default="0.7,1.3", metavar="LO,HI", help="plant gain factors (default 0.7,1.3)")
    p.add_argument("--pole-range", default="0.5,2", metavar="LO,HI", help="plant pole factors (default 0.5,2)")
    p.add_argument("--points", type=int, default=5, help="grid points per factor (default 5)")
    p.add_argument("--band", metavar="AIRFRAME.ident.json",
                   help="with --robustness: evaluate the gains on the plants of the identified model's "
                   "99 %% jackknife confidence band (offboard identify's sidecar) instead of the grid")
    p.set_defaults(func=run)
    return p


def _range(text: str, name: str) -> tuple[float, float]:
    try:
        parts = [float(x) for x in text.split(",")]
    except ValueError:
        raise CommandError(f"{name}: expected LO,HI (two numbers), got {text!r}") from None
    if len(parts) != 2 or not all(math.isfinite(x) and x > 0.0 for x in parts) or parts[1] < parts[0]:
        raise CommandError(f"{name}: expected LO,HI with 0 < LO <= HI, got {text!r}")
    return parts[0], parts[1]


def format_summary(doc: dict) -> str:
    """The printed table of a gains document (one row per axis)."""
    from offboard.tuning.config import AXES

    cols = ("axis", "Kp", "Ki", "Kd", "N", "J", "J_R", "GM dB", "PM deg", "DM ms",
            "w_B", "K_bar", "K_r", "w_B/K_bar")
    lines = ["  ".join(f"{c:>9}" for c in cols)]
    for a in AXES:
        d = doc[a]
        sep = f"{d['separation']:.2f}" + ("" if d["separation_ok"] else "!")
        lines.append("  ".join([
            f"{a:>9}", f"{d['Kp']:9.4g}", f"{d['Ki']:9.4g}", f"{d['Kd']:9.3g}", f"{d['N']:9.4g}",
            f"{d['J']:9.4f}", f"{d.get('J_R', math.nan):9.4f}", f"{d['gain_margin_db']:9.2f}",
            f"{d['phase_margin_deg']:9.2f}", f"{1e3 * d['delay_margin']:9.2f}", f"{d['bandwidth']:9.3f}",
            f"{d['K_bar']:9.4g}", f"{d['K_r']:9.4g}", f"{sep:>9}"]))
    return "\n".join(lines)


def _run_robustness(args) -> int:
    import numpy as np

    from offboard.control import lti
    from offboard.tuning.config import AXES
    from offboard.tuning.gains import GainsError, gains_of, problem_from_gains, read_gains
    from offboard.tuning.robustness import format_robustness, robustness_grid

    if args.band:
        return _run_band(args)
    gr = _range(args.gain_range, "--gain-range")
    pr = _range(args.pole_range, "--pole-range")
    if args.points < 2:
        raise CommandError("--points must be >= 2")
    try:
        doc = read_gains(args.robustness)
    except GainsError as exc:
        raise CommandError(str(exc)) from None
    results = {}
    for axis in AXES:
        t = doc[axis]
        if "plant" not in t or "W_S" not in t:
            raise CommandError(f"{args.robustness}: {axis}: no [{axis}.plant] / [{axis}.W_S] table "
                               "(write the gains file with `offboard tune --out`)")
        pl = t["plant"]
        G = lti.ss(np.array(pl["A"], float), np.array(pl["B"], float), np.array(pl["C"], float),
                     np.array(pl["D"], float))
        prob = problem_from_gains(doc, axis)
        results[axis] = robustness_grid(G, gains_of(doc, axis), prob.W_S, prob.W_R, float(pl["rotor_tau"]),
                                        float(pl["delay"]), int(pl["pade_order"]), gr, pr, args.points)
    print(format_robustness(results, gr, pr))
    return 0


def _read_band(path: str) -> dict:
    """The ``axes`` of an ``AIRFRAME.ident.json`` with their nominal ``num, den`` and jackknife members."""
    import json

    from offboard.files.userfile import UserFileError, read_text

    try:
        doc = json.loads(read_text(path, "identification sidecar", limit=64 * 2**20))
    except UserFileError as exc:
        raise CommandError(str(exc)) from None
    except ValueError as exc:
        raise CommandError(f"{path}: not JSON: {exc}") from None
    axes = doc.get("axes") if isinstance(doc, dict) else None
    if not isinstance(axes, dict) or not axes:
        raise CommandError(f"{path}: key axes: missing (not an offboard identify .ident.json)")
    out = {}
    for axis, a in axes.items():
        jk = a.get("jackknife") if isinstance(a, dict) else None
        if not isinstance(jk, dict) or not jk.get("num"):
            raise CommandError(f"{path}: axes.{axis}.jackknife: missing (identified before the band's "
                               "plants were recorded: identify again)")
        try:
            nums = [[float(x) for x in v] for v in jk["num"]]
            dens = [[float(x) for x in v] for v in jk["den"]]
            num, den, z = [float(x) for x in a["num"]], [float(x) for x in a["den"]], float(jk["z"])
        except (KeyError, TypeError, ValueError) as exc:
            raise CommandError(f"{path}: axes.{axis}: malformed ({type(exc).__name__}: {exc})") from None
        if not all(math.isfinite(x) for v in nums + dens + [num, den] for x in v) or not math.isfinite(z):
            raise CommandError(f"{path}: axes.{axis}: a coefficient is not a finite number")
        out[axis] = {"num": num, "den": den, "members_num": nums, "members_den": dens, "z": z}
    return out


def _run_band(args) -> int:
    import numpy as np

    from offboard.control import lti
    from offboard.tuning.gains import GainsError, gains_of, problem_from_gains, read_gains
    from offboard.tuning.robustness import band_plants, format_band, robustness_band

    band = _read_band(args.band)
    try:
        doc = read_gains(args.robustness)
    except GainsError as exc:
        raise CommandError(str(exc)) from None
    results = {}
    for axis, b in band.items():
        t = doc.get(axis)
        if not isinstance(t, dict) or "plant" not in t or "W_S" not in t:
            raise CommandError(f"{args.robustness}: {axis}: no [{axis}.plant] / [{axis}.W_S] table "
                               "(write the gains file with `offboard tune --out`)")
        pl = t["plant"]
        G = lti.ss(np.array(pl["A"], float), np.array(pl["B"], float), np.array(pl["C"], float),
                     np.array(pl["D"], float))
        dc_g = float((G.D - G.C @ np.linalg.solve(G.A, G.B))[0, 0])
        dc_b = b["num"][-1] / b["den"][-1]
        if not abs(dc_g / dc_b - 1.0) < 0.01:
            raise CommandError(f"{args.robustness}: {axis}: the plant the gains were tuned on (DC gain {dc_g:.5g}) "
                               f"is not the identified model of {args.band} (DC gain {dc_b:.5g})")
        plants = band_plants(b["num"], b["den"], b["members_num"], b["members_den"], b["z"])
        prob = problem_from_gains(doc, axis)
        results[axis] = robustness_band(plants, gains_of(doc, axis), prob.W_S, prob.W_R, float(pl["rotor_tau"]),
                                        float(pl["delay"]), int(pl["pade_order"]))
    print(format_band(results, args.band))
    return 0 if all(r["all_stable"] for r in results.values()) else 1


def _run_tradeoff(args, cfg) -> int:
    import numpy as np

    from offboard.tuning.config import AXES
    from offboard.tuning.loops import frequency_responses
    from offboard.tuning.synthesis import Evaluator, tune_axis
    from offboard.tuning.weights import flat_weight

    values = []
    for tok in args.tradeoff.split(","):
        tok = tok.strip()
        try:
            v = float(tok)
        except ValueError:
            raise CommandError(f"--tradeoff: not a number: {tok!r}") from None
        if not v > 0.0:
            raise CommandError(f"--tradeoff: bounds must be > 0, got {tok!r}")
        values.append(v)
    problems = cfg.problems()
    starts = cfg.starts if args.starts is None else args.starts
    seed = cfg.seed if args.seed is None else args.seed
    print("  ".join(f"{c:>9}" for c in ("axis", "max|R|", "Kp", "Ki", "Kd", "N", "J", "max|R| got")))
    for axis in AXES:
        for v in values:
            prob = dataclasses.replace(problems[axis], W_R=None if math.isinf(v) else flat_weight(v))
            r = tune_axis(prob, starts=starts, seed=seed, maxiter=cfg.maxiter)
            ev = Evaluator(prob)
            rmax = float(np.abs(frequency_responses(ev.P, ev.s, r.gains.as_tuple())[1]).max())
            print("  ".join([f"{axis:>9}", f"{v:9.4g}", f"{r.gains.Kp:9.4g}", f"{r.gains.Ki:9.4g}",
                             f"{r.gains.Kd:9.3g}", f"{r.gains.N:9.4g}", f"{r.J:9.4f}", f"{rmax:9.4f}"]))
    return 0


def run(args) -> int:
    """Entry point of ``offboard tune`` (returns the exit code)."""
    if args.robustness:
        if args.tuning:
            raise CommandError("give either a tuning file or --robustness GAINS.toml, not both")
        return _run_robustness(args)
    if not args.tuning:
        raise CommandError("a tuning file is required (e.g. offboard tune tuning/antx.toml --out gains.toml), "
                           "or --robustness GAINS.toml")
    if args.starts is not None and args.starts < 1:
        raise CommandError("--starts must be >= 1")
    from offboard.tuning.config import AXES, TuningError, load_tuning
    from offboard.tuning.gains import tune, write_figures, write_gains, write_qgc_params

    try:
        cfg = load_tuning(args.tuning)
        if args.tradeoff:
            return _run_tradeoff(args, cfg)
        doc = tune(cfg, starts=args.starts, seed=args.seed)
    except TuningError as exc:
        raise CommandError(str(exc)) from None
    except RuntimeError as exc:
        raise CommandError(f"{args.tuning}: {exc}") from None
    print(f"tuned {', '.join(AXES)}: {doc['meta']['starts']} starts each, seed {doc['meta']['seed']}, "
          f"{doc['meta']['seconds']:.2f} s")
    print(format_summary(doc))
    bad = [a for a in AXES if not doc[a]["feasible"]]
    for a in bad:
        print(f"warning: {a}: no start met J_R <= 1 with a stable loop; loosen [{a}] W_R or the gain bounds",
              file=sys.stderr)
    sep = [a for a in AXES if not doc[a]["separation_ok"]]
    if sep:
        print(f"note: Prop. 3.3 separation below {cfg.separation:g}x on {', '.join(sep)} "
              "(inner bandwidth w_B / K_bar, marked !): the outer and inner loops are not decoupled")
    print(f"PX4: IMU_DGYRO_CUTOFF = {doc['px4']['IMU_DGYRO_CUTOFF']:.3f} Hz "
          f"(one cutoff for all axes: the smallest tuned N = {doc['meta']['N_px4']:.4g} rad/s)")
    if args.bound:
        _print_bound(cfg, doc)
    if args.out:
        print(f"wrote {write_gains(doc, args.out)}")
    if args.qgc:
        print(f"wrote {write_qgc_params(doc['px4'], args.qgc)}")
    if args.figures:
        paths = write_figures(doc, args.figures)
        print(f"wrote {len(paths)} figures to {args.figures}")
    return 0


def _print_bound(cfg, doc) -> None:
    from offboard.tuning.config import AXES
    from offboard.tuning.synthesis import full_order_bound, tune_axis

    problems = cfg.problems()
    print("full-order bound (hinfsyn, 2-DOF, stacked ||[W_S^-1 S; W_R^-1 R]||_inf):")
    for a in AXES:
        prob = problems[a]
        if prob.W_R is None:
            print(f"  {a}: no W_R: the stacked problem needs one")
            continue
        b = full_order_bound(prob.plant, prob.W_S, prob.W_R)["gamma"]
        st = tune_axis(dataclasses.replace(prob, objective="stacked"), starts=cfg.starts, seed=cfg.seed)
        print(f"  {a}: full order {b:.4f}, structured PID {st.J:.4f}, ratio {st.J / b:.4f}")
