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
Q = Qc dt + (A Qc + Qc Aᵀ) dt²/2 + A Qc Aᵀ dt³/3 (white-noise PSDs Qc below; cached per dt).  The
update is filterpy's ``KalmanFilter.update`` (Joseph form) computed on the blocks H selects — H P is
rows of P and H P Hᵀ a sub-block, S⁻¹ by Cholesky — on the KalmanFilter's own x and P (``_update``;
tests check it against filterpy's); the two messages of one vehicle timestamp are fused in one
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

Measured with companion/tools/sim.py, profile "paper", noise ×1 (σ 0.02 m, 0.05 m/s, 0.005 rad,
0.02 rad/s), ``run(..., estimator="raw")`` vs ``"kalman"``, same seeds, full 30 s flights:

Estimate RMS / raw RMS against the truth (3-vector norms; seeds 1 | 2, same for all four experiments
to ±0.0001): position 0.0025 / 0.0346 m (×14), velocity 0.0043–0.0051 / 0.0866 m/s (×17–20),
attitude 0.0004 / 0.0087 rad (×20), rates 0.0010–0.0013 / 0.0345 rad/s (×27–34).

Per-axis excess after entry (max_i(|s_i − c_i| − p_i), the judge before design.md §9's Euclidean distance) on the
truth, raw → kalman with no estimation margin (QS_EST_K = 0)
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
its limits (companion.law.safety_filter.estimation_margins, QS_EST_K, default 2): then the worst position
overshoot is 0.4 mm (k = 1: 1.9 mm) and velocity 0.2 mm/s, same seeds (README, "Estimation").
Cost: ≈40 µs per tick in a tight loop, ≈65 µs inside the bench's replay (two messages, one fused
update, state(), std()), against ≈80 / ≈110 µs with filterpy's generic ``update`` (full H products,
an explicit inverse, copies of x, P and z) and a Q recomputed whenever dt changed in its last bit.

Compiled (issue 14): on the native core ``StateEstimator(...)`` makes a ``NativeStateEstimator``, this estimator
ported whole to Rust (companion/native/src/estimator.rs; the class below stays the reference, and pure Python on
the python core).  Replaying ``bench.record_flight(3000)``'s telemetry, both cores in the same run (on a machine
where the reference's tick took ≈100 µs, not the ≈65 above): a tick (two messages, state(), std()) 98–101 →
8.1–8.4 µs median, ``state_at(t + 0.003)`` 35–36 → 3.9 µs.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mavlink_msgs.attitude import euler_to_rotmat, wrap_pi
from mavlink_msgs.profile import Profile

from .bridge import RATE_LOOP_HZ


def _dposv():
    """LAPACK's Cholesky solve (scipy, filterpy's own dependency), imported when the reference first updates:
    ``scipy.linalg`` costs 0.3 s of a launch, and the native core never calls it (issue 11: commanding within
    a second of launch)."""
    global _DPOSV
    if _DPOSV is None:
        from scipy.linalg.lapack import dposv
        _DPOSV = dposv
    return _DPOSV


_DPOSV = None


def _kalman_filter_class():
    """filterpy's ``KalmanFilter``, imported without the rest of filterpy.

    ``import filterpy`` runs the package's ``__init__``, which imports every subpackage (every filter, and through
    ``filterpy.stats`` all of scipy.stats and scipy.ndimage): 0.6 s of the companion's 0.8 s of imports, when a
    restarted companion must be commanding within a second (issue 11).  Here the one module we use,
    ``filterpy/kalman/kalman_filter.py``, is loaded under its own name with the two packages above it present
    but not run, and the one name it takes from ``filterpy.stats`` (``logpdf``, for a likelihood we never ask
    for) is a stand-in that imports the real one if it is ever called; ``filterpy.common`` is its helpers module
    alone (the package imports scipy.linalg).  The stand-ins are removed at once: a
    later ``import filterpy`` (the tests do) runs the real packages, which find this module and reuse it."""
    import importlib.util
    import sys
    import types
    name = "filterpy.kalman.kalman_filter"
    if name in sys.modules:
        return sys.modules[name].KalmanFilter
    root = importlib.util.find_spec("filterpy").submodule_search_locations[0]
    stand_ins = {}
    for pkg, path in (("filterpy", root), ("filterpy.kalman", root + "/kalman")):
        if pkg not in sys.modules:
            m = types.ModuleType(pkg)
            m.__path__ = [path]
            stand_ins[pkg] = m
    if "filterpy.common" not in sys.modules:
        # Its __init__ imports discretization and kinematic, which import scipy.linalg (0.3 s): the module
        # takes only pretty_str and reshape_z, from helpers.py, which imports numpy alone.
        common = types.ModuleType("filterpy.common")
        common.__path__ = [root + "/common"]
        stand_ins["filterpy.common"] = common
    if "filterpy.stats" not in sys.modules:
        stats = types.ModuleType("filterpy.stats")

        def logpdf(*args, **kwargs):
            from filterpy.stats.stats import logpdf as real
            return real(*args, **kwargs)
        stats.logpdf = logpdf
        stand_ins["filterpy.stats"] = stats
    sys.modules.update(stand_ins)
    try:
        if "filterpy.common" in stand_ins:
            helpers = importlib.import_module("filterpy.common.helpers")
            stand_ins["filterpy.common"].pretty_str = helpers.pretty_str
            stand_ins["filterpy.common"].reshape_z = helpers.reshape_z
        spec = importlib.util.spec_from_file_location(name, root + "/kalman/kalman_filter.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    except BaseException:
        sys.modules.pop(name, None)
        raise
    finally:
        for pkg, m in stand_ins.items():
            if sys.modules.get(pkg) is m:
                del sys.modules[pkg]
    return module.KalmanFilter


KalmanFilter = _kalman_filter_class()
from .state import VehicleState

N = 18
POS, ETA, VEL, OMG, DAC, DOM = (slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12),
                                slice(12, 15), slice(15, 18))
# Continuous white-noise PSDs (per √Hz) of what the known-input model misses.
ACCEL_NOISE = 1e-5         # m/s² /√Hz, on ṙ̇ (fast unmodelled forces)
ANG_ACCEL_NOISE = 1e-5    # rad/s² /√Hz, on Ω̇ (rate-loop mismatch, torque saturation)
DIST_ACCEL_NOISE = 0.01  # m/s³ /√Hz, random walk of d while the air is calm
# The paper's flights were tuned with 1e-5 (no wind).  With it the estimate of d followed a gust like a slow
# average, 0.15 m/s and 6 cm RMS off the truth in a campaign flight (raw telemetry: 0.016 m/s), and the truth
# left an altitude set by 0.22 m while the estimate stayed inside; even a gust of 4 % of g (σ) left the estimate
# 2.5 cm RMS off, overconfident (σ ~1 mm), with velocity innovations that looked consistent.  0.1 follows gusts
# but makes a calm flight's estimate noisier and its margins wider (paper lateral-position 5 cm inside its
# limit).  Measured (paper's four + five gusty campaign flights, worst excess): calm 1e-5 → +30 mm on a
# near-calm flight; 0.01 → paper's four ≤ +0.1 mm, gusty flights −104 … +5.3 mm; 0.03 → +27 mm.  So 0.01 while
# calm, and the random walk is switched to GUST_ACCEL_NOISE
# while the velocity innovations say the model misses something (their normalised square, averaged over
# GUST_TAU, above GUST_ENTER per component) or the estimate of d itself moves (GUST_MOVE, below), and back
# once d has been steady for GUST_HOLD (GUST_EXIT).
# m/s³ /√Hz.  An Ornstein–Uhlenbeck gust of 1-σ s and correlation time τ changes at 2s²/τ (PSD): the envelope's
# 0.24 m/s² over 2.5 s is 0.2; measured on eight gusty campaign flights, 0.1 → 0.3 → 1.0: worst lateral velocity
# +26.6 → +15.4 → −1.2 mm/s on one, but 1.0 let another (rotors) go infeasible for 344 steps (+1.2 m); 0.3 the best.
GUST_ACCEL_NOISE = 0.3
GUST_TAU = 0.2           # s, averaging of the normalised innovation squared
GUST_ENTER = 2.0         # x its expected value (1 per component)
GUST_HOLD = 2.0          # s: gusty until d has been steady this long
# A gust whose velocity innovations stay inside the telemetry noise leaves the NIS quiet (measured: campaign flight
# 14, px4-sih-quadx, gusts 0.28 N σ at noise ×0.76: d̂ lagged by 0.2 m/s² with σ_d 0.008, the switch never
# fired, the truth left a lateral velocity set by +72 mm/s), but the calm model's d̂ still moves.  So calm also
# turns gusty when d̂'s 0.5 s averages (GUST_AVG_N samples at 10 Hz) spread by more than GUST_MOVE over the last
# GUST_MOVE_N of them, once σ_d has converged below GUST_MOVE_SIGMA over that window (d̂'s first convergence is
# not a gust); gusty turns calm again when the averages over GUST_HOLD spread by less than GUST_EXIT (the gusty
# model's own d̂ moves ~0.05–0.09 at hover in calm air).  Hover, paper profile, share of time gusty: calm air and
# a steady 20 % wind 0.00 (GUST_MOVE 0.025: 0.08), gusts of 2 % of the weight 0.95 (NIS alone: 0.89).  On the
# 100 flights of ``campaign --n 100 --seed 1``: 51 → 61 held, none lost (GUST_MOVE 0.02: 64, but false gusts
# in calm air; GUST_EXIT 0.15: 59).
GUST_MOVE = 0.03          # m/s², per axis
GUST_MOVE_N = 6           # averages: the last 1 s
GUST_MOVE_SIGMA = 0.03    # m/s²
GUST_EXIT = 0.1           # m/s², per axis
GUST_AVG_N = 5            # 10 Hz samples: 0.5 s averages
# Unknown air is gusty until shown calm (the exit rule above: in calm air after ~2.2 s): how fast d may walk
# is not known yet, and the calm model's small walk let the margins trust a d̂ still being learnt (campaign
# flight 64: a gust's vertical part, 0.1 m/s² that d̂ lagged, took the truth out of an altitude set by 0.8 m
# before the movement trigger could fire; 100 campaign flights 68 -> 77 held).
START_GUSTY = True
DIST_ANG_NOISE = 1e-5     # rad/s³ /√Hz, random walk of δ
KINEMATIC_NOISE = 1e-4     # on the pure integrators r, η (rounding; their models are exact)
# While the vehicle is not following our commands (not yet in OFFBOARD, disarmed, on the ground under its own
# controller) the input is unknown: rates held, thrust balancing gravity, and the draft's process noise, as
# if nothing were known.  Taking the commands sent as the input then (measured beside PX4 SITL: PX4 ignored
# them until OFFBOARD) put the estimate 2–6 m above the vehicle at the switch, and every flight flipped.
UNKNOWN_ACCEL_NOISE = 2.0       # m/s² /√Hz
UNKNOWN_ANG_ACCEL_NOISE = 8.0   # rad/s² /√Hz
MAX_STEP = 0.01            # s, longest prediction sub-step
ACT_QUANTUM = 5e-4         # s: a command's act time is rounded to this (the plant's rate loop runs at 1 kHz)
REINIT_GAP = 0.5           # s, a longer silence re-initialises the filter
# Out-of-sequence measurements: a sample older than the estimate by up to OOSM_HORIZON (vehicle time) is
# fused by re-filtering from the last checkpoint before it (kept after every update) through every later
# sample and command switch.  Dropping such samples, as the filter did, wasted 71 % of the ticks under 20 ms
# of jitter at 250 Hz (fault proxy, README "Real time").  Older ones are counted and ignored: the timing watch
# (runtime/core.py DELAY_HOLD) brakes before they matter.
OOSM_HORIZON = 0.1
INIT_DIST_SIGMA = (2.0, 5.0)   # prior 1-σ of d (m/s²) and δ (rad/s²)
R_FLOOR = 1e-4             # a noise-free plant still needs a well-conditioned filter
# The η-dependent Jacobian entries, in the order _predict_step fills them.
_JR = np.array([3, 3, 4, 4, 5, 5, 3, 4, 5, 3, 5, 6, 6, 6, 7, 7, 7, 8, 8])
_JC = np.array([10, 11, 10, 11, 10, 11, 3, 3, 3, 4, 4, 3, 4, 5, 3, 4, 5, 3, 4])
_JFLAT = _JR * N + _JC        # the same entries in the flattened (C-order) A
_H_CACHE_MAX = 64             # distinct sub-step lengths remembered (ms timestamps give a handful)


def _moved(hist) -> float:
    """How far d has moved over ``hist`` (10 Hz samples): the spread of its 0.5 s averages, largest axis."""
    n = len(hist)
    if n < GUST_AVG_N:
        return 0.0
    out = 0.0
    for i in range(3):
        avg = [sum(h[1][i] for h in hist[j:j + GUST_AVG_N]) / GUST_AVG_N for j in range(n - GUST_AVG_N + 1)]
        out = max(out, max(avg) - min(avg))
    return out


# State rows each message measures, in the message's order.
_ROWS = {"pos": np.r_[0:3, 6:9], "att": np.r_[3:6, 9:12]}


def _measurement_variances(profile: Profile, noise_scale: float) -> dict[str, np.ndarray]:
    """R's diagonal per message kind: the profile's telemetry noise (scaled, 1-σ floored at R_FLOOR), squared."""
    n = profile.noise
    sd = [max(n.position * noise_scale, R_FLOOR)] * 3 + [max(n.velocity * noise_scale, R_FLOOR)] * 3
    sa = [max(n.attitude * noise_scale, R_FLOOR)] * 3 + [max(n.rates * noise_scale, R_FLOOR)] * 3
    return {"pos": np.array(sd) ** 2, "att": np.array(sa) ** 2}


def _selections(r: dict[str, np.ndarray]) -> dict[str, tuple]:
    """H only selects states: per update kind, the selected rows (in the measurement's order), the flat indices of
    the sub-block H P Hᵀ of P, R's diagonal and R as a matrix."""
    sel = {}
    for k, rows in (("pos", _ROWS["pos"]), ("att", _ROWS["att"]), ("both", np.r_[_ROWS["pos"], _ROWS["att"]])):
        rk = np.r_[r["pos"], r["att"]] if k == "both" else r[k]
        sel[k] = (rows, rows[:, None] * N + rows, rk, np.diag(rk))
    return sel


def _as_measurement(t, values) -> tuple[float, np.ndarray] | None:
    """A message's timestamp and its six values as floats, or None when they are not that (counted as rejected)."""
    try:
        z = np.array(values, dtype=float)
        t = float(t)
    except (TypeError, ValueError):
        return None
    if z.shape != (6,):
        return None
    return t, z


@dataclass(frozen=True)
class _Checkpoint:
    """The filter after the update at vehicle time t (what re-filtering starts again from)."""
    t: float
    x: np.ndarray
    P: np.ndarray
    F_cmd: float
    rates_cmd: tuple
    gusty: bool
    nis: float
    nis_t: float | None
    d_hist: list
    switch_seq: int


@dataclass
class EstimatorCounters:
    updates: int = 0           # measurements (messages) accepted
    out_of_order: int = 0      # duplicated, or older than the estimate by more than OOSM_HORIZON
    late_fused: int = 0        # older than the estimate, fused by re-filtering (of `updates`)
    rejected: int = 0          # non-finite values or timestamp
    reinitialised: int = 0     # gaps longer than REINIT_GAP


class StateEstimator:
    """An EKF over [r, η, ṙ, Ω] (+ disturbances) fed with telemetry and the commands actually sent.

    This class is the reference, pure Python.  On the native core (``core``; None: the process's, QS_CORE)
    ``StateEstimator(...)`` makes a :class:`NativeStateEstimator` instead: the same estimator compiled whole."""

    def __new__(cls, profile: Profile | None = None, noise_scale: float = 1.0, act_sigma: float = 0.0,
                core: str | None = None):
        # (no profile: copy and pickle re-making an instance of the class they were given)
        from . import native
        if cls is StateEstimator and profile is not None and native.kalman_native(core):
            cls = NativeStateEstimator
        return super().__new__(cls)

    def __init__(self, profile: Profile, noise_scale: float = 1.0, act_sigma: float = 0.0, core: str | None = None):
        # 1-σ of when a command really starts to act (s; 0 in lockstep, where it acts at the tick).  In real
        # time the autopilot picks a setpoint up at its next rate-loop cycle after it arrives, so the time is
        # known to a cycle at best.  Each switch then leaves a rate error Kω·ΔΩ·δt that the model cannot
        # know; taken as exact, a 0.5–1 ms error on commands that change 0.16 rad/s a tick made the rate
        # estimate 3 mrad/s and the velocity 18 mm/s wrong (RMS; 1.5 mm/s with the plant's own act times:
        # a replay of one real-time flight's tlog).  So each switch adds that error's covariance to P.
        self.act_sigma = float(act_sigma)
        self._take_profile(profile, noise_scale)
        self._Qc = np.diag([KINEMATIC_NOISE ** 2] * 6 + [ACCEL_NOISE ** 2] * 3 + [ANG_ACCEL_NOISE ** 2] * 3
                           + [DIST_ACCEL_NOISE ** 2] * 3 + [DIST_ANG_NOISE ** 2] * 3)
        self._Qc_gust = self._Qc.copy()
        self._Qc_gust[DAC, DAC] = np.eye(3) * GUST_ACCEL_NOISE ** 2
        self._nis = 0.0                 # averaged normalised velocity innovation squared, per component
        self._nis_t: float | None = None
        self._d_hist: list = []         # (t, d) over the last GUST_HOLD s
        self._Qc_unknown = self._Qc.copy()
        self._Qc_unknown[VEL, VEL] = np.eye(3) * UNKNOWN_ACCEL_NOISE ** 2
        self._Qc_unknown[OMG, OMG] = np.eye(3) * UNKNOWN_ANG_ACCEL_NOISE ** 2
        self.input_known = True        # the commands sent act (see input_unknown)
        self._A = np.zeros((N, N))
        self._A[POS, VEL] = np.eye(3)
        self._A[VEL, DAC] = np.eye(3)
        self._A[OMG, OMG] = -np.diag(self.kw)
        self._A[OMG, DOM] = np.eye(3)
        self._A[3, 9] = 1.0                      # φ̇ = p + …; the rest of W is filled per step
        self._A0 = self._A.copy()
        self._A0[ETA, OMG] = np.eye(3)
        self._Aflat = self._A.reshape(-1)      # a view: the Jacobian's entries are set through it
        self._h_cache: dict[float, tuple] = {}
        self._I = np.eye(N)
        self.kf = KalmanFilter(dim_x=N, dim_z=12)
        self.t: float | None = None
        self.F_cmd = profile.frame.mass * profile.frame.gravity      # known input: thrust (N)
        self.rates_cmd = (0.0, 0.0, 0.0)                             # known input: body rates
        self.counters = EstimatorCounters()
        self._have = {"pos": False, "att": False}
        self._last = {"pos": -math.inf, "att": -math.inf}            # newest timestamp per kind
        self._pending: dict[str, np.ndarray] = {}
        self._queue: list[tuple[float, tuple]] = []   # (vehicle time it acts, (F, rates)) of commands in flight
        self._pending_t = 0.0
        # Re-filtering (OOSM_HORIZON): checkpoints after each update, the samples fused since, and the input
        # switches made since (numbered, so that a checkpoint knows which came after it).
        self._hist: list[_Checkpoint] = []
        self._meas: list[tuple[float, str, np.ndarray]] = []
        self._switches: list[tuple[int, float, tuple]] = []
        self._switch_seq = 0
        self._reset_prior()

    def _take_profile(self, profile: Profile, noise_scale: float) -> None:
        """What both variants read from the profile: the model's constants and the measurements' noise."""
        self.profile = profile
        self.m = profile.frame.mass
        self.g = profile.frame.gravity
        self.kw = tuple(float(k) for k in profile.rate_gain)
        self._r = _measurement_variances(profile, noise_scale)
        self._rows = _ROWS
        self._sel = _selections(self._r)

    # -- inputs ---------------------------------------------------------------------------
    def command_sent(self, F: float, rates: tuple[float, float, float], t_act: float | None = None) -> None:
        """The command the companion just sent: the model's known input from vehicle time ``t_act``
        on (None, or not after the estimate's time: from now on).

        In real time a command reaches the autopilot a few ms after the tick it answers, and a
        second one (the answer to the commander's nominal) can follow within the same tick; taking
        each as the input from the tick on, as lockstep does, made the model wrong by a changing
        input and the truth left a lateral set by 18-60 mm while the estimate said inside (README,
        "Real time")."""
        self._flush()      # measurements so far were taken under the previous command
        cmd = (float(F), (float(rates[0]), float(rates[1]), float(rates[2])))
        if not self.input_known:
            self.input_known = True
            t_act = None               # from now on: there was no known command to switch from
            self._forget_history()     # re-filtering never crosses a change of what the input is
        if t_act is None or self.t is None or t_act <= self.t:
            self._switch(cmd)
            self._queue.clear()
            return
        t_act = round(t_act / ACT_QUANTUM) * ACT_QUANTUM    # few distinct sub-steps: Q stays cached
        while self._queue and self._queue[-1][0] >= t_act:  # a later command supersedes
            self._queue.pop()
        self._queue.append((t_act, cmd))

    def input_unknown(self) -> None:
        """The vehicle is not following our commands (until the next command_sent): predict with the rates
        held, thrust balancing gravity and large process noise."""
        self._flush()
        self.input_known = False
        self._queue.clear()
        self._forget_history()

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
        x = self._xv.tolist()            # plain floats: the core's arithmetic is scalar
        d = self.kf.P.diagonal().tolist()
        sq = math.sqrt
        return VehicleState(self.t, (x[0], x[1], x[2]), (x[6], x[7], x[8]),
                            euler_to_rotmat(x[3], x[4], x[5]), (x[9], x[10], x[11]),
                            (x[12], x[13], x[14]),
                            (sq(max(d[12], 0.0)), sq(max(d[13], 0.0)), sq(max(d[14], 0.0))))

    def std(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """1-σ of the position and velocity estimates (from the covariance P)."""
        self._flush()
        d = self.kf.P.diagonal().tolist()
        sq = math.sqrt
        return ((sq(max(d[0], 0.0)), sq(max(d[1], 0.0)), sq(max(d[2], 0.0))),
                (sq(max(d[6], 0.0)), sq(max(d[7], 0.0)), sq(max(d[8], 0.0))))

    @property
    def innovation(self) -> float:
        """The velocity innovation's normalised square, averaged over GUST_TAU (1 per component when the model
        fits the vehicle; the gust model switches on above GUST_ENTER)."""
        return self._nis

    def dist_walk(self) -> float:
        """The random walk of d the model assumes now (m/s³/√Hz): GUST_ACCEL_NOISE while gusty."""
        return GUST_ACCEL_NOISE if self.gusty else DIST_ACCEL_NOISE

    def omega_std(self) -> tuple[float, float, float]:
        """1-σ of the body-rate estimate (rad/s)."""
        self._flush()
        d = self.kf.P.diagonal().tolist()
        return tuple(math.sqrt(max(v, 0.0)) for v in d[OMG])

    @property
    def disturbance(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """The estimated external acceleration d (m/s², world) and angular acceleration δ (rad/s²)."""
        self._flush()
        x = self.kf.x[:, 0]
        return tuple(x[DAC]), tuple(x[DOM])

    # -- bookkeeping ------------------------------------------------------------------------
    def _submit(self, kind: str, t: float, values) -> bool:
        m = _as_measurement(t, values)
        if m is None:
            self.counters.rejected += 1
            return False
        t, z = m
        if not math.isfinite(t) or not all(map(math.isfinite, z.tolist())):
            self.counters.rejected += 1
            return False
        if self._pending and (t != self._pending_t or kind in self._pending):
            self._flush()
        if self.t is not None and t < self.t:
            if not self._fuse_late(kind, t, z):
                self.counters.out_of_order += 1
                return False
            self.counters.updates += 1
            self.counters.late_fused += 1
            return True
        if t <= self._last[kind]:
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
            self._predict_to(t)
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
            if fresh and self._have["pos"] and self._have["att"]:
                self._checkpoint(t, {})     # the first estimate: a late sample may re-filter from here
            return
        if len(pend) == 2:
            z = np.concatenate((pend["pos"], pend["att"]))
            k, iyaw = "both", 8
        else:
            (k, z), = pend.items()
            iyaw = 2 if k == "att" else None
        x = self.kf.x
        if iyaw is not None:       # measure yaw on the estimate's side of the ±π cut
            psi = float(x[5, 0])
            z[iyaw] = psi + wrap_pi(z[iyaw] - psi)
        nis = self._update(z, *self._sel[k])
        x[5, 0] = wrap_pi(float(x[5, 0]))
        if nis is not None:
            self._watch_gusts(t, nis)
        self._checkpoint(t, pend)

    # -- out-of-sequence measurements (OOSM_HORIZON) ----------------------------------------------
    def _checkpoint(self, t: float, fused: dict[str, np.ndarray]) -> None:
        """Remember the samples just fused and the filter after them; forget what the horizon no longer needs
        (the newest checkpoint older than the horizon stays: a late sample re-filters from it)."""
        for kind, z in fused.items():
            self._meas.append((t, kind, z.copy()))
        self._hist.append(_Checkpoint(t, self._xv.copy(), self.kf.P.copy(), self.F_cmd, self.rates_cmd, self.gusty,
                                      self._nis, self._nis_t, list(self._d_hist), self._switch_seq))
        hist = self._hist
        old = 0
        while old + 1 < len(hist) and hist[old + 1].t < t - OOSM_HORIZON:
            old += 1
        if old:
            del hist[:old]
            t0, seq0 = hist[0].t, hist[0].switch_seq
            self._meas = [m for m in self._meas if m[0] > t0]
            self._switches = [w for w in self._switches if w[0] > seq0]

    def _forget_history(self) -> None:
        self._hist, self._meas, self._switches = [], [], []

    def _fuse_late(self, kind: str, t: float, z: np.ndarray) -> bool:
        """Fuse a sample older than the estimate: back to the newest checkpoint before it, then every sample
        since (the late one in its place) and every input switch since, in time order.  The result is the
        filter that would have run had the samples come in order.  False: too old, or a duplicate."""
        if t < self.t - OOSM_HORIZON or any(m[0] == t and m[1] == kind for m in self._meas):
            return False
        i = len(self._hist) - 1
        while i >= 0 and self._hist[i].t >= t:
            i -= 1
        if i < 0:
            return False
        cp = self._hist[i]
        later = sorted([m for m in self._meas if m[0] > cp.t] + [(t, kind, z)], key=lambda m: m[0])
        # Switches made after the checkpoint happen again at their times, ahead of the commands still in flight.
        self._queue = [(te, cmd) for seq, te, cmd in self._switches if seq > cp.switch_seq] + self._queue
        self._switches = [w for w in self._switches if w[0] <= cp.switch_seq]
        self._meas = [m for m in self._meas if m[0] <= cp.t]
        del self._hist[i + 1:]
        self._xv[:] = cp.x
        self.kf.P = cp.P.copy()
        self.t, self.F_cmd, self.rates_cmd, self.gusty = cp.t, cp.F_cmd, cp.rates_cmd, cp.gusty
        self._nis, self._nis_t, self._d_hist = cp.nis, cp.nis_t, list(cp.d_hist)
        j = 0
        while j < len(later):                 # one update per timestamp, as in order
            ts = later[j][0]
            while j < len(later) and later[j][0] == ts:
                self._pending[later[j][1]] = later[j][2].copy()
                j += 1
            self._pending_t = ts
            self._flush()
        return True

    def _watch_gusts(self, t: float, nis: float) -> None:
        """Switch the disturbance model between calm and gusty (see GUST_ACCEL_NOISE)."""
        if self._nis_t is None:
            self._nis_t, self._nis = t, 1.0
        a = min(1.0, max(t - self._nis_t, 0.0) / GUST_TAU)
        self._nis += a * (nis - self._nis)
        self._nis_t = t
        hist = self._d_hist
        if not hist or t - hist[-1][0] >= 0.1:          # d sampled at 10 Hz: its spread over GUST_HOLD
            hist.append((t, (float(self._xv[12]), float(self._xv[13]), float(self._xv[14])),
                         float(self.kf.P.diagonal()[DAC].max())))
            while hist[0][0] < t - GUST_HOLD:
                hist.pop(0)
            if self.gusty and self._nis <= GUST_ENTER and hist[0][0] <= t - 0.9 * GUST_HOLD:
                if _moved(hist) < GUST_EXIT:
                    self.gusty = False
            elif not self.gusty and len(hist) >= GUST_MOVE_N + GUST_AVG_N - 1:
                win = hist[-(GUST_MOVE_N + GUST_AVG_N - 1):]
                if all(h[2] < GUST_MOVE_SIGMA ** 2 for h in win) and _moved(win) > GUST_MOVE:
                    self.gusty = True
        if self._nis > GUST_ENTER:
            self.gusty = True

    def _update(self, z: np.ndarray, rows: np.ndarray, block: np.ndarray, r: np.ndarray, R: np.ndarray
                ) -> float | None:
        """filterpy's ``KalmanFilter.update`` (Joseph form) for a measurement z = H x + v, v ~ N(0, R),
        where H only selects ``rows`` of the state: term for term the same algebra, on the filter's
        own x and P, without multiplying by H —

            H P = P[rows, :],  S = H P Hᵀ + R = P[rows][:, rows] + R,  Kᵀ = S⁻¹ H P (Cholesky),
            x ← x + K (z − x[rows]),
            P ← (I − K H) P (I − K H)ᵀ + K R Kᵀ = A − (A Hᵀ − K R) Kᵀ  with  A = P − K (H P),

        as P and S are symmetric.  ~15 numpy calls on 18×18 and an explicit inverse become 9 calls on
        the selected blocks (tests/test_estimator.py checks it against ``filterpy.kalman.update``)."""
        kf = self.kf
        P = kf.P
        HP = P.take(rows, 0)                     # H P (k×18)
        S = P.take(block)
        S += R                                   # H P Hᵀ + R
        # Kᵀ = S⁻¹ H P by Cholesky; LAPACK works in place on Fortran-ordered copies: Sᵀ (= S) and
        # (P Hᵀ)ᵀ (= H P), the transposes of C-ordered arrays, are that already.
        _, KT, info = _dposv()(S.T, P.take(rows, 1).T, overwrite_a=1, overwrite_b=1)
        if info != 0:                            # S not numerically positive definite: LU, as filterpy
            KT = np.linalg.solve(P.take(block) + R, HP)
        K = KT.T
        xv = self._xv
        nu = z - xv.take(rows)
        xv += nu @ KT
        # velocity rows (6..8) come 4th-6th in the position message: their normalised innovation squared
        nis = None
        if rows[3] == 6:
            sv = (P.take(block[3:6, 3:6].diagonal()) + r[3:6]).tolist()
            n3 = nu[3:6].tolist()
            nis = (n3[0] * n3[0] / sv[0] + n3[1] * n3[1] / sv[1] + n3[2] * n3[2] / sv[2]) / 3.0
        A = P - K @ HP                           # (I − K H) P
        kf.P = A - (A.take(rows, 1) - K * r) @ KT
        return nis

    def _reset_prior(self) -> None:
        """Forget everything: the next measurements of each kind initialise their states."""
        self.kf.x = np.zeros((N, 1))
        self._xv = self.kf.x[:, 0]                 # a view: x is updated in place, never rebound
        self.kf.P = np.diag([100.0] * 12 + [INIT_DIST_SIGMA[0] ** 2] * 3 + [INIT_DIST_SIGMA[1] ** 2] * 3)
        self.t = None
        self._have = {"pos": False, "att": False}
        self._queue = []
        self._nis_t, self._d_hist = None, []
        self.gusty = START_GUSTY        # the disturbance model switched to GUST_ACCEL_NOISE
        self._forget_history()

    def state_at(self, t: float) -> VehicleState:
        """The estimate predicted to vehicle time t (≥ its own) under the commands sent, without
        changing the filter: what a command computed now will act on (design.md §5)."""
        self._flush()
        if self.t is None or t <= self.t:
            return self.state()
        saved = (self._xv.copy(), self.kf.P.copy(), self.t, self.F_cmd, self.rates_cmd, list(self._queue),
                 len(self._switches), self._switch_seq)
        self._predict_to(t)
        out = self.state()
        x, P, self.t, self.F_cmd, self.rates_cmd, self._queue, n_sw, self._switch_seq = saved
        del self._switches[n_sw:]
        self._xv[:] = x
        self.kf.P = P
        return out

    # -- model ------------------------------------------------------------------------------
    def _predict_to(self, t: float) -> None:
        """Predict from self.t to t, switching the input where a command in flight takes effect."""
        q = self._queue
        while q and q[0][0] <= t:
            t_act, cmd = q.pop(0)
            self._predict(t_act - self.t)
            self.t = max(self.t, t_act)
            self._switch(cmd)
        self._predict(t - self.t)
        self.t = t

    def _switch(self, cmd) -> None:
        """The input changes to ``cmd`` = (F, rates) now; with an uncertain switch time (act_sigma) the
        rates' covariance grows by that of Kω·ΔΩ·δt (one δt for all axes: rank one)."""
        if self.act_sigma > 0.0 and self.t is not None:
            old = self.rates_cmd
            g = np.array([k * (n - o) for k, n, o in zip(self.kw, cmd[1], old)])
            if g.any():
                self.kf.P[OMG, OMG] += (self.act_sigma ** 2) * np.outer(g, g)
        self.F_cmd, self.rates_cmd = cmd
        if self.t is not None:
            self._switch_seq += 1
            self._switches.append((self._switch_seq, self.t, cmd))

    def _predict(self, dt: float) -> None:
        if dt <= 0.0:
            return
        n_sub = max(1, math.ceil(dt / MAX_STEP - 1e-9))
        h = dt / n_sub
        for _ in range(n_sub):
            self._predict_step(h)

    def _step_constants(self, h: float) -> tuple:
        """What a sub-step of length h needs that depends on h alone, cached per h (ms timestamps
        differenced in floating point give a handful of distinct h, not one):

        * Q, the discrete process noise over h: Qc h + (A Qc + Qc Aᵀ) h²/2 + A Qc Aᵀ h³/3, with A the
          attitude-independent part of the Jacobian (level hover: W = I, no tilt coupling) — the
          tilt terms change Q by O(h²) of what is already small;
        * per axis of the discrete rate loop (see _predict_step): aⁿ and (1 + a)/2·(1 − aⁿ)/(n (1 − a))."""
        key = (h, self.input_known, self.gusty)
        c = self._h_cache.get(key)
        if c is None:
            if len(self._h_cache) >= _H_CACHE_MAX:
                self._h_cache.clear()
            A0 = self._A0
            Qc = self._Qc_unknown if not self.input_known else self._Qc_gust if self.gusty else self._Qc
            AQ = A0 @ Qc
            Q = Qc * h + (AQ + AQ.T) * (0.5 * h * h) + (AQ @ A0.T) * (h ** 3 / 3.0)
            hr = 1.0 / RATE_LOOP_HZ
            nr = h / hr
            rate = []
            for kw in self.kw:
                a = 1.0 - kw * hr
                an = a ** nr
                rate.append((an, 0.5 * (1.0 + a) * (1.0 - an) / (nr * (1.0 - a))))
            c = self._h_cache[key] = (Q, *rate)
        return c

    def _predict_step(self, h: float) -> None:
        """One sub-step of the EKF prediction (module docstring): the mean on the nonlinear model,
        the covariance through Φ = I + A h + (A h)²/2 with A the Jacobian at the start."""
        sin, cos = math.sin, math.cos
        kf = self.kf
        x = self._xv.tolist()
        phi, th, psi = x[3], x[4], x[5]
        k_m = self.F_cmd / self.m
        Q, (an0, c0), (an1, c1), (an2, c2) = self._step_constants(h)
        known = self.input_known
        if not known:                  # unknown input: rates held, vertical thrust balancing gravity
            k_m = (self.g + x[14]) / max(math.cos(phi) * math.cos(th), 0.5)
        # Rates in closed form for the autopilot's discrete rate loop (period hr, torque held over
        # each period): Ω_{j+1} − Ωt = (1 − Kω hr)(Ω_j − Ωt), Ωt = Ω_cmd + δ/Kω; Ω is linear within
        # a period, so the step's mean rate is Ωt + (Ω₀ − Ωt)·(1 + a)/2·(1 − aⁿ)/(n (1 − a)).
        kw0, kw1, kw2 = self.kw
        rc0, rc1, rc2 = self.rates_cmd if known else (x[9] - x[15] / kw0, x[10] - x[16] / kw1, x[11] - x[17] / kw2)
        tg0, tg1, tg2 = rc0 + x[15] / kw0, rc1 + x[16] / kw1, rc2 + x[17] / kw2
        p0, q0, r0 = x[9], x[10], x[11]
        d0, d1, d2 = p0 - tg0, q0 - tg1, r0 - tg2
        p, q, r = tg0 + d0 * c0, tg1 + d1 * c1, tg2 + d2 * c2
        # η̇ = W(η) Ω (ZYX; cos θ kept ≥ 1e-3 in magnitude), by the midpoint rule with the mean rates;
        # R(η) e3, the thrust direction, at the three stages (start, midpoint, end).
        sf, cf, st, ct0 = sin(phi), cos(phi), sin(th), cos(th)
        sp, cp = sin(psi), cos(psi)
        ct = ct0 if abs(ct0) > 1e-3 else math.copysign(1e-3, ct0)
        tt = st / ct
        w = sf * q + cf * r
        fm, tm, pm = phi + 0.5 * h * (p + w * tt), th + 0.5 * h * (cf * q - sf * r), psi + 0.5 * h * (w / ct)
        sfm, cfm, stm, ctm0 = sin(fm), cos(fm), sin(tm), cos(tm)
        ctm = ctm0 if abs(ctm0) > 1e-3 else math.copysign(1e-3, ctm0)
        wm = sfm * q + cfm * r
        f1, t1, p1 = phi + h * (p + wm * (stm / ctm)), th + h * (cfm * q - sfm * r), psi + h * (wm / ctm)
        spm, cpm = sin(pm), cos(pm)
        sf1, cf1, st1, ct1 = sin(f1), cos(f1), sin(t1), cos(t1)
        sp1, cp1 = sin(p1), cos(p1)
        # ṙ̇ = g e3 − (F/m) R e3 + d at the three stages; Simpson for ṙ, ∫(h − s) a ds ≈ h²(a0 + 2 a_m)/6 for r.
        dx, dy, dz = x[12], x[13], x[14] + self.g
        ax0, ay0, az0 = dx - k_m * (cf * st * cp + sf * sp), dy - k_m * (cf * st * sp - sf * cp), dz - k_m * (cf * ct0)
        axm, aym, azm = (dx - k_m * (cfm * stm * cpm + sfm * spm), dy - k_m * (cfm * stm * spm - sfm * cpm),
                         dz - k_m * (cfm * ctm0))
        ax1, ay1, az1 = (dx - k_m * (cf1 * st1 * cp1 + sf1 * sp1), dy - k_m * (cf1 * st1 * sp1 - sf1 * cp1),
                         dz - k_m * (cf1 * ct1))
        vx, vy, vz = x[6], x[7], x[8]
        hh = h * h
        x[0] += h * vx + hh * (ax0 + 2.0 * axm) / 6.0
        x[1] += h * vy + hh * (ay0 + 2.0 * aym) / 6.0
        x[2] += h * vz + hh * (az0 + 2.0 * azm) / 6.0
        x[3], x[4], x[5] = f1, t1, wrap_pi(p1)
        x[6] = vx + h * (ax0 + 4.0 * axm + ax1) / 6.0
        x[7] = vy + h * (ay0 + 4.0 * aym + ay1) / 6.0
        x[8] = vz + h * (az0 + 4.0 * azm + az1) / 6.0
        x[9], x[10], x[11] = tg0 + d0 * an0, tg1 + d1 * an1, tg2 + d2 * an2

        # Covariance: Jacobian at the start of the step (only its η-dependent entries change).
        sec2 = 1.0 / (ct * ct)
        # η̇ = W(η) Ω, ZYX: φ̇ = p + sφ tθ q + cφ tθ r, θ̇ = cφ q − sφ r, ψ̇ = (sφ q + cφ r)/cθ;
        # ṙ̇ = g e3 − (F/m) R e3 + d, R e3 = (cφ sθ cψ + sφ sψ, cφ sθ sψ − sφ cψ, cφ cθ).
        self._Aflat[_JFLAT] = (
            sf * tt, cf * tt, cf, -sf, sf / ct, cf / ct,
            (cf * q0 - sf * r0) * tt, -sf * q0 - cf * r0, (cf * q0 - sf * r0) / ct,
            (sf * q0 + cf * r0) * sec2, (sf * q0 + cf * r0) * st * sec2,
            k_m * (sf * st * cp - cf * sp), -k_m * cf * ct * cp, k_m * (cf * st * sp - sf * cp),
            k_m * (sf * st * sp + cf * cp), -k_m * cf * ct * sp, -k_m * (cf * st * cp + sf * sp),
            k_m * sf * ct, k_m * cf * st)
        Ah = self._A * h
        Phi = self._I + Ah + 0.5 * (Ah @ Ah)
        kf.P = Phi @ kf.P @ Phi.T + Q
        self._xv[:] = x


class NativeStateEstimator(StateEstimator):
    """:class:`StateEstimator` compiled whole (``companion._native.NativeEstimator``, companion/native/src/estimator.rs):
    the same public API and the same numbers (tests/test_native_estimator.py: equal to 1e-9 over recorded flights
    with faults).  ``StateEstimator(...)`` makes one on the native core.

    A subclass, so that ``isinstance`` holds and what is patched on the reference's pure methods (``dist_walk``)
    applies to both; every method that touches the filter is overridden and the reference's bookkeeping
    (``_submit``, ``_flush``, ...) is never run.  The numbers are estimator.py's module constants as they are when
    the estimator is made.  ``kf.x``/``kf.P`` are copies of the compiled filter's (assigning ``kf.P`` or ``_xv[...]``
    writes it, as on the reference), for tests."""

    def __init__(self, profile: Profile, noise_scale: float = 1.0, act_sigma: float = 0.0, core: str | None = None):
        from . import native
        if not native.available():
            raise RuntimeError(native.WHY_NOT)
        self._take_profile(profile, noise_scale)
        self._nat = native._native.NativeEstimator(
            mass=self.m, gravity=self.g, rate_gain=self.kw,
            r_pos=tuple(self._r["pos"].tolist()), r_att=tuple(self._r["att"].tolist()),
            kinematic_noise=KINEMATIC_NOISE, accel_noise=ACCEL_NOISE, ang_accel_noise=ANG_ACCEL_NOISE,
            dist_accel_noise=DIST_ACCEL_NOISE, dist_ang_noise=DIST_ANG_NOISE, gust_accel_noise=GUST_ACCEL_NOISE,
            unknown_accel_noise=UNKNOWN_ACCEL_NOISE, unknown_ang_accel_noise=UNKNOWN_ANG_ACCEL_NOISE,
            max_step=MAX_STEP, act_quantum=ACT_QUANTUM, reinit_gap=REINIT_GAP, oosm_horizon=OOSM_HORIZON,
            init_dist_sigma=tuple(INIT_DIST_SIGMA), gust_tau=GUST_TAU, gust_enter=GUST_ENTER, gust_hold=GUST_HOLD,
            gust_move=GUST_MOVE, gust_move_n=GUST_MOVE_N, gust_move_sigma=GUST_MOVE_SIGMA, gust_exit=GUST_EXIT,
            gust_avg_n=GUST_AVG_N, start_gusty=START_GUSTY, rate_loop_hz=RATE_LOOP_HZ, act_sigma=float(act_sigma))
        self.kf = _NativeFilterView(self._nat)

    # -- the reference's attributes -----------------------------------------------------------------------------
    @property
    def act_sigma(self) -> float:
        return self._nat.act_sigma

    @act_sigma.setter
    def act_sigma(self, value: float) -> None:
        self._nat.act_sigma = value

    @property
    def t(self) -> float | None:
        return self._nat.t

    @property
    def input_known(self) -> bool:
        return self._nat.input_known

    @property
    def gusty(self) -> bool:
        return self._nat.gusty

    @property
    def innovation(self) -> float:
        return self._nat.innovation

    @property
    def counters(self) -> EstimatorCounters:
        return EstimatorCounters(*self._nat.counters())

    # -- inputs ---------------------------------------------------------------------------------------------------
    def command_sent(self, F: float, rates: tuple[float, float, float], t_act: float | None = None) -> None:
        self._nat.flush()      # first, as the reference, which only then reads the command
        self._nat.command_sent(float(F), (float(rates[0]), float(rates[1]), float(rates[2])), t_act)

    def input_unknown(self) -> None:
        self._nat.input_unknown()

    def update_position(self, t: float, pos, vel) -> bool:
        ok = self._nat.update_position(t, pos, vel)
        return self._submit_converted("pos", t, (*pos, *vel)) if ok is None else ok

    def update_attitude(self, t: float, euler, rates) -> bool:
        ok = self._nat.update_attitude(t, euler, rates)
        return self._submit_converted("att", t, (*euler, *rates)) if ok is None else ok

    def _submit_converted(self, kind: str, t, values) -> bool:
        """What is not a number and two sequences of three numbers, converted as the reference's ``_submit`` does."""
        m = _as_measurement(t, values)
        if m is None:
            self._nat.reject()
            return False
        return self._nat.submit(kind, m[0], tuple(m[1].tolist()))

    # -- outputs --------------------------------------------------------------------------------------------------
    @property
    def ready(self) -> bool:
        return self._nat.ready()

    def state(self) -> VehicleState:
        return VehicleState(*self._nat.state())

    def state_at(self, t: float) -> VehicleState:
        return VehicleState(*self._nat.state_at(t))

    def std(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        return self._nat.std()

    def omega_std(self) -> tuple[float, float, float]:
        return self._nat.omega_std()

    @property
    def disturbance(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        return self._nat.disturbance()

    # -- the filter itself, for tests -----------------------------------------------------------------------------
    @property
    def _xv(self) -> "_NativeStateVector":
        return _NativeStateVector(self._nat)

    def _predict_step(self, h: float) -> None:
        self._nat.predict_step(h)

    def _update(self, z, rows, block, r, R):
        """The reference's ``_update`` on the compiled filter's x and P (kalman.rs's kernel, as the filter runs it)."""
        from . import native
        x, P = self._nat.x()[:, 0].copy(), self._nat.p()
        nis = native._native.update(x, P, np.ascontiguousarray(z, dtype=float), rows, r, R)
        self._nat.set_x(x.tolist())
        self._nat.set_p(P)
        return nis


class _NativeFilterView:
    """``kf`` of a NativeStateEstimator: ``x`` (18, 1) and ``P`` (18, 18), fresh copies of the compiled filter's;
    assigning ``P`` writes it."""
    __slots__ = ("_nat",)

    def __init__(self, nat):
        self._nat = nat

    @property
    def x(self) -> np.ndarray:
        return self._nat.x()

    @property
    def P(self) -> np.ndarray:
        return self._nat.p()

    @P.setter
    def P(self, value) -> None:
        self._nat.set_p(np.asarray(value, dtype=float))


class _NativeStateVector:
    """``_xv`` of a NativeStateEstimator: x as an (18,) vector; item assignment writes it into the compiled filter."""
    __slots__ = ("_nat",)

    def __init__(self, nat):
        self._nat = nat

    def __getitem__(self, key):
        return self._nat.x()[:, 0][key]

    def __setitem__(self, key, value) -> None:
        x = self._nat.x()[:, 0]
        x[key] = value
        self._nat.set_x(x.tolist())
