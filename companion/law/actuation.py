"""Input sets of the two QPs from the vehicle profile's actuator model (design.md §3, §6).

* thrust QP (eq:u1-qp-control): ``0 ≤ F ≤ F_max`` (``F_max = 4 f_max`` for rotors);
* torque QP (eq:u2-qp-control), ``M = (τx, τy)``:
  - ``ideal``: the paper's box ``|τx| ≤ τmax_x, |τy| ≤ τmax_y``; τz is clipped to ``|τz| ≤ τmax_z``;
  - ``rotors``: the set reachable by the X mixer at the thrust F* chosen by the thrust QP and the yaw
    torque τz: with ``[F, τx, τy, τz]ᵀ = A·f`` (``Profile.mixer()``), ``0 ≤ A⁻¹[F*, τx, τy, τz]ᵀ ≤ f_max``
    is 8 half-planes in (τx, τy) — a convex polygon, possibly a segment or a point (F* = 0 or 4 f_max).

Yaw is given up first.  Not every τz is reachable at F*: with ``F = Σ f_i`` and ``τz = Σ c_i f_i``
(``c_i = A[3][i]``), the reachable τz at F* is the interval ``[min, max] Σ c_i f_i`` over
``Σ f_i = F*, 0 ≤ f_i ≤ f_max`` — a fractional knapsack, solved exactly by filling rotors in order of
``c_i``.  For the X frame that is ``|τz| ≤ k·min(F*, 4 f_max − F*)``.  A τz outside it is replaced by
the nearest reachable value, which lies between τz and 0 (0 is always reachable: equal rotor
thrusts); the caller gets that ``tau_z_used`` back and must command it.  Within the interval, (τx, τy)
can always be met by some polygon point because the rotor pairs' differences are free (τx, τy set
f1 − f2 and f3 − f4, τz and F set the pair sums).  F* outside [0, 4 f_max] is the thrust QP's job;
here it is clamped (a no-op for any thrust QP output, which satisfies 0 ≤ F ≤ F_max exactly).
"""
from __future__ import annotations

from functools import lru_cache

from mavlink_msgs.profile import Profile

from companion.law.qp import LinearConstraint, thrust_input_constraints

__all__ = ["thrust_input_constraints", "thrust_constraints_for", "torque_input_constraints",
           "mixer_inverse", "rotor_thrusts", "yaw_torque_range"]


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
    """Hard (priority 0) input set of the torque QP in (τx, τy), and the τz it assumes.

    Returns ``(constraints, tau_z_used)``; ``tau_z_used != tau_z`` means yaw authority was reduced
    (see the module docstring).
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
        # f_i = row·[F, τx, τy, τz] = (row[1], row[2])·M + c0
        c0 = row[0] * F + row[3] * tz
        cons.append(LinearConstraint((row[1], row[2]), c0, 0, f"f{i + 1}>=0"))
        cons.append(LinearConstraint((-row[1], -row[2]), fmax - c0, 0, f"f{i + 1}<=fmax"))
    return cons, tz
