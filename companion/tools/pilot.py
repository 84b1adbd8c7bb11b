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
   engages), DO_SET_MODE (176): PX4 p1 = 1 (+128 if armed), p2 = 6 (OFFBOARD).  Same retries; then a
   HEARTBEAT received after the ACK must show the mode (base_mode bit 0 and the custom mode), within
   ``MODE_CONFIRM_S`` wall s (and as much vehicle time).
   ArduPilot instead (ArduCopter GUIDED, :meth:`Pilot._sequence_ardupilot`; no setpoint before it flies):
   wait until it is ready — the STATUSTEXT "ArduPilot Ready" (chunked or prefixed text matched), or, missed
   because fly started after the boot, a HEARTBEAT saying STANDBY/ACTIVE ``READY_GRACE_S`` after the first —
   since "ArduPilot Ready" resets the mode to STABILIZE; GUID_OPTIONS bit 3; DO_SET_MODE p2 = 4 (GUIDED),
   confirmed by HEARTBEAT; arm; a HEARTBEAT after arming must still show GUIDED (else DO_SET_MODE again, at
   most ``MODE_TRIES`` times); NAV_TAKEOFF, at most ``TAKEOFF_TRIES`` sends ``TAKEOFF_RETRY_S`` wall s apart
   (re-arming or re-setting GUIDED in between if the vehicle lost either), then the refusal is a failure
   naming its COMMAND_ACK result and what the vehicle said (STATUSTEXT); the climb; then attitude targets.
4. Scenario time t = 0 is the vehicle time (time_boot_ms) of the first complete telemetry tick
   received after the mode was confirmed.  From then on each command tracks the reference at t
   (r_d, ṙ_d, r̈_d and ψ_d of the scenario, exact derivatives).  Before t = 0 (pre-roll) the
   pilot holds the reference's start point: r_d(0), zero velocity and acceleration, ψ_d(0).
5. The scenario's timed events go out as PARAM_SET to (sys, 191) — the safety companion — at the
   first tick with t ≥ event.t, *before* that tick's setpoint (so in lockstep a companion applies
   them to the very command that answers the tick); re-sent ``PARAM_TRIES`` times ``RETRY_S`` wall s
   apart until a PARAM_VALUE with that id echoes back.  Nobody answering (no companion) is one warning.
6. Done at the first tick with t ≥ duration: exit status 0 with a one-line summary.  Failures
   (no autopilot, telemetry silent for ``telemetry_timeout`` wall s, arming, mode or takeoff refused) set
   :attr:`Pilot.failed` and exit status 1.
7. The verdict: exit status ``EXIT_UNSAFE`` (3) instead when the flight left the scenario's safe set on the
   telemetry fly received (:class:`TelemetryJudge`: the project's judge on every LOCAL_POSITION_NED sample
   from t = 0), or the vehicle hit the ground while it should have been flying (LOCAL_POSITION_NED z ≥ 0
   after it was airborne while the reference is in the air, a STATUSTEXT saying so, a disarm in flight).
   A verdict is not a failure: the flight goes on to its end, and the summary says the worst excess per
   barrier.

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
import re
import sys
import time
from array import array
from collections import deque
from dataclasses import dataclass

from mavlink_msgs.attitude import euler_to_quat, euler_to_rotmat, rotmat_to_quat, wrap_pi
from mavlink_msgs.dialect import (ARDUCOPTER_MODE_GUIDED, COMP_ONBOARD_COMPUTER, PX4_MAIN_MODE_OFFBOARD,
                                  mavlink)
from mavlink_msgs.link import wait_any
from mavlink_msgs.messages import RATES_IGNORE, AttitudeTarget, heartbeat, nonfinite_fields, param_id
from mavlink_msgs.position_target import (ACCEL_IGNORE, BODY_NED, LOCAL_NED, POSITION_IGNORE, YAW_IGNORE,
                                          YAW_RATE_IGNORE, PositionTarget)
from mavlink_msgs.profile import Profile
from mavlink_msgs.scenario import Scenario

from ..law.nominal import attitude_for, cascade_acceleration, cascade_thrust_tilt, nominal_command
from ..law.thrust import thrust_command
from ..law.state import Model, VehicleState
from .metrics import BarrierFigures, barrier_figures

SYSTEM_ID, COMPONENT_ID = 245, 190        # MAVSDK's ids on the wire (peers.md)
SETPOINT_KINDS = ("rates", "attitude", "velocity", "position", "body-velocity")   # --setpoint (Pilot._setpoint_msg)
POSITION_TARGET_FULL = YAW_RATE_IGNORE                         # position, velocity, acceleration and yaw
VELOCITY_YAW = POSITION_IGNORE | ACCEL_IGNORE | YAW_RATE_IGNORE  # MAVSDK set_velocity_ned
VELOCITY_YAW_RATE = POSITION_IGNORE | ACCEL_IGNORE | YAW_IGNORE  # MAVSDK set_velocity_body
AUTOPILOT_COMPONENT = 1
HEARTBEAT_S = 1.0                          # wall
ARM_TRIES = 4                              # MAVSDK: 4 sends 0.5 s apart
RETRY_S = 0.5                              # wall
PARAM_TRIES = 3
MODE_CONFIRM_S = 3.0                       # wall: a HEARTBEAT must show the mode within this
PRESTREAM_S = 1.0                          # vehicle s of setpoint stream before DO_SET_MODE
PROGRESS_S = 2.0                           # vehicle s between progress lines
MODE_RETRY_S = 30.0                        # wall s of GUIDED retries while ArduCopter refuses it (no position yet)
READY_GRACE_S = 5.0                        # wall s after ArduPilot's first HEARTBEAT without "ArduPilot Ready"
                                           # before a STANDBY/ACTIVE HEARTBEAT counts as ready (SITL boots in 1–3 s)
MODE_TRIES = 3                             # DO_SET_MODE re-sends when a HEARTBEAT shows the mode was reset
TAKEOFF_TRIES = 5                          # NAV_TAKEOFF sends in all ...
TAKEOFF_RETRY_S = 2.0                      # ... this many wall s apart: a refusal is final within ~10 s
TEXTS_KEPT = 5                             # the vehicle's last STATUSTEXTs, quoted when it refuses something

SAFE_TOLERANCE = 0.05                      # m, m/s or rad beyond a barrier's set on telemetry (see TelemetryJudge)
NOISE_SIGMAS = 6.0                         # × the telemetry's declared 1-σ noise, added to the tolerance
EXIT_UNSAFE = 3                            # exit status: the flight left the safe set (or hit the ground)

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
ARMED_FLAG = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
CUSTOM_FLAG = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED

# Phases, in order.
DISCOVER, ARMING, PRESTREAM, MODE, CONFIRM, FLYING, DONE, FAILED = (
    "discover", "arming", "prestream", "mode", "confirm", "flying", "done", "failed")
# ArduPilot only (ArduCopter GUIDED, peers.md): thrust must be throttle, and attitude targets are
# honoured only when flying, after a NAV_TAKEOFF; a setpoint during the takeoff would abort it.
AP_READY, AP_OPTIONS, AP_MODE, AP_MODE_CONFIRM, AP_ARM, AP_ARMED, AP_TAKEOFF, AP_CLIMB = (
    "ap_ready", "guid_options", "ap_mode", "ap_mode_confirm", "ap_arm", "ap_armed", "takeoff", "climb")
GUID_THROTTLE_BIT = 8                      # GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET.thrust is throttle
AIRBORNE_Z = -0.3                          # m (NED): below this the vehicle is taken as flying
TAKEOFF_REACHED = 0.9                      # share of the takeoff altitude that counts as reached
UNPAIRED_MAX_AGE_MS = 100                  # a LOCAL_POSITION_NED older than this pairs with no ATTITUDE
READY_STATES = (mavlink.MAV_STATE_STANDBY, mavlink.MAV_STATE_ACTIVE)
# What ArduPilot (crash check: "Crash: Disarming"), its SITL and PX4 ("free fall") say when a vehicle came down.
CRASH_TEXT = re.compile(r"crash|hit ground|free ?fall", re.IGNORECASE)


def enum_name(enum: str, value: int) -> str:
    e = mavlink.enums.get(enum, {}).get(value)
    return e.name if e is not None else f"{enum} {value}"


def result_name(result: int) -> str:
    return enum_name("MAV_RESULT", result).removeprefix("MAV_RESULT_")


def copter_mode_name(custom_mode: int) -> str:
    return enum_name("COPTER_MODE", custom_mode).removeprefix("COPTER_MODE_")


def says_ardupilot_ready(text: str) -> bool:
    """"ArduPilot Ready", whatever the case, spacing, punctuation or prefix ("APM: ArduPilot Ready")."""
    return "ardupilotready" in re.sub(r"[^a-z]", "", text.lower())


# The telemetry noise that widens each barrier's tolerance (profile [noise] channels of its states), and its unit.
_KIND_NOISE = {"altitude_position": ("position",), "altitude_velocity": ("velocity",),
               "altitude_combined": ("position", "velocity"), "lateral_position": ("position",),
               "lateral_velocity": ("velocity",), "tilt": ("attitude",)}
_KIND_UNIT = {"altitude_position": "m", "altitude_velocity": "m/s", "altitude_combined": "m|m/s",
              "lateral_position": "m", "lateral_velocity": "m/s", "tilt": "rad"}
_COLUMNS = ("t", "x", "y", "z", "vx", "vy", "vz", "qw", "qx", "qy", "qz")   # metrics.TRUTH_HEADER's names


class TelemetryJudge:
    """Did the flight stay inside the scenario's safe set, on the telemetry fly received?

    The project's judge (:func:`~companion.tools.metrics.barrier_figures`: the signed Euclidean distance to each
    enabled barrier's set after the state entered it, the limits replayed from the scenario's events with
    ``BarrierSet.set_param``) on every LOCAL_POSITION_NED sample from scenario t = 0 to the end, the newest ATTITUDE
    giving the tilt.  Telemetry is not the truth: a barrier counts as left when its excess is beyond ``tolerance``
    plus ``NOISE_SIGMAS`` × the 1-σ noise the scenario declares for those channels (profile ``[noise]`` × the
    scenario's ``noise``; largest over the barrier's states, which bounds the noise along any direction).  Why:
    through the companion, the paper profile's noisy telemetry (σ 2 cm, 5 cm/s) of a vehicle held inside its sets
    read up to 0.074 m and 0.19 m/s outside them (≈ 3.8 σ; unified and lateral-velocity, 7,500 samples each)."""

    def __init__(self, scn: Scenario, profile: Profile, tolerance: float = SAFE_TOLERANCE):
        self.scn, self.profile = scn, profile
        self.kinds = [b.kind for b in scn.barriers if b.enabled]
        sigma = profile.noise.scaled(scn.noise)
        self.tolerance = {k: tolerance + NOISE_SIGMAS * max(getattr(sigma, c) for c in _KIND_NOISE[k])
                          for k in self.kinds}
        self.cols = {c: array("d") for c in _COLUMNS}
        self._figures: list[BarrierFigures] | None = None

    def add(self, t: float, lpn, att) -> None:
        """One LOCAL_POSITION_NED sample at scenario time t with the newest ATTITUDE (a repeated stamp: once)."""
        if not self.kinds or (self.cols["t"] and t <= self.cols["t"][-1]):
            return
        row = (t, lpn.x, lpn.y, lpn.z, lpn.vx, lpn.vy, lpn.vz, *euler_to_quat(att.roll, att.pitch, att.yaw))
        for c, v in zip(_COLUMNS, row):
            self.cols[c].append(v)
        self._figures = None

    @property
    def samples(self) -> int:
        return len(self.cols["t"])

    def figures(self) -> list[BarrierFigures]:
        if self._figures is None:
            self._figures = barrier_figures(self.scn, self.profile, self.cols) if self.samples else []
        return self._figures

    def left(self) -> list[BarrierFigures]:
        """The barriers whose set the telemetry left by more than their tolerance."""
        return [f for f in self.figures() if f.excess > self.tolerance[f.kind]]

    def describe(self, f: BarrierFigures) -> str:
        return (f"{f.kind} by {f.excess:.3f} {_KIND_UNIT[f.kind]} (tolerance {self.tolerance[f.kind]:.3f}) "
                f"at t={f.worst_t:.2f} s")

    def summary(self) -> str:
        """The worst excess per barrier: '<kind> ±x.xxx unit (tol y.yyy)', 'LEFT' where beyond the tolerance."""
        if not self.kinds:
            return "no barriers"
        figs = self.figures()
        if not figs:
            return "no telemetry judged"
        return ", ".join(self._one(f) for f in figs)

    def _one(self, f: BarrierFigures) -> str:
        if not f.rows_after_entry:
            return f"{f.kind} never entered"          # started outside and stayed there: nothing after entry
        left = " LEFT" if f.excess > self.tolerance[f.kind] else ""
        return f"{f.kind} {f.excess:+.3f} {_KIND_UNIT[f.kind]} (tol {self.tolerance[f.kind]:.3f}){left}"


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
                 clock: str = "offboard", arm_timeout: float = 0.0, safe_tolerance: float = SAFE_TOLERANCE,
                 ready_grace: float = READY_GRACE_S, setpoint: str = "rates"):
        if setpoint not in SETPOINT_KINDS:
            raise ValueError(f"setpoint must be one of {', '.join(SETPOINT_KINDS)}, got {setpoint!r}")
        self.setpoint = setpoint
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
        self.system_status: int | None = None
        self._found_at = now
        self.ardupilot_ready = False      # the STATUSTEXT "ArduPilot Ready" was received
        self.ready_grace = ready_grace
        self.vehicle_texts: deque[str] = deque(maxlen=TEXTS_KEPT)
        self._chunks: dict[int, str] = {}  # STATUSTEXT id → the chunks so far (MAVLink 2 long texts)
        self._prev_text = ""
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
        self._confirm_deadline_ms: float | None = None
        self._confirmed = False
        self._mode_resets = 0             # ArduPilot: DO_SET_MODE re-sent because a HEARTBEAT showed another mode
        self._takeoff_cmd: _Command | None = None
        self._takeoff_first = 0.0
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
        # The verdict: the safe set on telemetry, and whether the vehicle came down while it should fly.
        self.judge = TelemetryJudge(scenario, profile, safe_tolerance)
        self.crashes: list[str] = []     # one line per kind of evidence (ground, STATUSTEXT, disarm)
        self._crash_kinds: set[str] = set()
        self._airborne = False            # seen above AIRBORNE_Z while armed

    # -- status ------------------------------------------------------------------------------
    @property
    def finished(self) -> bool:
        return self.phase in (DONE, FAILED)

    @property
    def unsafe(self) -> list[str]:
        """Why the flight counts as having left the safe set (empty: it did not)."""
        return self.crashes + [f"left the safe set on telemetry: {self.judge.describe(f)}" for f in self.judge.left()]

    @property
    def exit_code(self) -> int:
        if self.unsafe:
            return EXIT_UNSAFE            # whether or not the flight also failed: the safety verdict first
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

    def _said(self) -> str:
        """The vehicle's last STATUSTEXTs, for a refusal's message."""
        return "; the vehicle said: " + " | ".join(self.vehicle_texts) if self.vehicle_texts else \
            "; the vehicle said nothing (STATUSTEXT)"

    def _crash(self, kind: str, text: str) -> None:
        if kind not in self._crash_kinds:
            self._crash_kinds.add(kind)
            self.crashes.append(text)
            self._note("warn", text)

    def summary(self) -> str:
        params = f", params echoed {sum(p.echoed for p in self.params)}/{len(self.params)}" if self.params else ""
        arm = result_name(self.arm_result) if self.arm_result is not None else "-"
        mode = result_name(self.mode_result) if self.mode_result is not None else "-"
        t0 = f"{self.t0_ms / 1000:.3f} s" if self.t0_ms is not None else "-"
        status = "done" if self.phase == DONE else f"FAILED ({self.failed})" if self.failed else self.phase
        return (f"fly: {self.scn.name} {status}: t={self.t:.2f}/{self.duration:g} s (t=0 at vehicle {t0}), "
                f"ticks answered {self.ticks_answered}, commands sent {self.commands_sent} "
                f"(re-sent {self.resent}), COMMAND_ACKs {self.acks} (arm {arm}, mode {mode}){params}, "
                f"max |r-r_d| {self.max_error:.3f} m, last {self.last_error:.3f} m; "
                f"safe set on telemetry ({self.judge.samples} samples): {self.judge.summary()}"
                + "".join(f"; {c}" for c in self.crashes))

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
            elif t == "STATUSTEXT":
                self._statustext(msg)
        elif t == "PARAM_VALUE" and src == (self.target_system, COMP_ONBOARD_COMPUTER):
            pid = param_id(msg)
            for p in self.params:
                if p.name == pid:
                    p.echoed = True
        elif t == "COMMAND_ACK" and src[0] == self.target_system:
            self._ack(msg)          # an ACK relayed by another component (a router) still counts

    def _heartbeat(self, msg, now: float) -> None:
        self.heartbeats += 1
        if self._airborne and self.base_mode & ARMED_FLAG and not msg.base_mode & ARMED_FLAG:
            self._crash("disarm", "the vehicle disarmed in flight (HEARTBEAT)")
        self.autopilot = msg.autopilot
        self.base_mode = msg.base_mode
        self.custom_mode = msg.custom_mode
        self.system_status = msg.system_status
        if self.phase == DISCOVER:
            self.phase = ARMING
            self._last_tick_wall = now
            self._found_at = now
            self._note("info", f"found {enum_name('MAV_AUTOPILOT', msg.autopilot).removeprefix('MAV_AUTOPILOT_')} "
                       f"autopilot, system {self.target_system} component 1 "
                       f"({'armed' if self.base_mode & ARMED_FLAG else 'disarmed'}, custom_mode {msg.custom_mode})")
        elif self.phase == CONFIRM and self.heartbeats > self._confirm_after and self.mode_shown:
            self._confirmed = True
            self.phase = FLYING
            self._note("info", f"{self.mode_name} confirmed by HEARTBEAT (custom_mode {self.custom_mode})")

    def _statustext(self, msg) -> None:
        text = msg.text.decode("utf-8", "replace") if isinstance(msg.text, bytes) else msg.text
        text = text.rstrip("\x00")
        chunk_id = getattr(msg, "id", 0)
        if chunk_id:                 # MAVLink 2: 50-character chunks with one id; a shorter one ends the text
            text = self._chunks.pop(chunk_id, "") + text
            if len(msg.text) >= 50:
                self._chunks[chunk_id] = text
                while len(self._chunks) > 8:          # never finished: forget the oldest
                    self._chunks.pop(next(iter(self._chunks)))
                return
        self.vehicle_texts.append(text)
        self._note("info", f"vehicle: {text}")
        # The previous text too: a sender without chunk ids may split "ArduPilot Ready" across two messages.
        if not self.ardupilot_ready and says_ardupilot_ready(self._prev_text[-20:] + text):
            self.ardupilot_ready = True
        self._prev_text = text
        if self._airborne and CRASH_TEXT.search(text):
            self._crash("text", f"the vehicle came down: it said {text!r}")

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
        if kind == "LOCAL_POSITION_NED":
            self._judge(ms, msg)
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

    def _judge(self, ms: int, lpn) -> None:
        """Every LOCAL_POSITION_NED sample: the ground check, and the safe set from t = 0 to the end."""
        t = (ms - self.t0_ms) / 1000.0 if self.t0_ms is not None else None
        if self.armed and lpn.z < AIRBORNE_Z:
            self._airborne = True
        elif self._airborne and lpn.z >= 0.0:
            z_d = self.scn.reference.position(max(t, 0.0) if t is not None else 0.0)[2]
            if z_d < AIRBORNE_Z:     # the reference is in the air: it should be flying
                when = f"t={t:.2f} s" if t is not None else f"vehicle time {ms / 1000:.2f} s"
                self._crash("ground", f"the vehicle hit the ground: LOCAL_POSITION_NED z {lpn.z:+.2f} m at {when}, "
                            f"the reference at {-z_d:.1f} m")
        if t is not None and 0.0 <= t <= self.duration and self._att is not None:
            self.judge.add(t, lpn, self._att[1])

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
                self._start_confirm(now)
            else:
                self._fail(f"{self.mode_name} refused: DO_SET_MODE COMMAND_ACK {result_name(res)}" if res >= 0
                           else f"{self.mode_name}: no COMMAND_ACK for DO_SET_MODE after {ARM_TRIES} tries")
        elif self.phase == CONFIRM and self._confirm_expired(now):
            self._fail(f"DO_SET_MODE was ACCEPTED but no HEARTBEAT within {MODE_CONFIRM_S:g} s showed "
                       f"{self.mode_name} (last base_mode {self.base_mode}, custom_mode {self.custom_mode})")

    def _start_confirm(self, now: float) -> None:
        """From now on a HEARTBEAT must show what was asked, within MODE_CONFIRM_S wall s ..."""
        self._confirm_after = self.heartbeats
        self._confirm_deadline = now + MODE_CONFIRM_S
        # ... and as much vehicle time: a lockstep plant on a busy machine runs slower than the wall
        # clock, and its HEARTBEATs come per vehicle second.  (No telemetry yet: the wall clock alone.)
        ms = self._newest_ms()
        self._confirm_deadline_ms = None if ms is None else ms + MODE_CONFIRM_S * 1000

    def _confirm_expired(self, now: float) -> bool:
        ms = self._newest_ms()
        return now >= self._confirm_deadline and (self._confirm_deadline_ms is None or ms >= self._confirm_deadline_ms)

    def _newest_ms(self) -> int | None:
        """The vehicle's newest time_boot_ms, from either telemetry stream (None before any)."""
        stamps = [x[0] for x in (self._att, self._lpn) if x is not None]
        return max(stamps) if stamps else None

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
        """Ready → GUID_OPTIONS bit 3 (checked, set if missing) → GUIDED, confirmed → arm → still GUIDED →
        NAV_TAKEOFF (bounded) → climb → fly.  Measured beside ArduCopter V4.8.0-dev SITL: "ArduPilot Ready"
        resets the mode to STABILIZE, so a GUIDED switch made before it is lost (peers.md)."""
        if self.phase == ARMING:                     # entered from DISCOVER
            self.phase = AP_READY
        if self.phase == AP_READY:
            if not self._ardupilot_ready(now):
                return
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
            if res != ACCEPTED and now < self._start + max(self.arm_timeout, MODE_RETRY_S):
                # "Mode change to Guided failed: requires position" until ArduCopter's EKF has one (measured
                # beside SITL ×1/×2 after a mode reset at boot): keep asking, once a second, within the budget.
                self._command("mode", mavlink.MAV_CMD_DO_SET_MODE, float(CUSTOM_FLAG), float(ARDUCOPTER_MODE_GUIDED))
                self._cmd.next_at = now + 1.0
                self._cmd.tries = 1
                return
            if res != ACCEPTED:
                self._fail((f"GUIDED refused: DO_SET_MODE COMMAND_ACK {result_name(res)}" if res >= 0
                            else f"GUIDED: no COMMAND_ACK for DO_SET_MODE after {ARM_TRIES} tries") + self._said())
                return
            self._start_confirm(now)
            self.phase = AP_MODE_CONFIRM
        if self.phase == AP_MODE_CONFIRM:
            if self.heartbeats <= self._confirm_after or not self.mode_shown:
                if self._confirm_expired(now) and now < self._start + max(self.arm_timeout, MODE_RETRY_S):
                    # Measured beside ArduCopter SITL ×2: GUIDED ACKed and shown in the same batch as the ACK
                    # (so not counted), then reset to STABILIZE 0.08 s later: ask again.
                    self._note("info", f"GUIDED not shown within {MODE_CONFIRM_S:g} s (custom_mode {self.custom_mode}: "
                               f"{copter_mode_name(self.custom_mode)}): GUIDED again")
                    self.phase = AP_MODE
                    return
                if self._confirm_expired(now):
                    self._fail(f"DO_SET_MODE GUIDED was ACCEPTED but no HEARTBEAT within {MODE_CONFIRM_S:g} s showed "
                               f"it (last custom_mode {self.custom_mode}: {copter_mode_name(self.custom_mode)})"
                               + self._said())
                return
            self._note("info", f"GUIDED confirmed by HEARTBEAT (custom_mode {self.custom_mode})")
            if not self.base_mode & ARMED_FLAG:
                self.phase = AP_ARM
            elif self._to_takeoff():                 # re-set after arming: armed already
                return
        if self.phase == AP_ARM:
            if self.heartbeats > self._confirm_after and not self.mode_shown and not self.base_mode & ARMED_FLAG:
                # The mode went back (measured: ArduCopter ×1/×2 resets GUIDED to STABILIZE ~0.2 s after
                # "ArduPilot Ready"; armed in STABILIZE, GUIDED is then refused for want of a position).
                self._note("info", f"mode reset to {copter_mode_name(self.custom_mode)} before arming: GUIDED again")
                self._cmd = None
                self.phase = AP_MODE
                return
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
                self._fail((f"arming refused: COMMAND_ACK {result_name(res)}" if res >= 0 else
                            f"arming: no COMMAND_ACK after {ARM_TRIES} tries") + self._said())
                return
            self._start_confirm(now)
            self.phase = AP_ARMED
        if self.phase == AP_ARMED:
            # A HEARTBEAT after arming must still show GUIDED: a reset (a late "ArduPilot Ready", a mode
            # switch by someone else) would leave it armed in STABILIZE, where NAV_TAKEOFF is refused.
            if self.heartbeats <= self._confirm_after:
                if self._confirm_expired(now):
                    self._fail(f"armed, but no HEARTBEAT came within {MODE_CONFIRM_S:g} s to show the mode")
                return
            if not self.mode_shown:
                self._mode_reset("after arming", now, out)
                return
            self._note("info", "armed in GUIDED (HEARTBEAT)")
            if self._to_takeoff():
                return
        if self.phase == AP_TAKEOFF:
            self._takeoff(now, out)
        if self.phase == AP_CLIMB and self._lpn is not None and \
                -self._lpn[1].z >= TAKEOFF_REACHED * self._takeoff_alt:
            self._note("info", f"takeoff reached {-self._lpn[1].z:.1f} m")
            self._fly_now()

    def _ardupilot_ready(self, now: float) -> bool:
        """"ArduPilot Ready" received, or missed: a STANDBY/ACTIVE HEARTBEAT ``ready_grace`` s after the first."""
        if self.ardupilot_ready:
            self._note("info", "ready ('ArduPilot Ready')")
            return True
        waited = now - self._found_at
        state = enum_name("MAV_STATE", self.system_status).removeprefix("MAV_STATE_")
        if waited >= self.ready_grace and self.system_status in READY_STATES:
            self._note("info", f"no 'ArduPilot Ready' within {self.ready_grace:g} s of the first HEARTBEAT, which says "
                       f"{state}: taken as ready (booted before fly started?); the mode is confirmed again after arming")
            return True
        if waited >= self.ready_grace + self.connect_timeout:
            self._fail(f"ArduPilot not ready after {waited:.0f} s: no 'ArduPilot Ready' STATUSTEXT, HEARTBEAT "
                       f"system_status {state}" + self._said())
        return False

    def _mode_reset(self, when: str, now: float, out: list) -> None:
        """A HEARTBEAT shows another mode than GUIDED: DO_SET_MODE again, at most MODE_TRIES times."""
        name = copter_mode_name(self.custom_mode)
        if self._mode_resets >= MODE_TRIES:
            self._fail(f"the mode is {name} {when}, not GUIDED, after {MODE_TRIES} DO_SET_MODE GUIDED re-sends"
                       + self._said())
            return
        self._mode_resets += 1
        self._note("warn", f"HEARTBEAT {when} shows {name}, not GUIDED: DO_SET_MODE GUIDED again "
                   f"({self._mode_resets}/{MODE_TRIES})")
        self._cmd = None
        self.phase = AP_MODE
        self._sequence_ardupilot(now, out)

    def _to_takeoff(self) -> bool:
        """Armed in GUIDED: take off, or fly at once when already airborne (True: flying now)."""
        z = self._lpn[1].z if self._lpn is not None else 0.0
        self._takeoff_alt = max(1.0, -self.scn.reference.position(0.0)[2])
        if z < AIRBORNE_Z:
            self._note("info", f"already flying at {-z:.1f} m: no takeoff")
            self._fly_now()
            return True
        self.phase = AP_TAKEOFF
        return False

    def _takeoff(self, now: float, out: list) -> None:
        """NAV_TAKEOFF: at most TAKEOFF_TRIES sends, TAKEOFF_RETRY_S apart, whatever the answer (ArduCopter
        answers FAILED at once to a takeoff it cannot start; an unbounded retry sent 8,792 in one SITL run)."""
        if self._takeoff_cmd is None:
            self._takeoff_cmd = _Command("takeoff", mavlink.MAV_CMD_NAV_TAKEOFF, (0.0,) * 6 + (self._takeoff_alt,))
            self._takeoff_first = now
        c = self._cmd = self._takeoff_cmd
        if c.result == ACCEPTED:
            self._cmd = None
            self._note("info", f"taking off to {self._takeoff_alt:.1f} m")
            self.phase = AP_CLIMB
            return
        if c.tries:
            if c.tries >= TAKEOFF_TRIES and (c.result is not None or now >= c.next_at):
                last = f"last COMMAND_ACK {result_name(c.result)}" if c.result is not None else "no COMMAND_ACK"
                self._fail(f"NAV_TAKEOFF refused: {c.tries} sends over {now - self._takeoff_first:.1f} s, {last}"
                           + self._said())
                return
            if now < c.next_at:
                return                               # its ACK, or the time for the next send, is still to come
            # What a takeoff needs, again if the vehicle lost it (each bounded by its own tries).
            if not self.base_mode & ARMED_FLAG:
                self._cmd = None
                self.phase = AP_ARM                  # e.g. disarmed by its idle timeout
                return
            if not self.mode_shown:
                self._mode_reset("before NAV_TAKEOFF", now, out)
                return
            self._note("info", f"NAV_TAKEOFF {result_name(c.result) if c.result is not None else 'not answered'}: "
                       f"again ({c.tries + 1}/{TAKEOFF_TRIES})")
        c.result = None
        self._send_command(now, out)
        c.next_at = now + TAKEOFF_RETRY_S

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
        sp = self._setpoint_msg(s, r_d, v_d, a_d, yaw_d, ms)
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


    def _setpoint_msg(self, s, r_d, v_d, a_d, yaw_d, ms: int):
        """The tick's setpoint of the kind ``--setpoint`` asks for, all from the same nominal cascade (paper §III-B):

        * rates: its thrust and body rates (SET_ATTITUDE_TARGET type_mask 128);
        * attitude: its thrust and the attitude it steers to (R13, R23 of eq:pq_cmd's target and ψ_d) as a
          quaternion, rates ignored (type_mask 7: MAVSDK's set_attitude);
        * position: the reference itself, position + velocity + acceleration + yaw in LOCAL_NED (MAVROS setpoint_raw);
        * velocity: v_d + (Kp/Kd)(r_d − r) and yaw in LOCAL_NED (MAVSDK's set_velocity_ned), the velocity for which
          the cascade's Kd(v − ṙ) is its PD;
        * body-velocity: that velocity turned into the heading frame and a yaw rate, BODY_NED (set_velocity_body)."""
        c = self.profile.control
        kind = self.setpoint
        if kind in ("rates", "attitude"):
            cmd = nominal_command(s, r_d, v_d, a_d, yaw_d, c, self.model, self.profile.actuator.thrust_max)
            # ArduCopter boosts thrust by 1/cos(tilt) (ATC_ANGLE_BOOST, its default): send F·R33's worth.
            thrust = thrust_command(cmd.F, s.R[2][2], self.profile, angle_boost=not self.px4)
            if kind == "rates":
                return AttitudeTarget.rates_thrust(cmd.p, cmd.q, cmd.r, thrust, time_boot_ms=ms,
                                                   target_system=self.target_system,
                                                   target_component=AUTOPILOT_COMPONENT).to_msg()
            acc = cascade_acceleration(s, r_d, v_d, a_d, c)
            _F, R13, R23 = cascade_thrust_tilt(s, acc, c, self.model, self.profile.actuator.thrust_max)
            q = rotmat_to_quat(attitude_for(R13, R23, yaw_d))
            return AttitudeTarget(ms, RATES_IGNORE, q, (0.0, 0.0, 0.0), thrust, self.target_system,
                                  AUTOPILOT_COMPONENT).to_msg()
        zero = (0.0, 0.0, 0.0)
        if kind == "position":
            return PositionTarget(ms, LOCAL_NED, POSITION_TARGET_FULL, r_d, v_d, a_d, yaw_d, 0.0, self.target_system,
                                  AUTOPILOT_COMPONENT).to_msg()
        vel = tuple(v_d[i] + c.kp[i] / c.kd[i] * (r_d[i] - s.pos[i]) for i in range(3))
        if kind == "velocity":
            return PositionTarget(ms, LOCAL_NED, VELOCITY_YAW, zero, vel, zero, yaw_d, 0.0, self.target_system,
                                  AUTOPILOT_COMPONENT).to_msg()
        yaw = math.atan2(s.R[1][0], s.R[0][0])
        cy, sy = math.cos(yaw), math.sin(yaw)
        body = (cy * vel[0] + sy * vel[1], -sy * vel[0] + cy * vel[1], vel[2])
        return PositionTarget(ms, BODY_NED, VELOCITY_YAW_RATE, zero, body, zero, 0.0, c.yaw_p * wrap_pi(yaw_d - yaw),
                              self.target_system, AUTOPILOT_COMPONENT).to_msg()


def drive(pilot: Pilot, link, flush, operator=None) -> bool:
    """Feed ``pilot`` (a :class:`Pilot`, or one built on it) what ``link`` receives and send what it
    returns, until it finishes; ``flush()`` after each turn.  False if interrupted (Ctrl-C).
    ``operator``: a second link, the operator's (a GCS link of the companion): the scenario's barrier
    parameter events go there, since the companion takes QS_* writes from the operator only."""
    links = [link] if operator is None else [link, operator]
    try:
        while not pilot.finished:
            now = time.monotonic()
            for lk in links:
                for rx in lk.recv():
                    pilot.handle(rx.msg, now)
            for m in pilot.poll(time.monotonic()):
                to_companion = m.get_type() == "PARAM_SET" and m.target_component == COMP_ONBOARD_COMPUTER
                (operator if operator is not None and to_companion else link).send(m)
            flush()
            if not pilot.finished:
                wait_any(links, 0.05)
    except KeyboardInterrupt:
        flush()
        return False
    flush()
    return True


def fly(pilot: Pilot, link, *, out=sys.stdout, err=sys.stderr, quiet: bool = False, operator=None) -> int:
    """Run ``pilot`` over ``link`` (and ``operator``, see :func:`drive`; both owned by the caller) until it
    finishes; the exit status."""
    def flush():
        for kind, text in pilot.pop_notes():
            if kind == "warn":
                print(f"fly: warning: {text}", file=err, flush=True)
            elif not quiet:
                print(text if kind == "progress" else f"fly: {text}", file=err, flush=True)
    if not drive(pilot, link, flush, operator):
        print(f"\nfly: interrupted\n{pilot.summary()}", file=err, flush=True)
        return 130
    if pilot.failed:
        print(f"fly: error: {pilot.failed}", file=err, flush=True)
    for why in pilot.unsafe:
        print(f"fly: UNSAFE: {why}", file=err, flush=True)
    print(pilot.summary(), file=out, flush=True)
    return pilot.exit_code
