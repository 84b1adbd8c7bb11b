"""`safety-companion demo` and `report`, end to end: three real processes over loopback UDP.

One short experiment, then its files are checked: the tlog parses with pymavlink's own reader, the
PNGs are real images of the expected size, the summary's numbers match numbers recomputed here
from the truth CSV, and `report` works on a tlog-only copy (as for a SITL flight) and says what it
cannot compute.
"""
import json
from importlib import resources
import math
import shutil
import struct
import subprocess
import sys

import numpy as np
import pytest
from pymavlink import mavutil

from companion.tools.metrics import read_truth

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def png_size(path):
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, f"{path} is not a PNG"
    return struct.unpack(">II", data[16:24])


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    # A 10 s cut of the unified experiment (the scenario file is the built-in one, shortened).
    src = (out / "unified.toml")
    src.write_text(resources.files("mavlink_msgs").joinpath("scenarios").joinpath("unified.toml").read_text()
                   .replace("duration = 30.0", "duration = 10.0"))
    p = subprocess.run([sys.executable, "-m", "companion", "demo", "--scenario", str(src), "--out", str(out)],
                       capture_output=True, text=True, timeout=180)
    assert p.returncode == 0, p.stderr[-2000:]
    return out / "unified", p


def test_demo_writes_every_file(run):
    d, p = run
    for name in ("truth.csv", "flight.tlog", "records.csv", "scenario.toml", "run.json", "summary.md",
                 "summary.json", "states.png", "barriers.png", "path3d.png"):
        assert (d / name).is_file() and (d / name).stat().st_size > 0, name
    assert (d.parent / "summary.md").is_file()
    assert "unified" in p.stdout and "excess (Euclidean)" in p.stdout    # the summary on the terminal too
    assert "[1/1] unified" in p.stderr                                 # progress


def test_demo_tlog_parses_with_pymavlink(run):
    d, _ = run
    m = mavutil.mavlink_connection(str(d / "flight.tlog"), dialect="ardupilotmega")
    counts, last_ts = {}, 0.0
    while True:
        msg = m.recv_match()
        if msg is None:
            break
        counts[msg.get_type()] = counts.get(msg.get_type(), 0) + 1
        assert msg._timestamp >= last_ts - 1.0      # 8-byte big-endian µs stamps, in order
        last_ts = msg._timestamp
    assert counts.get("SET_ATTITUDE_TARGET", 0) > 2000 and counts.get("ATTITUDE", 0) > 2000
    assert counts.get("HEARTBEAT", 0) >= 3 and counts.get("NAMED_VALUE_FLOAT", 0) > 10
    assert abs(last_ts - __import__("time").time()) < 3600     # wall-clock µs since the epoch


def test_demo_figures_are_real_images(run):
    d, _ = run
    assert png_size(d / "states.png") == (1000, 600)
    assert png_size(d / "barriers.png") == (1000, 600)
    assert png_size(d / "path3d.png") == (800, 800)


def test_summary_numbers_match_the_truth_csv(run):
    d, _ = run
    s = json.loads((d / "summary.json").read_text())
    cols = read_truth(d / "truth.csv")
    t0 = s["reference_t0"]
    # Recompute the lateral position excess after entry (it starts inside: all rows count) by brute force on the
    # rows nearest the boundary of x, y ±2, r = 4 (the largest Σ(s/p)^4) and the judge's worst row: the signed
    # distance to 2 × 100,000 boundary points of the graphs y(x), x(y), mirrored into the four quadrants.
    u = np.linspace(0.0, 1.0, 100_000)
    w = (1.0 - u ** 4) ** 0.25
    qx, qy = np.concatenate([2 * u, 2 * w]), np.concatenate([2 * w, 2 * u])
    bx, by = np.concatenate([qx, -qx, qx, -qx]), np.concatenate([qy, qy, -qy, -qy])
    x, y, t = np.array(cols["x"]), np.array(cols["y"]), np.array(cols["t"])
    g = (x / 2) ** 4 + (y / 2) ** 4
    lp = next(b for b in s["barriers"] if b["kind"] == "lateral_position")
    at_worst = int(np.argmin(np.abs(t - lp["worst_t"])))
    rows = set(np.argsort(g)[-100:]) | {at_worst}
    brute = {i: math.copysign(np.hypot(bx - x[i], by - y[i]).min(), g[i] - 1) for i in rows}
    assert lp["started_inside"] and math.isclose(lp["excess"], max(brute.values()), abs_tol=1e-5)
    # worst_t is a row whose distance is the excess (neighbouring rows may tie within the brute force's 1e-5).
    assert math.isclose(lp["worst_t"], t[at_worst], abs_tol=1e-9)
    assert math.isclose(brute[at_worst], lp["excess"], abs_tol=1e-5)
    # Euclidean, never below the per-axis excess it replaced.
    assert lp["excess"] >= max(np.maximum(np.abs(x), np.abs(y)) - 2.0) - 1e-12
    # The ẋ barrier starts outside (ẋ = 1.8 > 1.25): its entry is the first row inside the rectellipse.
    first_in = next(t for t, vx, vy in zip(cols["t"], cols["vx"], cols["vy"])
                    if (vx / 1.25) ** 4 + (vy / 0.9) ** 4 <= 1.0)
    lv = next(b for b in s["barriers"] if b["kind"] == "lateral_velocity")
    assert not lv["started_inside"] and math.isclose(lv["entry_times"][0], first_in - cols["t"][0], abs_tol=1e-9)
    # Intervention share and solve times come from records.csv.
    rec = (d / "records.csv").read_text().splitlines()
    header, rows = rec[0].split(","), [r.split(",") for r in rec[1:]]
    iv = header.index("intervened")
    assert s["steps"] == len(rows)
    assert math.isclose(s["intervened_share"], sum(r[iv] == "1" for r in rows) / len(rows))
    assert s["barriers"] and t0 == 0.0


def test_report_redraws_a_tlog_only_run_and_says_what_it_cannot_compute(run, tmp_path):
    d, _ = run
    sitl = tmp_path / "sitl-like"
    sitl.mkdir()
    for name in ("flight.tlog", "scenario.toml", "run.json"):
        shutil.copy(d / name, sitl / name)
    p = subprocess.run([sys.executable, "-m", "companion", "report", str(sitl)], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "not computed" in p.stdout and "truth" in p.stdout
    assert png_size(sitl / "states.png") == (1000, 600)
    s = json.loads((sitl / "summary.json").read_text())
    assert s["source"] == "telemetry" and s["missing"]
