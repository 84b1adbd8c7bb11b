"""``safety-companion run``: the UDP shell around :class:`companion.runtime.core.CompanionCore`.

One loop, no threads: wait until a socket is readable (or the next periodic duty is due), drain
every link completely (``Link.recv``), hand each message to the core, send what it returns, and
let the core do its periodic work.  The companion's own messages go out from the vehicle's system
id and component 191; forwarded bytes go out exactly as they came in.

Config file (``--config FILE``, TOML; strict)::

    [companion]
    cmd_timeout = 0.5        # s of vehicle time without a nominal -> braking hold (QS_CMD_TMO)
    tlm_timeout = 0.5        # s of wall time without telemetry -> blind level hold (QS_TLM_TMO)
    lockstep_wait = 0.0      # s to wait for each tick's nominal when the plant runs in lockstep
    allow = []               # what the policy refuses but this vehicle needs, by message or MAV_CMD_* name,
                             # e.g. ["MANUAL_CONTROL", "VISION_POSITION_ESTIMATE", "MAV_CMD_DO_REPOSITION"]
    deny = []                # what it allows but this operator refuses, e.g. ["MAV_CMD_NAV_RETURN_TO_LAUNCH"]

    [[barrier]]              # as in scenario files (mavlink_msgs/scenario.py)
    kind = "lateral_position"
    center = [0, 0]
    limit = [2, 2]
"""
from __future__ import annotations

import os
import struct
import sys
import time
import tomllib
from pathlib import Path

from mavlink_msgs.attitude import rotmat_to_euler
from mavlink_msgs.dialect import COMP_AUTOPILOT, COMP_ONBOARD_COMPUTER, mavlink
from mavlink_msgs.link import Link, frame, routable_frames, wait_any
from mavlink_msgs.profile import ProfileError, _num, check_keys
from mavlink_msgs.tlog import TlogWriter

from ..law.config import KIND_CODES, BarrierSet
from .core import BYPASS_SETPOINTS, GROUND, STATUSTEXT_MIN_GAP, VEHICLE, CompanionCore, CoreConfig
from .policy import COMMANDER, GCS, allow_error

DEFAULT_VEHICLE = "udpout:127.0.0.1:14560"     # the bundled plant's default (udpin:127.0.0.1:14560)
DEFAULT_COMMANDER = "udpout:127.0.0.1:14540"   # like PX4 SITL: MAVSDK listens on 14540
DEFAULT_GCS = "udpout:127.0.0.1:14550"         # QGroundControl / MAVProxy listen on 14550
REPORT_PERIOD = 5.0
# Bounded work per wake-up, vehicle first: the vehicle link is drained completely, each ground link for at
# most GROUND_BATCH datagrams (the rest wait for the next turn, or the kernel drops them).  Draining a
# 50,000-datagram flood on a ground socket in one turn stalled the loop 857 ms: a false "telemetry silent".
GROUND_BATCH = 64
# The vehicle link too is read at most VEHICLE_BATCH datagrams a turn (the rest on the next, at once): a companion
# behind a ×5 SITL on a loaded machine drained whole seconds of telemetry per turn and so decided 1-5 times a
# second (measured beside ArduCopter: 19 safe commands for 1,211 nominals), and the turn's own length read as
# "telemetry silent".
VEHICLE_BATCH = 256
# Read by the core before anything is forwarded: TIMESYNC (111), whose answers to our own requests stay with us.
ROUTE_KEEP = frozenset({mavlink.MAVLINK_MSG_ID_TIMESYNC})
BAD_INPUT_KINDS = ("bad_data", "truncated", "unknown", "foreign", "bad_signature", "replayed", "unsigned")


def load_config(path: str | None) -> tuple[CoreConfig, tuple]:
    """(core config, barrier configs) from a config file; defaults without one.  Every ProfileError
    names the file and the key (``cfg.toml [companion].cmd_timeout: must be > 0, got -1``)."""
    from mavlink_msgs.scenario import parse_barriers

    if path is None:
        return CoreConfig(), ()
    p = Path(path)
    if not p.is_file():
        raise ProfileError(f"config {path!r}: no such file")
    try:
        data = tomllib.loads(p.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ProfileError(f"{path}: not valid TOML: {e}") from None
    check_keys(path, data, set(), {"companion", "barrier"})
    c = data.get("companion", {})
    w = f"{path} [companion]"
    check_keys(w, c, set(), {"cmd_timeout", "tlm_timeout", "lockstep_wait", "allow", "deny"})
    allow, deny = c.get("allow", []), c.get("deny", [])
    for key, names in (("allow", allow), ("deny", deny)):
        why = allow_error(names, mavlink)
        if why:
            raise ProfileError(f"{w}.{key}: {why}")
    cfg = CoreConfig(_num(f"{w}.cmd_timeout", c.get("cmd_timeout", 0.5), positive=True),
                     _num(f"{w}.tlm_timeout", c.get("tlm_timeout", 0.5), positive=True),
                     _num(f"{w}.lockstep_wait", c.get("lockstep_wait", 0.0), nonneg=True), tuple(allow), tuple(deny))
    return cfg, parse_barriers(data.get("barrier", []), path)


class CompanionProcess:
    def __init__(self, core: CompanionCore, vehicle: str, commander: str, gcs: list[str], *, log=print,
                 tlog: str | None = None, records: str | None = None, signing_key: bytes | None = None,
                 require_signed_commander: bool = False, require_signed_vehicle: bool = False):
        self.core = core
        core.defer = True           # one decision per wake-up, after every link is drained (core.decide)
        # Every frame the companion receives or sends, both directions, as MAVProxy's .tlog does.
        self.tlog = TlogWriter(tlog) if tlog else None
        self.records = RecordLog(records) if records else None
        sid = core.system_id
        # With a key every link checks the signatures it receives (bad or replayed frames are dropped and
        # counted) and everything we send is signed: one encoder, one sequence and one signing timestamp.
        self.vehicle = Link(vehicle, sid, COMP_ONBOARD_COMPUTER, signing_key=signing_key, link_id=0,
                            require_signed=require_signed_vehicle)
        self.ground = [Link(c, sid, COMP_ONBOARD_COMPUTER, signing_key=signing_key, link_id=i + 1,
                            require_signed=require_signed_commander and i == 0)
                       for i, c in enumerate([commander, *gcs])]
        self.roles = [COMMANDER] + [GCS] * len(gcs)   # the first ground link is the commander's
        self.encoder = self.vehicle.encoder        # one sequence for all our own messages
        self.log = log
        self._next_report = 0.0
        self._bad_said = dict.fromkeys(BAD_INPUT_KINDS, 0)
        self._next_bad_say = 0.0
        self.encode_errors = 0
        self.handler_errors = 0
        self.safe_send_failures = 0         # safe commands the vehicle link's socket refused (said, not only counted)
        self._next_send_say = 0.0
        self._commanding_said = False
        self._to_ground: list[bytes] = []   # this wake-up's frames for the ground links (flush_ground)
        self.running = True

    def dispatch(self, outs) -> None:
        """Send the core's outputs: to the vehicle at once; to the ground into ``_to_ground``, sent together by
        :meth:`flush_ground` (one datagram per ground link where they fit, not one per forwarded frame)."""
        for o in outs:
            try:
                data = out_bytes(self.core, self.encoder, o)
            except (struct.error, OverflowError, ValueError) as e:
                # Nothing we send may crash us: say what could not be packed and go on.
                self.encode_errors += 1
                self.log(f"[companion] could not encode {o.msg.get_type()}: {e}", file=sys.stderr)
                continue
            if self.tlog and o.msg is not None:
                self.tlog.write(data)
            if o.to == VEHICLE:
                if not self.vehicle.send_bytes(data) and o.msg is not None \
                        and o.msg.get_type() == "SET_ATTITUDE_TARGET":
                    self._safe_send_failed()
            else:
                self._to_ground.append(data)

    def flush_ground(self) -> None:
        if self._to_ground:
            frames, self._to_ground = self._to_ground, []
            for g in self.ground:
                g.send_frames(frames)

    def _safe_send_failed(self) -> None:
        """A safe command the socket would not take: the vehicle keeps flying its previous one, so say it (at most
        once a second, with the count since the last time said)."""
        self.safe_send_failures += 1
        now = time.monotonic()
        if now >= self._next_send_say:
            self._next_send_say = now + 1.0
            self.log(f"[companion] could not send a safe command to the vehicle ({self.vehicle.last_send_error}); "
                     f"{self.safe_send_failures} failed so far", file=sys.stderr)

    def step(self, timeout: float = 0.01) -> None:
        links = [self.vehicle, *self.ground]
        due = self.core.wake_by()
        if due is not None:                    # a tick waiting for its nominal must not outwait its deadline
            timeout = min(timeout, max(0.0, due - time.monotonic()))
        ready = wait_any(links, timeout)       # only those are read: an empty recv costs a raised exception each
        now = time.monotonic()
        tlog = self.tlog
        dgrams = self.vehicle.recv_datagrams(VEHICLE_BATCH) if self.vehicle in ready else []
        routed = self._route_vehicle(dgrams)
        for data, addr in dgrams:
            for r in self.vehicle.decode(data, addr, []):
                if tlog:
                    tlog.write(r.raw)
                self.dispatch(self._guarded(self.core.from_vehicle, r, now, r.raw in routed))
                if self.vehicle.locked is None and self.core.bound and r.msg.get_type() == "HEARTBEAT" \
                        and r.msg.get_srcSystem() == self.core.system_id \
                        and r.msg.get_srcComponent() == COMP_AUTOPILOT and r.addr is not None:
                    self.vehicle.lock(r.addr)   # a udpin vehicle link: from now on only the vehicle's address
        for g, role in zip(self.ground, self.roles):
            if g not in ready:
                continue
            for r in g.recv(GROUND_BATCH):
                if tlog:
                    tlog.write(r.raw)
                self.dispatch(self._guarded(self.core.from_ground, r, now, role, r.signed))
        # What else goes to the ground (frames forwarded after decoding, our own messages) before the decision,
        # together: a commander answering this telemetry waits for it, and a send that wakes it costs ~20-60 µs.
        self.flush_ground()
        self.dispatch(self.core.decide(time.monotonic()))
        self.dispatch(self.core.tick(time.monotonic()))
        if not self._commanding_said and self.core.counters.safe_sent:
            self._commanding_said = True      # the start-up figure an operator restarting us wants
            self.log(f"[companion] commanding: first safe command {since_launch():.2f} s after launch",
                     file=sys.stderr)
        self._say_bad_input(now)
        for text in self.core.notes:                 # the operator reads what the GCS reads
            self.log(f"[companion] {text}", file=sys.stderr)
        self.core.notes.clear()
        if self.core.new_records:
            if self.records:
                for rec, hold, state in self.core.new_records:
                    self.records.write(rec, hold, state)
            self.core.new_records.clear()
        self.flush_ground()
        if now >= self._next_report:
            self._next_report = now + REPORT_PERIOD
            self.report()

    def _route_vehicle(self, dgrams) -> set[bytes]:
        """Forward the bound vehicle's frames on a header peek, before anything is decoded (issue 14: routed as
        raw bytes, decoded only where something needs it): the ground's telemetry does not wait for our parsing,
        the estimator or the decision.  Exactly the frames the core would forward (CompanionCore.from_vehicle):
        the bound system's, good CRC, in the dialect, TIMESYNC aside (our own requests' answers stay here).  With
        a signing key, signed frames are checked first (decoded); a vehicle link that requires signatures, or a
        TCP one (stream reassembly), is not routed on a peek at all: there the core forwards after decoding, as
        before.  Returns the frames routed (the core is told, and does not again)."""
        v = self.vehicle
        if not dgrams or not self.core.bound or v.require_signed or v.kind.startswith("tcp"):
            return set()
        routed: list[bytes] = []
        for data, _addr in dgrams:
            frames = routable_frames(data, self.core.system_id, ROUTE_KEEP, unsigned_only=v.signatures is not None)
            if frames is None:
                return set()                 # no compiled codec: the core forwards what it decodes
            routed += frames
        self._to_ground += routed
        self.flush_ground()
        return set(routed)

    def _guarded(self, handler, r, now: float, *args) -> list:
        """One message through the core.  A message the core fails on (a bug, or input nobody foresaw) is
        dropped, not forwarded, and said; the loop goes on (measured: NaN command parameters once ended it)."""
        try:
            return handler(r.msg, r.raw, now, *args)
        except Exception as e:       # noqa: BLE001 -- the safety loop must outlive any one message
            self.handler_errors += 1
            text = f"dropped {r.msg.get_type()} from {r.msg.get_srcSystem()}/{r.msg.get_srcComponent()}: " \
                   f"{type(e).__name__}: {e}"
            self.log(f"[companion] {text}", file=sys.stderr)
            return self.core._say(mavlink.MAV_SEVERITY_ERROR, text, key="handler error", now=now)

    def _say_bad_input(self, now: float) -> None:
        """Malformed input (garbage, CRC errors, truncated frames) never reaches the core: say so on
        the ground when it grows, at most once a second."""
        if now < self._next_bad_say:
            return
        self._next_bad_say = now + STATUSTEXT_MIN_GAP       # looked at once a second, said when it grew
        b = self.bad_input()
        if b != self._bad_said:
            self._bad_said = b
            self.dispatch(self.core._say(mavlink.MAV_SEVERITY_WARNING, "input dropped: " + _bad_text(b)))

    def bad_input(self) -> dict[str, int]:
        links = [self.vehicle, *self.ground]
        return {k: sum(getattr(l.stats, k) for l in links)
                for k in BAD_INPUT_KINDS}

    def report(self) -> None:
        c = self.core.counters
        b = self.bad_input()
        self.log(f"[companion] safe sent {c.safe_sent}, nominal {c.nominal}, intervened {c.intervened}, "
                 f"infeasible {c.infeasible}, braked {c.braked}, holds {c.holds}/{c.blind_holds} blind, refused: bypass "
                 f"{c.refused_bypass} setpoint {c.refused_setpoint} target {c.wrong_target} policy "
                 f"{c.refusals()} foreign system {c.foreign_system}; dropped: {_bad_text(b)}"
                 + (f"; handler errors {self.handler_errors}" if self.handler_errors else "")
                 + (f"; encode errors {self.encode_errors}" if self.encode_errors else "")
                 + (f"; safe commands not sent {self.safe_send_failures}" if self.safe_send_failures else "")
                 + (f"; innovation episodes {c.innovation_episodes}" if c.innovation_episodes else "")
                 + ("; refusals: " + ", ".join(f"{k} {n}" for k, n in sorted(c.refused.items())) if c.refused else ""),
                 file=sys.stderr)

    def run(self) -> None:
        try:
            while self.running:
                self.step()
        finally:
            self.report()
            for l in [self.vehicle, *self.ground]:
                l.close()
            if self.tlog:
                self.tlog.close()
            if self.records:
                self.records.close()


def since_launch() -> float:
    """Wall seconds since this process was started (Linux: /proc; else since this module was imported)."""
    try:
        with open("/proc/self/stat") as f:
            start_ticks = int(f.read().rsplit(")", 1)[1].split()[19])
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        return uptime - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return time.monotonic() - _IMPORTED


_IMPORTED = time.monotonic()


def _bad_text(b: dict[str, int]) -> str:
    return (f"bad data {b['bad_data']}, truncated {b['truncated']}, unknown ids {b['unknown']}, foreign address "
            f"{b['foreign']}, bad signature {b['bad_signature']}, replayed {b['replayed']}, unsigned {b['unsigned']}")


class RecordLog:
    """One CSV row per safe command: what the filter did and on which estimate (the demo's figures)."""

    def __init__(self, path: str):
        self.f = open(path, "w", buffering=1 << 16)
        cols = ["t", "F_nom", "tau_x_nom", "tau_y_nom", "F", "tau_x", "tau_y", "thrust_status", "torque_status",
                "intervened", "braked", "solve_us", "hold", "est_x", "est_y", "est_z", "est_vx", "est_vy", "est_vz",
                "est_roll", "est_pitch", "est_yaw", "est_p", "est_q", "est_r"]
        for code in KIND_CODES.values():
            cols += [f"h_{code}", f"margin_{code}", f"relaxed_{code}"]
        self.f.write(",".join(cols) + "\n")

    def write(self, rec, hold: str, state) -> None:
        # Every decision, so one C-level repr per float and one join (41 µs a row as separate f-strings).
        rp = repr
        by_kind = {b.kind: b for b in rec.barriers}
        head = (rec.t, *rec.nominal, *rec.safe)
        est = (*state.pos, *state.vel, *rotmat_to_euler(state.R), *state.omega)   # what the filter saw
        vals = [*map(rp, map(float, head)), rec.thrust_status, rec.torque_status, "1" if rec.intervened else "0",
                "1" if rec.braked else "0", f"{rec.solve_time * 1e6:.1f}", hold, *map(rp, map(float, est))]
        for kind in KIND_CODES:
            b = by_kind.get(kind)
            if b is None:
                vals += ("", "", "")
            else:
                vals += (rp(float(b.h)), rp(float(b.margin)), "1" if b.relaxed else "0")
        self.f.write(",".join(vals) + "\n")

    def close(self) -> None:
        self.f.close()


def banner(core: CompanionCore, vehicle: str, commander: str, gcs: list[str]) -> str:
    from ..law.native import name_of
    lines = [f"safety-companion: guarding {core.profile.name!r} ({core.profile.actuator.model} actuators), "
             f"{name_of(core.filter.certify)} core (--core)",
             f"  vehicle   {vehicle}", f"  commander {commander}"]
    lines += [f"  gcs       {g}" for g in gcs]
    act = core.barriers.active()
    if not act:
        lines.append("  barriers: none enabled (commands pass the actuator limits only)")
    for b in act:
        c = b.cfg
        implied = not core.barriers.get(c.kind).enabled
        lines.append(f"  barrier {c.kind}: centre {list(c.center)} limit ±{[round(v, 3) for v in c.limit]} r={c.r} "
                     f"poles {[round(p, 3) for p in b.poles]}" + (" (implied)" if implied else ""))
    for note in core.barriers.adjustments():
        lines.append(f"  adjusted: {note}")
    cfg = core.cfg
    lines.append(f"  failsafes: commander silent > {cfg.cmd_timeout:g} s -> braking hold; "
                 f"telemetry silent > {cfg.tlm_timeout:g} s -> blind level hold")
    lines.append("  refused setpoints: " + ", ".join(s for s in BYPASS_SETPOINTS if s not in cfg.allow))
    lines.append("  barrier parameters (QS_*): " + {
        "none": "read-only (no --signing-key; --allow-unsigned-params lets the GCS links write them unsigned)",
        "unsigned": "written by the GCS links, UNSIGNED (--allow-unsigned-params): anyone who can reach them can",
        "signed": "written only by signed GCS messages (--signing-key); everything we send is signed"}[cfg.param_writes])
    lines.append("  commander: allow-list (arm, take-off, the guarded mode, land, return; reads); "
                 + (f"also allowed: {', '.join(cfg.allow)}" if cfg.allow else "nothing else allowed"))
    lines.append(f"  vehicle system: {cfg.vehicle_system} (--vehicle-system)" if cfg.vehicle_system else
                 "  vehicle system: the first autopilot HEARTBEAT's, then only it")
    if cfg.lockstep_wait:
        lines.append(f"  lockstep: waiting up to {cfg.lockstep_wait:g} s for each tick's nominal")
    return "\n".join(lines)


def out_bytes(core: CompanionCore, encoder, o) -> bytes:
    """One output as bytes: the raw frame it forwards, or its message framed as the vehicle's system and our
    component (or the one it names), with our one sequence number (``encoder``, advanced)."""
    if o.msg is None:
        return o.raw
    encoder.srcSystem = core.system_id
    encoder.srcComponent = o.component or COMP_ONBOARD_COMPUTER
    return frame(encoder, o.msg)


def make_core(profile, cfg: CoreConfig, barrier_configs, noise_scale: float = 1.0) -> CompanionCore:
    return CompanionCore(profile, BarrierSet(profile, barrier_configs), cfg, noise_scale=noise_scale)


__all__ = ["CompanionProcess", "load_config", "make_core", "out_bytes", "banner", "DEFAULT_VEHICLE", "DEFAULT_COMMANDER",
           "DEFAULT_GCS", "GROUND"]
