"""The rate ⇄ torque bridge (design.md §3).

The companion receives body-rate requests, but the paper's torque QP (eq:u2-qp-control) works in
torques.  The vehicle profile's rate-loop model ``τ = I·Kω·(Ω_cmd − Ω) + Ω × IΩ`` maps a rate
request to the torque it will produce at the current Ω, and — being affine in Ω_cmd with an
invertible diagonal gain — maps the safe torque back to the one rate request that produces it.
Thrust crosses MAVLink normalised (0..1); the profile's thrust curve maps it to newtons.

Sampled data: a rate request is held over the control period T while Ω follows it, so the torque it
makes decays over the hold, τ(t) = τ0·aʲ per rate-loop cycle j (a = 1 − Kω/f_loop).  The torque the
QP chooses is taken as the hold's *average*, c·τ0 with c = (1 − aⁿ)/(n (1 − a)), n = T·f_loop cycles
(0.970 at 250 Hz, 0.915 at 100 Hz for Kω = 20): the same bridge with the gain Kω·c
(:func:`hold_gains`).  Measured under the adversarial property test's pilot at 250 Hz (12 flights):
the worst lateral-velocity h −2.6e-2 with the instantaneous torque, −1.5e-2 with the average.
"""
from __future__ import annotations

from mavlink_msgs.messages import MAX_BODY_RATE

from .qp import LinearConstraint
from .state import Vec3


RATE_LOOP_HZ = 1000.0      # the autopilot's rate-loop rate (plant: its physics rate; PX4: ~1 kHz)


def hold_gains(gain: Vec3, hold: float, loop_hz: float = RATE_LOOP_HZ) -> Vec3:
    """Kω·c per axis: the rate-loop gain that maps a rate request to its torque averaged over a hold of
    ``hold`` s (0: the torque at the instant, the paper's bridge)."""
    n = hold * loop_hz
    if n <= 1.0:
        return tuple(gain)
    out = []
    for k in gain:
        a = 1.0 - k / loop_hz
        out.append(k * (1.0 - a ** n) / (n * (1.0 - a)) if 0.0 < a < 1.0 else k)
    return tuple(out)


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


def rate_limit_constraints(omega: Vec3, inertia: Vec3, gain: Vec3, rate_max: float = MAX_BODY_RATE) -> list[LinearConstraint]:
    """Hard rows of the torque QP: the roll and pitch rate requests that produce (τx, τy) stay within
    ±rate_max, the most a vehicle accepts (a request beyond it is rejected whole, and the vehicle then
    flies on its previous command).  Affine in τ through the bridge: Ω_cmd,i = Ω_i + (τ_i − g_i)/(I_i Kω_i)."""
    g = gyroscopic(omega, inertia)
    rows = []
    for i, name in ((0, "p"), (1, "q")):
        k = inertia[i] * gain[i]
        lo, hi = k * (-rate_max - omega[i]) + g[i], k * (rate_max - omega[i]) + g[i]
        e = (1.0, 0.0) if i == 0 else (0.0, 1.0)
        rows += [LinearConstraint(e, -lo, 0, f"|{name}_cmd|<=max"),
                 LinearConstraint((-e[0], -e[1]), hi, 0, f"|{name}_cmd|<=max")]
    return rows
