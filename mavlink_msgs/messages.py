"""Typed views of the MAVLink messages quadsafe uses, and builders for the rest.

SET_ATTITUDE_TARGET / ATTITUDE_TARGET ``type_mask`` (ATTITUDE_TARGET_TYPEMASK in common.xml):
bit 0/1/2 (1, 2, 4) ignore body roll/pitch/yaw rate, bit 5 (32) thrust_body set (not in
pymavlink's bundled dialect, so refused), bit 6 (64) ignore thrust, bit 7 (128) ignore attitude.
MAVSDK's attitude-rate offboard stream is type_mask 128 with q = [0, 0, 0, 0]: an all-zero
quaternion is legal only when the attitude is ignored.  ArduPilot honours body rates all three or
none (``all_or_no_rates``); PX4 and the bundled plant accept any subset (an ignored rate axis is
commanded to zero).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from .attitude import Quat
from .dialect import mavlink

ROLL_RATE_IGNORE = mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE    # 1
PITCH_RATE_IGNORE = mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE  # 2
YAW_RATE_IGNORE = mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE      # 4
THRUST_BODY_SET = 32
THROTTLE_IGNORE = mavlink.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE           # 64
ATTITUDE_IGNORE = mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE           # 128
RATES_IGNORE = ROLL_RATE_IGNORE | PITCH_RATE_IGNORE | YAW_RATE_IGNORE
KNOWN_MASK_BITS = RATES_IGNORE | THRUST_BODY_SET | THROTTLE_IGNORE | ATTITUDE_IGNORE
# MAVSDK's set_attitude_rate(): thrust + three body rates, attitude ignored.
MASK_RATES_THRUST = ATTITUDE_IGNORE

# Body rates beyond this are not a command any frame can follow (2000 deg/s, a gyro's range).
MAX_BODY_RATE = math.radians(2000.0)
UNIT_QUAT_TOL = 1e-3


@dataclass(frozen=True, slots=True)
class AttitudeTarget:
    """SET_ATTITUDE_TARGET (or ATTITUDE_TARGET) as a value: SI units, rates rad/s, thrust 0..1."""

    time_boot_ms: int
    type_mask: int
    q: Quat
    rates: tuple[float, float, float]
    thrust: float
    target_system: int = 1
    target_component: int = 1

    @classmethod
    def rates_thrust(cls, p: float, q: float, r: float, thrust: float, *, time_boot_ms: int = 0,
                     target_system: int = 1, target_component: int = 1) -> "AttitudeTarget":
        """The command quadsafe sends and expects: thrust + all three body rates (type_mask 128)."""
        return cls(time_boot_ms, MASK_RATES_THRUST, (0.0, 0.0, 0.0, 0.0), (p, q, r), thrust,
                   target_system, target_component)

    @classmethod
    def from_msg(cls, msg) -> "AttitudeTarget":
        return cls(
            int(msg.time_boot_ms), int(msg.type_mask), tuple(float(v) for v in msg.q),
            (float(msg.body_roll_rate), float(msg.body_pitch_rate), float(msg.body_yaw_rate)),
            float(msg.thrust),
            int(getattr(msg, "target_system", 0)), int(getattr(msg, "target_component", 0)),
        )

    def to_msg(self):
        return mavlink.MAVLink_set_attitude_target_message(
            self.time_boot_ms & 0xFFFFFFFF, self.target_system, self.target_component, self.type_mask,
            list(self.q), self.rates[0], self.rates[1], self.rates[2], self.thrust)

    # -- type_mask semantics -------------------------------------------------------------
    @property
    def attitude_valid(self) -> bool:
        return not self.type_mask & ATTITUDE_IGNORE

    @property
    def thrust_valid(self) -> bool:
        return not self.type_mask & THROTTLE_IGNORE

    def rate_valid(self, axis: int) -> bool:
        return not self.type_mask & (1 << axis)

    @property
    def all_rates_valid(self) -> bool:
        return not self.type_mask & RATES_IGNORE

    @property
    def is_rates_thrust(self) -> bool:
        """Thrust + all three body rates with the attitude ignored: what the safety filter guards."""
        return (self.type_mask & (RATES_IGNORE | THROTTLE_IGNORE | ATTITUDE_IGNORE | THRUST_BODY_SET)
                == ATTITUDE_IGNORE)

    def commanded_rates(self) -> tuple[float, float, float]:
        """Body rates to follow: ignored axes are zero."""
        return tuple(v if self.rate_valid(i) else 0.0 for i, v in enumerate(self.rates))

    def validate(self, *, all_or_no_rates: bool = False) -> str | None:
        """Why this command cannot be followed, or None if it can."""
        if self.type_mask & ~KNOWN_MASK_BITS & 0xFF:
            return f"type_mask {self.type_mask} has unknown bits"
        if self.type_mask & THRUST_BODY_SET:
            return "type_mask bit 5 (thrust_body) is not supported by this dialect"
        if all_or_no_rates and (self.type_mask & RATES_IGNORE) not in (0, RATES_IGNORE):
            return f"type_mask {self.type_mask}: body rates must be all three or none"
        for i, v in enumerate(self.rates):
            if self.rate_valid(i) and not (math.isfinite(v) and abs(v) <= MAX_BODY_RATE):
                return f"body rate {'pqr'[i]}={v!r} is not finite or beyond {MAX_BODY_RATE:.1f} rad/s"
        if self.thrust_valid and not (math.isfinite(self.thrust) and 0.0 <= self.thrust <= 1.0):
            return f"thrust {self.thrust!r} outside [0, 1]"
        if self.attitude_valid:
            if not all(math.isfinite(v) for v in self.q):
                return f"quaternion {self.q!r} is not finite"
            n = math.sqrt(sum(v * v for v in self.q))
            if abs(n - 1.0) > UNIT_QUAT_TOL:
                return f"quaternion norm {n:.6f} is not 1"
        return None


# SET_POSITION_TARGET_LOCAL_NED with only the velocity valid (position, acceleration, yaw and yaw rate ignored):
# MAVSDK's set_velocity_ned, ArduPilot GUIDED's velocity target.  Velocity zero is a brake to a stop.
VELOCITY_ONLY_MASK = (mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
                      | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
                      | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
                      | mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)


def stop_target(time_boot_ms: int, target_system: int, target_component: int):
    """SET_POSITION_TARGET_LOCAL_NED: velocity zero in MAV_FRAME_LOCAL_NED, everything else ignored."""
    return mavlink.MAVLink_set_position_target_local_ned_message(
        int(time_boot_ms) & 0xFFFFFFFF, target_system, target_component, mavlink.MAV_FRAME_LOCAL_NED,
        VELOCITY_ONLY_MASK, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def is_stop_target(msg) -> bool:
    """A SET_POSITION_TARGET_LOCAL_NED that :func:`stop_target` would have built (any time and target)."""
    return (msg.coordinate_frame == mavlink.MAV_FRAME_LOCAL_NED and msg.type_mask == VELOCITY_ONLY_MASK
            and msg.vx == 0.0 and msg.vy == 0.0 and msg.vz == 0.0)


def nonfinite_fields(msg) -> list[str]:
    """Names of float fields of a decoded message that are NaN or infinite (arrays included)."""
    bad = []
    isfinite = math.isfinite
    for name in msg.get_fieldnames():      # every telemetry message of every reader: plain loops, no generators
        v = getattr(msg, name)
        if type(v) is float:
            if not isfinite(v):
                bad.append(name)
        elif isinstance(v, (list, tuple)):
            for x in v:
                if isinstance(x, float) and not isfinite(x):
                    bad.append(name)
                    break
        elif isinstance(v, float) and not isfinite(v):
            bad.append(name)
    return bad


# -- builders (thin, so that call sites read like the spec) ------------------------------

def heartbeat(mav_type: int, autopilot: int, base_mode: int = 0, custom_mode: int = 0,
              system_status: int = mavlink.MAV_STATE_STANDBY):
    return mavlink.MAVLink_heartbeat_message(mav_type, autopilot, base_mode, custom_mode,
                                             system_status, 3)


def statustext(severity: int, text: str) -> list:
    """STATUSTEXT messages for ``text``: 50 characters a chunk, chunks tied by id (MAVLink 2).  ASCII only: GCSs
    show other bytes as garbage, and a chunk boundary can split a UTF-8 character (measured in MAVProxy)."""
    data = text.replace("±", "+-").replace("→", "->").replace("σ", "sigma").encode("ascii", "replace")
    if len(data) <= 50:
        return [mavlink.MAVLink_statustext_message(severity, data, 0, 0)]
    msg_id = (hash(text) & 0xFFFE) + 1
    chunks = [data[i:i + 50] for i in range(0, len(data), 50)]
    if len(data) % 50 == 0:
        # A NUL in the text marks the last chunk (common.xml chunk_seq): a text that fills its
        # last chunk exactly needs an empty terminating chunk, or receivers wait for more.
        chunks.append(b"")
    return [mavlink.MAVLink_statustext_message(severity, c, msg_id, k) for k, c in enumerate(chunks)]


def command_ack(command: int, result: int, target_system: int = 0, target_component: int = 0):
    return mavlink.MAVLink_command_ack_message(command, result, 0, 0, target_system, target_component)


F32_MAX = 3.4028234663852886e38


def f32(v: float) -> float:
    """A value packed into a MAVLink float field: beyond float32's range pymavlink raises OverflowError
    (measured: the companion died on one); NaN and ±inf pack as they are."""
    v = float(v)
    return v if not math.isfinite(v) or abs(v) <= F32_MAX else math.copysign(math.inf, v)


def param_value(name: str, value: float, index: int, count: int,
                param_type: int = mavlink.MAV_PARAM_TYPE_REAL32):
    return mavlink.MAVLink_param_value_message(name.encode("ascii"), f32(value), param_type, count, index)


def param_id(msg) -> str:
    """A PARAM_* message's id as str (pymavlink may hand back bytes or str, NUL padded)."""
    pid = msg.param_id
    if isinstance(pid, bytes):
        pid = pid.decode("ascii", "replace")
    return pid.split("\x00", 1)[0]
