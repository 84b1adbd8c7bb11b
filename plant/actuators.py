"""Actuator models: what the airframe actually produces for a demanded thrust and torques (design.md §6).

``ideal``  — total thrust in [0, thrust_max] and each torque in ±torque_max, clamped independently,
             exactly the input box the paper's QPs assume (paper Table I).
``rotors`` — an X quad: allocate per-rotor thrusts f = A⁻¹·[F, τx, τy, τz] with the profile's mixer A,
             saturate each rotor to [0, rotor_thrust_max], and report what the rotors then really
             produce, [F, τ] = A·f.

Saturation priority of the rotor model: **roll/pitch first, then collective thrust, then yaw** —
close to ArduCopter's AP_MotorsMatrix::output_armed_stabilizing, which also gives roll/pitch the first
claim and limits yaw to the headroom left (ArduCopter lets the throttle yield only within its
throttle-mix bounds; here the collective moves as far as roll/pitch need).  Roll and pitch keep
the vehicle upright (losing them is a crash), thrust keeps it in the air, and yaw is the axis a
quadrotor can most afford to give up (it only turns the vehicle about the thrust vector).
  1. roll/pitch: if the differential demand alone spans more than one rotor's range, scale τx, τy
     down together (direction kept);
  2. thrust: move the collective as close to F/4 as the roll/pitch spread allows (so F may rise
     above a demanded 0, or fall below a demanded maximum, to keep roll/pitch authority);
  3. yaw: scale τz by the largest factor in [0, 1] that keeps every rotor in range.
"""
from __future__ import annotations


def clamp(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else hi if v > hi else v


def ideal(F: float, tau, thrust_max: float, torque_max) -> tuple[float, tuple[float, float, float]]:
    """Independent box: F ∈ [0, thrust_max], |τ_i| ≤ torque_max_i."""
    return (clamp(F, 0.0, thrust_max),
            (clamp(tau[0], -torque_max[0], torque_max[0]),
             clamp(tau[1], -torque_max[1], torque_max[1]),
             clamp(tau[2], -torque_max[2], torque_max[2])))


def allocate(F: float, tau, mixer) -> list[float]:
    """f = A⁻¹·[F, τ].  The X mixer's rows are mutually orthogonal, so A⁻¹ = Aᵀ·diag(1/‖row‖²)."""
    u = (F, tau[0], tau[1], tau[2])
    norms = [sum(a * a for a in row) for row in mixer]
    return [sum(mixer[j][i] * u[j] / norms[j] for j in range(4)) for i in range(4)]


def mix(f, mixer) -> tuple[float, tuple[float, float, float]]:
    """[F, τ] = A·f."""
    out = [sum(a * fi for a, fi in zip(row, f)) for row in mixer]
    return out[0], (out[1], out[2], out[3])


class RotorModel:
    """Per-rotor saturation through an X mixer, with the priority in the module docstring."""

    def __init__(self, mixer, rotor_thrust_max: float):
        self.A = tuple(tuple(float(a) for a in row) for row in mixer)
        self.fmax = float(rotor_thrust_max)
        norms = [sum(a * a for a in row) for row in self.A]
        # Column i of A⁻¹ split per input: thrust share, roll/pitch share, yaw share of rotor i.
        self._inv = tuple(tuple(self.A[j][i] / norms[j] for j in range(4)) for i in range(4))

    def rotor_thrusts(self, F: float, tau) -> list[float]:
        fmax = self.fmax
        (c0, r0, p0, y0), (c1, r1, p1, y1), (c2, r2, p2, y2), (c3, r3, p3, y3) = self._inv
        tx, ty, tz = tau
        # 1. roll/pitch differential d_i, scaled down together if it spans more than [0, fmax].
        d0, d1, d2, d3 = r0 * tx + p0 * ty, r1 * tx + p1 * ty, r2 * tx + p2 * ty, r3 * tx + p3 * ty
        hi, lo = max(d0, d1, d2, d3), min(d0, d1, d2, d3)
        if hi - lo > fmax:
            k = fmax / (hi - lo)
            d0, d1, d2, d3, hi, lo = d0 * k, d1 * k, d2 * k, d3 * k, hi * k, lo * k
        # 2. collective c (per rotor) as near F/4 as the spread allows: c + d_i ∈ [0, fmax] ∀i.
        c = clamp(F * c0, -lo, fmax - hi)
        # 3. yaw: the largest α ∈ [0, 1] with c + d_i + α·y_i ∈ [0, fmax] ∀i.
        alpha = 1.0
        for base, yi in ((c + d0, y0 * tz), (c + d1, y1 * tz), (c + d2, y2 * tz), (c + d3, y3 * tz)):
            if yi > 0.0 and base + yi > fmax:
                alpha = min(alpha, (fmax - base) / yi)
            elif yi < 0.0 and base + yi < 0.0:
                alpha = min(alpha, base / -yi)
        a = max(0.0, alpha) * tz
        # Final clamp only absorbs rounding (the steps above already keep each rotor in range).
        return [clamp(c + d0 + a * y0, 0.0, fmax), clamp(c + d1 + a * y1, 0.0, fmax),
                clamp(c + d2 + a * y2, 0.0, fmax), clamp(c + d3 + a * y3, 0.0, fmax)]

    def apply(self, F: float, tau) -> tuple[float, tuple[float, float, float]]:
        """What the frame produces for the demand (F, τ): A·sat(f)."""
        f = self.rotor_thrusts(F, tau)
        A = self.A
        return (A[0][0] * f[0] + A[0][1] * f[1] + A[0][2] * f[2] + A[0][3] * f[3],
                (A[1][0] * f[0] + A[1][1] * f[1] + A[1][2] * f[2] + A[1][3] * f[3],
                 A[2][0] * f[0] + A[2][1] * f[1] + A[2][2] * f[2] + A[2][3] * f[3],
                 A[3][0] * f[0] + A[3][1] * f[1] + A[3][2] * f[2] + A[3][3] * f[3]))


class IdealModel:
    def __init__(self, thrust_max: float, torque_max):
        self.thrust_max = float(thrust_max)
        self.torque_max = tuple(float(v) for v in torque_max)

    def apply(self, F: float, tau) -> tuple[float, tuple[float, float, float]]:
        return ideal(F, tau, self.thrust_max, self.torque_max)


def from_profile(profile):
    """The actuator model a profile names."""
    a = profile.actuator
    if a.model == "rotors":
        return RotorModel(profile.mixer(), a.rotor_thrust_max)
    return IdealModel(a.thrust_max, a.torque_max)
