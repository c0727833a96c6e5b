"""Normalised <-> WGS84 coordinates and the accuracy radius, for one model's fixed box."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from pyproj import Geod

_GEOD = Geod(ellps="WGS84")

# For a circular 2-D Gaussian the radius holding 68 % of fixes is sqrt(-2 ln(0.32)) sigma.
CEP68_PER_SIGMA = float(np.sqrt(-2.0 * np.log(1.0 - 0.68)))


@dataclass(frozen=True)
class CoordinateFrame:
    min_lat: float
    min_lon: float
    max_lat: float
    max_lon: float

    @classmethod
    def from_bbox(cls, bbox) -> CoordinateFrame:
        if hasattr(bbox, "as_tuple"):
            bbox = bbox.as_tuple()
        return cls(*map(float, bbox))

    def normalise(self, lat, lon) -> np.ndarray:
        """(lat, lon) arrays -> (..., 2) in [0, 1] inside the box."""
        if np.ndim(lat) == 0 and np.ndim(lon) == 0:  # one fix: plain floats, a third of the array path's cost
            return np.array([(float(lat) - self.min_lat) / (self.max_lat - self.min_lat),
                             (float(lon) - self.min_lon) / (self.max_lon - self.min_lon)])
        lat = np.asarray(lat, dtype=np.float64)
        lon = np.asarray(lon, dtype=np.float64)
        return np.stack(
            [(lat - self.min_lat) / (self.max_lat - self.min_lat), (lon - self.min_lon) / (self.max_lon - self.min_lon)],
            axis=-1,
        )

    def denormalise(self, norm) -> tuple[np.ndarray, np.ndarray]:
        norm = np.asarray(norm, dtype=np.float64)
        lat = self.min_lat + norm[..., 0] * (self.max_lat - self.min_lat)
        lon = self.min_lon + norm[..., 1] * (self.max_lon - self.min_lon)
        return lat, lon

    @cached_property  # read for every fix's radius
    def span_m(self) -> tuple[float, float]:
        """Ground size (north-south, east-west) of the box in metres, through its centre."""
        mid_lat = (self.min_lat + self.max_lat) / 2
        mid_lon = (self.min_lon + self.max_lon) / 2
        ns = _GEOD.inv(mid_lon, self.min_lat, mid_lon, self.max_lat)[2]
        ew = _GEOD.inv(self.min_lon, mid_lat, self.max_lon, mid_lat)[2]
        return float(ns), float(ew)

    @property
    def diagonal_m(self) -> float:
        return float(_GEOD.inv(self.min_lon, self.min_lat, self.max_lon, self.max_lat)[2])

    def accuracy_radius_m(self, coord_logvar) -> np.ndarray:
        """(..., 2) log-variances in normalised units -> radius (m) expected to hold 68 % of fixes."""
        ns, ew = self.span_m
        var = np.exp(np.asarray(coord_logvar, dtype=np.float64))
        sigma2 = (var[..., 0] * ns**2 + var[..., 1] * ew**2) / 2.0
        return CEP68_PER_SIGMA * np.sqrt(sigma2)


def geodesic_distance_m(lat1, lon1, lat2, lon2) -> np.ndarray:
    """Vectorised WGS84 geodesic distance in metres."""
    lat1, lon1, lat2, lon2 = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in (lat1, lon1, lat2, lon2)))
    return np.asarray(_GEOD.inv(lon1, lat1, lon2, lat2)[2])
