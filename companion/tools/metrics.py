"""Safety and tracking figures computed on the plant's TRUTH (never on the companion's belief).

Input is the truth log (the plant's CSV header, design/issue 2) as columns of floats, and the
scenario, whose timed events change limits mid-flight: the limits in force at each row are
replayed from the events, exactly as the companion received them.
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass

from mavlink_msgs.attitude import quat_to_rotmat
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


def _states(kind: str, cols: dict[str, list[float]], i: int) -> tuple[float, ...]:
    """The constrained states of a barrier kind at row i (tilt: the tilt angle, rad)."""
    if kind in ("altitude_position",):
        return (cols["z"][i],)
    if kind == "altitude_velocity":
        return (cols["vz"][i],)
    if kind == "altitude_combined":
        return (cols["z"][i], cols["vz"][i])
    if kind == "lateral_position":
        return (cols["x"][i], cols["y"][i])
    if kind == "lateral_velocity":
        return (cols["vx"][i], cols["vy"][i])
    if kind == "tilt":
        R = quat_to_rotmat((cols["qw"][i], cols["qx"][i], cols["qy"][i], cols["qz"][i]))
        return (math.acos(max(-1.0, min(1.0, R[2][2]))),)
    raise KeyError(kind)


def rect_h(s, c, p, r) -> float:
    """h = 1 − Σ((s_i − c_i)/p_i)^r (paper eq. barrier-region); tilt: 1 − (θ/θ_max)² style sign."""
    return 1.0 - sum(((si - ci) / pi) ** r for si, ci, pi in zip(s, c, p))


@dataclass
class BarrierFigures:
    kind: str
    started_inside: bool
    entry_times: list[float]   # s from the start of each stretch that began outside (start, or a limit change)
    max_excess: float          # max over rows after entry of max_i(|s_i − c_i| − p_i) (m, m/s; tilt: rad)
    min_h: float               # min h over the same rows
    rows_after_entry: int


def barrier_figures(scn: Scenario, profile, cols: dict[str, list[float]]) -> list[BarrierFigures]:
    """Per enabled barrier: when the truth entered its set and the worst excess after entry.

    A limit change mid-flight can leave the state outside the new set; from there it must enter
    again (paper Fig. 4), so each change of that barrier starts a new stretch.
    """
    bs = BarrierSet(profile, scn.barriers)
    events = list(scn.events)
    # (The tilt barrier needs the attitude, which a tlog-only run may not have.)
    kinds = [b.kind for b in scn.barriers if b.enabled and (b.kind != "tilt" or "qw" in cols)]
    figs = {k: BarrierFigures(k, True, [], -math.inf, math.inf, 0) for k in kinds}
    entered = {k: None for k in kinds}       # None: not yet evaluated in this stretch
    stretch_t0 = {k: cols["t"][0] if cols["t"] else 0.0 for k in kinds}
    for i, t in enumerate(cols["t"]):
        while events and events[0].t <= t:
            for name, v in events.pop(0).set.items():
                before = {k: bs.get(k) for k in kinds}
                bs.set_param(name, v)
                for k in kinds:
                    if bs.get(k) != before[k]:
                        entered[k], stretch_t0[k] = None, t
        for k in kinds:
            c = bs.get(k)
            s = _states(k, cols, i)
            if k == "tilt":
                exc, h = s[0] - c.limit[0], math.cos(s[0]) - math.cos(c.limit[0])
            else:
                exc = max(abs(si - ci) - pi for si, ci, pi in zip(s, c.center, c.limit))
                h = rect_h(s, c.center, c.limit, c.r)
            f = figs[k]
            if entered[k] is None:               # first row of a stretch
                entered[k] = h >= 0
                if i == 0:
                    f.started_inside = h >= 0
            elif not entered[k] and h >= 0:
                entered[k] = True
                f.entry_times.append(t - stretch_t0[k])
            if entered[k]:
                f.max_excess = max(f.max_excess, exc)
                f.min_h = min(f.min_h, h)
                f.rows_after_entry += 1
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
