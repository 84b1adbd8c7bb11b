"""``quad-plant bench``: how fast the plant runs on this machine.

1. Physics real-time factor at 1 kHz: the whole per-step pipeline (autopilot rate loop with the
   true state, actuator saturation, RK4, ground check), no I/O, for each built-in profile; and one
   bare RK4 step in plain Python vs numpy (the issue asks to measure and choose).
2. Lockstep round trip: a ``quad-plant --lockstep`` subprocess and a trivial in-process client over
   UDP loopback that answers every LOCAL_POSITION_NED with a hover setpoint stamped with its time;
   ticks per wall second and the resulting sim real-time factor.

    quad-plant bench [--seconds 5] [--ticks 2000] [--json FILE]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
import time

from mavlink_msgs.dialect import mavlink
from mavlink_msgs.messages import AttitudeTarget
from mavlink_msgs.profile import builtin_profiles, load_profile

from .dynamics import Body, State, rk4_step
from .vehicle import Vehicle


def physics_rtf(profile_name: str, sim_seconds: float) -> float:
    """Simulated seconds per wall second of the full physics pipeline, hovering under a rate stream."""
    prof = load_profile(profile_name)
    v = Vehicle(prof, State(z=-5.0), noise_scale=0.0)
    sp = AttitudeTarget.rates_thrust(0.1, -0.1, 0.05, prof.hover_thrust)
    ticks = int(sim_seconds * v.rate_hz)
    t0 = time.perf_counter()
    for _ in range(ticks):
        v.autopilot.accept_setpoint(sp, v.t)
        v.advance_tick()
    return v.t / (time.perf_counter() - t0)


def rk4_plain_us(steps: int = 20000) -> float:
    k = Body(0.45, 9.81, 0.091, 0.091, 0.182).constants()
    s = State(z=-5.0, p=0.1, q=0.2, r=0.3)
    t0 = time.perf_counter()
    for _ in range(steps):
        s = rk4_step(s, 1e-3, 4.4, (0.01, 0.0, 0.0), (0.0, 0.0, 0.0), k)
    return (time.perf_counter() - t0) / steps * 1e6


def rk4_numpy_us(steps: int = 5000) -> float:
    """The same model vectorised with numpy (13-element arrays), for the comparison only."""
    import numpy as np
    m, g = 0.45, 9.81
    inertia = np.array([0.091, 0.091, 0.182])
    e3g = np.array([0.0, 0.0, g])
    tau = np.array([0.01, 0.0, 0.0])

    def f(s, F):
        qw, qx, qy, qz = s[6:10]
        w = s[10:13]
        re3 = np.array([2 * (qx * qz + qw * qy), 2 * (qy * qz - qw * qx), 1 - 2 * (qx * qx + qy * qy)])
        acc = e3g - F / m * re3
        om = np.array([[0, -w[0], -w[1], -w[2]], [w[0], 0, w[2], -w[1]],
                       [w[1], -w[2], 0, w[0]], [w[2], w[1], -w[0], 0]])
        qdot = 0.5 * om @ s[6:10]
        wdot = (tau - np.cross(w, inertia * w)) / inertia
        return np.concatenate((s[3:6], acc, qdot, wdot))

    s = np.array(State(z=-5.0, p=0.1, q=0.2, r=0.3), dtype=float)
    h = 1e-3
    t0 = time.perf_counter()
    for _ in range(steps):
        k1 = f(s, 4.4)
        k2 = f(s + 0.5 * h * k1, 4.4)
        k3 = f(s + 0.5 * h * k2, 4.4)
        k4 = f(s + h * k3, 4.4)
        s = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        s[6:10] /= np.linalg.norm(s[6:10])
    return (time.perf_counter() - t0) / steps * 1e6


def lockstep_round_trip(ticks: int, timeout: float = 60.0) -> dict:
    """Ticks/s of a lockstep plant answered by a trivial client over loopback UDP."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.5)
    port = sock.getsockname()[1]
    rate_hz = 250.0
    duration = ticks / rate_hz
    proc = subprocess.Popen([sys.executable, "-m", "plant", "--lockstep", "--connect", f"udpout:127.0.0.1:{port}",
                             "--position", "0,0,-5", "--noise", "none", "--duration", repr(duration),
                             "--rate-hz", repr(rate_hz)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    enc = mavlink.MAVLink(None, srcSystem=245, srcComponent=190)
    dec = mavlink.MAVLink(None)
    dec.robust_parsing = True
    hover = load_profile("paper").hover_thrust
    answered, n, t_first, t_last, peer = -1, 0, None, None, None
    end = time.monotonic() + timeout
    try:
        while time.monotonic() < end and proc.poll() is None:
            try:
                data, peer = sock.recvfrom(65535)
            except socket.timeout:
                if peer is not None and answered < 0:
                    sock.sendto(AttitudeTarget.rates_thrust(0, 0, 0, hover).to_msg().pack(enc), peer)
                continue
            for m in dec.parse_buffer(data) or []:
                if m.get_type() == "LOCAL_POSITION_NED" and m.time_boot_ms > answered:
                    answered = m.time_boot_ms
                    n += 1
                    if t_first is None:
                        t_first = time.perf_counter()
                    t_last = time.perf_counter()
                    sp = AttitudeTarget.rates_thrust(0, 0, 0, hover, time_boot_ms=m.time_boot_ms)
                    sock.sendto(sp.to_msg().pack(enc), peer)
            if answered < 0 and peer is not None:
                sock.sendto(AttitudeTarget.rates_thrust(0, 0, 0, hover).to_msg().pack(enc), peer)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        sock.close()
    wall = (t_last - t_first) if t_first is not None and t_last is not None else 0.0
    rate = (n - 1) / wall if wall > 0 else 0.0
    return {"ticks": n, "wall_s": wall, "ticks_per_s": rate, "sim_rtf": rate / rate_hz, "rate_hz": rate_hz}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="quad-plant bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="sim seconds per physics measurement")
    ap.add_argument("--ticks", type=int, default=2000, help="lockstep ticks to time")
    ap.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    args = ap.parse_args(argv)
    machine = {"cpus": os.cpu_count(), "python": platform.python_version(), "machine": platform.machine(),
               "processor": platform.processor() or platform.uname().machine}
    out = {"machine": machine, "physics_hz": 1000.0, "physics_rtf": {}}
    print(f"quad-plant bench on {machine['cpus']} CPUs, Python {machine['python']} ({machine['machine']})")
    for name in builtin_profiles():
        rtf = physics_rtf(name, args.seconds)
        out["physics_rtf"][name] = rtf
        print(f"  physics at 1 kHz, profile {name:16s}: {rtf:7.1f}x real time")
    plain, vec = rk4_plain_us(), rk4_numpy_us()
    out["rk4_step_us"] = {"plain_python": plain, "numpy": vec}
    print(f"  one RK4 step (13 states): plain Python {plain:.2f} us, numpy {vec:.2f} us "
          f"(plain is {vec / plain:.1f}x faster)")
    ls = lockstep_round_trip(args.ticks)
    out["lockstep"] = ls
    print(f"  lockstep round trip over UDP loopback: {ls['ticks_per_s']:.0f} ticks/s "
          f"({ls['sim_rtf']:.1f}x real time at {ls['rate_hz']:g} Hz telemetry, {ls['ticks']} ticks)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
        print(f"  wrote {args.json}")
    return 0
