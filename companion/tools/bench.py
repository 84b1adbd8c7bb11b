"""``safety-companion bench``: what one control step costs, what the companion adds, how fast it all runs.

A composition module (like ``sim`` and ``demo``): it may import ``plant``.  Five parts (issue 6):

1. **Per-stage cost of one control step**, median and p99 over ``--steps`` ticks of a recorded noisy
   unified flight (the real telemetry datagrams and nominals of an in-process flight through
   :class:`~companion.runtime.core.CompanionCore`, replayed stage by stage): decode, Kalman update, the
   ``certify`` each core ships (python, the reference, and native, compiled; side by side on the same ticks),
   encode; and the whole core (telemetry messages → safe command; nominal → safe command).
2. **Latency added over loopback**, in one run, against raw UDP forwarding and a bare pymavlink relay
   (decode, re-encode, send): a load generator streams SET_ATTITUDE_TARGET at 250 Hz and 1 kHz through
   the relay to a fake vehicle, which replays the recorded flight's telemetry back (ATTITUDE,
   ATTITUDE_QUATERNION, LOCAL_POSITION_NED at 250 Hz, like the plant) so the companion has a state.
   Commands are matched at the sink by a sequence number carried in the yaw rate (the filter passes
   yaw, design §3): ``r = (k mod 4096 + 1)·2⁻¹⁶`` rad/s, exact in float32.
3. **Highest lossless command rate**: 250, 500, 1000, 2000, 4000, … Hz until a command is lost or
   answered later than ``LATE_S`` (a backlog).
4. **Plant physics real-time factor** at 1 kHz (:mod:`plant.bench`) and the **lockstep loop** over UDP
   (plant + companion + fly, :func:`companion.tools.demo.fly_experiment`), in simulated s per wall s.
5. **OSQP at its default settings vs the exact solver**, on the flight's own QPs: time and max violation.

    safety-companion bench [--steps 10000] [--seconds 3] [--json FILE] [--parts stages,latency,...]
"""
from __future__ import annotations

import json
import math
import os
import platform
import select
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from mavlink_msgs import link as link_mod
from mavlink_msgs.dialect import mavlink, new_encoder
from mavlink_msgs.messages import AttitudeTarget
from mavlink_msgs.profile import load_profile
from mavlink_msgs.scenario import load_scenario

from ..law import qp
from ..law.config import BarrierSet
from ..runtime.core import VEHICLE, CompanionCore, CoreConfig
from ..law.estimator import StateEstimator
from ..law.nominal import RateCommand, nominal_command
from ..law import native
from ..law.safety_filter import certify as certify_python

from .bench_options import PARTS
SCENARIO = "unified"
HOLD = 1.0 / 250.0       # the recorded flight's telemetry period: certify is timed as the companion calls it
SEQ_MOD = 4096
SEQ_SCALE = 2.0 ** -16
LATE_S = 0.02            # an answer later than this counts as a backlog, not a sustained rate
PILOT_IDS = (245, 190)   # the load generator speaks as an offboard app


def _log(msg: str, end: str = "\n") -> None:
    """Progress on stderr: carriage-return frames on a terminal; in a log only whole lines."""
    if not sys.stderr.isatty():
        if end == "":
            return
        msg = msg.lstrip("\r").rstrip()
    print(msg, end=end, file=sys.stderr, flush=True)


def _stats(ns: list[int]) -> dict:
    s = sorted(ns)
    n = len(s)
    return {"n": n, "median_us": statistics.median(s) / 1e3, "p99_us": s[min(n - 1, int(0.99 * n))] / 1e3,
            "max_us": s[-1] / 1e3}


# ------------------------------------------------------------------------------------------------
# 1. A recorded flight and the per-stage replay


@dataclass
class Tick:
    tlm: list[bytes]            # the tick's telemetry datagrams (ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED)
    nominal: bytes              # the pilot's SET_ATTITUDE_TARGET answering it
    nominal_cmd: RateCommand
    state: object               # the estimate the filter saw
    margins: dict
    sent: tuple                 # (F newtons, (p, q, r)) the estimator was told was sent


@dataclass
class Flight:
    profile: object
    scenario: object
    heartbeat: bytes = b""      # the vehicle's HEARTBEAT (PX4): the core makes nothing safe before one
    ticks: list[Tick] = field(default_factory=list)


def _vehicle_heartbeat(enc) -> bytes:
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                             mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED,
                                             6 << 16, mavlink.MAV_STATE_ACTIVE, 3).pack(enc)


def _feed_heartbeat(core, parser, hb: bytes) -> None:
    for msg in parser.parse_buffer(hb) or []:
        core.from_vehicle(msg, hb, 0.0)


def record_flight(steps: int, progress=None) -> Flight:
    """Fly the unified scenario in-process through a CompanionCore with real MAVLink bytes."""
    from . import sim     # plant dynamics
    scn = load_scenario(SCENARIO)
    profile = load_profile(scn.profile)
    v = sim.make_vehicle(scn, profile, noise=scn.noise, seed=scn.seed)
    # Lockstep: each tick is answered by its own nominal (one command per tick, acting at the tick).
    core = CompanionCore(profile, BarrierSet(profile, scn.barriers), CoreConfig(lockstep_wait=1.0),
                         noise_scale=scn.noise)
    venc, penc = new_encoder(1, 1), new_encoder(*PILOT_IDS)
    parser = mavlink.MAVLink(None)
    F_max = profile.actuator.thrust_max
    events = list(scn.events)
    fl = Flight(profile, scn, _vehicle_heartbeat(venc))
    _feed_heartbeat(core, parser, fl.heartbeat)
    sent: list = []
    orig = core.estimator.command_sent

    def spy(F, rates, t_act=None):
        sent.append((F, tuple(rates)))
        orig(F, rates, t_act)
    core.estimator.command_sent = spy
    for k in range(steps):
        t = v.t
        while events and events[0].t <= t:
            for name, val in events.pop(0).set.items():
                core.set_param(name, val)
        m = v.sensors.measure(v.state)
        ms = v.time_ms
        msgs = [mavlink.MAVLink_attitude_message(ms, *m.euler, *m.rates),
                mavlink.MAVLink_attitude_quaternion_message(ms, *m.quat, *m.rates),
                mavlink.MAVLink_local_position_ned_message(ms, *m.position, *m.velocity)]
        tlm = [x.pack(venc) for x in msgs]
        for raw in tlm:
            for msg in parser.parse_buffer(raw) or []:
                core.from_vehicle(msg, raw, 0.0)
        est = core.filter.state
        r_d, v_d, a_d = scn.reference.derivatives(t)
        nom = nominal_command(est, r_d, v_d, a_d, scn.reference.yaw_at(t), profile.control, core.model, F_max)
        thrust = profile.thrust_curve.to_normalized(nom.F, F_max)
        sp = AttitudeTarget.rates_thrust(nom.p, nom.q, nom.r, thrust, time_boot_ms=ms).to_msg().pack(penc)
        margins = dict(core.filter.margins)
        nominal_cmd = RateCommand(profile.thrust_curve.to_newtons(thrust, F_max), nom.p, nom.q, nom.r)
        del sent[:]
        outs = []
        for msg in parser.parse_buffer(sp) or []:
            outs = core.from_ground(msg, sp, 0.0)
        core.new_records.clear()
        safe = [o.msg for o in outs if o.to == VEHICLE and o.msg is not None]
        if safe:
            v.autopilot.accept_setpoint(AttitudeTarget.from_msg(safe[-1]), t)
        fl.ticks.append(Tick(tlm, sp, nominal_cmd, est, margins, sent[-1] if sent else None))
        v.advance_tick()
        if progress and k % 500 == 0:
            progress(k / steps)
    return fl


def _qp_instances(tk: Tick, barriers, profile, model) -> tuple:
    """The two QPs the reference certify solves on a tick, as (u0, rows, result) — captured from the call itself,
    not a copy of its body (for part 5's OSQP comparison)."""
    seen = []
    orig = qp.solve_projection

    def spy(u0, cons, **kw):
        res = orig(u0, cons, **kw)
        seen.append((tuple(u0), list(cons), res))
        return res
    qp.solve_projection = spy
    try:
        certify_python(tk.state, tk.nominal_cmd, barriers, profile, model, margins=tk.margins, hold=HOLD,
                       backup=False)       # the pilot's two QPs (the backup's, if it braked, would follow)
    finally:
        qp.solve_projection = orig
    return seen[0], seen[1]


def _decode(parser, raw: bytes) -> list:
    """A datagram's messages the way mavlink_msgs/link.py gets them (its hot path, else pymavlink)."""
    if link_mod._codec is not None:
        msgs = link_mod._hot_messages(raw)
        if msgs is not None:
            return msgs
    return parser.parse_buffer(raw) or []


PYTHON_TICKS = 100        # ticks the Python reference's stages are timed over (bench_stages)


def bench_stages(fl: Flight, progress=None, clock=time.perf_counter_ns) -> tuple[dict, list]:
    """Per-stage cost over every recorded tick; also returns QP instances for part 5.

    ``clock``: wall (perf_counter_ns) or this thread's CPU time (thread_time_ns: what the stage costs
    when the scheduler lets it run — the figure a loaded machine does not inflate by preemption)."""
    pc = clock
    profile, scn = fl.profile, fl.scenario
    core0 = CompanionCore(profile, BarrierSet(profile, scn.barriers), CoreConfig(), noise_scale=scn.noise)
    model = core0.model
    # The native core first (its pass times decode and encode over every tick); the Python reference, whose
    # certify rolls the backup check out in Python (ms a step), over the first PYTHON_TICKS ticks.
    cores = ("native", "python") if native.available() else ("python",)
    keys = ("decode", "encode") + tuple(f"{k}_{c}" for c in cores for k in ("kalman", "certify"))
    ns: dict[str, list[int]] = {k: [] for k in keys}
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    enc = new_encoder(1, 191)
    qps = []
    n = len(fl.ticks)
    certify_of = {"python": certify_python, "native": native.certify}
    decoded = []
    # One pass per core over the same ticks (its estimator and its certify, the functions a process runs), not
    # interleaved tick by tick: each core with its own caches warm, as in a process that runs only it.
    for j, c in enumerate(cores):
        est = StateEstimator(profile, noise_scale=scn.noise, core=c)
        cert = certify_of[c]
        kal, cer = ns[f"kalman_{c}"], ns[f"certify_{c}"]
        for i, tk in enumerate(fl.ticks):
            if j > 0 and i >= PYTHON_TICKS:
                break
            if j == 0:                # decode: as the links decode (the compiled codec for hot datagrams, when built)
                t0 = pc()
                msgs = []
                for raw in tk.tlm:
                    msgs += _decode(parser, raw)
                nom = _decode(parser, tk.nominal)
                ns["decode"].append(pc() - t0)
                decoded.append((msgs[0], msgs[2], nom[0].time_boot_ms))
            att, lpos, nom_ms = decoded[i]
            t0 = pc()
            est.update_position(lpos.time_boot_ms / 1000.0, (lpos.x, lpos.y, lpos.z), (lpos.vx, lpos.vy, lpos.vz))
            est.update_attitude(att.time_boot_ms / 1000.0, (att.roll, att.pitch, att.yaw),
                                (att.rollspeed, att.pitchspeed, att.yawspeed))
            est.state()
            est.std()
            kal.append(pc() - t0)
            if tk.sent is not None:
                est.command_sent(*tk.sent)
            if j == 0 and i % max(1, n // 500) == 0:
                qps.append(_qp_instances(tk, core0.barriers, profile, model))
            t0 = pc()
            safe, _ = cert(tk.state, tk.nominal_cmd, core0.barriers, profile, model, margins=tk.margins, hold=HOLD)
            cer.append(pc() - t0)
            if j == 0:
                t0 = pc()
                thrust = profile.thrust_curve.to_normalized(safe.F, profile.actuator.thrust_max)
                AttitudeTarget.rates_thrust(safe.p, safe.q, safe.r, thrust, time_boot_ms=nom_ms,
                                            target_system=1, target_component=1).to_msg().pack(enc)
                ns["encode"].append(pc() - t0)
            if progress and i % 1000 == 0:
                progress(0.5 * (j + i / n) / len(cores))
    for c in cores:
        m = len(ns[f"certify_{c}"])
        ns[f"total_{c}"] = [sum(ns[k][i] for k in ("decode", f"kalman_{c}", f"certify_{c}", "encode")) for i in range(m)]
        ns[f"compute_{c}"] = [ns[f"kalman_{c}"][i] + ns[f"certify_{c}"][i] for i in range(m)]
    # The whole core, fed the same (pre-decoded) messages: telemetry tick -> safe; nominal -> safe.
    core = CompanionCore(profile, BarrierSet(profile, scn.barriers), CoreConfig(), noise_scale=scn.noise)
    _feed_heartbeat(core, parser, fl.heartbeat)
    dec = [([m for raw in tk.tlm for m in parser.parse_buffer(raw) or []], parser.parse_buffer(tk.nominal)[0])
           for tk in fl.ticks]
    ns["core_tick"], ns["core_nominal"] = [], []
    ev = list(scn.events)
    for i, ((tl, nomm), tk) in enumerate(zip(dec, fl.ticks)):
        while ev and ev[0].t <= tl[0].time_boot_ms / 1000.0:
            for name, val in ev.pop(0).set.items():
                core.set_param(name, val)
        # On the wall clock the flight had (4 ms ticks, the pilot's answer 0.3 ms after each): the tick's telemetry,
        # then its nominal, which a tick waits for from a commander at the telemetry rate (core.FAST_COMMANDER).
        wall = 100.0 + 0.004 * i
        t0 = pc()
        out = []
        for m, raw in zip(tl, tk.tlm):
            out += core.from_vehicle(m, raw, wall)
        t1 = pc()
        out2 = core.from_ground(nomm, tk.nominal, wall + 0.0003)
        t2 = pc()
        core.new_records.clear()
        ns["core_tick"].append(t1 - t0)
        if any(o.to == VEHICLE for o in out2):
            ns["core_nominal"].append(t2 - t1)
        if progress and i % 1000 == 0:
            progress(0.5 + 0.5 * i / n)
    return {k: _stats(v) for k, v in ns.items() if v}, qps


STAGE_ROWS = (("decode", "decode (as the links do: one tick's 3 telemetry datagrams + the nominal)"),
              ("kalman_python", "Kalman, python core (update_position + update_attitude + state + std)"),
              ("kalman_native", "Kalman, native core (the same, compiled)"),
              ("certify_python", "certify(), python core (barrier rows + both QPs + policy + record)"),
              ("certify_native", "certify(), native core (the same, compiled)"),
              ("encode", "encode (the safe SET_ATTITUDE_TARGET)"),
              ("total_python", "total of the stages, python core"),
              ("total_native", "total of the stages, native core"),
              ("compute_python", "compute: Kalman + certify, python core"),
              ("compute_native", "compute: Kalman + certify, native core (goal <= 30 us)"),
              ("core_tick", "CompanionCore: a tick's telemetry, fused (the decision waits for it:)"),
              ("core_nominal", "CompanionCore: ... the nominal -> safe command"))


# ------------------------------------------------------------------------------------------------
# 2, 3. Latency over loopback


def relay_main(argv: list[str]) -> int:
    """``python -m companion.tools.bench relay raw|pymavlink VEHICLE_PORT COMMANDER_PORT``: the floors."""
    mode, vport, cport = argv[0], int(argv[1]), int(argv[2])
    socks = []
    for port in (vport, cport):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        s.setblocking(False)
        socks.append((s, ("127.0.0.1", port)))
    (vs, vaddr), (gs, gaddr) = socks
    other = {vs.fileno(): (gs, gaddr), gs.fileno(): (vs, vaddr)}
    parsers = {vs.fileno(): mavlink.MAVLink(None), gs.fileno(): mavlink.MAVLink(None)}
    for p in parsers.values():
        p.robust_parsing = True
    enc = new_encoder(1, 191)
    hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                                           0, 0, mavlink.MAV_STATE_ACTIVE, 3)
    next_hb = 0.0
    raw = mode == "raw"
    while True:
        now = time.monotonic()
        if now >= next_hb:
            next_hb = now + 1.0
            b = hb.pack(enc)
            vs.sendto(b, vaddr)
            gs.sendto(b, gaddr)
        r, _, _ = select.select([vs, gs], [], [], 0.01)
        for s in r:
            dst, addr = other[s.fileno()]
            parser = parsers[s.fileno()]
            while True:
                try:
                    data = s.recv(65535)
                except (BlockingIOError, InterruptedError):
                    break
                except ConnectionRefusedError:
                    continue
                try:
                    if raw:
                        dst.sendto(data, addr)
                    else:
                        for m in parser.parse_buffer(data) or []:
                            dst.sendto(m.pack(enc), addr)
                except ConnectionRefusedError:
                    pass


def _relay_cmd(kind: str, vport: int, cport: int) -> list[str]:
    py = sys.executable
    if kind == "companion":
        return [py, "-m", "companion", "run", "--vehicle", f"udpout:127.0.0.1:{vport}", "--commander",
                f"udpout:127.0.0.1:{cport}", "--gcs", "none", "--scenario", SCENARIO, "--quiet"]
    return [py, "-m", "companion.tools.bench", "relay", kind, str(vport), str(cport)]


def _udp(port: int = 0) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", port))
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    s.setblocking(False)
    return s


def _pin(relay_pid: int) -> set | None:
    """The relay under test on one CPU, this load generator on another (Linux, >= 2 CPUs): unpinned, whether the
    two shared a CPU moved the same relay's p50 by 2-3x from run to run (measured: 190-560 µs).  Returns this
    process's former affinity, to restore; None where there is nothing to pin."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        return None
    mine = set(cpus)
    os.sched_setaffinity(0, {cpus[0]})
    try:
        os.sched_setaffinity(relay_pid, {cpus[1]})
    except OSError:
        pass                               # it has already exited: the run says so
    return mine


def _position_stamp(data: bytes) -> int | None:
    """time_boot_ms of the LOCAL_POSITION_NED (id 32) in a forwarded datagram, by its header alone (MAVLink 2;
    the stamp is the payload's first field): the measuring side must not spend a parse on every datagram."""
    i = 0
    while i + 12 <= len(data):
        if data[i] != 0xFD:
            return None
        plen = data[i + 1]
        if data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16 == 32:
            return int.from_bytes(data[i + 10:i + 14], "little")
        i += 12 + plen + (13 if data[i + 2] & 1 else 0)
    return None


def latency_run(kind: str, rate_hz: float, seconds: float, fl: Flight, warmup: float = 0.6, phase: float = 0.0) -> dict:
    """Commands at ``rate_hz`` through relay ``kind`` to a fake vehicle replaying the flight's telemetry; ``phase``:
    the commands' offset after each telemetry tick, in ticks (0: sent with it, as a commander answering it)."""
    vsock, gsock = _udp(), _udp()
    vport, cport = vsock.getsockname()[1], gsock.getsockname()[1]
    proc = subprocess.Popen(_relay_cmd(kind, vport, cport), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            stdin=subprocess.DEVNULL)
    mine = _pin(proc.pid)
    vpeer = gpeer = None
    vparser = mavlink.MAVLink(None)
    vparser.robust_parsing = True
    penc = new_encoder(*PILOT_IDS)
    pc = time.perf_counter
    try:
        deadline = pc() + 20.0
        while (vpeer is None or gpeer is None) and pc() < deadline:   # the relay says hello (HEARTBEAT)
            r, _, _ = select.select([vsock, gsock], [], [], 0.05)
            for s in r:
                try:
                    _, addr = s.recvfrom(65535)
                except BlockingIOError:
                    continue
                if s is vsock:
                    vpeer = addr
                else:
                    gpeer = addr
            if proc.poll() is not None:
                raise RuntimeError(f"{kind} relay exited (status {proc.returncode})")
        if vpeer is None or gpeer is None:
            raise RuntimeError(f"{kind} relay did not start")
        ticks = fl.ticks
        tick_dt, cmd_dt = 1.0 / 250.0, 1.0 / rate_hz
        t_start = pc()
        t_measure, t_stop = t_start + warmup, t_start + warmup + seconds
        next_tlm = next_hb = t_start
        next_cmd = t_start + phase * tick_dt
        ti, k = 0, 0
        sent_t: dict[int, float] = {}      # seq -> send time (measured commands only)
        tlm_sent: dict[int, float] = {}    # time_boot_ms -> send time of that tick's telemetry (pass-through)
        tlm_lat: list[float] = []
        pending: dict[int, int] = {}       # residue -> seq
        superseded = 0
        lat: list[float] = []
        outputs = 0
        cur_ms = 0
        drain_until = None
        while True:
            now = pc()
            if drain_until is None and now >= t_stop:
                drain_until = now + 0.5
            if drain_until is not None and (now >= drain_until or not pending):
                break
            # The vehicle streams until the end, the drain too: the last nominals have ticks to be answered at (a
            # vehicle that fell silent with the commands left them "lost": 3 of 3,000 at 1 kHz).
            if now >= next_hb:                      # the vehicle's HEARTBEAT at 1 Hz, as the plant sends it
                vsock.sendto(fl.heartbeat, vpeer)
                next_hb += 1.0
            while now >= next_tlm and ti < len(ticks):
                # A tick's telemetry in one datagram, as the plant, PX4 and ArduPilot send it (link.send_frames)
                cur_ms = int(round(ticks[ti].state.t * 1000))
                ts = pc()
                vsock.sendto(b"".join(ticks[ti].tlm), vpeer)
                if ts >= t_measure and drain_until is None:
                    tlm_sent[cur_ms] = ts
                ti += 1
                next_tlm += tick_dt
            if drain_until is None:
                while now >= next_cmd:
                    nom = ticks[max(ti - 1, 0)].nominal_cmd
                    thrust = fl.profile.thrust_curve.to_normalized(nom.F, fl.profile.actuator.thrust_max)
                    r_seq = (k % SEQ_MOD + 1) * SEQ_SCALE
                    b = AttitudeTarget.rates_thrust(nom.p, nom.q, r_seq, thrust, time_boot_ms=cur_ms).to_msg().pack(penc)
                    ts = pc()
                    gsock.sendto(b, gpeer)
                    if ts >= t_measure:
                        sent_t[k] = ts
                        pending[k % SEQ_MOD] = k
                    k += 1
                    next_cmd += cmd_dt
                    now = pc()
                timeout = max(0.0, min(next_tlm, next_cmd, next_hb) - pc())
            else:
                timeout = max(0.0, min(next_tlm, next_hb) - pc())
            r, _, _ = select.select([vsock, gsock], [], [], timeout)
            # Both sockets drained and stamped before anything is parsed: neither direction's figure carries
            # the measuring side's work on the other.
            got = []
            for sock in (vsock, gsock):
                if sock in r:
                    while True:
                        try:
                            data = sock.recv(65535)
                        except BlockingIOError:
                            break
                        got.append((pc(), sock is vsock, data))
            for ta, to_vehicle, data in got:
                if not to_vehicle:
                    ms = _position_stamp(data)
                    if ms is not None and ms in tlm_sent:
                        tlm_lat.append(ta - tlm_sent.pop(ms))
                    continue
                for m in vparser.parse_buffer(data) or []:
                    if m.get_type() != "SET_ATTITUDE_TARGET":
                        continue
                    outputs += 1
                    res = int(round(m.body_yaw_rate / SEQ_SCALE)) - 1
                    seq = pending.pop(res, None)
                    if seq is not None:
                        lat.append(ta - sent_t[seq])
                        # Older nominals still waiting were superseded: the companion answers at most one
                        # per telemetry tick with the newest it has (issue 11's measured rule).
                        for key in [r_ for r_, k_ in pending.items() if k_ < seq]:
                            del pending[key]
                            superseded += 1
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        vsock.close()
        gsock.close()
        if mine is not None:
            os.sched_setaffinity(0, mine)
    n = len(sent_t)
    if tlm_lat:
        s = sorted(tlm_lat)
        tlm = {"p50_us": statistics.median(s) * 1e6, "p99_us": s[min(len(s) - 1, int(0.99 * len(s)))] * 1e6,
               "n": len(s)}
    else:
        tlm = {"n": 0}
    out = {"relay": kind, "passthrough": tlm, "rate_hz": rate_hz, "seconds": seconds, "sent": n, "answered": len(lat),
           "superseded": superseded, "lost": n - len(lat) - superseded,
           "late": sum(1 for x in lat if x > LATE_S), "outputs": outputs}
    if lat:
        s = sorted(lat)
        out.update(p50_us=statistics.median(s) * 1e6, p99_us=s[min(len(s) - 1, int(0.99 * len(s)))] * 1e6,
                   max_us=s[-1] * 1e6)
    return out


# ------------------------------------------------------------------------------------------------
# 5. OSQP vs exact


def _violation(cons, u) -> float:
    worst = 0.0
    for c in cons:
        na = math.sqrt(sum(a * a for a in c.a))
        if na == 0.0:
            continue
        g = (sum(a * x for a, x in zip(c.a, u)) + c.b) / na
        worst = max(worst, -g)
    return worst


def bench_osqp(all_qps: list) -> dict:
    """OSQP against the exact solver on the flight's feasible QPs (a relaxed one violates its relaxed rows by
    design: it is left out of the comparison and counted)."""
    out = {}
    for j, name in ((0, "thrust_qp"), (1, "torque_qp")):
        qps = [inst for inst in all_qps if inst[j][2].status == "optimal"]
        row = {}
        for label, settings in (("osqp_default", qp.OSQP_DEFAULT), ("osqp_tight", qp.OSQP_TIGHT)):
            ts, viol, dist = [], 0.0, 0.0
            for inst in qps:
                u0, cons, res = inst[j]
                t0 = time.perf_counter_ns()
                x, _, _ = qp.osqp_solve(u0, [c.a for c in cons], [c.b for c in cons], settings)
                ts.append(time.perf_counter_ns() - t0)
                viol = max(viol, _violation(cons, x))
                dist = max(dist, math.sqrt(sum((a - b) ** 2 for a, b in zip(x, res.u))))
            row[label] = {**_stats(ts), "max_violation": viol, "max_distance_to_exact": dist}
        ts, viol = [], 0.0
        for inst in qps:
            u0, cons, _ = inst[j]
            t0 = time.perf_counter_ns()
            r = qp.solve_projection(u0, cons)
            ts.append(time.perf_counter_ns() - t0)
            viol = max(viol, _violation(cons, r.u))
        row["exact"] = {**_stats(ts), "max_violation": viol, "max_distance_to_exact": 0.0}
        row["instances"] = len(qps)
        row["relaxed_left_out"] = len(all_qps) - len(qps)
        out[name] = row
    return out


# ------------------------------------------------------------------------------------------------
# 4. Lockstep loop


def bench_lockstep(sim_seconds: float) -> dict:
    from .demo import fly_experiment
    samples: list[tuple[float, float]] = []

    def progress(_name, t, _total):
        samples.append((time.perf_counter(), t))
        _log(f"\r  lockstep: {t:5.1f} / {sim_seconds:g} s simulated", end="")
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        fly_experiment(SCENARIO, Path(d), progress=progress, duration=sim_seconds)
        wall = time.perf_counter() - t0
    _log("")
    moving = [(w, t) for w, t in samples if t > 0.0]
    steady = None
    if len(moving) >= 2 and moving[-1][0] > moving[0][0]:
        steady = (moving[-1][1] - moving[0][1]) / (moving[-1][0] - moving[0][0])
    return {"scenario": SCENARIO, "sim_seconds": sim_seconds, "wall_s_with_startup": wall,
            "rtf_with_startup": sim_seconds / wall, "rtf_steady": steady}


# ------------------------------------------------------------------------------------------------
# 6. Campaign throughput (sim mode)


def bench_campaign(n: int, duration: float, workers=(1, 2)) -> dict:
    """The same n sim flights (one seed) on a LocalCluster of 1 and of 2 workers, side by side."""
    import statistics

    from .campaign import run_campaign, read_table, TABLE
    out = {"flights": n, "duration_s": duration, "runs": {}}
    for k in workers:
        with tempfile.TemporaryDirectory() as d:
            _log(f"  campaign: {n} sim flights of {duration:g} s on {k} worker(s) ...")
            t0 = time.perf_counter()
            run_campaign("default", n, 1, Path(d) / "c", workers=k, duration=duration, quiet=True)
            wall = time.perf_counter() - t0
            rows = read_table(Path(d) / "c" / TABLE)
        per = [r["wall_s"] for r in rows]
        out["runs"][k] = {"wall_s": wall, "flights_per_s": n / wall, "flights_per_s_per_worker": n / wall / k,
                          "flight_wall_median_s": statistics.median(per), "flight_wall_max_s": max(per),
                          "passed": sum(r["verdict"] == "pass" for r in rows)}
    if all(k in out["runs"] for k in (1, 2)):
        out["speedup_1_to_2"] = out["runs"][1]["wall_s"] / out["runs"][2]["wall_s"]
        out["projected_1000_flights_min"] = 1000 / out["runs"][2]["flights_per_s"] / 60 * (10.0 / duration)
    return out


# ------------------------------------------------------------------------------------------------


# ------------------------------------------------------------------------------------------------
# 7. Start-up: a companion launched (or restarted) beside a flying vehicle, until its first safe command


STARTUP_SCENARIO = "unified"
HOLD = 1.0 / 250.0       # the recorded flight's telemetry period: certify is timed as the companion calls it      # every barrier kind the paper flies: the core a user would start


def bench_startup(runs: int) -> dict:
    """Launch the companion ``runs`` times beside a real-time plant and a running ``fly`` (each launch after the
    previous one was killed: a restart); its own "first safe command N s after launch" line, from the process's
    start time (runtime/process.since_launch).  The vehicle's offboard-loss hold is engaged between runs, as after
    a real crash."""
    from .demo import free_port
    py = sys.executable
    pv, pc = free_port(), free_port()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    plant = subprocess.Popen([py, "-m", "plant", "--scenario", STARTUP_SCENARIO, "--connect", f"udpin:127.0.0.1:{pv}",
                              "--duration", "600"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    def pilot():
        return subprocess.Popen([py, "-m", "companion", "fly", "--connect", f"udpin:127.0.0.1:{pc}", "--scenario",
                                 STARTUP_SCENARIO, "--duration", "500", "--telemetry-timeout", "60", "--quiet"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    fly = pilot()
    got: list[float] = []
    failed = 0            # launches that did not command although fly was flying (launches without fly are redone)
    try:
        time.sleep(1.0)
        launches = 0
        while len(got) < runs and launches < 2 * runs:
            launches += 1
            if fly.poll() is not None:
                # fly gives up re-entering OFFBOARD when nobody answers its DO_SET_MODE (4 tries 0.5 s apart)
                # while the companion is down: a new commander, as after any real outage.
                fly = pilot()
                time.sleep(1.0)
            _log(f"\r  startup: launch {launches}, {len(got)}/{runs} commanded", end="")
            comp = subprocess.Popen([py, "-m", "companion", "run", "--vehicle", f"udpout:127.0.0.1:{pv}",
                                     "--commander", f"udpout:127.0.0.1:{pc}", "--gcs", "none", "--scenario",
                                     STARTUP_SCENARIO], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                    env=env)
            t_end = time.monotonic() + 15.0
            commanded = False
            for line in comp.stdout:
                if "commanding: first safe command" in line:
                    got.append(float(line.split("command ")[1].split(" s")[0]))
                    commanded = True
                    break
                if time.monotonic() > t_end:
                    break
            if not commanded and fly.poll() is None:   # the commander was there and nothing commanded
                failed += 1
            comp.kill()
            comp.wait()
            time.sleep(0.5)
    finally:
        for p in (fly, plant):
            p.kill()
            p.wait()
    _log("")
    return {"scenario": STARTUP_SCENARIO, "runs": runs, "commanded": len(got), "failed": failed,
            "launches": launches,
            "median_s": statistics.median(got) if got else math.nan, "min_s": min(got, default=math.nan),
            "max_s": max(got, default=math.nan), "all_s": got}


def machine_info() -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpus": os.cpu_count(), "cpu": cpu, "python": platform.python_version(),
            "implementation": platform.python_implementation(), "platform": platform.platform(),
            "OPENBLAS_CORETYPE": os.environ.get("OPENBLAS_CORETYPE")}


def run(args) -> dict:
    parts = set(args.parts.split(",")) if args.parts else set(PARTS)
    unknown = parts - set(PARTS)
    if unknown:
        raise ValueError(f"--parts: unknown {sorted(unknown)}; choose from {','.join(PARTS)}")
    out: dict = {"command": "safety-companion bench " + " ".join(args.argv), "machine": machine_info(),
                 "load_before": os.getloadavg()}
    m = out["machine"]
    print(f"safety-companion bench: {m['cpus']} CPUs ({m['cpu']}), Python {m['python']}; "
          f"load average {' '.join(f'{x:.2f}' for x in out['load_before'])}")
    need_flight = parts & {"stages", "latency", "sweep", "osqp"}
    fl = None
    if need_flight:
        n = max(args.steps, int(250 * (args.seconds + 1.0)) + 10)
        t0 = time.perf_counter()
        fl = record_flight(n, progress=lambda f: _log(f"\r  recording a {SCENARIO} flight: {f * 100:5.1f} %", end=""))
        _log(f"\r  recorded {n} ticks of {SCENARIO} in {time.perf_counter() - t0:.1f} s" + " " * 20)
    qps = []
    if parts & {"stages", "osqp"}:
        stages, qps = bench_stages(fl, progress=lambda f: _log(f"\r  per-stage replay (wall clock): {f * 100:5.1f} %", end=""))
        _log("")
        if "stages" in parts:
            cpu, _ = bench_stages(fl, clock=time.thread_time_ns,
                                  progress=lambda f: _log(f"\r  per-stage replay (CPU time): {f * 100:5.1f} %", end=""))
            _log("")
            out["stages"] = stages
            out["stages_cpu_time"] = cpu
            print(f"\n1. one control step, {stages['decode']['n']} ticks of a noisy {SCENARIO} flight (µs; wall clock, "
                  f"and this thread's CPU time, which preemption on a loaded machine does not inflate)")
            print(f"   {'stage':70s} {'median':>8s} {'p99':>8s} {'CPU med':>8s} {'CPU p99':>8s}")
            for key, label in STAGE_ROWS:
                if key in stages:
                    s, c = stages[key], cpu[key]
                    print(f"   {label:70s} {s['median_us']:8.1f} {s['p99_us']:8.1f} {c['median_us']:8.1f} {c['p99_us']:8.1f}")
            if "certify_native" in stages:
                r = stages["certify_python"]["median_us"] / stages["certify_native"]["median_us"]
                out["certify_speedup"] = r
                print(f"   both cores side by side on the same ticks: certify python/native = {r:.1f}x (medians); "
                      f"the companion runs the {native.name_of(native.select())} core")
            else:
                print(f"   native core: not built ({native.WHY_NOT}); the companion runs the python core")
    if "latency" in parts:
        out["latency"] = []
        print(f"\n2. latency added over loopback (µs), {args.seconds:g} s per run: command -> vehicle, and the "
              f"vehicle's telemetry -> commander (pass-through; one datagram per 250 Hz tick, as the plant, PX4 and "
              f"ArduPilot pack it)")
        print(f"   {'relay':10s} {'rate':>6s} {'sent':>6s} {'super':>6s} {'lost':>5s} {'late':>5s} {'p50':>8s} "
              f"{'p99':>8s} {'max':>8s} {'tlm p50':>8s} {'tlm p99':>8s}   (super: superseded by a newer nominal "
              f"answered within the tick)")
        for rate in (250.0, 1000.0):
            row = {}
            for kind in ("raw", "pymavlink", "companion"):
                _log(f"  latency: {kind} at {rate:g} Hz ...")
                r = latency_run(kind, rate, args.seconds, fl)
                out["latency"].append(r)
                row[kind] = r
                pt = r["passthrough"]
                print(f"   {kind:10s} {rate:6.0f} {r['sent']:6d} {r['superseded']:6d} {r['lost']:5d} {r['late']:5d} "
                      f"{r.get('p50_us', math.nan):8.0f} {r.get('p99_us', math.nan):8.0f} {r.get('max_us', math.nan):8.0f} "
                      f"{pt.get('p50_us', math.nan):8.0f} {pt.get('p99_us', math.nan):8.0f}")
            c, b, w = row["companion"], row["pymavlink"], row["raw"]
            if "p50_us" in c and "p50_us" in b:
                ratio = {q: c[q] / b[q] for q in ("p50_us", "p99_us", "max_us")}
                out.setdefault("latency_ratio_companion_vs_pymavlink", {})[f"{rate:g}"] = ratio
                print(f"   filtered commands, companion / bare pymavlink relay at {rate:g} Hz: p50 x{ratio['p50_us']:.2f}, "
                      f"p99 x{ratio['p99_us']:.2f}, max x{ratio['max_us']:.2f} (goal: p50 <= 1.0)")
            if rate == 250.0:
                # A commander out of phase with the telemetry, half a tick after each: its nominal comes after the
                # tick's answer and waits for the next tick (one safe command per tick, issue 11's measured rule).
                _log("  latency: companion at 250 Hz, half a tick out of phase ...")
                h = latency_run("companion", rate, args.seconds, fl, phase=0.5)
                h["phase"] = 0.5
                out["latency_out_of_phase"] = h
                print(f"   a commander half a tick out of phase: companion p50 {h.get('p50_us', math.nan):.0f} µs, p99 "
                      f"{h.get('p99_us', math.nan):.0f} (waits for the next tick by design), lost {h['lost']}")
            if "p50_us" in c["passthrough"] and "p50_us" in w["passthrough"]:
                ratio = {q: c["passthrough"][q] / w["passthrough"][q] for q in ("p50_us", "p99_us")}
                out.setdefault("passthrough_ratio_companion_vs_raw", {})[f"{rate:g}"] = ratio
                print(f"   pass-through telemetry, companion / raw UDP forwarding at {rate:g} Hz: "
                      f"p50 x{ratio['p50_us']:.2f}, p99 x{ratio['p99_us']:.2f} (goal: p50 <= 1.5)")
    if "sweep" in parts:
        rates = [float(x) for x in args.rates.split(",")]
        sweep, best = [], None
        print(f"\n3. highest command rate with zero loss (lost = never answered nor superseded by a newer nominal "
              f"answered, late = answered > {LATE_S * 1e3:g} ms)")
        for rate in rates:
            _log(f"  sweep: companion at {rate:g} Hz ...")
            r = latency_run("companion", rate, args.seconds, fl)
            sweep.append(r)
            ok = r["lost"] == 0 and r["late"] == 0 and r["sent"] > 0
            print(f"   {rate:7.0f} Hz: sent {r['sent']}, superseded {r['superseded']}, lost {r['lost']}, late {r['late']}, "
                  f"p50 {r.get('p50_us', math.nan):.0f} µs, p99 {r.get('p99_us', math.nan):.0f} µs"
                  + ("" if ok else "  <- not sustained"))
            if not ok:
                break
            best = rate
        out["sweep"] = {"runs": sweep, "max_lossless_hz": best}
        print(f"   highest lossless rate: {best:g} Hz" if best else "   no rate was lossless")
    if "physics" in parts:
        from plant import bench as pbench
        from mavlink_msgs.profile import builtin_profiles
        out["physics_rtf"] = {}
        print(f"\n4. plant physics at 1 kHz ({args.physics_seconds:g} s simulated), plant.bench.physics_rtf")
        for name in builtin_profiles():
            _log(f"  physics: {name} ...")
            rtf = pbench.physics_rtf(name, args.physics_seconds)
            out["physics_rtf"][name] = rtf
            print(f"   profile {name:16s}: {rtf:7.1f}x real time")
    if "lockstep" in parts:
        ls = bench_lockstep(args.lockstep_seconds)
        out["lockstep"] = ls
        print(f"   lockstep loop over UDP (plant + companion + fly, {SCENARIO}, {ls['sim_seconds']:g} s): "
              f"{ls['rtf_steady'] or math.nan:.1f}x real time steady, {ls['rtf_with_startup']:.1f}x with start-up")
    if "osqp" in parts:
        _log("  osqp ...")
        res = bench_osqp(qps)
        out["osqp"] = res
        print(f"\n5. the flight's QPs through OSQP vs the exact solver ({res['thrust_qp']['instances']} instances each)")
        print(f"   {'QP':10s} {'solver':13s} {'median µs':>10s} {'p99 µs':>10s} {'max violation':>14s} {'max |u - exact|':>16s}")
        for name in ("thrust_qp", "torque_qp"):
            for label in ("exact", "osqp_default", "osqp_tight"):
                s = res[name][label]
                print(f"   {name:10s} {label:13s} {s['median_us']:10.1f} {s['p99_us']:10.1f} "
                      f"{s['max_violation']:14.2e} {s['max_distance_to_exact']:16.2e}")
    if "campaign" in parts:
        res = bench_campaign(args.campaign_flights, args.campaign_duration)
        out["campaign"] = res
        print(f"\n6. campaign throughput: the same {res['flights']} sim flights of {res['duration_s']:g} s "
              f"(default envelope, seed 1), embedded LocalCluster, cluster start-up included")
        print(f"   {'workers':>7s} {'wall s':>8s} {'flights/s':>10s} {'per worker':>11s} {'flight median s':>16s} "
              f"{'flight max s':>13s}")
        for k, r in res["runs"].items():
            print(f"   {k:7d} {r['wall_s']:8.1f} {r['flights_per_s']:10.2f} {r['flights_per_s_per_worker']:11.2f} "
                  f"{r['flight_wall_median_s']:16.2f} {r['flight_wall_max_s']:13.2f}")
        if "speedup_1_to_2" in res:
            print(f"   speed-up 1 -> 2 workers: x{res['speedup_1_to_2']:.2f}; 1,000 flights of 10 s on 2 workers: "
                  f"{res['projected_1000_flights_min']:.1f} min projected (goal <= 10)")
    if "startup" in parts:
        res = bench_startup(args.startup_runs)
        out["startup"] = res
        print(f"\n7. start-up: launch -> first safe command beside a flying plant ({res['scenario']}; "
              f"{res['commanded']} launches commanded, {res['failed']} did not with fly flying, "
              f"{res['launches']} in all)")
        print(f"   median {res['median_s']:.2f} s, min {res['min_s']:.2f} s, max {res['max_s']:.2f} s")
    out["load_after"] = os.getloadavg()
    print(f"\nload average before {' '.join(f'{x:.2f}' for x in out['load_before'])}, "
          f"after {' '.join(f'{x:.2f}' for x in out['load_after'])}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2, default=float) + "\n")
        print(f"wrote {args.json}")
    return out


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "relay":
        sys.exit(relay_main(sys.argv[2:]))
    print("usage: safety-companion bench ...  (this module's own entry point is the relay)", file=sys.stderr)
    sys.exit(2)
