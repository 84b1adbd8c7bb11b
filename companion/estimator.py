"""State estimation from noisy telemetry (design.md §4), with filterpy's Kalman filter.

State x = [r (3), η = (φ, θ, ψ) (3), ṙ (3), Ω (3)] — the paper's [r, η, ṙ, Ω] — NED/FRD, SI.
Measurements: LOCAL_POSITION_NED gives r and ṙ, ATTITUDE gives η and Ω, each at the vehicle's
own timestamp.  The model uses the command the companion itself sent as the known input:

* ṙ̇ = g e3 − (F/m)·R(η) e3            (eq:lin_accel; linearised in η about the estimate: an EKF)
* η̇ = W(η)·Ω                           (Euler-rate kinematics, ZYX)
* Ω̇ = Kω (Ω_cmd − Ω)                   (the profile's rate loop: τ = I Kω (Ω_cmd − Ω) + Ω×IΩ
                                          makes I Ω̇ = I Kω (Ω_cmd − Ω) exactly)

Each step is relinearised about the estimate and handed to filterpy's ``KalmanFilter`` as
F (transition), B·u (the known-input drift).  Yaw residuals are wrapped to (−π, π].
Telemetry older than the estimate (out of order) is counted and ignored: the filter never runs
backwards.  The vehicle's clock is the only clock.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter

from mavlink_msgs.attitude import euler_to_rotmat, wrap_pi
from mavlink_msgs.profile import Profile

from .state import VehicleState

POS, ETA, VEL, OMG = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)
# Process noise densities (white, per √s): unmodelled forces and rate-loop mismatch.  Chosen so
# that the filter follows a 1 m/s² disturbance within ~0.2 s while smoothing 250 Hz noise.
ACCEL_NOISE = 2.0      # m/s² /√Hz
ANG_ACCEL_NOISE = 8.0  # rad/s² /√Hz
KINEMATIC_NOISE = 1e-3  # on the pure integrators (position, angles)


@dataclass
class EstimatorCounters:
    updates: int = 0
    out_of_order: int = 0
    rejected: int = 0


class StateEstimator:
    """An EKF over [r, η, ṙ, Ω] fed with telemetry and the commands actually sent."""

    def __init__(self, profile: Profile, noise_scale: float = 1.0):
        self.profile = profile
        self.m = profile.frame.mass
        self.g = profile.frame.gravity
        self.kw = profile.rate_gain
        n = profile.noise
        floor = 1e-4   # a noise-free plant still needs a well-conditioned filter
        self.R_pos = np.diag([max(n.position * noise_scale, floor) ** 2] * 3 + [max(n.velocity * noise_scale, floor) ** 2] * 3)
        self.R_att = np.diag([max(n.attitude * noise_scale, floor) ** 2] * 3 + [max(n.rates * noise_scale, floor) ** 2] * 3)
        self.H_pos = np.zeros((6, 12)); self.H_pos[0:3, POS] = np.eye(3); self.H_pos[3:6, VEL] = np.eye(3)
        self.H_att = np.zeros((6, 12)); self.H_att[0:3, ETA] = np.eye(3); self.H_att[3:6, OMG] = np.eye(3)
        self.kf = KalmanFilter(dim_x=12, dim_z=6)
        self.t: float | None = None
        self.F_cmd = profile.frame.mass * profile.frame.gravity      # known input: thrust (N)
        self.rates_cmd = (0.0, 0.0, 0.0)                             # known input: body rates
        self.counters = EstimatorCounters()
        self._have = {"pos": False, "att": False}

    # -- inputs ---------------------------------------------------------------------------
    def command_sent(self, F: float, rates: tuple[float, float, float]) -> None:
        """The command the companion just sent: the model's known input from now on."""
        self.F_cmd, self.rates_cmd = F, rates

    def update_position(self, t: float, pos, vel) -> bool:
        z = np.array([*pos, *vel], dtype=float)
        return self._update(t, z, self.H_pos, self.R_pos, "pos")

    def update_attitude(self, t: float, euler, rates) -> bool:
        z = np.array([*euler, *rates], dtype=float)
        return self._update(t, z, self.H_att, self.R_att, "att")

    @property
    def ready(self) -> bool:
        return self._have["pos"] and self._have["att"]

    def state(self) -> VehicleState:
        x = self.kf.x[:, 0]
        return VehicleState(self.t, (x[0], x[1], x[2]), (x[6], x[7], x[8]),
                            euler_to_rotmat(x[3], x[4], x[5]), (x[9], x[10], x[11]))

    # -- filter -----------------------------------------------------------------------------
    def _update(self, t: float, z: np.ndarray, H: np.ndarray, R: np.ndarray, which: str) -> bool:
        if not np.all(np.isfinite(z)) or not math.isfinite(t):
            self.counters.rejected += 1
            return False
        if self.t is None:
            self._initialise(t, z, H, R, which)
            return True
        if t < self.t:
            self.counters.out_of_order += 1
            return False
        if not self._have[which]:
            # First measurement of this kind: take it as the estimate of its states.
            idx = np.nonzero(H.any(axis=0))[0]
            self.kf.x[idx, 0] = z
            self.kf.P[np.ix_(idx, idx)] = R
            self._have[which] = True
            return True
        self._predict(t - self.t)
        self.t = t
        if which == "att":
            z = z.copy()
            z[2] = self.kf.x[5, 0] + wrap_pi(z[2] - self.kf.x[5, 0])
        self.kf.update(z.reshape(-1, 1), R=R, H=H)
        self.kf.x[5, 0] = wrap_pi(self.kf.x[5, 0])
        self.counters.updates += 1
        return True

    def _initialise(self, t, z, H, R, which) -> None:
        self.kf.x = np.zeros((12, 1))
        self.kf.P = np.eye(12) * 10.0
        idx = np.nonzero(H.any(axis=0))[0]
        self.kf.x[idx, 0] = z
        self.kf.P[np.ix_(idx, idx)] = R
        self.t = t
        self._have[which] = True

    def _predict(self, dt: float) -> None:
        if dt <= 0:
            return
        x = self.kf.x[:, 0]
        phi, th, psi = x[3], x[4], x[5]
        p, q, r = x[9], x[10], x[11]
        sf, cf, st, ct = math.sin(phi), math.cos(phi), math.sin(th), math.cos(th)
        sp, cp = math.sin(psi), math.cos(psi)
        ct = ct if abs(ct) > 1e-3 else math.copysign(1e-3, ct)
        tt = st / ct
        A = np.zeros((12, 12))
        A[POS, VEL] = np.eye(3)
        # η̇ = W(η) Ω, ZYX:  φ̇ = p + sφ tθ q + cφ tθ r,  θ̇ = cφ q − sφ r,  ψ̇ = (sφ q + cφ r)/cθ
        W = np.array([[1, sf * tt, cf * tt], [0, cf, -sf], [0, sf / ct, cf / ct]])
        eta_dot = W @ np.array([p, q, r])
        dW_dphi = np.array([[0, cf * tt, -sf * tt], [0, -sf, -cf], [0, cf / ct, -sf / ct]]) @ np.array([p, q, r])
        sec2 = 1 / (ct * ct)
        dW_dth = np.array([[0, sf * sec2, cf * sec2], [0, 0, 0], [0, sf * st * sec2, cf * st * sec2]]) @ np.array([p, q, r])
        A[ETA, 3] = dW_dphi
        A[ETA, 4] = dW_dth
        A[ETA, OMG] = W
        # v̇ = g e3 − (F/m) R e3, R e3 = (cφ sθ cψ + sφ sψ, cφ sθ sψ − sφ cψ, cφ cθ)
        k = self.F_cmd / self.m
        Re3 = np.array([cf * st * cp + sf * sp, cf * st * sp - sf * cp, cf * ct])
        dRe3 = np.array([[-sf * st * cp + cf * sp, cf * ct * cp, -cf * st * sp + sf * cp],
                         [-sf * st * sp - cf * cp, cf * ct * sp, cf * st * cp + sf * sp],
                         [-sf * ct, -cf * st, 0.0]])
        A[VEL, ETA] = -k * dRe3
        A[OMG, OMG] = -np.diag(self.kw)
        f = np.zeros(12)
        f[POS] = x[VEL]
        f[ETA] = eta_dot
        f[VEL] = np.array([0.0, 0.0, self.g]) - k * Re3
        f[OMG] = np.array([self.kw[i] * (self.rates_cmd[i] - x[9 + i]) for i in range(3)])
        Fk = np.eye(12) + A * dt
        # x⁺ = x + f(x, u) dt exactly; filterpy computes F x + B u, so B u carries the remainder.
        Bu = (x + f * dt - Fk @ x).reshape(-1, 1)
        Q = np.diag([KINEMATIC_NOISE] * 6 + [ACCEL_NOISE ** 2] * 3 + [ANG_ACCEL_NOISE ** 2] * 3) * dt
        self.kf.predict(u=np.ones((1, 1)), B=Bu, F=Fk, Q=Q)
