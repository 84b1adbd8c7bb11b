"""The parameter protocol fuzzed (issue 13): every QS_* parameter with extreme, non-finite and out-of-range
values, from the operator, as real encoded PARAM_SETs through the companion's core and through a live process.

Measured before: ``QS_LP_R = 1000000`` was accepted and crashed the companion 0.6 s later ("-inf + inf in
fsum"), limits 1e-30 … 3.4e38, poles 1e30, centres 1e30 and ``QS_EST_K`` 0 were all accepted, and beside
ArduCopter SITL a NAMED_VALUE_FLOAT it could not pack killed it.  Now each write is either applied within the
bounds or refused with the old value answered; every message it sends packs; it goes on making commands safe.

The bounds are judged independently of the code under test: r even in 2..12, limits positive and finite,
poles in (0, 100], velocity sets containing hover, altitude centres above the ground, tilt below π/2, the
estimation margin at least 1σ, timeouts positive and bounded.
"""
from __future__ import annotations

import math
import random
import struct
import time

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.law.config import BarrierSet
from companion.runtime.core import GROUND, VEHICLE, CompanionCore, CoreConfig
from mavlink_msgs.dialect import mavlink, new_encoder
from mavlink_msgs.profile import load_profile
from mavlink_msgs.scenario import load_scenario

from test_companion_e2e import COMPANION, apm, procs, rigs, sat_ok, scenario  # noqa: F401 -- fixtures

PROFILE = load_profile("paper")
UNIFIED = load_scenario("unified")
NAMES = CompanionCore(PROFILE, BarrierSet(PROFILE, UNIFIED.barriers), CoreConfig()).param_names()
EXTREMES = [0.0, -0.0, 1.0, -1.0, 2.0, 3.0, 12.0, 13.0, 1e-30, -1e-30, 1e-6, 0.5, 100.0, 100.5, 1e6, 1e30, -1e30,
            3.4e38, -3.4e38, math.inf, -math.inf, math.nan, 1000.0, 1_000_000.0, 0.05, 30.0, 31.0, 2.5, -3.0]
VALUES = st.one_of(st.sampled_from(EXTREMES), st.floats(width=32, allow_nan=True, allow_infinity=True))
WRITES = st.lists(st.tuples(st.sampled_from(NAMES + ["QS_NO_SUCH", "QS_LP_LIM9", "QS_XX_EN", "COM_OF_LOSS_T"]),
                            VALUES), min_size=1, max_size=25)
PARSER = mavlink.MAVLink(None)


def within_bounds(core: CompanionCore) -> list[str]:
    """What is out of the accepted envelope, computed from the physics' rules, not the code's checks."""
    bad = []
    for name in core.param_names():
        v = core.get_param(name)
        if not math.isfinite(v):
            bad.append(f"{name} = {v}")
    for b in core.barriers.active():
        c = b.cfg
        if c.kind != "tilt" and not (2 <= c.r <= 12 and c.r % 2 == 0):
            bad.append(f"{c.kind}.r = {c.r}")
        if not all(0.0 < p <= min(100.0, 2.0 * min(PROFILE.rate_gain[:2])) for p in b.poles):   # twice the rate loop
            bad.append(f"{c.kind}.poles = {b.poles}")
        if not all(0.0 < l < 1e4 for l in c.limit):
            bad.append(f"{c.kind}.limit = {c.limit}")
        if c.kind.endswith("velocity") and not all(abs(x) < l for x, l in zip(c.center, c.limit)):
            bad.append(f"{c.kind}: hover outside {c.center} ± {c.limit}")
        if c.kind == "altitude_position" and not c.center[0] < 0.0:
            bad.append(f"altitude centre {c.center}")
        if c.kind == "tilt" and not c.limit[0] < math.pi / 2:
            bad.append(f"tilt limit {c.limit}")
    if not 1.0 <= core.cfg.est_k <= 5.0:
        bad.append(f"est_k {core.cfg.est_k}")
    if not (0.0 < core.cfg.cmd_timeout <= 30.0 and 0.0 < core.cfg.tlm_timeout <= 2.0):
        bad.append(f"timeouts {core.cfg.cmd_timeout}, {core.cfg.tlm_timeout}")
    return bad


def packs(outs) -> None:
    """Every message the core returns must pack (a float beyond float32 once killed the companion)."""
    enc = new_encoder(1, 191)
    for o in outs:
        if o.msg is not None:
            o.msg.pack(enc)


def engaged_core() -> CompanionCore:
    core = CompanionCore(PROFILE, BarrierSet(PROFILE, UNIFIED.barriers), CoreConfig(param_writes="unsigned"))
    raw = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 129, 6 << 16,
                                            4, 3).pack(new_encoder(1, 1))
    for m in PARSER.parse_buffer(raw):
        core.from_vehicle(m, raw, 0.0)
    return core


def feed_tick(core: CompanionCore, ms: int, now: float) -> list:
    enc, out = new_encoder(1, 1), []
    for msg in (mavlink.MAVLink_local_position_ned_message(ms, 0.5, -0.3, -3.0, 0.2, 0.1, 0.0),
                mavlink.MAVLink_attitude_message(ms, 0.02, -0.01, 0.3, 0.0, 0.1, 0.0)):
        raw = msg.pack(enc)
        for m in PARSER.parse_buffer(raw):
            out += core.from_vehicle(m, raw, now)
    raw = mavlink.MAVLink_set_attitude_target_message(ms, 1, 1, 128, [0, 0, 0, 0], 3.0, -3.0, 1.0,
                                                      1.0).pack(new_encoder(245, 190))
    for m in PARSER.parse_buffer(raw):
        out += core.from_ground(m, raw, now)
    return out


@settings(max_examples=150, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(WRITES)
def test_every_qs_write_is_applied_within_bounds_or_refused_and_the_filter_goes_on(writes):
    core = engaged_core()
    gcs = new_encoder(255, 190)
    ms, now = 1000, 0.0
    for name, value in writes:
        before = {n: core.get_param(n) for n in core.param_names()}
        raw = mavlink.MAVLink_param_set_message(1, 191, name.encode(), value,
                                                mavlink.MAV_PARAM_TYPE_REAL32).pack(gcs)
        out = []
        for m in PARSER.parse_buffer(raw):
            out += core.from_ground(m, raw, now, role="gcs")
        packs(out)
        assert not [o for o in out if o.to == VEHICLE], "a QS_* write is never forwarded to the vehicle"
        answers = [o.msg for o in out if o.to == GROUND and o.msg is not None and o.msg.get_type() == "PARAM_VALUE"]
        if name in before:
            assert len(answers) == 1 and answers[0].param_id == name
            f32 = struct.unpack("<f", struct.pack("<f", value))[0]
            now_v = core.get_param(name)
            changed = {n for n in before if core.get_param(n) != before[n] and not
                       (math.isnan(before[n]) and math.isnan(core.get_param(n)))}
            # Either refused (nothing changed) or this one parameter took the value sent.
            assert changed <= {name}, changed
            assert now_v == before[name] or now_v == f32, (name, value, now_v)
            wire = PARSER.parse_buffer(answers[0].pack(new_encoder(1, 191)))[0].param_value
            assert wire == struct.unpack("<f", struct.pack("<f", now_v))[0]     # the value in force, as sent
        else:
            assert not answers
        assert within_bounds(core) == [], (name, value, within_bounds(core))
        # The filter keeps working on whatever configuration is in force: a finite safe command per tick.
        ms += 4
        now += 0.004
        out = feed_tick(core, ms, now)
        packs(out)
        cmds = [o.msg for o in out if o.to == VEHICLE and o.msg is not None
                and o.msg.get_type() == "SET_ATTITUDE_TARGET"]
        assert cmds, "no safe command after the write"
        c = cmds[-1]
        assert all(math.isfinite(v) for v in (c.body_roll_rate, c.body_pitch_rate, c.body_yaw_rate, c.thrust))
        assert 0.0 <= c.thrust <= 1.0


@settings(max_examples=60, deadline=None, derandomize=True)
@given(WRITES)
def test_without_a_key_or_the_unsigned_flag_no_write_changes_anything(writes):
    """The default: QS_* read-only.  Nothing any GCS or the commander writes changes a value."""
    core = CompanionCore(PROFILE, BarrierSet(PROFILE, UNIFIED.barriers), CoreConfig())
    before = {n: core.get_param(n) for n in core.param_names()}
    enc = new_encoder(255, 190)
    for i, (name, value) in enumerate(writes):
        raw = mavlink.MAVLink_param_set_message(1, 191 if i % 2 else 1, name.encode(), value,
                                                mavlink.MAV_PARAM_TYPE_REAL32).pack(enc)
        for m in PARSER.parse_buffer(raw):
            out = core.from_ground(m, raw, 0.0, role="gcs" if i % 3 else "commander")
            packs(out)
    assert {n: core.get_param(n) for n in core.param_names()} == before
    assert core.counters.params_set == 0


def test_a_live_companion_survives_a_fuzzed_parameter_stream_and_keeps_its_barriers(procs, rigs, scenario):
    """Over real UDP: 600 writes of every QS_* with extreme values from the operator's GCS link (unsigned
    allowed), interleaved with reads.  The companion stays alive, keeps answering, keeps sending finite safe
    commands to the vehicle, and every value it reports back lies within the bounds."""
    rig = rigs(procs, "--scenario", str(scenario), "--allow-unsigned-params")
    rig.up()
    assert rig.pump(3.0, until=lambda: len(rig.vehicle_sats()) > 50)
    rng = random.Random(13)
    names = NAMES + ["QS_NO_SUCH"]
    t0 = time.monotonic()
    for k in range(600):
        name, value = rng.choice(names), rng.choice(EXTREMES + [rng.uniform(-1e3, 1e3)])
        rig.gcs.send(apm.MAVLink_param_set_message(1, COMPANION if k % 2 else 1, name.encode(), value,
                                                   apm.MAV_PARAM_TYPE_REAL32))
        if k % 20 == 0:
            rig.pump(0.02)
    rig.pump(1.0)
    assert rig.comp.alive(), rig.comp.stderr()[-2000:]
    t1 = time.monotonic()
    rig.gcs.send(apm.MAVLink_param_request_list_message(1, COMPANION))
    assert rig.pump(5.0, until=lambda: len({m.param_id for _, _, m in rig.gcs.of("PARAM_VALUE", t1)}) >= len(NAMES))
    values = {m.param_id: m.param_value for _, _, m in rig.gcs.of("PARAM_VALUE", t1)
              if m.get_srcComponent() == COMPANION}
    assert all(math.isfinite(v) for v in values.values()), values
    for name, v in values.items():        # what it reports is a configuration the bounds accept
        if name.endswith("_EN") or name == "QS_LV_AUTO":
            assert v in (0.0, 1.0), (name, v)
    for kind in ("LP", "AP", "LV", "AV"):
        if values.get(f"QS_{kind}_EN") == 1.0:
            assert 2 <= values[f"QS_{kind}_R"] <= 12 and values[f"QS_{kind}_R"] % 2 == 0
            assert all(0.0 < values[n] <= 100.0 for n in values if n.startswith(f"QS_{kind}_POLE"))
            assert all(0.0 < values[n] < 1e4 for n in values if n.startswith(f"QS_{kind}_LIM"))
    assert 1.0 <= values["QS_EST_K"] <= 5.0 and 0.0 < values["QS_TLM_TMO"] <= 2.0
    sats = rig.vehicle_sats(t0)
    assert len(sats) > 100 and all(sat_ok(m) is None for _, _, m in sats), [sat_ok(m) for _, _, m in sats][:3]
