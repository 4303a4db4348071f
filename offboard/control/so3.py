"""Rotation-group helpers on SO(3) used by every control law.

Conventions (see ``DESIGN.md``): a rotation matrix ``R`` maps body (FRD)
coordinates to world (NED) coordinates, its columns are the body axes
``[b1, b2, b3]`` resolved in the world frame (thesis section 2.2.1).
Quaternions are ``(w, x, y, z)``, scalar first, as MAVLink sends them, and
describe the same body-to-world rotation. Angles are in rad.

All functions are pure: they take and return ``numpy`` arrays (or floats)
and keep no state. Rotations are integrated with the exponential map, never
by adding matrices (thesis Appendix A.1).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "hat",
    "vee",
    "skew",
    "expm_so3",
    "rodrigues_coefficients",
    "logm_so3",
    "integrate_body",
    "integrate_world",
    "quat_to_rot",
    "rot_to_quat",
    "rot_to_euler",
    "euler_to_rot",
    "rot_z",
    "attitude_error_index",
    "rotation_angle",
    "is_rotation",
    # plain-float fast paths (tuples / nested lists of Python floats, no ndarray)
    "quat_mul",
    "quat_conj",
    "quat_normalize",
    "quat_z_axis",
    "quat_from_two_vectors",
    "unit_quat_flat",
    "quat_flat",
    "quat_to_rows",
    "quat_to_euler",
    "rows_to_euler",
    "flat_to_euler",
    "rot_to_quat_rows",
    "rt_mul_flat",
    "logm_floats",
    "jacobian_coefficients",
]

_I3 = np.eye(3)
_ndarray = np.ndarray
_array = np.array
_sqrt, _asin, _atan2 = math.sqrt, math.asin, math.atan2


def hat(w: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrix ``S(w)`` with ``S(w) v = w x v`` (Eq. (2.4)).

    Parameters
    ----------
    w : array_like, shape (3,)

    Returns
    -------
    ndarray, shape (3, 3), an element of so(3).
    """
    x, y, z = float(w[0]), float(w[1]), float(w[2])
    return np.array(((0.0, -z, y), (z, 0.0, -x), (-y, x, 0.0)))


def vee(S: np.ndarray) -> np.ndarray:
    """Inverse of :func:`hat`, ``S^-1``: the vector of a skew-symmetric matrix.

    Only the lower-triangular entries are read, so ``vee(skew(A))`` is the
    vector of the skew-symmetric part of any square ``A``.
    """
    return np.array((S[2, 1], S[0, 2], S[1, 0]), dtype=float)


def skew(A: np.ndarray) -> np.ndarray:
    """Skew-symmetric part ``skew(A) = (A - A^T) / 2`` (Eq. (3.21))."""
    return 0.5 * (A - A.T)


def vee_skew(A: np.ndarray) -> np.ndarray:
    """``S^-1(skew(A))`` without forming the skew matrix (hot-path helper)."""
    return 0.5 * np.array((A[2, 1] - A[1, 2], A[0, 2] - A[2, 0], A[1, 0] - A[0, 1]))


def rodrigues_coefficients(th2: float) -> tuple[float, float]:
    """``(a, b) = (sin th / th, (1 - cos th) / th^2)`` of Rodrigues' formula
    ``exp(S(w)) = I + a S + b S^2`` at ``th2 = |w|^2`` (plain floats): the one float kernel of the
    exponential map, :func:`expm_so3`'s and the rigid body's step
    (:func:`offboard.vehicles.multirotor._mul_expm`)."""
    if th2 < 1e-12:
        # Taylor series to second order keeps the error at O(th^3) ~ 1e-18.
        return 1.0 - th2 / 6.0, 0.5 - th2 / 24.0
    th = math.sqrt(th2)
    # (1 - cos th) / th^2 written without the cancellation of 1 - cos at small th:
    # the rounding error would otherwise repeat every step at constant rate.
    h = math.sin(0.5 * th) / (0.5 * th)
    return math.sin(th) / th, 0.5 * h * h


def expm_so3(w: np.ndarray) -> np.ndarray:
    """Exponential map ``exp(S(w))`` by Rodrigues' formula (Eq. (2.2), (3.2)).

    Parameters
    ----------
    w : array_like, shape (3,)
        Rotation vector, rad: axis ``w/|w|`` times angle ``|w|``.

    Returns
    -------
    ndarray, shape (3, 3), orthonormal with determinant 1 to rounding.
    """
    x, y, z = float(w[0]), float(w[1]), float(w[2])
    a, b = rodrigues_coefficients(x * x + y * y + z * z)
    # R = I + a S + b S^2, written out (S^2 = w w^T - th2 I).
    return np.array(
        (
            (1.0 - b * (y * y + z * z), b * x * y - a * z, b * x * z + a * y),
            (b * x * y + a * z, 1.0 - b * (x * x + z * z), b * y * z - a * x),
            (b * x * z - a * y, b * y * z + a * x, 1.0 - b * (x * x + y * y)),
        )
    )


def logm_so3(R: np.ndarray) -> np.ndarray:
    """Logarithm map: the rotation vector ``w`` with ``expm_so3(w) = R``.

    The angle is in ``[0, pi]``; at exactly ``pi`` the axis sign is arbitrary.
    """
    c = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    c = min(1.0, max(-1.0, c))
    th = math.acos(c)
    v = np.array((R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]))
    if th < 1e-6:
        return 0.5 * v
    if math.pi - th < 1e-6 or np.linalg.norm(v) < 1e-9:
        # Near a half turn: axis from the symmetric part, R = 2 n n^T - I.
        B = 0.5 * (R + _I3)
        i = int(np.argmax(np.diag(B)))
        n = B[:, i] / math.sqrt(max(B[i, i], 1e-300))
        n /= np.linalg.norm(n)
        if v @ n < 0.0:
            n = -n
        return th * n
    return th / (2.0 * math.sin(th)) * v


def integrate_body(R: np.ndarray, w: np.ndarray, dt: float) -> np.ndarray:
    """One exact step of ``R' = R S(w)`` (Eq. (2.3a), (2.37a)) for constant body rate ``w`` (rad/s) over ``dt`` (s)."""
    return R @ expm_so3(np.asarray(w) * dt)


def integrate_world(R: np.ndarray, w: np.ndarray, dt: float) -> np.ndarray:
    """One exact step of ``R' = S(w) R`` (Eq. (4.1a)) for constant world rate ``w`` (rad/s) over ``dt`` (s)."""
    return expm_so3(np.asarray(w) * dt) @ R


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion ``q = (w, x, y, z)`` (Eq. (A.3)).

    The quaternion is normalized first, so a slightly denormalized input from
    a MAVLink message still gives an element of SO(3).
    """
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        (
            (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
            (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
            (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
        )
    )


def rot_to_quat_rows(R) -> tuple[float, float, float, float]:
    """:func:`rot_to_quat` of a rotation given as rows of plain floats (nested sequences),
    as a tuple: the per-step form (no ndarray). Same method, same branches; the norm is taken
    with ``math.sqrt``, so results can differ from :func:`rot_to_quat` in the last bit."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
    t = r00 + r11 + r22
    if t > 0.0:
        s = 2.0 * math.sqrt(1.0 + t)
        q = (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s)
    elif r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        q = ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s)
    elif r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        q = ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
        q = ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s)
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0.0:
        n = -n
    return (w / n, x / n, y / n, z / n)


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` with ``w >= 0`` of a rotation matrix (Shepperd's method)."""
    t = R[0, 0] + R[1, 1] + R[2, 2]
    if t > 0.0:
        s = 2.0 * math.sqrt(1.0 + t)
        q = (0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s)
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = ((R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s)
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = ((R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = ((R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s)
    qv = np.array(q)
    qv /= np.linalg.norm(qv)
    return -qv if qv[0] < 0.0 else qv


def rot_to_euler(R: np.ndarray) -> tuple[float, float, float]:
    """Roll, pitch, yaw (rad) of ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (PX4's Tait-Bryan ZYX convention)."""
    pitch = math.asin(max(-1.0, min(1.0, -R[2, 0])))
    roll = math.atan2(R[2, 1], R[2, 2])
    yaw = math.atan2(R[1, 0], R[0, 0])
    return roll, pitch, yaw


def rot_z(yaw: float) -> np.ndarray:
    """Rotation by ``yaw`` (rad) about the world z axis (down in NED)."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array(((c, -s, 0.0), (s, c, 0.0), (0.0, 0.0, 1.0)))


def euler_to_rot(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """``Rz(yaw) Ry(pitch) Rx(roll)``, angles in rad (inverse of :func:`rot_to_euler`)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array(
        (
            (cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr),
            (sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr),
            (-sp, cp * sr, cp * cr),
        )
    )


def attitude_error_index(R_e: np.ndarray) -> float:
    """Attitude error index ``||R_e||_SO(3) = ||R_e - I||_F / 4`` (Eq. (5.3)).

    Taken on the error ``R_e = R_d^T R``. Since ``||R - I||_F^2 = 4 (1 - cos th)`` for a
    rotation of angle ``th``, the index is ``sqrt(1 - cos th) / 2`` and spans
    ``[0, 1/sqrt(2)] ~ [0, 0.707]``, not ``[0, 1]`` as printed (DESIGN.md, known misprints).
    """
    return 0.25 * float(np.linalg.norm(R_e - _I3))


def rotation_angle(R: np.ndarray) -> float:
    """Angle (rad, in ``[0, pi]``) of the rotation ``R``."""
    c = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    return math.acos(min(1.0, max(-1.0, c)))


def is_rotation(R: np.ndarray, tol: float = 1e-9) -> bool:
    """True when ``R^T R = I`` (Eq. (2.1)) and ``det R = 1`` to ``tol``."""
    R = np.asarray(R, dtype=float)
    return (
        R.shape == (3, 3)
        and float(np.max(np.abs(R.T @ R - _I3))) <= tol
        and abs(float(np.linalg.det(R)) - 1.0) <= tol
    )


# ------------------------------------------------------------------------------------------------
# Plain-float fast paths. The per-step code (the flight's Python law, the command filter, the mock's
# PX4 model) works on Python floats: a 3x3 matrix as 9 floats row by row ("flat") or as nested
# rows, a quaternion as a 4-tuple (w, x, y, z). Each helper is written once here, beside the
# ndarray reference above, and tests/test_so3.py checks it against that reference (bit for bit
# where the operations are the same) and against closed forms.
# ------------------------------------------------------------------------------------------------
def quat_mul(a, b) -> tuple[float, float, float, float]:
    """The Hamilton product ``a b`` of two quaternions ``(w, x, y, z)`` (the rotation ``a`` after ``b``)."""
    w0, x0, y0, z0 = a
    w1, x1, y1, z1 = b
    return (w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1, w0 * x1 + x0 * w1 + y0 * z1 - z0 * y1,
            w0 * y1 - x0 * z1 + y0 * w1 + z0 * x1, w0 * z1 + x0 * y1 - y0 * x1 + z0 * w1)


def quat_conj(q) -> tuple[float, float, float, float]:
    """The conjugate ``(w, -x, -y, -z)``: the inverse of a unit quaternion."""
    return (q[0], -q[1], -q[2], -q[3])


def quat_normalize(q) -> tuple[float, float, float, float]:
    """``q / |q|`` (a zero quaternion raises ZeroDivisionError)."""
    n = _sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def quat_z_axis(q) -> tuple[float, float, float]:
    """Third column of the rotation matrix of the unit quaternion ``q``: the body z axis in the
    world frame, with PX4's ``Dcm(q)`` entry ``w^2 - x^2 - y^2 + z^2`` (not ``1 - 2 (x^2 + y^2)``)."""
    w, x, y, z = q
    return (2.0 * (x * z + w * y), 2.0 * (y * z - w * x), w * w - x * x - y * y + z * z)


def quat_from_two_vectors(src, dst) -> tuple[float, float, float, float]:
    """PX4 ``Quaternion(src, dst)``: the shortest rotation taking the direction ``src`` to ``dst``
    (unit quaternion; for opposite vectors a half turn about an axis normal to ``src``)."""
    cr = (src[1] * dst[2] - src[2] * dst[1], src[2] * dst[0] - src[0] * dst[2],
          src[0] * dst[1] - src[1] * dst[0])
    dt = src[0] * dst[0] + src[1] * dst[1] + src[2] * dst[2]
    if math.sqrt(cr[0] ** 2 + cr[1] ** 2 + cr[2] ** 2) < 1e-5 and dt < 0.0:
        a = (abs(src[0]), abs(src[1]), abs(src[2]))
        if a[0] < a[1]:
            axis = (1.0, 0.0, 0.0) if a[0] < a[2] else (0.0, 0.0, 1.0)
        else:
            axis = (0.0, 1.0, 0.0) if a[1] < a[2] else (0.0, 0.0, 1.0)
        cr = (src[1] * axis[2] - src[2] * axis[1], src[2] * axis[0] - src[0] * axis[2],
              src[0] * axis[1] - src[1] * axis[0])
        w = 0.0
    else:
        w = dt + math.sqrt((src[0] ** 2 + src[1] ** 2 + src[2] ** 2)
                           * (dst[0] ** 2 + dst[1] ** 2 + dst[2] ** 2))
    return quat_normalize((w, cr[0], cr[1], cr[2]))


def unit_quat_flat(q) -> tuple[float, ...]:
    """The rotation matrix (Eq. (A.3)) of a quaternion ``(w, x, y, z)`` taken as unit (not
    normalized), as 9 floats row by row: the operations of :func:`quat_to_rot` after its norm."""
    w, x, y, z = q
    return (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))


def quat_flat(q) -> tuple[float, ...]:
    """:func:`quat_to_rot` as 9 floats row by row, normalized first (the same operations, hence the
    same bits); a zero quaternion gives the identity instead of raising."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    n = _sqrt(w * w + x * x + y * y + z * z) or 1.0
    return unit_quat_flat((w / n, x / n, y / n, z / n))


def quat_to_rows(q) -> list[list[float]]:
    """Rotation matrix (nested lists) of a quaternion ``(w, x, y, z)``, normalized first (Eq. (A.3)):
    :func:`quat_flat` in rows."""
    f = quat_flat(q)
    return [[f[0], f[1], f[2]], [f[3], f[4], f[5]], [f[6], f[7], f[8]]]


def rows_to_euler(R) -> tuple[float, float, float]:
    """Roll, pitch, yaw (rad) of ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (PX4's ZYX), nested rows or an
    ndarray: :func:`rot_to_euler` on Python floats (a NaN entry gives NaN, not a clamped angle)."""
    if type(R) is _ndarray:  # Python floats: indexing an array makes numpy scalars (slow)
        R = R.tolist()
    r20 = R[2][0]
    pitch = _asin(-1.0 if r20 > 1.0 else (1.0 if r20 < -1.0 else -r20))
    return _atan2(R[2][1], R[2][2]), pitch, _atan2(R[1][0], R[0][0])


def flat_to_euler(R) -> tuple[float, float, float]:
    """:func:`rows_to_euler` of a matrix given as 9 floats row by row (the same operations)."""
    r20 = R[6]
    return (_atan2(R[7], R[8]), _asin(-1.0 if r20 > 1.0 else (1.0 if r20 < -1.0 else -r20)),
            _atan2(R[3], R[0]))


def quat_to_euler(q) -> tuple[float, float, float]:
    """Roll, pitch, yaw (rad, PX4's ZYX) of a quaternion ``(w, x, y, z)``: Eq. (A.3), then the angles.

    The same floating-point operations as ``rows_to_euler(quat_to_rows(q))`` (hence the same
    bits), computing only the five matrix entries the angles need.
    """
    w, x, y, z = q[0], q[1], q[2], q[3]
    n = _sqrt(w * w + x * x + y * y + z * z) or 1.0
    w, x, y, z = w / n, x / n, y / n, z / n
    r20 = 2 * (x * z - w * y)
    pitch = _asin(-1.0 if r20 > 1.0 else (1.0 if r20 < -1.0 else -r20))
    return (_atan2(2 * (y * z + w * x), 1 - 2 * (x * x + y * y)), pitch,
            _atan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z)))


def rt_mul_flat(A, B) -> tuple[float, ...]:
    """``A^T B`` of two 3x3 matrices given as 9 floats row by row, row by row: the relative rotation
    (``R_e = R_d^T R`` of Eq. (2.21a) is ``rt_mul_flat(R_d, R)``)."""
    a00, a01, a02, a10, a11, a12, a20, a21, a22 = A
    b00, b01, b02, b10, b11, b12, b20, b21, b22 = B
    return (a00 * b00 + a10 * b10 + a20 * b20, a00 * b01 + a10 * b11 + a20 * b21,
            a00 * b02 + a10 * b12 + a20 * b22,
            a01 * b00 + a11 * b10 + a21 * b20, a01 * b01 + a11 * b11 + a21 * b21,
            a01 * b02 + a11 * b12 + a21 * b22,
            a02 * b00 + a12 * b10 + a22 * b20, a02 * b01 + a12 * b11 + a22 * b21,
            a02 * b02 + a12 * b12 + a22 * b22)


def logm_floats(*m: float) -> tuple[float, float, float]:
    """:func:`logm_so3` of a matrix given as 9 floats, row by row, as a tuple (the same call: the
    command filter's half-turn branch, which the compiled law calls back)."""
    return tuple(logm_so3(_array(((m[0], m[1], m[2]), (m[3], m[4], m[5]), (m[6], m[7], m[8])))).tolist())


def jacobian_coefficients(th2: float) -> tuple[float, float, float]:
    """``(s, cb, cj) = (sin th / th, (1 - cos th) / th^2, 1/th^2 - (1 + cos th) / (2 th sin th))`` at
    ``th2 = th^2`` (plain floats): with them ``expm(-S(e)) u = u - s e x u + cb e x (e x u)`` and
    the inverse right Jacobian ``J_r^-1(e) v = v + e x v / 2 + cj e x (e x v)`` (``th = |e|``), the
    command filter's remainders. Series below ``th2 = 1e-4``; at ``sin th = 0`` (a full turn)
    ``cj = 1 / th^2``. ``cb`` is written with ``1 - cos`` (as the compiled law), unlike
    :func:`rodrigues_coefficients`."""
    if th2 < 1e-4:
        return 1.0 - th2 / 6.0 * (1.0 - th2 / 20.0), 0.5 - th2 / 24.0, (1.0 + th2 / 60.0) / 12.0
    th = math.sqrt(th2)
    sn, cs = math.sin(th), math.cos(th)
    return sn / th, (1.0 - cs) / th2, (1.0 / th2 - (1.0 + cs) / (2.0 * th * sn) if abs(sn) > 1e-12 else 1.0 / th2)
