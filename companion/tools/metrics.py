"""Safety and tracking figures computed on the plant's TRUTH (never on the companion's belief).

Input is the truth log (the plant's CSV header, design/issue 2) as columns of floats, and the
scenario, whose timed events change limits mid-flight: the limits in force at each row are
replayed from the events, exactly as the companion received them.
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass

import numpy as np

from mavlink_msgs.scenario import Scenario

from ..law.config import BarrierSet

TRUTH_HEADER = ("t,x,y,z,vx,vy,vz,qw,qx,qy,qz,p,q,r,F,tau_x,tau_y,tau_z,"
                "cmd_thrust,cmd_p,cmd_q,cmd_r").split(",")


def read_truth(path) -> dict[str, list[float]]:
    with open(path, newline="") as f:
        rows = csv.reader(f)
        header = next(rows)
        if header != TRUTH_HEADER:
            raise ValueError(f"{path}: not a truth log (header {header[:4]}...)")
        cols = {k: [] for k in header}
        for row in rows:
            for k, v in zip(header, row):
                cols[k].append(float(v))
    return cols


def _states(kind: str, cols: dict[str, np.ndarray], rows=slice(None)) -> np.ndarray:
    """The constrained states of a barrier kind on ``rows``, an n×k array (tilt: the tilt angle, rad)."""
    if kind == "tilt":
        # R33 of quat_to_rotmat, θ = acos(R33): the angle between body z and world z.
        r33 = 1.0 - 2.0 * (cols["qx"][rows] ** 2 + cols["qy"][rows] ** 2)
        return np.arccos(np.clip(r33, -1.0, 1.0))[:, None]
    names = {"altitude_position": ("z",), "altitude_velocity": ("vz",), "altitude_combined": ("z", "vz"),
             "lateral_position": ("x", "y"), "lateral_velocity": ("vx", "vy")}[kind]
    return np.stack([cols[a][rows] for a in names], axis=1)


def rect_h(s, c, p, r):
    """h = 1 − Σ((s_i − c_i)/p_i)^r (paper eq. barrier-region); s_i may be floats or numpy columns."""
    return 1.0 - sum(((si - ci) / pi) ** r for si, ci, pi in zip(s, c, p))


def _h(kind: str, S: np.ndarray, center, limit, r) -> np.ndarray:
    """h on the rows of S; tilt: cos θ − cos θ_max (the law's R33 − cos θ_max)."""
    if kind == "tilt":
        return np.cos(S[:, 0]) - math.cos(limit[0])
    return rect_h(S.T, center, limit, r)


# -- The judge's distance (design.md §9): signed Euclidean distance to the set's boundary -------------------
# The 2-D boundary h = 0 is searched in its first quadrant (the set is symmetric about both centre lines, so
# the nearest boundary point of a point lies in the point's own quadrant) on a grid of the angle φ in the set's
# normalised coordinates, then refined around the best sample of each half of the quadrant by golden section.
_GRID = 65             # φ samples on [0, π/2]: spacing 0.025 rad
_GOLDEN_STEPS = 20     # bracket 2 × 0.025 rad → 3e-6 rad, then one parabolic step (below)
_INVPHI = (math.sqrt(5.0) - 1.0) / 2.0


def _quadrant_boundary(phi: np.ndarray, p, r) -> tuple[np.ndarray, np.ndarray]:
    """Boundary points (relative to the centre) at the normalised angle φ ∈ [0, π/2]:
    b = ρ(φ)·(p1 cos φ, p2 sin φ), ρ = (cos^r φ + sin^r φ)^(−1/r), so that Σ(b_i/p_i)^r = 1.  Unlike the
    (cos θ)^(2/r) form this has a bounded slope for every r, so an even grid in φ covers the curve evenly."""
    c, s = np.cos(phi), np.sin(phi)
    rho = (_even_power(c, r) + _even_power(s, r)) ** (-1.0 / r)
    return rho * p[0] * c, rho * p[1] * s


def _even_power(x: np.ndarray, r: int) -> np.ndarray:
    """x**r for an even integer r by multiplication (numpy's ** calls pow(), ~10x slower)."""
    x2 = x * x
    out = x2
    for _ in range(int(r) // 2 - 1):
        out = out * x2
    return out


def _nearest_2d(A: np.ndarray, p, r) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(distance, bx, by): the nearest boundary point of each row of A (n×2, first quadrant, centre 0)."""
    phi = np.linspace(0.0, math.pi / 2, _GRID)
    bx, by = _quadrant_boundary(phi, p, r)
    ax, ay = A[:, :1], A[:, 1:]
    d2 = (ax - bx) ** 2 + (ay - by) ** 2                                  # n × _GRID
    # The best sample of each half of the quadrant: inside, the two nearest edges compete across its diagonal.
    half = _GRID // 2
    best = np.stack([np.argmin(d2[:, :half + 1], axis=1), half + np.argmin(d2[:, half:], axis=1)], axis=1)
    lo = phi[np.maximum(best - 1, 0)]
    hi = phi[np.minimum(best + 1, _GRID - 1)]

    def f(x):
        qx, qy = _quadrant_boundary(x, p, r)
        return (ax - qx) ** 2 + (ay - qy) ** 2

    x1, x2 = hi - _INVPHI * (hi - lo), lo + _INVPHI * (hi - lo)
    f1, f2 = f(x1), f(x2)
    for _ in range(_GOLDEN_STEPS):
        left = f1 < f2                          # the minimum is in [lo, x2]
        hi = np.where(left, x2, hi)
        lo = np.where(left, lo, x1)
        x_new = np.where(left, hi - _INVPHI * (hi - lo), lo + _INVPHI * (hi - lo))
        f_new = f(x_new)
        x1, x2 = np.where(left, x_new, x2), np.where(left, x1, x_new)
        f1, f2 = np.where(left, f_new, f2), np.where(left, f1, f_new)
    # The squared distance is smooth: one parabola through x1, x2 and the bracket's midpoint lands within
    # rounding of its minimum (kept only where it is better), where golden section alone needs 40 more steps.
    xm = 0.5 * (lo + hi)
    fm = f(xm)
    den = (x1 - xm) * (f1 - f2) - (x1 - x2) * (f1 - fm)
    with np.errstate(divide="ignore", invalid="ignore"):
        xp = x1 - 0.5 * ((x1 - xm) ** 2 * (f1 - f2) - (x1 - x2) ** 2 * (f1 - fm)) / den
    xp = np.where(np.isfinite(xp), np.clip(xp, lo, hi), xm)
    fp = f(xp)
    xs = np.stack([x1, x2, xm, xp], axis=-1)
    fs = np.stack([f1, f2, fm, fp], axis=-1)
    j = np.argmin(fs, axis=-1)[..., None]
    x, fx = np.take_along_axis(xs, j, -1)[..., 0], np.take_along_axis(fs, j, -1)[..., 0]
    k = np.argmin(fx, axis=1)
    rows = np.arange(len(A))
    qx, qy = _quadrant_boundary(x[rows, k], p, r)
    return np.sqrt(fx[rows, k]), qx, qy


def set_distances(kind: str, S, center, limit, r) -> np.ndarray:
    """Signed Euclidean distance of each row of S (n×k) to the boundary of the barrier's set, in the barrier's own
    state space (design.md §9): > 0 outside (the distance to the nearest point of the set), ≤ 0 inside (minus the
    distance to the nearest boundary point).  1-D (z; ż): |s − c| − p.  2-D rectellipse (paper eq. barrier-region;
    (x, y) m, (ẋ, ẏ) m/s, (z, ż) mixed m and m/s): distance to the boundary h = 0.  Tilt (S = θ): θ − θ_max, rad."""
    S = np.asarray(S, dtype=float)
    S = S.reshape(len(S), -1) if S.ndim != 2 else S
    if kind == "tilt":
        return S[:, 0] - limit[0]
    if S.shape[1] == 1:
        return np.abs(S[:, 0] - center[0]) - limit[0]
    A = np.abs(S - np.asarray(center, dtype=float))
    dist, _, _ = _nearest_2d(A, limit, r)
    return np.where(_h(kind, S, center, limit, r) < 0.0, dist, -dist)


def _candidate_rows(kind: str, S: np.ndarray, h: np.ndarray, center, limit, r) -> np.ndarray:
    """Indices of the rows that can hold the largest signed distance (the others need no exact search).

    Cheap bounds from b, the boundary point on the ray from the centre (b = c + (s − c)·(1 − h)^(−1/r)): the
    distance D to the boundary is at most ‖s − b‖; outside, at least the distance beyond b's tangent line (the set
    is convex); inside, at least h / max‖∇h‖ (max‖∇h‖ ≤ r·‖1/p‖ on the set)."""
    if S.shape[1] == 1:
        return np.arange(len(S))
    A = np.abs(S - np.asarray(center, dtype=float))
    p = np.asarray(limit, dtype=float)
    g = 1.0 - h
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(g > 0, g, 1.0) ** (-1.0 / r)
    B = A * scale[:, None]
    upper = np.where(g > 0, np.linalg.norm(A - B, axis=1), p.min())   # at the centre: the nearest edge
    outside = h < 0
    if outside.any():
        n = (B / p) ** (r - 1) / p
        with np.errstate(divide="ignore", invalid="ignore"):     # rows at the centre are inside
            lower = np.einsum("ij,ij->i", A - B, n) / np.linalg.norm(n, axis=1)
        return np.flatnonzero(outside & (upper >= lower[outside].max()))
    lower = h / (r * np.linalg.norm(1.0 / p))
    return np.flatnonzero(lower <= upper.min())


def set_distance(kind: str, s, center, limit, r) -> float:
    """set_distances for one state s (a sequence of k floats)."""
    return float(set_distances(kind, np.asarray(s, dtype=float)[None, :], center, limit, r)[0])


# -- Unavoidable overshoot (design.md §9): braking at the input limits from the start of a stretch ----------
# One attitude-loop time constant 1/Kω passes before the tilt that brakes is reached (the body-rate loop is
# first order, design.md §3); thrust acts on z̈ directly, so altitude braking starts at once.
LATERAL_LAG_TIME_CONSTANTS = 1.0
ALTITUDE_LAG_S = 0.0


def _braking(v_out: float, gap: float, a_max: float, lag: float) -> float:
    """Overshoot beyond the boundary (≥ 0) of a state ``gap`` inside it (negative: outside) moving outward at
    v_out that keeps v_out for ``lag`` s and then brakes at a_max."""
    if v_out <= 0.0:
        return max(0.0, -gap)
    return max(0.0, v_out * v_out / (2.0 * a_max) + v_out * lag - gap)


def unavoidable_overshoot(kind: str, cfg, tilt_cfg, profile, s, v) -> float:
    """The predicted overshoot no input within its limits avoids, from state s with velocity v (see
    BarrierFigures.unavoidable for the model).  Velocity barriers, altitude_combined and tilt: the input acts on
    the constrained state without a braking distance, so only a start outside counts (its distance)."""
    m, g = profile.frame.mass, profile.frame.gravity
    d = set_distance(kind, s, cfg.center, cfg.limit, cfg.r)
    if kind == "altitude_position":
        side = math.copysign(1.0, s[0] - cfg.center[0] if s[0] != cfg.center[0] else v[0])
        v_out = v[0] * side
        # NED: moving down (+z) is braked by full thrust, F_max/m − g; moving up by gravity alone (thrust 0).
        a_max = profile.actuator.thrust_max / m - g if side > 0 else g
        return _braking(v_out, -d, a_max, ALTITUDE_LAG_S)
    if kind == "lateral_position":
        a = np.abs(np.asarray(s, dtype=float) - cfg.center)[None, :]
        _, bx, by = _nearest_2d(a, cfg.limit, cfg.r)
        # Outward normal ∇Σ(b_i/p_i)^r at the nearest boundary point, back in the state's own quadrant.
        n = np.array([bx[0] ** (cfg.r - 1) / cfg.limit[0] ** cfg.r, by[0] ** (cfg.r - 1) / cfg.limit[1] ** cfg.r])
        n = n / np.linalg.norm(n) * np.where(np.asarray(s) < cfg.center, -1.0, 1.0)
        v_out = float(n @ np.asarray(v, dtype=float))
        # Level braking g·tan θ_max: the tilt barrier's limit if enabled, and never beyond the tilt at which
        # full thrust still holds the weight, acos(m·g/F_max).
        tilt = math.acos(min(1.0, m * g / profile.actuator.thrust_max))
        if tilt_cfg is not None and tilt_cfg.enabled:
            tilt = min(tilt, tilt_cfg.limit[0])
        lag = LATERAL_LAG_TIME_CONSTANTS / min(profile.rate_gain[0], profile.rate_gain[1])
        return _braking(v_out, -d, g * math.tan(tilt), lag)
    return max(0.0, d)


@dataclass
class BarrierFigures:
    """What the judge says of one barrier on one flight (design.md §9), on the truth.

    Distances are signed Euclidean distances to the set's boundary in the barrier's own state space
    (set_distances): m for z and (x, y), m/s for ż and (ẋ, ẏ), mixed m and m/s for (z, ż), rad for tilt.
    A stretch runs from the start, or from a change of this barrier's limits, to the next change.

    unavoidable — braking at the input limits from the truth state at the start of each stretch, the largest
    over the stretches: position barriers keep the outward velocity v_out (along the outward normal at the
    nearest boundary point) for a lag τ, then brake at a_max, so the state goes v_out²/(2·a_max) + v_out·τ
    beyond where it started, minus the gap to the boundary (negative gap: it started outside).
    Lateral: a_max = g·tan θ_max (θ_max the tilt barrier's limit if enabled, capped by acos(m·g/F_max)),
    τ = LATERAL_LAG_TIME_CONSTANTS/Kω; altitude: a_max = F_max/m − g moving down (NED +z), g moving up, τ = 0.
    Other barriers: the distance outside at the stretch's start (no braking distance modelled).  A stretch that
    starts inside cannot end with excess below it (within the model); for one that starts outside it predicts
    how far the state goes before it turns back, which excess (after entry) does not count.
    """
    kind: str
    started_inside: bool
    entry_times: list[float]   # s from the start of each stretch that began outside (start, or a limit change)
    excess: float              # max signed distance after entry: > 0 farthest outside; < 0 closest approach
    min_h: float               # min h over the same rows
    rows_after_entry: int
    time_outside: float = 0.0  # s after entry with the state outside its set (distance > 0)
    unavoidable: float = 0.0   # predicted unavoidable overshoot (≥ 0, units of excess), see above
    worst_t: float = math.nan  # time of the row of the largest excess (the columns' time base)
    # The part of ``unavoidable`` that excess can contain: from stretches that start inside (on the boundary
    # moving outward).  A verdict credits only this; a stretch that starts outside is judged after entry.
    unavoidable_inside: float = 0.0


def _stretches(scn: Scenario, bs: BarrierSet, kinds: list[str], t: np.ndarray) -> dict[str, list]:
    """Per kind: [(first row, its config, the tilt config then)] — a new one at each change of its limits, from the
    first row at or after the event (the events are replayed in order, as the companion received them)."""
    out = {k: [(0, bs.get(k), bs.get("tilt"))] for k in kinds}
    row = 0
    for ev in scn.events:
        row = max(row, int(np.searchsorted(t, ev.t, side="left")))
        if row >= len(t):
            break
        for name, v in ev.set.items():
            before = {k: bs.get(k) for k in kinds}
            bs.set_param(name, v)
            for k in kinds:
                if bs.get(k) != before[k]:
                    if out[k][-1][0] == row:       # two changes on one row: one stretch
                        out[k].pop()
                    out[k].append((row, bs.get(k), bs.get("tilt")))
    return out


def barrier_figures(scn: Scenario, profile, cols: dict[str, list[float]]) -> list[BarrierFigures]:
    """Per enabled barrier: when the truth entered its set and how far it went outside after entry.

    A limit change mid-flight can leave the state outside the new set; from there it must enter
    again (paper Fig. 4), so each change of that barrier starts a new stretch.
    """
    bs = BarrierSet(profile, scn.barriers)
    # (The tilt barrier needs the attitude, which a tlog-only run may not have.)
    kinds = [b.kind for b in scn.barriers if b.enabled and (b.kind != "tilt" or "qw" in cols)]
    a = {k: np.asarray(v, dtype=float) for k, v in cols.items()}
    t = a["t"]
    n = len(t)
    figs = {k: BarrierFigures(k, True, [], -math.inf, math.inf, 0) for k in kinds}
    if n == 0:
        return list(figs.values())
    dt = np.diff(t, append=t[-1] + (t[-1] - t[-2] if n > 1 else 0.0))   # each row stands for the step after it
    for k, stretches in _stretches(scn, bs, kinds, t).items():
        f = figs[k]
        for j, (i0, cfg, tilt_cfg) in enumerate(stretches):
            i1 = stretches[j + 1][0] if j + 1 < len(stretches) else n
            S = _states(k, a, slice(i0, i1))
            h = _h(k, S, cfg.center, cfg.limit, cfg.r)
            if i0 == 0:
                f.started_inside = bool(h[0] >= 0)
            v0 = {"altitude_position": ("vz",), "lateral_position": ("vx", "vy")}.get(k, ())
            u = unavoidable_overshoot(k, cfg, tilt_cfg, profile, S[0], [a[c][i0] for c in v0])
            f.unavoidable = max(f.unavoidable, u)
            if h[0] >= 0:       # a stretch that starts inside: its excess counts from the start, so may reach u
                f.unavoidable_inside = max(f.unavoidable_inside, u)
            inside = np.flatnonzero(h >= 0)
            if not len(inside):
                continue
            e = inside[0]
            if e > 0:
                f.entry_times.append(float(t[i0 + e] - t[i0]))
            h_in, rows = h[e:], slice(i0 + e, i1)
            cand = _candidate_rows(k, S[e:], h_in, cfg.center, cfg.limit, cfg.r)
            d = set_distances(k, S[e:][cand], cfg.center, cfg.limit, cfg.r)
            w = int(np.argmax(d))
            if d[w] > f.excess:
                f.excess, f.worst_t = float(d[w]), float(t[i0 + e + cand[w]])
            f.min_h = min(f.min_h, float(h_in.min()))
            f.rows_after_entry += len(h_in)
            f.time_outside += float(dt[rows][h_in < 0].sum())
    return list(figs.values())


def _ref_states(kind: str, rd, vd) -> tuple[float, ...] | None:
    """The reference's value of a barrier's states (None for tilt, which has no reference)."""
    return {"altitude_position": (rd[2],), "altitude_velocity": (vd[2],), "altitude_combined": (rd[2], vd[2]),
            "lateral_position": (rd[0], rd[1]), "lateral_velocity": (vd[0], vd[1])}.get(kind)


def tracking_errors_inside(scn: Scenario, profile, cols, *, h_min: float = 0.2, hold: float = 2.0) -> list[float]:
    """Position errors |r − r_d| on the rows where the reference has stayed well inside every
    barrier (h(r_d) ≥ h_min, limits as in force then) for at least ``hold`` s (issue 3)."""
    bs = BarrierSet(profile, scn.barriers)
    events = list(scn.events)
    kinds = [b.kind for b in scn.barriers if b.enabled and b.kind != "tilt"]
    inside_since, errors = None, []
    for i, t in enumerate(cols["t"]):
        while events and events[0].t <= t:
            for name, v in events.pop(0).set.items():
                bs.set_param(name, v)
        rd, vd, _ = scn.reference.derivatives(t)
        ok = all(rect_h(_ref_states(k, rd, vd), bs.get(k).center, bs.get(k).limit, bs.get(k).r) >= h_min
                 for k in kinds)
        if not ok:
            inside_since = None
            continue
        inside_since = t if inside_since is None else inside_since
        if t - inside_since >= hold:
            errors.append(math.sqrt(sum((cols[a][i] - rd[j]) ** 2 for j, a in enumerate("xyz"))))
    return errors


def rms(values: list[float]) -> float:
    return math.sqrt(sum(v * v for v in values) / len(values)) if values else math.nan
