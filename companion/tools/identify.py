"""``safety-companion identify``: a vehicle profile from the autopilot's parameters and a short manoeuvre.

1. **Parameters first** (PARAM_REQUEST_READ to component 1, each name asked up to ``PARAM_TRIES`` times
   ``RETRY_S`` wall s apart; an unknown name gets no answer on ArduPilot, so silence = not published):
   ArduPilot ``MOT_THST_HOVER``, ``MOT_THST_EXPO``, ``ATC_INPUT_TC``, ``ATC_RAT_RLL_P`` / ``PIT_P`` / ``YAW_P``;
   PX4 ``MPC_THR_HOVER``, ``THR_MDL_FAC``.  Both autopilots invert their motors' thrust curve with the
   latter (so a SET_ATTITUDE_TARGET's thrust is linear in force): with the base profile's mass, the hover
   throttle t_h gives the total thrust at full throttle, F_max = m g / t_h, written into ``[actuator]``
   (``rotors``: F_max / 4 per rotor) with a linear ``[thrust_curve]``;
   ``ATC_INPUT_TC`` becomes ``[attitude_loop].gain`` = 1 / ATC_INPUT_TC; the rate P gains go in ``source``.
2. **A short, bounded manoeuvre** for what is not published.  Airborne the way ``fly`` gets there
   (:class:`~companion.tools.pilot.Pilot`'s sequences are reused as they are: PX4 setpoints → arm → OFFBOARD;
   ArduPilot GUID_OPTIONS bit 3 → GUIDED → arm → NAV_TAKEOFF), then, answering every telemetry tick:

   * ``settle`` ``SETTLE_S``: the nominal cascade holds the position where identification began;
   * ``hover`` ``HOVER_S``: the same hold, recording the commanded throttle and the vertical acceleration
     (slope of a line fitted to v_z): F_max ≈ m (g + a_up) / mean(curve(throttle) · R33) — a check of the
     thrust curve where it was published, the value itself where it was not;
   * per axis (roll, pitch, yaw): a body-rate doublet +``STEP_RATE`` for ``STEP_S``, −``STEP_RATE`` for
     ``STEP_S`` (the angle comes back to about level), zero rates for ``TAIL_S`` (the other two axes held at
     zero rate, thrust from the cascade's altitude loop), then ``LEVEL_S`` of the cascade's hold;
   * a first-order rate loop Ω̇ = (Ω_cmd − Ω)/τ is fitted per axis to the ATTITUDE rates by output error
     (the model simulated from the measured first rate with the commands in force, exact discretisation, τ by
     golden section on log τ; unlike equation-error least squares on differenced rates, unbiased by telemetry
     noise) → ``[rate_loop].gain`` = 1/τ, with the RMS residual.

   Bounded: from ``hover`` on, a tilt above ``TILT_MAX`` (15°) or a speed above ``SPEED_MAX`` (1 m/s) aborts:
   the cascade holds the position where that happened for ``LEVEL_S`` and identify fails (exit status 1,
   nothing written).  Afterwards the vehicle is left hovering (the setpoint stream stops: PX4's offboard loss
   or ArduPilot's GUID_TIMEOUT levels and holds it); landing it is the operator's.
3. The result is a complete profile TOML (the base profile with what was read or identified replaced), loaded
   back with :func:`~mavlink_msgs.profile.load_profile` before identify says it is done; its ``source`` says
   what came from which parameter and what from which manoeuvre (with the fit residuals).

:class:`Identifier` is sans-I/O like :class:`~companion.tools.pilot.Pilot` (it is one: the sequences, the telemetry
pairing and the heartbeats are the pilot's); :func:`identify` is the thin loop.
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

from mavlink_msgs.dialect import mavlink
from mavlink_msgs.messages import AttitudeTarget, param_id
from mavlink_msgs.profile import Profile, load_profile
from mavlink_msgs.scenario import Initial, Reference, Scenario

from . import pilot as pilot_mod
from ..law.nominal import nominal_command
from ..law.thrust import thrust_command
from .pilot import AUTOPILOT_COMPONENT, DONE, FLYING, Pilot

PARAMS = {
    "ardupilot": ("MOT_THST_HOVER", "MOT_THST_EXPO", "ATC_INPUT_TC", "ATC_RAT_RLL_P", "ATC_RAT_PIT_P", "ATC_RAT_YAW_P"),
    "px4": ("MPC_THR_HOVER", "THR_MDL_FAC"),
}
HOVER_PARAM = {"ardupilot": "MOT_THST_HOVER", "px4": "MPC_THR_HOVER"}
EXPO_PARAM = {"ardupilot": "MOT_THST_EXPO", "px4": "THR_MDL_FAC"}
PARAM_TRIES = 3
RETRY_S = 0.5                 # wall
ARDUPILOT_STREAM_HZ = 100.0   # ATTITUDE and LOCAL_POSITION_NED (ArduPilot streams little by default)

SETTLE_S = 2.0                # vehicle s of position hold before anything is measured
SETTLE_MAX = 20.0             # vehicle s: settle until settled, at most this long
SETTLED_SPEED = 0.3           # m/s
SETTLED_DIST = 0.5            # m from the hold point (settle only)
SETTLED_RATE = 0.1            # rad/s
HOVER_S = 2.0
STEP_RATE = 0.3               # rad/s
STEP_S = 0.3
TAIL_S = 0.3                  # zero rates after the doublet (the decay is in the fit)
LEVEL_S = 1.0                 # position hold between axes (at least; until still, at most LEVEL_MAX)
LEVEL_MAX = 5.0
TILT_MAX = math.radians(15.0)
HOLD_TILT = 0.12              # |R13|, |R23| cap of the hold (about 7 degrees)
SPEED_MAX = 1.0               # m/s
AXES = ("roll", "pitch", "yaw")
TAU_RANGE = (0.005, 2.0)      # s: the fit's bounds


@dataclass
class AxisFit:
    axis: str
    tau: float
    rms: float                # rad/s, measured − model
    samples: int

    @property
    def gain(self) -> float:
        return 1.0 / self.tau


@dataclass
class HoverFit:
    thrust_max: float         # N, total at full throttle, from this hover
    throttle: float           # mean commanded throttle
    a_up: float               # m/s², mean vertical acceleration (up positive)
    samples: int


@dataclass
class Result:
    dialect: str
    params: dict[str, float]
    hover: HoverFit | None
    axes: list[AxisFit]
    profile_data: dict = field(default_factory=dict)


def first_order_sse(tau: float, ts, ys, us) -> float:
    """Σ (y − ŷ)² of Ω̇ = (u − Ω)/τ simulated from y[0], u[i] in force on [t_i, t_i+1)."""
    y_hat = ys[0]
    sse = 0.0
    for i in range(1, len(ts)):
        u = us[i - 1]
        y_hat = u + (y_hat - u) * math.exp(-(ts[i] - ts[i - 1]) / tau)
        d = ys[i] - y_hat
        sse += d * d
    return sse


def fit_first_order(ts, ys, us) -> tuple[float, float]:
    """(τ, RMS residual): output-error least squares, golden section on log τ after a coarse grid."""
    if len(ts) < 5:
        raise ValueError(f"too few samples to fit a rate loop ({len(ts)})")
    lo, hi = math.log(TAU_RANGE[0]), math.log(TAU_RANGE[1])
    grid = [lo + (hi - lo) * k / 40 for k in range(41)]
    costs = [first_order_sse(math.exp(g), ts, ys, us) for g in grid]
    k = min(range(len(grid)), key=costs.__getitem__)
    a, b = grid[max(0, k - 1)], grid[min(len(grid) - 1, k + 1)]
    phi = (math.sqrt(5) - 1) / 2
    c, d = b - phi * (b - a), a + phi * (b - a)
    fc, fd = first_order_sse(math.exp(c), ts, ys, us), first_order_sse(math.exp(d), ts, ys, us)
    for _ in range(60):
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - phi * (b - a)
            fc = first_order_sse(math.exp(c), ts, ys, us)
        else:
            a, c, fc = c, d, fd
            d = a + phi * (b - a)
            fd = first_order_sse(math.exp(d), ts, ys, us)
    tau = math.exp((a + b) / 2)
    return tau, math.sqrt(first_order_sse(tau, ts, ys, us) / (len(ts) - 1))


def line_slope(ts, ys) -> float:
    n = len(ts)
    mt, my = sum(ts) / n, sum(ys) / n
    den = sum((t - mt) ** 2 for t in ts)
    return sum((t - mt) * (y - my) for t, y in zip(ts, ys)) / den if den > 0 else 0.0


def thrust_max_from_hover(mass: float, gravity: float, hover: float, expo: float) -> float:
    """F_max = m g / ((1 − e) t_h + e t_h²): the total thrust at full throttle."""
    if not (0.0 < hover < 1.0):
        raise ValueError(f"hover throttle {hover!r} is not in (0, 1)")
    if not (0.0 <= expo < 1.0):
        raise ValueError(f"thrust curve expo {expo!r} is not in [0, 1)")
    return mass * gravity / ((1.0 - expo) * hover + expo * hover * hover)


def _hover_scenario(base: Profile, altitude: float) -> Scenario:
    """What the pilot flies before identification takes over: hold (0, 0, −altitude) (ArduPilot: the takeoff)."""
    ref = Reference((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, -altitude), 0.0)
    return Scenario("identify", "identification hold", base.name, 1e9, 1, 0.0, Initial(), ref, ())


class Identifier(Pilot):
    """Sans-I/O: :meth:`handle` each decoded message, :meth:`poll` for what to send, :attr:`result` when done."""

    def __init__(self, base: Profile, *, dialect: str = "auto", altitude: float = 5.0, target_system: int = 1,
                 connect_timeout: float = 10.0, telemetry_timeout: float = 3.0, arm_timeout: float = 0.0,
                 now: float = 0.0):
        if dialect not in ("auto", "ardupilot", "px4"):
            raise ValueError(f"dialect must be auto, ardupilot or px4, got {dialect!r}")
        super().__init__(_hover_scenario(base, altitude), base, target_system=target_system,
                         connect_timeout=connect_timeout, telemetry_timeout=telemetry_timeout, now=now,
                         arm_timeout=arm_timeout)
        self.base = base
        self._tlm_timeout = telemetry_timeout
        self.altitude = altitude
        # The hold between measurements: the profile's cascade with its tilt capped well inside TILT_MAX.
        self._control = replace(base.control, tilt_max=min(base.control.tilt_max, HOLD_TILT))
        self.forced_dialect = None if dialect == "auto" else dialect
        self.ap_params: dict[str, float] = {}      # what the autopilot published
        self.param_values: dict[str, float] = {}
        self._param_tries: dict[str, int] = {}
        self._param_next = 0.0
        self._params_done = False
        self._att_stamps: list[int] = []    # newest distinct ATTITUDE stamps (ms): is the stream fast enough?
        self._asks_sent, self._asks_next = 0, 0.0
        self._params_started = False
        self.derived: dict = {}             # what the parameters gave: thrust_max, expo, hover, attitude_gain
        # The manoeuvre.
        self.stage = "wait"                 # wait, settle, hover, <axis>+, <axis>-, <axis>0, <axis>level, done, abort
        self._stage_t = 0.0
        self._plan: list[tuple[str, float]] = []
        self._hold: tuple[float, float, float] | None = None
        self._hold_yaw = 0.0
        self.aborted: str | None = None
        self._att_log: list[tuple[float, tuple[float, float, float]]] = []   # (t, rates) per ATTITUDE
        self._cmd_log: list[tuple[float, tuple[float, float, float]]] = []   # (t, commanded rates)
        self._windows: dict[str, tuple[float, float]] = {}
        self._hover_log: list[tuple[float, float, float, float]] = []        # (t, throttle, vz, R33)
        self.result: Result | None = None

    # -- dialect ---------------------------------------------------------------------------------
    @property
    def px4(self) -> bool:
        if self.forced_dialect is not None:
            return self.forced_dialect == "px4"
        return super().px4

    @property
    def dialect(self) -> str:
        return "px4" if self.px4 else "ardupilot"

    # -- input -----------------------------------------------------------------------------------
    def handle(self, msg, now: float) -> None:
        if self.finished:
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if src == (self.target_system, AUTOPILOT_COMPONENT):
            t = msg.get_type()
            if t == "PARAM_VALUE":
                name = param_id(msg)
                if name in self._param_tries and math.isfinite(msg.param_value):
                    # A REAL32 on the wire: 0.39 arrives as 0.38999998569...; keep what was set.
                    self.param_values[name] = float(f"{msg.param_value:.7g}")
            elif t == "ATTITUDE":
                if not self._att_stamps or msg.time_boot_ms > self._att_stamps[-1]:
                    self._att_stamps.append(msg.time_boot_ms)
                    del self._att_stamps[:-10]
            if t == "ATTITUDE" and self.t0_ms is not None:
                ts = msg.time_boot_ms / 1000.0
                if not self._att_log or ts > self._att_log[-1][0]:
                    self._att_log.append((ts, (msg.rollspeed, msg.pitchspeed, msg.yawspeed)))
        super().handle(msg, now)

    # -- output ----------------------------------------------------------------------------------
    def _stream_asks(self, now: float) -> list:
        """ArduPilot streams little by default: ask for ATTITUDE and LOCAL_POSITION_NED at 100 Hz when they
        come slower than 50 Hz (or not at all after a second), never to a vehicle that is already faster (a
        lockstep plant, whose re-sent tick repeats its stamp, is never slowed down)."""
        if self.dialect != "ardupilot" or self._asks_sent >= 2 or now < self._asks_next:
            return []
        stamps = self._att_stamps
        slow = (not stamps and now - self._start > 1.0) or \
            (len(stamps) >= 6 and (stamps[-1] - stamps[-6]) / 5 > 1000.0 / 50)
        if not slow:
            return []
        self._asks_sent += 1
        self._asks_next = now + 2.0
        self._att_stamps.clear()
        self._note("info", f"asking for ATTITUDE and LOCAL_POSITION_NED at {ARDUPILOT_STREAM_HZ:g} Hz")
        return [mavlink.MAVLink_command_long_message(
            self.target_system, AUTOPILOT_COMPONENT, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
            float(mid), 1e6 / ARDUPILOT_STREAM_HZ, 0, 0, 0, 0, 0)
            for mid in (mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED)]

    def poll(self, now: float) -> list:
        # ArduPilot sends no LOCAL_POSITION_NED before its EKF has an origin: until the first one, the
        # arm timeout (the wait for the EKF) bounds the wait for telemetry too.
        self.telemetry_timeout = self._tlm_timeout if self._lpn is not None else \
            max(self._tlm_timeout, self.arm_timeout)
        if self.phase != pilot_mod.DISCOVER and not self.finished:
            asks = self._stream_asks(now)
        else:
            asks = []
        return asks + self._poll(now)

    def _poll(self, now: float) -> list:
        if self.finished or self.phase == pilot_mod.DISCOVER or self._params_done:
            out = super().poll(now)
            if self.phase == DONE and self.result is None and self.aborted is None:
                try:
                    self._finish()
                except (ValueError, KeyError, ZeroDivisionError) as e:
                    self.phase, self.failed = pilot_mod.FAILED, f"fit failed: {e}"

            return out
        # Parameters before anything else: the pilot flies on the profile they give.
        out: list = []
        if now >= self._next_hb:
            self._next_hb = max(self._next_hb + pilot_mod.HEARTBEAT_S, now)
            out.append(pilot_mod.heartbeat(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                           mavlink.MAV_STATE_ACTIVE))
        if not self._params_started:
            self._params_started = True
            self._param_tries = {n: 0 for n in PARAMS[self.dialect]}
            self._note("info", f"{self.dialect} dialect; reading {', '.join(PARAMS[self.dialect])}")
        if now >= self._param_next:
            pending = [n for n in self._param_tries if n not in self.param_values]
            ask = [n for n in pending if self._param_tries[n] < PARAM_TRIES]
            if not ask:
                self._params_ready(now)
                return out + super().poll(now)
            for n in ask:
                out.append(mavlink.MAVLink_param_request_read_message(self.target_system, AUTOPILOT_COMPONENT,
                                                                      n.encode("ascii"), -1))
                self._param_tries[n] += 1
            self._param_next = now + RETRY_S
        elif all(n in self.param_values for n in self._param_tries):
            self._params_ready(now)
            return out + super().poll(now)
        return out

    def _params_ready(self, now: float) -> None:
        self._params_done = True
        self._last_tick_wall = now
        self.ap_params = dict(self.param_values)
        got = ", ".join(f"{k} {v:g}" for k, v in sorted(self.ap_params.items())) or "none"
        missing = [n for n in self._param_tries if n not in self.ap_params]
        self._note("info", f"parameters: {got}" + (f"; not published: {', '.join(missing)}" if missing else ""))
        self.derived = derive_from_params(self.base, self.dialect, self.ap_params)
        self.profile = profile_with(self.base, self.derived)
        self._control = replace(self.profile.control, tilt_max=min(self.profile.control.tilt_max, HOLD_TILT))
        if "thrust_max" in self.derived:
            self._note("info", f"thrust at full throttle {self.derived['thrust_max']:.2f} N "
                       f"(hover {self.derived['hover']:g}, expo {self.derived['expo']:g}, mass {self.base.frame.mass:g} kg)")

    # -- the manoeuvre ---------------------------------------------------------------------------
    def _answer(self, ms: int, confirmed: bool, now: float, out: list) -> None:
        if ms == self._last_ms:
            super()._answer(ms, confirmed, now, out)      # a lockstep plant's re-send: the same answer
            return
        if self.phase == FLYING and self.t0_ms is None and confirmed:
            self.t0_ms = ms
            self._begin(ms)
        if self.t0_ms is None:
            # Pre-roll (PX4: the setpoint stream before OFFBOARD): hold where the vehicle is if it is
            # flying, else climb to the altitude asked.
            s = self._state()
            if self._hold is None:
                self._hold = s.pos if s.pos[2] < pilot_mod.AIRBORNE_Z else (s.pos[0], s.pos[1], -self.altitude)
                self._hold_yaw = math.atan2(s.R[1][0], s.R[0][0])
            self._command_hold(ms, s, None, out)
            return
        t = (ms - self.t0_ms) / 1000.0
        self.t = t
        s = self._state()
        while self.stage != "done" and t - self._stage_t >= self._stage_len() - 1e-9:
            if self.stage == "settle" and t < SETTLE_MAX and not self._settled(s, True):
                break                             # still getting there (a climb, a gust): hold longer
            if self.stage.endswith("level") and t - self._stage_t < LEVEL_MAX and not self._settled(s, False):
                break                             # not still yet: the next doublet waits
            self._next_stage(t)
        if self.finished:
            return
        if self.stage == "done":
            self.phase = DONE
            return
        tilt = math.acos(max(-1.0, min(1.0, s.R[2][2])))
        speed = math.sqrt(sum(v * v for v in s.vel))
        if self.stage not in ("settle", "abort") and (tilt > TILT_MAX or speed > SPEED_MAX):
            why = (f"tilt {math.degrees(tilt):.1f} deg > {math.degrees(TILT_MAX):g}" if tilt > TILT_MAX else
                   f"speed {speed:.2f} m/s > {SPEED_MAX:g}")
            self.aborted = f"aborted in {self.stage} at t={t:.2f} s: {why}; levelling"
            self._note("warn", self.aborted)
            self._hold = s.pos
            self.stage, self._stage_t = "abort", t
        thrust = self._command_hold(ms, s, self._step(), out)
        if self.stage == "hover":
            self._hover_log.append((s.t, thrust, s.vel[2], s.R[2][2]))

    def _command_hold(self, ms: int, s, step, out: list) -> float:
        """The cascade's hold of :attr:`_hold` (gentle: tilt capped at HOLD_TILT), its rates replaced by a
        step's on one axis (and zero on the others) when ``step`` = (axis, sign) has an axis; the throttle."""
        cmd = nominal_command(s, self._hold, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), self._hold_yaw, self._control,
                              self.model, self.profile.actuator.thrust_max)
        rates = (cmd.p, cmd.q, cmd.r)
        if step is not None and step[0] is not None:
            rates = tuple(step[1] * STEP_RATE if i == step[0] else 0.0 for i in range(3))
        thrust = thrust_command(cmd.F, s.R[2][2], self.profile, angle_boost=not self.px4)
        sp = AttitudeTarget.rates_thrust(*rates, thrust, time_boot_ms=ms, target_system=self.target_system,
                                         target_component=AUTOPILOT_COMPONENT).to_msg()
        out.append(sp)
        self._cmd_log.append((ms / 1000.0, rates))
        self._last_ms, self._last_sp = ms, sp
        if self._stream_start_ms is None:
            self._stream_start_ms = ms
        self.ticks_answered += 1
        self.commands_sent += 1
        return thrust

    def _begin(self, ms: int) -> None:
        s = self._state()
        if self._hold is None:                    # ArduPilot: where the takeoff got to (PX4: the pre-roll's)
            self._hold = s.pos
        self._hold_yaw = math.atan2(s.R[1][0], s.R[0][0])
        self._plan = [("settle", SETTLE_S), ("hover", HOVER_S)]
        for a in AXES:
            self._plan += [(f"{a}+", STEP_S), (f"{a}-", STEP_S), (f"{a}0", TAIL_S), (f"{a}level", LEVEL_S)]
        self.stage, self._stage_t = "settle", 0.0
        self._note("info", f"identifying from {-s.pos[2]:.2f} m: hold {SETTLE_S:g} s, hover {HOVER_S:g} s, then "
                   f"±{STEP_RATE:g} rad/s body-rate doublets of {STEP_S:g} s on {', '.join(AXES)}")

    def _settled(self, s, at_hold: bool) -> bool:
        speed = math.sqrt(sum(v * v for v in s.vel))
        rates = math.sqrt(sum(w * w for w in s.omega))
        return speed < SETTLED_SPEED and rates < SETTLED_RATE and \
            (not at_hold or math.dist(s.pos, self._hold) < SETTLED_DIST)

    def _stage_len(self) -> float:
        if self.stage == "abort":
            return LEVEL_S
        return dict(self._plan).get(self.stage, 0.0) if self.stage != "wait" else math.inf

    def _next_stage(self, t: float) -> None:
        if self.stage == "abort":
            self.stage = "done"
            self._fail(self.aborted)
            return
        names = [n for n, _ in self._plan]
        i = names.index(self.stage)
        t0 = self.t0_ms / 1000.0
        end = self._stage_t + dict(self._plan)[self.stage]
        if self.stage.endswith("+"):
            self._windows[self.stage[:-1]] = (t0 + self._stage_t, math.nan)
        elif self.stage.endswith("0"):
            a = self.stage[:-1]
            self._windows[a] = (self._windows[a][0], t0 + end)
        self._stage_t = t if self.stage.endswith("level") or self.stage == "settle" else end
        if i + 1 >= len(names):
            self.stage = "done"
        else:
            self.stage = names[i + 1]
            if self.stage.endswith("level"):
                self._hold = self._state().pos     # level where the doublet left it: no flight back
            if self.stage.endswith("+"):
                self._note("info", f"t={t:.2f} s: {self.stage[:-1]} rate doublet")

    def _step(self) -> tuple[int | None, float]:
        st = self.stage
        for i, a in enumerate(AXES):
            if st == f"{a}+":
                return i, 1.0
            if st == f"{a}-":
                return i, -1.0
            if st == f"{a}0":
                return i, 0.0
        return None, 0.0

    # -- results ---------------------------------------------------------------------------------
    def _finish(self) -> None:
        fits = []
        for i, a in enumerate(AXES):
            t_a, t_b = self._windows[a]
            samples = [(t, r[i]) for t, r in self._att_log if t_a - 1e-6 <= t <= t_b + 1e-6]
            ts = [t for t, _ in samples]
            ys = [y for _, y in samples]
            us = [self._cmd_at(t)[i] for t in ts]
            tau, rms = fit_first_order(ts, ys, us)
            fits.append(AxisFit(a, tau, rms, len(ts)))
            self._note("info", f"{a}: tau {tau * 1000:.1f} ms -> rate gain {1 / tau:.2f} 1/s "
                       f"(RMS residual {rms:.4f} rad/s on {len(ts)} samples)")
        hover = None
        if len(self._hover_log) >= 10:
            ts = [h[0] for h in self._hover_log]
            a_up = -line_slope(ts, [h[2] for h in self._hover_log])
            curve = self.profile.thrust_curve
            mean_c = sum(curve.to_newtons(h[1], 1.0) * h[3] for h in self._hover_log) / len(self._hover_log)
            f = self.base.frame
            thr = sum(h[1] for h in self._hover_log) / len(self._hover_log)
            hover = HoverFit(f.mass * (f.gravity + a_up) / mean_c, thr, a_up, len(ts))
            self._note("info", f"hover: mean throttle {thr:.4f}, a_up {a_up:+.3f} m/s^2 -> thrust at full throttle "
                       f"{hover.thrust_max:.2f} N")
        self.result = Result(self.dialect, dict(self.ap_params), hover, fits)

    def _cmd_at(self, t: float) -> tuple[float, float, float]:
        """The commanded rates in force at vehicle time t (the newest stamped at or before t)."""
        best = (0.0, 0.0, 0.0)
        lo, hi = 0, len(self._cmd_log)
        while lo < hi:                       # bisect on the stamps
            mid = (lo + hi) // 2
            if self._cmd_log[mid][0] <= t + 1e-9:
                lo = mid + 1
            else:
                hi = mid
        if lo > 0:
            best = self._cmd_log[lo - 1][1]
        return best


# -- profiles ------------------------------------------------------------------------------------

def derive_from_params(base: Profile, dialect: str, params: dict[str, float]) -> dict:
    """What the published parameters give (keys: hover, expo, thrust_max, attitude_gain), with their sources."""
    out: dict = {"sources": []}
    hp, ep = HOVER_PARAM[dialect], EXPO_PARAM[dialect]
    # Both autopilots invert their motors' thrust curve with this parameter (ArduPilot
    # AP_MotorsMulticopter::apply_thrust_curve_and_volt_scaling, PX4's THR_MDL_FAC), so the thrust a
    # SET_ATTITUDE_TARGET carries is linear in force: the curve is recorded, not applied.
    if ep in params:
        out["sources"].append(f"motor curve {ep} {params[ep]:g} (inverted by the autopilot: thrust is linear)")
    if hp in params and 0.0 < params[hp] < 1.0:
        out["hover"] = params[hp]
        out["expo"] = 0.0
        out["thrust_max"] = thrust_max_from_hover(base.frame.mass, base.frame.gravity, params[hp], 0.0)
        out["sources"].append(f"thrust at full throttle {out['thrust_max']:.2f} N = m g / t_h "
                              f"from {hp} {params[hp]:g} and the base mass {base.frame.mass:g} kg")
    tc = params.get("ATC_INPUT_TC")
    if dialect == "ardupilot" and tc is not None and tc > 0:
        out["attitude_gain"] = 1.0 / tc
        out["sources"].append(f"attitude loop {1 / tc:.2f} 1/s = 1/ATC_INPUT_TC {tc:g}")
    rec = [f"{n} {params[n]:g}" for n in ("ATC_RAT_RLL_P", "ATC_RAT_PIT_P", "ATC_RAT_YAW_P") if n in params]
    if rec:
        out["sources"].append("for the record " + ", ".join(rec))
    return out


def profile_with(base: Profile, derived: dict, thrust_max: float | None = None,
                 rate_gain: tuple[float, float, float] | None = None) -> Profile:
    """The base profile with a thrust curve, full-throttle thrust, attitude gain and rate gains replaced."""
    return load_data(profile_data(base, derived, thrust_max, rate_gain, name=base.name, source=base.source))


def profile_data(base: Profile, derived: dict, thrust_max: float | None = None,
                 rate_gain: tuple[float, float, float] | None = None, *, name: str, source: str) -> dict:
    """A profile as the TOML schema's tables (mavlink_msgs/profile.py), from ``base`` with replacements."""
    f, ac, n, c, p = base.frame, base.actuator, base.noise, base.control, base.poles
    fmax = thrust_max if thrust_max is not None else derived.get("thrust_max", ac.thrust_max)
    expo = derived.get("expo", base.thrust_curve.expo if base.thrust_curve.kind == "expo" else 0.0)
    if ac.model == "rotors":
        actuator = {"model": "rotors", "rotor_thrust_max": fmax / 4.0, "yaw_moment_ratio": ac.yaw_moment_ratio}
    else:
        actuator = {"model": "ideal", "thrust_max": fmax, "torque_max": list(ac.torque_max)}
    curve = {"kind": "expo", "expo": expo} if expo > 0 else {"kind": "linear"}
    return {
        "name": name, "source": source,
        "frame": {"mass": f.mass, "gravity": f.gravity, "arm_length": f.arm_length, "inertia": list(f.inertia),
                  "kf": f.kf, "kw": f.kw},
        "actuator": actuator,
        "thrust_curve": curve,
        "rate_loop": {"gain": list(rate_gain if rate_gain is not None else base.rate_gain)},
        "attitude_loop": {"gain": derived.get("attitude_gain", base.attitude_gain)},
        "noise": {"position": n.position, "velocity": n.velocity, "attitude": n.attitude, "rates": n.rates},
        "control": {"kp": list(c.kp), "kd": list(c.kd), "attitude_p": c.attitude_p, "yaw_p": c.yaw_p,
                    "tilt_max": c.tilt_max},
        "poles": {k: list(getattr(p, k)) for k in ("altitude_position", "altitude_velocity", "altitude_combined",
                                                   "lateral_position", "lateral_velocity", "tilt")},
    }


def load_data(data: dict) -> Profile:
    from mavlink_msgs.profile import _parse
    return _parse(data, "identified profile")


def _toml_value(v) -> str:
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        x = float(v)
        if not math.isfinite(x):
            raise ValueError(f"not a finite number: {v!r}")
        return repr(x)                       # shortest round-trip form: the file loads back exactly
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")


def to_toml(data: dict, header: str = "") -> str:
    lines = [f"# {ln}" for ln in header.splitlines()]
    for k, v in data.items():
        if not isinstance(v, dict):
            lines.append(f"{k} = {_toml_value(v)}")
    for k, v in data.items():
        if isinstance(v, dict):
            lines += ["", f"[{k}]"] + [f"{kk} = {_toml_value(vv)}" for kk, vv in v.items()]
    return "\n".join(lines) + "\n"


def result_profile(ident: Identifier, name: str) -> tuple[dict, str]:
    """(profile data, source text) of a finished identification."""
    res = ident.result
    base = ident.base
    derived = ident.derived
    sources = [f"safety-companion identify on the {res.dialect} vehicle, base profile {base.name!r} "
               f"(frame, noise, control and poles from it)"]
    sources += [f"{s} (parameter)" for s in derived.get("sources", [])]
    thrust_max = None
    if res.hover is not None:
        h = res.hover
        if "thrust_max" in derived:
            dev = (h.thrust_max / derived["thrust_max"] - 1.0) * 100.0
            sources.append(f"check: a {HOVER_S:g} s level hover at mean throttle {h.throttle:.4f} "
                           f"(a_up {h.a_up:+.3f} m/s^2) gives {h.thrust_max:.2f} N at full throttle, "
                           f"{dev:+.1f} % from the parameters'")
        else:
            thrust_max = round(h.thrust_max, 3)
            sources.append(f"thrust at full throttle {h.thrust_max:.2f} N identified from a {HOVER_S:g} s level hover "
                           f"(mean throttle {h.throttle:.4f}, a_up {h.a_up:+.3f} m/s^2, m g/(curve(throttle) R33))")
    gains = tuple(round(a.gain, 3) for a in res.axes)
    sources.append("rate loop identified from +/-" f"{STEP_RATE:g} rad/s body-rate doublets of {STEP_S:g} s per axis, "
                   "first-order output-error fit on ATTITUDE rates: " +
                   ", ".join(f"{a.axis} tau {a.tau * 1000:.1f} ms (gain {a.gain:.2f} 1/s, RMS residual "
                             f"{a.rms:.4f} rad/s, {a.samples} samples)" for a in res.axes))
    source = "; ".join(sources)
    data = profile_data(base, derived, thrust_max, gains, name=name, source=source)
    return data, source


def identify(ident: Identifier, link, out_path: Path, name: str, *, err=sys.stderr, quiet: bool = False) -> int:
    """Run ``ident`` over ``link`` (owned by the caller) until it finishes; write the profile; the exit status."""
    def flush():
        for kind, text in ident.pop_notes():
            if kind == "warn":
                print(f"identify: warning: {text}", file=err, flush=True)
            elif not quiet and kind != "progress":
                print(f"identify: {text}", file=err, flush=True)
    if not pilot_mod.drive(ident, link, flush):
        print("identify: interrupted; nothing written (the vehicle's setpoint timeout will level it)", file=err)
        return 130
    if ident.failed or ident.result is None:
        print(f"identify: failed ({ident.failed or ident.phase}); nothing written", file=err, flush=True)
        return 1
    data, _ = result_profile(ident, name)
    header = (f"Vehicle profile written by safety-companion identify ({time.strftime('%Y-%m-%d %H:%M:%S')}).\n"
              "What was read from which parameter and identified from which manoeuvre: see source.")
    out_path.write_text(to_toml(data, header))
    prof = load_profile(str(out_path))
    print(f"identify: wrote {out_path} (profile {prof.name!r}: rate gain "
          f"{', '.join(f'{g:.2f}' for g in prof.rate_gain)} 1/s, thrust at full throttle {prof.actuator.thrust_max:.2f} N, "
          f"hover throttle {prof.hover_thrust:.4f}, attitude gain {prof.attitude_gain:.2f} 1/s); the vehicle is left "
          f"hovering", file=err, flush=True)
    return 0
