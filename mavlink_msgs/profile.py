"""Vehicle profiles: the physical description every process shares (design.md §6).

A profile is a TOML file.  ``--profile paper`` names a built-in one (``mavlink_msgs/profiles/``);
any other value is a path.  Loading is strict, like cbfpy's ``CBFConfig``: an unknown key, a
missing key, a wrong type or a physically meaningless value is a clear error at start-up, never a
surprise in flight.  Sections:

* ``[frame]``        mass, gravity, arm length, principal inertia, kf, kw (paper Table I)
* ``[actuator]``     ``model = "ideal"`` (total thrust and torques bounded independently, as the
                     paper's QPs assume) or ``"rotors"`` (per-rotor 0..rotor_thrust_max through an
                     X mixer, so thrust and torques saturate together as a real frame does)
* ``[thrust_curve]`` how MAVLink's normalised ``thrust`` 0..1 maps to newtons
* ``[rate_loop]``    the autopilot's body-rate loop ``τ = I·Kω·(Ω_cmd − Ω) + Ω × IΩ``
* ``[attitude_loop]`` P gain from attitude error to body rate, for quaternion targets
* ``[noise]``        1-σ telemetry noise per channel
* ``[control]``      the nominal cascade's gains (paper §III-B), used by the ``fly`` pilot
* ``[poles]``        default ECBF poles per barrier kind (paper Def. 2)
* ``[rate_limits]``  optional: first-order rate-loop time constant for autopilots (issue 7)
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, fields
from importlib import resources
from pathlib import Path

BUILTIN_DIR = "profiles"
POLE_MAX = 100.0      # 1/s: an ECBF pole beyond the autopilot's rate-loop bandwidth cannot be followed


class ProfileError(ValueError):
    """A profile (or scenario) file that cannot be used; the message says where and why."""


def _vec(name: str, v, n: int, *, positive: bool = False, nonneg: bool = False) -> tuple[float, ...]:
    if not isinstance(v, list) or len(v) != n or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
        raise ProfileError(f"{name}: expected a list of {n} numbers, got {v!r}")
    out = tuple(float(x) for x in v)
    if not all(math.isfinite(x) for x in out):
        raise ProfileError(f"{name}: values must be finite, got {v!r}")
    if positive and not all(x > 0 for x in out):
        raise ProfileError(f"{name}: values must be > 0, got {v!r}")
    if nonneg and not all(x >= 0 for x in out):
        raise ProfileError(f"{name}: values must be >= 0, got {v!r}")
    return out


def _num(name: str, v, *, positive: bool = False, nonneg: bool = False) -> float:
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
        raise ProfileError(f"{name}: expected a finite number, got {v!r}")
    if positive and not v > 0:
        raise ProfileError(f"{name}: must be > 0, got {v!r}")
    if nonneg and not v >= 0:
        raise ProfileError(f"{name}: must be >= 0, got {v!r}")
    return float(v)


def check_keys(where: str, table: dict, required: set[str], optional: set[str] = frozenset()) -> None:
    """Unknown and missing keys are errors (a typo must not silently become a default)."""
    if not isinstance(table, dict):
        raise ProfileError(f"{where}: expected a table, got {table!r}")
    unknown = set(table) - required - set(optional)
    missing = required - set(table)
    if unknown:
        raise ProfileError(f"{where}: unknown key(s) {sorted(unknown)}; allowed: {sorted(required | set(optional))}")
    if missing:
        raise ProfileError(f"{where}: missing key(s) {sorted(missing)}")


@dataclass(frozen=True)
class Frame:
    mass: float
    gravity: float
    arm_length: float
    inertia: tuple[float, float, float]
    kf: float
    kw: float


@dataclass(frozen=True)
class Actuator:
    model: str                                  # "ideal" | "rotors"
    thrust_max: float                           # N, total
    torque_max: tuple[float, float, float]      # N·m, |τ_i| (ideal); derived bound (rotors)
    rotor_thrust_max: float = 0.0               # N per rotor (rotors)
    yaw_moment_ratio: float = 0.0               # τz per N of rotor thrust, m (rotors)


@dataclass(frozen=True)
class ThrustCurve:
    kind: str          # "linear": F = thrust·F_max;  "expo": ArduPilot MOT_THST_EXPO curve
    expo: float = 0.0

    def to_newtons(self, thrust: float, thrust_max: float) -> float:
        t = min(1.0, max(0.0, thrust))
        if self.kind == "linear" or self.expo == 0.0:
            return t * thrust_max
        # ArduPilot AP_MotorsMulticopter::apply_thrust_curve_and_volt_scaling inverse:
        # throttle = ((e-1) + sqrt((1-e)^2 + 4 e F/Fmax)) / (2 e)  <=>  F/Fmax = (1-e) t + e t^2
        e = self.expo
        return ((1 - e) * t + e * t * t) * thrust_max

    def to_normalized(self, force: float, thrust_max: float) -> float:
        f = min(1.0, max(0.0, force / thrust_max))
        if self.kind == "linear" or self.expo == 0.0:
            return f
        e = self.expo
        # ((e-1) + sqrt((1-e)^2 + 4ef)) / (2e), rationalised: no cancellation for small e.
        return 2 * f / ((1 - e) + math.sqrt((1 - e) ** 2 + 4 * e * f))


@dataclass(frozen=True)
class Noise:
    position: float
    velocity: float
    attitude: float
    rates: float

    def scaled(self, k: float) -> "Noise":
        return Noise(self.position * k, self.velocity * k, self.attitude * k, self.rates * k)


@dataclass(frozen=True)
class Control:
    kp: tuple[float, float, float]
    kd: tuple[float, float, float]
    attitude_p: float
    yaw_p: float
    tilt_max: float        # cap on |R13|, |R23| of the nominal's desired attitude


@dataclass(frozen=True)
class Poles:
    altitude_position: tuple[float, ...]
    altitude_velocity: tuple[float, ...]
    altitude_combined: tuple[float, ...]
    lateral_position: tuple[float, ...]
    lateral_velocity: tuple[float, ...]
    tilt: tuple[float, ...]


# Relative degree of each barrier kind (design.md §3 table); the pole lists must match.
RELATIVE_DEGREE = {"altitude_position": 2, "altitude_velocity": 1, "altitude_combined": 1,
                   "lateral_position": 4, "lateral_velocity": 3, "tilt": 2}


@dataclass(frozen=True)
class Profile:
    name: str
    source: str
    frame: Frame
    actuator: Actuator
    thrust_curve: ThrustCurve
    rate_gain: tuple[float, float, float]     # Kω, 1/s
    attitude_gain: float                      # 1/s
    noise: Noise
    control: Control
    poles: Poles
    path: str = ""

    @property
    def hover_thrust(self) -> float:
        """Normalised thrust that holds a level hover."""
        return self.thrust_curve.to_normalized(self.frame.mass * self.frame.gravity, self.actuator.thrust_max)

    def rotor_positions(self) -> tuple[tuple[float, float, float], ...]:
        """X frame, FRD body axes: (x, y, spin) per rotor; spin +1 = reaction torque +z (CCW prop seen from above).

        Order front-right, back-left, front-left, back-right (ArduPilot/PX4 quad-X numbering:
        1 and 2 spin CCW, 3 and 4 CW; a CCW prop's reaction yaws the body clockwise, +z in NED).
        """
        a = self.frame.arm_length / math.sqrt(2.0)
        return ((a, a, 1.0), (-a, -a, 1.0), (a, -a, -1.0), (-a, a, -1.0))

    def mixer(self) -> tuple[tuple[float, ...], ...]:
        """A with [F, τx, τy, τz]ᵀ = A·f for rotor thrusts f (τ = Σ r_i × (0, 0, −f_i) + spin·k·f_i)."""
        k = self.actuator.yaw_moment_ratio
        pos = self.rotor_positions()
        return (tuple(1.0 for _ in pos), tuple(-y for _, y, _ in pos), tuple(x for x, _, _ in pos),
                tuple(s * k for _, _, s in pos))


def _parse(data: dict, where: str) -> Profile:
    check_keys(where, data, {"name", "source", "frame", "actuator", "thrust_curve", "rate_loop",
                             "attitude_loop", "noise", "control", "poles"})
    fr = data["frame"]
    check_keys(f"{where} [frame]", fr, {"mass", "gravity", "arm_length", "inertia", "kf", "kw"})
    frame = Frame(_num(f"{where} [frame].mass", fr["mass"], positive=True),
                  _num(f"{where} [frame].gravity", fr["gravity"], positive=True),
                  _num(f"{where} [frame].arm_length", fr["arm_length"], positive=True),
                  _vec(f"{where} [frame].inertia", fr["inertia"], 3, positive=True),
                  _num(f"{where} [frame].kf", fr["kf"], positive=True), _num(f"{where} [frame].kw", fr["kw"], positive=True))
    ac = data["actuator"]
    model = ac.get("model") if isinstance(ac, dict) else None
    if model == "ideal":
        check_keys(f"{where} [actuator]", ac, {"model", "thrust_max", "torque_max"})
        actuator = Actuator("ideal", _num(f"{where} [actuator].thrust_max", ac["thrust_max"], positive=True),
                            _vec(f"{where} [actuator].torque_max", ac["torque_max"], 3, positive=True))
    elif model == "rotors":
        check_keys(f"{where} [actuator]", ac, {"model", "rotor_thrust_max", "yaw_moment_ratio"})
        fmax = _num(f"{where} [actuator].rotor_thrust_max", ac["rotor_thrust_max"], positive=True)
        k = _num(f"{where} [actuator].yaw_moment_ratio", ac["yaw_moment_ratio"], positive=True)
        a = frame.arm_length / math.sqrt(2.0)
        # Largest torque with the others zero: half the rotors at fmax on one side.
        actuator = Actuator("rotors", 4 * fmax, (2 * a * fmax, 2 * a * fmax, 2 * k * fmax), fmax, k)
    else:
        raise ProfileError(f"{where} [actuator].model: expected 'ideal' or 'rotors', got {model!r}")
    tc = data["thrust_curve"]
    check_keys(f"{where} [thrust_curve]", tc, {"kind"}, {"expo"})
    if tc["kind"] not in ("linear", "expo"):
        raise ProfileError(f"{where} [thrust_curve].kind: expected 'linear' or 'expo', got {tc['kind']!r}")
    expo = _num(f"{where} [thrust_curve].expo", tc.get("expo", 0.0), nonneg=True)
    if expo >= 1.0:
        raise ProfileError(f"{where} [thrust_curve].expo: must be in [0, 1), got {expo}")
    rl = data["rate_loop"]
    check_keys(f"{where} [rate_loop]", rl, {"gain"})
    al = data["attitude_loop"]
    check_keys(f"{where} [attitude_loop]", al, {"gain"})
    nz = data["noise"]
    check_keys(f"{where} [noise]", nz, {"position", "velocity", "attitude", "rates"})
    noise = Noise(*(_num(f"{where} [noise].{k}", nz[k], nonneg=True)
                    for k in ("position", "velocity", "attitude", "rates")))
    ct = data["control"]
    check_keys(f"{where} [control]", ct, {"kp", "kd", "attitude_p", "yaw_p", "tilt_max"})
    tilt_max = _num(f"{where} [control].tilt_max", ct["tilt_max"], positive=True)
    if tilt_max >= 1.0:
        raise ProfileError(f"{where} [control].tilt_max: must be in (0, 1), got {tilt_max}")
    control = Control(_vec(f"{where} [control].kp", ct["kp"], 3, positive=True),
                      _vec(f"{where} [control].kd", ct["kd"], 3, positive=True),
                      _num(f"{where} [control].attitude_p", ct["attitude_p"], positive=True),
                      _num(f"{where} [control].yaw_p", ct["yaw_p"], positive=True), tilt_max)
    pl = data["poles"]
    check_keys(f"{where} [poles]", pl, set(RELATIVE_DEGREE))
    poles = Poles(**{k: _vec(f"{where} [poles].{k}", pl[k], RELATIVE_DEGREE[k], positive=True) for k in RELATIVE_DEGREE})
    for k in RELATIVE_DEGREE:     # the bound scenario barriers' own poles meet (else refused later, naming no file)
        if any(v > POLE_MAX for v in getattr(poles, k)):
            raise ProfileError(f"{where} [poles].{k}: must be in (0, {POLE_MAX:g}] 1/s, got {pl[k]!r}")
    if not isinstance(data["name"], str) or not isinstance(data["source"], str):
        raise ProfileError(f"{where}: name and source must be strings")
    return Profile(data["name"], data["source"], frame, actuator, ThrustCurve(tc["kind"], expo),
                   _vec(f"{where} [rate_loop].gain", rl["gain"], 3, positive=True),
                   _num(f"{where} [attitude_loop].gain", al["gain"], positive=True), noise, control, poles)


def builtins(folder: str) -> list[str]:
    """Names of the built-in TOML files in ``mavlink_msgs/<folder>/``."""
    return sorted(p.name[:-5] for p in resources.files(__package__).joinpath(folder).iterdir()
                  if p.name.endswith(".toml"))


def read_toml(folder: str, what: str, name_or_path: str) -> tuple[dict, str]:
    """(data, where) of a built-in ``<folder>/<name>.toml`` or of a file; ProfileError says what is wrong."""
    names = builtins(folder)
    if name_or_path in names:
        text = resources.files(__package__).joinpath(folder).joinpath(name_or_path + ".toml").read_text()
        where = f"built-in {what} {name_or_path!r}"
    else:
        p = Path(name_or_path)
        if not p.is_file():
            raise ProfileError(f"{what} {name_or_path!r}: not a built-in ({', '.join(names)}) and no such file")
        try:
            text = p.read_text()
        except UnicodeDecodeError as e:
            raise ProfileError(f"{p}: not UTF-8 text: {e}") from None
        where = str(p)
    try:
        return tomllib.loads(text), where
    except tomllib.TOMLDecodeError as e:
        raise ProfileError(f"{where}: not valid TOML: {e}") from None


def builtin_profiles() -> list[str]:
    return builtins(BUILTIN_DIR)


def load_profile(name_or_path: str) -> Profile:
    """A built-in profile by name, or a TOML file by path; ProfileError says what is wrong."""
    data, where = read_toml(BUILTIN_DIR, "profile", name_or_path)
    prof = _parse(data, where)
    return Profile(**{f.name: getattr(prof, f.name) for f in fields(prof) if f.name != "path"}, path=where)
