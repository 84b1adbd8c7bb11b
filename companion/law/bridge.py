"""The rate ⇄ torque bridge (design.md §3).

The companion receives body-rate requests, but the paper's torque QP (eq:u2-qp-control) works in
torques.  The vehicle profile's rate-loop model ``τ = I·Kω·(Ω_cmd − Ω) + Ω × IΩ`` maps a rate
request to the torque it will produce at the current Ω, and — being affine in Ω_cmd with an
invertible diagonal gain — maps the safe torque back to the one rate request that produces it.
Thrust crosses MAVLink normalised (0..1); the profile's thrust curve maps it to newtons.
"""
from __future__ import annotations

from .state import Vec3


def gyroscopic(omega: Vec3, inertia: Vec3) -> Vec3:
    """Ω × IΩ for a principal inertia (eq:omega_accel)."""
    p, q, r = omega
    Ix, Iy, Iz = inertia
    return ((Iz - Iy) * q * r, (Ix - Iz) * p * r, (Iy - Ix) * p * q)


def rates_to_torques(rates_cmd: Vec3, omega: Vec3, inertia: Vec3, gain: Vec3) -> Vec3:
    """τ = I·Kω·(Ω_cmd − Ω) + Ω × IΩ."""
    g = gyroscopic(omega, inertia)
    return tuple(inertia[i] * gain[i] * (rates_cmd[i] - omega[i]) + g[i] for i in range(3))


def torques_to_rates(tau: Vec3, omega: Vec3, inertia: Vec3, gain: Vec3) -> Vec3:
    """The rate request that makes the rate loop produce ``tau`` now (inverse of the above)."""
    g = gyroscopic(omega, inertia)
    return tuple(omega[i] + (tau[i] - g[i]) / (inertia[i] * gain[i]) for i in range(3))
