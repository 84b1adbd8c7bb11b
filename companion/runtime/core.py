"""The companion's decision logic, sans I/O (design.md §7; h11's shape).

:class:`CompanionCore` is fed decoded MAVLink messages — with their raw bytes, which side they
came from and a monotonic wall time — and returns what to send where.  It owns no socket, no
thread and no clock: :mod:`companion.runtime.process` is the thin UDP shell around it, and tests drive it
directly.  What it does (issue 4):

* **Routing** like mavlink-router: vehicle → every ground endpoint, ground → vehicle, raw bytes
  unchanged (ids kept), except nominal SET_ATTITUDE_TARGET, which is *replaced* by the safe one.
  Setpoints that would bypass the barriers (SET_POSITION_TARGET_*, SET_ACTUATOR_CONTROL_TARGET,
  MANUAL_CONTROL, RC_CHANNELS_OVERRIDE) are refused unless configured through.
* **Its own component** (vehicle's sysid, component 191): HEARTBEAT as ONBOARD_CONTROLLER,
  STATUSTEXT on intervention start/stop, infeasibility and failsafes, NAMED_VALUE_FLOAT with each
  active barrier's h, and the parameter protocol for every barrier setting.
* **Estimation**: ATTITUDE + LOCAL_POSITION_NED → Kalman filter (commands sent = known input).
* **The safety loop at telemetry rate** (design §5): each telemetry tick is answered with one safe
  command from the newest nominal, certified on the estimate predicted to the vehicle time the
  command will act at (runtime/clock.py); a nominal is answered at once only if its tick has no
  answer yet (at most one command per tick).  The shell asks for one decision per wake-up
  (``defer``, ``decide``), after every link is drained.  In lockstep
  (``lockstep_wait`` > 0) a tick is answered once, by the nominal stamped for it, or after the
  wait from the held nominal, so that the loop stays deterministic.
* **Failsafes**: nominal silent for ``QS_CMD_TMO`` s of vehicle time → a braking hold through the
  barriers; telemetry silent for ``QS_TLM_TMO`` s of wall time → an open-loop level attitude at
  hover thrust (nothing better can be done blind).  Both report and resume by themselves.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from mavlink_msgs.attitude import euler_to_quat
from mavlink_msgs.dialect import COMP_AUTOPILOT, COMP_ONBOARD_COMPUTER, mavlink
from mavlink_msgs.messages import (RATES_IGNORE, AttitudeTarget, heartbeat, param_id, param_value,
                                   statustext)
from mavlink_msgs.profile import Profile

from ..law.config import BarrierSet, KIND_CODES
from ..law.estimator import StateEstimator
from ..law.nominal import RateCommand, nominal_command
from ..law.safety_filter import EST_K_DEFAULT, FilterRecord, SafetyFilter, certify, estimation_margins
from ..law.state import Model, VehicleState
from ..law.thrust import thrust_command, thrust_force
from .clock import VehicleClock

VEHICLE, GROUND = "vehicle", "ground"
BYPASS_SETPOINTS = ("SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT",
                    "SET_ACTUATOR_CONTROL_TARGET", "MANUAL_CONTROL", "RC_CHANNELS_OVERRIDE")
PARAM_MSGS = ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET")
NAMED_VALUE_PERIOD = 0.25    # s: barrier h at 4 Hz ("a few Hz")
HEARTBEAT_PERIOD = 1.0
INTERVENE_QUIET = 0.5        # s without intervening before "stopped intervening" is said
STATUSTEXT_MIN_GAP = 1.0     # s between repeats of one kind of complaint
HOLD_LATCH_SPEED = 0.3       # m/s: below it the braking hold latches its hold point
ARDUPILOT_STREAM_HZ = 100.0  # ATTITUDE and LOCAL_POSITION_NED rate asked of an ArduPilot vehicle
SIM_STATE_HZ = 50.0          # a SITL's SIM_STATE (the simulator's truth) for the tlog
# If the companion dies, the vehicle must brake, not coast on its last command: at start-up the companion
# sets the autopilot's own offboard-loss failsafe (PX4 COM_OF_LOSS_T then COM_OBL_RC_ACT 5 = Hold, which
# brakes and holds position without an RC link; ArduPilot GUID_TIMEOUT, after which ArduCopter levels and
# holds altitude but, with no parameter to change that, not position) and says what it set.
VEHICLE_LOSS_S = 0.2          # s: short, since until then the vehicle flies on the last rates (a spin)
PX4_HOLD = 5
FAILSAFE_RETRY = 1.0         # s between PARAM_SETs until the vehicle's PARAM_VALUE confirms
FAILSAFE_TRIES = 10
# Telemetry rate (design.md §5): the loop's promise needs ticks.  Someone else on the link can lower the
# streams (MAVProxy re-requests every stream at 4 Hz every 15 s: measured, the hover then crashed).  Below
# RATE_LOW_SHARE of the best rate seen the companion asks the vehicle again (SET_MESSAGE_INTERVAL) and says
# so; below RATE_MIN_HZ it stops commanding, so the vehicle's own offboard-loss failsafe (set above) brakes
# and holds, until the rate is back.
PARAM_LIST_GAP = 0.5         # s: PARAM_REQUEST_LISTs closer than this are answered once
RATE_WINDOW = 1.0            # s of wall time the rate is counted over
RATE_LOW_SHARE = 0.5
RATE_MIN_HZ = 20.0
RATE_ASK_PERIOD = 1.0        # s between re-requests while the rate is low
REBOOT_BACKSTEP = 1.0        # s: telemetry this much older than the newest is a vehicle reboot / time reset
# Real time: a command is certified on the estimate predicted to the vehicle time it will act at
# (runtime/clock.py), at most MAX_LEAD past the newest telemetry (beyond that the estimate is too old
# to predict from: the degradation watch's business).
MAX_LEAD = 0.1
# Real time: when a command really starts to act is known to about an autopilot rate-loop cycle (the
# bundled plant's 1 ms physics step; the clock's own error is 0–1 ms, 10th–90th percentile): the
# estimator's input switch time is uncertain by this 1-σ (estimator.act_sigma; 0 in lockstep).
ACT_SIGMA = 5e-4
# Timing it cannot cover: when telemetry arrives late by more than DELAY_HOLD (95th percentile over 1 s of
# each sample's delay beyond the smallest, runtime/clock.py), the estimate is several ticks old and the
# commander's nominal was made on older data still: the companion brakes to a hold through the barriers
# and says so, and resumes once the delay has stayed below DELAY_RESUME for TIMING_RESUME s.
DELAY_HOLD = 0.03
TIMING_RESUME = 2.0
DELAY_RESUME = 0.8 * DELAY_HOLD


def _int_bytes(v: float) -> float:
    """An INT32 parameter as PX4 carries it in PARAM_SET/PARAM_VALUE: its four bytes in the float field."""
    return struct.unpack("<f", struct.pack("<i", int(v)))[0]


def _bytes_int(v: float) -> int:
    return struct.unpack("<i", struct.pack("<f", v))[0]


@dataclass
class Out:
    """Something to send: raw bytes forwarded unchanged, or a message the companion encodes."""
    to: str                  # VEHICLE | GROUND
    raw: bytes | None = None
    msg: object | None = None


@dataclass
class CoreCounters:
    to_vehicle: int = 0          # forwarded unchanged
    to_ground: int = 0
    nominal: int = 0             # nominal setpoints received (replaced, never forwarded)
    safe_sent: int = 0
    refused_bypass: int = 0
    refused_setpoint: int = 0    # invalid or unsupported SET_ATTITUDE_TARGET
    wrong_target: int = 0
    holds: int = 0               # failsafe hold commands sent
    blind_holds: int = 0
    params_set: int = 0
    params_refused: int = 0
    infeasible: int = 0
    intervened: int = 0
    param_lists_ignored: int = 0  # PARAM_REQUEST_LISTs within PARAM_LIST_GAP of the last answered one
    time_resets: int = 0         # the vehicle's clock went back (a reboot): estimator restarted
    timing_holds: int = 0        # episodes of telemetry later than the loop covers (braking hold)


@dataclass
class CoreConfig:
    cmd_timeout: float = 0.5         # s of vehicle time without a nominal → braking hold
    tlm_timeout: float = 0.5         # s of wall time without telemetry → blind level hold
    lockstep_wait: float = 0.0       # s of wall time to wait for a tick's nominal (0: not lockstep)
    allow: tuple[str, ...] = ()      # bypass setpoints let through (names from BYPASS_SETPOINTS)
    est_k: float = EST_K_DEFAULT     # barriers enforced k·σ of the estimate inside their limits (QS_EST_K)
    set_guid_options: bool = False   # ArduPilot: set GUID_OPTIONS bit 3 ourselves instead of only checking it


class CompanionCore:
    def __init__(self, profile: Profile, barriers: BarrierSet, config: CoreConfig | None = None,
                 *, noise_scale: float = 1.0):
        self.profile = profile
        self.barriers = barriers
        self.cfg = config or CoreConfig()
        self.model = Model.from_profile(profile)
        self.filter = SafetyFilter(profile, barriers, nominal_timeout=self.cfg.cmd_timeout)
        self.noise_scale = noise_scale
        self.estimator = self._new_estimator()
        self.clock = VehicleClock()
        # One decision per wake-up (the shell sets defer and calls decide() once it has drained every
        # link): each telemetry sample feeds the estimator, then one certify on the newest estimate with
        # the newest nominal.  Without defer (tests driving the core) each input is answered at once.
        self.defer = False
        self._decision_due = False
        self._tick_gaps: list[float] = []           # vehicle-time gaps between the last ticks
        self._answered_tick: float | None = None   # the telemetry tick the last safe command answered
        self._newest_stamp: float | None = None   # the newest telemetry time_boot_ms (s)
        self.counters = CoreCounters()
        self.system_id = 1                    # learnt from the autopilot's HEARTBEAT
        self.autopilot: int | None = None
        # Vehicle dialect, from the autopilot's HEARTBEAT: "px4" | "ardupilot" | "generic".  ArduCopter
        # reads SET_ATTITUDE_TARGET.thrust as a climb-rate demand unless GUID_OPTIONS bit 3 makes it
        # throttle; the barriers need throttle, so until that is confirmed no setpoint is made safe.
        self.dialect: str | None = None
        self.thrust_ok: bool | None = None     # None: not known yet (ArduPilot: GUID_OPTIONS pending)
        self._next_guid_query = 0.0
        self._failsafe_want: dict[str, tuple[float, int]] = {}   # name -> (value, MAV_PARAM_TYPE) not yet confirmed
        self._next_failsafe = 0.0
        self._failsafe_tries = 0
        self._tick_walls: list[float] = []     # wall times of the ticks in the last RATE_WINDOW
        self._best_rate = 0.0
        self.rate_low: float | None = None     # the low rate measured, while it is low
        self._next_rate_ask = 0.0
        self._last_param_list = -math.inf
        self._rate_since: float | None = None  # wall time the rate has been counted from
        self._angle_boost = True                # ArduPilot's ATC_ANGLE_BOOST, as its PARAM_VALUE said
        self.engaged = False                  # a commander has sent nominals: we command the vehicle
        self.following = False                # the vehicle's HEARTBEAT says it follows our commands
        self._timing_ok_since: float | None = None
        self.hold: str | None = None          # None | "commander" | "timing" | "telemetry"
        self._hold_ref: tuple | None = None   # (position, yaw) held by the braking hold
        self._att_t = self._pos_t = None      # stamps of the newest ATTITUDE / LOCAL_POSITION_NED
        self._unpaired = 0                    # telemetry streams at different stamps: step on ATTITUDE
        self._last_tlm_wall: float | None = None
        self._last_tick_t: float | None = None
        self._pending_tick: float | None = None   # lockstep: tick waiting for its nominal
        self._pending_deadline = 0.0
        self._nominal_stamp = -math.inf       # time_boot_ms/1000 of the newest nominal
        self._next_hb = 0.0
        self._next_nvf = 0.0
        self._intervening = False
        self._last_intervention_t = -math.inf
        self._infeasible_episode = False
        self._said: dict[str, float] = {}
        self.notes: list[str] = []            # every STATUSTEXT said, whole, for the shell's log; drained by it
        self._next_blind = 0.0
        self._last_answer: list[Out] = []
        self.last_record: FilterRecord | None = None
        self.new_records: list[tuple] = []   # (record, hold, state) for the shell to log; drained by it

    def _new_estimator(self) -> StateEstimator:
        return StateEstimator(self.profile, noise_scale=self.noise_scale,
                              act_sigma=0.0 if self.cfg.lockstep_wait > 0 else ACT_SIGMA)

    # -- params -------------------------------------------------------------------------------
    def param_names(self) -> list[str]:
        return self.barriers.param_names() + ["QS_CMD_TMO", "QS_TLM_TMO", "QS_EST_K"]

    def get_param(self, name: str) -> float:
        if name == "QS_CMD_TMO":
            return self.cfg.cmd_timeout
        if name == "QS_TLM_TMO":
            return self.cfg.tlm_timeout
        if name == "QS_EST_K":
            return self.cfg.est_k
        return self.barriers.get_param(name)

    def set_param(self, name: str, value: float) -> str | None:
        if name == "QS_EST_K":
            if not (math.isfinite(value) and 0.0 <= value <= 5.0):
                return f"{name}: must be within 0 .. 5 (sigmas), got {value}"
            self.cfg.est_k = value
            return None
        if name in ("QS_CMD_TMO", "QS_TLM_TMO"):
            if not (math.isfinite(value) and 0.05 <= value <= 30.0):
                return f"{name}: must be within 0.05 .. 30 s, got {value}"
            if name == "QS_CMD_TMO":
                self.cfg.cmd_timeout = value
                self.filter.nominal_timeout = value
            else:
                self.cfg.tlm_timeout = value
            return None
        return self.barriers.set_param(name, value)

    # -- helpers ------------------------------------------------------------------------------
    def _say(self, severity: int, text: str, key: str | None = None, now: float = 0.0) -> list[Out]:
        """STATUSTEXT to the ground (rate-limited per key)."""
        if key is not None:
            if now - self._said.get(key, -math.inf) < STATUSTEXT_MIN_GAP:
                return []
            self._said[key] = now
        self.notes.append(text)
        return [Out(GROUND, msg=m) for m in statustext(severity, "QS: " + text)]

    def _ours(self, msg) -> bool:
        tc = getattr(msg, "target_component", None)
        return getattr(msg, "target_system", None) in (0, self.system_id) and tc == COMP_ONBOARD_COMPUTER

    # -- from the vehicle ----------------------------------------------------------------------
    def from_vehicle(self, msg, raw: bytes, now: float) -> list[Out]:
        out = [Out(GROUND, raw=raw)]
        self.counters.to_ground += 1
        mtype = msg.get_type()
        if mtype == "HEARTBEAT" and msg.get_srcComponent() == COMP_AUTOPILOT:
            self.system_id = msg.get_srcSystem()
            self._on_vehicle_mode(msg)
            if msg.autopilot != self.autopilot:
                self.autopilot = msg.autopilot
                out += self._on_dialect(now)
            return out
        if mtype == "PARAM_VALUE" and param_id(msg) in self._failsafe_want:
            return out + self._on_failsafe_value(param_id(msg), msg)
        if mtype == "PARAM_VALUE" and self.dialect == "ardupilot" and param_id(msg) == "GUID_OPTIONS":
            return out + self._on_guid_options(int(msg.param_value))
        if mtype == "PARAM_VALUE" and self.dialect == "ardupilot" and param_id(msg) == "ATC_ANGLE_BOOST":
            self._angle_boost = bool(int(msg.param_value))
            return out
        if mtype in ("ATTITUDE", "LOCAL_POSITION_NED"):
            t = msg.time_boot_ms / 1000.0
            if self._newest_stamp is not None and t < self._newest_stamp - REBOOT_BACKSTEP:
                out += self._on_time_reset(t)
            self._newest_stamp = t if self._newest_stamp is None else max(self._newest_stamp, t)
            self.clock.observe(t, now)       # at receipt: the link's timing, late (reordered) samples too
        if mtype == "ATTITUDE":
            t = msg.time_boot_ms / 1000.0
            if self.estimator.update_attitude(t, (msg.roll, msg.pitch, msg.yaw),
                                              (msg.rollspeed, msg.pitchspeed, msg.yawspeed)):
                self._att_t = t
                self._last_tlm_wall = now
                if self._pos_t != t:
                    self._unpaired += 1
                if self._pos_t == t or self._unpaired > 3:
                    out += self._on_tick(t, now)
        elif mtype == "LOCAL_POSITION_NED":
            t = msg.time_boot_ms / 1000.0
            if self.estimator.update_position(t, (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz)):
                self._pos_t = t
                self._last_tlm_wall = now
                if self._att_t == t:
                    self._unpaired = 0
                    out += self._on_tick(t, now)
        return out

    def _on_vehicle_mode(self, hb) -> None:
        """Is the vehicle following our commands?  Armed and in PX4's OFFBOARD (main mode 6) or ArduPilot's
        GUIDED (4); other autopilots: assumed.  Until then the estimator takes the input as unknown."""
        armed = bool(hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        if hb.autopilot == mavlink.MAV_AUTOPILOT_PX4:
            self.following = armed and (hb.custom_mode >> 16) & 0xFF == 6
        elif hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
            self.following = armed and hb.custom_mode == 4
        else:
            self.following = True

    def _on_time_reset(self, t: float) -> list[Out]:
        """The vehicle's clock went back (a reboot, a SITL restart): the estimator would reject every
        sample as out of order (measured: 8.4 s blind, then +1 m in altitude).  Start it afresh from this
        sample, so the next pair of telemetry messages (one period) gives an estimate again."""
        old = self._newest_stamp
        self.estimator = self._new_estimator()
        self.clock.reset()
        self._newest_stamp = t
        self._att_t = self._pos_t = self._last_tick_t = None
        self._pending_tick = None
        self.counters.time_resets += 1
        return self._say(mavlink.MAV_SEVERITY_WARNING,
                         f"vehicle time went back {old:.1f} -> {t:.1f} s (reboot?): estimator restarted")

    @property
    def angle_boost(self) -> bool:
        """ArduCopter boosts the thrust it is given by 1/cos(tilt) (ATC_ANGLE_BOOST, default on)."""
        return self.dialect == "ardupilot" and self._angle_boost

    def _failsafe_set(self) -> list[Out]:
        out = []
        for name, (value, ptype) in self._failsafe_want.items():
            wire = _int_bytes(value) if (ptype == mavlink.MAV_PARAM_TYPE_INT32 and self.dialect == "px4") else value
            out.append(Out(VEHICLE, msg=mavlink.MAVLink_param_set_message(self.system_id, COMP_AUTOPILOT,
                                                                          name.encode(), wire, ptype)))
        return out

    def _on_failsafe_value(self, name: str, msg) -> list[Out]:
        value, ptype = self._failsafe_want[name]
        got = float(msg.param_value)
        if msg.param_type == mavlink.MAV_PARAM_TYPE_INT32 and self.dialect == "px4":
            got = float(_bytes_int(got))          # PX4 sends integers byte-wise
        if abs(got - value) > 1e-6:
            return []                             # not (yet) what we asked: asked again by tick()
        del self._failsafe_want[name]
        if self._failsafe_want:
            return []
        if self.dialect == "px4":
            what = (f"offboard loss after {VEHICLE_LOSS_S:g} s -> Hold (COM_OF_LOSS_T {VEHICLE_LOSS_S:g}, "
                    f"COM_OBL_RC_ACT {PX4_HOLD}): brakes and holds position")
        else:
            what = (f"no attitude target for {VEHICLE_LOSS_S:g} s -> level, altitude held, position NOT held "
                    f"(GUID_TIMEOUT {VEHICLE_LOSS_S:g}; ArduCopter has no braking choice here)")
        return self._say(mavlink.MAV_SEVERITY_INFO, f"vehicle failsafe if this companion stops: {what}")

    def _on_dialect(self, now: float) -> list[Out]:
        if self.autopilot == mavlink.MAV_AUTOPILOT_PX4:
            self._failsafe_want = {"COM_OF_LOSS_T": (VEHICLE_LOSS_S, mavlink.MAV_PARAM_TYPE_REAL32),
                                   "COM_OBL_RC_ACT": (float(PX4_HOLD), mavlink.MAV_PARAM_TYPE_INT32)}
        elif self.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
            self._failsafe_want = {"GUID_TIMEOUT": (VEHICLE_LOSS_S, mavlink.MAV_PARAM_TYPE_REAL32)}
        self._next_failsafe, self._failsafe_tries = now, 0
        if self.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
            self.dialect, self.thrust_ok = "ardupilot", None
            self._next_guid_query = now
            # ArduPilot streams little by default: ask for the state the safety loop runs on.
            asks = [Out(VEHICLE, msg=mavlink.MAVLink_command_long_message(
                self.system_id, COMP_AUTOPILOT, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, float(mid),
                1e6 / hz, 0, 0, 0, 0, 0)) for mid, hz in ((30, ARDUPILOT_STREAM_HZ), (32, ARDUPILOT_STREAM_HZ),
                                                             (108, SIM_STATE_HZ))]
            # (ATTITUDE, LOCAL_POSITION_NED; and SIM_STATE, which only a SITL has: its truth, in our tlog.)
            return self._say(mavlink.MAV_SEVERITY_INFO, "vehicle is ArduPilot (GUIDED): checking GUID_OPTIONS") + asks
        self.dialect = "px4" if self.autopilot == mavlink.MAV_AUTOPILOT_PX4 else "generic"
        self.thrust_ok = True
        name = "PX4 (OFFBOARD)" if self.dialect == "px4" else f"autopilot type {self.autopilot}"
        return self._say(mavlink.MAV_SEVERITY_INFO, f"vehicle is {name}")

    def _guid_query(self) -> list[Out]:
        return [Out(VEHICLE, msg=mavlink.MAVLink_param_request_read_message(self.system_id, COMP_AUTOPILOT, name, -1))
                for name in (b"GUID_OPTIONS", b"ATC_ANGLE_BOOST")]

    def _on_guid_options(self, value: int) -> list[Out]:
        if value & 8:
            was = self.thrust_ok
            self.thrust_ok = True
            return [] if was else self._say(mavlink.MAV_SEVERITY_INFO, f"GUID_OPTIONS {value}: thrust is throttle")
        self.thrust_ok = False
        if self.cfg.set_guid_options:
            return self._say(mavlink.MAV_SEVERITY_NOTICE, f"GUID_OPTIONS {value}: setting bit 3 (thrust as throttle)") + [
                Out(VEHICLE, msg=mavlink.MAVLink_param_set_message(self.system_id, COMP_AUTOPILOT, b"GUID_OPTIONS",
                                                                    float(value | 8), mavlink.MAV_PARAM_TYPE_INT32))]
        return self._say(mavlink.MAV_SEVERITY_CRITICAL,
                         f"GUID_OPTIONS {value} lacks bit 3: thrust would be a climb rate; set GUID_OPTIONS {value | 8}")

    def _on_tick(self, t: float, now: float) -> list[Out]:
        """A complete new state estimate: the safety loop runs at telemetry rate (design §5)."""
        if not self.estimator.ready:
            return []
        if t == self._last_tick_t:
            # The same tick again (a lockstep plant re-sends it when our answer was lost).
            return list(self._last_answer) if self._pending_tick is None else []
        if self._last_tick_t is not None and 0.0 < t - self._last_tick_t < 0.1:
            # The hold of each command is the telemetry period: the median of the last 16 (vehicle time).
            gaps = self._tick_gaps
            gaps.append(t - self._last_tick_t)
            if len(gaps) > 16:
                gaps.pop(0)
            self.filter.hold = sorted(gaps)[len(gaps) // 2]
        self._last_tick_t = t
        self._tick_walls.append(now)
        out = []
        if self._rate_since is None:
            self._rate_since = now
        if self.hold == "telemetry":
            # Back from silence: that gap is the blind hold's business, not a lowered rate.
            self._tick_walls[:] = [now]
            self._rate_since, self.rate_low = now, None
            self.hold = None
            out += self._say(mavlink.MAV_SEVERITY_NOTICE, "telemetry back: resuming")
        state = self.estimator.state()
        self.filter.observe(state)
        self.filter.margins = estimation_margins(*self.estimator.std(), self.cfg.est_k, state.dist_std)
        if not self.engaged:
            return out
        if self.cfg.lockstep_wait > 0 and self._nominal_stamp < t and self.hold is None:
            # Lockstep: the pilot answers each tick; wait for that nominal before answering.
            self._pending_tick, self._pending_deadline = t, now + self.cfg.lockstep_wait
            return out
        return out + self._decide(now)

    def _decide(self, now: float) -> list[Out]:
        self._pending_tick = None
        if self.defer:
            self._decision_due = True
            return []
        return self._answer(now)

    def decide(self, now: float) -> list[Out]:
        """The one decision of this wake-up, if an input since the last one asked for it (defer)."""
        if not self._decision_due:
            return []
        self._decision_due = False
        return self._answer(now)

    def act_time(self, now: float) -> float:
        """The vehicle time a command sent at wall time ``now`` acts at: the tick's own time in lockstep
        (the plant waits for it), else the vehicle's clock now (runtime/clock.py), never before the
        estimate nor more than MAX_LEAD past it."""
        t = self.estimator.t
        if self.cfg.lockstep_wait > 0:
            return t
        v = self.clock.vehicle_time(now)
        return t if v is None else min(max(v, t), t + MAX_LEAD)

    def _answer(self, now: float) -> list[Out]:
        """Certify the newest nominal on the newest estimate, predicted (under the commands already
        sent) to when this command will act."""
        self._pending_tick = None
        if self.hold == "telemetry" or not self.estimator.ready:
            return []
        if self.rate_low is not None and self.rate_low < RATE_MIN_HZ:
            return []                        # too few ticks to keep the promise: the vehicle's failsafe holds
        t_act = self.act_time(now)
        state = self.estimator.state_at(t_act)
        res = self.filter.on_state(state)
        if res is None:                      # nominal stale: the commander is silent
            return self._commander_hold(state, now)
        out = self._watch_timing(now)
        if self.hold == "timing":
            return out + self._commander_hold(state, now, why="timing")
        if self.hold == "commander":
            self.hold = None
            out += self._say(mavlink.MAV_SEVERITY_NOTICE, "commander back: resuming")
        return out + self._send_safe(*res, state.t, now)

    def _watch_timing(self, now: float) -> list[Out]:
        if self.cfg.lockstep_wait > 0:
            return []
        p95 = self.clock.delay_p95()
        if p95 > DELAY_HOLD:
            self._timing_ok_since = None
            if self.hold != "timing":
                self.hold = "timing"
                self._hold_ref = None
                self.counters.timing_holds += 1
                return self._say(mavlink.MAV_SEVERITY_CRITICAL, f"telemetry late: delay p95 {p95 * 1000:.0f} ms > "
                                 f"{DELAY_HOLD * 1000:.0f} ms, more than the loop covers: braking hold")
            return []
        if self.hold == "timing":
            if p95 > DELAY_RESUME:
                self._timing_ok_since = None
            elif self._timing_ok_since is None:
                self._timing_ok_since = now
            elif now - self._timing_ok_since >= TIMING_RESUME:
                self.hold = None
                return self._say(mavlink.MAV_SEVERITY_NOTICE,
                                 f"telemetry timing back (delay p95 {p95 * 1000:.0f} ms): resuming")
        return []

    def _commander_hold(self, state: VehicleState, now: float, why: str = "commander") -> list[Out]:
        out = []
        if self._hold_ref is None or self.hold not in ("commander", "timing"):
            R = state.R
            self._hold_ref = (state.pos, math.atan2(R[1][0], R[0][0]))
        if self.hold != why:
            self.hold = why
            if why == "commander":
                out += self._say(mavlink.MAV_SEVERITY_WARNING,
                                 f"commander silent > {self.cfg.cmd_timeout:g} s: braking hold")
        # Brake first, then hold where the vehicle stopped (ArduCopter's BRAKE does the same): while
        # it is still moving the hold point follows it, so the cascade only damps the velocity.
        if math.sqrt(sum(v * v for v in state.vel)) > HOLD_LATCH_SPEED:
            self._hold_ref = (state.pos, self._hold_ref[1])
        pos, yaw = self._hold_ref
        # A braking hold: the nominal cascade toward the hold point at zero velocity, then the
        # same barriers as any other command (the hold must stay inside the set too).
        nom = nominal_command(state, pos, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), yaw, self.profile.control,
                              self.model, self.profile.actuator.thrust_max)
        safe, rec = certify(state, nom, self.barriers, self.profile, self.model, margins=self.filter.margins,
                            hold=self.filter.hold)
        self.counters.holds += 1
        return out + self._send_safe(safe, rec, state.t, now)

    def _send_safe(self, safe: RateCommand, rec: FilterRecord, t: float, now: float) -> list[Out]:
        self.last_record = rec
        self.new_records.append((rec, self.hold or "", self.filter.state))
        R33 = self.filter.state.R[2][2] if self.filter.state is not None else 1.0
        thrust = thrust_command(safe.F, R33, self.profile, self.angle_boost)
        sp = AttitudeTarget.rates_thrust(safe.p, safe.q, safe.r, thrust, time_boot_ms=int(round(t * 1000)),
                                         target_system=self.system_id, target_component=COMP_AUTOPILOT)
        if self.following:
            self.estimator.command_sent(thrust_force(thrust, R33, self.profile, self.angle_boost),
                                        (safe.p, safe.q, safe.r), t)
        else:
            self.estimator.input_unknown()     # sent (PX4 needs the stream before OFFBOARD) but not acting
        self.counters.safe_sent += 1
        self._answered_tick = self._last_tick_t
        out = [Out(VEHICLE, msg=sp.to_msg())]
        self._last_answer = list(out)
        # Reporting: intervention episodes and infeasibility (each said once per episode).
        if rec.intervened:
            self.counters.intervened += 1
            self._last_intervention_t = t
            if not self._intervening:
                self._intervening = True
                kinds = ",".join(KIND_CODES[b.kind] for b in rec.barriers if b.active) or "limits"
                out += self._say(mavlink.MAV_SEVERITY_INFO, f"intervening ({kinds})")
        elif self._intervening and t - self._last_intervention_t > INTERVENE_QUIET:
            self._intervening = False
            out += self._say(mavlink.MAV_SEVERITY_INFO, "stopped intervening")
        if rec.infeasible:
            self.counters.infeasible += 1
            if not self._infeasible_episode:
                self._infeasible_episode = True
                relaxed = ",".join(KIND_CODES[b.kind] for b in rec.barriers if b.relaxed)
                over = " ".join(f"{KIND_CODES[k]}+{v:.2f}" for k, v in rec.overshoot if v > 0.0)
                out += self._say(mavlink.MAV_SEVERITY_WARNING,
                                 f"QP infeasible ({rec.thrust_status}/{rec.torque_status}), relaxed {relaxed or '-'}"
                                 + (f"; overshoot at least {over}" if over else ""))
        else:
            self._infeasible_episode = False
        return out

    # -- from the ground (commander, GCS) ------------------------------------------------------
    def from_ground(self, msg, raw: bytes, now: float) -> list[Out]:
        mtype = msg.get_type()
        if mtype == "SET_ATTITUDE_TARGET":
            return self._on_setpoint(msg, now)
        if mtype in BYPASS_SETPOINTS and mtype not in self.cfg.allow:
            self.counters.refused_bypass += 1
            return self._say(mavlink.MAV_SEVERITY_WARNING, f"refused {mtype}: it would bypass the barriers",
                             key=mtype, now=now)
        if mtype in PARAM_MSGS and self._ours(msg):
            return self._on_param(msg, now)
        if mtype in ("COMMAND_LONG", "COMMAND_INT") and self._ours(msg):
            ack = mavlink.MAVLink_command_ack_message(msg.command, mavlink.MAV_RESULT_UNSUPPORTED, 0, 0,
                                                      msg.get_srcSystem(), msg.get_srcComponent())
            return [Out(GROUND, msg=ack)]
        out = [Out(VEHICLE, raw=raw)]
        self.counters.to_vehicle += 1
        if mtype == "PARAM_REQUEST_LIST" and getattr(msg, "target_component", None) == 0:
            out += self._on_param(msg, now)     # broadcast: the vehicle answers, and so do we
        return out

    def _on_setpoint(self, msg, now: float) -> list[Out]:
        if msg.target_system not in (self.system_id, 0):
            self.counters.wrong_target += 1
            return self._say(mavlink.MAV_SEVERITY_WARNING,
                             f"refused SET_ATTITUDE_TARGET for system {msg.target_system}", key="target", now=now)
        sp = AttitudeTarget.from_msg(msg)
        why = sp.validate(all_or_no_rates=self.dialect == "ardupilot")
        if why is None and self.thrust_ok is not True:
            why = ("no vehicle HEARTBEAT yet" if self.dialect is None else
                   "ArduPilot GUID_OPTIONS bit 3 not confirmed: thrust would be a climb-rate demand")
        if why is None and not sp.is_rates_thrust:
            why = f"type_mask {sp.type_mask}: only thrust + body rates (type_mask 128) can be made safe"
        if why is not None:
            self.counters.refused_setpoint += 1
            return self._say(mavlink.MAV_SEVERITY_WARNING, f"refused setpoint: {why}", key="setpoint", now=now)
        self.counters.nominal += 1
        R33 = self.filter.state.R[2][2] if self.filter.state is not None else 1.0
        F = thrust_force(sp.thrust, R33, self.profile, self.angle_boost)
        nominal = RateCommand(F, *sp.rates)
        stamp = sp.time_boot_ms / 1000.0
        self._nominal_stamp = stamp
        self.engaged = True
        # The nominal's age is judged on the vehicle's clock: now = the newest telemetry time.
        self.filter.set_nominal(nominal, self._last_tick_t if self._last_tick_t is not None else 0.0)
        if self._pending_tick is not None and stamp < self._pending_tick:
            return []                          # lockstep: an older tick's nominal; keep waiting
        if self.filter.state is None:
            return []
        if self.cfg.lockstep_wait <= 0 and self._answered_tick == self._last_tick_t and self.hold is None:
            # At most one safe command per telemetry tick: this nominal is answered with the next tick.
            # A second command within the tick (measured: real time, unified, noise-free) put the
            # truth +6.4 mm / +9.2 mm/s outside, against +1.3 mm / +2.4 mm/s with one: each switch
            # within a tick the rate loop has only half followed multiplies the error of the predicted
            # rates (0.11 vs 0.006 rad/s RMS at the tick), and the torque the bridge asks for with them.
            return []
        return self._decide(now)

    def _on_param(self, msg, now: float) -> list[Out]:
        names = self.param_names()
        mtype = msg.get_type()
        if mtype == "PARAM_REQUEST_LIST":
            # One whole list per PARAM_LIST_GAP: each request costs ~50 PARAM_VALUEs to every ground endpoint,
            # so a flood of them would starve the loop (a GCS that missed some asks for them by READ).
            if now - self._last_param_list < PARAM_LIST_GAP:
                self.counters.param_lists_ignored += 1
                return []
            self._last_param_list = now
            return [Out(GROUND, msg=param_value(n, self.get_param(n), i, len(names))) for i, n in enumerate(names)]
        if mtype == "PARAM_REQUEST_READ":
            name = param_id(msg) if msg.param_index < 0 else (
                names[msg.param_index] if 0 <= msg.param_index < len(names) else "")
            if name not in names:
                return self._say(mavlink.MAV_SEVERITY_WARNING, f"no parameter {name or msg.param_index!r}")
            return [Out(GROUND, msg=param_value(name, self.get_param(name), names.index(name), len(names)))]
        name = param_id(msg)            # PARAM_SET
        if name not in names:
            self.counters.params_refused += 1
            return self._say(mavlink.MAV_SEVERITY_WARNING, f"no parameter {name!r}")
        before = self.barriers.adjustments()
        why = self.set_param(name, float(msg.param_value))
        out = []
        if why:
            self.counters.params_refused += 1
            out += self._say(mavlink.MAV_SEVERITY_WARNING, f"refused {why}")
        else:
            self.counters.params_set += 1
            for note in self.barriers.adjustments():
                if note not in before:       # what the new configuration makes the law enforce beyond it
                    out += self._say(mavlink.MAV_SEVERITY_NOTICE, f"adjusted: {note}")
        # The protocol answers a PARAM_SET with the value now in force (the old one if refused).
        return out + [Out(GROUND, msg=param_value(name, self.get_param(name), names.index(name), len(names)))]

    # -- periodic --------------------------------------------------------------------------------
    def _watch_rate(self, now: float) -> list[Out]:
        """The telemetry rate over the last RATE_WINDOW: re-requested and said when someone lowered it."""
        w = self._tick_walls
        while w and w[0] < now - RATE_WINDOW:
            w.pop(0)
        if self._rate_since is None or now - self._rate_since < RATE_WINDOW or self.cfg.lockstep_wait > 0:
            return []                        # (lockstep: the rate is the pilot's pace, not the vehicle's)
        rate = len(w) / RATE_WINDOW
        self._best_rate = max(self._best_rate, rate)
        out = []
        low = self._best_rate >= 2 * RATE_MIN_HZ and rate < RATE_LOW_SHARE * self._best_rate
        if low and now >= self._next_rate_ask:
            self._next_rate_ask = now + RATE_ASK_PERIOD
            if self.rate_low is None:
                out += self._say(mavlink.MAV_SEVERITY_WARNING,
                                 f"telemetry at {rate:.0f} Hz, was {self._best_rate:.0f} Hz: asking the vehicle again")
            out += [Out(VEHICLE, msg=mavlink.MAVLink_command_long_message(
                self.system_id, COMP_AUTOPILOT, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, float(mid),
                1e6 / self._best_rate, 0, 0, 0, 0, 0)) for mid in (30, 32)]   # ATTITUDE, LOCAL_POSITION_NED
        if low:
            if rate < RATE_MIN_HZ and (self.rate_low is None or self.rate_low >= RATE_MIN_HZ):
                out += self._say(mavlink.MAV_SEVERITY_CRITICAL, f"telemetry at {rate:.0f} Hz: not commanding below "
                                 f"{RATE_MIN_HZ:g} Hz (the vehicle's own failsafe holds)")
            self.rate_low = rate
        elif self.rate_low is not None:
            self.rate_low = None
            out += self._say(mavlink.MAV_SEVERITY_NOTICE, f"telemetry back at {rate:.0f} Hz: commanding")
        return out

    def tick(self, now: float) -> list[Out]:
        """Call often (every loop turn): heartbeats, barrier values, lockstep deadline, telemetry failsafe."""
        out: list[Out] = self._watch_rate(now) if self.engaged else []
        if self._failsafe_want and now >= self._next_failsafe:
            self._next_failsafe = now + FAILSAFE_RETRY
            self._failsafe_tries += 1
            if self._failsafe_tries <= FAILSAFE_TRIES:
                out += self._failsafe_set()
            else:
                out += self._say(mavlink.MAV_SEVERITY_CRITICAL, "could not set the vehicle's offboard-loss failsafe ("
                                 + ", ".join(self._failsafe_want) + "): if this companion stops, it may coast")
                self._failsafe_want = {}
        if self.dialect == "ardupilot" and not self.thrust_ok and now >= self._next_guid_query:
            self._next_guid_query = now + 2.0
            out += self._guid_query()
        if now >= self._next_hb:
            self._next_hb = now + HEARTBEAT_PERIOD
            hb = heartbeat(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                           system_status=mavlink.MAV_STATE_ACTIVE)
            out += [Out(GROUND, msg=hb), Out(VEHICLE, msg=hb)]
        if now >= self._next_nvf and self.last_record is not None:
            self._next_nvf = now + NAMED_VALUE_PERIOD
            ms = int(round(self.last_record.t * 1000)) & 0xFFFFFFFF
            for b in self.last_record.barriers:
                out.append(Out(GROUND, msg=mavlink.MAVLink_named_value_float_message(
                    ms, f"QS_h_{KIND_CODES[b.kind]}".encode(), float(b.h))))
        if self._pending_tick is not None and now >= self._pending_deadline:
            out += self._answer(now)
        if (self.engaged and self._last_tlm_wall is not None
                and now - self._last_tlm_wall > self.cfg.tlm_timeout):
            out += self._blind_hold(now)
        return out

    def _blind_hold(self, now: float) -> list[Out]:
        """No telemetry: no state to make a command safe with.  Level the vehicle at hover thrust
        through its own attitude loop (type_mask: rates ignored, attitude + thrust used)."""
        out = []
        if self.hold != "telemetry":
            self.hold = "telemetry"
            out += self._say(mavlink.MAV_SEVERITY_CRITICAL,
                             f"telemetry silent > {self.cfg.tlm_timeout:g} s: blind level hold")
            self._next_blind = 0.0
        if now < self._next_blind:
            return out
        self._next_blind = now + 0.05           # 20 Hz: above every autopilot's offboard timeout rate
        yaw = self._hold_ref[1] if self._hold_ref else 0.0
        st = self.filter.state
        if st is not None:
            yaw = math.atan2(st.R[1][0], st.R[0][0])
        sp = AttitudeTarget(int(round((self._last_tick_t or 0.0) * 1000)), RATES_IGNORE, euler_to_quat(0.0, 0.0, yaw),
                            (0.0, 0.0, 0.0), self.profile.hover_thrust, self.system_id, COMP_AUTOPILOT)
        self.counters.blind_holds += 1
        return out + [Out(VEHICLE, msg=sp.to_msg())]
