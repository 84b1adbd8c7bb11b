"""The emulated autopilot's parameters (the MAVLink parameter protocol, on component 1).

A small, fixed table per dialect, sorted by name, every value sent as MAV_PARAM_TYPE_REAL32 except
PX4's integer parameters, which go byte-wise as PX4 sends them (an INT32 in the float's four bytes).
Values derived from the profile are marked; the rest are the autopilot's defaults.  What each
one does in the plant is in ``DOC`` (several are informational only: their real effect is on
controllers the plant does not model).
"""
from __future__ import annotations

import math
import struct

from mavlink_msgs.dialect import mavlink

REAL32 = mavlink.MAV_PARAM_TYPE_REAL32
INT32 = mavlink.MAV_PARAM_TYPE_INT32

GUID_OPTIONS_SET_ATTITUDE_TARGET_THRUST = 8      # ArduCopter GUID_OPTIONS bit 3: thrust is throttle

DOC = {
    # ArduCopter
    "ATC_ANGLE_BOOST": "1: throttle-mode thrust is divided by cos(tilt) (AC_AttitudeControl angle boost)",
    "ATC_INPUT_TC": "informational (the rate loop is the profile's)",
    "GUID_OPTIONS": "bit 3 (8): SET_ATTITUDE_TARGET.thrust is throttle, else a climb-rate demand",
    "GUID_TIMEOUT": "s without an attitude target before GUIDED levels and holds altitude; a velocity target stops",
    "MOT_THST_EXPO": "informational (the profile's thrust-curve expo)",
    "MOT_THST_HOVER": "informational (the profile's hover thrust; ArduCopter learns it)",
    "SYSID_THISMAV": "informational (the plant is always system 1)",
    "WPNAV_SPEED_DN": "cm/s: the climb-rate demand at thrust 0; the position targets' fastest descent",
    "WPNAV_SPEED_UP": ("cm/s: the climb-rate demand at thrust 1, the NAV_TAKEOFF climb rate, the position targets' "
                       "fastest climb"),
    # PX4
    "COM_DISARM_LAND": "s on the ground after a Land failsafe before disarming (< 0: never)",
    "COM_OBL_RC_ACT": "offboard-loss action: 0 Position, 1 Altitude, 4 Land, 5 Hold (2, 3, 6, 7: Hold, said so)",
    "COM_OF_LOSS_T": "s without a setpoint before the offboard-loss failsafe (COM_OBL_RC_ACT)",
    "MAV_SYS_ID": "informational (the plant is always system 1)",
    "MPC_LAND_SPEED": "m/s: descent rate of the Land failsafe",
    "MPC_THR_HOVER": "informational (the profile's hover thrust)",
    "MPC_Z_VEL_MAX_DN": "m/s: fastest descent of the failsafes' altitude hold and of the position controller",
    "MPC_Z_VEL_MAX_UP": "m/s: fastest climb of the failsafes' altitude hold and of the position controller",
    "SYS_AUTOSTART": "informational (1100: PX4's SIH quadcopter X airframe)",
}


# Bounds a PARAM_SET must respect (PX4's documented ranges; the plant's where PX4 states none).
RANGES = {
    "COM_OBL_RC_ACT": (0.0, 7.0),
    "COM_OF_LOSS_T": (0.0, 60.0),
    "GUID_TIMEOUT": (0.0, 5.0),
    "MPC_LAND_SPEED": (0.1, 10.0),
    "MPC_Z_VEL_MAX_DN": (0.1, 10.0),
    "MPC_Z_VEL_MAX_UP": (0.1, 10.0),
}


def defaults(dialect: str, profile, setpoint_timeout: float | None) -> list[tuple[str, float, int]]:
    """(name, value, MAV_PARAM_TYPE) of a dialect's table, sorted by name."""
    hover = profile.hover_thrust
    if dialect == "ardupilot":
        table = [
            ("ATC_ANGLE_BOOST", 1.0, REAL32),
            ("ATC_INPUT_TC", 0.15, REAL32),
            ("GUID_OPTIONS", 0.0, REAL32),
            ("GUID_TIMEOUT", 3.0 if setpoint_timeout is None else setpoint_timeout, REAL32),
            ("MOT_THST_EXPO", float(profile.thrust_curve.expo), REAL32),   # from the profile
            ("MOT_THST_HOVER", hover, REAL32),                              # from the profile
            ("SYSID_THISMAV", 1.0, REAL32),
            ("WPNAV_SPEED_DN", 150.0, REAL32),
            ("WPNAV_SPEED_UP", 250.0, REAL32),
        ]
    else:
        table = [
            # PX4's default COM_OF_LOSS_T is 1.0 s; the plant keeps its historical 0.5 s unless told.
            ("COM_DISARM_LAND", 2.0, REAL32),
            # PX4 v1.14+ commander_params.c: 0 Position mode (the default), 1 Altitude, 2 Stabilized,
            # 3 Return, 4 Land, 5 Hold, 6 Terminate, 7 Disarm.
            ("COM_OBL_RC_ACT", 0.0, INT32),
            ("COM_OF_LOSS_T", 0.5 if setpoint_timeout is None else setpoint_timeout, REAL32),
            ("MAV_SYS_ID", 1.0, INT32),
            ("MPC_LAND_SPEED", 0.7, REAL32),
            ("MPC_THR_HOVER", hover, REAL32),                               # from the profile
            ("MPC_Z_VEL_MAX_DN", 1.5, REAL32),
            ("MPC_Z_VEL_MAX_UP", 3.0, REAL32),
            ("SYS_AUTOSTART", 1100.0, INT32),
        ]
    return sorted(table)


def _int_to_wire(v: float) -> float:
    return struct.unpack("<f", struct.pack("<i", int(v)))[0]


def _wire_to_int(v: float) -> float:
    return float(struct.unpack("<i", struct.pack("<f", v))[0])


class Params:
    def __init__(self, table):
        self.names = [n for n, _, _ in table]
        self.values = {n: float(v) for n, v, _ in table}
        self.types = {n: t for n, _, t in table}

    def __len__(self) -> int:
        return len(self.names)

    def __getitem__(self, name: str) -> float:
        return self.values[name]

    def get(self, name: str, default: float | None = None):
        return self.values.get(name, default)

    def index(self, name: str) -> int:
        return self.names.index(name)

    def wire_value(self, name: str) -> float:
        v = self.values[name]
        return _int_to_wire(v) if self.types[name] == INT32 else v

    def set_from_wire(self, name: str, value: float) -> str | None:
        """Set ``name`` from a PARAM_SET value; why not, or None."""
        if self.types[name] == INT32:
            value = _wire_to_int(value)
        if not math.isfinite(value):
            return f"{name}: value {value!r} is not finite"
        lo, hi = RANGES.get(name, (-math.inf, math.inf))
        if not lo <= value <= hi:
            return f"{name}: value {value:g} outside [{lo:g}, {hi:g}]; kept {self.values[name]:g}"
        self.values[name] = float(value)
        return None
