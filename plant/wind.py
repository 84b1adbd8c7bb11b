"""External force on the airframe (scenario [wind]): a constant force plus a first-order gust.

The gust is an Ornstein–Uhlenbeck process per world axis with 1-σ ``gust`` (N) and correlation time
``gust_tau`` (s), updated with its exact discretisation once per telemetry tick and held in between;
it has its own seeded generator, so the same seed flies the same gusts with or without sensor noise.
"""
from __future__ import annotations

import math
import random


class Wind:
    def __init__(self, force=(0.0, 0.0, 0.0), gust: float = 0.0, gust_tau: float = 2.0, seed: int = 0):
        self.force = tuple(float(v) for v in force)
        self.gust = float(gust)
        self.gust_tau = float(gust_tau)
        self.rng = random.Random(seed * 7919 + 17)     # independent of the sensor noise stream
        self.g = [0.0, 0.0, 0.0]

    def update(self, dt: float) -> None:
        if self.gust <= 0.0:
            return
        a = math.exp(-dt / self.gust_tau)
        s = self.gust * math.sqrt(1.0 - a * a)          # keeps the stationary 1-σ equal to `gust`
        self.g = [a * v + s * self.rng.gauss(0.0, 1.0) for v in self.g]

    def current(self) -> tuple[float, float, float]:
        f, g = self.force, self.g
        return (f[0] + g[0], f[1] + g[1], f[2] + g[2])
