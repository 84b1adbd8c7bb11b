"""Newtons ⇄ SET_ATTITUDE_TARGET.thrust, per vehicle dialect.

The profile's thrust curve maps normalised thrust to newtons.  ArduCopter (GUIDED, GUID_OPTIONS bit 3)
also applies *angle boost* to the thrust it is given — ``AC_AttitudeControl_Multi::get_throttle_boosted``:
throttle_out = throttle_in / cos(tilt) (cos clamped at 0.1, ATC_ANGLE_BOOST = 1, its default) — so to get
F newtons at a tilt with cos = R33 the command must be the normalised F times R33.  PX4 and the bundled
plant's PX4 dialect apply no boost.
"""
from __future__ import annotations

from mavlink_msgs.profile import Profile

BOOST_MIN_COS = 0.1     # ArduCopter's clamp on cos(tilt) in the boost


def thrust_command(F: float, R33: float, profile: Profile, angle_boost: bool = False) -> float:
    """The normalised thrust (0..1) that makes the vehicle produce F newtons at this attitude."""
    t = profile.thrust_curve.to_normalized(F, profile.actuator.thrust_max)
    if angle_boost:
        t *= max(R33, BOOST_MIN_COS)
    return min(1.0, max(0.0, t))


def thrust_force(thrust: float, R33: float, profile: Profile, angle_boost: bool = False) -> float:
    """The newtons a normalised thrust command produces at this attitude (inverse of the above)."""
    if angle_boost:
        thrust = min(1.0, thrust / max(R33, BOOST_MIN_COS))
    return profile.thrust_curve.to_newtons(thrust, profile.actuator.thrust_max)
