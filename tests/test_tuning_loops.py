"""The linearized loops of chapter 3: the UAV rate loop (2.36)/(3.101) and Proposition 3.2."""

import math

import control
import numpy as np
import pytest

from offboard.control.inner_loop import RatePID
from offboard.control.outer_loop import kr_to_kbar
from offboard.tuning.loops import (PIDGains, closed_loop_matrix, design_plant, frequency_responses,
                                   inner_loop, pade_delay, rigid_body_classic, rigid_body_error)

ROLL = control.tf([450.71], [1.0, 2.648])
TABLE_6_2_ROLL = PIDGains(0.046, 0.038, 1e-3, 108.76)
W = np.logspace(-3, 4, 300)

# Chapter 5 data (section 5.1-5.2): J = diag(1, 2, 3), K_R, K_i, K_w per axis
J_RB = (1.0, 2.0, 3.0)
K_BAR = tuple(kr_to_kbar(np.array([1.0, 1.001, 0.999])))
K_I = (1.11, 1.665, 3.33)
K_W = (3.33, 1.665, 3.33)


def fr(sys, w=W):
    return np.asarray(sys(1j * w))


@pytest.mark.parametrize("i", range(3))
def test_prop_3_2_same_sensitivity_and_control_sensitivity(i):
    c = rigid_body_classic(J_RB[i], K_BAR[i], K_I[i], K_W[i])
    e = rigid_body_error(J_RB[i], K_BAR[i], K_I[i], K_W[i])
    fc, fe = fr(c), fr(e)
    # d -> theta_e, d -> theta_e,pt (the sensitivity) and d -> tau_c (control sensitivity)
    for k in range(3):
        assert np.max(np.abs(fc[k, 0] - fe[k, 0]) / np.maximum(np.abs(fc[k, 0]), 1e-12)) < 1e-9
    # minimal realizations: same poles, same transfer-function coefficients
    for k in range(3):
        tc = control.tf(control.minreal(c[k, 0], verbose=False))
        te = control.tf(control.minreal(e[k, 0], verbose=False))
        np.testing.assert_allclose(np.sort_complex(tc.poles()), np.sort_complex(te.poles()), rtol=1e-9)
        np.testing.assert_allclose(tc.num[0][0] / tc.den[0][0][0], te.num[0][0] / te.den[0][0][0],
                                   rtol=1e-9, atol=1e-12)
    # the classic sensitivity: -theta_e,pt / d = 1/(1 + L) -> 1 at high frequency, 0 at DC (integral)
    assert abs(fc[1, 0, -1] + 1.0) < 1e-3 and abs(fr(c[1, 0], np.array([1e-5])).ravel()[0]) < 1e-4


def test_prop_3_2_step_equals_initial_condition():
    # step d = n (classic) <=> free error dynamics from theta_e(0) = -n, w_e(0) = K_bar theta_e(0) (3.91b)
    Jx, Kb, Ki, Kw, n = 2.0, K_BAR[1], K_I[1], K_W[1], 0.3
    t = np.linspace(0.0, 10.0, 2001)
    rc = control.forced_response(rigid_body_classic(Jx, Kb, Ki, Kw), t, n * np.ones_like(t))
    re = control.initial_response(rigid_body_error(Jx, Kb, Ki, Kw), t, [-n, -Kb * n, 0.0])
    for k in (1, 2):  # theta_e,pt and tau_c
        assert np.max(np.abs(rc.outputs[k] - re.outputs[k])) < 1e-9


def test_printed_3_82_torque_is_not_equivalent():
    # (3.82) as printed drops J K_bar^2 theta_e: its d -> tau differs from the classic one
    c = rigid_body_classic(1.0, 1.0, 1.11, 3.33)
    p = rigid_body_error(1.0, 1.0, 1.11, 3.33, printed_torque=True)
    diff = np.abs(fr(c)[2, 0] - fr(p)[2, 0])
    assert diff.max() > 0.2 * np.abs(fr(c)[2, 0]).max()


def test_design_plant_lag_and_pade():
    P = design_plant(ROLL, rotor_tau=0.025)
    assert float(np.real(P(0j))) == pytest.approx(450.71 / 2.648, rel=1e-12)
    np.testing.assert_allclose(np.sort(P.poles().real), [-40.0, -2.648], rtol=1e-12)
    Pd = design_plant(ROLL, rotor_tau=0.025, delay=0.01, pade_order=3)
    w = np.logspace(-1, 1.5, 50)  # w T <= 0.32
    ratio = fr(Pd, w).ravel() / fr(P, w).ravel()
    np.testing.assert_allclose(np.abs(ratio), 1.0, rtol=1e-10)
    np.testing.assert_allclose(np.angle(ratio), -w * 0.01, atol=1e-6)
    assert np.all(np.abs(np.asarray(pade_delay(0.0)(1j * w))) == 1.0)


def test_inner_loop_identities_and_limits():
    P = design_plant(ROLL, 0.025)
    loop = inner_loop(P, TABLE_6_2_ROLL)
    S, R, T = fr(loop.S).ravel(), fr(loop.R).ravel(), fr(loop.T).ravel()
    Pj = fr(P).ravel()
    np.testing.assert_allclose(S + T, 1.0, atol=1e-12)
    np.testing.assert_allclose(T, Pj * R, rtol=1e-10)         # w = G u
    assert abs(fr(loop.S, np.array([1e-7])).ravel()[0]) < 1e-6    # integral action: S(0) = 0
    assert float(loop.R.D[0, 0]) == pytest.approx(0.046)      # R(inf) = Kp: D acts on the measurement only
    assert float(loop.S.D[0, 0]) == pytest.approx(1.0)
    # the loop transfer G (C1 + C2): S = (1 + G C2)/(1 + L)
    Lj = fr(loop.L).ravel()
    C2 = 1e-3 * 108.76 * 1j * W / (1j * W + 108.76)
    np.testing.assert_allclose(S, (1.0 + Pj * C2) / (1.0 + Lj), rtol=1e-9)


def test_fast_frequency_responses_match_interconnection():
    P = design_plant(ROLL, 0.025, 0.004, 2)
    g = (0.05, 0.1, 6e-4, 90.0)
    loop = inner_loop(P, PIDGains(*g))
    S, R = frequency_responses(fr(P).ravel(), 1j * W, g)
    np.testing.assert_allclose(S, fr(loop.S).ravel(), rtol=1e-9)
    np.testing.assert_allclose(R, fr(loop.R).ravel(), rtol=1e-9)
    M = closed_loop_matrix(np.asarray(P.A), np.asarray(P.B), np.asarray(P.C), g)
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(M)), np.sort_complex(loop.poles()), rtol=1e-8)


def test_loop_model_matches_the_flown_rate_pid():
    """The linear loop (Figure 3.4) is what RatePID (PX4 rate_control) flies: step of w_v."""
    P = design_plant(ROLL, 0.025)
    g = PIDGains(0.0523, 0.105, 5.7e-4, 108.76)
    dt, T_end, step = 1e-4, 0.6, 0.5
    pid = RatePID(g.Kp, g.Ki, g.Kd, g.N, dt=dt, i_limit=10.0, derivative="matched")
    Pd = control.c2d(P, dt, method="zoh")
    Ad, Bd, Cd = np.asarray(Pd.A), np.asarray(Pd.B).ravel(), np.asarray(Pd.C).ravel()
    x = np.zeros(Ad.shape[0])
    n = int(round(T_end / dt))
    w_sim = np.empty(n)
    for k in range(n):
        w = float(Cd @ x)
        w_sim[k] = w
        u = pid.update((step, 0.0, 0.0), (w, 0.0, 0.0))[0]
        x = Ad @ x + Bd * u
    t = np.arange(n) * dt
    w_lin = control.step_response(inner_loop(P, g).T, t).outputs.ravel() * step
    assert np.max(np.abs(w_sim - w_lin)) < 0.01 * step
    assert w_lin[-1] == pytest.approx(step, rel=0.02)


@pytest.mark.parametrize("bad", [dict(J=0.0), dict(K_bar=-1.0), dict(K_I=math.nan)])
def test_rigid_body_rejects_bad_gains(bad):
    args = dict(J=1.0, K_bar=1.0, K_I=1.0, K_w=1.0) | bad
    with pytest.raises(ValueError):
        rigid_body_classic(**args)
