"""The plain-float fast paths of offboard/control/so3.py (issue 17: one float SO(3) kernel), checked
against the ndarray reference beside them (bit for bit where the operations are the same) and
against closed forms."""

import math

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from offboard.control import so3

rng = np.random.default_rng(17)


def _quats(n: int, denormalize: bool = True):
    """Random quaternions as tuples of Python floats, some off the unit sphere (as from a wire)."""
    out = []
    for _ in range(n):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        if denormalize:
            q *= rng.uniform(0.5, 2.0)
        out.append(tuple(q.tolist()))
    return out


def _bits(x) -> list:
    return [float(v).hex() for v in np.ravel(x)]


def test_quat_flat_and_rows_are_quat_to_rot_bit_for_bit():
    for q in _quats(500):
        ref = so3.quat_to_rot(q)
        assert _bits(so3.quat_flat(q)) == _bits(ref)
        assert _bits(so3.quat_to_rows(q)) == _bits(ref)
        assert isinstance(so3.quat_to_rows(q), list) and isinstance(so3.quat_to_rows(q)[0], list)
    # the zero quaternion (a broken sample) gives the identity, not ZeroDivisionError
    assert so3.quat_flat((0.0, 0.0, 0.0, 0.0)) == (1, 0, 0, 0, 1, 0, 0, 0, 1)


def test_unit_quat_flat_is_quat_flat_without_the_norm():
    for q in _quats(300):
        assert _bits(so3.unit_quat_flat(so3.quat_normalize(q))) == _bits(so3.quat_flat(q))
    for q in _quats(100, denormalize=False):
        assert np.allclose(np.reshape(so3.unit_quat_flat(q), (3, 3)), so3.quat_to_rot(q), atol=1e-15)


def test_rows_to_euler_is_rot_to_euler_bit_for_bit():
    for q in _quats(500):
        R = so3.quat_to_rot(q)
        ref = so3.rot_to_euler(R)
        assert _bits(so3.rows_to_euler(R.tolist())) == _bits(ref)
        assert _bits(so3.rows_to_euler(R)) == _bits(ref)  # an ndarray is read as floats
        assert all(type(v) is float for v in so3.rows_to_euler(R))
        assert _bits(so3.flat_to_euler(R.ravel().tolist())) == _bits(ref)
    # out of range by rounding: clamped; NaN stays NaN
    assert so3.rows_to_euler([[1.0, 0, 0], [0, 1.0, 0], [-1.0 - 1e-15, 0, 1.0]])[1] == math.pi / 2
    assert math.isnan(so3.rows_to_euler([[1.0, 0, 0], [0, 1.0, 0], [math.nan, 0, 1.0]])[1])


def test_quat_to_euler_is_rows_to_euler_of_quat_to_rows_bit_for_bit():
    for q in _quats(500):
        assert _bits(so3.quat_to_euler(q)) == _bits(so3.rows_to_euler(so3.quat_to_rows(q)))
    for roll, pitch, yaw in rng.uniform((-3, -1.5, -3), (3, 1.5, 3), size=(100, 3)):
        w, x, y, z = Rotation.from_euler("ZYX", (yaw, pitch, roll)).as_quat(scalar_first=True)
        assert np.allclose(so3.quat_to_euler((w, x, y, z)), (roll, pitch, yaw), atol=1e-12)


def test_quat_mul_conj_normalize_compose_rotations():
    for a, b in zip(_quats(200, denormalize=False), _quats(200, denormalize=False)):
        ab = so3.quat_mul(a, b)
        assert np.allclose(so3.quat_to_rot(ab), so3.quat_to_rot(a) @ so3.quat_to_rot(b), atol=1e-14)
        one = so3.quat_mul(a, so3.quat_conj(a))
        assert np.allclose(one, (1.0, 0.0, 0.0, 0.0), atol=1e-15)
    for q in _quats(100):
        n = so3.quat_normalize(q)
        assert abs(math.fsum(v * v for v in n) - 1.0) < 1e-15
        assert np.allclose(np.array(n) * np.linalg.norm(q), q, atol=1e-15)
    with pytest.raises(ZeroDivisionError):
        so3.quat_normalize((0.0, 0.0, 0.0, 0.0))


def test_quat_z_axis_is_the_third_column():
    for q in _quats(200, denormalize=False):
        assert np.allclose(so3.quat_z_axis(q), so3.quat_to_rot(q)[:, 2], atol=1e-15)


def test_quat_from_two_vectors_rotates_src_onto_dst():
    for _ in range(200):
        src, dst = rng.normal(size=3), rng.normal(size=3)
        q = so3.quat_from_two_vectors(tuple(src), tuple(dst))
        assert abs(np.linalg.norm(q) - 1.0) < 1e-15
        R = so3.quat_to_rot(q)
        assert np.allclose(R @ src / np.linalg.norm(src), dst / np.linalg.norm(dst), atol=1e-12)
        # the shortest rotation: its axis is normal to both vectors
        assert abs(np.dot(q[1:], src)) < 1e-12 and abs(np.dot(q[1:], dst)) < 1e-12
    # opposite vectors: a half turn about an axis normal to src (PX4's choice of axis)
    q = so3.quat_from_two_vectors((0.0, 0.0, 1.0), (0.0, 0.0, -2.0))
    assert q[0] == 0.0 and np.allclose(so3.quat_to_rot(q) @ (0.0, 0.0, 1.0), (0.0, 0.0, -1.0))


def test_rt_mul_flat_is_a_transpose_times_b():
    for _ in range(200):
        A, B = rng.normal(size=(3, 3)), rng.normal(size=(3, 3))
        out = so3.rt_mul_flat(tuple(A.ravel().tolist()), tuple(B.ravel().tolist()))
        assert np.allclose(np.reshape(out, (3, 3)), A.T @ B, rtol=0, atol=1e-14)
        # the attitude error R_e = R_d^T R of two rotations is a rotation
    R, R_d = Rotation.random(2, random_state=3).as_matrix()
    R_e = np.reshape(so3.rt_mul_flat(R_d.ravel().tolist(), R.ravel().tolist()), (3, 3))
    assert so3.is_rotation(R_e, 1e-14) and np.allclose(R_d @ R_e, R, atol=1e-14)


def test_logm_floats_is_logm_so3_bit_for_bit():
    for th in (1e-8, 0.3, 2.0, math.pi - 1e-4, math.pi):
        for _ in range(20):
            axis = rng.normal(size=3)
            R = so3.expm_so3(th * axis / np.linalg.norm(axis))
            out = so3.logm_floats(*R.ravel().tolist())
            assert type(out) is tuple and len(out) == 3
            assert _bits(out) == _bits(so3.logm_so3(R))


@pytest.mark.parametrize("th", [0.0, 1e-7, 3e-3, 9.99e-3, 1.001e-2, 0.4, 2.0, math.pi - 1e-3, 4.0])
def test_jacobian_coefficients_closed_forms_and_identities(th):
    s, cb, cj = so3.jacobian_coefficients(th * th)
    if th > 0.0:
        assert math.isclose(s, math.sin(th) / th, rel_tol=1e-12)
        h = math.sin(0.5 * th) / (0.5 * th)  # (1 - cos th) / th^2 = h^2 / 2, without the cancellation
        assert math.isclose(cb, 0.5 * h * h, rel_tol=1e-9)
        if th > 0.1:
            cj_ref = 1.0 / th**2 - (1.0 + math.cos(th)) / (2.0 * th * math.sin(th))
        else:  # its series, to th^4
            cj_ref = 1.0 / 12.0 + th**2 / 720.0 + th**4 / 30240.0
        assert math.isclose(cj, cj_ref, rel_tol=1e-9)
    else:
        assert (s, cb, cj) == (1.0, 0.5, 1.0 / 12.0)
    e = th * np.array((0.48, -0.6, 0.64))
    S = so3.hat(e)
    # expm(-S(e)) = I - s S + cb S^2
    assert np.allclose(np.eye(3) - s * S + cb * S @ S, expm(-S), atol=1e-12)
    # J_r^-1 = I + S / 2 + cj S^2 inverts the right Jacobian J_r = I - cb S + (1 - s) / th^2 S^2
    if th > 0.0:
        J_r = np.eye(3) - cb * S + (1.0 - s) / th**2 * S @ S
        assert np.allclose((np.eye(3) + 0.5 * S + cj * S @ S) @ J_r, np.eye(3), atol=1e-7)


def test_jacobian_coefficients_at_a_full_turn():
    s, cb, cj = so3.jacobian_coefficients((2.0 * math.pi) ** 2)
    assert abs(s) < 1e-15 and abs(cb) < 1e-15 and cj == 1.0 / (2.0 * math.pi) ** 2


def test_the_flight_controllers_helpers_are_the_kernels():
    """offboard/flight/controller.py's float helpers give the kernels' numbers (issue 17: the
    controller is to import these; until then they must agree bit for bit)."""
    from offboard.flight import controller

    for q in _quats(200):
        assert controller.quat_to_rows(q) == so3.quat_to_rows(q)
        assert controller.quat_to_euler(q) == so3.quat_to_euler(q)
        assert controller._quat_flat(q) == so3.quat_flat(q)
        R = so3.quat_to_rows(q)
        assert controller.rows_to_euler(R) == so3.rows_to_euler(R)
        m = so3.quat_flat(q)
        assert controller._logm_floats(*m) == so3.logm_floats(*m)
