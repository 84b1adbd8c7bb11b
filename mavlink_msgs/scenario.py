"""Scenario files: one experiment, read by every process (plant, companion, fly, sim).

A scenario is TOML; ``--scenario unified`` names a built-in one (``mavlink_msgs/scenarios/``),
anything else is a path.  Each process takes what concerns it: the plant the profile, initial
state, noise, seed and wind; the companion the barriers; the pilot the reference and the timed
parameter events.  Loading is strict (unknown/missing keys are errors)::

    name = "unified"
    description = "..."
    profile = "paper"
    duration = 30.0          # s of simulated flight
    seed = 1
    noise = 1.0              # scale on the profile's [noise] (0 = noise-free)

    [initial]                # NED / FRD, SI; the vehicle starts airborne and armed here
    position = [0, 0, -3]
    velocity = [1.6, 0, 0.9]
    attitude = [0, 0, 0]     # roll, pitch, yaw (rad)
    rates = [0, 0, 0]

    [reference]              # r_d = offset + amplitude * sin(omega t)   (paper §V)
    amplitude = [3, 3, 3]
    omega = [0.5, 0.4, 0.3]
    offset = [0, 0, -3]
    yaw = "atan2"            # psi_d = atan2(y_d, x_d), or a number (rad)

    [[barrier]]              # any number; kinds: see profile.RELATIVE_DEGREE
    kind = "lateral_velocity"
    center = [0, 0]
    limit = [4, 2]
    r = 4                    # optional (even, >= 2), default 4
    poles = [10, 10, 10]     # optional, default: the profile's [poles]
    enabled = true           # optional

    [[event]]                # timed PARAM_SETs the pilot sends to the companion
    t = 10.0
    set = { QS_LV_LIM1 = 1.25, QS_LV_LIM2 = 0.9 }

    [wind]                   # optional external force on the plant (N, NED)
    force = [0, 0, 0]
    gust = 0.0               # 1-sigma of a first-order gust force (N)
    gust_tau = 2.0           # s
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from .profile import POLE_MAX, RELATIVE_DEGREE, ProfileError, _num, _vec, builtins, check_keys, read_toml

BUILTIN_DIR = "scenarios"
# How many states each barrier kind constrains (its centre/limit length); tilt takes one angle.
BARRIER_STATES = {"altitude_position": 1, "altitude_velocity": 1, "altitude_combined": 2,
                  "lateral_position": 2, "lateral_velocity": 2, "tilt": 1}


# Even r from 2 to R_MAX.  Beyond 12 the rectellipse is a box with a cliff: (s/p)^r stays below 1e-3 up to
# 0.56·p and the ECBF's gains then grow like r^δ within the last few per cent of the limit (r = 1000 was
# accepted and flew +654 mm outside).
R_MAX = 12
# The flight envelope a barrier may describe (SI; NED, so "above ground" is z < 0): per kind, the range of its
# limits (half-widths) and the largest |centre|.  Outside it no multicopter we fly goes, and a value there is a
# typo (centimetres for metres) or a set the vehicle cannot be kept in.  Velocity sets must contain hover
# (|centre| < limit); an altitude set's centre must be above the ground.
LIMIT_RANGE = {"altitude_position": (0.05, 1000.0), "altitude_velocity": (0.05, 20.0),
               "lateral_position": (0.05, 10000.0), "lateral_velocity": (0.05, 40.0), "tilt": (0.05, 1.4)}
CENTRE_MAX = {"altitude_position": 10000.0, "lateral_position": 100000.0}
_AXES = {"altitude_position": ("altitude_position",), "altitude_velocity": ("altitude_velocity",),
         "altitude_combined": ("altitude_position", "altitude_velocity"),
         "lateral_position": ("lateral_position",) * 2, "lateral_velocity": ("lateral_velocity",) * 2,
         "tilt": ("tilt",)}


def barrier_bounds_error(kind: str, center, limit, r: int, poles) -> str | None:
    """Why a barrier lies outside what the project accepts, as "field: reason" (None if it does not): r,
    poles, and every centre and limit against the flight envelope (LIMIT_RANGE, CENTRE_MAX)."""
    if kind != "tilt" and (not isinstance(r, int) or isinstance(r, bool) or r < 2 or r > R_MAX or r % 2):
        return f"r: must be an even integer from 2 to {R_MAX}, got {r!r}"
    if poles is not None and any(not 0.0 < p <= POLE_MAX for p in poles):
        return f"poles: must be in (0, {POLE_MAX:g}] 1/s, got {list(poles)}"
    for i, (axis, c, p) in enumerate(zip(_AXES[kind], center, limit)):
        lo, hi = LIMIT_RANGE[axis]
        field = f"[{i}]" if len(limit) > 1 else ""
        if not lo <= p <= hi:
            return f"limit{field}: {p:g} is outside the flight envelope [{lo:g}, {hi:g}]"
        if axis.endswith("velocity") and not abs(c) < p:
            return f"center{field}: {c:g} is not inside ±{p:g}: the set must contain hover (zero velocity)"
        if axis == "altitude_position" and not c < 0.0:
            return f"center{field}: z = {c:g} m is not above the ground (NED: z < 0)"
        cmax = CENTRE_MAX.get(axis)
        if cmax is not None and abs(c) > cmax:
            return f"center{field}: {c:g} m is beyond ±{cmax:g} m"
    return None


@dataclass(frozen=True)
class BarrierConfig:
    kind: str
    center: tuple[float, ...]
    limit: tuple[float, ...]
    r: int = 4
    poles: tuple[float, ...] | None = None     # None: the profile's default
    enabled: bool = True


@dataclass(frozen=True)
class Reference:
    amplitude: tuple[float, float, float]
    omega: tuple[float, float, float]
    offset: tuple[float, float, float]
    yaw: str | float = "atan2"

    def position(self, t: float) -> tuple[float, float, float]:
        return tuple(o + a * math.sin(w * t) for a, w, o in zip(self.amplitude, self.omega, self.offset))

    def derivatives(self, t: float) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
        """(r_d, ṙ_d, r̈_d) at t, exact (no differencing)."""
        p = self.position(t)
        v = tuple(a * w * math.cos(w * t) for a, w in zip(self.amplitude, self.omega))
        acc = tuple(-a * w * w * math.sin(w * t) for a, w in zip(self.amplitude, self.omega))
        return p, v, acc

    def yaw_at(self, t: float) -> float:
        if self.yaw == "atan2":
            x, y, _ = self.position(t)
            return math.atan2(y, x)    # paper §V: psi_d = atan2(y_d, x_d)
        return float(self.yaw)


@dataclass(frozen=True)
class Initial:
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    attitude: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rates: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Event:
    t: float
    set: dict[str, float]


@dataclass(frozen=True)
class Wind:
    force: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust: float = 0.0
    gust_tau: float = 2.0


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    profile: str
    duration: float
    seed: int
    noise: float
    initial: Initial
    reference: Reference
    barriers: tuple[BarrierConfig, ...]
    events: tuple[Event, ...] = ()
    wind: Wind = field(default_factory=Wind)
    path: str = ""


def _barrier(i: int, b: dict, where: str) -> BarrierConfig:
    w = f"{where} [[barrier]] #{i + 1}"
    check_keys(w, b, {"kind", "center", "limit"}, {"r", "poles", "enabled"})
    kind = b["kind"]
    if kind not in BARRIER_STATES:
        raise ProfileError(f"{w}: kind {kind!r} unknown; expected one of {sorted(BARRIER_STATES)}")
    w = f"{w} ({kind})"
    n = BARRIER_STATES[kind]
    center = _vec(f"{w}.center", b["center"], n)
    limit = _vec(f"{w}.limit", b["limit"], n, positive=True)
    r = b.get("r", 4)
    poles = b.get("poles")
    if poles is not None:
        poles = _vec(f"{w}.poles", poles, RELATIVE_DEGREE[kind], positive=True)
    why = barrier_bounds_error(kind, center, limit, r, poles)
    if why:
        raise ProfileError(f"{w}.{why}")
    enabled = b.get("enabled", True)
    if not isinstance(enabled, bool):
        raise ProfileError(f"{w}.enabled: expected true or false, got {enabled!r}")
    return BarrierConfig(kind, center, limit, r, poles, enabled)


def parse_barriers(tables, where: str) -> tuple[BarrierConfig, ...]:
    """The ``[[barrier]]`` tables of a scenario or companion config file; each kind at most once."""
    if not isinstance(tables, list):
        raise ProfileError(f"{where} [[barrier]]: expected an array of tables, got {tables!r}")
    out: list[BarrierConfig] = []
    for i, b in enumerate(tables):
        cfg = _barrier(i, b, where)
        first = next((j for j, c in enumerate(out) if c.kind == cfg.kind), None)
        if first is not None:
            raise ProfileError(f"{where} [[barrier]] #{i + 1} ({cfg.kind}): barrier {cfg.kind!r} configured twice "
                               f"(first in #{first + 1})")
        out.append(cfg)
    return tuple(out)


def parse_scenario(data: dict, where: str) -> Scenario:
    check_keys(where, data, {"name", "description", "profile", "duration", "initial", "reference"},
               {"seed", "noise", "barrier", "event", "wind"})
    ini = data["initial"]
    check_keys(f"{where} [initial]", ini, set(), {"position", "velocity", "attitude", "rates"})
    initial = Initial(**{k: _vec(f"{where} [initial].{k}", v, 3) for k, v in ini.items()})
    if initial.position[2] > 0.0:
        raise ProfileError(f"{where} [initial].position: z = {initial.position[2]:g} m is below the ground "
                           f"(NED: the ground is z = 0, up is z < 0)")
    ref = data["reference"]
    check_keys(f"{where} [reference]", ref, {"amplitude", "omega", "offset"}, {"yaw"})
    yaw = ref.get("yaw", "atan2")
    if yaw != "atan2":
        yaw = _num(f"{where} [reference].yaw", yaw)
    reference = Reference(_vec(f"{where} [reference].amplitude", ref["amplitude"], 3),
                          _vec(f"{where} [reference].omega", ref["omega"], 3),
                          _vec(f"{where} [reference].offset", ref["offset"], 3), yaw)
    barriers = parse_barriers(data.get("barrier", []), where)
    events = []
    if not isinstance(data.get("event", []), list):
        raise ProfileError(f"{where} [[event]]: expected an array of tables, got {data['event']!r}")
    for i, ev in enumerate(data.get("event", [])):
        w = f"{where} [[event]] #{i + 1}"
        check_keys(w, ev, {"t", "set"})
        if not isinstance(ev["set"], dict) or not ev["set"]:
            raise ProfileError(f"{w}.set: expected a table of PARAM = value")
        vals = {str(k): _num(f"{w}.set.{k}", v) for k, v in ev["set"].items()}
        if any(len(k) > 16 for k in vals):
            raise ProfileError(f"{w}.set: MAVLink parameter ids are at most 16 characters")
        events.append(Event(_num(f"{w}.t", ev["t"], nonneg=True), vals))
    wind = Wind()
    if "wind" in data:
        wd = data["wind"]
        check_keys(f"{where} [wind]", wd, set(), {"force", "gust", "gust_tau"})
        wind = Wind(_vec(f"{where} [wind].force", wd.get("force", [0, 0, 0]), 3),
                    _num(f"{where} [wind].gust", wd.get("gust", 0.0), nonneg=True),
                    _num(f"{where} [wind].gust_tau", wd.get("gust_tau", 2.0), positive=True))
    seed = data.get("seed", 1)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ProfileError(f"{where} seed: must be a non-negative integer, got {seed!r}")
    for k in ("name", "description", "profile"):
        if not isinstance(data[k], str):
            raise ProfileError(f"{where} {k}: must be a string, got {data[k]!r}")
    return Scenario(data["name"], data["description"], data["profile"],
                    _num(f"{where} duration", data["duration"], positive=True), seed,
                    _num(f"{where} noise", data.get("noise", 1.0), nonneg=True), initial, reference, barriers,
                    tuple(sorted(events, key=lambda e: e.t)), wind, where)


def builtin_scenarios() -> list[str]:
    return builtins(BUILTIN_DIR)


def load_scenario(name_or_path: str) -> Scenario:
    """A built-in scenario by name, or a TOML file by path; ProfileError says what is wrong."""
    data, where = read_toml(BUILTIN_DIR, "scenario", name_or_path)
    return parse_scenario(data, where)


def _toml_value(v) -> str:
    """A TOML literal that reads back to exactly ``v`` (floats by repr: shortest round-trip)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        if isinstance(v, float) and not math.isfinite(v):
            raise ValueError(f"cannot write {v!r} to a scenario")
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML form for {v!r}")


def scenario_to_toml(scn: Scenario) -> str:
    """The scenario as a TOML file that :func:`parse_scenario` reads back to an equal Scenario,
    so a drawn flight (``safety-companion campaign``) replays exactly with ``sim`` or ``demo``."""
    v = _toml_value
    out = [f"name = {v(scn.name)}", f"description = {v(scn.description)}", f"profile = {v(scn.profile)}",
           f"duration = {v(scn.duration)}", f"seed = {v(scn.seed)}", f"noise = {v(scn.noise)}", "",
           "[initial]"]
    out += [f"{k} = {v(getattr(scn.initial, k))}" for k in ("position", "velocity", "attitude", "rates")]
    ref = scn.reference
    out += ["", "[reference]", f"amplitude = {v(ref.amplitude)}", f"omega = {v(ref.omega)}",
            f"offset = {v(ref.offset)}", f"yaw = {v(ref.yaw)}"]
    w = scn.wind
    out += ["", "[wind]", f"force = {v(w.force)}", f"gust = {v(w.gust)}", f"gust_tau = {v(w.gust_tau)}"]
    for b in scn.barriers:
        out += ["", "[[barrier]]", f"kind = {v(b.kind)}", f"center = {v(b.center)}", f"limit = {v(b.limit)}",
                f"r = {v(b.r)}", f"enabled = {v(b.enabled)}"]
        if b.poles is not None:
            out.append(f"poles = {v(b.poles)}")
    for e in scn.events:
        sets = ", ".join(f"{k} = {v(x)}" for k, x in e.set.items())
        out += ["", "[[event]]", f"t = {v(e.t)}", f"set = {{ {sets} }}"]
    return "\n".join(out) + "\n"
