"""The compiled core (issue 14): ``companion._native``, built from ``companion/native`` (Rust, PyO3, abi3) by the
set-up (setuptools-rust, ``optional``: without a Rust toolchain the install still succeeds and says so).

The Python modules of :mod:`companion.law` stay the reference: ``certify`` here has the signature and the result of
:func:`companion.law.safety_filter.certify`, and tests/test_native_core.py holds the two equal to 1e-9 on recorded
flights and random states.  Which one a process runs is its ``--core`` (``auto``: native when built).

Everything that depends only on the configuration (the barriers enforced, their poles and priorities, the mixer's
inverse, the braking accelerations) is handed to Rust once per configuration version (a ``NativePlan``); a step
passes only the state, the nominal and the margins.
"""
from __future__ import annotations

import os
import time

from mavlink_msgs.messages import MAX_BODY_RATE

from .actuation import mixer_inverse
from .backup import brake_rates, native_params, params_for
from .bridge import RATE_LOOP_HZ
from .config import ALTITUDE_KINDS, LATERAL_KINDS, PRIORITY
from .nominal import RateCommand
from . import safety_filter
from .safety_filter import BarrierReport, FilterRecord
from .safety_filter import certify as reference

try:
    from companion import _native
    WHY_NOT = ""
except ImportError as exc:            # not built: no Rust toolchain at set-up, or a build error it reported
    _native = None
    WHY_NOT = f"companion._native is not built ({exc}); run ./scripts/setup with a Rust toolchain (cargo) on PATH"

CORES = ("auto", "python", "native")


def available() -> bool:
    return _native is not None


def default_core() -> str:
    """The core this process runs unless told otherwise: QS_CORE (the CLI's --core sets it, so the processes a
    command starts run the same core), else auto."""
    return os.environ.get("QS_CORE") or "auto"


def select(core: str | None = None):
    """The ``certify`` function of a core: ``python`` (the reference), ``native`` (compiled; an error saying why
    when it is not built) or ``auto`` (native when built)."""
    core = core or default_core()
    if core not in CORES:
        raise ValueError(f"core must be one of {', '.join(CORES)}, got {core!r}")
    if core == "python" or (core == "auto" and _native is None):
        return reference
    if _native is None:
        raise RuntimeError(f"--core native: {WHY_NOT}")
    return certify


def kalman_native(core: str | None = None) -> bool:
    """Whether an estimator on this core is the compiled one (estimator.NativeStateEstimator)."""
    return select(core) is certify


def name_of(fn) -> str:
    """'native' or 'python': which core a certify function is (for banners and the bench)."""
    return "native" if fn is certify else "python"


def _plan(barriers, profile, model):
    key = (barriers.version, barriers.auto_velocity, id(profile), model, safety_filter.RATE_POLE)
    cached = getattr(barriers, "_native_plan", None)
    if cached is not None and cached[0] == key:
        return cached[1], cached[2]
    active = barriers.active(ALTITUDE_KINDS) + barriers.active(LATERAL_KINDS)
    # (tilt has no exponent: its r, a parameter like any other, is not read by the law)
    rows = [(b.cfg.kind, tuple(b.cfg.center), tuple(b.cfg.limit), 2 if b.cfg.kind == "tilt" else int(b.cfg.r),
             tuple(b.poles),
             PRIORITY[b.cfg.kind], b.cfg.kind in ALTITUDE_KINDS) for b in active]
    ac = profile.actuator
    if ac.model == "ideal":
        actuator = ("ideal", tuple(ac.torque_max))
    else:
        actuator = ("rotors", mixer_inverse(profile), ac.rotor_thrust_max, tuple(sorted(profile.mixer()[3])))
    a_xy, a_z = barriers.accelerations()
    kinds = tuple(b.cfg.kind for b in active)
    try:
        plan = _native.NativePlan(rows, ac.thrust_max, actuator, tuple(profile.rate_gain), model.mass, model.gravity,
                                  tuple(model.inertia), barriers.rate_limit(), safety_filter.RATE_POLE,
                                  PRIORITY["tilt"], a_xy, a_z, MAX_BODY_RATE, RATE_LOOP_HZ)
    except (ValueError, OverflowError, TypeError):
        # A configuration the compiled types cannot hold (the reference validates every configuration it
        # accepts, so this is a gap in the port, not a bad configuration): the reference answers for it.
        plan = None
    barriers._native_plan = (key, plan, kinds)
    return plan, kinds


def certify(state, nominal, barriers, profile, model, backend: str = "exact", margins: dict | None = None,
            hold: float = 0.0, backup: bool = True):
    """:func:`companion.law.safety_filter.certify`, compiled (``backend`` other than "exact": the reference)."""
    t0 = time.perf_counter()
    plan, kinds = _plan(barriers, profile, model) if backend == "exact" else (None, ())
    if plan is None:
        return reference(state, nominal, barriers, profile, model, backend, margins, hold, backup)
    m = margins or {}
    out = plan.certify(state.t, state.pos, state.vel, state.R, state.omega, state.dist,
                       (nominal.F, nominal.p, nominal.q, nominal.r), [m.get(k) for k in kinds],
                       m.get("disturbance"), m.get("omega"), (m.get("disturbance_walk") or (None,))[0], hold)
    safe, nom, inputs, s_f, s_m, intervened, reports, overshoot = out
    rec = FilterRecord(state.t, nom, inputs,
                       tuple(BarrierReport(k, h, mg, act, rel, tuple(ch)) for k, (h, mg, act, rel, ch)
                             in zip(kinds, reports)),
                       s_f, s_m, intervened, time.perf_counter() - t0,
                       tuple((kinds[j], v) for j, v in overshoot))
    if backup and kinds:
        cfgs = [(c.kind, c.center, c.limit, 2 if c.kind == "tilt" else int(c.r))
                for c in (safety_filter._tightened(b, m) for b in barriers.active(ALTITUDE_KINDS)
                          + barriers.active(LATERAL_KINDS))]
        cmd, braked = _native.backup_check(state.pos, state.vel, state.R, state.omega, state.dist, state.dist_std,
                                           safe, hold, cfgs, *_backup_params(barriers))
        if braked or rec.infeasible:
            brake = cmd if braked else brake_rates(state.R, state.vel, state.dist, params_for(barriers))
            return safety_filter.flown_brake(certify, brake, braked, RateCommand(*safe), rec, state, barriers,
                                             profile, model, backend, margins, hold, t0)
    return RateCommand(*safe), rec


def _backup_params(barriers) -> tuple:
    bp = params_for(barriers)
    cached = getattr(barriers, "_backup_native", None)
    if cached is None or cached[0] is not bp:
        cached = barriers._backup_native = (bp, native_params(bp))
    return cached[1]
