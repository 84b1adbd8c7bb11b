"""The barrier configuration the filter runs with, and its MAVLink parameter names.

One barrier per kind, all six always present (disabled ones included), so that every centre,
limit, r, pole and enable is a parameter a GCS can read and set in flight (the paper's mid-flight
limit change is one PARAM_SET).  Names are ``QS_<KIND>_<FIELD>`` — at most 16 characters, as
PARAM_SET's param_id allows:

    kinds   AP altitude_position   AV altitude_velocity   AZ altitude_combined (z, ż)
            LP lateral_position    LV lateral_velocity    TL tilt
    fields  EN (0/1)  C1 C2 (centres)  LIM1 LIM2 (limits)  R (even power)  POLE1..POLE4

Every change is validated as a whole (cbfpy-style): a value that would make a barrier
meaningless (limit ≤ 0, odd r, a non-positive pole) is refused with a reason and changes nothing.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

from mavlink_msgs.profile import POLE_MAX, RELATIVE_DEGREE, Profile
from mavlink_msgs.scenario import BARRIER_STATES, BarrierConfig, barrier_bounds_error

KIND_CODES = {"altitude_position": "AP", "altitude_velocity": "AV", "altitude_combined": "AZ",
              "lateral_position": "LP", "lateral_velocity": "LV", "tilt": "TL"}
ALTITUDE_KINDS = ("altitude_position", "altitude_velocity", "altitude_combined")
LATERAL_KINDS = ("lateral_position", "lateral_velocity", "tilt")
# Priority when the QPs are infeasible and something must give (lower = kept longer):
# the tilt barrier keeps the vehicle flyable, position limits are the hard geofence,
# velocity limits give first.  Actuator limits (priority 0) are never relaxed.
PRIORITY = {"tilt": 1, "altitude_position": 2, "altitude_combined": 2, "lateral_position": 2,
            "altitude_velocity": 3, "lateral_velocity": 3}
# Share of the lateral position barrier's centre-crossing speed p·(k0/24)^¼ allowed when no lateral
# velocity barrier is configured: 1.8 m/s for the paper profile.  Measured (README, "Infeasibility"):
# an open-loop pitch-and-hold pilot against lateral position ±2 m alone made 600 of 3000 torque QPs
# infeasible and left the set by 0.4 m; with ±3 m/s still 208; with ±2 m/s none.
IMPLIED_FRACTION = 0.5
# Feasible by construction (issue 12).  Along the edge of an ECBF's set the chain is tight and a position s
# approaches its limit like e^(−λ1 t): at speed v the deceleration it asks is λ1·v.  So the first pole of every
# position barrier is kept at or below the available acceleration over the fastest speed the set allows
# (its velocity barrier's limit, or the implied one): λ1 ≤ a / v_max.  Available: laterally g·tan(tilt) at the
# tilt limit (DEFAULT_TILT when no tilt barrier bounds it), vertically the lesser of g (thrust off) and
# F_max·cos(tilt)/m − g; each less DESIGN_WIND, the steady wind the law must still brake against (the
# campaign envelope's largest: 25 % of the weight).  Poles above the bound are lowered and the banner says so.
DEFAULT_TILT = 0.6         # rad: the attitude the law counts on when no tilt barrier bounds it
DESIGN_WIND = 0.25         # x g: the steady external acceleration the braking budget keeps in reserve
# While a lateral barrier is active, the roll and pitch rates are kept within RATE_LIMIT by a CBF of the same
# class as the tilt barrier (h = ω² − p² − q², δ = 1 in torque, pole RATE_POLE; safety_filter.rate_constraint).
# Why: when the torque QP is infeasible the least-margin relaxation answers with a single point, a vertex at the
# torque limits, and a run of such steps spun the vehicle up to 8–11 rad/s; the tilt barrier then could not stop
# the rotation in time and was given up too (lateral velocity ±0.3 m/s, paper profile: tilt +433 mrad, lateral
# velocity +1.48 m/s, 3,224 infeasible steps).  With the rate kept: tilt held, +0.14 m/s.  Measured over the same
# 100 default-envelope flights, flights holding every barrier: no limit 43; 4 rad/s 44; 6 rad/s 47; 10 rad/s 45;
# the paper's four unchanged.
RATE_LIMIT = 6.0           # rad/s
RATE_POLE = 20.0           # 1/s
# Placeholders for kinds a scenario does not configure (disabled until enabled by parameter).
_DEFAULTS = {"altitude_position": ((-3.0,), (2.0,)), "altitude_velocity": ((0.0,), (1.0,)),
             "altitude_combined": ((-3.0, 0.0), (2.0, 1.0)), "lateral_position": ((0.0, 0.0), (2.0, 2.0)),
             "lateral_velocity": ((0.0, 0.0), (2.0, 2.0)), "tilt": ((0.0,), (0.6,))}


@dataclass(frozen=True)
class ActiveBarrier:
    cfg: BarrierConfig
    poles: tuple[float, ...]


class BarrierSet:
    """The six barriers and their poles; mutable by parameter, read once per control step."""

    def __init__(self, profile: Profile, configs: tuple[BarrierConfig, ...] = ()):
        self.profile = profile
        self._cfg: dict[str, BarrierConfig] = {}
        for kind, (c, p) in _DEFAULTS.items():
            self._cfg[kind] = BarrierConfig(kind, c, p, 4, getattr(profile.poles, kind), False)
        seen = set()
        for cfg in configs:
            if cfg.kind in seen:
                raise ValueError(f"barrier {cfg.kind!r} configured twice")
            seen.add(cfg.kind)
            full = replace(cfg, poles=cfg.poles or getattr(profile.poles, cfg.kind))
            _validate(full, profile)
            self._cfg[cfg.kind] = full
        self.version = 0          # bumped on every change (for reporting)
        self.auto_velocity = True  # QS_LV_AUTO: enforce the velocity limit position barriers need
        self._plan_cache = None    # (version, auto_velocity) -> what _plan computed for it

    def active(self, kinds=None) -> list[ActiveBarrier]:
        plan = self._plan()
        return [b for b in plan["active"] if kinds is None or b.cfg.kind in kinds]

    def adjustments(self) -> list[str]:
        """What the set enforces beyond its configuration, and why (for the banner and STATUSTEXT)."""
        return list(self._plan()["notes"])

    def tilt(self) -> float:
        """The tilt the law counts on for braking, rad: the tilt barrier's limit, else DEFAULT_TILT."""
        return self._cfg["tilt"].limit[0] if self._cfg["tilt"].enabled else DEFAULT_TILT

    def accelerations(self) -> tuple[float, float]:
        """(lateral, vertical) acceleration the law counts on for braking, m/s² (see DEFAULT_TILT)."""
        tilt = self.tilt()
        f = self.profile.frame
        g, reserve = f.gravity, DESIGN_WIND * f.gravity
        a_xy = g * math.tan(tilt) - reserve
        a_z = min(g, self.profile.actuator.thrust_max * math.cos(tilt) / f.mass - g) - reserve
        return a_xy, a_z

    def _lateral_enabled(self) -> bool:
        return self._cfg["lateral_position"].enabled or self._cfg["lateral_velocity"].enabled

    def rate_limit(self) -> float | None:
        """The roll/pitch rate the law keeps (RATE_LIMIT) while a lateral barrier is active, else None."""
        return RATE_LIMIT if self.auto_velocity and self._lateral_enabled() else None

    def _plan(self) -> dict:
        """The barriers enforced (implied velocity barriers added, position poles lowered to what the
        vehicle can brake), computed once per configuration version."""
        cached = self._plan_cache
        key = (self.version, self.auto_velocity)
        if cached is not None and cached[0] == key:
            return cached[1]
        notes: list[str] = []
        cfg = self._cfg
        out = [ActiveBarrier(c, c.poles) for c in cfg.values() if c.enabled]
        a_xy, a_z = self.accelerations()
        for kind in ("lateral_position", "altitude_position"):
            if not cfg[kind].enabled:
                continue
            i = next(j for j, b in enumerate(out) if b.cfg.kind == kind)
            poles = cfg[kind].poles
            a = a_xy if kind == "lateral_position" else a_z
            implied = None
            for _ in range(8):        # the lateral implied speed depends on the poles: a short fixed point
                if kind == "lateral_position":
                    lv = cfg["lateral_velocity"] if cfg["lateral_velocity"].enabled else None
                    implied = None if lv else self._implied_lateral(poles)
                    lv = lv or (implied.cfg if implied else None)
                    v_max = max(abs(c) + p for c, p in zip(lv.center, lv.limit)) if lv else None
                else:
                    av = next((cfg[k] for k in ("altitude_velocity", "altitude_combined") if cfg[k].enabled), None)
                    implied = None if av else self._implied_altitude(a)
                    av = av or (implied.cfg if implied else None)
                    v_max = abs(av.center[-1]) + av.limit[-1] if av else None
                if v_max is None or a <= 0.0 or poles[0] <= a / v_max * (1.0 + 1e-9):
                    break
                poles = (a / v_max,) + tuple(poles[1:])
            if implied is not None:
                out.append(implied)
                notes.append(f"{implied.cfg.kind} ±{[round(v, 3) for v in implied.cfg.limit]} m/s implied by "
                             f"{kind} (QS_LV_AUTO=0 disables)")
            if poles != cfg[kind].poles:
                out[i] = ActiveBarrier(out[i].cfg, poles)
                notes.append(f"{kind}: first pole {cfg[kind].poles[0]:.3g} -> {poles[0]:.3g} 1/s, so that braking "
                             f"from {v_max:.3g} m/s asks at most the {a:.3g} m/s^2 available")
        if self.auto_velocity and self._lateral_enabled() and not cfg["tilt"].enabled:
            tl = cfg["tilt"]
            out.append(ActiveBarrier(BarrierConfig("tilt", (0.0,), (DEFAULT_TILT,), 4, tl.poles, True), tl.poles))
            notes.append(f"tilt ±{DEFAULT_TILT:g} rad implied by the lateral barriers: their braking budget assumes "
                         f"it (QS_LV_AUTO=0 disables)")
        if self.rate_limit() is not None:
            notes.append(f"roll and pitch rates kept within ±{RATE_LIMIT:g} rad/s while a lateral barrier is active, "
                         f"so that no run of relaxed steps spins the vehicle up (QS_LV_AUTO=0 disables)")
        plan = {"active": out, "notes": tuple(notes)}
        self._plan_cache = (key, plan)
        return plan

    def _implied_lateral(self, poles) -> ActiveBarrier | None:
        """The lateral velocity barrier the lateral position barrier (with these poles) needs, when none is
        configured.

        With r = 4 the position barrier's input gain vanishes at its centre, where its ECBF reduces to
        k0 ≥ 24·Σ(v_i/p_i)⁴ (design §3): a vehicle crossing the centre faster than p·(k0/24)^¼ makes the
        torque QP infeasible.  A pilot holding a tilt (an open-loop attitude-rate app) does exactly that
        after being braked at one edge, so position alone is not a safe configuration.  Unless
        QS_LV_AUTO = 0, a velocity barrier at IMPLIED_FRACTION of that crossing speed is enforced too.
        For r ≠ 4 the same speed scale is used: the input gain ∝ ((s − c)/p)^(r−1) vanishes near the centre
        for every even r while the drift grows with the speed's fourth power (measured, default campaign
        envelope, r = 6 and 8 without a velocity barrier: +0.7 to +10.8 m after hundreds of infeasible steps;
        with it, two of five such flights held and the others' excess fell ×4–×8).
        """
        lp, lv = self._cfg["lateral_position"], self._cfg["lateral_velocity"]
        if not (self.auto_velocity and lp.enabled and not lv.enabled):
            return None
        k0 = math.prod(poles)
        limit = tuple(IMPLIED_FRACTION * p * (k0 / 24.0) ** 0.25 for p in lp.limit)
        cfg = BarrierConfig("lateral_velocity", (0.0, 0.0), limit, 4, lv.poles, True)
        return ActiveBarrier(cfg, lv.poles)

    def _implied_altitude(self, a_z: float) -> ActiveBarrier | None:
        """The altitude velocity barrier the altitude position barrier needs, when no altitude velocity
        (or combined) barrier is configured: ±sqrt(a_z·p), the speed from which the available vertical
        acceleration stops the vehicle within half the set (measured: a px4-sih-quadx flight whose
        reference dived at 7.7 m/s² reached 6.4 m/s inside a ±2.95 m set and left it by 4 m)."""
        ap, av = self._cfg["altitude_position"], self._cfg["altitude_velocity"]
        if not (self.auto_velocity and ap.enabled and a_z > 0.0):
            return None
        cfg = BarrierConfig("altitude_velocity", (0.0,), (math.sqrt(a_z * ap.limit[0]),), 4, av.poles, True)
        return ActiveBarrier(cfg, av.poles)

    def get(self, kind: str) -> BarrierConfig:
        return self._cfg[kind]

    # -- parameters ------------------------------------------------------------------------
    def param_names(self) -> list[str]:
        names = []
        for kind, code in KIND_CODES.items():
            n = BARRIER_STATES[kind]
            names.append(f"QS_{code}_EN")
            names += [f"QS_{code}_C{i + 1}" for i in range(n)]
            names += [f"QS_{code}_LIM{i + 1}" for i in range(n)]
            names.append(f"QS_{code}_R")
            names += [f"QS_{code}_POLE{i + 1}" for i in range(RELATIVE_DEGREE[kind])]
        return names + ["QS_LV_AUTO"]

    def get_param(self, name: str) -> float:
        if name == "QS_LV_AUTO":
            return 1.0 if self.auto_velocity else 0.0
        kind, field, idx = _split(name)
        c = self._cfg[kind]
        if field == "EN":
            return 1.0 if c.enabled else 0.0
        if field == "R":
            return float(c.r)
        return float({"C": c.center, "LIM": c.limit, "POLE": c.poles}[field][idx])

    def set_param(self, name: str, value: float) -> str | None:
        """Apply one parameter; None on success, else the reason it was refused (nothing changed)."""
        if name == "QS_LV_AUTO":
            if value not in (0.0, 1.0):
                return f"{name}: must be 0 or 1, got {value}"
            self.auto_velocity = bool(value)
            self.version += 1
            return None
        try:
            kind, field, idx = _split(name)
        except KeyError:
            return f"unknown parameter {name!r}"
        if not math.isfinite(value):
            return f"{name}: value {value!r} is not finite"
        c = self._cfg[kind]
        if field == "EN":
            if value not in (0.0, 1.0):
                return f"{name}: must be 0 or 1, got {value}"
            new = replace(c, enabled=bool(value))
        elif field == "R":
            if value != int(value):
                return f"{name}: must be an even integer, got {value}"
            new = replace(c, r=int(value))
        else:
            attr = {"C": "center", "LIM": "limit", "POLE": "poles"}[field]
            vals = list(getattr(c, attr))
            vals[idx] = float(value)
            new = replace(c, **{attr: tuple(vals)})
        try:
            _validate(new, self.profile)
        except ValueError as e:
            return f"{name}: {e}"
        self._cfg[kind] = new
        self.version += 1
        return None


def _split(name: str) -> tuple[str, str, int]:
    """'QS_LV_LIM2' -> ('lateral_velocity', 'LIM', 1); KeyError if it is not one of ours."""
    parts = name.split("_")
    if len(parts) != 3 or parts[0] != "QS":
        raise KeyError(name)
    kind = {v: k for k, v in KIND_CODES.items()}.get(parts[1])
    if kind is None:
        raise KeyError(name)
    f = parts[2]
    if f in ("EN", "R"):
        return kind, f, 0
    for prefix, count in (("LIM", BARRIER_STATES[kind]), ("POLE", RELATIVE_DEGREE[kind]), ("C", BARRIER_STATES[kind])):
        if f.startswith(prefix) and f[len(prefix):].isdigit():
            i = int(f[len(prefix):]) - 1
            if 0 <= i < count:
                return kind, prefix, i
    raise KeyError(name)


POLE_RATE_RATIO = 2.0


def pole_max(profile: Profile | None) -> float:
    """The fastest ECBF pole a vehicle can follow: POLE_MAX, and no more than POLE_RATE_RATIO times its roll/pitch
    rate-loop gain (a cascade's outer loop slower than twice the inner loop it commands; the profiles' own poles
    are at most 0.9 of it, and the campaign envelope's ×1.5 of them stays below 0.8 of twice it)."""
    if profile is None:
        return POLE_MAX
    return min(POLE_MAX, POLE_RATE_RATIO * min(profile.rate_gain[:2]))


def _validate(c: BarrierConfig, profile: Profile | None = None) -> None:
    why = barrier_bounds_error(c.kind, c.center, c.limit, c.r, c.poles)
    if why:
        raise ValueError(f"{c.kind}.{why}")
    top = pole_max(profile)
    if c.poles is not None and any(p > top for p in c.poles):
        raise ValueError(f"{c.kind}.poles: {list(c.poles)} beyond {top:g} 1/s, twice the {profile.name!r} profile's "
                         f"rate-loop gain: the autopilot could not follow them")
    if not all(v > 0 and math.isfinite(v) for v in c.limit):
        raise ValueError(f"limits must be finite and > 0, got {c.limit}")
    if not all(math.isfinite(v) for v in c.center):
        raise ValueError(f"centres must be finite, got {c.center}")
    if c.kind == "tilt" and not 0 < c.limit[0] < math.pi / 2:
        raise ValueError(f"tilt limit must be in (0, pi/2) rad, got {c.limit[0]}")
    if c.poles is None or len(c.poles) != RELATIVE_DEGREE[c.kind]:
        raise ValueError(f"{c.kind} needs {RELATIVE_DEGREE[c.kind]} poles, got {c.poles}")
    if not all(p > 0 and math.isfinite(p) for p in c.poles):
        raise ValueError(f"poles must be finite and > 0 (a Hurwitz ECBF polynomial), got {c.poles}")


def check_events(scn, profile: Profile) -> None:
    """Apply the scenario's timed parameter events, in order, to a fresh barrier set: an event that would be
    refused in flight is refused when the scenario is read, naming the file, the time and the parameter
    (a run must not fail mid-flight on what could be known before take-off)."""
    from mavlink_msgs.profile import ProfileError
    bs = BarrierSet(profile, scn.barriers)
    for ev in scn.events:
        for name, value in ev.set.items():
            why = bs.set_param(name, value)
            if why:
                raise ProfileError(f"{scn.path or scn.name} [[event]] at t = {ev.t:g} s: {why}")
