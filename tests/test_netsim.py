"""Real time in virtual time (companion/tools/netsim.py): the three processes' own code over the fault proxy's
network model, judged on the plant's truth.  Deterministic, so a timing change that makes a lossy or jittery
link worse fails here every time, not one run in three."""
from __future__ import annotations

import dataclasses

import pytest

from companion.tools import netsim
from companion.tools.faultproxy import AB, BA, Faults
from mavlink_msgs.scenario import load_scenario

TOL = 5e-3          # the real-time issue's 5 mm


def both(**kw) -> dict:
    return {AB: Faults(**kw), BA: Faults(**kw)}


def lateral(duration: float | None = None):
    scn = load_scenario("lateral-position")
    return scn if duration is None else dataclasses.replace(scn, duration=duration)


def excess(r, kind: str) -> float:
    return next(f.excess for f in r.figures if f.kind == kind)


def test_a_flight_through_a_faulty_network_is_the_same_flight_every_time():
    scn = lateral(3.0)
    runs = [netsim.fly(scn, faults=both(loss=0.1, delay=0.005, jitter=0.02), fault_seed=4, seed=4)
            for _ in range(2)]
    a, b = runs
    assert a.truth["x"] == b.truth["x"] and a.truth["y"] == b.truth["y"]
    assert (a.safe_sent, a.late_fused, a.ticks) == (b.safe_sent, b.late_fused, b.ticks)
    assert a.ticks >= 3.0 * 250 and a.safe_sent > 0 and a.pilot_status == 0


def test_through_loss_and_jitter_late_samples_are_fused_and_unpaired_stamps_still_tick():
    """10 % loss and 20 ms of jitter each way at 250 Hz: most samples come behind a newer one (fused out of
    sequence, not dropped), and many stamps lose their pair (a half lost or overtaken).  Waiting for pairs
    answered 43 % of the ticks (28 % in a real-time run); a newer stamp ticking on what was fused, 63 %.  Pairs
    split only where each message is its own datagram (a router forwarding message by message, as MAVProxy): the
    bundled plant packs a tick in one."""
    r = netsim.fly(lateral(6.0), faults=both(loss=0.1, delay=0.005, jitter=0.02), fault_seed=1, seed=1, packed=False)
    assert r.late_fused > 0.5 * r.ticks, (r.late_fused, r.ticks)
    assert r.safe_sent > 0.55 * r.ticks, (r.safe_sent, r.ticks)


def test_lost_commands_are_in_the_estimators_input_uncertainty():
    """10 % of the commands lost on the way to a 100 Hz vehicle: each loss leaves the previous command acting a
    period longer.  Taken as exact switches the truth left the lateral set by 15 mm; with the loss measured
    (TIMESYNC round trips less the vehicle's sequence gaps) and in act_sigma it stays within 5 mm."""
    r = netsim.fly(lateral(), faults={BA: Faults(loss=0.1)}, fault_seed=2, seed=2, rate_hz=100.0)
    assert excess(r, "lateral_position") <= TOL, r.figures
    assert any("link loss 0% from the vehicle" in n and "to it (TIMESYNC)" in n for n in r.notes), r.notes
    assert not any("braking hold" in n and "link loss" in n for n in r.notes), r.notes


@pytest.mark.parametrize("faults", [dict(loss=0.3), dict(jitter=0.05)], ids=["30% loss", "50 ms jitter"])
def test_a_link_worse_than_the_loop_covers_brakes_to_a_hold_and_stays_inside(faults):
    """30 % loss or 50 ms of jitter each way (100 Hz): the companion says why and brakes to a hold through the
    barriers; the truth stays inside the lateral set (without the loss hold: +18 and +44 mm, netsim seeds 2, 3)."""
    r = netsim.fly(lateral(12.0), faults=both(**faults), fault_seed=3, seed=3, rate_hz=100.0)
    assert r.timing_holds >= 1
    why = "link loss" if "loss" in faults else "telemetry late"
    assert any(why in n and "braking hold" in n for n in r.notes), r.notes
    assert excess(r, "lateral_position") < 0.0, r.figures


def test_a_clean_link_reads_as_clean_from_the_held_start_on():
    """The plant answered TIMESYNC with its clock, which is 0 while an airborne start is held: a tc1 of 0 reads
    as a request, so every round trip until the first setpoint counted as lost.  Real time, that was 50 % of the
    uplink "lost", a braking hold one second into the robust law's dive, and the vehicle on the ground 4 m
    outside the altitude set.  A clean link must say nothing about loss."""
    from test_robust_law import DIVE
    r = netsim.fly(DIVE)
    assert not any("link loss" in n or "braking hold" in n for n in r.notes), r.notes
    assert excess(r, "altitude_position") <= TOL, r.figures


def test_at_100_hz_through_loss_and_jitter_both_ways_the_rates_uncertainty_keeps_the_set():
    """10 % loss, 5 ms delay and 20 ms jitter each way at 100 Hz (the issue's fault case): reordered and lost
    commands leave the vehicle's rates off the estimator's, so the lateral chain's last terms fell below zero while
    both QPs said optimal and the truth left the set by 22 mm (seed 2, at 11.8 s).  With the estimate's k·σ of Ω
    in the torque-level constraints (barriers.py _rate_margin) it stays within 5 mm."""
    r = netsim.fly(lateral(13.0), faults=both(loss=0.1, delay=0.005, jitter=0.02), fault_seed=2, seed=2,
                   rate_hz=100.0)
    assert excess(r, "lateral_position") <= TOL, r.figures
