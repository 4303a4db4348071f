"""Stability margins, bandwidths and a plant-uncertainty grid for tuned rate loops.

* :func:`loop_margins`: gain, phase and delay margins of the loop transfer
  ``L = G (C1 + C2)`` broken at the plant input (the crossings python-control's
  ``stability_margins`` finds, located on a dense log grid and refined with ``brentq``: numpy
  and scipy.optimize only; ``tests/test_tuning_robustness.py`` compares the two).
* :func:`bandwidth`: the sensitivity bandwidth ``w_B`` (first frequency where ``|S|`` reaches
  ``1/sqrt 2`` from below) used for Proposition 3.3's separation check, and the complementary
  bandwidth ``w_BT`` (last frequency where ``|T| >= 1/sqrt 2``).
* :func:`robustness_grid`: worst ``J``, ``J_R`` and margins when the identified plant's gain and
  poles vary within bounds (``G(s) = k b / (s + p a)`` for the first-order default; in general
  ``A -> p A``, ``C -> k C``), the rotor lag and delay held nominal.
* :func:`band_plants`, :func:`robustness_band`: the same figures on the plants of an identified
  model's jackknife confidence band (``offboard identify``'s ``AIRFRAME.ident.json``).
"""

from __future__ import annotations

import itertools
import math

import numpy as np
from scipy.optimize import brentq, minimize_scalar

from offboard.control import lti
from offboard.tuning.loops import PIDGains, design_plant, inner_loop
from offboard.tuning.synthesis import AxisProblem, evaluate

__all__ = ["loop_margins", "bandwidth", "perturbed_plant", "robustness_grid", "format_robustness", "evaluate_plant",
           "band_plants", "robustness_band", "format_band"]

_INV_SQRT2 = 1.0 / math.sqrt(2.0)


#: frequency grid of :func:`loop_margins`, rad/s: log10 bounds and points (crossings between
#: neighbouring points are refined by brentq; 300 points per decade)
MARGIN_GRID = (-5.0, 7.0, 3601)


def _crossings(f, w: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Roots of the real function ``f`` of ``w`` between grid points where ``v = f(w)`` changes sign."""
    idx = np.nonzero(np.signbit(v[:-1]) != np.signbit(v[1:]))[0]
    return np.array([w[i] if v[i] == 0.0 else brentq(f, w[i], w[i + 1], xtol=1e-15, rtol=1e-15)
                     for i in idx], dtype=float)


def loop_margins(L) -> dict:
    """Gain, phase and delay margins of the loop ``1 + L`` (negative feedback).

    Every phase crossover (``L(jw)`` real and negative) and gain crossover (``|L| = 1``),
    as python-control's ``stability_margins(L, returnall=True)`` reports them, found on a log
    grid (:data:`MARGIN_GRID`) and refined with ``brentq``; a phase crossover at ``w = 0``
    (python-control reports one for loops with an integrator) is not a margin and is not
    looked for. The delay margin is ``min_i pm_i / w_gc,i`` over the gain crossovers (pm in
    rad, taken in ``[0, 2 pi)``): the smallest added delay that puts a closed-loop pole on the
    imaginary axis.

    Parameters
    ----------
    L : SISO system
        Loop transfer (:mod:`~offboard.control.lti` or python-control).

    Returns
    -------
    dict
        ``gain_margin`` (absolute, ``inf`` if no phase crossover), ``gain_margin_db``,
        ``w_pc`` (rad/s, nan if none), ``phase_margin_deg``, ``w_gc`` (rad/s),
        ``delay_margin`` (s), ``stability_margin`` (``min |1 + L|``).
    """
    w = np.logspace(*MARGIN_GRID[:2], int(MARGIN_GRID[2]))
    Lw = lti.freqresp(L, 1j * w)

    def at(x):
        return complex(lti.freqresp(L, np.array([1j * x]))[0])

    w180 = _crossings(lambda x: at(x).imag, w, Lw.imag)
    r180 = np.array([at(x) for x in w180], dtype=complex)
    keep = r180.real <= 0.0
    w180, r180 = w180[keep], r180[keep]
    wc = _crossings(lambda x: abs(at(x)) - 1.0, w, np.abs(Lw) - 1.0)
    rc = np.array([at(x) for x in wc], dtype=complex)
    with np.errstate(divide="ignore"):
        gm = 1.0 / np.abs(r180)
    pm = np.remainder(np.angle(rc, deg=True), 360.0) - 180.0
    if gm.size:
        k = int(np.argmin(np.abs(np.log(gm))))
        g, w_pc = float(gm[k]), float(w180[k])
    else:
        g, w_pc = math.inf, math.nan
    if pm.size:
        k = int(np.argmin(pm))
        p, w_gc = float(pm[k]), float(wc[k])
        dms = [math.radians(v % 360.0) / x for v, x in zip(pm, wc) if x > 0.0]
        dm = float(min(dms)) if dms else math.inf
    else:
        p, w_gc, dm = math.inf, math.nan, math.inf
    # min |1 + L|: the grid minimum, refined between its neighbours
    d = np.abs(1.0 + Lw)
    k = int(np.argmin(d))
    sm = float(d[k])
    if 0 < k < len(w) - 1:
        r = minimize_scalar(lambda lw: abs(1.0 + at(math.exp(lw))), method="bounded",
                            bounds=(math.log(w[k - 1]), math.log(w[k + 1])), options={"xatol": 1e-10})
        sm = min(sm, float(r.fun))
    return {
        "gain_margin": g,
        "gain_margin_db": 20.0 * math.log10(g) if math.isfinite(g) else math.inf,
        "w_pc": w_pc,
        "phase_margin_deg": p,
        "w_gc": w_gc,
        "delay_margin": dm,
        "stability_margin": sm,
    }


def bandwidth(S, w_min: float = 1e-4, w_max: float = 1e5, n: int = 2000) -> dict:
    """Sensitivity and complementary-sensitivity bandwidths of a loop (Prop. 3.3 check).

    ``w_B``: the lowest frequency at which ``|S(jw)|`` crosses ``1/sqrt 2`` from below (the
    loop tracks better than -3 dB up to it; the thesis reads Table 6.1's FREQ as this
    "sensitivity bandwidth"). ``w_BT``: the highest frequency at which ``|T| = |1 - S|``
    crosses ``1/sqrt 2`` from above. Both located on a log grid and refined with ``brentq``.

    Parameters
    ----------
    S : SISO system
        Sensitivity (:mod:`~offboard.control.lti` or python-control).

    Returns
    -------
    dict
        ``w_B``, ``w_BT`` (rad/s; nan when there is no crossing).
    """
    w = np.logspace(math.log10(w_min), math.log10(w_max), n)

    def mS(x):
        return float(np.abs(np.asarray(S(1j * x)).ravel()[0])) - _INV_SQRT2

    def mT(x):
        return float(np.abs(1.0 - np.asarray(S(1j * x)).ravel()[0])) - _INV_SQRT2

    s_vals = np.abs(np.asarray(S(1j * w)).ravel())
    t_vals = np.abs(1.0 - np.asarray(S(1j * w)).ravel())
    out = {}
    idx = np.nonzero((s_vals[:-1] < _INV_SQRT2) & (s_vals[1:] >= _INV_SQRT2))[0]
    out["w_B"] = float(brentq(mS, w[idx[0]], w[idx[0] + 1])) if idx.size else math.nan
    idx = np.nonzero((t_vals[:-1] >= _INV_SQRT2) & (t_vals[1:] < _INV_SQRT2))[0]
    out["w_BT"] = float(brentq(mT, w[idx[-1]], w[idx[-1] + 1])) if idx.size else math.nan
    return out


def perturbed_plant(plant, gain: float = 1.0, pole: float = 1.0) -> lti.StateSpace:
    """Identified plant with its gain scaled by ``gain`` and its poles by ``pole``.

    ``A -> pole A``, ``C -> gain C`` (``B``, ``D`` unchanged): for the default
    ``b / (s + a)`` this is ``gain b / (s + pole a)``.

    Parameters
    ----------
    plant : SISO system
    gain, pole : float
        Positive factors.
    """
    if not (gain > 0.0 and pole > 0.0):
        raise ValueError("gain and pole factors must be > 0")
    P = lti.ss(plant)
    return lti.ss(pole * P.A, P.B, gain * P.C, P.D)


def evaluate_plant(plant, gains: PIDGains, W_S, W_R, rotor_tau: float, delay: float, pade_order: int) -> dict:
    """Closed-loop stability, ``J`` (= ``J_S``), ``J_R`` and margins of ``gains`` on one plant.

    The design plant is ``plant`` with the rotor lag and delay (:func:`design_plant`), the loop
    closed by :func:`inner_loop`; an unstable loop has ``J = J_R = inf``, margins ``-inf`` and a
    zero delay margin.
    """
    Pd = design_plant(plant, rotor_tau, delay, pade_order)
    loop = inner_loop(Pd, gains)
    stable = loop.is_stable()
    row: dict = {"stable": stable}
    if stable:
        prob = AxisProblem(name="grid", plant=Pd, W_S=W_S, W_R=W_R,
                           bounds={g: (v, v) for g, v in zip(("Kp", "Ki", "Kd", "N"), gains.as_tuple())})
        c = evaluate(prob, gains)
        row.update(J=c["J_S"], J_R=c["J_R"])
        row.update(loop_margins(loop.L))
    else:
        row.update(J=math.inf, J_R=math.inf, gain_margin_db=-math.inf, phase_margin_deg=-math.inf,
                   delay_margin=0.0)
    return row


def band_plants(num, den, members_num, members_den, z: float) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """The plants of an identified model's jackknife confidence band, as ``(label, num, den)``.

    ``members`` are the delete-one-segment refits (:attr:`offboard.ident.axis.AxisResult.members`,
    the ``jackknife`` table of ``AIRFRAME.ident.json``). The jackknife covariance of the
    transfer-function coefficients ``c = (num padded to len(den), den[1:])`` (``den`` monic) is
    ``(M - 1)/M sum (c_i - c_bar)(c_i - c_bar)^T`` (Efron 1982, ch. 3), so ``c_0 + lam (c_i -
    c_bar)`` with ``lam = z sqrt(M - 1)`` spreads the members as far as ``z`` standard errors
    along the directions they span (the band's ``+-z`` sigma, ``z = 2.576`` for 99 %). Returned:
    ``nominal``, ``member i`` (the refits as fitted) and ``band i`` (spread to the band). Members
    of another order are left out.

    Parameters
    ----------
    num, den : sequence of float
        Nominal continuous transfer function, descending powers of ``s``.
    members_num, members_den : sequence of sequences
    z : float
        Band half-width in standard errors.
    """
    den0 = np.asarray(den, dtype=float)
    n = den0.size

    def coeffs(nu, de):
        de = np.asarray(de, dtype=float)
        nu = np.asarray(nu, dtype=float)
        if de.size != n or nu.size > n or not de[0]:
            return None
        nu, de = nu / de[0], de / de[0]
        return np.concatenate([np.pad(nu, (n - nu.size, 0)), de[1:]])

    def split(c):
        return np.trim_zeros(c[:n], "f") if np.any(c[:n]) else np.zeros(1), np.concatenate([[1.0], c[n:]])

    c0 = coeffs(num, den)
    if c0 is None:
        raise ValueError("nominal num longer than den")
    cs = [c for c in (coeffs(a, b) for a, b in zip(members_num, members_den)) if c is not None]
    out = [("nominal", *split(c0))]
    out += [(f"member {i + 1}", *split(c)) for i, c in enumerate(cs)]
    if len(cs) >= 2:
        cbar = np.mean(cs, axis=0)
        lam = float(z) * math.sqrt(len(cs) - 1)
        out += [(f"band {i + 1}", *split(c0 + lam * (c - cbar))) for i, c in enumerate(cs)]
    return out


def robustness_band(plants, gains: PIDGains, W_S, W_R, rotor_tau: float, delay: float, pade_order: int) -> dict:
    """:func:`evaluate_plant` on each of :func:`band_plants`; the worst over the ``band`` ones.

    Returns
    -------
    dict
        ``rows`` (label, ``dc_gain``, ``slow_pole`` rad/s, stable, J, J_R, margins), ``J_nominal``,
        ``J_worst`` (+ ``J_worst_label``) over every row, ``J_R_worst``, ``gm_db_min``,
        ``pm_deg_min``, ``dm_min``, ``all_stable``, ``dc_range`` and ``pole_range`` (min, max
        over the rows).
    """
    rows = []
    for label, nu, de in plants:
        P = lti.ss(lti.tf(nu, de))
        poles = np.roots(de)
        row = {"label": label, "dc_gain": float(nu[-1] / de[-1]) if de[-1] else math.inf,
               "slow_pole": float(np.max(poles.real)) if poles.size else math.nan}
        row.update(evaluate_plant(P, gains, W_S, W_R, rotor_tau, delay, pade_order))
        rows.append(row)
    worst = max(rows, key=lambda r: r["J"])
    jr = [r["J_R"] for r in rows if not math.isnan(r["J_R"])]
    return {
        "rows": rows, "J_nominal": rows[0]["J"], "J_worst": worst["J"], "J_worst_label": worst["label"],
        "J_R_worst": max(jr) if jr else math.nan,
        "gm_db_min": min(r["gain_margin_db"] for r in rows),
        "pm_deg_min": min(r["phase_margin_deg"] for r in rows),
        "dm_min": min(r["delay_margin"] for r in rows),
        "all_stable": all(r["stable"] for r in rows),
        "dc_range": (min(r["dc_gain"] for r in rows), max(r["dc_gain"] for r in rows)),
        "pole_range": (min(r["slow_pole"] for r in rows), max(r["slow_pole"] for r in rows)),
    }


def format_band(results: dict, source: str) -> str:
    """A printable table of :func:`robustness_band` results, one row per axis."""
    head = (f"gains over the identified model's 99 % jackknife band ({source}; the refits and their spread "
            "to the band; rotor lag and delay nominal)")
    cols = ("axis", "plants", "DC range", "pole range", "J nom", "J worst", "J_R worst", "GM min dB",
            "PM min deg", "DM min ms", "stable")
    lines = [head, "  ".join(f"{c:>12}" for c in cols)]
    for axis, r in results.items():
        lines.append("  ".join([
            f"{axis:>12}", f"{len(r['rows']):>12}", f"{'%.4g-%.4g' % r['dc_range']:>12}",
            f"{'%.3g..%.3g' % r['pole_range']:>12}", f"{r['J_nominal']:12.4f}", f"{r['J_worst']:12.4f}",
            f"{r['J_R_worst']:12.4f}", f"{r['gm_db_min']:12.2f}", f"{r['pm_deg_min']:12.2f}",
            f"{1e3 * r['dm_min']:12.2f}", f"{'all' if r['all_stable'] else 'NO':>12}"]))
    return "\n".join(lines)


def robustness_grid(plant, gains: PIDGains, W_S, W_R, rotor_tau: float, delay: float, pade_order: int,
                    gain_range=(0.7, 1.3), pole_range=(0.5, 2.0), points: int = 5) -> dict:
    """``J``, ``J_R`` and margins over a grid of plant gain and pole factors.

    For each ``(k, p)`` on a ``points x points`` grid (log-spaced, both ends and 1 included)
    the design plant is rebuilt from :func:`perturbed_plant` with the nominal rotor lag and
    delay, the loop closed with the given gains, and the costs (3.77) and margins computed.

    Parameters
    ----------
    plant : SISO system
        Identified plant (before rotor lag and delay).
    gains : PIDGains
    W_S, W_R : SISO weights (W_R may be None)
    rotor_tau, delay : float
        s.
    pade_order : int
    gain_range, pole_range : (float, float)
        Factor bounds, > 0.
    points : int
        Grid points per factor (>= 2).

    Returns
    -------
    dict
        ``rows`` (one dict per grid point: gain, pole, stable, J, J_R, margins) and the worst
        case: ``J_worst`` (+ its ``gain``/``pole``), ``J_R_worst``, ``gm_db_min``,
        ``pm_deg_min``, ``dm_min``, ``all_stable``; ``J_nominal``.
    """
    def axis_grid(lo, hi):
        g = set(np.geomspace(lo, hi, max(int(points), 2)).tolist())
        if lo <= 1.0 <= hi:
            g.add(1.0)
        return sorted(g)

    rows = []
    for k, p in itertools.product(axis_grid(*gain_range), axis_grid(*pole_range)):
        row = {"gain": k, "pole": p}
        row.update(evaluate_plant(perturbed_plant(plant, k, p), gains, W_S, W_R, rotor_tau, delay, pade_order))
        rows.append(row)
    worst = max(rows, key=lambda r: r["J"])
    nominal = [r for r in rows if r["gain"] == 1.0 and r["pole"] == 1.0]
    jr = [r["J_R"] for r in rows if not math.isnan(r["J_R"])]
    return {
        "rows": rows,
        "J_nominal": nominal[0]["J"] if nominal else math.nan,
        "J_worst": worst["J"], "J_worst_gain": worst["gain"], "J_worst_pole": worst["pole"],
        "J_R_worst": max(jr) if jr else math.nan,
        "gm_db_min": min(r["gain_margin_db"] for r in rows),
        "pm_deg_min": min(r["phase_margin_deg"] for r in rows),
        "dm_min": min(r["delay_margin"] for r in rows),
        "all_stable": all(r["stable"] for r in rows),
    }


def format_robustness(results: dict, gain_range, pole_range) -> str:
    """A printable table of :func:`robustness_grid` results, one row per axis."""
    head = (f"plant gain x [{gain_range[0]:g}, {gain_range[1]:g}], poles x [{pole_range[0]:g}, {pole_range[1]:g}]"
            " (rotor lag and delay nominal)")
    cols = ("axis", "J nom", "J worst", "at (k, p)", "J_R worst", "GM min dB", "PM min deg", "DM min ms", "stable")
    lines = [head, "  ".join(f"{c:>10}" for c in cols)]
    for axis, r in results.items():
        lines.append("  ".join([
            f"{axis:>10}", f"{r['J_nominal']:10.4f}", f"{r['J_worst']:10.4f}",
            f"{'(%.3g, %.3g)' % (r['J_worst_gain'], r['J_worst_pole']):>10}",
            f"{r['J_R_worst']:10.4f}", f"{r['gm_db_min']:10.2f}", f"{r['pm_deg_min']:10.2f}",
            f"{1e3 * r['dm_min']:10.2f}", f"{'all' if r['all_stable'] else 'NO':>10}"]))
    return "\n".join(lines)
