"""Subspace and least-squares identification from closed-loop data: PBSID, ARX, N4SID.

All three take the data as a list of segments ``(u, y)`` (contiguous stretches of one
experiment or several; no regression row straddles a joint), the input already delayed by the
candidate input delay (:func:`offboard.ident.models.delay_input`), and return a
:class:`~offboard.ident.models.DiscreteModel`.

PBSID (predictor-based subspace identification), the basic algorithm of
A. Chiuso, "The role of vector autoregressive modeling in predictor-based subspace
identification", Automatica 43(6):1034-1048, 2007, as written in
J.-W. van Wingerden and M. Verhaegen, "Subspace identification of bilinear and LPV systems for
open- and closed-loop data", Automatica 45(2):372-381, 2009, and G. van der Veen,
J.-W. van Wingerden, M. Bergamasco, M. Lovera, M. Verhaegen, "Closed-loop subspace
identification methods: an overview", IET Control Theory Appl. 7(10):1339-1358, 2013 (sections
4.2-4.3; the PBSID toolbox's ``dordvarx`` / ``dmodx``). It is consistent in closed loop because
it estimates the one-step PREDICTOR, whose inputs ``z = [u; y]`` are both known, instead of the
output equation (whose noise is correlated with ``u`` through the controller):

1. VARX of past window p: ``y_k = sum_{j=1..p} C At^{j-1} Bt z_k-j + D u_k + e_k`` with
   ``At = A - K C``, ``Bt = [B - K D, K]``, least squares (``At^p ~ 0`` for p large enough).
2. ``Gamma_f K_p Z`` from the VARX coefficients: block row i is
   ``sum_{j=1..p-i} C At^{i+j-1} Bt z_k-j`` (the terms with ``At^{>= p}`` dropped).
3. SVD of ``Gamma_f K_p Z``; the order n from the singular values (or given); the state
   sequence ``X = S_n^{1/2} V_n^T``.
4. ``C, D`` from ``y_k = C x_k + D u_k + e_k``; then ``A, B, K`` from
   ``x_k+1 = A x_k + B u_k + K e_k`` (least squares).

ARX (Ljung 1999, section 4.2 and 7.3): ``A(q) y = B(q) u + e`` by least squares; consistent
only when the noise really is ``1/A(q)`` filtered white noise. N4SID: P. Van Overschee and
B. De Moor, "N4SID: subspace algorithms for the identification of combined
deterministic-stochastic systems", Automatica 30(1):75-93, 1994 (oblique projection, unit
weights, the state sequences at i and i+1); biased in closed loop (it assumes the future input
uncorrelated with the past noise).

Data are scaled to unit standard deviation (and the means removed per segment) before the
regressions, the model scaled back at the end.
"""

from __future__ import annotations

import numpy as np

from offboard.ident.models import DiscreteModel, IdentError

__all__ = ["pbsid", "pbsid_orders", "arx", "n4sid", "choose_order", "Segments"]

Segments = list  # list of (u, y) pairs of 1-D (SISO) or 2-D (N x m, N x l) arrays


def _prepare(segments, min_len: int):
    """Columns-as-samples arrays per segment, means removed, scaled; the scales."""
    segs = []
    for u, y in segments:
        u = np.asarray(u, dtype=float)
        y = np.asarray(y, dtype=float)
        u = u[:, None] if u.ndim == 1 else u
        y = y[:, None] if y.ndim == 1 else y
        if u.shape[0] != y.shape[0]:
            raise IdentError(f"input and output have different lengths ({u.shape[0]} vs {y.shape[0]})")
        if not (np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
            raise IdentError("non-finite samples in the data")
        if u.shape[0] >= min_len:
            segs.append((u - u.mean(axis=0), y - y.mean(axis=0)))
    if not segs:
        raise IdentError(f"no data segment is long enough (need at least {min_len} samples)")
    U = np.concatenate([s[0] for s in segs])
    Y = np.concatenate([s[1] for s in segs])
    su = U.std(axis=0)
    sy = Y.std(axis=0)
    if np.any(su <= 0.0) or np.any(sy <= 0.0):
        raise IdentError("the input or the output is constant: nothing to identify (was the axis excited?)")
    return [(u / su, y / sy) for u, y in segs], su, sy


def _unscale(A, B, C, D, K, su, sy):
    return A, B / su[None, :], C * sy[:, None], D * sy[:, None] / su[None, :], K / sy[None, :]


def choose_order(sv: np.ndarray, n_max: int = 8) -> int:
    """Order from the singular values: the largest gap ``log s_n - log s_n+1`` among ``n <= n_max``.

    Parameters
    ----------
    sv : ndarray
        Singular values, descending.
    n_max : int

    Returns
    -------
    int
    """
    s = np.asarray(sv, dtype=float)
    s = s[s > 0.0]
    k = min(n_max, s.size - 1)
    if k < 1:
        return 1
    gaps = np.log(s[:k]) - np.log(s[1:k + 1])
    return int(np.argmax(gaps)) + 1


def _lstsq(X: np.ndarray, Y: np.ndarray, ridge: float = 1e-10, gram: np.ndarray | None = None) -> np.ndarray:
    """``argmin_Th ||Y - Th X||`` (samples as columns), with a tiny relative ridge (``gram``: ``X X^T``, kept)."""
    G = X @ X.T if gram is None else gram.copy()
    G[np.diag_indices_from(G)] += ridge * (np.trace(G) / max(1, G.shape[0]))
    return np.linalg.solve(G, X @ Y.T).T


#: smallest s_min / s_max of the (scaled) VARX regressor accepted on noisy data
PE_MIN_RATIO = 1e-6


def _check_excitation(reg: np.ndarray, resid: np.ndarray, Y: np.ndarray, p: int,
                      gram: np.ndarray | None = None) -> None:
    """Refuse a VARX regression the data do not determine (tests/test_ident_pe.py).

    In closed loop the past inputs are a noise-free linear function of the past outputs and the
    reference: the regressor ``[z_k-p; ...; z_k-1]`` has full rank only if the reference is
    persistently exciting over the window ``p dt``. A band-limited reference (a smooth multisine)
    leaves it numerically singular (``s_min / s_max`` 2e-15 for 0.2-3 Hz at 250 Hz, p = 20,
    against 9e-4 for a PRBS), and the noise then decides the predictor: wrong models (poles on
    the negative real axis, unstable, DC -20 to -60 %). Exact (noise-free) data fit whatever the
    rank, so only a singular regressor with a residual that is not exact is refused.
    """
    lam = np.linalg.eigvalsh(reg @ reg.T if gram is None else gram)
    ratio = float(np.sqrt(max(lam[0], 0.0) / lam[-1])) if lam[-1] > 0 else 0.0
    exact = float(np.sum(resid * resid)) <= 1e-12 * float(np.sum(Y * Y))
    if ratio < PE_MIN_RATIO and not exact:
        raise IdentError(f"the excitation is not persistently exciting for a VARX of past window p = {p}: "
                         f"regressor s_min/s_max = {ratio:.1e} < {PE_MIN_RATIO:g} (in closed loop a smooth, "
                         "band-limited excitation leaves the input a function of the past rates); fly a PRBS "
                         "or a multisine reaching the Nyquist frequency")


def pbsid(segments: Segments, dt: float, *, p: int = 20, f: int | None = None, order: int | str = "auto",
          feedthrough: bool = False, delay: float = 0.0, n_max: int = 8) -> DiscreteModel:
    """PBSID of a discrete innovation-form model (module doc, Chiuso 2007).

    Parameters
    ----------
    segments : list of (u, y)
        Input (already delayed by ``delay``) and output samples at ``dt``.
    dt : float
        Sample period, s.
    p : int
        Past window of the VARX (samples); ``At^p`` must be small: p of about 3-5 times the
        closed-loop predictor's time constant in samples.
    f : int, optional
        Future window (block rows of ``Gamma_f K_p Z``), default ``p``.
    order : int or "auto"
        Model order, or chosen by :func:`choose_order` from the singular values.
    feedthrough : bool
        Estimate ``D`` (default: ``D = 0``, a strictly proper model: the input of sample k acts
        from sample k+1, as for a held input).
    delay : float
        Recorded in the model (s); the input must already be delayed by it.
    n_max : int
        Largest order ``"auto"`` considers.

    Returns
    -------
    DiscreteModel
        ``info``: ``singular_values``, ``p``, ``f``, ``order_auto`` (what the singular values say).
    """
    return pbsid_orders(segments, dt, [order], p=p, f=f, feedthrough=feedthrough, delay=delay, n_max=n_max)[order]


def pbsid_orders(segments: Segments, dt: float, orders, *, p: int = 20, f: int | None = None,
                 feedthrough: bool = False, delay: float = 0.0, n_max: int = 8) -> dict:
    """:func:`pbsid` at several ``orders`` (ints or ``"auto"``) from ONE VARX and SVD.

    Steps 1-2 of the module doc (the VARX, ``Gamma_f K_p Z`` and its SVD) do not depend on the
    order; only steps 3-4 are repeated per order. The models are those :func:`pbsid` gives
    one order at a time. An order out of range raises :class:`IdentError` as :func:`pbsid` does.

    Returns
    -------
    dict
        ``order -> DiscreteModel`` (keys as given).
    """
    f = p if f is None else int(f)
    if p < 1 or f < 1 or f > p:
        raise IdentError(f"need 1 <= f <= p, got p = {p}, f = {f}")
    segs, su, sy = _prepare(segments, min_len=p + 10)
    m, l = segs[0][0].shape[1], segs[0][1].shape[1]
    r = m + l
    # 1. VARX regression, rows k = p..N-1 of every segment
    Zs, Us, Ys, idx = [], [], [], []
    for u, y in segs:
        N = u.shape[0]
        z = np.hstack([u, y])  # N x r
        # Zp[:, k] = [z_{k-p}; ...; z_{k-1}]: the windows of p rows of z, block j = row k-p+j
        Zp = np.lib.stride_tricks.sliding_window_view(z[:N - 1], p, axis=0).transpose(2, 1, 0).reshape(p * r, N - p)
        Zs.append(Zp)
        Us.append(u[p:].T)
        Ys.append(y[p:].T)
        idx.append(N - p)
    Z = np.hstack(Zs) if len(Zs) > 1 else np.ascontiguousarray(Zs[0])
    U = np.hstack(Us)
    Y = np.hstack(Ys)
    reg = np.vstack([Z, U]) if feedthrough else Z
    if reg.shape[1] < 2 * reg.shape[0]:
        raise IdentError(f"too few samples ({reg.shape[1]}) for a VARX with p = {p} ({reg.shape[0]} parameters)")
    G = reg @ reg.T
    Th = _lstsq(reg, Y, gram=G)
    _check_excitation(reg, Y - Th @ reg, Y, p, gram=G)
    Xi = Th[:, :p * r]  # blocks j = 0..p-1 multiply z_{k-p+j}: coefficient M_q, q = p - j
    # 2. Gamma_f K_p Z, block row i = sum_{j=1..p-i} M_{i+j} z_{k-j}
    # M_q = Xi[:, (p - q) r : (p - q + 1) r]; z_{k-j} is block p - j of Zp
    LK = np.zeros((f * l, p * r))
    for i in range(f):
        for j in range(1, p - i + 1):
            q = i + j
            LK[i * l:(i + 1) * l, (p - j) * r:(p - j + 1) * r] = Xi[:, (p - q) * r:(p - q + 1) * r]
    O = LK @ Z
    # SVD of the wide O (f l x N) through the small Gram matrix O O^T = U S^2 U^T
    lam, Uo = np.linalg.eigh(O @ O.T)
    order_ = np.argsort(lam)[::-1]
    lam, Uo = np.clip(lam[order_], 0.0, None), Uo[:, order_]
    sv = np.sqrt(lam)
    with np.errstate(divide="ignore", invalid="ignore"):
        Vt = (Uo.T @ O) / np.where(sv > 0, sv, 1.0)[:, None]
    n_auto = choose_order(sv, n_max)
    out = {}
    for order in orders:
        n = n_auto if order == "auto" else int(order)
        if not 1 <= n <= min(f * l, sv.size):
            raise IdentError(f"order {n} out of range 1..{min(f * l, sv.size)}")
        X = np.sqrt(sv[:n])[:, None] * Vt[:n]
        # 3. C, D
        if feedthrough:
            CD = _lstsq(np.vstack([X, U]), Y)
            C, D = CD[:, :n], CD[:, n:]
        else:
            C = _lstsq(X, Y)
            D = np.zeros((l, m))
        E = Y - C @ X - D @ U
        # 4. A, B, K from x_k+1 within each segment
        Xn, Xc, Uc, Ec = [], [], [], []
        start = 0
        for N_ in idx:
            sl = slice(start, start + N_)
            Xs, Ush, Es = X[:, sl], U[:, sl], E[:, sl]
            Xn.append(Xs[:, 1:])
            Xc.append(Xs[:, :-1])
            Uc.append(Ush[:, :-1])
            Ec.append(Es[:, :-1])
            start += N_
        ABK = _lstsq(np.vstack([np.hstack(Xc), np.hstack(Uc), np.hstack(Ec)]), np.hstack(Xn))
        A, B, K = ABK[:, :n], ABK[:, n:n + m], ABK[:, n + m:]
        A, B, C, D, K = _unscale(A, B, C, D, K, su, sy)
        out[order] = DiscreteModel(A, B, C, D, K, float(dt), float(delay), "pbsid",
                                   {"singular_values": sv[:min(sv.size, 20)].tolist(), "p": p, "f": f,
                                    "order_auto": n_auto})
    return out


def arx(segments: Segments, dt: float, *, na: int = 1, nb: int = 1, delay: float = 0.0) -> DiscreteModel:
    """ARX by least squares, SISO: ``y_k + a_1 y_k-1 + ... = b_1 u_k-1 + ... + b_nb u_k-nb + e_k``.

    The input must already be delayed by ``delay`` (s); one sample of hold delay is built in
    (``b_0 = 0``). Returned in observer canonical form with ``K`` the ARX's noise model
    ``1/A(q)`` (predictor ``y^ = (1 - A) y + B u``).
    """
    n = max(na, nb)
    segs, su, sy = _prepare(segments, min_len=n + 10)
    rows, rhs = [], []
    for u, y in segs:
        u, y = u[:, 0], y[:, 0]
        N = u.size
        cols = [-y[n - i:N - i] for i in range(1, na + 1)] + [u[n - i:N - i] for i in range(1, nb + 1)]
        rows.append(np.vstack(cols))
        rhs.append(y[n:][None, :])
    Th = _lstsq(np.hstack(rows), np.hstack(rhs))[0]
    a = np.zeros(n)
    b = np.zeros(n)
    a[:na] = Th[:na]
    b[:nb] = Th[na:]
    # observer canonical form of (b1 z^-1 + ...)/(1 + a1 z^-1 + ...)
    A = np.zeros((n, n))
    A[:, 0] = -a
    A[:n - 1, 1:] = np.eye(n - 1)
    B = b[:, None]
    C = np.zeros((1, n))
    C[0, 0] = 1.0
    D = np.zeros((1, 1))
    K = -a[:, None]  # (1 - A(q)) y enters the predictor: K = -a with A - K C having all poles at 0
    A, B, C, D, K = _unscale(A, B, C, D, K, su, sy)
    return DiscreteModel(A, B, C, D, K, float(dt), float(delay), "arx",
                         {"na": na, "nb": nb, "a": a.tolist(), "b": (b * sy[0] / su[0]).tolist()})


def n4sid(segments: Segments, dt: float, *, i: int = 20, order: int | str = "auto", delay: float = 0.0,
          n_max: int = 8) -> DiscreteModel:
    """N4SID (Van Overschee and De Moor 1994, oblique projection, unit weights), SISO or MIMO.

    ``O_i = Y_f /_{U_f} W_p`` with ``W_p = [U_p; Y_p]``; ``Gamma_i`` and the state sequence
    ``X_i`` from its SVD, ``X_i+1`` from ``O_i-1`` (one block row shifted); then
    ``[X_i+1; Y_i|i] = [A B; C D] [X_i; U_i|i]`` by least squares, ``D`` kept at 0 (strictly
    proper, as :func:`pbsid`); ``K`` from the residual covariances is not computed (zero).
    """
    segs, su, sy = _prepare(segments, min_len=2 * i + 10)
    m, l = segs[0][0].shape[1], segs[0][1].shape[1]

    def hankel(x, start, rows, cols):
        return np.vstack([x[start + k:start + k + cols].T for k in range(rows)])

    Up, Uf, Yp, Yf = [], [], [], []
    for u, y in segs:
        j = u.shape[0] - 2 * i + 1
        Up.append(hankel(u, 0, i, j))
        Uf.append(hankel(u, i, i, j))
        Yp.append(hankel(y, 0, i, j))
        Yf.append(hankel(y, i, i, j))
    Up, Uf, Yp, Yf = (np.hstack(x) for x in (Up, Uf, Yp, Yf))
    Wp = np.vstack([Up, Yp])

    def oblique(Yf_, Uf_, Wp_):
        Th = _lstsq(np.vstack([Wp_, Uf_]), Yf_)
        return Th[:, :Wp_.shape[0]] @ Wp_

    Oi = oblique(Yf, Uf, Wp)
    # shifted: past one block longer, future one block shorter
    Wp1 = np.vstack([Up, Uf[:m], Yp, Yf[:l]])
    Oi1 = oblique(Yf[l:], Uf[m:], Wp1)
    Us_, sv, Vt = np.linalg.svd(Oi, full_matrices=False)
    n_auto = choose_order(sv, n_max)
    n = n_auto if order == "auto" else int(order)
    Gam = Us_[:, :n] * np.sqrt(sv[:n])
    Gam1 = Gam[:-l]
    Xi = np.linalg.pinv(Gam) @ Oi
    Xi1 = np.linalg.pinv(Gam1) @ Oi1
    Yii = Yf[:l]
    Uii = Uf[:m]
    C = _lstsq(Xi, Yii)
    A_B = _lstsq(np.vstack([Xi, Uii]), Xi1)
    A, B = A_B[:, :n], A_B[:, n:]
    D = np.zeros((l, m))
    K = np.zeros((n, l))
    A, B, C, D, K = _unscale(A, B, C, D, K, su, sy)
    return DiscreteModel(A, B, C, D, K, float(dt), float(delay), "n4sid",
                         {"singular_values": sv[:min(sv.size, 20)].tolist(), "i": i, "order_auto": n_auto})
