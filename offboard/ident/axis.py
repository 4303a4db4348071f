"""One axis identified end to end: delay, order, model, validation, band (pure, no I/O).

:func:`identify_axis` takes the commanded torque u, the measured rate y (and, when the log has
it, the external excitation r) sampled at ``dt`` and:

1. splits the record: the first ``1 - validation`` for estimation, the rest held out;
2. estimates the input delay by best fit over delays: the model is fitted for each candidate
   delay (whole samples from 0 up to ``max_delay`` and from -1 down to ``min_delay``, each way
   stopping 3 samples past the best, then quarter samples around the best) and the delay whose
   model simulates the held-out output best (VAF) wins, among the usable models (stable, with a
   continuous equivalent, minimum-phase: :func:`rhp_zeros`; all candidates when none is): on PX4
   SITL's ULog an input advanced past the feedback's lag was fitted with right-half-plane zeros
   (docs/identification.md, "Order and delay"). A NEGATIVE delay is an input logged
   late: the rotor outputs the autopilot reports (ACTUATOR_OUTPUT_STATUS, body-rate mode) reach
   the log about two control periods after the rate they act on (measured on the mock, 8 ms at
   250 Hz). The record is then re-aligned (the input advanced by whole samples, the rest a
   causal delay >= 0 in the model; :func:`_aligned`). Forcing a causal model on such a log
   biased PBSID's DC gain by -9.5 % (delay 0) to -57 % (one sample) on the shipped ident_roll
   flight; re-aligned, -0.4 % (tests/test_ident_skew.py);
3. fits the model with that delay (order from the singular values, or given; ``auto`` steps down
   past an unusable model, a non-minimum-phase one included);
4. validates on the held-out data: VAF and fit % of the simulated output (initial state fitted),
   whiteness of the one-step prediction residuals and their cross-correlation with the input
   (99 % bands);
5. a delete-one-segment jackknife over ``segments`` pieces of the estimation data gives the
   confidence band of the Bode (:func:`offboard.ident.validate.jackknife_band`);
6. with r: the empirical frequency response ``S_ry / S_ru`` and the coherence.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from offboard.ident import pbsid as _sid
from offboard.ident import validate as _val
from offboard.ident.blas import single_thread
from offboard.ident.models import DiscreteModel, IdentError, delay_input, fold_far_zeros

__all__ = ["AxisResult", "identify_axis", "fit_model", "fit_models", "fold_limit", "METHODS"]

METHODS = ("pbsid", "arx", "n4sid")


@dataclass
class AxisResult:
    """What :func:`identify_axis` found for one axis.

    Attributes
    ----------
    model : DiscreteModel
        Fitted on the estimation data.
    num, den : ndarray
        Continuous transfer function (descending powers of s) of the zero-order-hold equivalent,
        zeros beyond Nyquist folded into ``tf_delay`` (:func:`~offboard.ident.models.fold_far_zeros`).
    delay : float
        Input delay, s; negative when the input was logged late (module doc, step 2: the model's
        own ``model.delay`` is then the causal part, ``model.info["input_lead_s"]`` the rest).
    vaf, fit : float
        Simulation VAF and fit on the held-out data, %.
    whiteness, xcorr : dict
        Residual tests (:func:`offboard.ident.validate.whiteness`, ``cross_correlation_test``).
    delay_scan : list of (delay s, VAF %)
    w : ndarray
        Frequency grid of the Bode, rad/s.
    G : ndarray
        Model response on ``w``.
    band : dict
        Jackknife standard errors on ``w`` (``gain_db_se``, ``phase_deg_se``, ``z``).
    frf : dict or None
        Empirical response (``w``, ``G``, ``coherence``) when an excitation was given.
    seconds : float
        Wall time of the identification, s.
    order_vaf : dict
        Held-out VAF per order 1..4 (%).
    tf_delay : float
        Delay that goes with ``num, den`` (``delay`` plus the folded far zeros), s.
    members : list of (ndarray, ndarray)
        The jackknife's refitted models as continuous ``(num, den)`` (far zeros folded as for
        ``num, den``), one per segment left out (a refit without a continuous equivalent is
        skipped): the band's plants (:func:`offboard.tuning.robustness.band_plants`).
    """

    model: DiscreteModel
    num: np.ndarray
    den: np.ndarray
    delay: float
    vaf: float
    fit: float
    whiteness: dict
    xcorr: dict
    delay_scan: list
    w: np.ndarray
    G: np.ndarray
    band: dict
    frf: dict | None
    seconds: float
    order_vaf: dict = field(default_factory=dict)
    tf_delay: float = 0.0
    members: list = field(default_factory=list)

    @property
    def poles(self) -> np.ndarray:
        """Continuous poles, rad/s."""
        return np.roots(self.den)

    @property
    def dc_gain(self) -> float:
        return float(self.num[-1] / self.den[-1])


def fit_model(method: str, segments, dt: float, *, order="auto", delay: float = 0.0, p: int = 20) -> DiscreteModel:
    """Fit one model of ``method`` on ``segments`` (input NOT yet delayed) with input delay ``delay`` (s).

    ``order`` is the state dimension (``"auto"``: singular values for the subspace methods,
    1 for ARX); ARX uses ``na = nb = order``.
    """
    d = delay / dt
    segs = [(delay_input(u, d), y) for u, y in segments]
    if method == "pbsid":
        return _sid.pbsid(segs, dt, p=p, order=order, delay=delay)
    if method == "n4sid":
        return _sid.n4sid(segs, dt, i=p, order=order, delay=delay)
    if method == "arx":
        n = 1 if order == "auto" else int(order)
        return _sid.arx(segs, dt, na=n, nb=n, delay=delay)
    raise IdentError(f"unknown method {method!r} (one of {', '.join(METHODS)})")


def fit_models(method: str, segments, dt: float, orders, *, delay: float = 0.0, p: int = 20) -> dict:
    """:func:`fit_model` at each of ``orders`` (``order -> model``; an order that fails maps to its
    exception). PBSID shares one VARX and SVD between the orders (:func:`offboard.ident.pbsid.pbsid_orders`:
    the same models, one regression instead of one per order)."""
    orders = list(dict.fromkeys(orders))
    if method == "pbsid":
        d = delay / dt
        segs = [(delay_input(u, d), y) for u, y in segments]
        try:
            return _sid.pbsid_orders(segs, dt, [o for o in orders], p=p, delay=delay)
        except (IdentError, np.linalg.LinAlgError):
            pass  # one order out of range (or the VARX refused): order by order below, as fit_model
    out: dict = {}
    for o in orders:
        try:
            out[o] = fit_model(method, segments, dt, order=o, delay=delay, p=p)
        except (IdentError, np.linalg.LinAlgError) as exc:
            out[o] = exc
    return out


def fold_limit(den: np.ndarray, dt: float) -> float:
    """Zeros beyond this (rad/s) are folded into the delay: ``min(pi / dt, 5 max |pole|)``.

    Past the Nyquist frequency, or well above every pole, a zero of a torque -> rate model is a
    delay the model made into a zero (PX4 SITL yaw: +376 rad/s with poles 1.9 and 44 rad/s).
    """
    den = np.asarray(den, dtype=float)
    if den.size < 2:
        return math.pi / dt
    return min(math.pi / dt, 5.0 * float(np.max(np.abs(np.roots(den)))))


#: ``order = "auto"``: the singular values' order is replaced when another order 1..4 explains
#: the held-out data by more than this many VAF points better ...
ORDER_VAF_GAP = 5.0
#: ... by the lowest order within this many points of the best.
ORDER_VAF_SLACK = 2.0


def rhp_zeros(model: DiscreteModel) -> np.ndarray:
    """Right-half-plane zeros (rad/s) of the model's continuous transfer function, far zeros folded.

    The zeros beyond :func:`fold_limit` are a delay written as zeros and are folded into it
    (:func:`~offboard.ident.models.fold_far_zeros`); those left with ``Re > 0`` make the model
    non-minimum-phase. A torque -> rate plant has none (rigid body, rotor lag, the gyro's
    low-pass: docs/identification.md, "Order and delay"): such a zero is the fit explaining a delay,
    or the controller's reaction to the rate (an input advanced past the feedback's own lag),
    with a zero, and an odd number of real ones flips the first Markov parameter (the airframe
    loader's "negative gain"). Raises :class:`IdentError` when there is no continuous equivalent.
    """
    num, den = model.continuous_tf()
    num, den, _ = fold_far_zeros(num, den, fold_limit(den, model.dt))
    if num.size <= 1:
        return np.zeros(0, dtype=complex)
    z = np.roots(num)
    return z[z.real > 0.0]


def _usable(model: DiscreteModel) -> bool:
    """Stable, with a real continuous zero-order-hold equivalent, and minimum-phase (:func:`rhp_zeros`)."""
    if not model.is_stable():
        return False
    try:
        return rhp_zeros(model).size == 0
    except (IdentError, np.linalg.LinAlgError, ValueError):
        return False


def _sim_vaf(model: DiscreteModel, u: np.ndarray, y: np.ndarray) -> float:
    """Held-out simulation VAF, %; 0 for an unstable model."""
    if not model.is_stable():
        return 0.0
    try:
        ys = model.simulate(u - u.mean(), y - y.mean())
    except (np.linalg.LinAlgError, FloatingPointError, ValueError):
        return 0.0
    if not np.all(np.isfinite(ys)):
        return 0.0
    return _val.vaf(y - y.mean(), ys)


def _aligned(u: np.ndarray, y: np.ndarray, delay: float, dt: float) -> tuple[np.ndarray, np.ndarray, float, int]:
    """The record re-aligned for a candidate ``delay`` (s, may be negative): ``(u, y, model delay, lead)``.

    A negative delay is an input logged LATE (the rotor outputs of a row were applied before the
    row's rate; module doc, step 2): the input is advanced by ``lead = ceil(-delay / dt)`` whole
    samples (``u[lead:]`` against ``y[:N - lead]``) and the model keeps the rest, ``delay + lead dt
    >= 0``, as its causal input delay.
    """
    lead = int(math.ceil(-delay / dt - 1e-9)) if delay < 0.0 else 0
    if lead:
        u, y = u[lead:], y[:y.size - lead]
    return u, y, max(0.0, delay + lead * dt), lead


@single_thread()
def identify_axis(u, y, dt: float, *, r=None, method: str = "pbsid", order="auto", delay: float | None = None,
                  max_delay: float = 0.05, min_delay: float = -0.02, p: int = 20, validation: float = 0.3,
                  segments: int = 8, w: np.ndarray | None = None) -> AxisResult:
    """Identify ``G`` from u (commanded normalized torque) to y (rate, rad/s); see the module doc.

    Parameters
    ----------
    u, y : array_like, shape (N,)
        Samples at ``dt`` (s).
    r : array_like, optional
        The external excitation (for the empirical frequency response).
    method : {"pbsid", "arx", "n4sid"}
    order : int or "auto"
        ``"auto"``: the singular values' order (stepped down while unusable); if another order
        1..4 has a held-out VAF more than :data:`ORDER_VAF_GAP` points higher, the lowest order
        within :data:`ORDER_VAF_SLACK` of the best is identified instead (its own delay scan).
    delay : float, optional
        Input delay, s; None: estimated (best fit over delays from ``min_delay`` to ``max_delay``).
        Negative: the input is logged late (re-aligned, :func:`_aligned`).
    max_delay, min_delay : float
        Range of the delay scan, s. ``min_delay < 0`` lets the scan find an input logged late: the
        rotor outputs of ACTUATOR_OUTPUT_STATUS are logged two control periods (8 ms at 250 Hz)
        after the rate they act on, on the mock (tests/test_ident_skew.py); forcing a causal model
        on them biased PBSID's DC gain by -9 % to -57 %.
    p : int
        PBSID past window / N4SID block rows (samples).
    validation : float
        Held-out fraction at the end of the record.
    segments : int
        Jackknife pieces of the estimation data.
    w : ndarray, optional
        Bode grid, rad/s (default 0.3..Nyquist/2, 200 points).

    Runs with one BLAS thread (:func:`offboard.ident.blas.single_thread`: 15x faster on a loaded
    2-core machine).
    """
    t0 = time.perf_counter()
    u0 = np.asarray(u, dtype=float).reshape(-1)
    y0 = np.asarray(y, dtype=float).reshape(-1)
    if u0.size != y0.size:
        raise IdentError(f"torque and rate have different lengths ({u0.size} vs {y0.size})")
    if not 0.05 <= validation <= 0.6:
        raise IdentError(f"validation fraction must be in [0.05, 0.6], got {validation!r}")
    if not (math.isfinite(min_delay) and math.isfinite(max_delay) and min_delay <= max_delay):
        raise IdentError(f"need a finite min_delay <= max_delay, got {min_delay!r}, {max_delay!r}")
    N0 = u0.size
    kmin = int(math.floor(min_delay / dt + 1e-9))
    if N0 - max(0, -kmin) < int(math.ceil(10 * p / (1 - validation))):
        raise IdentError(f"too few samples: {N0} at {1.0 / dt:.0f} Hz ({N0 * dt:.1f} s); "
                         f"need at least {int(math.ceil(10 * p / (1 - validation)))}")

    def split(dl: float):
        ua, ya, dm, lead = _aligned(u0, y0, dl, dt)
        n_est = int(round(ua.size * (1.0 - validation)))
        return ua[:n_est], ya[:n_est], ua[n_est:], ya[n_est:], dm

    def score(dl: float) -> tuple[float, DiscreteModel | None]:
        ue_, ye_, uv_, yv_, dm = split(dl)
        try:
            m = fit_model(method, [(ue_, ye_)], dt, order=order, delay=dm, p=p)
        except (IdentError, np.linalg.LinAlgError):
            return 0.0, None
        return _sim_vaf(m, uv_, yv_), m

    scan: list = []
    bad: list = []  # delays whose model is not a plant (_usable: unstable, no continuous equivalent, rhp_zeros)

    def scored(dl: float) -> float:
        v_, m_ = score(dl)
        scan.append((dl, v_))
        if m_ is None or not _usable(m_):
            bad.append(dl)
        return v_

    def best():
        # the best held-out VAF among the usable (stable, continuous, minimum-phase) models, if any
        # explains the data at all; a right-half-plane zero is a delay or the feedback's reaction
        # fitted as a zero (rhp_zeros)
        mp = [s_ for s_ in scan if s_[0] not in bad and s_[1] > 0.0]
        return max(mp or scan, key=lambda s_: s_[1])

    if delay is None:
        kmax = max(0, int(round(max_delay / dt)))
        kmin = min(kmin, kmax)
        # the held-out VAF against the delay rises to one peak and falls: start at 0, walk up and
        # down, each way stopping once the fit has fallen for 3 delays in a row past the best
        def walk(ks):
            best_v, falls = -1.0, 0
            for k in ks:
                v_k = scored(k * dt)
                if v_k > best_v:
                    best_v, falls = v_k, 0
                else:
                    falls += 1
                    if falls >= 3:
                        break

        walk(range(max(0, kmin), kmax + 1))
        if kmin < 0:
            walk(range(-1, kmin - 1, -1))
        kb = best()[0] / dt
        for q in (-0.75, -0.5, -0.25, 0.25, 0.5, 0.75):
            dk = kb + q
            if kmin <= dk <= kmax:
                scored(dk * dt)
        delay = best()[0]
        scan.sort()
    ue, ye, uv, yv, d_model = split(float(delay))
    n_est = ue.size
    est = [(ue, ye)]
    fits = fit_models(method, est, dt, [order, 1, 2, 3, 4], delay=d_model, p=p)
    if isinstance(fits[order], Exception):
        raise fits[order]
    model = fits[order]
    if order == "auto":
        # the singular values' order may give a pole on the negative real axis (no continuous
        # equivalent) or an unstable model: step down to the highest order that has neither
        n = model.order
        while n > 1 and not _usable(model):
            n -= 1
            model = fit_model(method, est, dt, order=n, delay=d_model, p=p)
            model.info["order_reduced_from"] = model.info.get("order_auto")
    model.info["input_lead_s"] = float(d_model - delay)
    if bad:
        model.info["unusable_delays_s"] = sorted(bad)
    order_vaf = {}
    for n in range(1, 5):
        order_vaf[n] = math.nan if isinstance(fits[n], Exception) else _sim_vaf(fits[n], uv, yv)
    if order == "auto":
        best = max((v_ for v_ in order_vaf.values() if math.isfinite(v_)), default=math.nan)
        mine = order_vaf.get(model.order, math.nan)
        if math.isfinite(best) and not best - ORDER_VAF_GAP <= (mine if math.isfinite(mine) else -math.inf):
            # the singular values' order explains the held-out data far worse than another
            # (PX4's measured rate: the rotor lag and the gyro's low-pass need order 2-4, the
            # singular values say 1; docs/identification.md): the lowest order within
            # ORDER_VAF_SLACK of the best, delay scanned again with it
            n_best = min(n for n, v_ in order_vaf.items() if math.isfinite(v_) and v_ >= best - ORDER_VAF_SLACK)
            try:
                res = identify_axis(u0, y0, dt, r=r, method=method, order=n_best, delay=None if scan else delay,
                                    max_delay=max_delay, min_delay=min_delay, p=p, validation=validation,
                                    segments=segments, w=w)
            except (IdentError, np.linalg.LinAlgError):
                res = None
            if res is not None and res.vaf > mine:
                res.model.info["order_auto"] = model.info.get("order_auto", model.order)
                res.model.info["order_by_vaf"] = {"from": model.order, "to": n_best, "order_vaf": order_vaf}
                res.seconds = time.perf_counter() - t0
                return res
    uvc, yvc = uv - uv.mean(), yv - yv.mean()
    if not model.is_stable():
        raise IdentError(f"{method} gave an unstable model (poles {', '.join(f'{z:.4g}' for z in model.poles())}); "
                         "try another order or more excitation")
    ysim = model.simulate(uvc, yvc)
    v, ft = _val.vaf(yvc, ysim), _val.fit_percent(yvc, ysim)
    e = yvc - model.predict(uvc, yvc)
    e = e[p:]
    wh = _val.whiteness(e)
    xc = _val.cross_correlation_test(e, uvc[p:])
    num, den = model.continuous_tf()
    num, den, extra = fold_far_zeros(num, den, fold_limit(den, dt))
    tf_delay = max(0.0, float(d_model) + extra)
    if w is None:
        w = np.logspace(math.log10(0.3), math.log10(0.5 * math.pi / dt), 200)
    G = model.freqresp(w)
    # jackknife over contiguous pieces of the estimation data
    edges = np.linspace(0, n_est, segments + 1).astype(int)
    pieces = [(ue[a:b], ye[a:b]) for a, b in zip(edges[:-1], edges[1:])]
    gs = []
    members = []
    for i in range(segments):
        try:
            mi = fit_model(method, pieces[:i] + pieces[i + 1:], dt, order=model.order, delay=d_model, p=p)
            gs.append(mi.freqresp(w))
        except (IdentError, np.linalg.LinAlgError):
            continue
        try:
            n_i, d_i = mi.continuous_tf()
            n_i, d_i, _ = fold_far_zeros(n_i, d_i, fold_limit(d_i, dt))
        except (IdentError, np.linalg.LinAlgError, ValueError):
            continue
        if np.all(np.isfinite(n_i)) and np.all(np.isfinite(d_i)):
            members.append((n_i, d_i))
    band = _val.jackknife_band(gs) if len(gs) >= 3 else {"gain_db_se": np.full(w.size, np.nan),
                                                          "phase_deg_se": np.full(w.size, np.nan), "z": _val.Z99}
    frf = None
    if r is not None:
        r = np.asarray(r, dtype=float).reshape(-1)
        if r.size == N0 and np.all(np.isfinite(r)) and float(np.std(r)) > 0.0:
            frf = _val.empirical_frf(r, u0, y0, dt, nperseg=min(1024, N0 // 4))
    return AxisResult(model=model, num=num, den=den, delay=float(delay), vaf=v, fit=ft, whiteness=wh, xcorr=xc,
                      delay_scan=scan, w=w, G=G, band=band, frf=frf, seconds=time.perf_counter() - t0,
                      order_vaf=order_vaf, tf_delay=tf_delay, members=members)
