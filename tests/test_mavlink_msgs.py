"""Claims about the shared vocabulary mavlink_msgs: attitude conversions, AttitudeTarget type_mask
semantics and validation, message builders, vehicle profiles and scenarios.  Link tests (real
sockets) are in test_link.py."""
from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mavlink_msgs import attitude as A
from mavlink_msgs import messages as M
from mavlink_msgs.dialect import mavlink, new_encoder
from mavlink_msgs.profile import ProfileError, ThrustCurve, builtin_profiles, load_profile
from mavlink_msgs.scenario import Reference, builtin_scenarios, load_scenario

PROP = settings(deadline=None, max_examples=200)
PI = math.pi

angle = st.floats(-PI, PI, allow_nan=False)
pitch_ok = st.floats(-PI / 2 + 0.05, PI / 2 - 0.05, allow_nan=False)   # away from gimbal lock
unit_quat = (st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 4)
             .filter(lambda q: sum(v * v for v in q) > 1e-3).map(A.quat_normalize))


def mat(R) -> np.ndarray:
    return np.array(R, dtype=float)


def angdiff(a: float, b: float) -> float:
    return abs(A.wrap_pi(a - b))


def same_rotation(q1, q2, tol=1e-9) -> bool:
    """q and -q are the same rotation."""
    return abs(abs(sum(a * b for a, b in zip(q1, q2))) - 1.0) < tol


def Rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def Ry(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def Rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def axis_angle_rotmat(axis, theta) -> np.ndarray:
    """Rodrigues, independent of the module under test."""
    n = np.asarray(axis, float)
    n = n / np.linalg.norm(n)
    K = np.array([[0, -n[2], n[1]], [n[2], 0, -n[0]], [-n[1], n[0], 0]])
    return np.eye(3) + math.sin(theta) * K + (1 - math.cos(theta)) * K @ K


# ======================================================================================
# attitude.py
# ======================================================================================

@PROP
@given(angle, pitch_ok, angle)
def test_euler_to_quat_to_euler_round_trips_away_from_gimbal_lock(roll, pitch, yaw):
    q = A.euler_to_quat(roll, pitch, yaw)
    assert abs(sum(v * v for v in q) - 1.0) < 1e-12
    r2, p2, y2 = A.quat_to_euler(q)
    assert angdiff(r2, roll) < 1e-9 and abs(p2 - pitch) < 1e-9 and angdiff(y2, yaw) < 1e-9


@PROP
@given(angle, pitch_ok, angle)
def test_rotmat_to_euler_inverts_euler_to_rotmat(roll, pitch, yaw):
    r2, p2, y2 = A.rotmat_to_euler(A.euler_to_rotmat(roll, pitch, yaw))
    assert angdiff(r2, roll) < 1e-9 and abs(p2 - pitch) < 1e-9 and angdiff(y2, yaw) < 1e-9


@PROP
@given(angle, st.floats(-PI / 2, PI / 2), angle)
def test_euler_to_rotmat_is_Rz_yaw_Ry_pitch_Rx_roll(roll, pitch, yaw):
    np.testing.assert_allclose(mat(A.euler_to_rotmat(roll, pitch, yaw)), Rz(yaw) @ Ry(pitch) @ Rx(roll),
                               atol=1e-12)


@PROP
@given(angle, st.floats(-PI / 2, PI / 2), angle)
def test_quat_to_rotmat_is_orthonormal_det1_and_equals_euler_to_rotmat(roll, pitch, yaw):
    R = mat(A.quat_to_rotmat(A.euler_to_quat(roll, pitch, yaw)))
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert abs(np.linalg.det(R) - 1.0) < 1e-12
    np.testing.assert_allclose(R, mat(A.euler_to_rotmat(roll, pitch, yaw)), atol=1e-12)


@PROP
@given(unit_quat)
def test_quat_to_rotmat_of_any_unit_quaternion_is_a_rotation(q):
    R = mat(A.quat_to_rotmat(q))
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert abs(np.linalg.det(R) - 1.0) < 1e-12


def test_conventions_ned_frd_body_to_world():
    # yaw +90°: body forward points east (world +y).
    np.testing.assert_allclose(mat(A.euler_to_rotmat(0, 0, PI / 2)) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    # pitch up: body forward points up (world -z in NED).
    assert (mat(A.euler_to_rotmat(0, 0.3, 0)) @ [1, 0, 0])[2] < 0
    # roll right: body right points down (world +z).
    assert (mat(A.euler_to_rotmat(0.3, 0, 0)) @ [0, 1, 0])[2] > 0
    # quaternion (w, x, y, z) scalar first: 90° about z is (cos45°, 0, 0, sin45°).
    q = A.euler_to_quat(0, 0, PI / 2)
    np.testing.assert_allclose(q, (math.sqrt(0.5), 0, 0, math.sqrt(0.5)), atol=1e-15)


@PROP
@given(unit_quat)
def test_quat_to_rotmat_to_quat_round_trips_with_w_nonnegative(q):
    q2 = A.rotmat_to_quat(A.quat_to_rotmat(q))
    assert q2[0] >= 0
    assert same_rotation(q, q2)
    np.testing.assert_allclose(mat(A.quat_to_rotmat(q2)), mat(A.quat_to_rotmat(q)), atol=1e-12)


axis3 = st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 3).filter(lambda v: sum(x * x for x in v) > 1e-2)


@PROP
@given(axis3, st.floats(PI - 1e-3, PI))
def test_rotmat_to_quat_to_rotmat_round_trips_near_180_degrees(axis, theta):
    R = axis_angle_rotmat(axis, theta)
    Rt = tuple(tuple(row) for row in R)
    np.testing.assert_allclose(mat(A.quat_to_rotmat(A.rotmat_to_quat(Rt))), R, atol=1e-12)


@PROP
@given(axis3, st.floats(0, PI))
def test_rotmat_to_quat_to_rotmat_round_trips_for_any_axis_angle(axis, theta):
    R = axis_angle_rotmat(axis, theta)
    q = A.rotmat_to_quat(tuple(tuple(row) for row in R))
    assert abs(sum(v * v for v in q) - 1) < 1e-12
    np.testing.assert_allclose(mat(A.quat_to_rotmat(q)), R, atol=1e-12)


@pytest.mark.parametrize("axis", [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (1, 0, 1), (0, 1, 1),
                                  (1, 1, 1), (1, -1, 1), (-1, 2, 0.5)])
def test_rotmat_to_quat_exact_180_degree_rotations_every_shepperd_branch(axis):
    R = axis_angle_rotmat(axis, PI)
    q = A.rotmat_to_quat(tuple(tuple(row) for row in R))
    n = np.asarray(axis, float) / np.linalg.norm(axis)
    assert abs(q[0]) < 1e-12                           # 180°: w = 0
    assert abs(abs(float(np.dot(q[1:], n))) - 1) < 1e-12   # vector part = ±axis
    np.testing.assert_allclose(mat(A.quat_to_rotmat(q)), R, atol=1e-12)


def test_rotmat_to_quat_identity():
    assert A.rotmat_to_quat(A.euler_to_rotmat(0, 0, 0)) == (1.0, 0.0, 0.0, 0.0)


@PROP
@given(unit_quat, unit_quat)
def test_quat_multiply_matches_the_product_of_rotation_matrices(a, b):
    ab = A.quat_multiply(a, b)
    np.testing.assert_allclose(mat(A.quat_to_rotmat(ab)), mat(A.quat_to_rotmat(a)) @ mat(A.quat_to_rotmat(b)),
                               atol=1e-12)


@PROP
@given(unit_quat)
def test_quat_conjugate_is_the_inverse(q):
    e = A.quat_multiply(q, A.quat_conjugate(q))
    np.testing.assert_allclose(e, (1, 0, 0, 0), atol=1e-12)


@PROP
@given(st.floats(-1e6, 1e6, allow_nan=False))
def test_wrap_pi_lands_in_minus_pi_to_pi_and_is_the_same_angle(a):
    w = A.wrap_pi(a)
    assert -PI <= w < PI
    assert abs(math.sin(w) - math.sin(a)) < 1e-6 and abs(math.cos(w) - math.cos(a)) < 1e-6


@pytest.mark.parametrize("a", [PI, -PI, 3 * PI, -3 * PI, 0.0, -0.0, math.nextafter(-PI, -4),
                               math.nextafter(PI, 4), math.nextafter(-3 * PI, -10), 2 * PI, -2 * PI])
def test_wrap_pi_edges_never_return_plus_pi(a):
    w = A.wrap_pi(a)
    assert -PI <= w < PI


@pytest.mark.parametrize("q", [(0, 0, 0, 0), (math.nan, 0, 0, 0), (1, math.nan, 0, 0),
                               (math.inf, 0, 0, 0), (1e-200, 0, 0, 0)])
def test_quat_normalize_rejects_zero_nan_and_inf(q):
    # (1e-200)^2 underflows to 0: still "zero".
    with pytest.raises(ValueError, match="cannot normalize"):
        A.quat_normalize(q)


def test_quat_normalize_scales_to_unit():
    np.testing.assert_allclose(A.quat_normalize((2, 0, 0, 0)), (1, 0, 0, 0))
    np.testing.assert_allclose(A.quat_normalize((1, 1, 1, 1)), (0.5, 0.5, 0.5, 0.5))


# ======================================================================================
# messages.py: AttitudeTarget
# ======================================================================================

MASK_BITS = (1, 2, 4, 64, 128)
ALL_MASKS = [sum(c) for n in range(len(MASK_BITS) + 1) for c in itertools.combinations(MASK_BITS, n)]
Q_UNIT = A.euler_to_quat(0.1, -0.2, 0.3)


def target(mask, q=Q_UNIT, rates=(0.1, -0.2, 0.3), thrust=0.5) -> M.AttitudeTarget:
    return M.AttitudeTarget(1234, mask, q, rates, thrust)


def test_mask_constants_are_common_xml_values():
    assert (M.ROLL_RATE_IGNORE, M.PITCH_RATE_IGNORE, M.YAW_RATE_IGNORE) == (1, 2, 4)
    assert (M.THROTTLE_IGNORE, M.ATTITUDE_IGNORE, M.THRUST_BODY_SET) == (64, 128, 32)


@pytest.mark.parametrize("mask", ALL_MASKS)
def test_type_mask_semantics_for_every_combination_of_bits_1_2_4_64_128(mask):
    t = target(mask)
    for axis, bit in enumerate((1, 2, 4)):
        assert t.rate_valid(axis) == (not mask & bit)
        assert t.commanded_rates()[axis] == (t.rates[axis] if not mask & bit else 0.0)
    assert t.all_rates_valid == (mask & 7 == 0)
    assert t.attitude_valid == (not mask & 128)
    assert t.thrust_valid == (not mask & 64)
    assert t.is_rates_thrust == (mask == 128)
    assert len(ALL_MASKS) == 32


def test_rates_thrust_builder_is_mavsdk_attitude_rate_command():
    t = M.AttitudeTarget.rates_thrust(0.1, 0.2, 0.3, 0.6, time_boot_ms=42)
    assert t.type_mask == 128 and t.q == (0.0, 0.0, 0.0, 0.0)
    assert t.is_rates_thrust and t.validate() is None and t.validate(all_or_no_rates=True) is None
    assert t.commanded_rates() == (0.1, 0.2, 0.3) and t.thrust == 0.6 and t.time_boot_ms == 42


def test_validate_accepts_mavsdk_mask_128_with_zero_quaternion():
    assert target(128, q=(0.0, 0.0, 0.0, 0.0)).validate() is None


@pytest.mark.parametrize("mask", [m for m in ALL_MASKS if not m & 128])
def test_validate_rejects_zero_quaternion_when_attitude_is_used(mask):
    assert "norm" in target(mask, q=(0.0, 0.0, 0.0, 0.0)).validate()


@pytest.mark.parametrize("q", [(1.01, 0, 0, 0), (0.5, 0.5, 0.5, 0.4), (2, 0, 0, 0)])
def test_validate_rejects_non_unit_quaternion(q):
    assert "norm" in target(0, q=q).validate()


def test_validate_accepts_unit_quaternion_within_tolerance():
    assert target(0, q=(1.0 + 0.5e-3, 0, 0, 0)).validate() is None
    assert target(0, q=Q_UNIT).validate() is None


BAD = [math.nan, math.inf, -math.inf]


@pytest.mark.parametrize("bad", BAD)
@pytest.mark.parametrize("axis", [0, 1, 2])
def test_validate_rejects_nonfinite_used_rate(bad, axis):
    rates = [0.1, 0.2, 0.3]
    rates[axis] = bad
    assert f"body rate {'pqr'[axis]}" in target(128, rates=tuple(rates)).validate()


@pytest.mark.parametrize("bad", BAD)
def test_validate_rejects_nonfinite_used_thrust_and_quaternion(bad):
    assert "thrust" in target(128, thrust=bad).validate()
    assert "not finite" in target(0, q=(bad, 0, 0, 0)).validate()


@pytest.mark.parametrize("bad", BAD)
def test_validate_ignores_nonfinite_values_in_ignored_fields(bad):
    assert target(128, q=(bad, bad, bad, bad)).validate() is None
    assert target(128 | 64, thrust=bad).validate() is None
    assert target(128 | 7, rates=(bad, bad, bad)).validate() is None
    assert target(128 | 2, rates=(0.1, bad, 0.3)).validate() is None
    assert target(0 | 1 | 4, rates=(bad, 0.2, bad)).validate() is None


def test_validate_rejects_rates_beyond_gyro_range():
    assert "beyond" in target(128, rates=(M.MAX_BODY_RATE * 1.01, 0, 0)).validate()
    assert target(128, rates=(M.MAX_BODY_RATE, -M.MAX_BODY_RATE, 0)).validate() is None


@pytest.mark.parametrize("thrust", [-0.01, 1.01, -1.0, 2.0])
def test_validate_rejects_thrust_outside_0_1(thrust):
    assert "outside [0, 1]" in target(128, thrust=thrust).validate()


@pytest.mark.parametrize("thrust", [0.0, 1.0, 0.5])
def test_validate_accepts_thrust_at_the_ends_of_0_1(thrust):
    assert target(128, thrust=thrust).validate() is None


@pytest.mark.parametrize("mask", ALL_MASKS)
def test_partial_rate_masks_rejected_only_with_all_or_no_rates(mask):
    t = target(mask)
    partial = mask & 7 not in (0, 7)
    assert t.validate() is None
    strict = t.validate(all_or_no_rates=True)
    assert (strict is not None) == partial
    if partial:
        assert "all three or none" in strict


@pytest.mark.parametrize("mask", [32, 32 | 128, 8, 16, 8 | 128])
def test_validate_rejects_thrust_body_bit_32_and_unknown_bits(mask):
    assert target(mask).validate() is not None
    assert "bit 5" in target(32 | 128).validate()


def _over_the_wire(msg):
    enc = new_encoder(255, 190)
    data = msg.pack(enc)
    parser = mavlink.MAVLink(None)
    out = parser.parse_buffer(data)
    assert out is not None and len(out) == 1
    return out[0]


f32 = st.floats(-1e6, 1e6, allow_nan=False, width=32)


@PROP
@given(st.integers(0, 2**32 - 1), st.sampled_from(ALL_MASKS), st.tuples(f32, f32, f32, f32),
       st.tuples(f32, f32, f32), st.floats(0, 1, width=32), st.integers(0, 255), st.integers(0, 255))
def test_attitude_target_round_trips_through_pymavlink_exactly_at_float32(tb, mask, q, rates, thrust, ts, tc):
    t = M.AttitudeTarget(tb, mask, q, rates, thrust, ts, tc)
    msg = _over_the_wire(t.to_msg())
    assert msg.get_type() == "SET_ATTITUDE_TARGET"
    assert M.AttitudeTarget.from_msg(msg) == t     # width=32 values survive exactly


@PROP
@given(st.tuples(*[st.floats(-10, 10, allow_nan=False)] * 4), st.floats(0, 1))
def test_attitude_target_round_trip_keeps_float64_values_to_float32_precision(q, thrust):
    t = M.AttitudeTarget(1, 0, q, (0.1, 0.2, 0.3), thrust)
    back = M.AttitudeTarget.from_msg(_over_the_wire(t.to_msg()))
    np.testing.assert_allclose(back.q, np.float32(q), rtol=0, atol=0)
    assert back.thrust == float(np.float32(thrust))
    np.testing.assert_allclose(back.rates, np.float32((0.1, 0.2, 0.3)), rtol=0, atol=0)


def test_attitude_target_time_boot_ms_wraps_to_uint32():
    t = M.AttitudeTarget(2**32 + 5, 128, (0, 0, 0, 0), (0, 0, 0), 0.5)
    assert M.AttitudeTarget.from_msg(_over_the_wire(t.to_msg())).time_boot_ms == 5


def test_from_msg_reads_attitude_target_telemetry_without_target_ids():
    msg = mavlink.MAVLink_attitude_target_message(7, 128, [1, 0, 0, 0], 0.1, 0.2, 0.3, 0.4)
    t = M.AttitudeTarget.from_msg(_over_the_wire(msg))
    assert t.type_mask == 128 and t.target_system == 0 and abs(t.thrust - 0.4) < 1e-7


# ======================================================================================
# messages.py: builders and helpers
# ======================================================================================

def test_statustext_short_text_is_one_message_with_id_zero():
    [m] = M.statustext(mavlink.MAV_SEVERITY_INFO, "hello")
    m = _over_the_wire(m)
    assert (m.text, m.id, m.chunk_seq, m.severity) == ("hello", 0, 0, mavlink.MAV_SEVERITY_INFO)


def test_statustext_exactly_50_bytes_is_one_message():
    [m] = M.statustext(mavlink.MAV_SEVERITY_INFO, "x" * 50)
    assert _over_the_wire(m).text == "x" * 50 and m.id == 0


@pytest.mark.parametrize("n", [51, 99, 100, 101, 150, 333])
def test_statustext_long_text_chunks_share_id_increase_seq_and_reassemble(n):
    text = "".join(chr(ord("a") + i % 26) for i in range(n))
    msgs = [_over_the_wire(m) for m in M.statustext(mavlink.MAV_SEVERITY_WARNING, text)]
    assert len(msgs) >= 2
    assert len({m.id for m in msgs}) == 1 and msgs[0].id != 0
    assert [m.chunk_seq for m in msgs] == list(range(len(msgs)))
    assert all(len(m.text.encode()) <= 50 for m in msgs)
    assert "".join(m.text for m in msgs) == text
    # Receivers stop at the first chunk holding a NUL (shorter than 50); only the last does.
    assert [len(m.text) < 50 for m in msgs] == [False] * (len(msgs) - 1) + [True]


def test_param_id_handles_str_and_nul_padded_bytes():
    msg = _over_the_wire(M.param_value("QS_LV_LIM1", 1.25, 3, 10))
    assert M.param_id(msg) == "QS_LV_LIM1"
    assert msg.param_value == 1.25 and msg.param_index == 3 and msg.param_count == 10
    msg.param_id = b"QS_TILT\x00\x00\x00\x00\x00\x00\x00\x00\x00"   # older pymavlink: bytes
    assert M.param_id(msg) == "QS_TILT"
    msg.param_id = "QS_TILT\x00junk"
    assert M.param_id(msg) == "QS_TILT"
    msg.param_id = b"ABCDEFGHIJKLMNOP"                               # 16 chars, no NUL
    assert M.param_id(msg) == "ABCDEFGHIJKLMNOP"


def test_nonfinite_fields_finds_nan_and_inf_inside_arrays_and_scalars():
    msg = mavlink.MAVLink_set_attitude_target_message(0, 1, 1, 128, [0, math.nan, 0, 0], 0, math.inf, 0, 0.5)
    assert M.nonfinite_fields(msg) == ["q", "body_pitch_rate"]
    wire = _over_the_wire(msg)
    assert sorted(M.nonfinite_fields(wire)) == ["body_pitch_rate", "q"]
    ok = mavlink.MAVLink_set_attitude_target_message(0, 1, 1, 128, [1, 0, 0, 0], 0, 0, 0, 0.5)
    assert M.nonfinite_fields(ok) == []


def test_heartbeat_and_command_ack_builders_pack_and_parse():
    hb = _over_the_wire(M.heartbeat(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, custom_mode=7))
    assert (hb.type, hb.autopilot, hb.custom_mode, hb.mavlink_version) == (2, 12, 7, 3)
    ack = _over_the_wire(M.command_ack(400, mavlink.MAV_RESULT_ACCEPTED, 255, 190))
    assert (ack.command, ack.result, ack.target_system, ack.target_component) == (400, 0, 255, 190)


# ======================================================================================
# profile.py
# ======================================================================================

PAPER_TOML = (Path(M.__file__).parent / "profiles" / "paper.toml").read_text()

ROTORS_ACTUATOR = '''[actuator]
model = "rotors"
rotor_thrust_max = 9.0
yaw_moment_ratio = 0.016
'''


def write_profile(tmp_path, text, name="p.toml") -> str:
    p = tmp_path / name
    p.write_text(text)
    return str(p)


def edit(old: str, new: str, text: str = PAPER_TOML) -> str:
    assert text.count(old) == 1, old
    return text.replace(old, new)


def replace_actuator(text: str, new_section: str) -> str:
    start = text.index("[actuator]")
    end = text.index("[thrust_curve]")
    return text[:start] + new_section + "\n" + text[end:]


def test_paper_profile_is_builtin_and_loads_table_I_values():
    assert "paper" in builtin_profiles()
    p = load_profile("paper")
    assert p.name == "paper" and p.path == "built-in profile 'paper'"
    f = p.frame
    assert (f.mass, f.gravity, f.arm_length, f.inertia, f.kf, f.kw) == (0.45, 9.81, 0.24, (0.091, 0.091, 0.182),
                                                                        0.88, 1.0)
    assert p.actuator.model == "ideal" and p.actuator.thrust_max == 36.0
    assert p.actuator.torque_max == (20.0, 20.0, 20.0)
    assert p.thrust_curve == ThrustCurve("linear", 0.0)
    assert p.rate_gain == (20.0, 20.0, 20.0) and p.attitude_gain == 8.0
    # Gains and poles are quadsafe's choices (not Table I): only their shape is fixed here.
    assert len(p.control.kp) == 3 and 0 < p.control.tilt_max < 1
    assert len(p.poles.lateral_position) == 4 and len(p.poles.altitude_velocity) == 1
    assert abs(p.hover_thrust - 0.45 * 9.81 / 36.0) < 1e-12


def test_profile_loads_from_a_path_and_records_it(tmp_path):
    path = write_profile(tmp_path, PAPER_TOML)
    p = load_profile(path)
    assert p.path == path and p.frame.mass == 0.45


@pytest.mark.parametrize("old,new,must_name", [
    ("kf = 0.88", "kf = 0.88\nbogus = 1", "bogus"),                               # unknown key
    ("kf = 0.88\n", "", "kf"),                                                   # missing key
    ("mass = 0.45", 'mass = "heavy"', "[frame].mass"),                           # wrong type
    ("mass = 0.45", "mass = true", "[frame].mass"),                              # bool is not a number
    ("mass = 0.45", "mass = -0.45", "[frame].mass"),                             # negative mass
    ("mass = 0.45", "mass = 0", "[frame].mass"),
    ("inertia = [0.091, 0.091, 0.182]", "inertia = [0.091, 0.091]", "[frame].inertia"),
    ("inertia = [0.091, 0.091, 0.182]", "inertia = [0.091, -0.091, 0.182]", "[frame].inertia"),
    ("tilt = [10.0, 10.0]", "tilt = [10.0]", "[poles].tilt"),                    # wrong-length poles
    ("lateral_position = [4.0, 4.0, 4.0, 4.0]", "lateral_position = [4.0, 4.0, 4.0]", "[poles].lateral_position"),
    ("altitude_velocity = [4.0]", "altitude_velocity = [-4.0]", "[poles].altitude_velocity"),
    ('model = "ideal"', 'model = "magic"', "model"),
    ('kind = "linear"', 'kind = "cubic"', "kind"),
    ('kind = "linear"', 'kind = "expo"\nexpo = 1.0', "expo"),
    ("tilt_max = 0.4", "tilt_max = 1.2", "tilt_max"),
    ("position = 0.02", "position = -0.02", "[noise].position"),
    ("gain = 8.0", "gain = [8.0]", "[attitude_loop].gain"),
    ("[rate_loop]", "[rate_loops]", "rate_loop"),                                # misspelt section
    ('name = "paper"', "name = 3", "name"),
])
def test_bad_profile_is_a_profile_error_naming_the_key_and_file(tmp_path, old, new, must_name):
    path = write_profile(tmp_path, edit(old, new))
    with pytest.raises(ProfileError) as e:
        load_profile(path)
    assert must_name in str(e.value)


@pytest.mark.parametrize("text", ["mass = = 1", "[frame\nmass = 1", "name = 'unterminated"])
def test_profile_bad_toml_is_a_profile_error_naming_the_file(tmp_path, text):
    path = write_profile(tmp_path, text, "broken.toml")
    with pytest.raises(ProfileError, match="broken.toml.*not valid TOML"):
        load_profile(path)


def test_unknown_profile_name_lists_the_builtins():
    with pytest.raises(ProfileError, match="no-such-profile.*paper"):
        load_profile("no-such-profile")


@PROP
@given(st.floats(0, 1), st.floats(0, 0.99), st.floats(1, 100))
def test_expo_thrust_curve_to_newtons_and_to_normalized_are_inverses_on_0_1(t, e, fmax):
    c = ThrustCurve("expo", e)
    f = c.to_newtons(t, fmax)
    assert 0 <= f <= fmax * (1 + 1e-12)
    assert abs(c.to_normalized(f, fmax) - t) < 1e-9
    assert abs(c.to_newtons(c.to_normalized(t * fmax, fmax), fmax) - t * fmax) < 1e-9 * fmax


@PROP
@given(st.floats(-0.5, 1.5), st.floats(1, 100))
def test_linear_thrust_curve_is_scaling_clamped_to_0_1(t, fmax):
    c = ThrustCurve("linear")
    tc = min(1.0, max(0.0, t))
    assert c.to_newtons(t, fmax) == tc * fmax
    assert abs(c.to_normalized(tc * fmax, fmax) - tc) < 1e-15


def test_expo_thrust_curve_matches_ardupilot_formula_and_is_monotone():
    c = ThrustCurve("expo", 0.65)
    assert abs(c.to_newtons(0.5, 10.0) - ((1 - 0.65) * 0.5 + 0.65 * 0.25) * 10.0) < 1e-12
    ts = np.linspace(0, 1, 101)
    fs = [c.to_newtons(t, 10.0) for t in ts]
    assert all(b > a for a, b in zip(fs, fs[1:])) and fs[0] == 0 and abs(fs[-1] - 10) < 1e-12


def rotors_profile(tmp_path):
    return load_profile(write_profile(tmp_path, replace_actuator(PAPER_TOML, ROTORS_ACTUATOR), "rotors.toml"))


def test_rotors_profile_derives_total_thrust_and_torque_bounds(tmp_path):
    p = rotors_profile(tmp_path)
    a = 0.24 / math.sqrt(2)
    assert p.actuator.model == "rotors" and p.actuator.thrust_max == 36.0
    assert p.actuator.rotor_thrust_max == 9.0 and p.actuator.yaw_moment_ratio == 0.016
    np.testing.assert_allclose(p.actuator.torque_max, (2 * a * 9, 2 * a * 9, 2 * 0.016 * 9))


def test_rotors_profile_rejects_ideal_keys(tmp_path):
    path = write_profile(tmp_path, replace_actuator(PAPER_TOML, ROTORS_ACTUATOR + "thrust_max = 36.0\n"))
    with pytest.raises(ProfileError, match="thrust_max"):
        load_profile(path)


def test_mixer_rows_are_thrust_sum_and_r_cross_minus_f_z(tmp_path):
    p = rotors_profile(tmp_path)
    A_ = np.array(p.mixer())
    k = p.actuator.yaw_moment_ratio
    assert A_.shape == (4, 4)
    np.testing.assert_array_equal(A_[0], [1, 1, 1, 1])        # F = Σ f_i
    for i, (x, y, spin) in enumerate(p.rotor_positions()):
        f = np.zeros(4)
        f[i] = 2.5
        wrench = A_ @ f
        torque = np.cross([x, y, 0.0], [0.0, 0.0, -2.5])        # thrust along -z (up) in FRD
        np.testing.assert_allclose(wrench[1:3], torque[:2], atol=1e-15)
        assert wrench[3] == spin * k * 2.5
        assert math.isclose(math.hypot(x, y), p.frame.arm_length)


def test_front_right_rotor_alone_rolls_left_pitches_up_and_yaws_right(tmp_path):
    p = rotors_profile(tmp_path)
    x, y, _ = p.rotor_positions()[0]
    assert x > 0 and y > 0                                      # front-right in FRD
    F, tx, ty, tz = np.array(p.mixer()) @ [1.0, 0, 0, 0]
    assert F == 1.0 and tx < 0 and ty > 0
    # Rotor 1 of quad-X spins CCW (seen from above): its reaction torque yaws the body clockwise,
    # +z in NED.  ArduPilot AP_MotorsMatrix: motor 1 YAW_FACTOR_CCW = +1 for positive yaw.
    assert tz > 0


def test_rotor_order_is_quad_x_numbering_with_ccw_and_cw_pairs(tmp_path):
    pos = rotors_profile(tmp_path).rotor_positions()
    quadrant = [(math.copysign(1, x), math.copysign(1, y)) for x, y, _ in pos]
    assert quadrant == [(1, 1), (-1, -1), (1, -1), (-1, 1)]     # FR, BL, FL, BR
    assert [s for *_, s in pos] == [1, 1, -1, -1]               # diagonal pairs share a spin


def test_mixer_is_invertible_for_a_rotors_profile_and_hover_splits_evenly(tmp_path):
    p = rotors_profile(tmp_path)
    A_ = np.array(p.mixer())
    assert abs(np.linalg.det(A_)) > 1e-9
    f = np.linalg.solve(A_, [p.frame.mass * p.frame.gravity, 0, 0, 0])
    np.testing.assert_allclose(f, [p.frame.mass * p.frame.gravity / 4] * 4)
    rng = np.random.default_rng(0)
    for _ in range(20):
        w = rng.normal(size=4)
        np.testing.assert_allclose(A_ @ np.linalg.solve(A_, w), w, atol=1e-12)


# ======================================================================================
# scenario.py
# ======================================================================================

SCENARIO = '''name = "t"
description = "test"
profile = "paper"
duration = 3.0
seed = 2
noise = 0.5

[initial]
position = [0, 0, -3]

[reference]
amplitude = [3, 3, 3]
omega = [0.5, 0.4, 0.3]
offset = [0, 0, -3]

[[barrier]]
kind = "lateral_velocity"
center = [0, 0]
limit = [4, 2]
r = 4
poles = [10, 10, 10]

[[event]]
t = 10.0
set = { QS_LV_LIM1 = 1.25 }

[[event]]
t = 2.0
set = { QS_LV_LIM2 = 0.9 }
'''


def test_builtin_hover_scenario_loads():
    assert "hover" in builtin_scenarios()
    s = load_scenario("hover")
    assert s.profile == "paper" and s.duration == 5.0 and s.barriers == ()
    assert s.initial.position == (0.0, 0.0, -3.0) and s.reference.yaw == 0.0
    assert s.reference.position(1.0) == (0.0, 0.0, -3.0)
    load_profile(s.profile)


def test_scenario_file_loads_with_defaults_and_sorted_events(tmp_path):
    s = load_scenario(write_profile(tmp_path, SCENARIO, "s.toml"))
    [b] = s.barriers
    assert b.kind == "lateral_velocity" and b.limit == (4.0, 2.0) and b.poles == (10.0,) * 3 and b.enabled
    assert [e.t for e in s.events] == [2.0, 10.0]
    assert s.reference.yaw == "atan2" and s.wind.force == (0.0, 0.0, 0.0)
    assert s.initial.velocity == (0.0, 0.0, 0.0) and s.seed == 2 and s.noise == 0.5


@pytest.mark.parametrize("old,new,must_name", [
    ('kind = "lateral_velocity"', 'kind = "lateral_magic"', "lateral_magic"),      # unknown barrier kind
    ("r = 4", "r = 3", ".r"),                                                     # non-even r
    ("r = 4", "r = 0", ".r"),
    ("r = 4", "r = 4.0", ".r"),
    ("poles = [10, 10, 10]", "poles = [10, 10]", "poles"),                        # wrong-length poles
    ("limit = [4, 2]", "limit = [4, -2]", "limit"),
    ("center = [0, 0]", "center = [0]", "center"),
    ("seed = 2", "seed = -1", "seed"),
    ("seed = 2", "seed = 1.5", "seed"),
    ("duration = 3.0", "duration = 0", "duration"),
    ("noise = 0.5", "nosie = 0.5", "nosie"),                                       # unknown key
    ('description = "test"\n', "", "description"),                                # missing key
    ("position = [0, 0, -3]", "position = [0, 0, -3]\nspeed = 1", "speed"),
    ("set = { QS_LV_LIM1 = 1.25 }", "set = { QS_A_VERY_LONG_PARAM_ID = 1.25 }", "16"),
    ("set = { QS_LV_LIM1 = 1.25 }", "set = {}", "set"),
    ("offset = [0, 0, -3]", 'offset = [0, 0, -3]\nyaw = "north"', "[reference].yaw"),
])
def test_bad_scenario_is_a_profile_error_naming_the_key(tmp_path, old, new, must_name):
    path = write_profile(tmp_path, edit(old, new, SCENARIO), "s.toml")
    with pytest.raises(ProfileError) as e:
        load_scenario(path)
    assert must_name in str(e.value)


def test_scenario_bad_toml_and_missing_file_are_profile_errors(tmp_path):
    with pytest.raises(ProfileError, match="bad.toml.*not valid TOML"):
        load_scenario(write_profile(tmp_path, "name = = 1", "bad.toml"))
    with pytest.raises(ProfileError, match="no such file"):
        load_scenario(str(tmp_path / "missing.toml"))


ref_axis = st.tuples(st.floats(-5, 5), st.floats(0, 2), st.floats(-5, 5))


@PROP
@given(st.tuples(ref_axis, ref_axis, ref_axis), st.floats(-20, 20))
def test_reference_derivatives_match_finite_differences_of_position(axes, t):
    ref = Reference(*[tuple(ax[i] for ax in axes) for i in range(3)])
    p, v, acc = ref.derivatives(t)
    assert p == ref.position(t)
    P = lambda tt: np.array(ref.position(tt))                    # noqa: E731
    h = 1e-3   # fourth-order central differences: truncation ~h^4 |a| w^5, far below 1e-6
    v_fd = (-P(t + 2 * h) + 8 * P(t + h) - 8 * P(t - h) + P(t - 2 * h)) / (12 * h)
    np.testing.assert_allclose(v, v_fd, rtol=0, atol=1e-6)
    h = 1e-2
    a_fd = (-P(t + 2 * h) + 16 * P(t + h) - 30 * P(t) + 16 * P(t - h) - P(t - 2 * h)) / (12 * h * h)
    np.testing.assert_allclose(acc, a_fd, rtol=0, atol=1e-6)


def test_reference_yaw_atan2_follows_the_position():
    ref = Reference((3, 3, 0), (0.5, 0.5, 0), (0, 0, -3))
    x, y, _ = ref.position(1.0)
    assert ref.yaw_at(1.0) == math.atan2(y, x)
    assert Reference((0, 0, 0), (0, 0, 0), (0, 0, 0), 0.7).yaw_at(5.0) == 0.7
