"""6-DOF rigid-body quadrotor dynamics: pure functions, plain floats (design.md §2, §3).

World frame NED, body frame FRD, quaternion (w, x, y, z) body-to-world, as ``mavlink_msgs.attitude``.
The state is 13 floats ``(x, y, z, vx, vy, vz, qw, qx, qy, qz, p, q, r)``:

* r̈ = g·e3 − (F/m)·R·e3 + f_ext/m          (paper eq:lin_accel; thrust along −z_B)
* q̇ = ½ q ⊗ (0, Ω)                           (paper eq:Rdot, Ṙ = R[Ω]×, in quaternion form)
* I·Ω̇ = τ − Ω × I·Ω, I diagonal              (paper eq:omega_accel)

One physics step is classic fixed-step RK4 with the inputs (F, τ, f_ext) held over the step (an
autopilot's actuator outputs are zero-order held at its loop rate), then the quaternion is
renormalised (RK4 drifts off the unit sphere by O(h^5) per step).

Plain Python, not numpy: for 13 numbers a numpy array op costs ~1 µs of call overhead, more than the
arithmetic itself; ``quad-plant bench`` measures both (README, "The plant").
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from mavlink_msgs.attitude import quat_to_rotmat


class State(NamedTuple):
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    vx: float = 0.0
    vy: float = 0.0
    vz: float = 0.0
    qw: float = 1.0
    qx: float = 0.0
    qy: float = 0.0
    qz: float = 0.0
    p: float = 0.0
    q: float = 0.0
    r: float = 0.0

    @property
    def position(self) -> tuple[float, float, float]:
        return (self.x, self.y, self.z)

    @property
    def velocity(self) -> tuple[float, float, float]:
        return (self.vx, self.vy, self.vz)

    @property
    def quat(self) -> tuple[float, float, float, float]:
        return (self.qw, self.qx, self.qy, self.qz)

    @property
    def rates(self) -> tuple[float, float, float]:
        return (self.p, self.q, self.r)


@dataclass(frozen=True, slots=True)
class Body:
    """What the rigid body needs from a profile: mass (kg), gravity (m/s²), principal inertia (kg·m²)."""
    mass: float
    gravity: float
    ix: float
    iy: float
    iz: float

    @classmethod
    def from_profile(cls, profile) -> "Body":
        f = profile.frame
        return cls(f.mass, f.gravity, *f.inertia)

    def constants(self) -> tuple:
        """Precomputed (1/m, g, 1/Ix, 1/Iy, 1/Iz, (Iz−Iy)/Ix, (Ix−Iz)/Iy, (Iy−Ix)/Iz) for :func:`rk4_step`."""
        ix, iy, iz = self.ix, self.iy, self.iz
        return (1.0 / self.mass, self.gravity, 1.0 / ix, 1.0 / iy, 1.0 / iz,
                (iz - iy) / ix, (ix - iz) / iy, (iy - ix) / iz)


def derivative(s, F: float, tau, fext, b: Body) -> tuple:
    """ṡ for state ``s`` under total thrust F (N), body torques τ (N·m), world external force (N).

    The readable reference model; :func:`rk4_step` is the same model unrolled for speed, and
    ``tests/test_plant_dynamics.py`` checks that the two agree."""
    _, _, _, vx, vy, vz, qw, qx, qy, qz, p, q, r = s
    m, ix, iy, iz = b.mass, b.ix, b.iy, b.iz
    # Third column of R (= R·e3), from mavlink_msgs.attitude.quat_to_rotmat.
    r13 = 2.0 * (qx * qz + qw * qy)
    r23 = 2.0 * (qy * qz - qw * qx)
    r33 = 1.0 - 2.0 * (qx * qx + qy * qy)
    return (
        vx, vy, vz,
        # eq:lin_accel: r̈ = g e3 − (F/m) R e3 + f_ext/m
        -F / m * r13 + fext[0] / m,
        -F / m * r23 + fext[1] / m,
        b.gravity - F / m * r33 + fext[2] / m,
        # eq:Rdot as q̇ = ½ q ⊗ (0, p, q, r)
        -0.5 * (qx * p + qy * q + qz * r),
        0.5 * (qw * p + qy * r - qz * q),
        0.5 * (qw * q + qz * p - qx * r),
        0.5 * (qw * r + qx * q - qy * p),
        # eq:omega_accel with I diagonal: Ω × IΩ = ((Iz−Iy) q r, (Ix−Iz) r p, (Iy−Ix) p q)
        (tau[0] - (iz - iy) * q * r) / ix,
        (tau[1] - (ix - iz) * r * p) / iy,
        (tau[2] - (iy - ix) * p * q) / iz,
    )


def rk4_reference(s, h: float, F: float, tau, fext, b: Body) -> State:
    """Textbook RK4 over :func:`derivative` (slow; the yardstick for :func:`rk4_step`)."""
    k1 = derivative(s, F, tau, fext, b)
    k2 = derivative([a + 0.5 * h * d for a, d in zip(s, k1)], F, tau, fext, b)
    k3 = derivative([a + 0.5 * h * d for a, d in zip(s, k2)], F, tau, fext, b)
    k4 = derivative([a + h * d for a, d in zip(s, k3)], F, tau, fext, b)
    n = [a + h / 6.0 * (d1 + 2.0 * d2 + 2.0 * d3 + d4) for a, d1, d2, d3, d4 in zip(s, k1, k2, k3, k4)]
    qn = math.sqrt(sum(v * v for v in n[6:10]))
    n[6:10] = [v / qn for v in n[6:10]]
    return State._make(n)


def _attitude_rates(qw, qx, qy, qz, p, q, r, ax, ay, az, c1, c2, c3):
    """(q̇, Ω̇) of the rotational subsystem, which does not depend on the translation."""
    return (-0.5 * (qx * p + qy * q + qz * r), 0.5 * (qw * p + qy * r - qz * q),
            0.5 * (qw * q + qz * p - qx * r), 0.5 * (qw * r + qx * q - qy * p),
            ax - c1 * q * r, ay - c2 * r * p, az - c3 * p * q)


def rk4_step(s, h: float, F: float, tau, fext, k: tuple) -> State:
    """One RK4 step of length h (s) with inputs held; ``k`` = :meth:`Body.constants`.

    The same arithmetic as :func:`rk4_reference`, unrolled: the rotational stages are computed
    first (they ignore the translation), the translational accelerations follow from each stage's
    R·e3 (eq:lin_accel), and the position uses the stage velocities v, v+h/2·a1, v+h/2·a2, v+h·a3
    in closed form.  About 2× faster than the textbook loop in CPython (README, "The plant").
    """
    x, y, z, vx, vy, vz, qw, qx, qy, qz, p, q, r = s
    im, g, iix, iiy, iiz, c1, c2, c3 = k
    fm = F * im
    ax, ay, az = tau[0] * iix, tau[1] * iiy, tau[2] * iiz        # eq:omega_accel: I⁻¹τ
    ex, ey, ez = fext[0] * im, fext[1] * im, fext[2] * im + g    # eq:lin_accel: g e3 + f_ext/m
    h2 = 0.5 * h
    w1, x1, y1, z1, p1, q1, r1 = qw, qx, qy, qz, p, q, r
    a1 = _attitude_rates(w1, x1, y1, z1, p1, q1, r1, ax, ay, az, c1, c2, c3)
    u1 = (ex - fm * 2.0 * (x1 * z1 + w1 * y1), ey - fm * 2.0 * (y1 * z1 - w1 * x1),
          ez - fm * (1.0 - 2.0 * (x1 * x1 + y1 * y1)))
    w2, x2, y2, z2 = qw + h2 * a1[0], qx + h2 * a1[1], qy + h2 * a1[2], qz + h2 * a1[3]
    p2, q2, r2 = p + h2 * a1[4], q + h2 * a1[5], r + h2 * a1[6]
    a2 = _attitude_rates(w2, x2, y2, z2, p2, q2, r2, ax, ay, az, c1, c2, c3)
    u2 = (ex - fm * 2.0 * (x2 * z2 + w2 * y2), ey - fm * 2.0 * (y2 * z2 - w2 * x2),
          ez - fm * (1.0 - 2.0 * (x2 * x2 + y2 * y2)))
    w3, x3, y3, z3 = qw + h2 * a2[0], qx + h2 * a2[1], qy + h2 * a2[2], qz + h2 * a2[3]
    p3, q3, r3 = p + h2 * a2[4], q + h2 * a2[5], r + h2 * a2[6]
    a3 = _attitude_rates(w3, x3, y3, z3, p3, q3, r3, ax, ay, az, c1, c2, c3)
    u3 = (ex - fm * 2.0 * (x3 * z3 + w3 * y3), ey - fm * 2.0 * (y3 * z3 - w3 * x3),
          ez - fm * (1.0 - 2.0 * (x3 * x3 + y3 * y3)))
    w4, x4, y4, z4 = qw + h * a3[0], qx + h * a3[1], qy + h * a3[2], qz + h * a3[3]
    p4, q4, r4 = p + h * a3[4], q + h * a3[5], r + h * a3[6]
    a4 = _attitude_rates(w4, x4, y4, z4, p4, q4, r4, ax, ay, az, c1, c2, c3)
    u4 = (ex - fm * 2.0 * (x4 * z4 + w4 * y4), ey - fm * 2.0 * (y4 * z4 - w4 * x4),
          ez - fm * (1.0 - 2.0 * (x4 * x4 + y4 * y4)))
    h6 = h / 6.0
    hh6 = h * h6
    nw = qw + h6 * (a1[0] + 2.0 * (a2[0] + a3[0]) + a4[0])
    nx = qx + h6 * (a1[1] + 2.0 * (a2[1] + a3[1]) + a4[1])
    ny = qy + h6 * (a1[2] + 2.0 * (a2[2] + a3[2]) + a4[2])
    nz = qz + h6 * (a1[3] + 2.0 * (a2[3] + a3[3]) + a4[3])
    inv = 1.0 / math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)   # renormalise: stay on S³
    return State(
        x + h * vx + hh6 * (u1[0] + u2[0] + u3[0]),
        y + h * vy + hh6 * (u1[1] + u2[1] + u3[1]),
        z + h * vz + hh6 * (u1[2] + u2[2] + u3[2]),
        vx + h6 * (u1[0] + 2.0 * (u2[0] + u3[0]) + u4[0]),
        vy + h6 * (u1[1] + 2.0 * (u2[1] + u3[1]) + u4[1]),
        vz + h6 * (u1[2] + 2.0 * (u2[2] + u3[2]) + u4[2]),
        nw * inv, nx * inv, ny * inv, nz * inv,
        p + h6 * (a1[4] + 2.0 * (a2[4] + a3[4]) + a4[4]),
        q + h6 * (a1[5] + 2.0 * (a2[5] + a3[5]) + a4[5]),
        r + h6 * (a1[6] + 2.0 * (a2[6] + a3[6]) + a4[6]),
    )


def ground_contact(s: State) -> State:
    """The ground plane z = 0 (NED: z > 0 is below ground).  A vehicle at or below it that is not
    climbing rests there: z = 0, velocity and rates zeroed, attitude levelled with its yaw kept.
    No bouncing, no sliding: a simple, predictable landing gear (like a SITL vehicle on the ground)."""
    if s.z < 0.0 or (s.z == 0.0 and s.vz < 0.0):
        return s
    # Yaw of the current attitude (ZYX), then a level quaternion with that yaw.
    yaw = math.atan2(2.0 * (s.qw * s.qz + s.qx * s.qy), 1.0 - 2.0 * (s.qy * s.qy + s.qz * s.qz))
    return State(s.x, s.y, 0.0, 0.0, 0.0, 0.0, math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2), 0.0, 0.0, 0.0)


def kinetic_energy_rot(s: State, b: Body) -> float:
    """½ Ωᵀ I Ω (for the torque-free test)."""
    return 0.5 * (b.ix * s.p * s.p + b.iy * s.q * s.q + b.iz * s.r * s.r)


def angular_momentum_world(s: State, b: Body) -> tuple[float, float, float]:
    """R·I·Ω: conserved without torque."""
    R = quat_to_rotmat(s.quat)
    h = (b.ix * s.p, b.iy * s.q, b.iz * s.r)
    return tuple(R[i][0] * h[0] + R[i][1] * h[1] + R[i][2] * h[2] for i in range(3))
