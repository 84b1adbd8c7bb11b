"""Campaign envelopes: a distribution for every scenario field, and the seeded draw of one flight.

An envelope is strict TOML like a scenario (``mavlink_msgs/envelopes/default.toml`` is the built-in
default and documents every key).  A value is fixed (a number, a string) or a distribution::

    { uniform = [a, b] }      { loguniform = [a, b] }      { choice = [x, y, ...] }

:func:`draw` turns (envelope, campaign seed, flight index) into a :class:`~mavlink_msgs.scenario.Scenario`
and the flat dict of what was drawn (the campaign table's parameter columns).  The draw depends on
nothing else, so a campaign's table is the same on any machine and any number of workers, and each
flight's scenario TOML replays it exactly with ``sim``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from mavlink_msgs.profile import ProfileError, builtins, check_keys, load_profile, read_toml
from mavlink_msgs.scenario import BARRIER_STATES, BarrierConfig, Initial, Reference, Scenario, Wind, load_scenario

BUILTIN_DIR = "envelopes"
PAPER_EXPERIMENTS = ("altitude", "lateral-position", "lateral-velocity", "unified")
PROFILES = ("paper", "px4-sih-quadx", "arducopter-sitl")
KINDS = tuple(BARRIER_STATES)
POSITION_KINDS = ("altitude_position", "lateral_position")
GROUND_CLEARANCE = 1.0     # m: an altitude set's floor (or a reference without one) stays this far above z = 0

SECTIONS = {   # section -> (required keys, optional keys); each value a Dist
    "barriers": (set(), set(KINDS)),
    "limits": ({"altitude_position", "altitude_velocity", "lateral_position", "lateral_velocity", "tilt"}, set()),
    "center": ({"lateral", "altitude"}, set()),
    "shape": ({"r", "pole_scale"}, set()),
    "reference": ({"amplitude", "omega"}, set()),
    "initial": ({"inside", "outside", "boundary", "speed_out", "beyond"}, set()),
    "wind": ({"force", "gust", "gust_tau"}, set()),
}


@dataclass(frozen=True)
class Dist:
    """One field's distribution: ``kind`` is fixed, uniform, loguniform or choice."""
    kind: str
    args: tuple

    def sample(self, rng: np.random.Generator):
        if self.kind == "fixed":
            return self.args[0]
        if self.kind == "uniform":
            return float(rng.uniform(*self.args))
        if self.kind == "loguniform":
            return float(math.exp(rng.uniform(math.log(self.args[0]), math.log(self.args[1]))))
        x = self.args[int(rng.integers(len(self.args)))]
        return x

    def support(self) -> tuple:
        return self.args if self.kind in ("fixed", "choice") else (min(self.args), max(self.args))


@dataclass(frozen=True)
class Envelope:
    name: str
    description: str
    duration: float
    paper_share: float
    profile: Dist
    noise: Dist
    yaw: Dist
    sections: dict          # section -> {key: Dist}
    path: str = ""
    text: str = ""


def _dist(where: str, v, *, numeric: bool = True, positive: bool = False, choices=None) -> Dist:
    def num(x, w):
        if not isinstance(x, (int, float)) or isinstance(x, bool) or not math.isfinite(x):
            raise ProfileError(f"{w}: expected a finite number, got {x!r}")
        if positive and not x > 0:
            raise ProfileError(f"{w}: must be > 0, got {x!r}")
        if not positive and x < 0:
            raise ProfileError(f"{w}: must be >= 0, got {x!r}")
        return x

    def one(x, w):
        if choices is not None:
            if x not in choices:
                raise ProfileError(f"{w}: {x!r} is not one of {list(choices)}")
            return x
        return num(x, w) if numeric else x

    if isinstance(v, dict):
        if len(v) != 1 or next(iter(v)) not in ("uniform", "loguniform", "choice"):
            raise ProfileError(f"{where}: a distribution is one of {{ uniform = [a, b] }}, {{ loguniform = [a, b] }}, "
                               f"{{ choice = [...] }}; got {v!r}")
        kind, args = next(iter(v.items()))
        if not isinstance(args, list) or not args:
            raise ProfileError(f"{where}.{kind}: expected a non-empty list, got {args!r}")
        if kind == "choice":
            return Dist("choice", tuple(one(x, f"{where}.choice") for x in args))
        if len(args) != 2:
            raise ProfileError(f"{where}.{kind}: expected [low, high], got {args!r}")
        lo, hi = (num(x, f"{where}.{kind}") for x in args)
        if not lo <= hi:
            raise ProfileError(f"{where}.{kind}: low {lo} > high {hi}")
        if kind == "loguniform" and lo <= 0:
            raise ProfileError(f"{where}.loguniform: bounds must be > 0, got {args!r}")
        return Dist(kind, (float(lo), float(hi)))
    return Dist("fixed", (one(v, where),))


def parse_envelope(data: dict, where: str, text: str = "") -> Envelope:
    check_keys(where, data, {"name", "description", "duration", "profile", "noise", *SECTIONS},
               {"paper_share", "yaw"})
    for k in ("name", "description"):
        if not isinstance(data[k], str):
            raise ProfileError(f"{where}: {k}: expected a string, got {data[k]!r}")
    dur = _dist(f"{where}: duration", data["duration"], positive=True)
    if dur.kind != "fixed":
        raise ProfileError(f"{where}: duration: one number of seconds (flights of one campaign are equally long)")
    share = data.get("paper_share", 0.0)
    if not isinstance(share, (int, float)) or isinstance(share, bool) or not 0 <= share <= 1:
        raise ProfileError(f"{where}: paper_share: expected a share in [0, 1], got {share!r}")
    sections = {}
    for sec, (req, opt) in SECTIONS.items():
        table = data[sec]
        check_keys(f"{where}: [{sec}]", table, req, opt)
        sections[sec] = {}
        for k, v in table.items():
            w = f"{where}: {sec}.{k}"
            if sec == "barriers" or (sec == "initial" and k in ("inside", "outside", "boundary")):
                if not isinstance(v, (int, float)) or isinstance(v, bool) or not 0 <= v <= 1:
                    raise ProfileError(f"{w}: expected a probability in [0, 1], got {v!r}")
                sections[sec][k] = Dist("fixed", (float(v),))
            elif sec == "shape" and k == "r":
                d = _dist(w, v, positive=True)
                if any(not isinstance(x, int) or x % 2 or not 2 <= x <= 12 for x in d.args) or d.kind not in ("fixed", "choice"):
                    raise ProfileError(f"{w}: r is an even integer in 2..12, or {{ choice = [...] }} of them; got {v!r}")
                sections[sec][k] = d
            elif sec == "center":
                sections[sec][k] = _signed(w, v)
            else:
                sections[sec][k] = _dist(w, v, positive=sec in ("limits", "shape") or k in ("omega", "gust_tau",
                                                                                            "beyond", "amplitude"))
    ini = sections["initial"]
    total = sum(ini[k].args[0] for k in ("inside", "outside", "boundary"))
    if not math.isclose(total, 1.0, abs_tol=1e-9):
        raise ProfileError(f"{where}: initial.inside + outside + boundary must be 1, got {total:g}")
    return Envelope(data["name"], data["description"], float(dur.args[0]), float(share),
                    _dist(f"{where}: profile", data["profile"], numeric=False, choices=PROFILES),
                    _dist(f"{where}: noise", data["noise"]),
                    _yaw(f"{where}: yaw", data.get("yaw", "atan2")),
                    sections, where, text)


def _yaw(where: str, v) -> Dist:
    d = _dist(where, v, numeric=False)
    for x in d.args:
        if x != "atan2" and (not isinstance(x, (int, float)) or isinstance(x, bool) or not math.isfinite(x)):
            raise ProfileError(f"{where}: \"atan2\" or a finite angle (rad), got {x!r}")
    return d


def _signed(where: str, v) -> Dist:
    """A distribution over any finite numbers (NED altitudes are negative)."""
    if isinstance(v, dict) and set(v) == {"uniform"} and isinstance(v["uniform"], list) and len(v["uniform"]) == 2 \
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v["uniform"]):
        lo, hi = v["uniform"]
        if lo > hi:
            raise ProfileError(f"{where}.uniform: low {lo} > high {hi}")
        return Dist("uniform", (float(lo), float(hi)))
    if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
        return Dist("fixed", (float(v),))
    raise ProfileError(f"{where}: expected a number or {{ uniform = [a, b] }}, got {v!r}")


def builtin_envelopes() -> list[str]:
    return builtins(BUILTIN_DIR)


def load_envelope(name_or_path: str = "default") -> Envelope:
    """A built-in envelope by name, or a TOML file; ProfileError names the file and the key."""
    data, where = read_toml(BUILTIN_DIR, "envelope", name_or_path)
    from pathlib import Path
    text = Path(name_or_path).read_text() if Path(name_or_path).is_file() else ""
    return parse_envelope(data, where, text)


def flight_rng(campaign_seed: int, index: int) -> np.random.Generator:
    """The generator of one flight: depends on (campaign seed, index) only (NumPy SeedSequence)."""
    return np.random.default_rng([int(campaign_seed), int(index)])


def draw(env: Envelope, campaign_seed: int, index: int) -> tuple[Scenario, dict]:
    """(scenario, drawn parameters) of flight ``index`` of the campaign seeded ``campaign_seed``."""
    rng = flight_rng(campaign_seed, index)
    seed = int(rng.integers(1, 2**31 - 1))      # the scenario's own seed: noise and gusts
    name = f"flight-{index:05d}"
    if rng.uniform() < env.paper_share:
        which = PAPER_EXPERIMENTS[int(rng.integers(len(PAPER_EXPERIMENTS)))]
        scn = replace(load_scenario(which), name=name, seed=seed, path="",
                      description=f"the paper's {which} experiment, re-seeded (campaign seed {campaign_seed}, flight {index})")
        return scn, {"paper": which, "profile": scn.profile, "noise": scn.noise, "start": _start_kind(scn)}
    S = env.sections
    p: dict = {"paper": ""}
    p["profile"] = env.profile.sample(rng)
    prof = load_profile(p["profile"])
    p["noise"] = env.noise.sample(rng)
    present = {k: rng.uniform() < S["barriers"][k].args[0] if k in S["barriers"] else False for k in KINDS}
    if present["altitude_combined"]:
        present["altitude_position"] = present["altitude_velocity"] = False
    if not any(present.values()):
        present["lateral_position"] = True      # a flight with no barrier would judge nothing
    lim = S["limits"]
    barriers = []
    centre = {"lateral": tuple(S["center"]["lateral"].sample(rng) for _ in range(2))}
    alt_lim = lim["altitude_position"].sample(rng)
    z_c = S["center"]["altitude"].sample(rng)
    z_c = min(z_c, -(alt_lim + GROUND_CLEARANCE))   # NED: the floor z_c + p stays above the ground
    for k in KINDS:
        p[f"has_{k}"] = bool(present[k])
        if not present[k]:
            continue
        if k == "altitude_position":
            c, l = (z_c,), (alt_lim,)
        elif k == "altitude_velocity":
            c, l = (0.0,), (lim["altitude_velocity"].sample(rng),)
        elif k == "altitude_combined":
            c, l = (z_c, 0.0), (alt_lim, lim["altitude_velocity"].sample(rng))
        elif k == "lateral_position":
            c, l = centre["lateral"], tuple(lim["lateral_position"].sample(rng) for _ in range(2))
        elif k == "lateral_velocity":
            c, l = (0.0, 0.0), tuple(lim["lateral_velocity"].sample(rng) for _ in range(2))
        else:
            c, l = (0.0,), (lim["tilt"].sample(rng),)
        r = 4 if k == "tilt" else int(S["shape"]["r"].sample(rng))
        scale = S["shape"]["pole_scale"].sample(rng)
        poles = tuple(scale * x for x in getattr(prof.poles, k))
        barriers.append(BarrierConfig(k, tuple(float(x) for x in c), tuple(float(x) for x in l), r, poles))
        for i, (ci, li) in enumerate(zip(c, l)):
            p[f"center_{k}_{i + 1}"], p[f"limit_{k}_{i + 1}"] = float(ci), float(li)
        if k != "tilt":
            p[f"r_{k}"] = r
        p[f"pole_scale_{k}"] = scale
    by_kind = {b.kind: b for b in barriers}

    # Reference (paper §V): about the position sets' centres, amplitudes relative to their limits.
    pos = by_kind.get("lateral_position")
    alt = by_kind.get("altitude_position") or by_kind.get("altitude_combined")
    base = (pos.limit[0] if pos else 2.0, pos.limit[1] if pos else 2.0, alt.limit[0] if alt else 1.0)
    ratio = tuple(S["reference"]["amplitude"].sample(rng) for _ in range(3))
    amp = tuple(a * b for a, b in zip(ratio, base))
    omega = tuple(S["reference"]["omega"].sample(rng) for _ in range(3))
    z_off = alt.center[0] if alt else -(amp[2] + GROUND_CLEARANCE + 1.0)
    offset = (pos.center[0] if pos else 0.0, pos.center[1] if pos else 0.0, z_off)
    yaw = env.yaw.sample(rng)
    for i, a in enumerate("xyz"):
        p[f"amp_ratio_{a}"], p[f"omega_{a}"] = ratio[i], omega[i]
    p["yaw"] = str(yaw)

    # Initial state: inside, outside one barrier, or on a position limit moving outward.
    ini = S["initial"]
    u = rng.uniform()
    start = "inside" if u < ini["inside"].args[0] else "outside" if u < 1 - ini["boundary"].args[0] else "boundary"
    position = list(offset)
    velocity = [0.0, 0.0, 0.0]
    if pos:
        position[0] = pos.center[0] + 0.6 * pos.limit[0] * rng.uniform(-1, 1)
        position[1] = pos.center[1] + 0.6 * pos.limit[1] * rng.uniform(-1, 1)
    if alt:
        position[2] = alt.center[0] + 0.6 * alt.limit[0] * rng.uniform(-1, 1)
    lv, av = by_kind.get("lateral_velocity"), by_kind.get("altitude_velocity")
    vlim = (lv.limit[0] if lv else 0.5, lv.limit[1] if lv else 0.5, av.limit[0] if av else 0.3)
    velocity = [0.5 * v * rng.uniform(-1, 1) for v in vlim]
    p["start_barrier"] = ""
    if start == "outside":
        cands = [b for b in barriers if b.kind not in ("tilt", "altitude_combined")]
        b = cands[int(rng.integers(len(cands)))] if cands else None
        k = float(ini["beyond"].sample(rng))
        sign = 1.0 if rng.uniform() < 0.5 else -1.0
        if b is None:
            start = "inside"
        elif b.kind == "lateral_position":
            position[0] = b.center[0] + sign * k * b.limit[0]
        elif b.kind == "altitude_position":
            position[2] = b.center[0] - k * b.limit[0]      # above the set (outside downward could be the ground)
        elif b.kind == "lateral_velocity":
            velocity[0] = sign * k * b.limit[0]
        else:
            velocity[2] = sign * k * b.limit[0]
        if b is not None:
            p["start_barrier"], p["beyond"] = b.kind, k
    elif start == "boundary":
        cands = [b for b in barriers if b.kind in POSITION_KINDS]
        if not cands:
            start = "inside"
        else:
            b = cands[int(rng.integers(len(cands)))]
            v_out = float(ini["speed_out"].sample(rng))
            sign = 1.0 if rng.uniform() < 0.5 else -1.0
            if b.kind == "lateral_position":
                position[0] = b.center[0] + sign * b.limit[0]
                position[1] = b.center[1]
                velocity[0] = sign * v_out
            else:
                position[2] = b.center[0] - b.limit[0]       # on the ceiling, climbing (−z)
                velocity[2] = -v_out
            p["start_barrier"], p["speed_out"] = b.kind, v_out
    p["start"] = start

    # Wind: a constant horizontal force relative to the weight, and gusts.
    weight = prof.frame.mass * prof.frame.gravity
    W = S["wind"]
    f_ratio, g_ratio = W["force"].sample(rng), W["gust"].sample(rng)
    direction = rng.uniform(0, 2 * math.pi)
    wind = Wind((f_ratio * weight * math.cos(direction), f_ratio * weight * math.sin(direction), 0.0),
                g_ratio * weight, W["gust_tau"].sample(rng))
    p.update(wind_ratio=f_ratio, wind_dir=direction, gust_ratio=g_ratio, gust_tau=wind.gust_tau)

    scn = Scenario(name, f"drawn from envelope {env.name!r} (campaign seed {campaign_seed}, flight {index})",
                   p["profile"], env.duration, seed, float(p["noise"]),
                   Initial(tuple(position), tuple(velocity)), Reference(amp, omega, offset, yaw),
                   tuple(barriers), (), wind)
    return scn, p


def _start_kind(scn: Scenario) -> str:
    from .metrics import rect_h
    ini = scn.initial
    states = {"altitude_position": (ini.position[2],), "altitude_velocity": (ini.velocity[2],),
              "lateral_position": ini.position[:2], "lateral_velocity": ini.velocity[:2]}
    out = any(rect_h(states[b.kind], b.center, b.limit, b.r) < 0 for b in scn.barriers if b.kind in states)
    return "outside" if out else "inside"


def parameter_columns(params: dict) -> dict:
    """The drawn parameters as table columns (prefixed ``p_``)."""
    return {f"p_{k}": v for k, v in params.items()}
