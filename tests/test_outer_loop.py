"""Outer loops (2.23), Proposition 2.2 / (2.30) and the geodesic law (4.20)-(4.24).

Derivatives are checked against central finite differences along smooth trajectories
R(t), R_d(t) built from products of exponentials with analytic body rates and accelerations.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from offboard.control.outer_loop import (
    GeodesicOuterLoop,
    HierarchicalOuterLoop,
    OuterLoopOutput,
    Prop22Warning,
    check_prop22,
    geodesic_gain,
    geodesic_psi,
    kbar_to_kr,
    kr_to_kbar,
)
from offboard.control.so3 import expm_so3, hat, rotation_angle, vee

E3 = np.array([0.0, 0.0, 1.0])
I3 = np.eye(3)
K_FULL = np.array([[4.0, 1.0, 0.5], [1.0, 5.0, 0.2], [0.5, 0.2, 7.0]])  # symmetric, distinct eig


def smooth_trajectory(seed: int):
    """R(t) = R0 E1(f1(t)) E2(f2(t)) E3(f3(t)), E_i = expm(f_i S(n_i)), f_i sinusoids.

    Returns t -> (R, w, dw) with the body rate and acceleration in closed form:
    w = E3^T (E2^T n1 f1' + n2 f2') + n3 f3' and its derivative.
    """
    rng = np.random.default_rng(seed)
    R0 = expm_so3(rng.normal(size=3) * 2.0)
    n = rng.normal(size=(3, 3))
    n /= np.linalg.norm(n, axis=1)[:, None]
    amp = rng.uniform(0.5, 2.5, size=3)
    om = rng.uniform(0.5, 3.0, size=3)
    ph = rng.uniform(0.0, 2 * np.pi, size=3)

    def ev(t: float):
        f = amp * np.sin(om * t + ph)
        f1 = amp * om * np.cos(om * t + ph)
        f2 = -amp * om * om * np.sin(om * t + ph)
        E = [expm_so3(n[i] * f[i]) for i in range(3)]
        R = R0 @ E[0] @ E[1] @ E[2]
        a = E[1].T @ n[0] * f1[0]
        da = -f1[1] * hat(n[1]) @ E[1].T @ n[0] * f1[0] + E[1].T @ n[0] * f2[0]
        b = a + n[1] * f1[1]
        db = da + n[1] * f2[1]
        w = E[2].T @ b + n[2] * f1[2]
        dw = -f1[2] * hat(n[2]) @ E[2].T @ b + E[2].T @ db + n[2] * f2[2]
        return R, w, dw

    return ev


def test_trajectory_helper_rates_match_finite_differences():
    ev = smooth_trajectory(7)
    h = 1e-5
    for t in (0.2, 1.3, 2.9):
        R, w, dw = ev(t)
        Rp, wp, _ = ev(t + h)
        Rm, wm, _ = ev(t - h)
        np.testing.assert_allclose(vee(R.T @ (Rp - Rm) / (2 * h)), w, atol=1e-7)
        np.testing.assert_allclose((wp - wm) / (2 * h), dw, atol=1e-6)


def _laws():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", Prop22Warning)
        return {
            "hier_table64": HierarchicalOuterLoop([3.0, 3.0, 17.0]),
            "hier_full": HierarchicalOuterLoop(K_FULL),
            "geo_6.4": GeodesicOuterLoop(5.0, 3.0, 0.01),
            "geo_6.4_mask110": GeodesicOuterLoop(5.0, 3.0, 0.01, feedforward_mask=(1, 1, 0)),
            "geo_5.8_axis": GeodesicOuterLoop(2.0, 1.0, 0.01, axis=(1.0, -2.0, 0.5)),
            "geo_n2": GeodesicOuterLoop(2.0, 1.0, 0.01, n=2),
            "geo_classic": GeodesicOuterLoop(2.0, 1.0, 0.01, variable_k=False),
        }


LAWS = _laws()


@pytest.mark.parametrize("name", list(LAWS))
@pytest.mark.parametrize("seeds", [(1, 2), (3, 4), (5, 6)])
def test_analytic_derivatives_match_central_differences(name, seeds):
    """gamma_dot ((2.30) / corrected (4.23)) and dw_v (2.23b) vs central differences."""
    law = LAWS[name]
    evR, evD = smooth_trajectory(seeds[0]), smooth_trajectory(seeds[1])

    def out(t):
        R, w, _ = evR(t)
        return law(R, w, *evD(t))

    h = 1e-4
    worst_g = worst_v = 0.0
    for t in np.linspace(0.1, 3.0, 7):
        c, p, m = out(t), out(t + h), out(t - h)
        fd_g = (p.gamma - m.gamma) / (2 * h)
        fd_v = (p.w_v - m.w_v) / (2 * h)
        worst_g = max(worst_g, np.linalg.norm(c.gamma_dot - fd_g) / np.linalg.norm(fd_g))
        worst_v = max(worst_v, np.linalg.norm(c.dw_v - fd_v) / np.linalg.norm(fd_v))
    assert worst_g < 1e-5, worst_g
    assert worst_v < 1e-5, worst_v


def test_output_is_namedtuple_and_R_e_is_error():
    evR, evD = smooth_trajectory(11), smooth_trajectory(12)
    R, w, _ = evR(0.4)
    R_d, w_d, dw_d = evD(0.4)
    for law in LAWS.values():
        o = law(R, w, R_d, w_d, dw_d)
        assert isinstance(o, OuterLoopOutput)
        np.testing.assert_allclose(o.R_e, R_d.T @ R, atol=1e-15)
        # without feedforward w_v is the stabilizer alone
        o0 = law(R, w, R_d, np.zeros(3), np.zeros(3))
        np.testing.assert_array_equal(o0.w_v, o0.gamma)
        np.testing.assert_array_equal(o0.dw_v, o0.gamma_dot)


def test_hierarchical_matches_matrix_form_of_prop22_and_2_25():
    """gamma = -S^-1(skew(K R_e)) and gamma' = -S^-1(skew(K R_e')) (2.25), R_e' = R_e S(u)."""
    evR, evD = smooth_trajectory(21), smooth_trajectory(22)
    law = LAWS["hier_full"]
    for t in (0.3, 1.7):
        R, w, _ = evR(t)
        R_d, w_d, dw_d = evD(t)
        o = law(R, w, R_d, w_d, dw_d)
        R_e = R_d.T @ R
        u = w - R_e.T @ w_d
        sk = lambda A: 0.5 * (A - A.T)  # noqa: E731
        np.testing.assert_allclose(o.gamma, -vee(sk(K_FULL @ R_e)), atol=1e-13)
        np.testing.assert_allclose(o.gamma_dot, -vee(sk(K_FULL @ R_e @ hat(u))), atol=1e-12)
        np.testing.assert_allclose(
            o.dw_v, o.gamma_dot - hat(u) @ R_e.T @ w_d + R_e.T @ dw_d, atol=1e-12
        )


def _geodesic_matrix_terms(law: GeodesicOuterLoop, R, w, R_d, w_d):
    """Pieces of (4.20)-(4.24) written with numpy matrices, for the cross-checks."""
    a = law.axis
    P, Q = np.outer(a, a), I3 - np.outer(a, a)
    R_e = R_d.T @ R
    R_e_dot = R_e @ hat(w - R_e.T @ w_d)
    psi = 0.5 * (1.0 - a @ R_e @ a)
    psi_dot = -0.5 * a @ R_e_dot @ a
    n, kM, km = law.n, law.k_max, law.k_min
    k = kM * (1 - psi) ** n + km * psi**n
    k_dot = n * (-kM * (1 - psi) ** (n - 1) + km * psi ** (n - 1)) * psi_dot
    return a, P, Q, R_e, R_e_dot, k, k_dot


def test_geodesic_matches_4_20_and_corrected_4_23_and_printed_4_23_is_wrong():
    law = LAWS["geo_6.4"]
    evR, evD = smooth_trajectory(31), smooth_trajectory(32)
    h = 1e-4
    for t in (0.5, 1.5, 2.5):
        R, w, _ = evR(t)
        R_d, w_d, dw_d = evD(t)
        o = law(R, w, R_d, w_d, dw_d)
        a, P, Q, R_e, Rd_, k, k_dot = _geodesic_matrix_terms(law, R, w, R_d, w_d)
        k2 = law.k2
        S_gamma = k2 * (R_e.T @ P - P @ R_e) + k * Q @ (R_e.T - R_e) @ Q  # (4.20)
        np.testing.assert_allclose(S_gamma, -S_gamma.T, atol=1e-14)
        np.testing.assert_allclose(o.gamma, vee(S_gamma), atol=1e-13)
        S_fixed = (
            k2 * (Rd_.T @ P - P @ Rd_)
            + k * Q @ (Rd_.T - Rd_) @ Q
            + k_dot * Q @ (R_e.T - R_e) @ Q
        )
        np.testing.assert_allclose(o.gamma_dot, vee(S_fixed), atol=1e-12)
        # (4.23) as printed: k and k' swapped -> disagrees with the finite difference
        S_printed = (
            k2 * (Rd_.T @ P - P @ Rd_)
            + k * Q @ (R_e.T - R_e) @ Q
            + k_dot * Q @ (Rd_.T - Rd_) @ Q
        )
        Rp, wp, _ = evR(t + h)
        Rm, wm, _ = evR(t - h)
        fd = (law(Rp, wp, *evD(t + h)).gamma - law(Rm, wm, *evD(t - h)).gamma) / (2 * h)
        assert np.linalg.norm(vee(S_printed) - fd) / np.linalg.norm(fd) > 1e-2
        assert np.linalg.norm(o.gamma_dot - fd) / np.linalg.norm(fd) < 1e-5


def test_feedforward_mask_uav():
    """Section 6.2.4: mask (1, 1, 0) -> no yaw feedforward; at R = R_d, w = w_d: w_v = mask w_d."""
    rng = np.random.default_rng(3)
    R = expm_so3(rng.normal(size=3))
    w_d, dw_d = rng.normal(size=3), rng.normal(size=3)
    full = LAWS["geo_6.4"](R, w_d, R, w_d, dw_d)
    uav = LAWS["geo_6.4_mask110"](R, w_d, R, w_d, dw_d)
    np.testing.assert_allclose(full.gamma, 0.0, atol=1e-15)
    np.testing.assert_allclose(full.w_v, w_d, atol=1e-15)
    np.testing.assert_allclose(full.dw_v, dw_d, atol=1e-14)
    np.testing.assert_allclose(uav.w_v, [w_d[0], w_d[1], 0.0], atol=1e-15)
    np.testing.assert_allclose(uav.dw_v, [dw_d[0], dw_d[1], 0.0], atol=1e-14)
    hier = LAWS["hier_table64"](R, w_d, R, w_d, dw_d)
    np.testing.assert_allclose(hier.w_v, w_d, atol=1e-15)
    np.testing.assert_allclose(hier.dw_v, dw_d, atol=1e-14)


# ------------------------------------------------------------------ linearization
@pytest.mark.parametrize("K_r", [np.array([3.0, 3.0, 17.0]), K_FULL])
def test_gamma_R_linearizes_to_minus_Kbar_theta_e(K_r):
    """(3.28): gamma_R(expm(S(theta_e))) = -K_bar theta_e + O(|theta_e|^2), any R_d."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", Prop22Warning)
        law = HierarchicalOuterLoop(K_r)
    K_bar = kr_to_kbar(np.diag(K_r) if K_r.ndim == 1 else K_r)
    rng = np.random.default_rng(5)
    z = np.zeros(3)
    for _ in range(5):
        R_d = expm_so3(rng.normal(size=3) * 2)
        th = rng.normal(size=3)
        th *= 1e-6 / np.linalg.norm(th)
        g = law(R_d @ expm_so3(th), z, R_d, z, z).gamma
        assert np.linalg.norm(g + K_bar @ th) / np.linalg.norm(K_bar @ th) < 1e-5


def test_geodesic_linearization():
    """Small R_e = expm(S(theta)): gamma = -(k2 Q + 2 k_max P) theta ((4.20), k(0) = k_max)."""
    law = GeodesicOuterLoop(5.0, 3.0, 0.01, axis=(0.3, -0.4, 1.0))
    a = law.axis
    Kg = 5.0 * (I3 - np.outer(a, a)) + 2 * 3.0 * np.outer(a, a)
    rng = np.random.default_rng(9)
    z = np.zeros(3)
    for _ in range(5):
        th = rng.normal(size=3)
        th *= 1e-6 / np.linalg.norm(th)
        g = law(expm_so3(th), z, I3, z, z).gamma
        assert np.linalg.norm(g + Kg @ th) / np.linalg.norm(Kg @ th) < 1e-5


# -------------------------------------------------------------------------- gains
def test_kbar_to_kr_tables_6_3_and_6_4():
    np.testing.assert_array_equal(kbar_to_kr([10.0, 10.0, 3.0]), [3.0, 3.0, 17.0])
    np.testing.assert_array_equal(kr_to_kbar([3.0, 3.0, 17.0]), [10.0, 10.0, 3.0])
    # K_bar_i = (K_r,j + K_r,k) / 2 (section 3.1.2)
    np.testing.assert_allclose(kr_to_kbar([1.0, 2.0, 4.0]), [3.0, 2.5, 1.5])
    rng = np.random.default_rng(0)
    for _ in range(5):
        k = rng.normal(size=3)
        np.testing.assert_allclose(kr_to_kbar(kbar_to_kr(k)), k, atol=1e-13)
        A = rng.normal(size=(3, 3))
        A = A + A.T
        np.testing.assert_allclose(kbar_to_kr(kr_to_kbar(A)), A, atol=1e-13)
        np.testing.assert_allclose(np.diag(kbar_to_kr(np.diag(k))), kbar_to_kr(k), atol=1e-13)


def test_check_prop22():
    ok = check_prop22([2.0, 3.0, 4.0])
    assert ok.ok and not ok.warnings
    tab = check_prop22([3.0, 3.0, 17.0])  # Table 6.4: equal eigenvalues
    assert tab.ok and len(tab.warnings) == 1 and "distinct" in tab.warnings[0]
    np.testing.assert_allclose(tab.K_bar_eigenvalues, [3.0, 10.0, 10.0])
    nonsym = K_FULL.copy()
    nonsym[0, 1] += 0.5
    assert any("symmetric" in e for e in check_prop22(nonsym).errors)
    # K_bar = (1.25, 0.5, -0.25): tr(K_r) I - K_r not positive definite
    notpd = check_prop22([-1.0, 0.5, 2.0])
    assert any("positive definite" in e for e in notpd.errors)
    assert check_prop22(kbar_to_kr([10.0, 10.0, 0.0])).errors  # semidefinite is not enough
    assert check_prop22(np.ones((2, 2))).errors
    assert check_prop22([1.0, np.nan, 2.0]).errors


def test_hierarchical_constructor_raises_and_warns():
    with pytest.raises(ValueError, match="symmetric"):
        HierarchicalOuterLoop(np.array([[1.0, 0.5, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 3.0]]))
    with pytest.raises(ValueError, match="positive definite"):
        HierarchicalOuterLoop([-1.0, 0.5, 2.0])
    with pytest.warns(Prop22Warning, match="distinct"):
        law = HierarchicalOuterLoop([3.0, 3.0, 17.0])
    np.testing.assert_array_equal(law.K_bar, np.diag([10.0, 10.0, 3.0]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        HierarchicalOuterLoop(K_FULL)  # distinct eigenvalues: silent


# ----------------------------------------------------------------------- geodesic
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("axis", [(0.0, 0.0, 1.0), (1.0, 1.0, 0.0)])
def test_geodesic_reduced_attitude_moves_along_great_circle(seed, axis):
    """R_e' = R_e S(gamma): r_e = R_e a follows r_e' = k2 (a - (a.r_e) r_e) (4.16e).

    a . r_e = cos(theta) then solves x' = k2 (1 - x^2): x(t) = tanh(k2 t + atanh(x0)), it
    increases monotonically, r_e stays on the great circle through r_e(0) and a, and the
    full attitude converges to I.
    """
    law = GeodesicOuterLoop(2.0, 1.0, 0.01, axis=axis)  # (5.8)
    a = law.axis
    rng = np.random.default_rng(seed)
    R0 = expm_so3(rng.normal(size=3) * 1.5)
    while a @ R0 @ a > -0.5:  # start far from the goal (theta > 120 deg)
        R0 = expm_so3(rng.normal(size=3) * 2.5)
    z = np.zeros(3)

    def f(_t, y):
        R_e = y.reshape(3, 3)
        return (R_e @ hat(law(R_e, z, I3, z, z).gamma)).ravel()

    T = 12.0
    t = np.linspace(0.0, T, 1201)
    sol = solve_ivp(f, (0.0, T), R0.ravel(), t_eval=t, rtol=1e-10, atol=1e-12)
    assert sol.success
    Rs = sol.y.T.reshape(-1, 3, 3)
    r = Rs @ a
    x = r @ a
    assert np.all(np.diff(x) > -1e-12)
    nrm = np.cross(R0 @ a, a)
    nrm /= np.linalg.norm(nrm)
    assert np.max(np.abs(r @ nrm)) < 1e-8
    np.testing.assert_allclose(x, np.tanh(2.0 * t + np.arctanh(x[0])), atol=1e-7)
    assert rotation_angle(Rs[-1]) < 1e-4


def test_gain_k_of_psi_figure_5_5():
    """(4.21) with (5.8): n = 4 keeps k near k_min for theta in 110-180 deg; n = 2 does not."""
    k_max, k_min = 1.0, 0.01
    th = np.radians(np.linspace(110.0, 180.0, 141))
    k4 = geodesic_gain(geodesic_psi(th), k_max, k_min, 4)
    frac = (k4 - k_min) / (k_max - k_min)
    assert np.max(np.abs(frac)) < 0.015
    k2_110 = geodesic_gain(geodesic_psi(math.radians(110.0)), k_max, k_min, 2)
    assert (k2_110 - k_min) / (k_max - k_min) > 0.1
    assert geodesic_gain(0.0, k_max, k_min) == k_max
    assert geodesic_gain(1.0, k_max, k_min) == k_min
    # k is not monotonic: it dips below k_min, to k_max k_min / (k_max^(1/3) + k_min^(1/3))^3
    # at (1 - Psi) / Psi = (k_min / k_max)^(1/3) (about 130 deg), then rises to k_min at 180 deg
    th_all = np.linspace(0.0, np.pi, 18001)
    k_all = geodesic_gain(geodesic_psi(th_all), k_max, k_min)
    i = int(np.argmin(k_all))
    r = (k_min / k_max) ** (1.0 / 3.0)
    psi_star = 1.0 / (1.0 + r)
    np.testing.assert_allclose(geodesic_psi(th_all[i]), psi_star, atol=1e-3)
    np.testing.assert_allclose(
        k_all[i], k_max * k_min / (k_max ** (1 / 3) + k_min ** (1 / 3)) ** 3, rtol=1e-6
    )
    assert np.all(np.diff(k_all[: i + 1]) < 0.0) and np.all(np.diff(k_all[i:]) >= 0.0)
    th_all = th_all[::100]
    k_all = k_all[::100]
    law = GeodesicOuterLoop(2.0, k_max, k_min)
    np.testing.assert_allclose(law.k_of_angle(th_all), k_all)
    classic = GeodesicOuterLoop(2.0, k_max, k_min, variable_k=False)
    np.testing.assert_array_equal(classic.k_of_angle(th_all), np.full_like(th_all, k_max))


def test_geodesic_uses_k_of_psi_at_large_angle():
    """At theta = 150 deg about an axis tilted from a, the yaw-like term uses k(Psi), not k_max."""
    law = GeodesicOuterLoop(5.0, 3.0, 0.01)
    classic = GeodesicOuterLoop(5.0, 3.0, 0.01, variable_k=False)
    R_e = expm_so3(np.radians(150.0) * np.array([1.0, 0.0, 1.0]) / math.sqrt(2.0))
    z = np.zeros(3)
    g, gc = law(R_e, z, I3, z, z).gamma, classic(R_e, z, I3, z, z).gamma
    psi = 0.5 * (1 - E3 @ R_e @ E3)
    k = geodesic_gain(psi, 3.0, 0.01)
    av = E3 @ vee(0.5 * (R_e - R_e.T))
    # only the a-component differs, by -2 (k - k_max) (a . v)
    np.testing.assert_allclose(g[:2], gc[:2], atol=1e-14)
    np.testing.assert_allclose(g[2] - gc[2], -2.0 * (k - 3.0) * av, rtol=1e-12)


def test_geodesic_rejects_bad_parameters():
    with pytest.raises(ValueError):
        GeodesicOuterLoop(0.0, 1.0, 0.01)
    with pytest.raises(ValueError):
        GeodesicOuterLoop(1.0, 1.0, 0.01, axis=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError):
        GeodesicOuterLoop(1.0, 1.0, 0.01, feedforward_mask=(1.0, 1.0))
    with pytest.raises(ValueError):
        GeodesicOuterLoop(1.0, 1.0, 0.01, n=0.5)


def _matrix_form(law, R, w, R_d, w_d, dw_d):
    """(gamma, gamma_dot, w_v, dw_v) of (2.23) with gamma from Prop. 2.2 / (2.25) or from
    (4.20) / corrected (4.23), all written with numpy matrices."""
    R_e = R_d.T @ R
    q = R_e.T @ w_d
    u = w - q
    sk = lambda A: 0.5 * (A - A.T)  # noqa: E731
    if isinstance(law, HierarchicalOuterLoop):
        g = -vee(sk(law.K_r @ R_e))
        g_dot = -vee(sk(law.K_r @ R_e @ hat(u)))
        mask = np.ones(3)
    else:
        a, P, Q, R_e, Rd_, k, k_dot = _geodesic_matrix_terms(law, R, w, R_d, w_d)
        if not law.variable_k:
            k, k_dot = law.k_max, 0.0
        g = vee(law.k2 * (R_e.T @ P - P @ R_e) + k * Q @ (R_e.T - R_e) @ Q)
        g_dot = vee(law.k2 * (Rd_.T @ P - P @ Rd_) + k * Q @ (Rd_.T - Rd_) @ Q
                    + k_dot * Q @ (R_e.T - R_e) @ Q)
        mask = law.feedforward_mask
    return g, g_dot, g + mask * q, g_dot + mask * (-hat(u) @ q + R_e.T @ dw_d)


@pytest.mark.parametrize("name", list(LAWS))
def test_every_law_and_fast_path_matches_the_matrix_form(name):
    """The hot paths (diagonal K_r, axis e3) and the general ones against the matrix forms of
    Prop. 2.2 / (2.25) and (4.20) / corrected (4.23), with (2.23), over random states."""
    law = LAWS[name]
    rng = np.random.default_rng(41)
    worst = 0.0
    for _ in range(200):
        R, R_d = expm_so3(rng.normal(size=3) * 1.5), expm_so3(rng.normal(size=3) * 1.5)
        w, w_d, dw_d = rng.normal(size=(3, 3)) * 2.0
        o = law(R, w, R_d, w_d, dw_d)
        ref = _matrix_form(law, R, w, R_d, w_d, dw_d)
        for got, want in zip((o.gamma, o.gamma_dot, o.w_v, o.dw_v), ref):
            worst = max(worst, float(np.max(np.abs(got - want))))
        np.testing.assert_allclose(o.R_e, R_d.T @ R, atol=1e-15)
    assert worst < 1e-12, worst


@pytest.mark.parametrize("name", list(LAWS))
def test_sequence_inputs_and_independent_output_arrays(name):
    """Nested lists / tuples (the flight loop's quaternion rows and state tuples) give the
    same numbers as ndarrays; every field is its own writable array, fresh on each call."""
    law = LAWS[name]
    rng = np.random.default_rng(42)
    R, R_d = expm_so3(rng.normal(size=3)), expm_so3(rng.normal(size=3))
    w, w_d, dw_d = rng.normal(size=(3, 3))
    o = law(R, w, R_d, w_d, dw_d)
    o_seq = law(R.tolist(), tuple(w), tuple(map(tuple, R_d)), list(w_d), tuple(dw_d))
    shapes = {"w_v": (3,), "dw_v": (3,), "R_e": (3, 3), "gamma": (3,), "gamma_dot": (3,)}
    for f, shape in shapes.items():
        a, b = getattr(o, f), getattr(o_seq, f)
        assert type(b) is np.ndarray and b.shape == shape and b.dtype == np.float64
        assert b.flags.writeable
        np.testing.assert_array_equal(a, b)
    # writing into one field leaves the others and the next call untouched
    before = {f: getattr(o, f).copy() for f in shapes}
    o.w_v[:] = np.nan
    o.R_e[:] = np.nan
    for f in ("dw_v", "gamma", "gamma_dot"):
        np.testing.assert_array_equal(getattr(o, f), before[f])
    o2 = law(R, w, R_d, w_d, dw_d)
    for f in shapes:
        np.testing.assert_array_equal(getattr(o2, f), before[f])
