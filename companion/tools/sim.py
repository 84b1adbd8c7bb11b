"""In-process closed loop: the plant's vehicle + the nominal pilot + the safety filter, no UDP.

A composition module (like ``demo`` and ``bench``): it is allowed to import ``plant``; the
companion's flight path (``safety_filter``, ``barriers``, ``qp``, ``estimator``) is not.

Each telemetry tick, in the order the real processes would do it:
measure (plant sensors) → estimate (Kalman, or the truth when noise-free) → nominal cascade for
the reference → safety filter (thrust QP, then torque QP) → SET_ATTITUDE_TARGET to the autopilot
→ physics to the next tick.  Scenario events are applied as the companion's PARAM_SETs.
"""
from __future__ import annotations

import json
import math
import statistics
from dataclasses import asdict, dataclass, field
from pathlib import Path

from mavlink_msgs.attitude import euler_to_quat, euler_to_rotmat, quat_to_rotmat
from mavlink_msgs.messages import AttitudeTarget
from mavlink_msgs.profile import Profile, load_profile
from mavlink_msgs.scenario import Scenario
from plant import dynamics
from plant.truth import HEADER, TruthLog
from plant.vehicle import Vehicle
from plant.wind import Wind

from ..law.config import BarrierSet, check_events
from ..law.estimator import StateEstimator
from .metrics import barrier_figures, rms, tracking_errors_inside
from ..law.nominal import nominal_command
from ..law.native import select as select_core
from ..law.safety_filter import EST_K_DEFAULT, estimation_margins
from ..law.state import Model, VehicleState


@dataclass
class SimResult:
    scenario: str
    filtered: bool
    noise: float
    estimator: str
    duration: float
    steps: int = 0
    intervened: int = 0
    infeasible: int = 0
    braked: int = 0                  # steps the backup check braked
    solve_times: list[float] = field(default_factory=list)
    columns: dict[str, list[float]] = field(default_factory=dict)
    est_sq_err: dict[str, float] = field(default_factory=dict)
    raw_sq_err: dict[str, float] = field(default_factory=dict)
    records: list = field(default_factory=list)
    diverged: str | None = None


def make_vehicle(scn: Scenario, profile: Profile, *, noise: float, seed: int, physics_hz: float = 1000.0,
                 rate_hz: float = 250.0) -> Vehicle:
    ini = scn.initial
    s = dynamics.State(*ini.position, *ini.velocity, *euler_to_quat(*ini.attitude), *ini.rates)
    w = scn.wind
    return Vehicle(profile, s, physics_hz=physics_hz, rate_hz=rate_hz, seed=seed, noise_scale=noise,
                   wind=Wind(w.force, w.gust, w.gust_tau, seed=seed + 1))


def _truth_state(v: Vehicle) -> VehicleState:
    s = v.state
    return VehicleState(v.t, s.position, s.velocity, quat_to_rotmat(s.quat), s.rates)


def _measured_state(t: float, m) -> VehicleState:
    return VehicleState(t, m.position, m.velocity, euler_to_rotmat(*m.euler), m.rates)


_EST_CHANNELS = ("position", "velocity", "attitude", "rates")


def _sq_errors(est: VehicleState, truth: VehicleState) -> dict[str, float]:
    def d(a, b):
        return sum((x - y) ** 2 for x, y in zip(a, b))
    # attitude error as the tilt of R_est^T R_true (small-angle: |vee(R_e)|²)
    Re, Rt = est.R, truth.R
    err = [[sum(Re[k][i] * Rt[k][j] for k in range(3)) for j in range(3)] for i in range(3)]
    ang = ((err[2][1] - err[1][2]) / 2, (err[0][2] - err[2][0]) / 2, (err[1][0] - err[0][1]) / 2)
    return {"position": d(est.pos, truth.pos), "velocity": d(est.vel, truth.vel),
            "attitude": sum(a * a for a in ang), "rates": d(est.omega, truth.omega)}


def run(scn: Scenario, *, profile: Profile | None = None, filtered: bool = True, noise: float | None = None,
        estimator: str = "auto", duration: float | None = None, truth_path: str | Path | None = None,
        seed: int | None = None, keep_records: bool = False, progress=None, est_k: float = EST_K_DEFAULT,
        latency: float = 0.0, predict: bool = True, barriers: BarrierSet | None = None,
        core: str | None = None, backup: bool = True) -> SimResult:
    """Fly ``scn`` in-process; the truth rows come back as columns (and to ``truth_path``).

    ``latency`` (s, whole physics steps): each command acts that long after the tick it answers, as in
    real time; with ``predict`` the estimate is predicted to then (the companion's timing model),
    without it the command is certified on the tick's estimate as if it acted at the tick.  ``barriers``: fly
    with this barrier set (e.g. one whose parameters were changed) instead of the scenario's.  ``core``: the safety
    filter's implementation, "python" (the reference), "native" (compiled) or "auto" (None: the process's default,
    :func:`companion.law.native.default_core`).  ``backup``: with the backup check (companion/law/backup.py), as
    the companion flies; without it, the paper's two QPs alone."""
    profile = profile or load_profile(scn.profile)
    noise = scn.noise if noise is None else noise
    seed = scn.seed if seed is None else seed
    if estimator == "auto":
        estimator = "kalman" if noise > 0 else "truth"
    if estimator not in ("kalman", "truth", "raw"):
        raise ValueError(f"estimator must be kalman, truth or raw, got {estimator!r}")
    duration = scn.duration if duration is None else duration
    certify = select_core(core)
    v = make_vehicle(scn, profile, noise=noise, seed=seed)
    model = Model.from_profile(profile)
    barriers = barriers if barriers is not None else BarrierSet(profile, scn.barriers)
    check_events(scn, profile)
    kf = StateEstimator(profile, noise_scale=noise, core=core) if estimator == "kalman" else None
    events = list(scn.events)
    res = SimResult(scn.name, filtered, noise, estimator, duration)
    cols = {k: [] for k in HEADER.split(",")}
    log = TruthLog(str(truth_path)) if truth_path else None
    n_ticks = int(round(duration * v.rate_hz))
    lat_steps = int(round(latency * v.physics_hz))
    if not 0 <= lat_steps < v.steps_per_tick:
        raise ValueError(f"latency must be within 0 .. one telemetry period, got {latency}")
    t_lat = lat_steps / v.physics_hz
    err_n = 0
    try:
        for k in range(n_ticks + 1):
            t = v.t
            while events and events[0].t <= t:
                for name, val in events.pop(0).set.items():
                    why = barriers.set_param(name, val)
                    if why:
                        raise ValueError(f"scenario event at t={t}: {why}")
            truth = _truth_state(v)
            # Truth row of this tick: state now, actuators over the last step, last command.
            F_app, tau_app = v.applied
            row = (t, *v.state, F_app, *tau_app, *v.last_command())
            for name, val in zip(cols, row):
                cols[name].append(float(val))
            if log:
                log.write(t, v.state, F_app, tau_app, v.last_command())
            if k == n_ticks:
                break
            m = v.sensors.measure(v.state)
            raw = _measured_state(t, m)
            if estimator == "truth":
                est = truth
            elif estimator == "raw":
                est = raw
            else:
                kf.update_position(t, m.position, m.velocity)
                kf.update_attitude(t, m.euler, m.rates)
                est = kf.state_at(t + t_lat) if predict else kf.state()
            if estimator != "truth":
                for ch, e in _sq_errors(est, truth).items():
                    res.est_sq_err[ch] = res.est_sq_err.get(ch, 0.0) + e
                for ch, e in _sq_errors(raw, truth).items():
                    res.raw_sq_err[ch] = res.raw_sq_err.get(ch, 0.0) + e
                err_n += 1
            r_d, v_d, a_d = scn.reference.derivatives(t)
            cmd = nominal_command(est, r_d, v_d, a_d, scn.reference.yaw_at(t), profile.control, model,
                                  profile.actuator.thrust_max)
            if filtered:
                margins = estimation_margins(*kf.std(), est_k, est.dist_std, kf.omega_std(),
                                             kf.dist_walk()) if kf else {}
                cmd, rec = certify(est, cmd, barriers, profile, model, margins=margins, hold=1.0 / v.rate_hz,
                                   backup=backup)
                res.steps += 1
                res.intervened += rec.intervened
                res.infeasible += rec.infeasible
                res.braked += rec.braked
                res.solve_times.append(rec.solve_time)
                if keep_records:
                    res.records.append(rec)
            thrust = profile.thrust_curve.to_normalized(cmd.F, profile.actuator.thrust_max)
            sp = AttitudeTarget.rates_thrust(cmd.p, cmd.q, cmd.r, thrust, time_boot_ms=v.time_ms)
            for _ in range(lat_steps):                 # the command in flight: the old one acts meanwhile
                v.advance_step()
            v.autopilot.accept_setpoint(sp, v.t)
            if kf:
                kf.command_sent(profile.thrust_curve.to_newtons(thrust, profile.actuator.thrust_max),
                                (cmd.p, cmd.q, cmd.r), t + t_lat)
            v.advance_tick()                           # (to the tick's end, from wherever it is)
            if progress and k % 250 == 0:
                progress(k / n_ticks)
    except FloatingPointError as e:
        res.diverged = str(e)
    finally:
        if log:
            log.close()
    res.columns = cols
    if err_n:
        res.est_sq_err = {ch: math.sqrt(v_ / err_n) for ch, v_ in res.est_sq_err.items()}
        res.raw_sq_err = {ch: math.sqrt(v_ / err_n) for ch, v_ in res.raw_sq_err.items()}
    return res


def summarize(scn: Scenario, profile: Profile, res: SimResult) -> dict:
    """The figures issue 3 asks for, computed on the truth columns."""
    figs = barrier_figures(scn, profile, res.columns)
    errs = tracking_errors_inside(scn, profile, res.columns)
    st = sorted(res.solve_times)
    return {
        "scenario": scn.name, "filtered": res.filtered, "noise": res.noise, "estimator": res.estimator,
        "duration_s": res.duration, "diverged": res.diverged,
        "barriers": [asdict(f) for f in figs],
        "tracking_rms_inside_m": rms(errs), "tracking_max_inside_m": max(errs) if errs else math.nan,
        "tracking_rows": len(errs),
        "steps": res.steps, "intervened_share": res.intervened / res.steps if res.steps else 0.0,
        "infeasible_steps": res.infeasible,
        "backup_brakes": res.braked,
        "solve_time_median_us": statistics.median(st) * 1e6 if st else math.nan,
        "solve_time_p99_us": st[int(0.99 * (len(st) - 1))] * 1e6 if st else math.nan,
        "estimate_rms": res.est_sq_err, "raw_noise_rms": res.raw_sq_err,
    }


def format_summary(s: dict) -> str:
    lines = [f"## {s['scenario']} ({'filtered' if s['filtered'] else 'NO FILTER'}, noise x{s['noise']:g}, "
             f"estimator {s['estimator']}, {s['duration_s']:g} s)"]
    if s["diverged"]:
        lines.append(f"DIVERGED: {s['diverged']}")
    lines.append("| barrier | started inside | entry time (s) | excess (Euclidean) after entry | time outside (s) "
                 "| unavoidable | min h after entry |")
    lines.append("| --- | --- | --- | --- | --- | --- | --- |")
    for b in s["barriers"]:
        entry = ", ".join(f"{x:.2f}" for x in b["entry_times"]) or "-"
        lines.append(f"| {b['kind']} | {'yes' if b['started_inside'] else 'no'} | {entry} | "
                     f"{b['excess']:+.4f} | {b['time_outside']:.2f} | {b['unavoidable']:.4f} | {b['min_h']:+.4f} |")
    lines.append(f"tracking RMS where the reference is well inside: {s['tracking_rms_inside_m'] * 100:.2f} cm "
                 f"(max {s['tracking_max_inside_m'] * 100:.2f} cm over {s['tracking_rows']} rows)")
    if s["filtered"]:
        lines.append(f"intervened on {s['intervened_share'] * 100:.1f} % of {s['steps']} steps; "
                     f"infeasible steps: {s['infeasible_steps']}; backup brakes: {s['backup_brakes']}; "
                     f"filter step median {s['solve_time_median_us']:.0f} µs, p99 {s['solve_time_p99_us']:.0f} µs")
    if s["estimate_rms"]:
        lines.append("estimate RMS vs raw noise: " + ", ".join(
            f"{ch} {s['estimate_rms'][ch]:.4f} / {s['raw_noise_rms'][ch]:.4f}" for ch in _EST_CHANNELS))
    return "\n".join(lines)


def write_outputs(out: Path, scn: Scenario, profile: Profile, res: SimResult) -> dict:
    s = summarize(scn, profile, res)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(s, indent=2, default=float) + "\n")
    (out / "summary.md").write_text(format_summary(s) + "\n")
    return s
