"""Attitude conversions shared by every process (design.md §2).

Conventions: world frame NED, body frame FRD; ``R`` maps body to world,
``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (ZYX Euler, as MAVLink ATTITUDE); quaternions are
``(w, x, y, z)`` scalar first, as MAVLink's ``q`` fields, and describe the same body-to-world
rotation.  Plain Python floats and tuples: for 3-vectors and 3x3 matrices this is several
times faster than numpy per call, and the control loop makes many such calls.
"""
from __future__ import annotations

import math

Quat = tuple[float, float, float, float]
Mat3 = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]


def euler_to_quat(roll: float, pitch: float, yaw: float) -> Quat:
    """ZYX Euler angles (rad) to a unit quaternion (w, x, y, z)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def quat_to_euler(q: Quat) -> tuple[float, float, float]:
    """Unit quaternion (w, x, y, z) to ZYX Euler (roll, pitch, yaw), rad; pitch clamped at ±90°."""
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    s = 2 * (w * y - z * x)
    pitch = math.asin(max(-1.0, min(1.0, s)))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def quat_to_rotmat(q: Quat) -> Mat3:
    """Unit quaternion to the body-to-world rotation matrix R."""
    w, x, y, z = q
    return (
        (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def euler_to_rotmat(roll: float, pitch: float, yaw: float) -> Mat3:
    """R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return (
        (cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr),
        (sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr),
        (-sp, cp * sr, cp * cr),
    )


def rotmat_to_euler(R: Mat3) -> tuple[float, float, float]:
    """Inverse of :func:`euler_to_rotmat` (pitch clamped at ±90°)."""
    pitch = math.asin(max(-1.0, min(1.0, -R[2][0])))
    roll = math.atan2(R[2][1], R[2][2])
    yaw = math.atan2(R[1][0], R[0][0])
    return roll, pitch, yaw


def rotmat_to_quat(R: Mat3) -> Quat:
    """Rotation matrix to a unit quaternion with w >= 0 (Shepperd's method, stable everywhere)."""
    m00, m11, m22 = R[0][0], R[1][1], R[2][2]
    tr = m00 + m11 + m22
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = (0.25 * s, (R[2][1] - R[1][2]) / s, (R[0][2] - R[2][0]) / s, (R[1][0] - R[0][1]) / s)
    elif m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        q = ((R[2][1] - R[1][2]) / s, 0.25 * s, (R[0][1] + R[1][0]) / s, (R[0][2] + R[2][0]) / s)
    elif m11 > m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        q = ((R[0][2] - R[2][0]) / s, (R[0][1] + R[1][0]) / s, 0.25 * s, (R[1][2] + R[2][1]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        q = ((R[1][0] - R[0][1]) / s, (R[0][2] + R[2][0]) / s, (R[1][2] + R[2][1]) / s, 0.25 * s)
    return quat_normalize(q if q[0] >= 0 else (-q[0], -q[1], -q[2], -q[3]))


def quat_normalize(q: Quat) -> Quat:
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if not n > 0 or not math.isfinite(n):
        raise ValueError(f"cannot normalize quaternion {q!r}")
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def quat_multiply(a: Quat, b: Quat) -> Quat:
    """Hamilton product a ⊗ b (apply b first, then a, for body-to-world rotations)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def quat_conjugate(q: Quat) -> Quat:
    return (q[0], -q[1], -q[2], -q[3])


def attitude_error_rates(q: Quat, q_target: Quat, gain: float) -> tuple[float, float, float]:
    """Attitude P loop: body rates that turn q toward q_target, gain·(rotation vector of the error).

    q_err = q* ⊗ q_t is the error in body axes; 2·sign(w)·vec(q_err) is its rotation vector to
    first order (the sign picks the short way round).  The plant's autopilot flies quaternion targets
    with it, and the companion turns them into the nominal rates the same way (the profile's gain)."""
    e = quat_multiply(quat_conjugate(q), q_target)
    k = 2.0 * gain if e[0] >= 0.0 else -2.0 * gain
    return (k * e[1], k * e[2], k * e[3])


def wrap_pi(angle: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    w = (angle + math.pi) % (2 * math.pi) - math.pi
    # A tiny negative (angle + pi) makes the modulo round up to exactly 2*pi, giving +pi.
    return w if w < math.pi else -math.pi
