"""``safety-companion campaign``: thousands of randomized flights, judged on the truth.

Each flight is one seeded draw from an envelope (:mod:`.envelope`) that becomes a scenario; the
scenario is flown in ``sim`` (in-process), ``lockstep`` or ``realtime`` (plant, companion and pilot
as three processes over loopback UDP, :func:`.demo.fly_experiment`) and judged on the plant's truth
by the one judge every tool shares (:func:`.metrics.barrier_figures`: Euclidean distance outside
each set after entry, design.md §9).

The engine is Dask distributed: one flight = one task.  By default an embedded LocalCluster sized
to the machine; ``--scheduler tcp://host:8786`` runs the same tasks on an existing cluster.  Results
stream back with ``as_completed``; the table (``flights.parquet``, one row per flight) is rewritten
atomically as they arrive, so ``--resume`` after a crash or Ctrl-C skips what is done.  A flight
that raises, crashes a process or times out is a row with its error; a task whose worker dies is
rerun by the scheduler, and the table is keyed by flight index, so no row is ever duplicated.
"""
from __future__ import annotations

import json
import math
import os
import socket
import sys
import tempfile
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path

from mavlink_msgs.scenario import parse_scenario, scenario_to_toml

from .envelope import Envelope, draw, load_envelope, parameter_columns

MODES = ("sim", "lockstep", "realtime")
# What "held" means, per barrier kind (its own units): issue 12's 5 mm / 5 mm/s / 10 mrad; the
# combined (z, ż) barrier's state space mixes m and m/s, so 5e-3 of either.
TOLERANCE = {"altitude_position": 5e-3, "lateral_position": 5e-3, "altitude_velocity": 5e-3,
             "lateral_velocity": 5e-3, "altitude_combined": 5e-3, "tilt": 10e-3}
UNITS = {"altitude_position": "m", "lateral_position": "m", "altitude_velocity": "m/s",
         "lateral_velocity": "m/s", "altitude_combined": "m, m/s", "tilt": "rad"}
# Columns that measure the machine, not the flight: equal seeds give equal tables without them.
MEASURED = ("wall_s", "load_1m", "cpu_percent", "worker")
REALTIME_RESOURCE = "flight_machine"   # a worker that owns a whole machine's cores (realtime on a cluster)
TABLE = "flights.parquet"
META = "campaign.json"
FLUSH_PERIOD = 5.0     # s between table rewrites while flights come in


class CampaignError(RuntimeError):
    pass


class FlightTimeout(RuntimeError):
    pass


@dataclass(frozen=True)
class Job:
    """What a worker needs for one flight: everything is in the scenario text."""
    index: int
    campaign_seed: int
    mode: str
    scenario_toml: str
    params: dict
    timeout: float


def make_jobs(env: Envelope, seed: int, indices, mode: str, timeout: float | None,
              duration: float | None = None) -> list[Job]:
    jobs = []
    for i in indices:
        scn, params = draw(env, seed, i)
        if duration is not None:
            from dataclasses import replace
            scn = replace(scn, duration=float(duration))
        t = timeout if timeout else default_timeout(scn.duration, mode)
        jobs.append(Job(i, seed, mode, scenario_to_toml(scn), params, t))
    return jobs


def default_timeout(duration: float, mode: str) -> float:
    """Wall seconds a flight may take before it is a timeout row (generous: a loaded worker is slow)."""
    return 60.0 + duration * (20.0 if mode == "sim" else 6.0)


# --------------------------------------------------------------------------------------------
# One flight (runs on a worker)

def fly(job: Job) -> dict:
    """Fly one job and return its table row; never raises (an error is a row)."""
    import psutil
    row = {"flight": job.index, "campaign_seed": job.campaign_seed, "mode": job.mode,
           "scenario_toml": job.scenario_toml, **parameter_columns(job.params), "error": ""}
    psutil.cpu_percent(None)
    t0 = time.perf_counter()
    try:
        scn = parse_scenario(tomllib.loads(job.scenario_toml), f"flight {job.index}")
        row["scenario_seed"] = scn.seed
        summary, cols = (_fly_sim if job.mode == "sim" else _fly_processes)(scn, job)
        row.update(judge_row(summary, cols))
    except Exception as e:   # noqa: BLE001 — every way a flight can end is a row
        row["error"] = f"{type(e).__name__}: {e}".strip()[:2000]
    row["wall_s"] = time.perf_counter() - t0
    row["load_1m"] = os.getloadavg()[0]
    row["cpu_percent"] = psutil.cpu_percent(None)
    row["worker"] = f"{socket.gethostname()}:{os.getpid()}"
    return finish_row(row)


def _fly_sim(scn, job: Job):
    from mavlink_msgs.profile import load_profile

    from . import sim
    deadline = time.monotonic() + job.timeout

    def watchdog(_frac):
        if time.monotonic() > deadline:
            raise FlightTimeout(f"sim flight over its {job.timeout:.0f} s wall budget")

    profile = load_profile(scn.profile)
    res = sim.run(scn, profile=profile, progress=watchdog)
    if res.diverged:
        raise FloatingPointError(f"diverged: {res.diverged}")
    return sim.summarize(scn, profile, res), res.columns


def _fly_processes(scn, job: Job):
    from . import demo, report
    from .metrics import read_truth
    with tempfile.TemporaryDirectory(prefix=f"qs-flight-{job.index}-") as tmp:
        path = Path(tmp) / "scenario.toml"
        path.write_text(job.scenario_toml)
        run = demo.fly_experiment(str(path), Path(tmp) / "run", noise=scn.noise > 0,
                                  realtime=job.mode == "realtime", timeout=job.timeout)
        s = report.summarize_run(run)
        cols = read_truth(run / "truth.csv")
        s.update(_record_counts(report.read_records(run / "records.csv")))
    return s, cols


def _record_counts(rec: dict) -> dict:
    """Steps, infeasible steps, interventions and failsafe holds from the companion's records."""
    n = len(rec.get("t", []))
    infeasible = sum(1 for a, b in zip(rec.get("thrust_status", []), rec.get("torque_status", []))
                     if a != "optimal" or b != "optimal")
    holds, prev = 0, ""
    for h in rec.get("hold", []):
        holds += bool(h) and h != prev
        prev = h
    return {"steps": n, "infeasible_steps": infeasible, "holds": holds,
            "backup_brakes": sum(int(x) for x in rec.get("braked", [])),
            "intervened_share": sum(int(x) for x in rec.get("intervened", [])) / n if n else math.nan}


def judge_row(summary: dict, cols: dict) -> dict:
    """The flight's figures as table columns: per barrier kind, then the flight as a whole."""
    row = {}
    for b in summary["barriers"]:
        k = b["kind"]
        excess = b["excess"]
        row[f"excess_{k}"] = float(excess)
        row[f"unavoidable_{k}"] = float(b.get("unavoidable", 0.0))
        row[f"unavoidable_inside_{k}"] = float(b.get("unavoidable_inside", 0.0))
        row[f"min_h_{k}"] = float(b["min_h"])
        row[f"time_outside_{k}"] = float(b.get("time_outside", math.nan))
        row[f"started_inside_{k}"] = bool(b["started_inside"])
        row[f"entry_{k}"] = float(b["entry_times"][0]) if b["entry_times"] else (0.0 if b["started_inside"] else math.nan)
    z = cols.get("z", [])
    dt = (cols["t"][1] - cols["t"][0]) if len(cols.get("t", [])) > 1 else 0.0
    row["below_ground_s"] = sum(1 for v in z if v > 0.0) * dt     # NED: the ground plane is z = 0
    row["steps"] = int(summary.get("steps", 0))
    row["infeasible_steps"] = int(summary.get("infeasible_steps", 0))
    row["backup_brakes"] = int(summary.get("backup_brakes", 0))
    row["intervened_share"] = float(summary.get("intervened_share", math.nan))
    row["holds"] = int(summary.get("holds", 0))
    row["tracking_rms_m"] = float(summary.get("tracking_rms_inside_m", math.nan))
    return row


def finish_row(row: dict) -> dict:
    """Verdict and worst barrier: each barrier's excess beyond its unavoidable overshoot (from a start inside,
    on the boundary moving outward: the judge's ``unavoidable_inside``), over its tolerance."""
    worst, worst_kind = -math.inf, ""
    for k, tol in TOLERANCE.items():
        e = row.get(f"excess_{k}")
        if e is None or e != e:
            continue
        ratio = (e - row.get(f"unavoidable_inside_{k}", 0.0)) / tol
        if ratio > worst:
            worst, worst_kind = ratio, k
    row["worst_ratio"] = worst if worst_kind else math.nan
    row["worst_kind"] = worst_kind
    if row.get("error"):
        row["verdict"] = "error"
    elif worst > 1.0 or row.get("below_ground_s", 0.0) > 0:
        row["verdict"] = "fail"
    else:
        row["verdict"] = "pass"
    return row


def error_row(job: Job, e: BaseException) -> dict:
    """The row of a flight whose task itself failed (its worker died too often, ...)."""
    row = {"flight": job.index, "campaign_seed": job.campaign_seed, "mode": job.mode,
           "scenario_toml": job.scenario_toml, **parameter_columns(job.params),
           "error": f"{type(e).__name__}: {e}".strip()[:2000]}
    return finish_row(row)


# --------------------------------------------------------------------------------------------
# The table

def read_table(path: Path) -> list[dict]:
    import pyarrow.parquet as pq
    return pq.read_table(path).to_pylist()


def write_table(path: Path, rows: list[dict]) -> None:
    """All rows, sorted by flight, written atomically (a crash mid-write leaves the old table)."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    rows = sorted(rows, key=lambda r: r["flight"])
    names: list[str] = []
    for r in rows:
        names += [k for k in r if k not in names]
    cols = {}
    for k in names:
        vals = [r.get(k) for r in rows]
        kinds = {type(v) for v in vals if v is not None}
        if kinds <= {float, int} and float in kinds:
            vals = [math.nan if v is None else float(v) for v in vals]
        cols[k] = vals
    table = pa.table(cols)
    tmp = path.with_suffix(".tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, path)


# --------------------------------------------------------------------------------------------
# The engine

def make_client(scheduler: str | None, workers: int | None, mode: str, quiet: bool):
    """A Dask client: on ``scheduler`` if given, else on an embedded LocalCluster (worker processes)."""
    import logging

    from dask.distributed import Client, LocalCluster
    if scheduler:
        client = Client(scheduler, timeout="20s")
        if mode == "realtime":
            have = [w for w in client.scheduler_info()["workers"].values()
                    if w.get("resources", {}).get(REALTIME_RESOURCE, 0) >= 1]
            if not have:
                client.close()
                raise CampaignError(f"realtime flights need workers that own a whole machine: start them with "
                                    f"`dask worker {scheduler} --nworkers 1 --resources {REALTIME_RESOURCE}=1`, "
                                    f"one per machine")
        return client, None
    n = workers or os.cpu_count() or 1
    if mode == "realtime" and n != 1:
        # Its three processes must not share cores with another flight (real time is judged on time).
        if not quiet and workers:
            print(f"campaign: realtime flights run one at a time on this machine (--workers {workers} -> 1)",
                  file=sys.stderr)
        n = 1
    # ":0": its HTTP server on a free port (a second campaign on the machine must not warn about 8787).
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
                           silence_logs=logging.CRITICAL)
    return Client(cluster), cluster


def campaign_meta(env: Envelope, n: int, seed: int, mode: str, duration: float | None) -> dict:
    return {"envelope": env.name, "envelope_path": env.path, "envelope_text": env.text, "n": n, "seed": seed,
            "mode": mode, "duration": duration if duration is not None else env.duration}


def run_campaign(envelope: str, n: int, seed: int, out: Path, *, mode: str = "sim", scheduler: str | None = None,
                 workers: int | None = None, resume: bool = False, duration: float | None = None,
                 timeout: float | None = None, quiet: bool = False) -> dict:
    """Fly flights 0..n−1 of the campaign (``envelope``, ``seed``) into ``out``; the summary."""
    from . import campaign_report
    from .progress import Progress
    if mode not in MODES:
        raise CampaignError(f"--mode must be one of {', '.join(MODES)}, got {mode!r}")
    if n < 1:
        raise CampaignError(f"--n must be >= 1, got {n}")
    env = load_envelope(envelope)
    out.mkdir(parents=True, exist_ok=True)
    meta = campaign_meta(env, n, seed, mode, duration)
    table, meta_path = out / TABLE, out / META
    done: dict[int, dict] = {}
    if table.exists():
        if not resume:
            raise CampaignError(f"{out} already holds a campaign ({TABLE}); --resume continues it, "
                                f"or choose another --out")
        old = json.loads(meta_path.read_text()) if meta_path.exists() else {}
        for k in ("envelope", "envelope_text", "seed", "mode", "duration"):
            if old.get(k) != meta[k]:
                raise CampaignError(f"--resume: {out} was flown with {k} = {old.get(k)!r}, not {meta[k]!r}")
        done = {r["flight"]: r for r in read_table(table)}
        meta["n"] = max(n, old.get("n", n))
    meta_path.write_text(json.dumps(meta, indent=2) + "\n")
    todo = [i for i in range(n) if i not in done]
    if not quiet:
        print(f"campaign: {len(todo)} flight(s) to fly ({len(done)} done already) from envelope {env.name!r}, "
              f"seed {seed}, mode {mode}, into {out}/", file=sys.stderr, flush=True)
    if todo:
        jobs = make_jobs(env, seed, todo, mode, timeout, duration)
        client, cluster = make_client(scheduler, workers, mode, quiet)
        progress = None
        try:
            from dask.distributed import as_completed
            nw = len(client.scheduler_info()["workers"])
            if not quiet:
                where = scheduler or f"a local cluster of {nw} worker process(es)"
                print(f"campaign: on {where}", file=sys.stderr, flush=True)
                progress = Progress(len(todo), "campaign", "flights")
            extra = {"resources": {REALTIME_RESOURCE: 1}} if (scheduler and mode == "realtime") else {}
            keys = [f"flight-{seed}-{j.index}-{mode}" for j in jobs]
            by_key = dict(zip(keys, jobs))
            futures = client.map(fly, jobs, key=keys, pure=False, retries=1, **extra)
            last_flush, finished, failed = time.monotonic(), 0, 0
            for fut in as_completed(futures):
                job = by_key[fut.key]
                try:
                    row = fut.result()
                except Exception as e:   # noqa: BLE001 — e.g. KilledWorker: the flight keeps a row
                    row = error_row(job, e)
                done[row["flight"]] = row
                finished += 1
                failed += row["verdict"] != "pass"
                fut.release()
                if progress:
                    progress.update(finished, f"{failed} not passed")
                if time.monotonic() - last_flush > FLUSH_PERIOD:
                    write_table(table, list(done.values()))
                    last_flush = time.monotonic()
        finally:
            if progress:
                progress.close()
            if done:
                write_table(table, list(done.values()))
            client.close()
            if cluster is not None:
                cluster.close()
    rows = [r for i, r in sorted(done.items()) if i < meta["n"]]
    summary = campaign_report.write_report(out, rows, meta)
    return summary
