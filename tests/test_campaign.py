"""safety-companion campaign: seeded draws, a real Dask LocalCluster (worker processes), one row
per flight exactly once — also when a worker is killed mid-run — judged on the truth."""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import psutil
import pytest

from companion.tools import campaign, sim
from companion.tools.campaign import MEASURED, Job, finish_row, read_table
from companion.tools.envelope import KINDS, draw, load_envelope
from mavlink_msgs.profile import load_profile
from mavlink_msgs.scenario import load_scenario, parse_scenario, scenario_to_toml

PY = sys.executable
DURATION = "2"          # s per flight in these tests: short, still long enough to leave a set


def run_cli(*args, timeout=240, **kw):
    return subprocess.run([PY, "-m", "companion", "campaign", *args], capture_output=True, text=True,
                          timeout=timeout, stdin=subprocess.DEVNULL, **kw)


def comparable(rows, skip=MEASURED):
    """Rows without the machine's measurements, and without empty cells (a table of fewer flights has
    fewer parameter columns)."""
    return [{k: v for k, v in r.items() if k not in skip and v is not None and not (isinstance(v, float) and math.isnan(v))}
            for r in rows]


def same_rows(a, b, skip=MEASURED) -> bool:
    def eq(x, y):
        return x == y or (isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y))
    return len(a) == len(b) and all(ra.keys() == rb.keys() and all(eq(ra[k], rb[k]) for k in ra)
                                    for ra, rb in zip(comparable(a, skip), comparable(b, skip)))


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    out = tmp_path_factory.mktemp("campaign") / "c"
    p = run_cli("--n", "20", "--seed", "3", "--out", str(out), "--workers", "2", "--duration", DURATION)
    assert p.returncode == 0, p.stderr
    return out, p


def test_draws_are_replayable_scenarios_covering_the_envelope():
    env = load_envelope()
    seen, starts, profiles = set(), set(), set()
    for i in range(300):
        scn, params = draw(env, 11, i)
        back = parse_scenario(tomllib.loads(scenario_to_toml(scn)), scn.path)
        assert back == scn
        seen |= {b.kind for b in scn.barriers}
        starts.add(params["start"])
        profiles.add(params["profile"])
        for b in scn.barriers:
            if b.kind in ("altitude_position", "altitude_combined"):
                assert b.center[0] + b.limit[0] <= -1.0 + 1e-12, "an altitude set reaching the ground"
    assert seen == set(KINDS)
    assert starts == {"inside", "outside", "boundary"}
    assert profiles == {"paper", "px4-sih-quadx", "arducopter-sitl"}
    assert draw(env, 11, 5) == draw(env, 11, 5) and draw(env, 11, 5)[0] != draw(env, 12, 5)[0]


def test_a_start_on_the_boundary_moves_outward():
    env = load_envelope()
    for i in range(400):
        scn, p = draw(env, 2, i)
        if p.get("start") != "boundary":
            continue
        b = next(b for b in scn.barriers if b.kind == p["start_barrier"])
        if b.kind == "lateral_position":
            off = scn.initial.position[0] - b.center[0]
            assert math.isclose(abs(off), b.limit[0]) and off * scn.initial.velocity[0] > 0
        else:
            assert math.isclose(scn.initial.position[2], b.center[0] - b.limit[0]) and scn.initial.velocity[2] < 0


DEFAULT_ENVELOPE = Path(__file__).parents[1] / "mavlink_msgs" / "envelopes" / "default.toml"


@pytest.mark.parametrize("old, new, key", [
    ("lateral_position = { uniform = [0.5, 4.0] }", "lateral_position = { uniform = [4.0, 0.5] }",
     "limits.lateral_position"),
    ("lateral_position = { uniform = [0.5, 4.0] }", "lateral_position = { normal = [2.0, 1.0] }",
     "limits.lateral_position"),
    ("r = { choice = [2, 4, 6, 8] }", "r = { choice = [4, 5] }", "shape.r"),
    ("gust_tau = { uniform = [0.5, 3.0] }", "gust_tau = { uniform = [0.5, 3.0] }\nspeed = 3", "[wind]"),
    ("inside = 0.8", "inside = 0.7", "initial.inside + outside + boundary"),
    ('profile = { choice = ["paper", "px4-sih-quadx", "arducopter-sitl"] }', 'profile = "iris"', "profile"),
])
def test_a_bad_envelope_is_one_line_naming_the_file_and_key(tmp_path, old, new, key):
    text = DEFAULT_ENVELOPE.read_text()
    assert old in text
    path = tmp_path / "bad.toml"
    path.write_text(text.replace(old, new, 1))
    p = run_cli(str(path), "--n", "1", "--out", str(tmp_path / "out"), timeout=60)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr
    assert str(path) in lines[0] and key in lines[0], lines[0]
    assert not (tmp_path / "out" / "flights.parquet").exists()


def test_twenty_flights_on_a_local_cluster_each_row_once_judged_and_replayable(flown):
    out, p = flown
    rows = read_table(out / "flights.parquet")
    assert [r["flight"] for r in rows] == list(range(20))
    assert len({r["worker"].rsplit(":", 1)[1] for r in rows}) == 2, "both worker processes flew"
    assert all(r["worker"].rsplit(":", 1)[1] != str(os.getpid()) for r in rows)
    assert all(r["verdict"] in ("pass", "fail", "error") for r in rows)
    assert all(r["error"] == "" for r in rows), [r["error"] for r in rows if r["error"]]
    # Progress off a TTY: whole lines, no carriage-return frames.
    assert "\r" not in p.stderr and "campaign: 20/20 flights" in p.stderr
    # Every failed flight (and the worst) is written out and replays exactly with `sim`.
    failed = [r for r in rows if r["verdict"] == "fail"]
    for r in failed:
        assert (out / "scenarios" / f"flight-{r['flight']:05d}.toml").read_text() == r["scenario_toml"]
    r = (failed or rows)[0]
    scn = load_scenario(str(out / "scenarios" / f"flight-{r['flight']:05d}.toml"))
    prof = load_profile(scn.profile)
    s = sim.summarize(scn, prof, sim.run(scn, profile=prof))
    for b in s["barriers"]:
        assert b["excess"] == r[f"excess_{b['kind']}"]
    # The summary and the figures.
    md = (out / "summary.md").read_text()
    assert f"of 20 flights held every barrier" in md and "safety-companion sim --scenario" in md
    for png in ("excess-by-kind.png", "excess-vs-parameters.png"):
        assert (out / png).stat().st_size > 20_000


def test_the_same_seed_gives_the_same_table(flown, tmp_path):
    """Flight i is the draw (seed, i) whatever n and the workers: the first 6 flights again, on 1 worker instead
    of 2, give the same 6 rows."""
    out, _ = flown
    p = run_cli("--n", "6", "--seed", "3", "--out", str(tmp_path / "again"), "--workers", "1",
                "--duration", DURATION, "--quiet")
    assert p.returncode == 0, p.stderr
    first = [r for r in read_table(out / "flights.parquet") if r["flight"] < 6]
    assert len(first) == 6
    assert same_rows(first, read_table(tmp_path / "again" / "flights.parquet"))


def test_a_worker_killed_mid_campaign_still_yields_every_row_exactly_once(flown, tmp_path):
    out = tmp_path / "killed"
    # 10 flights are enough for a kill mid-campaign (it comes after the first row, with 9 to go)
    proc = subprocess.Popen([PY, "-m", "companion", "campaign", "--n", "10", "--seed", "3", "--out", str(out),
                             "--workers", "2", "--duration", DURATION], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL)
    try:
        victim = None
        deadline = time.monotonic() + 120
        for line in proc.stderr:            # wait until flights are coming in
            if line.startswith("campaign: ") and "/10 flights" in line and not line.startswith("campaign: 0/"):
                workers = [c for c in psutil.Process(proc.pid).children(recursive=True)
                           if "multiprocessing" in " ".join(c.cmdline()) and "resource_tracker" not in " ".join(c.cmdline())]
                assert workers, "no worker process found"
                victim = workers[0]
                victim.send_signal(signal.SIGKILL)
                break
            assert time.monotonic() < deadline
        rest, _ = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0
    assert victim is not None
    rows = read_table(out / "flights.parquet")
    assert [r["flight"] for r in rows] == list(range(10))
    assert f":{victim.pid}" not in {r["worker"] for r in rows} or len({r["worker"] for r in rows}) >= 3
    assert same_rows(rows, [r for r in read_table(flown[0] / "flights.parquet") if r["flight"] < 10])


def test_resume_skips_the_flights_already_in_the_table(tmp_path):
    out = tmp_path / "r"
    p = run_cli("--n", "4", "--seed", "5", "--out", str(out), "--workers", "1", "--duration", "1")
    assert p.returncode == 0, p.stderr
    first = read_table(out / "flights.parquet")
    p = run_cli("--n", "6", "--seed", "5", "--out", str(out), "--workers", "1", "--duration", "1")
    assert p.returncode == 2 and "--resume" in p.stderr
    p = run_cli("--n", "6", "--seed", "5", "--out", str(out), "--workers", "1", "--duration", "1", "--resume")
    assert p.returncode == 0, p.stderr
    assert "2 flight(s) to fly (4 done already)" in p.stderr
    rows = read_table(out / "flights.parquet")
    assert [r["flight"] for r in rows] == list(range(6))
    assert same_rows(rows[:4], first, skip=())    # untouched, measurements included: not flown again
    p = run_cli("--n", "6", "--seed", "6", "--out", str(out), "--workers", "1", "--duration", "1", "--resume")
    assert p.returncode == 2 and "seed" in p.stderr


def test_a_flight_that_raises_or_times_out_is_a_row_with_its_error():
    env = load_envelope()
    scn, params = draw(env, 1, 0)
    broken = Job(0, 1, "sim", scenario_to_toml(scn).replace("[initial]", "[initial]\nspin = 3"), params, 60.0)
    row = campaign.fly(broken)
    assert row["verdict"] == "error" and "spin" in row["error"]
    slow = Job(1, 1, "sim", scenario_to_toml(scn), params, 0.0)
    row = campaign.fly(slow)
    assert row["verdict"] == "error" and row["error"].startswith("FlightTimeout")


def test_the_verdict_allows_the_unavoidable_overshoot_and_nothing_more():
    base = {"flight": 0, "error": ""}
    assert finish_row({**base, "excess_lateral_position": 0.104, "unavoidable_inside_lateral_position": 0.1})["verdict"] == "pass"
    assert finish_row({**base, "excess_lateral_position": 0.106, "unavoidable_inside_lateral_position": 0.1})["verdict"] == "fail"
    # What a start outside would have overshot before entry is no credit after entry.
    assert finish_row({**base, "excess_lateral_velocity": 0.05, "unavoidable_lateral_velocity": 0.3})["verdict"] == "fail"
    assert finish_row({**base, "excess_tilt": 0.009})["verdict"] == "pass"
    assert finish_row({**base, "excess_tilt": 0.011})["verdict"] == "fail"
    assert finish_row({**base, "excess_tilt": -0.2, "below_ground_s": 0.004})["verdict"] == "fail"
    assert finish_row({**base, "error": "boom"})["verdict"] == "error"


def test_report_redraws_a_campaign_directory(flown):
    out, _ = flown
    for f in ("summary.md", "excess-by-kind.png", "excess-vs-parameters.png"):
        (out / f).unlink()
    p = subprocess.run([PY, "-m", "companion", "report", str(out)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert "of 20 flights held every barrier" in p.stdout
    assert all((out / f).exists() for f in ("summary.md", "excess-by-kind.png", "excess-vs-parameters.png"))


def test_lockstep_flights_run_three_processes_over_udp_per_task(tmp_path):
    out = tmp_path / "ls"
    p = run_cli("--n", "2", "--seed", "3", "--out", str(out), "--workers", "2", "--duration", "2", "--mode",
                "lockstep", timeout=300)
    assert p.returncode == 0, p.stderr
    rows = read_table(out / "flights.parquet")
    assert [r["flight"] for r in rows] == [0, 1]
    assert all(r["error"] == "" for r in rows), [r["error"] for r in rows]
    assert all(r["steps"] > 400 for r in rows)          # the companion's records: ~250 Hz for 2 s
    assert all(any(math.isfinite(v) for k, v in r.items() if k.startswith("excess_") and v is not None) for r in rows)


@pytest.mark.slow     # 10 s of a scheduler and workers of its own; the default run flies the local cluster
def test_the_same_campaign_runs_on_an_existing_dask_cluster(tmp_path, flown):
    """--scheduler: a real `dask scheduler` and `dask worker` over loopback TCP, as on a user's cluster."""
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    dask = str(Path(PY).parent / "dask")
    addr = f"tcp://127.0.0.1:{port}"
    procs = [subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL)]
    try:
        procs.append(subprocess.Popen([dask, "worker", addr, "--nworkers", "1", "--nthreads", "1", "--no-dashboard"],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL))
        out = tmp_path / "cluster"
        p = run_cli("--n", "4", "--seed", "3", "--out", str(out), "--scheduler", addr, "--duration", DURATION)
        assert p.returncode == 0, p.stderr
        assert f"campaign: on {addr}" in p.stderr
        rows = read_table(out / "flights.parquet")
        assert same_rows(rows, read_table(flown[0] / "flights.parquet")[:4])
        # Real-time flights want a worker that owns a machine: refused, saying how to start one.
        p = run_cli("--n", "1", "--out", str(tmp_path / "rt"), "--scheduler", addr, "--mode", "realtime")
        assert p.returncode == 2 and "--resources flight_machine=1" in p.stderr
    finally:
        for pr in reversed(procs):
            pr.terminate()
        for pr in procs:
            try:
                pr.wait(timeout=10)
            except subprocess.TimeoutExpired:
                pr.kill()
