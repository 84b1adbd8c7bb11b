"""Input sets of the two QPs from the vehicle profile's actuator model (design.md §3, §6).

* thrust QP (eq:u1-qp-control): ``0 ≤ F ≤ F_max`` (``F_max = 4 f_max`` for rotors);
* torque QP (eq:u2-qp-control), ``M = (τx, τy)``:
  - ``ideal``: the paper's box ``|τx| ≤ τmax_x, |τy| ≤ τmax_y``; τz is clipped to ``|τz| ≤ τmax_z``;
  - ``rotors``: the set reachable by the X mixer at the thrust F* chosen by the thrust QP and the yaw
    torque τz: with ``[F, τx, τy, τz]ᵀ = A·f`` (``Profile.mixer()``), ``0 ≤ A⁻¹[F*, τx, τy, τz]ᵀ ≤ f_max``
    is 8 half-planes in (τx, τy) — a convex polygon, possibly a segment or a point (F* = 0 or 4 f_max).

Yaw is given up first, and gives no room to the others.  The mixers we fly with (ArduCopter's
AP_MotorsMatrix::output_armed_stabilizing, PX4's sequential desaturation, the bundled plant) give roll
and pitch the first claim on the rotors, then the collective thrust, and yaw only the headroom left:
a yaw torque is never used to make room for roll, pitch or thrust.  So the polygon is taken at τz = 0
— every (τx, τy) in it is delivered exactly together with F* whatever yaw is asked — and the yaw the
mixer then delivers is :func:`delivered_yaw` (measured: with the polygon at the nominal τz, a
px4-sih-quadx flight had M* in the set while the plant's mixer cut the thrust from 16.1 N to 14.0 N,
and the altitude-velocity barrier was left by 27 mm/s with 0 infeasible steps).

Not every τz is reachable at F*: with ``F = Σ f_i`` and ``τz = Σ c_i f_i`` (``c_i = A[3][i]``), the
reachable τz at F* is the interval ``[min, max] Σ c_i f_i`` over ``Σ f_i = F*, 0 ≤ f_i ≤ f_max`` — a
fractional knapsack, solved exactly by filling rotors in order of ``c_i`` (:func:`yaw_torque_range`);
for the X frame that is ``|τz| ≤ k·min(F*, 4 f_max − F*)``.  F* outside [0, 4 f_max] is the thrust QP's
job; here it is clamped (a no-op for any thrust QP output, which satisfies 0 ≤ F ≤ F_max exactly).
"""
from __future__ import annotations

from functools import lru_cache

from mavlink_msgs.profile import Profile

from companion.law.qp import LinearConstraint, thrust_input_constraints

__all__ = ["thrust_input_constraints", "thrust_constraints_for", "torque_input_constraints",
           "mixer_inverse", "rotor_thrusts", "yaw_torque_range", "delivered_yaw"]


def thrust_constraints_for(profile: Profile) -> list[LinearConstraint]:
    """0 ≤ F ≤ F_max from the profile (rotors: F_max = 4 f_max, set by the profile loader)."""
    return thrust_input_constraints(profile.actuator.thrust_max)


def _inverse(M: tuple[tuple[float, ...], ...]) -> tuple[tuple[float, ...], ...]:
    """Gauss–Jordan with partial pivoting (4×4, once per mixer; cached)."""
    n = len(M)
    A = [list(map(float, row)) + [1.0 if i == j else 0.0 for j in range(n)] for i, row in enumerate(M)]
    for c in range(n):
        p = max(range(c, n), key=lambda i: abs(A[i][c]))
        if abs(A[p][c]) < 1e-15:
            raise ValueError("mixer is singular")
        A[c], A[p] = A[p], A[c]
        piv = A[c][c]
        A[c] = [x / piv for x in A[c]]
        for i in range(n):
            if i != c and A[i][c] != 0.0:
                f = A[i][c]
                A[i] = [x - f * y for x, y in zip(A[i], A[c])]
    return tuple(tuple(row[n:]) for row in A)


@lru_cache(maxsize=16)
def _cached_inverse(mixer):
    return _inverse(mixer)


def mixer_inverse(profile: Profile) -> tuple[tuple[float, ...], ...]:
    """A⁻¹: rotor thrusts f = A⁻¹·[F, τx, τy, τz]ᵀ."""
    return _cached_inverse(profile.mixer())


def rotor_thrusts(profile: Profile, F: float, tau_x: float, tau_y: float, tau_z: float) -> tuple[float, ...]:
    w = (F, tau_x, tau_y, tau_z)
    return tuple(sum(r[j] * w[j] for j in range(4)) for r in mixer_inverse(profile))


def yaw_torque_range(profile: Profile, F: float) -> tuple[float, float]:
    """[τz_min, τz_max] reachable with total thrust F (fractional knapsack over the mixer's yaw row)."""
    fmax = profile.actuator.rotor_thrust_max
    c = sorted(profile.mixer()[3])

    def fill(coeffs):
        left, tz = F, 0.0
        for ci in coeffs:
            f = min(fmax, left)
            tz += ci * f
            left -= f
        return tz
    return fill(c), fill(reversed(c))


def torque_input_constraints(profile: Profile, F_star: float, tau_z: float
                             ) -> tuple[list[LinearConstraint], float]:
    """Hard (priority 0) input set of the torque QP in (τx, τy), and τz clipped to what F* allows.

    Returns ``(constraints, tau_z_clipped)``.  For rotors the polygon is the one at τz = 0 (yaw gives
    no room, module docstring); the yaw finally delivered at the chosen (τx, τy) is :func:`delivered_yaw`.
    """
    ac = profile.actuator
    if ac.model == "ideal":
        tx, ty, tz = ac.torque_max
        cons = [LinearConstraint((-1.0, 0.0), tx, 0, "tau_x<=max"), LinearConstraint((1.0, 0.0), tx, 0, "tau_x>=-max"),
                LinearConstraint((0.0, -1.0), ty, 0, "tau_y<=max"), LinearConstraint((0.0, 1.0), ty, 0, "tau_y>=-max")]
        return cons, min(tz, max(-tz, float(tau_z)))
    fmax = ac.rotor_thrust_max
    F = min(4.0 * fmax, max(0.0, float(F_star)))
    lo, hi = yaw_torque_range(profile, F)
    tz = min(hi, max(lo, float(tau_z)))
    cons = []
    for i, row in enumerate(mixer_inverse(profile)):
        # f_i = row·[F, τx, τy, 0] = (row[1], row[2])·M + c0
        c0 = row[0] * F
        cons.append(LinearConstraint((row[1], row[2]), c0, 0, f"f{i + 1}>=0"))
        cons.append(LinearConstraint((-row[1], -row[2]), fmax - c0, 0, f"f{i + 1}<=fmax"))
    return cons, tz


def delivered_yaw(profile: Profile, F: float, tau_x: float, tau_y: float, tau_z: float) -> float:
    """The yaw torque the mixer delivers for (F, τx, τy, τz) with (τx, τy) in the polygon at F: τz
    scaled by the largest α ∈ [0, 1] that keeps every rotor in [0, f_max] (yaw takes only the headroom
    roll, pitch and thrust leave).  Ideal actuators: τz clipped to its bound."""
    ac = profile.actuator
    if ac.model == "ideal":
        tz = ac.torque_max[2]
        return min(tz, max(-tz, float(tau_z)))
    fmax = ac.rotor_thrust_max
    alpha = 1.0
    for row in mixer_inverse(profile):
        base = row[0] * F + row[1] * tau_x + row[2] * tau_y
        y = row[3] * tau_z
        if y > 0.0 and base + y > fmax:
            alpha = min(alpha, (fmax - base) / y)
        elif y < 0.0 and base + y < 0.0:
            alpha = min(alpha, base / -y)
    return max(0.0, alpha) * tau_z
