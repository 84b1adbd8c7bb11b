"""``safety-companion bench``'s options, apart from the bench itself: building the CLI's parser must
not import the whole product (the law, filterpy, scipy: seconds on a loaded machine before a
restarted companion could command)."""
from __future__ import annotations

PARTS = ("stages", "latency", "sweep", "physics", "lockstep", "osqp", "campaign", "startup")


def add_parser(sub) -> None:
    b = sub.add_parser("bench", help="benchmarks: per-stage cost, latency added over loopback, max rate, "
                       "plant and lockstep speed, OSQP vs exact")
    b.add_argument("--steps", type=int, default=10000, help="ticks of the recorded flight for part 1 (default 10000)")
    b.add_argument("--seconds", type=float, default=3.0, help="s per latency run (default 3)")
    b.add_argument("--rates", default="250,500,1000,2000,4000,8000", help="command rates of the sweep (Hz)")
    b.add_argument("--physics-seconds", type=float, default=5.0, help="simulated s per physics measurement")
    b.add_argument("--lockstep-seconds", type=float, default=10.0, help="simulated s of the lockstep flight")
    b.add_argument("--campaign-flights", type=int, default=40, help="sim flights per campaign run (default 40)")
    b.add_argument("--campaign-duration", type=float, default=10.0, help="s per campaign flight (default 10)")
    b.add_argument("--startup-runs", type=int, default=8, help="companion launches for part 7 (default 8)")
    b.add_argument("--parts", help=f"comma-separated subset of {','.join(PARTS)} (default all)")
    b.add_argument("--json", metavar="FILE", help="also write every figure as JSON")
