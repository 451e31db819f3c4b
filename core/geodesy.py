"""Flat-earth conversion between a local NED frame and WGS-84 latitude/longitude.

The FMU's GPS model, the SITL and the onboard runtime use this one conversion (Fossen,
*Handbook of Marine Craft Hydrodynamics and Motion Control*, 2nd ed., ch. 2, flat-earth
navigation): metres north and east of an origin scale by the meridian and prime-vertical
radii of curvature at the origin's latitude. Over the few hundred metres of a mission its
error is far below the GPS noise.
"""

from __future__ import annotations

import math

WGS84_A = 6378137.0
"""Semi-major axis (m)."""
WGS84_E2 = 6.69437999014e-3
"""First eccentricity squared."""


def radii(lat0_deg: float) -> tuple[float, float]:
    """(meridian radius R_M, prime-vertical radius R_N) at a latitude, in metres."""
    sl = math.sin(math.radians(lat0_deg))
    w = 1.0 - WGS84_E2 * sl * sl
    return WGS84_A * (1.0 - WGS84_E2) / (w * math.sqrt(w)), WGS84_A / math.sqrt(w)


def ned_to_geodetic(north_m: float, east_m: float, lat0_deg: float, lon0_deg: float) -> tuple[float, float]:
    """Latitude and longitude (deg) of a point ``north_m``, ``east_m`` from the origin."""
    rm, rn = radii(lat0_deg)
    return (lat0_deg + math.degrees(north_m / rm),
            lon0_deg + math.degrees(east_m / (rn * math.cos(math.radians(lat0_deg)))))


def geodetic_to_ned(lat_deg: float, lon_deg: float, lat0_deg: float, lon0_deg: float) -> tuple[float, float]:
    """The inverse of :func:`ned_to_geodetic`: metres north and east of the origin."""
    rm, rn = radii(lat0_deg)
    return (math.radians(lat_deg - lat0_deg) * rm,
            math.radians(lon_deg - lon0_deg) * rn * math.cos(math.radians(lat0_deg)))
