"""Telemetry noise: seeded Gaussian noise per channel (profile [noise], 1-σ, times a scale).

Only telemetry is noisy; the truth log records the true state.  One ``random.Random`` seeded from
``--seed`` draws in a fixed order each tick (position, velocity, attitude, rates), so a seeded run
reproduces its telemetry exactly.  ``--noise none`` (scale 0) draws nothing.
ATTITUDE's rates are the noisy gyro; ATTITUDE_QUATERNION is built from the same noisy Euler angles,
so the two messages of one tick agree.
"""
from __future__ import annotations

import random
from dataclasses import dataclass

from mavlink_msgs.attitude import euler_to_quat, quat_to_euler, wrap_pi


@dataclass(frozen=True, slots=True)
class Measurement:
    position: tuple[float, float, float]
    velocity: tuple[float, float, float]
    euler: tuple[float, float, float]              # roll, pitch, yaw (rad)
    quat: tuple[float, float, float, float]
    rates: tuple[float, float, float]              # gyro p, q, r (rad/s)


class Sensors:
    def __init__(self, noise, seed: int):
        """``noise``: a profile ``Noise`` already scaled (``Noise.scaled(k)``)."""
        self.noise = noise
        self.rng = random.Random(seed)

    def _add(self, values, sigma: float) -> tuple[float, ...]:
        if sigma <= 0.0:
            return tuple(values)
        g = self.rng.gauss
        return tuple(v + g(0.0, sigma) for v in values)

    def measure(self, s) -> Measurement:
        n = self.noise
        pos = self._add((s.x, s.y, s.z), n.position)
        vel = self._add((s.vx, s.vy, s.vz), n.velocity)
        roll, pitch, yaw = quat_to_euler(s.quat)
        if n.attitude > 0.0:
            roll, pitch, yaw = self._add((roll, pitch, yaw), n.attitude)
            yaw = wrap_pi(yaw)
            quat = euler_to_quat(roll, pitch, yaw)
        else:
            quat = s.quat
        rates = self._add((s.p, s.q, s.r), n.rates)
        return Measurement(pos, vel, (roll, pitch, yaw), quat, rates)
