"""The companion's model of the vehicle's clock (companion/runtime/clock.py) and the in-process timing model
(``sim.run(latency=...)``): when a command acts, and what predicting the estimate to then is worth."""
from __future__ import annotations

import random

import pytest

from companion.runtime.clock import LOSS_MIN_FRAMES, WINDOW, SequenceLoss, VehicleClock
from companion.tools import sim
from mavlink_msgs.profile import load_profile
from mavlink_msgs.scenario import load_scenario


def feed(clock, rng, t0, w0, n, *, rate=1.0, period=0.004, delay=0.0003, jitter=0.002):
    """n telemetry samples: stamped every ``period`` of vehicle time, received after delay + U(0, jitter)."""
    for k in range(n):
        s = t0 + k * period
        clock.observe(s, w0 + (s - t0) / rate + delay + rng.uniform(0.0, jitter))
    return t0 + n * period, w0 + n * period / rate


def test_the_clock_finds_the_vehicle_time_through_jitter():
    """Jitter only ever delays a sample, so the smallest delay in the window gives the offset: the vehicle
    time predicted for 'now' is within the smallest delay of the truth, not the jitter's 2 ms."""
    clock = VehicleClock()
    rng = random.Random(1)
    t_end, w_end = feed(clock, rng, 100.0, 5000.0, 500)
    truth = t_end - 0.004 + 0.001          # 1 ms after the last sample's stamp time
    got = clock.vehicle_time(w_end - 0.004 + 0.001)
    assert abs(got - truth) < 0.0006, got - truth
    assert abs(clock.rate - 1.0) < 2e-3


def test_a_sitl_speed_up_is_followed():
    clock = VehicleClock()
    rng = random.Random(2)
    t_end, w_end = feed(clock, rng, 0.0, 10.0, 1000, rate=5.0, period=0.0025)
    assert abs(clock.rate - 5.0) < 0.05, clock.rate
    w = w_end - 0.0025 / 5.0 + 0.002
    assert abs(clock.vehicle_time(w) - (t_end - 0.0025 + 5 * 0.002)) < 0.005


def test_a_clock_that_stood_still_is_forgotten_within_the_window_and_resent_ticks_are_no_news():
    """A plant waiting for its first setpoint re-sends tick 0 for a second, then starts: measured with a
    2 s window of minima, the prediction ran 36–99 ms ahead for two seconds and the vehicle crashed."""
    clock = VehicleClock()
    for k in range(5):                               # tick 0, re-sent every 0.2 s
        clock.observe(0.0, 100.0 + 0.2 * k)
    rng = random.Random(3)
    t_end, w_end = feed(clock, rng, 0.004, 101.0, int(1.2 * WINDOW / 0.004) + 10, jitter=0.0005)
    w = w_end - 0.004 + 0.001
    assert abs(clock.vehicle_time(w) - (t_end - 0.004 + 0.001)) < 0.001
    clock.reset()
    assert clock.vehicle_time(w) is None


def test_the_estimate_predicted_to_the_act_time_is_the_state_the_command_acts_on():
    """Plant vehicle, noise-free, a new random rate command every tick that acts 3 ms after the tick (a
    real-time loop's latency), the estimator told so: the estimate predicted to the act time matches the
    truth there (what the command is certified on), the tick's estimate does not."""
    from companion.law.estimator import StateEstimator
    from mavlink_msgs.messages import AttitudeTarget
    from plant import dynamics
    from plant.vehicle import Vehicle

    prof = load_profile("paper")
    v = Vehicle(prof, dynamics.State(0.0, 0.0, -3.0, 0.5, 0.0, 0.0), physics_hz=1000.0, rate_hz=250.0,
                noise_scale=0.0)
    kf = StateEstimator(prof, noise_scale=0.0)
    rng = random.Random(4)
    err_pred, err_tick = [], []
    for k in range(500):
        t, m = v.t, v.sensors.measure(v.state)
        kf.update_position(t, m.position, m.velocity)
        kf.update_attitude(t, m.euler, m.rates)
        tick, pred = kf.state(), kf.state_at(t + 0.003)
        for _ in range(3):                           # the command in flight; the old one acts meanwhile
            v.advance_step()
        if k > 50:
            s = v.state
            err_pred.append(max(abs(pred.omega[i] - s.rates[i]) for i in range(3)))
            err_tick.append(max(abs(tick.omega[i] - s.rates[i]) for i in range(3)))
        rates = (rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-0.3, 0.3))
        thrust = 0.27 + rng.uniform(-0.02, 0.02)
        v.autopilot.accept_setpoint(AttitudeTarget.rates_thrust(*rates, thrust, time_boot_ms=v.time_ms), v.t)
        kf.command_sent(prof.thrust_curve.to_newtons(thrust, prof.actuator.thrust_max), rates, t + 0.003)
        v.advance_step()                             # to the next tick
    assert max(err_pred) < 2e-3, max(err_pred)
    assert sorted(err_tick)[len(err_tick) // 2] > 10 * sorted(err_pred)[len(err_pred) // 2]


def test_an_uncertain_act_time_is_in_the_covariance_not_in_the_error(monkeypatch):
    """Plant vehicle with telemetry noise, a command every tick whose rates change like a noisy filter's
    (±0.15 rad/s a tick), acting 1–3 ms after the tick on the plant's 1 ms physics grid, while the estimator
    is told a time up to ±0.5 ms off (the clock's error).  Taken as exact, that error left the velocity
    estimate several times worse (measured in real time: 18 against 1.5 mm/s RMS); with act_sigma each switch
    widens the rates' covariance by Kω·ΔΩ·σ and the estimate stays close to lockstep's."""
    from companion.law import estimator
    from companion.law.estimator import StateEstimator
    from mavlink_msgs.messages import AttitudeTarget
    from plant import dynamics
    from plant.vehicle import Vehicle

    prof = load_profile("paper")
    # The calm model from the start (its measured figures below): the gust model's walk would absorb the act-time
    # error into d̂, which is the error this test is about.
    monkeypatch.setattr(estimator, "START_GUSTY", False)

    def vel_rms(act_sigma: float, told_error: float = 5e-4) -> float:
        v = Vehicle(prof, dynamics.State(0.0, 0.0, -30.0), physics_hz=1000.0, rate_hz=250.0, seed=7)
        kf = StateEstimator(prof, act_sigma=act_sigma)
        rng = random.Random(5)
        sq, rates = [], [0.0, 0.0, 0.0]
        for k in range(1500):
            t, m = v.t, v.sensors.measure(v.state)
            kf.update_position(t, m.position, m.velocity)
            kf.update_attitude(t, m.euler, m.rates)
            if k > 250:
                est, s = kf.state(), v.state
                sq.append(sum((a - b) ** 2 for a, b in zip(est.vel, (s.vx, s.vy, s.vz))))
            lag = rng.choice((1, 2, 3))
            for _ in range(lag):
                v.advance_step()
            # A level hover dithered like a filter's output on noisy estimates (attitude held near level).
            ang = m.euler
            rates = [-2.0 * ang[0] + rng.gauss(0, 0.15), -2.0 * ang[1] + rng.gauss(0, 0.15), rng.gauss(0, 0.05)]
            v.autopilot.accept_setpoint(AttitudeTarget.rates_thrust(*rates, 0.2725, time_boot_ms=v.time_ms), v.t)
            kf.command_sent(prof.thrust_curve.to_newtons(0.2725, prof.actuator.thrust_max), rates,
                            v.t + rng.uniform(-told_error, told_error))
            for _ in range(4 - lag):
                v.advance_step()
        return (sum(sq) / len(sq)) ** 0.5

    exact, widened, lockstep = vel_rms(0.0), vel_rms(5e-4), vel_rms(0.0, told_error=0.0)
    print(f"velocity RMS: act time taken as exact {exact * 1e3:.1f}, with act_sigma {widened * 1e3:.1f}, "
          f"act time known {lockstep * 1e3:.1f} mm/s")
    # Measured: 9.3, 7.3 and 6.8 mm/s (with the calm disturbance model's random walk, which absorbs part of
    # the error by itself; ~18 against 1.5 mm/s in the real-time replay of the docstring).
    assert widened < 0.85 * exact, (widened, exact)
    assert widened < 1.5 * lockstep, (widened, lockstep)


def test_late_reordered_samples_count_as_delay_but_a_resent_tick_does_not():
    """With 50 ms of jitter most telemetry arrives out of order; those late samples are the delay the loop has
    to cover (counting only the newest stamps saw none: measured, no hold and +876 mm).  A lockstep plant's
    re-send of the newest tick is not a delay."""
    clock = VehicleClock()
    for k in range(200):
        clock.observe(0.004 * k, 10.0 + 0.004 * k)            # clean
    assert clock.delay_p95() < 1e-6
    for k in range(50):
        clock.observe(0.8, 10.8 + 0.2 * k)                   # the newest tick re-sent for 10 s
    assert clock.delay_p95() < 1e-6
    c2, rng = VehicleClock(), random.Random(9)
    arrivals = sorted((0.004 * k + rng.uniform(0, 0.05), 0.004 * k) for k in range(500))
    for w, s in arrivals:                                     # 50 ms jitter: delivered in arrival order
        c2.observe(s, 50.0 + w)
    assert 0.04 < c2.delay_p95() < 0.05, c2.delay_p95()


def _link(rng, *, up=(0.005, 0.020), down=(0.005, 0.020), n=800):
    """A clock fed telemetry and TIMESYNC round trips over a link whose each direction delays by
    min + U(0, jitter); returns the clock and the true mean delay of a command sent now (the downlink's
    mean plus the uplink's smallest delay, which vehicle_time folds into its offset)."""
    clock = VehicleClock()
    arrivals = sorted((0.004 * k + up[0] + rng.uniform(0.0, up[1]), 0.004 * k) for k in range(n))
    for i, (w, s) in enumerate(arrivals):
        clock.observe(s, 20.0 + w)
        if i % 25 == 0:                       # 10 Hz of TIMESYNC: out on the downlink, back on the uplink
            rtt = down[0] + rng.uniform(0.0, down[1]) + up[0] + rng.uniform(0.0, up[1])
            clock.round_trip(20.0 + w, rtt)
    return clock, up[0] + down[0] + down[1] / 2


def test_the_round_trip_gives_when_a_command_acts_and_how_uncertain_that_is():
    """With 5 ms each way and 20 ms of jitter both ways (the fault proxy's 10 %-loss case) a command acts
    about 20 ms after vehicle_time(now): the lead from TIMESYNC and the uplink's delays finds it within a few
    ms (without it the prediction was that much early), and the jitter's spread is the act time's σ."""
    clock, truth = _link(random.Random(3))
    assert abs(clock.act_lead() - truth) < 0.004, (clock.act_lead(), truth)
    assert 0.004 < clock.act_jitter() < 0.008, clock.act_jitter()          # 20 ms/√12 = 5.8 ms
    # A clean uplink and a jittery downlink: only the round trips show the downlink's spread.
    clock, truth = _link(random.Random(4), up=(0.001, 0.0), down=(0.002, 0.020))
    assert clock.act_jitter() > 0.004 and abs(clock.act_lead() - truth) < 0.004, (clock.act_jitter(), clock.act_lead())


def test_without_timesync_answers_the_lead_is_zero():
    clock = VehicleClock()
    feed(clock, random.Random(5), 0.0, 1.0, 300)
    assert clock.act_lead() == 0.0
    clock.round_trip(2.0, 0.010)
    clock.round_trip(2.1, 0.012)
    assert clock.act_lead() == 0.0                # fewer than three round trips: not trusted yet
    clock.round_trip(2.2, 0.011)
    assert 0.009 < clock.act_lead() < 0.012
    clock.reset()
    assert clock.act_lead() == 0.0


def test_sequence_gaps_are_the_share_lost_and_reordering_or_duplicates_are_not():
    """MAVLink's 8-bit sequence: 1 frame in 5 skipped is 20 % lost, across the wrap at 255; a frame that comes
    behind the newest (reordered) was not lost, and a duplicate of the newest adds nothing."""
    loss = SequenceLoss()
    wall, seq = 0.0, 200
    for k in range(400):
        seq = (seq + 1) % 256
        wall += 0.004
        if k % 5 == 4:
            continue
        loss.observe(seq, wall)
        loss.observe(seq, wall)                  # a duplicate
    assert abs(loss.share() - 0.2) < 0.01, loss.share()
    ordered = SequenceLoss()
    for k in range(300):
        s = k + 1 if k % 2 == 0 else k - 1      # pairs swapped: every other frame comes late
        ordered.observe(s % 256, k * 0.004)
    assert ordered.share() < 0.01, ordered.share()
    fresh = SequenceLoss()
    for k in range(LOSS_MIN_FRAMES // 2):
        fresh.observe(2 * k % 256, k * 0.004)   # half lost, but too few frames yet to say
    assert fresh.share() == 0.0
