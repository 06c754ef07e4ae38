"""Batch relighting to files: what ``lightstage relight`` does, as a library.

A :class:`RelightJob` opens what is to be relit once (a reflectance field, a clothing field, or a
published asset's compressed texel field), turns each :class:`Lighting` into eq. 4 weights on
the light basis, relights everything in one pass over the data, and writes scene-linear EXRs,
OCIO display images and the filtered light maps. Every file it would write is checked
(:func:`lightstage.core.writer.check_file_output`) before the first is written: none may be one
of the inputs, lie inside one (``--out FIELD/zarr.json``), or be a file this tool did not write.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from lightstage.core import colour, imageio, writer
from lightstage.relight import environment
from lightstage.relight.clothing import ClothingRelightable
from lightstage.field.store import ReflectanceField
from lightstage.relight.lighting import FieldRelightable, Lighting, Relightable, exr_attributes
from lightstage.relight.local_light import load_modulation, modulate
from lightstage.core.log import get_logger
from lightstage.relight.weighted_sum import eq4_weights
from lightstage.asset.texel_field import AssetRelightable

log = get_logger(__name__)


def open_relightable(path, camera=None, clothing_color=None) -> Relightable:
    path = Path(path)
    if path.suffix.lower() in (".usd", ".usda", ".usdc", ".usdz"):
        return AssetRelightable(path, clothing_color=clothing_color)
    if (path / "zarr.json").is_file():
        kind = ReflectanceField.open(path).attrs.get("kind", "field")
        if kind == "clothing":
            return ClothingRelightable(path, camera, clothing_color)
    return FieldRelightable(path, camera, clothing_color)


class RelightJob:
    """Relight one input under several lightings and write the results."""

    def __init__(self, path, camera=None, ocio=None, clothing_color=None, local_light=None):
        self.config = colour.config(ocio)
        self.inputs = [path, local_light]
        self.target = open_relightable(path, camera, clothing_color)
        self.color_space = self.target.color_space
        #: a per-pixel modulation image (lightstage.relight.local_light; not physically valid)
        self.local_light = local_light

    def run(self, lightings: list[Lighting], out: Path, display: Path | None = None,
            display_name: str | None = None, view: str | None = None, looks: str | None = None,
            inputs=()) -> list[Path]:
        """Relight under each of ``lightings``; writes ``out`` (its stem extended per view and
        lighting), the light maps and, with ``display``, the display images. ``inputs``: the
        files the lightings were read from (never written over)."""
        inputs = [*self.inputs, *inputs]
        names = _output_names(self.target.views, lightings)
        targets = []                                    # the images, then the light maps
        for (v, k), stem in sorted(names.items(), key=lambda item: item[0][0] is None):
            if v is None:
                base = _with_stem(out, stem + "_lightmap")
                targets += [base] + ([base.with_suffix(".png")] if display is not None else [])
            else:
                targets += [_with_stem(out, stem)] + ([_with_stem(display, stem)]
                                                      if display is not None else [])
        for path in targets:
            writer.check_file_output(path, inputs=inputs)       # before any work
        if display is not None:         # an unknown display, view or look: before any work too
            colour.display(np.zeros((1, 1, 3), np.float32), self.color_space, display_name, view,
                           looks, config=self.config)
        basis = self.target.basis
        maps = np.stack([l.light_map(basis) for l in lightings])            # (K, n, 3)
        weights = eq4_weights(basis, maps)
        written = []
        for k, lighting in enumerate(lightings):
            stem = names[(None, k)]
            self._write_light_map(out, stem + "_lightmap", basis, maps[k], display is not None,
                                  inputs)
        for v in self.target.views:
            images = self.target.relight(v, weights)
            if self.local_light is not None:
                images = modulate(images, load_modulation(self.local_light, images.shape[2],
                                                          images.shape[1]))
            for k, lighting in enumerate(lightings):
                stem = names[(v, k)]
                exr = _with_stem(out, stem)
                imageio.write_image(exr, images[k], attributes=exr_attributes(self.color_space),
                                    inputs=inputs)
                written.append(exr)
                log.info("wrote %s (%s, %s, rotation %g, exposure %+g)", exr, v,
                         lighting.label, lighting.rotation, lighting.exposure)
                if display is not None:
                    png = _with_stem(display, stem)
                    shown = colour.display_8bit(images[k], self.color_space, display_name, view,
                                                looks, config=self.config)
                    imageio.write_png(png, shown / np.float32(255), inputs=inputs)
                    written.append(png)
                    log.info("wrote %s (display %s)", png, display_name or "default")
        return written

    def _write_light_map(self, out, stem, basis, light_map, png, inputs):
        img = environment.light_map_image(basis, light_map)
        base = _with_stem(out, stem)
        imageio.write_image(base, img, attributes=exr_attributes(self.color_space),
                            inputs=inputs)
        if png:
            scale = max(1, 256 // img.shape[1])
            big = cv2.resize(img, (img.shape[1] * scale, img.shape[0] * scale),
                             interpolation=cv2.INTER_NEAREST)
            shown = colour.display_8bit(big, self.color_space, config=self.config)
            imageio.write_png(base.with_suffix(".png"), shown / np.float32(255), inputs=inputs)


def _with_stem(path: Path, template: str) -> Path:
    """``path`` renamed to ``template`` (``{stem}`` is the path's own stem), same suffix."""
    return path.with_name(template.format(stem=path.stem) + path.suffix)


def _output_names(views, lightings) -> dict:
    """File stems: OUT's own stem, with the parts that vary in the batch appended."""
    multi_view = len(views) > 1
    labels = [l.label for l in lightings]
    multi_env = len(set(labels)) > 1
    multi_rot = len({(l.label, l.rotation) for l in lightings}) > len(set(labels))
    names = {}
    for k, l in enumerate(lightings):
        parts = []
        if multi_env:
            parts.append(l.label)
        if multi_rot:
            parts.append(f"r{l.rotation:g}")
        names[(None, k)] = "_".join(["{stem}"] + parts)
        for v in views:
            names[(v, k)] = "_".join(["{stem}"] + ([v] if multi_view else []) + parts)
    return names
