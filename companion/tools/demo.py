"""``safety-companion demo``: the paper's experiments flown through the whole product.

For each experiment three real processes talk MAVLink over loopback UDP, exactly as a user would
run them (only the ports are chosen free):

    quad-plant --scenario S --lockstep --connect udpin:127.0.0.1:V --truth-log truth.csv
    safety-companion run --vehicle udpout:127.0.0.1:V --commander udpout:127.0.0.1:C --scenario S
                         --lockstep-wait W --tlog flight.tlog --records records.csv
    safety-companion fly --connect udpin:127.0.0.1:C --scenario S

The pilot flies the nominal cascade at the reference, the companion makes every command safe,
the plant records its truth.  When the pilot is done, the others are stopped (SIGTERM), and
:mod:`companion.tools.report` draws the figures and writes the summary.  Any child that dies early stops
the run with its last words; Ctrl-C stops everything.
"""
from __future__ import annotations

import json
import os
import re
import secrets
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from mavlink_msgs.profile import load_profile
from mavlink_msgs.scenario import load_scenario

from ..law.config import check_events

from . import report as report_mod
from .progress import Progress

LOCKSTEP_WAIT = 0.5          # s the companion waits for each tick's nominal (lockstep)
T0_RE = re.compile(r"t=0 at vehicle ([0-9.]+) s")


class DemoError(RuntimeError):
    pass


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _last_t(truth: Path) -> float:
    """Newest sim time in a truth log being written (for the progress line)."""
    try:
        with open(truth, "rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - 600))
            lines = f.read().split(b"\n")
        for line in reversed(lines[:-1]):
            if line and not line.startswith(b"t,"):
                return float(line.split(b",", 1)[0])
    except (OSError, ValueError):
        pass
    return 0.0


class Children:
    """The three processes of one experiment; always stopped, whatever happens."""

    def __init__(self, logdir: Path):
        self.logdir = logdir
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, argv: list[str], stdout=None) -> subprocess.Popen:
        err = open(self.logdir / f"{name}.log", "w")
        p = subprocess.Popen(argv, stdout=stdout or err, stderr=err, stdin=subprocess.DEVNULL)
        self.procs[name] = p
        return p

    def crashed(self) -> str | None:
        for name, p in self.procs.items():
            if name != "fly" and p.poll() is not None:
                return name
        return None

    def last_words(self, name: str, n: int = 8) -> str:
        try:
            lines = (self.logdir / f"{name}.log").read_text().strip().splitlines()
        except OSError:
            return ""
        return "\n".join("    " + line for line in lines[-n:])

    def stop(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 5.0
        for p in self.procs.values():
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def fly_experiment(name: str, out: Path, *, noise: bool = True, realtime: bool = False,
                   progress=None, companion: bool = True, duration: float | None = None,
                   timeout: float | None = None, rate_hz: float | None = None, seed: int | None = None,
                   faults: list[str] | None = None, setpoint: str = "rates") -> Path:
    """Fly one experiment through plant + companion + pilot; the run directory.

    ``companion=False`` flies the pilot straight at the plant (the same flight, unguarded);
    ``timeout``: wall seconds before the flight is stopped as making no progress (default: from
    its duration); ``rate_hz``: the plant's telemetry rate (default 250); ``seed``: its noise seed
    (default the scenario's); ``faults``: ``safety-companion faultproxy`` options (e.g. ``["--loss", "0.1"]``):
    the fault proxy then sits between the plant and the companion, both ways; ``setpoint``: what the pilot sends
    (``fly --setpoint``: rates, attitude, velocity, position, body-velocity)."""
    scn = load_scenario(name)
    check_events(scn, load_profile(scn.profile))
    run = out / scn.name
    run.mkdir(parents=True, exist_ok=True)
    for stale in ("truth.csv", "flight.tlog", "records.csv"):
        (run / stale).unlink(missing_ok=True)
    src = Path(scn.path) if Path(scn.path).is_file() else None
    text = src.read_text() if src else _builtin_text(scn.name)
    (run / "scenario.toml").write_text(text)
    py = sys.executable
    pv, pc, pg = free_port(), free_port(), free_port()
    scen = str(run / "scenario.toml")
    # The operator's link is signed: the scenario's barrier events go as signed PARAM_SETs from the pilot's
    # operator link (a GCS link of the companion), the way an operator changes the barriers in flight.
    key = run / "signing.key"
    key.write_text(secrets.token_hex(16) + "\n")
    key.chmod(0o600)
    plant = [py, "-m", "plant", "--scenario", scen, "--connect", f"udpin:127.0.0.1:{pv}",
             "--truth-log", str(run / "truth.csv"), "--duration", f"{scn.duration + 30:g}"]
    # With faults the companion talks to the proxy, which talks to the plant (its side a).
    pf = free_port() if faults else pv
    proxy = [py, "-m", "companion", "faultproxy", "--a", f"udpout:127.0.0.1:{pv}", "--b", f"udpin:127.0.0.1:{pf}",
             *(faults or [])]
    comp = [py, "-m", "companion", "run", "--vehicle", f"udpout:127.0.0.1:{pf}",
            "--commander", f"udpout:127.0.0.1:{pc}", "--gcs", f"udpout:127.0.0.1:{pg}", "--signing-key", str(key),
            "--scenario", scen,
            "--tlog", str(run / "flight.tlog"), "--records", str(run / "records.csv"), "--quiet"]
    if not any(b.enabled for b in scn.barriers):
        comp.append("--no-barriers")     # a flight with none (hover, a campaign draw): run refuses it otherwise
    fly = [py, "-m", "companion", "fly", "--connect", f"udpin:127.0.0.1:{pc}" if companion else f"udpout:127.0.0.1:{pv}",
           "--scenario", scen, "--clock", "vehicle", "--quiet", "--setpoint", setpoint]
    if companion:
        fly += ["--operator", f"udpin:127.0.0.1:{pg}", "--signing-key", str(key)]
    if duration is not None:
        fly += ["--duration", f"{duration:g}"]
    if rate_hz is not None:
        plant += ["--rate-hz", f"{rate_hz:g}"]
    if seed is not None:
        plant += ["--seed", str(seed)]
    if not realtime:
        plant.append("--lockstep")
        comp += ["--lockstep-wait", str(LOCKSTEP_WAIT)]
    if not noise:
        plant += ["--noise", "none"]
        comp += ["--noise-scale", "0"]
    kids = Children(run)
    try:
        kids.start("plant", plant)
        if companion and faults:
            kids.start("faultproxy", proxy)
        if companion:
            kids.start("companion", comp)
        time.sleep(0.3)          # both sockets bound before the pilot's first packet
        pilot = kids.start("fly", fly, stdout=subprocess.PIPE)
        deadline = time.monotonic() + (timeout if timeout else
                                       60.0 + (scn.duration * 1.5 if realtime else scn.duration * 3))
        while pilot.poll() is None:
            who = kids.crashed()
            if who:
                raise DemoError(f"{scn.name}: {who} exited early (status {kids.procs[who].returncode}):\n"
                                f"{kids.last_words(who)}")
            if time.monotonic() > deadline:
                raise DemoError(f"{scn.name}: no progress (sim time {_last_t(run / 'truth.csv'):.1f} s); "
                                f"see {run}/*.log")
            if progress:
                progress(scn.name, _last_t(run / "truth.csv"), scn.duration)
            time.sleep(0.25)
        summary = pilot.stdout.read().decode(errors="replace")
        # 3: the pilot saw the flight leave its safe set on telemetry (pilot.EXIT_UNSAFE). The flight was
        # flown; it is judged on the truth like any other, and its status is kept in run.json.
        if pilot.returncode not in (0, 3):
            raise DemoError(f"{scn.name}: the pilot failed (status {pilot.returncode}):\n{kids.last_words('fly')}")
    finally:
        kids.stop()
    m = T0_RE.search(summary)
    (run / "run.json").write_text(json.dumps({
        "scenario": scn.name, "reference_t0": float(m.group(1)) if m else 0.0, "lockstep": not realtime,
        "noise": noise, "companion": companion, "pilot": summary.strip(), "pilot_status": pilot.returncode,
        "commands": {"plant": plant, "companion": comp if companion else None, "fly": fly,
                     "faultproxy": proxy if companion and faults else None},
    }, indent=2) + "\n")
    return run


def _builtin_text(name: str) -> str:
    from importlib import resources
    return resources.files("mavlink_msgs").joinpath("scenarios").joinpath(name + ".toml").read_text()


def demo(names: list[str], out: Path, *, noise: bool = True, realtime: bool = False, quiet: bool = False,
         rate_hz: float | None = None, seed: int | None = None, faults: list[str] | None = None,
         setpoint: str = "rates") -> list[dict]:
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.monotonic()

    summaries = []
    for i, name in enumerate(names):
        bar = None
        if not quiet:
            scn = load_scenario(name)
            print(f"[{i + 1}/{len(names)}] {scn.name}: plant + companion + pilot over UDP "
                  f"({'real time' if realtime else 'lockstep'}, {'noisy' if noise else 'noise-free'}"
                  + (f", faults {' '.join(faults)}" if faults else "")
                  + (f", the pilot sending {setpoint} setpoints" if setpoint != "rates" else "") + ")",
                  file=sys.stderr, flush=True)
            # A bar on a terminal; whole lines (not carriage-return frames) in a log.
            bar = Progress(scn.duration, f"  {scn.name}", "s simulated", every=0.25)
        try:
            run = fly_experiment(name, out, noise=noise, realtime=realtime, rate_hz=rate_hz, seed=seed, faults=faults,
                                 setpoint=setpoint, progress=(lambda _n, t, _total: bar.update(t)) if bar else None)
        finally:
            if bar:
                bar.close()
        summaries.append(report_mod.report(run))
        print(report_mod.format_run(summaries[-1]) + f"\n  -> {run}/\n", flush=True)
    (out / "summary.md").write_text("# quadsafe demo\n\n" + "\n\n".join(report_mod.format_run(s) for s in summaries)
                                    + "\n")
    if not quiet:
        print(f"demo: {len(names)} experiment(s) in {time.monotonic() - t_start:.0f} s; "
              f"figures and summary in {out}/", file=sys.stderr)
    return summaries
