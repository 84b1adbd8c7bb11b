"""The paper's nominal cascaded controller (paper §III-B), with its sign slip fixed.

Position PD → thrust (eq:thrust) → desired R13, R23 → Ṙ13, Ṙ23 by a P law → p, q (eq:pq_cmd);
yaw by a P law.  The body-rate loop that turns (p, q, r) into torques belongs to the vehicle
(the plant's autopilot, or an ArduPilot/PX4 rate controller); :mod:`companion.law.bridge` models it.

Sign (design.md §3): the paper writes e = r − r_d with "positive definite" gains, which pushes the
vehicle away from the reference; we use e = r_d − r and positive gains.  The paper's yaw law
r_cmd = kψ(ψ − ψ_d) has the same slip; we use kψ·wrap(ψ_d − ψ).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from mavlink_msgs.attitude import Mat3, euler_to_rotmat, wrap_pi
from mavlink_msgs.profile import Control

from .state import Model, Vec3, VehicleState


@dataclass(frozen=True, slots=True)
class RateCommand:
    """What SET_ATTITUDE_TARGET (type_mask 128) carries, in SI: total thrust F (N) and body rates."""

    F: float
    p: float
    q: float
    r: float


def cascade_acceleration(state: VehicleState, r_d: Vec3, v_d: Vec3, a_d: Vec3, gains: Control) -> Vec3:
    """r̈_cmd = r̈_d + Kp e + Kd ė, e = r_d − r (sign fixed, design §3)."""
    kp, kd = gains.kp, gains.kd
    return tuple(a_d[i] + kp[i] * (r_d[i] - state.pos[i]) + kd[i] * (v_d[i] - state.vel[i]) for i in range(3))


def cascade_thrust_tilt(state: VehicleState, acc: Vec3, gains: Control, model: Model,
                        thrust_max: float) -> tuple[float, float, float]:
    """(F, R13_d, R23_d) for a commanded acceleration: eq:thrust and the tilt it asks for, capped."""
    # Below ~25° of R33 the thrust law blows up; the tilt cap keeps us far from that.
    R33 = max(state.R[2][2], 0.2)
    # eq:thrust  f = m (g − z̈_cmd) / R33   (NED: z̈_cmd > g would need negative thrust)
    F = min(max(model.mass * (model.gravity - acc[2]) / R33, 0.0), thrust_max)
    # ẍ = −(f/m) R13, ÿ = −(f/m) R23 (eq:lin_accel) → desired R13, R23, capped so that the
    # nominal never asks for more tilt than the barriers can keep feasible (issue 3 measurements).
    f_eff = max(F, 0.1 * model.mass * model.gravity)
    cap = gains.tilt_max
    R13_d = min(max(-model.mass * acc[0] / f_eff, -cap), cap)
    R23_d = min(max(-model.mass * acc[1] / f_eff, -cap), cap)
    return F, R13_d, R23_d


def nominal_command(state: VehicleState, r_d: Vec3, v_d: Vec3, a_d: Vec3, yaw_d: float,
                    gains: Control, model: Model, thrust_max: float) -> RateCommand:
    """One step of the nominal cascade for the reference (r_d, ṙ_d, r̈_d, ψ_d)."""
    R = state.R
    acc = cascade_acceleration(state, r_d, v_d, a_d, gains)
    F, R13_d, R23_d = cascade_thrust_tilt(state, acc, gains, model, thrust_max)
    R33 = max(R[2][2], 0.2)
    dR13 = gains.attitude_p * (R13_d - R[0][2])
    dR23 = gains.attitude_p * (R23_d - R[1][2])
    # eq:pq_cmd  [p q]ᵀ = (1/R33) [[R21, −R11], [R22, −R12]] [Ṙ13 Ṙ23]ᵀ
    p = (R[1][0] * dR13 - R[0][0] * dR23) / R33
    q = (R[1][1] * dR13 - R[0][1] * dR23) / R33
    yaw = math.atan2(R[1][0], R[0][0])
    r = gains.yaw_p * wrap_pi(yaw_d - yaw)
    return RateCommand(F, p, q, r)


def attitude_for(R13: float, R23: float, yaw: float) -> Mat3:
    """The body-to-world R (ZYX, design §2) with third column (R13, R23, ·) and yaw ``yaw``.

    R = Rz(ψ)Ry(θ)Rx(φ) has third column (cψ sθ cφ + sψ sφ, sψ sθ cφ − cψ sφ, cθ cφ): turned back by ψ it is
    (sθ cφ, −sφ, cθ cφ), which gives φ and θ."""
    c, s = math.cos(yaw), math.sin(yaw)
    a, b = c * R13 + s * R23, -s * R13 + c * R23
    phi = -math.asin(max(-1.0, min(1.0, b)))
    theta = math.atan2(a, math.sqrt(max(1.0 - R13 * R13 - R23 * R23, 0.0)))
    return euler_to_rotmat(phi, theta, yaw)
