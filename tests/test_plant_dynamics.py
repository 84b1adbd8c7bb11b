"""The plant's rigid body, actuators and rate loop against physics (issue 2, "Done means")."""
import math
import random

import pytest

from mavlink_msgs.attitude import euler_to_quat, quat_multiply, quat_to_rotmat
from mavlink_msgs.messages import AttitudeTarget
from mavlink_msgs.profile import load_profile
from plant import actuators
from mavlink_msgs.attitude import attitude_error_rates
from plant.dynamics import (Body, State, angular_momentum_world, ground_contact, kinetic_energy_rot,
                            rk4_reference, rk4_step)
from plant.vehicle import Vehicle

PAPER = load_profile("paper")
H = 1e-3
ZERO3 = (0.0, 0.0, 0.0)


def body(ix=0.091, iy=0.091, iz=0.182, m=0.45, g=9.81):
    return Body(m, g, ix, iy, iz)


def fly(s, steps, F, tau=ZERO3, fext=ZERO3, b=None):
    b = b or body()
    k = b.constants()
    for _ in range(steps):
        s = rk4_step(s, H, F, tau, fext, k)
    return s


def test_hover_thrust_holds_position():
    b = body()
    s0 = State(x=1.0, y=-2.0, z=-3.0)
    s = fly(s0, 10_000, b.mass * b.gravity, b=b)
    assert max(abs(a - c) for a, c in zip(s.position, s0.position)) < 1e-6
    assert max(abs(v) for v in s.velocity) < 1e-6


def test_zero_thrust_falls_at_g():
    b = body()
    s = fly(State(z=-100.0), 3000, 0.0, b=b)     # 3 s: z = -100 + ½ g t²
    t = 3.0
    assert s.z == pytest.approx(-100.0 + 0.5 * b.gravity * t * t, abs=1e-9)
    assert s.vz == pytest.approx(b.gravity * t, abs=1e-9)


def test_tilted_thrust_accelerates_along_minus_body_z():
    # eq:lin_accel: r̈ = g e3 − (F/m) R e3 ; a 30° roll pushes toward +E (FRD body y is right)
    b = body()
    q = euler_to_quat(math.radians(30), 0.0, 0.0)
    F = 5.0
    s = fly(State(z=-10.0, qw=q[0], qx=q[1], qy=q[2], qz=q[3]), 1000, F, b=b)
    R = quat_to_rotmat(q)
    acc = [-F / b.mass * R[i][2] for i in range(3)]
    acc[2] += b.gravity
    assert s.vx == pytest.approx(acc[0], abs=1e-9)
    assert s.vy == pytest.approx(acc[1], abs=1e-9) and s.vy > 0
    assert s.vz == pytest.approx(acc[2], abs=1e-9)


def test_torque_free_spin_conserves_energy_and_world_angular_momentum():
    b = body(ix=0.091, iy=0.12, iz=0.182)          # Ix ≠ Iy ≠ Iz: the spin precesses and nutates
    s0 = State(z=-10.0, p=1.0, q=0.3, r=2.0)
    s = fly(s0, 10_000, b.mass * b.gravity, b=b)
    e0, e1 = kinetic_energy_rot(s0, b), kinetic_energy_rot(s, b)
    h0, h1 = angular_momentum_world(s0, b), angular_momentum_world(s, b)
    assert abs(e1 - e0) / e0 < 1e-6
    n0 = math.sqrt(sum(v * v for v in h0))
    assert math.sqrt(sum((a - c) ** 2 for a, c in zip(h0, h1))) / n0 < 1e-6
    assert abs(s.p - s0.p) > 1e-3                  # the body rates did change (not a trivial spin)


def test_quaternion_stays_unit():
    s = fly(State(z=-10.0, p=3.0, q=-2.0, r=5.0), 5000, 4.0, tau=(0.01, -0.02, 0.005))
    assert math.sqrt(sum(v * v for v in s.quat)) == pytest.approx(1.0, abs=1e-12)


def test_unrolled_rk4_equals_textbook_rk4():
    b = body(iy=0.1)
    rng = random.Random(3)
    s1 = s2 = State(z=-5.0, vx=0.3, qw=0.9, qx=0.1, qy=-0.3, qz=0.2, p=0.4, q=-1.0, r=0.7)
    s1 = s2 = State._make(list(s1[:6]) + [v / math.sqrt(sum(x * x for x in s1.quat)) for v in s1.quat] + list(s1[10:]))
    k = b.constants()
    for _ in range(500):
        F, tau, fext = rng.uniform(0, 10), tuple(rng.uniform(-1, 1) for _ in range(3)), (0.2, -0.1, 0.3)
        s1 = rk4_step(s1, H, F, tau, fext, k)
        s2 = rk4_reference(s2, H, F, tau, fext, b)
    assert max(abs(a - c) for a, c in zip(s1, s2)) < 1e-12


def test_constant_body_rates_turn_attitude_as_q0_times_exp_half_omega_t():
    """Through the autopilot's rate loop: Ω(0) = Ω_cmd, so τ cancels Ω × IΩ and Ω stays constant;
    then q(t) = q0 ⊗ exp(½ Ω t) exactly (paper eq:Rdot)."""
    omega = (0.4, -0.3, 0.8)
    q0 = euler_to_quat(0.1, -0.2, 0.5)
    v = Vehicle(PAPER, State(z=-50.0, qw=q0[0], qx=q0[1], qy=q0[2], qz=q0[3], p=omega[0], q=omega[1], r=omega[2]),
                noise_scale=0.0)
    ap = v.autopilot
    sp = AttitudeTarget.rates_thrust(*omega, thrust=PAPER.hover_thrust)
    ap.accept_setpoint(sp, 0.0)
    assert ap.armed and ap.following
    for _ in range(500):                              # 2 s, the setpoint streamed every tick
        v.advance_tick()
        ap.accept_setpoint(sp, v.t)
    assert ap.following
    t = v.t
    w = math.sqrt(sum(o * o for o in omega))
    ang = 0.5 * w * t
    exp_half = (math.cos(ang),) + tuple(math.sin(ang) * o / w for o in omega)
    expected = quat_multiply(q0, exp_half)
    assert max(abs(a - c) for a, c in zip(v.state.quat, expected)) < 1e-9
    assert max(abs(a - c) for a, c in zip(v.state.rates, omega)) < 1e-9


def test_rate_step_follows_first_order_response_of_the_rate_loop():
    """From rest, roll rate only (no gyroscopic coupling): Ω̇ = Kω (Ω_cmd − Ω) with the torque held
    over each step, i.e. p_n = p_cmd (1 − (1 − Kω h)^n)."""
    v = Vehicle(PAPER, State(z=-50.0), noise_scale=0.0)
    v.autopilot.accept_setpoint(AttitudeTarget.rates_thrust(1.0, 0.0, 0.0, thrust=PAPER.hover_thrust), 0.0)
    kw = PAPER.rate_gain[0]
    for _ in range(25):                               # 0.1 s = 100 steps
        v.advance_tick()
    assert v.state.p == pytest.approx(1.0 * (1 - (1 - kw * H) ** 100), abs=1e-12)
    assert abs(v.state.p - (1 - math.exp(-kw * 0.1))) < 0.01   # ≈ the continuous first-order lag


def test_attitude_target_converges_through_the_attitude_loop():
    v = Vehicle(PAPER, State(z=-50.0), noise_scale=0.0)
    qt = euler_to_quat(0.2, -0.1, 0.3)
    sp = AttitudeTarget(0, 0, qt, ZERO3, PAPER.hover_thrust)
    assert sp.validate() is None
    v.autopilot.accept_setpoint(sp, 0.0)
    for _ in range(500):
        v.advance_tick()
        v.autopilot.accept_setpoint(sp, v.t)           # streamed
    assert max(abs(a - c) for a, c in zip(v.state.quat, qt)) < 1e-3
    assert attitude_error_rates(qt, qt, 8.0) == pytest.approx(ZERO3)


def test_ground_plane_holds_a_disarmed_vehicle_without_bouncing():
    v = Vehicle(PAPER, State(z=-0.5), noise_scale=0.0, airborne=False)   # dropped from 0.5 m, disarmed
    zs = []
    for _ in range(250):
        v.advance_tick()
        zs.append(v.state.z)
    assert max(zs) == 0.0 and zs[-1] == 0.0
    assert v.state.velocity == ZERO3 and v.on_ground
    once_down = zs.index(0.0)
    assert all(z == 0.0 for z in zs[once_down:])     # no bounce


def test_ground_contact_keeps_yaw_and_levels():
    q = euler_to_quat(0.1, 0.05, 1.2)
    s = ground_contact(State(z=0.01, vz=1.0, qw=q[0], qx=q[1], qy=q[2], qz=q[3], p=1.0))
    assert s.z == 0.0 and s.vz == 0.0 and s.p == 0.0
    assert s.quat == pytest.approx(euler_to_quat(0.0, 0.0, 1.2))


# -- actuators ---------------------------------------------------------------------------

def rotor_profile():
    return load_profile("px4-sih-quadx")


def test_ideal_actuators_clamp_thrust_and_each_torque_independently():
    F, tau = actuators.ideal(50.0, (30.0, -30.0, 1.0), 36.0, (20.0, 20.0, 20.0))
    assert F == 36.0 and tau == (20.0, -20.0, 1.0)
    assert actuators.ideal(-1.0, ZERO3, 36.0, (20.0, 20.0, 20.0))[0] == 0.0


def test_mixer_inverse_is_exact_inside_the_limits():
    p = rotor_profile()
    A = p.mixer()
    f = actuators.allocate(8.0, (0.05, -0.03, 0.002), A)
    F, tau = actuators.mix(f, A)
    assert F == pytest.approx(8.0) and tau == pytest.approx((0.05, -0.03, 0.002))
    model = actuators.from_profile(p)
    F2, tau2 = model.apply(8.0, (0.05, -0.03, 0.002))
    assert F2 == pytest.approx(8.0) and tau2 == pytest.approx((0.05, -0.03, 0.002))


def test_every_rotor_saturates_within_its_limits_and_outputs_are_recomputed():
    p = rotor_profile()
    model = actuators.from_profile(p)
    fmax = p.actuator.rotor_thrust_max
    rng = random.Random(7)
    tmax = p.actuator.torque_max
    for _ in range(2000):
        F = rng.uniform(-5, 1.5 * p.actuator.thrust_max)
        tau = tuple(rng.uniform(-2 * t, 2 * t) for t in tmax)
        f = model.rotor_thrusts(F, tau)
        assert all(0.0 <= fi <= fmax for fi in f)
        Fa, taua = model.apply(F, tau)
        Fm, taum = actuators.mix(f, model.A)
        assert Fa == pytest.approx(Fm, abs=1e-9) and taua == pytest.approx(taum, abs=1e-9)


def test_rotor_saturation_keeps_roll_pitch_and_thrust_before_yaw():
    p = rotor_profile()
    model = actuators.from_profile(p)
    hover = p.frame.mass * p.frame.gravity
    # A yaw demand far beyond the frame's: roll/pitch and thrust still exact, yaw reduced.
    F, tau = model.apply(hover, (0.02, -0.01, 10.0))
    assert F == pytest.approx(hover) and tau[:2] == pytest.approx((0.02, -0.01))
    assert 0 < tau[2] < 10.0
    # A roll demand beyond the frame's: direction kept (pitch/roll ratio), scaled down.
    F, tau = model.apply(hover, (10.0, 5.0, 0.0))
    assert tau[0] / tau[1] == pytest.approx(2.0)
    assert tau[0] < 10.0


def test_rotor_vehicle_hover_is_reachable():
    p = rotor_profile()
    assert 0.2 < p.hover_thrust < 0.8
