"""Issue 4's headline claim: the paper's unified experiment, noisy telemetry, lockstep, through
``fly → companion → plant`` as three real processes over loopback UDP — checked on the plant's truth.

Tolerance: 5 mm over a position limit and 10 mm/s over a velocity limit after entry.  The plant's
telemetry noise is σ = 20 mm and 50 mm/s per axis; the companion filters it (Kalman, RMS error
≈ 2.5 mm / 4 mm/s) and enforces each barrier 2σ of its estimate inside the limits, which left
≤ 0.4 mm and ≤ 0.2 mm/s in-process (README, "Estimation").  A quarter of the raw σ (5 mm, 12 mm/s)
is the bound a filter that works must meet; raw noise alone would exceed it.
"""
import pytest

from companion.tools import demo, report

POS_TOL, VEL_TOL = 0.005, 0.010


@pytest.fixture(scope="module")
def flights(tmp_path_factory):
    out = tmp_path_factory.mktemp("unified")
    guarded = demo.fly_experiment("unified", out / "guarded", noise=True, duration=20.0)
    # the bare flight leaves every set it is judged on within 8 s (measured: lateral position +1.8 m,
    # altitude +1.0 m, lateral velocity +0.99 m/s), so it flies only those: 5 s less of the suite
    bare = demo.fly_experiment("unified", out / "bare", noise=True, companion=False, duration=8.0)
    return report.summarize_run(guarded), report.summarize_run(bare)


def test_unified_through_the_companion_holds_every_barrier_on_the_truth(flights):
    s, _ = flights
    assert s["source"] == "truth"
    # It starts outside its lateral and vertical velocity sets; restoring lateral velocity at the tilt limit while
    # the estimator still treats the air as gusty (the first ~2 s) may relax a few steps: before entry for the two
    # QPs alone, and with the backup check, which brakes that restore, within 0.5 s after it (measured: the last
    # at 0.316 s, entry at 0.272 s); never later.
    entered = max(b["entry_times"][0] for b in s["barriers"] if not b["started_inside"])
    assert s["infeasible_steps"] <= 20
    assert s["infeasible_steps"] == 0 or s["last_infeasible_t"] < entered + 0.5, (s["last_infeasible_t"], entered)
    for b in s["barriers"]:
        tol = VEL_TOL if "velocity" in b["kind"] else POS_TOL
        if b["kind"] == "tilt":
            tol = 0.0
        assert b["rows_after_entry"] > 1000
        assert b["excess"] <= tol, f"{b['kind']}: {b['excess'] * 1000:.1f} over the limit after entry"


def test_unified_states_starting_outside_enter_their_sets(flights):
    s, _ = flights
    outside = {b["kind"]: b for b in s["barriers"] if not b["started_inside"]}
    assert {"lateral_velocity", "altitude_velocity"} <= set(outside)      # ẋ and ż start outside
    for b in outside.values():
        assert b["entry_times"] and b["entry_times"][0] < 3.0


def test_unified_without_the_companion_breaks_the_barriers(flights):
    _, bare = flights
    worst = {b["kind"]: b["excess"] for b in bare["barriers"]}
    assert worst["lateral_position"] > 0.5 and worst["altitude_position"] > 0.5
    assert worst["lateral_velocity"] > 0.1


def test_kalman_estimate_beats_raw_telemetry(flights):
    s, _ = flights
    for ch in ("position", "velocity"):
        assert s["kalman_rms"][ch] * 4 < s["raw_noise_rms"][ch]
