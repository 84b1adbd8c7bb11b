"""``safety-companion``: the companion's command line.

    safety-companion sim --scenario NAME|FILE|all [--out DIR] [--no-filter] [--noise none|X] ...
    safety-companion fly --connect CONN --scenario NAME|FILE [--rate-hz tick|HZ] [--duration S] ...
    safety-companion identify --connect CONN --base-profile NAME|FILE --out FILE.toml [--dialect auto]
    safety-companion netsim --scenario NAME|FILE|all [--faults "OPTIONS"] [--seeds 1,2,3] [--rate-hz HZ]
    safety-companion bench [--steps N] [--seconds S] [--json FILE] [--parts stages,latency,...]

Bad profiles, scenarios or options are a clear message on stderr and exit status 2.
"""
from __future__ import annotations

import os
import shlex
import sys

try:    # Ctrl-C while Python imports us (before main() runs): one line, exit 130, as main() does
    import argparse
    import dataclasses
    import math
    import signal
    import time
    from pathlib import Path

    from mavlink_msgs.profile import ProfileError, load_profile
    from mavlink_msgs.scenario import builtin_scenarios, load_scenario
except KeyboardInterrupt:
    print("safety-companion: interrupted", file=sys.stderr)
    raise SystemExit(130) from None

DEFAULT_FLY_CONNECT = "udpin:127.0.0.1:14540"   # MAVSDK's offboard port (it listens: udpin://:14540)
PAPER_EXPERIMENTS = ("altitude", "lateral-position", "lateral-velocity", "unified")


# fly's --setpoint kinds (tools/pilot.SETPOINT_KINDS, written out: the CLI imports the pilot only when it flies;
# tests/test_setpoint_kinds.py keeps the two equal).
SETPOINT_CHOICES = ("rates", "attitude", "velocity", "position", "body-velocity")

def _nonneg(flag: str, what: str, words: dict[str, float] | None = None):
    """An argparse type: a number >= 0 (inf allowed), or one of ``words``; the error names the flag."""
    def parse(value: str) -> float:
        if words and value in words:
            return words[value]
        try:
            x = float(value)
        except ValueError:
            x = math.nan
        if not x >= 0:
            raise argparse.ArgumentTypeError(f"{flag} takes {what}, got {value!r}")
        return x
    return parse


_noise = _nonneg("--noise", "'none' or a scale >= 0", {"none": 0.0})


def _scenarios(names: list[str]) -> list[str]:
    out = []
    for n in names:
        out += list(PAPER_EXPERIMENTS) if n == "all" else [n]
    return out


def cmd_sim(args) -> int:
    from .tools import sim   # the composition: imports plant
    from .tools.progress import Progress

    for name in _scenarios(args.scenario):
        scn = load_scenario(name)
        profile = load_profile(args.profile or scn.profile)
        out = Path(args.out) / scn.name
        out.mkdir(parents=True, exist_ok=True)

        bar = None if args.quiet else Progress(100, scn.name, "%")
        try:
            res = sim.run(scn, profile=profile, filtered=not args.no_filter, noise=args.noise,
                          estimator=args.estimator, duration=args.duration, truth_path=out / "truth.csv",
                          seed=args.seed, progress=(lambda frac: bar.update(round(frac * 100, 1))) if bar else None)
        finally:
            if bar:
                bar.close()
        s = sim.write_outputs(out, scn, profile, res)
        print(sim.format_summary(s))
        print(f"  -> {out}/truth.csv, summary.md, summary.json\n")
    return 0


def cmd_run(args) -> int:
    from .runtime import process   # the companion's flight path: never imports plant
    from .runtime.signals import stop_on_signals

    cfg, barrier_cfgs = process.load_config(args.config)
    if args.scenario:
        scn = load_scenario(args.scenario)
        barrier_cfgs = barrier_cfgs or scn.barriers
        profile_name = args.profile or scn.profile
    else:
        profile_name = args.profile or "paper"
    if args.lockstep_wait is not None:
        cfg.lockstep_wait = args.lockstep_wait
    cfg.set_guid_options = args.set_guid_options
    key = _trust_options(args, cfg)
    profile = load_profile(profile_name)
    given = " and ".join(f"{flag} {v}" for flag, v in (("--config", args.config), ("--scenario", args.scenario)) if v)
    try:
        core = process.make_core(profile, cfg, barrier_cfgs, noise_scale=args.noise_scale)
    except ValueError as e:       # what only the vehicle's profile decides (the poles its rate loop can follow)
        raise ValueError(f"{given or 'run'} with profile {profile.name!r}: {e}") from None
    if not core.barriers.active() and not args.no_barriers:
        raise ValueError(f"run: no barriers enabled ({given or 'none given'}): give --scenario or --config with enabled "
                         f"[[barrier]] tables, or --no-barriers to run guarding only the actuator limits")
    if core.barriers.active() and args.no_barriers:
        kinds = ", ".join(c.kind for c in barrier_cfgs if c.enabled)
        raise ValueError(f"run: --no-barriers, but {given} enables barriers ({kinds}): drop one or the other")
    gcs = args.gcs if args.gcs is not None else [process.DEFAULT_GCS]
    gcs = [g for g in gcs if g != "none"]
    proc = process.CompanionProcess(core, args.vehicle, args.commander, gcs,
                                    log=(lambda *a, **k: None) if args.quiet else print, tlog=args.tlog,
                                    records=args.records, signing_key=key,
                                    require_signed_commander=args.require_signed_commander,
                                    require_signed_vehicle=args.require_signed_vehicle)
    # SIGTERM and SIGINT stop the loop cleanly: counters said, tlog flushed.  Installed before the banner, whose
    # last line tells a supervisor (and the tests) that we run: a SIGTERM right after it killed us (-15 in CI).
    stopped_by = stop_on_signals(proc)
    print(process.banner(core, args.vehicle, args.commander, gcs), flush=True)
    proc.run()
    return 130 if signal.SIGINT in stopped_by else 0


def _trust_options(args, cfg) -> bytes | None:
    """The signing key and who may write the barrier parameters (CoreConfig.param_writes), from run's flags."""
    from mavlink_msgs.signing import key_from_file
    if args.vehicle_system is not None:
        if not 1 <= args.vehicle_system <= 255:
            raise ValueError(f"--vehicle-system: a MAVLink system id is 1..255, got {args.vehicle_system}")
        cfg.vehicle_system = args.vehicle_system
    if args.signing_key is None:
        if args.require_signed_commander or args.require_signed_vehicle:
            raise ValueError("--require-signed-commander and --require-signed-vehicle need --signing-key FILE")
        cfg.param_writes = "unsigned" if args.allow_unsigned_params else "none"
        return None
    if args.allow_unsigned_params:
        raise ValueError("--allow-unsigned-params contradicts --signing-key: with a key only signed writes count")
    key, warnings = key_from_file(args.signing_key)
    for w in warnings:
        print(f"safety-companion: warning: {w}", file=sys.stderr)
    cfg.param_writes = "signed"
    return key


def _rate(value: str) -> float | None:
    if value == "tick":
        return None
    try:
        x = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--rate-hz takes 'tick' or a rate > 0, got {value!r}") from None
    if not (x > 0 and x < float("inf")):
        raise argparse.ArgumentTypeError(f"--rate-hz takes 'tick' or a rate > 0, got {value!r}")
    return x


def _seconds(value: str) -> float:
    try:
        x = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds > 0, got {value!r}") from None
    if not (x > 0 and x < float("inf")):
        raise argparse.ArgumentTypeError(f"expected seconds > 0, got {value!r}")
    return x


_tolerance = _nonneg("--safe-tolerance", "a number >= 0 (or inf)")


FLY_EPILOG = """exit status:
  0    the scenario was flown to its end, inside its safe set on the telemetry received
  1    failed: no autopilot, telemetry lost, arming / mode / takeoff refused (the ACK result and
       the vehicle's STATUSTEXT named)
  2    bad option, scenario or profile
  3    the flight left the scenario's safe set on its telemetry (every LOCAL_POSITION_NED sample
       from t = 0, judged as the project's judge does: after entry, the limits replayed from the
       scenario's events, beyond --safe-tolerance plus 6 sigma of the scenario's declared
       telemetry noise), or the vehicle hit the ground while it should have been flying
  130  interrupted (Ctrl-C)"""


def cmd_fly(args) -> int:
    from mavlink_msgs.link import Link

    from .law.config import check_events
    from .tools import pilot   # the offboard app: nominal cascade over MAVLink, no barriers

    scn = load_scenario(args.scenario)
    profile = load_profile(args.profile or scn.profile)
    check_events(scn, profile)
    p = pilot.Pilot(scn, profile, target_system=args.target_system, rate_hz=args.rate_hz,
                    duration=args.duration, connect_timeout=args.connect_timeout,
                    telemetry_timeout=args.telemetry_timeout, now=time.monotonic(), clock=args.clock,
                    arm_timeout=args.arm_timeout, safe_tolerance=args.safe_tolerance, setpoint=args.setpoint)
    try:
        link = Link(args.connect, pilot.SYSTEM_ID, pilot.COMPONENT_ID)
    except OSError as e:
        raise ValueError(f"--connect {args.connect}: {e}") from None
    operator = _operator_link(args)
    with link:
        if not args.quiet:
            rate = "every telemetry tick" if args.rate_hz is None else f"{args.rate_hz:g} Hz of vehicle time"
            print(f"fly: {scn.name} ({profile.name} profile, {p.duration:g} s) on {args.connect} as "
                  f"{pilot.SYSTEM_ID}/{pilot.COMPONENT_ID}, target system {args.target_system}, "
                  f"answering {rate}", file=sys.stderr, flush=True)
        try:
            return pilot.fly(p, link, quiet=args.quiet, operator=operator)
        finally:
            if operator is not None:
                operator.close()


def _operator_link(args):
    """fly's --operator link (as a GCS, MAVProxy's 255/190), signed with --signing-key; None without one."""
    from mavlink_msgs.link import Link
    from mavlink_msgs.signing import key_from_file
    if not args.operator:
        if args.signing_key:
            raise ValueError("--signing-key signs the --operator link: give --operator CONN too")
        return None
    key = key_from_file(args.signing_key)[0] if args.signing_key else None
    try:
        return Link(args.operator, 255, 190, signing_key=key)
    except OSError as e:
        raise ValueError(f"--operator {args.operator}: {e}") from None


def cmd_identify(args) -> int:
    from mavlink_msgs.link import Link

    from .tools import identify

    from .tools import pilot

    base = load_profile(args.base_profile)
    out = Path(args.out)
    if out.suffix != ".toml":
        raise ValueError(f"--out {args.out}: expected a .toml file")
    if not out.parent.is_dir():
        raise ValueError(f"--out {args.out}: no such directory {out.parent}")
    name = args.name or out.stem
    ident = identify.Identifier(base, dialect=args.dialect, altitude=args.altitude, target_system=args.target_system,
                                connect_timeout=args.connect_timeout, telemetry_timeout=args.telemetry_timeout,
                                arm_timeout=args.arm_timeout, now=time.monotonic())
    try:
        link = Link(args.connect, pilot.SYSTEM_ID, pilot.COMPONENT_ID)
    except OSError as e:
        raise ValueError(f"--connect {args.connect}: {e}") from None
    with link:
        if not args.quiet:
            print(f"identify: on {args.connect} as {pilot.SYSTEM_ID}/{pilot.COMPONENT_ID}, base profile {base.name!r}, "
                  f"writing {out}", file=sys.stderr, flush=True)
        return identify.identify(ident, link, out, name, quiet=args.quiet)


def cmd_demo(args) -> int:
    from .tools import demo   # the composition: runs plant, companion and pilot as processes

    faults = None
    if args.faults is not None:
        if not args.realtime:
            print("safety-companion demo: --faults needs --realtime (a lockstep plant waits for every tick)",
                  file=sys.stderr)
            return 2
        faults = shlex.split(args.faults)
        _fault_options(faults)
    try:
        demo.demo(_scenarios(args.scenario or ["all"]), Path(args.out), noise=not args.no_noise,
                  realtime=args.realtime, quiet=args.quiet, rate_hz=args.rate_hz, seed=args.seed, faults=faults,
                  setpoint=args.setpoint)
    except demo.DemoError as e:
        print(f"\nsafety-companion demo: {e}", file=sys.stderr)
        return 1
    return 0


def _fault_options(words: list[str]):
    """``faultproxy``'s fault options (a list of words) checked by its own parser: (faults per direction, seed or
    None).  A bad option exits 2 with faultproxy's message, as the proxy itself would."""
    from .tools import faultproxy

    fp_args = build_parser().parse_args(["faultproxy", "--a", "udpout:127.0.0.1:9", "--b", "udpin:127.0.0.1:0", *words])
    try:
        return faultproxy.faults_from_args(fp_args), fp_args.seed
    except ValueError as e:
        print(f"safety-companion: --faults: {e}", file=sys.stderr)
        raise SystemExit(2) from None


def cmd_netsim(args) -> int:
    from .tools import netsim   # the composition: imports plant

    faults, fault_seed = _fault_options(shlex.split(args.faults or ""))
    cpu = netsim.Cpu(command=args.cpu_command_ms / 1e3)
    rows = []
    for name in _scenarios(args.scenario):
        scn = load_scenario(name)
        if args.duration is not None:
            scn = dataclasses.replace(scn, duration=args.duration)
        for seed in args.seeds:
            r = netsim.fly(scn, faults=faults, fault_seed=seed if fault_seed is None else fault_seed, seed=seed,
                           rate_hz=args.rate_hz or 250.0, cpu=cpu)
            figs = "  ".join(f"{f.kind} {f.excess * 1e3:+.1f}" for f in r.figures)
            print(f"{scn.name} seed {seed}: {figs}  (safe commands {r.safe_sent} for {r.ticks} ticks, late samples "
                  f"fused {r.late_fused}, timing holds {r.timing_holds}, infeasible {r.infeasible})", flush=True)
            rows.append(r)
    worst = {}
    for r in rows:
        for f in r.figures:
            worst[f.kind] = max(worst.get(f.kind, -math.inf), f.excess)
    print("largest excess after entry on the truth (mm, mm/s, mrad): "
          + ", ".join(f"{k} {v * 1e3:+.1f}" for k, v in worst.items()))
    return 0


def cmd_campaign(args) -> int:
    from .tools import campaign, campaign_report   # the composition: imports plant (on the workers)

    try:
        s = campaign.run_campaign(args.envelope, args.n, args.seed, Path(args.out), mode=args.mode,
                                  scheduler=args.scheduler, workers=args.workers, resume=args.resume,
                                  duration=args.duration, timeout=args.flight_timeout, quiet=args.quiet)
    except campaign.CampaignError as e:
        print(f"safety-companion campaign: {e}", file=sys.stderr)
        return 2
    print(campaign_report.format_summary(s) + f"\n-> {args.out}/")
    return 0


def cmd_report(args) -> int:
    from .tools import campaign_report, report

    if campaign_report.is_campaign(Path(args.path)):
        print(campaign_report.format_summary(campaign_report.report(Path(args.path))))
        return 0
    for s in report.report_all(Path(args.path)):
        print(report.format_run(s) + "\n")
    return 0


def cmd_bench(args) -> int:
    from .tools import bench   # the composition: imports plant, runs processes

    args.argv = sys.argv[2:] if len(sys.argv) > 2 and sys.argv[1] == "bench" else []
    bench.run(args)
    return 0


def cmd_faultproxy(args) -> int:
    from .tools import faultproxy   # a test tool: UDP only, never parses MAVLink

    return faultproxy.run(args)


def _add_vehicle_session_args(p) -> None:
    """What an offboard app (fly, identify) needs to reach, arm and keep a vehicle."""
    p.add_argument("--target-system", type=int, default=1, help="the vehicle's system id (default 1)")
    p.add_argument("--connect-timeout", type=_seconds, default=10.0,
                   help="wall s to wait for the autopilot's HEARTBEAT (default 10)")
    p.add_argument("--telemetry-timeout", type=_seconds, default=3.0,
                   help="wall s of silent telemetry before giving up (default 3; before the first tick, "
                   "at least the connect timeout)")
    p.add_argument("--arm-timeout", type=_seconds, default=0.0,
                   help="wall s to keep asking a vehicle that refuses to arm (ArduPilot before its EKF converged)")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="safety-companion", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("sim", help="fly scenarios in-process (core + plant dynamics, no UDP)")
    s.add_argument("--scenario", action="append", required=True,
                   help=f"built-in ({', '.join(builtin_scenarios())}), a TOML file, or 'all' (the paper's four); repeatable")
    s.add_argument("--out", default="runs/sim", help="output directory (default runs/sim)")
    s.add_argument("--profile", help="vehicle profile name or TOML file (default: the scenario's)")
    s.add_argument("--no-filter", action="store_true", help="fly the nominal pilot alone (barriers only measured)")
    s.add_argument("--noise", type=_noise, help="'none' or a scale on the profile's noise (default: the scenario's)")
    s.add_argument("--estimator", choices=("auto", "kalman", "truth", "raw"), default="auto",
                   help="state fed to the filter: Kalman estimate, truth, or raw telemetry (auto: kalman if noisy)")
    s.add_argument("--duration", type=float, help="simulated seconds (default: the scenario's)")
    s.add_argument("--seed", type=int, help="noise seed (default: the scenario's)")
    s.add_argument("--quiet", action="store_true", help="no progress line")
    _add_core_arg(s)
    s.set_defaults(func=cmd_sim)

    f = sub.add_parser("fly", help="fly a scenario's reference with the nominal cascade over MAVLink "
                       "(an offboard app that arms and switches mode like MAVSDK; no barriers)",
                       epilog=FLY_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    f.add_argument("--connect", default=DEFAULT_FLY_CONNECT,
                   help=f"pymavlink-style link (default {DEFAULT_FLY_CONNECT}, where MAVSDK listens; "
                   "a bare plant: udpout:127.0.0.1:14560)")
    f.add_argument("--scenario", required=True,
                   help=f"built-in ({', '.join(builtin_scenarios())}) or a TOML file: reference and timed events")
    f.add_argument("--rate-hz", type=_rate, default=None, metavar="tick|HZ",
                   help="'tick' (default): answer every telemetry tick (keeps lockstep deterministic); "
                   "HZ: only ticks >= 1/HZ s of vehicle time apart")
    f.add_argument("--duration", type=_seconds, help="s of scenario time (default: the scenario's)")
    f.add_argument("--profile", help="vehicle profile name or TOML file (default: the scenario's)")
    _add_vehicle_session_args(f)
    f.add_argument("--clock", choices=("offboard", "vehicle"), default="offboard",
                   help="scenario t = 0 at OFFBOARD confirmed (default) or at the vehicle's boot (t = time_boot_ms)")
    f.add_argument("--safe-tolerance", type=_tolerance, default=0.05, metavar="X",
                   help="m, m/s or rad beyond a barrier's set on telemetry before the flight counts as having left "
                   "it (exit 3), on top of 6 sigma of the scenario's telemetry noise (default 0.05; inf: barriers "
                   "not judged, the ground still is)")
    f.add_argument("--setpoint", choices=SETPOINT_CHOICES, default="rates",
                   help="what to send (default rates): thrust + body rates, an attitude quaternion + thrust "
                   "(SET_ATTITUDE_TARGET), or SET_POSITION_TARGET_LOCAL_NED with the reference's position (+ velocity, "
                   "acceleration, yaw), a velocity (NED, + yaw) or a body velocity (BODY_NED, + yaw rate), all "
                   "from the same nominal cascade")
    f.add_argument("--quiet", action="store_true", help="no progress lines")
    f.add_argument("--operator", metavar="CONN",
                   help="the operator's link (a GCS link of the companion): the scenario's barrier parameter events "
                        "go there, since the companion takes QS_* writes from the operator only")
    f.add_argument("--signing-key", metavar="FILE", help="sign the --operator link with this key (as the companion's)")
    f.set_defaults(func=cmd_fly)

    i = sub.add_parser("identify", help="a vehicle profile from the autopilot's parameters and a short, bounded "
                       "manoeuvre (hover, body-rate doublets), written as a profile TOML")
    i.add_argument("--connect", default=DEFAULT_FLY_CONNECT,
                   help=f"pymavlink-style link to the vehicle (default {DEFAULT_FLY_CONNECT}; an ArduPilot SITL's "
                   "udpclient output: udpin:127.0.0.1:PORT)")
    i.add_argument("--base-profile", required=True,
                   help="built-in profile or TOML file: mass, inertia, noise, gains, poles, and whatever is neither "
                   "published nor identified")
    i.add_argument("--out", required=True, help="the profile TOML to write")
    i.add_argument("--name", help="the written profile's name (default: the file's stem)")
    i.add_argument("--dialect", choices=("auto", "ardupilot", "px4"), default="auto",
                   help="which parameters to read and how to fly (default auto: from the HEARTBEAT)")
    i.add_argument("--altitude", type=_seconds, default=5.0, metavar="M",
                   help="ArduPilot: NAV_TAKEOFF altitude, m (default 5); PX4: the pre-roll's hold altitude")
    _add_vehicle_session_args(i)
    i.add_argument("--quiet", action="store_true", help="no progress lines")
    i.set_defaults(func=cmd_identify)

    r = sub.add_parser("run", help="the safety companion: a MAVLink bump in the wire between commander and vehicle")
    r.add_argument("--vehicle", default="udpout:127.0.0.1:14560",
                   help="vehicle link (default udpout:127.0.0.1:14560, the bundled plant's)")
    r.add_argument("--commander", default="udpout:127.0.0.1:14540",
                   help="commander link (default udpout:127.0.0.1:14540: MAVSDK listens there, as for PX4 SITL)")
    r.add_argument("--gcs", action="append", help="GCS link, repeatable (default udpout:127.0.0.1:14550; 'none': no GCS)")
    r.add_argument("--config", help="companion config TOML ([companion] timeouts/allow, [[barrier]] tables)")
    r.add_argument("--scenario", help="take the barriers (and profile) from a scenario")
    r.add_argument("--no-barriers", action="store_true",
                   help="run with no barrier enabled (refused otherwise): commands pass the actuator limits only")
    r.add_argument("--profile", help="vehicle profile name or TOML (default: the scenario's, else paper)")
    r.add_argument("--lockstep-wait", type=float, help="s to wait for each tick's nominal (plant in lockstep)")
    r.add_argument("--noise-scale", type=float, default=1.0, help="scale on the profile's noise for the Kalman filter")
    r.add_argument("--set-guid-options", action="store_true",
                   help="ArduPilot: set GUID_OPTIONS bit 3 (thrust as throttle) instead of only checking it")
    r.add_argument("--tlog", help="write every frame received and sent (both directions) to this .tlog")
    r.add_argument("--records", help="write one CSV row per safe command (barrier h, margins, intervention, solve time)")
    r.add_argument("--quiet", action="store_true", help="no periodic counters on stderr")
    # Trust (issue 13): who may change the barriers, and which vehicle.
    r.add_argument("--signing-key", metavar="FILE",
                   help="MAVLink 2 signing key: a passphrase (hashed as MAVProxy's 'signing key PASSPHRASE') or 64 hex "
                        "digits; we sign what we send, and only signed GCS messages may write QS_* parameters")
    r.add_argument("--allow-unsigned-params", action="store_true",
                   help="without a key: let the GCS links write QS_* parameters unsigned (default: read-only)")
    r.add_argument("--require-signed-vehicle", action="store_true",
                   help="with --signing-key: drop every unsigned message on the vehicle link (an autopilot set up "
                        "with the same key signs all it sends: nobody else can then pose as it)")
    r.add_argument("--require-signed-commander", action="store_true",
                   help="with --signing-key: drop every unsigned message from the commander")
    r.add_argument("--vehicle-system", type=int, metavar="N",
                   help="the vehicle's MAVLink system id (default: the first autopilot HEARTBEAT's)")
    _add_core_arg(r)
    r.set_defaults(func=cmd_run)

    d = sub.add_parser("demo", help="fly the paper's experiments through plant, companion and pilot over UDP")
    d.add_argument("--out", default="runs/demo", help="output directory (default runs/demo)")
    d.add_argument("--scenario", action="append", help="experiment(s) to fly (default: all four of the paper)")
    d.add_argument("--no-noise", action="store_true", help="noise-free telemetry")
    d.add_argument("--realtime", action="store_true", help="real time instead of lockstep")
    d.add_argument("--rate-hz", type=_rate, metavar="HZ", help="the plant's telemetry rate (default 250)")
    d.add_argument("--seed", type=int, help="the plant's noise seed (default: the scenario's)")
    d.add_argument("--faults", metavar="OPTIONS",
                   help="with --realtime: put `faultproxy` between plant and companion with these options, "
                   "e.g. \"--loss 0.1 --delay 5 --jitter 20 --seed 1\"")
    d.add_argument("--setpoint", choices=SETPOINT_CHOICES, default="rates",
                   help="what the pilot sends through the companion (fly --setpoint; default rates)")
    d.add_argument("--quiet", action="store_true", help="no progress")
    _add_core_arg(d)
    d.set_defaults(func=cmd_demo)

    n = sub.add_parser("netsim", help="real time in virtual time: plant, companion and pilot as their processes run "
                       "them, over the fault proxy's network model; deterministic, faster than the wall clock")
    n.add_argument("--scenario", action="append", required=True,
                   help="built-in, a TOML file, or 'all' (the paper's four); repeatable")
    n.add_argument("--faults", metavar="OPTIONS", help="faultproxy's fault options, e.g. \"--loss 0.1 --delay 5 "
                   "--jitter 20\" (its --seed: the network's draws; default each flight's seed)")
    n.add_argument("--seeds", type=lambda v: [int(x) for x in v.split(",")], default=[1],
                   help="the plant's noise seeds, comma-separated (default 1)")
    n.add_argument("--rate-hz", type=_rate, metavar="HZ", help="the plant's telemetry rate (default 250)")
    n.add_argument("--duration", type=float, help="simulated seconds (default: the scenario's)")
    n.add_argument("--cpu-command-ms", type=float, default=0.8,
                   help="modelled compute of a companion turn that makes a safe command (default 0.8 ms)")
    _add_core_arg(n)
    n.set_defaults(func=cmd_netsim)

    c = sub.add_parser("campaign", help="thousands of randomized flights (Dask), judged on the truth by the "
                       "distance outside each set; a Parquet table, a summary and figures")
    c.add_argument("envelope", nargs="?", default="default",
                   help="envelope TOML (a distribution for every scenario field) or a built-in name (default: default)")
    c.add_argument("--n", type=int, default=100, help="number of flights (default 100)")
    c.add_argument("--seed", type=int, default=1, help="campaign seed: flight i is the draw (seed, i) (default 1)")
    c.add_argument("--out", default="runs/campaign", help="output directory (default runs/campaign)")
    c.add_argument("--mode", choices=("sim", "lockstep", "realtime"), default="sim",
                   help="sim: in-process (default); lockstep/realtime: plant, companion and pilot as processes over UDP")
    where = c.add_mutually_exclusive_group()
    where.add_argument("--scheduler", help="an existing Dask scheduler (tcp://host:8786) instead of a local cluster")
    where.add_argument("--workers", type=int, help="local worker processes (default: one per core; realtime: 1)")
    c.add_argument("--resume", action="store_true", help="continue the campaign in --out: skip flights in its table")
    c.add_argument("--duration", type=float, help="s per flight (default: the envelope's)")
    c.add_argument("--flight-timeout", type=float, help="wall s before a flight is a timeout row (default: from its duration)")
    c.add_argument("--quiet", action="store_true", help="no progress")
    _add_core_arg(c)
    c.set_defaults(func=cmd_campaign)

    rp = sub.add_parser("report", help="redraw the figures and summary of a saved run, a directory of runs, "
                        "or a campaign directory")
    rp.add_argument("path")
    rp.set_defaults(func=cmd_report)

    fp = sub.add_parser("faultproxy", help="a UDP relay between two sides that loses, delays, jitters, reorders "
                        "and duplicates datagrams (per direction, seeded)",
                        description="a->b: received on side a, sent from side b; b->a the other way.")
    fp.add_argument("--a", required=True, metavar="SPEC", help="side a: udpin:HOST:PORT (bind, answer the sender) "
                    "or udpout:HOST:PORT (send there), e.g. the vehicle's udpout:127.0.0.1:14560")
    fp.add_argument("--b", required=True, metavar="SPEC", help="side b, e.g. udpin:127.0.0.1:14561 for the companion")
    for name, meta, what in (("loss", "P", "share 0..1 of datagrams dropped"),
                             ("delay", "MS", "constant one-way delay, ms"),
                             ("jitter", "MS", "extra delay uniform in 0..MS ms (reorders by itself)"),
                             ("reorder", "P", "share 0..1 held back behind the next datagram"),
                             ("duplicate", "P", "share 0..1 sent twice")):
        fp.add_argument(f"--{name}", metavar=meta, help=f"{what}, both directions")
        for d in ("ab", "ba"):
            fp.add_argument(f"--{name}-{d}", metavar=meta, help=f"the same, {d[0]}->{d[1]} only (wins over --{name})")
    fp.add_argument("--seed", metavar="S", help="seed of every random draw (default: a random one, said at start)")
    fp.add_argument("--stats-every", metavar="S", help="print the counters every S s (default: only at exit)")
    fp.set_defaults(func=cmd_faultproxy)

    from .tools.bench_options import add_parser as _bench_parser
    _bench_parser(sub)
    sub.choices["bench"].set_defaults(func=cmd_bench)
    return p


def _add_core_arg(p) -> None:
    p.add_argument("--core", choices=("auto", "python", "native"), default=None,
                   help="the safety filter's implementation: native (compiled, companion/native), python (the "
                        "reference it is tested equal to) or auto (native when built; the default)")


def _use_core(core: str | None) -> None:
    """--core for this process and the ones it starts (QS_CORE); an unbuilt native core is an error here."""
    if core is None:
        return
    from .law.native import select
    os.environ["QS_CORE"] = core
    try:
        select(core)
    except RuntimeError as e:
        raise ValueError(str(e)) from None


def main(argv: list[str] | None = None) -> int:
    # Ctrl-C raises KeyboardInterrupt even when started with SIGINT ignored (the background of a
    # non-interactive shell, as CI and supervisors start processes).
    try:
        signal.signal(signal.SIGINT, signal.default_int_handler)
        args = build_parser().parse_args(argv)
        _use_core(getattr(args, "core", None))
        return args.func(args)
    except (ProfileError, ValueError) as e:
        print(f"safety-companion: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\nsafety-companion: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
