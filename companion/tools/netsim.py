"""Real time in virtual time: the plant, the companion and the pilot as their processes run them, over a
modelled network, deterministic and faster than the wall clock.

A composition module (like ``sim``, ``demo`` and ``bench``: it may import ``plant``).  Each part is the code its
process runs, and every message goes between them as MAVLink bytes:

* the plant is :class:`plant.node.Node`: physics stepped by the clock (1 kHz), telemetry at each tick's end,
  a setpoint acting from the physics step it arrives in, an airborne start held until the first setpoint;
* the companion is :class:`~companion.runtime.core.CompanionCore` with the shell's loop
  (runtime/process.py): wake on input or every ``WAKE_S``, drain the vehicle, then the ground, one decision;
* the pilot is :class:`~companion.tools.pilot.Pilot` with ``fly``'s loop (wake on input or every 50 ms).

What stands for the machine:

* between vehicle and companion, the fault proxy's own model (:class:`.faultproxy.FaultModel`: loss, delay,
  jitter, reorder, duplicates, seeded per direction); the pilot's link is loopback (``LOOPBACK`` one way);
* each process computes for a modelled time (:class:`Cpu`: per wake-up, per message, per command it makes)
  during which it reads nothing; what it sends leaves when it is done.

So a timing change is judged on the truth exactly and run for run the same, and a test can hold it (a
real-time flight's excess moves by millimetres with the machine's load).  It does not replace real-time
flights: the OS scheduler, the sockets and a busy machine are not in it.
"""
from __future__ import annotations

import heapq
import io
from dataclasses import dataclass, field

from mavlink_msgs.dialect import COMP_ONBOARD_COMPUTER, mavlink, new_encoder
from mavlink_msgs.link import LinkStats, frame, pack_datagrams
from mavlink_msgs.profile import load_profile
from mavlink_msgs.scenario import Scenario
from plant.node import KEEPALIVE_S, MSG_HEARTBEAT, RESEND_S, Node
from plant.node import COMPONENT_ID as PLANT_COMPONENT
from plant.node import SYSTEM_ID as PLANT_SYSTEM
from plant.truth import HEADER

from ..law.config import check_events
from ..runtime.core import VEHICLE, CoreConfig
from ..runtime.policy import COMMANDER, GCS
from ..runtime.process import GROUND_BATCH, make_core, out_bytes
from .faultproxy import AB, BA, FaultModel, Faults
from .metrics import BarrierFigures, barrier_figures
from .pilot import COMPONENT_ID as PILOT_COMPONENT
from .pilot import SYSTEM_ID as PILOT_SYSTEM
from .pilot import Pilot
from .sim import make_vehicle

DT = 1e-4            # s: the event resolution (the fault proxy's own is ~1 ms)
LOOPBACK = 1e-4      # s one way between two processes on 127.0.0.1
WAKE_S = 0.01        # the companion's select timeout (process.step)
PILOT_WAKE_S = 0.05  # fly's (pilot.drive)


@dataclass(frozen=True)
class Cpu:
    """Modelled compute per process turn, s.  The defaults are this machine's: a companion turn that makes a
    safe command costs ≈ 0.9 ms (the estimate predicted, two QPs; measured in the real-time issue), the pilot's
    nominal cascade ≈ 0.3 ms."""
    wake: float = 1e-4
    per_message: float = 3e-5
    command: float = 8e-4
    nominal: float = 3e-4


@dataclass
class NetResult:
    scenario: str
    figures: list[BarrierFigures]
    safe_sent: int
    infeasible: int
    timing_holds: int
    late_fused: int
    ticks: int
    notes: list[str] = field(default_factory=list)
    pilot_status: int = 0
    faults: dict = field(default_factory=dict)
    truth: dict = field(default_factory=dict)      # the plant's truth log, as columns (plant.truth.HEADER)
    decisions: list = field(default_factory=list)  # per command: (vehicle time it acts at, the estimate certified
    #                                                on, the estimate's 1-σ (position, velocity) then)


class _Truth:
    """plant.truth.TruthLog's interface, kept in memory as the judge's columns."""

    def __init__(self):
        self.cols = {k: [] for k in HEADER.split(",")}

    def write(self, t, s, F, tau, cmd) -> None:
        for col, v in zip(self.cols.values(), (t, *s, F, *tau, *cmd)):
            col.append(float(v))

    def close(self) -> None:
        pass


class _Wire:
    """The plant's link: frames what the node sends and hands the bytes on, at the physics time it is sent."""

    def __init__(self, deliver, packed: bool = True):
        self.encoder = new_encoder(PLANT_SYSTEM, PLANT_COMPONENT)
        self.deliver = deliver
        self.packed = packed
        self.stats = LinkStats()

    def encode(self, msg) -> bytes:
        return frame(self.encoder, msg)

    def send(self, msg) -> None:
        self.deliver(self.encode(msg))

    def send_frames(self, frames: list[bytes]) -> None:
        # packed: as the real link packs a tick's telemetry (Link.send_frames); else a datagram per frame, as a
        # router forwarding message by message (MAVProxy) delivers them
        for data in pack_datagrams(frames) if self.packed else frames:
            self.deliver(data)

    def recv(self):
        return []


class _Inbox:
    """Datagrams on their way to one process: (arrival, order, link, bytes)."""

    def __init__(self):
        self.heap: list[tuple] = []
        self._n = 0

    def put(self, t: float, link: str, data: bytes) -> None:
        self._n += 1
        heapq.heappush(self.heap, (t, self._n, link, data))

    def ready(self, now: float) -> bool:
        return bool(self.heap) and self.heap[0][0] <= now

    def take(self, now: float, link: str | None = None, limit: int = 1 << 30) -> list[bytes]:
        """What has arrived by ``now`` (on ``link``, at most ``limit``), in arrival order."""
        out, keep = [], []
        while self.heap and self.heap[0][0] <= now:
            item = heapq.heappop(self.heap)
            if (link is None or item[2] == link) and len(out) < limit:
                out.append(item[3])
            else:
                keep.append(item)
        for item in keep:
            heapq.heappush(self.heap, item)
        return out


def _parser() -> mavlink.MAVLink:
    p = mavlink.MAVLink(None)
    p.robust_parsing = True
    return p


def _decode(parser: mavlink.MAVLink, data: bytes) -> list:
    return [m for m in (parser.parse_buffer(data) or []) if m.get_type() != "BAD_DATA"]


def fly(scn: Scenario, *, faults: dict[str, Faults] | None = None, fault_seed: int = 1, seed: int | None = None,
        rate_hz: float = 250.0, noise: float | None = None, cpu: Cpu = Cpu(), timeout: float | None = None,
        progress=None, packed: bool = True, setpoint: str = "rates") -> NetResult:
    """Fly ``scn`` through plant + companion + pilot in virtual time; judged on the plant's truth.

    ``faults``: per direction (:data:`.faultproxy.AB` plant → companion, :data:`.faultproxy.BA` back), as the
    fault proxy between them with ``fault_seed``; ``seed``, ``noise``: the plant's (default the scenario's);
    ``timeout``: virtual s before the flight is stopped (default the scenario's duration + 30); ``packed``: the
    plant sends a tick's telemetry in one datagram (as it does), else one datagram per message (through MAVProxy);
    ``setpoint``: the kind the pilot sends (``fly --setpoint``)."""
    profile = load_profile(scn.profile)
    check_events(scn, profile)
    noise = scn.noise if noise is None else noise
    vehicle = make_vehicle(scn, profile, noise=noise, seed=scn.seed if seed is None else seed, rate_hz=rate_hz)
    net = FaultModel(faults or {}, fault_seed)
    to_plant, to_comp, to_pilot = _Inbox(), _Inbox(), _Inbox()
    clock = {"start": None}        # virtual time the plant's physics started (its clock is held until then)

    def plant_sends(data: bytes) -> None:
        t0 = clock["start"]
        net.push(AB, data, now if t0 is None else t0 + vehicle.t)

    truth = _Truth()
    node = Node(vehicle, [_Wire(plant_sends, packed)], truth=truth, log=io.StringIO(),
                start_on_setpoint=vehicle.autopilot.armed)
    cfg = CoreConfig(param_writes="unsigned")   # the pilot's barrier events come as the operator's PARAM_SETs
    core = make_core(profile, cfg, scn.barriers, noise_scale=1.0 if noise else 0.0)
    core.defer = True
    comp_enc = new_encoder(PLANT_SYSTEM, COMP_ONBOARD_COMPUTER)
    pilot = Pilot(scn, profile, now=0.0, clock="vehicle", setpoint=setpoint)
    pilot_enc = new_encoder(PILOT_SYSTEM, PILOT_COMPONENT)
    parse_plant, parse_comp_v, parse_comp_g, parse_pilot = _parser(), _parser(), _parser(), _parser()
    notes: list[str] = []
    decisions: list = []
    comp_free = pilot_free = 0.0
    comp_wake = pilot_wake = 0.0
    next_resend = next_hb = 0.0
    limit = (scn.duration + 30.0) if timeout is None else timeout
    now = 0.0
    if clock["start"] is None and not node.start_on_setpoint:
        clock["start"] = 0.0
    node.publish_tick()                         # tick 0, as Node.run
    k = 0
    while not pilot.finished and now < limit:
        k += 1
        now = k * DT
        # The plant: physics to now (or, held, tick 0 again as its real-time start does), then its input.
        if clock["start"] is not None:
            node.advance_to(int((now - clock["start"]) * vehicle.physics_hz + 1e-9), 1 << 30)
        else:
            if now >= next_resend:
                next_resend = now + RESEND_S
                node.resend_tick()
            if now >= next_hb:
                next_hb = now + KEEPALIVE_S
                node.send(node.build(MSG_HEARTBEAT))
        for d, data in net.release(now):
            (to_comp.put(now, VEHICLE, data) if d == AB else to_plant.put(now, VEHICLE, data))
        for data in to_plant.take(now):
            for msg in _decode(parse_plant, data):
                sp = node.receive(msg)
                if sp is None:
                    continue
                if clock["start"] is None:
                    clock["start"] = now        # the held clock starts at the first valid setpoint
                node.apply_setpoint(sp)
        # The companion: one turn when free and woken (input, or its select timeout).
        if now >= comp_free and (to_comp.ready(now) or now >= comp_wake):
            outs, n = [], 0
            for data in to_comp.take(now, VEHICLE):
                for msg in _decode(parse_comp_v, data):
                    n += 1
                    outs += core.from_vehicle(msg, bytes(msg.get_msgbuf()), now)
            for data in to_comp.take(now, COMMANDER, GROUND_BATCH) + to_comp.take(now, GCS, GROUND_BATCH):
                for msg in _decode(parse_comp_g, data):
                    n += 1
                    role = GCS if msg.get_type() == "PARAM_SET" and msg.target_component == COMP_ONBOARD_COMPUTER \
                        else COMMANDER
                    outs += core.from_ground(msg, bytes(msg.get_msgbuf()), now, role)
            t = now + cpu.wake + n * cpu.per_message
            decided = core.decide(t)
            t_send = t + cpu.command * sum(1 for o in decided if o.msg is not None
                                          and o.msg.get_type() == "SET_ATTITUDE_TARGET")
            outs += decided + core.tick(t)
            for o in outs:
                data = out_bytes(core, comp_enc, o)
                if o.to == VEHICLE:
                    net.push(BA, data, t_send)
                else:
                    to_pilot.put(t_send + LOOPBACK, VEHICLE, data)
            notes += core.notes
            core.notes.clear()
            if core.new_records and core.estimator.ready:
                std = core.estimator.std()
                decisions += [(rec.t, state, std) for rec, _hold, state in core.new_records]
            core.new_records.clear()
            comp_free, comp_wake = t_send, t_send + WAKE_S
        # The pilot: fly's loop.
        if now >= pilot_free and (to_pilot.ready(now) or now >= pilot_wake):
            got = to_pilot.take(now)
            for data in got:
                for msg in _decode(parse_pilot, data):
                    pilot.handle(msg, now)
            sent = pilot.poll(now)
            t_send = now + cpu.wake + len(got) * cpu.per_message + (cpu.nominal if sent else 0.0)
            for m in sent:
                link = GCS if m.get_type() == "PARAM_SET" and m.target_component == COMP_ONBOARD_COMPUTER \
                    else COMMANDER
                to_comp.put(t_send + LOOPBACK, link, frame(pilot_enc, m))
            pilot.pop_notes()
            pilot_free, pilot_wake = t_send, t_send + PILOT_WAKE_S
        if progress and k % 10_000 == 0:
            progress(vehicle.t)
    c = core.counters
    return NetResult(scn.name, barrier_figures(scn, profile, truth.cols), c.safe_sent, c.infeasible,
                     c.timing_holds, core.estimator.counters.late_fused, len(truth.cols["t"]), notes,
                     pilot.exit_code, {d: vars(f) for d, f in net.faults.items()}, truth.cols, decisions)
