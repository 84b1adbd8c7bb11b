"""Local NED ↔ latitude/longitude/altitude around a fixed home, flat earth (as ArduPilot's Location).

Home is ArduPilot's default SITL location (CMAC, Canberra): -35.363261°, 149.165230°, 584 m AMSL,
at the plant's NED origin (the ground plane z = 0 is 584 m AMSL everywhere).  The conversion is
ArduPilot's own flat-earth one (``Location::offset`` / ``get_distance_NE``): 1e-7 degree of latitude
is LOCATION_SCALING_FACTOR = 0.011131884502145034 m (earth radius 6378100 m), and a degree of
longitude is that times cos(home latitude) — the home latitude's cosine, fixed, so the inverse is
exact.  Good to millimetres within a few km of home; integer degE7 fields quantise to ≈ 1.1 cm.
"""
from __future__ import annotations

import math

HOME_LAT = -35.363261
HOME_LON = 149.165230
HOME_ALT = 584.0                                   # m AMSL
LOCATION_SCALING_FACTOR = 0.011131884502145034     # m per 1e-7 deg of latitude (ArduPilot AP_Common/Location.h)
LON_SCALE = math.cos(math.radians(HOME_LAT))
HOME_LAT_E7 = round(HOME_LAT * 1e7)
HOME_LON_E7 = round(HOME_LON * 1e7)


def ned_to_lla(x: float, y: float, z: float) -> tuple[float, float, float]:
    """(lat deg, lon deg, alt m AMSL) of the NED point (m) relative to home."""
    lat_e7 = HOME_LAT_E7 + x / LOCATION_SCALING_FACTOR
    lon_e7 = HOME_LON_E7 + y / (LOCATION_SCALING_FACTOR * LON_SCALE)
    return lat_e7 * 1e-7, lon_e7 * 1e-7, HOME_ALT - z


def lla_to_ned(lat: float, lon: float, alt: float) -> tuple[float, float, float]:
    """The inverse of :func:`ned_to_lla` (what a client does with SIM_STATE and HOME_POSITION)."""
    x = (lat * 1e7 - HOME_LAT_E7) * LOCATION_SCALING_FACTOR
    y = (lon * 1e7 - HOME_LON_E7) * LOCATION_SCALING_FACTOR * LON_SCALE
    return x, y, HOME_ALT - alt
