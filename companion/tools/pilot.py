"""The ``fly`` pilot: the paper's NOMINAL cascaded controller as an offboard app over MAVLink.

It knows nothing of barriers: it flies a scenario's reference the way a MAVSDK offboard app
would (/work/shared/peers.md), so it can fly the bare plant, a SITL, or go through the safety
companion, which then replaces its commands by safe ones.

Sequence (MAVSDK's, on the wire):

1. HEARTBEAT as sysid 245 / compid 190, MAV_TYPE_GCS, at 1 Hz from the start; wait for a HEARTBEAT
   from the target system's component 1 (the autopilot: PX4 or ArduPilot, from its ``autopilot``
   field).  Nothing within ``connect_timeout`` wall s → failure.
2. Stream SET_ATTITUDE_TARGET (type_mask 128, q = [0, 0, 0, 0], body rates, normalised thrust)
   answering telemetry; then COMMAND_LONG 400 (p1 = 1) to sys/1, ``ARM_TRIES`` sends ``RETRY_S``
   wall s apart until COMMAND_ACK ACCEPTED (a HEARTBEAT already showing armed counts).
3. After ``PRESTREAM_S`` s of vehicle time of streaming (PX4 wants > 2 Hz for ~1 s before OFFBOARD
   engages), DO_SET_MODE (176): PX4 p1 = 1 (+128 if armed), p2 = 6 (OFFBOARD); ArduPilot p1 = 1,
   p2 = 4 (GUIDED).  Same retries; then a HEARTBEAT received after the ACK must show the mode
   (base_mode bit 0 and the custom mode), within ``MODE_CONFIRM_S`` wall s.
4. Scenario time t = 0 is the vehicle time (time_boot_ms) of the first complete telemetry tick
   received after the mode was confirmed.  From then on each command tracks the reference at t
   (r_d, ṙ_d, r̈_d and ψ_d of the scenario, exact derivatives).  Before t = 0 (pre-roll) the
   pilot holds the reference's start point: r_d(0), zero velocity and acceleration, ψ_d(0).
5. The scenario's timed events go out as PARAM_SET to (sys, 191) — the safety companion — at the
   first tick with t ≥ event.t, *before* that tick's setpoint (so in lockstep a companion applies
   them to the very command that answers the tick); re-sent ``PARAM_TRIES`` times ``RETRY_S`` wall s
   apart until a PARAM_VALUE with that id echoes back.  Nobody answering (no companion) is one warning.
6. Done at the first tick with t ≥ duration: exit status 0 with a one-line summary.  Failures
   (no autopilot, telemetry silent for ``telemetry_timeout`` wall s, arming or mode refused) set
   :attr:`Pilot.failed` and exit status 1.

State: LOCAL_POSITION_NED (position, velocity) and ATTITUDE (roll, pitch, yaw, rates) of the same
time_boot_ms form one telemetry tick; the newest complete tick received wins (older ticks pending
in the same batch are skipped).  By default every tick is answered, stamped with that tick's
time_boot_ms — which is exactly what the plant's lockstep waits for; ``rate_hz`` instead answers only
ticks at least 1/rate_hz s of vehicle time after the last answered one (a MAVSDK-like 20–50 Hz
stream; with a lockstep plant each unanswered tick then costs its lockstep timeout).  A tick seen
again with the stamp already answered (a lockstep plant re-sends a tick whose answer it is still
waiting for) gets the same command again.

Wall time is used only for what is about the link — heartbeats, retries, timeouts — and is passed
in by the caller (``now``): :class:`Pilot` is sans-I/O (fed decoded messages, returns messages to
send).  :func:`fly` is the thin loop around a :class:`~mavlink_msgs.link.Link`.
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass

from mavlink_msgs.attitude import euler_to_rotmat
from mavlink_msgs.dialect import (ARDUCOPTER_MODE_GUIDED, COMP_ONBOARD_COMPUTER, PX4_MAIN_MODE_OFFBOARD,
                                  mavlink)
from mavlink_msgs.messages import AttitudeTarget, heartbeat, nonfinite_fields, param_id
from mavlink_msgs.profile import Profile
from mavlink_msgs.scenario import Scenario

from ..law.nominal import nominal_command
from ..law.thrust import thrust_command
from ..law.state import Model, VehicleState

SYSTEM_ID, COMPONENT_ID = 245, 190        # MAVSDK's ids on the wire (peers.md)
AUTOPILOT_COMPONENT = 1
HEARTBEAT_S = 1.0                          # wall
ARM_TRIES = 4                              # MAVSDK: 4 sends 0.5 s apart
RETRY_S = 0.5                              # wall
PARAM_TRIES = 3
MODE_CONFIRM_S = 3.0                       # wall: a HEARTBEAT must show the mode within this
PRESTREAM_S = 1.0                          # vehicle s of setpoint stream before DO_SET_MODE
PROGRESS_S = 2.0                           # vehicle s between progress lines

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
ARMED_FLAG = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
CUSTOM_FLAG = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED

# Phases, in order.
DISCOVER, ARMING, PRESTREAM, MODE, CONFIRM, FLYING, DONE, FAILED = (
    "discover", "arming", "prestream", "mode", "confirm", "flying", "done", "failed")
# ArduPilot only (ArduCopter GUIDED, peers.md): thrust must be throttle, and attitude targets are
# honoured only when flying, after a NAV_TAKEOFF; a setpoint during the takeoff would abort it.
AP_OPTIONS, AP_MODE, AP_ARM, AP_TAKEOFF, AP_CLIMB = "guid_options", "ap_mode", "ap_arm", "takeoff", "climb"
GUID_THROTTLE_BIT = 8                      # GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET.thrust is throttle
AIRBORNE_Z = -0.3                          # m (NED): below this the vehicle is taken as flying
TAKEOFF_REACHED = 0.9                      # share of the takeoff altitude that counts as reached
UNPAIRED_MAX_AGE_MS = 100                  # a LOCAL_POSITION_NED older than this pairs with no ATTITUDE


def enum_name(enum: str, value: int) -> str:
    e = mavlink.enums.get(enum, {}).get(value)
    return e.name if e is not None else f"{enum} {value}"


def result_name(result: int) -> str:
    return enum_name("MAV_RESULT", result).removeprefix("MAV_RESULT_")


@dataclass
class _Command:
    """A COMMAND_LONG in flight: what, how often sent, the result once ACKed."""
    name: str
    command: int
    params: tuple
    tries: int = 0
    next_at: float = 0.0
    result: int | None = None


@dataclass
class _ParamSet:
    name: str
    value: float
    tries: int = 0
    next_at: float = 0.0
    echoed: bool = False


class Pilot:
    """Sans-I/O offboard pilot: :meth:`handle` each decoded message, :meth:`poll` for what to send."""

    def __init__(self, scenario: Scenario, profile: Profile, *, target_system: int = 1,
                 rate_hz: float | None = None, duration: float | None = None,
                 connect_timeout: float = 10.0, telemetry_timeout: float = 3.0, now: float = 0.0,
                 clock: str = "offboard", arm_timeout: float = 0.0):
        self.scn = scenario
        self.profile = profile
        self.model = Model.from_profile(profile)
        self.target_system = target_system
        self.rate_hz = rate_hz
        self.duration = scenario.duration if duration is None else duration
        self.connect_timeout = connect_timeout
        self.telemetry_timeout = telemetry_timeout
        self.phase = DISCOVER
        self.failed: str | None = None
        self.notes: list[tuple[str, str]] = []    # (kind, text): "info", "warn", "progress"
        self._start = now
        self._next_hb = now
        # What the vehicle said.
        self.autopilot: int | None = None
        self.base_mode = 0
        self.custom_mode = 0
        self.heartbeats = 0
        self._att = None                  # newest (time_boot_ms, ATTITUDE)
        self._lpn = None                  # newest (time_boot_ms, LOCAL_POSITION_NED)
        self._pending: tuple[int, bool] | None = None   # newest complete tick: (ms, after mode confirmed)
        self._last_tick_wall = now
        self.bad_telemetry = 0
        # What we did.
        self.ticks_answered = 0
        self.resent = 0
        self.commands_sent = 0
        self.acks = 0
        self._last_ms: int | None = None  # stamp of the last answered tick
        self._last_sp = None              # its SET_ATTITUDE_TARGET (re-sent on a repeated tick)
        self._stream_start_ms: int | None = None
        self._cmd: _Command | None = None
        self.arm_result: int | None = None
        self.mode_result: int | None = None
        self._confirm_after = 0           # heartbeats counted when the mode ACK came
        self._confirm_deadline = 0.0
        self._confirm_deadline_ms = 0.0
        self._confirmed = False
        # Scenario t = 0: the first tick after OFFBOARD was confirmed ("offboard", MAVSDK-like), or
        # the vehicle's boot ("vehicle": t = time_boot_ms, so a plant started airborne by the same
        # scenario flies the experiment from its initial state, as the paper's figures do).
        if clock not in ("offboard", "vehicle"):
            raise ValueError(f"clock must be 'offboard' or 'vehicle', got {clock!r}")
        self.t0_ms: int | None = 0 if clock == "vehicle" else None
        self.guid_options: int | None = None   # ArduPilot's, as its PARAM_VALUE said
        self.arm_timeout = arm_timeout         # wall s during which a refused arming is asked again
        self._unpaired = 0
        self._ticked = False                   # a complete telemetry tick has been seen
        self._takeoff_alt = 0.0
        self.t = 0.0                      # scenario time of the last answered tick
        self._events = list(scenario.events)
        self.params: list[_ParamSet] = []
        self._param_warned = False
        self._next_progress = 0.0
        self.max_error = 0.0              # |r − r_d| on telemetry, t ≥ 0
        self.last_error = math.nan

    # -- status ------------------------------------------------------------------------------
    @property
    def finished(self) -> bool:
        return self.phase in (DONE, FAILED)

    @property
    def exit_code(self) -> int:
        return 0 if self.phase == DONE else 1

    @property
    def px4(self) -> bool:
        """PX4 mode numbers unless the autopilot says ArduPilot (MAVSDK does the same)."""
        return self.autopilot != mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & ARMED_FLAG) or self.arm_result == ACCEPTED

    @property
    def mode_shown(self) -> bool:
        """The last HEARTBEAT shows OFFBOARD (PX4: main mode 6) or GUIDED (ArduPilot)."""
        if not self.base_mode & CUSTOM_FLAG:
            return False
        if self.px4:
            return (self.custom_mode >> 16) & 0xFF == PX4_MAIN_MODE_OFFBOARD
        return self.custom_mode == ARDUCOPTER_MODE_GUIDED

    @property
    def mode_name(self) -> str:
        return "OFFBOARD" if self.px4 else "GUIDED"

    def _note(self, kind: str, text: str) -> None:
        self.notes.append((kind, text))

    def pop_notes(self) -> list[tuple[str, str]]:
        out, self.notes = self.notes, []
        return out

    def _fail(self, why: str) -> None:
        if not self.finished:
            self.phase = FAILED
            self.failed = why

    def summary(self) -> str:
        params = f", params echoed {sum(p.echoed for p in self.params)}/{len(self.params)}" if self.params else ""
        arm = result_name(self.arm_result) if self.arm_result is not None else "-"
        mode = result_name(self.mode_result) if self.mode_result is not None else "-"
        t0 = f"{self.t0_ms / 1000:.3f} s" if self.t0_ms is not None else "-"
        status = "done" if self.phase == DONE else f"FAILED ({self.failed})" if self.failed else self.phase
        return (f"fly: {self.scn.name} {status}: t={self.t:.2f}/{self.duration:g} s (t=0 at vehicle {t0}), "
                f"ticks answered {self.ticks_answered}, commands sent {self.commands_sent} "
                f"(re-sent {self.resent}), COMMAND_ACKs {self.acks} (arm {arm}, mode {mode}){params}, "
                f"max |r-r_d| {self.max_error:.3f} m, last {self.last_error:.3f} m")

    # -- input -------------------------------------------------------------------------------
    def handle(self, msg, now: float) -> None:
        """Take one decoded message (``now``: wall time, monotonic s)."""
        if self.finished:
            return
        t = msg.get_type()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if src == (self.target_system, AUTOPILOT_COMPONENT):
            if t == "HEARTBEAT":
                self._heartbeat(msg, now)
            elif t in ("ATTITUDE", "LOCAL_POSITION_NED"):
                self._telemetry(t, msg)
            elif t == "COMMAND_ACK":
                self._ack(msg)
            elif t == "PARAM_VALUE" and param_id(msg) == "GUID_OPTIONS":
                self.guid_options = int(msg.param_value)
        elif t == "PARAM_VALUE" and src == (self.target_system, COMP_ONBOARD_COMPUTER):
            pid = param_id(msg)
            for p in self.params:
                if p.name == pid:
                    p.echoed = True
        elif t == "COMMAND_ACK" and src[0] == self.target_system:
            self._ack(msg)          # an ACK relayed by another component (a router) still counts

    def _heartbeat(self, msg, now: float) -> None:
        self.heartbeats += 1
        self.autopilot = msg.autopilot
        self.base_mode = msg.base_mode
        self.custom_mode = msg.custom_mode
        if self.phase == DISCOVER:
            self.phase = ARMING
            self._last_tick_wall = now
            self._note("info", f"found {enum_name('MAV_AUTOPILOT', msg.autopilot).removeprefix('MAV_AUTOPILOT_')} "
                       f"autopilot, system {self.target_system} component 1 "
                       f"({'armed' if self.base_mode & ARMED_FLAG else 'disarmed'}, custom_mode {msg.custom_mode})")
        elif self.phase == CONFIRM and self.heartbeats > self._confirm_after and self.mode_shown:
            self._confirmed = True
            self.phase = FLYING
            self._note("info", f"{self.mode_name} confirmed by HEARTBEAT (custom_mode {self.custom_mode})")

    def _telemetry(self, kind: str, msg) -> None:
        if nonfinite_fields(msg):
            self.bad_telemetry += 1
            return
        ms = int(msg.time_boot_ms)
        slot = "_att" if kind == "ATTITUDE" else "_lpn"
        old = getattr(self, slot)
        if old is not None and ms < old[0]:
            return                   # out of order: keep the newer
        setattr(self, slot, (ms, msg))
        if kind == "ATTITUDE" and self._lpn is not None and self._lpn[0] != ms:
            # Streams at their own rates and stamps (ArduPilot, PX4): after a few unpaired ATTITUDEs,
            # each ATTITUDE with a recent LOCAL_POSITION_NED makes a tick, stamped as the ATTITUDE.
            self._unpaired += 1
            if self._unpaired > 3 and ms - self._lpn[0] <= UNPAIRED_MAX_AGE_MS and \
                    (self._last_ms is None or ms > self._last_ms):
                self._pending = (ms, self._confirmed)
            return
        if self._att is not None and self._lpn is not None and self._att[0] == self._lpn[0]:
            self._unpaired = 0
            # A new tick, or the plant's lockstep re-send of the one it waits for (answered again
            # once, on its LOCAL_POSITION_NED, which closes a tick's telemetry).
            if self._last_ms is None or ms > self._last_ms or (ms == self._last_ms and kind == "LOCAL_POSITION_NED"):
                self._pending = (ms, self._confirmed)

    def _ack(self, msg) -> None:
        if getattr(msg, "target_system", 0) not in (0, SYSTEM_ID) or \
                getattr(msg, "target_component", 0) not in (0, COMPONENT_ID):
            return                   # someone else's command
        c = self._cmd
        if c is not None and msg.command == c.command and c.result is None:
            self.acks += 1
            c.result = msg.result

    # -- output ------------------------------------------------------------------------------
    def poll(self, now: float) -> list:
        """Messages to send now; advances the state machine."""
        out: list = []
        if self.finished:
            return out
        if now >= self._next_hb:
            self._next_hb = max(self._next_hb + HEARTBEAT_S, now)
            out.append(heartbeat(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE))
        if self.phase == DISCOVER:
            if now - self._start >= self.connect_timeout:
                self._fail(f"no HEARTBEAT from an autopilot (system {self.target_system}, component 1) "
                           f"within {self.connect_timeout:g} s")
            return out
        if self._pending is not None:
            ms, confirmed = self._pending
            self._pending = None
            self._last_tick_wall = now
            self._ticked = True
            if self.px4 or self.phase in (FLYING, DONE):
                self._answer(ms, confirmed, now, out)
        elif now - self._last_tick_wall > (self.telemetry_timeout if self._ticked else
                                           max(self.telemetry_timeout, self.connect_timeout)):
            # (Before the first tick the vehicle may simply not have a position yet: ArduPilot sends
            # no LOCAL_POSITION_NED until its EKF has one, up to a minute after boot.)
            self._fail(f"telemetry lost: no ATTITUDE + LOCAL_POSITION_NED tick from system "
                       f"{self.target_system} for {now - self._last_tick_wall:.1f} s")
            return out
        self._sequence(now, out)
        self._params(now, out)
        return out

    def _command(self, name: str, command: int, *params: float) -> None:
        p = tuple(params) + (0.0,) * (7 - len(params))
        self._cmd = _Command(name, command, p)

    def _send_command(self, now: float, out: list) -> None:
        c = self._cmd
        out.append(mavlink.MAVLink_command_long_message(self.target_system, AUTOPILOT_COMPONENT, c.command,
                                                        c.tries, *c.params))   # confirmation counts retries
        c.tries += 1
        c.next_at = now + RETRY_S

    def _run_command(self, now: float, out: list) -> int | None:
        """Drive the command in flight; its final MAV_RESULT, or None while still trying.

        ACCEPTED ends it; TEMPORARILY_REJECTED or no ACK is retried up to ARM_TRIES sends;
        anything else (DENIED, FAILED, UNSUPPORTED ...) ends it.  -1 = never ACKed."""
        c = self._cmd
        if c.result is not None and c.result != mavlink.MAV_RESULT_TEMPORARILY_REJECTED:
            return c.result
        if c.tries == 0 or now >= c.next_at:
            if c.tries >= ARM_TRIES:
                return c.result if c.result is not None else -1
            c.result = None
            self._send_command(now, out)
        return None

    def _sequence(self, now: float, out: list) -> None:
        if not self.px4:
            self._sequence_ardupilot(now, out)
            return
        if self.phase == ARMING:
            if self._stream_start_ms is None:
                return                          # a setpoint first (MAVSDK's offboard needs one)
            if self._cmd is None:
                self._command("arm", mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
            res = self._run_command(now, out)
            if res is None:
                return
            self.arm_result = res if res >= 0 else None
            if res == ACCEPTED or self.base_mode & ARMED_FLAG:
                self._note("info", f"armed (COMMAND_ACK {result_name(res) if res >= 0 else 'none'})")
                self._cmd = None
                self.phase = PRESTREAM
            else:
                self._fail(f"arming refused: COMMAND_ACK {result_name(res)}" if res >= 0 else
                           f"arming: no COMMAND_ACK after {ARM_TRIES} tries")
        elif self.phase == PRESTREAM:
            if self._last_ms is not None and self._last_ms - self._stream_start_ms >= PRESTREAM_S * 1000:
                if self.px4:
                    p1 = CUSTOM_FLAG | (ARMED_FLAG if self.armed else 0)
                    self._command("mode", mavlink.MAV_CMD_DO_SET_MODE, float(p1), float(PX4_MAIN_MODE_OFFBOARD))
                else:
                    self._command("mode", mavlink.MAV_CMD_DO_SET_MODE, float(CUSTOM_FLAG),
                                  float(ARDUCOPTER_MODE_GUIDED))
                self.phase = MODE
                self._sequence(now, out)
        elif self.phase == MODE:
            res = self._run_command(now, out)
            if res is None:
                return
            self.mode_result = res if res >= 0 else None
            self._cmd = None
            if res == ACCEPTED:
                self.phase = CONFIRM
                self._confirm_after = self.heartbeats
                self._confirm_deadline = now + MODE_CONFIRM_S
                # ... and as much vehicle time: a lockstep plant on a busy machine runs slower than
                # the wall clock, and its HEARTBEATs come per vehicle second.
                self._confirm_deadline_ms = (self._last_ms or 0) + MODE_CONFIRM_S * 1000
            else:
                self._fail(f"{self.mode_name} refused: DO_SET_MODE COMMAND_ACK {result_name(res)}" if res >= 0
                           else f"{self.mode_name}: no COMMAND_ACK for DO_SET_MODE after {ARM_TRIES} tries")
        elif self.phase == CONFIRM and now >= self._confirm_deadline and (self._last_ms or 0) >= self._confirm_deadline_ms:
            self._fail(f"DO_SET_MODE was ACCEPTED but no HEARTBEAT within {MODE_CONFIRM_S:g} s showed "
                       f"{self.mode_name} (last base_mode {self.base_mode}, custom_mode {self.custom_mode})")

    def _params(self, now: float, out: list) -> None:
        for p in self.params:
            if p.echoed or now < p.next_at:
                continue
            if p.tries >= PARAM_TRIES:
                if not self._param_warned:
                    self._param_warned = True
                    self._note("warn", f"no PARAM_VALUE echo for {p.name} from {self.target_system}/"
                               f"{COMP_ONBOARD_COMPUTER} after {PARAM_TRIES} tries (no safety companion?); "
                               f"continuing")
                p.next_at = math.inf
                continue
            out.append(mavlink.MAVLink_param_set_message(self.target_system, COMP_ONBOARD_COMPUTER,
                                                         p.name.encode("ascii"), float(p.value),
                                                         mavlink.MAV_PARAM_TYPE_REAL32))
            p.tries += 1
            p.next_at = now + RETRY_S

    # -- the control law ---------------------------------------------------------------------
    def _state(self) -> VehicleState:
        att, lpn = self._att[1], self._lpn[1]
        return VehicleState(self._lpn[0] / 1000.0, (lpn.x, lpn.y, lpn.z), (lpn.vx, lpn.vy, lpn.vz),
                            euler_to_rotmat(att.roll, att.pitch, att.yaw),
                            (att.rollspeed, att.pitchspeed, att.yawspeed))

    def _sequence_ardupilot(self, now: float, out: list) -> None:
        """GUID_OPTIONS bit 3 (checked, set if missing) → GUIDED → arm → NAV_TAKEOFF → climb → fly."""
        if self.phase == ARMING:                     # entered from DISCOVER
            self.phase = AP_OPTIONS
            self._guid_next, self._guid_tries = 0.0, 0
        if self.phase == AP_OPTIONS:
            if self.guid_options is not None and self.guid_options & GUID_THROTTLE_BIT:
                self._note("info", f"GUID_OPTIONS {self.guid_options}: thrust is throttle")
                self.phase = AP_MODE
            elif now >= self._guid_next:
                if self._guid_tries >= PARAM_TRIES:
                    self._fail(f"GUID_OPTIONS not confirmed with bit 3 (got {self.guid_options}): ArduCopter would read "
                               f"thrust as a climb rate; set GUID_OPTIONS {((self.guid_options or 0) | GUID_THROTTLE_BIT)}")
                    return
                value = float((self.guid_options or 0) | GUID_THROTTLE_BIT)
                out.append(mavlink.MAVLink_param_set_message(self.target_system, AUTOPILOT_COMPONENT, b"GUID_OPTIONS",
                                                             value, mavlink.MAV_PARAM_TYPE_INT32))
                self._guid_tries += 1
                self._guid_next = now + RETRY_S
            if self.phase == AP_OPTIONS:
                return
        if self.phase == AP_MODE:
            if self._cmd is None:
                self._command("mode", mavlink.MAV_CMD_DO_SET_MODE, float(CUSTOM_FLAG), float(ARDUCOPTER_MODE_GUIDED))
            res = self._run_command(now, out)
            if res is None:
                return
            self.mode_result, self._cmd = (res if res >= 0 else None), None
            if res != ACCEPTED:
                self._fail(f"GUIDED refused: DO_SET_MODE COMMAND_ACK {result_name(res)}" if res >= 0
                           else f"GUIDED: no COMMAND_ACK for DO_SET_MODE after {ARM_TRIES} tries")
                return
            self.phase = AP_ARM
        if self.phase == AP_ARM:
            if self._cmd is None:
                self._command("arm", mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
            res = self._run_command(now, out)
            if res is None:
                return
            self.arm_result, self._cmd = (res if res >= 0 else None), None
            if res != ACCEPTED and not self.base_mode & ARMED_FLAG:
                if now < self._start + self.arm_timeout:
                    # ArduPilot refuses to arm until its EKF has converged (45–70 s after boot):
                    # with an arm timeout, keep asking, as a person at a GCS would.
                    self._command("arm", mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
                    self._cmd.next_at = now + 1.0
                    self._cmd.tries = 1
                    return
                self._fail(f"arming refused: COMMAND_ACK {result_name(res)}" if res >= 0 else
                           f"arming: no COMMAND_ACK after {ARM_TRIES} tries")
                return
            self._note("info", "armed in GUIDED")
            z = self._lpn[1].z if self._lpn is not None else 0.0
            self._takeoff_alt = max(1.0, -self.scn.reference.position(0.0)[2])
            if z < AIRBORNE_Z:
                self._note("info", f"already flying at {-z:.1f} m: no takeoff")
                self._fly_now()
                return
            self.phase = AP_TAKEOFF
        if self.phase == AP_TAKEOFF:
            if self._cmd is None:
                self._command("takeoff", mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, self._takeoff_alt)
            res = self._run_command(now, out)
            if res is None:
                return
            self._cmd = None
            if res != ACCEPTED:
                if now < self._start + self.arm_timeout:
                    # ArduCopter refuses a takeoff it cannot start yet (e.g. disarmed again by its
                    # idle timeout): within the arm timeout, arm and try again.
                    self._note("info", f"NAV_TAKEOFF refused ({result_name(res) if res >= 0 else 'no ACK'}): again")
                    self.phase = AP_ARM
                    return
                self._fail(f"NAV_TAKEOFF refused: COMMAND_ACK {result_name(res)}" if res >= 0 else
                           f"NAV_TAKEOFF: no COMMAND_ACK after {ARM_TRIES} tries")
                return
            self._note("info", f"taking off to {self._takeoff_alt:.1f} m")
            self.phase = AP_CLIMB
        if self.phase == AP_CLIMB and self._lpn is not None and \
                -self._lpn[1].z >= TAKEOFF_REACHED * self._takeoff_alt:
            self._note("info", f"takeoff reached {-self._lpn[1].z:.1f} m")
            self._fly_now()

    def _fly_now(self) -> None:
        self._confirmed = True
        self.phase = FLYING

    def _answer(self, ms: int, confirmed: bool, now: float, out: list) -> None:
        if ms == self._last_ms:
            out.append(self._last_sp)            # the vehicle is still waiting for this answer
            self.resent += 1
            self.commands_sent += 1
            return
        if self.rate_hz is not None and self._last_ms is not None and \
                ms - self._last_ms < 1000.0 / self.rate_hz - 0.5:
            return
        ref = self.scn.reference
        if self.phase == FLYING and self.t0_ms is None and confirmed:
            self.t0_ms = ms
            self._note("info", f"t = 0 at vehicle time {ms / 1000:.3f} s; flying {self.scn.name} "
                       f"for {self.duration:g} s")
        if self.t0_ms is not None:
            t = (ms - self.t0_ms) / 1000.0
            self.t = t
            if t >= self.duration - 1e-9:
                self.phase = DONE
                return
            while self._events and self._events[0].t <= t + 1e-9:
                for name, val in self._events.pop(0).set.items():
                    self.params.append(_ParamSet(name, val))
                    self._note("info", f"t={t:.2f} s: PARAM_SET {name} = {val:g} to "
                               f"{self.target_system}/{COMP_ONBOARD_COMPUTER}")
            self._params(now, out)               # before this tick's setpoint
            r_d, v_d, a_d = ref.derivatives(t)
            yaw_d = ref.yaw_at(t)
        else:                                    # pre-roll: hold the reference's start point
            r_d, v_d, a_d = ref.position(0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
            yaw_d = ref.yaw_at(0.0)
        s = self._state()
        cmd = nominal_command(s, r_d, v_d, a_d, yaw_d, self.profile.control, self.model,
                              self.profile.actuator.thrust_max)
        # ArduCopter boosts thrust by 1/cos(tilt) (ATC_ANGLE_BOOST, its default): send F·R33's worth.
        thrust = thrust_command(cmd.F, s.R[2][2], self.profile, angle_boost=not self.px4)
        sp = AttitudeTarget.rates_thrust(cmd.p, cmd.q, cmd.r, thrust, time_boot_ms=ms,
                                         target_system=self.target_system,
                                         target_component=AUTOPILOT_COMPONENT).to_msg()
        out.append(sp)
        self._last_ms, self._last_sp = ms, sp
        if self._stream_start_ms is None:
            self._stream_start_ms = ms
        self.ticks_answered += 1
        self.commands_sent += 1
        if self.t0_ms is not None:
            err = math.dist(s.pos, r_d)
            self.last_error = err
            self.max_error = max(self.max_error, err)
            if self.t >= self._next_progress:
                self._next_progress += PROGRESS_S
                self._note("progress", "fly: t={:5.2f} s  pos {:+.2f},{:+.2f},{:+.2f}  ref {:+.2f},{:+.2f},{:+.2f}"
                           "  |e| {:.3f} m".format(self.t, *s.pos, *r_d, err))


def drive(pilot: Pilot, link, flush) -> bool:
    """Feed ``pilot`` (a :class:`Pilot`, or one built on it) what ``link`` receives and send what it
    returns, until it finishes; ``flush()`` after each turn.  False if interrupted (Ctrl-C)."""
    try:
        while not pilot.finished:
            now = time.monotonic()
            for rx in link.recv():
                pilot.handle(rx.msg, now)
            for m in pilot.poll(time.monotonic()):
                link.send(m)
            flush()
            if not pilot.finished:
                link.wait(0.05)
    except KeyboardInterrupt:
        flush()
        return False
    flush()
    return True


def fly(pilot: Pilot, link, *, out=sys.stdout, err=sys.stderr, quiet: bool = False) -> int:
    """Run ``pilot`` over ``link`` (owned by the caller) until it finishes; the exit status."""
    def flush():
        for kind, text in pilot.pop_notes():
            if kind == "warn":
                print(f"fly: warning: {text}", file=err, flush=True)
            elif not quiet:
                print(text if kind == "progress" else f"fly: {text}", file=err, flush=True)
    if not drive(pilot, link, flush):
        print(f"\nfly: interrupted\n{pilot.summary()}", file=err, flush=True)
        return 130
    if pilot.failed:
        print(f"fly: error: {pilot.failed}", file=err, flush=True)
    print(pilot.summary(), file=out, flush=True)
    return pilot.exit_code
