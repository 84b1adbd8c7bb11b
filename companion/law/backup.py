"""The backup check: can the vehicle still brake after the safe command?  (issue 12; Gurriet et al. 2020)

The ECBF chain (barriers.py) keeps its set forward invariant only while its QP rows can be met.  With bounded
torque and thrust they cannot always be, and the state can drift, deep inside its set, into one from which no
input keeps it: a tilt rate built up by the nominal that the torque limit cannot stop in time, or momentum the
tilt limit cannot absorb (a 200-flight default-envelope campaign: 32 of 159 inside starts left their set after
infeasible steps that came with every barrier's chain still ≥ 0).

A backup controller and a forward rollout of the vehicle's model decide it explicitly.  The backup brakes to a
hover within the tilt limit and the actuators.  The QPs' command is sent only if, held for one control period
and followed by the brake, every barrier that is inside now stays at least ``MARGIN`` inside over the horizon;
otherwise the brake's own command is sent.  That brake was checked one step earlier, as the continuation of
that step's command, so the vehicle is always on a trajectory known to stay inside, up to the model's error.
This is the switching form of backup-set safety: the QPs' minimal intervention while it is safe to brake later,
the brake when later would be too late.

The rollout is robust to the disturbance estimate.  Rolled out with d̂ alone, a change of d̂ by 0.15 m/s²
moved the rollout's h by about 0.6 at 0.39 m/s velocity limits: consecutive steps disagreed, and only 1 of 12
failing flights held.  So each check is rolled out under d̂ and under d̂ pushed by ``K_DIST``·σ_d toward the
outside of each lateral and altitude barrier (the direction the vehicle is in, or moving, from the centre);
the command passes only if it passes under all of them.

Everything is pure floats (no numpy).  The model is eq:lin_accel, eq:Rdot and eq:omega_accel with the
profile's rate loop (bridge.py), and the actuators saturate as the plant's do: the box, or each rotor clipped
to 0..f_max through the mixer.  ``companion/native/src/backup.rs`` is its compiled port, tested equal.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from .actuation import _cached_inverse
from .bridge import gyroscopic
from .state import VehicleState

__all__ = ["BRAKE_GAIN", "HORIZON", "STEP", "MARGIN", "K_DIST", "BackupParams", "params_for", "brake_rates",
           "rollout", "disturbances", "backup_check"]

BRAKE_GAIN = 8.0      # 1/s: the brake's horizontal velocity gain (a = −k·v, clipped to the tilt and thrust it may use)
BRAKE_GAIN_Z = 8.0    # 1/s: its vertical one
HORIZON = 2.5         # s: the longest rollout (braking 3 m/s at 2 m/s² takes 1.5 s)
STEP = 0.01           # s: the rollout's sub-step (semi-implicit; position by the trapezoid rule)
MARGIN = 0.02         # of h: the QPs' command is kept only if braking after it stays this far inside
SETTLED_V = 0.03      # m/s and rad/s: a rollout ends early once the vehicle has stopped
TILT_SHARE = 0.9      # of the tilt limit the brake may command (its attitude transient overshoots a little)
# The brake's thrust: at least 0.3 g (attitude authority); at most F_max with ideal actuators (thrust and torques
# are bounded apart), 85 % of it on rotors (the rest is the torque's: at F_max a rotor frame has none).
THRUST_BAND = (0.3, 0.85)
K_DIST = 2.0          # σ of the disturbance estimate the rollouts are robust to


@dataclass(frozen=True, slots=True)
class BackupParams:
    """What the rollout needs of the vehicle: its model, rate loop, attitude gain and actuators."""
    mass: float
    gravity: float
    inertia: tuple[float, float, float]
    rate_gain: tuple[float, float, float]
    attitude_gain: float
    thrust_max: float
    tilt: float                                     # rad: the tilt the brake may command
    torque_max: tuple[float, float, float] | None   # ideal actuators' box (None: rotors)
    mixer: tuple | None = None                      # rotors: the mixer matrix, (F, τ) = A·f
    mixer_inverse: tuple | None = None
    rotor_max: float = 0.0
    brake_gain: float = BRAKE_GAIN
    brake_gain_z: float = BRAKE_GAIN_Z
    margin: float = MARGIN
    k_dist: float = K_DIST

    @classmethod
    def from_profile(cls, profile, tilt: float) -> "BackupParams":
        f, ac = profile.frame, profile.actuator
        rotors = ac.model != "ideal"
        A = profile.mixer() if rotors else None
        return cls(f.mass, f.gravity, tuple(f.inertia), tuple(profile.rate_gain), profile.control.attitude_p,
                   ac.thrust_max, TILT_SHARE * tilt, None if rotors else tuple(ac.torque_max),
                   A, _cached_inverse(A) if rotors else None, ac.rotor_thrust_max if rotors else 0.0,
                   BRAKE_GAIN, BRAKE_GAIN_Z, MARGIN, K_DIST)


def params_for(barriers) -> BackupParams:
    """The rollout's parameters for a barrier set (its profile and the tilt it counts on), kept with the set
    while its configuration is unchanged."""
    key = (barriers.version, id(barriers.profile), barriers.tilt())
    cached = getattr(barriers, "_backup_params", None)
    if cached is None or cached[0] != key:
        cached = barriers._backup_params = (key, BackupParams.from_profile(barriers.profile, barriers.tilt()))
    return cached[1]


def native_params(bp: BackupParams) -> tuple:
    """``bp`` as companion._native.backup_check takes it: (params, tuning)."""
    return ((bp.mass, bp.gravity, bp.inertia, bp.rate_gain, bp.attitude_gain, bp.thrust_max, bp.tilt, bp.torque_max,
             bp.mixer, bp.mixer_inverse, bp.rotor_max), (bp.brake_gain, bp.brake_gain_z, bp.margin, bp.k_dist))


def brake_rates(R, vel, dist, bp: BackupParams) -> tuple[float, float, float, float]:
    """The backup controller: (F, p, q, r) that brakes the velocity to zero against the external acceleration
    ``dist``, its tilt within ``bp.tilt`` and its thrust within THRUST_BAND.

    The thrust acceleration wanted is T = a − g e3 − d with a = −k·v (eq:lin_accel: r̈ = g e3 + d − (F/m) R e3),
    so the body z axis is wanted along −T; the reduced-attitude law turns it there at the attitude gain
    (Ω = k_att·Rᵀ(z_B × z_des)), the yaw rate zero."""
    g = bp.gravity
    f_lo, f_hi = THRUST_BAND[0] * g, (1.0 if bp.mixer is None else THRUST_BAND[1]) * bp.thrust_max / bp.mass
    k_b = bp.brake_gain
    ax, ay = -k_b * vel[0] - dist[0], -k_b * vel[1] - dist[1]
    az = -bp.brake_gain_z * vel[2]
    ct = math.cos(bp.tilt)
    tz = -min(max(g + dist[2] - az, f_lo * ct), f_hi * ct)    # the vertical part (NED: up is negative)
    h = math.sqrt(ax * ax + ay * ay)       # (not math.hypot: its own algorithm, not libm's; the port matches)
    h_max = -tz * math.tan(bp.tilt)
    if h > h_max:
        ax, ay = ax * h_max / h, ay * h_max / h
    n = math.sqrt(ax * ax + ay * ay + tz * tz)
    zd = (-ax / n, -ay / n, -tz / n)                          # wanted body z in the world (down when level)
    zb = (R[0][2], R[1][2], R[2][2])
    F = bp.mass * n * max(0.0, zb[0] * zd[0] + zb[1] * zd[1] + zb[2] * zd[2])
    F = min(max(F, bp.mass * f_lo), bp.mass * f_hi)
    cx = zb[1] * zd[2] - zb[2] * zd[1]
    cy = zb[2] * zd[0] - zb[0] * zd[2]
    cz = zb[0] * zd[1] - zb[1] * zd[0]
    k = bp.attitude_gain
    p = k * (R[0][0] * cx + R[1][0] * cy + R[2][0] * cz)      # Ω_body = Rᵀ ω_world
    q = k * (R[0][1] * cx + R[1][1] * cy + R[2][1] * cz)
    return F, p, q, 0.0


def _saturate(F, tau, bp: BackupParams):
    """(F, τ) the actuators deliver: the box, or each rotor clipped to 0..f_max through the mixer."""
    if bp.mixer is None:
        tx, ty, tz = bp.torque_max
        return (min(max(F, 0.0), bp.thrust_max),
                (min(max(tau[0], -tx), tx), min(max(tau[1], -ty), ty), min(max(tau[2], -tz), tz)))
    u = (F, tau[0], tau[1], tau[2])
    fs = [min(max(r[0] * u[0] + r[1] * u[1] + r[2] * u[2] + r[3] * u[3], 0.0), bp.rotor_max)
          for r in bp.mixer_inverse]
    A = bp.mixer
    w = [A[i][0] * fs[0] + A[i][1] * fs[1] + A[i][2] * fs[2] + A[i][3] * fs[3] for i in range(4)]
    return w[0], (w[1], w[2], w[3])


def _step(pos, vel, R, om, F, rates, dist, bp: BackupParams, dt):
    """One sub-step of the closed loop under the rate command ``rates`` and thrust F."""
    I = bp.inertia
    gy = gyroscopic(om, I)
    kw = bp.rate_gain
    tau = (I[0] * kw[0] * (rates[0] - om[0]) + gy[0], I[1] * kw[1] * (rates[1] - om[1]) + gy[1],
           I[2] * kw[2] * (rates[2] - om[2]) + gy[2])
    F, tau = _saturate(F, tau, bp)
    om = (om[0] + dt * (tau[0] - gy[0]) / I[0], om[1] + dt * (tau[1] - gy[1]) / I[1],
          om[2] + dt * (tau[2] - gy[2]) / I[2])
    # R ← R·exp([Ω]× dt) (Rodrigues), with the new rates (semi-implicit).
    p, q, r = om
    th = math.sqrt(p * p + q * q + r * r) * dt
    if th > 1e-12:
        kx, ky, kz = p * dt / th, q * dt / th, r * dt / th
        s, c = math.sin(th), 1.0 - math.cos(th)
        E = ((1 - c * (ky * ky + kz * kz), -s * kz + c * kx * ky, s * ky + c * kx * kz),
             (s * kz + c * kx * ky, 1 - c * (kx * kx + kz * kz), -s * kx + c * ky * kz),
             (-s * ky + c * kx * kz, s * kx + c * ky * kz, 1 - c * (kx * kx + ky * ky)))
        R = tuple((Ri[0] * E[0][0] + Ri[1] * E[1][0] + Ri[2] * E[2][0],
                   Ri[0] * E[0][1] + Ri[1] * E[1][1] + Ri[2] * E[2][1],
                   Ri[0] * E[0][2] + Ri[1] * E[1][2] + Ri[2] * E[2][2]) for Ri in R)
    fm = F / bp.mass
    acc = (dist[0] - fm * R[0][2], dist[1] - fm * R[1][2], bp.gravity + dist[2] - fm * R[2][2])
    nv = (vel[0] + dt * acc[0], vel[1] + dt * acc[1], vel[2] + dt * acc[2])
    pos = (pos[0] + 0.5 * dt * (vel[0] + nv[0]), pos[1] + 0.5 * dt * (vel[1] + nv[1]),
           pos[2] + 0.5 * dt * (vel[2] + nv[2]))
    return pos, nv, R, om


def _values(cfgs, pos, vel, R) -> list[float]:
    """h of each barrier (barriers.barrier_value's definition, eq:barrier-region, on plain tuples)."""
    out = []
    for c in cfgs:
        k = c.kind
        if k == "tilt":
            out.append(R[2][2] - math.cos(c.limit[0]))
            continue
        if k == "altitude_position":
            sig = (pos[2],)
        elif k == "altitude_velocity":
            sig = (vel[2],)
        elif k == "altitude_combined":
            sig = (pos[2], vel[2])
        elif k == "lateral_position":
            sig = (pos[0], pos[1])
        else:
            sig = (vel[0], vel[1])
        out.append(1.0 - sum(((s - cc) / p) ** c.r for s, cc, p in zip(sig, c.center, c.limit)))
    return out


def rollout(state: VehicleState, first, hold: float, cfgs, bp: BackupParams, dist,
            horizon: float = HORIZON, dt: float = STEP) -> list[float]:
    """The least h of each barrier in ``cfgs`` under the external acceleration ``dist``: ``first`` (F, p, q, r)
    held for ``hold`` s, then the brake for the rest of the horizon (or until the vehicle has stopped)."""
    pos, vel, R, om = state.pos, state.vel, state.R, state.omega
    low = _values(cfgs, pos, vel, R)
    n_first = max(1, math.floor(hold / dt + 0.5)) if hold > 0.0 else 0     # half up, as the port rounds
    h_first = hold / n_first if n_first else 0.0
    for _ in range(n_first):
        pos, vel, R, om = _step(pos, vel, R, om, first[0], first[1:], dist, bp, h_first)
        low = [min(a, b) for a, b in zip(low, _values(cfgs, pos, vel, R))]
    n = math.floor(horizon / dt + 0.5)
    for _ in range(n):
        F, p, q, r = brake_rates(R, vel, dist, bp)
        pos, vel, R, om = _step(pos, vel, R, om, F, (p, q, r), dist, bp, dt)
        low = [min(a, b) for a, b in zip(low, _values(cfgs, pos, vel, R))]
        if (abs(vel[0]) < SETTLED_V and abs(vel[1]) < SETTLED_V and abs(vel[2]) < SETTLED_V
                and abs(om[0]) < SETTLED_V and abs(om[1]) < SETTLED_V):
            break
    return low


def disturbances(cfgs, state: VehicleState, k: float) -> list[tuple[float, float, float]]:
    """The external accelerations the check rolls out under: the estimate d̂, and d̂ pushed by k·σ_d toward the
    outside of each lateral barrier (along its gradient at the vehicle's position or velocity; none at the
    centre) and each altitude barrier (the side the vehicle is on)."""
    d, sd = state.dist, state.dist_std
    out = [d]
    for c in cfgs:
        kind = c.kind
        if kind in ("lateral_position", "lateral_velocity"):
            s = state.pos if kind == "lateral_position" else state.vel
            ux = (s[0] - c.center[0]) / (c.limit[0] * c.limit[0])
            uy = (s[1] - c.center[1]) / (c.limit[1] * c.limit[1])
            m = math.sqrt(ux * ux + uy * uy)
            if m > 1e-9:
                out.append((d[0] + k * sd[0] * ux / m, d[1] + k * sd[1] * uy / m, d[2]))
        elif kind != "tilt":
            s = state.pos[2] if kind in ("altitude_position", "altitude_combined") else state.vel[2]
            out.append((d[0], d[1], d[2] + (k * sd[2] if s >= c.center[0] else -k * sd[2])))
    return out


def backup_check(state: VehicleState, cmd, hold: float, cfgs, bp: BackupParams):
    """(command, braked): ``cmd`` (F, p, q, r) if braking after it keeps every barrier above its :func:`floor`
    under every disturbance of :func:`disturbances`.  Otherwise the brake's command at ``state`` (the
    continuation a step before checked) if its own rollout's worst excess below the floors is no worse than
    ``cmd``'s: with the model's error the vehicle can be where no input is known to keep it, and then the one
    that loses least is flown."""
    floors = [floor(h0, bp.margin) for h0 in _values(cfgs, state.pos, state.vel, state.R)]
    ds = disturbances(cfgs, state, bp.k_dist)
    worst = _score(state, cmd, hold, cfgs, bp, ds, floors, stop_below=0.0)
    if worst >= 0.0:
        return tuple(cmd), False
    brake = brake_rates(state.R, state.vel, state.dist, bp)
    if _score(state, brake, hold, cfgs, bp, ds, floors) >= _score(state, cmd, hold, cfgs, bp, ds, floors):
        return brake, True
    return tuple(cmd), False


def _score(state, first, hold, cfgs, bp, ds, floors, stop_below: float = -math.inf) -> float:
    """The least (h − floor) over the barriers and the disturbances' rollouts (stopping once below
    ``stop_below``: then only that it is)."""
    worst = math.inf
    for d in ds:
        low = rollout(state, first, hold, cfgs, bp, d)
        for lo, f in zip(low, floors):
            if lo - f < worst:
                worst = lo - f
        if worst < stop_below:
            break
    return worst


def floor(h0: float, margin: float) -> float:
    """The least h a barrier at h0 may reach along the rollout: ``margin`` from inside it; inside but nearer
    the edge than that (the model's error took it there: the check never lets it in), the edge itself; outside,
    where it is now (no worse)."""
    return margin if h0 >= margin else (0.0 if h0 >= 0.0 else h0)
