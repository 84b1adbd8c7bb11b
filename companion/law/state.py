"""The state and model parameters the core computes with (design.md §2, §3).

Plain tuples of floats: the core's arrays are 2- and 3-vectors, where Python floats beat numpy.
"""
from __future__ import annotations

from dataclasses import dataclass

from mavlink_msgs.attitude import Mat3
from mavlink_msgs.profile import Profile

Vec3 = tuple[float, float, float]


# Made for every estimate (state(), state_at()): not frozen, as a frozen dataclass's constructor costs 4x (0.8 µs of
# the compiled estimator's 8 µs tick, measured).  Nothing mutates one.
@dataclass(slots=True)
class VehicleState:
    """x = [r, R, ṙ, Ω] (paper §II-B): NED position and velocity, body-to-world R, FRD body rates."""

    t: float          # vehicle clock, s
    pos: Vec3
    vel: Vec3
    R: Mat3
    omega: Vec3
    # The estimated external acceleration (world, m/s²: wind, a mass or thrust-curve error) and its 1-σ.
    # The barriers take it into their drift (r̈ = g e3 − (F/m) R e3 + d) and its uncertainty as a margin.
    dist: Vec3 = (0.0, 0.0, 0.0)
    dist_std: Vec3 = (0.0, 0.0, 0.0)


@dataclass(frozen=True, slots=True)
class Model:
    """The rigid-body parameters the barrier derivatives need (paper eq. lin_accel, omega_accel)."""

    mass: float
    gravity: float
    inertia: Vec3     # Ix, Iy, Iz (principal)

    @classmethod
    def from_profile(cls, profile: Profile) -> "Model":
        f = profile.frame
        return cls(f.mass, f.gravity, f.inertia)
