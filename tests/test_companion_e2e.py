"""``safety-companion run`` end to end over real loopback UDP between real processes (issue 4:
Routing, Failsafes, Bad input, Parameters).

Every peer is plain pymavlink — raw UDP sockets framed with ``pymavlink.dialects.v20.ardupilotmega``
where bytes must be compared exactly, ``mavutil.mavlink_connection`` for the GCS of the parameter
test — never quadsafe's own link classes.  Like MAVSDK (14540) and QGroundControl (14550), the
commander and GCS peers bind a port and the companion sends to them (``udpout``); the vehicle side is
either a fake vehicle (a bound socket sending HEARTBEAT / ATTITUDE / LOCAL_POSITION_NED on a clock
the test controls) or the real plant (``python -m plant --connect udpin:127.0.0.1:0``) when the
claim is about the vehicle's truth.  All on 127.0.0.1, ports picked by the kernel (port 0), every
process killed in a fixture finalizer, every wait bounded.

The failsafe test runs the plant in **real time** (``--speed 1``), not lockstep: both failsafes are
about silence in real time — in lockstep a silent commander stalls the vehicle's clock (the plant
waits for each tick's answer), so "QS_CMD_TMO s of vehicle time" would take hundreds of companion
lockstep waits of wall time and would say nothing about the latency a real vehicle sees.
"""
import math
import os
import random
import select
import signal
import socket
import struct
import sys
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil                            # noqa: E402
from pymavlink.dialects.v10 import ardupilotmega as apm_v1  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as apm  # noqa: E402

import pytest  # noqa: E402
from procs import ProcGroup  # noqa: E402

HOVER = 0.45 * 9.81 / 36.0      # profile "paper": thrust = m g / 36 N
COMPANION = 191                 # MAV_COMP_ID_ONBOARD_COMPUTER
CMD_TMO = TLM_TMO = 0.5         # the companion's defaults (QS_CMD_TMO, QS_TLM_TMO)
SLACK = 0.35                    # s of scheduling slack on a loaded 2-core machine
LATENCIES: dict[str, float] = {}

SCENARIO = """\
name = "e2e"
description = "hover at 3 m; lateral position ±2 m, tilt ±0.6 rad"
profile = "paper"
duration = 60.0
seed = 1
noise = 0.0
[initial]
position = [0.0, 0.0, -3.0]
[reference]
amplitude = [0.0, 0.0, 0.0]
omega = [0.0, 0.0, 0.0]
offset = [0.0, 0.0, -3.0]
yaw = 0.0
[[barrier]]
kind = "lateral_position"
center = [0.0, 0.0]
limit = [2.0, 2.0]
[[barrier]]
kind = "tilt"
center = [0.0]
limit = [0.6]
"""


# -- processes -------------------------------------------------------------------------------

@pytest.fixture
def procs(tmp_path):
    """start(name, *args) -> Proc running ``python *args``; every process is killed when the test ends,
    pass or fail."""
    with ProcGroup(tmp_path, kill=True) as group:
        yield lambda name, *args: group.start(name, [sys.executable, *args])


@pytest.fixture
def scenario(tmp_path) -> Path:
    path = tmp_path / "e2e.toml"
    path.write_text(SCENARIO)
    return path


# -- plain pymavlink peers ---------------------------------------------------------------------

class Peer:
    """A bound UDP socket speaking MAVLink through pymavlink's ardupilotmega dialect.

    It answers whoever last sent to it (the companion's socket for this endpoint) and keeps every
    datagram received, raw, with its decoded message and arrival time."""

    def __init__(self, sysid: int, compid: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.port = self.sock.getsockname()[1]
        self.enc = apm.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.parser = apm.MAVLink(None)
        self.parser.robust_parsing = True
        self.addr = None
        self.rx: list[tuple[float, bytes, object]] = []   # (wall time, the message's frame as received, message)

    def frame(self, msg) -> bytes:
        data = msg.pack(self.enc)
        self.enc.seq = (self.enc.seq + 1) % 256           # pack() stamps seq; only send() advances it
        return bytes(data)

    def send(self, msg) -> bytes:
        data = self.frame(msg)
        self.send_raw(data)
        return data

    def send_raw(self, data: bytes) -> None:
        assert self.addr is not None, "the companion has not been heard on this endpoint yet"
        try:
            self.sock.sendto(data, self.addr)
        except (BlockingIOError, ConnectionRefusedError):
            pass

    def drain(self) -> None:
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError, ConnectionRefusedError):
                return
            self.addr = addr
            now = time.monotonic()
            try:
                msgs = self.parser.parse_buffer(data) or []
            except Exception:   # noqa: BLE001 - a peer must survive anything
                msgs = []
            for m in msgs:      # a datagram may carry several frames (the companion sends a wake-up's together)
                if m.get_type() != "BAD_DATA":
                    self.rx.append((now, bytes(m.get_msgbuf()), m))

    def of(self, kind: str, since: float = -math.inf):
        return [(t, d, m) for t, d, m in self.rx if t >= since and m.get_type() == kind]

    def texts(self, since: float = -math.inf) -> list[tuple[float, str]]:
        """STATUSTEXTs received, chunks joined (MAVLink 2 id/chunk_seq)."""
        out, parts = [], {}
        for t, _, m in self.of("STATUSTEXT", since):
            if m.id == 0:
                out.append((t, m.text))
                continue
            parts.setdefault(m.id, []).append((m.chunk_seq, m.text))
            got = sorted(parts[m.id])
            if len(m.text) < 50 and [k for k, _ in got] == list(range(len(got))):
                out.append((t, "".join(s for _, s in got)))
                del parts[m.id]
        return out

    def close(self) -> None:
        self.sock.close()


def first_text(peer: Peer, needle: str, since: float = -math.inf):
    for t, s in peer.texts(since):
        if needle in s:
            return t, s
    return None


def sat_ok(m) -> str | None:
    """Why a SET_ATTITUDE_TARGET reaching the vehicle would be unsafe or invalid (None: fine)."""
    if (m.get_srcSystem(), m.get_srcComponent()) != (1, COMPANION):
        return f"from {m.get_srcSystem()}/{m.get_srcComponent()}"
    if (m.target_system, m.target_component) != (1, 1):
        return f"for {m.target_system}/{m.target_component}"
    vals = [m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate, m.thrust, *m.q]
    if not all(math.isfinite(v) for v in vals):
        return f"not finite: {vals}"
    if not 0.0 <= m.thrust <= 1.0:
        return f"thrust {m.thrust}"
    if not m.type_mask & 128 and abs(math.sqrt(sum(v * v for v in m.q)) - 1.0) > 1e-3:
        return f"quaternion {m.q}"
    if m.type_mask & 128 and m.type_mask & 7:
        return f"type_mask {m.type_mask}: neither attitude nor rates"
    return None


class Rig:
    """One companion process between a commander, a GCS and a vehicle, and the loop that serves them.

    ``vehicle_port=None``: a fake vehicle (system 1, component 1) hovering at (0, 0, -3) sends a
    HEARTBEAT at 1 Hz and ATTITUDE + LOCAL_POSITION_NED (same stamp) at ``tlm_hz`` while
    ``tlm_live``.  Otherwise the companion talks to that port (the real plant).  The commander
    (245/190, like MAVSDK) answers each LOCAL_POSITION_NED it is forwarded with ``nominal(att, lpn)``
    (``cmdr="tick"``), streams at 20 Hz on its own clock (``"stream"``), or is silent (``None``)."""

    def __init__(self, start, *args: str, vehicle_port: int | None = None, tlm_hz: float = 100.0,
                 nominal=None, name: str = "companion"):
        self.veh = Peer(1, 1) if vehicle_port is None else None
        self.cmdr, self.gcs = Peer(245, 190), Peer(255, 190)
        vport = self.veh.port if self.veh else vehicle_port
        self.comp = start(name, "-m", "companion", "run", "--vehicle", f"udpout:127.0.0.1:{vport}",
                          "--commander", f"udpout:127.0.0.1:{self.cmdr.port}",
                          "--gcs", f"udpout:127.0.0.1:{self.gcs.port}", *args)
        self.tlm_hz, self.tlm_live = tlm_hz, True
        self.cmdr_mode: str | None = "tick"
        self.nominal = nominal or (lambda att, lpn: (0.0, 0.0, 0.0, HOVER))
        self.t0 = time.monotonic()
        self._next_tlm = self._next_hb = self._next_nom = 0.0
        self._seen = 0            # commander: rx entries looked at
        self._att = None
        self.last_lpn = None
        self.nominals_sent: list[tuple[float, bytes]] = []
        self.veh_sent: list[tuple[float, bytes]] = []     # the fake vehicle's telemetry frames

    @property
    def peers(self):
        return [p for p in (self.veh, self.cmdr, self.gcs) if p is not None]

    def vehicle_ms(self) -> int:
        return 1000 + int((time.monotonic() - self.t0) * 1000)

    def up(self, timeout: float = 30.0) -> None:
        """Wait until the companion has been heard on every endpoint (its HEARTBEAT)."""
        ok = self.pump(timeout, until=lambda: all(p.addr is not None for p in self.peers))
        assert ok, f"companion not heard on every endpoint: {self.comp.stdout()} {self.comp.stderr()}"

    def send_nominal(self, p=0.0, q=0.0, r=0.0, thrust=HOVER, ms=None, target=(1, 1), mask=128, quat=(0, 0, 0, 0)):
        ms = self.vehicle_ms() if ms is None else ms
        data = self.cmdr.send(apm.MAVLink_set_attitude_target_message(
            ms & 0xFFFFFFFF, target[0], target[1], mask, list(quat), p, q, r, thrust))
        self.nominals_sent.append((time.monotonic(), data))
        return data

    def _duties(self, now: float) -> None:
        v = self.veh
        if v is not None and v.addr is not None:
            if now >= self._next_hb:
                self._next_hb = now + 1.0
                v.send(apm.MAVLink_heartbeat_message(apm.MAV_TYPE_QUADROTOR, apm.MAV_AUTOPILOT_PX4,
                                                     129 | 128, 6 << 16, apm.MAV_STATE_ACTIVE, 3))
            if self.tlm_live and now >= self._next_tlm:
                self._next_tlm = max(self._next_tlm + 1.0 / self.tlm_hz, now - 0.05)
                ms = self.vehicle_ms()
                for m in (apm.MAVLink_attitude_message(ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
                          apm.MAVLink_local_position_ned_message(ms, 0.0, 0.0, -3.0, 0.0, 0.0, 0.0)):
                    self.veh_sent.append((now, v.send(m)))
        c = self.cmdr
        if c.addr is None:
            return
        rx = c.rx
        while self._seen < len(rx):
            m = rx[self._seen][2]
            self._seen += 1
            kind = m.get_type()
            if m.get_srcComponent() != 1:
                continue
            if kind == "ATTITUDE":
                self._att = m
            elif kind == "LOCAL_POSITION_NED":
                self.last_lpn = m
                if self.cmdr_mode == "tick" and self._att is not None and self._att.time_boot_ms == m.time_boot_ms:
                    p, q, r, th = self.nominal(self._att, m)
                    self.send_nominal(p, q, r, th, ms=m.time_boot_ms)
        if self.cmdr_mode == "stream" and now >= self._next_nom:
            self._next_nom = now + 0.05
            ms = self.last_lpn.time_boot_ms if self.last_lpn is not None else self.vehicle_ms()
            self.send_nominal(ms=ms)

    def pump(self, seconds: float, until=None) -> bool:
        """Serve every endpoint for up to ``seconds`` of wall time; True as soon as ``until()`` holds."""
        end = time.monotonic() + seconds
        socks = [p.sock for p in self.peers]
        while True:
            now = time.monotonic()
            if until is not None and until():
                return True
            if now >= end:
                return until is None
            wait = min(end - now, 0.002 if self.veh is not None else 0.01)
            select.select(socks, [], [], max(0.0, wait))
            for p in self.peers:
                p.drain()
            self._duties(time.monotonic())

    def vehicle_sats(self, since: float = -math.inf):
        return self.veh.of("SET_ATTITUDE_TARGET", since)

    def close(self) -> None:
        for p in self.peers:
            p.close()


@pytest.fixture
def rigs():
    made: list[Rig] = []

    def make(start, *args, **kw) -> Rig:
        r = Rig(start, *args, **kw)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()


def counters_line(stderr: str) -> str:
    lines = [ln for ln in stderr.splitlines() if ln.startswith("[companion]") and "refused:" in ln]
    assert lines, stderr
    return lines[-1]


def counter(line: str, name: str) -> int:
    """'... bad data 12 truncated 3' -> counter(line, 'bad data') == 12."""
    tail = line.split(name + " ", 1)[1]
    return int(tail.split()[0].rstrip(","))


# -- 1. routing ----------------------------------------------------------------------------------

def test_routing_both_ways_unchanged_bytes(procs, rigs, scenario):
    rig = rigs(procs, "--scenario", str(scenario))
    rig.up()
    rig.pump(0.5)                                          # telemetry flowing, nominals answered
    # Ground -> vehicle: a GCS and the commander, several ids, a MAVLink 1 frame, odd sequence numbers.
    other = apm.MAVLink(None, srcSystem=77, srcComponent=42)
    other.seq = 200
    v1 = apm_v1.MAVLink(None, srcSystem=200, srcComponent=99)    # a MAVLink 1 frame
    v1.seq = 17
    sent = {
        "arm": rig.gcs.frame(apm.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)),
        "param read": rig.gcs.frame(apm.MAVLink_param_request_read_message(1, 1, b"MPC_XY_VEL_MAX", -1)),
        "ping": rig.cmdr.frame(apm.MAVLink_ping_message(123456789, 7, 0, 0)),
        "mode": rig.cmdr.frame(apm.MAVLink_command_long_message(1, 1, 176, 0, 129, 6, 0, 0, 0, 0, 0)),
        "foreign heartbeat": bytes(apm.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(other)),
        "debug vect": bytes(apm.MAVLink_debug_vect_message(b"odd", 42, 1.5, -2.5, 3.25).pack(other)),
        "v1 named int": bytes(apm_v1.MAVLink_named_value_int_message(1, b"v1", -7).pack(v1)),
    }
    assert sent["v1 named int"][0] == 0xFE and sent["arm"][0] == 0xFD
    t_sent = time.monotonic()
    for name, data in sent.items():
        (rig.cmdr if name in ("ping", "mode") else rig.gcs).send_raw(data)
    # Vehicle -> ground: every kind a vehicle sends.
    vsent = [rig.veh.send(m) for m in (
        apm.MAVLink_sys_status_message(1, 1, 1, 500, 12000, -1, 90, 0, 3, 0, 0, 0, 0),
        apm.MAVLink_command_ack_message(400, 0, 0, 0, 245, 190),
        apm.MAVLink_statustext_message(6, b"vehicle says hello", 0, 0),
        apm.MAVLink_heartbeat_message(2, 12, 157, 6 << 16, 4, 3),
        apm.MAVLink_attitude_message(rig.vehicle_ms(), 0.01, -0.02, 0.03, 0.0, 0.0, 0.0),
    )]
    got = lambda p, frames: all(any(d == f for _, d, _ in p.rx) for f in frames)  # noqa: E731
    assert rig.pump(5.0, until=lambda: got(rig.veh, sent.values()) and got(rig.cmdr, vsent)
                    and got(rig.gcs, vsent)), "not everything arrived"
    veh_raw = [d for t, d, _ in rig.veh.rx if t >= t_sent]
    for name, data in sent.items():
        assert veh_raw.count(data) == 1, name             # exactly once, byte for byte (ids, seq, CRC)
    for peer in (rig.cmdr, rig.gcs):                       # every ground endpoint, byte for byte
        raw = [d for _, d, _ in peer.rx]
        for data in vsent:
            assert raw.count(data) == 1
        # the vehicle's telemetry stream too: every frame it sent reached both endpoints unchanged
        sent_tlm = [d for t, d in rig.veh_sent if t_sent - 0.3 <= t <= t_sent]
        assert len(sent_tlm) > 10 and set(sent_tlm) <= set(raw)   # > 10: the rig's pace varies with load
    # The companion itself is a component: HEARTBEAT as ONBOARD_CONTROLLER from 1/191, to both sides.
    for peer in rig.peers:
        hb = [m for _, _, m in peer.of("HEARTBEAT") if m.get_srcComponent() == COMPANION]
        assert hb and hb[0].type == apm.MAV_TYPE_ONBOARD_CONTROLLER and hb[0].get_srcSystem() == 1
    # Nominal SET_ATTITUDE_TARGET is replaced, never forwarded: the vehicle gets them from 1/191 only.
    assert len(rig.nominals_sent) > 50
    nominal_raw = {d for _, d in rig.nominals_sent}
    sats = rig.vehicle_sats()
    assert len(sats) >= len(rig.nominals_sent) // 2
    assert not any(d in nominal_raw for _, d, _ in sats)
    assert all(sat_ok(m) is None and m.type_mask == 128 for _, _, m in sats), [sat_ok(m) for _, _, m in sats][:3]
    assert abs(sats[-1][2].thrust - HOVER) < 0.02
    # Our own messages carry a running sequence number (a GCS counts packet loss from it).
    seqs = [m.get_seq() for _, _, m in sats[-20:]]
    assert len(set(seqs)) > 1, seqs


# -- 2. refused setpoints -------------------------------------------------------------------------

def bypass_setpoints():
    return {
        "SET_ACTUATOR_CONTROL_TARGET": apm.MAVLink_set_actuator_control_target_message(
            0, 0, 1, 1, [1.0] * 8),
        "MANUAL_CONTROL": apm.MAVLink_manual_control_message(1, 1000, 0, 1000, 0, 0),
        "RC_CHANNELS_OVERRIDE": apm.MAVLink_rc_channels_override_message(1, 1, *([2000] * 8)),
    }


@pytest.mark.parametrize("allow", [False, True], ids=["default", "allow-manual-control"])
def test_refused_setpoints_never_reach_the_vehicle(procs, rigs, scenario, tmp_path, allow):
    args = ["--scenario", str(scenario)]
    if allow:
        cfg = tmp_path / "companion.toml"
        cfg.write_text('[companion]\nallow = ["MANUAL_CONTROL"]\n')
        args += ["--config", str(cfg)]
    rig = rigs(procs, *args)
    rig.up()
    rig.pump(0.3)
    t0 = time.monotonic()
    sent = {}
    for _ in range(3):                                     # repeated: refused every time, said once
        for name, msg in bypass_setpoints().items():
            sent.setdefault(name, []).append(rig.cmdr.send(msg))
    passing = {"MANUAL_CONTROL"} if allow else set()
    refused = set(sent) - passing
    want = lambda: all(first_text(rig.gcs, f"refused {n}", t0) for n in refused) and all(  # noqa: E731
        len([1 for _, d, _ in rig.veh.rx if d in sent[n]]) == 3 for n in passing)
    assert rig.pump(5.0, until=want), rig.gcs.texts()
    rig.pump(0.3)
    veh_types = {m.get_type() for t, _, m in rig.veh.rx if t >= t0}
    assert not refused & veh_types, refused & veh_types
    veh_raw = [d for _, d, _ in rig.veh.rx]
    for n in passing:
        assert [d for d in veh_raw if d in sent[n]] == sent[n]       # passed unchanged, in order
    for peer in (rig.cmdr, rig.gcs):                       # STATUSTEXT reaches every ground endpoint
        for n in refused:
            hits = [s for _, s in peer.texts(t0) if f"refused {n}" in s]
            assert len(hits) == 1 and "bypass" in hits[0], (n, hits)   # rate-limited: once, not per message
    for n in passing:
        assert not first_text(rig.gcs, f"refused {n}", t0)
    # Banner says what is refused.
    banner = rig.comp.stdout()
    line = [ln for ln in banner.splitlines() if "refused setpoints" in ln][0]
    assert ("MANUAL_CONTROL" in line) != allow and "RC_CHANNELS_OVERRIDE" in line
    assert rig.comp.stop(signal.SIGINT, check=True) == 130
    line = counters_line(rig.comp.stderr())
    assert counter(line, "bypass") == 3 * len(refused)


# -- 3. failsafes ------------------------------------------------------------------------------------

def cascade_toward(target, yaw=0.0):
    """A commander's nominal: the paper's cascade (companion.law.nominal) toward a fixed point."""
    from companion.law.nominal import nominal_command
    from companion.law.state import Model, VehicleState
    from mavlink_msgs.attitude import euler_to_rotmat
    from mavlink_msgs.profile import load_profile
    prof = load_profile("paper")
    model = Model.from_profile(prof)
    fmax = prof.actuator.thrust_max

    def nominal(att, lpn):
        s = VehicleState(att.time_boot_ms / 1e3, (lpn.x, lpn.y, lpn.z), (lpn.vx, lpn.vy, lpn.vz),
                         euler_to_rotmat(att.roll, att.pitch, att.yaw), (att.rollspeed, att.pitchspeed, att.yawspeed))
        c = nominal_command(s, target, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), yaw, prof.control, model, fmax)
        return c.p, c.q, c.r, min(1.0, max(0.0, c.F / fmax))
    return nominal


def read_truth(path: Path) -> list[dict]:
    lines = path.read_text().splitlines()
    head = lines[0].split(",")
    return [dict(zip(head, map(float, ln.split(",")))) for ln in lines[1:] if ln]


def start_plant(procs, scenario, tmp_path, *extra):
    plant = procs("plant", "-m", "plant", "--scenario", str(scenario), "--connect", "udpin:127.0.0.1:0",
                  "--truth-log", str(tmp_path / "truth.csv"), "--speed", "1", *extra)
    return plant, plant.local_port("udpin", timeout=20.0)


def test_failsafes_commander_then_telemetry_with_the_plant(procs, rigs, scenario, tmp_path):
    plant, port = start_plant(procs, scenario, tmp_path, "--rate-hz", "100")
    nominal = cascade_toward((5.0, 0.0, -3.0))
    rig = rigs(procs, "--scenario", str(scenario), vehicle_port=port, nominal=nominal)
    rig.up()
    cm = rig.cmdr
    assert rig.pump(10.0, until=lambda: rig.last_lpn is not None and rig.last_lpn.vx > 0.8), "never got going"
    # The commander stops while the vehicle flies at ~1 m/s toward the barrier.
    rig.cmdr_mode = None
    t_stop = rig.nominals_sent[-1][0]
    ms_stop = rig.last_lpn.time_boot_ms
    assert rig.pump(CMD_TMO + 3.0, until=lambda: first_text(cm, "commander silent", t_stop))
    t_hold, text = first_text(cm, "commander silent", t_stop)
    LATENCIES["commander silent (STATUSTEXT)"] = t_hold - t_stop
    assert CMD_TMO - 0.05 <= t_hold - t_stop <= CMD_TMO + 0.01 + SLACK, (t_hold - t_stop, text)
    # The GCS gets the same STATUSTEXT (its socket may be read a turn later than the commander's).
    assert rig.pump(1.0, until=lambda: first_text(rig.gcs, "commander silent", t_stop))
    rig.pump(4.0)                                          # the hold brakes
    # Resume: the next nominal ends the hold.
    rig.cmdr_mode = "tick"
    rig.nominal = cascade_toward((rig.last_lpn.x, rig.last_lpn.y, -3.0))
    t_resume = time.monotonic()
    assert rig.pump(3.0, until=lambda: first_text(cm, "commander back", t_resume))
    LATENCIES["commander back (STATUSTEXT)"] = first_text(cm, "commander back", t_resume)[0] - t_resume
    ms_resume = rig.last_lpn.time_boot_ms
    rig.pump(1.0)
    # Telemetry stops (the plant is paused, SIGSTOP): blind level hold; resumes on SIGCONT.
    plant.send_signal(signal.SIGSTOP)
    t_pause = time.monotonic()
    assert rig.pump(TLM_TMO + 3.0, until=lambda: first_text(cm, "telemetry silent", t_pause))
    t_blind = first_text(cm, "telemetry silent", t_pause)[0]
    last_tlm = max(t for t, _, m in cm.rx if m.get_type() == "LOCAL_POSITION_NED")
    LATENCIES["telemetry silent (STATUSTEXT, from the last telemetry)"] = t_blind - last_tlm
    assert TLM_TMO - 0.05 <= t_blind - last_tlm <= TLM_TMO + 0.01 + SLACK
    rig.pump(0.5)
    plant.send_signal(signal.SIGCONT)
    t_cont = time.monotonic()
    assert rig.pump(3.0, until=lambda: first_text(cm, "telemetry back", t_cont))
    LATENCIES["telemetry back (STATUSTEXT, from SIGCONT)"] = first_text(cm, "telemetry back", t_cont)[0] - t_cont
    rig.pump(1.5)
    assert plant.stop(signal.SIGTERM, check=True) == 0, plant.stderr()
    assert rig.comp.stop(signal.SIGINT, check=True) == 130
    print("\nlatencies:", {k: round(v, 3) for k, v in LATENCIES.items()})
    # The plant never timed out: the companion kept commanding it through both holds.
    plant_texts = [s for _, s in cm.texts() if "timeout" in s.lower()]
    assert not plant_texts, plant_texts
    truth = read_truth(tmp_path / "truth.csv")
    assert truth[-1]["t"] > ms_resume / 1000 + 2.0
    for row in truth:                                      # inside the barriers all along (noise-free)
        assert abs(row["x"]) <= 2.0 + 0.005 and abs(row["y"]) <= 2.0 + 0.005, row
        assert abs(row["z"] + 3.0) < 0.5, row
        tilt = math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (row["qx"] ** 2 + row["qy"] ** 2))))
        assert tilt <= 0.6 + 0.01, row                      # the tilt barrier
    cmd_ok = [all(math.isfinite(r[k]) for k in ("cmd_thrust", "cmd_p", "cmd_q", "cmd_r")) for r in truth]
    assert all(cmd_ok[cmd_ok.index(True):])                 # once commanded, never an invalid command
    hold = [r for r in truth if ms_stop / 1000 + CMD_TMO + 3.0 <= r["t"] <= ms_resume / 1000]
    assert hold, "no truth in the hold"
    x0 = [r for r in truth if r["t"] >= ms_stop / 1000][0]
    assert x0["vx"] > 0.8
    for r in hold:                                          # braked: velocity ~0, stays put
        assert math.hypot(r["vx"], r["vy"]) < 0.1 and abs(r["vz"]) < 0.1, r
    brake = [r for r in truth if ms_stop / 1000 <= r["t"] <= ms_resume / 1000]
    print(f"braking hold: from vx {x0['vx']:.2f} m/s at x {x0['x']:.2f} m; stopped at x {hold[-1]['x']:.3f} m "
          f"(max x {max(r['x'] for r in brake):.3f} m), |v| {math.hypot(hold[-1]['vx'], hold[-1]['vy']):.4f} m/s")


def test_blind_hold_commands_when_telemetry_stops(procs, rigs, scenario):
    """A fake vehicle goes silent: what reaches it is the blind level hold, and nothing else."""
    rig = rigs(procs, "--scenario", str(scenario), tlm_hz=250.0)
    rig.up()
    rig.cmdr_mode = "stream"                               # a MAVSDK-like commander, 20 Hz on its own clock
    rig.pump(1.0)
    assert first_text(rig.cmdr, "telemetry silent") is None
    rig.tlm_live = False
    t_stop = time.monotonic()
    assert rig.pump(TLM_TMO + 3.0, until=lambda: first_text(rig.cmdr, "telemetry silent", t_stop))
    t_text = first_text(rig.cmdr, "telemetry silent", t_stop)[0]
    rig.pump(1.0)
    rig.tlm_live = True
    t_back = time.monotonic()
    assert rig.pump(3.0, until=lambda: first_text(rig.cmdr, "telemetry back", t_back))
    t_text_back = first_text(rig.cmdr, "telemetry back", t_back)[0]
    rig.pump(0.5)
    sats = rig.vehicle_sats()
    assert all(sat_ok(m) is None for _, _, m in sats), [sat_ok(m) for _, _, m in sats if sat_ok(m)][:3]
    during = [(t, m) for t, _, m in sats if t_stop <= t < t_back]
    blind = [(t, m) for t, m in during if m.type_mask & 7 == 7]
    assert blind, "no blind hold"
    t_first = blind[0][0]
    LATENCIES["blind hold (first SET_ATTITUDE_TARGET at a fake vehicle)"] = t_first - t_stop
    LATENCIES["telemetry silent (STATUSTEXT, fake vehicle)"] = t_text - t_stop
    LATENCIES["telemetry back (STATUSTEXT, fake vehicle)"] = t_text_back - t_back
    assert TLM_TMO - 0.05 <= t_first - t_stop <= TLM_TMO + 0.004 + SLACK
    # Before the bound: the last rate commands; after it: blind holds only (the 20 Hz nominals are not obeyed).
    assert all(t < t_first for t, m in during if m.type_mask != 7), "a rate command during the blind hold"
    for _, m in blind:
        assert m.type_mask == 7                           # rates ignored; attitude and thrust used
        assert abs(m.q[0] - 1.0) < 1e-6 and max(abs(v) for v in m.q[1:]) < 1e-6   # level (yaw 0 here)
        assert abs(m.thrust - HOVER) < 1e-4
    span = blind[-1][0] - blind[0][0]
    rate = (len(blind) - 1) / span
    LATENCIES["blind hold rate (Hz)"] = rate
    assert 12.0 <= rate <= 25.0, rate
    after = [m for t, _, m in sats if t >= t_text_back]
    assert after and all(m.type_mask == 128 for m in after)
    print("\nlatencies:", {k: round(v, 3) for k, v in LATENCIES.items()})


# -- 4. bad input ---------------------------------------------------------------------------------------

def corrupt(data: bytes) -> bytes:
    b = bytearray(data)
    b[-1] ^= 0x5A                                         # CRC no longer matches
    return bytes(b)


def bad_frames(peer: Peer, rng: random.Random) -> list[bytes]:
    """Malformed datagrams of every sort, framed by ``peer`` (the commander or the vehicle)."""
    f = peer.frame
    good = [f(apm.MAVLink_set_attitude_target_message(0, 1, 1, 128, [0, 0, 0, 0], 0.1, 0.0, 0.0, HOVER)),
            f(apm.MAVLink_attitude_message(5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)),
            f(apm.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3))]
    out = [bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300))) for _ in range(30)]   # random bytes
    out += [g[:rng.randint(1, len(g) - 1)] for g in good for _ in range(5)]                   # truncated
    out += [corrupt(g) for g in good]                                                        # CRC errors
    out += [b"\xfd" + bytes([200]) + b"\x00" * 8, b"\xfe\xff" + b"\x01" * 20]                  # bogus lengths
    return out


def bad_setpoints(ms: int) -> list:
    nan, inf = math.nan, math.inf
    m = apm.MAVLink_set_attitude_target_message
    return [m(ms, 1, 1, 128, [0, 0, 0, 0], nan, 0, 0, HOVER),
            m(ms, 1, 1, 128, [0, 0, 0, 0], 0, inf, 0, HOVER),
            m(ms, 1, 1, 128, [0, 0, 0, 0], 0, 0, -inf, HOVER),
            m(ms, 1, 1, 128, [0, 0, 0, 0], 0, 0, 0, nan),
            m(ms, 1, 1, 128, [0, 0, 0, 0], 0, 0, 0, inf),
            m(ms, 1, 1, 128, [0, 0, 0, 0], 0, 0, 0, 1.5),
            m(ms, 1, 1, 128, [0, 0, 0, 0], 0, 0, 0, -0.1),
            m(ms, 1, 1, 128, [0, 0, 0, 0], 1e6, 0, 0, HOVER),          # beyond any gyro
            m(ms, 1, 1, 7, [2.0, 0, 0, 0], 0, 0, 0, HOVER),            # attitude used, not unit
            m(ms, 1, 1, 7, [nan, 0, 0, 0], 0, 0, 0, HOVER),
            m(ms, 1, 1, 0b11111111, [0, 0, 0, 0], 0, 0, 0, HOVER),     # unknown bits
            m(ms, 7, 1, 128, [0, 0, 0, 0], 3.0, 0, 0, 1.0)]            # another system's setpoint


def test_bad_input_at_every_socket(procs, rigs, scenario):
    rng = random.Random(4)
    rig = rigs(procs, "--scenario", str(scenario))
    rig.up()
    rig.pump(0.5)
    t0 = time.monotonic()
    # From the commander side: garbage, truncated, CRC errors, and invalid setpoints (some repeated).
    for data in bad_frames(rig.cmdr, rng):
        rig.cmdr.send_raw(data)
        rig.pump(0.001)
    for _ in range(3):
        for msg in bad_setpoints(rig.vehicle_ms()):
            rig.cmdr.send(msg)
            rig.pump(0.005)
    # From the GCS side too, and from the vehicle side: garbage and non-finite telemetry.
    for data in bad_frames(rig.gcs, rng):
        rig.gcs.send_raw(data)
    nan, inf = math.nan, math.inf
    for data in bad_frames(rig.veh, rng):
        rig.veh.send_raw(data)
        rig.pump(0.001)
    for _ in range(3):
        ms = rig.vehicle_ms()
        rig.veh.send(apm.MAVLink_attitude_message(ms, nan, 0.0, 0.0, 0.0, inf, 0.0))
        rig.veh.send(apm.MAVLink_local_position_ned_message(ms, nan, 0.0, -inf, 0.0, 0.0, nan))
        rig.pump(0.01)
    # A flood at both sockets: 2 x 10 000 datagrams in ~2 s, a mix of garbage and invalid setpoints.
    flood_cmdr = [rig.cmdr.frame(m) for m in bad_setpoints(0)] + bad_frames(rig.cmdr, rng)[:40]
    flood_veh = bad_frames(rig.veh, rng)[:40] + [rig.veh.frame(apm.MAVLink_attitude_message(
        0, nan, nan, nan, nan, nan, nan))]
    t_flood = time.monotonic()
    for i in range(10_000):
        rig.cmdr.send_raw(flood_cmdr[i % len(flood_cmdr)])
        rig.veh.send_raw(flood_veh[i % len(flood_veh)])
        if i % 500 == 499:                                   # pace: ~2 s, serving the endpoints meanwhile
            rig.pump(max(0.0, t_flood + 2.0 * (i + 1) / 10_000 - time.monotonic()))
    flood_s = time.monotonic() - t_flood
    assert rig.comp.alive(), rig.comp.stderr()
    # Still answering afterwards: a valid nominal is made safe, a parameter read is answered.
    t_after = time.monotonic()
    good = rig.send_nominal(0.2, 0.0, 0.0, HOVER, ms=rig.vehicle_ms())
    rig.gcs.send(apm.MAVLink_param_request_read_message(1, COMPANION, b"QS_LP_LIM1", -1))
    assert rig.pump(10.0, until=lambda: rig.gcs.of("PARAM_VALUE", t_after) and rig.vehicle_sats(t_after)), \
        "the companion no longer answers"
    LATENCIES["answer after the flood"] = min(t for t, _, _ in rig.vehicle_sats(t_after)) - t_after
    rig.pump(0.5)
    assert rig.comp.alive()
    # Nothing unsafe or invalid ever reached the vehicle, and no invalid frame was forwarded to it.
    sats = rig.vehicle_sats()
    assert sats and all(sat_ok(m) is None for _, _, m in sats), [sat_ok(m) for _, _, m in sats if sat_ok(m)][:3]
    assert good not in {d for _, d, _ in rig.veh.rx}
    for t, d, m in rig.veh.rx:
        assert m.get_srcSystem() != 245 or m.get_type() not in ("SET_ATTITUDE_TARGET",), m
    assert all(m.get_srcComponent() == COMPANION for t, _, m in rig.veh.rx if t >= t0 and m.get_srcSystem() == 1)
    # Invalid telemetry was not taken for a state (the hover answer stayed sane throughout).
    assert all(abs(m.thrust - HOVER) < 0.1 for t, _, m in sats if m.type_mask == 128)
    # Reported: STATUSTEXT on the ground for each kind of refusal ...
    texts = [s for _, s in rig.gcs.texts(t0)]
    assert any("refused setpoint" in s for s in texts), texts
    assert any("refused SET_ATTITUDE_TARGET for system 7" in s for s in texts), texts
    assert any("input" in s and "bad" in s for s in texts), texts
    # ... and in the counters line on stderr (the final report, on SIGINT).
    assert rig.comp.stop(signal.SIGINT, check=True) == 130
    err = rig.comp.stderr()
    assert "Traceback" not in err, err
    line = counters_line(err)
    print(f"\nflood: 20 000 datagrams in {flood_s:.2f} s; {line}")
    assert counter(line, "bad data") >= 100 and counter(line, "truncated") >= 30, line
    assert counter(line, "setpoint") >= 33 and counter(line, "target") >= 3, line


# -- 5. parameters ---------------------------------------------------------------------------------------

def test_parameters_with_a_plain_pymavlink_gcs(procs, rigs, scenario):
    rig = rigs(procs, "--scenario", str(scenario))
    gcs = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190,
                                     dialect="ardupilotmega")
    try:
        gport = gcs.port.getsockname()[1]
        rig.comp.kill()                                     # restart with the mavutil GCS as a second GCS
        rig.comp = procs("companion2", "-m", "companion", "run", "--vehicle", f"udpout:127.0.0.1:{rig.veh.port}",
                         "--commander", f"udpout:127.0.0.1:{rig.cmdr.port}", "--gcs",
                         f"udpout:127.0.0.1:{rig.gcs.port}", "--gcs", f"udpout:127.0.0.1:{gport}",
                         "--scenario", str(scenario), "--allow-unsigned-params")
        rig.up()
        got: list = []
        mark = [0]
        _mav_send = gcs.mav.send

        def send_and_mark(msg, *a, **k):      # every request: answers are looked for from here on
            mark[0] = len(got)
            return _mav_send(msg, *a, **k)
        gcs.mav.send = send_and_mark

        def recv(pred, timeout, since=None):
            """The first message matching pred among those received since index `since` (default:
            since the last send), waiting up to timeout."""
            for m in got[mark[0] if since is None else since:]:
                if pred(m):
                    return m
            end = time.monotonic() + timeout
            while time.monotonic() < end:
                rig.pump(0.005)
                m = gcs.recv_match(blocking=True, timeout=0.02)
                while m is not None:
                    got.append(m)
                    if pred(m):
                        return m
                    m = gcs.recv_match(blocking=False)
            return None

        assert recv(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == COMPANION, 10.0)
        gcs.target_system, gcs.target_component = 1, COMPANION
        # PARAM_REQUEST_LIST -> every QS_* parameter, indices 0..n-1, count consistent.
        gcs.mav.param_request_list_send(1, COMPANION)
        start = mark[0]
        first = recv(lambda m: m.get_type() == "PARAM_VALUE", 5.0)
        assert first is not None
        n = first.param_count
        listed = lambda: [m for m in got[start:] if m.get_type() == "PARAM_VALUE"]  # noqa: E731
        recv(lambda m: len(listed()) >= n, 5.0)
        recv(lambda m: False, 0.3)                           # and nothing more
        assert len(listed()) == n, (len(listed()), n)
        values = {m.param_index: m for m in listed()}
        assert sorted(values) == list(range(n)) and all(v.param_count == n for v in values.values())
        names = [values[i].param_id for i in range(n)]
        assert all(s.startswith("QS_") for s in names) and len(set(names)) == n
        for need in ("QS_LP_LIM1", "QS_LP_C1", "QS_LP_R", "QS_LP_POLE1", "QS_LP_EN", "QS_TL_LIM1",
                     "QS_CMD_TMO", "QS_TLM_TMO"):
            assert need in names, need
        assert values[names.index("QS_LP_LIM1")].param_value == 2.0
        assert all(v.get_srcSystem() == 1 and v.get_srcComponent() == COMPANION for v in values.values())
        # The list for the companion is not forwarded to the vehicle.
        assert not rig.veh.of("PARAM_REQUEST_LIST")
        # PARAM_REQUEST_READ by name and by index.
        gcs.mav.param_request_read_send(1, COMPANION, b"QS_CMD_TMO", -1)
        pv = recv(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "QS_CMD_TMO", 3.0)
        assert pv is not None and abs(pv.param_value - 0.5) < 1e-6
        gcs.mav.param_request_read_send(1, COMPANION, b"", names.index("QS_TL_LIM1"))
        pv = recv(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "QS_TL_LIM1", 3.0)
        assert pv is not None and abs(pv.param_value - 0.6) < 1e-6
        # PARAM_SET: echoed with the new value.
        gcs.mav.param_set_send(1, COMPANION, b"QS_LP_LIM1", 1.5, apm.MAV_PARAM_TYPE_REAL32)
        pv = recv(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "QS_LP_LIM1", 3.0)
        assert pv is not None and pv.param_value == 1.5 and pv.param_index == names.index("QS_LP_LIM1")
        # An invalid value: PARAM_VALUE with the value still in force, and a STATUSTEXT saying why.
        gcs.mav.param_set_send(1, COMPANION, b"QS_LP_LIM1", -1.0, apm.MAV_PARAM_TYPE_REAL32)
        pv = recv(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "QS_LP_LIM1", 3.0)
        assert pv is not None and pv.param_value == 1.5
        st = recv(lambda m: m.get_type() == "STATUSTEXT" and "QS_LP_LIM1" in m.text, 3.0)
        assert st is not None and "refused" in st.text
        gcs.mav.param_set_send(1, COMPANION, b"QS_LP_LIM1", math.nan, apm.MAV_PARAM_TYPE_REAL32)
        pv = recv(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "QS_LP_LIM1", 3.0)
        assert pv is not None and pv.param_value == 1.5
        # An unknown name: a STATUSTEXT.
        gcs.mav.param_set_send(1, COMPANION, b"QS_NO_SUCH", 1.0, apm.MAV_PARAM_TYPE_REAL32)
        st = recv(lambda m: m.get_type() == "STATUSTEXT" and "QS_NO_SUCH" in m.text, 3.0)
        assert st is not None and "no parameter" in st.text
        # The value stays in force; STATUSTEXTs reached the other GCS too.
        gcs.mav.param_request_read_send(1, COMPANION, b"QS_LP_LIM1", -1)
        pv = recv(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "QS_LP_LIM1", 3.0)
        assert pv is not None and pv.param_value == 1.5
        assert first_text(rig.gcs, "QS_NO_SUCH")
        # A PARAM_SET for the vehicle's own parameters is the vehicle's business: forwarded unchanged.
        t1 = time.monotonic()
        data = rig.gcs.send(apm.MAVLink_param_set_message(1, 1, b"MPC_XY_VEL_MAX", 3.0, 9))
        assert rig.pump(3.0, until=lambda: any(d == data for _, d, _ in rig.veh.rx))
        assert not [m for _, _, m in rig.gcs.of("PARAM_VALUE", t1) if m.param_id == "MPC_XY_VEL_MAX"]
    finally:
        gcs.close()


def test_limit_changed_in_flight_and_barrier_values(procs, rigs, scenario, tmp_path):
    """The paper's mid-flight change is one PARAM_SET: the next commands obey the new limit (truth).

    The commander pushes toward x = 5 m; the lateral barrier (±2 m) holds the vehicle near x = 2 m.
    QS_LP_LIM1 = 1.0 then puts it outside the new set: it is brought back, and once inside
    (x <= 1 m on the truth) it stays inside, within 5 mm."""
    plant, port = start_plant(procs, scenario, tmp_path)
    rig = rigs(procs, "--scenario", str(scenario), "--allow-unsigned-params", vehicle_port=port,
               nominal=cascade_toward((5.0, 0.0, -3.0)))
    rig.up()
    held = lambda: rig.last_lpn is not None and rig.last_lpn.x > 1.8 and abs(rig.last_lpn.vx) < 0.05  # noqa: E731
    assert rig.pump(15.0, until=held), f"not held at the 2 m limit: {rig.last_lpn}"
    t_set = time.monotonic()
    ms_set = rig.last_lpn.time_boot_ms
    x_set = rig.last_lpn.x
    rig.gcs.send(apm.MAVLink_param_set_message(1, COMPANION, b"QS_LP_LIM1", 1.0, apm.MAV_PARAM_TYPE_REAL32))
    echo = lambda: [m for _, _, m in rig.gcs.of("PARAM_VALUE", t_set) if m.param_id == "QS_LP_LIM1"]  # noqa: E731
    assert rig.pump(3.0, until=echo)
    assert echo()[0].param_value == 1.0
    t_nvf = time.monotonic()
    assert rig.pump(10.0, until=lambda: rig.last_lpn.x <= 1.0), f"never back inside: {rig.last_lpn}"
    t_in = time.monotonic()
    LATENCIES["back inside the new limit (wall s)"] = t_in - t_set
    rig.pump(3.0)
    t_end = time.monotonic()
    assert plant.stop(signal.SIGTERM, check=True) == 0, plant.stderr()
    # NAMED_VALUE_FLOAT with each active barrier's h, at a few Hz, to every ground endpoint.
    for peer in (rig.cmdr, rig.gcs):
        for code in ("LP", "TL"):
            nv = [(t, m) for t, _, m in peer.of("NAMED_VALUE_FLOAT", t_nvf) if m.name == f"QS_h_{code}"]
            rate = len(nv) / (t_end - t_nvf)
            LATENCIES[f"NAMED_VALUE_FLOAT QS_h_{code} rate (Hz)"] = rate
            assert 2.0 <= rate <= 8.0, (code, rate)
            assert all(math.isfinite(m.value) and m.value <= 1.0 for _, m in nv)
            assert all(m.get_srcComponent() == COMPANION for _, m in nv)
    lp = [(t, m.value) for t, _, m in rig.gcs.of("NAMED_VALUE_FLOAT", t_nvf) if m.name == "QS_h_LP"]
    assert lp[0][1] < 0                       # the next values already use the new limit (outside it)
    assert all(-0.1 < h < 0.5 for t, h in lp if t > t_in + 0.5)   # then inside, near it
    truth = read_truth(tmp_path / "truth.csv")
    after = [r for r in truth if r["t"] > ms_set / 1000]
    entered = [r for r in after if r["x"] <= 1.0]
    assert entered, "the truth never entered the new set"
    t_entered = entered[0]["t"]
    x_max = max(r["x"] for r in after if r["t"] >= t_entered)
    x_max_before = max(r["x"] for r in truth if r["t"] <= ms_set / 1000)
    tail = [r for r in after if r["t"] >= t_entered]
    print(f"\nQS_LP_LIM1 2.0 -> 1.0 at x {x_set:.3f} m (max x before {x_max_before:.4f} m): inside after "
          f"{t_entered - ms_set / 1000:.2f} s, max x afterwards {x_max:.4f} m over {tail[-1]['t'] - t_entered:.1f} s; "
          f"h_LP of the estimate {min(h for _, h in lp):.4f} .. {max(h for _, h in lp):.4f}; "
          f"rates {({k: round(v, 2) for k, v in LATENCIES.items() if 'rate' in k})}")
    assert x_max_before <= 2.0 + 0.005
    assert x_max <= 1.0 + 0.005, x_max
    assert x_max > 0.9                         # and the commander really pushed it there
    assert tail[-1]["t"] - t_entered > 2.5


def test_if_the_companion_dies_the_vehicle_brakes_and_holds(procs, rigs, scenario, tmp_path):
    """At start-up the companion sets the vehicle's own offboard-loss failsafe to a braking hold (PX4:
    COM_OF_LOSS_T 0.2 s, COM_OBL_RC_ACT 5 = Hold) and says so; after `kill -9` of the companion mid-flight
    the vehicle (the plant's truth) brakes and holds instead of coasting on its last command (measured
    before: 5 m out).  Until the timeout it flies on the last body rates: the timeout is kept short."""
    plant, port = start_plant(procs, scenario, tmp_path, "--rate-hz", "100")
    rig = rigs(procs, "--scenario", str(scenario), vehicle_port=port, nominal=cascade_toward((1.8, 0.0, -3.0)))
    rig.up()
    assert rig.pump(5.0, until=lambda: first_text(rig.gcs, "vehicle failsafe if this companion stops")), \
        rig.comp.stderr()
    text = first_text(rig.gcs, "vehicle failsafe if this companion stops")[1]
    assert "COM_OBL_RC_ACT 5" in text and "COM_OF_LOSS_T 0.2" in text
    # The vehicle's own parameters say so too (read through the companion, as a GCS would).
    t_ask = time.monotonic()
    for name in (b"COM_OBL_RC_ACT", b"COM_OF_LOSS_T"):
        rig.gcs.send(apm.MAVLink_param_request_read_message(1, 1, name, -1))
    values = lambda: {m.param_id: m for _, _, m in rig.gcs.of("PARAM_VALUE", t_ask) if m.get_srcComponent() == 1}  # noqa: E731
    assert rig.pump(3.0, until=lambda: {"COM_OBL_RC_ACT", "COM_OF_LOSS_T"} <= set(values()))
    v = values()
    assert struct.unpack("<i", struct.pack("<f", v["COM_OBL_RC_ACT"].param_value))[0] == 5   # PX4: byte-wise INT32
    assert abs(v["COM_OF_LOSS_T"].param_value - 0.2) < 1e-6
    assert rig.pump(10.0, until=lambda: rig.last_lpn is not None and rig.last_lpn.vx > 0.6), "never got going"
    ms_kill, vx_kill, x_kill = rig.last_lpn.time_boot_ms, rig.last_lpn.vx, rig.last_lpn.x
    rig.comp.proc.kill()                        # SIGKILL: no goodbye, no last command
    rig.comp.proc.wait(timeout=5)
    time.sleep(4.0)
    assert plant.stop(signal.SIGTERM, check=True) == 0, plant.stderr()
    truth = read_truth(tmp_path / "truth.csv")
    after = [r for r in truth if r["t"] >= ms_kill / 1000]
    assert after[-1]["t"] - ms_kill / 1000 > 3.5
    v0 = after[0]["vx"]
    # For COM_OF_LOSS_T the last command flies on (at most ~g of horizontal acceleration: 45° of tilt), then
    # the Hold brakes at the plant's lean limit (3 m/s²) after its tilt lag (the plant's failsafe tests
    # measure ~0.35 m at 2 m/s) — a coast would go v·4 s.
    T, a = 0.2, 9.81
    v1 = v0 + a * T
    bound = v0 * T + 0.5 * a * T * T + v1 * v1 / (2 * 3.0) + 0.35
    travel = max(r["x"] for r in after) - after[0]["x"]
    last2 = [r for r in after if r["t"] >= after[-1]["t"] - 1.5]
    drift = max(r["x"] for r in last2) - min(r["x"] for r in last2)
    print(f"\ncompanion killed at x {x_kill:.2f} m, vx {vx_kill:.2f} m/s: the vehicle travelled {travel:.3f} m "
          f"(bound {bound:.3f}), then drifted {drift * 1000:.1f} mm in 1.5 s, |v| {math.hypot(last2[-1]['vx'], last2[-1]['vy']):.3f} m/s")
    assert travel <= bound, (travel, bound)
    assert math.hypot(last2[-1]["vx"], last2[-1]["vy"]) < 0.05 and drift < 0.05
    assert "Hold" in plant.stderr() or any("Hold" in s for _, s in rig.gcs.texts()), plant.stderr()[-2000:]


def test_a_lowered_telemetry_rate_is_re_requested_and_not_flown_on(procs, rigs, scenario):
    """MAVProxy with its defaults re-requests every stream at 4 Hz on a shared link (measured: the
    companion's 100 Hz fell to 4 Hz and the hover crashed, no warning).  The companion says so, asks the
    vehicle for the old rate again (SET_MESSAGE_INTERVAL for ATTITUDE and LOCAL_POSITION_NED), and below
    20 Hz sends nothing, so the vehicle's own failsafe holds; at the old rate again, it commands again."""
    rig = rigs(procs, "--scenario", str(scenario))
    rig.cmdr_mode = "stream"
    rig.up()
    assert rig.pump(3.0, until=lambda: len(rig.vehicle_sats()) > 100)
    rig.tlm_hz = 4.0                                   # someone lowered the streams
    t_low = time.monotonic()
    assert rig.pump(3.0, until=lambda: first_text(rig.gcs, "telemetry at", t_low)), [s for _, s in rig.gcs.texts(t_low)]
    text = first_text(rig.gcs, "telemetry at", t_low)[1]
    assert "was " in text and "asking the vehicle again" in text, text
    assert rig.pump(3.0, until=lambda: first_text(rig.gcs, "not commanding below 20 Hz", t_low))
    t_said = first_text(rig.gcs, "not commanding below 20 Hz", t_low)[0]
    asks = [m for _, _, m in rig.veh.of("COMMAND_LONG", t_low) if m.command == apm.MAV_CMD_SET_MESSAGE_INTERVAL]
    assert {int(m.param1) for m in asks} == {30, 32} and all(abs(m.param2 - 1e4) < 2e3 for m in asks), asks
    rig.pump(1.5)
    quiet_from = t_said + 0.1
    assert [m for t, _, m in rig.veh.of("SET_ATTITUDE_TARGET", quiet_from)
            if m.get_srcComponent() == COMPANION] == []    # not flown on 4 Hz
    rig.tlm_hz = 100.0                                 # the vehicle honours the request
    t_back = time.monotonic()
    assert rig.pump(3.0, until=lambda: first_text(rig.gcs, "telemetry back at", t_back))
    assert rig.pump(2.0, until=lambda: len([1 for t, _, m in rig.veh.of("SET_ATTITUDE_TARGET", t_back)
                                            if m.get_srcComponent() == COMPANION]) > 20)


def test_a_flood_on_a_ground_socket_does_not_starve_the_vehicle_loop(procs, rigs, scenario):
    """Measured before: 50,000 datagrams at the companion stalled it 857 ms, a false "telemetry silent" and a
    blind hold.  Work per wake-up is bounded, vehicle first: through a flood of valid PARAM_REQUEST_LISTs (each
    one costs the companion a whole parameter list) the vehicle keeps getting safe commands."""
    rig = rigs(procs, "--scenario", str(scenario))
    rig.cmdr_mode = "stream"
    rig.up()
    assert rig.pump(3.0, until=lambda: len(rig.vehicle_sats()) > 100)
    flood = rig.gcs.frame(apm.MAVLink_param_request_list_message(1, COMPANION))
    flooder = rig.gcs.sock      # the GCS's own socket: a udpout link hears only its peer (a stranger's is dropped)
    t0 = time.monotonic()
    sent = 0
    while sent < 50_000 and time.monotonic() - t0 < 8.0:
        for _ in range(500):
            try:
                flooder.sendto(flood, rig.gcs.addr)
                sent += 1
            except BlockingIOError:
                break
        rig.pump(0.005)
    t1 = time.monotonic()
    rig.pump(1.0)
    cmds = sorted(t for t, _, m in rig.vehicle_sats(t0) if m.get_srcComponent() == COMPANION)
    gaps = [b - a for a, b in zip(cmds, cmds[1:])] + [t1 - cmds[-1]] if cmds else [t1 - t0]
    print(f"\nflood: {sent} PARAM_REQUEST_LISTs in {t1 - t0:.2f} s; safe commands meanwhile {len(cmds)}, "
          f"longest gap {max(gaps) * 1000:.0f} ms")
    assert sent >= 10_000
    assert not first_text(rig.gcs, "telemetry silent", t0) and not first_text(rig.cmdr, "telemetry silent", t0)
    assert max(gaps) < 0.1, max(gaps)       # 10 telemetry ticks: measured 17 ms (229 ms unbounded, 1.7 s unthrottled)


def test_a_companion_restarted_beside_a_flying_vehicle_commands_again():
    """Real processes: a real-time plant flying unified with fly, the companion launched and killed three times
    (bench part 7); every launch commands again (its 'first safe command N s after launch' line)."""
    from companion.tools.bench import bench_startup
    res = bench_startup(3)
    print(f"\nstart-up: {res}")
    assert res["commanded"] == 3 and res["failed"] == 0, res
