"""The trust policy (issue 13) decided in the core, message by message, and MAVLink 2 signing checked frame by
frame — sans I/O; the same attacks over real UDP are in tests/test_trust_attacks.py."""
from __future__ import annotations

import hashlib
import math

import pytest

from companion.law.config import BarrierSet
from companion.runtime import policy
from companion.runtime.core import GROUND, VEHICLE, CompanionCore, CoreConfig
from mavlink_msgs.dialect import mavlink, new_encoder
from mavlink_msgs.profile import load_profile
from mavlink_msgs.scenario import load_scenario
from mavlink_msgs.signing import (BAD_SIGNATURE, REPLAY, SIGNED, UNSIGNED, SignatureCheck, SigningKeyError,
                                  enable_outgoing, key_from_file, now_ticks, passphrase_to_key)

PROFILE = load_profile("paper")
SCN = load_scenario("lateral-position")
PARSER = mavlink.MAVLink(None)
M = mavlink


def parsed(msg, enc):
    raw = msg.pack(enc)
    return PARSER.parse_buffer(raw)[0], raw


def core_with_vehicle(autopilot=M.MAV_AUTOPILOT_PX4, custom_mode=6 << 16, armed=True, z=-3.0, **cfg) -> CompanionCore:
    core = CompanionCore(PROFILE, BarrierSet(PROFILE, SCN.barriers), CoreConfig(**cfg))
    veh = new_encoder(1, 1)
    m, raw = parsed(M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, autopilot, 129 if armed else 1, custom_mode,
                                                4, 3), veh)
    core.from_vehicle(m, raw, 0.0)
    for k in range(3):
        for msg in (M.MAVLink_local_position_ned_message(1000 + 4 * k, 0.0, 0.0, z, 0.0, 0.0, 0.0),
                    M.MAVLink_attitude_message(1000 + 4 * k, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)):
            m, raw = parsed(msg, veh)
            core.from_vehicle(m, raw, 0.004 * k)
    return core


def send(core, msg, role="commander", src=(245, 190), signed=False):
    m, raw = parsed(msg, new_encoder(*src))
    return core.from_ground(m, raw, 0.1, role, signed)


def forwarded(out) -> bool:
    return any(o.to == VEHICLE and o.raw is not None for o in out)


def acks(out):
    return [o.msg.result for o in out if o.msg is not None and o.msg.get_type() == "COMMAND_ACK"]


def cmd(command, *p):
    p = list(p) + [0.0] * (7 - len(p))
    return M.MAVLink_command_long_message(1, 1, command, 0, *p)


# -- the commander's commands ------------------------------------------------------------------
@pytest.mark.parametrize("what, msg, allowed", [
    ("arm", cmd(400, 1.0), True),
    ("forced arm", cmd(400, 1.0, 2989.0), False),
    ("disarm in flight", cmd(400, 0.0), False),
    ("forced disarm", cmd(400, 0.0, 21196.0), False),
    ("take-off", cmd(22, 0, 0, 0, math.nan, math.nan, math.nan, 5.0), True),
    ("land", cmd(21), True),
    ("return", cmd(20), True),
    ("OFFBOARD", cmd(176, 1.0, 6.0), True),
    ("AUTO.LAND", cmd(176, 1.0, 4.0, 6.0), True),
    ("AUTO.LOITER", cmd(176, 1.0, 4.0, 3.0), False),
    ("POSCTL", cmd(176, 1.0, 3.0), False),
    ("AUTO.MISSION", cmd(176, 1.0, 4.0, 4.0), False),
    ("a base-mode-only change", cmd(176, 128.0), False),
    ("reposition", cmd(192, -1, 1, 0, math.nan, 47.0, 8.0, 10.0), False),
    ("mission start", cmd(300), False),
    ("termination", cmd(185, 1.0), False),
    ("reboot", cmd(246, 1.0), False),
    ("set a vehicle parameter", cmd(180, 1.0, 30.0), False),
    ("set home", cmd(179, 1.0), False),
    ("an unknown command", cmd(31999), False),
    ("request a message", cmd(512, 148.0), True),
    ("slow ATTITUDE down", cmd(511, 30.0, 250000.0), False),
    ("an EXTENDED_SYS_STATE interval (MAVSDK)", cmd(511, 245.0, 1e6), True),
    ("MAVSDK's NaN parameters", cmd(400, 1.0, math.nan, math.nan), True),
])
def test_the_commanders_commands(what, msg, allowed):
    core = core_with_vehicle()
    out = send(core, msg)
    assert forwarded(out) == allowed, what
    if not allowed:
        assert acks(out) == [M.MAV_RESULT_DENIED], what
        assert core.counters.refusals() == 1
        assert any("refused" in n for n in core.notes), core.notes
    else:
        assert acks(out) == [] and core.counters.refusals() == 0


def test_command_int_is_judged_like_command_long():
    """DO_REPOSITION goes as COMMAND_INT (lat/lon in x, y): refused with its ACK, arming allowed."""
    core = core_with_vehicle()
    out = send(core, M.MAVLink_command_int_message(1, 1, 6, 192, 0, 0, -1, 1, 0, math.nan, 473977418, 85455939,
                                                   10.0))
    assert not forwarded(out) and acks(out) == [M.MAV_RESULT_DENIED]
    assert core.counters.refused == {"MAV_CMD_DO_REPOSITION": 1}
    assert forwarded(send(core, M.MAVLink_command_int_message(1, 1, 0, 400, 0, 0, 1, 0, 0, 0, 0, 0, 0)))


def test_the_operator_keeps_its_overrides():
    """From a GCS link the same commands go to the vehicle: disarm in flight, termination, any mode."""
    core = core_with_vehicle()
    for msg in (cmd(400, 0.0, 21196.0), cmd(185, 1.0), cmd(176, 1.0, 3.0), cmd(246, 1.0), cmd(192)):
        assert forwarded(send(core, msg, role="gcs", src=(255, 190)))
    assert core.counters.refusals() == 0


def test_disarm_on_the_ground_is_the_commanders_and_an_unknown_state_is_not_the_ground():
    ground = core_with_vehicle(z=0.0)
    assert forwarded(send(ground, cmd(400, 0.0)))
    landed = core_with_vehicle(z=-3.0)
    m, raw = parsed(M.MAVLink_extended_sys_state_message(0, M.MAV_LANDED_STATE_ON_GROUND), new_encoder(1, 1))
    landed.from_vehicle(m, raw, 0.05)
    assert forwarded(send(landed, cmd(400, 0.0)))           # the vehicle's own landed state wins
    blind = CompanionCore(PROFILE, BarrierSet(PROFILE, SCN.barriers), CoreConfig())
    m, raw = parsed(M.MAVLink_heartbeat_message(2, 12, 129, 6 << 16, 4, 3), new_encoder(1, 1))
    blind.from_vehicle(m, raw, 0.0)
    assert not forwarded(send(blind, cmd(400, 0.0)))        # armed, no estimate: not known to be landed


def test_modes_follow_the_dialect():
    apm_core = core_with_vehicle(autopilot=M.MAV_AUTOPILOT_ARDUPILOTMEGA, custom_mode=4)
    assert forwarded(send(apm_core, cmd(176, 1.0, 4.0)))     # GUIDED
    assert forwarded(send(apm_core, cmd(176, 1.0, 9.0)))     # LAND
    assert not forwarded(send(apm_core, cmd(176, 1.0, 5.0)))  # LOITER
    assert not forwarded(send(apm_core, M.MAVLink_set_mode_message(1, 1, 0)))   # SET_MODE STABILIZE
    px4 = core_with_vehicle()
    assert forwarded(send(px4, M.MAVLink_set_mode_message(1, 1, 6 << 16)))       # OFFBOARD
    assert not forwarded(send(px4, M.MAVLink_set_mode_message(1, 1, (4 << 16) | (4 << 24))))   # AUTO.MISSION


@pytest.mark.parametrize("msg", [
    M.MAVLink_mission_count_message(1, 1, 3, 0),
    M.MAVLink_mission_item_int_message(1, 1, 0, 6, 16, 2, 1, 0, 0, 0, 0, 473977418, 85455939, 10.0, 0),
    M.MAVLink_mission_clear_all_message(1, 1, 0),
    M.MAVLink_set_actuator_control_target_message(0, 0, 1, 1, [1.0] * 8),
    M.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 30.0, 9),
    M.MAVLink_vision_position_estimate_message(0, 0.0, 0.0, -3.0, 0.0, 0.0, 0.0),
    M.MAVLink_set_gps_global_origin_message(1, 0, 0, 0),
    M.MAVLink_request_data_stream_message(1, 1, 0, 4, 1),
    M.MAVLink_file_transfer_protocol_message(0, 1, 1, [0] * 251),
    M.MAVLink_setup_signing_message(1, 1, [1] * 32, 1),
])
def test_what_the_commander_may_not_send_is_refused_and_answered(msg):
    core = core_with_vehicle()
    out = send(core, msg)
    assert not forwarded(out)
    assert core.counters.refusals() == 1
    mtype = msg.get_type()
    if mtype.startswith("MISSION_"):
        assert [o.msg.type for o in out if o.msg is not None and o.msg.get_type() == "MISSION_ACK"] == \
            [M.MAV_MISSION_DENIED]
    if mtype == "PARAM_SET":     # the vehicle is asked for the value in force: its answer shows it unchanged
        reads = [o.msg for o in out if o.to == VEHICLE and o.msg is not None]
        assert [r.get_type() for r in reads] == ["PARAM_REQUEST_READ"] and reads[0].param_id == "COM_OF_LOSS_T"


def test_the_configuration_can_allow_and_deny():
    core = core_with_vehicle(allow=("MAV_CMD_DO_REPOSITION", "VISION_POSITION_ESTIMATE"),
                             deny=("MAV_CMD_NAV_RETURN_TO_LAUNCH",))
    assert forwarded(send(core, cmd(192)))
    assert forwarded(send(core, M.MAVLink_vision_position_estimate_message(0, 0.0, 0.0, -3.0, 0.0, 0.0, 0.0)))
    assert not forwarded(send(core, cmd(20)))
    assert policy.allow_error(["MAV_CMD_DO_REPOSITION", "MANUAL_CONTROL"], M) is None
    assert "FOO" in policy.allow_error(["FOO"], M)


# -- one vehicle ----------------------------------------------------------------------------------
def test_a_spoofed_heartbeat_and_telemetry_from_another_system_change_nothing():
    core = core_with_vehicle()
    spoof = new_encoder(2, 1)
    est = core.estimator.state().pos
    for k in range(20):
        for msg in (M.MAVLink_heartbeat_message(2, 12, 129, 6 << 16, 4, 3),
                    M.MAVLink_local_position_ned_message(2000 + 4 * k, 9.0, 0.0, -3.0, 5.0, 0.0, 0.0),
                    M.MAVLink_attitude_message(2000 + 4 * k, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0)):
            m, raw = parsed(msg, spoof)
            assert not [o for o in core.from_vehicle(m, raw, 0.02) if o.raw is not None]   # not forwarded either
    assert core.system_id == 1 and core.counters.foreign_system == 60
    assert core.estimator.state().pos == est
    out = send(core, M.MAVLink_set_attitude_target_message(1012, 1, 1, 128, [0, 0, 0, 0], 0, 0, 0, 0.3))
    assert [o.msg.target_system for o in out if o.to == VEHICLE and o.msg is not None] == [1]


def test_a_setpoint_for_another_component_is_refused():
    core = core_with_vehicle()
    out = send(core, M.MAVLink_set_attitude_target_message(1012, 1, 99, 128, [0, 0, 0, 0], 0, 0, 0, 0.3))
    assert not [o for o in out if o.to == VEHICLE] and core.counters.wrong_target == 1


# -- barrier parameters ----------------------------------------------------------------------------
def qs_set(name, value, comp=191):
    return M.MAVLink_param_set_message(1, comp, name.encode(), value, 9)


def test_qs_writes_need_the_operator_and_with_a_key_its_signature():
    cases = [("none", "gcs", False, False), ("unsigned", "gcs", False, True), ("unsigned", "commander", False, False),
             ("signed", "gcs", False, False), ("signed", "gcs", True, True), ("signed", "commander", True, False)]
    for writes, role, signed, applied in cases:
        core = core_with_vehicle(param_writes=writes)
        out = send(core, qs_set("QS_LP_LIM1", 1.5), role=role, signed=signed)
        assert (core.get_param("QS_LP_LIM1") == 1.5) == applied, (writes, role, signed)
        answer = [o.msg for o in out if o.msg is not None and o.msg.get_type() == "PARAM_VALUE"]
        assert len(answer) == 1 and answer[0].param_value == core.get_param("QS_LP_LIM1")
        assert not forwarded(out)


def test_qs_parameters_are_answered_whatever_component_they_address():
    """MAVProxy with its defaults addresses the autopilot (1): QS_* by name are answered as component 1,
    unindexed (65535) with the vehicle's own parameter count; other names go on to the vehicle."""
    core = core_with_vehicle(param_writes="unsigned")
    m, raw = parsed(M.MAVLink_param_value_message(b"COM_OF_LOSS_T", 0.2, 9, 812, 3), new_encoder(1, 1))
    core.from_vehicle(m, raw, 0.05)
    out = send(core, qs_set("QS_LP_LIM1", 1.75, comp=1), role="gcs", src=(255, 230))
    pv = [o for o in out if o.msg is not None and o.msg.get_type() == "PARAM_VALUE"]
    assert core.get_param("QS_LP_LIM1") == 1.75 and not forwarded(out)
    assert pv[0].component == 1 and pv[0].msg.param_index == 65535 and pv[0].msg.param_count == 812
    read = send(core, M.MAVLink_param_request_read_message(1, 1, b"MPC_XY_VEL_MAX", -1), role="gcs")
    assert forwarded(read)
    # After the vehicle's list (asked of component 1), ours follow as its component's.
    lst = send(core, M.MAVLink_param_request_list_message(1, 1), role="gcs")
    assert forwarded(lst)
    m, raw = parsed(M.MAVLink_param_value_message(b"COM_OF_LOSS_T", 0.2, 9, 812, 0), new_encoder(1, 1))
    ann = [o for o in core.from_vehicle(m, raw, 0.2) if o.msg is not None and o.msg.get_type() == "PARAM_VALUE"]
    assert {o.msg.param_id for o in ann} == set(core.param_names()) and all(o.component == 1 for o in ann)


# -- signing -----------------------------------------------------------------------------------
def signed_frame(key, link_id=1, ts=None, src=(255, 190), msg=None):
    enc = new_encoder(*src)
    enable_outgoing(enc, key, link_id)
    if ts is not None:
        enc.signing.timestamp = ts
    return (msg or qs_set("QS_LP_LIM1", 1.5)).pack(enc)


def test_signatures_replays_and_forgeries():
    key = passphrase_to_key("correct horse")
    assert key == hashlib.sha256(b"correct horse").digest()      # MAVProxy's passphrase_to_key
    check = SignatureCheck(key)
    a = signed_frame(key)
    assert check.check(a) == SIGNED
    assert check.check(a) == REPLAY                              # the same bytes again
    assert check.check(signed_frame(passphrase_to_key("wrong"))) == BAD_SIGNATURE
    tampered = bytearray(signed_frame(key, ts=now_ticks() + 10))
    tampered[12] ^= 0x01                                        # a payload byte changed in flight
    assert check.check(bytes(tampered)) == BAD_SIGNATURE
    assert check.check(qs_set("QS_LP_LIM1", 1.5).pack(new_encoder(255, 190))) == UNSIGNED
    old = signed_frame(key, link_id=7, ts=now_ticks() - 120 * 100_000)
    assert check.check(old) == REPLAY                            # a new stream from two minutes ago


def test_a_forged_frame_cannot_lock_the_genuine_sender_out():
    """pymavlink's check_signature stores the stream's timestamp before it compares the hash, so one frame with
    a wrong signature and a far-future timestamp makes every genuine frame after it 'old'.  Ours does not."""
    key = passphrase_to_key("operator")
    forged = signed_frame(passphrase_to_key("attacker"), ts=now_ticks() + 10 ** 10)
    genuine = signed_frame(key, ts=now_ticks())
    ours = SignatureCheck(key)
    assert ours.check(forged) == BAD_SIGNATURE and ours.check(genuine) == SIGNED
    theirs = M.MAVLink(None)
    theirs.signing.secret_key = key
    theirs.check_signature(bytearray(forged), 255, 190)
    assert not theirs.check_signature(bytearray(genuine), 255, 190)   # pymavlink: locked out


def test_key_files(tmp_path):
    p = tmp_path / "k"
    p.write_text("my-passphrase\n")
    p.chmod(0o600)
    assert key_from_file(str(p)) == (hashlib.sha256(b"my-passphrase").digest(), [])
    p.write_text("two words\n")
    with pytest.raises(SigningKeyError, match="one ASCII word"):
        key_from_file(str(p))
    p.write_text("ab" * 32)
    assert key_from_file(str(p))[0] == bytes.fromhex("ab" * 32)
    p.chmod(0o644)
    assert "readable by other users" in key_from_file(str(p))[1][0]
    p.write_text("")
    with pytest.raises(SigningKeyError, match="empty"):
        key_from_file(str(p))
    with pytest.raises(SigningKeyError, match="no such file"):
        key_from_file(str(tmp_path / "missing"))


def test_the_readme_shows_the_policy_table():
    from pathlib import Path
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    assert policy.table() in readme, "README's policy table differs from companion/runtime/policy.py: paste " \
                                     "`python -c 'from companion.runtime.policy import table; print(table())'`"


def test_links_drop_bad_and_replayed_signatures_and_optionally_the_unsigned(tmp_path):
    """Real loopback sockets: a companion-side link with a key hands on good signatures marked signed, drops bad
    and replayed ones (counted), and with require_signed drops unsigned frames too; a udpout link hears only its
    peer."""
    import socket
    import time

    from mavlink_msgs.link import Link

    key = passphrase_to_key("k")

    def dropped(link):
        return link.stats.bad_signature + link.stats.replayed + link.stats.unsigned + link.stats.foreign

    def received(link, frames, sender):
        before = dropped(link)
        for f in frames:
            sender.sendto(f, link.local_address)
        got, t_end = [], time.monotonic() + 2.0
        while len(got) + dropped(link) - before < len(frames) and time.monotonic() < t_end:
            link.wait(0.05)
            got += link.recv()
        return got

    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sender.bind(("127.0.0.1", 0))
    try:
        good = signed_frame(key)
        frames = [good, good, signed_frame(passphrase_to_key("other")),
                  qs_set("QS_LP_LIM1", 1.0).pack(new_encoder(255, 190))]
        with Link("udpin:127.0.0.1:0", signing_key=key) as lk:
            got = received(lk, frames, sender)
            assert [r.signed for r in got] == [True, False]            # the good frame; the unsigned one
            assert (lk.stats.replayed, lk.stats.bad_signature) == (1, 1)
        with Link("udpin:127.0.0.1:0", signing_key=key, require_signed=True) as lk:
            got = received(lk, [signed_frame(key, ts=now_ticks() + 5), frames[3]], sender)
            assert [r.signed for r in got] == [True] and lk.stats.unsigned == 1
        peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        peer.bind(("127.0.0.1", 0))
        with peer, Link(f"udpout:127.0.0.1:{peer.getsockname()[1]}") as lk:
            got = received(lk, [frames[3]], sender)                    # a stranger, not its peer
            assert got == [] and lk.stats.foreign == 1
            got = received(lk, [frames[3]], peer)
            assert len(got) == 1
    finally:
        sender.close()


def test_the_banner_says_who_may_write_the_barriers():
    from companion.runtime.process import banner
    for writes, text in (("none", "read-only"), ("unsigned", "UNSIGNED"), ("signed", "only by signed GCS messages")):
        core = CompanionCore(PROFILE, BarrierSet(PROFILE, SCN.barriers), CoreConfig(param_writes=writes))
        assert text in banner(core, "v", "c", ["g"])


def test_before_the_vehicle_is_known_commands_are_rejected_for_now_and_its_heartbeat_is_asked_for():
    """A restarted companion knows nothing of the vehicle until its HEARTBEAT: it asks for one at once
    (REQUEST_MESSAGE 0, every 0.2 s) instead of waiting up to a second, and a mode change or a disarm meanwhile is
    TEMPORARILY_REJECTED (a client retries) rather than DENIED (measured: fly gave up re-entering OFFBOARD) or
    forwarded (a disarm in flight during the restart)."""
    core = CompanionCore(PROFILE, BarrierSet(PROFILE, SCN.barriers), CoreConfig())
    asks = [o.msg for t in (0.0, 0.05, 0.21, 0.3, 0.42) for o in core.tick(t)
            if o.to == VEHICLE and o.msg is not None and o.msg.get_type() == "COMMAND_LONG"]
    assert [(m.command, m.param1) for m in asks] == [(M.MAV_CMD_REQUEST_MESSAGE, 0.0)] * 3
    for msg in (cmd(176, 1.0, 6.0), cmd(400, 0.0)):
        out = send(core, msg)
        assert not forwarded(out) and acks(out) == [M.MAV_RESULT_TEMPORARILY_REJECTED]
    m, raw = parsed(M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 129, 6 << 16, 4, 3),
                    new_encoder(1, 1))
    core.from_vehicle(m, raw, 0.5)
    assert not [o for t in (0.7, 1.0) for o in core.tick(t) if o.msg is not None
                and o.msg.get_type() == "COMMAND_LONG" and o.msg.command == M.MAV_CMD_REQUEST_MESSAGE]
    assert forwarded(send(core, cmd(176, 1.0, 6.0)))



def test_poles_are_bounded_by_what_the_vehicles_rate_loop_can_follow():
    """Twice the roll/pitch rate-loop gain (and 100 1/s at most): ArduCopter's 11.5 1/s allows 23, the paper's
    20 1/s allows 40 -- at PARAM_SET and when a barrier set is built."""
    from companion.law.config import BarrierConfig
    apm = load_profile("arducopter-sitl")
    core = CompanionCore(apm, BarrierSet(apm, SCN.barriers), CoreConfig(param_writes="unsigned"))
    send(core, qs_set("QS_TL_POLE1", 30.0), role="gcs")
    assert core.get_param("QS_TL_POLE1") != 30.0 and any("twice" in n for n in core.notes), core.notes
    send(core, qs_set("QS_TL_POLE1", 20.0), role="gcs")
    assert core.get_param("QS_TL_POLE1") == 20.0
    paper = CompanionCore(PROFILE, BarrierSet(PROFILE, SCN.barriers), CoreConfig(param_writes="unsigned"))
    send(paper, qs_set("QS_TL_POLE1", 30.0), role="gcs")
    assert paper.get_param("QS_TL_POLE1") == 30.0
    with pytest.raises(ValueError, match="rate-loop gain"):
        BarrierSet(apm, (BarrierConfig("tilt", (0.0,), (0.5,), 4, (30.0, 30.0)),))
