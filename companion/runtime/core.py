"""The companion's decision logic, sans I/O (design.md §7; h11's shape).

:class:`CompanionCore` is fed decoded MAVLink messages — with their raw bytes, which side they
came from and a monotonic wall time — and returns what to send where.  It owns no socket, no
thread and no clock: :mod:`companion.runtime.process` is the thin UDP shell around it, and tests drive it
directly.  What it does (issue 4):

* **Routing** like mavlink-router: vehicle → every ground endpoint, ground → vehicle, raw bytes
  unchanged (ids kept), except nominal SET_ATTITUDE_TARGET, which is *replaced* by the safe one.
  What the commander and the GCS may send is runtime/policy.py's table: setpoints that would bypass
  the barriers are refused from both unless configured through; the commander's commands, modes,
  missions, parameters and sensor inputs pass an allow-list; refusals are answered, said and counted.
* **One vehicle**: the first autopilot HEARTBEAT (or ``vehicle_system``) binds the system; other
  systems on the vehicle link are dropped and counted, and telemetry is read from its autopilot only.
* **Its own component** (vehicle's sysid, component 191): HEARTBEAT as ONBOARD_CONTROLLER,
  STATUSTEXT on intervention start/stop, infeasibility and failsafes, NAMED_VALUE_FLOAT with each
  active barrier's h, and the parameter protocol for every barrier setting (QS_*), answered by name
  whatever component of the vehicle it addresses; written only by the operator (``param_writes``).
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

import dataclasses
import math
import struct
from dataclasses import dataclass, field

from mavlink_msgs.attitude import euler_to_quat
from mavlink_msgs.dialect import COMP_AUTOPILOT, COMP_ONBOARD_COMPUTER, mavlink
from mavlink_msgs.messages import (RATES_IGNORE, AttitudeTarget, command_ack, f32, heartbeat, param_id,
                                   param_value, statustext, stop_target)
from mavlink_msgs.position_target import GlobalOrigin, PositionTarget, guided_goto, resolve
from mavlink_msgs.profile import Profile

from ..law.config import BarrierSet, KIND_CODES
from ..law.estimator import GUST_ENTER, StateEstimator
from ..law.nominal import RateCommand, nominal_command
from ..law.setpoints import AttitudeSetpoint, ReferenceSetpoint
from ..law.safety_filter import EST_K_DEFAULT, FilterRecord, SafetyFilter, certify, estimation_margins
from ..law.state import Model, VehicleState
from ..law.thrust import thrust_command, thrust_force
from .clock import SequenceLoss, VehicleClock
from .policy import (BYPASS_SETPOINTS, COMMANDER, GCS, REFUSE, Verdict, VehicleView, command_verdict, message_verdict,
                     mode_verdict)

VEHICLE, GROUND = "vehicle", "ground"
PARAM_MSGS = ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET")
MISSION_UPLOADS = ("MISSION_COUNT", "MISSION_ITEM", "MISSION_ITEM_INT", "MISSION_CLEAR_ALL",
                   "MISSION_WRITE_PARTIAL_LIST")
# Parameter bounds beyond the barriers' own (mavlink_msgs/scenario.barrier_bounds_error): telemetry blind for
# longer than TLM_TMO_MAX leaves an estimate too old to certify anything on; a commander silent for longer than
# CMD_TMO_MAX is no longer steering.
EST_K_RANGE = (1.0, 5.0)
CMD_TMO_MAX = 30.0
TLM_TMO_MAX = 2.0
LANDED_FRESH = 3.0           # s: an EXTENDED_SYS_STATE landed state older than this is not used
AIRBORNE_HEIGHT = 0.3        # m above the local origin, or
AIRBORNE_SPEED = 0.3         # m/s: without a landed state the vehicle counts as airborne beyond either
FTP_QUIET = 1.0              # s after the vehicle's last MAVLink FTP frame: a parameter download has ended
NAMED_VALUE_PERIOD = 0.25    # s: barrier h at 4 Hz ("a few Hz")
HEARTBEAT_PERIOD = 1.0
HEARTBEAT_ASK_PERIOD = 0.2   # s between requests for the vehicle's HEARTBEAT until the first arrives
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
RATE_BACK_SHARE = 0.75       # back only above this share of the reference (at half it flapped 5 times in 0.3 s)
RATE_MIN_HZ = 20.0
# The reference is what the companion asked an ArduPilot vehicle for (ARDUPILOT_STREAM_HZ of vehicle time, × the
# clock's rate for a SITL's speed-up), else the best rate seen: MAVProxy lowering every stream before take-off
# made the best rate 4 Hz, so nothing looked low.  And a 1 s window is slow: a gap between two ticks longer than
# TICK_GAP_MAX of wall time is not flown on at all (a command sized for 10 ms acted for 0.25 s, and crashed).
TICK_GAP_MAX = 1.0 / RATE_MIN_HZ
RATE_ASK_PERIOD = 1.0        # s between re-requests while the rate is low
# When the ticks are too sparse to fly the law on (below RATE_MIN_HZ, or a gap above TICK_GAP_MAX, in wall or in
# the vehicle's time), PX4's offboard-loss failsafe (COM_OF_LOSS_T, set at start-up) brakes and holds; ArduCopter's
# GUID_TIMEOUT only levels and lets the vehicle coast (measured, ×5 SITL, MAVProxy's 4 Hz stream request at
# 0.3 m/s toward the limit: +0.57 m past it), so it is sent a zero-velocity GUIDED target instead: its position
# controller brakes to a stop.  At most once per STOP_PERIOD of vehicle time.
STOP_PERIOD = 0.05
# A commander streaming at the telemetry rate or faster (median of NOMINAL_GAPS wall intervals <= FAST_COMMANDER
# ticks) whose next nominal is due within half a tick: the tick's one decision waits for it, until a quarter of its
# interval past when it was due and never past half the tick.  Deciding at the tick itself answered the previous
# nominal, up to a whole interval old, and left the fresh one to the next tick (a commander answering each tick's
# telemetry, as fly does: 4 ms at 250 Hz); the state is predicted to when the command acts either way.
FAST_COMMANDER = 1.1
NOMINAL_GAPS = 16
# The estimator's averaged velocity innovation (its normalised square, 1 when the model fits): beyond INNOVATION_SAY
# times that the vehicle does not move as the model says (wind, a payload, a wrong profile, a gust), and it is said.
# The margins already widen with it (the gust model switches on at GUST_ENTER, and P with it); the episode ends after
# INNOVATION_QUIET s below the gust model's threshold.
INNOVATION_SAY = 4.0
INNOVATION_QUIET = 2.0
REBOOT_BACKSTEP = 1.0        # s: telemetry this much older than the newest is a vehicle reboot / time reset
# Real time: a command is certified on the estimate predicted to the vehicle time it will act at
# (runtime/clock.py), at most MAX_LEAD past the newest telemetry (beyond that the estimate is too old
# to predict from: the degradation watch's business).
MAX_LEAD = 0.1
# Real time: when a command really starts to act is known to about an autopilot rate-loop cycle (the
# bundled plant's 1 ms physics step; the clock's own error is 0–1 ms, 10th–90th percentile): the
# estimator's input switch time is uncertain by this 1-σ (estimator.act_sigma; 0 in lockstep).
ACT_SIGMA = 5e-4
# The round trip to the vehicle (MAVLink TIMESYNC, asked this often in real time): with the uplink's delays it
# gives when a command acts, and how uncertain that is (runtime/clock.py act_lead, act_jitter).
TIMESYNC_PERIOD = 0.05      # 20 Hz: 60 round trips in the clock's 3 s window, enough to see the uplink's loss
TIMESYNC_KEEP = 0.5          # s an unanswered request waits before it counts as lost
# Timing it cannot cover: when telemetry arrives late by more than DELAY_HOLD (95th percentile over 1 s of
# each sample's delay beyond the smallest, runtime/clock.py), the estimate is several ticks old and the
# commander's nominal was made on older data still: the companion brakes to a hold through the barriers
# and says so, and resumes once the delay has stayed below DELAY_RESUME for TIMING_RESUME s.
DELAY_HOLD = 0.04
TIMING_RESUME = 2.0
DELAY_RESUME = 0.8 * DELAY_HOLD
# Loss (MAVLink sequence gaps of the autopilot's frames, runtime/clock.py SequenceLoss; our own frames' from the
# TIMESYNC round trips, uplink_loss) is said above LOSS_WARN and again when back below half of it.  Up to a point
# it needs no hold: fewer samples grow the estimate's covariance and lost commands its input uncertainty
# (act_sigma), so the margins widen by themselves (netsim, 100 Hz, 10 % lost both ways: −0.5 … −4.4 mm) ...
LOSS_WARN = 0.05
LOSS_CHECK = 1.0             # s between looks at the loss
# ... but beyond LOSS_HOLD the input the estimator assumes is too often not the one acting (netsim, 100 Hz, 30 %
# lost both ways: up to +44 mm outside the lateral set), so the companion brakes to a hold, as for late telemetry.
LOSS_HOLD = 0.2
LOSS_RESUME = 0.75 * LOSS_HOLD
# The uplink's share comes from 100 round trips (5 s at 20 Hz): ±4.4 % (1 σ) at 10 % lost both ways, so it
# holds only this much higher, for a 10 % link not to brake by chance.
LOSS_UP_SLACK = 0.05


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
    component: int | None = None   # our messages' source component (None: ours, 191)


@dataclass
class CoreCounters:
    to_vehicle: int = 0          # forwarded unchanged
    to_ground: int = 0
    nominal: int = 0             # nominal setpoints received (replaced, never forwarded)
    safe_sent: int = 0
    refused_bypass: int = 0
    refused_setpoint: int = 0    # invalid or unsupported SET_ATTITUDE_TARGET / SET_POSITION_TARGET_*
    targets: int = 0             # SET_POSITION_TARGET_* taken as the nominal's reference
    wrong_target: int = 0
    holds: int = 0               # failsafe hold commands sent
    blind_holds: int = 0
    params_set: int = 0
    params_refused: int = 0
    infeasible: int = 0
    intervened: int = 0
    braked: int = 0              # safe commands that were the backup check's brake (companion/law/backup.py)
    param_lists_ignored: int = 0  # PARAM_REQUEST_LISTs within PARAM_LIST_GAP of the last answered one
    time_resets: int = 0         # the vehicle's clock went back (a reboot): estimator restarted
    timing_holds: int = 0        # episodes of telemetry later than the loop covers (braking hold)
    gap_skips: int = 0           # ticks not answered: too long after the one before (TICK_GAP_MAX)
    stop_targets: int = 0        # zero-velocity targets sent (ArduPilot: the law could not be flown)
    foreign_system: int = 0      # vehicle-link messages from a system other than the bound vehicle
    innovation_episodes: int = 0  # stretches of INNOVATION_SAY x the estimator's expected innovation (said)
    refused: dict = field(default_factory=dict)   # policy refusals by what was refused ("MAV_CMD_DO_REPOSITION")

    def refuse(self, key: str) -> None:
        self.refused[key] = self.refused.get(key, 0) + 1

    def refusals(self) -> int:
        return sum(self.refused.values())


@dataclass
class CoreConfig:
    cmd_timeout: float = 0.5         # s of vehicle time without a nominal → braking hold
    tlm_timeout: float = 0.5         # s of wall time without telemetry → blind level hold
    lockstep_wait: float = 0.0       # s of wall time to wait for a tick's nominal (0: not lockstep)
    allow: tuple[str, ...] = ()      # refused messages / MAV_CMD names let through (policy.py)
    deny: tuple[str, ...] = ()       # messages / MAV_CMD names the commander may not send after all
    est_k: float = EST_K_DEFAULT     # barriers enforced k·σ of the estimate inside their limits (QS_EST_K)
    set_guid_options: bool = False   # ArduPilot: set GUID_OPTIONS bit 3 ourselves instead of only checking it
    vehicle_system: int | None = None  # the vehicle's system id (None: the first autopilot HEARTBEAT's)
    # Who may write the barrier parameters (QS_*): nobody ("none", the default without a key), the GCS links
    # unsigned ("unsigned": --allow-unsigned-params), or only GCS messages signed with the key ("signed").
    param_writes: str = "none"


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
        self.loss = SequenceLoss()
        self._loss_said = False
        self._next_loss_check = 0.0
        # One decision per wake-up (the shell sets defer and calls decide() once it has drained every
        # link): each telemetry sample feeds the estimator, then one certify on the newest estimate with
        # the newest nominal.  Without defer (tests driving the core) each input is answered at once.
        self.defer = False
        self._decision_due = False
        self._tick_gaps: list[float] = []           # vehicle-time gaps between the last ticks
        self._answered_tick: float | None = None   # the telemetry tick the last safe command answered
        self._newest_stamp: float | None = None   # the newest telemetry time_boot_ms (s)
        self.counters = CoreCounters()
        self.system_id = self.cfg.vehicle_system or 1   # bound: the configured one, or the first autopilot's
        self.bound = self.cfg.vehicle_system is not None
        self.armed: bool | None = None        # None until the vehicle's HEARTBEAT says
        self._landed: tuple[int, float] | None = None   # (EXTENDED_SYS_STATE landed_state, wall time)
        self._vehicle_param_count: int | None = None    # from the vehicle's PARAM_VALUEs
        self._announce_due = False          # announce QS_* as the vehicle's (component 1) once its count is known
        self._last_ftp: float | None = None  # wall time of the vehicle's newest MAVLink FTP frame
        self._next_hb_ask = 0.0
        self._next_timesync = 0.0
        self._timesync_sent: dict[int, float] = {}     # ts1 (ns) of our TIMESYNC requests -> wall time sent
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
        self._origin: GlobalOrigin | None = None   # the vehicle's GPS_GLOBAL_ORIGIN (or HOME_POSITION): global targets
        self._home_alt: float | None = None     # m AMSL of HOME_POSITION: GLOBAL_RELATIVE_ALT_INT targets
        self.engaged = False                  # a commander has sent nominals: we command the vehicle
        self.following = False                # the vehicle's HEARTBEAT says it follows our commands
        self._timing_ok_since: float | None = None
        self.hold: str | None = None          # None | "commander" | "timing" | "telemetry"
        self._hold_ref: tuple | None = None   # (position, yaw) held by the braking hold
        self._att_t = self._pos_t = None      # stamps of the newest ATTITUDE / LOCAL_POSITION_NED
        self._unpaired = 0                    # telemetry streams at different stamps: step on ATTITUDE
        self._last_tlm_wall: float | None = None
        self._last_tick_t: float | None = None
        self._tick_vgap = 0.0                 # vehicle s between the newest two ticks
        self._stop_t: float | None = None     # vehicle time of the newest zero-velocity target (None: not stopping)
        self._pending_tick: float | None = None   # lockstep: tick waiting for its nominal
        self._pending_deadline = 0.0
        self._nominal_stamp = -math.inf       # time_boot_ms/1000 of the newest nominal
        self._nominal_wall: float | None = None
        self._nominal_gaps: list[float] = []  # wall s between the newest nominals (FAST_COMMANDER)
        self._innovation_high = False         # an INNOVATION_SAY episode is on (said)
        self._innovation_calm_since: float | None = None
        self._next_hb = 0.0
        self._next_nvf = 0.0
        self._intervening = False
        self._last_intervention_t = -math.inf
        self._infeasible_episode = False
        self._said: dict[str, float] = {}
        self.notes: list[str] = []            # every STATUSTEXT said, whole, for the shell's log; drained by it
        self._next_blind = 0.0
        self._last_answer: list[Out] = []
        self._last_cmd_t: float | None = None   # vehicle time of our newest safe command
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
            # Below 1 σ the barriers are kept on an estimate that is off by more than the margin one step in
            # three: the guarantee is on the truth (issue 4 measured 2σ needed to halve the overshoot).
            if not (math.isfinite(value) and EST_K_RANGE[0] <= value <= EST_K_RANGE[1]):
                return f"{name}: must be within {EST_K_RANGE[0]:g} .. {EST_K_RANGE[1]:g} (sigmas), got {value}"
            self.cfg.est_k = value
            return None
        if name in ("QS_CMD_TMO", "QS_TLM_TMO"):
            hi = CMD_TMO_MAX if name == "QS_CMD_TMO" else TLM_TMO_MAX
            if not (math.isfinite(value) and 0.05 <= value <= hi):
                return f"{name}: must be within 0.05 .. {hi:g} s, got {value}"
            if name == "QS_CMD_TMO":
                self.cfg.cmd_timeout = value
                self.filter.nominal_timeout = value
            else:
                self.cfg.tlm_timeout = value
            return None
        return self.barriers.set_param(name, value)

    # -- helpers ------------------------------------------------------------------------------
    def _say(self, severity: int, text: str, key: str | None = None, now: float = 0.0,
             component: int | None = None) -> list[Out]:
        """STATUSTEXT to the ground (rate-limited per key); ``component``: said as that one (a refusal of what was
        sent to the autopilot is said as the autopilot's: MAVProxy prints only its target component's texts)."""
        if key is not None:
            if now - self._said.get(key, -math.inf) < STATUSTEXT_MIN_GAP:
                return []
            self._said[key] = now
        self.notes.append(text)
        return [Out(GROUND, msg=m, component=component) for m in statustext(severity, "QS: " + text)]

    def _ours(self, msg) -> bool:
        tc = getattr(msg, "target_component", None)
        return getattr(msg, "target_system", None) in (0, self.system_id) and tc == COMP_ONBOARD_COMPUTER

    def _for_vehicle(self, msg) -> bool:
        """Addressed to the bound vehicle's system (or broadcast, or not addressed at all)."""
        return getattr(msg, "target_system", 0) in (0, self.system_id)

    def vehicle_view(self, now: float) -> VehicleView:
        """What the policy needs to know: dialect, armed, airborne (a fresh EXTENDED_SYS_STATE, else the
        estimate: above AIRBORNE_HEIGHT or faster than AIRBORNE_SPEED; None without either)."""
        airborne = None
        if self._landed is not None and now - self._landed[1] < LANDED_FRESH and self._landed[0]:
            airborne = self._landed[0] != mavlink.MAV_LANDED_STATE_ON_GROUND
        elif self.estimator.ready:
            st = self.estimator.state()
            airborne = -st.pos[2] > AIRBORNE_HEIGHT or math.sqrt(sum(v * v for v in st.vel)) > AIRBORNE_SPEED
        return VehicleView(self.dialect, self.armed, airborne)

    # -- from the vehicle ----------------------------------------------------------------------
    def from_vehicle(self, msg, raw: bytes, now: float, forwarded: bool = False) -> list[Out]:
        """A message from the vehicle link; ``forwarded``: the shell has already routed its bytes to the ground
        on a header peek (CompanionProcess._route_vehicle), so it is not forwarded again."""
        mtype = msg.get_type()
        src, comp = msg.get_srcSystem(), msg.get_srcComponent()
        autopilot_hb = (mtype == "HEARTBEAT" and comp == COMP_AUTOPILOT
                        and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID)
        bind = []
        if not self.bound and autopilot_hb:
            # One vehicle: the first autopilot bound stays bound (measured: a spoofed system 2 HEARTBEAT at
            # 20 Hz re-targeted every command to system 2, and fake telemetry steered the filter).
            self.bound, self.system_id = True, src
            bind = self._say(mavlink.MAV_SEVERITY_INFO, f"bound to vehicle system {src}")
        if self.bound and src != self.system_id:
            self.counters.foreign_system += 1
            return self._say(mavlink.MAV_SEVERITY_WARNING, f"dropped {mtype} from system {src} on the vehicle link: "
                             f"bound to system {self.system_id}", key="foreign", now=now)
        if comp == COMP_AUTOPILOT and self.bound:
            self.loss.observe(msg.get_seq(), now)
        if mtype == "TIMESYNC" and msg.tc1 != 0 and msg.ts1 in self._timesync_sent:
            self.clock.round_trip(now, now - self._timesync_sent.pop(msg.ts1))
            return bind                      # the answer to our own request: not the ground's
        out = bind if forwarded else [Out(GROUND, raw=raw)] + bind
        self.counters.to_ground += 1
        if not self.bound or (comp != COMP_AUTOPILOT and mtype != "FILE_TRANSFER_PROTOCOL"):
            return out                       # forwarded; the filter reads only the bound autopilot
        if mtype == "EXTENDED_SYS_STATE":
            self._landed = (msg.landed_state, now)
        if mtype == "GPS_GLOBAL_ORIGIN":
            self._origin = GlobalOrigin(int(msg.latitude), int(msg.longitude), msg.altitude / 1000.0)
        if mtype == "HOME_POSITION":
            self._home_alt = msg.altitude / 1000.0
            if self._origin is None:        # the local origin is home's where no GPS_GLOBAL_ORIGIN comes
                self._origin = GlobalOrigin(int(msg.latitude), int(msg.longitude), msg.altitude / 1000.0)
        if mtype == "FILE_TRANSFER_PROTOCOL":
            self._last_ftp = now             # a GCS downloading the vehicle's parameters by MAVLink FTP
        if mtype == "PARAM_VALUE":
            self._vehicle_param_count = msg.param_count
            if self._announce_due:
                out += self._announce()
        if autopilot_hb:
            self.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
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
        if mtype not in ("ATTITUDE", "LOCAL_POSITION_NED"):
            return out
        t = msg.time_boot_ms / 1000.0
        before = self._newest_stamp
        if before is not None and t < before - REBOOT_BACKSTEP:
            out += self._on_time_reset(t)
            before = None
        self._newest_stamp = t if before is None else max(before, t)
        self.clock.observe(t, now)           # at receipt: the link's timing, late (reordered) samples too
        if mtype == "ATTITUDE":
            fused = self.estimator.update_attitude(t, (msg.roll, msg.pitch, msg.yaw),
                                                   (msg.rollspeed, msg.pitchspeed, msg.yawspeed))
        else:
            fused = self.estimator.update_position(t, (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz))
        if not fused:
            return out
        self._last_tlm_wall = now
        if t < self._newest_stamp:
            return out                       # a late sample: fused (estimator OOSM), not a new tick
        if mtype == "ATTITUDE":
            self._att_t = t
            if self._pos_t != t:
                self._unpaired += 1
            tick = self._pos_t == t or self._unpaired > 3
        else:
            self._pos_t = t
            tick = self._att_t == t
            if tick:
                self._unpaired = 0
        # A tick normally waits for the stamp's pair.  In real time a pair that never completed (a lost or
        # reordered half: 10 % loss and 20 ms jitter left 2 of 3 stamps unpaired) is not waited for: a sample
        # at a newer stamp ticks on what has been fused, as the telemetry will not get fresher by waiting.
        lost_pair = (self.cfg.lockstep_wait <= 0 and before is not None and t > before
                     and (self._last_tick_t is None or before > self._last_tick_t))
        if tick or lost_pair:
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
        self.loss.reset()
        self._newest_stamp = t
        self._att_t = self._pos_t = self._last_tick_t = self._last_cmd_t = None
        self._pending_tick = None
        self.counters.time_resets += 1
        self._innovation_calm_since = None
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
            # The same tick again: a lockstep plant re-sends it when our answer was lost; in real time the
            # other half of a pair that already ticked (one command per telemetry tick).
            if self.cfg.lockstep_wait <= 0 or self._pending_tick is not None:
                return []
            return list(self._last_answer)
        self._tick_vgap = 0.0 if self._last_tick_t is None else t - self._last_tick_t
        if 0.0 < self._tick_vgap < 0.1:
            # The hold of each command is the telemetry period: the median of the last 16 (vehicle time).
            gaps = self._tick_gaps
            gaps.append(self._tick_vgap)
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
        if (self.following and self.estimator.input_known and self._last_cmd_t is not None
                and t - self._last_cmd_t > VEHICLE_LOSS_S):
            # Nothing of ours for longer than the vehicle's offboard-loss timeout (set at start-up): it flies its
            # own failsafe now, not our last command (measured beside ArduCopter ×5: after 0.7 s wall of 4 Hz
            # telemetry the estimate still assumed the last rates, and the flight crashed on resuming).
            self.estimator.input_unknown()
        out += self._watch_innovation(t)
        state = self.estimator.state()
        self.filter.observe(state)
        self.filter.margins = estimation_margins(*self.estimator.std(), self.cfg.est_k, state.dist_std,
                                                 self.estimator.omega_std(), self.estimator.dist_walk())
        if not self.engaged:
            return out
        if self.cfg.lockstep_wait > 0 and self._nominal_stamp < t and self.hold is None:
            # Lockstep: the pilot answers each tick; wait for that nominal before answering.
            self._pending_tick, self._pending_deadline = t, now + self.cfg.lockstep_wait
            return out
        wait = self._nominal_wait(now)
        if wait > 0.0:
            self._pending_tick, self._pending_deadline = t, now + wait
            return out
        return out + self._decide(now)

    def _nominal_wait(self, now: float) -> float:
        """Real time: how long this tick waits for the commander's next nominal (FAST_COMMANDER); 0: not at all."""
        gaps = self._nominal_gaps
        if self.cfg.lockstep_wait > 0 or self.hold is not None or len(gaps) < NOMINAL_GAPS // 2:
            return 0.0
        tick = self.filter.hold / max(self.clock.rate, 1e-3)   # the telemetry period's median, in wall s
        gap = sorted(gaps)[len(gaps) // 2]
        due = self._nominal_wall + gap
        if not 0.0 < gap <= FAST_COMMANDER * tick or due - now > 0.5 * tick:
            return 0.0                       # slower than the telemetry, or the newest is as fresh as it gets
        return max(0.0, min(due + 0.25 * gap, now + 0.5 * tick) - now)

    def wake_by(self) -> float | None:
        """The wall time by which the shell must call :meth:`tick` again (a tick waiting for its nominal)."""
        return self._pending_deadline if self._pending_tick is not None else None

    def _watch_innovation(self, t: float) -> list[Out]:
        """Say when the estimator's innovation leaves what its model expects (INNOVATION_SAY), and when it is back."""
        nis = self.estimator.innovation
        if nis > INNOVATION_SAY:
            self._innovation_calm_since = None
            if not self._innovation_high:
                self._innovation_high = True
                self.counters.innovation_episodes += 1
                return self._say(mavlink.MAV_SEVERITY_WARNING,
                                 f"estimator innovation {nis:.1f}x its expected: the vehicle does not move as the model "
                                 f"says (wind, payload, profile?); margins widened")
            return []
        if self._innovation_high and nis <= GUST_ENTER:
            if self._innovation_calm_since is None:
                self._innovation_calm_since = t
            elif t - self._innovation_calm_since >= INNOVATION_QUIET:
                self._innovation_high = False
                return self._say(mavlink.MAV_SEVERITY_NOTICE, f"estimator innovation back to {nis:.1f}x its expected")
        return []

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
        return t if v is None else min(max(v + self.clock.act_lead(), t), t + MAX_LEAD)

    def _answer(self, now: float) -> list[Out]:
        """Certify the newest nominal on the newest estimate, predicted (under the commands already
        sent) to when this command will act."""
        self._pending_tick = None
        if self.hold == "telemetry" or not self.estimator.ready:
            return []
        if self.rate_low is not None and self.rate_low < RATE_MIN_HZ:
            return self._vehicle_stop()      # too few ticks to keep the promise: the vehicle brakes on its own
        w = self._tick_walls
        if self.cfg.lockstep_wait <= 0 and len(w) >= 2:
            # The gap before the newest tick, the period it implies: in wall time (our own stalls) and in the
            # vehicle's (a rate lowered beside a ×5 SITL: 4 Hz of the vehicle's is 20 Hz of the wall).
            gap = max(w[-1] - w[-2], self._tick_vgap)
            if gap > TICK_GAP_MAX:
                self.counters.gap_skips += 1
                return self._say(mavlink.MAV_SEVERITY_WARNING, f"telemetry gap {gap * 1000:.0f} ms > "
                                 f"{TICK_GAP_MAX * 1000:.0f} ms: not flying on it", key="gap", now=now
                                 ) + self._vehicle_stop()
        t_act = self.act_time(now)
        if self.cfg.lockstep_wait <= 0:
            # A lost command leaves the one before acting a period longer: the switch is late by the hold
            # with the uplink's loss p, E[δt²] = p·T² (measured, netsim, 100 Hz, 10 % of the commands lost:
            # +15 mm outside the lateral set as exact switches; +3 mm with this).
            late = math.sqrt(self.uplink_loss()) * self.filter.hold
            self.estimator.act_sigma = math.hypot(ACT_SIGMA, self.clock.act_jitter(), late)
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

    def _vehicle_stop(self) -> list[Out]:
        """The law cannot be flown on these ticks: ArduCopter gets a zero-velocity target (STOP_PERIOD), which
        its position controller brakes to; PX4 is left to its offboard-loss failsafe, which brakes by itself."""
        if self.dialect != "ardupilot" or not self.following or self._last_tick_t is None:
            return []
        t = self._last_tick_t
        if self._stop_t is not None and t - self._stop_t < STOP_PERIOD:
            return []
        first = self._stop_t is None
        self._stop_t = t
        self.counters.stop_targets += 1
        self.estimator.input_unknown()       # ArduCopter flies its own controller now
        out = [Out(VEHICLE, msg=stop_target(int(round(t * 1000)), self.system_id, COMP_AUTOPILOT))]
        if first:
            out += self._say(mavlink.MAV_SEVERITY_WARNING, "telemetry too sparse to fly the barriers on: "
                             "GUIDED velocity 0 (ArduCopter brakes to a stop)")
        return out

    def _watch_timing(self, now: float) -> list[Out]:
        """The braking hold for a link worse than the loop covers: telemetry late (DELAY_HOLD) or lost
        (LOSS_HOLD, either way); resumed once both stay below their resume levels for TIMING_RESUME s."""
        if self.cfg.lockstep_wait > 0:
            return []
        p95, down, up = self.clock.delay_p95(), self.loss.share(), self.uplink_loss()
        why = None
        if p95 > DELAY_HOLD:
            why = f"telemetry late: delay p95 {p95 * 1000:.0f} ms > {DELAY_HOLD * 1000:.0f} ms"
        elif down > LOSS_HOLD or up > LOSS_HOLD + LOSS_UP_SLACK:
            why = f"link loss {down:.0%} from the vehicle, {up:.0%} to it > {LOSS_HOLD:.0%}"
        if why is not None:
            self._timing_ok_since = None
            if self.hold != "timing":
                self.hold = "timing"
                self._hold_ref = None
                self.counters.timing_holds += 1
                return self._say(mavlink.MAV_SEVERITY_CRITICAL, why + ", more than the loop covers: braking hold")
            return []
        if self.hold == "timing":
            if p95 > DELAY_RESUME or down > LOSS_RESUME or up > LOSS_RESUME + LOSS_UP_SLACK:
                self._timing_ok_since = None
            elif self._timing_ok_since is None:
                self._timing_ok_since = now
            elif now - self._timing_ok_since >= TIMING_RESUME:
                self.hold = None
                return self._say(mavlink.MAV_SEVERITY_NOTICE, f"link back (delay p95 {p95 * 1000:.0f} ms, loss "
                                 f"{down:.0%} / {up:.0%}): resuming")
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
        safe, rec = self.filter.certify(state, nom, self.barriers, self.profile, self.model, margins=self.filter.margins,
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
        self._last_cmd_t = t
        self._stop_t = None                  # flying the law again (after a zero-velocity target, if any)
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
        self.counters.braked += rec.braked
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
    def from_ground(self, msg, raw: bytes, now: float, role: str = COMMANDER, signed: bool = False) -> list[Out]:
        """A message from a ground link: ``role`` COMMANDER (the untrusted offboard app; the default) or GCS (the
        operator); ``signed``: it carried a good signature under our key (mavlink_msgs/signing.py)."""
        mtype = msg.get_type()
        if mtype in PARAM_MSGS and self._params_ours(msg):
            return self._on_param(msg, now, role, signed)
        if mtype in ("COMMAND_LONG", "COMMAND_INT", "SETUP_SIGNING") and self._ours(msg):
            if mtype == "SETUP_SIGNING":       # our key comes from --signing-key, never over a link
                return self._refuse(msg, Verdict(REFUSE, "the companion's key is set with --signing-key only",
                                                 mtype), role, now)
            return [Out(GROUND, msg=command_ack(msg.command, mavlink.MAV_RESULT_UNSUPPORTED,
                                                msg.get_srcSystem(), msg.get_srcComponent()))]
        if role == COMMANDER and not self._for_vehicle(msg):
            self.counters.wrong_target += 1     # one vehicle: the commander talks to it and nobody else
            return self._refuse(msg, Verdict(REFUSE, f"the vehicle is system {self.system_id}",
                                             f"{mtype} for system {msg.target_system}"), role, now)
        goto = (guided_goto(msg) if self.dialect == "ardupilot" and mtype in ("MISSION_ITEM", "MISSION_ITEM_INT")
                else None)
        if goto is not None:
            return self._on_guided_goto(msg, goto, now)
        if (mtype in ("COMMAND_LONG", "COMMAND_INT") and msg.command == mavlink.MAV_CMD_CONDITION_YAW
                and self.dialect == "ardupilot" and isinstance(self.filter.nominal, ReferenceSetpoint)):
            return self._on_condition_yaw(msg, now)
        if mtype in ("COMMAND_LONG", "COMMAND_INT"):
            tail = (msg.param5, msg.param6, msg.param7) if mtype == "COMMAND_LONG" else (msg.x, msg.y, msg.z)
            v = command_verdict(msg.command, (msg.param1, msg.param2, msg.param3, msg.param4, *tail), role,
                                self.vehicle_view(now), mavlink, self.cfg.allow, self.cfg.deny)
        elif mtype == "SET_MODE" and role == COMMANDER and "SET_MODE" not in self.cfg.allow + self.cfg.deny:
            v = mode_verdict(self.dialect, msg.base_mode, msg.custom_mode)
        else:
            v = message_verdict(mtype, role, self.cfg.allow, self.cfg.deny)
        if v.action == REFUSE:
            return self._refuse(msg, v, role, now)
        if mtype == "SET_ATTITUDE_TARGET":
            return self._on_setpoint(msg, now)
        if mtype in ("SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT"):
            return self._on_position_target(msg, now)
        out = [Out(VEHICLE, raw=raw)]
        if (self.engaged and self.filter.state is not None
                and (mtype == "SET_MODE" or (mtype in ("COMMAND_LONG", "COMMAND_INT")
                                             and msg.command == mavlink.MAV_CMD_DO_SET_MODE))):
            # A mode switch right behind the setpoint it needs (MAVSDK: one setpoint, then start() at once) goes
            # after a safe command for it, not before: PX4 takes OFFBOARD only with a setpoint received.  Once,
            # at the switch, even if this tick was answered (the vehicle may not have it yet).
            self._decision_due = False
            out = self._answer(now) + out
        self.counters.to_vehicle += 1
        if mtype == "PARAM_REQUEST_LIST":
            out += self._on_param(msg, now, role, signed)  # the vehicle answers its own, we add ours
        return out

    def _refuse(self, msg, v: Verdict, role: str, now: float) -> list[Out]:
        """Not forwarded: answered as its protocol answers a refusal, said (once a second per kind), counted."""
        mtype = msg.get_type()
        key = v.key or mtype
        self.counters.refuse(key)
        if mtype in BYPASS_SETPOINTS:
            self.counters.refused_bypass += 1
        who = f"{role} {msg.get_srcSystem()}/{msg.get_srcComponent()}"
        # The answer comes from the component addressed (the vehicle's, 1, when it was 0 or 1): the sender's
        # command or upload protocol then ends at once with DENIED instead of retrying into a timeout.
        tc = getattr(msg, "target_component", 0)
        comp = COMP_AUTOPILOT if tc in (0, COMP_AUTOPILOT) else COMP_ONBOARD_COMPUTER
        out = self._say(mavlink.MAV_SEVERITY_WARNING, f"refused {key} from the {who}: {v.reason}",
                        key=f"refused {key}", now=now, component=comp)
        ss, sc = msg.get_srcSystem(), msg.get_srcComponent()
        if mtype in ("COMMAND_LONG", "COMMAND_INT"):
            # Not known yet (no vehicle HEARTBEAT, e.g. just restarted): TEMPORARILY_REJECTED, so that the client
            # retries (MAVSDK and fly do) instead of giving up on a DENIED.
            result = mavlink.MAV_RESULT_TEMPORARILY_REJECTED if v.retry else mavlink.MAV_RESULT_DENIED
            out.append(Out(GROUND, msg=command_ack(msg.command, result, ss, sc), component=comp))
        elif mtype in MISSION_UPLOADS:
            out.append(Out(GROUND, component=comp, msg=mavlink.MAVLink_mission_ack_message(
                ss, sc, mavlink.MAV_MISSION_DENIED, getattr(msg, "mission_type", 0))))
        elif mtype == "PARAM_SET" and self._for_vehicle(msg):
            # PARAM_VALUE with the value in force: the vehicle's own answer to a read of that name.
            out.append(Out(VEHICLE, msg=mavlink.MAVLink_param_request_read_message(
                self.system_id, msg.target_component or COMP_AUTOPILOT, param_id(msg).encode(), -1)))
        return out

    def _setpoint_refusal(self, msg, now: float) -> list[Out] | None:
        """The STATUSTEXT for a setpoint addressed to someone else, or None."""
        if msg.target_system not in (self.system_id, 0) or msg.target_component not in (0, COMP_AUTOPILOT):
            self.counters.wrong_target += 1
            return self._say(mavlink.MAV_SEVERITY_WARNING,
                             f"refused {msg.get_type()} for {msg.target_system}/{msg.target_component}: the "
                             f"vehicle is {self.system_id}/{COMP_AUTOPILOT}", key="target", now=now)
        return None

    def _thrust_refusal(self) -> str | None:
        """Why no safe SET_ATTITUDE_TARGET can be sent yet (the vehicle would misread its thrust), or None."""
        if self.thrust_ok is True:
            return None
        return ("no vehicle HEARTBEAT yet" if self.dialect is None else
                "ArduPilot GUID_OPTIONS bit 3 not confirmed: thrust would be a climb-rate demand")

    def _refuse_setpoint(self, why: str, now: float) -> list[Out]:
        self.counters.refused_setpoint += 1
        return self._say(mavlink.MAV_SEVERITY_WARNING, f"refused setpoint: {why}", key="setpoint", now=now)

    def _on_setpoint(self, msg, now: float) -> list[Out]:
        """SET_ATTITUDE_TARGET: thrust + body rates as the nominal (ignored rate axes are zero, as PX4 takes them),
        or an attitude quaternion with thrust (valid rates as feed-forward) held as the nominal's reference."""
        wrong = self._setpoint_refusal(msg, now)
        if wrong is not None:
            return wrong
        sp = AttitudeTarget.from_msg(msg)
        why = sp.validate(all_or_no_rates=self.dialect == "ardupilot") or self._thrust_refusal()
        if why is None and not sp.thrust_valid:
            why = f"type_mask {sp.type_mask}: thrust ignored (a multicopter's setpoint needs its thrust)"
        if why is not None:
            return self._refuse_setpoint(why, now)
        if sp.attitude_valid:
            ff = tuple(v if sp.rate_valid(i) else None for i, v in enumerate(sp.rates))
            nominal = AttitudeSetpoint(sp.q, sp.thrust, ff, self.profile, self.angle_boost)
        else:
            R33 = self.filter.state.R[2][2] if self.filter.state is not None else 1.0
            nominal = RateCommand(thrust_force(sp.thrust, R33, self.profile, self.angle_boost), *sp.commanded_rates())
        return self._take_nominal(nominal, sp.time_boot_ms / 1000.0, now)

    def _on_position_target(self, msg, now: float, tg: PositionTarget | None = None) -> list[Out]:
        """SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT (or ``tg``, a guided goto's): resolved to LOCAL_NED on the
        estimate (relative and body frames from the vehicle's position and yaw now, global ones from its origin)
        and held as the nominal cascade's reference (law/setpoints.py)."""
        wrong = self._setpoint_refusal(msg, now)
        if wrong is not None:
            return wrong
        tg = PositionTarget.from_msg(msg) if tg is None else tg
        why = self._target_refusal(tg)
        state = self.filter.state
        if why is not None:
            return self._refuse_setpoint(why, now)
        yaw = math.atan2(state.R[1][0], state.R[0][0])
        ref = resolve(tg, state.pos, yaw, self._origin, self._home_alt)
        self.counters.targets += 1
        # ArduCopter flies a position-only target to the end (no GUID_TIMEOUT for it): held until the next setpoint.
        persist = (self.dialect == "ardupilot" and all(p is not None for p in ref.pos)
                   and all(v is None for v in ref.vel + ref.acc))
        return self._take_nominal(ReferenceSetpoint(ref, yaw, self.profile, self.model, persist),
                                  tg.time_boot_ms / 1000.0, now)

    def _target_refusal(self, tg: PositionTarget) -> str | None:
        why = (tg.validate(global_ok=self._origin is not None, origin=self._origin, home_alt=self._home_alt)
               or self._thrust_refusal())
        if why is None and self.filter.state is None:
            why = "no state estimate yet (telemetry): a target is resolved on the vehicle's position"
        return why

    def _on_guided_goto(self, msg, tg: PositionTarget, now: float) -> list[Out]:
        """ArduPilot's guided goto (MISSION_ITEM(_INT) current = 2: MAVProxy's ``guided``, a GCS's "fly here"), from
        either role: not forwarded (the vehicle would fly it outside the filter) but flown as a position-only target,
        held until the next setpoint as ArduCopter holds it; answered with the MISSION_ACK ArduCopter would send."""
        wrong = self._setpoint_refusal(msg, now)
        accepted = wrong is None and self._target_refusal(tg) is None
        out = wrong if wrong is not None else self._on_position_target(msg, now, tg)
        return out + [Out(GROUND, msg=mavlink.MAVLink_mission_ack_message(
            msg.get_srcSystem(), msg.get_srcComponent(),
            mavlink.MAV_MISSION_ACCEPTED if accepted else mavlink.MAV_MISSION_DENIED, getattr(msg, "mission_type", 0)))]

    def _on_condition_yaw(self, msg, now: float) -> list[Out]:
        """MAV_CMD_CONDITION_YAW while a position/velocity target is held (DroneKit's ``condition_yaw`` in GUIDED):
        ArduCopter would turn its own target's heading; here the held reference's yaw is set (param1 degrees,
        absolute, or relative to the vehicle's heading with param4 = 1; param3 −1 turns the relative angle
        counter-clockwise) and the cascade's yaw law turns to it — at its own rate, not param2's."""
        angle, direction, relative = msg.param1, msg.param3, msg.param4
        ack = mavlink.MAV_RESULT_ACCEPTED
        if not (math.isfinite(angle) and math.isfinite(direction) and math.isfinite(relative)) or abs(angle) > 360.0:
            ack = mavlink.MAV_RESULT_DENIED
            out = self._refuse_setpoint(f"CONDITION_YAW angle {angle!r} is not a heading in degrees", now)
        else:
            ref_sp = self.filter.nominal
            state = self.filter.state
            yaw = math.radians(angle)
            if relative >= 0.5 and state is not None:
                yaw = math.atan2(state.R[1][0], state.R[0][0]) + (-yaw if direction < 0 else yaw)
            ref = dataclasses.replace(ref_sp.ref, yaw=yaw, yaw_rate=None)
            self.filter.retarget(dataclasses.replace(ref_sp, ref=ref))
            out = []
        return out + [Out(GROUND, msg=command_ack(msg.command, ack, msg.get_srcSystem(), msg.get_srcComponent()))]

    def _take_nominal(self, nominal, stamp: float, now: float) -> list[Out]:
        """A valid setpoint is the newest nominal: answered now or with the next tick."""
        self.counters.nominal += 1
        self._nominal_stamp = stamp
        if self._nominal_wall is not None:
            self._nominal_gaps.append(now - self._nominal_wall)
            if len(self._nominal_gaps) > NOMINAL_GAPS:
                del self._nominal_gaps[0]
        self._nominal_wall = now
        self.engaged = True
        # The nominal's age is judged on the vehicle's clock: now = the newest telemetry time.
        self.filter.set_nominal(nominal, self._last_tick_t if self._last_tick_t is not None else 0.0)
        if self.cfg.lockstep_wait > 0 and self._pending_tick is not None and stamp < self._pending_tick:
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

    def _params_ours(self, msg) -> bool:
        """A parameter message the companion answers itself: QS_* by name whatever component of the vehicle it
        addresses (MAVProxy with its defaults addresses the autopilot, measured: "Unable to find parameter"), and
        everything addressed to our component."""
        if not self._for_vehicle(msg):
            return False
        mtype, tc = msg.get_type(), msg.target_component
        if mtype == "PARAM_REQUEST_LIST" or (mtype == "PARAM_REQUEST_READ" and msg.param_index >= 0):
            return tc == COMP_ONBOARD_COMPUTER
        return tc == COMP_ONBOARD_COMPUTER or param_id(msg).startswith("QS_")

    def _param_out(self, name: str, comp: int) -> Out:
        """PARAM_VALUE of one of ours: from our component with its index in our list, or, answering for the
        vehicle's component, unindexed (65535) with the vehicle's count so a GCS's bookkeeping of the vehicle's
        list is untouched."""
        names = self.param_names()
        if comp == COMP_ONBOARD_COMPUTER:
            return Out(GROUND, msg=param_value(name, self.get_param(name), names.index(name), len(names)))
        count = self._vehicle_param_count if self._vehicle_param_count is not None else len(names)
        return Out(GROUND, msg=param_value(name, self.get_param(name), 65535, count), component=comp)

    def _announce(self) -> list[Out]:
        """Our parameters as the vehicle's (component 1), after a GCS downloaded the vehicle's list (classic or
        MAVLink FTP): a GCS that keeps parameters per component then finds QS_* where it looks."""
        self._announce_due = False
        return [self._param_out(n, COMP_AUTOPILOT) for n in self.param_names()]

    def _qs_write_refusal(self, role: str, signed: bool) -> str | None:
        if role != GCS:
            return "the barrier parameters are the operator's: write them from a GCS link"
        if self.cfg.param_writes == "signed" and not signed:
            return "unsigned: with a signing key only signed writes change the barriers"
        if self.cfg.param_writes == "none":
            return ("read-only: start the companion with --signing-key FILE (signed writes) "
                    "or --allow-unsigned-params")
        return None

    def _on_param(self, msg, now: float, role: str = GCS, signed: bool = False) -> list[Out]:
        names = self.param_names()
        mtype = msg.get_type()
        comp = COMP_ONBOARD_COMPUTER if msg.target_component == COMP_ONBOARD_COMPUTER else COMP_AUTOPILOT
        if mtype == "PARAM_REQUEST_LIST":
            if msg.target_component != COMP_ONBOARD_COMPUTER:
                # Addressed to the vehicle (forwarded by from_ground): once its PARAM_VALUEs tell its count,
                # ours follow as its component's.
                self._announce_due = True
                if msg.target_component != 0:
                    return []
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
                return self._say(mavlink.MAV_SEVERITY_WARNING, f"no parameter {name or msg.param_index!r}",
                                 key="no parameter", now=now)
            return [self._param_out(name, comp)]
        name = param_id(msg)            # PARAM_SET
        if name not in names:
            self.counters.params_refused += 1
            return self._say(mavlink.MAV_SEVERITY_WARNING, f"no parameter {name!r}", key="no parameter", now=now)
        why = self._qs_write_refusal(role, signed)
        if why is not None:
            self.counters.params_refused += 1
            key = f"PARAM_SET {name}"
            self.counters.refuse(key)
            who = f"{role} {msg.get_srcSystem()}/{msg.get_srcComponent()}"
            return self._say(mavlink.MAV_SEVERITY_WARNING, f"refused {key} from the {who}: {why}",
                             key="refused param", now=now, component=comp) + [self._param_out(name, comp)]
        before = self.barriers.adjustments()
        why = self.set_param(name, float(msg.param_value))
        out = []
        if why:
            self.counters.params_refused += 1
            out += self._say(mavlink.MAV_SEVERITY_WARNING, f"refused {why}", component=comp)
        else:
            self.counters.params_set += 1
            for note in self.barriers.adjustments():
                if note not in before:       # what the new configuration makes the law enforce beyond it
                    out += self._say(mavlink.MAV_SEVERITY_NOTICE, f"adjusted: {note}", component=comp)
        # The protocol answers a PARAM_SET with the value now in force (the old one if refused).
        return out + [self._param_out(name, comp)]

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
        asked = ARDUPILOT_STREAM_HZ * self.clock.rate if self.dialect == "ardupilot" else 0.0
        ref = max(self._best_rate, asked)
        out = []
        low = ref >= 2 * RATE_MIN_HZ and (rate < RATE_LOW_SHARE * ref
                                          or (self.rate_low is not None and rate < RATE_BACK_SHARE * ref))
        if low and now >= self._next_rate_ask:
            self._next_rate_ask = now + RATE_ASK_PERIOD
            if self.rate_low is None:
                out += self._say(mavlink.MAV_SEVERITY_WARNING,
                                 f"telemetry at {rate:.0f} Hz, {'asked' if asked >= self._best_rate else 'was'} "
                                 f"{ref:.0f} Hz: asking the vehicle again")
            # The interval is in the vehicle's time: at a SITL's ×5 the wall rate's 1980 µs was refused ("too fast").
            out += [Out(VEHICLE, msg=mavlink.MAVLink_command_long_message(
                self.system_id, COMP_AUTOPILOT, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, float(mid),
                1e6 * self.clock.rate / ref, 0, 0, 0, 0, 0)) for mid in (30, 32)]   # ATTITUDE, LOCAL_POSITION_NED
        if low:
            if rate < RATE_MIN_HZ and (self.rate_low is None or self.rate_low >= RATE_MIN_HZ):
                out += self._say(mavlink.MAV_SEVERITY_CRITICAL, f"telemetry at {rate:.0f} Hz: not commanding below "
                                 f"{RATE_MIN_HZ:g} Hz (the vehicle's own failsafe holds)")
            self.rate_low = rate
        elif self.rate_low is not None:
            self.rate_low = None
            out += self._say(mavlink.MAV_SEVERITY_NOTICE, f"telemetry back at {rate:.0f} Hz: commanding")
        return out

    def uplink_loss(self) -> float:
        """The share of our frames lost on the way to the vehicle: the TIMESYNC round trips lost, less what the
        vehicle's own frames lose on the way back (sequence gaps); 0 until 20 round trips are resolved."""
        rt = self.clock.round_trip_loss()
        if rt is None:
            return 0.0
        down = min(self.loss.share(), 0.99)
        return min(1.0, max(0.0, 1.0 - (1.0 - rt) / (1.0 - down)))

    def _watch_loss(self, now: float) -> list[Out]:
        """Say when the vehicle's frames go missing on the link (LOSS_WARN), and when they stop."""
        if now < self._next_loss_check:
            return []
        self._next_loss_check = now + LOSS_CHECK
        down, up = self.loss.share(), self.uplink_loss()
        if max(down, up) > LOSS_WARN and not self._loss_said:
            self._loss_said = True
            return self._say(mavlink.MAV_SEVERITY_WARNING,
                             f"link loss {down:.0%} from the vehicle (sequence gaps), {up:.0%} to it (TIMESYNC); "
                             f"delay p95 {self.clock.delay_p95() * 1000:.0f} ms: margins widen with the estimate")
        if max(down, up) < LOSS_WARN / 2 and self._loss_said:
            self._loss_said = False
            return self._say(mavlink.MAV_SEVERITY_NOTICE, f"link loss back to {down:.0%} / {up:.0%}")
        return []

    def tick(self, now: float) -> list[Out]:
        """Call often (every loop turn): heartbeats, barrier values, lockstep deadline, telemetry failsafe."""
        out: list[Out] = self._watch_rate(now) if self.bound else []
        if self.engaged:
            out += self._watch_loss(now)
        if self._last_ftp is not None and now - self._last_ftp > FTP_QUIET:
            self._last_ftp = None            # a MAVLink FTP exchange (a GCS's parameter download) has ended
            if self._vehicle_param_count is not None:
                out += self._announce()
            else:                            # its count first: the vehicle's answer to one read carries it
                self._announce_due = True
                out.append(Out(VEHICLE, msg=mavlink.MAVLink_param_request_read_message(
                    self.system_id, COMP_AUTOPILOT, b"", 0)))
        if self._failsafe_want and now >= self._next_failsafe:
            self._next_failsafe = now + FAILSAFE_RETRY
            self._failsafe_tries += 1
            if self._failsafe_tries <= FAILSAFE_TRIES:
                out += self._failsafe_set()
            else:
                out += self._say(mavlink.MAV_SEVERITY_CRITICAL, "could not set the vehicle's offboard-loss failsafe ("
                                 + ", ".join(self._failsafe_want) + "): if this companion stops, it may coast")
                self._failsafe_want = {}
        if self.bound and self.cfg.lockstep_wait <= 0 and now >= self._next_timesync:
            self._next_timesync = now + TIMESYNC_PERIOD
            sent = self._timesync_sent
            for ts1 in [k for k, w in sent.items() if now - w > TIMESYNC_KEEP]:
                del sent[ts1]
                self.clock.round_trip_lost(now)
            ts1 = max(int(now * 1e9), max(sent, default=0) + 1)
            sent[ts1] = now
            out.append(Out(VEHICLE, msg=mavlink.MAVLink_timesync_message(0, ts1)))
        if self.autopilot is None and now >= self._next_hb_ask:
            # Until the vehicle's HEARTBEAT (its dialect, mode, armed state) nothing can be made safe: ask for one
            # (REQUEST_MESSAGE 0; PX4, ArduPilot and the plant answer) rather than wait up to its 1 s period --
            # a restarted companion is commanding again that much sooner.
            self._next_hb_ask = now + HEARTBEAT_ASK_PERIOD
            out.append(Out(VEHICLE, msg=mavlink.MAVLink_command_long_message(
                self.cfg.vehicle_system or 0, 0, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                float(mavlink.MAVLINK_MSG_ID_HEARTBEAT), 0, 0, 0, 0, 0, 0)))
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
                    ms, f"QS_h_{KIND_CODES[b.kind]}".encode(), f32(b.h))))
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
