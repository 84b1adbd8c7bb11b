"""`quad-plant bench` runs end to end and writes its figures as JSON (no timing assertions)."""
import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_bench_prints_and_writes_json(tmp_path):
    out = tmp_path / "bench.json"
    r = subprocess.run([sys.executable, "-m", "plant", "bench", "--seconds", "0.5", "--ticks", "200",
                        "--json", str(out)], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "physics at 1 kHz" in r.stdout and "lockstep round trip" in r.stdout
    data = json.loads(out.read_text())
    assert data["machine"]["cpus"] >= 1
    assert set(data["physics_rtf"]) >= {"paper", "px4-sih-quadx"}
    assert all(v > 0 for v in data["physics_rtf"].values())
    assert data["rk4_step_us"]["plain_python"] > 0 and data["rk4_step_us"]["numpy"] > 0
    assert data["lockstep"]["ticks"] >= 150 and data["lockstep"]["ticks_per_s"] > 0
