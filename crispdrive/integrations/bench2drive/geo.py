"""GNSS to local metres, and the route's target point and command (our own code; CARLA's conventions).

CARLA's GNSS sensor and the leaderboard's GPS route project the world's (x, y) (left-handed: x east, y south) with
a Mercator projection about the map's geo-reference (lat_ref, lon_ref) on the equatorial radius R = 6378137 m:

    s  = cos(lat_ref)                      mx = s R lon π/180          my = s R ln tan((90 + lat) π/360)
    x  = mx - s R lon_ref π/180            y  = s R ln tan((90 + lat_ref) π/360) - my

`GeoReference` does both directions. The reference is the map's (its OpenDRIVE header; 42.0, 2.0 when it names
none), which a SENSORS-track agent cannot read; the leaderboard hands every agent the route twice, as GPS and as
world transforms, so `fit_geo_reference` solves the reference from those pairs (exactly, up to float rounding);
without world coordinates the configured reference is used.

`RoutePlanner` (crispdrive.data.bench2drive: the importer computes its episodes' target points and commands with
the same one) densifies the route (1 m), follows the ego's progress forward along it and returns the point
`lookahead` metres ahead along the route — the target point the simulator's agent gets (`SimConfig.
target_point_distance`, 15 m) — with the command of the route segment it lies on: the RoadOption of the plan
waypoint that ends that segment (VOID -> LANEFOLLOW), minus 1 as crispdrive's commands are (0..5).
"""

from __future__ import annotations

import math

import numpy as np

from ...data.bench2drive import RoutePlanner, road_option_to_command  # noqa: F401  (the importer's planner)

EARTH_RADIUS_EQUA = 6378137.0
DEFAULT_LAT_REF, DEFAULT_LON_REF = 42.0, 2.0


class GeoReference:
    def __init__(self, lat_ref: float = DEFAULT_LAT_REF, lon_ref: float = DEFAULT_LON_REF):
        for name, v, lim in (("lat_ref", lat_ref, 85.0), ("lon_ref", lon_ref, 180.0)):
            if not isinstance(v, (int, float)) or not math.isfinite(v) or abs(v) > lim:
                raise ValueError(f"{name}={v!r} must be a finite number of degrees within ±{lim:g}")
        self.lat_ref, self.lon_ref = float(lat_ref), float(lon_ref)
        self.s = math.cos(math.radians(self.lat_ref))
        self._k = self.s * EARTH_RADIUS_EQUA
        self._my_ref = self._k * math.log(math.tan((90.0 + self.lat_ref) * math.pi / 360.0))

    def to_xy(self, lat, lon) -> np.ndarray:
        """World (x, y) metres of GNSS (lat, lon) degrees; arrays broadcast, (..., 2)."""
        lat, lon = np.asarray(lat, np.float64), np.asarray(lon, np.float64)
        x = self._k * np.radians(lon - self.lon_ref)
        y = self._my_ref - self._k * np.log(np.tan((90.0 + lat) * np.pi / 360.0))
        return np.stack([x, y], axis=-1)

    def to_latlon(self, x, y) -> np.ndarray:
        """(lat, lon) degrees of world (x, y) metres, (..., 2): the inverse of `to_xy` (what CARLA's GNSS reads)."""
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        lon = self.lon_ref + np.degrees(x / self._k)
        lat = 360.0 / np.pi * np.arctan(np.exp((self._my_ref - y) / self._k)) - 90.0
        return np.stack([lat, lon], axis=-1)

    def __repr__(self) -> str:
        return f"GeoReference(lat_ref={self.lat_ref:.9g}, lon_ref={self.lon_ref:.9g})"


def fit_geo_reference(latlon: np.ndarray, xy: np.ndarray) -> GeoReference | None:
    """The reference that maps the GPS points `latlon` (P, 2) onto the world points `xy` (P, 2); None when the
    points span less than 1 m (nothing to fit)."""
    ll, p = np.asarray(latlon, np.float64).reshape(-1, 2), np.asarray(xy, np.float64).reshape(-1, 2)
    if len(ll) < 2 or np.ptp(p, axis=0).max() < 1.0:
        return None
    merc = np.log(np.tan((90.0 + ll[:, 0]) * np.pi / 360.0))  # y = k (merc_ref - merc)
    if np.ptp(p[:, 0]) >= np.ptp(p[:, 1]):  # x = k (lon - lon_ref) π/180: the slope gives k = s R
        a = np.polyfit(np.radians(ll[:, 1]), p[:, 0], 1)[0]
    else:
        a = -np.polyfit(merc, p[:, 1], 1)[0]
    s = float(np.clip(a / EARTH_RADIUS_EQUA, -1.0, 1.0))
    if s <= 0:
        return None
    k = s * EARTH_RADIUS_EQUA
    merc_ref = float(np.mean(p[:, 1] / k + merc))  # y = k (merc_ref - merc) at every point
    lat_ref = 360.0 / math.pi * math.atan(math.exp(merc_ref)) - 90.0
    lon_ref = float(np.mean(ll[:, 1] - np.degrees(p[:, 0] / k)))
    return GeoReference(lat_ref, lon_ref)
