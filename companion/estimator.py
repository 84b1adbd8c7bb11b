"""State estimation from noisy telemetry (design.md §4), with filterpy's Kalman filter.

State x = [r (3), η = (φ, θ, ψ) (3), ṙ (3), Ω (3), d (3), δ (3)] — the paper's [r, η, ṙ, Ω]
(NED/FRD, SI) plus two slowly varying disturbances the model cannot know: d, an external
acceleration in the world frame (wind, a mass or thrust-curve error), and δ, an angular
acceleration in body axes (a torque the rate loop does not cancel).  Only [r, η, ṙ, Ω] leave
the estimator (``state()``).  Measurements: LOCAL_POSITION_NED gives r and ṙ, ATTITUDE gives η
and Ω, each at the vehicle's own timestamp.  The model's known input is the command the
companion itself sent (``command_sent``), held until the next one — as the autopilot holds it:

* r̈ = g e3 − (F/m)·R(η) e3 + d         (eq:lin_accel, F = thrust_curve.to_newtons(thrust))
* η̇ = W(η)·Ω                           (Euler-rate kinematics, ZYX)
* Ω̇ = Kω (Ω_cmd − Ω) + δ               (the autopilot's rate loop τ = I Kω (Ω_cmd − Ω) + Ω×IΩ
                                          cancels the gyroscopic term, so I Ω̇ = I Kω (Ω_cmd − Ω);
                                          run as the discrete loop it is, at RATE_LOOP_HZ: over a
                                          4 ms tick (1 − Kω/1 kHz)⁴ = 0.92237, not e^{−0.08} = 0.92312,
                                          which with noisy commands left a 3.5 mrad/s rate error)
* ḋ = w_d, δ̇ = w_δ                     (random walks)

Prediction (an EKF): the mean is integrated on the nonlinear model — Ω in closed form
(Ω_cmd + δ/Kω + (Ω₀ − Ω_cmd − δ/Kω) e^{−Kω t}), η by the midpoint rule with the step's mean Ω,
ṙ and r by Simpson's rule on the three stage attitudes — in sub-steps of at most ``MAX_STEP``;
the covariance uses the Jacobian A at the start of the step, Φ = I + A dt + (A dt)²/2 and
Q = Qc dt + (A Qc + Qc Aᵀ) dt²/2 + A Qc Aᵀ dt³/3 (white-noise PSDs Qc below).  The update is
filterpy's ``KalmanFilter.update``; the two messages of one vehicle timestamp are fused in one
12-row update (equivalent to two sequential ones, as their noises are independent, at half the
cost).  A message waits (``pending``) until its partner with the same timestamp arrives, or until
the estimate is read (``state()``/``ready``) or a later message comes.

Process noise: the draft used 2 m/s²/√Hz and 8 rad/s²/√Hz, as if the input were unknown; then
the filter is barely more than the raw telemetry.  With the input known the model matches the
plant to 0.05 mm / 0.5 mm/s (noise-free closed loop, measured), so the PSDs below are tiny and
the filter averages over seconds.  That is what the barriers need: the closed loop (poles 4–10
rad/s) already averages white 250 Hz noise, so only the estimate's error *below ~1 Hz* reaches the
truth, and a Kalman filter passes the measurement noise through below its own bandwidth.  Swept
(unified + lateral-position, seed 1; PSDs of ṙ̇/Ω̇/d/δ):
  draft-like 0.05/0.1/0.5/1     → pos 5.3/4.2 mm, vel 14.8/15.8 mm/s over (raw 5.2/3.6, 22.7/19.5)
  0.002/0.005/0.005/0.01         → pos 4.5/5.0 mm, vel 4.4/6.6 mm/s
  0.001/0.002/0.002/0.005        → lateral-position 5.3 (s1), 7.0 (s2) mm: WORSE than raw 3.6/5.7
  1e-5 everywhere (chosen)       → pos 3.4/2.9 mm, vel 1.9/3.8 mm/s
The cost: a change of disturbance is followed slowly (d, δ converge like an average), so a gusty
vehicle needs larger DIST_* (a constant wind is still absorbed by d).

Robustness: NaN/Inf measurements (or timestamps) are rejected and counted; a message older than
the estimate, or not newer than the last one of its kind (out of order, duplicated) is counted
and ignored — the filter never runs backwards; a gap up to ``REINIT_GAP`` is predicted over with
the last command held, a longer one re-initialises from the next measurements (counted).  Yaw is
kept in [−π, π): the yaw residual is wrapped, so a truth crossing ±π moves the estimate across
the cut without a jump in R (the estimate's yaw only changes representation).  The vehicle's
clock is the only clock.

Measured with companion/sim.py, profile "paper", noise ×1 (σ 0.02 m, 0.05 m/s, 0.005 rad,
0.02 rad/s), ``run(..., estimator="raw")`` vs ``"kalman"``, same seeds, full 30 s flights:

Estimate RMS / raw RMS against the truth (3-vector norms; seeds 1 | 2, same for all four experiments
to ±0.0001): position 0.0025 / 0.0346 m (×14), velocity 0.0043–0.0051 / 0.0866 m/s (×17–20),
attitude 0.0004 / 0.0087 rad (×20), rates 0.0010–0.0013 / 0.0345 rad/s (×27–34).

max_excess after entry on the truth, raw → kalman with no estimation margin (QS_EST_K = 0)
(mm or mm/s; seed 1 | seed 2):
  altitude          z        −0.2 → −0.8 | +1.0 → −2.9     ż  +16.1 → +1.9 | +16.0 → +0.7
  lateral-position  x,y      +3.6 → +2.9 | +5.7 → +3.5
  lateral-velocity  ẋ,ẏ      −110 → −115 | −102 → −116  (raw: 2 | 1 infeasible steps; kalman 0 | 0)
  unified           z        +5.2 → +3.4 | +5.5 → +1.4     ż  +22.7 → +1.9 | +16.2 → +0.5
                    x,y      +1.6 → +2.2 | −1.7 → +0.4     ẋ,ẏ +19.5 → +3.8 | +20.3 → +4.5
Velocity: at most 4.5 mm/s against the issue's 11 mm/s (half of 22): met, ×4–30 below raw.
Position: worst 3.5 mm against the issue's 3 mm: NOT met by tuning alone.  The position error left
is low-frequency (≈1.0–1.4 mm per axis after 10 s, not white: it is the part of the measurement
noise the filter cannot average out over its memory plus a ~1 mm/s velocity error from the
attitude estimate), and it is exactly the band the barrier loop follows; the truth sits at the
estimate's boundary minus that error, i.e. ≈2.5σ of it.  Raising the process noise makes it worse,
not better (table above).  So the filter enforces each barrier k·σ of the estimate (from P) inside
its limits (companion.safety_filter.estimation_margins, QS_EST_K, default 2): then the worst position
overshoot is 0.4 mm (k = 1: 1.9 mm) and velocity 0.2 mm/s, same seeds (README, "Estimation").
Cost: ≈85–95 µs per tick (two messages, one fused update, state()) against 120–170 µs for the
draft, measured on the same loaded 2-core machine.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter

from mavlink_msgs.attitude import euler_to_rotmat, wrap_pi
from mavlink_msgs.profile import Profile

from .state import VehicleState

N = 18
POS, ETA, VEL, OMG, DAC, DOM = (slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12),
                                slice(12, 15), slice(15, 18))
# Continuous white-noise PSDs (per √Hz) of what the known-input model misses.
ACCEL_NOISE = 1e-5         # m/s² /√Hz, on ṙ̇ (fast unmodelled forces)
ANG_ACCEL_NOISE = 1e-5    # rad/s² /√Hz, on Ω̇ (rate-loop mismatch, torque saturation)
DIST_ACCEL_NOISE = 1e-5  # m/s³ /√Hz, random walk of d (wind changes)
DIST_ANG_NOISE = 1e-5     # rad/s³ /√Hz, random walk of δ
KINEMATIC_NOISE = 1e-4     # on the pure integrators r, η (rounding; their models are exact)
RATE_LOOP_HZ = 1000.0      # the autopilot's rate-loop rate (plant: physics rate; PX4: ~1 kHz)
MAX_STEP = 0.01            # s, longest prediction sub-step
REINIT_GAP = 0.5           # s, a longer silence re-initialises the filter
INIT_DIST_SIGMA = (2.0, 5.0)   # prior 1-σ of d (m/s²) and δ (rad/s²)
R_FLOOR = 1e-4             # a noise-free plant still needs a well-conditioned filter
# The η-dependent Jacobian entries, in the order _predict_step fills them.
_JR = np.array([3, 3, 4, 4, 5, 5, 3, 4, 5, 3, 5, 6, 6, 6, 7, 7, 7, 8, 8])
_JC = np.array([10, 11, 10, 11, 10, 11, 3, 3, 3, 4, 4, 3, 4, 5, 3, 4, 5, 3, 4])


@dataclass
class EstimatorCounters:
    updates: int = 0           # measurements (messages) accepted
    out_of_order: int = 0      # older than the estimate, or not newer than the last of their kind
    rejected: int = 0          # non-finite values or timestamp
    reinitialised: int = 0     # gaps longer than REINIT_GAP


class StateEstimator:
    """An EKF over [r, η, ṙ, Ω] (+ disturbances) fed with telemetry and the commands actually sent."""

    def __init__(self, profile: Profile, noise_scale: float = 1.0):
        self.profile = profile
        self.m = profile.frame.mass
        self.g = profile.frame.gravity
        self.kw = tuple(float(k) for k in profile.rate_gain)
        n = profile.noise
        sd = [max(n.position * noise_scale, R_FLOOR)] * 3 + [max(n.velocity * noise_scale, R_FLOOR)] * 3
        sa = [max(n.attitude * noise_scale, R_FLOOR)] * 3 + [max(n.rates * noise_scale, R_FLOOR)] * 3
        self._r = {"pos": np.array(sd) ** 2, "att": np.array(sa) ** 2}
        # State rows each message measures, in the message's order.
        self._rows = {"pos": np.r_[0:3, 6:9], "att": np.r_[3:6, 9:12]}
        self._H = {}
        for k, rows in self._rows.items():
            H = np.zeros((6, N)); H[np.arange(6), rows] = 1.0
            self._H[k] = (H, np.diag(self._r[k]))
        Hj = np.zeros((12, N)); Hj[np.arange(12), np.r_[self._rows["pos"], self._rows["att"]]] = 1.0
        self._H["both"] = (Hj, np.diag(np.r_[self._r["pos"], self._r["att"]]))
        self._Qc = np.diag([KINEMATIC_NOISE ** 2] * 6 + [ACCEL_NOISE ** 2] * 3 + [ANG_ACCEL_NOISE ** 2] * 3
                           + [DIST_ACCEL_NOISE ** 2] * 3 + [DIST_ANG_NOISE ** 2] * 3)
        self._A = np.zeros((N, N))
        self._A[POS, VEL] = np.eye(3)
        self._A[VEL, DAC] = np.eye(3)
        self._A[OMG, OMG] = -np.diag(self.kw)
        self._A[OMG, DOM] = np.eye(3)
        self._A[3, 9] = 1.0                      # φ̇ = p + …; the rest of W is filled per step
        self._A0 = self._A.copy()
        self._A0[ETA, OMG] = np.eye(3)
        self._q_h, self._q_cache = None, None
        self._I = np.eye(N)
        self.kf = KalmanFilter(dim_x=N, dim_z=12)
        self.t: float | None = None
        self.F_cmd = profile.frame.mass * profile.frame.gravity      # known input: thrust (N)
        self.rates_cmd = (0.0, 0.0, 0.0)                             # known input: body rates
        self.counters = EstimatorCounters()
        self._have = {"pos": False, "att": False}
        self._last = {"pos": -math.inf, "att": -math.inf}            # newest timestamp per kind
        self._pending: dict[str, np.ndarray] = {}
        self._pending_t = 0.0
        self._reset_prior()

    # -- inputs ---------------------------------------------------------------------------
    def command_sent(self, F: float, rates: tuple[float, float, float]) -> None:
        """The command the companion just sent: the model's known input from now on."""
        self._flush()      # measurements so far were taken under the previous command
        self.F_cmd, self.rates_cmd = float(F), (float(rates[0]), float(rates[1]), float(rates[2]))

    def update_position(self, t: float, pos, vel) -> bool:
        """LOCAL_POSITION_NED at vehicle time t (s): accepted (True) or counted and ignored."""
        return self._submit("pos", t, (*pos, *vel))

    def update_attitude(self, t: float, euler, rates) -> bool:
        """ATTITUDE at vehicle time t (s): accepted (True) or counted and ignored."""
        return self._submit("att", t, (*euler, *rates))

    @property
    def ready(self) -> bool:
        self._flush()
        return self._have["pos"] and self._have["att"]

    def state(self) -> VehicleState:
        self._flush()
        x = self.kf.x[:, 0].tolist()     # plain floats: the core's arithmetic is scalar
        return VehicleState(self.t, (x[0], x[1], x[2]), (x[6], x[7], x[8]),
                            euler_to_rotmat(x[3], x[4], x[5]), (x[9], x[10], x[11]))

    def std(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """1-σ of the position and velocity estimates (from the covariance P)."""
        self._flush()
        d = np.sqrt(np.clip(np.diag(self.kf.P), 0.0, None)).tolist()
        return (d[0], d[1], d[2]), (d[6], d[7], d[8])

    @property
    def disturbance(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """The estimated external acceleration d (m/s², world) and angular acceleration δ (rad/s²)."""
        self._flush()
        x = self.kf.x[:, 0]
        return tuple(x[DAC]), tuple(x[DOM])

    # -- bookkeeping ------------------------------------------------------------------------
    def _submit(self, kind: str, t: float, values) -> bool:
        try:
            z = np.array(values, dtype=float)
            t = float(t)
        except (TypeError, ValueError):
            self.counters.rejected += 1
            return False
        if z.shape != (6,) or not math.isfinite(t) or not np.isfinite(z).all():
            self.counters.rejected += 1
            return False
        if self._pending and (t != self._pending_t or kind in self._pending):
            self._flush()
        if t <= self._last[kind] or (self.t is not None and t < self.t):
            self.counters.out_of_order += 1
            return False
        self._last[kind] = t
        self._pending[kind] = z
        self._pending_t = t
        self.counters.updates += 1
        if len(self._pending) == 2:
            self._flush()
        return True

    def _flush(self) -> None:
        if not self._pending:
            return
        pend, t = self._pending, self._pending_t
        self._pending = {}
        if self.t is not None and t - self.t > REINIT_GAP:
            self.counters.reinitialised += 1
            self._reset_prior()
        if self.t is None:
            self.t = t
        else:
            self._predict(t - self.t)
            self.t = t
        fresh = [k for k in pend if not self._have[k]]
        for k in fresh:            # first measurement of its kind: take it as the estimate
            rows = self._rows[k]
            self.kf.x[rows, 0] = pend.pop(k)
            self.kf.P[rows, :] = 0.0
            self.kf.P[:, rows] = 0.0
            self.kf.P[rows, rows] = self._r[k]
            self._have[k] = True
        if not pend:
            self.kf.x[5, 0] = wrap_pi(self.kf.x[5, 0])
            return
        if len(pend) == 2:
            z = np.concatenate((pend["pos"], pend["att"]))
            H, R = self._H["both"]
            iyaw = 8
        else:
            (k, z), = pend.items()
            H, R = self._H[k]
            iyaw = 2 if k == "att" else None
        if iyaw is not None:       # measure yaw on the estimate's side of the ±π cut
            psi = self.kf.x[5, 0]
            z[iyaw] = psi + wrap_pi(z[iyaw] - psi)
        self.kf.update(z.reshape(-1, 1), R=R, H=H)
        self.kf.x[5, 0] = wrap_pi(self.kf.x[5, 0])

    def _reset_prior(self) -> None:
        """Forget everything: the next measurements of each kind initialise their states."""
        self.kf.x = np.zeros((N, 1))
        self.kf.P = np.diag([100.0] * 12 + [INIT_DIST_SIGMA[0] ** 2] * 3 + [INIT_DIST_SIGMA[1] ** 2] * 3)
        self.t = None
        self._have = {"pos": False, "att": False}

    # -- model ------------------------------------------------------------------------------
    def _predict(self, dt: float) -> None:
        if dt <= 0.0:
            return
        n_sub = max(1, math.ceil(dt / MAX_STEP - 1e-9))
        h = dt / n_sub
        for _ in range(n_sub):
            self._predict_step(h)

    def _Q(self, h: float) -> np.ndarray:
        """Discrete process noise over h: Qc h + (A Qc + Qc Aᵀ) h²/2 + A Qc Aᵀ h³/3, with A the
        attitude-independent part of the Jacobian (level hover: W = I, no tilt coupling) — the
        tilt terms change Q by O(h²) of what is already small.  Cached per h."""
        if h != self._q_h:
            A0 = self._A0
            AQ = A0 @ self._Qc
            self._q_cache = self._Qc * h + (AQ + AQ.T) * (0.5 * h * h) + (AQ @ A0.T) * (h ** 3 / 3.0)
            self._q_h = h
        return self._q_cache

    def _thrust_dir(self, phi, th, psi):
        """R(η) e3, the thrust direction (up to sign) in the world."""
        sf, cf, st, ct = math.sin(phi), math.cos(phi), math.sin(th), math.cos(th)
        sp, cp = math.sin(psi), math.cos(psi)
        return (cf * st * cp + sf * sp, cf * st * sp - sf * cp, cf * ct)

    def _predict_step(self, h: float) -> None:
        x = self.kf.x[:, 0].tolist()
        phi, th, psi = x[3], x[4], x[5]
        g, k_m = self.g, self.F_cmd / self.m
        dax, day, daz = x[12], x[13], x[14]
        # Rates in closed form for the autopilot's discrete rate loop (period hr, torque held over
        # each period): Ω_{j+1} − Ωt = (1 − Kω hr)(Ω_j − Ωt), Ωt = Ω_cmd + δ/Kω; Ω is linear within
        # a period, so the step's mean rate is Ωt + (Ω₀ − Ωt)·(1 + a)/2·(1 − aⁿ)/(n (1 − a)).
        om_mean, om_end = [], []
        hr = 1.0 / RATE_LOOP_HZ
        nr = h / hr
        for i in range(3):
            kw = self.kw[i]
            tgt = self.rates_cmd[i] + x[15 + i] / kw
            a = 1.0 - kw * hr
            an = a ** nr
            d0 = x[9 + i] - tgt
            om_mean.append(tgt + d0 * 0.5 * (1.0 + a) * (1.0 - an) / (nr * (1.0 - a)))
            om_end.append(tgt + d0 * an)
        p, q, r = om_mean

        def eta_dot(f, t_):
            sf, cf = math.sin(f), math.cos(f)
            ct = math.cos(t_)
            ct = ct if abs(ct) > 1e-3 else math.copysign(1e-3, ct)
            tt = math.sin(t_) / ct
            return (p + (sf * q + cf * r) * tt, cf * q - sf * r, (sf * q + cf * r) / ct)

        # η: midpoint rule with the step's mean rates.
        e0 = eta_dot(phi, th)
        fm, tm, pm = phi + 0.5 * h * e0[0], th + 0.5 * h * e0[1], psi + 0.5 * h * e0[2]
        em = eta_dot(fm, tm)
        f1, t1, p1 = phi + h * em[0], th + h * em[1], psi + h * em[2]
        # ṙ̇ at the three stages; Simpson for ṙ, ∫(h − s) a ds ≈ h²(a0 + 2 a_m)/6 for r.
        b0 = self._thrust_dir(phi, th, psi)
        bm = self._thrust_dir(fm, tm, pm)
        b1 = self._thrust_dir(f1, t1, p1)
        dist = (dax, day, daz + g)
        a0 = [dist[i] - k_m * b0[i] for i in range(3)]
        am = [dist[i] - k_m * bm[i] for i in range(3)]
        a1 = [dist[i] - k_m * b1[i] for i in range(3)]
        xn = list(x)
        for i in range(3):
            v0 = x[6 + i]
            xn[i] = x[i] + h * v0 + h * h * (a0[i] + 2.0 * am[i]) / 6.0
            xn[6 + i] = v0 + h * (a0[i] + 4.0 * am[i] + a1[i]) / 6.0
            xn[9 + i] = om_end[i]
        xn[3], xn[4], xn[5] = f1, t1, wrap_pi(p1)

        # Covariance: Jacobian at the start of the step (only its η-dependent entries change).
        sf, cf, st, ct = math.sin(phi), math.cos(phi), math.sin(th), math.cos(th)
        sp, cp = math.sin(psi), math.cos(psi)
        ct = ct if abs(ct) > 1e-3 else math.copysign(1e-3, ct)
        tt, sec2 = st / ct, 1.0 / (ct * ct)
        p0, q0, r0 = x[9], x[10], x[11]
        # η̇ = W(η) Ω, ZYX: φ̇ = p + sφ tθ q + cφ tθ r, θ̇ = cφ q − sφ r, ψ̇ = (sφ q + cφ r)/cθ;
        # ṙ̇ = g e3 − (F/m) R e3 + d, R e3 = (cφ sθ cψ + sφ sψ, cφ sθ sψ − sφ cψ, cφ cθ).
        A = self._A
        A[_JR, _JC] = (
            sf * tt, cf * tt, cf, -sf, sf / ct, cf / ct,
            (cf * q0 - sf * r0) * tt, -sf * q0 - cf * r0, (cf * q0 - sf * r0) / ct,
            (sf * q0 + cf * r0) * sec2, (sf * q0 + cf * r0) * st * sec2,
            k_m * (sf * st * cp - cf * sp), -k_m * cf * ct * cp, k_m * (cf * st * sp - sf * cp),
            k_m * (sf * st * sp + cf * cp), -k_m * cf * ct * sp, -k_m * (cf * st * cp + sf * sp),
            k_m * sf * ct, k_m * cf * st)
        Ah = A * h
        Phi = self._I + Ah + 0.5 * (Ah @ Ah)
        P = self.kf.P
        self.kf.P = Phi @ P @ Phi.T + self._Q(h)
        self.kf.x = np.array(xn).reshape(N, 1)
