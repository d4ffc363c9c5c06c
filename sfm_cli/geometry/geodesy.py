"""WGS84 geodetic coordinates (GPS) to Earth-centred (ECEF) and local east-north-up (ENU)
metres, exactly (no small-area approximation): what `sfm align --gps` aligns a model to.

    xyz = geodetic_to_ecef(lat_lon_alt)                 # (N, 3) degrees, degrees, metres
    enu = ecef_to_enu(xyz, origin=lat_lon_alt[0])       # (N, 3) metres east, north, up
    enu = geodetic_to_enu(lat_lon_alt, origin)          # both at once
    lla = ecef_to_geodetic(xyz)                         # the inverse (Bowring + Newton)

Latitude and longitude in degrees, altitude in metres above the WGS84 ellipsoid (EXIF's
GPSAltitude is above sea level; the geoid's offset, tens of metres, is a constant of a
scene's region and moves its ENU frame up or down, never distorts it).
"""

from __future__ import annotations

import numpy as np

WGS84_A = 6378137.0  # semi-major axis (m)
WGS84_F = 1.0 / 298.257223563  # flattening
WGS84_B = WGS84_A * (1.0 - WGS84_F)
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)  # first eccentricity squared


def geodetic_to_ecef(lla: np.ndarray) -> np.ndarray:
    """(N, 3) latitude (deg), longitude (deg), altitude (m) -> (N, 3) ECEF metres."""
    lla = np.atleast_2d(np.asarray(lla, np.float64))
    lat, lon, alt = np.radians(lla[:, 0]), np.radians(lla[:, 1]), lla[:, 2]
    sin_lat = np.sin(lat)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * sin_lat**2)  # prime vertical radius of curvature
    return np.column_stack([(n + alt) * np.cos(lat) * np.cos(lon),
                            (n + alt) * np.cos(lat) * np.sin(lon),
                            (n * (1.0 - WGS84_E2) + alt) * sin_lat])


def ecef_to_geodetic(xyz: np.ndarray) -> np.ndarray:
    """(N, 3) ECEF metres -> (N, 3) latitude (deg), longitude (deg), altitude (m): Bowring's
    start and Newton steps on the latitude, to well below a millimetre."""
    xyz = np.atleast_2d(np.asarray(xyz, np.float64))
    x, y, z = xyz.T
    p = np.hypot(x, y)
    lon = np.arctan2(y, x)
    beta = np.arctan2(WGS84_A * z, WGS84_B * p)  # parametric latitude, Bowring's start
    ep2 = WGS84_E2 / (1.0 - WGS84_E2)
    lat = np.arctan2(z + ep2 * WGS84_B * np.sin(beta)**3, p - WGS84_E2 * WGS84_A * np.cos(beta)**3)
    for _ in range(3):
        sin_lat = np.sin(lat)
        n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * sin_lat**2)
        lat = np.arctan2(z + WGS84_E2 * n * sin_lat, p)
    sin_lat, cos_lat = np.sin(lat), np.cos(lat)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * sin_lat**2)
    # altitude from whichever of the two formulas is well conditioned at this latitude
    alt = np.where(np.abs(cos_lat) > 1e-3, p / np.where(cos_lat == 0, 1, cos_lat) - n,
                   z / np.where(sin_lat == 0, 1, sin_lat) - n * (1.0 - WGS84_E2))
    return np.column_stack([np.degrees(lat), np.degrees(lon), alt])


def enu_rotation(lat_deg: float, lon_deg: float) -> np.ndarray:
    """The 3x3 rotation whose rows are the east, north and up directions (in ECEF) at a
    geodetic latitude and longitude: enu = R @ (xyz - origin_xyz)."""
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    sl, cl, so, co = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
    return np.array([[-so, co, 0.0],
                     [-sl * co, -sl * so, cl],
                     [cl * co, cl * so, sl]])


def ecef_to_enu(xyz: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """(N, 3) ECEF metres -> (N, 3) east, north, up metres from ``origin`` (lat, lon, alt)."""
    origin = np.asarray(origin, np.float64).reshape(3)
    o = geodetic_to_ecef(origin)[0]
    return (np.atleast_2d(np.asarray(xyz, np.float64)) - o) @ enu_rotation(origin[0],
                                                                            origin[1]).T


def geodetic_to_enu(lla: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """(N, 3) latitude, longitude, altitude -> (N, 3) east, north, up metres from ``origin``."""
    return ecef_to_enu(geodetic_to_ecef(lla), origin)


def enu_to_geodetic(enu: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """The inverse of :func:`geodetic_to_enu`."""
    origin = np.asarray(origin, np.float64).reshape(3)
    R = enu_rotation(origin[0], origin[1])
    return ecef_to_geodetic(np.atleast_2d(np.asarray(enu, np.float64)) @ R
                            + geodetic_to_ecef(origin)[0])
