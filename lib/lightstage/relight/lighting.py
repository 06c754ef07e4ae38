"""What eq. 4 applies to and what it applies: a :class:`Lighting` (an environment with
rotation, exposure and intensity, projected onto a light basis) and a :class:`Relightable`
(named views over one basis: a reflectance field's cameras, a clothing field, or a published
asset's texel field, defined downstream)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lightstage.relight import environment
from lightstage.core.basis import LightBasis
from lightstage.relight.environment import Environment
from lightstage.core.errors import LightstageError
from lightstage.field.store import ReflectanceField
from lightstage.core.log import get_logger
from lightstage.relight.weighted_sum import relight_field

log = get_logger(__name__)


@dataclass
class Lighting:
    """An environment as lit for one render: turned, exposed and scaled."""

    env: Environment
    rotation: float = 0.0
    exposure: float = 0.0
    intensity: float = 1.0
    label: str = ""

    @classmethod
    def load(cls, path, working_space: str, *, rotation=0.0, exposure=0.0, intensity=1.0,
             layout="auto", colorspace=None, config=None) -> "Lighting":
        env = environment.load(path, layout=layout, colorspace=colorspace,
                               working_space=working_space, config=config)
        return cls(env, rotation, exposure, intensity, Path(path).stem)

    @property
    def lit(self) -> Environment:
        return self.env.rotated(self.rotation).exposed(self.exposure).scaled(self.intensity)

    def light_map(self, basis: LightBasis) -> np.ndarray:
        """``Lbar (n, 3)``: the mean radiance over each light's cell."""
        return environment.project(self.lit, basis)


def exr_attributes(color_space: str) -> dict:
    """Header attributes naming a scene-linear image's colour space."""
    return {"oiio:ColorSpace": color_space, "colorSpace": color_space}


class Relightable:
    """Something eq. 4 applies to: named views (cameras, or the texture) over one basis."""

    basis: LightBasis
    color_space: str
    views: list[str]

    def relight(self, view: str, weights: np.ndarray) -> np.ndarray:  # (K, H, W, 3)
        raise NotImplementedError


class FieldRelightable(Relightable):
    """A reflectance field: each capture camera is a view, in its own pixel grid."""

    def __init__(self, path, camera: str | None = None, clothing_color=None):
        self.field = ReflectanceField.open(path)
        self.field.keep_mapped()          # relit again and again: its chunks stay mapped
        self.basis = self.field.basis
        self.views = [camera] if camera else self.field.cameras
        for v in self.views:
            self.field.camera(v)
        spaces = {self.field.color_space(v) for v in self.views}
        if len(spaces) > 1:
            raise LightstageError(path, f"cameras are in different colour spaces {sorted(spaces)}; "
                                  "relight one --camera at a time")
        self.color_space = spaces.pop()
        self.clothing_color = clothing_color
        if clothing_color is not None:
            raise LightstageError(path, "--clothing-color needs a field made by "
                                  "'lightstage clothing'")

    def relight(self, view, weights):
        return relight_field(self.field, view, weights)
