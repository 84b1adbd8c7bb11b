"""The MAVLink shell around the simulated vehicle: links, message handling, telemetry and the clock.

It speaks as system 1, component 1 (an autopilot: MAVSDK discovers a vehicle by a HEARTBEAT from
component 1, /work/shared/peers.md) and sends everything to every link.

Handled: COMMAND_LONG / COMMAND_INT — 400 arm/disarm, 176 DO_SET_MODE, 511 SET_MESSAGE_INTERVAL,
512 REQUEST_MESSAGE, 520 REQUEST_AUTOPILOT_CAPABILITIES, and with the ArduPilot dialect 22
NAV_TAKEOFF and 410 GET_HOME_POSITION; anything else is ACKed UNSUPPORTED — SET_MODE,
SET_ATTITUDE_TARGET, SET_POSITION_TARGET_LOCAL_NED and SET_POSITION_TARGET_GLOBAL_INT (plant/autopilot.py
flies them; AUTOPILOT_VERSION advertises both), PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET
(plant/params.py; an unknown name gets no answer, as ArduPilot, and is counted).  The ArduPilot dialect also
streams SIM_STATE (the TRUE state, as ArduPilot SITL does; lat/lon by plant/geo.py), HOME_POSITION and
GPS_GLOBAL_ORIGIN.  Messages addressed to another system or component are ignored and
counted.  Bad input (garbage, CRC errors, truncated frames, unknown ids — counted by the link —,
non-finite or out-of-range fields, invalid type_masks) never stops the plant: it is counted,
rejected setpoints are never applied, and a rate-limited STATUSTEXT (and a stderr line) says so.

Position targets: the zero-velocity one (messages.is_stop_target) goes to Autopilot.accept_stop as it arrives,
as before.  Any other is checked by Autopilot.position_target_problem — refused with its reason like a bad
attitude target (counted in rejected setpoints, "rejected setpoint: SET_POSITION_TARGET_... why"; with the
ArduPilot dialect in GUIDED it also sets the position hold, as ArduCopter's ``mode_guided.init(true)``) — and
applied like an attitude target (ignored the same way when ArduCopter would: not GUIDED, disarmed, not
flying), resolved against the TRUE state at that moment (in real time the physics has been stepped to its
arrival).

Clock (design.md §5), timestamps always sim time:
* real time: the sim follows the wall clock × ``speed``; inputs are polled between ticks and applied
  in arrival order (a setpoint before the DO_SET_MODE right behind it in the same read).  With
  ``start_on_setpoint`` (the default for a scenario's airborne start) the clock starts, as in
  lockstep, with the first valid setpoint (SET_ATTITUDE_TARGET or a position target other than the
  zero-velocity one): the scenario's initial state is where the controller takes over.
* lockstep: sim time starts with the first valid setpoint.  After publishing tick k (stamped t_k) the
  plant waits for a setpoint (attitude or position target) with time_boot_ms ≥ t_k (the answer to
  tick k) or ``lockstep_timeout`` wall seconds, applies the newest answer and steps to t_{k+1}.
  Setpoints stamped before t_k that arrive meanwhile are stale and dropped (determinism).  While
  waiting it re-sends tick k's telemetry every 0.2 s wall and a HEARTBEAT every 1 s wall, and keeps
  answering commands.  Scheduled HEARTBEAT and SYS_STATUS follow sim time in both modes.
"""
from __future__ import annotations

import math
import signal
import sys
import time
import traceback
from dataclasses import dataclass, field

from mavlink_msgs.dialect import mavlink
from mavlink_msgs.link import Link, wait_any
from mavlink_msgs.attitude import quat_to_euler
from mavlink_msgs.messages import (AttitudeTarget, command_ack, heartbeat, is_stop_target, param_id, param_value,
                                   statustext)
from mavlink_msgs.position_target import PositionTarget

from . import geo
from .autopilot import READY_TEXT, Quiet

SYSTEM_ID = 1
COMPONENT_ID = 1
FORCE_DISARM_MAGIC = 21196          # MAV_CMD_COMPONENT_ARM_DISARM param2 that forces (PX4, ArduPilot)
RESEND_S = 0.2                      # lockstep: re-send the waiting tick's telemetry (wall s)
KEEPALIVE_S = 1.0                   # lockstep: HEARTBEAT while sim time stands still (wall s)
REPORT_S = 2.0                      # bad-input summary at most this often (wall s)
REJECT_TEXT_S = 1.0                 # one STATUSTEXT per rejection reason kind at most this often

MSG_HEARTBEAT = mavlink.MAVLINK_MSG_ID_HEARTBEAT
MSG_SYS_STATUS = mavlink.MAVLINK_MSG_ID_SYS_STATUS
MSG_ATTITUDE = mavlink.MAVLINK_MSG_ID_ATTITUDE
MSG_ATTITUDE_QUATERNION = mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
MSG_LOCAL_POSITION_NED = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
MSG_EXTENDED_SYS_STATE = mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE
MSG_AUTOPILOT_VERSION = mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION
MSG_SIM_STATE = mavlink.MAVLINK_MSG_ID_SIM_STATE
MSG_HOME_POSITION = mavlink.MAVLINK_MSG_ID_HOME_POSITION
MSG_GPS_GLOBAL_ORIGIN = mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN

# Streams in the order they go out within a tick; LOCAL_POSITION_NED closes a tick's telemetry.
# Default interval in seconds; None = every tick (--rate-hz); 0 = off until requested.
STREAMS = (
    (MSG_HEARTBEAT, 1.0),
    (MSG_SYS_STATUS, 1.0),
    (MSG_HOME_POSITION, 0),
    (MSG_GPS_GLOBAL_ORIGIN, 0),
    (MSG_EXTENDED_SYS_STATE, 0),
    (MSG_ATTITUDE, None),
    (MSG_ATTITUDE_QUATERNION, None),
    (MSG_SIM_STATE, 0),
    (MSG_LOCAL_POSITION_NED, None),
)
# The ArduPilot dialect's own defaults: SIM_STATE at 50 Hz (SITL's truth), home and origin at 1 Hz.
ARDUPILOT_STREAMS = {MSG_SIM_STATE: 0.02, MSG_HOME_POSITION: 1.0, MSG_GPS_GLOBAL_ORIGIN: 1.0}
# How many leading parameters each handled command needs (they must be finite).
REQUIRED_PARAMS = {400: 1, 176: 2, 511: 2, 512: 1, 520: 0}
MAV_CMD_NAV_TAKEOFF = mavlink.MAV_CMD_NAV_TAKEOFF               # 22
MAV_CMD_GET_HOME_POSITION = mavlink.MAV_CMD_GET_HOME_POSITION   # 410
CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT)
POSITION_TARGETS = ("SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT")
Setpoint = AttitudeTarget | PositionTarget


@dataclass
class Counters:
    """What the plant ignored, and why (reported by STATUSTEXT, stderr and SYS_STATUS)."""
    rejected_setpoints: int = 0        # attitude or position targets that failed validation: never applied
    ignored_setpoints: int = 0         # valid, but the autopilot does not take them now (ArduCopter: not flying)
    unknown_params: int = 0            # PARAM_* naming no parameter of ours (no answer, as ArduPilot)
    rejected_commands: int = 0         # COMMAND_* with non-finite or meaningless parameters
    foreign: int = 0                   # addressed to another system/component
    stale_setpoints: int = 0           # lockstep: stamped before the tick being answered
    lockstep_timeouts: int = 0
    overruns: int = 0                  # real time: the sim fell behind and skipped ahead
    handler_errors: int = 0            # a message our handler failed on (a plant bug, reported)
    unhandled: dict = field(default_factory=dict)   # decoded messages we do not act on, by type

    def summary(self, links) -> str:
        bad = sum(l.stats.bad_data for l in links)
        trunc = sum(l.stats.truncated for l in links)
        unk = sum(l.stats.unknown for l in links)
        unh = sum(self.unhandled.values())
        return (f"bad frames {bad}, truncated {trunc}, unknown ids {unk}, rejected setpoints {self.rejected_setpoints}, "
                f"rejected commands {self.rejected_commands}, for other ids {self.foreign}, "
                f"stale {self.stale_setpoints}, lockstep timeouts {self.lockstep_timeouts}, "
                f"unhandled msgs {unh}, handler errors {self.handler_errors}, "
                f"ignored setpoints {self.ignored_setpoints}, unknown params {self.unknown_params}")


class Node:
    def __init__(self, vehicle, links: list[Link], *, lockstep: bool = False, lockstep_timeout: float = 1.0,
                 speed: float = 1.0, duration: float | None = None, truth=None, log=sys.stderr,
                 start_on_setpoint: bool = False):
        self.v = vehicle
        self.start_on_setpoint = start_on_setpoint
        self.links = links
        self.lockstep = lockstep
        self.lockstep_timeout = lockstep_timeout
        self.speed = speed
        self.duration = duration
        self.truth = truth
        self.log = log
        self.counters = Counters()
        self.intervals: dict[int, int] = {}      # msg id -> ticks between sends (0 = off)
        self.next_due: dict[int, int] = {}
        for mid, _ in STREAMS:
            self._set_interval(mid, None)
        self._stop = False
        self.stopped_by: int | None = None        # the signal that stopped run() (SIGINT: exit 130)
        self._last_report = 0.0
        self._reported = self._bad_input_key()    # report only once something happened
        self._reject_text_at: dict[str, float] = {}
        self.sent_ticks = 0
        self._meas_tick = -1
        self._meas = None

    # -- output ----------------------------------------------------------------------------
    def send(self, msg) -> None:
        for link in self.links:
            link.send(msg)

    def send_together(self, msgs: list) -> None:
        """One tick's messages in one datagram per link (Link.send_frames), as PX4 packs its streams."""
        for link in self.links:
            link.send_frames([link.encode(m) for m in msgs])

    def say(self, severity: int, text: str) -> None:
        for m in statustext(severity, text):
            self.send(m)
        print(f"quad-plant t={self.v.t:.3f}: {text}", file=self.log, flush=True)

    def _reject(self, kind: str, reason: str, verb: str = "rejected") -> None:
        now = time.monotonic()
        key = f"{verb} {kind}"
        if now - self._reject_text_at.get(key, -1e9) >= REJECT_TEXT_S:
            self._reject_text_at[key] = now
            self.say(mavlink.MAV_SEVERITY_WARNING, f"{key}: {reason}")

    def report(self, force: bool = False) -> None:
        """The bad-input summary, when it changed, at most every REPORT_S wall seconds."""
        now = time.monotonic()
        if not force and now - self._last_report < REPORT_S:
            return
        self._last_report = now
        key = self._bad_input_key()
        if key != self._reported:
            # Only bad input re-triggers the report; messages we merely do not act on (PING,
            # PARAM_REQUEST_LIST, ...) are normal chatter, counted in the text but not a reason to talk.
            self._reported = key
            self.say(mavlink.MAV_SEVERITY_NOTICE, "input: " + self.counters.summary(self.links))

    def _bad_input_key(self) -> tuple:
        c = self.counters
        return (sum(l.stats.bad_data for l in self.links), sum(l.stats.truncated for l in self.links),
                sum(l.stats.unknown for l in self.links), c.rejected_setpoints, c.rejected_commands, c.foreign, c.stale_setpoints, c.lockstep_timeouts,
                c.handler_errors)

    # -- telemetry -----------------------------------------------------------------------
    def _default_ticks(self, mid: int) -> int:
        default = dict(STREAMS)[mid]
        if self.v.autopilot.ardupilot:
            default = ARDUPILOT_STREAMS.get(mid, default)
        if default is None:
            return 1
        return max(1, round(default * self.v.rate_hz)) if default > 0 else 0

    def _set_interval(self, mid: int, interval_us: float | None) -> None:
        """SET_MESSAGE_INTERVAL semantics: None/0 default, -1 off, else µs (capped at the tick rate)."""
        if interval_us is None or interval_us == 0:
            n = self._default_ticks(mid)
        elif interval_us < 0:
            n = 0
        else:
            n = max(1, round(interval_us * 1e-6 * self.v.rate_hz))
        self.intervals[mid] = n
        self.next_due[mid] = self.v.ticks

    def build(self, mid: int):
        """The message ``mid`` now (noisy telemetry), or None if we cannot produce it."""
        v, ap, ms = self.v, self.v.autopilot, self.v.time_ms
        if mid == MSG_HEARTBEAT:
            status = mavlink.MAV_STATE_ACTIVE if ap.armed else mavlink.MAV_STATE_STANDBY
            return heartbeat(mavlink.MAV_TYPE_QUADROTOR, ap.dialect.autopilot, ap.base_mode, ap.heartbeat_mode, status)
        if mid == MSG_SYS_STATUS:
            c = self.counters
            bad = sum(l.stats.bad_data + l.stats.truncated + l.stats.unknown for l in self.links)
            sensors = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                       | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION)
            # errors_comm: bad frames; errors_count1: rejected setpoints; errors_count2: other-id messages.
            return mavlink.MAVLink_sys_status_message(sensors, sensors, sensors, 0, 16800, -1, -1, 0,
                                                      min(bad, 65535), min(c.rejected_setpoints, 65535),
                                                      min(c.foreign, 65535), 0, 0)
        if mid == MSG_EXTENDED_SYS_STATE:
            landed = mavlink.MAV_LANDED_STATE_ON_GROUND if v.on_ground else mavlink.MAV_LANDED_STATE_IN_AIR
            return mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_MC, landed)
        if mid == MSG_AUTOPILOT_VERSION:
            return mavlink.MAVLink_autopilot_version_message(CAPABILITIES, 0, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                                             0, 0, 0)
        if mid == MSG_SIM_STATE:
            return self._sim_state()
        if mid == MSG_HOME_POSITION:
            return mavlink.MAVLink_home_position_message(geo.HOME_LAT_E7, geo.HOME_LON_E7, round(geo.HOME_ALT * 1000),
                                                         0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                                                         ms * 1000)
        if mid == MSG_GPS_GLOBAL_ORIGIN:
            return mavlink.MAVLink_gps_global_origin_message(geo.HOME_LAT_E7, geo.HOME_LON_E7,
                                                             round(geo.HOME_ALT * 1000), ms * 1000)
        if mid in (MSG_ATTITUDE, MSG_ATTITUDE_QUATERNION, MSG_LOCAL_POSITION_NED):
            m = self._measurement()
            if mid == MSG_ATTITUDE:
                return mavlink.MAVLink_attitude_message(ms, *m.euler, *m.rates)
            if mid == MSG_ATTITUDE_QUATERNION:
                return mavlink.MAVLink_attitude_quaternion_message(ms, *m.quat, *m.rates)
            return mavlink.MAVLink_local_position_ned_message(ms, *m.position, *m.velocity)
        return None

    def _sim_state(self):
        """SIM_STATE from the TRUE state (no noise), as ArduPilot SITL sends it: attitude, body
        specific force (what an ideal accelerometer reads), body rates, position as lat/lon/alt
        around geo's home (float degrees and degE7), NED velocity; std_dev 0."""
        s = self.v.state
        roll, pitch, yaw = quat_to_euler(s.quat)
        F = self.v.applied[0]
        m, g = self.v.profile.frame.mass, self.v.profile.frame.gravity
        w, x, y, z = s.quat
        # R^T columns: body axes of a world vector v are (R^T v).
        R = ((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
             (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
             (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))
        if self.v.on_ground:
            fw = (0.0, 0.0, -g)                     # the ground carries the weight
            acc = tuple(R[0][i] * fw[0] + R[1][i] * fw[1] + R[2][i] * fw[2] for i in range(3))
        else:
            fe = self.v.wind.current()
            acc = tuple((R[0][i] * fe[0] + R[1][i] * fe[1] + R[2][i] * fe[2]) / m for i in range(3))
            acc = (acc[0], acc[1], acc[2] - F / m)
        lat, lon, alt = geo.ned_to_lla(s.x, s.y, s.z)
        return mavlink.MAVLink_sim_state_message(
            s.qw, s.qx, s.qy, s.qz, roll, pitch, yaw, acc[0], acc[1], acc[2], s.p, s.q, s.r,
            lat, lon, alt, 0.0, 0.0, s.vx, s.vy, s.vz, round(lat * 1e7), round(lon * 1e7))

    def _measurement(self):
        # One noisy measurement per tick, shared by the tick's messages (drawn once: deterministic).
        if self._meas_tick != self.v.steps:
            self._meas = self.v.sensors.measure(self.v.state)
            self._meas_tick = self.v.steps
        return self._meas

    def publish_tick(self) -> None:
        """Send the streams due at this tick and write the truth row."""
        k = self.v.ticks
        due = []
        for mid, _ in STREAMS:
            n = self.intervals[mid]
            if n and k >= self.next_due[mid]:
                self.next_due[mid] = k + n
                due.append(self.build(mid))
        self.send_together(due)
        if self.truth is not None:
            F, tau = self.v.applied
            self.truth.write(self.v.t, self.v.state, F, tau, self.v.last_command())
        self.sent_ticks += 1

    def resend_tick(self) -> None:
        """Lockstep: the waiting tick's telemetry again (same values, same stamps)."""
        self.send_together([self.build(mid) for mid in (MSG_ATTITUDE, MSG_ATTITUDE_QUATERNION, MSG_SIM_STATE,
                                                        MSG_LOCAL_POSITION_NED) if self.intervals[mid]])

    # -- input ---------------------------------------------------------------------------
    def _for_us(self, msg) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        if ts in (0, SYSTEM_ID) and tc in (0, COMPONENT_ID):
            return True
        self.counters.foreign += 1
        return False

    def poll(self, apply=None) -> list[Setpoint]:
        """Handle everything pending; return the valid setpoints addressed to us, oldest first.

        With ``apply`` (real time) each is applied as it comes, in order with the commands around it: a setpoint
        and the OFFBOARD switch right behind it in one read (MAVSDK's offboard start: one setpoint, then
        DO_SET_MODE at once) are taken in that order, as PX4 does, so the switch sees the setpoint."""
        out = []
        for link in self.links:
            for rx in link.recv():
                sp = self.receive(rx.msg)
                if sp is not None:
                    if apply is not None:
                        apply(sp)
                    else:
                        out.append(sp)
        return out

    def receive(self, msg) -> Setpoint | None:
        """One decoded message: handled, and the setpoint it carries if valid and addressed to us."""
        try:
            return self.handle(msg)
        except Exception as e:     # a message we mishandle must not bring the vehicle down
            self.counters.handler_errors += 1
            self._reject("message", f"{msg.get_type()} raised {type(e).__name__}: {e}")
            if self.counters.handler_errors <= 3:
                traceback.print_exc(file=self.log)
            return None

    def handle(self, msg) -> Setpoint | None:
        t = msg.get_type()
        if t == "SET_ATTITUDE_TARGET":
            if not self._for_us(msg):
                return None
            sp = AttitudeTarget.from_msg(msg)
            ap = self.v.autopilot
            why = sp.validate(all_or_no_rates=ap.ardupilot)
            if ap.ardupilot and why is None and not sp.thrust_valid:
                why = f"type_mask {sp.type_mask}: thrust ignored (ArduCopter needs it)"
            if why is not None:
                self.counters.rejected_setpoints += 1
                if ap.ardupilot and (ap.following or ap.tracking) and any(
                        k in why for k in ("all three", "thrust ignored", "quaternion")):
                    # GCS_MAVLINK_Copter: mode_guided.init(true), i.e. a position hold.
                    ap.reset_to_hold()
                    why += "; GUIDED holds position"
                self._reject("setpoint", why)
                return None
            return sp
        if t in POSITION_TARGETS:
            if not self._for_us(msg):
                return None
            if t == "SET_POSITION_TARGET_LOCAL_NED" and is_stop_target(msg):
                return self._stop_target()
            target = PositionTarget.from_msg(msg)
            ap = self.v.autopilot
            why = ap.position_target_problem(target)
            if why is not None:
                self.counters.rejected_setpoints += 1
                if ap.ardupilot and ap.offboard:
                    # GCS_MAVLINK_Copter: an unusable target in GUIDED is mode_guided.init(true), a position hold.
                    ap.reset_to_hold()
                    why += "; GUIDED holds position"
                self._reject("setpoint", f"{t} {why}")
                return None
            return target
        if t in ("COMMAND_LONG", "COMMAND_INT"):
            if self._for_us(msg):
                self._command(msg)
            return None
        if t in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"):
            if self._for_us(msg):
                self._param(t, msg)
            return None
        if t == "TIMESYNC":
            # As PX4 and ArduPilot: a request (tc1 0) is answered at once with our clock, its ts1 echoed.
            if msg.tc1 == 0:
                # (tc1 0 would read as a request: at the held start the clock is still 0)
                self.send(mavlink.MAVLink_timesync_message(max(1, int(self.v.time_ms) * 1_000_000), msg.ts1))
            return None
        if t == "SET_MODE":
            if msg.target_system in (0, SYSTEM_ID):
                self._set_mode(msg.get_srcSystem(), msg.get_srcComponent(), 11, msg.base_mode, msg.custom_mode)
            else:
                self.counters.foreign += 1
            return None
        if t != "HEARTBEAT":
            self.counters.unhandled[t] = self.counters.unhandled.get(t, 0) + 1
        return None

    def _stop_target(self) -> None:
        """A zero-velocity SET_POSITION_TARGET_LOCAL_NED (messages.is_stop_target): the brake, at once."""
        why, said = self.v.autopilot.accept_stop(self.v.t)
        if why is not None:
            self.counters.ignored_setpoints += 1
            self._reject("setpoint", f"zero-velocity target: {why}", verb="ignored")
        elif said:
            self._announce(said)
        return None

    def _param_value(self, name: str) -> None:
        P = self.v.autopilot.params
        self.send(param_value(name, P.wire_value(name), P.index(name), len(P), P.types[name]))

    def _param(self, kind: str, msg) -> None:
        """The parameter protocol: list → every PARAM_VALUE; read by name or index; set → the new
        value.  Unknown names (and indices) get no answer, as ArduPilot; counted."""
        P = self.v.autopilot.params
        if kind == "PARAM_REQUEST_LIST":
            for name in P.names:
                self._param_value(name)
            return
        if kind == "PARAM_REQUEST_READ" and msg.param_index >= 0:
            if msg.param_index < len(P):
                self._param_value(P.names[msg.param_index])
            else:
                self.counters.unknown_params += 1
            return
        name = param_id(msg)
        if name not in P.values:
            self.counters.unknown_params += 1
            return
        if kind == "PARAM_SET":
            why = P.set_from_wire(name, float(msg.param_value))
            if why:
                self.counters.rejected_commands += 1
                self._reject("param", why)
                return
            self.say(mavlink.MAV_SEVERITY_INFO, f"param {name} = {P[name]:g}")
        self._param_value(name)

    def _ack(self, command: int, result: int, src_sys: int, src_comp: int) -> None:
        self.send(command_ack(command, result, src_sys, src_comp))

    def _set_mode(self, src_sys, src_comp, command, base_mode, custom_mode) -> None:
        if not int(base_mode) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self._ack(command, mavlink.MAV_RESULT_DENIED, src_sys, src_comp)
            self._reject("command", f"mode change without MAV_MODE_FLAG_CUSTOM_MODE_ENABLED (base {base_mode})")
            return
        result, why = self.v.autopilot.set_mode(custom_mode, self.v.t)
        self._ack(command, result, src_sys, src_comp)
        if why:
            self.say(mavlink.MAV_SEVERITY_WARNING, why)

    def _command(self, msg) -> None:
        cmd = msg.command
        src_sys, src_comp = msg.get_srcSystem(), msg.get_srcComponent()
        ap = self.v.autopilot
        if cmd == MAV_CMD_NAV_TAKEOFF and ap.ardupilot:
            alt = msg.param7 if msg.get_type() == "COMMAND_LONG" else msg.z     # param7 = altitude, m
            result, why = ap.takeoff(float(alt), self.v.on_ground)
            self._ack(cmd, result, src_sys, src_comp)
            if why:
                self.say(mavlink.MAV_SEVERITY_INFO if result == mavlink.MAV_RESULT_ACCEPTED
                         else mavlink.MAV_SEVERITY_WARNING, why)
            return
        if cmd == MAV_CMD_GET_HOME_POSITION and ap.ardupilot:
            self._ack(cmd, mavlink.MAV_RESULT_ACCEPTED, src_sys, src_comp)
            self.send(self.build(MSG_HOME_POSITION))
            return
        raw = (msg.param1, msg.param2, msg.param3, msg.param4)
        # MAVLink lets a sender leave a parameter unused as NaN (MAVSDK does: REQUEST_MESSAGE p2..p7,
        # ARM p2...): NaN in a parameter a command needs is an error, elsewhere it means "default".
        need = REQUIRED_PARAMS.get(cmd, 0)
        bad = [f"param{i + 1}" for i in range(need) if not math.isfinite(raw[i])]
        if bad:
            self.counters.rejected_commands += 1
            self._ack(cmd, mavlink.MAV_RESULT_DENIED, src_sys, src_comp)
            self._reject("command", f"command {cmd} with non-finite {bad}")
            return
        p = tuple(v if math.isfinite(v) else 0.0 for v in raw)
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] not in (0.0, 1.0):
                self.counters.rejected_commands += 1
                self._ack(cmd, mavlink.MAV_RESULT_DENIED, src_sys, src_comp)
                return
            was = ap.armed
            result, why = ap.arm(p[0] == 1.0, p[1] == FORCE_DISARM_MAGIC, self.v.on_ground)
            self._ack(cmd, result, src_sys, src_comp)
            if why:   # ArduPilot's arming checks report at CRITICAL
                self.say(mavlink.MAV_SEVERITY_CRITICAL if why.startswith("PreArm") else mavlink.MAV_SEVERITY_WARNING,
                         why)
            elif was != ap.armed:
                self.say(mavlink.MAV_SEVERITY_INFO, "armed" if ap.armed else "disarmed")
        elif cmd == mavlink.MAV_CMD_DO_SET_MODE:
            self._set_mode(src_sys, src_comp, cmd, p[0], ap.dialect.custom_mode_from_command(p[1], p[2]))
        elif cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            mid = int(p[0])
            if mid in self.intervals and p[1] >= -1:
                self._set_interval(mid, p[1])
                self._ack(cmd, mavlink.MAV_RESULT_ACCEPTED, src_sys, src_comp)
            else:
                self._ack(cmd, mavlink.MAV_RESULT_UNSUPPORTED if p[1] >= -1 else mavlink.MAV_RESULT_DENIED,
                          src_sys, src_comp)
        elif cmd in (mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            mid = MSG_AUTOPILOT_VERSION if cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES else int(p[0])
            reply = self.build(mid) if 0 <= mid < 1 << 24 else None
            self._ack(cmd, mavlink.MAV_RESULT_ACCEPTED if reply else mavlink.MAV_RESULT_UNSUPPORTED,
                      src_sys, src_comp)
            if reply is not None:
                self.send(reply)
        else:
            self._ack(cmd, mavlink.MAV_RESULT_UNSUPPORTED, src_sys, src_comp)

    # -- the clock ----------------------------------------------------------------------
    def _done(self) -> bool:
        return self._stop or (self.duration is not None and self.v.t >= self.duration - 1e-12)

    def _announce(self, msg: str) -> None:
        """An autopilot event: on the link (PX4 says "Failsafe activated" at CRITICAL), or, for what
        the emulated autopilot keeps to itself (:class:`Quiet`), in the plant's log only."""
        if isinstance(msg, Quiet):
            print(f"quad-plant t={self.v.t:.3f}: {msg} (not sent: the autopilot says nothing)", file=self.log,
                  flush=True)
            return
        low = msg.lower()
        sev = (mavlink.MAV_SEVERITY_CRITICAL if "failsafe activated" in low else
               mavlink.MAV_SEVERITY_WARNING if "timeout" in low else mavlink.MAV_SEVERITY_INFO)
        self.say(sev, msg)

    def _tick(self) -> None:
        msg = self.v.advance_tick()
        if msg:
            self._announce(msg)
        self.publish_tick()

    def apply_setpoint(self, sp: Setpoint) -> None:
        why = self.v.autopilot.refuses_setpoint(self.v.on_ground)
        if why is not None:
            # ArduCopter drops a target it cannot use now, silently; we count it and say so.
            self.counters.ignored_setpoints += 1
            self._reject("setpoint", why, verb="ignored")
            return
        if isinstance(sp, PositionTarget):
            # Resolved now, against the TRUE state (the plant is the vehicle): in real time the physics has been
            # stepped to the arrival, in lockstep to the tick it answers.
            msg = self.v.autopilot.accept_position_target(sp, self.v.t, self.v.state)
        else:
            msg = self.v.autopilot.accept_setpoint(sp, self.v.t)
        if msg:
            self._announce(msg)

    def stop(self, signum: int | None = None, _frame=None) -> None:
        self._stop = True
        self.stopped_by = signum

    def run(self) -> None:
        for sig in (signal.SIGTERM, signal.SIGINT):
            try:
                signal.signal(sig, self.stop)
            except ValueError:      # not the main thread (bench runs us in-process)
                pass
        wall0 = time.monotonic()
        try:
            self.publish_tick()          # tick 0, t = 0
            ap = self.v.autopilot
            if ap.ardupilot and ap.ready:
                self.say(mavlink.MAV_SEVERITY_INFO, READY_TEXT)    # ready at boot (no --ready-delay)
            if self.lockstep:
                self._run_lockstep()
            else:
                if self.start_on_setpoint:
                    # A scenario's initial state is where the controller takes over: the clock waits for
                    # the first valid setpoint as in lockstep (else the vehicle flies on uncommanded while
                    # the companion and the pilot start: measured, 1 s at 1.8 m/s, +0.34 m unavoidable).
                    first = self._wait_answer(first=True)
                    if first is not None:
                        self.apply_setpoint(first)
                self._run_realtime()
        finally:
            wall = time.monotonic() - wall0
            self.report(force=True)
            print(f"quad-plant: stopped at t={self.v.t:.3f} s sim after {wall:.2f} s wall "
                  f"({self.v.t / wall if wall > 0 else 0:.1f}x, {self.counters.overruns} overruns); "
                  f"{self.counters.summary(self.links)}",
                  file=self.log, flush=True)
            if self.truth is not None:
                self.truth.close()

    def _run_realtime(self) -> None:
        """Physics follows the wall clock step by step: before a setpoint is applied the vehicle is
        stepped to the arrival's sim time, so it acts from then on (causal, as a real autopilot);
        stepping whole ticks made a setpoint arriving mid-tick act from the tick's start."""
        v = self.v
        rate = self.speed * v.physics_hz                  # physics steps per wall second
        spt = v.steps_per_tick
        wall0, steps0 = time.monotonic(), v.steps
        while not self._done():
            target = steps0 + int((time.monotonic() - wall0) * rate)
            if target - v.steps > max(0.5 * self.speed, 0.1) * v.physics_hz:
                # Fell far behind (e.g. --speed beyond what the CPU gives): drop the backlog.
                self.counters.overruns += 1
                wall0, steps0 = time.monotonic(), v.steps
                target = v.steps
            self.advance_to(target, 10 * spt)
            self.poll(apply=self.apply_setpoint)
            self.report()
            if v.steps >= target:    # caught up: sleep until the next tick is due, waking for input
                due = wall0 + ((v.steps // spt + 1) * spt - steps0) / rate
                wait_any(self.links, max(0.0, due - time.monotonic()))

    def advance_to(self, target: int, max_steps: int) -> None:
        """Physics towards step ``target`` (at most ``max_steps`` of it now), publishing each tick that ends."""
        v = self.v
        n = 0
        while v.steps < target and n < max_steps and not self._done():
            ended, msg = v.advance_step()
            n += 1
            if ended:
                if msg:
                    self._announce(msg)
                self.publish_tick()

    def _run_lockstep(self) -> None:
        first = True
        while not self._done():
            answer = self._wait_answer(first)
            if answer is not None:
                self.apply_setpoint(answer)
                first = False
            if self._done():
                break
            self._tick()

    def _wait_answer(self, first: bool) -> Setpoint | None:
        """Lockstep: the newest setpoint stamped ≥ the current tick, or None after the timeout."""
        t_k = self.v.time_ms
        start = last_resend = last_hb = time.monotonic()
        while not self._stop:
            answer = None
            for sp in self.poll():
                if sp.time_boot_ms >= t_k:
                    answer = sp                      # newest wins
                else:
                    self.counters.stale_setpoints += 1
            if answer is not None:
                return answer
            now = time.monotonic()
            if not first and now - start >= self.lockstep_timeout:
                self.counters.lockstep_timeouts += 1
                return None
            if now - last_resend >= RESEND_S:
                last_resend = now
                self.resend_tick()
            if now - last_hb >= KEEPALIVE_S:
                last_hb = now
                self.send(self.build(MSG_HEARTBEAT))
            self.report()
            deadline = min(last_resend + RESEND_S, last_hb + KEEPALIVE_S)
            if not first:
                deadline = min(deadline, start + self.lockstep_timeout)
            wait_any(self.links, max(0.0, deadline - time.monotonic()))
        return None
