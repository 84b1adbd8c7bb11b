"""The robust law beyond the paper's four flights (issue 12), in-process on the plant's truth: campaign flights
that used to leave their sets, each flown with the part of the law that fixed it and, where that part can be
switched off, without it — so each check can fail on its own claim.
The features here are the QPs' own: their flights run with the backup check off (``sim.run(backup=False)``); with it,
most of the "without" flights are held by the backup instead (its own tests: tests/test_backup.py)."""
from __future__ import annotations

import math

import pytest

from companion.law.config import DEFAULT_TILT, DESIGN_WIND, BarrierSet
from companion.law.estimator import StateEstimator
from companion.tools import sim
from mavlink_msgs.profile import load_profile
from mavlink_msgs.scenario import BarrierConfig, Initial, Reference, Scenario, Wind

PX4 = load_profile("px4-sih-quadx")
PAPER = load_profile("paper")


def worst(scn: Scenario, res) -> dict[str, float]:
    s = sim.summarize(scn, load_profile(scn.profile), res)
    return {b["kind"]: b["excess"] for b in s["barriers"]}


# Default-envelope campaign flight 8 (seed 1): the reference dives at 7.7 m/s² through a ±2.95 m altitude set
# with poles of 5.1 /s, on px4-sih-quadx (20 N for 1 kg), with wind and gusts.
DIVE = Scenario(
    "dive", "campaign seed 1, flight 8", "px4-sih-quadx", 6.0, 105894130, 1.0,
    Initial((0.0, 0.0, -8.408841714000674), (0.14454, 0.03708, 0.09172)),
    Reference((2.5074, 3.6512, 6.3923), (0.79135, 1.06164, 1.10526), (0.0, 0.0, -6.94868556567252), "atan2"),
    (BarrierConfig("altitude_position", (-6.94868556567252,), (2.955030954943217,), 2, (5.110136478064704,) * 2),),
    wind=Wind((1.3497, 1.0750, 0.0), 0.45503, 1.92902))


def test_braking_budget_lowers_the_pole_and_implies_a_speed_limit():
    bs = BarrierSet(PX4, DIVE.barriers)
    a_xy, a_z = bs.accelerations()
    g = PX4.frame.gravity
    # independent arithmetic: 20 N at 0.6 rad for 1 kg less g, or g, less 25 % of g; laterally g·tan 0.6 less the same
    assert a_z == pytest.approx(min(g, 20.0 * math.cos(DEFAULT_TILT) / 1.0 - g) - DESIGN_WIND * g)
    assert a_xy == pytest.approx(g * math.tan(DEFAULT_TILT) - DESIGN_WIND * g)
    act = {b.cfg.kind: b for b in bs.active()}
    v = math.sqrt(a_z * 2.955030954943217)
    assert act["altitude_velocity"].cfg.limit == pytest.approx((v,))
    assert act["altitude_position"].poles[0] == pytest.approx(a_z / v)
    assert act["altitude_position"].poles[1] == pytest.approx(5.110136478064704)
    notes = bs.adjustments()
    assert any("altitude_velocity" in n and "implied" in n for n in notes)
    assert any(n.startswith("altitude_position: first pole 5.11 -> ") for n in notes)
    assert bs.set_param("QS_LV_AUTO", 0.0) is None            # the implied barriers can be switched off
    assert "altitude_velocity" not in {b.cfg.kind for b in bs.active()}


def test_a_lateral_barrier_without_tilt_gets_the_tilt_its_budget_assumes():
    bs = BarrierSet(PAPER, (BarrierConfig("lateral_velocity", (0.0, 0.0), (1.0, 1.0)),))
    tilt = [b for b in bs.active() if b.cfg.kind == "tilt"]
    assert len(tilt) == 1 and tilt[0].cfg.limit == (DEFAULT_TILT,)
    with_tilt = BarrierSet(PAPER, (BarrierConfig("lateral_velocity", (0.0, 0.0), (1.0, 1.0)),
                                   BarrierConfig("tilt", (0.0,), (0.3,))))
    assert [b.cfg.limit for b in with_tilt.active() if b.cfg.kind == "tilt"] == [(0.3,)]


def test_the_dive_holds_with_the_budget_and_leaves_without_it():
    held = worst(DIVE, sim.run(DIVE, backup=False))
    assert held["altitude_position"] <= 0.005, held
    # the same flight with the configuration as written (no implied speed limit; the pole then stays too)
    bs = BarrierSet(PX4, DIVE.barriers)
    assert bs.set_param("QS_LV_AUTO", 0.0) is None
    unguarded = sim.run(DIVE, barriers=bs, backup=False)
    assert worst(DIVE, unguarded)["altitude_position"] > 0.5


# Campaign flight 37 (seed 1): arducopter-sitl, an altitude set of ±0.73 m, a lateral reference of 5.8 m at
# 1.1 rad/s, wind 9 % of the weight and gusts of 0.43 N (σ) in every axis, also vertical.
GUSTY = Scenario(
    "gusty", "campaign seed 1, flight 37", "arducopter-sitl", 6.0, 296143693, 0.45133931364622604,
    Initial((0.0, 0.0, -4.59289617829598), (0.05548, -0.24844, -0.07002)),
    Reference((5.8358, 4.9432, 1.8377), (1.10633, 0.80050, 0.29367), (0.0, 0.0, -4.3462291525862895), 0.0),
    (BarrierConfig("altitude_position", (-4.3462291525862895,), (0.7336776163896442,), 4, (2.5784555191384104,) * 2),),
    wind=Wind((1.6391, 2.1987, 0.0), 0.4311647529740989, 2.8065250116146943))


def test_gusts_are_followed_and_held_against():
    res = sim.run(GUSTY, backup=False)
    assert worst(GUSTY, res)["altitude_position"] <= 0.005
    assert res.est_sq_err["position"] < 0.01               # m RMS (the paper-tuned filter: 0.06)


def test_the_estimator_switches_to_its_gust_model_in_gusts_only():
    """Fed the plant's noisy telemetry at hover: unknown air starts gusty; calm air shows itself calm within
    2.5 s and keeps the calm model; gusts of 10 % of the weight keep the gust model."""
    from mavlink_msgs.messages import AttitudeTarget
    from plant import dynamics
    from plant.vehicle import Vehicle
    from plant.wind import Wind as PlantWind

    def gusty(gust: float) -> list[bool]:
        """The gust model's state at each 250 Hz tick of a 6 s hover."""
        v = Vehicle(PAPER, dynamics.State(0.0, 0.0, -30.0), physics_hz=1000.0, rate_hz=250.0, seed=3,
                    wind=PlantWind((0.0, 0.0, 0.0), gust, 1.0, seed=4))
        kf = StateEstimator(PAPER)
        thrust = PAPER.hover_thrust
        F = PAPER.thrust_curve.to_newtons(thrust, PAPER.actuator.thrust_max)
        out = []
        for _ in range(1500):
            m = v.sensors.measure(v.state)
            kf.update_position(v.t, m.position, m.velocity)
            kf.update_attitude(v.t, m.euler, m.rates)
            out.append(kf.gusty)
            rates = (-2.0 * m.euler[0], -2.0 * m.euler[1], 0.0)
            v.autopilot.accept_setpoint(AttitudeTarget.rates_thrust(*rates, thrust, time_boot_ms=v.time_ms), v.t)
            kf.command_sent(F, rates)
            v.advance_tick()
        return out
    calm = gusty(0.0)
    assert all(calm[:125])                          # the first 0.5 s: the air is not known yet
    assert sum(calm[625:]) / len(calm[625:]) < 0.05
    gusts = gusty(0.1 * PAPER.frame.mass * PAPER.frame.gravity)
    assert sum(gusts[250:]) / len(gusts[250:]) > 0.8


# Campaign flight 14 (seed 1): px4-sih-quadx, a lateral velocity set of ±1.43 × ±1.96 m/s (r = 4) and tilt,
# wind 3 % of the weight with gusts of 0.28 N (σ, τ 2.9 s), noise ×0.76.  Its velocity innovations stay inside
# the telemetry noise: the NIS never switched the gust model on, d̂ lagged the gust by 0.2 m/s².  Its first 4 s
# (the campaign's 10 s: the same worst excess, with and without).
GUST_QUIET = Scenario(
    "quiet-gust", "campaign seed 1, flight 14", "px4-sih-quadx", 4.0, 1880808240, 0.7582860728183562,
    Initial((0.0, 0.0, -4.012599850205289), (-0.004300465852496002, 0.422771486410676, -0.04068392342289229)),
    Reference((5.5090019160807175, 5.873779557419068, 2.0125998502052895),
              (0.84452862634273, 0.5186821443064075, 0.4772290551220322), (0.0, 0.0, -4.012599850205289), 0.0),
    (BarrierConfig("lateral_velocity", (0.0, 0.0), (1.4253131644325618, 1.962107284598729), 4,
                   (7.66825652830713,) * 3),
     BarrierConfig("tilt", (0.0,), (0.7257960308904438,), 4, (10.952879183644411,) * 2)),
    wind=Wind((-0.2085147849956802, 0.1775583966387979, 0.0), 0.2756424580676788, 2.9295106908218638))


def test_a_gust_the_innovations_miss_is_seen_in_the_disturbance_estimate(monkeypatch):
    """The calm model's d̂ moving by more than GUST_MOVE (0.5 s averages, over 1 s) switches the gust model on
    where the NIS stays quiet; without that the truth leaves the velocity set (measured −34 against +72 mm/s).
    Both flights start in the calm model (START_GUSTY off), so the trigger alone decides."""
    from companion.law import estimator
    monkeypatch.setattr(estimator, "START_GUSTY", False)
    assert worst(GUST_QUIET, sim.run(GUST_QUIET, backup=False))["lateral_velocity"] <= 0.005
    monkeypatch.setattr(estimator, "GUST_MOVE", math.inf)
    assert worst(GUST_QUIET, sim.run(GUST_QUIET, backup=False))["lateral_velocity"] > 0.05


# Campaign flight 78 (seed 1): px4-sih-quadx, an altitude velocity set of ±0.61 m/s and a lateral one of ±1.21 m/s
# (r = 2, poles 10.7 /s), wind 3 % of the weight with gusts of 0.37 N (σ, τ 1.3 s); its first 2.5 s.  Started in
# the calm model, the margins trusted a d̂ still being learnt, and the first gust took the truth out of both sets
# before the movement trigger (which needs σ_d converged and 1 s of d̂) could fire.
EARLY_GUST = Scenario(
    "early-gust", "campaign seed 1, flight 78", "px4-sih-quadx", 2.5, 346321332, 0.9884003419955703,
    Initial((0.0, 0.0, -4.550993668548246), (0.4156066904917957, -0.07573342923016643, -0.25235895018976157)),
    Reference((1.0078662980933033, 1.2334925444656282, 2.5509936685482466),
              (0.5279249321144078, 0.7090110764080598, 0.9817937390039677), (0.0, 0.0, -4.550993668548246),
              "atan2"),
    (BarrierConfig("altitude_velocity", (0.0,), (0.6117249850895257,), 4, (3.0679940621391046,)),
     BarrierConfig("lateral_velocity", (0.0, 0.0), (1.2117704514591077, 1.201226021979967), 2,
                   (10.732695720190808,) * 3)),
    wind=Wind((-0.007531832258377005, -0.2930899036003452, 0.0), 0.3695209349665925, 1.3338182929460491))


def test_unknown_air_is_gusty_until_shown_calm(monkeypatch):
    """The estimator starts in its gust model (START_GUSTY); started calm instead, the truth leaves both velocity
    sets (measured −88 and −103 against +31 and +70 mm/s)."""
    from companion.law import estimator
    held = worst(EARLY_GUST, sim.run(EARLY_GUST, backup=False))
    assert held["altitude_velocity"] <= 0.005 and held["lateral_velocity"] <= 0.005, held
    monkeypatch.setattr(estimator, "START_GUSTY", False)
    left = worst(EARLY_GUST, sim.run(EARLY_GUST, backup=False))
    assert left["altitude_velocity"] > 0.01 and left["lateral_velocity"] > 0.03, left


# Campaign flight 82 (seed 1): paper profile, a lateral velocity set of ±1.68 × ±2.74 m/s (r = 8, poles 14.5 /s)
# and an altitude set, wind 17 % of the weight with gusts of 0.11 N (σ, τ 2.5 s) at almost no noise (×0.04);
# its first 4 s (the campaign's 10 s: the same worst excess, with and without).
# The Kalman filter's d lagged a gust by up to 0.2 m/s² while its σ said 0.008: the chain assumes ḋ = 0.
GUST_LV = Scenario(
    "gust-lateral-velocity", "campaign seed 1, flight 82", "paper", 4.0, 1967035087, 0.040365241511229,
    Initial((0.0, 0.0, -6.841251254541894), (0.8090161837168859, -0.109552195974362, -0.096142326149683)),
    Reference((2.6351749986543376, 2.532429384442911, 3.457531335151921),
              (0.9476113845897407, 0.4361932286828145, 0.5677881967996126), (0.0, 0.0, -7.838609493081768),
              "atan2"),
    (BarrierConfig("altitude_position", (-7.838609493081768,), (2.273845804677012,), 8, (3.09064175386545,) * 2),
     BarrierConfig("lateral_velocity", (0.0, 0.0), (1.6760763328885702, 2.737917841455562), 8,
                   (14.460169574117224,) * 3)),
    wind=Wind((-0.5409191653622247, 0.5453161766190814, 0.0), 0.10713331209320098, 2.4630002723718913))


def test_the_disturbance_margin_covers_how_far_d_may_walk_over_the_chain(monkeypatch):
    """Each barrier is robust to d's error over its chain's horizon T = Σ 1/λ (k·q_d·√T on top of k·σ_d),
    not only to σ_d now; without the walk the gust takes the truth out of the velocity set."""
    from companion.law import estimator
    from companion.law.safety_filter import horizon_disturbance
    monkeypatch.setattr(estimator, "START_GUSTY", False)   # measured from the calm model, walk on and off
    assert horizon_disturbance((0.3, 0.4), (0.0,), (2.0,)) == (0.3, 0.4)
    # T = 1/2 + 1/4 = 0.75 s, q = 0.2: √(0.3² + 0.2²·0.75) exactly
    assert horizon_disturbance((0.3,), (0.2,), (2.0, 4.0))[0] == pytest.approx(math.sqrt(0.09 + 0.03), rel=1e-12)
    held = worst(GUST_LV, sim.run(GUST_LV, backup=False))
    assert held["lateral_velocity"] <= 0.005 and held["altitude_position"] <= 0.005, held
    monkeypatch.setattr(StateEstimator, "dist_walk", lambda self: 0.0)
    assert worst(GUST_LV, sim.run(GUST_LV, backup=False))["lateral_velocity"] > 0.01


# Campaign flight 87 (seed 1): paper profile, a lateral position set (r = 8, offset centre) and a lateral velocity
# set of ±2.59 × ±0.98 m/s (r = 6, poles 14.8 /s), wind 15 % of the weight; its first 4 s.  Once the velocity
# set's chain went negative, the fixed order (position before velocity) kept the position row exact — though
# every value of its chain was positive — at the cost of the velocity set, which the truth then left by 1.2 m/s.
CROSSED = Scenario(
    "crossed-limits", "campaign seed 1, flight 87", "paper", 4.0, 1688652793, 0.37412599939340246,
    Initial((1.6090920368146548, 3.9724686506919387, -3.3598075320194525),
            (-0.9202954880775474, -0.3991691334956712, 0.06870394628733924)),
    Reference((0.9882366464385367, 2.9247051228468224, 1.3598075320194525),
              (0.31548330782113976, 0.6323798567046673, 0.6699379288718701),
              (1.325427632536397, 2.9603497347302694, -3.3598075320194525), 0.0),
    (BarrierConfig("lateral_position", (1.325427632536397, 2.9603497347302694),
                   (1.8719322476243254, 2.252345443231487), 8, (3.7962988753703204,) * 4),
     BarrierConfig("lateral_velocity", (0.0, 0.0), (2.5867870228884606, 0.9805635979122014), 6,
                   (14.77162609033287,) * 3)),
    wind=Wind((0.20770377592356776, 0.6467076323225589, 0.0), 0.012271432149453376, 2.2310199108867703))


def test_a_barrier_outside_its_invariant_set_is_restored_before_one_inside(monkeypatch):
    """While a position or velocity barrier's chain has a value < 0 it is restored first and those with every
    value ≥ 0 give way; with the kinds' fixed order the truth leaves the velocity set (measured −8.6 against
    +1,184 mm/s)."""
    from companion.law import safety_filter
    from companion.law.config import PRIORITY
    inside, outside = (0.5, 1.0, 2.0), (0.5, -0.1, 2.0)
    # nothing outside: the kinds' own order; tilt keeps its class whatever the others do
    assert safety_filter._priority("lateral_velocity", inside, [inside, inside]) == PRIORITY["lateral_velocity"]
    assert safety_filter._priority("tilt", outside, [inside, outside]) == PRIORITY["tilt"]
    # the velocity barrier outside and the position barrier inside: velocity first, position gives way
    assert safety_filter._priority("lateral_velocity", outside, [inside, outside]) < \
        safety_filter._priority("lateral_position", inside, [inside, outside])
    held = worst(CROSSED, sim.run(CROSSED, backup=False))     # the QPs' policy alone (the backup: test_backup.py)
    assert held["lateral_velocity"] <= 0.005 and held["lateral_position"] <= 0.005, held
    monkeypatch.setattr(safety_filter, "_priority", lambda kind, chain, chains: PRIORITY[kind])
    # (the python core: the native one has the policy compiled in)
    assert worst(CROSSED, sim.run(CROSSED, core="python", backup=False))["lateral_velocity"] > 0.1


# A steady downdraft of 20 % of the weight while the reference dives through the altitude floor.
DOWNDRAFT = Scenario(
    "downdraft", "steady vertical disturbance", "paper", 8.0, 7, 1.0,
    Initial((0.0, 0.0, -3.0)), Reference((0.0, 0.0, 3.0), (0.0, 0.0, 0.6), (0.0, 0.0, -3.0), 0.0),
    (BarrierConfig("altitude_position", (-3.0,), (1.5,)),),
    wind=Wind((0.0, 0.0, 0.2 * 0.45 * 9.81), 0.0, 1.0))


def test_the_estimated_disturbance_is_in_the_barriers_drift():
    """Held with the estimate of d in the drift; taken as zero (its margin too), the truth goes below the floor
    by the disturbance's share of the braking: the check fails without the drift term."""
    import companion.law.barriers as B
    assert worst(DOWNDRAFT, sim.run(DOWNDRAFT, backup=False))["altitude_position"] <= 0.005
    real = B._altitude_jet

    def blind(state, model, order, degree):
        return real(B.VehicleState(state.t, state.pos, state.vel, state.R, state.omega), model, order, degree)
    B._altitude_jet = blind
    try:      # (the python core: the patched jet is the reference's)
        assert worst(DOWNDRAFT, sim.run(DOWNDRAFT, core="python", backup=False))["altitude_position"] > 0.02
    finally:
        B._altitude_jet = real


def test_the_rate_limit_keeps_the_tilt_when_a_tight_velocity_set_goes_infeasible():
    """Lateral velocity ±0.3 m/s (the paper's lateral-velocity flight otherwise): its torque QP goes infeasible
    often, and the least-margin relaxation answers at the torque limits.  With the rates kept within
    RATE_LIMIT the tilt barrier holds; without (QS_LV_AUTO = 0), runs of those answers spin the vehicle up and
    the tilt is lost too (measured: −183 mrad inside against +433 mrad outside; +42 once the disturbance margin
    covered the walk of d)."""
    from dataclasses import replace
    from mavlink_msgs.scenario import load_scenario
    lv = load_scenario("lateral-velocity")
    scn = replace(lv, events=(), duration=10.0, barriers=tuple(
        replace(b, limit=(0.3, 0.3)) if b.kind == "lateral_velocity" else b for b in lv.barriers))
    bs = BarrierSet(PAPER, scn.barriers)
    assert bs.rate_limit() is not None and any(n.startswith("roll and pitch rates") for n in bs.adjustments())
    assert worst(scn, sim.run(scn, backup=False))["tilt"] <= 0.0
    assert bs.set_param("QS_LV_AUTO", 0.0) is None and bs.rate_limit() is None
    assert worst(scn, sim.run(scn, barriers=bs, backup=False))["tilt"] > 0.01     # beyond the campaign's 10 mrad judge


@pytest.mark.parametrize("kind", ["lateral_position", "lateral_velocity", "tilt"])
def test_the_rate_margin_is_each_rates_worst_case_over_its_interval(kind):
    """barrier_constraint's rate_margin takes from b what an error of up to ε in each body rate can take: the
    worst case over a dense sweep of each rate's interval (an independent computation: b re-evaluated with the
    rate moved, no margin), summed over the axes; and nothing from the altitude kinds, whose b holds no rate."""
    import random
    from companion.law.barriers import barrier_constraint
    from companion.law.state import Model, VehicleState
    from mavlink_msgs.attitude import euler_to_rotmat
    from mavlink_msgs.scenario import load_scenario
    bs = BarrierSet(PAPER, load_scenario("unified").barriers)
    cfg, poles = next((b.cfg, b.poles) for b in bs.active() if b.cfg.kind == kind)
    model = Model.from_profile(PAPER)
    rng = random.Random(11)
    eps = (0.4, 0.3, 0.2)       # wide enough that a convex axis has its vertex inside (the exact case)
    for _ in range(20):
        R = euler_to_rotmat(rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(-3, 3))
        s = VehicleState(0.0, (rng.uniform(-1.5, 1.5), rng.uniform(-1.5, 1.5), -2.0),
                         tuple(rng.uniform(-1, 1) for _ in range(3)), R, tuple(rng.uniform(-1, 1) for _ in range(3)))
        F = 0.9 * PAPER.actuator.thrust_max
        b0 = barrier_constraint(cfg, poles, s, model, F=F).b
        got = b0 - barrier_constraint(cfg, poles, s, model, F=F, rate_margin=eps).b
        want = 0.0
        for i, e in enumerate(eps):
            lows = [barrier_constraint(cfg, poles, VehicleState(0.0, s.pos, s.vel, s.R, tuple(
                w + (e * k / 50.0 if j == i else 0.0) for j, w in enumerate(s.omega))), model, F=F).b
                for k in range(-50, 51)]
            want += max(0.0, b0 - min(lows))
        assert want > 0.0 and got == pytest.approx(want, rel=1e-9, abs=1e-12)
    alt = next(b for b in bs.active() if b.cfg.kind == "altitude_position")
    assert (barrier_constraint(alt.cfg, alt.poles, s, model, rate_margin=eps).b
            == barrier_constraint(alt.cfg, alt.poles, s, model).b)


@pytest.mark.parametrize("kind", ["lateral_velocity", "lateral_position", "altitude_combined"])
def test_the_disturbance_margin_is_the_worst_drop_over_the_box(kind):
    """b is a polynomial in d (cubic for lateral velocity, quadratic for lateral position, linear for altitude):
    the margin is its worst drop over |δd_i| ≤ ε_i, checked against a grid over the box, not against the code's
    own derivative (the first-order bound Σ|∂b/∂d_i|·ε_i missed up to 4× of it on recorded flights)."""
    import random
    from companion.law.barriers import RELATIVE_DEGREE, barrier_constraint
    from mavlink_msgs.attitude import euler_to_rotmat
    from companion.law.state import Model, VehicleState
    rng = random.Random(12)
    model = Model(0.45, 9.81, (0.091, 0.091, 0.182))
    lateral = kind.startswith("lateral")
    for _ in range(25):
        n = 2
        center = (0.0, 0.0) if lateral else (-3.0, 0.0)
        cfg = BarrierConfig(kind, center, (rng.uniform(0.3, 2.0), rng.uniform(0.3, 2.0)), rng.choice([2, 4, 6, 8]),
                            tuple(rng.uniform(2.0, 12.0) for _ in range(RELATIVE_DEGREE[kind])), True)
        R = euler_to_rotmat(rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(-3, 3))
        st = VehicleState(0.0, (rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-5, -1)),
                          tuple(rng.uniform(-2, 2) for _ in range(3)), R, tuple(rng.uniform(-3, 3) for _ in range(3)),
                          tuple(rng.uniform(-1, 1) for _ in range(3)), (0.1,) * 3)
        eps = (rng.uniform(0.05, 1.0), rng.uniform(0.05, 1.0), rng.uniform(0.05, 1.0))
        F = 5.0 if lateral else None
        b0 = barrier_constraint(cfg, None, st, model, F=F).b
        margin = b0 - barrier_constraint(cfg, None, st, model, F=F, dist_margin=eps).b
        grid = [i / 10 - 1.0 for i in range(n * 10 + 1)]
        least = b0
        for gx in grid:
            for gy in (grid if lateral else (0.0,)):
                d = (st.dist[0] + gx * eps[0], st.dist[1] + gy * eps[1], st.dist[2] + (0.0 if lateral else gx * eps[2]))
                moved = VehicleState(0.0, st.pos, st.vel, st.R, st.omega, d, st.dist_std)
                least = min(least, barrier_constraint(cfg, None, moved, model, F=F).b)
        assert b0 - least <= margin * (1 + 1e-9) + 1e-9, (cfg, b0 - least, margin)     # a bound
        assert margin <= 1.02 * (b0 - least) + 1e-9, (cfg, b0 - least, margin)         # and the least one
