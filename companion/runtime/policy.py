"""Who may send what through the companion (issue 13; design.md §8).  Pure: no state, no I/O.

Three roles.  The **vehicle** link is the autopilot (one system, bound at start).  The **commander** is an
offboard app and untrusted: it is the reason the companion exists.  The **GCS** links are the operator.
Every message from the ground gets one of three verdicts:

* **forwarded** unchanged to the vehicle;
* **made safe**: a SET_ATTITUDE_TARGET or SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT is replaced by the
  filtered SET_ATTITUDE_TARGET (companion/runtime/core.py, companion/law/setpoints.py);
* **refused**: not forwarded, answered the way its protocol expects a refusal (COMMAND_ACK DENIED,
  MISSION_ACK DENIED, PARAM_VALUE with the unchanged value), said in a STATUSTEXT and counted.

The commander works from an allow-list: what an offboard app needs to fly through the filter (heartbeats,
reading the vehicle, arming, take-off, the guarded mode, land, return) and nothing that switches the
barriers off or takes the vehicle out of the filter's control.  The operator keeps every override a
pilot expects (modes, disarm, termination, return, land, the vehicle's parameters); what it cannot do is
bypass the barriers with a setpoint the filter does not make safe.  The barrier parameters (QS_*) are
written only by the operator (core.py: signed with a key, or unsigned when allowed).

``table()`` renders this policy for the README (a test keeps the two equal).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

COMMANDER, GCS = "commander", "gcs"
FORWARD, SAFE, REFUSE = "forwarded", "made safe", "refused"

# Setpoints the filter makes safe (either role): each becomes the nominal of one safe SET_ATTITUDE_TARGET.
SAFE_SETPOINTS = ("SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT")
# Setpoints the filter cannot make safe: they would bypass the barriers (either role, unless configured).
BYPASS_SETPOINTS = ("SET_ACTUATOR_CONTROL_TARGET", "MANUAL_CONTROL", "RC_CHANNELS_OVERRIDE")

# The commander's refused message families, each with its reason.
_REFUSED_FAMILIES = (
    (BYPASS_SETPOINTS, "it would bypass the barriers (attitude and position targets are made safe; actuator and "
                       "manual inputs cannot be)"),
    (("MISSION_COUNT", "MISSION_ITEM", "MISSION_ITEM_INT", "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT",
      "MISSION_WRITE_PARTIAL_LIST"), "a mission flies outside the filter (ArduPilot's guided goto, current = 2, "
                                     "is made safe)"),
    (("PARAM_SET", "PARAM_EXT_SET", "PARAM_MAP_RC"), "the vehicle's parameters are the operator's"),
    (("FILE_TRANSFER_PROTOCOL",), "file transfer writes the vehicle's files and parameters"),
    (("SET_HOME_POSITION", "SET_GPS_GLOBAL_ORIGIN"), "it moves the frame the barriers are defined in"),
    (("VISION_POSITION_ESTIMATE", "VISION_SPEED_ESTIMATE", "VICON_POSITION_ESTIMATE",
      "GLOBAL_VISION_POSITION_ESTIMATE", "ODOMETRY", "ATT_POS_MOCAP", "GPS_INPUT", "GPS_RTCM_DATA",
      "GPS_INJECT_DATA", "HIL_GPS", "HIL_SENSOR", "HIL_STATE", "HIL_STATE_QUATERNION", "HIL_OPTICAL_FLOW",
      "HIL_RC_INPUTS_RAW", "HIL_ACTUATOR_CONTROLS", "LANDING_TARGET", "DISTANCE_SENSOR", "OPTICAL_FLOW",
      "OPTICAL_FLOW_RAD", "OBSTACLE_DISTANCE"),
     "it feeds the vehicle's own estimator: the state the barriers are kept on"),
    (("REQUEST_DATA_STREAM",), "it changes the telemetry streams the safety loop runs on"),
    (("SETUP_SIGNING",), "it would set the vehicle's signing key"),
)
_REFUSED_MESSAGE = {m: why for names, why in _REFUSED_FAMILIES for m in names}

# What the commander may send unchanged: the protocol's housekeeping and reading the vehicle.
COMMANDER_FORWARD = (
    "HEARTBEAT", "PING", "TIMESYNC", "SYSTEM_TIME", "STATUSTEXT", "COMMAND_ACK", "COMMAND_CANCEL",
    "PARAM_REQUEST_READ", "PARAM_REQUEST_LIST", "PARAM_EXT_REQUEST_READ", "PARAM_EXT_REQUEST_LIST",
    "MISSION_REQUEST_LIST", "MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK",
    "LOG_REQUEST_LIST", "LOG_REQUEST_DATA", "LOG_REQUEST_END",
    "NAMED_VALUE_FLOAT", "NAMED_VALUE_INT", "DEBUG", "DEBUG_VECT", "ONBOARD_COMPUTER_STATUS",
)

# Commands (COMMAND_LONG / COMMAND_INT) the commander may send: requests that only read.
_INFO_COMMANDS = ("MAV_CMD_REQUEST_MESSAGE", "MAV_CMD_GET_MESSAGE_INTERVAL", "MAV_CMD_GET_HOME_POSITION",
                  "MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES", "MAV_CMD_REQUEST_PROTOCOL_VERSION",
                  "MAV_CMD_REQUEST_FLIGHT_INFORMATION", "MAV_CMD_REQUEST_CAMERA_INFORMATION",
                  "MAV_CMD_REQUEST_CAMERA_SETTINGS", "MAV_CMD_REQUEST_STORAGE_INFORMATION",
                  "MAV_CMD_REQUEST_CAMERA_CAPTURE_STATUS")
# Commands the commander may send when their arguments pass (``command_verdict``).
_CHECKED_COMMANDS = ("MAV_CMD_COMPONENT_ARM_DISARM", "MAV_CMD_NAV_TAKEOFF", "MAV_CMD_DO_SET_MODE",
                     "MAV_CMD_NAV_LAND", "MAV_CMD_NAV_RETURN_TO_LAUNCH", "MAV_CMD_SET_MESSAGE_INTERVAL")
# Refused, with a reason more telling than "not on the allow-list".
_REFUSED_COMMANDS = {
    "MAV_CMD_DO_REPOSITION": "it flies the vehicle to a point outside the filter",
    "MAV_CMD_NAV_WAYPOINT": "it flies the vehicle to a point outside the filter",
    "MAV_CMD_MISSION_START": "a mission flies outside the filter",
    "MAV_CMD_DO_FLIGHTTERMINATION": "termination is the operator's override",
    "MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN": "a reboot is the operator's",
    "MAV_CMD_DO_SET_PARAMETER": "the vehicle's parameters are the operator's",
    "MAV_CMD_DO_SET_HOME": "it moves the frame the barriers are defined in",
    "MAV_CMD_DO_CHANGE_SPEED": "it changes the vehicle's own guidance",
    "MAV_CMD_DO_MOTOR_TEST": "motor tests are the operator's",
    "MAV_CMD_DO_PAUSE_CONTINUE": "it changes the vehicle's own guidance",
}

# Modes (by dialect) the commander may switch into: the guarded one, land, return (and PX4's take-off).
PX4_AUTO, PX4_OFFBOARD = 4, 6
PX4_AUTO_SUB = {2: "AUTO.TAKEOFF", 5: "AUTO.RTL", 6: "AUTO.LAND"}
ARDUCOPTER_ALLOWED = {4: "GUIDED", 6: "RTL", 9: "LAND", 21: "SMART_RTL"}
ARM_FORCE, DISARM_FORCE = 2989, 21196     # MAV_CMD_COMPONENT_ARM_DISARM param2 magic numbers


@dataclass(frozen=True)
class Verdict:
    action: str              # FORWARD | SAFE | REFUSE
    reason: str = ""
    key: str = ""            # what it is, for counters and the allow-list ("MAV_CMD_DO_REPOSITION", "MISSION_ITEM")
    retry: bool = False      # refused only until the vehicle is known: answered TEMPORARILY_REJECTED, not DENIED


@dataclass(frozen=True)
class VehicleView:
    """What the policy needs to know of the vehicle (the core fills it in)."""
    dialect: str | None = None       # "px4" | "ardupilot" | "generic" | None (no HEARTBEAT yet)
    armed: bool | None = None        # None: no HEARTBEAT yet (taken as armed: a restart must not open a window)
    airborne: bool | None = None     # None: not known
    stream_ids: tuple[int, ...] = (30, 31, 32)   # ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED


def _int(x: float) -> int | None:
    """A command parameter as an integer; None when it is not one (MAVSDK sends NaN for unused ones)."""
    return int(x) if isinstance(x, (int, float)) and math.isfinite(x) and abs(x) < 2 ** 31 else None


def command_name(command: int, mavlink) -> str:
    e = mavlink.enums["MAV_CMD"].get(command)
    return e.name if e is not None else f"MAV_CMD {command}"


def message_verdict(mtype: str, role: str, allow: tuple[str, ...] = (), deny: tuple[str, ...] = ()) -> Verdict:
    """A message's verdict by its type alone (commands and modes: ``command_verdict``, ``mode_verdict``).
    ``allow``/``deny``: the configuration's additions to the commander's allow-list and removals from it."""
    if role == COMMANDER and mtype in deny:
        return Verdict(REFUSE, "denied by the configuration", mtype)
    if mtype in SAFE_SETPOINTS:
        return Verdict(SAFE, key=mtype)
    if mtype in BYPASS_SETPOINTS:
        return (Verdict(FORWARD, "allowed by the configuration", mtype) if mtype in allow
                else Verdict(REFUSE, _REFUSED_MESSAGE[mtype], mtype))
    if role == GCS:
        return Verdict(FORWARD, key=mtype)
    if mtype in COMMANDER_FORWARD or mtype in allow:
        return Verdict(FORWARD, key=mtype)
    return Verdict(REFUSE, _REFUSED_MESSAGE.get(mtype, "not on the commander's allow-list"), mtype)


def mode_verdict(dialect: str | None, base_mode: int, custom_mode: int, px4_sub: int | None = None) -> Verdict:
    """May the commander switch into this mode?  ``custom_mode``: PX4 as DO_SET_MODE carries it (main mode, with
    ``px4_sub`` the sub mode) or as SET_MODE does (main << 16 | sub << 24, px4_sub None); ArduPilot's number."""
    if not base_mode & 1:     # MAV_MODE_FLAG_CUSTOM_MODE_ENABLED: without it only base-mode flags change
        return Verdict(REFUSE, "a base-mode change without a custom mode", "mode")
    if dialect == "px4":
        main, sub = (custom_mode, px4_sub or 0) if px4_sub is not None else ((custom_mode >> 16) & 0xFF,
                                                                            (custom_mode >> 24) & 0xFF)
        if main == PX4_OFFBOARD:
            return Verdict(FORWARD, "OFFBOARD (guarded)", "mode OFFBOARD")
        if main == PX4_AUTO and sub in PX4_AUTO_SUB:
            return Verdict(FORWARD, PX4_AUTO_SUB[sub], f"mode {PX4_AUTO_SUB[sub]}")
        return Verdict(REFUSE, f"PX4 mode {main}.{sub} leaves the filter's control", f"mode {main}.{sub}")
    if dialect == "ardupilot":
        name = ARDUCOPTER_ALLOWED.get(custom_mode)
        if name is not None:
            return Verdict(FORWARD, name, f"mode {name}")
        return Verdict(REFUSE, f"ArduCopter mode {custom_mode} leaves the filter's control", f"mode {custom_mode}")
    if dialect is None:
        return Verdict(REFUSE, "no vehicle HEARTBEAT yet: its modes are not known (retry)", "mode", retry=True)
    return Verdict(REFUSE, "the vehicle's modes are not known (no PX4/ArduPilot HEARTBEAT)", "mode")


def command_verdict(command: int, params: tuple[float, ...], role: str, vehicle: VehicleView, mavlink,
                    allow: tuple[str, ...] = (), deny: tuple[str, ...] = ()) -> Verdict:
    """A COMMAND_LONG / COMMAND_INT to the vehicle (params: param1..param7)."""
    name = command_name(command, mavlink)
    if role == GCS:
        return Verdict(FORWARD, key=name)
    if name in deny:
        return Verdict(REFUSE, "denied by the configuration", name)
    if name in allow:
        return Verdict(FORWARD, "allowed by the configuration", name)
    if name in _INFO_COMMANDS:
        return Verdict(FORWARD, key=name)
    if name not in _CHECKED_COMMANDS:
        return Verdict(REFUSE, _REFUSED_COMMANDS.get(name, "not on the commander's allow-list"), name)
    p1, p2, p3 = (_int(p) for p in params[:3])
    if name == "MAV_CMD_COMPONENT_ARM_DISARM":
        if p1 == 1:
            if p2 == ARM_FORCE:
                return Verdict(REFUSE, "a forced arm skips the vehicle's pre-arm checks", name)
            return Verdict(FORWARD, key=name)
        if p1 != 0:
            return Verdict(REFUSE, f"param1 {params[0]!r} is neither arm (1) nor disarm (0)", name)
        if p2 == DISARM_FORCE:
            return Verdict(REFUSE, "a forced disarm stops the motors wherever the vehicle is", name)
        if vehicle.armed is None:
            return Verdict(REFUSE, "no vehicle HEARTBEAT yet: not known to be on the ground (retry)", name,
                           retry=True)
        if vehicle.armed and vehicle.airborne is not False:
            where = "in flight" if vehicle.airborne else "while it is not known to be on the ground"
            return Verdict(REFUSE, f"disarm {where}: the vehicle would fall", name)
        return Verdict(FORWARD, key=name)
    if name == "MAV_CMD_DO_SET_MODE":
        if p1 is None or p2 is None:
            return Verdict(REFUSE, f"mode {params[:2]!r} is not a number", name)
        v = mode_verdict(vehicle.dialect, p1, p2, (p3 or 0) if vehicle.dialect == "px4" else None)
        return Verdict(v.action, v.reason, name if v.action == FORWARD else f"{name} ({v.key})", v.retry)
    if name == "MAV_CMD_SET_MESSAGE_INTERVAL":
        if p1 is None or p1 in vehicle.stream_ids:
            return Verdict(REFUSE, f"message {params[0]!r} is a stream the safety loop runs on (or no id)", name)
        return Verdict(FORWARD, key=name)
    return Verdict(FORWARD, key=name)        # take-off, land, return


def allow_error(names, mavlink) -> str | None:
    """Why a config's ``allow`` list is not one (None if it is): message names of the dialect, or MAV_CMD_* names."""
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        return f"expected a list of message or MAV_CMD_* names, got {names!r}"
    messages = {c.msgname for c in mavlink.mavlink_map.values()}
    commands = {e.name for e in mavlink.enums["MAV_CMD"].values()}
    bad = [n for n in names if n not in messages and n not in commands]
    if bad:
        return f"not a MAVLink message or MAV_CMD_* name: {', '.join(map(repr, bad))}"
    return None


def table() -> str:
    """The policy as the README's table (markdown)."""
    rows = [("SET_ATTITUDE_TARGET (rates, or a quaternion through the vehicle's attitude loop)", SAFE, SAFE,
             "filtered through the barrier QPs; the vehicle gets the safe one (thrust + body rates)"),
            ("SET_POSITION_TARGET_LOCAL_NED, _GLOBAL_INT (position, velocity, acceleration, yaw, yaw rate)", SAFE, SAFE,
             "the nominal cascade's reference; the vehicle gets the safe SET_ATTITUDE_TARGET"),
            ("MISSION_ITEM(_INT) with current = 2, NAV_WAYPOINT (ArduPilot's guided goto: MAVProxy `guided`, a GCS's "
             "\"fly here\")", SAFE, SAFE, "a position-only target held until the next setpoint, as ArduCopter holds it; "
             "MISSION_ACK"),
            ("COMMAND_* CONDITION_YAW (ArduPilot, while a position or velocity target is held: DroneKit's condition_yaw)",
             SAFE, SAFE, "the held target's yaw (turned to by the cascade's yaw law); COMMAND_ACK"),
            (", ".join(BYPASS_SETPOINTS), REFUSE, REFUSE, _REFUSED_MESSAGE[BYPASS_SETPOINTS[0]]
             + "; `allow` in the config lets one through")]
    rows.append(("QS_* PARAM_SET (any component)", REFUSE, "signed only (with a key); else refused unless "
                 "`--allow-unsigned-params`", "barrier parameters are the operator's; answered with PARAM_VALUE"))
    rows.append(("QS_* PARAM_REQUEST_READ / _LIST", "answered", "answered", "reads are not writes"))
    rows.append(("COMMAND_* " + ", ".join(n[8:] for n in _INFO_COMMANDS), FORWARD, FORWARD, "they only read"))
    rows.append(("COMMAND_* COMPONENT_ARM_DISARM", "arm; disarm on the ground", FORWARD,
                 "refused: forced arm/disarm, disarm in flight (or not known to be landed)"))
    rows.append(("COMMAND_* DO_SET_MODE, disarm, before the vehicle's first HEARTBEAT", "TEMPORARILY_REJECTED",
                 FORWARD, "its modes and armed state are not known yet (a restart): the client retries"))
    rows.append(("COMMAND_* NAV_TAKEOFF", FORWARD, FORWARD, "ArduCopter needs it before GUIDED attitude targets act"))
    rows.append(("COMMAND_* NAV_LAND, NAV_RETURN_TO_LAUNCH", FORWARD, FORWARD,
                 "they end a flight under the vehicle's own guidance, outside the barriers: a land descends through "
                 "an altitude floor, a return climbs to the autopilot's return altitude and flies home; "
                 "`deny` in the config refuses them"))
    rows.append(("COMMAND_* DO_SET_MODE, SET_MODE", "into " + ", ".join(
        ["PX4 OFFBOARD", *PX4_AUTO_SUB.values()] + [f"ArduCopter {n}" for n in ARDUCOPTER_ALLOWED.values()]),
        FORWARD, "other modes leave the filter's control; land and return as NAV_LAND/NAV_RETURN_TO_LAUNCH"))
    rows.append(("COMMAND_* SET_MESSAGE_INTERVAL", "not for ATTITUDE(_QUATERNION), LOCAL_POSITION_NED", FORWARD,
                 "those streams are the safety loop's"))
    for name, why in _REFUSED_COMMANDS.items():
        rows.append((f"COMMAND_* {name[8:]}", REFUSE, FORWARD, why))
    rows.append(("any other COMMAND_*", REFUSE, FORWARD, "not on the commander's allow-list"))
    for names, why in _REFUSED_FAMILIES[1:]:
        rows.append((", ".join(names), REFUSE, FORWARD, why))
    rows.append((", ".join(COMMANDER_FORWARD), FORWARD, FORWARD, "housekeeping and reading the vehicle"))
    rows.append(("any other message", REFUSE, FORWARD, "not on the commander's allow-list"))
    rows.append(("to the companion (component 191): COMMAND_*, SETUP_SIGNING", "UNSUPPORTED / refused",
                 "UNSUPPORTED / refused", "its key comes from --signing-key only, never over a link"))
    rows.append(("from a system other than the bound vehicle, on the vehicle link", "", "",
                 "dropped and counted; a udpout link hears only its peer's address"))
    out = ["| message or command | from the commander | from a GCS (operator) | why |", "| --- | --- | --- | --- |"]
    out += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows]
    return "\n".join(out)
