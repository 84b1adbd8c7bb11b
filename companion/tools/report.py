"""Figures and the summary of a flown run, laid out like the paper's (§V, Figs. 2–6).

A run directory holds what ``safety-companion demo`` writes for one experiment:
``scenario.toml`` (the experiment), ``run.json`` (reference time offset: the pilot's t = 0 in
vehicle time), ``flight.tlog`` (every frame the companion saw and sent), ``records.csv`` (one row
per safe command: barrier h, margins, intervention, solve time, the estimate) and ``truth.csv``
(the plant's truth).  A run flown against an autopilot SITL has only the tlog: then the figures
use the vehicle's telemetry and the summary says which numbers cannot be computed.

Colours as the paper: reference red, flown path blue, barrier limits black dashed (drawn as they
change mid-flight).  Altitude is drawn up (−z of NED).
"""
from __future__ import annotations

import csv
import json
import math
import statistics
from dataclasses import asdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from mavlink_msgs.profile import load_profile  # noqa: E402
from mavlink_msgs.scenario import Scenario, load_scenario  # noqa: E402

from ..law.config import KIND_CODES, BarrierSet  # noqa: E402
from .metrics import barrier_figures, read_truth, rect_h, rms, tracking_errors_inside  # noqa: E402

FIG_SIZE = (10.0, 6.0)   # inches at DPI → 1000 × 600 px
DPI = 100
# (column in the truth log, label, sign to draw it with, which barrier kind limits it, which state of it)
STATE_PLOTS = {
    "x": ("x (m)", 1, "lateral_position", 0), "y": ("y (m)", 1, "lateral_position", 1),
    "z": ("altitude −z (m)", -1, "altitude_position", 0),
    "vx": ("ẋ (m/s)", 1, "lateral_velocity", 0), "vy": ("ẏ (m/s)", 1, "lateral_velocity", 1),
    "vz": ("climb rate −ż (m/s)", -1, "altitude_velocity", 0),
}


def _layout(scn: Scenario) -> list[list[str]]:
    kinds = {b.kind for b in scn.barriers if b.enabled}
    if {"altitude_position", "lateral_position"} <= kinds:            # unified: paper Fig. 5
        return [["x", "y", "z"], ["vx", "vy", "vz"]]
    if kinds & {"altitude_position", "altitude_velocity"}:            # paper Fig. 2
        return [["z", "vz"]]
    if "lateral_velocity" in kinds:                                    # paper Fig. 4
        return [["vx"], ["vy"]]
    return [["x"], ["y"]]                                              # paper Fig. 3


def limit_timeline(scn: Scenario, profile, times: list[float]):
    """For each row time, the BarrierSet in force (events replayed as the companion got them)."""
    bs = BarrierSet(profile, scn.barriers)
    events = list(scn.events)
    out = []
    for t in times:
        while events and events[0].t <= t:
            for k, v in events.pop(0).set.items():
                bs.set_param(k, v)
        out.append({k: bs.get(k) for k in KIND_CODES})
    return out


def read_records(path: Path) -> dict[str, list]:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return {k: [r[k] for r in rows] for k in (rows[0].keys() if rows else [])}


EARTH_R = 6378137.0


def telemetry_from_tlog(path: Path) -> tuple[dict[str, list[float]], str]:
    """Truth-like columns from a tlog, and what they are.

    An ArduPilot SITL's SIM_STATE (the simulator's state; the companion asks for it) is the truth:
    NED by a flat-earth conversion around its first sample (the vehicle on the ground at the EKF
    origin), timed by the newest vehicle time_boot_ms.  Without it, the vehicle's LOCAL_POSITION_NED."""
    from pymavlink import mavutil
    m = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    keys = ("t", "x", "y", "z", "vx", "vy", "vz")
    tel, sim = {k: [] for k in keys}, {k: [] for k in keys}
    seen, origin, t_boot = set(), None, 0.0
    while True:
        msg = m.recv_match(type=["LOCAL_POSITION_NED", "SIM_STATE"])
        if msg is None:
            break
        if msg.get_srcComponent() != 1:
            continue
        if msg.get_type() == "LOCAL_POSITION_NED":
            t_boot = msg.time_boot_ms / 1000.0
            if msg.time_boot_ms in seen:
                continue
            seen.add(msg.time_boot_ms)
            row = (t_boot, msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
            dest = tel
        else:
            lat, lon = getattr(msg, "lat_int", 0) or int(msg.lat), getattr(msg, "lon_int", 0) or int(msg.lon)
            if origin is None:
                origin = (lat, lon, msg.alt)
            dn = math.radians((lat - origin[0]) * 1e-7) * EARTH_R
            de = math.radians((lon - origin[1]) * 1e-7) * EARTH_R * math.cos(math.radians(origin[0] * 1e-7))
            row, dest = (t_boot, dn, de, origin[2] - msg.alt, msg.vn, msg.ve, msg.vd), sim
        for k, v in zip(keys, row):
            dest[k].append(v)
    if len(sim["t"]) > 10:
        return sim, "SITL truth (SIM_STATE)"
    return tel, "telemetry"


def _ref_at(scn, t: float):
    """The pilot's reference: during the pre-roll (t < 0) it holds r_d(0) at rest."""
    if t >= 0:
        return scn.reference.derivatives(t)
    return scn.reference.position(0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)


def in_scenario_time(cols: dict, t0: float) -> dict:
    out = dict(cols)
    out["t"] = [t - t0 for t in cols["t"]]
    return out


def draw_states(scn, profile, cols, path: Path, source: str) -> None:
    """Constrained states vs the reference; ``cols`` in scenario time (the pilot's t; < 0 = pre-roll)."""
    layout = _layout(scn)
    nr, nc = len(layout), len(layout[0])
    fig, axes = plt.subplots(nr, nc, figsize=FIG_SIZE, dpi=DPI, squeeze=False, sharex=True)
    t = cols["t"]
    lims = limit_timeline(scn, profile, t)
    ref = [_ref_at(scn, ti) for ti in t]
    for i, row in enumerate(layout):
        for j, key in enumerate(row):
            ax = axes[i][j]
            label, sign, kind, idx = STATE_PLOTS[key]
            deriv = 1 if key.startswith("v") else 0
            axis = "xyz".index(key[-1])
            ax.plot(t, [sign * r[deriv][axis] for r in ref], color="red", lw=1.2, label="reference")
            ax.plot(t, [sign * v for v in cols[key]], color="blue", lw=1.4, label=f"flown ({source})")
            enabled = [lim[kind].enabled for lim in lims]
            if any(enabled):
                for bound in (-1, 1):
                    ys = [sign * (lim[kind].center[idx] + bound * lim[kind].limit[idx]) if en else math.nan
                          for lim, en in zip(lims, enabled)]
                    ax.plot(t, ys, color="black", ls="--", lw=1.0, label="barrier limit" if bound == 1 else None)
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
            if i == nr - 1:
                ax.set_xlabel("scenario time (s)")
    axes[0][0].legend(loc="upper right", fontsize=8)
    fig.suptitle(f"{scn.name}: {scn.description}", fontsize=9, wrap=True)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def draw_barriers(scn, profile, cols, records, path: Path) -> None:
    """Each barrier's h over time on the flown states, and when the filter intervened."""
    fig, ax = plt.subplots(figsize=FIG_SIZE, dpi=DPI)
    t = cols["t"]
    lims = limit_timeline(scn, profile, t)
    for b in scn.barriers:
        if not b.enabled or b.kind == "tilt" or b.kind not in ("altitude_position", "altitude_velocity",
                                                                "lateral_position", "lateral_velocity"):
            continue
        keys = {"altitude_position": ("z",), "altitude_velocity": ("vz",), "lateral_position": ("x", "y"),
                "lateral_velocity": ("vx", "vy")}[b.kind]
        hs = [rect_h([cols[k][i] for k in keys], lim[b.kind].center, lim[b.kind].limit, lim[b.kind].r)
              for i, lim in enumerate(lims)]
        ax.plot(t, [max(h, -1.0) for h in hs], lw=1.2, label=f"h {b.kind}")
    if records and records.get("t"):
        rt = [float(x) for x in records["t"]]
        iv = [x == "1" for x in records["intervened"]]
        start = None
        for ti, on in zip(rt + [math.inf], iv + [False]):
            if on and start is None:
                start = ti
            elif not on and start is not None:
                ax.axvspan(start, ti, color="orange", alpha=0.15, lw=0)
                start = None
        ax.plot([], [], color="orange", alpha=0.4, lw=6, label="filter intervened")
    ax.axhline(0.0, color="black", ls="--", lw=1.0)
    ax.set_ylim(-1.05, 1.05)
    ax.set_xlabel("scenario time (s)")
    ax.set_ylabel("h (≥ 0 inside; clipped at −1)")
    ax.legend(loc="lower right", fontsize=8)
    ax.grid(alpha=0.3)
    ax.set_title(f"{scn.name}: barrier values on the flown states")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def draw_path3d(scn, profile, cols, path: Path) -> None:
    """Paper Fig. 6: the 3-D path inside the unified safe set (lateral rectellipse × altitude band)."""
    fig = plt.figure(figsize=(8.0, 8.0), dpi=DPI)
    ax = fig.add_subplot(projection="3d")
    bs = BarrierSet(profile, scn.barriers)
    lp, ap = bs.get("lateral_position"), bs.get("altitude_position")
    n = 120
    ring = []
    for k in range(n + 1):
        a = 2 * math.pi * k / n
        c, s = math.cos(a), math.sin(a)
        # rectellipse boundary: |x/p|^r + |y/p|^r = 1  →  x = p·sign(c)|c|^(2/r)
        ring.append((lp.center[0] + lp.limit[0] * math.copysign(abs(c) ** (2 / lp.r), c),
                     lp.center[1] + lp.limit[1] * math.copysign(abs(s) ** (2 / lp.r), s)))
    for zc in (ap.center[0] - ap.limit[0], ap.center[0] + ap.limit[0]):
        ax.plot([p[0] for p in ring], [p[1] for p in ring], [-zc] * len(ring), color="cyan", lw=1.0)
    for k in range(0, n, 10):
        ax.plot([ring[k][0]] * 2, [ring[k][1]] * 2, [-(ap.center[0] - ap.limit[0]), -(ap.center[0] + ap.limit[0])],
                color="cyan", lw=0.6)
    ref = [_ref_at(scn, ti)[0] for ti in cols["t"]]
    ax.plot([r[0] for r in ref], [r[1] for r in ref], [-r[2] for r in ref], color="red", ls="--", lw=1.0,
            label="reference")
    ax.plot(cols["x"], cols["y"], [-z for z in cols["z"]], color="blue", lw=1.4, label="flown")
    ax.set_xlabel("x north (m)")
    ax.set_ylabel("y east (m)")
    ax.set_zlabel("altitude (m)")
    ax.legend(loc="upper left")
    ax.set_title(f"{scn.name}: flight path inside the unified safe set (cyan)")
    fig.savefig(path)       # (no tight_layout: it warns on 3-D axes)
    plt.close(fig)


def _estimate_rms(truth, records) -> dict | None:
    """Kalman estimate vs truth, next to raw telemetry noise (from the profile: the plant's σ).  In real
    time a record is the estimate predicted to when its command acts, between two truth rows: the truth
    is interpolated there (linear over one tick)."""
    if not records or not records.get("t") or not truth:
        return None
    import numpy as np
    tt = np.asarray(truth["t"], dtype=float)
    tr = np.asarray(records["t"], dtype=float)
    keep = (tr >= tt[0]) & (tr <= tt[-1])
    out = {}
    for ch, keys in (("position", ("x", "y", "z")), ("velocity", ("vx", "vy", "vz"))):
        sq = sum((np.asarray(records["est_" + k], dtype=float)[keep] - np.interp(tr[keep], tt, truth[k])) ** 2
                 for k in keys)
        out[ch] = float(np.sqrt(np.mean(sq))) if sq.size else math.nan
    return out


def summarize_run(run: Path) -> dict:
    scn = load_scenario(str(run / "scenario.toml"))
    profile = load_profile(scn.profile)
    meta = json.loads((run / "run.json").read_text()) if (run / "run.json").exists() else {}
    t0 = float(meta.get("reference_t0", 0.0))
    truth = read_truth(run / "truth.csv") if (run / "truth.csv").exists() else None
    records = read_records(run / "records.csv") if (run / "records.csv").exists() else None
    missing = []
    source = "truth"
    if truth is None:
        cols, source = telemetry_from_tlog(run / "flight.tlog")
        missing.append("no truth CSV: Kalman error vs truth cannot be computed" + (
            "; barrier figures use the vehicle's telemetry, not the truth" if source == "telemetry" else ""))
    else:
        cols = truth
    shifted = in_scenario_time(cols, t0)
    figs = barrier_figures(scn, profile, shifted)
    if "qw" not in cols:
        missing.append("the tilt barrier's figures need the attitude truth")
    # Tracking from the pilot's t = 0 on (before it, the pre-roll holds r_d(0)).
    flown = {k: [v for v, t in zip(col, shifted["t"]) if t >= 0] for k, col in shifted.items()}
    errs = tracking_errors_inside(scn, profile, flown) if truth else []
    s = {"scenario": scn.name, "source": source, "reference_t0": t0,
         "barriers": [asdict(f) for f in figs],
         "tracking_rms_inside_m": rms(errs), "tracking_max_inside_m": max(errs) if errs else math.nan,
         "tracking_rows": len(errs), "missing": missing}
    if records and records.get("t"):
        st = sorted(float(x) for x in records["solve_us"])
        bad = [float(t) - t0 for t, a, b in zip(records["t"], records["thrust_status"], records["torque_status"])
               if a != "optimal" or b != "optimal"]
        s.update({"steps": len(st), "intervened_share": sum(x == "1" for x in records["intervened"]) / len(st),
                  "infeasible_steps": len(bad),
                  # in scenario time, as the entry times: whether any came after the sets were entered
                  "last_infeasible_t": max(bad) if bad else None,
                  "solve_us_median": statistics.median(st), "solve_us_p99": st[int(0.99 * (len(st) - 1))]})
    else:
        missing.append("no records.csv: intervention share, infeasible steps and solve times cannot be computed")
    est = _estimate_rms(truth, records)
    if est:
        n = profile.noise
        s["kalman_rms"] = est
        s["raw_noise_rms"] = {"position": n.position * math.sqrt(3), "velocity": n.velocity * math.sqrt(3)}
    return s


def format_run(s: dict) -> str:
    out = [f"### {s['scenario']} (on the {s['source']})", "",
           "| barrier | started inside | entry (s) | excess (Euclidean) after entry | time outside (s) | unavoidable "
           "| min h after entry |",
           "| --- | --- | --- | --- | --- | --- | --- |"]
    for b in s["barriers"]:
        entry = ", ".join(f"{x:.2f}" for x in b["entry_times"]) or "–"
        out.append(f"| {b['kind']} | {'yes' if b['started_inside'] else 'no'} | {entry} | "
                   f"{b['excess']:+.4f} | {b['time_outside']:.2f} | {b['unavoidable']:.4f} | {b['min_h']:+.4f} |")
    out.append("")
    if s["tracking_rows"]:
        out.append(f"- tracking RMS while the reference is well inside: {s['tracking_rms_inside_m'] * 100:.2f} cm "
                   f"(max {s['tracking_max_inside_m'] * 100:.2f} cm, {s['tracking_rows']} rows)")
    else:
        out.append("- tracking while the reference is well inside: the reference never stays inside ≥ 2 s")
    if "steps" in s:
        out.append(f"- filter intervened on {s['intervened_share'] * 100:.1f} % of {s['steps']} steps; "
                   f"infeasible steps {s['infeasible_steps']}; QP solve median {s['solve_us_median']:.0f} µs, "
                   f"p99 {s['solve_us_p99']:.0f} µs")
    if "kalman_rms" in s:
        k, r = s["kalman_rms"], s["raw_noise_rms"]
        out.append(f"- Kalman RMS error vs raw noise: position {k['position'] * 1000:.1f} / {r['position'] * 1000:.1f} mm, "
                   f"velocity {k['velocity'] * 1000:.1f} / {r['velocity'] * 1000:.1f} mm/s")
    out += [f"- not computed: {m}" for m in s["missing"]]
    return "\n".join(out)


def report(run: Path) -> dict:
    """Redraw the figures and the summary of one run directory; returns the summary."""
    s = summarize_run(run)
    scn = load_scenario(str(run / "scenario.toml"))
    profile = load_profile(scn.profile)
    truth = read_truth(run / "truth.csv") if (run / "truth.csv").exists() else None
    t0 = s["reference_t0"]
    cols = in_scenario_time(truth if truth else telemetry_from_tlog(run / "flight.tlog")[0], t0)
    records = read_records(run / "records.csv") if (run / "records.csv").exists() else None
    if records:
        records["t"] = [float(x) - t0 for x in records["t"]]
    src = s["source"]
    draw_states(scn, profile, cols, run / "states.png", src)
    draw_barriers(scn, profile, cols, records, run / "barriers.png")
    if _layout(scn)[0] == ["x", "y", "z"]:
        draw_path3d(scn, profile, cols, run / "path3d.png")
    (run / "summary.json").write_text(json.dumps(s, indent=2, default=float) + "\n")
    (run / "summary.md").write_text(format_run(s) + "\n")
    return s


def report_all(path: Path) -> list[dict]:
    """A run directory, or a directory of them (what ``demo --out`` writes): redraw everything."""
    runs = [path] if (path / "scenario.toml").exists() else sorted(p for p in path.iterdir()
                                                                   if (p / "scenario.toml").exists())
    if not runs:
        raise ValueError(f"{path}: no run directory (a scenario.toml with flight.tlog) here")
    out = [report(r) for r in runs]
    if path != runs[0]:
        (path / "summary.md").write_text("# quadsafe run summary\n\n" + "\n\n".join(format_run(s) for s in out) + "\n")
    return out
