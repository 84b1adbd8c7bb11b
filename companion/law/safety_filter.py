"""The safety filter: the paper's cascaded barrier QPs as a sans-I/O object (design.md §3, §7).

``certify(state, nominal)`` is the whole contract (safe-control-gym's ``certify_action``): it takes
a state estimate and a nominal rate command and returns the safe command and a record of what it
did.  In order, every control step (paper Alg. 1 then Alg. 2):

1. thrust QP (eq:u1-qp-control): F* = argmin ½(F − F̂)² s.t. every active altitude barrier,
   0 ≤ F ≤ F_max;
2. torque QP (eq:u2-qp-control): M* = argmin ½‖M − M̂‖² s.t. every active lateral barrier (with
   F = F*, Ḟ = 0) and the actuator set at F* (a box, or the mixer's reachable polygon).

The nominal torque M̂ comes from the nominal rates through the profile's rate-loop model, and M*
goes back to the rate request that produces it (:mod:`companion.law.bridge`).  The yaw rate passes.

Infeasibility (paper §VI) never forwards the nominal: :func:`companion.law.qp.solve_projection`
relaxes barriers lowest priority first (velocity, then position, then tilt; a lateral barrier outside its
invariant set before those inside it, :func:`_priority`) by their least common margin, keeping the actuator
limits hard; every such step is flagged in the record.

:class:`SafetyFilter` adds the little state a running loop needs: the newest nominal (held
until the next one arrives, dropped as stale after a bound, design §5) and counters.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

from mavlink_msgs.profile import Profile
from mavlink_msgs.scenario import BarrierConfig

from . import qp
from .backup import backup_check, brake_rates, params_for
from .actuation import delivered_yaw, torque_input_constraints
from .qp import thrust_input_constraints
from .barriers import barrier_constraint
from .bridge import hold_gains, rate_limit_constraints, rates_to_torques, torques_to_rates
from .config import ALTITUDE_KINDS, LATERAL_KINDS, PRIORITY, RATE_POLE, BarrierSet
from .nominal import RateCommand
from .state import Model, VehicleState
from .setpoints import nominal_of

# Below this change of input the filter counts as "not intervening" (pure round-off).
INTERVENE_TOL = 1e-9


# Records are made every step for every barrier; not frozen, as a frozen dataclass's constructor costs 4x
# (1.0 against 0.24 µs, measured): five of them were a third of the compiled core's step.  Nothing mutates them.
@dataclass(slots=True)
class BarrierReport:
    kind: str
    h: float                  # barrier value on the state the filter saw
    margin: float             # constraint value a·u* + b at the safe input (>= 0 when met)
    active: bool              # the constraint is tight at the solution (it shaped the command)
    relaxed: bool             # given up by the infeasibility policy this step
    chain: tuple[float, ...]  # ECBF chain h_0..h_{δ−1}: all >= 0 inside the invariant set


@dataclass(slots=True)
class FilterRecord:
    t: float
    nominal: tuple[float, float, float]   # F̂, τ̂x, τ̂y
    safe: tuple[float, float, float]      # F*, τx*, τy*
    barriers: tuple[BarrierReport, ...]
    thrust_status: str
    torque_status: str
    intervened: bool
    solve_time: float                     # s, both QPs with their constraint assembly, and the backup check
    # On infeasible steps: (kind, predicted overshoot) of each relaxed barrier — how far beyond its set the
    # state goes even braking at the input limits (m or m/s; predicted_overshoot).  () otherwise.
    overshoot: tuple[tuple[str, float], ...] = ()
    # The backup check (backup.py) sent its brake instead of the QPs' command: braking after that command
    # would have left a set.
    braked: bool = False

    @property
    def infeasible(self) -> bool:
        return self.thrust_status != "optimal" or self.torque_status != "optimal"


# 2σ: measured (README, "Estimation"), k = 0 let the truth overshoot position limits by up to 3.5 mm at the
# profile's noise, k = 1 by 1.9 mm, k = 2 by 0.4 mm; the cost is a set smaller by ~2σ (≈ 2–3 mm, 1–2 mm/s).
EST_K_DEFAULT = 2.0


def estimation_margins(std_pos, std_vel, k: float, std_dist=None, std_omega=None,
                       dist_walk: float | None = None) -> dict[str, tuple[float, ...]]:
    """How far inside its limits each barrier is enforced to cover the estimate's error: k·σ of the
    constrained states (the filter sees the estimate; the safety claim is on the truth); under
    "disturbance", k·σ of the external acceleration's estimate (m/s², world), which every barrier's
    constraint is made robust to (:func:`companion.law.barriers.disturbance_margin`); under "omega", k·σ of
    the body rates (rad/s), which the torque-level barriers' constraints are made robust to (barriers.py
    ``_rate_margin``)."""
    if k <= 0:
        return {}
    sx, sy, sz = (k * v for v in std_pos)
    vx, vy, vz = (k * v for v in std_vel)
    out = {"altitude_position": (sz,), "altitude_velocity": (vz,), "altitude_combined": (sz, vz),
           "lateral_position": (sx, sy), "lateral_velocity": (vx, vy)}
    if std_dist is not None:
        out["disturbance"] = tuple(k * v for v in std_dist)
    if std_omega is not None:
        out["omega"] = tuple(k * v for v in std_omega)
    if dist_walk is not None and std_dist is not None:
        out["disturbance_walk"] = (k * dist_walk,)
    return out


def horizon_disturbance(dm, walk, poles) -> tuple[float, ...] | None:
    """The bound on d's error over a barrier's horizon: k·σ_d now, widened by how far d may walk while the
    ECBF chain acts (k·q_d·√T with T = Σ 1/λ_i, the chain's time constants; q_d the estimator's random walk
    of d, which is its stated bound on how fast d may change).  The chain assumes ḋ = 0; a gust does not."""
    if dm is None or not walk:
        return dm
    T = sum(1.0 / lam for lam in poles)
    w2 = walk[0] * walk[0] * T
    return tuple(math.sqrt(e * e + w2) for e in dm)


def _tightened(b, margins):
    """The barrier with its limits pulled in by the estimation margin (never below half)."""
    m = margins.get(b.cfg.kind) if margins else None
    if not m:
        return b.cfg
    c = b.cfg
    # (the constructor, not dataclasses.replace: this runs for every barrier every step, and replace
    # costs several µs; BarrierConfig's fields are kind, center, limit, r, poles, enabled)
    return BarrierConfig(c.kind, c.center, tuple([max(p - mi, 0.5 * p) for p, mi in zip(c.limit, m)]), c.r,
                         c.poles, c.enabled)


def _turned(state: VehicleState, dt: float) -> VehicleState:
    """The state with its attitude turned by the body rates for dt (R·exp([Ω]× dt), Rodrigues)."""
    p, q, r = state.omega
    th = math.sqrt(p * p + q * q + r * r) * dt
    if th < 1e-12:
        return state
    kx, ky, kz = p * dt / th, q * dt / th, r * dt / th
    s, c = math.sin(th), 1.0 - math.cos(th)
    E = ((1 - c * (ky * ky + kz * kz), -s * kz + c * kx * ky, s * ky + c * kx * kz),
         (s * kz + c * kx * ky, 1 - c * (kx * kx + kz * kz), -s * kx + c * ky * kz),
         (-s * ky + c * kx * kz, s * kx + c * ky * kz, 1 - c * (kx * kx + ky * ky)))
    R = state.R
    Rn = tuple(tuple(sum(R[i][k] * E[k][j] for k in range(3)) for j in range(3)) for i in range(3))
    return VehicleState(state.t, state.pos, state.vel, Rn, state.omega, state.dist, state.dist_std)


def certify(state: VehicleState, nominal: RateCommand, barriers: BarrierSet, profile: Profile,
            model: Model, backend: str = "exact", margins: dict | None = None,
            hold: float = 0.0, backup: bool = True) -> tuple[RateCommand, FilterRecord]:
    """The safe command for ``nominal`` at ``state``, and what the filter did.

    ``margins`` (see :func:`estimation_margins`) enforce each barrier that much inside its limits;
    ``hold`` (s) is how long the command will be held: torques are its average over the hold
    (:func:`companion.law.bridge.hold_gains`; 0: at the instant).  With ``backup`` the QPs' command is then
    checked by the backup rollout (backup.py) and replaced by its brake where braking later would be too late;
    without it, the paper's two QPs alone."""
    t0 = time.perf_counter()
    F_max = profile.actuator.thrust_max
    F_nom = min(max(nominal.F, 0.0), F_max)

    # 1. Thrust QP (eq:u1-qp-control).  The thrust is held over the hold while the vehicle turns, so its
    # vertical part F·R33 is taken at the hold's middle (the attitude turned by Ω·T/2): first order in T.
    alt = barriers.active(ALTITUDE_KINDS)
    s_alt = _turned(state, 0.5 * hold) if hold > 0.0 and alt else state
    dm = margins.get("disturbance") if margins else None
    walk = margins.get("disturbance_walk") if margins else None
    alt_c = [barrier_constraint(_tightened(b, margins), b.poles, s_alt, model,
                                dist_margin=horizon_disturbance(dm, walk, b.poles)) for b in alt]
    cons = thrust_input_constraints(F_max) + [
        qp.LinearConstraint(c.a, c.b, PRIORITY[b.cfg.kind], b.cfg.kind) for b, c in zip(alt, alt_c)]
    res_F = qp.solve_projection((F_nom,), cons, backend=backend)
    F_star = res_F.u[0]
    n_in_F = len(cons) - len(alt_c)

    # 2. Torque QP (eq:u2-qp-control) with F = F*.
    rates_nom = (nominal.p, nominal.q, nominal.r)
    gain = hold_gains(profile.rate_gain, hold)
    tau_nom = rates_to_torques(rates_nom, state.omega, model.inertia, gain)
    lat = barriers.active(LATERAL_KINDS)
    s_lat = _turned(state, 0.5 * hold) if hold > 0.0 and lat else state
    wm = margins.get("omega") if margins else None
    lat_c = [barrier_constraint(_tightened(b, margins), b.poles, s_lat, model, F=F_star,
                                dist_margin=horizon_disturbance(dm, walk, b.poles), rate_margin=wm) for b in lat]
    in_cons, tau_z = torque_input_constraints(profile, F_star, tau_nom[2])
    cx = cy = 1.0
    if gain != tuple(profile.rate_gain):
        # The actuators bound the torque at the hold's start, τ0 = M / c, not its average M.
        cx, cy = gain[0] / profile.rate_gain[0], gain[1] / profile.rate_gain[1]
        in_cons = [qp.LinearConstraint((c.a[0] / cx, c.a[1] / cy), c.b, c.priority, c.name) for c in in_cons]
    # The rate requests the safe torques map to must be ones the vehicle accepts: constraints, not a clip.
    in_cons = list(in_cons) + rate_limit_constraints(state.omega, model.inertia, gain)
    chains = [c.chain for b, c in zip(lat, lat_c) if b.cfg.kind != "tilt"]
    cons_M = in_cons + [
        qp.LinearConstraint(c.a, c.b, _priority(b.cfg.kind, c.chain, chains), b.cfg.kind)
        for b, c in zip(lat, lat_c)]
    w_max = barriers.rate_limit() if lat else None
    if w_max is not None:
        cons_M.append(rate_constraint(state, model, w_max, RATE_POLE, (cx, cy)))
    res_M = qp.solve_projection((tau_nom[0], tau_nom[1]), cons_M, backend=backend)
    M = res_M.u
    n_in_M = len(in_cons)

    tau_z = delivered_yaw(profile, F_star, M[0] / cx, M[1] / cy, tau_z)
    rates = torques_to_rates((M[0], M[1], tau_z), state.omega, model.inertia, gain)
    # Yaw passes (design §3) unless the actuators cannot give it (then the rate that produces what they can).
    r_safe = nominal.r if tau_z == tau_nom[2] else rates[2]
    safe = RateCommand(F_star, rates[0], rates[1], r_safe)

    reports = []
    for res, offset, group, cs in ((res_F, n_in_F, alt, alt_c), (res_M, n_in_M, lat, lat_c)):
        u = res.u
        for j, (b, c) in enumerate(zip(group, cs)):
            k = offset + j
            margin = sum(ai * ui for ai, ui in zip(c.a, u)) + c.b
            reports.append(BarrierReport(b.cfg.kind, c.h, margin, k in res.active, k in res.relaxed, c.chain))
    intervened = (abs(F_star - F_nom) > INTERVENE_TOL or abs(M[0] - tau_nom[0]) > INTERVENE_TOL
                  or abs(M[1] - tau_nom[1]) > INTERVENE_TOL)
    overshoot = ()
    if res_F.status != "optimal" or res_M.status != "optimal":
        a_xy, a_z = barriers.accelerations()
        overshoot = tuple((b.cfg.kind, predicted_overshoot(b.cfg, state, a_z if b.cfg.kind in ALTITUDE_KINDS else a_xy))
                          for b, rep in zip(alt + lat, reports) if rep.relaxed)
    rec = FilterRecord(state.t, (F_nom, tau_nom[0], tau_nom[1]), (F_star, M[0], M[1]), tuple(reports),
                       res_F.status, res_M.status, intervened, time.perf_counter() - t0, overshoot)
    if backup and (alt or lat):
        bp = params_for(barriers)
        cmd, braked = backup_check(state, (safe.F, safe.p, safe.q, safe.r), hold,
                                   [_tightened(b, margins) for b in alt + lat], bp)
        if braked or rec.infeasible:
            return flown_brake(certify, cmd if braked else brake_rates(state.R, state.vel, state.dist, bp), braked,
                               safe, rec, state, barriers, profile, model, backend, margins, hold, t0)
    return safe, rec


def flown_brake(certify_fn, brake, braked: bool, safe: RateCommand, rec: FilterRecord, state, barriers, profile,
                model, backend, margins, hold, t0: float) -> tuple[RateCommand, FilterRecord]:
    """What the backup's brake becomes (both cores): the QPs' answer to it as their nominal, so that they keep
    every ECBF chain it would not (a raw brake broke the altitude chain, whose set was then slowly lost: the
    property test at 2 kHz, −1.3e-2); where those QPs are infeasible, the brake's own rates with their thrust
    (flying the filtered brake then gave back most of what the backup holds: 4 of 17 failing campaign draws).
    Not ``braked`` (the check passed the pilot's command, but the pilot's QPs were infeasible): the brake's QPs
    where they are feasible, else the pilot's answer (``safe``, ``rec``) as it was.  The record says what was
    flown: the brake's QPs where their answer is; where only their thrust is, the pilot's QPs with that thrust's
    status (no torque row was given up for the rates sent)."""
    safe_b, brec = certify_fn(state, RateCommand(*brake), barriers, profile, model, backend, margins, hold, False)
    if brec.infeasible:
        if not braked:
            return safe, rec
        safe_b = RateCommand(safe_b.F, brake[1], brake[2], brake[3])
        brec, rec.thrust_status = rec, brec.thrust_status
    brec.nominal, brec.intervened, brec.braked = rec.nominal, True, True
    brec.solve_time = time.perf_counter() - t0
    return safe_b, brec


RESTORE_PRIORITY = 2       # the position barriers' class (PRIORITY): a barrier being restored ranks with them


def _priority(kind, chain, chains) -> int:
    """The infeasibility policy's class of a position or velocity barrier: while any of them is outside its
    invariant set (a chain value < 0), those outside are restored first (RESTORE_PRIORITY) and those inside
    give way (one inside has slack in every h_k, so its ECBF row given up for a step only slows it); the
    kinds' own order (PRIORITY) otherwise.  Tilt keeps its class."""
    if kind == "tilt" or all(min(c) >= 0.0 for c in chains):
        return PRIORITY[kind]
    return RESTORE_PRIORITY if min(chain) < 0.0 else RESTORE_PRIORITY + 1


def rate_constraint(state: VehicleState, model: Model, w_max: float, pole: float,
                    hold_factor: tuple[float, float] = (1.0, 1.0)) -> qp.LinearConstraint:
    """The roll/pitch rate CBF h = ω_max² − p² − q² ≥ 0 as a torque-QP row of the tilt barrier's class:
    ḣ + λh ≥ 0 with ḣ = −2p ṗ − 2q q̇ and, from eq:omega_accel, ṗ = (τx − (Iz − Iy) q r)/Ix, q̇ = (τy − (Ix − Iz) r p)/Iy;
    the torque at the hold's start is M / c (``hold_factor`` = c per axis, see certify)."""
    p, q, r = state.omega
    ix, iy, iz = model.inertia
    gx, gy = (iz - iy) * q * r, (ix - iz) * r * p
    a = (-2.0 * p / (ix * hold_factor[0]), -2.0 * q / (iy * hold_factor[1]))
    b = 2.0 * p * gx / ix + 2.0 * q * gy / iy + pole * (w_max * w_max - p * p - q * q)
    return qp.LinearConstraint(a, b, PRIORITY["tilt"], "rate")


def predicted_overshoot(cfg: BarrierConfig, state: VehicleState, a_brake: float) -> float:
    """How far beyond its set a barrier's state goes at least, braking at ``a_brake`` from now (≥ 0; m or m/s).

    With w_i = (s_i − c_i)/p_i and ρ = (Σ|w_i|^r)^(1/r) (≤ 1 inside), the distance to the boundary is at least
    |1 − ρ|·min p_i (ρ is a norm of w, and ‖w‖_r ≤ ‖w‖_2 ≤ ‖s‖/min p; exact in one dimension).  Position
    barriers: the outward speed v along ∇ρ, braked at a from that gap g inside, goes v²/(2a) − g beyond it.
    Velocity barriers and tilt: the input acts on the state itself, so only the distance already outside."""
    if cfg.kind == "tilt":
        return max(0.0, math.acos(max(-1.0, min(1.0, state.R[2][2]))) - cfg.limit[0])
    lateral = cfg.kind.startswith("lateral")
    axes = (0, 1) if lateral else (2,) * len(cfg.limit)
    sigs = [(state.vel if (cfg.kind.endswith("velocity") or (cfg.kind == "altitude_combined" and i == 1))
             else state.pos)[ax] for i, ax in enumerate(axes)]
    w = [(sg - c) / p for sg, c, p in zip(sigs, cfg.center, cfg.limit)]
    rho = sum(abs(x) ** cfg.r for x in w) ** (1.0 / cfg.r)
    gap = (1.0 - rho) * min(cfg.limit)
    if cfg.kind in ("lateral_position", "altitude_position") and a_brake > 0.0:
        grad = [math.copysign(abs(x) ** (cfg.r - 1), x) / p for x, p in zip(w, cfg.limit)]
        n = math.sqrt(sum(g * g for g in grad))
        if n > 0.0:
            v_out = sum(g * state.vel[ax] for g, ax in zip(grad, axes)) / n
            if v_out > 0.0:
                return max(0.0, v_out * v_out / (2.0 * a_brake) - gap)
    return max(0.0, -gap)


@dataclass
class FilterCounters:
    steps: int = 0
    intervened: int = 0
    infeasible: int = 0
    stale_nominal: int = 0


@dataclass
class SafetyFilter:
    """Holds the newest nominal and answers each state with a safe command.

    Sans-I/O: callers feed timestamps of the vehicle's clock (design §2); nothing here reads a
    clock to decide anything (``solve_time`` is only measured).
    """

    profile: Profile
    barriers: BarrierSet
    nominal_timeout: float = 0.5        # s of vehicle time a nominal stays valid
    backend: str = "exact"
    model: Model = None
    margins: dict = field(default_factory=dict)   # estimation margins, set by the caller each step
    hold: float = 0.0                   # s each command is held (the telemetry period), set by the caller
    counters: FilterCounters = field(default_factory=FilterCounters)
    core: str | None = None             # "python", "native" or "auto" (None: the process's, native.default_core)
    _nominal: RateCommand | None = None
    _nominal_t: float = float("-inf")
    _state: VehicleState | None = None
    last_record: FilterRecord | None = None

    def __post_init__(self):
        if self.model is None:
            self.model = Model.from_profile(self.profile)
        from . import native
        self.certify = native.select(self.core)     # this function's twin, compiled, when that core runs

    def set_nominal(self, cmd, t: float) -> None:
        """A new nominal (the newest wins), to be answered on the next state: a RateCommand, or a setpoint held as
        a reference (setpoints.py) whose rate command is made afresh from each state."""
        self._nominal, self._nominal_t = cmd, t

    def on_state(self, state: VehicleState) -> tuple[RateCommand, FilterRecord] | None:
        """A new state estimate; answered from the held nominal unless it is stale (then None)."""
        self._state = state
        if self._nominal is None:
            return None
        if state.t - self._nominal_t > self.nominal_timeout and not getattr(self._nominal, "persist", False):
            self.counters.stale_nominal += 1
            return None
        return self._step()

    def observe(self, state: VehicleState) -> None:
        """Take a state estimate without answering it (lockstep: the tick's nominal answers)."""
        self._state = state

    @property
    def nominal(self):
        """The held nominal: a RateCommand or a setpoint reference (setpoints.py), None before the first."""
        return self._nominal

    def retarget(self, nominal) -> None:
        """Replace the held nominal without renewing its age (a change to it, not a new setpoint)."""
        self._nominal = nominal

    @property
    def state(self) -> VehicleState | None:
        return self._state

    def _step(self) -> tuple[RateCommand, FilterRecord]:
        nominal = nominal_of(self._nominal, self._state)
        safe, rec = self.certify(self._state, nominal, self.barriers, self.profile, self.model, self.backend,
                                 self.margins, self.hold)
        c = self.counters
        c.steps += 1
        c.intervened += rec.intervened
        c.infeasible += rec.infeasible
        self.last_record = rec
        return safe, rec
