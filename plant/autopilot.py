"""The emulated flight stack: arming, flight modes, setpoint handling, attitude and body-rate loops.

No MAVLink I/O here (``plant/node.py`` decodes and answers messages); this object is fed decoded
values with the simulated time and is asked, at physics rate, for the thrust and torques to demand.

* Modes (``Dialect``): PX4 emulation by default — custom_mode = main << 16 | sub << 24, OFFBOARD is
  main mode 6; ``--dialect ardupilot`` uses ArduCopter numbers, GUIDED = 4.  In every mode other than
  OFFBOARD/GUIDED an armed vehicle does the same thing: level hover hold (below).
* SET_ATTITUDE_TARGET is followed only while armed and in OFFBOARD/GUIDED.  Like PX4, OFFBOARD is
  refused unless a setpoint arrived within the setpoint timeout.  Body rates go to the rate loop
  (an ignored axis is commanded to zero); a quaternion goes through the attitude P loop, with any
  valid body rates as feed-forward; ``thrust`` maps to newtons through the profile's thrust curve.
* Setpoint timeout: no setpoint for ``setpoint_timeout`` s (sim time) → level hover hold, with a
  STATUSTEXT; the next setpoint resumes offboard control, with another.
* Level hover hold: attitude level at the yaw held when the hold began; thrust m(g + k_vz·vz)/R33,
  which hovers and damps the vertical speed (horizontal drift is not corrected, like ALT_HOLD).
  Landed (z = 0) the hold idles the motors: only a setpoint takes the vehicle off.
* Rate loop, at physics rate with the true body rates: τ = I·Kω·(Ω_cmd − Ω) + Ω × IΩ (design.md §3,
  the gyroscopic term of eq:omega_accel cancelled), so each axis follows Ω̇ = Kω(Ω_cmd − Ω).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from mavlink_msgs.attitude import quat_conjugate, quat_multiply, quat_normalize
from mavlink_msgs.dialect import mavlink
from mavlink_msgs.messages import AttitudeTarget

HOLD_VZ_GAIN = 2.0       # 1/s: vertical-speed damping of the hover hold
HOLD_MIN_R33 = 0.5       # don't divide by a tilt beyond 60° when compensating thrust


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
    # ArduCopter (ArduCopter/mode.h): GUIDED = 4, LOITER = 5.
    "ardupilot": Dialect("ardupilot", mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 4, 5),
}


def attitude_error_rates(q, q_target, gain: float) -> tuple[float, float, float]:
    """Attitude P loop: body rates that turn q toward q_target, gain·(rotation vector of the error).

    q_err = q* ⊗ q_t is the error in body axes; 2·sign(w)·vec(q_err) is its rotation vector to
    first order (the sign picks the short way round)."""
    e = quat_multiply(quat_conjugate(q), q_target)
    k = 2.0 * gain if e[0] >= 0.0 else -2.0 * gain
    return (k * e[1], k * e[2], k * e[3])


def rate_loop(rates_cmd, rates, inertia, gain) -> tuple[float, float, float]:
    """τ = I·Kω·(Ω_cmd − Ω) + Ω × IΩ (design.md §3, eq:omega_accel)."""
    p, q, r = rates
    ix, iy, iz = inertia
    return (ix * gain[0] * (rates_cmd[0] - p) + (iz - iy) * q * r,
            iy * gain[1] * (rates_cmd[1] - q) + (ix - iz) * r * p,
            iz * gain[2] * (rates_cmd[2] - r) + (iy - ix) * p * q)


def level_quat(yaw: float) -> tuple[float, float, float, float]:
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def yaw_of(q) -> float:
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


class Autopilot:
    """State: armed, custom_mode, the last setpoint and when it came, whether we are holding."""

    def __init__(self, profile, *, setpoint_timeout: float = 0.5, dialect: str = "px4",
                 airborne: bool = False):
        self.profile = profile
        self.dialect = DIALECTS[dialect]
        self.setpoint_timeout = setpoint_timeout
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
        self.thrust_n = 0.0                   # newtons of the last setpoint that set thrust
        self.timed_out = False                # a timeout was announced and not yet resolved
        self.hold_yaw: float | None = None
        self._refresh()

    def _refresh(self) -> None:
        """Choose the control law once per change of inputs (they change only between ticks), so
        that :meth:`demand`, called every physics step, does no bookkeeping."""
        if not self.armed:
            self._law = "off"
        elif self.following:
            sp = self.setpoint
            self._law = "attitude" if sp.attitude_valid else "rates"
            self._rates_cmd = sp.commanded_rates()
            if sp.attitude_valid:      # validate() allows |q| within 1e-3 of 1 (float32 on the wire)
                self._q_target = quat_normalize(sp.q)
        else:
            self._law = "hold"

    # -- modes and arming (return a MAV_RESULT and, if refused, why) -----------------------
    @property
    def offboard(self) -> bool:
        return self.dialect.is_offboard(self.custom_mode)

    @property
    def base_mode(self) -> int:
        m = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        return m | mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else m

    def arm(self, want: bool, force: bool, on_ground: bool) -> tuple[int, str | None]:
        if not want and self.armed and not on_ground and not force:
            # PX4 and ArduCopter refuse to disarm in flight unless forced (param2 = 21196).
            return mavlink.MAV_RESULT_DENIED, "disarm refused: in flight (force with param2=21196)"
        self.armed = want
        if not want:
            self.hold_yaw = None
        self._refresh()
        return mavlink.MAV_RESULT_ACCEPTED, None

    def set_mode(self, custom_mode: int, t: float) -> tuple[int, str | None]:
        if self.dialect.is_offboard(custom_mode) and not self._fresh(t):
            # PX4: "OFFBOARD requires a setpoint stream" (MAVSDK's start() sets one first).
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED, "offboard refused: no recent setpoint"
        self.custom_mode = custom_mode
        self._refresh()
        return mavlink.MAV_RESULT_ACCEPTED, None

    # -- setpoints ---------------------------------------------------------------------------
    def accept_setpoint(self, sp: AttitudeTarget, t: float) -> str | None:
        """Store a validated setpoint received at sim time t; a message if control resumes."""
        self.setpoint = sp
        self.setpoint_time = t
        if sp.thrust_valid:
            self.thrust_n = self.profile.thrust_curve.to_newtons(sp.thrust, self.thrust_max)
        resumed = self.timed_out
        self.timed_out = False
        self._refresh()
        return "setpoints resumed: following SET_ATTITUDE_TARGET" if resumed else None

    def _fresh(self, t: float) -> bool:
        return t - self.setpoint_time <= self.setpoint_timeout

    @property
    def following(self) -> bool:
        """True while SET_ATTITUDE_TARGET drives the vehicle (else: off, or hover hold)."""
        return self.armed and self.offboard and self.setpoint is not None and not self.timed_out

    def update(self, t: float) -> str | None:
        """Called once per telemetry tick: detect the setpoint timeout; a message when it fires."""
        if (self.armed and self.offboard and self.setpoint is not None and not self.timed_out
                and not self._fresh(t)):
            self.timed_out = True
            self.hold_yaw = None
            self._refresh()
            return (f"setpoint timeout ({self.setpoint_timeout:g} s): holding level hover")
        return None

    # -- control at physics rate ---------------------------------------------------------
    def demand(self, s) -> tuple[float, tuple[float, float, float]]:
        """(F, τ) demanded for state s, before actuator saturation."""
        law = self._law
        if law == "off":
            return 0.0, (0.0, 0.0, 0.0)
        rates = (s[10], s[11], s[12])
        if law == "rates":
            return self.thrust_n, rate_loop(self._rates_cmd, rates, self.inertia, self.rate_gain)
        quat = (s[6], s[7], s[8], s[9])
        if law == "attitude":
            att = attitude_error_rates(quat, self._q_target, self.attitude_gain)
            ff = self._rates_cmd                                          # valid rates: feed-forward
            cmd = (att[0] + ff[0], att[1] + ff[1], att[2] + ff[2])
            return self.thrust_n, rate_loop(cmd, rates, self.inertia, self.rate_gain)
        # Level hover hold (no offboard mode, no setpoint yet, or setpoint timeout).
        if self.hold_yaw is None:
            self.hold_yaw = yaw_of(quat)
        cmd = attitude_error_rates(quat, level_quat(self.hold_yaw), self.attitude_gain)
        if s[2] >= 0.0:
            F = 0.0        # landed: motors at idle, the hold does not take off by itself
        else:
            r33 = max(HOLD_MIN_R33, 1.0 - 2.0 * (s[7] * s[7] + s[8] * s[8]))
            F = self.mass * (self.gravity + HOLD_VZ_GAIN * s[5]) / r33
        return F, rate_loop(cmd, rates, self.inertia, self.rate_gain)
