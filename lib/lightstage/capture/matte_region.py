"""The matte region: the part of the sphere of directions whose lights show the coded backdrop
patterns of environment matting (the paper's appendix), as a capture's manifest declares it
(``"matte": {"region": {"theta": [theta0, theta1], "phi": [phi0, phi1]}}``, degrees).

The simulator draws the patterns over it (:mod:`lightstage.simulate.optics`) and the matte
reader decodes them (:mod:`lightstage.relight.matte`); both use this one definition of the
region and of its backdrop coordinates::

    x = (theta1 - theta) / (theta1 - theta0)     to the right, as a camera looking into the
                                                 region sees it (a lat-long image's columns)
    y = (phi - phi0) / (phi1 - phi0)             down

both in ``[0, 1]`` inside the region.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lightstage.core import sphere
from lightstage.core.basis import LightBasis
from lightstage.core.errors import LightstageError


@dataclass(frozen=True)
class MatteRegion:
    """Azimuth ``theta`` in ``[theta0, theta1]`` and inclination ``phi`` in ``[phi0, phi1]``,
    degrees (the default: the quarter of the sphere behind the subject)."""

    theta0: float = 135.0
    theta1: float = 225.0
    phi0: float = 45.0
    phi1: float = 135.0

    @classmethod
    def from_dict(cls, d: dict) -> "MatteRegion":
        return cls(float(d["theta"][0]), float(d["theta"][1]), float(d["phi"][0]),
                   float(d["phi"][1]))

    def to_dict(self) -> dict:
        return {"theta": [self.theta0, self.theta1], "phi": [self.phi0, self.phi1]}

    def coordinates(self, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(x, y, inside)`` of unit directions ``(..., 3)``."""
        theta, phi = sphere.angles(directions)
        theta, phi = np.degrees(theta), np.degrees(phi)
        x = (self.theta1 - theta) / (self.theta1 - self.theta0)
        y = (phi - self.phi0) / (self.phi1 - self.phi0)
        inside = (x >= 0) & (x < 1) & (y >= 0) & (y < 1)
        return x, y, inside

    def directions(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Unit directions ``(..., 3)`` of backdrop coordinates ``x, y`` (the inverse of
        :meth:`coordinates`)."""
        theta = np.radians(self.theta1 - np.asarray(x) * (self.theta1 - self.theta0))
        phi = np.radians(self.phi0 + np.asarray(y) * (self.phi1 - self.phi0))
        return sphere.direction(theta, phi)

    def lights(self, basis: LightBasis, path=None) -> np.ndarray:
        """``(n,)`` bool: the lights whose cells make up the region (the "background lighting
        directions"). On a grid the region must fall on cell boundaries (else an error naming
        ``path``)."""
        theta, phi = sphere.angles(basis.directions)
        theta, phi = np.degrees(theta), np.degrees(phi)
        inside = ((theta > self.theta0) & (theta < self.theta1) & (phi > self.phi0)
                  & (phi < self.phi1))
        if basis.grid is not None:
            n_theta, n_phi = basis.grid
            dt, dp = 360.0 / n_theta, 180.0 / n_phi
            off = [abs(v / s - round(v / s)) for v, s in ((self.theta0, dt), (self.theta1, dt),
                                                           (self.phi0, dp), (self.phi1, dp))]
            if max(off) > 1e-6:
                raise LightstageError(path, f"matte region {self.to_dict()} does not fall on "
                                      f"the {n_theta}x{n_phi} grid's cell boundaries "
                                      f"({dt:g} x {dp:g} degrees)")
        return inside
