"""The plant's physics steps compiled (issue 14): ``plant._native``, built from ``plant/native`` (Rust, PyO3) by
the set-up like the companion's core, optional in the same way.  :class:`plant.vehicle.Vehicle` takes this path
for a whole tick when it applies and its own Python step otherwise; tests/test_native_plant.py flies both and
holds the truth equal.

The compiled path applies (decided per call, since the autopilot's law only changes between ticks) when the
autopilot is the stock :class:`plant.autopilot.Autopilot` and the actuator a stock ideal or rotor model, and its
law (``Autopilot._law``) is one of: ``rates`` or ``attitude`` with a fixed thrust (the offboard setpoints: what the
companion sends; always on PX4, ArduCopter's "newtons" thrust), ``position`` (a position target: the position
controller runs in Python once per tick and the compiled attitude step flies its attitude and thrust over the tick;
its first step after a change runs in Python, which computes them), ``off`` (disarmed) or ``hold`` (the level hover
hold, whose yaw capture at its first step is written back).  Everything else — PX4's brake and land failsafes,
ArduCopter's levelclimb, poshold and its boost and climb thrust — runs the Python step.  The wind is drawn once
per telemetry tick in Python and held over the tick, so its force is passed in: the draws stay Python's.
"""
from __future__ import annotations

import os

from . import actuators, dynamics
from . import autopilot as _autopilot

try:
    from plant import _native
    WHY_NOT = ""
except ImportError as exc:            # not built: the Python step everywhere
    _native = None
    WHY_NOT = f"plant._native is not built ({exc})"


def wanted() -> bool:
    """QS_PLANT_CORE=python turns the compiled physics off (the reference); anything else: on when built."""
    return _native is not None and os.environ.get("QS_PLANT_CORE", "auto") != "python"


def native_plant(v):
    """The compiled physics for vehicle ``v`` (its constants), or None where it cannot be used."""
    if not wanted():
        return None
    ap, act = v.autopilot, v.actuator
    if type(ap).demand is not _autopilot.Autopilot.demand:
        return None                          # a custom autopilot: its demand is what it says
    if type(act) is actuators.IdealModel and type(act).apply is actuators.IdealModel.apply:
        spec = ("ideal", act.thrust_max, act.torque_max)
    elif (type(act) is actuators.RotorModel and type(act).apply is actuators.RotorModel.apply
          and type(act).rotor_thrusts is actuators.RotorModel.rotor_thrusts):
        spec = ("rotors", act.A, act._inv, act.fmax)
    else:
        return None
    return _native.Plant(v.h, v._k, spec, tuple(ap.inertia), tuple(ap.rate_gain), ap.attitude_gain, ap.mass,
                         ap.gravity, _autopilot.HOLD_VZ_GAIN, _autopilot.HOLD_MIN_R33, dynamics.State)


def run(nat, v, n: int, fext):
    """n physics steps of vehicle ``v`` natively if its autopilot's law allows it: (state, F, tau, done, finite),
    or None (nothing done) if not.  ``done < n`` only where the Python step would raise on the next one."""
    ap = v.autopilot
    law = ap._law
    if law == "rates":
        if not ap._fixed_thrust:
            return None
        return nat.rates(v.state, n, ap.thrust_n, ap._rates_cmd, fext)
    if law == "attitude":
        if not ap._fixed_thrust:
            return None
        return nat.attitude(v.state, n, ap.thrust_n, ap._q_target, ap._rates_cmd, fext)
    if law == "position":
        if ap._pc_stale:
            return None                      # the controller's output is computed by the Python step first
        return nat.attitude(v.state, n, ap._pc_thrust, ap._q_target, ap._rates_cmd, fext)
    if law == "hold":
        s, F, tau, done, finite, ap.hold_yaw = nat.hold(v.state, n, ap.hold_yaw, fext)
        return s, F, tau, done, finite
    if law == "off":
        return nat.off(v.state, n, fext)
    return None
