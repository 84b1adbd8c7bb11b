"""A lateral position barrier alone is not a safe configuration (r = 4 centre lines, design §3):
an open-loop attitude-rate pilot — pitch forward, hold, pitch back, hold, as a naive MAVSDK app
streams — is braked at one edge, then flung back across the centre faster than p·(k0/24)^¼, where
the torque QP is infeasible.  The companion therefore enforces the velocity limit the position
barrier needs (QS_LV_AUTO).  Checked on the plant's truth, in-process, noise-free."""
import math

from companion.law.config import BarrierSet
from companion.law.nominal import RateCommand
from companion.law.native import select

# The law as the companion flies it: the compiled core where built (the backup check's rollouts take ms a step in
# the Python reference; tests/test_backup.py and test_native_core.py hold the two equal).
certify = select()
from companion.tools.sim import _truth_state, make_vehicle
from companion.law.state import Model
from mavlink_msgs.messages import AttitudeTarget
from mavlink_msgs.profile import load_profile
from mavlink_msgs.scenario import BarrierConfig, parse_scenario

PROFILE = load_profile("paper")
MODEL = Model.from_profile(PROFILE)
SCN = parse_scenario({"name": "open-loop", "description": "", "profile": "paper", "duration": 12.0,
                      "initial": {"position": [0, 0, -3]},
                      "reference": {"amplitude": [0, 0, 0], "omega": [0, 0, 0], "offset": [0, 0, -3]}}, "test")
BARRIERS = (BarrierConfig("lateral_position", (0.0, 0.0), (2.0, 2.0)), BarrierConfig("tilt", (0.0,), (0.6,)),
            BarrierConfig("altitude_position", (-3.0,), (2.0,)))


def open_loop_nominal(t: float) -> RateCommand:
    q = -math.radians(20) if t < 1 else math.radians(20) if 3 <= t < 4 else 0.0
    return RateCommand(PROFILE.hover_thrust * PROFILE.actuator.thrust_max, 0.0, q, 0.0)


def fly(auto: bool):
    bs = BarrierSet(PROFILE, BARRIERS)
    assert bs.set_param("QS_LV_AUTO", 1.0 if auto else 0.0) is None
    v = make_vehicle(SCN, PROFILE, noise=0.0, seed=1)
    worst, infeasible = 0.0, 0
    for _ in range(12 * 250):
        safe, rec = certify(_truth_state(v), open_loop_nominal(v.t), bs, PROFILE, MODEL, backup=False)
        infeasible += rec.infeasible
        thrust = safe.F / PROFILE.actuator.thrust_max
        v.autopilot.accept_setpoint(AttitudeTarget.rates_thrust(safe.p, safe.q, safe.r, thrust,
                                                                time_boot_ms=v.time_ms), v.t)
        v.advance_tick()
        worst = max(worst, abs(v.state.x), abs(v.state.y))
    return worst, infeasible


def test_position_barrier_alone_goes_infeasible_under_an_open_loop_pilot():
    worst, infeasible = fly(auto=False)
    assert infeasible > 100 and worst > 2.05


def test_implied_velocity_barrier_keeps_the_open_loop_pilot_inside():
    bs = BarrierSet(PROFILE, BARRIERS)
    lv = [b for b in bs.active() if b.cfg.kind == "lateral_velocity"]
    assert len(lv) == 1 and lv[0].cfg.limit[0] < 2 * (math.prod(bs.get("lateral_position").poles) / 24) ** 0.25
    worst, infeasible = fly(auto=True)
    assert infeasible == 0 and worst <= 2.0 + 0.005
