"""A real MAVProxy, as an operator's GCS, sets a companion barrier parameter through the companion.

What is measured: whether ``param set QS_LP_LIM1 2.5`` typed into a headless MAVProxy 1.8 (its own process,
commands piped on its stdin, output to a file) changes the lateral-position limit on x of a running
companion (``python -m companion run``, barriers from the bundled ``lateral-position`` scenario, configured
QS_LP_LIM1 = 2.0 m) whose vehicle is the bundled plant (``python -m plant``, same scenario, not flying: the
companion answers parameters without a flight).  Everything runs over UDP on 127.0.0.1 between real
processes; every wait is bounded and polls output or sockets; every process is stopped when the test ends.

The value is judged independently of MAVProxy: a SECOND GCS link of the companion (``--gcs`` given twice)
carries a plain pymavlink reader (254/190) that asks PARAM_REQUEST_READ by name, target 1:191 (unsigned:
a read is not a write), before and after.  MAVProxy's own output and its tlog say what the operator saw and
what went on the wire (which component the PARAM_SET addressed, whether it was signed).

* (a) MAVProxy's DEFAULT settings (``param_ftp`` on, target component from the first autopilot HEARTBEAT,
  i.e. 1:1), companion ``--signing-key KEYFILE``, MAVProxy ``signing key PASSPHRASE`` (the README's recipe).
  MAVProxy keeps its parameters per (system, component)
  and ``param set`` refuses a name missing from the target's table ("Unable to find parameter"), so this
  passes only if the companion announces its QS_* parameters as PARAM_VALUEs from component 1 after the
  vehicle's parameter download and answers a PARAM_SET of a QS_* name addressed to 1:1 itself (from 1:1, so
  that MAVProxy's set is confirmed).  The plant has no MAVLink FTP: MAVProxy's FTP request times out after
  ~11 s and it falls back to PARAM_REQUEST_LIST (the download takes ~12.5 s from its start).
* (b) a signed set addressed to the companion's component, mid-flight, is tests/test_real_clients.py's
  MAVProxy test.
* (c) the same companion, MAVProxy without the key: the unsigned PARAM_SET is refused; the value stays 2.0,
  the companion says "QS: refused ..." by STATUSTEXT (MAVProxy prints it as "AP: QS: refused ...") and on
  its stderr.

(b) and (c) address the companion's own component as peers.md describes (``--target-system=1
--target-component=191``, ``set param_ftp 0``), so that they test signing alone, independently of (a)'s
discovery through component 1 (and without its 11 s FTP wait).  MAVProxy also prints only the STATUSTEXTs
of the component it targets; with 191 targeted the companion's refusal from 1:191 is shown.

Measured here (2 cores): (a) ~17 s (12.5 s of it MAVProxy's download), (b) ~6 s, (c) ~9 s (MAVProxy sends the
PARAM_SET 3 times, 1 s apart, before it gives up); the file 32-43 s.
"""
from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import pytest
from procs import Proc, ProcGroup, free_udp_port

SCENARIO = "lateral-position"          # mavlink_msgs/scenarios/lateral-position.toml: x, y within +-2 m
PARAM, CONFIGURED, NEW = "QS_LP_LIM1", 2.0, 2.5
PASSPHRASE = "quadsafe-mavproxy-e2e"   # no spaces: MAVProxy splits its command line on them
VEHICLE, COMPANION = 1, 191            # the vehicle's system; the companion's component (the plant is 1:1)


# -- the independent reader --------------------------------------------------------------------------

class Reader:
    """A plain pymavlink GCS on the companion's second GCS link: it reads QS_* parameters by name from 1:191."""

    def __init__(self):
        from pymavlink import mavutil
        self.conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=254, source_component=190)
        self.port = self.conn.port.getsockname()[1]
        self.vehicle_heartbeat = False
        self.last_param_value = -float("inf")     # monotonic time of the newest PARAM_VALUE from the vehicle's system

    def _messages(self, timeout: float):
        """Messages received within ``timeout`` (at least one poll)."""
        end = time.monotonic() + timeout
        while True:
            m = self.conn.recv_match(blocking=True, timeout=max(0.0, min(0.02, end - time.monotonic())))
            if m is not None and m.get_type() != "BAD_DATA":
                if m.get_srcSystem() == VEHICLE:
                    if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1:
                        self.vehicle_heartbeat = True
                    elif m.get_type() == "PARAM_VALUE":
                        self.last_param_value = time.monotonic()
                yield m
            elif time.monotonic() >= end:
                return

    def drain(self) -> None:
        for _ in self._messages(0.0):
            pass

    def wait_vehicle(self, timeout: float) -> bool:
        """True once a HEARTBEAT from the vehicle (1:1) came through the companion."""
        end = time.monotonic() + timeout
        while not self.vehicle_heartbeat and time.monotonic() < end:
            for _ in self._messages(0.1):
                pass
        return self.vehicle_heartbeat

    def settle(self, quiet: float = 1.0, timeout: float = 10.0) -> float:
        """Wait until no PARAM_VALUE from the vehicle's system came for ``quiet`` s (the companion's own
        parameter exchange with the vehicle at start is over); the seconds waited."""
        t0 = time.monotonic()
        while time.monotonic() - max(self.last_param_value, t0) < quiet and time.monotonic() - t0 < timeout:
            for _ in self._messages(0.1):
                pass
        return time.monotonic() - t0

    def read(self, name: str, timeout: float = 3.0) -> float | None:
        """PARAM_REQUEST_READ by name to 1:191 (re-sent every 0.5 s); the value of the first PARAM_VALUE
        for ``name`` from 1:191 received after it, or None."""
        self.drain()                              # nothing received before the request counts
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.conn.mav.param_request_read_send(VEHICLE, COMPANION, name.encode(), -1)
            for m in self._messages(min(0.5, end - time.monotonic())):
                if (m.get_type() == "PARAM_VALUE" and m.get_srcComponent() == COMPANION
                        and m.param_id.rstrip("\x00") == name):
                    return float(m.param_value)
        return None

    def read_until(self, name: str, want: float, timeout: float) -> float | None:
        """Read ``name`` again and again until it is ``want`` or ``timeout`` s pass; the last value read."""
        end = time.monotonic() + timeout
        value = None
        while time.monotonic() < end:
            value = self.read(name, timeout=min(1.0, max(0.1, end - time.monotonic())))
            if value is not None and abs(value - want) < 1e-6:
                return value
            time.sleep(0.1)
        return value

    def close(self) -> None:
        self.conn.close()


# -- MAVProxy ----------------------------------------------------------------------------------------

from test_real_clients import mavproxy_path  # noqa: E402 -- one way to find MAVProxy


class MAVProxy:
    """Headless MAVProxy with commands on a stdin pipe kept open (with --daemon or --non-interactive it never
    reads stdin), stdout+stderr to ``mavproxy.log``, its tlog (flushed per write: ``set flushlogs 1``, which
    changes nothing on the wire) and state in the test's tmp_path, and a HOME of its own there, so that no
    ~/.mavproxy/mavinit.scr or signing.keys of whoever runs the tests takes part."""

    def __init__(self, procs: ProcGroup, tmp: Path, port: int, *options: str):
        home = tmp / "mavproxy-home"
        home.mkdir(exist_ok=True)
        self.tlog = tmp / "mavproxy.tlog"
        self.t0 = time.monotonic()
        self.proc: Proc = procs.start(
            "mavproxy", [mavproxy_path(), f"--master=udpin:127.0.0.1:{port}", "--logfile", str(self.tlog),
                         "--state-basedir", str(tmp / "mavproxy-state"), "--cmd=set flushlogs 1", *options],
            merged=True, cwd=tmp, stdin=subprocess.PIPE, text=True, env=dict(os.environ, HOME=str(home)))

    def output(self) -> str:
        return self.proc.stdout()

    def mark(self) -> int:
        """Where its output ends now: :meth:`wait_for` and :meth:`since` look from there on."""
        return len(self.output())

    def since(self, mark: int) -> str:
        return self.output()[mark:]

    def send(self, command: str) -> None:
        self.proc.proc.stdin.write(command + "\n")
        self.proc.proc.stdin.flush()

    def wait_for(self, pattern: str, timeout: float, since: int = 0) -> re.Match | None:
        """The first match of ``pattern`` in its output after ``since``, polled; None after ``timeout`` s."""
        end = time.monotonic() + timeout
        while True:
            m = re.search(pattern, self.since(since), re.M)
            if m or time.monotonic() > end or not self.proc.alive():
                return m
            time.sleep(0.05)

    def require(self, pattern: str, timeout: float, what: str, since: int = 0) -> re.Match:
        m = self.wait_for(pattern, timeout, since)
        if m is None:
            pytest.fail(f"MAVProxy: {what}: no {pattern!r} within {timeout:g} s "
                        f"({'running' if self.proc.alive() else f'exited {self.proc.proc.returncode}'}); "
                        f"its output:\n{self.output()[-3000:]}", pytrace=False)
        return m

    def show_until(self, pattern: str, timeout: float) -> re.Match | None:
        """``param show PARAM`` every 0.25 s (it reads MAVProxy's cache) until its answer matches ``pattern``."""
        end = time.monotonic() + timeout
        while True:
            mark = self.mark()
            self.send(f"param show {PARAM}")
            m = self.wait_for(pattern, 0.25, since=mark)
            if m or time.monotonic() > end:
                return m

    def stop(self) -> None:
        """Close its stdin and stop it (SIGTERM: MAVProxy quits on it; killed after 10 s)."""
        try:
            self.proc.proc.stdin.close()
        except OSError:
            pass
        self.proc.stop()

    def sent(self, mtype: str) -> list:
        """Every ``mtype`` MAVProxy sent (source 255), from its tlog: pymavlink messages, with their frames."""
        from pymavlink import mavutil
        log = mavutil.mavlink_connection(str(self.tlog))
        out = []
        while (m := log.recv_match(type=mtype)) is not None:
            if m.get_srcSystem() == 255:
                out.append(m)
        log.close()
        return out

    def received(self, mtype: str) -> list:
        from pymavlink import mavutil
        log = mavutil.mavlink_connection(str(self.tlog))
        out = []
        while (m := log.recv_match(type=mtype)) is not None:
            if m.get_srcSystem() == VEHICLE:
                out.append(m)
        log.close()
        return out


def signed(msg) -> bool:
    """The frame carried a MAVLink 2 signature (incompat_flags bit 0)."""
    buf = bytes(msg.get_msgbuf())
    return len(buf) > 2 and buf[0] == 0xFD and bool(buf[2] & 0x01)


def param_sets(mp: MAVProxy) -> list:
    return [m for m in mp.sent("PARAM_SET") if m.param_id.rstrip("\x00") == PARAM]


# -- the plant and the companion -----------------------------------------------------------------------

@contextmanager
def rig(tmp_path: Path, *companion_options: str):
    """The plant (1:1), the companion between it and two GCS links (MAVProxy's port, the reader's), and the
    reader, once the vehicle is seen through the companion and the configured value read back.  Yields
    (procs, reader, MAVProxy's port); everything is stopped afterwards, pass or fail."""
    reader = Reader()
    try:
        with ProcGroup(tmp_path, unbuffered=True) as procs:
            plant = procs.start("plant", [sys.executable, "-m", "plant", "--scenario", SCENARIO, "--noise", "none",
                                          "--connect", "udpin:127.0.0.1:0"], merged=True)
            vport = plant.local_port(timeout=15)
            mp_port = free_udp_port()
            comp = procs.start("companion", [sys.executable, "-m", "companion", "run",
                                             "--vehicle", f"udpout:127.0.0.1:{vport}",
                                             "--commander", f"udpout:127.0.0.1:{free_udp_port()}",
                                             "--gcs", f"udpout:127.0.0.1:{mp_port}",
                                             "--gcs", f"udpout:127.0.0.1:{reader.port}",
                                             "--scenario", SCENARIO, "--noise-scale", "0", *companion_options])
            try:
                comp.wait_for(r"refused setpoints", 15)       # the banner's last line: it is running
                why = None
            except AssertionError as e:
                why = str(e)
            if why is not None:
                pytest.fail(f"the companion did not start with {' '.join(companion_options) or 'no options'}: {why}",
                            pytrace=False)
            assert reader.wait_vehicle(10), (
                f"no HEARTBEAT from the vehicle (1:1) through the companion on its second GCS link within 10 s\n"
                f"companion stderr:\n{comp.stderr()[-2000:]}\nplant:\n{plant.stdout()[-2000:]}")
            before = reader.read(PARAM, timeout=5)
            assert before == CONFIGURED, (f"the reader's PARAM_REQUEST_READ {PARAM} (by name, 1:{COMPANION}) "
                                          f"answered {before} (want the configured {CONFIGURED})\n"
                                          f"companion stderr:\n{comp.stderr()[-2000:]}")
            # The companion's own parameter exchange with the vehicle at start (failsafe parameters) is over
            # before MAVProxy starts, so MAVProxy sees no vehicle PARAM_VALUE before its own download: it
            # connects, as an operator does, to a vehicle and companion that are already up.
            reader.settle(quiet=1.0, timeout=10.0)
            yield procs, reader, mp_port
    finally:
        reader.close()


def companion_stderr(procs: ProcGroup) -> str:
    return procs["companion"].stderr()


def key_file(tmp_path: Path) -> Path:
    p = tmp_path / "signing.key"
    p.write_text(PASSPHRASE)          # no newline: the passphrase is the file's whole content
    p.chmod(0o600)
    return p


# -- (a) MAVProxy's defaults ---------------------------------------------------------------------------

def set_and_stop(mp: MAVProxy, reader, procs: ProcGroup):
    """``param set QS_LP_LIM1 2.5`` typed in MAVProxy: (reader's value after, MAVProxy shows it, seconds, MAVProxy's
    whole output, its output since the set, the PARAM_SETs on its wire, the companion's stderr)."""
    mark = mp.mark()
    t_set = time.monotonic()
    mp.send(f"param set {PARAM} {NEW}")
    after = reader.read_until(PARAM, NEW, timeout=5.0)
    confirmed = mp.show_until(rf"^(?:\S+> )*{PARAM}\s+2\.5\s*$", 3.0)
    set_s = time.monotonic() - t_set
    full = mp.output()
    mp.stop()
    return after, confirmed, set_s, full, full[mark:], param_sets(mp), companion_stderr(procs)


@pytest.mark.slow     # 15 s, 12.5 of them MAVProxy's FTP timeout; the signed set to 1:191 flies by default
def test_mavproxy_defaults_param_set_reaches_the_companion(tmp_path):
    """(a) MAVProxy with its default settings and the companion's passphrase (``signing key``, the README's
    recipe): after its parameter download it finds QS_LP_LIM1 under the vehicle's component 1, ``param set
    QS_LP_LIM1 2.5`` changes the companion's value (read back by the second GCS from 1:191), and MAVProxy sees
    the set confirmed."""
    with rig(tmp_path, "--signing-key", str(key_file(tmp_path))) as (procs, reader, mp_port):
        mp = MAVProxy(procs, tmp_path, mp_port)
        mp.require(r"Waiting for heartbeat", 10, "it did not open its link")
        mp.send(f"signing key {PASSPHRASE}")      # the README's recipe: defaults + the companion's passphrase
        mp.require(r"Setup signing key", 5, "the signing module did not take the key")
        mp.require(r"online system 1\b", 10, "it found no vehicle")
        m = mp.require(r"Received (\d+) parameters", 30, "its parameter download did not finish")
        download_s = time.monotonic() - mp.t0
        via_ftp_timeout = "FTP: request timed out" in mp.output()
        # The companion's QS_* announcement follows the vehicle's last PARAM_VALUE: give it a moment to land
        # in MAVProxy's table (what an operator's 'param show' would show) -- the set is typed either way.
        found = mp.show_until(rf"^(?:\S+> )*{PARAM}\s+2(\.0*)?\s*$", 3.0)
        after, confirmed, set_s, full, out, sets, stderr = set_and_stop(mp, reader, procs)
    print(f"\nMAVProxy defaults: download {download_s:.1f} s ({m.group(1)} parameters, "
          f"{'after the FTP timeout' if via_ftp_timeout else 'no FTP timeout'}), {PARAM} in its table before the "
          f"set: {bool(found)}, after the set: reader {after}, MAVProxy shows 2.5: {bool(confirmed)} "
          f"({set_s:.1f} s); PARAM_SETs {[(s.target_system, s.target_component, s.param_value) for s in sets]}")
    assert "Unable to find parameter" not in out, (
        f"MAVProxy refused the name: {PARAM} is not in its table for 1:1 (it keeps parameters per "
        f"(system, component) and targets the autopilot, 1:1). The companion must announce its QS_* "
        f"parameters as PARAM_VALUEs from component 1 after the vehicle's download.\nMAVProxy output:\n"
        f"{full[-3000:]}\ncompanion stderr:\n{stderr[-2000:]}")
    assert sets and all((s.target_system, s.target_component) == (VEHICLE, 1) for s in sets), \
        [(s.target_system, s.target_component) for s in sets]          # the default addressing: 1:1
    assert after == NEW, (f"the companion's {PARAM} is {after} after MAVProxy's PARAM_SET to 1:1 (want {NEW}): "
                          f"it must take QS_* PARAM_SETs addressed to any component of the vehicle's system\n"
                          f"companion stderr:\n{stderr[-2000:]}")
    assert confirmed, (f"MAVProxy's table for 1:1 never showed {PARAM} = {NEW}: the companion's answer to the "
                       f"PARAM_SET must come from component 1 (the one addressed), else MAVProxy retries and "
                       f"prints 'Failed to set'\nMAVProxy output after the set:\n{out[-2000:]}")
    assert f"Failed to set {PARAM}" not in full, full[-2000:]


# -- (b) signed ----------------------------------------------------------------------------------------

def mavproxy_on_companion(procs: ProcGroup, tmp_path: Path, mp_port: int) -> MAVProxy:
    """MAVProxy addressing the companion's component (peers.md) with the classic parameter protocol."""
    return MAVProxy(procs, tmp_path, mp_port, f"--target-system={VEHICLE}", f"--target-component={COMPANION}",
                    "--cmd=set param_ftp 0")


# -- (c) unsigned, refused -----------------------------------------------------------------------------

def test_mavproxy_unsigned_param_set_is_refused(tmp_path):
    """(c) Companion with ``--signing-key``, MAVProxy without the key: ``param set QS_LP_LIM1 2.5`` is refused,
    the value stays 2.0 (read back by the second GCS), and the companion says "QS: refused" by STATUSTEXT
    (printed by MAVProxy) and on its stderr."""
    with rig(tmp_path, "--signing-key", str(key_file(tmp_path))) as (procs, reader, mp_port):
        mp = mavproxy_on_companion(procs, tmp_path, mp_port)
        m = mp.require(r"Received (\d+) parameters", 15, "its parameter download did not finish")
        mark = mp.mark()
        mp.send(f"param set {PARAM} {NEW}")
        # MAVProxy sends a PARAM_SET up to 3 times, 1 s apart, until a PARAM_VALUE carries the value; then it
        # prints "Failed to set NAME to VALUE (invalid returned value V | no PARAM_VALUE received)".
        said = mp.wait_for(r"AP: QS: refused.*$", 5.0, since=mark)
        after = reader.read(PARAM, timeout=3.0)
        full = mp.output()
        out = full[mark:]
        mp.stop()
        sets = param_sets(mp)
        texts = [t.text for t in mp.received("STATUSTEXT") if t.text.startswith("QS: refused")]
        stderr = companion_stderr(procs)
    print(f"\nMAVProxy unsigned: {m.group(1)} parameters from 1:{COMPANION}; after the set: reader {after}; "
          f"{len(sets)} PARAM_SETs (signed {[signed(s) for s in sets]}); MAVProxy printed "
          f"{said.group(0) if said else None!r}; STATUSTEXTs {texts}")
    assert sets and not any(signed(s) for s in sets), "MAVProxy's PARAM_SET was signed (the test's premise)"
    assert after == CONFIGURED, (f"the companion's {PARAM} is {after} after an UNSIGNED PARAM_SET "
                                 f"(want it kept at {CONFIGURED})\ncompanion stderr:\n{stderr[-2000:]}")
    assert texts, f"no STATUSTEXT 'QS: refused ...' reached MAVProxy (its tlog)\nMAVProxy output:\n{out[-2000:]}"
    assert said, f"MAVProxy did not print the refusal ('AP: QS: refused ...'):\n{out[-2000:]}"
    assert re.search(r"^\[companion\] refused", stderr, re.M), f"the companion's stderr:\n{stderr[-3000:]}"
