"""SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT as a value, and the local NED reference it asks for (issue 15).

``type_mask`` (POSITION_TARGET_TYPEMASK in common.xml): bits 0–2 (1, 2, 4) ignore x, y, z; 3–5 (8, 16, 32)
ignore vx, vy, vz; 6–8 (64, 128, 256) ignore afx, afy, afz; bit 9 (512) FORCE_SET (the acceleration is a force:
refused, as PX4 does); 10 (1024) ignore yaw; 11 (2048) ignore yaw rate.  Any axis may be given or ignored on its
own, as PX4's offboard mode takes it (an ignored field is NaN in its trajectory setpoint).

Frames (what MAVSDK, MAVROS and ArduPilot GUIDED send):

* ``MAV_FRAME_LOCAL_NED`` (1): the vehicle's local frame, as LOCAL_POSITION_NED.
* ``MAV_FRAME_LOCAL_OFFSET_NED`` (7): position relative to the vehicle's position when the target arrives;
  velocity and acceleration in NED.
* ``MAV_FRAME_BODY_NED`` (8), ``MAV_FRAME_BODY_OFFSET_NED`` (9), ``MAV_FRAME_BODY_FRD`` (12): x forward and y
  right of the vehicle's heading (its yaw when the target arrives), z down; position relative to the vehicle.
  MAVSDK's ``set_velocity_body`` is BODY_NED.  Yaw in a body frame is relative to the heading.
* ``MAV_FRAME_GLOBAL_INT`` (5, altitude AMSL), ``MAV_FRAME_GLOBAL_RELATIVE_ALT_INT`` (6, altitude above home):
  latitude and longitude in degE7, turned into north/east metres from the vehicle's origin (GPS_GLOBAL_ORIGIN or
  HOME_POSITION) on the local tangent plane — an equirectangular projection, exact to a few millimetres per
  kilometre, which is the scale of a barrier set.  Terrain-relative altitude (11) is refused: the barriers are
  not defined against terrain.

:func:`resolve` turns a target into a :class:`LocalReference` in MAV_FRAME_LOCAL_NED given the vehicle's
position and yaw now: each of the nine position/velocity/acceleration components a float or None (ignored),
yaw and yaw rate likewise.  Both the companion (the nominal cascade's reference) and the plant (its own position
controller) fly that.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from .dialect import mavlink

X_IGNORE, Y_IGNORE, Z_IGNORE = 1, 2, 4
VX_IGNORE, VY_IGNORE, VZ_IGNORE = 8, 16, 32
AX_IGNORE, AY_IGNORE, AZ_IGNORE = 64, 128, 256
FORCE_SET = 512
YAW_IGNORE = 1024
YAW_RATE_IGNORE = 2048
POSITION_IGNORE = X_IGNORE | Y_IGNORE | Z_IGNORE
VELOCITY_IGNORE = VX_IGNORE | VY_IGNORE | VZ_IGNORE
ACCEL_IGNORE = AX_IGNORE | AY_IGNORE | AZ_IGNORE
KNOWN_BITS = POSITION_IGNORE | VELOCITY_IGNORE | ACCEL_IGNORE | FORCE_SET | YAW_IGNORE | YAW_RATE_IGNORE

LOCAL_NED = mavlink.MAV_FRAME_LOCAL_NED                       # 1
LOCAL_OFFSET_NED = mavlink.MAV_FRAME_LOCAL_OFFSET_NED         # 7
BODY_NED = mavlink.MAV_FRAME_BODY_NED                         # 8
BODY_OFFSET_NED = mavlink.MAV_FRAME_BODY_OFFSET_NED           # 9
BODY_FRD = 12                                                 # MAV_FRAME_BODY_FRD
GLOBAL_INT = mavlink.MAV_FRAME_GLOBAL_INT                     # 5
GLOBAL_RELATIVE_ALT_INT = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT   # 6
LOCAL_FRAMES = (LOCAL_NED, LOCAL_OFFSET_NED, BODY_NED, BODY_OFFSET_NED, BODY_FRD)
GLOBAL_FRAMES = (GLOBAL_INT, GLOBAL_RELATIVE_ALT_INT)
BODY_FRAMES = (BODY_NED, BODY_OFFSET_NED, BODY_FRD)
RELATIVE_FRAMES = (LOCAL_OFFSET_NED,) + BODY_FRAMES
# ArduPilot also takes the float frames' numbers in the _INT message (and in a guided MISSION_ITEM): the same meaning.
GLOBAL_FRAME_ALIASES = {mavlink.MAV_FRAME_GLOBAL: GLOBAL_INT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT: GLOBAL_RELATIVE_ALT_INT}
POSITION_ONLY = VELOCITY_IGNORE | ACCEL_IGNORE | YAW_IGNORE | YAW_RATE_IGNORE
GUIDED_GOTO = 2            # MISSION_ITEM(_INT).current: ArduPilot's "fly to this point now" (GUIDED)

# What a target may ask for: beyond these it is not a setpoint any multicopter flies (and a float32 overflow
# or a unit slip is caught here with a reason, not by the cascade).
MAX_DISTANCE = 10_000.0    # m from the local origin (or from the vehicle, for a relative frame)
MAX_SPEED = 100.0          # m/s
MAX_ACCEL = 100.0          # m/s²
MAX_YAW_RATE = math.radians(2000.0)
EARTH_RADIUS = 6_378_137.0   # m, WGS-84 equatorial


@dataclass(frozen=True, slots=True)
class GlobalOrigin:
    """The vehicle's local origin: degE7 latitude and longitude, altitude AMSL in m (GPS_GLOBAL_ORIGIN)."""
    lat: int
    lon: int
    alt: float


@dataclass(frozen=True, slots=True)
class PositionTarget:
    """SET_POSITION_TARGET_LOCAL_NED or _GLOBAL_INT as a value (SI; a global target's x, y are degE7)."""

    time_boot_ms: int
    frame: int
    type_mask: int
    pos: tuple[float, float, float]
    vel: tuple[float, float, float]
    acc: tuple[float, float, float]
    yaw: float
    yaw_rate: float
    target_system: int = 1
    target_component: int = 1
    global_msg: bool = False    # it came as SET_POSITION_TARGET_GLOBAL_INT (pos is degE7, degE7, m)

    @classmethod
    def from_msg(cls, msg) -> "PositionTarget":
        g = msg.get_type() == "SET_POSITION_TARGET_GLOBAL_INT"
        pos = (int(msg.lat_int), int(msg.lon_int), float(msg.alt)) if g else (float(msg.x), float(msg.y), float(msg.z))
        frame = int(msg.coordinate_frame)
        if g:
            frame = GLOBAL_FRAME_ALIASES.get(frame, frame)
        return cls(int(msg.time_boot_ms), frame, int(msg.type_mask), pos,
                   (float(msg.vx), float(msg.vy), float(msg.vz)), (float(msg.afx), float(msg.afy), float(msg.afz)),
                   float(msg.yaw), float(msg.yaw_rate),
                   int(getattr(msg, "target_system", 0)), int(getattr(msg, "target_component", 0)), g)

    def to_msg(self):
        args = (self.time_boot_ms & 0xFFFFFFFF, self.target_system, self.target_component, self.frame,
                self.type_mask)
        tail = (*self.vel, *self.acc, self.yaw, self.yaw_rate)
        if self.global_msg:
            return mavlink.MAVLink_set_position_target_global_int_message(
                *args, int(self.pos[0]), int(self.pos[1]), self.pos[2], *tail)
        return mavlink.MAVLink_set_position_target_local_ned_message(*args, *self.pos, *tail)

    # -- type_mask semantics ---------------------------------------------------------------
    def given(self, bit: int) -> bool:
        return not self.type_mask & bit

    @property
    def is_global(self) -> bool:
        return self.global_msg

    def kind(self) -> str:
        """What it mainly asks for, for messages and counters: position, velocity, acceleration or yaw."""
        if self.type_mask & POSITION_IGNORE != POSITION_IGNORE:
            return "position"
        if self.type_mask & VELOCITY_IGNORE != VELOCITY_IGNORE:
            return "velocity"
        if self.type_mask & ACCEL_IGNORE != ACCEL_IGNORE:
            return "acceleration"
        return "yaw"

    def validate(self, *, global_ok: bool = True, origin: "GlobalOrigin | None" = None,
                 home_alt: float | None = None) -> str | None:
        """Why this target cannot be flown, or None.  ``origin`` (and ``home_alt``): a global point must then lie
        within MAX_DISTANCE of it."""
        tm = self.type_mask
        if tm & ~KNOWN_BITS & 0xFFFF:
            return f"type_mask {tm} has unknown bits"
        if tm & FORCE_SET:
            return f"type_mask {tm}: FORCE_SET (a force, not an acceleration) is not supported"
        if self.frame not in LOCAL_FRAMES + GLOBAL_FRAMES:
            return (f"coordinate_frame {self.frame} is not supported (LOCAL_NED, LOCAL_OFFSET_NED, BODY_NED, "
                    f"BODY_OFFSET_NED, BODY_FRD, GLOBAL_INT, GLOBAL_RELATIVE_ALT_INT)")
        if (self.frame in GLOBAL_FRAMES) != self.global_msg:
            need = "GLOBAL_INT or GLOBAL_RELATIVE_ALT_INT" if self.global_msg else "a local or body frame"
            return (f"coordinate_frame {self.frame} in SET_POSITION_TARGET_"
                    f"{'GLOBAL_INT' if self.global_msg else 'LOCAL_NED'}: it takes {need}")
        if self.is_global and not global_ok:
            return "a global target needs the vehicle's origin (GPS_GLOBAL_ORIGIN or HOME_POSITION), not known yet"
        if tm & (POSITION_IGNORE | VELOCITY_IGNORE | ACCEL_IGNORE | YAW_IGNORE | YAW_RATE_IGNORE) == (
                POSITION_IGNORE | VELOCITY_IGNORE | ACCEL_IGNORE | YAW_IGNORE | YAW_RATE_IGNORE):
            return f"type_mask {tm} ignores everything: nothing to fly"
        fields = (("x", self.pos[0], X_IGNORE), ("y", self.pos[1], Y_IGNORE), ("z", self.pos[2], Z_IGNORE),
                  ("vx", self.vel[0], VX_IGNORE), ("vy", self.vel[1], VY_IGNORE), ("vz", self.vel[2], VZ_IGNORE),
                  ("afx", self.acc[0], AX_IGNORE), ("afy", self.acc[1], AY_IGNORE), ("afz", self.acc[2], AZ_IGNORE),
                  ("yaw", self.yaw, YAW_IGNORE), ("yaw_rate", self.yaw_rate, YAW_RATE_IGNORE))
        for name, v, bit in fields:
            if self.given(bit) and not math.isfinite(v):
                return f"{name}={v!r} is not finite"
        if self.is_global:
            lat, lon = self.pos[0] * 1e-7, self.pos[1] * 1e-7
            if (self.given(X_IGNORE) and not -90.0 <= lat <= 90.0) or (self.given(Y_IGNORE) and not -180.0 <= lon <= 180.0):
                return f"lat/lon {lat:.7f}, {lon:.7f} outside the globe"
        else:
            for i, name in enumerate("xyz"):
                if self.given((X_IGNORE, Y_IGNORE, Z_IGNORE)[i]) and abs(self.pos[i]) > MAX_DISTANCE:
                    return f"{name}={self.pos[i]:g} m is beyond {MAX_DISTANCE:g} m"
        for vec, bits, lim, what in ((self.vel, (VX_IGNORE, VY_IGNORE, VZ_IGNORE), MAX_SPEED, "velocity"),
                                     (self.acc, (AX_IGNORE, AY_IGNORE, AZ_IGNORE), MAX_ACCEL, "acceleration")):
            for i in range(3):
                if self.given(bits[i]) and abs(vec[i]) > lim:
                    return f"{what} {'xyz'[i]}={vec[i]:g} is beyond {lim:g}"
        if self.given(YAW_RATE_IGNORE) and abs(self.yaw_rate) > MAX_YAW_RATE:
            return f"yaw_rate={self.yaw_rate:g} rad/s is beyond {MAX_YAW_RATE:.1f}"
        if self.frame in BODY_FRAMES:
            # The heading mixes x and y: with one of a pair ignored neither NED axis is known (as PX4 sees it).
            for bx, by, what in ((X_IGNORE, Y_IGNORE, "x, y"), (VX_IGNORE, VY_IGNORE, "vx, vy"),
                                 (AX_IGNORE, AY_IGNORE, "afx, afy")):
                if self.given(bx) != self.given(by):
                    return f"type_mask {tm}: a body frame needs {what} both given or both ignored (the heading mixes them)"
        if self.is_global and origin is not None:
            ned = global_to_local(int(self.pos[0]), int(self.pos[1]), self.pos[2], origin,
                                  self.frame == GLOBAL_RELATIVE_ALT_INT, home_alt)
            for i, name in enumerate(("north", "east", "down")):
                if self.given((X_IGNORE, Y_IGNORE, Z_IGNORE)[i]) and abs(ned[i]) > MAX_DISTANCE:
                    return f"the global point is {ned[i]:.0f} m {name} of the origin, beyond {MAX_DISTANCE:g} m"
        return None


def guided_goto(msg) -> PositionTarget | None:
    """ArduPilot's guided goto — MISSION_ITEM or MISSION_ITEM_INT with current = 2 and NAV_WAYPOINT (MAVProxy's
    ``guided``, QGroundControl's and Mission Planner's "fly here") — as the position-only global target it is;
    None for any other mission item."""
    if msg.get_type() not in ("MISSION_ITEM", "MISSION_ITEM_INT") or msg.current != GUIDED_GOTO \
            or msg.command != mavlink.MAV_CMD_NAV_WAYPOINT:
        return None
    if msg.get_type() == "MISSION_ITEM":        # degrees as floats
        lat, lon = msg.x, msg.y
        lat = int(round(lat * 1e7)) if math.isfinite(lat) else 1 << 40      # validate() says why
        lon = int(round(lon * 1e7)) if math.isfinite(lon) else 1 << 40
    else:
        lat, lon = int(msg.x), int(msg.y)
    frame = GLOBAL_FRAME_ALIASES.get(int(msg.frame), int(msg.frame))
    return PositionTarget(0, frame, POSITION_ONLY, (lat, lon, float(msg.z)), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                          0.0, 0.0, int(msg.target_system), int(msg.target_component), True)


@dataclass(frozen=True, slots=True)
class LocalReference:
    """A target in MAV_FRAME_LOCAL_NED: per component a float, or None where the target ignores it."""
    pos: tuple[float | None, float | None, float | None]
    vel: tuple[float | None, float | None, float | None]
    acc: tuple[float | None, float | None, float | None]
    yaw: float | None
    yaw_rate: float | None


def global_to_local(lat_e7: int, lon_e7: int, alt: float, origin: GlobalOrigin, relative_alt: bool,
                    home_alt: float | None = None) -> tuple[float, float, float]:
    """North, east, down (m) of a global point from the origin (equirectangular on the tangent plane).

    ``relative_alt``: ``alt`` is above home (home at ``home_alt`` AMSL, the origin's when not known)."""
    lat0 = math.radians(origin.lat * 1e-7)
    n = math.radians((lat_e7 - origin.lat) * 1e-7) * EARTH_RADIUS
    dlon = ((lon_e7 - origin.lon) * 1e-7 + 180.0) % 360.0 - 180.0     # the short way across ±180°
    e = math.radians(dlon) * EARTH_RADIUS * math.cos(lat0)
    amsl = alt + (origin.alt if home_alt is None else home_alt) if relative_alt else alt
    return n, e, -(amsl - origin.alt)


def resolve(t: PositionTarget, pos_now, yaw_now: float, origin: GlobalOrigin | None = None,
            home_alt: float | None = None) -> LocalReference:
    """The target as a LOCAL_NED reference, given the vehicle's position and yaw when it arrived."""
    g = t.given
    px, py, pz = (g(X_IGNORE), g(Y_IGNORE), g(Z_IGNORE))
    if t.is_global:
        if origin is None:
            raise ValueError("a global target needs the vehicle's origin")
        n, e, d = global_to_local(int(t.pos[0]), int(t.pos[1]), t.pos[2], origin,
                                  t.frame == GLOBAL_RELATIVE_ALT_INT, home_alt)
        pos = [n if px else None, e if py else None, d if pz else None]
    else:
        pos = [t.pos[0] if px else None, t.pos[1] if py else None, t.pos[2] if pz else None]
    vel = [t.vel[i] if g((VX_IGNORE, VY_IGNORE, VZ_IGNORE)[i]) else None for i in range(3)]
    acc = [t.acc[i] if g((AX_IGNORE, AY_IGNORE, AZ_IGNORE)[i]) else None for i in range(3)]
    yaw = t.yaw if g(YAW_IGNORE) else None
    if t.frame in BODY_FRAMES:
        # x forward, y right of the heading: rotate the horizontal parts by the yaw (validate() has both of each pair
        # given or both ignored); yaw relative to the heading.
        c, s = math.cos(yaw_now), math.sin(yaw_now)
        for vec in (pos, vel, acc):
            if vec[0] is not None and vec[1] is not None:
                vec[0], vec[1] = c * vec[0] - s * vec[1], s * vec[0] + c * vec[1]
        if yaw is not None:
            yaw = yaw_now + yaw
    if t.frame in RELATIVE_FRAMES:
        pos = [None if p is None else p + pos_now[i] for i, p in enumerate(pos)]
    return LocalReference(tuple(pos), tuple(vel), tuple(acc), yaw,
                          t.yaw_rate if g(YAW_RATE_IGNORE) else None)
