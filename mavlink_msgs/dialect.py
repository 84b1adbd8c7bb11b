"""The one MAVLink dialect every process speaks.

ArduPilot's ``ardupilotmega`` is a superset of ``common`` (it adds SIMSTATE, which carries an
ArduPilot SITL's true state), so a companion that routes for both ArduPilot and PX4 needs it.
MAVLink 2 framing; pymavlink does all framing and CRCs.
"""
from pymavlink.dialects.v20 import ardupilotmega as mavlink

MAV = mavlink
MAVLinkMessage = mavlink.MAVLink_message

# Component ids we use (MAV_COMPONENT).
COMP_AUTOPILOT = mavlink.MAV_COMP_ID_AUTOPILOT1            # 1: the vehicle
COMP_ONBOARD_COMPUTER = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER  # 191: the safety companion
COMP_MISSIONPLANNER = mavlink.MAV_COMP_ID_MISSIONPLANNER   # 190: what MAVSDK uses

# PX4 custom mode encoding: main mode << 16 | sub mode << 24 (px4_custom_mode.h).
PX4_MAIN_MODE_OFFBOARD = 6
PX4_CUSTOM_MODE_OFFBOARD = PX4_MAIN_MODE_OFFBOARD << 16
# ArduCopter flight mode numbers (ArduCopter/mode.h).
ARDUCOPTER_MODE_GUIDED = 4


def new_encoder(system_id: int, component_id: int) -> mavlink.MAVLink:
    """A pymavlink encoder that stamps our ids and sequence numbers (no file: we take bytes)."""
    enc = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
    return enc
