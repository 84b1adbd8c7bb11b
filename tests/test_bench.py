"""Smoke test of ``safety-companion bench``: it runs briefly and its output is well-formed.

No timing assertions (issue 6): the figures depend on the machine and its load."""
import json
import math
import subprocess
import sys

import pytest


def _bench(tmp_path, parts: str):
    out = tmp_path / "bench.json"
    p = subprocess.run([sys.executable, "-m", "companion", "bench", "--steps", "100", "--seconds", "0.4",
                        "--rates", "250", "--physics-seconds", "0.2", "--parts", parts,
                        "--json", str(out)], capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stderr
    return p, json.loads(out.read_text())


@pytest.mark.slow      # 11 s of relay processes; the default run benches every other part
def test_bench_latency_part_writes_well_formed_json(tmp_path):
    p, data = _bench(tmp_path, "latency")
    assert "2. latency added" in p.stdout
    relays = {(r["relay"], r["rate_hz"]) for r in data["latency"]}
    assert relays == {(k, r) for k in ("raw", "pymavlink", "companion") for r in (250.0, 1000.0)}
    for r in data["latency"]:
        assert r["sent"] > 0 and r["answered"] + r["superseded"] + r["lost"] == r["sent"]
        assert r["answered"] == 0 or math.isfinite(r["p50_us"])
    h = data["latency_out_of_phase"]          # a commander half a tick after the telemetry: answered, nothing lost
    assert h["phase"] == 0.5 and h["answered"] > 0 and h["answered"] + h["superseded"] + h["lost"] == h["sent"]
    for r in data["latency"]:                 # the vehicle's telemetry reached the commander through every relay
        assert r["passthrough"]["n"] > 0 and 0 < r["passthrough"]["p50_us"] <= r["passthrough"]["p99_us"]


def test_bench_runs_briefly_and_writes_well_formed_json(tmp_path):
    p, data = _bench(tmp_path, "stages,sweep,physics,osqp")
    for heading in ("1. one control step", "3. highest command rate", "4. plant physics", "5. the flight's QPs"):
        assert heading in p.stdout
    assert data["machine"]["cpus"] >= 1 and len(data["load_before"]) == 3 and len(data["load_after"]) == 3
    from companion.law import native
    cores = ("python", "native") if native.available() else ("python",)
    assert "both cores side by side" in p.stdout or not native.available()
    for stage in ("decode", "encode", "core_tick", "core_nominal") + tuple(
            f"{k}_{c}" for c in cores for k in ("kalman", "certify", "total", "compute")):
        s = data["stages"][stage]
        assert s["n"] > 0 and 0 < s["median_us"] <= s["p99_us"] <= s["max_us"]
    for r in data["sweep"]["runs"]:
        assert r["sent"] > 0 and r["answered"] + r["superseded"] + r["lost"] == r["sent"]
        assert r["answered"] == 0 or math.isfinite(r["p50_us"])
    assert all(v > 0 for v in data["physics_rtf"].values())
    for name in ("thrust_qp", "torque_qp"):
        ex = data["osqp"][name]["exact"]
        assert ex["max_violation"] < 1e-9       # the exact solver is exact on the flight's own QPs
        assert data["osqp"][name]["osqp_default"]["n"] == data["osqp"][name]["instances"]
