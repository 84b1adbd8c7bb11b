"""The backup check (companion/law/backup.py; issue 12): its compiled port decides as the reference does, its brake
brakes, it brakes exactly where braking later would be too late, and in closed loop it holds campaign draws the
paper's two QPs alone lose (and, without it, those draws are lost: the check can fail)."""
from __future__ import annotations

import math
import random
import shutil
import tomllib

import pytest

from companion.law import backup, native
from companion.law.backup import BackupParams, backup_check, brake_rates, native_params, rollout
from companion.law.config import BarrierSet
from companion.law.safety_filter import _tightened
from companion.law.state import VehicleState
from companion.tools import sim
from companion.tools.metrics import barrier_figures
from mavlink_msgs.attitude import euler_to_rotmat
from mavlink_msgs.profile import load_profile
from mavlink_msgs.scenario import BarrierConfig, load_scenario, parse_scenario

PROFILES = ("paper", "px4-sih-quadx")


def _cfgs(rng):
    """A random barrier set as the check sees it (tightened configurations), every kind possible."""
    out = []
    if rng.random() < 0.7:
        out.append(BarrierConfig("lateral_position", (rng.uniform(-1, 1), rng.uniform(-1, 1)),
                                 (rng.uniform(0.5, 3), rng.uniform(0.5, 3)), rng.choice([2, 4, 6, 8])))
    if rng.random() < 0.6:
        out.append(BarrierConfig("lateral_velocity", (0.0, 0.0), (rng.uniform(0.3, 2), rng.uniform(0.3, 2)),
                                 rng.choice([2, 4, 6, 8])))
    if rng.random() < 0.5:
        out.append(BarrierConfig("altitude_position", (-3.0,), (rng.uniform(0.5, 2.5),), rng.choice([2, 4])))
    if rng.random() < 0.4:
        out.append(BarrierConfig("altitude_velocity", (0.0,), (rng.uniform(0.3, 1.5),), 2))
    if rng.random() < 0.2:
        out.append(BarrierConfig("altitude_combined", (-3.0, 0.0), (1.5, 0.8), 4))
    if rng.random() < 0.6 or not out:
        out.append(BarrierConfig("tilt", (0.0,), (rng.uniform(0.3, 0.8),), 2))
    return out


def _state(rng):
    R = euler_to_rotmat(rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), rng.uniform(-math.pi, math.pi))
    return VehicleState(0.0, (rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-5, -1)),
                        tuple(rng.uniform(-2.5, 2.5) for _ in range(3)), R, tuple(rng.uniform(-4, 4) for _ in range(3)),
                        tuple(rng.uniform(-2, 2) for _ in range(3)), tuple(rng.uniform(0, 0.5) for _ in range(3)))


@pytest.mark.skipif(not native.available(), reason="the native core is not built")
@pytest.mark.parametrize("profile_name", PROFILES)
def test_the_compiled_check_decides_as_the_reference_does(profile_name):
    """120 random states, barrier sets and commands: the same command to 1e-12 and the same decision, and both
    decisions occur (so equality is not only of the pass-through)."""
    from companion import _native
    profile = load_profile(profile_name)
    rng = random.Random(5)
    braked = 0
    for _ in range(120):
        cfgs = _cfgs(rng)
        bp = BackupParams.from_profile(profile, rng.uniform(0.3, 0.8))
        st = _state(rng)
        cmd = (rng.uniform(0, profile.actuator.thrust_max), *(rng.uniform(-3, 3) for _ in range(3)))
        hold = rng.choice([0.0, 0.004, 0.01, 0.02])
        py = backup_check(st, cmd, hold, cfgs, bp)
        rs = _native.backup_check(st.pos, st.vel, st.R, st.omega, st.dist, st.dist_std, cmd, hold,
                                  [(c.kind, c.center, c.limit, c.r) for c in cfgs], *native_params(bp))
        assert py[1] == rs[1], (cfgs, st, cmd)
        assert all(abs(a - b) <= 1e-12 * (1 + abs(a)) for a, b in zip(py[0], rs[0])), (py, rs)
        braked += py[1]
    assert 12 < braked < 108, braked


@pytest.mark.parametrize("profile_name", PROFILES)
def test_the_brake_stops_the_vehicle_within_its_tilt(profile_name):
    """Rolled out on the model from 3 m/s sideways and 1 m/s down, the brake stops it (speed < 0.05 m/s) within
    the horizon, never tilting past the tilt it may use by more than its attitude transient (the model's own
    physics, not the check: v(t) and R(t) are integrated here)."""
    profile = load_profile(profile_name)
    bp = BackupParams.from_profile(profile, 0.6)
    pos, vel, R, om = (0.0, 0.0, -3.0), (3.0, -1.0, 1.0), euler_to_rotmat(0, 0, 0), (0.0, 0.0, 0.0)
    worst_tilt, t = 0.0, 0.0
    while t < backup.HORIZON:
        F, p, q, r = brake_rates(R, vel, (0.0, 0.0, 0.0), bp)
        pos, vel, R, om = backup._step(pos, vel, R, om, F, (p, q, r), (0.0, 0.0, 0.0), bp, backup.STEP)
        worst_tilt = max(worst_tilt, math.acos(max(-1.0, min(1.0, R[2][2]))))
        t += backup.STEP
    assert math.sqrt(sum(v * v for v in vel)) < 0.05, vel
    assert worst_tilt <= 0.6 + 0.05, worst_tilt


def test_it_brakes_exactly_where_braking_later_is_too_late():
    """At the centre at rest the pilot's command passes untouched; 0.3 m inside a ±2 m box moving outward at
    2.5 m/s, braking after one more period cannot stop inside: the brake (its command is the brake's), and the
    rollout from there says how far out it goes — the set the vehicle cannot keep is not claimed kept."""
    profile = load_profile("paper")
    bp = BackupParams.from_profile(profile, 0.6)
    box = [BarrierConfig("lateral_position", (0.0, 0.0), (2.0, 2.0), 4), BarrierConfig("tilt", (0.0,), (0.6,), 2)]
    level = euler_to_rotmat(0, 0, 0)
    hover = (profile.frame.mass * profile.frame.gravity, 0.0, 0.0, 0.0)
    still = VehicleState(0.0, (0.0, 0.0, -3.0), (0.0, 0.0, 0.0), level, (0.0, 0.0, 0.0))
    cmd = (hover[0], 0.4, -0.3, 0.2)
    assert backup_check(still, cmd, 0.004, box, bp) == (cmd, False)
    fast = VehicleState(0.0, (1.7, 0.0, -3.0), (2.5, 0.0, 0.0), level, (0.0, 0.0, 0.0))
    got, braked = backup_check(fast, hover, 0.004, box, bp)
    assert braked and got == brake_rates(level, fast.vel, fast.dist, bp)
    assert got[2] > 0.0                       # pitching nose up (q > 0, FRD): the thrust leans back, against +x
    assert min(rollout(fast, got, 0.004, box, bp, (0.0, 0.0, 0.0))) < 0.0
    # 1 m/s from the same place stops in time: the pilot's hover passes
    slow = VehicleState(0.0, (1.0, 0.0, -3.0), (1.0, 0.0, 0.0), level, (0.0, 0.0, 0.0))
    assert backup_check(slow, hover, 0.004, box, bp) == (hover, False)


def test_an_estimated_disturbance_toward_the_limit_makes_it_brake_sooner():
    """The same states pass with the disturbance known exactly and brake once the estimate's 2σ toward the limit
    could take them out: the check is robust to what the estimate does not know."""
    profile = load_profile("paper")
    bp = BackupParams.from_profile(profile, 0.6)
    box = [BarrierConfig("lateral_velocity", (0.0, 0.0), (1.0, 1.0), 4)]
    level = euler_to_rotmat(0, 0, 0)
    hover = (profile.frame.mass * profile.frame.gravity, 0.0, 0.0, 0.0)

    def at(v, std):
        return VehicleState(0.0, (0.0, 0.0, -3.0), (v, 0.0, 0.0), level, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), std)
    # calm: 0.99 m/s against the 1 m/s limit still stops inside; with σ_d = 1 m/s² it brakes from 0.9 m/s on
    assert not any(backup_check(at(v, (0.0, 0.0, 0.0)), hover, 0.004, box, bp)[1] for v in (0.8, 0.9, 0.99))
    unsure = [backup_check(at(v, (1.0, 1.0, 1.0)), hover, 0.004, box, bp)[1] for v in (0.8, 0.9, 0.99)]
    assert unsure == [False, True, True], unsure


# Two draws of the default envelope (campaign seed 1, flights 4 and 139: rotors, lateral position r 8 + tilt, wind
# 21 %; the paper's frame, lateral velocity r 6 + altitude + tilt) that the two QPs alone lose after infeasible steps
# deep inside their sets: written out, so that the test does not depend on the envelope's draws.
DRAWS = {
    "flight-4": """
name = "flight-00004"
description = "drawn from envelope 'default' (campaign seed 1, flight 4)"
profile = "px4-sih-quadx"
duration = 10.0
seed = 1295943086
noise = 1.3835396963295976

[initial]
position = [-1.3941752009081947, -1.297608144075546, -3.5114498663059996]
velocity = [0.1698608035503793, -0.19426087167001277, 0.10724452075775529]
attitude = [0.0, 0.0, 0.0]
rates = [0.0, 0.0, 0.0]

[reference]
amplitude = [1.0741106624466001, 1.041026724338148, 1.5114498663059996]
omega = [1.0390422859926194, 0.6536452995044137, 0.8043545547734207]
offset = [-1.723681911318009, -1.2829361865036928, -3.5114498663059996]
yaw = "atan2"

[wind]
force = [0.7039786979640862, 1.9238888455494572, 0.0]
gust = 0.3981454694718494
gust_tau = 0.7570720396543478

[[barrier]]
kind = "lateral_position"
center = [-1.723681911318009, -1.2829361865036928]
limit = [0.56143733816464, 0.8917963257928065]
r = 8
enabled = true
poles = [3.218847401341657, 3.218847401341657, 3.218847401341657, 3.218847401341657]

[[barrier]]
kind = "tilt"
center = [0.0]
limit = [0.7149270939940957]
r = 4
enabled = true
poles = [10.990482090189762, 10.990482090189762]
""",
    "flight-139": """
name = "flight-00139"
description = "drawn from envelope 'default' (campaign seed 1, flight 139)"
profile = "paper"
duration = 10.0
seed = 99789402
noise = 0.7467821823475566

[initial]
position = [0.0, 0.0, -2.7744288044818535]
velocity = [0.23293299800484132, -0.9038101629289144, -0.11000673180779041]
attitude = [0.0, 0.0, 0.0]
rates = [0.0, 0.0, 0.0]

[reference]
amplitude = [3.5792376351232322, 5.375791029361279, 6.16117524173466]
omega = [1.0594243664488978, 0.639149826581428, 0.26989146905325256]
offset = [0.0, 0.0, -3.964204611282011]
yaw = 0.0

[wind]
force = [-0.2534246246519349, -0.6150764354702595, 0.0]
gust = 0.025561849276948212
gust_tau = 2.3851697023072718

[[barrier]]
kind = "altitude_position"
center = [-3.964204611282011]
limit = [2.964204611282011]
r = 2
enabled = true
poles = [3.963027755848117, 3.963027755848117]

[[barrier]]
kind = "lateral_velocity"
center = [0.0, 0.0]
limit = [0.8007191991124072, 2.6838622986419773]
r = 6
enabled = true
poles = [14.345697551452346, 14.345697551452346, 14.345697551452346]

[[barrier]]
kind = "tilt"
center = [0.0]
limit = [0.7858157903082947]
r = 4
enabled = true
poles = [7.340139622929293, 7.340139622929293]
""",
}


def _draw(name):
    return parse_scenario(tomllib.loads(DRAWS[name]), name)


@pytest.mark.skipif(not native.available(), reason="the native core is not built")
def test_a_draw_the_two_qps_lose_is_held_with_the_backup():
    for name in DRAWS:
        scn = _draw(name)
        profile = load_profile(scn.profile)
        figs = {}
        for on in (True, False):
            res = sim.run(scn, profile=profile, backup=on, keep_records=True)
            figs[on] = ({f.kind: f.excess for f in barrier_figures(scn, profile, res.columns)},
                        sum(r.braked for r in res.records))
        print(f"\n{name}: with the backup {figs[True]}, without {figs[False]}")
        assert figs[True][1] > 0 and figs[False][1] == 0
        assert all(e <= 0.005 for k, e in figs[True][0].items() if k != "tilt"), figs[True]
        assert figs[True][0].get("tilt", -1) <= 0.01
        assert max(figs[False][0].values()) > 0.01, figs[False]     # without it, lost (twice the tolerance)
