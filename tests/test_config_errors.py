"""Trust (issue 13): every config, profile, scenario and envelope error names the file and the key; ``run``
refuses to start with no barrier enabled unless ``--no-barriers``; Ctrl-C is one line and exit 130, never a
traceback, for ``safety-companion`` and ``quad-plant`` -- while running and while still importing."""
from __future__ import annotations

import re
import signal
import subprocess
import sys
from importlib import resources

import pytest
from procs import REPO, Proc, free_udp_port

from companion import cli
from companion.runtime.process import load_config
from companion.tools.envelope import load_envelope
from mavlink_msgs.profile import ProfileError, load_profile
from mavlink_msgs.scenario import load_scenario

PAPER = resources.files("mavlink_msgs").joinpath("profiles/paper.toml").read_text()
ENVELOPE = resources.files("mavlink_msgs").joinpath("envelopes/default.toml").read_text()
SCENARIO = '''
name = "t"
description = "config errors"
profile = "paper"
duration = 2.0
[initial]
position = [0.0, 0.0, -3.0]
velocity = [0.0, 0.0, 0.0]
[reference]
amplitude = [1.0, 1.0, 0.0]
omega = [0.5, 0.5, 0.0]
offset = [0.0, 0.0, -3.0]
[wind]
gust = 0.0
[[barrier]]
kind = "lateral_position"
center = [0.0, 0.0]
limit = [2.0, 2.0]
[[barrier]]
kind = "tilt"
center = [0.0]
limit = [0.5]
[[event]]
t = 1.0
set = { QS_LP_LIM1 = 1.5 }
'''
TILT = '[[barrier]]\nkind = "tilt"\ncenter = [0.0]\nlimit = [0.6]\n'
LATERAL = '[[barrier]]\nkind = "lateral_position"\ncenter = [0.0, 0.0]\nlimit = [2.0, 2.0]\n'


def edit(text: str, old: str, new: str) -> str:
    assert text.count(old) == 1, old
    return text.replace(old, new)


# (what, file name, its text, the key path the message must name right after the file)
CASES = [
    ("config", "cfg.toml", "[companion]\ncmd_timeout = -1\n", "[companion].cmd_timeout: must be > 0, got -1"),
    ("config", "cfg.toml", '[companion]\ntlm_timeout = "fast"\n', "[companion].tlm_timeout"),
    ("config", "cfg.toml", "[companion]\nlockstep_wait = -0.5\n", "[companion].lockstep_wait"),
    ("config", "cfg.toml", "[companion]\ncmd_timout = 1.0\n", "[companion]: unknown key(s) ['cmd_timout']"),
    ("config", "cfg.toml", "[companoin]\ncmd_timeout = 1.0\n", ": unknown key(s) ['companoin']"),
    ("config", "cfg.toml", '[companion]\nallow = ["EVERYTHING"]\n', "[companion].allow"),
    ("config", "cfg.toml", LATERAL + TILT + TILT, "[[barrier]] #3 (tilt): barrier 'tilt' configured twice"),
    ("config", "cfg.toml", edit(TILT, "[0.6]", "[-0.6]"), "[[barrier]] #1 (tilt).limit"),
    ("config", "cfg.toml", LATERAL + "r = 3\n", "[[barrier]] #1 (lateral_position).r"),
    ("config", "cfg.toml", LATERAL + "poles = [4, 4]\n", "[[barrier]] #1 (lateral_position).poles"),
    ("config", "cfg.toml", LATERAL + "limits = [1, 1]\n", "[[barrier]] #1: unknown key(s) ['limits']"),
    ("profile", "prof.toml", edit(PAPER, "mass = 0.45", "mass = -1"), "[frame].mass: must be > 0, got -1"),
    ("profile", "prof.toml", edit(PAPER, "position = 0.02", "position = -0.02"), "[noise].position"),
    ("profile", "prof.toml", edit(PAPER, "kp = [8.0, 8.0, 4.0]", "kp = [8.0, 4.0]"), "[control].kp"),
    ("profile", "prof.toml", edit(PAPER, "thrust_max = 36.0", 'thrust_max = "36"'), "[actuator].thrust_max"),
    ("profile", "prof.toml", edit(PAPER, "gain = 8.0", "gain = 0"), "[attitude_loop].gain"),
    ("profile", "prof.toml", edit(PAPER, "tilt = [10.0, 10.0]", "tilt = [10.0, 500.0]"), "[poles].tilt"),
    ("profile", "prof.toml", edit(PAPER, "kw = 1.00", "kw = 1.00\nkz = 1.0"), "[frame]: unknown key(s) ['kz']"),
    ("scenario", "scn.toml", edit(SCENARIO, "duration = 2.0", "duration = -2.0"), "duration: must be > 0"),
    ("scenario", "scn.toml", edit(SCENARIO, "omega = [0.5, 0.5, 0.0]", "omega = [0.5, 0.5]"), "[reference].omega"),
    ("scenario", "scn.toml", edit(SCENARIO, "offset = [0.0, 0.0, -3.0]", 'offset = [0.0, 0.0, -3.0]\nyaw = "up"'),
     "[reference].yaw"),
    ("scenario", "scn.toml", edit(SCENARIO, "velocity = [0.0, 0.0, 0.0]", "velocity = [0.0, 0.0]"),
     "[initial].velocity"),
    ("scenario", "scn.toml", edit(SCENARIO, "gust = 0.0", "gust = -1.0"), "[wind].gust: must be >= 0"),
    ("scenario", "scn.toml", edit(SCENARIO, "t = 1.0", "t = -1.0"), "[[event]] #1.t: must be >= 0"),
    ("scenario", "scn.toml", edit(SCENARIO, "QS_LP_LIM1 = 1.5", 'QS_LP_LIM1 = "wide"'), "[[event]] #1.set.QS_LP_LIM1"),
    ("scenario", "scn.toml", SCENARIO + TILT, "[[barrier]] #3 (tilt): barrier 'tilt' configured twice"),
    ("scenario", "scn.toml", edit(SCENARIO, "limit = [2.0, 2.0]", "limit = [2.0, 0.001]"),
     "[[barrier]] #1 (lateral_position).limit[1]"),
    ("scenario", "scn.toml", edit(SCENARIO, "duration = 2.0", "duration = 2.0\nseed = -3"), "seed: must be a non-negative"),
    ("scenario", "scn.toml", SCENARIO + "speed = 1\n", "[[event]] #1: unknown key(s) ['speed']"),
    ("envelope", "env.toml", edit(ENVELOPE, "tilt = { uniform = [0.3, 0.8] }", "tilt = { uniform = [0.8, 0.3] }"),
     ": limits.tilt.uniform: low 0.8 > high 0.3"),
]
LOADERS = {"config": load_config, "profile": load_profile, "scenario": load_scenario, "envelope": load_envelope}


@pytest.mark.parametrize("what,name,text,key", CASES, ids=[f"{c[0]}-{c[3][:40]}" for c in CASES])
def test_the_error_names_the_file_then_the_key(tmp_path, what, name, text, key):
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(ProfileError) as e:
        LOADERS[what](str(path))
    msg = str(e.value)
    assert f"{path} {key}" in msg or f"{path}{key}" in msg, msg


@pytest.mark.parametrize("flag,name,text,key", [
    ("--config", "cfg.toml", "[companion]\ncmd_timeout = -1\n", "[companion].cmd_timeout: must be > 0, got -1"),
    ("--config", "cfg.toml", TILT + TILT, "[[barrier]] #2 (tilt): barrier 'tilt' configured twice (first in #1)"),
    ("--scenario", "scn.toml", SCENARIO + TILT, "[[barrier]] #3 (tilt): barrier 'tilt' configured twice"),
    ("--profile", "prof.toml", edit(PAPER, "mass = 0.45", "mass = -1"), "[frame].mass: must be > 0, got -1"),
])
def test_run_says_the_file_and_the_key_and_exits_2(tmp_path, capsys, flag, name, text, key):
    path = tmp_path / name
    path.write_text(text)
    extra = [] if flag == "--scenario" else ["--scenario", "unified"] if flag == "--profile" else []
    assert cli.main(["run", "--gcs", "none", flag, str(path), *extra]) == 2
    err = capsys.readouterr().err
    assert f"safety-companion: {path} {key}" in err, err


def _run(argv: list[str], timeout: float = 30.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "companion", *argv], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout)


def _links() -> list[str]:
    return ["--vehicle", f"udpout:127.0.0.1:{free_udp_port()}", "--commander", f"udpout:127.0.0.1:{free_udp_port()}",
            "--gcs", "none"]


@pytest.mark.parametrize("how", ["empty-config", "no-config", "scenario-without-barriers", "all-disabled"])
def test_run_with_no_barrier_enabled_is_refused(tmp_path, how):
    cfg = tmp_path / "cfg.toml"
    cfg.write_text({"empty-config": "", "all-disabled": TILT + "enabled = false\n"}.get(how, "[companion]\n"))
    args = {"empty-config": ["--config", str(cfg)], "all-disabled": ["--config", str(cfg)],
            "no-config": [], "scenario-without-barriers": ["--scenario", "hover"]}[how]
    p = _run(["run", *_links(), *args])
    assert p.returncode == 2, (p.stdout, p.stderr)
    assert "no barriers enabled" in p.stderr and "--no-barriers" in p.stderr, p.stderr
    if args:
        assert " ".join(args) in p.stderr, p.stderr           # it says what it was given
    assert "guarding" not in p.stdout and "Traceback" not in p.stderr


def test_no_barriers_with_barriers_is_refused(tmp_path):
    p = _run(["run", *_links(), "--scenario", "unified", "--no-barriers"])
    assert p.returncode == 2 and "--no-barriers, but --scenario unified enables barriers" in p.stderr, p.stderr


def test_run_with_no_barriers_starts_and_says_so(tmp_path):
    cfg = tmp_path / "empty.toml"
    cfg.write_text("")
    comp = Proc(tmp_path, "companion", [sys.executable, "-m", "companion", "run", *_links(), "--config", str(cfg),
                                        "--no-barriers"])
    try:
        comp.wait_for(r"barriers: none enabled", 30)
        comp.wait_for(r"refused setpoints", 5)                 # the banner's last line: it is running
        assert comp.alive()
    finally:
        rc = comp.stop(signal.SIGTERM, check=True)
    assert rc == 0, comp.stderr()


def test_sigint_to_a_running_companion_is_130_without_traceback(tmp_path):
    comp = Proc(tmp_path, "companion", [sys.executable, "-m", "companion", "run", *_links(), "--scenario", "unified"])
    try:
        comp.wait_for(r"refused setpoints", 30)
    finally:
        rc = comp.stop(signal.SIGINT, check=True)
    assert rc == 130, comp.stderr()
    assert "Traceback" not in comp.stderr() and "safe sent" in comp.stderr(), comp.stderr()


def test_sigint_to_a_running_plant_is_130_without_traceback(tmp_path):
    plant = Proc(tmp_path, "plant", [sys.executable, "-m", "plant", "--scenario", "hover", "--connect",
                                     f"udpin:127.0.0.1:{free_udp_port()}"])
    try:
        plant.wait_for(r"quad-plant: link ", 30)
    finally:
        rc = plant.stop(signal.SIGINT, check=True)
    assert rc == 130, plant.stderr()
    assert "Traceback" not in plant.stderr() and "quad-plant: stopped" in plant.stderr(), plant.stderr()


# A child that interrupts itself while Python imports MODULE (the SIGINT arrives inside that import, as a
# Ctrl-C during start-up does), then runs the command's real main().
INTERRUPTED_IMPORT = r'''
import os, signal, sys, time
module, entry = sys.argv[1], sys.argv[2]

class Interrupt:
    def find_spec(self, name, path=None, target=None):
        if name == module:
            sys.meta_path.remove(self)
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(30)            # the KeyboardInterrupt is raised here, inside the import
        return None

sys.meta_path.insert(0, Interrupt())
sys.argv = [entry, *sys.argv[3:]]
if entry == "safety-companion":
    from companion.cli import main
else:
    from plant.cli import main
sys.exit(main())
'''


@pytest.mark.parametrize("module,entry,args", [
    ("mavlink_msgs.profile", "safety-companion", ["run", "--no-barriers"]),         # the CLI module's own imports
    ("companion.runtime.process", "safety-companion", ["run", "--no-barriers"]),    # run's lazy imports in main()
    ("companion.tools.sim", "safety-companion", ["sim", "--scenario", "hover", "--out", "{tmp}"]),
    ("companion.tools.pilot", "safety-companion", ["fly", "--scenario", "hover", "--connect", "udpin:127.0.0.1:0"]),
    ("plant.node", "quad-plant", ["--scenario", "hover", "--connect", "udpin:127.0.0.1:0"]),
    ("plant.bench", "quad-plant", ["bench"]),
], ids=lambda v: v if isinstance(v, str) else None)
def test_ctrl_c_during_start_up_is_one_line_and_130(tmp_path, module, entry, args):
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    if entry == "safety-companion" and args[0] == "run":
        args += _links()
    p = subprocess.run([sys.executable, "-c", INTERRUPTED_IMPORT, module, entry, *args], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 130, (p.returncode, p.stderr)
    assert "Traceback" not in p.stderr, p.stderr
    assert re.fullmatch(rf"\n?{re.escape(entry)}: interrupted\n", p.stderr), p.stderr
