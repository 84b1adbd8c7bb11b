"""``safety-companion identify`` (companion/tools/identify.py): the fit, the profile it writes, the bound on the
manoeuvre, and real processes over loopback UDP against the bundled plant (lockstep) in both dialects.

The plant flies a known profile; identify starts from a base profile that is wrong where it matters and
must get back to the plant's: the rate-loop gains from the doublets (within 15 %), the thrust at full
throttle and the curve from the parameters the plant publishes (MPC_THR_HOVER; MOT_THST_HOVER,
MOT_THST_EXPO, ATC_INPUT_TC), and the written file must load.
"""
import math
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from companion.tools import identify as ident_mod
from companion.tools import pilot as pilot_mod
from mavlink_msgs.dialect import mavlink, new_encoder
from mavlink_msgs.profile import ThrustCurve, load_profile

REPO = Path(__file__).resolve().parents[1]
PROFILES = REPO / "mavlink_msgs" / "profiles"
# The plant's parameter protocol (plant/params.py: MPC_THR_HOVER, MOT_THST_*, GUID_OPTIONS ...).
PLANT_PARAMS = (REPO / "plant" / "params.py").is_file()


# -- pieces ------------------------------------------------------------------------------------------

def test_first_order_fit_recovers_tau_under_noise():
    rng = random.Random(3)
    tau, dt = 0.05, 0.004
    ts, ys, us = [], [], []
    y = 0.0
    for k in range(225):
        u = 0.3 if k < 75 else -0.3 if k < 150 else 0.0
        ts.append(k * dt)
        us.append(u)
        ys.append(y + rng.gauss(0.0, 0.02))
        y = u + (y - u) * math.exp(-dt / tau)
    got, rms = ident_mod.fit_first_order(ts, ys, us)
    assert got == pytest.approx(tau, rel=0.05)
    assert rms == pytest.approx(0.02, rel=0.2)          # the residual is the noise


def test_thrust_max_from_hover_inverts_the_curve():
    for expo in (0.0, 0.3, 0.65):
        fmax = ident_mod.thrust_max_from_hover(3.0, 9.80665, 0.39, expo)
        assert ThrustCurve("expo", expo).to_newtons(0.39, fmax) == pytest.approx(3.0 * 9.80665)
    assert ident_mod.thrust_max_from_hover(0.45, 9.81, 0.45 * 9.81 / 36.0, 0.0) == pytest.approx(36.0)
    with pytest.raises(ValueError):
        ident_mod.thrust_max_from_hover(1.0, 9.81, 1.2, 0.0)


def test_profile_writer_round_trips_every_builtin(tmp_path):
    for name in ("paper", "arducopter-sitl", "px4-sih-quadx"):
        base = load_profile(name)
        data = ident_mod.profile_data(base, {}, name=f"{name}-copy", source='a "quoted" source')
        path = tmp_path / f"{name}.toml"
        path.write_text(ident_mod.to_toml(data, "header\nlines"))
        back = load_profile(str(path))
        assert back.source == 'a "quoted" source'
        for f in ("frame", "thrust_curve", "rate_gain", "attitude_gain", "noise", "control", "poles"):
            assert getattr(back, f) == getattr(base, f), f
        assert back.actuator.thrust_max == pytest.approx(base.actuator.thrust_max)


def test_derive_from_ardupilot_params():
    base = load_profile("paper")          # ideal actuators, linear curve, 0.45 kg
    d = ident_mod.derive_from_params(base, "ardupilot", {"MOT_THST_HOVER": 0.39, "MOT_THST_EXPO": 0.65,
                                                         "ATC_INPUT_TC": 0.2, "ATC_RAT_RLL_P": 0.135})
    assert d["thrust_max"] == pytest.approx(0.45 * 9.81 / 0.39)           # the autopilot linearises
    assert d["attitude_gain"] == pytest.approx(5.0)
    prof = ident_mod.profile_with(base, d)
    assert prof.thrust_curve == ThrustCurve("linear", 0.0) and prof.hover_thrust == pytest.approx(0.39)
    assert any("MOT_THST_EXPO 0.65" in s for s in d["sources"])
    assert any("ATC_RAT_RLL_P 0.135" in s for s in d["sources"])


# -- the bound, sans-I/O -----------------------------------------------------------------------------

class Vehicle:
    def __init__(self):
        self.enc = new_encoder(1, 1)
        self.parser = mavlink.MAVLink(None)

    def msg(self, m):
        return self.parser.parse_buffer(m.pack(self.enc))[0]

    def heartbeat(self):
        return self.msg(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR,
                                                          mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 1 | 128, 4, 4, 3))

    def tick(self, ms, roll=0.0, vx=0.0):
        return [self.msg(mavlink.MAVLink_attitude_message(ms, roll, 0, 0, 0, 0, 0)),
                self.msg(mavlink.MAVLink_local_position_ned_message(ms, 0, 0, -3.0, vx, 0, 0))]

    def param(self, name, value):
        return self.msg(mavlink.MAVLink_param_value_message(name.encode(), value, mavlink.MAV_PARAM_TYPE_REAL32, 1, 0))

    def ack(self, command):
        return self.msg(mavlink.MAVLink_command_ack_message(command, 0, 0, 0, 245, 190))


def _airborne_ardupilot(v, ident):
    """Drive an Identifier to FLYING against an armed, airborne ArduPilot in GUIDED; (ms, now)."""
    now, ms = 0.0, 0
    sent = []
    for _ in range(200):
        msgs = [v.heartbeat()] + v.tick(ms)
        for m in sent:
            if m.get_type() == "PARAM_REQUEST_READ" and m.param_id == "MOT_THST_HOVER":
                msgs.append(v.param("MOT_THST_HOVER", 0.39))
            if m.get_type() == "PARAM_SET":
                msgs.append(v.param("GUID_OPTIONS", 8.0))
            if m.get_type() == "COMMAND_LONG" and m.command in (176, 400):
                msgs.append(v.ack(m.command))
        for m in msgs:
            ident.handle(m, now)
        sent = ident.poll(now)
        if ident.t0_ms is not None:
            return ms, now
        ms += 10
        now += 0.1
    raise AssertionError(f"not flying: {ident.phase} {ident.pop_notes()}")


@pytest.mark.parametrize("bad", [{"roll": math.radians(16)}, {"vx": 1.2}])
def test_manoeuvre_aborts_and_levels_beyond_its_bounds(bad):
    v = Vehicle()
    ident = ident_mod.Identifier(load_profile("arducopter-sitl"), now=0.0)
    ms, now = _airborne_ardupilot(v, ident)
    assert ident.ap_params == {"MOT_THST_HOVER": 0.39}       # the others were asked and never answered
    while ident.stage in ("wait", "settle"):
        ms += 10
        now += 0.01
        for m in v.tick(ms):
            ident.handle(m, now)
        ident.poll(now)
    assert ident.stage == "hover"
    for m in v.tick(ms + 10, **bad):
        ident.handle(m, now)
    out = ident.poll(now + 0.01)
    assert ident.stage == "abort" and ident.aborted and ("tilt" in ident.aborted or "speed" in ident.aborted)
    sp = [m for m in out if m.get_type() == "SET_ATTITUDE_TARGET"][0]
    if "roll" in bad:
        assert sp.body_roll_rate < 0                            # levelling: rolling back
    ms += 10
    for _ in range(200):                                        # LEVEL_S of holding, then a failure
        ms += 10
        now += 0.01
        for m in v.tick(ms):
            ident.handle(m, now)
        ident.poll(now)
        if ident.finished:
            break
    assert ident.phase == pilot_mod.FAILED and ident.result is None and "aborted" in ident.failed


# -- real processes over loopback --------------------------------------------------------------------

def run_identify(tmp_path: Path, plant_args: list[str], base: Path | str, timeout: float = 40.0):
    """Lockstep plant + identify; (rc, identify stderr, the written profile path)."""
    out = tmp_path / "identified.toml"
    with open(tmp_path / "plant.out", "w") as po, open(tmp_path / "plant.err", "w") as pe:
        plant = subprocess.Popen([sys.executable, "-m", "plant", "--lockstep", "--connect", "udpin:127.0.0.1:0",
                                  *plant_args], cwd=REPO, stdout=po, stderr=pe)
    try:
        end = time.monotonic() + 10
        port = None
        while port is None and time.monotonic() < end and plant.poll() is None:
            m = re.search(r"quad-plant: link \S+ local [\d.]+:(\d+)", (tmp_path / "plant.out").read_text())
            port = int(m.group(1)) if m else time.sleep(0.05)
        assert port, (tmp_path / "plant.err").read_text()
        r = subprocess.run([sys.executable, "-m", "companion", "identify", "--connect", f"udpout:127.0.0.1:{port}",
                            "--base-profile", str(base), "--out", str(out)], cwd=REPO, capture_output=True,
                           text=True, timeout=timeout)
        return r.returncode, r.stderr, out
    finally:
        if plant.poll() is None:
            plant.send_signal(signal.SIGTERM)
            try:
                plant.wait(timeout=10)
            except subprocess.TimeoutExpired:
                plant.kill()
                plant.wait(timeout=10)


def wrong(tmp_path: Path, builtin: str, **subs) -> Path:
    """A copy of a built-in profile with some lines replaced (regex -> replacement)."""
    text = (PROFILES / f"{builtin}.toml").read_text()
    for pat, rep in subs.values():
        text, n = re.subn(pat, rep, text, flags=re.M)
        assert n == 1, pat
    p = tmp_path / f"base-{builtin}.toml"
    p.write_text(text)
    return p


def test_identify_px4_plant_recovers_rate_gain_and_thrust(tmp_path):
    """Plant: PX4 dialect, profile paper (rate gain 20 1/s, linear, 36 N). Base: rate gain 10, 20 N."""
    base = wrong(tmp_path, "paper", gain=(r"^gain = \[20\.0, 20\.0, 20\.0\]", "gain = [10.0, 10.0, 10.0]"),
                 thrust=(r"^thrust_max = 36\.0", "thrust_max = 20.0"))
    rc, err, out = run_identify(tmp_path, ["--scenario", "hover"], base)
    assert rc == 0, err
    prof = load_profile(str(out))
    assert prof.name == "identified"
    for g in prof.rate_gain:
        assert g == pytest.approx(20.0, rel=0.15), err
    assert prof.thrust_curve.kind == "linear"
    assert "RMS residual" in prof.source and "doublets" in prof.source
    if PLANT_PARAMS:
        assert prof.actuator.thrust_max == pytest.approx(36.0, rel=1e-3)     # from MPC_THR_HOVER
        assert "MPC_THR_HOVER 0.122625" in prof.source
        check = re.search(r"gives ([\d.]+) N at full throttle", prof.source)
        assert check and float(check.group(1)) == pytest.approx(36.0, rel=0.05)   # the hover agrees
    else:                                                                    # identified from the hover
        assert prof.actuator.thrust_max == pytest.approx(36.0, rel=0.05)


@pytest.mark.skipif(not PLANT_PARAMS, reason="this plant has no parameter protocol (GUID_OPTIONS, MOT_THST_*)")
def test_identify_ardupilot_plant_reads_parameters_and_identifies(tmp_path):
    """Plant: ArduPilot dialect (GUIDED, GUID_OPTIONS set by identify), profile arducopter-sitl (rotors,
    linear thrust, hover 0.39, rate gains 11.5 / 11.5 / 3.6).  Base: gains 25 / 25 / 10, 20 N rotors."""
    base = wrong(tmp_path, "arducopter-sitl",
                 gain=(r"^gain = \[11\.5, 11\.5, 3\.6\].*$", "gain = [25.0, 25.0, 10.0]"),
                 rotor=(r"^rotor_thrust_max = 18\.86", "rotor_thrust_max = 20.0"),
                 att=(r"^gain = 6\.7.*$", "gain = 3.0"))
    rc, err, out = run_identify(tmp_path, ["--scenario", "hover", "--dialect", "ardupilot",
                                           "--profile", "arducopter-sitl"], base)
    assert rc == 0, err
    assert "GUID_OPTIONS 8: thrust is throttle" in err
    prof, plant_prof = load_profile(str(out)), load_profile("arducopter-sitl")
    for g, want in zip(prof.rate_gain, plant_prof.rate_gain):
        assert g == pytest.approx(want, rel=0.15), err
    assert prof.thrust_curve == ThrustCurve("linear", 0.0)                    # linearised by the autopilot
    assert prof.actuator.model == "rotors"
    assert prof.actuator.rotor_thrust_max == pytest.approx(plant_prof.actuator.rotor_thrust_max, rel=0.01)
    assert prof.hover_thrust == pytest.approx(plant_prof.hover_thrust, rel=1e-3)   # MOT_THST_HOVER
    assert prof.attitude_gain == pytest.approx(1 / 0.15, rel=1e-3)            # ATC_INPUT_TC
    for name in ("MOT_THST_HOVER", "ATC_INPUT_TC"):
        assert name in prof.source


def test_identify_bad_options_exit_2(tmp_path):
    r = subprocess.run([sys.executable, "-m", "companion", "identify", "--connect", "udpout:127.0.0.1:9",
                        "--base-profile", "nope", "--out", str(tmp_path / "x.toml")],
                       cwd=REPO, capture_output=True, text=True, timeout=20)
    assert r.returncode == 2 and "no such file" in r.stderr
    r = subprocess.run([sys.executable, "-m", "companion", "identify", "--connect", "udpout:127.0.0.1:9",
                        "--base-profile", "paper", "--out", str(tmp_path / "x.txt")],
                       cwd=REPO, capture_output=True, text=True, timeout=20)
    assert r.returncode == 2 and ".toml" in r.stderr
