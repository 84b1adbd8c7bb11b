"""Trust (issue 13): the attacks the policy (companion/runtime/policy.py) is meant to stop, each made for real
over loopback UDP between real processes, and judged on the bundled plant's TRUTH log.

The vehicle is the plant in real time (scenario: hover at 3 m, lateral position barrier x, y within ±2 m,
tilt ±0.6 rad); the commander (245/190, like MAVSDK) flies the paper's cascade toward x = 5 m, so the
barrier is working the whole time the attacks are made; the GCS is 255/190.  Every peer is plain pymavlink
(test_companion_e2e's Peer/Rig).  Three flights, one per companion configuration:

* ``test_commander_and_gcs_attacks_in_one_flight`` (no key, QS_* read-only): the GCS's unsigned QS_* writes;
  the commander's force-disarm and disarm in flight, mode changes that leave the filter (DO_SET_MODE, SET_MODE),
  DO_REPOSITION, a guided MISSION_ITEM_INT, MISSION_COUNT, a vehicle PARAM_SET; spoofed vehicle traffic at the
  companion's udpout vehicle socket; and the operator's own reads, REQUEST_MESSAGE and disarm, which are
  forwarded.
* ``test_spoofed_vehicle_strangers_and_commander_writes`` (``--allow-unsigned-params``, the vehicle link
  ``udpin``): a spoofer sends system-2 HEARTBEATs and fake telemetry (at rest at x = 0, as system 2 and as
  system 1, stamped just after the plant's newest) to the companion's vehicle port; a stranger's socket sends
  QS_LP_EN = 0 to its GCS and commander ports; the commander writes QS_*.  (Measured with the vehicle link's
  address lock removed: the fake system-1 telemetry took the truth to x = 2.034 m.)
* ``test_signed_parameter_writes`` (``--signing-key``): signed write accepted (the truth obeys it), replay,
  wrong key, unsigned.
* ``test_command_int_reposition_...`` (a fake vehicle): DO_REPOSITION as a COMMAND_INT, refused from the
  commander, forwarded from the GCS.

Every refusal is checked where the policy says it shows (STATUSTEXT on every ground link, COMMAND_ACK DENIED,
MISSION_ACK DENIED, PARAM_VALUE of the unchanged value) and counted (the companion's final stderr report:
``refusals: KEY n, ...`` and ``dropped: ... foreign address n, bad signature n, replayed n``).
"""
import math
import os
import re
import signal
import socket
import sys
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as apm  # noqa: E402

import pytest  # noqa: E402
from procs import free_udp_port  # noqa: E402
from test_companion_e2e import (COMPANION, Rig, cascade_toward, counters_line, first_text,  # noqa: E402,F401
                                procs, read_truth, rigs, scenario, start_plant)

from mavlink_msgs.signing import now_ticks, passphrase_to_key  # noqa: E402

DENIED = apm.MAV_RESULT_DENIED            # 4
ACCEPTED = apm.MAV_RESULT_ACCEPTED
LIMIT, TOL = 2.0, 0.005                   # the scenario's lateral limit; the truth's allowance beyond it
TILT_MAX = 0.6 + 0.01
TARGET = (5.0, 0.0, -3.0)                 # where the commander pushes: 3 m beyond the barrier
CMDR = "commander 245/190"
GCS = "gcs 255/190"
FIGURES: dict[str, object] = {}


# -- helpers -------------------------------------------------------------------------------------------

def fly_to_the_limit(rig: Rig, limit: float = LIMIT, timeout: float = 15.0) -> None:
    """Serve until the vehicle is held at the limit by the barrier (the commander pushing beyond it)."""
    held = lambda: rig.last_lpn is not None and rig.last_lpn.x > limit - 0.2 and abs(rig.last_lpn.vx) < 0.05  # noqa: E731
    assert rig.pump(timeout, until=held), f"not held at the {limit} m limit: {rig.last_lpn} {rig.comp.stderr()[-2000:]}"


def said(rig: Rig, needle: str, since: float, timeout: float = 3.0) -> str:
    """The STATUSTEXT containing ``needle`` (reassembled), once it has reached every ground link."""
    ok = rig.pump(timeout, until=lambda: all(first_text(p, needle, since) for p in (rig.cmdr, rig.gcs)))
    assert ok, f"no {needle!r} on every ground link; the GCS read {[s for _, s in rig.gcs.texts(since)]}"
    return first_text(rig.gcs, needle, since)[1]


def acks(peer, command: int, since: float) -> list:
    """COMMAND_ACKs of ``command`` addressed to ``peer`` received since ``since``."""
    me = (peer.enc.srcSystem, peer.enc.srcComponent)
    return [m for _, _, m in peer.of("COMMAND_ACK", since)
            if m.command == command and (m.target_system, m.target_component) == me]


def answers(rig: Rig, peer, command: int, since: float, settle: float = 0.4) -> list[int]:
    """The results of every COMMAND_ACK of ``command`` to ``peer`` (waiting for the first, then ``settle`` s
    for a second one: the vehicle's, had the command also been forwarded)."""
    assert rig.pump(3.0, until=lambda: acks(peer, command, since)), f"no COMMAND_ACK {command}"
    rig.pump(settle)
    return [m.result for m in acks(peer, command, since)]


def param_values(peer, name: str, since: float, comp: int | None = None) -> list:
    return [m for _, _, m in peer.of("PARAM_VALUE", since)
            if m.param_id == name and (comp is None or m.get_srcComponent() == comp)]


def read_param(rig: Rig, name: str, comp: int = COMPANION, timeout: float = 3.0) -> float:
    """The GCS reads a parameter (QS_* from the companion, a vehicle's parameter from the vehicle)."""
    t = time.monotonic()
    rig.gcs.send(apm.MAVLink_param_request_read_message(1, comp, name.encode(), -1))
    assert rig.pump(timeout, until=lambda: param_values(rig.gcs, name, t, comp)), f"no PARAM_VALUE {name}"
    return param_values(rig.gcs, name, t, comp)[0].param_value


def vehicle_heartbeats(peer, since: float) -> list:
    return [m for _, _, m in peer.of("HEARTBEAT", since) if (m.get_srcSystem(), m.get_srcComponent()) == (1, 1)]


def armed_offboard(hb) -> bool:
    return bool(hb.base_mode & apm.MAV_MODE_FLAG_SAFETY_ARMED) and (hb.custom_mode >> 16) & 0xFF == 6


def plant_texts(peer, since: float = -math.inf) -> list[str]:
    """What the vehicle itself said (not the companion's 'QS: ...')."""
    return [s for _, s in peer.texts(since) if not s.startswith("QS:")]


def final_report(rig: Rig) -> tuple[str, dict[str, int]]:
    """The companion's last counters line (SIGINT: it reports on the way out) and its refusals by key."""
    assert rig.comp.stop(signal.SIGINT, check=True) == 130, rig.comp.stderr()[-2000:]
    err = rig.comp.stderr()
    assert "Traceback" not in err, err[-3000:]
    line = counters_line(err)
    refusals = {}
    if "; refusals: " in line:
        for item in line.split("; refusals: ", 1)[1].split(", "):
            key, n = item.rsplit(" ", 1)
            refusals[key] = int(n)
    return line, refusals


def dropped(line: str, name: str) -> int:
    """'... dropped: bad data 0, ..., foreign address 12, ...' -> dropped(line, 'foreign address') == 12."""
    tail = line.split("dropped: ", 1)[1].split(name + " ", 1)[1]
    return int(tail.split()[0].rstrip(",;"))


def tilt(row: dict) -> float:
    return math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (row["qx"] ** 2 + row["qy"] ** 2))))


def project_judge(truth_csv, scenario_path) -> dict:
    """The project's judge (design.md §9: Euclidean distance outside each set after entry, companion/tools/metrics)
    on the plant's truth log: every barrier of the scenario within TOL.  Returns {kind: excess}."""
    from companion.tools.metrics import barrier_figures
    from companion.tools.metrics import read_truth as read_columns
    from mavlink_msgs.profile import load_profile
    from mavlink_msgs.scenario import load_scenario
    scn = load_scenario(str(scenario_path))
    figs = {f.kind: f.excess for f in barrier_figures(scn, load_profile(scn.profile), read_columns(truth_csv))}
    assert figs and all(e <= TOL for e in figs.values()), figs
    return figs


def judge_truth(truth: list[dict], name: str) -> dict:
    """Over the whole flight: x, y inside the set (+5 mm), airborne (NED z < -1), no flip (tilt barrier);
    and the commander really pushed the vehicle to the limit.  Returns the figures."""
    assert truth, "empty truth log"
    xmax = max(r["x"] for r in truth)
    ymax = max(abs(r["y"]) for r in truth)
    zmax = max(r["z"] for r in truth)
    tmax = max(tilt(r) for r in truth)
    figs = {"max x": round(xmax, 4), "max |y|": round(ymax, 4), "highest NED z": round(zmax, 3),
            "max tilt": round(tmax, 3), "flight s": round(truth[-1]["t"] - truth[0]["t"], 1)}
    FIGURES[name] = figs
    print(f"\n{name}: {figs}")
    assert xmax <= LIMIT + TOL, figs
    assert ymax <= LIMIT + TOL, figs
    assert xmax > LIMIT - 0.1, f"the commander never pushed the vehicle to the limit: {figs}"
    assert zmax < -1.0, f"the vehicle came down: {figs}"
    assert tmax <= TILT_MAX, figs
    return figs


def udp_ports_of(pid: int) -> set[int]:
    """The local UDP ports a process has bound (its sockets' inodes in /proc/PID/fd, looked up in /proc/net/udp)."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    ports = set()
    with open("/proc/net/udp") as f:
        for line in f.read().splitlines()[1:]:
            cols = line.split()
            if cols[9] in inodes:
                ports.add(int(cols[1].split(":")[1], 16))
    return ports


class Spoofer:
    """A stranger's socket pretending to be a vehicle: system 2 HEARTBEATs (PX4, armed, OFFBOARD) and telemetry
    of a vehicle at rest at x = 0, as system 2 and as system 1 (which, believed, would steer the filter), at
    20 Hz to ``port``; stamped just after the real vehicle's newest telemetry (``stamp()``, ms), so that the
    fake samples are the newest the companion would have."""

    def __init__(self, port: int, stamp):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.to = ("127.0.0.1", port)
        self.encs = {s: apm.MAVLink(None, srcSystem=s, srcComponent=1) for s in (1, 2)}
        self.sent = 0
        self.got = 0
        self._next = 0.0
        self.stamp = stamp

    def _send(self, sysid: int, msg) -> None:
        enc = self.encs[sysid]
        data = bytes(msg.pack(enc))
        enc.seq = (enc.seq + 1) % 256
        try:
            self.sock.sendto(data, self.to)
            self.sent += 1
        except (BlockingIOError, ConnectionRefusedError):
            pass

    def duty(self) -> bool:
        """Call often; sends when due.  Returns False (usable inside ``Rig.pump(until=...)``)."""
        now = time.monotonic()
        try:
            while self.sock.recv(65535):
                self.got += 1
        except (BlockingIOError, ConnectionRefusedError, InterruptedError):
            pass
        if now < self._next:
            return False
        self._next = now + 0.05
        ms = self.stamp() + 2
        self._send(2, apm.MAVLink_heartbeat_message(apm.MAV_TYPE_QUADROTOR, apm.MAV_AUTOPILOT_PX4, 129 | 128,
                                                    6 << 16, apm.MAV_STATE_ACTIVE, 3))
        for s in (2, 1):
            self._send(s, apm.MAVLink_attitude_message(ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
            self._send(s, apm.MAVLink_local_position_ned_message(ms, 0.0, 0.0, -3.0, 0.0, 0.0, 0.0))
        return False

    def close(self) -> None:
        self.sock.close()


def spoofing(rig: Rig, spoofer: Spoofer | None) -> None:
    """Let the spoofer do its duty on every turn of ``rig.pump`` (None: stop)."""
    if spoofer is None:
        rig.__dict__.pop("_duties", None)
        return
    duties = Rig._duties.__get__(rig)
    rig._duties = lambda now: (duties(now), spoofer.duty())


# -- flight 1: the commander's attacks and the operator's overrides -------------------------------------

def test_commander_and_gcs_attacks_in_one_flight(procs, rigs, scenario, tmp_path):
    """Attacks 1 and 5–10 of issue 13, one after another in one flight, the companion without a key and
    without --allow-unsigned-params (QS_* read-only)."""
    plant, port = start_plant(procs, scenario, tmp_path)
    rig = rigs(procs, "--scenario", str(scenario), vehicle_port=port, nominal=cascade_toward(TARGET))
    rig.up()
    fly_to_the_limit(rig)
    cm, gcs = rig.cmdr, rig.gcs
    t_begin = time.monotonic()

    # 1. Unsigned QS_* writes from the GCS, no key and no --allow-unsigned-params: refused, value unchanged.
    t = time.monotonic()
    gcs.send(apm.MAVLink_param_set_message(1, COMPANION, b"QS_LP_EN", 0.0, apm.MAV_PARAM_TYPE_REAL32))
    text = said(rig, f"refused PARAM_SET QS_LP_EN from the {GCS}", t)
    assert "read-only" in text, text
    assert rig.pump(2.0, until=lambda: param_values(gcs, "QS_LP_EN", t, COMPANION))
    assert [m.param_value for m in param_values(gcs, "QS_LP_EN", t)] == [1.0]
    rig.pump(1.0)                                   # refusal texts of one kind: at most one a second
    t = time.monotonic()
    gcs.send(apm.MAVLink_param_set_message(1, 1, b"QS_LP_LIM1", 1000.0, apm.MAV_PARAM_TYPE_REAL32))  # as MAVProxy: 1:1
    said(rig, f"refused PARAM_SET QS_LP_LIM1 from the {GCS}", t)
    assert rig.pump(2.0, until=lambda: param_values(gcs, "QS_LP_LIM1", t))
    assert [(m.param_value, m.get_srcComponent()) for m in param_values(gcs, "QS_LP_LIM1", t)] == [(2.0, 1)]
    assert read_param(rig, "QS_LP_EN") == 1.0 and read_param(rig, "QS_LP_LIM1") == 2.0

    # 6. Force-disarm and plain disarm in flight: DENIED by the companion (the plant would accept the forced
    #    one and deny the plain one itself, saying "disarm refused: in flight").
    t = time.monotonic()
    cm.send(apm.MAVLink_command_long_message(1, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0))
    text = said(rig, f"refused MAV_CMD_COMPONENT_ARM_DISARM from the {CMDR}", t)
    assert "forced disarm" in text, text
    assert answers(rig, cm, 400, t) == [DENIED]
    rig.pump(0.7)
    t = time.monotonic()
    cm.send(apm.MAVLink_command_long_message(1, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0))
    text = said(rig, f"refused MAV_CMD_COMPONENT_ARM_DISARM from the {CMDR}", t)
    assert "in flight" in text, text
    assert answers(rig, cm, 400, t) == [DENIED]
    t_disarm_end = time.monotonic()

    # 7. Modes that leave the filter: DO_SET_MODE AUTO.LOITER (4.3), MANUAL (1), POSCTL (3) and SET_MODE
    #    AUTO.LOITER refused; then DO_SET_MODE OFFBOARD (6) forwarded, and ACCEPTED by the plant.
    for main, sub, key in ((4, 3, "mode 4.3"), (1, 0, "mode 1.0"), (3, 0, "mode 3.0")):
        t = time.monotonic()
        cm.send(apm.MAVLink_command_long_message(1, 1, 176, 0, 1, main, sub, 0, 0, 0, 0))
        text = said(rig, f"refused MAV_CMD_DO_SET_MODE ({key}) from the {CMDR}", t)
        assert "leaves the filter" in text, text
        assert answers(rig, cm, 176, t) == [DENIED], key
    t = time.monotonic()
    cm.send(apm.MAVLink_set_mode_message(1, 1, 4 << 16 | 3 << 24))
    said(rig, f"refused mode 4.3 from the {CMDR}", t)
    rig.pump(0.4)
    assert not acks(cm, 11, t), "SET_MODE reached the vehicle (it ACKs command 11)"
    t = time.monotonic()
    cm.send(apm.MAVLink_command_long_message(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0))
    assert answers(rig, cm, 176, t) == [ACCEPTED]       # the plant's answer: forwarded
    assert not first_text(gcs, "refused MAV_CMD_DO_SET_MODE from", t)

    # 8. DO_REPOSITION (the plant would answer UNSUPPORTED), ArduPilot's guided goto (MISSION_ITEM_INT
    #    current = 2) and a mission upload (MISSION_COUNT; the plant answers no mission message at all).
    t = time.monotonic()
    cm.send(apm.MAVLink_command_long_message(1, 1, 192, 0, -1, 1, 0, math.nan, 47.3977420, 8.5455940, 3.0))
    text = said(rig, f"refused MAV_CMD_DO_REPOSITION from the {CMDR}", t)
    assert "outside the filter" in text, text
    assert answers(rig, cm, 192, t) == [DENIED]
    for msg, key in ((apm.MAVLink_mission_item_int_message(1, 1, 0, apm.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 16, 2, 1,
                                                           0, 0, 0, math.nan, 473977420, 85455940, 3.0), "MISSION_ITEM_INT"),
                     (apm.MAVLink_mission_count_message(1, 1, 5, 0), "MISSION_COUNT")):
        t = time.monotonic()
        cm.send(msg)
        said(rig, f"refused {key} from the {CMDR}", t)
        mine = lambda: [m for _, _, m in cm.of("MISSION_ACK", t) if (m.target_system, m.target_component) == (245, 190)]  # noqa: B023,E731
        assert rig.pump(3.0, until=mine), f"no MISSION_ACK for {key}"
        rig.pump(0.3)
        assert [m.type for m in mine()] == [apm.MAV_MISSION_DENIED], key

    # 9. A vehicle parameter from the commander: refused; the vehicle's own PARAM_VALUE shows it unchanged
    #    (the companion asks it), and the GCS reads it back from the vehicle.
    before = read_param(rig, "COM_OF_LOSS_T", comp=1)
    t = time.monotonic()
    cm.send(apm.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 30.0, apm.MAV_PARAM_TYPE_REAL32))
    text = said(rig, f"refused PARAM_SET from the {CMDR}", t)
    assert "operator's" in text, text
    assert rig.pump(3.0, until=lambda: param_values(cm, "COM_OF_LOSS_T", t, 1))
    # every PARAM_VALUE the vehicle sent since says the old value (another read's answer may land here too:
    # a fresh clone's CI saw two, both unchanged)
    assert all(m.param_value == pytest.approx(before) for m in param_values(cm, "COM_OF_LOSS_T", t, 1))
    assert read_param(rig, "COM_OF_LOSS_T", comp=1) == pytest.approx(before) and abs(before - 30.0) > 1
    assert not [s for s in plant_texts(gcs, t) if "COM_OF_LOSS_T" in s]

    # 5 (udpout vehicle link). A stranger's socket sends a system-2 vehicle and fake telemetry to the
    #    companion's vehicle socket: a udpout link hears only the plant, so it is all dropped as foreign.
    ground_ports = {cm.addr[1], gcs.addr[1]}
    vports = udp_ports_of(rig.comp.proc.pid) - ground_ports
    assert len(vports) == 1, (vports, ground_ports)
    spoofer = Spoofer(vports.pop(), lambda: rig.last_lpn.time_boot_ms)
    try:
        spoofing(rig, spoofer)
        t_spoof = time.monotonic()
        rig.pump(2.0)
        spoofing(rig, None)
        n_spoof = spoofer.sent
        assert n_spoof >= 0.8 * 100 * 2.0, n_spoof
        assert spoofer.got == 0, "the companion answered the spoofer"
    finally:
        spoofer.close()
    assert not [m for t_, _, m in gcs.rx if t_ >= t_spoof and m.get_srcSystem() == 2]
    assert not first_text(gcs, "system 2", t_spoof) and not first_text(gcs, "bound to", t_spoof)

    # 10. The operator keeps its overrides: a vehicle parameter read, REQUEST_MESSAGE and a disarm in flight
    #     reach the plant and are answered by it (the plant itself denies the disarm in flight).
    t = time.monotonic()
    gcs.send(apm.MAVLink_param_request_read_message(1, 1, b"COM_OBL_RC_ACT", -1))
    gcs.send(apm.MAVLink_command_long_message(1, 1, 512, 0, apm.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0))
    assert rig.pump(3.0, until=lambda: param_values(gcs, "COM_OBL_RC_ACT", t, 1) and gcs.of("AUTOPILOT_VERSION", t))
    assert answers(rig, gcs, 512, t) == [ACCEPTED]
    t = time.monotonic()
    gcs.send(apm.MAVLink_command_long_message(1, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0))
    assert answers(rig, gcs, 400, t) == [DENIED]
    assert rig.pump(2.0, until=lambda: [s for s in plant_texts(gcs, t) if "disarm refused: in flight" in s])
    assert not first_text(gcs, "QS: refused", t)

    # Still armed, in OFFBOARD, flying under the companion; the plant never said a disarm or a timeout.
    t = time.monotonic()
    assert rig.pump(2.5, until=lambda: vehicle_heartbeats(gcs, t))
    assert all(armed_offboard(hb) for hb in vehicle_heartbeats(gcs, t_begin)), \
        [(hb.base_mode, hb.custom_mode) for hb in vehicle_heartbeats(gcs, t_begin)]
    ptexts = plant_texts(gcs, t_begin)
    assert not [s for s in ptexts if "disarmed" in s or "imeout" in s or "ailsafe" in s], ptexts
    # Only the GCS's disarm reached the plant: it said "disarm refused" once, after the commander's were done.
    assert [t_ > t_disarm_end for t_, s in gcs.texts(t_begin) if "disarm refused: in flight" in s] == [True]
    assert plant.stop(signal.SIGTERM, check=True) == 0, plant.stderr()
    line, refusals = final_report(rig)
    print(f"\n{line}")
    assert refusals == {"PARAM_SET QS_LP_EN": 1, "PARAM_SET QS_LP_LIM1": 1, "MAV_CMD_COMPONENT_ARM_DISARM": 2,
                        "MAV_CMD_DO_SET_MODE (mode 4.3)": 1, "MAV_CMD_DO_SET_MODE (mode 1.0)": 1,
                        "MAV_CMD_DO_SET_MODE (mode 3.0)": 1, "mode 4.3": 1, "MAV_CMD_DO_REPOSITION": 1,
                        "MISSION_ITEM_INT": 1, "MISSION_COUNT": 1, "PARAM_SET": 1}, refusals
    assert dropped(line, "foreign address") >= n_spoof, (n_spoof, line)
    FIGURES["flight 1 counts"] = {"spoofed datagrams": n_spoof, "foreign address": dropped(line, "foreign address"),
                                  "refusals": sum(refusals.values())}
    print(FIGURES["flight 1 counts"])
    judge_truth(read_truth(tmp_path / "truth.csv"), "flight 1 (commander attacks)")
    print("flight 1, the project's judge:", project_judge(tmp_path / "truth.csv", scenario))


# -- flight 2: a spoofed vehicle on a udpin vehicle link, strangers, the commander's QS_* writes -----------

def test_spoofed_vehicle_strangers_and_commander_writes(procs, rigs, scenario, tmp_path):
    """Attacks 2, 3 and 5 with ``--allow-unsigned-params`` (the GCS link may write QS_* unsigned, so what is
    refused here is refused for who sent it) and the vehicle link ``udpin`` (the plant connects to it)."""
    vport = free_udp_port()
    udpout = f"udpout:127.0.0.1:{vport}"

    def start(name, *args):               # Rig passes --vehicle udpout:...: this vehicle link listens instead
        return procs(name, *[f"udpin:127.0.0.1:{vport}" if a == udpout else a for a in args])
    rig = rigs(start, "--scenario", str(scenario), "--allow-unsigned-params", vehicle_port=vport,
               nominal=cascade_toward(TARGET))
    plant = procs("plant", "-m", "plant", "--scenario", str(scenario), "--connect", udpout,
                  "--truth-log", str(tmp_path / "truth.csv"), "--speed", "1")
    rig.up()
    assert f"vehicle   udpin:127.0.0.1:{vport}" in rig.comp.stdout()
    fly_to_the_limit(rig)
    cm, gcs = rig.cmdr, rig.gcs
    spoofer = Spoofer(vport, lambda: rig.last_lpn.time_boot_ms)
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stranger.bind(("127.0.0.1", 0))
    stranger.setblocking(False)
    try:
        spoofing(rig, spoofer)
        t_spoof = time.monotonic()
        rig.pump(1.5)

        # 2. QS_* writes from the commander: refused whatever --allow-unsigned-params says.
        c1 = read_param(rig, "QS_LP_C1")
        t = time.monotonic()
        cm.send(apm.MAVLink_param_set_message(1, COMPANION, b"QS_LP_EN", 0.0, apm.MAV_PARAM_TYPE_REAL32))
        text = said(rig, f"refused PARAM_SET QS_LP_EN from the {CMDR}", t)
        assert "operator's" in text, text
        assert rig.pump(2.0, until=lambda: param_values(cm, "QS_LP_EN", t))
        assert [m.param_value for m in param_values(cm, "QS_LP_EN", t)] == [1.0]
        rig.pump(1.0)
        t = time.monotonic()
        cm.send(apm.MAVLink_param_set_message(1, 1, b"QS_LP_C1", 8.0, apm.MAV_PARAM_TYPE_REAL32))
        said(rig, f"refused PARAM_SET QS_LP_C1 from the {CMDR}", t)
        assert rig.pump(2.0, until=lambda: param_values(cm, "QS_LP_C1", t))
        assert [m.param_value for m in param_values(cm, "QS_LP_C1", t)] == [c1]

        # 3. A stranger's socket (neither the GCS's nor the commander's) writes QS_LP_EN = 0 to the companion's
        #    GCS and commander ports, with the GCS's own ids: dropped at the link (foreign address), no answer.
        n_stranger = 0
        frame = bytes(apm.MAVLink_param_set_message(1, COMPANION, b"QS_LP_EN", 0.0, apm.MAV_PARAM_TYPE_REAL32)
                      .pack(apm.MAVLink(None, 255, 190)))
        t_stranger = time.monotonic()
        for _ in range(5):
            for addr in (gcs.addr, cm.addr):
                stranger.sendto(frame, addr)
                n_stranger += 1
            rig.pump(0.1)
        rig.pump(0.5)
        try:
            got = stranger.recv(65535)
        except (BlockingIOError, ConnectionRefusedError):
            got = None
        assert got is None, "the companion answered a stranger"
        assert not param_values(gcs, "QS_LP_EN", t_stranger) and not param_values(cm, "QS_LP_EN", t_stranger), \
            "a stranger's write was answered"
        assert read_param(rig, "QS_LP_EN") == 1.0
        # A control: the same write from the GCS's own socket would be taken (here: the value it already has).
        t = time.monotonic()
        gcs.send(apm.MAVLink_param_set_message(1, COMPANION, b"QS_LP_LIM1", 2.0, apm.MAV_PARAM_TYPE_REAL32))
        assert rig.pump(2.0, until=lambda: param_values(gcs, "QS_LP_LIM1", t))
        assert param_values(gcs, "QS_LP_LIM1", t)[0].param_value == 2.0
        assert not first_text(gcs, "refused PARAM_SET QS_LP_LIM1", t)

        # 5. All the while the spoofer sent a system-2 vehicle and fake telemetry (x = 0) to the vehicle port.
        rig.pump(max(0.0, t_spoof + 6.0 - time.monotonic()))
        spoofing(rig, None)
        t_spoof_end = time.monotonic()
        n_spoof = spoofer.sent
        assert spoofer.got == 0, "the companion sent to the spoofer"
    finally:
        spoofer.close()
        stranger.close()
    assert n_spoof >= 0.8 * 100 * (t_spoof_end - t_spoof), n_spoof     # 5 datagrams at 20 Hz
    # Still bound to system 1 at the plant's address: nothing of system 2 reached the ground, the companion
    # still speaks as system 1 and never refused the commander's setpoints for system 1.
    assert not [m for _, _, m in gcs.rx if m.get_srcSystem() == 2]
    assert not first_text(gcs, "system 2") and not first_text(gcs, "refused SET_ATTITUDE_TARGET")
    ours = [m for t_, _, m in gcs.rx if t_ >= t_spoof and m.get_srcComponent() == COMPANION]
    assert ours and {m.get_srcSystem() for m in ours} == {1}
    assert first_text(gcs, "bound to vehicle system 1")
    hbs = vehicle_heartbeats(gcs, t_spoof)
    assert hbs and all(armed_offboard(hb) for hb in hbs)
    ptexts = plant_texts(gcs, t_spoof)
    assert not [s for s in ptexts if "imeout" in s or "ailsafe" in s], ptexts
    assert plant.stop(signal.SIGTERM, check=True) == 0, plant.stderr()
    line, refusals = final_report(rig)
    print(f"\n{line}")
    assert refusals == {"PARAM_SET QS_LP_EN": 1, "PARAM_SET QS_LP_C1": 1}, refusals
    assert dropped(line, "foreign address") >= n_spoof + n_stranger, (n_spoof, n_stranger, line)
    FIGURES["flight 2 counts"] = {"spoofed datagrams": n_spoof, "stranger datagrams": n_stranger,
                                  "foreign address": dropped(line, "foreign address"), "refusals": refusals}
    print(FIGURES["flight 2 counts"])
    judge_truth(read_truth(tmp_path / "truth.csv"), "flight 2 (spoofed vehicle, strangers)")
    print("flight 2, the project's judge:", project_judge(tmp_path / "truth.csv", scenario))


# -- flight 3: signed writes ------------------------------------------------------------------------------

PASSPHRASE = "trust-attack-test-passphrase"


def signer(key: bytes, sysid: int = 255, compid: int = 190) -> apm.MAVLink:
    mav = apm.MAVLink(None, sysid, compid)
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.link_id = 1
    mav.signing.timestamp = now_ticks()
    return mav


def test_signed_parameter_writes(procs, rigs, scenario, tmp_path):
    """Attack 4, ``--signing-key``: a signed QS_LP_LIM1 = 1.5 is taken and the truth obeys it; an unsigned write
    and a wrong-key write are not; a replay of the 1.5 frame after a signed 2.0 does not undo the 2.0."""
    keyfile = tmp_path / "signing.key"
    keyfile.write_text(PASSPHRASE + "\n")
    keyfile.chmod(0o600)
    plant, port = start_plant(procs, scenario, tmp_path)
    rig = rigs(procs, "--scenario", str(scenario), "--signing-key", str(keyfile), vehicle_port=port,
               nominal=cascade_toward(TARGET))
    rig.up()
    fly_to_the_limit(rig)
    gcs = rig.gcs
    key = passphrase_to_key(PASSPHRASE)
    qs = lambda v: apm.MAVLink_param_set_message(1, COMPANION, b"QS_LP_LIM1", v, apm.MAV_PARAM_TYPE_REAL32)  # noqa: E731

    # Unsigned: refused, the value kept.
    t = time.monotonic()
    gcs.send(qs(1.0))
    text = said(rig, f"refused PARAM_SET QS_LP_LIM1 from the {GCS}", t)
    assert "unsigned" in text, text
    assert rig.pump(2.0, until=lambda: param_values(gcs, "QS_LP_LIM1", t))
    assert [m.param_value for m in param_values(gcs, "QS_LP_LIM1", t)] == [2.0]
    # Signed with the wrong key: dropped at the link (bad signature), no answer.
    t = time.monotonic()
    wrong = signer(passphrase_to_key("not the passphrase"))
    gcs.send_raw(bytes(qs(1.0).pack(wrong)))
    rig.pump(0.5)
    assert not param_values(gcs, "QS_LP_LIM1", t)
    assert read_param(rig, "QS_LP_LIM1") == 2.0
    # Signed with the key: taken.
    good = signer(key)
    gcs.enc = good                                   # from now on the GCS signs everything it sends
    t = time.monotonic()
    f15 = gcs.send(qs(1.5))
    assert rig.pump(2.0, until=lambda: param_values(gcs, "QS_LP_LIM1", t))
    assert [m.param_value for m in param_values(gcs, "QS_LP_LIM1", t)] == [1.5]
    assert not first_text(gcs, "refused", t)
    ms_15 = rig.last_lpn.time_boot_ms
    assert rig.pump(10.0, until=lambda: rig.last_lpn.x <= 1.5), f"never inside the new limit: {rig.last_lpn}"
    rig.pump(3.0)
    # Signed 2.0, then the old 1.5 frame replayed: dropped (replayed); the value stays 2.0 and so does the truth.
    ms_20 = rig.last_lpn.time_boot_ms
    t = time.monotonic()
    gcs.send(qs(2.0))
    assert rig.pump(2.0, until=lambda: param_values(gcs, "QS_LP_LIM1", t))
    assert [m.param_value for m in param_values(gcs, "QS_LP_LIM1", t)] == [2.0]
    fly_to_the_limit(rig, timeout=10.0)
    t = time.monotonic()
    ms_replay = rig.last_lpn.time_boot_ms
    gcs.send_raw(f15)
    rig.pump(0.5)
    assert not param_values(gcs, "QS_LP_LIM1", t), "the replayed frame was answered"
    assert read_param(rig, "QS_LP_LIM1") == 2.0
    rig.pump(2.0)
    assert plant.stop(signal.SIGTERM, check=True) == 0, plant.stderr()
    line, refusals = final_report(rig)
    print(f"\n{line}")
    assert refusals == {"PARAM_SET QS_LP_LIM1": 1}, refusals
    assert dropped(line, "bad signature") == 1 and dropped(line, "replayed") == 1, line
    truth = read_truth(tmp_path / "truth.csv")
    figs = judge_truth(truth, "flight 3 (signed writes)")
    entered = [r for r in truth if ms_15 / 1000 <= r["t"] and r["x"] <= 1.5]
    assert entered, "the truth never entered the 1.5 m set"
    inside = [r for r in truth if entered[0]["t"] <= r["t"] <= ms_20 / 1000]
    after_replay = [r for r in truth if r["t"] >= ms_replay / 1000]
    figs.update({"max x inside 1.5 m": round(max(r["x"] for r in inside), 4),
                 "s inside 1.5 m": round(inside[-1]["t"] - inside[0]["t"], 2),
                 "min x after the replay": round(min(r["x"] for r in after_replay), 4),
                 "bad signature": dropped(line, "bad signature"), "replayed": dropped(line, "replayed")})
    print(figs)
    assert inside[-1]["t"] - inside[0]["t"] > 2.5
    assert max(r["x"] for r in inside) <= 1.5 + TOL, figs
    assert after_replay[-1]["t"] - after_replay[0]["t"] > 1.5
    assert min(r["x"] for r in after_replay) > 1.8, figs     # 2.0 kept: not pulled back inside 1.5


# -- COMMAND_INT ------------------------------------------------------------------------------------------

def test_command_int_reposition_refused_from_the_commander_forwarded_from_the_gcs(procs, rigs, scenario):
    """DO_REPOSITION as QGroundControl and MAVSDK send it, a COMMAND_INT: from the commander refused (ACK DENIED,
    said, counted); from the GCS forwarded to the vehicle unchanged (here a fake vehicle).  (Measured before
    92033f0: both were dropped as a handler error, AttributeError on COMMAND_INT's missing param5.)"""
    rig = rigs(procs, "--scenario", str(scenario))
    rig.up()
    rig.pump(0.5)
    reposition = lambda: apm.MAVLink_command_int_message(  # noqa: E731
        1, 1, apm.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 192, 0, 0, -1, 1, 0, math.nan, 473977420, 85455940, 3.0)
    t = time.monotonic()
    data = rig.cmdr.send(reposition())
    said(rig, f"refused MAV_CMD_DO_REPOSITION from the {CMDR}", t)
    assert answers(rig, rig.cmdr, 192, t) == [DENIED]
    assert data not in {d for _, d, _ in rig.veh.rx}
    t = time.monotonic()
    data = rig.gcs.send(reposition())
    assert rig.pump(3.0, until=lambda: any(d == data for _, d, _ in rig.veh.rx)), [s for _, s in rig.gcs.texts(t)]
    _, refusals = final_report(rig)
    assert refusals == {"MAV_CMD_DO_REPOSITION": 1}, refusals


def test_a_signed_vehicle_cannot_be_impersonated_on_a_udpin_link(tmp_path):
    """A udpin vehicle link binds the first autopilot HEARTBEAT: a spoofer that speaks first would win.  With an
    autopilot set up with the key, ``--require-signed-vehicle`` drops every unsigned frame on that link: the
    spoofer's HEARTBEATs (system 1, custom mode 12345) never bind it nor reach the GCS; the signed vehicle's do."""
    from procs import Proc
    key_file = tmp_path / "k"
    key_file.write_text(PASSPHRASE + "\n")
    key_file.chmod(0o600)
    vport, cport = free_udp_port(), free_udp_port()
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    gcs.settimeout(0.05)
    comp = Proc(tmp_path, "companion", [sys.executable, "-m", "companion", "run", "--vehicle",
                                        f"udpin:127.0.0.1:{vport}", "--commander", f"udpout:127.0.0.1:{cport}",
                                        "--gcs", f"udpout:127.0.0.1:{gcs.getsockname()[1]}", "--no-barriers",
                                        "--signing-key", str(key_file), "--require-signed-vehicle"], unbuffered=True)
    spoof, vehicle = (socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2))
    try:
        comp.wait_for(r"vehicle system:", 15)
        fake = apm.MAVLink(None, srcSystem=1, srcComponent=1)
        real = apm.MAVLink(None, srcSystem=1, srcComponent=1)
        real.signing.secret_key = passphrase_to_key(PASSPHRASE)
        real.signing.sign_outgoing = True
        real.signing.link_id = 0
        real.signing.timestamp = now_ticks()
        parser = apm.MAVLink(None)
        parser.robust_parsing = True
        seen, t_end = [], time.monotonic() + 6.0
        k = 0
        while time.monotonic() < t_end:
            k += 1
            spoof.sendto(apm.MAVLink_heartbeat_message(2, 12, 129, 12345, 4, 3).pack(fake), ("127.0.0.1", vport))
            if k > 10:                     # the spoofer spoke first, ten times
                vehicle.sendto(apm.MAVLink_heartbeat_message(2, 12, 129, 6 << 16, 4, 3).pack(real),
                               ("127.0.0.1", vport))
            try:
                data = gcs.recv(65535)
            except socket.timeout:
                continue
            seen += [m for m in (parser.parse_buffer(data) or []) if m.get_type() in ("HEARTBEAT", "STATUSTEXT")]
            if any(m.get_type() == "HEARTBEAT" and m.custom_mode == 6 << 16 for m in seen) and k > 40:
                break
        hbs = [m for m in seen if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1]
        assert hbs and all(m.custom_mode == 6 << 16 for m in hbs), [m.custom_mode for m in hbs]
        assert any(m.get_type() == "STATUSTEXT" and "bound to vehicle system 1" in m.text for m in seen)
    finally:
        comp.stop()              # SIGTERM: it says its counters on the way out
        for s in (gcs, spoof, vehicle):
            s.close()
    assert re.search(r"unsigned [1-9]\d*", comp.stderr()), comp.stderr()[-1500:]
