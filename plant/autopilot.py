"""The emulated flight stack: arming, flight modes, setpoint handling, attitude and body-rate loops.

No MAVLink I/O here (``plant/node.py`` decodes and answers messages); this object is fed decoded
values with the simulated time and is asked, at physics rate, for the thrust and torques to demand.

* Modes (``Dialect``): PX4 emulation by default — custom_mode = main << 16 | sub << 24, OFFBOARD is
  main mode 6; ``--dialect ardupilot`` uses ArduCopter numbers, GUIDED = 4.  In every mode other than
  OFFBOARD/GUIDED an armed vehicle does the same thing: level hover hold (below).
* Setpoints (SET_ATTITUDE_TARGET, and the position targets below) are followed only while armed and in
  OFFBOARD/GUIDED; the newest of either kind is the one flown.  Like PX4, OFFBOARD is refused unless a setpoint
  of any kind (attitude, rates, position/velocity/acceleration target, zero-velocity target) arrived within the
  setpoint timeout: MAVSDK's offboard start — one setpoint, then the switch at once — is accepted (the node
  applies input in arrival order).  PX4 takes setpoints in any mode and flies the newest once in OFFBOARD.
  SET_ATTITUDE_TARGET: body rates go to the rate loop (an ignored axis is commanded to zero); a quaternion goes
  through the attitude P loop, with any valid body rates as feed-forward; ``thrust`` maps to newtons through
  the profile's thrust curve.
* Setpoint timeout (PX4: COM_OF_LOSS_T): no setpoint of any kind for ``setpoint_timeout`` s (sim time) in
  OFFBOARD → the offboard-loss failsafe COM_OBL_RC_ACT, as PX4 v1.14+ (failsafe.cpp ``checkModeFallback``):
  0 Position mode (PX4's default) and 5 Hold brake to a stop and hold the point where they stopped
  (the position hold below), at the altitude held; 1 Altitude mode levels and holds altitude (it
  drifts horizontally); 4 Land brakes, descends at MPC_LAND_SPEED and disarms COM_DISARM_LAND s after
  touchdown; 2 Stabilized, 3 Return, 6 Terminate and 7 Disarm are not emulated: Hold, and the
  STATUSTEXT says so.  HEARTBEAT.custom_mode shows the failsafe's mode (POSCTL main 3, ALTCTL main
  2, AUTO.LOITER main 4 sub 3, AUTO.LAND main 4 sub 6: px4_custom_mode.h) while the intended mode
  stays OFFBOARD; like PX4's mode fallback (ClearCondition::WhenConditionClears) the failsafe clears
  when setpoints come again, and OFFBOARD resumes.  PX4 emulated with manual control present (what
  the parameter is for); without RC, PX4 replaces actions 0–2 by NAV_RCL_ACT's.
* Position targets, SET_POSITION_TARGET_LOCAL_NED and _GLOBAL_INT (issue 15; mavlink_msgs/position_target.py):
  checked (:meth:`Autopilot.position_target_problem`: NaN, out of range, unknown bits, FORCE_SET, a frame that is
  not the message's kind or not supported, a body frame with half a horizontal pair, a global point beyond
  10 km: the node refuses them with the reason), resolved once when they arrive to a LOCAL_NED reference
  (relative and body frames from the TRUE position and yaw then; global ones from the origin the plant
  publishes, plant/geo.py's home) and flown by :func:`position_control`, PX4's multicopter position controller
  (PositionControl.cpp v1.14, its default gains): per axis position P (MPC_XY_P 0.95, MPC_Z_P 1.0) → velocity,
  plus the target's velocity as feed-forward (velocity-only axes take it), limited (MPC_XY_VEL_MAX 12 m/s, the
  position part first; MPC_Z_VEL_MAX_UP / _DN from the parameter table) → velocity PI (MPC_XY_VEL_P_ACC 1.8,
  MPC_Z_VEL_P_ACC 4.0; I 0.4 / 2.0, no D) → acceleration, plus the target's acceleration (acceleration-only
  axes take only it) → tilt limited to MPC_TILTMAX_AIR 45° → thrust (vertical first at the thrust limit) and an
  attitude at the target's yaw (its yaw rate as feed-forward), or at a yaw moving at the target's yaw rate, or
  at the yaw held → the attitude P loop and the rate loop below.  The controller runs once per telemetry tick
  (PX4's runs on each position estimate), the attitude and rate loops at physics rate.  An axis the target
  gives nothing for is held where it was.  ArduCopter GUIDED flies them with the same controller (its own
  AC_PosControl gains differ; the vertical limits are WPNAV_SPEED_UP / _DN).
* A zero-velocity SET_POSITION_TARGET_LOCAL_NED with everything else ignored (messages.is_stop_target,
  ArduPilot GUIDED's velocity target; the companion sends it to ArduCopter when it cannot fly its law:
  :meth:`accept_stop`) in OFFBOARD/GUIDED brakes to a stop and holds there (the brake below) until the next
  setpoint, as it always has; PX4 also takes it before OFFBOARD (it counts for entering it).
* Brake: the lean demand is −BRAKE_GAIN·v (|a| ≤ XY_ACC_MAX) until the horizontal speed is below
  BRAKE_CAPTURE_V; only then is the hold point captured, so the hold does not pull the vehicle back
  to where the failsafe began.
* Level hover hold (every other mode, and before the first setpoint): attitude level at the yaw
  held when the hold began; thrust m(g + k_vz·vz)/R33, which hovers and damps the vertical speed
  (horizontal drift is not corrected).  Landed (z = 0) the hold idles the motors: only a setpoint
  takes the vehicle off.
* Rate loop, at physics rate with the true body rates: τ = I·Kω·(Ω_cmd − Ω) + Ω × IΩ (design.md §3,
  the gyroscopic term of eq:omega_accel cancelled), so each axis follows Ω̇ = Kω(Ω_cmd − Ω).

ArduCopter GUIDED (``dialect="ardupilot"``), as ArduCopter/mode_guided.cpp and GCS_Mavlink.cpp do it:
* Attitude targets are taken only in GUIDED, armed and **flying**: started airborne, or after an
  accepted MAV_CMD_NAV_TAKEOFF once the vehicle has left the ground.  Others are ignored (the node
  counts them).  Touching the ground again ends "flying": the next flight needs another takeoff.
* NAV_TAKEOFF (GUIDED, armed, on the ground) climbs at WPNAV_SPEED_UP to the altitude above home
  and holds position there.  An attitude target arriving while airborne takes over at once (as
  ModeGuided::set_angle does: the takeoff is abandoned, not finished first).
* ``thrust``: with GUID_OPTIONS bit 3 it is throttle → the thrust curve, boosted by 1/cos(tilt)
  when ATC_ANGLE_BOOST is 1 (AC_AttitudeControl_Multi::get_throttle_boosted); without it, a
  climb-rate demand (thrust − 0.5)·2·WPNAV_SPEED_UP (or _DN below 0.5), tracked by an altitude
  target that moves at that rate (a P loop on it, a P loop on vertical speed, tilt compensated).
* GUIDED without a target, and after an invalid one (partial rates, thrust ignored, bad quaternion, any
  position target the node refuses: ArduCopter's ``mode_guided.init(true)``), holds position (level position +
  altitude hold).
* Position targets (GUIDED, armed and flying, as attitude targets; one replaces a takeoff under way): a target
  with a position persists until replaced (no timeout, as ModeGuided::pos_control_run); one with a velocity,
  acceleration or yaw rate is subject to GUID_TIMEOUT (the parameter attitude targets use): then its velocity
  and acceleration are zeroed and a yaw rate becomes a yaw hold (ModeGuided::velaccel_control_run and
  posvelaccel_control_run) — one with a position flies on to it, for good; one without brakes to a stop and
  holds there (the brake of the zero-velocity target).  Said in the plant's log only (a :class:`Quiet` message).
* GUID_TIMEOUT after an attitude target: level at the current yaw, climb rate 0 (altitude held) and the
  horizontal speed left alone, as ModeGuided::angle_control_run; it stays GUIDED and armed and says
  nothing (measured on ArduCopter V4.8.0-dev, peers.md: the plant writes it to its log only, a
  :class:`Quiet` message); the next target resumes.
* Boot: STABILIZE (INITIAL_MODE's default).  With :meth:`Autopilot.delay_ready` (``--ready-delay``)
  a ground start is not ready for ``ready_delay`` s of sim time: arming is refused (COMMAND_ACK
  FAILED, as GCS_MAVLINK's arm handler answers a failed arm, and "PreArm: ..."), a mode change is
  accepted but lost, because at "ArduPilot Ready" the mode is set to STABILIZE again (measured,
  peers.md).  Without it (the default) the vehicle is ready at boot.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from mavlink_msgs.attitude import attitude_error_rates, euler_to_quat, quat_normalize, rotmat_to_quat, wrap_pi
from mavlink_msgs.dialect import mavlink
from mavlink_msgs.messages import AttitudeTarget
from mavlink_msgs.position_target import GlobalOrigin, LocalReference, PositionTarget, resolve

from . import geo
from .params import GUID_OPTIONS_SET_ATTITUDE_TARGET_THRUST, Params, defaults

HOLD_VZ_GAIN = 2.0       # 1/s: vertical-speed damping of the hover hold
HOLD_MIN_R33 = 0.5       # don't divide by a tilt beyond 60° when compensating thrust
# ArduCopter-like position/altitude controller of the plant (chosen, not ArduPilot's PSC_* tuning):
ALT_P = 2.0              # 1/s: altitude error -> vertical speed
VZ_P = 4.0               # 1/s: vertical speed error -> vertical acceleration (ζ ≈ 0.7 with ALT_P)
ALT_LEASH = 1.0          # m: the moving altitude target never runs further than this from the vehicle
XY_P, XY_D = 1.0, 2.0    # position hold: 1/s², 1/s (critically damped)
XY_ACC_MAX = 3.0         # m/s²: position hold lean limit (≈ 17°)
TAKEOFF_DONE = 0.9       # the takeoff is "complete" at this fraction of its altitude
OFFBOARD_MAX_GAP = 0.5   # s: PX4 wants a setpoint stream faster than 2 Hz
BRAKE_GAIN = 4.0         # 1/s: braking lean demand per m/s (≈ ½ the attitude loop's bandwidth)
BRAKE_CAPTURE_V = 0.05   # m/s: below this horizontal speed the brake captures its hold point
ARDUCOPTER_STABILIZE = 0
# PX4 v1.14 multicopter position controller defaults (mc_pos_control_params.c).  MPC_Z_VEL_MAX_UP / _DN are in
# the plant's parameter table and read from it (ArduCopter: WPNAV_SPEED_UP / _DN); the rest are fixed here.
MPC_XY_P = 0.95          # 1/s: horizontal position error -> velocity
MPC_Z_P = 1.0            # 1/s: vertical position error -> velocity
MPC_XY_VEL_P_ACC = 1.8   # 1/s: horizontal velocity error -> acceleration
MPC_Z_VEL_P_ACC = 4.0    # 1/s: vertical velocity error -> acceleration
MPC_XY_VEL_I_ACC = 0.4   # 1/s²: its integral, horizontal
MPC_Z_VEL_I_ACC = 2.0    # 1/s²: its integral, vertical
MPC_XY_VEL_MAX = 12.0    # m/s
MPC_TILTMAX_AIR = math.radians(45.0)
YAW_LEASH = math.radians(45.0)   # a yaw-rate target's moving yaw never runs further than this from the vehicle's
# The plant's own origin, as it publishes it (GPS_GLOBAL_ORIGIN and HOME_POSITION: plant/geo.py's home).
ORIGIN = GlobalOrigin(geo.HOME_LAT_E7, geo.HOME_LON_E7, geo.HOME_ALT)
READY_TEXT = "ArduPilot Ready"
NOT_READY_TEXT = "PreArm: System not initialised"

# PX4 custom modes (px4_custom_mode.h: main << 16 | sub << 24) a failsafe shows.
PX4_POSCTL = 3 << 16
PX4_ALTCTL = 2 << 16
PX4_AUTO_LOITER = 4 << 16 | 3 << 24
PX4_AUTO_LAND = 4 << 16 | 6 << 24
# COM_OBL_RC_ACT → (name, law, custom_mode) for the actions emulated; the rest fall back to Hold.
OFFBOARD_LOSS = {
    0: ("Position mode", "brake", PX4_POSCTL),
    1: ("Altitude mode", "levelclimb", PX4_ALTCTL),
    4: ("Land mode", "land", PX4_AUTO_LAND),
    5: ("Hold mode", "brake", PX4_AUTO_LOITER),
}
NOT_EMULATED = {2: "Stabilized", 3: "Return mode", 6: "Terminate", 7: "Disarm"}


class Quiet(str):
    """A message for the plant's own log only: the emulated autopilot says nothing on the link."""


def offboard_loss_action(value: float) -> tuple[str, str, int, str]:
    """COM_OBL_RC_ACT → (action name, law, custom_mode shown, note for what is not emulated)."""
    n = int(value)
    if n in OFFBOARD_LOSS:
        return (*OFFBOARD_LOSS[n], "")
    name, law, mode = OFFBOARD_LOSS[5]
    return name, law, mode, f"; {NOT_EMULATED.get(n, str(n))} is not emulated: Hold instead"


def clamp(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else hi if v > hi else v


@dataclass(frozen=True)
class Dialect:
    """How a flight stack names its modes in HEARTBEAT.custom_mode and DO_SET_MODE."""
    name: str
    autopilot: int            # HEARTBEAT.autopilot
    offboard_mode: int        # custom_mode of the mode that follows SET_ATTITUDE_TARGET
    boot_mode: int            # custom_mode after boot (a hold mode here)

    def custom_mode_from_command(self, p2: float, p3: float) -> int:
        """DO_SET_MODE param2 (and param3) → custom_mode."""
        if self.name == "px4":
            return (int(p2) & 0xFF) << 16 | (int(p3) & 0xFF) << 24   # px4_custom_mode.h
        return int(p2)                                                # ArduCopter mode number

    def is_offboard(self, custom_mode: int) -> bool:
        if self.name == "px4":
            return (custom_mode >> 16) & 0xFF == 6     # OFFBOARD is a main mode; sub mode unused
        return custom_mode == self.offboard_mode


DIALECTS = {
    # PX4: OFFBOARD = main 6; boot mode AUTO.LOITER (main 4, sub 3), what MAVSDK's offboard stop() selects.
    "px4": Dialect("px4", mavlink.MAV_AUTOPILOT_PX4, 6 << 16, 4 << 16 | 3 << 24),
    # ArduCopter (ArduCopter/mode.h): GUIDED = 4; boot in STABILIZE = 0 (INITIAL_MODE's default).
    "ardupilot": Dialect("ardupilot", mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 4, ARDUCOPTER_STABILIZE),
}


def rate_loop(rates_cmd, rates, inertia, gain) -> tuple[float, float, float]:
    """τ = I·Kω·(Ω_cmd − Ω) + Ω × IΩ (design.md §3, eq:omega_accel)."""
    p, q, r = rates
    ix, iy, iz = inertia
    return (ix * gain[0] * (rates_cmd[0] - p) + (iz - iy) * q * r,
            iy * gain[1] * (rates_cmd[1] - q) + (ix - iz) * r * p,
            iz * gain[2] * (rates_cmd[2] - r) + (iy - ix) * p * q)


@dataclass(frozen=True, slots=True)
class PositionGains:
    """The position controller's gains and limits (PX4's defaults; the vertical limits from the parameter table)."""
    xy_p: float = MPC_XY_P
    z_p: float = MPC_Z_P
    xy_vel_p: float = MPC_XY_VEL_P_ACC
    z_vel_p: float = MPC_Z_VEL_P_ACC
    xy_vel_i: float = MPC_XY_VEL_I_ACC
    z_vel_i: float = MPC_Z_VEL_I_ACC
    xy_vel_max: float = MPC_XY_VEL_MAX
    z_vel_max_up: float = 3.0            # MPC_Z_VEL_MAX_UP
    z_vel_max_dn: float = 1.5            # MPC_Z_VEL_MAX_DN
    tilt_max: float = MPC_TILTMAX_AIR


@dataclass(frozen=True, slots=True)
class PositionOutput:
    """What :func:`position_control` asks of the attitude loop, and what it decided on the way."""
    thrust: float                               # N, collective
    q: tuple[float, float, float, float]        # attitude target (body to NED)
    rates_ff: tuple[float, float, float]        # body-rate feed-forward (the yaw rate, in body axes)
    vel_sp: tuple[float | None, float | None, float | None]   # NED velocity setpoint (None: acceleration only)
    acc_sp: tuple[float, float, float]          # NED acceleration the thrust gives (after the tilt limit)
    vel_int: tuple[float, float, float]         # the velocity integrator after this step
    tilt_limited: bool


def constrain_xy(v0, v1, vmax: float) -> tuple[float, float]:
    """PX4 ControlMath::constrainXY: v0 + v1 limited in norm to vmax, the position part v0 kept first."""
    sx, sy = v0[0] + v1[0], v0[1] + v1[1]
    if math.hypot(sx, sy) <= vmax:
        return sx, sy
    n0 = math.hypot(v0[0], v0[1])
    if n0 >= vmax:
        return v0[0] * vmax / n0, v0[1] * vmax / n0
    # v0 + k·v1 with |v0 + k·v1| = vmax, 0 <= k < 1: a k² + b k + c = 0 with c < 0 (one positive root).
    a = v1[0] * v1[0] + v1[1] * v1[1]
    b = 2.0 * (v0[0] * v1[0] + v0[1] * v1[1])
    c = n0 * n0 - vmax * vmax
    k = (-b + math.sqrt(b * b - 4.0 * a * c)) / (2.0 * a)
    return v0[0] + k * v1[0], v0[1] + k * v1[1]


def position_control(ref: LocalReference, s, yaw_sp: float, yaw_rate_ff: float, vel_int, dt: float,
                     mass: float, gravity: float, thrust_max: float,
                     gains: PositionGains = PositionGains()) -> PositionOutput:
    """PX4's multicopter position controller (PositionControl.cpp, v1.14) for one step, state s (NED, FRD).

    Per axis: position P → velocity setpoint, plus the reference's velocity as feed-forward (an axis with a
    velocity and no position takes the velocity); horizontal speed limited to ``xy_vel_max`` (the position part
    first, ControlMath::constrainXY), vertical to ``z_vel_max_up`` / ``_dn``; velocity PI → acceleration, plus
    the reference's acceleration as feed-forward (an axis with neither position nor velocity takes only the
    acceleration).  Every axis of ``ref`` must give one of the three.  The specific force it needs sets the
    body z axis, its tilt limited to ``tilt_max`` (ControlMath::limitTilt); the collective thrust keeps the
    vertical acceleration (thrust_z / cos tilt) and, at ``thrust_max``, the vertical part has priority over the
    horizontal.  The attitude is that body z at ``yaw_sp`` (ControlMath::bodyzToAttitude); ``yaw_rate_ff``
    (world z, rad/s) is turned into body rates.  The integrator (``vel_int``, m/s²) integrates over ``dt``, not
    horizontally while the tilt is limited nor vertically into a thrust saturation, and stays within ±g."""
    pos, vel = (s[0], s[1], s[2]), (s[3], s[4], s[5])
    kp = (gains.xy_p, gains.xy_p, gains.z_p)
    kv = (gains.xy_vel_p, gains.xy_vel_p, gains.z_vel_p)
    ki = (gains.xy_vel_i, gains.xy_vel_i, gains.z_vel_i)
    vp, ff, has_v = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [False, False, False]
    for i in range(3):
        p, v = ref.pos[i], ref.vel[i]
        if p is not None:
            vp[i] = kp[i] * (p - pos[i])
            has_v[i] = True
        if v is not None:
            ff[i] = v
            has_v[i] = True
    vx, vy = constrain_xy((vp[0], vp[1]), (ff[0], ff[1]), gains.xy_vel_max)
    vsp = (vx, vy, clamp(vp[2] + ff[2], -gains.z_vel_max_up, gains.z_vel_max_dn))
    acc = [0.0, 0.0, 0.0]
    for i in range(3):
        a = ref.acc[i]
        acc[i] = 0.0 if a is None else a
        if has_v[i]:
            acc[i] += kv[i] * (vsp[i] - vel[i]) + vel_int[i]
    # Body z (FRD down) in NED points against the specific force the acceleration needs: (−ax, −ay, g − az).
    bx, by, bz = -acc[0], -acc[1], gravity - acc[2]
    n = math.sqrt(bx * bx + by * by + bz * bz)
    if n < 1e-9:
        bx, by, bz = 0.0, 0.0, 1.0
    else:
        bx, by, bz = bx / n, by / n, bz / n
    limited = bz < math.cos(gains.tilt_max)
    if limited:
        h = math.hypot(bx, by)
        dx, dy = (bx / h, by / h) if h > 1e-9 else (1.0, 0.0)
        st = math.sin(gains.tilt_max)
        bx, by, bz = st * dx, st * dy, math.cos(gains.tilt_max)
    fz = mass * (gravity - acc[2])              # the upward thrust the vertical acceleration needs
    F = max(0.0, fz / bz)
    saturated = F > thrust_max
    if saturated:
        # Vertical first (PX4's _velocityControl), the horizontal gets what is left of thrust_max.
        tz = min(fz, thrust_max)
        th = F * math.hypot(bx, by)
        th_max = math.sqrt(max(0.0, thrust_max * thrust_max - tz * tz))
        h = math.hypot(bx, by)
        if th > th_max:
            th = th_max
        dx, dy = (bx / h, by / h) if h > 1e-9 else (0.0, 0.0)
        F = math.hypot(th, tz)
        if F > 1e-9:
            bx, by, bz = dx * th / F, dy * th / F, tz / F
        else:
            bx, by, bz = 0.0, 0.0, 1.0
    # The acceleration the thrust gives (for the integrator's anti-windup and for tests).
    got = (-F * bx / mass, -F * by / mass, gravity - F * bz / mass)
    new_int = list(vel_int)
    if dt > 0.0:
        for i in range(3):
            if not has_v[i]:
                continue
            e = vsp[i] - vel[i]
            if i < 2 and (limited or saturated):
                continue
            if i == 2 and ((saturated and e < 0.0) or (F <= 0.0 and e > 0.0)):
                continue
            new_int[i] = clamp(new_int[i] + ki[i] * e * dt, -gravity, gravity)
    # ControlMath::bodyzToAttitude: body x is the yaw's direction made orthogonal to body z.
    cy, sy = math.cos(yaw_sp), math.sin(yaw_sp)
    xx, xy_, xz = cy * bz, sy * bz, -sy * by - cy * bx        # (−sin ψ, cos ψ, 0) × body z
    nx = math.sqrt(xx * xx + xy_ * xy_ + xz * xz)
    xx, xy_, xz = xx / nx, xy_ / nx, xz / nx
    yx, yy, yz = by * xz - bz * xy_, bz * xx - bx * xz, bx * xy_ - by * xx   # body y = body z × body x
    q_t = rotmat_to_quat(((xx, yx, bx), (xy_, yy, by), (xz, yz, bz)))
    # The yaw rate about world z in body axes (R^T e3, the current attitude), as PX4's yawspeed feed-forward.
    w, x, y, z = s[6], s[7], s[8], s[9]
    r2 = (2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y))
    rates_ff = (yaw_rate_ff * r2[0], yaw_rate_ff * r2[1], yaw_rate_ff * r2[2])
    return PositionOutput(F, q_t, rates_ff, tuple(vsp[i] if has_v[i] else None for i in range(3)), got,
                          tuple(new_int), limited)


def level_quat(yaw: float) -> tuple[float, float, float, float]:
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def yaw_of(q) -> float:
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


class Autopilot:
    """State: armed, custom_mode, the last setpoint and when it came, whether we are holding."""

    def __init__(self, profile, *, setpoint_timeout: float | None = None, dialect: str = "px4",
                 airborne: bool = False, offboard_warmup: float = 0.0):
        self.profile = profile
        self.dialect = DIALECTS[dialect]
        self.ardupilot = dialect == "ardupilot"
        # The timeout lives in the parameter table (GUID_TIMEOUT / COM_OF_LOSS_T); an explicit
        # setpoint_timeout sets that parameter's start value.
        self.params = Params(defaults(dialect, profile, setpoint_timeout))
        self.offboard_warmup = offboard_warmup
        f = profile.frame
        self.mass, self.gravity, self.inertia = f.mass, f.gravity, f.inertia
        self.rate_gain = profile.rate_gain
        self.attitude_gain = profile.attitude_gain
        self.thrust_max = profile.actuator.thrust_max
        # A vehicle that starts airborne (scenario / initial state) starts armed in OFFBOARD, so a
        # pilot can take over at once; until its first setpoint it holds a level hover.
        self.armed = airborne
        self.custom_mode = self.dialect.offboard_mode if airborne else self.dialect.boot_mode
        self.setpoint: AttitudeTarget | None = None
        self.setpoint_time = -math.inf        # sim time of the last setpoint
        self.stream_start = -math.inf         # sim time the current setpoint stream began (no gap > 0.5 s)
        self.thrust_n = 0.0                   # newtons of the last setpoint that set thrust
        self.timed_out = False                # a timeout was announced and not yet resolved
        self.failsafe: tuple[str, str, int, str] | None = None   # PX4: the offboard-loss action running
        self._touchdown: float | None = None  # PX4 Land failsafe: sim time it reached the ground
        self.ready = True                     # ArduCopter: "ArduPilot Ready" said (see delay_ready)
        self.ready_at = 0.0
        self.hold_yaw: float | None = None
        # ArduCopter: "flying" (may take attitude targets), the takeoff, and the thrust semantics.
        self.flying = airborne
        self.takeoff_z: float | None = None   # NED z of an unfinished NAV_TAKEOFF
        self._thrust_mode = "newtons"         # "newtons" | "boost" (throttle + angle boost) | "climb"
        self._climb_vz = 0.0                  # NED vertical speed demanded in "climb" mode
        self._z_ref: float | None = None      # moving altitude target ("climb", timeout hold); None: capture
        self._pos_ref: list | None = None     # position-hold target (x, y, z); None: capture
        self.stopping = False                 # the newest setpoint is a zero-velocity target: brake and hold
        # Position targets (SET_POSITION_TARGET_*): the newest one, resolved to LOCAL_NED at its arrival with the
        # axes it leaves to the plant filled in (held: see accept_position_target), and the yaw it flies.
        self.target: LocalReference | None = None
        self.target_kind = ""                 # "position", "velocity", "acceleration" or "yaw" (PositionTarget.kind)
        self._held = (False, False, False)    # axes the target gave nothing for: held where they were
        self._target_expires = False          # ArduCopter: it has a velocity, acceleration or yaw rate (GUID_TIMEOUT)
        self._yaw_sp = 0.0                    # the yaw flown: the target's, a held one, or one moving at its yaw rate
        self._yaw_rate = 0.0                  # rad/s: the target's yaw rate (feed-forward; moves _yaw_sp if moving)
        self._yaw_moving = False
        self._yaw_held = False                # the yaw is the plant's (the target gave none)
        self._vel_int = (0.0, 0.0, 0.0)       # the position controller's velocity integrator (m/s²)
        self._pc_stale = True                 # the controller's output must be computed before it is flown
        self._pc_thrust = 0.0                 # N: the position controller's collective thrust
        self.pc_output: PositionOutput | None = None   # its last step (for inspection)
        self._last_t: float | None = None
        self._refresh()

    def delay_ready(self, seconds: float) -> None:
        """ArduCopter: not ready until sim time ``seconds`` (a ground start only: one that starts
        airborne has booted long ago)."""
        if self.ardupilot and seconds > 0.0 and not self.armed:
            self.ready, self.ready_at = False, seconds

    @property
    def setpoint_timeout(self) -> float:
        if self.ardupilot:
            return max(0.1, self.params["GUID_TIMEOUT"])   # ModeGuided::get_timeout_ms: at least 100 ms
        return self.params["COM_OF_LOSS_T"]

    def _refresh(self) -> None:
        """Choose the control law once per change of inputs (they change only between ticks), so
        that :meth:`demand`, called every physics step, does no bookkeeping."""
        self._fixed_thrust = not self.ardupilot or self._thrust_mode == "newtons"   # F = thrust_n, no call
        was = getattr(self, "_law", None)
        if not self.armed:
            self._law = "off"
        elif self.stopping and self.offboard and not self.timed_out:
            self._law = "brake"        # a zero-velocity target: brake to a stop, hold where it stopped
        elif self.tracking:
            self._law = "position"     # a position target: the position controller feeds the attitude loop
            self._pc_stale = True      # computed at the next physics step, with the state then
            if was != "position":
                self._vel_int = (0.0, 0.0, 0.0)
        elif self.following:
            sp = self.setpoint
            self._law = "attitude" if sp.attitude_valid else "rates"
            self._rates_cmd = sp.commanded_rates()
            if sp.attitude_valid:      # validate() allows |q| within 1e-3 of 1 (float32 on the wire)
                self._q_target = quat_normalize(sp.q)
        elif self.ardupilot and self.offboard and self.timed_out:
            self._law = "levelclimb"   # GUID_TIMEOUT: level, climb rate 0
        elif self.failsafe is not None and self.offboard:
            self._law = self.failsafe[1]   # PX4 offboard loss: COM_OBL_RC_ACT
        elif self.ardupilot and self.offboard and (self.flying or self.takeoff_z is not None):
            self._law = "poshold"      # GUIDED without a target: hold position (and the takeoff)
        else:
            self._law = "hold"

    # -- modes and arming (return a MAV_RESULT and, if refused, why) -----------------------
    @property
    def offboard(self) -> bool:
        return self.dialect.is_offboard(self.custom_mode)

    @property
    def heartbeat_mode(self) -> int:
        """custom_mode as HEARTBEAT shows it: PX4 shows the failsafe's mode (its nav_state)."""
        if self.failsafe is not None and self.armed and self.offboard:
            return self.failsafe[2]
        return self.custom_mode

    @property
    def base_mode(self) -> int:
        m = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        return m | mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else m

    def arm(self, want: bool, force: bool, on_ground: bool) -> tuple[int, str | None]:
        if not want and self.armed and not on_ground and not force:
            # PX4 and ArduCopter refuse to disarm in flight unless forced (param2 = 21196).
            return mavlink.MAV_RESULT_DENIED, "disarm refused: in flight (force with param2=21196)"
        if want and not self.ready:
            return mavlink.MAV_RESULT_FAILED, NOT_READY_TEXT
        self.armed = want
        if not want:
            self.hold_yaw, self.failsafe, self._touchdown = None, None, None
            if self.ardupilot:
                self.flying, self.takeoff_z, self.setpoint, self.target = False, None, None, None
            self.stopping = False
        self._refresh()
        return mavlink.MAV_RESULT_ACCEPTED, None

    def set_mode(self, custom_mode: int, t: float) -> tuple[int, str | None]:
        if self.dialect.is_offboard(custom_mode) and not self.ardupilot:
            # PX4: "OFFBOARD requires a setpoint stream" (MAVSDK's start() sets one first), faster
            # than 2 Hz and, with offboard_warmup, for that long.  ArduCopter's GUIDED has no such rule.
            if not self._fresh(t):
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED, "offboard refused: no recent setpoint"
            if t - self.stream_start < self.offboard_warmup - 1e-9:
                return (mavlink.MAV_RESULT_TEMPORARILY_REJECTED,
                        f"offboard refused: setpoint stream for {max(0.0, t - self.stream_start):.2f} s "
                        f"< {self.offboard_warmup:g} s")
        if self.ardupilot and custom_mode != self.custom_mode:
            # Entering (or leaving) GUIDED starts from a position hold: old targets are void.
            self.setpoint, self.timed_out, self.takeoff_z, self.target = None, False, None, None
            self._pos_ref, self.hold_yaw = None, None
        if self.failsafe is not None:
            # PX4: a mode switch during a failsafe is the user taking over; it ends the failsafe.
            self.failsafe, self.timed_out, self._touchdown = None, False, None
            self._recapture()
        if custom_mode != self.custom_mode and (self.ardupilot or not self.dialect.is_offboard(custom_mode)):
            # A mode change voids a velocity target too (PX4: one that came before OFFBOARD is flown in it).
            self.stopping = False
        self.custom_mode = custom_mode
        self._refresh()
        return mavlink.MAV_RESULT_ACCEPTED, None

    def takeoff(self, altitude: float, on_ground: bool) -> tuple[int, str | None]:
        """ArduCopter MAV_CMD_NAV_TAKEOFF (param7 = altitude above home, m): Mode::do_user_takeoff."""
        if not self.ardupilot:
            return mavlink.MAV_RESULT_UNSUPPORTED, None
        if not (self.armed and self.offboard):
            return mavlink.MAV_RESULT_FAILED, "takeoff refused: needs GUIDED and armed"
        if not on_ground or self.flying:
            return mavlink.MAV_RESULT_FAILED, "takeoff refused: already flying"
        if not (math.isfinite(altitude) and altitude > 0.0):
            return mavlink.MAV_RESULT_FAILED, f"takeoff refused: altitude {altitude!r} m is not above home"
        self.takeoff_z = -altitude            # home is the NED origin, on the ground plane
        self.setpoint, self.timed_out, self.target = None, False, None
        self._pos_ref, self.hold_yaw = None, None
        self._refresh()
        return mavlink.MAV_RESULT_ACCEPTED, f"takeoff to {altitude:g} m"

    # -- setpoints ---------------------------------------------------------------------------
    def refuses_setpoint(self, on_ground: bool) -> str | None:
        """ArduCopter: why a target (attitude or position) is ignored now (not GUIDED, disarmed, not flying), or
        None."""
        if not self.ardupilot:
            return None
        if not self.offboard:
            return "not in GUIDED"
        if not self.armed:
            return "disarmed"
        if not self.flying or on_ground:
            return "not flying (MAV_CMD_NAV_TAKEOFF first)"
        return None

    def reset_to_hold(self) -> None:
        """ArduCopter ``mode_guided.init(true)`` after an unusable target: position hold."""
        if self.ardupilot and self.offboard:
            self.setpoint, self.timed_out, self.takeoff_z, self.target = None, False, None, None
            self._pos_ref, self.hold_yaw = None, None
            self._refresh()

    def _recapture(self) -> None:
        """The next hold captures its point, altitude and yaw anew (where the vehicle is when it starts)."""
        self._pos_ref, self._z_ref, self.hold_yaw = None, None, None

    def accept_stop(self, t: float) -> tuple[str | None, str | None]:
        """A zero-velocity SET_POSITION_TARGET_LOCAL_NED at sim time t: (why it is ignored, or None; a message).

        PX4 in OFFBOARD and ArduCopter in GUIDED take it as a velocity setpoint of zero: their position
        controllers brake to a stop (the brake of the failsafes here, which then holds the point it stopped at;
        ArduCopter holds the zero velocity, PX4 too).  It is a setpoint like any other for the offboard timeout;
        ArduCopter's GUID_TIMEOUT on a velocity target stops the vehicle, which it is doing already.  PX4 takes it
        in any mode, as every setpoint: it counts for entering OFFBOARD, and is flown there."""
        if not self.ardupilot and not (self.armed and self.offboard):
            if t - self.setpoint_time > OFFBOARD_MAX_GAP:
                self.stream_start = t
            self.stopping, self.setpoint_time, self.target = True, t, None
            self._refresh()
            return None, None
        if not (self.armed and self.offboard):
            return "not armed in the offboard mode", None
        if self.ardupilot and not self.flying:
            return "not flying (ArduCopter takes targets only in flight)", None
        if not self.stopping:
            self._recapture()                    # the brake holds where it ends
        if t - self.setpoint_time > OFFBOARD_MAX_GAP:
            self.stream_start = t
        self.stopping = True
        self.setpoint_time = t
        self.target = None
        resumed, self.timed_out = self.timed_out, False
        was, self.failsafe = self.failsafe, None
        self._refresh()
        if resumed or was:
            return None, "zero-velocity target: braking to a stop" + (f" ({was[0]} failsafe cleared)" if was else "")
        return None, None

    def accept_setpoint(self, sp: AttitudeTarget, t: float) -> str | None:
        """Store a validated setpoint received at sim time t; a message if control resumes."""
        if self.stopping:
            self.stopping = False
            self._recapture()
        if t - self.setpoint_time > OFFBOARD_MAX_GAP:
            self.stream_start = t
        if self.target is not None:
            self.target = None
            self._recapture()                    # climb mode's altitude target and the holds start anew
        self.setpoint = sp
        self.setpoint_time = t
        if self.ardupilot:
            self._ardupilot_thrust(sp)
        elif sp.thrust_valid:
            self.thrust_n = self.profile.thrust_curve.to_newtons(sp.thrust, self.thrust_max)
        resumed = self.timed_out
        self.timed_out = False
        if not resumed:
            self._refresh()
            return None
        if self.ardupilot:
            self._refresh()
            return Quiet("setpoints resumed: following SET_ATTITUDE_TARGET")
        # PX4: the offboard signal is back, the mode fallback clears (WhenConditionClears): OFFBOARD.
        was = self.failsafe
        self.failsafe, self._touchdown, self._pos_ref, self._z_ref = None, None, None, None
        self._refresh()
        return ("setpoints resumed: following SET_ATTITUDE_TARGET"
                + (f" (OFFBOARD again, {was[0]} failsafe cleared)" if was else ""))

    # -- position targets (SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT) -----------------------
    def position_target_problem(self, target: PositionTarget) -> str | None:
        """Why a position target cannot be flown (the node rejects it with this reason), or None:
        :meth:`PositionTarget.validate` with the plant's own origin (it is the vehicle: it always knows it)."""
        return target.validate(global_ok=True, origin=ORIGIN, home_alt=geo.HOME_ALT)

    @property
    def tracking(self) -> bool:
        """True while a position target drives the vehicle (the position controller)."""
        return self.armed and self.offboard and self.target is not None and not self.timed_out

    def accept_position_target(self, target: PositionTarget, t: float, s) -> str | None:
        """Store a valid position target (:meth:`position_target_problem` None) that arrived at sim time t with
        the vehicle in the TRUE state s; a message if control resumes.

        It is resolved once, now (plant/geo's origin for a global target; a relative frame from s's position and
        yaw).  An axis it gives neither position, velocity nor acceleration for is held where the vehicle is
        (PX4 calls such a setpoint invalid and brakes; ArduCopter ignores the whole group) — where the previous
        target held it, if that one did too, so a stream of such targets does not creep.  The yaw: the target's
        (with its yaw rate as feed-forward); a yaw rate alone moves the yaw flown at that rate (leashed to
        YAW_LEASH from the vehicle's), from where the previous one had it if that moved too; neither: the yaw is
        held (at the previous held or moving yaw, else the vehicle's)."""
        pos_now, yaw_now = (s[0], s[1], s[2]), yaw_of((s[6], s[7], s[8], s[9]))
        ref = resolve(target, pos_now, yaw_now, ORIGIN, geo.HOME_ALT)
        # A stream goes on from the previous target (not one from before a timeout or a gap).
        prev = self.target if self.target is not None and not self.timed_out and self._fresh(t) else None
        prev_held = self._held
        pos, held = list(ref.pos), [False, False, False]
        for i in range(3):
            if ref.pos[i] is None and ref.vel[i] is None and ref.acc[i] is None:
                held[i] = True
                pos[i] = prev.pos[i] if prev is not None and prev_held[i] else pos_now[i]
        if ref.yaw is not None:
            yaw_sp, moving, yaw_held = ref.yaw, False, False
        else:
            yaw_sp = self._yaw_sp if prev is not None and (self._yaw_moving or self._yaw_held) else yaw_now
            moving, yaw_held = ref.yaw_rate is not None, ref.yaw_rate is None
        self._yaw_sp, self._yaw_moving, self._yaw_held = yaw_sp, moving, yaw_held
        self._yaw_rate = 0.0 if ref.yaw_rate is None else ref.yaw_rate
        self.target = LocalReference(tuple(pos), ref.vel, ref.acc, ref.yaw, ref.yaw_rate)
        self._held = tuple(held)
        self.target_kind = target.kind()
        self._target_expires = self.ardupilot and (any(v is not None for v in ref.vel + ref.acc)
                                                   or ref.yaw_rate is not None)
        if self.stopping:
            self.stopping = False
        if t - self.setpoint_time > OFFBOARD_MAX_GAP:
            self.stream_start = t
        self.setpoint_time = t
        self._recapture()                     # the holds (and climb mode's altitude target) start anew afterwards
        self.setpoint = None                  # the newest setpoint is this one
        self.takeoff_z = None                 # ArduCopter: a guided target replaces the takeoff
        resumed, self.timed_out = self.timed_out, False
        text = None
        if resumed:
            text = f"setpoints resumed: following a {self.target_kind} target"
            if self.ardupilot:
                text = Quiet(text)
            else:
                was = self.failsafe
                self.failsafe, self._touchdown, self._pos_ref, self._z_ref = None, None, None, None
                text += f" (OFFBOARD again, {was[0]} failsafe cleared)" if was else ""
        self._refresh()
        if self._law == "position":
            self._position_step(s, 0.0)       # flown from the arrival on (the state then: the same step's)
        return text

    def _guided_target_timeout(self) -> str:
        """ArduCopter GUID_TIMEOUT on a target with a velocity, acceleration or yaw rate (ModeGuided's
        velaccel/posvelaccel_control_run): velocity and acceleration zeroed, a yaw rate becomes a yaw hold.  A
        target without a position stops (the brake, as a zero-velocity target); one with a position flies on to
        it, now for good (position targets do not time out)."""
        r, held = self.target, self._held
        given = [r.pos[i] is not None and not held[i] for i in range(3)]
        timeout = self.setpoint_timeout
        if self._yaw_moving:
            self._yaw_moving, self._yaw_held = False, True
        self._yaw_rate = 0.0
        if not any(given):
            self.target, self.stopping = None, True
            self._recapture()
            self._refresh()
            return Quiet(f"GUID_TIMEOUT ({timeout:g} s) on a {self.target_kind} target: braking to a stop")
        self.target = LocalReference(r.pos, tuple(None if r.pos[i] is not None else 0.0 for i in range(3)),
                                     (None, None, None), r.yaw, None)
        self._target_expires = False
        self._refresh()
        return Quiet(f"GUID_TIMEOUT ({timeout:g} s) on a {self.target_kind} target: velocity zeroed, "
                     f"flying on to its position")

    def _may_time_out(self) -> bool:
        """Is the newest setpoint one the setpoint timeout applies to?  PX4: every kind (COM_OF_LOSS_T).
        ArduCopter (GUID_TIMEOUT): attitude targets and targets with a velocity, acceleration or yaw rate; not a
        zero-velocity target (its timeout stops: it is stopping) nor a position target."""
        if self.stopping:
            return not self.ardupilot
        if self.target is not None:
            return not self.ardupilot or self._target_expires
        return self.setpoint is not None

    def _position_step(self, s, dt: float) -> None:
        """The position controller now (state s; its integrator over dt), for the attitude loop to fly."""
        up, dn = self._climb_limits()
        out = position_control(self.target, s, self._yaw_sp, self._yaw_rate, self._vel_int, dt, self.mass,
                               self.gravity, self.thrust_max, PositionGains(z_vel_max_up=up, z_vel_max_dn=dn))
        self._pc_thrust, self._q_target, self._rates_cmd, self._vel_int = out.thrust, out.q, out.rates_ff, out.vel_int
        self._pc_stale = False
        self.pc_output = out

    def _track(self, s, dt: float) -> None:
        """Once per telemetry tick while a position target is flown: move a yaw-rate target's yaw, run the
        position controller (PX4 runs it on each local position estimate; the attitude loop at physics rate)."""
        if self._law != "position" or s is None:
            return
        if self._yaw_moving:
            yaw = yaw_of((s[6], s[7], s[8], s[9]))
            self._yaw_sp = yaw + clamp(wrap_pi(self._yaw_sp + self._yaw_rate * dt - yaw), -YAW_LEASH, YAW_LEASH)
        self._position_step(s, dt)

    def _ardupilot_thrust(self, sp: AttitudeTarget) -> None:
        """GCS_MAVLINK_Copter SET_ATTITUDE_TARGET: throttle (GUID_OPTIONS bit 3) or a climb rate."""
        self.takeoff_z = None                 # ModeGuided::set_angle: angle control replaces the takeoff
        if not sp.thrust_valid:               # refused by the node before it gets here
            return
        if int(self.params["GUID_OPTIONS"]) & GUID_OPTIONS_SET_ATTITUDE_TARGET_THRUST:
            self.thrust_n = self.profile.thrust_curve.to_newtons(sp.thrust, self.thrust_max)
            self._thrust_mode = "boost" if self.params["ATC_ANGLE_BOOST"] else "newtons"
            self._z_ref = None
            return
        up = self.params["WPNAV_SPEED_UP"] / 100.0
        dn = abs(self.params["WPNAV_SPEED_DN"]) / 100.0
        th = sp.thrust
        climb = 0.0 if th == 0.5 else (th - 0.5) * 2.0 * (up if th > 0.5 else dn)
        if self._thrust_mode != "climb":
            self._z_ref = None                # (re)start the altitude target where the vehicle is
        self._thrust_mode = "climb"
        self._climb_vz = -climb               # NED

    def _fresh(self, t: float) -> bool:
        return t - self.setpoint_time <= self.setpoint_timeout

    @property
    def following(self) -> bool:
        """True while SET_ATTITUDE_TARGET drives the vehicle (else: off, or hover hold)."""
        return self.armed and self.offboard and self.setpoint is not None and not self.timed_out

    def update(self, t: float, s=None) -> str | None:
        """Called once per telemetry tick (s: the state): detect the setpoint timeout, move the
        altitude target, follow the takeoff and landing; a message when something happens."""
        dt = 0.0 if self._last_t is None else t - self._last_t
        self._last_t = t
        msg = None
        if not self.ready and t >= self.ready_at - 1e-9:
            # ArduCopter's init ends by setting INITIAL_MODE: a mode chosen before is lost.
            self.ready = True
            self.set_mode(ARDUCOPTER_STABILIZE, t)
            return READY_TEXT
        if (self.armed and self.offboard and not self.timed_out and self._may_time_out()
                and not self._fresh(t)):
            if self.ardupilot and self.target is not None:
                msg = self._guided_target_timeout()
            else:
                msg = self._timeout()
        if not self.ardupilot:
            msg = msg or self._land_update(t, s)
            self._track(s, dt)
            return msg
        if s is None:
            return msg
        on_ground = s[2] >= 0.0
        if self.takeoff_z is not None:
            if not on_ground:
                self.flying = True
            if s[2] <= TAKEOFF_DONE * self.takeoff_z:
                alt = -self.takeoff_z
                self.takeoff_z = None         # done: the position hold keeps the altitude reached
                if self._pos_ref is not None:
                    self._pos_ref[2] = -alt
                msg = f"takeoff complete at {-s[2]:.2f} m"
        elif self.flying and on_ground and self.armed:
            self.flying = False               # landed: the next flight needs NAV_TAKEOFF
            self.setpoint, self.timed_out, self._pos_ref, self.stopping = None, False, None, False
            self.target = None
            self._refresh()
            msg = "landed: attitude targets need MAV_CMD_NAV_TAKEOFF again"
        if self._z_ref is not None and self._law in ("rates", "attitude", "levelclimb"):
            vz = self._climb_vz if (self._law != "levelclimb" and self._thrust_mode == "climb") else 0.0
            self._z_ref = clamp(self._z_ref + vz * dt, s[2] - ALT_LEASH, s[2] + ALT_LEASH)
        self._track(s, dt)
        return msg

    def _timeout(self) -> str:
        """The setpoint timeout: PX4's offboard-loss failsafe, ArduCopter's GUID_TIMEOUT of an attitude target."""
        self.stopping = False
        self.timed_out = True
        self.hold_yaw = None
        self._z_ref = None
        self._pos_ref = None
        if self.ardupilot:
            msg = Quiet(f"GUID_TIMEOUT ({self.setpoint_timeout:g} s): level, holding altitude, not position")
        else:
            n = self.params["COM_OBL_RC_ACT"]
            self.failsafe = offboard_loss_action(n)
            msg = (f"Failsafe activated: setpoint timeout ({self.setpoint_timeout:g} s, COM_OF_LOSS_T): "
                   f"{self.failsafe[0]} (COM_OBL_RC_ACT {n:g}){self.failsafe[3]}")
        self._refresh()
        return msg

    def _land_update(self, t: float, s) -> str | None:
        """PX4 Land failsafe: disarm COM_DISARM_LAND s after touchdown (the land detector's job)."""
        if self._law != "land" or s is None:
            return None
        if s[2] < 0.0:
            self._touchdown = None
            return None
        if self._touchdown is None:
            self._touchdown = t
        wait = self.params["COM_DISARM_LAND"]
        if wait < 0.0 or t - self._touchdown < wait - 1e-9:
            return None
        self.arm(False, False, True)
        return f"landed: disarmed after {wait:g} s on the ground (COM_DISARM_LAND)"

    # -- control at physics rate ---------------------------------------------------------
    def _climb_limits(self) -> tuple[float, float]:
        """(fastest climb, fastest descent), m/s, of the altitude hold."""
        if self.ardupilot:
            return self.params["WPNAV_SPEED_UP"] / 100.0, abs(self.params["WPNAV_SPEED_DN"]) / 100.0
        return self.params["MPC_Z_VEL_MAX_UP"], self.params["MPC_Z_VEL_MAX_DN"]

    def _vertical(self, s, z_ref: float | None, vz_ff: float) -> float:
        """Thrust (N) of the altitude/vertical-speed P loops, tilt compensated (NED: z down).
        z_ref None: track the vertical speed vz_ff alone (the Land descent)."""
        up, dn = self._climb_limits()
        vz_t = vz_ff if z_ref is None else clamp(vz_ff + ALT_P * (z_ref - s[2]), -up, dn)
        a = VZ_P * (vz_t - s[5])
        r33 = max(HOLD_MIN_R33, 1.0 - 2.0 * (s[7] * s[7] + s[8] * s[8]))
        return max(0.0, self.mass * (self.gravity - a) / r33)

    def _horizontal(self, s, ref) -> tuple[float, float]:
        """Lean demand (world NE acceleration, |a| ≤ XY_ACC_MAX): PD on the hold point ``ref``, or,
        with no hold point, brake on the speed alone."""
        if ref is None:
            ax, ay = -BRAKE_GAIN * s[3], -BRAKE_GAIN * s[4]
        else:
            ax = XY_P * (ref[0] - s[0]) - XY_D * s[3]
            ay = XY_P * (ref[1] - s[1]) - XY_D * s[4]
        a = math.hypot(ax, ay)
        k = XY_ACC_MAX / a if a > XY_ACC_MAX else 1.0       # the lean limit is on the total tilt
        return ax * k, ay * k

    def _lean(self, s, quat, rates, ax: float, ay: float):
        """Torques that tilt toward the lean giving world acceleration (ax, ay) at the held yaw."""
        c, sn = math.cos(self.hold_yaw), math.sin(self.hold_yaw)
        g = self.gravity
        q_t = euler_to_quat((-ax * sn + ay * c) / g, -(ax * c + ay * sn) / g, self.hold_yaw)
        cmd = attitude_error_rates(quat, q_t, self.attitude_gain)
        return rate_loop(cmd, rates, self.inertia, self.rate_gain)

    def _brake_demand(self, s, quat, rates):
        """PX4 failsafe Position/Hold/Land: brake, capture the hold point once slow, hold it."""
        if self._z_ref is None:
            self._z_ref = s[2]
        if self._pos_ref is None and math.hypot(s[3], s[4]) < BRAKE_CAPTURE_V:
            self._pos_ref = [s[0], s[1], s[2]]
        tau = self._lean(s, quat, rates, *self._horizontal(s, self._pos_ref))
        if s[2] >= 0.0:
            return 0.0, tau        # on the ground: motors at idle (Land: until the disarm), as the hover hold
        if self._law == "brake":
            return self._vertical(s, self._z_ref, 0.0), tau
        return self._vertical(s, None, self.params["MPC_LAND_SPEED"]), tau

    def _thrust(self, s) -> float:
        mode = self._thrust_mode
        if mode == "newtons" or not self.ardupilot:
            return self.thrust_n
        if mode == "boost":
            # AC_AttitudeControl_Multi::get_throttle_boosted: throttle / cos(tilt), fading out past 84°.
            r33 = 1.0 - 2.0 * (s[7] * s[7] + s[8] * s[8])
            k = clamp(10.0 * r33, 0.0, 1.0) / clamp(r33, 0.1, 1.0)
            sp = self.setpoint
            return self.profile.thrust_curve.to_newtons(min(1.0, sp.thrust * k), self.thrust_max)
        if self._z_ref is None:
            self._z_ref = s[2]
        return self._vertical(s, self._z_ref, self._climb_vz)

    def demand(self, s) -> tuple[float, tuple[float, float, float]]:
        """(F, τ) demanded for state s, before actuator saturation."""
        law = self._law
        if law == "off":
            return 0.0, (0.0, 0.0, 0.0)
        rates = (s[10], s[11], s[12])
        if law == "rates":
            F = self.thrust_n if self._fixed_thrust else self._thrust(s)
            return F, rate_loop(self._rates_cmd, rates, self.inertia, self.rate_gain)
        quat = (s[6], s[7], s[8], s[9])
        if law == "attitude" or law == "position":
            if law == "position":
                if self._pc_stale:
                    self._position_step(s, 0.0)
                F = self._pc_thrust
            else:
                F = self.thrust_n if self._fixed_thrust else self._thrust(s)
            att = attitude_error_rates(quat, self._q_target, self.attitude_gain)
            ff = self._rates_cmd                                          # valid rates / the yaw rate: feed-forward
            cmd = (att[0] + ff[0], att[1] + ff[1], att[2] + ff[2])
            return F, rate_loop(cmd, rates, self.inertia, self.rate_gain)
        if self.hold_yaw is None:
            self.hold_yaw = yaw_of(quat)
        if law == "levelclimb":
            if self._z_ref is None:
                self._z_ref = s[2]
            cmd = attitude_error_rates(quat, level_quat(self.hold_yaw), self.attitude_gain)
            return self._vertical(s, self._z_ref, 0.0), rate_loop(cmd, rates, self.inertia, self.rate_gain)
        if law == "poshold":
            ref = self._pos_ref
            if ref is None:
                ref = self._pos_ref = [s[0], s[1], s[2] if self.takeoff_z is None else self.takeoff_z]
            elif self.takeoff_z is not None:
                ref[2] = self.takeoff_z
            return self._vertical(s, ref[2], 0.0), self._lean(s, quat, rates, *self._horizontal(s, ref))
        if law in ("brake", "land"):
            return self._brake_demand(s, quat, rates)
        # Level hover hold (no offboard mode, no setpoint yet, or setpoint timeout).
        cmd = attitude_error_rates(quat, level_quat(self.hold_yaw), self.attitude_gain)
        if s[2] >= 0.0:
            F = 0.0        # landed: motors at idle, the hold does not take off by itself
        else:
            r33 = max(HOLD_MIN_R33, 1.0 - 2.0 * (s[7] * s[7] + s[8] * s[8]))
            F = self.mass * (self.gravity + HOLD_VZ_GAIN * s[5]) / r33
        return F, rate_loop(cmd, rates, self.inertia, self.rate_gain)
