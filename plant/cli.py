"""``quad-plant``: the bundled quadrotor plant emulator (``python -m plant`` does the same).

    quad-plant [--profile paper] [--scenario NAME|FILE] [--connect udpin:127.0.0.1:14560 ...]
               [--lockstep] [--speed X] [--truth-log FILE.csv] [--duration S] ...
    quad-plant bench [--json FILE]

Bad profiles, scenarios or options are a clear message on stderr and exit status 2.
"""
from __future__ import annotations

import sys

try:    # Ctrl-C while Python imports us (before main() runs): one line, exit 130, as main() does
    import argparse
    import math
    import signal

    from mavlink_msgs.attitude import euler_to_quat
    from mavlink_msgs.link import Link
    from mavlink_msgs.profile import ProfileError, load_profile
    from mavlink_msgs.scenario import load_scenario

    from .autopilot import DIALECTS, offboard_loss_action
    from .dynamics import State
    from .node import COMPONENT_ID, SYSTEM_ID, Node
    from .truth import TruthLog
    from .vehicle import Vehicle
    from .wind import Wind
except KeyboardInterrupt:
    print("quad-plant: interrupted", file=sys.stderr)
    raise SystemExit(130) from None

DEFAULT_CONNECT = "udpin:127.0.0.1:14560"


def _triple(text: str) -> tuple[float, float, float]:
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected three numbers A,B,C, got {text!r}") from None
    if len(vals) != 3 or not all(math.isfinite(v) for v in vals):
        raise argparse.ArgumentTypeError(f"expected three finite numbers A,B,C, got {text!r}")
    return vals


def _noise(text: str) -> float:
    if text == "none":
        return 0.0
    try:
        k = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 'none' or a scale >= 0, got {text!r}") from None
    if not (math.isfinite(k) and k >= 0):
        raise argparse.ArgumentTypeError(f"noise scale must be >= 0, got {text!r}")
    return k


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return v


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="quad-plant", description="MAVLink quadrotor plant emulator "
                                "(6-DOF rigid body, actuator limits, PX4/ArduPilot-like offboard rate loop).")
    p.add_argument("--profile", help="vehicle profile: built-in name (paper, ...) or TOML file (default: the "
                   "scenario's, else paper)")
    p.add_argument("--scenario", help="scenario name or TOML file: profile, initial state, seed, noise, wind")
    p.add_argument("--connect", action="append", metavar="CONN",
                   help=f"pymavlink-style link, repeatable: udpin:H:P, udpout:H:P, tcp:H:P, tcpin:H:P "
                   f"(default {DEFAULT_CONNECT})")
    p.add_argument("--position", type=_triple, metavar="N,E,D", help="initial position, m (NED)")
    p.add_argument("--velocity", type=_triple, metavar="N,E,D", help="initial velocity, m/s (NED)")
    p.add_argument("--attitude", type=_triple, metavar="R,P,Y", help="initial roll,pitch,yaw, rad")
    p.add_argument("--rates", type=_triple, metavar="P,Q,R", help="initial body rates, rad/s (FRD)")
    p.add_argument("--seed", type=int, help="noise seed (default: the scenario's, else 1)")
    p.add_argument("--noise", type=_noise, help="'none' or a scale on the profile's noise (default 1)")
    p.add_argument("--physics-hz", type=_positive, default=1000.0)
    p.add_argument("--rate-hz", type=_positive, default=250.0, help="telemetry rate (default 250)")
    p.add_argument("--setpoint-timeout", type=_positive, help="s of sim time without a setpoint before the "
                   "hold (default: px4 0.5 = COM_OF_LOSS_T; ardupilot GUID_TIMEOUT 3); sets that parameter")
    p.add_argument("--offboard-warmup", type=float, default=0.0, metavar="S",
                   help="px4: OFFBOARD engages only after a > 2 Hz setpoint stream of S s (PX4 documents ~1 s; "
                   "default 0: one recent setpoint)")
    p.add_argument("--ready-delay", type=float, default=0.0, metavar="S",
                   help="ardupilot: s of sim time before \"ArduPilot Ready\"; until then arming is refused, and "
                   "at Ready the mode becomes STABILIZE whatever was chosen before (ArduCopter does; default 0: "
                   "ready at boot)")
    p.add_argument("--truth-log", metavar="FILE.csv")
    p.add_argument("--duration", type=_positive, help="exit after this many simulated seconds")
    p.add_argument("--speed", type=_positive, default=1.0, help="real-time factor (default 1)")
    p.add_argument("--lockstep", action="store_true", help="advance only when the answer to the last "
                   "telemetry tick has arrived (design.md §5)")
    p.add_argument("--clock-start", choices=("setpoint", "launch"),
                   help="real time: start the clock at the first valid setpoint (as lockstep does; the default "
                   "for an airborne start) or at launch (the default on the ground, as a SITL)")
    p.add_argument("--lockstep-timeout", type=_positive, default=1.0, help="wall s (default 1.0)")
    p.add_argument("--dialect", choices=sorted(DIALECTS), default="px4",
                   help="which autopilot to emulate in HEARTBEAT/modes (default px4)")
    return p


def build(args):
    """(vehicle, scenario or None) from parsed options; ProfileError/ValueError on bad input."""
    scen = load_scenario(args.scenario) if args.scenario else None
    profile = load_profile(args.profile or (scen.profile if scen else "paper"))
    ini = scen.initial if scen else None
    pos = args.position or (ini.position if ini else (0.0, 0.0, 0.0))
    vel = args.velocity or (ini.velocity if ini else (0.0, 0.0, 0.0))
    att = args.attitude or (ini.attitude if ini else (0.0, 0.0, 0.0))
    rates = args.rates or (ini.rates if ini else (0.0, 0.0, 0.0))
    state = State(*pos, *vel, *euler_to_quat(*att), *rates)
    seed = args.seed if args.seed is not None else (scen.seed if scen else 1)
    noise = args.noise if args.noise is not None else (scen.noise if scen else 1.0)
    w = scen.wind if scen else None
    wind = Wind(w.force, w.gust, w.gust_tau, seed) if w else Wind(seed=seed)
    if not (math.isfinite(args.offboard_warmup) and args.offboard_warmup >= 0):
        raise ValueError(f"--offboard-warmup must be >= 0, got {args.offboard_warmup}")
    if not (math.isfinite(args.ready_delay) and args.ready_delay >= 0):
        raise ValueError(f"--ready-delay must be >= 0, got {args.ready_delay}")
    if args.ready_delay > 0 and args.dialect != "ardupilot":
        raise ValueError("--ready-delay emulates ArduPilot's boot: it needs --dialect ardupilot")
    if args.rate_hz > args.physics_hz:
        raise ValueError(f"--rate-hz {args.rate_hz} exceeds --physics-hz {args.physics_hz}")
    vehicle = Vehicle(profile, state, physics_hz=args.physics_hz, rate_hz=args.rate_hz, seed=seed,
                      noise_scale=noise, wind=wind, setpoint_timeout=args.setpoint_timeout, dialect=args.dialect,
                      offboard_warmup=args.offboard_warmup)
    vehicle.autopilot.delay_ready(args.ready_delay)
    return vehicle, scen


def main(argv: list[str] | None = None) -> int:
    try:
        return _main(sys.argv[1:] if argv is None else argv)
    except KeyboardInterrupt:        # Ctrl-C before the node's own handler (start-up): no traceback
        print("\nquad-plant: interrupted", file=sys.stderr)
        return 130


def _main(argv: list[str]) -> int:
    if argv[:1] == ["bench"]:
        from .bench import main as bench_main
        return bench_main(argv[1:])
    args = parser().parse_args(argv)
    try:
        vehicle, scen = build(args)
        links = [Link(c, SYSTEM_ID, COMPONENT_ID) for c in (args.connect or [DEFAULT_CONNECT])]
    except (ProfileError, ValueError, OSError) as e:
        print(f"quad-plant: error: {e}", file=sys.stderr)
        return 2
    duration = args.duration
    truth = TruthLog(args.truth_log) if args.truth_log else None
    p = vehicle.profile
    ap = vehicle.autopilot
    print(f"quad-plant: profile {p.name} ({p.actuator.model} actuators), "
          f"{'airborne, armed, offboard' if ap.armed else 'on the ground, disarmed'}, "
          f"physics {vehicle.physics_hz:g} Hz, telemetry {vehicle.rate_hz:g} Hz, "
          f"{'lockstep' if args.lockstep else f'real time x{args.speed:g}'}, dialect {ap.dialect.name}",
          flush=True)
    if ap.ardupilot:
        thr = ("throttle" if int(ap.params["GUID_OPTIONS"]) & 8 else "a climb-rate demand (GUID_OPTIONS bit 3 clear)")
        print(f"quad-plant: ArduCopter GUIDED: SET_ATTITUDE_TARGET.thrust is {thr}; attitude targets only when "
              f"flying (NAV_TAKEOFF first from the ground); GUID_TIMEOUT {ap.setpoint_timeout:g} s", flush=True)
    else:
        act = ap.params["COM_OBL_RC_ACT"]
        print(f"quad-plant: PX4 offboard loss: COM_OF_LOSS_T {ap.setpoint_timeout:g} s, then COM_OBL_RC_ACT "
              f"{act:g} ({offboard_loss_action(act)[0]})", flush=True)
    for link in links:
        host, port = link.local_address[:2]
        print(f"quad-plant: link {link.conn} local {host}:{port}", flush=True)
    on_setpoint = (args.clock_start or ("setpoint" if ap.armed else "launch")) == "setpoint"
    if not args.lockstep:
        print(f"quad-plant: real-time clock starts at {'the first valid setpoint' if on_setpoint else 'launch'}",
              flush=True)
    node = Node(vehicle, links, lockstep=args.lockstep, lockstep_timeout=args.lockstep_timeout,
                speed=args.speed, duration=duration, truth=truth, start_on_setpoint=on_setpoint)
    try:
        node.run()
    finally:
        for link in links:
            link.close()
    return 130 if node.stopped_by == signal.SIGINT else 0     # Ctrl-C: as a shell expects


if __name__ == "__main__":
    sys.exit(main())
